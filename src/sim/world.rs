//! The true 3D scene the LIDAR sees: mapped walls, unmapped clutter (parked cars as boxes), trees
//! and poles as vertical cylinders, and the road surface; plus a generator of city façades along
//! a drive.

use super::trajectory::Trajectory;
use crate::conventions::Vec3;
use crate::map::{Plane, Rect};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// A vertical cylinder (tree trunk, pole).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Cylinder {
    pub center_ne: [f64; 2],
    pub radius: f64,
    /// Down coordinates of top and bottom (top < bottom in NED).
    pub down_top: f64,
    pub down_bottom: f64,
}

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hit {
    Wall(u32),
    Clutter,
    Tree,
    Ground,
}

#[derive(Debug, Clone, Default)]
pub struct World {
    /// True walls (their planes are what the map approximates).
    pub walls: Vec<Plane>,
    /// Unmapped flat clutter (sides of parked cars).
    pub clutter: Vec<Rect>,
    pub trees: Vec<Cylinder>,
}

fn rect_hit(r: &Rect, o: &Vec3, d: &Vec3) -> Option<f64> {
    let n = r.u.cross(&r.v);
    let den = n.dot(d);
    if den.abs() < 1e-12 {
        return None;
    }
    let t = n.dot(&(r.origin - o)) / den;
    if t <= 0.0 {
        return None;
    }
    let (s, tt) = r.coords(&(o + d * t));
    ((0.0..=1.0).contains(&s) && (0.0..=1.0).contains(&tt)).then_some(t)
}

fn cylinder_hit(c: &Cylinder, o: &Vec3, d: &Vec3) -> Option<f64> {
    let (ox, oy) = (o.x - c.center_ne[0], o.y - c.center_ne[1]);
    let a = d.x * d.x + d.y * d.y;
    if a < 1e-12 {
        return None;
    }
    let b = ox * d.x + oy * d.y;
    let cc = ox * ox + oy * oy - c.radius * c.radius;
    let disc = b * b - a * cc;
    if disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    let z = o.z + t * d.z;
    (t > 0.0 && z >= c.down_top && z <= c.down_bottom).then_some(t)
}

/// The objects near a sensor position, gathered once per scan.
#[derive(Debug, Default)]
pub struct Nearby {
    walls: Vec<usize>,
    clutter: Vec<usize>,
    trees: Vec<usize>,
}

impl World {
    pub fn gather(&self, o: &Vec3, range: f64, out: &mut Nearby) {
        out.walls.clear();
        out.clutter.clear();
        out.trees.clear();
        for (i, w) in self.walls.iter().enumerate() {
            if (w.extent.center() - o).norm() <= range + w.extent.radius() {
                out.walls.push(i);
            }
        }
        for (i, r) in self.clutter.iter().enumerate() {
            if (r.center() - o).norm() <= range + r.radius() {
                out.clutter.push(i);
            }
        }
        for (i, c) in self.trees.iter().enumerate() {
            if ((c.center_ne[0] - o.x).powi(2) + (c.center_ne[1] - o.y).powi(2)).sqrt()
                <= range + c.radius
            {
                out.trees.push(i);
            }
        }
    }

    /// First hit along the unit ray `o + t d` among the nearby objects and the ground plane
    /// `{x | n·x = c}`.
    pub fn cast(
        &self,
        near: &Nearby,
        o: &Vec3,
        d: &Vec3,
        ground: Option<(Vec3, f64)>,
    ) -> Option<(f64, Hit)> {
        let mut best: Option<(f64, Hit)> = None;
        let mut take = |t: Option<f64>, h: Hit| {
            if let Some(t) = t {
                if best.is_none_or(|b| t < b.0) {
                    best = Some((t, h));
                }
            }
        };
        for &i in &near.walls {
            take(
                rect_hit(&self.walls[i].extent, o, d),
                Hit::Wall(self.walls[i].id),
            );
        }
        for &i in &near.clutter {
            take(rect_hit(&self.clutter[i], o, d), Hit::Clutter);
        }
        for &i in &near.trees {
            take(cylinder_hit(&self.trees[i], o, d), Hit::Tree);
        }
        if let Some((n, c)) = ground {
            let den = n.dot(d);
            if den.abs() > 1e-9 {
                let t = (c - n.dot(o)) / den;
                take((t > 0.0).then_some(t), Hit::Ground);
            }
        }
        best
    }

