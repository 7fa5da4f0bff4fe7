//! The import's configuration (TOML, example in `deploy/ros/`; documented in `schemas/ros.md`):
//! which topic feeds which sensor, with defaults by message type for topics it does not name.

use crate::conventions::{Quat, Vec3};
use crate::fusion::FilterConfig;
use crate::geo::Geodetic;
use crate::lidar::ExtractorConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const IMU: &str = "sensor_msgs/msg/Imu";
pub const LASER_SCAN: &str = "sensor_msgs/msg/LaserScan";
pub const NAV_SAT_FIX: &str = "sensor_msgs/msg/NavSatFix";
pub const ODOMETRY: &str = "nav_msgs/msg/Odometry";
pub const TWIST_COV_STAMPED: &str = "geometry_msgs/msg/TwistWithCovarianceStamped";
pub const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";

/// What a topic is to the filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Imu,
    Lidar,
    Gnss,
    /// `nav_msgs/Odometry` of the true pose (scoring, and the initial state without `[init]`).
    Truth,
    /// Wheel odometry (`nav_msgs/Odometry`, twist in `child_frame_id`): the log's `odom` record.
    WheelOdometry,
    /// Wheel speed (`TwistWithCovarianceStamped`, twist in `header.frame_id`): the same.
    WheelSpeed,
    StaticTf,
    Ignore,
}

impl Role {
    /// The message type a role reads.
    pub fn message_type(self) -> Option<&'static str> {
        match self {
            Role::Imu => Some(IMU),
            Role::Lidar => Some(LASER_SCAN),
            Role::Gnss => Some(NAV_SAT_FIX),
            Role::Truth | Role::WheelOdometry => Some(ODOMETRY),
            Role::WheelSpeed => Some(TWIST_COV_STAMPED),
            Role::StaticTf => Some(TF_MESSAGE),
            Role::Ignore => None,
        }
    }

    /// Whether the role feeds the wheel-speed record (`Record::Odom`).
    pub fn is_wheel(self) -> bool {
        matches!(self, Role::WheelOdometry | Role::WheelSpeed)
    }

    /// The default role of a topic nobody mapped, by its type (and `/tf_static` by name).
    pub fn default_for(topic: &str, type_name: &str) -> Role {
        match type_name {
            IMU => Role::Imu,
            LASER_SCAN => Role::Lidar,
            NAV_SAT_FIX => Role::Gnss,
            ODOMETRY => Role::WheelOdometry,
            TWIST_COV_STAMPED => Role::WheelSpeed,
            TF_MESSAGE if topic == "/tf_static" => Role::StaticTf,
            _ => Role::Ignore,
        }
    }
}

/// One `[[topic]]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopicConfig {
    pub topic: String,
    pub role: Role,
    /// Added to every header stamp of this topic (s): the sensor's clock offset.
    #[serde(default)]
    pub time_offset_s: f64,
    /// Lidar: its name in the log (default: the topic without slashes).
    #[serde(default)]
    pub name: Option<String>,
    /// Lidar: scans used for aiding per second (0: all).
    #[serde(default)]
    pub aiding_rate_hz: f64,
    /// Lidar: the filter's range limit (default: the first scan's `range_max`).
    #[serde(default)]
    pub range_max_m: Option<f64>,
    #[serde(default)]
    pub extractor: Option<ExtractorConfig>,
    /// GNSS: 1σ used when a fix says its covariance is unknown (m).
    #[serde(default = "default_sigma_h")]
    pub sigma_h_m: f64,
    #[serde(default = "default_sigma_v")]
    pub sigma_v_m: f64,
}

fn default_sigma_h() -> f64 {
    3.0
}
fn default_sigma_v() -> f64 {
    5.0
}

impl TopicConfig {
    /// A topic mapped by its type's default.
    pub fn default_for(topic: &str, role: Role) -> TopicConfig {
        TopicConfig {
            topic: topic.to_string(),
            role,
            time_offset_s: 0.0,
            name: None,
            aiding_rate_hz: 0.0,
            range_max_m: None,
            extractor: None,
            sigma_h_m: default_sigma_h(),
            sigma_v_m: default_sigma_v(),
        }
    }

    pub fn lidar_name(&self) -> String {
        self.name
            .clone()
            .unwrap_or_else(|| self.topic.trim_matches('/').replace('/', "_"))
    }
}

