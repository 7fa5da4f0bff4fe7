//! The line a mapped plane cuts in the scan plane: the closed form of eqn 21 and the residual
//! model of eqns 40–60.
//!
//! With `^L a = ^L_G R ^G π` and `^L d = ^G d − ^G π · (^G p_I + ^G_I R ^I p_L)` (eqn 18), the
//! predicted line is `φ̂ = atan2(sgn(d) a2, sgn(d) a1)`, `ρ̂ = |d| / √(a1² + a2²)` — the paper's
//! `arctan(sgn(d) a2/a1)` read as the direction of the foot of the perpendicular (eqn 64).
//!
//! Two notes on the paper's Jacobians, both settled by the finite-difference tests below:
//! `∂φ/∂a = [−a2, a1, 0] / μ` carries no `sgn(d)` (the sign cancels inside atan2), and the second
//! term of eqn 53/58 multiplies `|^L d|`, not `^L d`.

use crate::conventions::{idx, skew, Quat, Vec3};
use crate::map::{ErrorFrame, Plane};
use nalgebra::{SMatrix, Vector2};
use serde::{Deserialize, Serialize};

/// LIDAR extrinsics: `^I_L R` (L → I) and the lever arm `^I p_L` (m, in I).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Extrinsics {
    pub q_i_l: Quat,
    pub p_i_l: Vec3,
}

impl Extrinsics {
    /// A point of L in I: `^I p = ^I p_L + ^I_L R ^L p`.
    pub fn point_in_i(&self, p_l: &Vec3) -> Vec3 {
        self.p_i_l + self.q_i_l * p_l
    }
}

/// Below this `√μ = √(a1² + a2²)` the scan plane is within ~0.06° of parallel to the plane.
pub const MIN_SQRT_MU: f64 = 1e-3;
/// Below this `|^L d|` (m) the sensor lies on the plane.
pub const MIN_ABS_D: f64 = 1e-6;

/// A predicted line `χ̂ = [φ̂ ρ̂]ᵀ` and the intermediate quantities of eqns 18 and 21.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinePrediction {
    pub phi: f64,
    pub rho: f64,
    /// ^L d (signed, m).
    pub d_l: f64,
    /// ^L a = ^L_G R ^G π.
    pub a_l: Vec3,
}

impl LinePrediction {
    pub fn chi(&self) -> Vector2<f64> {
        Vector2::new(self.phi, self.rho)
    }
}

/// Eqn 21 for a plane `(π, d)`, or `None` where the line does not exist or is ill-defined
/// (scan plane parallel to the plane, or the sensor on it).
pub fn predict(
    normal: &Vec3,
    d: f64,
    p_g_i: &Vec3,
    q_g_i: &Quat,
    ext: &Extrinsics,
) -> Option<LinePrediction> {
    let q_l_g = ext.q_i_l.inverse() * q_g_i.inverse();
    let a = q_l_g * normal;
    let p_g_l = p_g_i + q_g_i * ext.p_i_l;
    let d_l = d - normal.dot(&p_g_l);
    let mu = a.x * a.x + a.y * a.y;
    let smu = mu.sqrt();
    if !(smu >= MIN_SQRT_MU && d_l.abs() >= MIN_ABS_D && d_l.is_finite()) {
        return None;
    }
    let s = d_l.signum();
    Some(LinePrediction {
        phi: (s * a.y).atan2(s * a.x),
        rho: d_l.abs() / smu,
        d_l,
        a_l: a,
    })
}

