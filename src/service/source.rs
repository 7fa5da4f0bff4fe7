//! Sources of a vehicle's raw data. [`replay`] publishes a log's IMU, GNSS and scans in time
//! order and waits on fusion's progress so that a replay at any speed gives exactly the offline
//! result (back-pressure on the pipeline). [`live`] publishes on the sensors' own clock (real
//! time, or `speed`× faster) and waits for nobody, as a vehicle does: there the fusion window
//! decides what is late.

use super::PROGRESS_TIMEOUT_NS;
use crate::conventions::TimeNs;
use crate::log::{Header, Record};
use crate::msg::{
    decode, encode, keys, ControlMsg, GnssMsg, ImuMsg, OdomMsg, ProgressMsg, ScanMsg,
};
use std::collections::VecDeque;
use std::time::Duration;
use zenoh::qos::CongestionControl;

/// Replay `records` to `workers` extractor shards; returns once fusion reported `done`.
pub async fn replay(
    session: &zenoh::Session,
    vehicle: &keys::Name,
    header: &Header,
    records: &[Record],
    workers: u32,
    window_ns: TimeNs,
) -> anyhow::Result<()> {
    let e = |e: zenoh::Error| anyhow::anyhow!(e);
    let progress = session
        .declare_subscriber(keys::fusion_progress(vehicle))
        .with(zenoh::handlers::FifoChannel::new(super::QUEUE))
        .await
        .map_err(e)?;
    let Pubs {
        truth: truth_pub,
        imu: imu_pub,
        gnss: gnss_pub,
        odom: odom_pub,
        scans: scan_pubs,
        names,
    } = publishers(session, vehicle, header, workers, false).await?;
    let mut seq = vec![0u64; names.len()];
    let mut gnss_seq = 0u64;
    let mut latest: Option<ProgressMsg> = None;
    // What fusion must have received before IMU may run past its time plus half the window:
    // then fusion's horizon (newest IMU − window) never passes a measurement still in flight,
    // while several scans are extracted at once.
    let margin = window_ns / 2;
    let mut outstanding: VecDeque<(TimeNs, Awaited)> = VecDeque::new();
    for r in records {
        match r {
            Record::Imu(s) => {
                while let Some((t, a)) = outstanding.front() {
                    if *t > s.t_ns - margin {
                        break;
                    }
                    let a = a.clone();
                    wait_for(&progress, &mut latest, |p| a.met(p)).await?;
                    outstanding.pop_front();
                }
                imu_pub.put(encode(&ImuMsg::from(s))).await.map_err(e)?
            }
            Record::Truth(t) => truth_pub.put(encode(&truth_msg(t))).await.map_err(e)?,
            Record::Gnss(g) => {
                gnss_seq += 1;
                let m = GnssMsg::from_fix(g, gnss_seq);
                gnss_pub.put(encode(&m)).await.map_err(e)?;
                outstanding.push_back((g.t_ns, Awaited::Gnss(g.t_ns)));
            }
            Record::Odom(w) => {
                odom_pub.put(encode(&OdomMsg::from(w))).await.map_err(e)?;
                outstanding.push_back((w.t_ns, Awaited::Odom(w.t_ns)));
            }
            Record::Scan { sensor, scan } => {
                let k = *sensor as usize;
                if k >= names.len() {
                    continue;
                }
                seq[k] += 1;
                let s = seq[k];
                let shard = (s % workers.max(1) as u64) as usize;
                scan_pubs[k][shard]
                    .put(encode(&ScanMsg::from_scan(scan, s)))
                    .await
                    .map_err(e)?;
                outstanding
                    .push_back((scan.t_ns, Awaited::Lines(names[k].as_str().to_string(), s)));
            }
            _ => {}
        }
    }
    while let Some((_, a)) = outstanding.pop_front() {
        wait_for(&progress, &mut latest, |p| a.met(p)).await?;
    }
    session
        .put(keys::control(vehicle), encode(&ControlMsg::EndOfLog))
        .await
        .map_err(e)?;
    wait_for(&progress, &mut latest, |p| p.done).await
}

