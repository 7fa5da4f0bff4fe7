//! Every Zenoh key expression of the service, built in one place. Vehicle data lives under
//! `lins/<vehicle>/…`; the map is fleet-wide under `lins/fleet/map/…`.

use std::fmt;

pub const ROOT: &str = "lins";

/// A name usable as one key-expression chunk: non-empty, at most 64 characters of
/// `[A-Za-z0-9_.-]` (no `/`, no wildcards, no `$`).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Name(String);

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("'{0}' is not a valid name: use 1–64 characters of A–Z a–z 0–9 _ . -")]
pub struct BadName(pub String);

impl Name {
    pub fn new(s: &str) -> Result<Name, BadName> {
        let ok = !s.is_empty()
            && s.len() <= 64
            && s.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '.' || c == '-');
        if ok {
            Ok(Name(s.to_string()))
        } else {
            Err(BadName(s.to_string()))
        }
    }

    /// A vehicle name: a [`Name`] other than `fleet`, which is the map's namespace.
    pub fn vehicle(s: &str) -> Result<Name, BadName> {
        if s == "fleet" {
            return Err(BadName(s.to_string()));
        }
        Name::new(s)
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Name {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// `lins/<vehicle>/imu` — [`super::ImuMsg`], at the IMU rate.
pub fn imu(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/imu")
}

/// `lins/<vehicle>/lidar/<sensor>/scan/<shard>` — [`super::ScanMsg`], at the scan rate; scan
/// number `seq` goes to shard `seq mod shards`, so N extractor workers each take one shard.
pub fn scan(vehicle: &Name, sensor: &Name, shard: u32) -> String {
    format!("{ROOT}/{vehicle}/lidar/{sensor}/scan/{shard}")
}

/// `lins/<vehicle>/lidar/*/scan/<shard>` — what extractor worker `shard` subscribes to.
pub fn scan_shard_all_sensors(vehicle: &Name, shard: u32) -> String {
    format!("{ROOT}/{vehicle}/lidar/*/scan/{shard}")
}

/// `lins/<vehicle>/lidar/<sensor>/lines` — [`super::LinesMsg`], one per scan.
pub fn lines(vehicle: &Name, sensor: &Name) -> String {
    format!("{ROOT}/{vehicle}/lidar/{sensor}/lines")
}

/// `lins/<vehicle>/lidar/*/lines` — fusion's subscription to every sensor's lines.
pub fn lines_all(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/lidar/*/lines")
}

/// `lins/<vehicle>/lidar/*/scan/*` — every scan of a vehicle (the live view).
pub fn scan_all(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/lidar/*/scan/*")
}

/// `lins/<vehicle>/lidar/<sensor>/report` — [`super::LidarReportMsg`], per aided scan.
pub fn lidar_report(vehicle: &Name, sensor: &Name) -> String {
    format!("{ROOT}/{vehicle}/lidar/{sensor}/report")
}

/// `lins/<vehicle>/lidar/*/report` — every sensor's reports.
pub fn lidar_report_all(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/lidar/*/report")
}

/// `lins/<vehicle>/sim/truth` — [`super::NavMsg`] of the true state (σ = 0), from a
/// simulated vehicle only, at the truth rate.
pub fn truth(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/sim/truth")
}

/// `lins/<vehicle>/gnss` — [`super::GnssMsg`], at the GNSS rate.
pub fn gnss(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/gnss")
}

/// `lins/<vehicle>/odom` — [`super::OdomMsg`], wheel speed at the bus rate.
pub fn odom(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/odom")
}

/// `lins/<vehicle>/nav` — [`super::NavMsg`], the propagator's output at the IMU rate.
pub fn nav(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/nav")
}

/// `lins/<vehicle>/nav/resume` — the propagator's queryable: empty query in,
/// [`super::ResumeMsg`] out (what a restarted fusion resumes from).
pub fn nav_resume(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/nav/resume")
}

/// `lins/<vehicle>/fusion/state` — [`super::FusionStateMsg`], fusion's snapshots.
pub fn fusion_state(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/fusion/state")
}

/// `lins/<vehicle>/fusion/progress` — [`super::ProgressMsg`], after each measurement received.
pub fn fusion_progress(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/fusion/progress")
}

/// `lins/<vehicle>/control` — [`super::ControlMsg`].
pub fn control(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/control")
}

/// `lins/fleet/map/query` — queryable: [`super::MapQuery`] in, [`super::MapReply`] out.
pub fn map_query() -> String {
    format!("{ROOT}/fleet/map/query")
}

/// `lins/fleet/map/update` — queryable: [`super::MapUpdate`] in, [`super::MapUpdateAck`] out.
pub fn map_update() -> String {
    format!("{ROOT}/fleet/map/update")
}

/// `lins/fleet/map/updates` — [`super::MapNotice`], published after each accepted update.
pub fn map_notices() -> String {
    format!("{ROOT}/fleet/map/updates")
}

/// `lins/fleet/map/evidence/<vehicle>` — [`super::MapEvidenceMsg`], a vehicle's map evidence
/// per pass. The sender's name is in the key so that the routers' access control, which
/// allows each vehicle's certificate only its own key, binds the evidence to its sender.
pub fn map_evidence(vehicle: &Name) -> String {
    format!("{ROOT}/fleet/map/evidence/{vehicle}")
}

/// `lins/fleet/map/evidence/*` — every vehicle's evidence (the map server's subscription).
pub fn map_evidence_all() -> String {
    format!("{ROOT}/fleet/map/evidence/*")
}

/// The vehicle an evidence key names (`None` for any other key).
pub fn evidence_sender(key: &str) -> Option<&str> {
    key.strip_prefix(ROOT)?
        .strip_prefix("/fleet/map/evidence/")
        .filter(|v| !v.is_empty() && !v.contains('/'))
}

/// `lins/<vehicle>/health/<stage>` — liveliness token of a stage (the map server's under
/// `lins/fleet/health/…`).
pub fn health(vehicle: &Name, stage: &str) -> String {
    format!("{ROOT}/{vehicle}/health/{stage}")
}

/// `lins/<vehicle>/health/*` — every stage token of a vehicle, for liveliness queries.
pub fn health_all(vehicle: &Name) -> String {
    format!("{ROOT}/{vehicle}/health/*")
}

/// The namespace of fleet-wide stages (the map server's liveliness token).
pub fn fleet() -> Name {
    Name("fleet".to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_single_chunks() {
        for bad in ["", "a/b", "*", "**", "a$b", "x?", "a b", &"v".repeat(65)] {
            assert!(Name::new(bad).is_err(), "{bad:?}");
        }
        for good in ["car-7", "lidar_left", "v1.2"] {
            assert!(Name::new(good).is_ok());
        }
    }

    #[test]
    fn keys_are_scoped() {
        let (v, s) = (Name::new("car7").unwrap(), Name::new("right").unwrap());
        assert_eq!(imu(&v), "lins/car7/imu");
        assert_eq!(scan(&v, &s, 2), "lins/car7/lidar/right/scan/2");
        assert_eq!(scan_shard_all_sensors(&v, 2), "lins/car7/lidar/*/scan/2");
        assert_eq!(lines(&v, &s), "lins/car7/lidar/right/lines");
        assert_eq!(lines_all(&v), "lins/car7/lidar/*/lines");
        assert_eq!(gnss(&v), "lins/car7/gnss");
        assert_eq!(scan_all(&v), "lins/car7/lidar/*/scan/*");
        assert_eq!(lidar_report(&v, &s), "lins/car7/lidar/right/report");
        assert_eq!(lidar_report_all(&v), "lins/car7/lidar/*/report");
        assert_eq!(truth(&v), "lins/car7/sim/truth");
        assert_eq!(nav(&v), "lins/car7/nav");
        assert_eq!(nav_resume(&v), "lins/car7/nav/resume");
        assert_eq!(health_all(&v), "lins/car7/health/*");
        assert_eq!(
            health(&fleet(), "map-server"),
            "lins/fleet/health/map-server"
        );
        assert_eq!(fusion_state(&v), "lins/car7/fusion/state");
        assert_eq!(fusion_progress(&v), "lins/car7/fusion/progress");
        assert_eq!(control(&v), "lins/car7/control");
        assert_eq!(map_query(), "lins/fleet/map/query");
        assert_eq!(map_update(), "lins/fleet/map/update");
        assert_eq!(map_notices(), "lins/fleet/map/updates");
        assert_eq!(
            map_evidence(&Name::vehicle("car1").unwrap()),
            "lins/fleet/map/evidence/car1"
        );
        assert_eq!(map_evidence_all(), "lins/fleet/map/evidence/*");
        assert_eq!(
            evidence_sender("lins/fleet/map/evidence/car1"),
            Some("car1")
        );
        assert_eq!(evidence_sender("lins/fleet/map/evidence/car1/x"), None);
        assert_eq!(evidence_sender("lins/fleet/map/evidence/"), None);
        assert_eq!(evidence_sender("lins/fleet/map/query"), None);
        assert_eq!(health(&v, "fusion"), "lins/car7/health/fusion");
        // vehicle data never lands in the fleet namespace
        assert!(Name::vehicle("fleet").is_err() && Name::new("fleet").is_ok());
    }
}
