//! Global localization against the map: the horizontal pose `(north, east, ψ)` that makes the
//! most scan lines lie consistently on mapped walls, given roll and pitch (a levelled standstill
//! or the filter's own) and a coarse prior (a centre and a radius, heading unknown).
//!
//! Vertical walls make this a 2D problem exactly: every point where a scan plane cuts a vertical
//! wall projects onto the wall's ground trace, whatever the scan plane's tilt. So each line's end
//! points are placed in H (level, yaw 0, origin at the IMU), and a pose maps H to G by a rotation
//! about down and a translation.
//!
//! Hypotheses come from pairing one segment with one wall: the wall's direction fixes ψ (up to
//! the side the wall is seen from, two choices), and lining up one of the segment's ends with one
//! of the wall's ends fixes the translation (façade ends are what say where along a street the
//! car is). A hypothesis scores the segments against the walls ([`score`]): the length lying on
//! walls (direction within `angle_tol_deg`, within `lateral_tol_m` of a wall's line where it
//! overlaps the wall's extent ± `along_tol_m`), minus negative evidence: length running where
//! the map has no wall (past a façade's end, across a gap) and segments seen through a mapped
//! wall at the ray's height. The best few hypotheses are refined by least squares on their
//! pairs and slid along the street (the façade ends the least squares do not see). The best is
//! *confident* only if every rival that explains the segments with other walls scores clearly
//! less, and shifting it along the street loses score (façade ends fix where along it is).

use super::plane_line::Extrinsics;
use crate::conventions::{wrap_angle, Quat, Vec3};
use crate::lidar::ExtractedLine;
use crate::map::Plane;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Search parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SearchConfig {
    /// Segments shorter than this (m) or with fewer points are not used.
    pub min_segment_m: f64,
    pub min_points: u32,
    pub angle_tol_deg: f64,
    pub lateral_tol_m: f64,
    pub along_tol_m: f64,
    /// Walls farther than this from the prior's disc are not considered (m): the scanner range.
    pub range_m: f64,
    /// Confident only with at least this much consistent segment length (m) and this many
    /// segments, and when the runner-up scores at most `ambiguity_ratio` of the best.
    pub min_score_m: f64,
    pub min_segments: usize,
    pub ambiguity_ratio: f64,
    pub distinct_m: f64,
    pub distinct_deg: f64,
    /// Negative evidence, per metre of segment: running past the ends of the mapped walls it
    /// lies on (a pose shifted along a street), and seen through a mapped wall.
    pub overhang_weight: f64,
    pub through_weight: f64,
    /// A segment part within this of a mapped wall's line is not running past the map (m): a
    /// line merged across façades set back by a few decimetres.
    pub support_lateral_m: f64,
    /// After refinement, shifts along the street (the best's main wall direction) up to this
    /// far (m) are tried in `slide_step_m` steps: parallel façades leave that direction to the
    /// façade ends, which the least squares do not see.
    pub slide_m: f64,
    pub slide_step_m: f64,
    /// Confident only if shifting the best along the street by `distinct_m` or more loses at
    /// least this much score per scan (m): façade ends must say where along the street it is.
    pub ridge_drop_per_scan_m: f64,
    /// A ray sees through a wall only where it crosses at least this far inside the wall's
    /// height (m), the prior's height being the car's.
    pub height_tol_m: f64,
    /// This many of the best distinct hypotheses are refined before the best is chosen.
    pub refined: usize,
    /// A rival (the runner-up) must put under this fraction of the best's on-wall segment
    /// length on the same walls.
    pub same_explanation: f64,
}

impl Default for SearchConfig {
    fn default() -> Self {
        Self {
            min_segment_m: 2.0,
            min_points: 8,
            angle_tol_deg: 2.0,
            lateral_tol_m: 0.35,
            along_tol_m: 0.8,
            range_m: 40.0,
            min_score_m: 25.0,
            min_segments: 3,
            ambiguity_ratio: 0.6,
            distinct_m: 2.0,
            distinct_deg: 3.0,
            overhang_weight: 1.0,
            through_weight: 10.0,
            support_lateral_m: 1.0,
            slide_m: 4.0,
            slide_step_m: 0.25,
            ridge_drop_per_scan_m: 0.5,
            height_tol_m: 1.0,
            refined: 8,
            same_explanation: 0.5,
        }
    }
}

