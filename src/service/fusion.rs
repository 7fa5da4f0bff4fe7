//! Fusion stage: IMU, GNSS and lines in; the navigator on a delayed horizon (see
//! `fusion::sequencer`: inputs that arrive late but inside the window are put in time order
//! before the navigator sees them, no rollback needed — the calls `replay` makes offline);
//! snapshots (`FusionStateMsg`, with the integrity status) and progress out. The navigator
//! starts from the vehicle description's initial state or, without one (or with `self_init`),
//! aligns itself from the data; before it has a state nothing is published. The map comes from
//! the map server (refreshed as the vehicle moves and on every fleet update) or from the
//! vehicle description.

use super::gaps::StepGaps;
use super::map_client::{fetch_map, MapSource};
use super::telemetry::FusionMetrics;
use super::telemetry::HealthStatus;
use super::ZenohContext;
use super::{recv_msg, Ctx, Sub};
use crate::conventions::TimeNs;
use crate::fusion::engine::Output;
use crate::fusion::integrity::NavStatus;
use crate::fusion::navigator::{NavEvent, NavigatorConfig};
use crate::fusion::sequencer::{Input, Sequenced};
use crate::fusion::watermark::ScanWatermark;
use crate::log::Header;
use crate::map::region::{CachedRegion, MapVerdict, ShrinkGuard};
use crate::msg::{
    encode, keys, ControlMsg, FusionStateMsg, GnssMsg, ImuMsg, Integrity, LinesMsg, MapNotice,
    MapReply, OdomMsg, ProgressMsg, ResumeMsg,
};
use crate::replay::Aiding;
use std::time::Duration;
use zenoh::qos::CongestionControl;

pub const STAGE: &str = "fusion";

/// Fusion's parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct FusionOpts {
    /// How late a measurement may arrive (ns of sensor time behind the newest IMU sample).
    pub window_ns: TimeNs,
    /// Snapshot period on the IMU grid (ns).
    pub snapshot_every_ns: TimeNs,
    pub map: MapSource,
    /// Ask the propagator for its state first (a restarted fusion), before starting from the
    /// vehicle description's initial state.
    pub resume: bool,
    /// The aids applied (the same set as `replay --aiding`); inputs of the others are counted
    /// and acknowledged but not applied.
    pub aiding: Aiding,
    /// Align from the data even when the vehicle description has an initial state.
    pub self_init: bool,
    /// Alignment, map search, integrity monitor and re-initialization on `lost`.
    pub navigator: NavigatorConfig,
    /// Publish map evidence (`fusion::change`) on `lins/fleet/map/evidence`: at the end of a
    /// log, and every this many ns of sensor time when > 0; None: off.
    pub evidence_every_ns: Option<TimeNs>,
}

#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct FusionCounts {
    pub imu: u64,
    pub gnss: u64,
    pub odom: u64,
    pub lines: u64,
    pub rejected: u64,
    pub unknown_sensor: u64,
    pub snapshots: u64,
    pub map_version: u64,
    pub resumed: bool,
    /// Resumptions from the propagator's state past an IMU gap.
    pub resumed_after_gap: u64,
    /// IMU and wheel-speed samples and GNSS fixes that never arrived (`service::gaps`).
    pub imu_missing: u64,
    pub odom_missing: u64,
    pub gnss_missing: u64,
    pub engine: crate::fusion::engine::EngineCounts,
}

/// Fusion's publishers.
struct Outputs {
    state: zenoh::pubsub::Publisher<'static>,
    progress: zenoh::pubsub::Publisher<'static>,
    /// One per LIDAR of the header, in its order.
    reports: Vec<zenoh::pubsub::Publisher<'static>>,
}

async fn declare_outputs(
    session: &zenoh::Session,
    vehicle: &keys::Name,
    header: &Header,
) -> anyhow::Result<Outputs> {
    let publisher = |key: String, cc: CongestionControl| async move {
        session
            .declare_publisher(key.clone())
            .congestion_control(cc)
            .await
            .zenoh_context(|| format!("declare publisher {key}"))
    };
    let mut reports = Vec::new();
    for l in &header.lidars {
        let n = keys::Name::new(&l.name)
            .map_err(|e| anyhow::anyhow!("lidar name '{}': {e}", l.name))?;
        reports.push(publisher(keys::lidar_report(vehicle, &n), CongestionControl::Drop).await?);
    }
    Ok(Outputs {
        state: publisher(keys::fusion_state(vehicle), CongestionControl::Block).await?,
        progress: publisher(keys::fusion_progress(vehicle), CongestionControl::Block).await?,
        reports,
    })
}

