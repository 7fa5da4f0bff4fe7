//! `lidar-ins bench map-search`: seeded trials of the map search from a coarse prior (unknown
//! heading), each search timed on this thread.

use crate::eval::init::{judge, map_search_trial_inputs, summarize_trials, MapSearchTrials};
use crate::fusion::map_search::{search, SearchConfig};
use crate::sim::scenario::Scenario;
use anyhow::{anyhow, Result};
use std::time::Instant;

/// `trials` seeded trials (seeds `seed..seed+trials`) on `scenario` with a prior of `radius_m`,
/// the scans of the last `window_s` seconds.
pub fn bench_map_search(
    scenario: &str,
    trials: usize,
    seed: u64,
    radius_m: f64,
    window_s: f64,
) -> Result<MapSearchTrials> {
    let sc = Scenario::load(scenario).map_err(|e| anyhow!(e))?;
    let tr = sc.trajectory().map_err(|e| anyhow!(e))?;
    let world = sc.world(&tr);
    let cfg = SearchConfig::default();
    let (mut outcomes, mut ms) = (Vec::new(), Vec::new());
    for k in 0..trials as u64 {
        let inp = map_search_trial_inputs(&sc, &tr, &world, seed + k, radius_m, window_s)?;
        let t0 = Instant::now();
        let r = search(&inp.lines, &inp.map, &inp.prior, &cfg)?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
        outcomes.push(judge(&inp, &r, &cfg));
    }
    Ok(summarize_trials(outcomes, &mut ms, &cfg, radius_m))
}
