//! Segmentation of a scan into candidate line segments (the set of points of Sec. V-B that is
//! "assumed to be associated with a line"): adaptive breakpoints, then split-and-merge [8].

use super::fit::{pair_distance_variance, point_distance_variance, F2};
use super::scan::Points;

/// Breakpoints by the adaptive detector of Borges & Aldon (2004): consecutive returns `p_{i−1}`,
/// `p_i` at angular separation Δφ are split when
/// `‖p_i − p_{i−1}‖ > r_{i−1} sin Δφ / sin(λ − Δφ) + k σ_R`, a threshold that grows with range and
/// with the angular step (missing beams widen Δφ). Runs of valid points go to `runs` as
/// half-open index ranges into `pts`. σ_R is the one [`super::scan::to_points`] stored.
pub fn breakpoints(
    pts: &Points,
    angle_increment: f64,
    lambda: f64,
    k_sigma: f64,
    runs: &mut Vec<(u32, u32)>,
) {
    runs.clear();
    let n = pts.len();
    if n == 0 {
        return;
    }
    let rule = BreakRule {
        // the columns cut to `n`, so that indexing by `i < n` needs no checks
        x: &pts.x[..n],
        y: &pts.y[..n],
        r: &pts.r[..n],
        sd: &pts.sigma_range[..n],
        beam: &pts.beam[..n],
        // the common small beam gaps, tabled
        factor: std::array::from_fn(|g| gap_factor(g, angle_increment, lambda)),
        angle_increment,
        lambda,
        k_sigma,
    };
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX, just detected
        return unsafe { cut_runs_avx(&rule, runs) };
    }
    cut_runs(&rule, runs, |_| false);
}

/// The threshold of [`breakpoints`] over one scan's points.
struct BreakRule<'p> {
    x: &'p [f64],
    y: &'p [f64],
    r: &'p [f64],
    sd: &'p [f64],
    beam: &'p [u32],
    /// [`gap_factor`] of gaps 0–7.
    factor: [Option<f64>; 8],
    angle_increment: f64,
    lambda: f64,
    k_sigma: f64,
}

impl BreakRule<'_> {
    /// Whether points `i − 1` and `i` are split.
    #[inline(always)]
    fn breaks_at(&self, i: usize) -> bool {
        let (x, y, r, sd, beam) = (self.x, self.y, self.r, self.sd, self.beam);
        let gap = (beam[i] - beam[i - 1]) as usize;
        let f = match self.factor.get(gap) {
            Some(&f) => f,
            None => gap_factor(gap, self.angle_increment, self.lambda),
        };
        f.is_none_or(|f| {
            let dmax = r[i - 1] * f + self.k_sigma * sd[i - 1];
            let (dx, dy) = (x[i] - x[i - 1], y[i] - y[i - 1]);
            dx * dx + dy * dy > dmax * dmax
        })
    }

    /// Whether none of points `i..i + 4` breaks from its predecessor, all four one beam on:
    /// [`Self::breaks_at`] four lanes at a time (the same operations, so the same verdicts).
    /// `false` also when that cannot be told this way (fewer than four points left, a gap).
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx")]
    fn quad_is_smooth(&self, i: usize) -> bool {
        use super::quad::F4;
        let Some(f) = self.factor[1] else {
            return false;
        };
        if i + 4 > self.x.len() || self.beam[i + 3] - self.beam[i - 1] != 4 {
            return false;
        }
        let at = |v: &[f64], k: usize| F4::load(v[k..k + 4].try_into().expect("four lanes"));
        let dmax = at(self.r, i - 1)
            .mul(F4::splat(f))
            .add(F4::splat(self.k_sigma).mul(at(self.sd, i - 1)));
        let dx = at(self.x, i).sub(at(self.x, i - 1));
        let dy = at(self.y, i).sub(at(self.y, i - 1));
        let d2 = dx.mul(dx).add(dy.mul(dy));
        !d2.gt_any(dmax.mul(dmax))
    }
}

