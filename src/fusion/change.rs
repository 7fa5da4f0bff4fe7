//! A vehicle's map evidence over one pass, from its filter's LIDAR reports
//! ([`LidarReport`] with the scan's pose): per mapped plane the scans it was in clear view and
//! associated in, and its offset from the seen wall; walls seen repeatedly where nothing is
//! mapped. The fleet's map server combines passes (`map::change::Aggregator`).
//!
//! - **Clear view**: rays of the scan plane every `ray_step_deg` within ±`view_half_angle_deg`
//!   of the scanner's axis; a plane is in clear view when it is the nearest mapped plane along
//!   at least `min_rays` of them, within `view_range_frac` of the range, at an incidence of at
//!   least `min_incidence_deg` to its surface.
//! - **Offset** of a plane: the signed distance `π·p − d` of the associated lines' midpoints
//!   placed in G with the pre-update estimate; its 1σ per pass is
//!   `(mean πᵀ P_pp π + mean σ_ρ² / n)^½` — the position error is shared by a pass's scans, so
//!   it does not average down.
//! - **Unmatched lines** are clustered by their line in G as they arrive, each cluster kept as
//!   running sums. A cluster not extended for `cluster_idle_scans` scans that has fewer than
//!   `new_min_scans` scans is dropped: a wall must be seen in that many scans of one visit
//!   (clutter — trees, cars, people — opens a cluster nearly every scan: kept, a 10-minute
//!   pass of the soak drive grew them to 3.8 MB). At most [`MAX_CLUSTERS`] are open; a line
//!   that would open one more is counted ([`EvidenceCollector::dropped_lines`]). A cluster
//!   near a plane that was in view but missed (parallel, within `moved_max_offset_m`) is that
//!   plane moved: its offset is the cluster's. A cluster on no plane, seen in `new_min_scans` scans and `new_min_length_m`
//!   long, is a new wall (its heights a stated band about the scan plane: a 2D scanner sees one).

use super::filter::{LidarReport, ScanPose};
use crate::conventions::Vec3;
use crate::lidar::ExtractedLine;
use crate::map::change::{NewWall, Offset, PassEvidence, PlaneEvidence};
use crate::map::Plane;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The vehicle side's thresholds (see the module doc).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvidenceConfig {
    pub view_half_angle_deg: f64,
    pub ray_step_deg: f64,
    pub min_rays: u32,
    pub view_range_frac: f64,
    pub min_incidence_deg: f64,
    /// Planes in view for fewer scans are not reported.
    pub min_report_scans: u32,
    pub new_min_scans: u32,
    pub new_min_length_m: f64,
    /// Unmatched lines of one wall: azimuth (deg) and offset (m) within these.
    pub cluster_angle_deg: f64,
    pub cluster_offset_m: f64,
    /// An unmatched wall parallel to a missed plane within this (m) is that plane moved.
    pub moved_max_offset_m: f64,
    /// A new wall's extent: from this far above the scan plane to this far below it (m).
    pub new_wall_up_m: f64,
    pub new_wall_down_m: f64,
    /// An unmatched cluster not extended for this many scans, with fewer than
    /// `new_min_scans`, is closed and dropped.
    pub cluster_idle_scans: u32,
}

/// Open clusters of unmatched lines at most (a pass's memory: ~180 bytes each).
pub const MAX_CLUSTERS: usize = 4096;

impl Default for EvidenceConfig {
    fn default() -> Self {
        EvidenceConfig {
            view_half_angle_deg: 80.0,
            ray_step_deg: 2.0,
            min_rays: 4,
            view_range_frac: 0.8,
            min_incidence_deg: 20.0,
            min_report_scans: 5,
            new_min_scans: 10,
            new_min_length_m: 6.0,
            cluster_angle_deg: 3.0,
            cluster_offset_m: 0.3,
            moved_max_offset_m: 2.0,
            new_wall_up_m: 3.0,
            new_wall_down_m: 2.5,
            cluster_idle_scans: 50,
        }
    }
}

