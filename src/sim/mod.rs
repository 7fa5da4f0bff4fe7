//! The ground-truth simulator: scenario files, an exact C² drive, a 3D scene ray cast by the
//! LIDAR, and IMU / GNSS synthesis with the error models of eqns 1, 2 and 10.

pub mod changes;
pub mod extends;
pub mod multipath;
pub mod odometry;
pub mod scenario;
pub mod sensors;
pub mod trajectory;
pub mod world;

pub use trajectory::{DriveSpec, Kinematics, Trajectory};
