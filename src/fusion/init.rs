//! Self-alignment from the data alone: roll, pitch and the gyro bias from a standstill, heading
//! from GNSS once the car moves, position from GNSS, with an initial covariance that says what
//! the alignment really knows.
//!
//! Heading is found by fitting the dead-reckoned antenna track (levelled, yaw 0, from the end of
//! the standstill) to the GNSS fixes over the first seconds of motion: a 2D Procrustes fit
//! `g_k ≈ c + R(ψ) d_k`. Its 1σ is `σ_h / √Σ|d_k − d̄|²`, so the start waits until the car has
//! moved far enough for the fit to be good to `max_heading_sigma_deg`; the EKF refines it.
//!
//! Levelling at rest (eqn 2 with `a = 0`) makes `R̂ (f + b_a) = −g`: a horizontal accelerometer
//! bias is indistinguishable from tilt. The initial covariance carries exactly that coupling:
//! `δθ_x = (R̂ δb_a)_y / g`, `δθ_y = −(R̂ δb_a)_x / g`, so the filter can separate the two later.
//! The gyro then turns the levelled attitude for the seconds of dead reckoning before the start:
//! its bias error (`δθ̇ = −R δb_g`, eqn 15) and its white noise add tilt that no accelerometer
//! bias explains. Without them `g δθ + R δb_a` would start exactly known, a direction of zero
//! variance that the first walls (or a bump seen by them) turn into a confident wrong pitch.

use crate::conventions::{
    dt_s, exp_so3, from_yaw_pitch_roll, idx, skew, yaw_pitch_roll, Mat3, Quat, TimeNs, Vec3,
};
use crate::fusion::GnssFix;
use crate::ins::error_model::Mat15;
use crate::ins::{propagate, ImuSample, NavState};
use nalgebra::SMatrix;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// How a run gets its initial state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InitMode {
    /// The log's header carries an initial estimate and its 1σ (the shipped scenarios: the
    /// truth perturbed by the `[init]` 1σ).
    Given,
    /// From the data only: standstill levelling, GNSS heading, or a map search.
    #[default]
    #[serde(rename = "self")]
    SelfAlign,
}

impl std::str::FromStr for InitMode {
    type Err = UnknownInitMode;
    fn from_str(s: &str) -> Result<InitMode, UnknownInitMode> {
        match s {
            "given" => Ok(InitMode::Given),
            "self" => Ok(InitMode::SelfAlign),
            _ => Err(UnknownInitMode(s.to_string())),
        }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("init mode '{0}': use given or self")]
pub struct UnknownInitMode(String);

/// Alignment parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlignConfig {
    /// Samples judged together for "at rest" (s).
    pub window_s: f64,
    /// At rest: every gyro axis within this of the window mean, and the window's mean rate
    /// below `rest_gyro_rps` (rad/s); the accelerometer within `rest_accel_mps2` of its mean.
    pub rest_gyro_rps: f64,
    pub rest_accel_mps2: f64,
    /// Shortest standstill that levels (s).
    pub min_standstill_s: f64,
    /// Start once the heading fit is good to `tight_heading_sigma_deg` (deg, 1σ), or to
    /// `max_heading_sigma_deg` once the car has moved for `tight_wait_s` (s): a longer fit is
    /// better, and the EKF refines the heading only when the car accelerates or sees walls.
    pub max_heading_sigma_deg: f64,
    pub tight_heading_sigma_deg: f64,
    pub tight_wait_s: f64,
    /// 1σ of the dead-reckoned velocity at the start beyond the tilt and heading it was turned
    /// by (those are carried exactly): accelerometer noise and gyro-bias error over the
    /// seconds of the fit (m/s).
    pub velocity_sigma_floor_mps: f64,
}

