//! Telemetry of the stages: Prometheus metrics (one registry per process, every stage's metrics
//! in it) and health, served over HTTP at `/metrics` and `/health`.
//!
//! Names follow Prometheus conventions: `lins_` prefix, base units in the name, `_total` for
//! counters, histograms for latencies; the `stage` label tells the stages of one process apart.

use crate::msg::DecodeError;
use anyhow::Context as _;
use prometheus::{
    exponential_buckets, Encoder, Gauge, GaugeVec, Histogram, HistogramOpts, HistogramVec,
    IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry, TextEncoder,
};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

/// Latency buckets from 10 µs to about 2.6 s.
fn latency_buckets() -> Vec<f64> {
    exponential_buckets(1e-5, 2.0, 19).expect("valid buckets")
}

fn reg<T: prometheus::core::Collector + Clone + 'static>(r: &Registry, m: T) -> T {
    r.register(Box::new(m.clone()))
        .expect("each metric is registered once per registry");
    m
}

fn gauge_vec(r: &Registry, name: &str, help: &str, labels: &[&str]) -> GaugeVec {
    reg(
        r,
        GaugeVec::new(Opts::new(name, help), labels).expect("valid"),
    )
}

fn counter_vec(r: &Registry, name: &str, help: &str, labels: &[&str]) -> IntCounterVec {
    reg(
        r,
        IntCounterVec::new(Opts::new(name, help), labels).expect("valid metric"),
    )
}

fn counter(r: &Registry, name: &str, help: &str) -> IntCounter {
    reg(r, IntCounter::new(name, help).expect("valid metric"))
}

fn gauge(r: &Registry, name: &str, help: &str) -> Gauge {
    reg(r, Gauge::new(name, help).expect("valid metric"))
}

fn int_gauge(r: &Registry, name: &str, help: &str) -> IntGauge {
    reg(r, IntGauge::new(name, help).expect("valid metric"))
}

fn histogram(r: &Registry, name: &str, help: &str, buckets: Vec<f64>) -> Histogram {
    reg(
        r,
        Histogram::with_opts(HistogramOpts::new(name, help).buckets(buckets)).expect("valid"),
    )
}

/// Message traffic of every stage, labelled by stage and by input or output.
pub struct Io {
    pub received: IntCounterVec,
    pub rejected: IntCounterVec,
    /// Messages that never arrived, by stage and input (`service::gaps`).
    pub missing: IntCounterVec,
    /// What a router dropped, by direction, reason and message (`service::router_stats`).
    pub router_dropped: IntCounterVec,
    pub published: IntCounterVec,
    pub processing: HistogramVec,
    pub up: GaugeVec,
    pub http_unauthorized: IntCounter,
    /// The integrity status (`msg::Integrity` index: 0 initializing, 1 fused, 2 degraded,
    /// 3 lost), by stage (fusion's own, the propagator's of its base snapshot).
    pub integrity: IntGaugeVec,
    pub integrity_transitions: IntCounterVec,
}

/// When a key last logged, and how many lines it has held back since.
type Held = (Option<std::time::Instant>, u64);

/// At most one log line per key and interval; the count of what it held back goes with the
/// next line. Every refusal is still counted in the metrics.
pub struct RateLimit {
    every: std::time::Duration,
    keys: Mutex<BTreeMap<(String, String), Held>>,
}

impl RateLimit {
    pub fn new(every: std::time::Duration) -> RateLimit {
        RateLimit {
            every,
            keys: Mutex::new(BTreeMap::new()),
        }
    }

    /// `Some(held back since the last line)` when a line may be logged now.
    pub fn admit(&self, stage: &str, input: &str) -> Option<u64> {
        let now = std::time::Instant::now();
        let mut keys = self.keys.lock().expect("rate-limit lock");
        let e = keys
            .entry((stage.to_string(), input.to_string()))
            .or_insert((None, 0));
        if e.0
            .is_none_or(|last| now.duration_since(last) >= self.every)
        {
            let held = e.1;
            *e = (Some(now), 0);
            Some(held)
        } else {
            e.1 += 1;
            None
        }
    }
}

