//! The extractor finds the range noise itself: with σ_R configured ×0.5, ×1 and ×2 of the truth,
//! walls are found and P_χ is honest (NEES of the lines against their walls in the 95% band of a
//! χ²(2) mean) — from the first scan with each scan's own estimate (the default), once settled
//! (30 scans) when learned across scans. True noise constant (2 cm), and growing with range.

use lidar_ins::conventions::wrap_angle;
use lidar_ins::lidar::synth::{random_scene, render, Hit, Scanner};
use lidar_ins::lidar::{Extractor, ExtractorConfig, NoiseMode};
use lidar_ins::stats::chi2_mean_band;
use nalgebra::Vector2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// True noise: σ_R = 2 cm at every range, or 1 cm + 1 mm per metre (2 cm at 10 m).
fn scanner(per_m: bool) -> Scanner {
    let mut sc = Scanner::new(1081, 270.0, 40.0, TRUE_SIGMA);
    sc.sigma_angle = 2e-4;
    if per_m {
        sc.sigma_range = 0.5 * TRUE_SIGMA;
        sc.sigma_range_per_m = 0.05 * TRUE_SIGMA;
    }
    sc
}

const SETTLE_SCANS: usize = 30;
const TRUE_SIGMA: f64 = 0.02;

/// A line's NEES beyond this is a gross error (χ²(2) passes it with probability 3e-7): the line
/// holds a few points of another surface. Those are counted apart; the NEES of the others tests
/// P_χ.
const GROSS_NEES: f64 = 30.0;

#[derive(Debug, Default)]
struct Score {
    qualifying: usize,
    found: usize,
    nees_sum: f64,
    nees_n: usize,
    gross: usize,
}

/// Lines whose points are ≥ 90% from one wall, and that wall.
fn owner(ex: &Extractor, hits: &[Hit], i: usize, walls: usize) -> Option<usize> {
    let mut counts = vec![0usize; walls + 1];
    for &(s, e) in ex.line_point_ranges(i) {
        for p in s..e {
            match hits[ex.points().beam[p as usize] as usize] {
                Hit::Wall(w) => counts[w] += 1,
                _ => counts[walls] += 1,
            }
        }
    }
    let n: usize = counts.iter().sum();
    (0..walls).find(|&w| counts[w] * 10 >= n * 9)
}

fn run(
    noise: NoiseMode,
    sc: &Scanner,
    configured_sigma: f64,
    seed: u64,
    scans: usize,
) -> (Score, Extractor) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut ex = Extractor::new(ExtractorConfig {
        sigma_range_m: configured_sigma,
        sigma_angle_rad: sc.sigma_angle,
        noise,
        ..Default::default()
    })
    .unwrap();
    let settle = if noise == NoiseMode::Learned {
        SETTLE_SCANS
    } else {
        0
    };
    let mut out = Vec::new();
    let mut score = Score::default();
    for k in 0..settle + scans {
        let scene = random_scene(&mut rng);
        let (scan, hits) = render(&scene, sc, &mut rng);
        ex.extract(&scan, &mut out);
        if k < settle {
            continue;
        }
        let mut found = vec![false; scene.walls.len()];
        for (i, l) in out.iter().enumerate() {
            let Some(w) = owner(&ex, &hits, i, scene.walls.len()) else {
                continue;
            };
            let (phi, rho) = scene.walls[w].chi();
            let e = Vector2::new(wrap_angle(l.phi - phi), l.rho - rho);
            let nees = (e.transpose() * l.cov.try_inverse().unwrap() * e)[0];
            if nees >= GROSS_NEES {
                score.gross += 1;
                continue;
            }
            score.nees_sum += nees;
            score.nees_n += 1;
            found[w] = true;
        }
        for (w, &was_found) in found.iter().enumerate() {
            let on: Vec<usize> = (0..hits.len())
                .filter(|&b| hits[b] == Hit::Wall(w))
                .collect();
            if longest_run(&on) >= 15 {
                score.qualifying += 1;
                score.found += usize::from(was_found);
            }
        }
    }
    (score, ex)
}

