//! Change detection's evidence in the map store: the same store suite on SQLite (a real file)
//! and PostgreSQL (a real server: `source tests/services.sh` exports `LIDAR_INS_PG`; without it
//! the PostgreSQL cases skip unless `LIDAR_INS_REQUIRE_PG` is set), then map servers over real
//! Zenoh sessions (loopback, scouting off): one killed with SIGKILL midway through the passes a
//! proposal needs, and two replicas over one PostgreSQL database.

#[macro_use]
mod common;
use common::{postgres_config, sqlite_config};

use lidar_ins::map::change::{pass_id, Offset, PassEvidence, PlaneEvidence};
use lidar_ins::map::Plane;
use lidar_ins::store::{MapBackend, Pass, StoreConfig};
use std::time::{Duration, Instant};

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

/// A pass that had plane `id` in clear view 20 times and never saw it.
fn missing(id: u32) -> PassEvidence {
    PassEvidence {
        planes: vec![PlaneEvidence {
            plane_id: id,
            in_view: 20,
            seen: 0,
            offset: None,
        }],
        new_walls: vec![],
    }
}

/// A pass of `n` planes, each measured 0.1 m off (the size of a pass through a street).
fn street_pass(n: u32) -> PassEvidence {
    PassEvidence {
        planes: (1..=n)
            .map(|id| PlaneEvidence {
                plane_id: id,
                in_view: 40,
                seen: 38,
                offset: Some(Offset {
                    m: 0.1,
                    sigma_m: 0.03,
                    scans: 38,
                }),
            })
            .collect(),
        new_walls: vec![],
    }
}

fn stored(vehicle: &str, pass: u64, map_version: u64, ev: PassEvidence, time_ns: i64) -> Pass {
    Pass {
        id: pass_id(vehicle, pass, map_version, &ev),
        vehicle: vehicle.into(),
        map_version,
        time_ns,
        evidence: ev,
    }
}

/// The numbers of the stored passes, in order.
fn numbers(s: &mut dyn MapBackend) -> Vec<u64> {
    s.passes(0, 1000)
        .unwrap()
        .passes
        .iter()
        .map(|p| p.0)
        .collect()
}

fn ids_of(s: &mut dyn MapBackend, after: u64) -> Vec<(u64, String)> {
    let page = s.passes(after, 1000).unwrap();
    page.passes.into_iter().map(|(n, p)| (n, p.id)).collect()
}

fn passes_are_stored_once_in_order(cfg: &StoreConfig) {
    let mut s = cfg.open().unwrap();
    let a = stored("car-0", 1, 0, missing(2), 10);
    let b = stored("car-1", 1, 0, street_pass(30), 20);
    let c = stored("car-0", 2, 0, missing(2), 30);
    assert_ne!(a.id, c.id, "the vehicle's next pass is another pass");
    assert_eq!(s.add_pass(&a).unwrap(), Some(1));
    assert_eq!(s.add_pass(&b).unwrap(), Some(2));
    assert_eq!(
        s.add_pass(&a).unwrap(),
        None,
        "a pass delivered twice is stored once"
    );
    assert_eq!(s.add_pass(&c).unwrap(), Some(3));
    // a vehicle whose fusion restarted counts its passes from 1 again: other content, other id
    let restarted = stored("car-0", 1, 0, missing(3), 40);
    assert_ne!(restarted.id, a.id);
    assert_eq!(s.add_pass(&restarted).unwrap(), Some(4));
    let page = s.passes(0, 1000).unwrap();
    assert_eq!(page.horizon, 0);
    let got: Vec<Pass> = page.passes.iter().map(|(_, p)| p.clone()).collect();
    assert_eq!(got, vec![a, b, c, restarted], "stored as given, in order");
    assert_eq!(
        ids_of(s.as_mut(), 2),
        ids_of(s.as_mut(), 0)[2..].to_vec(),
        "after a number: the rest"
    );
    let one = s.passes(1, 1).unwrap();
    assert_eq!(one.passes.len(), 1);
    assert_eq!(one.passes[0].0, 2);
    drop(s);
    // another connection (a restarted server, another replica) reads the same
    let mut again = cfg.open().unwrap();
    assert_eq!(again.passes(0, 1000).unwrap().passes, page.passes);
}

