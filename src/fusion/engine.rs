//! The time-ordered measurement engine: a filter that runs on a delayed horizon.
//!
//! IMU samples and measurements are buffered by sensor time and processed strictly in time order
//! up to a watermark (`newest IMU time − window`), so a measurement that arrives late but inside
//! the window lands exactly where it belongs — the result is the same as if everything had
//! arrived on time, with no rollback. A measurement between two IMU samples is applied at its
//! own time by propagating to an interpolated sample. Ties are broken by sensor identity, never
//! by arrival order, so the output does not depend on how inputs were scheduled.
//!
//! Scans are decimated to each sensor's aiding rate here, in time order, for the same reason.

use super::deskew::{deskew, Motion, Sweep};
use super::filter::{Filter, GnssFix, LidarReport};
use super::odometry::{AidKind, WheelSpeed, ODOMETRY_KEY};
use super::plane_line::Extrinsics;
use crate::conventions::{s_to_ns, TimeNs};
use crate::ins::error_model::Mat15;
use crate::ins::gap::ImuGaps;
use crate::ins::{ImuSample, NavState};
use crate::lidar::ExtractedLine;
use crate::map::Plane;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};

/// A LIDAR as the engine uses it.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarUse {
    pub extrinsics: Extrinsics,
    pub range_max_m: f64,
    /// Aiding period (ns); 0 uses every scan.
    pub aiding_period_ns: TimeNs,
}

#[derive(Debug, Clone, PartialEq)]
enum Pending {
    Gnss(GnssFix),
    Lines {
        sensor: u8,
        lines: Vec<ExtractedLine>,
        sweep: Sweep,
    },
    Odometry(WheelSpeed),
}

/// What processing produced, in time order.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    Gnss {
        t_ns: TimeNs,
        nis: f64,
    },
    GnssRejected {
        t_ns: TimeNs,
        why: String,
    },
    Lidar {
        t_ns: TimeNs,
        sensor: u8,
        report: LidarReport,
        lines: Vec<ExtractedLine>,
    },
    LidarFailed {
        t_ns: TimeNs,
        sensor: u8,
        why: String,
    },
    /// A motion-aid update (wheel speed, NHC, ZUPT) and its NIS with `dof` degrees of freedom.
    Aid {
        t_ns: TimeNs,
        kind: AidKind,
        nis: f64,
        dof: usize,
    },
    AidRejected {
        t_ns: TimeNs,
        why: String,
    },
    /// The filter state after an IMU step.
    Step {
        t_ns: TimeNs,
    },
    /// The full state and covariance after an IMU step on the snapshot grid.
    Snapshot {
        state: NavState,
        cov: Box<Mat15>,
    },
}

/// Counters of refused inputs, by reason.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct EngineCounts {
    pub imu_in: u64,
    pub imu_not_increasing: u64,
    pub imu_rejected: u64,
    pub late_dropped: u64,
    pub duplicate: u64,
    pub unknown_sensor: u64,
    pub scans_skipped_rate: u64,
    pub gnss_applied: u64,
    pub gnss_rejected: u64,
    pub lidar_applied: u64,
    #[serde(default)]
    pub odometry_applied: u64,
    #[serde(default)]
    pub zupt_applied: u64,
    #[serde(default)]
    pub nhc_applied: u64,
    /// Motion-aid updates refused (outlier NIS, non-finite input).
    #[serde(default)]
    pub aid_rejected: u64,
    /// IMU steps that spanned lost samples, their integration error added (`ins::gap`).
    #[serde(default)]
    pub imu_gap_steps: u64,
}

pub struct Engine {
    pub filter: Filter,
    pub lidars: Vec<LidarUse>,
    pub map: Vec<Plane>,
    window_ns: TimeNs,
    imu: VecDeque<ImuSample>,
    newest_imu: TimeNs,
    pending: BTreeMap<(TimeNs, u8), Pending>,
    next_aid: Vec<TimeNs>,
    pub counts: EngineCounts,
    /// The IMU gap (s) the filter refused the newest sample for, beyond what it bridges: it
    /// refuses every later sample too, until the engine is resumed from another state.
    imu_gap_s: Option<f64>,
    /// The IMU's period and last samples: a step over lost samples adds its error.
    gaps: ImuGaps,
    /// Emit [`Output::Snapshot`] at IMU steps whose time is a multiple of this (0: never).
    pub snapshot_every_ns: TimeNs,
    /// Apply the NHC at IMU steps whose time is a multiple of this (0: off).
    pub nhc_every_ns: TimeNs,
}

