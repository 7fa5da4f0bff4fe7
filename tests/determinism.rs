//! Same seed, same data, bit for bit; a log written and read back replays to the same
//! trajectory; the delayed-horizon engine gives the same result whatever the arrival order
//! inside its window, and counts what arrives later than that.

use lidar_ins::fusion::engine::Output;
use lidar_ins::log::{read_log, write_log, Record};
use lidar_ins::replay::{engine_for, run, Aiding};
use lidar_ins::sim::scenario::Scenario;
use lidar_ins::sim::sensors::{simulate, ScanPolicy};

mod common;

fn scenario() -> Scenario {
    let mut sc = common::scenario("paper-parking-lot", Some(75.0));
    // with the car's wheel speed, so odometry's time ordering is covered too
    sc.odometry = Some(lidar_ins::sim::odometry::OdometrySpec::default());
    sc
}

#[test]
fn same_seed_same_data_and_subsets_agree() {
    let sc = scenario();
    let (h1, a) = simulate(&sc, 5, ScanPolicy::All, 10.0).unwrap();
    let (h2, b) = simulate(&sc, 5, ScanPolicy::All, 10.0).unwrap();
    assert_eq!(h1, h2);
    assert_eq!(a, b);
    let (_, c) = simulate(&sc, 6, ScanPolicy::All, 10.0).unwrap();
    assert_ne!(a, c, "another seed, other noise");
    // the fast evaluation's scans are the full log's scans at the aiding rate, bit for bit
    let (_, fast) = simulate(&sc, 5, ScanPolicy::AidingOnly, 10.0).unwrap();
    let scans = |v: &[Record]| {
        v.iter()
            .filter_map(|r| {
                if let Record::Scan { scan, .. } = r {
                    Some(scan.clone())
                } else {
                    None
                }
            })
            .collect::<Vec<_>>()
    };
    let (all, some) = (scans(&a), scans(&fast));
    assert!(!some.is_empty() && some.len() < all.len());
    for s in &some {
        assert!(all.contains(s));
    }
}

#[test]
fn a_log_replays_to_the_same_trajectory() {
    let sc = scenario();
    let (h, recs) = simulate(&sc, 2, ScanPolicy::All, 10.0).unwrap();
    let dir = common::temp_dir("det");
    let path = dir.path().join("run.jsonl.gz");
    write_log(&path, &h, &recs).unwrap();
    let log = read_log(&path).unwrap();
    assert_eq!(log.skipped_total, 0);
    let (h2, recs2) = (log.header, log.records);
    assert_eq!(h2, h);
    assert_eq!(recs2, recs);
    let a = run(&h, &recs, Aiding::GnssLidar, 100_000_000).unwrap();
    let b = run(&h2, &recs2, Aiding::GnssLidar, 100_000_000).unwrap();
    assert_eq!(a.rows, b.rows, "bitwise equal");
    assert!(a.counts.lidar_applied > 0 && a.counts.gnss_applied > 0);
    std::fs::remove_dir_all(&dir).ok();
}

/// Measurements delivered up to `lag` late (extraction takes time, workers finish in any order)
/// give exactly the states of on-time delivery, once the engine's window covers the lag.
#[test]
fn late_and_reordered_inputs_inside_the_window_change_nothing() {
    let sc = scenario();
    let (h, recs) = simulate(&sc, 3, ScanPolicy::AidingOnly, 10.0).unwrap();
    use lidar_ins::fusion::sequencer::Input as In;
    let inputs = extracted_inputs(&h, &recs);
    let push = |e: &mut lidar_ins::fusion::engine::Engine, m: &In| match m {
        In::Gnss(g) => e.push_gnss(*g),
        In::Lines {
            sensor,
            t_ns,
            lines,
            sweep,
        } => e.push_swept_lines(*sensor, *t_ns, lines.clone(), *sweep),
        In::Odometry(w) => e.push_odometry(*w),
        In::Imu(_) => {}
    };
    let states = |window_ns: i64, lag_imu: usize| {
        let mut e = engine_for(&h, window_ns);
        e.nhc_every_ns = 100_000_000;
        let mut out = Vec::new();
        // measurements are held back by `lag_imu` IMU samples and released in reverse order
        let mut held: Vec<&In> = Vec::new();
        let mut imu_seen = 0usize;
        for i in &inputs {
            match i {
                In::Imu(s) => {
                    imu_seen += 1;
                    if imu_seen.is_multiple_of(lag_imu.max(1)) {
                        for m in held.drain(..).rev() {
                            push(&mut e, m);
                        }
                    }
                    e.push_imu(*s, &mut out);
                }
                other => held.push(other),
            }
            out.retain(|o| !matches!(o, Output::Step { .. }));
        }
        for m in held.drain(..).rev() {
            push(&mut e, m);
        }
        e.flush(&mut out);
        (e.filter.x, e.filter.p, e.counts.clone())
    };
    let (x0, p0, c0) = states(0, 1);
    let (x1, p1, c1) = states(200_000_000, 10); // 50 ms late, reordered, inside a 200 ms window
    assert_eq!(c1.late_dropped, 0, "{c1:?} vs {c0:?}");
    assert_eq!(
        (x0, p0),
        (x1, p1),
        "late delivery inside the window must be exact"
    );
    assert_eq!(c0.lidar_applied, c1.lidar_applied);
    assert!(c0.odometry_applied > 0 && c0.nhc_applied > 0, "{c0:?}");
    let (_, _, c2) = states(20_000_000, 10); // later than the window: counted and dropped
    assert!(c2.late_dropped > 0, "{c2:?}");
}

