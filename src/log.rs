//! The data log: JSON Lines, one record per line, a header first, then time-ordered sensor
//! records (and truth, when a simulator wrote it). Plain enough to produce from one's own
//! recordings; documented in `schemas/log.md`. A `.gz` suffix means gzip.

use crate::conventions::{Quat, TimeNs, Vec3};
use crate::fusion::{Extrinsics, FilterConfig, GnssFix, WheelSpeed};
use crate::ins::{ImuSample, NavState};
use crate::lidar::{ExtractorConfig, Scan};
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

pub fn write_log(path: &std::path::Path, records: &[Record]) -> std::io::Result<()> {
    let f = std::fs::File::create(path)?;
    let mut w: Box<dyn Write> = if path.extension().is_some_and(|e| e == "gz") {
        Box::new(std::io::BufWriter::new(flate2::write::GzEncoder::new(
            f,
            flate2::Compression::fast(),
        )))
    } else {
        Box::new(std::io::BufWriter::new(f))
    };
    for r in records {
        serde_json::to_writer(&mut w, r)?;
        w.write_all(b"\n")?;
    }
    w.flush()
}

#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("line {line}: {why}")]
    Bad { line: usize, why: String },
}

/// Read a log: the header and the records in file order.
pub fn read_log(path: &std::path::Path) -> Result<(Header, Vec<Record>), LogError> {
    let f = std::fs::File::open(path)?;
    let r: Box<dyn BufRead> = if path.extension().is_some_and(|e| e == "gz") {
        Box::new(std::io::BufReader::new(flate2::read::GzDecoder::new(f)))
    } else {
        Box::new(std::io::BufReader::new(f))
    };
    let mut header = None;
    let mut out = Vec::new();
    for (i, line) in r.lines().enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let rec: Record = serde_json::from_str(&line).map_err(|e| LogError::Bad {
            line: i + 1,
            why: e.to_string(),
        })?;
        match rec {
            Record::Header(h) => {
                if h.format != FORMAT || h.version != VERSION {
                    return Err(LogError::Bad {
                        line: i + 1,
                        why: format!("unsupported format {} v{}", h.format, h.version),
                    });
                }
                header = Some(*h);
            }
            other => {
                if header.is_none() {
                    return Err(LogError::Bad {
                        line: i + 1,
                        why: "the first record must be the header".into(),
                    });
                }
                out.push(other);
            }
        }
    }
    let header = header.ok_or(LogError::Bad {
        line: 0,
        why: "empty log".into(),
    })?;
    Ok((header, out))
}
