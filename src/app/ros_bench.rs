//! `lidar-ins bench ros --bag BAG --ros CONFIG --json`: a bag replayed from disk, against reading
//! the same bag without filtering, in one run; peak memory of the process.

use crate::replay::Aiding;
use crate::ros::bag::Bag;
use crate::ros::import::{ImportError, Progress};
use crate::ros::replay::{replay_with, ReplayOpts};
use crate::ros::topics::RosConfig;
use serde::Serialize;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, Clone, Serialize)]
pub struct RosBench {
    pub bag: PathBuf,
    pub bag_bytes: u64,
    pub messages: u64,
    /// Stamp span of the records (s).
    pub duration_s: f64,
    /// Reading every message, no decoding or filtering (s).
    pub read_only_s: f64,
    /// Reading and converting every message to records, no filter (s).
    pub import_only_s: f64,
    /// Import and filter (gnss+lidar), streamed (s).
    pub replay_s: f64,
    pub replay_x_real_time: f64,
    /// CPU time of the replay (user + system, s; Linux): the figure a loaded machine does not skew.
    pub replay_cpu_s: Option<f64>,
    pub replay_x_real_time_cpu: Option<f64>,
    pub read_only_x_real_time: f64,
    /// `replay_s / read_only_s`.
    pub replay_over_read: f64,
    pub rows: usize,
    /// Peak resident set of this process (`VmHWM`, MB), Linux only.
    pub peak_rss_mb: Option<f64>,
}

fn bag_bytes(bag: &Bag) -> u64 {
    bag.files
        .iter()
        .filter_map(|f| std::fs::metadata(f).ok())
        .map(|m| m.len())
        .sum()
}

/// CPU time of this process so far (user + system, s), from `/proc/self/stat` (Linux).
pub fn cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    // fields after the parenthesised command name; utime and stime are the 14th and 15th
    let rest = s.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// Peak RSS from `/proc/self/status` (MB).
pub fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

pub fn bench(
    bag_dir: &Path,
    config: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<RosBench, ImportError> {
    let cfg = RosConfig::load(config)?;
    let bag = Bag::open(bag_dir)?;
    let t0 = Instant::now();
    let mut sum = 0u64;
    let read = bag.for_each(|_, _, data| {
        sum = sum.wrapping_add(data.len() as u64);
        ControlFlow::Continue(())
    })?;
    std::hint::black_box(sum);
    let read_only_s = t0.elapsed().as_secs_f64();
    let t_import = Instant::now();
    let (im, _) = crate::ros::import::Importer::open(bag_dir, cfg.clone())?;
    im.stream(&mut |r| drop(std::hint::black_box(r)), &mut |_| {})?;
    let import_only_s = t_import.elapsed().as_secs_f64();
    let opts = ReplayOpts {
        aiding: Aiding::GnssLidar,
        row_every_ns: crate::conventions::NS_PER_S,
        keep_lidar_steps: false,
    };
    let (t1, c1) = (Instant::now(), cpu_s());
    let r = replay_with(bag_dir, cfg, opts, progress)?;
    let replay_s = t1.elapsed().as_secs_f64();
    let replay_cpu_s = c1.zip(cpu_s()).map(|(a, b)| b - a);
    let duration_s = match (r.import.first_stamp_ns, r.import.last_stamp_ns) {
        (Some(a), Some(b)) => crate::conventions::dt_s(a, b),
        _ => 0.0,
    };
    Ok(RosBench {
        bag: bag_dir.to_path_buf(),
        bag_bytes: bag_bytes(&bag),
        messages: read.messages,
        duration_s,
        read_only_s,
        import_only_s,
        replay_s,
        replay_x_real_time: duration_s / replay_s,
        replay_cpu_s,
        replay_x_real_time_cpu: replay_cpu_s.map(|c| duration_s / c),
        read_only_x_real_time: duration_s / read_only_s,
        replay_over_read: replay_s / read_only_s,
        rows: r.run.rows.len(),
        peak_rss_mb: peak_rss_mb(),
    })
}