/// Fusion's subscriptions.
struct Inputs {
    imu: Sub,
    gnss: Sub,
    odom: Sub,
    lines: Sub,
    control: Sub,
    notices: Sub,
    /// Liveliness of the fleet's stages: a map server that (re)appears — after a partition,
    /// whose notices are lost with the link, or a restart — gets the region fetched again.
    fleet_stages: Sub,
}

impl Inputs {
    async fn declare(session: &zenoh::Session, vehicle: &keys::Name) -> anyhow::Result<Inputs> {
        Ok(Inputs {
            imu: super::subscribe(session, keys::imu(vehicle)).await?,
            gnss: super::subscribe(session, keys::gnss(vehicle)).await?,
            odom: super::subscribe(session, keys::odom(vehicle)).await?,
            lines: super::subscribe(session, keys::lines_all(vehicle)).await?,
            control: super::subscribe(session, keys::control(vehicle)).await?,
            notices: super::subscribe(session, keys::map_notices()).await?,
            fleet_stages: session
                .liveliness()
                .declare_subscriber(keys::health_all(&keys::fleet()))
                .with(zenoh::handlers::FifoChannel::new(64))
                .await
                .zenoh_context(|| "subscribe to the fleet's liveliness")?,
        })
    }

    fn measurements_queued(&self) -> bool {
        !(self.imu.is_empty()
            && self.gnss.is_empty()
            && self.odom.is_empty()
            && self.lines.is_empty())
    }
}

