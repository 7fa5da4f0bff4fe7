//! Scoring self-initialization: how soon and how well the heading is known after the car
//! moves, NEES over the first minute, and seeded trials of the map search.

use super::Scored;
use crate::conventions::{
    from_yaw_pitch_roll, ns_to_s, s_to_ns, wrap_angle, yaw_pitch_roll, Quat, Vec3,
};
use crate::fusion::map_search::{
    score_pose, Pose2, SearchConfig, SearchLine, SearchPrior, SearchResult,
};
use crate::fusion::navigator::{NavEvent, StartedBy};
use crate::lidar::Extractor;
use crate::map::Plane;
use crate::sim::scenario::Scenario;
use crate::sim::sensors::scan_at;
use crate::sim::world::{Nearby, World};
use crate::sim::Trajectory;
use crate::stats::chi2_mean_band;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;
use std::collections::BTreeMap;

/// Self-initialization figures over K runs (eval JSON key `init`).
#[derive(Debug, Clone, Default, Serialize)]
pub struct InitStats {
    pub runs_started: usize,
    pub started_by_map_search: usize,
    /// Start of motion and first state, mean over runs (s).
    pub moving_at_s: f64,
    pub started_at_s: f64,
    /// |heading error| 10 s after the car started moving: the largest over runs (deg).
    pub heading_err_deg_at_10s_max: f64,
    /// The largest |heading error| from 10 s to 60 s after moving, over runs (deg).
    pub heading_err_deg_10_to_60s_max: f64,
    /// Run-averaged NEES over the first 60 s of each run's estimate: mean, and the fraction of
    /// epochs inside the 95% χ² band of the mean.
    pub nees_pos_first_60s: f64,
    pub nees_att_first_60s: f64,
    pub nees_pos_first_60s_in_95: f64,
    pub nees_att_first_60s_in_95: f64,
}

fn started(events: &[NavEvent]) -> Option<(i64, StartedBy, Option<i64>)> {
    events.iter().find_map(|e| match e {
        NavEvent::Started {
            t_ns,
            by,
            moving_since_ns,
        } => Some((*t_ns, *by, *moving_since_ns)),
        _ => None,
    })
}

/// The self-initialization figures of scored runs and their navigator events.
pub fn init_stats(runs: &[(&[Scored], &[NavEvent])]) -> InitStats {
    let mut st = InitStats::default();
    let (mut mv, mut sa) = (0.0, 0.0);
    // per epoch time: (count, Σ NEES pos, Σ NEES att), for epochs in each run's first 60 s
    let mut by_t: BTreeMap<i64, (usize, f64, f64)> = BTreeMap::new();
    for (scored, events) in runs {
        let Some((t0, by, moving)) = started(events) else {
            continue;
        };
        st.runs_started += 1;
        st.started_by_map_search += (by == StartedBy::MapSearch) as usize;
        sa += ns_to_s(t0);
        let t_move = moving.unwrap_or(t0);
        mv += ns_to_s(t_move);
        let at10 = t_move + s_to_ns(10.0);
        for s in scored.iter() {
            let e = s.yaw_err.to_degrees().abs();
            if s.t_ns >= at10 && s.t_ns < at10 + s_to_ns(50.0) {
                st.heading_err_deg_10_to_60s_max = st.heading_err_deg_10_to_60s_max.max(e);
            }
            if s.t_ns >= at10 && s.t_ns < at10 + s_to_ns(0.1) {
                st.heading_err_deg_at_10s_max = st.heading_err_deg_at_10s_max.max(e);
            }
            if s.t_ns >= t0 && s.t_ns < t0 + s_to_ns(60.0) {
                let c = by_t.entry(s.t_ns).or_default();
                *c = (c.0 + 1, c.1 + s.nees_pos, c.2 + s.nees_att);
            }
        }
    }
    let n = st.runs_started.max(1);
    st.moving_at_s = mv / n as f64;
    st.started_at_s = sa / n as f64;
    let full: Vec<_> = by_t.values().filter(|c| c.0 == st.runs_started).collect();
    let (lo, hi) = chi2_mean_band(3.0, n, 0.95);
    let m = full.len().max(1) as f64;
    st.nees_pos_first_60s = full.iter().map(|c| c.1 / c.0 as f64).sum::<f64>() / m;
    st.nees_att_first_60s = full.iter().map(|c| c.2 / c.0 as f64).sum::<f64>() / m;
    let inside = |v: f64| (v >= lo && v <= hi) as usize as f64;
    st.nees_pos_first_60s_in_95 = full.iter().map(|c| inside(c.1 / c.0 as f64)).sum::<f64>() / m;
    st.nees_att_first_60s_in_95 = full.iter().map(|c| inside(c.2 / c.0 as f64)).sum::<f64>() / m;
    st
}

