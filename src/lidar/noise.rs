//! The range noise σ_R(r) of eqn 22, learned per scanner from the fits themselves, with the
//! configured σ_R as the prior.
//!
//! Every fitted piece's residual χ² per degree of freedom, divided by its median under the
//! noise model used (`≈ (1 − 2/(9ν))³`, Wilson–Hilferty), estimates `σ_true² / σ_used²`. The
//! median of these ratios over a scan's pieces (robust to the tree arcs and corners among them)
//! (weighted by degrees of freedom) scales σ_R² of each range octave, in the log domain with a gain that falls as evidence
//! accumulates and stays above a floor so that the model tracks slow drifts. The fits then use
//! the learned σ_R, so the ratio tends to 1: a fixed point at the true noise.

use super::fit::RangeSigma;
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
            let (ratio, k) = if enough_evidence(own) {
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
        let lower = std::array::from_fn(|b| bin_range(b).0);
        RangeNoiseReport {
            prior_sigma_m: self.prior_sigma,
            bin_lower_m: lower,
            sigma_m: self.ln_var.map(|v| (0.5 * v).exp()),
            pieces: self.pieces,
            scans: self.scans,
        }
    }
}

/// Range interval `[lo, hi)` of octave `b` (m).
pub fn bin_range(b: usize) -> (f64, f64) {
    match b {
        0 => (0.0, 1.0),
        _ if b >= BINS - 1 => ((1u64 << (BINS - 2)) as f64, f64::INFINITY),
        _ => ((1u64 << (b - 1)) as f64, (1u64 << b) as f64),
    }
}

/// Median of χ²(1).
const CHI2_1_MEDIAN: f64 = 0.454_936_423_119_572_8;
/// A triple's q beyond this many of its variance under the current estimate is a corner, an
/// occlusion edge or a mixed pixel, not noise.
const TRIM_CUT: f64 = 9.0;
/// E[X | X ≤ 9] of X ~ χ²(1): P(χ²(3) ≤ 9) / P(χ²(1) ≤ 9) (checked in the tests).
const TRIMMED_MEAN: f64 = 0.973_336_9;
/// The trimmed means stop when they move by less than this fraction, or after
/// [`TRIM_ITERATIONS`] (a median of a few dozen triples may start them at a third of the
/// truth, from which each step gains about ×1.7).
const TRIM_TOLERANCE: f64 = 0.005;
const TRIM_ITERATIONS: usize = 12;
/// Weight, in triples, of the configured σ_R in a scan's estimate (in ln σ_R): a scan of a few
/// dozen triples (one short wall) keeps near it, one of hundreds follows its own.
const PRIOR_TRIPLES: f64 = 10.0;
/// Triples an octave needs to weigh in the σ_R(r) line.
const KNOT_TRIPLES: usize = 10;
/// Beyond this |tan α| (incidence from the surface normal) a triple is grazing: its second
/// difference is wall geometry, not noise.
const MAX_TAN_INCIDENCE: f64 = 3.0;

/// Buffers of [`scan_range_sigma`], kept between scans.
#[derive(Debug, Default, Clone)]
pub struct ScanNoiseScratch {
    /// Per octave: `(q, b)` of each triple ([`triple`]), and the sum of their ranges.
    z: [Vec<(f64, f64)>; BINS],
    sum_r: [f64; BINS],
}