fn longest_run(beams: &[usize]) -> usize {
    let (mut best, mut cur) = (0, 0);
    for (i, &b) in beams.iter().enumerate() {
        cur = if i > 0 && b == beams[i - 1] + 1 {
            cur + 1
        } else {
            1
        };
        best = best.max(cur);
    }
    best
}

/// Walls found ≥ 99% and NEES in band for each configured σ_R of `factors` × the truth.
fn check(noise: NoiseMode, per_m: bool, factors: &[f64]) {
    let sc = scanner(per_m);
    for (j, &factor) in factors.iter().enumerate() {
        let (s, ex) = run(noise, &sc, factor * TRUE_SIGMA, 500 + j as u64, 100);
        let found = s.found as f64 / s.qualifying as f64;
        let nees = s.nees_sum / s.nees_n as f64;
        let (lo, hi) = chi2_mean_band(2.0, s.nees_n, 0.95);
        let model = ex.range_noise();
        eprintln!(
            "{noise:?}, noise growing with range {per_m}, configured ×{factor}: found {found:.4} ({} walls), NEES {nees:.3} over {} lines (band {lo:.3}–{hi:.3}), {} gross; σ_R by octave {:?} (pieces {:?})",
            s.qualifying, s.nees_n, s.gross, model.sigma_m, model.pieces
        );
        assert!(
            s.gross * 200 <= s.nees_n,
            "×{factor}: {} gross errors in {} lines",
            s.gross,
            s.nees_n
        );
        assert!(found >= 0.99, "×{factor}: walls found {found}");
        assert!(
            nees >= lo && nees <= hi,
            "×{factor}: NEES {nees} outside {lo}–{hi}"
        );
    }
}

#[test]
fn each_scans_own_noise_half_to_double_of_truth() {
    check(NoiseMode::PerScan, false, &[0.5, 1.0, 2.0]);
}

#[test]
fn each_scans_own_noise_growing_with_range() {
    check(NoiseMode::PerScan, true, &[0.5, 1.0, 2.0]);
}

#[test]
fn noise_learned_across_scans_settles() {
    check(NoiseMode::Learned, false, &[0.5, 1.0, 2.0]);
}

/// A configured σ_R is checked against the fits: off by ×0.5, ×0.7, ×1.4 or ×2 it is reported
/// as too low or too high, with the fitted σ_R within 10% of the truth in every octave with
/// evidence (here all ranges together: these scenes' walls spread over the octaves, few
/// with the 3 pieces an octave needs in one scan); right, it is consistent.
#[test]
fn a_wrong_configured_sigma_is_reported() {
    use lidar_ins::lidar::noise_check::{NoiseVerdict, CHECK_EVERY, MIN_SAMPLES};
    let scans = (CHECK_EVERY * MIN_SAMPLES as u64) as usize + 20;
    let sc = scanner(false);
    for (j, factor) in [0.5, 0.7, 1.0, 1.4, 2.0].into_iter().enumerate() {
        let (_, ex) = run(
            NoiseMode::Configured,
            &sc,
            factor * TRUE_SIGMA,
            900 + j as u64,
            scans,
        );
        let check = ex.noise_check().expect("configured σ_R is checked");
        let v = check.verdict();
        let mut fitted: Vec<f64> = check.fitted_sigma().into_iter().flatten().collect();
        fitted.extend(check.fitted_sigma_all());
        eprintln!("configured ×{factor}: {v:?}, fitted σ_R {fitted:?}");
        assert!(!fitted.is_empty(), "×{factor}: no octave settled");
        for s in &fitted {
            assert!((s / TRUE_SIGMA - 1.0).abs() < 0.10, "×{factor}: fitted {s}");
        }
        match factor {
            f if f < 0.8 => assert!(matches!(v, NoiseVerdict::ConfiguredTooLow { .. }), "{v:?}"),
            f if f > 1.25 => assert!(matches!(v, NoiseVerdict::ConfiguredTooHigh { .. }), "{v:?}"),
            _ => assert!(matches!(v, NoiseVerdict::Consistent { .. }), "{v:?}"),
        }
    }
    let learned = Extractor::new(ExtractorConfig {
        noise: NoiseMode::Learned,
        ..Default::default()
    })
    .unwrap();
    assert!(
        learned.noise_check().is_none(),
        "a learned model is the fits' own"
    );
}
