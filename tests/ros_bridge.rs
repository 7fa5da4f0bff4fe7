//! The live ROS 2 bridge against an independent rmw_zenoh participant: Python's eclipse-zenoh
//! with rosbags' CDR and type hashes (`tests/python/ros_bridge_client.py`, written from
//! rmw_zenoh's design document), over a real Zenoh session on loopback (scouting off).
//!
//! The client publishes IMU samples, scans, fixes and wheel Odometry on rmw_zenoh keys with
//! attachments, serves `/tf_static` from a publication cache, and a faulty sample of each kind;
//! the bridge must turn every good one into the project's message with the frames converted
//! exactly (FLU → FRD flips y and z, the wheel velocity is rotated from the yawed rear-axle
//! frame: the expected values below are written out, so a flipped sign fails), learn
//! `/tf_static` by asking the cache, count every bad one by reason, and turn the
//! propagator's `NavMsg`s into Odometry, pose, `/tf` and diagnostics that rosbags decodes to
//! the same state in ENU/FLU.

mod common;

use lidar_ins::msg::{
    decode, encode, keys, GnssMsg, ImuMsg, Integrity, NavMsg, NavStatus, OdomMsg, ScanMsg,
};
use lidar_ins::ros::live::Refusal;
use lidar_ins::ros::rmw_zenoh as rz;
use lidar_ins::ros::topics::{Role, RosConfig, TopicConfig};
use lidar_ins::service::ros_bridge::{self, BridgeOpts, RosSection};
use lidar_ins::service::telemetry::Telemetry;
use lidar_ins::service::{open_session, subscribe, Ctx, ZenohOpts};
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

const NAV_T0_NS: i64 = 1_700_000_100_000_000_000;
const DATUM: [f64; 3] = [37.4275, -122.1697, 30.0];

fn mapping() -> RosConfig {
    let topic = |t: &str, role: Role, name: Option<&str>| TopicConfig {
        name: name.map(str::to_string),
        ..TopicConfig::default_for(t, role)
    };
    let mut cfg: RosConfig = toml::from_str("").unwrap();
    cfg.datum = Some(lidar_ins::geo::Geodetic::new(DATUM[0], DATUM[1], DATUM[2]).unwrap());
    cfg.topic = vec![
        topic("/imu/data", Role::Imu, None),
        topic("/scan/front", Role::Lidar, Some("front")),
        topic("/gnss/fix", Role::Gnss, None),
        topic("/ground_truth", Role::Truth, None),
        topic("/wheel/odom", Role::WheelOdometry, None),
        topic("/tf_static", Role::StaticTf, None),
    ];
    cfg
}

/// The k-th navigation state the test publishes: a car turning, pitched and rolled, moving.
fn nav(k: i64) -> NavMsg {
    let f = k as f64;
    let q = lidar_ins::conventions::from_yaw_pitch_roll(0.3 + 0.05 * f, 0.04, -0.03);
    NavMsg {
        t_ns: NAV_T0_NS + k * 10_000_000,
        p_g_i: [100.0 + f, -20.0 + 0.5 * f, -3.0],
        v_g_i: [8.0, 3.0 + 0.1 * f, 0.2],
        q_g_i: lidar_ins::msg::quat_to_wire(&q),
        sigma_p: [0.5, 0.7, 1.1],
        sigma_v: [0.05, 0.06, 0.08],
        sigma_att: [0.002, 0.003, 0.01],
        base_t_ns: NAV_T0_NS,
        status: NavStatus::Fused,
        integrity: Integrity::Fused,
    }
}

/// ENU ← NED and FLU ← FRD written out, independent of `conventions::ros`.
fn p_enu_ned() -> Matrix3<f64> {
    Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
}
fn f_flu_frd() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0))
}