    /// A parked car as four vertical sides (a box without a roof: the scan plane is above roofs
    /// unless the vehicle pitches into them).
    pub fn add_car(
        &mut self,
        center_ne: [f64; 2],
        heading: f64,
        length: f64,
        width: f64,
        height: f64,
        down_ground: f64,
    ) {
        let (f, r) = (
            Vec3::new(heading.cos(), heading.sin(), 0.0),
            Vec3::new(-heading.sin(), heading.cos(), 0.0),
        );
        let c = Vec3::new(center_ne[0], center_ne[1], down_ground);
        let up = Vec3::new(0.0, 0.0, -height);
        let corners = [
            c - f * (length / 2.0) - r * (width / 2.0),
            c + f * (length / 2.0) - r * (width / 2.0),
            c + f * (length / 2.0) + r * (width / 2.0),
            c - f * (length / 2.0) + r * (width / 2.0),
        ];
        for k in 0..4 {
            let (a, b) = (corners[k], corners[(k + 1) % 4]);
            self.clutter.push(Rect {
                origin: a,
                u: b - a,
                v: up,
            });
        }
    }
}

/// Façades, trees and parked cars generated along every straight of the drive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CitySpec {
    /// Distance from the driven path to the façades on the left and on the right (m).
    pub facade_offset_left_m: f64,
    pub facade_offset_right_m: f64,
    /// Each façade is set back by a uniform draw in ±this (m) from its side's offset.
    pub setback_jitter_m: f64,
    /// Façade lengths and the gaps (alleys, driveways) between them: uniform ranges (m).
    pub facade_length_m: [f64; 2],
    pub gap_length_m: [f64; 2],
    pub facade_height_m: [f64; 2],
    /// Clear distance kept at both ends of each straight (the cross street) (m).
    pub corner_clearance_m: f64,
    /// Trees stand this far in front of the façades, spaced by a uniform range (m).
    pub tree_setback_m: f64,
    pub tree_spacing_m: [f64; 2],
    pub tree_radius_m: [f64; 2],
    /// Parked cars along the right curb: lateral offset from the path (m) and probability per 7 m slot.
    pub parked_car_offset_m: f64,
    pub parked_car_prob: f64,
    /// Height of the IMU above the road (m), to place objects on the ground.
    pub imu_height_m: f64,
    /// Streets continue through intersections: façades also stand along each driven street's
    /// line beyond both ends, from `cross_street_clearance_m` (past the cross street) for
    /// `cross_street_extension_m` (m).
    pub cross_street_clearance_m: f64,
    pub cross_street_extension_m: f64,
    /// Map the road surface: planar tiles of this length along the whole drive (m; 0: none),
    /// `road_width_m` wide, through the road under the IMU at the tile's ends.
    pub road_tile_m: f64,
    pub road_width_m: f64,
}

impl Default for CitySpec {
    fn default() -> Self {
        Self {
            facade_offset_left_m: 11.0,
            facade_offset_right_m: 7.0,
            setback_jitter_m: 1.0,
            facade_length_m: [15.0, 60.0],
            gap_length_m: [2.0, 12.0],
            facade_height_m: [8.0, 30.0],
            corner_clearance_m: 3.0,
            tree_setback_m: 2.5,
            tree_spacing_m: [8.0, 25.0],
            tree_radius_m: [0.1, 0.35],
            parked_car_offset_m: 3.8,
            parked_car_prob: 0.3,
            imu_height_m: 1.5,
            cross_street_clearance_m: 26.0,
            cross_street_extension_m: 60.0,
            road_tile_m: 0.0,
            road_width_m: 14.0,
        }
    }
}

/// First id of road tiles (façades count up from the generator's `first_id`).
pub const ROAD_FIRST_ID: u32 = 1_000_000;

