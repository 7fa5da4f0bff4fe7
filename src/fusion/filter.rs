//! The error-state EKF: covariance propagation (eqn 16), the Joseph-form update of eqn 61 with
//! Schmidt consider states for map error, error-state injection and reset, GNSS and LIDAR aiding.

use super::deskew::Deskew;
use super::iterated::{relinearize, Linearization};
use super::map_error::MapErrors;
use super::odometry::{OdometryConfig, WheelScale};
use super::plane_line::{jacobians, predict, Extrinsics, LinePrediction};
use crate::conventions::{dt_s, idx, skew, wrap_angle, Mat3, TimeNs, Vec3, STANDARD_GRAVITY};
use crate::ins::error_model::Mat15;
use crate::ins::{step_with_cov, ImuNoise, ImuSample, NavState};
use crate::lidar::ExtractedLine;
use crate::map::Plane;
use crate::stats::chi2_quantile;
use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, SMatrix, Vector2};
use serde::{Deserialize, Serialize};

pub type Vec15 = SMatrix<f64, 15, 1>;

/// Filter parameters (units in the names or docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterConfig {
    pub imu_noise: ImuNoise,
    /// Gravity magnitude (m/s²), down in G.
    pub gravity: f64,
    /// GNSS antenna position in I (m).
    pub gnss_lever_arm: Vec3,
    /// GNSS fixes whose NIS exceeds this χ²(3) quantile are rejected as outliers.
    pub gnss_gate_prob: f64,
    /// Association gate δ_a of Sec. V-B3 as a χ²(2) probability.
    pub lidar_gate_prob: f64,
    /// A line is not used when a second, distinct plane's d² is within this of the best's
    /// (0: off; see `drop_ambiguous`).
    pub ambiguity_margin: f64,
    /// Carry map error as augmented states (see `map_error`); off: the map is taken as exact.
    pub map_error_states: bool,
    /// Planes with map states at once; the least recently used is marginalized beyond this.
    pub max_map_planes: usize,
    /// Consider the map states (Schmidt–Kalman: zero gain rows, the default) rather than
    /// estimate them. Both keep the covariance honest; estimating them lets the filter refine
    /// the map but makes it sensitive to second-order coupling between normal error and
    /// along-track error (see `map_error`), and was less robust over Monte Carlo seeds.
    pub map_error_consider_only: bool,
    /// A line associates with a plane only if its end points fall on the plane's extent, within
    /// this margin plus 3σ of horizontal position (m).
    pub extent_margin_m: f64,
    /// IMU gaps longer than this (s) are refused (the state would be meaningless).
    pub max_imu_gap_s: f64,
    /// Walls within this angle of the travel direction give no along-track information
    /// (see `constrain_along_track`) (deg).
    pub along_track_constraint_deg: f64,
    /// Wheel speed, NHC and ZUPT models (used only when those aids are on).
    pub odometry: OdometryConfig,
    /// Lines of sweeping scanners moved to the scan's time with the INS motion (`ins`, the
    /// default; absent from headers that do not change it) or taken as instantaneous (`off`).
    #[serde(skip_serializing_if = "Deskew::is_default")]
    pub deskew: Deskew,
}

impl Default for FilterConfig {
    fn default() -> Self {
        Self {
            imu_noise: ImuNoise::default(),
            gravity: STANDARD_GRAVITY,
            gnss_lever_arm: Vec3::zeros(),
            gnss_gate_prob: 0.9999,
            lidar_gate_prob: 0.999,
            ambiguity_margin: 9.0,
            map_error_states: true,
            max_map_planes: 24,
            map_error_consider_only: true,
            extent_margin_m: 1.0,
            max_imu_gap_s: 1.0,
            along_track_constraint_deg: 2.0,
            odometry: OdometryConfig::default(),
            deskew: Deskew::Ins,
        }
    }
}

/// A loosely coupled GNSS position fix of the antenna, in G.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GnssFix {
    pub t_ns: TimeNs,
    pub p_g_ant: Vec3,
    /// 1σ horizontal and vertical (m).
    pub sigma_h: f64,
    pub sigma_v: f64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FilterError {
    #[error("IMU sample at {t} ns is not after the filter time {now} ns")]
    NotIncreasing { t: TimeNs, now: TimeNs },
    #[error("IMU gap of {0} s exceeds the limit")]
    Gap(f64),
    #[error("non-finite input")]
    NonFinite,
    #[error("measurement at {t} ns does not match the filter time {now} ns")]
    TimeMismatch { t: TimeNs, now: TimeNs },
    #[error("innovation covariance is not positive definite")]
    Singular,
    #[error("GNSS fix rejected as an outlier (NIS {0:.1})")]
    Outlier(f64),
}

/// One line's fate in a LIDAR update, for counting, plots (Fig. 4) and the GUI (Fig. 2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LineReport {
    pub line: usize,
    pub plane_id: Option<u32>,
    /// Predicted χ̂ of the associated plane, before the update.
    pub predicted: Option<[f64; 2]>,
    /// Residual r = χ − χ̂ (eqns 40–41), φ wrapped.
    pub residual: Option<[f64; 2]>,
    /// Innovation covariance S = H P Hᵀ + P_χ.
    pub s: Option<[f64; 4]>,
    pub nis: Option<f64>,
}

impl LineReport {
    /// A line no plane was associated with.
    fn unassociated(line: usize) -> LineReport {
        LineReport {
            line,
            plane_id: None,
            predicted: None,
            residual: None,
            s: None,
            nis: None,
        }
    }
}

/// The along-track direction of [`Filter::constrain_along_track`] stays where it is until the
/// heading turns more than this away from it (deg): above the heading's wander on a straight
/// street (a yaw correction is a few mrad), well below a turn.
const ALONG_REF_TURN_DEG: f64 = 0.5;

/// Predicted lines closer than this are one hypothesis (collinear façades), not rivals.
const DISTINCT_RHO_M: f64 = 0.5;
const DISTINCT_PHI_DEG: f64 = 2.0;

