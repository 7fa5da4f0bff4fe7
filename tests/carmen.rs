//! The extractor on real scans (CARMEN logs): no panic, finite lines with positive-definite
//! P_χ, and the report figures (printed with `--nocapture`; `lidar-ins bench carmen` prints them
//! for the full logs).

use lidar_ins::lidar::carmen::{default_config, read_log, report};
use std::path::{Path, PathBuf};

fn logs() -> Vec<(String, PathBuf)> {
    let full = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/carmen");
    let small = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/carmen");
    ["intel", "aces", "freiburg-079"]
        .iter()
        .map(|n| {
            let f = full.join(format!("{n}-corrected.log.gz"));
            let p = if f.exists() {
                f
            } else {
                small.join(format!("{n}-first60.log.gz"))
            };
            (n.to_string(), p)
        })
        .collect()
}

#[test]
fn real_scans_give_sane_lines() {
    for (name, path) in logs() {
        let scans = read_log(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(scans.len() >= 60, "{name}: {} scans", scans.len());
        let n = scans[0].scan.ranges.len();
        assert!(n == 180 || n == 360, "{name}: {n} beams");
        let rep = report(&name, &scans, &default_config());
        eprintln!("{}", serde_json::to_string(&rep).unwrap());
        assert_eq!(rep.non_finite_or_non_spd, 0);
        assert!(
            rep.lines_per_scan > 1.0,
            "{name}: walls are found ({} lines per scan)",
            rep.lines_per_scan
        );
        assert!(
            rep.assigned_fraction > 0.2,
            "{name}: {}",
            rep.assigned_fraction
        );
        assert!(rep.matched_pairs > 0);
    }
}

#[test]
fn malformed_lines_are_errors_not_panics() {
    use lidar_ins::lidar::carmen::parse_line;
    assert!(parse_line("ODOM 1 2 3 0 0 0 1 h 1", 1, None)
        .unwrap()
        .is_none());
    assert!(parse_line("FLASER 3 1.0 2.0", 2, None).is_err());
    assert!(parse_line("FLASER x", 3, None).is_err());
    assert!(parse_line("FLASER 0", 4, None).is_err());
    assert!(
        parse_line("FLASER 2 1.0 nan 0 0 0 0 0 0 1.0 host 1.0", 5, None)
            .unwrap()
            .is_some()
    );
}
