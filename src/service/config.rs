//! Stage configuration: one TOML file holds every parameter of every stage (a process reads the
//! sections of the stages it runs); each value can be overridden by a command-line flag.
//! `deploy/` has the files of a two-computer vehicle and a fleet map server.

use super::map_client::MapSource;
use super::ZenohOpts;
use crate::conventions::ms_to_ns;
use anyhow::Context as _;
use serde::Deserialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StageConfig {
    /// Vehicle name: key expressions `lins/<vehicle>/…`.
    pub vehicle: String,
    pub zenoh: ZenohOpts,
    /// HTTP address of `/metrics` and `/health` (e.g. `127.0.0.1:9101`); none: not served.
    pub metrics: Option<String>,
    /// A file holding the bearer token `/metrics`, `/health` and the live view require (needed
    /// to serve them on an address other than loopback).
    pub metrics_token_file: Option<PathBuf>,
    pub description: Description,
    pub fusion: FusionSection,
    pub extractor: ExtractorSection,
    pub propagator: PropagatorSection,
    pub map_server: MapServerSection,
    pub vehicle_sim: VehicleSimSection,
}

impl Default for StageConfig {
    fn default() -> Self {
        StageConfig {
            vehicle: "car1".into(),
            zenoh: ZenohOpts::default(),
            metrics: None,
            metrics_token_file: None,
            description: Description::default(),
            fusion: FusionSection::default(),
            extractor: ExtractorSection::default(),
            propagator: PropagatorSection::default(),
            map_server: MapServerSection::default(),
            vehicle_sim: VehicleSimSection::default(),
        }
    }
}

/// What vehicle this is: its sensors, their extrinsics, the filter's configuration and initial
/// state — from a scenario (name or TOML file, with its noise seed) or a log's header.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Description {
    pub scenario: Option<String>,
    pub seed: Option<u64>,
    pub log: Option<PathBuf>,
}

impl Default for Description {
    fn default() -> Self {
        Description {
            scenario: Some("urban-canyon".into()),
            seed: None,
            log: None,
        }
    }
}

/// Where fusion's map comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MapChoice {
    /// The fleet map server, by region around the vehicle.
    Remote,
    /// The vehicle description's own map (a scenario's or a log's).
    Description,
}

