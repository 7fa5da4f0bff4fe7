//! The range noise σ_R(r) of eqn 22, learned per scanner from the fits themselves, with the
//! configured σ_R as the prior.
//!
//! Every fitted piece's residual χ² per degree of freedom, divided by its median under the
//! noise model used (`≈ (1 − 2/(9ν))³`, Wilson–Hilferty), estimates `σ_true² / σ_used²`. The
//! median of these ratios over a scan's pieces (robust to the tree arcs and corners among them)
//! (weighted by degrees of freedom) scales σ_R² of each range octave, in the log domain with a gain that falls as evidence
//! accumulates and stays above a floor so that the model tracks slow drifts. The fits then use
//! the learned σ_R, so the ratio tends to 1: a fixed point at the true noise.

use serde::Serialize;

/// Range octaves: [0, 1), [1, 2), [2, 4), …, [32, ∞) m.
pub const BINS: usize = 7;

/// Pieces and degrees of freedom per scan and bin needed to update the bin from its own pieces
/// (else the scan's median over all pieces updates it): a few clutter arcs must not move it.
const MIN_PIECES_PER_BIN: usize = 3;
const MIN_DOF_PER_BIN: f64 = 150.0;
/// Prior weight, in pieces, of the configured σ_R.
const PRIOR_PIECES: f64 = 4.0;
/// The gain never falls below this (the model forgets over about 1/GAIN_FLOOR pieces).
const GAIN_FLOOR: f64 = 0.02;
/// The learned σ_R stays within this factor of the configured one.
const MAX_FACTOR: f64 = 10.0;

/// Octave of range `r` (m).
#[inline]
pub fn bin_of(r: f64) -> usize {
    if !(r >= 1.0) {
        return 0;
    }
    let octave = ((r.to_bits() >> 52) as i64 - 1023) as usize; // ⌊log₂ r⌋
    (octave + 1).min(BINS - 1)
}

/// Median of χ²(ν)/ν (Wilson–Hilferty).
#[inline]
fn chi2_median_per_dof(dof: f64) -> f64 {
    let c = 1.0 - 2.0 / (9.0 * dof);
    c * c * c
}

/// One fitted piece's evidence: its mean range and normalized χ² ratio.
#[derive(Debug, Clone, Copy, Default)]
pub struct PieceEvidence {
    pub mean_range: f64,
    pub ratio: f64,
    /// Degrees of freedom: long walls outweigh the short arcs of trees and poles.
    pub dof: f64,
}

impl PieceEvidence {
    pub fn new(mean_range: f64, chi2: f64, n: usize) -> Option<Self> {
        let dof = n.checked_sub(2).filter(|&d| d >= 3)? as f64;
        let ratio = chi2 / dof / chi2_median_per_dof(dof);
        (ratio.is_finite() && ratio > 0.0).then_some(Self {
            mean_range,
            ratio,
            dof,
        })
    }
}

/// The learned model, as reported (`bench carmen`, `/metrics`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RangeNoiseReport {
    pub prior_sigma_m: f64,
    /// Lower edge of each range octave (m), its σ_R (m) and the pieces behind it.
    pub bin_lower_m: [f64; BINS],
    pub sigma_m: [f64; BINS],
    pub pieces: [f64; BINS],
    pub scans: u64,
}

/// σ_R per range octave, learned.
#[derive(Debug, Clone)]
pub struct RangeNoise {
    prior_sigma: f64,
    learn: bool,
    ln_var: [f64; BINS],
    pieces: [f64; BINS],
    scans: u64,
}

impl RangeNoise {
    pub fn new(prior_sigma: f64, learn: bool) -> Self {
        Self {
            prior_sigma,
            learn,
            ln_var: [(prior_sigma * prior_sigma).ln(); BINS],
            pieces: [0.0; BINS],
            scans: 0,
        }
    }

    /// σ_R² at range `r`, per octave.
    pub fn variances(&self) -> [f64; BINS] {
        self.ln_var.map(f64::exp)
    }

    /// Fold one scan's pieces in (`scratch` is reordered).
    pub fn update(&mut self, scratch: &mut [PieceEvidence]) {
        if !self.learn || scratch.is_empty() {
            return;
        }
        self.scans += 1;
        let all = median_ratio(scratch);
        let all_weight = 0.5 * scratch.len() as f64;
        scratch.sort_unstable_by_key(|p| bin_of(p.mean_range));
        let mut start = 0;
        for b in 0..BINS {
            let end = start
                + scratch[start..]
                    .iter()
                    .take_while(|p| bin_of(p.mean_range) == b)
                    .count();
            let own = &mut scratch[start..end];
            start = end;
            let dof: f64 = own.iter().map(|e| e.dof).sum();
            let (ratio, k) = if own.len() >= MIN_PIECES_PER_BIN && dof >= MIN_DOF_PER_BIN {
                (median_ratio(own), own.len() as f64)
            } else {
                (all, all_weight)
            };
            self.fold(b, ratio, k);
        }
    }

    fn fold(&mut self, b: usize, ratio: f64, k: f64) {
        let gain = (k / (self.pieces[b] + PRIOR_PIECES + k)).clamp(GAIN_FLOOR, 1.0);
        let lim = 2.0 * MAX_FACTOR.ln();
        let prior = 2.0 * self.prior_sigma.ln();
        self.ln_var[b] = (self.ln_var[b] + gain * ratio.ln()).clamp(prior - lim, prior + lim);
        self.pieces[b] += k;
    }

    pub fn report(&self) -> RangeNoiseReport {
        let mut lower = [0.0; BINS];
        for (b, l) in lower.iter_mut().enumerate().skip(1) {
            *l = (1u64 << (b - 1)) as f64;
        }
        RangeNoiseReport {
            prior_sigma_m: self.prior_sigma,
            bin_lower_m: lower,
            sigma_m: self.ln_var.map(|v| (0.5 * v).exp()),
            pieces: self.pieces,
            scans: self.scans,
        }
    }
}

/// The dof-weighted median of the ratios.
fn median_ratio(p: &mut [PieceEvidence]) -> f64 {
    p.sort_unstable_by(|a, b| a.ratio.total_cmp(&b.ratio));
    let half = 0.5 * p.iter().map(|e| e.dof).sum::<f64>();
    let mut acc = 0.0;
    for e in p.iter() {
        acc += e.dof;
        if acc >= half {
            return e.ratio;
        }
    }
    p[p.len() - 1].ratio
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn octaves() {
        assert_eq!(bin_of(0.5), 0);
        assert_eq!(bin_of(1.0), 1);
        assert_eq!(bin_of(1.99), 1);
        assert_eq!(bin_of(2.0), 2);
        assert_eq!(bin_of(31.0), 5);
        assert_eq!(bin_of(33.0), 6);
        assert_eq!(bin_of(1e9), 6);
        assert_eq!(bin_of(f64::NAN), 0);
    }
}
