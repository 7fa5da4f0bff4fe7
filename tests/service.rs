//! The stages over real Zenoh sessions (peer on loopback, scouting off), in one process: the
//! same log gives the same trajectory offline and through the pipeline, with one and with three
//! extractor workers, with the map from the map server; injected delay and reordering within
//! the window change nothing; malformed payloads on every input are survived and counted; a
//! map update reaches fusion within a second.

mod common;

use lidar_ins::log::{Header, Record};
use lidar_ins::msg::keys::{self, Name};
use lidar_ins::replay::{run, Aiding, RunOutput};
use lidar_ins::service::map_client::MapSource;
use lidar_ins::service::telemetry::Telemetry;
use lidar_ins::service::{open_session, run_pipeline, Pace, PipelineOpts, ZenohOpts};

fn city(duration_s: f64) -> (Header, Vec<Record>) {
    // two LIDARs at 20 Hz through a city: many scans in flight, finishing out of order
    common::drive("urban-canyon", duration_s, 11)
}

fn assert_same(rows: &[lidar_ins::replay::Row], offline: &RunOutput, what: &str) {
    common::assert_same_trajectory(rows, &offline.rows, what);
}

/// The pipeline over `recs`, failing the test if it takes more than 300 s.
async fn pipeline_within_300_s(
    session: &zenoh::Session,
    tel: &Telemetry,
    vehicle: &Name,
    h: &Header,
    recs: &[Record],
    opts: &PipelineOpts,
) -> lidar_ins::service::PipelineOutput {
    tokio::time::timeout(
        std::time::Duration::from_secs(300),
        run_pipeline(session, tel, vehicle, h, recs, opts),
    )
    .await
    .expect("pipeline timed out")
    .unwrap()
}