/// σ_R(r) from one scan alone, with `prior_var` (the configured σ_R²) as the prior; `r` and
/// `beam` are the scan's valid points in beam order.
///
/// On a plane, three consecutive ranges determine their noise exactly ([`triple`]); with eqn
/// 22's independent range and bearing errors each triple's `q` has mean `σ_R² + b`,
/// `b = (∂r/∂θ)² σ_θ²`. Curved surfaces (trees, poles) and corners add to a few triples only.
/// Each octave's triples are reduced robustly (median, then means trimmed at 9σ); a line
/// σ_R = c + m r through the octaves' estimates ([`line_through_octaves`]), scaled towards the
/// prior by [`PRIOR_TRIPLES`], is the scan's model. A function of the scan only: sharded
/// workers give identical lines.
pub fn scan_range_sigma(
    r: &[f64],
    beam: &[u32],
    angle_increment: f64,
    sigma_angle: f64,
    prior_var: f64,
    scratch: &mut ScanNoiseScratch,
) -> RangeSigma {
    collect_triples(r, beam, angle_increment.abs(), sigma_angle, scratch);
    let floor = prior_var / (MAX_FACTOR * MAX_FACTOR);
    let mut ln_own = [0.0; BINS];
    let (mut sum, mut count) = (PRIOR_TRIPLES * prior_var.ln(), PRIOR_TRIPLES);
    for (b, z) in scratch.z.iter_mut().enumerate() {
        if !z.is_empty() {
            ln_own[b] = robust_variance(z, floor).ln();
            sum += z.len() as f64 * ln_own[b];
            count += z.len() as f64;
        }
    }
    let ln_pooled = sum / count;
    let (lo, hi) = (floor.sqrt(), prior_var.sqrt() * MAX_FACTOR);
    let fallback = (0.5 * ln_pooled).exp().clamp(lo, hi);
    let Some(line) = line_through_octaves(&ln_own, scratch) else {
        return RangeSigma::linear(fallback, 0.0);
    };
    // towards the prior by the triples' weight, in ln σ_R at their mean range
    let w = line.triples / (line.triples + PRIOR_TRIPLES);
    let ln_gap = 0.5 * prior_var.ln() - (line.c + line.m * line.r_mean).max(lo).ln();
    let f = ((1.0 - w) * ln_gap).exp();
    let (c, m) = (
        (f * line.c).clamp(lo, hi),
        (f * line.m).min(hi / SLOPE_SCALE_M),
    );
    // short of the nearest octave's triples the line is not extrapolated: flat
    let near = (c + m * line.r_near).max(lo);
    RangeSigma::pieces(std::array::from_fn(|b| {
        if bin_range(b).1 <= line.r_near {
            (near, 0.0)
        } else {
            (c, m)
        }
    }))
}

/// σ_R = c + m r through a scan's octaves, the triples behind it and their mean range.
struct OctaveLine {
    c: f64,
    m: f64,
    r_mean: f64,
    /// Mean range of the nearest octave's triples.
    r_near: f64,
    triples: f64,
}

/// The σ_R line rises at most by its ceiling over this range (m).
const SLOPE_SCALE_M: f64 = 10.0;

/// σ_R = c + m r fitted to the octaves with [`KNOT_TRIPLES`] (their σ_R at their triples' mean
/// range, weighted by their counts; a line pools the octaves' evidence, where interpolating them
/// would carry each octave's sampling error); a falling fit is taken as constant (noise does
/// not fall with range; a fit that falls is sampling error or clutter). None without octaves.
fn line_through_octaves(ln_var: &[f64; BINS], scratch: &ScanNoiseScratch) -> Option<OctaveLine> {
    let (mut w, mut sr, mut ss, mut srr, mut srs) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let mut r_near = f64::INFINITY;
    for b in (0..BINS).filter(|&b| scratch.z[b].len() >= KNOT_TRIPLES) {
        let n = scratch.z[b].len() as f64;
        let (r, s) = (scratch.sum_r[b] / n, (0.5 * ln_var[b]).exp());
        r_near = r_near.min(r);
        (w, sr, ss) = (w + n, sr + n * r, ss + n * s);
        (srr, srs) = (srr + n * r * r, srs + n * r * s);
    }
    if w == 0.0 {
        return None;
    }
    let (r_mean, s_mean) = (sr / w, ss / w);
    let spread = srr / w - r_mean * r_mean;
    let m = if spread > 1e-9 {
        ((srs / w - r_mean * s_mean) / spread).max(0.0)
    } else {
        0.0
    };
    Some(OctaveLine {
        c: s_mean - m * r_mean,
        m,
        r_mean,
        r_near,
        triples: w,
    })
}

/// Every triple of consecutive beams with valid returns, as `(q, b)` by the octave of its
/// middle range (see [`triple`]).
fn collect_triples(
    r: &[f64],
    beam: &[u32],
    step: f64,
    sigma_angle: f64,
    scratch: &mut ScanNoiseScratch,
) {
    scratch.z.iter_mut().for_each(Vec::clear);
    scratch.sum_r = [0.0; BINS];
    if !(step > 0.0 && step < 0.5) {
        return;
    }
    let half_sec = 0.5 / step.cos();
    let n = r.len().min(beam.len());
    for i in 1..n.saturating_sub(1) {
        if beam[i - 1] + 1 != beam[i] || beam[i] + 1 != beam[i + 1] {
            continue;
        }
        let Some(z) = triple([r[i - 1], r[i], r[i + 1]], step, half_sec, sigma_angle) else {
            continue;
        };
        let b = bin_of(r[i]);
        scratch.z[b].push(z);
        scratch.sum_r[b] += r[i];
    }
}

