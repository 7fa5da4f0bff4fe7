//! INS propagator stage: IMU in, the navigation state (`NavMsg`) out at the IMU rate, re-based
//! on every fusion snapshot (`ins::propagator`). Answers a restarted fusion's resume query
//! with its newest full state. Publishes with `express` (no batching) for low latency.

use super::telemetry::PropagatorMetrics;
use super::{recv_msg, Ctx, RingSub};
use crate::conventions::TimeNs;
use crate::ins::propagator::{Propagated, Propagator, PropagatorConfig, Rebase};
use crate::msg::{encode, keys, FusionStateMsg, ImuMsg, NavMsg, ResumeMsg};
use zenoh::qos::CongestionControl;

pub const STAGE: &str = "propagator";

#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct PropagatorCounts {
    pub imu: u64,
    pub nav: u64,
    pub rebased: u64,
    pub refused_imu: u64,
}

pub async fn run(ctx: Ctx, cfg: PropagatorConfig) -> Result<PropagatorCounts, String> {
    let Ctx {
        session,
        vehicle,
        telemetry: tel,
        mut stop,
    } = ctx;
    let e = |e: zenoh::Error| e.to_string();
    let m = PropagatorMetrics::register(&tel);
    tel.set_health(STAGE, "starting", "waiting for a fusion snapshot");
    let _token = session
        .liveliness()
        .declare_token(keys::health(&vehicle, STAGE))
        .await
        .map_err(e)?;
    let imu: RingSub = super::subscribe_ring(&session, keys::imu(&vehicle), 1024).await?;
    let states: RingSub = super::subscribe_ring(&session, keys::fusion_state(&vehicle), 64).await?;
    let resume = session
        .declare_queryable(keys::nav_resume(&vehicle))
        .await
        .map_err(e)?;
    let nav_pub = session
        .declare_publisher(keys::nav(&vehicle))
        .congestion_control(CongestionControl::Drop)
        .express(true)
        .await
        .map_err(e)?;
    let mut prop = Propagator::new(cfg);
    let mut counts = PropagatorCounts::default();
    let mut status = "starting";
    loop {
        // biased: a snapshot first (rare, and every IMU sample after it should use it)
        tokio::select! {
            biased;
            s = states.recv_async() => {
                let Ok(s) = s else { break };
                let Some(msg) = recv_msg::<FusionStateMsg>(&tel, STAGE, "fusion_state", &s) else { continue };
                let (x, p) = msg.to_filter();
                let r = prop.rebase(x, p);
                if r == Rebase::Applied {
                    counts.rebased += 1;
                }
                m.rebases.with_label_values(&[rebase_label(r)]).inc();
            }
            s = imu.recv_async() => {
                let Ok(s) = s else { break };
                let started = std::time::Instant::now();
                let Some(msg) = recv_msg::<ImuMsg>(&tel, STAGE, "imu", &s) else { continue };
                counts.imu += 1;
                match prop.push_imu((&msg).into()) {
                    Ok(Some(out)) => {
                        nav_pub.put(encode(&nav_msg(&out))).await.map_err(e)?;
                        tel.published(STAGE, "nav");
                        counts.nav += 1;
                        let since = (out.x.t_ns - out.base_t_ns) as f64 * 1e-9;
                        m.since_fusion.set(since);
                        m.dead_reckoning.set(out.dead_reckoning as i64);
                        m.sigma_horizontal.set((out.p[(0, 0)] + out.p[(1, 1)]).sqrt());
                        let now = if out.dead_reckoning { "degraded" } else { "ok" };
                        if now != status {
                            status = now;
                            let why = if out.dead_reckoning { format!("dead reckoning: fusion silent for {since:.1} s") } else { "fused".into() };
                            tracing::info!("propagator: {why}");
                            tel.set_health(STAGE, status, why);
                        }
                    }
                    Ok(None) => {}
                    Err(why) => {
                        counts.refused_imu += 1;
                        tracing::warn!("propagator: IMU sample refused: {why:?}");
                    }
                }
                tel.io.processing.with_label_values(&[STAGE]).observe(started.elapsed().as_secs_f64());
            }
            q = resume.recv_async() => {
                let Ok(q) = q else { break };
                if let (Some(c), Some(s)) = (prop.current(), prop.newest_imu()) {
                    let r = ResumeMsg { state: FusionStateMsg::from_filter(&c.x, &c.p), imu: ImuMsg::from(s) };
                    q.reply(q.key_expr().clone(), encode(&r)).await.map_err(e)?;
                } else {
                    q.reply_err("no state yet").await.map_err(e)?;
                }
            }
            _ = stop.changed() => if *stop.borrow() { break },
        }
    }
    tel.set_health(STAGE, "stopped", "");
    Ok(counts)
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

/// The wire form of a propagated state.
pub fn nav_msg(o: &Propagated) -> NavMsg {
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
        status: o.dead_reckoning as u8,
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
