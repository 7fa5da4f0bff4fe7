//! ROS 2 data in: rosbag2 bags (MCAP and sqlite3 storage, CDR) imported as the project's log
//! records, or replayed through the filter straight from the bag; and live ROS 2 topics over
//! rmw_zenoh ([`rmw_zenoh`]: its wire format; [`live`]: the bridge's conversions). Documented in
//! `schemas/ros.md`.
//!
//! ROS's FLU bodies and ENU world meet this crate's FRD/NED conventions in one place,
//! [`crate::conventions::ros`]; `NavSatFix` reaches the local NED frame through
//! [`crate::geo::Datum`].

pub mod bag;
pub mod cdr;
pub mod foxglove;
pub mod frames;
pub mod import;
pub mod live;
pub mod msgdefs;
pub mod replay;
pub mod rmw_zenoh;
pub mod topics;

pub use import::{import, ImportError, ImportSummary, Progress};
pub use topics::RosConfig;
