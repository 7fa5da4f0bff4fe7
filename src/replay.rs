//! Offline runs: a log through the extractors and the engine, in one thread, deterministically.
//! The service stages wire the same calls to messages.

use crate::conventions::{s_to_ns, Mat3, Quat, TimeNs, Vec3};
use crate::fusion::deskew::Sweep;
use crate::fusion::engine::{period_ns, Engine, EngineCounts, LidarUse, Output};
use crate::fusion::navigator::{NavEvent, Navigator, NavigatorConfig};
use crate::fusion::sequencer::{Input, Sequenced};
use crate::fusion::{AidKind, Filter, LidarReport};
use crate::geo::Datum;
use crate::ins::error_model::Mat15;
use crate::ins::NavState;
use crate::lidar::{ExtractedLine, Extractor, InvalidCounts};
use crate::log::{Header, Record};
use crate::selfinit::{Kidnap, SelfRunError};
use serde::{Deserialize, Serialize};

/// Which aids the filter gets: a set, spelled `gnss+lidar+odo+nhc` (`none` for free inertial).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Aiding {
    pub gnss: bool,
    pub lidar: bool,
    /// Wheel speed (with ZUPT at standstill).
    pub odo: bool,
    /// Non-holonomic constraint of the rear axle.
    pub nhc: bool,
}

// The former enum's variant names, kept for callers.
#[allow(non_upper_case_globals)]
impl Aiding {
    /// Free inertial navigation.
    pub const None: Aiding = Aiding {
        gnss: false,
        lidar: false,
        odo: false,
        nhc: false,
    };
    pub const Gnss: Aiding = Aiding {
        gnss: true,
        ..Aiding::None
    };
    pub const GnssLidar: Aiding = Aiding {
        lidar: true,
        ..Aiding::Gnss
    };
    /// Every aid.
    pub const All: Aiding = Aiding {
        odo: true,
        nhc: true,
        ..Aiding::GnssLidar
    };
}

impl Aiding {
    pub const ALL: [Aiding; 3] = [Aiding::None, Aiding::Gnss, Aiding::GnssLidar];
    /// The aid names in spelling order.
    pub const NAMES: [&'static str; 4] = ["gnss", "lidar", "odo", "nhc"];

    fn flags(&self) -> [bool; 4] {
        [self.gnss, self.lidar, self.odo, self.nhc]
    }

    pub fn name(&self) -> String {
        let names: Vec<&str> = Self::NAMES
            .iter()
            .zip(self.flags())
            .filter_map(|(n, on)| on.then_some(*n))
            .collect();
        if names.is_empty() {
            "none".into()
        } else {
            names.join("+")
        }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("aiding '{0}': use none, or aids joined by '+' from gnss, lidar, odo, nhc (e.g. gnss+lidar+odo+nhc)")]
pub struct UnknownAiding(String);

/// The spelling of the command line and of eval's JSON (`gnss+lidar`, `gnss+lidar+odo+nhc`).
impl std::str::FromStr for Aiding {
    type Err = UnknownAiding;
    fn from_str(s: &str) -> Result<Aiding, UnknownAiding> {
        let bad = || UnknownAiding(s.to_string());
        if s == "none" {
            return Ok(Aiding::None);
        }
        let mut a = Aiding::None;
        for part in s.split('+') {
            let flag = match part {
                "gnss" => &mut a.gnss,
                "lidar" => &mut a.lidar,
                "odo" => &mut a.odo,
                "nhc" => &mut a.nhc,
                _ => return Err(bad()),
            };
            if *flag {
                return Err(bad());
            }
            *flag = true;
        }
        Ok(a)
    }
}

impl TryFrom<String> for Aiding {
    type Error = UnknownAiding;
    fn try_from(s: String) -> Result<Aiding, UnknownAiding> {
        s.parse()
    }
}

impl From<Aiding> for String {
    fn from(a: Aiding) -> String {
        a.name()
    }
}

impl std::fmt::Display for Aiding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

/// The estimate at one epoch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub t_ns: TimeNs,
    pub p_g_i: Vec3,
    pub v_g_i: Vec3,
    pub q_g_i: Quat,
    pub p_pos: Mat3,
    pub p_vel: Mat3,
    pub p_att: Mat3,
}

impl Row {
    pub fn of(x: &NavState, p: &Mat15) -> Row {
        let b = |i: usize| p.fixed_view::<3, 3>(i, i).clone_owned();
        Row {
            t_ns: x.t_ns,
            p_g_i: x.p_g_i,
            v_g_i: x.v_g_i,
            q_g_i: x.q_g_i,
            p_pos: b(0),
            p_vel: b(3),
            p_att: b(6),
        }
    }
}

/// One LIDAR aiding step, for Fig. 2 and Fig. 4.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarStep {
    pub t_ns: TimeNs,
    pub sensor: u8,
    pub report: LidarReport,
    pub lines: Vec<ExtractedLine>,
}