/// One line for the search, with the pose of I at its scan time in H: H is level, its x axis
/// the reference body's heading, its origin the reference IMU position (so a single scan at the
/// reference time has `p_h_i = 0` and `q_h_i` = roll and pitch only). Several scans over a short
/// stretch of driving, placed by the INS's relative motion, see more walls than one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchLine {
    pub ext: Extrinsics,
    pub line: ExtractedLine,
    pub p_h_i: Vec3,
    pub q_h_i: Quat,
}

impl SearchLine {
    /// A line of a scan at the reference time with levelled attitude `q_level` (yaw ignored).
    pub fn at_reference(ext: Extrinsics, line: ExtractedLine, q_level: &Quat) -> SearchLine {
        let (_, pitch, roll) = crate::conventions::yaw_pitch_roll(q_level);
        SearchLine {
            ext,
            line,
            p_h_i: Vec3::zeros(),
            q_h_i: crate::conventions::from_yaw_pitch_roll(0.0, pitch, roll),
        }
    }
}

/// A coarse prior: the vehicle is within `radius_m` of `center` (horizontally); heading unknown.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SearchPrior {
    pub center: Vec3,
    pub radius_m: f64,
}

/// A horizontal pose of I in G.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose2 {
    pub north_m: f64,
    pub east_m: f64,
    pub yaw_rad: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SearchResult {
    pub pose: Option<Pose2>,
    /// Consistent segment length of the best and of the runner-up (m).
    pub score_m: f64,
    pub runner_up_m: f64,
    /// The runner-up's pose (the best pose distinct from `pose`).
    pub runner_up: Option<Pose2>,
    /// The best score of `pose` shifted along the street (see `ridge`).
    pub ridge_m: f64,
    pub segments_used: usize,
    pub segments_consistent: usize,
    /// Scans the lines came from (distinct scanner poses).
    pub scans: usize,
    pub hypotheses: usize,
    pub confident: bool,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SearchError {
    #[error("map search prior: radius_m must be finite and > 0 and the centre finite")]
    BadPrior,
    #[error("map search: non-finite line or attitude")]
    NonFinite,
}

/// A scan segment in H (level, yaw 0, origin at the IMU): its two ends.
#[derive(Debug, Clone, Copy)]
struct Seg {
    a: [f64; 2],
    b: [f64; 2],
    len: f64,
    dir: f64,
    /// Down coordinates in G (the prior's height plus H's) of the ends and of the scanner.
    down: [f64; 3],
}

/// A wall's ground trace in G.
#[derive(Debug, Clone, Copy)]
struct Wall {
    a: [f64; 2],
    b: [f64; 2],
    len: f64,
    /// Unit direction a → b.
    u: [f64; 2],
    dir: f64,
    /// Its top and bottom (down, m).
    down: [f64; 2],
}

fn rot(psi: f64, p: [f64; 2]) -> [f64; 2] {
    let (s, c) = psi.sin_cos();
    [c * p[0] - s * p[1], s * p[0] + c * p[1]]
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// Segments of the lines in H: ends in L → I (extrinsics) → H (the body pose at the scan), their
/// heights in G taken from the prior's.
fn segments(lines: &[SearchLine], prior: &SearchPrior, cfg: &SearchConfig) -> Vec<(Seg, [f64; 2])> {
    let mut out = Vec::new();
    for sl in lines {
        let (ext, l) = (&sl.ext, &sl.line);
        let to_h = |e: [f64; 2]| sl.q_h_i * ext.point_in_i(&Vec3::new(e[0], e[1], 0.0)) + sl.p_h_i;
        let (pa, pb) = (to_h(l.endpoints[0]), to_h(l.endpoints[1]));
        let o = sl.q_h_i * ext.p_i_l + sl.p_h_i;
        let (a, b) = ([pa.x, pa.y], [pb.x, pb.y]);
        let d = sub(b, a);
        let len = dot(d, d).sqrt();
        if len >= cfg.min_segment_m && l.n_points >= cfg.min_points {
            out.push((
                Seg {
                    a,
                    b,
                    len,
                    dir: d[1].atan2(d[0]),
                    down: [pa.z, pb.z, o.z].map(|z| z + prior.center.z),
                },
                [o.x, o.y],
            ));
        }
    }
    out
}

/// Vertical walls within reach of the prior's disc, as ground traces.
fn walls(map: &[Plane], prior: &SearchPrior, cfg: &SearchConfig) -> Vec<Wall> {
    let mut out = Vec::new();
    for pl in map {
        if pl.normal.z.abs() > 0.1 {
            continue;
        }
        let e = &pl.extent;
        let edge = if e.u.z.abs() < e.v.z.abs() { e.u } else { e.v };
        let a = [e.origin.x, e.origin.y];
        let b = [e.origin.x + edge.x, e.origin.y + edge.y];
        let d = sub(b, a);
        let len = dot(d, d).sqrt();
        if len < 1.0 {
            continue;
        }
        let c = [prior.center.x, prior.center.y];
        let u = [d[0] / len, d[1] / len];
        // distance from the prior centre to the segment
        let s = dot(sub(c, a), u).clamp(0.0, len);
        let near = [a[0] + u[0] * s, a[1] + u[1] * s];
        let dist = dot(sub(c, near), sub(c, near)).sqrt();
        if dist <= prior.radius_m + cfg.range_m {
            let (z0, z1) = (e.origin.z, e.origin.z + e.u.z + e.v.z);
            out.push(Wall {
                a,
                b,
                len,
                u,
                dir: d[1].atan2(d[0]),
                down: [z0.min(z1), z0.max(z1)],
            });
        }
    }
    out
}

/// Whether segment `p → q` (in G) lies on wall `w`: where it overlaps the wall's extent
/// (± `along_tol_m`), both ends of the overlap within `lateral_tol_m` of the wall's line. The
/// overlap, not the segment's ends, is tested: a segment the extractor merged across façades a
/// few decimetres apart lies on each of them where it meets it.
fn on_wall(p: [f64; 2], q: [f64; 2], w: &Wall, lateral_m: f64, cfg: &SearchConfig) -> bool {
    let (sp, sq) = (dot(w.u, sub(p, w.a)), dot(w.u, sub(q, w.a)));
    let t = cfg.along_tol_m;
    let (lo, hi) = (sp.min(sq).max(-t), sp.max(sq).min(w.len + t));
    if hi <= lo || (sq - sp).abs() < 1e-9 {
        return false;
    }
    let at = |s: f64| {
        let f = (s - sp) / (sq - sp);
        [p[0] + f * (q[0] - p[0]), p[1] + f * (q[1] - p[1])]
    };
    [lo, hi]
        .iter()
        .all(|&s| cross(w.u, sub(at(s), w.a)).abs() <= lateral_m)
}

/// The part of a segment `p → q` (length `len`) that lies on the extents (± `along_tol_m`) of
/// the walls `on` (all on its line): the length of the union of their intervals, and the wall
/// covering most of it. `spans`: scratch space.
fn coverage(
    (p, q, len): ([f64; 2], [f64; 2], f64),
    on: &[usize],
    walls: &[Wall],
    cfg: &SearchConfig,
    spans: &mut Vec<(f64, f64, usize)>,
) -> (f64, usize) {
    let d = [(q[0] - p[0]) / len, (q[1] - p[1]) / len];
    let t = cfg.along_tol_m;
    spans.clear();
    spans.extend(
        on.iter()
            .map(|&wi| {
                let w = &walls[wi];
                let (sa, sb) = (dot(sub(w.a, p), d), dot(sub(w.b, p), d));
                ((sa.min(sb) - t).max(0.0), (sa.max(sb) + t).min(len), wi)
            })
            .filter(|s| s.1 > s.0),
    );
    spans.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut covered, mut reach, mut widest) = (0.0, 0.0f64, (0.0, usize::MAX));
    for &(lo, hi, wi) in spans.iter() {
        covered += (hi - lo.max(reach)).max(0.0);
        reach = reach.max(hi);
        if hi - lo > widest.0 {
            widest = (hi - lo, wi);
        }
    }
    (covered, widest.1)
}

/// Whether the open ray `o → p` crosses wall `w` short of `p` by `margin`, at least
/// `height_tol_m` inside the wall's height (rays under a wall that does not reach the road, or
/// over a low one, see through nothing). `down_o`, `down_p`: the ray's ends' heights.
fn crosses(
    o: [f64; 2],
    p: [f64; 2],
    down_o: f64,
    down_p: f64,
    w: &Wall,
    margin: f64,
    height_tol_m: f64,
) -> bool {
    let r = sub(p, o);
    let s = sub(w.b, w.a);
    let den = cross(r, s);
    if den.abs() < 1e-9 {
        return false;
    }
    let ao = sub(w.a, o);
    let t = cross(ao, s) / den;
    let u = cross(ao, r) / den;
    let rl = dot(r, r).sqrt().max(1e-9);
    let down = down_o + t * (down_p - down_o);
    t > 0.0
        && t < 1.0 - margin / rl
        && u > 0.0
        && u < 1.0
        && down > w.down[0] + height_tol_m
        && down < w.down[1] - height_tol_m
}

/// How a pose explains the segments.
#[derive(Debug, Clone, Default)]
struct Fit {
    score: f64,
    /// (segment, wall) for every segment on a mapped wall's line: the wall covering most of it.
    pairs: Vec<(usize, usize)>,
    /// Segments lying wholly on mapped walls.
    whole: usize,
}

/// A pose's score (see the module doc): a segment on mapped walls ([`on_wall`]) adds its
/// covered length and takes away, `overhang_weight` times, the length that runs where no
/// mapped wall is within `support_lateral_m` (past a façade's end, across a gap); one seen through
/// a wall takes away `through_weight` times its length. Segments off every mapped wall's line
/// (trees, cars, unmapped walls) count nothing.
///
/// Seen through: the ray from the scanner to either end of the segment crosses a mapped wall.
/// The ends are measured points (projected on the line); the middle need not be: the extractor
/// merges collinear pieces of one façade on either side of a nearer one into one line, whose
/// middle lies behind the nearer façade with no point there. Testing the middle's ray too cost
/// the truth of bench seed 7046 (`lidar-ins bench map-search --seed 7000`) 735 m of score for
/// one such 75 m line, and a pose 1.9 m along the street, missing it, was taken confidently.
fn score(pose: &Pose2, segs: &[(Seg, [f64; 2])], walls: &[Wall], cfg: &SearchConfig) -> Fit {
    let t = [pose.north_m, pose.east_m];
    let tol = cfg.angle_tol_deg.to_radians();
    let to_g = |p: [f64; 2]| {
        let r = rot(pose.yaw_rad, p);
        [r[0] + t[0], r[1] + t[1]]
    };
    let (mut fit, mut on, mut near, mut spans) =
        (Fit::default(), Vec::new(), Vec::new(), Vec::new());
    for (si, (s, o)) in segs.iter().enumerate() {
        let (p, q, og) = (to_g(s.a), to_g(s.b), to_g(*o));
        let dir = s.dir + pose.yaw_rad;
        near.clear();
        near.extend((0..walls.len()).filter(|&wi| {
            let w = &walls[wi];
            wrap_angle(2.0 * (dir - w.dir)).abs() * 0.5 < tol
                && on_wall(p, q, w, cfg.support_lateral_m, cfg)
        }));
        on.clear();
        on.extend(
            near.iter()
                .copied()
                .filter(|&wi| on_wall(p, q, &walls[wi], cfg.lateral_tol_m, cfg)),
        );
        if !near.is_empty() {
            let seg = (p, q, s.len);
            let (covered, wi) = coverage(seg, &on, walls, cfg, &mut spans);
            let (supported, _) = coverage(seg, &near, walls, cfg, &mut spans);
            let overhang = s.len - supported;
            fit.score += covered - cfg.overhang_weight * overhang;
            if wi != usize::MAX {
                fit.pairs.push((si, wi));
                fit.whole += (overhang <= 1e-9) as usize;
            }
        }
        let [da, db, dz] = s.down;
        let rays = [(p, da), (q, db)]; // not the middle: see above
        let (m, h) = (cfg.lateral_tol_m * 2.0, cfg.height_tol_m);
        if walls
            .iter()
            .any(|w| rays.iter().any(|&(e, de)| crosses(og, e, dz, de, w, m, h)))
        {
            fit.score -= cfg.through_weight * s.len;
        }
    }
    fit
}

/// Whether `other` explains the segments differently from `best`: under `same_explanation` of
/// the segment length `best` puts on walls is on the same walls in `other`. A pose shifted a little along
/// the same façades is the same explanation, less well fitted, not a rival.
fn explains_differently(
    best: &Fit,
    other: &Fit,
    segs: &[(Seg, [f64; 2])],
    cfg: &SearchConfig,
) -> bool {
    let total: f64 = best.pairs.iter().map(|&(si, _)| segs[si].0.len).sum();
    let shared: f64 = best
        .pairs
        .iter()
        .filter(|p| other.pairs.binary_search(p).is_ok())
        .map(|&(si, _)| segs[si].0.len)
        .sum();
    shared < cfg.same_explanation * total
}

/// Keep the pose (translation `t`, heading `psi`) when it lies inside the prior's circle.
fn push_in_prior(t: [f64; 2], psi: f64, prior: &SearchPrior, out: &mut Vec<Pose2>) {
    let dc = [t[0] - prior.center.x, t[1] - prior.center.y];
    if dot(dc, dc) <= prior.radius_m * prior.radius_m {
        out.push(Pose2 {
            north_m: t[0],
            east_m: t[1],
            yaw_rad: psi,
        });
    }
}

/// Hypotheses from one segment and one wall: both sides, each end of the segment on each end of
/// the wall.
fn hypotheses(s: &Seg, w: &Wall, prior: &SearchPrior, out: &mut Vec<Pose2>) {
    for flip in [0.0, std::f64::consts::PI] {
        let psi = wrap_angle(w.dir - s.dir + flip);
        for e in [s.a, s.b] {
            let r = rot(psi, e);
            for we in [w.a, w.b] {
                push_in_prior(sub(we, r), psi, prior, out);
            }
        }
    }
}

/// Hypotheses from two (segment, wall) pairings at one heading: the two walls' lines (at least
/// 30° apart) fix the translation where façade ends are hidden (corners, intersections).
fn corner_hypotheses(
    segs: &[(Seg, [f64; 2])],
    walls: &[Wall],
    prior: &SearchPrior,
    tol: f64,
    out: &mut Vec<Pose2>,
) {
    let parallel = |a: f64, b: f64| wrap_angle(2.0 * (a - b)).abs() * 0.5;
    for (i, (s1, _)) in segs.iter().enumerate() {
        for (s2, _) in segs.iter().skip(i + 1) {
            if parallel(s1.dir, s2.dir) < 30f64.to_radians() {
                continue;
            }
            for w1 in walls {
                for flip in [0.0, std::f64::consts::PI] {
                    let psi = wrap_angle(w1.dir - s1.dir + flip);
                    for w2 in walls {
                        if parallel(s2.dir + psi, w2.dir) > tol {
                            continue;
                        }
                        // n_k · (R(ψ) e_k + t) = n_k · a_k for both pairs
                        let (n1, n2) = ([-w1.u[1], w1.u[0]], [-w2.u[1], w2.u[0]]);
                        let (r1, r2) = (rot(psi, s1.a), rot(psi, s2.a));
                        let (c1, c2) = (dot(n1, sub(w1.a, r1)), dot(n2, sub(w2.a, r2)));
                        let det = n1[0] * n2[1] - n1[1] * n2[0];
                        if det.abs() < 0.3 {
                            continue;
                        }
                        let t = [
                            (c1 * n2[1] - c2 * n1[1]) / det,
                            (n1[0] * c2 - n2[0] * c1) / det,
                        ];
                        push_in_prior(t, psi, prior, out);
                    }
                }
            }
        }
    }
}

/// Gauss–Newton on the consistent pairs: each segment end's distance to its wall's line, with a
/// weak prior (1 m, 1°) on the hypothesis for directions the walls leave open.
fn refine(
    pose: &Pose2,
    segs: &[(Seg, [f64; 2])],
    walls: &[Wall],
    pairs: &[(usize, usize)],
) -> Pose2 {
    let mut x = *pose;
    for _ in 0..3 {
        let mut a =
            Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 1.0 / 1f64.to_radians().powi(2)));
        let mut b = Vector3::new(
            pose.north_m - x.north_m,
            pose.east_m - x.east_m,
            wrap_angle(pose.yaw_rad - x.yaw_rad) / 1f64.to_radians().powi(2),
        );
        for &(si, wi) in pairs {
            let (s, w) = (&segs[si].0, &walls[wi]);
            let n = [-w.u[1], w.u[0]];
            for e in [s.a, s.b] {
                let r = rot(x.yaw_rad, e);
                let p = [r[0] + x.north_m, r[1] + x.east_m];
                let res = -dot(n, sub(p, w.a));
                // ∂p/∂ψ = [−r_y, r_x]
                let j = Vector3::new(n[0], n[1], n[0] * -r[1] + n[1] * r[0]);
                let wgt = 1.0 / 0.05f64.powi(2);
                a += j * j.transpose() * wgt;
                b += j * (res * wgt);
            }
        }
        let Some(dx) = a.cholesky().map(|c| c.solve(&b)) else {
            break;
        };
        x.north_m += dx.x;
        x.east_m += dx.y;
        x.yaw_rad = wrap_angle(x.yaw_rad + dx.z);
    }
    x
}

