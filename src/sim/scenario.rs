//! Scenario files (TOML). Every field is documented in `deploy/scenarios/README.md`; units are in
//! the field names.

use super::extends::ExtendsError;
use super::odometry::OdometrySpecError;
use super::trajectory::{DriveError, DriveSpec, Trajectory};
use super::world::{generate_city, CitySpec, Cylinder, World};
use crate::conventions::{from_yaw_pitch_roll, Vec3, STANDARD_GRAVITY};
use crate::fusion::Extrinsics;
use crate::ins::{ImuNoise, NoiseError};
use crate::lidar::{ConfigError, ExtractorConfig};
use crate::map::Plane;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuSpec {
    pub rate_hz: f64,
    #[serde(flatten)]
    pub noise: ImuNoise,
    /// Turn-on bias 1σ per axis: accelerometer (m/s²) and gyro (rad/s).
    pub accel_bias_sigma: f64,
    pub gyro_bias_sigma: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GnssSpec {
    pub rate_hz: f64,
    pub sigma_h_m: f64,
    pub sigma_v_m: f64,
    /// Antenna position in I (m).
    pub lever_arm_m: [f64; 3],
    /// Windows `[start, end]` (s) without fixes.
    #[serde(default)]
    pub outages_s: Vec<[f64; 2]>,
    /// Street-canyon multipath and NLOS errors (`sim::multipath`); none when absent.
    #[serde(default)]
    pub multipath: Option<super::multipath::MultipathSpec>,
}

/// A scenario that cannot be loaded or simulated, naming the file, section or field.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error(transparent)]
    Extends(#[from] ExtendsError),
    #[error("scenario '{name}': {source}")]
    Parse {
        name: String,
        source: Box<toml::de::Error>,
    },
    #[error(transparent)]
    ImuNoise(#[from] NoiseError),
    #[error("imu.rate_hz must be in [50, 2000], got {0}")]
    ImuRate(f64),
    #[error("gnss rate_hz, sigma_h_m and sigma_v_m must be > 0")]
    Gnss,
    #[error("lidar '{name}': {rule}")]
    Lidar { name: String, rule: &'static str },
    #[error(transparent)]
    Odometry(#[from] OdometrySpecError),
    #[error(transparent)]
    Extractor(#[from] ConfigError),
    #[error("the filter this scenario implies: {0}")]
    Filter(#[from] crate::fusion::ParamError),
    #[error(transparent)]
    Drive(#[from] DriveError),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarSpec {
    pub name: String,
    pub beams: usize,
    pub fov_deg: f64,
    pub range_min_m: f64,
    pub range_max_m: f64,
    pub sigma_range_m: f64,
    pub sigma_angle_rad: f64,
    pub scan_rate_hz: f64,
    /// Scans used for aiding per second (the paper: 1 Hz of 20 Hz scans).
    pub aiding_rate_hz: f64,
    /// Probability that a beam returns nothing (reported as 0).
    #[serde(default)]
    pub dropout_prob: f64,
    /// ^I p_L (m).
    pub position_m: [f64; 3],
    /// ^I_L R as yaw, pitch, roll (deg, ZYX). Right-pointing, scan plane level: [90, 0, 180].
    pub ypr_deg: [f64; 3],
    /// Time from the first beam to the last (s): a sweeping scanner measures beam `k` at
    /// `t + k·scan_time_s/(beams − 1)` from the pose it has then. 0 (the default): every beam
    /// at the scan's time, the paper's instantaneous scan. At most the scan period.
    #[serde(default)]
    pub scan_time_s: f64,
}

impl LidarSpec {
    pub fn extrinsics(&self) -> Extrinsics {
        let [y, p, r] = self.ypr_deg;
        Extrinsics {
            q_i_l: from_yaw_pitch_roll(y.to_radians(), p.to_radians(), r.to_radians()),
            p_i_l: Vec3::from(self.position_m),
        }
    }

    pub fn angle_min(&self) -> f64 {
        -self.fov_deg.to_radians() / 2.0
    }

    pub fn angle_increment(&self) -> f64 {
        self.fov_deg.to_radians() / (self.beams.max(2) - 1) as f64
    }

    /// Time between beams (ns), as the scans carry it (0: instantaneous).
    pub fn time_increment_ns(&self) -> crate::conventions::TimeNs {
        (self.scan_time_s * 1e9 / (self.beams.max(2) - 1) as f64).round() as i64
    }

    /// The scanner's geometry and noise within their domains.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        let bad = |rule| {
            Err(ScenarioError::Lidar {
                name: self.name.clone(),
                rule,
            })
        };
        #[allow(clippy::nonminimal_bool)] // written as the conditions that must hold
        if self.beams < 2
            || !(self.fov_deg > 0.0 && self.fov_deg <= 360.0)
            || !(self.range_max_m > self.range_min_m)
            || !(self.scan_rate_hz > 0.0)
            || !(self.aiding_rate_hz >= 0.0)
        {
            return bad("beams >= 2, 0 < fov_deg <= 360, range_min < range_max, scan_rate_hz > 0, aiding_rate_hz >= 0");
        }
        if !(self.sigma_range_m > 0.0
            && self.sigma_angle_rad >= 0.0
            && (0.0..1.0).contains(&self.dropout_prob))
        {
            return bad("sigma_range_m > 0, sigma_angle_rad >= 0, 0 <= dropout_prob < 1");
        }
        if !(self.scan_time_s >= 0.0 && self.scan_time_s * self.scan_rate_hz <= 1.0) {
            return bad("0 <= scan_time_s <= 1/scan_rate_hz (a sweep within the scan period)");
        }
        Ok(())
    }

    /// The extractor configured with this scanner's noise.
    pub fn extractor_config(&self, base: &ExtractorConfig) -> ExtractorConfig {
        ExtractorConfig {
            sigma_range_m: self.sigma_range_m,
            sigma_angle_rad: self.sigma_angle_rad,
            ..base.clone()
        }
    }
}

/// How the filter starts, and the 1σ of its initial error (in `given` mode the simulator draws
/// the initial estimate from it; in `self` mode only the bias 1σ reaches the log).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitSpec {
    /// `self` (default): no initial state in the log, the filter aligns itself; `given`: the
    /// truth perturbed by the 1σ below.
    #[serde(default)]
    pub mode: crate::fusion::init::InitMode,
    /// In `self` mode, a coarse prior for a map search: the true start displaced uniformly
    /// within this radius (m); none when absent.
    #[serde(default)]
    pub prior_radius_m: Option<f64>,
    pub sigma_pos_m: f64,
    pub sigma_vel_mps: f64,
    pub sigma_roll_pitch_deg: f64,
    pub sigma_yaw_deg: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WallSpec {
    /// Ground segment from `a_ne_m` to `b_ne_m` (north, east; m).
    pub a_ne_m: [f64; 2],
    pub b_ne_m: [f64; 2],
    /// Down coordinates of the top and the bottom (m; top < bottom).
    pub down_top_m: f64,
    pub down_bottom_m: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CarSpec {
    pub center_ne_m: [f64; 2],
    pub heading_deg: f64,
    pub down_ground_m: f64,
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapSpec {
    /// Map error of every mapped plane, 1σ: offset (m) and normal direction (deg).
    pub sigma_d_m: f64,
    pub sigma_normal_deg: f64,
    #[serde(rename = "wall")]
    pub walls: Vec<WallSpec>,
    #[serde(rename = "tree")]
    pub trees: Vec<Cylinder>,
    #[serde(rename = "car")]
    pub cars: Vec<CarSpec>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub seed: u64,
    /// Truncate the drive (s); the drive's own length otherwise.
    #[serde(default)]
    pub duration_s: Option<f64>,
    #[serde(default = "default_gravity")]
    pub gravity_mps2: f64,
    /// Height of the IMU above the road (m): where the LIDAR meets the ground.
    #[serde(default = "default_imu_height")]
    pub imu_height_m: f64,
    pub imu: ImuSpec,
    pub gnss: GnssSpec,
    pub lidar: Vec<LidarSpec>,
    pub init: InitSpec,
    pub drive: DriveSpec,
    #[serde(default)]
    pub map: MapSpec,
    #[serde(default)]
    pub city: Option<CitySpec>,
    #[serde(default)]
    pub extractor: ExtractorConfig,
    /// The car's wheel-speed sensor (none: no odometry records).
    #[serde(default)]
    pub odometry: Option<super::odometry::OdometrySpec>,
}

fn default_imu_height() -> f64 {
    1.5
}

fn default_gravity() -> f64 {
    STANDARD_GRAVITY
}

/// The scenarios shipped with the product, by name.
pub const BUILTIN: [(&str, &str); 4] = [
    (
        "paper-parking-lot",
        include_str!("../../deploy/scenarios/paper-parking-lot.toml"),
    ),
    (
        "urban-canyon",
        include_str!("../../deploy/scenarios/urban-canyon.toml"),
    ),
    (
        "urban-canyon-road",
        include_str!("../../deploy/scenarios/urban-canyon-road.toml"),
    ),
    (
        "urban-canyon-sweep",
        include_str!("../../deploy/scenarios/urban-canyon-sweep.toml"),
    ),
];

impl Scenario {
    /// A built-in scenario by name, or a TOML file by path. A file may start from another
    /// scenario with `extends = "NAME_OR_PATH"`: its tables merge into the base's key by key,
    /// any other value (arrays such as `[[lidar]]` included) replaces the base's.
    pub fn load(name_or_path: &str) -> Result<Scenario, ScenarioError> {
        let value = super::extends::load_value(name_or_path, 0)?;
        let sc: Scenario = value.try_into().map_err(|e| ScenarioError::Parse {
            name: name_or_path.to_string(),
            source: Box::new(e),
        })?;
        sc.validate()?;
        Ok(sc)
    }

    /// The text of a built-in scenario.
    pub fn builtin_text(name: &str) -> Option<&'static str> {
        BUILTIN.iter().find(|(n, _)| *n == name).map(|b| b.1)
    }

    pub fn validate(&self) -> Result<(), ScenarioError> {
        self.imu.noise.validate()?;
        if !(self.imu.rate_hz >= 50.0 && self.imu.rate_hz <= 2000.0) {
            return Err(ScenarioError::ImuRate(self.imu.rate_hz));
        }
        if !(self.gnss.rate_hz > 0.0 && self.gnss.sigma_h_m > 0.0 && self.gnss.sigma_v_m > 0.0) {
            return Err(ScenarioError::Gnss);
        }
        for l in &self.lidar {
            l.validate()?;
        }
        if let Some(o) = &self.odometry {
            o.validate()?;
        }
        super::sensors::filter_config(self).validate()?;
        Ok(self.extractor.validate()?)
    }

    pub fn trajectory(&self) -> Result<Trajectory, DriveError> {
        Trajectory::new(&self.drive, self.gravity_mps2)
    }

    /// The true scene.
    pub fn world(&self, tr: &Trajectory) -> World {
        let mut w = World::default();
        for (i, ws) in self.map.walls.iter().enumerate() {
            w.walls.push(Plane::vertical_wall(
                i as u32 + 1,
                ws.a_ne_m,
                ws.b_ne_m,
                ws.down_top_m,
                ws.down_bottom_m,
            ));
        }
        w.trees.extend(self.map.trees.iter().copied());
        for c in &self.map.cars {
            w.add_car(
                c.center_ne_m,
                c.heading_deg.to_radians(),
                4.5,
                1.8,
                1.5,
                c.down_ground_m,
            );
        }
        if let Some(city) = &self.city {
            let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0xC17E);
            generate_city(tr, city, 1000, &mut rng, &mut w);
            super::world::generate_road(tr, city, &mut w);
        }
        w
    }

    /// The map handed to the filter: each true wall with an error drawn from the map's 1σ
    /// (stream `run_seed`), labelled with that 1σ.
    pub fn noisy_map(&self, world: &World, run_seed: u64) -> Vec<Plane> {
        let mut rng = ChaCha8Rng::seed_from_u64(run_seed);
        rng.set_stream(7);
        let (sd, sn) = (self.map.sigma_d_m, self.map.sigma_normal_deg.to_radians());
        world
            .walls
            .iter()
            .map(|w| {
                let (a, b, c): (f64, f64, f64) = (
                    StandardNormal.sample(&mut rng),
                    StandardNormal.sample(&mut rng),
                    StandardNormal.sample(&mut rng),
                );
                let tilt = if w.vertical { 0.0 } else { c * sn };
                let mut p = Plane {
                    sigma_d: sd,
                    sigma_normal: sn,
                    ..w.perturbed(a * sd, b * sn, tilt)
                };
                if p.d < 0.0 {
                    // a road tile passing near G's origin: keep d ≥ 0
                    (p.normal, p.d) = (-p.normal, -p.d);
                }
                p
            })
            .collect()
    }

    pub fn duration(&self, tr: &Trajectory) -> f64 {
        self.duration_s
            .map_or(tr.duration_s, |d| d.min(tr.duration_s))
    }

    pub fn in_gnss_outage(&self, t: f64) -> bool {
        self.gnss.outages_s.iter().any(|w| t >= w[0] && t < w[1])
    }
}