#[derive(Debug, Default)]
pub struct RunOutput {
    pub rows: Vec<Row>,
    pub lidar: Vec<LidarStep>,
    pub gnss_nis: Vec<(TimeNs, f64)>,
    /// Motion-aid updates: time, kind, NIS, degrees of freedom.
    pub aid_nis: Vec<(TimeNs, AidKind, f64, usize)>,
    pub counts: EngineCounts,
    pub scans: u64,
    pub invalid_returns: InvalidCounts,
    /// How the navigator started and its integrity status changes.
    pub events: Vec<NavEvent>,
    /// Per lidar of the header, with a configured σ_R: what the fits say of it.
    pub noise_checks: Vec<Option<crate::lidar::noise_check::NoiseCheckReport>>,
}

/// The initial covariance a log's header gives (`init_sigma`, each state's 1σ).
pub fn initial_p(h: &Header) -> Mat15 {
    let mut p0 = Mat15::zeros();
    for (i, s) in h.init_sigma.iter().enumerate() {
        p0[(i, i)] = s * s;
    }
    p0
}

/// The engine a log's header describes; a header without an initial state starts at rest at
/// the origin (runs self-initialize such logs instead: [`Runner`]).
pub fn engine_for(h: &Header, window_ns: TimeNs) -> Engine {
    let x0 = h.init_state.unwrap_or(NavState {
        t_ns: 0,
        p_g_i: Vec3::zeros(),
        v_g_i: Vec3::zeros(),
        q_g_i: Quat::identity(),
        b_a: Vec3::zeros(),
        b_g: Vec3::zeros(),
    });
    let filter = Filter::new(x0, initial_p(h), h.filter.clone());
    Engine::new(filter, lidar_uses(h), h.map.clone(), window_ns)
}

/// How the engine uses each LIDAR of a header.
pub fn lidar_uses(h: &Header) -> Vec<LidarUse> {
    h.lidars
        .iter()
        .map(|l| LidarUse {
            extrinsics: l.extrinsics,
            range_max_m: l.range_max_m,
            aiding_period_ns: period_ns(l.aiding_rate_hz),
        })
        .collect()
}

/// Run the filter over `records`, keeping a row every `row_every_ns` (on the IMU grid): from
/// the header's initial state, or, without one, aligned from the data (see [`Runner`]).
pub fn run(
    h: &Header,
    records: &[Record],
    aiding: Aiding,
    row_every_ns: TimeNs,
) -> Result<RunOutput, RunError> {
    let mut runner = Runner::new(h, aiding, row_every_ns)?;
    for r in records {
        runner.push(r);
    }
    Ok(runner.finish())
}

/// Why a log could not be replayed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Extractor(#[from] BadExtractor),
    #[error("self-initialization: {0}")]
    SelfInit(#[from] crate::selfinit::SelfRunError),
}

/// One extractor per LIDAR of the header, configured as the header says.
pub fn extractors_for(h: &Header) -> Result<Vec<Extractor>, BadExtractor> {
    h.lidars
        .iter()
        .enumerate()
        .map(|(sensor, l)| {
            Extractor::new(l.extractor.clone()).map_err(|why| BadExtractor { sensor, why })
        })
        .collect()
}

