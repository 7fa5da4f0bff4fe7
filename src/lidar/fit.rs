//! Line fitting by the paper's iterative weighted least squares (eqns 22–33).
//!
//! The line `α x + β y = 1` (eqn 28) is fitted to points given as index ranges into [`Points`].
//! Each weighted solve of eqn 29 is a QR factorization of the whitened design matrix
//! `P_nL^{-1/2} A` by two-pass Gram–Schmidt with column pivoting: the second column is
//! orthogonalized against the first point by point, so nothing cancels as in the normal equations.
//! `P_η = (RᵀR)⁻¹` (eqns 33–36) falls out of the triangular factor.

use super::scan::Points;
use crate::conventions::wrap_angle;
use nalgebra::{Matrix2, Vector2};

/// The range/bearing noise of eqn 22.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamNoise {
    pub sigma_range: f64,
    pub sigma_angle: f64,
}

impl BeamNoise {
    /// Variance of a point's distance to a line of unit normal at angle `phi` (eqn 25):
    /// `P_rl = σ_R² (N·u)² + σ_θ² R² (N·u⊥)²`, `u = [cos θ, sin θ]`.
    #[inline]
    pub fn distance_variance(&self, cphi: f64, sphi: f64, c: f64, s: f64, r: f64) -> f64 {
        let along = cphi * c + sphi * s; // N·u
        let across = -cphi * s + sphi * c; // N·u⊥
        self.sigma_range * self.sigma_range * along * along + self.sigma_angle * self.sigma_angle * r * r * across * across + 1e-12
    }
}

/// A fitted line χ = [φ ρ]ᵀ with its covariance P_χ (eqn 32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    pub phi: f64,
    pub rho: f64,
    pub cov: Matrix2<f64>,
    pub n: usize,
    /// `Σ r_li² / P_rli` at the solution (χ² with n − 2 degrees of freedom under the noise model).
    pub chi2: f64,
    /// RMS of the point-to-line distances (m).
    pub rms_m: f64,
    /// Weighted solves until `‖χᵏ − χᵏ⁻¹‖ ≤ δ_c` (Steps 1–3).
    pub iterations: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FitError {
    TooFewPoints,
    /// The points are (nearly) collinear with the sensor origin: α, β blow up (eqn 28).
    NearOrigin,
    NotConverged,
}

#[derive(Debug, Clone, Copy)]
pub struct FitConfig {
    pub tolerance: f64,
    pub max_iterations: u32,
    pub min_rho: f64,
}