/// Per-plane sums over a pass.
#[derive(Debug, Clone, Default)]
struct Tally {
    in_view: u32,
    seen: u32,
    n: u32,
    sum_offset: f64,
    sum_pos_var: f64,
    sum_line_var: f64,
}

/// One unmatched line in G: end points (north, east), the scan plane's down coordinate there,
/// the variance of the line across itself, and the scan it came from.
#[derive(Debug, Clone, Copy)]
struct Seg {
    a: [f64; 2],
    b: [f64; 2],
    down: f64,
    var: f64,
    scan: u64,
}

/// Unmatched lines on one line in G, as the sums its fit needs: the end points' moments about
/// the first line's start `r.a` (centred, so that city coordinates lose no precision), the
/// extreme end points along `r`, and the lines' count, variance, down coordinate and scans.
#[derive(Debug, Clone, Copy)]
struct Cluster {
    /// The cluster's first line: membership is judged against it.
    r: Seg,
    /// The members' span along `r` (m from `r.a`).
    span: [f64; 2],
    sum: [f64; 2],
    /// Σx², Σxy, Σy² of the end points relative to `r.a`.
    sum_sq: [f64; 3],
    lo: [f64; 2],
    hi: [f64; 2],
    segs: u32,
    sum_var: f64,
    sum_down: f64,
    scans: u32,
    last_scan: u64,
}

impl Cluster {
    fn new(s: Seg) -> Self {
        let len = (s.b[0] - s.a[0]).hypot(s.b[1] - s.a[1]);
        let mut c = Cluster {
            r: s,
            span: [0.0, len],
            sum: [0.0; 2],
            sum_sq: [0.0; 3],
            lo: s.a,
            hi: s.b,
            segs: 0,
            sum_var: 0.0,
            sum_down: 0.0,
            scans: 0,
            last_scan: 0,
        };
        c.add(s, (0.0, len));
        c
    }

    /// `s` joins; `(s0, s1)` is its span along `r`.
    fn add(&mut self, s: Seg, (s0, s1): (f64, f64)) {
        self.span = [self.span[0].min(s0), self.span[1].max(s1)];
        for p in [s.a, s.b] {
            let (x, y) = (p[0] - self.r.a[0], p[1] - self.r.a[1]);
            self.sum[0] += x;
            self.sum[1] += y;
            self.sum_sq[0] += x * x;
            self.sum_sq[1] += x * y;
            self.sum_sq[2] += y * y;
        }
        let r = self.r;
        let along = |p: [f64; 2]| along_line(&r, p);
        let (ea, eb) = if along(s.a) <= along(s.b) {
            (s.a, s.b)
        } else {
            (s.b, s.a)
        };
        if along(ea) < along(self.lo) {
            self.lo = ea;
        }
        if along(eb) > along(self.hi) {
            self.hi = eb;
        }
        self.segs += 1;
        self.sum_var += s.var;
        self.sum_down += s.down;
        if self.scans == 0 || s.scan != self.last_scan {
            self.scans += 1;
            self.last_scan = s.scan;
        }
    }
}

/// Where `p` lies along the line of `r` (m from `r.a`).
fn along_line(r: &Seg, p: [f64; 2]) -> f64 {
    let (dn, de) = (r.b[0] - r.a[0], r.b[1] - r.a[1]);
    let l = dn.hypot(de).max(1e-9);
    (dn * (p[0] - r.a[0]) + de * (p[1] - r.a[1])) / l
}

/// The evidence of the pass under way.
#[derive(Debug, Clone, Default)]
pub struct EvidenceCollector {
    pub cfg: EvidenceConfig,
    tallies: BTreeMap<u32, Tally>,
    clusters: Vec<Cluster>,
    scans: u64,
    dropped_lines: u64,
}

impl EvidenceCollector {
    pub fn new(cfg: EvidenceConfig) -> Self {
        EvidenceCollector {
            cfg,
            ..Default::default()
        }
    }

