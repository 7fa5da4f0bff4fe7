//! CDR (OMG XCDR1, as rosbag2 stores ROS 2 messages) decoding of the message types the import
//! reads. A payload starts with a 4-byte encapsulation header (`00 01` little-endian, `00 00`
//! big-endian, then two option bytes); primitives are aligned to their size relative to the end
//! of that header; strings and sequences carry a `u32` length (strings count their NUL).
//!
//! Hand-written rather than serde-based: the layouts are fixed and few, serde's derives stop at
//! 32-element arrays (ROS covariances have 36), and a reader of our own names the field that was
//! short or malformed in its error.

use crate::conventions::{Quat, TimeNs, Vec3, NS_PER_S};

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    #[error("payload shorter than its 4-byte encapsulation header")]
    NoHeader,
    #[error("unsupported CDR encapsulation {0:#06x} (expected CDR_LE 0x0001 or CDR_BE 0x0000)")]
    Encapsulation(u16),
    #[error("field '{field}': payload ends at byte {len}, {need} more bytes needed")]
    Short {
        field: &'static str,
        len: usize,
        need: usize,
    },
    #[error("field '{field}': string is not NUL-terminated UTF-8")]
    BadString { field: &'static str },
    #[error("field '{field}': sequence length {n} exceeds the payload")]
    BadLength { field: &'static str, n: u32 },
}

/// A cursor over one CDR payload.
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    big_endian: bool,
}

impl<'a> Reader<'a> {
    /// Check the encapsulation header and position after it.
    pub fn new(payload: &'a [u8]) -> Result<Reader<'a>, CdrError> {
        let head = payload.get(..4).ok_or(CdrError::NoHeader)?;
        let big_endian = match u16::from_be_bytes([head[0], head[1]]) {
            0x0001 => false,
            0x0000 => true,
            other => return Err(CdrError::Encapsulation(other)),
        };
        Ok(Reader {
            buf: &payload[4..],
            pos: 0,
            big_endian,
        })
    }

    fn take<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], CdrError> {
        let start = self.pos.div_ceil(N) * N;
        let bytes = self.buf.get(start..start + N).ok_or(CdrError::Short {
            field,
            len: self.buf.len(),
            need: (start + N).saturating_sub(self.buf.len()),
        })?;
        self.pos = start + N;
        let mut a = [0u8; N];
        a.copy_from_slice(bytes);
        if self.big_endian {
            a.reverse();
        }
        Ok(a)
    }

    pub fn u8(&mut self, f: &'static str) -> Result<u8, CdrError> {
        Ok(self.take::<1>(f)?[0])
    }
    pub fn i8(&mut self, f: &'static str) -> Result<i8, CdrError> {
        Ok(self.take::<1>(f)?[0] as i8)
    }
    pub fn u16(&mut self, f: &'static str) -> Result<u16, CdrError> {
        Ok(u16::from_le_bytes(self.take(f)?))
    }
    pub fn i32(&mut self, f: &'static str) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.take(f)?))
    }
    pub fn u32(&mut self, f: &'static str) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.take(f)?))
    }
    pub fn f32(&mut self, f: &'static str) -> Result<f32, CdrError> {
        Ok(f32::from_le_bytes(self.take(f)?))
    }
    pub fn f64(&mut self, f: &'static str) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.take(f)?))
    }

    pub fn string(&mut self, f: &'static str) -> Result<String, CdrError> {
        let n = self.u32(f)? as usize;
        let bytes = self
            .buf
            .get(self.pos..self.pos + n)
            .ok_or(CdrError::BadLength {
                field: f,
                n: n as u32,
            })?;
        self.pos += n;
        match bytes.split_last() {
            None => Ok(String::new()),
            Some((0, s)) => std::str::from_utf8(s)
                .map(str::to_owned)
                .map_err(|_| CdrError::BadString { field: f }),
            Some(_) => Err(CdrError::BadString { field: f }),
        }
    }

    /// A sequence length, refused when it could not fit in what is left (`elem` bytes each).
    fn seq_len(&mut self, f: &'static str, elem: usize) -> Result<usize, CdrError> {
        let n = self.u32(f)?;
        let left = self.buf.len().saturating_sub(self.pos);
        if (n as usize).saturating_mul(elem) > left {
            return Err(CdrError::BadLength { field: f, n });
        }
        Ok(n as usize)
    }

