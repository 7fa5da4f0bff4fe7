//! Map server stage: the fleet map in a database ([`crate::store`]: SQLite or PostgreSQL),
//! served by region through a Zenoh queryable; per-tile compare-and-set updates, committed
//! durably before they are acknowledged, then announced on the notices key (with the tiles
//! they changed) so every vehicle's fusion refreshes. Several servers may share one PostgreSQL
//! database; each answers from it, so replicas never disagree.

use super::telemetry::{HealthStatus, MapMetrics, Telemetry};
use super::Ctx;
use crate::map::update::Limits;
use crate::msg::{
    decode, encode, keys, MapEvidenceMsg, MapNotice, MapQuery, MapReply, MapUpdate, MapUpdateAck,
};
use crate::store::{MapBackend, StoreConfig, StoreError, Summary};
use anyhow::Context as _;
use std::cell::RefCell;
use std::path::PathBuf;
use tokio::sync::{mpsc, oneshot};
use zenoh::qos::CongestionControl;

pub const STAGE: &str = "map-server";

/// What a map server serves.
#[derive(Debug, Clone, PartialEq)]
pub struct MapServe {
    pub store: StoreConfig,
    /// A `map_store/` JSON file loaded when the store is empty (its first start).
    pub seed: Option<PathBuf>,
    pub limits: Limits,
    /// Change detection from the fleet's evidence (`[map_server] changes`).
    pub changes: ChangeServe,
}

/// What the map server does with proposals from the fleet's evidence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ChangeMode {
    /// Apply each proposal as an update (audited in the history, sender `fleet-change-detection`).
    Apply,
    /// Queue each proposal in the review file (one JSON line each: the proposal with its
    /// update, for `map-update` once a person agrees).
    Review,
    /// Do not listen to evidence.
    #[default]
    Off,
}

/// Change detection's settings.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ChangeServe {
    pub mode: ChangeMode,
    pub rule: crate::map::change::ChangeRule,
    /// The fleet's vehicle names: evidence from any other is refused (and counted).
    pub vehicles: Vec<String>,
    /// The review queue (mode `review`).
    pub review_file: Option<PathBuf>,
}

type Job = Box<dyn FnOnce(&mut dyn MapBackend) + Send>;

/// The store on a thread of its own: database clients block (and PostgreSQL's runs its own
/// runtime), so the async workers only send it jobs.
#[derive(Clone)]
pub struct StoreWorker {
    jobs: mpsc::Sender<Job>,
}