/// One thing that happened to fusion.
enum Event {
    Sample(&'static str, zenoh::sample::Sample),
    /// A background map fetch answered (or failed).
    Map(anyhow::Result<MapReply>),
    Stop,
    Nothing,
}

async fn next_event(
    inp: &Inputs,
    map_rx: &mut tokio::sync::mpsc::Receiver<anyhow::Result<MapReply>>,
    stop: &mut tokio::sync::watch::Receiver<bool>,
) -> Event {
    let sample = |name, s: Result<zenoh::sample::Sample, _>| match s {
        Ok(s) => Event::Sample(name, s),
        Err(_) => Event::Stop,
    };
    // biased: inputs before control, so an end-of-log never overtakes queued samples
    tokio::select! {
        biased;
        s = inp.imu.recv_async() => sample("imu", s),
        s = inp.gnss.recv_async() => sample("gnss", s),
        s = inp.odom.recv_async() => sample("odom", s),
        s = inp.lines.recv_async() => sample("lines", s),
        s = inp.notices.recv_async() => sample("map_notices", s),
        s = inp.fleet_stages.recv_async() => sample("fleet_stages", s),
        r = map_rx.recv() => r.map_or(Event::Stop, Event::Map),
        s = inp.control.recv_async() => sample("control", s),
        r = stop.changed() => if r.is_err() || *stop.borrow() { Event::Stop } else { Event::Nothing },
    }
}

/// The running stage: engine, map region, progress and counts.
struct Fusion {
    session: zenoh::Session,
    vehicle: keys::Name,
    tel: super::telemetry::Telemetry,
    m: FusionMetrics,
    opts: FusionOpts,
    seq: Sequenced,
    /// The integrity status as of the last snapshot published (and of the events consumed).
    status: NavStatus,
    region: Option<CachedRegion>,
    /// Holds a reply that would empty or shrink the map until confirmed.
    guard: ShrinkGuard,
    map_tx: tokio::sync::mpsc::Sender<anyhow::Result<MapReply>>,
    names: Vec<String>,
    watermark: ScanWatermark,
    progress: ProgressMsg,
    counts: FusionCounts,
    imu_gaps: StepGaps,
    odom_gaps: StepGaps,
    /// By the fixes' `seq` (step 1), not their stamps, which pause in an outage.
    gnss_gaps: StepGaps,
    outs: Vec<Output>,
    evidence: Option<Evidence>,
    /// When the propagator was last asked for a state to cross an IMU gap (at most once a
    /// second: the query waits up to a second for an answer).
    gap_asked: Option<std::time::Instant>,
}

/// The pass under way's map evidence.
struct Evidence {
    collector: crate::fusion::change::EvidenceCollector,
    pass: u64,
    next_ns: TimeNs,
}

/// Run fusion for the vehicle described by `header` until `stop` turns true or, after an
/// end-of-log, everything is processed.
pub async fn run(ctx: Ctx, header: Header, opts: FusionOpts) -> anyhow::Result<FusionCounts> {
    let Ctx {
        session,
        vehicle,
        telemetry: tel,
        mut stop,
    } = ctx;
    tel.set_health(STAGE, HealthStatus::Starting, "");
    let inp = Inputs::declare(&session, &vehicle).await?;
    let out = declare_outputs(&session, &vehicle, &header).await?;
    // alive once it hears every input: a source waiting for the token loses nothing
    let _token = super::declare_alive(&session, &vehicle, STAGE).await?;
    let (map_tx, mut map_rx) = tokio::sync::mpsc::channel(4);
    let mut f = Fusion::new(&session, &vehicle, &tel, &header, opts, map_tx);
    f.resume_if_asked().await;
    if !f.load_map(&mut stop).await {
        return Ok(f.counts);
    }
    loop {
        let ev = next_event(&inp, &mut map_rx, &mut stop).await;
        // the histogram times the work an input causes, not the wait for it nor the
        // publishing (which may wait on the network)
        let started = std::time::Instant::now();
        let report = match ev {
            Event::Stop => break,
            Event::Nothing => continue,
            Event::Map(r) => {
                f.on_map(r);
                false
            }
            Event::Sample(input, s) => f.on_sample(input, &s, &inp).await?,
        };
        let worked = started.elapsed();
        f.publish(&out).await?;
        if report {
            out.progress
                .put(encode(&f.progress))
                .await
                .zenoh_context(|| "publish fusion progress")?;
        }
        tel.io
            .processing
            .with_label_values(&[STAGE])
            .observe(worked.as_secs_f64());
        if f.progress.done {
            break;
        }
    }
    Ok(f.finish())
}

impl Fusion {
    fn new(
        session: &zenoh::Session,
        vehicle: &keys::Name,
        tel: &super::telemetry::Telemetry,
        header: &Header,
        opts: FusionOpts,
        map_tx: tokio::sync::mpsc::Sender<anyhow::Result<MapReply>>,
    ) -> Fusion {
        let mut described = header.clone();
        if opts.self_init {
            described.init_state = None;
        }
        let nav = crate::selfinit::navigator(
            &described,
            &opts.navigator,
            opts.aiding,
            opts.snapshot_every_ns,
        );
        let seq = Sequenced::new(nav, opts.aiding, opts.window_ns);
        // a header without an initial state: the map around the search prior, else the origin
        let c0 = header
            .init_state
            .map(|x| x.p_g_i)
            .or(header.init_prior.map(|p| p.center))
            .unwrap_or_default();
        let center = [c0.x, c0.y];
        let region = match opts.map {
            MapSource::Remote {
                radius_m,
                refresh_m,
            } => Some(CachedRegion::new(center, radius_m, refresh_m)),
            MapSource::Description => None,
        };
        let names: Vec<String> = header.lidars.iter().map(|l| l.name.clone()).collect();
        Fusion {
            session: session.clone(),
            vehicle: vehicle.clone(),
            tel: tel.clone(),
            m: FusionMetrics::register(tel),
            seq,
            status: NavStatus::Initializing,
            region,
            guard: ShrinkGuard::default(),
            map_tx,
            watermark: ScanWatermark::new(names.len()),
            progress: ProgressMsg {
                gnss_t_ns: TimeNs::MIN,
                lines_seq: names.iter().map(|n| (n.clone(), 0)).collect(),
                snapshots: 0,
                done: false,
                odom_t_ns: TimeNs::MIN,
            },
            names,
            counts: FusionCounts::default(),
            imu_gaps: StepGaps::default(),
            odom_gaps: StepGaps::default(),
            gnss_gaps: StepGaps::of_step(1),
            outs: Vec::new(),
            evidence: opts.evidence_every_ns.map(|_| Evidence {
                collector: Default::default(),
                pass: 0,
                next_ns: TimeNs::MIN,
            }),
            gap_asked: None,
            opts,
        }
    }

