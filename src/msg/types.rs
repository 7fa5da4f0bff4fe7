//! Wire types: plain arrays and integers, SI units, frames as in `conventions`.

use super::Validate;
use crate::conventions::{Quat, TimeNs, Vec3};
use crate::fusion::deskew::Sweep;
use crate::fusion::{GnssFix, WheelSpeed};
use crate::ins::ImuSample;
use crate::lidar::{ExtractedLine, Scan};
use crate::map::Plane;
use nalgebra::Matrix2;
use serde::{Deserialize, Serialize};

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// One IMU sample (eqns 1, 2), in I. Key: `lins/<vehicle>/imu`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImuMsg {
    pub t_ns: TimeNs,
    /// ω_m (rad/s).
    pub gyro: [f64; 3],
    /// a_m (m/s²).
    pub accel: [f64; 3],
}

impl Validate for ImuMsg {
    fn validate(&self) -> Result<(), &'static str> {
        if !(finite(&self.gyro) && finite(&self.accel)) {
            return Err("non-finite IMU sample");
        }
        if self.gyro.iter().any(|w| w.abs() > 50.0) || self.accel.iter().any(|a| a.abs() > 2000.0) {
            return Err("IMU sample beyond any sensor's range");
        }
        Ok(())
    }
}

impl From<&ImuSample> for ImuMsg {
    fn from(s: &ImuSample) -> Self {
        ImuMsg {
            t_ns: s.t_ns,
            gyro: s.gyro.into(),
            accel: s.accel.into(),
        }
    }
}

impl From<&ImuMsg> for ImuSample {
    fn from(m: &ImuMsg) -> Self {
        ImuSample {
            t_ns: m.t_ns,
            gyro: Vec3::from(m.gyro),
            accel: Vec3::from(m.accel),
        }
    }
}

/// One raw scan. Key: `lins/<vehicle>/lidar/<sensor>/scan/<seq mod shards>`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScanMsg {
    pub t_ns: TimeNs,
    /// Scan number of this sensor, consecutive.
    pub seq: u64,
    pub sensor: String,
    pub angle_min: f64,
    pub angle_increment: f64,
    pub range_min: f64,
    pub range_max: f64,
    /// Ranges (m); invalid returns travel as they are and are counted by the extractor.
    pub ranges: Vec<f32>,
    /// Time between beams (ns): beam `k` at `t_ns + k·time_increment_ns` (0: instantaneous).
    pub time_increment_ns: TimeNs,
    /// Time between scans (ns; 0: not given).
    pub scan_time_ns: TimeNs,
}

impl Validate for ScanMsg {
    fn validate(&self) -> Result<(), &'static str> {
        if self.ranges.len() > 100_000 {
            return Err("more than 100000 beams");
        }
        Ok(())
    }
}

impl ScanMsg {
    pub fn to_scan(&self) -> Scan {
        Scan {
            t_ns: self.t_ns,
            sensor: self.sensor.clone(),
            angle_min: self.angle_min,
            angle_increment: self.angle_increment,
            range_min: self.range_min,
            range_max: self.range_max,
            ranges: self.ranges.clone(),
            intensities: None,
            time_increment_ns: self.time_increment_ns,
            scan_time_ns: self.scan_time_ns,
        }
    }

    pub fn from_scan(s: &Scan, seq: u64) -> Self {
        ScanMsg {
            t_ns: s.t_ns,
            seq,
            sensor: s.sensor.clone(),
            angle_min: s.angle_min,
            angle_increment: s.angle_increment,
            range_min: s.range_min,
            range_max: s.range_max,
            ranges: s.ranges.clone(),
            time_increment_ns: s.time_increment_ns,
            scan_time_ns: s.scan_time_ns,
        }
    }
}

