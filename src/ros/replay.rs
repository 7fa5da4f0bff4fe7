//! The filter run straight from a bag: the import's record stream fed to
//! [`crate::replay::Runner`], the same engine calls `lidar-ins replay LOG` makes.

use crate::conventions::TimeNs;
use crate::log::Header;
use crate::replay::{Aiding, RunOutput, Runner};
use crate::ros::foxglove::{Counts, Recording, RecordingError};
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

#[derive(Debug, thiserror::Error)]
pub enum RecordedReplayError {
    #[error(transparent)]
    Import(#[from] ImportError),
    #[error(transparent)]
    Recording(#[from] RecordingError),
}

/// [`replay_with`] that also writes the Foxglove MCAP recording (`--mcap`): scans and LIDAR
/// steps as they happen (no step is kept in memory), the estimates at the end.
pub fn replay_recorded(
    bag: &Path,
    cfg: RosConfig,
    opts: ReplayOpts,
    mcap: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<(BagReplay, Counts), RecordedReplayError> {
    let (im, header) = Importer::open(bag, cfg)?;
    let mut runner =
        Runner::new(&header, opts.aiding, opts.row_every_ns).map_err(ImportError::from)?;
    let mut rec: Option<Recording> = None;
    let mut failed: Option<RecordingError> = None;
    let import = im.stream(
        &mut |r| {
            runner.push(&r);
            if failed.is_none() {
                failed = record(&mut rec, mcap, &header, &r, &mut runner.res.lidar).err();
            }
            runner.res.lidar.clear();
        },
        progress,
    )?;
    if let Some(e) = failed {
        return Err(e.into());
    }
    let run = runner.finish();
    let t0 = run.rows.first().map_or(0, |r| r.t_ns);
    let mut rec = match rec {
        Some(r) => r,
        None => Recording::create(mcap, &header, t0)?,
    };
    for st in &run.lidar {
        rec.lidar_step(st)?;
    }
    for row in &run.rows {
        rec.row(row, header.datum.as_ref())?;
    }
    let counts = rec.finish()?;
    Ok((
        BagReplay {
            header,
            run,
            import,
        },
        counts,
    ))
}

/// One record into the recording (made at the first record's time): scans and new LIDAR steps.
fn record(
    rec: &mut Option<Recording>,
    path: &Path,
    h: &Header,
    r: &crate::log::Record,
    steps: &mut Vec<crate::replay::LidarStep>,
) -> Result<(), RecordingError> {
    if rec.is_none() {
        *rec = Some(Recording::create(path, h, r.t_ns())?);
    }
    let rec = rec.as_mut().expect("made above");
    if let crate::log::Record::Scan { sensor, scan } = r {
        rec.scan(*sensor, scan)?;
    }
    for st in steps.drain(..) {
        rec.lidar_step(&st)?;
    }
    Ok(())
}
