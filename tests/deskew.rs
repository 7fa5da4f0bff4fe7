//! Sweeping scanners (issue 11 §3): the simulator measures beam k at `t + k·Δt` from the pose
//! then, scans carry `Δt` through the log, and fusion's deskew (`fusion::deskew`) brings a
//! sweeping drive back to what instantaneous scans give; off, the sweep costs accuracy. The
//! full figure is `lidar-ins eval --scenario urban-canyon-sweep --runs 20 --json` (README).

mod common;

use lidar_ins::app::eval::evaluate_with;
use lidar_ins::eval::Report;
use lidar_ins::fusion::deskew::Deskew;
use lidar_ins::log::Record;
use lidar_ins::replay::Aiding;
use lidar_ins::sim::scenario::Scenario;

fn scans(recs: &[Record]) -> impl Iterator<Item = &lidar_ins::lidar::Scan> {
    recs.iter().filter_map(|r| match r {
        Record::Scan { scan, .. } => Some(scan),
        _ => None,
    })
}

#[test]
fn sweeping_scans_carry_their_beam_timing_through_the_log() {
    let (h, recs) = common::drive("urban-canyon-sweep", 3.0, 5);
    assert!(scans(&recs).count() > 100);
    for s in scans(&recs) {
        // 50 ms over 360 beam steps, in ns
        assert_eq!((s.time_increment_ns, s.scan_time_ns), (138_889, 50_000_000));
        assert_eq!(s.layout_error(), None);
    }
    let (_, instant) = common::drive("urban-canyon", 3.0, 5);
    assert!(scans(&instant).all(|s| s.time_increment_ns == 0 && s.scan_time_ns == 0));
    // through a log file and back
    let dir = common::temp_dir("deskew-log");
    let p = dir.path().join("sweep.jsonl");
    common::write_log(&p, &h, &recs);
    let back = lidar_ins::log::read_log(&p).unwrap().records;
    let timing = |r: &[Record]| -> Vec<(i64, i64)> {
        scans(r)
            .map(|s| (s.time_increment_ns, s.scan_time_ns))
            .collect()
    };
    assert_eq!(timing(&back), timing(&recs));
    // a scan written before the fields existed reads as instantaneous, and is written back alike
    let old = r#"{"type":"scan","sensor":0,"scan":{"t_ns":5,"sensor":"right","angle_min":-1.0,"angle_increment":0.01,"range_min":0.1,"range_max":80.0,"ranges":[1.0,2.0],"intensities":null}}"#;
    let r: Record = serde_json::from_str(old).unwrap();
    let Record::Scan { scan, .. } = &r else {
        panic!("a scan")
    };
    assert_eq!((scan.time_increment_ns, scan.scan_time_ns), (0, 0));
    assert_eq!(serde_json::to_string(&r).unwrap(), old);
}

/// `urban-canyon` or its sweeping variant, 150 s with a GNSS outage over the last 90 s (two
/// turns in it), `runs` seeds, deskew as given. So short a drive has not calibrated its biases
/// at GNSS loss and drifts tens of metres in all three cases: what is asserted here is the
/// measurements' quality (lines associated, NIS); the outage figure is eval's (README).
fn outage_eval(name: &str, deskew: Option<Deskew>, runs: usize) -> Report {
    let mut sc = Scenario::load(name).unwrap();
    sc.duration_s = Some(150.0);
    sc.gnss.outages_s = vec![[60.0, 150.0]];
    evaluate_with(&sc, sc.seed, runs, Aiding::GnssLidar, deskew).unwrap()
}

#[test]
fn deskew_brings_a_sweeping_drive_back_to_the_instantaneous_one() {
    let runs = 2;
    let instant = outage_eval("urban-canyon", None, runs);
    let on = outage_eval("urban-canyon-sweep", None, runs);
    let off = outage_eval("urban-canyon-sweep", Some(Deskew::Off), runs);
    // the paper's scans give the same figure with deskew on: an exact no-op there
    let instant_off = outage_eval("urban-canyon", Some(Deskew::Off), runs);
    let lat = |r: &Report| r.outage.rms_lateral_m;
    for (what, r) in [("instant", &instant), ("on", &on), ("off", &off)] {
        eprintln!(
            "{what}: outage lateral RMS {:.4} m, max {:.3} m, along {:.3} m; NIS {:.3}; \
             associated {}",
            lat(r),
            r.outage.max_lateral_m,
            r.outage.rms_along_m,
            r.lidar.nis_mean,
            r.lidar.lines_associated
        );
    }
    assert_eq!(lat(&instant).to_bits(), lat(&instant_off).to_bits());
    assert_eq!(
        instant.lidar.nis_mean.to_bits(),
        instant_off.lidar.nis_mean.to_bits()
    );
    // deskewed, the sweeping scans' lines associate and fit as the instantaneous ones do
    let assoc = |r: &Report| r.lidar.lines_associated as f64;
    let nis = |r: &Report| r.lidar.nis_mean;
    assert!(
        assoc(&on) >= 0.98 * assoc(&instant),
        "associated {}",
        assoc(&on)
    );
    assert!(nis(&on) <= 1.05 * nis(&instant), "NIS {}", nis(&on));
    // taken as instantaneous, many are gated out and the rest fit worse
    assert!(
        assoc(&off) < 0.85 * assoc(&on),
        "off: associated {}",
        assoc(&off)
    );
    assert!(nis(&off) > 1.15 * nis(&on), "off: NIS {}", nis(&off));
}

