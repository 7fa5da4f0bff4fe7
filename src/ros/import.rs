//! A rosbag2 bag → the project's log records (`crate::log`), streamed.
//!
//! Two passes over the bag: a survey that stops as soon as `/tf_static` resolves every sensor
//! frame and each mapped sensor has sent one message (the header needs extrinsics, frame ids and
//! the first stamps), then the stream itself. Records are put in stamp order (header stamps plus
//! each topic's offset) within a bounded window and in the simulator's order at equal stamps
//! (GNSS, scans by sensor, IMU, truth), so a bag of a drive replays exactly like the drive's log.
//! Every message that cannot be used is counted by reason; none aborts the import.

use crate::conventions::{ros as rc, s_to_ns, Quat, TimeNs, Vec3};
use crate::fusion::{Extrinsics, GnssFix, WheelSpeed};
use crate::geo::{Datum, Geodetic};
use crate::ins::{ImuSample, NavState};
use crate::lidar::Scan;
use crate::log::{Header, LidarConfig, Record, Truth, FORMAT, VERSION};
use crate::ros::bag::{Bag, BagError, ReadCounts, Storage, TopicInfo};
use crate::ros::cdr;
use crate::ros::frames::{FrameError, Frames, Rigid};
use crate::ros::topics::{ConfigError, Role, RosConfig, TopicConfig};
use serde::{Deserialize, Serialize};
use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap, HashMap};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error(transparent)]
    Bag(#[from] BagError),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Frame(#[from] FrameError),
    #[error("the configuration with the bag's /tf_static: {0}")]
    Header(crate::fusion::ParamError),
    #[error("no sensor_msgs/msg/Imu topic is mapped (or none sent a message)")]
    NoImu,
    #[error("no initial state: give position, velocity and attitude in [init], or map a truth topic that sends a valid message")]
    NoInitialState,
    #[error("topic '{topic}' is a NavSatFix, but the config has no [datum] (the WGS84 origin of the local NED frame)")]
    NoDatum { topic: String },
    #[error("[datum]: {0}")]
    BadDatum(crate::geo::GeoError),
    #[error("map {path}: its datum is not the config's [datum]: {why}")]
    DatumMismatch {
        path: PathBuf,
        why: crate::geo::GeoError,
    },
    #[error("map {path}: {source}")]
    Map {
        path: PathBuf,
        source: crate::map::store::StoreError,
    },
    #[error("lidar '{name}': extractor config: {why}")]
    Extractor {
        name: String,
        why: crate::lidar::ConfigError,
    },
    #[error(transparent)]
    Replay(#[from] crate::replay::BadExtractor),
    #[error("{path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Why a message did not become a record.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Drop {
    /// The CDR payload did not decode (short, malformed).
    Decode,
    /// The bag's type for a mapped topic is not the type its role reads.
    UnknownType,
    /// NaN or infinite values (IMU, fix, pose).
    NonFinite,
    /// `NavSatFix.status` below `STATUS_FIX`.
    NoFix,
    /// Latitude, longitude or altitude outside WGS84's ranges.
    BadCoordinates,
    /// A pose whose quaternion is not of unit length.
    BadOrientation,
    /// A scan whose angles or limits make no sense.
    BadScanLayout,
    /// A frame id `/tf_static` does not resolve.
    MissingFrame,
    /// Older than records already released (beyond the reorder window).
    OutOfOrder,
    /// The same stamp as the previous record of the same sensor.
    RepeatedStamp,
    /// A second IMU topic (one IMU drives the filter).
    ExtraImu,
    /// A second wheel odometry or wheel speed topic (one drives the filter).
    ExtraWheel,
    /// A bad `/tf_static` transform.
    BadTransform,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TopicSummary {
    pub topic: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub role: Option<Role>,
    pub messages: u64,
    pub records: u64,
    pub dropped: BTreeMap<Drop, u64>,
}

/// What an import or a bag replay read, wrote and refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImportSummary {
    pub bag: PathBuf,
    pub storage: Storage,
    pub read: ReadCounts,
    pub topics: Vec<TopicSummary>,
    pub records: BTreeMap<String, u64>,
    pub dropped: BTreeMap<Drop, u64>,
    pub first_stamp_ns: Option<TimeNs>,
    pub last_stamp_ns: Option<TimeNs>,
    /// Where the initial state came from.
    pub init_from: InitSource,
    /// LaserScan returns mapped to no-returns, by cause.
    pub no_returns: NoReturns,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitSource {
    Config,
    TruthTopic,
    /// Neither: the header carries no initial state and the filter aligns itself.
    SelfAlign,
}

/// LaserScan no-returns as drivers write them (REP-117): NaN (no measurement: written 0, which
/// the extractor counts as non-positive), +inf or above `range_max` (nothing in range: written
/// `range_max`, the log's no-return), −inf (too close: written 0); finite values below
/// `range_min` are kept as they are (the extractor refuses them as below its minimum).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct NoReturns {
    pub nan: u64,
    pub beyond_max: u64,
    pub below_min: u64,
}

/// Progress of a pass over a bag, for the caller's progress bar.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    pub messages: u64,
    /// Declared by `metadata.yaml` (0 when unknown).
    pub total: u64,
}

