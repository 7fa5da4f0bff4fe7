//! A survey drive as the map builder's input: every scan of a log, extracted with the log's own
//! extractor configuration (P_χ, Sec. V-B), at the reference pose interpolated to the scan's
//! time (position linearly, attitude by slerp, 1σ linearly), passed to [`MapBuilder`].

pub mod carmen;

use crate::conventions::{TimeNs, Vec3};
use crate::lidar::ExtractedLine;
use crate::log::{Header, Record};
use crate::map::build::{MapBuilder, ReferencePose, SurveyScan};
use crate::replay::Row;
use serde::Serialize;

/// Poses further apart than this are a gap in the reference: scans inside it are not used
/// (interpolating across it would invent a pose).
pub const MAX_POSE_GAP_NS: TimeNs = 1_000_000_000;

#[derive(Debug, thiserror::Error)]
pub enum SurveyError {
    #[error("the reference trajectory has no poses")]
    NoPoses,
    #[error("reference poses must increase in time (row {0})")]
    NotIncreasing(usize),
    #[error(transparent)]
    Extractor(#[from] crate::replay::BadExtractor),
}

/// A reference trajectory (a post-processed RTK/INS solution, a SLAM result, or a
/// `replay` output), queried at scan times.
#[derive(Debug, Clone)]
pub struct PoseTrack {
    rows: Vec<Row>,
}

impl PoseTrack {
    pub fn new(rows: Vec<Row>) -> Result<PoseTrack, SurveyError> {
        if rows.is_empty() {
            return Err(SurveyError::NoPoses);
        }
        if let Some(k) = rows.windows(2).position(|w| w[1].t_ns <= w[0].t_ns) {
            return Err(SurveyError::NotIncreasing(k + 1));
        }
        Ok(PoseTrack { rows })
    }

    /// The pose at `t_ns`, or `None` outside the track or inside a gap.
    pub fn at(&self, t_ns: TimeNs) -> Option<ReferencePose> {
        let k = self.rows.partition_point(|r| r.t_ns <= t_ns);
        if k == 0 {
            return None;
        }
        let a = &self.rows[k - 1];
        if a.t_ns == t_ns {
            return Some(pose_of(a, a, 0.0));
        }
        let b = self.rows.get(k)?;
        if b.t_ns - a.t_ns > MAX_POSE_GAP_NS {
            return None;
        }
        let u = (t_ns - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64;
        Some(pose_of(a, b, u))
    }
}

/// `a` to `b` at fraction `u`; 1σ from the diagonal of the rows' covariances.
fn pose_of(a: &Row, b: &Row, u: f64) -> ReferencePose {
    let sd = |m: &crate::conventions::Mat3| {
        Vec3::new(m[(0, 0)], m[(1, 1)], m[(2, 2)]).map(|v| v.max(0.0).sqrt())
    };
    ReferencePose {
        p_g_i: a.p_g_i.lerp(&b.p_g_i, u),
        q_g_i: a.q_g_i.slerp(&b.q_g_i, u),
        sigma_p_m: sd(&a.p_pos).lerp(&sd(&b.p_pos), u),
        sigma_theta_rad: sd(&a.p_att).lerp(&sd(&b.p_att), u),
    }
}

/// What one survey pass gave the builder.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PassCounts {
    pub scans_used: usize,
    /// Scans outside the reference trajectory or inside one of its gaps.
    pub scans_without_pose: usize,
    pub lines: usize,
}

/// Add the scans of one survey log, as pass `pass`, to `builder`.
pub fn add_pass(
    builder: &mut MapBuilder,
    pass: u32,
    header: &Header,
    records: &[Record],
    poses: &PoseTrack,
) -> Result<PassCounts, SurveyError> {
    for_each_scan(pass, header, records, poses, |s| builder.add_scan(s))
}

/// Every scan of a log that has a reference pose, extracted, as pass `pass`, to `sink` (the
/// builder, or a [`crate::map::check::MapChecker`]).
pub fn for_each_scan(
    pass: u32,
    header: &Header,
    records: &[Record],
    poses: &PoseTrack,
    mut sink: impl FnMut(&SurveyScan),
) -> Result<PassCounts, SurveyError> {
    let mut extractors = crate::replay::extractors_for(header)?;
    let mut counts = PassCounts::default();
    let mut lines: Vec<ExtractedLine> = Vec::new();
    for r in records {
        let Record::Scan { sensor, scan } = r else {
            continue;
        };
        let k = *sensor as usize;
        let (Some(ex), Some(cfg)) = (extractors.get_mut(k), header.lidars.get(k)) else {
            continue;
        };
        let Some(pose) = poses.at(scan.t_ns) else {
            counts.scans_without_pose += 1;
            continue;
        };
        ex.extract(scan, &mut lines);
        counts.scans_used += 1;
        counts.lines += lines.len();
        sink(&SurveyScan {
            pass,
            pose,
            extrinsics: cfg.extrinsics,
            range_max_m: cfg.range_max_m,
            lines: &lines,
        });
    }
    Ok(counts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::{from_yaw_pitch_roll, Mat3, Quat};

    fn row(t_ns: TimeNs, n: f64, yaw: f64, sigma: f64) -> Row {
        Row {
            t_ns,
            p_g_i: Vec3::new(n, 0.0, 0.0),
            v_g_i: Vec3::zeros(),
            q_g_i: from_yaw_pitch_roll(yaw, 0.0, 0.0),
            p_pos: Mat3::identity() * sigma * sigma,
            p_vel: Mat3::zeros(),
            p_att: Mat3::identity() * 1e-6,
        }
    }

    /// Halfway between two poses: the mean position, the mid heading, the mean 1σ; nothing
    /// before the first, after the last or across a gap.
    #[test]
    fn poses_interpolate_inside_the_track_only() {
        let s = 1_000_000_000;
        let tr = PoseTrack::new(vec![
            row(0, 0.0, 0.0, 0.02),
            row(s / 10, 1.0, 0.2, 0.04),
            row(3 * s, 5.0, 0.2, 0.04),
        ])
        .unwrap();
        let p = tr.at(s / 20).unwrap();
        assert!((p.p_g_i.x - 0.5).abs() < 1e-12);
        let mid: Quat = from_yaw_pitch_roll(0.1, 0.0, 0.0);
        assert!(p.q_g_i.angle_to(&mid) < 1e-12);
        assert!((p.sigma_p_m.x - 0.03).abs() < 1e-12);
        assert!((p.sigma_theta_rad.z - 1e-3).abs() < 1e-12);
        assert!(tr.at(-1).is_none());
        assert!(tr.at(3 * s + 1).is_none());
        assert!(tr.at(s).is_none(), "2.9 s between poses is a gap");
        assert_eq!(tr.at(3 * s).unwrap().p_g_i.x, 5.0);
        assert!(matches!(
            PoseTrack::new(vec![row(5, 0.0, 0.0, 0.1), row(5, 1.0, 0.0, 0.1)]),
            Err(SurveyError::NotIncreasing(1))
        ));
        assert!(matches!(PoseTrack::new(vec![]), Err(SurveyError::NoPoses)));
    }
}
