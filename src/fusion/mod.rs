//! The fusion EKF (Sec. V-B3, V-C, V-D): eqn 21 prediction, association, residuals, the Joseph
//! update of eqn 61, GNSS aiding, and the time-ordered measurement engine.

pub mod change;
pub mod deskew;
pub mod engine;
pub mod filter;
pub mod init;
pub mod integrity;
pub mod iterated;
pub mod map_error;
pub mod map_search;
pub mod navigator;
pub mod odometry;
pub mod plane_line;
pub mod reanchor;
pub mod sequencer;
pub mod validate;
pub mod watermark;

pub use filter::{Filter, FilterConfig, FilterError, GnssFix, LidarReport, LineReport};
pub use odometry::{AidKind, OdometryConfig, WheelSpeed};
pub use plane_line::{Extrinsics, LinePrediction};
pub use validate::ParamError;
