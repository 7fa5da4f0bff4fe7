//! Deskew: a sweeping scanner's lines moved to the scan's reference time (issue 11 §3).
//!
//! The paper treats a scan as instantaneous (Sec. V-B: every `^L p_i` in one frame L). A real 2D
//! scanner sweeps: beam `k` is measured at `t_0 + k·Δt` (ROS `time_increment`), from the frame
//! L had then. At 15 m/s over a 50 ms sweep the scanner moves 0.75 m, and in a turn it turns by
//! a degree or more, so the points of one wall lie on a skewed, shifted line.
//!
//! The correction is made here, in fusion, not before extraction: the extractor is a process of
//! its own that does not know the INS, and the fused trajectory must be the same offline, in one
//! process and across processes. Fusion has the INS state at the reference time `t_0` (the
//! scan's stamp, where eqn 21's prediction and the EKF update are made), so it takes each
//! extracted line's points at the beams it spans, moves each from its beam time to `t_0` with
//! the INS motion and refits a line through them ([`correct_line`]; moving the two end points
//! alone leaves the sweep's bend, [`end_points_moved`]). With `Δt = 0` nothing is touched (an
//! exact no-op).
//!
//! Motion model over the sweep (tens of ms): the INS velocity `v_g_i` and angular rate
//! `^I ω = gyro − b_g` held constant from `t_0`, i.e. `p_g_i(τ) = p_g_i + v_g_i τ` and
//! `R_g_i(τ) = R_g_i exp([ω τ]×)`. A point `^L p` measured at `τ` is, in `L(t_0)`,
//! `^L p₀ = R_i_lᵀ (exp([ω τ]×) (p_i_l + R_i_l ^L p) + R_g_iᵀ v_g_i τ − p_i_l)`.
//! Neglected: acceleration over the sweep (2 m/s² over 50 ms: 2.5 mm) and the velocity error's
//! coupling into the corrected measurement (0.05 m/s over 50 ms: 2.5 mm).

use super::plane_line::Extrinsics;
use crate::conventions::{exp_so3, wrap_angle, Quat, TimeNs, Vec3};
use crate::ins::{ImuSample, NavState};
use crate::lidar::scan::MAX_SWEEP_NS;
use crate::lidar::{ExtractedLine, Scan};
use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// Whether fusion corrects lines for the scanner's sweep.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Deskew {
    /// Move every line to the scan's reference time with the INS motion ([`correct_line`]).
    #[default]
    Ins,
    /// Treat every scan as instantaneous (the paper's model).
    Off,
}

impl Deskew {
    pub fn is_default(&self) -> bool {
        *self == Deskew::Ins
    }
}

#[derive(Debug, thiserror::Error)]
#[error("deskew '{0}': use ins or off")]
pub struct UnknownDeskew(String);

impl std::str::FromStr for Deskew {
    type Err = UnknownDeskew;
    fn from_str(s: &str) -> Result<Deskew, UnknownDeskew> {
        match s {
            "ins" => Ok(Deskew::Ins),
            "off" => Ok(Deskew::Off),
            _ => Err(UnknownDeskew(s.to_string())),
        }
    }
}

/// When each beam of a scan was measured: the beam at angle `angle_min + k·angle_increment`
/// at the scan's `t_ns + k·time_increment_ns`. The default (`time_increment_ns = 0`) is an
/// instantaneous scan.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Sweep {
    pub angle_min: f64,
    pub angle_increment: f64,
    pub beams: u32,
    /// Time between consecutive beams (ns); may be negative (a scanner turning the other way).
    pub time_increment_ns: TimeNs,
}

impl Sweep {
    /// The sweep of `scan`'s layout.
    pub fn of(scan: &Scan) -> Sweep {
        Sweep {
            angle_min: scan.angle_min,
            angle_increment: scan.angle_increment,
            beams: scan.ranges.len() as u32,
            time_increment_ns: scan.time_increment_ns,
        }
    }

