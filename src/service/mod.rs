//! The service: stages as async tasks over Zenoh. Each stage only wires messages (`msg`) to the
//! pure core; no maths lives here.
//!
//! - [`extractor`]: scans of one shard in, lines out (N workers share a vehicle's scans).
//! - [`fusion`]: IMU, GNSS and lines in, the engine on a delayed horizon, snapshots and progress out.
//! - [`propagator`]: IMU and fusion snapshots in, the navigation state at the IMU rate out.
//! - [`map_server`]: the fleet map: region queries, compare-and-set updates, notices.
//! - [`ros_bridge`]: a ROS 2 node over rmw_zenoh: sensor topics in, navigation out.
//! - [`source`]: a vehicle's raw data: a log paced on fusion's progress, or live in real time.
//! - [`telemetry`]: Prometheus metrics and health over HTTP.

pub mod config;
pub mod extractor;
pub mod fusion;
pub mod gaps;
pub mod latency;
pub mod map_client;
pub mod map_server;
pub mod propagator;
pub mod ros_bridge;
pub mod router_stats;
pub mod source;
pub mod telemetry;
pub mod viz;

use crate::conventions::TimeNs;
use crate::msg::{decode, keys::Name, Validate};
use anyhow::Context as _;
use std::path::{Path, PathBuf};
use telemetry::Telemetry;
use tokio::sync::watch;

/// Context for Zenoh's errors (boxed, so `anyhow::Context` does not apply): the operation and
/// the key expression or endpoint it concerned.
pub trait ZenohContext<T> {
    fn zenoh_context<D: std::fmt::Display>(self, what: impl FnOnce() -> D) -> anyhow::Result<T>;
}

impl<T> ZenohContext<T> for zenoh::Result<T> {
    fn zenoh_context<D: std::fmt::Display>(self, what: impl FnOnce() -> D) -> anyhow::Result<T> {
        self.map_err(|e| anyhow::anyhow!("{}: {e}", what()))
    }
}

/// What every stage runs with: the process's one Zenoh session, the vehicle it serves, the
/// process's telemetry and the stop signal.
#[derive(Clone)]
pub struct Ctx {
    pub session: zenoh::Session,
    pub vehicle: Name,
    pub telemetry: Telemetry,
    pub stop: watch::Receiver<bool>,
}

/// Declare stage `stage`'s liveliness token `lins/<ns>/health/<stage>` (`ns`: the vehicle, or
/// `fleet` for fleet-wide stages); it is withdrawn when the returned token drops.
pub async fn declare_alive(
    session: &zenoh::Session,
    ns: &Name,
    stage: &str,
) -> anyhow::Result<zenoh::liveliness::LivelinessToken> {
    session
        .liveliness()
        .declare_token(crate::msg::keys::health(ns, stage))
        .await
        .map_err(anyhow::Error::msg)
}

/// A subscriber that takes every sample in order (fusion, extractors: exactness first). Its
/// queue ([`QUEUE`]) holds minutes of a vehicle's data; replays pace themselves on fusion's
/// progress so it never fills.
pub type Sub =
    zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

pub async fn subscribe(session: &zenoh::Session, key: String) -> anyhow::Result<Sub> {
    session
        .declare_subscriber(key)
        .with(zenoh::handlers::FifoChannel::new(QUEUE))
        .await
        .map_err(anyhow::Error::msg)
}

/// A subscriber with a small ring queue (the propagator: freshness first): a slow consumer
/// drops its oldest samples rather than ever holding Zenoh back.
pub type RingSub =
    zenoh::pubsub::Subscriber<zenoh::handlers::RingChannelHandler<zenoh::sample::Sample>>;

pub async fn subscribe_ring(
    session: &zenoh::Session,
    key: String,
    depth: usize,
) -> anyhow::Result<RingSub> {
    session
        .declare_subscriber(key)
        .with(zenoh::handlers::RingChannel::new(depth))
        .await
        .map_err(anyhow::Error::msg)
}

