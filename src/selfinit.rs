//! The navigator a log's header describes, and offline runs that align from the data alone (the
//! same [`Runner`] as `replay::run`), deterministically.

use crate::conventions::TimeNs;
use crate::fusion::init::AlignPriors;
use crate::fusion::navigator::{NavEvent, Navigator, NavigatorConfig};
use crate::fusion::odometry::nhc_period_ns;
use crate::log::{Header, Record};
use crate::replay::{Aiding, RunOutput, Runner};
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

/// The navigator a header describes (its filter, scanners, map, bias priors and search prior),
/// starting from the header's initial state when it has one, else aligning from the data; a
/// snapshot every `row_every_ns`, the NHC when `aiding` has it. Offline runs and the fusion
/// stage build theirs here.
pub fn navigator(
    h: &Header,
    cfg: &NavigatorConfig,
    aiding: Aiding,
    row_every_ns: TimeNs,
) -> Navigator {
    let pri = AlignPriors {
        accel_bias_sigma: h.init_sigma[9],
        gyro_bias_sigma: h.init_sigma[12],
        gyro_noise: h.filter.imu_noise.gyro_noise,
        gnss_lever_arm: h.filter.gnss_lever_arm,
        gravity: h.filter.gravity,
    };
    let mut nav = Navigator::new(
        cfg.clone(),
        h.filter.clone(),
        crate::replay::lidar_uses(h),
        h.map.clone(),
        pri,
        h.init_prior,
    );
    nav.snapshot_every_ns = row_every_ns.max(0);
    if aiding.nhc {
        nav.nhc_every_ns = nhc_period_ns(&h.filter.odometry);
    }
    if let Some(x0) = h.init_state {
        nav.start_from(x0, crate::replay::initial_p(h));
    }
    nav
}

/// Run the self-initializing filter over `records` (an initial state in the header is
/// ignored), keeping a row every `row_every_ns`: [`crate::replay::Runner`] with `cfg`.
pub fn run_self(
    h: &Header,
    records: &[Record],
    aiding: Aiding,
    row_every_ns: TimeNs,
    cfg: &NavigatorConfig,
    kidnap: Option<Kidnap>,
) -> Result<SelfRun, crate::replay::RunError> {
    let mut runner = Runner::with_config(h, aiding, row_every_ns, cfg, true, kidnap)?;
    for r in records {
        runner.push(r);
    }
    let mut out = runner.finish();
    let events = std::mem::take(&mut out.events);
    Ok(SelfRun { out, events })
}
