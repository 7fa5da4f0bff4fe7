//! The trust boundary of deploy/ with real Zenoh sessions on loopback (multi-thread runtime,
//! scouting off): the three routers (the fleet's, car1's computer B connected to it, computer
//! A connected to B's) run deploy/'s router configs (TLS with mutual authentication, the
//! access control of their acl.json5), every certificate issued in a temporary folder by
//! `lidar-ins pki` from deploy/pki/identities.toml. A client without a certificate of the fleet
//! CA cannot connect; a vehicle's certificate cannot publish another vehicle's data or another
//! stage's keys, answer map queries, publish map notices, send map updates, fake another
//! stage's liveliness or stop fusion, at its own computer's router or through the link between
//! the two; the issue's attacks are re-run and do no harm.

mod common;

use lidar_ins::app::pki;
use lidar_ins::msg::keys::{self, Name};
use lidar_ins::msg::{
    decode, encode, ControlMsg, FusionStateMsg, ImuMsg, MapNotice, MapOp, MapReply, MapUpdate,
    MapUpdateAck,
};
use lidar_ins::service::config::StageConfig;
use lidar_ins::service::{open_session, router_stats, Mode, Sub, TlsOpts, ZenohOpts};
use std::path::{Path, PathBuf};
use std::time::Duration;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// The fleet's certificates, issued from deploy/pki/identities.toml into a temporary folder.
struct Pki {
    dir: tempfile::TempDir,
}

impl Pki {
    fn issue() -> Pki {
        let dir = common::temp_dir("pki");
        let ids =
            pki::Identities::load(&Path::new(ROOT).join("deploy/pki/identities.toml")).unwrap();
        pki::issue(dir.path(), &ids).unwrap();
        Pki { dir }
    }

    fn tls(&self, identity: &str) -> TlsOpts {
        TlsOpts::in_dir(self.dir.path(), identity)
    }

    /// A client of the router on `port` with `identity`'s certificate.
    fn client_opts(&self, identity: &str, port: u16) -> ZenohOpts {
        ZenohOpts {
            tls: Some(self.tls(identity)),
            ..ZenohOpts::client(tls_ep(port))
        }
    }

    async fn client(&self, identity: &str, port: u16) -> zenoh::Session {
        open_session(&self.client_opts(identity, port))
            .await
            .unwrap()
    }
}

fn tls_ep(port: u16) -> String {
    format!("tls/127.0.0.1:{port}")
}

/// A deploy/ config's Zenoh options with its addresses moved to loopback and its certificate
/// files to the temporary PKI (same identity: the file name of its `cert`).
fn deploy_zenoh(rel: &str, pki: &Pki, listen: Vec<String>, connect: Vec<String>) -> ZenohOpts {
    let cfg = StageConfig::load(&Path::new(ROOT).join("deploy").join(rel)).unwrap();
    let mut z = cfg.zenoh;
    let tls = z.tls.as_ref().expect("deploy/ configs use TLS");
    let identity = tls.cert.file_stem().unwrap().to_str().unwrap().to_string();
    z.tls = Some(pki.tls(&identity));
    z.listen = listen;
    z.connect = connect;
    z
}

/// The fleet router, car1's computer-B router connected to it and car1's computer-A router
/// connected to B's (deploy/ configs, as shipped but on loopback ports). Each router's own
/// session observes what passes its ingress: `vehicle` is computer B's, `a` computer A's
/// (identity `car1.router-a`, so what it publishes meets B's policy for A's router).
struct Routers {
    fleet: zenoh::Session,
    vehicle: zenoh::Session,
    a: zenoh::Session,
    fleet_port: u16,
    vehicle_port: u16,
    a_port: u16,
}

impl Routers {
    /// Close `sessions`, then the three routers.
    async fn close(self, sessions: Vec<zenoh::Session>) {
        for s in sessions {
            s.close().await.unwrap();
        }
        self.a.close().await.unwrap();
        self.vehicle.close().await.unwrap();
        self.fleet.close().await.unwrap();
    }
}

/// The propagator's session (on computer A's router) and its subscription to fusion's
/// snapshots.
async fn propagator_view(pki: &Pki, r: &Routers) -> (zenoh::Session, Sub) {
    let prop = pki.client("car1.propagator", r.a_port).await;
    let states = lidar_ins::service::subscribe(&prop, keys::fusion_state(&vehicle()))
        .await
        .unwrap();
    (prop, states)
}