/// A stage's state of health.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HealthStatus {
    Starting,
    Ok,
    Degraded,
    Stopped,
}

/// Health of one stage, as `/health` reports it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct StageHealth {
    pub status: HealthStatus,
    pub detail: String,
}

/// The process's registry, its I/O metrics and the health of its stages.
#[derive(Clone)]
pub struct Telemetry {
    pub registry: Registry,
    pub io: Arc<Io>,
    health: Arc<Mutex<BTreeMap<String, StageHealth>>>,
    refusal_log: Arc<RateLimit>,
}

impl Default for Telemetry {
    fn default() -> Self {
        Self::new()
    }
}

impl Telemetry {
    pub fn new() -> Self {
        let r = Registry::new();
        let io = Io {
            received: counter_vec(
                &r,
                "lins_messages_received_total",
                "Messages received and decoded, by stage and input key",
                &["stage", "input"],
            ),
            rejected: counter_vec(
                &r,
                "lins_messages_rejected_total",
                "Messages that failed to decode or validate, by stage, input and reason",
                &["stage", "input", "reason"],
            ),
            missing: counter_vec(
                &r,
                "lins_messages_missing_total",
                "Messages that never arrived (gaps in a fixed-rate or numbered stream), by stage \
                 and input",
                &["stage", "input"],
            ),
            router_dropped: counter_vec(
                &r,
                "lins_router_dropped_messages_total",
                "Network messages a router dropped (Zenoh's statistics: access control, \
                 congestion, …), by direction, reason and message kind",
                &["direction", "reason", "message"],
            ),
            published: counter_vec(
                &r,
                "lins_messages_published_total",
                "Messages published, by stage and output",
                &["stage", "output"],
            ),
            processing: reg(
                &r,
                HistogramVec::new(
                    HistogramOpts::new(
                        "lins_processing_seconds",
                        "Time to process one input message, by stage",
                    )
                    .buckets(latency_buckets()),
                    &["stage"],
                )
                .expect("valid"),
            ),
            up: reg(
                &r,
                GaugeVec::new(
                    Opts::new("lins_stage_up", "1 while the stage runs, by stage"),
                    &["stage"],
                )
                .expect("valid"),
            ),
            integrity: reg(
                &r,
                IntGaugeVec::new(
                    Opts::new(
                        "lins_nav_integrity",
                        "Integrity status: 0 initializing, 1 fused, 2 degraded, 3 lost, by stage",
                    ),
                    &["stage"],
                )
                .expect("valid"),
            ),
            integrity_transitions: counter_vec(
                &r,
                "lins_nav_integrity_transitions_total",
                "Changes of the integrity status, by stage and the status entered",
                &["stage", "to"],
            ),
            http_unauthorized: counter(
                &r,
                "lins_http_requests_unauthorized_total",
                "HTTP requests refused for a missing or wrong bearer token",
            ),
        };
        Telemetry {
            registry: r,
            io: Arc::new(io),
            health: Default::default(),
            refusal_log: Arc::new(RateLimit::new(std::time::Duration::from_secs(5))),
        }
    }

    /// Count a received message.
    pub fn received(&self, stage: &str, input: &str) {
        self.io.received.with_label_values(&[stage, input]).inc();
    }

    /// Count `n` messages of an input that never arrived (none: nothing to do), logged
    /// rate-limited like a refusal: a lossy link is worth a line, not a line per message.
    pub fn missing(&self, stage: &str, input: &str, n: u64) {
        if n == 0 {
            return;
        }
        self.io.missing.with_label_values(&[stage, input]).inc_by(n);
        let key = format!("{input} (missing)");
        if let Some(held) = self.refusal_log.admit(stage, &key) {
            let more = match held {
                0 => String::new(),
                k => format!(" ({k} more gaps in the last interval)"),
            };
            tracing::warn!("{stage}: {n} message(s) on {input} never arrived{more}");
        }
    }