/// One triple's `(q, b)`: `q ~ (σ_R² + b) χ²(1)` on a plane, whatever the beam step.
///
/// The inverse ranges of a straight wall, `1/r = cos(θ − φ)/ρ`, are a sinusoid in the beam
/// angle, so `1/r₋ + 1/r₊ = 2 cos δ / r` exactly for beam step δ: the residual
/// `e = r² (1/r − (1/r₋ + 1/r₊)/(2 cos δ))` is noise alone, `ε − k₋ε₋ − k₊ε₊` to first order with
/// `k± = r²/(2 cos δ r±²)`, of variance `σ_R² (1 + k₋² + k₊²)` (the ranges' second difference would
/// carry the wall's curvature in θ, centimetres at 1° steps). `b = (∂r/∂θ)² σ_θ²` is the bearing
/// noise's share. None at grazing incidence.
#[inline]
fn triple([rm, r, rp]: [f64; 3], step: f64, half_sec: f64, sigma_angle: f64) -> Option<(f64, f64)> {
    let dr_dtheta = (rp - rm) / (2.0 * step);
    if !(dr_dtheta.abs() <= MAX_TAN_INCIDENCE * r) {
        return None;
    }
    let r2 = r * r;
    let (km, kp) = (half_sec * r2 / (rm * rm), half_sec * r2 / (rp * rp));
    let e = r - km * rm - kp * rp;
    let bearing = dr_dtheta * sigma_angle;
    Some((e * e / (1.0 + km * km + kp * kp), bearing * bearing))
}

/// σ_R² (≥ `floor`) from triples `(q, b)` with `q ~ (σ_R² + b) χ²(1)`: the median's to start
/// (it includes the bearing part, so it starts high), then means of the triples within
/// [`TRIM_CUT`] of their own variance, which have 1.5× the median's efficiency on Gaussian noise.
fn robust_variance(z: &mut [(f64, f64)], floor: f64) -> f64 {
    let mid = z.len() / 2;
    let (_, m, _) = z.select_nth_unstable_by(mid, |a, b| a.0.total_cmp(&b.0));
    let mut s = (m.0 / CHI2_1_MEDIAN).max(floor);
    for _ in 0..TRIM_ITERATIONS {
        let (sum, k) = z
            .iter()
            .filter(|&&(q, b)| q <= TRIM_CUT * (s + b))
            .fold((0.0, 0usize), |(a, k), &(q, b)| {
                (a + q / TRIMMED_MEAN - b, k + 1)
            });
        if k == 0 {
            break;
        }
        let next = (sum / k as f64).max(floor);
        let settled = (next - s).abs() <= TRIM_TOLERANCE * s;
        s = next;
        if settled {
            break;
        }
    }
    s
}

/// The dof-weighted median of the ratios.
/// Pieces enough for a bin's own median: a few clutter arcs must not move it.
pub(super) fn enough_evidence(p: &[PieceEvidence]) -> bool {
    p.len() >= MIN_PIECES_PER_BIN && p.iter().map(|e| e.dof).sum::<f64>() >= MIN_DOF_PER_BIN
}

