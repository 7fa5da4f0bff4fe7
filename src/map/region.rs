//! The region of the fleet map a vehicle keeps: fetched around a centre, fetched again when
//! the vehicle has moved `refresh_m` from it or when an update of one of its tiles is announced
//! (updates elsewhere in the city cost the vehicle nothing), one fetch at a time; a reply older
//! than the map in use is ignored.

use super::update::{tile_of_point, Tile, TileVersion};
use std::collections::BTreeMap;

/// A cached region and its refresh rule.
#[derive(Debug, Clone, PartialEq)]
pub struct CachedRegion {
    pub center: [f64; 2],
    pub radius_m: f64,
    pub refresh_m: f64,
    /// Version of the map in use.
    pub version: u64,
    /// Versions of the region's tiles in use (absent: 0).
    tiles: BTreeMap<Tile, u64>,
    in_flight: bool,
    /// The last fetch failed: the next position fetches again (a notice sent meanwhile may
    /// have been lost with the map server).
    retry: bool,
}

impl CachedRegion {
    pub fn new(center: [f64; 2], radius_m: f64, refresh_m: f64) -> CachedRegion {
        CachedRegion {
            center,
            radius_m,
            refresh_m,
            version: 0,
            tiles: BTreeMap::new(),
            in_flight: false,
            retry: false,
        }
    }

    /// The vehicle is at `p` (north, east): the centre to fetch around, when it is time.
    pub fn on_position(&mut self, p: [f64; 2]) -> Option<[f64; 2]> {
        let moved = (p[0] - self.center[0]).hypot(p[1] - self.center[1]);
        ((moved > self.refresh_m || self.retry) && !self.in_flight).then(|| {
            self.center = p;
            self.in_flight = true;
            self.retry = false;
            p
        })
    }

    /// An update changed `tiles`: fetch the region again if one of its tiles is newer than
    /// the one in use.
    pub fn on_notice(&mut self, tiles: &[TileVersion]) -> Option<[f64; 2]> {
        let r = self.radius_m;
        let lo = tile_of_point([self.center[0] - r, self.center[1] - r]);
        let hi = tile_of_point([self.center[0] + r, self.center[1] + r]);
        let inside = |t: &Tile| (lo[0]..=hi[0]).contains(&t[0]) && (lo[1]..=hi[1]).contains(&t[1]);
        let newer = tiles
            .iter()
            .any(|t| inside(&t.tile) && t.version > self.tiles.get(&t.tile).copied().unwrap_or(0));
        newer.then(|| {
            self.in_flight = true;
            self.center
        })
    }

    /// A fetch answered with `version` and its tiles' versions: whether to use its planes.
    pub fn on_reply(&mut self, version: u64, tiles: &[TileVersion]) -> bool {
        self.in_flight = false;
        let newer = version >= self.version;
        if newer {
            self.version = version;
            self.tiles = tiles.iter().map(|t| (t.tile, t.version)).collect();
        }
        newer
    }

    /// A fetch failed (no map server answered): the next position fetches again.
    pub fn on_failure(&mut self) {
        self.in_flight = false;
        self.retry = true;
    }

    /// A reply was held back (see [`ShrinkGuard`]): the guard's confirmation fetches again.
    pub fn on_held(&mut self) {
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

    fn tv(tile: Tile, version: u64) -> TileVersion {
        TileVersion { tile, version }
    }

    #[test]
    fn refetches_after_moving_and_on_newer_tiles_of_the_region_only() {
        let mut r = CachedRegion::new([0.0, 0.0], 3000.0, 1000.0);
        assert_eq!(r.on_position([600.0, 700.0]), None, "921 m: not yet");
        assert_eq!(r.on_position([800.0, 700.0]), Some([800.0, 700.0]));
        assert_eq!(r.on_position([5000.0, 0.0]), None, "one fetch at a time");
        assert!(r.on_reply(3, &[tv([1, 2], 3)]));
        assert_eq!(r.version, 3);
        assert_eq!(r.on_notice(&[tv([1, 2], 3)]), None, "not newer");
        // 40 km north: a tile outside the 3 km region
        assert_eq!(r.on_notice(&[tv([160, 2], 4)]), None, "not in the region");
        assert_eq!(r.on_notice(&[tv([1, 2], 4)]), Some([800.0, 700.0]));
        assert!(!r.on_reply(2, &[]), "an older reply is ignored");
        assert_eq!(r.version, 3);
        assert_eq!(
            r.on_notice(&[tv([-5, 0], 5)]),
            Some([800.0, 700.0]),
            "a tile never seen"
        );
        r.on_failure();
        assert_eq!(r.on_position([5000.0, 0.0]), Some([5000.0, 0.0]));
        // a failed fetch is retried at the next position, however near; a held one is not
        r.on_failure();
        assert_eq!(r.on_position([5000.0, 1.0]), Some([5000.0, 1.0]));
        assert_eq!(r.on_position([5000.0, 2.0]), None, "in flight");
        r.on_held();
        assert_eq!(r.on_position([5000.0, 3.0]), None);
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