    /// Count and log a refused message; the stage goes on.
    pub fn rejected(&self, stage: &str, input: &str, err: &DecodeError) {
        self.io
            .rejected
            .with_label_values(&[stage, input, err.reason()])
            .inc();
        if let Some(suppressed) = self.refusal_log.admit(stage, input) {
            let more = match suppressed {
                0 => String::new(),
                n => format!(" ({n} more refused on {input} in the last interval)"),
            };
            tracing::warn!("{stage}: refused a message on {input}: {err}{more}");
        }
    }

    /// Log a refusal that is not a decoding error (counted by the caller), rate-limited per
    /// stage and input like [`Telemetry::rejected`].
    pub fn warn_limited(&self, stage: &str, input: &str, line: String) {
        if let Some(suppressed) = self.refusal_log.admit(stage, input) {
            let more = match suppressed {
                0 => String::new(),
                n => format!(" ({n} more refused on {input} in the last interval)"),
            };
            tracing::warn!("{line}{more}");
        }
    }

    pub fn published(&self, stage: &str, output: &str) {
        self.io.published.with_label_values(&[stage, output]).inc();
    }

    /// Number of refused messages of a stage's input, over every reason.
    pub fn rejected_count(&self, stage: &str, input: &str) -> u64 {
        ["malformed", "version", "invalid"]
            .iter()
            .map(|r| self.io.rejected.with_label_values(&[stage, input, r]).get())
            .sum()
    }

    pub fn set_health(&self, stage: &str, status: HealthStatus, detail: impl Into<String>) {
        let up = status != HealthStatus::Stopped;
        self.io
            .up
            .with_label_values(&[stage])
            .set(if up { 1.0 } else { 0.0 });
        let h = StageHealth {
            status,
            detail: detail.into(),
        };
        self.health
            .lock()
            .expect("health lock")
            .insert(stage.into(), h);
    }

    pub fn health(&self) -> BTreeMap<String, StageHealth> {
        self.health.lock().expect("health lock").clone()
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .expect("text encoding of gathered metrics");
        String::from_utf8(buf).expect("the text format is UTF-8")
    }
}

/// Fusion's own metrics.
pub struct FusionMetrics {
    pub late_dropped: IntCounter,
    pub lines_extracted: IntCounter,
    pub lines_associated: IntCounter,
    pub lines_gated_out: IntCounter,
    pub lines_ambiguous: IntCounter,
    /// Recoveries tried when lost: `kind` reanchor (a refused GNSS fix the LIDAR judged) or
    /// map_search; `applied` true or false.
    pub recoveries: IntCounterVec,
    pub lidar_nis: Histogram,
    pub gnss_nis: Histogram,
    pub gnss_rejected: IntCounter,
    pub cov_trace_pos: Gauge,
    pub cov_trace_att: Gauge,
    pub map_version: IntGauge,
    pub map_planes: IntGauge,
    pub map_replies_held: IntCounter,
    pub map_refetches: IntCounter,
    pub measurement_age: Histogram,
    pub evidence_lines_dropped: IntCounter,
}