impl std::str::FromStr for MapChoice {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<MapChoice> {
        match s {
            "remote" => Ok(MapChoice::Remote),
            "description" => Ok(MapChoice::Description),
            _ => anyhow::bail!("fusion map '{s}': use remote or description"),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FusionSection {
    /// How late a measurement may arrive (ms of sensor time).
    pub window_ms: u64,
    /// Snapshot period (ms, on the IMU grid).
    pub snapshot_ms: u64,
    pub map: MapChoice,
    pub map_radius_m: f64,
    pub map_refresh_m: f64,
    /// Resume from the propagator's state when (re)starting.
    pub resume: bool,
    /// The aids applied, spelled as `--aiding` (default `gnss+lidar+odo`: wheel speed is used
    /// when the car publishes it). Add `+nhc` once `filter.odometry.rear_axle_m` of the vehicle
    /// description is measured: the constraint holds at the rear axle only.
    pub aiding: crate::replay::Aiding,
    /// Align from the data (standstill, GNSS heading, or a map search) even when the vehicle
    /// description has an initial state; without one fusion always does.
    pub self_init: bool,
    /// On integrity `lost`, re-initialize position and heading by a map search (off: only
    /// report it; the search can be wrong-but-confident, see `fusion::navigator`).
    pub reinit_on_lost: bool,
    /// On integrity `lost` with GNSS refused, move to the fix when the LIDAR fits the map
    /// there no worse than at the estimate (`fusion::reanchor`; on by default).
    pub reanchor_on_gnss: bool,
    /// Publish map evidence for the fleet's change detection: `off` (absent), or every this
    /// many seconds of sensor time (0: at the end of each log only).
    pub evidence_every_s: Option<f64>,
}

impl Default for FusionSection {
    fn default() -> Self {
        FusionSection {
            window_ms: 300,
            snapshot_ms: 100,
            map: MapChoice::Remote,
            map_radius_m: 3000.0,
            map_refresh_m: 1000.0,
            resume: true,
            aiding: crate::replay::Aiding {
                odo: true,
                ..crate::replay::Aiding::GnssLidar
            },
            self_init: false,
            reinit_on_lost: false,
            reanchor_on_gnss: true,
            evidence_every_s: None,
        }
    }
}

impl FusionSection {
    pub fn opts(&self) -> anyhow::Result<super::fusion::FusionOpts> {
        let map = match self.map {
            MapChoice::Remote => MapSource::Remote {
                radius_m: self.map_radius_m,
                refresh_m: self.map_refresh_m,
            },
            MapChoice::Description => MapSource::Description,
        };
        if self.snapshot_ms == 0 || self.window_ms > 60_000 {
            return Err(anyhow::anyhow!(
                "fusion needs snapshot_ms > 0 and window_ms ≤ 60000"
            ));
        }
        Ok(super::fusion::FusionOpts {
            window_ns: ms_to_ns(self.window_ms),
            snapshot_every_ns: ms_to_ns(self.snapshot_ms),
            map,
            resume: self.resume,
            aiding: self.aiding,
            self_init: self.self_init,
            navigator: crate::fusion::navigator::NavigatorConfig {
                reinit_on_lost: self.reinit_on_lost,
                reanchor: crate::fusion::reanchor::ReanchorConfig {
                    enabled: self.reanchor_on_gnss,
                    ..Default::default()
                },
                ..Default::default()
            },
            evidence_every_ns: match self.evidence_every_s {
                Some(s) if s.is_finite() && s >= 0.0 => Some(crate::conventions::s_to_ns(s)),
                Some(_) => return Err(anyhow::anyhow!("fusion: evidence_every_s must be >= 0")),
                None => None,
            },
        })
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExtractorSection {
    /// Shards the vehicle's scans are split into (scan `seq` → shard `seq mod shards`).
    pub shards: u32,
    /// The shards this process works on (empty: all).
    pub serve: Vec<u32>,
    /// Fault injection: delay each output by up to this (ms), reordering them. 0 in service.
    pub inject_delay_ms: u64,
}

impl Default for ExtractorSection {
    fn default() -> Self {
        ExtractorSection {
            shards: 1,
            serve: vec![],
            inject_delay_ms: 0,
        }
    }
}

impl ExtractorSection {
    pub fn served(&self) -> anyhow::Result<Vec<u32>> {
        if self.shards == 0 {
            return Err(anyhow::anyhow!("extractor.shards must be ≥ 1"));
        }
        if let Some(s) = self.serve.iter().find(|s| **s >= self.shards) {
            return Err(anyhow::anyhow!("shard {s} ≥ shards {}", self.shards));
        }
        Ok(if self.serve.is_empty() {
            (0..self.shards).collect()
        } else {
            self.serve.clone()
        })
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PropagatorSection {
    /// Dead reckoning when no fusion snapshot is newer than this behind the IMU (ms).
    pub stale_after_ms: u64,
}

impl Default for PropagatorSection {
    fn default() -> Self {
        PropagatorSection {
            stale_after_ms: 2000,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapServerSection {
    /// The database (`[map_server.store]`, `backend = "sqlite"` or `"postgres"`).
    pub store: crate::store::StoreConfig,
    /// A `map_store/` JSON map loaded into the store when it is empty.
    pub seed: Option<PathBuf>,
    pub max_ops: usize,
    pub max_bytes: usize,
    pub max_planes_per_tile: u64,
    /// Change detection from the fleet's evidence: `apply`, `review` or `off`.
    pub changes: super::map_server::ChangeMode,
    /// The rule's thresholds (`[map_server.change_rule]`; see `map::change`).
    pub change_rule: crate::map::change::ChangeRule,
    /// The fleet's vehicle names; evidence from others is refused and counted.
    pub fleet_vehicles: Vec<String>,
    /// Where `review` queues proposals (JSON lines).
    pub review_file: Option<PathBuf>,
    /// How long a stored pass of evidence counts (s); older passes are pruned from the store.
    pub evidence_keep_s: u64,
}

impl Default for MapServerSection {
    fn default() -> Self {
        let l = crate::map::update::Limits::default();
        MapServerSection {
            store: crate::store::StoreConfig::Sqlite {
                path: PathBuf::from("map_store/urban-canyon.db"),
            },
            seed: Some(PathBuf::from("map_store/urban-canyon.json")),
            max_ops: l.max_ops,
            max_bytes: l.max_bytes,
            max_planes_per_tile: l.max_planes_per_tile,
            changes: Default::default(),
            change_rule: Default::default(),
            fleet_vehicles: Vec::new(),
            review_file: None,
            evidence_keep_s: super::map_server::DEFAULT_KEEP_S,
        }
    }
}

impl MapServerSection {
    pub fn serve(&self) -> super::map_server::MapServe {
        super::map_server::MapServe {
            store: self.store.clone(),
            seed: self.seed.clone(),
            limits: crate::map::update::Limits {
                max_ops: self.max_ops,
                max_bytes: self.max_bytes,
                max_planes_per_tile: self.max_planes_per_tile,
                ..Default::default()
            },
            changes: super::map_server::ChangeServe {
                mode: self.changes,
                rule: self.change_rule.clone(),
                vehicles: self.fleet_vehicles.clone(),
                review_file: self.review_file.clone(),
                keep_ns: (self.evidence_keep_s.min(i64::MAX as u64 / 1_000_000_000) * 1_000_000_000)
                    as i64,
            },
        }
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleSimSection {
    /// Multiple of real time.
    pub speed: f64,
    /// Pace on fusion's progress instead of the clock (exact replays).
    pub paced: bool,
    /// Scan shards to publish to (the extractors' `shards`).
    pub shards: u32,
}

impl Default for VehicleSimSection {
    fn default() -> Self {
        VehicleSimSection {
            speed: 1.0,
            paced: false,
            shards: 1,
        }
    }
}

impl StageConfig {
    /// Read a config file (TOML); unknown keys are errors, missing ones take defaults.
    pub fn load(path: &Path) -> anyhow::Result<StageConfig> {
        let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
        let c: StageConfig = toml::from_str(&text).with_context(|| path.display().to_string())?;
        c.validate().with_context(|| path.display().to_string())?;
        Ok(c)
    }

    /// The numbers of every section within their domains; the error names the key.
    pub fn validate(&self) -> Result<(), crate::fusion::ParamError> {
        use crate::fusion::validate::Rules;
        let f = &self.fusion;
        let r = Rules { prefix: "fusion." };
        let at_least_1 = |n: u64| n >= 1;
        r.check(
            "snapshot_ms",
            f.snapshot_ms as f64,
            at_least_1(f.snapshot_ms),
            "ms, ≥ 1",
        )?;
        let w = f.window_ms;
        r.check(
            "window_ms",
            w as f64,
            w <= 60_000,
            "ms, at most 60 000 (a minute of data held)",
        )?;
        r.positive("map_radius_m", f.map_radius_m)?;
        let refresh = f.map_refresh_m;
        let fits = refresh > 0.0 && refresh <= f.map_radius_m;
        r.check(
            "map_refresh_m",
            refresh,
            fits,
            "m, > 0 and ≤ map_radius_m (else the car leaves its map)",
        )?;
        if let Some(e) = f.evidence_every_s {
            r.non_negative("evidence_every_s", e)?;
        }
        let p = &self.propagator;
        let r = Rules {
            prefix: "propagator.",
        };
        r.check(
            "stale_after_ms",
            p.stale_after_ms as f64,
            at_least_1(p.stale_after_ms),
            "ms, ≥ 1",
        )?;
        let m = &self.map_server;
        let r = Rules {
            prefix: "map_server.",
        };
        for (key, n) in [
            ("max_ops", m.max_ops as u64),
            ("max_bytes", m.max_bytes as u64),
            ("max_planes_per_tile", m.max_planes_per_tile),
        ] {
            r.check(
                key,
                n as f64,
                at_least_1(n),
                "≥ 1 (0 would refuse every update)",
            )?;
        }
        let v = &self.vehicle_sim;
        let r = Rules {
            prefix: "vehicle_sim.",
        };
        r.positive("speed", v.speed)?;
        r.check("shards", v.shards as f64, v.shards >= 1, "≥ 1")?;
        let r = Rules {
            prefix: "extractor.",
        };
        let x = &self.extractor;
        r.check("shards", x.shards as f64, x.shards >= 1, "≥ 1")
    }

    /// Who may read the HTTP endpoints (`metrics_token_file`).
    pub fn http_access(&self) -> anyhow::Result<super::telemetry::HttpAccess> {
        match &self.metrics_token_file {
            Some(p) => super::telemetry::HttpAccess::from_token_file(p),
            None => Ok(Default::default()),
        }
    }

    pub fn vehicle_name(&self) -> anyhow::Result<crate::msg::keys::Name> {
        crate::msg::keys::Name::vehicle(&self.vehicle).map_err(anyhow::Error::msg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_deploy_config_parses_and_is_valid() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/deploy");
        let mut n = 0;
        for entry in walk(Path::new(dir)) {
            // scenarios, ROS topic mappings and the PKI's identities are other formats (their
            // own tests load them)
            if entry.extension().is_some_and(|e| e == "toml")
                && !entry.starts_with(format!("{dir}/scenarios"))
                && !entry.starts_with(format!("{dir}/ros"))
                && !entry.starts_with(format!("{dir}/pki"))
            {
                let c = StageConfig::load(&entry).unwrap();
                c.vehicle_name().unwrap();
                c.fusion.opts().unwrap();
                c.extractor.served().unwrap();
                n += 1;
            }
        }
        assert!(n >= 4, "deploy/ holds the stage configs ({n} found)");
    }

    fn walk(p: &Path) -> Vec<PathBuf> {
        let mut out = vec![];
        for e in std::fs::read_dir(p).unwrap() {
            let path = e.unwrap().path();
            if path.is_dir() {
                out.extend(walk(&path));
            } else {
                out.push(path);
            }
        }
        out
    }

    #[test]
    fn numbers_outside_their_domains_name_the_key() {
        let refused = |toml_text: &str| {
            let c: StageConfig = toml::from_str(toml_text).unwrap();
            c.validate().expect_err(toml_text).to_string()
        };
        let cases = [
            ("[fusion]\nsnapshot_ms = 0", "fusion.snapshot_ms = 0"),
            (
                "[fusion]\nmap_refresh_m = 5000.0",
                "fusion.map_refresh_m = 5000",
            ),
            ("[fusion]\nmap_radius_m = -1.0", "fusion.map_radius_m = -1"),
            ("[map_server]\nmax_bytes = 0", "map_server.max_bytes = 0"),
            ("[vehicle_sim]\nspeed = 0.0", "vehicle_sim.speed = 0"),
            ("[extractor]\nshards = 0", "extractor.shards = 0"),
        ];
        for (text, want) in cases {
            let e = refused(text);
            assert!(e.starts_with(want), "{text}: {e}");
        }
        StageConfig::default().validate().unwrap();
    }

    #[test]
    fn unknown_keys_are_refused() {
        assert!(toml::from_str::<StageConfig>("vehicle = \"a\"\n[fusion]\nwindw_ms = 3").is_err());
        let c: StageConfig = toml::from_str("[fusion]\nwindow_ms = 500").unwrap();
        assert_eq!(c.fusion.window_ms, 500);
        assert_eq!(c.fusion.snapshot_ms, 100);
    }
}
