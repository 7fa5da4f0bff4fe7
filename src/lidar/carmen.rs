//! Reader for CARMEN laser logs (`FLASER` lines), as in `shared/data/carmen/`.
//!
//! `FLASER n r_1 … r_n x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp`:
//! n ranges (m), the corrected pose (m, m, rad) and timestamps (s). Beam k is at
//! `−π/2 + k·step` ([`BeamStep`]); readings the scanner uses as codes are no-returns
//! ([`NoReturn`]) and never become points.

use super::scan::Scan;
use super::{ExtractedLine, Extractor, ExtractorConfig};
use crate::conventions::{s_to_ns, wrap_angle};
use crate::lines::{BoundedLines, Line};
use nalgebra::{Matrix2, Vector2};
use serde::Serialize;
use std::f64::consts::PI;
use std::io::BufRead;

/// One FLASER message: the scan and the corrected robot pose in the world frame.
#[derive(Debug, Clone)]
pub struct CarmenScan {
    pub scan: Scan,
    /// Corrected pose (x, y, θ) of the robot (m, m, rad).
    pub pose: [f64; 3],
}

/// Angular step of an `n`-beam FLASER scan (which carries no layout of its own).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum BeamStep {
    /// CARMEN's own table (`carmen_laser_guess_angle_increment`): 180/181 beams 1°, 360/361
    /// beams 0.5°, 400/401 beams 0.25° (a 181-beam scan spans the closed 180°, a 180-beam one
    /// drops the last beam); any other count spreads n beams over the closed 180°: π/(n−1).
    Carmen,
    /// n beams over the closed 180° for every n: π/(n−1).
    ClosedInterval,
    /// A known step (rad).
    Fixed(f64),
}

impl BeamStep {
    pub fn step(&self, n: usize) -> f64 {
        match *self {
            BeamStep::Carmen => match n {
                180 | 181 => PI / 180.0,
                360 | 361 => PI / 360.0,
                400 | 401 => PI / 720.0,
                _ => PI / (n.max(2) - 1) as f64,
            },
            BeamStep::ClosedInterval => PI / (n.max(2) - 1) as f64,
            BeamStep::Fixed(s) => s,
        }
    }
}

/// First code of the SICK LMS 2xx centimetre mode: 8183 (81.83 m) means "measured value above
/// the maximum"; 8184–8191 are error codes (dazzle, signal too weak, …): none is a range.
pub const SICK_CM_FIRST_CODE_M: f64 = 81.83;

/// Which readings are no-returns.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum NoReturn {
    /// The SICK codes (≥ [`SICK_CM_FIRST_CODE_M`]), and the log's saturation value when it has
    /// one: the largest reading below the codes, when it recurs in at least
    /// [`SATURATION_MIN_SHARE`] of the beams (a driver that clips no-returns to its maximum, as
    /// the aces log's 50 m). A single huge reading (1e30) is a code, not a new maximum.
    SickCodes,
    /// Every reading at or above this value (m).
    AtOrAbove(f64),
}

/// A reading below the codes recurring in this share of all beams is a saturation value.
pub const SATURATION_MIN_SHARE: f64 = 0.002;

/// Readings are centimetres: a no-return threshold is compared half a centimetre below.
const HALF_CM: f64 = 0.005;

/// How to read a CARMEN log.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CarmenOptions {
    pub beam_step: BeamStep,
    pub no_return: NoReturn,
    /// Readings below this (m) are not ranges (the scanner's minimum).
    pub range_min_m: f64,
}

