//! rosbag2 bags written by an independent implementation (Python's `rosbags`, with its own
//! FRD/NED → FLU/ENU conversion and pymap3d's geodesy, `tests/python/write_rosbag.py`) from a
//! simulated drive: importing them gives the drive's records, and replaying them gives the
//! drive's trajectory, wheel speed included (`nav_msgs/Odometry` in the MCAP bag,
//! `TwistWithCovarianceStamped` in the sqlite3 one), for both storages. Bad input is counted,
//! never fatal.

mod common;

use lidar_ins::conventions::{TimeNs, Vec3, NS_PER_S};
use lidar_ins::log::{Header, Record};
use lidar_ins::replay::{Aiding, Row};
use lidar_ins::ros::import::{Drop, InitSource};
use lidar_ins::ros::replay::{replay_with, ReplayOpts};
use lidar_ins::ros::topics::{InitConfig, Role, RosConfig, TopicConfig};
use lidar_ins::ros::ImportError;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// ROS stamps are epoch times: the bag's clock starts here.
const STAMP_OFFSET_S: i64 = 1_700_000_000;
const DATUM: [f64; 3] = [37.4275, -122.1697, 30.0];
const ROW_EVERY_NS: TimeNs = 100_000_000;

/// A drive as a ROS driver would record it: scan angles and limits are `float32` in a
/// LaserScan, so the drive's own log carries them rounded to `f32` too.
fn drive(duration_s: f64) -> (Header, Vec<Record>) {
    let mut sc = lidar_ins::sim::scenario::Scenario::load("urban-canyon").unwrap();
    sc.duration_s = Some(duration_s);
    let (h, mut recs) =
        lidar_ins::sim::sensors::simulate(&sc, 3, lidar_ins::sim::sensors::ScanPolicy::All, 10.0)
            .unwrap();
    let f32_of = |x: f64| x as f32 as f64;
    for r in &mut recs {
        if let Record::Scan { scan, .. } = r {
            scan.angle_min = f32_of(scan.angle_min);
            scan.angle_increment = f32_of(scan.angle_increment);
            scan.range_min = f32_of(scan.range_min);
            scan.range_max = f32_of(scan.range_max);
        }
    }
    (h, recs)
}

fn write_native(dir: &Path, h: &Header, recs: &[Record]) -> PathBuf {
    let log = dir.join("drive.jsonl");
    lidar_ins::log::write_log(&log, h, recs).unwrap();
    log
}

fn write_bag(log: &Path, out: &Path, storage: &str, extra: &[&str]) {
    let mut args: Vec<std::ffi::OsString> = vec![log.into(), out.into()];
    args.extend(["--storage", storage, "--stamp-offset-s"].map(Into::into));
    args.push(STAMP_OFFSET_S.to_string().into());
    args.push("--datum".into());
    args.extend(DATUM.map(|x| x.to_string().into()));
    args.extend(extra.iter().map(Into::into));
    run_script("write_rosbag.py", &args);
}

/// A script of `tests/python/` in the test venv; its stdout.
fn run_script(name: &str, args: &[std::ffi::OsString]) -> Vec<u8> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/python")
        .join(name);
    let out = Command::new(common::python())
        .arg(script)
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{name} failed (missing packages? run tests/run): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

/// The import configuration for the drive: its map, datum, filter, initial estimate and lidars.
fn config(dir: &Path, h: &Header) -> RosConfig {
    let map = dir.join("map.json");
    lidar_ins::map::store::MapStore::create(&map, h.map.clone()).unwrap();
    let s = h
        .init_state
        .as_ref()
        .expect("the simulated drive starts from a given state");
    let q = s.q_g_i.quaternion();
    let mut topic: Vec<TopicConfig> = h
        .lidars
        .iter()
        .map(|l| TopicConfig {
            name: Some(l.name.clone()),
            aiding_rate_hz: l.aiding_rate_hz,
            extractor: Some(l.extractor.clone()),
            ..TopicConfig::default_for(&format!("/scan/{}", l.name), Role::Lidar)
        })
        .collect();
    topic.push(TopicConfig::default_for("/ground_truth", Role::Truth));
    topic.push(TopicConfig::default_for("/wheel/odom", Role::WheelOdometry));
    RosConfig {
        base_frame: "base_link".into(),
        map: Some(map),
        datum: Some(lidar_ins::geo::Geodetic::new(DATUM[0], DATUM[1], DATUM[2]).unwrap()),
        reorder_window_s: 0.5,
        type_defaults: true,
        filter: h.filter.clone(),
        init: InitConfig {
            p_g_i: Some(s.p_g_i.into()),
            v_g_i: Some(s.v_g_i.into()),
            q_g_i: Some([q.i, q.j, q.k, q.w]),
            b_a: s.b_a.into(),
            b_g: s.b_g.into(),
            sigma: h.init_sigma,
        },
        topic,
    }
}