    pub fn f32_seq(&mut self, f: &'static str) -> Result<Vec<f32>, CdrError> {
        let n = self.seq_len(f, 4)?;
        (0..n).map(|_| self.f32(f)).collect()
    }

    pub fn f64_array<const N: usize>(&mut self, f: &'static str) -> Result<[f64; N], CdrError> {
        let mut a = [0.0; N];
        for v in a.iter_mut() {
            *v = self.f64(f)?;
        }
        Ok(a)
    }

    pub fn vec3(&mut self, f: &'static str) -> Result<Vec3, CdrError> {
        Ok(Vec3::new(self.f64(f)?, self.f64(f)?, self.f64(f)?))
    }

    /// `geometry_msgs/Quaternion` (x, y, z, w), normalized; a zero or non-finite one stays raw
    /// in [`RawQuat`] so that callers can refuse it.
    pub fn quat(&mut self, f: &'static str) -> Result<RawQuat, CdrError> {
        Ok(RawQuat([
            self.f64(f)?,
            self.f64(f)?,
            self.f64(f)?,
            self.f64(f)?,
        ]))
    }

    /// `std_msgs/Header`: stamp (sec, nanosec) and frame_id.
    pub fn header(&mut self) -> Result<Header, CdrError> {
        let sec = self.i32("header.stamp.sec")?;
        let nanosec = self.u32("header.stamp.nanosec")?;
        Ok(Header {
            stamp_ns: sec as TimeNs * NS_PER_S + nanosec as TimeNs,
            frame_id: self.string("header.frame_id")?,
        })
    }
}

/// A quaternion as sent, `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawQuat(pub [f64; 4]);

