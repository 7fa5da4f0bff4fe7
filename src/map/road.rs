//! Road surfaces from a survey's down-looking scanner: the map's non-vertical planes (Sec. V-A
//! allows any plane; eqn 21 predicts its line under 6-DOF motion).
//!
//! Model. The road is cut into fixed square cells of G (`RoadParams::cell_m`, north/east) and
//! each cell fitted as the plane `D = h + g_n (n − n₀) + g_e (e − e₀)` about the cell's centre
//! `(n₀, e₀)`, `x = (h, g_n, g_e)`. A road line lifted into G with the reference pose is clipped
//! to each cell it crosses; each piece measures the down coordinates `z` of its two ends, which
//! the plane predicts as `H x` (the ends' horizontal positions taken as exact: on a road of
//! grade g their error moves `z` by g times theirs, a few percent of the height error). A fixed
//! grid keeps ids stable across surveys and never makes two planes of one patch of road.
//!
//! Errors. A piece's measurement error (P_χ through the lifting) is independent from scan to
//! scan; the reference pose's error is shared by a pass's pieces as the reference states its
//! correlation time (`BuildParams::pose_error_tau_s`; wholly when it states none) and
//! independent between passes. The plane is the least-squares fit weighted by P_χ (and an
//! existing map's plane as a prior), and its covariance is that fit's exact covariance under
//! this model, so the map's σ_d / σ_normal tell the truth without the pose error being
//! estimated from the road.
//!
//! Which lines. A line lies on a road only if its scan plane cuts level ground (tilted at least
//! `min_scan_tilt_rad` from level: a level scanner's lines all lie in its own scan plane, which
//! would fit as a level "road" at the scanner's height) and the line is itself near level
//! (within `max_tilt_rad`). Such lines are withheld from the façades: at a standstill the same
//! road line repeated would otherwise make a vertical phantom across the road.
//!
//! Outliers (a parked car's side, a curb) are removed worst first while a piece's χ² against
//! the fit exceeds `outlier_chi2`; a cell becomes a plane with ≥ `min_lines` pieces, a
//! determined normal (1σ ≤ `max_sigma_normal_rad`), a tilt ≤ `max_tilt_rad` (a wall seen by
//! the tilted scanner fits steep) and χ² per dof ≤ `max_chi2_per_dof`.

use crate::conventions::{Mat3, Vec3};
use crate::lidar::ExtractedLine;
use crate::map::build::{
    along_line, covariances, jacobian, lift_at, Mat2, Mat26, SurveyScan, Vec2,
};
use crate::map::plane::Rect;
use crate::map::Plane;
use nalgebra::{DMatrix, DVector, SMatrix};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Road cells and their acceptance rules.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RoadParams {
    /// Side of a cell of G (m): the length over which the road is taken as planar.
    pub cell_m: f64,
    pub min_lines: usize,
    /// Steepest road plane, and the steepest line taken as lying on one (rad from level).
    pub max_tilt_rad: f64,
    /// A scan plane must be tilted this much from level to see the road (rad).
    pub min_scan_tilt_rad: f64,
    /// Shortest piece of a line inside a cell that is used (m).
    pub min_piece_m: f64,
    /// A piece whose χ² (2 dof) against the cell's fit exceeds this is an outlier.
    pub outlier_chi2: f64,
    pub max_chi2_per_dof: f64,
    /// A cell whose normal is less certain than this (1σ, rad) is not mapped: its lines all
    /// lay across the road at one place (a standstill), so its grade is unknown.
    pub max_sigma_normal_rad: f64,
    /// A plane's extent: its pieces' footprint widened by this (m), within its cell — about
    /// half the survey's spacing of lines across the road (2 m at 10 m/s and 5 scans/s).
    pub pad_m: f64,
}

impl Default for RoadParams {
    fn default() -> Self {
        RoadParams {
            cell_m: 10.0,
            min_lines: 4,
            max_tilt_rad: 15f64.to_radians(),
            min_scan_tilt_rad: 10f64.to_radians(),
            min_piece_m: 0.5,
            // χ²₂ at 1 − 10⁻⁴
            outlier_chi2: 18.42,
            max_chi2_per_dof: 6.0,
            max_sigma_normal_rad: 0.02,
            pad_m: 1.0,
        }
    }
}

