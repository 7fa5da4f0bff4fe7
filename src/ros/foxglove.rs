//! Recordings people can look at: a replay as an MCAP file in Foxglove's schemas
//! (`schemas/ros.md`, "Recordings"; layout in `deploy/foxglove/`).
//!
//! Every channel is `json` messages under a `jsonschema` schema named as Foxglove's
//! (`foxglove.PoseInFrame`, …): Foxglove reads that pair natively, and each schema lists the
//! fields this writer always fills as `required`, so a reader can check every message.
//! Frames: `map` is ENU (Foxglove's 3D panel is z-up); G is its child `ned` through one static
//! transform (the only ENU ↔ NED step here, `conventions::ros::r_ned_enu`); the IMU body `imu`
//! (FRD) moves in `ned`; each LIDAR `lidar_<name>` is a static child of `imu`.

use crate::conventions::{ros as rc, Quat, TimeNs, Vec3};
use crate::geo::Datum;
use crate::lidar::Scan;
use crate::log::Header;
use crate::replay::{LidarStep, Row};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

pub const TRACK: &str = "/track";
pub const TF: &str = "/tf";
pub const FIX: &str = "/fix";
pub const MAP: &str = "/map";
pub const EXTRACTED: &str = "/lines/extracted";
pub const PREDICTED: &str = "/lines/predicted";
/// The ROS 2 outputs, as CDR under their `ros2msg` definitions (what `ros2 bag record` of the
/// live bridge would hold): `nav_msgs/msg/Odometry` and `PoseWithCovarianceStamped`.
pub const ODOM: &str = "/odom";
pub const POSE: &str = "/pose";
/// Their frames: REP-105's world (ENU) and the IMU body in FLU.
pub const ROS_FRAMES: (&str, &str) = ("map", "imu_flu");

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: MCAP: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("{path}: {source}")]
    Stamp {
        path: PathBuf,
        source: crate::ros::cdr::StampRange,
    },
}

/// Messages written, by topic.
pub type Counts = BTreeMap<String, u64>;

/// An MCAP file being written: channels made on first use, messages counted by topic.
pub struct Recording {
    path: PathBuf,
    w: mcap::Writer<BufWriter<std::fs::File>>,
    channels: BTreeMap<String, u16>,
    counts: Counts,
    lidar_frames: Vec<String>,
    range_max: Vec<f64>,
}