/// Residual Jacobians at a prediction: `H` (2×15) of eqn 60 with respect to the error state of
/// eqn 11, and `H_c` (2×3) with respect to the plane's error `(δd, e1, e2)` in the error frame of
/// the mapped plane (see [`Plane::perturbed`]); `plane` is the plane as currently estimated.
pub fn jacobians(
    plane: &Plane,
    frame: &ErrorFrame,
    pred: &LinePrediction,
    p_g_i: &Vec3,
    q_g_i: &Quat,
    ext: &Extrinsics,
) -> (SMatrix<f64, 2, 15>, SMatrix<f64, 2, 3>) {
    let pi = plane.normal;
    let a = pred.a_l;
    let mu = a.x * a.x + a.y * a.y;
    let smu = mu.sqrt();
    let s = pred.d_l.signum();
    let r_l_g = (ext.q_i_l.inverse() * q_g_i.inverse())
        .to_rotation_matrix()
        .into_inner();
    let lever_g = q_g_i * ext.p_i_l;
    // ∂φ/∂a (eqn 48 without the sign) and ∂ρ/∂a = |d| κᵀ, ∂ρ/∂d = sgn(d)/√μ
    let dphi_da = SMatrix::<f64, 1, 3>::new(-a.y / mu, a.x / mu, 0.0);
    let kappa = SMatrix::<f64, 1, 3>::new(a.x, a.y, 0.0) * (-1.0 / (mu * smu));
    let drho_da = kappa * pred.d_l.abs();
    let drho_dd = s / smu;
    // eqn 46 and eqn 57
    let da_dth = r_l_g * skew(&pi);
    let dd_dth = pi.transpose() * skew(&lever_g);
    let mut h = SMatrix::<f64, 2, 15>::zeros();
    h.fixed_view_mut::<1, 3>(0, idx::TH)
        .copy_from(&(dphi_da * da_dth));
    h.fixed_view_mut::<1, 3>(1, idx::P)
        .copy_from(&(-pi.transpose() * drho_dd)); // eqn 52
    h.fixed_view_mut::<1, 3>(1, idx::TH)
        .copy_from(&(dd_dth * drho_dd + drho_da * da_dth)); // eqn 58
                                                            // map error (see Plane::perturbed): ∂a/∂e = R_lg [t1 t2], ∂d/∂e = [t1 t2]ᵀ (c − p_G_L), ∂d/∂δd = 1
    let (t1, t2) = (frame.t1, frame.t2);
    let rel = frame.pivot - (p_g_i + lever_g);
    let mut hc = SMatrix::<f64, 2, 3>::zeros();
    hc[(1, 0)] = drho_dd;
    for (k, t) in [t1, t2].iter().enumerate() {
        let da = r_l_g * t;
        let dd = t.dot(&rel);
        hc[(0, 1 + k)] = (dphi_da * da)[0];
        hc[(1, 1 + k)] = (drho_da * da)[0] + drho_dd * dd;
    }
    (h, hc)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::{correct_attitude, from_yaw_pitch_roll, wrap_angle};
    use rand::{Rng, SeedableRng};

    fn ext_right_pointing(tilt: f64) -> Extrinsics {
        // L's x along I's y (right), L's z up (−I z), pitched by `tilt` about L's x
        let base = Quat::from_matrix(&nalgebra::Matrix3::new(
            0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0,
        ));
        Extrinsics {
            q_i_l: base * Quat::from_euler_angles(tilt, 0.0, 0.0),
            p_i_l: Vec3::new(0.5, 0.8, -0.3),
        }
    }

    /// A frame check that fails on a sign or transpose error: a car heading north with a LIDAR on
    /// its right pointing right sees a wall 5 m east of the IMU straight ahead in L (φ = 0), at
    /// 5 m − 0.8 m lever arm.
    #[test]
    fn wall_to_the_right_is_straight_ahead_in_l() {
        let ext = ext_right_pointing(0.0);
        let wall = Plane::vertical_wall(1, [-50.0, 5.0], [50.0, 5.0], -10.0, 2.0);
        let pred = predict(
            &wall.normal,
            wall.d,
            &Vec3::zeros(),
            &Quat::identity(),
            &ext,
        )
        .unwrap();
        assert!(pred.phi.abs() < 1e-12, "φ = {}", pred.phi);
        assert!((pred.rho - 4.2).abs() < 1e-12, "ρ = {}", pred.rho);
        // heading east, the wall is ahead of the car: L's y is I's x (forward), so the foot of the
        // perpendicular points along L's +y, at 5 m − 0.5 m lever arm
        let east = from_yaw_pitch_roll(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let pred = predict(&wall.normal, wall.d, &Vec3::zeros(), &east, &ext).unwrap();
        assert!(
            (pred.phi - std::f64::consts::FRAC_PI_2).abs() < 1e-12,
            "φ = {}",
            pred.phi
        );
        assert!((pred.rho - (5.0 - 0.5)).abs() < 1e-12);
    }

    /// Eqn 21 is exact under full 6-DOF motion: ray-plane intersections of beams in L's x-y plane
    /// lie on the predicted line.
    #[test]
    fn predicted_line_holds_the_ray_hits() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for _ in 0..200 {
            let (plane, p, q, ext) = random_case(&mut rng);
            let Some(pred) = predict(&plane.normal, plane.d, &p, &q, &ext) else {
                continue;
            };
            let q_g_l = q * ext.q_i_l;
            let o = p + q * ext.p_i_l;
            for k in 0..16 {
                let th = -3.0 + k as f64 * 0.4;
                let dir = q_g_l * Vec3::new(th.cos(), th.sin(), 0.0);
                let den = plane.normal.dot(&dir);
                if den.abs() < 1e-6 {
                    continue;
                }
                let t = (plane.d - plane.normal.dot(&o)) / den;
                let hit_l = q_g_l.inverse() * (o + dir * t - o);
                assert!(hit_l.z.abs() < 1e-9);
                let on_line = pred.phi.cos() * hit_l.x + pred.phi.sin() * hit_l.y - pred.rho;
                assert!(on_line.abs() < 1e-8 * (1.0 + t.abs()), "off by {on_line}");
            }
        }
    }

    #[test]
    fn degenerate_geometry_gives_no_prediction() {
        let ext = Extrinsics {
            q_i_l: Quat::identity(),
            p_i_l: Vec3::zeros(),
        };
        let floor = Plane {
            normal: Vec3::z(),
            d: 2.0,
            ..Plane::vertical_wall(1, [0.0, 0.0], [1.0, 0.0], -1.0, 0.0)
        };
        assert!(
            predict(
                &floor.normal,
                floor.d,
                &Vec3::zeros(),
                &Quat::identity(),
                &ext
            )
            .is_none(),
            "scan plane parallel"
        );
        let wall = Plane::vertical_wall(2, [0.0, -5.0], [0.0, 5.0], -3.0, 1.0);
        assert!(
            predict(
                &wall.normal,
                wall.d,
                &Vec3::zeros(),
                &Quat::identity(),
                &ext
            )
            .is_none(),
            "sensor on the plane"
        );
        assert!(predict(
            &wall.normal,
            f64::NAN,
            &Vec3::zeros(),
            &Quat::identity(),
            &ext
        )
        .is_none());
    }

    fn random_case(rng: &mut rand_chacha::ChaCha8Rng) -> (Plane, Vec3, Quat, Extrinsics) {
        let n = Vec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-0.5..0.5),
        )
        .normalize();
        let plane = Plane {
            normal: n,
            d: rng.random_range(1.0..3000.0),
            sigma_d: 0.05,
            sigma_normal: 0.005,
            ..Plane::vertical_wall(1, [0.0, 0.0], [1.0, 0.0], -1.0, 0.0)
        };
        let p = n
            * (plane.d
                - rng.random_range(3.0..25.0) * if rng.random_bool(0.5) { 1.0 } else { -1.0 })
            + Vec3::new(
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(-5.0..5.0),
            );
        let q = from_yaw_pitch_roll(
            rng.random_range(-3.1..3.1),
            rng.random_range(-0.2..0.2),
            rng.random_range(-0.2..0.2),
        );
        let ext = Extrinsics {
            q_i_l: from_yaw_pitch_roll(
                rng.random_range(-3.1..3.1),
                rng.random_range(-0.3..0.3),
                rng.random_range(-3.1..3.1),
            ),
            p_i_l: Vec3::new(
                rng.random_range(-1.5..1.5),
                rng.random_range(-1.5..1.5),
                rng.random_range(-1.5..1.5),
            ),
        };
        (plane, p, q, ext)
    }

    /// Every Jacobian against central finite differences of the full nonlinear prediction, over
    /// random states, tilted LIDARs with lever arms, and planes.
    #[test]
    fn jacobians_match_central_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let mut checked = 0;
        for _ in 0..500 {
            let (plane, p, q, ext) = random_case(&mut rng);
            let Some(pred) = predict(&plane.normal, plane.d, &p, &q, &ext) else {
                continue;
            };
            if pred.a_l.xy().norm() < 0.2 {
                continue; // FD is ill-conditioned near grazing; the analytic form is still exact
            }
            let (h, hc) = jacobians(&plane, &plane.error_frame(), &pred, &p, &q, &ext);
            let eval = |dp: Vec3, dth: Vec3, pl: &Plane| {
                let r = predict(
                    &pl.normal,
                    pl.d,
                    &(p + dp),
                    &correct_attitude(&q, &dth),
                    &ext,
                )
                .unwrap();
                Vector2::new(wrap_angle(r.phi - pred.phi), r.rho - pred.rho)
            };
            let eps = 1e-6;
            for k in 0..6 {
                let mut e = Vec3::zeros();
                e[k % 3] = eps;
                let (plus, minus) = if k < 3 {
                    (
                        eval(e, Vec3::zeros(), &plane),
                        eval(-e, Vec3::zeros(), &plane),
                    )
                } else {
                    (
                        eval(Vec3::zeros(), e, &plane),
                        eval(Vec3::zeros(), -e, &plane),
                    )
                };
                let fd = (plus - minus) / (2.0 * eps);
                let col = if k < 3 { idx::P + k } else { idx::TH + k - 3 };
                for r in 0..2 {
                    let an = h[(r, col)];
                    assert!(
                        (an - fd[r]).abs() < 1e-5 * (1.0 + an.abs()),
                        "H[{r},{col}] analytic {an} fd {}",
                        fd[r]
                    );
                }
            }
            for k in 0..3 {
                let mut d = [0.0; 3];
                d[k] = eps;
                let plus = eval(
                    Vec3::zeros(),
                    Vec3::zeros(),
                    &plane.perturbed(d[0], d[1], d[2]),
                );
                let minus = eval(
                    Vec3::zeros(),
                    Vec3::zeros(),
                    &plane.perturbed(-d[0], -d[1], -d[2]),
                );
                let fd = (plus - minus) / (2.0 * eps);
                for r in 0..2 {
                    let an = hc[(r, k)];
                    assert!(
                        (an - fd[r]).abs() < 1e-4 * (1.0 + an.abs()),
                        "Hc[{r},{k}] analytic {an} fd {}",
                        fd[r]
                    );
                }
            }
            // velocity and bias columns are zero (eqns 49, 59)
            assert!(
                h.fixed_view::<2, 3>(0, idx::V).norm() == 0.0
                    && h.fixed_view::<2, 6>(0, idx::BA).norm() == 0.0
            );
            checked += 1;
        }
        assert!(checked > 300, "{checked}");
    }
}