fn opts() -> ReplayOpts {
    ReplayOpts {
        aiding: Aiding::GnssLidar,
        row_every_ns: ROW_EVERY_NS,
        keep_lidar_steps: true,
    }
}

fn shifted(rows: &[Row]) -> Vec<Row> {
    rows.iter()
        .map(|r| Row {
            t_ns: r.t_ns - STAMP_OFFSET_S * NS_PER_S,
            ..*r
        })
        .collect()
}

fn assert_same_rows(bag: &[Row], native: &[Row], what: &str) {
    assert_eq!(bag.len(), native.len(), "{what}: row count");
    let mut worst = 0.0f64;
    for (a, b) in bag.iter().zip(native) {
        assert_eq!(a.t_ns, b.t_ns, "{what}");
        worst = worst.max((a.p_g_i - b.p_g_i).norm());
        assert!(a.q_g_i.angle_to(&b.q_g_i) < 1e-8, "{what} at {}", a.t_ns);
    }
    println!(
        "{what}: {} rows, worst position difference {worst:.3e} m",
        bag.len()
    );
    assert!(worst < 1e-6, "{what}: position differs by {worst} m");
}

/// The imported records are the drive's: IMU and scans exactly, GNSS through WGS84 to 1e-6 m,
/// truth (pose via ENU/FLU) to 1e-9, wheel speed (rotated out of the yawed rear-axle frame)
/// to 1e-12 m/s.
fn assert_same_records(bag: &[Record], native: &[Record]) {
    let off = STAMP_OFFSET_S * NS_PER_S;
    assert_eq!(bag.len(), native.len(), "record count");
    for (a, b) in bag.iter().zip(native) {
        match (a, b) {
            (Record::Imu(x), Record::Imu(y)) => {
                assert_eq!(x.t_ns - off, y.t_ns);
                assert_eq!((x.gyro, x.accel), (y.gyro, y.accel), "IMU at {}", y.t_ns);
            }
            (Record::Scan { sensor: s, scan: x }, Record::Scan { sensor: t, scan: y }) => {
                assert_eq!(s, t);
                assert_eq!(x.t_ns - off, y.t_ns);
                // returns exactly; a no-return stays one (the driver wrote NaN or +inf for it)
                let is_return =
                    |r: f32| r > 0.0 && (r as f64) >= y.range_min && (r as f64) < y.range_max;
                let bad = x.ranges.iter().zip(&y.ranges).position(|(&a, &b)| {
                    if is_return(b) {
                        a != b
                    } else {
                        is_return(a)
                    }
                });
                assert_eq!(
                    bad.map(|k| (k, x.ranges[k], y.ranges[k])),
                    None,
                    "scan at {}",
                    y.t_ns
                );
                assert_eq!(
                    (x.angle_min, x.angle_increment),
                    (y.angle_min, y.angle_increment)
                );
            }
            (Record::Gnss(x), Record::Gnss(y)) => {
                assert_eq!(x.t_ns - off, y.t_ns);
                assert!((x.p_g_ant - y.p_g_ant).norm() < 1e-6, "{x:?} vs {y:?}");
                assert!(
                    (x.sigma_h - y.sigma_h).abs() < 1e-12 && (x.sigma_v - y.sigma_v).abs() < 1e-12
                );
            }
            (Record::Odom(x), Record::Odom(y)) => {
                assert_eq!(x.t_ns - off, y.t_ns);
                assert!((x.speed_mps - y.speed_mps).abs() < 1e-12, "{x:?} vs {y:?}");
            }
            (Record::Truth(x), Record::Truth(y)) => {
                assert_eq!(x.t_ns - off, y.t_ns);
                assert!((x.p_g_i - y.p_g_i).norm() < 1e-9);
                assert!((x.v_g_i - y.v_g_i).norm() < 1e-9);
                assert!(x.q_g_i.angle_to(&y.q_g_i) < 1e-9);
            }
            _ => panic!("record kinds differ: {a:?} vs {b:?}"),
        }
    }
}