/// `[init]`: the initial estimate. Position, velocity and attitude given together (NED/FRD, as
/// in the log header) are used as they are; otherwise the first message of the truth topic is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitConfig {
    pub p_g_i: Option<[f64; 3]>,
    pub v_g_i: Option<[f64; 3]>,
    /// `[x, y, z, w]`, I → G.
    pub q_g_i: Option<[f64; 4]>,
    #[serde(default)]
    pub b_a: [f64; 3],
    #[serde(default)]
    pub b_g: [f64; 3],
    /// 1σ of the 15 error states `[δp, δv, δθ, δb_a, δb_g]` (eqn 11).
    #[serde(default = "default_init_sigma")]
    pub sigma: [f64; 15],
}

fn default_init_sigma() -> [f64; 15] {
    let (p, v, rp, y) = (1.0, 0.2, 0.5f64.to_radians(), 2f64.to_radians());
    let (ba, bg) = (0.05, 1e-3);
    [p, p, p, v, v, v, rp, rp, y, ba, ba, ba, bg, bg, bg]
}

impl Default for InitConfig {
    fn default() -> Self {
        InitConfig {
            p_g_i: None,
            v_g_i: None,
            q_g_i: None,
            b_a: [0.0; 3],
            b_g: [0.0; 3],
            sigma: default_init_sigma(),
        }
    }
}

impl InitConfig {
    /// The explicit state (position, velocity, attitude), when all three are given.
    pub fn explicit(&self) -> Option<(Vec3, Vec3, Quat)> {
        let (p, v, q) = (self.p_g_i?, self.v_g_i?, self.q_g_i?);
        let q = nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]);
        Some((Vec3::from(p), Vec3::from(v), Quat::from_quaternion(q)))
    }
}

/// The whole configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RosConfig {
    /// The vehicle frame of `/tf_static` (REP-105 `base_link`).
    #[serde(default = "default_base_frame")]
    pub base_frame: String,
    /// Map-store file (`schemas/map_store.md`), relative to this file.
    #[serde(default)]
    pub map: Option<PathBuf>,
    /// WGS84 origin of the local NED frame G (needed for `NavSatFix`).
    #[serde(default)]
    pub datum: Option<Geodetic>,
    /// Records are put in stamp order within this window (s); older ones are late.
    #[serde(default = "default_reorder_s")]
    pub reorder_window_s: f64,
    /// Map topics nobody named by their message type.
    #[serde(default = "default_true")]
    pub type_defaults: bool,
    #[serde(default)]
    pub filter: FilterConfig,
    #[serde(default)]
    pub init: InitConfig,
    #[serde(default)]
    pub topic: Vec<TopicConfig>,
}

fn default_base_frame() -> String {
    "base_link".into()
}
fn default_reorder_s() -> f64 {
    0.5
}
fn default_true() -> bool {
    true
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Toml {
        path: PathBuf,
        source: toml::de::Error,
    },
    #[error("{path}: topic '{topic}' is mapped twice")]
    Duplicate { path: PathBuf, topic: String },
    #[error("{path}: reorder_window_s must be finite and ≥ 0, got {value}")]
    Reorder { path: PathBuf, value: f64 },
    #[error("{path}: {source}")]
    Filter {
        path: PathBuf,
        source: crate::fusion::ParamError,
    },
}

impl RosConfig {
    pub fn load(path: &Path) -> Result<RosConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut cfg: RosConfig = toml::from_str(&text).map_err(|source| ConfigError::Toml {
            path: path.to_path_buf(),
            source,
        })?;
        if let Some(m) = &cfg.map {
            cfg.map = Some(path.parent().unwrap_or(Path::new(".")).join(m));
        }
        cfg.validate(path)?;
        Ok(cfg)
    }

    fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        if !(self.reorder_window_s >= 0.0 && self.reorder_window_s.is_finite()) {
            return Err(ConfigError::Reorder {
                path: path.to_path_buf(),
                value: self.reorder_window_s,
            });
        }
        self.filter
            .validate()
            .map_err(|source| ConfigError::Filter {
                path: path.to_path_buf(),
                source,
            })?;
        for (i, t) in self.topic.iter().enumerate() {
            if self.topic[..i].iter().any(|o| o.topic == t.topic) {
                return Err(ConfigError::Duplicate {
                    path: path.to_path_buf(),
                    topic: t.topic.clone(),
                });
            }
        }
        Ok(())
    }

    /// The mapping of every topic of a bag: configured ones in file order, then (with
    /// `type_defaults`) the others by type, in the bag's order.
    pub fn mapping(&self, bag_topics: &[crate::ros::bag::TopicInfo]) -> Vec<TopicConfig> {
        let mut out = self.topic.clone();
        if self.type_defaults {
            for t in bag_topics {
                if out.iter().any(|o| o.topic == t.name) {
                    continue;
                }
                let role = Role::default_for(&t.name, &t.type_name);
                out.push(TopicConfig::default_for(&t.name, role));
            }
        }
        out
    }
}
