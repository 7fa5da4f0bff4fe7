//! The live ROS 2 bridge's conversions, pure (the session and its tasks are
//! `service::ros_bridge`'s): rmw_zenoh samples of the mapped sensor topics → the filter's inputs,
//! with the same conversions as a bag's import (`ros::import`: FLU → FRD, REP-117 no-returns,
//! WGS84 → NED through the datum, wheel velocity into the IMU frame through `/tf_static`); and the propagator's navigation state → `nav_msgs/Odometry`,
//! `geometry_msgs/PoseWithCovarianceStamped`, `/tf` and `diagnostic_msgs/DiagnosticArray`
//! (FRD/NED → FLU/ENU through [`crate::conventions::ros`] only). Every refusal has a reason.

use crate::conventions::{ros as rc, Mat3, Quat, TimeNs, Vec3};
use crate::fusion::integrity::NavStatus;
use crate::fusion::{Extrinsics, GnssFix, WheelSpeed};
use crate::geo::Datum;
use crate::ins::ImuSample;
use crate::lidar::Scan;
use crate::ros::cdr::{self, RawQuat, Stamp, StampRange, Transform};
use crate::ros::frames::{FrameError, Frames};
use crate::ros::import::{
    extrinsics_in_imu, gnss_fix, imu_sample, scan_of, wheel_speed, Drop, NoReturns,
};
use crate::ros::rmw_zenoh::{self as rz, Attachment, KeyMatch, MsgType, NameError, TopicName};
use crate::ros::topics::{Role, RosConfig, TopicConfig};
use std::collections::{BTreeMap, HashMap};

/// Why the bridge refused a sample (the `reason` label of its refusal counter).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Refusal {
    /// The CDR payload did not decode (short, malformed, another encapsulation).
    Decode,
    /// NaN or infinite values.
    NonFinite,
    /// `NavSatFix.status` below `STATUS_FIX`.
    NoFix,
    /// Latitude, longitude or altitude outside WGS84's ranges.
    BadCoordinates,
    /// A scan whose angles or limits make no sense.
    BadScanLayout,
    /// The key names another message type than the topic's role reads.
    UnknownType,
    /// The right type name with another type hash (another definition of the message).
    TypeHash,
    /// No attachment, or not rmw_zenoh's 33-byte layout.
    Attachment,
    /// The converted message fails the project's wire validation (`msg::Validate`).
    Invalid,
    /// A wheel velocity's frame that `/tf_static` (so far) does not relate to the IMU frame.
    MissingFrame,
    /// A `/tf_static` transform that is not finite or not a unit rotation.
    BadTransform,
}

impl Refusal {
    pub const ALL: [Refusal; 11] = [
        Refusal::Decode,
        Refusal::NonFinite,
        Refusal::NoFix,
        Refusal::BadCoordinates,
        Refusal::BadScanLayout,
        Refusal::UnknownType,
        Refusal::TypeHash,
        Refusal::Attachment,
        Refusal::Invalid,
        Refusal::MissingFrame,
        Refusal::BadTransform,
    ];

    pub fn label(self) -> &'static str {
        match self {
            Refusal::Decode => "decode",
            Refusal::NonFinite => "non_finite",
            Refusal::NoFix => "no_fix",
            Refusal::BadCoordinates => "bad_coordinates",
            Refusal::BadScanLayout => "bad_scan_layout",
            Refusal::UnknownType => "unknown_type",
            Refusal::TypeHash => "type_hash",
            Refusal::Attachment => "attachment",
            Refusal::Invalid => "invalid",
            Refusal::MissingFrame => "missing_frame",
            Refusal::BadTransform => "bad_transform",
        }
    }
}