/// One line measurement χ = [φ ρ]ᵀ in L.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LineMsg {
    pub phi: f64,
    pub rho: f64,
    /// P_χ as `[σ_φφ, σ_φρ, σ_ρρ]` (rad², rad·m, m²).
    pub cov: [f64; 3],
    pub n_points: u32,
    /// End points in L (m).
    pub endpoints: [[f64; 2]; 2],
    pub rms_m: f64,
}

/// The lines of one scan. Key: `lins/<vehicle>/lidar/<sensor>/lines`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinesMsg {
    pub t_ns: TimeNs,
    pub seq: u64,
    pub sensor: String,
    pub lines: Vec<LineMsg>,
    /// Valid and invalid returns of the scan.
    pub valid: u32,
    pub invalid: u32,
    /// The scan's beam timing, for fusion's deskew (`fusion::deskew`); the default is an
    /// instantaneous scan.
    pub sweep: Sweep,
}

impl Validate for LinesMsg {
    fn validate(&self) -> Result<(), &'static str> {
        if let Some(why) = self.sweep.error() {
            return Err(why);
        }
        for l in &self.lines {
            let ok = finite(&[l.phi, l.rho, l.rms_m])
                && finite(&l.cov)
                && l.endpoints.iter().all(|e| finite(e));
            if !ok {
                return Err("non-finite line");
            }
            let det = l.cov[0] * l.cov[2] - l.cov[1] * l.cov[1];
            if !(l.cov[0] > 0.0 && det > 0.0 && l.rho > 0.0) {
                return Err("line covariance not positive definite, or ρ ≤ 0");
            }
        }
        Ok(())
    }
}

impl LineMsg {
    pub fn from_line(l: &ExtractedLine) -> Self {
        LineMsg {
            phi: l.phi,
            rho: l.rho,
            cov: [l.cov[(0, 0)], l.cov[(0, 1)], l.cov[(1, 1)]],
            n_points: l.n_points,
            endpoints: l.endpoints,
            rms_m: l.rms_m,
        }
    }

    pub fn to_line(&self, t_ns: TimeNs) -> ExtractedLine {
        ExtractedLine {
            t_ns,
            phi: self.phi,
            rho: self.rho,
            cov: Matrix2::new(self.cov[0], self.cov[1], self.cov[1], self.cov[2]),
            n_points: self.n_points,
            endpoints: self.endpoints,
            rms_m: self.rms_m,
            chi2_per_dof: f64::NAN,
            iterations: 0,
        }
    }
}

/// How fusion used one line of a scan (same order as the scan's `LinesMsg`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LineUseMsg {
    /// The plane it was associated with (eqn 39's Mahalanobis gate), if any.
    pub plane_id: Option<u32>,
    /// Residual `[φ − φ̂, ρ − ρ̂]` (rad, m; eqns 40–41).
    pub residual: Option<[f64; 2]>,
    /// Innovation covariance `S` as `[S_φφ, S_φρ, S_ρρ]`.
    pub s: Option<[f64; 3]>,
    pub nis: Option<f64>,
}

/// Fusion's use of one scan: its lines, how each was used, and the predicted line (eqn 21) of
/// every mapped plane in view. Key: `lins/<vehicle>/lidar/<sensor>/report`, per aided scan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarReportMsg {
    pub t_ns: TimeNs,
    pub sensor: String,
    pub lines: Vec<LineMsg>,
    pub uses: Vec<LineUseMsg>,
    /// `(plane id, φ̂, ρ̂)` of every plane predicted in the scan plane.
    pub predictions: Vec<(u32, f64, f64)>,
}

impl Validate for LidarReportMsg {
    fn validate(&self) -> Result<(), &'static str> {
        if self.uses.len() != self.lines.len() {
            return Err("one use per line");
        }
        if self
            .predictions
            .iter()
            .any(|(_, a, b)| !(a.is_finite() && b.is_finite()))
        {
            return Err("non-finite prediction");
        }
        Ok(())
    }
}

