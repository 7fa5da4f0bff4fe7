//! Change detection from the fleet: the aggregator's rule (K distinct vehicles, contrary
//! evidence, agreement, stale evidence), idempotent proposals against a real SQLite store, and
//! the map server taking evidence over real Zenoh sessions (loopback, scouting off): refused
//! evidence counted, agreeing vehicles' evidence applied as one audited update.

mod common;

use lidar_ins::map::change::{
    Aggregator, ChangeKind, ChangeRule, NewWall, Offset, PassEvidence, PlaneEvidence, NEW_ID_BASE,
};
use lidar_ins::map::update::{Limits, UpdateAck};
use lidar_ins::map::Plane;
use lidar_ins::store::{map_file, MapBackend};

fn wall(id: u32, east: f64) -> Plane {
    Plane {
        sigma_d: 0.03,
        sigma_normal: 0.003,
        ..Plane::vertical_wall(id, [0.0, east], [30.0, east], -10.0, 1.5)
    }
}

fn planes() -> Vec<Plane> {
    vec![wall(1, 8.0), wall(2, -10.0), wall(3, 40.0)]
}

fn missing(id: u32) -> PlaneEvidence {
    PlaneEvidence {
        plane_id: id,
        in_view: 20,
        seen: 0,
        offset: None,
    }
}

fn offset(id: u32, m: f64) -> PlaneEvidence {
    PlaneEvidence {
        plane_id: id,
        in_view: 20,
        seen: 20,
        offset: Some(Offset {
            m,
            sigma_m: 0.03,
            scans: 20,
        }),
    }
}

fn pass(planes: Vec<PlaneEvidence>, new_walls: Vec<NewWall>) -> PassEvidence {
    PassEvidence { planes, new_walls }
}

fn new_wall(shift: f64) -> NewWall {
    NewWall {
        a_ne: [50.0, 20.0 + shift],
        b_ne: [70.0, 20.0 + shift],
        down_top: -4.0,
        down_bottom: 1.5,
        sigma_d_m: 0.03,
        sigma_azimuth_rad: 0.005,
        scans: 30,
    }
}

fn kinds(agg: &Aggregator) -> Vec<(ChangeKind, u32)> {
    let map = planes();
    agg.proposals(&|id| map.iter().find(|p| p.id == id).copied())
        .iter()
        .map(|p| (p.kind, p.plane_id))
        .collect()
}

#[test]
fn the_rule_needs_k_distinct_agreeing_vehicles_and_no_contrary_evidence() {
    let mut agg = Aggregator::new(ChangeRule::default());
    // one vehicle three times is not three vehicles
    for _ in 0..3 {
        agg.ingest("car-0", 0, &pass(vec![missing(1)], vec![]));
    }
    agg.ingest("car-1", 0, &pass(vec![missing(1)], vec![]));
    assert!(kinds(&agg).is_empty());
    agg.ingest("car-2", 0, &pass(vec![missing(1)], vec![]));
    assert_eq!(kinds(&agg), vec![(ChangeKind::Removed, 1)]);
    // one vehicle that saw it in clear view is contrary evidence
    let mut seen = offset(1, 0.0);
    seen.offset = None;
    agg.ingest("car-3", 0, &pass(vec![seen], vec![]));
    assert!(kinds(&agg).is_empty());

    // moved: three vehicles agree on +0.5 m
    let mut agg = Aggregator::new(ChangeRule::default());
    for (v, m) in ["a", "b", "c"].iter().zip([0.49, 0.52, 0.50]) {
        agg.ingest(v, 0, &pass(vec![offset(2, m)], vec![]));
    }
    let map = planes();
    let ps = agg.proposals(&|id| map.iter().find(|p| p.id == id).copied());
    assert_eq!(ps.len(), 1);
    assert_eq!(ps[0].kind, ChangeKind::Moved);
    let m = ps[0].offset_m.unwrap();
    assert!((m - 0.503).abs() < 0.005, "{m}");
    assert!((ps[0].sigma_m.unwrap() - 0.03 / 3f64.sqrt()).abs() < 1e-9);
    // a fourth vehicle seeing it where the map has it: the vehicles disagree, no proposal
    agg.ingest("d", 0, &pass(vec![offset(2, 0.0)], vec![]));
    assert!(kinds(&agg).is_empty());

    // offsets significant but smaller than min_offset_m: not a move
    let mut agg = Aggregator::new(ChangeRule::default());
    for v in ["a", "b", "c"] {
        agg.ingest(v, 0, &pass(vec![offset(2, 0.15)], vec![]));
    }
    assert!(kinds(&agg).is_empty());

    // a new wall: three vehicles report the same line (within the cluster limits)
    let mut agg = Aggregator::new(ChangeRule::default());
    for (v, s) in ["a", "b", "c"].iter().zip([0.0, 0.05, -0.04]) {
        agg.ingest(v, 0, &pass(vec![], vec![new_wall(s)]));
    }
    let ps = agg.proposals(&|id| map.iter().find(|p| p.id == id).copied());
    assert_eq!(ps.len(), 1);
    assert_eq!(ps[0].kind, ChangeKind::New);
    assert!(ps[0].plane_id >= NEW_ID_BASE);
    let lidar_ins::map::MapOp::Add(p) = ps[0].update.ops[0] else {
        panic!("{:?}", ps[0].update)
    };
    // the wall stands at east ≈ 20 m: the plane's normal is east, d its offset
    assert!(
        (p.normal.y.abs() - 1.0).abs() < 1e-6 && (p.d - 20.0).abs() < 0.05,
        "{p:?}"
    );
}

