//! The ROS 2 bridge stage (`lidar-ins ros-bridge`): a node on the vehicle's ROS 2 graph over
//! rmw_zenoh (`ros::rmw_zenoh`; `schemas/ros.md`). The mapped sensor topics (IMU, LaserScan,
//! NavSatFix, wheel Odometry or TwistWithCovarianceStamped) in — CDR with rmw_zenoh's
//! attachment — the project's postcard messages out on `lins/<vehicle>/…`, as a vehicle source
//! publishes them (`service::source`); `/tf_static` in, for the wheel frame; and the
//! propagator's `NavMsg` in, `nav_msgs/Odometry`, `PoseWithCovarianceStamped`, `/tf` and
//! `/diagnostics` out. Liveliness tokens put the node and its topics in `ros2 node list` and
//! `ros2 topic list`. Postcard stays the internal wire; ROS 2 is an edge. Wiring only: every
//! conversion is `ros::live`'s.

use super::telemetry::{HealthStatus, RateLimit, Telemetry};
use super::{recv_msg, Ctx, ZenohContext, ZenohOpts};
use crate::conventions::{ns_to_s, s_to_ns, TimeNs, Vec3};
use crate::geo::Datum;
use crate::msg::{
    encode, keys, quat_from_wire, GnssMsg, ImuMsg, NavMsg, OdomMsg, ScanMsg, Validate,
};
use crate::ros::cdr;
use crate::ros::import::NoReturns;
use crate::ros::live::{
    self, Converted, Env, FrameCheck, Input, NavIn, OutFrames, Refusal, Sequences, StaticTree,
    Tolerance,
};
use crate::ros::rmw_zenoh::{self as rz, Attachment, EntityKind, MsgType, Node, Qos, TopicName};
use crate::ros::topics::{Role, RosConfig};
use anyhow::Context as _;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

pub const STAGE: &str = "ros-bridge";

/// The bridge's TOML file (`deploy/ros/bridge.toml`): the stage's session and metrics, and the
/// `[ros]` section.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BridgeFile {
    pub vehicle: String,
    pub zenoh: ZenohOpts,
    pub metrics: Option<String>,
    pub metrics_token_file: Option<PathBuf>,
    pub ros: RosSection,
}

impl Default for BridgeFile {
    fn default() -> Self {
        BridgeFile {
            vehicle: "car1".into(),
            zenoh: ZenohOpts::default(),
            metrics: None,
            metrics_token_file: None,
            ros: RosSection::default(),
        }
    }
}

/// `[ros]`: the ROS side of the bridge.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RosSection {
    /// The topic mapping (`schemas/ros.md`, as for bags), relative to this file.
    pub mapping: Option<PathBuf>,
    /// `ROS_DOMAIN_ID`.
    pub domain_id: u32,
    pub node: String,
    /// "" or `/ns`.
    pub namespace: String,
    pub enclave: String,
    /// Extractor shards of the vehicle: scan k of a sensor goes to shard k mod shards.
    pub shards: u32,
    /// The world frame of the outputs (ENU).
    pub map_frame: String,
    /// The body frame of the outputs: the IMU's frame in FLU.
    pub body_frame: String,
    pub odometry_topic: String,
    pub pose_topic: String,
    /// Publish the body's transform on `/tf`.
    pub tf: bool,
    /// `diagnostic_msgs/DiagnosticArray` topic; "" for none.
    pub diagnostics_topic: String,
    /// Navigation time between two diagnostics (s).
    pub diagnostics_period_s: f64,
    /// The extrinsics the vehicle's fusion is configured with, by sensor frame id: compared
    /// with what `/tf_static` says (a mismatch is counted, logged and named in `/health`).
    pub extrinsics: BTreeMap<String, FrameExtrinsics>,
    pub extrinsics_tolerance_m: f64,
    pub extrinsics_tolerance_deg: f64,
}

/// `[ros.extrinsics.<frame>]`: a sensor frame in I as a log header has it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameExtrinsics {
    /// The frame's origin in I (FRD, m).
    pub p_i_l: [f64; 3],
    /// `[x, y, z, w]`, the frame's axes in I.
    pub q_i_l: [f64; 4],
}

