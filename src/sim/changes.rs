//! A changed world for change detection: the true scene differs from the map by one façade
//! moved, one demolished and one new one (each a building's street façade: one plane of the
//! city generator), chosen along the drive.

use super::scenario::Scenario;
use super::trajectory::Trajectory;
use super::world::{World, ROAD_FIRST_ID};
use crate::map::Plane;
use serde::Serialize;

/// Which walls changed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WorldChanges {
    pub moved: u32,
    /// How far the moved wall went along its normal (m; towards the street).
    pub moved_by_m: f64,
    pub removed: u32,
    /// The new wall's id in the true scene (not in the map).
    pub added: u32,
}

/// The map's scene, the true scene and the changes between them.
#[derive(Debug, Clone)]
pub struct ChangedWorld {
    pub map_world: World,
    pub true_world: World,
    pub changes: WorldChanges,
}

/// Distance (m) from a point (north, east) to a wall's ground segment.
fn distance_to(p: &Plane, q: [f64; 2]) -> f64 {
    let a = p.extent.origin;
    let u = p.extent.u;
    let l2 = (u.x * u.x + u.y * u.y).max(1e-12);
    let s = (((q[0] - a.x) * u.x + (q[1] - a.y) * u.y) / l2).clamp(0.0, 1.0);
    (a.x + s * u.x - q[0]).hypot(a.y + s * u.y - q[1])
}

/// The façade (≥ 10 m long, not in `taken`) nearest to where the drive is at `t_s`.
fn facade_near(world: &World, tr: &Trajectory, t_s: f64, taken: &[u32]) -> Option<Plane> {
    let p = tr.at(t_s).p_g_i;
    world
        .walls
        .iter()
        .filter(|w| w.vertical && w.id < ROAD_FIRST_ID && !taken.contains(&w.id))
        .filter(|w| w.extent.u.norm() >= 10.0)
        .min_by(|a, b| distance_to(a, [p.x, p.y]).total_cmp(&distance_to(b, [p.x, p.y])))
        .copied()
}

/// The wall moved by `by_m` along its normal, towards the point `towards` (north, east).
pub fn moved_wall(w: &Plane, by_m: f64, towards: [f64; 2]) -> Plane {
    let side = w.normal.x * towards[0] + w.normal.y * towards[1] - w.d;
    let m = by_m * side.signum();
    let mut p = *w;
    p.d += m;
    p.extent.origin += p.normal * m;
    p
}

/// The scenario's scene with the façades nearest the drive at `at_s` = [moved, removed, added]
/// changed: the map's scene lacks the added one, the true scene has the moved one shifted by
/// `shift_m` towards the street and lacks the removed one.
pub fn changed_world(
    sc: &Scenario,
    tr: &Trajectory,
    at_s: [f64; 3],
    shift_m: f64,
) -> Option<ChangedWorld> {
    let world = sc.world(tr);
    let moved = facade_near(&world, tr, at_s[0], &[])?;
    let removed = facade_near(&world, tr, at_s[1], &[moved.id])?;
    let added = facade_near(&world, tr, at_s[2], &[moved.id, removed.id])?;
    let mut map_world = world.clone();
    map_world.walls.retain(|w| w.id != added.id);
    let mut true_world = world;
    true_world.walls.retain(|w| w.id != removed.id);
    let street = tr.at(at_s[0]).p_g_i;
    for w in &mut true_world.walls {
        if w.id == moved.id {
            *w = moved_wall(w, shift_m, [street.x, street.y]);
        }
    }
    Some(ChangedWorld {
        map_world,
        true_world,
        changes: WorldChanges {
            moved: moved.id,
            moved_by_m: shift_m,
            removed: removed.id,
            added: added.id,
        },
    })
}

/// The map with the changes applied exactly (the correct map, for comparison): the moved
/// wall keeps its map error, the added one comes in with the map's 1σ and no error.
pub fn corrected_map(
    map: &[Plane],
    cw: &ChangedWorld,
    sigma_d: f64,
    sigma_normal: f64,
) -> Vec<Plane> {
    let c = cw.changes;
    let truth = |id: u32| cw.true_world.walls.iter().find(|w| w.id == id).copied();
    let mut out: Vec<Plane> = map.iter().filter(|p| p.id != c.removed).copied().collect();
    if let (Some(now), Some(before)) = (
        truth(c.moved),
        cw.map_world.walls.iter().find(|w| w.id == c.moved),
    ) {
        // moved_wall keeps the normal: the shift along it is the change of d
        let m = now.d - before.d;
        for p in out.iter_mut().filter(|p| p.id == c.moved) {
            p.d += m * p.normal.dot(&before.normal).signum();
            p.extent.origin += before.normal * m;
        }
    }
    if let Some(w) = truth(c.added) {
        out.push(Plane {
            sigma_d,
            sigma_normal,
            ..w
        });
    }
    out
}
