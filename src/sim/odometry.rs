//! Wheel-speed synthesis from the exact truth: the forward velocity of the rear-axle centre
//! (`^I v_R = Rᵀ v + ω × ^I p_R`) times a scale factor that random-walks, with tyre slip in
//! braking and in turns, white noise and the bus's quantization.
//!
//! The truth drive keeps the IMU on its path (no side slip there) and pitches and rolls the
//! body about the IMU on bumps, so the shipped scenarios put the rear-axle centre at the IMU
//! (a point below it would swing sideways by the roll rate times its depth); the body's
//! pitch on bumps is the NHC violation the filter's σ and gate must absorb.

use super::trajectory::{Kinematics, Trajectory};
use crate::conventions::{gravity_g, s_to_ns, Vec3};
use crate::fusion::{OdometryConfig, WheelSpeed};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// The `[odometry]` section of a scenario: the car's wheel-speed sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OdometrySpec {
    pub rate_hz: f64,
    /// `^I p_R`: the rear-axle centre in I (m).
    pub rear_axle_m: [f64; 3],
    /// White noise of each report (m/s).
    pub sigma_speed_mps: f64,
    /// Quantization step of the bus value (m/s); 0: none.
    pub quantum_mps: f64,
    /// True scale-factor error: 1σ of its initial value (fraction) and its random walk (1/√s).
    pub scale_error_sigma: f64,
    pub scale_walk_per_sqrt_s: f64,
    /// Longitudinal slip of the (braked) rear wheels: the wheels read slow by this fraction per
    /// m/s² of deceleration.
    pub brake_slip_per_mps2: f64,
    /// Turn slip: the wheels read slow by this fraction per m/s² of lateral acceleration.
    pub turn_slip_per_mps2: f64,
    /// The filter's NHC 1σ (m/s), lateral and vertical: slip plus the body's motion on bumps.
    pub nhc_sigma_mps: [f64; 2],
}

