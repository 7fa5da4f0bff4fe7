//! Re-anchoring a lost estimate on GNSS (issue 10, `fusion::reanchor`): the LIDAR's judgement
//! of a refused fix, over random instants of urban-canyon, and a whole drive that diverged in
//! its GNSS outage and never came back before.

use lidar_ins::conventions::{ns_to_s, s_to_ns, Vec3};
use lidar_ins::eval::init::map_search_trial_inputs;
use lidar_ins::eval::{score, simulate_and_run};
use lidar_ins::fusion::map_search::{Pose2, Scorer, SearchConfig, SearchPrior};
use lidar_ins::fusion::navigator::NavEvent;
use lidar_ins::fusion::reanchor::{judge, ReanchorConfig, Verdict};
use lidar_ins::replay::Aiding;
use lidar_ins::sim::scenario::Scenario;

/// The pose `along_m` ahead and `across_m` to the right of `p` (heading kept).
fn shifted(p: &Pose2, along_m: f64, across_m: f64) -> Pose2 {
    let (c, s) = (p.yaw_rad.cos(), p.yaw_rad.sin());
    Pose2 {
        north_m: p.north_m + along_m * c - across_m * s,
        east_m: p.east_m + along_m * s + across_m * c,
        yaw_rad: p.yaw_rad,
    }
}

/// Trial `seed`: the estimate at `est`, a fix of 0.3 m 1σ at `fix`.
fn verdict(inp: &lidar_ins::eval::init::TrialInputs, est: &Pose2, fix: &Pose2) -> Verdict {
    let cfg = SearchConfig::default();
    let prior = SearchPrior {
        center: Vec3::new(est.north_m, est.east_m, inp.prior.center.z),
        radius_m: 60.0,
    };
    let scorer = Scorer::new(&inp.lines, &inp.map, &prior, &cfg);
    let offset = [fix.north_m - est.north_m, fix.east_m - est.east_m];
    judge(&scorer, est, offset, 0.3, &ReanchorConfig::default())
}

/// The newest scans only (one per LIDAR, as the navigator judges). Where the LIDAR sees the
/// map (its best score near the fix at least the search's confident minimum):
/// a right fix is taken from an estimate a block off along the street, and a wrong fix (a
/// non-line-of-sight error of 3–8 m across the street) is refused when the estimate is right.
#[test]
fn the_lidar_takes_a_right_fix_and_refuses_a_wrong_one() {
    let sc = Scenario::load("urban-canyon").unwrap();
    let tr = sc.trajectory().unwrap();
    let world = sc.world(&tr);
    let (mut seen, mut right_taken, mut wrong_taken) = (0, 0, 0);
    for k in 0..60u64 {
        let inp = map_search_trial_inputs(&sc, &tr, &world, 4000 + k, 30.0, 0.0).unwrap();
        let truth = inp.truth;
        let fix_noise = [
            0.3 * ((k % 5) as f64 - 2.0) / 2.0,
            0.3 * ((k % 3) as f64 - 1.0),
        ];
        let fix = shifted(&truth, fix_noise[0], fix_noise[1]);
        let lost = shifted(&truth, if k % 2 == 0 { 40.0 } else { -55.0 }, 0.0);
        let right = verdict(&inp, &lost, &fix);
        if right.score_fix_m < SearchConfig::default().min_score_m {
            continue; // the LIDAR sees too little of the map to judge
        }
        seen += 1;
        right_taken += right.take as u32;
        let nlos = shifted(&truth, 0.0, 3.0 + (k % 6) as f64);
        let wrong = verdict(&inp, &truth, &nlos);
        wrong_taken += wrong.take as u32;
        if !right.take || wrong.take {
            println!(
                "trial {k} at {:.1} s: right {right:?}, wrong {wrong:?}",
                inp.t_s
            );
        }
    }
    println!("{seen} trials with the map in view: right fix taken {right_taken}, wrong fix taken {wrong_taken}");
    assert!(seen >= 40, "only {seen} trials see the map");
    assert_eq!(wrong_taken, 0, "a wrong fix was taken");
    assert!(
        right_taken as f64 >= 0.95 * seen as f64,
        "{right_taken} of {seen} right fixes taken"
    );
}

