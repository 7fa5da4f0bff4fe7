//! INS mechanization: numerical integration of eqns 5–9 at the IMU rate.
//!
//! Attitude by the exponential map of the bias-compensated rotation increment (with the coning
//! term of a linearly varying rate); velocity by the trapezoid rule on `^G â` (eqn 8), position by
//! the exact double integral of a linearly varying acceleration. All are second order or better in
//! the step, which keeps the integration error far below MEMS sensor error at 100–400 Hz.

use crate::conventions::{correct_attitude, dt_s, exp_so3, gravity_g, idx, Quat, TimeNs, Vec3};
use serde::{Deserialize, Serialize};

/// One IMU sample: instantaneous angular rate ω_m (eqn 1) and specific force a_m (eqn 2) in I.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImuSample {
    pub t_ns: TimeNs,
    /// ω_m (rad/s), in I.
    pub gyro: Vec3,
    /// a_m (m/s²), in I.
    pub accel: Vec3,
}

impl ImuSample {
    pub fn is_finite(&self) -> bool {
        self.gyro
            .iter()
            .chain(self.accel.iter())
            .all(|v| v.is_finite())
    }

    /// Linear interpolation at `t_ns` between `self` and `next` (for a measurement between samples).
    pub fn interpolate(&self, next: &ImuSample, t_ns: TimeNs) -> ImuSample {
        let span = (next.t_ns - self.t_ns) as f64;
        let s = if span > 0.0 {
            (t_ns - self.t_ns) as f64 / span
        } else {
            0.0
        };
        ImuSample {
            t_ns,
            gyro: self.gyro + (next.gyro - self.gyro) * s,
            accel: self.accel + (next.accel - self.accel) * s,
        }
    }
}

/// The navigation state x̂ of Sec. IV-C: position, velocity and attitude of I in G, and biases in I.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NavState {
    pub t_ns: TimeNs,
    pub p_g_i: Vec3,
    pub v_g_i: Vec3,
    /// `^G_I R` as a unit quaternion (I → G).
    pub q_g_i: Quat,
    /// Accelerometer bias `^I b_a` (m/s²).
    pub b_a: Vec3,
    /// Gyro bias `^I b_g` (rad/s).
    pub b_g: Vec3,
}

impl NavState {
    pub fn is_finite(&self) -> bool {
        let q = self.q_g_i.quaternion();
        self.p_g_i
            .iter()
            .chain(self.v_g_i.iter())
            .chain(self.b_a.iter())
            .chain(self.b_g.iter())
            .all(|v| v.is_finite())
            && q.coords.iter().all(|v| v.is_finite())
    }

    /// `x̂` corrected by the error state `δx` (order of [`idx`]; attitude by eqn 14).
    pub fn corrected(&self, dx: &nalgebra::SMatrix<f64, 15, 1>) -> NavState {
        NavState {
            t_ns: self.t_ns,
            p_g_i: self.p_g_i + dx.fixed_rows::<3>(idx::P),
            v_g_i: self.v_g_i + dx.fixed_rows::<3>(idx::V),
            q_g_i: correct_attitude(&self.q_g_i, &dx.fixed_rows::<3>(idx::TH).into()),
            b_a: self.b_a + dx.fixed_rows::<3>(idx::BA),
            b_g: self.b_g + dx.fixed_rows::<3>(idx::BG),
        }
    }
}

