//! The data log: JSON Lines, one record per line, a header first, then time-ordered sensor
//! records (and truth, when a simulator wrote it). Plain enough to produce from one's own
//! recordings; documented in `schemas/log.md`. A `.gz` suffix means gzip.

use crate::conventions::{Quat, TimeNs, Vec3};
use crate::fusion::validate::{ParamError, Rules};
use crate::fusion::{Extrinsics, FilterConfig, GnssFix, WheelSpeed};
use crate::ins::{ImuSample, NavState};
use crate::lidar::{ConfigError, ExtractorConfig, Scan};
use crate::lines::{BoundedLines, Line};
use crate::map::Plane;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};

pub const FORMAT: &str = "lidar-ins-log";
pub const VERSION: u32 = 1;

/// A LIDAR as the filter needs to know it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarConfig {
    pub name: String,
    pub extrinsics: Extrinsics,
    pub range_max_m: f64,
    /// Scans used for aiding per second (0: all).
    pub aiding_rate_hz: f64,
    pub extractor: ExtractorConfig,
}

/// Everything needed to run the filter over the records that follow.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub format: String,
    pub version: u32,
    /// Scenario name and seed, when simulated.
    #[serde(default)]
    pub source: String,
    pub filter: FilterConfig,
    pub lidars: Vec<LidarConfig>,
    /// The map the filter uses.
    pub map: Vec<Plane>,
    /// Initial estimate and the 1σ of its 15 error states (order of eqn 11). Without one the
    /// filter aligns itself from the data (`fusion::navigator`); `init_sigma` then gives the
    /// turn-on bias 1σ (indices 9–14) the alignment assumes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_state: Option<NavState>,
    pub init_sigma: [f64; 15],
    /// A coarse prior (a centre, a radius) for a map search when GNSS is absent at the start.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_prior: Option<crate::fusion::map_search::SearchPrior>,
    /// GNSS outage windows (s), for scoring.
    #[serde(default)]
    pub gnss_outages_s: Vec<[f64; 2]>,
    /// The WGS84 origin of G when the drive is anchored on Earth (a bag's `[datum]` or its
    /// map's): outputs then carry latitude, longitude and ellipsoidal height too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub datum: Option<crate::geo::Datum>,
}

impl Header {
    /// The filter's parameters, each lidar's and the initial state within their domains; the
    /// error names the first field that is not (`filter.gravity`, `lidars[1].range_max_m`).
    pub fn validate(&self) -> Result<(), ParamError> {
        self.filter.validate()?;
        for (i, l) in self.lidars.iter().enumerate() {
            l.validate(&format!("lidars[{i}]."))?;
        }
        let r = Rules { prefix: "" };
        for (i, s) in self.init_sigma.iter().enumerate() {
            r.non_negative(&format!("init_sigma[{i}]"), *s)?;
        }
        match &self.init_state {
            Some(x) if !x.is_finite() || !is_unit(&x.q_g_i) => Err(ParamError {
                field: "init_state".into(),
                value: format!("{x:?}"),
                rule: "finite, with a unit quaternion",
            }),
            _ => Ok(()),
        }
    }
}

impl LidarConfig {
    fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let r = Rules { prefix };
        r.lever_arm("extrinsics.p_i_l", &self.extrinsics.p_i_l)?;
        let q = &self.extrinsics.q_i_l;
        r.check(
            "extrinsics.q_i_l",
            q.norm(),
            is_unit(q),
            "a unit quaternion",
        )?;
        r.positive("range_max_m", self.range_max_m)?;
        r.non_negative("aiding_rate_hz", self.aiding_rate_hz)?;
        self.extractor
            .validate()
            .map_err(|e| extractor_error(prefix, e))
    }
}

