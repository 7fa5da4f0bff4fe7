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
}