/// Every aid, wheel speed and NHC included, in the bag and native replays.
#[test]
fn rosbags_bags_replay_like_the_native_log_in_both_storages() {
    let tmp = common::temp_dir("ros-equal");
    let dir = tmp.path().to_path_buf();
    let (h, recs) = drive(30.0);
    let log = write_native(&dir, &h, &recs);
    let native = lidar_ins::replay::run(&h, &recs, Aiding::All, ROW_EVERY_NS).unwrap();
    let associated: usize = native.lidar.iter().map(|l| l.report.associated).sum();
    assert!(
        native.counts.lidar_applied > 50 && associated > 100,
        "the drive must be LIDAR-aided"
    );
    let n_odom = recs.iter().filter(|r| matches!(r, Record::Odom(_))).count();
    assert!(n_odom > 1000, "the drive has wheel speed: {n_odom}");
    assert!(native.counts.odometry_applied > 1000, "{:?}", native.counts);
    let mut cfg = config(&dir, &h);
    // /wheel/odom is mapped by its message type's default (wheel_odometry, wheel_speed)
    cfg.topic.retain(|t| t.topic != "/wheel/odom");
    let opts = ReplayOpts {
        aiding: Aiding::All,
        ..opts()
    };
    for (storage, wheel) in [("mcap", "odometry"), ("sqlite3", "twist")] {
        let bag = dir.join(format!("bag-{storage}"));
        write_bag(&log, &bag, storage, &["--wheel", wheel]);
        let out_log = dir.join(format!("imported-{storage}.jsonl"));
        let cfg_path = dir.join("ros.toml");
        std::fs::write(&cfg_path, toml::to_string(&cfg).unwrap()).unwrap();
        let s = lidar_ins::ros::import(&bag, &cfg_path, &out_log, &mut |_| {}).unwrap();
        assert_eq!(s.init_from, InitSource::Config);
        assert!(s.dropped.is_empty(), "{storage}: {:?}", s.dropped);
        let log = lidar_ins::log::read_log(&out_log).unwrap();
        assert_eq!(log.skipped_total, 0);
        let (ih, irecs) = (log.header, log.records);
        assert_same_records(&irecs, &recs);
        assert_eq!(ih.lidars.len(), h.lidars.len());
        for (a, b) in ih.lidars.iter().zip(&h.lidars) {
            assert!(
                a.extrinsics.q_i_l.angle_to(&b.extrinsics.q_i_l) < 1e-12,
                "{}",
                a.name
            );
            assert!(
                (a.extrinsics.p_i_l - b.extrinsics.p_i_l).norm() < 1e-12,
                "{}",
                a.name
            );
        }
        assert!((ih.filter.gnss_lever_arm - h.filter.gnss_lever_arm).norm() < 1e-12);
        let rear_axle = ih.filter.odometry.rear_axle_m - h.filter.odometry.rear_axle_m;
        assert!(rear_axle.norm() < 1e-12, "{rear_axle:?}");
        let wheel_topic = s.topics.iter().find(|t| t.topic == "/wheel/odom").unwrap();
        let role = [Role::WheelOdometry, Role::WheelSpeed][usize::from(wheel == "twist")];
        assert_eq!(wheel_topic.role, Some(role), "{storage}");
        assert_eq!(s.records["odom"], n_odom as u64, "{storage}");
        let r = replay_with(&bag, cfg.clone(), opts, &mut |_| {}).unwrap();
        assert_eq!(r.run.counts, native.counts, "{storage}");
        println!("{storage}: {:?}", r.run.counts);
        assert_same_rows(&shifted(&r.run.rows), &native.rows, storage);
    }
}