impl Recording {
    /// Create the file and write the static frames and the map (at the first time `t0_ns`).
    pub fn create(path: &Path, h: &Header, t0_ns: TimeNs) -> Result<Recording, RecordingError> {
        let f = std::fs::File::create(path).map_err(|source| RecordingError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let w = mcap::Writer::new(BufWriter::new(f)).map_err(|source| RecordingError::Mcap {
            path: path.to_path_buf(),
            source,
        })?;
        let mut r = Recording {
            path: path.to_path_buf(),
            w,
            channels: BTreeMap::new(),
            counts: Counts::new(),
            lidar_frames: h
                .lidars
                .iter()
                .map(|l| format!("lidar_{}", l.name))
                .collect(),
            range_max: h.lidars.iter().map(|l| l.range_max_m).collect(),
        };
        r.static_frames(h, t0_ns)?;
        r.map(h, t0_ns)?;
        Ok(r)
    }

    fn err(&self, source: mcap::McapError) -> RecordingError {
        RecordingError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    /// One JSON message on `topic` (schema `schema`) at `t_ns`.
    fn put(
        &mut self,
        topic: &str,
        schema: &'static str,
        t_ns: TimeNs,
        msg: &Value,
    ) -> Result<(), RecordingError> {
        let channel = match self.channels.get(topic) {
            Some(&c) => c,
            None => {
                let text = serde_json::to_vec(&schema_of(schema)).expect("JSON values serialize");
                self.channel(topic, schema, ("jsonschema", &text), "json")?
            }
        };
        let data = serde_json::to_vec(msg).expect("JSON values serialize");
        self.write(topic, channel, t_ns, &data)
    }

    /// One CDR message of ROS 2 type `ty` on `topic` at `t_ns`.
    fn put_cdr(
        &mut self,
        topic: &str,
        ty: &'static str,
        t_ns: TimeNs,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        let channel = match self.channels.get(topic) {
            Some(&c) => c,
            None => {
                let def = crate::ros::msgdefs::definition(ty).unwrap_or_default();
                self.channel(topic, ty, ("ros2msg", def.as_bytes()), "cdr")?
            }
        };
        self.write(topic, channel, t_ns, data)
    }

    fn write(
        &mut self,
        topic: &str,
        channel: u16,
        t_ns: TimeNs,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        let n = self.counts.entry(topic.to_string()).or_default();
        let t = t_ns.max(0) as u64;
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: *n as u32,
            log_time: t,
            publish_time: t,
        };
        *n += 1;
        self.w
            .write_to_known_channel(&header, data)
            .map_err(|e| self.err(e))
    }

    /// A channel for `topic` under schema `name` given as `(encoding, text)`.
    fn channel(
        &mut self,
        topic: &str,
        name: &str,
        (encoding, text): (&str, &[u8]),
        message_encoding: &str,
    ) -> Result<u16, RecordingError> {
        let s = self
            .w
            .add_schema(name, encoding, text)
            .map_err(|e| self.err(e))?;
        let c = self
            .w
            .add_channel(s, topic, message_encoding, &BTreeMap::new())
            .map_err(|e| self.err(e))?;
        self.channels.insert(topic.to_string(), c);
        Ok(c)
    }

    fn static_frames(&mut self, h: &Header, t0: TimeNs) -> Result<(), RecordingError> {
        let q_enu_ned = quat_of_matrix(&rc::r_ned_enu());
        let tf = frame_transform(t0, "map", "ned", &Vec3::zeros(), &q_enu_ned);
        self.put(TF, "foxglove.FrameTransform", t0, &tf)?;
        for (l, frame) in h.lidars.iter().zip(self.lidar_frames.clone()) {
            let (p, q) = (&l.extrinsics.p_i_l, &l.extrinsics.q_i_l);
            let tf = frame_transform(t0, "imu", &frame, p, q);
            self.put(TF, "foxglove.FrameTransform", t0, &tf)?;
        }
        Ok(())
    }

    /// The map's planes as outlines in `ned`, one entity per plane.
    fn map(&mut self, h: &Header, t0: TimeNs) -> Result<(), RecordingError> {
        let entities: Vec<Value> = h
            .map
            .iter()
            .map(|p| {
                let c = p.extent.corners();
                let outline = [c[0], c[1], c[3], c[2]];
                let line = line_primitive(1, &outline, [0.6, 0.6, 0.6, 1.0]);
                entity(t0, "ned", &format!("plane {}", p.id), vec![line])
            })
            .collect();
        let msg = json!({ "deletions": [], "entities": entities });
        self.put(MAP, "foxglove.SceneUpdate", t0, &msg)
    }

    /// One estimate: the track pose, `ned → imu`, and with a datum the WGS84 fix.
    pub fn row(&mut self, r: &Row, datum: Option<&Datum>) -> Result<(), RecordingError> {
        let pose = json!({
            "timestamp": time(r.t_ns), "frame_id": "ned", "pose": pose(&r.p_g_i, &r.q_g_i),
        });
        self.put(TRACK, "foxglove.PoseInFrame", r.t_ns, &pose)?;
        let tf = frame_transform(r.t_ns, "ned", "imu", &r.p_g_i, &r.q_g_i);
        self.put(TF, "foxglove.FrameTransform", r.t_ns, &tf)?;
        if let Some(d) = datum {
            self.put(FIX, "foxglove.LocationFix", r.t_ns, &location_fix(r, d))?;
        }
        self.ros_outputs(r)
    }

    /// The live bridge's outputs of one estimate (`ros::live::nav_outputs`, the one place
    /// NED/FRD become ENU/FLU), CDR-encoded as the bridge publishes them.
    fn ros_outputs(&mut self, r: &Row) -> Result<(), RecordingError> {
        use crate::ros::{cdr, live};
        let sigma = |m: &crate::conventions::Mat3| m.diagonal().map(|v| v.max(0.0).sqrt());
        let n = live::NavIn {
            t_ns: r.t_ns,
            p_g_i: r.p_g_i,
            v_g_i: r.v_g_i,
            q_g_i: r.q_g_i,
            sigma_p: sigma(&r.p_pos),
            sigma_v: sigma(&r.p_vel),
            sigma_att: sigma(&r.p_att),
        };
        let frames = live::OutFrames {
            map: ROS_FRAMES.0.to_string(),
            body: ROS_FRAMES.1.to_string(),
        };
        let out = live::nav_outputs(&n, &frames).map_err(|source| RecordingError::Stamp {
            path: self.path.clone(),
            source,
        })?;
        let odom = cdr::encode_odometry(&out.odometry);
        self.put_cdr(ODOM, crate::ros::topics::ODOMETRY, r.t_ns, &odom)?;
        let pose =
            cdr::encode_pose_with_covariance_stamped(&out.odometry.stamp, &frames.map, &out.pose);
        self.put_cdr(
            POSE,
            crate::ros::msgdefs::POSE_WITH_COVARIANCE_STAMPED,
            r.t_ns,
            &pose,
        )
    }

    /// A scan of LIDAR `sensor`; invalid returns (no-returns, NaN, out of limits) written 0.
    pub fn scan(&mut self, sensor: u8, s: &Scan) -> Result<(), RecordingError> {
        let Some(frame) = self.lidar_frames.get(sensor as usize).cloned() else {
            return Ok(());
        };
        let ranges: Vec<f64> = s
            .ranges
            .iter()
            .map(|&r| {
                let r = r as f64;
                if r.is_finite() && r >= s.range_min && r < s.range_max {
                    r
                } else {
                    0.0
                }
            })
            .collect();
        let n = ranges.len().max(1) as f64;
        let msg = json!({
            "timestamp": time(s.t_ns), "frame_id": frame,
            "pose": pose(&Vec3::zeros(), &Quat::identity()),
            "start_angle": s.angle_min, "end_angle": s.angle_min + (n - 1.0) * s.angle_increment,
            "ranges": ranges,
            "intensities": s.intensities.clone().unwrap_or_default(),
        });
        self.put(
            &format!("/scan/{}", sensor_topic(&frame)),
            "foxglove.LaserScan",
            s.t_ns,
            &msg,
        )
    }

    /// A LIDAR step: its extracted lines (segments) and the map's predicted lines (to the
    /// LIDAR's range), each a `LINE_LIST` in the LIDAR frame that replaces the previous one.
    pub fn lidar_step(&mut self, st: &LidarStep) -> Result<(), RecordingError> {
        let ends: Vec<_> = st.lines.iter().map(|l| l.endpoints).collect();
        self.line_sets(st.sensor as usize, st.t_ns, &ends, &st.report.predictions)
    }

    /// A scan's lines as fusion published them (`run`: its `LidarReportMsg`), by LIDAR name:
    /// the same two line sets as [`Recording::lidar_step`]; a name the header lacks is skipped.
    pub fn lidar_lines(
        &mut self,
        sensor: &str,
        t_ns: TimeNs,
        ends: &[[[f64; 2]; 2]],
        predictions: &[(u32, f64, f64)],
    ) -> Result<(), RecordingError> {
        let frame = format!("lidar_{sensor}");
        match self.lidar_frames.iter().position(|f| *f == frame) {
            Some(k) => self.line_sets(k, t_ns, ends, predictions),
            None => Ok(()),
        }
    }

    fn line_sets(
        &mut self,
        k: usize,
        t_ns: TimeNs,
        ends: &[[[f64; 2]; 2]],
        predictions: &[(u32, f64, f64)],
    ) -> Result<(), RecordingError> {
        let (Some(frame), Some(&range)) =
            (self.lidar_frames.get(k).cloned(), self.range_max.get(k))
        else {
            return Ok(());
        };
        let extracted: Vec<Vec3> = ends
            .iter()
            .flat_map(|e| e.map(|[x, y]| Vec3::new(x, y, 0.0)))
            .collect();
        let predicted: Vec<Vec3> = predictions
            .iter()
            .flat_map(|&(_, phi, rho)| predicted_segment(phi, rho, range))
            .collect();
        let id = format!("lines {frame}");
        for (topic, pts, color) in [
            (EXTRACTED, extracted, [0.1, 0.9, 0.2, 1.0]),
            (PREDICTED, predicted, [1.0, 0.4, 0.1, 1.0]),
        ] {
            let e = entity(t_ns, &frame, &id, vec![line_primitive(2, &pts, color)]);
            let msg = json!({ "deletions": [], "entities": [e] });
            self.put(topic, "foxglove.SceneUpdate", t_ns, &msg)?;
        }
        Ok(())
    }

    /// Write the summary and index; the messages written by topic.
    pub fn finish(mut self) -> Result<Counts, RecordingError> {
        self.w.finish().map_err(|e| self.err(e))?;
        Ok(self.counts)
    }
}

fn sensor_topic(frame: &str) -> &str {
    frame.strip_prefix("lidar_").unwrap_or(frame)
}

/// The whole replay at once (log replays, which keep every step in memory).
pub fn write(
    path: &Path,
    h: &Header,
    records: &[crate::log::Record],
    out: &crate::replay::RunOutput,
) -> Result<Counts, RecordingError> {
    let t0 = records.first().map_or(0, |r| r.t_ns());
    let mut rec = Recording::create(path, h, t0)?;
    for r in records {
        if let crate::log::Record::Scan { sensor, scan } = r {
            rec.scan(*sensor, scan)?;
        }
    }
    for st in &out.lidar {
        rec.lidar_step(st)?;
    }
    for row in &out.rows {
        rec.row(row, h.datum.as_ref())?;
    }
    rec.finish()
}

fn time(t_ns: TimeNs) -> Value {
    let t = t_ns.max(0);
    json!({ "sec": t / 1_000_000_000, "nsec": t % 1_000_000_000 })
}

fn vec3(v: &Vec3) -> Value {
    json!({ "x": v.x, "y": v.y, "z": v.z })
}

fn quat(q: &Quat) -> Value {
    json!({ "x": q.i, "y": q.j, "z": q.k, "w": q.w })
}

fn pose(p: &Vec3, q: &Quat) -> Value {
    json!({ "position": vec3(p), "orientation": quat(q) })
}

fn quat_of_matrix(m: &crate::conventions::Mat3) -> Quat {
    Quat::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(*m))
}

