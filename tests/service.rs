//! The stages over real Zenoh sessions (peer on loopback, scouting off), in one process: the
//! same log gives the same trajectory offline and through the pipeline, with one and with three
//! extractor workers, with the map from the map server; injected delay and reordering within
//! the window change nothing; malformed payloads on every input are survived and counted; a
//! map update reaches fusion within a second; GNSS fixes lost on the way are counted.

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
        // the source numbers its fixes 1, 2, …: all arrive, none counted missing
        let fixes = recs.iter().filter(|r| matches!(r, Record::Gnss(_))).count();
        assert_eq!(
            (out.fusion.gnss, out.fusion.gnss_missing),
            (fixes as u64, 0)
        );
        assert!(tel
            .render()
            .contains("lins_propagator_rebases_total{outcome=\"applied\"}"));
    }
    session.close().await.unwrap();
}

/// An IMU gap longer than the filter bridges (the IMU's computer cut off from fusion's) with
/// no state to resume from: fusion publishes nothing past the gap (offline stops there too),
/// and its `/health` says degraded and why for as long as it is stuck, not its last status.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_imu_gap_fusion_cannot_cross_is_reported_in_its_health() {
    use lidar_ins::service::telemetry::HealthStatus;
    let (h, mut recs) = city(20.0);
    let gap = 8_000_000_000..11_000_000_000;
    // everything from the cut-off computer: IMU, scans, GNSS (measurements inside a gap would
    // let the filter step across it on interpolated samples)
    recs.retain(|r| matches!(r, Record::Truth(_)) || !gap.contains(&r.t_ns()));
    let offline = run(&h, &recs, Aiding::GnssLidar, 100_000_000).unwrap();
    let last = offline.rows.last().unwrap().t_ns;
    assert!(last < gap.start, "offline stops at the gap: {last}");
    let vehicle = Name::vehicle("gap-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    let opts = PipelineOpts::paced(1, 300_000_000, 100_000_000);
    let tel = Telemetry::new();
    let (watch_tel, (stop_tx, mut stop)) = (tel.clone(), tokio::sync::oneshot::channel::<()>());
    let watcher = tokio::spawn(async move {
        let mut seen = Vec::<(HealthStatus, String)>::new();
        while stop.try_recv().is_err() {
            if let Some(f) = watch_tel.health().get("fusion") {
                if seen.last() != Some(&(f.status, f.detail.clone())) {
                    seen.push((f.status, f.detail.clone()));
                }
            }
            tokio::time::sleep(std::time::Duration::from_millis(5)).await;
        }
        seen
    });
    let out = pipeline_within_300_s(&session, &tel, &vehicle, &h, &recs, &opts).await;
    let _ = stop_tx.send(());
    let seen = watcher.await.unwrap();
    assert_same(&out.rows, &offline, "up to the gap");
    let stuck: Vec<_> = seen
        .iter()
        .filter(|(st, d)| *st == HealthStatus::Degraded && d.starts_with("IMU gap of "))
        .collect();
    assert!(
        stuck.iter().any(|(_, d)| d.contains("resume is off")),
        "{seen:?}"
    );
    println!(
        "fusion's health while stuck, first and last: {:?} … {:?}",
        stuck.first(),
        stuck.last()
    );
    session.close().await.unwrap();
}