/// A bag with faults: NaN in an IMU sample, a repeated and a 2 s late IMU stamp, a truncated
/// LaserScan payload, a no-fix, and a mapped topic of the wrong type. Each is counted once (the
/// wrong type once per message), and the replay runs to the end of the drive.
#[test]
fn bad_messages_are_counted_and_the_replay_goes_on() {
    let tmp = common::temp_dir("ros-faults");
    let dir = tmp.path().to_path_buf();
    let (h, recs) = drive(20.0);
    let log = write_native(&dir, &h, &recs);
    let bag = dir.join("bag");
    write_bag(&log, &bag, "mcap", &["--faults"]);
    let r = replay_with(&bag, config(&dir, &h), opts(), &mut |_| {}).unwrap();
    let d = &r.import.dropped;
    let n_imu = recs.iter().filter(|r| matches!(r, Record::Imu(_))).count() as u64;
    assert_eq!(d.get(&Drop::NonFinite), Some(&1), "{d:?}");
    assert_eq!(d.get(&Drop::RepeatedStamp), Some(&1), "{d:?}");
    assert_eq!(d.get(&Drop::OutOfOrder), Some(&1), "{d:?}");
    assert_eq!(d.get(&Drop::Decode), Some(&1), "{d:?}");
    assert_eq!(d.get(&Drop::NoFix), Some(&1), "{d:?}");
    assert_eq!(d.get(&Drop::UnknownType), Some(&(n_imu / 20)), "{d:?}");
    assert_eq!(d.len(), 6, "nothing else refused: {d:?}");
    let wheel = r
        .import
        .topics
        .iter()
        .find(|t| t.topic == "/wheel/odom")
        .unwrap();
    assert_eq!(wheel.records, 0);
    assert_eq!(r.import.records["imu"], n_imu - 1);
    let native = lidar_ins::replay::run(&h, &recs, Aiding::GnssLidar, ROW_EVERY_NS).unwrap();
    assert_eq!(
        r.run.rows.len(),
        native.rows.len(),
        "the whole drive is replayed"
    );
    let last = shifted(&r.run.rows).last().unwrap().p_g_i - native.rows.last().unwrap().p_g_i;
    assert!(
        last.norm() < 0.5,
        "one lost IMU sample costs little: {last:?}"
    );
}

/// A LaserScan frame `/tf_static` does not know is an error naming that frame.
#[test]
fn a_missing_frame_is_named() {
    let tmp = common::temp_dir("ros-frame");
    let dir = tmp.path().to_path_buf();
    let (h, recs) = drive(5.0);
    let log = write_native(&dir, &h, &recs);
    let bag = dir.join("bag");
    let frame = format!("laser_{}", h.lidars[1].name);
    write_bag(&log, &bag, "sqlite3", &["--drop-frame", &frame]);
    match replay_with(&bag, config(&dir, &h), opts(), &mut |_| {}) {
        Err(ImportError::Frame(e)) => {
            assert!(e.to_string().contains(&format!("'{frame}'")), "{e}")
        }
        other => panic!(
            "expected a missing-frame error, got {:?}",
            other.map(|r| r.import)
        ),
    }
}