impl FrameExtrinsics {
    fn checked(&self, frame: &str) -> anyhow::Result<crate::fusion::Extrinsics> {
        let [x, y, z, w] = self.q_i_l;
        let q = nalgebra::Quaternion::new(w, x, y, z);
        let finite = self.q_i_l.iter().chain(&self.p_i_l).all(|v| v.is_finite());
        anyhow::ensure!(
            finite && (q.norm() - 1.0).abs() < 1e-6,
            "[ros.extrinsics.{frame}]: p_i_l must be finite and q_i_l a unit quaternion [x, y, z, w]"
        );
        Ok(crate::fusion::Extrinsics {
            q_i_l: crate::conventions::Quat::new_normalize(q),
            p_i_l: Vec3::from(self.p_i_l),
        })
    }
}

impl Default for RosSection {
    fn default() -> Self {
        RosSection {
            mapping: None,
            domain_id: 0,
            node: "lidar_ins".into(),
            namespace: String::new(),
            enclave: String::new(),
            shards: 1,
            map_frame: "map".into(),
            body_frame: "base_link".into(),
            odometry_topic: "/lidar_ins/odometry".into(),
            pose_topic: "/lidar_ins/pose".into(),
            tf: true,
            diagnostics_topic: "/diagnostics".into(),
            diagnostics_period_s: 1.0,
            extrinsics: BTreeMap::new(),
            extrinsics_tolerance_m: 0.01,
            extrinsics_tolerance_deg: 0.5,
        }
    }
}

/// The bridge as it runs: inputs resolved, names checked.
#[derive(Debug, Clone)]
pub struct BridgeOpts {
    pub inputs: Vec<Input>,
    pub datum: Option<Datum>,
    /// The mapping's `base_frame`: `/tf_static` is resolved through it.
    pub base_frame: String,
    pub domain_id: u32,
    pub node: String,
    pub namespace: String,
    pub enclave: String,
    pub shards: u32,
    pub frames: OutFrames,
    pub odometry: TopicName,
    pub pose: TopicName,
    pub tf: bool,
    pub diagnostics: Option<TopicName>,
    pub diagnostics_period_ns: TimeNs,
    /// Configured extrinsics in I by sensor frame, and how far `/tf_static` may differ.
    pub extrinsics: BTreeMap<String, crate::fusion::Extrinsics>,
    pub extrinsics_tolerance: Tolerance,
}

impl BridgeOpts {
    /// Resolve a `[ros]` section over its topic mapping.
    pub fn new(r: &RosSection, mapping: &RosConfig) -> anyhow::Result<BridgeOpts> {
        let (inputs, datum) = live::inputs(mapping)?;
        for i in inputs.iter().filter(|i| i.role == Role::Lidar) {
            keys::Name::new(&i.cfg.lidar_name())
                .with_context(|| format!("topic '{}': lidar name", i.cfg.topic))?;
        }
        anyhow::ensure!(r.shards >= 1, "[ros] shards must be at least 1");
        let period = r.diagnostics_period_s;
        anyhow::ensure!(
            period > 0.0 && period.is_finite(),
            "[ros] diagnostics_period_s must be > 0, got {period}"
        );
        let (tol_m, tol_deg) = (r.extrinsics_tolerance_m, r.extrinsics_tolerance_deg);
        anyhow::ensure!(
            tol_m > 0.0 && tol_m.is_finite() && tol_deg > 0.0 && tol_deg.is_finite(),
            "[ros] extrinsics_tolerance_m and extrinsics_tolerance_deg must be > 0, got {tol_m}, {tol_deg}"
        );
        let extrinsics = r
            .extrinsics
            .iter()
            .map(|(f, e)| Ok((f.clone(), e.checked(f)?)))
            .collect::<anyhow::Result<_>>()?;
        let topic = |s: &str, key: &str| TopicName::new(s).with_context(|| format!("[ros] {key}"));
        let opts = BridgeOpts {
            inputs,
            datum,
            base_frame: mapping.base_frame.clone(),
            domain_id: r.domain_id,
            node: r.node.clone(),
            namespace: r.namespace.clone(),
            enclave: r.enclave.clone(),
            shards: r.shards,
            frames: OutFrames {
                map: r.map_frame.clone(),
                body: r.body_frame.clone(),
            },
            odometry: topic(&r.odometry_topic, "odometry_topic")?,
            pose: topic(&r.pose_topic, "pose_topic")?,
            tf: r.tf,
            diagnostics: match r.diagnostics_topic.as_str() {
                "" => None,
                s => Some(topic(s, "diagnostics_topic")?),
            },
            diagnostics_period_ns: s_to_ns(period),
            extrinsics,
            extrinsics_tolerance: Tolerance {
                p_m: tol_m,
                theta_rad: tol_deg.to_radians(),
            },
        };
        opts.node_of("check").validate()?;
        Ok(opts)
    }