/// How each topic is routed.
struct Route {
    cfg: TopicConfig,
    type_ok: bool,
    sensor: u8,
    offset_ns: TimeNs,
}

/// The order of records at equal stamps (the simulator's: measurements before the IMU sample
/// they are applied at).
fn rank(r: &Record) -> u8 {
    match r {
        Record::Gnss(_) => 0,
        Record::Scan { sensor, .. } => 1 + sensor,
        Record::Odom(_) => 15,
        Record::Imu(_) => 200,
        Record::Truth(_) => 201,
        Record::Header(_) => 255,
    }
}

/// Everything the header needs, learned in the survey pass.
#[derive(Default)]
struct Survey {
    frames: Frames,
    first: HashMap<usize, FirstMessage>,
}

#[derive(Clone)]
enum FirstMessage {
    Imu {
        frame: String,
        t_ns: TimeNs,
    },
    Lidar {
        frame: String,
        range_max: f64,
    },
    Gnss {
        frame: String,
    },
    /// The body frame of the wheel topic's velocity: the rear-axle centre.
    Wheel {
        frame: String,
    },
    Truth(cdr::Odometry),
    Other,
}

/// The import's state between the passes: routes, frames, the datum, conversion caches.
pub struct Importer {
    bag: Bag,
    cfg: RosConfig,
    routes: Vec<Route>,
    by_topic: HashMap<String, usize>,
    survey: Survey,
    imu_route: usize,
    /// The wheel topic that drives the filter (`usize::MAX`: none).
    wheel_route: usize,
    datum: Option<Datum>,
    /// `a ← b` transforms (FLU) looked up per message (truth and wheel frames), by `(a, b)`.
    between: HashMap<(String, String), Option<Rigid>>,
    imu_frame: String,
    summary: ImportSummary,
}

impl Importer {
    /// Open the bag, map its topics and survey it for the header.
    pub fn open(bag_dir: &Path, cfg: RosConfig) -> Result<(Importer, Header), ImportError> {
        let bag = Bag::open(bag_dir)?;
        let routes = routes_for(&bag.topics, &cfg);
        let wheel_route = routes
            .iter()
            .position(|r| r.cfg.role.is_wheel() && r.type_ok)
            .unwrap_or(usize::MAX);
        let by_topic = routes
            .iter()
            .enumerate()
            .map(|(i, r)| (r.cfg.topic.clone(), i))
            .collect();
        let summary = ImportSummary {
            bag: bag_dir.to_path_buf(),
            storage: bag.storage,
            read: ReadCounts::default(),
            topics: topic_summaries(&bag.topics, &routes),
            records: BTreeMap::new(),
            dropped: BTreeMap::new(),
            first_stamp_ns: None,
            last_stamp_ns: None,
            init_from: InitSource::Config,
            no_returns: NoReturns::default(),
        };
        let datum = cfg.datum.map(Datum::new).transpose().ok().flatten();
        let mut im = Importer {
            bag,
            cfg,
            routes,
            by_topic,
            survey: Survey::default(),
            imu_route: usize::MAX,
            wheel_route,
            datum,
            between: HashMap::new(),
            imu_frame: String::new(),
            summary,
        };
        im.run_survey()?;
        let header = im.header()?;
        Ok((im, header))
    }

    fn route_of(&self, topic: &str) -> Option<usize> {
        self.by_topic.get(topic).copied()
    }

