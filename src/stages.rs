//! The service subcommands of the binary: `run` (every stage in one process) and each stage
//! alone (`extractor`, `map-server`, `propagator`, `fusion`, `vehicle-sim`, `router`), plus
//! `map-update`. Each reads a TOML config (`--config`, see `deploy/`) whose values the flags
//! override, opens one Zenoh session, serves `/metrics` and `/health`, and stops on Ctrl-C or
//! SIGTERM.

use lidar_ins::msg::keys::Name;
use lidar_ins::service::config::StageConfig;
use lidar_ins::service::telemetry::{serve, Telemetry};
use lidar_ins::service::{self as svc, open_session, Ctx};
use std::path::PathBuf;

/// Flags every stage takes; each overrides the config file's value.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct StageArgs {
    /// TOML config file (sections per stage; see deploy/). Flags override its values.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Vehicle name (key expressions lins/<vehicle>/…).
    #[arg(long)]
    pub vehicle: Option<String>,
    /// Zenoh mode: peer, client (of a router) or router.
    #[arg(long)]
    pub mode: Option<String>,
    /// Zenoh endpoints to listen on (e.g. tcp/127.0.0.1:7447); replaces the config's list.
    #[arg(long)]
    pub listen: Vec<String>,
    /// Zenoh endpoints to connect to; replaces the config's list.
    #[arg(long)]
    pub connect: Vec<String>,
    /// Address of /metrics and /health (e.g. 127.0.0.1:9101; port 0 picks one).
    #[arg(long)]
    pub metrics: Option<String>,
    /// Vehicle description: a built-in scenario name or a scenario TOML file.
    #[arg(long)]
    pub scenario: Option<String>,
    /// Noise seed of the scenario (its initial estimate and map).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Vehicle description from a log's header instead of a scenario.
    #[arg(long)]
    pub log: Option<PathBuf>,
}

