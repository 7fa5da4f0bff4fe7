//! Re-anchoring a lost estimate on GNSS, with the LIDAR as judge.
//!
//! After a long GNSS outage the along-track error of a drive down parallel façades can exceed
//! the spacing of the cross streets; the filter then takes a wrong block's cross walls, its σ
//! collapses, and the estimate fits the map where it wrongly is. From then on the LIDAR vouches
//! for it while every GNSS fix is refused by the χ² gate, until its σ has grown enough for one
//! to pass (`urban-canyon` seed 163 from data only, GNSS + LIDAR: without re-anchoring 1.6 km off
//! at worst after GNSS is back; with it, 421 m off when the first fix after the outage is taken,
//! 0.01 m at the end either way). The fixes are the only absolute
//! evidence; the LIDAR decides whether to believe them. The newest scans (one per LIDAR: a lost
//! estimate's velocity can be metres per second off, so a window placed by it would be too)
//! are scored against the map (the map search's score, see [`super::map_search::Scorer`]) at
//! the estimate and around the fix: the fix is taken when the LIDAR fits there no worse. A non-line-of-sight fix metres across a street puts the façades
//! where the map has none and is refused; a wrong map block (the estimate right, the map off)
//! fits worse at the fix than where the filter holds the car, and is refused too.

use super::map_search::{Pose2, Scorer};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReanchorConfig {
    /// Re-anchor on a refused fix while `Lost` with GNSS disagreeing (off: only report it).
    pub enabled: bool,
    /// The fix is scored at its best within this many of its horizontal 1σ, in `step_m` steps.
    pub search_sigmas: f64,
    pub step_m: f64,
    /// The fix is taken when the LIDAR's score there is at least the estimate's less this
    /// fraction of its magnitude.
    pub score_margin: f64,
    /// Velocity 1σ after a re-anchor, at least (m/s): an estimate lost by a block has lost
    /// its velocity with it; the next fixes find it again.
    pub sigma_vel_mps: f64,
}

impl Default for ReanchorConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            search_sigmas: 2.0,
            step_m: 0.25,
            score_margin: 0.1,
            sigma_vel_mps: 1.0,
        }
    }
}

/// How the LIDAR judged a refused fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// The LIDAR's score at the estimate and at its best near the fix (m of segment on walls).
    pub score_estimate_m: f64,
    pub score_fix_m: f64,
    pub take: bool,
}

/// Judge a fix `offset_ne` (north, east; m) from the estimate `est` (the pose of I at the
/// lines' reference time), the fix's horizontal 1σ `sigma_h_m`.
pub fn judge(
    scorer: &Scorer,
    est: &Pose2,
    offset_ne: [f64; 2],
    sigma_h_m: f64,
    cfg: &ReanchorConfig,
) -> Verdict {
    let at_fix = Pose2 {
        north_m: est.north_m + offset_ne[0],
        east_m: est.east_m + offset_ne[1],
        yaw_rad: est.yaw_rad,
    };
    let half = cfg.search_sigmas * sigma_h_m;
    // the estimate gets the same benefit of the grid as the fix: a fair comparison
    let (s_est, _) = scorer.best_near(est, half, cfg.step_m);
    let (s_fix, _) = scorer.best_near(&at_fix, half, cfg.step_m);
    Verdict {
        score_estimate_m: s_est,
        score_fix_m: s_fix,
        take: s_fix >= s_est - cfg.score_margin * s_est.abs(),
    }
}
