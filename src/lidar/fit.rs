//! Line fitting by the paper's iterative weighted least squares (eqns 22–33).
//!
//! The line `α x + β y = 1` (eqn 28) is fitted to points given as index ranges into [`Points`].
//! Each weighted solve of eqn 29 is a QR factorization of the whitened design matrix
//! `P_nL^{-1/2} A` by two-pass Gram–Schmidt with column pivoting: the second column is
//! orthogonalized against the first point by point, so nothing cancels as in the normal equations.
//! `P_η = (RᵀR)⁻¹` (eqns 33–36) falls out of the triangular factor.

pub(super) use super::pair::F2;
use super::scan::Points;
use crate::conventions::wrap_angle;
use nalgebra::{Matrix2, Vector2};

/// The range/bearing noise of eqn 22: σ_R(r) ([`RangeSigma`]), σ_θ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamNoise {
    pub range: RangeSigma,
    pub sigma_angle: f64,
}

impl BeamNoise {
    /// The same σ_R at every range.
    pub fn uniform(sigma_range: f64, sigma_angle: f64) -> Self {
        Self {
            range: RangeSigma::steps([sigma_range; super::noise::BINS]),
            sigma_angle,
        }
    }

    /// σ_R at range `r`.
    #[inline]
    pub fn sigma_range_at(&self, r: f64) -> f64 {
        self.range.at(r)
    }

    /// Variance of a point's distance to a line of unit normal at angle `phi` (eqn 25):
    /// `P_rl = σ_R² (N·u)² + σ_θ² R² (N·u⊥)²`, `u = [cos θ, sin θ]`.
    #[inline]
    pub fn distance_variance(&self, cphi: f64, sphi: f64, c: f64, s: f64, r: f64) -> f64 {
        let along = cphi * c + sphi * s; // N·u
        let across = -cphi * s + sphi * c; // N·u⊥
        let sr = self.range.at(r);
        sr * sr * along * along
            + self.sigma_angle * self.sigma_angle * r * r * across * across
            + 1e-12
    }

    /// The table [`super::scan::to_points`] stores each point's noise terms from, once per
    /// scan (the noise may be learned between scans).
    pub fn point_terms(&self) -> NoiseTerms {
        NoiseTerms {
            range: self.range,
            sa2: self.sigma_angle * self.sigma_angle,
        }
    }
}

/// σ_R(r) = c + m r, `(c, m)` per range octave ([`super::noise::bin_of`]): a step per octave
/// (learned across scans) or one line (a scan's own).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeSigma {
    piece: [(f64, f64); super::noise::BINS],
}

impl RangeSigma {
    /// Smallest σ_R: keeps every weight of eqn 29 finite.
    const FLOOR: f64 = 1e-6;

    /// σ_R constant within each octave.
    pub fn steps(sigma: [f64; super::noise::BINS]) -> Self {
        Self {
            piece: sigma.map(|s| (s, 0.0)),
        }
    }

    /// σ_R = c + m r at every range.
    pub fn linear(c: f64, m: f64) -> Self {
        Self::pieces([(c, m); super::noise::BINS])
    }

    /// σ_R = c + m r with `(c, m)` of each octave.
    pub fn pieces(piece: [(f64, f64); super::noise::BINS]) -> Self {
        Self { piece }
    }

    /// σ_R at range `r`.
    #[inline]
    pub fn at(&self, r: f64) -> f64 {
        let (c, m) = self.piece[super::noise::bin_of(r)];
        (c + m * r).max(Self::FLOOR)
    }

    /// The σ_R of every finite range when it is one constant (a configured σ_R): then
    /// `c + m r` is `c + 0` = `c` at any finite `r`, and [`Self::at`] gives these bits.
    fn constant(&self) -> Option<f64> {
        let (c, _) = self.piece[0];
        let same = self.piece.iter().all(|&p| p == (c, 0.0));
        same.then(|| c.max(Self::FLOOR))
    }
}

