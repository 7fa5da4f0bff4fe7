//! The command line (clap): every command's flags, converted into the library's options. The
//! binary's only other module is `main`, which dispatches.

use clap::{Args, Parser, Subcommand, ValueEnum};
use lidar_ins::app::run::{RunInput, RunOpts};
use lidar_ins::app::stages::StageOverrides;
use lidar_ins::fusion::deskew::Deskew;
use lidar_ins::fusion::init::InitMode;
use lidar_ins::replay::Aiding;
use lidar_ins::service::config::MapChoice;
use lidar_ins::service::Mode;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "lidar-ins",
    version,
    about = "2D-LIDAR-aided INS (Zhao & Farrell 2013): estimation core, service stages and tools"
)]
pub struct Cli {
    #[command(subcommand)]
    pub cmd: Cmd,
}

#[derive(Subcommand)]
pub enum Cmd {
    /// Run the service — map server, extractor workers, fusion, propagator, live view — over one
    /// Zenoh peer session, fed by a simulated drive or a log (paced on fusion's progress, or
    /// live with --speed); prints the pose stream, the metrics address and the accuracy.
    Run(RunArgs),
    /// Extractor stage: scans of the served shards in, lines out.
    Extractor {
        #[command(flatten)]
        session: SessionArgs,
        #[command(flatten)]
        vehicle: VehicleArgs,
        /// Shards the scans are split into (scan seq → shard seq mod shards).
        #[arg(long)]
        shards: Option<u32>,
        /// Shards this process serves (repeatable; default all).
        #[arg(long)]
        serve: Vec<u32>,
    },
    /// Map server stage: the fleet map by region, compare-and-set updates, notices.
    MapServer {
        #[command(flatten)]
        session: SessionArgs,
        #[command(flatten)]
        metrics: MetricsArgs,
        /// A map (`lidar-ins-map` JSON, schemas/map_store.md) loaded into an empty store; alone,
        /// the store is SQLite beside it (`FILE.db`).
        #[arg(long)]
        file: Option<PathBuf>,
        /// The store: `sqlite:PATH` or `postgres:CONNINFO` (default: the config's).
        #[arg(long)]
        store: Option<String>,
    },
    /// INS propagator stage: IMU in, navigation state out at the IMU rate, re-based on fusion.
    Propagator {
        #[command(flatten)]
        session: SessionArgs,
        #[command(flatten)]
        vehicle: VehicleArgs,
        /// Dead reckoning when fusion has been silent this long (ms of IMU time).
        #[arg(long)]
        stale_after_ms: Option<u64>,
    },
    /// Fusion EKF stage: IMU, lines and GNSS in, snapshots with covariance out.
    Fusion {
        #[command(flatten)]
        session: SessionArgs,
        #[command(flatten)]
        vehicle: VehicleArgs,
        /// How late a measurement may arrive (ms).
        #[arg(long)]
        window_ms: Option<u64>,
        /// Map source: remote (the map server) or description.
        #[arg(long)]
        map: Option<MapChoice>,
        /// Start from the description's initial state even if a propagator has a state.
        #[arg(long)]
        no_resume: bool,
    },
    /// A simulated vehicle: publishes raw IMU, scans and GNSS in real time (or --speed N).
    VehicleSim {
        #[command(flatten)]
        session: SessionArgs,
        #[command(flatten)]
        vehicle: VehicleArgs,
        #[arg(long)]
        speed: Option<f64>,
        /// Pace on fusion's progress instead of the clock (exact at any speed).
        #[arg(long)]
        paced: bool,
        /// Scan shards (the extractors' --shards).
        #[arg(long)]
        shards: Option<u32>,
    },
    /// The live view (paper Figs. 2, 4, 5 in a browser) of a vehicle's running stages; the page
    /// is served on --metrics (default 127.0.0.1:9180).
    Viz {
        #[command(flatten)]
        session: SessionArgs,
        #[command(flatten)]
        metrics: MetricsArgs,
        /// Vehicle name (key expressions lins/<vehicle>/…).
        #[arg(long)]
        vehicle: Option<String>,
    },
    /// A ROS 2 node over rmw_zenoh: the mapped sensor topics in (as the vehicle's raw data),
    /// nav_msgs/Odometry, PoseWithCovarianceStamped, /tf and /diagnostics out
    /// (--config deploy/ros/bridge.toml; schemas/ros.md).
    RosBridge {
        #[command(flatten)]
        session: SessionArgs,
        #[command(flatten)]
        metrics: MetricsArgs,
        /// Vehicle name (key expressions lins/<vehicle>/…).
        #[arg(long)]
        vehicle: Option<String>,
    },
    /// A Zenoh router for stages on several computers (stands in for zenohd).
    Router {
        #[command(flatten)]
        session: SessionArgs,
        #[command(flatten)]
        metrics: MetricsArgs,
    },
    /// Issue the fleet CA (when OUT has none) and a TLS certificate to every identity of the
    /// file without one (OUT/<identity>.pem, .key; see deploy/pki/).
    Pki {
        /// Who gets a certificate (e.g. deploy/pki/identities.toml).
        #[arg(long)]
        identities: PathBuf,
        /// Directory of the CA and the certificates (keys written owner-only).
        #[arg(long)]
        out: PathBuf,
    },
    /// Send a fleet map update (a MapUpdate as JSON, schemas/messages.md) and print the
    /// acknowledgement; exits non-zero on a conflict or a rejection.
    MapUpdate(MapUpdateArgs),
    /// The applied map updates (sender, time, comment, planes before and after) as JSON.
    MapHistory {
        /// `sqlite:PATH` or `postgres:CONNINFO`.
        #[arg(long)]
        store: String,
        /// Only updates after this version.
        #[arg(long, default_value_t = 0)]
        after: u64,
    },
    /// Undo every map update after --to as one new update, sent through the map server.
    MapRevert(MapRevertArgs),
    /// The fleet's change proposals queued for review (JSON); `--apply ID` approves one: its
    /// update goes to the map server (a conflict if the map there changed since).
    MapReview(MapReviewArgs),
    /// Change detection from a simulated fleet: a changed world (a wall moved, one demolished,
    /// one new) driven by N vehicles against one map store; proposals, accuracy, false
    /// proposals in the unchanged world (JSON).
    EvalChanges(EvalChangesArgs),
    /// Simulate a scenario and write its data log (IMU, scans, GNSS, truth, map, sensor config).
    Sim {
        /// Built-in scenario name (paper-parking-lot, urban-canyon) or a TOML file.
        #[arg(long)]
        scenario: String,
        /// Noise seed (default: the scenario's).
        #[arg(long)]
        seed: Option<u64>,
        /// Output log (JSON Lines; `.gz` compresses).
        #[arg(long)]
        out: PathBuf,
    },
    /// Run the filter over a log (or, with --ros, a ROS 2 bag) and write the estimated
    /// trajectory as CSV.
    Replay {
        /// A lidar-ins log, or a rosbag2 folder with --ros.
        log: PathBuf,
        /// Topic mapping of a ROS 2 bag (deploy/ros/example.toml).
        #[arg(long)]
        ros: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Also write a Foxglove MCAP recording (scans, lines, map, track, WGS84 fix).
        #[arg(long)]
        mcap: Option<PathBuf>,
        #[arg(long, default_value = "gnss+lidar")]
        aiding: Aiding,
        /// Row spacing of the CSV (s).
        #[arg(long, default_value_t = 0.1)]
        every_s: f64,
    },
    /// Survey drives (logs with scans) and their reference trajectories (trajectory CSV) → a
    /// map of planes with their 1σ (schemas/map_store.md).
    MapBuild(MapBuildArgs),
    /// A map file against drives it was not built from (logs with scans and their reference
    /// trajectories): each line's residual in units of its predicted σ.
    MapCheck(MapCheckArgs),
    /// A map's quality: planes, façade length, 1σ histograms, coverage of a driven route (where
    /// two non-parallel walls are in view), errors and NEES against a truth map; report.json and
    /// map.svg (coloured by σ) in --out.
    MapReport(MapReportArgs),
    /// Building footprints (GeoJSON, RFC 7946) → a map of vertical planes anchored at a WGS84
    /// datum (schemas/map_store.md); or, with --map, a map file into an empty store.
    MapImport(MapImportArgs),
    /// Convert a ROS 2 bag (rosbag2 folder, MCAP or sqlite3 storage) to a lidar-ins log.
    Import {
        bag: PathBuf,
        /// Topic mapping (deploy/ros/example.toml).
        #[arg(long)]
        ros: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Simulate and score: errors, NEES, LIDAR residuals, σ at GNSS loss (JSON with --json).
    Eval {
        #[arg(long, conflicts_with = "log", required_unless_present = "log")]
        scenario: Option<String>,
        /// Score a log that carries truth instead of simulating.
        #[arg(long)]
        log: Option<PathBuf>,
        #[arg(long)]
        seed: Option<u64>,
        /// Monte Carlo runs (seeds seed, seed+1, …).
        #[arg(long, default_value_t = 1)]
        runs: usize,
        #[arg(long, default_value = "gnss+lidar")]
        aiding: Aiding,
        /// How the filter starts: `given` (the scenario's initial estimate) or `self` (from the
        /// data alone); default: the scenario's `[init] mode`.
        #[arg(long)]
        init: Option<InitMode>,
        /// Lines of sweeping scanners: `ins` (moved to the scan's time with the INS motion) or
        /// `off` (taken as instantaneous); default: the log header's filter config (`ins`).
        #[arg(long)]
        deskew: Option<Deskew>,
        #[arg(long)]
        json: bool,
    },
    /// Simulate, run and draw Fig. 4 (residuals, ±3σ, points per line), Fig. 5 (1σ) and the
    /// errors against truth as SVG files in DIR.
    Report {
        #[arg(long)]
        scenario: String,
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long, default_value = "gnss+lidar")]
        aiding: Aiding,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write a scenario's map (the planes a vehicle would be given, with their 1σ) to a
    /// map-store file (`schemas/map_store.md`).
    MapExport(MapExportArgs),
    /// Run the extractor alone over the scans of a log and print the lines of every scan.
    Extract {
        log: PathBuf,
        /// One JSON object per scan.
        #[arg(long)]
        json: bool,
    },
    /// Benchmarks (JSON): `extract` (per-scan extractor time), `carmen` (real-scan report),
    /// `latency` (IMU → navigation state, in one process and across processes), `ros` (a bag's
    /// replay), `map-search` (start from a coarse prior).
    Bench(BenchArgs),
}

