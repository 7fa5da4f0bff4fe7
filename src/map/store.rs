//! The map file: a versioned set of planes in a file of `map_store/` (the import and export
//! format of the map stores in `crate::store`), with a spatial index for region queries,
//! written durably (temporary file, fsync, rename, fsync of the folder). Format:
//! `schemas/map_store.md`.

use super::plane::Plane;
use crate::geo::{Datum, GeoError};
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
    /// The WGS84 origin of the map's frame G; absent: a local map, anchored nowhere on Earth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub datum: Option<Datum>,
    pub planes: Vec<Plane>,
}

/// Two maps (or a map and geodetic input) whose frames G are not the same frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DatumError {
    #[error("datum mismatch: {0:?} vs {1:?} (convert one map first; maps are never mixed)")]
    Different(Datum, Datum),
    #[error("a local map (no datum) and a map anchored at {0:?} cannot be combined")]
    LocalVsAnchored(Datum),
    #[error("invalid datum: {0}")]
    Invalid(#[from] GeoError),
}

/// Refuse to combine frames unless both are local or both are the same WGS84 origin (within
/// the millimetre of [`Datum::ensure_same`]).
pub fn ensure_same_datum(a: Option<&Datum>, b: Option<&Datum>) -> Result<(), DatumError> {
    match (a, b) {
        (None, None) => Ok(()),
        (Some(x), None) | (None, Some(x)) => Err(DatumError::LocalVsAnchored(*x)),
        (Some(x), Some(y)) => x.ensure_same(y).map_err(|_| DatumError::Different(*x, *y)),
    }
}

/// Read and check a map file (format, datum, unique valid planes) without opening a store.
pub fn read_map_file(path: &Path) -> Result<MapFile, StoreError> {
    let text = std::fs::read_to_string(path)?;
    let f: MapFile = serde_json::from_str(&text).map_err(|e| StoreError::Format(e.to_string()))?;
    if f.format != FORMAT {
        return Err(StoreError::Format(format!(
            "format '{}', expected '{FORMAT}'",
            f.format
        )));
    }
    if let Some(d) = &f.datum {
        d.origin.validate().map_err(DatumError::from)?;
    }
    by_id(f.planes.clone()).map_err(StoreError::Format)?;
    Ok(f)
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error("map file: {0}")]
    Format(String),
    #[error("map is at version {current}, the update expected {expected}")]
    Conflict { current: u64, expected: u64 },
    #[error("update rejected: {0}")]
    Invalid(String),
    #[error("map datum: {0}")]
    Datum(#[from] DatumError),
}

type Entry = GeomWithData<Rectangle<[f64; 2]>, u32>;

/// An open map store.
pub struct MapStore {
    path: PathBuf,
    version: u64,
    datum: Option<Datum>,
    planes: BTreeMap<u32, Plane>,
    index: RTree<Entry>,
}