/// A GNSS position fix of the antenna, in G. Key: `lins/<vehicle>/gnss`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GnssMsg {
    pub t_ns: TimeNs,
    /// Fix number of its publisher, consecutive over the fixes published (an outage without
    /// a fix skips none), so the receiver can count the fixes lost on the way.
    pub seq: u64,
    pub p_g_ant: [f64; 3],
    pub sigma_h: f64,
    pub sigma_v: f64,
}

impl Validate for GnssMsg {
    fn validate(&self) -> Result<(), &'static str> {
        if !(finite(&self.p_g_ant)
            && self.sigma_h > 0.0
            && self.sigma_v > 0.0
            && self.sigma_h.is_finite()
            && self.sigma_v.is_finite())
        {
            return Err("non-finite fix or σ ≤ 0");
        }
        Ok(())
    }
}

impl GnssMsg {
    /// Fix `g` as the `seq`-th fix its publisher sends.
    pub fn from_fix(g: &GnssFix, seq: u64) -> Self {
        GnssMsg {
            t_ns: g.t_ns,
            seq,
            p_g_ant: g.p_g_ant.into(),
            sigma_h: g.sigma_h,
            sigma_v: g.sigma_v,
        }
    }
}

impl From<&GnssMsg> for GnssFix {
    fn from(m: &GnssMsg) -> Self {
        GnssFix {
            t_ns: m.t_ns,
            p_g_ant: Vec3::from(m.p_g_ant),
            sigma_h: m.sigma_h,
            sigma_v: m.sigma_v,
        }
    }
}

/// Wheel speed from the car's bus: the signed forward speed of the rear-axle centre.
/// Key: `lins/<vehicle>/odom`, at the bus rate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OdomMsg {
    pub t_ns: TimeNs,
    pub speed_mps: f64,
}

/// Faster than any road vehicle: a value beyond it is a corrupt or foreign message.
const MAX_WHEEL_SPEED_MPS: f64 = 100.0;

impl Validate for OdomMsg {
    fn validate(&self) -> Result<(), &'static str> {
        if !(self.speed_mps.is_finite() && self.speed_mps.abs() <= MAX_WHEEL_SPEED_MPS) {
            return Err("wheel speed not finite or beyond 100 m/s");
        }
        Ok(())
    }
}

impl From<&WheelSpeed> for OdomMsg {
    fn from(w: &WheelSpeed) -> Self {
        OdomMsg {
            t_ns: w.t_ns,
            speed_mps: w.speed_mps,
        }
    }
}

impl From<&OdomMsg> for WheelSpeed {
    fn from(m: &OdomMsg) -> Self {
        WheelSpeed {
            t_ns: m.t_ns,
            speed_mps: m.speed_mps,
        }
    }
}

/// Navigation state at one instant. Key: `lins/<vehicle>/nav` (propagator, IMU rate).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NavMsg {
    pub t_ns: TimeNs,
    pub p_g_i: [f64; 3],
    pub v_g_i: [f64; 3],
    /// `q_g_i` as `[w, x, y, z]`.
    pub q_g_i: [f64; 4],
    /// 1σ of position (m), velocity (m/s) and attitude δθ (rad), each about N, E, D.
    pub sigma_p: [f64; 3],
    pub sigma_v: [f64; 3],
    pub sigma_att: [f64; 3],
    /// Time of the fusion snapshot this state was propagated from.
    pub base_t_ns: TimeNs,
    /// Freshness: re-based on a recent snapshot, or dead reckoning.
    pub status: NavStatus,
    /// The integrity of the snapshot this state was propagated from (schema 5).
    pub integrity: Integrity,
}

/// Whether a navigation state is fused or dead-reckoned. On the wire a varint of the variant
/// index: the same bytes as the `u8` (0, 1) of schema 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum NavStatus {
    /// Re-based on a recent fusion snapshot.
    Fused,
    /// Fusion silent for longer than the propagator's `stale_after`.
    DeadReckoning,
}

