//! A C² drive with exact kinematics: geometry in arc length σ (heading, grade, bumps), speed in
//! time (constant pieces and quintic ramps), so position, velocity, attitude, angular rate and
//! specific force are all analytic (position by 5-point Gauss–Legendre on 1 m cells, exact to
//! rounding for these smooth integrands).

use crate::conventions::{from_yaw_pitch_roll, gravity_g, Quat, Vec3};
use serde::{Deserialize, Serialize};

/// One piece of the drive, in driving order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Segment {
    /// Drive straight for `length_m`, cruising at `speed_mps`; speed changes happen inside it.
    Straight { length_m: f64, speed_mps: f64 },
    /// Change heading by `angle_deg` (positive = right, clockwise seen from above) over
    /// `length_m` of arc, at constant `speed_mps`.
    Turn {
        angle_deg: f64,
        length_m: f64,
        speed_mps: f64,
    },
    /// Stand still for `duration_s`.
    Stop { duration_s: f64 },
}

/// A smooth change of road grade to `grade_pct` over `length_m`, starting at `at_m` of arc.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grade {
    pub at_m: f64,
    pub length_m: f64,
    pub grade_pct: f64,
}

/// A bump: the body pitches and rolls by up to `pitch_deg`, `roll_deg` over `length_m` from `at_m`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bump {
    pub at_m: f64,
    pub length_m: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriveSpec {
    /// Start position of the IMU in G (NED, m).
    pub start_ned_m: [f64; 3],
    /// Start heading (deg from north towards east).
    pub start_heading_deg: f64,
    /// Peak longitudinal acceleration of speed ramps (m/s²).
    #[serde(default = "default_accel")]
    pub max_accel_mps2: f64,
    #[serde(rename = "segment")]
    pub segments: Vec<Segment>,
    #[serde(default, rename = "grade")]
    pub grades: Vec<Grade>,
    #[serde(default, rename = "bump")]
    pub bumps: Vec<Bump>,
}

fn default_accel() -> f64 {
    1.5
}

/// Quintic smoothstep and its derivatives and integral: C² at both ends.
fn s5(u: f64) -> (f64, f64, f64) {
    let u = u.clamp(0.0, 1.0);
    let (u2, u3) = (u * u, u * u * u);
    (
        u3 * (10.0 - 15.0 * u + 6.0 * u2),
        30.0 * u2 * (1.0 - u) * (1.0 - u),
        60.0 * u * (1.0 - u) * (1.0 - 2.0 * u),
    )
}

fn s5_integral(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u.powi(4) * (2.5 - 3.0 * u + u * u)
}

/// Normalized bump shape `sin(2πu) sin²(πu)` (peak 1) and its first derivative: C² at both ends.
fn bump_shape(u: f64) -> (f64, f64) {
    if !(0.0..=1.0).contains(&u) {
        return (0.0, 0.0);
    }
    const PEAK: f64 = 0.649_519_052_838_329; // max of sin(2πu) sin²(πu) = 3√3/8
    let tp = std::f64::consts::TAU;
    let (s1, c1) = (std::f64::consts::PI * u).sin_cos();
    let (s2, c2) = (tp * u).sin_cos();
    (
        s2 * s1 * s1 / PEAK,
        tp * (c2 * s1 * s1 + s2 * s1 * c1) / PEAK,
    )
}

#[derive(Debug, Clone, Copy)]
struct GeoPiece {
    sigma0: f64,
    len: f64,
    psi0: f64,
    dpsi: f64,
}

#[derive(Debug, Clone, Copy)]
struct SpeedPiece {
    t0: f64,
    dur: f64,
    sigma0: f64,
    v0: f64,
    v1: f64,
}

