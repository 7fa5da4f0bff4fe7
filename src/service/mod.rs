//! The service: stages as async tasks over Zenoh. Each stage only wires messages (`msg`) to the
//! pure core; no maths lives here.
//!
//! - [`extractor`]: scans of one shard in, lines out (N workers share a vehicle's scans).
//! - [`fusion`]: IMU, GNSS and lines in, the engine on a delayed horizon, snapshots and progress out.
//! - [`source`]: replays a log, pacing itself on fusion's progress so that any speed is exact.

pub mod extractor;
pub mod fusion;
pub mod source;

use crate::conventions::TimeNs;

/// Where a stage's Zenoh session listens and connects (peer mode, multicast scouting off).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ZenohOpts {
    pub listen: Vec<String>,
    pub connect: Vec<String>,
}

impl ZenohOpts {
    /// A peer on an ephemeral loopback port, for in-process runs and tests.
    pub fn loopback() -> Self {
        ZenohOpts {
            listen: vec!["tcp/127.0.0.1:0".into()],
            connect: vec![],
        }
    }
}

/// Open a peer session on the given endpoints with multicast and gossip scouting off.
pub async fn open_session(opts: &ZenohOpts) -> Result<zenoh::Session, String> {
    let cfg = serde_json::json!({
        "mode": "peer",
        "listen": { "endpoints": opts.listen },
        "connect": { "endpoints": opts.connect },
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
    });
    let cfg =
        zenoh::Config::from_json5(&cfg.to_string()).map_err(|e| format!("zenoh config: {e}"))?;
    zenoh::open(cfg)
        .await
        .map_err(|e| format!("zenoh open: {e}"))
}

/// Depth of every subscriber queue. A replay paces itself on fusion's progress, so at most a
/// second or so of IMU samples is ever queued; the depth keeps a publisher's blocking delivery
/// (congestion control `Block`) from ever stalling a runtime thread.
pub const QUEUE: usize = 65_536;

/// How long a replay waits for the pipeline before giving up (a stage is missing).
pub const PROGRESS_TIMEOUT_NS: TimeNs = 20_000_000_000;

/// Everything in one process over one shared loopback session: fusion, `workers` extractor
/// workers, a recorder of fusion's snapshots, and the replay source. Returns the snapshots as
/// trajectory rows.
pub async fn run_pipeline(
    opts: &ZenohOpts,
    vehicle: &crate::msg::keys::Name,
    header: &crate::log::Header,
    records: &[crate::log::Record],
    workers: u32,
    window_ns: TimeNs,
    snapshot_every_ns: TimeNs,
) -> Result<Vec<crate::replay::Row>, String> {
    use crate::msg::{decode, keys, FusionStateMsg};
    let session = open_session(opts).await?;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let (count_tx, mut count_rx) = tokio::sync::oneshot::channel::<u64>();
    let sub = session
        .declare_subscriber(keys::fusion_state(vehicle))
        .with(zenoh::handlers::FifoChannel::new(QUEUE))
        .await
        .map_err(|e| e.to_string())?;
    // the recorder drains fusion's snapshots as they come, until it has all of them
    let recorder = tokio::spawn(async move {
        let mut rows = Vec::new();
        let mut target: Option<u64> = None;
        loop {
            if target.is_some_and(|n| rows.len() as u64 >= n) {
                return Ok::<_, String>(rows);
            }
            tokio::select! {
                s = sub.recv_async() => {
                    let s = s.map_err(|e| e.to_string())?;
                    let m: FusionStateMsg = decode(&s.payload().to_bytes()).map_err(|e| e.to_string())?;
                    let (x, p) = m.to_filter();
                    rows.push(crate::replay::Row::of(&x, &p));
                }
                n = &mut count_rx, if target.is_none() => target = Some(n.map_err(|e| e.to_string())?),
            }
        }
    });
    let fusion = tokio::spawn(fusion::run(
        session.clone(),
        vehicle.clone(),
        header.clone(),
        window_ns,
        snapshot_every_ns,
        stop_rx.clone(),
    ));
    let mut extractors = Vec::new();
    for w in 0..workers.max(1) {
        extractors.push(tokio::spawn(extractor::run(
            session.clone(),
            vehicle.clone(),
            header.lidars.clone(),
            w,
            stop_rx.clone(),
        )));
    }
    // let every subscriber come up before the first message
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    let replayed = source::replay(
        &session,
        vehicle,
        header,
        records,
        workers.max(1),
        window_ns,
    )
    .await;
    if replayed.is_err() {
        let _ = stop_tx.send(true);
    }
    let fusion_counts = fusion.await.map_err(|e| e.to_string())?;
    let _ = stop_tx.send(true);
    for x in extractors {
        x.await.map_err(|e| e.to_string())??;
    }
    replayed?;
    let fc = fusion_counts?;
    let _ = count_tx.send(fc.snapshots);
    let rows = tokio::time::timeout(std::time::Duration::from_secs(20), recorder)
        .await
        .map_err(|_| "snapshots went missing".to_string())?
        .map_err(|e| e.to_string())??;
    session.close().await.map_err(|e| e.to_string())?;
    Ok(rows)
}