/// Cut the points into runs at every break of `rule`, skipping the groups of four that
/// `smooth_quad` clears at once.
#[inline(always)]
fn cut_runs(rule: &BreakRule, runs: &mut Vec<(u32, u32)>, smooth_quad: impl Fn(usize) -> bool) {
    let n = rule.x.len();
    let (mut start, mut i) = (0usize, 1usize);
    while i < n {
        if smooth_quad(i) {
            i += 4;
            continue;
        }
        if rule.breaks_at(i) {
            runs.push((start as u32, i as u32));
            start = i;
        }
        i += 1;
    }
    runs.push((start as u32, n as u32));
}

/// [`cut_runs`] with [`BreakRule::quad_is_smooth`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn cut_runs_avx(rule: &BreakRule, runs: &mut Vec<(u32, u32)>) {
    cut_runs(rule, runs, |i| rule.quad_is_smooth(i));
}

/// `sin Δφ / sin(λ − Δφ)` of [`breakpoints`] for a gap of `gap` beams; `None` when `Δφ ≥ λ`
/// (always a break).
fn gap_factor(gap: usize, angle_increment: f64, lambda: f64) -> Option<f64> {
    let dphi = gap as f64 * angle_increment;
    (dphi < lambda).then(|| dphi.sin() / (lambda - dphi).sin())
}

/// Whether every point of `[s, e)` lies within `k` noise σ (eqn 25) of the range's
/// total-least-squares line.
fn all_within_tls(pts: &Points, s: usize, e: usize, k: f64) -> bool {
    let m = (e - s) as f64;
    // one pass of raw moments about the first point (keeps the centred moments accurate)
    let (ox, oy) = (pts.x[s], pts.y[s]);
    let (mut sx, mut sy, mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (&x, &y) in pts.x[s..e].iter().zip(&pts.y[s..e]) {
        let (dx, dy) = (x - ox, y - oy);
        sx += dx;
        sy += dy;
        sxx += dx * dx;
        syy += dy * dy;
        sxy += dx * dy;
    }
    let (mx, my) = (sx / m, sy / m);
    let sxx = sxx - m * mx * mx;
    let syy = syy - m * my * my;
    let sxy = sxy - m * mx * my;
    let (mx, my) = (mx + ox, my + oy);
    // unit normal: eigenvector of the scatter matrix for its smaller eigenvalue
    let half = 0.5 * (sxx - syy);
    let lmin = 0.5 * (sxx + syy) - (half * half + sxy * sxy).sqrt();
    let (ax, ay) = (sxy, lmin - sxx);
    let (bx, by) = (lmin - syy, sxy);
    let (vx, vy) = if ax * ax + ay * ay >= bx * bx + by * by {
        (ax, ay)
    } else {
        (bx, by)
    };
    let norm = (vx * vx + vy * vy).sqrt();
    let (nx, ny) = if norm > 0.0 {
        (vx / norm, vy / norm)
    } else {
        (0.0, 1.0)
    };
    let c = nx * mx + ny * my;
    !any_beyond(pts, s, e, (nx, ny, c), k * k)
}

/// Whether some point of `[s, e)` is farther than `√k2` noise σ (eqn 25) from the line
/// `nx x + ny y = c`, four points at a time where the CPU has AVX, else two (the test is per
/// point, so the grouping changes nothing but the speed). A NaN distance is not "farther".
fn any_beyond(pts: &Points, s: usize, e: usize, line: (f64, f64, f64), k2: f64) -> bool {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX, just detected
        return unsafe { any_beyond_quads(pts, s, e, line, k2) };
    }
    any_beyond_pairs(pts, s, e, line, k2)
}