impl Engine {
    /// `window_ns` is how long inputs may lag the newest IMU sample (0 for offline replay).
    pub fn new(
        filter: Filter,
        lidars: Vec<LidarUse>,
        mut map: Vec<Plane>,
        window_ns: TimeNs,
    ) -> Self {
        let n = lidars.len();
        // one order whatever the map's source (a file, a query reply): ties break alike
        map.sort_by_key(|p| p.id);
        Self {
            filter,
            lidars,
            map,
            window_ns,
            imu: VecDeque::new(),
            newest_imu: TimeNs::MIN,
            pending: BTreeMap::new(),
            next_aid: vec![TimeNs::MIN; n],
            counts: EngineCounts::default(),
            imu_gap_s: None,
            gaps: ImuGaps::default(),
            snapshot_every_ns: 0,
            nhc_every_ns: 0,
        }
    }

    /// Replace the map (a refreshed region or a fleet update), effective from the next
    /// measurement processed. Map-error states of planes that changed or left are marginalized;
    /// those of unchanged planes are kept. Returns whether anything changed.
    pub fn set_map(&mut self, mut planes: Vec<Plane>) -> bool {
        planes.sort_by_key(|p| p.id);
        if planes == self.map {
            return false;
        }
        let old = std::mem::take(&mut self.map);
        let same = |id: u32| {
            let a = old
                .binary_search_by_key(&id, |p| p.id)
                .ok()
                .map(|i| &old[i]);
            let b = planes
                .binary_search_by_key(&id, |p| p.id)
                .ok()
                .map(|i| &planes[i]);
            a.is_some() && a == b
        };
        self.filter.map_err.retain(same);
        self.map = planes;
        true
    }

    /// The IMU gap (s) the newest sample was refused for, if it was (see the field).
    pub fn imu_gap_s(&self) -> Option<f64> {
        self.imu_gap_s
    }

    /// Continue after IMU sample `t_ns`, which the filter already stands on
    /// ([`Filter::resumed`]): earlier samples are refused as not increasing.
    pub fn resume_after(&mut self, t_ns: TimeNs) {
        self.newest_imu = t_ns;
    }

    /// Continue from `filter` (a restarted fusion resuming from the propagator's state):
    /// the same LIDARs, map, window and snapshot period; IMU samples up to `imu_t_ns` are
    /// already in the filter's state.
    pub fn continue_from(&mut self, filter: Filter, imu_t_ns: TimeNs) {
        let map = std::mem::take(&mut self.map);
        let every = self.snapshot_every_ns;
        *self = Engine::new(filter, self.lidars.clone(), map, self.window_ns);
        self.snapshot_every_ns = every;
        self.resume_after(imu_t_ns);
    }

    /// Newest IMU time taken (`i64::MIN` before any).
    pub fn newest_imu(&self) -> TimeNs {
        self.newest_imu
    }

    /// Time up to which everything has been processed.
    pub fn processed_until(&self) -> TimeNs {
        self.filter.time()
    }

    fn is_late(&self, t: TimeNs) -> bool {
        self.filter.last_imu().is_some() && t < self.filter.time()
    }

    pub fn push_gnss(&mut self, fix: GnssFix) {
        if self.is_late(fix.t_ns) {
            self.counts.late_dropped += 1;
        } else if self
            .pending
            .insert((fix.t_ns, 0), Pending::Gnss(fix))
            .is_some()
        {
            self.counts.duplicate += 1;
        }
    }

    /// The lines of an instantaneous scan.
    pub fn push_lines(&mut self, sensor: u8, t_ns: TimeNs, lines: Vec<ExtractedLine>) {
        self.push_swept_lines(sensor, t_ns, lines, Sweep::default());
    }

    /// The lines of a scan stamped `t_ns` whose beams were measured over `sweep`: they are
    /// moved to `t_ns` with the INS motion before the update (`fusion::deskew`).
    pub fn push_swept_lines(
        &mut self,
        sensor: u8,
        t_ns: TimeNs,
        lines: Vec<ExtractedLine>,
        sweep: Sweep,
    ) {
        if sensor as usize >= self.lidars.len() {
            self.counts.unknown_sensor += 1;
        } else if self.is_late(t_ns) {
            self.counts.late_dropped += 1;
        } else if self
            .pending
            .insert(
                (t_ns, 1 + sensor),
                Pending::Lines {
                    sensor,
                    lines,
                    sweep,
                },
            )
            .is_some()
        {
            self.counts.duplicate += 1;
        }
    }