    /// A restarted fusion continues from the propagator's newest state, if one answers.
    async fn resume_if_asked(&mut self) {
        if !self.opts.resume {
            return;
        }
        let Some(r) = ask_resume(&self.session, &self.vehicle).await else {
            return;
        };
        let (x, p) = r.state.to_filter();
        self.seq.nav.resume(x, p, &(&r.imu).into());
        self.counts.resumed = true;
        tracing::info!(
            "fusion: resumed from the propagator's state at {} ns",
            x.t_ns
        );
    }

    /// Past an IMU gap longer than the filter bridges (the IMU's computer cut off from this
    /// one), the engine refuses every later sample: continue from the propagator's newest
    /// state, which dead-reckoned through the gap when it sits on the IMU's side of the cut
    /// (a propagator that lost the IMU too has no state and answers none).
    async fn resume_after_gap(&mut self) {
        let Some(gap_s) = self.seq.nav.engine().and_then(|e| e.imu_gap_s()) else {
            return;
        };
        self.report_gap(gap_s);
        let recently = |t: std::time::Instant| t.elapsed() < Duration::from_secs(1);
        if !self.opts.resume || self.gap_asked.is_some_and(recently) {
            return;
        }
        self.gap_asked = Some(std::time::Instant::now());
        let filter_t = self
            .seq
            .nav
            .engine()
            .map_or(TimeNs::MIN, |e| e.filter.time());
        let Some(r) = ask_resume(&self.session, &self.vehicle).await else {
            tracing::warn!(
                "fusion: IMU gap of {gap_s:.1} s and no propagator state to resume from"
            );
            return;
        };
        let (x, p) = r.state.to_filter();
        if x.t_ns <= filter_t {
            return;
        }
        self.seq.nav.resume(x, p, &(&r.imu).into());
        self.counts.resumed_after_gap += 1;
        self.report_integrity();
        tracing::info!(
            "fusion: IMU gap of {gap_s:.1} s: resumed from the propagator's state at {} ns",
            x.t_ns
        );
    }

    /// `/health` while the engine is stuck on an IMU gap: degraded, saying what it waits for
    /// (it publishes nothing until it resumes, so integrity alone would still read as before).
    fn report_gap(&self, gap_s: f64) {
        let waiting = if self.opts.resume {
            "waiting for the propagator's state to resume from"
        } else {
            "resume is off: restart fusion (or turn resume on)"
        };
        let detail = format!(
            "IMU gap of {gap_s:.1} s: the filter refuses every later IMU sample; {waiting}; map version {}",
            self.counts.map_version
        );
        self.tel.set_health(STAGE, HealthStatus::Degraded, detail);
    }

    /// The map before any measurement, so every run with the same map processes alike.
    /// False when stopped while waiting.
    async fn load_map(&mut self, stop: &mut tokio::sync::watch::Receiver<bool>) -> bool {
        if let Some(region) = &mut self.region {
            let mut waited = 0u32;
            loop {
                match fetch_map(&self.session, region.center, region.radius_m).await {
                    Ok(r) => {
                        region.on_reply(r.version, &r.tiles);
                        self.counts.map_version = r.version;
                        self.seq.nav.set_map(r.planes);
                        break;
                    }
                    Err(err) => {
                        waited += 1;
                        // a map server starting beside fusion answers within a moment
                        if waited % 25 == 10 {
                            tracing::warn!("fusion: waiting for the map server: {err:#}");
                        }
                        let why = format!("waiting for the map: {err:#}");
                        self.tel.set_health(STAGE, HealthStatus::Starting, why);
                        tokio::select! {
                            _ = tokio::time::sleep(Duration::from_millis(200)) => {}
                            _ = stop.changed() => if *stop.borrow() { return false },
                        }
                    }
                }
            }
        }
        self.m.map_version.set(self.counts.map_version as i64);
        self.m.map_planes.set(self.seq.nav.map().len() as i64);
        self.report_integrity();
        true
    }