/// Road-surface tiles along the whole drive: each the plane through the road points (the IMU
/// minus its height along the road normal) at both ends, tilted with the grade, level across.
pub fn generate_road(tr: &Trajectory, spec: &CitySpec, world: &mut World) {
    if !(spec.road_tile_m > 0.0) {
        return;
    }
    let road = |sigma: f64| {
        let p = tr.position_at_sigma(sigma);
        let q = tr.position_at_sigma((sigma + 0.01).min(tr.length_m()));
        let q0 = tr.position_at_sigma((sigma - 0.01).max(0.0));
        let t = (q - q0).normalize();
        let n = Vec3::new(-t.z * t.x, -t.z * t.y, t.x * t.x + t.y * t.y).normalize();
        p + n * spec.imu_height_m
    };
    let total = tr.length_m();
    let mut id = ROAD_FIRST_ID;
    let mut s0 = 0.0;
    while s0 < total - 0.5 {
        let s1 = (s0 + spec.road_tile_m).min(total);
        let (a, b) = (road(s0), road(s1));
        let u = b - a;
        let across = Vec3::new(-u.y, u.x, 0.0).normalize() * spec.road_width_m;
        let mut n = u.cross(&across).normalize();
        let origin = a - across * 0.5;
        let mut d = n.dot(&origin);
        if d < 0.0 {
            n = -n;
            d = -d;
        }
        world.walls.push(Plane {
            id,
            normal: n,
            d,
            extent: Rect {
                origin,
                u,
                v: across,
            },
            sigma_d: 0.0,
            sigma_normal: 0.0,
            vertical: false,
        });
        id += 1;
        s0 = s1;
    }
}

/// Place façades, trees and cars along the straights of `tr`; façade ids start at `first_id`.
pub fn generate_city<R: Rng>(
    tr: &Trajectory,
    spec: &CitySpec,
    first_id: u32,
    rng: &mut R,
    world: &mut World,
) {
    let mut id = first_id;
    let uni = |rng: &mut R, r: [f64; 2]| {
        if r[1] > r[0] {
            rng.random_range(r[0]..r[1])
        } else {
            r[0]
        }
    };
    for &(s0, s1) in &tr.straights {
        let p0 = tr.position_at_sigma(s0);
        let p1 = tr.position_at_sigma(s1);
        let psi = tr.heading_at_sigma(0.5 * (s0 + s1));
        let (fwd, right) = ([psi.cos(), psi.sin()], [-psi.sin(), psi.cos()]);
        let ground = 0.5 * (p0.z + p1.z) + spec.imu_height_m;
        let len = s1 - s0 - 2.0 * spec.corner_clearance_m;
        if len < 5.0 {
            continue;
        }
        let base = |along: f64, lateral: f64| {
            [
                p0.x + fwd[0] * along + right[0] * lateral,
                p0.y + fwd[1] * along + right[1] * lateral,
            ]
        };
        // façade stretches along the street line (arc length from the straight's start)
        let total = s1 - s0;
        let (cc, ext) = (spec.cross_street_clearance_m, spec.cross_street_extension_m);
        let stretches = [
            (-cc - ext, -cc),
            (spec.corner_clearance_m, total - spec.corner_clearance_m),
            (total + cc, total + cc + ext),
        ];
        for side in [-1.0f64, 1.0] {
            let offset = if side > 0.0 {
                spec.facade_offset_right_m
            } else {
                spec.facade_offset_left_m
            };
            for &(from, to) in &stretches {
                if to - from < 3.0 {
                    continue;
                }
                let mut s = from + uni(rng, [0.0, spec.gap_length_m[1]]);
                while s < to {
                    let l = uni(rng, spec.facade_length_m).min(to - s);
                    if l >= 3.0 {
                        let lat = side
                            * (offset
                                + rng.random_range(-spec.setback_jitter_m..=spec.setback_jitter_m));
                        let h = uni(rng, spec.facade_height_m);
                        world.walls.push(Plane::vertical_wall(
                            id,
                            base(s, lat),
                            base(s + l, lat),
                            ground - h,
                            ground + 0.5,
                        ));
                        id += 1;
                    }
                    s += l + uni(rng, spec.gap_length_m);
                }
            }
            // trees in front of the façades
            let mut s = spec.corner_clearance_m + uni(rng, spec.tree_spacing_m) * 0.5;
            while s < spec.corner_clearance_m + len {
                let c = base(s, side * (offset - spec.tree_setback_m));
                world.trees.push(Cylinder {
                    center_ne: c,
                    radius: uni(rng, spec.tree_radius_m),
                    down_top: ground - 8.0,
                    down_bottom: ground + 0.5,
                });
                s += uni(rng, spec.tree_spacing_m);
            }
        }
        // parked cars on the right
        let mut s = spec.corner_clearance_m + 4.0;
        while s + 4.0 < spec.corner_clearance_m + len {
            if rng.random_bool(spec.parked_car_prob.clamp(0.0, 1.0)) {
                world.add_car(
                    base(s, spec.parked_car_offset_m),
                    psi,
                    4.5,
                    1.8,
                    1.5,
                    ground,
                );
            }
            s += 7.0;
        }
    }
}