impl StoreWorker {
    /// Open the store (and seed it when empty) on its thread.
    pub async fn start(serve: &MapServe) -> anyhow::Result<StoreWorker> {
        let (jobs, mut rx) = mpsc::channel::<Job>(64);
        let (ready_tx, ready) = oneshot::channel::<anyhow::Result<()>>();
        let serve = serve.clone();
        std::thread::spawn(move || {
            let mut store = match open_seeded(&serve) {
                Ok(s) => {
                    let _ = ready_tx.send(Ok(()));
                    s
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            while let Some(job) = rx.blocking_recv() {
                job(store.as_mut());
            }
        });
        ready.await.context("the map store's thread ended")??;
        Ok(StoreWorker { jobs })
    }

    /// Run `f` on the store.
    pub async fn call<R: Send + 'static>(
        &self,
        f: impl FnOnce(&mut dyn MapBackend) -> R + Send + 'static,
    ) -> anyhow::Result<R> {
        let (tx, rx) = oneshot::channel();
        let job: Job = Box::new(move |s| {
            let _ = tx.send(f(s));
        });
        self.jobs
            .send(job)
            .await
            .map_err(|_| anyhow::anyhow!("the map store's thread ended"))?;
        rx.await.context("the map store's thread ended")
    }
}

/// Open the configured store; load the seed file into it when it holds nothing yet.
pub fn open_seeded(serve: &MapServe) -> anyhow::Result<Box<dyn MapBackend>> {
    let mut store = serve
        .store
        .open()
        .with_context(|| format!("map store {:?}", serve.store))?;
    if let Some(seed) = &serve.seed {
        let s = store.summary()?;
        if s.planes == 0 && s.version == 0 {
            let file = crate::map::store::read_map_file(seed)
                .with_context(|| seed.display().to_string())?;
            match store.load(&file) {
                // another replica sharing the database loaded it first
                Err(StoreError::Refused(_)) if store.summary()?.planes > 0 => {}
                r => r.with_context(|| seed.display().to_string())?,
            }
        }
    }
    Ok(store)
}

fn now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

fn show(s: &Summary, m: &MapMetrics, tel: &Telemetry) {
    m.version.set(s.version as i64);
    m.planes.set(s.planes as i64);
    tel.set_health(
        STAGE,
        HealthStatus::Ok,
        format!("{} planes at version {}", s.planes, s.version),
    );
}

/// Serve the configured store until `stop` turns true. `ctx.vehicle` is unused: the map is
/// fleet-wide.
pub async fn run(ctx: Ctx, serve: MapServe) -> anyhow::Result<()> {
    let Ctx {
        session,
        telemetry: tel,
        mut stop,
        ..
    } = ctx;
    let e = |e: zenoh::Error| anyhow::anyhow!(e);
    let m = MapMetrics::register(&tel);
    let store = StoreWorker::start(&serve).await?;
    let summary = store.call(|s| s.summary()).await??;
    show(&summary, &m, &tel);
    let _token = super::declare_alive(&session, &keys::fleet(), STAGE).await?;
    let queries = session
        .declare_queryable(keys::map_query())
        .await
        .map_err(e)?;
    let updates = session
        .declare_queryable(keys::map_update())
        .await
        .map_err(e)?;
    let notices = session
        .declare_publisher(keys::map_notices())
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(e)?;
    let evidence = match serve.changes.mode {
        ChangeMode::Off => None,
        _ => Some(
            session
                .declare_subscriber(keys::map_evidence_all())
                .await
                .map_err(e)?,
        ),
    };
    let mut changes = Changes::new(&serve.changes);
    tracing::info!(
        "map server: {} planes at version {} from {:?}",
        summary.planes,
        summary.version,
        serve.store
    );
    loop {
        tokio::select! {
            q = queries.recv_async() => {
                let Ok(q) = q else { break };
                answer_query(&store, &tel, q).await?;
            }
            q = updates.recv_async() => {
                let Ok(q) = q else { break };
                let ack = take_update(&store, &tel, &serve.limits, &q).await;
                m.updates.with_label_values(&[ack_label(&ack)]).inc();
                q.reply(q.key_expr().clone(), encode(&ack)).await.map_err(e)?;
                if let MapUpdateAck::Applied { version, tiles } = ack {
                    notices.put(encode(&MapNotice { version, tiles })).await.map_err(e)?;
                    tel.published(STAGE, "map_notice");
                    if let Ok(Ok(s)) = store.call(|s| s.summary()).await {
                        tracing::info!("map server: version {} ({} planes)", s.version, s.planes);
                        show(&s, &m, &tel);
                    }
                }
            }
            s = async { evidence.as_ref().expect("guarded").recv_async().await }, if evidence.is_some() => {
                let Ok(s) = s else { break };
                let sender = keys::evidence_sender(s.key_expr().as_str()).unwrap_or_default().to_string();
                let applied = changes.take(&store, &tel, &m, &serve.limits, &sender, &s.payload().to_bytes()).await?;
                for ack in applied {
                    if let MapUpdateAck::Applied { version, tiles } = ack {
                        notices.put(encode(&MapNotice { version, tiles })).await.map_err(e)?;
                        tel.published(STAGE, "map_notice");
                    }
                }
                if let Ok(Ok(s)) = store.call(|s| s.summary()).await {
                    show(&s, &m, &tel);
                }
            }
            _ = stop.changed() => if *stop.borrow() { break },
        }
    }
    tel.set_health(STAGE, HealthStatus::Stopped, "");
    Ok(())
}

async fn answer_query(
    store: &StoreWorker,
    tel: &Telemetry,
    q: zenoh::query::Query,
) -> anyhow::Result<()> {
    let e = |e: zenoh::Error| anyhow::anyhow!(e);
    let bytes = q
        .payload()
        .map(|p| p.to_bytes().to_vec())
        .unwrap_or_default();
    let mq = match decode::<MapQuery>(&bytes) {
        Ok(mq) => mq,
        Err(err) => {
            tel.rejected(STAGE, "map_query", &err);
            return q.reply_err(err.to_string()).await.map_err(e);
        }
    };
    tel.received(STAGE, "map_query");
    match store
        .call(move |s| s.region(mq.center_ne_m, mq.radius_m))
        .await?
    {
        Ok(r) => {
            let reply = MapReply {
                version: r.version,
                tiles: r.tiles,
                planes: r.planes,
            };
            q.reply(q.key_expr().clone(), encode(&reply))
                .await
                .map_err(e)?;
            tel.published(STAGE, "map_reply");
        }
        Err(err) => {
            tracing::warn!("map server: region query failed: {err}");
            q.reply_err(format!("map store: {err}")).await.map_err(e)?;
        }
    }
    Ok(())
}

/// Decode, check the size and apply an update: the acknowledgement to send.
async fn take_update(
    store: &StoreWorker,
    tel: &Telemetry,
    limits: &Limits,
    q: &zenoh::query::Query,
) -> MapUpdateAck {
    let bytes = q
        .payload()
        .map(|p| p.to_bytes().to_vec())
        .unwrap_or_default();
    if bytes.len() > limits.max_bytes {
        return MapUpdateAck::Rejected {
            reason: format!(
                "update of {} bytes: the limit is {} bytes per update",
                bytes.len(),
                limits.max_bytes
            ),
        };
    }
    let up = match decode::<MapUpdate>(&bytes) {
        Ok(up) => up,
        Err(err) => {
            tel.rejected(STAGE, "map_update", &err);
            return MapUpdateAck::Rejected {
                reason: err.to_string(),
            };
        }
    };
    tel.received(STAGE, "map_update");
    let limits = *limits;
    let res = store.call(move |s| s.apply(&up, now_ns(), &limits)).await;
    match res {
        Ok(Ok(ack)) => ack,
        Ok(Err(err)) => store_failure(err),
        Err(err) => MapUpdateAck::Rejected {
            reason: err.to_string(),
        },
    }
}

fn store_failure(err: StoreError) -> MapUpdateAck {
    tracing::warn!("map server: update failed: {err}");
    MapUpdateAck::Rejected {
        reason: format!("map store: {err} (not applied; retry with the same id)"),
    }
}

/// The fleet's evidence, aggregated, and what becomes of its proposals.
struct Changes {
    cfg: ChangeServe,
    agg: crate::map::change::Aggregator,
    /// Proposal ids already applied or queued (the aggregator proposes until settled).
    done: std::collections::BTreeSet<String>,
}

impl Changes {
    fn new(cfg: &ChangeServe) -> Changes {
        Changes {
            cfg: cfg.clone(),
            agg: crate::map::change::Aggregator::new(cfg.rule.clone()),
            done: Default::default(),
        }
    }

