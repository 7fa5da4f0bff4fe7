//! `lidar-ins run`: every stage in one process over one Zenoh session (map server, extractor
//! workers, fusion, propagator, live view), fed by a simulated drive or a log.

use super::stages::runtime;
use crate::conventions::{ms_to_ns, ns_to_s, s_to_ns};
use crate::eval::{score, summarize, table, EPOCH_NS};
use crate::log::{Header, Record};
use crate::msg::{keys::Name, NavMsg, NavStatus};
use crate::replay::{write_csv_geo, Aiding, Row, RunOutput};
use crate::service::{self as svc, Pace, PipelineOpts, ZenohOpts};
use anyhow::{Context as _, Result};
use std::path::{Path, PathBuf};

/// What to run and how.
#[derive(Debug, Clone)]
pub struct RunOpts {
    pub input: RunInput,
    pub workers: u32,
    /// Fusion's delay window (ms): measurements may arrive this late.
    pub window_ms: u64,
    /// Live at this multiple of real time; `None`: paced on fusion's progress (exact).
    pub speed: Option<f64>,
    /// Map file the in-process map server serves (default: a temporary copy of the
    /// description's map, so updates never touch a shipped file).
    pub map: Option<PathBuf>,
    pub vehicle: String,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// Address of /metrics, /health and the live view (taken by another process: a free port).
    pub metrics: String,
    pub out: Option<PathBuf>,
    /// Foxglove MCAP recording of the map, the scans and fusion's estimates (the pipeline keeps
    /// no LIDAR steps, so no line channels).
    pub mcap: Option<PathBuf>,
    pub propagator: bool,
    pub viz: bool,
    /// The aids fusion applies; the summary scores the same set offline.
    pub aiding: crate::replay::Aiding,
}

#[derive(Debug, Clone)]
pub enum RunInput {
    /// A scenario (name or TOML), its seed, optionally shortened to `duration_s`.
    Scenario {
        name: String,
        seed: Option<u64>,
        duration_s: Option<f64>,
    },
    Log(PathBuf),
}

/// What a run did: counts, speed, and the accuracy table when the input carries truth.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub fused_states: usize,
    pub wall_s: f64,
    pub real_time_factor: f64,
    pub fusion: svc::fusion::FusionCounts,
    pub accuracy: Option<crate::eval::Report>,
}

impl std::fmt::Display for RunSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let c = &self.fusion;
        writeln!(
            f,
            "{} fused states in {:.1} s ({:.0}x real time); fusion: {} IMU, {} GNSS, {} scans' lines, {} late, map version {}",
            self.fused_states, self.wall_s, self.real_time_factor, c.imu, c.gnss, c.lines,
            c.engine.late_dropped, c.map_version
        )?;
        if let Some(r) = &self.accuracy {
            write!(f, "{}", table(r))?;
        }
        Ok(())
    }
}

/// The input's header and records.
pub fn load_input(input: &RunInput) -> Result<(Header, Vec<Record>)> {
    match input {
        RunInput::Scenario {
            name,
            seed,
            duration_s,
        } => {
            let mut sc = crate::sim::scenario::Scenario::load(name).map_err(anyhow::Error::msg)?;
            if duration_s.is_some() {
                sc.duration_s = *duration_s;
            }
            let seed = seed.unwrap_or(sc.seed);
            crate::sim::sensors::simulate(&sc, seed, crate::sim::sensors::ScanPolicy::All, 10.0)
                .map_err(|e| anyhow::anyhow!("scenario '{name}', seed {seed}: {e}"))
        }
        RunInput::Log(log) => super::tools::load_log(log),
    }
}

/// The map file the in-process map server is seeded with (`--map`, else the description's,
/// written to a temporary folder), and that folder, which also holds the server's SQLite store.
fn map_file(opts: &RunOpts, h: &Header) -> Result<(PathBuf, tempfile::TempDir)> {
    let dir = scratch_dir(&std::env::temp_dir())?;
    if let Some(p) = &opts.map {
        return Ok((p.clone(), dir));
    }
    let p = dir.path().join("map.json");
    crate::map::store::MapStore::create(&p, h.map.clone())
        .with_context(|| p.display().to_string())?;
    Ok((p, dir))
}

const SCRATCH_PREFIX: &str = "lidar-ins-run-";
/// In each scratch folder: the id of the process that made it.
const OWNER_FILE: &str = "owner.pid";

