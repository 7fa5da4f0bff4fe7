//! The one place that defines frames, rotations, error angles, units and time.
//!
//! * **G** — local North-East-Down frame, non-rotating and non-accelerating (paper Sec. III).
//!   Gravity is `+g` along G's z (down).
//! * **I** — IMU (body) frame: x forward, y right, z down.
//! * **L** — LIDAR frame: the scan lies in L's x-y plane, beam angle θ measured from x towards y,
//!   `^L p = R [cos θ, sin θ, 0]ᵀ` (paper Sec. V-B).
//! * Rotations are named `q_a_b` / `r_a_b`: they map vectors in frame b to frame a
//!   (`v_a = q_a_b * v_b`). `q_g_i` is the paper's `^G_I R`.
//! * Attitude error (eqn 12): `^G_I R̂ = (I − ⌊δθ×⌋) ^G_I R`, so the truth is
//!   `R = exp(⌊δθ×⌋) R̂` — δθ is a small rotation resolved in G, applied on the left.
//! * Error state (eqn 11) is ordered `[δp, δv, δθ, δb_a, δb_g]`, with `x̃ = x − x̂`.
//! * Units: SI (m, s, rad, m/s², rad/s); time is integer nanoseconds ([`TimeNs`]).
//! * ROS (REP-103/105) uses FLU bodies and ENU worlds; [`ros`] converts them, and nothing else
//!   in the crate may.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

pub type Vec3 = Vector3<f64>;
pub type Mat3 = Matrix3<f64>;
pub type Quat = UnitQuaternion<f64>;

/// Time stamps and durations, in integer nanoseconds. All time comes from messages.
pub type TimeNs = i64;
pub const NS_PER_S: i64 = 1_000_000_000;

/// Seconds between two stamps (`b − a`).
pub fn dt_s(a: TimeNs, b: TimeNs) -> f64 {
    (b - a) as f64 * 1e-9
}

pub fn s_to_ns(s: f64) -> TimeNs {
    (s * 1e9).round() as TimeNs
}

pub fn ns_to_s(t: TimeNs) -> f64 {
    t as f64 * 1e-9
}

/// A configured duration in milliseconds as nanoseconds.
pub const fn ms_to_ns(ms: u64) -> TimeNs {
    ms as TimeNs * 1_000_000
}

/// Standard gravity magnitude (m/s²); the default of every configuration.
pub const STANDARD_GRAVITY: f64 = 9.80665;

/// Gravity vector in G (NED: down is +z).
pub fn gravity_g(magnitude: f64) -> Vec3 {
    Vec3::new(0.0, 0.0, magnitude)
}

/// Error-state layout (eqn 11): offsets of each 3-block and the total size.
pub mod idx {
    pub const P: usize = 0;
    pub const V: usize = 3;
    pub const TH: usize = 6;
    pub const BA: usize = 9;
    pub const BG: usize = 12;
    pub const N: usize = 15;
}

/// `⌊ω×⌋` of paper eqn 4: `skew(a) * b == a × b`.
pub fn skew(w: &Vec3) -> Mat3 {
    Mat3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// Rotation by the exponential map of a rotation vector.
pub fn exp_so3(rotvec: &Vec3) -> Quat {
    Quat::from_scaled_axis(*rotvec)
}

/// Apply an attitude correction δθ (eqn 14): `R = (I + ⌊δθ×⌋) R̂`, done exactly by the exponential map.
pub fn correct_attitude(q_g_i_hat: &Quat, dtheta_g: &Vec3) -> Quat {
    exp_so3(dtheta_g) * q_g_i_hat
}

/// The attitude error δθ of eqn 12 between a true and an estimated `q_g_i`.
pub fn attitude_error(q_g_i_true: &Quat, q_g_i_hat: &Quat) -> Vec3 {
    (q_g_i_true * q_g_i_hat.inverse()).scaled_axis()
}

/// Wrap an angle to `[−π, π]` (used for the φ residual, eqn 40).
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    // |a| < 2π: `a % 2π` is `a` exactly, so `rem_euclid` is `a` or `a + 2π`; skip the fmod
    let mut r = if a.abs() < two_pi {
        if a < 0.0 {
            a + two_pi
        } else {
            a
        }
    } else {
        a.rem_euclid(two_pi)
    };
    if r > std::f64::consts::PI {
        r -= two_pi;
    }
    r
}

/// Yaw, pitch, roll (rad) of `q_g_i`, aerospace ZYX order: `R = Rz(yaw) Ry(pitch) Rx(roll)`.
pub fn yaw_pitch_roll(q_g_i: &Quat) -> (f64, f64, f64) {
    let (roll, pitch, yaw) = q_g_i.euler_angles();
    (yaw, pitch, roll)
}

/// `q_g_i` from yaw, pitch, roll (rad), ZYX order.
pub fn from_yaw_pitch_roll(yaw: f64, pitch: f64, roll: f64) -> Quat {
    Quat::from_euler_angles(roll, pitch, yaw)
}

