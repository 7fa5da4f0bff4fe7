//! The map file (the import/export format of the stores): real files, validation, region
//! queries. Updates are the database stores' (tests/map_db.rs).

use lidar_ins::map::store::{MapStore, StoreError};
use lidar_ins::map::Plane;

fn wall(id: u32, north: f64) -> Plane {
    Plane {
        sigma_d: 0.03,
        sigma_normal: 0.0035,
        ..Plane::vertical_wall(id, [north, 0.0], [north, 40.0], -10.0, 1.0)
    }
}

mod common;

/// A temporary folder (removed when dropped) and its path.
fn tmpdir(tag: &str) -> (tempfile::TempDir, std::path::PathBuf) {
    let d = common::temp_dir(&format!("store-{tag}"));
    let p = d.path().to_path_buf();
    (d, p)
}

#[test]
fn region_queries_use_the_extents() {
    let (_tmp, dir) = tmpdir("query");
    let s = MapStore::create(
        &dir.join("m.json"),
        (0..50).map(|k| wall(k + 1, 100.0 * k as f64)).collect(),
    )
    .unwrap();
    let near: Vec<u32> = s.query([1000.0, 20.0], 60.0).iter().map(|p| p.id).collect();
    assert_eq!(near, vec![11]);
    let wide: Vec<u32> = s
        .query([1000.0, 20.0], 150.0)
        .iter()
        .map(|p| p.id)
        .collect();
    assert_eq!(wide, vec![10, 11, 12]);
    assert!(s.query([1000.0, 500.0], 100.0).is_empty());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn corrupt_or_foreign_files_are_errors() {
    let (_tmp, dir) = tmpdir("bad");
    let p = dir.join("x.json");
    std::fs::write(&p, b"{not json").unwrap();
    assert!(matches!(MapStore::open(&p), Err(StoreError::Format(_))));
    std::fs::write(&p, br#"{"format":"other","version":0,"planes":[]}"#).unwrap();
    assert!(matches!(MapStore::open(&p), Err(StoreError::Format(_))));
    std::fs::remove_dir_all(&dir).ok();
}

/// The maps shipped in `map_store/` open, validate and hold the scenarios' walls.
#[test]
fn shipped_maps_open() {
    for (name, min) in [
        ("paper-parking-lot", 1),
        ("urban-canyon", 100),
        ("urban-canyon-road", 600),
    ] {
        let p =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("map_store/{name}.json"));
        let s = MapStore::open(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert!(s.len() >= min, "{name}: {} planes", s.len());
    }
}