    /// Scans taken since the last [`Self::finish`].
    pub fn scans(&self) -> u64 {
        self.scans
    }

    /// Unmatched lines of the pass that found [`MAX_CLUSTERS`] open and were not kept.
    pub fn dropped_lines(&self) -> u64 {
        self.dropped_lines
    }

    /// One aided scan: its report, its lines, the map it was associated against.
    pub fn add_scan(
        &mut self,
        rep: &LidarReport,
        lines: &[ExtractedLine],
        planes: &[Plane],
        range_max_m: f64,
    ) {
        let Some(pose) = rep.pose else { return };
        self.scans += 1;
        let near: Vec<&Plane> = planes
            .iter()
            .filter(|p| (p.extent.center() - pose.p_g_l).norm() <= range_max_m + p.extent.radius())
            .collect();
        let in_view = self.clear_view(&pose, &near, range_max_m);
        for id in &in_view {
            self.tallies.entry(*id).or_default().in_view += 1;
        }
        for (li, l) in lines.iter().enumerate() {
            let plane_id = rep.lines.get(li).and_then(|r| r.plane_id);
            let (a, b) = endpoints_in_g(&pose, l);
            match plane_id.and_then(|id| near.iter().find(|p| p.id == id)) {
                Some(pl) => self.tally_line(pl, &pose, l, &a, &b, in_view.contains(&pl.id)),
                None if (b - a).xy().norm() >= 1.0 => self.add_unmatched(Seg {
                    a: [a.x, a.y],
                    b: [b.x, b.y],
                    down: 0.5 * (a.z + b.z),
                    var: line_var(&pose, l, &a, &b),
                    scan: self.scans,
                }),
                None => {}
            }
        }
        self.close_idle_clusters();
    }

    /// Drops the clusters that were not extended for `cluster_idle_scans` scans and cannot
    /// become evidence (see the module doc).
    fn close_idle_clusters(&mut self) {
        let (now, idle) = (self.scans, u64::from(self.cfg.cluster_idle_scans));
        let min_scans = self.cfg.new_min_scans;
        self.clusters
            .retain(|c| c.scans >= min_scans || now.saturating_sub(c.last_scan) <= idle);
    }

    fn tally_line(
        &mut self,
        pl: &Plane,
        pose: &ScanPose,
        l: &ExtractedLine,
        a: &Vec3,
        b: &Vec3,
        in_view: bool,
    ) {
        let t = self.tallies.entry(pl.id).or_default();
        if in_view {
            t.seen += 1;
        }
        let mid = (a + b) * 0.5;
        t.n += 1;
        t.sum_offset += pl.normal.dot(&mid) - pl.d;
        t.sum_pos_var += (pl.normal.transpose() * pose.p_pos * pl.normal)[0].max(0.0);
        t.sum_line_var += l.cov[(1, 1)].max(0.0);
    }

    /// Greedy clustering of unmatched lines by their line in G: azimuth and offset within the
    /// limits of the cluster's first line, and within 2 m along of the cluster's span so far.
    fn add_unmatched(&mut self, s: Seg) {
        let cos_max = self.cfg.cluster_angle_deg.to_radians().cos();
        let max_off = self.cfg.cluster_offset_m;
        let hit = self.clusters.iter_mut().find_map(|c| {
            on_line(&c.r, &s, cos_max, max_off)
                .filter(|(s0, s1)| *s0 <= c.span[1] + 2.0 && *s1 >= c.span[0] - 2.0)
                .map(|x| (c, x))
        });
        if let Some((c, span)) = hit {
            c.add(s, span);
        } else if self.clusters.len() >= MAX_CLUSTERS {
            self.dropped_lines += 1;
        } else {
            self.clusters.push(Cluster::new(s));
        }
    }

    /// Clusters of unmatched lines in the pass under way (their memory is the pass's).
    pub fn unmatched_clusters(&self) -> usize {
        self.clusters.len()
    }