fn pruning_bounds_the_passes(cfg: &StoreConfig) {
    let mut s = cfg.open().unwrap();
    for (k, t) in [100, 200, 300].into_iter().enumerate() {
        let p = stored("car-0", k as u64 + 1, 0, missing(2), t);
        assert_eq!(s.add_pass(&p).unwrap(), Some(k as u64 + 1));
    }
    assert_eq!(s.prune_passes(50).unwrap(), 0, "nothing that old");
    assert_eq!(s.prune_passes(250).unwrap(), 2);
    let page = s.passes(0, 1000).unwrap();
    assert_eq!(page.horizon, 2);
    assert_eq!(
        page.passes.iter().map(|(n, _)| *n).collect::<Vec<_>>(),
        vec![3]
    );
    assert_eq!(
        s.prune_passes(250).unwrap(),
        2,
        "pruning again changes nothing"
    );
    // every pass pruned: numbers still go on from the newest ever given
    assert_eq!(s.prune_passes(1000).unwrap(), 3);
    assert!(s.passes(0, 1000).unwrap().passes.is_empty());
    let later = stored("car-1", 1, 0, missing(2), 2000);
    assert_eq!(s.add_pass(&later).unwrap(), Some(4));
    assert_eq!(s.passes(0, 1000).unwrap().horizon, 3);
}

/// Writers on their own connections storing the same passes at once: each stored once, the
/// numbers 1..=n without a gap, and a reader meanwhile only ever sees a prefix of them.
fn concurrent_replicas_store_each_pass_once(cfg: &StoreConfig) {
    const N: u64 = 40;
    cfg.open().unwrap(); // the schema, before the writers race
    let writer = |cfg: StoreConfig| {
        std::thread::spawn(move || {
            let mut s = cfg.open().unwrap();
            (1..=N)
                .filter(|k| {
                    let p = stored(&format!("car-{}", k % 4), *k, 0, missing(2), *k as i64);
                    s.add_pass(&p).unwrap().is_some()
                })
                .count()
        })
    };
    let reader = {
        let cfg = cfg.clone();
        std::thread::spawn(move || {
            let mut s = cfg.open().unwrap();
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(60) {
                let n = numbers(&mut *s);
                assert_eq!(n, (1..=n.len() as u64).collect::<Vec<_>>(), "a prefix");
                if n.len() as u64 == N {
                    return;
                }
            }
            panic!("the writers did not finish");
        })
    };
    let (a, b) = (writer(cfg.clone()), writer(cfg.clone()));
    let stored_by = a.join().unwrap() + b.join().unwrap();
    reader.join().unwrap();
    assert_eq!(stored_by as u64, N, "each pass stored by one writer");
    assert_eq!(
        numbers(&mut *cfg.open().unwrap()),
        (1..=N).collect::<Vec<_>>()
    );
}

/// A store made before passes were kept (no `passes` tables) gains them when opened.
fn an_older_store_gains_the_passes_tables(cfg: &StoreConfig) {
    let mut s = cfg.open().unwrap();
    s.load(&lidar_ins::store::map_file(0, None, planes()))
        .unwrap();
    drop(s);
    let drop_tables = "DROP TABLE passes; DROP TABLE pass_horizon;";
    match cfg {
        StoreConfig::Sqlite { path } => rusqlite::Connection::open(path)
            .unwrap()
            .execute_batch(drop_tables)
            .unwrap(),
        StoreConfig::Postgres { url } => ::postgres::Client::connect(url, ::postgres::NoTls)
            .unwrap()
            .batch_execute(drop_tables)
            .unwrap(),
    }
    let mut s = cfg.open().unwrap();
    assert_eq!(s.summary().unwrap().planes, 3, "the map is kept");
    let p = stored("car-0", 1, 0, missing(2), 1);
    assert_eq!(s.add_pass(&p).unwrap(), Some(1));
}

/// The cost of storing one pass (committed, durable) and of reading it back, as measured here:
/// printed, not asserted (`--nocapture` shows it).
fn cost_of_storing_a_pass(cfg: &StoreConfig) {
    let mut s = cfg.open().unwrap();
    for (planes, n) in [(1u32, 200u64), (200, 200)] {
        let passes: Vec<Pass> = (0..n)
            .map(|k| {
                stored(
                    "car-0",
                    1_000 * planes as u64 + k,
                    0,
                    street_pass(planes),
                    0,
                )
            })
            .collect();
        let after = s
            .passes(0, 100_000)
            .unwrap()
            .passes
            .last()
            .map_or(0, |p| p.0);
        let t0 = Instant::now();
        for p in &passes {
            assert!(s.add_pass(p).unwrap().is_some());
        }
        let add = t0.elapsed() / n as u32;
        let t0 = Instant::now();
        let back = s.passes(after, 100_000).unwrap();
        let read = t0.elapsed() / n as u32;
        assert_eq!(back.passes.len() as u64, n);
        let backend = match cfg {
            StoreConfig::Sqlite { .. } => "sqlite",
            StoreConfig::Postgres { .. } => "postgres",
        };
        eprintln!(
            "{backend}: a pass of {planes} planes: stored in {:.0} µs, read back in {:.0} µs \
             (mean of {n})",
            add.as_secs_f64() * 1e6,
            read.as_secs_f64() * 1e6
        );
    }
}