/// Drop every candidate of a line that two distinct planes explain about equally well: within
/// `margin` of d² of each other (a likelihood ratio under `exp(margin / 2)`) while predicting
/// lines that differ by more than `distinct_rho_m` or `distinct_phi_rad`. Collinear façades
/// predict the same line and are not rivals (the extent decides between them). After a GNSS
/// outage the along-track σ can span the spacing of parallel cross walls; the nearest in d²
/// is then a coin toss, and a wrong one collapses σ at an error of its spacing (urban-canyon
/// seed 5: a cross wall 9 m off taken at 269 s, 19 m of error at σ 0.08 m). Returns how many
/// lines were dropped.
fn drop_ambiguous(
    cands: &mut Vec<(usize, usize, f64)>,
    preds: &[(usize, LinePrediction)],
    margin: f64,
    distinct_rho_m: f64,
    distinct_phi_rad: f64,
) -> usize {
    let mut ambiguous = std::collections::BTreeSet::new();
    for (i, a) in cands.iter().enumerate() {
        for b in &cands[i + 1..] {
            if a.0 != b.0 || (a.2 - b.2).abs() >= margin {
                continue;
            }
            let (pa, pb) = (&preds[a.1].1, &preds[b.1].1);
            if (pa.rho - pb.rho).abs() > distinct_rho_m
                || wrap_angle(pa.phi - pb.phi).abs() > distinct_phi_rad
            {
                ambiguous.insert(a.0);
            }
        }
    }
    cands.retain(|c| !ambiguous.contains(&c.0));
    ambiguous.len()
}

/// Each line to at most one plane and each plane to at most one line, greedily by d² (the
/// nearest pairs first); pairs returned in line order.
fn pair_greedily(
    mut cands: Vec<(usize, usize, f64)>,
    n_lines: usize,
    n_preds: usize,
) -> Vec<(usize, usize)> {
    cands.sort_by(|a, b| a.2.total_cmp(&b.2));
    let mut line_taken = vec![false; n_lines];
    let mut plane_taken = vec![false; n_preds];
    let mut pairs = Vec::new();
    for &(li, pk, _) in &cands {
        if !line_taken[li] && !plane_taken[pk] {
            line_taken[li] = true;
            plane_taken[pk] = true;
            pairs.push((li, pk));
        }
    }
    pairs.sort_unstable();
    pairs
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LidarReport {
    pub lines: Vec<LineReport>,
    pub associated: usize,
    pub gated_out: usize,
    /// Lines two distinct planes explained about equally well (not used, see `drop_ambiguous`).
    pub ambiguous: usize,
    /// Predictions of every plane in view, for the GUI: (plane id, φ̂, ρ̂).
    pub predictions: Vec<(u32, f64, f64)>,
    /// Where the scanner stood, as estimated before this scan's updates (what the residuals
    /// were formed at): places the lines in G for change detection (`fusion::change`).
    #[serde(default)]
    pub pose: Option<ScanPose>,
}

/// The scanner's pose in G and the 3×3 covariance of its position, at a scan.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScanPose {
    pub p_g_l: Vec3,
    pub q_g_l: crate::conventions::Quat,
    pub p_pos: Mat3,
}

/// The 15-state error-state EKF of Sec. IV-D and V.
#[derive(Debug, Clone)]
pub struct Filter {
    pub cfg: FilterConfig,
    pub x: NavState,
    pub p: Mat15,
    last_imu: Option<ImuSample>,
    pub map_err: MapErrors,
    /// The wheel scale-factor state, once odometry arrives (see `odometry`).
    pub wheel: Option<WheelScale>,
    lidar_gate: f64,
    gnss_gate: f64,
    /// Motion-aid gates: the χ²(1), χ²(2), χ²(3) quantiles of `odometry.gate_prob`.
    pub(super) aid_gates: [f64; 3],
    /// The along-track direction (horizontal unit vector in G) parallel walls are kept from
    /// informing: the heading, held while it stays within [`ALONG_REF_TURN_DEG`] (see
    /// [`Self::constrain_along_track`]); `None` before the first scan.
    along_ref: Option<Vec3>,
}

impl Filter {
    pub fn new(x0: NavState, p0: Mat15, cfg: FilterConfig) -> Self {
        let lidar_gate = chi2_quantile(2.0, cfg.lidar_gate_prob);
        let gnss_gate = chi2_quantile(3.0, cfg.gnss_gate_prob);
        let cfg_gate = cfg.odometry.gate_prob;
        let max = if cfg.map_error_states {
            cfg.max_map_planes
        } else {
            0
        };
        Self {
            cfg,
            x: x0,
            p: p0,
            last_imu: None,
            map_err: MapErrors::new(max),
            wheel: None,
            lidar_gate,
            gnss_gate,
            aid_gates: [1.0, 2.0, 3.0].map(|k| chi2_quantile(k, cfg_gate)),
            along_ref: None,
        }
    }

    /// Resume from a state already propagated to IMU sample `last` (a restarted fusion taking
    /// over the propagator's state): the next sample continues from `last` with no jump.
    pub fn resumed(x: NavState, p0: Mat15, last: ImuSample, cfg: FilterConfig) -> Self {
        let mut f = Filter::new(
            NavState {
                t_ns: last.t_ns,
                ..x
            },
            p0,
            cfg,
        );
        f.last_imu = Some(last);
        f
    }

    pub fn time(&self) -> TimeNs {
        self.x.t_ns
    }

    pub fn last_imu(&self) -> Option<&ImuSample> {
        self.last_imu.as_ref()
    }

    /// Propagate state (eqns 5–9) and covariance (eqn 16) to the sample `s`.
    pub fn propagate(&mut self, s: &ImuSample) -> Result<(), FilterError> {
        if !s.is_finite() {
            return Err(FilterError::NonFinite);
        }
        let Some(prev) = self.last_imu else {
            self.x.t_ns = s.t_ns;
            self.last_imu = Some(*s);
            return Ok(());
        };
        if s.t_ns <= prev.t_ns {
            return Err(FilterError::NotIncreasing {
                t: s.t_ns,
                now: prev.t_ns,
            });
        }
        let dt = dt_s(prev.t_ns, s.t_ns);
        if dt > self.cfg.max_imu_gap_s {
            return Err(FilterError::Gap(dt));
        }
        let (x, p, phi) = step_with_cov(
            &self.x,
            &self.p,
            &prev,
            s,
            &self.cfg.imu_noise,
            self.cfg.gravity,
        );
        self.map_err.on_propagate(&phi);
        if let Some(w) = &mut self.wheel {
            w.propagate(&phi, dt, self.cfg.odometry.scale_walk_per_sqrt_s);
        }
        self.x = x;
        self.p = p;
        self.last_imu = Some(*s);
        Ok(())
    }