    /// The planes nearest along at least `min_rays` rays of the scan plane (see module doc).
    fn clear_view(&self, pose: &ScanPose, near: &[&Plane], range_max_m: f64) -> Vec<u32> {
        let c = &self.cfg;
        let mut hits: BTreeMap<u32, u32> = BTreeMap::new();
        let (half, step) = (c.view_half_angle_deg, c.ray_step_deg.max(0.1));
        let sin_inc = c.min_incidence_deg.to_radians().sin();
        let mut th = -half;
        while th <= half + 1e-9 {
            let r = th.to_radians();
            let d = pose.q_g_l * Vec3::new(r.cos(), r.sin(), 0.0);
            let nearest = near
                .iter()
                .filter_map(|p| rect_hit(p, &pose.p_g_l, &d).map(|t| (t, p)))
                .min_by(|x, y| x.0.total_cmp(&y.0));
            if let Some((t, p)) = nearest {
                if t <= c.view_range_frac * range_max_m && p.normal.dot(&d).abs() >= sin_inc {
                    *hits.entry(p.id).or_default() += 1;
                }
            }
            th += step;
        }
        hits.into_iter()
            .filter(|(_, n)| *n >= c.min_rays)
            .map(|(id, _)| id)
            .collect()
    }

    /// The pass's evidence against `planes`; starts a new pass.
    pub fn finish(&mut self, planes: &[Plane]) -> PassEvidence {
        let clusters = std::mem::take(&mut self.clusters);
        let tallies = std::mem::take(&mut self.tallies);
        self.scans = 0;
        self.dropped_lines = 0;
        let mut moved: BTreeMap<u32, Offset> = BTreeMap::new();
        let mut new_walls = Vec::new();
        for c in &clusters {
            match self.explain(c, planes, &tallies) {
                Explained::Mapped => {}
                Explained::Moved(id, o) => {
                    moved.entry(id).or_insert(o);
                }
                Explained::New(w) => new_walls.push(w),
            }
        }
        let planes_ev = tallies
            .iter()
            .filter(|(_, t)| t.in_view >= self.cfg.min_report_scans)
            .map(|(id, t)| PlaneEvidence {
                plane_id: *id,
                in_view: t.in_view,
                seen: t.seen.min(t.in_view),
                offset: moved
                    .get(id)
                    .copied()
                    .or_else(|| residual_offset(t, &self.cfg)),
            })
            .collect();
        new_walls.truncate(crate::map::change::MAX_NEW_WALLS);
        PassEvidence {
            planes: planes_ev,
            new_walls,
        }
    }

    /// What an unmatched cluster is: part of a mapped plane, a missed plane moved, or new.
    fn explain(&self, c: &Cluster, planes: &[Plane], tallies: &BTreeMap<u32, Tally>) -> Explained {
        let c_cfg = &self.cfg;
        let Some(fit) = fit_line(c) else {
            return Explained::Mapped;
        };
        let cos_max = c_cfg.cluster_angle_deg.to_radians().cos();
        let mut nearest: Option<(f64, &Plane)> = None;
        for p in planes.iter().filter(|p| p.vertical) {
            let nh = Vec3::new(p.normal.x, p.normal.y, 0.0);
            if nh.norm() < 0.9 || (nh.x * fit.n[0] + nh.y * fit.n[1]).abs() < cos_max {
                continue;
            }
            if !overlaps(p, &fit) {
                continue;
            }
            let off =
                p.normal.x * fit.mid[0] + p.normal.y * fit.mid[1] + p.normal.z * fit.down - p.d;
            if off.abs() <= c_cfg.moved_max_offset_m
                && nearest.is_none_or(|(o, _)| off.abs() < o.abs())
            {
                nearest = Some((off, p));
            }
        }
        if let Some((off, p)) = nearest {
            let missed = tallies.get(&p.id).is_some_and(|t| {
                t.in_view >= c_cfg.min_report_scans && (t.seen as f64) <= 0.1 * t.in_view as f64
            });
            return if off.abs() > c_cfg.cluster_offset_m
                && missed
                && fit.scans >= c_cfg.new_min_scans
            {
                Explained::Moved(
                    p.id,
                    Offset {
                        m: off,
                        sigma_m: fit.sigma_d,
                        scans: fit.scans,
                    },
                )
            } else {
                Explained::Mapped
            };
        }
        if fit.scans >= c_cfg.new_min_scans && fit.length >= c_cfg.new_min_length_m {
            return Explained::New(NewWall {
                a_ne: fit.a,
                b_ne: fit.b,
                down_top: fit.down - c_cfg.new_wall_up_m,
                down_bottom: fit.down + c_cfg.new_wall_down_m,
                sigma_d_m: fit.sigma_d,
                sigma_azimuth_rad: fit.sigma_azimuth,
                scans: fit.scans,
            });
        }
        Explained::Mapped
    }
}