/// The extractor's own error, under the lidar's path.
fn extractor_error(prefix: &str, e: ConfigError) -> ParamError {
    let (field, value, rule) = match e {
        ConfigError::NotPositive { field, value } => (field, value, "must be finite and > 0"),
        ConfigError::NotProbability { field, value } => (field, value, "in (0, 1)"),
        ConfigError::OutOfRange { field, value } => {
            (field, value, "outside its domain (schemas/extractor.md)")
        }
        ConfigError::PointCounts {
            min_piece_points, ..
        } => (
            "min_piece_points",
            min_piece_points as f64,
            "3 ≤ min_piece_points ≤ min_points",
        ),
    };
    ParamError {
        field: format!("{prefix}extractor.{field}"),
        value: value.to_string(),
        rule,
    }
}

/// A quaternion read from a file is unit only if it was written so (serde does not normalize).
fn is_unit(q: &Quat) -> bool {
    (q.norm() - 1.0).abs() < 1e-6
}

/// The true state, when known.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    pub t_ns: TimeNs,
    pub p_g_i: Vec3,
    pub v_g_i: Vec3,
    pub q_g_i: Quat,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Record {
    Header(Box<Header>),
    Imu(ImuSample),
    /// A scan from LIDAR number `sensor` of the header.
    Scan {
        sensor: u8,
        scan: Scan,
    },
    Gnss(GnssFix),
    /// Wheel speed from the car's bus: the forward speed of the rear-axle centre.
    Odom(WheelSpeed),
    Truth(Truth),
}

impl Record {
    pub fn t_ns(&self) -> TimeNs {
        match self {
            Record::Header(_) => TimeNs::MIN,
            Record::Imu(s) => s.t_ns,
            Record::Scan { scan, .. } => scan.t_ns,
            Record::Gnss(g) => g.t_ns,
            Record::Odom(w) => w.t_ns,
            Record::Truth(t) => t.t_ns,
        }
    }
}

/// Write a log: `header` first (as [`read_log`] requires), then `records` in the given order.
pub fn write_log(
    path: &std::path::Path,
    header: &Header,
    records: &[Record],
) -> std::io::Result<()> {
    let f = std::fs::File::create(path)?;
    let mut w: Box<dyn Write> = if path.extension().is_some_and(|e| e == "gz") {
        Box::new(std::io::BufWriter::new(flate2::write::GzEncoder::new(
            f,
            flate2::Compression::fast(),
        )))
    } else {
        Box::new(std::io::BufWriter::new(f))
    };
    serde_json::to_writer(&mut w, &Record::Header(Box::new(header.clone())))?;
    w.write_all(b"\n")?;
    for r in records {
        serde_json::to_writer(&mut w, r)?;
        w.write_all(b"\n")?;
    }
    w.flush()
}

#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error("line {line}: {why}")]
    Bad { line: usize, why: String },
}

/// Why one record line of a log was skipped (the rest of the log is still read).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SkipReason {
    #[error("not a valid record: {0}")]
    Malformed(String),
    #[error("scan of sensor {sensor}, but the header configures {lidars} lidar(s)")]
    UnknownSensor { sensor: u8, lidars: usize },
    #[error("a second header (a log has one, first)")]
    SecondHeader,
    #[error("a line of {bytes} bytes (the limit is {limit})")]
    TooLong { bytes: u64, limit: usize },
    #[error("not UTF-8 text")]
    NotUtf8,
}

/// One skipped line, by 1-based line number.
#[derive(Debug, Clone, PartialEq)]
pub struct SkippedLine {
    pub line: usize,
    pub why: SkipReason,
}

/// A log as read: the header, the records in file order, and the lines skipped.
#[derive(Debug, Clone)]
pub struct LogContents {
    pub header: Header,
    pub records: Vec<Record>,
    /// The first [`MAX_SKIPS_KEPT`] skipped lines; `skipped_total` counts them all.
    pub skipped: Vec<SkippedLine>,
    pub skipped_total: usize,
}

/// Skipped lines kept with their reason (the count goes on): memory stays bounded on a log
/// that is mostly garbage.
pub const MAX_SKIPS_KEPT: usize = 100;