    /// Inject an error-state correction into the nominal state (eqn 14 for attitude) and reset it.
    fn inject(&mut self, dx: &Vec15) {
        self.x = self.x.corrected(dx);
    }

    /// Innovation covariance `S = H P Hᵀ + H P_xc H_cᵀ + H_c P_cx Hᵀ + H_c P_cc H_cᵀ + R`, with
    /// the map states of one plane (its slot), if it has any.
    fn innovation<const M: usize>(
        &self,
        h: &SMatrix<f64, M, 15>,
        hc: Option<(Option<usize>, &SMatrix<f64, M, 3>)>,
        r: &SMatrix<f64, M, M>,
    ) -> SMatrix<f64, M, M> {
        let mut s = h * self.p * h.transpose() + r;
        if let Some((Some(slot), hc)) = hc {
            let pxc: SMatrix<f64, 15, 3> = self
                .map_err
                .pxc
                .fixed_view::<15, 3>(0, 3 * slot)
                .into_owned();
            let pcc: Matrix3<f64> = self
                .map_err
                .pcc
                .fixed_view::<3, 3>(3 * slot, 3 * slot)
                .into_owned();
            let cross = h * pxc * hc.transpose();
            s += cross + cross.transpose() + hc * pcc * hc.transpose();
        }
        (s + s.transpose()) * 0.5
    }

    /// Eqn 61 on the covariance augmented with the wheel scale state (when carried) and the map
    /// states, in Joseph form `P⁺ = (I − KH) P (I − KH)ᵀ + K R Kᵀ` (evaluated through the few
    /// columns `H` measures and as rank-M corrections: [`joseph_low_rank`]), then injection of
    /// the correction into the nominal state, the scale and the map estimates, and reset. State
    /// order: 15 INS, `na` scale, `3m` map. Map states considered (the default):
    /// [`Self::update_schmidt`].
    pub(super) fn update<const M: usize>(
        &mut self,
        h: &SMatrix<f64, M, 15>,
        ha: Option<&SMatrix<f64, M, 1>>,
        hc: Option<(usize, &SMatrix<f64, M, 3>)>,
        resid: &SMatrix<f64, M, 1>,
        r: &SMatrix<f64, M, M>,
    ) -> Result<(), FilterError> {
        if self.cfg.map_error_consider_only {
            return self.update_schmidt(h, ha, hc, resid, r);
        }
        let mut p = self.augmented_covariance();
        let na = self.wheel.is_some() as usize;
        let mut h_cols = MeasuredColumns::default();
        h_cols.push_block(0, h.columns(0, 15));
        if let (Some(ha), 1) = (ha, na) {
            h_cols.push_block(15, ha.columns(0, 1));
        }
        if let Some((slot, hc)) = hc {
            h_cols.push_block(15 + na + 3 * slot, hc.columns(0, 3));
        }
        let pht = h_cols.p_ht::<M>(&p);
        let s = h_cols.h_p_ht::<M>(&pht) + DMatrix::from_column_slice(M, M, r.as_slice());
        let s = (&s + s.transpose()) * 0.5;
        let s_inv = s.clone().cholesky().ok_or(FilterError::Singular)?.inverse();
        let k = &pht * s_inv;
        joseph_low_rank(&mut p, &k, &pht, &s);
        let dx: DVector<f64> = &k * DVector::from_column_slice(resid.as_slice());
        if !(dx.iter().all(|v| v.is_finite()) && p.iter().all(|v| v.is_finite())) {
            return Err(FilterError::NonFinite);
        }
        self.store_augmented(&p, &dx);
        Ok(())
    }

    /// [`Self::update`] when the map states are considered (Schmidt: zero gain rows), exactly
    /// the same Joseph form without the blocks it leaves alone: with `K_c = 0`,
    /// `P⁺_xx = P_xx − K_x (PHᵀ)_xᵀ + (K_x S − (PHᵀ)_x) K_xᵀ`, `P⁺_xc = P_xc − K_x (PHᵀ)_cᵀ`,
    /// `P_cc` unchanged: `O(n_x·n·M)` instead of `O(n²·M)` over every map state.
    fn update_schmidt<const M: usize>(
        &mut self,
        h: &SMatrix<f64, M, 15>,
        ha: Option<&SMatrix<f64, M, 1>>,
        hc: Option<(usize, &SMatrix<f64, M, 3>)>,
        resid: &SMatrix<f64, M, 1>,
        r: &SMatrix<f64, M, M>,
    ) -> Result<(), FilterError> {
        let mut pxx = self.nav_covariance();
        let nx = pxx.nrows();
        let mut hx = DMatrix::<f64>::zeros(M, nx);
        hx.view_mut((0, 0), (M, 15)).copy_from(h);
        if let (Some(ha), 16) = (ha, nx) {
            hx.view_mut((0, 15), (M, 1)).copy_from(ha);
        }
        let (mut pht_x, mut pht_c) = (
            &pxx * hx.transpose(),
            self.map_err.pxc.tr_mul(&hx.transpose()),
        );
        let mut hc_pht_c = DMatrix::<f64>::zeros(M, M);
        if let Some((slot, hc)) = hc {
            let hc = DMatrix::from_column_slice(M, 3, hc.as_slice());
            pht_x += self.map_err.pxc.columns(3 * slot, 3) * hc.transpose();
            pht_c += self.map_err.pcc.columns(3 * slot, 3) * hc.transpose();
            hc_pht_c = &hc * pht_c.rows(3 * slot, 3);
        }
        let s = &hx * &pht_x + hc_pht_c + DMatrix::from_column_slice(M, M, r.as_slice());
        let s = (&s + s.transpose()) * 0.5;
        let k = &pht_x * s.clone().cholesky().ok_or(FilterError::Singular)?.inverse();
        joseph_low_rank(&mut pxx, &k, &pht_x, &s);
        let dx: DVector<f64> = &k * DVector::from_column_slice(resid.as_slice());
        if !(dx.iter().all(|v| v.is_finite()) && pxx.iter().all(|v| v.is_finite())) {
            return Err(FilterError::NonFinite);
        }
        if !self.map_err.is_empty() {
            self.map_err.pxc.gemm(-1.0, &k, &pht_c.transpose(), 1.0);
        }
        self.p.copy_from(&pxx.view((0, 0), (15, 15)));
        if let Some(w) = &mut self.wheel {
            w.p_xs.copy_from(&pxx.view((0, 15), (15, 1)));
            w.p_ss = pxx[(15, 15)];
            w.s_hat += dx[15];
        }
        self.inject(&Vec15::from_column_slice(&dx.as_slice()[..15]));
        Ok(())
    }