    /// Problems with a sweep from a stranger (a wire message): non-finite or non-positive
    /// angle step, or beams spread over more than [`MAX_SWEEP_NS`].
    pub fn error(&self) -> Option<&'static str> {
        if self.is_instant() {
            return None;
        }
        let span = (self.beams as i128 - 1) * self.time_increment_ns as i128;
        if !(self.angle_min.is_finite() && self.angle_increment.is_finite())
            || self.angle_increment <= 0.0
            || span.unsigned_abs() > MAX_SWEEP_NS as u128
        {
            return Some(
                "sweep: non-finite or non-positive angle step, or beams over more than 1 s",
            );
        }
        None
    }

    /// All beams at the scan's time (nothing to correct).
    pub fn is_instant(&self) -> bool {
        self.time_increment_ns == 0 || self.beams < 2
    }

    /// Fractional beam index of the direction of `p_l` (in L), clamped to the scan's span: a
    /// direction in the gap of a scan narrower than 360° is taken as the nearer end beam.
    pub fn beam_of(&self, p_l: [f64; 2]) -> f64 {
        let span = (self.beams.saturating_sub(1)) as f64 * self.angle_increment;
        let rel = (p_l[1].atan2(p_l[0]) - self.angle_min).rem_euclid(TAU);
        let rel = if rel <= span {
            rel
        } else if rel - span < TAU - rel {
            span
        } else {
            0.0
        };
        rel / self.angle_increment
    }

    /// Time (s) after the scan's stamp at which the direction of `p_l` was measured.
    pub fn offset_s(&self, p_l: [f64; 2]) -> f64 {
        self.beam_of(p_l) * self.time_increment_ns as f64 * 1e-9
    }
}

/// The vehicle's motion at the reference time as the INS knows it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motion {
    /// `R_g_iᵀ v_g_i`: I's velocity in I (m/s).
    pub v_i: Vec3,
    /// `^I ω_GI` (rad/s).
    pub omega_i: Vec3,
}

impl Motion {
    /// From the filter's state and the IMU sample at the same time (bias-corrected gyro).
    pub fn from_ins(x: &NavState, imu: &ImuSample) -> Motion {
        Motion {
            v_i: x.q_g_i.inverse() * x.v_g_i,
            omega_i: imu.gyro - x.b_g,
        }
    }

    /// The pose of `I(τ)` in `I(t_0)`: rotation and position.
    fn pose_at(&self, tau: f64) -> (Quat, Vec3) {
        (exp_so3(&(self.omega_i * tau)), self.v_i * tau)
    }
}

/// `^L p` measured `tau` s after the reference time, in `L(t_0)` (the module's equation).
pub fn point_at_ref(p_l: &Vec3, tau: f64, m: &Motion, ext: &Extrinsics) -> Vec3 {
    let (q_i0_i, p_i0_i) = m.pose_at(tau);
    let p_i0 = q_i0_i * ext.point_in_i(p_l) + p_i0_i;
    ext.q_i_l.inverse() * (p_i0 - ext.p_i_l)
}

/// `(φ, ρ)` of the line through `a` and `b` (ρ ≥ 0, φ the direction of the foot of the
/// perpendicular from the origin, as the extractor reports them); `None` if `a = b`.
pub fn line_through(a: [f64; 2], b: [f64; 2]) -> Option<(f64, f64)> {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len = dx.hypot(dy);
    if !(len > 0.0) {
        return None;
    }
    let (mut nx, mut ny) = (-dy / len, dx / len);
    let mut rho = nx * a[0] + ny * a[1];
    if rho < 0.0 {
        (nx, ny, rho) = (-nx, -ny, -rho);
    }
    Some((ny.atan2(nx), rho))
}

/// `l` with its end points moved from their beam times to the reference time, and `(φ, ρ)` the
/// line through them (the first correction, kept to measure [`correct_line`] against). It
/// takes the extractor's line for the chord of its end points, which it is not when the sweep
/// has bent the wall's points. `P_χ` is carried through the frame change at the line's mid
/// time: `ρ' = ρ + n(φ')·t` gives `J = [[1, 0], [n⊥(φ')·t, 1]]`, `P' = J P Jᵀ`.
pub fn end_points_moved(
    l: &ExtractedLine,
    sweep: &Sweep,
    m: &Motion,
    ext: &Extrinsics,
) -> ExtractedLine {
    let moved = |e: [f64; 2]| {
        let p = point_at_ref(&Vec3::new(e[0], e[1], 0.0), sweep.offset_s(e), m, ext);
        [p.x, p.y]
    };
    let [a, b] = l.endpoints.map(moved);
    let Some((phi, rho)) = line_through(a, b) else {
        return *l;
    };
    let mid = |e: [[f64; 2]; 2]| [(e[0][0] + e[1][0]) / 2.0, (e[0][1] + e[1][1]) / 2.0];
    let t_mid = point_at_ref(&Vec3::zeros(), sweep.offset_s(mid(l.endpoints)), m, ext);
    let drho_dphi = -phi.sin() * t_mid.x + phi.cos() * t_mid.y;
    let j = Matrix2::new(1.0, 0.0, drho_dphi, 1.0);
    ExtractedLine {
        phi,
        rho,
        cov: j * l.cov * j.transpose(),
        endpoints: [a, b],
        ..*l
    }
}