impl Default for AlignConfig {
    fn default() -> Self {
        Self {
            window_s: 0.5,
            rest_gyro_rps: 0.01,
            rest_accel_mps2: 0.08,
            min_standstill_s: 1.0,
            max_heading_sigma_deg: 1.0,
            velocity_sigma_floor_mps: 0.05,
            tight_heading_sigma_deg: 0.25,
            tight_wait_s: 6.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AlignError {
    #[error("align config field {0} must be finite and > 0")]
    BadConfig(&'static str),
}

impl AlignConfig {
    pub fn validate(&self) -> Result<(), AlignError> {
        for (name, v) in [
            ("window_s", self.window_s),
            ("rest_gyro_rps", self.rest_gyro_rps),
            ("rest_accel_mps2", self.rest_accel_mps2),
            ("min_standstill_s", self.min_standstill_s),
            ("max_heading_sigma_deg", self.max_heading_sigma_deg),
            ("tight_heading_sigma_deg", self.tight_heading_sigma_deg),
            ("tight_wait_s", self.tight_wait_s),
            ("velocity_sigma_floor_mps", self.velocity_sigma_floor_mps),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(AlignError::BadConfig(name));
            }
        }
        Ok(())
    }
}

/// What the alignment knows a priori: the sensors' turn-on bias 1σ, the GNSS lever arm, gravity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignPriors {
    pub accel_bias_sigma: f64,
    pub gyro_bias_sigma: f64,
    pub gyro_noise: f64,
    pub gnss_lever_arm: Vec3,
    pub gravity: f64,
}

/// A levelled standstill: attitude with yaw 0, gyro bias, and how long it was averaged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Level {
    pub q_h_i: Quat,
    pub b_g: Vec3,
    pub duration_s: f64,
}

/// The result: a state and its covariance at the time of a GNSS fix (already used).
#[derive(Debug, Clone, PartialEq)]
pub struct Aligned {
    pub state: NavState,
    pub cov: Mat15,
    pub heading_sigma_rad: f64,
    /// The end of the standstill (the car started moving).
    pub moving_since_ns: TimeNs,
}

#[derive(Debug, Clone, Default)]
struct Sums {
    n: u64,
    accel: Vec3,
    gyro: Vec3,
    t0: Option<TimeNs>,
    t1: TimeNs,
}

impl Sums {
    fn add(&mut self, s: &ImuSample) {
        self.n += 1;
        self.accel += s.accel;
        self.gyro += s.gyro;
        self.t0.get_or_insert(s.t_ns);
        self.t1 = s.t_ns;
    }

    fn duration_s(&self) -> f64 {
        self.t0.map_or(0.0, |t0| dt_s(t0, self.t1))
    }

    /// Roll and pitch from the mean specific force, yaw 0; gyro bias from the mean rate.
    fn level(&self) -> Level {
        let f = self.accel / self.n as f64;
        // at rest f = R̂ᵀ (−g ẑ): roll = atan2(−f_y, −f_z), pitch = atan2(f_x, √(f_y² + f_z²))
        let roll = (-f.y).atan2(-f.z);
        let pitch = f.x.atan2((f.y * f.y + f.z * f.z).sqrt());
        Level {
            q_h_i: from_yaw_pitch_roll(0.0, pitch, roll),
            b_g: self.gyro / self.n as f64,
            duration_s: self.duration_s(),
        }
    }
}

/// One (GNSS antenna fix, dead-reckoned antenna position in H) pair of the heading fit.
#[derive(Debug, Clone, Copy)]
struct Pair {
    g: [f64; 2],
    d: [f64; 2],
}

/// Heading `ψ` and offset `c` of `g ≈ c + R(ψ) d`, with `Σ|d − d̄|²` (m²).
fn procrustes(pairs: &[Pair]) -> (f64, [f64; 2], f64) {
    let n = pairs.len().max(1) as f64;
    let mean = |f: &dyn Fn(&Pair) -> [f64; 2]| {
        let s = pairs.iter().fold([0.0, 0.0], |a, p| {
            let v = f(p);
            [a[0] + v[0], a[1] + v[1]]
        });
        [s[0] / n, s[1] / n]
    };
    let (gm, dm) = (mean(&|p| p.g), mean(&|p| p.d));
    let (mut dot, mut cross, mut spread) = (0.0, 0.0, 0.0);
    for p in pairs {
        let (dx, dy) = (p.d[0] - dm[0], p.d[1] - dm[1]);
        let (gx, gy) = (p.g[0] - gm[0], p.g[1] - gm[1]);
        dot += dx * gx + dy * gy;
        cross += dx * gy - dy * gx;
        spread += dx * dx + dy * dy;
    }
    let psi = cross.atan2(dot);
    let (s, c) = psi.sin_cos();
    let off = [
        gm[0] - (c * dm[0] - s * dm[1]),
        gm[1] - (s * dm[0] + c * dm[1]),
    ];
    (psi, off, spread)
}

#[derive(Debug, Clone)]
enum Phase {
    /// Waiting for a standstill long enough to level.
    Resting,
    /// Levelled; dead reckoning in H since the car moved, collecting fit pairs.
    Moving {
        level: Level,
        dr: NavState,
    },
    Done,
}

/// The alignment state machine; feed it the time-ordered IMU samples and GNSS fixes.
#[derive(Debug, Clone)]
pub struct Aligner {
    cfg: AlignConfig,
    pri: AlignPriors,
    window: VecDeque<ImuSample>,
    rest: Sums,
    phase: Phase,
    last_imu: Option<ImuSample>,
    moving_since: TimeNs,
    /// GNSS fixes at rest (dead-reckoned position 0) and while moving.
    pairs: Vec<Pair>,
    rest_fixes: Vec<GnssFix>,
    pending: VecDeque<GnssFix>,
    prev_dr: Option<NavState>,
}

impl Aligner {
    pub fn new(cfg: AlignConfig, pri: AlignPriors) -> Self {
        Self {
            cfg,
            pri,
            window: VecDeque::new(),
            rest: Sums::default(),
            phase: Phase::Resting,
            last_imu: None,
            moving_since: 0,
            pairs: Vec::new(),
            rest_fixes: Vec::new(),
            pending: VecDeque::new(),
            prev_dr: None,
        }
    }