/// What one map-search trial hands the search, and the truth to judge it by.
pub struct TrialInputs {
    pub lines: Vec<SearchLine>,
    pub map: Vec<Plane>,
    pub prior: SearchPrior,
    pub truth: Pose2,
    pub t_s: f64,
    /// The levelling error and the prior centre's offset from the truth: a later search of
    /// the same trial ([`map_search_retry_inputs`]) keeps both (the INS carries them along).
    pub level_err: Quat,
    pub prior_offset: Vec3,
}

/// One trial's verdict: correct within 1 m and 1°.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TrialOutcome {
    pub t_s: f64,
    pub confident: bool,
    pub correct: bool,
    pub pos_err_m: f64,
    pub yaw_err_deg: f64,
    pub hypotheses: usize,
    pub segments: usize,
    pub lines: usize,
    pub score_m: f64,
    pub runner_up_m: f64,
    /// What the search scores the true pose (`score_pose`): below `score_m` on a wrong answer
    /// means the scoring preferred it; at or above means the truth was never hypothesized.
    pub truth_score_m: f64,
    /// The runner-up's pose relative to the truth: along and across the true heading (m),
    /// heading (deg).
    pub runner_up_err: Option<[f64; 3]>,
    pub scans: usize,
    pub ridge_m: f64,
    /// Searches of the trial up to this one's answer (1: the first), and the driving between
    /// the first and this one (s).
    pub searches: usize,
    pub after_s: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum TrialError {
    #[error("scenario lidar {0}: extractor config: {1}")]
    Extractor(String, crate::lidar::ConfigError),
}

/// Trial `seed` on scenario `sc`: a random instant of the drive and the aiding scans of every
/// LIDAR over the `window_s` before it, placed by the true relative motion (what the INS gives
/// over seconds, to centimetres) with roll and pitch as levelling gives them (truth + 0.2° 1σ);
/// a prior centre uniform within `radius_m` of the truth; the map with the scenario's map error.
pub fn map_search_trial_inputs(
    sc: &Scenario,
    tr: &Trajectory,
    world: &World,
    seed: u64,
    radius_m: f64,
    window_s: f64,
) -> Result<TrialInputs, TrialError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EA_2C4);
    let dur = sc.duration(tr);
    let scan_dt = 1.0 / sc.lidar.first().map_or(20.0, |l| l.scan_rate_hz);
    let t_s = (rng.random_range(window_s..dur) / scan_dt).floor() * scan_dt;
    let kin = tr.at(t_s);
    let (yaw, _, _) = yaw_pitch_roll(&kin.q_g_i);
    let tilt = 0.2f64.to_radians();
    let (dp, dr): (f64, f64) = (
        StandardNormal.sample(&mut rng),
        StandardNormal.sample(&mut rng),
    );
    let level_err = from_yaw_pitch_roll(0.0, dp * tilt, dr * tilt);
    let lines = window_lines(sc, tr, world, t_s, window_s, &level_err, &mut rng)?;
    let (u, a): (f64, f64) = (rng.random(), rng.random());
    let (r, th) = (radius_m * u.sqrt(), a * std::f64::consts::TAU);
    let prior_offset = Vec3::new(r * th.cos(), r * th.sin(), 0.0);
    Ok(TrialInputs {
        lines,
        map: sc.noisy_map(world, seed),
        prior: SearchPrior {
            center: kin.p_g_i + prior_offset,
            radius_m,
        },
        truth: Pose2 {
            north_m: kin.p_g_i.x,
            east_m: kin.p_g_i.y,
            yaw_rad: yaw,
        },
        t_s,
        level_err,
        prior_offset,
    })
}