enum Explained {
    Mapped,
    Moved(u32, Offset),
    New(NewWall),
}

/// A plane's offset from its associated lines, when seen in enough scans.
fn residual_offset(t: &Tally, cfg: &EvidenceConfig) -> Option<Offset> {
    if t.n < cfg.min_report_scans {
        return None;
    }
    let n = t.n as f64;
    let var = t.sum_pos_var / n + t.sum_line_var / n / n;
    (var > 0.0).then(|| Offset {
        m: t.sum_offset / n,
        sigma_m: var.sqrt().max(1e-3),
        scans: t.n,
    })
}

/// A line's end points in G (the scan plane's z = 0 in L).
fn endpoints_in_g(pose: &ScanPose, l: &ExtractedLine) -> (Vec3, Vec3) {
    let g = |e: [f64; 2]| pose.p_g_l + pose.q_g_l * Vec3::new(e[0], e[1], 0.0);
    (g(l.endpoints[0]), g(l.endpoints[1]))
}

/// Variance of a line across itself in G: the position's along the line's normal, and ρ's.
fn line_var(pose: &ScanPose, l: &ExtractedLine, a: &Vec3, b: &Vec3) -> f64 {
    let t = (b - a).xy();
    let n = Vec3::new(-t.y, t.x, 0.0) / t.norm().max(1e-9);
    (n.transpose() * pose.p_pos * n)[0].max(0.0) + l.cov[(1, 1)].max(0.0)
}

/// The ray parameter where `o + t d` meets the plane's extent (t > 0).
fn rect_hit(p: &Plane, o: &Vec3, d: &Vec3) -> Option<f64> {
    let den = p.normal.dot(d);
    if den.abs() < 1e-9 {
        return None;
    }
    let t = (p.d - p.normal.dot(o)) / den;
    if t <= 0.0 {
        return None;
    }
    let (s, tt) = p.extent.coords(&(o + d * t));
    ((0.0..=1.0).contains(&s) && (0.0..=1.0).contains(&tt)).then_some(t)
}

/// A cluster's line: unit normal and end points (north, east), the scan plane's mean down
/// coordinate, and the 1σs of its offset and azimuth.
#[derive(Debug, Clone, Copy)]
struct Fit {
    n: [f64; 2],
    a: [f64; 2],
    b: [f64; 2],
    mid: [f64; 2],
    down: f64,
    length: f64,
    scans: u32,
    sigma_d: f64,
    sigma_azimuth: f64,
}

