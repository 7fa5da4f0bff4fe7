//! The application layer: one function per command of the binary, each returning a summary the
//! binary prints. Timing, threads and process management live here, never in the core.

pub mod bench;
pub mod eval;
pub mod map_search;