/// The lines of every LIDAR's aiding scans over the `window_s` up to `t_s`, each placed in H of
/// `t_s` by the true relative motion, tilted by the levelling error `level_err`.
fn window_lines(
    sc: &Scenario,
    tr: &Trajectory,
    world: &World,
    t_s: f64,
    window_s: f64,
    level_err: &Quat,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<SearchLine>, TrialError> {
    let kin = tr.at(t_s);
    let (yaw, _, _) = yaw_pitch_roll(&kin.q_g_i);
    let q_h_g = crate::conventions::exp_so3(&Vec3::new(0.0, 0.0, -yaw));
    let (mut near, mut lines) = (Nearby::default(), Vec::new());
    for l in &sc.lidar {
        let mut ex = Extractor::new(l.extractor_config(&sc.extractor))
            .map_err(|e| TrialError::Extractor(l.name.clone(), e))?;
        let every = 1.0 / l.aiding_rate_hz.max(1e-3);
        let n = (window_s / every + 1e-9).floor() as usize;
        for k in 0..=n {
            let tk = t_s - k as f64 * every;
            let kk = tr.at(tk);
            let scan = scan_at(world, &mut near, l, &kk, sc.imu_height_m, s_to_ns(tk), rng);
            let mut out = Vec::new();
            ex.extract(&scan, &mut out);
            lines.extend(out.into_iter().map(|x| SearchLine {
                ext: l.extrinsics(),
                line: x,
                p_h_i: q_h_g * (kk.p_g_i - kin.p_g_i),
                q_h_i: level_err * q_h_g * kk.q_g_i,
            }));
        }
    }
    Ok(lines)
}

/// A later search of trial `first` (seed `seed`), `after_s` of driving after its first: the
/// scans of the `window_s` up to then (fresh scanner noise), the same levelling error, the
/// prior centre carried along by the INS with the same offset from the truth, as the
/// navigator's searches after a decline see them. `None` past the end of the drive.
pub fn map_search_retry_inputs(
    sc: &Scenario,
    tr: &Trajectory,
    world: &World,
    seed: u64,
    first: &TrialInputs,
    after_s: f64,
    window_s: f64,
) -> Result<Option<TrialInputs>, TrialError> {
    let t_s = first.t_s + after_s;
    if t_s > sc.duration(tr) || after_s <= 0.0 {
        return Ok(None);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EA_2C4);
    rng.set_stream(1 + (after_s * 1e3).round() as u64);
    let lines = window_lines(sc, tr, world, t_s, window_s, &first.level_err, &mut rng)?;
    let kin = tr.at(t_s);
    let (yaw, _, _) = yaw_pitch_roll(&kin.q_g_i);
    Ok(Some(TrialInputs {
        lines,
        map: first.map.clone(),
        prior: SearchPrior {
            center: kin.p_g_i + first.prior_offset,
            radius_m: first.prior.radius_m,
        },
        truth: Pose2 {
            north_m: kin.p_g_i.x,
            east_m: kin.p_g_i.y,
            yaw_rad: yaw,
        },
        t_s,
        level_err: first.level_err,
        prior_offset: first.prior_offset,
    }))
}

/// The lines of `inp` placed as by an INS whose velocity is off by `dv_h` (m/s, in H,
/// constant over the window): each line moves by `dv_h` times its time before the reference.
/// What a window of scans is worth when the relative motion is not exact.
pub fn with_velocity_error(inp: &mut TrialInputs, dv_h: [f64; 2]) {
    let t_ref = s_to_ns(inp.t_s);
    for l in &mut inp.lines {
        let dt = ns_to_s(l.line.t_ns - t_ref);
        l.p_h_i += Vec3::new(dv_h[0] * dt, dv_h[1] * dt, 0.0);
    }
}

/// Judge a search result against the trial's truth.
pub fn judge(inp: &TrialInputs, r: &SearchResult, cfg: &SearchConfig) -> TrialOutcome {
    let (pe, ye) = r.pose.map_or((f64::INFINITY, f64::INFINITY), |p| {
        (
            ((p.north_m - inp.truth.north_m).powi(2) + (p.east_m - inp.truth.east_m).powi(2))
                .sqrt(),
            wrap_angle(p.yaw_rad - inp.truth.yaw_rad).to_degrees().abs(),
        )
    });
    TrialOutcome {
        t_s: inp.t_s,
        confident: r.confident,
        correct: r.confident && pe < 1.0 && ye < 1.0,
        pos_err_m: pe,
        yaw_err_deg: ye,
        hypotheses: r.hypotheses,
        segments: r.segments_used,
        lines: inp.lines.len(),
        score_m: r.score_m,
        runner_up_m: r.runner_up_m,
        truth_score_m: score_pose(&inp.truth, &inp.lines, &inp.map, &inp.prior, cfg),
        runner_up_err: r.runner_up.map(|p| relative_to(&inp.truth, &p)),
        scans: r.scans,
        ridge_m: r.ridge_m,
        searches: 1,
        after_s: 0.0,
    }
}

/// `p` relative to `truth`: along and across `truth`'s heading (m), heading difference (deg).
fn relative_to(truth: &Pose2, p: &Pose2) -> [f64; 3] {
    let (dn, de) = (p.north_m - truth.north_m, p.east_m - truth.east_m);
    let (s, c) = truth.yaw_rad.sin_cos();
    [
        c * dn + s * de,
        -s * dn + c * de,
        wrap_angle(p.yaw_rad - truth.yaw_rad).to_degrees(),
    ]
}

/// Seeded trials summary (`lidar-ins bench map-search --json`).
#[derive(Debug, Clone, Default, Serialize)]
pub struct MapSearchTrials {
    pub trials: usize,
    pub correct: usize,
    pub wrong_confident: usize,
    pub not_confident: usize,
    pub pos_err_rms_m: f64,
    pub yaw_err_rms_deg: f64,
    /// Compute of each trial: all its searches (ms).
    pub compute_ms_median: f64,
    pub compute_ms_max: f64,
    /// Trials whose first search was confident and correct (the single-search figure).
    pub correct_at_first_search: usize,
    /// The most searches, and the most driving to the answer, of a correct trial (s).
    pub searches_max: usize,
    pub after_s_max: f64,
    /// The schedule: a declined search is tried again `retry_s` later with a window
    /// `retry_s` longer (from `window_s` up to `window_max_s`), for up to `drive_s`.
    pub schedule: Schedule,
    /// The windows' relative motion was off by a velocity error of this 1σ per horizontal axis
    /// (m/s; set by the caller).
    pub vel_err_mps: f64,
    pub config: SearchConfig,
    pub prior_radius_m: f64,
    pub outcomes: Vec<TrialOutcome>,
}

/// When a trial's searches run: the navigator's schedule (`NavigatorConfig::search_window_s`,
/// `search_window_max_s`, `search_retry_s`) and how long the bench keeps driving (s).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Schedule {
    pub window_s: f64,
    pub window_max_s: f64,
    pub retry_s: f64,
    pub drive_s: f64,
}