/// Publishers of a vehicle's raw streams.
struct Pubs {
    truth: zenoh::pubsub::Publisher<'static>,
    imu: zenoh::pubsub::Publisher<'static>,
    gnss: zenoh::pubsub::Publisher<'static>,
    odom: zenoh::pubsub::Publisher<'static>,
    scans: Vec<Vec<zenoh::pubsub::Publisher<'static>>>,
    names: Vec<keys::Name>,
}

/// `live`: publishing on the records' own clock, as sensors do. A sensor cannot wait for a
/// consumer, so its streams drop what a full queue cannot take (`CongestionControl::Drop`):
/// with `Block`, a link whose peer had vanished (computer B cut off, before Zenoh's lease
/// closes the link) held the router's whole link from the source, and the propagator beside
/// it heard no IMU for 5 s (tests/deploy.rs, the A ↔ B partition). A paced replay, which
/// must lose nothing, blocks.
async fn publishers(
    session: &zenoh::Session,
    vehicle: &keys::Name,
    header: &Header,
    workers: u32,
    live: bool,
) -> anyhow::Result<Pubs> {
    let e = |e: zenoh::Error| anyhow::anyhow!(e);
    let cc = if live {
        CongestionControl::Drop
    } else {
        CongestionControl::Block
    };
    let imu = session
        .declare_publisher(keys::imu(vehicle))
        .congestion_control(cc)
        .express(live)
        .await
        .map_err(e)?;
    let gnss = session
        .declare_publisher(keys::gnss(vehicle))
        .congestion_control(cc)
        .await
        .map_err(e)?;
    let odom = session
        .declare_publisher(keys::odom(vehicle))
        .congestion_control(cc)
        .await
        .map_err(e)?;
    let names: Vec<keys::Name> = header
        .lidars
        .iter()
        .map(|l| keys::Name::new(&l.name))
        .collect::<Result<_, _>>()
        .map_err(anyhow::Error::msg)?;
    let mut scans = Vec::new();
    for n in &names {
        let mut shards = Vec::new();
        for w in 0..workers.max(1) {
            shards.push(
                session
                    .declare_publisher(keys::scan(vehicle, n, w))
                    .congestion_control(cc)
                    .await
                    .map_err(e)?,
            );
        }
        scans.push(shards);
    }
    let truth = session
        .declare_publisher(keys::truth(vehicle))
        .congestion_control(CongestionControl::Drop)
        .await
        .map_err(e)?;
    Ok(Pubs {
        truth,
        imu,
        gnss,
        odom,
        scans,
        names,
    })
}

