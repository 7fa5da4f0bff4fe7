//! Integrity: a navigation status from windowed statistics of the aiding and from the covariance.
//!
//! Rules (over the last `window_s` of aiding, evaluated after every measurement):
//! - **Lost** when the LIDAR sees the map's walls but its lines stopped fitting them — at least
//!   `lost_min_lines` lines extracted with planes predicted in view, and fewer than
//!   `lost_assoc_fraction` of them associated — or `lost_gnss_rejections` GNSS fixes in a row
//!   are rejected while the LIDAR does not vouch for the estimate, or
//!   `lost_gnss_rejections_vouched` in a row even while it does (the LIDAR fits a map that is
//!   wrong where it looks, and the estimate with it), or the horizontal 1σ exceeds
//!   `lost_sigma_h_m`.
//! - **Degraded** when nothing was applied for `window_s`, when the mean NIS of the associated
//!   lines is above the 99.9% χ² band of its count, when `lost_gnss_rejections` GNSS fixes in a
//!   row are rejected (the two sensors disagree), or when the horizontal 1σ exceeds
//!   `degraded_sigma_h_m`.
//! - **Fused** otherwise. **Initializing** until the filter has a state.
//!
//! **Lost** holds until evidence from outside the LIDAR says the estimate is right again: a GNSS
//! fix applied since, or a restart (a map search, a re-anchor). Once lost, a wrong estimate can
//! fit the walls of the wrong block or street as well as the right one: on `urban-canyon` seed
//! 163 with GNSS + LIDAR only, 64–100 m off in the outage, the windowed rules said `fused` for
//! seconds at a time.

use crate::conventions::{s_to_ns, TimeNs};
use crate::stats::chi2_mean_band;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// What the navigation solution can be trusted for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NavStatus {
    /// No state yet: aligning or searching the map.
    Initializing,
    /// Aided and consistent.
    Fused,
    /// Usable with care: no recent aiding, inconsistent residuals, or a large covariance.
    Degraded,
    /// The estimate disagrees with what the sensors see: re-initialize.
    Lost,
}

