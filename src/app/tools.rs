//! The offline tools: `sim`, `replay`, `report`, `map-export`, `extract`.

use crate::conventions::s_to_ns;
use crate::eval::{score, simulate_and_run};
use crate::log::{read_log, write_log, Header, Record};
use crate::replay::{self, Aiding};
use crate::sim::scenario::Scenario;
use anyhow::{Context as _, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};

fn scenario(name: &str) -> Result<Scenario> {
    Scenario::load(name).map_err(anyhow::Error::msg)
}

#[derive(Debug, Clone, Serialize)]
pub struct Written {
    pub path: PathBuf,
    pub items: usize,
    pub what: &'static str,
}

impl std::fmt::Display for Written {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "wrote {} {} to {}",
            self.items,
            self.what,
            self.path.display()
        )
    }
}

/// `sim`: a scenario's data log (IMU, scans, GNSS, truth, map, sensor configuration).
pub fn sim(name: &str, seed: Option<u64>, out: &Path) -> Result<Written> {
    let sc = scenario(name)?;
    let seed = seed.unwrap_or(sc.seed);
    let (h, recs) =
        crate::sim::sensors::simulate(&sc, seed, crate::sim::sensors::ScanPolicy::All, 10.0)
            .map_err(|e| anyhow::anyhow!("scenario '{name}', seed {seed}: {e}"))?;
    write_log(out, &h, &recs).with_context(|| out.display().to_string())?;
    Ok(Written {
        path: out.into(),
        items: recs.len() + 1,
        what: "records",
    })
}

/// What `replay` did.
#[derive(Debug, Clone, Serialize)]
pub struct ReplaySummary {
    pub written: Written,
    pub counts: crate::fusion::engine::EngineCounts,
    /// `--mcap`: the Foxglove recording's messages by topic.
    pub recording: Option<crate::ros::foxglove::Counts>,
    /// Lidars whose configured σ_R the fits disagree with (name, what the check says).
    pub noise_mismatches: Vec<(String, crate::lidar::noise_check::NoiseCheckReport)>,
}

impl std::fmt::Display for ReplaySummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let c = &self.counts;
        write!(
            f,
            "{} ({} GNSS, {} LIDAR updates; {} late, {} refused IMU)",
            self.written,
            c.gnss_applied,
            c.lidar_applied,
            c.late_dropped,
            c.imu_rejected + c.imu_not_increasing
        )?;
        if let Some(r) = &self.recording {
            write!(f, "; MCAP {} messages", r.values().sum::<u64>())?;
        }
        for (name, r) in &self.noise_mismatches {
            write!(f, "\nwarning: lidar '{name}': {r}")?;
        }
        Ok(())
    }
}

/// A log's header and records; lines skipped as bad are reported (a count and the first few
/// with their line numbers) so a user sees what the log lost.
pub fn load_log(path: &Path) -> Result<(Header, Vec<Record>)> {
    let log = read_log(path).with_context(|| path.display().to_string())?;
    if log.skipped_total > 0 {
        let first: Vec<String> = log
            .skipped
            .iter()
            .take(5)
            .map(|s| format!("line {}: {}", s.line, s.why))
            .collect();
        tracing::warn!(
            "{}: {} record line(s) skipped; {}",
            path.display(),
            log.skipped_total,
            first.join("; ")
        );
    }
    Ok((log.header, log.records))
}