/// Why a road cell did not become a plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoadRejection {
    FewLines,
    Undetermined,
    Steep,
    Inconsistent,
}

/// What the road cells gave, counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RoadSummary {
    /// Lines taken as lying on a road (withheld from the façades).
    pub lines: usize,
    /// Their pieces in cells, and those removed as outliers.
    pub pieces: usize,
    pub outliers: usize,
    pub cells: usize,
    pub planes: usize,
    pub area_m2: f64,
    pub rejected: BTreeMap<RoadRejection, usize>,
}

type Mat23 = SMatrix<f64, 2, 3>;
type Mat36 = SMatrix<f64, 3, 6>;

/// One line's piece in a cell: its ends' down coordinates `z ≈ H x`, their covariance `R`
/// (P_χ) and information `W = R⁻¹`, and `J`, their change per pose error in units of its 1σ.
#[derive(Debug, Clone, Copy)]
struct Piece {
    pass: u32,
    h: Mat23,
    z: Vec2,
    r: Mat2,
    w: Mat2,
    j: Mat26,
    /// Time of its scan (s): how far its pose error is from the other pieces'.
    t_s: f64,
    ends: [Vec2; 2],
    used: bool,
}

/// A cell: its pieces, an existing map's plane as a prior `(x, Σ)`, the id it was given.
#[derive(Debug, Clone, Default)]
struct Cell {
    pieces: Vec<Piece>,
    prior: Option<(Vec3, Mat3)>,
    /// The prior plane's extent (north, east box): a refined plane keeps at least that.
    prior_box: Option<[Vec2; 2]>,
    id: Option<u32>,
}

/// A cell's fit: estimate, covariance, planarity χ² and its dof, and the worst piece's χ²
/// (against its own measurement and pose covariance: the outlier to remove first).
struct Fit {
    x: Vec3,
    cov: Mat3,
    chi2: f64,
    dof: usize,
    worst: Option<(usize, f64)>,
}

impl Fit {
    /// 1σ of the normal: the larger slope axis's (a map plane carries one σ for both).
    fn sigma_normal(&self) -> f64 {
        let slope = self.cov.fixed_view::<2, 2>(1, 1).into_owned();
        slope.symmetric_eigenvalues().max().max(0.0).sqrt()
    }
}

/// The road cells of a survey.
#[derive(Debug, Clone, Default)]
pub struct RoadBuilder {
    params: RoadParams,
    /// [`crate::map::build::BuildParams::pose_error_tau_s`].
    tau_s: Option<f64>,
    cells: BTreeMap<(i64, i64), Cell>,
    lines: usize,
}

impl RoadBuilder {
    pub fn new(params: RoadParams, tau_s: Option<f64>) -> RoadBuilder {
        RoadBuilder {
            params,
            tau_s,
            ..RoadBuilder::default()
        }
    }

    /// An existing map's non-vertical plane as its cell's prior; it keeps its id.
    pub fn add_prior(&mut self, p: &Plane) {
        let key = self.key_of(&p.pivot().xy());
        let centre = self.centre_of(key);
        let cell = self.cells.entry(key).or_default();
        cell.prior = prior_at(p, &centre);
        let corners = p.extent.corners().map(|c| c.xy());
        let lo = corners
            .iter()
            .fold(Vec2::repeat(f64::INFINITY), |m, c| m.inf(c));
        let hi = corners
            .iter()
            .fold(Vec2::repeat(f64::NEG_INFINITY), |m, c| m.sup(c));
        cell.prior_box = Some([lo, hi]);
        cell.id = Some(p.id);
    }