/// The lines of a sweeping scan, deskewed with the true motion, against the lines of the same
/// instantaneous scan (same seed: the same noise, beam for beam): |Δφ|, |Δρ| of matched lines
/// at the 50th and 95th percentiles, deskewed and raw.
#[test]
fn deskewed_lines_of_a_sweep_match_the_instantaneous_scan() {
    use lidar_ins::fusion::deskew::{correct_line, Motion, Sweep};
    use lidar_ins::lidar::Extractor;
    use lidar_ins::sim::sensors::{simulate, ScanPolicy};
    let secs = Some(60.0);
    let (sc_i, sc_s) = (
        common::scenario("urban-canyon", secs),
        common::scenario("urban-canyon-sweep", secs),
    );
    let (h, ri) = simulate(&sc_i, 7, ScanPolicy::AidingOnly, 10.0).unwrap();
    let (_, rs) = simulate(&sc_s, 7, ScanPolicy::AidingOnly, 10.0).unwrap();
    let tr = sc_s.trajectory().unwrap();
    let mut ex = lidar_ins::replay::extractors_for(&h).unwrap();
    let (mut fixed, mut raw) = (Vec::new(), Vec::new());
    let (mut li, mut ls) = (Vec::new(), Vec::new());
    let sensors = |r: &[Record]| -> Vec<(u8, lidar_ins::lidar::Scan)> {
        r.iter()
            .filter_map(|r| match r {
                Record::Scan { sensor, scan } => Some((*sensor, scan.clone())),
                _ => None,
            })
            .collect()
    };
    for ((k, a), (_, b)) in sensors(&ri).into_iter().zip(sensors(&rs)) {
        let e: &mut Extractor = &mut ex[k as usize];
        e.extract(&a, &mut li);
        e.extract(&b, &mut ls);
        let kin = tr.at(lidar_ins::conventions::ns_to_s(b.t_ns));
        let m = Motion {
            v_i: kin.q_g_i.inverse() * kin.v_g_i,
            omega_i: kin.omega_i,
        };
        let ext = &h.lidars[k as usize].extrinsics;
        for l in &ls {
            let c = correct_line(l, &Sweep::of(&b), &m, ext);
            // the instantaneous line nearest in (φ, ρ)
            let near = |x: &lidar_ins::lidar::ExtractedLine| {
                li.iter()
                    .map(|y| ((x.phi - y.phi).abs(), (x.rho - y.rho).abs()))
                    .min_by(|p, q| (p.0 * 10.0 + p.1).total_cmp(&(q.0 * 10.0 + q.1)))
            };
            if let (Some(f), Some(r)) = (near(&c), near(l)) {
                fixed.push(f);
                raw.push(r);
            }
        }
    }
    let pct = |v: &[(f64, f64)], q: f64| {
        let mut a: Vec<f64> = v.iter().map(|x| x.0).collect();
        let mut b: Vec<f64> = v.iter().map(|x| x.1).collect();
        a.sort_by(f64::total_cmp);
        b.sort_by(f64::total_cmp);
        let i = ((a.len() - 1) as f64 * q) as usize;
        (a[i], b[i])
    };
    for (what, v) in [("deskewed", &fixed), ("raw", &raw)] {
        eprintln!(
            "{what}: {} lines, |Δφ|, |Δρ| p50 {:?}, p95 {:?}",
            v.len(),
            pct(v, 0.5),
            pct(v, 0.95)
        );
    }
    // measured: deskewed p95 1.0 mrad / 2.2 cm, raw 20 mrad / 22 cm (the remainder: a line fit
    // to a sweep's bent point set is not the chord of its end points)
    assert!(fixed.len() > 500);
    let (f, r) = (pct(&fixed, 0.95), pct(&raw, 0.95));
    assert!(
        f.0 < 0.1 * r.0 && f.1 < 0.2 * r.1,
        "deskewed {f:?} vs raw {r:?}"
    );
    assert!(f.0 < 2e-3 && f.1 < 0.04, "deskewed {f:?}");
}

