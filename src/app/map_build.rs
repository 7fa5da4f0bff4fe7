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

/// What `map-report` wrote.
#[derive(Debug, Clone, Serialize)]
pub struct MapReportSummary {
    pub report: crate::map::report::MapReport,
    pub files: Vec<PathBuf>,
}

/// `map-report`: the map's quality (`map::report`) as `report.json` and a plan coloured by σ
/// (`map.svg`) in `out`; coverage along `route` (a trajectory CSV) and errors against `truth`
/// when given. The truth must be in the map's frame (the same datum, or both local).
pub fn map_report(
    map: &Path,
    truth: Option<&Path>,
    route: Option<&Path>,
    out: &Path,
) -> Result<MapReportSummary> {
    use crate::map::report::{report, svg, ReportParams};
    use crate::map::store::ensure_same_datum;
    let f = read_map_file(map).with_context(|| map.display().to_string())?;
    let t =
        (truth.map(|p| read_map_file(p).with_context(|| p.display().to_string()))).transpose()?;
    if let (Some(t), Some(p)) = (&t, truth) {
        ensure_same_datum(f.datum.as_ref(), t.datum.as_ref())
            .with_context(|| format!("{} against {}", map.display(), p.display()))?;
    }
    let route: Vec<crate::conventions::Vec3> = match route {
        Some(p) => crate::replay::read_csv(p)
            .with_context(|| p.display().to_string())?
            .iter()
            .map(|r| r.p_g_i)
            .collect(),
        None => Vec::new(),
    };
    let truth_planes = t.as_ref().map(|t| t.planes.as_slice());
    let (r, views) = report(&f.planes, &route, truth_planes, &ReportParams::default());
    std::fs::create_dir_all(out).with_context(|| out.display().to_string())?;
    let files = [out.join("report.json"), out.join("map.svg")];
    let json = serde_json::to_string_pretty(&r)?;
    std::fs::write(&files[0], json).with_context(|| files[0].display().to_string())?;
    std::fs::write(&files[1], svg(&f.planes, truth_planes, &views))
        .with_context(|| files[1].display().to_string())?;
    Ok(MapReportSummary {
        report: r,
        files: files.to_vec(),
    })
}