/// A map server's SQLite store seeded with the vehicle's map, and the folder holding both
/// (removed when dropped).
fn map_file(
    h: &Header,
    tag: &str,
) -> (lidar_ins::service::map_server::MapServe, tempfile::TempDir) {
    let dir = common::temp_dir(tag);
    let p = dir.path().join("map.json");
    lidar_ins::map::store::MapStore::create(&p, h.map.clone()).unwrap();
    (lidar_ins::app::run::seeded_store(dir.path(), p), dir)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pipeline_equals_offline_with_one_and_three_workers() {
    let (h, recs) = city(45.0);
    let offline = run(&h, &recs, Aiding::GnssLidar, 100_000_000).unwrap();
    assert!(offline.counts.lidar_applied > 3);
    let vehicle = Name::vehicle("test-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    for workers in [1u32, 3] {
        let mut opts = PipelineOpts::paced(workers, 300_000_000, 100_000_000);
        // the map from a map server in the process, the propagator beside fusion
        let (map, _dir) = map_file(&h, &format!("w{workers}"));
        opts.map_server = Some(map);
        opts.fusion.map = MapSource::Remote {
            radius_m: 3000.0,
            refresh_m: 1000.0,
        };
        opts.propagator = true;
        let tel = Telemetry::new();
        let out = pipeline_within_300_s(&session, &tel, &vehicle, &h, &recs, &opts).await;
        assert_same(&out.rows, &offline, &format!("{workers} workers"));
        assert_eq!(out.fusion.engine.late_dropped, 0);
        assert!(tel
            .render()
            .contains("lins_propagator_rebases_total{outcome=\"applied\"}"));
    }
    session.close().await.unwrap();
}

/// Wheel speed travels as `OdomMsg` and fusion applies it and the rear axle's NHC as the
/// offline replay does with `gnss+lidar+odo+nhc`: the same trajectory through the pipeline.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wheel_speed_and_nhc_through_the_pipeline_equal_offline() {
    let (h, recs) = city(30.0);
    assert!(recs.iter().any(|r| matches!(r, Record::Odom(_))));
    let offline = run(&h, &recs, Aiding::All, 100_000_000).unwrap();
    assert!(offline.counts.odometry_applied > 100 && offline.counts.nhc_applied > 100);
    let vehicle = Name::vehicle("odo-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    let mut opts = PipelineOpts::paced(2, 300_000_000, 100_000_000);
    opts.fusion.aiding = Aiding::All;
    let tel = Telemetry::new();
    let out = pipeline_within_300_s(&session, &tel, &vehicle, &h, &recs, &opts).await;
    let odom_records = recs.iter().filter(|r| matches!(r, Record::Odom(_))).count();
    assert_eq!(
        out.fusion.odom as usize, odom_records,
        "every wheel-speed sample received"
    );
    assert_eq!(
        out.fusion.engine.odometry_applied,
        offline.counts.odometry_applied
    );
    assert_eq!(out.fusion.engine.nhc_applied, offline.counts.nhc_applied);
    assert_same(&out.rows, &offline, "odo+nhc");
    session.close().await.unwrap();
}

/// Live at 4× real time with every extractor output held back by up to 60 ms (240 ms of
/// vehicle time at 4×) and so reordered: inside the 600 ms window, nothing changes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn delay_and_reordering_within_the_window_change_nothing() {
    let (h, recs) = city(12.0);
    let offline = run(&h, &recs, Aiding::GnssLidar, 100_000_000).unwrap();
    let vehicle = Name::vehicle("delayed-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    let mut opts = PipelineOpts::paced(2, 600_000_000, 100_000_000);
    opts.pace = Pace::Live { speed: 4.0 };
    opts.inject = lidar_ins::service::extractor::InjectDelay {
        max_delay_ms: 60,
        seed: 5,
    };
    let tel = Telemetry::new();
    let out = run_pipeline(&session, &tel, &vehicle, &h, &recs, &opts)
        .await
        .unwrap();
    assert_eq!(out.fusion.engine.late_dropped, 0);
    assert_same(&out.rows, &offline, "delayed");
    session.close().await.unwrap();
}

/// Garbage (undecodable bytes, a wrong schema version, decodable but invalid values) on every
/// input key of every stage while a paced replay runs: each is counted by its stage, and the
/// trajectory is still exactly the offline one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_payloads_on_every_input_are_counted_and_change_nothing() {
    use lidar_ins::msg::{encode, GnssMsg, ImuMsg, MapUpdateAck};
    let (h, recs) = city(40.0);
    let offline = run(&h, &recs, Aiding::GnssLidar, 100_000_000).unwrap();
    let vehicle = Name::vehicle("fuzzed-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    let mut opts = PipelineOpts::paced(2, 300_000_000, 100_000_000);
    let (map, _dir) = map_file(&h, "fuzz");
    opts.map_server = Some(map);
    opts.fusion.map = MapSource::Remote {
        radius_m: 3000.0,
        refresh_m: 1000.0,
    };
    opts.propagator = true;
    let tel = Telemetry::new();
    let sensor = Name::new(&h.lidars[0].name).unwrap();
    let garbage: Vec<Vec<u8>> = vec![
        vec![],
        vec![0xff; 7],
        // another schema version
        {
            let mut b = encode(&0u8);
            b[0] = 99;
            b
        },
        // decodes, but invalid
        encode(&ImuMsg {
            t_ns: 1,
            gyro: [f64::NAN, 0.0, 0.0],
            accel: [0.0; 3],
        }),
        encode(&GnssMsg {
            t_ns: 1,
            p_g_ant: [f64::INFINITY, 0.0, 0.0],
            sigma_h: -1.0,
            sigma_v: 1.0,
        }),
    ];
    let inputs = vec![
        keys::imu(&vehicle),
        keys::gnss(&vehicle),
        keys::odom(&vehicle),
        keys::lines(&vehicle, &sensor),
        keys::scan(&vehicle, &sensor, 0),
        keys::scan(&vehicle, &sensor, 1),
        keys::control(&vehicle),
        keys::fusion_state(&vehicle),
        keys::map_notices(),
    ];
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    // sprays every input, round after round, until the pipeline is done
    let spray = {
        let (session, garbage, done) = (session.clone(), garbage.clone(), done.clone());
        tokio::spawn(async move {
            tokio::time::sleep(std::time::Duration::from_millis(300)).await;
            let mut acks = Vec::new();
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                for k in &inputs {
                    for g in &garbage {
                        session.put(k, g.clone()).await.unwrap();
                    }
                }
                for g in &garbage {
                    let r = session
                        .get(keys::map_update())
                        .payload(g.clone())
                        .await
                        .unwrap();
                    if let Ok(reply) = r.recv_async().await {
                        let s = reply.result().unwrap();
                        acks.push(
                            lidar_ins::msg::decode::<MapUpdateAck>(&s.payload().to_bytes())
                                .unwrap(),
                        );
                    }
                    let r = session
                        .get(keys::map_query())
                        .payload(g.clone())
                        .await
                        .unwrap();
                    while r.recv_async().await.is_ok() {}
                }
                tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            }
            acks
        })
    };
    let out = run_pipeline(&session, &tel, &vehicle, &h, &recs, &opts)
        .await
        .unwrap();
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    let acks = spray.await.unwrap();
    assert_same(&out.rows, &offline, "under garbage");
    assert!(acks.len() >= garbage.len(), "{} acks", acks.len());
    assert!(acks
        .iter()
        .all(|a| matches!(a, MapUpdateAck::Rejected { .. })));
    for (stage, input) in [
        ("fusion", "imu"),
        ("fusion", "gnss"),
        ("fusion", "odom"),
        ("fusion", "lines"),
        ("fusion", "control"),
        ("fusion", "map_notices"),
        ("extractor-0", "scan"),
        ("extractor-1", "scan"),
        ("propagator", "imu"),
        ("propagator", "fusion_state"),
        ("map-server", "map_update"),
        ("map-server", "map_query"),
    ] {
        let n = tel.rejected_count(stage, input);
        assert!(n >= garbage.len() as u64, "{stage} {input}: {n} rejected");
    }
    for reason in ["malformed", "version", "invalid"] {
        let n = tel
            .io
            .rejected
            .with_label_values(&["fusion", "imu", reason])
            .get();
        assert!(n >= 1, "{reason}: {n}");
    }
    session.close().await.unwrap();
}
fn gauge(tel: &Telemetry, name: &str) -> Option<f64> {
    tel.render().lines().find_map(|l| {
        l.strip_prefix(&format!("{name} "))
            .map(|v| v.parse().unwrap())
    })
}