#[derive(Args)]
pub struct MapUpdateArgs {
    #[command(flatten)]
    session: SessionArgs,
    file: PathBuf,
    /// How long to wait for the acknowledgement (ms); resending after a timeout is safe.
    #[arg(long, default_value_t = 5000)]
    timeout_ms: u64,
}

#[derive(Args)]
pub struct MapReviewArgs {
    #[command(flatten)]
    session: SessionArgs,
    /// The map server's `review_file`.
    #[arg(long)]
    file: PathBuf,
    /// Approve this proposal (its update id), as the config's identity (the fleet tool).
    #[arg(long)]
    apply: Option<String>,
    #[arg(long, default_value_t = 5000)]
    timeout_ms: u64,
}

impl MapReviewArgs {
    pub fn run(&self) -> anyhow::Result<serde_json::Value> {
        use lidar_ins::app::stages::{review_apply, review_queue};
        Ok(match &self.apply {
            None => serde_json::to_value(review_queue(&self.file)?)?,
            Some(id) => serde_json::to_value(review_apply(
                &self.session.overrides(),
                &self.file,
                id,
                self.timeout_ms,
            )?)?,
        })
    }
}

#[derive(Args)]
pub struct MapRevertArgs {
    #[command(flatten)]
    session: SessionArgs,
    /// The store the map server serves (read for the history).
    #[arg(long)]
    store: String,
    #[arg(long)]
    to: u64,
    #[arg(long, default_value_t = 5000)]
    timeout_ms: u64,
}

