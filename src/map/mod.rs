//! The prior map of planes (Sec. V-A): `^G Π = {^G π_i, ^G d_i}` with bounded extents and 1σ.

pub mod build;
pub mod change;
pub mod check;
pub mod footprints;
pub mod plane;
pub mod region;
pub mod report;
pub mod road;
pub mod store;
pub mod update;

pub use plane::{ErrorFrame, Plane, PlaneError, Rect};
pub use update::{MapOp, MapUpdate};
