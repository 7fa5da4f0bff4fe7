//! Valid inputs made by the project's own simulator and writers, kept small so that one input
//! costs microseconds: a shortened drive, its header with a few planes, scans with few beams.

use lidar_ins::log::{Header, Record};
use lidar_ins::sim::scenario::Scenario;
use lidar_ins::sim::sensors::{simulate, ScanPolicy};
use std::path::PathBuf;
use std::sync::OnceLock;

/// Beams kept per simulated scan.
pub const SEED_BEAMS: usize = 48;

/// The first 0.3 s of the urban-canyon drive: a header with 4 planes, then a few records of
/// every kind (IMU, scans cut to [`SEED_BEAMS`] beams, GNSS, wheel speed, truth).
pub fn small_drive() -> &'static (Header, Vec<Record>) {
    static DRIVE: OnceLock<(Header, Vec<Record>)> = OnceLock::new();
    DRIVE.get_or_init(|| {
        let mut sc = Scenario::load("urban-canyon").expect("built-in scenario");
        sc.duration_s = Some(1.2);
        let (mut h, recs) = simulate(&sc, 7, ScanPolicy::All, 10.0).expect("simulate");
        h.map.truncate(4);
        h.lidars.truncate(1);
        let mut kept = Vec::new();
        let mut per_kind = std::collections::HashMap::new();
        for r in recs {
            let kind = std::mem::discriminant(&r);
            let n = per_kind.entry(kind).or_insert(0usize);
            *n += 1;
            let limit = if matches!(r, Record::Imu(_)) { 6 } else { 2 };
            if *n > limit {
                continue;
            }
            let mut r = r;
            if let Record::Scan { sensor, scan } = &mut r {
                if *sensor != 0 {
                    continue;
                }
                let skip = densest_window(scan);
                scan.angle_min += skip as f64 * scan.angle_increment;
                scan.ranges = scan.ranges[skip..skip + SEED_BEAMS].to_vec();
                scan.intensities = None;
            }
            kept.push(r);
        }
        (h, kept)
    })
}

/// The start of the [`SEED_BEAMS`] beams of a scan with the most returns (walls, not sky).
fn densest_window(scan: &lidar_ins::lidar::Scan) -> usize {
    let hit = |r: &f32| (*r as f64) < scan.range_max && (*r as f64) > scan.range_min;
    (0..=scan.ranges.len() - SEED_BEAMS)
        .max_by_key(|&k| {
            scan.ranges[k..k + SEED_BEAMS]
                .iter()
                .filter(|r| hit(r))
                .count()
        })
        .unwrap_or(0)
}

/// The drive as a JSON-Lines log (the project's `log::write_log`).
pub fn small_log_bytes() -> Vec<u8> {
    let (h, recs) = small_drive();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seed.jsonl");
    lidar_ins::log::write_log(&path, h, recs).unwrap();
    std::fs::read(&path).unwrap()
}

pub fn gzip(bytes: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

pub fn gunzip(bytes: &[u8]) -> Vec<u8> {
    use std::io::Read;
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(bytes)
        .read_to_end(&mut out)
        .unwrap();
    out
}

/// A folder for one target's input files: in memory (`/dev/shm`) when there is one.
pub fn scratch(tag: &str) -> tempfile::TempDir {
    let shm = PathBuf::from("/dev/shm");
    let prefix = format!("lidar-ins-fuzz-{tag}-");
    let mut b = tempfile::Builder::new();
    b.prefix(&prefix);
    if shm.is_dir() {
        b.tempdir_in(shm).unwrap()
    } else {
        b.tempdir().unwrap()
    }
}
