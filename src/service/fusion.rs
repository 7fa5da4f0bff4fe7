//! Fusion stage: IMU, GNSS and lines in; the engine on a delayed horizon (see
//! `fusion::engine`: measurements that arrive late but inside the window land exactly where
//! they belong, no rollback needed); snapshots (`FusionStateMsg`) and progress out. The map
//! comes from the map server (refreshed as the vehicle moves and on every fleet update) or from
//! the vehicle description.

use super::map_client::{fetch_map, MapSource};
use super::telemetry::FusionMetrics;
use super::{recv_msg, Ctx, Sub};
use crate::conventions::TimeNs;
use crate::fusion::engine::{Engine, Output};
use crate::fusion::filter::Filter;
use crate::log::Header;
use crate::msg::{
    encode, keys, ControlMsg, FusionStateMsg, GnssMsg, ImuMsg, LinesMsg, MapNotice, MapReply,
    ProgressMsg, ResumeMsg,
};
use crate::replay::engine_for;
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
}

#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct FusionCounts {
    pub imu: u64,
    pub gnss: u64,
    pub lines: u64,
    pub rejected: u64,
    pub unknown_sensor: u64,
    pub snapshots: u64,
    pub map_version: u64,
    pub resumed: bool,
    pub engine: crate::fusion::engine::EngineCounts,
}