/// Summarize trial outcomes and their compute times (ms, measured by the caller).
pub fn summarize_trials(
    outcomes: Vec<TrialOutcome>,
    ms: &mut [f64],
    cfg: &SearchConfig,
    radius_m: f64,
    schedule: Schedule,
) -> MapSearchTrials {
    ms.sort_by(f64::total_cmp);
    let ok: Vec<_> = outcomes.iter().filter(|o| o.correct).collect();
    let n = ok.len().max(1) as f64;
    MapSearchTrials {
        trials: outcomes.len(),
        correct: ok.len(),
        wrong_confident: outcomes
            .iter()
            .filter(|o| o.confident && !o.correct)
            .count(),
        not_confident: outcomes.iter().filter(|o| !o.confident).count(),
        pos_err_rms_m: (ok.iter().map(|o| o.pos_err_m.powi(2)).sum::<f64>() / n).sqrt(),
        yaw_err_rms_deg: (ok.iter().map(|o| o.yaw_err_deg.powi(2)).sum::<f64>() / n).sqrt(),
        compute_ms_median: ms.get(ms.len() / 2).copied().unwrap_or(0.0),
        compute_ms_max: ms.last().copied().unwrap_or(0.0),
        correct_at_first_search: ok.iter().filter(|o| o.searches == 1).count(),
        searches_max: ok.iter().map(|o| o.searches).max().unwrap_or(0),
        after_s_max: ok.iter().map(|o| o.after_s).fold(0.0, f64::max),
        schedule,
        vel_err_mps: 0.0,
        config: cfg.clone(),
        prior_radius_m: radius_m,
        outcomes,
    }
}