on_both_backends!(
    passes_are_stored_once_in_order,
    pruning_bounds_the_passes,
    concurrent_replicas_store_each_pass_once,
    an_older_store_gains_the_passes_tables,
    cost_of_storing_a_pass,
    a_killed_map_server_keeps_the_passes_it_heard,
);

// ---- map servers -------------------------------------------------------------------------

/// The vehicles of the fleet (the rule's default needs 3 of them).
const FLEET: [&str; 3] = ["car-0", "car-1", "car-2"];

fn evidence_msg(vehicle: &str, pass: u64) -> lidar_ins::msg::MapEvidenceMsg {
    lidar_ins::msg::MapEvidenceMsg {
        vehicle: vehicle.into(),
        pass,
        map_version: 0,
        evidence: missing(2),
    }
}

async fn put(session: &zenoh::Session, m: &lidar_ins::msg::MapEvidenceMsg) {
    use lidar_ins::msg::{encode, keys};
    let key = keys::map_evidence(&keys::Name::vehicle(&m.vehicle).unwrap());
    session.put(key, encode(m)).await.unwrap();
}

fn history_len(cfg: &StoreConfig) -> usize {
    blocking(|| cfg.open().unwrap().history(0).unwrap().len())
}

/// Run a synchronous store call from an async test (the PostgreSQL client blocks on a runtime
/// of its own, which tokio allows only off its workers).
fn blocking<T>(f: impl FnOnce() -> T) -> T {
    tokio::task::block_in_place(f)
}

