//! Building footprints written by independent tools (shapely + pymap3d) become the scenario's
//! walls again; `crate::geo` agrees with pymap3d to well below a millimetre.

mod common;

use lidar_ins::conventions::Vec3;
use lidar_ins::geo::{Datum, Geodetic};
use lidar_ins::map::footprints::{import, parse_datum, FootprintParams, ImportOpts, SkipReason};
use lidar_ins::map::store::read_map_file;
use lidar_ins::map::Plane;
use lidar_ins::sim::scenario::Scenario;
use std::path::{Path, PathBuf};
use std::process::Command;

fn run_python(script: &str, args: &[&Path], stdin: Option<&str>) -> String {
    use std::io::Write;
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/python")
        .join(script);
    let mut child = Command::new(common::python())
        .arg(&script)
        .args(args)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start python");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.unwrap_or("").as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{} failed (missing packages? run tests/run): {}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lidar-ins-fp-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The side of a wall away from the road: the horizontal normal pointing away from the nearest
/// point of the drive.
fn behind(w: &Plane, path: &[Vec3]) -> [f64; 2] {
    let m = w.extent.center();
    let p = path
        .iter()
        .min_by(|a, b| (*a - m).xy().norm().total_cmp(&(*b - m).xy().norm()))
        .unwrap();
    let s = (m - p).dot(&w.normal).signum();
    [s * w.normal.x, s * w.normal.y]
}

/// Walls 3k and 3k+1 are two parts of one building (a MultiPolygon), which has one height:
/// the first part's. The truth for the import is the scenario's walls with that height.
fn grouped(walls: &[Plane]) -> Vec<(usize, Plane)> {
    let mut out: Vec<(usize, Plane)> = Vec::new();
    for (i, w) in walls.iter().enumerate() {
        let group = if i % 3 == 1 { i - 1 } else { i };
        let mut w = *w;
        if group != i {
            w.extent.v = out[group].1.extent.v;
        }
        out.push((group, w));
    }
    out
}

/// The scenario's walls as the footprint script's input.
fn walls_json(
    walls: &[(usize, Plane)],
    path: &[Vec3],
    datum: &Datum,
    depth: f64,
) -> serde_json::Value {
    let o = datum.origin;
    let list: Vec<serde_json::Value> = walls
        .iter()
        .map(|(group, w)| {
            let (a, b) = (w.extent.origin, w.extent.origin + w.extent.u);
            serde_json::json!({"a": [a.x, a.y], "b": [b.x, b.y], "behind": behind(w, path),
                "down_bottom": a.z, "down_top": a.z + w.extent.v.z, "group": group})
        })
        .collect();
    serde_json::json!({"datum": [o.lat_deg, o.lon_deg, o.h_m], "depth_m": depth, "walls": list})
}

/// Largest distance (m) between the two planes over the true wall's corners, and whether the
/// extents coincide (corner sets within `tol`).
fn plane_gap(truth: &Plane, got: &Plane) -> (f64, f64) {
    let corners = truth.extent.corners();
    let off = corners
        .iter()
        .map(|c| (got.normal.dot(c) - got.d).abs())
        .fold(0.0, f64::max);
    let got_c = got.extent.corners();
    let ext = corners
        .iter()
        .map(|c| {
            got_c
                .iter()
                .map(|q| (q - c).norm())
                .fold(f64::INFINITY, f64::min)
        })
        .fold(0.0, f64::max);
    (off, ext)
}

#[test]
fn urban_canyon_footprints_from_shapely_and_pymap3d_import_as_the_scenarios_walls() {
    let sc = Scenario::load("urban-canyon").unwrap();
    let tr = sc.trajectory().unwrap();
    let world = sc.world(&tr);
    let path: Vec<Vec3> = (0..(tr.length_m() as usize))
        .step_by(2)
        .map(|s| tr.position_at_sigma(s as f64))
        .collect();
    let datum = parse_datum("37.7749,-122.4194,16.0").unwrap();
    let dir = tmpdir("canyon");
    let (walls, gj, out) = (
        dir.join("walls.json"),
        dir.join("b.geojson"),
        dir.join("map.json"),
    );
    let truth = grouped(&world.walls);
    let spec = walls_json(&truth, &path, &datum, 8.0);
    std::fs::write(&walls, spec.to_string()).unwrap();
    run_python("footprints_geojson.py", &[&walls, &gj], None);
    let opts = ImportOpts {
        geojson: gj,
        datum,
        out: out.clone(),
        params: FootprintParams::default(),
    };
    let summary = import(&opts).unwrap();
    let map = read_map_file(&out).unwrap();
    assert_eq!(map.datum, Some(datum));
    // every building: its front wall (the scenario's), two 8 m sides and its back
    assert_eq!(map.planes.len(), 4 * world.walls.len(), "{summary:?}");
    let (mut worst_off, mut worst_ext, mut worst_az) = (0.0f64, 0.0f64, 0.0f64);
    for (_, w) in &truth {
        let best = map
            .planes
            .iter()
            .min_by(|a, b| plane_gap(w, a).1.total_cmp(&plane_gap(w, b).1))
            .unwrap();
        let (off, ext) = plane_gap(w, best);
        worst_off = worst_off.max(off);
        worst_ext = worst_ext.max(ext);
        worst_az = worst_az.max(w.normal.cross(&best.normal).norm().asin());
        assert!(best.vertical && best.sigma_d == 1.0);
    }
    println!(
        "{} walls: offset error ≤ {worst_off:.2e} m, extent corners ≤ {worst_ext:.2e} m, \
         azimuth ≤ {worst_az:.2e} rad; {summary:?}",
        world.walls.len()
    );
    // the conversion error: pymap3d's NED → geodetic and ours back, printed at 17 digits
    assert!(worst_off < 1e-6 && worst_ext < 1e-6 && worst_az < 1e-8);
    assert!(
        summary.polygons > summary.features,
        "MultiPolygons were written"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn geodesy_agrees_with_pymap3d_at_every_latitude() {
    let mut cases = Vec::new();
    for lat in [
        -89.5, -66.6, -33.9, -0.001, 0.0, 23.4, 45.0, 60.2, 78.2, 89.9,
    ] {
        for (lon, h) in [(-179.5, -40.0), (-3.7, 0.0), (13.4, 650.0), (151.2, 4200.0)] {
            for ned in [
                [1500.0, -800.0, 12.0],
                [-20.0, 3000.0, -150.0],
                [0.3, 0.2, -0.1],
            ] {
                cases.push((Geodetic::new(lat, lon, h).unwrap(), ned));
            }
        }
    }
    let input: Vec<serde_json::Value> = cases
        .iter()
        .map(|(g, n)| serde_json::json!({"datum": [g.lat_deg, g.lon_deg, g.h_m], "ned": n}))
        .collect();
    let out = run_python(
        "geodesy_pymap3d.py",
        &[],
        Some(&serde_json::Value::Array(input).to_string()),
    );
    let theirs: Vec<serde_json::Value> = serde_json::from_str(&out).unwrap();
    let v3 = |v: &serde_json::Value| {
        Vec3::new(
            v[0].as_f64().unwrap(),
            v[1].as_f64().unwrap(),
            v[2].as_f64().unwrap(),
        )
    };
    let (mut worst_pos, mut worst_ecef) = (0.0f64, 0.0f64);
    for ((g0, ned), t) in cases.iter().zip(&theirs) {
        let d = Datum::new(*g0).unwrap();
        let p_g = Vec3::from(*ned);
        let tg = v3(&t["geodetic"]);
        let them = Geodetic::new(tg.x, tg.y, tg.z).unwrap();
        // our NED of their geodetic point, and our ECEF of the datum, against theirs
        worst_pos = worst_pos.max((d.to_ned(&them) - p_g).norm());
        worst_ecef = worst_ecef.max((g0.to_ecef() - v3(&t["datum_ecef"])).norm());
        worst_ecef = worst_ecef.max((them.to_ecef() - v3(&t["ecef"])).norm());
        // our geodetic of the NED point, as a position
        let ours = d.to_geodetic(&p_g);
        worst_pos = worst_pos.max((ours.to_ecef() - them.to_ecef()).norm());
    }
    println!(
        "{} cases: NED/geodetic ≤ {worst_pos:.2e} m, ECEF ≤ {worst_ecef:.2e} m",
        cases.len()
    );
    assert!(worst_pos < 1e-4 && worst_ecef < 1e-4, "sub-millimetre");
}

#[test]
fn malformed_footprint_files_are_typed_errors() {
    let dir = tmpdir("bad");
    let datum = parse_datum("48.0,11.0,500").unwrap();
    let opts = |name: &str| ImportOpts {
        geojson: dir.join(name),
        datum,
        out: dir.join("m.json"),
        params: FootprintParams::default(),
    };
    use lidar_ins::map::footprints::ImportError;
    assert!(matches!(
        import(&opts("missing.geojson")),
        Err(ImportError::Read { .. })
    ));
    std::fs::write(dir.join("x.geojson"), "{\"type\": \"Nope\"}").unwrap();
    assert!(matches!(
        import(&opts("x.geojson")),
        Err(ImportError::Parse { .. })
    ));
    std::fs::write(
        dir.join("pts.geojson"),
        r#"{"type":"FeatureCollection","features":[{"type":"Feature","properties":null,
        "geometry":{"type":"Point","coordinates":[11.0,48.0]}}]}"#,
    )
    .unwrap();
    match import(&opts("pts.geojson")) {
        Err(ImportError::NoPlanes { skipped, .. }) => {
            assert_eq!(skipped[&SkipReason::NotAPolygon], 1)
        }
        other => panic!("{other:?}"),
    }
    assert!(!dir.join("m.json").exists(), "nothing written on failure");
    std::fs::remove_dir_all(&dir).ok();
}