    /// The levelled standstill, once the car has started moving after one.
    pub fn level(&self) -> Option<Level> {
        match &self.phase {
            Phase::Moving { level, .. } => Some(*level),
            _ => None,
        }
    }

    /// The current standstill's levelling, while still at rest (for a map search at rest).
    pub fn level_at_rest(&self) -> Option<Level> {
        (matches!(self.phase, Phase::Resting)
            && self.rest.duration_s() >= self.cfg.min_standstill_s)
            .then(|| self.rest.level())
    }

    fn window_is_rest(&self) -> bool {
        let n = self.window.len() as f64;
        let (ma, mg) = self
            .window
            .iter()
            .fold((Vec3::zeros(), Vec3::zeros()), |a, s| {
                (a.0 + s.accel / n, a.1 + s.gyro / n)
            });
        mg.norm() < self.cfg.rest_gyro_rps
            && self.window.iter().all(|s| {
                (s.accel - ma).amax() < self.cfg.rest_accel_mps2
                    && (s.gyro - mg).amax() < self.cfg.rest_gyro_rps
            })
    }

    /// Take one IMU sample.
    pub fn push_imu(&mut self, s: &ImuSample) {
        if self.last_imu.is_some_and(|p| s.t_ns <= p.t_ns) || !s.is_finite() {
            return;
        }
        match &mut self.phase {
            Phase::Done => {}
            Phase::Resting => self.push_rest(s),
            Phase::Moving { dr, .. } => {
                let prev = self.last_imu.expect("moving after samples");
                let next = propagate(dr, &prev, s, self.pri.gravity);
                self.prev_dr = Some(*dr);
                *dr = next;
            }
        }
        self.last_imu = Some(*s);
    }

    fn push_rest(&mut self, s: &ImuSample) {
        self.window.push_back(*s);
        let span = dt_s(self.window[0].t_ns, s.t_ns);
        if span < self.cfg.window_s {
            return;
        }
        if self.window_is_rest() {
            // the oldest sample is at rest for sure: it joins the standstill
            let old = self.window.pop_front().expect("non-empty");
            self.rest.add(&old);
            return;
        }
        if self.rest.duration_s() < self.cfg.min_standstill_s {
            // moving without a standstill before: wait for the next one
            self.rest = Sums::default();
            self.rest_fixes.clear();
            self.window.clear();
            return;
        }
        self.start_moving();
    }

