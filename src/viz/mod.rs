//! The live view's model: what the browser page draws, built from the service's own messages
//! and drained into frames at the push rate. Pure and synchronous (the `viz` stage wires it to
//! Zenoh and the browser). History on the page is bounded; here only what is new since the
//! last frame is kept, so a frame never grows with the drive's length.
//!
//! - LIDAR frame (paper Fig. 2): a scan's returns in L, its extracted lines, the predicted line
//!   of every mapped plane in view (eqn 21) and which line went with which plane.
//! - Top-down map: plane extents, estimated track with its horizontal covariance, GNSS fixes,
//!   the true track when simulated.
//! - Time plots: the panels of `report::figures` (Fig. 4 residuals, Fig. 5 σ), one definition.

use crate::conventions::{dt_s, ns_to_s, TimeNs};
use crate::map::Plane;
use crate::msg::{FusionStateMsg, GnssMsg, LidarReportMsg, LinesMsg, NavMsg, ScanMsg};
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};

/// A scan's view in L: returns, lines, predictions.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct LidarView {
    pub sensor: String,
    pub t_ns: TimeNs,
    /// Valid returns in L (m), `[x, y]`.
    pub points: Vec<[f32; 2]>,
    pub lines: Vec<LineView>,
    pub predictions: Vec<PredictionView>,
    /// Whether fusion's report of this scan is in (else: lines only).
    pub reported: bool,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct LineView {
    pub phi: f64,
    pub rho: f64,
    pub endpoints: [[f64; 2]; 2],
    pub n_points: u32,
    /// The plane it was associated with; none: not associated (gated out or nothing near).
    pub plane_id: Option<u32>,
}

impl LineView {
    fn of(l: &crate::msg::LineMsg, plane_id: Option<u32>) -> Self {
        LineView {
            phi: l.phi,
            rho: l.rho,
            endpoints: l.endpoints,
            n_points: l.n_points,
            plane_id,
        }
    }
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PredictionView {
    pub plane_id: u32,
    pub phi: f64,
    pub rho: f64,
}

/// One fusion snapshot on the map and in the σ plots.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TrackPoint {
    pub t_s: f64,
    pub n: f64,
    pub e: f64,
    pub d: f64,
    /// Horizontal covariance `[P_nn, P_ne, P_ee]` (m²).
    pub cov_ne: [f64; 3],
    pub sigma_n: f64,
    pub sigma_e: f64,
    pub sigma_d: f64,
    pub sigma_yaw_deg: f64,
}

/// One associated line in the residual plots (Fig. 4).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ResidualPoint {
    pub t_s: f64,
    pub r_phi_deg: f64,
    pub three_sigma_phi_deg: f64,
    pub r_rho_m: f64,
    pub three_sigma_rho_m: f64,
    pub n_points: u32,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PlaneView {
    pub id: u32,
    /// The extent's footprint ends `[[n, e], [n, e]]` (m).
    pub ends: [[f64; 2]; 2],
}

/// What one push carries: the latest LIDAR views, and everything new since the last push.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Frame {
    pub seq: u64,
    pub lidar: Vec<LidarView>,
    pub track: Vec<TrackPoint>,
    pub truth: Vec<[f64; 3]>,
    pub gnss: Vec<[f64; 3]>,
    pub residuals: Vec<ResidualPoint>,
    /// The newest propagated state `[t_s, n, e, d]` and whether it is dead reckoning.
    pub nav: Option<([f64; 4], bool)>,
    /// The map when its version changed since the last push.
    pub map: Option<(u64, Vec<PlaneView>)>,
    /// GNSS outage: no fix for this long (s) at the newest navigation time.
    pub gnss_silent_s: f64,
    /// Per stage: alive (liveliness), and counters the view knows.
    pub stages: BTreeMap<String, serde_json::Value>,
}

/// How much to keep and send.
#[derive(Debug, Clone, Copy)]
pub struct ViewConfig {
    /// Scans kept per sensor to pair with fusion's (delayed) reports.
    pub scans_kept: usize,
    /// Returns drawn per scan at most (every k-th beam beyond).
    pub max_points: usize,
    /// Truth points sent per second of vehicle time.
    pub truth_rate_hz: f64,
}

impl Default for ViewConfig {
    fn default() -> Self {
        ViewConfig {
            scans_kept: 64,
            max_points: 1200,
            truth_rate_hz: 5.0,
        }
    }
}

/// A scan's time and its returns in L.
type ScanPoints = (TimeNs, Vec<[f32; 2]>);