/// `replay`: the filter over a log, the trajectory with its 1σ as CSV, a row every `every_s`.
/// With `mcap`, also the Foxglove recording.
pub fn replay(
    log: &Path,
    out: &Path,
    mcap: Option<&Path>,
    aiding: Aiding,
    every_s: f64,
) -> Result<ReplaySummary> {
    let (h, recs) = load_log(log)?;
    let res = replay::run(&h, &recs, aiding, s_to_ns(every_s).max(1))
        .map_err(|e| anyhow::anyhow!("{}: {e}", log.display()))?;
    replay::write_csv_geo(out, &res.rows, h.datum.as_ref())
        .with_context(|| out.display().to_string())?;
    let recording = mcap
        .map(|m| crate::ros::foxglove::write(m, &h, &recs, &res))
        .transpose()?;
    Ok(ReplaySummary {
        recording,
        written: Written {
            path: out.into(),
            items: res.rows.len(),
            what: "rows",
        },
        noise_mismatches: noise_mismatches(&h, &res),
        counts: res.counts,
    })
}

/// The lidars whose configured σ_R the fits disagree with.
fn noise_mismatches(
    h: &Header,
    res: &replay::RunOutput,
) -> Vec<(String, crate::lidar::noise_check::NoiseCheckReport)> {
    h.lidars
        .iter()
        .zip(&res.noise_checks)
        .filter_map(|(l, c)| c.clone().map(|c| (l.name.clone(), c)))
        .filter(|(_, c)| c.verdict.is_mismatch())
        .collect()
}

/// `report`: simulate, run and draw Fig. 4, Fig. 5 and the errors as SVG files in `out`.
pub fn report(name: &str, seed: Option<u64>, aiding: Aiding, out: &Path) -> Result<Vec<PathBuf>> {
    let sc = scenario(name)?;
    let (h, recs, run) = simulate_and_run(&sc, seed.unwrap_or(sc.seed), aiding)
        .map_err(|e| anyhow::anyhow!("scenario '{name}': {e}"))?;
    let scored = score(&h, &recs, &run);
    crate::report::write_all(out, &run, &scored).with_context(|| out.display().to_string())
}

/// `map-export`: a scenario's map (the planes a vehicle is given, with their 1σ).
pub fn map_export(name: &str, out: &Path) -> Result<Written> {
    let sc = scenario(name)?;
    let tr = sc.trajectory().map_err(anyhow::Error::msg)?;
    let map = sc.noisy_map(&sc.world(&tr), sc.seed);
    let s =
        crate::map::store::MapStore::create(out, map).with_context(|| out.display().to_string())?;
    Ok(Written {
        path: out.into(),
        items: s.len(),
        what: "planes",
    })
}

/// One scan's extraction, as `extract` prints it.
#[derive(Debug, Clone, Serialize)]
pub struct ScanLines<'a> {
    pub t_ns: crate::conventions::TimeNs,
    pub sensor: String,
    pub outcome: crate::lidar::ScanOutcome,
    pub lines: &'a [crate::lidar::ExtractedLine],
}

impl std::fmt::Display for ScanLines<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let o = &self.outcome;
        write!(
            f,
            "{} {} lines {} valid {} invalid {}",
            self.t_ns,
            self.sensor,
            o.lines,
            o.valid,
            o.invalid.total()
        )
    }
}

/// What `extract` went through.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ExtractSummary {
    pub scans: usize,
    /// Scans of a sensor index the header does not configure (reported, not extracted).
    pub unknown_sensor: usize,
}

/// `extract`: the extractor alone over a log's scans; `each` gets every scan's lines.
pub fn extract(log: &Path, mut each: impl FnMut(&ScanLines)) -> Result<ExtractSummary> {
    let (h, recs) = load_log(log)?;
    let mut ex = h
        .lidars
        .iter()
        .map(|l| crate::lidar::Extractor::new(l.extractor.clone()))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| anyhow::anyhow!("{}: extractor configuration: {e}", log.display()))?;
    let mut lines = Vec::new();
    let mut n = ExtractSummary::default();
    for r in &recs {
        let Record::Scan { sensor, scan } = r else {
            continue;
        };
        let Some(e) = ex.get_mut(*sensor as usize) else {
            if n.unknown_sensor == 0 {
                tracing::warn!(
                    "{}: scans of sensor {sensor}, which the header does not configure, are skipped",
                    log.display()
                );
            }
            n.unknown_sensor += 1;
            continue;
        };
        let outcome = e.extract(scan, &mut lines);
        each(&ScanLines {
            t_ns: scan.t_ns,
            sensor: scan.sensor.clone(),
            outcome,
            lines: &lines,
        });
        n.scans += 1;
    }
    Ok(n)
}