fn vec(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

type Samples = Vec<(String, Vec<u8>)>;

/// Drain a subscriber into `(key, payload)` pairs until `stop`.
fn collect(
    sub: lidar_ins::service::Sub,
    mut stop: tokio::sync::watch::Receiver<bool>,
) -> tokio::task::JoinHandle<Samples> {
    tokio::spawn(async move {
        let mut out = Vec::new();
        loop {
            tokio::select! {
                s = sub.recv_async() => match s {
                    Ok(s) => out.push((s.key_expr().to_string(), s.payload().to_bytes().to_vec())),
                    Err(_) => return out,
                },
                _ = stop.changed() => {
                    while let Ok(Some(s)) = sub.try_recv() {
                        out.push((s.key_expr().to_string(), s.payload().to_bytes().to_vec()));
                    }
                    return out;
                }
            }
        }
    })
}

/// What the vehicle's fusion is configured with, in I = base_link in FRD, written out: the
/// rear axle as the client's `/tf_static` has it (origin (−1.2, 0.1, 0.3) FLU, yawed 0.3 rad:
/// `q_i_l` = `F R_z(0.3)`, F the 180° turn about x: a sensor keeps its ROS axes), the GNSS
/// antenna 5 cm off what `/tf_static` says ((0.5, 0, 1.5) FLU, axes as base_link's: F), and a
/// laser `/tf_static` never mentions.
fn configured_extrinsics() -> BTreeMap<String, ros_bridge::FrameExtrinsics> {
    let f = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    let (c, s) = (0.3f64.cos(), 0.3f64.sin());
    let r_z = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
    let q = UnitQuaternion::from_matrix(&(f * r_z));
    let e = |p: [f64; 3], q: &UnitQuaternion<f64>| ros_bridge::FrameExtrinsics {
        p_i_l: p,
        q_i_l: [q.i, q.j, q.k, q.w],
    };
    let q_f = UnitQuaternion::from_matrix(&f);
    BTreeMap::from([
        ("rear_axle".to_string(), e([-1.2, -0.1, -0.3], &q)),
        ("gnss_link".to_string(), e([0.5, 0.0, -1.45], &q_f)),
        ("laser_front".to_string(), e([1.0, 0.0, -0.2], &q_f)),
    ])
}

struct Run {
    health: lidar_ins::service::telemetry::StageHealth,
    result: Value,
    counts: ros_bridge::BridgeCounts,
    metrics: String,
    zid: String,
    imu: Samples,
    scans: Samples,
    gnss: Samples,
    odom: Samples,
}

/// Bridge + lins-side session + the Python client; NavMsgs at 100 Hz until the client is done.
fn run_bridge(shards: u32) -> Run {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async move {
        let port = common::free_port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let bridge_session = open_session(&ZenohOpts {
            listen: vec![endpoint.clone()],
            ..Default::default()
        })
        .await
        .unwrap();
        let lins = open_session(&ZenohOpts {
            connect: vec![endpoint.clone()],
            ..Default::default()
        })
        .await
        .unwrap();
        let vehicle = keys::Name::new("car1").unwrap();
        let (stop_tx, stop) = tokio::sync::watch::channel(false);
        let imu = collect(
            subscribe(&lins, keys::imu(&vehicle)).await.unwrap(),
            stop.clone(),
        );
        let scans = collect(
            subscribe(&lins, keys::scan_all(&vehicle)).await.unwrap(),
            stop.clone(),
        );
        let gnss = collect(
            subscribe(&lins, keys::gnss(&vehicle)).await.unwrap(),
            stop.clone(),
        );
        let odom = collect(
            subscribe(&lins, keys::odom(&vehicle)).await.unwrap(),
            stop.clone(),
        );
        let section = RosSection {
            shards,
            extrinsics: configured_extrinsics(),
            ..RosSection::default()
        };
        let opts = BridgeOpts::new(&section, &mapping()).unwrap();
        let telemetry = Telemetry::new();
        let ctx = Ctx {
            session: bridge_session.clone(),
            vehicle: vehicle.clone(),
            telemetry: telemetry.clone(),
            stop: stop.clone(),
        };
        let bridge = tokio::spawn(ros_bridge::run(ctx, opts));
        let dir = common::temp_dir("ros-bridge");
        let out = dir.path().join("client.json");
        let script =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/ros_bridge_client.py");
        let mut child = tokio::process::Command::new(common::python())
            .arg(script)
            .args(["--connect", &endpoint, "--out"])
            .arg(&out)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let nav_pub = lins.declare_publisher(keys::nav(&vehicle)).await.unwrap();
        let mut k = 0;
        let status = loop {
            if let Some(st) = child.try_wait().unwrap() {
                break st;
            }
            nav_pub.put(encode(&nav(k))).await.unwrap();
            k += 1;
            assert!(k < 6000, "the client did not finish within a minute");
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        };
        let stderr = child.wait_with_output().await.unwrap().stderr;
        assert!(
            status.success(),
            "ros_bridge_client.py failed (missing packages? run tests/run): {}",
            String::from_utf8_lossy(&stderr)
        );
        tokio::time::sleep(std::time::Duration::from_millis(300)).await;
        let health = telemetry.health()[ros_bridge::STAGE].clone();
        stop_tx.send(true).unwrap();
        let counts = bridge.await.unwrap().unwrap();
        let result: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
        let run = Run {
            health,
            result,
            counts,
            metrics: telemetry.render(),
            zid: bridge_session.zid().to_string(),
            imu: imu.await.unwrap(),
            scans: scans.await.unwrap(),
            gnss: gnss.await.unwrap(),
            odom: odom.await.unwrap(),
        };
        lins.close().await.unwrap();
        bridge_session.close().await.unwrap();
        run
    })
}

