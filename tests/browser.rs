//! The live view in a real headless Chromium (Debian's, driven by playwright-core; `.ci/run`
//! installs both): `lidar-ins run` on a short live drive, the page opened, and from the page
//! itself: the LIDAR view holds the scan's returns, extracted and predicted lines, and the time
//! plots advance. Every line the page drew is a line the extractor published for that scan (the
//! test listens to the same Zenoh session). The screenshot is kept in
//! `target/test-artifacts/live-view.png`.

mod common;

use lidar_ins::msg::keys::{self, Name};
use lidar_ins::msg::{decode, LinesMsg};
use lidar_ins::service::{open_session, subscribe, ZenohOpts};
use std::collections::HashMap;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn live_view_in_headless_chromium() {
    let chromium = std::env::var("CHROMIUM").unwrap_or("/usr/bin/chromium".into());
    assert!(
        std::path::Path::new(&chromium).exists(),
        "{chromium} missing: .ci/run installs Debian's chromium"
    );
    assert!(
        std::path::Path::new(&format!(
            "{ROOT}/tests/browser/node_modules/playwright-core"
        ))
        .exists(),
        "playwright-core missing: .ci/run runs npm ci in tests/browser"
    );
    let (http, zport) = (common::free_port(), common::free_port());
    let run = Command::new(env!("CARGO_BIN_EXE_lidar-ins"))
        .args([
            "run",
            "--scenario",
            "urban-canyon",
            "--duration-s",
            "60",
            "--speed",
            "2",
            "--vehicle",
            "browser-car",
            "--metrics",
            &format!("127.0.0.1:{http}"),
            "--listen",
            &format!("tcp/127.0.0.1:{zport}"),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    struct Kill(std::process::Child);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let _run = Kill(run);
    // what the service publishes, from its own session
    let session = open_session(&ZenohOpts {
        mode: lidar_ins::service::Mode::Peer,
        listen: vec![],
        connect: vec![format!("tcp/127.0.0.1:{zport}")],
        ..Default::default()
    })
    .await
    .unwrap();
    let vehicle = Name::vehicle("browser-car").unwrap();
    let lines = subscribe(&session, keys::lines_all(&vehicle))
        .await
        .unwrap();
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", http)).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the page never came up"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let out_dir = format!("{ROOT}/target/test-artifacts");
    std::fs::create_dir_all(&out_dir).unwrap();
    let shot = format!("{out_dir}/live-view.png");
    let check = tokio::process::Command::new("node")
        .arg(format!("{ROOT}/tests/browser/check.mjs"))
        .arg(format!("http://127.0.0.1:{http}/"))
        .arg(&shot)
        .env("CHROMIUM", &chromium)
        .output()
        .await
        .unwrap();
    assert!(
        check.status.success(),
        "browser check failed: {}",
        String::from_utf8_lossy(&check.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&check.stdout).unwrap();
    eprintln!("page: {report:#}");
    let (before, after) = (&report["before"], &report["after"]);
    assert_eq!(report["errors"].as_array().unwrap().len(), 0, "page errors");
    let drawn = &after["drawn"];
    assert!(drawn["points"].as_u64().unwrap() > 50, "returns drawn");
    assert!(
        drawn["lines"].as_u64().unwrap() >= 1,
        "an extracted line drawn"
    );
    assert!(
        drawn["predictions"].as_u64().unwrap() >= 1,
        "a predicted line drawn"
    );
    assert!(
        after["mapPlanes"].as_u64().unwrap() > 0,
        "map planes on the top-down view"
    );
    assert!(
        after["plotTime"].as_f64().unwrap() > before["plotTime"].as_f64().unwrap(),
        "the time plots advance"
    );
    assert!(after["residuals"].as_u64().unwrap() > before["residuals"].as_u64().unwrap());
    assert!(
        after["frames"].as_u64().unwrap() >= before["frames"].as_u64().unwrap() + 20,
        "≥ 10 Hz"
    );
    // a line drawn is a line published: the drawn scan's lines are the extractor's, one for one
    let mut published: HashMap<(String, i64), LinesMsg> = HashMap::new();
    while let Ok(Some(s)) = lines.try_recv() {
        if let Ok(m) = decode::<LinesMsg>(&s.payload().to_bytes()) {
            published.insert((m.sensor.clone(), m.t_ns), m);
        }
    }
    let key = (
        drawn["sensor"].as_str().unwrap().to_string(),
        drawn["t_ns"].as_i64().unwrap(),
    );
    let m = published
        .get(&key)
        .expect("the drawn scan's lines were published");
    let list = drawn["lineList"].as_array().unwrap();
    assert_eq!(list.len(), m.lines.len());
    for (d, l) in list.iter().zip(&m.lines) {
        assert!((d["phi"].as_f64().unwrap() - l.phi).abs() < 1e-12);
        assert!((d["rho"].as_f64().unwrap() - l.rho).abs() < 1e-12);
    }
    assert!(
        std::fs::metadata(&shot).unwrap().len() > 10_000,
        "screenshot saved"
    );
    session.close().await.unwrap();
}
