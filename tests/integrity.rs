//! Integrity (issue 10 §5): a kidnapped vehicle — the estimate teleported 5 m and 8° while the
//! covariance still claims it is right — turns `lost` within 5 s, the map search re-initializes
//! it, and the status returns to `fused` with the error back under a metre.

mod common;

use lidar_ins::conventions::{ns_to_s, s_to_ns};
use lidar_ins::eval::score;
use lidar_ins::fusion::init::InitMode;
use lidar_ins::fusion::integrity::NavStatus;
use lidar_ins::fusion::navigator::{NavEvent, NavigatorConfig};
use lidar_ins::selfinit::Kidnap;
use lidar_ins::sim::scenario::Scenario;
use lidar_ins::sim::sensors::{simulate, ScanPolicy};

#[test]
fn kidnapped_vehicle_is_lost_then_recovered() {
    let mut sc = Scenario::load("urban-canyon").unwrap();
    sc.duration_s = Some(140.0);
    sc.init.mode = InitMode::SelfAlign;
    sc.gnss.outages_s = vec![[60.0, 1.0e9]];
    let at_s = 90.0;
    let kid = Kidnap {
        at_s,
        dp_m: [3.0, -4.0, 0.0],
        dyaw_deg: 8.0,
    };
    for seed in [11u64, 12] {
        let (h, recs) = simulate(&sc, seed, ScanPolicy::AidingOnly, 10.0).unwrap();
        let r = common::run_from_data(
            &h,
            &recs,
            &NavigatorConfig {
                reinit_on_lost: true,
                ..NavigatorConfig::default()
            },
            Some(kid),
        );
        for e in &r.events {
            println!("seed {seed}: {}", serde_json::to_string(e).unwrap());
        }
        let status_at = |from: f64, s: NavStatus| {
            r.events.iter().find_map(|e| match e {
                NavEvent::Status { t_ns, status } if *status == s && ns_to_s(*t_ns) >= from => {
                    Some(ns_to_s(*t_ns))
                }
                _ => None,
            })
        };
        // fused before the kidnap, and no false alarm before it
        assert!(status_at(0.0, NavStatus::Fused).is_some_and(|t| t < at_s));
        let lost = status_at(0.0, NavStatus::Lost).expect("never lost");
        assert!(
            lost >= at_s && lost <= at_s + 5.0,
            "seed {seed}: lost at {lost} s"
        );
        let applied = r.events.iter().find_map(|e| match e {
            NavEvent::Reinit {
                t_ns,
                applied: true,
                ..
            } => Some(ns_to_s(*t_ns)),
            _ => None,
        });
        let re = applied.expect("no re-initialization applied");
        let fused = status_at(re, NavStatus::Fused).expect("never fused again");
        println!(
            "seed {seed}: lost at {lost:.1} s, re-initialized at {re:.1} s, fused at {fused:.1} s"
        );
        // the error is back under a metre 10 s after the re-initialization, and stays
        let sc_rows = score(&h, &recs, &r.out);
        let worst = sc_rows
            .iter()
            .filter(|s| s.t_ns >= s_to_ns(re + 10.0))
            .map(|s| (s.lateral.powi(2) + s.along.powi(2)).sqrt())
            .fold(0.0, f64::max);
        assert!(
            worst < 1.0,
            "seed {seed}: horizontal error {worst:.2} m after recovery"
        );
    }
}

/// GNSS + LIDAR alone through urban-canyon's 200 s outage, seed 163: 15 m along-track off, the
/// estimate snaps to a wrong cross wall, turns the wrong corner, and fits the walls of the wrong
/// street. Once `lost`, the status must stay `lost` until GNSS vouches again (here the re-anchor
/// when it returns): before, the windowed rules said `fused` at 64–100 m off.
#[test]
fn once_lost_the_status_waits_for_gnss_before_saying_fused() {
    let mut sc = Scenario::load("urban-canyon").unwrap();
    sc.duration_s = Some(420.0);
    sc.init.mode = InitMode::SelfAlign;
    let seed = 163;
    let (h, recs) = simulate(&sc, seed, ScanPolicy::AidingOnly, 10.0).unwrap();
    let r = common::run_from_data(&h, &recs, &NavigatorConfig::default(), None);
    let statuses: Vec<(i64, NavStatus)> = r
        .events
        .iter()
        .filter_map(|e| match e {
            NavEvent::Status { t_ns, status } => Some((*t_ns, *status)),
            _ => None,
        })
        .collect();
    let status_at = |t: i64| statuses.iter().rev().find(|s| s.0 <= t).map(|s| s.1);
    let first_lost = statuses
        .iter()
        .find(|s| s.1 == NavStatus::Lost)
        .expect("never lost")
        .0;
    let mut worst_fused = 0.0f64;
    for s in score(&h, &recs, &r.out)
        .iter()
        .filter(|s| s.t_ns >= first_lost)
    {
        if status_at(s.t_ns) == Some(NavStatus::Fused) {
            worst_fused = worst_fused.max(s.lateral.hypot(s.along));
        }
    }
    println!(
        "lost at {:.1} s; worst error while fused after: {worst_fused:.2} m",
        ns_to_s(first_lost)
    );
    assert!(worst_fused < 5.0, "fused at {worst_fused:.1} m off");
    assert_eq!(
        statuses.last().map(|s| s.1),
        Some(NavStatus::Fused),
        "fused again once GNSS is back"
    );
}