/// One weighted solve of eqn 29; returns η, P_η and the weighted residual sum of squares.
fn weighted_solve(pts: &Points, ranges: &[(u32, u32)], weights: &[f64]) -> Option<(Vector2<f64>, Matrix2<f64>)> {
    // pass 1: the first-column products for either pivot order
    let (mut sxx, mut syy, mut sxy, mut sx, mut sy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let mut k = 0;
    for &(s, e) in ranges {
        for i in s as usize..e as usize {
            let w = weights[k];
            let (x, y) = (pts.x[i], pts.y[i]);
            sxx += w * x * x;
            syy += w * y * y;
            sxy += w * x * y;
            sx += w * x;
            sy += w * y;
            k += 1;
        }
    }
    // column pivoting: the larger column goes first
    let swap = syy > sxx;
    let (c1, c2): (&[f64], &[f64]) = if swap { (&pts.y, &pts.x) } else { (&pts.x, &pts.y) };
    let (s11, s12, s1b) = if swap { (syy, sxy, sy) } else { (sxx, sxy, sx) };
    if s11 <= 0.0 || !s11.is_finite() {
        return None;
    }
    // pass 2: second column orthogonalized point by point (Gram–Schmidt), R = [[r11 r12][0 r22]]
    let kx = s12 / s11;
    let cb = s1b / s11;
    let (mut r22sq, mut z2n) = (0.0, 0.0);
    k = 0;
    for &(s, e) in ranges {
        for i in s as usize..e as usize {
            let w = weights[k];
            let u = c2[i] - kx * c1[i];
            r22sq += w * u * u;
            z2n += w * u * (1.0 - cb * c1[i]);
            k += 1;
        }
    }
    if r22sq <= 1e-14 * s11 {
        return None;
    }
    let r11 = s11.sqrt();
    let r12 = s12 / r11;
    let r22 = r22sq.sqrt();
    let e2 = z2n / r22sq;
    let e1 = (s1b - s12 * e2) / s11;
    // P_η = R⁻¹ R⁻ᵀ (eqns 33–36)
    let ri = Matrix2::new(1.0 / r11, -r12 / (r11 * r22), 0.0, 1.0 / r22);
    let p = ri * ri.transpose();
    if swap {
        Some((Vector2::new(e2, e1), Matrix2::new(p[(1, 1)], p[(0, 1)], p[(1, 0)], p[(0, 0)])))
    } else {
        Some((Vector2::new(e1, e2), p))
    }
}

/// χ = h(η) of eqn 30, as the direction of the foot of the perpendicular.
fn h(eta: &Vector2<f64>) -> (f64, f64) {
    (eta.y.atan2(eta.x), 1.0 / eta.norm())
}

/// Fit a line to the points in `ranges` (eqns 28–33). `scratch` holds the per-point weights.
pub fn fit_line(pts: &Points, ranges: &[(u32, u32)], noise: &BeamNoise, cfg: &FitConfig, scratch: &mut Vec<f64>) -> Result<LineFit, FitError> {
    let n: usize = ranges.iter().map(|&(s, e)| (e - s) as usize).sum();
    if n < 3 {
        return Err(FitError::TooFewPoints);
    }
    scratch.clear();
    scratch.resize(n, 1.0);
    // Initialization: P_nL = I, ordinary least squares (AᵀA) η⁰ = Aᵀ b
    let (mut eta, mut p_eta) = weighted_solve(pts, ranges, scratch).ok_or(FitError::NearOrigin)?;
    let (mut phi, mut rho) = h(&eta);
    let mut iterations = 0;
    let mut converged = false;
    while iterations < cfg.max_iterations {
        // Step 1: P_nL from χ^{k−1} (eqns 24–25, divided by ρ²), then re-solve eqn 29
        let (sp, cp) = phi.sin_cos();
        let rho2 = rho * rho;
        let mut k = 0;
        for &(s, e) in ranges {
            for i in s as usize..e as usize {
                scratch[k] = rho2 / noise.distance_variance(cp, sp, pts.cos[i], pts.sin[i], pts.r[i]);
                k += 1;
            }
        }
        let (eta_k, p_k) = weighted_solve(pts, ranges, scratch).ok_or(FitError::NearOrigin)?;
        // Step 2
        let (phi_k, rho_k) = h(&eta_k);
        iterations += 1;
        let step = (wrap_angle(phi_k - phi).powi(2) + (rho_k - rho).powi(2)).sqrt();
        eta = eta_k;
        p_eta = p_k;
        phi = phi_k;
        rho = rho_k;
        // Step 3
        if step <= cfg.tolerance {
            converged = true;
            break;
        }
    }
    if !converged {
        return Err(FitError::NotConverged);
    }
    if !(rho.is_finite() && rho >= cfg.min_rho) {
        return Err(FitError::NearOrigin);
    }
    // eqn 31: Jacobian of h at η; eqn 32: P_χ = H P_η Hᵀ
    let (a, b) = (eta.x, eta.y);
    let q = a * a + b * b;
    let nrm3 = q * q.sqrt();
    let hj = Matrix2::new(-b / q, a / q, -a / nrm3, -b / nrm3);
    let mut cov = hj * p_eta * hj.transpose();
    cov = (cov + cov.transpose()) * 0.5;
    // residuals at the solution
    let (sp, cp) = phi.sin_cos();
    let (mut chi2, mut ss) = (0.0, 0.0);
    for &(s, e) in ranges {
        for i in s as usize..e as usize {
            let r = cp * pts.x[i] + sp * pts.y[i] - rho; // eqn 24
            chi2 += r * r / noise.distance_variance(cp, sp, pts.cos[i], pts.sin[i], pts.r[i]);
            ss += r * r;
        }
    }
    Ok(LineFit { phi, rho, cov, n, chi2, rms_m: (ss / n as f64).sqrt(), iterations })
}