/// Sweeping scanners: the beam timing travels on `ScanMsg` and `LinesMsg.sweep`, and fusion's
/// deskew gives the same trajectory through the pipeline as offline (not the one without it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sweeping_scanners_deskewed_through_the_pipeline_equal_offline() {
    let (h, recs) = common::drive("urban-canyon-sweep", 30.0, 11);
    let offline = run(&h, &recs, Aiding::GnssLidar, 100_000_000).unwrap();
    let mut h_off = h.clone();
    h_off.filter.deskew = lidar_ins::fusion::deskew::Deskew::Off;
    let off = run(&h_off, &recs, Aiding::GnssLidar, 100_000_000).unwrap();
    let last = |o: &RunOutput| o.rows.last().unwrap().p_g_i;
    assert!(
        (last(&offline) - last(&off)).norm() > 1e-6,
        "deskew changes nothing"
    );
    let vehicle = Name::vehicle("sweep-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    let opts = PipelineOpts::paced(2, 300_000_000, 100_000_000);
    let tel = Telemetry::new();
    let out = pipeline_within_300_s(&session, &tel, &vehicle, &h, &recs, &opts).await;
    assert_same(&out.rows, &offline, "sweeping scanners, 2 workers");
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
    // long enough that the spray overlaps the stages: the source starts as soon as they are
    // alive (no fixed wait), and a 40 s drive was over before the first round
    let (h, recs) = city(120.0);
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
            seq: 1,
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
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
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
/// A σ_R configured at half the scanners' (2 cm) is reported in `/metrics` by the extractor
/// stage: the model in use (the configured 1 cm), the fits' σ_R and their ratio beyond 1.25.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_configured_range_noise_shows_in_the_metrics() {
    let (mut h, recs) = city(30.0);
    for l in &mut h.lidars {
        l.extractor.sigma_range_m = 0.01;
    }
    let vehicle = Name::vehicle("noise-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    let opts = PipelineOpts::paced(1, 300_000_000, 100_000_000);
    let tel = Telemetry::new();
    pipeline_within_300_s(&session, &tel, &vehicle, &h, &recs, &opts).await;
    let text = tel.render();
    let value = |prefix: &str| -> f64 {
        let line = text.lines().find(|l| l.starts_with(prefix));
        let line = line.unwrap_or_else(|| panic!("no {prefix} in\n{text}"));
        line.rsplit(' ').next().unwrap().parse().unwrap()
    };
    let sel = r#"{sensor="right",stage="extractor-0"}"#;
    let used =
        value(r#"lins_extractor_sigma_range_m{octave_m="0",sensor="right",stage="extractor-0"}"#);
    let fitted = value(&format!("lins_extractor_sigma_range_fitted_m{sel}"));
    let ratio = value(&format!("lins_extractor_noise_mismatch{sel}"));
    assert!((used - 0.01).abs() < 1e-12, "in use {used}");
    assert!((fitted / 0.02 - 1.0).abs() < 0.15, "fitted {fitted}");
    assert!(ratio > 1.25, "fitted over configured {ratio}");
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

/// Issue 10 §1 live: a drive whose description has no initial state (the scenario's
/// `init = "self"`) self-initializes in the pipeline — standstill levelling, then GNSS heading —
/// publishes no state before it has one, and gives exactly the offline navigator's trajectory
/// and integrity at every snapshot.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_without_an_initial_state_self_initializes_live_as_offline() {
    use lidar_ins::fusion::init::InitMode;
    use lidar_ins::fusion::navigator::{status_at, NavEvent, StartedBy};
    use lidar_ins::msg::Integrity;
    let mut sc = common::scenario("urban-canyon", Some(40.0));
    sc.init.mode = InitMode::SelfAlign;
    let (h, recs) = lidar_ins::sim::sensors::simulate(
        &sc,
        21,
        lidar_ins::sim::sensors::ScanPolicy::AidingOnly,
        10.0,
    )
    .unwrap();
    assert!(h.init_state.is_none(), "no truth in the input");
    let offline = run(&h, &recs, Aiding::GnssLidar, 100_000_000).unwrap();
    let Some(NavEvent::Started {
        t_ns: started,
        by: StartedBy::GnssAlignment,
        ..
    }) = offline.events.first().cloned()
    else {
        panic!("offline: {:?}", offline.events.first())
    };
    let vehicle = Name::vehicle("self-init-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    let mut opts = PipelineOpts::paced(2, 300_000_000, 100_000_000);
    opts.propagator = true;
    let tel = Telemetry::new();
    let out = pipeline_within_300_s(&session, &tel, &vehicle, &h, &recs, &opts).await;
    assert_same(&out.rows, &offline, "self-initialized");
    assert!(out.rows.len() > 100, "{} snapshots", out.rows.len());
    assert!(
        out.rows[0].t_ns >= started,
        "a state before the alignment: {} < {started}",
        out.rows[0].t_ns
    );
    for (r, i) in out.rows.iter().zip(&out.integrity) {
        let want = Integrity::from(status_at(&offline.events, r.t_ns));
        assert_eq!(*i, want, "integrity at {} ns", r.t_ns);
    }
    assert!(out.integrity.contains(&Integrity::Fused));
    eprintln!(
        "self-initialized at {:.2} s; {} snapshots, first at {:.2} s, equal to offline",
        lidar_ins::conventions::ns_to_s(started),
        out.rows.len(),
        lidar_ins::conventions::ns_to_s(out.rows[0].t_ns)
    );
    session.close().await.unwrap();
}

/// The ids of the façades within `radius_m` of the truth at `at_s` (a block).
fn block(h: &Header, recs: &[Record], at_s: f64, radius_m: f64) -> Vec<u32> {
    let t = lidar_ins::conventions::s_to_ns(at_s);
    let p = recs
        .iter()
        .find_map(|r| match r {
            Record::Truth(x) if x.t_ns >= t => Some(x.p_g_i),
            _ => None,
        })
        .expect("truth at the block");
    let mut moved = Vec::new();
    for pl in &h.map {
        let c = pl.extent.center();
        if pl.vertical && ((c - p).xy().norm() < radius_m) {
            moved.push(pl.id);
        }
    }
    moved
}

/// Issue 10 §5 live: the map is wrong for a block (its façades 3 m off). Through the pipeline
/// (re-initialization on `lost` switched on by the `[fusion]` section of a stage config) the
/// status turns `lost` within 5 s of the LIDAR seeing only the wrong block, on `NavMsg`, in
/// fusion's `/health` and on the metrics, then returns to `fused` after it; trajectory and
/// integrity equal the offline navigator's with the same configuration.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_map_block_turns_lost_live_and_recovers() {
    use lidar_ins::conventions::ns_to_s;
    use lidar_ins::fusion::navigator::status_at;
    use lidar_ins::msg::{decode, Integrity, NavMsg};
    let (mut h, recs) = city(60.0);
    let moved = block(&h, &recs, 30.0, 70.0);
    assert!(moved.len() >= 4, "{} planes in the block", moved.len());
    for pl in h.map.iter_mut().filter(|p| moved.contains(&p.id)) {
        pl.d += 3.0;
        pl.extent.origin += pl.normal * 3.0;
    }
    let cfg: lidar_ins::service::config::StageConfig = toml::from_str(
        "vehicle = \"wrong-map-car\"\n[fusion]\nreinit_on_lost = true\nmap = \"description\"",
    )
    .unwrap();
    let mut opts = PipelineOpts::paced(2, 300_000_000, 100_000_000);
    opts.fusion = cfg.fusion.opts().unwrap();
    opts.fusion.aiding = Aiding::GnssLidar;
    opts.fusion.snapshot_every_ns = 100_000_000;
    opts.fusion.resume = false;
    assert!(opts.fusion.navigator.reinit_on_lost);
    opts.propagator = true;
    let mut runner = lidar_ins::replay::Runner::with_config(
        &h,
        Aiding::GnssLidar,
        100_000_000,
        &opts.fusion.navigator,
        false,
        None,
    )
    .unwrap();
    for r in &recs {
        runner.push(r);
    }
    let offline = runner.finish();
    // when the LIDAR sees only the wrong block: every plane it predicts is a moved one
    let inside = |s: &lidar_ins::replay::LidarStep| {
        !s.report.predictions.is_empty()
            && s.report.predictions.iter().all(|p| moved.contains(&p.0))
    };
    let entered = offline
        .lidar
        .iter()
        .find(|s| inside(s))
        .expect("never in the block")
        .t_ns;
    let vehicle = Name::vehicle("wrong-map-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    let navs = lidar_ins::service::subscribe(&session, keys::nav(&vehicle))
        .await
        .unwrap();
    let tel = Telemetry::new();
    let http = lidar_ins::service::telemetry::serve(
        "127.0.0.1:0",
        lidar_ins::service::telemetry::HttpAccess { token: None },
        tel.clone(),
        None,
    )
    .await
    .unwrap();
    // `/health` over HTTP as the drive goes: each distinct (code, fusion's entry)
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let watcher = {
        let done = done.clone();
        tokio::spawn(async move {
            let mut seen: Vec<(u16, String)> = Vec::new();
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                let got = http_get(http, "/health").await;
                if seen.last() != Some(&got) {
                    seen.push(got);
                }
                tokio::time::sleep(std::time::Duration::from_millis(1)).await;
            }
            seen
        })
    };
    let out = pipeline_within_300_s(&session, &tel, &vehicle, &h, &recs, &opts).await;
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    assert_same(&out.rows, &offline, "wrong block");
    let status: Vec<(f64, Integrity)> = out
        .rows
        .iter()
        .zip(&out.integrity)
        .map(|(r, i)| (ns_to_s(r.t_ns), *i))
        .collect();
    for (r, i) in out.rows.iter().zip(&out.integrity) {
        assert_eq!(*i, Integrity::from(status_at(&offline.events, r.t_ns)));
    }
    let t_in = ns_to_s(entered);
    assert!(
        status
            .iter()
            .all(|(t, i)| *t >= t_in || *i != Integrity::Lost),
        "a false alarm before the block"
    );
    let lost = status
        .iter()
        .find(|(_, i)| *i == Integrity::Lost)
        .map(|s| s.0)
        .expect("never lost");
    assert!(
        lost <= t_in + 5.0,
        "in the block at {t_in:.1} s, lost at {lost:.1} s"
    );
    let fused_again = status
        .iter()
        .find(|(t, i)| *t > lost && *i == Integrity::Fused)
        .map(|s| s.0)
        .expect("never fused again");
    // on the propagator's NavMsg too
    let mut nav_lost = 0;
    while let Ok(Some(s)) = navs.try_recv() {
        if let Ok(m) = decode::<NavMsg>(&s.payload().to_bytes()) {
            nav_lost += (m.integrity == Integrity::Lost) as u32;
        }
    }
    assert!(nav_lost > 0, "no NavMsg said lost");
    let seen = watcher.await.unwrap();
    assert!(
        seen.iter()
            .any(|(code, body)| *code == 503 && body.contains("integrity lost")),
        "{seen:?}"
    );
    assert!(
        seen.iter()
            .any(|(code, body)| *code == 200 && body.contains("integrity fused")),
        "{seen:?}"
    );
    // the error against the truth once fused again (the map search re-initialized on the
    // wrong façades; GNSS brings it back)
    let run = lidar_ins::replay::RunOutput {
        rows: out.rows.clone(),
        ..Default::default()
    };
    let err = lidar_ins::eval::score(&h, &recs, &run);
    let horizontal = |from: f64, to: f64| {
        err.iter()
            .filter(|e| (from..to).contains(&ns_to_s(e.t_ns)))
            .map(|e| (e.lateral.powi(2) + e.along.powi(2)).sqrt())
            .fold(0.0, f64::max)
    };
    let (in_block, last_10_s) = (horizontal(lost, fused_again + 5.0), horizontal(50.0, 61.0));
    assert!(
        last_10_s < 1.0,
        "{last_10_s:.2} m at the end; events {:?}",
        offline.events
    );
    let metrics = tel.render();
    assert!(metrics.contains("lins_nav_integrity_transitions_total{stage=\"fusion\",to=\"lost\"}"));
    eprintln!(
        "wrong block: LIDAR in it at {t_in:.1} s, lost at {lost:.1} s, fused again at \
         {fused_again:.1} s; {nav_lost} NavMsg said lost; max horizontal error {in_block:.2} m \
         from lost to 5 s after fused, {last_10_s:.2} m in the last 10 s; /health seen {}; \
         GNSS rejected {}; events {:?}",
        seen.len(),
        offline.counts.gnss_rejected,
        offline.events
    );
    session.close().await.unwrap();
}

/// `GET path` over HTTP/1.1: the status code and the body.
async fn http_get(addr: std::net::SocketAddr, path: &str) -> (u16, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut c = tokio::net::TcpStream::connect(addr).await.unwrap();
    let req = format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n");
    c.write_all(req.as_bytes()).await.unwrap();
    let mut buf = Vec::new();
    c.read_to_end(&mut buf).await.unwrap();
    let text = String::from_utf8_lossy(&buf).to_string();
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text.split("\r\n\r\n").nth(1).unwrap_or("").to_string();
    (code, body)
}

/// GNSS fixes lost on the way are counted at fusion by their `seq` (issue 15: every message
/// accounted for): fixes numbered as the source numbers them, over a 10 s outage (no fix
/// published, so no number skipped), four of them dropped before fusion, one repeated and one
/// sent again late: 4 counted missing, in `FusionCounts` and the metric, none for the rest.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lost_gnss_fixes_are_counted_and_an_outage_is_not() {
    use lidar_ins::msg::{encode, ControlMsg, GnssMsg, ImuMsg};
    let (h, mut recs) = city(30.0);
    let outage = 10_000_000_000..20_000_000_000;
    recs.retain(|r| !(matches!(r, Record::Gnss(_)) && outage.contains(&r.t_ns())));
    let vehicle = Name::vehicle("lossy-gnss-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    let tel = Telemetry::new();
    let (stop_tx, stop) = tokio::sync::watch::channel(false);
    let ctx = lidar_ins::service::Ctx {
        session: session.clone(),
        vehicle: vehicle.clone(),
        telemetry: tel.clone(),
        stop,
    };
    let opts = PipelineOpts::paced(1, 300_000_000, 100_000_000).fusion;
    let fusion = tokio::spawn(lidar_ins::service::fusion::run(ctx, h.clone(), opts));
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    let put = |key: String, bytes: Vec<u8>| {
        let session = session.clone();
        async move { session.put(key, bytes).await.unwrap() }
    };
    // fix 1 must arrive (none before the first is counted), the last too (nor after the last)
    let lost = [2u64, 5, 6, 15];
    let mut fixes: Vec<GnssMsg> = Vec::new();
    for r in &recs {
        match r {
            Record::Imu(s) => put(keys::imu(&vehicle), encode(&ImuMsg::from(s))).await,
            Record::Gnss(g) => {
                let m = GnssMsg::from_fix(g, fixes.len() as u64 + 1);
                fixes.push(m);
                if !lost.contains(&m.seq) {
                    put(keys::gnss(&vehicle), encode(&m)).await;
                }
                if m.seq == 8 {
                    put(keys::gnss(&vehicle), encode(&m)).await;
                    put(keys::gnss(&vehicle), encode(&fixes[3])).await;
                }
            }
            _ => {}
        }
    }
    let across = |w: &[GnssMsg]| w[0].t_ns < outage.start && w[1].t_ns >= outage.end;
    assert!(
        fixes.len() > 16 && fixes.windows(2).any(across),
        "{} fixes, the outage between two consecutive numbers",
        fixes.len()
    );
    put(keys::control(&vehicle), encode(&ControlMsg::EndOfLog)).await;
    let counts = tokio::time::timeout(std::time::Duration::from_secs(120), fusion)
        .await
        .expect("fusion finishes within 120 s")
        .unwrap()
        .unwrap();
    let _ = stop_tx.send(true);
    let sent = (fixes.len() - lost.len()) as u64;
    assert_eq!(
        counts.gnss,
        sent + 2,
        "arrived: the sent, the repeated, the late"
    );
    assert_eq!(counts.gnss_missing, lost.len() as u64, "{counts:?}");
    let metric = tel.io.missing.with_label_values(&["fusion", "gnss"]).get();
    assert_eq!(metric, lost.len() as u64, "lins_messages_missing_total");
    println!(
        "GNSS: {} numbered over the outage, {sent} sent (+ 1 repeated, 1 late), {} arrived, \
         {} counted missing",
        fixes.len(),
        counts.gnss,
        counts.gnss_missing
    );
    session.close().await.unwrap();
}