/// A point's terms of eqn 22 by range octave: with them stored per point, every pass over the
/// points (breakpoints, splitting, each weighted solve of eqn 29) evaluates eqn 25 by
/// [`point_distance_variance`] without the octave lookup, and the breakpoints without a square
/// root. The products are formed in the order of [`BeamNoise::distance_variance`] and
/// [`BeamNoise::sigma_range_at`], so both give the same bits.
#[derive(Debug, Clone, Copy)]
pub struct NoiseTerms {
    range: RangeSigma,
    sa2: f64,
}

/// One point's [`NoiseTerms`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointTerms {
    /// σ_R²(R).
    pub var_range: f64,
    /// σ_R(R).
    pub sigma_range: f64,
    /// σ_θ² R².
    pub var_bearing: f64,
}

impl NoiseTerms {
    #[inline]
    pub fn at(&self, r: f64) -> PointTerms {
        let sigma_range = self.range.at(r);
        PointTerms {
            var_range: sigma_range * sigma_range,
            sigma_range,
            var_bearing: self.sa2 * r * r,
        }
    }

    /// [`Self::at`] of every (finite) range of `r`, column by column: each column is one
    /// simple loop, and a constant σ_R (the configured one) is no per-point lookup at all.
    pub fn fill(
        &self,
        r: &[f64],
        var_range: &mut [f64],
        sigma_range: &mut [f64],
        var_bearing: &mut [f64],
    ) {
        for (vb, &r) in var_bearing.iter_mut().zip(r) {
            *vb = self.sa2 * r * r;
        }
        if let Some(sigma) = self.range.constant() {
            sigma_range[..r.len()].fill(sigma);
            var_range[..r.len()].fill(sigma * sigma);
            return;
        }
        for ((vr, sd), &r) in var_range.iter_mut().zip(sigma_range.iter_mut()).zip(r) {
            *sd = self.range.at(r);
            *vr = *sd * *sd;
        }
    }
}

/// [`point_distance_variance`] of two points at once: the same operations in the same order.
#[inline(always)]
pub(super) fn pair_distance_variance(cphi: f64, sphi: f64, c: F2, s: F2, vr: F2, vb: F2) -> F2 {
    let (cp, sp) = (F2::splat(cphi), F2::splat(sphi));
    let along = cp * c + sp * s; // N·u
    let across = F2::splat(-cphi) * s + sp * c; // N·u⊥
    vr * along * along + vb * across * across + F2::splat(1e-12)
}

/// [`BeamNoise::distance_variance`] (eqn 25) of a point from its stored terms (`var_range`,
/// `var_bearing` of [`Points`], from [`NoiseTerms`]), bit for bit.
#[inline]
pub fn point_distance_variance(cphi: f64, sphi: f64, c: f64, s: f64, vr: f64, vb: f64) -> f64 {
    let along = cphi * c + sphi * s; // N·u
    let across = -cphi * s + sphi * c; // N·u⊥
    vr * along * along + vb * across * across + 1e-12
}

/// A fitted line χ = [φ ρ]ᵀ with its covariance P_χ (eqn 32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    pub phi: f64,
    pub rho: f64,
    pub cov: Matrix2<f64>,
    pub n: usize,
    /// `Σ r_li² / P_rli` at the solution (χ² with n − 2 degrees of freedom under the noise model).
    pub chi2: f64,
    /// RMS of the point-to-line distances (m).
    pub rms_m: f64,
    /// Weighted solves until `‖χᵏ − χᵏ⁻¹‖ ≤ δ_c` (Steps 1–3); 0 for a [`combine`]d estimate.
    pub iterations: u32,
    /// Unweighted sums of the points (for RMS and for merging without another pass).
    pub plain: Sums,
    /// Sums weighted by `1/P_rl` at the solution's last linearization (for merging).
    pub info: Sums,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FitError {
    TooFewPoints,
    /// The points are (nearly) collinear with the sensor origin: α, β blow up (eqn 28).
    NearOrigin,
    NotConverged,
}

#[derive(Debug, Clone, Copy)]
pub struct FitConfig {
    pub tolerance: f64,
    pub max_iterations: u32,
    pub min_rho: f64,
}