#[test]
#[ignore]
fn experiment_deskew_diagnostics() {
    use lidar_ins::fusion::deskew::{correct_line, end_points_moved, Motion, Sweep};
    use lidar_ins::lidar::{ExtractedLine, Extractor};
    use lidar_ins::sim::sensors::{simulate, ScanPolicy};
    for noisefree in [false, true] {
        let secs = Some(60.0);
        let (mut sc_i, mut sc_s) = (
            common::scenario("urban-canyon", secs),
            common::scenario("urban-canyon-sweep", secs),
        );
        if noisefree {
            for sc in [&mut sc_i, &mut sc_s] {
                for l in &mut sc.lidar {
                    l.sigma_range_m = 1e-5;
                    l.sigma_angle_rad = 1e-7;
                    l.dropout_prob = 0.0;
                }
            }
        }
        let (h, ri) = simulate(&sc_i, 7, ScanPolicy::AidingOnly, 10.0).unwrap();
        let (_, rs) = simulate(&sc_s, 7, ScanPolicy::AidingOnly, 10.0).unwrap();
        let tr = sc_s.trajectory().unwrap();
        let mut ex = lidar_ins::replay::extractors_for(&h).unwrap();
        let mut errs: Vec<[(f64, f64); 3]> = Vec::new();
        let mut worst = Vec::new();
        let (mut li, mut ls) = (Vec::new(), Vec::new());
        let sensors = |r: &[Record]| -> Vec<(u8, lidar_ins::lidar::Scan)> {
            r.iter()
                .filter_map(|r| match r {
                    Record::Scan { sensor, scan } => Some((*sensor, scan.clone())),
                    _ => None,
                })
                .collect()
        };
        for ((k, a), (_, b)) in sensors(&ri).into_iter().zip(sensors(&rs)) {
            let e: &mut Extractor = &mut ex[k as usize];
            e.extract(&a, &mut li);
            e.extract(&b, &mut ls);
            let kin = tr.at(lidar_ins::conventions::ns_to_s(b.t_ns));
            let m = Motion {
                v_i: kin.q_g_i.inverse() * kin.v_g_i,
                omega_i: kin.omega_i,
            };
            let ext = &h.lidars[k as usize].extrinsics;
            for l in &ls {
                let c = correct_line(l, &Sweep::of(&b), &m, ext);
                let o = end_points_moved(l, &Sweep::of(&b), &m, ext);
                let near = |x: &ExtractedLine| {
                    li.iter()
                        .map(|y| ((x.phi - y.phi).abs(), (x.rho - y.rho).abs(), *y))
                        .min_by(|p, q| (p.0 * 10.0 + p.1).total_cmp(&(q.0 * 10.0 + q.1)))
                };
                if let (Some(f), Some(g), Some(r)) = (near(&c), near(&o), near(l)) {
                    errs.push([(f.0, f.1), (g.0, g.1), (r.0, r.1)]);
                    worst.push((f.1, *l, c, f.2, m.omega_i.z, m.v_i.x));
                }
            }
        }
        let pct = |j: usize, q: f64| {
            let mut a: Vec<f64> = errs.iter().map(|x| x[j].0).collect();
            let mut b: Vec<f64> = errs.iter().map(|x| x[j].1).collect();
            a.sort_by(f64::total_cmp);
            b.sort_by(f64::total_cmp);
            let i = ((a.len() - 1) as f64 * q) as usize;
            (a[i], b[i])
        };
        eprintln!("noisefree {noisefree}: {} lines", errs.len());
        for (j, what) in [(0, "refit"), (1, "ends"), (2, "raw")] {
            eprintln!(
                "  {what}: p50 {:?} p90 {:?} p95 {:?} p99 {:?}",
                pct(j, 0.5),
                pct(j, 0.9),
                pct(j, 0.95),
                pct(j, 0.99)
            );
        }
        worst.sort_by(|a, b| b.0.total_cmp(&a.0));
        for w in worst.iter().take(12) {
            eprintln!(
                "  worst dρ {:.4}: raw φ {:.4} ρ {:.3} n {} ends {:?} | fixed φ {:.4} ρ {:.3} | inst φ {:.4} ρ {:.3} n {} ends {:?} | ωz {:.3} vx {:.2}",
                w.0, w.1.phi, w.1.rho, w.1.n_points, w.1.endpoints, w.2.phi, w.2.rho, w.3.phi, w.3.rho,
                w.3.n_points, w.3.endpoints, w.4, w.5
            );
        }
    }
}