    /// A wheel-speed report (the car's bus); a missing wheel sensor just means no such aiding.
    pub fn push_odometry(&mut self, w: WheelSpeed) {
        if self.is_late(w.t_ns) {
            self.counts.late_dropped += 1;
        } else if self
            .pending
            .insert((w.t_ns, ODOMETRY_KEY), Pending::Odometry(w))
            .is_some()
        {
            self.counts.duplicate += 1;
        }
    }

    /// Buffer an IMU sample and process everything up to the watermark.
    pub fn push_imu(&mut self, s: ImuSample, out: &mut Vec<Output>) {
        if s.t_ns <= self.newest_imu {
            self.counts.imu_not_increasing += 1;
            return;
        }
        if !s.is_finite() {
            self.counts.imu_rejected += 1;
            return;
        }
        self.counts.imu_in += 1;
        self.newest_imu = s.t_ns;
        self.imu.push_back(s);
        self.advance(self.newest_imu.saturating_sub(self.window_ns), out);
    }

    /// Process everything buffered (end of a log).
    pub fn flush(&mut self, out: &mut Vec<Output>) {
        self.advance(TimeNs::MAX, out);
    }

    fn advance(&mut self, horizon: TimeNs, out: &mut Vec<Output>) {
        while let Some(&s) = self.imu.front() {
            if s.t_ns > horizon {
                break;
            }
            self.imu.pop_front();
            if let Some(gap) = self.gaps.step(&s) {
                gap.add_to(&mut self.filter.p);
                self.counts.imu_gap_steps += 1;
            }
            if self.filter.last_imu().is_none() {
                // the first sample starts the filter at its time
                if let Err(e) = self.filter.propagate(&s) {
                    tracing::warn!("first IMU sample refused: {e}");
                    self.counts.imu_rejected += 1;
                    continue;
                }
            }
            // measurements up to and including this sample's time
            while let Some((&(t, key), _)) = self.pending.first_key_value() {
                if t > s.t_ns {
                    break;
                }
                let m = self.pending.remove(&(t, key)).expect("present");
                if t < self.filter.time() {
                    self.counts.late_dropped += 1;
                    continue;
                }
                if t > self.filter.time() {
                    let prev = *self.filter.last_imu().expect("checked");
                    if let Err(e) = self.filter.propagate(&prev.interpolate(&s, t)) {
                        if self.imu_gap_s.is_none() {
                            tracing::warn!("propagation to a measurement failed: {e}");
                        }
                        self.counts.imu_rejected += 1;
                        continue;
                    }
                }
                self.apply(m, out);
            }
            if s.t_ns > self.filter.time() {
                if let Err(e) = self.filter.propagate(&s) {
                    if self.imu_gap_s.is_none() {
                        tracing::warn!("IMU sample refused: {e}");
                    }
                    self.imu_gap_s = match e {
                        super::filter::FilterError::Gap(dt) => Some(dt),
                        _ => None,
                    };
                    self.counts.imu_rejected += 1;
                    continue;
                }
                self.imu_gap_s = None;
            }
            if self.nhc_every_ns > 0 && s.t_ns % self.nhc_every_ns == 0 {
                self.apply_nhc(out);
            }
            out.push(Output::Step { t_ns: s.t_ns });
            if self.snapshot_every_ns > 0 && s.t_ns % self.snapshot_every_ns == 0 {
                out.push(Output::Snapshot {
                    state: self.filter.x,
                    cov: Box::new(self.filter.p),
                });
            }
        }
    }

    fn apply_nhc(&mut self, out: &mut Vec<Output>) {
        let t_ns = self.filter.time();
        match self.filter.update_nhc() {
            Ok(nis) => {
                self.counts.nhc_applied += 1;
                out.push(Output::Aid {
                    t_ns,
                    kind: AidKind::Nhc,
                    nis,
                    dof: 2,
                });
            }
            Err(e) => self.aid_rejected(t_ns, e, out),
        }
    }

    fn aid_rejected(&mut self, t_ns: TimeNs, e: impl std::fmt::Display, out: &mut Vec<Output>) {
        self.counts.aid_rejected += 1;
        out.push(Output::AidRejected {
            t_ns,
            why: e.to_string(),
        });
    }

    fn apply_odometry(&mut self, w: WheelSpeed, out: &mut Vec<Output>) {
        match self.filter.update_odometry(&w) {
            Ok((kind, nis)) => {
                let dof = if kind == AidKind::Zupt {
                    self.counts.zupt_applied += 1;
                    3
                } else {
                    self.counts.odometry_applied += 1;
                    1
                };
                out.push(Output::Aid {
                    t_ns: w.t_ns,
                    kind,
                    nis,
                    dof,
                });
            }
            Err(e) => self.aid_rejected(w.t_ns, e, out),
        }
    }