/// Byte offsets of the top-level chunk records of an MCAP file.
fn chunk_offsets(b: &[u8]) -> Vec<usize> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= b.len() {
        let len = u64::from_le_bytes(b[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if b[pos] == 0x06 {
            out.push(pos);
        }
        if b[pos] == 0x02 {
            break; // footer
        }
        pos += 9 + len;
    }
    out
}

/// A chunk whose first inner record claims more bytes than the chunk holds is skipped whole
/// and counted; the chunks after it are read, and the replay finishes.
#[test]
fn a_corrupt_chunk_is_skipped_and_counted() {
    let tmp = common::temp_dir("ros-chunk");
    let dir = tmp.path().to_path_buf();
    let (h, recs) = drive(20.0);
    let log = write_native(&dir, &h, &recs);
    let bag = dir.join("bag");
    write_bag(&log, &bag, "mcap", &[]);
    let file = bag.join("bag.mcap");
    let mut b = std::fs::read(&file).unwrap();
    let chunks = chunk_offsets(&b);
    assert!(chunks.len() >= 3, "{} chunks", chunks.len());
    // chunk body: start, end, uncompressed size (u64), crc (u32), compression (u32 + bytes),
    // records length (u64), then the records
    let body = chunks[1] + 9;
    let clen = u32::from_le_bytes(b[body + 28..body + 32].try_into().unwrap()) as usize;
    let first = body + 32 + clen + 8;
    b[first + 1..first + 9].copy_from_slice(&(1u64 << 40).to_le_bytes());
    std::fs::write(&file, &b).unwrap();
    let r = replay_with(&bag, config(&dir, &h), opts(), &mut |_| {}).unwrap();
    assert_eq!(r.import.read.corrupt_chunks, 1, "{:?}", r.import.read);
    assert_eq!(r.import.read.truncated, None);
    let imported: u64 = r.import.records.values().sum();
    assert!(
        imported < recs.len() as u64 && imported > recs.len() as u64 / 2,
        "{imported} of {}",
        recs.len()
    );
    // every record after the lost chunk is imported, to the end of the drive
    let end = r.import.last_stamp_ns.unwrap() - STAMP_OFFSET_S * NS_PER_S;
    assert_eq!(end, recs.last().unwrap().t_ns());
    println!("after a lost chunk: {:?}", r.run.counts);
}

/// Not a test: writes the bench bag (the `urban-canyon` drive with the sensor set, two
/// 1081-beam 270° scanners at 20 Hz, IMU 200 Hz, GNSS 10 Hz) of `LIDAR_INS_ROS_BENCH_S` seconds
/// into `LIDAR_INS_ROS_BENCH_DIR`, with its config `ros.toml` beside it:
/// `LIDAR_INS_ROS_BENCH_S=600 LIDAR_INS_ROS_BENCH_DIR=/tmp/b cargo test --release --test ros_bag write_bench_bag -- --ignored`
#[test]
#[ignore]
fn write_bench_bag() {
    let secs: f64 = std::env::var("LIDAR_INS_ROS_BENCH_S").map_or(600.0, |s| s.parse().unwrap());
    let dir = PathBuf::from(std::env::var("LIDAR_INS_ROS_BENCH_DIR").unwrap());
    std::fs::create_dir_all(&dir).unwrap();
    let mut sc = lidar_ins::sim::scenario::Scenario::load("urban-canyon").unwrap();
    sc.duration_s = Some(secs);
    sc.gnss.rate_hz = 10.0;
    for l in &mut sc.lidar {
        (l.beams, l.fov_deg) = (1081, 270.0);
    }
    let (h, recs) =
        lidar_ins::sim::sensors::simulate(&sc, 3, lidar_ins::sim::sensors::ScanPolicy::All, 10.0)
            .unwrap();
    let log = write_native(&dir, &h, &recs);
    drop(recs);
    write_bag(&log, &dir.join("bag"), "mcap", &[]);
    std::fs::remove_file(&log).unwrap();
    std::fs::write(
        dir.join("ros.toml"),
        toml::to_string(&config(&dir, &h)).unwrap(),
    )
    .unwrap();
}

/// Not a test: `lidar_ins::app::ros_bench::bench` on the bench bag, alone in this process (so
/// its peak RSS is the bench's), printed as JSON:
/// `LIDAR_INS_ROS_BENCH_DIR=/tmp/b cargo test --release --test ros_bag bench_bag -- --ignored --nocapture`
#[test]
#[ignore]
fn bench_bag() {
    let dir = PathBuf::from(std::env::var("LIDAR_INS_ROS_BENCH_DIR").unwrap());
    let b = lidar_ins::app::ros_bench::bench(&dir.join("bag"), &dir.join("ros.toml"), &mut |_| {})
        .unwrap();
    println!("{}", serde_json::to_string_pretty(&b).unwrap());
}

/// The shipped example mapping is a valid configuration.
#[test]
fn the_shipped_example_config_loads() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/ros/example.toml");
    let cfg = RosConfig::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let _ = cfg;
}