fn frame_transform(t: TimeNs, parent: &str, child: &str, p: &Vec3, q: &Quat) -> Value {
    json!({
        "timestamp": time(t), "parent_frame_id": parent, "child_frame_id": child,
        "translation": vec3(p), "rotation": quat(q),
    })
}

/// The estimate in WGS84 with its position covariance in ENU (`KNOWN`, type 3).
fn location_fix(r: &Row, d: &Datum) -> Value {
    let g = d.to_geodetic(&r.p_g_i);
    let c_enu = rc::ned_cov_from_enu(&r.p_pos); // the swap is its own inverse
    let cov: Vec<f64> = (0..9).map(|k| c_enu[(k / 3, k % 3)]).collect();
    json!({
        "timestamp": time(r.t_ns), "frame_id": "imu",
        "latitude": g.lat_deg, "longitude": g.lon_deg, "altitude": g.h_m,
        "position_covariance": cov, "position_covariance_type": 3,
    })
}

fn line_primitive(kind: u8, pts: &[Vec3], rgba: [f64; 4]) -> Value {
    json!({
        "type": kind, "pose": pose(&Vec3::zeros(), &Quat::identity()),
        "thickness": 0.1, "scale_invariant": false,
        "points": pts.iter().map(vec3).collect::<Vec<_>>(),
        "color": { "r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3] },
        "colors": [], "indices": [],
    })
}

fn entity(t: TimeNs, frame: &str, id: &str, lines: Vec<Value>) -> Value {
    json!({
        "timestamp": time(t), "frame_id": frame, "id": id,
        "lifetime": { "sec": 0, "nsec": 0 }, "frame_locked": true, "metadata": [],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": lines,
        "triangles": [], "texts": [], "models": [],
    })
}

/// The line `x cos φ + y sin φ = ρ` of L within `range` of L's origin (none if out of reach).
fn predicted_segment(phi: f64, rho: f64, range: f64) -> Vec<Vec3> {
    let half = (range * range - rho * rho).max(0.0).sqrt();
    let (c, s) = (phi.cos(), phi.sin());
    if half == 0.0 {
        return Vec::new();
    }
    let foot = Vec3::new(rho * c, rho * s, 0.0);
    let along = Vec3::new(-s, c, 0.0) * half;
    vec![foot - along, foot + along]
}

/// The JSON schema of a Foxglove message as this writer fills it (`required`: every field).
pub fn schema_of(name: &str) -> Value {
    let (props, required) = match name {
        "foxglove.PoseInFrame" => (
            json!({ "timestamp": time_schema(), "frame_id": string(), "pose": pose_schema() }),
            vec!["timestamp", "frame_id", "pose"],
        ),
        "foxglove.FrameTransform" => (
            json!({
                "timestamp": time_schema(), "parent_frame_id": string(),
                "child_frame_id": string(), "translation": vec3_schema(),
                "rotation": quat_schema(),
            }),
            vec![
                "timestamp",
                "parent_frame_id",
                "child_frame_id",
                "translation",
                "rotation",
            ],
        ),
        "foxglove.LocationFix" => (
            json!({
                "timestamp": time_schema(), "frame_id": string(), "latitude": number(),
                "longitude": number(), "altitude": number(),
                "position_covariance": array_of(number()),
                "position_covariance_type": json!({ "type": "integer", "minimum": 0, "maximum": 3 }),
            }),
            vec![
                "timestamp",
                "frame_id",
                "latitude",
                "longitude",
                "altitude",
                "position_covariance",
                "position_covariance_type",
            ],
        ),
        "foxglove.LaserScan" => (
            json!({
                "timestamp": time_schema(), "frame_id": string(), "pose": pose_schema(),
                "start_angle": number(), "end_angle": number(),
                "ranges": array_of(number()), "intensities": array_of(number()),
            }),
            vec![
                "timestamp",
                "frame_id",
                "pose",
                "start_angle",
                "end_angle",
                "ranges",
                "intensities",
            ],
        ),
        _ => (
            json!({ "deletions": array_of(json!({ "type": "object" })),
                    "entities": array_of(entity_schema()) }),
            vec!["deletions", "entities"],
        ),
    };
    json!({ "title": name, "type": "object", "properties": props, "required": required })
}

fn string() -> Value {
    json!({ "type": "string" })
}
fn number() -> Value {
    json!({ "type": "number" })
}
fn array_of(items: Value) -> Value {
    json!({ "type": "array", "items": items })
}
fn object(props: Value, required: &[&str]) -> Value {
    json!({ "type": "object", "properties": props, "required": required })
}
fn time_schema() -> Value {
    let int = json!({ "type": "integer", "minimum": 0 });
    object(json!({ "sec": int, "nsec": int }), &["sec", "nsec"])
}
fn vec3_schema() -> Value {
    object(
        json!({ "x": number(), "y": number(), "z": number() }),
        &["x", "y", "z"],
    )
}
fn quat_schema() -> Value {
    let p = json!({ "x": number(), "y": number(), "z": number(), "w": number() });
    object(p, &["x", "y", "z", "w"])
}
fn pose_schema() -> Value {
    let p = json!({ "position": vec3_schema(), "orientation": quat_schema() });
    object(p, &["position", "orientation"])
}
fn line_schema() -> Value {
    let color = object(
        json!({ "r": number(), "g": number(), "b": number(), "a": number() }),
        &["r", "g", "b", "a"],
    );
    let p = json!({
        "type": { "type": "integer", "minimum": 0, "maximum": 2 }, "pose": pose_schema(),
        "thickness": number(), "scale_invariant": { "type": "boolean" },
        "points": array_of(vec3_schema()), "color": color,
        "colors": array_of(json!({ "type": "object" })),
        "indices": array_of(json!({ "type": "integer" })),
    });
    object(
        p,
        &[
            "type",
            "pose",
            "thickness",
            "scale_invariant",
            "points",
            "color",
        ],
    )
}
fn entity_schema() -> Value {
    let any = || array_of(json!({ "type": "object" }));
    let p = json!({
        "timestamp": time_schema(), "frame_id": string(), "id": string(),
        "lifetime": time_schema(), "frame_locked": { "type": "boolean" },
        "metadata": any(), "arrows": any(), "cubes": any(), "spheres": any(),
        "cylinders": any(), "lines": array_of(line_schema()), "triangles": any(),
        "texts": any(), "models": any(),
    });
    object(
        p,
        &[
            "timestamp",
            "frame_id",
            "id",
            "lifetime",
            "frame_locked",
            "lines",
        ],
    )
}