    /// The graph node in session `session_id`.
    fn node_of(&self, session_id: &str) -> Node {
        Node {
            domain_id: self.domain_id,
            session_id: session_id.to_string(),
            node_id: 0,
            enclave: self.enclave.clone(),
            namespace: self.namespace.clone(),
            name: self.node.clone(),
        }
    }
}

/// Load the bridge's file and its mapping; the stage's session settings for `with_stage`.
pub fn load(path: &Path) -> anyhow::Result<(BridgeFile, BridgeOpts)> {
    let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
    let file: BridgeFile = toml::from_str(&text).with_context(|| path.display().to_string())?;
    let mapping = file.ros.mapping.as_ref().with_context(|| {
        format!(
            "{}: [ros] mapping (the topic mapping file) is required",
            path.display()
        )
    })?;
    let mapping = path.parent().unwrap_or(Path::new(".")).join(mapping);
    let cfg = RosConfig::load(&mapping)?;
    let opts = BridgeOpts::new(&file.ros, &cfg).with_context(|| mapping.display().to_string())?;
    Ok((file, opts))
}

/// What the bridge did, by topic (the metrics carry the same counts).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BridgeCounts {
    /// Samples converted and published, by ROS topic.
    pub bridged: BTreeMap<String, u64>,
    /// Samples refused, by ROS topic and reason.
    pub refused: BTreeMap<(String, Refusal), u64>,
    /// Sequence numbers skipped by the publishers of a topic.
    pub sequence_gaps: BTreeMap<String, u64>,
    /// Navigation states in, and ROS messages out by ROS topic.
    pub nav: u64,
    pub published: BTreeMap<String, u64>,
    /// The configured frames against the latest `/tf_static`, and how many `/tf_static`
    /// samples disagreed with each.
    pub extrinsics: BTreeMap<String, FrameCheck>,
    pub extrinsics_mismatches: BTreeMap<String, u64>,
}

/// One ROS output: its Zenoh publisher and the attachment it puts on every sample.
struct RosOut {
    topic: TopicName,
    publisher: zenoh::pubsub::Publisher<'static>,
    seq: AtomicI64,
    gid: [u8; rz::GID_LEN],
}

impl RosOut {
    fn put(&self, payload: Vec<u8>, counts: &Mutex<BridgeCounts>, tel: &Telemetry) {
        let attachment = Attachment {
            sequence_number: self.seq.fetch_add(1, Ordering::Relaxed) + 1,
            source_timestamp_ns: now_ns(),
            gid: self.gid,
        };
        let sent = self
            .publisher
            .put(payload)
            .attachment(attachment.encode().to_vec())
            .wait();
        match sent {
            Ok(()) => {
                tel.published(STAGE, self.topic.as_str());
                let mut c = counts.lock().expect("bridge counts");
                *c.published.entry(self.topic.to_string()).or_default() += 1;
            }
            Err(e) => tracing::warn!("{STAGE}: {} not sent: {e}", self.topic),
        }
    }
}

/// rmw_zenoh's source timestamp: the publisher's wall clock (ns since the UNIX epoch).
fn now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// The metrics the telemetry's I/O counters do not have.
struct BridgeMetrics {
    gaps: prometheus::IntCounterVec,
    extrinsics_mismatch: prometheus::IntCounterVec,
}

