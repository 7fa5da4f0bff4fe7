//! Extractor stage: `ScanMsg` of one shard in, `LinesMsg` out, one per scan.

use crate::lidar::Extractor;
use crate::log::LidarConfig;
use crate::msg::{decode, encode, keys, LineMsg, LinesMsg, ScanMsg};
use std::collections::HashMap;
use tokio::sync::watch;
use zenoh::qos::CongestionControl;

/// Counters of one worker.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct ExtractorCounts {
    pub scans: u64,
    pub decode_failures: u64,
    pub unknown_sensor: u64,
}

/// Run extractor worker `shard` until `stop` turns true.
pub async fn run(
    session: zenoh::Session,
    vehicle: keys::Name,
    lidars: Vec<LidarConfig>,
    shard: u32,
    mut stop: watch::Receiver<bool>,
) -> Result<ExtractorCounts, String> {
    let sub = session
        .declare_subscriber(keys::scan_shard_all_sensors(&vehicle, shard))
        .with(zenoh::handlers::FifoChannel::new(super::QUEUE))
        .await
        .map_err(|e| e.to_string())?;
    let mut extractors: HashMap<String, Extractor> = HashMap::new();
    for l in &lidars {
        extractors.insert(l.name.clone(), Extractor::new(l.extractor.clone())?);
    }
    let mut publishers = HashMap::new();
    for l in &lidars {
        let name = keys::Name::new(&l.name).map_err(|e| e.to_string())?;
        let p = session
            .declare_publisher(keys::lines(&vehicle, &name))
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(|e| e.to_string())?;
        publishers.insert(l.name.clone(), p);
    }
    let mut counts = ExtractorCounts::default();
    let mut lines = Vec::new();
    loop {
        tokio::select! {
            s = sub.recv_async() => {
                let Ok(sample) = s else { break };
                let msg: ScanMsg = match decode(&sample.payload().to_bytes()) {
                    Ok(m) => m,
                    Err(e) => {
                        counts.decode_failures += 1;
                        tracing::warn!("extractor {shard}: dropped a scan: {e}");
                        continue;
                    }
                };
                let (Some(ex), Some(publ)) = (extractors.get_mut(&msg.sensor), publishers.get(&msg.sensor)) else {
                    counts.unknown_sensor += 1;
                    continue;
                };
                let oc = ex.extract(&msg.to_scan(), &mut lines);
                counts.scans += 1;
                let out = LinesMsg { t_ns: msg.t_ns, seq: msg.seq, sensor: msg.sensor.clone(), lines: lines.iter().map(LineMsg::from_line).collect(), valid: oc.valid, invalid: oc.invalid.total() };
                publ.put(encode(&out)).await.map_err(|e| e.to_string())?;
            }
            _ = stop.changed() => if *stop.borrow() { break },
        }
    }
    Ok(counts)
}
