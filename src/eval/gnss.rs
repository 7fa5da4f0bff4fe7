//! GNSS acceptance against truth: how many fixes the filter took, and how many of those were
//! off by more than 5 σ of what the receiver reported (issue 10 §4).

use super::{error_stats, ErrorStats, Scored};
use crate::conventions::TimeNs;
use crate::log::{Header, Record};
use crate::replay::RunOutput;
use serde::Serialize;
use std::collections::{HashMap, HashSet};

#[derive(Debug, Clone, Default, Serialize)]
pub struct GnssAcceptance {
    pub fixes: usize,
    pub accepted: usize,
    /// Fixes whose true horizontal error exceeds 5 σ_h reported: in the log, and accepted.
    pub over_5sigma: usize,
    pub accepted_over_5sigma: usize,
    /// Largest true horizontal error of an accepted fix, in reported σ_h.
    pub accepted_max_sigmas: f64,
    /// Errors outside GNSS outages.
    pub outside_outages: ErrorStats,
}

/// Score the GNSS fixes of a log against its truth records (antenna lever arm applied).
pub fn gnss_acceptance(
    h: &Header,
    records: &[Record],
    out: &RunOutput,
    scored: &[Scored],
) -> GnssAcceptance {
    let truth: HashMap<TimeNs, _> = records
        .iter()
        .filter_map(|r| match r {
            Record::Truth(t) => Some((t.t_ns, *t)),
            _ => None,
        })
        .collect();
    let taken: HashSet<TimeNs> = out.gnss_nis.iter().map(|g| g.0).collect();
    let mut a = GnssAcceptance::default();
    for r in records {
        let Record::Gnss(f) = r else { continue };
        let Some(t) = truth.get(&f.t_ns) else {
            continue;
        };
        a.fixes += 1;
        let ant = t.p_g_i + t.q_g_i * h.filter.gnss_lever_arm;
        let e = f.p_g_ant - ant;
        let sig = (e.x * e.x + e.y * e.y).sqrt() / f.sigma_h;
        let over = sig > 5.0;
        a.over_5sigma += over as usize;
        if taken.contains(&f.t_ns) {
            a.accepted += 1;
            a.accepted_over_5sigma += over as usize;
            a.accepted_max_sigmas = a.accepted_max_sigmas.max(sig);
        }
    }
    a.outside_outages = error_stats(scored.iter().filter(|s| !s.in_outage));
    a
}