/// At most this many beams of a line are moved (a line's every beam up to this many; more:
/// this many spread evenly over its beams).
pub const MAX_SAMPLES: usize = 64;

/// One beam of a line: its direction in L and the map `^L p ↦ ^L p₀ = A p + b` (the module's
/// equation restricted to the scan plane, `z_L` dropped) from its beam time to `t_0`.
#[derive(Debug, Clone, Copy)]
struct Beam {
    u: [f64; 2],
    a: Matrix2<f64>,
    b: Vector2<f64>,
}

/// The beams at which the line between `ends` is sampled, with their motions: the `N` beams
/// from one end point's to the other's, or [`MAX_SAMPLES`] at the centres of as many equal
/// parts of them (so that equal weights stand for the `N` beams alike).
fn beams_of(ends: &[[f64; 2]; 2], sweep: &Sweep, m: &Motion, ext: &Extrinsics) -> Vec<Beam> {
    let (k0, k1) = (sweep.beam_of(ends[0]), sweep.beam_of(ends[1]));
    let (lo, span) = (k0.min(k1), (k1 - k0).abs().round() + 1.0);
    let n = (span as usize).clamp(2, MAX_SAMPLES);
    let dt = sweep.time_increment_ns as f64 * 1e-9;
    let q_l_i = ext.q_i_l.inverse();
    (0..n)
        .map(|j| {
            let k = lo - 0.5 + (j as f64 + 0.5) * span / n as f64;
            let th = sweep.angle_min + k * sweep.angle_increment;
            let (q_i0_i, p_i0_i) = m.pose_at(k * dt);
            let r = (q_l_i * q_i0_i * ext.q_i_l).to_rotation_matrix();
            let t = q_l_i * (q_i0_i * ext.p_i_l + p_i0_i - ext.p_i_l);
            Beam {
                u: [th.cos(), th.sin()],
                a: r.matrix().fixed_view::<2, 2>(0, 0).into_owned(),
                b: Vector2::new(t.x, t.y),
            }
        })
        .collect()
}

/// Weight of a point on the line of normal angle `phi` seen along `u` (the extractor's
/// `1/P_rl` of eqn 25 up to a common factor, range noise dominant): `1/cos²(θ − φ)`, so that
/// the refit weighs the beams as the extractor's fit did and cancels its residuals.
fn weight(phi: f64, u: &[f64; 2]) -> f64 {
    let c = phi.cos() * u[0] + phi.sin() * u[1];
    1.0 / (c * c).max(1e-4)
}

/// The beams' points on the line `(phi, rho)`, each moved to `t_0`; `None` where a beam does
/// not meet the line in front of the scanner.
fn moved_points(phi: f64, rho: f64, beams: &[Beam]) -> Option<Vec<Vector2<f64>>> {
    let (sp, cp) = phi.sin_cos();
    beams
        .iter()
        .map(|bm| {
            let c = cp * bm.u[0] + sp * bm.u[1];
            (c > 1e-3).then(|| {
                let r = rho / c;
                bm.a * Vector2::new(r * bm.u[0], r * bm.u[1]) + bm.b
            })
        })
        .collect()
}

/// Weighted total least squares: `(φ, ρ)` minimizing `Σ w (n(φ)·p − ρ)²` (the centroid and the
/// scatter's minor axis), in the extractor's convention (ρ ≥ 0).
fn tls(pts: &[Vector2<f64>], w: &[f64]) -> Option<(f64, f64)> {
    let sw: f64 = w.iter().sum();
    let c = pts.iter().zip(w).map(|(p, w)| p * *w).sum::<Vector2<f64>>() / sw;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for (p, w) in pts.iter().zip(w) {
        let d = p - c;
        (sxx, sxy, syy) = (
            sxx + w * d.x * d.x,
            sxy + w * d.x * d.y,
            syy + w * d.y * d.y,
        );
    }
    // the major axis at ψ; the normal is perpendicular to it
    let psi = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let (mut nx, mut ny) = (-psi.sin(), psi.cos());
    let mut rho = nx * c.x + ny * c.y;
    if rho < 0.0 {
        (nx, ny, rho) = (-nx, -ny, -rho);
    }
    (sw > 0.0 && rho.is_finite()).then(|| (ny.atan2(nx), rho))
}