/// A drive that cannot be driven as specified, by segment index (0-based, in file order).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriveError {
    #[error("drive max_accel_mps2 must be > 0, got {0}")]
    MaxAccel(f64),
    #[error("drive segment {0}: a straight needs length_m > 0 and 0 < speed_mps <= 40")]
    Straight(usize),
    #[error("drive segment {segment}: {length_m} m is too short to reach {speed_mps} m/s and slow to {exit_mps} m/s at {accel_mps2} m/s²")]
    TooShort {
        segment: usize,
        length_m: f64,
        speed_mps: f64,
        exit_mps: f64,
        accel_mps2: f64,
    },
    #[error("drive segment {0}: a turn needs length_m > 0 and must follow a straight that slows to its speed_mps")]
    Turn(usize),
    #[error("drive segment {0}: a stop needs duration_s > 0 and must follow a straight (which slows to 0), or start the drive")]
    Stop(usize),
    #[error("drive needs at least one straight")]
    NoStraight,
    #[error("drive grade {0}: needs length_m > 0 and |grade_pct| < 30")]
    Grade(usize),
    #[error("drive bump {0}: needs length_m > 0 and |pitch_deg|, |roll_deg| < 15")]
    Bump(usize),
}

/// The speed a straight slows to for what follows it: a turn's speed, 0 before a stop, else
/// its own cruise speed.
fn exit_speed(segs: &[Segment], k: usize, cruise_mps: f64) -> f64 {
    match segs.get(k + 1) {
        Some(Segment::Turn { speed_mps, .. }) => *speed_mps,
        Some(Segment::Stop { .. }) => 0.0,
        _ => cruise_mps,
    }
}

/// Grades sorted along the drive, each checked (index in file order).
fn checked_grades(grades: &[Grade]) -> Result<Vec<Grade>, DriveError> {
    for (i, g) in grades.iter().enumerate() {
        if !(g.length_m > 0.0 && g.grade_pct.abs() < 30.0) {
            return Err(DriveError::Grade(i));
        }
    }
    let mut sorted = grades.to_vec();
    sorted.sort_by(|a, b| a.at_m.total_cmp(&b.at_m));
    Ok(sorted)
}

fn check_bumps(bumps: &[Bump]) -> Result<(), DriveError> {
    for (i, b) in bumps.iter().enumerate() {
        if !(b.length_m > 0.0 && b.pitch_deg.abs() < 15.0 && b.roll_deg.abs() < 15.0) {
            return Err(DriveError::Bump(i));
        }
    }
    Ok(())
}

/// The drive laid out so far: arc length σ, time t, speed v and heading ψ at its end.
struct Layout {
    geo: Vec<GeoPiece>,
    speed: Vec<SpeedPiece>,
    /// Arc-length intervals of straights (straights with only stops between them are one).
    straights: Vec<(f64, f64)>,
    sigma: f64,
    t: f64,
    v: f64,
    psi: f64,
    amax: f64,
}

impl Layout {
    fn new(psi0: f64, amax: f64) -> Layout {
        Layout {
            geo: Vec::new(),
            speed: Vec::new(),
            straights: Vec::new(),
            sigma: 0.0,
            t: 0.0,
            v: 0.0,
            psi: psi0,
            amax,
        }
    }

    /// Duration of a quintic ramp between two speeds at peak acceleration `amax`.
    fn ramp_s(&self, v0: f64, v1: f64) -> f64 {
        1.875 * (v1 - v0).abs() / self.amax
    }

    /// A straight: ramp from the current speed to `cruise`, cruise, ramp to `exit`.
    fn straight(&mut self, k: usize, len: f64, cruise: f64, exit: f64) -> Result<(), DriveError> {
        if !(len > 0.0 && cruise > 0.0 && cruise <= 40.0) {
            return Err(DriveError::Straight(k));
        }
        let (tu, td) = (self.ramp_s(self.v, cruise), self.ramp_s(cruise, exit));
        let (du, dd) = (tu * (self.v + cruise) / 2.0, td * (cruise + exit) / 2.0);
        let cruise_len = len - du - dd;
        if cruise_len < 0.0 {
            return Err(DriveError::TooShort {
                segment: k,
                length_m: len,
                speed_mps: cruise,
                exit_mps: exit,
                accel_mps2: self.amax,
            });
        }
        self.push_geo(len, 0.0);
        match self.straights.last_mut() {
            Some(last) if last.1 == self.sigma => last.1 = self.sigma + len,
            _ => self.straights.push((self.sigma, self.sigma + len)),
        }
        let mut s = self.sigma;
        for (dur, v0, v1, dist) in [
            (tu, self.v, cruise, du),
            (cruise_len / cruise, cruise, cruise, cruise_len),
            (td, cruise, exit, dd),
        ] {
            if dur > 0.0 {
                self.push_speed(dur, s, v0, v1);
                s += dist;
            }
        }
        self.sigma += len;
        self.v = exit;
        Ok(())
    }