#[test]
fn proposals_are_idempotent_and_settled_evidence_is_stale() {
    let dir = common::temp_dir("change-idem");
    let mut store = lidar_ins::store::sqlite::SqliteStore::open(&dir.path().join("m.db")).unwrap();
    store.load(&map_file(0, None, planes())).unwrap();
    let mut agg = Aggregator::new(ChangeRule::default());
    for v in ["a", "b", "c"] {
        agg.ingest(v, 0, &pass(vec![missing(3)], vec![]));
    }
    let map = planes();
    let ps = agg.proposals(&|id| map.iter().find(|p| p.id == id).copied());
    let again = agg.proposals(&|id| map.iter().find(|p| p.id == id).copied());
    assert_eq!(
        ps, again,
        "the same evidence proposes the same update (same id)"
    );
    let limits = Limits::default();
    let ack = lidar_ins::store::apply_proposal(&mut store, &ps[0], &limits, 1).unwrap();
    let UpdateAck::Applied { version, .. } = ack.clone() else {
        panic!("{ack:?}")
    };
    // a replica applying the same proposal gets the first answer; nothing applies twice
    let twice = lidar_ins::store::apply_proposal(&mut store, &ps[0], &limits, 2).unwrap();
    assert_eq!(twice, ack);
    assert_eq!(store.history(0).unwrap().len(), 1);
    assert_eq!(store.summary().unwrap().planes, 2);
    let h = &store.history(0).unwrap()[0];
    assert_eq!(h.sender, "fleet-change-detection");
    agg.settle(&ps[0], version);
    // evidence formed against the map before the change no longer counts for that plane
    for v in ["d", "e", "f"] {
        agg.ingest(v, 0, &pass(vec![missing(3)], vec![]));
    }
    assert!(kinds(&agg).is_empty());
}

