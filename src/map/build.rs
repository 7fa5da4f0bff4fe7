//! The map builder: a survey's scan lines (the extractor's χ with P_χ, Sec. V-B) lifted into G
//! with a reference pose and its 1σ, clustered into surfaces across scans and passes, and each
//! cluster fitted as a vertical plane `(π, d)` with an honest 1σ.
//!
//! Model. A line of a scan meets a vertical façade in a segment whose ground trace lies on the
//! façade's trace `n(α)·x = c` (north, east) whatever the scan plane's tilt, so each line
//! measures the trace. A cluster keeps a reference (normal `n₀`, point `P₀`) and each line's
//! measurement `z = (δα, o)` (azimuth from `n₀`, offset of the line at `P₀`), with its
//! covariance by central differences through the lifting: `J_χ P_χ J_χᵀ` (independent from
//! scan to scan) and `J_pose Σ_pose J_poseᵀ` (the reference pose's error: treated as common to
//! every line of one pass, since a post-processed trajectory errs slowly — averaging it over the
//! scans of one pass would make the map overconfident). Per pass the lines are averaged by
//! information; the passes (independent pose errors) are then combined by information. When the
//! reference's error correlation time is stated (`BuildParams::pose_error_tau_s`) the pose
//! error is propagated through each pass's mean exactly; without it a conservative bound is used.
//!
//! Surfaces: a line joins the accepting cluster it lies closest to; at the end clusters are cut
//! at alleys (support weak against the façade edges on both sides; the few lines the extractor
//! bridged across go to neither side) and pieces that are one surface are merged, so a façade
//! is one plane and two façades in line across an alley are two. A refined map's planes are
//! clusters with their 1σ as prior information and their span as support; they keep their ids.
//!
//! Transients: a cluster becomes a plane only if it holds ≥ `min_lines` lines (or
//! `min_lines_per_pass` in each of two passes: a surface there every time) over ≥
//! `min_length_m` (trees' arcs, people, a car's short sides fail), its lines agree with its fit
//! (χ² per dof ≤ `max_chi2_per_dof`: a curved surface fails), and — when another pass drove
//! within range of it — it was seen by at least two passes (a car parked during one pass only).

use crate::conventions::{exp_so3, Quat, Vec3};
use crate::fusion::plane_line::Extrinsics;
use crate::lidar::ExtractedLine;
use crate::map::road::{RoadBuilder, RoadParams, RoadSummary};
use crate::map::Plane;
use nalgebra::{Matrix2, SMatrix, Vector2};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A reference pose of I in G with its 1σ (per axis: position m, attitude rad about G's axes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferencePose {
    pub p_g_i: Vec3,
    pub q_g_i: Quat,
    pub sigma_p_m: Vec3,
    pub sigma_theta_rad: Vec3,
}

/// One scan's lines with the pose it was taken at.
#[derive(Debug, Clone, Copy)]
pub struct SurveyScan<'a> {
    /// Survey pass (drive) the scan belongs to.
    pub pass: u32,
    pub pose: ReferencePose,
    pub extrinsics: Extrinsics,
    /// Range of the scanner (m): which passes could have seen a surface.
    pub range_max_m: f64,
    pub lines: &'a [ExtractedLine],
}

/// Clustering and acceptance rules.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BuildParams {
    /// A line joins a cluster within this azimuth (rad) …
    pub gate_azimuth_rad: f64,
    /// … whose end points lie within this distance of the cluster's trace (m) …
    pub gate_offset_m: f64,
    /// … and whose extent it overlaps or approaches within this gap (m).
    pub gate_gap_m: f64,
    pub min_lines: usize,
    /// … or, seen by at least two passes, at least this many lines in each of two of them.
    #[serde(default = "default_min_lines_per_pass")]
    pub min_lines_per_pass: usize,
    pub min_length_m: f64,
    pub max_chi2_per_dof: f64,
    /// Vertical margin added above and below the observed band (m).
    pub extent_pad_m: f64,
    pub first_id: u32,
    /// Correlation time (s) of the reference trajectory's error, if its provider states one
    /// (first-order Gauss–Markov: `ρ(Δt) = exp(−|Δt|/τ)`). With it a pass's pose error is
    /// propagated exactly through the fit, lines near in time sharing their error and lines far
    /// apart not; without it (None) each line's pose covariance is averaged over the pass, a
    /// bound that assumes neither cancellation nor averaging (conservative: NEES below 2).
    #[serde(default)]
    pub pose_error_tau_s: Option<f64>,
    /// A line whose points lie farther apart than this on average (m) is not used: it grazes
    /// the surface or bridges a gap (the extractor joins a façade's pieces across an alley or
    /// an occlusion, which navigation wants and a map does not: on `urban-canyon`'s whole
    /// route such lines made one plane of three façades 0.2–0.3 m apart in depth across two
    /// 9 m alleys, 0.32 m off at σ_d 12 mm).
    #[serde(default = "default_max_point_spacing_m")]
    pub max_point_spacing_m: f64,
    /// Road surfaces from a down-looking scanner ([`crate::map::road`]).
    #[serde(default)]
    pub road: RoadParams,
}

/// 1.5 m: on `urban-canyon`'s whole route, 3 passes, 146 of 36 962 lines, and the survey's NEES
/// 5.11 → 2.19; 1.0 m also dropped a façade seen only at grazing incidence, 2.0 m left NEES 2.47.
fn default_max_point_spacing_m() -> f64 {
    1.5
}

/// 2: on `urban-canyon`'s whole route the cross wall at a street's end, seen from the corner
/// in two scans per pass (5 Hz), is the one that fixes the along-track error before the turn;
/// each of 3 passes gave it 2 lines (6 of `min_lines` 8), consistent (χ²/dof 0.64).
fn default_min_lines_per_pass() -> usize {
    2
}

