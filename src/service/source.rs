//! Replay source: publishes a log's IMU, GNSS and scans in time order, and after each GNSS fix
//! and each scan waits until fusion reports it received the fix or the scan's lines — so a
//! replay at any speed gives exactly the offline result (back-pressure on the pipeline).

use super::PROGRESS_TIMEOUT_NS;
use crate::conventions::TimeNs;
use crate::log::{Header, Record};
use crate::msg::{decode, encode, keys, ControlMsg, GnssMsg, ImuMsg, ProgressMsg, ScanMsg};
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
) -> Result<(), String> {
    let e = |e: zenoh::Error| e.to_string();
    let progress = session
        .declare_subscriber(keys::fusion_progress(vehicle))
        .with(zenoh::handlers::FifoChannel::new(super::QUEUE))
        .await
        .map_err(e)?;
    let imu_pub = session
        .declare_publisher(keys::imu(vehicle))
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(e)?;
    let gnss_pub = session
        .declare_publisher(keys::gnss(vehicle))
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(e)?;
    let names: Vec<keys::Name> = header
        .lidars
        .iter()
        .map(|l| keys::Name::new(&l.name))
        .collect::<Result<_, _>>()
        .map_err(|e| e.to_string())?;
    let mut scan_pubs = Vec::new();
    for n in &names {
        let mut shards = Vec::new();
        for w in 0..workers.max(1) {
            shards.push(
                session
                    .declare_publisher(keys::scan(vehicle, n, w))
                    .congestion_control(CongestionControl::Block)
                    .await
                    .map_err(e)?,
            );
        }
        scan_pubs.push(shards);
    }
    let mut seq = vec![0u64; names.len()];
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
            Record::Gnss(g) => {
                gnss_pub.put(encode(&GnssMsg::from(g))).await.map_err(e)?;
                outstanding.push_back((g.t_ns, Awaited::Gnss(g.t_ns)));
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

/// A receipt fusion must report.
#[derive(Debug, Clone)]
enum Awaited {
    Gnss(TimeNs),
    Lines(String, u64),
}

impl Awaited {
    fn met(&self, p: &ProgressMsg) -> bool {
        match self {
            Awaited::Gnss(t) => p.gnss_t_ns >= *t,
            Awaited::Lines(n, s) => p.lines_seq.iter().any(|(m, q)| m == n && q >= s),
        }
    }
}

type Sub = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

async fn wait_for(
    sub: &Sub,
    latest: &mut Option<ProgressMsg>,
    ok: impl Fn(&ProgressMsg) -> bool,
) -> Result<(), String> {
    if latest.as_ref().is_some_and(&ok) {
        return Ok(());
    }
    let deadline = Duration::from_nanos(PROGRESS_TIMEOUT_NS as u64);
    loop {
        let s = tokio::time::timeout(deadline, sub.recv_async())
            .await
            .map_err(|_| {
                "the pipeline stopped making progress (is fusion or an extractor missing?)"
                    .to_string()
            })?
            .map_err(|e| e.to_string())?;
        if let Ok(p) = decode::<ProgressMsg>(&s.payload().to_bytes()) {
            let good = ok(&p);
            *latest = Some(p);
            if good {
                return Ok(());
            }
        }
    }
}
