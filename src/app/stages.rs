//! The service's stage commands: each stage alone (`extractor`, `map-server`, `propagator`,
//! `fusion`, `vehicle-sim`, `viz`, `router`, `ros-bridge`) and the `map-update` client. Each reads a TOML config (`--config`, see `deploy/`) whose values the flags
//! override, opens one Zenoh session, serves `/metrics` and `/health`, and stops on Ctrl-C or
//! SIGTERM.

use crate::conventions::ms_to_ns;
use crate::log::{Header, Record};
use crate::msg::{MapUpdate, MapUpdateAck};
use crate::service::config::{Description, StageConfig};
use crate::service::telemetry::{serve, Telemetry};
use crate::service::{self as svc, open_session, router_stats, Ctx, Mode};
use anyhow::{Context as _, Result};
use std::path::{Path, PathBuf};

/// What a stage's command line overrides in its config file; `None`/empty: the file's value.
#[derive(Clone, Debug, Default)]
pub struct StageOverrides {
    /// TOML config file (sections per stage; see deploy/).
    pub config: Option<PathBuf>,
    pub vehicle: Option<String>,
    pub mode: Option<Mode>,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// Address of /metrics and /health.
    pub metrics: Option<String>,
    /// Vehicle description: a scenario (name or TOML file) and its seed, or a log's header.
    pub scenario: Option<String>,
    pub seed: Option<u64>,
    pub log: Option<PathBuf>,
}

impl StageOverrides {
    /// The config file with the flags applied.
    pub fn config(&self) -> Result<StageConfig> {
        let mut c = match &self.config {
            Some(p) => StageConfig::load(p)?,
            None => StageConfig::default(),
        };
        if let Some(v) = &self.vehicle {
            c.vehicle = v.clone();
        }
        if let Some(m) = self.mode {
            c.zenoh.mode = m;
        }
        if !self.listen.is_empty() {
            c.zenoh.listen = self.listen.clone();
        }
        if !self.connect.is_empty() {
            c.zenoh.connect = self.connect.clone();
        }
        if let Some(m) = &self.metrics {
            c.metrics = Some(m.clone());
        }
        if self.scenario.is_some() || self.log.is_some() {
            c.description.scenario = self.scenario.clone();
            c.description.log = self.log.clone();
        }
        if let Some(s) = self.seed {
            c.description.seed = Some(s);
        }
        Ok(c)
    }
}

pub fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(anyhow::Error::msg)
}

/// A long-running stage's runtime, its allocator bounded to two arenas first.
///
/// glibc gives a thread that meets contention an arena of its own (up to 8 per core), and each
/// arena keeps what was freed in it: in the 1-hour soak fusion's live heap stayed at
/// 1.4–1.6 MB (heaptrack) while its anonymous memory grew 1.5 MB across 8 arenas (+5.9 % RSS);
/// with two arenas it grew 0.4 MB (+1.7 %). A stage allocates little per message.
pub fn stage_runtime() -> Result<tokio::runtime::Runtime> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets a tuning parameter of glibc's allocator; M_ARENA_MAX is read
    // when a thread next needs an arena, so calling it with threads running is sound too.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 2);
    }
    runtime()
}

/// Open the session, serve telemetry, wire Ctrl-C/SIGTERM to the stop signal, run `body`.
pub async fn with_stage<F, Fut>(cfg: &StageConfig, name: &str, body: F) -> Result<()>
where
    F: FnOnce(Ctx) -> Fut,
    Fut: std::future::Future<Output = Result<()>>,
{
    let session = open_session(&cfg.zenoh).await?;
    let telemetry = Telemetry::new();
    if let Some(addr) = &cfg.metrics {
        let a = serve(addr, cfg.http_access()?, telemetry.clone(), None).await?;
        eprintln!("{name}: metrics on http://{a}/metrics");
    }
    let (stop_tx, stop) = tokio::sync::watch::channel(false);
    tokio::spawn(async move {
        shutdown_signal().await;
        let _ = stop_tx.send(true);
    });
    let ctx = Ctx {
        session: session.clone(),
        vehicle: cfg.vehicle_name()?,
        telemetry,
        stop,
    };
    eprintln!(
        "{name}: vehicle '{}', zenoh {} listen {:?} connect {:?}",
        cfg.vehicle, cfg.zenoh.mode, cfg.zenoh.listen, cfg.zenoh.connect
    );
    let r = body(ctx).await;
    session.close().await.map_err(anyhow::Error::msg)?;
    r
}

