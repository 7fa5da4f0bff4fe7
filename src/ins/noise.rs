//! The IMU error model of eqns 1, 2 and 10: white noise and bias random walks.

use serde::{Deserialize, Serialize};

/// Noise densities of the IMU (1σ, per √Hz). The PSDs of the paper are their squares:
/// `Q_a = accel_noise²`, `Q_g = gyro_noise²`, `Q_ωa = accel_bias_walk²`, `Q_ωg = gyro_bias_walk²`.
/// Defaults are MEMS grade.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImuNoise {
    /// Accelerometer white noise density `n_a` (m/s²/√Hz).
    pub accel_noise: f64,
    /// Gyro white noise density `n_g` (rad/s/√Hz).
    pub gyro_noise: f64,
    /// Accelerometer bias random walk `n_ωa` (m/s³/√Hz).
    pub accel_bias_walk: f64,
    /// Gyro bias random walk `n_ωg` (rad/s²/√Hz).
    pub gyro_bias_walk: f64,
}

impl Default for ImuNoise {
    fn default() -> Self {
        Self {
            accel_noise: 1.0e-3,    // ≈ 100 µg/√Hz
            gyro_noise: 8.7e-5,     // ≈ 0.005 °/s/√Hz (0.3 °/√h)
            accel_bias_walk: 1e-4,  // m/s³/√Hz
            gyro_bias_walk: 2.0e-6, // rad/s²/√Hz
        }
    }
}

/// An IMU noise density that is not a finite positive number, by field name.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("imu noise {field} must be finite and > 0, got {value}")]
pub struct NoiseError {
    pub field: &'static str,
    pub value: f64,
}

impl ImuNoise {
    pub fn validate(&self) -> Result<(), NoiseError> {
        for (name, v) in [
            ("accel_noise", self.accel_noise),
            ("gyro_noise", self.gyro_noise),
            ("accel_bias_walk", self.accel_bias_walk),
            ("gyro_bias_walk", self.gyro_bias_walk),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(NoiseError {
                    field: name,
                    value: v,
                });
            }
        }
        Ok(())
    }
}
