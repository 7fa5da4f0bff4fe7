//! Change detection from the fleet: what one pass of one vehicle says about the map
//! ([`PassEvidence`], made by `fusion::change`), and the [`Aggregator`] that combines passes of
//! many vehicles into proposed map updates.
//!
//! The rule (every threshold in [`ChangeRule`]):
//! - **moved**: at least `min_vehicles` distinct vehicles measured the plane's offset along its
//!   normal; their per-vehicle means `m_v` (σ_v) combine to `δ̂ = Σ w_v m_v / Σ w_v`,
//!   `σ̂ = (Σ w_v)^-½` (`w_v = σ_v⁻²`); proposed when `|δ̂| ≥ min_offset_m`,
//!   `(δ̂/σ̂)² > χ²₁(offset_prob)` and the vehicles agree, `Σ w_v (m_v − δ̂)² ≤ χ²_{k−1}(agree_prob)`.
//! - **removed**: at least `min_vehicles` distinct vehicles had the plane in clear view for at
//!   least `min_in_view` scans and associated it in at most `missing_seen_frac` of them, no
//!   vehicle saw it (≥ `seen_frac`) and none measured an offset (that would make it moved).
//! - **new**: walls reported where no plane is mapped by at least `min_vehicles` distinct
//!   vehicles, the same line (azimuth within `cluster_angle_deg`, offset within
//!   `cluster_offset_m` of the cluster's), agreeing by the same χ² test on their offsets.
//!
//! Evidence a pass formed against an older map than a plane's last change is ignored for that
//! plane. A proposal is a [`MapUpdate`] whose id depends only on what it changes, so the same
//! proposal made twice (a repeated evaluation, two replicas) is applied at most once.
//!
//! The aggregator's state is a function of the passes it took, in the order it took them, and
//! of the changes it was told of ([`Aggregator::settle_change`]), in any order relative to the
//! passes: a change at version `V` drops exactly the evidence formed against a map older than
//! `V` for what it changed, whether that evidence came before or after it. So map-server
//! replicas that take the same stored passes in the store's order, and settle the store's
//! history, reach the same proposals whenever each of them hears of a change.

use super::update::{MapOp, MapUpdate, TileVersion};
use super::Plane;
use crate::conventions::Vec3;
use crate::stats::chi2_quantile;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// An offset of the seen wall from a mapped plane, along the plane's normal (m), and its 1σ.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Offset {
    pub m: f64,
    pub sigma_m: f64,
    /// Scans it was measured in.
    pub scans: u32,
}

/// What one pass says about one mapped plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlaneEvidence {
    pub plane_id: u32,
    /// Scans with the plane in clear view (in range, at a usable incidence, in front of every
    /// other mapped plane along enough beams).
    pub in_view: u32,
    /// Of those, scans in which a line was associated with it.
    pub seen: u32,
    pub offset: Option<Offset>,
}

/// A wall seen repeatedly where no plane is mapped: vertical, over the ground segment
/// `a_ne → b_ne` (north, east; m), between the down coordinates `down_top < down_bottom`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NewWall {
    pub a_ne: [f64; 2],
    pub b_ne: [f64; 2],
    pub down_top: f64,
    pub down_bottom: f64,
    /// 1σ across the wall (m) and of its azimuth (rad).
    pub sigma_d_m: f64,
    pub sigma_azimuth_rad: f64,
    pub scans: u32,
}

impl NewWall {
    fn length(&self) -> f64 {
        (self.b_ne[0] - self.a_ne[0]).hypot(self.b_ne[1] - self.a_ne[1])
    }

    /// Unit normal (north, east) and the offset of the line through `a_ne` from `origin`.
    fn line_about(&self, origin: [f64; 2]) -> ([f64; 2], f64) {
        let (dn, de) = (self.b_ne[0] - self.a_ne[0], self.b_ne[1] - self.a_ne[1]);
        let l = dn.hypot(de).max(1e-9);
        let n = [-de / l, dn / l];
        let c = n[0] * (self.a_ne[0] - origin[0]) + n[1] * (self.a_ne[1] - origin[1]);
        (n, c)
    }

    fn mid(&self) -> [f64; 2] {
        [
            0.5 * (self.a_ne[0] + self.b_ne[0]),
            0.5 * (self.a_ne[1] + self.b_ne[1]),
        ]
    }
}