#[derive(Debug, Default)]
pub struct ViewModel {
    cfg: ViewConfig,
    /// Recent scans' returns per sensor, to pair with fusion's delayed reports.
    scans: BTreeMap<String, VecDeque<ScanPoints>>,
    views: BTreeMap<String, LidarView>,
    pending: Frame,
    seq: u64,
    map_version: Option<u64>,
    last_truth: TimeNs,
    last_gnss: Option<TimeNs>,
    newest: TimeNs,
}

impl ViewModel {
    pub fn new(cfg: ViewConfig) -> Self {
        ViewModel {
            cfg,
            last_truth: TimeNs::MIN,
            newest: TimeNs::MIN,
            ..Default::default()
        }
    }

    pub fn on_scan(&mut self, s: &ScanMsg) {
        let step = s.ranges.len().div_ceil(self.cfg.max_points.max(1)).max(1);
        let pts: Vec<[f32; 2]> = s
            .ranges
            .iter()
            .enumerate()
            .step_by(step)
            .filter(|(_, r)| {
                r.is_finite() && (**r as f64) > s.range_min && (**r as f64) < s.range_max
            })
            .map(|(i, r)| {
                let a = s.angle_min + i as f64 * s.angle_increment;
                [(*r as f64 * a.cos()) as f32, (*r as f64 * a.sin()) as f32]
            })
            .collect();
        let q = self.scans.entry(s.sensor.clone()).or_default();
        q.push_back((s.t_ns, pts));
        while q.len() > self.cfg.scans_kept {
            q.pop_front();
        }
    }

    fn points_at(&self, sensor: &str, t_ns: TimeNs) -> Vec<[f32; 2]> {
        self.scans
            .get(sensor)
            .and_then(|q| q.iter().find(|(t, _)| *t == t_ns))
            .map(|(_, p)| p.clone())
            .unwrap_or_default()
    }

    /// Lines of a scan: shown until fusion's report of a scan takes over the view.
    pub fn on_lines(&mut self, m: &LinesMsg) {
        if self.views.get(&m.sensor).is_some_and(|v| v.reported) {
            return;
        }
        let view = LidarView {
            sensor: m.sensor.clone(),
            t_ns: m.t_ns,
            points: self.points_at(&m.sensor, m.t_ns),
            lines: m.lines.iter().map(|l| LineView::of(l, None)).collect(),
            predictions: vec![],
            reported: false,
        };
        self.views.insert(m.sensor.clone(), view);
    }

    pub fn on_report(&mut self, r: &LidarReportMsg) {
        let view = LidarView {
            sensor: r.sensor.clone(),
            t_ns: r.t_ns,
            points: self.points_at(&r.sensor, r.t_ns),
            lines: r
                .lines
                .iter()
                .zip(&r.uses)
                .map(|(l, u)| LineView::of(l, u.plane_id))
                .collect(),
            predictions: r
                .predictions
                .iter()
                .map(|(id, phi, rho)| PredictionView {
                    plane_id: *id,
                    phi: *phi,
                    rho: *rho,
                })
                .collect(),
            reported: true,
        };
        self.views.insert(r.sensor.clone(), view);
        for (l, u) in r.lines.iter().zip(&r.uses) {
            if let (Some(res), Some(s)) = (u.residual, u.s) {
                self.pending.residuals.push(ResidualPoint {
                    t_s: ns_to_s(r.t_ns),
                    r_phi_deg: res[0].to_degrees(),
                    three_sigma_phi_deg: 3.0 * s[0].max(0.0).sqrt().to_degrees(),
                    r_rho_m: res[1],
                    three_sigma_rho_m: 3.0 * s[2].max(0.0).sqrt(),
                    n_points: l.n_points,
                });
            }
        }
    }

    pub fn on_state(&mut self, m: &FusionStateMsg) {
        let (x, p) = m.to_filter();
        let sd = |i: usize| p[(i, i)].max(0.0).sqrt();
        self.pending.track.push(TrackPoint {
            t_s: ns_to_s(x.t_ns),
            n: x.p_g_i.x,
            e: x.p_g_i.y,
            d: x.p_g_i.z,
            cov_ne: [p[(0, 0)], p[(0, 1)], p[(1, 1)]],
            sigma_n: sd(0),
            sigma_e: sd(1),
            sigma_d: sd(2),
            sigma_yaw_deg: sd(8).to_degrees(),
        });
    }

    pub fn on_nav(&mut self, n: &NavMsg) {
        self.newest = self.newest.max(n.t_ns);
        self.pending.nav = Some((
            [ns_to_s(n.t_ns), n.p_g_i[0], n.p_g_i[1], n.p_g_i[2]],
            n.status == crate::msg::NavStatus::DeadReckoning,
        ));
    }