/// Urban-canyon seed 27 (gnss+lidar), the run that used to be lost in the 200 s outage: the
/// along-track constraint removed the heading of the moment, so a yaw correction when the car
/// pulled away from the stop (259 s) triangulated along-track position from façade map error,
/// σ collapsed at 3.7σ of error, and at 269 s a cross wall 18 m off was taken; only the
/// re-anchor 3 s after the outage brought it back (594 m). With the constraint's direction
/// held on a street (`fusion/filter.rs`, `hold_along_ref`) the along-track error stays within
/// its σ (13.7 m at σ 6.2 m at 270 s), the right cross wall is taken at 271 s, no fix is
/// refused and nothing needs re-anchoring. (Re-anchoring itself: the kidnapped vehicle below.)
#[test]
fn the_drive_once_lost_in_the_outage_stays_on_the_map() {
    let sc = Scenario::load("urban-canyon").unwrap();
    let (h, recs, out) = simulate_and_run(&sc, 27, Aiding::GnssLidar).unwrap();
    let rows = score(&h, &recs, &out);
    let worst_lateral = rows
        .iter()
        .filter(|r| r.in_outage)
        .map(|r| r.lateral.abs())
        .fold(0.0, f64::max);
    let applied = out
        .events
        .iter()
        .filter(|e| matches!(e, NavEvent::Reanchor { applied: true, .. }))
        .count();
    let last = out.rows.last().map_or(0, |r| r.t_ns);
    let worst_after = rows
        .iter()
        .filter(|r| r.t_ns >= last - s_to_ns(100.0))
        .map(|r| r.lateral.hypot(r.along))
        .fold(0.0, f64::max);
    println!(
        "worst lateral error in the outage {worst_lateral:.2} m; {applied} re-anchors; \
         worst horizontal error over the last 100 s {worst_after:.2} m"
    );
    assert!(
        worst_lateral < 5.0,
        "lost in the outage: {worst_lateral:.1} m lateral"
    );
    assert_eq!(applied, 0, "re-anchored: it was lost");
    assert!(
        worst_after < 1.0,
        "{worst_after:.2} m off over the last 100 s"
    );
}

/// A kidnapped vehicle while GNSS is available: the estimate jumps 25 m along the street and
/// its covariance still claims it is right. The LIDAR keeps fitting the parallel façades, so
/// only GNSS disagrees: after 8 refused fixes the status is `lost`, the LIDAR finds the fix no
/// worse than the estimate, and the estimate moves there (no map search: `reinit_on_lost` is
/// off) and stays within a metre.
#[test]
fn a_kidnapped_vehicle_with_gnss_is_re_anchored() {
    use lidar_ins::eval::EPOCH_NS;
    use lidar_ins::fusion::init::InitMode;
    use lidar_ins::fusion::navigator::NavigatorConfig;
    use lidar_ins::selfinit::{run_self, Kidnap};
    use lidar_ins::sim::sensors::{simulate, ScanPolicy};
    let mut sc = Scenario::load("urban-canyon").unwrap();
    sc.duration_s = Some(150.0);
    sc.init.mode = InitMode::SelfAlign;
    sc.gnss.outages_s.clear();
    let at_s = 80.0;
    for seed in [21u64, 22] {
        let (h, recs) = simulate(&sc, seed, ScanPolicy::AidingOnly, 10.0).unwrap();
        let kid = Kidnap {
            at_s,
            dp_m: [25.0, 0.0, 0.0],
            dyaw_deg: 0.0,
        };
        let nav = NavigatorConfig::default();
        assert!(!nav.reinit_on_lost && nav.reanchor.enabled);
        let r = run_self(&h, &recs, Aiding::GnssLidar, EPOCH_NS, &nav, Some(kid)).unwrap();
        let applied = r.events.iter().find_map(|e| match e {
            NavEvent::Reanchor {
                t_ns,
                applied: true,
                ..
            } => Some(ns_to_s(*t_ns)),
            _ => None,
        });
        let re = applied.expect("never re-anchored");
        let rows = score(&h, &recs, &r.out);
        let worst = rows
            .iter()
            .filter(|s| s.t_ns >= s_to_ns(re + 10.0))
            .map(|s| s.lateral.hypot(s.along))
            .fold(0.0, f64::max);
        println!("seed {seed}: kidnapped at {at_s} s, re-anchored at {re:.1} s, worst {worst:.2} m after 10 s more");
        assert!(re > at_s && re < at_s + 15.0, "re-anchored at {re} s");
        assert!(
            worst < 1.0,
            "seed {seed}: {worst:.2} m off after the re-anchor"
        );
    }
}
