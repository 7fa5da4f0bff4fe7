//! Motion aiding from the car itself: wheel speed with a scale-factor error state, the
//! non-holonomic constraint (NHC) and zero-velocity updates (ZUPT).
//!
//! All three observe the velocity of the rear-axle centre R in the body frame,
//! `^I v_R = R̂ᵀ v̂ + ω̂ × ^I p_R` with `ω̂ = gyro − b̂_g` (the rigid-body velocity of the point at
//! lever arm `^I p_R` from the IMU). A car's rear axle does not slide sideways or leave the road,
//! so `^I v_R` is `[speed, 0, 0]` up to tyre slip:
//! - wheel speed measures `(1 + s) ^I v_R,x` — `s` the scale-factor error (tyre radius, wear,
//!   pressure), a random walk carried as one augmented error state (see [`WheelScale`]);
//! - NHC asserts `^I v_R,y = ^I v_R,z = 0` with a σ that covers real slip;
//! - ZUPT asserts `^G v_I = 0` while the wheels report a standstill.
//!
//! Linearization with the attitude error of eqn 12 (`R = exp(⌊δθ×⌋) R̂`) and `x̃ = x − x̂`:
//! `∂ ^I v_R / ∂δv = R̂ᵀ`, `∂ ^I v_R / ∂δθ = R̂ᵀ ⌊v̂×⌋`, `∂ ^I v_R / ∂δb_g = ⌊^I p_R×⌋`
//! (finite-difference checked in the tests).

use super::filter::{Filter, Vec15};
use crate::conventions::{gravity_g, idx, ns_to_s, skew, Mat3, TimeNs, Vec3};
use crate::ins::error_model::Mat15;
use crate::ins::NavState;
use nalgebra::{SMatrix, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Engine tie-break key of odometry among measurements of the same time (after GNSS, LIDAR).
pub const ODOMETRY_KEY: u8 = 250;

/// The car's odometry as the filter models it (units in the names).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OdometryConfig {
    /// `^I p_R`: the rear-axle centre (the point that does not slide) in I (m).
    pub rear_axle_m: Vec3,
    /// White noise of one wheel-speed report (m/s), slip not included.
    pub sigma_speed_mps: f64,
    /// Quantization step of the reported speed (m/s): adds `q²/12` of variance.
    pub quantum_mps: f64,
    /// Tyre slip: the fraction of the speed the wheels may misread per m/s² of horizontal
    /// acceleration (braking and turning; longitudinal plus lateral).
    pub slip_per_mps2: f64,
    /// How long a slip lasts (s): a braking or a turn, not one report.
    pub slip_tau_s: f64,
    /// Initial 1σ of the scale-factor error (fraction).
    pub scale_sigma: f64,
    /// Random walk of the scale-factor error (1/√s).
    pub scale_walk_per_sqrt_s: f64,
    /// NHC 1σ of the rear-axle lateral and vertical velocity (m/s): covers tyre slip.
    pub nhc_sigma_lateral_mps: f64,
    pub nhc_sigma_vertical_mps: f64,
    /// NHC pseudo-measurements per second (on the IMU grid).
    pub nhc_rate_hz: f64,
    /// ZUPT 1σ of each velocity axis at a standstill (m/s).
    pub zupt_sigma_mps: f64,
    /// A reported speed below this is a standstill (m/s).
    pub standstill_mps: f64,
    /// Updates whose NIS exceeds this χ² quantile are refused (a bump, a skid).
    pub gate_prob: f64,
}

impl Default for OdometryConfig {
    fn default() -> Self {
        Self {
            rear_axle_m: Vec3::zeros(),
            sigma_speed_mps: 0.03,
            quantum_mps: 0.02,
            slip_per_mps2: 1.5e-3,
            slip_tau_s: 1.0,
            scale_sigma: 0.01,
            scale_walk_per_sqrt_s: 1.0e-5,
            nhc_sigma_lateral_mps: 0.05,
            nhc_sigma_vertical_mps: 0.05,
            nhc_rate_hz: 10.0,
            zupt_sigma_mps: 0.01,
            standstill_mps: 0.01,
            gate_prob: 0.9999,
        }
    }
}

