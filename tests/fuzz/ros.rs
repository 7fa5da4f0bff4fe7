//! ROS bag input (`ros::cdr`, `ros::bag`, `ros::import`): every CDR decoder from arbitrary
//! bytes; MCAP files, their `metadata.yaml`, and sqlite3 `.db3` files mutated from small valid
//! bags. The bags are written here with the `mcap` crate's writer and SQLite (the rosbag2
//! schema), from the simulator's drive encoded as CDR by [`Cdr`].

use super::engine::Target;
use super::seeds;
use lidar_ins::log::Record;
use lidar_ins::ros::bag::Bag;
use lidar_ins::ros::cdr;
use lidar_ins::ros::import::Importer;
use lidar_ins::ros::topics::RosConfig;
use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::Path;

// ---- a CDR writer for the seeds ----

/// XCDR1 little- or big-endian; alignment counts from the end of the 4-byte header.
pub struct Cdr {
    buf: Vec<u8>,
    be: bool,
}

impl Cdr {
    pub fn new(be: bool) -> Cdr {
        Cdr {
            buf: vec![0, if be { 0 } else { 1 }, 0, 0],
            be,
        }
    }
    fn raw<const N: usize>(&mut self, mut b: [u8; N]) -> &mut Self {
        while !(self.buf.len() - 4).is_multiple_of(N) {
            self.buf.push(0);
        }
        if self.be {
            b.reverse();
        }
        self.buf.extend(b);
        self
    }
    fn u8(&mut self, v: u8) -> &mut Self {
        self.raw(v.to_le_bytes())
    }
    fn u16(&mut self, v: u16) -> &mut Self {
        self.raw(v.to_le_bytes())
    }
    fn i32(&mut self, v: i32) -> &mut Self {
        self.raw(v.to_le_bytes())
    }
    fn u32(&mut self, v: u32) -> &mut Self {
        self.raw(v.to_le_bytes())
    }
    fn f32(&mut self, v: f32) -> &mut Self {
        self.raw(v.to_le_bytes())
    }
    fn f64(&mut self, v: f64) -> &mut Self {
        self.raw(v.to_le_bytes())
    }
    fn f64s(&mut self, v: &[f64]) -> &mut Self {
        v.iter().for_each(|x| {
            self.f64(*x);
        });
        self
    }
    fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32 + 1);
        self.buf.extend(s.as_bytes());
        self.buf.push(0);
        self
    }
    fn header(&mut self, t_ns: i64, frame: &str) -> &mut Self {
        self.i32((t_ns / 1_000_000_000) as i32)
            .u32((t_ns % 1_000_000_000) as u32)
            .string(frame)
    }
    fn done(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.buf)
    }
}

/// ROS stamps are epoch times.
const EPOCH_NS: i64 = 1_700_000_000_000_000_000;

/// The drive's records as `(topic, stamp, CDR)` (ROS's FLU/ENU ignored: any valid message).
pub fn messages(be: bool) -> Vec<(&'static str, i64, Vec<u8>)> {
    let mut out = Vec::new();
    let tf = Cdr::new(be)
        .u32(1)
        .header(EPOCH_NS, "base_link")
        .string("laser")
        .f64s(&[0.5, 0.0, 1.2, 0.0, 0.0, 0.0, 1.0])
        .done();
    out.push(("/tf_static", EPOCH_NS, tf));
    for r in &seeds::small_drive().1 {
        match r {
            Record::Imu(s) => {
                let t = EPOCH_NS + s.t_ns;
                let m = Cdr::new(be)
                    .header(t, "base_link")
                    .f64s(&[0.0, 0.0, 0.0, 1.0])
                    .f64s(&[0.0; 9])
                    .f64s(s.gyro.as_slice())
                    .f64s(&[0.0; 9])
                    .f64s(s.accel.as_slice())
                    .f64s(&[0.0; 9])
                    .done();
                out.push(("/imu", t, m));
            }
            Record::Scan { scan, .. } => {
                let t = EPOCH_NS + scan.t_ns;
                let mut c = Cdr::new(be);
                c.header(t, "laser");
                let last = scan.angle_min + (scan.ranges.len() - 1) as f64 * scan.angle_increment;
                for v in [scan.angle_min, last, scan.angle_increment, 0.0, 0.1] {
                    c.f32(v as f32);
                }
                c.f32(scan.range_min as f32).f32(scan.range_max as f32);
                c.u32(scan.ranges.len() as u32);
                scan.ranges.iter().for_each(|r| {
                    c.f32(*r);
                });
                c.u32(0);
                out.push(("/scan", t, c.done()));
            }
            Record::Gnss(g) => {
                let t = EPOCH_NS + g.t_ns;
                let m = Cdr::new(be)
                    .header(t, "base_link")
                    .u8(0)
                    .u16(1)
                    .f64s(&[37.4275 + g.p_g_ant[0] * 1e-5, -122.1697, 30.0])
                    .f64s(&[4.0, 0.0, 0.0, 0.0, 4.0, 0.0, 0.0, 0.0, 9.0])
                    .u8(2)
                    .done();
                out.push(("/fix", t, m));
            }
            Record::Truth(tr) => {
                let t = EPOCH_NS + tr.t_ns;
                let m = Cdr::new(be)
                    .header(t, "map")
                    .string("base_link")
                    .f64s(tr.p_g_i.as_slice())
                    .f64s(&[0.0, 0.0, 0.0, 1.0])
                    .f64s(&[0.0; 36])
                    .f64s(tr.v_g_i.as_slice())
                    .f64s(&[0.0; 3])
                    .f64s(&[0.0; 36])
                    .done();
                out.push(("/odom", t, m));
                let w = Cdr::new(be)
                    .header(t, "base_link")
                    .f64s(&[tr.v_g_i.norm(), 0.0, 0.0, 0.0, 0.0, 0.0])
                    .f64s(&[0.0; 36])
                    .done();
                out.push(("/wheel", t, w));
            }
            _ => {}
        }
    }
    out
}

