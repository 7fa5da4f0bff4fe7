//! INS propagator stage: IMU in, the navigation state (`NavMsg`) out at the IMU rate, re-based
//! on every fusion snapshot (`ins::propagator`). Answers a restarted fusion's resume query
//! with its newest full state. The IMU path runs in a Zenoh callback and publishes with
//! `express` (no batching), for low latency.

use super::telemetry::HealthStatus;
use super::telemetry::PropagatorMetrics;
use super::{recv_msg, Ctx, RingSub};
use crate::conventions::TimeNs;
use crate::ins::propagator::{Propagated, Propagator, PropagatorConfig, Rebase};
use crate::msg::{encode, keys, FusionStateMsg, ImuMsg, Integrity, NavMsg, NavStatus, ResumeMsg};
use zenoh::qos::CongestionControl;

pub const STAGE: &str = "propagator";

#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct PropagatorCounts {
    pub imu: u64,
    pub nav: u64,
    pub rebased: u64,
    pub refused_imu: u64,
    /// IMU samples that never arrived (`service::gaps`).
    pub imu_missing: u64,
}

/// The propagator and what the stage says about it, shared by the IMU callback and the task.
struct Shared {
    prop: Propagator,
    counts: PropagatorCounts,
    imu_gaps: super::gaps::StepGaps,
    status: HealthStatus,
    /// The silence the health detail states, to a tenth of a second (as the metric reads).
    silent_tenths: i64,
    /// The integrity of the snapshot the state was last re-based on.
    integrity: Integrity,
}

/// Health after a published state: a change of status is logged; while dead reckoning the
/// detail follows the silence (`…_since_fusion_update_seconds`) to the tenth of a second.
fn report_health(sh: &mut Shared, tel: &super::telemetry::Telemetry, dead: bool, since: f64) {
    let now = if dead {
        HealthStatus::Degraded
    } else {
        HealthStatus::Ok
    };
    let tenths = (since * 10.0).round() as i64;
    let changed = now != sh.status;
    let silence_moved = dead && tenths != sh.silent_tenths;
    if !(changed || silence_moved) {
        return;
    }
    sh.status = now;
    sh.silent_tenths = tenths;
    let why = if dead {
        format!(
            "dead reckoning: fusion silent for {:.1} s",
            tenths as f64 / 10.0
        )
    } else {
        "fused".into()
    };
    if changed {
        tracing::info!("propagator: {why}");
    }
    tel.set_health(STAGE, now, why);
}

pub async fn run(ctx: Ctx, cfg: PropagatorConfig) -> anyhow::Result<PropagatorCounts> {
    use zenoh::Wait;
    let Ctx {
        session,
        vehicle,
        telemetry: tel,
        mut stop,
    } = ctx;
    let e = |e: zenoh::Error| anyhow::anyhow!(e);
    let m = std::sync::Arc::new(PropagatorMetrics::register(&tel));
    tel.set_health(
        STAGE,
        HealthStatus::Starting,
        "waiting for a fusion snapshot",
    );
    let nav_pub = session
        .declare_publisher(keys::nav(&vehicle))
        .congestion_control(CongestionControl::Drop)
        .express(true)
        .await
        .map_err(e)?;
    let shared = std::sync::Arc::new(std::sync::Mutex::new(Shared {
        prop: Propagator::new(cfg),
        counts: PropagatorCounts::default(),
        imu_gaps: Default::default(),
        status: HealthStatus::Starting,
        silent_tenths: 0,
        integrity: Integrity::Initializing,
    }));
    // The IMU path runs in a callback on Zenoh's delivery thread: a sample in, its state out,
    // with no task scheduling in between (the latency budget is a few hundred µs).
    let on_imu = {
        let (shared, tel, m) = (shared.clone(), tel.clone(), m.clone());
        move |s: zenoh::sample::Sample| {
            let started = std::time::Instant::now();
            let Some(msg) = recv_msg::<ImuMsg>(&tel, STAGE, "imu", &s) else {
                return;
            };
            let mut sh = shared.lock().expect("propagator lock");
            sh.counts.imu += 1;
            let missing = sh.imu_gaps.observe(msg.t_ns);
            sh.counts.imu_missing += missing;
            tel.missing(STAGE, "imu", missing);
            match sh.prop.push_imu((&msg).into()) {
                Ok(Some(out)) => {
                    if let Err(err) = nav_pub.put(encode(&nav_msg(&out, sh.integrity))).wait() {
                        tracing::warn!("propagator: nav not sent: {err}");
                        return;
                    }
                    tel.published(STAGE, "nav");
                    sh.counts.nav += 1;
                    let since = crate::conventions::dt_s(out.base_t_ns, out.x.t_ns);
                    m.since_fusion.set(since);
                    m.dead_reckoning.set(out.dead_reckoning as i64);
                    m.sigma_horizontal
                        .set((out.p[(0, 0)] + out.p[(1, 1)]).sqrt());
                    report_health(&mut sh, &tel, out.dead_reckoning, since);
                }
                Ok(None) => {}
                Err(why) => {
                    sh.counts.refused_imu += 1;
                    tracing::warn!("propagator: IMU sample refused: {why:?}");
                }
            }
            drop(sh);
            tel.io
                .processing
                .with_label_values(&[STAGE])
                .observe(started.elapsed().as_secs_f64());
        }
    };
    let _imu = session
        .declare_subscriber(keys::imu(&vehicle))
        .callback(on_imu)
        .await
        .map_err(e)?;
    let states: RingSub = super::subscribe_ring(&session, keys::fusion_state(&vehicle), 64).await?;
    let fusion_alive = FusionWatch::declare(&session, &vehicle).await?;
    let resume = session
        .declare_queryable(keys::nav_resume(&vehicle))
        .await
        .map_err(e)?;
    // alive once it hears the IMU and the snapshots and answers resume queries
    let _token = super::declare_alive(&session, &vehicle, STAGE).await?;
    loop {
        tokio::select! {
            s = states.recv_async() => {
                let Ok(s) = s else { break };
                let Some(mut msg) = recv_msg::<FusionStateMsg>(&tel, STAGE, "fusion_state", &s) else { continue };
                if !fusion_alive.alive() {
                    m.rebases.with_label_values(&["no_fusion"]).inc();
                    continue;
                }
                // snapshots are full states: when several wait, re-basing on the newest gives
                // what re-basing on each in turn would, for a fraction of the work
                while let Ok(Some(s)) = states.try_recv() {
                    if let Some(newer) = recv_msg::<FusionStateMsg>(&tel, STAGE, "fusion_state", &s) {
                        if newer.t_ns > msg.t_ns {
                            m.rebases.with_label_values(&["superseded"]).inc();
                            msg = newer;
                        }
                    }
                }
                let (x, p) = msg.to_filter();
                let mut sh = shared.lock().expect("propagator lock");
                let r = sh.prop.rebase(x, p);
                if r == Rebase::Applied {
                    sh.counts.rebased += 1;
                    sh.integrity = msg.integrity;
                    tel.io.integrity.with_label_values(&[STAGE]).set(msg.integrity.index());
                }
                drop(sh);
                m.rebases.with_label_values(&[rebase_label(r)]).inc();
            }
            q = resume.recv_async() => {
                let Ok(q) = q else { break };
                let r = {
                    let sh = shared.lock().expect("propagator lock");
                    match (sh.prop.current(), sh.prop.newest_imu()) {
                        (Some(c), Some(s)) => Some(ResumeMsg { state: FusionStateMsg::from_filter(&c.x, &c.p, sh.integrity), imu: ImuMsg::from(s) }),
                        _ => None,
                    }
                };
                match r {
                    Some(r) => q.reply(q.key_expr().clone(), encode(&r)).await.map_err(e)?,
                    None => q.reply_err("no state yet").await.map_err(e)?,
                }
            }
            _ = stop.changed() => if *stop.borrow() { break },
        }
    }
    tel.set_health(STAGE, HealthStatus::Stopped, "");
    let counts = shared.lock().expect("propagator lock").counts.clone();
    Ok(counts)
}