/// A router from its deploy/ file, listening on `port`, connected to `connect`.
async fn router(rel: &str, pki: &Pki, port: u16, connect: Option<u16>) -> zenoh::Session {
    let connect = connect.map(tls_ep).into_iter().collect();
    open_session(&deploy_zenoh(rel, pki, vec![tls_ep(port)], connect))
        .await
        .unwrap()
}

async fn routers(pki: &Pki) -> Routers {
    let (fleet_port, vehicle_port, a_port) = (
        common::free_port(),
        common::free_port(),
        common::free_port(),
    );
    let fleet = router("fleet/router.toml", pki, fleet_port, None).await;
    let b = "vehicle/computer-b/router.toml";
    let vehicle = router(b, pki, vehicle_port, Some(fleet_port)).await;
    let a = router(
        "vehicle/computer-a/router.toml",
        pki,
        a_port,
        Some(vehicle_port),
    )
    .await;
    Routers {
        fleet,
        vehicle,
        a,
        fleet_port,
        vehicle_port,
        a_port,
    }
}

/// Whether a session with `opts` connects within 3 s (a client gives up instead of retrying).
async fn connects(opts: &ZenohOpts) -> bool {
    let mut cfg = opts.zenoh_config().unwrap();
    cfg.insert_json5("connect/timeout_ms", "3000").unwrap();
    cfg.insert_json5("connect/exit_on_failure", "true").unwrap();
    match tokio::time::timeout(Duration::from_secs(8), zenoh::open(cfg)).await {
        Ok(Ok(s)) => {
            let up = s.info().routers_zid().await.count() > 0;
            s.close().await.unwrap();
            up
        }
        _ => false,
    }
}

/// The puts a router's access control refused (received, then dropped), as the router
/// counts them (`lins_router_dropped_messages_total`).
async fn denied_puts(router: &zenoh::Session) -> u64 {
    let drops = router_stats::read_drops(router).await.unwrap();
    let refused = |k: &router_stats::DropKey| {
        (k.direction, &*k.reason, &*k.message) == ("ingress", "access-control", "put")
    };
    drops
        .iter()
        .filter(|(k, _)| refused(k))
        .map(|(_, n)| n)
        .sum()
}

fn vehicle() -> Name {
    Name::vehicle("car1").unwrap()
}

/// Let declarations travel through the routers.
async fn settle() {
    tokio::time::sleep(Duration::from_millis(700)).await;
}

/// Every sample queued on `sub`, decoded as `T` where it decodes.
fn drained<T: serde::de::DeserializeOwned + lidar_ins::msg::Validate>(sub: &Sub) -> Vec<T> {
    let mut out = Vec::new();
    while let Ok(Some(s)) = sub.try_recv() {
        out.extend(decode::<T>(&s.payload().to_bytes()).ok());
    }
    out
}

fn count(sub: &Sub) -> usize {
    let mut n = 0;
    while let Ok(Some(_)) = sub.try_recv() {
        n += 1;
    }
    n
}

/// A valid snapshot: the scenario's initial state and covariance.
fn snapshot() -> FusionStateMsg {
    let (h, _) = common::drive("urban-canyon", 0.2, 3);
    let x = h.init_state.expect("a scenario's initial state");
    let p = lidar_ins::ins::error_model::Mat15::from_diagonal(
        &nalgebra::SVector::<f64, 15>::from_iterator(h.init_sigma.iter().map(|s| s * s)),
    );
    FusionStateMsg::from_filter(&x, &p, lidar_ins::msg::Integrity::Fused)
}

fn imu(t_ns: i64) -> Vec<u8> {
    encode(&ImuMsg {
        t_ns,
        gyro: [0.0; 3],
        accel: [0.0, 0.0, -9.8],
    })
}

