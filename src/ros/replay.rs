//! The filter run straight from a bag: the import's record stream fed to
//! [`crate::replay::Runner`], the same engine calls `lidar-ins replay LOG` makes.

use crate::conventions::TimeNs;
use crate::log::Header;
use crate::replay::{Aiding, RunOutput, Runner};
use crate::ros::import::{ImportError, ImportSummary, Importer, Progress};
use crate::ros::topics::RosConfig;
use std::path::Path;

/// What to keep of a bag replay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayOpts {
    pub aiding: Aiding,
    /// A trajectory row every this many ns of IMU time (0: every IMU sample).
    pub row_every_ns: TimeNs,
    /// Keep every LIDAR step (lines, residuals) in memory; off for long bags.
    pub keep_lidar_steps: bool,
}

#[derive(Debug)]
pub struct BagReplay {
    pub header: Header,
    pub run: RunOutput,
    pub import: ImportSummary,
}

/// `lidar-ins replay BAG --ros CONFIG.toml --out TRAJ.csv`.
pub fn replay(
    bag: &Path,
    config: &Path,
    opts: ReplayOpts,
    progress: &mut dyn FnMut(Progress),
) -> Result<BagReplay, ImportError> {
    let cfg = RosConfig::load(config)?;
    replay_with(bag, cfg, opts, progress)
}

/// [`replay`] with a configuration already loaded.
pub fn replay_with(
    bag: &Path,
    cfg: RosConfig,
    opts: ReplayOpts,
    progress: &mut dyn FnMut(Progress),
) -> Result<BagReplay, ImportError> {
    let (im, header) = Importer::open(bag, cfg)?;
    let mut runner = Runner::new(&header, opts.aiding, opts.row_every_ns)?;
    let import = im.stream(
        &mut |r| {
            runner.push(&r);
            if !opts.keep_lidar_steps {
                runner.res.lidar.clear();
            }
        },
        progress,
    )?;
    Ok(BagReplay {
        header,
        run: runner.finish(),
        import,
    })
}