/// Total least squares through the cluster's end points (from its moments); the extent is the
/// span of its extreme points on the fitted line.
fn fit_line(c: &Cluster) -> Option<Fit> {
    // two end points per line
    let n_pts = 2.0 * c.segs as f64;
    if n_pts < 4.0 {
        return None;
    }
    let m = [c.sum[0] / n_pts, c.sum[1] / n_pts];
    let sxx = c.sum_sq[0] - n_pts * m[0] * m[0];
    let sxy = c.sum_sq[1] - n_pts * m[0] * m[1];
    let syy = c.sum_sq[2] - n_pts * m[1] * m[1];
    // direction: the principal axis of the scatter
    let th = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let t = [th.cos(), th.sin()];
    let n = [-t[1], t[0]];
    let mean = [c.r.a[0] + m[0], c.r.a[1] + m[1]];
    let along = |p: &[f64; 2]| t[0] * (p[0] - mean[0]) + t[1] * (p[1] - mean[1]);
    let (l0, l1) = (along(&c.lo), along(&c.hi));
    let (lo, hi) = (l0.min(l1), l0.max(l1));
    // Σ across² about the mean: the scatter along the normal
    let across_sq = n[0] * n[0] * sxx + 2.0 * n[0] * n[1] * sxy + n[1] * n[1] * syy;
    let resid_var = across_sq.max(0.0) / (n_pts - 2.0);
    let segs = c.segs as f64;
    let length = hi - lo;
    let point = |s: f64| [mean[0] + t[0] * s, mean[1] + t[1] * s];
    let sigma_d = (c.sum_var / segs + resid_var / c.scans.max(1) as f64)
        .sqrt()
        .max(1e-3);
    Some(Fit {
        n,
        a: point(lo),
        b: point(hi),
        mid: mean,
        down: c.sum_down / segs,
        length,
        scans: c.scans,
        sigma_d,
        sigma_azimuth: (sigma_d * 12f64.sqrt() / length.max(1.0)).clamp(1e-4, 0.5),
    })
}

/// Does the fitted segment overlap the plane's extent along the plane's first edge?
fn overlaps(p: &Plane, f: &Fit) -> bool {
    let to3 = |q: [f64; 2]| Vec3::new(q[0], q[1], p.extent.origin.z);
    let (s0, _) = p.extent.coords(&to3(f.a));
    let (s1, _) = p.extent.coords(&to3(f.b));
    s0.min(s1) <= 1.0 && s0.max(s1) >= 0.0
}