    /// `P` of the INS states and the scale state (when carried).
    fn nav_covariance(&self) -> DMatrix<f64> {
        let nx = 15 + self.wheel.is_some() as usize;
        let mut pxx = DMatrix::<f64>::zeros(nx, nx);
        pxx.view_mut((0, 0), (15, 15)).copy_from(&self.p);
        if let Some(w) = &self.wheel {
            pxx.view_mut((0, 15), (15, 1)).copy_from(&w.p_xs);
            pxx.view_mut((15, 0), (1, 15))
                .copy_from(&w.p_xs.transpose());
            pxx[(15, 15)] = w.p_ss;
        }
        pxx
    }

    /// `P` of the INS states, the scale state and the map states as one matrix.
    fn augmented_covariance(&self) -> DMatrix<f64> {
        let (na, m3) = (self.wheel.is_some() as usize, 3 * self.map_err.len());
        let (nx, n) = (15 + na, 15 + na + m3);
        let mut p = DMatrix::<f64>::zeros(n, n);
        p.view_mut((0, 0), (15, 15)).copy_from(&self.p);
        if let Some(w) = &self.wheel {
            p.view_mut((0, 15), (15, 1)).copy_from(&w.p_xs);
            p.view_mut((15, 0), (1, 15)).copy_from(&w.p_xs.transpose());
            p[(15, 15)] = w.p_ss;
        }
        if m3 > 0 {
            p.view_mut((0, nx), (nx, m3)).copy_from(&self.map_err.pxc);
            p.view_mut((nx, 0), (m3, nx))
                .copy_from(&self.map_err.pxc.transpose());
            p.view_mut((nx, nx), (m3, m3)).copy_from(&self.map_err.pcc);
        }
        p
    }

    /// Split an updated augmented covariance and correction back into their owners.
    fn store_augmented(&mut self, p_new: &DMatrix<f64>, dx: &DVector<f64>) {
        let (na, m3) = (self.wheel.is_some() as usize, 3 * self.map_err.len());
        let nx = 15 + na;
        self.p.copy_from(&p_new.view((0, 0), (15, 15)));
        if let Some(w) = &mut self.wheel {
            w.p_xs.copy_from(&p_new.view((0, 15), (15, 1)));
            w.p_ss = p_new[(15, 15)];
            w.s_hat += dx[15];
        }
        if m3 > 0 {
            self.map_err.pxc.copy_from(&p_new.view((0, nx), (nx, m3)));
            self.map_err.pcc.copy_from(&p_new.view((nx, nx), (m3, m3)));
            for (i, sl) in self.map_err.slots.iter_mut().enumerate() {
                sl.e_hat += dx.fixed_rows::<3>(nx + 3 * i);
            }
        }
        let dx15 = Vec15::from_column_slice(&dx.as_slice()[..15]);
        self.inject(&dx15);
    }

    /// Loosely coupled GNSS position update; the fix must be at the filter time.
    pub fn update_gnss(&mut self, fix: &GnssFix) -> Result<f64, FilterError> {
        if fix.t_ns != self.x.t_ns {
            return Err(FilterError::TimeMismatch {
                t: fix.t_ns,
                now: self.x.t_ns,
            });
        }
        if !(fix.p_g_ant.iter().all(|v| v.is_finite())
            && fix.sigma_h > 0.0
            && fix.sigma_v > 0.0
            && fix.sigma_h.is_finite()
            && fix.sigma_v.is_finite())
        {
            return Err(FilterError::NonFinite);
        }
        self.map_err.sync();
        let lever_g = self.x.q_g_i * self.cfg.gnss_lever_arm;
        let resid = fix.p_g_ant - (self.x.p_g_i + lever_g);
        let mut h = SMatrix::<f64, 3, 15>::zeros();
        h.fixed_view_mut::<3, 3>(0, idx::P)
            .copy_from(&Mat3::identity());
        h.fixed_view_mut::<3, 3>(0, idx::TH)
            .copy_from(&(-skew(&lever_g)));
        let r = Matrix3::from_diagonal(&Vec3::new(
            fix.sigma_h.powi(2),
            fix.sigma_h.powi(2),
            fix.sigma_v.powi(2),
        ));
        let s = self.innovation(&h, None, &r);
        let nis = (resid.transpose() * s.try_inverse().ok_or(FilterError::Singular)? * resid)[0];
        if nis > self.gnss_gate {
            return Err(FilterError::Outlier(nis));
        }
        self.update(&h, None, None, &resid, &r)?;
        Ok(nis)
    }

    /// 1σ of horizontal position (m), the larger axis.
    pub fn sigma_horizontal(&self) -> f64 {
        let ph = self.p.fixed_view::<2, 2>(0, 0).clone_owned();
        ph.symmetric_eigen().eigenvalues.max().max(0.0).sqrt()
    }

    /// The horizontal heading (unit, in G), `None` when the vehicle points (nearly) vertically.
    fn horizontal_heading(&self) -> Option<Vec3> {
        // the travel direction: the vehicle's heading (cars do not slip sideways; defined at rest)
        let fwd = self.x.q_g_i * Vec3::x();
        let v = Vec3::new(fwd.x, fwd.y, 0.0);
        (v.norm() >= 0.5).then(|| v.normalize())
    }

    /// Move the along-track direction to the heading once the heading has turned more than
    /// [`ALONG_REF_TURN_DEG`] from it; on a straight street it stays put (once per scan).
    fn hold_along_ref(&mut self) {
        let Some(vh) = self.horizontal_heading() else {
            return;
        };
        match self.along_ref {
            Some(r) if r.dot(&vh) > ALONG_REF_TURN_DEG.to_radians().cos() => {}
            _ => self.along_ref = Some(vh),
        }
    }

