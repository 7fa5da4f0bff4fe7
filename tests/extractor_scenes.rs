//! Detection quality on randomized scenes: 3–6 walls at 4–32 m, 2–5 trees/poles of 0.05–0.4 m
//! radius, σ_R 0.01–0.03 m, on a 721-beam 180° and a 1081-beam 270° scanner.

use lidar_ins::conventions::wrap_angle;
use lidar_ins::lidar::synth::{random_scene, render, Hit, Scanner};
use lidar_ins::lidar::{Extractor, ExtractorConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[derive(Default, Debug)]
struct Tally {
    scans: usize,
    walls_qualifying: usize,
    walls_found: usize,
    false_lines: usize,
    broken: usize,
    broken_bridged: usize,
    wall_returns: usize,
    wall_returns_assigned: usize,
}

/// Longest run of consecutive beams on wall `w`, and its extent (m).
fn longest_run(hits: &[Hit], ranges: &[f32], sc: &Scanner, w: usize) -> (usize, f64) {
    let (mut best, mut best_len) = (0usize, 0.0f64);
    let mut k = 0;
    while k < hits.len() {
        if hits[k] == Hit::Wall(w) {
            let s = k;
            while k < hits.len() && hits[k] == Hit::Wall(w) {
                k += 1;
            }
            let pt = |i: usize| {
                let th = sc.angle_min + i as f64 * sc.angle_increment;
                [ranges[i] as f64 * th.cos(), ranges[i] as f64 * th.sin()]
            };
            let (a, b) = (pt(s), pt(k - 1));
            let len = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
            if k - s > best {
                best = k - s;
                best_len = len;
            }
        } else {
            k += 1;
        }
    }
    (best, best_len)
}

#[allow(clippy::needless_range_loop)] // wall indices are the identities the hits carry
fn run(sc: &Scanner, seed: u64, scans: usize, t: &mut Tally) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut ex = Extractor::new(ExtractorConfig {
        sigma_range_m: sc.sigma_range,
        sigma_angle_rad: sc.sigma_angle,
        ..Default::default()
    })
    .unwrap();
    let mut out = Vec::new();
    for _ in 0..scans {
        let scene = random_scene(&mut rng);
        let (scan, hits) = render(&scene, sc, &mut rng);
        ex.extract(&scan, &mut out);
        t.scans += 1;
        // which wall each line's points came from
        let owner: Vec<Vec<usize>> = (0..out.len())
            .map(|i| {
                let mut counts = vec![0usize; scene.walls.len() + 1];
                for &(s, e) in ex.line_point_ranges(i) {
                    for p in s..e {
                        match hits[ex.points().beam[p as usize] as usize] {
                            Hit::Wall(w) => counts[w] += 1,
                            _ => counts[scene.walls.len()] += 1,
                        }
                    }
                }
                counts
            })
            .collect();
        let line_matches = |i: usize, w: usize| {
            let n: usize = owner[i].iter().sum();
            let (phi, rho) = scene.walls[w].chi();
            let l = &out[i];
            owner[i][w] * 10 >= n * 9
                && wrap_angle(l.phi - phi).abs() < 5.0 * l.cov[(0, 0)].sqrt() + 1e-3
                && (l.rho - rho).abs() < 5.0 * l.cov[(1, 1)].sqrt() + 5e-3
        };
        for i in 0..out.len() {
            if !(0..scene.walls.len()).any(|w| line_matches(i, w)) {
                t.false_lines += 1;
            }
        }
        for w in 0..scene.walls.len() {
            let (run_len, extent) = longest_run(&hits, &scan.ranges, sc, w);
            if run_len < 15 || extent < 1.0 {
                continue;
            }
            t.walls_qualifying += 1;
            let on_wall: Vec<usize> = (0..hits.len())
                .filter(|&k| hits[k] == Hit::Wall(w))
                .collect();
            t.wall_returns += on_wall.len();
            let matching: Vec<usize> = (0..out.len()).filter(|&i| line_matches(i, w)).collect();
            if !matching.is_empty() {
                t.walls_found += 1;
            }
            t.wall_returns_assigned += matching.iter().map(|&i| owner[i][w]).sum::<usize>();
            // broken by an occluder: two or more runs of ≥ 5 returns with a circle between them
            let mut runs = Vec::new();
            let mut k = 0;
            while k < on_wall.len() {
                let s = k;
                while k + 1 < on_wall.len() && on_wall[k + 1] == on_wall[k] + 1 {
                    k += 1;
                }
                runs.push((on_wall[s], on_wall[k], k - s + 1));
                k += 1;
            }
            let big: Vec<_> = runs.iter().filter(|r| r.2 >= 5).collect();
            let occluded = big
                .windows(2)
                .all(|p| (p[0].1 + 1..p[1].0).all(|b| matches!(hits[b], Hit::Circle(_))));
            if big.len() >= 2 && occluded {
                t.broken += 1;
                // one line, holding the bulk of every piece
                let in_run = |i: usize, r: &(usize, usize, usize)| {
                    ex.line_point_ranges(i)
                        .iter()
                        .flat_map(|&(s, e)| s..e)
                        .filter(|&p| (r.0..=r.1).contains(&(ex.points().beam[p as usize] as usize)))
                        .count()
                };
                if matching.len() == 1 && big.iter().all(|r| in_run(matching[0], r) * 2 >= r.2) {
                    t.broken_bridged += 1;
                }
            }
        }
    }
}

#[test]
fn detection_quality_on_random_scenes() {
    let mut total = Tally::default();
    for (k, &(beams, fov)) in [(721usize, 180.0), (1081, 270.0)].iter().enumerate() {
        for (j, &sr) in [0.01, 0.02, 0.03].iter().enumerate() {
            let mut sc = Scanner::new(beams, fov, 40.0, sr);
            sc.sigma_angle = 2e-4;
            let mut t = Tally::default();
            run(&sc, 100 + 10 * k as u64 + j as u64, 120, &mut t);
            eprintln!("{beams} beams σ_R {sr}: {t:?}");
            for (a, b) in [
                (&mut total.scans, t.scans),
                (&mut total.walls_qualifying, t.walls_qualifying),
                (&mut total.walls_found, t.walls_found),
                (&mut total.false_lines, t.false_lines),
                (&mut total.broken, t.broken),
                (&mut total.broken_bridged, t.broken_bridged),
                (&mut total.wall_returns, t.wall_returns),
                (&mut total.wall_returns_assigned, t.wall_returns_assigned),
            ] {
                *a += b;
            }
        }
    }
    let found = total.walls_found as f64 / total.walls_qualifying as f64;
    let false_per_scan = total.false_lines as f64 / total.scans as f64;
    let bridged = total.broken_bridged as f64 / total.broken as f64;
    let coverage = total.wall_returns_assigned as f64 / total.wall_returns as f64;
    eprintln!("found {found:.4} false/scan {false_per_scan:.4} bridged {bridged:.3} ({} broken) coverage {coverage:.4}", total.broken);
    assert!(found >= 0.995, "walls found {found}");
    assert!(
        false_per_scan <= 0.01,
        "false lines per scan {false_per_scan}"
    );
    assert!(
        total.broken >= 50,
        "too few broken walls to judge: {}",
        total.broken
    );
    assert!(bridged >= 0.90, "broken walls bridged {bridged}");
    assert!(coverage >= 0.97, "wall returns assigned {coverage}");
}