impl FusionMetrics {
    pub fn register(t: &Telemetry) -> Self {
        let r = &t.registry;
        let nis = || vec![0.1, 0.5, 1.0, 2.0, 3.0, 5.0, 7.8, 10.0, 15.0, 25.0, 50.0];
        FusionMetrics {
            late_dropped: counter(
                r,
                "lins_fusion_late_measurements_dropped_total",
                "Measurements that arrived after the fusion window and were dropped",
            ),
            lines_extracted: counter(
                r,
                "lins_fusion_lines_extracted_total",
                "Extracted lines that reached the filter",
            ),
            lines_associated: counter(
                r,
                "lins_fusion_lines_associated_total",
                "Lines associated with a mapped plane and used",
            ),
            lines_gated_out: counter(
                r,
                "lins_fusion_lines_rejected_total",
                "Lines near a plane's prediction but outside the Mahalanobis gate",
            ),
            lines_ambiguous: counter(
                r,
                "lins_fusion_lines_ambiguous_total",
                "Lines two distinct mapped planes explained about equally well (not used)",
            ),
            recoveries: counter_vec(
                r,
                "lins_fusion_recoveries_total",
                "Recoveries tried while lost, by kind (reanchor, map_search) and whether applied",
                &["kind", "applied"],
            ),
            lidar_nis: histogram(
                r,
                "lins_fusion_lidar_nis",
                "Normalized innovation squared of associated lines (2 dof)",
                nis(),
            ),
            gnss_nis: histogram(
                r,
                "lins_fusion_gnss_nis",
                "Normalized innovation squared of GNSS fixes (3 dof)",
                nis(),
            ),
            gnss_rejected: counter(
                r,
                "lins_fusion_gnss_rejected_total",
                "GNSS fixes refused by the outlier gate",
            ),
            cov_trace_pos: gauge(
                r,
                "lins_fusion_position_covariance_trace_square_meters",
                "Trace of the position covariance at the latest snapshot",
            ),
            cov_trace_att: gauge(
                r,
                "lins_fusion_attitude_covariance_trace_square_radians",
                "Trace of the attitude covariance at the latest snapshot",
            ),
            map_version: int_gauge(r, "lins_fusion_map_version", "Map version in use"),
            map_planes: int_gauge(r, "lins_fusion_map_planes", "Planes in the map in use"),
            map_replies_held: counter(
                r,
                "lins_fusion_map_replies_held_total",
                "Map replies that would empty or shrink the map by more than half, held until confirmed",
            ),
            map_refetches: counter(
                r,
                "lins_fusion_map_refetches_total",
                "Map regions fetched again because a map server (re)appeared (a healed partition, a restart)",
            ),
            measurement_age: histogram(
                r,
                "lins_fusion_measurement_age_seconds",
                "Sensor time of a measurement behind the newest IMU time, at arrival",
                latency_buckets(),
            ),
            evidence_lines_dropped: counter(
                r,
                "lins_fusion_evidence_lines_dropped_total",
                "Unmatched lines left out of a pass's map evidence: its open clusters were at their bound",
            ),
        }
    }
}

/// The propagator's own metrics.
pub struct PropagatorMetrics {
    pub since_fusion: Gauge,
    pub dead_reckoning: IntGauge,
    pub rebases: IntCounterVec,
    pub sigma_horizontal: Gauge,
}

impl PropagatorMetrics {
    pub fn register(t: &Telemetry) -> Self {
        let r = &t.registry;
        PropagatorMetrics {
            since_fusion: gauge(
                r,
                "lins_propagator_since_fusion_update_seconds",
                "IMU time since the fusion snapshot the state was re-based on",
            ),
            dead_reckoning: int_gauge(
                r,
                "lins_propagator_dead_reckoning",
                "1 while fusion is silent and the state is dead reckoning",
            ),
            rebases: counter_vec(
                r,
                "lins_propagator_rebases_total",
                "Fusion snapshots handed to the propagator, by outcome",
                &["outcome"],
            ),
            sigma_horizontal: gauge(
                r,
                "lins_propagator_horizontal_sigma_meters",
                "Horizontal 1σ (root of the N and E variances) of the published state",
            ),
        }
    }
}

