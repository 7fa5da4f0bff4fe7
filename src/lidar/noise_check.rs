//! Whether the configured σ_R is the scanner's ([`super::NoiseMode::Configured`]): the lines keep
//! using the configured value (scans stay independent of each other), while the fitted pieces
//! of every [`CHECK_EVERY`]-th scan estimate `σ_true / σ_configured`, as the learned model does
//! ([`super::noise`]: each piece's χ²/ν over its median, a dof-weighted median per scan and
//! range octave). A σ_R set 2× too low rejects most walls in the line-quality test and makes P_χ
//! overconfident; 2× too high makes it pessimistic and merges too eagerly: either is reported
//! (`/metrics`, a warning, `replay`'s summary) instead of degrading in silence.

use super::noise::{bin_of, enough_evidence, median_ratio, PieceEvidence, BINS};
use serde::Serialize;

/// One scan in this many is sampled (the check is a diagnostic: its cost stays ≪ 1%).
pub const CHECK_EVERY: u64 = 8;
/// Sampled scans with evidence in an octave before the octave counts (~13 s at 10 Hz).
pub const MIN_SAMPLES: u32 = 16;
/// The fitted σ_R this far from the configured one, either way, is a mismatch.
pub const MISMATCH_FACTOR: f64 = 1.25;

/// The check's conclusion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum NoiseVerdict {
    /// Not enough sampled scans with fitted pieces yet.
    Settling,
    /// Every octave with evidence within [`MISMATCH_FACTOR`] of the configured σ_R.
    Consistent { factor: f64 },
    /// The fits say σ_R is `factor` (> 1.25) times the configured one in some octave.
    ConfiguredTooLow { factor: f64 },
    /// The fits say σ_R is `factor` (< 1/1.25) times the configured one.
    ConfiguredTooHigh { factor: f64 },
}

impl NoiseVerdict {
    pub fn is_mismatch(&self) -> bool {
        matches!(
            self,
            Self::ConfiguredTooLow { .. } | Self::ConfiguredTooHigh { .. }
        )
    }

    /// fitted σ_R / configured σ_R in the worst octave (1 while settling).
    pub fn factor(&self) -> f64 {
        match *self {
            Self::Settling => 1.0,
            Self::Consistent { factor }
            | Self::ConfiguredTooLow { factor }
            | Self::ConfiguredTooHigh { factor } => factor,
        }
    }
}

/// What the check says, for summaries and logs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NoiseCheckReport {
    pub configured_sigma_m: f64,
    /// The fits' σ_R over all ranges, and per octave (lower edges as in
    /// [`super::noise::RangeNoiseReport`]) where an octave has evidence of its own.
    pub fitted_sigma_m: Option<f64>,
    pub fitted_by_octave_m: [Option<f64>; BINS],
    pub verdict: NoiseVerdict,
}

impl std::fmt::Display for NoiseCheckReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let c = self.configured_sigma_m;
        let fitted = self
            .fitted_sigma_m
            .map_or("?".into(), |s| format!("{s:.4}"));
        let what = match self.verdict {
            NoiseVerdict::Settling => return write!(f, "σ_R {c} m: not enough fits yet"),
            NoiseVerdict::Consistent { .. } => "consistent with the fits",
            NoiseVerdict::ConfiguredTooLow { .. } => "too low (walls rejected, P_χ overconfident)",
            NoiseVerdict::ConfiguredTooHigh { .. } => "too high (P_χ pessimistic, eager merges)",
        };
        write!(
            f,
            "configured sigma_range_m {c} is {what}: the fits say {fitted} m over all ranges, ×{:.2} in the worst octave; set sigma_range_m near it or noise = \"learned\"",
            self.verdict.factor()
        )
    }
}

/// The running estimate, per range octave.
#[derive(Debug, Clone)]
pub struct NoiseCheck {
    configured_sigma: f64,
    scans: u64,
    /// Σ ln(median ratio) over sampled scans, and their count, per octave.
    ln_sum: [f64; BINS],
    samples: [u32; BINS],
    /// The same over each sampled scan's pieces at all ranges (for scans whose walls spread
    /// over octaves, none with enough pieces of its own).
    ln_sum_all: f64,
    samples_all: u32,
}

impl NoiseCheck {
    pub fn new(configured_sigma: f64) -> Self {
        Self {
            configured_sigma,
            scans: 0,
            ln_sum: [0.0; BINS],
            samples: [0; BINS],
            ln_sum_all: 0.0,
            samples_all: 0,
        }
    }

    /// One scan's fitted pieces (`evidence` is reordered on sampled scans).
    pub fn observe(&mut self, evidence: &mut [PieceEvidence]) {
        self.scans += 1;
        if !(self.scans - 1).is_multiple_of(CHECK_EVERY) || evidence.is_empty() {
            return;
        }
        if enough_evidence(evidence) {
            self.ln_sum_all += median_ratio(evidence).ln();
            self.samples_all += 1;
        }
        evidence.sort_unstable_by_key(|p| bin_of(p.mean_range));
        let mut start = 0;
        while start < evidence.len() {
            let b = bin_of(evidence[start].mean_range);
            let n = evidence[start..]
                .iter()
                .take_while(|p| bin_of(p.mean_range) == b)
                .count();
            let own = &mut evidence[start..start + n];
            start += n;
            if enough_evidence(own) {
                self.ln_sum[b] += median_ratio(own).ln();
                self.samples[b] += 1;
            }
        }
    }

    /// The fitted σ_R of each octave with enough evidence (m).
    pub fn fitted_sigma(&self) -> [Option<f64>; BINS] {
        std::array::from_fn(|b| self.sigma_of(self.ln_sum[b], self.samples[b]))
    }

    /// The fitted σ_R over all ranges (m), once enough scans are sampled.
    pub fn fitted_sigma_all(&self) -> Option<f64> {
        self.sigma_of(self.ln_sum_all, self.samples_all)
    }

    fn sigma_of(&self, ln_sum: f64, samples: u32) -> Option<f64> {
        (samples >= MIN_SAMPLES)
            .then(|| self.configured_sigma * (0.5 * ln_sum / samples as f64).exp())
    }

    pub fn configured_sigma(&self) -> f64 {
        self.configured_sigma
    }

    pub fn report(&self) -> NoiseCheckReport {
        NoiseCheckReport {
            configured_sigma_m: self.configured_sigma,
            fitted_sigma_m: self.fitted_sigma_all(),
            fitted_by_octave_m: self.fitted_sigma(),
            verdict: self.verdict(),
        }
    }

    /// The octave furthest from the configured σ_R decides; without settled octaves, all
    /// ranges together.
    pub fn verdict(&self) -> NoiseVerdict {
        let octaves = self.fitted_sigma();
        let worst = octaves
            .into_iter()
            .flatten()
            .chain(
                self.fitted_sigma_all()
                    .filter(|_| octaves.iter().all(Option::is_none)),
            )
            .map(|s| s / self.configured_sigma)
            .max_by(|a, b| a.ln().abs().total_cmp(&b.ln().abs()));
        match worst {
            None => NoiseVerdict::Settling,
            Some(f) if f > MISMATCH_FACTOR => NoiseVerdict::ConfiguredTooLow { factor: f },
            Some(f) if f < 1.0 / MISMATCH_FACTOR => NoiseVerdict::ConfiguredTooHigh { factor: f },
            Some(f) => NoiseVerdict::Consistent { factor: f },
        }
    }
}