/// [`any_beyond`] four points at a time, the last few by [`any_beyond_pairs`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn any_beyond_quads<'p>(
    pts: &'p Points,
    s: usize,
    e: usize,
    line: (f64, f64, f64),
    k2: f64,
) -> bool {
    use super::fit::quad_distance_variance;
    use super::quad::F4;
    let (nx, ny, c) = line;
    let whole = s + (e - s) / 4 * 4;
    let (fnx, fny, fc, fk2) = (F4::splat(nx), F4::splat(ny), F4::splat(c), F4::splat(k2));
    for q in (s..whole).step_by(4) {
        let at = |v: &'p [f64]| F4::load(v[q..q + 4].try_into().expect("four lanes"));
        let (x, y, co, si) = (at(&pts.x), at(&pts.y), at(&pts.cos), at(&pts.sin));
        let (vr, vb) = (at(&pts.var_range), at(&pts.var_bearing));
        let d = fnx.mul(x).add(fny.mul(y)).sub(fc);
        let var = quad_distance_variance(nx, ny, co, si, vr, vb);
        if d.mul(d).gt_any(fk2.mul(var)) {
            return true;
        }
    }
    any_beyond_pairs(pts, whole, e, line, k2)
}

/// [`any_beyond`] two points at a time.
fn any_beyond_pairs<'p>(
    pts: &'p Points,
    s: usize,
    e: usize,
    (nx, ny, c): (f64, f64, f64),
    k2: f64,
) -> bool {
    let paired = s + (e - s) / 2 * 2;
    let pairs = |v: &'p [f64]| v[s..paired].chunks_exact(2);
    let (gx, gy, gc, gs) = (
        pairs(&pts.x),
        pairs(&pts.y),
        pairs(&pts.cos),
        pairs(&pts.sin),
    );
    let (gr, gb) = (pairs(&pts.var_range), pairs(&pts.var_bearing));
    let (fnx, fny, fc, fk2) = (F2::splat(nx), F2::splat(ny), F2::splat(c), F2::splat(k2));
    for (((((x, y), co), si), vr), vb) in gx.zip(gy).zip(gc).zip(gs).zip(gr).zip(gb) {
        let at = |v: &[f64]| F2::at(v, 0);
        let d = fnx * at(x) + fny * at(y) - fc;
        let var = pair_distance_variance(nx, ny, at(co), at(si), at(vr), at(vb));
        if (d * d).gt_any(fk2 * var) {
            return true;
        }
    }
    (paired..e).any(|i| {
        let d = nx * pts.x[i] + ny * pts.y[i] - c;
        let (co, si) = (pts.cos[i], pts.sin[i]);
        d * d > k2 * point_distance_variance(nx, ny, co, si, pts.var_range[i], pts.var_bearing[i])
    })
}

/// Index of the point of `(s, e)` farthest from the chord joining the end points.
fn farthest_from_chord(pts: &Points, s: usize, e: usize) -> usize {
    let (x, y) = (&pts.x[s..e], &pts.y[s..e]);
    let (x0, y0, x1, y1) = (x[0], y[0], x[x.len() - 1], y[y.len() - 1]);
    let (dx, dy) = (x1 - x0, y1 - y0);
    let mut best = (s + e) / 2;
    let mut best_d = -1.0;
    let inner = x[1..x.len() - 1].iter().zip(&y[1..y.len() - 1]);
    for (i, (&xi, &yi)) in (s + 1..).zip(inner) {
        let d = (dx * (yi - y0) - dy * (xi - x0)).abs();
        if d > best_d {
            best_d = d;
            best = i;
        }
    }
    best
}