#[test]
fn the_bridge_speaks_rmw_zenoh_both_ways() {
    let run = run_bridge(2);
    let r = &run.result;
    check_type_hashes(r);
    check_tokens(r, &run.zid);
    check_imu(r, &run.imu);
    check_scans(r, &run.scans, 2);
    check_gnss(r, &run.gnss);
    check_wheel(r, &run.odom, &run.counts);
    check_extrinsics(&run.counts, &run.health, &run.metrics);
    check_refusals(r, &run.counts, &run.metrics);
    check_odometry(r);
    check_pose_tf_and_diagnostics(r);
    eprintln!("bridge counts: {:?}", run.counts);
}

/// Our table's hashes are rosbags' (REP-2016, computed from the type descriptions).
fn check_type_hashes(r: &Value) {
    for t in rz::TYPES {
        assert_eq!(r["hashes"][t.ros_name], t.hash, "{}", t.ros_name);
    }
}

/// The graph as `ros2 node list` / `ros2 topic list` read it, in design.md's format.
fn check_tokens(r: &Value, zid: &str) {
    let tokens: Vec<&str> = r["tokens"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap())
        .collect();
    let has = |want: String| {
        assert!(
            tokens.contains(&want.as_str()),
            "no token {want} in {tokens:?}"
        )
    };
    let h = |t: &str| r["hashes"][t].as_str().unwrap().to_string();
    let pre = format!("@ros2_lv/0/{zid}/0");
    has(format!("{pre}/0/NN/%/%/lidar_ins"));
    let q = ":2:,10:,:,:,,";
    has(format!(
        "{pre}/1/MS/%/%/lidar_ins/%imu%data/sensor_msgs::msg::dds_::Imu_/{}/{q}",
        h("sensor_msgs/msg/Imu")
    ));
    has(format!(
        "{pre}/2/MS/%/%/lidar_ins/%scan%front/sensor_msgs::msg::dds_::LaserScan_/{}/{q}",
        h("sensor_msgs/msg/LaserScan")
    ));
    has(format!(
        "{pre}/3/MS/%/%/lidar_ins/%gnss%fix/sensor_msgs::msg::dds_::NavSatFix_/{}/{q}",
        h("sensor_msgs/msg/NavSatFix")
    ));
    has(format!(
        "{pre}/4/MS/%/%/lidar_ins/%wheel%odom/nav_msgs::msg::dds_::Odometry_/{}/{q}",
        h("nav_msgs/msg/Odometry")
    ));
    has(format!(
        "{pre}/5/MS/%/%/lidar_ins/%tf_static/tf2_msgs::msg::dds_::TFMessage_/{}/{q}",
        h("tf2_msgs/msg/TFMessage")
    ));
    has(format!(
        "{pre}/6/MP/%/%/lidar_ins/%lidar_ins%odometry/nav_msgs::msg::dds_::Odometry_/{}/{q}",
        h("nav_msgs/msg/Odometry")
    ));
    has(format!(
        "{pre}/8/MP/%/%/lidar_ins/%tf/tf2_msgs::msg::dds_::TFMessage_/{}/{q}",
        h("tf2_msgs/msg/TFMessage")
    ));
    let ours = tokens.iter().filter(|t| t.contains(zid)).count();
    assert_eq!(ours, 10, "node, 5 subscriptions, 4 publishers: {tokens:?}");
}