/// One wheel-speed report: the signed forward speed of the rear-axle centre (m/s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WheelSpeed {
    pub t_ns: TimeNs,
    pub speed_mps: f64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OdometryError {
    #[error("odometry at {t} ns: non-finite speed")]
    NonFinite { t: TimeNs },
    #[error("odometry at {t} ns does not match the filter time {now} ns")]
    TimeMismatch { t: TimeNs, now: TimeNs },
    #[error("odometry needs an IMU sample first (for the angular rate)")]
    NoImu,
    #[error("{what} refused as an outlier (NIS {nis:.1})")]
    Outlier { what: AidKind, nis: f64 },
    #[error("innovation covariance is not positive definite")]
    Singular,
    #[error("update failed: {0}")]
    Filter(#[from] super::filter::FilterError),
}

/// Which motion aid produced an update.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AidKind {
    WheelSpeed,
    Nhc,
    Zupt,
}

impl std::fmt::Display for AidKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            AidKind::WheelSpeed => "wheel speed",
            AidKind::Nhc => "NHC",
            AidKind::Zupt => "ZUPT",
        })
    }
}

/// The wheel scale-factor error as an augmented state beside the 15 INS states (the INS blocks,
/// `Mat15`, snapshots and the wire stay as they are): its estimate, variance and
/// cross-covariance with the navigation error. A random walk with no coupling in `F`, so
/// `P_xs ← Φ P_xs` and `P_ss ← P_ss + q dt` per step; its cross-covariance with the map states is
/// the extra row of [`super::map_error::MapErrors::pxc`] (constant between updates).
#[derive(Debug, Clone, PartialEq)]
pub struct WheelScale {
    pub s_hat: f64,
    pub p_ss: f64,
    pub p_xs: Vec15,
    /// The last wheel-speed report's time: the interval its slip share is spread over.
    pub last_report_ns: Option<TimeNs>,
}

impl WheelScale {
    pub fn new(sigma: f64) -> Self {
        Self {
            s_hat: 0.0,
            p_ss: sigma * sigma,
            p_xs: Vec15::zeros(),
            last_report_ns: None,
        }
    }

    pub fn propagate(&mut self, phi: &Mat15, dt: f64, walk: f64) {
        self.p_xs = phi * self.p_xs;
        self.p_ss += walk * walk * dt;
    }
}

/// `^I v_R` and its Jacobian with respect to the 15 error states.
pub fn rear_axle_velocity(x: &NavState, gyro: &Vec3, p_i_r: &Vec3) -> (Vec3, SMatrix<f64, 3, 15>) {
    let rt: Mat3 = x.q_g_i.to_rotation_matrix().into_inner().transpose();
    let omega = gyro - x.b_g;
    let v_i_r = rt * x.v_g_i + omega.cross(p_i_r);
    let mut h = SMatrix::<f64, 3, 15>::zeros();
    h.fixed_view_mut::<3, 3>(0, idx::V).copy_from(&rt);
    h.fixed_view_mut::<3, 3>(0, idx::TH)
        .copy_from(&(rt * skew(&x.v_g_i)));
    h.fixed_view_mut::<3, 3>(0, idx::BG).copy_from(&skew(p_i_r));
    (v_i_r, h)
}

/// Wheel speed `z = (1 + s) ^I v_R,x`: prediction, `H` (15 states) and `∂z/∂s`.
pub fn wheel_speed_model(
    x: &NavState,
    gyro: &Vec3,
    p_i_r: &Vec3,
    s_hat: f64,
) -> (f64, SMatrix<f64, 1, 15>, f64) {
    let (v, hv) = rear_axle_velocity(x, gyro, p_i_r);
    (
        (1.0 + s_hat) * v.x,
        hv.fixed_rows::<1>(0) * (1.0 + s_hat),
        v.x,
    )
}

/// The acceleration of I in I from a specific force `f` (`f - b_a + Rᵀ g`, NED: g down).
pub fn acceleration_i(x: &NavState, f_i: &Vec3, gravity: f64) -> Vec3 {
    f_i - x.b_a + x.q_g_i.inverse() * gravity_g(gravity)
}

/// Variance of one wheel-speed report: the sensor's white noise, its quantization (`q²/12`) and
/// tyre slip. Slip is not white: it lasts as long as the braking or the turn (τ), so over
/// reports `dt` apart a slip of `σ_slip = k (|a_x| + |a_y|) v` is covered by a white variance
/// `σ_slip² τ / dt`. Proportional to the acceleration the IMU measures, it vanishes when the
/// car cruises, where one constant σ sized for the hardest braking made each report about 10×
/// less certain than it is (wheel-speed NIS 0.008 per update).
pub fn wheel_speed_variance(c: &OdometryConfig, accel_i: &Vec3, speed_mps: f64, dt_s: f64) -> f64 {
    // a negative or NaN τ would subtract variance: no slip share then
    let tau = c.slip_tau_s.max(0.0);
    let dt = dt_s.clamp(1e-3, tau.max(1e-3));
    let slip = c.slip_per_mps2 * (accel_i.x.abs() + accel_i.y.abs()) * speed_mps.abs();
    c.sigma_speed_mps.powi(2) + c.quantum_mps.powi(2) / 12.0 + slip * slip * tau / dt
}