    /// One input sample; true when progress should be reported.
    async fn on_sample(
        &mut self,
        input: &'static str,
        s: &zenoh::sample::Sample,
        inp: &Inputs,
    ) -> anyhow::Result<bool> {
        let tel = self.tel.clone();
        Ok(match input {
            "imu" => {
                if let Some(m) = recv_msg::<ImuMsg>(&tel, STAGE, input, s) {
                    self.counts.imu += 1;
                    let missing = self.imu_gaps.observe(m.t_ns);
                    self.counts.imu_missing += missing;
                    tel.missing(STAGE, input, missing);
                    self.seq.push(Input::Imu((&m).into()), &mut self.outs);
                    self.resume_after_gap().await;
                }
                false
            }
            "gnss" => recv_msg::<GnssMsg>(&tel, STAGE, input, s).is_some_and(|m| self.on_gnss(&m)),
            "odom" => recv_msg::<OdomMsg>(&tel, STAGE, input, s).is_some_and(|m| self.on_odom(&m)),
            "lines" => {
                recv_msg::<LinesMsg>(&tel, STAGE, input, s).is_some_and(|m| self.on_lines(&m))
            }
            "map_notices" => {
                if let Some(n) = recv_msg::<MapNotice>(&tel, STAGE, input, s) {
                    self.on_notice(&n);
                }
                false
            }
            "fleet_stages" => {
                let stage = s.key_expr().as_str().rsplit('/').next().unwrap_or_default();
                if s.kind() == zenoh::sample::SampleKind::Put && stage.starts_with("map-server") {
                    self.on_map_server_seen(stage);
                }
                false
            }
            "control" => match recv_msg::<ControlMsg>(&tel, STAGE, input, s) {
                Some(ControlMsg::EndOfLog) => self.on_end_of_log(inp).await?,
                _ => false,
            },
            _ => false,
        })
    }

    fn on_gnss(&mut self, msg: &GnssMsg) -> bool {
        self.counts.gnss += 1;
        let missing = self.gnss_gaps.observe_seq(msg.seq);
        self.counts.gnss_missing += missing;
        self.tel.missing(STAGE, "gnss", missing);
        observe_age(&self.m, &self.seq, msg.t_ns);
        self.seq.push(Input::Gnss(msg.into()), &mut self.outs);
        self.progress.gnss_t_ns = self.progress.gnss_t_ns.max(msg.t_ns);
        true
    }

    fn on_odom(&mut self, msg: &OdomMsg) -> bool {
        self.counts.odom += 1;
        let missing = self.odom_gaps.observe(msg.t_ns);
        self.counts.odom_missing += missing;
        self.tel.missing(STAGE, "odom", missing);
        observe_age(&self.m, &self.seq, msg.t_ns);
        self.seq.push(Input::Odometry(msg.into()), &mut self.outs);
        self.progress.odom_t_ns = self.progress.odom_t_ns.max(msg.t_ns);
        true
    }

    fn on_lines(&mut self, msg: &LinesMsg) -> bool {
        let Some(k) = self.names.iter().position(|n| *n == msg.sensor) else {
            self.counts.unknown_sensor += 1;
            return false;
        };
        self.counts.lines += 1;
        observe_age(&self.m, &self.seq, msg.t_ns);
        if self.opts.aiding.lidar {
            let lines = Input::Lines {
                sensor: k as u8,
                t_ns: msg.t_ns,
                lines: msg.lines.iter().map(|l| l.to_line(msg.t_ns)).collect(),
                sweep: msg.sweep,
            };
            self.seq.push(lines, &mut self.outs);
        }
        // workers finish in any order: report only scans 1..=w all received
        self.watermark.receive(k, msg.seq);
        self.progress.lines_seq[k].1 = self.watermark.contiguous(k);
        true
    }