/// Decode a sample, counting it as received or rejected (by reason) on `input`.
pub fn recv_msg<T: serde::de::DeserializeOwned + Validate>(
    tel: &Telemetry,
    stage: &str,
    input: &str,
    s: &zenoh::sample::Sample,
) -> Option<T> {
    match decode::<T>(&s.payload().to_bytes()) {
        Ok(m) => {
            tel.received(stage, input);
            Some(m)
        }
        Err(err) => {
            tel.rejected(stage, input, &err);
            None
        }
    }
}

/// Zenoh's session modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    #[default]
    Peer,
    /// Of a router.
    Client,
    Router,
}

impl Mode {
    pub const ALL: [Mode; 3] = [Mode::Peer, Mode::Client, Mode::Router];

    pub fn name(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Mode {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Mode> {
        Mode::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| anyhow::anyhow!("zenoh mode '{s}': use peer, client or router"))
    }
}

/// A stage's Zenoh session: its mode (`peer`, or `client` of a router, or `router`) and
/// endpoints. Multicast and gossip scouting are always off: stages find each other only
/// through the endpoints configured (or a router), never by probing every interface (scouting
/// would also let a peer reach others around a router's access control).
#[derive(Debug, Clone, PartialEq, Default, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohOpts {
    pub mode: Mode,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// The process's TLS identity, for `tls/` endpoints (both ways, mutual).
    pub tls: Option<TlsOpts>,
    /// Zenoh's `access_control` section (its own JSON5 schema, passed through unchanged) in a
    /// file: the policy a router enforces on every transport.
    pub access_control: Option<PathBuf>,
}

/// A typed subset of Zenoh's `transport.link.tls`: one identity per process, used both when
/// it listens and when it connects, and mutual authentication always on (a TLS link without
/// a client certificate would have no common name for access control to judge).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsOpts {
    /// The fleet CA's certificate (PEM): the only issuer trusted.
    pub root_ca: PathBuf,
    /// This process's certificate (PEM, issued by the fleet CA; its common name is its identity).
    pub cert: PathBuf,
    /// Its private key (PEM).
    pub key: PathBuf,
}

impl TlsOpts {
    /// The certificate files of identity `name` in a directory written by `lidar-ins pki`.
    pub fn in_dir(dir: &Path, name: &str) -> TlsOpts {
        TlsOpts {
            root_ca: dir.join("ca.pem"),
            cert: dir.join(format!("{name}.pem")),
            key: dir.join(format!("{name}.key")),
        }
    }

    /// Zenoh's `transport.link.tls` section; every file must exist (named in the error).
    fn zenoh_section(&self) -> anyhow::Result<serde_json::Value> {
        for (field, p) in [
            ("zenoh.tls.root_ca", &self.root_ca),
            ("zenoh.tls.cert", &self.cert),
            ("zenoh.tls.key", &self.key),
        ] {
            if !p.is_file() {
                anyhow::bail!("{field}: no file {}", p.display());
            }
        }
        let s = |p: &PathBuf| p.display().to_string();
        Ok(serde_json::json!({
            "root_ca_certificate": s(&self.root_ca),
            "listen_certificate": s(&self.cert),
            "listen_private_key": s(&self.key),
            "connect_certificate": s(&self.cert),
            "connect_private_key": s(&self.key),
            "enable_mtls": true,
            "verify_name_on_connect": true,
            "close_link_on_expiration": true,
        }))
    }
}

impl ZenohOpts {
    /// A peer on an ephemeral loopback port, for in-process runs and tests.
    pub fn loopback() -> Self {
        ZenohOpts {
            listen: vec!["tcp/127.0.0.1:0".into()],
            ..Default::default()
        }
    }

    /// A client of the router at `endpoint`, with no TLS identity.
    pub fn client(endpoint: String) -> Self {
        ZenohOpts {
            mode: Mode::Client,
            connect: vec![endpoint],
            ..Default::default()
        }
    }