    fn run_survey(&mut self) -> Result<(), ImportError> {
        let survey = &mut self.survey;
        let (routes, by_topic, cfg) = (&self.routes, &self.by_topic, &self.cfg);
        let wheel_route = self.wheel_route;
        self.bag.for_each(|topic, _, data| {
            let Some(&i) = by_topic.get(&topic.name) else {
                return ControlFlow::Continue(());
            };
            let r = &routes[i];
            if !r.type_ok {
                return ControlFlow::Continue(());
            }
            if r.cfg.role == Role::StaticTf {
                for t in cdr::tf_message(data).unwrap_or_default() {
                    let _ = survey.frames.add(&t);
                }
            } else if let std::collections::hash_map::Entry::Vacant(e) = survey.first.entry(i) {
                if let Some(first) = first_message(r.cfg.role, data, r.offset_ns) {
                    e.insert(first);
                }
            }
            if survey_done(routes, wheel_route, survey, cfg) {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })?;
        Ok(())
    }

    /// The log header: filter, lidars with their extrinsics in I, map, initial state.
    fn header(&mut self) -> Result<Header, ImportError> {
        let base = self.cfg.base_frame.clone();
        let (imu_route, imu_frame, t0) = self.first_imu()?;
        self.imu_route = imu_route;
        self.imu_frame = imu_frame.clone();
        let mut filter = self.cfg.filter.clone();
        let mut lidars = Vec::new();
        for (i, r) in self.routes.iter().enumerate() {
            match (r.cfg.role, self.survey.first.get(&i)) {
                (Role::Lidar, Some(FirstMessage::Lidar { frame, range_max })) if r.type_ok => {
                    let t = self.survey.frames.between(&base, &imu_frame, frame)?;
                    lidars.push(lidar_config(&r.cfg, &t, *range_max)?);
                }
                (Role::Gnss, Some(FirstMessage::Gnss { frame })) if r.type_ok => {
                    if self.datum.is_none() {
                        return Err(ImportError::NoDatum {
                            topic: r.cfg.topic.clone(),
                        });
                    }
                    let t = self.survey.frames.between(&base, &imu_frame, frame)?;
                    filter.gnss_lever_arm = rc::frd_from_flu(&t.t);
                }
                (_, Some(FirstMessage::Wheel { frame })) if i == self.wheel_route => {
                    let t = self.survey.frames.between(&base, &imu_frame, frame)?;
                    filter.odometry.rear_axle_m = rc::frd_from_flu(&t.t);
                }
                _ => {}
            }
        }
        let init_state = self.init_state(t0)?;
        let (map, map_datum) = self.map()?;
        let h = Header {
            format: FORMAT.into(),
            version: VERSION,
            source: format!("rosbag2 {}", self.bag.dir.display()),
            filter,
            lidars,
            map,
            init_state,
            init_prior: None,
            init_sigma: self.cfg.init.sigma,
            gnss_outages_s: Vec::new(),
            datum: self.checked_datum()?.or(map_datum),
        };
        h.validate().map_err(ImportError::Header)?;
        Ok(h)
    }

    /// `[datum]`, which must be the map's when both are given (GNSS and planes in one G).
    fn checked_datum(&self) -> Result<Option<Datum>, ImportError> {
        let Some(origin) = self.cfg.datum else {
            return Ok(None);
        };
        let d = Datum::new(origin).map_err(ImportError::BadDatum)?;
        Ok(Some(d))
    }

    fn first_imu(&self) -> Result<(usize, String, TimeNs), ImportError> {
        self.routes
            .iter()
            .enumerate()
            .find_map(|(i, r)| match self.survey.first.get(&i) {
                Some(FirstMessage::Imu { frame, t_ns }) if r.type_ok => {
                    Some((i, frame.clone(), *t_ns))
                }
                _ => None,
            })
            .ok_or(ImportError::NoImu)
    }

    /// The map's planes and datum; a datum that differs from `[datum]` is an error.
    fn map(&self) -> Result<(Vec<crate::map::Plane>, Option<Datum>), ImportError> {
        let Some(path) = &self.cfg.map else {
            return Ok((Vec::new(), None));
        };
        let store = crate::map::store::MapStore::open(path).map_err(|source| ImportError::Map {
            path: path.clone(),
            source,
        })?;
        let map_datum = store.datum().copied();
        if let (Some(m), Some(c)) = (&map_datum, self.checked_datum()?) {
            m.ensure_same(&c)
                .map_err(|why| ImportError::DatumMismatch {
                    path: path.clone(),
                    why,
                })?;
        }
        Ok((store.planes().cloned().collect(), map_datum))
    }

    /// `[init]` when explicit, else the truth topic's first message.
    /// The initial state from the config or a truth topic; none: the filter aligns itself
    /// from the data (`fusion::init`).
    fn init_state(&mut self, t0: TimeNs) -> Result<Option<NavState>, ImportError> {
        let b_a = Vec3::from(self.cfg.init.b_a);
        let b_g = Vec3::from(self.cfg.init.b_g);
        let state = |p_g_i, v_g_i, q_g_i| NavState {
            t_ns: t0,
            p_g_i,
            v_g_i,
            q_g_i,
            b_a,
            b_g,
        };
        if let Some((p, v, q)) = self.cfg.init.explicit() {
            self.summary.init_from = InitSource::Config;
            return Ok(Some(state(p, v, q)));
        }
        let first_truth = self.routes.iter().enumerate().find_map(|(i, r)| {
            match (r.cfg.role, self.survey.first.get(&i)) {
                (Role::Truth, Some(FirstMessage::Truth(o))) => Some(o.clone()),
                _ => None,
            }
        });
        let Some(odo) = first_truth else {
            self.summary.init_from = InitSource::SelfAlign;
            return Ok(None);
        };
        let truth = self
            .truth(&odo, 0)
            .map_err(|_| ImportError::NoInitialState)?;
        self.summary.init_from = InitSource::TruthTopic;
        Ok(Some(state(truth.p_g_i, truth.v_g_i, truth.q_g_i)))
    }

    /// Stream every record, in order, to `sink` (the header is not repeated).
    pub fn stream(
        mut self,
        sink: &mut dyn FnMut(Record),
        progress: &mut dyn FnMut(Progress),
    ) -> Result<ImportSummary, ImportError> {
        let total = self.bag.message_count;
        let mut order = Reorder::new(s_to_ns(self.cfg.reorder_window_s));
        let bag = self.bag.clone();
        let mut n = 0u64;
        let read = bag.for_each(|topic, _, data| {
            n += 1;
            if n.is_multiple_of(8192) {
                progress(Progress { messages: n, total });
            }
            let Some(i) = self.route_of(&topic.name) else {
                return ControlFlow::Continue(());
            };
            self.summary.topics[i].messages += 1;
            match self.convert(i, data) {
                Ok(Some(rec)) => order.push(i, rec, &mut self.summary, sink),
                Ok(None) => {}
                Err(why) => self.drop(i, why),
            }
            ControlFlow::Continue(())
        })?;
        order.finish(&mut self.summary, sink);
        progress(Progress { messages: n, total });
        self.summary.read = read;
        Ok(self.summary)
    }

    fn drop(&mut self, route: usize, why: Drop) {
        *self.summary.topics[route].dropped.entry(why).or_default() += 1;
        *self.summary.dropped.entry(why).or_default() += 1;
    }

    /// One message → a record (`None`: consumed without one, e.g. `/tf_static`).
    fn convert(&mut self, i: usize, data: &[u8]) -> Result<Option<Record>, Drop> {
        let r = &self.routes[i];
        if !r.type_ok {
            return Err(Drop::UnknownType);
        }
        let (offset, sensor) = (r.offset_ns, r.sensor);
        Ok(Some(match r.cfg.role {
            Role::Imu if i != self.imu_route => return Err(Drop::ExtraImu),
            Role::Imu => Record::Imu(imu_sample(data, offset)?),
            Role::Lidar => self.scan(i, sensor, data)?,
            Role::Gnss => Record::Gnss(self.gnss(i, data)?),
            Role::Truth => {
                let o = cdr::odometry(data).map_err(|_| Drop::Decode)?;
                Record::Truth(self.truth(&o, offset)?)
            }
            Role::WheelOdometry | Role::WheelSpeed if i != self.wheel_route => {
                return Err(Drop::ExtraWheel)
            }
            Role::WheelOdometry | Role::WheelSpeed => Record::Odom(self.wheel(i, data)?),
            Role::StaticTf => {
                let ts = cdr::tf_message(data).map_err(|_| Drop::Decode)?;
                let mut frames = Frames::default();
                if ts.iter().any(|t| frames.add(t).is_err()) {
                    return Err(Drop::BadTransform);
                }
                return Ok(None);
            }
            Role::Ignore => return Ok(None),
        }))
    }

    fn scan(&mut self, i: usize, sensor: u8, data: &[u8]) -> Result<Record, Drop> {
        let m = cdr::laser_scan(data).map_err(|_| Drop::Decode)?;
        let name = self.routes[i].cfg.lidar_name();
        let offset = self.routes[i].offset_ns;
        let scan = scan_of(&m, name, offset, &mut self.summary.no_returns);
        if scan.layout_error().is_some() {
            return Err(Drop::BadScanLayout);
        }
        Ok(Record::Scan { sensor, scan })
    }

    fn gnss(&self, i: usize, data: &[u8]) -> Result<GnssFix, Drop> {
        let m = cdr::nav_sat_fix(data).map_err(|_| Drop::Decode)?;
        let cfg = &self.routes[i].cfg;
        let datum = self.datum.as_ref().ok_or(Drop::BadCoordinates)?;
        gnss_fix(&m, datum, cfg, self.routes[i].offset_ns)
    }

    /// A wheel topic's message → the filter's wheel speed, its frame related to the IMU's
    /// through `/tf_static`.
    fn wheel(&mut self, i: usize, data: &[u8]) -> Result<WheelSpeed, Drop> {
        let (role, offset) = (self.routes[i].cfg.role, self.routes[i].offset_ns);
        let imu = self.imu_frame.clone();
        wheel_speed(role, data, offset, |frame| {
            self.between(&imu, frame).map(|r| r.q)
        })
    }

    /// A truth pose of `child_frame_id` in the ENU world → the IMU's state in NED/FRD.
    fn truth(&mut self, o: &cdr::Odometry, offset: TimeNs) -> Result<Truth, Drop> {
        let q_w_c = o.orientation.unit().ok_or(Drop::BadOrientation)?;
        let finite = o
            .position
            .iter()
            .chain(o.linear.iter())
            .chain(o.angular.iter());
        if !finite.clone().all(|x| x.is_finite()) {
            return Err(Drop::NonFinite);
        }
        let imu = self.imu_frame.clone();
        let c_i = self
            .between(&o.child_frame_id, &imu)
            .ok_or(Drop::MissingFrame)?;
        let p_w_i = o.position + q_w_c * c_i.t;
        let v_w_i = q_w_c * (o.linear + o.angular.cross(&c_i.t));
        Ok(Truth {
            t_ns: o.header.stamp_ns + offset,
            p_g_i: rc::ned_from_enu(&p_w_i),
            v_g_i: rc::ned_from_enu(&v_w_i),
            q_g_i: rc::q_ned_frd(&(q_w_c * c_i.q)),
        })
    }

    /// Frame `b` in frame `a` through `base_frame` (cached; `None` when tf lacks a frame).
    fn between(&mut self, a: &str, b: &str) -> Option<Rigid> {
        let key = (a.to_string(), b.to_string());
        if let Some(r) = self.between.get(&key) {
            return *r;
        }
        let r = self.survey.frames.between(&self.cfg.base_frame, a, b).ok();
        self.between.insert(key, r);
        r
    }
}

/// Whether every sensor topic has sent its first message and its frame resolves.
fn survey_done(routes: &[Route], wheel_route: usize, survey: &Survey, cfg: &RosConfig) -> bool {
    routes.iter().enumerate().all(|(i, r)| {
        let wants = matches!(r.cfg.role, Role::Imu | Role::Lidar | Role::Gnss)
            || (r.cfg.role == Role::Truth && cfg.init.explicit().is_none())
            || i == wheel_route;
        if !wants || !r.type_ok {
            return true;
        }
        match survey.first.get(&i) {
            None => false,
            Some(
                FirstMessage::Imu { frame, .. }
                | FirstMessage::Lidar { frame, .. }
                | FirstMessage::Gnss { frame }
                | FirstMessage::Wheel { frame },
            ) => survey.frames.resolve(&cfg.base_frame, frame).is_ok(),
            Some(_) => true,
        }
    })
}

fn routes_for(topics: &[TopicInfo], cfg: &RosConfig) -> Vec<Route> {
    let mut lidars = 0u8;
    cfg.mapping(topics)
        .into_iter()
        .map(|c| {
            let declared = topics.iter().find(|t| t.name == c.topic);
            let type_ok = match (c.role.message_type(), declared) {
                (None, _) => true,
                (Some(want), Some(t)) => t.type_name == want && is_cdr(&t.serialization_format),
                (Some(_), None) => false,
            };
            let sensor = lidars;
            if c.role == Role::Lidar && type_ok {
                lidars += 1;
            }
            Route {
                offset_ns: s_to_ns(c.time_offset_s),
                cfg: c,
                type_ok,
                sensor,
            }
        })
        .collect()
}

fn is_cdr(format: &str) -> bool {
    format.is_empty() || format == "cdr"
}

fn topic_summaries(topics: &[TopicInfo], routes: &[Route]) -> Vec<TopicSummary> {
    routes
        .iter()
        .map(|r| TopicSummary {
            topic: r.cfg.topic.clone(),
            type_name: topics
                .iter()
                .find(|t| t.name == r.cfg.topic)
                .map(|t| t.type_name.clone())
                .unwrap_or_default(),
            role: Some(r.cfg.role),
            ..TopicSummary::default()
        })
        .collect()
}

fn first_message(role: Role, data: &[u8], offset: TimeNs) -> Option<FirstMessage> {
    Some(match role {
        Role::Imu => {
            let m = cdr::imu(data).ok()?;
            FirstMessage::Imu {
                frame: m.header.frame_id,
                t_ns: m.header.stamp_ns + offset,
            }
        }
        Role::Lidar => {
            let m = cdr::laser_scan(data).ok()?;
            FirstMessage::Lidar {
                frame: m.header.frame_id,
                range_max: m.range_max as f64,
            }
        }
        Role::Gnss => FirstMessage::Gnss {
            frame: cdr::nav_sat_fix(data).ok()?.header.frame_id,
        },
        Role::Truth => FirstMessage::Truth(cdr::odometry(data).ok()?),
        Role::WheelOdometry | Role::WheelSpeed => FirstMessage::Wheel {
            frame: wheel_velocity(role, data).ok()?.1,
        },
        _ => FirstMessage::Other,
    })
}

/// A wheel topic's body velocity (FLU, at its frame's origin: the rear-axle centre) → the
/// forward speed `^I v_R,x` the filter's wheel-speed model reads (`fusion::odometry`).
/// `q_imu_of(frame)` is the rotation of the velocity's frame in the IMU frame (FLU; `None`: tf
/// does not relate them). Shared by a bag's import and the live bridge (`ros::live`).
pub fn wheel_speed(
    role: Role,
    data: &[u8],
    offset: TimeNs,
    q_imu_of: impl FnOnce(&str) -> Option<Quat>,
) -> Result<WheelSpeed, Drop> {
    let (stamp_ns, frame, v_flu) = wheel_velocity(role, data)?;
    if !v_flu.iter().all(|x| x.is_finite()) {
        return Err(Drop::NonFinite);
    }
    let q_imu_frame = q_imu_of(&frame).ok_or(Drop::MissingFrame)?;
    Ok(WheelSpeed {
        t_ns: stamp_ns + offset,
        speed_mps: rc::frd_from_flu(&(q_imu_frame * v_flu)).x,
    })
}

/// A wheel topic's stamp, velocity frame and linear velocity (FLU): `Odometry`'s twist is in
/// `child_frame_id`, a `TwistWithCovarianceStamped` in its header's frame (REP-105).
fn wheel_velocity(role: Role, data: &[u8]) -> Result<(TimeNs, String, Vec3), Drop> {
    if role == Role::WheelOdometry {
        let o = cdr::odometry(data).map_err(|_| Drop::Decode)?;
        Ok((o.header.stamp_ns, o.child_frame_id, o.linear))
    } else {
        let t = cdr::twist_with_covariance_stamped(data).map_err(|_| Drop::Decode)?;
        Ok((t.header.stamp_ns, t.header.frame_id, t.linear))
    }
}

/// A lidar's header entry: `q_i_l`, `p_i_l` from the FLU transform `imu ← laser`.
fn lidar_config(
    cfg: &TopicConfig,
    imu_l: &Rigid,
    range_max: f64,
) -> Result<LidarConfig, ImportError> {
    let extractor = cfg.extractor.clone().unwrap_or_default();
    crate::lidar::Extractor::new(extractor.clone()).map_err(|why| ImportError::Extractor {
        name: cfg.lidar_name(),
        why,
    })?;
    Ok(LidarConfig {
        name: cfg.lidar_name(),
        extrinsics: extrinsics_in_imu(imu_l),
        range_max_m: cfg.range_max_m.unwrap_or(range_max),
        aiding_rate_hz: cfg.aiding_rate_hz,
        extractor,
    })
}

/// A sensor's extrinsics in I (FRD) from the FLU transform `imu ← sensor`:
/// `q_i_l = q_frd_sensor(q)`, `p_i_l = frd_from_flu(t)`.
pub fn extrinsics_in_imu(imu_sensor: &Rigid) -> Extrinsics {
    Extrinsics {
        q_i_l: rc::q_frd_sensor(&imu_sensor.q),
        p_i_l: rc::frd_from_flu(&imu_sensor.t),
    }
}

/// `sensor_msgs/Imu` (FLU) → ω_m, a_m in I (FRD).
pub fn imu_sample(data: &[u8], offset: TimeNs) -> Result<ImuSample, Drop> {
    let m = cdr::imu(data).map_err(|_| Drop::Decode)?;
    let s = ImuSample {
        t_ns: m.header.stamp_ns + offset,
        gyro: rc::frd_from_flu(&m.angular_velocity),
        accel: rc::frd_from_flu(&m.linear_acceleration),
    };
    if s.is_finite() {
        Ok(s)
    } else {
        Err(Drop::NonFinite)
    }
}

/// A LaserScan as the log's scan, no-returns mapped as [`NoReturns`] says.
pub fn scan_of(m: &cdr::LaserScan, name: String, offset: TimeNs, nr: &mut NoReturns) -> Scan {
    let (lo, hi) = (m.range_min, m.range_max);
    let ranges = m
        .ranges
        .iter()
        .map(|&r| {
            if r.is_nan() {
                nr.nan += 1;
                0.0
            } else if r > hi {
                nr.beyond_max += 1;
                hi
            } else if r == f32::NEG_INFINITY {
                nr.below_min += 1;
                0.0
            } else {
                nr.below_min += u64::from(r < lo);
                r
            }
        })
        .collect();
    let intensities = (m.intensities.len() == m.ranges.len()).then(|| m.intensities.clone());
    Scan {
        t_ns: m.header.stamp_ns + offset,
        sensor: name,
        angle_min: m.angle_min as f64,
        angle_increment: m.angle_increment as f64,
        range_min: lo as f64,
        range_max: hi as f64,
        ranges,
        intensities,
        time_increment_ns: ns_or_bad(m.time_increment),
        scan_time_ns: ns_or_bad(m.scan_time),
    }
}

/// Seconds of a LaserScan timing field in ns; non-finite as `TimeNs::MIN`, which the scan's
/// layout check refuses ([`Drop::BadScanLayout`]) rather than taking as "instantaneous".
fn ns_or_bad(s: f32) -> TimeNs {
    if s.is_finite() {
        crate::conventions::s_to_ns(s as f64)
    } else {
        TimeNs::MIN
    }
}

/// `NavSatFix` → the antenna in G through the datum; 1σ from the ENU covariance.
pub fn gnss_fix(
    m: &cdr::NavSatFix,
    datum: &Datum,
    cfg: &TopicConfig,
    offset: TimeNs,
) -> Result<GnssFix, Drop> {
    if m.status < 0 {
        return Err(Drop::NoFix);
    }
    let vals = [m.latitude, m.longitude, m.altitude];
    if !vals
        .iter()
        .chain(m.position_covariance.iter())
        .all(|x| x.is_finite())
    {
        return Err(Drop::NonFinite);
    }
    let g = Geodetic::new(m.latitude, m.longitude, m.altitude).map_err(|_| Drop::BadCoordinates)?;
    let (sigma_h, sigma_v) = if m.position_covariance_type == 0 {
        (cfg.sigma_h_m, cfg.sigma_v_m)
    } else {
        let c = crate::conventions::Mat3::from_row_slice(&m.position_covariance);
        let ned = rc::ned_cov_from_enu(&c);
        (
            (0.5 * (ned[(0, 0)] + ned[(1, 1)])).max(0.0).sqrt(),
            ned[(2, 2)].max(0.0).sqrt(),
        )
    };
    if !(sigma_h > 0.0 && sigma_v > 0.0) {
        return Err(Drop::NonFinite);
    }
    Ok(GnssFix {
        t_ns: m.header.stamp_ns + offset,
        p_g_ant: datum.to_ned(&g),
        sigma_h,
        sigma_v,
    })
}

/// A record waiting for its turn, ordered by (stamp, rank, arrival).
struct Pending {
    key: (TimeNs, u8, u64),
    route: usize,
    rec: Record,
}

impl PartialEq for Pending {
    fn eq(&self, o: &Self) -> bool {
        self.key == o.key
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Pending {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.key.cmp(&o.key)
    }
}

/// Puts records in (stamp, rank) order within a window; refuses late and repeated ones.
struct Reorder {
    heap: BinaryHeap<Reverse<Pending>>,
    window_ns: TimeNs,
    newest_ns: TimeNs,
    released: Option<(TimeNs, u8)>,
    last_of_rank: HashMap<u8, TimeNs>,
    seq: u64,
}

impl Reorder {
    fn new(window_ns: TimeNs) -> Reorder {
        Reorder {
            heap: BinaryHeap::new(),
            window_ns,
            newest_ns: TimeNs::MIN,
            released: None,
            last_of_rank: HashMap::new(),
            seq: 0,
        }
    }