/// A `[filter]` value outside its domain is refused at load, naming the file and the field
/// (a gate probability of 1.5 used to panic in the first update).
#[test]
fn a_bad_filter_value_names_the_file_and_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/ros/example.toml");
    let text = std::fs::read_to_string(&p).unwrap();
    let bad = dir.path().join("bad.toml");
    let edited = text.replacen("[filter]\n", "[filter]\ngnss_gate_prob = 1.5\n", 1);
    assert_ne!(edited, text, "the example has a [filter] table");
    std::fs::write(&bad, edited).unwrap();
    let e = RosConfig::load(&bad).expect_err("refused").to_string();
    assert!(
        e.contains("bad.toml") && e.contains("filter.gnss_gate_prob = 1.5"),
        "{e}"
    );
}

/// pymap3d's distance (m) between each CSV row's NED position taken to WGS84 at `datum` and the
/// row's own `lat_deg`, `lon_deg`, `h_m`: the worst over the rows, and the row count.
fn wgs84_error_by_pymap3d(csv: &Path, datum: [f64; 3]) -> (usize, f64) {
    let mut args = vec![csv.into()];
    args.extend(datum.map(|x| x.to_string().into()));
    let out = run_script("traj_wgs84_pymap3d.py", &args);
    let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
    (
        v["rows"].as_u64().unwrap() as usize,
        v["max_error_m"].as_f64().unwrap(),
    )
}

fn csv_header(csv: &Path) -> String {
    let text = std::fs::read_to_string(csv).unwrap();
    text.lines().next().unwrap().to_string()
}

/// `TRAJ.csv` gains WGS84 columns when the drive has a datum: from a log's header (at three
/// latitudes) and from a bag's `[datum]`; pymap3d's conversion of the NED columns agrees to
/// well under a millimetre. A log without a datum keeps the NED columns only.
#[test]
fn traj_csv_wgs84_columns_agree_with_pymap3d() {
    let tmp = common::temp_dir("ros-wgs84");
    let dir = tmp.path().to_path_buf();
    let (mut h, recs) = drive(5.0);
    let every_s = 0.1;
    let plain = write_native(&dir, &h, &recs);
    let out = dir.join("plain.csv");
    lidar_ins::app::tools::replay(&plain, &out, None, Aiding::GnssLidar, every_s).unwrap();
    assert!(
        !csv_header(&out).contains("lat_deg"),
        "{}",
        csv_header(&out)
    );
    for datum in [DATUM, [69.6492, 18.9553, 12.0], [-33.8688, 151.2093, -20.0]] {
        let g = lidar_ins::geo::Geodetic::new(datum[0], datum[1], datum[2]).unwrap();
        h.datum = Some(lidar_ins::geo::Datum::new(g).unwrap());
        let log = write_native(&dir, &h, &recs);
        let out = dir.join("anchored.csv");
        let s =
            lidar_ins::app::tools::replay(&log, &out, None, Aiding::GnssLidar, every_s).unwrap();
        assert!(csv_header(&out).ends_with(",lat_deg,lon_deg,h_m"));
        let (rows, err) = wgs84_error_by_pymap3d(&out, datum);
        println!("log with datum {datum:?}: {rows} rows, worst WGS84 difference {err:.2e} m");
        assert_eq!(rows, s.written.items);
        assert!(err < 1e-4, "{datum:?}: {err} m");
    }
    let bag = dir.join("bag");
    write_bag(&plain, &bag, "mcap", &[]);
    let cfg_path = dir.join("ros.toml");
    std::fs::write(&cfg_path, toml::to_string(&config(&dir, &h)).unwrap()).unwrap();
    let out = dir.join("bag.csv");
    let s =
        lidar_ins::app::tools::replay_bag(&bag, &cfg_path, &out, None, Aiding::GnssLidar, every_s)
            .unwrap();
    let (rows, err) = wgs84_error_by_pymap3d(&out, DATUM);
    println!("bag: {rows} rows, worst WGS84 difference {err:.2e} m");
    assert_eq!(rows, s.written.items);
    assert!(rows > 40 && err < 1e-4, "{rows} rows, {err} m");
    // a map anchored elsewhere than [datum] is refused, naming the map
    let mut cfg = config(&dir, &h);
    let elsewhere = dir.join("map-elsewhere.json");
    let sydney = h.datum;
    lidar_ins::map::store::MapStore::create_anchored(&elsewhere, h.map.clone(), sydney).unwrap();
    cfg.map = Some(elsewhere.clone());
    match replay_with(&bag, cfg, opts(), &mut |_| {}) {
        Err(e @ ImportError::DatumMismatch { .. }) => {
            assert!(
                e.to_string().contains(&elsewhere.display().to_string()),
                "{e}"
            )
        }
        other => panic!(
            "expected a datum mismatch, got {:?}",
            other.map(|r| r.import)
        ),
    }
}

