//! Benchmarks printed as JSON by `lidar-ins bench …` (medians and tails; no timed tests).

use crate::lidar::synth::{render, urban_scene, Scanner};
use crate::lidar::{Extractor, ExtractorConfig};
use crate::msg::keys::Name;
use crate::service::telemetry::Telemetry;
use crate::service::{self as svc, open_session, Ctx, ZenohOpts};
use crate::stats::percentile;
use anyhow::Result;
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
    for name in CARMEN_LOGS {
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

/// The CARMEN logs whose scans `bench carmen` and `bench carmen-map` read.
pub const CARMEN_LOGS: [&str; 3] = [
    "intel-corrected.log.gz",
    "aces-corrected.log.gz",
    "freiburg-079-corrected.log.gz",
];

/// One log's map, built from its first half and checked on its second half.
#[derive(Debug, Serialize)]
pub struct CarmenMapBench {
    pub log: String,
    #[serde(flatten)]
    pub holdout: crate::survey::carmen::Holdout,
}

/// Maps from the CARMEN logs' corrected poses (see `survey::carmen`).
pub fn carmen_maps(
    dir: &std::path::Path,
    build: crate::map::build::BuildParams,
) -> Result<Vec<CarmenMapBench>, CarmenBenchError> {
    let mut out = Vec::new();
    for name in CARMEN_LOGS {
        let log = crate::lidar::carmen::read_log(&dir.join(name))?;
        let holdout = crate::survey::carmen::holdout(
            &log.scans,
            &crate::lidar::carmen::default_config(),
            build,
            Default::default(),
        )?;
        out.push(CarmenMapBench {
            log: name.into(),
            holdout,
        });
    }
    Ok(out)
}

/// `bench latency`: the propagator in this process (one shared session), then in a child
/// process (`lidar-ins propagator`) reached over loopback TCP.
pub fn bench_latency(n: usize, rate_hz: f64) -> Result<Vec<svc::latency::LatencyReport>> {
    let rt = super::stages::runtime()?;
    rt.block_on(async {
        let filter = crate::fusion::filter::FilterConfig::default();
        let pc = svc::propagator::config_from(&filter, 300_000_000, 2_000_000_000);
        let mut out = Vec::new();
        // one process
        {
            let session = open_session(&ZenohOpts::loopback()).await?;
            let (stop_tx, stop) = tokio::sync::watch::channel(false);
            let vehicle = Name::vehicle("bench-local").map_err(anyhow::Error::msg)?;
            let ctx = Ctx {
                session: session.clone(),
                vehicle: vehicle.clone(),
                telemetry: Telemetry::new(),
                stop,
            };
            let prop = tokio::spawn(svc::propagator::run(ctx, pc.clone()));
            tokio::time::sleep(std::time::Duration::from_millis(200)).await;
            out.push(
                svc::latency::measure(&session, &vehicle, "one process", n, 200, rate_hz).await?,
            );
            let _ = stop_tx.send(true);
            prop.await.map_err(anyhow::Error::msg)??;
            session.close().await.map_err(anyhow::Error::msg)?;
        }
        // across processes
        {
            let port = std::net::TcpListener::bind("127.0.0.1:0")
                .and_then(|l| l.local_addr())
                .map_err(anyhow::Error::msg)?
                .port();
            let ep = format!("tcp/127.0.0.1:{port}");
            let exe = std::env::current_exe().map_err(anyhow::Error::msg)?;
            let mut child = tokio::process::Command::new(exe)
                .args([
                    "propagator",
                    "--mode",
                    "peer",
                    "--listen",
                    &ep,
                    "--vehicle",
                    "bench-remote",
                    "--scenario",
                    "paper-parking-lot",
                ])
                .stderr(std::process::Stdio::null())
                .kill_on_drop(true)
                .spawn()
                .map_err(anyhow::Error::msg)?;
            let session = open_session(&ZenohOpts {
                connect: vec![ep],
                ..ZenohOpts::default()
            })
            .await?;
            let vehicle = Name::vehicle("bench-remote").map_err(anyhow::Error::msg)?;
            // wait for the propagator's liveliness token
            let t0 = std::time::Instant::now();
            loop {
                let r = session
                    .liveliness()
                    .get(crate::msg::keys::health(&vehicle, svc::propagator::STAGE))
                    .await
                    .map_err(anyhow::Error::msg)?;
                if r.recv_async().await.is_ok() {
                    break;
                }
                if t0.elapsed().as_secs() > 30 {
                    return Err(anyhow::anyhow!("the propagator process did not come up"));
                }
                tokio::time::sleep(std::time::Duration::from_millis(100)).await;
            }
            tokio::time::sleep(std::time::Duration::from_millis(300)).await;
            out.push(
                svc::latency::measure(
                    &session,
                    &vehicle,
                    "across processes (peer, loopback TCP)",
                    n,
                    200,
                    rate_hz,
                )
                .await?,
            );
            let _ = child.kill().await;
            session.close().await.map_err(anyhow::Error::msg)?;
        }
        Ok(out)
    })
}

/// `bench ros --bag DIR --ros CONFIG`: see [`super::ros_bench`].
pub fn ros(
    bag: Option<&std::path::Path>,
    config: Option<&std::path::Path>,
) -> Result<super::ros_bench::RosBench> {
    let (Some(bag), Some(config)) = (bag, config) else {
        anyhow::bail!("bench ros needs --bag and --ros");
    };
    super::ros_bench::bench(bag, config, &mut |_| {})
        .map_err(|e| anyhow::anyhow!("{}: {e}", bag.display()))
}
