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

/// A live `run` in its own temporary folder `tmp` (TMPDIR), and its scratch folder once made.
#[allow(clippy::zombie_processes)] // the caller waits for it
fn live_run(tmp: &std::path::Path) -> (std::process::Child, std::path::PathBuf) {
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_lidar-ins"))
        .args(["run", "--scenario", "urban-canyon", "--duration-s", "120"])
        .args(["--speed", "1", "--no-viz", "--metrics", "127.0.0.1:0"])
        .args(["--listen", "tcp/127.0.0.1:0"])
        .env("TMPDIR", tmp)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    loop {
        let owned = std::fs::read_dir(tmp)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .find(|p| p.join("owner.pid").exists());
        if let Some(dir) = owned {
            return (child, dir);
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "no scratch folder");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `run` removes its scratch folder (its map copy and SQLite store) when stopped by SIGTERM,
/// and says so; the folder of a run killed outright is removed by the next run, while a folder
/// that is not a run's (no owner file) is left alone.
#[test]
fn stopped_and_killed_runs_leave_no_scratch_folders() {
    let tmp = common::temp_dir("run-scratch");
    let (child, dir) = live_run(tmp.path());
    std::thread::sleep(Duration::from_secs(2));
    let pid = child.id().to_string();
    let term = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status();
    assert!(term.unwrap().success());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "an interrupted run is not a success");
    assert!(stderr.contains("interrupted"), "{stderr}");
    assert!(!dir.exists(), "SIGTERM: {} left behind", dir.display());

    let (mut child, killed) = live_run(tmp.path());
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(killed.exists(), "SIGKILL cannot clean up");
    let foreign = tmp.path().join("lidar-ins-run-foreign");
    std::fs::create_dir(&foreign).unwrap();
    let next = lidar_ins::app::run::scratch_dir(tmp.path()).unwrap();
    assert!(!killed.exists(), "the killed run's folder is swept");
    assert!(foreign.exists(), "a folder without an owner is not ours");
    let owner = std::fs::read_to_string(next.path().join("owner.pid")).unwrap();
    assert_eq!(owner, std::process::id().to_string());
}