impl Default for CarmenOptions {
    fn default() -> Self {
        Self {
            beam_step: BeamStep::Carmen,
            no_return: NoReturn::SickCodes,
            range_min_m: 0.05,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CarmenError {
    #[error("line {line}: {what}")]
    Parse { line: usize, what: ParseProblem },
    /// A parse error of a log file: the file named (what [`read_log_with`] returns).
    #[error("{path}: line {line}: {what}")]
    InFile {
        path: std::path::PathBuf,
        line: usize,
        what: ParseProblem,
    },
    /// The cause is in the message, not chained: printed once.
    #[error("{path}: {error}")]
    Io {
        path: std::path::PathBuf,
        error: std::io::Error,
    },
}

/// What is wrong with a FLASER line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ParseProblem {
    #[error("line longer than 1 MiB")]
    LineTooLong,
    #[error("FLASER line that is not text")]
    NotText,
    #[error("missing beam count")]
    MissingBeamCount,
    #[error("bad beam count")]
    BadBeamCount,
    #[error("beam count out of range (1..=10000)")]
    BeamCountOutOfRange,
    #[error("too few ranges")]
    TooFewRanges,
    #[error("bad range (not a number)")]
    BadRange,
    #[error("missing pose or timestamp")]
    MissingPose,
    #[error("bad pose or timestamp")]
    BadPose,
}

/// Parse one `FLASER` line; `None` for other message types. `range_max` is the no-return
/// threshold (readings at or above it are no-returns); the log reader sets it per [`NoReturn`].
pub fn parse_line(
    line: &str,
    lineno: usize,
    opts: &CarmenOptions,
    range_max: f64,
) -> Result<Option<CarmenScan>, CarmenError> {
    let mut it = line.split_ascii_whitespace();
    if it.next() != Some("FLASER") {
        return Ok(None);
    }
    let err = |what| CarmenError::Parse { line: lineno, what };
    let n: usize = it
        .next()
        .ok_or(err(ParseProblem::MissingBeamCount))?
        .parse()
        .map_err(|_| err(ParseProblem::BadBeamCount))?;
    if n == 0 || n > 10_000 {
        return Err(err(ParseProblem::BeamCountOutOfRange));
    }
    let mut ranges = Vec::with_capacity(n);
    for _ in 0..n {
        let v: f32 = it
            .next()
            .ok_or(err(ParseProblem::TooFewRanges))?
            .parse()
            .map_err(|_| err(ParseProblem::BadRange))?;
        ranges.push(v);
    }
    let mut nums = [0.0f64; 7];
    for v in nums.iter_mut() {
        *v = it
            .next()
            .ok_or(err(ParseProblem::MissingPose))?
            .parse()
            .map_err(|_| err(ParseProblem::BadPose))?;
    }
    let scan = Scan {
        t_ns: s_to_ns(nums[6]),
        sensor: "front".into(),
        angle_min: -PI / 2.0,
        angle_increment: opts.beam_step.step(n),
        range_min: opts.range_min_m,
        range_max,
        ranges,
        intensities: None,
        time_increment_ns: 0,
        scan_time_ns: 0,
    };
    Ok(Some(CarmenScan {
        scan,
        pose: [nums[0], nums[1], nums[2]],
    }))
}

/// What a log says about its scanner, and what the reader made of its readings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LogFacts {
    pub scans: usize,
    /// Beam count of the first scan, and whether every scan has it.
    pub beams: usize,
    pub uniform_beams: bool,
    pub angle_increment_rad: f64,
    /// Readings at or above this are no-returns (m), and which rule gave it.
    pub no_return_at_m: f64,
    pub saturation_detected: bool,
    pub no_returns: u64,
    /// Readings that are no range at all (NaN, ±inf, ≤ 0, below `range_min`).
    pub non_ranges: u64,
    pub readings: u64,
}

/// A CARMEN log read into scans.
#[derive(Debug, Clone)]
pub struct CarmenLog {
    pub scans: Vec<CarmenScan>,
    pub facts: LogFacts,
}

/// The log's saturation value: the largest finite reading below the SICK codes, when it recurs
/// in at least [`SATURATION_MIN_SHARE`] of all readings and stands out as a spike (readings in
/// the metre below it are fewer than a quarter of those at it), as a clipped maximum does.
fn saturation_value(scans: &[CarmenScan]) -> Option<f64> {
    let below_codes = |r: f32| r.is_finite() && (r as f64) < SICK_CM_FIRST_CODE_M - HALF_CM;
    let all = || scans.iter().flat_map(|s| s.scan.ranges.iter().copied());
    let top = all().filter(|&r| below_codes(r)).fold(f32::NAN, f32::max);
    if top.is_nan() {
        return None;
    }
    let (mut at_top, mut just_below, mut total) = (0u64, 0u64, 0u64);
    for r in all() {
        total += 1;
        at_top += u64::from(r == top);
        just_below += u64::from(r < top && r >= top - 1.0);
    }
    let recurs = at_top as f64 >= SATURATION_MIN_SHARE * total as f64;
    (recurs && just_below * 4 < at_top).then_some(top as f64)
}

/// The no-return threshold of `opts` for these scans, and whether a saturation value set it.
fn no_return_threshold(opts: &CarmenOptions, scans: &[CarmenScan]) -> (f64, bool) {
    match opts.no_return {
        NoReturn::AtOrAbove(m) => (m, false),
        NoReturn::SickCodes => match saturation_value(scans) {
            Some(s) => (s, true),
            None => (SICK_CM_FIRST_CODE_M, false),
        },
    }
}

fn open(path: &std::path::Path) -> Result<Box<dyn BufRead>, CarmenError> {
    let io = |error| CarmenError::Io {
        path: path.to_path_buf(),
        error,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    Ok(if path.extension().is_some_and(|e| e == "gz") {
        Box::new(std::io::BufReader::new(flate2::read::GzDecoder::new(file)))
    } else {
        Box::new(std::io::BufReader::new(file))
    })
}

/// The longest line of a CARMEN log: 10 000 beams of `%.2f` are ~70 kB.
pub const MAX_LINE_BYTES: usize = 1 << 20;

/// A line of any kind: other messages (ODOM, PARAM, …) are ignored, as is a line that is
/// not text unless it claims to be a FLASER; an overlong line is refused.
fn parse_any(
    line: Line,
    number: usize,
    opts: &CarmenOptions,
) -> Result<Option<CarmenScan>, CarmenError> {
    let err = |what| CarmenError::Parse { line: number, what };
    match line {
        Line::Text(t) => parse_line(&t, number, opts, f64::INFINITY),
        Line::TooLong { .. } => Err(err(ParseProblem::LineTooLong)),
        Line::NotUtf8(b) if b.starts_with(b"FLASER") => Err(err(ParseProblem::NotText)),
        Line::NotUtf8(_) => Ok(None),
    }
}

/// Read every FLASER scan of a (optionally gzip-compressed) CARMEN log with the default options.
pub fn read_log(path: &std::path::Path) -> Result<CarmenLog, CarmenError> {
    read_log_with(path, &CarmenOptions::default())
}

/// Read every FLASER scan of a CARMEN log; no-returns per `opts.no_return`.
pub fn read_log_with(
    path: &std::path::Path,
    opts: &CarmenOptions,
) -> Result<CarmenLog, CarmenError> {
    let mut scans = Vec::new();
    for line in BoundedLines::new(open(path)?, MAX_LINE_BYTES) {
        let (number, line) = line.map_err(|error| CarmenError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        let parsed = parse_any(line, number, opts).map_err(|e| match e {
            CarmenError::Parse { line, what } => CarmenError::InFile {
                path: path.to_path_buf(),
                line,
                what,
            },
            other => other,
        })?;
        scans.extend(parsed);
    }
    let (threshold, saturation_detected) = no_return_threshold(opts, &scans);
    for s in &mut scans {
        s.scan.range_max = threshold - HALF_CM;
    }
    let facts = facts(&scans, threshold, saturation_detected);
    Ok(CarmenLog { scans, facts })
}

fn facts(scans: &[CarmenScan], threshold: f64, saturation_detected: bool) -> LogFacts {
    let beams = scans.first().map_or(0, |s| s.scan.ranges.len());
    let mut counts = super::scan::InvalidCounts::default();
    let mut readings = 0u64;
    for s in scans {
        readings += s.scan.ranges.len() as u64;
        for &r in &s.scan.ranges {
            counts.classify(r, s.scan.range_min, s.scan.range_max);
        }
    }
    LogFacts {
        scans: scans.len(),
        beams,
        uniform_beams: scans.iter().all(|s| s.scan.ranges.len() == beams),
        angle_increment_rad: scans.first().map_or(f64::NAN, |s| s.scan.angle_increment),
        no_return_at_m: threshold,
        saturation_detected,
        no_returns: counts.beyond_max as u64,
        non_ranges: (counts.total() - counts.beyond_max) as u64,
        readings,
    }
}

/// Extractor settings for these SICK-class logs (1° beams, centimetre ranges); σ_R is learned
/// across the log from the fits ([`super::NoiseMode::Learned`]), 2 cm its prior. (A scan's own
/// estimate, [`super::NoiseMode::PerScan`], sees only the beam-to-beam part of these scanners'
/// errors: 5 mm on intel against the fits' 7.4 mm, and fewer lines.)
pub fn default_config() -> ExtractorConfig {
    ExtractorConfig {
        sigma_range_m: 0.02,
        sigma_angle_rad: 1e-3,
        noise: super::NoiseMode::Learned,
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
    /// Lines of scan k with a line of scan k+1 within [`REDETECT_GATE`] (world frame).
    pub redetected_fraction: f64,
    /// The same in the sensor frame of scan k+1 (scan k's lines moved there by the poses): the
    /// world frame's ρ carries a line's φ error times the sensor's distance from the world
    /// origin along the line, so that figure depends on where the origin is; this one does not.
    pub redetected_fraction_sensor: f64,
    pub non_finite_or_non_spd: usize,
    /// The range-noise model the extractor used by the end of the log (its last scan's, or
    /// learned across the log: [`super::NoiseMode`]).
    pub sigma_range: super::noise::RangeNoiseReport,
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

/// Lines of one scan in the world frame.
type WorldLines = Vec<(Vector2<f64>, Matrix2<f64>)>;

/// Whether two world lines are the same wall: within `dphi` (rad) and `drho` (m).
fn close(a: &Vector2<f64>, b: &Vector2<f64>, dphi: f64, drho: f64) -> bool {
    wrap_angle(a.x - b.x).abs() < dphi && (a.y - b.y).abs() < drho
}

/// Squared Mahalanobis distance of each line of `cur` to its nearest counterpart in `prev`
/// (within 5° and 0.3 m), on the sum of both covariances.
fn matched_d2(cur: &WorldLines, prev: &WorldLines, out: &mut Vec<f64>) {
    for (c, pc) in cur {
        let best = prev
            .iter()
            .filter(|(p, _)| close(c, p, 5f64.to_radians(), 0.3))
            .map(|(p, pp)| {
                let d = Vector2::new(wrap_angle(c.x - p.x), c.y - p.y);
                (pc + pp)
                    .try_inverse()
                    .map_or(f64::INFINITY, |si| (d.transpose() * si * d)[0])
            })
            .reduce(f64::min);
        out.extend(best);
    }
}

/// A world line in the sensor frame at `pose` (the inverse of [`to_world`]'s line), ρ ≥ 0.
fn to_sensor(w: &Vector2<f64>, pose: [f64; 3]) -> Vector2<f64> {
    let (s, c) = w.x.sin_cos();
    let rho = w.y - (pose[0] * c + pose[1] * s);
    let phi = w.x - pose[2];
    if rho < 0.0 {
        Vector2::new(wrap_angle(phi + std::f64::consts::PI), -rho)
    } else {
        Vector2::new(wrap_angle(phi), rho)
    }
}

/// Lines of `prev` that have a counterpart in `cur` within [`REDETECT_GATE`].
fn redetected(prev: &WorldLines, cur: &WorldLines) -> usize {
    let (dphi, drho) = REDETECT_GATE;
    prev.iter()
        .filter(|(p, _)| {
            cur.iter()
                .any(|(c, _)| close(c, p, dphi.to_radians(), drho))
        })
        .count()
}

/// [`redetected`] in the sensor frame of the scan at `pose`, whose lines are `cur` (φ, ρ).
fn redetected_in_sensor(prev: &WorldLines, cur: &[Vector2<f64>], pose: [f64; 3]) -> usize {
    let (dphi, drho) = REDETECT_GATE;
    prev.iter()
        .filter(|(p, _)| {
            let p = to_sensor(p, pose);
            cur.iter().any(|c| close(c, &p, dphi.to_radians(), drho))
        })
        .count()
}

/// The re-detection gate of the report: 5° and 0.2 m.
pub const REDETECT_GATE: (f64, f64) = (5.0, 0.2);

fn finite_spd(l: &ExtractedLine) -> bool {
    l.phi.is_finite()
        && l.rho.is_finite()
        && l.cov.iter().all(|v| v.is_finite())
        && l.cov[(0, 0)] > 0.0
        && l.cov.determinant() > 0.0
}

/// Run the extractor configured by `cfg` over the scans of a log and report what came out.
pub fn report(
    name: &str,
    scans: &[CarmenScan],
    cfg: &ExtractorConfig,
) -> Result<LogReport, super::ConfigError> {
    let mut ex = Extractor::new(cfg.clone())?;
    let mut lines = Vec::new();
    let mut prev: WorldLines = Vec::new();
    let (mut n_lines, mut valid, mut assigned, mut chi2, mut dof, mut bad) =
        (0usize, 0u64, 0u64, 0.0, 0.0, 0usize);
    let (mut redetect_base, mut redetect_hit, mut sensor_hit) = (0usize, 0usize, 0usize);
    let mut d2s = Vec::new();
    for s in scans {
        let oc = ex.extract(&s.scan, &mut lines);
        n_lines += lines.len();
        valid += oc.valid as u64;
        assigned += oc.assigned_points as u64;
        let mut cur = Vec::with_capacity(lines.len());
        let mut cur_sensor = Vec::with_capacity(lines.len());
        for l in &lines {
            if !finite_spd(l) {
                bad += 1;
                continue;
            }
            chi2 += l.chi2_per_dof * (l.n_points as f64 - 2.0);
            dof += l.n_points as f64 - 2.0;
            cur.push(to_world(l, s.pose));
            cur_sensor.push(Vector2::new(l.phi, l.rho));
        }
        matched_d2(&cur, &prev, &mut d2s);
        redetect_base += prev.len();
        redetect_hit += redetected(&prev, &cur);
        sensor_hit += redetected_in_sensor(&prev, &cur_sensor, s.pose);
        prev = cur;
    }
    d2s.sort_by(|a, b| a.total_cmp(b));
    let med = d2s.get(d2s.len() / 2).copied().unwrap_or(f64::NAN);
    Ok(LogReport {
        log: name.into(),
        scans: scans.len(),
        lines_per_scan: n_lines as f64 / scans.len().max(1) as f64,
        assigned_fraction: assigned as f64 / valid.max(1) as f64,
        normalized_residual: chi2 / dof.max(1.0),
        matched_pairs: d2s.len(),
        median_mahalanobis: med.sqrt(),
        median_mahalanobis_sq: med,
        redetected_fraction: redetect_hit as f64 / redetect_base.max(1) as f64,
        redetected_fraction_sensor: sensor_hit as f64 / redetect_base.max(1) as f64,
        non_finite_or_non_spd: bad,
        sigma_range: ex.range_noise(),
    })
}
