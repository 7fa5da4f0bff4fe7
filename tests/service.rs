//! The stages over real Zenoh sessions (peer on loopback, scouting off): the same log gives the
//! same trajectory offline and through the pipeline, with one and with three extractor workers.

use lidar_ins::msg::keys::Name;
use lidar_ins::replay::{run, Aiding};
use lidar_ins::service::{run_pipeline, ZenohOpts};
use lidar_ins::sim::scenario::Scenario;
use lidar_ins::sim::sensors::{simulate, ScanPolicy};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pipeline_equals_offline_with_one_and_three_workers() {
    // two LIDARs at 20 Hz through a city: many scans in flight, finishing out of order
    let mut sc = Scenario::load("urban-canyon").unwrap();
    sc.duration_s = Some(45.0);
    let (h, recs) = simulate(&sc, 11, ScanPolicy::All, 10.0).unwrap();
    let offline = run(&h, &recs, Aiding::GnssLidar, 100_000_000).unwrap();
    assert!(offline.counts.lidar_applied > 3);
    let vehicle = Name::vehicle("test-car").unwrap();
    for workers in [1u32, 3] {
        let rows = tokio::time::timeout(
            std::time::Duration::from_secs(300),
            run_pipeline(
                &ZenohOpts::loopback(),
                &vehicle,
                &h,
                &recs,
                workers,
                300_000_000,
                100_000_000,
            ),
        )
        .await
        .expect("pipeline timed out")
        .unwrap();
        assert_eq!(rows.len(), offline.rows.len(), "{workers} workers");
        for (a, b) in rows.iter().zip(&offline.rows) {
            assert_eq!(a.t_ns, b.t_ns);
            assert!(
                (a.p_g_i - b.p_g_i).norm() < 1e-9,
                "{workers} workers at {}: {:?} vs {:?}",
                a.t_ns,
                a.p_g_i,
                b.p_g_i
            );
            assert!((a.v_g_i - b.v_g_i).norm() < 1e-9);
            assert!(a.q_g_i.angle_to(&b.q_g_i) < 1e-9);
            assert!((a.p_pos - b.p_pos).norm() < 1e-12);
        }
    }
}