/// What a navigation solution can be trusted for (`fusion::integrity`, issue 10 §5): fusion's
/// integrity monitor over windowed NIS of LIDAR and GNSS and the covariance. On the wire a
/// varint of the variant index (0 … 3); an unknown index does not decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Integrity {
    /// No state yet (aligning, searching the map). Never on a state message: fusion publishes
    /// no state before it has one, and a receiver refuses a state that says so.
    Initializing,
    /// Aided and consistent.
    Fused,
    /// Usable with care: no recent aiding, inconsistent residuals, or a large covariance.
    Degraded,
    /// The estimate disagrees with what the sensors see (re-initializing if configured).
    Lost,
}

impl Integrity {
    pub const ALL: [Integrity; 4] = [
        Integrity::Initializing,
        Integrity::Fused,
        Integrity::Degraded,
        Integrity::Lost,
    ];

    pub fn name(&self) -> &'static str {
        crate::fusion::integrity::NavStatus::from(*self).name()
    }

    /// The variant index, as on the wire and on the `lins_nav_integrity` gauge.
    pub fn index(&self) -> i64 {
        *self as i64
    }

    /// A state message (`FusionStateMsg`, `NavMsg`) carries a state: never `Initializing`.
    fn validate_on_state(&self) -> Result<(), &'static str> {
        match self {
            Integrity::Initializing => Err("a navigation state cannot be initializing"),
            _ => Ok(()),
        }
    }
}

impl From<crate::fusion::integrity::NavStatus> for Integrity {
    fn from(s: crate::fusion::integrity::NavStatus) -> Self {
        use crate::fusion::integrity::NavStatus as S;
        match s {
            S::Initializing => Integrity::Initializing,
            S::Fused => Integrity::Fused,
            S::Degraded => Integrity::Degraded,
            S::Lost => Integrity::Lost,
        }
    }
}

impl From<Integrity> for crate::fusion::integrity::NavStatus {
    fn from(s: Integrity) -> Self {
        use crate::fusion::integrity::NavStatus as S;
        match s {
            Integrity::Initializing => S::Initializing,
            Integrity::Fused => S::Fused,
            Integrity::Degraded => S::Degraded,
            Integrity::Lost => S::Lost,
        }
    }
}

impl Validate for NavMsg {
    fn validate(&self) -> Result<(), &'static str> {
        self.integrity.validate_on_state()?;
        if !(finite(&self.p_g_i)
            && finite(&self.v_g_i)
            && finite(&self.q_g_i)
            && finite(&self.sigma_p)
            && finite(&self.sigma_v)
            && finite(&self.sigma_att))
        {
            return Err("non-finite navigation state");
        }
        Ok(())
    }
}

pub fn quat_to_wire(q: &Quat) -> [f64; 4] {
    let q = q.quaternion();
    [q.w, q.i, q.j, q.k]
}

pub fn quat_from_wire(q: &[f64; 4]) -> Quat {
    Quat::new_normalize(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// A fusion snapshot: the full state and its 15 × 15 covariance at a (past) time.
/// Key: `lins/<vehicle>/fusion/state`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FusionStateMsg {
    pub t_ns: TimeNs,
    pub p_g_i: [f64; 3],
    pub v_g_i: [f64; 3],
    pub q_g_i: [f64; 4],
    pub b_a: [f64; 3],
    pub b_g: [f64; 3],
    /// Upper triangle of P, row by row (120 values), order of eqn 11.
    pub cov_upper: Vec<f64>,
    /// The integrity monitor's status at this snapshot (schema 5).
    pub integrity: Integrity,
}

impl Validate for FusionStateMsg {
    fn validate(&self) -> Result<(), &'static str> {
        self.integrity.validate_on_state()?;
        if self.cov_upper.len() != 120 {
            return Err("covariance needs 120 values");
        }
        if !(finite(&self.p_g_i)
            && finite(&self.v_g_i)
            && finite(&self.q_g_i)
            && finite(&self.b_a)
            && finite(&self.b_g)
            && finite(&self.cov_upper))
        {
            return Err("non-finite fusion state");
        }
        let qn = self.q_g_i.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (qn - 1.0).abs() > 1e-6 {
            return Err("attitude quaternion is not of unit length");
        }
        if self.t_ns < 0 {
            return Err("negative time");
        }
        // symmetric (it is, from its upper triangle) and positive-definite: positive variances
        // and a correlation matrix (scale-free: variances span 1e-12 … 1e4) that is not singular
        let (_, p) = self.to_filter();
        let d = p.diagonal();
        if d.iter().any(|v| !(*v > 0.0)) {
            return Err("covariance has a variance that is not positive");
        }
        let s = d.map(|v| 1.0 / v.sqrt());
        let corr = crate::ins::error_model::Mat15::from_fn(|i, j| p[(i, j)] * s[i] * s[j]);
        if !smallest_eigenvalue_above(corr, MIN_CORRELATION_EIGENVALUE) {
            return Err("covariance is not positive-definite");
        }
        Ok(())
    }
}