/// The extractor's own metrics, by worker (`stage` = `extractor-<shard>`, as on the I/O metrics).
pub struct ExtractorMetrics {
    pub lines: IntCounterVec,
    pub invalid_returns: IntCounterVec,
    /// The range-noise model in use (configured, learned or the last scan's), per octave.
    pub sigma_range: GaugeVec,
    /// With a configured σ_R: the fits' σ_R over all ranges, and the worst octave's ratio of
    /// fitted to configured (1 while settling; [`crate::lidar::noise_check`]).
    pub sigma_range_fitted: GaugeVec,
    pub noise_mismatch: GaugeVec,
}

impl ExtractorMetrics {
    pub fn register(t: &Telemetry) -> Self {
        let r = &t.registry;
        ExtractorMetrics {
            lines: counter_vec(
                r,
                "lins_extractor_lines_total",
                "Lines extracted, by worker",
                &["stage"],
            ),
            invalid_returns: counter_vec(
                r,
                "lins_extractor_invalid_returns_total",
                "Returns refused (NaN, inf, out of range) before extraction, by worker",
                &["stage"],
            ),
            sigma_range: gauge_vec(
                r,
                "lins_extractor_sigma_range_m",
                "Range noise sigma the extractor uses, by worker, sensor and range octave (lower edge, m)",
                &["stage", "sensor", "octave_m"],
            ),
            sigma_range_fitted: gauge_vec(
                r,
                "lins_extractor_sigma_range_fitted_m",
                "With a configured sigma_range_m: the fits' range noise over all ranges, by worker and sensor",
                &["stage", "sensor"],
            ),
            noise_mismatch: gauge_vec(
                r,
                "lins_extractor_noise_mismatch",
                "With a configured sigma_range_m: fitted over configured in the worst octave (1: settling; beyond 1.25 either way a warning)",
                &["stage", "sensor"],
            ),
        }
    }
}

/// The map server's own metrics.
pub struct MapMetrics {
    pub version: IntGauge,
    pub planes: IntGauge,
    pub updates: IntCounterVec,
    pub evidence: IntCounterVec,
}

impl MapMetrics {
    pub fn register(t: &Telemetry) -> Self {
        let r = &t.registry;
        MapMetrics {
            version: int_gauge(r, "lins_map_version", "Version of the served map"),
            planes: int_gauge(r, "lins_map_planes", "Planes in the served map"),
            updates: counter_vec(
                r,
                "lins_map_updates_total",
                "Map updates, by result (applied, conflict, rejected)",
                &["result"],
            ),
            evidence: counter_vec(
                r,
                "lins_map_evidence_total",
                "Fleet map evidence messages, by result (accepted, malformed, version, invalid, unknown_vehicle)",
                &["result"],
            ),
        }
    }
}

/// Who may read a stage's HTTP endpoints: anyone who reaches a loopback address, or, with a
/// token, only requests carrying `Authorization: Bearer <token>` (Prometheus's
/// `authorization.credentials_file`). A non-loopback address without a token is refused.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct HttpAccess {
    pub token: Option<String>,
}

impl HttpAccess {
    /// The token in `path` (surrounding whitespace ignored; an empty file is an error).
    pub fn from_token_file(path: &std::path::Path) -> anyhow::Result<HttpAccess> {
        let t = std::fs::read_to_string(path)
            .with_context(|| format!("metrics_token_file {}", path.display()))?;
        let t = t.trim();
        if t.is_empty() {
            anyhow::bail!("metrics_token_file {}: empty", path.display());
        }
        Ok(HttpAccess {
            token: Some(t.to_string()),
        })
    }

    /// Whether an `Authorization` header value grants access (compared in constant time).
    fn admits(&self, header: Option<&[u8]>) -> bool {
        let Some(token) = &self.token else {
            return true;
        };
        let want = format!("Bearer {token}");
        header.is_some_and(|h| {
            h.len() == want.len()
                && h.iter()
                    .zip(want.as_bytes())
                    .fold(0u8, |a, (x, y)| a | (x ^ y))
                    == 0
        })
    }
}

