//! ROS 2 data in: rosbag2 bags (MCAP and sqlite3 storage, CDR) imported as the project's log
//! records, or replayed through the filter straight from the bag. Documented in `schemas/ros.md`.
//!
//! ROS's FLU bodies and ENU world meet this crate's FRD/NED conventions in one place,
//! [`crate::conventions::ros`]; `NavSatFix` reaches the local NED frame through
//! [`crate::geo::Datum`].

pub mod bag;
pub mod cdr;
pub mod foxglove;
pub mod frames;
pub mod import;
pub mod replay;
pub mod topics;

pub use import::{import, ImportError, ImportSummary, Progress};
pub use topics::RosConfig;
