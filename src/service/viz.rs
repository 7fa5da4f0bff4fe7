//! The `viz` stage: subscribes to a vehicle's messages over Zenoh (so it runs on any machine
//! that reaches the vehicle), feeds the pure view model (`crate::viz`) and pushes a frame to
//! every browser at `push_hz` over server-sent events. Browsers are fed from a broadcast
//! channel: a slow one skips frames and never slows the service. A newly opened page first
//! gets the bounded history (`HISTORY_*`), then the live frames.

use super::map_client::fetch_map;
use super::telemetry::HealthStatus;
use super::{recv_msg, Ctx, RingSub};
use crate::msg::{
    keys, FusionStateMsg, GnssMsg, LidarReportMsg, LinesMsg, MapNotice, NavMsg, ScanMsg,
};
use crate::viz::{Frame, ViewConfig, ViewModel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

pub const STAGE: &str = "viz";
/// Bounded history a newly opened page starts from (10 minutes of snapshots at 10 Hz).
pub const HISTORY_TRACK: usize = 6000;
pub const HISTORY_RESIDUALS: usize = 20_000;

/// What the HTTP side shares with the stage.
#[derive(Clone)]
pub struct VizHub {
    tx: tokio::sync::broadcast::Sender<Arc<str>>,
    history: Arc<Mutex<Frame>>,
}

impl Default for VizHub {
    fn default() -> Self {
        Self::new()
    }
}

impl VizHub {
    pub fn new() -> Self {
        VizHub {
            tx: tokio::sync::broadcast::channel(16).0,
            history: Default::default(),
        }
    }

    /// The history as one frame (what a newly opened page starts from).
    pub fn history(&self) -> Frame {
        self.history.lock().expect("history lock").clone()
    }

    fn push(&self, f: &Frame) {
        {
            let mut h = self.history.lock().expect("history lock");
            h.seq = f.seq;
            h.lidar = f.lidar.clone();
            h.track.extend(f.track.iter().cloned());
            cap(&mut h.track, HISTORY_TRACK);
            h.residuals.extend(f.residuals.iter().cloned());
            cap(&mut h.residuals, HISTORY_RESIDUALS);
            h.truth.extend(f.truth.iter().cloned());
            cap(&mut h.truth, HISTORY_TRACK);
            h.gnss.extend(f.gnss.iter().cloned());
            cap(&mut h.gnss, HISTORY_TRACK);
            if f.nav.is_some() {
                h.nav = f.nav;
            }
            if f.map.is_some() {
                h.map = f.map.clone();
            }
            h.gnss_silent_s = f.gnss_silent_s;
            h.stages = f.stages.clone();
        }
        let json: Arc<str> = serde_json::to_string(f).expect("frames serialize").into();
        // no receivers (no page open) is fine
        let _ = self.tx.send(json);
    }

    /// Routes: `/` and `/viz` (the page), `/viz/figures.json` (the plot definitions shared
    /// with `lidar-ins report`), `/viz/history.json`, `/viz/events` (server-sent events).
    pub fn router(&self) -> axum::Router {
        use axum::response::sse::{Event, KeepAlive, Sse};
        use axum::routing::get;
        use futures_util::StreamExt;
        let page = || async { axum::response::Html(crate::viz::PAGE) };
        let (h1, h2) = (self.clone(), self.clone());
        axum::Router::new()
            .route("/", get(page))
            .route("/viz", get(page))
            .route(
                "/viz/figures.json",
                get(|| async { axum::Json(crate::report::figures::layouts()) }),
            )
            .route(
                "/viz/history.json",
                get(move || {
                    let h = h1.clone();
                    async move { axum::Json(h.history()) }
                }),
            )
            .route(
                "/viz/events",
                get(move || {
                    let rx = h2.tx.subscribe();
                    async move {
                        let stream = tokio_stream::wrappers::BroadcastStream::new(rx).filter_map(
                            |m| async move {
                                // a lagging browser skips what it missed
                                m.ok().map(|j| {
                                    Ok::<_, std::convert::Infallible>(Event::default().data(&*j))
                                })
                            },
                        );
                        Sse::new(stream).keep_alive(KeepAlive::default())
                    }
                }),
            )
    }
}

/// Keep the newest `n` of `v`.
fn cap<T>(v: &mut Vec<T>, n: usize) {
    if v.len() > n {
        v.drain(..v.len() - n);
    }
}

fn count(rates: &mut std::collections::BTreeMap<&'static str, u64>, k: &'static str) {
    *rates.entry(k).or_default() += 1;
}

/// Run the view of `ctx.vehicle` until `stop`, pushing `push_hz` frames a second.
pub async fn run(ctx: Ctx, hub: VizHub, push_hz: f64) -> anyhow::Result<()> {
    let Ctx {
        session,
        vehicle,
        telemetry: tel,
        mut stop,
    } = ctx;
    let _token = super::declare_alive(&session, &vehicle, STAGE).await?;
    let ring = |k: String, n: usize| super::subscribe_ring(&session, k, n);
    let scans: RingSub = ring(keys::scan_all(&vehicle), 64).await?;
    let lines: RingSub = ring(keys::lines_all(&vehicle), 64).await?;
    let reports: RingSub = ring(keys::lidar_report_all(&vehicle), 64).await?;
    let states: RingSub = ring(keys::fusion_state(&vehicle), 256).await?;
    let nav: RingSub = ring(keys::nav(&vehicle), 16).await?;
    let truth: RingSub = ring(keys::truth(&vehicle), 64).await?;
    let gnss: RingSub = ring(keys::gnss(&vehicle), 64).await?;
    let notices: RingSub = ring(keys::map_notices(), 8).await?;
    let mut model = ViewModel::new(ViewConfig::default());
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / push_hz.clamp(1.0, 60.0)));
    let mut status_tick = tokio::time::interval(Duration::from_secs(1));
    let mut rates = std::collections::BTreeMap::new();
    let mut map_center: Option<[f64; 2]> = None;
    let (map_tx, mut map_rx) = tokio::sync::mpsc::channel(2);
    tel.set_health(STAGE, HealthStatus::Ok, "");
    let fetch = |c: [f64; 2]| {
        let (session, tx) = (session.clone(), map_tx.clone());
        tokio::spawn(async move {
            if let Ok(r) = fetch_map(&session, c, 3000.0).await {
                let _ = tx.send(r).await;
            }
        });
    };
    loop {
        tokio::select! {
            s = scans.recv_async() => { let Ok(s) = s else { break }; if let Some(m) = recv_msg::<ScanMsg>(&tel, STAGE, "scan", &s) { count(&mut rates, "scans"); model.on_scan(&m) } }
            s = lines.recv_async() => { let Ok(s) = s else { break }; if let Some(m) = recv_msg::<LinesMsg>(&tel, STAGE, "lines", &s) { count(&mut rates, "lines"); model.on_lines(&m) } }
            s = reports.recv_async() => { let Ok(s) = s else { break }; if let Some(m) = recv_msg::<LidarReportMsg>(&tel, STAGE, "lidar_report", &s) { count(&mut rates, "reports"); model.on_report(&m) } }
            s = states.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(m) = recv_msg::<FusionStateMsg>(&tel, STAGE, "fusion_state", &s) {
                    count(&mut rates, "snapshots");
                    if map_center.is_none() {
                        let c = [m.p_g_i[0], m.p_g_i[1]];
                        map_center = Some(c);
                        fetch(c);
                    }
                    model.on_state(&m)
                }
            }
            s = nav.recv_async() => { let Ok(s) = s else { break }; if let Some(m) = recv_msg::<NavMsg>(&tel, STAGE, "nav", &s) { count(&mut rates, "nav"); model.on_nav(&m) } }
            s = truth.recv_async() => { let Ok(s) = s else { break }; if let Some(m) = recv_msg::<NavMsg>(&tel, STAGE, "truth", &s) { model.on_truth(&m) } }
            s = gnss.recv_async() => { let Ok(s) = s else { break }; if let Some(m) = recv_msg::<GnssMsg>(&tel, STAGE, "gnss", &s) { count(&mut rates, "gnss"); model.on_gnss(&m) } }
            s = notices.recv_async() => {
                let Ok(s) = s else { break };
                if recv_msg::<MapNotice>(&tel, STAGE, "map_notices", &s).is_some() {
                    if let Some(c) = map_center { fetch(c) }
                }
            }
            r = map_rx.recv() => { if let Some(r) = r { model.on_map(r.version, &r.planes) } }
            _ = tick.tick() => {
                let f = model.frame();
                hub.push(&f);
            }
            _ = status_tick.tick() => {
                // liveliness of the vehicle's stages and the map server, rates seen here, and
                // the health of the stages in this process
                let mut alive = Vec::new();
                for key in [keys::health_all(&vehicle), keys::health_all(&keys::fleet())] {
                    if let Ok(replies) = session.liveliness().get(key).timeout(Duration::from_millis(300)).await {
                        while let Ok(r) = replies.recv_async().await {
                            if let Ok(s) = r.result() {
                                alive.push(s.key_expr().as_str().rsplit('/').next().unwrap_or("").to_string());
                            }
                        }
                    }
                }
                let health = tel.health();
                for name in alive.iter().chain(health.keys()) {
                    let h = health.get(name);
                    model.set_stage(name, serde_json::json!({
                        "alive": alive.contains(name),
                        "status": h.map(|h| h.status),
                        "detail": h.map(|h| h.detail.clone()),
                    }));
                }
                model.set_stage("viz-observed-rates-per-s", serde_json::to_value(&rates).unwrap_or_default());
                model.set_stage("rejected-in-this-process", serde_json::json!(rejected_summary(&tel)));
                rates.clear();
            }
            _ = stop.changed() => if *stop.borrow() { break },
        }
    }
    tel.set_health(STAGE, HealthStatus::Stopped, "");
    Ok(())
}

/// Late drops and refused messages of this process's stages, from its registry.
fn rejected_summary(tel: &super::telemetry::Telemetry) -> std::collections::BTreeMap<String, f64> {
    let mut out = std::collections::BTreeMap::new();
    for line in tel.render().lines() {
        for name in [
            "lins_messages_rejected_total",
            "lins_fusion_late_measurements_dropped_total",
            "lins_map_version",
        ] {
            if let Some(rest) = line.strip_prefix(name) {
                if let Some((labels, v)) = rest.rsplit_once(' ') {
                    if let Ok(v) = v.parse::<f64>() {
                        out.insert(format!("{name}{labels}"), v);
                    }
                }
            }
        }
    }
    out
}
