//! GNSS in a street canyon (issue 10 §4): simulated multipath/NLOS errors that grow with the
//! façades' height-to-width ratio, and what the filter does with them. Prints the figures.

use lidar_ins::eval::gnss::gnss_acceptance;
use lidar_ins::eval::{score, EPOCH_NS};
use lidar_ins::replay::{run, Aiding};
use lidar_ins::sim::multipath::MultipathSpec;
use lidar_ins::sim::scenario::Scenario;
use lidar_ins::sim::sensors::{simulate, ScanPolicy};

fn figures(sc: &Scenario, gate: f64, seeds: &[u64]) -> (f64, usize, usize, usize) {
    let (mut l2, mut n, mut over, mut acc_over, mut acc) = (0.0, 0usize, 0, 0, 0);
    for &seed in seeds {
        let (mut h, recs) = simulate(sc, seed, ScanPolicy::AidingOnly, 10.0).unwrap();
        h.filter.gnss_gate_prob = gate;
        let out = run(&h, &recs, Aiding::GnssLidar, EPOCH_NS).unwrap();
        let s = score(&h, &recs, &out);
        let a = gnss_acceptance(&h, &recs, &out, &s);
        let e = &a.outside_outages;
        l2 += e.rms_lateral_m.powi(2) * e.epochs as f64;
        n += e.epochs;
        over += a.over_5sigma;
        acc_over += a.accepted_over_5sigma;
        acc += a.accepted;
        println!("  seed {seed}: {}", serde_json::to_string(&a).unwrap());
    }
    ((l2 / n as f64).sqrt(), over, acc_over, acc)
}

#[test]
fn multipath_errors_and_the_filter() {
    let mut clean = Scenario::load("urban-canyon").unwrap();
    clean.duration_s = Some(200.0);
    let mut mp = clean.clone();
    mp.gnss.multipath = Some(MultipathSpec::default());
    let seeds = [1u64, 2];
    let (lc, ..) = figures(&clean, 0.9999, &seeds);
    for gate in [0.9999, 0.999] {
        let (lm, over, acc_over, acc) = figures(&mp, gate, &seeds);
        println!(
            "gate {gate}: lateral RMS outside outages clean {lc:.3} m, multipath {lm:.3} m ({:.2}×); fixes over 5σ {over}, accepted {acc_over} of {acc} accepted",
            lm / lc
        );
        // the simulator makes canyon errors far beyond the reported σ
        assert!(
            over > 20,
            "multipath should produce fixes beyond 5σ, got {over}"
        );
    }
}
