//! χ² distribution helpers for the gates of eqns 37 and Sec. V-B3 and for NEES/NIS bands.

/// Regularized lower incomplete gamma P(a, x) (series / continued fraction, Numerical Recipes).
fn gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let gln = ln_gamma(a);
    if x < a + 1.0 {
        let (mut sum, mut del, mut ap) = (1.0 / a, 1.0 / a, a);
        for _ in 0..1000 {
            ap += 1.0;
            del *= x / ap;
            sum += del;
            if del.abs() < sum.abs() * 1e-15 {
                break;
            }
        }
        (sum.ln() - x + a * x.ln() - gln).exp()
    } else {
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..1000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-15 {
                break;
            }
        }
        1.0 - (-x + a * x.ln() - gln).exp() * h
    }
}

/// ln Γ(x) by the Lanczos approximation (g = 7, n = 9).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + 7.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// The `q` quantile of sorted values (nearest rank).
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

/// CDF of χ²(k) at x.
pub fn chi2_cdf(k: f64, x: f64) -> f64 {
    gamma_p(0.5 * k, 0.5 * x)
}

/// Quantile of χ²(k): the x with `chi2_cdf(k, x) = p`, by bisection.
pub fn chi2_quantile(k: f64, p: f64) -> f64 {
    assert!(k > 0.0 && p > 0.0 && p < 1.0, "chi2_quantile({k}, {p})");
    let (mut lo, mut hi) = (0.0, k.max(1.0));
    while chi2_cdf(k, hi) < p {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if chi2_cdf(k, mid) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo < 1e-12 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// Two-sided `1 − α` band of the mean of `n` independent χ²(k) variables (i.e. χ²(n k)/n).
pub fn chi2_mean_band(k: f64, n: usize, prob: f64) -> (f64, f64) {
    let a = 0.5 * (1.0 - prob);
    let nk = k * n as f64;
    (
        chi2_quantile(nk, a) / n as f64,
        chi2_quantile(nk, 1.0 - a) / n as f64,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_quantiles() {
        assert!((chi2_quantile(2.0, 0.95) - 5.991_464_5).abs() < 1e-6);
        assert!((chi2_quantile(1.0, 0.99) - 6.634_896_6).abs() < 1e-6);
        assert!((chi2_quantile(3.0, 0.975) - 9.348_404).abs() < 1e-5);
        assert!((chi2_quantile(60.0, 0.025) - 40.481_7).abs() < 1e-3);
        // exact form for k = 2
        assert!((chi2_cdf(2.0, 4.0) - (1.0 - (-2.0f64).exp())).abs() < 1e-12);
        let (lo, hi) = chi2_mean_band(3.0, 20, 0.95);
        assert!(lo < 3.0 && hi > 3.0 && lo > 2.0 && hi < 4.2);
    }
}
