//! One INS step with its covariance: the state by eqns 5–9 and `P` by eqn 16. Shared by the
//! fusion filter and the low-latency propagator, so both propagate identically.

use super::error_model::{discretize, error_dynamics, Mat15};
use super::mechanization::{propagate, ImuSample, NavState};
use super::noise::ImuNoise;

/// Propagate `(x, p)` from IMU sample `prev` (at `x`'s time) to `s`; returns `Φ_k` as well.
/// The specific force of the step is the one measured at `prev` (eqn 15 held constant).
pub fn step_with_cov(
    x: &NavState,
    p: &Mat15,
    prev: &ImuSample,
    s: &ImuSample,
    noise: &ImuNoise,
    gravity: f64,
) -> (NavState, Mat15, Mat15) {
    let dt = crate::conventions::dt_s(prev.t_ns, s.t_ns);
    let r = x.q_g_i.to_rotation_matrix().into_inner();
    let f_g = r * (prev.accel - x.b_a);
    let (f, qc) = error_dynamics(&r, &f_g, noise);
    let d = discretize(&f, &qc, dt);
    let p = d.phi * p * d.phi.transpose() + d.qd;
    let p = (p + p.transpose()) * 0.5;
    (propagate(x, prev, s, gravity), p, d.phi)
}