#[test]
fn repeated_or_backwards_imu_is_counted_and_harmless() {
    let sc = scenario();
    let (h, recs) = simulate(&sc, 4, ScanPolicy::AidingOnly, 10.0).unwrap();
    let imu: Vec<_> = recs
        .iter()
        .filter_map(|r| {
            if let Record::Imu(s) = r {
                Some(*s)
            } else {
                None
            }
        })
        .take(400)
        .collect();
    let mut clean = engine_for(&h, 0);
    let mut dirty = engine_for(&h, 0);
    let mut out = Vec::new();
    for (k, s) in imu.iter().enumerate() {
        clean.push_imu(*s, &mut out);
        dirty.push_imu(*s, &mut out);
        if k % 7 == 0 {
            dirty.push_imu(*s, &mut out); // repeated
        }
        if k % 11 == 0 && k > 0 {
            dirty.push_imu(imu[k - 1], &mut out); // backwards
        }
        if k % 13 == 0 {
            dirty.push_imu(
                lidar_ins::ins::ImuSample {
                    t_ns: s.t_ns + 1,
                    gyro: lidar_ins::conventions::Vec3::new(f64::NAN, 0.0, 0.0),
                    ..*s
                },
                &mut out,
            );
        }
    }
    assert_eq!(clean.filter.x, dirty.filter.x);
    assert_eq!(clean.filter.p, dirty.filter.p);
    assert!(
        dirty.counts.imu_not_increasing > 50 && dirty.counts.imu_rejected > 20,
        "{:?}",
        dirty.counts
    );
}

/// The same for the whole navigator behind its sequencer (`fusion::sequencer`): a drive
/// without an initial state, its measurements held back and reordered inside the window, gives
/// the offline run's alignment, integrity events and final state exactly — the standstill
/// levelling and the GNSS heading see the data in one order whatever the arrival order.
#[test]
fn a_self_initializing_navigator_is_exact_under_reordering_inside_the_window() {
    use lidar_ins::fusion::sequencer::{Input, Sequenced};
    let mut sc = scenario();
    sc.init.mode = lidar_ins::fusion::init::InitMode::SelfAlign;
    let (h, recs) = simulate(&sc, 4, ScanPolicy::AidingOnly, 10.0).unwrap();
    assert!(h.init_state.is_none());
    let inputs = extracted_inputs(&h, &recs);
    let run = |window_ns: i64, lag_imu: usize| {
        let cfg = lidar_ins::fusion::navigator::NavigatorConfig::default();
        let nav = lidar_ins::selfinit::navigator(&h, &cfg, Aiding::All, 100_000_000);
        let mut seq = Sequenced::new(nav, Aiding::All, window_ns);
        let mut out = Vec::new();
        let mut held: Vec<Input> = Vec::new();
        let mut imu_seen = 0usize;
        for i in &inputs {
            if let Input::Imu(_) = i {
                imu_seen += 1;
                if imu_seen.is_multiple_of(lag_imu) {
                    for m in held.drain(..).rev() {
                        seq.push(m, &mut out);
                    }
                }
                seq.push(i.clone(), &mut out);
            } else {
                held.push(i.clone());
            }
            out.retain(|o| matches!(o, Output::Snapshot { .. }));
        }
        for m in held.drain(..).rev() {
            seq.push(m, &mut out);
        }
        seq.flush(&mut out);
        let f = &seq.nav.engine().expect("initialized").filter;
        (f.x, f.p, seq.nav.events.clone(), seq.engine_counts())
    };
    let (x0, p0, ev0, c0) = run(0, 1);
    let (x1, p1, ev1, c1) = run(200_000_000, 10); // 50 ms late, reordered
    assert!(
        !ev0.is_empty() && c0.gnss_applied > 0 && c0.lidar_applied > 0,
        "{c0:?}"
    );
    assert_eq!(c1.late_dropped, 0, "{c1:?}");
    assert_eq!(ev0, ev1, "the same alignment and integrity events");
    assert_eq!((x0, p0), (x1, p1), "the same final state, bit for bit");
    // and the offline run is this very run
    let offline = run_offline(&h, &recs);
    assert_eq!(offline.events, ev0);
}

fn run_offline(h: &lidar_ins::log::Header, recs: &[Record]) -> lidar_ins::replay::RunOutput {
    let mut r = lidar_ins::replay::Runner::new(h, Aiding::All, 100_000_000).unwrap();
    for x in recs {
        r.push(x);
    }
    r.finish()
}

/// A log's records as the navigator's inputs, the lines pre-extracted as the extractor stage
/// would.
fn extracted_inputs(
    h: &lidar_ins::log::Header,
    recs: &[Record],
) -> Vec<lidar_ins::fusion::sequencer::Input> {
    use lidar_ins::fusion::sequencer::Input;
    let mut ex = lidar_ins::replay::extractors_for(h).unwrap();
    let mut inputs = Vec::new();
    let mut buf = Vec::new();
    for r in recs {
        match r {
            Record::Imu(s) => inputs.push(Input::Imu(*s)),
            Record::Gnss(g) => inputs.push(Input::Gnss(*g)),
            Record::Scan { sensor, scan } => {
                ex[*sensor as usize].extract(scan, &mut buf);
                inputs.push(Input::Lines {
                    sensor: *sensor,
                    t_ns: scan.t_ns,
                    lines: buf.clone(),
                    sweep: lidar_ins::fusion::deskew::Sweep::of(scan),
                });
            }
            Record::Odom(w) => inputs.push(Input::Odometry(*w)),
            Record::Truth(_) | Record::Header(_) => {}
        }
    }
    inputs
}