/// Propagate `x` from sample `s0` (at `x.t_ns`) to sample `s1`, per eqns 5–9.
pub fn propagate(x: &NavState, s0: &ImuSample, s1: &ImuSample, gravity: f64) -> NavState {
    let dt = dt_s(s0.t_ns, s1.t_ns);
    let g = gravity_g(gravity);
    // eqn 9 at both ends of the step
    let w0 = s0.gyro - x.b_g;
    let w1 = s1.gyro - x.b_g;
    // rotation increment of a linearly varying rate, with the coning correction
    let dtheta = (w0 + w1) * (0.5 * dt) + w0.cross(&w1) * (dt * dt / 12.0);
    let q1 = x.q_g_i * exp_so3(&dtheta); // eqn 7: body-frame increment on the right
                                         // eqn 8 at both ends
    let a0 = x.q_g_i * (s0.accel - x.b_a) + g;
    let a1 = q1 * (s1.accel - x.b_a) + g;
    let v1 = x.v_g_i + (a0 + a1) * (0.5 * dt);
    let p1 = x.p_g_i + x.v_g_i * dt + (a0 * 2.0 + a1) * (dt * dt / 6.0);
    NavState {
        t_ns: s1.t_ns,
        p_g_i: p1,
        v_g_i: v1,
        q_g_i: Quat::new_normalize(*q1.quaternion()),
        b_a: x.b_a,
        b_g: x.b_g,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::{from_yaw_pitch_roll, STANDARD_GRAVITY};

    fn still(t: TimeNs, q: &Quat) -> ImuSample {
        // a level-or-tilted IMU at rest measures −g rotated into I (eqn 2 with a = 0)
        ImuSample {
            t_ns: t,
            gyro: Vec3::zeros(),
            accel: q.inverse() * (-gravity_g(STANDARD_GRAVITY)),
        }
    }

    #[test]
    fn stationary_stays_put() {
        let q = from_yaw_pitch_roll(0.4, 0.05, -0.03);
        let mut x = NavState {
            t_ns: 0,
            p_g_i: Vec3::new(1.0, 2.0, 3.0),
            v_g_i: Vec3::zeros(),
            q_g_i: q,
            b_a: Vec3::zeros(),
            b_g: Vec3::zeros(),
        };
        let mut s0 = still(0, &q);
        for k in 1..=2000 {
            let s1 = still(k * 5_000_000, &q);
            x = propagate(&x, &s0, &s1, STANDARD_GRAVITY);
            s0 = s1;
        }
        assert!((x.p_g_i - Vec3::new(1.0, 2.0, 3.0)).norm() < 1e-9);
        assert!(x.v_g_i.norm() < 1e-10);
    }

    #[test]
    fn constant_turn_is_integrated_accurately() {
        // Circle of radius r at speed v in the horizontal plane, yaw rate v/r, body x along velocity.
        let (r, v) = (20.0, 10.0);
        let wz = v / r;
        let truth = |t: f64| {
            let psi = wz * t;
            let p = Vec3::new(r * psi.sin(), r * (1.0 - psi.cos()), 0.0);
            let vel = Vec3::new(v * psi.cos(), v * psi.sin(), 0.0);
            (p, vel, from_yaw_pitch_roll(psi, 0.0, 0.0))
        };
        let sample = |k: i64| {
            // centripetal accel v²/r to the right (body +y) minus gravity
            ImuSample {
                t_ns: k * 5_000_000,
                gyro: Vec3::new(0.0, 0.0, wz),
                accel: Vec3::new(0.0, v * v / r, -STANDARD_GRAVITY),
            }
        };
        let (p0, v0, q0) = truth(0.0);
        let mut x = NavState {
            t_ns: 0,
            p_g_i: p0,
            v_g_i: v0,
            q_g_i: q0,
            b_a: Vec3::zeros(),
            b_g: Vec3::zeros(),
        };
        let n = 6000; // 30 s at 200 Hz, more than a full circle
        for k in 0..n {
            x = propagate(&x, &sample(k), &sample(k + 1), STANDARD_GRAVITY);
        }
        let (p, vel, q) = truth(n as f64 * 0.005);
        assert!(
            (x.p_g_i - p).norm() < 2e-3,
            "pos err {}",
            (x.p_g_i - p).norm()
        );
        assert!((x.v_g_i - vel).norm() < 2e-4);
        assert!(x.q_g_i.angle_to(&q) < 1e-9);
    }

    #[test]
    fn biases_are_removed_per_eqns_8_9() {
        let q = Quat::identity();
        let b_a = Vec3::new(0.1, -0.2, 0.05);
        let b_g = Vec3::new(0.01, 0.02, -0.03);
        let biased = |t| {
            let s = still(t, &q);
            ImuSample {
                t_ns: t,
                gyro: s.gyro + b_g,
                accel: s.accel + b_a,
            }
        };
        let x = NavState {
            t_ns: 0,
            p_g_i: Vec3::zeros(),
            v_g_i: Vec3::zeros(),
            q_g_i: q,
            b_a,
            b_g,
        };
        let x1 = propagate(&x, &biased(0), &biased(10_000_000), STANDARD_GRAVITY);
        assert!(x1.v_g_i.norm() < 1e-12 && x1.q_g_i.angle() < 1e-12);
    }

    #[test]
    fn interpolation_is_linear() {
        let a = ImuSample {
            t_ns: 0,
            gyro: Vec3::new(0.0, 0.0, 1.0),
            accel: Vec3::new(2.0, 0.0, 0.0),
        };
        let b = ImuSample {
            t_ns: 10,
            gyro: Vec3::new(0.0, 0.0, 3.0),
            accel: Vec3::new(4.0, 0.0, 0.0),
        };
        let m = a.interpolate(&b, 5);
        assert_eq!(m.gyro.z, 2.0);
        assert_eq!(m.accel.x, 3.0);
    }
}