/// Weighted sums over the points of `ranges`: the Gram matrix of the whitened design matrix
/// `W^{1/2} A` and its products with `W^{1/2} b` (b = 1, eqn 29). Additive over point sets.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct Sums {
    pub sw: f64,
    pub sx: f64,
    pub sy: f64,
    pub sxx: f64,
    pub sxy: f64,
    pub syy: f64,
}

impl Sums {
    pub fn add(&self, o: &Sums) -> Sums {
        Sums {
            sw: self.sw + o.sw,
            sx: self.sx + o.sx,
            sy: self.sy + o.sy,
            sxx: self.sxx + o.sxx,
            sxy: self.sxy + o.sxy,
            syy: self.syy + o.syy,
        }
    }

    fn scaled(&self, k: f64) -> Sums {
        Sums {
            sw: self.sw * k,
            sx: self.sx * k,
            sy: self.sy * k,
            sxx: self.sxx * k,
            sxy: self.sxy * k,
            syy: self.syy * k,
        }
    }

    /// `Σ w (ηᵀp − 1)²` for the weights these sums were taken with.
    fn residual(&self, e: &Vector2<f64>) -> f64 {
        e.x * e.x * self.sxx + 2.0 * e.x * e.y * self.sxy + e.y * e.y * self.syy
            - 2.0 * (e.x * self.sx + e.y * self.sy)
            + self.sw
    }
}

/// Weights of eqn 29: `w_i = 1/P_nL,i = ρ² / P_rl,i` from the line `(φ, ρ)` (eqns 24–25), or unit
/// weights (`None`) for the initialization.
#[derive(Debug, Clone, Copy)]
struct Weighting {
    line: Option<LineWeight>,
}

impl Weighting {
    fn new(line: Option<(f64, f64)>) -> Self {
        Self {
            line: line.map(|(phi, rho)| {
                let (sp, cp) = phi.sin_cos();
                LineWeight {
                    sp,
                    cp,
                    rho2: rho * rho,
                }
            }),
        }
    }

    /// The weight of point `i`.
    #[inline]
    fn weight(&self, pts: &Points, i: usize) -> f64 {
        let (c, s, vr, vb) = (pts.cos[i], pts.sin[i], pts.var_range[i], pts.var_bearing[i]);
        self.line.map_or(1.0, |l| l.one(c, s, vr, vb))
    }
}

/// A point's weight in [`weighted_sums`], one point or two lanes at a time.
trait PointWeight {
    fn one(&self, c: f64, s: f64, vr: f64, vb: f64) -> f64;
    fn pair(&self, c: F2, s: F2, vr: F2, vb: F2) -> F2;
}

/// The unit weights of the initialization (ordinary least squares).
struct UnitWeight;

impl PointWeight for UnitWeight {
    #[inline(always)]
    fn one(&self, _: f64, _: f64, _: f64, _: f64) -> f64 {
        1.0
    }
    #[inline(always)]
    fn pair(&self, _: F2, _: F2, _: F2, _: F2) -> F2 {
        F2::splat(1.0)
    }
}

/// `ρ² / P_rl` (eqns 24–25) from the line `(φ, ρ)` as `sin φ`, `cos φ`, `ρ²`.
#[derive(Debug, Default, Clone, Copy)]
struct LineWeight {
    sp: f64,
    cp: f64,
    rho2: f64,
}

#[cfg(target_arch = "x86_64")]
impl LineWeight {
    /// [`PointWeight::pair`] of four points: the same operations in the same order.
    #[inline]
    #[target_feature(enable = "avx")]
    fn quad(
        &self,
        c: super::quad::F4,
        s: super::quad::F4,
        vr: super::quad::F4,
        vb: super::quad::F4,
    ) -> super::quad::F4 {
        let var = quad_distance_variance(self.cp, self.sp, c, s, vr, vb);
        super::quad::F4::splat(self.rho2).div(var)
    }
}