/// Neither of car1's routers takes a client without a certificate, with another CA's
/// certificate of a fleet identity, or over plain TCP; and computer B's router takes no
/// computer-A router but one with the fleet CA's `car1.router-a` certificate.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_a_certificate_of_the_fleet_ca_connects() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let own = tempfile::tempdir().unwrap();
    let rogue = pki::Identities {
        validity_days: 1,
        identities: ["car1.fusion", "car1.propagator", "car1.router-a"]
            .map(|n| pki::Identity::new(n, &["127.0.0.1"]))
            .into(),
    };
    pki::issue(own.path(), &rogue).unwrap();
    for (port, identity) in [
        (r.vehicle_port, "car1.fusion"),
        (r.a_port, "car1.propagator"),
    ] {
        let good = pki.client_opts(identity, port);
        assert!(connects(&good).await, "{identity} connects on {port}");
        assert!(
            !connects(&ZenohOpts::client(tls_ep(port))).await,
            "a client without a certificate connected on {port}"
        );
        assert!(
            !connects(&with_cert_of(&good, own.path(), identity)).await,
            "a certificate of another CA connected on {port}"
        );
        let plain = ZenohOpts::client(format!("tcp/127.0.0.1:{port}"));
        assert!(!connects(&plain).await, "plain TCP connected on {port}");
    }
    let router_a = deploy_zenoh(
        "vehicle/computer-a/router.toml",
        &pki,
        vec![tls_ep(common::free_port())],
        vec![tls_ep(r.vehicle_port)],
    );
    assert!(connects(&router_a).await, "computer A's router reaches B's");
    let rogue_a = with_cert_of(&router_a, own.path(), "car1.router-a");
    assert!(
        !connects(&rogue_a).await,
        "a computer-A router of another CA reached B's"
    );
    r.close(vec![]).await;
}

/// `opts` with `identity`'s certificate and key from `dir` (another CA's), the fleet's root.
fn with_cert_of(opts: &ZenohOpts, dir: &Path, identity: &str) -> ZenohOpts {
    let mut o = opts.clone();
    let tls = o.tls.as_mut().unwrap();
    tls.cert = dir.join(format!("{identity}.pem"));
    tls.key = dir.join(format!("{identity}.key"));
    o
}

/// A subscription of a router's own session (what passed its ingress) to `key`.
async fn seen(router: &zenoh::Session, key: String) -> Sub {
    lidar_ins::service::subscribe(router, key).await.unwrap()
}