/// SIGINT or SIGTERM, whichever comes first.
pub(crate) async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        if let Ok(mut term) = signal(SignalKind::terminate()) {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}

pub fn extractor(args: &StageOverrides, shards: Option<u32>, serve_: Vec<u32>) -> Result<()> {
    let mut cfg = args.config()?;
    if let Some(s) = shards {
        // new shards: serve them all unless told which
        cfg.extractor.shards = s;
        cfg.extractor.serve.clear();
    }
    if !serve_.is_empty() {
        cfg.extractor.serve = serve_;
    }
    let served = cfg.extractor.served()?;
    let (header, _) = describe(&cfg.description, false)?;
    let inject = svc::extractor::InjectDelay {
        max_delay_ms: cfg.extractor.inject_delay_ms,
        seed: 1,
    };
    stage_runtime()?.block_on(with_stage(&cfg, "extractor", |ctx| async move {
        let metrics =
            std::sync::Arc::new(svc::telemetry::ExtractorMetrics::register(&ctx.telemetry));
        let mut tasks = Vec::new();
        for shard in served {
            tasks.push(tokio::spawn(svc::extractor::run(
                ctx.clone(),
                header.lidars.clone(),
                shard,
                metrics.clone(),
                inject,
            )));
        }
        for t in tasks {
            let c = t.await.map_err(anyhow::Error::msg)??;
            eprintln!("extractor: {c:?}");
        }
        Ok(())
    }))
}

/// The map server. `store`: `sqlite:PATH` or `postgres:URL` (else the config's); `file`: a JSON
/// map to seed an empty store with (alone: an SQLite store beside it, `FILE.db`).
pub fn map_server(args: &StageOverrides, file: Option<PathBuf>, store: Option<&str>) -> Result<()> {
    let mut cfg = args.config()?;
    if let Some(f) = file {
        cfg.map_server.store = crate::store::StoreConfig::Sqlite {
            path: f.with_extension("db"),
        };
        cfg.map_server.seed = Some(f);
    }
    if let Some(s) = store {
        cfg.map_server.store = crate::store::StoreConfig::parse(s).map_err(anyhow::Error::msg)?;
    }
    let serve = cfg.map_server.serve();
    stage_runtime()?.block_on(with_stage(&cfg, "map-server", |ctx| {
        svc::map_server::run(ctx, serve)
    }))
}

pub fn propagator(args: &StageOverrides, stale_after_ms: Option<u64>) -> Result<()> {
    let mut cfg = args.config()?;
    if let Some(s) = stale_after_ms {
        cfg.propagator.stale_after_ms = s;
    }
    let (header, _) = describe(&cfg.description, false)?;
    let pc = svc::propagator::config_from(
        &header.filter,
        ms_to_ns(cfg.fusion.window_ms),
        ms_to_ns(cfg.propagator.stale_after_ms),
    );
    stage_runtime()?.block_on(with_stage(&cfg, "propagator", |ctx| async move {
        let c = svc::propagator::run(ctx, pc).await?;
        eprintln!("propagator: {c:?}");
        Ok(())
    }))
}

pub fn fusion(
    args: &StageOverrides,
    window_ms: Option<u64>,
    map: Option<crate::service::config::MapChoice>,
    no_resume: bool,
) -> Result<()> {
    let mut cfg = args.config()?;
    if let Some(w) = window_ms {
        cfg.fusion.window_ms = w;
    }
    if let Some(m) = map {
        cfg.fusion.map = m;
    }
    if no_resume {
        cfg.fusion.resume = false;
    }
    let opts = cfg.fusion.opts()?;
    let (header, _) = describe(&cfg.description, false)?;
    stage_runtime()?.block_on(with_stage(&cfg, "fusion", |ctx| async move {
        let c = svc::fusion::run(ctx, header, opts).await?;
        eprintln!("fusion: {c:?}");
        Ok(())
    }))
}

