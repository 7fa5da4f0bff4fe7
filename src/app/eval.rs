//! `lidar-ins eval`: Monte Carlo runs on every core, timed (the core's scoring has no clock).

use crate::eval::init::init_stats;
use crate::eval::{score, summarize, Report, Scored, EPOCH_NS};
use crate::fusion::deskew::Deskew;
use crate::fusion::navigator::{NavEvent, NavigatorConfig};
use crate::log::{Header, Record};
use crate::replay::{run, Aiding, RunOutput};
use crate::selfinit::run_self;
use crate::sim::scenario::Scenario;
use crate::sim::sensors::{simulate, ScanPolicy};
use anyhow::{anyhow, bail, Context as _, Result};

/// K Monte Carlo runs (seeds `seed..seed+K`) on all cores.
pub fn evaluate(sc: &Scenario, seed: u64, runs: usize, aiding: Aiding) -> Result<Report> {
    evaluate_with(sc, seed, runs, aiding, None)
}

/// [`evaluate`], with the filter's deskew mode overridden when `deskew` is given.
pub fn evaluate_with(
    sc: &Scenario,
    seed: u64,
    runs: usize,
    aiding: Aiding,
    deskew: Option<Deskew>,
) -> Result<Report> {
    let t0 = std::time::Instant::now();
    let runs = runs.max(1);
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(runs);
    let seeds: Vec<u64> = (0..runs as u64).map(|k| seed + k).collect();
    type RunResult = Result<(Header, Vec<Scored>, RunOutput, Vec<NavEvent>)>;
    let mut results: Vec<Option<RunResult>> = (0..runs).map(|_| None).collect();
    std::thread::scope(|s| {
        let chunks: Vec<_> = results
            .chunks_mut(runs.div_ceil(threads))
            .zip(seeds.chunks(runs.div_ceil(threads)))
            .collect();
        for (slot, sd) in chunks {
            s.spawn(move || {
                for (o, &seed) in slot.iter_mut().zip(sd) {
                    *o = Some(one_run(sc, seed, aiding, deskew));
                }
            });
        }
    });
    let mut header = None;
    let mut scored = Vec::new();
    let mut events = Vec::new();
    for r in results {
        let (h, s, o, ev) = r.ok_or_else(|| anyhow!("a Monte Carlo run did not run"))??;
        header.get_or_insert(h);
        scored.push((s, o));
        events.push(ev);
    }
    let h = header.ok_or_else(|| anyhow!("no runs"))?;
    let mut rep = summarize(&h, &scored, aiding, t0.elapsed().as_secs_f64());
    if h.init_state.is_none() {
        let views: Vec<_> = scored
            .iter()
            .zip(&events)
            .map(|((s, _), e)| (s.as_slice(), e.as_slice()))
            .collect();
        rep.init = Some(init_stats(&views));
    }
    Ok(rep)
}

/// One run: through the self-initializing navigator when the log has no initial state.
fn one_run(
    sc: &Scenario,
    seed: u64,
    aiding: Aiding,
    deskew: Option<Deskew>,
) -> Result<(Header, Vec<Scored>, RunOutput, Vec<NavEvent>)> {
    let ctx = || format!("scenario '{}', seed {seed}", sc.name);
    let (mut h, recs) = simulate(sc, seed, ScanPolicy::AidingOnly, 10.0).with_context(ctx)?;
    h.filter.deskew = deskew.unwrap_or(h.filter.deskew);
    let (out, events) = if h.init_state.is_none() {
        let r = run_self(
            &h,
            &recs,
            aiding,
            EPOCH_NS,
            &NavigatorConfig::default(),
            None,
        )
        .with_context(ctx)?;
        (r.out, r.events)
    } else {
        (
            run(&h, &recs, aiding, EPOCH_NS).with_context(ctx)?,
            Vec::new(),
        )
    };
    let scored = score(&h, &recs, &out);
    Ok((h, scored, out, events))
}

/// Score a log that carries truth (`lidar-ins eval --log`).
pub fn evaluate_log(h: &Header, records: &[Record], aiding: Aiding) -> Result<Report> {
    let t0 = std::time::Instant::now();
    let out = run(h, records, aiding, EPOCH_NS).map_err(|e| anyhow!("replay: {e}"))?;
    let s = score(h, records, &out);
    if s.is_empty() {
        bail!("the log carries no truth records on the 10 Hz grid");
    }
    Ok(summarize(
        h,
        &[(s, out)],
        aiding,
        t0.elapsed().as_secs_f64(),
    ))
}

/// `eval`: simulate a scenario's Monte Carlo runs, or score a log that carries truth.
pub fn eval(
    scenario: Option<&str>,
    log: Option<&std::path::Path>,
    seed: Option<u64>,
    runs: usize,
    aiding: Aiding,
    init: Option<crate::fusion::init::InitMode>,
    deskew: Option<Deskew>,
) -> Result<Report> {
    match (scenario, log) {
        (Some(name), _) => {
            let mut sc = Scenario::load(name).map_err(anyhow::Error::msg)?;
            if let Some(mode) = init {
                sc.init.mode = mode;
            }
            evaluate_with(&sc, seed.unwrap_or(sc.seed), runs, aiding, deskew)
        }
        (None, Some(l)) => {
            let (mut h, recs) = super::tools::load_log(l)?;
            h.filter.deskew = deskew.unwrap_or(h.filter.deskew);
            evaluate_log(&h, &recs, aiding)
        }
        (None, None) => bail!("eval needs --scenario or --log"),
    }
}