/// Every IMU sample, FLU → FRD exactly (y and z negated), stamps to the nanosecond.
fn check_imu(r: &Value, got: &Samples) {
    let sent = r["sent"]["imu"].as_array().unwrap();
    let msgs: Vec<ImuMsg> = got.iter().map(|(_, b)| decode(b).unwrap()).collect();
    assert_eq!(
        msgs.len(),
        sent.len(),
        "every good IMU sample arrives, no bad one"
    );
    for (m, s) in msgs.iter().zip(sent) {
        let (g, a) = (vec(&s["gyro"]), vec(&s["accel"]));
        assert_eq!(m.t_ns, s["t_ns"].as_i64().unwrap());
        assert_eq!(m.gyro, [g[0], -g[1], -g[2]]);
        assert_eq!(m.accel, [a[0], -a[1], -a[2]]);
    }
}

/// Every scan, numbered per sensor and sharded; REP-117 no-returns mapped (NaN → 0, +inf and
/// beyond `range_max` → `range_max`), every other range and the angles exact.
fn check_scans(r: &Value, got: &Samples, shards: u64) {
    let sent = r["sent"]["scans"].as_array().unwrap();
    assert_eq!(got.len(), sent.len());
    for (i, ((key, b), s)) in got.iter().zip(sent).enumerate() {
        let m: ScanMsg = decode(b).unwrap();
        let seq = i as u64 + 1;
        assert_eq!(m.seq, seq);
        assert_eq!(key, &format!("lins/car1/lidar/front/scan/{}", seq % shards));
        assert_eq!(m.sensor, "front");
        assert_eq!(m.t_ns, s["t_ns"].as_i64().unwrap());
        assert_eq!(m.angle_min, s["angle_min"].as_f64().unwrap());
        assert_eq!(m.angle_increment, s["angle_increment"].as_f64().unwrap());
        assert_eq!((m.range_min, m.range_max), (0.1f32 as f64, 30.0));
        let want: Vec<f32> = s["ranges"]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
            .map(|(k, x)| match k {
                3 => 0.0,
                4 | 5 => 30.0,
                _ => x.as_f64().unwrap() as f32,
            })
            .collect();
        assert_eq!(m.ranges, want);
    }
}

/// Every fix at pymap3d's NED of its WGS84 position (1 µm), 1σ from the ENU covariance,
/// numbered 1, 2, … as published (fusion counts the fixes lost by these numbers).
fn check_gnss(r: &Value, got: &Samples) {
    let sent = r["sent"]["fixes"].as_array().unwrap();
    assert_eq!(got.len(), sent.len(), "the no-fix sample is not among them");
    for (k, ((_, b), s)) in got.iter().zip(sent).enumerate() {
        let m: GnssMsg = decode(b).unwrap();
        assert_eq!(m.t_ns, s["t_ns"].as_i64().unwrap());
        assert_eq!(m.seq, k as u64 + 1, "consecutive from 1");
        let ned = vec(&s["ned"]);
        for k in 0..3 {
            assert!(
                (m.p_g_ant[k] - ned[k]).abs() < 1e-6,
                "{:?} vs {ned:?}",
                m.p_g_ant
            );
        }
        // ENU σ_E 1, σ_N 2, σ_U 3: horizontal √((4 + 1)/2), vertical 3
        assert!((m.sigma_h - 2.5f64.sqrt()).abs() < 1e-12 && (m.sigma_v - 3.0).abs() < 1e-12);
    }
}