impl NavStatus {
    pub fn name(&self) -> &'static str {
        match self {
            NavStatus::Initializing => "initializing",
            NavStatus::Fused => "fused",
            NavStatus::Degraded => "degraded",
            NavStatus::Lost => "lost",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IntegrityConfig {
    pub window_s: f64,
    pub lost_min_lines: u32,
    pub lost_assoc_fraction: f64,
    pub lost_gnss_rejections: u32,
    pub lost_gnss_rejections_vouched: u32,
    pub degraded_sigma_h_m: f64,
    pub lost_sigma_h_m: f64,
}

impl Default for IntegrityConfig {
    fn default() -> Self {
        Self {
            window_s: 3.0,
            lost_min_lines: 12,
            lost_assoc_fraction: 0.1,
            lost_gnss_rejections: 4,
            lost_gnss_rejections_vouched: 8,
            degraded_sigma_h_m: 2.0,
            lost_sigma_h_m: 20.0,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct LidarEpoch {
    t_ns: TimeNs,
    lines: u32,
    associated: u32,
    nis_sum: f64,
    planes_in_view: bool,
}

/// The windowed monitor.
#[derive(Debug, Clone)]
pub struct IntegrityMonitor {
    cfg: IntegrityConfig,
    lidar: VecDeque<LidarEpoch>,
    gnss_applied: VecDeque<TimeNs>,
    gnss_rejected_in_row: u32,
    started_ns: Option<TimeNs>,
    status: NavStatus,
    /// Lost, and no GNSS fix applied since (see the module doc).
    lost_latched: bool,
    /// `nis_bounds[n]`: the 99.9% bound of the mean of `n` χ²(2) NIS, memoized (a bisection
    /// each evaluation was 6% of a bag replay's time).
    nis_bounds: Vec<f64>,
}

impl IntegrityMonitor {
    pub fn new(cfg: IntegrityConfig) -> Self {
        Self {
            cfg,
            lidar: VecDeque::new(),
            gnss_applied: VecDeque::new(),
            gnss_rejected_in_row: 0,
            started_ns: None,
            status: NavStatus::Initializing,
            lost_latched: false,
            nis_bounds: Vec::new(),
        }
    }

    pub fn status(&self) -> NavStatus {
        self.status
    }

    /// The filter (re)started at `t_ns`: forget the evidence about the previous estimate.
    pub fn restart(&mut self, t_ns: TimeNs) {
        self.lidar.clear();
        self.gnss_applied.clear();
        self.gnss_rejected_in_row = 0;
        self.started_ns = Some(t_ns);
        self.status = NavStatus::Degraded;
        self.lost_latched = false;
    }

    /// One LIDAR update: lines extracted, associated, their NIS sum, whether planes were in view.
    pub fn on_lidar(
        &mut self,
        t_ns: TimeNs,
        lines: u32,
        associated: u32,
        nis_sum: f64,
        in_view: bool,
    ) {
        self.lidar.push_back(LidarEpoch {
            t_ns,
            lines,
            associated,
            nis_sum,
            planes_in_view: in_view,
        });
    }

    pub fn on_gnss(&mut self, t_ns: TimeNs, accepted: bool) {
        if accepted {
            self.gnss_applied.push_back(t_ns);
            self.gnss_rejected_in_row = 0;
            self.lost_latched = false;
        } else {
            self.gnss_rejected_in_row += 1;
        }
    }

    /// At least `lost_gnss_rejections` GNSS fixes in a row were refused: the estimate and
    /// GNSS disagree.
    pub fn gnss_disagrees(&self) -> bool {
        self.gnss_rejected_in_row >= self.cfg.lost_gnss_rejections
    }

    fn trim(&mut self, now: TimeNs) {
        let from = now - s_to_ns(self.cfg.window_s);
        while self.lidar.front().is_some_and(|e| e.t_ns < from) {
            self.lidar.pop_front();
        }
        while self.gnss_applied.front().is_some_and(|&t| t < from) {
            self.gnss_applied.pop_front();
        }
    }

    fn nis_mean_bound(&mut self, n: usize) -> f64 {
        if self.nis_bounds.len() <= n {
            self.nis_bounds.resize(n + 1, f64::NAN);
        }
        if self.nis_bounds[n].is_nan() {
            self.nis_bounds[n] = chi2_mean_band(2.0, n, 0.999).1;
        }
        self.nis_bounds[n]
    }

    /// The status at `now` with horizontal 1σ `sigma_h_m`.
    pub fn evaluate(&mut self, now: TimeNs, sigma_h_m: f64) -> NavStatus {
        let Some(t0) = self.started_ns else {
            return NavStatus::Initializing;
        };
        self.trim(now);
        let (mut lines, mut assoc, mut nis) = (0u32, 0u32, 0.0);
        for e in self.lidar.iter().filter(|e| e.planes_in_view) {
            lines += e.lines;
            assoc += e.associated;
            nis += e.nis_sum;
        }
        let lidar_lost = lines >= self.cfg.lost_min_lines
            && (assoc as f64) < self.cfg.lost_assoc_fraction * lines as f64;
        let lidar_vouches = assoc >= 3;
        let gnss_disagrees = self.gnss_disagrees();
        let gnss_lost = (gnss_disagrees && !lidar_vouches)
            || self.gnss_rejected_in_row >= self.cfg.lost_gnss_rejections_vouched;
        let full_window = now - t0 >= s_to_ns(self.cfg.window_s);
        let nis_high = assoc > 0 && nis / assoc as f64 > self.nis_mean_bound(assoc as usize);
        let windowed = if !(sigma_h_m <= self.cfg.lost_sigma_h_m)
            || (full_window && (lidar_lost || gnss_lost))
        {
            NavStatus::Lost
        } else if !full_window
            || gnss_disagrees
            || (assoc == 0 && self.gnss_applied.is_empty())
            || sigma_h_m > self.cfg.degraded_sigma_h_m
            || nis_high
        {
            NavStatus::Degraded
        } else {
            NavStatus::Fused
        };
        self.lost_latched |= windowed == NavStatus::Lost;
        self.status = if self.lost_latched {
            NavStatus::Lost
        } else {
            windowed
        };
        self.status
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: TimeNs = 1_000_000_000;

    /// Feed `secs` of 5 Hz LIDAR epochs of 10 lines each, `assoc` of them associated at NIS 2.
    fn lidar(m: &mut IntegrityMonitor, from_s: i64, secs: i64, assoc: u32) -> NavStatus {
        let mut st = m.status();
        for k in 0..secs * 5 {
            let t = from_s * S + k * S / 5;
            m.on_lidar(t, 10, assoc, 2.0 * assoc as f64, true);
            st = m.evaluate(t, 0.5);
        }
        st
    }

    #[test]
    fn lost_holds_until_a_gnss_fix_is_applied() {
        let mut m = IntegrityMonitor::new(IntegrityConfig::default());
        m.restart(0);
        assert_eq!(lidar(&mut m, 0, 5, 10), NavStatus::Fused);
        assert_eq!(
            lidar(&mut m, 5, 5, 0),
            NavStatus::Lost,
            "lines stopped fitting"
        );
        // the lines fit again: a wrong estimate can fit a wrong street as well
        assert_eq!(lidar(&mut m, 10, 10, 10), NavStatus::Lost, "latched");
        m.on_gnss(20 * S, false);
        assert_eq!(
            m.evaluate(20 * S, 0.5),
            NavStatus::Lost,
            "a refused fix vouches for nothing"
        );
        m.on_gnss(21 * S, true);
        assert_eq!(m.evaluate(21 * S, 0.5), NavStatus::Fused);
    }

    #[test]
    fn a_restart_clears_lost() {
        let mut m = IntegrityMonitor::new(IntegrityConfig::default());
        m.restart(0);
        assert_eq!(lidar(&mut m, 0, 5, 0), NavStatus::Lost);
        m.restart(5 * S);
        assert_eq!(lidar(&mut m, 5, 5, 10), NavStatus::Fused);
    }
}
