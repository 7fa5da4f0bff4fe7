//! The CARMEN reader and the extractor on real scans: each shipped log's header facts (beam
//! count, angular step, no-return code, counts), the SICK no-return codes, and sane lines
//! (printed with `--nocapture`; `lidar-ins bench carmen` prints them for the full logs).

use lidar_ins::lidar::carmen::{
    default_config, parse_line, read_log, read_log_with, report, BeamStep, CarmenOptions, NoReturn,
};
use lidar_ins::lidar::Extractor;
use std::f64::consts::PI;
use std::io::Write;
use std::path::{Path, PathBuf};

/// What each log is known to hold (counted independently with awk over the text).
struct Known {
    name: &'static str,
    beams: usize,
    step: f64,
    no_return_at_m: f64,
    saturation: bool,
    /// (scans, readings, no-returns) of the full log and of the 60-scan excerpt.
    full: (usize, u64, u64),
    first60: (usize, u64, u64),
}

const KNOWN: [Known; 3] = [
    Known {
        name: "intel",
        beams: 180,
        step: PI / 180.0,
        no_return_at_m: 81.83,
        saturation: false,
        full: (910, 163_800, 4172),
        first60: (60, 10_800, 519),
    },
    Known {
        name: "aces",
        beams: 180,
        step: PI / 180.0,
        no_return_at_m: 50.0,
        saturation: true,
        full: (440, 79_200, 620),
        first60: (60, 10_800, 83),
    },
    Known {
        name: "freiburg-079",
        beams: 360,
        step: PI / 360.0,
        no_return_at_m: 81.83,
        saturation: false,
        full: (4791, 1_724_760, 36_004),
        first60: (60, 21_600, 29),
    },
];

/// The full log when `shared/data` is present, otherwise the excerpt; and which it is.
fn path_of(name: &str) -> (PathBuf, bool) {
    let full = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/carmen")
        .join(format!("{name}-corrected.log.gz"));
    if full.exists() {
        return (full, true);
    }
    (excerpt_of(name), false)
}

/// The shipped 60-scan excerpt of a log.
fn excerpt_of(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/carmen")
        .join(format!("{name}-first60.log.gz"))
}