const TOPICS: [(&str, &str); 6] = [
    ("/tf_static", "tf2_msgs/msg/TFMessage"),
    ("/imu", "sensor_msgs/msg/Imu"),
    ("/scan", "sensor_msgs/msg/LaserScan"),
    ("/fix", "sensor_msgs/msg/NavSatFix"),
    ("/odom", "nav_msgs/msg/Odometry"),
    ("/wheel", "geometry_msgs/msg/TwistWithCovarianceStamped"),
];

// ---- CDR ----

pub fn cdr_target() -> Target {
    let seeds = [false, true]
        .into_iter()
        .flat_map(messages)
        .map(|(_, _, m)| m)
        .collect();
    Target {
        name: "cdr",
        seeds,
        max_len: 1 << 14,
        alloc_bound: |n| (1 << 16) + 8 * n,
    }
}

pub fn cdr_check(data: &[u8]) {
    if let Ok(m) = cdr::imu(data) {
        super::engine::reached();
        let _ = m.orientation.unit();
    }
    if let Ok(m) = cdr::laser_scan(data) {
        super::engine::reached();
        assert!(4 * (m.ranges.len() + m.intensities.len()) <= data.len());
    }
    let _ = cdr::nav_sat_fix(data);
    if let Ok(m) = cdr::odometry(data) {
        let _ = m.orientation.unit();
    }
    let _ = cdr::twist_with_covariance_stamped(data);
    if let Ok(ts) = cdr::tf_message(data) {
        super::engine::reached();
        assert!(72 * ts.len() <= data.len());
        let mut frames = lidar_ins::ros::frames::Frames::default();
        for t in &ts {
            let _ = t.rotation.unit();
            let _ = frames.add(t);
        }
        let _ = frames.resolve("base_link", "laser");
    }
}

// ---- bags ----

pub fn metadata_yaml(storage: &str, file: &str) -> String {
    let topics: String = TOPICS
        .iter()
        .map(|(name, ty)| {
            format!(
                "    - topic_metadata:\n        name: {name}\n        type: {ty}\n        \
                 serialization_format: cdr\n      message_count: 1\n"
            )
        })
        .collect();
    format!(
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: {storage}\n  \
         relative_file_paths:\n    - {file}\n  duration:\n    nanoseconds: 1000000000\n  \
         starting_time:\n    nanoseconds_since_epoch: {EPOCH_NS}\n  message_count: 20\n  \
         topics_with_message_count:\n{topics}  compression_format: \"\"\n  compression_mode: \"\"\n"
    )
}