/// NHC: the predicted lateral and vertical rear-axle velocity and their `H`.
pub fn nhc_model(x: &NavState, gyro: &Vec3, p_i_r: &Vec3) -> (Vector2<f64>, SMatrix<f64, 2, 15>) {
    let (v, hv) = rear_axle_velocity(x, gyro, p_i_r);
    (Vector2::new(v.y, v.z), hv.fixed_rows::<2>(1).into_owned())
}

impl Filter {
    /// Carry the wheel scale-factor state from now on (idempotent): its error is independent
    /// of everything estimated so far, so adding it mid-run is exact.
    pub fn enable_wheel_scale(&mut self) {
        if self.wheel.is_none() {
            self.map_err.set_extra_rows(1);
            self.wheel = Some(WheelScale::new(self.cfg.odometry.scale_sigma));
        }
    }

    /// The angular rate at the filter time (bias-corrected in the models).
    fn gyro_now(&self, t_ns: TimeNs) -> Result<Vec3, OdometryError> {
        if t_ns != self.x.t_ns {
            return Err(OdometryError::TimeMismatch {
                t: t_ns,
                now: self.x.t_ns,
            });
        }
        self.last_imu().map(|s| s.gyro).ok_or(OdometryError::NoImu)
    }

    /// Wheel-speed update, or a ZUPT when the report is a standstill; returns the kind and NIS.
    pub fn update_odometry(&mut self, w: &WheelSpeed) -> Result<(AidKind, f64), OdometryError> {
        if !w.speed_mps.is_finite() {
            return Err(OdometryError::NonFinite { t: w.t_ns });
        }
        let gyro = self.gyro_now(w.t_ns)?;
        if w.speed_mps.abs() < self.cfg.odometry.standstill_mps {
            return self.update_zupt().map(|nis| (AidKind::Zupt, nis));
        }
        self.enable_wheel_scale();
        let c = self.cfg.odometry.clone();
        let s_hat = self.wheel.as_ref().map_or(0.0, |s| s.s_hat);
        let (z_hat, h, hs) = wheel_speed_model(&self.x, &gyro, &c.rear_axle_m, s_hat);
        let dt_s = self.wheel_report_interval_s(w.t_ns);
        let r = SMatrix::<f64, 1, 1>::new(wheel_speed_variance(&c, &self.accel_i(), hs, dt_s));
        let resid = SMatrix::<f64, 1, 1>::new(w.speed_mps - z_hat);
        let ha = SMatrix::<f64, 1, 1>::new(hs);
        self.gated_update(AidKind::WheelSpeed, &h, Some(&ha), &resid, &r)
            .map(|nis| (AidKind::WheelSpeed, nis))
    }

    /// Seconds since the previous wheel-speed report (the slip's time constant for the first),
    /// and this report's time kept for the next.
    fn wheel_report_interval_s(&mut self, t_ns: TimeNs) -> f64 {
        let tau = self.cfg.odometry.slip_tau_s;
        let Some(w) = self.wheel.as_mut() else {
            return tau;
        };
        let dt = w.last_report_ns.map_or(tau, |t| ns_to_s(t_ns - t));
        w.last_report_ns = Some(t_ns);
        dt
    }

    /// The IMU's acceleration in I now, zero before the first sample.
    fn accel_i(&self) -> Vec3 {
        self.last_imu().map_or(Vec3::zeros(), |s| {
            acceleration_i(&self.x, &s.accel, self.cfg.gravity)
        })
    }

    /// NHC pseudo-measurement at the filter time: zero lateral and vertical rear-axle velocity.
    pub fn update_nhc(&mut self) -> Result<f64, OdometryError> {
        let gyro = self.gyro_now(self.x.t_ns)?;
        let c = &self.cfg.odometry;
        let (pred, h) = nhc_model(&self.x, &gyro, &c.rear_axle_m);
        let r = SMatrix::<f64, 2, 2>::from_diagonal(&Vector2::new(
            c.nhc_sigma_lateral_mps.powi(2),
            c.nhc_sigma_vertical_mps.powi(2),
        ));
        self.gated_update(AidKind::Nhc, &h, None, &(-pred), &r)
    }