    /// Take the line if it lies on a road (see the module's rule): clipped into cells.
    pub fn take(&mut self, line: &ExtractedLine, scan: &SurveyScan) -> bool {
        let s = along_line(line);
        let ends = lift_at(line, &scan.pose, &scan.extrinsics, &[0.0; 8], s);
        if !self.lies_on_road(&ends, scan) {
            return false;
        }
        self.lines += 1;
        for (key, t) in self.cells_crossed(&ends) {
            let sp = [s[0] + t[0] * (s[1] - s[0]), s[0] + t[1] * (s[1] - s[0])];
            let piece = self.piece(line, scan, sp, &self.centre_of(key));
            if (piece.ends[1] - piece.ends[0]).norm() >= self.params.min_piece_m {
                self.cells.entry(key).or_default().pieces.push(piece);
            }
        }
        true
    }

    fn lies_on_road(&self, ends: &[Vec3; 2], scan: &SurveyScan) -> bool {
        let u = ends[1] - ends[0];
        if u.norm() < 1e-3 {
            return false;
        }
        let scan_normal = scan.pose.q_g_i * (scan.extrinsics.q_i_l * Vec3::z());
        let p = &self.params;
        (u.z / u.norm()).abs() <= p.max_tilt_rad.sin()
            && scan_normal.z.abs() <= p.min_scan_tilt_rad.cos()
    }

    /// Each cell the segment's ground trace crosses, with the fractions `[t₀, t₁]` of it inside.
    fn cells_crossed(&self, ends: &[Vec3; 2]) -> Vec<((i64, i64), [f64; 2])> {
        let (a, b) = (ends[0].xy(), ends[1].xy());
        let (ka, kb) = (self.key_of(&a), self.key_of(&b));
        let mut out = Vec::new();
        for i in ka.0.min(kb.0)..=ka.0.max(kb.0) {
            for j in ka.1.min(kb.1)..=ka.1.max(kb.1) {
                let lo = Vec2::new(i as f64, j as f64) * self.params.cell_m;
                let hi = lo + Vec2::repeat(self.params.cell_m);
                if let Some(t) = clip(&a, &b, &lo, &hi) {
                    out.push(((i, j), t));
                }
            }
        }
        out
    }

    /// The piece of `line` between `s[0]` and `s[1]` along it.
    fn piece(&self, line: &ExtractedLine, scan: &SurveyScan, s: [f64; 2], centre: &Vec2) -> Piece {
        let at = |x: &[f64; 8]| lift_at(line, &scan.pose, &scan.extrinsics, x, s);
        let ends = at(&[0.0; 8]);
        let j = jacobian(|x| {
            let e = at(x);
            Vec2::new(e[0].z, e[1].z)
        });
        let (meas, jpose) = covariances(line, &scan.pose, &j);
        let row = |p: &Vec3| [1.0, p.x - centre.x, p.y - centre.y];
        let (r0, r1) = (row(&ends[0]), row(&ends[1]));
        // 0.1 mm added to each end: P_χ through two nearly dependent ends can be singular
        let r = meas + Mat2::identity() * 1e-8;
        let w = r.try_inverse().unwrap_or_else(Mat2::zeros);
        Piece {
            pass: scan.pass,
            h: Mat23::new(r0[0], r0[1], r0[2], r1[0], r1[1], r1[2]),
            z: Vec2::new(ends[0].z, ends[1].z),
            r,
            w,
            j: jpose,
            t_s: line.t_ns as f64 * 1e-9,
            ends: [ends[0].xy(), ends[1].xy()],
            used: true,
        }
    }

    fn key_of(&self, p: &Vec2) -> (i64, i64) {
        let c = self.params.cell_m;
        ((p.x / c).floor() as i64, (p.y / c).floor() as i64)
    }

    fn centre_of(&self, key: (i64, i64)) -> Vec2 {
        cell_centre(key, self.params.cell_m)
    }