    /// Observability constraint for walls (nearly) parallel to the direction of travel.
    ///
    /// The position row of `H` is `−sgn(d) π̂ᵀ/√μ`. For a wall within a few degrees of the travel
    /// direction `v̂` (the heading), `π̂ · v̂` is dominated by map error and by the estimate of it, not by
    /// geometry: the façades of a street are parallel to it, and translation along the street is
    /// unobservable from them. The linearized model would still take `(π̂ · v̂)²/S` of
    /// along-track information from every line — with millimetre lines, enough to make a
    /// drifting along-track estimate look certain. Those walls get the along-travel component
    /// removed from their position row (the observability-constrained EKF idea, Huang et al.
    /// 2010); the real information given up is at most `sin(angle)` per metre. Walls at a real
    /// angle to the street (cross streets) keep theirs.
    ///
    /// The removed direction must be the same for every update on a street, as the OC-EKF's
    /// unobservable subspace is (a translation is its own propagation): `v̂` is held
    /// ([`Self::hold_along_ref`]), not the heading of the moment. Rows orthogonal to a heading
    /// that wanders by `Δψ` (a yaw correction when the car pulls away, a bump) triangulate the
    /// along-track position: the gain on it is `σ²_along·sin Δψ / S`, which with σ_along 3.4 m,
    /// Δψ 1 mrad and a 3 cm line is ≈ 17 — a few centimetres of façade map error became metres
    /// of along-track correction and σ_along collapsed (`urban-canyon` seed 27, 259.4–260 s:
    /// corrections of +1.2, −1.0, −1.5, +2.0, −1.3, +1.5 m, σ_N 3.47 → 2.84 m while the error
    /// grew 6.9 → 8.8 m; at 269 s a cross wall 18 m off was taken at 14.5 m error, σ 3.9 m).
    fn constrain_along_track(&self, h: &mut SMatrix<f64, 2, 15>, pl: &Plane) {
        let Some(vh) = self.along_ref.or_else(|| self.horizontal_heading()) else {
            return;
        };
        if pl.sigma_normal == 0.0 || self.cfg.along_track_constraint_deg <= 0.0 {
            return;
        }
        let row: Vec3 = h.fixed_view::<1, 3>(1, idx::P).transpose().into_owned();
        let n = row.norm();
        if n == 0.0 {
            return;
        }
        let along = row.dot(&vh) / n;
        if along.abs() < self.cfg.along_track_constraint_deg.to_radians().sin() {
            let fixed = row - vh * row.dot(&vh);
            h.fixed_view_mut::<1, 3>(1, idx::P)
                .copy_from(&fixed.transpose());
        }
    }

    /// How a line's end points, placed in G with the current estimate, fall on a plane's extent:
    /// `None` when off it (beyond the configured margin plus 3σ of position: `sigma_h` along
    /// the extent's first edge, the σ along its second edge — vertical for a wall — across it),
    /// else the fraction of the segment on the extent itself (no margin).
    fn extent_overlap(
        &self,
        line: &ExtractedLine,
        ext: &Extrinsics,
        plane: &Plane,
        sigma_h: f64,
    ) -> Option<f64> {
        let q_g_l = self.x.q_g_i * ext.q_i_l;
        let o = self.x.p_g_i + self.x.q_g_i * ext.p_i_l;
        let (lu, lv) = (plane.extent.u.norm(), plane.extent.v.norm());
        let pp = self.p.fixed_view::<3, 3>(idx::P, idx::P).clone_owned();
        let sigma_along = |e: &Vec3| (e.transpose() * pp * e)[0].max(0.0).sqrt() / e.norm();
        let mu = (self.cfg.extent_margin_m + 3.0 * sigma_h) / lu;
        let mv = (self.cfg.extent_margin_m + 3.0 * sigma_along(&plane.extent.v)) / lv;
        let mut s_range = (f64::INFINITY, f64::NEG_INFINITY);
        for e in &line.endpoints {
            let p = o + q_g_l * Vec3::new(e[0], e[1], 0.0);
            let (s, t) = plane.extent.coords(&p);
            if t < -mv || t > 1.0 + mv {
                return None;
            }
            s_range = (s_range.0.min(s), s_range.1.max(s));
        }
        if s_range.1 < -mu || s_range.0 > 1.0 + mu {
            return None;
        }
        let inside = (s_range.1.min(1.0) - s_range.0.max(0.0)).max(0.0);
        Some(if s_range.1 > s_range.0 {
            inside / (s_range.1 - s_range.0)
        } else {
            1.0
        })
    }

    /// LIDAR aiding with one scan's lines (Sec. V-B3, V-C, V-D); the lines must be at the filter time.
    ///
    /// Association gates on the innovation covariance `S = H P Hᵀ + P_χ` rather than on `P_χ`
    /// alone as the paper writes: the predicted line is uncertain through the state too, and after
    /// a GNSS outage `H P Hᵀ` dominates `P_χ` by orders of magnitude, so a `P_χ`-only gate would
    /// reject every correct association exactly when LIDAR aiding is needed.
    pub fn update_lidar(
        &mut self,
        lines: &[ExtractedLine],
        ext: &Extrinsics,
        planes: &[Plane],
        range_max: f64,
    ) -> Result<LidarReport, FilterError> {
        if let Some(l) = lines.iter().find(|l| l.t_ns != self.x.t_ns) {
            return Err(FilterError::TimeMismatch {
                t: l.t_ns,
                now: self.x.t_ns,
            });
        }
        self.map_err.sync();
        self.hold_along_ref();
        let preds = self.predict_in_view(planes, ext, range_max);
        let mut cands = self.gated_candidates(lines, planes, &preds, ext);
        let ambiguous = drop_ambiguous(
            &mut cands,
            &preds,
            self.cfg.ambiguity_margin,
            DISTINCT_RHO_M,
            DISTINCT_PHI_DEG.to_radians(),
        );
        let mut rep = LidarReport {
            ambiguous,
            lines: (0..lines.len()).map(LineReport::unassociated).collect(),
            predictions: preds
                .iter()
                .map(|(k, pr)| (planes[*k].id, pr.phi, pr.rho))
                .collect(),
            pose: Some(ScanPose {
                p_g_l: self.x.p_g_i + self.x.q_g_i * ext.p_i_l,
                q_g_l: self.x.q_g_i * ext.q_i_l,
                p_pos: self.p.fixed_view::<3, 3>(idx::P, idx::P).clone_owned(),
            }),
            ..LidarReport::default()
        };
        // sequential updates, each re-linearized at the current estimate
        for (li, pk) in pair_greedily(cands, lines.len(), preds.len()) {
            if let Some(r) = self.update_pair(li, &lines[li], &planes[preds[pk].0], ext)? {
                rep.lines[li] = r;
                rep.associated += 1;
            }
        }
        rep.gated_out = lines.len() - rep.associated;
        Ok(rep)
    }