/// Everything one pass of one vehicle reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PassEvidence {
    pub planes: Vec<PlaneEvidence>,
    pub new_walls: Vec<NewWall>,
}

/// Most planes and new walls one pass may report (a message stays bounded).
pub const MAX_PLANES: usize = 4096;
pub const MAX_NEW_WALLS: usize = 256;

impl PassEvidence {
    /// The rule the evidence breaks, if any (checked on receipt: nothing on the wire is trusted).
    pub fn validate(&self) -> Result<(), &'static str> {
        if self.planes.len() > MAX_PLANES || self.new_walls.len() > MAX_NEW_WALLS {
            return Err("evidence: at most 4096 planes and 256 new walls per pass");
        }
        for p in &self.planes {
            if p.seen > p.in_view {
                return Err("evidence: plane seen in more scans than it was in view");
            }
            if let Some(o) = p.offset {
                if !(o.m.is_finite() && o.m.abs() < 100.0 && o.sigma_m > 0.0 && o.sigma_m < 100.0) {
                    return Err("evidence: offset must be finite (|m| < 100) with 0 < σ < 100 m");
                }
            }
        }
        self.new_walls.iter().try_for_each(validate_wall)
    }
}

fn validate_wall(w: &NewWall) -> Result<(), &'static str> {
    let vals = [
        w.a_ne[0],
        w.a_ne[1],
        w.b_ne[0],
        w.b_ne[1],
        w.down_top,
        w.down_bottom,
    ];
    if !vals.iter().all(|v| v.is_finite() && v.abs() < 1e7) {
        return Err("evidence: new wall coordinates must be finite (|x| < 1e7 m)");
    }
    if !(w.length() > 0.1 && w.length() <= super::plane::MAX_EDGE_M) {
        return Err("evidence: new wall length must be in (0.1, 5000] m");
    }
    if !(w.down_top < w.down_bottom && w.down_bottom - w.down_top <= super::plane::MAX_EDGE_M) {
        return Err("evidence: new wall needs down_top < down_bottom (at most 5000 m apart)");
    }
    if !(w.sigma_d_m > 0.0
        && w.sigma_d_m < 100.0
        && w.sigma_azimuth_rad > 0.0
        && w.sigma_azimuth_rad < 1.0)
    {
        return Err("evidence: new wall 1σ must be in (0, 100) m and (0, 1) rad");
    }
    Ok(())
}

/// The thresholds of the aggregation rule (see the module doc).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChangeRule {
    pub min_vehicles: usize,
    pub min_in_view: u32,
    pub missing_seen_frac: f64,
    pub seen_frac: f64,
    pub min_offset_m: f64,
    pub offset_prob: f64,
    pub agree_prob: f64,
    pub min_new_length_m: f64,
    pub cluster_angle_deg: f64,
    pub cluster_offset_m: f64,
}

impl Default for ChangeRule {
    fn default() -> Self {
        ChangeRule {
            min_vehicles: 3,
            min_in_view: 10,
            missing_seen_frac: 0.1,
            seen_frac: 0.5,
            min_offset_m: 0.2,
            offset_prob: 1.0 - 1e-6,
            agree_prob: 0.999,
            min_new_length_m: 6.0,
            cluster_angle_deg: 3.0,
            cluster_offset_m: 0.5,
        }
    }
}

/// What a proposal changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChangeKind {
    Moved,
    Removed,
    New,
}

/// A proposed change and the evidence behind it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Proposal {
    pub kind: ChangeKind,
    pub plane_id: u32,
    pub vehicles: Vec<String>,
    /// For `Moved`: the combined offset (m) and its 1σ.
    pub offset_m: Option<f64>,
    pub sigma_m: Option<f64>,
    /// The update (its `expected_tiles` are the caller's to fill: see [`Proposal::at_tiles`]).
    pub update: MapUpdate,
}

impl Proposal {
    /// The update, expecting the touched tiles at the given current versions.
    pub fn at_tiles(&self, tiles: Vec<TileVersion>) -> MapUpdate {
        MapUpdate {
            expected_tiles: tiles,
            ..self.update.clone()
        }
    }
}

/// Per-vehicle weighted sums of offsets: (Σw, Σw·m).
type Sums = (f64, f64);

/// Everything the fleet said about one plane since its last change.
#[derive(Debug, Clone, Default)]
struct Tally {
    missing: BTreeSet<String>,
    seen: BTreeSet<String>,
    offsets: BTreeMap<String, Sums>,
}

