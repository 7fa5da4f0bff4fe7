//! Known-truth 2D scans: walls (segments) and cylinders (circles) in L, ray cast with range and
//! bearing noise. Used by the tests and benchmarks of the extractor.

use super::scan::Scan;
use rand::Rng;
use rand_distr::{Distribution, Normal};

/// A wall segment in the scan plane (m, in L).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wall {
    pub a: [f64; 2],
    pub b: [f64; 2],
}

impl Wall {
    /// The wall's true line χ = (φ, ρ).
    pub fn chi(&self) -> (f64, f64) {
        let (dx, dy) = (self.b[0] - self.a[0], self.b[1] - self.a[1]);
        let len = (dx * dx + dy * dy).sqrt();
        let (mut nx, mut ny) = (-dy / len, dx / len);
        let mut rho = nx * self.a[0] + ny * self.a[1];
        if rho < 0.0 {
            nx = -nx;
            ny = -ny;
            rho = -rho;
        }
        (ny.atan2(nx), rho)
    }
}

/// A tree or pole.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Circle {
    pub c: [f64; 2],
    pub r: f64,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scene2d {
    pub walls: Vec<Wall>,
    pub circles: Vec<Circle>,
}

/// The scanner model: layout and noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scanner {
    pub beams: usize,
    pub angle_min: f64,
    pub angle_increment: f64,
    pub range_min: f64,
    pub range_max: f64,
    pub sigma_range: f64,
    /// Range noise grows by this much per metre of range (σ_R(r) = sigma_range + r · this).
    pub sigma_range_per_m: f64,
    pub sigma_angle: f64,
}

impl Scanner {
    /// `beams` over `fov_deg`, centred on x.
    pub fn new(beams: usize, fov_deg: f64, range_max: f64, sigma_range: f64) -> Self {
        let fov = fov_deg.to_radians();
        Self {
            beams,
            angle_min: -fov / 2.0,
            angle_increment: fov / (beams - 1) as f64,
            range_min: 0.1,
            range_max,
            sigma_range,
            sigma_range_per_m: 0.0,
            sigma_angle: 1e-4,
        }
    }
}

/// What a beam hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hit {
    None,
    Wall(usize),
    Circle(usize),
}

/// Distance along the unit ray `d` from the origin to the first object, and what it is.
pub fn cast(scene: &Scene2d, d: [f64; 2]) -> (f64, Hit) {
    let mut best = (f64::INFINITY, Hit::None);
    for (i, w) in scene.walls.iter().enumerate() {
        // solve t d = a + s (b − a)
        let e = [w.b[0] - w.a[0], w.b[1] - w.a[1]];
        let den = d[0] * (-e[1]) - d[1] * (-e[0]);
        if den.abs() < 1e-12 {
            continue;
        }
        let t = (w.a[0] * (-e[1]) - w.a[1] * (-e[0])) / den;
        let s = (d[0] * w.a[1] - d[1] * w.a[0]) / den;
        if t > 0.0 && (0.0..=1.0).contains(&s) && t < best.0 {
            best = (t, Hit::Wall(i));
        }
    }
    for (i, c) in scene.circles.iter().enumerate() {
        let b = d[0] * c.c[0] + d[1] * c.c[1];
        let cc = c.c[0] * c.c[0] + c.c[1] * c.c[1] - c.r * c.r;
        let disc = b * b - cc;
        if disc >= 0.0 {
            let t = b - disc.sqrt();
            if t > 0.0 && t < best.0 {
                best = (t, Hit::Circle(i));
            }
        }
    }
    best
}

