use lidar_ins::eval::*;
use lidar_ins::replay::Aiding;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let sc = lidar_ins::sim::scenario::Scenario::load(&args[1]).unwrap();
    let (t0, t1): (f64, f64) = (args[2].parse().unwrap(), args[3].parse().unwrap());
    let seed = args.get(4).map(|s| s.parse().unwrap()).unwrap_or(sc.seed);
    let (h, recs, out) = simulate_and_run(&sc, seed, Aiding::GnssLidar).unwrap();
    let s = score(&h, &recs, &out);
    let mut li = 0;
    for e in s.iter() {
        let t = e.t_ns as f64 * 1e-9;
        let (mut a, mut n) = (0, 0);
        while li < out.lidar.len() && out.lidar[li].t_ns <= e.t_ns {
            a += out.lidar[li].report.associated;
            n += out.lidar[li].lines.len();
            li += 1;
        }
        if t < t0 || t > t1 {
            continue;
        }
        println!(
            "t {:6.1} lat {:8.3} along {:8.3} sig n {:.3} e {:.3} nees {:8.2} assoc {a}/{n}",
            t, e.lateral, e.along, e.sigma.n_m, e.sigma.e_m, e.nees_pos
        );
    }
}