    fn on_notice(&mut self, n: &MapNotice) {
        if let Some(center) = self.region.as_mut().and_then(|r| r.on_notice(&n.tiles)) {
            let radius = self.region.as_ref().map_or(0.0, |r| r.radius_m);
            refresh(&self.session, &self.map_tx, center, radius);
        }
    }

    /// A map server came (back): notices may have been missed meanwhile, so ask again.
    fn on_map_server_seen(&mut self, stage: &str) {
        let Some(r) = &self.region else {
            return;
        };
        tracing::info!("fusion: {stage} appeared: fetching the map region again");
        self.m.map_refetches.inc();
        refresh(&self.session, &self.map_tx, r.center, r.radius_m);
    }

    fn on_map(&mut self, r: anyhow::Result<MapReply>) {
        let Some(region) = &mut self.region else {
            return;
        };
        let r = match r {
            Ok(r) => r,
            Err(err) => {
                // the next position or notice asks again
                tracing::warn!("fusion: map refresh failed: {err:#}");
                region.on_failure();
                return;
            }
        };
        let now = self.seq.newest_imu();
        let in_use = self.seq.nav.map().len();
        if self.guard.judge(in_use, r.version, r.planes.len(), now) == MapVerdict::Held {
            // the map in use stays; a later fetch confirms (or not) what the reply says
            self.m.map_replies_held.inc();
            tracing::warn!(
                "fusion: map version {} with {} planes held (the map in use has {in_use}): \
                 more than {:.0} % fewer; used only if confirmed after {} s",
                r.version,
                r.planes.len(),
                100.0 * self.guard.max_shrink,
                crate::conventions::ns_to_s(self.guard.confirm_after_ns)
            );
            region.on_held();
            return;
        }
        if region.on_reply(r.version, &r.tiles) {
            self.counts.map_version = r.version;
            let changed = self.seq.nav.set_map(r.planes);
            self.m.map_version.set(r.version as i64);
            self.m.map_planes.set(self.seq.nav.map().len() as i64);
            tracing::info!(
                "fusion: map version {} in use (changed: {changed})",
                r.version
            );
        }
    }

    /// End of the log: everything queued first (then this end-of-log again), then a flush.
    async fn on_end_of_log(&mut self, inp: &Inputs) -> anyhow::Result<bool> {
        if inp.measurements_queued() {
            self.session
                .put(keys::control(&self.vehicle), encode(&ControlMsg::EndOfLog))
                .await
                .zenoh_context(|| "re-queue the end of log")?;
            return Ok(false);
        }
        self.seq.flush(&mut self.outs);
        self.progress.done = true;
        Ok(true)
    }

    /// The engine's outputs: snapshots, LIDAR reports, NIS metrics.
    async fn publish(&mut self, out: &Outputs) -> anyhow::Result<()> {
        for o in std::mem::take(&mut self.outs) {
            match o {
                Output::Snapshot { state, cov } => {
                    let integrity = self.integrity_at(state.t_ns).into();
                    out.state
                        .put(encode(&FusionStateMsg::from_filter(
                            &state, &cov, integrity,
                        )))
                        .await
                        .zenoh_context(|| "publish fusion state")?;
                    self.tel.published(STAGE, "fusion_state");
                    self.progress.snapshots += 1;
                    self.m
                        .cov_trace_pos
                        .set(cov.fixed_view::<3, 3>(0, 0).trace());
                    self.m
                        .cov_trace_att
                        .set(cov.fixed_view::<3, 3>(6, 6).trace());
                    self.keep_region_around([state.p_g_i.x, state.p_g_i.y]);
                }
                Output::Lidar {
                    report: r,
                    lines,
                    t_ns,
                    sensor,
                } => {
                    if let Some(p) = out.reports.get(sensor as usize) {
                        let msg = report_msg(t_ns, &self.names[sensor as usize], &r, &lines);
                        p.put(encode(&msg))
                            .await
                            .zenoh_context(|| "publish lidar report")?;
                        self.tel.published(STAGE, "lidar_report");
                    }
                    self.observe_lidar(&r, lines.len());
                    if let Some(ev) = &mut self.evidence {
                        let range = self
                            .seq
                            .nav
                            .engine()
                            .and_then(|e| e.lidars.get(sensor as usize))
                            .map_or(0.0, |l| l.range_max_m);
                        ev.collector.add_scan(&r, &lines, self.seq.nav.map(), range);
                    }
                }
                Output::Gnss { nis, .. } => self.m.gnss_nis.observe(nis),
                Output::GnssRejected { .. } => self.m.gnss_rejected.inc(),
                _ => {}
            }
        }
        self.integrity_at(TimeNs::MAX);
        let late = self.seq.engine_counts().late_dropped;
        self.m.late_dropped.inc_by(late - self.m.late_dropped.get());
        self.publish_evidence_if_due().await
    }