    /// The Zenoh configuration: endpoints, TLS, access control, scouting off.
    pub fn zenoh_config(&self) -> anyhow::Result<zenoh::Config> {
        let mut cfg = serde_json::json!({
            "mode": self.mode.name(),
            "listen": { "endpoints": self.listen },
            // wait for the configured endpoints (a router started later) rather than give up
            "connect": {
                "endpoints": self.connect,
                "timeout_ms": -1,
                "exit_on_failure": false,
                "retry": { "period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2 },
            },
            "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        });
        if self.mode == Mode::Router {
            // read by the router itself (`router_stats`: what it dropped); remote queries of
            // `@/**` fall under its access control, which allows none
            cfg["adminspace"] = serde_json::json!({ "enabled": true, "permissions": { "read": true, "write": false } });
        }
        if let Some(tls) = &self.tls {
            cfg["transport"] = serde_json::json!({ "link": { "tls": tls.zenoh_section()? } });
        }
        let mut zc = zenoh::Config::from_json5(&cfg.to_string())
            .map_err(|e| anyhow::anyhow!("zenoh config: {e}"))?;
        if let Some(path) = &self.access_control {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("zenoh.access_control: {}", path.display()))?;
            zc.insert_json5("access_control", &text)
                .map_err(|e| anyhow::anyhow!("zenoh.access_control {}: {e}", path.display()))?;
        }
        Ok(zc)
    }
}

/// Open a session on the given endpoints with multicast and gossip scouting off.
pub async fn open_session(opts: &ZenohOpts) -> anyhow::Result<zenoh::Session> {
    let cfg = opts.zenoh_config()?;
    zenoh::open(cfg).await.zenoh_context(|| {
        format!(
            "zenoh open ({:?}, listen {:?}, connect {:?})",
            opts.mode, opts.listen, opts.connect
        )
    })
}

/// Depth of every subscriber queue. A replay paces itself on fusion's progress, so at most a
/// second or so of IMU samples is ever queued; the depth keeps a publisher's blocking delivery
/// (congestion control `Block`) from ever stalling a runtime thread.
pub const QUEUE: usize = 65_536;

/// How long a replay waits for the pipeline before giving up (a stage is missing).
pub const PROGRESS_TIMEOUT_NS: TimeNs = 20_000_000_000;

/// How the source feeds the pipeline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// Back-pressure on fusion's progress: exact at any speed.
    Paced,
    /// On the sensors' clock, `speed`× real time: the fusion window decides.
    Live { speed: f64 },
}

/// The stages `run_pipeline` starts in one process.
#[derive(Debug, Clone)]
pub struct PipelineOpts {
    pub workers: u32,
    pub fusion: fusion::FusionOpts,
    /// Run a map server in the process serving this (fusion's map then comes from it when
    /// `fusion.map` is remote).
    pub map_server: Option<map_server::MapServe>,
    pub propagator: bool,
    pub pace: Pace,
    pub inject: extractor::InjectDelay,
    /// Keep fusion's per-scan reports (`LidarReportMsg`: lines and predictions) for a recording.
    pub record_reports: bool,
}

impl PipelineOpts {
    /// Every stage, the map from the vehicle description, paced, no propagator.
    pub fn paced(workers: u32, window_ns: TimeNs, snapshot_every_ns: TimeNs) -> Self {
        PipelineOpts {
            workers,
            fusion: fusion::FusionOpts {
                window_ns,
                snapshot_every_ns,
                map: map_client::MapSource::Description,
                resume: false,
                aiding: crate::replay::Aiding::GnssLidar,
                self_init: false,
                navigator: Default::default(),
                evidence_every_ns: None,
            },
            map_server: None,
            propagator: false,
            pace: Pace::Paced,
            inject: Default::default(),
            record_reports: false,
        }
    }
}

/// What a pipeline run gives back.
#[derive(Debug, Clone)]
pub struct PipelineOutput {
    /// Fusion's snapshots as trajectory rows, in time order.
    pub rows: Vec<crate::replay::Row>,
    /// The integrity each snapshot carried.
    pub integrity: Vec<crate::msg::Integrity>,
    pub fusion: fusion::FusionCounts,
    /// Fusion's per-scan reports as published, when `record_reports` (else empty).
    pub reports: Vec<crate::msg::LidarReportMsg>,
}

/// Everything in one process over one shared session: a map server (optional), fusion,
/// `workers` extractor workers, a propagator (optional), a recorder of fusion's snapshots, and
/// the source. Stops the stages it started when the source's log is done.
pub async fn run_pipeline(
    session: &zenoh::Session,
    telemetry: &Telemetry,
    vehicle: &Name,
    header: &crate::log::Header,
    records: &[crate::log::Record],
    opts: &PipelineOpts,
) -> anyhow::Result<PipelineOutput> {
    use crate::msg::{decode, keys, FusionStateMsg};
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let ctx = Ctx {
        session: session.clone(),
        vehicle: vehicle.clone(),
        telemetry: telemetry.clone(),
        stop: stop_rx.clone(),
    };
    let (count_tx, mut count_rx) = tokio::sync::oneshot::channel::<u64>();
    let sub = subscribe(session, keys::fusion_state(vehicle)).await?;
    // the recorder drains fusion's snapshots as they come, until it has all of them
    let recorder = tokio::spawn(async move {
        let mut rows = Vec::new();
        let mut target: Option<u64> = None;
        loop {
            if target.is_some_and(|n| rows.len() as u64 >= n) {
                return Ok::<_, anyhow::Error>(rows);
            }
            tokio::select! {
                s = sub.recv_async() => {
                    let s = s.map_err(anyhow::Error::msg)?;
                    match decode::<FusionStateMsg>(&s.payload().to_bytes()) {
                        Ok(m) => {
                            let (x, p) = m.to_filter();
                            rows.push((crate::replay::Row::of(&x, &p), m.integrity));
                        }
                        Err(e) => tracing::warn!("recorder: refused a snapshot: {e}"),
                    }
                }
                n = &mut count_rx, if target.is_none() => target = Some(n.map_err(anyhow::Error::msg)?),
            }
        }
    });
    let reports = match opts.record_reports {
        true => Some(record_reports(session, vehicle).await?),
        false => None,
    };
    let fleet_up = Alive::watch(session, &keys::fleet()).await?;
    let vehicle_up = Alive::watch(session, vehicle).await?;
    let map_server = opts
        .map_server
        .as_ref()
        .map(|serve| tokio::spawn(map_server::run(ctx.clone(), serve.clone())));
    if map_server.is_some() {
        // fusion asks for its map as it starts: with the server answering, it gets it at once
        if let Err(e) = fleet_up.until(&[map_server::STAGE.to_string()]).await {
            let _ = stop_tx.send(true);
            return Err(e);
        }
    }
    let propagator = opts.propagator.then(|| {
        let cfg = propagator::config_from(&header.filter, opts.fusion.window_ns, 2_000_000_000);
        tokio::spawn(propagator::run(ctx.clone(), cfg))
    });
    let fusion = tokio::spawn(fusion::run(
        ctx.clone(),
        header.clone(),
        opts.fusion.clone(),
    ));
    let metrics = std::sync::Arc::new(telemetry::ExtractorMetrics::register(telemetry));
    let mut extractors = Vec::new();
    for w in 0..opts.workers.max(1) {
        extractors.push(tokio::spawn(extractor::run(
            ctx.clone(),
            header.lidars.clone(),
            w,
            metrics.clone(),
            opts.inject,
        )));
    }
    // a stage that never comes up stops the others, as a failed source does
    let up = vehicle_up.until(&stages_started(opts)).await;
    let sent = match opts.pace {
        _ if up.is_err() => up,
        Pace::Paced => {
            source::replay(
                session,
                vehicle,
                header,
                records,
                opts.workers.max(1),
                opts.fusion.window_ns,
            )
            .await
        }
        Pace::Live { speed } => source::live(
            session,
            vehicle,
            header,
            records,
            opts.workers.max(1),
            speed,
            opts.fusion.window_ns,
            stop_rx.clone(),
        )
        .await
        .map(|_| ()),
    };
    if sent.is_err() {
        let _ = stop_tx.send(true);
    }
    let fusion_counts = fusion.await.map_err(anyhow::Error::msg)?;
    let _ = stop_tx.send(true);
    for x in extractors {
        x.await.map_err(anyhow::Error::msg)??;
    }
    if let Some(p) = propagator {
        p.await.map_err(anyhow::Error::msg)??;
    }
    if let Some(m) = map_server {
        m.await.map_err(anyhow::Error::msg)??;
    }
    sent?;
    let fc = fusion_counts?;
    let _ = count_tx.send(fc.snapshots);
    let recorded = tokio::time::timeout(std::time::Duration::from_secs(20), recorder)
        .await
        .map_err(|_| anyhow::anyhow!("snapshots went missing"))?
        .map_err(anyhow::Error::msg)??;
    let (rows, integrity) = recorded.into_iter().unzip();
    let reports = match reports {
        Some((stop, task)) => {
            let _ = stop.send(());
            task.await.map_err(anyhow::Error::msg)?
        }
        None => Vec::new(),
    };
    Ok(PipelineOutput {
        rows,
        integrity,
        fusion: fc,
        reports,
    })
}

/// The vehicle stages `run_pipeline` starts, by the names of their liveliness tokens.
fn stages_started(opts: &PipelineOpts) -> Vec<String> {
    let mut names = vec![fusion::STAGE.to_string()];
    names.extend((0..opts.workers.max(1)).map(extractor::stage_name));
    if opts.propagator {
        names.push(propagator::STAGE.to_string());
    }
    names
}

/// The liveliness tokens of a namespace's stages (`lins/<ns>/health/<stage>`) as they appear.
/// A stage declares its token once its subscriptions and queryables exist, so a source that
/// waits for the tokens of the stages it feeds loses nothing, and starts as soon as they are
/// up (it slept a fixed 200 ms before: a tenth of a 600 s paced replay at 300× real time).
struct Alive {
    sub: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    seen: std::collections::BTreeSet<String>,
}

impl Alive {
    /// Watch from now on (with the tokens already declared): declare before starting stages.
    async fn watch(session: &zenoh::Session, ns: &Name) -> anyhow::Result<Alive> {
        let sub = session
            .liveliness()
            .declare_subscriber(crate::msg::keys::health_all(ns))
            .history(true)
            .with(zenoh::handlers::FifoChannel::new(256))
            .await
            .zenoh_context(|| format!("watch the liveliness of {ns}'s stages"))?;
        Ok(Alive {
            sub,
            seen: Default::default(),
        })
    }