/// The schema and its encoding, and the message encoding, of each topic of a `--mcap`
/// recording: Foxglove's JSON schemas, and the ROS 2 outputs as CDR.
fn foxglove_schema(topic: &str) -> (&'static str, &'static str, &'static str) {
    let json = |s| (s, "jsonschema", "json");
    match topic {
        "/track" => json("foxglove.PoseInFrame"),
        "/tf" => json("foxglove.FrameTransform"),
        "/fix" => json("foxglove.LocationFix"),
        "/map" | "/lines/extracted" | "/lines/predicted" => json("foxglove.SceneUpdate"),
        t if t.starts_with("/scan/") => json("foxglove.LaserScan"),
        "/odom" => ("nav_msgs/msg/Odometry", "ros2msg", "cdr"),
        "/pose" => (
            "geometry_msgs/msg/PoseWithCovarianceStamped",
            "ros2msg",
            "cdr",
        ),
        t => panic!("unexpected topic {t}"),
    }
}

/// The recording as Python's `mcap` reads it: every channel's schema and encodings as Foxglove
/// expects, no message failing its schema, and the counts the writer reported; the CDR
/// channels decoded by `rosbags` from the recording's own definitions, which hash (RIHS01) as
/// ROS 2's own.
fn check_recording(mcap: &Path, written: &BTreeMap<String, u64>) -> serde_json::Value {
    let v: serde_json::Value =
        serde_json::from_slice(&run_script("read_mcap_foxglove.py", &[mcap.into()])).unwrap();
    let topics = v.as_object().unwrap();
    assert_eq!(
        topics.keys().collect::<Vec<_>>(),
        written.keys().collect::<Vec<_>>()
    );
    for (topic, c) in topics {
        let (schema, schema_encoding, message_encoding) = foxglove_schema(topic);
        assert_eq!(c["schema"], schema, "{topic}");
        assert_eq!(c["schema_encoding"], schema_encoding, "{topic}");
        assert_eq!(c["message_encoding"], message_encoding, "{topic}");
        assert_eq!(c["count"].as_u64(), Some(written[topic]), "{topic}");
        assert_eq!(c["invalid"], 0, "{topic}: {}", c["first_error"]);
        if message_encoding == "cdr" {
            assert!(c["rihs01"].as_str().unwrap().starts_with("RIHS01_"));
            assert_eq!(c["rihs01"], c["rihs01_stock"], "{topic}");
        }
    }
    v
}

/// The ROS 2 poses as `rosbags` decoded them against the estimates: stamps, REP-105 frames,
/// position in ENU, and the body's forward and left axes (FLU) in ENU — written out here from
/// the NED/FRD estimate, independent of `conventions::ros`, so a flipped axis fails.
fn check_ros_poses(c: &serde_json::Value, rows: &[Row], child: Option<&str>) {
    let poses = c["poses"].as_array().unwrap();
    assert_eq!(poses.len(), rows.len());
    let enu = |v: Vec3| Vec3::new(v.y, v.x, -v.z);
    for (p, r) in poses.iter().zip(rows) {
        let f = |i: usize| p[i].as_f64().unwrap();
        let t = p[0].as_i64().unwrap() * 1_000_000_000 + p[1].as_i64().unwrap();
        assert_eq!(t, r.t_ns);
        assert_eq!(p[2], "map");
        assert_eq!(p[3].as_str(), child);
        assert!((Vec3::new(f(4), f(5), f(6)) - enu(r.p_g_i)).norm() < 1e-9);
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            f(10),
            f(7),
            f(8),
            f(9),
        ));
        let forward = enu(r.q_g_i * Vec3::x());
        let left = -enu(r.q_g_i * Vec3::y());
        assert!((q * Vec3::x() - forward).norm() < 1e-9, "forward at {t}");
        assert!((q * Vec3::y() - left).norm() < 1e-9, "left at {t}");
    }
}