/// What the search scores one given pose (see [`score`]), for judging a search against a
/// known pose.
pub fn score_pose(
    pose: &Pose2,
    lines: &[SearchLine],
    map: &[Plane],
    prior: &SearchPrior,
    cfg: &SearchConfig,
) -> f64 {
    Scorer::new(lines, map, prior, cfg).score(pose)
}

/// The search's score of given poses, the segments and walls prepared once.
pub struct Scorer<'a> {
    segs: Vec<(Seg, [f64; 2])>,
    walls: Vec<Wall>,
    cfg: &'a SearchConfig,
}

impl<'a> Scorer<'a> {
    pub fn new(
        lines: &[SearchLine],
        map: &[Plane],
        prior: &SearchPrior,
        cfg: &'a SearchConfig,
    ) -> Self {
        Scorer {
            segs: segments(lines, prior, cfg),
            walls: walls(map, prior, cfg),
            cfg,
        }
    }

    pub fn score(&self, pose: &Pose2) -> f64 {
        score(pose, &self.segs, &self.walls, self.cfg).score
    }

    /// The best score of `pose` shifted north and east by up to `half_m` in `step_m` steps
    /// (heading kept), and that pose: a position known to a few decimetres (a GNSS fix) scored
    /// at its best, as the search's refined hypotheses are, not at the fix's own error.
    pub fn best_near(&self, pose: &Pose2, half_m: f64, step_m: f64) -> (f64, Pose2) {
        let n = (half_m / step_m).floor().max(0.0) as i32;
        let mut best = (self.score(pose), *pose);
        for i in -n..=n {
            for j in -n..=n {
                let p = Pose2 {
                    north_m: pose.north_m + i as f64 * step_m,
                    east_m: pose.east_m + j as f64 * step_m,
                    yaw_rad: pose.yaw_rad,
                };
                let s = self.score(&p);
                if s > best.0 {
                    best = (s, p);
                }
            }
        }
        best
    }
}