pub fn vehicle_sim(
    args: &StageOverrides,
    speed: Option<f64>,
    paced: bool,
    shards: Option<u32>,
) -> Result<()> {
    let mut cfg = args.config()?;
    if let Some(s) = speed {
        cfg.vehicle_sim.speed = s;
    }
    if paced {
        cfg.vehicle_sim.paced = true;
    }
    if let Some(s) = shards {
        cfg.vehicle_sim.shards = s;
    }
    let vs = cfg.vehicle_sim.clone();
    if !(vs.speed > 0.0 && vs.speed.is_finite()) || vs.shards == 0 {
        return Err(anyhow::anyhow!(
            "vehicle-sim needs speed > 0 and shards ≥ 1"
        ));
    }
    let window_ns = ms_to_ns(cfg.fusion.window_ms);
    let (header, records) = describe(&cfg.description, true)?;
    stage_runtime()?.block_on(with_stage(&cfg, "vehicle-sim", |ctx| async move {
        // let the other stages' subscriptions reach this session first
        tokio::time::sleep(std::time::Duration::from_millis(500)).await;
        if vs.paced {
            svc::source::replay(
                &ctx.session,
                &ctx.vehicle,
                &header,
                &records,
                vs.shards,
                window_ns,
            )
            .await?;
        } else {
            let n = svc::source::live(
                &ctx.session,
                &ctx.vehicle,
                &header,
                &records,
                vs.shards,
                vs.speed,
                window_ns,
                ctx.stop.clone(),
            )
            .await?;
            eprintln!("vehicle-sim: published {n} messages");
        }
        Ok(())
    }))
}

/// A Zenoh router for stages on several computers (where `zenohd` is not installed).
pub fn router(args: &StageOverrides) -> Result<()> {
    let mut cfg = args.config()?;
    cfg.zenoh.mode = Mode::Router;
    stage_runtime()?.block_on(with_stage(&cfg, "router", |mut ctx| async move {
        let mut drops = router_stats::RouterDrops::new(ctx.telemetry.io.router_dropped.clone());
        let mut every = tokio::time::interval(std::time::Duration::from_secs(1));
        while !*ctx.stop.borrow() {
            tokio::select! {
                changed = ctx.stop.changed() => if changed.is_err() { break },
                _ = every.tick() => match router_stats::read_drops(&ctx.session).await {
                    Ok(now) => drops.update(now),
                    Err(e) => ctx.telemetry.warn_limited("router", "stats", format!("router: {e:#}")),
                },
            }
        }
        Ok(())
    }))
}

/// Send a fleet map update (a `MapUpdate` as JSON): the acknowledgement when applied, an error
/// naming the conflicting tiles or the reason otherwise. A client: it never serves metrics (the
/// config's `metrics` address belongs to the stage that config is for). Waits `timeout_ms` for
/// the answer; sending the same file again is safe (the update's id).
pub fn map_update(args: &StageOverrides, file: &Path, timeout_ms: u64) -> Result<MapUpdateAck> {
    let text = std::fs::read_to_string(file).with_context(|| file.display().to_string())?;
    let up: MapUpdate =
        serde_json::from_str(&text).with_context(|| format!("{}: a MapUpdate", file.display()))?;
    send_checked(args, &up, timeout_ms).with_context(|| file.display().to_string())
}

/// The change proposals queued in a review file (`[map_server] changes = "review"`), oldest
/// first, each id once (a restarted map server may queue a proposal again).
pub fn review_queue(file: &Path) -> Result<Vec<crate::map::change::Proposal>> {
    let text = std::fs::read_to_string(file).with_context(|| file.display().to_string())?;
    let mut seen = std::collections::BTreeSet::new();
    let mut out = Vec::new();
    for (k, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let p: crate::map::change::Proposal = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: a change proposal", file.display(), k + 1))?;
        if seen.insert(p.update.id.clone()) {
            out.push(p);
        }
    }
    Ok(out)
}

/// Approve the queued proposal `id`: send its update (at the tile versions it was proposed
/// against, so a map changed there since answers `Conflict`) as this config's identity.
pub fn review_apply(
    args: &StageOverrides,
    file: &Path,
    id: &str,
    timeout_ms: u64,
) -> Result<MapUpdateAck> {
    let p = review_queue(file)?
        .into_iter()
        .find(|p| p.update.id == id)
        .ok_or_else(|| anyhow::anyhow!("{}: no proposal '{id}'", file.display()))?;
    send_checked(args, &p.update, timeout_ms)
}