pub(super) fn median_ratio(p: &mut [PieceEvidence]) -> f64 {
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
    fn trimmed_constants_are_the_chi2_ones() {
        use crate::stats::{chi2_cdf, chi2_quantile};
        assert!((chi2_quantile(1.0, 0.5) - CHI2_1_MEDIAN).abs() < 1e-9);
        let want = chi2_cdf(3.0, TRIM_CUT) / chi2_cdf(1.0, TRIM_CUT);
        assert!((want - TRIMMED_MEAN).abs() < 1e-6, "{want}");
    }

    /// Ranges of a wall at distance `d` (normal along +x) with noise `sigma(r)`, on beams
    /// `k · step` from −60° to 60°.
    fn wall(d: f64, step: f64, sigma: impl Fn(f64) -> f64, seed: u64) -> (Vec<f64>, Vec<u32>) {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = (120f64.to_radians() / step) as usize;
        let r: Vec<f64> = (0..n)
            .map(|k| {
                let t = -60f64.to_radians() + k as f64 * step;
                let r = d / t.cos();
                let g: f64 = StandardNormal.sample(&mut rng);
                r + sigma(r) * g
            })
            .collect();
        (r, (0..n as u32).collect())
    }

    /// The scan's own σ_R, whatever the prior within ×2 and the beam step (1° beams on a wall
    /// 20 m off: the ranges' second differences would carry 3–7 cm of curvature). One wall of
    /// 480 triples (0.25°): within 12%; of 120 (1°): within 25%, the prior weighing 8% there.
    #[test]
    fn a_scan_tells_its_range_noise_whatever_the_prior() {
        let mut scratch = ScanNoiseScratch::default();
        for (step_deg, d, tolerance) in [(0.25, 6.0, 0.12), (1.0, 20.0, 0.25)] {
            let step = f64::to_radians(step_deg);
            for (seed, truth) in [(1, 0.01), (2, 0.03), (3, 0.05)] {
                let (r, beam) = wall(d, step, |_| truth, seed);
                for prior in [0.5 * truth, truth, 2.0 * truth] {
                    let v = scan_range_sigma(&r, &beam, step, 0.0, prior * prior, &mut scratch);
                    let s = v.at(d * 1.2);
                    assert!(
                        (s / truth - 1.0).abs() < tolerance,
                        "{step_deg}° beams, truth {truth}, prior {prior}: {s}"
                    );
                }
            }
        }
    }

    /// Noise growing with range is told octave by octave (a near wall at 1 cm, a far one at
    /// 4.5 cm); occlusion edges every 40 beams do not move it.
    #[test]
    fn octaves_follow_range_dependent_noise_and_ignore_jumps() {
        let step = 0.1f64.to_radians();
        let sigma = |r: f64| 0.005 + 0.002 * r;
        let mut scratch = ScanNoiseScratch::default();
        let (near, beam) = wall(2.2, step, sigma, 7);
        let (far, _) = wall(17.0, step, sigma, 8);
        let half = near.len() / 2;
        let mut r: Vec<f64> = near[..half].iter().chain(&far[half..]).copied().collect();
        for k in (0..r.len()).step_by(40) {
            r[k] = if k < half { far[k] } else { near[k] };
        }
        let v = scan_range_sigma(&r, &beam, step, 0.0, 0.02 * 0.02, &mut scratch);
        for (d, k) in [(2.2, half / 2), (17.0, half + half / 2)] {
            let b = bin_of(r[k]);
            let want = sigma(d / (-60f64.to_radians() + k as f64 * step).cos());
            let s = v.at(r[k]);
            assert!(
                scratch.z[b].len() > 200,
                "octave {b}: {}",
                scratch.z[b].len()
            );
            assert!(
                (s / want - 1.0).abs() < 0.2,
                "wall at {d} m: {s} against {want}"
            );
        }
    }

    /// Bearing noise is not taken for range noise (the (∂r/∂θ)² σ_θ² term): unbiased over 20
    /// scans (its share is heavy-tailed in one scan: it comes from the oblique beams).
    #[test]
    fn bearing_noise_is_taken_out() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let (step, sa, d, scans) = (0.25f64.to_radians(), 1e-3, 8.0, 20);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let n = (100f64.to_radians() / step) as usize;
        let beam: Vec<u32> = (0..n as u32).collect();
        let mut scratch = ScanNoiseScratch::default();
        let (mut with, mut without) = (0.0, 0.0);
        for _ in 0..scans {
            let r: Vec<f64> = (0..n)
                .map(|k| {
                    let g: f64 = StandardNormal.sample(&mut rng);
                    let h: f64 = StandardNormal.sample(&mut rng);
                    let t = -50f64.to_radians() + k as f64 * step + sa * g;
                    d / t.cos() + 0.01 * h
                })
                .collect();
            with += scan_range_sigma(&r, &beam, step, sa, 1e-4, &mut scratch)
                .at(d)
                .powi(2);
            without += scan_range_sigma(&r, &beam, step, 0.0, 1e-4, &mut scratch)
                .at(d)
                .powi(2);
        }
        let (with, without) = (
            (with / scans as f64).sqrt(),
            (without / scans as f64).sqrt(),
        );
        eprintln!("bearing noise taken out: σ_R {with}, kept in: {without}");
        assert!((with / 0.01 - 1.0).abs() < 0.05, "{with}");
        assert!(without > 1.1 * with, "{without} against {with}");
    }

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
