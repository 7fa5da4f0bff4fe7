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

/// `urban-canyon` or its sweeping variant, 150 s (two turns) with GNSS throughout, `runs`
/// seeds, deskew as given: what is asserted here is the measurements' quality (lines
/// associated, NIS) on trajectories alike; the outage figure is eval's (README). With a GNSS
/// outage over the last 90 s so short a drive has not calibrated its biases and drifts: before
/// the along-track direction was held on a street all three runs drifted tens of metres alike;
/// with it the instantaneous run stays within metres (lateral RMS 3.3 m) and the sweeping one
/// does not (22.9 m), and the lines a drifted estimate associates measure the drift, not the
/// deskew.
fn drive_eval(name: &str, deskew: Option<Deskew>, runs: usize) -> Report {
    let mut sc = Scenario::load(name).unwrap();
    sc.duration_s = Some(150.0);
    sc.gnss.outages_s = vec![];
    evaluate_with(&sc, sc.seed, runs, Aiding::GnssLidar, deskew).unwrap()
}

#[test]
fn deskew_brings_a_sweeping_drive_back_to_the_instantaneous_one() {
    let runs = 2;
    let instant = drive_eval("urban-canyon", None, runs);
    let on = drive_eval("urban-canyon-sweep", None, runs);
    let off = drive_eval("urban-canyon-sweep", Some(Deskew::Off), runs);
    // the paper's scans give the same figure with deskew on: an exact no-op there
    let instant_off = drive_eval("urban-canyon", Some(Deskew::Off), runs);
    let lat = |r: &Report| r.overall.rms_lateral_m;
    for (what, r) in [("instant", &instant), ("on", &on), ("off", &off)] {
        eprintln!(
            "{what}: lateral RMS {:.4} m, max {:.3} m; NIS {:.3}; associated {}",
            lat(r),
            r.overall.max_lateral_m,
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

/// Matched lines' (|Δφ|, |Δρ|): refitted, end points moved alone, raw.
type LineErrors = [Vec<(f64, f64)>; 3];

/// The lines of 60 s of a sweeping drive, deskewed with the true motion, against the lines of
/// the same instantaneous scans (same seed: the same noise, beam for beam), each matched to
/// the instantaneous line nearest in (φ, ρ); with `noise_free` ranges exact and no dropouts.
/// Also the time per scan of the refit and of the end-point move (µs).
fn line_errors(noise_free: bool) -> (LineErrors, f64, f64) {
    use lidar_ins::fusion::deskew::{correct_line, end_points_moved, Motion, Sweep};
    use lidar_ins::lidar::{ExtractedLine, Extractor};
    use lidar_ins::sim::sensors::{simulate, ScanPolicy};
    let secs = Some(60.0);
    let (mut sc_i, mut sc_s) = (
        common::scenario("urban-canyon", secs),
        common::scenario("urban-canyon-sweep", secs),
    );
    if noise_free {
        for l in sc_i.lidar.iter_mut().chain(sc_s.lidar.iter_mut()) {
            (l.sigma_range_m, l.sigma_angle_rad, l.dropout_prob) = (1e-5, 1e-7, 0.0);
        }
    }
    let (h, ri) = simulate(&sc_i, 7, ScanPolicy::AidingOnly, 10.0).unwrap();
    let (_, rs) = simulate(&sc_s, 7, ScanPolicy::AidingOnly, 10.0).unwrap();
    let tr = sc_s.trajectory().unwrap();
    let mut ex = lidar_ins::replay::extractors_for(&h).unwrap();
    let mut errs: LineErrors = Default::default();
    let (mut li, mut ls) = (Vec::new(), Vec::new());
    let mut times = [std::time::Duration::ZERO; 2];
    let mut n_scans = 0u32;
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
        let (ext, sweep) = (&h.lidars[k as usize].extrinsics, Sweep::of(&b));
        let mut timed = |i: usize, f: &dyn Fn(&ExtractedLine) -> ExtractedLine| {
            let t0 = std::time::Instant::now();
            let v: Vec<ExtractedLine> = ls.iter().map(f).collect();
            times[i] += t0.elapsed();
            v
        };
        let refit = timed(0, &|l| correct_line(l, &sweep, &m, ext));
        let moved = timed(1, &|l| end_points_moved(l, &sweep, &m, ext));
        n_scans += 1;
        let near = |x: &ExtractedLine| {
            li.iter()
                .map(|y| ((x.phi - y.phi).abs(), (x.rho - y.rho).abs()))
                .min_by(|p, q| (p.0 * 10.0 + p.1).total_cmp(&(q.0 * 10.0 + q.1)))
        };
        for ((l, c), o) in ls.iter().zip(&refit).zip(&moved) {
            if let (Some(f), Some(g), Some(r)) = (near(c), near(o), near(l)) {
                errs[0].push(f);
                errs[1].push(g);
                errs[2].push(r);
            }
        }
    }
    let per_scan = |t: std::time::Duration| t.as_secs_f64() * 1e6 / n_scans as f64;
    (errs, per_scan(times[0]), per_scan(times[1]))
}

/// The `q` quantiles of |Δφ| and of |Δρ|.
fn pct(v: &[(f64, f64)], q: f64) -> (f64, f64) {
    let mut a: Vec<f64> = v.iter().map(|x| x.0).collect();
    let mut b: Vec<f64> = v.iter().map(|x| x.1).collect();
    a.sort_by(f64::total_cmp);
    b.sort_by(f64::total_cmp);
    let i = ((a.len() - 1) as f64 * q) as usize;
    (a[i], b[i])
}

fn print_errors(what: &str, errs: &LineErrors) {
    for (how, v) in ["refit", "end points", "raw"].iter().zip(errs) {
        eprintln!(
            "{what}, {how}: {} lines, |Δφ|, |Δρ| p50 {:?}, p95 {:?}",
            v.len(),
            pct(v, 0.5),
            pct(v, 0.95)
        );
    }
}

/// Deskewed with the true motion, a sweep's lines match the same instantaneous scans' to what
/// the two scans' differences leave (measured, noisy: refit p95 1.0 mrad / 2.3 cm, the end
/// points moved alone the same, raw 20 mrad / 22 cm). That remainder is not the sweep's bend
/// (the refit removes nine tenths of it, unit tests in `fusion::deskew`): with noise-free
/// scans it falls to a tenth. It is the same beam noise on other points of a wall, and walls
/// broken into other pieces.
#[test]
fn deskewed_lines_of_a_sweep_match_the_instantaneous_scan() {
    let (noisy, t_refit, t_ends) = line_errors(false);
    let (exact, _, _) = line_errors(true);
    print_errors("noisy", &noisy);
    print_errors("noise-free", &exact);
    eprintln!("µs per scan: refit {t_refit:.1}, end points {t_ends:.2}");
    assert!(noisy[0].len() > 500 && exact[0].len() > 500);
    let (f, r) = (pct(&noisy[0], 0.95), pct(&noisy[2], 0.95));
    assert!(
        f.0 < 0.1 * r.0 && f.1 < 0.2 * r.1,
        "deskewed {f:?} vs raw {r:?}"
    );
    assert!(f.0 < 2e-3 && f.1 < 0.04, "deskewed {f:?}");
    let e = pct(&exact[0], 0.95);
    assert!(
        e.0 < 0.2 * f.0 && e.1 < 0.1 * f.1,
        "noise-free {e:?} vs noisy {f:?}"
    );
}
