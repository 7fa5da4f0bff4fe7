//! The filter's parameters within their domains, checked once where a configuration enters
//! (a log header, a scenario, a ROS 2 bag's TOML). A value outside them is refused with the
//! field's path, the value and the rule, rather than a panic deep in a χ² quantile (a gate
//! probability of 1.5) or a trajectory that silently goes wrong (a gravity of −9.8, a negative
//! noise density, zero map states with map error on).

use super::filter::FilterConfig;
use super::odometry::OdometryConfig;
use crate::conventions::Vec3;

/// A parameter outside its domain, by its path in the configuration (`filter.odometry.gate_prob`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field} = {value}: {rule}")]
pub struct ParamError {
    pub field: String,
    pub value: String,
    pub rule: &'static str,
}

/// Gravity at the Earth's surface is 9.78–9.83 m/s²; outside this band it is a sign or a unit
/// error (g, not m/s²).
const GRAVITY_BAND: [f64; 2] = [9.7, 9.9];
/// Longer than any road vehicle: a lever arm beyond this is a unit error (mm, not m).
const MAX_LEVER_ARM_M: f64 = 25.0;
/// Each plane with map states adds three states to every covariance step (15 + 3N).
const MAX_MAP_PLANES: usize = 256;
/// An IMU gap this long leaves no meaningful state to bridge.
const MAX_IMU_GAP_S: f64 = 10.0;

/// Checks under one path prefix; each returns the first violation.
pub(crate) struct Rules<'a> {
    pub prefix: &'a str,
}

impl Rules<'_> {
    fn fail(&self, field: &str, value: impl std::fmt::Display, rule: &'static str) -> ParamError {
        ParamError {
            field: format!("{}{field}", self.prefix),
            value: value.to_string(),
            rule,
        }
    }

    pub fn check(
        &self,
        field: &str,
        v: f64,
        ok: bool,
        rule: &'static str,
    ) -> Result<(), ParamError> {
        if ok && v.is_finite() {
            Ok(())
        } else {
            Err(self.fail(field, v, rule))
        }
    }

    pub fn positive(&self, field: &str, v: f64) -> Result<(), ParamError> {
        self.check(field, v, v > 0.0, "must be finite and > 0")
    }

    pub fn non_negative(&self, field: &str, v: f64) -> Result<(), ParamError> {
        self.check(field, v, v >= 0.0, "must be finite and ≥ 0")
    }

    /// A χ² gate's probability: strictly inside (0, 1).
    pub fn probability(&self, field: &str, v: f64) -> Result<(), ParamError> {
        self.check(
            field,
            v,
            v > 0.0 && v < 1.0,
            "a gate probability, in (0, 1)",
        )
    }

    /// A lever arm: finite, no longer than a vehicle.
    pub fn lever_arm(&self, field: &str, v: &Vec3) -> Result<(), ParamError> {
        if v.iter().all(|c| c.is_finite()) && v.norm() <= MAX_LEVER_ARM_M {
            Ok(())
        } else {
            let rule = "finite, at most 25 m long (m, not mm)";
            Err(self.fail(field, format!("{:?}", v.as_slice()), rule))
        }
    }
}

impl FilterConfig {
    /// Every field within its domain; the error names the first that is not (`filter.…`).
    pub fn validate(&self) -> Result<(), ParamError> {
        let r = Rules { prefix: "filter." };
        self.imu_noise.validate().map_err(|e| ParamError {
            field: format!("filter.imu_noise.{}", e.field),
            value: e.value.to_string(),
            rule: "a noise density, finite and > 0",
        })?;
        let [g_lo, g_hi] = GRAVITY_BAND;
        let g = self.gravity;
        r.check(
            "gravity",
            g,
            (g_lo..=g_hi).contains(&g),
            "m/s², 9.7–9.9 (the Earth's surface; down is +)",
        )?;
        r.lever_arm("gnss_lever_arm", &self.gnss_lever_arm)?;
        r.probability("gnss_gate_prob", self.gnss_gate_prob)?;
        r.probability("lidar_gate_prob", self.lidar_gate_prob)?;
        r.non_negative("ambiguity_margin", self.ambiguity_margin)?;
        self.check_map_planes(&r)?;
        r.non_negative("extent_margin_m", self.extent_margin_m)?;
        let gap = self.max_imu_gap_s;
        r.check(
            "max_imu_gap_s",
            gap,
            gap > 0.0 && gap <= MAX_IMU_GAP_S,
            "s, in (0, 10]",
        )?;
        let along = self.along_track_constraint_deg;
        r.check(
            "along_track_constraint_deg",
            along,
            (0.0..90.0).contains(&along),
            "deg, in [0, 90)",
        )?;
        self.odometry.validate("filter.odometry.")
    }