impl From<Drop> for Refusal {
    fn from(d: Drop) -> Refusal {
        match d {
            Drop::NonFinite => Refusal::NonFinite,
            Drop::NoFix => Refusal::NoFix,
            Drop::BadCoordinates => Refusal::BadCoordinates,
            Drop::BadScanLayout => Refusal::BadScanLayout,
            Drop::UnknownType => Refusal::UnknownType,
            Drop::MissingFrame => Refusal::MissingFrame,
            Drop::BadTransform => Refusal::BadTransform,
            _ => Refusal::Decode,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    #[error("topic '{topic}': {why}")]
    Name { topic: String, why: NameError },
    #[error("topic '{topic}' is a NavSatFix, but the mapping has no [datum] (the WGS84 origin of the local NED frame)")]
    NoDatum { topic: String },
    #[error("[datum]: {0}")]
    BadDatum(crate::geo::GeoError),
    #[error("no topic with role \"imu\" is mapped: the filter needs one IMU")]
    NoImu,
    #[error("topic '{topic}': a second IMU topic ('{first}' drives the filter)")]
    ExtraImu { topic: String, first: String },
    #[error("topic '{topic}': a second wheel topic ('{first}' drives the filter)")]
    ExtraWheel { topic: String, first: String },
    #[error("lidar name '{name}' of topic '{topic}' is used twice")]
    DuplicateLidar { topic: String, name: String },
}

/// One mapped sensor topic the bridge subscribes to.
#[derive(Debug, Clone, PartialEq)]
pub struct Input {
    pub topic: TopicName,
    pub role: Role,
    pub ty: MsgType,
    pub cfg: TopicConfig,
}

/// The mapping's IMU, LIDAR, GNSS, wheel and `/tf_static` topics (in file order; `truth` is a
/// bag's only), and the datum when a GNSS topic needs it.
pub fn inputs(cfg: &RosConfig) -> Result<(Vec<Input>, Option<Datum>), InputError> {
    let mut out: Vec<Input> = Vec::new();
    for t in &cfg.topic {
        let ty = match t.role {
            Role::Imu => rz::IMU,
            Role::Lidar => rz::LASER_SCAN,
            Role::Gnss => rz::NAV_SAT_FIX,
            Role::WheelOdometry => rz::ODOMETRY,
            Role::WheelSpeed => rz::TWIST_WITH_COVARIANCE_STAMPED,
            Role::StaticTf => rz::TF_MESSAGE,
            Role::Truth | Role::Ignore => continue,
        };
        let topic = TopicName::new(&t.topic).map_err(|why| InputError::Name {
            topic: t.topic.clone(),
            why,
        })?;
        check_unique(&out, t)?;
        out.push(Input {
            topic,
            role: t.role,
            ty,
            cfg: t.clone(),
        });
    }
    if !out.iter().any(|i| i.role == Role::Imu) {
        return Err(InputError::NoImu);
    }
    let needs_datum = out.iter().find(|i| i.role == Role::Gnss);
    let datum = match (cfg.datum, needs_datum) {
        (Some(g), _) => Some(Datum::new(g).map_err(InputError::BadDatum)?),
        (None, Some(i)) => {
            return Err(InputError::NoDatum {
                topic: i.cfg.topic.clone(),
            })
        }
        (None, None) => None,
    };
    Ok((out, datum))
}

/// One IMU and one wheel topic drive the filter; LIDAR names key the scans
/// (`lins/<vehicle>/lidar/<name>/…`).
fn check_unique(seen: &[Input], t: &TopicConfig) -> Result<(), InputError> {
    let first_of = |wheel: bool| {
        seen.iter()
            .find(|i| i.role.is_wheel() == wheel && (wheel || i.role == Role::Imu))
            .map(|i| i.cfg.topic.clone())
    };
    if let (Role::Imu, Some(first)) = (t.role, first_of(false)) {
        return Err(InputError::ExtraImu {
            topic: t.topic.clone(),
            first,
        });
    }
    if let (true, Some(first)) = (t.role.is_wheel(), first_of(true)) {
        return Err(InputError::ExtraWheel {
            topic: t.topic.clone(),
            first,
        });
    }
    if t.role == Role::Lidar {
        let name = t.lidar_name();
        if seen
            .iter()
            .any(|i| i.role == Role::Lidar && i.cfg.lidar_name() == name)
        {
            return Err(InputError::DuplicateLidar {
                topic: t.topic.clone(),
                name,
            });
        }
    }
    Ok(())
}

/// A converted sensor sample, in the filter's frames.
#[derive(Debug, Clone, PartialEq)]
pub enum Converted {
    Imu(ImuSample),
    Scan(Scan),
    Gnss(GnssFix),
    Wheel(WheelSpeed),
    /// `/tf_static` transforms (FLU), each checked: for the [`StaticTree`].
    StaticTf(Vec<Transform>),
}

/// What a conversion needs besides the sample: the graph's domain, the datum of NavSatFix, and
/// the `/tf_static` tree learned so far (wheel frames).
#[derive(Debug, Clone, Copy)]
pub struct Env<'a> {
    pub domain_id: u32,
    pub datum: Option<&'a Datum>,
    pub tree: &'a StaticTree,
}

/// One sample of an input topic → its attachment and the filter's input. Checked in order: the
/// key's type and hash, the attachment, then the CDR payload and its values.
pub fn convert(
    input: &Input,
    env: &Env,
    key: &str,
    payload: &[u8],
    attachment: Option<&[u8]>,
    no_returns: &mut NoReturns,
) -> Result<(Attachment, Converted), Refusal> {
    match rz::match_key(key, env.domain_id, &input.topic, &input.ty) {
        KeyMatch::Exact => {}
        KeyMatch::OtherHash(_) => return Err(Refusal::TypeHash),
        KeyMatch::OtherType(_) | KeyMatch::NotThisTopic => return Err(Refusal::UnknownType),
    }
    let att = Attachment::decode(attachment).map_err(|_| Refusal::Attachment)?;
    let offset = crate::conventions::s_to_ns(input.cfg.time_offset_s);
    let converted = match input.role {
        Role::Imu => Converted::Imu(imu_sample(payload, offset)?),
        Role::Lidar => {
            let m = cdr::laser_scan(payload).map_err(|_| Refusal::Decode)?;
            let scan = scan_of(&m, input.cfg.lidar_name(), offset, no_returns);
            if scan.layout_error().is_some() {
                return Err(Refusal::BadScanLayout);
            }
            Converted::Scan(scan)
        }
        Role::Gnss => {
            let m = cdr::nav_sat_fix(payload).map_err(|_| Refusal::Decode)?;
            let d = env.datum.ok_or(Refusal::BadCoordinates)?;
            Converted::Gnss(gnss_fix(&m, d, &input.cfg, offset)?)
        }
        Role::WheelOdometry | Role::WheelSpeed => {
            Converted::Wheel(wheel_speed(input.role, payload, offset, |frame| {
                env.tree.q_imu(frame)
            })?)
        }
        Role::StaticTf => Converted::StaticTf(static_transforms(payload)?),
        Role::Truth | Role::Ignore => return Err(Refusal::UnknownType),
    };
    Ok((att, converted))
}

/// A `TFMessage`'s transforms, every one finite with a unit rotation (else none is taken).
fn static_transforms(payload: &[u8]) -> Result<Vec<Transform>, Refusal> {
    let ts = cdr::tf_message(payload).map_err(|_| Refusal::Decode)?;
    let mut check = Frames::default();
    if ts.iter().any(|t| check.add(t).is_err()) {
        return Err(Refusal::BadTransform);
    }
    Ok(ts)
}

/// What the bridge learned from `/tf_static` (FLU, as ROS sends it), resolved through the
/// vehicle frame `base`; `imu` is the IMU's frame (the outputs' body frame), which is I.
#[derive(Debug, Clone)]
pub struct StaticTree {
    frames: Frames,
    base: String,
    imu: String,
}

impl StaticTree {
    pub fn new(base: &str, imu: &str) -> StaticTree {
        StaticTree {
            frames: Frames::default(),
            base: base.to_string(),
            imu: imu.to_string(),
        }
    }