    fn push(
        &mut self,
        route: usize,
        rec: Record,
        s: &mut ImportSummary,
        sink: &mut dyn FnMut(Record),
    ) {
        let key = (rec.t_ns(), rank(&rec), self.seq);
        self.seq += 1;
        if self.released.is_some_and(|r| (key.0, key.1) < r) {
            count_drop(s, route, Drop::OutOfOrder);
            return;
        }
        self.newest_ns = self.newest_ns.max(key.0);
        self.heap.push(Reverse(Pending { key, route, rec }));
        let horizon = self.newest_ns.saturating_sub(self.window_ns);
        while self.heap.peek().is_some_and(|p| p.0.key.0 < horizon) {
            let Reverse(p) = self.heap.pop().expect("peeked");
            self.release(p, s, sink);
        }
    }

    fn release(&mut self, p: Pending, s: &mut ImportSummary, sink: &mut dyn FnMut(Record)) {
        let (t, rank) = (p.key.0, p.key.1);
        if self.last_of_rank.insert(rank, t) == Some(t) {
            count_drop(s, p.route, Drop::RepeatedStamp);
            return;
        }
        self.released = Some((t, rank));
        s.topics[p.route].records += 1;
        *s.records.entry(kind(&p.rec).into()).or_default() += 1;
        s.first_stamp_ns = Some(s.first_stamp_ns.map_or(t, |f| f.min(t)));
        s.last_stamp_ns = Some(s.last_stamp_ns.map_or(t, |l| l.max(t)));
        sink(p.rec);
    }

