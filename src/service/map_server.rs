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
use crate::store::{MapBackend, Request, StoreConfig, StoreError, Summary};
use anyhow::Context as _;
use std::cell::RefCell;
use std::path::PathBuf;
use tokio::sync::{mpsc, oneshot};
use tokio::task::JoinSet;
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
#[derive(Debug, Clone, PartialEq)]
pub struct ChangeServe {
    pub mode: ChangeMode,
    pub rule: crate::map::change::ChangeRule,
    /// The fleet's vehicle names: evidence from any other is refused (and counted).
    pub vehicles: Vec<String>,
    /// The review queue (mode `review`).
    pub review_file: Option<PathBuf>,
    /// How long stored passes count (ns; `[map_server] evidence_keep_s`): older ones are
    /// pruned from the store, which bounds it to the passes of that time.
    pub keep_ns: i64,
}

/// Passes count for 30 days by default.
pub const DEFAULT_KEEP_S: u64 = 30 * 86_400;

impl Default for ChangeServe {
    fn default() -> Self {
        ChangeServe {
            mode: ChangeMode::default(),
            rule: Default::default(),
            vehicles: Vec::new(),
            review_file: None,
            keep_ns: DEFAULT_KEEP_S as i64 * 1_000_000_000,
        }
    }
}

type Job = Box<dyn FnOnce(&mut dyn MapBackend) + Send>;

/// An update for the writer, answered once durably committed (or failed).
struct Write {
    req: Request,
    answer: oneshot::Sender<Result<MapUpdateAck, StoreError>>,
}

/// Updates taken and not yet answered at most: past this the server takes no more until one is
/// answered (the queryable's channel holds the rest), so a flood of updates cannot grow the
/// server's memory without bound, as the loop that applied one at a time could not.
const MAX_PENDING_UPDATES: usize = 4 * WRITE_BATCH;

/// Updates the writer gives the store at once at most (both backends commit up to 64 in one
/// transaction): bounds how long the first of them waits for its answer.
const WRITE_BATCH: usize = 64;

/// The store on threads of its own: database clients block (and PostgreSQL's runs its own
/// runtime), so the async workers only send them work. Two handles of one store: the jobs'
/// (region queries, change detection's reads and passes) and the writer's, which applies
/// every update of this server: each time all that are waiting (up to [`WRITE_BATCH`]) in one
/// [`MapBackend::apply_batch`], so concurrent senders share a durable commit, and a region
/// query never waits behind a batch.
#[derive(Clone)]
pub struct StoreWorker {
    jobs: mpsc::Sender<Job>,
    writes: mpsc::Sender<Write>,
}

/// The notices of the updates the writer applied, in the order it applied them.
pub type Notices = mpsc::UnboundedReceiver<MapNotice>;