    /// Eqn 21's line prediction of every plane near enough to be seen: (plane index, χ̂).
    fn predict_in_view(
        &self,
        planes: &[Plane],
        ext: &Extrinsics,
        range_max: f64,
    ) -> Vec<(usize, LinePrediction)> {
        let o = self.x.p_g_i + self.x.q_g_i * ext.p_i_l;
        let mut preds = Vec::new();
        for (k, pl) in planes.iter().enumerate() {
            if (pl.extent.center() - o).norm() > range_max + pl.extent.radius() {
                continue;
            }
            let pe = self.map_err.effective(pl);
            if let Some(pr) = predict(&pe.normal, pe.d, &self.x.p_g_i, &self.x.q_g_i, ext) {
                if pr.rho < range_max {
                    preds.push((k, pr));
                }
            }
        }
        preds
    }

    /// Line–plane pairs inside the χ² gate on `S` and on the plane's extent: (line, prediction
    /// index, d²), with a large penalty where the segment lies mostly off the plane's extent.
    fn gated_candidates(
        &self,
        lines: &[ExtractedLine],
        planes: &[Plane],
        preds: &[(usize, LinePrediction)],
        ext: &Extrinsics,
    ) -> Vec<(usize, usize, f64)> {
        let sigma_h = self.sigma_horizontal();
        let mut cands = Vec::new();
        for (pk, (k, pr)) in preds.iter().enumerate() {
            let pl = &planes[*k];
            let (mut h, hc) = jacobians(
                &self.map_err.effective(pl),
                &pl.error_frame(),
                pr,
                &self.x.p_g_i,
                &self.x.q_g_i,
                ext,
            );
            self.constrain_along_track(&mut h, pl);
            let slot = self.map_err.find(pl.id);
            let prior = Matrix3::from_diagonal(&MapErrors::prior(pl));
            for (li, l) in lines.iter().enumerate() {
                let resid = Vector2::new(wrap_angle(l.phi - pr.phi), l.rho - pr.rho);
                let mut s = self.innovation(&h, slot.map(|s| (Some(s), &hc)), &l.cov);
                if slot.is_none() && self.cfg.map_error_states {
                    s += hc * prior * hc.transpose();
                }
                let Some(si) = s.try_inverse() else { continue };
                let d2 = (resid.transpose() * si * resid)[0];
                if d2 < self.lidar_gate {
                    if let Some(overlap) = self.extent_overlap(l, ext, pl, sigma_h) {
                        // collinear façades share (φ, ρ): prefer the one the segment lies on
                        cands.push((li, pk, d2 + if overlap >= 0.5 { 0.0 } else { 1e6 }));
                    }
                }
            }
        }
        cands
    }

    /// The EKF update (eqns 38–61) with one associated line, re-predicted at the current
    /// estimate; `None` when the plane is no longer predictable there.
    fn update_pair(
        &mut self,
        li: usize,
        l: &ExtractedLine,
        pl: &Plane,
        ext: &Extrinsics,
    ) -> Result<Option<LineReport>, FilterError> {
        let slot = if self.cfg.map_error_states {
            self.map_err.slot_for(pl, self.x.t_ns)
        } else {
            None
        };
        let pe = self.map_err.effective(pl);
        let Some(m0) = self.line_model(l, &pe, pl, &self.x, ext) else {
            return Ok(None);
        };
        let (pr, resid) = (m0.pred, m0.resid);
        let s = self.innovation(&m0.h, slot.map(|s| (Some(s), &m0.hc)), &l.cov);
        let nis = (resid.transpose() * s.try_inverse().ok_or(FilterError::Singular)? * resid)[0];
        let r_inv = l.cov.try_inverse().ok_or(FilterError::Singular)?;
        let (m, about_prior) = relinearize(
            &self.x,
            m0,
            &self.p,
            &r_inv,
            |x| self.line_model(l, &pe, pl, x, ext),
            |m| self.nav_gain(m, slot, &l.cov),
        );
        let sigma_n_before = self.p[(0, 0)].sqrt();
        self.update(&m.h, None, slot.map(|s| (s, &m.hc)), &about_prior, &l.cov)?;
        if tracing::enabled!(tracing::Level::TRACE) {
            self.trace_update(pl, slot.is_some(), &resid, sigma_n_before);
        }
        Ok(Some(LineReport {
            line: li,
            plane_id: Some(pl.id),
            predicted: Some([pr.phi, pr.rho]),
            residual: Some([resid.x, resid.y]),
            s: Some([s[(0, 0)], s[(0, 1)], s[(1, 0)], s[(1, 1)]]),
            nis: Some(nis),
        }))
    }

    /// Eqn 21, its Jacobians and the residual of line `l` on plane `pl` (its map-corrected
    /// `pe`) at state `x`: one linearization of the iterated update.
    fn line_model(
        &self,
        l: &ExtractedLine,
        pe: &Plane,
        pl: &Plane,
        x: &NavState,
        ext: &Extrinsics,
    ) -> Option<LineModel> {
        let pred = predict(&pe.normal, pe.d, &x.p_g_i, &x.q_g_i, ext)?;
        let (mut h, hc) = jacobians(pe, &pl.error_frame(), &pred, &x.p_g_i, &x.q_g_i, ext);
        self.constrain_along_track(&mut h, pl);
        let resid = Vector2::new(wrap_angle(l.phi - pred.phi), l.rho - pred.rho);
        Some(LineModel { pred, h, hc, resid })
    }

    /// The navigation rows of `K = P Hᵀ S⁻¹` for a line's linearization, with the plane's map
    /// states when it has a slot (the prior `P`: the iterated update's gain).
    fn nav_gain(
        &self,
        m: &LineModel,
        slot: Option<usize>,
        r: &Matrix2<f64>,
    ) -> Option<SMatrix<f64, 15, 2>> {
        let s = self.innovation(&m.h, slot.map(|s| (Some(s), &m.hc)), r);
        let mut pht = self.p * m.h.transpose();
        if let Some(slot) = slot {
            pht += self.map_err.pxc.fixed_view::<15, 3>(0, 3 * slot) * m.hc.transpose();
        }
        Some(pht * s.try_inverse()?)
    }