#[derive(Args)]
pub struct MapImportArgs {
    #[arg(long, required_unless_present = "map", requires_all = ["datum", "out"])]
    geojson: Option<PathBuf>,
    /// The map's WGS84 origin: latitude, longitude (degrees), ellipsoidal height (m).
    #[arg(long, value_name = "LAT,LON,H")]
    datum: Option<String>,
    #[arg(long)]
    out: Option<PathBuf>,
    /// A map file (`lidar-ins-map` JSON) to load into --store.
    #[arg(long, conflicts_with = "geojson", requires = "store")]
    map: Option<PathBuf>,
    /// `sqlite:PATH` or `postgres:CONNINFO`.
    #[arg(long)]
    store: Option<String>,
}

#[derive(Args)]
pub struct MapExportArgs {
    #[arg(long, required_unless_present = "store")]
    scenario: Option<String>,
    /// Export a store's map instead (`sqlite:PATH` or `postgres:CONNINFO`).
    #[arg(long, conflicts_with = "scenario")]
    store: Option<String>,
    #[arg(long)]
    out: PathBuf,
}

impl MapUpdateArgs {
    pub fn run(&self) -> anyhow::Result<lidar_ins::msg::MapUpdateAck> {
        lidar_ins::app::stages::map_update(&self.session.overrides(), &self.file, self.timeout_ms)
    }
}

