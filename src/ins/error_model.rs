//! The INS error model: eqn 15's `F_c`, `G_c` (Farrell, *Aided Navigation*, Sec. 11.4, for a
//! non-rotating G) and their discretization into `Φ_k`, `Qd_k` for eqn 16.
//!
//! Linearizing eqns 3–4 against 5–9 with the attitude error of eqn 12 gives
//! ```text
//! δṗ  = δv
//! δv̇  = −⌊f_G×⌋ δθ − R̂ δb_a − R̂ n_a          f_G = R̂ (a_m − b̂_a)
//! δθ̇  = −R̂ δb_g − R̂ n_g
//! δḃ_a = n_ωa,  δḃ_g = n_ωg                    (eqn 10)
//! ```
//! `F_c` is nilpotent (`F_c⁴ = 0`: b_g → θ → v → p is the longest chain), so over a step with
//! constant `F_c` the transition matrix is the finite series `Φ = Σ_{j≤3} F^j Δt^j / j!` and
//! Van Loan's integral `Qd = ∫₀^Δt Φ(s) G Q Gᵀ Φ(s)ᵀ ds` has the closed form
//! `Σ_{j,k≤3} F^j Q_c F^kᵀ Δt^{j+k+1} / (j! k! (j+k+1))`. Both are exact, i.e. identical to
//! Van Loan's matrix exponential (a test checks this against nalgebra's `exp`).

use super::noise::ImuNoise;
use crate::conventions::{idx, skew, Mat3, Vec3};
use nalgebra::SMatrix;

pub type Mat15 = SMatrix<f64, 15, 15>;

/// Continuous-time error dynamics at one instant: `F_c` and `Q_c = G_c Q G_cᵀ` (eqn 15).
pub fn error_dynamics(r_g_i: &Mat3, f_g: &Vec3, noise: &ImuNoise) -> (Mat15, Mat15) {
    let mut f = Mat15::zeros();
    f.fixed_view_mut::<3, 3>(idx::P, idx::V)
        .copy_from(&Mat3::identity());
    f.fixed_view_mut::<3, 3>(idx::V, idx::TH)
        .copy_from(&(-skew(f_g)));
    f.fixed_view_mut::<3, 3>(idx::V, idx::BA)
        .copy_from(&(-r_g_i));
    f.fixed_view_mut::<3, 3>(idx::TH, idx::BG)
        .copy_from(&(-r_g_i));
    let mut qc = Mat15::zeros();
    let rrt = r_g_i * r_g_i.transpose();
    qc.fixed_view_mut::<3, 3>(idx::V, idx::V)
        .copy_from(&(rrt * noise.accel_noise.powi(2)));
    qc.fixed_view_mut::<3, 3>(idx::TH, idx::TH)
        .copy_from(&(rrt * noise.gyro_noise.powi(2)));
    qc.fixed_view_mut::<3, 3>(idx::BA, idx::BA)
        .copy_from(&(Mat3::identity() * noise.accel_bias_walk.powi(2)));
    qc.fixed_view_mut::<3, 3>(idx::BG, idx::BG)
        .copy_from(&(Mat3::identity() * noise.gyro_bias_walk.powi(2)));
    (f, qc)
}

/// `Φ_k` and `Qd_k` of eqn 16 for one step.
#[derive(Debug, Clone)]
pub struct Discrete {
    pub phi: Mat15,
    pub qd: Mat15,
}

/// Nonzero 3 × 3 blocks `(block row, block col, block)` of a 15 × 15 matrix.
type Blocks = Vec<(usize, usize, Mat3)>;

fn blocks_of(m: &Mat15) -> Blocks {
    let mut out = Vec::new();
    for i in 0..5 {
        for j in 0..5 {
            let b: Mat3 = m.fixed_view::<3, 3>(3 * i, 3 * j).into_owned();
            if b.iter().any(|v| *v != 0.0) {
                out.push((i, j, b));
            }
        }
    }
    out
}

fn mul_blocks(a: &Blocks, b: &Blocks) -> Blocks {
    let mut acc: [[Option<Mat3>; 5]; 5] = Default::default();
    for (i, k, x) in a {
        for (k2, j, y) in b {
            if k == k2 {
                let s = acc[*i][*j].get_or_insert_with(Mat3::zeros);
                *s += x * y;
            }
        }
    }
    let mut out = Vec::new();
    for (i, row) in acc.iter().enumerate() {
        for (j, b) in row.iter().enumerate() {
            if let Some(b) = b {
                if b.iter().any(|v| *v != 0.0) {
                    out.push((i, j, *b));
                }
            }
        }
    }
    out
}