/// The mean distance between a line's consecutive points (m).
fn point_spacing(line: &ExtractedLine) -> f64 {
    let [a, b] = line.endpoints;
    let length = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
    length / (line.n_points.max(2) - 1) as f64
}

impl Default for BuildParams {
    fn default() -> Self {
        BuildParams {
            gate_azimuth_rad: 3f64.to_radians(),
            gate_offset_m: 0.3,
            gate_gap_m: 1.5,
            min_lines: 8,
            min_lines_per_pass: default_min_lines_per_pass(),
            min_length_m: 5.0,
            max_chi2_per_dof: 6.0,
            extent_pad_m: 0.5,
            first_id: 1,
            pose_error_tau_s: None,
            max_point_spacing_m: default_max_point_spacing_m(),
            road: RoadParams::default(),
        }
    }
}

/// Why a cluster did not become a plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClusterRejection {
    FewLines,
    Short,
    Inconsistent,
    OnePassOfSeveral,
}

/// What a build did, counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BuildSummary {
    pub scans: usize,
    pub lines: usize,
    /// Lines not used: their points too far apart (`max_point_spacing_m`).
    #[serde(default)]
    pub sparse_lines: usize,
    pub clusters: usize,
    pub planes: usize,
    pub facade_length_m: f64,
    pub rejected: BTreeMap<ClusterRejection, usize>,
    /// Road surfaces (their planes are in `planes`).
    #[serde(default)]
    pub road: RoadSummary,
}

pub(crate) type Mat2 = Matrix2<f64>;
pub(crate) type Vec2 = Vector2<f64>;

fn normal_of(alpha: f64) -> Vec2 {
    Vec2::new(alpha.cos(), alpha.sin())
}

/// The trace direction of the normal `α` (the `s` axis of a cluster's spans).
fn tangent(alpha: f64) -> Vec2 {
    Vec2::new(-alpha.sin(), alpha.cos())
}

pub(crate) type Mat26 = SMatrix<f64, 2, 6>;
type Mat6 = SMatrix<f64, 6, 6>;

/// One pass's information about a cluster: measurement information `Λ = Σ W_k`, `η = Σ W_k z_k`,
/// and the sum of its lines' pose covariances. The pass mean's pose covariance is taken as the
/// mean of the lines' (`J_k Σ_pose J_kᵀ`): a pose error common to the pass would partly cancel
/// in the fit (`Λ⁻¹ (Σ W_k J_k) Σ_pose (…)ᵀ Λ⁻¹`, measured NEES 7–25: a reference error that
/// drifts during a façade's passage does not cancel), the mean of the lines' is conservative
/// (measured NEES ≈ 0.8–1.0 of 2).
#[derive(Debug, Clone, Default)]
struct PassInfo {
    info: Mat2,
    eta: Vec2,
    pose_cov_sum: Mat2,
    lines: usize,
}

/// An existing map's plane as evidence: its estimate and covariance in the cluster's local
/// parameters, and the span along the trace it was observed over (m from `p0`).
#[derive(Debug, Clone, Copy)]
struct Prior {
    x: Vec2,
    cov: Mat2,
    span: [f64; 2],
}

/// One line's contribution to a cluster.
#[derive(Debug, Clone, Copy)]
struct Obs {
    pass: u32,
    /// Time of its scan (s): how far its pose error is from the other lines' (τ).
    t_s: f64,
    z: Vec2,
    meas: Mat2,
    pose: Mat2,
    /// `W J_pose D` (D: the pose's 1σ per axis): its share of the pass mean's pose error.
    wjd: Mat26,
    /// The line and the pose it was lifted with: to measure it again in another cluster's
    /// parameters when two clusters turn out to be one surface.
    src: (ExtractedLine, ReferencePose, Extrinsics),
    /// Its interval along the reference direction from `p0`, and its down band (m).
    s: [f64; 2],
    down: [f64; 2],
}

#[derive(Debug, Clone)]
struct Cluster {
    /// Ids given to the cluster's pieces so far, by a position along the trace.
    ids: Vec<(f64, u32)>,
    obs: Vec<Obs>,
    alpha0: f64,
    p0: Vec2,
    passes: BTreeMap<u32, PassInfo>,
    /// Prior (an existing map's plane): its estimate and covariance in the local parameters.
    prior: Option<Prior>,
    /// `BuildParams::pose_error_tau_s`.
    tau_s: Option<f64>,
    /// Extent along the trace direction from `p0` (m), and the observed down band.
    s_range: [f64; 2],
    down_range: [f64; 2],
    /// Every line's measurement and its covariance (measurement and pose), for the consistency
    /// test.
    z: Vec<(Vec2, Mat2)>,
    vertical_extent: Option<(f64, f64)>,
    /// The trace (normal, point) of the current estimate, refreshed on every line.
    trace: (Vec2, Vec2),
}

/// A line lifted into G: its end points (north, east, down).
#[derive(Debug, Clone, Copy)]
struct Lifted {
    a: Vec3,
    b: Vec3,
}

/// Where the line's end points lie along its direction `(−sin φ, cos φ)` in L (m).
pub(crate) fn along_line(line: &ExtractedLine) -> [f64; 2] {
    let d0 = Vec2::new(-line.phi.sin(), line.phi.cos());
    line.endpoints.map(|e| Vec2::new(e[0], e[1]).dot(&d0))
}

/// The points of `line` at `s` along it (as [`along_line`]) in G, with the line and the pose
/// perturbed by `x = [δφ, δρ, δp(3), δθ(3)]`.
pub(crate) fn lift_at(
    line: &ExtractedLine,
    pose: &ReferencePose,
    ext: &Extrinsics,
    x: &[f64; 8],
    s: [f64; 2],
) -> [Vec3; 2] {
    let (phi, rho) = (line.phi + x[0], line.rho + x[1]);
    let foot = Vec3::new(phi.cos(), phi.sin(), 0.0) * rho;
    let dir = Vec3::new(-phi.sin(), phi.cos(), 0.0);
    let q_g_i = exp_so3(&Vec3::new(x[5], x[6], x[7])) * pose.q_g_i;
    let p_g_i = pose.p_g_i + Vec3::new(x[2], x[3], x[4]);
    s.map(|s| p_g_i + q_g_i * ext.point_in_i(&(foot + dir * s)))
}