/// [`point_distance_variance`] of four points at once: the same operations in the same order.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx")]
pub(super) fn quad_distance_variance(
    cphi: f64,
    sphi: f64,
    c: super::quad::F4,
    s: super::quad::F4,
    vr: super::quad::F4,
    vb: super::quad::F4,
) -> super::quad::F4 {
    use super::quad::F4;
    let (cp, sp) = (F4::splat(cphi), F4::splat(sphi));
    let along = cp.mul(c).add(sp.mul(s)); // N·u
    let across = F4::splat(-cphi).mul(s).add(sp.mul(c)); // N·u⊥
    let var = vr.mul(along).mul(along).add(vb.mul(across).mul(across));
    var.add(F4::splat(1e-12))
}

impl PointWeight for LineWeight {
    #[inline(always)]
    fn one(&self, c: f64, s: f64, vr: f64, vb: f64) -> f64 {
        self.rho2 / point_distance_variance(self.cp, self.sp, c, s, vr, vb)
    }

    #[inline(always)]
    fn pair(&self, c: F2, s: F2, vr: F2, vb: F2) -> F2 {
        F2::splat(self.rho2) / pair_distance_variance(self.cp, self.sp, c, s, vr, vb)
    }
}

/// Lanes of [`weighted_sums`]: interleaved accumulators keep the pass throughput-bound rather
/// than bound by the latency of one chain of additions. Two pairs of lanes.
const LANES: usize = 4;

/// Accumulators of [`weighted_sums`]: `[sw, sx, sy, sxx, sxy, syy]`, lanes `2h, 2h + 1` in `[h]`.
type Lanes = [[F2; 2]; 6];

/// Add points `(x, y)` with weights `w` to the lane pair `h` of `acc`.
#[inline(always)]
fn accumulate(acc: &mut Lanes, h: usize, w: F2, x: F2, y: F2) {
    let (wx, wy) = (w * x, w * y);
    acc[0][h] += w;
    acc[1][h] += wx;
    acc[2][h] += wy;
    acc[3][h] += wx * x;
    acc[4][h] += wx * y;
    acc[5][h] += wy * y;
}

/// The same sums in one chain, for the points after the last whole group of [`LANES`].
#[inline(always)]
fn accumulate_tail(t: &mut Sums, w: f64, x: f64, y: f64) {
    t.sw += w;
    t.sx += w * x;
    t.sy += w * y;
    t.sxx += w * x * x;
    t.sxy += w * x * y;
    t.syy += w * y * y;
}

/// One pass over the points: the weighted sums (Gram matrix of eqn 29). Point `k·LANES + l` of
/// each range goes to lane `l`, the remainder of each range to one tail chain; the lanes are
/// added up at the end. The point arrays are walked in fixed groups of [`LANES`], so the loop
/// carries no index checks and each pair of lanes is one packed operation.
#[inline(always)]
fn weighted_sums<'p>(pts: &'p Points, ranges: &[(u32, u32)], wt: &impl PointWeight) -> Sums {
    let mut acc: Lanes = [[F2::default(); 2]; 6];
    let mut tail = Sums::default();
    for &(a, b) in ranges {
        let (a, b) = (a as usize, b as usize);
        let whole = a + (b - a) / LANES * LANES;
        let groups = |v: &'p [f64]| v[a..whole].chunks_exact(LANES);
        let (gx, gy, gc, gs) = (
            groups(&pts.x),
            groups(&pts.y),
            groups(&pts.cos),
            groups(&pts.sin),
        );
        let (gr, gb) = (groups(&pts.var_range), groups(&pts.var_bearing));
        for (((((x, y), c), s), vr), vb) in gx.zip(gy).zip(gc).zip(gs).zip(gr).zip(gb) {
            for h in 0..2 {
                let w = wt.pair(F2::at(c, h), F2::at(s, h), F2::at(vr, h), F2::at(vb, h));
                accumulate(&mut acc, h, w, F2::at(x, h), F2::at(y, h));
            }
        }
        for i in whole..b {
            let w = wt.one(pts.cos[i], pts.sin[i], pts.var_range[i], pts.var_bearing[i]);
            accumulate_tail(&mut tail, w, pts.x[i], pts.y[i]);
        }
    }
    let sum = |k: usize| {
        let [[l0, l1], [l2, l3]] = acc[k].map(F2::lanes);
        [l0, l1, l2, l3].iter().sum::<f64>()
    };
    lanes_plus_tail(sum, &tail)
}