    /// With map error on, at least one plane must carry states (0 would take the map as exact
    /// without saying so: that is `map_error_states = false`).
    fn check_map_planes(&self, r: &Rules) -> Result<(), ParamError> {
        let n = self.max_map_planes;
        if !self.map_error_states || (1..=MAX_MAP_PLANES).contains(&n) {
            return Ok(());
        }
        let rule =
            "1–256 with map_error_states on (for an exact map, set map_error_states = false)";
        Err(r.fail("max_map_planes", n, rule))
    }
}

impl OdometryConfig {
    /// Every field within its domain, named under `prefix`.
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let r = Rules { prefix };
        r.lever_arm("rear_axle_m", &self.rear_axle_m)?;
        r.positive("sigma_speed_mps", self.sigma_speed_mps)?;
        r.non_negative("quantum_mps", self.quantum_mps)?;
        r.non_negative("slip_per_mps2", self.slip_per_mps2)?;
        r.positive("slip_tau_s", self.slip_tau_s)?;
        r.non_negative("scale_sigma", self.scale_sigma)?;
        r.non_negative("scale_walk_per_sqrt_s", self.scale_walk_per_sqrt_s)?;
        r.positive("nhc_sigma_lateral_mps", self.nhc_sigma_lateral_mps)?;
        r.positive("nhc_sigma_vertical_mps", self.nhc_sigma_vertical_mps)?;
        r.positive("nhc_rate_hz", self.nhc_rate_hz)?;
        r.positive("zupt_sigma_mps", self.zupt_sigma_mps)?;
        r.non_negative("standstill_mps", self.standstill_mps)?;
        r.probability("gate_prob", self.gate_prob)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One edit of a valid value, for tables of cases.
    type Edit<T> = fn(&mut T);

    fn refused(edit: impl FnOnce(&mut FilterConfig)) -> ParamError {
        let mut c = FilterConfig::default();
        edit(&mut c);
        c.validate()
            .expect_err("an out-of-domain value must be refused")
    }

    #[test]
    fn the_defaults_are_valid() {
        FilterConfig::default().validate().unwrap();
    }

    #[test]
    fn each_error_names_the_field_and_the_value() {
        let e = refused(|c| c.gnss_gate_prob = 1.5);
        assert_eq!(
            (e.field.as_str(), e.value.as_str()),
            ("filter.gnss_gate_prob", "1.5")
        );
        let e = refused(|c| c.odometry.gate_prob = 0.0);
        assert_eq!(e.field, "filter.odometry.gate_prob");
        let e = refused(|c| c.imu_noise.gyro_noise = -1.0);
        assert_eq!(
            (e.field.as_str(), e.value.as_str()),
            ("filter.imu_noise.gyro_noise", "-1")
        );
        assert!(
            e.to_string().contains("filter.imu_noise.gyro_noise = -1"),
            "{e}"
        );
    }

    #[test]
    fn sign_unit_and_nan_errors_are_refused() {
        let cases: [(&str, Edit<FilterConfig>); 12] = [
            ("filter.gravity", |c| c.gravity = -9.80665),
            ("filter.gravity", |c| c.gravity = 1.0),
            ("filter.lidar_gate_prob", |c| c.lidar_gate_prob = 0.0),
            ("filter.gnss_lever_arm", |c| c.gnss_lever_arm.z = -300.0),
            ("filter.gnss_lever_arm", |c| c.gnss_lever_arm.x = f64::NAN),
            ("filter.max_map_planes", |c| c.max_map_planes = 0),
            ("filter.max_imu_gap_s", |c| c.max_imu_gap_s = 0.0),
            ("filter.ambiguity_margin", |c| c.ambiguity_margin = f64::NAN),
            ("filter.along_track_constraint_deg", |c| {
                c.along_track_constraint_deg = -1.0
            }),
            ("filter.odometry.nhc_sigma_lateral_mps", |c| {
                c.odometry.nhc_sigma_lateral_mps = 0.0
            }),
            ("filter.odometry.nhc_rate_hz", |c| {
                c.odometry.nhc_rate_hz = 0.0
            }),
            ("filter.odometry.slip_tau_s", |c| {
                c.odometry.slip_tau_s = f64::INFINITY
            }),
        ];
        for (field, edit) in cases {
            assert_eq!(refused(edit).field, field);
        }
    }

    #[test]
    fn zero_map_planes_is_fine_when_the_map_is_taken_as_exact() {
        let c = FilterConfig {
            map_error_states: false,
            max_map_planes: 0,
            ..FilterConfig::default()
        };
        c.validate().unwrap();
    }
}
