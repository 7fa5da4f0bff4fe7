//! `lidar-ins`: the service's stages (together in `run`, or each alone), and the tools: simulate,
//! replay, evaluate, report, extract and benchmark.

mod stages;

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
    /// Run the service — map server, extractor workers, fusion, propagator, live view — over one Zenoh
    /// peer session on loopback, fed by a simulated drive or a log (paced on fusion's progress,
    /// or live with --speed); prints the pose stream, the metrics address and the accuracy.
    Run(RunArgs),
    /// Extractor stage: scans of the served shards in, lines out.
    Extractor {
        #[command(flatten)]
        stage: stages::StageArgs,
        /// Shards the scans are split into (scan seq → shard seq mod shards).
        #[arg(long)]
        shards: Option<u32>,
        /// Shards this process serves (repeatable; default all).
        #[arg(long)]
        serve: Vec<u32>,
    },
    /// Map server stage: the fleet map by region, compare-and-set updates, notices.
    MapServer {
        #[command(flatten)]
        stage: stages::StageArgs,
        /// Map store file (`lidar-ins-map` JSON, schemas/map_store.md).
        #[arg(long)]
        file: Option<PathBuf>,
    },
    /// INS propagator stage: IMU in, navigation state out at the IMU rate, re-based on fusion.
    Propagator {
        #[command(flatten)]
        stage: stages::StageArgs,
        /// Dead reckoning when fusion has been silent this long (ms of IMU time).
        #[arg(long)]
        stale_after_ms: Option<u64>,
    },
    /// Fusion EKF stage: IMU, lines and GNSS in, snapshots with covariance out.
    Fusion {
        #[command(flatten)]
        stage: stages::StageArgs,
        /// How late a measurement may arrive (ms).
        #[arg(long)]
        window_ms: Option<u64>,
        /// Map source: remote (the map server) or description.
        #[arg(long)]
        map: Option<String>,
        /// Start from the description's initial state even if a propagator has a state.
        #[arg(long)]
        no_resume: bool,
    },
    /// A simulated vehicle: publishes raw IMU, scans and GNSS in real time (or --speed N).
    VehicleSim {
        #[command(flatten)]
        stage: stages::StageArgs,
        #[arg(long)]
        speed: Option<f64>,
        /// Pace on fusion's progress instead of the clock (exact at any speed).
        #[arg(long)]
        paced: bool,
        /// Scan shards (the extractors' --shards).
        #[arg(long)]
        shards: Option<u32>,
    },
    /// The live view (paper Figs. 2, 4, 5 in a browser) of a vehicle's running stages; the page
    /// is served on --metrics (default 127.0.0.1:9180).
    Viz {
        #[command(flatten)]
        stage: stages::StageArgs,
    },
    /// A Zenoh router for stages on several computers (stands in for zenohd).
    Router {
        #[command(flatten)]
        stage: stages::StageArgs,
    },
    /// Send a fleet map update (a MapUpdate as JSON, schemas/messages.md) and print the ack.
    MapUpdate {
        #[command(flatten)]
        stage: stages::StageArgs,
        file: PathBuf,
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
        #[arg(long, default_value = "gnss+lidar")]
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
        #[arg(long, default_value = "gnss+lidar")]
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
        #[arg(long, default_value = "gnss+lidar")]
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
    /// Benchmarks (JSON): `extract` (per-scan extractor time), `carmen` (real-scan report),
    /// `latency` (IMU → navigation state, in one process and across processes).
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
    /// IMU published → navigation state received, propagator in this process and in another.
    Latency,
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                // gossip is off on purpose (scouting only through configured endpoints)
                "warn,zenoh::net::routing::hat::peer=error".into()
            }),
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
        Cmd::Run(args) => run(args)?,
        Cmd::Extractor {
            stage,
            shards,
            serve,
        } => stages::extractor(stage, shards, serve)?,
        Cmd::MapServer { stage, file } => stages::map_server(stage, file)?,
        Cmd::Propagator {
            stage,
            stale_after_ms,
        } => stages::propagator(stage, stale_after_ms)?,
        Cmd::Fusion {
            stage,
            window_ms,
            map,
            no_resume,
        } => stages::fusion(stage, window_ms, map, no_resume)?,
        Cmd::VehicleSim {
            stage,
            speed,
            paced,
            shards,
        } => stages::vehicle_sim(stage, speed, paced, shards)?,
        Cmd::Router { stage } => stages::router(stage)?,
        Cmd::Viz { stage } => stages::viz(stage)?,
        Cmd::MapUpdate { stage, file } => stages::map_update(stage, file)?,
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
                    lidar_ins::app::eval::evaluate(
                        &sc,
                        seed.unwrap_or(sc.seed),
                        runs.max(1),
                        aiding,
                    )
                    .map_err(|e| format!("{e:#}"))?
                }
                (None, Some(l)) => {
                    let (h, recs) = lidar_ins::log::read_log(&l)
                        .map_err(|e| format!("{}: {e}", l.display()))?;
                    lidar_ins::app::eval::evaluate_log(&h, &recs, aiding)
                        .map_err(|e| format!("{e:#}"))?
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
            let v =
                match what {
                    BenchWhat::Extract => serde_json::to_value(lidar_ins::app::bench::extract(40))
                        .expect("serializable"),
                    BenchWhat::Carmen => {
                        serde_json::to_value(lidar_ins::app::bench::carmen(&carmen_dir)?)
                            .expect("serializable")
                    }
                    BenchWhat::Latency => serde_json::to_value(stages::bench_latency(4000, 200.0)?)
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

/// `lidar-ins run`'s flags.
#[derive(clap::Args)]
struct RunArgs {
    /// Built-in scenario name or TOML file to simulate.
    #[arg(long, conflicts_with = "replay")]
    scenario: Option<String>,
    /// A data log to replay instead.
    #[arg(long)]
    replay: Option<PathBuf>,
    #[arg(long)]
    seed: Option<u64>,
    /// Simulate only this long (s) instead of the scenario's whole drive.
    #[arg(long)]
    duration_s: Option<f64>,
    /// Extractor workers sharing the scans.
    #[arg(long, default_value_t = 1)]
    workers: u32,
    /// Fusion's delay window (ms): measurements may arrive this late.
    #[arg(long, default_value_t = 300)]
    window_ms: u64,
    /// Publish the sensors live at this multiple of real time (the window then decides what
    /// is late). Default: paced on fusion's progress, as fast as the pipeline goes, exact.
    #[arg(long)]
    speed: Option<f64>,
    /// Map file the in-process map server serves (default: a copy of the scenario's map).
    #[arg(long)]
    map: Option<PathBuf>,
    /// Vehicle name (key expressions `lins/<vehicle>/…`).
    #[arg(long, default_value = "car1")]
    vehicle: String,
    /// Zenoh endpoints to listen on.
    #[arg(long, default_value = "tcp/127.0.0.1:0")]
    listen: Vec<String>,
    /// Zenoh endpoints to connect to.
    #[arg(long)]
    connect: Vec<String>,
    /// Address of /metrics and /health (port 0 picks a free one).
    #[arg(long, default_value = "127.0.0.1:9100")]
    metrics: String,
    /// Write the trajectory CSV here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Leave the propagator out (its re-basing costs more than fusion in fast replays).
    #[arg(long)]
    no_propagator: bool,
    /// Serve the live view (also on the metrics address); off with --no-viz.
    #[arg(long)]
    no_viz: bool,
}

/// `lidar-ins run`: every stage in one process over one Zenoh session.
fn run(a: RunArgs) -> Result<(), String> {
    use lidar_ins::service::{self as svc, Pace, PipelineOpts};
    use lidar_ins::sim::scenario::Scenario;
    let (h, recs) = match (&a.scenario, &a.replay) {
        (Some(name), _) => {
            let mut sc = Scenario::load(name)?;
            if a.duration_s.is_some() {
                sc.duration_s = a.duration_s;
            }
            lidar_ins::sim::sensors::simulate(
                &sc,
                a.seed.unwrap_or(sc.seed),
                lidar_ins::sim::sensors::ScanPolicy::All,
                10.0,
            )?
        }
        (None, Some(log)) => {
            lidar_ins::log::read_log(log).map_err(|e| format!("{}: {e}", log.display()))?
        }
        (None, None) => return Err("run needs --scenario or --replay".into()),
    };
    let vehicle = lidar_ins::msg::keys::Name::vehicle(&a.vehicle).map_err(|e| e.to_string())?;
    // the map server serves the given file, or a copy of the vehicle's map (updates sent to
    // it then never touch a shipped file)
    let map_file = match &a.map {
        Some(p) => p.clone(),
        None => {
            let dir = std::env::temp_dir().join(format!("lidar-ins-run-{}", std::process::id()));
            std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
            let p = dir.join("map.json");
            lidar_ins::map::store::MapStore::create(&p, h.map.clone())
                .map_err(|e| format!("{}: {e}", p.display()))?;
            p
        }
    };
    let mut opts = PipelineOpts::paced(
        a.workers,
        a.window_ms as i64 * 1_000_000,
        lidar_ins::eval::EPOCH_NS,
    );
    opts.map_file = Some(map_file.clone());
    opts.fusion.map = svc::map_client::MapSource::Remote {
        radius_m: 3000.0,
        refresh_m: 1000.0,
    };
    opts.propagator = !a.no_propagator;
    if let Some(speed) = a.speed {
        if !(speed > 0.0 && speed.is_finite()) {
            return Err("--speed must be > 0".into());
        }
        opts.pace = Pace::Live { speed };
    }
    let zopts = svc::ZenohOpts {
        mode: "peer".into(),
        listen: a.listen.clone(),
        connect: a.connect.clone(),
    };
    let rt = stages::runtime()?;
    let t0 = std::time::Instant::now();
    let (out, wall) = rt.block_on(async {
        let session = svc::open_session(&zopts).await?;
        let tel = svc::telemetry::Telemetry::new();
        let hub = svc::viz::VizHub::new();
        let routes = || (!a.no_viz).then(|| hub.router());
        let addr = match svc::telemetry::serve(&a.metrics, tel.clone(), routes()).await {
            Ok(addr) => addr,
            Err(e) => {
                eprintln!("{e}; using a free port");
                svc::telemetry::serve("127.0.0.1:0", tel.clone(), routes()).await?
            }
        };
        let (viz_stop_tx, viz_stop) = tokio::sync::watch::channel(false);
        let viz = (!a.no_viz).then(|| {
            let ctx = svc::Ctx {
                session: session.clone(),
                vehicle: vehicle.clone(),
                telemetry: tel.clone(),
                stop: viz_stop,
            };
            tokio::spawn(svc::viz::run(ctx, hub.clone(), 10.0))
        });
        eprintln!("lidar-ins run: vehicle '{vehicle}', {} extractor worker(s), window {} ms, {} records, {}", a.workers, a.window_ms, recs.len(),
            match opts.pace { Pace::Paced => "paced on fusion's progress".to_string(), Pace::Live { speed } => format!("live at {speed}x") });
        eprintln!("  map server: {} ({} planes)", map_file.display(), h.map.len());
        eprintln!("  metrics: http://{addr}/metrics   health: http://{addr}/health");
        if !a.no_viz {
            eprintln!("  live view: http://{addr}/");
        }
        let poses = stages::print_poses(&session, &vehicle, 30.0).await?;
        let out = svc::run_pipeline(&session, &tel, &vehicle, &h, &recs, &opts).await;
        let wall = t0.elapsed().as_secs_f64();
        drop(poses);
        let _ = viz_stop_tx.send(true);
        if let Some(v) = viz {
            v.await.map_err(|e| e.to_string())??;
        }
        session.close().await.map_err(|e| e.to_string())?;
        out.map(|o| (o, wall))
    })?;
    let rows = out.rows;
    let span = rows
        .last()
        .map_or(0.0, |r| lidar_ins::conventions::ns_to_s(r.t_ns));
    eprintln!(
        "{} fused states in {wall:.1} s ({:.0}x real time); fusion: {} IMU, {} GNSS, {} scans' lines, {} late, map version {}",
        rows.len(),
        span / wall.max(1e-9),
        out.fusion.imu,
        out.fusion.gnss,
        out.fusion.lines,
        out.fusion.engine.late_dropped,
        out.fusion.map_version,
    );
    if let Some(path) = &a.out {
        lidar_ins::replay::write_csv(path, &rows)
            .map_err(|e| format!("{}: {e}", path.display()))?;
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
    if a.map.is_none() {
        let _ = std::fs::remove_dir_all(map_file.parent().expect("a temp dir"));
    }
    Ok(())
}