/// The sums `[sw, sx, sy, sxx, sxy, syy]` of the lanes (`lane_sum(k)`, each added up in lane
/// order), plus the tail's.
#[inline(always)]
fn lanes_plus_tail(lane_sum: impl Fn(usize) -> f64, tail: &Sums) -> Sums {
    Sums {
        sw: lane_sum(0) + tail.sw,
        sx: lane_sum(1) + tail.sx,
        sy: lane_sum(2) + tail.sy,
        sxx: lane_sum(3) + tail.sxx,
        sxy: lane_sum(4) + tail.sxy,
        syy: lane_sum(5) + tail.syy,
    }
}

/// [`weighted_sums`] with the weights of `wt`: a division-free pass for unit weights, and the
/// four lanes in one register ([`weighted_sums_quad`]) where the CPU has AVX (same bits).
fn sums_for(pts: &Points, ranges: &[(u32, u32)], wt: &Weighting) -> Sums {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX, just detected
        return unsafe { sums_for_avx(pts, ranges, wt) };
    }
    sums_for_baseline(pts, ranges, wt)
}

/// [`weighted_sums`] with the weights of `wt`, on the baseline target.
fn sums_for_baseline(pts: &Points, ranges: &[(u32, u32)], wt: &Weighting) -> Sums {
    match &wt.line {
        Some(line) => weighted_sums(pts, ranges, line),
        None => weighted_sums(pts, ranges, &UnitWeight),
    }
}

/// [`sums_for`] on AVX: [`weighted_sums_quad`] with unit weights or those of the line.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn sums_for_avx(pts: &Points, ranges: &[(u32, u32)], wt: &Weighting) -> Sums {
    match &wt.line {
        Some(line) => weighted_sums_quad::<false>(pts, ranges, line),
        None => weighted_sums_quad::<true>(pts, ranges, &LineWeight::default()),
    }
}

/// [`weighted_sums`] with its four lanes in one AVX register ([`super::quad::F4`]): the same
/// operations on the same lanes, summed in the same order, so the same bits. `UNIT`: the unit
/// weights of the initialization, else those of `line`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn weighted_sums_quad<'p, const UNIT: bool>(
    pts: &'p Points,
    ranges: &[(u32, u32)],
    line: &LineWeight,
) -> Sums {
    use super::quad::F4;
    let mut acc = [F4::splat(0.0); 6];
    let mut tail = Sums::default();
    for &(a, b) in ranges {
        let (a, b) = (a as usize, b as usize);
        let whole = a + (b - a) / LANES * LANES;
        let g = |v: &'p [f64]| v[a..whole].as_chunks::<LANES>().0.iter();
        let columns = g(&pts.x)
            .zip(g(&pts.y))
            .zip(g(&pts.cos))
            .zip(g(&pts.sin))
            .zip(g(&pts.var_range))
            .zip(g(&pts.var_bearing));
        for (((((x, y), c), s), vr), vb) in columns {
            let [x, y, c, s, vr, vb] = [x, y, c, s, vr, vb].map(|v| F4::load(v));
            let w = if UNIT {
                F4::splat(1.0)
            } else {
                line.quad(c, s, vr, vb)
            };
            let (wx, wy) = (w.mul(x), w.mul(y));
            let terms = [w, wx, wy, wx.mul(x), wx.mul(y), wy.mul(y)];
            for (a, t) in acc.iter_mut().zip(terms) {
                *a = a.add(t);
            }
        }
        for i in whole..b {
            let (c, s, vr, vb) = (pts.cos[i], pts.sin[i], pts.var_range[i], pts.var_bearing[i]);
            let w = if UNIT { 1.0 } else { line.one(c, s, vr, vb) };
            accumulate_tail(&mut tail, w, pts.x[i], pts.y[i]);
        }
    }
    lanes_plus_tail(|k| acc[k].lanes().iter().sum::<f64>(), &tail)
}