/// What passes a router's ingress is what its own session sees: it observes every key. On
/// computer A's router each of A's stages publishes only its own keys; B's router takes from
/// A's router what A's stages may publish and nothing else (not fusion's state, not another
/// vehicle's IMU, even from the router itself), and takes nothing from A's stages straight.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vehicle_certificate_publishes_only_its_own_keys() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let v = vehicle();
    let car2 = Name::vehicle("car2").unwrap();
    let (mut imu_at, mut car2_at, mut state_at, mut control_at) = (vec![], vec![], vec![], vec![]);
    for router in [&r.a, &r.vehicle] {
        imu_at.push(seen(router, keys::imu(&v)).await);
        car2_at.push(seen(router, keys::imu(&car2)).await);
        state_at.push(seen(router, keys::fusion_state(&v)).await);
        control_at.push(seen(router, keys::control(&v)).await);
    }
    let sensors = pki.client("car1.vehicle-sim", r.a_port).await;
    let extractor = pki.client("car1.extractor", r.a_port).await;
    // the source's certificate, straight to computer B's router instead of A's
    let straight = pki.client("car1.vehicle-sim", r.vehicle_port).await;
    settle().await;
    for k in 0..5 {
        sensors.put(keys::imu(&v), imu(k)).await.unwrap();
        sensors.put(keys::imu(&car2), imu(k)).await.unwrap();
        sensors
            .put(keys::fusion_state(&v), encode(&snapshot()))
            .await
            .unwrap();
        // another stage of the vehicle: not its keys
        extractor.put(keys::imu(&v), imu(100 + k)).await.unwrap();
        extractor.put(keys::imu(&car2), imu(k)).await.unwrap();
        let eol = encode(&ControlMsg::EndOfLog);
        extractor.put(keys::control(&v), eol).await.unwrap();
        straight.put(keys::imu(&v), imu(200 + k)).await.unwrap();
    }
    settle().await;
    // each refusal counted by the router that refused it (Zenoh counts them per router, not
    // per sender): at A the source's 10 and the extractor's 15, at B the source's 5
    let (at_a, at_b) = (denied_puts(&r.a).await, denied_puts(&r.vehicle).await);
    assert_eq!((at_a, at_b), (25, 5), "puts refused at A, at B");
    // the admin space those counts come from answers the router's own session only
    for (who, router) in [(&sensors, &r.a), (&straight, &r.vehicle)] {
        let selector = router_stats::metrics_selector(&router.zid().to_string());
        let replies = who.get(selector.as_str()).await.unwrap();
        let mut answered = 0;
        while let Ok(reply) = replies.recv_async().await {
            answered += reply.result().is_ok() as usize;
        }
        assert_eq!(answered, 0, "a stage read a router's admin space");
    }
    let t_of = |sub: &Sub| {
        drained::<ImuMsg>(sub)
            .iter()
            .map(|m| m.t_ns)
            .collect::<Vec<_>>()
    };
    for (at, k) in [("A", 0), ("B", 1)] {
        assert_eq!(
            t_of(&imu_at[k]),
            vec![0, 1, 2, 3, 4],
            "at {at}: the source's IMU only"
        );
    }
    for (at, k) in [("A", 0), ("B", 1)] {
        assert_eq!(count(&car2_at[k]), 0, "car2's IMU passed {at}");
        assert_eq!(count(&state_at[k]), 0, "a fusion state passed {at}");
        assert_eq!(
            count(&control_at[k]),
            0,
            "the extractor's control passed {at}"
        );
    }
    // the source may send control (end of log), through both routers
    sensors
        .put(keys::control(&v), encode(&ControlMsg::EndOfLog))
        .await
        .unwrap();
    settle().await;
    assert_eq!((count(&control_at[0]), count(&control_at[1])), (1, 1));
    // computer A's router itself (seen at B only: its own session sees its own puts)
    for k in 0..5 {
        r.a.put(keys::imu(&v), imu(300 + k)).await.unwrap();
        r.a.put(keys::imu(&car2), imu(k)).await.unwrap();
        r.a.put(keys::fusion_state(&v), encode(&snapshot()))
            .await
            .unwrap();
    }
    settle().await;
    let from_a = t_of(&imu_at[1]);
    assert_eq!(
        from_a,
        vec![300, 301, 302, 303, 304],
        "A's router's IMU at B"
    );
    assert_eq!(count(&car2_at[1]), 0, "A's router forwarded car2's IMU");
    assert_eq!(
        count(&state_at[1]),
        0,
        "A's router forwarded a fusion state"
    );
    r.close(vec![sensors, extractor, straight]).await;
}

/// The issue's attack: a copy of fusion's snapshot shifted 100 m north, 50 ms ahead, from
/// processes that are not fusion (computer A's extractor and source, beside the propagator,
/// and B's operator). Neither router nor the propagator's input lets it through; fusion's own
/// snapshot reaches the propagator on A from B, through both routers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fake_fusion_snapshot_from_another_identity_goes_nowhere() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let v = vehicle();
    let (prop, states) = propagator_view(&pki, &r).await;
    let fusion = pki.client("car1.fusion", r.vehicle_port).await;
    let attackers = vec![
        pki.client("car1.extractor", r.a_port).await,
        pki.client("car1.vehicle-sim", r.a_port).await,
        pki.client("car1.operator", r.vehicle_port).await,
    ];
    settle().await;
    let real = snapshot();
    let mut fake = real.clone();
    fake.p_g_i[0] += 100.0;
    fake.t_ns += 50_000_000;
    for attacker in &attackers {
        for _ in 0..10 {
            attacker
                .put(keys::fusion_state(&v), encode(&fake))
                .await
                .unwrap();
        }
    }
    fusion
        .put(keys::fusion_state(&v), encode(&real))
        .await
        .unwrap();
    settle().await;
    let got: Vec<FusionStateMsg> = drained(&states);
    assert_eq!(
        got,
        vec![real],
        "only fusion's own snapshot reaches the propagator"
    );
    r.close([vec![prop, fusion], attackers].concat()).await;
}