/// New-wall reports of one place, by vehicle.
#[derive(Debug, Clone)]
struct WallCluster {
    first: NewWall,
    members: BTreeMap<String, Vec<NewWall>>,
}

impl Tally {
    /// Add `other`'s evidence (the same plane, passes formed against another map version).
    fn merge(&mut self, other: &Tally) {
        self.missing.extend(other.missing.iter().cloned());
        self.seen.extend(other.seen.iter().cloned());
        for (v, (w, wm)) in &other.offsets {
            let s = self.offsets.entry(v.clone()).or_default();
            s.0 += w;
            s.1 += wm;
        }
    }
}

/// A new-wall report as taken: its vehicle and the map version its pass was formed against.
#[derive(Debug, Clone)]
struct WallReport {
    vehicle: String,
    map_version: u64,
    wall: NewWall,
}

/// The fleet's evidence, per plane and per place of a new wall.
#[derive(Debug, Clone, Default)]
pub struct Aggregator {
    pub rule: ChangeRule,
    /// Per plane, per map version the passes were formed against: a change at version `V`
    /// drops the tallies of versions below `V` and keeps the rest.
    tallies: BTreeMap<u32, BTreeMap<u64, Tally>>,
    /// The map version at which each plane last changed (evidence formed earlier is stale).
    changed_at: BTreeMap<u32, u64>,
    /// The new-wall reports not stale, in the order taken; `clusters` is made from them.
    walls: Vec<WallReport>,
    clusters: Vec<WallCluster>,
    /// Walls added to the map and the map version they were added at.
    added: Vec<(NewWall, u64)>,
    pub passes: u64,
}

impl Aggregator {
    pub fn new(rule: ChangeRule) -> Aggregator {
        Aggregator {
            rule,
            ..Aggregator::default()
        }
    }

    /// Take one pass of `vehicle`, formed against the map at `map_version`.
    pub fn ingest(&mut self, vehicle: &str, map_version: u64, ev: &PassEvidence) {
        self.passes += 1;
        for p in &ev.planes {
            if self
                .changed_at
                .get(&p.plane_id)
                .is_some_and(|v| map_version < *v)
            {
                continue;
            }
            self.tally_plane(vehicle, map_version, p);
        }
        for w in &ev.new_walls {
            let stale = self
                .added
                .iter()
                .any(|(a, v)| map_version < *v && self.same_line(a, w));
            if !stale && w.length() >= self.rule.min_new_length_m {
                self.walls.push(WallReport {
                    vehicle: vehicle.to_string(),
                    map_version,
                    wall: *w,
                });
                self.cluster_wall(vehicle, *w);
            }
        }
    }

    fn tally_plane(&mut self, vehicle: &str, map_version: u64, p: &PlaneEvidence) {
        let r = &self.rule;
        let t = self
            .tallies
            .entry(p.plane_id)
            .or_default()
            .entry(map_version)
            .or_default();
        if p.in_view >= r.min_in_view {
            let frac = p.seen as f64 / p.in_view as f64;
            if frac <= r.missing_seen_frac && p.offset.is_none() {
                t.missing.insert(vehicle.to_string());
            } else if frac >= r.seen_frac {
                t.seen.insert(vehicle.to_string());
            }
        }
        if let Some(o) = p.offset {
            let w = o.sigma_m.powi(-2);
            let s = t.offsets.entry(vehicle.to_string()).or_default();
            s.0 += w;
            s.1 += w * o.m;
        }
    }

    fn same_line(&self, a: &NewWall, b: &NewWall) -> bool {
        same_line(&self.rule, a, b)
    }

    fn cluster_wall(&mut self, vehicle: &str, w: NewWall) {
        let found = (0..self.clusters.len()).find(|&k| self.same_line(&self.clusters[k].first, &w));
        match found {
            Some(k) => self.clusters[k]
                .members
                .entry(vehicle.to_string())
                .or_default()
                .push(w),
            None => self.clusters.push(WallCluster {
                first: w,
                members: BTreeMap::from([(vehicle.to_string(), vec![w])]),
            }),
        }
    }