/// The state is the same whether a change is settled before or after the passes formed
/// against the new map (two replicas hearing them in another order), and for a replica that
/// never took the passes the change made stale (a restart after they were pruned).
#[test]
fn settling_in_any_order_gives_the_same_proposals() {
    let map = planes();
    let plane_of = |id| map.iter().find(|p: &&Plane| p.id == id).copied();
    let before: Vec<(&str, PassEvidence)> = ["a", "b", "c"]
        .iter()
        .zip([0.49, 0.52, 0.50])
        .map(|(v, m)| (*v, pass(vec![offset(2, m)], vec![new_wall(0.0)])))
        .collect();
    let after: Vec<(&str, PassEvidence)> = ["d", "e", "f"]
        .iter()
        .map(|v| {
            (
                *v,
                pass(vec![missing(2)], vec![new_wall(0.02), new_wall(30.0)]),
            )
        })
        .collect();
    let mut first = Aggregator::new(ChangeRule::default());
    before.iter().for_each(|(v, e)| first.ingest(v, 0, e));
    let ps = first.proposals(&plane_of);
    assert_eq!(ps.len(), 2, "{ps:?}");
    let added = match &ps[1].update.ops[0] {
        lidar_ins::map::MapOp::Add(p) => *p,
        op => panic!("{op:?}"),
    };
    let settle = |agg: &mut Aggregator| {
        agg.settle_change(2, 1, None);
        agg.settle_change(added.id, 2, Some(&added));
    };
    settle(&mut first);
    after.iter().for_each(|(v, e)| first.ingest(v, 1, e));
    let mut later = Aggregator::new(ChangeRule::default());
    before
        .iter()
        .chain(&after)
        .enumerate()
        .for_each(|(k, (v, e))| later.ingest(v, if k < 3 { 0 } else { 1 }, e));
    settle(&mut later);
    let mut fresh = Aggregator::new(ChangeRule::default());
    settle(&mut fresh);
    after.iter().for_each(|(v, e)| fresh.ingest(v, 1, e));
    let expected = fresh.proposals(&plane_of);
    // d–f formed their passes against version 1: plane 2 moved then (their "missing" counts),
    // the wall at east 20 m added later (their reports of it are stale); the one at 50 m is new
    assert_eq!(
        expected.iter().map(|p| p.kind).collect::<Vec<_>>(),
        vec![ChangeKind::Removed, ChangeKind::New],
        "{expected:?}"
    );
    assert_eq!(first.proposals(&plane_of), expected);
    assert_eq!(later.proposals(&plane_of), expected);
    // settling the same change again changes nothing
    settle(&mut later);
    assert_eq!(later.proposals(&plane_of), expected);
}

type Server = tokio::task::JoinHandle<anyhow::Result<()>>;

/// A map server on `session` serving `serve`: its telemetry, its stop switch, its task.
fn start_map_server(
    session: &zenoh::Session,
    serve: &lidar_ins::service::map_server::MapServe,
) -> (
    lidar_ins::service::telemetry::Telemetry,
    tokio::sync::watch::Sender<bool>,
    Server,
) {
    let tel = lidar_ins::service::telemetry::Telemetry::new();
    let (stop_tx, stop) = tokio::sync::watch::channel(false);
    let ctx = lidar_ins::service::Ctx {
        session: session.clone(),
        vehicle: lidar_ins::msg::keys::fleet(),
        telemetry: tel.clone(),
        stop,
    };
    let server = tokio::spawn(lidar_ins::service::map_server::run(ctx, serve.clone()));
    (tel, stop_tx, server)
}