/// A run's scratch folder in `tmp`, marked with this process's id. A run stopped by a signal
/// removes its own (see [`run`]); one killed outright (SIGKILL, a crash) cannot, so each new run
/// first removes the folders whose owner is gone: a city map's SQLite copy is hundreds of MB.
pub fn scratch_dir(tmp: &Path) -> Result<tempfile::TempDir> {
    let swept = sweep_orphans(tmp);
    if swept > 0 {
        tracing::info!(
            "removed {swept} scratch folder(s) of killed runs in {}",
            tmp.display()
        );
    }
    let dir = tempfile::Builder::new()
        .prefix(SCRATCH_PREFIX)
        .tempdir_in(tmp)
        .with_context(|| format!("a scratch folder for the run's map in {}", tmp.display()))?;
    let owner = dir.path().join(OWNER_FILE);
    std::fs::write(&owner, std::process::id().to_string())
        .with_context(|| owner.display().to_string())?;
    Ok(dir)
}

/// Removes the scratch folders in `tmp` whose owner process no longer exists; folders without
/// an owner file (not ours, or older versions) are left alone. Returns how many were removed.
fn sweep_orphans(tmp: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(tmp) else {
        return 0;
    };
    let orphan = |dir: &Path| {
        let pid = std::fs::read_to_string(dir.join(OWNER_FILE)).ok()?;
        let pid: u32 = pid.trim().parse().ok()?;
        (!process_exists(pid)).then_some(())
    };
    entries
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(SCRATCH_PREFIX))
        .filter(|e| orphan(&e.path()).is_some())
        .filter(|e| std::fs::remove_dir_all(e.path()).is_ok())
        .count()
}

/// Whether process `pid` exists (a zombie counts). Where that cannot be told, it does.
fn process_exists(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        true
    }
}

/// An SQLite store in `dir` seeded with the map file.
pub fn seeded_store(dir: &std::path::Path, map_file: PathBuf) -> svc::map_server::MapServe {
    svc::map_server::MapServe {
        store: crate::store::StoreConfig::Sqlite {
            path: dir.join("map.db"),
        },
        seed: Some(map_file),
        limits: Default::default(),
        changes: Default::default(),
    }
}

fn pipeline_opts(opts: &RunOpts, map: svc::map_server::MapServe) -> Result<PipelineOpts> {
    let mut p = PipelineOpts::paced(opts.workers, ms_to_ns(opts.window_ms), EPOCH_NS);
    p.map_server = Some(map);
    p.fusion.map = svc::map_client::MapSource::Remote {
        radius_m: 3000.0,
        refresh_m: 1000.0,
    };
    p.propagator = opts.propagator;
    p.fusion.aiding = opts.aiding;
    p.record_reports = opts.mcap.is_some();
    if let Some(speed) = opts.speed {
        anyhow::ensure!(speed > 0.0 && speed.is_finite(), "--speed must be > 0");
        p.pace = Pace::Live { speed };
    }
    Ok(p)
}

/// Run every stage over the input; prints the addresses and the pose stream to stderr.
pub fn run(opts: &RunOpts) -> Result<RunSummary> {
    let (h, recs) = load_input(&opts.input)?;
    let vehicle = Name::vehicle(&opts.vehicle).map_err(anyhow::Error::msg)?;
    let (map_path, tmp) = map_file(opts, &h)?;
    let popts = pipeline_opts(opts, seeded_store(tmp.path(), map_path.clone()))?;
    let zopts = ZenohOpts {
        listen: opts.listen.clone(),
        connect: opts.connect.clone(),
        ..ZenohOpts::default()
    };
    let t0 = std::time::Instant::now();
    let out = runtime()?.block_on(async {
        let session = svc::open_session(&zopts).await?;
        let out = tokio::select! {
            out = serve_and_run(opts, &session, &vehicle, &h, &recs, &popts, &map_path) => out,
            _ = super::stages::shutdown_signal() => Err(anyhow::anyhow!("interrupted (SIGINT or SIGTERM): nothing written")),
        };
        session.close().await.map_err(anyhow::Error::msg)?;
        out
    })?;
    let wall_s = t0.elapsed().as_secs_f64();
    if let Some(path) = &opts.out {
        write_csv_geo(path, &out.rows, h.datum.as_ref())
            .with_context(|| path.display().to_string())?;
    }
    if let Some(path) = &opts.mcap {
        write_recording(path, &h, &recs, &out)?;
    }
    Ok(summary(&h, &recs, out, opts.aiding, wall_s))
}

/// The run as a Foxglove recording: its scans, fusion's reports as published, its snapshots.
fn write_recording(
    path: &std::path::Path,
    h: &crate::log::Header,
    recs: &[crate::log::Record],
    out: &svc::PipelineOutput,
) -> Result<()> {
    let t0 = recs.first().map_or(0, |r| r.t_ns());
    let mut rec = crate::ros::foxglove::Recording::create(path, h, t0)?;
    for r in recs {
        if let crate::log::Record::Scan { sensor, scan } = r {
            rec.scan(*sensor, scan)?;
        }
    }
    for m in &out.reports {
        let ends: Vec<_> = m.lines.iter().map(|l| l.endpoints).collect();
        rec.lidar_lines(&m.sensor, m.t_ns, &ends, &m.predictions)?;
    }
    for row in &out.rows {
        rec.row(row, h.datum.as_ref())?;
    }
    rec.finish()?;
    Ok(())
}