    /// Take checked transforms (`Converted::StaticTf`); a later one of a child replaces it.
    pub fn add(&mut self, ts: &[Transform]) {
        for t in ts {
            let _ = self.frames.add(t);
        }
    }

    /// The rotation of `frame` in the IMU frame (FLU); the IMU's own frame needs no tf.
    pub fn q_imu(&self, frame: &str) -> Option<Quat> {
        if frame == self.imu {
            return Some(Quat::identity());
        }
        let r = self.frames.between(&self.base, &self.imu, frame).ok()?;
        Some(r.q)
    }

    /// A sensor frame's extrinsics in I (FRD), as a bag's import puts them in a log header.
    pub fn extrinsics(&self, frame: &str) -> Result<Extrinsics, FrameError> {
        let r = self.frames.between(&self.base, &self.imu, frame)?;
        Ok(extrinsics_in_imu(&r))
    }
}

/// How far `/tf_static`'s extrinsics of a sensor frame may be from the configured ones.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    pub p_m: f64,
    pub theta_rad: f64,
}

/// A configured sensor frame against `/tf_static`.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameCheck {
    /// `/tf_static` does not (yet) chain the frame to the IMU's through the base frame.
    Missing,
    /// Learned: its extrinsics in I, the distance between the two origins and the angle of
    /// the rotation between the two mountings.
    Learned {
        learned: Extrinsics,
        dp_m: f64,
        dtheta_rad: f64,
        agrees: bool,
    },
}