#[derive(Debug, thiserror::Error)]
#[error("lidar {sensor} of the log header: extractor config: {why}")]
pub struct BadExtractor {
    pub sensor: usize,
    pub why: crate::lidar::ConfigError,
}

/// [`run`] one record at a time, for streamed sources (a bag replay): the records through the
/// extractors into the time-ordered [`Navigator`] (`fusion::sequencer`), the same calls the
/// fusion stage makes live, so a stream gives the same result as the slice and as the service.
/// `res` fills as records go; a caller may drain `res.lidar` to keep memory flat.
pub struct Runner {
    seq: Sequenced,
    extractors: Vec<Extractor>,
    outs: Vec<Output>,
    lines: Vec<ExtractedLine>,
    kidnap: Option<Kidnap>,
    pub res: RunOutput,
}

impl Runner {
    /// The default navigator: the header's initial state if it has one, else self-initialized.
    pub fn new(h: &Header, aiding: Aiding, row_every_ns: TimeNs) -> Result<Runner, BadExtractor> {
        let nav = crate::selfinit::navigator(h, &NavigatorConfig::default(), aiding, row_every_ns);
        Runner::build(h, nav, aiding)
    }

    /// A navigator configured by `cfg`; `self_init` aligns from the data even when the header
    /// has an initial state; `kidnap` teleports the estimate once (the integrity tests).
    pub fn with_config(
        h: &Header,
        aiding: Aiding,
        row_every_ns: TimeNs,
        cfg: &NavigatorConfig,
        self_init: bool,
        kidnap: Option<Kidnap>,
    ) -> Result<Runner, RunError> {
        cfg.align.validate().map_err(SelfRunError::Config)?;
        let mut h0 = h.clone();
        if self_init {
            h0.init_state = None;
        }
        let nav = crate::selfinit::navigator(&h0, cfg, aiding, row_every_ns);
        let mut r = Runner::build(h, nav, aiding)?;
        r.kidnap = kidnap;
        Ok(r)
    }

    fn build(h: &Header, nav: Navigator, aiding: Aiding) -> Result<Runner, BadExtractor> {
        Ok(Runner {
            seq: Sequenced::new(nav, aiding, 0),
            extractors: extractors_for(h)?,
            outs: Vec::new(),
            lines: Vec::new(),
            kidnap: None,
            res: RunOutput::default(),
        })
    }

    pub fn push(&mut self, r: &Record) {
        match r {
            Record::Imu(s) => {
                self.seq.push(Input::Imu(*s), &mut self.outs);
                if let Some(k) = self.kidnap.filter(|k| s.t_ns >= s_to_ns(k.at_s)) {
                    self.seq
                        .nav
                        .kidnap(Vec3::from(k.dp_m), k.dyaw_deg.to_radians());
                    self.kidnap = None;
                }
            }
            Record::Gnss(g) => self.seq.push(Input::Gnss(*g), &mut self.outs),
            Record::Odom(w) => self.seq.push(Input::Odometry(*w), &mut self.outs),
            Record::Scan { sensor, scan } if self.seq.aiding.lidar => {
                let Some(ex) = self.extractors.get_mut(*sensor as usize) else {
                    return;
                };
                let oc = ex.extract(scan, &mut self.lines);
                self.res.scans += 1;
                self.res.invalid_returns.add(&oc.invalid);
                let lines = Input::Lines {
                    sensor: *sensor,
                    t_ns: scan.t_ns,
                    lines: self.lines.clone(),
                    sweep: Sweep::of(scan),
                };
                self.seq.push(lines, &mut self.outs);
            }
            _ => {}
        }
        collect(&mut self.outs, &mut self.res);
    }