impl RawQuat {
    /// The unit quaternion, or `None` when the message's is not finite or far from unit length
    /// (ROS's "orientation unknown" is all zeros).
    pub fn unit(&self) -> Option<Quat> {
        let [x, y, z, w] = self.0;
        let q = nalgebra::Quaternion::new(w, x, y, z);
        let n = q.norm();
        (n.is_finite() && (n - 1.0).abs() < 1e-3).then(|| Quat::from_quaternion(q))
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Header {
    pub stamp_ns: TimeNs,
    pub frame_id: String,
}

/// `sensor_msgs/msg/Imu` (FLU in its frame).
#[derive(Debug, Clone, PartialEq)]
pub struct Imu {
    pub header: Header,
    pub orientation: RawQuat,
    pub angular_velocity: Vec3,
    pub linear_acceleration: Vec3,
}

pub fn imu(payload: &[u8]) -> Result<Imu, CdrError> {
    let mut r = Reader::new(payload)?;
    let header = r.header()?;
    let orientation = r.quat("orientation")?;
    r.f64_array::<9>("orientation_covariance")?;
    let angular_velocity = r.vec3("angular_velocity")?;
    r.f64_array::<9>("angular_velocity_covariance")?;
    let linear_acceleration = r.vec3("linear_acceleration")?;
    r.f64_array::<9>("linear_acceleration_covariance")?;
    Ok(Imu {
        header,
        orientation,
        angular_velocity,
        linear_acceleration,
    })
}

/// `sensor_msgs/msg/LaserScan`.
#[derive(Debug, Clone, PartialEq)]
pub struct LaserScan {
    pub header: Header,
    pub angle_min: f32,
    pub angle_max: f32,
    pub angle_increment: f32,
    /// Time between beams (s): beam k is measured at `stamp + k · time_increment`.
    pub time_increment: f32,
    pub scan_time: f32,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: Vec<f32>,
    pub intensities: Vec<f32>,
}

pub fn laser_scan(payload: &[u8]) -> Result<LaserScan, CdrError> {
    let mut r = Reader::new(payload)?;
    Ok(LaserScan {
        header: r.header()?,
        angle_min: r.f32("angle_min")?,
        angle_max: r.f32("angle_max")?,
        angle_increment: r.f32("angle_increment")?,
        time_increment: r.f32("time_increment")?,
        scan_time: r.f32("scan_time")?,
        range_min: r.f32("range_min")?,
        range_max: r.f32("range_max")?,
        ranges: r.f32_seq("ranges")?,
        intensities: r.f32_seq("intensities")?,
    })
}

/// `sensor_msgs/msg/NavSatFix` (WGS84, ellipsoidal altitude; covariance in ENU).
#[derive(Debug, Clone, PartialEq)]
pub struct NavSatFix {
    pub header: Header,
    /// `NavSatStatus.status`: −1 no fix, 0 fix, 1 SBAS, 2 GBAS.
    pub status: i8,
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
    /// Row-major ENU covariance (m²).
    pub position_covariance: [f64; 9],
    /// 0 unknown, 1 approximated, 2 diagonal known, 3 known.
    pub position_covariance_type: u8,
}

pub fn nav_sat_fix(payload: &[u8]) -> Result<NavSatFix, CdrError> {
    let mut r = Reader::new(payload)?;
    let header = r.header()?;
    let status = r.i8("status.status")?;
    r.u16("status.service")?;
    Ok(NavSatFix {
        header,
        status,
        latitude: r.f64("latitude")?,
        longitude: r.f64("longitude")?,
        altitude: r.f64("altitude")?,
        position_covariance: r.f64_array("position_covariance")?,
        position_covariance_type: r.u8("position_covariance_type")?,
    })
}

/// `nav_msgs/msg/Odometry`: pose of `child_frame_id` in `header.frame_id`; the twist is
/// resolved in `child_frame_id` (REP-105).
#[derive(Debug, Clone, PartialEq)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub position: Vec3,
    pub orientation: RawQuat,
    pub linear: Vec3,
    pub angular: Vec3,
}

pub fn odometry(payload: &[u8]) -> Result<Odometry, CdrError> {
    let mut r = Reader::new(payload)?;
    let header = r.header()?;
    let child_frame_id = r.string("child_frame_id")?;
    let position = r.vec3("pose.pose.position")?;
    let orientation = r.quat("pose.pose.orientation")?;
    r.f64_array::<36>("pose.covariance")?;
    let linear = r.vec3("twist.twist.linear")?;
    let angular = r.vec3("twist.twist.angular")?;
    r.f64_array::<36>("twist.covariance")?;
    Ok(Odometry {
        header,
        child_frame_id,
        position,
        orientation,
        linear,
        angular,
    })
}

/// `geometry_msgs/msg/TwistWithCovarianceStamped` (wheel odometry's velocity).
#[derive(Debug, Clone, PartialEq)]
pub struct TwistStamped {
    pub header: Header,
    pub linear: Vec3,
    pub angular: Vec3,
    pub covariance: [f64; 36],
}

pub fn twist_with_covariance_stamped(payload: &[u8]) -> Result<TwistStamped, CdrError> {
    let mut r = Reader::new(payload)?;
    Ok(TwistStamped {
        header: r.header()?,
        linear: r.vec3("twist.twist.linear")?,
        angular: r.vec3("twist.twist.angular")?,
        covariance: r.f64_array("twist.covariance")?,
    })
}

/// One `geometry_msgs/TransformStamped`: `child` in `parent` (`p_parent = q · p_child + t`).
#[derive(Debug, Clone, PartialEq)]
pub struct Transform {
    pub parent: String,
    pub child: String,
    pub translation: Vec3,
    pub rotation: RawQuat,
}

/// `tf2_msgs/msg/TFMessage`.
pub fn tf_message(payload: &[u8]) -> Result<Vec<Transform>, CdrError> {
    let mut r = Reader::new(payload)?;
    // each TransformStamped is at least 4+4+4+4+7·8 bytes
    let n = r.seq_len("transforms", 72)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let header = r.header()?;
        let child = r.string("transforms.child_frame_id")?;
        let translation = r.vec3("transforms.transform.translation")?;
        let rotation = r.quat("transforms.transform.rotation")?;
        out.push(Transform {
            parent: header.frame_id,
            child,
            translation,
            rotation,
        });
    }
    Ok(out)
}

/// A CDR_LE (XCDR1) payload being written: the encapsulation header `00 01 00 00`, then each
/// primitive aligned to its size relative to the end of that header, as [`Reader`] reads it
/// (and as rosbags and rmw_zenoh's Fast-CDR write it).
pub struct Writer {
    buf: Vec<u8>,
}

impl Default for Writer {
    fn default() -> Self {
        Self::new()
    }
}

impl Writer {
    pub fn new() -> Writer {
        Writer {
            buf: vec![0, 1, 0, 0],
        }
    }