impl LogContents {
    fn skip(&mut self, line: usize, why: SkipReason) {
        self.skipped_total += 1;
        if self.skipped.len() < MAX_SKIPS_KEPT {
            self.skipped.push(SkippedLine { line, why });
        }
    }
}

/// A log's lines after its header, without blank lines.
type RecordLines = Box<dyn Iterator<Item = std::io::Result<(usize, Line)>>>;

/// Open a log (gzip by its `.gz` extension) and read its header: a bad or missing header is
/// fatal. The record lines are left unread.
fn open_log(path: &std::path::Path) -> Result<(Header, RecordLines), LogError> {
    let f = std::fs::File::open(path)?;
    let r: Box<dyn BufRead> = if path.extension().is_some_and(|e| e == "gz") {
        Box::new(std::io::BufReader::new(flate2::read::GzDecoder::new(f)))
    } else {
        Box::new(std::io::BufReader::new(f))
    };
    let mut lines = BoundedLines::new(r, MAX_LINE_BYTES).filter(|l| match l {
        Ok((_, Line::Text(t))) => !t.trim().is_empty(),
        _ => true,
    });
    let Some(first) = lines.next() else {
        return Err(bad(0, "empty log"));
    };
    let (i, first) = first?;
    Ok((read_header(i, first)?, Box::new(lines)))
}

/// A log's header only: a stage that needs the vehicle's description (sensors, map, filter)
/// but not its records reads one line, whatever the log's length.
pub fn read_log_header(path: &std::path::Path) -> Result<Header, LogError> {
    Ok(open_log(path)?.0)
}

/// Read a log. A bad or missing header is fatal; a bad record line is skipped and reported
/// in [`LogContents::skipped`] with its line number.
pub fn read_log(path: &std::path::Path) -> Result<LogContents, LogError> {
    let (header, lines) = open_log(path)?;
    let mut log = LogContents {
        header,
        records: Vec::new(),
        skipped: Vec::new(),
        skipped_total: 0,
    };
    for line in lines {
        let (i, line) = line?;
        match record_of(line, &log.header) {
            Ok(rec) => log.records.push(rec),
            Err(why) => log.skip(i, why),
        }
    }
    Ok(log)
}

/// The longest line a log may hold: a 100 000-beam scan is ~1.5 MB of JSON.
pub const MAX_LINE_BYTES: usize = 16 << 20;

/// The text of a line, or why it cannot be a record.
fn text_of(line: Line) -> Result<String, SkipReason> {
    match line {
        Line::Text(t) => Ok(t),
        Line::TooLong { bytes } => Err(SkipReason::TooLong {
            bytes,
            limit: MAX_LINE_BYTES,
        }),
        Line::NotUtf8(_) => Err(SkipReason::NotUtf8),
    }
}

fn bad(line: usize, why: impl Into<String>) -> LogError {
    LogError::Bad {
        line,
        why: why.into(),
    }
}

/// The first record: a header of this format and version.
fn read_header(line: usize, text: Line) -> Result<Header, LogError> {
    let text = text_of(text).map_err(|why| bad(line, format!("header: {why}")))?;
    match serde_json::from_str::<Record>(&text) {
        Ok(Record::Header(h)) if h.format == FORMAT && h.version == VERSION => {
            h.validate()
                .map_err(|e| bad(line, format!("header: {e}")))?;
            Ok(*h)
        }
        Ok(Record::Header(h)) => Err(bad(
            line,
            format!("unsupported format {} v{}", h.format, h.version),
        )),
        Ok(_) => Err(bad(line, "the first record must be the header")),
        Err(e) => Err(bad(line, format!("header: {e}"))),
    }
}

