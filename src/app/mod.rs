//! The application layer: one function per command of the binary, each returning a summary the
//! binary prints. Timing, threads, processes and the tokio runtime live here, never in the core.

pub mod bench;
pub mod change_eval;
pub mod eval;
pub mod map_bench;
pub mod map_build;
pub mod map_db;
pub mod map_search;
pub mod pki;
pub mod ros_bench;
pub mod run;
pub mod stages;
pub mod tools;