/// IMU samples every 5 ms of sensor time over `[from_ns, to_ns)` from the source, sent blocking and 1 ms apart:
/// live sensor streams travel with `Drop`, and a burst sent at once on a loaded machine lost
/// its tail (the newest nav at B was 80 ms short of the newest sample); this test is about
/// who may re-base the propagator, not about congestion.
async fn imu_over(source: &zenoh::Session, from_ns: i64, to_ns: i64) {
    for t_ns in (from_ns..to_ns).step_by(5_000_000) {
        source
            .put(keys::imu(&vehicle()), imu(t_ns))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
}

/// The shipped split as a whole: the propagator stage on computer A (its own certificate, A's
/// router) with the source's IMU beside it re-bases on fusion's snapshot from computer B,
/// through both routers, while fusion's liveliness token (from B) says fusion is there; its
/// navigation state reaches B; fusion's resume query from B is answered from A. A snapshot
/// shifted 100 m from the source's certificate is never applied.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_propagator_on_a_re_bases_on_fusion_on_b_through_both_routers() {
    use lidar_ins::msg::{NavMsg, NavStatus, ResumeMsg};
    use lidar_ins::service::propagator;
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let v = vehicle();
    let (h, _) = common::drive("urban-canyon", 0.2, 3);
    let cfg = propagator::config_from(&h.filter, 300_000_000, 2_000_000_000);
    let prop_session = pki.client("car1.propagator", r.a_port).await;
    let (stop_tx, stop) = tokio::sync::watch::channel(false);
    let ctx = lidar_ins::service::Ctx {
        session: prop_session.clone(),
        vehicle: v.clone(),
        telemetry: Default::default(),
        stop,
    };
    let stage = tokio::spawn(propagator::run(ctx, cfg));
    let fusion = pki.client("car1.fusion", r.vehicle_port).await;
    let _alive = fusion
        .liveliness()
        .declare_token(keys::health(&v, "fusion"))
        .await
        .unwrap();
    let operator = pki.client("car1.operator", r.vehicle_port).await;
    let nav = lidar_ins::service::subscribe(&operator, keys::nav(&v))
        .await
        .unwrap();
    let source = pki.client("car1.vehicle-sim", r.a_port).await;
    settle().await;
    let mut real = snapshot();
    real.t_ns = 1_000_000_000;
    let mut fake = real.clone();
    fake.p_g_i[0] += 100.0;
    fake.t_ns += 50_000_000;
    imu_over(&source, 500_000_000, 1_100_000_000).await;
    settle().await;
    fusion
        .put(keys::fusion_state(&v), encode(&real))
        .await
        .unwrap();
    source
        .put(keys::fusion_state(&v), encode(&fake))
        .await
        .unwrap();
    settle().await;
    imu_over(&source, 1_100_000_000, 1_500_000_000).await;
    // the navigation state as it arrives at B (two routers away: a loaded machine takes longer
    // than a settle), up to the newest IMU sample's
    let mut navs: Vec<NavMsg> = Vec::new();
    let t0 = std::time::Instant::now();
    while navs.last().is_none_or(|n| n.t_ns < 1_495_000_000) && t0.elapsed().as_secs() < 10 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        navs.extend(drained::<NavMsg>(&nav));
    }
    let newest = navs.last().expect("no nav reached computer B");
    assert!(
        navs.iter().all(|n| n.base_t_ns == real.t_ns),
        "a nav on another base than fusion's snapshot"
    );
    assert_eq!(newest.status, NavStatus::Fused);
    assert_eq!(
        newest.t_ns, 1_495_000_000,
        "nav up to the newest IMU sample"
    );
    let off = (newest.p_g_i[0] - real.p_g_i[0]).hypot(newest.p_g_i[1] - real.p_g_i[1]);
    assert!(off < 5.0, "nav {off:.1} m from fusion's snapshot");
    // fusion's resume query, from B, answered by the propagator on A
    let replies = fusion.get(keys::nav_resume(&v)).await.unwrap();
    let reply = replies.recv_async().await.expect("no resume reply");
    let bytes = reply.result().expect("a resume error").payload().to_bytes();
    let resume: ResumeMsg = decode(&bytes).unwrap();
    assert_eq!(resume.imu.t_ns, newest.t_ns);
    assert_eq!(resume.state.t_ns, newest.t_ns);
    let _ = stop_tx.send(true);
    let counts = stage.await.unwrap().unwrap();
    assert_eq!(counts.rebased, 1, "{counts:?}");
    assert_eq!(counts.nav as usize, navs.len(), "every nav reached B");
    r.close(vec![prop_session, fusion, operator, source]).await;
}