/// The best `cfg.refined` mutually distinct hypotheses of `scored` (best first), each refined
/// and kept refined when that scores at least as well, best first. Refining several, not only
/// the best, finds the truth when the hypothesis nearest it was a little off and scored below a
/// wrong one.
fn refine_best(
    scored: &[(Fit, Pose2)],
    segs: &[(Seg, [f64; 2])],
    walls: &[Wall],
    cfg: &SearchConfig,
) -> Vec<(Fit, Pose2)> {
    let (mut picked, mut out): (Vec<Pose2>, Vec<(Fit, Pose2)>) = (Vec::new(), Vec::new());
    for (fit, h) in scored {
        if picked.len() >= cfg.refined.max(1) {
            break;
        }
        if picked.iter().any(|p| !distinct(p, h, cfg)) {
            continue;
        }
        picked.push(*h);
        let r = refine(h, segs, walls, &fit.pairs);
        let fit_r = score(&r, segs, walls, cfg);
        let (fit_r, r) = slide((fit_r, r), segs, walls, cfg);
        out.push(if fit_r.score >= fit.score {
            (fit_r, r)
        } else {
            (fit.clone(), *h)
        });
    }
    out.sort_by(|a, b| b.0.score.total_cmp(&a.0.score));
    out
}

/// The length-weighted main direction of the walls a fit's segments lie on (rad, mod π).
fn main_direction(fit: &Fit, segs: &[(Seg, [f64; 2])], walls: &[Wall]) -> f64 {
    let (mut c2, mut s2) = (0.0, 0.0);
    for &(si, wi) in &fit.pairs {
        let (s, c) = (2.0 * walls[wi].dir).sin_cos();
        (c2, s2) = (c2 + c * segs[si].0.len, s2 + s * segs[si].0.len);
    }
    0.5 * s2.atan2(c2)
}