    /// One TRACE line per LIDAR update: the plane, residual, its map error and σ_N's change.
    fn trace_update(&self, pl: &Plane, has_slot: bool, resid: &Vector2<f64>, sigma_n_before: f64) {
        let (e, se) = match self.map_err.find(pl.id).filter(|_| has_slot) {
            Some(i) => (
                self.map_err.slots[i].e_hat,
                Vec3::new(
                    self.map_err.pcc[(3 * i, 3 * i)].sqrt(),
                    self.map_err.pcc[(3 * i + 1, 3 * i + 1)].sqrt(),
                    self.map_err.pcc[(3 * i + 2, 3 * i + 2)].sqrt(),
                ),
            ),
            None => (Vec3::zeros(), Vec3::zeros()),
        };
        tracing::trace!(t = self.x.t_ns, plane = pl.id, resid = ?resid, e = ?e, sigma_e = ?se,
            "σn {sigma_n_before:.3} -> {:.3}", self.p[(0, 0)].sqrt());
    }
}

/// One line's linearization at one state (eqn 21 and its Jacobians, eqns 46–57).
struct LineModel {
    pred: LinePrediction,
    h: SMatrix<f64, 2, 15>,
    hc: SMatrix<f64, 2, 3>,
    resid: Vector2<f64>,
}

impl Linearization for LineModel {
    fn residual(&self) -> Vector2<f64> {
        self.resid
    }
    fn h(&self) -> &SMatrix<f64, 2, 15> {
        &self.h
    }
}

/// The columns of the augmented state a measurement reads (INS, scale, one plane's map states)
/// with `H`'s entries there: `P Hᵀ` and `H P Hᵀ` from those columns alone, `O(n·q·M)` instead
/// of `O(n²·M)` for a dense `H` over every map state.
#[derive(Default)]
struct MeasuredColumns {
    cols: Vec<usize>,
    /// `H`'s column for each of `cols`, as `M` entries each.
    h: Vec<f64>,
}

impl MeasuredColumns {
    fn push_block<const M: usize, S>(
        &mut self,
        first: usize,
        block: nalgebra::Matrix<f64, nalgebra::Const<M>, nalgebra::Dyn, S>,
    ) where
        S: nalgebra::storage::Storage<f64, nalgebra::Const<M>, nalgebra::Dyn>,
    {
        for (c, col) in block.column_iter().enumerate() {
            self.cols.push(first + c);
            self.h.extend(col.iter());
        }
    }

    fn h_col<const M: usize>(&self, c: usize) -> &[f64] {
        &self.h[c * M..(c + 1) * M]
    }

    /// `P Hᵀ` (n × M).
    fn p_ht<const M: usize>(&self, p: &DMatrix<f64>) -> DMatrix<f64> {
        let mut pht = DMatrix::<f64>::zeros(p.nrows(), M);
        for (c, &col) in self.cols.iter().enumerate() {
            for (j, &h_jc) in self.h_col::<M>(c).iter().enumerate() {
                if h_jc != 0.0 {
                    pht.column_mut(j).axpy(h_jc, &p.column(col), 1.0);
                }
            }
        }
        pht
    }

    /// `H (P Hᵀ)` (M × M).
    fn h_p_ht<const M: usize>(&self, pht: &DMatrix<f64>) -> DMatrix<f64> {
        let mut s = DMatrix::<f64>::zeros(M, M);
        for (c, &col) in self.cols.iter().enumerate() {
            for (j, &h_jc) in self.h_col::<M>(c).iter().enumerate() {
                for i in 0..M {
                    s[(j, i)] += h_jc * pht[(col, i)];
                }
            }
        }
        s
    }
}