/// Central-difference steps over `x` of [`lift_at`].
pub(crate) const LIFT_STEPS: [f64; 8] = [1e-6, 1e-5, 1e-5, 1e-5, 1e-5, 1e-7, 1e-7, 1e-7];

/// The end points of `line` in G with the pose perturbed by `x = [δφ, δρ, δp(3), δθ(3)]`.
fn lift(line: &ExtractedLine, pose: &ReferencePose, ext: &Extrinsics, x: &[f64; 8]) -> Lifted {
    let [a, b] = lift_at(line, pose, ext, x, along_line(line));
    Lifted { a, b }
}

/// A lifted line in a cluster's local parameters `(δα, o)`.
fn local(l: &Lifted, alpha0: f64, p0: &Vec2) -> Vec2 {
    let (a, b) = (l.a.xy(), l.b.xy());
    let u = (b - a).normalize();
    let mut n = Vec2::new(-u.y, u.x);
    if n.dot(&normal_of(alpha0)) < 0.0 {
        n = -n;
    }
    let dalpha = crate::conventions::wrap_angle(n.y.atan2(n.x) - alpha0);
    Vec2::new(dalpha, n.dot(&(a - p0)))
}

/// `(z, J)` of a line in local parameters, `J` by central differences over the 8 inputs.
fn measure(
    line: &ExtractedLine,
    scan: &SurveyScan,
    alpha0: f64,
    p0: &Vec2,
) -> (Vec2, SMatrix<f64, 2, 8>) {
    let f = |x: &[f64; 8]| local(&lift(line, &scan.pose, &scan.extrinsics, x), alpha0, p0);
    (f(&[0.0; 8]), jacobian(f))
}

/// `∂f/∂x` of a function of [`lift_at`]'s perturbation, by central differences.
pub(crate) fn jacobian(f: impl Fn(&[f64; 8]) -> Vec2) -> SMatrix<f64, 2, 8> {
    let mut j = SMatrix::<f64, 2, 8>::zeros();
    for (k, h) in LIFT_STEPS.iter().enumerate() {
        let (mut xp, mut xm) = ([0.0; 8], [0.0; 8]);
        xp[k] = *h;
        xm[k] = -*h;
        j.set_column(k, &((f(&xp) - f(&xm)) / (2.0 * h)));
    }
    j
}

/// A line's `(δα, o)`: its measurement covariance, and `J_pose D` (D the pose's 1σ per axis),
/// the map from the pose error in units of its σ.
pub(crate) fn covariances(
    line: &ExtractedLine,
    pose: &ReferencePose,
    j: &SMatrix<f64, 2, 8>,
) -> (Mat2, Mat26) {
    let jc = j.fixed_view::<2, 2>(0, 0);
    let meas = jc * line.cov * jc.transpose();
    let mut d = Mat6::zeros();
    for k in 0..3 {
        d[(k, k)] = pose.sigma_p_m[k];
        d[(k + 3, k + 3)] = pose.sigma_theta_rad[k];
    }
    (meas, j.fixed_view::<2, 6>(0, 2) * d)
}

impl Cluster {
    fn new(l: &Lifted, tau_s: Option<f64>) -> Cluster {
        let (a, b) = (l.a.xy(), l.b.xy());
        let u = (b - a).normalize();
        let n = Vec2::new(-u.y, u.x);
        Cluster {
            ids: Vec::new(),
            obs: Vec::new(),
            alpha0: n.y.atan2(n.x),
            p0: (a + b) * 0.5,
            passes: BTreeMap::new(),
            prior: None,
            tau_s,
            s_range: [f64::INFINITY, f64::NEG_INFINITY],
            down_range: [f64::INFINITY, f64::NEG_INFINITY],
            z: Vec::new(),
            vertical_extent: None,
            trace: (n, (a + b) * 0.5),
        }
    }

    /// The combined estimate of `(δα, o)` and its covariance (passes independent, lines within
    /// a pass sharing their pose error as `pose_error_tau_s` says), or None before any
    /// information.
    fn estimate(&self) -> Option<(Vec2, Mat2)> {
        self.combine(|k, pass, p_meas| self.pass_pose_cov(k, pass, p_meas))
    }

    /// The estimate with every pass's pose covariance bounded by its lines' mean: cheap, for
    /// the trace that gates the next line (the final fit is [`Self::estimate`]).
    fn rough_estimate(&self) -> Option<(Vec2, Mat2)> {
        self.combine(|_, pass, _| pass.pose_cov_sum / pass.lines as f64)
    }

    /// The passes' means combined with the prior by information, each pass's covariance its
    /// measurement part plus `pose_cov(pass, info, Λ⁻¹)`.
    fn combine(&self, pose_cov: impl Fn(u32, &PassInfo, &Mat2) -> Mat2) -> Option<(Vec2, Mat2)> {
        let mut info = Mat2::zeros();
        let mut eta = Vec2::zeros();
        let mut add = |x: Vec2, p: Mat2| {
            if let Some(w) = p.try_inverse() {
                info += w;
                eta += w * x;
            }
        };
        for (k, pass) in &self.passes {
            let Some(p_meas) = pass.info.try_inverse() else {
                continue;
            };
            let x = p_meas * pass.eta;
            add(x, p_meas + pose_cov(*k, pass, &p_meas));
        }
        if let Some(p) = self.prior {
            add(p.x, p.cov);
        }
        let p = info.try_inverse()?;
        Some((p * eta, p))
    }