    /// The changes the evidence so far supports, against the current planes (`plane_of`).
    pub fn proposals(&self, plane_of: &dyn Fn(u32) -> Option<Plane>) -> Vec<Proposal> {
        let mut out = Vec::new();
        for (id, by_version) in &self.tallies {
            let Some(plane) = plane_of(*id) else { continue };
            let mut t = Tally::default();
            by_version.values().for_each(|v| t.merge(v));
            if let Some(p) = self.moved(&plane, &t) {
                out.push(p);
            } else if let Some(p) = self.removed(&plane, &t) {
                out.push(p);
            }
        }
        for c in &self.clusters {
            if let Some(p) = self.new_wall(c, plane_of) {
                out.push(p);
            }
        }
        out
    }

    fn moved(&self, plane: &Plane, t: &Tally) -> Option<Proposal> {
        let r = &self.rule;
        let k = t.offsets.len();
        if k < r.min_vehicles.max(1) {
            return None;
        }
        let (m, s) = combine(t.offsets.values().map(|(w, wm)| (wm / w, w.powf(-0.5))))?;
        let spread: f64 = t
            .offsets
            .values()
            .map(|(w, wm)| w * (wm / w - m).powi(2))
            .sum();
        let agree = k < 2 || spread <= chi2_quantile((k - 1) as f64, r.agree_prob);
        let significant = (m / s).powi(2) > chi2_quantile(1.0, r.offset_prob);
        if !(agree && significant && m.abs() >= r.min_offset_m) {
            return None;
        }
        let moved = shifted(plane, m, s);
        let comment = format!("fleet change detection: plane {} moved {m:+.2} m", plane.id);
        Some(Proposal {
            kind: ChangeKind::Moved,
            plane_id: plane.id,
            vehicles: t.offsets.keys().cloned().collect(),
            offset_m: Some(m),
            sigma_m: Some(s),
            update: proposal_update(
                ChangeKind::Moved,
                plane.id,
                &moved,
                MapOp::Change(moved),
                comment,
            ),
        })
    }

    fn removed(&self, plane: &Plane, t: &Tally) -> Option<Proposal> {
        let r = &self.rule;
        if t.missing.len() < r.min_vehicles.max(1) || !t.seen.is_empty() || !t.offsets.is_empty() {
            return None;
        }
        let comment = format!(
            "fleet change detection: plane {} not seen in clear view by {} vehicles",
            plane.id,
            t.missing.len()
        );
        Some(Proposal {
            kind: ChangeKind::Removed,
            plane_id: plane.id,
            vehicles: t.missing.iter().cloned().collect(),
            offset_m: None,
            sigma_m: None,
            update: proposal_update(
                ChangeKind::Removed,
                plane.id,
                plane,
                MapOp::Retire(plane.id),
                comment,
            ),
        })
    }

    fn new_wall(
        &self,
        c: &WallCluster,
        plane_of: &dyn Fn(u32) -> Option<Plane>,
    ) -> Option<Proposal> {
        let r = &self.rule;
        let k = c.members.len();
        if k < r.min_vehicles.max(1) {
            return None;
        }
        let origin = c.first.mid();
        let (n_ref, _) = c.first.line_about(origin);
        // each vehicle's mean offset of the line about the cluster's first report
        let per_vehicle: Vec<(f64, f64)> = c
            .members
            .values()
            .filter_map(|ws| {
                combine(ws.iter().map(|w| {
                    let (n, cc) = w.line_about(origin);
                    let sign = (n[0] * n_ref[0] + n[1] * n_ref[1]).signum();
                    (sign * cc, w.sigma_d_m)
                }))
            })
            .collect();
        let (m, _s) = combine(per_vehicle.iter().copied())?;
        let spread: f64 = per_vehicle.iter().map(|(x, s)| ((x - m) / s).powi(2)).sum();
        if spread > chi2_quantile((k - 1).max(1) as f64, r.agree_prob) {
            return None;
        }
        let wall = median_wall(c, n_ref, origin, m);
        let mut id = new_plane_id(&wall);
        while plane_of(id).is_some() {
            id = id.wrapping_add(1) | NEW_ID_BASE;
        }
        let plane = wall_plane(id, &wall);
        let comment = format!("fleet change detection: new wall seen by {k} vehicles");
        Some(Proposal {
            kind: ChangeKind::New,
            plane_id: id,
            vehicles: c.members.keys().cloned().collect(),
            offset_m: None,
            sigma_m: Some(wall.sigma_d_m),
            update: proposal_update(ChangeKind::New, id, &plane, MapOp::Add(plane), comment),
        })
    }

