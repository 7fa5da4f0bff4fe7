//! Benchmarks printed as JSON by `lidar-ins bench …` (medians and tails; no timed tests).

use crate::lidar::synth::{render, urban_scene, Scanner};
use crate::lidar::{Extractor, ExtractorConfig};
use crate::stats::percentile;
use rand::SeedableRng;
use serde::Serialize;
use std::time::Instant;

#[derive(Debug, Serialize)]
pub struct ExtractBench {
    pub scanner: String,
    pub beams: usize,
    pub scans: usize,
    pub median_us: f64,
    pub p99_us: f64,
    pub lines_per_scan: f64,
    /// The first scan of a freshly built extractor (median over fresh extractors, each on a
    /// different scan), and its ratio to the warm median.
    pub first_scan_us: f64,
    pub first_over_warm: f64,
    /// Building the extractor (`Extractor::new`), median.
    pub construct_us: f64,
}

/// The two fixed scanner models of the urban scene: 721 beams over 180°, 1081 over 270°.
pub fn bench_scans(beams: usize, fov_deg: f64, n: usize) -> Vec<crate::lidar::Scan> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
    let mut sc = Scanner::new(beams, fov_deg, 40.0, 0.02);
    sc.sigma_angle = 2e-4;
    (0..n)
        .map(|_| render(&urban_scene(), &sc, &mut rng).0)
        .collect()
}

/// Median time of the first extraction by fresh extractors (one per scan), and of building one.
fn first_scans(scans: &[crate::lidar::Scan]) -> (f64, f64) {
    let mut first = Vec::with_capacity(scans.len());
    let mut construct = Vec::with_capacity(scans.len());
    let mut out = Vec::with_capacity(64);
    for s in scans {
        let t0 = Instant::now();
        let mut ex = Extractor::new(ExtractorConfig::default()).expect("default config");
        construct.push(t0.elapsed().as_secs_f64() * 1e6);
        let t0 = Instant::now();
        ex.extract(std::hint::black_box(s), &mut out);
        first.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    first.sort_by(|a, b| a.total_cmp(b));
    construct.sort_by(|a, b| a.total_cmp(b));
    (percentile(&first, 0.5), percentile(&construct, 0.5))
}

/// Time `reps` passes over 50 distinct noisy scans, one extraction at a time, on this thread.
pub fn extract(reps: usize) -> Vec<ExtractBench> {
    let mut res = Vec::new();
    for (beams, fov) in [(721usize, 180.0), (1081, 270.0)] {
        let scans = bench_scans(beams, fov, 50);
        let (first_scan_us, construct_us) = first_scans(&scans);
        let mut ex = Extractor::new(ExtractorConfig::default()).expect("default config");
        let mut out = Vec::with_capacity(64);
        let mut times = Vec::with_capacity(reps * scans.len());
        let mut lines = 0u64;
        for s in &scans {
            ex.extract(s, &mut out); // warm the buffers
        }
        for _ in 0..reps {
            for s in &scans {
                let t0 = Instant::now();
                lines += ex.extract(std::hint::black_box(s), &mut out).lines as u64;
                times.push(t0.elapsed().as_secs_f64() * 1e6);
            }
        }
        times.sort_by(|a, b| a.total_cmp(b));
        let median_us = percentile(&times, 0.5);
        res.push(ExtractBench {
            scanner: format!("{beams} beams / {fov}°"),
            beams,
            scans: times.len(),
            median_us,
            p99_us: percentile(&times, 0.99),
            lines_per_scan: lines as f64 / times.len() as f64,
            first_scan_us,
            first_over_warm: first_scan_us / median_us,
            construct_us,
        });
    }
    res
}

/// Why the CARMEN benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum CarmenBenchError {
    #[error(transparent)]
    Read(#[from] crate::lidar::carmen::CarmenError),
    #[error(transparent)]
    Config(#[from] crate::lidar::ConfigError),
}

/// One log's reader facts and extractor reports, one per configured σ_R prior of [`SIGMA_SWEEP`].
#[derive(Debug, Serialize)]
pub struct CarmenBench {
    pub facts: crate::lidar::carmen::LogFacts,
    pub reports: Vec<crate::lidar::carmen::LogReport>,
}

/// Configured σ_R (the prior of the learned model) swept by `bench carmen`.
pub const SIGMA_SWEEP: [f64; 3] = [0.01, 0.02, 0.04];

/// The real-scan report on the CARMEN logs (see `lidar::carmen`).
pub fn carmen(dir: &std::path::Path) -> Result<Vec<CarmenBench>, CarmenBenchError> {
    let mut out = Vec::new();
    for name in [
        "intel-corrected.log.gz",
        "aces-corrected.log.gz",
        "freiburg-079-corrected.log.gz",
    ] {
        let log = crate::lidar::carmen::read_log(&dir.join(name))?;
        let mut reports = Vec::new();
        for sigma in SIGMA_SWEEP {
            let cfg = crate::lidar::ExtractorConfig {
                sigma_range_m: sigma,
                ..crate::lidar::carmen::default_config()
            };
            reports.push(crate::lidar::carmen::report(name, &log.scans, &cfg)?);
        }
        out.push(CarmenBench {
            facts: log.facts,
            reports,
        });
    }
    Ok(out)
}

/// For the binary, which still reports errors as text.
impl From<CarmenBenchError> for String {
    fn from(e: CarmenBenchError) -> String {
        e.to_string()
    }
}
