//! A fleet map update: operations applied together, only if the map is at the version the
//! sender saw (compare-and-set). The store applies them; the wire (`msg`) carries them.

use super::Plane;
use serde::{Deserialize, Serialize};

/// One change to the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum MapOp {
    Add(Plane),
    Change(Plane),
    Retire(u32),
}

/// A fleet map update, applied only if the map is at `expected_version` (compare-and-set).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapUpdate {
    pub expected_version: u64,
    pub ops: Vec<MapOp>,
}