    /// ZUPT: `^G v_I = 0` while standing still.
    pub fn update_zupt(&mut self) -> Result<f64, OdometryError> {
        let mut h = SMatrix::<f64, 3, 15>::zeros();
        h.fixed_view_mut::<3, 3>(0, idx::V)
            .copy_from(&Mat3::identity());
        let sz = self.cfg.odometry.zupt_sigma_mps.powi(2);
        let r = SMatrix::<f64, 3, 3>::from_diagonal(&Vector3::new(sz, sz, sz));
        let resid = -self.x.v_g_i;
        self.gated_update(AidKind::Zupt, &h, None, &resid, &r)
    }

    /// NIS against the χ²(M) gate with the scale state's share of `S`, then the Joseph update.
    fn gated_update<const M: usize>(
        &mut self,
        what: AidKind,
        h: &SMatrix<f64, M, 15>,
        ha: Option<&SMatrix<f64, M, 1>>,
        resid: &SMatrix<f64, M, 1>,
        r: &SMatrix<f64, M, M>,
    ) -> Result<f64, OdometryError> {
        self.map_err.sync();
        let mut s = h * self.p * h.transpose() + r;
        if let (Some(ha), Some(w)) = (ha, &self.wheel) {
            let cross = h * w.p_xs * ha.transpose();
            s += cross + cross.transpose() + ha * ha.transpose() * w.p_ss;
        }
        let s = (s + s.transpose()) * 0.5;
        // a configured σ that is NaN or makes S indefinite is refused, not used
        if s.cholesky().is_none() {
            return Err(OdometryError::Singular);
        }
        let si = s.try_inverse().ok_or(OdometryError::Singular)?;
        let nis = (resid.transpose() * si * resid)[0];
        if nis > self.aid_gates[M - 1] {
            return Err(OdometryError::Outlier { what, nis });
        }
        self.update(h, ha, None, resid, r)?;
        Ok(nis)
    }
}