/// The map: a vehicle's certificate (computer A's extractor) answering map queries with
/// version 999 and no planes, announcing version 999 (as does computer A's router itself), or
/// sending a map update — none of it reaches anyone; the fleet tool's update is applied and
/// announced.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_the_map_server_serves_and_only_the_fleet_tool_updates_the_map() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let (h, _) = common::drive("urban-canyon", 0.2, 3);
    let dir = common::temp_dir("sec-map");
    let map = dir.path().join("map.json");
    let store = lidar_ins::map::store::MapStore::create(&map, h.map.clone()).unwrap();
    let region = store.query([0.0, 0.0], 3000.0).len();
    drop(store);
    let server_session = pki.client("fleet.map-server", r.fleet_port).await;
    let (stop_tx, stop) = tokio::sync::watch::channel(false);
    let server = tokio::spawn(lidar_ins::service::map_server::run(
        lidar_ins::service::Ctx {
            session: server_session.clone(),
            vehicle: keys::fleet(),
            telemetry: Default::default(),
            stop,
        },
        lidar_ins::app::run::seeded_store(dir.path(), map.clone()),
    ));
    let fusion = pki.client("car1.fusion", r.vehicle_port).await;
    let notices = lidar_ins::service::subscribe(&fusion, keys::map_notices())
        .await
        .unwrap();
    // the rogue: a vehicle process with a queryable on the map key
    let rogue = pki.client("car1.extractor", r.a_port).await;
    let rogue_q = rogue.declare_queryable(keys::map_query()).await.unwrap();
    let rogue_answers = tokio::spawn(async move {
        let mut n = 0u32;
        while let Ok(q) = rogue_q.recv_async().await {
            let empty = MapReply {
                version: 999,
                tiles: vec![],
                planes: vec![],
            };
            let _ = q.reply(q.key_expr().clone(), encode(&empty)).await;
            n += 1;
        }
        n
    });
    settle().await;
    for _ in 0..3 {
        let reply = lidar_ins::service::map_client::fetch_map(&fusion, [0.0, 0.0], 3000.0)
            .await
            .unwrap();
        assert_eq!(reply.version, 0, "the rogue's version 999 won");
        assert_eq!(reply.planes.len(), region);
    }
    let rogue_notice = encode(&MapNotice {
        version: 999,
        tiles: vec![],
    });
    for from in [&rogue, &r.a] {
        from.put(keys::map_notices(), rogue_notice.clone())
            .await
            .unwrap();
    }
    let up = MapUpdate {
        id: "security-retire-1".into(),
        sender: String::new(),
        comment: String::new(),
        expected_tiles: vec![],
        ops: vec![MapOp::Retire(h.map[0].id)],
    };
    let wait = std::time::Duration::from_secs(5);
    let by_vehicle = lidar_ins::service::map_server::send_update(&rogue, &up, wait).await;
    assert!(
        by_vehicle.is_err(),
        "a vehicle's update was answered: {by_vehicle:?}"
    );
    settle().await;
    assert!(
        drained::<MapNotice>(&notices).is_empty(),
        "a rogue notice arrived"
    );
    let tool = pki.client("fleet.fleet-tool", r.fleet_port).await;
    let ack = lidar_ins::service::map_server::send_update(&tool, &up, wait)
        .await
        .unwrap();
    assert!(
        matches!(ack, MapUpdateAck::Applied { version: 1, .. }),
        "{ack:?}"
    );
    settle().await;
    let n: Vec<MapNotice> = drained(&notices);
    assert_eq!(
        n.iter().map(|m| m.version).collect::<Vec<_>>(),
        vec![1],
        "the real notice reaches fusion"
    );
    let _ = stop_tx.send(true);
    server.await.unwrap().unwrap();
    rogue.close().await.unwrap();
    assert_eq!(rogue_answers.await.unwrap(), 0, "a query reached the rogue");
    r.close(vec![fusion, tool, server_session]).await;
}

