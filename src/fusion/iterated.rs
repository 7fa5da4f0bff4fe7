//! The iterated EKF linearization of one measurement (Bell & Cathey 1993: Gauss–Newton on the
//! MAP cost): eqn 21 is linearized where the update lands rather than where it starts.
//!
//! Why: a plane seen first while the state is far off (a road plane's line when σ_D is a metre)
//! is linearized at the wrong height, so `∂ρ/∂θ` is wrong; the next line, linearized at the
//! corrected state, then differs in direction from the first, and the pair "observes" a pitch
//! that one rigid scanner geometry cannot (the seed-12 drive: σ_pitch 6 → 1.3 mrad in one line
//! with its error at 18 mrad). Iterating until the linearization no longer moves makes the
//! update's `H` the one at the posterior, which every later line shares.
//!
//! Only the navigation states are iterated; map and scale states keep their estimates. When the
//! first step is linear enough (every ordinary update), the result is the plain EKF's exactly.

use super::filter::Vec15;
use crate::ins::NavState;
use nalgebra::{Matrix2, SMatrix, Vector2};

/// At most this many linearizations per measurement.
pub const MAX_LINEARIZATIONS: usize = 6;

/// A step is linear enough when what the linear model missed over it, `ν`, has `νᵀ R⁻¹ ν`
/// under this, and the Jacobian moved so little that over the prior's spread the two linear
/// models differ by as little, `tr(R⁻¹ ΔH P ΔHᵀ)`: (0.1 σ of the measurement)². The second
/// test is the one that matters for planes: `ρ` is linear in height, so a metre's step in
/// height is "linear", yet `∂ρ/∂θ` moves with it and the posterior would carry the old one.
pub const LINEARITY_TOL: f64 = 0.01;

/// A measurement's linearization at one state: `h(x)` as the residual `z ⊖ h(x)`, and `H`.
pub trait Linearization {
    fn residual(&self) -> Vector2<f64>;
    fn h(&self) -> &SMatrix<f64, 2, 15>;
}

/// The linearization to update with and its residual about `x̂`: `(model at x_N,
/// r_N + H_N δx_N)`, so that the usual update `δx = K r` lands on the iterate; `m0` (the model
/// at `x̂`) is returned unchanged with `r_0` when its step is linear enough. `model` gives the
/// linearization at a state (`None`: not predictable there, and iteration stops), `gain` the
/// navigation rows of `K = P Hᵀ S⁻¹` for a linearization with the prior `P` (`p`, navigation
/// block).
pub fn relinearize<L: Linearization>(
    x_hat: &NavState,
    m0: L,
    p: &SMatrix<f64, 15, 15>,
    r_inv: &Matrix2<f64>,
    model: impl Fn(&NavState) -> Option<L>,
    gain: impl Fn(&L) -> Option<SMatrix<f64, 15, 2>>,
) -> (L, Vector2<f64>) {
    let mut dx = Vec15::zeros();
    let mut m = m0;
    for _ in 1..MAX_LINEARIZATIONS {
        let about_prior = m.residual() + m.h() * dx;
        let Some(k) = gain(&m) else { break };
        let dx_next = k * about_prior;
        let Some(m_next) = model(&x_hat.corrected(&dx_next)) else {
            break;
        };
        if missed_by_linear(&m, &m_next, &(dx_next - dx), r_inv) <= LINEARITY_TOL
            && jacobian_moved(&m, &m_next, p, r_inv) <= LINEARITY_TOL
        {
            return (m, about_prior);
        }
        dx = dx_next;
        m = m_next;
    }
    let about_prior = m.residual() + m.h() * dx;
    (m, about_prior)
}

/// `νᵀ R⁻¹ ν` for `ν = h(x + step) − h(x) − H step`, from the residuals (`r = z ⊖ h`, so the
/// angle's wrap is the models' business): what the linear model at `m` missed over `step`.
fn missed_by_linear<L: Linearization>(
    m: &L,
    m_next: &L,
    step: &Vec15,
    r_inv: &Matrix2<f64>,
) -> f64 {
    let nu = m.residual() - m_next.residual() - m.h() * step;
    (nu.transpose() * r_inv * nu)[0]
}