    /// The standstill ended: level, and dead-reckon the window's samples in H.
    fn start_moving(&mut self) {
        let level = self.rest.level();
        let first = self.window[0];
        let mut dr = NavState {
            t_ns: first.t_ns,
            p_g_i: Vec3::zeros(),
            v_g_i: Vec3::zeros(),
            q_g_i: level.q_h_i,
            b_a: Vec3::zeros(),
            b_g: level.b_g,
        };
        let lever_h = level.q_h_i * self.pri.gnss_lever_arm;
        self.pairs = self
            .rest_fixes
            .iter()
            .map(|f| Pair {
                g: [f.p_g_ant.x, f.p_g_ant.y],
                d: [lever_h.x, lever_h.y],
            })
            .collect();
        for w in self.window.iter().collect::<Vec<_>>().windows(2) {
            dr = propagate(&dr, w[0], w[1], self.pri.gravity);
        }
        self.moving_since = first.t_ns;
        self.last_imu = self.window.back().copied();
        self.window.clear();
        self.prev_dr = None;
        self.phase = Phase::Moving { level, dr };
    }

    /// Take one GNSS fix (at or after the newest IMU sample); [`Aligner::poll`] uses it.
    pub fn push_gnss(&mut self, fix: &GnssFix) {
        if !(fix.p_g_ant.iter().all(|v| v.is_finite()) && fix.sigma_h > 0.0) {
            return;
        }
        match &self.phase {
            Phase::Resting => self.rest_fixes.push(*fix),
            Phase::Done => {}
            Phase::Moving { .. } => self.pending.push_back(*fix),
        }
    }

    /// Match pending fixes with the dead reckoning (call after each IMU sample); returns the
    /// alignment when it is ready.
    pub fn poll(&mut self) -> Option<Aligned> {
        let Phase::Moving { level, dr } = self.phase.clone() else {
            return None;
        };
        let prev = self.prev_dr?;
        while let Some(fix) = self.pending.front().copied() {
            if fix.t_ns > dr.t_ns {
                break;
            }
            self.pending.pop_front();
            if fix.t_ns < prev.t_ns {
                continue;
            }
            let d = self.dr_antenna_at(&prev, &dr, fix.t_ns);
            self.pairs.push(Pair {
                g: [fix.p_g_ant.x, fix.p_g_ant.y],
                d: [d.x, d.y],
            });
            if let Some(a) = self.try_align(&level, &prev, &dr, &fix) {
                self.phase = Phase::Done;
                return Some(a);
            }
        }
        None
    }

