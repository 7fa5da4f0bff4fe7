//! The extractor against known truth: P_χ honesty, merging, corners, cylinders, convergence.

use lidar_ins::conventions::wrap_angle;
use lidar_ins::lidar::synth::{render, Circle, Scanner, Scene2d, Wall};
use lidar_ins::lidar::{ExtractedLine, Extractor, ExtractorConfig, NoiseMode};
use lidar_ins::stats::chi2_mean_band;
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The extractor with the scanner's true noise as its fixed model: these tests check the fit,
/// the segmentation and their covariances (eqns 22–37) given the noise, an oracle no user has.
/// The default's own σ_R per scan is tested against wrong configurations in
/// `tests/extractor_noise.rs` (its ±5% per scan moves the decisions these scenes sit on the edge
/// of, e.g. a corner's wall at χ²/dof 1.28 against the 0.999 gate's 1.28).
fn extractor_for(sc: &Scanner) -> Extractor {
    Extractor::new(ExtractorConfig {
        sigma_range_m: sc.sigma_range,
        sigma_angle_rad: sc.sigma_angle,
        noise: NoiseMode::Configured,
        ..Default::default()
    })
    .unwrap()
}

fn nees(line: &ExtractedLine, truth: (f64, f64)) -> f64 {
    let e = Vector2::new(wrap_angle(line.phi - truth.0), line.rho - truth.1);
    (e.transpose() * line.cov.try_inverse().unwrap() * e)[0]
}

fn random_wall(rng: &mut ChaCha8Rng, fov: f64) -> Wall {
    let rho = rng.random_range(3.0..25.0);
    let phi: f64 = rng.random_range(-fov / 2.0 + 0.3..fov / 2.0 - 0.3);
    let len = rng.random_range(3.0..15.0);
    // the wall's centre is off the foot of the perpendicular, often far: covariances must hold there too
    let off = rng.random_range(-1.2..1.2) * rho;
    let (n, t) = ([phi.cos(), phi.sin()], [-phi.sin(), phi.cos()]);
    let c = [rho * n[0] + off * t[0], rho * n[1] + off * t[1]];
    Wall {
        a: [c[0] - 0.5 * len * t[0], c[1] - 0.5 * len * t[1]],
        b: [c[0] + 0.5 * len * t[0], c[1] + 0.5 * len * t[1]],
    }
}

/// P_χ is honest: over N single-wall scans per scanner model and noise level, the mean of
/// (χ − χ_true)ᵀ P_χ⁻¹ (χ − χ_true) lies in the 95% band of a χ²(2) mean, and φ, ρ are unbiased.
#[test]
fn covariance_is_honest_and_fit_unbiased() {
    let models = [(181, 180.0), (721, 180.0), (1081, 270.0)];
    let sigmas = [0.01, 0.03, 0.05];
    let n_trials = 150;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for &(beams, fov) in &models {
        for &sr in &sigmas {
            let mut sc = Scanner::new(beams, fov, 40.0, sr);
            sc.sigma_angle = 2e-4;
            let mut ex = extractor_for(&sc);
            let mut out = Vec::new();
            let (mut sum, mut n) = (0.0, 0usize);
            let (mut zphi, mut zrho) = (0.0, 0.0);
            let mut tries = 0;
            while n < n_trials {
                tries += 1;
                let wall = random_wall(&mut rng, fov.to_radians());
                let (scan, hits) = render(
                    &Scene2d {
                        walls: vec![wall],
                        circles: vec![],
                    },
                    &sc,
                    &mut rng,
                );
                let visible = hits
                    .iter()
                    .filter(|h| **h != lidar_ins::lidar::synth::Hit::None)
                    .count();
                if visible < 20 {
                    continue;
                }
                ex.extract(&scan, &mut out);
                assert_eq!(
                    out.len(),
                    1,
                    "one wall gives one line ({beams} beams, σ_R {sr}, {visible} returns): {out:?}"
                );
                let truth = wall.chi();
                sum += nees(&out[0], truth);
                zphi += wrap_angle(out[0].phi - truth.0) / out[0].cov[(0, 0)].sqrt();
                zrho += (out[0].rho - truth.1) / out[0].cov[(1, 1)].sqrt();
                n += 1;
            }
            assert!(tries < 3 * n_trials);
            let mean = sum / n as f64;
            let (lo, hi) = chi2_mean_band(2.0, n, 0.95);
            assert!(
                mean > lo && mean < hi,
                "{beams} beams σ_R {sr}: mean NEES {mean:.3} outside [{lo:.3}, {hi:.3}]"
            );
            // unbiased: mean normalized error within 0.25 σ (its own standard error is 1/√N ≈ 0.08)
            assert!(
                (zphi / n as f64).abs() < 0.25 && (zrho / n as f64).abs() < 0.25,
                "bias φ {:.3} ρ {:.3}",
                zphi / n as f64,
                zrho / n as f64
            );
        }
    }
}