/// The map server with changes applied: malformed and unknown-vehicle evidence counted and
/// ignored; three fleet vehicles reporting a plane missing retire it in one update, announced
/// on the notices key; a repeated pass changes nothing more.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_server_applies_what_the_fleet_agrees_on() {
    use lidar_ins::msg::{decode, encode, keys, MapEvidenceMsg, MapNotice};
    use lidar_ins::service::map_server::{ChangeMode, ChangeServe};
    use lidar_ins::service::telemetry::HealthStatus;
    use lidar_ins::service::{open_session, ZenohOpts};
    let dir = common::temp_dir("change-e2e");
    let seed = dir.path().join("map.json");
    lidar_ins::map::store::MapStore::create(&seed, planes()).unwrap();
    let mut serve = lidar_ins::app::run::seeded_store(dir.path(), seed);
    serve.changes = ChangeServe {
        mode: ChangeMode::Apply,
        rule: ChangeRule::default(),
        vehicles: vec!["car-0".into(), "car-1".into(), "car-2".into()],
        review_file: None,
        ..Default::default()
    };
    let port = common::free_port();
    let server_session = open_session(&ZenohOpts {
        listen: vec![format!("tcp/127.0.0.1:{port}")],
        ..Default::default()
    })
    .await
    .unwrap();
    let vehicle_session = open_session(&ZenohOpts {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        ..Default::default()
    })
    .await
    .unwrap();
    let (tel, stop_tx, server) = start_map_server(&server_session, &serve);
    let notices = vehicle_session
        .declare_subscriber(keys::map_notices())
        .await
        .unwrap();
    let t0 = std::time::Instant::now();
    while tel
        .health()
        .get("map-server")
        .is_none_or(|h| h.status != HealthStatus::Ok)
    {
        assert!(t0.elapsed().as_secs() < 20, "map server did not start");
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    // the subscriber's declaration reaches the other session
    tokio::time::sleep(std::time::Duration::from_millis(500)).await;
    // each on the key of the vehicle it names, as the routers' access control admits it
    let put_as = |vehicle: &str, bytes: Vec<u8>| {
        let (s, key) = (
            vehicle_session.clone(),
            keys::map_evidence(&keys::Name::vehicle(vehicle).unwrap()),
        );
        async move { s.put(key, bytes).await.unwrap() }
    };
    let put = |m: &MapEvidenceMsg| put_as(&m.vehicle, encode(m));
    let msg = |vehicle: &str| MapEvidenceMsg {
        vehicle: vehicle.into(),
        pass: 1,
        map_version: 0,
        evidence: pass(vec![missing(2)], vec![]),
    };
    // this schema's version, then a truncated string
    let mut malformed = encode(&0u8);
    malformed.truncate(1);
    malformed.extend([0xff, 0xff]);
    put_as("car-0", malformed).await;
    put(&msg("intruder")).await;
    let mut bad = msg("car-0");
    bad.evidence.planes[0].seen = 99; // seen more often than in view
    put(&bad).await;
    // a fleet vehicle's evidence on another's key: the key, not the body, names the sender
    put_as("car-0", encode(&msg("car-1"))).await;
    for v in ["car-0", "car-1", "car-2"] {
        put(&msg(v)).await;
    }
    let n = tokio::time::timeout(std::time::Duration::from_secs(10), notices.recv_async())
        .await
        .expect("no map notice within 10 s")
        .unwrap();
    let notice: MapNotice = decode(&n.payload().to_bytes()).unwrap();
    assert_eq!(notice.version, 1);
    // the same pass again proposes nothing new
    put(&msg("car-2")).await;
    tokio::time::sleep(std::time::Duration::from_millis(500)).await;
    let metrics = tel.render();
    let count = |result: &str| {
        metrics
            .lines()
            .find_map(|l| {
                l.strip_prefix(&format!("lins_map_evidence_total{{result=\"{result}\"}} "))
            })
            .map(|v| v.parse::<u64>().unwrap())
            .unwrap_or(0)
    };
    assert_eq!(count("malformed"), 1, "{metrics}");
    assert_eq!(count("unknown_vehicle"), 1);
    assert_eq!(count("invalid"), 1);
    assert_eq!(count("sender_mismatch"), 1);
    // the repeated pass is stored once and counted once
    assert_eq!(count("accepted"), 3);
    assert_eq!(count("duplicate"), 1);
    stop_tx.send(true).unwrap();
    server.await.unwrap().unwrap();
    let mut store = serve.store.open().unwrap();
    let history = store.history(0).unwrap();
    assert_eq!(history.len(), 1, "{history:?}");
    assert_eq!(history[0].changes[0].id, 2);
    assert!(history[0].changes[0].after.is_none());
    assert_eq!(history[0].sender, "fleet-change-detection");
    assert_eq!(store.summary().unwrap().planes, 2);
    drop(store);

    // review: the same store, proposals queued in the review file, the map unchanged
    let review = dir.path().join("review.jsonl");
    serve.changes.mode = ChangeMode::Review;
    serve.changes.review_file = Some(review.clone());
    let (tel, stop_tx, server) = start_map_server(&server_session, &serve);
    while tel
        .health()
        .get("map-server")
        .is_none_or(|h| h.status != HealthStatus::Ok)
    {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    tokio::time::sleep(std::time::Duration::from_millis(500)).await;
    for v in ["car-0", "car-1", "car-2"] {
        let mut m = msg(v);
        m.map_version = 1;
        m.evidence = pass(vec![missing(3)], vec![]);
        put(&m).await;
    }
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(&review).map_or(true, |s| s.is_empty()) {
        assert!(t0.elapsed().as_secs() < 10, "nothing queued for review");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    let queued = lidar_ins::app::stages::review_queue(&review).unwrap();
    assert_eq!(queued.len(), 1);
    assert_eq!(
        (queued[0].kind, queued[0].plane_id),
        (ChangeKind::Removed, 3)
    );
    let mut store = serve.store.open().unwrap();
    assert_eq!(store.history(0).unwrap().len(), 1, "review applies nothing");
    assert_eq!(store.summary().unwrap().planes, 2);
    // queued at the tile versions it was proposed against: once the map there has changed, the
    // approval conflicts instead of applying a change judged on another map
    // (the changed tiles within a tile of plane 3: plane 2's, retired at version 1)
    let tile = lidar_ins::map::update::tile_of(&planes()[1]);
    assert_eq!(
        queued[0].update.expected_tiles,
        vec![lidar_ins::map::update::TileVersion { tile, version: 1 }]
    );
    let wait = std::time::Duration::from_secs(5);
    use lidar_ins::service::map_server::send_update;
    let meanwhile = lidar_ins::map::update::MapUpdate {
        id: "meanwhile".into(),
        sender: "test".into(),
        comment: String::new(),
        expected_tiles: queued[0].update.expected_tiles.clone(),
        ops: vec![lidar_ins::map::update::MapOp::Change(Plane {
            sigma_d: 0.05,
            ..planes()[0]
        })],
    };
    let ack = send_update(&vehicle_session, &meanwhile, wait)
        .await
        .unwrap();
    assert!(
        matches!(ack, UpdateAck::Applied { version: 2, .. }),
        "{ack:?}"
    );
    let stale = send_update(&vehicle_session, &queued[0].update, wait)
        .await
        .unwrap();
    assert!(matches!(stale, UpdateAck::Conflict { .. }), "{stale:?}");
    // re-proposed at today's versions, the same change applies
    let fresh = lidar_ins::store::proposal_at_current_tiles(store.as_mut(), &queued[0]).unwrap();
    let fresh = lidar_ins::map::update::MapUpdate {
        id: format!("{}-again", fresh.id),
        ..fresh
    };
    let ack = send_update(&vehicle_session, &fresh, wait).await.unwrap();
    assert!(
        matches!(ack, UpdateAck::Applied { version: 3, .. }),
        "{ack:?}"
    );
    stop_tx.send(true).unwrap();
    server.await.unwrap().unwrap();
    assert_eq!(store.summary().unwrap().planes, 1);
}

/// Fusion publishes its pass's evidence at the end of a log, and it is the evidence the
/// offline replay of the same log gives (the same reports, scan by scan).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fusion_publishes_the_evidence_of_its_pass() {
    use lidar_ins::msg::{decode, keys, MapEvidenceMsg};
    use lidar_ins::replay::{run, Aiding};
    use lidar_ins::service::telemetry::Telemetry;
    use lidar_ins::service::{open_session, run_pipeline, PipelineOpts, ZenohOpts};
    let (h, recs) = common::drive("urban-canyon", 12.0, 11);
    let offline = run(&h, &recs, Aiding::GnssLidar, 100_000_000).unwrap();
    let expected = lidar_ins::app::change_eval::pass_evidence(&h, &offline, Default::default());
    assert!(!expected.planes.is_empty());
    let vehicle = keys::Name::vehicle("evidence-car").unwrap();
    let session = open_session(&ZenohOpts::loopback()).await.unwrap();
    let sub = session
        .declare_subscriber(keys::map_evidence(&vehicle))
        .await
        .unwrap();
    let mut opts = PipelineOpts::paced(1, 300_000_000, 100_000_000);
    opts.fusion.evidence_every_ns = Some(0);
    let tel = Telemetry::new();
    tokio::time::timeout(
        std::time::Duration::from_secs(300),
        run_pipeline(&session, &tel, &vehicle, &h, &recs, &opts),
    )
    .await
    .expect("pipeline timed out")
    .unwrap();
    let s = tokio::time::timeout(std::time::Duration::from_secs(10), sub.recv_async())
        .await
        .expect("no evidence within 10 s")
        .unwrap();
    let msg: MapEvidenceMsg = decode(&s.payload().to_bytes()).unwrap();
    assert_eq!((msg.vehicle.as_str(), msg.pass), ("evidence-car", 1));
    let counts = |e: &PassEvidence| -> Vec<(u32, u32, u32)> {
        e.planes
            .iter()
            .map(|p| (p.plane_id, p.in_view, p.seen))
            .collect()
    };
    assert_eq!(counts(&msg.evidence), counts(&expected));
    for (a, b) in msg.evidence.planes.iter().zip(&expected.planes) {
        let (x, y) = (a.offset.map(|o| o.m), b.offset.map(|o| o.m));
        assert!(
            x.zip(y).is_none_or(|(x, y)| (x - y).abs() < 1e-6),
            "{a:?} vs {b:?}"
        );
    }
    assert_eq!(msg.evidence.new_walls.len(), expected.new_walls.len());
    session.close().await.unwrap();
}
