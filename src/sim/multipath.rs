//! GNSS as it is in a street canyon: multipath and non-line-of-sight errors that grow with the
//! façades' height-to-street-width ratio, correlated in time, with occasional jumps, while the
//! receiver keeps reporting its open-sky σ.
//!
//! The error lives in the street frame (across, along the street, down). Blocked satellites are
//! the ones across the street, so reflected (NLOS) ranges push the fix mostly across it; along
//! the street the sky is open and the error is a fraction `along_fraction` of the across one.
//! Per fix at time `t` with canyon ratio `h/w`:
//! - a first-order Gauss–Markov process `z` (unit variance, correlation time `tau_s`) scaled by
//!   `σ(h/w) = sigma_per_ratio_m · h/w`;
//! - NLOS episodes starting at rate `jump_rate_per_s · h/w`, each a constant offset drawn from
//!   `N(0, jump_sigma_m²)` across the street (and a quarter of it along), lasting a uniform
//!   `jump_duration_s`.

use super::world::World;
use crate::conventions::Vec3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MultipathSpec {
    /// Across-street 1σ per unit height-to-width ratio (m).
    pub sigma_per_ratio_m: f64,
    pub along_fraction: f64,
    /// Vertical 1σ as a multiple of the across-street one.
    pub vertical_factor: f64,
    pub tau_s: f64,
    pub jump_rate_per_s: f64,
    pub jump_sigma_m: f64,
    pub jump_duration_s: [f64; 2],
    /// Façades within this distance along the street (either way) and across it count (m).
    pub look_along_m: f64,
    pub look_across_m: f64,
}

impl Default for MultipathSpec {
    fn default() -> Self {
        Self {
            sigma_per_ratio_m: 1.5,
            along_fraction: 0.3,
            vertical_factor: 1.5,
            tau_s: 15.0,
            jump_rate_per_s: 0.02,
            jump_sigma_m: 6.0,
            jump_duration_s: [3.0, 15.0],
            look_along_m: 20.0,
            look_across_m: 40.0,
        }
    }
}

/// The height-to-width ratio of the street at `p` heading `psi`: the nearest façade on each
/// side within the look-ahead box; the mean of their heights over the sum of their distances
/// (twice the distance when only one side has one); 0 in the open.
pub fn canyon_ratio(world: &World, spec: &MultipathSpec, p: &Vec3, psi: f64) -> f64 {
    let fwd = Vec3::new(psi.cos(), psi.sin(), 0.0);
    let right = Vec3::new(-psi.sin(), psi.cos(), 0.0);
    let mut best: [Option<(f64, f64)>; 2] = [None, None];
    for w in &world.walls {
        if w.normal.z.abs() > 0.1 {
            continue;
        }
        let e = &w.extent;
        let (a, b) = (
            e.origin,
            e.origin + if e.u.z.abs() < e.v.z.abs() { e.u } else { e.v },
        );
        let height = (e.u.z.abs()).max(e.v.z.abs());
        // the façade's part within the look-along window, by sampling its ground trace
        for k in 0..=8 {
            let q = a + (b - a) * (k as f64 / 8.0) - p;
            let (s, l) = (q.dot(&fwd), q.dot(&right));
            if s.abs() > spec.look_along_m || l.abs() > spec.look_across_m {
                continue;
            }
            let side = (l > 0.0) as usize;
            if best[side].is_none_or(|(d, _)| l.abs() < d) {
                best[side] = Some((l.abs(), height));
            }
        }
    }
    match best {
        [Some((dl, hl)), Some((dr, hr))] => 0.5 * (hl + hr) / (dl + dr).max(1.0),
        [Some((d, h)), None] | [None, Some((d, h))] => h / (2.0 * d).max(1.0),
        [None, None] => 0.0,
    }
}

/// The sequential error process (one per run).
#[derive(Debug, Clone)]
pub struct Multipath {
    spec: MultipathSpec,
    z: Vec3,
    last_t: Option<f64>,
    /// NLOS offset (across, along, down) and when it ends (s).
    jump: Option<(Vec3, f64)>,
}

impl Multipath {
    pub fn new(spec: MultipathSpec) -> Self {
        Self {
            spec,
            z: Vec3::zeros(),
            last_t: None,
            jump: None,
        }
    }