impl BridgeMetrics {
    fn register(tel: &Telemetry) -> anyhow::Result<BridgeMetrics> {
        let counter = |name: &str, help: &str, label: &str| {
            let c = prometheus::IntCounterVec::new(prometheus::Opts::new(name, help), &[label])?;
            tel.registry.register(Box::new(c.clone()))?;
            anyhow::Ok(c)
        };
        Ok(BridgeMetrics {
            gaps: counter(
                "lins_ros_bridge_sequence_gaps_total",
                "rmw_zenoh sequence numbers skipped by a topic's publishers (samples lost)",
                "topic",
            )?,
            extrinsics_mismatch: counter(
                "lins_ros_bridge_extrinsics_mismatch_total",
                "/tf_static samples whose extrinsics of a configured sensor frame disagree",
                "frame",
            )?,
        })
    }
}

/// What every callback shares.
struct Shared {
    tel: Telemetry,
    metrics: BridgeMetrics,
    counts: Mutex<BridgeCounts>,
    refusals: RateLimit,
    opts: BridgeOpts,
    /// `/tf_static` as learned so far.
    tree: Mutex<StaticTree>,
    /// A wheel sample's frame was missing: ask the `/tf_static` publishers' caches again.
    want_static_tf: AtomicBool,
    /// GNSS fixes published: every GNSS topic goes to the one `lins/<vehicle>/gnss`, whose
    /// `seq` must be consecutive for fusion to count the fixes lost on the way.
    gnss_fixes: AtomicU64,
}

impl Shared {
    fn refuse(&self, topic: &str, why: Refusal, detail: &str) {
        self.tel
            .io
            .rejected
            .with_label_values(&[STAGE, topic, why.label()])
            .inc();
        let mut c = self.counts.lock().expect("bridge counts");
        *c.refused.entry((topic.to_string(), why)).or_default() += 1;
        drop(c);
        if let Some(held) = self.refusals.admit(STAGE, topic) {
            tracing::warn!(
                "{STAGE}: refused a sample on {topic}: {} {detail} ({held} more refused on it in the last interval)",
                why.label()
            );
        }
    }
}