/// Render a scan of `scene`; also returns what each beam hit.
pub fn render<R: Rng>(scene: &Scene2d, sc: &Scanner, rng: &mut R) -> (Scan, Vec<Hit>) {
    let unit = Normal::new(0.0, 1.0).unwrap();
    let na = Normal::new(0.0, sc.sigma_angle.max(1e-15)).unwrap();
    let mut ranges = Vec::with_capacity(sc.beams);
    let mut hits = Vec::with_capacity(sc.beams);
    for k in 0..sc.beams {
        let th = sc.angle_min + k as f64 * sc.angle_increment + na.sample(rng);
        let (t, hit) = cast(scene, [th.cos(), th.sin()]);
        if t.is_finite() && t < sc.range_max {
            let sigma = sc.sigma_range + sc.sigma_range_per_m * t;
            ranges.push((t + sigma * unit.sample(rng)) as f32);
            hits.push(hit);
        } else {
            ranges.push(sc.range_max as f32);
            hits.push(Hit::None);
        }
    }
    let scan = Scan {
        t_ns: 0,
        sensor: "synthetic".into(),
        angle_min: sc.angle_min,
        angle_increment: sc.angle_increment,
        range_min: sc.range_min,
        range_max: sc.range_max,
        ranges,
        intensities: None,
        time_increment_ns: 0,
        scan_time_ns: 0,
    };
    (scan, hits)
}

/// A randomized street scene: 3–6 walls at 4–32 m, 2–5 trees/poles of 0.05–0.4 m radius (most in
/// front of a wall).
pub fn random_scene<R: Rng>(rng: &mut R) -> Scene2d {
    let mut walls = Vec::new();
    for _ in 0..rng.random_range(3..=6) {
        let rho = rng.random_range(4.0..32.0);
        let phi: f64 = rng.random_range(-2.2..2.2);
        let len = rng.random_range(2.0..20.0);
        let off = rng.random_range(-0.8..0.8) * rho;
        let (n, t) = ([phi.cos(), phi.sin()], [-phi.sin(), phi.cos()]);
        let c = [rho * n[0] + off * t[0], rho * n[1] + off * t[1]];
        walls.push(Wall {
            a: [c[0] - 0.5 * len * t[0], c[1] - 0.5 * len * t[1]],
            b: [c[0] + 0.5 * len * t[0], c[1] + 0.5 * len * t[1]],
        });
    }
    let mut circles = Vec::new();
    for _ in 0..rng.random_range(2..=5) {
        // trees stand in front of a wall, or anywhere
        let r = rng.random_range(0.05..0.4);
        let c = if rng.random_bool(0.7) {
            let w = walls[rng.random_range(0..walls.len())];
            let s = rng.random_range(0.1..0.9);
            let p = [
                w.a[0] + s * (w.b[0] - w.a[0]),
                w.a[1] + s * (w.b[1] - w.a[1]),
            ];
            let k = rng.random_range(0.3..0.9);
            [p[0] * k, p[1] * k]
        } else {
            let (d, a) = (rng.random_range(2.0..25.0), rng.random_range(-2.3..2.3f64));
            [d * a.cos(), d * a.sin()]
        };
        if (c[0] * c[0] + c[1] * c[1]).sqrt() > r + 0.5 {
            circles.push(Circle { c, r });
        }
    }
    Scene2d { walls, circles }
}

/// A fixed urban-looking scene for benchmarks: five façades, four trees, a parked car's side.
pub fn urban_scene() -> Scene2d {
    Scene2d {
        walls: vec![
            Wall {
                a: [-20.0, -8.0],
                b: [25.0, -8.0],
            },
            Wall {
                a: [-15.0, 9.0],
                b: [4.0, 9.0],
            },
            Wall {
                a: [7.0, 10.5],
                b: [30.0, 10.5],
            },
            Wall {
                a: [4.0, 9.0],
                b: [4.0, 14.0],
            },
            Wall {
                a: [26.0, -8.0],
                b: [26.0, 6.0],
            },
            // parked car: 4.5 m side and 1.8 m end
            Wall {
                a: [2.0, -5.5],
                b: [6.5, -5.5],
            },
            Wall {
                a: [6.5, -5.5],
                b: [6.5, -7.3],
            },
        ],
        circles: vec![
            Circle {
                c: [-3.0, -6.5],
                r: 0.3,
            },
            Circle {
                c: [10.0, -6.8],
                r: 0.25,
            },
            Circle {
                c: [-6.0, 7.5],
                r: 0.35,
            },
            Circle {
                c: [12.0, 8.8],
                r: 0.2,
            },
        ],
    }
}