/// The best score of `best` shifted along its main wall direction by 1, 2 and 4 times
/// `distinct_m` either way: on a ridge (façades seen only in their middles, as from a car
/// standing in a long street) it is as high as the best, though the shift is a wrong pose
/// that explains the segments the same way.
fn ridge(best: &(Fit, Pose2), segs: &[(Seg, [f64; 2])], walls: &[Wall], cfg: &SearchConfig) -> f64 {
    let dir = main_direction(&best.0, segs, walls);
    [-4.0, -2.0, -1.0, 1.0, 2.0, 4.0]
        .iter()
        .map(|k| {
            let d = k * cfg.distinct_m;
            let pose = Pose2 {
                north_m: best.1.north_m + d * dir.cos(),
                east_m: best.1.east_m + d * dir.sin(),
                yaw_rad: best.1.yaw_rad,
            };
            score(&pose, segs, walls, cfg).score
        })
        .fold(f64::NEG_INFINITY, f64::max)
}

/// The best of `start` shifted along its main wall direction (see `SearchConfig::slide_m`);
/// `start` itself on a tie.
fn slide(
    start: (Fit, Pose2),
    segs: &[(Seg, [f64; 2])],
    walls: &[Wall],
    cfg: &SearchConfig,
) -> (Fit, Pose2) {
    let dir = main_direction(&start.0, segs, walls);
    let n = (cfg.slide_m / cfg.slide_step_m.max(1e-3)).floor() as i32;
    let origin = start.1;
    let mut best = start;
    for k in (-n..=n).filter(|&k| k != 0) {
        let d = k as f64 * cfg.slide_step_m;
        let pose = Pose2 {
            north_m: origin.north_m + d * dir.cos(),
            east_m: origin.east_m + d * dir.sin(),
            yaw_rad: origin.yaw_rad,
        };
        let fit = score(&pose, segs, walls, cfg);
        if fit.score > best.0.score {
            best = (fit, pose);
        }
    }
    best
}