    /// The pose error's covariance in a pass's mean `Λ⁻¹ Σ W_k z_k`: with τ,
    /// `Λ⁻¹ (Σ_k Σ_l A_k ρ(t_k − t_l) A_lᵀ) Λ⁻¹` (`A_k = W_k J_k D_k`), summed in time order by
    /// the exponential's recursion `B_k = ρ(t_k − t_{k−1}) (B_{k−1} + A_{k−1})`; without τ, the
    /// mean of the lines' own (see `BuildParams::pose_error_tau_s`).
    fn pass_pose_cov(&self, pass: u32, info: &PassInfo, p_meas: &Mat2) -> Mat2 {
        let Some(tau) = self.tau_s else {
            return info.pose_cov_sum / info.lines as f64;
        };
        let mut obs: Vec<&Obs> = self.obs.iter().filter(|o| o.pass == pass).collect();
        obs.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        let (mut s, mut b) = (Mat2::zeros(), Mat26::zeros());
        for (k, o) in obs.iter().enumerate() {
            if k > 0 {
                let prev = obs[k - 1];
                b = (b + prev.wjd) * (-(o.t_s - prev.t_s).abs() / tau).exp();
            }
            let a = o.wjd;
            s += a * a.transpose() + a * b.transpose() + b * a.transpose();
        }
        p_meas * s * p_meas
    }

    /// The trace's normal and a point on it, from the current estimate (or the reference).
    fn refresh_trace(&mut self) {
        let x = self.rough_estimate().map_or(Vec2::zeros(), |e| e.0);
        let n = normal_of(self.alpha0 + x[0]);
        self.trace = (n, self.p0 + n * x[1]);
    }

    /// Does the lifted line belong to this cluster's surface?
    fn accepts(&self, l: &Lifted, p: &BuildParams) -> bool {
        if !self.in_line(l, p) {
            return false;
        }
        let (n, _) = self.trace;
        let (a, b) = (l.a.xy(), l.b.xy());
        let t = Vec2::new(-n.y, n.x);
        let (sa, sb) = (t.dot(&(a - self.p0)), t.dot(&(b - self.p0)));
        let (lo, hi) = (sa.min(sb), sa.max(sb));
        self.s_range[0].is_infinite()
            || (lo <= self.s_range[1] + p.gate_gap_m && hi >= self.s_range[0] - p.gate_gap_m)
    }

    /// Does the segment lie on this cluster's trace (azimuth and offset gates), wherever along
    /// it?
    fn in_line(&self, l: &Lifted, p: &BuildParams) -> bool {
        let (n, q) = self.trace;
        let (a, b) = (l.a.xy(), l.b.xy());
        let u = (b - a).normalize();
        u.dot(&n).abs() <= p.gate_azimuth_rad.sin()
            && n.dot(&(a - q)).abs() <= p.gate_offset_m
            && n.dot(&(b - q)).abs() <= p.gate_offset_m
    }

    /// The prior's span as a segment in G, if the cluster holds one.
    fn prior_segment(&self) -> Option<Lifted> {
        let t = tangent(self.alpha0);
        let end = |s: f64| {
            let q = self.p0 + t * s;
            Vec3::new(q.x, q.y, 0.0)
        };
        self.prior.map(|p| Lifted {
            a: end(p.span[0]),
            b: end(p.span[1]),
        })
    }

    /// A segment's span along this cluster's reference direction (m from `p0`).
    fn span_of(&self, l: &Lifted) -> [f64; 2] {
        let t = tangent(self.alpha0);
        let (sa, sb) = (t.dot(&(l.a.xy() - self.p0)), t.dot(&(l.b.xy() - self.p0)));
        [sa.min(sb), sa.max(sb)]
    }

    fn add(&mut self, line: &ExtractedLine, scan: &SurveyScan, l: &Lifted) {
        let (z, j) = measure(line, scan, self.alpha0, &self.p0);
        let (meas, jd) = covariances(line, &scan.pose, &j);
        let Some(w) = meas.try_inverse() else {
            return;
        };
        let t = Vec2::new(-self.alpha0.sin(), self.alpha0.cos());
        let (sa, sb) = (t.dot(&(l.a.xy() - self.p0)), t.dot(&(l.b.xy() - self.p0)));
        let obs = Obs {
            pass: scan.pass,
            t_s: crate::conventions::ns_to_s(line.t_ns),
            z,
            meas,
            pose: jd * jd.transpose(),
            wjd: w * jd,
            src: (*line, scan.pose, scan.extrinsics),
            s: [sa.min(sb), sa.max(sb)],
            down: [l.a.z.min(l.b.z), l.a.z.max(l.b.z)],
        };
        self.push(obs, w);
        self.refresh_trace();
    }

    /// Take another cluster's lines (measured again in this one's parameters) and its ids.
    fn absorb(&mut self, other: Cluster) {
        for o in &other.obs {
            let (line, pose, extrinsics) = o.src;
            let scan = SurveyScan {
                pass: o.pass,
                pose,
                extrinsics,
                range_max_m: 0.0,
                lines: &[],
            };
            self.add(&line, &scan, &lift(&line, &pose, &extrinsics, &[0.0; 8]));
        }
        let (t_self, t_other) = (tangent(self.alpha0), tangent(other.alpha0));
        for (s, id) in other.ids {
            let q = other.p0 + t_other * s;
            self.ids.push((t_self.dot(&(q - self.p0)), id));
        }
        if self.prior.is_none() {
            self.prior = other.prior;
            self.vertical_extent = other.vertical_extent;
        }
    }

    /// The observed support's ends on the current trace, as a lifted segment.
    fn support_segment(&self) -> Lifted {
        let (n, q) = self.trace;
        let t = Vec2::new(-n.y, n.x);
        let along = t.dot(&(self.p0 - q));
        let end = |s: f64| {
            let p = q + t * (along + s);
            Vec3::new(p.x, p.y, 0.0)
        };
        Lifted {
            a: end(self.s_range[0]),
            b: end(self.s_range[1]),
        }
    }