    /// The dead-reckoned antenna position in H at `t` (linear between two IMU steps).
    fn dr_antenna_at(&self, a: &NavState, b: &NavState, t: TimeNs) -> Vec3 {
        let s = if b.t_ns > a.t_ns {
            (t - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64
        } else {
            1.0
        };
        let pa = a.p_g_i + a.q_g_i * self.pri.gnss_lever_arm;
        let pb = b.p_g_i + b.q_g_i * self.pri.gnss_lever_arm;
        pa + (pb - pa) * s
    }

    fn try_align(
        &self,
        level: &Level,
        prev: &NavState,
        dr: &NavState,
        fix: &GnssFix,
    ) -> Option<Aligned> {
        if self.pairs.len() < 3 {
            return None;
        }
        let (psi, _, spread) = procrustes(&self.pairs);
        let sigma_psi = fix.sigma_h / spread.max(1e-12).sqrt();
        let waited = dt_s(self.moving_since, fix.t_ns) >= self.cfg.tight_wait_s;
        let limit = if waited {
            self.cfg.max_heading_sigma_deg
        } else {
            self.cfg.tight_heading_sigma_deg
        };
        if sigma_psi > limit.to_radians() {
            return None;
        }
        // the dead-reckoned state at the newest sample, rotated into G by ψ and placed by the fix
        let rz = exp_so3(&Vec3::new(0.0, 0.0, psi));
        let ant_fix_h = self.dr_antenna_at(prev, dr, fix.t_ns);
        let ant_now_h = dr.p_g_i + dr.q_g_i * self.pri.gnss_lever_arm;
        let q = rz * dr.q_g_i;
        let state = NavState {
            t_ns: dr.t_ns,
            p_g_i: fix.p_g_ant + rz * (ant_now_h - ant_fix_h) - q * self.pri.gnss_lever_arm,
            v_g_i: rz * dr.v_g_i,
            q_g_i: q,
            b_a: Vec3::zeros(),
            b_g: level.b_g,
        };
        let pos_sigma = Vec3::new(fix.sigma_h, fix.sigma_h, fix.sigma_v.max(fix.sigma_h));
        let cov = initial_cov(
            &self.pri,
            level,
            &state,
            &pos_sigma,
            sigma_psi,
            self.cfg.velocity_sigma_floor_mps,
            dt_s(self.moving_since, dr.t_ns),
        );
        Some(Aligned {
            state,
            cov,
            heading_sigma_rad: sigma_psi,
            moving_since_ns: self.moving_since,
        })
    }
}

/// `P₀ = J Σ Jᵀ` over the independent error sources (see the module doc): the accelerometer
/// bias and the tilt it was levelled into, heading and the velocity it turns, position, the
/// dead-reckoned velocity, the gyro bias averaged over the standstill.
///
/// `dead_reckoned_s` is how long the state was dead-reckoned from the standstill. Levelling
/// absorbs the horizontal accelerometer bias into tilt (the two cancel in eqn 2), but not the
/// component along gravity: it integrates into vertical velocity, `δv = −ẑẑᵀ R δb_a T`
/// (eqn 15's `∂δv̇/∂δb_a = −R`), 0.2 m/s after 7 s at a 0.03 m/s² bias. Over the same `T` the
/// gyro tilts the attitude, `δθ = −R δb_g T` plus a random walk of `σ_g √T`, and gravity
/// turns that tilt into velocity, `δv̇ = g ẑ × δθ` (≈ 0.3 mrad and 1 cm/s after 7 s).
pub fn initial_cov(
    pri: &AlignPriors,
    level: &Level,
    x: &NavState,
    pos_sigma: &Vec3,
    sigma_psi: f64,
    vel_sigma: f64,
    dead_reckoned_s: f64,
) -> Mat15 {
    // sources: δb_a (3), δψ (1), GNSS position (3), DR velocity (3), δb_g (3), gyro walk (3)
    const NS: usize = 16;
    let mut j = SMatrix::<f64, 15, NS>::zeros();
    let mut sig = SMatrix::<f64, NS, 1>::zeros();
    // accelerometer bias and the tilt it was levelled into, rotated from H into G
    let (psi, _, _) = yaw_pitch_roll(&x.q_g_i);
    let (_, pitch, roll) = yaw_pitch_roll(&level.q_h_i);
    let q_g_h = exp_so3(&Vec3::new(0.0, 0.0, psi));
    let r_h_i = from_yaw_pitch_roll(0.0, pitch, roll).to_rotation_matrix();
    let g = pri.gravity;
    let m = Mat3::new(0.0, 1.0 / g, 0.0, -1.0 / g, 0.0, 0.0, 0.0, 0.0, 0.0);
    let tilt = q_g_h.to_rotation_matrix().matrix() * m * r_h_i.matrix();
    j.fixed_view_mut::<3, 3>(idx::BA, 0)
        .copy_from(&Mat3::identity());
    j.fixed_view_mut::<3, 3>(idx::TH, 0).copy_from(&tilt);
    // the dead reckoning turned its velocity by the same tilt: δv = δθ × v̂
    let r_g_i = (q_g_h.to_rotation_matrix() * r_h_i).into_inner();
    let vertical = Vec3::z() * Vec3::z().transpose();
    j.fixed_view_mut::<3, 3>(idx::V, 0)
        .copy_from(&(-skew(&x.v_g_i) * tilt - vertical * r_g_i * dead_reckoned_s));
    sig.fixed_rows_mut::<3>(0).fill(pri.accel_bias_sigma);
    // heading: attitude about down, and the velocity it turns (δv = δθ × v̂)
    let ez = Vec3::z();
    j.fixed_view_mut::<3, 1>(idx::TH, 3).copy_from(&ez);
    j.fixed_view_mut::<3, 1>(idx::V, 3)
        .copy_from(&(-skew(&x.v_g_i) * ez));
    sig[3] = sigma_psi;
    // position from the fix
    j.fixed_view_mut::<3, 3>(idx::P, 4)
        .copy_from(&Mat3::identity());
    sig.fixed_rows_mut::<3>(4).copy_from(pos_sigma);
    j.fixed_view_mut::<3, 3>(idx::V, 7)
        .copy_from(&Mat3::identity());
    sig.fixed_rows_mut::<3>(7).fill(vel_sigma);
    // gyro bias averaged over the standstill (white noise) with the turn-on σ as a cap
    j.fixed_view_mut::<3, 3>(idx::BG, 10)
        .copy_from(&Mat3::identity());
    let sbg = (pri.gyro_noise / level.duration_s.max(1e-3).sqrt()).min(pri.gyro_bias_sigma);
    sig.fixed_rows_mut::<3>(10).fill(sbg);
    add_gyro_tilt(&mut j, &mut sig, &r_g_i, g, pri.gyro_noise, dead_reckoned_s);
    let js = j * SMatrix::<f64, NS, NS>::from_diagonal(&sig.component_mul(&sig));
    let p = js * j.transpose();
    (p + p.transpose()) * 0.5
}

/// The gyro's share of the tilt after `t` s of dead reckoning (see [`initial_cov`]): the bias
/// error (source columns 10–12) and the white-noise walk (13–15), each with the velocity that
/// gravity gives it (`∫ g ẑ × δθ dt`: `T²/2` for the bias ramp, `T/2` for the walk).
fn add_gyro_tilt<const NS: usize>(
    j: &mut SMatrix<f64, 15, NS>,
    sig: &mut SMatrix<f64, NS, 1>,
    r_g_i: &Mat3,
    g: f64,
    gyro_noise: f64,
    t: f64,
) {
    let t = t.max(0.0);
    let g_z = skew(&Vec3::z()) * g;
    j.fixed_view_mut::<3, 3>(idx::TH, 10)
        .copy_from(&(-r_g_i * t));
    j.fixed_view_mut::<3, 3>(idx::V, 10)
        .copy_from(&(-g_z * r_g_i * (0.5 * t * t)));
    j.fixed_view_mut::<3, 3>(idx::TH, 13)
        .copy_from(&Mat3::identity());
    j.fixed_view_mut::<3, 3>(idx::V, 13)
        .copy_from(&(g_z * (0.5 * t)));
    sig.fixed_rows_mut::<3>(13).fill(gyro_noise * t.sqrt());
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::attitude_error;

    #[test]
    fn procrustes_recovers_a_rotation() {
        let psi: f64 = 0.7;
        let (s, c) = psi.sin_cos();
        let pairs: Vec<Pair> = (0..6)
            .map(|k| {
                let d = [k as f64 * k as f64, 0.3 * k as f64];
                Pair {
                    d,
                    g: [5.0 + c * d[0] - s * d[1], -2.0 + s * d[0] + c * d[1]],
                }
            })
            .collect();
        let (p, off, _) = procrustes(&pairs);
        assert!((p - psi).abs() < 1e-12);
        assert!((off[0] - 5.0).abs() < 1e-9 && (off[1] + 2.0).abs() < 1e-9);
    }

    /// A noise-free standstill, then 1 m/s² along a heading, with an accelerometer bias: the
    /// velocity error the alignment leaves is what its covariance predicts from the bias
    /// (`E[δv | δb_a] = P_v,ba P_ba,ba⁻¹ δb_a`) — the vertical part integrated over the
    /// dead reckoning, the horizontal part turned by the tilt. A flipped sign fails this.
    #[test]
    fn the_accelerometer_bias_reaches_the_velocity_covariance() {
        let b_a = Vec3::new(0.02, -0.01, 0.05);
        let (a, _, v_true) = align_run(0, b_a, 1e-4, 0.0);
        let t_dr = dt_s(a.moving_since_ns, a.state.t_ns);
        assert!(t_dr > 3.0, "dead-reckoned {t_dr} s");
        let p_v_ba = a.cov.fixed_view::<3, 3>(idx::V, idx::BA);
        let p_ba = a.cov.fixed_view::<3, 3>(idx::BA, idx::BA);
        let predicted = p_v_ba * p_ba.try_inverse().unwrap() * b_a;
        let actual = v_true - a.state.v_g_i;
        assert!(actual.z.abs() > 0.1, "vertical velocity error {actual}");
        let miss = (predicted - actual).norm();
        assert!(
            miss < 0.05 * actual.norm() + 0.01,
            "{predicted} vs {actual}"
        );
    }

    /// One alignment: a 3 s standstill, then 1 m/s² along a heading, GNSS at 10 Hz, with
    /// accelerometer bias `b_a` and gyro white noise `noise` (rad/√s; the prior says
    /// `gyro_noise`): the aligned state and covariance, the true attitude and velocity.
    fn align_run(seed: u64, b_a: Vec3, gyro_noise: f64, noise: f64) -> (Aligned, Quat, Vec3) {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut n3 = || Vec3::from_fn(|_, _| StandardNormal.sample(&mut rng));
        let (g, dt, t0) = (9.81, 5_000_000i64, 3_000_000_000i64);
        let pri = AlignPriors {
            accel_bias_sigma: 0.03,
            gyro_bias_sigma: 5e-4,
            gyro_noise,
            gnss_lever_arm: Vec3::zeros(),
            gravity: g,
        };
        let q = from_yaw_pitch_roll(0.5, 0.02, -0.01);
        let a_g = Vec3::new(0.5f64.cos(), 0.5f64.sin(), 0.0);
        let mut al = Aligner::new(AlignConfig::default(), pri);
        for k in 0..4000i64 {
            let t = k * dt;
            let moving = (t - t0).max(0) as f64 * 1e-9;
            let acc = if t >= t0 { a_g } else { Vec3::zeros() };
            al.push_imu(&ImuSample {
                t_ns: t,
                gyro: n3() * (noise / 0.005f64.sqrt()),
                accel: q.inverse() * (acc - Vec3::new(0.0, 0.0, g)) + b_a,
            });
            if k % 20 == 0 {
                al.push_gnss(&GnssFix {
                    t_ns: t,
                    p_g_ant: a_g * 0.5 * moving * moving,
                    sigma_h: 0.5,
                    sigma_v: 1.0,
                });
            }
            if let Some(a) = al.poll() {
                return (a, q, a_g * moving);
            }
        }
        panic!("seed {seed}: no alignment");
    }

    /// Monte Carlo of the tilt that no accelerometer bias explains: the gyro's noise over the
    /// standstill (its bias estimate) and over the dead reckoning. Given `δb_a`, the tilt error
    /// must be distributed as `P_θθ − P_θb P_bb⁻¹ P_bθ` says (mean NEES 2 for the two tilt axes);
    /// leaving the gyro out of `P₀` makes that conditional covariance singular, and this fails.
    #[test]
    fn the_gyro_tilt_beyond_the_accelerometer_bias_is_in_the_covariance() {
        let (runs, gyro_noise) = (1000, 1e-4);
        let mut nees = 0.0;
        for seed in 0..runs {
            let b_a = Vec3::new(0.02, -0.01, 0.03);
            let (a, q, _) = align_run(seed, b_a, gyro_noise, gyro_noise);
            let dth = attitude_error(&q, &a.state.q_g_i);
            let p = &a.cov;
            let p_tt = p.fixed_view::<2, 2>(idx::TH, idx::TH);
            let p_tb = p.fixed_view::<2, 3>(idx::TH, idx::BA);
            let p_bb = p.fixed_view::<3, 3>(idx::BA, idx::BA).clone_owned();
            let gain = p_tb * p_bb.try_inverse().unwrap();
            let mean = gain * b_a;
            let cov = p_tt - gain * p_tb.transpose();
            let z = dth.fixed_rows::<2>(0) - mean;
            let cov_inv = cov
                .try_inverse()
                .expect("no tilt variance beyond the accelerometer bias: the gyro's is missing");
            nees += (z.transpose() * cov_inv * z)[0] / runs as f64;
        }
        // 1000 runs of χ²(2): the mean's 99.9% interval is about [1.79, 2.21]
        assert!((1.79..2.21).contains(&nees), "tilt NEES given δb_a: {nees}");
    }

    #[test]
    fn levelling_reads_roll_and_pitch() {
        // a sign flip in roll or pitch fails this
        let q = from_yaw_pitch_roll(0.0, 0.03, -0.05);
        let mut sums = Sums::default();
        for k in 0..10 {
            sums.add(&ImuSample {
                t_ns: k,
                gyro: Vec3::new(1e-4, 0.0, 0.0),
                accel: q.inverse() * Vec3::new(0.0, 0.0, -9.8),
            });
        }
        let l = sums.level();
        let (_, p, r) = yaw_pitch_roll(&l.q_h_i);
        assert!((p - 0.03).abs() < 1e-12 && (r + 0.05).abs() < 1e-12);
        assert!((l.b_g.x - 1e-4).abs() < 1e-15);
    }
}