/// The best-scoring pose, among the refined candidates and the rest, that is away from `best`
/// and explains the segments differently.
fn rival(
    best: &(Fit, Pose2),
    cands: &[(Fit, Pose2)],
    scored: &[(Fit, Pose2)],
    segs: &[(Seg, [f64; 2])],
    cfg: &SearchConfig,
) -> Option<(f64, Pose2)> {
    let mut all: Vec<&(Fit, Pose2)> = cands
        .iter()
        .chain(scored)
        .filter(|(_, p)| distinct(p, &best.1, cfg))
        .collect();
    all.sort_by(|a, b| b.0.score.total_cmp(&a.0.score));
    all.into_iter()
        .find(|(f, _)| explains_differently(&best.0, f, segs, cfg))
        .map(|(f, p)| (f.score, *p))
}

/// The number of distinct scans among `lines` (lines of one scan share the scanner's pose).
fn scans(lines: &[SearchLine]) -> usize {
    let mut seen = std::collections::HashSet::new();
    for l in lines {
        let o = l.q_h_i * l.ext.p_i_l + l.p_h_i;
        seen.insert([o.x, o.y, o.z].map(f64::to_bits));
    }
    seen.len()
}

fn distinct(a: &Pose2, b: &Pose2, cfg: &SearchConfig) -> bool {
    let d = ((a.north_m - b.north_m).powi(2) + (a.east_m - b.east_m).powi(2)).sqrt();
    d > cfg.distinct_m || wrap_angle(a.yaw_rad - b.yaw_rad).abs() > cfg.distinct_deg.to_radians()
}