    /// The accepted road planes; a cell keeps the id it was first given (`next_id` counts on).
    pub fn planes(&mut self, next_id: &mut u32) -> (Vec<Plane>, RoadSummary) {
        let mut summary = RoadSummary {
            lines: self.lines,
            cells: self.cells.len(),
            ..RoadSummary::default()
        };
        let mut out = Vec::new();
        let (params, cell_m, tau_s) = (self.params, self.params.cell_m, self.tau_s);
        for (key, cell) in self.cells.iter_mut() {
            summary.pieces += cell.pieces.len();
            let centre = cell_centre(*key, cell_m);
            let fit = match robust_fit(cell, &params, tau_s) {
                Ok(f) => f,
                Err(why) => {
                    *summary.rejected.entry(why).or_default() += 1;
                    continue;
                }
            };
            summary.outliers += cell.pieces.iter().filter(|p| !p.used).count();
            let id = *cell.id.get_or_insert_with(|| {
                *next_id += 1;
                *next_id - 1
            });
            let bounds = [
                centre.add_scalar(-0.5 * cell_m),
                centre.add_scalar(0.5 * cell_m),
            ];
            if let Some(p) = to_plane(cell, &fit, id, &centre, bounds, params.pad_m) {
                summary.area_m2 += p.extent.u.norm() * p.extent.v.norm();
                out.push(p);
            }
        }
        summary.planes = out.len();
        (out, summary)
    }
}

fn cell_centre(key: (i64, i64), cell_m: f64) -> Vec2 {
    (Vec2::new(key.0 as f64, key.1 as f64) + Vec2::repeat(0.5)) * cell_m
}

/// The fraction `[t₀, t₁]` of `a → b` inside the box `[lo, hi]` (Liang–Barsky), if any.
fn clip(a: &Vec2, b: &Vec2, lo: &Vec2, hi: &Vec2) -> Option<[f64; 2]> {
    let d = b - a;
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for k in 0..2 {
        if d[k].abs() < 1e-12 {
            if a[k] < lo[k] || a[k] >= hi[k] {
                return None;
            }
            continue;
        }
        let (u, v) = ((lo[k] - a[k]) / d[k], (hi[k] - a[k]) / d[k]);
        t0 = t0.max(u.min(v));
        t1 = t1.min(u.max(v));
    }
    (t1 > t0).then_some([t0, t1])
}

/// Fit, removing the worst piece while it is an outlier; then the cell's rules.
fn robust_fit(cell: &mut Cell, p: &RoadParams, tau_s: Option<f64>) -> Result<Fit, RoadRejection> {
    cell.pieces.iter_mut().for_each(|q| q.used = true);
    loop {
        let used = cell.pieces.iter().filter(|q| q.used).count();
        if used < p.min_lines && cell.prior.is_none() {
            return Err(RoadRejection::FewLines);
        }
        let f = fit(cell, tau_s).ok_or(RoadRejection::Undetermined)?;
        match f.worst {
            Some((k, q)) if q > p.outlier_chi2 => cell.pieces[k].used = false,
            _ => return judge(f, p),
        }
    }
}

fn judge(f: Fit, p: &RoadParams) -> Result<Fit, RoadRejection> {
    if !(f.sigma_normal() <= p.max_sigma_normal_rad) {
        return Err(RoadRejection::Undetermined);
    }
    if f.x[1].hypot(f.x[2]) > p.max_tilt_rad.tan() {
        return Err(RoadRejection::Steep);
    }
    if f.chi2 / f.dof.max(1) as f64 > p.max_chi2_per_dof {
        return Err(RoadRejection::Inconsistent);
    }
    Ok(f)
}

/// How far the pieces are from one plane, in units of their joint covariance: the minimum over
/// `x` of `Σ_pass r_pᵀ S_p⁻¹ r_p` (+ the prior's), `S_p` a pass's pieces' covariance with their
/// shared pose error (`R_k δ_kl + ρ_kl J_k J_lᵀ`). A pose error explains a common shift of a
/// pass's pieces, not a road that bends inside the cell, which the pieces' own
/// `R + J Jᵀ` would let pass.
fn planarity_chi2(
    used: &[(usize, &Piece)],
    tau_s: Option<f64>,
    prior: Option<(Vec3, Mat3)>,
) -> Option<f64> {
    let (mut lam, mut eta, mut zz) = (Mat3::zeros(), Vec3::zeros(), 0.0);
    for qs in by_pass(used).values() {
        let (h, z, s) = stacked(qs, tau_s);
        let si = s.cholesky()?.inverse();
        let hs = h.transpose() * &si;
        lam += &hs * &h;
        eta += &hs * &z;
        zz += (z.transpose() * &si * &z)[0];
    }
    if let Some((x0, i0)) = prior {
        lam += i0;
        eta += i0 * x0;
        zz += (x0.transpose() * i0 * x0)[0];
    }
    let x = lam.try_inverse()? * eta;
    Some(zz - (x.transpose() * eta)[0])
}