impl MapRevertArgs {
    pub fn run(&self) -> anyhow::Result<lidar_ins::msg::MapUpdateAck> {
        let o = self.session.overrides();
        lidar_ins::app::map_db::map_revert(&o, &self.store, self.to, self.timeout_ms)
    }
}

impl MapImportArgs {
    /// What was imported and loaded, as JSON (footprints, then the store load if asked).
    pub fn run(&self) -> anyhow::Result<Vec<serde_json::Value>> {
        use lidar_ins::app::{map_db, tools};
        let mut out = Vec::new();
        match (&self.geojson, &self.map) {
            (Some(g), _) => {
                let d = self.datum.clone().unwrap_or_default();
                let o = self.out.clone().unwrap_or_default();
                out.push(serde_json::to_value(tools::map_import(g, &d, &o)?)?);
                if let Some(s) = &self.store {
                    out.push(serde_json::to_value(map_db::map_load(&o, s)?)?);
                }
            }
            (None, Some(m)) => {
                let s = self.store.clone().unwrap_or_default();
                out.push(serde_json::to_value(map_db::map_load(m, &s)?)?);
            }
            (None, None) => anyhow::bail!("map-import needs --geojson or --map"),
        }
        Ok(out)
    }
}

impl MapExportArgs {
    /// What was written, as a sentence.
    pub fn run(&self) -> anyhow::Result<String> {
        use lidar_ins::app::{map_db, tools};
        Ok(match (&self.scenario, &self.store) {
            (_, Some(s)) => map_db::map_dump(s, &self.out)?.to_string(),
            (Some(sc), None) => tools::map_export(sc, &self.out)?.to_string(),
            (None, None) => anyhow::bail!("map-export needs --scenario or --store"),
        })
    }
}

#[derive(Args)]
pub struct MapBuildArgs {
    #[command(flatten)]
    drives: DriveArgs,
    /// Refine this map: its planes keep their ids, new surfaces get new ones.
    #[arg(long)]
    refine: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
}

/// Drives with scans and their reference trajectories (map-build, map-check).
#[derive(Args)]
pub struct DriveArgs {
    /// A drive's log; repeat for several, each followed by its --poses.
    #[arg(long, required = true)]
    log: Vec<PathBuf>,
    /// The reference trajectory of each --log, in the same order (schemas/trajectory.md).
    #[arg(long, required = true)]
    poses: Vec<PathBuf>,
}

impl DriveArgs {
    fn passes(&self) -> anyhow::Result<Vec<lidar_ins::app::map_build::SurveyPass>> {
        anyhow::ensure!(
            self.log.len() == self.poses.len(),
            "one --poses per --log is needed ({} logs, {} pose files)",
            self.log.len(),
            self.poses.len()
        );
        Ok(self
            .log
            .iter()
            .zip(&self.poses)
            .map(|(log, poses)| lidar_ins::app::map_build::SurveyPass {
                log: log.clone(),
                poses: poses.clone(),
            })
            .collect())
    }
}

impl MapBuildArgs {
    /// The build's summary as JSON.
    pub fn run(&self) -> anyhow::Result<lidar_ins::app::map_build::MapBuildSummary> {
        lidar_ins::app::map_build::map_build(
            &self.drives.passes()?,
            self.refine.as_deref(),
            &self.out,
            Default::default(),
        )
    }
}

#[derive(Args)]
pub struct MapCheckArgs {
    /// The map file to check.
    #[arg(long)]
    map: PathBuf,
    #[command(flatten)]
    drives: DriveArgs,
}

impl MapCheckArgs {
    pub fn run(&self) -> anyhow::Result<lidar_ins::app::map_build::MapCheckSummary> {
        lidar_ins::app::map_build::map_check(&self.map, &self.drives.passes()?)
    }
}

#[derive(Args)]
pub struct MapReportArgs {
    /// The map file to report on.
    map: PathBuf,
    /// A truth map in the same frame (errors, NEES, completeness).
    #[arg(long)]
    truth: Option<PathBuf>,
    /// A driven route (trajectory CSV, schemas/trajectory.md) for the coverage.
    #[arg(long)]
    route: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
}