/// Whether the vehicle's fusion is alive: its liveliness token `lins/<vehicle>/health/fusion`
/// (which only the fusion identity may declare, deploy/*/acl.json5) is present. Snapshots
/// arriving while it is not come from no declared fusion and are refused.
struct FusionWatch {
    tokens: std::sync::Arc<std::sync::atomic::AtomicI64>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl FusionWatch {
    async fn declare(session: &zenoh::Session, vehicle: &keys::Name) -> anyhow::Result<Self> {
        use std::sync::atomic::Ordering::SeqCst;
        let tokens = std::sync::Arc::new(std::sync::atomic::AtomicI64::new(0));
        let t = tokens.clone();
        let sub = session
            .liveliness()
            .declare_subscriber(keys::health(vehicle, super::fusion::STAGE))
            .history(true)
            .callback(move |s| match s.kind() {
                zenoh::sample::SampleKind::Put => _ = t.fetch_add(1, SeqCst),
                zenoh::sample::SampleKind::Delete => _ = t.fetch_sub(1, SeqCst),
            })
            .await
            .map_err(anyhow::Error::msg)?;
        Ok(FusionWatch { tokens, _sub: sub })
    }

    fn alive(&self) -> bool {
        self.tokens.load(std::sync::atomic::Ordering::SeqCst) > 0
    }
}

fn rebase_label(r: Rebase) -> &'static str {
    match r {
        Rebase::Applied => "applied",
        Rebase::Stale => "stale",
        Rebase::TooOld => "too_old",
        Rebase::Held => "held",
        Rebase::Invalid => "invalid",
    }
}

fn sigma(p: &crate::ins::error_model::Mat15, at: usize) -> [f64; 3] {
    [0, 1, 2].map(|i| p[(at + i, at + i)].max(0.0).sqrt())
}

/// The wire form of a propagated state, with the integrity of its base snapshot.
pub fn nav_msg(o: &Propagated, integrity: Integrity) -> NavMsg {
    use crate::conventions::idx;
    NavMsg {
        t_ns: o.x.t_ns,
        p_g_i: o.x.p_g_i.into(),
        v_g_i: o.x.v_g_i.into(),
        q_g_i: crate::msg::quat_to_wire(&o.x.q_g_i),
        sigma_p: sigma(&o.p, idx::P),
        sigma_v: sigma(&o.p, idx::V),
        sigma_att: sigma(&o.p, idx::TH),
        base_t_ns: o.base_t_ns,
        status: if o.dead_reckoning {
            NavStatus::DeadReckoning
        } else {
            NavStatus::Fused
        },
        integrity,
    }
}

/// The propagator's parameters from the filter's (the same IMU model, so both propagate alike).
pub fn config_from(
    f: &crate::fusion::filter::FilterConfig,
    window_ns: TimeNs,
    stale_after_ns: TimeNs,
) -> PropagatorConfig {
    PropagatorConfig {
        noise: f.imu_noise,
        gravity: f.gravity,
        history_ns: 2 * window_ns + 1_000_000_000,
        stale_after_ns,
        max_gap_s: f.max_imu_gap_s,
    }
}