/// Every configured frame's extrinsics (in I, FRD) against what the tree has learned.
pub fn check_extrinsics(
    tree: &StaticTree,
    configured: &BTreeMap<String, Extrinsics>,
    tol: &Tolerance,
) -> BTreeMap<String, FrameCheck> {
    let check = |frame: &str, want: &Extrinsics| match tree.extrinsics(frame) {
        Err(_) => FrameCheck::Missing,
        Ok(learned) => {
            let dp_m = (learned.p_i_l - want.p_i_l).norm();
            let dtheta_rad = learned.q_i_l.angle_to(&want.q_i_l);
            FrameCheck::Learned {
                learned,
                dp_m,
                dtheta_rad,
                agrees: dp_m <= tol.p_m && dtheta_rad <= tol.theta_rad,
            }
        }
    };
    configured
        .iter()
        .map(|(frame, want)| (frame.clone(), check(frame, want)))
        .collect()
}

/// `/health`'s words for the checks (`None`: every frame learned and agreeing): the frames
/// `/tf_static` lacks and those that disagree, by name.
pub fn extrinsics_detail(checks: &BTreeMap<String, FrameCheck>) -> Option<String> {
    let missing: Vec<&str> = checks
        .iter()
        .filter(|(_, c)| **c == FrameCheck::Missing)
        .map(|(f, _)| f.as_str())
        .collect();
    let disagree: Vec<String> = checks
        .iter()
        .filter_map(|(f, c)| match c {
            FrameCheck::Learned {
                dp_m,
                dtheta_rad,
                agrees: false,
                ..
            } => Some(format!(
                "{f} ({:.3} m, {:.2}°)",
                dp_m,
                dtheta_rad.to_degrees()
            )),
            _ => None,
        })
        .collect();
    let mut parts = Vec::new();
    if !missing.is_empty() {
        parts.push(format!("not in /tf_static: {}", missing.join(", ")));
    }
    if !disagree.is_empty() {
        let list = disagree.join(", ");
        parts.push(format!(
            "/tf_static disagrees with the configured extrinsics: {list}"
        ));
    }
    (!parts.is_empty()).then(|| parts.join("; "))
}

/// Sequence numbers per publisher GID: samples the network lost (or a publisher skipped) show
/// as gaps; a restarted publisher (a number not above the last) starts over.
#[derive(Debug, Default)]
pub struct Sequences {
    last: HashMap<[u8; rz::GID_LEN], i64>,
}

impl Sequences {
    /// Record `a`; the number of sequence numbers skipped since its publisher's last sample.
    pub fn observe(&mut self, a: &Attachment) -> u64 {
        let prev = self.last.insert(a.gid, a.sequence_number);
        match prev {
            Some(p) if a.sequence_number > p => (a.sequence_number - p - 1) as u64,
            _ => 0,
        }
    }
}

/// The propagator's navigation state, in this crate's frames (I in G, NED/FRD).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavIn {
    pub t_ns: TimeNs,
    pub p_g_i: Vec3,
    pub v_g_i: Vec3,
    pub q_g_i: Quat,
    /// 1σ of position (m), velocity (m/s) and attitude δθ (rad), about N, E, D.
    pub sigma_p: Vec3,
    pub sigma_v: Vec3,
    pub sigma_att: Vec3,
}

/// The frame names of the outputs: the world (ENU, REP-105 `map`) and the body (the IMU's
/// frame in FLU; name it `base_link` when the IMU is at the vehicle's origin).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutFrames {
    pub map: String,
    pub body: String,
}

/// One navigation state as ROS messages.
#[derive(Debug, Clone, PartialEq)]
pub struct NavOutputs {
    pub odometry: cdr::OdometryOut,
    pub pose: cdr::PoseWithCovariance,
    pub transform: cdr::TransformOut,
}