    /// A turn at constant speed, which the previous straight slowed to.
    fn turn(&mut self, k: usize, angle_deg: f64, len: f64, v: f64) -> Result<(), DriveError> {
        if !(len > 0.0 && v > 0.0) || (self.v - v).abs() > 1e-9 {
            return Err(DriveError::Turn(k));
        }
        let dpsi = angle_deg.to_radians();
        self.push_geo(len, dpsi);
        self.push_speed(len / v, self.sigma, self.v, self.v);
        self.sigma += len;
        self.psi += dpsi;
        Ok(())
    }

    /// Standing still, at the start or after a straight that slowed to 0.
    fn stop(&mut self, k: usize, duration_s: f64) -> Result<(), DriveError> {
        if !(duration_s > 0.0) || self.v != 0.0 {
            return Err(DriveError::Stop(k));
        }
        self.push_speed(duration_s, self.sigma, 0.0, 0.0);
        Ok(())
    }

    fn push_geo(&mut self, len: f64, dpsi: f64) {
        self.geo.push(GeoPiece {
            sigma0: self.sigma,
            len,
            psi0: self.psi,
            dpsi,
        });
    }

    /// A speed piece from now, advancing time.
    fn push_speed(&mut self, dur: f64, sigma0: f64, v0: f64, v1: f64) {
        self.speed.push(SpeedPiece {
            t0: self.t,
            dur,
            sigma0,
            v0,
            v1,
        });
        self.t += dur;
    }
}

/// The exact truth at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Kinematics {
    pub sigma: f64,
    pub p_g_i: Vec3,
    pub v_g_i: Vec3,
    pub q_g_i: Quat,
    /// ^I ω_GI (rad/s).
    pub omega_i: Vec3,
    /// Specific force in I (m/s²): `R_ig (a − g)`.
    pub f_i: Vec3,
    pub speed: f64,
    pub heading: f64,
    /// Road grade angle (rad, positive uphill).
    pub grade: f64,
}

#[derive(Debug, Clone)]
pub struct Trajectory {
    start: Vec3,
    geo: Vec<GeoPiece>,
    speed: Vec<SpeedPiece>,
    grades: Vec<Grade>,
    bumps: Vec<Bump>,
    /// Position at σ = k metres.
    table: Vec<Vec3>,
    total_len: f64,
    pub duration_s: f64,
    gravity: f64,
    /// Arc-length intervals of the straight segments (for placing façades).
    pub straights: Vec<(f64, f64)>,
}

