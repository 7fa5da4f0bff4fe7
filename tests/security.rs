//! The trust boundary of deploy/ with real Zenoh sessions on loopback (multi-thread runtime,
//! scouting off): the routers run deploy/'s router configs (TLS with mutual authentication,
//! the access control of deploy/*/acl.json5), every certificate issued in a temporary folder by
//! `lidar-ins pki` from deploy/pki/identities.toml. A client without a certificate of the fleet
//! CA cannot connect; a vehicle's certificate cannot publish another vehicle's data or another
//! stage's keys, answer map queries, publish map notices, send map updates, fake another
//! stage's liveliness or stop fusion; the issue's attacks are re-run and do no harm.

mod common;

use lidar_ins::app::pki;
use lidar_ins::msg::keys::{self, Name};
use lidar_ins::msg::{
    decode, encode, ControlMsg, FusionStateMsg, ImuMsg, MapNotice, MapOp, MapReply, MapUpdate,
    MapUpdateAck,
};
use lidar_ins::service::config::StageConfig;
use lidar_ins::service::{open_session, Mode, Sub, TlsOpts, ZenohOpts};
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

/// The fleet router and car1's router (deploy/ configs), connected; `(fleet, vehicle)` ports.
struct Routers {
    fleet: zenoh::Session,
    vehicle: zenoh::Session,
    fleet_port: u16,
    vehicle_port: u16,
}

impl Routers {
    /// Close `sessions`, then both routers.
    async fn close(self, sessions: Vec<zenoh::Session>) {
        for s in sessions {
            s.close().await.unwrap();
        }
        self.vehicle.close().await.unwrap();
        self.fleet.close().await.unwrap();
    }
}

/// The propagator's session and its subscription to fusion's snapshots.
async fn propagator_view(pki: &Pki, r: &Routers) -> (zenoh::Session, Sub) {
    let prop = pki.client("car1.propagator", r.vehicle_port).await;
    let states = lidar_ins::service::subscribe(&prop, keys::fusion_state(&vehicle()))
        .await
        .unwrap();
    (prop, states)
}

async fn routers(pki: &Pki) -> Routers {
    let (fleet_port, vehicle_port) = (common::free_port(), common::free_port());
    let fleet = open_session(&deploy_zenoh(
        "fleet/router.toml",
        pki,
        vec![tls_ep(fleet_port)],
        vec![],
    ))
    .await
    .unwrap();
    let vehicle = open_session(&deploy_zenoh(
        "vehicle/computer-b/router.toml",
        pki,
        vec![tls_ep(vehicle_port)],
        vec![tls_ep(fleet_port)],
    ))
    .await
    .unwrap();
    Routers {
        fleet,
        vehicle,
        fleet_port,
        vehicle_port,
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_a_certificate_of_the_fleet_ca_connects() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let good = pki.client_opts("car1.fusion", r.vehicle_port);
    assert!(connects(&good).await, "a fleet certificate connects");
    // no certificate at all
    let none = ZenohOpts::client(tls_ep(r.vehicle_port));
    assert!(
        !connects(&none).await,
        "a client without a certificate connected"
    );
    let mut other_ca = good.clone();
    let tls = other_ca.tls.as_mut().unwrap();
    let own = tempfile::tempdir().unwrap();
    let rogue = pki::Identities {
        validity_days: 1,
        identities: vec![pki::Identity::new("car1.fusion", &[])],
    };
    pki::issue(own.path(), &rogue).unwrap();
    // a certificate of the same common name from another CA
    tls.cert = own.path().join("car1.fusion.pem");
    tls.key = own.path().join("car1.fusion.key");
    assert!(
        !connects(&other_ca).await,
        "a certificate of another CA connected"
    );
    // plain TCP to the TLS port
    assert!(
        !connects(&ZenohOpts::client(format!(
            "tcp/127.0.0.1:{}",
            r.vehicle_port
        )))
        .await
    );
    r.close(vec![]).await;
}

/// What passes the vehicle router's ingress is what its own session sees: it observes every key.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vehicle_certificate_publishes_only_its_own_keys() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let v = vehicle();
    let car2 = Name::vehicle("car2").unwrap();
    let seen_imu = lidar_ins::service::subscribe(&r.vehicle, keys::imu(&v))
        .await
        .unwrap();
    let seen_car2 = lidar_ins::service::subscribe(&r.vehicle, keys::imu(&car2))
        .await
        .unwrap();
    let seen_state = lidar_ins::service::subscribe(&r.vehicle, keys::fusion_state(&v))
        .await
        .unwrap();
    let seen_control = lidar_ins::service::subscribe(&r.vehicle, keys::control(&v))
        .await
        .unwrap();
    let sensors = pki.client("car1.vehicle-sim", r.vehicle_port).await;
    let extractor = pki.client("car1.extractor", r.vehicle_port).await;
    settle().await;
    for k in 0..5 {
        sensors.put(keys::imu(&v), imu(k)).await.unwrap();
        // another stage of the vehicle: not its keys
        extractor.put(keys::imu(&v), imu(100 + k)).await.unwrap();
        extractor.put(keys::imu(&car2), imu(k)).await.unwrap();
        sensors.put(keys::imu(&car2), imu(k)).await.unwrap();
        extractor
            .put(keys::control(&v), encode(&ControlMsg::EndOfLog))
            .await
            .unwrap();
    }
    settle().await;
    let got: Vec<ImuMsg> = drained(&seen_imu);
    assert_eq!(got.len(), 5, "the source's IMU passes");
    assert!(
        got.iter().all(|m| m.t_ns < 100),
        "the extractor's IMU passed"
    );
    assert_eq!(
        count(&seen_car2),
        0,
        "car1's certificates published car2's IMU"
    );
    assert_eq!(
        count(&seen_control),
        0,
        "the extractor sent a control message"
    );
    // the source may send control (end of log)
    sensors
        .put(keys::control(&v), encode(&ControlMsg::EndOfLog))
        .await
        .unwrap();
    settle().await;
    assert_eq!(count(&seen_control), 1);
    assert_eq!(count(&seen_state), 0);
    r.close(vec![sensors, extractor]).await;
}