/// The triangular factor R of the QR factorization of `W^{1/2} A` (column-pivoted), and η.
struct Solve {
    eta: Vector2<f64>,
    p_eta: Matrix2<f64>,
}

/// Solve eqn 29 for η. R comes from the Gram sums when that loses at most six of sixteen digits
/// (`r22² ≥ 10⁻⁶ s22`, true for every wall not seen nearly end-on); otherwise `refine` gives the
/// second column orthogonalized against the first point by point (two-pass Gram–Schmidt), so the
/// factor is the one an explicit QR would give. Without `refine`, such a system is refused.
fn solve_core(s: &Sums, refine: Option<&dyn Fn(bool, f64, f64) -> (f64, f64)>) -> Option<Solve> {
    // column pivoting: the larger column goes first
    let swap = s.syy > s.sxx;
    let (s11, s12, s22, s1b, s2b) = if swap {
        (s.syy, s.sxy, s.sxx, s.sy, s.sx)
    } else {
        (s.sxx, s.sxy, s.syy, s.sx, s.sy)
    };
    if !(s11 > 0.0 && s11.is_finite()) {
        return None;
    }
    let r11 = s11.sqrt();
    let r12 = s12 / r11;
    let z1 = s1b / r11;
    let mut r22sq = s22 - r12 * r12;
    let mut z2r = s2b - r12 * z1; // r22 · z2
    if r22sq < 1e-6 * s22 {
        (r22sq, z2r) = refine?(swap, s12 / s11, s1b / s11);
    }
    if !(r22sq > 1e-14 * s11) {
        return None;
    }
    let r22 = r22sq.sqrt();
    let e2 = z2r / r22sq;
    let e1 = (z1 - r12 * e2) / r11;
    // P_η = (RᵀR)⁻¹ = R⁻¹ R⁻ᵀ (eqns 33–36)
    let ri = Matrix2::new(1.0 / r11, -r12 / (r11 * r22), 0.0, 1.0 / r22);
    let p = ri * ri.transpose();
    Some(if swap {
        Solve {
            eta: Vector2::new(e2, e1),
            p_eta: Matrix2::new(p[(1, 1)], p[(0, 1)], p[(1, 0)], p[(0, 0)]),
        }
    } else {
        Solve {
            eta: Vector2::new(e1, e2),
            p_eta: p,
        }
    })
}

/// [`solve_core`] with the point-wise refinement over `ranges` weighted by `wt`.
fn solve(pts: &Points, ranges: &[(u32, u32)], s: &Sums, wt: &Weighting) -> Option<Solve> {
    let refine = |swap: bool, kx: f64, cb: f64| {
        let (c1, c2): (&[f64], &[f64]) = if swap {
            (&pts.y, &pts.x)
        } else {
            (&pts.x, &pts.y)
        };
        let (mut q, mut z) = (0.0, 0.0);
        for &(a, b) in ranges {
            for i in a as usize..b as usize {
                let w = wt.weight(pts, i);
                let u = c2[i] - kx * c1[i];
                q += w * u * u;
                z += w * u * (1.0 - cb * c1[i]);
            }
        }
        (q, z)
    };
    solve_core(s, Some(&refine))
}

/// [`solve_core`] by the Gram route only (for sums without their points).
fn solve_gram(s: &Sums) -> Option<Solve> {
    solve_core(s, None)
}

/// χ = h(η) of eqn 30, as the direction of the foot of the perpendicular.
fn h(eta: &Vector2<f64>) -> (f64, f64) {
    (eta.y.atan2(eta.x), 1.0 / eta.norm())
}