/// One record line after the header.
fn record_of(line: Line, h: &Header) -> Result<Record, SkipReason> {
    let rec: Record =
        serde_json::from_str(&text_of(line)?).map_err(|e| SkipReason::Malformed(e.to_string()))?;
    match &rec {
        Record::Header(_) => Err(SkipReason::SecondHeader),
        Record::Scan { sensor, .. } if *sensor as usize >= h.lidars.len() => {
            Err(SkipReason::UnknownSensor {
                sensor: *sensor,
                lidars: h.lidars.len(),
            })
        }
        _ => Ok(rec),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One edit of a valid value, for tables of cases.
    type Edit<T> = fn(&mut T);

    fn header() -> Header {
        Header {
            format: FORMAT.into(),
            version: VERSION,
            source: "test".into(),
            filter: FilterConfig::default(),
            lidars: vec![LidarConfig {
                name: "right".into(),
                extrinsics: Extrinsics {
                    q_i_l: Quat::identity(),
                    p_i_l: Vec3::zeros(),
                },
                range_max_m: 80.0,
                aiding_rate_hz: 0.0,
                extractor: ExtractorConfig::default(),
            }],
            map: Vec::new(),
            init_state: None,
            init_sigma: [0.1; 15],
            init_prior: None,
            gnss_outages_s: Vec::new(),
            datum: None,
        }
    }

    fn scan(sensor: u8, ranges: Vec<f32>) -> Record {
        Record::Scan {
            sensor,
            scan: Scan {
                t_ns: 5,
                sensor: "right".into(),
                angle_min: -1.0,
                angle_increment: 0.01,
                range_min: 0.1,
                range_max: 80.0,
                ranges,
                intensities: Some(vec![1.0, f32::NAN, 3.0]),
                time_increment_ns: 0,
                scan_time_ns: 0,
            },
        }
    }

    /// serde_json writes a NaN range as `null`; the reader takes `null` back as NaN, so a log
    /// with no-returns written by this project reads back.
    #[test]
    fn nan_no_returns_round_trip_through_json() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nan.jsonl");
        write_log(&path, &header(), &[scan(0, vec![1.5, f32::NAN, 2.0])]).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("[1.5,null,2.0]"), "NaN spelled null");
        let log = read_log(&path).unwrap();
        assert_eq!(log.skipped_total, 0, "{:?}", log.skipped);
        let Record::Scan { scan, .. } = &log.records[0] else {
            panic!("a scan")
        };
        assert_eq!(scan.ranges[0], 1.5);
        assert!(scan.ranges[1].is_nan());
        assert!(scan.intensities.as_ref().unwrap()[1].is_nan());
    }

    /// One bad line costs that line (reported with its number), not the log; a scan of a
    /// sensor the header does not configure is reported, not replayed; a bad header is fatal.
    #[test]
    fn bad_records_are_skipped_and_reported_bad_headers_are_fatal() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mixed.jsonl");
        let recs = [
            scan(0, vec![1.0, 2.0]),
            scan(7, vec![1.0, 2.0]),
            scan(0, vec![3.0]),
        ];
        write_log(&path, &header(), &recs).unwrap();
        let mut text = std::fs::read_to_string(&path).unwrap();
        text.insert_str(
            text.find("\n").unwrap() + 1,
            "{\"type\":\"imu\",\"t_ns\":\"x\"}\n",
        );
        std::fs::write(&path, &text).unwrap();
        let log = read_log(&path).unwrap();
        assert_eq!(log.records.len(), 2, "both good scans kept");
        assert_eq!(log.skipped_total, 2);
        assert_eq!(log.skipped[0].line, 2);
        assert!(matches!(log.skipped[0].why, SkipReason::Malformed(_)));
        assert_eq!(log.skipped[1].line, 4);
        assert_eq!(
            log.skipped[1].why,
            SkipReason::UnknownSensor {
                sensor: 7,
                lidars: log.header.lidars.len()
            }
        );
        std::fs::write(&path, text.replacen("lidar-ins-log", "other-log", 1)).unwrap();
        assert!(matches!(
            read_log(&path),
            Err(LogError::Bad { line: 1, .. })
        ));
        std::fs::write(&path, "\n\n").unwrap();
        assert!(matches!(
            read_log(&path),
            Err(LogError::Bad { line: 0, .. })
        ));
    }

    /// A header whose parameters are outside their domains is refused on line 1 with the
    /// field's path and value (a probability of 1.5 used to panic in the χ² quantile; a gravity
    /// of −9.8 or a non-unit quaternion used to give a wrong trajectory without a word).
    #[test]
    fn a_header_outside_its_domains_names_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.jsonl");
        let cases: [(&str, Edit<Header>); 5] = [
            ("filter.gravity = -9.8", |h| h.filter.gravity = -9.8),
            ("filter.odometry.gate_prob = 1.5", |h| {
                h.filter.odometry.gate_prob = 1.5
            }),
            ("lidars[0].extrinsics.q_i_l = 2", |h| {
                h.lidars[0].extrinsics.q_i_l =
                    Quat::new_unchecked(nalgebra::Quaternion::new(2.0, 0.0, 0.0, 0.0))
            }),
            ("lidars[0].extractor.sigma_range_m = -0.02", |h| {
                h.lidars[0].extractor.sigma_range_m = -0.02
            }),
            ("init_sigma[3] = -1", |h| h.init_sigma[3] = -1.0),
        ];
        for (want, edit) in cases {
            let mut h = header();
            edit(&mut h);
            write_log(&path, &h, &[scan(0, vec![1.0, 2.0])]).unwrap();
            match read_log(&path) {
                Err(LogError::Bad { line: 1, why }) => assert!(why.contains(want), "{why}"),
                other => panic!("{want}: {other:?}"),
            }
        }
        write_log(&path, &header(), &[]).unwrap();
        read_log(&path).expect("the test header itself is valid");
    }

    /// The header alone is read without the records: a log whose second line is a line over
    /// the limit and never ends still gives its header, and a bad header is as fatal as in
    /// [`read_log`].
    #[test]
    fn the_header_is_read_without_the_records() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("long.jsonl");
        write_log(&path, &header(), &[]).unwrap();
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        let junk = vec![b'x'; MAX_LINE_BYTES + 10];
        std::io::Write::write_all(&mut f, &junk).unwrap();
        assert_eq!(read_log_header(&path).unwrap(), header());
        assert_eq!(
            read_log(&path).unwrap().skipped_total,
            1,
            "read_log reads on"
        );
        std::fs::write(&path, "{\"type\":\"imu\"}\n").unwrap();
        assert!(matches!(
            read_log_header(&path),
            Err(LogError::Bad { line: 1, .. })
        ));
    }

    /// A line over the limit (here one that never ends in a newline) or one that is not UTF-8
    /// costs that line only, in bounded memory; the records before and after are kept.
    #[test]
    fn overlong_and_binary_lines_are_skipped_with_their_reason() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("hostile.jsonl");
        write_log(&path, &header(), &[scan(0, vec![1.0])]).unwrap();
        let mut bytes = std::fs::read(&path).unwrap();
        bytes.extend_from_slice(b"\xff\xfe{}\n");
        let good = std::fs::read_to_string(&path).unwrap();
        bytes.extend_from_slice(good.lines().nth(1).unwrap().as_bytes());
        bytes.push(b'\n');
        bytes.extend(std::iter::repeat_n(b' ', MAX_LINE_BYTES + 10));
        std::fs::write(&path, &bytes).unwrap();
        let log = read_log(&path).unwrap();
        assert_eq!(log.records.len(), 2, "the scans before and after kept");
        let why: Vec<_> = log
            .skipped
            .iter()
            .map(|s| (s.line, s.why.clone()))
            .collect();
        assert_eq!(
            why,
            vec![
                (3, SkipReason::NotUtf8),
                (
                    5,
                    SkipReason::TooLong {
                        bytes: MAX_LINE_BYTES as u64 + 10,
                        limit: MAX_LINE_BYTES
                    }
                )
            ]
        );
    }
}