    /// The mean distance of the line's ends from the trace (m): which of several clusters
    /// that accept a line it lies on.
    fn residual(&self, l: &Lifted) -> f64 {
        let (n, q) = self.trace;
        0.5 * (n.dot(&(l.a.xy() - q)).abs() + n.dot(&(l.b.xy() - q)).abs())
    }

    fn push(&mut self, o: Obs, w: Mat2) {
        let pass = self.passes.entry(o.pass).or_default();
        pass.info += w;
        pass.eta += w * o.z;
        pass.pose_cov_sum += o.pose;
        pass.lines += 1;
        self.z.push((o.z, o.meas + o.pose));
        self.s_range = [self.s_range[0].min(o.s[0]), self.s_range[1].max(o.s[1])];
        self.down_range = [
            self.down_range[0].min(o.down[0]),
            self.down_range[1].max(o.down[1]),
        ];
        self.obs.push(o);
    }

    /// The cluster cut where its support is weak over more than `gap` between well supported
    /// stretches (an alley between two façades in line: bridged by no line, or only by the few
    /// lines the extractor merged across it behind a tree — measured 3–5 of 90 on
    /// `urban-canyon`'s façades 1022/1023, 7 cm apart across 9.5 m). Each piece keeps its own
    /// lines; the lines that bridge a cut, fitted to both façades, go to neither. A prior's
    /// span is strong support (the survey that mapped it saw it there): it is never cut, and
    /// its evidence goes to the one piece holding it.
    fn pieces(&self, gap: f64, in_line_priors: &[[f64; 2]]) -> Vec<Cluster> {
        let spans = self.spans();
        let mut support = spans.clone();
        support.extend(in_line_priors.iter().map(|s| (None, *s)));
        let cuts = weak_runs(&coverage(&support), gap);
        if cuts.is_empty() {
            return vec![self.clone()];
        }
        let mut groups = vec![Vec::new(); cuts.len() + 1];
        for (k, s) in spans {
            if let Some(p) = piece_of(s, &cuts) {
                groups[p].push(k);
            }
        }
        groups
            .iter()
            .filter(|g| !g.is_empty())
            .map(|g| self.piece(g))
            .collect()
    }

    /// The lines' spans along the trace (None: the prior's).
    fn spans(&self) -> Vec<(Option<usize>, [f64; 2])> {
        let mut spans: Vec<(Option<usize>, [f64; 2])> = self
            .obs
            .iter()
            .enumerate()
            .map(|(k, o)| (Some(k), o.s))
            .collect();
        spans.extend(self.prior.map(|p| (None, p.span)));
        spans
    }

    /// A cluster of the given lines (and of the prior, if the group holds it).
    fn piece(&self, group: &[Option<usize>]) -> Cluster {
        let has_prior = group.contains(&None);
        let mut c = Cluster {
            obs: Vec::new(),
            passes: BTreeMap::new(),
            z: Vec::new(),
            prior: self.prior.filter(|_| has_prior),
            vertical_extent: self.vertical_extent.filter(|_| has_prior),
            s_range: match self.prior.filter(|_| has_prior) {
                Some(p) => p.span,
                None => [f64::INFINITY, f64::NEG_INFINITY],
            },
            down_range: [f64::INFINITY, f64::NEG_INFINITY],
            ..self.clone()
        };
        for &k in group.iter().flatten() {
            if let Some(w) = self.obs[k].meas.try_inverse() {
                c.push(self.obs[k], w);
            }
        }
        c
    }

    /// The centre of the observed support along the reference direction (m from `p0`).
    fn s_mid(&self) -> f64 {
        0.5 * (self.s_range[0] + self.s_range[1])
    }

    fn lines(&self) -> usize {
        self.z.len()
    }

    /// χ² per degree of freedom of the lines about the fit, each with its measurement and pose
    /// covariance (a curved or moving surface's lines disagree by far more).
    fn chi2_per_dof(&self) -> f64 {
        let Some((x, _)) = self.estimate() else {
            return f64::INFINITY;
        };
        let chi2: f64 = self
            .z
            .iter()
            .filter_map(|(z, p)| {
                let r = z - x;
                p.try_inverse().map(|w| (r.transpose() * w * r)[0])
            })
            .sum();
        let dof = (2 * self.z.len()).saturating_sub(2).max(1);
        chi2 / dof as f64
    }
}

/// An incremental map builder: feed scans (any passes, any order of passes), then `planes`.
#[derive(Debug, Clone)]
pub struct MapBuilder {
    params: BuildParams,
    clusters: Vec<Cluster>,
    road: RoadBuilder,
    /// Each pass's scanner positions (north, east) and range, decimated, for the transient rule.
    tracks: BTreeMap<u32, Vec<(Vec2, f64)>>,
    next_id: u32,
    scans: usize,
    lines: usize,
    sparse_lines: usize,
}

impl MapBuilder {
    pub fn new(params: BuildParams) -> MapBuilder {
        MapBuilder {
            params,
            clusters: Vec::new(),
            road: RoadBuilder::new(params.road, params.pose_error_tau_s),
            tracks: BTreeMap::new(),
            next_id: params.first_id,
            scans: 0,
            lines: 0,
            sparse_lines: 0,
        }
    }

    /// Refine an existing map: its vertical planes become clusters, its other planes road
    /// cells, with their 1σ as a prior, and keep their ids; new surfaces get ids above the
    /// largest.
    pub fn from_planes(params: BuildParams, planes: &[Plane]) -> MapBuilder {
        let mut b = MapBuilder::new(params);
        for p in planes {
            match p.vertical {
                true => b.clusters.push(prior_cluster(p, params.pose_error_tau_s)),
                false => b.road.add_prior(p),
            }
            b.next_id = b.next_id.max(p.id + 1);
        }
        b
    }