    pub fn finish(mut self) -> RunOutput {
        self.seq.flush(&mut self.outs);
        collect(&mut self.outs, &mut self.res);
        self.res.counts = self.seq.engine_counts();
        self.res.events = std::mem::take(&mut self.seq.nav.events);
        self.res.noise_checks = self
            .extractors
            .iter()
            .map(|e| e.noise_check().map(|c| c.report()))
            .collect();
        self.res
    }
}

/// Rows, LIDAR steps and GNSS NIS from the engine's outputs.
pub fn collect(outs: &mut Vec<Output>, res: &mut RunOutput) {
    for o in outs.drain(..) {
        match o {
            Output::Snapshot { state, cov } => res.rows.push(Row::of(&state, &cov)),
            Output::Gnss { t_ns, nis } => res.gnss_nis.push((t_ns, nis)),
            Output::Aid {
                t_ns,
                kind,
                nis,
                dof,
            } => res.aid_nis.push((t_ns, kind, nis, dof)),
            Output::Lidar {
                t_ns,
                sensor,
                report,
                lines,
            } => res.lidar.push(LidarStep {
                t_ns,
                sensor,
                report,
                lines,
            }),
            _ => {}
        }
    }
}

/// The trajectory CSV (documented in `schemas/trajectory.md`), local NED only.
pub fn write_csv(path: &std::path::Path, rows: &[Row]) -> std::io::Result<()> {
    write_csv_geo(path, rows, None)
}

/// The trajectory CSV; with the datum of G, `lat_deg`, `lon_deg`, `h_m` (WGS84, ellipsoidal) of
/// each position follow the NED columns (`geo::Datum::to_geodetic`, exact).
pub fn write_csv_geo(
    path: &std::path::Path,
    rows: &[Row],
    datum: Option<&Datum>,
) -> std::io::Result<()> {
    use std::io::Write;
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    let geo_cols = if datum.is_some() {
        ",lat_deg,lon_deg,h_m"
    } else {
        ""
    };
    writeln!(w, "t_s,p_n_m,p_e_m,p_d_m,v_n_mps,v_e_mps,v_d_mps,q_w,q_x,q_y,q_z,sigma_p_n_m,sigma_p_e_m,sigma_p_d_m,sigma_v_n_mps,sigma_v_e_mps,sigma_v_d_mps,sigma_roll_rad,sigma_pitch_rad,sigma_yaw_rad{geo_cols}")?;
    for r in rows {
        write_row(&mut w, r)?;
        if let Some(d) = datum {
            // 1e-10° is 11 µm on the ground
            let g = d.to_geodetic(&r.p_g_i);
            write!(w, ",{:.10},{:.10},{:.6}", g.lat_deg, g.lon_deg, g.h_m)?;
        }
        writeln!(w)?;
    }
    w.flush()
}

/// One row's NED columns (without the line end).
fn write_row(w: &mut impl std::io::Write, r: &Row) -> std::io::Result<()> {
    let q = r.q_g_i.quaternion();
    let s = |m: &Mat3, i: usize| m[(i, i)].max(0.0).sqrt();
    write!(
        w,
        "{:.9},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.9},{:.9},{:.9},{:.9},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.8},{:.8},{:.8}",
            crate::conventions::ns_to_s(r.t_ns),
            r.p_g_i.x,
            r.p_g_i.y,
            r.p_g_i.z,
            r.v_g_i.x,
            r.v_g_i.y,
            r.v_g_i.z,
            q.w,
            q.i,
            q.j,
            q.k,
            s(&r.p_pos, 0),
            s(&r.p_pos, 1),
            s(&r.p_pos, 2),
            s(&r.p_vel, 0),
            s(&r.p_vel, 1),
            s(&r.p_vel, 2),
            s(&r.p_att, 0),
            s(&r.p_att, 1),
        s(&r.p_att, 2)
    )
}

/// A trajectory CSV that cannot be read, by line (1-based; the header is line 1).
#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error("line {line}: {why}")]
    Bad { line: u64, why: String },
}

