//! Time order in front of the [`Navigator`]: inputs are buffered by sensor time and released in
//! one canonical order up to `newest IMU − window`, so the navigator (its alignment, map search
//! and integrity monitor as much as its engine) sees the same calls whatever the arrival order —
//! extractor workers finishing out of order live, the log's order offline. At equal times the
//! measurements come before the IMU sample, in the engine's order (GNSS, LIDARs, wheel speed):
//! the engine then applies them at that sample, as it would on a delayed horizon of its own.

use super::deskew::Sweep;
use super::engine::{EngineCounts, Output};
use super::navigator::Navigator;
use super::odometry::{WheelSpeed, ODOMETRY_KEY};
use super::GnssFix;
use crate::conventions::TimeNs;
use crate::ins::ImuSample;
use crate::lidar::ExtractedLine;
use crate::replay::Aiding;
use std::collections::BTreeMap;

/// One input of the navigator.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    Imu(ImuSample),
    Gnss(GnssFix),
    Lines {
        sensor: u8,
        t_ns: TimeNs,
        lines: Vec<ExtractedLine>,
        /// The scan's beam timing (default: instantaneous).
        sweep: Sweep,
    },
    Odometry(WheelSpeed),
}

/// Sorts after every measurement key (`0`, `1 + sensor`, [`ODOMETRY_KEY`]) at the same time.
const IMU_RANK: u16 = 256;

impl Input {
    fn key(&self) -> (TimeNs, u16) {
        match self {
            Input::Imu(s) => (s.t_ns, IMU_RANK),
            Input::Gnss(g) => (g.t_ns, 0),
            Input::Lines { sensor, t_ns, .. } => (*t_ns, 1 + *sensor as u16),
            Input::Odometry(w) => (w.t_ns, ODOMETRY_KEY as u16),
        }
    }
}

/// The navigator behind its time order, with the aids it applies.
pub struct Sequenced {
    pub nav: Navigator,
    pub aiding: Aiding,
    window_ns: TimeNs,
    pending: BTreeMap<(TimeNs, u16), Input>,
    newest_imu: TimeNs,
    /// Time of the last IMU sample released: measurements before it are late.
    released_imu: TimeNs,
    /// Refusals before the navigator, counted as the engine counts its own.
    pub counts: EngineCounts,
}

impl Sequenced {
    /// `window_ns`: how long inputs may lag the newest IMU sample (0 for a time-ordered log).
    pub fn new(nav: Navigator, aiding: Aiding, window_ns: TimeNs) -> Self {
        Self {
            nav,
            aiding,
            window_ns,
            pending: BTreeMap::new(),
            newest_imu: TimeNs::MIN,
            released_imu: TimeNs::MIN,
            counts: EngineCounts::default(),
        }
    }

    /// Newest IMU time taken (`i64::MIN` before any).
    pub fn newest_imu(&self) -> TimeNs {
        self.newest_imu
    }

    /// Take an input (one the aiding does not use is dropped); the navigator's outputs of what
    /// this releases are appended to `out`.
    pub fn push(&mut self, input: Input, out: &mut Vec<Output>) {
        if !self.admits(&input) {
            return;
        }
        let (t, rank) = input.key();
        if rank == IMU_RANK {
            self.newest_imu = t;
        } else if t < self.released_imu {
            self.counts.late_dropped += 1;
            return;
        }
        if self.pending.insert((t, rank), input).is_some() {
            self.counts.duplicate += 1;
        }
        self.release(self.newest_imu.saturating_sub(self.window_ns), out);
    }

    fn admits(&mut self, input: &Input) -> bool {
        match input {
            Input::Imu(s) if s.t_ns <= self.newest_imu => {
                self.counts.imu_not_increasing += 1;
                false
            }
            Input::Imu(s) if !s.is_finite() => {
                self.counts.imu_rejected += 1;
                false
            }
            Input::Imu(_) => true,
            Input::Gnss(_) => self.aiding.gnss,
            Input::Lines { .. } => self.aiding.lidar,
            Input::Odometry(_) => self.aiding.odo,
        }
    }

    /// Everything buffered, then the navigator's own buffer (end of a log).
    pub fn flush(&mut self, out: &mut Vec<Output>) {
        self.release(TimeNs::MAX, out);
        self.nav.flush(out);
    }

    fn release(&mut self, horizon: TimeNs, out: &mut Vec<Output>) {
        while let Some(entry) = self.pending.first_entry() {
            if entry.key().0 > horizon {
                break;
            }
            match entry.remove() {
                Input::Imu(s) => {
                    self.released_imu = s.t_ns;
                    self.nav.push_imu(s, out);
                }
                Input::Gnss(g) => self.nav.push_gnss(g),
                Input::Lines {
                    sensor,
                    t_ns,
                    lines,
                    sweep,
                } => self.nav.push_swept_lines(sensor, t_ns, lines, sweep),
                Input::Odometry(w) => self.nav.push_odometry(w),
            }
        }
    }

    /// The engine's counters with the refusals made here added.
    pub fn engine_counts(&self) -> EngineCounts {
        let mut c = self
            .nav
            .engine()
            .map(|e| e.counts.clone())
            .unwrap_or_default();
        c.late_dropped += self.counts.late_dropped;
        c.duplicate += self.counts.duplicate;
        c.imu_not_increasing += self.counts.imu_not_increasing;
        c.imu_rejected += self.counts.imu_rejected;
        c
    }
}
