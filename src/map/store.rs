//! The map store: a versioned set of planes in a file of `map_store/`, a spatial index for
//! region queries, and validated compare-and-set updates written durably (temporary file, fsync,
//! rename, fsync of the folder) before they are acknowledged. Format: `schemas/map_store.md`.

use super::plane::Plane;
use super::{MapOp, MapUpdate};
use rstar::{primitives::GeomWithData, primitives::Rectangle, RTree, AABB};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "lidar-ins-map";

/// The file's content.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapFile {
    pub format: String,
    /// Map version: 0 for a new map, +1 per applied update.
    pub version: u64,
    pub planes: Vec<Plane>,
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("map file: {0}")]
    Format(String),
    #[error("map is at version {current}, the update expected {expected}")]
    Conflict { current: u64, expected: u64 },
    #[error("update rejected: {0}")]
    Invalid(String),
}

type Entry = GeomWithData<Rectangle<[f64; 2]>, u32>;

/// An open map store.
pub struct MapStore {
    path: PathBuf,
    version: u64,
    planes: BTreeMap<u32, Plane>,
    index: RTree<Entry>,
}

fn footprint(p: &Plane) -> Rectangle<[f64; 2]> {
    let e = &p.extent;
    let corners = [
        e.origin,
        e.origin + e.u,
        e.origin + e.v,
        e.origin + e.u + e.v,
    ];
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for c in corners {
        for k in 0..2 {
            lo[k] = lo[k].min(c[k]);
            hi[k] = hi[k].max(c[k]);
        }
    }
    Rectangle::from_corners(lo, hi)
}

/// Planes keyed by id, refusing duplicate ids and invalid planes.
fn by_id(planes: Vec<Plane>) -> Result<BTreeMap<u32, Plane>, String> {
    let mut map = BTreeMap::new();
    for p in planes {
        if map.insert(p.id, p).is_some() {
            return Err(format!("plane id {} appears twice", p.id));
        }
    }
    check(&map)?;
    Ok(map)
}

fn check(planes: &BTreeMap<u32, Plane>) -> Result<(), String> {
    for (id, p) in planes {
        if *id != p.id {
            return Err(format!("plane id {} filed under {id}", p.id));
        }
        p.validate().map_err(|e| e.to_string())?;
    }
    Ok(())
}

impl MapStore {
    /// Open `path`, or create an empty map there if it does not exist.
    pub fn open(path: &Path) -> Result<MapStore, StoreError> {
        let file = if path.exists() {
            let text = std::fs::read_to_string(path)?;
            let f: MapFile =
                serde_json::from_str(&text).map_err(|e| StoreError::Format(e.to_string()))?;
            if f.format != FORMAT {
                return Err(StoreError::Format(format!(
                    "format '{}', expected '{FORMAT}'",
                    f.format
                )));
            }
            f
        } else {
            MapFile {
                format: FORMAT.into(),
                version: 0,
                planes: Vec::new(),
            }
        };
        let planes = by_id(file.planes).map_err(StoreError::Format)?;
        let mut s = MapStore {
            path: path.to_path_buf(),
            version: file.version,
            planes,
            index: RTree::new(),
        };
        s.reindex();
        Ok(s)
    }

    /// Write a whole map file (for shipping maps); the same durable write as updates.
    pub fn create(path: &Path, planes: Vec<Plane>) -> Result<MapStore, StoreError> {
        let map = by_id(planes).map_err(StoreError::Invalid)?;
        let mut s = MapStore {
            path: path.to_path_buf(),
            version: 0,
            planes: map,
            index: RTree::new(),
        };
        s.persist(0, &s.planes)?;
        s.reindex();
        Ok(s)
    }

    fn reindex(&mut self) {
        self.index = RTree::bulk_load(
            self.planes
                .values()
                .map(|p| GeomWithData::new(footprint(p), p.id))
                .collect(),
        );
    }

    pub fn version(&self) -> u64 {
        self.version
    }

    pub fn len(&self) -> usize {
        self.planes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.planes.is_empty()
    }

    pub fn planes(&self) -> impl Iterator<Item = &Plane> {
        self.planes.values()
    }

    /// Planes whose footprint comes within `radius` (m) of `center` (north, east), by id.
    pub fn query(&self, center: [f64; 2], radius: f64) -> Vec<Plane> {
        let r = radius.max(0.0);
        let env = AABB::from_corners(
            [center[0] - r, center[1] - r],
            [center[0] + r, center[1] + r],
        );
        let mut ids: Vec<u32> = self
            .index
            .locate_in_envelope_intersecting(&env)
            .map(|e| e.data)
            .collect();
        ids.sort_unstable();
        ids.iter().map(|id| self.planes[id]).collect()
    }

    /// Apply an update if the map is at `expected_version`; on success the new map is on disk
    /// before this returns the new version. A failed update changes nothing.
    pub fn apply(&mut self, up: &MapUpdate) -> Result<u64, StoreError> {
        if up.expected_version != self.version {
            return Err(StoreError::Conflict {
                current: self.version,
                expected: up.expected_version,
            });
        }
        if up.ops.is_empty() {
            return Err(StoreError::Invalid("no operations".into()));
        }
        let mut next = self.planes.clone();
        for op in &up.ops {
            match op {
                MapOp::Add(p) => {
                    if next.insert(p.id, *p).is_some() {
                        return Err(StoreError::Invalid(format!(
                            "plane {} already exists",
                            p.id
                        )));
                    }
                }
                MapOp::Change(p) => {
                    if next.insert(p.id, *p).is_none() {
                        return Err(StoreError::Invalid(format!(
                            "plane {} does not exist",
                            p.id
                        )));
                    }
                }
                MapOp::Retire(id) => {
                    if next.remove(id).is_none() {
                        return Err(StoreError::Invalid(format!("plane {id} does not exist")));
                    }
                }
            }
        }
        check(&next).map_err(StoreError::Invalid)?;
        let version = self.version + 1;
        self.persist(version, &next)?;
        self.planes = next;
        self.version = version;
        self.reindex();
        Ok(version)
    }

    /// Temporary file in the same folder, fsync, rename over the map, fsync the folder.
    fn persist(&self, version: u64, planes: &BTreeMap<u32, Plane>) -> Result<(), StoreError> {
        let file = MapFile {
            format: FORMAT.into(),
            version,
            planes: planes.values().copied().collect(),
        };
        let dir = self
            .path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        std::fs::create_dir_all(dir)?;
        let tmp = dir.join(format!(
            ".{}.tmp",
            self.path
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("map")
        ));
        {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(
                serde_json::to_string_pretty(&file)
                    .map_err(|e| StoreError::Format(e.to_string()))?
                    .as_bytes(),
            )?;
            f.write_all(b"\n")?;
            f.sync_all()?;
        }
        std::fs::rename(&tmp, &self.path)?;
        std::fs::File::open(dir)?.sync_all()?;
        Ok(())
    }
}
