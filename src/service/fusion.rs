//! Fusion stage: IMU, GNSS and lines in; the engine on a delayed horizon; snapshots
//! (`FusionStateMsg`) on the snapshot grid and progress (`ProgressMsg`) out.

use crate::conventions::TimeNs;
use crate::fusion::engine::Output;
use crate::log::Header;
use crate::msg::{
    decode, encode, keys, ControlMsg, FusionStateMsg, GnssMsg, ImuMsg, LinesMsg, ProgressMsg,
};
use crate::replay::engine_for;
use tokio::sync::watch;
use zenoh::qos::CongestionControl;

#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct FusionCounts {
    pub imu: u64,
    pub gnss: u64,
    pub lines: u64,
    pub decode_failures: u64,
    pub unknown_sensor: u64,
    pub snapshots: u64,
    pub engine: crate::fusion::engine::EngineCounts,
}

/// Run fusion for the vehicle described by `header` until `stop` turns true or, after an
/// end-of-log, everything is processed.
pub async fn run(
    session: zenoh::Session,
    vehicle: keys::Name,
    header: Header,
    window_ns: TimeNs,
    snapshot_every_ns: TimeNs,
    mut stop: watch::Receiver<bool>,
) -> Result<FusionCounts, String> {
    let e = |e: zenoh::Error| e.to_string();
    let imu = session
        .declare_subscriber(keys::imu(&vehicle))
        .with(zenoh::handlers::FifoChannel::new(super::QUEUE))
        .await
        .map_err(e)?;
    let gnss = session
        .declare_subscriber(keys::gnss(&vehicle))
        .with(zenoh::handlers::FifoChannel::new(super::QUEUE))
        .await
        .map_err(e)?;
    let lines = session
        .declare_subscriber(keys::lines_all(&vehicle))
        .with(zenoh::handlers::FifoChannel::new(super::QUEUE))
        .await
        .map_err(e)?;
    let control = session
        .declare_subscriber(keys::control(&vehicle))
        .with(zenoh::handlers::FifoChannel::new(super::QUEUE))
        .await
        .map_err(e)?;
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
    let mut engine = engine_for(&header, window_ns);
    engine.snapshot_every_ns = snapshot_every_ns;
    let names: Vec<String> = header.lidars.iter().map(|l| l.name.clone()).collect();
    let mut progress = ProgressMsg {
        gnss_t_ns: TimeNs::MIN,
        lines_seq: names.iter().map(|n| (n.clone(), 0)).collect(),
        snapshots: 0,
        done: false,
    };
    // per sensor: scan numbers received above the contiguous watermark reported in progress
    let mut above: Vec<std::collections::BTreeSet<u64>> = vec![Default::default(); names.len()];
    let mut counts = FusionCounts::default();
    let mut outs = Vec::new();
    loop {
        let mut report = false;
        // biased: inputs before control, so an end-of-log never overtakes queued samples
        tokio::select! {
            biased;
            s = imu.recv_async() => {
                let Ok(s) = s else { break };
                match decode::<ImuMsg>(&s.payload().to_bytes()) {
                    Ok(m) => { counts.imu += 1; engine.push_imu((&m).into(), &mut outs) }
                    Err(err) => { counts.decode_failures += 1; tracing::warn!("fusion: bad IMU payload: {err}") }
                }
            }
            s = gnss.recv_async() => {
                let Ok(s) = s else { break };
                match decode::<GnssMsg>(&s.payload().to_bytes()) {
                    Ok(m) => { counts.gnss += 1; engine.push_gnss((&m).into()); progress.gnss_t_ns = progress.gnss_t_ns.max(m.t_ns); report = true }
                    Err(err) => { counts.decode_failures += 1; tracing::warn!("fusion: bad GNSS payload: {err}") }
                }
            }
            s = lines.recv_async() => {
                let Ok(s) = s else { break };
                match decode::<LinesMsg>(&s.payload().to_bytes()) {
                    Ok(m) => match names.iter().position(|n| *n == m.sensor) {
                        Some(k) => {
                            counts.lines += 1;
                            engine.push_lines(k as u8, m.t_ns, m.lines.iter().map(|l| l.to_line(m.t_ns)).collect());
                            // workers finish in any order: report only scans 1..=w all received
                            if m.seq > progress.lines_seq[k].1 {
                                above[k].insert(m.seq);
                                while above[k].remove(&(progress.lines_seq[k].1 + 1)) {
                                    progress.lines_seq[k].1 += 1;
                                }
                            }
                            report = true;
                        }
                        None => counts.unknown_sensor += 1,
                    },
                    Err(err) => { counts.decode_failures += 1; tracing::warn!("fusion: bad lines payload: {err}") }
                }
            }
            s = control.recv_async() => {
                let Ok(s) = s else { break };
                if let Ok(ControlMsg::EndOfLog) = decode::<ControlMsg>(&s.payload().to_bytes()) {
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
            if let Output::Snapshot { state, cov } = o {
                state_pub
                    .put(encode(&FusionStateMsg::from_filter(&state, &cov)))
                    .await
                    .map_err(e)?;
                progress.snapshots += 1;
            }
        }
        if report {
            progress_pub.put(encode(&progress)).await.map_err(e)?;
        }
        if progress.done {
            break;
        }
    }
    counts.engine = engine.counts.clone();
    counts.snapshots = progress.snapshots;
    Ok(counts)
}
