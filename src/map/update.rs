//! A fleet map update: operations applied together, only if every map tile they touch is at
//! the version the sender saw (compare-and-set per tile), under an id the sender chose (a
//! repeated id gets the first answer again). The store applies them; the wire (`msg`) carries
//! them.

use super::Plane;
use serde::{Deserialize, Serialize};

/// Side of a map tile (m). A tile is the unit of versioning: two updates conflict only when
/// they touch the same tile. 250 m is about a city block (Manhattan's are 80 × 274 m), so
/// vehicles mapping different streets rarely share one, while a 3 km query radius still names
/// at most ~600 tiles.
pub const TILE_M: f64 = 250.0;

/// Tile coordinates: `(⌊n / TILE_M⌋, ⌊e / TILE_M⌋)` of a point (north, east) in G.
pub type Tile = [i32; 2];

/// The tile of a point (north, east) in G (m).
pub fn tile_of_point(p_ne: [f64; 2]) -> Tile {
    let cell = |x: f64| (x / TILE_M).floor().clamp(i32::MIN as f64, i32::MAX as f64) as i32;
    [cell(p_ne[0]), cell(p_ne[1])]
}

/// The tile a plane belongs to: that of its extent's centre.
pub fn tile_of(p: &Plane) -> Tile {
    let c = p.extent.center();
    tile_of_point([c.x, c.y])
}

/// The tiles whose squares meet the square `center ± radius` (north, east).
pub fn tiles_within(center: [f64; 2], radius: f64) -> impl Iterator<Item = Tile> {
    let lo = tile_of_point([center[0] - radius, center[1] - radius]);
    let hi = tile_of_point([center[0] + radius, center[1] + radius]);
    (lo[0]..=hi[0]).flat_map(move |n| (lo[1]..=hi[1]).map(move |e| [n, e]))
}

/// A tile and its version: the number of applied updates that changed it (0: never changed;
/// lists leave such tiles out).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct TileVersion {
    pub tile: Tile,
    pub version: u64,
}

/// One change to the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum MapOp {
    Add(Plane),
    Change(Plane),
    Retire(u32),
}

impl MapOp {
    pub fn plane_id(&self) -> u32 {
        match self {
            MapOp::Add(p) | MapOp::Change(p) => p.id,
            MapOp::Retire(id) => *id,
        }
    }
}

/// A fleet map update. Applied only if every tile it touches (the tiles of the planes it adds,
/// of the planes it changes before and after, of the planes it retires) is at the version
/// listed in `expected_tiles` (a tile not listed: expected at version 0).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapUpdate {
    /// Chosen by the sender, unique per update: a repeated id gets the first acknowledgement.
    pub id: String,
    /// Who sends it, as claimed (recorded in the history; authenticated senders replace it).
    #[serde(default)]
    pub sender: String,
    /// Why: evidence or a person's comment (recorded in the history).
    #[serde(default)]
    pub comment: String,
    #[serde(default)]
    pub expected_tiles: Vec<TileVersion>,
    pub ops: Vec<MapOp>,
}

/// The outcome of an update, as the store records it and the wire carries it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum UpdateAck {
    /// Durably written: the new map version and the new versions of the tiles it changed.
    Applied {
        version: u64,
        tiles: Vec<TileVersion>,
    },
    /// Tiles it touches are not at the expected versions: their current versions.
    Conflict {
        tiles: Vec<TileVersion>,
    },
    Rejected {
        reason: String,
    },
}

/// What an update may hold, each with the rule it enforces.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Operations per update (one transaction stays short for every other sender).
    pub max_ops: usize,
    /// Encoded bytes per update (checked by the server before decoding).
    pub max_bytes: usize,
    /// Planes per tile (a region reply stays bounded; a city block holds tens of façades).
    pub max_planes_per_tile: u64,
    /// Bytes of an update id, sender and comment.
    pub max_text: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_ops: 1000,
            max_bytes: 1 << 20,
            max_planes_per_tile: 2000,
            max_text: 1024,
        }
    }
}

/// A rule an update breaks before any map is read; its text is the rejection's reason.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimitError {
    #[error("update id: 1 to 128 bytes")]
    Id,
    #[error("{field}: more than {max} bytes")]
    Text { field: &'static str, max: usize },
    #[error("{n} operations: an update holds 1 to {max}")]
    Ops { n: usize, max: usize },
    #[error(transparent)]
    Plane(#[from] super::PlaneError),
}

impl Limits {
    /// The first rule `up` breaks that needs no map to check (counts, sizes, plane validity).
    pub fn check(&self, up: &MapUpdate) -> Result<(), LimitError> {
        if up.id.is_empty() || up.id.len() > 128 {
            return Err(LimitError::Id);
        }
        for (field, text) in [("sender", &up.sender), ("comment", &up.comment)] {
            if text.len() > self.max_text {
                let max = self.max_text;
                return Err(LimitError::Text { field, max });
            }
        }
        if up.ops.is_empty() || up.ops.len() > self.max_ops {
            let (n, max) = (up.ops.len(), self.max_ops);
            return Err(LimitError::Ops { n, max });
        }
        for op in &up.ops {
            if let MapOp::Add(p) | MapOp::Change(p) = op {
                p.validate()?;
            }
        }
        Ok(())
    }
}