    /// Lift and cluster one scan's lines.
    pub fn add_scan(&mut self, scan: &SurveyScan) {
        self.scans += 1;
        self.record_track(scan);
        for line in scan.lines {
            let l = lift(line, &scan.pose, &scan.extrinsics, &[0.0; 8]);
            if (l.b.xy() - l.a.xy()).norm() < 1e-3 {
                continue;
            }
            if point_spacing(line) > self.params.max_point_spacing_m {
                self.sparse_lines += 1;
                continue;
            }
            if self.road.take(line, scan) {
                continue;
            }
            self.lines += 1;
            let k = match self
                .clusters
                .iter()
                .enumerate()
                .filter(|(_, c)| c.accepts(&l, &self.params))
                .min_by(|a, b| a.1.residual(&l).total_cmp(&b.1.residual(&l)))
                .map(|(k, _)| k)
            {
                Some(k) => k,
                None => {
                    self.clusters
                        .push(Cluster::new(&l, self.params.pose_error_tau_s));
                    self.clusters.len() - 1
                }
            };
            self.clusters[k].add(line, scan, &l);
        }
    }

    fn record_track(&mut self, scan: &SurveyScan) {
        let track = self.tracks.entry(scan.pass).or_default();
        let p = scan.pose.p_g_i.xy();
        if track.last().is_none_or(|(q, _)| (p - q).norm() > 2.0) {
            track.push((p, scan.range_max_m));
        }
    }

    /// Passes that drove within range of the point.
    fn passes_near(&self, q: &Vec2) -> usize {
        self.tracks
            .values()
            .filter(|t| t.iter().any(|(p, r)| (p - q).norm() < *r))
            .count()
    }

    /// The accepted planes (ids stable across calls and refinements) and the counts.
    pub fn planes(&mut self) -> (Vec<Plane>, BuildSummary) {
        let mut summary = BuildSummary {
            scans: self.scans,
            lines: self.lines,
            sparse_lines: self.sparse_lines,
            ..BuildSummary::default()
        };
        let mut out = Vec::new();
        for (k, piece) in merge_coincident(self.all_pieces(), &self.params) {
            if let Err(why) = self.judge(&piece) {
                *summary.rejected.entry(why).or_default() += 1;
                continue;
            }
            let id = self.piece_id(k, &piece);
            if let Some(p) = to_plane(&piece, id, &self.params) {
                summary.facade_length_m += p.extent.u.norm();
                out.push(p);
            }
        }
        let (road, road_summary) = self.road.planes(&mut self.next_id);
        out.extend(road);
        summary.road = road_summary;
        out.sort_by_key(|p| p.id);
        summary.clusters = self.clusters.len();
        summary.planes = out.len();
        (out, summary)
    }

    /// Every cluster's pieces, with the cluster each came from.
    /// The other clusters' priors in line with a cluster's trace are support too: a mapped
    /// façade beyond an alley is an edge the alley is weak against, even where this cluster
    /// holds only the lines that bridged to it.
    fn all_pieces(&self) -> Vec<(usize, Cluster)> {
        let gap = self.params.gate_gap_m;
        let priors: Vec<(usize, Lifted)> = (self.clusters.iter().enumerate())
            .filter_map(|(k, c)| c.prior_segment().map(|s| (k, s)))
            .collect();
        let mut out = Vec::new();
        for (k, c) in self.clusters.iter().enumerate() {
            let in_line: Vec<[f64; 2]> = (priors.iter())
                .filter(|(j, s)| *j != k && c.in_line(s, &self.params))
                .map(|(_, s)| c.span_of(s))
                .collect();
            out.extend(c.pieces(gap, &in_line).into_iter().map(|p| (k, p)));
        }
        out
    }

    /// A piece keeps the id of the piece it was before (an earlier id whose position lies in
    /// its support), else gets a new one.
    fn piece_id(&mut self, k: usize, piece: &Cluster) -> u32 {
        let [lo, hi] = piece.s_range;
        if let Some((_, id)) = piece.ids.iter().find(|(s, _)| (lo..=hi).contains(s)) {
            return *id;
        }
        let id = self.next_id;
        self.next_id += 1;
        self.clusters[k].ids.push((piece.s_mid(), id));
        id
    }

    /// Seen again: two passes gave it `min_lines_per_pass` lines each. A surface that was there
    /// every time is not a transient, however briefly each pass saw it.
    fn seen_again(&self, c: &Cluster) -> bool {
        let min = self.params.min_lines_per_pass;
        c.passes.values().filter(|p| p.lines >= min).count() >= 2
    }

    fn judge(&self, c: &Cluster) -> Result<(), ClusterRejection> {
        if c.prior.is_some() {
            // a mapped plane is evidence itself: kept with however few new lines, unless they
            // contradict it
            return match c.chi2_per_dof() > self.params.max_chi2_per_dof && !c.z.is_empty() {
                true => Err(ClusterRejection::Inconsistent),
                false => Ok(()),
            };
        }
        if c.lines() < self.params.min_lines && !self.seen_again(c) {
            return Err(ClusterRejection::FewLines);
        }
        if c.s_range[1] - c.s_range[0] < self.params.min_length_m {
            return Err(ClusterRejection::Short);
        }
        if c.chi2_per_dof() > self.params.max_chi2_per_dof {
            return Err(ClusterRejection::Inconsistent);
        }
        let centre = c.p0 + Vec2::new(-c.alpha0.sin(), c.alpha0.cos()) * c.s_mid();
        if c.passes.len() == 1 && self.passes_near(&centre) >= 2 {
            return Err(ClusterRejection::OnePassOfSeveral);
        }
        Ok(())
    }
}