/// Every wheel Odometry after `/tf_static` came from the cache, as `lins/<vehicle>/odom`: the
/// stamp exact, the speed the rear-axle frame's velocity rotated by its yaw ψ into base_link
/// (the IMU frame), FLU x = FRD x: `cos ψ v_x − sin ψ v_y`, written out here and as the client
/// computed it from the quaternion (1e-12); the opposite rotation is told apart.
fn check_wheel(r: &Value, got: &Samples, counts: &ros_bridge::BridgeCounts) {
    let sent = r["sent"]["wheel"].as_array().unwrap();
    let yaw = r["static_tf"]["rear_axle_yaw"].as_f64().unwrap();
    let msgs: Vec<OdomMsg> = got.iter().map(|(_, b)| decode(b).unwrap()).collect();
    assert_eq!(
        msgs.len(),
        sent.len(),
        "every good wheel sample, no bad one"
    );
    assert!(got.iter().all(|(k, _)| k == "lins/car1/odom"));
    let mut told_apart = 0.0f64;
    for (m, s) in msgs.iter().zip(sent) {
        let v = vec(&s["v_flu"]);
        let want = yaw.cos() * v[0] - yaw.sin() * v[1];
        assert_eq!(m.t_ns, s["t_ns"].as_i64().unwrap());
        assert!(
            (m.speed_mps - want).abs() < 1e-12,
            "{} vs {want}",
            m.speed_mps
        );
        assert!((m.speed_mps - s["speed_mps"].as_f64().unwrap()).abs() < 1e-12);
        told_apart = told_apart.max((want - (yaw.cos() * v[0] + yaw.sin() * v[1])).abs());
    }
    assert!(
        told_apart > 0.2,
        "the samples tell a flipped rotation apart"
    );
    assert!(
        msgs.iter().any(|m| m.speed_mps < 0.0),
        "reversing keeps its sign"
    );
    let queries = r["static_tf"]["queries"].as_u64().unwrap();
    assert_eq!(queries, 1, "one query, after the frame was missing");
    assert_eq!(counts.bridged.get("/tf_static"), Some(&queries));
    assert_eq!(
        counts.bridged.get("/wheel/odom"),
        Some(&(sent.len() as u64))
    );
}

/// The frames `/tf_static` gave, against the configuration: the rear axle agrees to 1e-9 (its
/// origin with y and z negated, its rotation `F R_z`: the origin not converted is 0.63 m off, the yaw reversed 34°), the
/// GNSS antenna is 5 cm off — counted once (one `/tf_static` sample), in the metrics, and
/// named in `/health` — and the laser `/tf_static` lacks is named as missing.
fn check_extrinsics(
    counts: &ros_bridge::BridgeCounts,
    health: &lidar_ins::service::telemetry::StageHealth,
    metrics: &str,
) {
    use lidar_ins::ros::live::FrameCheck;
    let learned = |f: &str| match &counts.extrinsics[f] {
        FrameCheck::Learned {
            dp_m,
            dtheta_rad,
            agrees,
            ..
        } => (*dp_m, *dtheta_rad, *agrees),
        FrameCheck::Missing => panic!("{f} not learned"),
    };
    let (dp, dth, agrees) = learned("rear_axle");
    assert!(
        dp < 1e-9 && dth < 1e-9 && agrees,
        "rear axle {dp} m {dth} rad"
    );
    let (dp, dth, agrees) = learned("gnss_link");
    assert!(
        (dp - 0.05).abs() < 1e-9 && dth < 1e-9 && !agrees,
        "gnss {dp} m {dth} rad"
    );
    assert_eq!(counts.extrinsics["laser_front"], FrameCheck::Missing);
    let mismatches = BTreeMap::from([("gnss_link".to_string(), 1)]);
    assert_eq!(counts.extrinsics_mismatches, mismatches);
    assert!(metrics.contains("lins_ros_bridge_extrinsics_mismatch_total{frame=\"gnss_link\"} 1"));
    assert_eq!(
        health.status,
        lidar_ins::service::telemetry::HealthStatus::Degraded
    );
    let d = &health.detail;
    assert!(d.contains("not in /tf_static: laser_front"), "{d}");
    assert!(d.contains("gnss_link (0.050 m"), "{d}");
    assert!(!d.contains("rear_axle"), "{d}");
}