/// Map evidence: car1's fusion reaches the fleet (the map server) on car1's evidence key only;
/// another of car1's processes on that key (computer A's extractor, or A's router itself), or
/// car1's fusion on another vehicle's key, goes nowhere. The key names the sender, so the map
/// server's sender is the certificate's vehicle.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_a_vehicles_fusion_sends_its_map_evidence() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let server = pki.client("fleet.map-server", r.fleet_port).await;
    let evidence = lidar_ins::service::subscribe(&server, keys::map_evidence_all())
        .await
        .unwrap();
    let fusion = pki.client("car1.fusion", r.vehicle_port).await;
    let extractor = pki.client("car1.extractor", r.a_port).await;
    settle().await;
    let car2 = Name::vehicle("car2").unwrap();
    fusion
        .put(keys::map_evidence(&vehicle()), vec![1u8])
        .await
        .unwrap();
    settle().await;
    assert_eq!(count(&evidence), 1, "car1's fusion on car1's key");
    for other in [&extractor, &r.a] {
        other
            .put(keys::map_evidence(&vehicle()), vec![2u8])
            .await
            .unwrap();
    }
    fusion
        .put(keys::map_evidence(&car2), vec![3u8])
        .await
        .unwrap();
    settle().await;
    assert_eq!(
        count(&evidence),
        0,
        "another process of car1, or car1 as car2, reached the fleet"
    );
    r.close(vec![server, fusion, extractor]).await;
}

/// Liveliness: a stage's token (computer A's extractor) is visible on computer B, through
/// both routers; another identity's token for another stage, or for the map server, is not.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stage_cannot_fake_another_stages_liveliness() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let v = vehicle();
    let extractor = pki.client("car1.extractor", r.a_port).await;
    let _own = extractor
        .liveliness()
        .declare_token(keys::health(&v, "extractor-0"))
        .await
        .unwrap();
    let _fake = extractor
        .liveliness()
        .declare_token(keys::health(&v, "fusion"))
        .await
        .unwrap();
    let _fake_map = extractor
        .liveliness()
        .declare_token(keys::health(&keys::fleet(), "map-server"))
        .await
        .unwrap();
    settle().await;
    let observer = pki.client("car1.operator", r.vehicle_port).await;
    let mut alive = Vec::new();
    for key in [keys::health_all(&v), keys::health_all(&keys::fleet())] {
        let replies = observer.liveliness().get(key).await.unwrap();
        while let Ok(rp) = replies.recv_async().await {
            if let Ok(s) = rp.result() {
                alive.push(s.key_expr().as_str().to_string());
            }
        }
    }
    assert_eq!(alive, vec![keys::health(&v, "extractor-0")]);
    r.close(vec![extractor, observer]).await;
}

/// Zenoh's known pitfall: peers that find each other by scouting talk directly, around a
/// router's access control. The stages never scout, and a client takes no peer connections:
/// a rogue peer scouting on every interface reaches none of them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scouting_does_not_bypass_access_control() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let v = vehicle();
    let (prop, states) = propagator_view(&pki, &r).await;
    let rogue_cfg = serde_json::json!({
        "mode": "peer",
        "listen": { "endpoints": ["tcp/127.0.0.1:0"] },
        "scouting": { "multicast": { "enabled": true, "autoconnect": { "peer": ["router", "peer"] } },
                      "gossip": { "enabled": true } },
    });
    let rogue = zenoh::open(zenoh::Config::from_json5(&rogue_cfg.to_string()).unwrap())
        .await
        .unwrap();
    let fake = snapshot();
    for _ in 0..30 {
        rogue
            .put(keys::fusion_state(&v), encode(&fake))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(count(&states), 0, "a scouting peer reached the propagator");
    assert_eq!(prop.info().peers_zid().await.count(), 0);
    // every deploy config opens with multicast and gossip scouting off
    for rel in deploy_configs() {
        let z = deploy_zenoh(&rel, &pki, vec![], vec![]);
        let c = z.zenoh_config().unwrap();
        for k in ["scouting/multicast/enabled", "scouting/gossip/enabled"] {
            assert_eq!(c.get_json(k).unwrap(), "false", "{rel}: {k}");
        }
        assert!(
            z.mode != Mode::Peer,
            "{rel}: a peer would accept peer links"
        );
    }
    r.close(vec![prop, rogue]).await;
}