/// A snapshot's correlation matrix must have every eigenvalue above this (scale-free).
pub const MIN_CORRELATION_EIGENVALUE: f64 = 1e-9;

/// Whether the symmetric `m`'s smallest eigenvalue exceeds `floor`: `m − floor·I` has a
/// Cholesky factor exactly then. Every subscriber of fusion's snapshots (recorder, propagator,
/// live view) validates each one, and the eigenvalues this replaced cost 15–20 times as much.
pub fn smallest_eigenvalue_above(m: crate::ins::error_model::Mat15, floor: f64) -> bool {
    let shifted = m - crate::ins::error_model::Mat15::identity() * floor;
    shifted.cholesky().is_some()
}

/// The propagator's newest full state and the IMU sample it stands on, for a restarted fusion
/// to resume from. Queryable: `lins/<vehicle>/nav/resume` (empty query payload).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResumeMsg {
    pub state: FusionStateMsg,
    pub imu: ImuMsg,
}

impl Validate for ResumeMsg {
    fn validate(&self) -> Result<(), &'static str> {
        self.state.validate()?;
        self.imu.validate()?;
        if self.state.t_ns != self.imu.t_ns {
            return Err("the state must stand on its IMU sample");
        }
        Ok(())
    }
}

/// Planes within `radius_m` of `center_ne_m`. Sent to `lins/fleet/map/query`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MapQuery {
    pub center_ne_m: [f64; 2],
    pub radius_m: f64,
}

impl Validate for MapQuery {
    fn validate(&self) -> Result<(), &'static str> {
        if !(finite(&self.center_ne_m) && self.radius_m > 0.0 && self.radius_m <= 50_000.0) {
            return Err("query needs a finite centre and 0 < radius ≤ 50 km");
        }
        Ok(())
    }
}

/// The planes of a region, at a map version, with the versions of the region's tiles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapReply {
    pub version: u64,
    /// Tiles meeting the query square that were ever changed (absent: version 0).
    pub tiles: Vec<TileVersion>,
    pub planes: Vec<Plane>,
}

impl Validate for MapReply {
    fn validate(&self) -> Result<(), &'static str> {
        if self.planes.iter().any(|p| p.validate().is_err()) {
            return Err("invalid plane");
        }
        Ok(())
    }
}

/// The map-update types are the core's (`map::update`); the wire carries them as they are.
pub use crate::map::update::{MapOp, MapUpdate, TileVersion, UpdateAck as MapUpdateAck};

/// The wire's bounds only; the map server's limits and the planes' rules are checked by the
/// store, whose rejection names the plane and the rule.
impl Validate for MapUpdate {
    fn validate(&self) -> Result<(), &'static str> {
        if self.ops.is_empty() || self.ops.len() > 100_000 {
            return Err("an update needs 1 to 100000 operations");
        }
        if self.id.is_empty() {
            return Err("an update needs an id");
        }
        Ok(())
    }
}