    /// A proposal was applied at map `version`: forget the evidence it used (it described the
    /// map before the change).
    pub fn settle(&mut self, p: &Proposal, version: u64) {
        let added = match (p.kind, p.update.ops.first()) {
            (ChangeKind::New, Some(MapOp::Add(pl))) => Some(pl),
            _ => None,
        };
        self.settle_change(p.plane_id, version, added);
    }

    /// Plane `plane_id` changed at map `version` (by a proposal or any other update; `added`:
    /// the plane, when the change added it): evidence formed against an older map no longer
    /// counts for it, nor, for an added wall, the new-wall reports on its line. Taking the
    /// same change twice, or changes in any order, gives the same state.
    pub fn settle_change(&mut self, plane_id: u32, version: u64, added: Option<&Plane>) {
        let at = self.changed_at.entry(plane_id).or_default();
        *at = (*at).max(version);
        if let Some(t) = self.tallies.get_mut(&plane_id) {
            t.retain(|formed_at, _| *formed_at >= version);
            if t.is_empty() {
                self.tallies.remove(&plane_id);
            }
        }
        let Some(pl) = added else { return };
        let w = plane_wall(pl);
        if self.added.contains(&(w, version)) {
            return;
        }
        let rule = self.rule.clone();
        self.walls
            .retain(|r| r.map_version >= version || !same_line(&rule, &w, &r.wall));
        self.added.push((w, version));
        self.recluster();
    }

    /// Forget every pass taken (the store pruned its old passes: the state is made again from
    /// those it keeps); the changes settled stay.
    pub fn forget_passes(&mut self) {
        self.tallies.clear();
        self.walls.clear();
        self.clusters.clear();
        self.passes = 0;
    }

    /// The clusters made again from the wall reports kept, in the order they were taken (the
    /// order a replica that never took the dropped reports clusters them in).
    fn recluster(&mut self) {
        self.clusters.clear();
        for r in std::mem::take(&mut self.walls) {
            self.cluster_wall(&r.vehicle, r.wall);
            self.walls.push(r);
        }
    }
}

/// A pass's identity: its vehicle, the vehicle's pass counter and a hash of its content (the
/// counter starts again when the vehicle's fusion restarts; the hash tells those passes apart,
/// and the same pass delivered twice has the same identity).
pub fn pass_id(vehicle: &str, pass: u64, map_version: u64, ev: &PassEvidence) -> String {
    let bytes = postcard::to_stdvec(&(map_version, ev))
        .expect("in-memory serialization of plain data does not fail");
    format!("{vehicle}/{pass}/{:016x}", fnv1a(&bytes))
}

/// Do two wall reports lie on one line (azimuth and offset within the cluster limits) and
/// overlap along it?
fn same_line(rule: &ChangeRule, a: &NewWall, b: &NewWall) -> bool {
    let (na, ca) = a.line_about(a.mid());
    let (nb, cb) = b.line_about(a.mid());
    let cos = (na[0] * nb[0] + na[1] * nb[1]).abs();
    let sign = (na[0] * nb[0] + na[1] * nb[1]).signum();
    let along = |w: &NewWall| {
        let t = [na[1], -na[0]];
        let s = |p: [f64; 2]| t[0] * (p[0] - a.a_ne[0]) + t[1] * (p[1] - a.a_ne[1]);
        let (s0, s1) = (s(w.a_ne), s(w.b_ne));
        (s0.min(s1), s0.max(s1))
    };
    let (ra, rb) = (along(a), along(b));
    cos >= rule.cluster_angle_deg.to_radians().cos()
        && (ca - sign * cb).abs() <= rule.cluster_offset_m
        && ra.0 <= rb.1
        && rb.0 <= ra.1
}

/// Weighted mean and its 1σ of values with 1σs; None for no (or degenerate) input.
fn combine(it: impl Iterator<Item = (f64, f64)>) -> Option<(f64, f64)> {
    let (mut sw, mut swx) = (0.0, 0.0);
    for (x, s) in it {
        let w = s.powi(-2);
        sw += w;
        swx += w * x;
    }
    (sw > 0.0 && sw.is_finite()).then(|| (swx / sw, sw.powf(-0.5)))
}

/// The plane moved by `m` along its normal, its offset 1σ at least `sigma`.
fn shifted(plane: &Plane, m: f64, sigma: f64) -> Plane {
    let mut p = *plane;
    p.d += m;
    p.extent.origin += p.normal * m;
    p.sigma_d = p.sigma_d.max(sigma);
    if p.d < 0.0 {
        (p.normal, p.d) = (-p.normal, -p.d);
    }
    p
}

