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
//! car is). A hypothesis scores the total length of the segments that lie on some wall: direction
//! within `angle_tol_deg`, both ends within `lateral_tol_m` of the wall's line and on its extent
//! (± `along_tol_m`), and no segment seen through a mapped wall. The best hypothesis is refined by
//! least squares on the consistent pairs; it is *confident* only if the runner-up (a pose at
//! least `distinct_m` / `distinct_deg` away) scores clearly less.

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
    pub segments_used: usize,
    pub segments_consistent: usize,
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

/// Segments of the lines in H: ends in L → I (extrinsics) → H (the body pose at the scan).
fn segments(lines: &[SearchLine], cfg: &SearchConfig) -> Vec<(Seg, [f64; 2])> {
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
            out.push(Wall {
                a,
                b,
                len,
                u,
                dir: d[1].atan2(d[0]),
            });
        }
    }
    out
}

/// Whether segment ends `p, q` (in G) lie on wall `w`.
fn on_wall(p: [f64; 2], q: [f64; 2], w: &Wall, cfg: &SearchConfig) -> bool {
    let (dp, dq) = (sub(p, w.a), sub(q, w.a));
    if cross(w.u, dp).abs() > cfg.lateral_tol_m || cross(w.u, dq).abs() > cfg.lateral_tol_m {
        return false;
    }
    let (sp, sq) = (dot(w.u, dp), dot(w.u, dq));
    let t = cfg.along_tol_m;
    sp >= -t && sp <= w.len + t && sq >= -t && sq <= w.len + t
}

/// Whether the open segment `o → p` crosses wall `w` (short of `p` by the lateral tolerance).
fn crosses(o: [f64; 2], p: [f64; 2], w: &Wall, margin: f64) -> bool {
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
    t > 0.0 && t < 1.0 - margin / rl && u > 0.0 && u < 1.0
}

/// The consistent (segment, wall) pairs of a pose and their total length; a segment seen through
/// a wall makes the pose impossible (score 0).
fn score(
    pose: &Pose2,
    segs: &[(Seg, [f64; 2])],
    walls: &[Wall],
    cfg: &SearchConfig,
) -> (f64, Vec<(usize, usize)>) {
    let t = [pose.north_m, pose.east_m];
    let tol = cfg.angle_tol_deg.to_radians();
    let mut total = 0.0;
    let mut pairs = Vec::new();
    for (si, (s, o)) in segs.iter().enumerate() {
        let to_g = |p: [f64; 2]| {
            let r = rot(pose.yaw_rad, p);
            [r[0] + t[0], r[1] + t[1]]
        };
        let (p, q, og) = (to_g(s.a), to_g(s.b), to_g(*o));
        let dir = s.dir + pose.yaw_rad;
        for (wi, w) in walls.iter().enumerate() {
            let da = wrap_angle(2.0 * (dir - w.dir)).abs() * 0.5;
            if da < tol && on_wall(p, q, w, cfg) {
                total += s.len;
                pairs.push((si, wi));
                break;
            }
        }
        let mid = [(p[0] + q[0]) * 0.5, (p[1] + q[1]) * 0.5];
        let m = cfg.lateral_tol_m * 2.0;
        if walls
            .iter()
            .any(|w| crosses(og, mid, w, m) || crosses(og, p, w, m) || crosses(og, q, w, m))
        {
            return (0.0, Vec::new());
        }
    }
    (total, pairs)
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
    let segs = segments(lines, cfg);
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
    let mut scored: Vec<(f64, Pose2)> = hyps
        .iter()
        .map(|h| (score(h, &segs, &walls, cfg).0, *h))
        .filter(|(s, _)| *s > 0.0)
        .collect();
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut res = SearchResult {
        pose: None,
        score_m: 0.0,
        runner_up_m: 0.0,
        segments_used: segs.len(),
        segments_consistent: 0,
        hypotheses: hyps.len(),
        confident: false,
    };
    let Some(&(_, best)) = scored.first() else {
        return Ok(res);
    };
    let (_, pairs) = score(&best, &segs, &walls, cfg);
    let refined = refine(&best, &segs, &walls, &pairs);
    let (s_ref, pairs_ref) = score(&refined, &segs, &walls, cfg);
    let (pose, s_best, n_best) = if s_ref >= scored[0].0 {
        (refined, s_ref, pairs_ref.len())
    } else {
        (best, scored[0].0, pairs.len())
    };
    res.runner_up_m = scored
        .iter()
        .find(|(_, h)| distinct(h, &pose, cfg))
        .map_or(0.0, |s| s.0);
    res.pose = Some(pose);
    res.score_m = s_best;
    res.segments_consistent = n_best;
    res.confident = s_best >= cfg.min_score_m
        && n_best >= cfg.min_segments
        && res.runner_up_m <= cfg.ambiguity_ratio * s_best;
    Ok(res)
}