impl Validate for MapUpdateAck {
    fn validate(&self) -> Result<(), &'static str> {
        Ok(())
    }
}

/// Published on `lins/fleet/map/updates` after every applied update: the new map version and
/// the tiles it changed, at their new versions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapNotice {
    pub version: u64,
    pub tiles: Vec<TileVersion>,
}

impl Validate for MapNotice {
    fn validate(&self) -> Result<(), &'static str> {
        Ok(())
    }
}

/// Fusion's progress, for sources that pace a replay on the pipeline.
/// Key: `lins/<vehicle>/fusion/progress`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProgressMsg {
    /// Newest GNSS fix received (ns; `i64::MIN` before any).
    pub gnss_t_ns: TimeNs,
    /// Highest scan number whose lines were received, per sensor.
    pub lines_seq: Vec<(String, u64)>,
    /// Snapshots (`FusionStateMsg`) published so far.
    pub snapshots: u64,
    /// The log's end was seen and everything buffered was processed.
    pub done: bool,
    /// Newest wheel-speed sample received (ns; `i64::MIN` before any).
    pub odom_t_ns: TimeNs,
}

impl Validate for ProgressMsg {
    fn validate(&self) -> Result<(), &'static str> {
        Ok(())
    }
}

/// Commands to the stages. Key: `lins/<vehicle>/control`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ControlMsg {
    /// The replayed log ended: process everything buffered, then report `done`.
    EndOfLog,
}

impl Validate for ControlMsg {
    fn validate(&self) -> Result<(), &'static str> {
        Ok(())
    }
}

impl FusionStateMsg {
    pub fn from_filter(
        x: &crate::ins::NavState,
        p: &crate::ins::error_model::Mat15,
        integrity: Integrity,
    ) -> Self {
        let mut cov_upper = Vec::with_capacity(120);
        for i in 0..15 {
            for j in i..15 {
                cov_upper.push(p[(i, j)]);
            }
        }
        FusionStateMsg {
            t_ns: x.t_ns,
            p_g_i: x.p_g_i.into(),
            v_g_i: x.v_g_i.into(),
            q_g_i: quat_to_wire(&x.q_g_i),
            b_a: x.b_a.into(),
            b_g: x.b_g.into(),
            cov_upper,
            integrity,
        }
    }

    pub fn to_filter(&self) -> (crate::ins::NavState, crate::ins::error_model::Mat15) {
        let mut p = crate::ins::error_model::Mat15::zeros();
        let mut k = 0;
        for i in 0..15 {
            for j in i..15 {
                p[(i, j)] = self.cov_upper[k];
                p[(j, i)] = self.cov_upper[k];
                k += 1;
            }
        }
        let x = crate::ins::NavState {
            t_ns: self.t_ns,
            p_g_i: Vec3::from(self.p_g_i),
            v_g_i: Vec3::from(self.v_g_i),
            q_g_i: quat_from_wire(&self.q_g_i),
            b_a: Vec3::from(self.b_a),
            b_g: Vec3::from(self.b_g),
        };
        (x, p)
    }
}

/// One pass of one vehicle's map evidence (`map::change`), published by its fusion on
/// `lins/fleet/map/evidence` at the end of a pass or periodically.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapEvidenceMsg {
    /// The sending vehicle's name (a key chunk; must be a fleet vehicle the server knows).
    pub vehicle: String,
    /// The vehicle's pass counter (with the vehicle, names the pass).
    pub pass: u64,
    /// The map version the pass was associated against.
    pub map_version: u64,
    pub evidence: crate::map::change::PassEvidence,
}

impl Validate for MapEvidenceMsg {
    fn validate(&self) -> Result<(), &'static str> {
        if super::keys::Name::vehicle(&self.vehicle).is_err() {
            return Err("evidence: vehicle must be a valid vehicle name");
        }
        self.evidence.validate()
    }
}