/// Exact discretization of a constant `(F_c, Q_c)` over `dt` seconds (see the module doc).
/// `F_c` and its powers have a handful of nonzero 3 × 3 blocks and `Q_c` is block diagonal, so
/// the sums are formed block by block (a few hundred 3 × 3 products instead of 32 dense
/// 15 × 15 ones); the result is the same closed form.
pub fn discretize(f: &Mat15, qc: &Mat15, dt: f64) -> Discrete {
    let s0: Blocks = (0..5).map(|i| (i, i, Mat3::identity())).collect();
    let s1 = blocks_of(f);
    let s2 = mul_blocks(&s1, &s1);
    let s3 = mul_blocks(&s2, &s1);
    let pows = [s0, s1, s2, s3];
    let fact = [1.0, 1.0, 2.0, 6.0];
    let mut phi = Mat15::zeros();
    for (j, sj) in pows.iter().enumerate() {
        let c = dt.powi(j as i32) / fact[j];
        for (r, col, b) in sj {
            let mut v = phi.fixed_view_mut::<3, 3>(3 * r, 3 * col);
            v += b * c;
        }
    }
    // Qd = Σ_{j,k} c_jk F^j Qc F^kᵀ, block by block
    let mut qcb: [[Option<Mat3>; 5]; 5] = Default::default();
    for (r, col, b) in blocks_of(qc) {
        qcb[r][col] = Some(b);
    }
    let mut qd = Mat15::zeros();
    for (j, sj) in pows.iter().enumerate() {
        for (k, sk) in pows.iter().enumerate() {
            let c = dt.powi((j + k + 1) as i32) / (fact[j] * fact[k] * (j + k + 1) as f64);
            for (i, a, x) in sj {
                for (m, b, y) in sk {
                    if let Some(q) = &qcb[*a][*b] {
                        let mut v = qd.fixed_view_mut::<3, 3>(3 * i, 3 * m);
                        v += (x * q * y.transpose()) * c;
                    }
                }
            }
        }
    }
    let qd = (qd + qd.transpose()) * 0.5;
    Discrete { phi, qd }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::{attitude_error, from_yaw_pitch_roll, STANDARD_GRAVITY};
    use crate::ins::mechanization::{propagate, ImuSample, NavState};
    use nalgebra::DMatrix;

    fn sample_dynamics() -> (Mat15, Mat15) {
        let r = from_yaw_pitch_roll(0.8, 0.05, -0.04)
            .to_rotation_matrix()
            .into_inner();
        error_dynamics(&r, &Vec3::new(0.6, -1.1, -9.7), &ImuNoise::default())
    }

    #[test]
    fn closed_form_equals_van_loan_matrix_exponential() {
        let (f, qc) = sample_dynamics();
        let dt = 0.05;
        let d = discretize(&f, &qc, dt);
        // Van Loan: exp([[−F, Qc],[0, Fᵀ]] dt) = [[·, Φ⁻¹Qd],[0, Φᵀ]]
        let mut m = DMatrix::<f64>::zeros(30, 30);
        m.view_mut((0, 0), (15, 15)).copy_from(&(-f * dt));
        m.view_mut((0, 15), (15, 15)).copy_from(&(qc * dt));
        m.view_mut((15, 15), (15, 15))
            .copy_from(&(f.transpose() * dt));
        let e = m.exp();
        let phi_vl = e.view((15, 15), (15, 15)).transpose();
        let qd_vl = &phi_vl * e.view((0, 15), (15, 15));
        let dphi = (DMatrix::from_iterator(15, 15, d.phi.iter().cloned()) - &phi_vl).amax();
        let dqd = (DMatrix::from_iterator(15, 15, d.qd.iter().cloned()) - &qd_vl).amax();
        assert!(dphi < 1e-12, "Φ differs by {dphi}");
        assert!(
            dqd < 1e-12 * qd_vl.amax().max(1e-12) + 1e-20,
            "Qd differs by {dqd}"
        );
        // nilpotency that the closed form relies on
        assert!((f * f * f * f).amax() == 0.0);
    }

    fn inject(x: &NavState, dx: &SMatrix<f64, 15, 1>) -> NavState {
        x.corrected(dx)
    }

    fn difference(truth: &NavState, est: &NavState) -> SMatrix<f64, 15, 1> {
        let mut d = SMatrix::<f64, 15, 1>::zeros();
        d.fixed_rows_mut::<3>(idx::P)
            .copy_from(&(truth.p_g_i - est.p_g_i));
        d.fixed_rows_mut::<3>(idx::V)
            .copy_from(&(truth.v_g_i - est.v_g_i));
        d.fixed_rows_mut::<3>(idx::TH)
            .copy_from(&attitude_error(&truth.q_g_i, &est.q_g_i));
        d.fixed_rows_mut::<3>(idx::BA)
            .copy_from(&(truth.b_a - est.b_a));
        d.fixed_rows_mut::<3>(idx::BG)
            .copy_from(&(truth.b_g - est.b_g));
        d
    }

    fn maneuver(k: i64) -> ImuSample {
        let t = k as f64 * 0.005;
        ImuSample {
            t_ns: k * 5_000_000,
            gyro: Vec3::new(
                0.2 * (1.3 * t).sin(),
                0.1 * (0.7 * t).cos(),
                0.4 * (0.5 * t).sin() + 0.1,
            ),
            accel: Vec3::new(
                1.5 * (0.9 * t).cos(),
                2.0 * (0.4 * t).sin(),
                -STANDARD_GRAVITY + 0.3 * t.sin(),
            ),
        }
    }

    /// `Φ` from `F_c` must predict how a small error actually evolves through the nonlinear
    /// mechanization; a wrong sign or a transposed block in `F_c` fails this.
    #[test]
    fn phi_matches_nonlinear_error_propagation() {
        let noise = ImuNoise::default();
        let x0 = NavState {
            t_ns: 0,
            p_g_i: Vec3::new(10.0, -5.0, 1.0),
            v_g_i: Vec3::new(8.0, 3.0, -0.2),
            q_g_i: from_yaw_pitch_roll(0.5, 0.06, -0.03),
            b_a: Vec3::new(0.02, -0.01, 0.03),
            b_g: Vec3::new(1e-3, -2e-3, 5e-4),
        };
        let mut dx0 = SMatrix::<f64, 15, 1>::zeros();
        let vals = [
            0.3, -0.2, 0.1, 0.05, -0.04, 0.02, 2e-3, -1e-3, 3e-3, 0.02, -0.03, 0.01, 4e-4, -3e-4,
            2e-4,
        ];
        for (i, v) in vals.iter().enumerate() {
            dx0[i] = *v;
        }
        let mut est = x0;
        let mut tru = inject(&x0, &dx0);
        let mut phi = Mat15::identity();
        let mut phi_flipped = Mat15::identity();
        for k in 0..200 {
            let (s0, s1) = (maneuver(k), maneuver(k + 1));
            let r = est.q_g_i.to_rotation_matrix().into_inner();
            let f_g = r * (s0.accel - est.b_a);
            let (f, qc) = error_dynamics(&r, &f_g, &noise);
            phi = discretize(&f, &qc, 0.005).phi * phi;
            let mut f_bad = f;
            let blk = -f.fixed_view::<3, 3>(idx::V, idx::TH).clone_owned();
            f_bad
                .fixed_view_mut::<3, 3>(idx::V, idx::TH)
                .copy_from(&blk);
            phi_flipped = discretize(&f_bad, &qc, 0.005).phi * phi_flipped;
            est = propagate(&est, &s0, &s1, STANDARD_GRAVITY);
            tru = propagate(&tru, &s0, &s1, STANDARD_GRAVITY);
        }
        let actual = difference(&tru, &est);
        let predicted = phi * dx0;
        for i in 0..15 {
            let tol = 0.02 * actual[i].abs().max(predicted[i].abs())
                + 2e-4 * dx0.norm() * if i < 6 { 1.0 } else { 1e-2 };
            assert!(
                (actual[i] - predicted[i]).abs() < tol,
                "component {i}: actual {} predicted {}",
                actual[i],
                predicted[i]
            );
        }
        // a flipped sign of ⌊f×⌋ in F_c would be far off
        let bad = phi_flipped * dx0;
        assert!(
            (bad.fixed_rows::<3>(idx::V) - actual.fixed_rows::<3>(idx::V)).norm()
                > 10.0 * (predicted - actual).fixed_rows::<3>(idx::V).norm()
        );
    }
}