/// Pieces that are one surface merged (each accepts the other's support): a cluster started
/// by a line its neighbour's trace did not yet gate in, grown alongside it, or the part of a
/// façade a neighbour in line took through a bridging line, would map one façade twice. Two
/// existing map planes are never merged (both ids stay); a merge keeps the prior's piece. A
/// merged piece is cut again: a piece that held only the bridging lines on one side of an
/// alley was not cut alone, but it is weak against the façade it merged with. A merge whose
/// cut would only give back the two pieces is refused (every accepted merge removes a piece
/// or a bridging line, so this ends).
fn merge_coincident(mut v: Vec<(usize, Cluster)>, p: &BuildParams) -> Vec<(usize, Cluster)> {
    let mut k = 0;
    while k < v.len() {
        let c = &v[k];
        let found = v[k + 1..].iter().enumerate().find_map(|(j, o)| {
            let coincident = !(c.1.prior.is_some() && o.1.prior.is_some())
                && c.1.accepts(&o.1.support_segment(), p)
                && o.1.accepts(&c.1.support_segment(), p);
            coincident
                .then(|| merged(c, o, p))
                .flatten()
                .map(|m| (j, m))
        });
        match found {
            Some((j, (origin, mut parts))) => {
                v.remove(k + 1 + j);
                v[k] = (origin, parts.remove(0));
                v.extend(parts.into_iter().map(|c| (origin, c)));
            }
            None => k += 1,
        }
    }
    v
}

/// Two pieces as one (kept in the prior's, if either has one) and cut again, or None if the
/// cut gives back two pieces of all their lines.
fn merged(
    a: &(usize, Cluster),
    b: &(usize, Cluster),
    p: &BuildParams,
) -> Option<(usize, Vec<Cluster>)> {
    let (keep, other) = if b.1.prior.is_some() { (b, a) } else { (a, b) };
    let mut m = keep.1.clone();
    m.absorb(other.1.clone());
    let parts = m.pieces(p.gate_gap_m, &[]);
    let kept: usize = parts.iter().map(|c| c.obs.len()).sum();
    (parts.len() == 1 || kept < m.obs.len()).then_some((keep.0, parts))
}

/// An alley's support is weak against the façades' edges beside it: below this fraction of
/// the coverage within `EDGE_M` outside it on each side. A façade's own lines cover it scan
/// after scan and end together at its edge; an alley is covered only by the lines the
/// extractor bridged across it (measured on `urban-canyon`: 2 against 45 and 11 at façades
/// 1022/1023, 10 against 22 and 21 at 1013/1014, 4 cm apart across 6.8 m).
const WEAK_SUPPORT: f64 = 0.6;
/// How sharp an edge is (m): the lines ending at a façade's edge scatter by their end points'
/// beam spacing at grazing incidence.
const EDGE_M: f64 = 1.0;

/// A stretch of a cluster's trace covered by a constant number of lines (and the prior or not).
#[derive(Debug, Clone, Copy)]
struct Stretch {
    s: [f64; 2],
    lines: usize,
    prior: bool,
}

/// The coverage of the trace by the spans, stretch by stretch in order.
fn coverage(spans: &[(Option<usize>, [f64; 2])]) -> Vec<Stretch> {
    let mut ev: Vec<(f64, i64, bool)> = spans
        .iter()
        .flat_map(|(k, s)| [(s[0], 1, k.is_none()), (s[1], -1, k.is_none())])
        .collect();
    ev.sort_by(|x, y| x.0.total_cmp(&y.0));
    let (mut lines, mut prior, mut out) = (0i64, 0i64, Vec::new());
    for (w, &(s, d, is_prior)) in ev.iter().enumerate() {
        *(if is_prior { &mut prior } else { &mut lines }) += d;
        if let Some(&(next, _, _)) = ev.get(w + 1).filter(|e| e.0 > s) {
            out.push(Stretch {
                s: [s, next],
                lines: lines.max(0) as usize,
                prior: prior > 0,
            });
        }
    }
    out
}

/// The runs longer than `gap`, inside the cluster, whose support is weak against the edges on
/// both sides (see `WEAK_SUPPORT`): for every coverage level, the runs at or below it.
fn weak_runs(st: &[Stretch], gap: f64) -> Vec<[f64; 2]> {
    let mut levels: Vec<usize> = st.iter().map(|s| s.lines).collect();
    levels.sort_unstable();
    levels.dedup();
    let mut cuts: Vec<[f64; 2]> = Vec::new();
    for level in levels {
        let mut k = 0;
        while k < st.len() {
            let start = k;
            while k < st.len() && !st[k].prior && st[k].lines <= level {
                k += 1;
            }
            if k > start && start > 0 && k < st.len() {
                let run = [st[start].s[0], st[k - 1].s[1]];
                if run[1] - run[0] > gap && is_alley(st, run, level) {
                    cuts.push(run);
                }
            }
            k += 1;
        }
    }
    union_of(cuts)
}

/// Is a run covered by at most `level` lines an alley: both its edges far better supported?
fn is_alley(st: &[Stretch], run: [f64; 2], level: usize) -> bool {
    // a mapped plane's edge is as strong as any
    let edge = |lo: f64, hi: f64| {
        st.iter()
            .filter(|s| s.s[1] > lo && s.s[0] < hi)
            .map(|s| {
                if s.prior {
                    f64::INFINITY
                } else {
                    s.lines as f64
                }
            })
            .fold(0.0, f64::max)
    };
    let before = edge(run[0] - EDGE_M, run[0]);
    let after = edge(run[1], run[1] + EDGE_M);
    (level as f64) < WEAK_SUPPORT * before.min(after)
}

/// Overlapping intervals merged, in order.
fn union_of(mut v: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    v.sort_by(|a, b| a[0].total_cmp(&b[0]));
    let mut out: Vec<[f64; 2]> = Vec::new();
    for r in v {
        match out.last_mut() {
            Some(last) if r[0] <= last[1] => last[1] = last[1].max(r[1]),
            _ => out.push(r),
        }
    }
    out
}