/// Telemetry and the live view on the metrics address, the pose stream, then the pipeline.
async fn serve_and_run(
    opts: &RunOpts,
    session: &zenoh::Session,
    vehicle: &Name,
    h: &Header,
    recs: &[Record],
    popts: &PipelineOpts,
    map_path: &std::path::Path,
) -> Result<svc::PipelineOutput> {
    let tel = svc::telemetry::Telemetry::new();
    let hub = svc::viz::VizHub::new();
    let routes = || opts.viz.then(|| hub.router());
    let addr = match svc::telemetry::serve(&opts.metrics, Default::default(), tel.clone(), routes())
        .await
    {
        Ok(addr) => addr,
        Err(e) => {
            eprintln!("{e:#}; using a free port");
            svc::telemetry::serve("127.0.0.1:0", Default::default(), tel.clone(), routes()).await?
        }
    };
    let (viz_stop_tx, viz_stop) = tokio::sync::watch::channel(false);
    let viz = opts.viz.then(|| {
        let ctx = svc::Ctx {
            session: session.clone(),
            vehicle: vehicle.clone(),
            telemetry: tel.clone(),
            stop: viz_stop,
        };
        tokio::spawn(svc::viz::run(ctx, hub.clone(), 10.0))
    });
    let pace = match popts.pace {
        Pace::Paced => "paced on fusion's progress".to_string(),
        Pace::Live { speed } => format!("live at {speed}x"),
    };
    eprintln!(
        "lidar-ins run: vehicle '{vehicle}', {} extractor worker(s), window {} ms, {} records, {pace}",
        opts.workers, opts.window_ms, recs.len()
    );
    eprintln!(
        "  map server: {} ({} planes)",
        map_path.display(),
        h.map.len()
    );
    eprintln!("  metrics: http://{addr}/metrics   health: http://{addr}/health");
    if opts.viz {
        eprintln!("  live view: http://{addr}/");
    }
    let poses = print_poses(session, vehicle, 30.0).await?;
    let out = svc::run_pipeline(session, &tel, vehicle, h, recs, popts).await;
    drop(poses);
    let _ = viz_stop_tx.send(true);
    if let Some(v) = viz {
        v.await.map_err(anyhow::Error::msg)??;
    }
    out
}

fn summary(
    h: &Header,
    recs: &[Record],
    out: svc::PipelineOutput,
    aiding: Aiding,
    wall_s: f64,
) -> RunSummary {
    let span = out.rows.last().map_or(0.0, |r: &Row| ns_to_s(r.t_ns));
    let fused_states = out.rows.len();
    let run = RunOutput {
        rows: out.rows,
        ..Default::default()
    };
    let scored = score(h, recs, &run);
    let accuracy = (!scored.is_empty()).then(|| summarize(h, &[(scored, run)], aiding, wall_s));
    RunSummary {
        fused_states,
        wall_s,
        real_time_factor: span / wall_s.max(1e-9),
        fusion: out.fusion,
        accuracy,
    }
}

/// Pose stream: one line per `every_s` of vehicle time from the propagator, printed from
/// Zenoh's own delivery thread (a callback), so a busy runtime never starves it. Keep the
/// returned subscriber alive as long as the stream should print.
pub async fn print_poses(
    session: &zenoh::Session,
    vehicle: &Name,
    every_s: f64,
) -> Result<zenoh::pubsub::Subscriber<()>> {
    use std::sync::atomic::{AtomicI64, Ordering::Relaxed};
    let next = AtomicI64::new(i64::MIN);
    session
        .declare_subscriber(crate::msg::keys::nav(vehicle))
        .callback(move |s| {
            let Ok(n) = crate::msg::decode::<NavMsg>(&s.payload().to_bytes()) else {
                return;
            };
            if n.t_ns < next.load(Relaxed) {
                return;
            }
            next.store(n.t_ns + s_to_ns(every_s), Relaxed);
            eprintln!("{}", pose_line(&n));
        })
        .await
        .map_err(anyhow::Error::msg)
}

fn pose_line(n: &NavMsg) -> String {
    format!(
        "  nav t {:7.1} s  N {:9.2} E {:9.2} D {:7.2} m  1σ N {:.3} E {:.3} m  {}, integrity {}",
        ns_to_s(n.t_ns),
        n.p_g_i[0],
        n.p_g_i[1],
        n.p_g_i[2],
        n.sigma_p[0],
        n.sigma_p[1],
        match n.status {
            NavStatus::Fused => "fused",
            NavStatus::DeadReckoning => "dead reckoning",
        },
        n.integrity.name()
    )
}