impl MapReportArgs {
    pub fn run(&self) -> anyhow::Result<lidar_ins::app::map_build::MapReportSummary> {
        lidar_ins::app::map_build::map_report(
            &self.map,
            self.truth.as_deref(),
            self.route.as_deref(),
            &self.out,
        )
    }
}

#[derive(Args)]
pub struct EvalChangesArgs {
    #[arg(long, default_value = "urban-canyon")]
    scenario: String,
    /// Each pass is the scenario's drive truncated to this (s).
    #[arg(long, default_value_t = 120.0)]
    duration_s: f64,
    #[arg(long, default_value_t = 3)]
    vehicles: usize,
    /// Rounds of the fleet in the changed world (each vehicle drives once a round).
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Passes in the unchanged world (false proposals).
    #[arg(long, default_value_t = 51)]
    unchanged_passes: usize,
    /// Fresh vehicles driving after the fleet with the stale, learned and correct maps.
    #[arg(long, default_value_t = 3)]
    later_vehicles: usize,
    #[arg(long, default_value_t = 100)]
    seed: u64,
    /// Distinct vehicles that must agree (the rule's K).
    #[arg(long, default_value_t = 3)]
    min_vehicles: usize,
    /// Accepted for symmetry with eval: the output is always JSON.
    #[arg(long)]
    json: bool,
}

impl EvalChangesArgs {
    pub fn run(&self) -> anyhow::Result<lidar_ins::app::change_eval::ChangeEvalReport> {
        use lidar_ins::app::change_eval::{eval_changes, ChangeEvalArgs};
        let d = ChangeEvalArgs::default();
        eval_changes(&ChangeEvalArgs {
            scenario: self.scenario.clone(),
            duration_s: self.duration_s,
            vehicles: self.vehicles,
            rounds: self.rounds,
            unchanged_passes: self.unchanged_passes,
            later_vehicles: self.later_vehicles,
            seed: self.seed,
            rule: lidar_ins::map::change::ChangeRule {
                min_vehicles: self.min_vehicles,
                ..d.rule.clone()
            },
            ..d
        })
    }
}

#[derive(Args)]
pub struct BenchArgs {
    #[arg(value_enum)]
    what: BenchWhat,
    /// Accepted for compatibility: the output is always JSON.
    #[arg(long)]
    json: bool,
    /// Folder of the CARMEN logs (for `carmen`).
    #[arg(long, default_value = "../shared/data/carmen")]
    carmen_dir: PathBuf,
    /// Shortest surface and fewest lines that become a plane (for `carmen-map`: indoor walls,
    /// shorter than the builder's façade defaults of 5 m and 8 lines).
    #[arg(long, default_value_t = 2.0)]
    min_length_m: f64,
    #[arg(long, default_value_t = 5)]
    min_lines: usize,
    /// A rosbag2 folder (for `ros`).
    #[arg(long, required_if_eq("what", "ros"))]
    bag: Option<PathBuf>,
    /// Its topic mapping (for `ros`).
    #[arg(long, required_if_eq("what", "ros"))]
    ros: Option<PathBuf>,
    /// Scenario and trials of `map-search` (a 30 m / unknown-heading prior each).
    #[arg(long, default_value = "urban-canyon")]
    scenario: String,
    #[arg(long, default_value_t = 100)]
    trials: usize,
    /// First seed of the `map-search` trials, and the seconds of scans each search gets.
    #[arg(long, default_value_t = 5000)]
    seed: u64,
    #[arg(long, default_value_t = 2.0)]
    window_s: f64,
    /// `map-search`: keep driving and searching this long while the searches decline (s; 0:
    /// one search per trial), each next window 1 s longer up to `--window-max-s` (the
    /// navigator's schedule: `search_retry_s` 1 s, `search_window_max_s` 6 s).
    #[arg(long, default_value_t = 0.0)]
    drive_s: f64,
    #[arg(long)]
    window_max_s: Option<f64>,
    #[arg(long)]
    retry_s: Option<f64>,
    /// `map-search`: the windows' relative motion off by this velocity error (m/s, 1σ per
    /// horizontal axis, one per trial): what a real INS's window is worth.
    #[arg(long, default_value_t = 0.0)]
    vel_err_mps: f64,
    /// Planes of the city (for `map`).
    #[arg(long, default_value_t = 100_000)]
    planes: usize,
    /// Concurrent senders on distinct tiles (for `map`).
    #[arg(long, default_value_t = 100)]
    senders: usize,
    /// PostgreSQL to bench on too (for `map`): a connection string without dbname (default
    /// $LIDAR_INS_PG; absent: SQLite only).
    #[arg(long)]
    pg: Option<String>,
}