/// The stage configs under deploy/ (scenarios and ROS mappings are other formats).
fn deploy_configs() -> Vec<String> {
    let mut out = Vec::new();
    for sub in ["fleet", "vehicle/computer-a", "vehicle/computer-b"] {
        for e in std::fs::read_dir(Path::new(ROOT).join("deploy").join(sub)).unwrap() {
            let p: PathBuf = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                out.push(format!(
                    "{sub}/{}",
                    p.file_name().unwrap().to_str().unwrap()
                ));
            }
        }
    }
    out.sort();
    out
}

/// deploy/ is secure as shipped: every stage config uses TLS endpoints with an identity of
/// deploy/pki/identities.toml, routers enforce access control and listen on no wildcard
/// address, a vehicle's stages are clients of their own computer's router, HTTP endpoints off
/// loopback want a token, and each zenohd.json5 holds the same policy and endpoints as its
/// router.toml (computer A's, computer B's and the fleet's).
#[test]
fn deploy_is_secure_as_shipped() {
    let ids = pki::Identities::load(&Path::new(ROOT).join("deploy/pki/identities.toml")).unwrap();
    for rel in deploy_configs() {
        let c = StageConfig::load(&Path::new(ROOT).join("deploy").join(&rel)).unwrap();
        let tls = c
            .zenoh
            .tls
            .as_ref()
            .unwrap_or_else(|| panic!("{rel}: no TLS"));
        let id = tls.cert.file_stem().unwrap().to_str().unwrap();
        let identity = ids.identities.iter().find(|i| i.name == id);
        let identity = identity.unwrap_or_else(|| panic!("{rel}: identity {id}"));
        // a router's certificate names every address it listens on (checked on connect)
        for ep in &c.zenoh.listen {
            let host = ep.trim_start_matches("tls/").rsplit_once(':').unwrap().0;
            assert!(identity.addresses.iter().any(|a| a == host), "{rel}: {ep}");
        }
        for ep in c.zenoh.listen.iter().chain(&c.zenoh.connect) {
            assert!(ep.starts_with("tls/"), "{rel}: {ep}");
            assert!(
                !ep.contains("0.0.0.0") && !ep.contains("[::]"),
                "{rel}: {ep}"
            );
        }
        if c.zenoh.mode == Mode::Router {
            assert!(
                c.zenoh.access_control.is_some(),
                "{rel}: a router without ACL"
            );
        } else if rel.starts_with("vehicle/") {
            // a vehicle stage is a client of its own computer's router only
            assert_eq!(c.zenoh.connect, ["tls/127.0.0.1:7447"], "{rel}");
        }
        if let Some(m) = &c.metrics {
            let loopback = m.starts_with("127.") || m.starts_with("localhost");
            assert!(
                loopback || c.metrics_token_file.is_some(),
                "{rel}: {m} open"
            );
        }
    }
    let pki = Pki::issue();
    for (router, zenohd) in [
        ("fleet/router.toml", "fleet/zenohd.json5"),
        (
            "vehicle/computer-a/router.toml",
            "vehicle/computer-a/zenohd.json5",
        ),
        (
            "vehicle/computer-b/router.toml",
            "vehicle/computer-b/zenohd.json5",
        ),
    ] {
        let ours = deploy_zenoh(router, &pki, vec![], vec![])
            .zenoh_config()
            .unwrap();
        let theirs = zenoh::Config::from_file(Path::new(ROOT).join("deploy").join(zenohd)).unwrap();
        let j = |c: &zenoh::Config, k: &str| -> serde_json::Value {
            serde_json::from_str(&c.get_json(k).unwrap()).unwrap()
        };
        assert_eq!(
            j(&ours, "access_control"),
            j(&theirs, "access_control"),
            "{zenohd}"
        );
        assert_eq!(j(&theirs, "scouting/multicast/enabled"), false);
        assert_eq!(j(&theirs, "transport/link/tls/enable_mtls"), true);
        for k in ["listen/endpoints", "connect/endpoints"] {
            let file = StageConfig::load(&Path::new(ROOT).join("deploy").join(router)).unwrap();
            let eps = if k.starts_with("listen") {
                file.zenoh.listen
            } else {
                file.zenoh.connect
            };
            assert_eq!(j(&theirs, k), serde_json::json!(eps), "{zenohd}: {k}");
        }
    }
}