/// A fleet map update sent while the vehicle drives (live, real time) is in fusion's map
/// within one second of its acknowledgement.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_map_update_while_driving_is_used_within_a_second() {
    use lidar_ins::msg::{MapOp, MapUpdate, MapUpdateAck};
    let (h, recs) = city(6.0);
    let vehicle = Name::vehicle("updated-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    let mut opts = PipelineOpts::paced(1, 300_000_000, 100_000_000);
    opts.pace = Pace::Live { speed: 1.0 };
    let (map, _dir) = map_file(&h, "update");
    opts.map_server = Some(map);
    opts.fusion.map = MapSource::Remote {
        radius_m: 3000.0,
        refresh_m: 1000.0,
    };
    let tel = Telemetry::new();
    // a new façade near the start, and a change to the nearest existing one
    let mut added = h.map[0];
    added.id = h.map.iter().map(|p| p.id).max().unwrap() + 1;
    let mut changed = h.map[1];
    changed.d += 0.05;
    let sender = {
        let (session, tel) = (session.clone(), tel.clone());
        tokio::spawn(async move {
            // wait until fusion has the map and is driving
            while tel
                .health()
                .get("fusion")
                .is_none_or(|h| h.status != lidar_ins::service::telemetry::HealthStatus::Ok)
            {
                tokio::time::sleep(std::time::Duration::from_millis(20)).await;
            }
            tokio::time::sleep(std::time::Duration::from_secs(2)).await;
            let planes_before = gauge(&tel, "lins_fusion_map_planes").unwrap();
            let up = MapUpdate {
                id: "drive-1".into(),
                sender: "test".into(),
                comment: String::new(),
                expected_tiles: vec![],
                ops: vec![MapOp::Add(added), MapOp::Change(changed)],
            };
            let wait = std::time::Duration::from_secs(5);
            let send = |up: MapUpdate| {
                let session = session.clone();
                async move {
                    lidar_ins::service::map_server::send_update(&session, &up, wait)
                        .await
                        .unwrap()
                }
            };
            let ack = send(up.clone()).await;
            let MapUpdateAck::Applied { version: 1, tiles } = &ack else {
                panic!("{ack:?}")
            };
            let acked = std::time::Instant::now();
            // a second update against the old versions (another id) conflicts, names the
            // tiles and changes nothing
            let stale = send(MapUpdate {
                id: "drive-2".into(),
                ..up.clone()
            })
            .await;
            assert_eq!(
                stale,
                MapUpdateAck::Conflict {
                    tiles: tiles.clone()
                }
            );
            while gauge(&tel, "lins_fusion_map_version") != Some(1.0) {
                assert!(
                    acked.elapsed().as_secs_f64() < 1.0,
                    "fusion still on the old map"
                );
                tokio::time::sleep(std::time::Duration::from_millis(5)).await;
            }
            let used_after = acked.elapsed().as_secs_f64();
            assert_eq!(
                gauge(&tel, "lins_fusion_map_planes"),
                Some(planes_before + 1.0)
            );
            used_after
        })
    };
    let out = run_pipeline(&session, &tel, &vehicle, &h, &recs, &opts)
        .await
        .unwrap();
    let used_after = tokio::time::timeout(std::time::Duration::from_secs(10), sender)
        .await
        .expect("the update never reached fusion")
        .unwrap();
    eprintln!(
        "map update in use {:.0} ms after its acknowledgement",
        used_after * 1e3
    );
    assert_eq!(out.fusion.map_version, 1);
    session.close().await.unwrap();
}