/// A pass's pieces stacked: `H`, `z` and their covariance `S`.
fn stacked(qs: &[&Piece], tau_s: Option<f64>) -> (DMatrix<f64>, DVector<f64>, DMatrix<f64>) {
    let n = 2 * qs.len();
    let (mut h, mut z, mut s) = (
        DMatrix::zeros(n, 3),
        DVector::zeros(n),
        DMatrix::zeros(n, n),
    );
    for (a, qa) in qs.iter().enumerate() {
        h.fixed_view_mut::<2, 3>(2 * a, 0).copy_from(&qa.h);
        z.fixed_rows_mut::<2>(2 * a).copy_from(&qa.z);
        for (b, qb) in qs.iter().enumerate() {
            let mut block = qa.j * qb.j.transpose() * pose_correlation(tau_s, qa, qb);
            if a == b {
                block += qa.r;
            }
            s.fixed_view_mut::<2, 2>(2 * a, 2 * b).copy_from(&block);
        }
    }
    (h, z, s)
}

/// The weighted least-squares plane over the used pieces (weights from P_χ, and the prior's
/// information), its covariance exact under the pose-error model: `Λ⁻¹ + Λ⁻¹ T Λ⁻¹` with
/// `T = Σ_pass Σ_kl ρ(t_k − t_l) B_k B_lᵀ`, `B_k = H_kᵀ W_k J_k`. Estimating the pose error
/// from the road instead (as a nuisance) trusts the model too far: through a turn the lines'
/// geometry pins it, and a reference error that drifts over those seconds makes the slope
/// overconfident (measured: slope NEES 21 on a corner cell).
fn fit(cell: &Cell, tau_s: Option<f64>) -> Option<Fit> {
    let used: Vec<(usize, &Piece)> = cell
        .pieces
        .iter()
        .enumerate()
        .filter(|(_, q)| q.used)
        .collect();
    let (mut lam, mut eta) = (Mat3::zeros(), Vec3::zeros());
    for (_, q) in &used {
        let ht = q.h.transpose() * q.w;
        lam += ht * q.h;
        eta += ht * q.z;
    }
    let prior_info = cell
        .prior
        .and_then(|(x0, c0)| Some((x0, c0.try_inverse()?)));
    if let Some((x0, i0)) = prior_info {
        lam += i0;
        eta += i0 * x0;
    }
    let li = lam.try_inverse()?;
    let x = li * eta;
    let cov = li + li * pose_term(&used, tau_s) * li;
    let mut worst = None;
    for (k, q) in &used {
        let r = q.z - q.h * x;
        let s = q.r + q.j * q.j.transpose() + q.h * cov * q.h.transpose();
        let c = (r.transpose() * s.try_inverse()? * r)[0];
        if worst.is_none_or(|(_, w)| c > w) {
            worst = Some((*k, c));
        }
    }
    let dof = (2 * used.len()).saturating_sub(3) + if prior_info.is_some() { 3 } else { 0 };
    let chi2 = planarity_chi2(&used, tau_s, prior_info)?;
    Some(Fit {
        x,
        cov,
        chi2,
        dof,
        worst,
    })
}

