//! `map-report` (issue 13 §3): the shipped `urban-canyon` map against the scenario's true walls
//! along its route, and the coverage and error rules on layouts whose answer is known.

mod common;

use lidar_ins::app::map_build::map_report;
use lidar_ins::conventions::{s_to_ns, Mat3, Vec3};
use lidar_ins::map::plane::Plane;
use lidar_ins::map::report::{report, ReportParams};
use lidar_ins::map::store::MapStore;
use lidar_ins::replay::Row;
use lidar_ins::sim::scenario::Scenario;

fn wall(id: u32, a: [f64; 2], b: [f64; 2]) -> Plane {
    Plane {
        sigma_d: 0.02,
        sigma_normal: 0.2f64.to_radians(),
        ..Plane::vertical_wall(id, a, b, -10.0, 0.0)
    }
}

/// A 200 m corridor (walls at east ±5 m) driven along its middle.
fn corridor() -> (Vec<Plane>, Vec<Vec3>) {
    let walls = vec![
        wall(1, [0.0, -5.0], [200.0, -5.0]),
        wall(2, [0.0, 5.0], [200.0, 5.0]),
    ];
    let route = (0..=200).map(|n| Vec3::new(n as f64, 0.0, 0.0)).collect();
    (walls, route)
}

#[test]
fn coverage_needs_two_non_parallel_walls_in_line_of_sight() {
    let p = ReportParams::default();
    let (mut walls, route) = corridor();
    let cov = |w: &[Plane]| report(w, &route, None, &p).0.coverage.unwrap();
    let c = cov(&walls);
    assert_eq!(
        (c.observable, c.lateral_only, c.blind),
        (0.0, 1.0, 0.0),
        "{c:?}"
    );
    // a cross wall closing the corridor at 220 m is in view from 180 m on (40 m range)
    walls.push(wall(3, [220.0, -5.0], [220.0, 5.0]));
    let c = cov(&walls);
    let expected = 21.0 / 201.0;
    assert!((c.observable - expected).abs() < 0.006, "{c:?}");
    // cross walls and façades behind the corridor's walls are hidden: nothing changes
    walls.push(wall(4, [100.0, 10.0], [100.0, 30.0]));
    walls.push(wall(5, [0.0, -15.0], [200.0, -15.0]));
    assert_eq!(cov(&walls), c);
    // the same cross wall in the open is seen
    walls[1] = wall(2, [0.0, 5.0], [90.0, 5.0]);
    assert!(cov(&walls).observable > c.observable + 0.2);
}

#[test]
fn errors_and_nees_are_those_of_the_offsets_and_azimuths() {
    let p = ReportParams::default();
    let (truth, route) = corridor();
    // every plane 1σ off in offset, one towards the corridor and one away: NEES 1, RMS 1σ
    let built: Vec<Plane> = truth
        .iter()
        .zip([1.0, -1.0])
        .map(|(t, s)| Plane {
            d: t.d + s * t.sigma_d,
            ..*t
        })
        .collect();
    let t = report(&built, &route, Some(&truth), &p).0.truth.unwrap();
    assert_eq!(
        (t.matched, t.phantoms, t.facades, t.recovered),
        (2, 0, 2, 2)
    );
    assert!((t.rms_offset_m - 0.02).abs() < 1e-9, "{t:?}");
    assert!((t.nees.unwrap() - 1.0).abs() < 1e-6, "{t:?}");
    // 2σ in azimuth about the pivot: the offset there stays 0, NEES 4
    let built: Vec<Plane> = truth
        .iter()
        .map(|t| t.perturbed(0.0, 2.0 * t.sigma_normal, 0.0))
        .collect();
    let t = report(&built, &route, Some(&truth), &p).0.truth.unwrap();
    assert!(t.rms_offset_m < 1e-6, "{t:?}");
    assert!((t.rms_azimuth_deg - 0.4).abs() < 1e-4, "{t:?}"); // the tilt is a sine
    assert!((t.nees.unwrap() - 4.0).abs() < 1e-3, "{t:?}");
    // a plane 1.5 m off is no match: a phantom, and its wall not recovered
    let built = vec![
        truth[0],
        Plane {
            d: truth[1].d + 1.5,
            ..truth[1]
        },
    ];
    let t = report(&built, &route, Some(&truth), &p).0.truth.unwrap();
    assert_eq!((t.matched, t.phantoms, t.recovered), (1, 1, 1));
}

/// The route of a scenario as a trajectory CSV, one row a second.
fn route_csv(sc: &Scenario, path: &std::path::Path) {
    let tr = sc.trajectory().unwrap();
    let rows: Vec<Row> = (0..sc.duration_s.unwrap_or(600.0) as u64)
        .map(|t| {
            let k = tr.at(t as f64);
            Row {
                t_ns: s_to_ns(t as f64),
                p_g_i: k.p_g_i,
                v_g_i: k.v_g_i,
                q_g_i: k.q_g_i,
                p_pos: Mat3::identity() * 1e-4,
                p_vel: Mat3::identity() * 1e-4,
                p_att: Mat3::identity() * 1e-6,
            }
        })
        .collect();
    lidar_ins::replay::write_csv(path, &rows).unwrap();
}

#[test]
fn the_shipped_map_reports_its_own_errors_honestly() {
    let dir = common::temp_dir("map-report");
    let sc = Scenario::load("urban-canyon").unwrap();
    let walls = sc.world(&sc.trajectory().unwrap()).walls;
    let (shipped, truth, route) = (
        dir.path().join("shipped.json"),
        dir.path().join("truth.json"),
        dir.path().join("route.csv"),
    );
    lidar_ins::app::tools::map_export("urban-canyon", &shipped).unwrap();
    MapStore::create(&truth, walls.clone()).unwrap();
    route_csv(&sc, &route);
    let out = dir.path().join("report");
    let s = map_report(&shipped, Some(&truth), Some(&route), &out).unwrap();
    let r = &s.report;
    println!("{}", serde_json::to_string(r).unwrap());
    let t = r.truth.as_ref().unwrap();
    assert_eq!(
        (r.planes, t.matched, t.phantoms),
        (walls.len(), walls.len(), 0)
    );
    assert_eq!(t.recovered, t.facades);
    let [lo, hi] = t.nees_band.unwrap();
    assert!((lo..=hi).contains(&t.nees.unwrap()), "{t:?}");
    let c = r.coverage.as_ref().unwrap();
    assert!((c.observable + c.lateral_only + c.blind - 1.0).abs() < 1e-9);
    assert!(
        c.route_m > 4000.0 && c.observable > 0.0 && c.lateral_only > 0.0,
        "{c:?}"
    );
    // the plan parses as XML with an independent parser: one line per façade of each map
    let script = "import sys, xml.etree.ElementTree as E\n\
        r = E.parse(sys.argv[1]).getroot()\n\
        print(sum(1 for e in r.iter() if e.tag.endswith('line')))";
    let o = std::process::Command::new("python3")
        .args(["-c", script])
        .arg(&s.files[1])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: usize = String::from_utf8_lossy(&o.stdout).trim().parse().unwrap();
    let vertical = walls.iter().filter(|w| w.vertical).count();
    assert_eq!(lines, 2 * vertical);
}
