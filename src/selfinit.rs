//! Offline runs of a log without an initial state: the records through the extractors and the
//! self-initializing [`Navigator`], deterministically (the same loop as `replay::run`).

use crate::conventions::{s_to_ns, TimeNs, Vec3};
use crate::fusion::init::AlignPriors;
use crate::fusion::navigator::{NavEvent, Navigator, NavigatorConfig};
use crate::log::{Header, Record};
use crate::replay::{collect, Aiding, RunOutput};
use serde::{Deserialize, Serialize};

/// A teleport of the estimate during a run (a kidnapped vehicle, for the integrity test).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Kidnap {
    pub at_s: f64,
    pub dp_m: [f64; 3],
    pub dyaw_deg: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum SelfRunError {
    #[error(transparent)]
    Extractor(#[from] crate::replay::BadExtractor),
    #[error("navigator config: {0}")]
    Config(#[from] crate::fusion::init::AlignError),
}

pub struct SelfRun {
    pub out: RunOutput,
    pub events: Vec<NavEvent>,
}

/// The navigator a header describes (its filter, scanners, map, bias priors and search prior).
pub fn navigator_for(h: &Header, cfg: &NavigatorConfig) -> Result<Navigator, SelfRunError> {
    cfg.align.validate()?;
    let lidars = crate::replay::lidar_uses(h);
    let pri = AlignPriors {
        accel_bias_sigma: h.init_sigma[9],
        gyro_bias_sigma: h.init_sigma[12],
        gyro_noise: h.filter.imu_noise.gyro_noise,
        gnss_lever_arm: h.filter.gnss_lever_arm,
        gravity: h.filter.gravity,
    };
    Ok(Navigator::new(
        cfg.clone(),
        h.filter.clone(),
        lidars,
        h.map.clone(),
        pri,
        h.init_prior,
    ))
}

/// Run the self-initializing filter over `records`, keeping a row every `row_every_ns`.
pub fn run_self(
    h: &Header,
    records: &[Record],
    aiding: Aiding,
    row_every_ns: TimeNs,
    cfg: &NavigatorConfig,
    kidnap: Option<Kidnap>,
) -> Result<SelfRun, SelfRunError> {
    let mut nav = navigator_for(h, cfg)?;
    nav.snapshot_every_ns = row_every_ns.max(0);
    let mut extractors = crate::replay::extractors_for(h)?;
    let mut kidnap_at = kidnap.map(|k| (s_to_ns(k.at_s), k));
    let mut res = RunOutput::default();
    let (mut outs, mut lines) = (Vec::new(), Vec::new());
    for r in records {
        match r {
            Record::Imu(s) => {
                nav.push_imu(*s, &mut outs);
                if let Some((t, k)) = kidnap_at.filter(|(t, _)| s.t_ns >= *t) {
                    let _ = t;
                    nav.kidnap(Vec3::from(k.dp_m), k.dyaw_deg.to_radians());
                    kidnap_at = None;
                }
            }
            Record::Gnss(g) if aiding != Aiding::None => nav.push_gnss(*g),
            Record::Scan { sensor, scan } if aiding == Aiding::GnssLidar => {
                let Some(ex) = extractors.get_mut(*sensor as usize) else {
                    continue;
                };
                let oc = ex.extract(scan, &mut lines);
                res.scans += 1;
                res.invalid_returns.add(&oc.invalid);
                nav.push_lines(*sensor, scan.t_ns, lines.clone());
            }
            _ => {}
        }
        collect(&mut outs, &mut res);
    }
    nav.flush(&mut outs);
    collect(&mut outs, &mut res);
    if let Some(e) = nav.engine() {
        res.counts = e.counts.clone();
    }
    Ok(SelfRun {
        out: res,
        events: nav.events,
    })
}