/// The cluster's wall: the combined line, the medians of its members' end points along it and
/// of their heights.
fn median_wall(c: &WallCluster, n: [f64; 2], origin: [f64; 2], offset: f64) -> NewWall {
    let t = [n[1], -n[0]];
    let along = |p: [f64; 2]| t[0] * (p[0] - origin[0]) + t[1] * (p[1] - origin[1]);
    let all: Vec<&NewWall> = c.members.values().flatten().collect();
    let lo = median(
        all.iter()
            .map(|w| along(w.a_ne).min(along(w.b_ne)))
            .collect(),
    );
    let hi = median(
        all.iter()
            .map(|w| along(w.a_ne).max(along(w.b_ne)))
            .collect(),
    );
    let point = |s: f64| {
        [
            origin[0] + n[0] * offset + t[0] * s,
            origin[1] + n[1] * offset + t[1] * s,
        ]
    };
    NewWall {
        a_ne: point(lo),
        b_ne: point(hi),
        down_top: median(all.iter().map(|w| w.down_top).collect()),
        down_bottom: median(all.iter().map(|w| w.down_bottom).collect()),
        sigma_d_m: median(all.iter().map(|w| w.sigma_d_m).collect()),
        sigma_azimuth_rad: median(all.iter().map(|w| w.sigma_azimuth_rad).collect()),
        scans: all.iter().map(|w| w.scans).sum(),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// The mapped plane of a new wall, labelled with its 1σ.
pub fn wall_plane(id: u32, w: &NewWall) -> Plane {
    Plane {
        sigma_d: w.sigma_d_m,
        sigma_normal: w.sigma_azimuth_rad,
        ..Plane::vertical_wall(id, w.a_ne, w.b_ne, w.down_top, w.down_bottom)
    }
}

/// The wall a vertical plane stands on (its extent's ground edge).
fn plane_wall(p: &Plane) -> NewWall {
    let a = p.extent.origin;
    let b = a + p.extent.u;
    let (top, bottom) = (a.z + p.extent.v.z.min(0.0), a.z + p.extent.v.z.max(0.0));
    NewWall {
        a_ne: [a.x, a.y],
        b_ne: [b.x, b.y],
        down_top: top,
        down_bottom: bottom,
        sigma_d_m: p.sigma_d.max(1e-3),
        sigma_azimuth_rad: p.sigma_normal.max(1e-4),
        scans: 0,
    }
}

/// Ids of planes the fleet added: from 2³⁰ up, a hash of where the wall stands.
pub const NEW_ID_BASE: u32 = 1 << 30;

fn new_plane_id(w: &NewWall) -> u32 {
    let m = w.mid();
    let key = format!("{:.0},{:.0}", m[0], m[1]);
    NEW_ID_BASE | (fnv1a(key.as_bytes()) as u32 & (NEW_ID_BASE - 1))
}

/// FNV-1a, 64 bit: a hash that is the same on every machine and release (std's is not
/// promised to be).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ *b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The update of a proposal; its id depends only on the change (kind, plane, the result to the
/// centimetre), so repeating a proposal repeats the id.
fn proposal_update(
    kind: ChangeKind,
    id: u32,
    result: &Plane,
    op: MapOp,
    comment: String,
) -> MapUpdate {
    let c: Vec3 = result.extent.center();
    let key = format!(
        "{kind:?}/{id}/{:.2}/{:.2}/{:.2}/{:.2}",
        result.d, c.x, c.y, c.z
    );
    MapUpdate {
        id: format!("change-{:?}-{id}-{:016x}", kind, fnv1a(key.as_bytes())).to_lowercase(),
        sender: "fleet-change-detection".into(),
        comment,
        expected_tiles: Vec::new(),
        ops: vec![op],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn combine_is_the_weighted_mean() {
        let (m, s) = combine([(1.0, 1.0), (3.0, 1.0)].into_iter()).unwrap();
        assert!((m - 2.0).abs() < 1e-12 && (s - 0.5f64.sqrt()).abs() < 1e-12);
        assert!(combine(std::iter::empty()).is_none());
    }

    #[test]
    fn fnv_is_the_reference() {
        // FNV-1a 64 of "a" (the reference value of the FNV authors)
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
    }
}