    fn put<const N: usize>(&mut self, bytes: [u8; N]) {
        let pos = self.buf.len() - 4;
        let pad = pos.div_ceil(N) * N - pos;
        self.buf.extend(std::iter::repeat_n(0u8, pad));
        self.buf.extend(bytes);
    }

    pub fn u8(&mut self, v: u8) {
        self.put([v]);
    }
    pub fn i8(&mut self, v: i8) {
        self.put(v.to_le_bytes());
    }
    pub fn i32(&mut self, v: i32) {
        self.put(v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.put(v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.put(v.to_le_bytes());
    }

    /// A string: its `u32` length counting the NUL, the bytes, the NUL.
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend(s.as_bytes());
        self.buf.push(0);
    }

    pub fn f64s(&mut self, v: &[f64]) {
        for x in v {
            self.f64(*x);
        }
    }

    pub fn vec3(&mut self, v: &Vec3) {
        self.f64s(v.as_slice());
    }

    /// `geometry_msgs/Quaternion` (x, y, z, w).
    pub fn quat(&mut self, q: &RawQuat) {
        self.f64s(&q.0);
    }

    pub fn header(&mut self, h: &Stamp, frame_id: &str) {
        self.i32(h.sec);
        self.u32(h.nanosec);
        self.string(frame_id);
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// `builtin_interfaces/Time`: whole seconds (floor) and the nanoseconds after them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stamp {
    pub sec: i32,
    pub nanosec: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("time {0} ns is outside builtin_interfaces/Time (i32 seconds)")]
pub struct StampRange(pub TimeNs);

impl Stamp {
    pub fn of(t_ns: TimeNs) -> Result<Stamp, StampRange> {
        let sec = i32::try_from(t_ns.div_euclid(NS_PER_S)).map_err(|_| StampRange(t_ns))?;
        Ok(Stamp {
            sec,
            nanosec: t_ns.rem_euclid(NS_PER_S) as u32,
        })
    }
}

/// `geometry_msgs/PoseWithCovariance`: position, orientation, and the 6 × 6 row-major
/// covariance of (x, y, z, rotation about x, y, z).
#[derive(Debug, Clone, PartialEq)]
pub struct PoseWithCovariance {
    pub position: Vec3,
    pub orientation: RawQuat,
    pub covariance: [f64; 36],
}

impl PoseWithCovariance {
    fn write(&self, w: &mut Writer) {
        w.vec3(&self.position);
        w.quat(&self.orientation);
        w.f64s(&self.covariance);
    }
}

/// `geometry_msgs/TwistWithCovariance`: linear, angular, 6 × 6 covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct TwistWithCovariance {
    pub linear: Vec3,
    pub angular: Vec3,
    pub covariance: [f64; 36],
}

/// `nav_msgs/msg/Odometry` to write.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryOut {
    pub stamp: Stamp,
    pub frame_id: String,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

pub fn encode_odometry(o: &OdometryOut) -> Vec<u8> {
    let mut w = Writer::new();
    w.header(&o.stamp, &o.frame_id);
    w.string(&o.child_frame_id);
    o.pose.write(&mut w);
    w.vec3(&o.twist.linear);
    w.vec3(&o.twist.angular);
    w.f64s(&o.twist.covariance);
    w.finish()
}

/// `geometry_msgs/msg/PoseWithCovarianceStamped`.
pub fn encode_pose_with_covariance_stamped(
    stamp: &Stamp,
    frame_id: &str,
    pose: &PoseWithCovariance,
) -> Vec<u8> {
    let mut w = Writer::new();
    w.header(stamp, frame_id);
    pose.write(&mut w);
    w.finish()
}

/// One `geometry_msgs/TransformStamped` to write: `child` in `parent`.
#[derive(Debug, Clone, PartialEq)]
pub struct TransformOut {
    pub stamp: Stamp,
    pub parent: String,
    pub child: String,
    pub translation: Vec3,
    pub rotation: RawQuat,
}

/// `tf2_msgs/msg/TFMessage`.
pub fn encode_tf_message(ts: &[TransformOut]) -> Vec<u8> {
    let mut w = Writer::new();
    w.u32(ts.len() as u32);
    for t in ts {
        w.header(&t.stamp, &t.parent);
        w.string(&t.child);
        w.vec3(&t.translation);
        w.quat(&t.rotation);
    }
    w.finish()
}

/// `diagnostic_msgs/DiagnosticStatus`: level (0 OK, 1 WARN, 2 ERROR, 3 STALE), name, message,
/// hardware id, key/value pairs.
#[derive(Debug, Clone, PartialEq)]
pub struct DiagnosticStatus {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<(String, String)>,
}

/// `diagnostic_msgs/msg/DiagnosticArray`.
pub fn encode_diagnostic_array(stamp: &Stamp, frame_id: &str, st: &[DiagnosticStatus]) -> Vec<u8> {
    let mut w = Writer::new();
    w.header(stamp, frame_id);
    w.u32(st.len() as u32);
    for s in st {
        w.u8(s.level);
        w.string(&s.name);
        w.string(&s.message);
        w.string(&s.hardware_id);
        w.u32(s.values.len() as u32);
        for (k, v) in &s.values {
            w.string(k);
            w.string(v);
        }
    }
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligns_after_the_encapsulation_header_and_names_short_fields() {
        // header: sec=1, nanosec=2, frame "ab" (len 3 incl. NUL), then f64 aligned to 8.
        let mut p = vec![0, 1, 0, 0];
        p.extend(1i32.to_le_bytes());
        p.extend(2u32.to_le_bytes());
        p.extend(3u32.to_le_bytes());
        p.extend(b"ab\0");
        p.push(0xEE); // padding to offset 16
        p.extend(0.5f64.to_le_bytes());
        let mut r = Reader::new(&p).unwrap();
        let h = r.header().unwrap();
        assert_eq!(h.stamp_ns, NS_PER_S + 2);
        assert_eq!(h.frame_id, "ab");
        assert_eq!(r.f64("x").unwrap(), 0.5);
        assert!(matches!(
            r.f64("next"),
            Err(CdrError::Short { field: "next", .. })
        ));
        assert!(matches!(
            Reader::new(&[0, 7, 0, 0]),
            Err(CdrError::Encapsulation(7))
        ));
        assert!(matches!(imu(&p), Err(CdrError::Short { .. })));
        // a huge sequence length is refused, not allocated
        let mut q = vec![0, 1, 0, 0];
        q.extend(u32::MAX.to_le_bytes());
        assert!(matches!(
            tf_message(&q),
            Err(CdrError::BadLength { n: u32::MAX, .. })
        ));
    }

    #[test]
    fn written_messages_read_back() {
        let stamp = Stamp::of(-1).unwrap();
        assert_eq!(
            stamp,
            Stamp {
                sec: -1,
                nanosec: 999_999_999
            }
        );
        assert!(Stamp::of(i64::MAX).is_err());
        let stamp = Stamp::of(1_700_000_000_250_000_001).unwrap();
        let mut cov = [0.0; 36];
        cov[0] = 4.0;
        cov[35] = 9.0;
        let o = OdometryOut {
            stamp,
            frame_id: "map".into(),
            child_frame_id: "base_link".into(),
            pose: PoseWithCovariance {
                position: Vec3::new(1.0, -2.0, 3.5),
                orientation: RawQuat([0.0, 0.0, 0.6, 0.8]),
                covariance: cov,
            },
            twist: TwistWithCovariance {
                linear: Vec3::new(5.0, 0.25, -0.5),
                angular: Vec3::zeros(),
                covariance: cov,
            },
        };
        let back = odometry(&encode_odometry(&o)).unwrap();
        assert_eq!(back.header.stamp_ns, 1_700_000_000_250_000_001);
        assert_eq!(back.header.frame_id, "map");
        assert_eq!(back.child_frame_id, "base_link");
        assert_eq!(back.position, o.pose.position);
        assert_eq!(back.orientation, o.pose.orientation);
        assert_eq!(back.linear, o.twist.linear);
        let t = TransformOut {
            stamp,
            parent: "map".into(),
            child: "imu".into(),
            translation: Vec3::new(1.0, 2.0, 3.0),
            rotation: RawQuat([0.0, 0.0, 0.0, 1.0]),
        };
        let back = tf_message(&encode_tf_message(&[t.clone(), t])).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(
            (back[1].parent.as_str(), back[1].child.as_str()),
            ("map", "imu")
        );
        assert_eq!(back[1].translation, Vec3::new(1.0, 2.0, 3.0));
    }
}