/// Fit a line to the points in `ranges` (eqns 28–33), starting from OLS (the paper's
/// initialization) or, when refitting merged pieces, from a known nearby line `init`. The
/// noise of eqn 22 is the one [`NoiseTerms`] stored in `pts`.
pub fn fit_line(
    pts: &Points,
    ranges: &[(u32, u32)],
    cfg: &FitConfig,
    init: Option<(f64, f64)>,
    plain: Option<Sums>,
) -> Result<LineFit, FitError> {
    let n: usize = ranges.iter().map(|&(s, e)| (e - s) as usize).sum();
    if n < 3 {
        return Err(FitError::TooFewPoints);
    }
    // Initialization: P_nL = I, ordinary least squares (AᵀA) η⁰ = Aᵀ b. Its unweighted sums also
    // give the RMS distance at the end.
    let unit = Weighting::new(None);
    let plain = plain.unwrap_or_else(|| sums_for(pts, ranges, &unit));
    let (mut phi, mut rho) = match init {
        Some(c) => c,
        None => h(&solve(pts, ranges, &plain, &unit)
            .ok_or(FitError::NearOrigin)?
            .eta),
    };
    let mut iterations = 0;
    let mut converged = false;
    let mut last: Option<(Solve, Sums, f64)> = None;
    while iterations < cfg.max_iterations {
        // Step 1: P_nL from χ^{k−1}, then re-solve eqn 29
        let wt = Weighting::new(Some((phi, rho)));
        let s = sums_for(pts, ranges, &wt);
        let sol = solve(pts, ranges, &s, &wt).ok_or(FitError::NearOrigin)?;
        // Step 2
        let (phi_k, rho_k) = h(&sol.eta);
        iterations += 1;
        let step = (wrap_angle(phi_k - phi).powi(2) + (rho_k - rho).powi(2)).sqrt();
        let rho_prev = rho;
        phi = phi_k;
        rho = rho_k;
        last = Some((sol, s, rho_prev));
        // Step 3
        if step <= cfg.tolerance {
            converged = true;
            break;
        }
        if !(rho.is_finite() && rho < 1e7) {
            return Err(FitError::NearOrigin);
        }
    }
    let Some((sol, s, rho_prev)) = last.filter(|_| converged) else {
        return Err(FitError::NotConverged);
    };
    if !(rho.is_finite() && rho >= cfg.min_rho) {
        return Err(FitError::NearOrigin);
    }
    // the weights were ρ_{k−1}² / P_rl: without the ρ² they are the information sums
    let info = s.scaled(1.0 / (rho_prev * rho_prev));
    finish(&sol, (phi, rho), &info, plain, n, iterations, cfg)
}

/// Eqns 31–32 and the residual statistics, from a solution, its line `h(η)` (eqn 30, which the
/// caller has already: an `atan2` and a norm not taken twice) and its sums.
fn finish(
    sol: &Solve,
    (phi, rho): (f64, f64),
    info: &Sums,
    plain: Sums,
    n: usize,
    iterations: u32,
    cfg: &FitConfig,
) -> Result<LineFit, FitError> {
    if !(rho.is_finite() && rho >= cfg.min_rho) {
        return Err(FitError::NearOrigin);
    }
    // eqn 31: Jacobian of h at η; eqn 32: P_χ = H P_η Hᵀ
    let (a, b) = (sol.eta.x, sol.eta.y);
    let q = a * a + b * b;
    let nrm3 = q * q.sqrt();
    let hj = Matrix2::new(-b / q, a / q, -a / nrm3, -b / nrm3);
    let mut cov = hj * sol.p_eta * hj.transpose();
    cov = (cov + cov.transpose()) * 0.5;
    // Σ r_l² / P_rl = ρ² Σ (1/P_rl)(ηᵀp − 1)² at the solution (eqns 24, 27)
    let chi2 = (rho * rho * info.residual(&sol.eta)).max(0.0);
    let (sp, cp) = phi.sin_cos();
    let ss = cp * cp * plain.sxx + 2.0 * cp * sp * plain.sxy + sp * sp * plain.syy
        - 2.0 * rho * (cp * plain.sx + sp * plain.sy)
        + n as f64 * rho * rho;
    if !(chi2.is_finite() && cov.iter().all(|v| v.is_finite())) {
        return Err(FitError::NearOrigin);
    }
    Ok(LineFit {
        phi,
        rho,
        cov,
        n,
        chi2,
        rms_m: (ss.max(0.0) / n as f64).sqrt(),
        iterations,
        plain,
        info: *info,
    })
}