/// `replay --mcap`: a log replay and a bag replay as Foxglove recordings, read back with
/// Python's `mcap` package. Counts as recorded: a pose, a transform and a WGS84 fix per CSV row,
/// the static frames (map → ned, one per LIDAR), one map update, every scan, and an extracted
/// and a predicted line set per LIDAR step.
#[test]
fn mcap_recordings_read_back_with_foxglove_schemas() {
    let tmp = common::temp_dir("ros-mcap");
    let dir = tmp.path().to_path_buf();
    let (mut h, recs) = drive(10.0);
    let g = lidar_ins::geo::Geodetic::new(DATUM[0], DATUM[1], DATUM[2]).unwrap();
    h.datum = Some(lidar_ins::geo::Datum::new(g).unwrap());
    let log = write_native(&dir, &h, &recs);
    let (csv, mcap) = (dir.join("t.csv"), dir.join("rec.mcap"));
    let s = lidar_ins::app::tools::replay(&log, &csv, Some(&mcap), Aiding::GnssLidar, 0.1).unwrap();
    let written = s.recording.unwrap();
    let offline = lidar_ins::replay::run(&h, &recs, Aiding::GnssLidar, 100_000_000).unwrap();
    let steps = offline.lidar.len() as u64;
    let rows = s.written.items as u64;
    let scans = |k: u8| {
        recs.iter()
            .filter(|r| matches!(r, Record::Scan { sensor, .. } if *sensor == k))
            .count() as u64
    };
    let mut expected = BTreeMap::from([
        ("/track".to_string(), rows),
        ("/fix".to_string(), rows),
        ("/tf".to_string(), rows + 1 + h.lidars.len() as u64),
        ("/map".to_string(), 1),
        ("/lines/extracted".to_string(), steps),
        ("/lines/predicted".to_string(), steps),
        ("/odom".to_string(), rows),
        ("/pose".to_string(), rows),
    ]);
    for (k, l) in h.lidars.iter().enumerate() {
        expected.insert(format!("/scan/{}", l.name), scans(k as u8));
    }
    assert!(steps > 20 && rows > 90, "{steps} steps, {rows} rows");
    assert_eq!(written, expected);
    let read = check_recording(&mcap, &written);
    check_ros_poses(&read["/odom"], &offline.rows, Some("imu_flu"));
    check_ros_poses(&read["/pose"], &offline.rows, None);
    println!("log replay recording: {written:?}");
    // the shipped Foxglove layout shows topics the recording has
    let layout = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/foxglove/lidar-ins.json");
    let layout: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(layout).unwrap()).unwrap();
    let shown = layout["configById"]["3D!lidarins"]["topics"]
        .as_object()
        .unwrap();
    assert!(shown.len() >= 6);
    for topic in shown.keys() {
        assert!(
            written.contains_key(topic),
            "layout shows {topic}, not recorded"
        );
    }
    assert!(written.contains_key(
        layout["configById"]["map!lidarins"]["followTopic"]
            .as_str()
            .unwrap()
    ));
    // a bag replay streams the same channels
    let bag = dir.join("bag");
    write_bag(&log, &bag, "mcap", &[]);
    let cfg_path = dir.join("ros.toml");
    std::fs::write(&cfg_path, toml::to_string(&config(&dir, &h)).unwrap()).unwrap();
    let bag_mcap = dir.join("bag.mcap");
    let s = lidar_ins::app::tools::replay_bag(
        &bag,
        &cfg_path,
        &csv,
        Some(&bag_mcap),
        Aiding::GnssLidar,
        0.1,
    )
    .unwrap();
    let bag_written = s.recording.unwrap();
    assert_eq!(
        bag_written, written,
        "the bag's recording has the log's counts"
    );
    check_recording(&bag_mcap, &bag_written);
}