/// Each faulty sample counted once under its reason, in the counts and the metrics; the one
/// skipped IMU sequence number counted as a gap.
fn check_refusals(r: &Value, counts: &ros_bridge::BridgeCounts, metrics: &str) {
    let label = |s: &str| {
        Refusal::ALL
            .into_iter()
            .find(|x| x.label() == s)
            .unwrap_or_else(|| panic!("reason {s}"))
    };
    let want: BTreeMap<(String, Refusal), u64> = r["bad"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| {
            let t = x[0].as_str().unwrap().to_string();
            ((t, label(x[1].as_str().unwrap())), x[2].as_u64().unwrap())
        })
        .collect();
    assert_eq!(counts.refused, want);
    for ((topic, why), n) in &want {
        let line = format!(
            "lins_messages_rejected_total{{input=\"{topic}\",reason=\"{}\",stage=\"ros-bridge\"}} {n}",
            why.label()
        );
        assert!(metrics.contains(&line), "no metric line {line}");
    }
    assert_eq!(counts.sequence_gaps.get("/imu/data"), Some(&1));
    assert_eq!(counts.bridged.get("/imu/data"), Some(&50));
    assert!(metrics.contains("lins_ros_bridge_sequence_gaps_total{topic=\"/imu/data\"} 1"));
}

fn unit(q: &[f64]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]))
}

/// Each Odometry decoded by rosbags is the NavMsg of its stamp in ENU/FLU (REP-105).
fn check_odometry(r: &Value) {
    let got = r["received"]["odometry"].as_array().unwrap();
    assert!(got.len() >= 20, "{} odometry messages", got.len());
    let mut seqs = Vec::new();
    for o in got {
        let m = &o["msg"];
        let t = m["sec"].as_i64().unwrap() * 1_000_000_000 + m["nanosec"].as_i64().unwrap();
        let n = nav((t - NAV_T0_NS) / 10_000_000);
        assert_eq!(n.t_ns, t);
        assert_eq!(
            (m["frame_id"].as_str(), m["child_frame_id"].as_str()),
            (Some("map"), Some("base_link"))
        );
        let p = n.p_g_i;
        assert_eq!(
            vec(&m["position"]),
            vec![p[1], p[0], -p[2]],
            "ENU: east, north, up"
        );
        let r_gi = lidar_ins::msg::quat_from_wire(&n.q_g_i)
            .to_rotation_matrix()
            .into_inner();
        let r_want = p_enu_ned() * r_gi * f_flu_frd();
        let r_got = unit(&vec(&m["orientation"]))
            .to_rotation_matrix()
            .into_inner();
        assert!((r_got - r_want).norm() < 1e-12, "{r_got} vs {r_want}");
        let v_flu = f_flu_frd() * r_gi.transpose() * Vector3::from(n.v_g_i);
        assert!((Vector3::from_column_slice(&vec(&m["linear"])) - v_flu).norm() < 1e-12);
        let c = vec(&m["pose_covariance"]);
        let (s, a) = (n.sigma_p, n.sigma_att);
        let diag: Vec<f64> = (0..6).map(|i| c[i * 7]).collect();
        let want = [s[1], s[0], s[2], a[1], a[0], a[2]].map(|x| x * x);
        for (g, w) in diag.iter().zip(want) {
            assert!((g - w).abs() < 1e-15, "{diag:?} vs {want:?}");
        }
        let att = &o["attachment"];
        assert_eq!(
            (att["len"].as_u64(), att["gid_len"].as_u64()),
            (Some(33), Some(16))
        );
        seqs.push((
            att["seq"].as_i64().unwrap(),
            att["gid"].as_str().unwrap().to_string(),
        ));
    }
    let gid = &seqs[0].1;
    for w in seqs.windows(2) {
        assert_eq!(w[1].0, w[0].0 + 1, "consecutive sequence numbers");
        assert_eq!(&w[1].1, gid, "one publisher GID");
    }
}