/// NHC period on the IMU grid (ns); 0 when off.
pub fn nhc_period_ns(cfg: &OdometryConfig) -> TimeNs {
    super::engine::period_ns(cfg.nhc_rate_hz.max(0.0)).max(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::from_yaw_pitch_roll;

    fn state() -> NavState {
        NavState {
            t_ns: 0,
            p_g_i: Vec3::new(3.0, -2.0, 1.0),
            v_g_i: Vec3::new(8.0, 3.0, -0.4),
            q_g_i: from_yaw_pitch_roll(0.7, 0.05, -0.03),
            b_a: Vec3::new(0.01, -0.02, 0.03),
            b_g: Vec3::new(1e-3, -2e-3, 5e-4),
        }
    }

    /// The truth for error state `dx`: `x = x̂ + x̃`, attitude by eqn 12.
    fn perturbed(x: &NavState, dx: &Vec15) -> NavState {
        x.corrected(dx)
    }

    /// Every column of the rear-axle velocity Jacobian against central differences.
    #[test]
    fn rear_axle_jacobian_matches_finite_differences() {
        let x = state();
        let gyro = Vec3::new(0.05, -0.1, 0.4);
        let p_i_r = Vec3::new(-1.2, 0.1, 1.4);
        let (_, h) = rear_axle_velocity(&x, &gyro, &p_i_r);
        let eps = 1e-6;
        for k in 0..15 {
            let mut d = Vec15::zeros();
            d[k] = eps;
            let (vp, _) = rear_axle_velocity(&perturbed(&x, &d), &gyro, &p_i_r);
            let (vm, _) = rear_axle_velocity(&perturbed(&x, &(-d)), &gyro, &p_i_r);
            let fd = (vp - vm) / (2.0 * eps);
            assert!(
                (fd - h.column(k)).norm() < 1e-7,
                "column {k}: fd {fd:?} vs {:?}",
                h.column(k)
            );
        }
    }

    /// Wheel speed's state and scale Jacobians, and NHC's rows, against central differences.
    #[test]
    fn wheel_and_nhc_jacobians_match_finite_differences() {
        let x = state();
        let gyro = Vec3::new(-0.02, 0.03, -0.3);
        let p_i_r = Vec3::new(-1.0, 0.0, 1.2);
        let s = 0.013;
        let (_, h, hs) = wheel_speed_model(&x, &gyro, &p_i_r, s);
        let (_, hn) = nhc_model(&x, &gyro, &p_i_r);
        let eps = 1e-6;
        for k in 0..15 {
            let mut d = Vec15::zeros();
            d[k] = eps;
            let (xp, xm) = (perturbed(&x, &d), perturbed(&x, &(-d)));
            let fd = (wheel_speed_model(&xp, &gyro, &p_i_r, s).0
                - wheel_speed_model(&xm, &gyro, &p_i_r, s).0)
                / (2.0 * eps);
            assert!(
                (fd - h[k]).abs() < 1e-7,
                "wheel column {k}: {fd} vs {}",
                h[k]
            );
            let fdn =
                (nhc_model(&xp, &gyro, &p_i_r).0 - nhc_model(&xm, &gyro, &p_i_r).0) / (2.0 * eps);
            assert!((fdn - hn.column(k)).norm() < 1e-7, "NHC column {k}");
        }
        let fds = (wheel_speed_model(&x, &gyro, &p_i_r, s + eps).0
            - wheel_speed_model(&x, &gyro, &p_i_r, s - eps).0)
            / (2.0 * eps);
        assert!((fds - hs).abs() < 1e-7);
    }

    /// Frame sign: a car yawing right (+z rate) with the rear axle behind the IMU sees the axle
    /// move left (−y) in I; driving north with a 90° heading (east) reads as lateral velocity.
    #[test]
    fn rear_axle_signs() {
        let x = NavState {
            v_g_i: Vec3::zeros(),
            q_g_i: from_yaw_pitch_roll(0.0, 0.0, 0.0),
            b_g: Vec3::zeros(),
            ..state()
        };
        let (v, _) = rear_axle_velocity(&x, &Vec3::new(0.0, 0.0, 1.0), &Vec3::new(-1.0, 0.0, 0.0));
        assert!((v - Vec3::new(0.0, -1.0, 0.0)).norm() < 1e-12, "{v:?}");
        let x = NavState {
            v_g_i: Vec3::new(10.0, 0.0, 0.0),
            q_g_i: from_yaw_pitch_roll(std::f64::consts::FRAC_PI_2, 0.0, 0.0),
            ..x
        };
        let (v, _) = rear_axle_velocity(&x, &Vec3::zeros(), &Vec3::zeros());
        // facing east, moving north: north is to the car's left (−y)
        assert!((v - Vec3::new(0.0, -10.0, 0.0)).norm() < 1e-9, "{v:?}");
    }

    /// At rest the accelerometer reads −g (up) and the acceleration is zero; braking (−x),
    /// it is −x: a flipped gravity or bias sign fails.
    #[test]
    fn acceleration_signs() {
        let x = NavState {
            q_g_i: from_yaw_pitch_roll(1.1, 0.0, 0.0),
            ..state()
        };
        let g = 9.8;
        let rest = x.b_a + Vec3::new(0.0, 0.0, -g);
        assert!(acceleration_i(&x, &rest, g).norm() < 1e-12);
        let braking = rest + Vec3::new(-2.0, 0.0, 0.0);
        let a = acceleration_i(&x, &braking, g);
        assert!((a - Vec3::new(-2.0, 0.0, 0.0)).norm() < 1e-12, "{a:?}");
    }

    /// Cruising, a report is as certain as the sensor; a slip's share is spread over τ, so
    /// the reports of one τ together weigh like one observation of the slip, at any rate.
    #[test]
    fn wheel_speed_variance_is_the_sensor_cruising_and_one_slip_per_tau() {
        let c = OdometryConfig::default();
        let sensor = c.sigma_speed_mps.powi(2) + c.quantum_mps.powi(2) / 12.0;
        let cruise = wheel_speed_variance(&c, &Vec3::new(0.0, 0.0, 0.3), 12.0, 0.02);
        assert!((cruise - sensor).abs() < 1e-15);
        let braking = Vec3::new(-2.0, 0.5, 0.0);
        let slip = c.slip_per_mps2 * 2.5 * 12.0;
        for rate_hz in [20.0, 50.0, 100.0] {
            let dt = 1.0 / rate_hz;
            let share = wheel_speed_variance(&c, &braking, 12.0, dt) - sensor;
            let weight_over_tau = (c.slip_tau_s / dt) / share;
            assert!(
                (weight_over_tau * slip * slip - 1.0).abs() < 1e-9,
                "{rate_hz} Hz"
            );
        }
        // a report after a gap longer than τ is one observation of the slip
        let late = wheel_speed_variance(&c, &braking, 12.0, 30.0) - sensor;
        assert!((late - slip * slip).abs() < 1e-12);
        // a τ configured negative or NaN adds no slip share and never subtracts variance
        for tau in [-1.0, f64::NAN] {
            let bad = OdometryConfig {
                slip_tau_s: tau,
                ..c.clone()
            };
            assert_eq!(wheel_speed_variance(&bad, &braking, 12.0, 0.02), sensor);
        }
    }
}
