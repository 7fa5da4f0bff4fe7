use lidar_ins::eval::*;
use lidar_ins::log::Record;
use lidar_ins::replay::Aiding;
fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let args: Vec<String> = std::env::args().collect();
    let sc = lidar_ins::sim::scenario::Scenario::load(&args[1]).unwrap();
    let (t0, t1): (f64, f64) = (args[2].parse().unwrap(), args[3].parse().unwrap());
    let seed = args.get(4).map(|s| s.parse().unwrap()).unwrap_or(sc.seed);
    let (h, recs, out) = simulate_and_run(&sc, seed, Aiding::GnssLidar).unwrap();
    let trj = sc.trajectory().unwrap();
    let world = sc.world(&trj);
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
    let rows: std::collections::HashMap<i64, &lidar_ins::replay::Row> =
        out.rows.iter().map(|r| (r.t_ns, r)).collect();
    for st in &out.lidar {
        let t = st.t_ns as f64 * 1e-9;
        if t < t0 || t > t1 {
            continue;
        }
        let Some(tr) = truth.get(&st.t_ns) else {
            continue;
        };
        let row = rows[&st.t_ns];
        let e = tr.p_g_i - row.p_g_i;
        println!(
            "t {t:.1} s{} err n {:.2} e {:.2} sig n {:.2} e {:.2} heading {:.0}",
            st.sensor,
            e.x,
            e.y,
            row.p_pos[(0, 0)].sqrt(),
            row.p_pos[(1, 1)].sqrt(),
            lidar_ins::conventions::yaw_pitch_roll(&tr.q_g_i)
                .0
                .to_degrees()
        );
        let ext = &h.lidars[st.sensor as usize].extrinsics;
        println!(
            "   preds {:?}",
            st.report
                .predictions
                .iter()
                .map(|p| (
                    p.0,
                    (p.1 * 1000.0).round() / 1000.0,
                    (p.2 * 100.0).round() / 100.0
                ))
                .collect::<Vec<_>>()
        );
        for lr in &st.report.lines {
            let l = &st.lines[lr.line];
            // which world wall explains the line with the true pose
            let best = world
                .walls
                .iter()
                .filter_map(|w| {
                    lidar_ins::fusion::plane_line::predict(
                        &w.normal, w.d, &tr.p_g_i, &tr.q_g_i, ext,
                    )
                    .map(|p| (w.id, (p.rho - l.rho).abs() + 10.0 * (p.phi - l.phi).abs()))
                })
                .min_by(|a, b| a.1.total_cmp(&b.1));
            println!(
                "   line ({:.3},{:.2}) n {} -> {:?} resid {:?} sqrtS {:?} | true wall {:?}",
                l.phi,
                l.rho,
                l.n_points,
                lr.plane_id,
                lr.residual.map(|r| [
                    (r[0] * 1000.0).round() / 1000.0,
                    (r[1] * 1000.0).round() / 1000.0
                ]),
                lr.s.map(|s| [s[0].sqrt(), s[3].sqrt()]),
                best
            );
        }
    }
}