impl Default for OdometrySpec {
    fn default() -> Self {
        Self {
            rate_hz: 50.0,
            rear_axle_m: [0.0, 0.0, 0.0],
            sigma_speed_mps: 0.02,
            quantum_mps: 0.02,
            scale_error_sigma: 0.01,
            scale_walk_per_sqrt_s: 1.0e-5,
            brake_slip_per_mps2: 1.0e-3,
            turn_slip_per_mps2: 5.0e-4,
            nhc_sigma_mps: [0.05, 0.05],
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OdometrySpecError {
    #[error("odometry.{field}: {why}")]
    Bad {
        field: &'static str,
        why: &'static str,
    },
}

impl OdometrySpec {
    pub fn validate(&self) -> Result<(), OdometrySpecError> {
        let bad = |field, why| Err(OdometrySpecError::Bad { field, why });
        if !(self.rate_hz > 0.0 && self.rate_hz <= 1000.0) {
            return bad("rate_hz", "must be in (0, 1000]");
        }
        if !self.rear_axle_m.iter().all(|v| v.is_finite()) {
            return bad("rear_axle_m", "must be finite");
        }
        let nonneg = [
            ("sigma_speed_mps", self.sigma_speed_mps),
            ("quantum_mps", self.quantum_mps),
            ("scale_error_sigma", self.scale_error_sigma),
            ("scale_walk_per_sqrt_s", self.scale_walk_per_sqrt_s),
            ("brake_slip_per_mps2", self.brake_slip_per_mps2),
            ("turn_slip_per_mps2", self.turn_slip_per_mps2),
        ];
        for (field, v) in nonneg {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(field, "must be finite and >= 0");
            }
        }
        if !self.nhc_sigma_mps.iter().all(|v| *v > 0.0 && v.is_finite()) {
            return bad("nhc_sigma_mps", "must be finite and > 0");
        }
        Ok(())
    }

    /// The filter's model of this sensor: its white noise, and slip as the filter models it
    /// (`fusion::odometry::wheel_speed_variance`: proportional to the acceleration, lasting
    /// τ = 1 s), bounding the braking and turn slip together.
    pub fn filter_config(&self) -> OdometryConfig {
        let d = OdometryConfig::default();
        OdometryConfig {
            rear_axle_m: Vec3::from(self.rear_axle_m),
            sigma_speed_mps: self.sigma_speed_mps.max(1e-3),
            slip_per_mps2: self.brake_slip_per_mps2 + self.turn_slip_per_mps2,
            slip_tau_s: 1.0,
            quantum_mps: self.quantum_mps,
            scale_sigma: self.scale_error_sigma.max(1e-4),
            scale_walk_per_sqrt_s: self.scale_walk_per_sqrt_s.max(1e-6),
            nhc_sigma_lateral_mps: self.nhc_sigma_mps[0],
            nhc_sigma_vertical_mps: self.nhc_sigma_mps[1],
            standstill_mps: (0.5 * self.quantum_mps).max(d.standstill_mps),
            ..d
        }
    }
}

/// True slip fraction (negative: the wheels read slow) from the truth's acceleration.
fn slip(spec: &OdometrySpec, kin: &Kinematics, gravity: f64) -> f64 {
    let a_g = kin.q_g_i * kin.f_i + gravity_g(gravity);
    if kin.speed < 0.1 {
        return 0.0;
    }
    let u = kin.v_g_i / kin.v_g_i.norm();
    let a_long = a_g.dot(&u);
    let a_lat = (a_g - u * a_long).norm();
    -spec.brake_slip_per_mps2 * (-a_long).max(0.0) - spec.turn_slip_per_mps2 * a_lat
}

/// The true forward speed of the rear-axle centre.
fn rear_axle_forward(kin: &Kinematics, p_i_r: &Vec3) -> f64 {
    let v_i = kin.q_g_i.inverse() * kin.v_g_i;
    (v_i + kin.omega_i.cross(p_i_r)).x
}

/// Wheel-speed reports over `[0, duration]`, one sequential random stream (`rng`).
pub fn synthesize<R: Rng>(
    spec: &OdometrySpec,
    tr: &Trajectory,
    duration: f64,
    gravity: f64,
    rng: &mut R,
) -> Vec<WheelSpeed> {
    let dt = 1.0 / spec.rate_hz;
    let n = (duration / dt).floor() as u64;
    let p_i_r = Vec3::from(spec.rear_axle_m);
    let g: f64 = StandardNormal.sample(rng);
    let mut scale = g * spec.scale_error_sigma;
    let walk = spec.scale_walk_per_sqrt_s * dt.sqrt();
    let mut out = Vec::with_capacity(n as usize + 1);
    for k in 0..=n {
        let t = k as f64 * dt;
        let kin = tr.at(t);
        let v = rear_axle_forward(&kin, &p_i_r);
        let noise: f64 = StandardNormal.sample(rng);
        let raw = if kin.speed < 1e-3 {
            0.0 // a car at rest reports exactly zero
        } else {
            (1.0 + scale) * (1.0 + slip(spec, &kin, gravity)) * v + noise * spec.sigma_speed_mps
        };
        let speed_mps = if spec.quantum_mps > 0.0 {
            (raw / spec.quantum_mps).round() * spec.quantum_mps
        } else {
            raw
        };
        out.push(WheelSpeed {
            t_ns: s_to_ns(t),
            speed_mps,
        });
        let w: f64 = StandardNormal.sample(rng);
        scale += w * walk;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scenario::Scenario;
    use rand::SeedableRng;

    /// Reports are quantized, zero at rest, within slip + noise of the truth in motion, and
    /// read slow while braking (the sign of the slip model).
    #[test]
    fn reports_follow_the_truth_with_slip_and_quantization() {
        let sc = Scenario::load("urban-canyon").unwrap();
        let tr = sc.trajectory().unwrap();
        let spec = OdometrySpec {
            scale_error_sigma: 0.0,
            scale_walk_per_sqrt_s: 0.0,
            sigma_speed_mps: 0.0,
            brake_slip_per_mps2: 0.01,
            ..OdometrySpec::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let w = synthesize(&spec, &tr, 120.0, sc.gravity_mps2, &mut rng);
        let mut braking_seen = false;
        for r in &w {
            let kin = tr.at(crate::conventions::ns_to_s(r.t_ns));
            let q = (r.speed_mps / spec.quantum_mps).round() * spec.quantum_mps;
            assert!((q - r.speed_mps).abs() < 1e-9);
            if kin.speed < 1e-3 {
                assert_eq!(r.speed_mps, 0.0);
                continue;
            }
            let truth = rear_axle_forward(&kin, &Vec3::from(spec.rear_axle_m));
            let s = slip(&spec, &kin, sc.gravity_mps2);
            assert!((r.speed_mps - truth * (1.0 + s)).abs() <= 0.5 * spec.quantum_mps + 1e-9);
            if s < -0.01 && kin.speed > 5.0 {
                braking_seen = true;
                assert!(r.speed_mps < truth, "braking reads slow");
            }
        }
        assert!(braking_seen, "the drive brakes somewhere in 120 s");
    }
}
