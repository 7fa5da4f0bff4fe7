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
    // the common small beam gaps, tabled
    let factor: [Option<f64>; 8] = std::array::from_fn(|g| gap_factor(g, angle_increment, lambda));
    // the columns cut to `n`, so that indexing by `i < n` needs no checks
    let (x, y, r, sd, beam) = (
        &pts.x[..n],
        &pts.y[..n],
        &pts.r[..n],
        &pts.sigma_range[..n],
        &pts.beam[..n],
    );
    let mut start = 0usize;
    for i in 1..n {
        let gap = (beam[i] - beam[i - 1]) as usize;
        let f = match factor.get(gap) {
            Some(&f) => f,
            None => gap_factor(gap, angle_increment, lambda),
        };
        let brk = f.is_none_or(|f| {
            let dmax = r[i - 1] * f + k_sigma * sd[i - 1];
            let (dx, dy) = (x[i] - x[i - 1], y[i] - y[i - 1]);
            dx * dx + dy * dy > dmax * dmax
        });
        if brk {
            runs.push((start as u32, i as u32));
            start = i;
        }
    }
    runs.push((start as u32, n as u32));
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
/// `nx x + ny y = c`, two points at a time (the test is per point, so the pairing changes
/// nothing but the speed). A NaN distance is not "farther".
fn any_beyond<'p>(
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