    /// The fix error in G at time `t_s` (increasing) for a vehicle at `p` heading `psi`.
    pub fn error(
        &mut self,
        world: &World,
        t_s: f64,
        p: &Vec3,
        psi: f64,
        rng: &mut ChaCha8Rng,
    ) -> Vec3 {
        let sp = &self.spec;
        let n = Vec3::new(
            StandardNormal.sample(rng),
            StandardNormal.sample(rng),
            StandardNormal.sample(rng),
        );
        let dt = self.last_t.map_or(f64::INFINITY, |t0| t_s - t0);
        let a = (-dt / sp.tau_s).exp();
        self.z = self.z * a + n * (1.0 - a * a).sqrt();
        self.last_t = Some(t_s);
        let ratio = canyon_ratio(world, sp, p, psi);
        if self.jump.is_some_and(|(_, end)| t_s >= end) {
            self.jump = None;
        }
        let u: f64 = rng.random();
        if self.jump.is_none() && u < sp.jump_rate_per_s * ratio * dt.min(10.0) {
            let (j1, j2): (f64, f64) = (StandardNormal.sample(rng), StandardNormal.sample(rng));
            let [d0, d1] = sp.jump_duration_s;
            let dur = if d1 > d0 {
                rng.random_range(d0..d1)
            } else {
                d0
            };
            self.jump = Some((Vec3::new(j1, 0.25 * j2, 0.0) * sp.jump_sigma_m, t_s + dur));
        }
        let s = sp.sigma_per_ratio_m * ratio;
        let street = Vec3::new(
            self.z.x * s,
            self.z.y * s * sp.along_fraction,
            self.z.z * s * sp.vertical_factor,
        ) + self.jump.map_or(Vec3::zeros(), |j| j.0);
        // street frame (across = right, along = forward, down) → G
        let fwd = Vec3::new(psi.cos(), psi.sin(), 0.0);
        let right = Vec3::new(-psi.sin(), psi.cos(), 0.0);
        right * street.x + fwd * street.y + Vec3::z() * street.z
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::Plane;
    use rand::SeedableRng;

    #[test]
    fn ratio_of_a_symmetric_street() {
        // façades 10 m either side of a north-going street, 20 m tall: h/w = 20 / 20
        let mut w = World::default();
        w.walls.push(Plane::vertical_wall(
            1,
            [-50.0, 10.0],
            [50.0, 10.0],
            -20.0,
            0.0,
        ));
        w.walls.push(Plane::vertical_wall(
            2,
            [-50.0, -10.0],
            [50.0, -10.0],
            -20.0,
            0.0,
        ));
        let r = canyon_ratio(&w, &MultipathSpec::default(), &Vec3::zeros(), 0.0);
        assert!((r - 1.0).abs() < 1e-9, "{r}");
        assert_eq!(
            canyon_ratio(
                &World::default(),
                &MultipathSpec::default(),
                &Vec3::zeros(),
                0.0
            ),
            0.0
        );
    }

    #[test]
    fn error_is_mostly_across_the_street() {
        let mut w = World::default();
        w.walls.push(Plane::vertical_wall(
            1,
            [-500.0, 10.0],
            [500.0, 10.0],
            -20.0,
            0.0,
        ));
        w.walls.push(Plane::vertical_wall(
            2,
            [-500.0, -10.0],
            [500.0, -10.0],
            -20.0,
            0.0,
        ));
        let spec = MultipathSpec {
            jump_rate_per_s: 0.0,
            ..MultipathSpec::default()
        };
        let mut m = Multipath::new(spec);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (mut e2, mut n2) = (0.0, 0.0);
        for k in 0..20_000 {
            let e = m.error(&w, k as f64, &Vec3::zeros(), 0.0, &mut rng);
            n2 += e.x * e.x; // along (north)
            e2 += e.y * e.y; // across (east)
        }
        let (sa, sx) = ((n2 / 20_000.0f64).sqrt(), (e2 / 20_000.0f64).sqrt());
        assert!((sx - 1.5).abs() < 0.15, "across σ {sx}");
        assert!((sa - 0.45).abs() < 0.05, "along σ {sa}");
    }
}