/// REP-105's Odometry, pose and transform of the body in the map: position and orientation
/// in ENU, the pose covariance's rotation part about ENU's axes (δθ of eqn 12 is resolved in
/// G, so it only changes axes), the twist in the body (FLU). The state has no angular rate:
/// the twist's angular part is zero with variances −1 (unknown, as `sensor_msgs/Imu` marks it).
pub fn nav_outputs(n: &NavIn, f: &OutFrames) -> Result<NavOutputs, StampRange> {
    let stamp = Stamp::of(n.t_ns)?;
    let q = rc::q_enu_flu(&n.q_g_i);
    let q = q.quaternion();
    let orientation = RawQuat([q.i, q.j, q.k, q.w]);
    let position = rc::enu_from_ned(&n.p_g_i);
    let diag = |s: &Vec3| Mat3::from_diagonal(&s.component_mul(s));
    let pose = cdr::PoseWithCovariance {
        position,
        orientation,
        covariance: cov6(
            &rc::enu_cov_from_ned(&diag(&n.sigma_p)),
            &rc::enu_cov_from_ned(&diag(&n.sigma_att)),
        ),
    };
    let r_g_i = n.q_g_i.to_rotation_matrix().into_inner();
    let v_i = n.q_g_i.inverse() * n.v_g_i;
    let c_v_i = r_g_i.transpose() * diag(&n.sigma_v) * r_g_i;
    let twist = cdr::TwistWithCovariance {
        linear: rc::flu_from_frd(&v_i),
        angular: Vec3::zeros(),
        covariance: cov6(&rc::flu_cov_from_frd(&c_v_i), &(-Mat3::identity())),
    };
    let transform = cdr::TransformOut {
        stamp,
        parent: f.map.clone(),
        child: f.body.clone(),
        translation: position,
        rotation: orientation,
    };
    let odometry = cdr::OdometryOut {
        stamp,
        frame_id: f.map.clone(),
        child_frame_id: f.body.clone(),
        pose: pose.clone(),
        twist,
    };
    Ok(NavOutputs {
        odometry,
        pose,
        transform,
    })
}

/// A 6 × 6 row-major covariance from its two diagonal 3 × 3 blocks.
fn cov6(a: &Mat3, b: &Mat3) -> [f64; 36] {
    let mut out = [0.0; 36];
    for i in 0..3 {
        for j in 0..3 {
            out[i * 6 + j] = a[(i, j)];
            out[(i + 3) * 6 + j + 3] = b[(i, j)];
        }
    }
    out
}

/// `diagnostic_msgs/DiagnosticStatus` levels.
pub const LEVEL_OK: u8 = 0;
pub const LEVEL_WARN: u8 = 1;
pub const LEVEL_ERROR: u8 = 2;