impl StoreWorker {
    /// Open the store (and seed it when empty) on its threads; the applied updates' notices
    /// come out of the receiver, in version order.
    pub async fn start(serve: &MapServe) -> anyhow::Result<(StoreWorker, Notices)> {
        let (jobs, mut rx) = mpsc::channel::<Job>(64);
        let (ready_tx, ready) = oneshot::channel::<anyhow::Result<()>>();
        let s = serve.clone();
        std::thread::spawn(move || {
            // the reader's index warmed before the first answer (`MapBackend::warm_index`)
            let opened = open_seeded(&s).and_then(|mut store| {
                store.warm_index()?;
                Ok(store)
            });
            let mut store = match opened {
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
        // opened after the seeding: the writer's first answer is against the seeded map
        let (writes, rx) = mpsc::channel::<Write>(4 * WRITE_BATCH);
        let (notices, out) = mpsc::unbounded_channel();
        let (ready_tx, ready) = oneshot::channel::<anyhow::Result<()>>();
        let cfg = serve.store.clone();
        std::thread::spawn(move || match cfg.open() {
            Ok(store) => {
                let _ = ready_tx.send(Ok(()));
                write_loop(store, rx, notices);
            }
            Err(e) => {
                let _ = ready_tx.send(Err(anyhow::Error::from(e).context(format!("{cfg:?}"))));
            }
        });
        ready.await.context("the map store's writer ended")??;
        Ok((StoreWorker { jobs, writes }, out))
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

    /// Apply `up` through the writer (with the updates of other senders waiting then): its
    /// answer once durably committed; its notice, when applied, goes out with the others'.
    pub async fn apply(
        &self,
        up: MapUpdate,
        time_ns: i64,
        limits: Limits,
    ) -> anyhow::Result<Result<MapUpdateAck, StoreError>> {
        let (answer, rx) = oneshot::channel();
        let req = Request {
            up,
            time_ns,
            limits,
        };
        self.writes
            .send(Write { req, answer })
            .await
            .map_err(|_| anyhow::anyhow!("the map store's writer ended"))?;
        rx.await.context("the map store's writer ended")
    }
}

/// The writer's thread: every waiting update (up to [`WRITE_BATCH`]) in one batch; the
/// notices of those applied queued in the order applied, then the answers sent. A repeated
/// update id's first answer is noticed again only if no newer version was (a server's notices
/// never go back in version: each tile's arrive in version order).
fn write_loop(
    mut store: Box<dyn MapBackend>,
    mut rx: mpsc::Receiver<Write>,
    notices: mpsc::UnboundedSender<MapNotice>,
) {
    let mut noticed = 0u64;
    while let Some(first) = rx.blocking_recv() {
        let mut writes = vec![first];
        while writes.len() < WRITE_BATCH {
            match rx.try_recv() {
                Ok(w) => writes.push(w),
                Err(_) => break,
            }
        }
        let (reqs, answers): (Vec<Request>, Vec<_>) =
            writes.into_iter().map(|w| (w.req, w.answer)).unzip();
        let acks = store.apply_batch(&reqs);
        for ack in acks.iter().flatten() {
            if let MapUpdateAck::Applied { version, tiles } = ack {
                if *version > noticed {
                    noticed = *version;
                    let _ = notices.send(MapNotice {
                        version: *version,
                        tiles: tiles.clone(),
                    });
                }
            }
        }
        for (answer, ack) in answers.into_iter().zip(acks) {
            let _ = answer.send(ack);
        }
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
    let (store, mut applied) = StoreWorker::start(&serve).await?;
    let summary = store.call(|s| s.summary()).await??;
    show(&summary, &m, &tel);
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
    // alive once it answers: fusion started after the token gets its map at the first query
    let _token = super::declare_alive(&session, &keys::fleet(), STAGE).await?;
    let mut changes = match serve.changes.mode {
        ChangeMode::Off => None,
        _ => Some(Changes::start(&serve.changes, &store).await?),
    };
    if let Some(c) = changes.as_mut() {
        // a server that stopped between storing a pass and applying what it supports (what it
        // applies is announced with every applied update, from `applied`)
        c.evaluate(&store, &m, &serve.limits).await?;
    }
    tracing::info!(
        "map server: {} planes at version {} from {:?}",
        summary.planes,
        summary.version,
        serve.store
    );
    // each update in a task of its own until answered: the writer takes all that wait at once
    let mut pending: JoinSet<(&'static str, anyhow::Result<()>)> = JoinSet::new();
    // when to show the summary of what was applied (a plane count reads the whole store)
    let mut show_due = None;
    loop {
        tokio::select! {
            q = queries.recv_async() => {
                let Ok(q) = q else { break };
                answer_query(&store, &tel, q).await?;
            }
            q = updates.recv_async(), if pending.len() < MAX_PENDING_UPDATES => {
                let Ok(q) = q else { break };
                let (store, tel, limits) = (store.clone(), tel.clone(), serve.limits);
                pending.spawn(async move {
                    let ack = take_update(&store, &tel, &limits, &q).await;
                    let sent = q.reply(q.key_expr().clone(), encode(&ack)).await;
                    (ack_label(&ack), sent.map_err(anyhow::Error::msg))
                });
            }
            Some(done) = pending.join_next(), if !pending.is_empty() => {
                answered(&m, done)?;
            }
            n = applied.recv() => {
                let n = n.ok_or_else(|| anyhow::anyhow!("the map store's writer ended"))?;
                publish(&notices, &tel, n, &mut applied).await?;
                show_due.get_or_insert_with(|| tokio::time::Instant::now() + SHOW_AFTER);
            }
            _ = tokio::time::sleep_until(show_due.unwrap_or_else(tokio::time::Instant::now)), if show_due.is_some() => {
                show_due = None;
                if let Ok(Ok(s)) = store.call(|s| s.summary()).await {
                    tracing::info!("map server: version {} ({} planes)", s.version, s.planes);
                    show(&s, &m, &tel);
                }
            }
            s = async { evidence.as_ref().expect("guarded").recv_async().await }, if evidence.is_some() => {
                let Ok(s) = s else { break };
                let sender = keys::evidence_sender(s.key_expr().as_str()).unwrap_or_default().to_string();
                let c = changes.as_mut().expect("evidence is heard only with changes on");
                if let Err(err) = c.take(&store, &tel, &m, &serve.limits, &sender, &s.payload().to_bytes()).await {
                    m.evidence.with_label_values(&["store_failed"]).inc();
                    tel.warn_limited(STAGE, "evidence_store", format!("map server: evidence not taken: {err:#}"));
                }
                if let Ok(Ok(s)) = store.call(|s| s.summary()).await {
                    show(&s, &m, &tel);
                }
            }
            _ = stop.changed() => if *stop.borrow() { break },
        }
    }
    // the updates taken are answered, and what they applied announced, before the stop
    while let Some(done) = pending.join_next().await {
        answered(&m, done)?;
    }
    if let Ok(n) = applied.try_recv() {
        publish(&notices, &tel, n, &mut applied).await?;
    }
    tel.set_health(STAGE, HealthStatus::Stopped, "");
    Ok(())
}

/// An update's task ended: counted by its answer (a reply the sender did not take is logged;
/// it sends again, under the same id).
fn answered(
    m: &MapMetrics,
    done: Result<(&'static str, anyhow::Result<()>), tokio::task::JoinError>,
) -> anyhow::Result<()> {
    let (label, sent) = done.context("a map update's task")?;
    m.updates.with_label_values(&[label]).inc();
    if let Err(err) = sent {
        tracing::warn!("map server: an update's answer was not sent: {err:#}");
    }
    Ok(())
}

/// The summary is shown this long after an update is applied, once for all applied meanwhile.
const SHOW_AFTER: std::time::Duration = std::time::Duration::from_secs(1);

/// Announce `first` and every other applied update's notice waiting (in the writer's order).
async fn publish(
    notices: &zenoh::pubsub::Publisher<'_>,
    tel: &Telemetry,
    first: MapNotice,
    more: &mut Notices,
) -> anyhow::Result<()> {
    let mut next = Some(first);
    while let Some(n) = next {
        notices
            .put(encode(&n))
            .await
            .map_err(|e| anyhow::anyhow!(e))?;
        tel.published(STAGE, "map_notice");
        next = more.try_recv().ok();
    }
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
    let res = store.apply(up, now_ns(), *limits).await;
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

/// The fleet's evidence, aggregated, and what becomes of its proposals. The aggregator's
/// state is the store's: every accepted pass is stored first (once, by its identity), then
/// taken back from the store in the store's order with the history's changes, so a restarted
/// server, or another replica over the same database, holds the same evidence.
struct Changes {
    cfg: ChangeServe,
    agg: crate::map::change::Aggregator,
    /// Proposal ids already applied, refused or queued (the aggregator proposes until settled;
    /// in mode `review`, those in the review file when the server started, too).
    done: std::collections::BTreeSet<String>,
    /// What the aggregator has taken from the store.
    caught_up: CaughtUp,
    /// When this server last pruned the stored passes (ns, its clock).
    pruned_ns: i64,
}

/// How far the aggregator has read the store.
#[derive(Debug, Clone, Copy, Default)]
struct CaughtUp {
    /// The newest stored pass taken.
    seq: u64,
    /// The pruning horizon those passes were read under.
    horizon: u64,
    /// The newest history version settled.
    version: u64,
}

/// Passes read from the store per job.
const PASS_PAGE: usize = 500;

/// How often a server prunes passes older than `[map_server] evidence_keep_s`.
const PRUNE_EVERY_NS: i64 = 3_600_000_000_000;

/// What became of one evidence message (the label of `lins_map_evidence_total`).
fn evidence_label(new: Option<u64>) -> &'static str {
    match new {
        Some(_) => "accepted",
        None => "duplicate",
    }
}

impl Changes {
    /// The aggregator as the store has it: its passes and history taken.
    async fn start(cfg: &ChangeServe, store: &StoreWorker) -> anyhow::Result<Changes> {
        let mut c = Changes {
            cfg: cfg.clone(),
            agg: crate::map::change::Aggregator::new(cfg.rule.clone()),
            done: queued_ids(cfg)?,
            caught_up: CaughtUp::default(),
            pruned_ns: i64::MIN,
        };
        c.catch_up(store).await?;
        tracing::info!(
            "map server: change detection holds {} stored passes (to #{}, history to version {})",
            c.agg.passes,
            c.caught_up.seq,
            c.caught_up.version
        );
        Ok(c)
    }

    /// One evidence payload from the vehicle its key names (`sender`, bound to the vehicle's
    /// certificate by the routers' access control): refused (counted by reason) or stored and
    /// aggregated; the acknowledgements of the proposals it led to (mode `apply`).
    async fn take(
        &mut self,
        store: &StoreWorker,
        tel: &Telemetry,
        m: &MapMetrics,
        limits: &Limits,
        sender: &str,
        bytes: &[u8],
    ) -> anyhow::Result<Vec<MapUpdateAck>> {
        let Some(msg) = self.admit(tel, m, sender, bytes) else {
            return Ok(Vec::new());
        };
        let pass = crate::store::Pass {
            id: crate::map::change::pass_id(&msg.vehicle, msg.pass, msg.map_version, &msg.evidence),
            vehicle: msg.vehicle,
            map_version: msg.map_version,
            time_ns: now_ns(),
            evidence: msg.evidence,
        };
        let new = store.call(move |s| s.add_pass(&pass)).await??;
        tel.received(STAGE, "map_evidence");
        m.evidence.with_label_values(&[evidence_label(new)]).inc();
        // a pass stored already (another replica heard it too) is no news to the store, but
        // may be to this server: it catches up and evaluates all the same
        self.evaluate(store, m, limits).await
    }

    /// The message if it is well formed and from the fleet vehicle whose key it came on;
    /// otherwise `None`, counted by reason.
    fn admit(
        &self,
        tel: &Telemetry,
        m: &MapMetrics,
        sender: &str,
        bytes: &[u8],
    ) -> Option<MapEvidenceMsg> {
        let msg = match decode::<MapEvidenceMsg>(bytes) {
            Ok(msg) => msg,
            Err(err) => {
                tel.rejected(STAGE, "map_evidence", &err);
                m.evidence.with_label_values(&[err.reason()]).inc();
                return None;
            }
        };
        let refuse = |reason: &str, text: String| {
            m.evidence.with_label_values(&[reason]).inc();
            tel.warn_limited(STAGE, reason, text);
            None
        };
        if msg.vehicle != sender {
            return refuse(
                "sender_mismatch",
                format!(
                    "map server: evidence naming '{}' on the key of '{sender}' refused",
                    msg.vehicle
                ),
            );
        }
        if !self.cfg.vehicles.contains(&msg.vehicle) {
            return refuse(
                "unknown_vehicle",
                format!(
                    "map server: evidence from unknown vehicle '{}' refused",
                    msg.vehicle
                ),
            );
        }
        Some(msg)
    }

    /// Catch up with the store, then apply or queue what the evidence supports; caught up
    /// again after applying (the history then holds what was applied: settled).
    async fn evaluate(
        &mut self,
        store: &StoreWorker,
        m: &MapMetrics,
        limits: &Limits,
    ) -> anyhow::Result<Vec<MapUpdateAck>> {
        self.catch_up(store).await?;
        let proposals = self.proposals(store).await?;
        let mut acks = Vec::new();
        for p in proposals {
            if let Some(ack) = self.settle(store, limits, p).await? {
                m.updates.with_label_values(&[ack_label(&ack)]).inc();
                acks.push(ack);
            }
        }
        if !acks.is_empty() {
            self.catch_up(store).await?;
        }
        Ok(acks)
    }

    /// Take the stored passes after the last one taken (all again, from a fresh state, if the
    /// store pruned passes since), then settle the history's changes after the last version
    /// settled; prune the store's old passes first when due.
    async fn catch_up(&mut self, store: &StoreWorker) -> anyhow::Result<()> {
        self.prune_if_due(store).await?;
        loop {
            let after = self.caught_up.seq;
            let page = store.call(move |s| s.passes(after, PASS_PAGE)).await??;
            if page.horizon != self.caught_up.horizon {
                self.agg.forget_passes();
                self.caught_up.horizon = page.horizon;
                self.caught_up.seq = page.horizon;
                continue;
            }
            let Some((last, _)) = page.passes.last() else {
                break;
            };
            self.caught_up.seq = *last;
            for (_, p) in &page.passes {
                self.agg.ingest(&p.vehicle, p.map_version, &p.evidence);
            }
        }
        let after = self.caught_up.version;
        for e in store.call(move |s| s.history(after)).await?? {
            self.settle_entry(&e);
        }
        Ok(())
    }

    /// Every plane an applied update changed makes older evidence of it stale.
    fn settle_entry(&mut self, e: &crate::store::HistoryEntry) {
        for c in &e.changes {
            let added = c.after.as_ref().filter(|_| c.before.is_none());
            self.agg.settle_change(c.id, e.version, added);
        }
        self.caught_up.version = self.caught_up.version.max(e.version);
    }

    /// Delete stored passes older than the keep time, at most once per [`PRUNE_EVERY_NS`].
    async fn prune_if_due(&mut self, store: &StoreWorker) -> anyhow::Result<()> {
        let now = now_ns();
        if now.saturating_sub(self.pruned_ns) < PRUNE_EVERY_NS {
            return Ok(());
        }
        self.pruned_ns = now;
        let before = now.saturating_sub(self.cfg.keep_ns);
        let horizon = store.call(move |s| s.prune_passes(before)).await??;
        tracing::debug!("map server: stored passes pruned up to #{horizon}");
        Ok(())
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

    /// Apply or queue one proposal, at the tile versions of the map this server has caught up
    /// with (a tile changed since by another replica: not now, the next evaluation decides);
    /// the store's answer when applied.
    async fn settle(
        &mut self,
        store: &StoreWorker,
        limits: &Limits,
        p: crate::map::change::Proposal,
    ) -> anyhow::Result<Option<MapUpdateAck>> {
        let (q, known) = (p.clone(), self.caught_up.version);
        let Some(update) = store
            .call(move |s| crate::store::proposal_if_unchanged_since(s, &q, known))
            .await??
        else {
            tracing::info!(
                "map server: change proposal {} waits: the map there changed since version {known}",
                p.update.id
            );
            return Ok(None);
        };
        self.done.insert(p.update.id.clone());
        if self.cfg.mode == ChangeMode::Review {
            // queued as a `map-update` file at today's tile versions: approved later, it
            // conflicts if the map there changed since (`lidar-ins map-review --apply`)
            let queued = crate::map::change::Proposal { update, ..p };
            queue_for_review(self.cfg.review_file.as_deref(), &queued)?;
            tracing::info!(
                "map server: change proposal {} queued for review",
                queued.update.id
            );
            return Ok(None);
        }
        let ack = store.apply(update, now_ns(), *limits).await??;
        tracing::info!("map server: change proposal {}: {ack:?}", p.update.id);
        Ok(Some(ack))
    }
}

/// The proposal ids already in the review file (mode `review`): a restarted server, taking
/// the stored passes again, does not queue them twice.
fn queued_ids(cfg: &ChangeServe) -> anyhow::Result<std::collections::BTreeSet<String>> {
    let Some(path) = cfg.review_file.as_deref() else {
        return Ok(Default::default());
    };
    if cfg.mode != ChangeMode::Review || !path.exists() {
        return Ok(Default::default());
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("review file {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(k, l)| {
            serde_json::from_str::<crate::map::change::Proposal>(l)
                .map(|p| p.update.id)
                .with_context(|| format!("review file {} line {}", path.display(), k + 1))
        })
        .collect()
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
