//! The CARMEN logs as surveys: their corrected (SLAM) laser poses are the reference, and a map
//! built from the first half of a log is checked on the second half's scans of the same places
//! (see [`crate::map::check`]). Planar data without an IMU: this tests the mapping, not the INS.
//!
//! CARMEN's world is planar REP-103 (x, y, z up; θ counter-clockwise) and its laser an FLU
//! sensor at the pose: both reach NED/FRD through [`crate::conventions::ros`], the one place
//! those conventions are converted.

use crate::conventions::{ros, Quat, Vec3};
use crate::fusion::plane_line::Extrinsics;
use crate::lidar::carmen::CarmenScan;
use crate::lidar::{ConfigError, ExtractedLine, Extractor, ExtractorConfig};
use crate::map::build::{BuildParams, BuildSummary, MapBuilder, ReferencePose, SurveyScan};
use crate::map::check::{CheckParams, CheckReport, MapChecker};
use crate::map::Plane;
use serde::Serialize;

/// The 1σ stated for the corrected poses (a SLAM result carries none).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoseSigma {
    pub position_m: f64,
    pub yaw_rad: f64,
}

/// A corrected laser pose `[x, y, θ]` as the pose of I (= the laser) in G, and the laser's
/// mounting (at I, FLU axes).
pub fn reference_of(pose: [f64; 3], sigma: &PoseSigma) -> (ReferencePose, Extrinsics) {
    let q_enu_flu = Quat::from_axis_angle(&Vec3::z_axis(), pose[2]);
    let reference = ReferencePose {
        p_g_i: ros::ned_from_enu(&Vec3::new(pose[0], pose[1], 0.0)),
        q_g_i: ros::q_ned_frd(&q_enu_flu),
        sigma_p_m: Vec3::new(sigma.position_m, sigma.position_m, 0.0),
        sigma_theta_rad: Vec3::new(0.0, 0.0, sigma.yaw_rad),
    };
    let mounting = Extrinsics {
        q_i_l: ros::q_frd_sensor(&Quat::identity()),
        p_i_l: Vec3::zeros(),
    };
    (reference, mounting)
}

/// A map built from the first half of a log and checked on the second half, at the pose 1σ
/// calibrated on the first half alone.
#[derive(Debug, Clone, Serialize)]
pub struct Holdout {
    pub built_from_scans: usize,
    /// The pose 1σ whose quarter-on-quarter check came closest to the χ₂ median (1.18).
    pub calibrated_sigma: PoseSigma,
    pub build: BuildSummary,
    pub check: CheckReport,
    #[serde(skip)]
    pub planes: Vec<Plane>,
}

/// Pose 1σ tried by the calibration: position (m) × yaw (deg).
pub const SIGMA_GRID_M: [f64; 5] = [0.005, 0.01, 0.02, 0.04, 0.08];
pub const SIGMA_GRID_DEG: [f64; 6] = [0.05, 0.1, 0.2, 0.4, 0.8, 1.6];

/// How far a trial's held-out median may sit from the χ₂ median (as a fraction of it) and
/// still count as honest.
pub const HONEST_MEDIAN_TOLERANCE: f64 = 0.1;

/// Extract every scan in order (the learned noise carries on); calibrate the pose 1σ by
/// building on the first quarter and checking on the second ([`calibrate`]); build from the
/// first half with it and check on the second half, which the calibration never saw.
pub fn holdout(
    scans: &[CarmenScan],
    extractor: &ExtractorConfig,
    build: BuildParams,
    check: CheckParams,
) -> Result<Holdout, ConfigError> {
    let lines = extract_all(scans, extractor)?;
    let (quarter, half) = (scans.len() / 4, scans.len() / 2);
    let trials: Vec<(PoseSigma, CheckReport)> = grid()
        .map(|sigma| {
            let (_, _, r) = build_and_check(
                scans,
                &lines,
                0..quarter,
                quarter..half,
                &sigma,
                build,
                check,
            );
            (sigma, r)
        })
        .collect();
    let calibrated_sigma = calibrate(&trials);
    let (planes, summary, report) = build_and_check(
        scans,
        &lines,
        0..half,
        half..scans.len(),
        &calibrated_sigma,
        build,
        check,
    );
    Ok(Holdout {
        built_from_scans: half,
        calibrated_sigma,
        build: summary,
        check: report,
        planes,
    })
}

