//! End-to-end latency of the propagator path: an `ImuMsg` published → the `NavMsg` for that
//! sample received, on one clock (the measuring process's). The propagator runs in this
//! process (sharing its session, as in `lidar-ins run`) or in another process (`lidar-ins
//! propagator`) reached over loopback TCP.

use crate::msg::{encode, keys, FusionStateMsg, ImuMsg, NavMsg};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;

#[derive(Debug, Clone, serde::Serialize)]
pub struct LatencyReport {
    pub setup: String,
    pub rate_hz: f64,
    pub samples: usize,
    pub lost: usize,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

/// Publish `n` IMU samples at `rate_hz` (after a base snapshot and `warmup` samples) and time
/// each one's navigation state.
pub async fn measure(
    session: &zenoh::Session,
    vehicle: &keys::Name,
    setup: &str,
    n: usize,
    warmup: usize,
    rate_hz: f64,
) -> anyhow::Result<LatencyReport> {
    let e = |e: zenoh::Error| anyhow::anyhow!(e);
    // this stands in for fusion (its snapshots): the propagator takes snapshots only while a
    // fusion is alive
    let _fusion = super::declare_alive(session, vehicle, super::fusion::STAGE).await?;
    let got: Arc<Mutex<HashMap<i64, Instant>>> = Default::default();
    let sink = got.clone();
    // a callback subscriber: timestamps on Zenoh's delivery thread, no scheduler in the way
    let _sub = session
        .declare_subscriber(keys::nav(vehicle))
        .callback(move |s| {
            let now = Instant::now();
            if let Ok(m) = crate::msg::decode::<NavMsg>(&s.payload().to_bytes()) {
                sink.lock().expect("lock").insert(m.t_ns, now);
            }
        })
        .await
        .map_err(e)?;
    let imu = session
        .declare_publisher(keys::imu(vehicle))
        .congestion_control(CongestionControl::Block)
        .express(true)
        .await
        .map_err(e)?;
    let base = crate::ins::NavState {
        t_ns: 0,
        p_g_i: Default::default(),
        v_g_i: Default::default(),
        q_g_i: Default::default(),
        b_a: Default::default(),
        b_g: Default::default(),
    };
    let p0 = crate::ins::error_model::Mat15::identity() * 1e-4;
    let period_ns = (1e9 / rate_hz) as i64;
    let mut sent: Vec<(i64, Instant)> = Vec::with_capacity(n);
    let start = tokio::time::Instant::now();
    for k in 0..(warmup + n) as i64 {
        if k % 20 == 0 {
            // a fusion snapshot now and then, as fusion does, at a past sample
            let mut b = base;
            b.t_ns = (k - 10).max(0) * period_ns;
            session
                .put(
                    keys::fusion_state(vehicle),
                    encode(&FusionStateMsg::from_filter(
                        &b,
                        &p0,
                        crate::msg::Integrity::Fused,
                    )),
                )
                .await
                .map_err(e)?;
        }
        tokio::time::sleep_until(start + Duration::from_nanos((k * period_ns) as u64)).await;
        let m = ImuMsg {
            t_ns: k * period_ns,
            gyro: [0.0; 3],
            accel: [0.0, 0.0, -9.80665],
        };
        let bytes = encode(&m);
        let t = Instant::now();
        imu.put(bytes).await.map_err(e)?;
        if k as usize >= warmup {
            sent.push((m.t_ns, t));
        }
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let got = got.lock().expect("lock");
    let mut lat: Vec<f64> = sent
        .iter()
        .filter_map(|(t, at)| {
            got.get(t)
                .map(|r| r.duration_since(*at).as_secs_f64() * 1e6)
        })
        .collect();
    lat.sort_by(|a, b| a.total_cmp(b));
    if lat.is_empty() {
        return Err(anyhow::anyhow!(
            "no navigation state came back (is the propagator running?)"
        ));
    }
    let pct = |q: f64| crate::stats::percentile(&lat, q);
    Ok(LatencyReport {
        setup: setup.into(),
        rate_hz,
        samples: lat.len(),
        lost: sent.len() - lat.len(),
        p50_us: pct(0.5),
        p90_us: pct(0.9),
        p99_us: pct(0.99),
        max_us: *lat.last().expect("non-empty"),
    })
}
