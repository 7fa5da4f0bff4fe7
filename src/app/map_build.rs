//! `map-build`: survey logs with their reference trajectories → a map file of planes with
//! their 1σ (`map::build`), optionally refining an existing map (its plane ids kept);
//! `map-check`: a map against drives it was not built from (`map::check`).

use crate::map::build::{BuildParams, BuildSummary, MapBuilder};
use crate::map::check::{CheckParams, CheckReport, MapChecker};
use crate::map::store::{read_map_file, MapStore};
use crate::survey::{add_pass, for_each_scan, PassCounts, PoseTrack};
use anyhow::{Context as _, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One survey pass: a log with scans, and the reference trajectory CSV of the same drive.
#[derive(Debug, Clone)]
pub struct SurveyPass {
    pub log: PathBuf,
    pub poses: PathBuf,
}

#[derive(Debug, Clone, Serialize)]
pub struct MapBuildSummary {
    pub out: PathBuf,
    pub passes: Vec<PassCounts>,
    pub build: BuildSummary,
}

/// Build (or with `refine`, refine) a map from `passes` and write it to `out`. A refined map
/// keeps its datum; a new one is local unless the survey's reference was anchored elsewhere.
pub fn map_build(
    passes: &[SurveyPass],
    refine: Option<&Path>,
    out: &Path,
    params: BuildParams,
) -> Result<MapBuildSummary> {
    anyhow::ensure!(
        !passes.is_empty(),
        "map-build needs at least one --log with its --poses"
    );
    let (mut builder, datum) = match refine {
        Some(p) => {
            let f = read_map_file(p).with_context(|| p.display().to_string())?;
            (MapBuilder::from_planes(params, &f.planes), f.datum)
        }
        None => (MapBuilder::new(params), None),
    };
    let mut counts = Vec::new();
    for (k, pass) in passes.iter().enumerate() {
        counts.push(read_pass(pass, |h, recs, track| {
            add_pass(&mut builder, k as u32, h, recs, track)
        })?);
    }
    let (planes, build) = builder.planes();
    MapStore::create_anchored(out, planes, datum).with_context(|| out.display().to_string())?;
    Ok(MapBuildSummary {
        out: out.into(),
        passes: counts,
        build,
    })
}

/// A log and its poses, read and handed to `use_pass`; an error if no scan had a pose.
fn read_pass(
    pass: &SurveyPass,
    use_pass: impl FnOnce(
        &crate::log::Header,
        &[crate::log::Record],
        &PoseTrack,
    ) -> Result<PassCounts, crate::survey::SurveyError>,
) -> Result<PassCounts> {
    let (h, recs) = super::tools::load_log(&pass.log)?;
    let rows =
        crate::replay::read_csv(&pass.poses).with_context(|| pass.poses.display().to_string())?;
    let track = PoseTrack::new(rows).with_context(|| pass.poses.display().to_string())?;
    let c = use_pass(&h, &recs, &track).with_context(|| pass.log.display().to_string())?;
    anyhow::ensure!(
        c.scans_used > 0,
        "{}: no scan lies inside the reference trajectory {} (same clock?)",
        pass.log.display(),
        pass.poses.display()
    );
    Ok(c)
}

#[derive(Debug, Clone, Serialize)]
pub struct MapCheckSummary {
    pub passes: Vec<PassCounts>,
    pub check: CheckReport,
}

/// Check the map file `map` against drives it was not built from: each held-out line's
/// residual in units of its predicted σ (a right map and honest σ: median 1.18).
pub fn map_check(map: &Path, passes: &[SurveyPass]) -> Result<MapCheckSummary> {
    anyhow::ensure!(
        !passes.is_empty(),
        "map-check needs at least one --log with its --poses"
    );
    let f = read_map_file(map).with_context(|| map.display().to_string())?;
    let mut checker = MapChecker::new(&f.planes, CheckParams::default());
    let mut counts = Vec::new();
    for (k, pass) in passes.iter().enumerate() {
        counts.push(read_pass(pass, |h, recs, track| {
            for_each_scan(k as u32, h, recs, track, |s| checker.add_scan(s))
        })?);
    }
    Ok(MapCheckSummary {
        passes: counts,
        check: checker.report(),
    })
}
