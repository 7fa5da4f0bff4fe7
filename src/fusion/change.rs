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
//! - **Unmatched lines** are clustered by their line in G. A cluster near a plane that was in
//!   view but missed (parallel, within `moved_max_offset_m`) is that plane moved: its offset is
//!   the cluster's. A cluster on no plane, seen in `new_min_scans` scans and `new_min_length_m`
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
}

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

/// Unmatched lines on one line in G.
#[derive(Debug, Clone, Default)]
struct Cluster {
    segs: Vec<Seg>,
}

/// The evidence of the pass under way.
#[derive(Debug, Clone, Default)]
pub struct EvidenceCollector {
    pub cfg: EvidenceConfig,
    tallies: BTreeMap<u32, Tally>,
    segs: Vec<Seg>,
    scans: u64,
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
                None if (b - a).xy().norm() >= 1.0 => self.segs.push(Seg {
                    a: [a.x, a.y],
                    b: [b.x, b.y],
                    down: 0.5 * (a.z + b.z),
                    var: line_var(&pose, l, &a, &b),
                    scan: self.scans,
                }),
                None => {}
            }
        }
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
        let clusters = cluster(&self.cfg, std::mem::take(&mut self.segs));
        let tallies = std::mem::take(&mut self.tallies);
        self.scans = 0;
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

/// Total least squares through the cluster's end points; the extent is the span of the points.
fn fit_line(c: &Cluster) -> Option<Fit> {
    let pts: Vec<[f64; 2]> = c.segs.iter().flat_map(|s| [s.a, s.b]).collect();
    let n_pts = pts.len() as f64;
    if pts.len() < 4 {
        return None;
    }
    let mean = [
        pts.iter().map(|p| p[0]).sum::<f64>() / n_pts,
        pts.iter().map(|p| p[1]).sum::<f64>() / n_pts,
    ];
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in &pts {
        let (x, y) = (p[0] - mean[0], p[1] - mean[1]);
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
    }
    // direction: the principal axis of the scatter
    let th = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let t = [th.cos(), th.sin()];
    let n = [-t[1], t[0]];
    let along = |p: &[f64; 2]| t[0] * (p[0] - mean[0]) + t[1] * (p[1] - mean[1]);
    let across = |p: &[f64; 2]| n[0] * (p[0] - mean[0]) + n[1] * (p[1] - mean[1]);
    let lo = pts.iter().map(along).fold(f64::INFINITY, f64::min);
    let hi = pts.iter().map(along).fold(f64::NEG_INFINITY, f64::max);
    let resid_var = pts.iter().map(|p| across(p).powi(2)).sum::<f64>() / (n_pts - 2.0);
    let scans = {
        let mut s: Vec<u64> = c.segs.iter().map(|s| s.scan).collect();
        s.dedup();
        s.len() as u32
    };
    let mean_var = c.segs.iter().map(|s| s.var).sum::<f64>() / c.segs.len() as f64;
    let length = hi - lo;
    let point = |s: f64| [mean[0] + t[0] * s, mean[1] + t[1] * s];
    let sigma_d = (mean_var + resid_var / scans.max(1) as f64)
        .sqrt()
        .max(1e-3);
    Some(Fit {
        n,
        a: point(lo),
        b: point(hi),
        mid: mean,
        down: c.segs.iter().map(|s| s.down).sum::<f64>() / c.segs.len() as f64,
        length,
        scans,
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

/// Greedy clustering of unmatched lines by their line in G: azimuth and offset within the
/// limits of the cluster's first line, and within 2 m along of the cluster's span so far.
fn cluster(cfg: &EvidenceConfig, segs: Vec<Seg>) -> Vec<Cluster> {
    let cos_max = cfg.cluster_angle_deg.to_radians().cos();
    let mut out: Vec<(Seg, [f64; 2], Cluster)> = Vec::new();
    for s in segs {
        let hit = out.iter().enumerate().find_map(|(k, (r, span, _))| {
            on_line(r, &s, cos_max, cfg.cluster_offset_m)
                .filter(|(s0, s1)| *s0 <= span[1] + 2.0 && *s1 >= span[0] - 2.0)
                .map(|x| (k, x))
        });
        match hit {
            Some((k, (s0, s1))) => {
                let e = &mut out[k];
                e.1 = [e.1[0].min(s0), e.1[1].max(s1)];
                e.2.segs.push(s);
            }
            None => {
                let len = (s.b[0] - s.a[0]).hypot(s.b[1] - s.a[1]);
                out.push((s, [0.0, len], Cluster { segs: vec![s] }));
            }
        }
    }
    out.into_iter().map(|(_, _, c)| c).collect()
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