/// Run fusion for the vehicle described by `header` until `stop` turns true or, after an
/// end-of-log, everything is processed.
pub async fn run(ctx: Ctx, header: Header, opts: FusionOpts) -> Result<FusionCounts, String> {
    let Ctx {
        session,
        vehicle,
        telemetry: tel,
        mut stop,
    } = ctx;
    let e = |e: zenoh::Error| e.to_string();
    tel.set_health(STAGE, "starting", "");
    let m = FusionMetrics::register(&tel);
    let _token = super::declare_alive(&session, &vehicle, STAGE).await?;
    let imu: Sub = super::subscribe(&session, keys::imu(&vehicle)).await?;
    let gnss: Sub = super::subscribe(&session, keys::gnss(&vehicle)).await?;
    let lines: Sub = super::subscribe(&session, keys::lines_all(&vehicle)).await?;
    let control: Sub = super::subscribe(&session, keys::control(&vehicle)).await?;
    let notices: Sub = super::subscribe(&session, keys::map_notices()).await?;
    let state_pub = session
        .declare_publisher(keys::fusion_state(&vehicle))
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(e)?;
    let progress_pub = session
        .declare_publisher(keys::fusion_progress(&vehicle))
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(e)?;
    let mut report_pubs = Vec::new();
    for l in &header.lidars {
        let n = keys::Name::new(&l.name).map_err(|e| e.to_string())?;
        report_pubs.push(
            session
                .declare_publisher(keys::lidar_report(&vehicle, &n))
                .congestion_control(CongestionControl::Drop)
                .await
                .map_err(e)?,
        );
    }
    let mut counts = FusionCounts::default();
    let mut engine = engine_for(&header, opts.window_ns);
    engine.snapshot_every_ns = opts.snapshot_every_ns;
    if opts.resume {
        if let Some(r) = ask_resume(&session, &vehicle).await {
            let (x, p) = r.state.to_filter();
            let filter = Filter::resumed(x, p, (&r.imu).into(), header.filter.clone());
            let map = std::mem::take(&mut engine.map);
            engine = Engine::new(filter, engine.lidars.clone(), map, opts.window_ns);
            engine.snapshot_every_ns = opts.snapshot_every_ns;
            engine.resume_after(r.imu.t_ns);
            counts.resumed = true;
            tracing::info!(
                "fusion: resumed from the propagator's state at {} ns",
                x.t_ns
            );
        }
    }
    // the map before any measurement, so every run with the same map processes alike
    // (a header without an initial state: the map around the search prior, else the origin)
    let c0 = header
        .init_state
        .map(|x| x.p_g_i)
        .or(header.init_prior.map(|p| p.center))
        .unwrap_or_default();
    let mut map_center = [c0.x, c0.y];
    if let MapSource::Remote { radius_m, .. } = opts.map {
        let mut waited = 0u32;
        loop {
            match fetch_map(&session, map_center, radius_m).await {
                Ok(r) => {
                    counts.map_version = r.version;
                    engine.set_map(r.planes);
                    break;
                }
                Err(err) => {
                    waited += 1;
                    // a map server starting beside fusion answers within a moment
                    if waited % 25 == 10 {
                        tracing::warn!("fusion: waiting for the map server: {err}");
                    }
                    tel.set_health(STAGE, "starting", format!("waiting for the map: {err}"));
                    tokio::select! {
                        _ = tokio::time::sleep(Duration::from_millis(200)) => {}
                        _ = stop.changed() => if *stop.borrow() { return Ok(counts) },
                    }
                }
            }
        }
    }
    m.map_version.set(counts.map_version as i64);
    m.map_planes.set(engine.map.len() as i64);
    tel.set_health(STAGE, "ok", format!("map version {}", counts.map_version));
    let names: Vec<String> = header.lidars.iter().map(|l| l.name.clone()).collect();
    let mut progress = ProgressMsg {
        gnss_t_ns: TimeNs::MIN,
        lines_seq: names.iter().map(|n| (n.clone(), 0)).collect(),
        snapshots: 0,
        done: false,
    };
    // per sensor: scan numbers received above the contiguous watermark reported in progress
    let mut above: Vec<std::collections::BTreeSet<u64>> = vec![Default::default(); names.len()];
    let (map_tx, mut map_rx) = tokio::sync::mpsc::channel::<MapReply>(4);
    let mut refreshing = false;
    let mut outs = Vec::new();
    loop {
        let mut report = false;
        let started = std::time::Instant::now();
        // biased: inputs before control, so an end-of-log never overtakes queued samples
        tokio::select! {
            biased;
            s = imu.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(msg) = recv_msg::<ImuMsg>(&tel, STAGE, "imu", &s) {
                    counts.imu += 1;
                    engine.push_imu((&msg).into(), &mut outs);
                }
            }
            s = gnss.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(msg) = recv_msg::<GnssMsg>(&tel, STAGE, "gnss", &s) {
                    counts.gnss += 1;
                    observe_age(&m, &engine, msg.t_ns);
                    engine.push_gnss((&msg).into());
                    progress.gnss_t_ns = progress.gnss_t_ns.max(msg.t_ns);
                    report = true;
                }
            }
            s = lines.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(msg) = recv_msg::<LinesMsg>(&tel, STAGE, "lines", &s) {
                    match names.iter().position(|n| *n == msg.sensor) {
                        Some(k) => {
                            counts.lines += 1;
                            observe_age(&m, &engine, msg.t_ns);
                            engine.push_lines(k as u8, msg.t_ns, msg.lines.iter().map(|l| l.to_line(msg.t_ns)).collect());
                            // workers finish in any order: report only scans 1..=w all received
                            if msg.seq > progress.lines_seq[k].1 {
                                above[k].insert(msg.seq);
                                while above[k].remove(&(progress.lines_seq[k].1 + 1)) {
                                    progress.lines_seq[k].1 += 1;
                                }
                            }
                            report = true;
                        }
                        None => counts.unknown_sensor += 1,
                    }
                }
            }
            s = notices.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(n) = recv_msg::<MapNotice>(&tel, STAGE, "map_notices", &s) {
                    if n.version > counts.map_version {
                        if let MapSource::Remote { radius_m, .. } = opts.map {
                            refresh(&session, &map_tx, map_center, radius_m);
                            refreshing = true;
                        }
                    }
                }
            }
            r = map_rx.recv() => {
                let Some(r) = r else { break };
                refreshing = false;
                if r.version >= counts.map_version {
                    counts.map_version = r.version;
                    let changed = engine.set_map(r.planes);
                    m.map_version.set(r.version as i64);
                    m.map_planes.set(engine.map.len() as i64);
                    tracing::info!("fusion: map version {} in use (changed: {changed})", r.version);
                }
            }
            s = control.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(ControlMsg::EndOfLog) = recv_msg::<ControlMsg>(&tel, STAGE, "control", &s) {
                    if !(imu.is_empty() && gnss.is_empty() && lines.is_empty()) {
                        // inputs arrived meanwhile: take them first, then this end-of-log again
                        session.put(keys::control(&vehicle), encode(&ControlMsg::EndOfLog)).await.map_err(e)?;
                        continue;
                    }
                    engine.flush(&mut outs);
                    progress.done = true;
                    report = true;
                }
            }
            _ = stop.changed() => if *stop.borrow() { break },
        }
        for o in outs.drain(..) {
            match o {
                Output::Snapshot { state, cov } => {
                    state_pub
                        .put(encode(&FusionStateMsg::from_filter(&state, &cov)))
                        .await
                        .map_err(e)?;
                    tel.published(STAGE, "fusion_state");
                    progress.snapshots += 1;
                    m.cov_trace_pos.set(cov.fixed_view::<3, 3>(0, 0).trace());
                    m.cov_trace_att.set(cov.fixed_view::<3, 3>(6, 6).trace());
                    // keep the cached region around the vehicle
                    if let MapSource::Remote {
                        radius_m,
                        refresh_m,
                    } = opts.map
                    {
                        let d =
                            (state.p_g_i.x - map_center[0]).hypot(state.p_g_i.y - map_center[1]);
                        if d > refresh_m && !refreshing {
                            map_center = [state.p_g_i.x, state.p_g_i.y];
                            refresh(&session, &map_tx, map_center, radius_m);
                            refreshing = true;
                        }
                    }
                }
                Output::Lidar {
                    report: r,
                    lines,
                    t_ns,
                    sensor,
                } => {
                    if let Some(p) = report_pubs.get(sensor as usize) {
                        let msg = report_msg(t_ns, &names[sensor as usize], &r, &lines);
                        p.put(encode(&msg)).await.map_err(e)?;
                        tel.published(STAGE, "lidar_report");
                    }
                    m.lines_extracted.inc_by(lines.len() as u64);
                    m.lines_associated.inc_by(r.associated as u64);
                    m.lines_gated_out.inc_by(r.gated_out as u64);
                    for l in &r.lines {
                        if let Some(nis) = l.nis {
                            m.lidar_nis.observe(nis);
                        }
                    }
                }
                Output::Gnss { nis, .. } => m.gnss_nis.observe(nis),
                Output::GnssRejected { .. } => m.gnss_rejected.inc(),
                _ => {}
            }
        }
        m.late_dropped
            .inc_by(engine.counts.late_dropped - m.late_dropped.get());
        if report {
            progress_pub.put(encode(&progress)).await.map_err(e)?;
        }
        tel.io
            .processing
            .with_label_values(&[STAGE])
            .observe(started.elapsed().as_secs_f64());
        if progress.done {
            break;
        }
    }
    tel.set_health(STAGE, "stopped", "");
    counts.rejected = ["imu", "gnss", "lines", "control", "map_notices"]
        .iter()
        .map(|k| tel.rejected_count(STAGE, k))
        .sum();
    counts.engine = engine.counts.clone();
    counts.snapshots = progress.snapshots;
    Ok(counts)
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
fn observe_age(m: &FusionMetrics, engine: &Engine, t_ns: TimeNs) {
    let newest = engine.newest_imu();
    if newest > TimeNs::MIN {
        m.measurement_age
            .observe(((newest - t_ns).max(0)) as f64 * 1e-9);
    }
}

/// Query the map in the background; the reply comes back on `tx`.
fn refresh(
    session: &zenoh::Session,
    tx: &tokio::sync::mpsc::Sender<MapReply>,
    center: [f64; 2],
    radius_m: f64,
) {
    let (session, tx) = (session.clone(), tx.clone());
    tokio::spawn(async move {
        match fetch_map(&session, center, radius_m).await {
            Ok(r) => {
                let _ = tx.send(r).await;
            }
            Err(err) => tracing::warn!("fusion: map refresh failed: {err}"),
        }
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