/// `T = Σ_pass Σ_kl ρ(t_k − t_l) B_k B_lᵀ`: a pass's pieces share their pose error, as the
/// reference states its correlation time (`ρ = exp(−|Δt|/τ)`), or wholly when it states none.
fn pose_term(used: &[(usize, &Piece)], tau_s: Option<f64>) -> Mat3 {
    let mut t = Mat3::zeros();
    for qs in by_pass(used).values() {
        let bs: Vec<Mat36> = qs.iter().map(|q| q.h.transpose() * q.w * q.j).collect();
        match tau_s {
            None => {
                let sum: Mat36 = bs.iter().sum();
                t += sum * sum.transpose();
            }
            Some(_) => {
                for (qa, ba) in qs.iter().zip(&bs) {
                    for (qb, bb) in qs.iter().zip(&bs) {
                        t += ba * bb.transpose() * pose_correlation(tau_s, qa, qb);
                    }
                }
            }
        }
    }
    t
}

/// The used pieces by pass (passes' pose errors are independent).
fn by_pass<'a>(used: &[(usize, &'a Piece)]) -> BTreeMap<u32, Vec<&'a Piece>> {
    let mut out: BTreeMap<u32, Vec<&Piece>> = BTreeMap::new();
    used.iter()
        .for_each(|(_, q)| out.entry(q.pass).or_default().push(q));
    out
}

/// The correlation of two pieces' pose errors (one pass): `exp(−|Δt|/τ)`, or 1 with no τ.
fn pose_correlation(tau_s: Option<f64>, a: &Piece, b: &Piece) -> f64 {
    tau_s.map_or(1.0, |tau| (-(a.t_s - b.t_s).abs() / tau).exp())
}

/// An existing plane's `(h, g_n, g_e)` at `centre` and their covariance (σ_d along the normal
/// at its pivot, σ_normal per slope axis).
fn prior_at(p: &Plane, centre: &Vec2) -> Option<(Vec3, Mat3)> {
    let n = p.normal;
    if n.z.abs() < 1e-6 {
        return None;
    }
    let (gn, ge) = (-n.x / n.z, -n.y / n.z);
    let pivot = p.pivot();
    let h = pivot.z + gn * (centre.x - pivot.x) + ge * (centre.y - pivot.y);
    let s_h = p.sigma_d / n.z.abs();
    let s_g = p.sigma_normal / (n.z * n.z);
    let at_pivot = Mat3::from_diagonal(&Vec3::new(s_h * s_h, s_g * s_g, s_g * s_g));
    let j = Mat3::new(
        1.0,
        centre.x - pivot.x,
        centre.y - pivot.y,
        0.0,
        1.0,
        0.0,
        0.0,
        0.0,
        1.0,
    );
    Some((
        Vec3::new(h, gn, ge),
        j * at_pivot.map(|v| v.max(1e-12)) * j.transpose(),
    ))
}