fn footprint(p: &Plane) -> Rectangle<[f64; 2]> {
    let corners = p.extent.corners();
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
            read_map_file(path)?
        } else {
            MapFile {
                format: FORMAT.into(),
                version: 0,
                datum: None,
                planes: Vec::new(),
            }
        };
        let planes = by_id(file.planes).map_err(StoreError::Format)?;
        let mut s = MapStore {
            path: path.to_path_buf(),
            version: file.version,
            datum: file.datum,
            planes,
            index: RTree::new(),
        };
        s.reindex();
        Ok(s)
    }

    /// Write a whole map file (for shipping maps); the same durable write as updates.
    pub fn create(path: &Path, planes: Vec<Plane>) -> Result<MapStore, StoreError> {
        Self::create_anchored(path, planes, None)
    }

    /// Write a whole map file whose frame G is anchored at `datum` (None: a local map).
    pub fn create_anchored(
        path: &Path,
        planes: Vec<Plane>,
        datum: Option<Datum>,
    ) -> Result<MapStore, StoreError> {
        if let Some(d) = &datum {
            d.origin.validate().map_err(DatumError::from)?;
        }
        let map = by_id(planes).map_err(StoreError::Invalid)?;
        let mut s = MapStore {
            path: path.to_path_buf(),
            version: 0,
            datum,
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

    /// The WGS84 origin of the map's frame G (None: a local map).
    pub fn datum(&self) -> Option<&Datum> {
        self.datum.as_ref()
    }

    /// Refuse input in another frame than this map's (see [`ensure_same_datum`]).
    pub fn ensure_datum(&self, other: Option<&Datum>) -> Result<(), StoreError> {
        Ok(ensure_same_datum(self.datum.as_ref(), other)?)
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

    /// Temporary file in the same folder, fsync, rename over the map, fsync the folder.
    fn persist(&self, version: u64, planes: &BTreeMap<u32, Plane>) -> Result<(), StoreError> {
        let file = MapFile {
            format: FORMAT.into(),
            version,
            datum: self.datum,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geo::Geodetic;

    /// A map path in a fresh temporary folder, removed with the guard.
    fn tmp(tag: &str) -> (tempfile::TempDir, PathBuf) {
        let d = tempfile::Builder::new()
            .prefix(&format!("lidar-ins-datum-{tag}-"))
            .tempdir()
            .unwrap();
        let p = d.path().join("map.json");
        (d, p)
    }

    fn datum(lat: f64) -> Datum {
        Datum::new(Geodetic::new(lat, 8.5, 410.0).unwrap()).unwrap()
    }

    #[test]
    fn a_file_without_datum_is_a_local_map() {
        let (_dir, p) = tmp("old");
        let wall = Plane::vertical_wall(1, [10.0, 0.0], [10.0, 20.0], -8.0, 1.0);
        let old = serde_json::json!({"format": FORMAT, "version": 3, "planes": [wall]});
        std::fs::write(&p, old.to_string()).unwrap();
        let s = MapStore::open(&p).unwrap();
        assert_eq!((s.version(), s.len(), s.datum()), (3, 1, None));
        assert!(s.ensure_datum(None).is_ok());
        assert!(matches!(
            s.ensure_datum(Some(&datum(47.0))),
            Err(StoreError::Datum(DatumError::LocalVsAnchored(_)))
        ));
    }

    #[test]
    fn the_datum_survives_writes_and_other_datums_are_refused() {
        let (_dir, p) = tmp("anchored");
        let wall = Plane::vertical_wall(1, [10.0, 0.0], [10.0, 20.0], -8.0, 1.0);
        MapStore::create_anchored(&p, vec![wall], Some(datum(47.0))).unwrap();
        let back = read_map_file(&p).unwrap();
        assert_eq!(back.datum, Some(datum(47.0)));
        let s = MapStore::open(&p).unwrap();
        assert!(s.ensure_datum(Some(&datum(47.0))).is_ok());
        // 1e-5° of latitude is about a metre: another frame, refused
        assert!(matches!(
            s.ensure_datum(Some(&datum(47.00001))),
            Err(StoreError::Datum(DatumError::Different(..)))
        ));
        assert!(matches!(
            s.ensure_datum(None),
            Err(StoreError::Datum(DatumError::LocalVsAnchored(_)))
        ));
    }

    #[test]
    fn an_invalid_datum_in_a_file_is_refused() {
        let (_dir, p) = tmp("bad");
        let bad = serde_json::json!({"format": FORMAT, "version": 0,
            "datum": {"origin": {"lat_deg": 95.0, "lon_deg": 0.0, "h_m": 0.0}}, "planes": []});
        std::fs::write(&p, bad.to_string()).unwrap();
        assert!(matches!(
            MapStore::open(&p),
            Err(StoreError::Datum(DatumError::Invalid(GeoError::Latitude(
                _
            ))))
        ));
    }
}