impl BenchArgs {
    fn build_params(&self) -> lidar_ins::map::build::BuildParams {
        lidar_ins::map::build::BuildParams {
            min_length_m: self.min_length_m,
            min_lines: self.min_lines,
            ..Default::default()
        }
    }

    /// The navigator's map-search schedule with this bench's overrides.
    fn search_schedule(&self) -> lidar_ins::fusion::navigator::NavigatorConfig {
        let mut nav = lidar_ins::fusion::navigator::NavigatorConfig {
            search_window_s: self.window_s,
            ..Default::default()
        };
        nav.search_window_max_s = self.window_max_s.unwrap_or(nav.search_window_max_s);
        nav.search_retry_s = self.retry_s.unwrap_or(nav.search_retry_s);
        nav
    }

    /// The benchmark's report as JSON.
    pub fn run(&self) -> anyhow::Result<serde_json::Value> {
        use lidar_ins::app::{bench, map_search};
        Ok(match self.what {
            BenchWhat::Extract => serde_json::to_value(bench::extract(40))?,
            BenchWhat::Carmen => serde_json::to_value(bench::carmen(&self.carmen_dir)?)?,
            BenchWhat::CarmenMap => {
                serde_json::to_value(bench::carmen_maps(&self.carmen_dir, self.build_params())?)?
            }
            BenchWhat::Latency => serde_json::to_value(bench::bench_latency(4000, 200.0)?)?,
            BenchWhat::Ros => {
                serde_json::to_value(bench::ros(self.bag.as_deref(), self.ros.as_deref())?)?
            }
            BenchWhat::MapSearch => serde_json::to_value(map_search::bench_map_search_vel_err(
                &self.scenario,
                self.trials,
                self.seed,
                30.0,
                &self.search_schedule(),
                self.drive_s,
                self.vel_err_mps,
            )?)?,
            BenchWhat::Map => serde_json::to_value(lidar_ins::app::map_bench::bench_map(
                self.planes,
                self.senders,
                self.pg.clone(),
            )?)?,
        })
    }
}

#[derive(Clone, Copy, ValueEnum)]
pub enum BenchWhat {
    Extract,
    Carmen,
    /// Maps built from the first half of each CARMEN log (corrected poses, their 1σ calibrated
    /// on the first half), checked on the second half's scans.
    CarmenMap,
    /// IMU published → navigation state received, propagator in this process and in another.
    Latency,
    /// A ROS 2 bag's replay against reading it without filtering, and peak memory.
    Ros,
    /// Map search from a coarse prior (30 m, unknown heading): correct, wrong-but-confident,
    /// declined, and the time of each search.
    MapSearch,
    /// The map stores (SQLite, and PostgreSQL with --pg) at city scale (--planes).
    Map,
}

/// The Zenoh session of a stage and its config file; flags override the file's values.
#[derive(Args, Clone, Debug, Default)]
pub struct SessionArgs {
    /// TOML config file (sections per stage; see deploy/). Flags override its values.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Zenoh mode: peer, client (of a router) or router.
    #[arg(long)]
    pub mode: Option<Mode>,
    /// Zenoh endpoints to listen on (e.g. tcp/127.0.0.1:7447); replaces the config's list.
    #[arg(long)]
    pub listen: Vec<String>,
    /// Zenoh endpoints to connect to; replaces the config's list.
    #[arg(long)]
    pub connect: Vec<String>,
}

/// Where a stage serves /metrics and /health.
#[derive(Args, Clone, Debug, Default)]
pub struct MetricsArgs {
    /// Address of /metrics and /health (e.g. 127.0.0.1:9101; port 0 picks one).
    #[arg(long)]
    pub metrics: Option<String>,
}

