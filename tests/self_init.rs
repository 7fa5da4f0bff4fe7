//! Self-initialization from the data alone (issue 10 §1): standstill levelling and GNSS heading
//! on the shipped drives, the honesty of the initial covariance, and the map search from a
//! coarse prior with unknown heading.

mod common;

use lidar_ins::app::map_search::bench_map_search;
use lidar_ins::eval::init::{init_stats, judge, map_search_trial_inputs};
use lidar_ins::eval::score;
use lidar_ins::fusion::init::InitMode;
use lidar_ins::fusion::map_search::{search, SearchConfig};
use lidar_ins::fusion::navigator::{NavEvent, NavigatorConfig, StartedBy};
use lidar_ins::replay::Aiding;
use lidar_ins::sim::scenario::Scenario;
use lidar_ins::sim::sensors::{simulate, ScanPolicy};

fn self_init(name: &str, seconds: f64) -> Scenario {
    let mut sc = Scenario::load(name).unwrap();
    sc.duration_s = Some(seconds);
    sc.init.mode = InitMode::SelfAlign;
    sc
}

/// K runs from data only: the heading is within 0.5° 10 s after the car moves and stays there,
/// and the run-averaged NEES of the first 60 s lies in the 95% band at most epochs.
fn check_alignment(name: &str, k: u64, seconds: f64) {
    let sc = self_init(name, seconds);
    let mut runs = Vec::new();
    for seed in 0..k {
        let (h, recs) = simulate(&sc, 300 + seed, ScanPolicy::AidingOnly, 10.0).unwrap();
        assert!(
            h.init_state.is_none(),
            "a self-init log carries no initial state"
        );
        let r = common::run_from_data(&h, &recs, &NavigatorConfig::default(), None);
        assert!(
            matches!(
                r.events.first(),
                Some(NavEvent::Started {
                    by: StartedBy::GnssAlignment,
                    ..
                })
            ),
            "{name} seed {seed}: {:?}",
            r.events.first()
        );
        runs.push((score(&h, &recs, &r.out), r.events));
    }
    let views: Vec<_> = runs
        .iter()
        .map(|(s, e)| (s.as_slice(), e.as_slice()))
        .collect();
    let st = init_stats(&views);
    println!("{name}: {}", serde_json::to_string(&st).unwrap());
    assert_eq!(st.runs_started, k as usize);
    assert!(st.heading_err_deg_at_10s_max <= 0.5, "{name}: {st:?}");
    assert!(st.heading_err_deg_10_to_60s_max <= 0.5, "{name}: {st:?}");
    assert!(st.nees_pos_first_60s_in_95 >= 0.8, "{name}: {st:?}");
    assert!(st.nees_att_first_60s_in_95 >= 0.8, "{name}: {st:?}");
}

#[test]
fn urban_canyon_aligns_from_data() {
    check_alignment("urban-canyon", 6, 80.0);
}

#[test]
fn paper_parking_lot_aligns_from_data() {
    check_alignment("paper-parking-lot", 6, 80.0);
}

/// Seeded trials of the map search from a 30 m prior with unknown heading (the bench runs 100),
/// each with the scans of the last 2 s: never wrong while confident, and right in at least 80%
/// (one search alone: the 95% is met by the navigator's searches while driving, next).
#[test]
fn map_search_finds_the_pose_from_a_coarse_prior() {
    let sc = Scenario::load("urban-canyon").unwrap();
    let tr = sc.trajectory().unwrap();
    let world = sc.world(&tr);
    let n = 25;
    let (mut correct, mut wrong) = (0, 0);
    for seed in 0..n {
        let inp = map_search_trial_inputs(&sc, &tr, &world, 1000 + seed, 30.0, 2.0).unwrap();
        let cfg = SearchConfig::default();
        let r = search(&inp.lines, &inp.map, &inp.prior, &cfg).unwrap();
        let o = judge(&inp, &r, &cfg);
        correct += o.correct as u32;
        wrong += (o.confident && !o.correct) as u32;
        println!("{}", serde_json::to_string(&o).unwrap());
    }
    assert_eq!(wrong, 0, "confident but wrong");
    assert!(correct as f64 >= 0.8 * n as f64, "{correct} of {n}");
}

/// The search as the navigator runs it while the car drives: a declined search is tried again
/// `search_retry_s` later over a window that much longer (2 s, 3 s, … up to 6 s), the prior
/// carried along. 25 trials of up to 10 s of driving each: never wrong while confident, right
/// in at least 24 (the 95%; the bench's 100 per seed set: README). The compute of each
/// trial (all its searches) is printed, not asserted: the test machine's load is not the car's.
#[test]
fn map_search_while_driving_finds_the_pose() {
    let nav = NavigatorConfig::default();
    assert_eq!(nav.search_window_after(0), nav.search_window_s);
    assert_eq!(
        nav.search_window_after(1),
        nav.search_window_s + nav.search_retry_s
    );
    assert_eq!(nav.search_window_after(100), nav.search_window_max_s);
    let b = bench_map_search("urban-canyon", 25, 1000, 30.0, &nav, 10.0).unwrap();
    for o in &b.outcomes {
        println!("{}", serde_json::to_string(o).unwrap());
    }
    println!(
        "correct {} wrong {} compute median {:.0} ms max {:.0} ms",
        b.correct, b.wrong_confident, b.compute_ms_median, b.compute_ms_max
    );
    assert_eq!(b.wrong_confident, 0, "confident but wrong");
    assert!(b.correct >= 24, "{} of 25", b.correct);
}

/// Bench seed 7046: a line the extractor merged across a nearer façade (its points on the far
/// façade either side of it) has no point in its middle; taking the middle's ray as seen
/// through the nearer façade made the search confident at a pose 1.9 m along the street.
#[test]
fn a_line_merged_across_a_nearer_facade_is_not_seen_through() {
    let sc = Scenario::load("urban-canyon").unwrap();
    let tr = sc.trajectory().unwrap();
    let world = sc.world(&tr);
    let inp = map_search_trial_inputs(&sc, &tr, &world, 7046, 30.0, 2.0).unwrap();
    let cfg = SearchConfig::default();
    let r = search(&inp.lines, &inp.map, &inp.prior, &cfg).unwrap();
    let o = judge(&inp, &r, &cfg);
    println!("{}", serde_json::to_string(&o).unwrap());
    assert!(o.correct, "{o:?}");
    assert!(o.truth_score_m >= o.score_m - 1.0, "{o:?}");
}

/// The figures of the report: 100 map-search trials, and `eval` from data only (20 runs).
/// `cargo test --release --test self_init figures -- --ignored --nocapture`
#[test]
#[ignore]
fn figures() {
    let nav = NavigatorConfig::default();
    for drive_s in [0.0, 10.0] {
        let b = bench_map_search("urban-canyon", 100, 5000, 30.0, &nav, drive_s).unwrap();
        let mut short = b.clone();
        short.outcomes.clear();
        println!("map search: {}", serde_json::to_string(&short).unwrap());
    }
    for name in ["urban-canyon", "paper-parking-lot"] {
        let mut sc = Scenario::load(name).unwrap();
        sc.init.mode = InitMode::SelfAlign;
        let r = lidar_ins::app::eval::evaluate(&sc, sc.seed, 20, Aiding::GnssLidar).unwrap();
        println!(
            "eval {name} init=self: {}",
            serde_json::to_string(&r).unwrap()
        );
    }
}