/// Send `up` over a client session; an error unless it was applied.
pub fn send_checked(
    args: &StageOverrides,
    up: &MapUpdate,
    timeout_ms: u64,
) -> Result<MapUpdateAck> {
    let mut cfg = args.config()?;
    cfg.metrics = None;
    let timeout = std::time::Duration::from_millis(timeout_ms);
    let ack = runtime()?.block_on(async {
        let session = open_session(&cfg.zenoh).await?;
        let ack = svc::map_server::send_update(&session, up, timeout).await;
        let _ = session.close().await;
        ack
    })?;
    match &ack {
        MapUpdateAck::Applied { .. } => Ok(ack),
        MapUpdateAck::Conflict { tiles } => anyhow::bail!(
            "update '{}': conflict: tiles changed since (now at {tiles:?}); re-read them and \
             send a new update with a new id",
            up.id
        ),
        MapUpdateAck::Rejected { reason } => {
            anyhow::bail!("update '{}': rejected: {reason}", up.id)
        }
    }
}

/// The live view alone: subscribes to the vehicle's stages over Zenoh and serves the page on
/// the metrics address.
pub fn viz(args: &StageOverrides) -> Result<()> {
    let mut cfg = args.config()?;
    let addr = cfg.metrics.take().unwrap_or("127.0.0.1:9180".into());
    let access = cfg.http_access()?;
    stage_runtime()?.block_on(with_stage(&cfg, "viz", |ctx| async move {
        let hub = svc::viz::VizHub::new();
        let a = serve(&addr, access, ctx.telemetry.clone(), Some(hub.router())).await?;
        eprintln!("viz: live view on http://{a}/");
        svc::viz::run(ctx, hub, 10.0).await
    }))
}

/// The vehicle a stage serves: its header and, when `with_records`, its whole data (a source's).
pub fn describe(d: &Description, with_records: bool) -> Result<(Header, Vec<Record>)> {
    if let Some(log) = &d.log {
        if !with_records {
            let h = crate::log::read_log_header(log).with_context(|| log.display().to_string());
            return Ok((h?, vec![]));
        }
        return super::tools::load_log(log);
    }
    let name = d
        .scenario
        .as_deref()
        .context("the vehicle description needs a scenario or a log")?;
    let mut sc = crate::sim::scenario::Scenario::load(name).map_err(anyhow::Error::msg)?;
    if !with_records {
        // the header does not depend on the duration: simulate a moment only
        sc.duration_s = Some(0.05);
    }
    let seed = d.seed.unwrap_or(sc.seed);
    crate::sim::sensors::simulate(&sc, seed, crate::sim::sensors::ScanPolicy::All, 10.0)
        .map_err(anyhow::Error::msg)
}

/// The ROS 2 bridge (`lidar-ins ros-bridge --config FILE.toml`): its own file
/// (`deploy/ros/bridge.toml`: session, metrics, `[ros]`), the flags over it.
pub fn ros_bridge(args: &StageOverrides) -> Result<()> {
    let path = args
        .config
        .as_ref()
        .context("ros-bridge needs --config FILE.toml (see deploy/ros/bridge.toml)")?;
    let (file, opts) = svc::ros_bridge::load(path)?;
    let mut cfg = StageConfig {
        vehicle: file.vehicle,
        zenoh: file.zenoh,
        metrics: file.metrics,
        metrics_token_file: file.metrics_token_file,
        ..StageConfig::default()
    };
    if let Some(v) = &args.vehicle {
        cfg.vehicle = v.clone();
    }
    if let Some(m) = args.mode {
        cfg.zenoh.mode = m;
    }
    if !args.listen.is_empty() {
        cfg.zenoh.listen = args.listen.clone();
    }
    if !args.connect.is_empty() {
        cfg.zenoh.connect = args.connect.clone();
    }
    if let Some(m) = &args.metrics {
        cfg.metrics = Some(m.clone());
    }
    stage_runtime()?.block_on(with_stage(&cfg, "ros-bridge", |ctx| async move {
        let c = svc::ros_bridge::run(ctx, opts).await?;
        eprintln!("ros-bridge: {c:?}");
        Ok(())
    }))
}