/// A progress bar on stderr for a bag's messages; hidden when stderr is not a terminal.
fn bag_progress() -> (
    indicatif::ProgressBar,
    impl FnMut(crate::ros::import::Progress),
) {
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} messages ({eta} left)")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let b = bar.clone();
    let update = move |p: crate::ros::import::Progress| {
        if p.total > 0 {
            b.set_length(p.total);
        }
        b.set_position(p.messages);
    };
    (bar, update)
}

/// `import`: a ROS 2 bag (rosbag2 folder, MCAP or sqlite3) to the project's log.
pub fn import_bag(
    bag: &Path,
    config: &Path,
    out: &Path,
) -> Result<crate::ros::import::ImportSummary> {
    let (bar, mut update) = bag_progress();
    let s = crate::ros::import::import(bag, config, out, &mut update)
        .with_context(|| format!("import {} with {}", bag.display(), config.display()))?;
    bar.finish_and_clear();
    Ok(s)
}

/// `replay BAG --ros CONFIG`: the filter over a ROS 2 bag, streamed, the trajectory as CSV.
pub fn replay_bag(
    bag: &Path,
    config: &Path,
    out: &Path,
    mcap: Option<&Path>,
    aiding: Aiding,
    every_s: f64,
) -> Result<ReplaySummary> {
    let (bar, mut update) = bag_progress();
    let opts = crate::ros::replay::ReplayOpts {
        aiding,
        row_every_ns: s_to_ns(every_s).max(1),
        keep_lidar_steps: false,
    };
    let what = || format!("replay {} with {}", bag.display(), config.display());
    let (r, recording) = match mcap {
        None => (
            crate::ros::replay::replay(bag, config, opts, &mut update).with_context(what)?,
            None,
        ),
        Some(m) => {
            let cfg = crate::ros::RosConfig::load(config).with_context(what)?;
            let (r, c) = crate::ros::replay::replay_recorded(bag, cfg, opts, m, &mut update)
                .with_context(what)?;
            (r, Some(c))
        }
    };
    bar.finish_and_clear();
    replay::write_csv_geo(out, &r.run.rows, r.header.datum.as_ref())
        .with_context(|| out.display().to_string())?;
    Ok(ReplaySummary {
        recording,
        written: Written {
            path: out.into(),
            items: r.run.rows.len(),
            what: "rows",
        },
        noise_mismatches: noise_mismatches(&r.header, &r.run),
        counts: r.run.counts,
    })
}

/// `map-import`: building footprints (GeoJSON) as a map anchored at `datum` ("LAT,LON,H").
pub fn map_import(
    geojson: &Path,
    datum: &str,
    out: &Path,
) -> Result<crate::map::footprints::ImportSummary> {
    let datum = crate::map::footprints::parse_datum(datum).context("--datum")?;
    let opts = crate::map::footprints::ImportOpts {
        geojson: geojson.into(),
        datum,
        out: out.into(),
        params: Default::default(),
    };
    crate::map::footprints::import(&opts).with_context(|| geojson.display().to_string())
}

/// `replay`: a lidar-ins log, or with a topic mapping a ROS 2 bag.
pub fn replay_any(
    input: &Path,
    ros: Option<&Path>,
    out: &Path,
    mcap: Option<&Path>,
    aiding: Aiding,
    every_s: f64,
) -> Result<ReplaySummary> {
    match ros {
        Some(cfg) => replay_bag(input, cfg, out, mcap, aiding, every_s),
        None => replay(input, out, mcap, aiding, every_s),
    }
}