/// The fit of the union of two fitted point sets, from their sums alone (no pass over the
/// points): one solve of eqn 29 with each set's weights from its own line. Exact up to the
/// difference of the two lines' weights, which the merge gate keeps small; the extractor refits
/// every merged line exactly once merging is done. `None` when the Gram route is ill-conditioned.
pub fn combine(a: &LineFit, b: &LineFit, cfg: &FitConfig) -> Option<LineFit> {
    let info = a.info.add(&b.info);
    let sol = solve_gram(&info)?;
    let (phi, rho) = h(&sol.eta);
    // P_η of eqn 33 with the weights ρ² / P_rl
    let sol = Solve {
        eta: sol.eta,
        p_eta: sol.p_eta / (rho * rho),
    };
    let plain = a.plain.add(&b.plain);
    finish(&sol, (phi, rho), &info, plain, a.n + b.n, 0, cfg).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The per-point terms of `NoiseTerms` give eqn 25 and σ_R bit for bit, in every octave.
    #[test]
    fn stored_terms_give_the_same_variance() {
        let mut sigma = [0.02; super::super::noise::BINS];
        for (b, v) in sigma.iter_mut().enumerate() {
            *v *= 1.0 + 0.37 * b as f64;
        }
        for range in [RangeSigma::steps(sigma), RangeSigma::linear(0.01, 0.0013)] {
            check_stored_terms(BeamNoise {
                range,
                sigma_angle: 2e-4,
            });
        }
    }

    /// The AVX weighted sums are the baseline's bit for bit: unit weights and line weights, on
    /// ranges of every length modulo the four lanes, one range or several.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx_sums_are_the_baseline_sums() {
        use rand::Rng;
        let Some(mut rng) = crate::lidar::quad::rng_if_avx(9) else {
            return;
        };
        let mut pts = Points::default();
        let ranges: Vec<f64> = (0..700).map(|_| rng.random_range(0.2..40.0)).collect();
        let noise = BeamNoise::uniform(0.02, 2e-4);
        pts.set_polar_for_test(&ranges, 0.0061, &noise);
        for trial in 0..200 {
            let a = rng.random_range(0..600u32);
            let pieces = [(a, a + 3 + trial % 37), (a + 50, a + 51 + trial % 11)];
            let line = (rng.random_range(-3.1..3.1), rng.random_range(0.1..30.0));
            for wt in [Weighting::new(None), Weighting::new(Some(line))] {
                for r in [&pieces[..1], &pieces[..]] {
                    let base = sums_for_baseline(&pts, r, &wt);
                    // SAFETY: AVX detected above
                    let avx = unsafe { sums_for_avx(&pts, r, &wt) };
                    let bits = |s: Sums| [s.sw, s.sx, s.sy, s.sxx, s.sxy, s.syy].map(f64::to_bits);
                    assert_eq!(bits(avx), bits(base), "ranges {r:?}, line {line:?}");
                }
            }
        }
    }

    fn check_stored_terms(noise: BeamNoise) {
        let mut pts = Points::default();
        let ranges: Vec<f64> = (0..500).map(|k| 0.05 + 0.13 * k as f64).collect();
        pts.set_polar_for_test(&ranges, 0.0123, &noise);
        for phi in [0.0, 0.4, -1.3, 2.9] {
            let (sp, cp) = f64::sin_cos(phi);
            for i in 0..pts.len() {
                let (c, s, r) = (pts.cos[i], pts.sin[i], pts.r[i]);
                let want = noise.distance_variance(cp, sp, c, s, r);
                let got =
                    point_distance_variance(cp, sp, c, s, pts.var_range[i], pts.var_bearing[i]);
                assert_eq!(got.to_bits(), want.to_bits(), "point {i}, φ {phi}");
                let sd = noise.sigma_range_at(r);
                assert_eq!(pts.sigma_range[i].to_bits(), sd.to_bits(), "point {i}");
            }
        }
    }
}