fn check_facts(k: &Known, path: &Path, counts: (usize, u64, u64)) {
    let log = read_log(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let f = &log.facts;
    assert_eq!(f.beams, k.beams, "{}", k.name);
    assert!(f.uniform_beams, "{}", k.name);
    assert!((f.angle_increment_rad - k.step).abs() < 1e-15, "{}", k.name);
    assert!(
        (f.no_return_at_m - k.no_return_at_m).abs() < 1e-6,
        "{}: {f:?}",
        k.name
    );
    assert_eq!(f.saturation_detected, k.saturation, "{}", k.name);
    assert_eq!((f.scans, f.readings, f.no_returns), counts, "{}", k.name);
    assert_eq!(f.non_ranges, 0, "{}", k.name);
    let s = &log.scans[0].scan;
    assert_eq!(s.angle_min, -PI / 2.0);
}

#[test]
fn each_shipped_log_has_its_header_facts() {
    for k in &KNOWN {
        let excerpt = excerpt_of(k.name);
        check_facts(k, &excerpt, k.first60);
        let (path, full) = path_of(k.name);
        if full {
            check_facts(k, &path, k.full);
        }
    }
}

#[test]
fn beam_step_is_carmens_table_and_closed_otherwise() {
    let c = BeamStep::Carmen;
    assert_eq!(c.step(180), PI / 180.0);
    assert_eq!(c.step(181), PI / 180.0);
    assert_eq!(c.step(360), PI / 360.0);
    assert_eq!(c.step(361), PI / 360.0);
    assert_eq!(c.step(401), PI / 720.0);
    assert_eq!(c.step(541), PI / 540.0);
    assert_eq!(c.step(91), PI / 90.0);
    assert_eq!(BeamStep::ClosedInterval.step(180), PI / 179.0);
    // a 181-beam scan ends at +90°: the last beam looks straight left
    let line = format!(
        "FLASER 181 {} 0 0 0 0 0 0 1.0 host 1.0",
        vec!["2.0"; 181].join(" ")
    );
    let s = parse_line(&line, 1, &CarmenOptions::default(), 81.0)
        .unwrap()
        .unwrap()
        .scan;
    assert!((s.angle(180) - PI / 2.0).abs() < 1e-12);
    assert!((s.angle(0) + PI / 2.0).abs() < 1e-12);
}

/// A small log written here: SICK codes below the log's maximum, a 1e30 reading, NaN and
/// negative readings — none becomes a point, and the threshold stays at the first code.
#[test]
fn codes_and_non_ranges_never_become_points() {
    let mut ranges: Vec<String> = (0..181)
        .map(|k| format!("{:.2}", 2.0 + (k % 37) as f64 * 0.1))
        .collect();
    let codes = [
        "81.83", "81.86", "81.87", "81.89", "81.90", "81.91", "1e30", "nan", "-1", "0",
    ];
    for (i, c) in codes.iter().enumerate() {
        ranges[10 + 7 * i] = c.to_string();
    }
    let dir = std::env::temp_dir().join(format!("carmen-codes-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("codes.log");
    let mut f = std::fs::File::create(&p).unwrap();
    for k in 0..5 {
        writeln!(
            f,
            "FLASER 181 {} 0 0 0 0 0 0 {k}.0 host {k}.0",
            ranges.join(" ")
        )
        .unwrap();
    }
    drop(f);
    let log = read_log(&p).unwrap();
    assert!((log.facts.no_return_at_m - 81.83).abs() < 1e-9);
    assert!(!log.facts.saturation_detected);
    assert_eq!(log.facts.no_returns, 5 * 7);
    assert_eq!(log.facts.non_ranges, 5 * 3);
    let mut ex = Extractor::new(default_config()).unwrap();
    let mut out = Vec::new();
    let oc = ex.extract(&log.scans[0].scan, &mut out);
    assert_eq!(oc.valid, 181 - codes.len() as u32);
    let pts = ex.points();
    assert!((0..pts.len()).all(|i| pts.r[i] >= 2.0 - 1e-6 && pts.r[i] <= 5.6 + 1e-6));
    // a configured threshold overrides the codes
    let opts = CarmenOptions {
        no_return: NoReturn::AtOrAbove(2.5),
        ..Default::default()
    };
    let log = read_log_with(&p, &opts).unwrap();
    let above: usize = (0..181)
        .filter(|&k| ranges[k].parse::<f64>().is_ok_and(|r| r >= 2.5 - 0.005))
        .count();
    assert_eq!(log.facts.no_returns, 5 * above as u64);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn real_scans_give_sane_lines() {
    for k in &KNOWN {
        let (path, _) = path_of(k.name);
        let log = read_log(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let rep = report(k.name, &log.scans, &default_config()).unwrap();
        eprintln!("{}", serde_json::to_string(&rep).unwrap());
        assert_eq!(rep.non_finite_or_non_spd, 0);
        assert!(
            rep.lines_per_scan > 1.0,
            "{}: {} lines per scan",
            k.name,
            rep.lines_per_scan
        );
        assert!(
            rep.assigned_fraction > 0.2,
            "{}: {}",
            k.name,
            rep.assigned_fraction
        );
        assert!(rep.matched_pairs > 0);
    }
}

/// Re-detection in the sensor frame does not depend on where the world origin is; in the world
/// frame it does (ρ there carries φ's error times the distance from the origin along the line).
#[test]
fn sensor_frame_redetection_ignores_the_world_origin() {
    let (path, _) = path_of(KNOWN[0].name);
    let mut log = read_log(&path).unwrap();
    log.scans.truncate(400);
    let base = report("base", &log.scans, &default_config()).unwrap();
    let (a, t) = (0.7f64, [500.0, -300.0]);
    for s in &mut log.scans {
        let [x, y, th] = s.pose;
        s.pose = [
            a.cos() * x - a.sin() * y + t[0],
            a.sin() * x + a.cos() * y + t[1],
            th + a,
        ];
    }
    let moved = report("moved", &log.scans, &default_config()).unwrap();
    eprintln!(
        "sensor {} -> {}, world {} -> {}",
        base.redetected_fraction_sensor,
        moved.redetected_fraction_sensor,
        base.redetected_fraction,
        moved.redetected_fraction
    );
    assert!((base.redetected_fraction_sensor - moved.redetected_fraction_sensor).abs() < 2e-3);
    assert!(base.redetected_fraction_sensor > 0.5);
    assert!((base.redetected_fraction - moved.redetected_fraction).abs() > 0.02);
}

#[test]
fn malformed_lines_are_errors_not_panics() {
    let o = CarmenOptions::default();
    assert!(parse_line("ODOM 1 2 3 0 0 0 1 h 1", 1, &o, 81.0)
        .unwrap()
        .is_none());
    assert!(parse_line("FLASER 3 1.0 2.0", 2, &o, 81.0).is_err());
    assert!(parse_line("FLASER x", 3, &o, 81.0).is_err());
    assert!(parse_line("FLASER 0", 4, &o, 81.0).is_err());
    assert!(
        parse_line("FLASER 2 1.0 nan 0 0 0 0 0 0 1.0 host 1.0", 5, &o, 81.0)
            .unwrap()
            .is_some()
    );
}

/// Lines a CARMEN log should never hold: bytes that are not text in a line of another kind are
/// ignored like any other non-FLASER message; a FLASER that is not text and a line over the
/// limit are refused with their line number (the overlong one read in bounded memory).
#[test]
fn binary_and_overlong_lines_are_named_not_fatal_to_memory() {
    use lidar_ins::lidar::carmen::{CarmenError, ParseProblem, MAX_LINE_BYTES};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("hostile.log");
    let flaser = "FLASER 2 1.0 2.0 0 0 0 0 0 0 1.0 host 1.0\n";
    let mut bytes = Vec::new();
    bytes.extend_from_slice(b"PARAM \xff\xfe binary\n");
    bytes.extend_from_slice(flaser.as_bytes());
    std::fs::write(&path, &bytes).unwrap();
    assert_eq!(read_log(&path).unwrap().scans.len(), 1);

    let problem = |bytes: &[u8]| {
        std::fs::write(&path, bytes).unwrap();
        match read_log(&path) {
            Err(CarmenError::InFile {
                path: p,
                line,
                what,
            }) => {
                assert_eq!(p, path, "the error names the file");
                (line, what)
            }
            other => panic!("expected a parse error, got {other:?}"),
        }
    };
    let mut not_text = bytes.clone();
    not_text.extend_from_slice(b"FLASER 2 1.0 \xff 0 0 0 0 0 0 1.0 host 1.0\n");
    assert_eq!(problem(&not_text), (3, ParseProblem::NotText));
    let mut long = bytes;
    long.extend(std::iter::repeat_n(b'1', MAX_LINE_BYTES + 1));
    assert_eq!(problem(&long), (3, ParseProblem::LineTooLong));
}

/// A map from the first half of each shipped excerpt (corrected poses, their 1σ calibrated on
/// the first half): every plane valid, the calibrated 1σ from the grid, and the held-out report
/// counts every second-half line (`lidar-ins bench carmen-map --json` gives the full logs').
#[test]
fn maps_from_corrected_poses_are_valid_and_checked_on_held_out_scans() {
    use lidar_ins::map::build::BuildParams;
    use lidar_ins::survey::carmen::{holdout, SIGMA_GRID_M};
    for k in &KNOWN {
        let excerpt = excerpt_of(k.name);
        let log = read_log(&excerpt).unwrap();
        let params = BuildParams {
            min_length_m: 2.0,
            min_lines: 5,
            ..Default::default()
        };
        let h = holdout(&log.scans, &default_config(), params, Default::default()).unwrap();
        println!("{}: {:?} {:?}", k.name, h.build, h.check);
        assert!(h.planes.iter().all(|p| p.validate().is_ok()), "{}", k.name);
        assert!(SIGMA_GRID_M.contains(&h.calibrated_sigma.position_m));
        assert_eq!(h.check.scans, log.scans.len() - log.scans.len() / 2);
        assert!(h.check.paired <= h.check.lines);
    }
}