    /// One evidence payload from the vehicle its key names (`sender`, bound to the vehicle's
    /// certificate by the routers' access control): refused (counted by reason) or aggregated;
    /// the acknowledgements of the proposals it led to (mode `apply`).
    async fn take(
        &mut self,
        store: &StoreWorker,
        tel: &Telemetry,
        m: &MapMetrics,
        limits: &Limits,
        sender: &str,
        bytes: &[u8],
    ) -> anyhow::Result<Vec<MapUpdateAck>> {
        let msg = match decode::<MapEvidenceMsg>(bytes) {
            Ok(msg) => msg,
            Err(err) => {
                tel.rejected(STAGE, "map_evidence", &err);
                m.evidence.with_label_values(&[err.reason()]).inc();
                return Ok(Vec::new());
            }
        };
        if msg.vehicle != sender {
            m.evidence.with_label_values(&["sender_mismatch"]).inc();
            tel.warn_limited(
                STAGE,
                "evidence_sender",
                format!(
                    "map server: evidence naming '{}' on the key of '{sender}' refused",
                    msg.vehicle
                ),
            );
            return Ok(Vec::new());
        }
        if !self.cfg.vehicles.contains(&msg.vehicle) {
            m.evidence.with_label_values(&["unknown_vehicle"]).inc();
            tel.warn_limited(
                STAGE,
                "evidence_vehicle",
                format!(
                    "map server: evidence from unknown vehicle '{}' refused",
                    msg.vehicle
                ),
            );
            return Ok(Vec::new());
        }
        tel.received(STAGE, "map_evidence");
        m.evidence.with_label_values(&["accepted"]).inc();
        self.agg
            .ingest(&msg.vehicle, msg.map_version, &msg.evidence);
        let proposals = self.proposals(store).await?;
        let mut acks = Vec::new();
        for p in proposals {
            if let Some(ack) = self.settle(store, limits, p).await? {
                m.updates.with_label_values(&[ack_label(&ack)]).inc();
                acks.push(ack);
            }
        }
        Ok(acks)
    }