    /// The pass's evidence, at the end of the log or when the period is over (sensor time).
    async fn publish_evidence_if_due(&mut self) -> anyhow::Result<()> {
        let (Some(ev), Some(every)) = (&mut self.evidence, self.opts.evidence_every_ns) else {
            return Ok(());
        };
        let now = self
            .seq
            .nav
            .engine()
            .map_or(TimeNs::MIN, |e| e.processed_until());
        if ev.next_ns == TimeNs::MIN && every > 0 {
            ev.next_ns = now.saturating_add(every);
        }
        let due = self.progress.done || (every > 0 && now >= ev.next_ns);
        if !due || ev.collector.scans() == 0 {
            return Ok(());
        }
        ev.next_ns = now.saturating_add(every);
        ev.pass += 1;
        let dropped = ev.collector.dropped_lines();
        if dropped > 0 {
            tracing::warn!(
                "fusion: map evidence pass {}: {dropped} unmatched lines not clustered \
                 ({} clusters open at most)",
                ev.pass,
                crate::fusion::change::MAX_CLUSTERS
            );
        }
        self.m.evidence_lines_dropped.inc_by(dropped);
        let msg = crate::msg::MapEvidenceMsg {
            vehicle: self.vehicle.to_string(),
            pass: ev.pass,
            map_version: self.counts.map_version,
            evidence: ev.collector.finish(self.seq.nav.map()),
        };
        self.session
            .put(keys::map_evidence(&self.vehicle), encode(&msg))
            .await
            .zenoh_context(|| "publish map evidence")?;
        self.tel.published(STAGE, "map_evidence");
        Ok(())
    }

    /// The integrity status at `t_ns`: the navigator's events up to then consumed (counted,
    /// on the gauge and in `/health` as they change).
    fn integrity_at(&mut self, t_ns: TimeNs) -> NavStatus {
        let n = self
            .seq
            .nav
            .events
            .iter()
            .take_while(|e| e.t_ns() <= t_ns)
            .count();
        let before = self.status;
        for e in self.seq.nav.events.drain(..n) {
            count_recovery(&self.m, &e);
            let now = e.status_after(self.status);
            if now != self.status {
                self.status = now;
                self.tel
                    .io
                    .integrity_transitions
                    .with_label_values(&[STAGE, now.name()])
                    .inc();
                tracing::info!("fusion: integrity {} at {} ns", now.name(), e.t_ns());
            }
        }
        if self.status != before {
            self.report_integrity();
        }
        self.status
    }

    /// `/health` and the gauge from the integrity status: OK only when fused.
    fn report_integrity(&self) {
        let integrity = Integrity::from(self.status);
        self.tel
            .io
            .integrity
            .with_label_values(&[STAGE])
            .set(integrity.index());
        let (health, why) = match self.status {
            NavStatus::Initializing => (
                HealthStatus::Starting,
                "initializing (aligning from the data or searching the map)",
            ),
            NavStatus::Fused => (HealthStatus::Ok, "fused"),
            NavStatus::Degraded => (
                HealthStatus::Degraded,
                "degraded (no recent aiding, inconsistent residuals or a large covariance)",
            ),
            NavStatus::Lost => (
                HealthStatus::Degraded,
                "lost (the estimate disagrees with what the sensors see)",
            ),
        };
        let detail = format!("integrity {why}; map version {}", self.counts.map_version);
        self.tel.set_health(STAGE, health, detail);
    }