fn check_pose_tf_and_diagnostics(r: &Value) {
    let rec = &r["received"];
    for p in rec["pose"].as_array().unwrap() {
        let m = &p["msg"];
        let t = m["sec"].as_i64().unwrap() * 1_000_000_000 + m["nanosec"].as_i64().unwrap();
        let n = nav((t - NAV_T0_NS) / 10_000_000);
        assert_eq!(
            vec(&m["position"]),
            vec![n.p_g_i[1], n.p_g_i[0], -n.p_g_i[2]]
        );
        assert_eq!(m["frame_id"], "map");
    }
    let odo_gid = &rec["odometry"][0]["attachment"]["gid"];
    assert_ne!(
        &rec["pose"][0]["attachment"]["gid"], odo_gid,
        "a GID per publisher"
    );
    for tf in rec["tf"].as_array().unwrap() {
        let t = &tf["msg"][0];
        assert_eq!(
            (t["parent"].as_str(), t["child"].as_str()),
            (Some("map"), Some("base_link"))
        );
        let ts = t["sec"].as_i64().unwrap() * 1_000_000_000 + t["nanosec"].as_i64().unwrap();
        let n = nav((ts - NAV_T0_NS) / 10_000_000);
        assert_eq!(
            vec(&t["translation"]),
            vec![n.p_g_i[1], n.p_g_i[0], -n.p_g_i[2]]
        );
    }
    let d = &rec["diagnostics"][0]["msg"][0];
    assert_eq!(d["level"], 0, "fused and fresh: OK");
    assert_eq!(d["values"]["integrity"], "fused");
    assert_eq!(d["name"], "lidar_ins: navigation");
}

/// The shipped bridge file and its mapping load; a bad file is an error naming what is wrong.
#[test]
fn the_shipped_bridge_config_loads_and_bad_ones_are_named() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/ros/bridge.toml");
    let (file, opts) = ros_bridge::load(&p).unwrap_or_else(|e| panic!("{}: {e:#}", p.display()));
    assert_eq!(file.ros.domain_id, 0);
    let topics: Vec<&str> = opts.inputs.iter().map(|i| i.topic.as_str()).collect();
    assert_eq!(
        topics,
        [
            "/imu/data",
            "/scan/right",
            "/scan/left",
            "/gnss/fix",
            "/wheel/odom",
            "/tf_static"
        ]
    );
    let dir = common::temp_dir("ros-bridge-cfg");
    let write = |name: &str, text: &str| {
        let f = dir.path().join(name);
        std::fs::write(&f, text).unwrap();
        f
    };
    let no_mapping = write("a.toml", "[ros]\ndomain_id = 1\n");
    let e = format!("{:#}", ros_bridge::load(&no_mapping).unwrap_err());
    assert!(e.contains("mapping"), "{e}");
    write("m.toml", "[[topic]]\ntopic = \"/fix\"\nrole = \"gnss\"\n[[topic]]\ntopic = \"/imu\"\nrole = \"imu\"\n");
    let no_datum = write("b.toml", "[ros]\nmapping = \"m.toml\"\n");
    let e = format!("{:#}", ros_bridge::load(&no_datum).unwrap_err());
    assert!(e.contains("'/fix'") && e.contains("[datum]"), "{e}");
    write("n.toml", "[[topic]]\ntopic = \"imu\"\nrole = \"imu\"\n");
    let relative = write("c.toml", "[ros]\nmapping = \"n.toml\"\n");
    let e = format!("{:#}", ros_bridge::load(&relative).unwrap_err());
    assert!(e.contains("'imu'") && e.contains("fully qualified"), "{e}");
    write("o.toml", "[[topic]]\ntopic = \"/imu\"\nrole = \"imu\"\n");
    let good = write("d.toml", "[ros]\nmapping = \"o.toml\"\n");
    assert!(ros_bridge::load(&good).is_ok());
    let bad_node = write("e.toml", "[ros]\nmapping = \"o.toml\"\nnode = \"a-b\"\n");
    let e = format!("{:#}", ros_bridge::load(&bad_node).unwrap_err());
    assert!(e.contains("'a-b'"), "{e}");
    let bad_extrinsics = write(
        "f.toml",
        "[ros]\nmapping = \"o.toml\"\n[ros.extrinsics.laser]\np_i_l = [0.0, 0.0, 0.0]\nq_i_l = [0.0, 0.0, 0.0, 2.0]\n",
    );
    let e = format!("{:#}", ros_bridge::load(&bad_extrinsics).unwrap_err());
    assert!(
        e.contains("[ros.extrinsics.laser]") && e.contains("q_i_l"),
        "{e}"
    );
}
