//! The JSON-Lines log reader (`log::read_log`) and the CARMEN reader (`lidar::carmen`) on
//! mutated files, plain and gzip-compressed (the first input byte chooses; for CARMEN it also
//! chooses the reader's options).

use super::engine::Target;
use super::seeds;
use lidar_ins::lidar::carmen::{self, BeamStep, CarmenOptions, NoReturn};
use std::path::{Path, PathBuf};

/// A file of the input's bytes (gzip when `gz`; the bytes are then the compressed stream).
fn write_input(dir: &Path, name: &str, gz: bool, bytes: &[u8]) -> PathBuf {
    let path = dir.join(if gz {
        format!("{name}.gz")
    } else {
        name.to_string()
    });
    std::fs::write(&path, bytes).unwrap();
    path
}

pub fn log_target() -> Target {
    let plain = seeds::small_log_bytes();
    let gz = seeds::gzip(&plain);
    Target {
        name: "log",
        seeds: vec![[vec![0], plain].concat(), [vec![1], gz].concat()],
        max_len: 1 << 20,
        // every record is held (a log is read whole); a gzip stream may expand
        alloc_bound: |n| (64 << 20) + 64 * n,
    }
}

pub fn log_check(dir: &Path, data: &[u8]) {
    let (mode, rest) = data.split_first().unwrap_or((&0, &[]));
    let path = write_input(dir, "in.jsonl", mode & 1 == 1, rest);
    if let Ok(log) = lidar_ins::log::read_log(&path) {
        super::engine::reached();
        assert_eq!(log.header.format, lidar_ins::log::FORMAT);
        assert_eq!(log.header.version, lidar_ins::log::VERSION);
        assert!(!log
            .records
            .iter()
            .any(|r| matches!(r, lidar_ins::log::Record::Header(_))));
        assert!(log.skipped.len() <= lidar_ins::log::MAX_SKIPS_KEPT);
        assert!(log.skipped.len() <= log.skipped_total);
        let lidars = log.header.lidars.len();
        assert!(log.records.iter().all(|r| match r {
            lidar_ins::log::Record::Scan { sensor, .. } => (*sensor as usize) < lidars,
            _ => true,
        }));
    }
}

/// The first three FLASER lines of each excerpt in `tests/data/carmen/`.
fn carmen_lines() -> Vec<u8> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/carmen");
    let mut out = Vec::new();
    for f in [
        "intel-first60.log.gz",
        "aces-first60.log.gz",
        "freiburg-079-first60.log.gz",
    ] {
        let text = seeds::gunzip(&std::fs::read(dir.join(f)).unwrap());
        for l in text.split(|&b| b == b'\n').take(3) {
            out.extend_from_slice(l);
            out.push(b'\n');
        }
    }
    out
}

pub fn carmen_target() -> Target {
    let plain = carmen_lines();
    let gz = seeds::gzip(&plain);
    let one_scan: Vec<u8> = plain.split(|&b| b == b'\n').next().unwrap().to_vec();
    Target {
        name: "carmen",
        seeds: vec![
            [vec![0], plain].concat(),
            [vec![1], gz].concat(),
            [vec![0], b"# comment\nODOM 1 2 3\n".to_vec(), one_scan].concat(),
        ],
        max_len: 1 << 18,
        alloc_bound: |n| (32 << 20) + 64 * n,
    }
}

const STEPS: [f64; 6] = [0.0, -0.01, f64::NAN, f64::INFINITY, 1e-12, 0.5];
const LIMITS: [f64; 6] = [10.0, f64::NAN, f64::NEG_INFINITY, -1.0, 0.0, 1e30];

/// Reader options from the mode byte: beam step (bits 1–3), no-return rule (4–6), range min (7).
fn options(mode: u8) -> CarmenOptions {
    let step = (mode >> 1) & 7;
    let no_ret = (mode >> 4) & 7;
    CarmenOptions {
        beam_step: match step {
            0 | 1 => BeamStep::Carmen,
            2 => BeamStep::ClosedInterval,
            k => BeamStep::Fixed(STEPS[k as usize - 2]),
        },
        no_return: match no_ret {
            0 | 1 => NoReturn::SickCodes,
            k => NoReturn::AtOrAbove(LIMITS[k as usize - 2]),
        },
        range_min_m: if mode >> 7 == 0 { 0.05 } else { f64::NAN },
    }
}

pub fn carmen_check(dir: &Path, data: &[u8]) {
    let (mode, rest) = data.split_first().unwrap_or((&0, &[]));
    let opts = options(*mode);
    let gz = mode & 1 == 1;
    if !gz {
        let text = String::from_utf8_lossy(rest);
        for (i, line) in text.lines().enumerate() {
            let _ = carmen::parse_line(line, i + 1, &opts, f64::INFINITY);
        }
    }
    let path = write_input(dir, "in.log", gz, rest);
    let Ok(log) = carmen::read_log_with(&path, &opts) else {
        return;
    };
    super::engine::reached();
    let f = &log.facts;
    assert_eq!(f.scans, log.scans.len());
    let readings: usize = log.scans.iter().map(|s| s.scan.ranges.len()).sum();
    assert_eq!(f.readings, readings as u64);
    assert!(f.no_returns + f.non_ranges <= f.readings);
    // the extractor over the first scans: lines are finite and SPD, whatever the log says
    let first = &log.scans[..log.scans.len().min(2)];
    let rep = carmen::report("fuzz", first, &carmen::default_config()).unwrap();
    assert_eq!(rep.non_finite_or_non_spd, 0, "non-finite or non-SPD lines");
}