    fn keep_region_around(&mut self, p: [f64; 2]) {
        let confirm = self.guard.confirmation_due(self.seq.newest_imu());
        let due = self.region.as_mut().and_then(|r| {
            let center = r.center;
            r.on_position(p).or(confirm.then_some(center))
        });
        if let Some(center) = due {
            let radius = self.region.as_ref().map_or(0.0, |r| r.radius_m);
            refresh(&self.session, &self.map_tx, center, radius);
        }
    }

    fn observe_lidar(&self, r: &crate::fusion::filter::LidarReport, extracted: usize) {
        self.m.lines_extracted.inc_by(extracted as u64);
        self.m.lines_associated.inc_by(r.associated as u64);
        self.m.lines_gated_out.inc_by(r.gated_out as u64);
        self.m.lines_ambiguous.inc_by(r.ambiguous as u64);
        for nis in r.lines.iter().filter_map(|l| l.nis) {
            self.m.lidar_nis.observe(nis);
        }
    }

    fn finish(mut self) -> FusionCounts {
        self.tel.set_health(STAGE, HealthStatus::Stopped, "");
        self.counts.rejected = ["imu", "gnss", "odom", "lines", "control", "map_notices"]
            .iter()
            .map(|k| self.tel.rejected_count(STAGE, k))
            .sum();
        self.counts.engine = self.seq.engine_counts();
        self.counts.snapshots = self.progress.snapshots;
        self.counts
    }
}

/// The wire form of fusion's use of one scan.
pub fn report_msg(
    t_ns: TimeNs,
    sensor: &str,
    r: &crate::fusion::filter::LidarReport,
    lines: &[crate::lidar::ExtractedLine],
) -> crate::msg::LidarReportMsg {
    use crate::msg::{LineMsg, LineUseMsg};
    let mut uses = vec![
        LineUseMsg {
            plane_id: None,
            residual: None,
            s: None,
            nis: None,
        };
        lines.len()
    ];
    for l in &r.lines {
        if let Some(u) = uses.get_mut(l.line) {
            *u = LineUseMsg {
                plane_id: l.plane_id,
                residual: l.residual,
                s: l.s.map(|s| [s[0], s[1], s[3]]),
                nis: l.nis,
            };
        }
    }
    crate::msg::LidarReportMsg {
        t_ns,
        sensor: sensor.to_string(),
        lines: lines.iter().map(LineMsg::from_line).collect(),
        uses,
        predictions: r.predictions.clone(),
    }
}

/// How far behind the newest IMU sample a measurement arrives (sensor time).
fn observe_age(m: &FusionMetrics, seq: &Sequenced, t_ns: TimeNs) {
    let newest = seq.newest_imu();
    if newest > TimeNs::MIN {
        m.measurement_age
            .observe(crate::conventions::ns_to_s((newest - t_ns).max(0)));
    }
}

/// Query the map in the background; the reply comes back on `tx`.
fn refresh(
    session: &zenoh::Session,
    tx: &tokio::sync::mpsc::Sender<anyhow::Result<MapReply>>,
    center: [f64; 2],
    radius_m: f64,
) {
    let (session, tx) = (session.clone(), tx.clone());
    tokio::spawn(async move {
        let _ = tx.send(fetch_map(&session, center, radius_m).await).await;
    });
}

/// The propagator's newest state, if one answers within a second.
async fn ask_resume(session: &zenoh::Session, vehicle: &keys::Name) -> Option<ResumeMsg> {
    let replies = session
        .get(keys::nav_resume(vehicle))
        .timeout(Duration::from_secs(1))
        .await
        .ok()?;
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            if let Ok(m) = crate::msg::decode::<ResumeMsg>(&s.payload().to_bytes()) {
                return Some(m);
            }
        }
    }
    None
}

/// Count a recovery event, and log the applied ones (at most one a second: GNSS rate).
fn count_recovery(m: &FusionMetrics, e: &NavEvent) {
    let (kind, applied) = match e {
        NavEvent::Reanchor { applied, .. } => ("reanchor", *applied),
        NavEvent::Reinit { applied, .. } => ("map_search", *applied),
        _ => return,
    };
    m.recoveries
        .with_label_values(&[kind, if applied { "true" } else { "false" }])
        .inc();
    if applied {
        tracing::warn!("fusion: lost, recovered by {kind}: {e:?}");
    }
}
