//! Accuracy against truth: errors along and across the direction of travel, NEES of position and
//! attitude against χ² bands, LIDAR residual statistics, and the filter's σ at the GNSS loss and
//! at the end of the outage. Produces the JSON of `lidar-ins eval`.

use crate::conventions::{attitude_error, ns_to_s, wrap_angle, yaw_pitch_roll, TimeNs, Vec3};
use crate::log::{Header, Record, Truth};
use crate::replay::{run, Aiding, RunOutput};
use crate::sim::scenario::Scenario;
use crate::sim::sensors::{simulate, ScanPolicy};
use crate::stats::chi2_mean_band;
use serde::Serialize;
use std::collections::HashMap;

pub mod gnss;
pub mod init;

/// Scoring epoch spacing (10 Hz).
pub const EPOCH_NS: TimeNs = 100_000_000;

#[derive(Debug, Clone, Default, Serialize)]
pub struct ErrorStats {
    pub epochs: usize,
    pub rms_lateral_m: f64,
    pub max_lateral_m: f64,
    pub rms_along_m: f64,
    pub rms_down_m: f64,
    pub rms_yaw_deg: f64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Sigma {
    pub t_s: f64,
    pub n_m: f64,
    pub e_m: f64,
    pub d_m: f64,
    pub yaw_deg: f64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct LidarStats {
    pub scans: u64,
    pub lines_extracted: u64,
    pub lines_associated: u64,
    pub residuals_within_3sigma: f64,
    pub nis_mean: f64,
    /// Lines not used because two distinct mapped planes explained them about equally well.
    pub lines_ambiguous: u64,
    /// Refused GNSS fixes the LIDAR judged while lost, and those taken (`fusion::reanchor`).
    pub reanchors_judged: u64,
    pub reanchors_applied: u64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct SigmaPair {
    pub at_gnss_off: Option<Sigma>,
    pub at_outage_end: Option<Sigma>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub source: String,
    pub aiding: String,
    pub runs: usize,
    pub outage: ErrorStats,
    pub overall: ErrorStats,
    pub nees_pos_mean: f64,
    pub nees_att_mean: f64,
    pub nees_pos_in_95: f64,
    pub nees_att_in_95: f64,
    pub lidar: LidarStats,
    pub sigma: SigmaPair,
    pub late_or_refused_inputs: u64,
    pub wall_s: f64,
    /// NEES means over the GNSS-outage epochs only.
    pub nees_pos_mean_outage: f64,
    pub nees_att_mean_outage: f64,
    /// Motion aids (wheel speed, NHC, ZUPT): NIS statistics per kind.
    pub aids: Vec<AidStats>,
    /// Self-initialization figures, for runs started from the data alone.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init: Option<init::InitStats>,
}

/// One motion aid's updates over all runs.
#[derive(Debug, Clone, Default, Serialize)]
pub struct AidStats {
    pub kind: String,
    pub updates: u64,
    /// Mean NIS divided by its degrees of freedom (1 is consistent).
    pub nis_mean_per_dof: f64,
    /// Fraction of NIS values within the χ²(dof) 95% quantile (0.95 is consistent).
    pub nis_within_95: f64,
}

/// Per-epoch scores of one run.
#[derive(Debug, Clone)]
pub struct Scored {
    pub t_ns: TimeNs,
    pub in_outage: bool,
    pub lateral: f64,
    pub along: f64,
    pub down: f64,
    pub yaw_err: f64,
    pub nees_pos: f64,
    pub nees_att: f64,
    pub sigma: Sigma,
}

fn in_outage(h: &Header, t: f64) -> bool {
    h.gnss_outages_s.iter().any(|w| t >= w[0] && t < w[1])
}

/// Score a run against the truth records of its log.
pub fn score(h: &Header, records: &[Record], out: &RunOutput) -> Vec<Scored> {
    let truth: HashMap<TimeNs, Truth> = records
        .iter()
        .filter_map(|r| {
            if let Record::Truth(t) = r {
                Some((t.t_ns, *t))
            } else {
                None
            }
        })
        .collect();
    let mut dir = Vec3::new(1.0, 0.0, 0.0);
    let mut res = Vec::new();
    for row in &out.rows {
        let Some(tr) = truth.get(&row.t_ns) else {
            continue;
        };
        let vh = Vec3::new(tr.v_g_i.x, tr.v_g_i.y, 0.0);
        if vh.norm() > 0.5 {
            dir = vh.normalize();
        }
        let e = tr.p_g_i - row.p_g_i;
        let perp = Vec3::new(-dir.y, dir.x, 0.0);
        let dth = attitude_error(&tr.q_g_i, &row.q_g_i);
        let (yt, _, _) = yaw_pitch_roll(&tr.q_g_i);
        let (ye, _, _) = yaw_pitch_roll(&row.q_g_i);
        let nees = |m: &crate::conventions::Mat3, v: &Vec3| {
            m.try_inverse()
                .map_or(f64::NAN, |mi| (v.transpose() * mi * v)[0])
        };
        res.push(Scored {
            t_ns: row.t_ns,
            in_outage: in_outage(h, ns_to_s(row.t_ns)),
            lateral: e.dot(&perp),
            along: e.dot(&dir),
            down: e.z,
            yaw_err: wrap_angle(yt - ye),
            nees_pos: nees(&row.p_pos, &e),
            nees_att: nees(&row.p_att, &dth),
            sigma: Sigma {
                t_s: ns_to_s(row.t_ns),
                n_m: row.p_pos[(0, 0)].sqrt(),
                e_m: row.p_pos[(1, 1)].sqrt(),
                d_m: row.p_pos[(2, 2)].sqrt(),
                yaw_deg: row.p_att[(2, 2)].sqrt().to_degrees(),
            },
        });
    }
    res
}

pub fn error_stats<'a>(it: impl Iterator<Item = &'a Scored>) -> ErrorStats {
    let mut s = ErrorStats::default();
    let (mut l2, mut a2, mut d2, mut y2) = (0.0, 0.0, 0.0, 0.0);
    for e in it {
        s.epochs += 1;
        l2 += e.lateral * e.lateral;
        a2 += e.along * e.along;
        d2 += e.down * e.down;
        y2 += e.yaw_err * e.yaw_err;
        s.max_lateral_m = s.max_lateral_m.max(e.lateral.abs());
    }
    if s.epochs > 0 {
        let n = s.epochs as f64;
        s.rms_lateral_m = (l2 / n).sqrt();
        s.rms_along_m = (a2 / n).sqrt();
        s.rms_down_m = (d2 / n).sqrt();
        s.rms_yaw_deg = (y2 / n).sqrt().to_degrees();
    }
    s
}

/// One simulated run: the log, its filter output and the scores.
/// A scored run that could not be made: the scenario or the replay failed.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Scenario(#[from] crate::sim::scenario::ScenarioError),
    #[error(transparent)]
    Run(#[from] crate::replay::RunError),
}

/// Simulate `sc` with noise seed `seed` (aiding scans only) and replay it with `aiding`.
pub fn simulate_and_run(
    sc: &Scenario,
    seed: u64,
    aiding: Aiding,
) -> Result<(Header, Vec<Record>, RunOutput), EvalError> {
    let (h, recs) = simulate(sc, seed, ScanPolicy::AidingOnly, 10.0)?;
    let out = run(&h, &recs, aiding, EPOCH_NS)?;
    Ok((h, recs, out))
}

/// Summarize K scored runs of the same scenario into the report.
pub fn summarize(
    h: &Header,
    runs: &[(Vec<Scored>, RunOutput)],
    aiding: Aiding,
    wall_s: f64,
) -> Report {
    let all: Vec<&Scored> = runs.iter().flat_map(|r| r.0.iter()).collect();
    let k = runs.len();
    // run-averaged NEES per epoch, at the epochs every run has (self-initialized runs start
    // at slightly different times)
    let mut by_t: std::collections::BTreeMap<TimeNs, (usize, f64, f64)> = Default::default();
    for r in runs {
        for s in &r.0 {
            let c = by_t.entry(s.t_ns).or_default();
            *c = (c.0 + 1, c.1 + s.nees_pos, c.2 + s.nees_att);
        }
    }
    let (lo, hi) = chi2_mean_band(3.0, k.max(1), 0.95);
    let (mut inp, mut ina, mut n_ep) = (0usize, 0usize, 0usize);
    for &(n, sp, sa) in by_t.values().filter(|c| c.0 == k) {
        let (mp, ma) = (sp / n as f64, sa / n as f64);
        n_ep += 1;
        inp += (mp >= lo && mp <= hi) as usize;
        ina += (ma >= lo && ma <= hi) as usize;
    }
    let mean = |f: &dyn Fn(&Scored) -> f64| {
        all.iter().map(|s| f(s)).sum::<f64>() / all.len().max(1) as f64
    };
    // σ at the first GNSS loss and at the end of that outage, averaged over runs
    let outage = h.gnss_outages_s.first().copied();
    let sigma_at = |t_s: f64| -> Option<Sigma> {
        let picks: Vec<&Scored> = runs
            .iter()
            .filter_map(|r| r.0.iter().rev().find(|s| s.sigma.t_s <= t_s + 1e-9))
            .collect();
        if picks.is_empty() {
            return None;
        }
        let n = picks.len() as f64;
        Some(Sigma {
            t_s: picks[0].sigma.t_s,
            n_m: picks.iter().map(|s| s.sigma.n_m).sum::<f64>() / n,
            e_m: picks.iter().map(|s| s.sigma.e_m).sum::<f64>() / n,
            d_m: picks.iter().map(|s| s.sigma.d_m).sum::<f64>() / n,
            yaw_deg: picks.iter().map(|s| s.sigma.yaw_deg).sum::<f64>() / n,
        })
    };
    let sigma = match outage {
        Some([a, b]) => SigmaPair {
            // the last epochs before GNSS goes and before it comes back
            at_gnss_off: sigma_at(a),
            at_outage_end: sigma_at(b - 1e-3),
        },
        None => SigmaPair::default(),
    };
    let mut lidar = LidarStats::default();
    let (mut inside, mut assoc, mut nis) = (0u64, 0u64, 0.0);
    for (_, o) in runs {
        lidar.scans += o.lidar.len() as u64;
        for e in &o.events {
            if let crate::fusion::navigator::NavEvent::Reanchor { applied, .. } = e {
                lidar.reanchors_judged += 1;
                lidar.reanchors_applied += *applied as u64;
            }
        }
        for st in &o.lidar {
            lidar.lines_extracted += st.lines.len() as u64;
            lidar.lines_ambiguous += st.report.ambiguous as u64;
            for l in &st.report.lines {
                if let (Some(r), Some(s)) = (l.residual, l.s) {
                    assoc += 1;
                    inside +=
                        (r[0].abs() <= 3.0 * s[0].sqrt() && r[1].abs() <= 3.0 * s[3].sqrt()) as u64;
                    nis += l.nis.unwrap_or(0.0);
                }
            }
        }
    }
    lidar.lines_associated = assoc;
    lidar.residuals_within_3sigma = if assoc > 0 {
        inside as f64 / assoc as f64
    } else {
        0.0
    };
    lidar.nis_mean = if assoc > 0 { nis / assoc as f64 } else { 0.0 };
    let c = runs
        .iter()
        .map(|r| {
            r.1.counts.late_dropped
                + r.1.counts.imu_rejected
                + r.1.counts.imu_not_increasing
                + r.1.counts.duplicate
        })
        .sum();
    let outage_epochs = || all.iter().filter(|s| s.in_outage);
    let n_out = outage_epochs().count().max(1) as f64;
    Report {
        nees_pos_mean_outage: outage_epochs().map(|s| s.nees_pos).sum::<f64>() / n_out,
        nees_att_mean_outage: outage_epochs().map(|s| s.nees_att).sum::<f64>() / n_out,
        aids: aid_stats(runs),
        source: h.source.clone(),
        aiding: aiding.name(),
        runs: k,
        outage: error_stats(all.iter().copied().filter(|s| s.in_outage)),
        overall: error_stats(all.iter().copied()),
        nees_pos_mean: mean(&|s| s.nees_pos),
        nees_att_mean: mean(&|s| s.nees_att),
        nees_pos_in_95: inp as f64 / n_ep.max(1) as f64,
        nees_att_in_95: ina as f64 / n_ep.max(1) as f64,
        lidar,
        sigma,
        late_or_refused_inputs: c,
        wall_s,
        init: None,
    }
}

/// NIS statistics of each motion aid, in a fixed order.
fn aid_stats(runs: &[(Vec<Scored>, RunOutput)]) -> Vec<AidStats> {
    use crate::fusion::AidKind;
    let mut out = Vec::new();
    for kind in [AidKind::WheelSpeed, AidKind::Nhc, AidKind::Zupt] {
        let (mut n, mut sum, mut inside) = (0u64, 0.0, 0u64);
        for (_, o) in runs {
            for &(_, k, nis, dof) in &o.aid_nis {
                if k == kind {
                    n += 1;
                    sum += nis / dof as f64;
                    inside += (nis <= crate::stats::chi2_quantile(dof as f64, 0.95)) as u64;
                }
            }
        }
        if n > 0 {
            out.push(AidStats {
                kind: serde_json::to_value(kind)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default(),
                updates: n,
                nis_mean_per_dof: sum / n as f64,
                nis_within_95: inside as f64 / n as f64,
            });
        }
    }
    out
}

/// A length for the table: millimetres below 10 cm (0.6 mm would print as 0.001 m).
fn len_m(x: f64) -> String {
    if x.abs() < 0.1 {
        format!("{:.1} mm", x * 1e3)
    } else {
        format!("{x:.3} m")
    }
}

/// A readable table of a report.
pub fn table(r: &Report) -> String {
    let mut s = format!(
        "{} — aiding {} — {} run(s), {:.1} s\n",
        r.source, r.aiding, r.runs, r.wall_s
    );
    s += "                  lateral RMS  lateral max  along RMS  down RMS  yaw RMS\n";
    for (name, e) in [("GNSS outage", &r.outage), ("whole run", &r.overall)] {
        s += &format!(
            "{name:<17} {:>11}  {:>11}  {:>9}  {:>8}  {:>5.3}°  ({} epochs)\n",
            len_m(e.rms_lateral_m),
            len_m(e.max_lateral_m),
            len_m(e.rms_along_m),
            len_m(e.rms_down_m),
            e.rms_yaw_deg,
            e.epochs
        );
    }
    s += &format!(
        "NEES position {:.2} (in 95% band {:.0}%), attitude {:.2} ({:.0}%) — 3 is consistent\n",
        r.nees_pos_mean,
        100.0 * r.nees_pos_in_95,
        r.nees_att_mean,
        100.0 * r.nees_att_in_95
    );
    if r.outage.epochs > 0 {
        s += &format!(
            "NEES in the GNSS outage: position {:.2}, attitude {:.2}\n",
            r.nees_pos_mean_outage, r.nees_att_mean_outage
        );
    }
    for a in &r.aids {
        s += &format!(
            "{}: {} updates, NIS/dof {:.2}, {:.1}% within the 95% χ² quantile\n",
            a.kind,
            a.updates,
            a.nis_mean_per_dof,
            100.0 * a.nis_within_95
        );
    }
    // (a run through the stages records states only)
    if r.lidar.scans > 0 {
        s += &format!(
            "LIDAR: {} scans, {} lines, {} associated, {:.1}% of residuals within 3σ, mean NIS {:.2}\n",
            r.lidar.scans,
            r.lidar.lines_extracted,
            r.lidar.lines_associated,
            100.0 * r.lidar.residuals_within_3sigma,
            r.lidar.nis_mean
        );
    }
    for (name, sg) in [
        ("σ at GNSS off", &r.sigma.at_gnss_off),
        ("σ at outage end", &r.sigma.at_outage_end),
    ] {
        if let Some(x) = sg {
            s += &format!(
                "{name:<16} t {:>6.1} s: N {}  E {}  D {}  yaw {:.3}°\n",
                x.t_s,
                len_m(x.n_m),
                len_m(x.e_m),
                len_m(x.d_m),
                x.yaw_deg
            );
        }
    }
    s
}