/// The span of `s` along the line of `r` (from `r.a`), when `s` lies on that line.
fn on_line(r: &Seg, s: &Seg, cos_max: f64, max_off: f64) -> Option<(f64, f64)> {
    let (dn, de) = (r.b[0] - r.a[0], r.b[1] - r.a[1]);
    let l = dn.hypot(de).max(1e-9);
    let tr = [dn / l, de / l];
    let (sn, se) = (s.b[0] - s.a[0], s.b[1] - s.a[1]);
    let ls = sn.hypot(se).max(1e-9);
    if ((tr[0] * sn + tr[1] * se) / ls).abs() < cos_max {
        return None;
    }
    let n = [-tr[1], tr[0]];
    let off = |p: [f64; 2]| n[0] * (p[0] - r.a[0]) + n[1] * (p[1] - r.a[1]);
    let along = |p: [f64; 2]| tr[0] * (p[0] - r.a[0]) + tr[1] * (p[1] - r.a[1]);
    let (a, b) = (along(s.a), along(s.b));
    (off(s.a).abs() <= max_off && off(s.b).abs() <= max_off).then_some((a.min(b), a.max(b)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::{Mat3, Quat};
    use crate::fusion::filter::LineReport;
    use nalgebra::Matrix2;

    /// A scan from `(north, 0)` looking north, with one unmatched line: a wall 10 m east,
    /// seen from 5 m behind to 5 m ahead of the scanner.
    fn scan_of_east_wall(north: f64, t_ns: i64) -> (LidarReport, ExtractedLine) {
        let pose = ScanPose {
            p_g_l: Vec3::new(north, 0.0, -1.5),
            q_g_l: Quat::identity(),
            p_pos: Mat3::identity() * 1e-4,
        };
        let line = ExtractedLine {
            t_ns,
            phi: std::f64::consts::FRAC_PI_2,
            rho: 10.0,
            cov: Matrix2::new(1e-6, 0.0, 0.0, 1e-4),
            n_points: 40,
            endpoints: [[-5.0, 10.0], [5.0, 10.0]],
            rms_m: 0.01,
            chi2_per_dof: 1.0,
            iterations: 1,
        };
        let rep = LidarReport {
            lines: vec![LineReport {
                line: 0,
                plane_id: None,
                predicted: None,
                residual: None,
                s: None,
                nis: None,
            }],
            associated: 0,
            gated_out: 0,
            ambiguous: 0,
            predictions: vec![],
            pose: Some(pose),
        };
        (rep, line)
    }

    /// A pass keeps sums, not segments: 10 000 scans of one wall are one cluster, and the new
    /// wall reported is that wall (east 10 m, north −5 … 1004 m).
    #[test]
    fn a_long_pass_along_one_wall_is_one_cluster() {
        let mut c = EvidenceCollector::new(EvidenceConfig::default());
        for k in 0..10_000 {
            let (rep, line) = scan_of_east_wall(0.1 * k as f64, k);
            c.add_scan(&rep, &[line], &[], 30.0);
            assert_eq!(c.unmatched_clusters(), 1, "scan {k}");
        }
        let ev = c.finish(&[]);
        assert_eq!(ev.new_walls.len(), 1);
        let w = &ev.new_walls[0];
        let (lo, hi) = (w.a_ne[0].min(w.b_ne[0]), w.a_ne[0].max(w.b_ne[0]));
        assert!(
            (lo + 5.0).abs() < 1e-6 && (hi - 1004.9).abs() < 1e-6,
            "{w:?}"
        );
        assert!((w.a_ne[1] - 10.0).abs() < 1e-9 && (w.b_ne[1] - 10.0).abs() < 1e-9);
        assert_eq!(w.scans, 10_000);
        assert!((w.down_top - (-1.5 - 3.0)).abs() < 1e-9);
        assert_eq!(c.unmatched_clusters(), 0, "finish starts a new pass");
    }

    /// Clutter (a short unmatched line somewhere new in every scan) does not accumulate: a
    /// cluster seen in fewer than `new_min_scans` scans closes once idle for
    /// `cluster_idle_scans`, and a wall that qualified stays open however long ago it was seen.
    #[test]
    fn clutter_closes_and_walls_stay() {
        let cfg = EvidenceConfig::default();
        let idle = cfg.cluster_idle_scans as usize;
        let mut c = EvidenceCollector::new(cfg);
        for k in 0..20 {
            let (rep, line) = scan_of_east_wall(0.1 * k as f64, k);
            c.add_scan(&rep, &[line], &[], 30.0);
        }
        for k in 20..5000i64 {
            // 50 m further north each scan: nothing joins anything
            let (rep, line) = scan_of_east_wall(1000.0 + 50.0 * k as f64, k);
            c.add_scan(&rep, &[line], &[], 30.0);
            assert!(c.unmatched_clusters() <= idle + 2, "scan {k}");
        }
        assert_eq!(c.dropped_lines(), 0);
        let ev = c.finish(&[]);
        assert_eq!(ev.new_walls.len(), 1, "the wall of the first 20 scans");
        assert_eq!(ev.new_walls[0].scans, 20);
    }

    /// Past [`MAX_CLUSTERS`] open clusters a new line is counted, not kept.
    #[test]
    fn open_clusters_are_bounded() {
        let cfg = EvidenceConfig {
            cluster_idle_scans: u32::MAX,
            ..Default::default()
        };
        let mut c = EvidenceCollector::new(cfg);
        for k in 0..(MAX_CLUSTERS as i64 + 10) {
            let (rep, line) = scan_of_east_wall(50.0 * k as f64, k);
            c.add_scan(&rep, &[line], &[], 30.0);
        }
        assert_eq!(c.unmatched_clusters(), MAX_CLUSTERS);
        assert_eq!(c.dropped_lines(), 10);
        c.finish(&[]);
        assert_eq!(c.dropped_lines(), 0);
    }
}
