//! `lidar-ins bench map-search`: seeded trials of the map search from a coarse prior (unknown
//! heading), each search timed on this thread. A trial searches as the navigator does: a
//! declined search is tried again with the scans driven since (see
//! `NavigatorConfig::search_window_after`), until one is confident or `drive_s` has passed.

use crate::eval::init::{
    judge, map_search_retry_inputs, map_search_trial_inputs, summarize_trials, with_velocity_error,
    MapSearchTrials, Schedule, TrialInputs, TrialOutcome,
};
use crate::fusion::map_search::{search, SearchConfig};
use crate::fusion::navigator::NavigatorConfig;
use crate::sim::scenario::Scenario;
use crate::sim::world::World;
use crate::sim::Trajectory;
use anyhow::{anyhow, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::time::Instant;

/// The navigator's search schedule, driving for up to `drive_s` (0: one search per trial).
pub fn schedule(nav: &NavigatorConfig, drive_s: f64) -> Schedule {
    Schedule {
        window_s: nav.search_window_s,
        window_max_s: nav.search_window_max_s,
        retry_s: nav.search_retry_s,
        drive_s,
    }
}

/// `trials` seeded trials (seeds `seed..seed+trials`) on `scenario` with a prior of `radius_m`
/// and the search schedule `nav` (its first window `nav.search_window_s`), each driving for up
/// to `drive_s` while its searches decline.
pub fn bench_map_search(
    scenario: &str,
    trials: usize,
    seed: u64,
    radius_m: f64,
    nav: &NavigatorConfig,
    drive_s: f64,
) -> Result<MapSearchTrials> {
    bench_map_search_vel_err(scenario, trials, seed, radius_m, nav, drive_s, 0.0)
}

/// [`bench_map_search`] with the windows' relative motion off by a velocity error of
/// `vel_err_mps` 1σ per horizontal axis, drawn per trial (see `with_velocity_error`).
pub fn bench_map_search_vel_err(
    scenario: &str,
    trials: usize,
    seed: u64,
    radius_m: f64,
    nav: &NavigatorConfig,
    drive_s: f64,
    vel_err_mps: f64,
) -> Result<MapSearchTrials> {
    let sc = Scenario::load(scenario).map_err(|e| anyhow!(e))?;
    let tr = sc.trajectory().map_err(|e| anyhow!(e))?;
    let world = sc.world(&tr);
    let (mut outcomes, mut ms) = (Vec::new(), Vec::new());
    for k in 0..trials as u64 {
        let mut rng = ChaCha8Rng::seed_from_u64((seed + k) ^ 0xD_E1_7A);
        let dv: [f64; 2] = [0, 1].map(|_| vel_err_mps * rng.sample::<f64, _>(StandardNormal));
        let run = Run {
            sc: &sc,
            tr: &tr,
            world: &world,
            nav,
            drive_s,
            dv,
        };
        let (o, t) = trial(&run, seed + k, radius_m)?;
        outcomes.push(o);
        ms.push(t);
    }
    let sched = schedule(nav, drive_s);
    Ok(MapSearchTrials {
        vel_err_mps,
        ..summarize_trials(outcomes, &mut ms, &nav.search, radius_m, sched)
    })
}

/// What every trial of a bench shares, and its velocity error.
struct Run<'a> {
    sc: &'a Scenario,
    tr: &'a Trajectory,
    world: &'a World,
    nav: &'a NavigatorConfig,
    drive_s: f64,
    dv: [f64; 2],
}

/// One trial: its searches until one is confident or the driving is over; the outcome of the
/// last and the compute of all (ms).
fn trial(run: &Run, seed: u64, radius_m: f64) -> Result<(TrialOutcome, f64)> {
    let Run {
        sc,
        tr,
        world,
        nav,
        drive_s,
        dv,
    } = *run;
    let mut first = map_search_trial_inputs(sc, tr, world, seed, radius_m, nav.search_window_s)?;
    with_velocity_error(&mut first, dv);
    let (mut total_ms, mut declines) = (0.0, 0u32);
    let mut later: Option<TrialInputs> = None;
    loop {
        let at = later.as_ref().unwrap_or(&first);
        let (o, t) = timed_search(at, &nav.search)?;
        total_ms += t;
        let after_s = (declines + 1) as f64 * nav.search_retry_s;
        let next = if o.confident || after_s > drive_s + 1e-9 {
            None
        } else {
            let w = nav.search_window_after(declines + 1);
            map_search_retry_inputs(sc, tr, world, seed, &first, after_s, w)?.map(|mut n| {
                with_velocity_error(&mut n, dv);
                n
            })
        };
        let Some(n) = next else {
            let o = TrialOutcome {
                searches: declines as usize + 1,
                after_s: at.t_s - first.t_s,
                ..o
            };
            return Ok((o, total_ms));
        };
        declines += 1;
        later = Some(n);
    }
}

fn timed_search(inp: &TrialInputs, cfg: &SearchConfig) -> Result<(TrialOutcome, f64)> {
    let t0 = Instant::now();
    let r = search(&inp.lines, &inp.map, &inp.prior, cfg)?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    Ok((judge(inp, &r, cfg), ms))
}