/// Search the pose of I at the reference time of `lines` (see the module doc and [`SearchLine`]).
pub fn search(
    lines: &[SearchLine],
    map: &[Plane],
    prior: &SearchPrior,
    cfg: &SearchConfig,
) -> Result<SearchResult, SearchError> {
    if !(prior.radius_m.is_finite()
        && prior.radius_m > 0.0
        && prior.center.iter().all(|v| v.is_finite()))
    {
        return Err(SearchError::BadPrior);
    }
    if !lines.iter().all(|l| {
        l.q_h_i
            .coords
            .iter()
            .chain(l.p_h_i.iter())
            .all(|v| v.is_finite())
            && l.line.endpoints.iter().flatten().all(|v| v.is_finite())
    }) {
        return Err(SearchError::NonFinite);
    }
    let segs = segments(lines, prior, cfg);
    let walls = walls(map, prior, cfg);
    let mut hyps = Vec::new();
    for (s, _) in &segs {
        for w in &walls {
            hypotheses(s, w, prior, &mut hyps);
        }
    }
    corner_hypotheses(
        &segs,
        &walls,
        prior,
        cfg.angle_tol_deg.to_radians(),
        &mut hyps,
    );
    // the same façade in consecutive scans proposes the same poses: keep one of each
    let mut seen = std::collections::HashSet::new();
    hyps.retain(|h| {
        seen.insert((
            (h.north_m * 4.0).round() as i64,
            (h.east_m * 4.0).round() as i64,
            (h.yaw_rad.to_degrees() * 4.0).round() as i64,
        ))
    });
    let mut scored: Vec<(Fit, Pose2)> = hyps
        .iter()
        .map(|h| (score(h, &segs, &walls, cfg), *h))
        .filter(|(f, _)| f.score > 0.0)
        .collect();
    scored.sort_by(|a, b| b.0.score.total_cmp(&a.0.score));
    let mut res = SearchResult {
        pose: None,
        score_m: 0.0,
        runner_up_m: 0.0,
        runner_up: None,
        ridge_m: 0.0,
        segments_used: segs.len(),
        segments_consistent: 0,
        scans: scans(lines),
        hypotheses: hyps.len(),
        confident: false,
    };
    let cands = refine_best(&scored, &segs, &walls, cfg);
    let Some(best) = cands.first() else {
        return Ok(res);
    };
    let (pose, s_best, n_best) = (best.1, best.0.score, best.0.whole);
    let runner_up = rival(best, &cands, &scored, &segs, cfg);
    res.runner_up_m = runner_up.map_or(0.0, |r| r.0.max(0.0));
    res.runner_up = runner_up.map(|r| r.1);
    res.pose = Some(pose);
    res.score_m = s_best;
    res.segments_consistent = n_best;
    res.ridge_m = ridge(best, &segs, &walls, cfg);
    res.confident = s_best >= cfg.min_score_m
        && n_best >= cfg.min_segments
        && res.runner_up_m <= cfg.ambiguity_ratio * s_best
        && s_best - res.ridge_m >= cfg.ridge_drop_per_scan_m * res.scans as f64;
    Ok(res)
}