/// The navigation solution's health for `/diagnostics`: OK when fused and fresh, WARN when
/// degraded or dead reckoning (fusion silent), ERROR when lost.
pub fn nav_diagnostic(
    name: &str,
    integrity: NavStatus,
    dead_reckoning: bool,
    sigma_p: &Vec3,
    since_base_s: f64,
) -> cdr::DiagnosticStatus {
    let level = match (integrity, dead_reckoning) {
        (NavStatus::Lost, _) => LEVEL_ERROR,
        (NavStatus::Fused, false) => LEVEL_OK,
        _ => LEVEL_WARN,
    };
    let freshness = if dead_reckoning {
        "dead reckoning"
    } else {
        "fused"
    };
    let sigma_h = (sigma_p.x * sigma_p.x + sigma_p.y * sigma_p.y).sqrt();
    cdr::DiagnosticStatus {
        level,
        name: name.to_string(),
        message: format!("integrity {}, {freshness}", integrity.name()),
        hardware_id: String::new(),
        values: vec![
            ("integrity".into(), integrity.name().into()),
            ("freshness".into(), freshness.into()),
            ("sigma_horizontal_m".into(), format!("{sigma_h:.3}")),
            ("since_fusion_s".into(), format!("{since_base_s:.3}")),
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::from_yaw_pitch_roll;

    #[test]
    fn a_vehicle_heading_north_is_yaw_90_in_enu_with_its_velocity_forward() {
        // NED yaw 0 (facing north), moving north at 10 m/s and 1 m/s down
        let n = NavIn {
            t_ns: 1_700_000_000_500_000_000,
            p_g_i: Vec3::new(100.0, 20.0, -3.0),
            v_g_i: Vec3::new(10.0, 0.0, 1.0),
            q_g_i: from_yaw_pitch_roll(0.0, 0.0, 0.0),
            sigma_p: Vec3::new(1.0, 2.0, 3.0),
            sigma_v: Vec3::new(0.1, 0.2, 0.3),
            sigma_att: Vec3::new(0.01, 0.02, 0.03),
        };
        let f = OutFrames {
            map: "map".into(),
            body: "base_link".into(),
        };
        let o = nav_outputs(&n, &f).unwrap();
        assert_eq!(o.pose.position, Vec3::new(20.0, 100.0, 3.0));
        let [x, y, z, w] = o.pose.orientation.0;
        let q = Quat::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        // FLU x (forward) points north = ENU +y
        assert!((q * Vec3::x() - Vec3::y()).norm() < 1e-12);
        assert!((o.odometry.twist.linear - Vec3::new(10.0, 0.0, -1.0)).norm() < 1e-12);
        let c = &o.pose.covariance;
        assert_eq!([c[0], c[7], c[14]], [4.0, 1.0, 9.0]);
        assert_eq!(
            [c[21], c[28], c[35]],
            [0.02 * 0.02, 0.01 * 0.01, 0.03 * 0.03]
        );
        let t = &o.odometry.twist.covariance;
        assert!((t[0] - 0.01).abs() < 1e-15 && (t[7] - 0.04).abs() < 1e-15);
        assert_eq!(t[21], -1.0);
        assert_eq!(o.transform.translation, o.pose.position);
        assert_eq!(o.odometry.stamp.nanosec, 500_000_000);
    }

    /// A `TwistWithCovarianceStamped` of `frame`, as rmw_zenoh carries it on `/wheel/twist`.
    fn wheel_twist(frame: &str, v_flu: Vec3) -> (Input, String, Vec<u8>) {
        let mut w = cdr::Writer::new();
        w.header(&Stamp::of(1_700_000_000_250_000_000).unwrap(), frame);
        w.vec3(&v_flu);
        w.vec3(&Vec3::zeros());
        w.f64s(&[0.0; 36]);
        let input = Input {
            topic: TopicName::new("/wheel/twist").unwrap(),
            role: Role::WheelSpeed,
            ty: rz::TWIST_WITH_COVARIANCE_STAMPED,
            cfg: TopicConfig::default_for("/wheel/twist", Role::WheelSpeed),
        };
        let key = rz::topic_key(0, &input.topic, &input.ty);
        (input, key, w.finish())
    }

    #[test]
    fn wheel_speed_is_the_velocity_in_the_imu_frame_once_tf_static_relates_them() {
        // the IMU is yawed 90° left in base_link: base_link's x is the IMU's −y (FLU)
        let q = Quat::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let mut tree = StaticTree::new("base_link", "imu_link");
        let att = Attachment {
            sequence_number: 1,
            source_timestamp_ns: 0,
            gid: [7; 16],
        }
        .encode();
        let convert_in = |tree: &StaticTree, frame: &str| {
            let (input, key, payload) = wheel_twist(frame, Vec3::new(2.0, 0.5, 0.0));
            let env = Env {
                domain_id: 0,
                datum: None,
                tree,
            };
            let mut nr = NoReturns::default();
            convert(&input, &env, &key, &payload, Some(&att), &mut nr).map(|(_, c)| c)
        };
        assert_eq!(convert_in(&tree, "base_link"), Err(Refusal::MissingFrame));
        tree.add(&[Transform {
            parent: "base_link".into(),
            child: "imu_link".into(),
            translation: Vec3::new(0.5, 0.0, 0.2),
            rotation: RawQuat([q.i, q.j, q.k, q.w]),
        }]);
        // (2, 0.5) in base_link is (0.5, −2) in the IMU's FLU axes: forward 0.5 m/s
        let Ok(Converted::Wheel(w)) = convert_in(&tree, "base_link") else {
            panic!("not converted")
        };
        assert_eq!(w.t_ns, 1_700_000_000_250_000_000);
        assert!((w.speed_mps - 0.5).abs() < 1e-12, "{}", w.speed_mps);
        let Ok(Converted::Wheel(w)) = convert_in(&tree, "imu_link") else {
            panic!("the IMU's own frame needs no tf")
        };
        assert!((w.speed_mps - 2.0).abs() < 1e-12);
        assert_eq!(convert_in(&tree, "odom_link"), Err(Refusal::MissingFrame));
        // base_link's origin in the IMU frame: (0, 0.5, −0.2) in FLU, (0, −0.5, 0.2) in FRD
        let e = tree.extrinsics("base_link").unwrap();
        assert!(
            (e.p_i_l - Vec3::new(0.0, -0.5, 0.2)).norm() < 1e-12,
            "{}",
            e.p_i_l
        );
    }

    #[test]
    fn sequence_gaps_are_counted_per_publisher() {
        let a = |gid: u8, n: i64| Attachment {
            sequence_number: n,
            source_timestamp_ns: 0,
            gid: [gid; 16],
        };
        let mut s = Sequences::default();
        assert_eq!(s.observe(&a(1, 1)), 0);
        assert_eq!(s.observe(&a(1, 2)), 0);
        assert_eq!(s.observe(&a(2, 9)), 0);
        assert_eq!(s.observe(&a(1, 5)), 2);
        assert_eq!(s.observe(&a(1, 1)), 0, "a restarted publisher");
    }
}