impl Trajectory {
    /// Lay out the drive's segments (geometry in σ, speed in time), check its grades and
    /// bumps, and tabulate position at every metre of arc.
    pub fn new(spec: &DriveSpec, gravity: f64) -> Result<Self, DriveError> {
        let amax = spec.max_accel_mps2;
        if !(amax > 0.0) {
            return Err(DriveError::MaxAccel(amax));
        }
        let mut lay = Layout::new(spec.start_heading_deg.to_radians(), amax);
        let segs = &spec.segments;
        for (k, seg) in segs.iter().enumerate() {
            match *seg {
                Segment::Straight {
                    length_m,
                    speed_mps,
                } => lay.straight(k, length_m, speed_mps, exit_speed(segs, k, speed_mps))?,
                Segment::Turn {
                    angle_deg,
                    length_m,
                    speed_mps,
                } => lay.turn(k, angle_deg, length_m, speed_mps)?,
                Segment::Stop { duration_s } => lay.stop(k, duration_s)?,
            }
        }
        if lay.geo.is_empty() {
            return Err(DriveError::NoStraight);
        }
        let grades = checked_grades(&spec.grades)?;
        check_bumps(&spec.bumps)?;
        let mut tr = Trajectory {
            start: Vec3::from(spec.start_ned_m),
            geo: lay.geo,
            speed: lay.speed,
            grades,
            bumps: spec.bumps.clone(),
            table: Vec::new(),
            total_len: lay.sigma,
            duration_s: lay.t,
            gravity,
            straights: lay.straights,
        };
        tr.table = tr.position_table();
        Ok(tr)
    }

    /// Position at σ = 0, 1, 2, … m (and one past the end).
    fn position_table(&self) -> Vec<Vec3> {
        let n = self.total_len.ceil() as usize + 1;
        let mut table = Vec::with_capacity(n + 1);
        let mut p = self.start;
        table.push(p);
        for k in 0..n {
            p += self.integrate_tangent(k as f64, k as f64 + 1.0);
            table.push(p);
        }
        table
    }

    pub fn length_m(&self) -> f64 {
        self.total_len
    }

    /// Heading ψ and its first two σ-derivatives.
    fn heading(&self, sigma: f64) -> (f64, f64, f64) {
        let i = self
            .geo
            .partition_point(|g| g.sigma0 <= sigma)
            .saturating_sub(1);
        let g = &self.geo[i];
        if g.dpsi == 0.0 {
            return (g.psi0, 0.0, 0.0);
        }
        let (s, ds, dds) = s5((sigma - g.sigma0) / g.len);
        (
            g.psi0 + g.dpsi * s,
            g.dpsi * ds / g.len,
            g.dpsi * dds / (g.len * g.len),
        )
    }

    /// Grade angle γ (positive uphill) and dγ/dσ.
    fn grade(&self, sigma: f64) -> (f64, f64) {
        let (mut gam, mut dg) = (0.0, 0.0);
        for g in &self.grades {
            if sigma < g.at_m {
                break;
            }
            let target = (g.grade_pct / 100.0).atan();
            let (s, ds, _) = s5((sigma - g.at_m) / g.length_m);
            let start = gam;
            gam = start + (target - start) * s;
            dg = (target - start) * ds / g.length_m;
        }
        (gam, dg)
    }

    /// Bump pitch and roll (rad) and their σ-derivatives.
    fn bump(&self, sigma: f64) -> (f64, f64, f64, f64) {
        let (mut p, mut dp, mut r, mut dr) = (0.0, 0.0, 0.0, 0.0);
        for b in &self.bumps {
            let (s, ds) = bump_shape((sigma - b.at_m) / b.length_m);
            p += b.pitch_deg.to_radians() * s;
            dp += b.pitch_deg.to_radians() * ds / b.length_m;
            r += b.roll_deg.to_radians() * s;
            dr += b.roll_deg.to_radians() * ds / b.length_m;
        }
        (p, dp, r, dr)
    }

    fn tangent(&self, sigma: f64) -> Vec3 {
        let (psi, _, _) = self.heading(sigma);
        let (gam, _) = self.grade(sigma);
        Vec3::new(gam.cos() * psi.cos(), gam.cos() * psi.sin(), -gam.sin())
    }

    fn integrate_tangent(&self, a: f64, b: f64) -> Vec3 {
        const X: [f64; 5] = [
            0.0,
            -0.538_469_310_105_683,
            0.538_469_310_105_683,
            -0.906_179_845_938_664,
            0.906_179_845_938_664,
        ];
        const W: [f64; 5] = [
            0.568_888_888_888_889,
            0.478_628_670_499_366,
            0.478_628_670_499_366,
            0.236_926_885_056_189,
            0.236_926_885_056_189,
        ];
        let (m, h) = (0.5 * (a + b), 0.5 * (b - a));
        let mut acc = Vec3::zeros();
        for k in 0..5 {
            acc += self.tangent(m + h * X[k]) * W[k];
        }
        acc * h
    }