    fn apply(&mut self, m: Pending, out: &mut Vec<Output>) {
        match m {
            Pending::Odometry(w) => self.apply_odometry(w, out),
            Pending::Gnss(fix) => match self.filter.update_gnss(&fix) {
                Ok(nis) => {
                    self.counts.gnss_applied += 1;
                    out.push(Output::Gnss {
                        t_ns: fix.t_ns,
                        nis,
                    });
                }
                Err(e) => {
                    self.counts.gnss_rejected += 1;
                    out.push(Output::GnssRejected {
                        t_ns: fix.t_ns,
                        why: e.to_string(),
                    });
                }
            },
            Pending::Lines {
                sensor,
                lines,
                sweep,
            } => {
                let t = self.filter.time();
                let k = sensor as usize;
                if t < self.next_aid[k] {
                    self.counts.scans_skipped_rate += 1;
                    return;
                }
                let l = &self.lidars[k];
                // tolerate 1 ms of jitter in the scan clock
                self.next_aid[k] = t + (l.aiding_period_ns - 1_000_000).max(0);
                let lines: Vec<ExtractedLine> = lines
                    .into_iter()
                    .map(|x| ExtractedLine { t_ns: t, ..x })
                    .collect();
                let lines = self.deskewed(lines, &sweep, &l.extrinsics);
                match self
                    .filter
                    .update_lidar(&lines, &l.extrinsics, &self.map, l.range_max_m)
                {
                    Ok(report) => {
                        self.counts.lidar_applied += 1;
                        out.push(Output::Lidar {
                            t_ns: t,
                            sensor,
                            report,
                            lines,
                        });
                    }
                    Err(e) => out.push(Output::LidarFailed {
                        t_ns: t,
                        sensor,
                        why: e.to_string(),
                    }),
                }
            }
        }
    }
}

impl Engine {
    /// `lines` moved to the filter's time (the scan's stamp) with the INS motion there: the
    /// state's velocity and the bias-corrected gyro of the IMU sample the filter stands on.
    fn deskewed(
        &self,
        lines: Vec<ExtractedLine>,
        sweep: &Sweep,
        ext: &Extrinsics,
    ) -> Vec<ExtractedLine> {
        let Some(imu) = self.filter.last_imu() else {
            return lines;
        };
        let m = Motion::from_ins(&self.filter.x, imu);
        deskew(lines, sweep, self.filter.cfg.deskew, &m, ext)
    }
}

/// Aiding period from a rate (Hz); 0 Hz means every scan.
pub fn period_ns(rate_hz: f64) -> TimeNs {
    if rate_hz > 0.0 {
        s_to_ns(1.0 / rate_hz)
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::{Quat, Vec3};
    use crate::fusion::filter::FilterConfig;

    fn at_rest(t_ns: TimeNs) -> ImuSample {
        ImuSample {
            t_ns,
            accel: Vec3::new(0.0, 0.0, -9.80665),
            gyro: Vec3::zeros(),
        }
    }

    /// A gap beyond `max_imu_gap_s` (computer A cut off) leaves the filter on its last sample
    /// and refuses every later one; the engine reports the gap on each, so that its host can
    /// resume it from another state (the propagator's, `service::fusion`).
    #[test]
    fn a_gap_beyond_the_limit_is_reported_on_every_later_sample() {
        let x0 = NavState {
            t_ns: 0,
            p_g_i: Vec3::zeros(),
            v_g_i: Vec3::zeros(),
            q_g_i: Quat::identity(),
            b_a: Vec3::zeros(),
            b_g: Vec3::zeros(),
        };
        let cfg = FilterConfig::default();
        let filter = Filter::new(x0, Mat15::identity() * 1e-2, cfg);
        let mut e = Engine::new(filter, vec![], vec![], 0);
        let mut out = Vec::new();
        for k in 0..10 {
            e.push_imu(at_rest(k * 10_000_000), &mut out);
        }
        assert_eq!(e.imu_gap_s(), None);
        let after = 90_000_000 + 3_000_000_000;
        for k in 0..5 {
            e.push_imu(at_rest(after + k * 10_000_000), &mut out);
            assert!(e.imu_gap_s().is_some_and(|g| g >= 2.9), "gap not reported");
        }
        assert_eq!(
            e.filter.time(),
            90_000_000,
            "the filter stays on its last sample"
        );
        assert_eq!(e.counts.imu_rejected, 5);
    }
}
