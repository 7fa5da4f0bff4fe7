//! χ² quantiles for the line-quality test without a stall: exact (bisection on the CDF) for the
//! few small degrees of freedom at construction, Wilson–Hilferty above, calibrated to be exact
//! at the last tabled degree of freedom (within 1e-4 relative of the exact quantile up to 20 000
//! dof: a shift of the gate far below its sampling noise). No table grows during a scan.

use crate::stats::chi2_quantile;

/// Degrees of freedom tabled exactly; above, the calibrated Wilson–Hilferty form.
pub const EXACT_DOF: usize = 64;

/// The `p` quantile of χ²(k) for every k ≥ 1.
#[derive(Debug, Clone)]
pub struct Chi2Gate {
    exact: [f64; EXACT_DOF + 1],
    /// The deviate `z(k) = z_inf + z_slope / k` that makes Wilson–Hilferty exact at
    /// [`EXACT_DOF`] / 2 and [`EXACT_DOF`] (its residual error falls off like 1/k).
    z_inf: f64,
    z_slope: f64,
}

/// Wilson–Hilferty (1931): χ²(k) ≈ k (1 − 2/(9k) + z √(2/(9k)))³ for the normal deviate z.
#[inline]
fn wilson_hilferty(k: f64, z: f64) -> f64 {
    let v = 2.0 / (9.0 * k);
    let c = 1.0 - v + z * v.sqrt();
    k * c * c * c
}

impl Chi2Gate {
    /// `p` in (0, 1).
    pub fn new(p: f64) -> Self {
        let mut exact = [0.0; EXACT_DOF + 1];
        for (k, q) in exact.iter_mut().enumerate().skip(1) {
            *q = chi2_quantile(k as f64, p);
        }
        // invert Wilson–Hilferty at two exact entries
        let z_at = |k: usize| {
            let (kf, v) = (k as f64, 2.0 / (9.0 * k as f64));
            ((exact[k] / kf).cbrt() - 1.0 + v) / v.sqrt()
        };
        let (k1, k2) = (EXACT_DOF / 2, EXACT_DOF);
        let (z1, z2) = (z_at(k1), z_at(k2));
        let z_slope = (z1 - z2) / (1.0 / k1 as f64 - 1.0 / k2 as f64);
        let z_inf = z2 - z_slope / k2 as f64;
        Self {
            exact,
            z_inf,
            z_slope,
        }
    }

    /// The quantile for `dof` degrees of freedom (`dof` ≥ 1; 0 gives 0).
    #[inline]
    pub fn quantile(&self, dof: usize) -> f64 {
        match self.exact.get(dof) {
            Some(&q) => q,
            None => wilson_hilferty(dof as f64, self.z_inf + self.z_slope / dof as f64),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_bisection_on_every_dof() {
        for p in [0.99, 0.999, 0.9999] {
            let g = Chi2Gate::new(p);
            let mut worst = 0.0f64;
            for k in (1..=200).chain((201..=20_000).step_by(97)) {
                let exact = chi2_quantile(k as f64, p);
                worst = worst.max((g.quantile(k) - exact).abs() / exact);
            }
            assert!(worst < 1e-4, "p {p}: worst relative error {worst}");
        }
    }
}