#[test]
fn iteration_converges_in_the_papers_two_or_three_steps() {
    let sc = Scanner::new(721, 180.0, 40.0, 0.02);
    let mut ex = extractor_for(&sc);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut out = Vec::new();
    let (mut total, mut count, mut worst) = (0u32, 0u32, 0u32);
    for _ in 0..200 {
        let wall = random_wall(&mut rng, std::f64::consts::PI);
        let (scan, _) = render(
            &Scene2d {
                walls: vec![wall],
                circles: vec![],
            },
            &sc,
            &mut rng,
        );
        ex.extract(&scan, &mut out);
        for l in &out {
            total += l.iterations;
            count += 1;
            worst = worst.max(l.iterations);
        }
    }
    let mean = total as f64 / count as f64;
    assert!(mean <= 3.0, "mean weighted iterations {mean}");
    assert!(worst <= 4, "worst {worst}");
}

fn scanner() -> Scanner {
    let mut sc = Scanner::new(721, 180.0, 40.0, 0.02);
    sc.sigma_angle = 2e-4;
    sc
}

#[test]
fn wall_broken_by_trees_is_one_line_tighter_than_any_piece() {
    let sc = scanner();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut merged_ex = extractor_for(&sc);
    let mut pieces_ex = Extractor::new(ExtractorConfig {
        merge_prob: 1e-12,
        sigma_range_m: sc.sigma_range,
        sigma_angle_rad: sc.sigma_angle,
        ..Default::default()
    })
    .unwrap();
    for trees in 1..=4 {
        // a wall at 10 m with `trees` trees in front of it: 2..=5 pieces
        let wall = Wall {
            a: [10.0, -12.0],
            b: [10.0, 12.0],
        };
        let circles: Vec<Circle> = (0..trees)
            .map(|k| Circle {
                c: [5.0, -6.0 + 12.0 * (k as f64 + 0.5) / trees as f64],
                r: 0.3,
            })
            .collect();
        let scene = Scene2d {
            walls: vec![wall],
            circles,
        };
        let (scan, _) = render(&scene, &sc, &mut rng);
        let mut merged = Vec::new();
        let mut pieces = Vec::new();
        merged_ex.extract(&scan, &mut merged);
        pieces_ex.extract(&scan, &mut pieces);
        assert_eq!(merged.len(), 1, "{trees} trees: {merged:?}");
        assert_eq!(
            pieces.len(),
            trees + 1,
            "without merging the wall is {} pieces",
            trees + 1
        );
        for p in &pieces {
            let diff = p.cov - merged[0].cov;
            let eig = diff.symmetric_eigen().eigenvalues;
            assert!(
                eig.min() > 0.0,
                "merged P_χ must be smaller than each piece's: {eig:?}"
            );
        }
        assert!(nees(&merged[0], wall.chi()) < 13.8);
    }
}

#[test]
fn parallel_walls_a_metre_apart_stay_separate() {
    let sc = scanner();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut ex = extractor_for(&sc);
    let scene = Scene2d {
        walls: vec![
            Wall {
                a: [6.0, -8.0],
                b: [6.0, -0.5],
            },
            Wall {
                a: [7.0, 0.5],
                b: [7.0, 8.0],
            },
        ],
        circles: vec![],
    };
    let mut out = Vec::new();
    ex.extract(&render(&scene, &sc, &mut rng).0, &mut out);
    assert_eq!(out.len(), 2, "{out:?}");
    // collinear walls with a visible 6 m gap (an open alley) also stay separate
    let scene = Scene2d {
        walls: vec![
            Wall {
                a: [6.0, -9.0],
                b: [6.0, -3.0],
            },
            Wall {
                a: [6.0, 3.0],
                b: [6.0, 9.0],
            },
        ],
        circles: vec![],
    };
    ex.extract(&render(&scene, &sc, &mut rng).0, &mut out);
    assert_eq!(out.len(), 2, "{out:?}");
}

#[test]
fn a_corner_gives_two_lines() {
    let sc = scanner();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut ex = extractor_for(&sc);
    // room corners seen from inside: both walls in view
    for &(cx, cy) in &[(8.0f64, 6.0f64), (5.0, -3.0), (15.0, 10.0)] {
        let a = Wall {
            a: [cx, cy - 10.0 * cy.signum()],
            b: [cx, cy],
        };
        let scene = Scene2d {
            walls: vec![
                a,
                Wall {
                    a: [cx, cy],
                    b: [cx - 10.0, cy],
                },
            ],
            circles: vec![],
        };
        let mut out = Vec::new();
        ex.extract(&render(&scene, &sc, &mut rng).0, &mut out);
        assert_eq!(out.len(), 2, "corner at ({cx},{cy}): {out:?}");
        for w in &scene.walls {
            assert!(out.iter().any(|l| nees(l, w.chi()) < 13.8));
        }
    }
}

#[test]
fn cylinders_alone_give_no_line() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    for &sr in &[0.01, 0.03] {
        let mut sc = scanner();
        sc.sigma_range = sr;
        let mut ex = extractor_for(&sc);
        let mut out = Vec::new();
        for _ in 0..100 {
            let circles = (0..rng.random_range(1..6))
                .map(|_| {
                    let (d, a) = (rng.random_range(1.0..20.0), rng.random_range(-1.4..1.4f64));
                    Circle {
                        c: [d * a.cos(), d * a.sin()],
                        r: rng.random_range(0.05..0.4),
                    }
                })
                .collect();
            ex.extract(
                &render(
                    &Scene2d {
                        walls: vec![],
                        circles,
                    },
                    &sc,
                    &mut rng,
                )
                .0,
                &mut out,
            );
            assert!(out.is_empty(), "{out:?}");
        }
    }
}