    pub fn on_truth(&mut self, n: &NavMsg) {
        let every = (1e9 / self.cfg.truth_rate_hz) as TimeNs;
        if n.t_ns >= self.last_truth.saturating_add(every) {
            self.last_truth = n.t_ns;
            self.pending
                .truth
                .push([ns_to_s(n.t_ns), n.p_g_i[0], n.p_g_i[1]]);
        }
    }

    pub fn on_gnss(&mut self, g: &GnssMsg) {
        self.last_gnss = Some(self.last_gnss.map_or(g.t_ns, |t| t.max(g.t_ns)));
        self.pending
            .gnss
            .push([ns_to_s(g.t_ns), g.p_g_ant[0], g.p_g_ant[1]]);
    }

    pub fn on_map(&mut self, version: u64, planes: &[Plane]) {
        if self.map_version == Some(version) {
            return;
        }
        self.map_version = Some(version);
        let views = planes
            .iter()
            .map(|p| {
                let a = p.extent.origin;
                let b = p.extent.origin + p.extent.u;
                PlaneView {
                    id: p.id,
                    ends: [[a.x, a.y], [b.x, b.y]],
                }
            })
            .collect();
        self.pending.map = Some((version, views));
    }

    pub fn set_stage(&mut self, name: &str, v: serde_json::Value) {
        self.pending.stages.insert(name.to_string(), v);
    }

    /// Everything new since the last frame, and the latest LIDAR views.
    pub fn frame(&mut self) -> Frame {
        self.seq += 1;
        let mut f = std::mem::take(&mut self.pending);
        f.seq = self.seq;
        f.lidar = self.views.values().cloned().collect();
        f.gnss_silent_s = match self.last_gnss {
            Some(t) if self.newest > TimeNs::MIN => dt_s(t, self.newest).max(0.0),
            _ => 0.0,
        };
        // stage entries persist: they describe state, not events
        self.pending.stages = f.stages.clone();
        f
    }
}

/// The page: one HTML file with its script and style, embedded (works offline, no CDN).
pub const PAGE: &str = include_str!("page.html");

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{LineMsg, LineUseMsg};

    fn line(phi: f64, rho: f64) -> LineMsg {
        LineMsg {
            phi,
            rho,
            cov: [1e-4, 0.0, 1e-4],
            n_points: 40,
            endpoints: [[1.0, 2.0], [3.0, 4.0]],
            rms_m: 0.01,
        }
    }

    #[test]
    fn a_report_pairs_with_its_own_scan_and_frames_carry_only_news() {
        let mut m = ViewModel::new(ViewConfig::default());
        for k in 0..3 {
            m.on_scan(&ScanMsg {
                t_ns: k * 50,
                seq: k as u64,
                sensor: "right".into(),
                angle_min: 0.0,
                angle_increment: 0.5,
                range_min: 0.1,
                range_max: 30.0,
                ranges: vec![1.0 + k as f32, f32::NAN, 2.0],
                time_increment_ns: 0,
                scan_time_ns: 0,
            });
        }
        m.on_lines(&LinesMsg {
            t_ns: 100,
            seq: 2,
            sensor: "right".into(),
            lines: vec![line(0.3, 5.0)],
            valid: 2,
            invalid: 1,
            sweep: Default::default(),
        });
        let f = m.frame();
        assert_eq!(f.lidar.len(), 1);
        assert_eq!(f.lidar[0].points.len(), 2, "NaN returns are not drawn");
        assert!((f.lidar[0].points[0][0] - 3.0).abs() < 1e-6);
        // a (delayed) report of the scan at 50 ns takes the view, with that scan's points
        m.on_report(&LidarReportMsg {
            t_ns: 50,
            sensor: "right".into(),
            lines: vec![line(0.2, 4.0), line(1.0, 9.0)],
            uses: vec![
                LineUseMsg {
                    plane_id: Some(7),
                    residual: Some([0.001, -0.02]),
                    s: Some([1e-4, 0.0, 4e-4]),
                    nis: Some(1.0),
                },
                LineUseMsg {
                    plane_id: None,
                    residual: None,
                    s: None,
                    nis: None,
                },
            ],
            predictions: vec![(7, 0.21, 4.02)],
        });
        let f = m.frame();
        let v = &f.lidar[0];
        assert!(v.reported && v.t_ns == 50);
        assert!((v.points[0][0] - 2.0).abs() < 1e-6);
        assert_eq!(v.lines[0].plane_id, Some(7));
        assert_eq!(v.lines[1].plane_id, None);
        assert_eq!(f.residuals.len(), 1);
        assert!((f.residuals[0].three_sigma_rho_m - 0.06).abs() < 1e-12);
        // nothing new: no residuals again, the views stay
        let f = m.frame();
        assert!(f.residuals.is_empty() && f.lidar.len() == 1);
    }
}