/// Wait until `f` holds (polled every 50 ms), at most `secs`; whether it did.
async fn eventually(secs: u64, mut f: impl FnMut() -> bool) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(secs) {
        if f() {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    f()
}

/// `lins_map_evidence_total{result}` of the server whose /metrics is at `addr` (0 if absent).
fn evidence_count(addr: &str, result: &str) -> u64 {
    use std::io::{Read, Write};
    let Ok(mut c) = std::net::TcpStream::connect(addr) else {
        return 0;
    };
    let _ = write!(c, "GET /metrics HTTP/1.0\r\nHost: {addr}\r\n\r\n");
    let mut body = String::new();
    let _ = c.read_to_string(&mut body);
    let line = format!("lins_map_evidence_total{{result=\"{result}\"}} ");
    body.lines()
        .find_map(|l| l.strip_prefix(&line))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// A map-server process (`LIDAR_INS_MAP_SERVER_BIN`, default this build's) serving `store`
/// with changes applied, listening on `port`, /metrics on `metrics`.
struct ServerProc(std::process::Child);

impl ServerProc {
    fn start(dir: &std::path::Path, store: &StoreConfig, port: u16, metrics: &str) -> ServerProc {
        let cfg = dir.join("map-server.toml");
        let store_toml = match store {
            StoreConfig::Sqlite { path } => {
                format!("backend = \"sqlite\"\npath = \"{}\"", path.display())
            }
            StoreConfig::Postgres { url } => format!("backend = \"postgres\"\nurl = \"{url}\""),
        };
        let seed = dir.join("map.json");
        if !seed.exists() {
            lidar_ins::map::store::MapStore::create(&seed, planes()).unwrap();
        }
        let text = format!(
            "metrics = \"{metrics}\"\n[zenoh]\nmode = \"peer\"\nlisten = [\"tcp/127.0.0.1:{port}\"]\n\
             [map_server]\nseed = \"{}\"\nchanges = \"apply\"\nfleet_vehicles = {FLEET:?}\n\
             [map_server.store]\n{store_toml}\n",
            seed.display()
        );
        std::fs::write(&cfg, text).unwrap();
        let bin = std::env::var_os("LIDAR_INS_MAP_SERVER_BIN")
            .unwrap_or_else(|| env!("CARGO_BIN_EXE_lidar-ins").into());
        let log = std::fs::File::create(dir.join("map-server.log")).unwrap();
        let child = std::process::Command::new(bin)
            .args(["map-server", "--config"])
            .arg(&cfg)
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .unwrap();
        ServerProc(child)
    }

    /// SIGKILL: no chance to flush or close anything.
    fn kill(&mut self) {
        self.0.kill().unwrap();
        self.0.wait().unwrap();
    }
}

impl Drop for ServerProc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Put `m` until the server at `metrics` has counted one more accepted pass (a put before the
/// server's subscription reached this session is not delivered; a repeated one is a duplicate).
async fn deliver(session: &zenoh::Session, metrics: &str, m: &lidar_ins::msg::MapEvidenceMsg) {
    let before = evidence_count(metrics, "accepted");
    for _ in 0..40 {
        put(session, m).await;
        if eventually(1, || evidence_count(metrics, "accepted") > before).await {
            return;
        }
    }
    panic!("the map server never took {}'s pass {}", m.vehicle, m.pass);
}

/// A map server killed (SIGKILL) after hearing k = 2 of the 3 passes the rule needs, then
/// restarted: it proposes (retires the plane, one history entry) after the one remaining pass,
/// where a server holding the evidence in memory only would need 3 again. Prints how many
/// passes it needed after the restart.
fn a_killed_map_server_keeps_the_passes_it_heard(cfg: &StoreConfig) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(killed_and_restarted(cfg));
}

async fn killed_and_restarted(cfg: &StoreConfig) {
    use lidar_ins::service::{open_session, ZenohOpts};
    let dir = common::temp_dir("evidence-kill");
    let (port, metrics) = (
        common::free_port(),
        format!("127.0.0.1:{}", common::free_port()),
    );
    let mut server = ServerProc::start(dir.path(), cfg, port, &metrics);
    let session = open_session(&ZenohOpts {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        ..Default::default()
    })
    .await
    .unwrap();
    for v in &FLEET[..2] {
        deliver(&session, &metrics, &evidence_msg(v, 1)).await;
    }
    assert_eq!(history_len(cfg), 0, "two vehicles are not enough");
    server.kill();
    let _server = ServerProc::start(dir.path(), cfg, port, &metrics);
    // after the restart: car-2's pass, then the others' next passes, until the change applies
    let after = [("car-2", 1), ("car-0", 2), ("car-1", 2), ("car-2", 2)];
    let mut needed = None;
    for (k, (v, pass)) in after.iter().enumerate() {
        deliver(&session, &metrics, &evidence_msg(v, *pass)).await;
        if eventually(3, || history_len(cfg) > 0).await {
            needed = Some(k + 1);
            break;
        }
    }
    eprintln!("passes needed after the restart: {needed:?} (k = 2 of N = 3 heard before)");
    assert_eq!(
        needed,
        Some(1),
        "the restarted server kept the 2 passes it heard"
    );
    // the same pass again: a duplicate, nothing more applied
    let before = evidence_count(&metrics, "duplicate");
    put(&session, &evidence_msg("car-2", 1)).await;
    assert!(eventually(10, || evidence_count(&metrics, "duplicate") > before).await);
    blocking(|| {
        let mut store = cfg.open().unwrap();
        let h = store.history(0).unwrap();
        assert_eq!(h.len(), 1, "{h:?}");
        assert_eq!((h[0].changes[0].id, h[0].changes[0].after), (2, None));
        assert_eq!(store.passes(0, 100).unwrap().passes.len(), 3);
    });
    session.close().await.unwrap();
}

type Server = tokio::task::JoinHandle<anyhow::Result<()>>;

/// A map server replica on its own session connected to `port`, serving `serve`.
async fn replica(
    port: u16,
    serve: &lidar_ins::service::map_server::MapServe,
) -> (
    lidar_ins::service::telemetry::Telemetry,
    tokio::sync::watch::Sender<bool>,
    Server,
) {
    use lidar_ins::service::{open_session, ZenohOpts};
    let session = open_session(&ZenohOpts {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        ..Default::default()
    })
    .await
    .unwrap();
    let tel = lidar_ins::service::telemetry::Telemetry::new();
    let (stop_tx, stop) = tokio::sync::watch::channel(false);
    let ctx = lidar_ins::service::Ctx {
        session,
        vehicle: lidar_ins::msg::keys::fleet(),
        telemetry: tel.clone(),
        stop,
    };
    let server = tokio::spawn(lidar_ins::service::map_server::run(ctx, serve.clone()));
    (tel, stop_tx, server)
}

fn count(tel: &lidar_ins::service::telemetry::Telemetry, metric: &str, result: &str) -> u64 {
    let line = format!("{metric}{{result=\"{result}\"}} ");
    tel.render()
        .lines()
        .find_map(|l| l.strip_prefix(&line))
        .map_or(0, |v| v.parse().unwrap())
}

/// Two replicas over one PostgreSQL database, both hearing every pass: each pass stored once
/// (one replica stores it, the other finds it stored), the change applied once (one history
/// entry); then a second change, seen against the new map, is applied once too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_replicas_over_one_postgres_apply_a_proposal_once() {
    use lidar_ins::service::map_server::{ChangeMode, ChangeServe, MapServe};
    use lidar_ins::service::telemetry::HealthStatus;
    use lidar_ins::service::{open_session, ZenohOpts};
    // the store's client is synchronous: off the async workers (`blocking`)
    let Some(store) = blocking(|| postgres_config("replicas")) else {
        return;
    };
    let dir = common::temp_dir("evidence-replicas");
    let seed = dir.path().join("map.json");
    lidar_ins::map::store::MapStore::create(&seed, planes()).unwrap();
    let serve = MapServe {
        store: store.clone(),
        seed: Some(seed),
        limits: Default::default(),
        changes: ChangeServe {
            mode: ChangeMode::Apply,
            vehicles: FLEET.iter().map(|v| v.to_string()).collect(),
            ..Default::default()
        },
    };
    let port = common::free_port();
    let vehicles = open_session(&ZenohOpts {
        listen: vec![format!("tcp/127.0.0.1:{port}")],
        ..Default::default()
    })
    .await
    .unwrap();
    let (tel_a, stop_a, a) = replica(port, &serve).await;
    let (tel_b, stop_b, b) = replica(port, &serve).await;
    for tel in [&tel_a, &tel_b] {
        let up = || {
            tel.health()
                .get("map-server")
                .is_some_and(|h| h.status == HealthStatus::Ok)
        };
        assert!(eventually(20, up).await, "a replica did not start");
    }
    // both replicas' subscriptions reach the vehicles' session
    tokio::time::sleep(Duration::from_millis(1000)).await;
    type Tel = lidar_ins::service::telemetry::Telemetry;
    let seen = |t: &Tel| {
        count(t, "lins_map_evidence_total", "accepted")
            + count(t, "lins_map_evidence_total", "duplicate")
    };
    let (ta, tb) = (&tel_a, &tel_b);
    let heard = move |n: u64| move || seen(ta) >= n && seen(tb) >= n;
    for (k, v) in FLEET.iter().enumerate() {
        put(&vehicles, &evidence_msg(v, 1)).await;
        assert!(
            eventually(10, heard(k as u64 + 1)).await,
            "{v}'s pass not heard by both"
        );
    }
    assert!(eventually(10, || history_len(&store) == 1).await);
    let accepted = |t: &Tel| count(t, "lins_map_evidence_total", "accepted");
    let duplicate = |t: &Tel| count(t, "lins_map_evidence_total", "duplicate");
    assert_eq!(
        accepted(&tel_a) + accepted(&tel_b),
        3,
        "each pass stored once"
    );
    assert_eq!(duplicate(&tel_a) + duplicate(&tel_b), 3);
    // a second change seen against the new map (version 1): plane 3 missing
    for (k, v) in FLEET.iter().enumerate() {
        let mut m = evidence_msg(v, 3);
        (m.map_version, m.evidence) = (1, missing(3));
        put(&vehicles, &m).await;
        assert!(eventually(10, heard(k as u64 + 4)).await);
    }
    assert!(eventually(10, || history_len(&store) == 2).await);
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let applied = |t: &Tel| count(t, "lins_map_updates_total", "applied");
    blocking(|| {
        let mut s = store.open().unwrap();
        let h = s.history(0).unwrap();
        assert_eq!(h.len(), 2, "each change applied once: {h:?}");
        assert_eq!(
            h.iter().map(|e| e.changes[0].id).collect::<Vec<_>>(),
            vec![2, 3]
        );
        assert_eq!(s.summary().unwrap().planes, 1);
        assert_eq!(s.passes(0, 100).unwrap().passes.len(), 6);
    });
    eprintln!(
        "replica a: {} stored, {} duplicates, {} applied acks; replica b: {} stored, {} \
         duplicates, {} applied acks",
        accepted(&tel_a),
        duplicate(&tel_a),
        applied(&tel_a),
        accepted(&tel_b),
        duplicate(&tel_b),
        applied(&tel_b)
    );
    for (stop, server) in [(stop_a, a), (stop_b, b)] {
        stop.send(true).unwrap();
        server.await.unwrap().unwrap();
    }
}