/// The one conversion between ROS's conventions (REP-103: body x forward, y left, z up — FLU;
/// world East-North-Up — ENU) and this crate's (FRD bodies, NED world).
pub mod ros {
    use super::{Mat3, Quat, Vec3};
    use nalgebra::Matrix3;

    /// FLU ↔ FRD: flips y and z (its own inverse).
    pub fn r_frd_flu() -> Mat3 {
        Matrix3::from_diagonal(&Vec3::new(1.0, -1.0, -1.0))
    }

    /// ENU ↔ NED: swaps x and y, flips z (its own inverse).
    pub fn r_ned_enu() -> Mat3 {
        Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
    }

    /// A body-frame vector (IMU rates, specific force, lever arm) from FLU to FRD.
    pub fn frd_from_flu(v_flu: &Vec3) -> Vec3 {
        r_frd_flu() * v_flu
    }

    /// A world vector from ENU to NED.
    pub fn ned_from_enu(v_enu: &Vec3) -> Vec3 {
        r_ned_enu() * v_enu
    }

    /// A world covariance from ENU to NED.
    pub fn ned_cov_from_enu(c_enu: &Mat3) -> Mat3 {
        r_ned_enu() * c_enu * r_ned_enu().transpose()
    }

    fn quat_of(m: Mat3) -> Quat {
        Quat::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m))
    }

    /// A body→world orientation from ROS (`q_enu_flu`) to this crate's `q_g_i` (NED ← FRD).
    pub fn q_ned_frd(q_enu_flu: &Quat) -> Quat {
        quat_of(r_ned_enu() * q_enu_flu.to_rotation_matrix().matrix() * r_frd_flu())
    }

    /// A sensor mounting from ROS (`q_flu_sensor`, a sensor frame in a FLU body) to FRD; the
    /// sensor's own axes stay as ROS defines them (a LaserScan's angle from x towards y).
    /// When the sensor is itself FLU-like, its z is up: L's beam angle runs counter-clockwise.
    pub fn q_frd_sensor(q_flu_sensor: &Quat) -> Quat {
        quat_of(r_frd_flu() * q_flu_sensor.to_rotation_matrix().matrix())
    }

    /// Back to ROS for outputs: a body vector from FRD to FLU.
    pub fn flu_from_frd(v_frd: &Vec3) -> Vec3 {
        r_frd_flu().transpose() * v_frd
    }

    /// Back to ROS for outputs: a world vector from NED to ENU.
    pub fn enu_from_ned(v_ned: &Vec3) -> Vec3 {
        r_ned_enu().transpose() * v_ned
    }

    /// Back to ROS for outputs: a world covariance from NED to ENU.
    pub fn enu_cov_from_ned(c_ned: &Mat3) -> Mat3 {
        r_ned_enu().transpose() * c_ned * r_ned_enu()
    }

    /// Back to ROS for outputs: a body covariance from FRD to FLU.
    pub fn flu_cov_from_frd(c_frd: &Mat3) -> Mat3 {
        r_frd_flu().transpose() * c_frd * r_frd_flu()
    }

    /// Back to ROS for outputs: `q_enu_flu` from `q_g_i`.
    pub fn q_enu_flu(q_ned_frd: &Quat) -> Quat {
        quat_of(r_ned_enu() * q_ned_frd.to_rotation_matrix().matrix() * r_frd_flu())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fmod-free path of `wrap_angle` gives the bits `rem_euclid` gives.
    #[test]
    fn wrap_angle_matches_rem_euclid() {
        let reference = |a: f64| {
            let mut r = a.rem_euclid(std::f64::consts::TAU);
            if r > std::f64::consts::PI {
                r -= std::f64::consts::TAU;
            }
            r
        };
        let tau = std::f64::consts::TAU;
        let mut cases = vec![0.0, -0.0, 1e-300, -1e-300, tau, -tau, 3.0 * tau, f64::NAN];
        for k in -2000i32..=2000 {
            let a = k as f64 * 0.0071 + 1e-9 * k as f64;
            cases.extend([a, a * 1e-7, tau.next_down() * k.signum() as f64]);
        }
        for pi in [std::f64::consts::PI, -std::f64::consts::PI] {
            cases.extend([pi, pi.next_up(), pi.next_down()]);
        }
        for a in cases {
            assert_eq!(wrap_angle(a).to_bits(), reference(a).to_bits(), "{a:e}");
        }
    }

    #[test]
    fn skew_is_cross_product() {
        let a = Vec3::new(0.3, -1.2, 2.0);
        let b = Vec3::new(-0.7, 0.4, 1.1);
        assert!((skew(&a) * b - a.cross(&b)).norm() < 1e-15);
        assert!((skew(&a) + skew(&a).transpose()).norm() < 1e-15);
    }

    #[test]
    fn attitude_error_follows_eqn_12() {
        // R̂ = (I − ⌊δθ×⌋) R to first order: build R̂ from R and a small δθ and recover δθ.
        let r = from_yaw_pitch_roll(0.7, -0.1, 0.2);
        let dth = Vec3::new(1e-4, -2e-4, 3e-4);
        let r_hat_mat = (Mat3::identity() - skew(&dth)) * r.to_rotation_matrix().matrix();
        let r_hat = Quat::from_matrix(&r_hat_mat);
        let got = attitude_error(&r, &r_hat);
        assert!((got - dth).norm() < 1e-7, "{got:?}");
        // and the correction undoes the error
        let back = correct_attitude(&r_hat, &dth);
        assert!(back.angle_to(&r) < 1e-7);
        // a sign error would show: the opposite correction doubles the error
        assert!(correct_attitude(&r_hat, &(-dth)).angle_to(&r) > 1.9 * dth.norm());
    }

    #[test]
    fn ned_yaw_convention() {
        // Yaw 90° points body x (forward) east; body z stays down; gravity is down.
        let q = from_yaw_pitch_roll(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let fwd = q * Vec3::x();
        assert!((fwd - Vec3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
        let right = q * Vec3::y();
        assert!(
            (right - Vec3::new(-1.0, 0.0, 0.0)).norm() < 1e-12,
            "right of east is south"
        );
        assert!((q * Vec3::z() - Vec3::z()).norm() < 1e-12);
        assert!(gravity_g(STANDARD_GRAVITY).z > 0.0);
        // positive pitch raises the nose: forward gets a negative down component
        let qp = from_yaw_pitch_roll(0.0, 0.1, 0.0);
        assert!((qp * Vec3::x()).z < 0.0);
        let (y, p, r) = yaw_pitch_roll(&from_yaw_pitch_roll(0.3, -0.2, 0.1));
        assert!((y - 0.3).abs() < 1e-12 && (p + 0.2).abs() < 1e-12 && (r - 0.1).abs() < 1e-12);
    }

    #[test]
    fn wrap_and_time() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-15);
        assert!((wrap_angle(7.0) - (7.0 - std::f64::consts::TAU)).abs() < 1e-12);
        assert_eq!(s_to_ns(1.5), 1_500_000_000);
        assert!((dt_s(0, 5_000_000) - 0.005).abs() < 1e-15);
    }

    #[test]
    fn ros_frames_convert_once_and_correctly() {
        use super::ros::*;
        // A ROS vehicle facing east (yaw 0 in ENU) faces east in NED: yaw 90°.
        let q_ros = Quat::identity();
        let q = q_ned_frd(&q_ros);
        assert!((q * Vec3::x() - Vec3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
        // its left (ROS +y, north) is our −y body axis, pointing north
        assert!((q * Vec3::new(0.0, -1.0, 0.0) - Vec3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        let (yaw, pitch, roll) = yaw_pitch_roll(&q);
        assert!(
            (yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12
                && pitch.abs() < 1e-12
                && roll.abs() < 1e-12
        );
        // ROS yaw +30° (counter-clockwise from east, towards north) is NED yaw 60°
        let q30 = q_ned_frd(&Quat::from_euler_angles(0.0, 0.0, 30f64.to_radians()));
        assert!((yaw_pitch_roll(&q30).0 - 60f64.to_radians()).abs() < 1e-12);
        assert!(
            q_enu_flu(&q30).angle_to(&Quat::from_euler_angles(0.0, 0.0, 30f64.to_radians()))
                < 1e-12
        );
        // a level IMU at rest reads +g up in FLU, and specific force is −g along NED down in FRD
        let f = frd_from_flu(&Vec3::new(0.0, 0.0, 9.8));
        assert!((f - Vec3::new(0.0, 0.0, -9.8)).norm() < 1e-12);
        // ENU east 1, north 2, up 3 → NED north 2, east 1, down −3
        assert_eq!(
            ned_from_enu(&Vec3::new(1.0, 2.0, 3.0)),
            Vec3::new(2.0, 1.0, -3.0)
        );
        let c = ned_cov_from_enu(&Mat3::from_diagonal(&Vec3::new(1.0, 4.0, 9.0)));
        assert_eq!(c, Mat3::from_diagonal(&Vec3::new(4.0, 1.0, 9.0)));
        // and back, for outputs: NED north 2, east 1, down −3 → ENU 1, 2, 3; FRD right → FLU −y
        assert_eq!(
            enu_from_ned(&Vec3::new(2.0, 1.0, -3.0)),
            Vec3::new(1.0, 2.0, 3.0)
        );
        assert_eq!(
            flu_from_frd(&Vec3::new(1.0, 2.0, 3.0)),
            Vec3::new(1.0, -2.0, -3.0)
        );
        let c = enu_cov_from_ned(&Mat3::new(4.0, 0.5, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0, 9.0));
        assert_eq!(c, Mat3::new(1.0, 0.5, 0.0, 0.5, 4.0, 0.0, 0.0, 0.0, 9.0));
        let c = flu_cov_from_frd(&Mat3::new(1.0, 0.5, 0.0, 0.5, 4.0, 0.0, 0.0, 0.0, 9.0));
        assert_eq!(c, Mat3::new(1.0, -0.5, 0.0, -0.5, 4.0, 0.0, 0.0, 0.0, 9.0));
    }
}