/// The pose 1σ of the trial whose map explains the most held-out lines among those whose
/// median normalized residual is honest (within [`HONEST_MEDIAN_TOLERANCE`] of χ₂'s); the
/// closest median when none is. Closest alone is biased small: a σ too small for the surfaces'
/// own scatter rejects them as inconsistent, and the median only sees the planes kept
/// (freiburg-079: 5 mm / 0.8° kept 24 planes at median 1.15, 2 cm / 0.8° 44 planes at 1.07).
pub fn calibrate(trials: &[(PoseSigma, CheckReport)]) -> PoseSigma {
    let miss = |r: &CheckReport| (r.median_normalized - CHI2_MEDIAN).abs();
    let honest = |r: &CheckReport| miss(r) <= HONEST_MEDIAN_TOLERANCE * CHI2_MEDIAN;
    let most_paired = trials
        .iter()
        .filter(|(_, r)| honest(r))
        .max_by(|(_, a), (_, b)| a.paired.cmp(&b.paired).then(miss(b).total_cmp(&miss(a))));
    let closest = || {
        trials
            .iter()
            .min_by(|(_, a), (_, b)| miss(a).total_cmp(&miss(b)))
    };
    most_paired
        .or_else(closest)
        .map(|(sigma, _)| *sigma)
        .expect("a non-empty grid")
}

/// The median of a χ with 2 dof: `√(2 ln 2)`.
const CHI2_MEDIAN: f64 = 1.177_410_022_515_474_7;

fn grid() -> impl Iterator<Item = PoseSigma> {
    SIGMA_GRID_M.into_iter().flat_map(|position_m| {
        SIGMA_GRID_DEG.into_iter().map(move |deg| PoseSigma {
            position_m,
            yaw_rad: deg.to_radians(),
        })
    })
}

fn extract_all(
    scans: &[CarmenScan],
    cfg: &ExtractorConfig,
) -> Result<Vec<Vec<ExtractedLine>>, ConfigError> {
    let mut ex = Extractor::new(cfg.clone())?;
    Ok(scans
        .iter()
        .map(|s| {
            let mut out = Vec::new();
            ex.extract(&s.scan, &mut out);
            out
        })
        .collect())
}

/// Build from the scans of `from`, check on those of `on`.
fn build_and_check(
    scans: &[CarmenScan],
    lines: &[Vec<ExtractedLine>],
    from: std::ops::Range<usize>,
    on: std::ops::Range<usize>,
    sigma: &PoseSigma,
    build: BuildParams,
    check: CheckParams,
) -> (Vec<Plane>, BuildSummary, CheckReport) {
    let mut builder = MapBuilder::new(build);
    for k in from {
        builder.add_scan(&survey_scan(&scans[k], &lines[k], sigma));
    }
    let (planes, summary) = builder.planes();
    let mut checker = MapChecker::new(&planes, check);
    for k in on {
        checker.add_scan(&survey_scan(&scans[k], &lines[k], sigma));
    }
    (planes, summary, checker.report())
}

fn survey_scan<'a>(
    s: &CarmenScan,
    lines: &'a [ExtractedLine],
    sigma: &PoseSigma,
) -> SurveyScan<'a> {
    let (pose, extrinsics) = reference_of(s.pose, sigma);
    SurveyScan {
        pass: 0,
        pose,
        extrinsics,
        range_max_m: s.scan.range_max,
        lines,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::plane_line::predict;

    fn trial(position_m: f64, paired: usize, median_normalized: f64) -> (PoseSigma, CheckReport) {
        let sigma = PoseSigma {
            position_m,
            yaw_rad: 0.01,
        };
        let report = CheckReport {
            paired,
            median_normalized,
            ..Default::default()
        };
        (sigma, report)
    }

    /// Among honest medians the map that explains most held-out lines wins, not the median
    /// closest to χ₂'s (which a σ that discards surfaces can reach); with none honest, the
    /// closest.
    #[test]
    fn calibration_prefers_the_honest_map_that_explains_most() {
        let trials = [
            trial(0.005, 750, 1.15),
            trial(0.02, 1600, 1.07),
            trial(0.08, 1700, 0.60),
        ];
        assert_eq!(calibrate(&trials).position_m, 0.02);
        let none_honest = [trial(0.005, 10, 3.0), trial(0.02, 900, 0.5)];
        assert_eq!(calibrate(&none_honest).position_m, 0.02);
        let none_honest = [trial(0.005, 10, 1.6), trial(0.02, 900, 0.5)];
        assert_eq!(calibrate(&none_honest).position_m, 0.005);
    }

    /// A frame check that fails on a flipped sign: the robot at (2, 1) facing +y (θ = 90°)
    /// sees the wall x = 5 on its right, at 3 m, perpendicular direction φ = −90° in the
    /// laser's counter-clockwise angles.
    #[test]
    fn a_wall_on_the_right_is_at_minus_ninety_degrees() {
        let s = PoseSigma {
            position_m: 0.0,
            yaw_rad: 0.0,
        };
        let (p, ext) = reference_of([2.0, 1.0, std::f64::consts::FRAC_PI_2], &s);
        // the wall x = 5 (ENU) is the plane E = 5 in NED: normal (0, 1, 0), d = 5
        let pred = predict(&Vec3::new(0.0, 1.0, 0.0), 5.0, &p.p_g_i, &p.q_g_i, &ext).unwrap();
        assert!((pred.rho - 3.0).abs() < 1e-12, "{pred:?}");
        assert!(
            (pred.phi + std::f64::consts::FRAC_PI_2).abs() < 1e-12,
            "{pred:?}"
        );
    }
}
