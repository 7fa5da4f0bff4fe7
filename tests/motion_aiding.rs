//! Wheel speed, NHC and ZUPT in the filter: Monte Carlo consistency with every aid on, and the
//! road planes' effect on height.

use lidar_ins::eval::{score, summarize, Report, EPOCH_NS};
use lidar_ins::replay::{run, Aiding};
use lidar_ins::sim::scenario::Scenario;
use lidar_ins::sim::sensors::{simulate, ScanPolicy};
use lidar_ins::stats::chi2_mean_band;

/// A 150 s piece of a city drive with GNSS lost from 60 s on.
fn short(name: &str) -> Scenario {
    let mut sc = Scenario::load(name).unwrap();
    sc.duration_s = Some(150.0);
    sc.gnss.outages_s = vec![[60.0, 150.0]];
    sc
}

fn monte_carlo(sc: &Scenario, aiding: Aiding, k: u64) -> Report {
    monte_carlo_with_slip(sc, aiding, k, 1.0)
}

/// [`monte_carlo`] with the filter's tyre-slip coefficient scaled by `slip_scale` (the
/// simulated car's unchanged): a user's value off by that factor.
fn monte_carlo_with_slip(sc: &Scenario, aiding: Aiding, k: u64, slip_scale: f64) -> Report {
    let mut runs = Vec::new();
    let mut header = None;
    for seed in 0..k {
        let (mut h, recs) = simulate(sc, 40 + seed, ScanPolicy::AidingOnly, 10.0).unwrap();
        h.filter.odometry.slip_per_mps2 *= slip_scale;
        let out = run(&h, &recs, aiding, EPOCH_NS).unwrap();
        runs.push((score(&h, &recs, &out), out));
        header = Some(h);
    }
    summarize(&header.unwrap(), &runs, aiding, 0.0)
}

/// With GNSS, LIDAR, wheel speed and NHC on, position and attitude NEES lie in the 99% band of
/// χ²(3K)/K, and no aid's NIS exceeds its χ² 95% quantile more often than 5% (+ slack): the
/// wheel speed's slip share spreads a slip over the reports of τ (it lasts seconds).
#[test]
fn nees_and_nis_are_consistent_with_every_aid() {
    assert_consistent_with_every_aid(1.0);
}

/// The same with the filter's tyre-slip coefficient 30% off either way (the simulated car's
/// unchanged): the filter stays consistent and the outage figures stay within the targets.
#[test]
fn a_slip_coefficient_off_by_30_percent_keeps_every_aid_consistent() {
    for scale in [0.7, 1.3] {
        assert_consistent_with_every_aid(scale);
    }
}

fn assert_consistent_with_every_aid(slip_scale: f64) {
    let sc = short("urban-canyon");
    let k = 4;
    let rep = monte_carlo_with_slip(&sc, Aiding::All, k, slip_scale);
    eprintln!(
        "slip x{slip_scale}: NEES {:.2} / {:.2}, outage lateral {:.4} m, along {:.4} m, aids {:?}",
        rep.nees_pos_mean,
        rep.nees_att_mean,
        rep.outage.rms_lateral_m,
        rep.outage.rms_along_m,
        rep.aids
            .iter()
            .map(|a| (a.nis_mean_per_dof, a.nis_within_95))
            .collect::<Vec<_>>()
    );
    let (lo, hi) = chi2_mean_band(3.0, k as usize, 0.99);
    for (what, v) in [
        ("position", rep.nees_pos_mean),
        ("attitude", rep.nees_att_mean),
    ] {
        assert!(
            v > lo && v < hi,
            "slip x{slip_scale}: {what} NEES {v:.2} outside [{lo:.2}, {hi:.2}]"
        );
    }
    let kinds: Vec<&str> = rep.aids.iter().map(|a| a.kind.as_str()).collect();
    assert_eq!(kinds, ["wheel_speed", "nhc", "zupt"], "every aid was used");
    for a in &rep.aids {
        assert!(a.updates > 100, "{a:?}");
        assert!(a.nis_within_95 >= 0.93, "{a:?}");
    }
    assert!(rep.outage.rms_lateral_m < 0.10, "{:?}", rep.outage);
    assert!(rep.outage.rms_along_m < 0.20, "{:?}", rep.outage);
}

/// The rear LIDAR on the mapped road holds height through the outage: the down RMS with road
/// planes is far below that of the same drive without them, and its NEES stays in band.
#[test]
fn road_planes_hold_height() {
    let with = short("urban-canyon-road");
    let mut without = with.clone();
    without.city.as_mut().unwrap().road_tile_m = 0.0;
    let k = 3;
    let a = monte_carlo(&with, Aiding::GnssLidar, k);
    let b = monte_carlo(&without, Aiding::GnssLidar, k);
    eprintln!(
        "down RMS in the outage: {:.4} m with road planes, {:.4} m without",
        a.outage.rms_down_m, b.outage.rms_down_m
    );
    assert!(a.outage.rms_down_m < 0.3, "{:?}", a.outage);
    assert!(a.outage.rms_down_m * 5.0 < b.outage.rms_down_m);
    let (lo, hi) = chi2_mean_band(3.0, k as usize, 0.99);
    assert!(
        a.nees_pos_mean > lo && a.nees_pos_mean < hi,
        "position NEES {}",
        a.nees_pos_mean
    );
}

/// Aid sets parse from and print as the command-line spelling; the old spellings still work.
#[test]
fn aiding_spellings_round_trip() {
    for s in [
        "none",
        "gnss",
        "gnss+lidar",
        "gnss+lidar+odo+nhc",
        "odo+nhc",
    ] {
        let a: Aiding = s.parse().unwrap();
        assert_eq!(a.to_string(), s);
    }
    assert_eq!("gnss+lidar".parse::<Aiding>().unwrap(), Aiding::GnssLidar);
    assert_eq!("lidar+gnss".parse::<Aiding>().unwrap(), Aiding::GnssLidar);
    for bad in ["", "gps", "gnss+gnss", "gnss+", "none+gnss"] {
        assert!(bad.parse::<Aiding>().is_err(), "{bad}");
    }
}