/// The issue's attack: a copy of fusion's snapshot shifted 100 m north, 50 ms ahead, from a
/// process that is not fusion. Neither the router nor the propagator's input lets it through.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fake_fusion_snapshot_from_another_identity_goes_nowhere() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let v = vehicle();
    let (prop, states) = propagator_view(&pki, &r).await;
    let fusion = pki.client("car1.fusion", r.vehicle_port).await;
    let attacker = pki.client("car1.extractor", r.vehicle_port).await;
    settle().await;
    let real = snapshot();
    let mut fake = real.clone();
    fake.p_g_i[0] += 100.0;
    fake.t_ns += 50_000_000;
    for _ in 0..10 {
        attacker
            .put(keys::fusion_state(&v), encode(&fake))
            .await
            .unwrap();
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
    r.close(vec![prop, fusion, attacker]).await;
}

/// The map: a vehicle's certificate answering map queries with version 999 and no planes,
/// announcing version 999, or sending a map update — none of it reaches anyone; the fleet
/// tool's update is applied and announced.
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
    let rogue = pki.client("car1.extractor", r.vehicle_port).await;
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
    rogue
        .put(
            keys::map_notices(),
            encode(&MapNotice {
                version: 999,
                tiles: vec![],
            }),
        )
        .await
        .unwrap();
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
/// another of car1's processes on that key, or car1's fusion on another vehicle's key, goes
/// nowhere. The key names the sender, so the map server's sender is the certificate's vehicle.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_a_vehicles_fusion_sends_its_map_evidence() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let server = pki.client("fleet.map-server", r.fleet_port).await;
    let evidence = lidar_ins::service::subscribe(&server, keys::map_evidence_all())
        .await
        .unwrap();
    let fusion = pki.client("car1.fusion", r.vehicle_port).await;
    let extractor = pki.client("car1.extractor", r.vehicle_port).await;
    settle().await;
    let car2 = Name::vehicle("car2").unwrap();
    fusion
        .put(keys::map_evidence(&vehicle()), vec![1u8])
        .await
        .unwrap();
    settle().await;
    assert_eq!(count(&evidence), 1, "car1's fusion on car1's key");
    extractor
        .put(keys::map_evidence(&vehicle()), vec![2u8])
        .await
        .unwrap();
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

/// Liveliness: a stage's token is visible; another identity's token for it is not.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stage_cannot_fake_another_stages_liveliness() {
    let pki = Pki::issue();
    let r = routers(&pki).await;
    let v = vehicle();
    let extractor = pki.client("car1.extractor", r.vehicle_port).await;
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
/// address, HTTP endpoints off loopback want a token, and each zenohd.json5 holds the same
/// policy as its router.toml.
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
        assert!(
            ids.identities.iter().any(|i| i.name == id),
            "{rel}: identity {id}"
        );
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
    }
}
