//! Extractor stage: `ScanMsg` of one shard in, `LinesMsg` out, one per scan.

use super::telemetry::ExtractorMetrics;
use super::telemetry::HealthStatus;
use super::{recv_msg, Ctx, Sub};
use crate::fusion::deskew::Sweep;
use crate::lidar::noise_check::CHECK_EVERY;
use crate::lidar::Extractor;
use crate::log::LidarConfig;
use crate::msg::{encode, keys, LineMsg, LinesMsg, ScanMsg};
use rand::{Rng, SeedableRng};
use std::collections::HashMap;
use zenoh::qos::CongestionControl;

/// Counters of one worker.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct ExtractorCounts {
    pub scans: u64,
    pub rejected: u64,
    pub unknown_sensor: u64,
    /// Scans of this shard that never arrived (`service::gaps`).
    pub missing: u64,
}

/// Fault injection for tests of delay tolerance: hold each output back by a random delay up to
/// `max_delay_ms` (so outputs also reorder). 0: none.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct InjectDelay {
    pub max_delay_ms: u64,
    pub seed: u64,
}

pub fn stage_name(shard: u32) -> String {
    format!("extractor-{shard}")
}

/// Run extractor worker `shard` until `stop` turns true. `metrics` is shared by the workers of
/// one process.
pub async fn run(
    ctx: Ctx,
    lidars: Vec<LidarConfig>,
    shard: u32,
    metrics: std::sync::Arc<ExtractorMetrics>,
    inject: InjectDelay,
) -> anyhow::Result<ExtractorCounts> {
    let Ctx {
        session,
        vehicle,
        telemetry: tel,
        mut stop,
    } = ctx;
    let stage = stage_name(shard);
    let e = |e: zenoh::Error| anyhow::anyhow!(e);
    let sub: Sub =
        super::subscribe(&session, keys::scan_shard_all_sensors(&vehicle, shard)).await?;
    let mut extractors: HashMap<String, Extractor> = HashMap::new();
    for l in &lidars {
        extractors.insert(
            l.name.clone(),
            Extractor::new(l.extractor.clone()).map_err(anyhow::Error::msg)?,
        );
    }
    let mut publishers = HashMap::new();
    for l in &lidars {
        let name = keys::Name::new(&l.name).map_err(anyhow::Error::msg)?;
        // Lines must not be lost (Block), so they travel at their own priority: a blocked push
        // holds its link's queue of that priority (up to Zenoh's `wait_before_close`, 5 s),
        // and at `Data` it held up every sensor stream a router forwards over that link — the
        // IMU to the propagator beside it stalled 4.9 s when fusion's computer was cut off
        // (tests/deploy.rs, the A ↔ B partition).
        let p = session
            .declare_publisher(keys::lines(&vehicle, &name))
            .congestion_control(CongestionControl::Block)
            .priority(zenoh::qos::Priority::DataLow)
            .await
            .map_err(e)?;
        publishers.insert(l.name.clone(), std::sync::Arc::new(p));
    }
    // alive once subscribed and publishing: a source waiting for the token loses no scan
    let _token = super::declare_alive(&session, &vehicle, &stage).await?;
    tel.set_health(&stage, HealthStatus::Ok, format!("shard {shard}"));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(inject.seed ^ shard as u64);
    let mut counts = ExtractorCounts::default();
    let mut lines = Vec::new();
    let mut gaps: HashMap<String, super::gaps::StepGaps> = HashMap::new();
    let mut noise_warned: HashMap<String, bool> = HashMap::new();
    loop {
        tokio::select! {
            s = sub.recv_async() => {
                let Ok(sample) = s else { break };
                let started = std::time::Instant::now();
                let Some(msg) = recv_msg::<ScanMsg>(&tel, &stage, "scan", &sample) else {
                    counts.rejected += 1;
                    continue;
                };
                let (Some(ex), Some(publ)) = (extractors.get_mut(&msg.sensor), publishers.get(&msg.sensor)) else {
                    counts.unknown_sensor += 1;
                    tracing::warn!("{stage}: scan of unknown sensor {}", msg.sensor);
                    continue;
                };
                let missing = gaps.entry(msg.sensor.clone()).or_default().observe_seq(msg.seq);
                counts.missing += missing;
                tel.missing(&stage, "scan", missing);
                let scan = msg.to_scan();
                let oc = ex.extract(&scan, &mut lines);
                counts.scans += 1;
                if counts.scans % CHECK_EVERY == 1 {
                    let warned = noise_warned.entry(msg.sensor.clone()).or_default();
                    report_noise(&metrics, &stage, &msg.sensor, ex, warned);
                }
                metrics.lines.with_label_values(&[&stage]).inc_by(lines.len() as u64);
                metrics.invalid_returns.with_label_values(&[&stage]).inc_by(oc.invalid.total() as u64);
                let out = encode(&LinesMsg { t_ns: msg.t_ns, seq: msg.seq, sensor: msg.sensor.clone(), lines: lines.iter().map(LineMsg::from_line).collect(), valid: oc.valid, invalid: oc.invalid.total(), sweep: Sweep::of(&scan) });
                tel.io.processing.with_label_values(&[&stage]).observe(started.elapsed().as_secs_f64());
                if inject.max_delay_ms > 0 {
                    let delay = std::time::Duration::from_micros(rng.random_range(0..=inject.max_delay_ms * 1000));
                    let publ = publ.clone();
                    tokio::spawn(async move {
                        tokio::time::sleep(delay).await;
                        if let Err(err) = publ.put(out).await {
                            tracing::warn!("delayed lines lost: {err}");
                        }
                    });
                } else {
                    publ.put(out).await.map_err(e)?;
                }
                tel.published(&stage, "lines");
            }
            _ = stop.changed() => if *stop.borrow() { break },
        }
    }
    tel.set_health(&stage, HealthStatus::Stopped, "");
    Ok(counts)
}

/// The noise model in `/metrics`; a warning when a configured σ_R turns out wrong (once until
/// it is right again: the check moves slowly, so the log is not flooded).
fn report_noise(
    metrics: &ExtractorMetrics,
    stage: &str,
    sensor: &str,
    ex: &Extractor,
    warned: &mut bool,
) {
    let model = ex.range_noise();
    for (lo, s) in model.bin_lower_m.iter().zip(model.sigma_m) {
        let octave = format!("{lo}");
        metrics
            .sigma_range
            .with_label_values(&[stage, sensor, &octave])
            .set(s);
    }
    let Some(check) = ex.noise_check().map(|c| c.report()) else {
        return;
    };
    let labels = [stage, sensor];
    metrics
        .noise_mismatch
        .with_label_values(&labels)
        .set(check.verdict.factor());
    if let Some(s) = check.fitted_sigma_m {
        metrics.sigma_range_fitted.with_label_values(&labels).set(s);
    }
    let mismatch = check.verdict.is_mismatch();
    if mismatch && !*warned {
        tracing::warn!("{stage}: lidar '{sensor}': {check}");
    }
    *warned = mismatch;
}