/// Publish `records` on their own clock, `speed`× real time, then — once the fusion window
/// has passed, so measurements still in flight count — an end-of-log; stops early when `stop`
/// turns true. Scan `seq` of a sensor goes to shard `seq mod workers`.
#[allow(clippy::too_many_arguments)]
pub async fn live(
    session: &zenoh::Session,
    vehicle: &keys::Name,
    header: &Header,
    records: &[Record],
    workers: u32,
    speed: f64,
    window_ns: TimeNs,
    mut stop: tokio::sync::watch::Receiver<bool>,
) -> anyhow::Result<u64> {
    let e = |e: zenoh::Error| anyhow::anyhow!(e);
    let pubs = publishers(session, vehicle, header, workers, true).await?;
    let t0 = records.iter().find_map(record_time).unwrap_or(0);
    let start = tokio::time::Instant::now();
    let mut seq = vec![0u64; pubs.names.len()];
    let mut gnss_seq = 0u64;
    let mut sent = 0u64;
    for r in records {
        let Some(t) = record_time(r) else { continue };
        let due =
            start + Duration::from_secs_f64((crate::conventions::dt_s(t0, t) / speed).max(0.0));
        if due > tokio::time::Instant::now() {
            tokio::select! {
                _ = tokio::time::sleep_until(due) => {}
                _ = stop.changed() => if *stop.borrow() { return Ok(sent) },
            }
        }
        match r {
            Record::Imu(s) => pubs.imu.put(encode(&ImuMsg::from(s))).await.map_err(e)?,
            Record::Gnss(g) => {
                gnss_seq += 1;
                let m = GnssMsg::from_fix(g, gnss_seq);
                pubs.gnss.put(encode(&m)).await.map_err(e)?
            }
            Record::Odom(w) => pubs.odom.put(encode(&OdomMsg::from(w))).await.map_err(e)?,
            Record::Truth(t) => pubs.truth.put(encode(&truth_msg(t))).await.map_err(e)?,
            Record::Scan { sensor, scan } => {
                let k = *sensor as usize;
                if k >= pubs.names.len() {
                    continue;
                }
                seq[k] += 1;
                let shard = (seq[k] % workers.max(1) as u64) as usize;
                pubs.scans[k][shard]
                    .put(encode(&ScanMsg::from_scan(scan, seq[k])))
                    .await
                    .map_err(e)?;
            }
            _ => continue,
        }
        sent += 1;
    }
    tokio::time::sleep(Duration::from_secs_f64(
        crate::conventions::ns_to_s(window_ns) / speed,
    ))
    .await;
    session
        .put(keys::control(vehicle), encode(&ControlMsg::EndOfLog))
        .await
        .map_err(e)?;
    Ok(sent)
}

/// The true state on the wire (σ = 0), for the live view.
pub fn truth_msg(t: &crate::log::Truth) -> crate::msg::NavMsg {
    crate::msg::NavMsg {
        t_ns: t.t_ns,
        p_g_i: t.p_g_i.into(),
        v_g_i: t.v_g_i.into(),
        q_g_i: crate::msg::quat_to_wire(&t.q_g_i),
        sigma_p: [0.0; 3],
        sigma_v: [0.0; 3],
        sigma_att: [0.0; 3],
        base_t_ns: t.t_ns,
        status: crate::msg::NavStatus::Fused,
        integrity: crate::msg::Integrity::Fused,
    }
}

fn record_time(r: &Record) -> Option<TimeNs> {
    match r {
        Record::Truth(t) => Some(t.t_ns),
        Record::Imu(s) => Some(s.t_ns),
        Record::Gnss(g) => Some(g.t_ns),
        Record::Odom(w) => Some(w.t_ns),
        Record::Scan { scan, .. } => Some(scan.t_ns),
        _ => None,
    }
}

/// A receipt fusion must report.
#[derive(Debug, Clone)]
enum Awaited {
    Gnss(TimeNs),
    Odom(TimeNs),
    Lines(String, u64),
}

impl Awaited {
    fn met(&self, p: &ProgressMsg) -> bool {
        match self {
            Awaited::Gnss(t) => p.gnss_t_ns >= *t,
            Awaited::Odom(t) => p.odom_t_ns >= *t,
            Awaited::Lines(n, s) => p.lines_seq.iter().any(|(m, q)| m == n && q >= s),
        }
    }
}

type Sub = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

async fn wait_for(
    sub: &Sub,
    latest: &mut Option<ProgressMsg>,
    ok: impl Fn(&ProgressMsg) -> bool,
) -> anyhow::Result<()> {
    if latest.as_ref().is_some_and(&ok) {
        return Ok(());
    }
    let deadline = Duration::from_nanos(PROGRESS_TIMEOUT_NS as u64);
    loop {
        let s = tokio::time::timeout(deadline, sub.recv_async())
            .await
            .map_err(|_| {
                anyhow::anyhow!(
                    "the pipeline stopped making progress (is fusion or an extractor missing?)"
                )
            })?
            .map_err(anyhow::Error::msg)?;
        if let Ok(p) = decode::<ProgressMsg>(&s.payload().to_bytes()) {
            let good = ok(&p);
            *latest = Some(p);
            if good {
                return Ok(());
            }
        }
    }
}