/// The project's publisher(s) of one input: IMU, GNSS, wheel speed, a LIDAR's shards; or
/// none (`/tf_static` feeds the bridge's own tree).
enum LinsOut {
    Imu(zenoh::pubsub::Publisher<'static>),
    Gnss(zenoh::pubsub::Publisher<'static>),
    Odom(zenoh::pubsub::Publisher<'static>),
    Scan(Vec<zenoh::pubsub::Publisher<'static>>),
    StaticTf,
}

/// Per input topic: its route, its publishers' sequence numbers, its scan count.
struct InputState {
    input: Input,
    out: LinsOut,
    sequences: Sequences,
    scans: u64,
    no_returns: NoReturns,
}

/// Run the bridge until `ctx.stop`; the counts of what it did.
pub async fn run(ctx: Ctx, opts: BridgeOpts) -> anyhow::Result<BridgeCounts> {
    let Ctx {
        session,
        vehicle,
        telemetry: tel,
        mut stop,
    } = ctx;
    tel.set_health(STAGE, HealthStatus::Starting, "declaring topics");
    let _alive = super::declare_alive(&session, &vehicle, STAGE).await?;
    let shared = Arc::new(Shared {
        metrics: BridgeMetrics::register(&tel)?,
        tel: tel.clone(),
        counts: Mutex::new(BridgeCounts::default()),
        refusals: RateLimit::new(std::time::Duration::from_secs(5)),
        opts: opts.clone(),
        tree: Mutex::new(StaticTree::new(&opts.base_frame, &opts.frames.body)),
        want_static_tf: AtomicBool::new(true),
        gnss_fixes: AtomicU64::new(0),
    });
    let node = opts.node_of(&session.zid().to_string());
    let mut graph = Graph::new(&session, node.clone());
    let (mut subs, mut static_tf) = (Vec::new(), Vec::new());
    for input in &opts.inputs {
        let out = lins_publishers(&session, &vehicle, input, opts.shards).await?;
        let (sub, state) = subscribe_input(&session, &shared, input.clone(), out).await?;
        if input.role == Role::StaticTf {
            static_tf.push(state);
        }
        subs.push(sub);
        graph.entity(EntityKind::Subscription, &input.topic, &input.ty);
    }
    let outs = ros_outputs(&session, &opts, &mut graph).await?;
    let _nav = subscribe_nav(&session, &vehicle, &shared, outs).await?;
    let _tokens = graph.declare().await?;
    on_static_tf(&shared);
    let mut tick = tokio::time::interval(std::time::Duration::from_secs(1));
    while !*stop.borrow() {
        tokio::select! {
            changed = stop.changed() => if changed.is_err() { break },
            _ = tick.tick() => {
                if shared.want_static_tf.swap(false, Ordering::Relaxed) {
                    query_static_tf(&session, &shared, &static_tf).await;
                }
            }
        }
    }
    tel.set_health(STAGE, HealthStatus::Stopped, "stopped");
    drop(subs);
    let counts = shared.counts.lock().expect("bridge counts").clone();
    Ok(counts)
}

/// The node's graph entities, declared as liveliness tokens once every subscriber and
/// publisher exists (a ROS tool that sees a topic can then use it).
struct Graph<'a> {
    session: &'a zenoh::Session,
    node: Node,
    keys: Vec<String>,
}

impl<'a> Graph<'a> {
    fn new(session: &'a zenoh::Session, node: Node) -> Graph<'a> {
        let keys = vec![node.token()];
        Graph {
            session,
            node,
            keys,
        }
    }

    /// Add an entity; its id (rmw_zenoh numbers a node's entities after the node's own).
    fn entity(&mut self, kind: EntityKind, topic: &TopicName, ty: &MsgType) -> u32 {
        let id = self.keys.len() as u32;
        let qos = Qos { depth: 10 };
        self.keys
            .push(self.node.entity_token(id, kind, topic, ty, &qos));
        id
    }

    async fn declare(self) -> anyhow::Result<Vec<zenoh::liveliness::LivelinessToken>> {
        let mut tokens = Vec::new();
        for k in self.keys {
            let t = self
                .session
                .liveliness()
                .declare_token(k.clone())
                .await
                .zenoh_context(|| format!("liveliness token {k}"))?;
            tokens.push(t);
        }
        Ok(tokens)
    }
}

async fn publisher(
    session: &zenoh::Session,
    key: String,
) -> anyhow::Result<zenoh::pubsub::Publisher<'static>> {
    session
        .declare_publisher(key.clone())
        .congestion_control(CongestionControl::Block)
        .await
        .zenoh_context(|| format!("publisher {key}"))
}

async fn lins_publishers(
    session: &zenoh::Session,
    vehicle: &keys::Name,
    input: &Input,
    shards: u32,
) -> anyhow::Result<LinsOut> {
    Ok(match input.role {
        Role::Imu => LinsOut::Imu(publisher(session, keys::imu(vehicle)).await?),
        Role::Gnss => LinsOut::Gnss(publisher(session, keys::gnss(vehicle)).await?),
        Role::WheelOdometry | Role::WheelSpeed => {
            LinsOut::Odom(publisher(session, keys::odom(vehicle)).await?)
        }
        Role::StaticTf => LinsOut::StaticTf,
        Role::Truth | Role::Ignore => anyhow::bail!("topic '{}' is not bridged", input.topic),
        Role::Lidar => {
            let name = keys::Name::new(&input.cfg.lidar_name()).map_err(anyhow::Error::msg)?;
            let mut v = Vec::new();
            for shard in 0..shards {
                v.push(publisher(session, keys::scan(vehicle, &name, shard)).await?);
            }
            LinsOut::Scan(v)
        }
    })
}

type SharedInput = Arc<Mutex<InputState>>;

/// Subscribe to one input topic under any type and hash (a wrong one is counted, not missed).
async fn subscribe_input(
    session: &zenoh::Session,
    shared: &Arc<Shared>,
    input: Input,
    out: LinsOut,
) -> anyhow::Result<(zenoh::pubsub::Subscriber<()>, SharedInput)> {
    let key = rz::topic_key_any_type(shared.opts.domain_id, &input.topic);
    let state = Arc::new(Mutex::new(InputState {
        input,
        out,
        sequences: Sequences::default(),
        scans: 0,
        no_returns: NoReturns::default(),
    }));
    let (sh, st) = (shared.clone(), state.clone());
    let sub = session
        .declare_subscriber(key.clone())
        .callback(move |s| on_input(&sh, &mut st.lock().expect("input state"), &s))
        .await
        .zenoh_context(|| format!("subscriber {key}"))?;
    Ok((sub, state))
}

/// rmw_zenoh's `TRANSIENT_LOCAL` for a late joiner (design.md: a querying subscriber, answered
/// by each publisher's publication cache): ask for what the `/tf_static` publishers hold; the
/// replies go where the topic's samples go.
async fn query_static_tf(session: &zenoh::Session, shared: &Arc<Shared>, inputs: &[SharedInput]) {
    for state in inputs {
        let topic = state.lock().expect("input state").input.topic.clone();
        let key = rz::topic_key_any_type(shared.opts.domain_id, &topic);
        let (sh, st) = (shared.clone(), state.clone());
        let sent = session
            .get(key.clone())
            .callback(move |reply| {
                if let Ok(s) = reply.result() {
                    on_input(&sh, &mut st.lock().expect("input state"), s);
                }
            })
            .await;
        if let Err(e) = sent {
            tracing::warn!("{STAGE}: query {key}: {e}");
        }
    }
}

/// One sample of an input topic: convert, validate, publish on `lins/<vehicle>/…`.
fn on_input(sh: &Shared, st: &mut InputState, s: &zenoh::sample::Sample) {
    let started = std::time::Instant::now();
    let topic = st.input.topic.to_string();
    let payload = s.payload().to_bytes();
    let attachment = s.attachment().map(|a| a.to_bytes());
    let tree = sh.tree.lock().expect("static tf");
    let env = Env {
        domain_id: sh.opts.domain_id,
        datum: sh.opts.datum.as_ref(),
        tree: &tree,
    };
    let converted = live::convert(
        &st.input,
        &env,
        s.key_expr().as_str(),
        &payload,
        attachment.as_deref(),
        &mut st.no_returns,
    );
    drop(tree);
    let (att, c) = match converted {
        Ok(x) => x,
        Err(why) => {
            if why == Refusal::MissingFrame {
                sh.want_static_tf.store(true, Ordering::Relaxed);
            }
            return sh.refuse(&topic, why, s.key_expr().as_str());
        }
    };
    let gaps = st.sequences.observe(&att);
    if gaps > 0 {
        sh.metrics.gaps.with_label_values(&[&topic]).inc_by(gaps);
        let mut cnt = sh.counts.lock().expect("bridge counts");
        *cnt.sequence_gaps.entry(topic.clone()).or_default() += gaps;
    }
    if let Err(why) = publish_lins(sh, st, c) {
        return sh.refuse(&topic, Refusal::Invalid, why);
    }
    sh.tel.received(STAGE, &topic);
    *sh.counts
        .lock()
        .expect("bridge counts")
        .bridged
        .entry(topic)
        .or_default() += 1;
    sh.tel
        .io
        .processing
        .with_label_values(&[STAGE])
        .observe(started.elapsed().as_secs_f64());
}

/// The converted sample as the project's message, validated as a receiver would (`/tf_static`:
/// into the tree).
fn publish_lins(sh: &Shared, st: &mut InputState, c: Converted) -> Result<(), &'static str> {
    let (bytes, publisher) = match (c, &st.out) {
        (Converted::Imu(s), LinsOut::Imu(p)) => {
            let m = ImuMsg::from(&s);
            m.validate()?;
            (encode(&m), p)
        }
        (Converted::Gnss(g), LinsOut::Gnss(p)) => {
            let mut m = GnssMsg::from_fix(&g, 0);
            m.validate()?;
            m.seq = sh.gnss_fixes.fetch_add(1, Ordering::Relaxed) + 1;
            (encode(&m), p)
        }
        (Converted::Wheel(w), LinsOut::Odom(p)) => {
            let m = OdomMsg::from(&w);
            m.validate()?;
            (encode(&m), p)
        }
        (Converted::StaticTf(ts), LinsOut::StaticTf) => {
            sh.tree.lock().expect("static tf").add(&ts);
            on_static_tf(sh);
            return Ok(());
        }
        (Converted::Scan(scan), LinsOut::Scan(shards)) => {
            let m = ScanMsg::from_scan(&scan, st.scans + 1);
            m.validate()?;
            st.scans += 1;
            let shard = (m.seq % shards.len() as u64) as usize;
            (encode(&m), &shards[shard])
        }
        _ => return Err("a sample of another role"),
    };
    publisher.put(bytes).wait().map_err(|e| {
        tracing::warn!("{STAGE}: not sent: {e}");
        "not sent"
    })
}

/// `/tf_static` changed (or the bridge started): the configured frames against it — each
/// disagreement counted and logged (rate-limited), missing and disagreeing frames in `/health`.
fn on_static_tf(sh: &Shared) {
    let checks = live::check_extrinsics(
        &sh.tree.lock().expect("static tf"),
        &sh.opts.extrinsics,
        &sh.opts.extrinsics_tolerance,
    );
    for (frame, check) in &checks {
        if let FrameCheck::Learned {
            learned,
            dp_m,
            dtheta_rad,
            agrees: false,
        } = check
        {
            sh.metrics
                .extrinsics_mismatch
                .with_label_values(&[frame])
                .inc();
            let mut c = sh.counts.lock().expect("bridge counts");
            *c.extrinsics_mismatches.entry(frame.clone()).or_default() += 1;
            let line = format!(
                "{STAGE}: /tf_static puts {frame} {dp_m:.3} m and {:.2}° from its configured extrinsics (learned p_i_l {:?})",
                dtheta_rad.to_degrees(),
                learned.p_i_l.as_slice()
            );
            sh.tel.warn_limited(STAGE, frame, line);
        }
    }
    report_health(sh, &checks);
    sh.counts.lock().expect("bridge counts").extrinsics = checks;
}

/// `ok` naming the frames `/tf_static` lacks so far; `degraded` when one disagrees.
fn report_health(sh: &Shared, checks: &BTreeMap<String, FrameCheck>) {
    let base = format!(
        "node {} bridging {} topics",
        sh.opts.node,
        sh.opts.inputs.len()
    );
    let disagrees = checks
        .values()
        .any(|c| matches!(c, FrameCheck::Learned { agrees: false, .. }));
    let status = if disagrees {
        HealthStatus::Degraded
    } else {
        HealthStatus::Ok
    };
    match live::extrinsics_detail(checks) {
        None => sh.tel.set_health(STAGE, status, base),
        Some(d) => sh.tel.set_health(STAGE, status, format!("{base}; {d}")),
    }
}

/// The ROS outputs of the navigation state.
struct NavOuts {
    odometry: RosOut,
    pose: RosOut,
    tf: Option<RosOut>,
    diagnostics: Option<RosOut>,
    /// Navigation time of the last diagnostics sent.
    last_diag: Mutex<Option<TimeNs>>,
}

async fn ros_outputs(
    session: &zenoh::Session,
    opts: &BridgeOpts,
    graph: &mut Graph<'_>,
) -> anyhow::Result<NavOuts> {
    let tf_topic = TopicName::new("/tf")?;
    let odometry = ros_out(session, opts, graph, &opts.odometry, &rz::ODOMETRY).await?;
    let pose = ros_out(
        session,
        opts,
        graph,
        &opts.pose,
        &rz::POSE_WITH_COVARIANCE_STAMPED,
    )
    .await?;
    let tf = if opts.tf {
        Some(ros_out(session, opts, graph, &tf_topic, &rz::TF_MESSAGE).await?)
    } else {
        None
    };
    let diagnostics = match &opts.diagnostics {
        Some(t) => Some(ros_out(session, opts, graph, t, &rz::DIAGNOSTIC_ARRAY).await?),
        None => None,
    };
    Ok(NavOuts {
        odometry,
        pose,
        tf,
        diagnostics,
        last_diag: Mutex::new(None),
    })
}

async fn ros_out(
    session: &zenoh::Session,
    opts: &BridgeOpts,
    graph: &mut Graph<'_>,
    topic: &TopicName,
    ty: &MsgType,
) -> anyhow::Result<RosOut> {
    let key = rz::topic_key(opts.domain_id, topic, ty);
    let id = graph.entity(EntityKind::Publisher, topic, ty);
    Ok(RosOut {
        topic: topic.clone(),
        publisher: publisher(session, key).await?,
        seq: AtomicI64::new(0),
        gid: rz::gid(&session.zid().to_string(), id),
    })
}

async fn subscribe_nav(
    session: &zenoh::Session,
    vehicle: &keys::Name,
    shared: &Arc<Shared>,
    outs: NavOuts,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let key = keys::nav(vehicle);
    let sh = shared.clone();
    session
        .declare_subscriber(key.clone())
        .callback(move |s| {
            if let Some(m) = recv_msg::<NavMsg>(&sh.tel, STAGE, "nav", &s) {
                on_nav(&sh, &outs, &m);
            }
        })
        .await
        .zenoh_context(|| format!("subscriber {key}"))
}

/// One navigation state → Odometry, pose, `/tf`, and diagnostics once per period.
fn on_nav(sh: &Shared, outs: &NavOuts, m: &NavMsg) {
    let n = NavIn {
        t_ns: m.t_ns,
        p_g_i: Vec3::from(m.p_g_i),
        v_g_i: Vec3::from(m.v_g_i),
        q_g_i: quat_from_wire(&m.q_g_i),
        sigma_p: Vec3::from(m.sigma_p),
        sigma_v: Vec3::from(m.sigma_v),
        sigma_att: Vec3::from(m.sigma_att),
    };
    let o = match live::nav_outputs(&n, &sh.opts.frames) {
        Ok(o) => o,
        Err(e) => {
            let err = crate::msg::DecodeError::Invalid("time outside builtin_interfaces/Time");
            tracing::debug!("{STAGE}: {e}");
            return sh.tel.rejected(STAGE, "nav", &err);
        }
    };
    sh.counts.lock().expect("bridge counts").nav += 1;
    let (counts, tel, frames) = (&sh.counts, &sh.tel, &sh.opts.frames);
    outs.odometry
        .put(cdr::encode_odometry(&o.odometry), counts, tel);
    let pose = cdr::encode_pose_with_covariance_stamped(&o.odometry.stamp, &frames.map, &o.pose);
    outs.pose.put(pose, counts, tel);
    if let Some(tf) = &outs.tf {
        tf.put(cdr::encode_tf_message(&[o.transform]), counts, tel);
    }
    if let Some(d) = &outs.diagnostics {
        if diagnostics_due(outs, m.t_ns, sh.opts.diagnostics_period_ns) {
            let status = live::nav_diagnostic(
                &format!("{}: navigation", sh.opts.node),
                m.integrity.into(),
                m.status == crate::msg::NavStatus::DeadReckoning,
                &n.sigma_p,
                ns_to_s(m.t_ns - m.base_t_ns),
            );
            let bytes = cdr::encode_diagnostic_array(&o.odometry.stamp, "", &[status]);
            d.put(bytes, counts, tel);
        }
    }
}

/// Whether a period of navigation time has passed since the last diagnostics (or none yet, or
/// time went back: a restarted source).
fn diagnostics_due(outs: &NavOuts, t_ns: TimeNs, period_ns: TimeNs) -> bool {
    let mut last = outs.last_diag.lock().expect("diagnostics time");
    let due = last.is_none_or(|l| t_ns >= l.saturating_add(period_ns) || t_ns < l);
    if due {
        *last = Some(t_ns);
    }
    due
}