/// The cell's plane: extent the used pieces' bounding box widened by `pad_m` (within the cell)
/// on the fitted plane, σ_d of the height at the extent's centre along the normal, σ_normal the larger slope
/// axis's 1σ.
fn to_plane(
    cell: &Cell,
    f: &Fit,
    id: u32,
    centre: &Vec2,
    cell_box: [Vec2; 2],
    pad_m: f64,
) -> Option<Plane> {
    let used = || cell.pieces.iter().filter(|q| q.used).flat_map(|q| q.ends);
    let mut lo = used()
        .fold(Vec2::repeat(f64::INFINITY), |m, e| m.inf(&e))
        .add_scalar(-pad_m);
    let mut hi = used()
        .fold(Vec2::repeat(f64::NEG_INFINITY), |m, e| m.sup(&e))
        .add_scalar(pad_m);
    if let Some([plo, phi]) = cell.prior_box {
        lo = lo.inf(&plo);
        hi = hi.sup(&phi);
    }
    let (lo, hi) = (lo.sup(&cell_box[0]), hi.inf(&cell_box[1]));
    let down = |q: &Vec2| f.x[0] + f.x[1] * (q.x - centre.x) + f.x[2] * (q.y - centre.y);
    let on = |q: Vec2| Vec3::new(q.x, q.y, down(&q));
    let origin = on(lo);
    let u = on(Vec2::new(hi.x, lo.y)) - origin;
    let v0 = on(Vec2::new(lo.x, hi.y)) - origin;
    let v = v0 - u * (u.dot(&v0) / u.norm_squared().max(1e-12));
    let mut normal = Vec3::new(-f.x[1], -f.x[2], 1.0).normalize();
    let mut d = normal.dot(&origin);
    if d < 0.0 {
        normal = -normal;
        d = -d;
    }
    let mid = (lo + hi) * 0.5;
    let j = Vec3::new(1.0, mid.x - centre.x, mid.y - centre.y);
    let var_h = (j.transpose() * f.cov * j)[0].max(0.0);
    let plane = Plane {
        id,
        normal,
        d,
        extent: Rect { origin, u, v },
        sigma_d: var_h.sqrt() * normal.z.abs(),
        sigma_normal: f.sigma_normal(),
        vertical: false,
    };
    plane.validate().ok().map(|_| plane)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::{from_yaw_pitch_roll, Quat};
    use crate::fusion::plane_line::{predict, Extrinsics};
    use crate::map::build::{BuildParams, MapBuilder, ReferencePose};
    use nalgebra::Matrix2;

    /// A rear scanner pitched 20° down (the `urban-canyon-road` layout) and a level one.
    fn scanner(pitch_deg: f64) -> Extrinsics {
        Extrinsics {
            q_i_l: from_yaw_pitch_roll(std::f64::consts::PI, pitch_deg.to_radians(), 0.0),
            p_i_l: Vec3::new(-1.0, 0.0, -0.3),
        }
    }

    fn pose(n: f64, e: f64, q: Quat) -> ReferencePose {
        ReferencePose {
            p_g_i: Vec3::new(n, e, 0.0),
            q_g_i: q,
            sigma_p_m: Vec3::repeat(0.02),
            sigma_theta_rad: Vec3::repeat(1e-3),
        }
    }

    /// The line the plane `(π, d)` cuts in the scan plane (eqn 21), ±4 m about its foot.
    fn road_line(
        normal: &Vec3,
        d: f64,
        p: &ReferencePose,
        ext: &Extrinsics,
        t_ns: i64,
    ) -> Option<ExtractedLine> {
        let pr = predict(normal, d, &p.p_g_i, &p.q_g_i, ext)?;
        let (c, s) = (pr.phi.cos(), pr.phi.sin());
        let foot = [pr.rho * c, pr.rho * s];
        Some(ExtractedLine {
            t_ns,
            phi: pr.phi,
            rho: pr.rho,
            cov: Matrix2::new(1e-6, 0.0, 0.0, 1e-6),
            n_points: 80,
            endpoints: [
                [foot[0] + 4.0 * s, foot[1] - 4.0 * c],
                [foot[0] - 4.0 * s, foot[1] + 4.0 * c],
            ],
            rms_m: 0.0,
            chi2_per_dof: 1.0,
            iterations: 1,
        })
    }

    /// A road at 1.8 m below the IMU climbing 3% northward and 1% eastward, driven north.
    fn road() -> (Vec3, f64) {
        let n = Vec3::new(-0.03, -0.01, 1.0).normalize();
        (n, n.dot(&Vec3::new(0.0, 0.0, 1.8)))
    }

    fn survey(b: &mut MapBuilder, ext: &Extrinsics, pass: u32, from_n: f64) {
        let (normal, d) = road();
        for k in 0..40 {
            let (n, e) = (from_n + 0.5 * k as f64, 5.0);
            let down = (d - normal.x * n - normal.y * e) / normal.z - 1.8;
            let q = from_yaw_pitch_roll(0.0, (0.03f64).atan(), -(0.01f64).atan());
            let mut p = pose(n, e, q);
            p.p_g_i.z = down;
            let lines: Vec<ExtractedLine> = road_line(&normal, d, &p, ext, k * 100_000_000)
                .into_iter()
                .collect();
            b.add_scan(&SurveyScan {
                pass,
                pose: p,
                extrinsics: *ext,
                range_max_m: 30.0,
                lines: &lines,
            });
        }
    }

    /// Exact lines on a graded road give its plane exactly (normal, offset), a vertical flag off,
    /// no façade from them; the same lines from a level scanner are not taken as road.
    #[test]
    fn road_lines_from_a_tilted_scanner_give_the_road_plane() {
        let mut b = MapBuilder::new(BuildParams::default());
        survey(&mut b, &scanner(-20.0), 0, 1.0);
        let (planes, summary) = b.planes();
        let (normal, d) = road();
        assert!(summary.road.planes >= 1, "{summary:?}");
        assert_eq!(
            summary.planes, summary.road.planes,
            "no façade from road lines"
        );
        for p in &planes {
            assert!(!p.vertical && p.validate().is_ok());
            assert!(p.normal.angle(&normal) < 1e-6, "normal {:?}", p.normal);
            assert!((p.d - d).abs() < 1e-6, "d {} vs {d}", p.d);
            assert!(p.sigma_d > 0.0 && p.sigma_normal > 0.0);
        }
        let mut level = RoadBuilder::new(RoadParams::default(), None);
        let (normal, d) = road();
        let p = pose(0.0, 0.0, Quat::identity());
        let ext = scanner(-2.0);
        let l = road_line(&normal, d, &p, &ext, 0).expect("a 2° scan plane meets the road");
        {
            let scan = SurveyScan {
                pass: 0,
                pose: p,
                extrinsics: ext,
                range_max_m: 80.0,
                lines: &[],
            };
            assert!(
                !level.take(&l, &scan),
                "a level scanner's line is not a road's"
            );
        }
    }

    /// The pose's error shared by a pass: 1σ of the height is at least the reference's down 1σ
    /// (it cannot average out within a pass), and two passes bring it down by about √2.
    #[test]
    fn a_pass_shares_its_pose_error_and_passes_combine() {
        let ext = scanner(-20.0);
        let mut one = MapBuilder::new(BuildParams::default());
        survey(&mut one, &ext, 0, 1.0);
        let mut two = one.clone();
        survey(&mut two, &ext, 1, 1.0);
        let (a, b) = (one.planes().0, two.planes().0);
        let sa = a.iter().map(|p| p.sigma_d).fold(f64::INFINITY, f64::min);
        let sb = b.iter().map(|p| p.sigma_d).fold(f64::INFINITY, f64::min);
        assert!((0.0199..0.03).contains(&sa), "one pass σ_d {sa}");
        assert!(
            (sa / sb - 2f64.sqrt()).abs() < 0.1,
            "two passes {sb} vs {sa}"
        );
    }

    /// Refining keeps a road plane's id (a non-vertical prior is no longer dropped), and a
    /// piece far off the plane (a car's side) is removed as an outlier.
    #[test]
    fn refine_keeps_road_ids_and_outliers_are_removed() {
        let ext = scanner(-20.0);
        let mut b = MapBuilder::new(BuildParams::default());
        survey(&mut b, &ext, 0, 1.0);
        let (first, _) = b.planes();
        let mut again = MapBuilder::from_planes(BuildParams::default(), &first);
        survey(&mut again, &ext, 1, 1.0);
        // a line 0.5 m above the road (a parked car's side seen across), from a pose on it
        let (normal, d) = road();
        let mut p = pose(5.0, 5.0, Quat::identity());
        p.p_g_i.z = (d - normal.x * 5.0 - normal.y * 5.0) / normal.z - 1.8;
        let raised: Vec<ExtractedLine> = road_line(&normal, d - 0.5 * normal.z, &p, &ext, 9)
            .into_iter()
            .collect();
        assert_eq!(raised.len(), 1);
        let scan = SurveyScan {
            pass: 1,
            pose: p,
            extrinsics: ext,
            range_max_m: 30.0,
            lines: &raised,
        };
        again.add_scan(&scan);
        let (second, summary) = again.planes();
        let ids = |v: &[Plane]| v.iter().map(|p| p.id).collect::<Vec<_>>();
        assert_eq!(ids(&first), ids(&second));
        assert!(summary.road.outliers >= 1, "{summary:?}");
        for p in &second {
            assert!(p.normal.angle(&normal) < 1e-6 && (p.d - d).abs() < 1e-6);
        }
    }
}
