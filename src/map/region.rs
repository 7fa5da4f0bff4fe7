//! The region of the fleet map a vehicle keeps: fetched around a centre, fetched again when
//! the vehicle has moved `refresh_m` from it or when a newer map version is announced, one
//! fetch at a time; a reply older than the map in use is ignored.

/// A cached region and its refresh rule.
#[derive(Debug, Clone, PartialEq)]
pub struct CachedRegion {
    pub center: [f64; 2],
    pub radius_m: f64,
    pub refresh_m: f64,
    /// Version of the map in use.
    pub version: u64,
    in_flight: bool,
}

impl CachedRegion {
    pub fn new(center: [f64; 2], radius_m: f64, refresh_m: f64) -> CachedRegion {
        CachedRegion {
            center,
            radius_m,
            refresh_m,
            version: 0,
            in_flight: false,
        }
    }

    /// The vehicle is at `p` (north, east): the centre to fetch around, when it is time.
    pub fn on_position(&mut self, p: [f64; 2]) -> Option<[f64; 2]> {
        let moved = (p[0] - self.center[0]).hypot(p[1] - self.center[1]);
        (moved > self.refresh_m && !self.in_flight).then(|| {
            self.center = p;
            self.in_flight = true;
            p
        })
    }

    /// A newer version was announced: fetch the current region again.
    pub fn on_notice(&mut self, version: u64) -> Option<[f64; 2]> {
        (version > self.version).then(|| {
            self.in_flight = true;
            self.center
        })
    }

    /// A fetch answered with `version`: whether to use its planes.
    pub fn on_reply(&mut self, version: u64) -> bool {
        self.in_flight = false;
        let newer = version >= self.version;
        if newer {
            self.version = version;
        }
        newer
    }

    /// A fetch failed: the next position or notice may try again.
    pub fn on_failure(&mut self) {
        self.in_flight = false;
    }
}

/// Fraction of the map in use a reply may remove at once; more is held until confirmed.
pub const MAX_SHRINK: f64 = 0.5;

/// Sensor time a shrinking reply is held before a second fetch may confirm it.
pub const CONFIRM_AFTER_NS: i64 = 10_000_000_000;

/// What to do with a map reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapVerdict {
    Use,
    /// It empties or shrinks the map in use by more than the allowed fraction: kept aside.
    Held,
}

/// A reply that empties the map in use or removes more than `max_shrink` of its planes is not
/// used at once (a map server started on the wrong file, or an impostor, would blind the
/// LIDAR aiding): it is held, and used only when a fetch at least `confirm_after_ns` later
/// answers the same version with as few planes.
#[derive(Debug, Clone, PartialEq)]
pub struct ShrinkGuard {
    pub max_shrink: f64,
    pub confirm_after_ns: i64,
    /// (version, planes, sensor time first seen, confirmation fetch asked for)
    held: Option<(u64, usize, i64, bool)>,
}

impl Default for ShrinkGuard {
    fn default() -> Self {
        ShrinkGuard {
            max_shrink: MAX_SHRINK,
            confirm_after_ns: CONFIRM_AFTER_NS,
            held: None,
        }
    }
}

impl ShrinkGuard {
    /// A reply of `planes` planes at `version`, with `in_use` planes in the map in use, at
    /// sensor time `now_ns`.
    pub fn judge(&mut self, in_use: usize, version: u64, planes: usize, now_ns: i64) -> MapVerdict {
        let floor = (1.0 - self.max_shrink) * in_use as f64;
        if in_use == 0 || (planes > 0 && planes as f64 >= floor) {
            self.held = None;
            return MapVerdict::Use;
        }
        match self.held {
            Some((v, n, since, _)) if v == version && n == planes => {
                if now_ns - since >= self.confirm_after_ns {
                    self.held = None;
                    MapVerdict::Use
                } else {
                    MapVerdict::Held
                }
            }
            _ => {
                self.held = Some((version, planes, now_ns, false));
                MapVerdict::Held
            }
        }
    }

    /// Whether to fetch again now to confirm a held reply (once per held reply).
    pub fn confirmation_due(&mut self, now_ns: i64) -> bool {
        match &mut self.held {
            Some((_, _, since, asked)) if !*asked && now_ns - *since >= self.confirm_after_ns => {
                *asked = true;
                true
            }
            _ => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refetches_after_moving_and_on_newer_versions_only() {
        let mut r = CachedRegion::new([0.0, 0.0], 3000.0, 1000.0);
        assert_eq!(r.on_position([600.0, 700.0]), None, "921 m: not yet");
        assert_eq!(r.on_position([800.0, 700.0]), Some([800.0, 700.0]));
        assert_eq!(r.on_position([5000.0, 0.0]), None, "one fetch at a time");
        assert!(r.on_reply(3));
        assert_eq!(r.version, 3);
        assert_eq!(r.on_notice(3), None, "not newer");
        assert_eq!(r.on_notice(4), Some([800.0, 700.0]));
        assert!(!r.on_reply(2), "an older reply is ignored");
        assert_eq!(r.version, 3);
        r.on_failure();
        assert_eq!(r.on_position([5000.0, 0.0]), Some([5000.0, 0.0]));
    }

    #[test]
    fn a_reply_that_empties_or_halves_the_map_is_held_until_confirmed() {
        let mut g = ShrinkGuard::default();
        assert_eq!(g.judge(0, 0, 389, 0), MapVerdict::Use, "the first map");
        assert_eq!(g.judge(389, 1, 300, 0), MapVerdict::Use, "−23 %");
        assert_eq!(g.judge(389, 999, 0, 1_000), MapVerdict::Held, "empty");
        assert!(!g.confirmation_due(5_000_000_000));
        assert_eq!(
            g.judge(389, 999, 0, 5_000_000_000),
            MapVerdict::Held,
            "too soon"
        );
        assert!(g.confirmation_due(10_000_001_000));
        assert!(!g.confirmation_due(10_000_002_000), "asked once");
        assert_eq!(
            g.judge(389, 999, 0, 10_000_001_000),
            MapVerdict::Use,
            "confirmed"
        );
        assert_eq!(g.judge(389, 3, 100, 0), MapVerdict::Held, "−74 %");
        assert_eq!(
            g.judge(389, 4, 100, 20_000_000_000),
            MapVerdict::Held,
            "another reply"
        );
    }
}
