//! `lidar-ins`: simulate, replay, evaluate, extract and benchmark (the service stages come next).

use clap::{Parser, Subcommand};
use lidar_ins::replay::Aiding;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "lidar-ins",
    version,
    about = "2D-LIDAR-aided INS (Zhao & Farrell 2013): estimation core, simulator and tools"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the pipeline — fusion and extractor workers as stages over one Zenoh peer session on
    /// loopback — over a simulated drive or a log, paced by fusion's progress, and print the
    /// accuracy summary (when the data carries truth).
    Run {
        /// Built-in scenario name or TOML file to simulate.
        #[arg(long, conflicts_with = "replay")]
        scenario: Option<String>,
        /// A data log to replay instead.
        #[arg(long)]
        replay: Option<PathBuf>,
        #[arg(long)]
        seed: Option<u64>,
        /// Extractor workers sharing the scans.
        #[arg(long, default_value_t = 1)]
        workers: u32,
        /// Fusion's delay window (ms): measurements may arrive this late.
        #[arg(long, default_value_t = 300)]
        window_ms: u64,
        /// Vehicle name (key expressions `lins/<vehicle>/…`).
        #[arg(long, default_value = "car1")]
        vehicle: String,
        /// Zenoh endpoints to listen on.
        #[arg(long, default_value = "tcp/127.0.0.1:0")]
        listen: Vec<String>,
        /// Zenoh endpoints to connect to.
        #[arg(long)]
        connect: Vec<String>,
        /// Write the trajectory CSV here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Simulate a scenario and write its data log (IMU, scans, GNSS, truth, map, sensor config).
    Sim {
        /// Built-in scenario name (paper-parking-lot, urban-canyon) or a TOML file.
        #[arg(long)]
        scenario: String,
        /// Noise seed (default: the scenario's).
        #[arg(long)]
        seed: Option<u64>,
        /// Output log (JSON Lines; `.gz` compresses).
        #[arg(long)]
        out: PathBuf,
    },
    /// Run the filter over a log and write the estimated trajectory as CSV.
    Replay {
        log: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value = "gnss+lidar")]
        aiding: Aiding,
        /// Row spacing of the CSV (s).
        #[arg(long, default_value_t = 0.1)]
        every_s: f64,
    },
    /// Simulate and score: errors, NEES, LIDAR residuals, σ at GNSS loss (JSON with --json).
    Eval {
        #[arg(long, conflicts_with = "log")]
        scenario: Option<String>,
        /// Score a log that carries truth instead of simulating.
        #[arg(long)]
        log: Option<PathBuf>,
        #[arg(long)]
        seed: Option<u64>,
        /// Monte Carlo runs (seeds seed, seed+1, …).
        #[arg(long, default_value_t = 1)]
        runs: usize,
        #[arg(long, value_enum, default_value = "gnss+lidar")]
        aiding: Aiding,
        #[arg(long)]
        json: bool,
    },
    /// Simulate, run and draw Fig. 4 (residuals, ±3σ, points per line), Fig. 5 (1σ) and the
    /// errors against truth as SVG files in DIR.
    Report {
        #[arg(long)]
        scenario: String,
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long, value_enum, default_value = "gnss+lidar")]
        aiding: Aiding,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write a scenario's map (the planes a vehicle would be given, with their 1σ) to a map-store
    /// file (`schemas/map_store.md`).
    MapExport {
        #[arg(long)]
        scenario: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// Run the extractor alone over the scans of a log and print the lines of every scan (JSON).
    Extract {
        log: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Benchmarks (JSON): `extract` (per-scan extractor time), `carmen` (real-scan report).
    Bench {
        #[arg(value_enum)]
        what: BenchWhat,
        #[arg(long)]
        json: bool,
        /// Folder of the CARMEN logs (for `carmen`).
        #[arg(long, default_value = "../shared/data/carmen")]
        carmen_dir: PathBuf,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum BenchWhat {
    Extract,
    Carmen,
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    if let Err(e) = real_main(Cli::parse()) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}

fn real_main(cli: Cli) -> Result<(), String> {
    use lidar_ins::sim::scenario::Scenario;
    match cli.cmd {
        Cmd::Run {
            scenario,
            replay,
            seed,
            workers,
            window_ms,
            vehicle,
            listen,
            connect,
            out,
        } => {
            let (h, recs) = match (scenario, replay) {
                (Some(name), _) => {
                    let sc = Scenario::load(&name)?;
                    lidar_ins::sim::sensors::simulate(
                        &sc,
                        seed.unwrap_or(sc.seed),
                        lidar_ins::sim::sensors::ScanPolicy::All,
                        10.0,
                    )?
                }
                (None, Some(log)) => {
                    lidar_ins::log::read_log(&log).map_err(|e| format!("{}: {e}", log.display()))?
                }
                (None, None) => return Err("run needs --scenario or --replay".into()),
            };
            let vehicle =
                lidar_ins::msg::keys::Name::vehicle(&vehicle).map_err(|e| e.to_string())?;
            let opts = lidar_ins::service::ZenohOpts { listen, connect };
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .map_err(|e| e.to_string())?;
            let t0 = std::time::Instant::now();
            eprintln!("lidar-ins run: vehicle '{vehicle}', {workers} extractor worker(s), window {window_ms} ms, {} records", recs.len());
            let rows = rt.block_on(lidar_ins::service::run_pipeline(
                &opts,
                &vehicle,
                &h,
                &recs,
                workers,
                window_ms as i64 * 1_000_000,
                lidar_ins::eval::EPOCH_NS,
            ))?;
            let wall = t0.elapsed().as_secs_f64();
            let span = rows
                .last()
                .map_or(0.0, |r| lidar_ins::conventions::ns_to_s(r.t_ns));
            eprintln!(
                "{} states in {wall:.1} s ({:.0}x real time)",
                rows.len(),
                span / wall.max(1e-9)
            );
            for r in rows.iter().step_by(100) {
                eprintln!(
                    "  t {:7.1} s  N {:10.3}  E {:10.3}  D {:8.3} m   sigma N {:.3} E {:.3} m",
                    lidar_ins::conventions::ns_to_s(r.t_ns),
                    r.p_g_i.x,
                    r.p_g_i.y,
                    r.p_g_i.z,
                    r.p_pos[(0, 0)].sqrt(),
                    r.p_pos[(1, 1)].sqrt()
                );
            }
            if let Some(out) = &out {
                lidar_ins::replay::write_csv(out, &rows)
                    .map_err(|e| format!("{}: {e}", out.display()))?;
            }
            let run = lidar_ins::replay::RunOutput {
                rows,
                ..Default::default()
            };
            let scored = lidar_ins::eval::score(&h, &recs, &run);
            if !scored.is_empty() {
                print!(
                    "{}",
                    lidar_ins::eval::table(&lidar_ins::eval::summarize(
                        &h,
                        &[(scored, run)],
                        Aiding::GnssLidar,
                        wall
                    ))
                );
            }
        }
        Cmd::Sim {
            scenario,
            seed,
            out,
        } => {
            let sc = Scenario::load(&scenario)?;
            let (h, recs) = lidar_ins::sim::sensors::simulate(
                &sc,
                seed.unwrap_or(sc.seed),
                lidar_ins::sim::sensors::ScanPolicy::All,
                10.0,
            )?;
            let mut all = vec![lidar_ins::log::Record::Header(Box::new(h))];
            all.extend(recs);
            lidar_ins::log::write_log(&out, &all).map_err(|e| format!("{}: {e}", out.display()))?;
            eprintln!("wrote {} records to {}", all.len(), out.display());
        }
        Cmd::Replay {
            log,
            out,
            aiding,
            every_s,
        } => {
            let (h, recs) =
                lidar_ins::log::read_log(&log).map_err(|e| format!("{}: {e}", log.display()))?;
            let every = lidar_ins::conventions::s_to_ns(every_s).max(1);
            let res = lidar_ins::replay::run(&h, &recs, aiding, every)?;
            lidar_ins::replay::write_csv(&out, &res.rows)
                .map_err(|e| format!("{}: {e}", out.display()))?;
            eprintln!(
                "wrote {} rows to {} ({} GNSS, {} LIDAR updates; {} late, {} refused IMU)",
                res.rows.len(),
                out.display(),
                res.counts.gnss_applied,
                res.counts.lidar_applied,
                res.counts.late_dropped,
                res.counts.imu_rejected + res.counts.imu_not_increasing
            );
        }
        Cmd::Eval {
            scenario,
            log,
            seed,
            runs,
            aiding,
            json,
        } => {
            let rep = match (scenario, log) {
                (Some(s), _) => {
                    let sc = Scenario::load(&s)?;
                    lidar_ins::eval::evaluate(&sc, seed.unwrap_or(sc.seed), runs.max(1), aiding)?
                }
                (None, Some(l)) => {
                    let (h, recs) = lidar_ins::log::read_log(&l)
                        .map_err(|e| format!("{}: {e}", l.display()))?;
                    lidar_ins::eval::evaluate_log(&h, &recs, aiding)?
                }
                (None, None) => return Err("eval needs --scenario or --log".into()),
            };
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&rep).expect("serializable")
                );
            } else {
                print!("{}", lidar_ins::eval::table(&rep));
            }
        }
        Cmd::Report {
            scenario,
            seed,
            aiding,
            out,
        } => {
            let sc = Scenario::load(&scenario)?;
            let (h, recs, run) =
                lidar_ins::eval::simulate_and_run(&sc, seed.unwrap_or(sc.seed), aiding)?;
            let scored = lidar_ins::eval::score(&h, &recs, &run);
            for f in lidar_ins::report::write_all(&out, &run, &scored)
                .map_err(|e| format!("{}: {e}", out.display()))?
            {
                println!("{}", f.display());
            }
        }
        Cmd::MapExport { scenario, out } => {
            let sc = Scenario::load(&scenario)?;
            let tr = sc.trajectory()?;
            let map = sc.noisy_map(&sc.world(&tr), sc.seed);
            let s = lidar_ins::map::store::MapStore::create(&out, map)
                .map_err(|e| format!("{}: {e}", out.display()))?;
            eprintln!("wrote {} planes to {}", s.len(), out.display());
        }
        Cmd::Extract { log, json } => {
            let (h, recs) =
                lidar_ins::log::read_log(&log).map_err(|e| format!("{}: {e}", log.display()))?;
            let mut ex = h
                .lidars
                .iter()
                .map(|l| lidar_ins::lidar::Extractor::new(l.extractor.clone()))
                .collect::<Result<Vec<_>, _>>()?;
            let mut lines = Vec::new();
            for r in &recs {
                if let lidar_ins::log::Record::Scan { sensor, scan } = r {
                    let Some(e) = ex.get_mut(*sensor as usize) else {
                        continue;
                    };
                    let oc = e.extract(scan, &mut lines);
                    let v = serde_json::json!({"t_ns": scan.t_ns, "sensor": scan.sensor, "outcome": oc, "lines": lines});
                    if json {
                        println!("{v}");
                    } else {
                        println!(
                            "{} {} lines {} valid {} invalid {}",
                            scan.t_ns,
                            scan.sensor,
                            oc.lines,
                            oc.valid,
                            oc.invalid.total()
                        );
                    }
                }
            }
        }
        Cmd::Bench {
            what,
            json,
            carmen_dir,
        } => {
            let v = match what {
                BenchWhat::Extract => {
                    serde_json::to_value(lidar_ins::bench::extract(40)).expect("serializable")
                }
                BenchWhat::Carmen => serde_json::to_value(lidar_ins::bench::carmen(&carmen_dir)?)
                    .expect("serializable"),
            };
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&v).expect("serializable")
                );
            } else {
                println!("{v:#}");
            }
        }
    }
    Ok(())
}