/// The line `(phi, rho)` sampled at `beams`, moved to `t_0` and refitted with weights `w`.
fn refit(phi: f64, rho: f64, beams: &[Beam], w: &[f64]) -> Option<(f64, f64)> {
    tls(&moved_points(phi, rho, beams)?, w)
}

/// `J = ∂χ'/∂χ` of [`refit`] by forward differences (steps 10⁻⁷ rad, 10⁻⁷ m: truncation
/// ~10⁻⁷ of J for a map this close to a rigid frame change, rounding ~10⁻⁸).
fn refit_jacobian(
    chi: (f64, f64),
    out: (f64, f64),
    beams: &[Beam],
    w: &[f64],
) -> Option<Matrix2<f64>> {
    const H: f64 = 1e-7;
    let dphi = refit(chi.0 + H, chi.1, beams, w)?;
    let drho = refit(chi.0, chi.1 + H, beams, w)?;
    let col = |d: (f64, f64)| [wrap_angle(d.0 - out.0) / H, (d.1 - out.1) / H];
    let (a, b) = (col(dphi), col(drho));
    Some(Matrix2::new(a[0], b[0], a[1], b[1]))
}

/// `p` projected on the line `(phi, rho)`.
fn project(p: &Vector2<f64>, phi: f64, rho: f64) -> [f64; 2] {
    let n = Vector2::new(phi.cos(), phi.sin());
    let q = p - n * (n.dot(p) - rho);
    [q.x, q.y]
}

/// `l` moved to the reference time: the fitted line's points at the beams it spans (at most
/// [`MAX_SAMPLES`], each with its own beam time) moved with the INS motion and refitted; its
/// end points moved likewise and projected on the refitted line.
///
/// Why not its end points alone: a sweep bends a wall's points (the scanner's offset grows
/// linearly in beam angle, the position along the wall as its tangent), so the extractor's
/// line is the weighted fit to a curve, not its chord. Its residuals `r_k` are orthogonal
/// (under its weights) to every affine function along the line; moving the fitted line's
/// point at beam `k` instead of the measured one moves an error `r_k` that the refit with the
/// same weights cancels to first order, leaving terms in `r_k·ωτ_k`. `P_χ' = J P_χ Jᵀ` with
/// `J` the refit's own Jacobian ([`refit_jacobian`]). Falls back to [`end_points_moved`]
/// when the line cannot be sampled (a beam misses it: only for a line seen end-on). In the
/// unit tests' fast sweep (15 m/s, 0.4 rad/s) the refit leaves 0.18 mrad / 2.2 mm of a 37 mrad
/// / 0.41 m distortion, the end points moved alone 1.5 mrad / 2.5 cm; 9–13 µs per
/// `urban-canyon-sweep` scan against 0.5–0.7 µs (`tests/deskew.rs`).
pub fn correct_line(
    l: &ExtractedLine,
    sweep: &Sweep,
    m: &Motion,
    ext: &Extrinsics,
) -> ExtractedLine {
    let beams = beams_of(&l.endpoints, sweep, m, ext);
    let w: Vec<f64> = beams.iter().map(|b| weight(l.phi, &b.u)).collect();
    let fitted = refit(l.phi, l.rho, &beams, &w)
        .and_then(|out| Some((out, refit_jacobian((l.phi, l.rho), out, &beams, &w)?)));
    let Some(((phi, rho), j)) = fitted else {
        return end_points_moved(l, sweep, m, ext);
    };
    let ends = end_points_moved(l, sweep, m, ext).endpoints;
    ExtractedLine {
        phi,
        rho,
        cov: j * l.cov * j.transpose(),
        endpoints: ends.map(|e| project(&Vector2::from(e), phi, rho)),
        ..*l
    }
}

