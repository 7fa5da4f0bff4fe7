use lidar_ins::eval::*;
use lidar_ins::replay::{run, Aiding};
use lidar_ins::sim::sensors::{simulate, ScanPolicy};
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let sc = lidar_ins::sim::scenario::Scenario::load(&args[1]).unwrap();
    let consider = args[2] == "consider";
    let constraint: f64 = args[3].parse().unwrap();
    for seed in args[4..].iter().map(|s| s.parse::<u64>().unwrap()) {
        let (mut h, recs) = simulate(&sc, seed, ScanPolicy::AidingOnly, 10.0).unwrap();
        h.filter.map_error_consider_only = consider;
        h.filter.along_track_constraint_deg = constraint;
        let out = run(&h, &recs, Aiding::GnssLidar, EPOCH_NS).unwrap();
        let r = summarize(&h, &[(score(&h, &recs, &out), out)], Aiding::GnssLidar, 0.0);
        println!(
            "seed {seed}: outage lat {:.3} max {:.3} along {:.3} nees {:.2} {:.2}",
            r.outage.rms_lateral_m,
            r.outage.max_lateral_m,
            r.outage.rms_along_m,
            r.nees_pos_mean,
            r.nees_att_mean
        );
    }
}