    /// The aggregator's proposals against the planes near the evidence (the whole store's
    /// planes by id, as the proposals name them).
    async fn proposals(
        &self,
        store: &StoreWorker,
    ) -> anyhow::Result<Vec<crate::map::change::Proposal>> {
        let agg = self.agg.clone();
        let done = self.done.clone();
        store
            .call(move |s| {
                // plane by plane, not the whole store: a city map has a million planes
                let (s, failed) = (RefCell::new(s), RefCell::new(None::<StoreError>));
                let plane_of = |id| match s.borrow_mut().plane(id) {
                    Ok(p) => p,
                    Err(e) => {
                        failed.borrow_mut().get_or_insert(e);
                        None
                    }
                };
                let ps = agg.proposals(&plane_of);
                if let Some(e) = failed.into_inner() {
                    return Err(e);
                }
                Ok(ps
                    .into_iter()
                    .filter(|p| !done.contains(&p.update.id))
                    .collect())
            })
            .await?
            .map_err(anyhow::Error::from)
    }

    /// Apply or queue one proposal; the store's answer when applied.
    async fn settle(
        &mut self,
        store: &StoreWorker,
        limits: &Limits,
        p: crate::map::change::Proposal,
    ) -> anyhow::Result<Option<MapUpdateAck>> {
        self.done.insert(p.update.id.clone());
        if self.cfg.mode == ChangeMode::Review {
            // queued as a `map-update` file at today's tile versions: approved later, it
            // conflicts if the map there changed since (`lidar-ins map-review --apply`)
            let q = p.clone();
            let update = store
                .call(move |s| crate::store::proposal_at_current_tiles(s, &q))
                .await??;
            let queued = crate::map::change::Proposal { update, ..p };
            queue_for_review(self.cfg.review_file.as_deref(), &queued)?;
            tracing::info!(
                "map server: change proposal {} queued for review",
                queued.update.id
            );
            return Ok(None);
        }
        let limits = *limits;
        let q = p.clone();
        let ack = store
            .call(move |s| crate::store::apply_proposal(s, &q, &limits, now_ns()))
            .await??;
        if let MapUpdateAck::Applied { version, .. } = &ack {
            self.agg.settle(&p, *version);
        }
        tracing::info!("map server: change proposal {}: {ack:?}", p.update.id);
        Ok(Some(ack))
    }
}

fn ack_label(a: &MapUpdateAck) -> &'static str {
    match a {
        MapUpdateAck::Applied { .. } => "applied",
        MapUpdateAck::Conflict { .. } => "conflict",
        MapUpdateAck::Rejected { .. } => "rejected",
    }
}

/// Append a proposal to the review file (one JSON line; created when missing).
fn queue_for_review(
    path: Option<&std::path::Path>,
    p: &crate::map::change::Proposal,
) -> anyhow::Result<()> {
    use std::io::Write;
    let path = path.ok_or_else(|| anyhow::anyhow!("changes = \"review\" needs review_file"))?;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("review file {}", path.display()))?;
    writeln!(f, "{}", serde_json::to_string(p)?)?;
    f.sync_data()?;
    Ok(())
}

/// Send a map update and wait for the server's acknowledgement (up to `timeout`). Safe to
/// call again with the same update after a timeout: the id makes it apply at most once.
pub async fn send_update(
    session: &zenoh::Session,
    up: &MapUpdate,
    timeout: std::time::Duration,
) -> anyhow::Result<MapUpdateAck> {
    let replies = session
        .get(keys::map_update())
        .payload(encode(up))
        .timeout(timeout)
        .await
        .map_err(anyhow::Error::msg)?;
    match replies.recv_async().await {
        Ok(r) => match r.result() {
            Ok(s) => decode::<MapUpdateAck>(&s.payload().to_bytes()).map_err(anyhow::Error::msg),
            Err(err) => Err(anyhow::anyhow!(
                "map server: {}",
                String::from_utf8_lossy(&err.payload().to_bytes())
            )),
        },
        Err(_) => Err(anyhow::anyhow!("no map server answered")),
    }
}