pub fn mcap_bytes(compression: Option<mcap::Compression>, chunked: bool) -> Vec<u8> {
    let mut w = mcap::WriteOptions::new()
        .compression(compression)
        .use_chunks(chunked)
        .chunk_size(Some(1024))
        .create(std::io::Cursor::new(Vec::new()))
        .unwrap();
    let mut ids = BTreeMap::new();
    for (topic, ty) in TOPICS {
        let schema = w.add_schema(ty, "ros2msg", b"").unwrap();
        let ch = w
            .add_channel(schema, topic, "cdr", &BTreeMap::new())
            .unwrap();
        ids.insert(topic, ch);
    }
    for (seq, (topic, t, data)) in messages(false).into_iter().enumerate() {
        let h = mcap::records::MessageHeader {
            channel_id: ids[topic],
            sequence: seq as u32,
            log_time: t as u64,
            publish_time: t as u64,
        };
        w.write_to_known_channel(&h, &data).unwrap();
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

pub fn db3_bytes(be: bool) -> Vec<u8> {
    let dir = seeds::scratch("db3-seed");
    let path = dir.path().join("seed.db3");
    let db = rusqlite::Connection::open(&path).unwrap();
    db.execute_batch(
        "PRAGMA page_size = 512;
         CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
           serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
         CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,
           timestamp INTEGER NOT NULL, data BLOB NOT NULL);",
    )
    .unwrap();
    for (i, (name, ty)) in TOPICS.iter().enumerate() {
        db.execute(
            "INSERT INTO topics VALUES (?1, ?2, ?3, 'cdr', '')",
            rusqlite::params![i as i64 + 1, name, ty],
        )
        .unwrap();
    }
    for (topic, t, data) in messages(be) {
        let id = TOPICS.iter().position(|(n, _)| *n == topic).unwrap() as i64 + 1;
        db.execute(
            "INSERT INTO messages(topic_id, timestamp, data) VALUES (?1, ?2, ?3)",
            rusqlite::params![id, t, data],
        )
        .unwrap();
    }
    drop(db);
    std::fs::read(&path).unwrap()
}

/// The import's configuration: the datum of the seed fixes and an explicit initial state.
fn ros_config() -> RosConfig {
    toml::from_str(
        "[datum]\nlat_deg = 37.4275\nlon_deg = -122.1697\nh_m = 30.0\n\
         [init]\np_g_i = [0.0, 0.0, 0.0]\nv_g_i = [0.0, 0.0, 0.0]\nq_g_i = [0.0, 0.0, 0.0, 1.0]\n",
    )
    .unwrap()
}

/// Read the bag, then (mode bit 1) import it: nothing panics; counts add up.
fn read_bag(dir: &Path, import: bool) {
    let Ok(bag) = Bag::open(dir) else { return };
    let mut seen = 0u64;
    if let Ok(counts) = bag.for_each(|_, _, _| {
        seen += 1;
        ControlFlow::Continue(())
    }) {
        assert_eq!(counts.messages, seen);
        if seen > 0 {
            super::engine::reached();
        }
    }
    if import {
        if let Ok((im, _header)) = Importer::open(dir, ros_config()) {
            let _ = im.stream(&mut |_| {}, &mut |_| {});
        }
    }
}

pub fn mcap_target() -> Target {
    let mut seeds = Vec::new();
    for (mode, c, chunked) in [
        (0u8, Some(mcap::Compression::Zstd), true),
        (0, Some(mcap::Compression::Lz4), true),
        (0, None, true),
        (0, None, false),
        (0, Some(mcap::Compression::Zstd), true),
        (2, Some(mcap::Compression::Zstd), true),
    ] {
        seeds.push([vec![mode], mcap_bytes(c, chunked)].concat());
    }
    seeds.push([vec![1u8], metadata_yaml("mcap", "bag.mcap").into_bytes()].concat());
    Target {
        name: "ros_mcap",
        seeds,
        max_len: 1 << 16,
        // a record is read whole, up to the reader's limit; decompression and import add a few MB
        alloc_bound: |n| (16 << 20) + 64 * n,
    }
}

/// A bag folder for the MCAP target: the valid seed file and metadata, one replaced per input.
pub struct McapDir {
    pub dir: tempfile::TempDir,
    mcap: Vec<u8>,
    yaml: String,
}

impl McapDir {
    pub fn new() -> McapDir {
        McapDir {
            dir: seeds::scratch("mcap"),
            mcap: mcap_bytes(Some(mcap::Compression::Zstd), true),
            yaml: metadata_yaml("mcap", "bag.mcap"),
        }
    }

    /// Mode bit 0: the bytes are `metadata.yaml` (else the `.mcap` file); bit 1: import too.
    pub fn check(&self, data: &[u8]) {
        let (mode, rest) = data.split_first().unwrap_or((&0, &[]));
        let d = self.dir.path();
        let (yaml, file) = if mode & 1 == 1 {
            (rest, &self.mcap[..])
        } else {
            (self.yaml.as_bytes(), rest)
        };
        std::fs::write(d.join("metadata.yaml"), yaml).unwrap();
        std::fs::write(d.join("bag.mcap"), file).unwrap();
        read_bag(d, mode & 2 == 2);
    }
}

pub fn db3_target() -> Target {
    Target {
        name: "ros_db3",
        seeds: vec![
            [vec![0u8], db3_bytes(false)].concat(),
            [vec![0u8], db3_bytes(true)].concat(),
            [vec![0u8], db3_bytes(false)].concat(),
            [vec![0u8], db3_bytes(true)].concat(),
            [vec![2u8], db3_bytes(false)].concat(),
        ],
        max_len: 1 << 16,
        alloc_bound: |n| (16 << 20) + 64 * n,
    }
}

pub fn db3_check(dir: &Path, data: &[u8]) {
    let (mode, rest) = data.split_first().unwrap_or((&0, &[]));
    let yaml = dir.join("metadata.yaml");
    if !yaml.exists() {
        std::fs::write(&yaml, metadata_yaml("sqlite3", "bag.db3")).unwrap();
    }
    std::fs::write(dir.join("bag.db3"), rest).unwrap();
    read_bag(dir, mode & 2 == 2);
}
