//! A map checked against scans it was not built from. Each scan line is paired with the mapped
//! plane whose eqn-21 prediction it matches (a geometric gate, far wider than the σ, so the
//! pairing does not select small residuals), and its residual `r = χ − χ̂` is scaled by the σ
//! it should have: `S = P_χ + H_c Σ_c H_cᵀ + H Σ_pose Hᵀ` (the line's, the plane's and the
//! reference pose's). A map whose σ tells the truth gives `√(rᵀ S⁻¹ r)` distributed as a χ with
//! 2 dof: median 1.18, 95% below 2.45.

use super::build::SurveyScan;
use super::plane::{ErrorFrame, Plane};
use crate::conventions::{idx, wrap_angle, Vec3};
use crate::fusion::plane_line::{jacobians, predict, LinePrediction};
use crate::ins::error_model::Mat15;
use crate::lidar::ExtractedLine;
use nalgebra::{Matrix2, SMatrix, Vector2};
use serde::{Deserialize, Serialize};

/// The pairing gate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CheckParams {
    pub gate_phi_rad: f64,
    pub gate_rho_m: f64,
    /// How far past the plane's extent a line may reach and still be paired (m).
    pub extent_margin_m: f64,
}

impl Default for CheckParams {
    fn default() -> Self {
        CheckParams {
            gate_phi_rad: 5f64.to_radians(),
            gate_rho_m: 0.3,
            extent_margin_m: 1.0,
        }
    }
}

/// What the held-out scans say of the map.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct CheckReport {
    pub scans: usize,
    pub lines: usize,
    /// Lines paired with a mapped plane.
    pub paired: usize,
    /// Median of `√(rᵀ S⁻¹ r)` over the paired lines (1.18 when the σ are right).
    pub median_normalized: f64,
    /// Fraction of paired lines with `rᵀ S⁻¹ r` inside the 95% χ²₂ bound (0.95 when right).
    pub within_95: f64,
    /// Median of `|r_ρ| / √S_ρρ` (0.67 when right).
    pub median_rho_sigmas: f64,
}

/// Pairs held-out lines with a map's planes and collects their normalized residuals.
#[derive(Debug, Clone)]
pub struct MapChecker {
    planes: Vec<(Plane, ErrorFrame)>,
    params: CheckParams,
    scans: usize,
    lines: usize,
    d2: Vec<f64>,
    rho_sigmas: Vec<f64>,
}

/// A line's prediction from one plane, and the residual's covariance.
struct Pairing {
    r: Vector2<f64>,
    s: Matrix2<f64>,
}

impl MapChecker {
    pub fn new(planes: &[Plane], params: CheckParams) -> MapChecker {
        MapChecker {
            planes: planes.iter().map(|p| (*p, p.error_frame())).collect(),
            params,
            scans: 0,
            lines: 0,
            d2: Vec::new(),
            rho_sigmas: Vec::new(),
        }
    }

    /// Pair each line of one scan with the plane it matches best (smallest `rᵀ S⁻¹ r` inside
    /// the gate) and keep its residual.
    pub fn add_scan(&mut self, scan: &SurveyScan) {
        self.scans += 1;
        for line in scan.lines {
            self.lines += 1;
            let best = self
                .planes
                .iter()
                .filter_map(|(p, f)| self.pair(line, scan, p, f))
                .map(|pr| (mahalanobis_sq(&pr), pr))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            if let Some((d2, pr)) = best {
                self.d2.push(d2);
                self.rho_sigmas.push(pr.r.y.abs() / pr.s[(1, 1)].sqrt());
            }
        }
    }

    /// The line against one plane: `None` outside the gate or the plane's extent.
    fn pair(
        &self,
        line: &ExtractedLine,
        scan: &SurveyScan,
        plane: &Plane,
        frame: &ErrorFrame,
    ) -> Option<Pairing> {
        let (p, q, ext) = (&scan.pose.p_g_i, &scan.pose.q_g_i, &scan.extrinsics);
        let pred = predict(&plane.normal, plane.d, p, q, ext)?;
        let r = Vector2::new(wrap_angle(line.phi - pred.phi), line.rho - pred.rho);
        let gated = r.x.abs() <= self.params.gate_phi_rad && r.y.abs() <= self.params.gate_rho_m;
        if !gated || !self.within_extent(line, scan, plane) {
            return None;
        }
        Some(Pairing {
            r,
            s: line.cov + predicted_cov(plane, frame, &pred, scan),
        })
    }

    /// Whether the line, lifted into G, overlaps the plane's extent (with the margin).
    fn within_extent(&self, line: &ExtractedLine, scan: &SurveyScan, plane: &Plane) -> bool {
        let to_g = |e: [f64; 2]| {
            let p_l = Vec3::new(e[0], e[1], 0.0);
            scan.pose.p_g_i + scan.pose.q_g_i * scan.extrinsics.point_in_i(&p_l)
        };
        let ext = &plane.extent;
        let (s0, t0) = ext.coords(&to_g(line.endpoints[0]));
        let (s1, t1) = ext.coords(&to_g(line.endpoints[1]));
        let mu = self.params.extent_margin_m / ext.u.norm().max(1e-9);
        let mv = self.params.extent_margin_m / ext.v.norm().max(1e-9);
        let overlaps = s0.min(s1) <= 1.0 + mu && s0.max(s1) >= -mu;
        let tm = 0.5 * (t0 + t1);
        overlaps && tm >= -mv && tm <= 1.0 + mv
    }

    pub fn report(&self) -> CheckReport {
        let chi2_95 = crate::stats::chi2_quantile(2.0, 0.95);
        let mut root: Vec<f64> = self.d2.iter().map(|d| d.sqrt()).collect();
        root.sort_by(f64::total_cmp);
        let mut rho = self.rho_sigmas.clone();
        rho.sort_by(f64::total_cmp);
        let n = self.d2.len();
        CheckReport {
            scans: self.scans,
            lines: self.lines,
            paired: n,
            median_normalized: median(&root),
            within_95: self.d2.iter().filter(|d| **d <= chi2_95).count() as f64 / n.max(1) as f64,
            median_rho_sigmas: median(&rho),
        }
    }
}

fn median(sorted: &[f64]) -> f64 {
    if sorted.is_empty() {
        f64::NAN
    } else {
        crate::stats::percentile(sorted, 0.5)
    }
}

fn mahalanobis_sq(p: &Pairing) -> f64 {
    p.s.try_inverse()
        .map_or(f64::INFINITY, |si| (p.r.transpose() * si * p.r)[0])
}

/// `H_c Σ_c H_cᵀ + H Σ_pose Hᵀ`: the plane's 1σ and the reference pose's, through eqn 21.
fn predicted_cov(
    plane: &Plane,
    frame: &ErrorFrame,
    pred: &LinePrediction,
    scan: &SurveyScan,
) -> Matrix2<f64> {
    let pose = &scan.pose;
    let (h, hc) = jacobians(
        plane,
        frame,
        pred,
        &pose.p_g_i,
        &pose.q_g_i,
        &scan.extrinsics,
    );
    let sc = SMatrix::<f64, 3, 3>::from_diagonal(&plane.error_variances().into());
    let mut sp = Mat15::zeros();
    for k in 0..3 {
        sp[(idx::P + k, idx::P + k)] = pose.sigma_p_m[k].powi(2);
        sp[(idx::TH + k, idx::TH + k)] = pose.sigma_theta_rad[k].powi(2);
    }
    hc * sc * hc.transpose() + h * sp * h.transpose()
}
