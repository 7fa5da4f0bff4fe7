//! Scan-to-lines (paper Sec. V-B): a raw 2D scan becomes line measurements χ = [φ ρ]ᵀ with
//! covariance P_χ.
//!
//! Pipeline: [`scan`] (validation, polar → Cartesian) → [`segment`] (adaptive breakpoints and
//! split-and-merge) → [`fit`] (iterative weighted least squares, eqns 22–33) → [`merge`] (χ² test of
//! eqn 37 and refit) — driven by [`extractor::Extractor`], which owns every buffer so that
//! extraction allocates nothing per scan once warm.

pub mod carmen;
pub mod extractor;
pub mod fit;
pub mod gate;
pub mod merge;
pub mod noise;
pub mod noise_check;
mod pair;
#[cfg(target_arch = "x86_64")]
mod quad;
pub mod scan;
pub mod segment;
pub mod synth;

pub use extractor::{
    ConfigError, ExtractedLine, Extractor, ExtractorConfig, NoiseMode, ScanOutcome,
};
pub use scan::{InvalidCounts, Scan};