    /// Position of the IMU at arc length σ.
    pub fn position_at_sigma(&self, sigma: f64) -> Vec3 {
        let sigma = sigma.clamp(0.0, self.total_len);
        let k = (sigma.floor() as usize).min(self.table.len() - 1);
        self.table[k] + self.integrate_tangent(k as f64, sigma)
    }

    /// Heading (rad) at arc length σ.
    pub fn heading_at_sigma(&self, sigma: f64) -> f64 {
        self.heading(sigma).0
    }

    /// Arc length, speed and acceleration at time `t` (s).
    fn progress(&self, t: f64) -> (f64, f64, f64) {
        let i = self.speed.partition_point(|p| p.t0 <= t).saturating_sub(1);
        let p = &self.speed[i];
        let tau = ((t - p.t0) / p.dur).clamp(0.0, 1.0);
        let (s, ds, _) = s5(tau);
        let dv = p.v1 - p.v0;
        (
            p.sigma0 + p.v0 * tau * p.dur + dv * p.dur * s5_integral(tau),
            p.v0 + dv * s,
            dv * ds / p.dur,
        )
    }

    /// The exact kinematics at time `t` (s), clamped to the drive.
    pub fn at(&self, t: f64) -> Kinematics {
        let t = t.clamp(0.0, self.duration_s);
        let (sigma, v, vdot) = self.progress(t);
        let (psi, dpsi, _) = self.heading(sigma);
        let (gam, dgam) = self.grade(sigma);
        let (bp, dbp, br, dbr) = self.bump(sigma);
        let (pitch, roll) = (gam + bp, br);
        let u = Vec3::new(gam.cos() * psi.cos(), gam.cos() * psi.sin(), -gam.sin());
        let du = Vec3::new(-gam.sin() * psi.cos(), -gam.sin() * psi.sin(), -gam.cos()) * dgam
            + Vec3::new(-gam.cos() * psi.sin(), gam.cos() * psi.cos(), 0.0) * dpsi;
        let a_g = u * vdot + du * (v * v);
        let q = from_yaw_pitch_roll(psi, pitch, roll);
        let (yd, pd, rd) = (dpsi * v, (dgam + dbp) * v, dbr * v);
        // ZYX Euler-rate kinematics
        let omega = Vec3::new(
            rd - yd * pitch.sin(),
            pd * roll.cos() + yd * roll.sin() * pitch.cos(),
            -pd * roll.sin() + yd * roll.cos() * pitch.cos(),
        );
        let f_i = q.inverse() * (a_g - gravity_g(self.gravity));
        Kinematics {
            sigma,
            p_g_i: self.position_at_sigma(sigma),
            v_g_i: u * v,
            q_g_i: q,
            omega_i: omega,
            f_i,
            speed: v,
            heading: psi,
            grade: gam,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::STANDARD_GRAVITY;
    use crate::ins::{propagate, ImuSample, NavState};

    fn spec() -> DriveSpec {
        DriveSpec {
            start_ned_m: [100.0, -50.0, 0.0],
            start_heading_deg: 30.0,
            max_accel_mps2: 2.0,
            segments: vec![
                Segment::Stop { duration_s: 2.0 },
                Segment::Straight {
                    length_m: 160.0,
                    speed_mps: 10.0,
                },
                Segment::Turn {
                    angle_deg: 90.0,
                    length_m: 20.0,
                    speed_mps: 5.0,
                },
                Segment::Straight {
                    length_m: 90.0,
                    speed_mps: 8.0,
                },
                Segment::Turn {
                    angle_deg: -90.0,
                    length_m: 25.0,
                    speed_mps: 6.0,
                },
                Segment::Straight {
                    length_m: 60.0,
                    speed_mps: 9.0,
                },
            ],
            grades: vec![
                Grade {
                    at_m: 30.0,
                    length_m: 40.0,
                    grade_pct: 4.0,
                },
                Grade {
                    at_m: 150.0,
                    length_m: 30.0,
                    grade_pct: -2.0,
                },
            ],
            bumps: vec![
                Bump {
                    at_m: 60.0,
                    length_m: 4.0,
                    pitch_deg: 2.5,
                    roll_deg: 1.5,
                },
                Bump {
                    at_m: 170.0,
                    length_m: 3.0,
                    pitch_deg: -2.0,
                    roll_deg: 2.5,
                },
            ],
        }
    }

    /// Integrating the exact ω and f with the INS mechanization reproduces the exact truth:
    /// the IMU synthesis and the trajectory agree, including turns, grade and bumps.
    #[test]
    fn exact_imu_reproduces_the_trajectory() {
        let tr = Trajectory::new(&spec(), STANDARD_GRAVITY).unwrap();
        let k0 = tr.at(0.0);
        let mut x = NavState {
            t_ns: 0,
            p_g_i: k0.p_g_i,
            v_g_i: k0.v_g_i,
            q_g_i: k0.q_g_i,
            b_a: Vec3::zeros(),
            b_g: Vec3::zeros(),
        };
        let dt_ns = 2_500_000; // 400 Hz
        let sample = |k: i64| {
            let kin = tr.at(k as f64 * 2.5e-3);
            ImuSample {
                t_ns: k * dt_ns,
                gyro: kin.omega_i,
                accel: kin.f_i,
            }
        };
        let n = (tr.duration_s / 2.5e-3) as i64;
        let mut worst: f64 = 0.0;
        for k in 0..n {
            x = propagate(&x, &sample(k), &sample(k + 1), STANDARD_GRAVITY);
            if k % 400 == 0 {
                worst = worst.max((x.p_g_i - tr.at((k + 1) as f64 * 2.5e-3).p_g_i).norm());
            }
        }
        let kn = tr.at(n as f64 * 2.5e-3);
        assert!(
            (x.p_g_i - kn.p_g_i).norm() < 0.05,
            "final position error {}",
            (x.p_g_i - kn.p_g_i).norm()
        );
        assert!(x.q_g_i.angle_to(&kn.q_g_i) < 1e-4);
        assert!(worst < 0.05, "{worst}");
        assert!(tr.duration_s > 40.0);
    }

    #[test]
    fn kinematics_are_consistent_with_finite_differences() {
        let tr = Trajectory::new(&spec(), STANDARD_GRAVITY).unwrap();
        for &t in &[3.0, 8.0, 14.0, 17.5, 21.0, 25.0, 30.0] {
            let h = 1e-4;
            let (a, b, c) = (tr.at(t - h), tr.at(t), tr.at(t + h));
            let v_fd = (c.p_g_i - a.p_g_i) / (2.0 * h);
            assert!((v_fd - b.v_g_i).norm() < 1e-5, "t {t}: v");
            let acc_fd = (c.v_g_i - a.v_g_i) / (2.0 * h);
            let f = b.q_g_i * b.f_i + gravity_g(STANDARD_GRAVITY);
            assert!((acc_fd - f).norm() < 1e-4, "t {t}: a {acc_fd:?} vs {f:?}");
            let w_fd = (b.q_g_i.inverse() * c.q_g_i).scaled_axis() / h;
            assert!((w_fd - b.omega_i).norm() < 1e-3, "t {t}: ω");
        }
    }

    #[test]
    fn bad_drives_are_rejected() {
        let mut s = spec();
        s.segments[1] = Segment::Straight {
            length_m: 10.0,
            speed_mps: 12.0,
        };
        assert!(Trajectory::new(&s, STANDARD_GRAVITY).is_err());
        let mut s = spec();
        s.segments.insert(2, Segment::Stop { duration_s: 1.0 });
        assert!(Trajectory::new(&s, STANDARD_GRAVITY).is_err());
    }
}
