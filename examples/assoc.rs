use lidar_ins::eval::*;
use lidar_ins::log::Record;
use lidar_ins::replay::Aiding;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let sc = lidar_ins::sim::scenario::Scenario::load(&args[1]).unwrap();
    let (t0, t1): (f64, f64) = (args[2].parse().unwrap(), args[3].parse().unwrap());
    let (h, recs, out) = simulate_and_run(&sc, sc.seed, Aiding::GnssLidar).unwrap();
    let truth: std::collections::HashMap<i64, lidar_ins::log::Truth> = recs
        .iter()
        .filter_map(|r| {
            if let Record::Truth(t) = r {
                Some((t.t_ns, *t))
            } else {
                None
            }
        })
        .collect();
    let trj = sc.trajectory().unwrap();
    let world = sc.world(&trj);
    let mut wrong = 0;
    let mut total = 0;
    for st in &out.lidar {
        let t = st.t_ns as f64 * 1e-9;
        let Some(tr) = truth.get(&st.t_ns) else {
            continue;
        };
        let ext = &h.lidars[st.sensor as usize].extrinsics;
        for lr in &st.report.lines {
            let Some(pid) = lr.plane_id else { continue };
            let pl = h.map.iter().find(|p| p.id == pid).unwrap();
            let tp =
                lidar_ins::fusion::plane_line::predict(&pl.normal, pl.d, &tr.p_g_i, &tr.q_g_i, ext);
            let l = &st.lines[lr.line];
            let bad = match tp {
                Some(p) => (p.rho - l.rho).abs() > 0.3 || (p.phi - l.phi).abs() > 0.05,
                None => true,
            };
            total += 1;
            if bad {
                wrong += 1;
            }
            if t >= t0 && t <= t1 && bad {
                for q in &h.map {
                    if let Some(pp) = lidar_ins::fusion::plane_line::predict(
                        &q.normal, q.d, &tr.p_g_i, &tr.q_g_i, ext,
                    ) {
                        if (pp.rho - l.rho).abs() < 0.1 && (pp.phi - l.phi).abs() < 0.05 {
                            let c = q.extent.center();
                            println!("    truth-match plane {} center {:.1},{:.1} len {:.1}  veh {:.1},{:.1}", q.id, c.x, c.y, q.extent.u.norm(), tr.p_g_i.x, tr.p_g_i.y);
                        }
                    }
                }
                let wt = world.walls.iter().find(|w| w.id == pid).unwrap();
                println!(
                    "    world wall {} pred {:?} normal {:?} d {:.3} | map normal {:?} d {:.3}",
                    pid,
                    lidar_ins::fusion::plane_line::predict(
                        &wt.normal, wt.d, &tr.p_g_i, &tr.q_g_i, ext
                    )
                    .map(|p| (p.phi, p.rho)),
                    wt.normal,
                    wt.d,
                    pl.normal,
                    pl.d
                );
                let c = pl.extent.center();
                println!(
                    "    assoc plane center {:.1},{:.1} len {:.1} endpoints {:?}",
                    c.x,
                    c.y,
                    pl.extent.u.norm(),
                    l.endpoints
                );
                println!(
                    "t {t:.1} s{} plane {pid} meas ({:.3},{:.2}) pred {:?} true-pred {:?} n {}",
                    st.sensor,
                    l.phi,
                    l.rho,
                    lr.predicted,
                    tp.map(|p| (p.phi, p.rho)),
                    l.n_points
                );
            }
        }
    }
    println!("wrong {wrong} of {total}");
}
