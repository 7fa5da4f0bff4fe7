//! Map-update validation (`store`): updates decoded from arbitrary bytes or built from a real
//! map's planes (perturbed, duplicated, retired twice, …) applied to a fresh SQLite store (in
//! memory), against a model of the update rules; and the map file format from mutated bytes.
//!
//! Selector byte: < 64 a `MapUpdate` payload (`msg::decode`), 64–127 a map file, ≥ 128 bytes
//! from which `arbitrary` builds the update.

use super::engine::Target;
use super::gen::{real, Gen};
use super::seeds;
use arbitrary::{Result, Unstructured};
use lidar_ins::map::store::{read_map_file, MapStore};
use lidar_ins::map::update::{Limits, UpdateAck};
use lidar_ins::map::{MapOp, MapUpdate, Plane};
use lidar_ins::msg::{decode, encode, Validate};
use lidar_ins::store::{map_file, MapBackend, StoreConfig};
use std::collections::BTreeMap;
use std::path::Path;

fn base_planes() -> Vec<Plane> {
    seeds::small_drive().0.map.clone()
}

pub fn target() -> Target {
    let planes = base_planes();
    let add = Plane {
        id: 9_999,
        ..planes[0]
    };
    let updates = [
        MapUpdate {
            id: "seed-1".into(),
            sender: String::new(),
            comment: String::new(),
            expected_tiles: Vec::new(),
            ops: vec![MapOp::Add(add), MapOp::Retire(planes[1].id)],
        },
        MapUpdate {
            id: "seed-2".into(),
            sender: String::new(),
            comment: String::new(),
            expected_tiles: Vec::new(),
            ops: vec![MapOp::Change(Plane {
                d: planes[2].d + 0.1,
                extent: lidar_ins::map::Rect {
                    origin: planes[2].extent.origin + planes[2].normal * 0.1,
                    ..planes[2].extent
                },
                ..planes[2]
            })],
        },
    ];
    let mut seeds: Vec<Vec<u8>> = updates
        .iter()
        .map(|u| [vec![0u8], encode(u)].concat())
        .collect();
    seeds.extend(
        super::wire::documented_examples()
            .into_iter()
            .map(|e| [vec![1u8], e].concat()),
    );
    let dir = seeds::scratch("map-seed");
    let path = dir.path().join("map.json");
    MapStore::create(&path, planes).unwrap();
    seeds.push([vec![64u8], std::fs::read(&path).unwrap()].concat());
    for k in 0..4u8 {
        seeds.push(
            [
                vec![128 + k],
                (0..200u32).map(|i| (i * 53 + k as u32) as u8).collect(),
            ]
            .concat(),
        );
    }
    Target {
        name: "map_update",
        seeds,
        max_len: 1 << 16,
        alloc_bound: |n| (8 << 20) + 64 * n,
    }
}

/// A plane of the map changed a little or a lot.
fn perturbed(u: &mut Unstructured, p: &Plane) -> Result<Plane> {
    let mut q = *p;
    match u.int_in_range(0u8..=7)? {
        0 => q.d = real(u)?,
        1 => q.normal = Gen::gen(u)?,
        2 => q.extent.u *= real(u)?,
        3 => q.sigma_d = real(u)?,
        4 => q.vertical = !q.vertical,
        5 => q.extent.origin.x += real(u)?,
        6 => q = Plane::gen(u)?,
        _ => {}
    }
    Ok(q)
}

fn built_update(u: &mut Unstructured, planes: &[Plane]) -> Result<MapUpdate> {
    let mut ops = Vec::new();
    for _ in 0..u.int_in_range(0..=6)? {
        let p = planes[u.int_in_range(0..=planes.len() - 1)?];
        let id = if u.ratio(1u8, 3)? {
            u.arbitrary()?
        } else {
            p.id
        };
        let q = Plane {
            id,
            ..perturbed(u, &p)?
        };
        ops.push(match u.int_in_range(0u8..=2)? {
            0 => MapOp::Add(q),
            1 => MapOp::Change(q),
            _ => MapOp::Retire(id),
        });
    }
    Ok(MapUpdate {
        id: format!("fuzz-{}", u.arbitrary::<u16>()?),
        sender: String::new(),
        comment: String::new(),
        expected_tiles: Vec::new(),
        ops,
    })
}

/// The update rules on a fresh store (every tile at its first version, so no conflict): every
/// op legal in turn, every final plane valid, the limits kept.
fn model(planes: &[Plane], up: &MapUpdate) -> Option<BTreeMap<u32, Plane>> {
    let mut m: BTreeMap<u32, Plane> = planes.iter().map(|p| (p.id, *p)).collect();
    if up.ops.is_empty() || up.ops.len() > Limits::default().max_ops {
        return None;
    }
    for op in &up.ops {
        let ok = match op {
            MapOp::Add(p) => m.insert(p.id, *p).is_none(),
            MapOp::Change(p) => m.insert(p.id, *p).is_some(),
            MapOp::Retire(id) => m.remove(id).is_some(),
        };
        if !ok {
            return None;
        }
    }
    m.values().all(|p| p.validate().is_ok()).then_some(m)
}

fn planes_of(s: &mut dyn MapBackend) -> BTreeMap<u32, Plane> {
    s.export()
        .unwrap()
        .planes
        .iter()
        .map(|p| (p.id, *p))
        .collect()
}

/// Apply to a fresh store: an acceptance is the model's, a refusal changes nothing; the
/// region query after it answers.
fn apply_checked(up: &MapUpdate) {
    let planes = base_planes();
    let cfg = StoreConfig::Sqlite {
        path: ":memory:".into(),
    };
    let mut store = cfg.open().unwrap();
    store.load(&map_file(0, None, planes.clone())).unwrap();
    let before = planes_of(store.as_mut());
    let expected = model(&planes, up);
    let ack = store.apply(up, 1, &Limits::default()).unwrap();
    match (&ack, expected) {
        (UpdateAck::Applied { .. }, Some(m)) => {
            super::engine::reached();
            assert_eq!(planes_of(store.as_mut()), m);
        }
        (UpdateAck::Applied { .. }, None) => panic!("store applied what the model refuses"),
        (_, want) => {
            // a refusal (or a limit the model does not know, e.g. planes per tile)
            assert!(
                want.is_none() || matches!(ack, UpdateAck::Rejected { .. }),
                "{ack:?}"
            );
            assert_eq!(planes_of(store.as_mut()), before);
        }
    }
    let _ = store.region([real_or(0.0, up), 0.0], 50.0);
}

fn real_or(x: f64, up: &MapUpdate) -> f64 {
    up.ops.first().map_or(x, |op| match op {
        MapOp::Add(p) | MapOp::Change(p) => p.extent.origin.x,
        MapOp::Retire(_) => f64::NAN,
    })
}

pub fn check(dir: &Path, data: &[u8]) {
    let (sel, rest) = data.split_first().unwrap_or((&0, &[]));
    match sel {
        0..=63 => {
            if let Ok(up) = decode::<MapUpdate>(rest) {
                assert!(up.validate().is_ok());
                apply_checked(&up);
            }
        }
        64..=127 => {
            let path = dir.join("file.json");
            std::fs::write(&path, rest).unwrap();
            if let Ok(f) = read_map_file(&path) {
                super::engine::reached();
                assert!(f.planes.iter().all(|p| p.validate().is_ok()));
            }
        }
        _ => {
            let u = &mut Unstructured::new(rest);
            if let Ok(up) = built_update(u, &base_planes()) {
                apply_checked(&up);
            }
        }
    }
}