/// The lines of one scan for the EKF: unchanged when `mode` is off or the scan instantaneous,
/// else each moved to the reference time ([`correct_line`]).
pub fn deskew(
    lines: Vec<ExtractedLine>,
    sweep: &Sweep,
    mode: Deskew,
    m: &Motion,
    ext: &Extrinsics,
) -> Vec<ExtractedLine> {
    if mode == Deskew::Off || sweep.is_instant() {
        return lines;
    }
    lines
        .iter()
        .map(|l| correct_line(l, sweep, m, ext))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::from_yaw_pitch_roll;

    /// A right-looking scanner (the urban-canyon mounting, scan plane pitched `pitch_deg` up),
    /// 361 beams over 180°, sweeping in 50 ms.
    fn setup(pitch_deg: f64) -> (Extrinsics, Sweep) {
        let ext = Extrinsics {
            q_i_l: from_yaw_pitch_roll(
                90f64.to_radians(),
                pitch_deg.to_radians(),
                180f64.to_radians(),
            ),
            p_i_l: Vec3::new(0.0, 0.8, -0.5),
        };
        let sweep = Sweep {
            angle_min: -std::f64::consts::FRAC_PI_2,
            angle_increment: std::f64::consts::PI / 360.0,
            beams: 361,
            time_increment_ns: 50_000_000 / 360,
        };
        (ext, sweep)
    }

    /// The vehicle at `τ`: position and attitude of I in G under the motion model (start at
    /// the origin, heading 30°).
    fn truth_at(m: &Motion, tau: f64) -> (Quat, Vec3) {
        let q0 = from_yaw_pitch_roll(30f64.to_radians(), 0.0, 0.0);
        let (dq, dp) = m.pose_at(tau);
        (q0 * dq, q0 * dp)
    }

    /// Cast beam `k` of a sweep at the wall `n·x = d` (G); the hit in L at the beam's time.
    fn hit(k: u32, sweep: &Sweep, ext: &Extrinsics, m: &Motion, n: &Vec3, d: f64) -> Option<Vec3> {
        let tau = k as f64 * sweep.time_increment_ns as f64 * 1e-9;
        let (q_g_i, p_g_i) = truth_at(m, tau);
        let th = sweep.angle_min + k as f64 * sweep.angle_increment;
        let dir_l = Vec3::new(th.cos(), th.sin(), 0.0);
        let (o, dir) = (p_g_i + q_g_i * ext.p_i_l, q_g_i * (ext.q_i_l * dir_l));
        let r = (d - n.dot(&o)) / n.dot(&dir);
        (r > 0.0 && r < 40.0).then(|| dir_l * r)
    }

    /// The wall's true line in L at the reference time.
    fn true_line(ext: &Extrinsics, m: &Motion, n: &Vec3, d: f64) -> (f64, f64) {
        let (q_g_i, p_g_i) = truth_at(m, 0.0);
        let q_g_l = q_g_i * ext.q_i_l;
        let (n_l, o) = (q_g_l.inverse() * n, p_g_i + q_g_i * ext.p_i_l);
        // points x = o + R_g_l p with n·x = d  →  (R_g_lᵀ n)·p = d − n·o, in the plane z_L = 0
        let (nx, ny, c) = (n_l.x, n_l.y, d - n.dot(&o));
        let s = nx.hypot(ny);
        let (phi, rho) = (ny.atan2(nx), c / s);
        if rho < 0.0 {
            (phi + std::f64::consts::PI, -rho)
        } else {
            (phi, rho)
        }
    }

    /// The line the extractor reports from the sweep's hits (exact ranges, f32 as on the wire;
    /// no return beyond 25 m): weighted fits to the swept points, not their chords. A sweep
    /// this fast bends a wall enough for the extractor to break it in two.
    fn swept_lines(
        sweep: &Sweep,
        ext: &Extrinsics,
        m: &Motion,
        n: &Vec3,
        d: f64,
    ) -> Vec<ExtractedLine> {
        let ranges: Vec<f32> = (0..sweep.beams)
            .map(|k| {
                hit(k, sweep, ext, m, n, d)
                    .filter(|p| p.norm() < 25.0)
                    .map_or(0.0, |p| p.norm() as f32)
            })
            .collect();
        let scan = Scan {
            t_ns: 0,
            sensor: "right".into(),
            angle_min: sweep.angle_min,
            angle_increment: sweep.angle_increment,
            range_min: 0.3,
            range_max: 40.0,
            ranges,
            intensities: None,
            time_increment_ns: sweep.time_increment_ns,
            scan_time_ns: 0,
        };
        let mut ex = crate::lidar::Extractor::new(Default::default()).unwrap();
        let mut out = Vec::new();
        ex.extract(&scan, &mut out);
        assert!(!out.is_empty() && out.len() <= 2, "one wall: {out:?}");
        out
    }

    fn angle_err(a: f64, b: f64) -> f64 {
        (a - b + std::f64::consts::PI).rem_euclid(TAU) - std::f64::consts::PI
    }

    /// Corrected lines minus the true one: the largest (|Δφ| rad, |Δρ| m).
    fn error(ls: &[ExtractedLine], truth: (f64, f64)) -> (f64, f64) {
        ls.iter().fold((0.0, 0.0), |e, l| {
            let (dphi, drho) = (angle_err(l.phi, truth.0).abs(), (l.rho - truth.1).abs());
            (f64::max(e.0, dphi), f64::max(e.1, drho))
        })
    }

    /// A wall ahead on the right, 8 m from the start, at 45° to the heading (30°): `n·x = d`.
    /// Oblique, so that forward motion moves it in the scan as much as sideways motion does.
    fn facade() -> (Vec3, f64) {
        let a = 75f64.to_radians();
        (Vec3::new(a.cos(), a.sin(), 0.0), 8.0)
    }

    /// Sweep, correct with `m` and with `m` of each sign flipped: the errors (Δφ, Δρ) of the raw
    /// line, the refitted one, the end points moved, and the two wrongly corrected ones.
    fn errors(pitch_deg: f64, m: &Motion) -> [(f64, f64); 5] {
        let (ext, sweep) = setup(pitch_deg);
        let (n, d) = facade();
        let truth = true_line(&ext, m, &n, d);
        let raw = swept_lines(&sweep, &ext, m, &n, d);
        let with = |f: &dyn Fn(&ExtractedLine) -> ExtractedLine| {
            error(&raw.iter().map(f).collect::<Vec<_>>(), truth)
        };
        let fix = |m: &Motion| with(&|l| correct_line(l, &sweep, m, &ext));
        [
            error(&raw, truth),
            fix(m),
            with(&|l| end_points_moved(l, &sweep, m, &ext)),
            fix(&Motion { v_i: -m.v_i, ..*m }),
            fix(&Motion {
                omega_i: -m.omega_i,
                ..*m
            }),
        ]
    }

    fn assert_wrong(e: (f64, f64), what: &str) {
        assert!(e.0 > 1e-3 || e.1 > 0.05, "{what} passed: {e:?}");
    }

    #[test]
    fn refit_line_is_the_true_wall_where_moving_the_end_points_is_not() {
        // level scan plane, planar motion: 15 m/s with sideslip, turning at 0.4 rad/s; the
        // wall's 25 m seen over the whole 50 ms sweep are bent by 0.4 m (and broken in two)
        let m = Motion {
            v_i: Vec3::new(15.0, 0.3, 0.0),
            omega_i: Vec3::new(0.0, 0.0, 0.4),
        };
        let [raw, fixed, ends, flip_v, flip_w] = errors(0.0, &m);
        eprintln!("level: raw {raw:?}, refit {fixed:?}, end points {ends:?}");
        assert!(
            raw.0 > 1e-2 || raw.1 > 0.1,
            "the sweep must distort: {raw:?}"
        );
        // measured: refit 0.18 mrad / 2.2–2.4 mm, end points 1.5 mrad / 2.4–2.5 cm
        assert!(fixed.0 < 3e-4 && fixed.1 < 4e-3, "refit: {fixed:?}");
        assert!(
            fixed.0 < 0.2 * ends.0 && fixed.1 < 0.2 * ends.1,
            "refit {fixed:?} vs end points {ends:?}"
        );
        assert_wrong(flip_v, "v flipped");
        assert_wrong(flip_w, "ω flipped");
    }

    #[test]
    fn tilted_scanner_in_3d_motion_is_corrected_to_the_out_of_plane_approximation() {
        // the urban-canyon scanner (pitched 2°), climbing, rolling and pitching: the moved
        // points are off L's scan plane by millimetres, dropped along z_L (the module's limit)
        let m = Motion {
            v_i: Vec3::new(15.0, 0.3, -0.2),
            omega_i: Vec3::new(0.05, -0.02, 0.4),
        };
        let [raw, fixed, ends, flip_v, flip_w] = errors(2.0, &m);
        eprintln!("tilted: raw {raw:?}, refit {fixed:?}, end points {ends:?}");
        assert!(
            raw.0 > 1e-2 || raw.1 > 0.1,
            "the sweep must distort: {raw:?}"
        );
        // measured: refit 0.18 mrad / 2.2–2.4 mm, end points 1.5 mrad / 2.4–2.5 cm
        assert!(fixed.0 < 3e-4 && fixed.1 < 4e-3, "refit: {fixed:?}");
        assert!(
            fixed.0 < 0.2 * ends.0 && fixed.1 < 0.2 * ends.1,
            "refit {fixed:?} vs end points {ends:?}"
        );
        assert_wrong(flip_v, "v flipped");
        assert_wrong(flip_w, "ω flipped");
    }

    #[test]
    fn refit_covariance_is_carried_by_the_refit_jacobian() {
        // J of the map χ ↦ χ' predicts the corrected line of a perturbed input line (at the
        // scale of a line's 1σ and beyond) and is near the rigid frame change at mid sweep
        let (ext, sweep) = setup(2.0);
        let m = Motion {
            v_i: Vec3::new(15.0, 0.3, -0.2),
            omega_i: Vec3::new(0.05, -0.02, 0.4),
        };
        let (n, d) = facade();
        let raw = swept_lines(&sweep, &ext, &m, &n, d)[0];
        let beams = beams_of(&raw.endpoints, &sweep, &m, &ext);
        let w: Vec<f64> = beams.iter().map(|b| weight(raw.phi, &b.u)).collect();
        let out = refit(raw.phi, raw.rho, &beams, &w).unwrap();
        let j = refit_jacobian((raw.phi, raw.rho), out, &beams, &w).unwrap();
        for dx in [
            Vector2::new(2e-3, 0.0),
            Vector2::new(0.0, 0.03),
            Vector2::new(-1e-3, 0.02),
        ] {
            let moved = refit(raw.phi + dx.x, raw.rho + dx.y, &beams, &w).unwrap();
            let seen = Vector2::new(wrap_angle(moved.0 - out.0), moved.1 - out.1);
            let lin = j * dx;
            assert!(
                (seen - lin).norm() < 0.01 * dx.norm(),
                "{seen} vs J δχ {lin}"
            );
        }
        let rigid = end_points_moved(&raw, &sweep, &m, &ext).cov;
        let fixed = correct_line(&raw, &sweep, &m, &ext).cov;
        assert!(
            (fixed - rigid).norm() < 0.05 * rigid.norm(),
            "{fixed} vs {rigid}"
        );
        assert!(
            (j - Matrix2::identity()).norm() > 1e-3,
            "the motion must matter: {j}"
        );
    }

    #[test]
    fn instantaneous_scan_or_off_is_an_exact_no_op() {
        let (ext, mut sweep) = setup(2.0);
        let m = Motion {
            v_i: Vec3::new(15.0, 0.0, 0.0),
            omega_i: Vec3::new(0.0, 0.0, 0.4),
        };
        let n = Vec3::new(0.0, 1.0, 0.0);
        let raw = swept_lines(&sweep, &ext, &m, &n, 8.0)[0];
        let off = deskew(vec![raw], &sweep, Deskew::Off, &m, &ext);
        assert_eq!(off, vec![raw]);
        sweep.time_increment_ns = 0;
        let instant = deskew(vec![raw], &sweep, Deskew::Ins, &m, &ext);
        assert_eq!(instant, vec![raw]);
    }

    #[test]
    fn beam_of_wraps_and_clamps_to_the_span() {
        let (_, sweep) = setup(0.0);
        assert!((sweep.beam_of([0.0, -1.0]) - 0.0).abs() < 1e-9);
        assert!((sweep.beam_of([1.0, 0.0]) - 180.0).abs() < 1e-9);
        assert!((sweep.beam_of([0.0, 1.0]) - 360.0).abs() < 1e-9);
        // just outside the first beam (a projected end point): the first beam, not the last
        assert_eq!(sweep.beam_of([-1e-3, -1.0]), 0.0);
        assert_eq!(sweep.beam_of([-1e-3, 1.0]), 360.0);
        let full = Sweep {
            angle_min: -std::f64::consts::PI,
            angle_increment: TAU / 720.0,
            beams: 720,
            time_increment_ns: 1000,
        };
        assert!((full.beam_of([-1.0, -1e-12]) - 0.0).abs() < 1e-6);
        assert!((full.beam_of([1.0, 0.0]) - 360.0).abs() < 1e-9);
    }
}