/// The vehicle a stage serves, and its description (sensors, filter, initial state).
#[derive(Args, Clone, Debug, Default)]
pub struct VehicleArgs {
    /// Vehicle name (key expressions lins/<vehicle>/…).
    #[arg(long)]
    pub vehicle: Option<String>,
    #[command(flatten)]
    pub metrics: MetricsArgs,
    /// Vehicle description: a built-in scenario name or a scenario TOML file.
    #[arg(long, conflicts_with = "log")]
    pub scenario: Option<String>,
    /// Noise seed of the scenario (its initial estimate and map).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Vehicle description from a log's header instead of a scenario.
    #[arg(long)]
    pub log: Option<PathBuf>,
}

impl SessionArgs {
    pub fn overrides(&self) -> StageOverrides {
        StageOverrides {
            config: self.config.clone(),
            mode: self.mode,
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            ..Default::default()
        }
    }

    pub fn with_metrics(&self, m: &MetricsArgs) -> StageOverrides {
        StageOverrides {
            metrics: m.metrics.clone(),
            ..self.overrides()
        }
    }

    pub fn with_vehicle(&self, v: &VehicleArgs) -> StageOverrides {
        StageOverrides {
            vehicle: v.vehicle.clone(),
            scenario: v.scenario.clone(),
            seed: v.seed,
            log: v.log.clone(),
            ..self.with_metrics(&v.metrics)
        }
    }
}

/// `lidar-ins run`'s flags.
#[derive(Args)]
pub struct RunArgs {
    /// Built-in scenario name or TOML file to simulate.
    #[arg(long, conflicts_with = "replay", required_unless_present = "replay")]
    scenario: Option<String>,
    /// A data log to replay instead.
    #[arg(long)]
    replay: Option<PathBuf>,
    #[arg(long)]
    seed: Option<u64>,
    /// Simulate only this long (s) instead of the scenario's whole drive.
    #[arg(long)]
    duration_s: Option<f64>,
    /// The aids fusion applies (as `replay --aiding`): wheel speed with `odo`, the rear axle's
    /// non-holonomic constraint with `nhc`.
    #[arg(long, default_value = "gnss+lidar")]
    aiding: Aiding,
    /// Extractor workers sharing the scans.
    #[arg(long, default_value_t = 1)]
    workers: u32,
    /// Fusion's delay window (ms): measurements may arrive this late.
    #[arg(long, default_value_t = 300)]
    window_ms: u64,
    /// Publish the sensors live at this multiple of real time (the window then decides what
    /// is late). Default: paced on fusion's progress, as fast as the pipeline goes, exact.
    #[arg(long)]
    speed: Option<f64>,
    /// Map file the in-process map server serves (default: a copy of the scenario's map).
    #[arg(long)]
    map: Option<PathBuf>,
    /// Vehicle name (key expressions `lins/<vehicle>/…`).
    #[arg(long, default_value = "car1")]
    vehicle: String,
    /// Zenoh endpoints to listen on.
    #[arg(long, default_value = "tcp/127.0.0.1:0")]
    listen: Vec<String>,
    /// Zenoh endpoints to connect to.
    #[arg(long)]
    connect: Vec<String>,
    /// Address of /metrics and /health (port 0 picks a free one).
    #[arg(long, default_value = "127.0.0.1:9100")]
    metrics: String,
    /// Write the trajectory CSV here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also write a Foxglove MCAP recording (map, scans, track, WGS84 fix; no line channels).
    #[arg(long)]
    mcap: Option<PathBuf>,
    /// Leave the propagator out (its re-basing costs more than fusion in fast replays).
    #[arg(long)]
    no_propagator: bool,
    /// Serve the live view (also on the metrics address); off with --no-viz.
    #[arg(long)]
    no_viz: bool,
}

impl From<RunArgs> for RunOpts {
    fn from(a: RunArgs) -> RunOpts {
        let input = match (a.scenario, a.replay) {
            (Some(name), _) => RunInput::Scenario {
                name,
                seed: a.seed,
                duration_s: a.duration_s,
            },
            (None, Some(log)) => RunInput::Log(log),
            (None, None) => unreachable!("clap requires --scenario or --replay"),
        };
        RunOpts {
            input,
            workers: a.workers,
            window_ms: a.window_ms,
            speed: a.speed,
            map: a.map,
            vehicle: a.vehicle,
            listen: a.listen,
            connect: a.connect,
            metrics: a.metrics,
            out: a.out,
            mcap: a.mcap,
            propagator: !a.no_propagator,
            viz: !a.no_viz,
            aiding: a.aiding,
        }
    }
}