async fn require_token(
    axum::extract::State((access, refused)): axum::extract::State<(Arc<HttpAccess>, IntCounter)>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    use axum::response::IntoResponse as _;
    let h = req.headers().get(axum::http::header::AUTHORIZATION);
    if access.admits(h.map(|v| v.as_bytes())) {
        next.run(req).await
    } else {
        refused.inc();
        let www = [(axum::http::header::WWW_AUTHENTICATE, "Bearer")];
        (axum::http::StatusCode::UNAUTHORIZED, www).into_response()
    }
}

fn telemetry_routes(telemetry: Telemetry) -> axum::Router {
    use axum::routing::get;
    let t1 = telemetry.clone();
    let t2 = telemetry;
    axum::Router::new()
        .route(
            "/metrics",
            get(move || {
                let t = t1.clone();
                async move { ([("content-type", "text/plain; version=0.0.4")], t.render()) }
            }),
        )
        .route(
            "/health",
            get(move || {
                let t = t2.clone();
                async move {
                    let h = t.health();
                    // a load balancer or probe reads the code: 200 only when every stage is ok
                    let code = if h.values().all(|s| s.status == HealthStatus::Ok) {
                        axum::http::StatusCode::OK
                    } else {
                        axum::http::StatusCode::SERVICE_UNAVAILABLE
                    };
                    (code, axum::Json(h))
                }
            }),
        )
}

/// Serve `/metrics` and `/health` (plus `extra` routes) on `addr`, to whom `access` admits;
/// returns the bound address.
pub async fn serve(
    addr: &str,
    access: HttpAccess,
    telemetry: Telemetry,
    extra: Option<axum::Router>,
) -> anyhow::Result<std::net::SocketAddr> {
    let refused = telemetry.io.http_unauthorized.clone();
    let mut app = telemetry_routes(telemetry);
    if let Some(x) = extra {
        app = app.merge(x);
    }
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("metrics address {addr}"))?;
    let bound = listener.local_addr().map_err(anyhow::Error::msg)?;
    if access.token.is_none() && !bound.ip().is_loopback() {
        anyhow::bail!("metrics address {addr} is not loopback: set metrics_token_file");
    }
    let app = app.layer(axum::middleware::from_fn_with_state(
        (Arc::new(access), refused),
        require_token,
    ));
    tokio::spawn(async move {
        if let Err(e) = axum::serve(listener, app).await {
            tracing::error!("HTTP server stopped: {e}");
        }
    });
    Ok(bound)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refusals_are_logged_once_per_interval_with_the_count_held_back() {
        let r = RateLimit::new(std::time::Duration::from_millis(200));
        assert_eq!(r.admit("fusion", "imu"), Some(0));
        for _ in 0..1000 {
            assert_eq!(r.admit("fusion", "imu"), None);
        }
        assert_eq!(r.admit("fusion", "gnss"), Some(0), "keys are independent");
        std::thread::sleep(std::time::Duration::from_millis(250));
        assert_eq!(r.admit("fusion", "imu"), Some(1000));
    }

    #[test]
    fn a_token_admits_only_its_bearer() {
        let open = HttpAccess::default();
        assert!(open.admits(None));
        let a = HttpAccess {
            token: Some("s3cret".into()),
        };
        assert!(a.admits(Some(b"Bearer s3cret")));
        for bad in [&b"Bearer s3creT"[..], b"Bearer s3cret ", b"s3cret", b""] {
            assert!(!a.admits(Some(bad)), "{bad:?}");
        }
        assert!(!a.admits(None));
    }

    #[test]
    fn health_is_ok_only_when_every_stage_is() {
        let t = Telemetry::new();
        t.set_health("fusion", HealthStatus::Ok, "");
        assert!(t.health().values().all(|s| s.status == HealthStatus::Ok));
        t.set_health("propagator", HealthStatus::Degraded, "dead reckoning");
        assert!(!t.health().values().all(|s| s.status == HealthStatus::Ok));
    }
}
