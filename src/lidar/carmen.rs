//! Reader for CARMEN laser logs (`FLASER` lines), as in `shared/data/carmen/`.
//!
//! `FLASER n r_1 … r_n x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp`:
//! n ranges (m) over 180° from −90° (right) to +90° (left), the corrected pose (m, m, rad) and
//! timestamps (s). Beam k is at −π/2 + k·π/n (CARMEN's own convention for n = 180 or 360).

use super::scan::Scan;
use crate::conventions::s_to_ns;
use std::io::BufRead;

/// One FLASER message: the scan and the corrected robot pose in the world frame.
#[derive(Debug, Clone)]
pub struct CarmenScan {
    pub scan: Scan,
    /// Corrected pose (x, y, θ) of the robot (m, m, rad).
    pub pose: [f64; 3],
}

#[derive(Debug, thiserror::Error)]
pub enum CarmenError {
    #[error("line {line}: {why}")]
    Parse { line: usize, why: String },
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// Parse one `FLASER` line; `None` for other message types.
pub fn parse_line(line: &str, lineno: usize, range_max: Option<f64>) -> Result<Option<CarmenScan>, CarmenError> {
    let mut it = line.split_ascii_whitespace();
    if it.next() != Some("FLASER") {
        return Ok(None);
    }
    let err = |why: &str| CarmenError::Parse { line: lineno, why: why.to_string() };
    let n: usize = it.next().ok_or_else(|| err("missing beam count"))?.parse().map_err(|_| err("bad beam count"))?;
    if n == 0 || n > 10_000 {
        return Err(err("beam count out of range"));
    }
    let mut ranges = Vec::with_capacity(n);
    for _ in 0..n {
        let v: f32 = it.next().ok_or_else(|| err("too few ranges"))?.parse().map_err(|_| err("bad range"))?;
        ranges.push(v);
    }
    let mut nums = [0.0f64; 7];
    for v in nums.iter_mut() {
        *v = it.next().ok_or_else(|| err("missing pose or timestamp"))?.parse().map_err(|_| err("bad pose or timestamp"))?;
    }
    let inc = std::f64::consts::PI / n as f64;
    let scan = Scan {
        t_ns: s_to_ns(nums[6]),
        sensor: "front".into(),
        angle_min: -std::f64::consts::FRAC_PI_2,
        angle_increment: inc,
        range_min: 0.05,
        range_max: range_max.unwrap_or(81.83) - 0.005,
        ranges,
        intensities: None,
    };
    Ok(Some(CarmenScan { scan, pose: [nums[0], nums[1], nums[2]] }))
}

/// Read every FLASER scan of a (optionally gzip-compressed) CARMEN log.
pub fn read_log(path: &std::path::Path) -> Result<Vec<CarmenScan>, CarmenError> {
    let file = std::fs::File::open(path)?;
    let reader: Box<dyn BufRead> = if path.extension().is_some_and(|e| e == "gz") {
        Box::new(std::io::BufReader::new(flate2::read::GzDecoder::new(file)))
    } else {
        Box::new(std::io::BufReader::new(file))
    };
    let mut out = Vec::new();
    for (i, line) in reader.lines().enumerate() {
        let line = line?;
        if let Some(s) = parse_line(&line, i + 1, None)? {
            out.push(s);
        }
    }
    // Each log marks no-returns with its scanner's maximum reading (81.83, 50 or 81.91 m):
    // the largest value in the log is that marker.
    let marker = out.iter().flat_map(|s| s.scan.ranges.iter()).fold(0.0f32, |m, &r| if r.is_finite() { m.max(r) } else { m });
    for s in &mut out {
        s.scan.range_max = marker as f64 - 0.005;
    }
    Ok(out)
}