/// `tr(R⁻¹ ΔH P ΔHᵀ)`, `ΔH = H_next − H`: how far apart the two linear models are over the
/// prior's spread, in units of the measurement's variance.
fn jacobian_moved<L: Linearization>(
    m: &L,
    m_next: &L,
    p: &SMatrix<f64, 15, 15>,
    r_inv: &Matrix2<f64>,
) -> f64 {
    let dh = m_next.h() - m.h();
    (r_inv * dh * p * dh.transpose()).trace()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::{idx, Quat, Vec3};

    /// A range-and-bearing measurement of a point from the horizontal position: nonlinear.
    struct RangeBearing {
        r: Vector2<f64>,
        h: SMatrix<f64, 2, 15>,
    }

    impl Linearization for RangeBearing {
        fn residual(&self) -> Vector2<f64> {
            self.r
        }
        fn h(&self) -> &SMatrix<f64, 2, 15> {
            &self.h
        }
    }

    fn state(n: f64, e: f64) -> NavState {
        NavState {
            t_ns: 0,
            p_g_i: Vec3::new(n, e, 0.0),
            v_g_i: Vec3::zeros(),
            q_g_i: Quat::identity(),
            b_a: Vec3::zeros(),
            b_g: Vec3::zeros(),
        }
    }

    fn range_bearing(x: &NavState, z: &Vector2<f64>, target: &Vector2<f64>) -> RangeBearing {
        let d = target - x.p_g_i.xy();
        let r2 = d.norm_squared();
        let pred = Vector2::new(r2.sqrt(), d.y.atan2(d.x));
        let mut h = SMatrix::<f64, 2, 15>::zeros();
        h[(0, idx::P)] = -d.x / r2.sqrt();
        h[(0, idx::P + 1)] = -d.y / r2.sqrt();
        h[(1, idx::P)] = d.y / r2;
        h[(1, idx::P + 1)] = -d.x / r2;
        RangeBearing { r: z - pred, h }
    }

    fn gain(p: &SMatrix<f64, 15, 15>, r: &Matrix2<f64>, m: &RangeBearing) -> SMatrix<f64, 15, 2> {
        let s = m.h * p * m.h.transpose() + r;
        p * m.h.transpose() * s.try_inverse().unwrap()
    }

    /// The MAP cost `‖δx‖²_P⁻¹ + ‖z ⊖ h(x̂ + δx)‖²_R⁻¹` of a horizontal position.
    fn map_cost(
        p_inv: &nalgebra::Matrix2<f64>,
        r_inv: &Matrix2<f64>,
        z: &Vector2<f64>,
        t: &Vector2<f64>,
        dn: f64,
        de: f64,
    ) -> f64 {
        let dx = Vector2::new(dn, de);
        let m = range_bearing(&state(dn, de), z, t);
        (dx.transpose() * p_inv * dx)[0] + (m.r.transpose() * r_inv * m.r)[0]
    }

    /// A far-off prior and a precise close measurement: the iterate is the MAP estimate (a fine
    /// grid search of the cost agrees to its spacing), which one EKF step misses by metres.
    #[test]
    fn the_iterate_is_the_map_estimate_and_one_step_is_not() {
        let mut p = SMatrix::<f64, 15, 15>::identity() * 1e-6;
        p[(0, 0)] = 4.0;
        p[(1, 1)] = 4.0;
        let r = Matrix2::from_diagonal(&Vector2::new(0.01f64.powi(2), 0.002f64.powi(2)));
        let r_inv = r.try_inverse().unwrap();
        let target = Vector2::new(3.0, 1.0);
        let truth = state(1.5, -2.0);
        let z = Vector2::new(
            (target - truth.p_g_i.xy()).norm(),
            (target.y - truth.p_g_i.y).atan2(target.x - truth.p_g_i.x),
        );
        let x_hat = state(0.0, 0.0);
        let m0 = range_bearing(&x_hat, &z, &target);
        let ekf = gain(&p, &r, &m0) * m0.r;
        let (m, about) = relinearize(
            &x_hat,
            range_bearing(&x_hat, &z, &target),
            &p,
            &r_inv,
            |x| Some(range_bearing(x, &z, &target)),
            |m| Some(gain(&p, &r, m)),
        );
        let iekf = gain(&p, &r, &m) * about;
        let p_inv = nalgebra::Matrix2::new(0.25, 0.0, 0.0, 0.25);
        let mut best = (f64::INFINITY, 0.0, 0.0);
        for i in 0..=400 {
            for j in 0..=400 {
                let (dn, de) = (1.0 + i as f64 * 0.0025, -2.5 + j as f64 * 0.0025);
                let c = map_cost(&p_inv, &r_inv, &z, &target, dn, de);
                if c < best.0 {
                    best = (c, dn, de);
                }
            }
        }
        let off = |dx: &Vec15| ((dx[0] - best.1).powi(2) + (dx[1] - best.2).powi(2)).sqrt();
        assert!(
            off(&iekf) < 0.005,
            "iterate {:?} vs MAP {best:?}",
            iekf.rows(0, 2)
        );
        assert!(
            off(&ekf) > 0.5,
            "one EKF step {:?} was already there",
            ekf.rows(0, 2)
        );
    }

    /// A linear measurement (and any step the linear model predicts well) returns the model at
    /// `x̂` and its own residual: the plain EKF update, bit for bit.
    #[test]
    fn a_linear_step_is_the_plain_ekf() {
        let p = SMatrix::<f64, 15, 15>::identity() * 0.5;
        let r = Matrix2::identity() * 0.01;
        let mut h = SMatrix::<f64, 2, 15>::zeros();
        h[(0, idx::P)] = 1.0;
        h[(1, idx::P + 2)] = -2.0;
        let z = Vector2::new(0.7, -0.3);
        let lin = |x: &NavState| RangeBearing {
            r: z - h * Vec15::from_iterator(x.p_g_i.iter().cloned().chain([0.0; 12])),
            h,
        };
        let x_hat = state(0.2, 0.1);
        let (m, about) = relinearize(
            &x_hat,
            lin(&x_hat),
            &p,
            &r.try_inverse().unwrap(),
            |x| Some(lin(x)),
            |m| Some(gain(&p, &r, m)),
        );
        assert_eq!(about, lin(&x_hat).r);
        assert_eq!(m.h, h);
    }
}