    fn finish(&mut self, s: &mut ImportSummary, sink: &mut dyn FnMut(Record)) {
        while let Some(Reverse(p)) = self.heap.pop() {
            self.release(p, s, sink);
        }
    }
}

fn count_drop(s: &mut ImportSummary, route: usize, why: Drop) {
    *s.topics[route].dropped.entry(why).or_default() += 1;
    *s.dropped.entry(why).or_default() += 1;
}

fn kind(r: &Record) -> &'static str {
    match r {
        Record::Header(_) => "header",
        Record::Imu(_) => "imu",
        Record::Scan { .. } => "scan",
        Record::Gnss(_) => "gnss",
        Record::Odom(_) => "odom",
        Record::Truth(_) => "truth",
    }
}

/// `lidar-ins import BAG --ros CONFIG --out LOG`: the bag as a log file (`.gz` compresses).
pub fn import(
    bag: &Path,
    config: &Path,
    out_log: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<ImportSummary, ImportError> {
    let cfg = RosConfig::load(config)?;
    let (im, header) = Importer::open(bag, cfg)?;
    let mut w = LogWriter::create(out_log)?;
    w.write(&Record::Header(Box::new(header)))?;
    let mut failed = None;
    let summary = im.stream(
        &mut |r| {
            if failed.is_none() {
                failed = w.write(&r).err();
            }
        },
        progress,
    )?;
    if let Some(e) = failed {
        return Err(e);
    }
    w.finish()?;
    Ok(summary)
}

/// The log's JSON Lines, written one record at a time (gzip when the name ends in `.gz`).
struct LogWriter {
    path: PathBuf,
    w: Box<dyn std::io::Write>,
}

impl LogWriter {
    fn create(path: &Path) -> Result<LogWriter, ImportError> {
        let f = std::fs::File::create(path).map_err(|source| ImportError::Write {
            path: path.to_path_buf(),
            source,
        })?;
        let w: Box<dyn std::io::Write> = if path.extension().is_some_and(|e| e == "gz") {
            Box::new(std::io::BufWriter::new(flate2::write::GzEncoder::new(
                f,
                flate2::Compression::fast(),
            )))
        } else {
            Box::new(std::io::BufWriter::new(f))
        };
        Ok(LogWriter {
            path: path.to_path_buf(),
            w,
        })
    }

    fn err(&self, source: std::io::Error) -> ImportError {
        ImportError::Write {
            path: self.path.clone(),
            source,
        }
    }

    fn write(&mut self, r: &Record) -> Result<(), ImportError> {
        serde_json::to_writer(&mut self.w, r).map_err(|e| self.err(e.into()))?;
        self.w.write_all(b"\n").map_err(|e| self.err(e))
    }

    fn finish(mut self) -> Result<(), ImportError> {
        self.w.flush().map_err(|e| self.err(e))
    }
}