    /// Until every stage of `stages` is alive; an error after [`PROGRESS_TIMEOUT_NS`].
    async fn until(mut self, stages: &[String]) -> anyhow::Result<()> {
        let timeout = std::time::Duration::from_nanos(PROGRESS_TIMEOUT_NS as u64);
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let missing: Vec<&String> = stages.iter().filter(|s| !self.seen.contains(*s)).collect();
            if missing.is_empty() {
                return Ok(());
            }
            let s = tokio::time::timeout_at(deadline, self.sub.recv_async())
                .await
                .map_err(|_| anyhow::anyhow!("stages {missing:?} not alive after {timeout:?}"))?
                .map_err(anyhow::Error::msg)?;
            let stage = s.key_expr().as_str().rsplit('/').next().unwrap_or_default();
            match s.kind() {
                zenoh::sample::SampleKind::Put => self.seen.insert(stage.to_string()),
                zenoh::sample::SampleKind::Delete => self.seen.remove(stage),
            };
        }
    }
}

/// A task that keeps every `LidarReportMsg` fusion publishes until told to stop, then drains
/// what is queued (fusion has stopped by then: everything it published is queued).
async fn record_reports(
    session: &zenoh::Session,
    vehicle: &Name,
) -> anyhow::Result<(
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<Vec<crate::msg::LidarReportMsg>>,
)> {
    use crate::msg::{decode, keys, LidarReportMsg};
    let sub = subscribe(session, keys::lidar_report_all(vehicle)).await?;
    let (stop_tx, mut stop) = tokio::sync::oneshot::channel::<()>();
    let keep =
        |out: &mut Vec<LidarReportMsg>, s: &zenoh::sample::Sample| match decode::<LidarReportMsg>(
            &s.payload().to_bytes(),
        ) {
            Ok(m) => out.push(m),
            Err(e) => tracing::warn!("recorder: refused a LIDAR report: {e}"),
        };
    let task = tokio::spawn(async move {
        let mut out = Vec::new();
        loop {
            tokio::select! {
                s = sub.recv_async() => match s {
                    Ok(s) => keep(&mut out, &s),
                    Err(_) => return out,
                },
                _ = &mut stop => break,
            }
        }
        while let Ok(Some(s)) = sub.try_recv() {
            keep(&mut out, &s);
        }
        out
    });
    Ok((stop_tx, task))
}