/// Iterative end-point fit inside one run: a range whose points all lie within `split_sigma`
/// noise σ (eqn 25) of their best line is a segment; otherwise it is split at the point farthest
/// from its chord. Ranges with fewer than `min_points` are dropped.
pub fn split(
    pts: &Points,
    run: (u32, u32),
    split_sigma: f64,
    min_points: usize,
    stack: &mut Vec<(u32, u32)>,
    out: &mut Vec<(u32, u32)>,
) {
    stack.clear();
    stack.push(run);
    while let Some((s, e)) = stack.pop() {
        let (s, e) = (s as usize, e as usize);
        if e - s < min_points.max(3) {
            continue;
        }
        if all_within_tls(pts, s, e, split_sigma) {
            out.push((s as u32, e as u32));
            continue;
        }
        let k = farthest_from_chord(pts, s, e);
        // right part first on the stack so segments come out in beam order
        stack.push(((k + 1) as u32, e as u32));
        stack.push((s as u32, (k + 1) as u32));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lidar::fit::BeamNoise;

    /// The four-lane distance test finds a point beyond the line exactly when the two-lane one
    /// does, on every span length and thresholds around the points' own distances.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx_distance_test_is_the_pairwise_one() {
        use rand::Rng;
        let Some(mut rng) = crate::lidar::quad::rng_if_avx(5) else {
            return;
        };
        // a wall 6 m off, its normal at 0.8 rad
        let ranges: Vec<f64> = (0..400)
            .map(|k| 6.0 / (k as f64 * 0.004 - 0.8).cos() + rng.random_range(-0.02..0.02))
            .collect();
        let mut pts = Points::default();
        pts.set_polar_for_test(&ranges, 0.004, &BeamNoise::uniform(0.02, 2e-4));
        let (mut hits, mut misses) = (0, 0);
        for _ in 0..2000 {
            let s = rng.random_range(0..390);
            let e = s + rng.random_range(1..=(400 - s).min(40));
            let phi: f64 = 0.8 + rng.random_range(-0.001..0.001);
            let line = (phi.cos(), phi.sin(), rng.random_range(5.99..6.01));
            let k2 = rng.random_range(0.2..4.0);
            // SAFETY: AVX detected above
            let quads = unsafe { any_beyond_quads(&pts, s, e, line, k2) };
            assert_eq!(quads, any_beyond_pairs(&pts, s, e, line, k2), "{s}..{e}");
            (hits, misses) = if quads {
                (hits + 1, misses)
            } else {
                (hits, misses + 1)
            };
        }
        assert!(hits > 100 && misses > 100, "{hits} / {misses}");
    }

    /// The four-lane breakpoint scan cuts the runs the point-by-point one does: walls with range
    /// jumps, noise near the threshold, and missing beams.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx_breakpoints_are_the_scalar_ones() {
        use rand::Rng;
        let Some(mut rng) = crate::lidar::quad::rng_if_avx(3) else {
            return;
        };
        let step = 0.25f64.to_radians();
        let noise = BeamNoise::uniform(0.02, 2e-4);
        for _ in 0..50 {
            let mut r = 5.0;
            let ranges: Vec<f64> = (0..1000)
                .map(|_| {
                    if rng.random_bool(0.02) {
                        r = rng.random_range(0.5..30.0);
                    }
                    r + rng.random_range(-0.08..0.08)
                })
                .collect();
            let mut pts = Points::default();
            pts.set_polar_for_test(&ranges, step, &noise);
            let mut beam = 0;
            for b in &mut pts.beam[..ranges.len()] {
                beam += if rng.random_bool(0.03) {
                    rng.random_range(2..12)
                } else {
                    1
                };
                *b = beam;
            }
            let (mut scalar, mut avx) = (Vec::new(), Vec::new());
            breakpoints(&pts, step, 10f64.to_radians(), 3.0, &mut avx);
            let rule = BreakRule {
                x: &pts.x[..pts.len()],
                y: &pts.y[..pts.len()],
                r: &pts.r[..pts.len()],
                sd: &pts.sigma_range[..pts.len()],
                beam: &pts.beam[..pts.len()],
                factor: std::array::from_fn(|g| gap_factor(g, step, 10f64.to_radians())),
                angle_increment: step,
                lambda: 10f64.to_radians(),
                k_sigma: 3.0,
            };
            cut_runs(&rule, &mut scalar, |_| false);
            assert!(scalar.len() > 10, "{}", scalar.len());
            assert_eq!(avx, scalar);
        }
    }
}