/// Joseph form through `P Hᵀ` and `S = H P Hᵀ + R`, exact for any gain (the Schmidt rows
/// too): `(I − KH) P (I − KH)ᵀ + K R Kᵀ = P − K (PHᵀ)ᵀ + (K S − PHᵀ) Kᵀ`, 2·M rank-one
/// corrections to the lower triangle (their sum is symmetric), mirrored to the upper.
fn joseph_low_rank(p: &mut DMatrix<f64>, k: &DMatrix<f64>, pht: &DMatrix<f64>, s: &DMatrix<f64>) {
    let g = k * s - pht;
    for j in 0..k.ncols() {
        p.syger(-1.0, &k.column(j), &pht.column(j), 1.0);
        p.syger(1.0, &g.column(j), &k.column(j), 1.0);
    }
    p.fill_upper_triangle_with_lower_triangle();
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pred(phi: f64, rho: f64) -> LinePrediction {
        LinePrediction {
            phi,
            rho,
            d_l: rho,
            a_l: Vec3::x(),
        }
    }

    /// A filter with three planes' map states and a random positive-definite augmented
    /// covariance (n = 24).
    fn filter_with_map_states(consider_only: bool, seed: u64) -> Filter {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let x0 = NavState {
            t_ns: 0,
            p_g_i: Vec3::zeros(),
            v_g_i: Vec3::zeros(),
            q_g_i: crate::conventions::Quat::identity(),
            b_a: Vec3::zeros(),
            b_g: Vec3::zeros(),
        };
        let cfg = FilterConfig {
            map_error_consider_only: consider_only,
            ..FilterConfig::default()
        };
        let mut f = Filter::new(x0, Mat15::identity(), cfg);
        for id in 1..=3 {
            let wall = Plane {
                sigma_d: 0.05,
                sigma_normal: 0.005,
                ..Plane::vertical_wall(
                    id,
                    [0.0, 10.0 * id as f64],
                    [5.0, 10.0 * id as f64],
                    -1.0,
                    0.0,
                )
            };
            f.map_err.slot_for(&wall, 0).expect("a slot");
        }
        let l = DMatrix::<f64>::from_fn(24, 24, |_, _| rng.random_range(-1.0..1.0));
        let p = &l * l.transpose() + DMatrix::<f64>::identity(24, 24) * 0.1;
        f.p.copy_from(&p.view((0, 0), (15, 15)));
        f.map_err.pxc.copy_from(&p.view((0, 15), (15, 9)));
        f.map_err.pcc.copy_from(&p.view((15, 15), (9, 9)));
        f
    }

    /// Both update paths (Schmidt when the map states are considered, the general one when
    /// they are estimated) equal the dense Joseph form `(I − KH) P (I − KH)ᵀ + K R Kᵀ` on the
    /// whole augmented covariance, with the map rows of `K` zeroed for Schmidt.
    #[test]
    fn updates_equal_the_dense_joseph_form() {
        for consider_only in [true, false] {
            let mut f = filter_with_map_states(consider_only, 7);
            let p = f.augmented_covariance();
            let h = SMatrix::<f64, 2, 15>::from_fn(|r, c| ((r * 15 + c) as f64 * 0.37).sin());
            let hc = SMatrix::<f64, 2, 3>::new(0.3, -1.0, 0.2, 0.7, 0.1, -0.4);
            let r = SMatrix::<f64, 2, 2>::new(0.02, 0.001, 0.001, 0.03);
            let mut hd = DMatrix::<f64>::zeros(2, 24);
            hd.view_mut((0, 0), (2, 15)).copy_from(&h);
            hd.view_mut((0, 15 + 3), (2, 3)).copy_from(&hc);
            let rd = DMatrix::from_column_slice(2, 2, r.as_slice());
            let s = &hd * &p * hd.transpose() + &rd;
            let mut k = &p * hd.transpose() * s.try_inverse().unwrap();
            if consider_only {
                k.rows_mut(15, 9).fill(0.0);
            }
            let a = DMatrix::<f64>::identity(24, 24) - &k * &hd;
            let want = &a * &p * a.transpose() + &k * &rd * k.transpose();
            let resid = SMatrix::<f64, 2, 1>::new(0.01, -0.02);
            f.update(&h, None, Some((1, &hc)), &resid, &r).unwrap();
            let got = f.augmented_covariance();
            let err = (&got - &want).abs().max();
            assert!(
                err < 1e-12 * want.abs().max(),
                "consider_only {consider_only}: {err:e}"
            );
            if consider_only {
                assert_eq!(got.view((15, 15), (9, 9)), p.view((15, 15), (9, 9)));
            }
        }
    }

    /// Scans of a façade along a straight street while the estimated heading wanders by ±0.2°
    /// (yaw corrections, well inside [`ALONG_REF_TURN_DEG`]) leave the along-track σ alone: the
    /// constraint removes one held direction. Removing the heading of the moment instead (the
    /// old behaviour, `along_ref` cleared before each scan) triangulates along-track position
    /// from the wander and collapses σ_N from 5 m to under 0.5 m.
    #[test]
    fn a_wandering_heading_does_not_make_parallel_walls_inform_along_track() {
        let run = |hold: bool| {
            let x0 = NavState {
                t_ns: 0,
                p_g_i: Vec3::zeros(),
                v_g_i: Vec3::new(10.0, 0.0, 0.0),
                q_g_i: crate::conventions::Quat::identity(),
                b_a: Vec3::zeros(),
                b_g: Vec3::zeros(),
            };
            let mut p0 = Vec15::repeat(1e-8);
            p0.fixed_rows_mut::<3>(idx::P)
                .copy_from(&Vec3::new(25.0, 4e-4, 1e-2));
            p0.fixed_rows_mut::<3>(idx::V).fill(1e-2);
            let cfg = FilterConfig {
                map_error_states: false,
                ..FilterConfig::default()
            };
            let mut f = Filter::new(x0, Mat15::from_diagonal(&p0), cfg);
            // a façade 5 m to the right, mapped 0.2° off the street (its map error)
            let wall = Plane {
                sigma_d: 0.03,
                sigma_normal: 0.2f64.to_radians(),
                ..Plane::vertical_wall(1, [-100.0, 5.0], [100.0, 5.7], -10.0, 2.0)
            };
            let ext = Extrinsics {
                q_i_l: crate::conventions::Quat::from_matrix(&Matrix3::new(
                    0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0,
                )),
                p_i_l: Vec3::new(0.0, 0.8, -0.5),
            };
            for k in 0..40 {
                // the along-track σ built up heading north; then the estimate's yaw wanders
                let yaw: f64 = [0.0, 0.2, -0.2][k % 3];
                f.x.q_g_i = crate::conventions::from_yaw_pitch_roll(yaw.to_radians(), 0.0, 0.0);
                if !hold {
                    f.along_ref = None;
                }
                f.hold_along_ref();
                let pr = predict(&wall.normal, wall.d, &f.x.p_g_i, &f.x.q_g_i, &ext).unwrap();
                let line = ExtractedLine {
                    t_ns: 0,
                    phi: pr.phi,
                    rho: pr.rho,
                    cov: nalgebra::Matrix2::new(1e-8, 0.0, 0.0, 4e-6),
                    n_points: 100,
                    endpoints: [[pr.rho, -5.0], [pr.rho, 5.0]],
                    rms_m: 0.02,
                    chi2_per_dof: 1.0,
                    iterations: 1,
                };
                f.update_pair(0, &line, &wall, &ext)
                    .unwrap()
                    .expect("an update");
            }
            (f.p[(0, 0)].sqrt(), f.p[(1, 1)].sqrt())
        };
        let (sigma_n, sigma_e) = run(true);
        assert!(
            sigma_n > 4.9,
            "σ_N {sigma_n} m: parallel walls informed along-track"
        );
        assert!(
            sigma_e < 0.005,
            "σ_E {sigma_e} m: the wall still fixes lateral"
        );
        let (sigma_n_old, _) = run(false);
        assert!(
            sigma_n_old < 0.5,
            "the heading of the moment: σ_N {sigma_n_old} m"
        );
    }

    /// Two distinct walls explaining a line about equally drop it; the same line predicted by
    /// collinear façades, or a rival far behind in d², do not.
    #[test]
    fn a_line_two_distinct_walls_explain_equally_is_dropped() {
        let preds = vec![
            (0, pred(0.0, 10.0)),
            (1, pred(0.0, 19.0)),
            (2, pred(0.0, 10.1)),
            (3, pred(0.3, 10.0)),
        ];
        let drop = |c: &[(usize, usize, f64)]| {
            let mut c = c.to_vec();
            let n = drop_ambiguous(&mut c, &preds, 9.0, 0.5, 2f64.to_radians());
            (n, c.len())
        };
        // line 0: walls 0 and 1 (9 m apart) within 2 of d²: ambiguous; line 1 keeps its one
        assert_eq!(drop(&[(0, 0, 1.0), (0, 1, 3.0), (1, 1, 0.5)]), (1, 1));
        // collinear façades (10 cm apart) are the same line, not rivals
        assert_eq!(drop(&[(0, 0, 1.0), (0, 2, 1.5)]), (0, 2));
        // a rival 9 or more behind in d² is a likelihood ratio of 90 or more: kept
        assert_eq!(drop(&[(0, 0, 1.0), (0, 1, 10.0)]), (0, 2));
        // a wall at another angle is distinct even at the same range
        assert_eq!(drop(&[(0, 0, 1.0), (0, 3, 2.0)]), (1, 0));
    }
}