/// The piece (between the cuts) holding the span, or None for a span that bridges a cut.
fn piece_of(s: [f64; 2], cuts: &[[f64; 2]]) -> Option<usize> {
    (0..=cuts.len())
        .find(|&k| (k == 0 || s[0] >= cuts[k - 1][0]) && (k == cuts.len() || s[1] <= cuts[k][1]))
}

/// An existing plane as a cluster: reference = the plane at its pivot, prior = its 1σ.
fn prior_cluster(p: &Plane, tau_s: Option<f64>) -> Cluster {
    let pivot = p.pivot();
    let n = p.normal.xy().normalize();
    let t = Vec2::new(-n.y, n.x);
    let e = &p.extent;
    let ends = [e.origin.xy(), (e.origin + e.u).xy()].map(|q| t.dot(&(q - pivot.xy())));
    let downs = [e.origin.z, e.origin.z + e.v.z];
    Cluster {
        ids: vec![(0.5 * (ends[0] + ends[1]), p.id)],
        obs: Vec::new(),
        alpha0: n.y.atan2(n.x),
        p0: pivot.xy(),
        passes: BTreeMap::new(),
        prior: Some(Prior {
            x: Vec2::zeros(),
            cov: Mat2::new(
                p.sigma_normal.powi(2).max(1e-12),
                0.0,
                0.0,
                p.sigma_d.powi(2).max(1e-12),
            ),
            span: [ends[0].min(ends[1]), ends[0].max(ends[1])],
        }),
        tau_s,
        s_range: [ends[0].min(ends[1]), ends[0].max(ends[1])],
        down_range: [downs[0].min(downs[1]), downs[0].max(downs[1])],
        z: Vec::new(),
        vertical_extent: Some((downs[0].min(downs[1]), downs[0].max(downs[1]))),
        trace: (n, pivot.xy()),
    }
}

/// The cluster's plane: trace from the estimate, extent from the union of its segments, 1σ of
/// the offset at the extent's centre and of the azimuth.
fn to_plane(c: &Cluster, id: u32, p: &BuildParams) -> Option<Plane> {
    let (x, cov) = c.estimate()?;
    let n = normal_of(c.alpha0 + x[0]);
    let t = Vec2::new(-n.y, n.x);
    let on = c.p0 + n * x[1];
    let t0 = Vec2::new(-c.alpha0.sin(), c.alpha0.cos());
    // the extent's ends, measured along the reference direction, put on the fitted trace
    let end = |s: f64| {
        let q = c.p0 + t0 * s;
        on + t * t.dot(&(q - on))
    };
    let (a, b) = (end(c.s_range[0]), end(c.s_range[1]));
    let (top, bottom) = match c.vertical_extent {
        Some((lo, hi)) => (
            lo.min(c.down_range[0] - p.extent_pad_m),
            hi.max(c.down_range[1] + p.extent_pad_m),
        ),
        None => (
            c.down_range[0] - p.extent_pad_m,
            c.down_range[1] + p.extent_pad_m,
        ),
    };
    let centre = (a + b) * 0.5;
    let dn = Vec2::new(-(c.alpha0 + x[0]).sin(), (c.alpha0 + x[0]).cos());
    let j = Vector2::new(dn.dot(&(c.p0 - centre)), 1.0);
    let sigma_d = (j.transpose() * cov * j)[0].max(0.0).sqrt();
    let wall = Plane::vertical_wall(id, [a.x, a.y], [b.x, b.y], top, bottom);
    let plane = Plane {
        sigma_d,
        sigma_normal: cov[(0, 0)].max(0.0).sqrt(),
        ..wall
    };
    plane.validate().ok().map(|_| plane)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lidar::ExtractedLine;
    use nalgebra::Matrix2;

    /// The line of the wall `x = 10` (north), `y ∈ [−8, 8]`, seen by a level scanner at G's origin.
    fn wall_line() -> ExtractedLine {
        ExtractedLine {
            t_ns: 0,
            phi: 0.0,
            rho: 10.0,
            cov: Matrix2::new(1e-6, 0.0, 0.0, 1e-4),
            n_points: 60,
            endpoints: [[10.0, -8.0], [10.0, 8.0]],
            rms_m: 0.01,
            chi2_per_dof: 1.0,
            iterations: 1,
        }
    }

    /// Planes from `scans_per_pass[k]` scans of pass `k`, each holding the wall's line.
    fn planes_from(scans_per_pass: &[usize]) -> (Vec<Plane>, BuildSummary) {
        let lines = [wall_line()];
        let mut b = MapBuilder::new(BuildParams::default());
        for (pass, &n) in scans_per_pass.iter().enumerate() {
            for _ in 0..n {
                b.add_scan(&SurveyScan {
                    pass: pass as u32,
                    pose: ReferencePose {
                        p_g_i: Vec3::zeros(),
                        q_g_i: Quat::identity(),
                        sigma_p_m: Vec3::repeat(0.01),
                        sigma_theta_rad: Vec3::repeat(1e-3),
                    },
                    extrinsics: Extrinsics {
                        q_i_l: Quat::identity(),
                        p_i_l: Vec3::zeros(),
                    },
                    range_max_m: 40.0,
                    lines: &lines,
                });
            }
        }
        b.planes()
    }

    #[test]
    fn a_surface_seen_briefly_by_two_passes_is_kept() {
        let (planes, _) = planes_from(&[2, 2]);
        assert_eq!(planes.len(), 1);
        assert!((planes[0].normal.x.abs() - 1.0).abs() < 1e-9);
        assert!((planes[0].d.abs() - 10.0).abs() < 1e-6);
        // one pass alone, or two passes of a line each, is below `min_lines`: a transient
        for seen in [&[2][..], &[1, 1], &[2, 1], &[7]] {
            let (planes, summary) = planes_from(seen);
            assert!(planes.is_empty(), "{seen:?}");
            assert_eq!(summary.rejected[&ClusterRejection::FewLines], 1, "{seen:?}");
        }
        assert_eq!(planes_from(&[8]).0.len(), 1);
    }
}
