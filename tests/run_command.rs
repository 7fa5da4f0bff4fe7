//! `lidar-ins run` itself (the binary, every stage in one process) gives the offline
//! trajectory: this test's Zenoh session listens, `run` connects to it, and the snapshots
//! fusion publishes are compared with the offline filter at full precision.

mod common;

use lidar_ins::msg::{decode, keys, FusionStateMsg};
use lidar_ins::replay::{run, Aiding, Row};
use lidar_ins::service::{open_session, subscribe, ZenohOpts};
use std::time::Duration;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_run_command_equals_offline() {
    let seed = common::scenario("urban-canyon", None).seed;
    let (h, recs) = common::drive("urban-canyon", 30.0, seed);
    let offline = run(&h, &recs, Aiding::GnssLidar, lidar_ins::eval::EPOCH_NS).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let session = open_session(&ZenohOpts {
        mode: lidar_ins::service::Mode::Peer,
        listen: vec![format!("tcp/127.0.0.1:{port}")],
        connect: vec![],
        ..Default::default()
    })
    .await
    .unwrap();
    let vehicle = keys::Name::vehicle("run-car").unwrap();
    let states = subscribe(&session, keys::fusion_state(&vehicle))
        .await
        .unwrap();
    let dir = common::temp_dir("run-mcap");
    let mcap = dir.path().join("run.mcap");
    let out = tokio::process::Command::new(env!("CARGO_BIN_EXE_lidar-ins"))
        .args([
            "run",
            "--scenario",
            "urban-canyon",
            "--duration-s",
            "30",
            "--workers",
            "3",
            "--vehicle",
            "run-car",
            "--no-viz",
            "--metrics",
            "127.0.0.1:0",
            "--listen",
            "tcp/127.0.0.1:0",
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
        ])
        .args(["--mcap".as_ref(), mcap.as_os_str()])
        .output();
    let out = tokio::time::timeout(Duration::from_secs(300), out)
        .await
        .expect("run timed out")
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut rows = Vec::new();
    while let Ok(Some(s)) = states.try_recv() {
        let m: FusionStateMsg = decode(&s.payload().to_bytes()).unwrap();
        let (x, p) = m.to_filter();
        rows.push(Row::of(&x, &p));
    }
    common::assert_same_trajectory(&rows, &offline.rows, "lidar-ins run");
    // --mcap: a pose per fused state and every scan (the format is checked in tests/ros_bag.rs)
    let bytes = std::fs::read(&mcap).unwrap();
    let mut counts = std::collections::BTreeMap::<String, usize>::new();
    let mut extracted_points = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == "/lines/extracted" {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            extracted_points += v["entities"][0]["lines"][0]["points"]
                .as_array()
                .unwrap()
                .len();
        }
        *counts.entry(m.channel.topic.clone()).or_default() += 1;
    }
    assert_eq!(counts["/track"], rows.len(), "{counts:?}");
    // fusion's line reports as published: one extracted and one predicted set per aided scan,
    // every line the offline filter had
    let steps = offline.lidar.len();
    assert!(steps > 100, "{steps} aided scans");
    assert_eq!(counts["/lines/extracted"], steps, "{counts:?}");
    assert_eq!(counts["/lines/predicted"], steps, "{counts:?}");
    let offline_lines: usize = offline.lidar.iter().map(|s| s.lines.len()).sum();
    assert_eq!(extracted_points, 2 * offline_lines);
    let scans = recs
        .iter()
        .filter(|r| matches!(r, lidar_ins::log::Record::Scan { .. }))
        .count();
    let recorded: usize = h
        .lidars
        .iter()
        .map(|l| counts[&format!("/scan/{}", l.name)])
        .sum();
    assert_eq!(recorded, scans, "{counts:?}");
    // the summary the newcomer sees
    let summary = String::from_utf8_lossy(&out.stdout);
    assert!(summary.contains("NEES position"), "{summary}");
    session.close().await.unwrap();
}