impl StageArgs {
    /// The config file with the flags applied.
    pub fn config(&self) -> Result<StageConfig, String> {
        let mut c = match &self.config {
            Some(p) => StageConfig::load(p)?,
            None => StageConfig::default(),
        };
        if let Some(v) = &self.vehicle {
            c.vehicle = v.clone();
        }
        if let Some(m) = &self.mode {
            c.zenoh.mode = m.clone();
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

pub fn runtime() -> Result<tokio::runtime::Runtime, String> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())
}

/// Open the session, serve telemetry, wire Ctrl-C/SIGTERM to the stop signal, run `body`.
pub async fn with_stage<F, Fut>(cfg: &StageConfig, name: &str, body: F) -> Result<(), String>
where
    F: FnOnce(Ctx) -> Fut,
    Fut: std::future::Future<Output = Result<(), String>>,
{
    let session = open_session(&cfg.zenoh).await?;
    let telemetry = Telemetry::new();
    if let Some(addr) = &cfg.metrics {
        let a = serve(addr, telemetry.clone(), None).await?;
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
    session.close().await.map_err(|e| e.to_string())?;
    r
}

async fn shutdown_signal() {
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

pub fn extractor(args: StageArgs, shards: Option<u32>, serve_: Vec<u32>) -> Result<(), String> {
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
    let (header, _) = cfg.description.load(false)?;
    let inject = svc::extractor::InjectDelay {
        max_delay_ms: cfg.extractor.inject_delay_ms,
        seed: 1,
    };
    runtime()?.block_on(with_stage(&cfg, "extractor", |ctx| async move {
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
            let c = t.await.map_err(|e| e.to_string())??;
            eprintln!("extractor: {c:?}");
        }
        Ok(())
    }))
}

pub fn map_server(args: StageArgs, file: Option<PathBuf>) -> Result<(), String> {
    let mut cfg = args.config()?;
    if let Some(f) = file {
        cfg.map_server.file = f;
    }
    let path = cfg.map_server.file.clone();
    runtime()?.block_on(with_stage(&cfg, "map-server", |ctx| {
        svc::map_server::run(ctx, path)
    }))
}

pub fn propagator(args: StageArgs, stale_after_ms: Option<u64>) -> Result<(), String> {
    let mut cfg = args.config()?;
    if let Some(s) = stale_after_ms {
        cfg.propagator.stale_after_ms = s;
    }
    let (header, _) = cfg.description.load(false)?;
    let pc = svc::propagator::config_from(
        &header.filter,
        cfg.fusion.window_ms as i64 * 1_000_000,
        cfg.propagator.stale_after_ms as i64 * 1_000_000,
    );
    runtime()?.block_on(with_stage(&cfg, "propagator", |ctx| async move {
        let c = svc::propagator::run(ctx, pc).await?;
        eprintln!("propagator: {c:?}");
        Ok(())
    }))
}

pub fn fusion(
    args: StageArgs,
    window_ms: Option<u64>,
    map: Option<String>,
    no_resume: bool,
) -> Result<(), String> {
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
    let (header, _) = cfg.description.load(false)?;
    runtime()?.block_on(with_stage(&cfg, "fusion", |ctx| async move {
        let c = svc::fusion::run(ctx, header, opts).await?;
        eprintln!("fusion: {c:?}");
        Ok(())
    }))
}

pub fn vehicle_sim(
    args: StageArgs,
    speed: Option<f64>,
    paced: bool,
    shards: Option<u32>,
) -> Result<(), String> {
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
        return Err("vehicle-sim needs speed > 0 and shards ≥ 1".into());
    }
    let window_ns = cfg.fusion.window_ms as i64 * 1_000_000;
    let (header, records) = cfg.description.load(true)?;
    runtime()?.block_on(with_stage(&cfg, "vehicle-sim", |ctx| async move {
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
pub fn router(args: StageArgs) -> Result<(), String> {
    let mut cfg = args.config()?;
    cfg.zenoh.mode = "router".into();
    runtime()?.block_on(with_stage(&cfg, "router", |mut ctx| async move {
        while !*ctx.stop.borrow() {
            if ctx.stop.changed().await.is_err() {
                break;
            }
        }
        Ok(())
    }))
}

/// Send a fleet map update (a `MapUpdate` as JSON) and print the acknowledgement.
pub fn map_update(args: StageArgs, file: PathBuf) -> Result<(), String> {
    let cfg = args.config()?;
    let text = std::fs::read_to_string(&file).map_err(|e| format!("{}: {e}", file.display()))?;
    let up: lidar_ins::msg::MapUpdate =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", file.display()))?;
    runtime()?.block_on(with_stage(&cfg, "map-update", |ctx| async move {
        let ack = svc::map_server::send_update(&ctx.session, &up).await?;
        println!(
            "{}",
            serde_json::to_string(&ack).map_err(|e| e.to_string())?
        );
        Ok(())
    }))
}

/// Pose stream for `run`: one line per `every_s` of vehicle time from the propagator, printed
/// from Zenoh's own delivery thread (a callback), so a busy runtime never starves it. Keep the
/// returned subscriber alive as long as the stream should print.
pub async fn print_poses(
    session: &zenoh::Session,
    vehicle: &Name,
    every_s: f64,
) -> Result<zenoh::pubsub::Subscriber<()>, String> {
    let next = std::sync::atomic::AtomicI64::new(i64::MIN);
    session
        .declare_subscriber(lidar_ins::msg::keys::nav(vehicle))
        .callback(move |s| {
            let Ok(n) = lidar_ins::msg::decode::<lidar_ins::msg::NavMsg>(&s.payload().to_bytes())
            else {
                return;
            };
            if n.t_ns < next.load(std::sync::atomic::Ordering::Relaxed) {
                return;
            }
            next.store(
                n.t_ns + (every_s * 1e9) as i64,
                std::sync::atomic::Ordering::Relaxed,
            );
            eprintln!(
                "  nav t {:7.1} s  N {:9.2} E {:9.2} D {:7.2} m  1σ N {:.3} E {:.3} m  {}",
                n.t_ns as f64 * 1e-9,
                n.p_g_i[0],
                n.p_g_i[1],
                n.p_g_i[2],
                n.sigma_p[0],
                n.sigma_p[1],
                if n.status == 0 {
                    "fused"
                } else {
                    "dead reckoning"
                }
            );
        })
        .await
        .map_err(|e| e.to_string())
}

/// `bench latency`: the propagator in this process (one shared session), then in a child
/// process (`lidar-ins propagator`) reached over loopback TCP.
pub fn bench_latency(n: usize, rate_hz: f64) -> Result<Vec<svc::latency::LatencyReport>, String> {
    use lidar_ins::service::ZenohOpts;
    let rt = runtime()?;
    rt.block_on(async {
        let filter = lidar_ins::fusion::filter::FilterConfig::default();
        let pc = svc::propagator::config_from(&filter, 300_000_000, 2_000_000_000);
        let mut out = Vec::new();
        // one process
        {
            let session = open_session(&ZenohOpts::loopback()).await?;
            let (stop_tx, stop) = tokio::sync::watch::channel(false);
            let vehicle = Name::vehicle("bench-local").map_err(|e| e.to_string())?;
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
            prop.await.map_err(|e| e.to_string())??;
            session.close().await.map_err(|e| e.to_string())?;
        }
        // across processes
        {
            let port = std::net::TcpListener::bind("127.0.0.1:0")
                .and_then(|l| l.local_addr())
                .map_err(|e| e.to_string())?
                .port();
            let ep = format!("tcp/127.0.0.1:{port}");
            let exe = std::env::current_exe().map_err(|e| e.to_string())?;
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
                .map_err(|e| e.to_string())?;
            let session = open_session(&ZenohOpts {
                mode: "peer".into(),
                listen: vec![],
                connect: vec![ep],
            })
            .await?;
            let vehicle = Name::vehicle("bench-remote").map_err(|e| e.to_string())?;
            // wait for the propagator's liveliness token
            let t0 = std::time::Instant::now();
            loop {
                let r = session
                    .liveliness()
                    .get(lidar_ins::msg::keys::health(
                        &vehicle,
                        svc::propagator::STAGE,
                    ))
                    .await
                    .map_err(|e| e.to_string())?;
                if r.recv_async().await.is_ok() {
                    break;
                }
                if t0.elapsed().as_secs() > 30 {
                    return Err("the propagator process did not come up".into());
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
            session.close().await.map_err(|e| e.to_string())?;
        }
        Ok(out)
    })
}

/// The live view alone: subscribes to the vehicle's stages over Zenoh and serves the page on
/// the metrics address.
pub fn viz(args: StageArgs) -> Result<(), String> {
    let mut cfg = args.config()?;
    let addr = cfg.metrics.take().unwrap_or("127.0.0.1:9180".into());
    runtime()?.block_on(with_stage(&cfg, "viz", |ctx| async move {
        let hub = svc::viz::VizHub::new();
        let a = serve(&addr, ctx.telemetry.clone(), Some(hub.router())).await?;
        eprintln!("viz: live view on http://{a}/");
        svc::viz::run(ctx, hub, 10.0).await
    }))
}
