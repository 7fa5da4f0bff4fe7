//! lidar-ins: a 2D-LIDAR-aided INS after Zhao & Farrell (2013), "2D LIDAR Aided INS for Vehicle
//! Positioning in Urban Environments".
//!
//! The core is pure, synchronous and deterministic: no clock, no I/O beyond files it is handed.
//! [`conventions`] defines every frame, rotation and unit the rest uses.

// `!(x > 0.0)` is how this crate rejects NaN along with out-of-range values; keep it.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod app;
pub mod conventions;
pub mod eval;
pub mod fusion;
pub mod geo;
pub mod ins;
pub mod lidar;
pub mod lines;
pub mod log;
pub mod map;
pub mod msg;
pub mod replay;
pub mod report;
pub mod ros;
pub mod selfinit;
pub mod service;
pub mod sim;
pub mod stats;
pub mod store;
pub mod survey;
pub mod viz;
