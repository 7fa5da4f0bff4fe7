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
pub fn parse_line(
    line: &str,
    lineno: usize,
    range_max: Option<f64>,
) -> Result<Option<CarmenScan>, CarmenError> {
    let mut it = line.split_ascii_whitespace();
    if it.next() != Some("FLASER") {
        return Ok(None);
    }
    let err = |why: &str| CarmenError::Parse {
        line: lineno,
        why: why.to_string(),
    };
    let n: usize = it
        .next()
        .ok_or_else(|| err("missing beam count"))?
        .parse()
        .map_err(|_| err("bad beam count"))?;
    if n == 0 || n > 10_000 {
        return Err(err("beam count out of range"));
    }
    let mut ranges = Vec::with_capacity(n);
    for _ in 0..n {
        let v: f32 = it
            .next()
            .ok_or_else(|| err("too few ranges"))?
            .parse()
            .map_err(|_| err("bad range"))?;
        ranges.push(v);
    }
    let mut nums = [0.0f64; 7];
    for v in nums.iter_mut() {
        *v = it
            .next()
            .ok_or_else(|| err("missing pose or timestamp"))?
            .parse()
            .map_err(|_| err("bad pose or timestamp"))?;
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
    Ok(Some(CarmenScan {
        scan,
        pose: [nums[0], nums[1], nums[2]],
    }))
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
    let marker = out
        .iter()
        .flat_map(|s| s.scan.ranges.iter())
        .fold(0.0f32, |m, &r| if r.is_finite() { m.max(r) } else { m });
    for s in &mut out {
        s.scan.range_max = marker as f64 - 0.005;
    }
    Ok(out)
}

use super::{ExtractedLine, Extractor, ExtractorConfig};
use crate::conventions::wrap_angle;
use nalgebra::{Matrix2, Vector2};
use serde::Serialize;

/// Extractor settings for these SICK-class logs (1° beams, centimetre ranges).
pub fn default_config() -> ExtractorConfig {
    ExtractorConfig {
        sigma_range_m: 0.02,
        sigma_angle_rad: 1e-3,
        ..ExtractorConfig::default()
    }
}

/// What the extractor makes of a real log.
#[derive(Debug, Clone, Serialize)]
pub struct LogReport {
    pub log: String,
    pub scans: usize,
    pub lines_per_scan: f64,
    /// Valid returns that ended in a line.
    pub assigned_fraction: f64,
    /// Σ r²/σ² per degree of freedom over all lines (≈ 1 when the noise model fits).
    pub normalized_residual: f64,
    /// Lines of scan k+1 matched to a line of scan k in the world frame (corrected poses).
    pub matched_pairs: usize,
    /// Median Mahalanobis distance (√d², on P_χ,k + P_χ,k+1) of matched pairs, and its square.
    pub median_mahalanobis: f64,
    pub median_mahalanobis_sq: f64,
    pub non_finite_or_non_spd: usize,
}

/// A line moved from the sensor at `pose` into the world frame, with its covariance.
pub fn to_world(l: &ExtractedLine, pose: [f64; 3]) -> (Vector2<f64>, Matrix2<f64>) {
    let phi = l.phi + pose[2];
    let (s, c) = phi.sin_cos();
    let mut rho = l.rho + pose[0] * c + pose[1] * s;
    let mut j = Matrix2::new(1.0, 0.0, -pose[0] * s + pose[1] * c, 1.0);
    let mut phi_w = phi;
    if rho < 0.0 {
        rho = -rho;
        phi_w += std::f64::consts::PI;
        j[(1, 0)] = -j[(1, 0)];
        j[(1, 1)] = -1.0;
    }
    (
        Vector2::new(wrap_angle(phi_w), rho),
        j * l.cov * j.transpose(),
    )
}

pub fn report(name: &str, scans: &[CarmenScan], cfg: &ExtractorConfig) -> LogReport {
    let mut ex = Extractor::new(cfg.clone()).expect("valid config");
    let mut lines = Vec::new();
    let mut prev: Vec<(Vector2<f64>, Matrix2<f64>)> = Vec::new();
    let (mut n_lines, mut valid, mut assigned, mut chi2, mut dof, mut bad) =
        (0usize, 0u64, 0u64, 0.0, 0.0, 0usize);
    let mut d2s = Vec::new();
    for s in scans {
        let oc = ex.extract(&s.scan, &mut lines);
        n_lines += lines.len();
        valid += oc.valid as u64;
        assigned += oc.assigned_points as u64;
        let mut cur = Vec::with_capacity(lines.len());
        for l in &lines {
            let ok = l.phi.is_finite()
                && l.rho.is_finite()
                && l.cov.iter().all(|v| v.is_finite())
                && l.cov[(0, 0)] > 0.0
                && l.cov.determinant() > 0.0;
            if !ok {
                bad += 1;
                continue;
            }
            chi2 += l.chi2_per_dof * (l.n_points as f64 - 2.0);
            dof += l.n_points as f64 - 2.0;
            cur.push(to_world(l, s.pose));
        }
        // the same wall in consecutive scans: nearest line within 5° and 0.3 m
        for (c, pc) in &cur {
            let best = prev
                .iter()
                .filter(|(p, _)| {
                    wrap_angle(c.x - p.x).abs() < 5f64.to_radians() && (c.y - p.y).abs() < 0.3
                })
                .map(|(p, pp)| {
                    let d = Vector2::new(wrap_angle(c.x - p.x), c.y - p.y);
                    (pc + pp)
                        .try_inverse()
                        .map_or(f64::INFINITY, |si| (d.transpose() * si * d)[0])
                });
            if let Some(m) = best.fold(None, |a: Option<f64>, v| Some(a.map_or(v, |a| a.min(v)))) {
                d2s.push(m);
            }
        }
        prev = cur;
    }
    d2s.sort_by(|a, b| a.total_cmp(b));
    let med = d2s.get(d2s.len() / 2).copied().unwrap_or(f64::NAN);
    LogReport {
        log: name.into(),
        scans: scans.len(),
        lines_per_scan: n_lines as f64 / scans.len().max(1) as f64,
        assigned_fraction: assigned as f64 / valid.max(1) as f64,
        normalized_residual: chi2 / dof.max(1.0),
        matched_pairs: d2s.len(),
        median_mahalanobis: med.sqrt(),
        median_mahalanobis_sq: med,
        non_finite_or_non_spd: bad,
    }
}