/// One row of `schemas/trajectory.md`, by column name.
#[derive(Debug, Deserialize)]
struct CsvRow {
    t_s: f64,
    p_n_m: f64,
    p_e_m: f64,
    p_d_m: f64,
    v_n_mps: f64,
    v_e_mps: f64,
    v_d_mps: f64,
    q_w: f64,
    q_x: f64,
    q_y: f64,
    q_z: f64,
    sigma_p_n_m: f64,
    sigma_p_e_m: f64,
    sigma_p_d_m: f64,
    sigma_v_n_mps: f64,
    sigma_v_e_mps: f64,
    sigma_v_d_mps: f64,
    sigma_roll_rad: f64,
    sigma_pitch_rad: f64,
    sigma_yaw_rad: f64,
}

impl CsvRow {
    /// The row as an estimate with a diagonal covariance, or why not.
    fn to_row(&self) -> Result<Row, String> {
        let all = [
            self.t_s,
            self.p_n_m,
            self.p_e_m,
            self.p_d_m,
            self.v_n_mps,
            self.v_e_mps,
            self.v_d_mps,
            self.q_w,
            self.q_x,
            self.q_y,
            self.q_z,
        ];
        let sigmas = [
            self.sigma_p_n_m,
            self.sigma_p_e_m,
            self.sigma_p_d_m,
            self.sigma_v_n_mps,
            self.sigma_v_e_mps,
            self.sigma_v_d_mps,
            self.sigma_roll_rad,
            self.sigma_pitch_rad,
            self.sigma_yaw_rad,
        ];
        if !all.iter().chain(&sigmas).all(|v| v.is_finite()) || sigmas.iter().any(|s| *s < 0.0) {
            return Err("a value is not finite, or a σ is negative".into());
        }
        let q = nalgebra::Quaternion::new(self.q_w, self.q_x, self.q_y, self.q_z);
        if (q.norm() - 1.0).abs() > 1e-6 {
            return Err(format!("quaternion norm {} is not 1", q.norm()));
        }
        let diag = |a: f64, b: f64, c: f64| Mat3::from_diagonal(&Vec3::new(a * a, b * b, c * c));
        Ok(Row {
            t_ns: crate::conventions::s_to_ns(self.t_s),
            p_g_i: Vec3::new(self.p_n_m, self.p_e_m, self.p_d_m),
            v_g_i: Vec3::new(self.v_n_mps, self.v_e_mps, self.v_d_mps),
            q_g_i: Quat::from_quaternion(q),
            p_pos: diag(self.sigma_p_n_m, self.sigma_p_e_m, self.sigma_p_d_m),
            p_vel: diag(self.sigma_v_n_mps, self.sigma_v_e_mps, self.sigma_v_d_mps),
            p_att: diag(
                self.sigma_roll_rad,
                self.sigma_pitch_rad,
                self.sigma_yaw_rad,
            ),
        })
    }
}

/// Read a trajectory CSV ([`write_csv`]'s format, columns by name, so a reference trajectory
/// from another tool works if it names its columns so): rows strictly increasing in time,
/// covariances diagonal (the file carries only the 1σ).
pub fn read_csv(path: &std::path::Path) -> Result<Vec<Row>, CsvError> {
    let mut rd = csv::Reader::from_path(path).map_err(|e| csv_error(e, 1))?;
    let mut rows: Vec<Row> = Vec::new();
    for rec in rd.deserialize::<CsvRow>() {
        let rec = rec.map_err(|e| csv_error(e, 0))?;
        let line = rows.len() as u64 + 2;
        let row = rec.to_row().map_err(|why| CsvError::Bad { line, why })?;
        if rows.last().is_some_and(|r| r.t_ns >= row.t_ns) {
            let why = "time does not increase".to_string();
            return Err(CsvError::Bad { line, why });
        }
        rows.push(row);
    }
    Ok(rows)
}

fn csv_error(e: csv::Error, fallback_line: u64) -> CsvError {
    let line = e.position().map_or(fallback_line, |p| p.line());
    let why = e.to_string();
    match e.into_kind() {
        csv::ErrorKind::Io(io) => CsvError::Io(io),
        _ => CsvError::Bad { line, why },
    }
}
