//! The deploy/ layout run as separate processes on loopback: three Zenoh routers (the fleet's
//! and the vehicle's computers B and A, A's connected to B's), the map server, fusion (B), the
//! propagator, extractor processes and the simulated vehicle (A), each started from its
//! deploy/ config file with its addresses moved to loopback by flags. The same log gives the
//! same trajectory as offline (every aid of the shipped fusion config, wheel speed and NHC
//! included) with 1 and 3 extractor processes; killed stages come back; the map server keeps
//! an acknowledged update across a kill; a fleet partitioned off (its own network namespace,
//! the veth cable pulled) leaves the vehicle navigating, and the update it missed arrives when
//! the cable is back; the vehicle's computers A and B partitioned (B in a namespace, A's
//! router linked to it over the veth) leave the propagator dead-reckoning and `degraded`, and
//! fusion resumes after. The namespace tests need root and say so when skipped.

mod common;

use lidar_ins::log::{Header, Record};
use lidar_ins::msg::keys::{self, Name};
use lidar_ins::msg::{decode, FusionStateMsg, MapOp, MapUpdate, MapUpdateAck, NavMsg};
use lidar_ins::replay::{run, Aiding, Row};
use lidar_ins::service::{open_session, subscribe, ZenohOpts};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_lidar-ins");
const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// A stage process, killed when dropped.
struct Proc {
    name: String,
    child: Child,
}

impl Proc {
    fn start(dir: &Path, name: &str, args: &[&str]) -> Proc {
        Proc::start_in(None, dir, name, args)
    }

    /// In network namespace `netns` (`ip netns exec` execs the binary: the pid is the stage's).
    fn start_in(netns: Option<&NetNs>, dir: &Path, name: &str, args: &[&str]) -> Proc {
        let log = std::fs::File::create(dir.join(format!("{name}.log"))).unwrap();
        let mut cmd = match netns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", &ns.name, BIN]);
                c
            }
            None => Command::new(BIN),
        };
        let child = cmd
            .args(args)
            .current_dir(ROOT)
            .env("RUST_LOG", "info,zenoh=warn,zenoh::net::routing::hat=error")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap();
        Proc {
            name: name.into(),
            child,
        }
    }

    /// SIGKILL: no chance to clean up.
    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    fn wait(&mut self, timeout: Duration) -> bool {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if let Some(st) = self.child.try_wait().unwrap() {
                assert!(st.success(), "{} failed: {st}", self.name);
                return true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

fn tcp(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// deploy/'s config `rel` without its security settings (TLS identity, access control, metrics
/// token), whose files a test machine lacks: this test runs the data path of the layout over
/// plain loopback TCP (the flags move every endpoint there); tests/security.rs runs the same
/// files' security with certificates it issues.
fn cfg(rel: &str) -> String {
    // Under cargo's per-target scratch folder, not the system's: a static is never dropped,
    // so a temporary folder would outlive every run.
    static PLAIN: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    let dir = PLAIN.get_or_init(|| {
        let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("deploy-plain");
        let _ = std::fs::remove_dir_all(&d);
        for f in [
            "fleet/router.toml",
            "fleet/map-server.toml",
            "vehicle/computer-a/router.toml",
            "vehicle/computer-a/extractor.toml",
            "vehicle/computer-a/vehicle-sim.toml",
            "vehicle/computer-a/propagator.toml",
            "vehicle/computer-b/router.toml",
            "vehicle/computer-b/fusion.toml",
        ] {
            let text = std::fs::read_to_string(format!("{ROOT}/deploy/{f}")).unwrap();
            let mut v: toml::Table = toml::from_str(&text).unwrap();
            v.remove("metrics_token_file");
            if let Some(z) = v.get_mut("zenoh").and_then(|z| z.as_table_mut()) {
                z.remove("tls");
                z.remove("access_control");
            }
            let out = d.join(f);
            std::fs::create_dir_all(out.parent().unwrap()).unwrap();
            std::fs::write(out, toml::to_string(&v).unwrap()).unwrap();
        }
        d
    });
    dir.join(rel).display().to_string()
}

struct Layout {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    log: PathBuf,
    map: PathBuf,
    fleet_port: u16,
    /// Computer B's router.
    vehicle_port: u16,
    /// Computer A's router.
    a_port: u16,
    header: Header,
    records: Vec<Record>,
}

fn layout(tag: &str, duration_s: f64) -> Layout {
    layout_of(tag, common::drive("urban-canyon", duration_s, 11))
}

/// A layout over the drive `(header, records)`: its log and its map written to a temporary
/// folder, free ports for the routers.
fn layout_of(tag: &str, (header, records): (Header, Vec<Record>)) -> Layout {
    let tmp = common::temp_dir(&format!("deploy-{tag}"));
    let dir = tmp.path().to_path_buf();
    let log = dir.join("drive.jsonl");
    common::write_log(&log, &header, &records);
    let map = dir.join("map.json");
    lidar_ins::map::store::MapStore::create(&map, header.map.clone()).unwrap();
    Layout {
        _tmp: tmp,
        dir,
        log,
        map,
        fleet_port: common::free_port(),
        vehicle_port: common::free_port(),
        a_port: common::free_port(),
        header,
        records,
    }
}

/// With `LIDAR_INS_KEEP_LOGS=DIR`, the stages' logs are copied there when the layout ends
/// (a failed run's evidence; the temporary directory itself is removed).
impl Drop for Layout {
    fn drop(&mut self) {
        let Some(keep) = std::env::var_os("LIDAR_INS_KEEP_LOGS") else {
            return;
        };
        let keep = Path::new(&keep);
        let _ = std::fs::create_dir_all(keep);
        for e in std::fs::read_dir(&self.dir).into_iter().flatten().flatten() {
            if e.path().extension().is_some_and(|x| x == "log") {
                let _ = std::fs::copy(e.path(), keep.join(e.file_name()));
            }
        }
    }
}

impl Layout {
    /// The fleet's router and the vehicle's two, on loopback.
    fn routers(&self) -> Vec<Proc> {
        let f = tcp(self.fleet_port);
        let fleet = self.fleet_router(None, &[&f]);
        let [b, a] = self.vehicle_routers(None, &f);
        vec![fleet, b, a]
    }

    /// The fleet's router (in `netns`, if given), listening on `listen`.
    fn fleet_router(&self, netns: Option<&NetNs>, listen: &[&str]) -> Proc {
        let file = cfg("fleet/router.toml");
        let mut args = vec!["router", "--config", &file, "--metrics", "127.0.0.1:0"];
        for ep in listen {
            args.extend(["--listen", ep]);
        }
        let p = Proc::start_in(netns, &self.dir, "router-fleet", &args);
        std::thread::sleep(Duration::from_millis(300));
        p
    }

    /// The vehicle's routers: computer B's (in `b_netns` if given, there listening on the
    /// veth's address too) connected to the fleet at `fleet`, and computer A's, here on
    /// loopback, connected to B's (over the veth if B is in a namespace).
    fn vehicle_routers(&self, b_netns: Option<&NetNs>, fleet: &str) -> [Proc; 2] {
        let b_local = tcp(self.vehicle_port);
        let b_ep = match b_netns {
            Some(ns) => format!("tcp/{}:{}", ns.there_ip, self.vehicle_port),
            None => b_local.clone(),
        };
        let mut listen = vec![b_local.as_str()];
        if b_netns.is_some() {
            listen.insert(0, &b_ep);
        }
        let b = self.router_in(b_netns, Computer::B, &listen, fleet);
        std::thread::sleep(Duration::from_millis(300));
        let a = self.router_in(None, Computer::A, &[&tcp(self.a_port)], &b_ep);
        std::thread::sleep(Duration::from_millis(300));
        [b, a]
    }

    /// A vehicle router from `computer`'s file (in `netns`, if given), listening on `listen`,
    /// connected to `connect`; its log is `router-a.log` or `router-b.log`.
    fn router_in(
        &self,
        netns: Option<&NetNs>,
        computer: Computer,
        listen: &[&str],
        connect: &str,
    ) -> Proc {
        let file = cfg(&format!("vehicle/{}/router.toml", computer.dir()));
        let mut args = vec!["router", "--config", &file, "--connect", connect];
        for ep in listen {
            args.extend(["--listen", ep]);
        }
        args.extend(["--metrics", "127.0.0.1:0"]);
        Proc::start_in(netns, &self.dir, computer.router_name(), &args)
    }

    fn map_server(&self) -> Proc {
        self.map_server_in(None, &tcp(self.fleet_port))
    }

    /// The map server (in `netns`, if given) on the fleet router at `fleet`.
    fn map_server_in(&self, netns: Option<&NetNs>, fleet: &str) -> Proc {
        let file = cfg("fleet/map-server.toml");
        let map = self.map.to_str().unwrap();
        let args = [
            "map-server",
            "--config",
            &file,
            "--connect",
            fleet,
            "--file",
            map,
        ];
        let args = [&args[..], &["--metrics", "127.0.0.1:0"]].concat();
        Proc::start_in(netns, &self.dir, "map-server", &args)
    }

    /// A vehicle stage from its deploy/ file, on its computer's router (A's for the files of
    /// deploy/vehicle/computer-a/, B's for the others), described by the log.
    fn stage(&self, name: &str, file: &str, vehicle: &str, extra: &[&str]) -> Proc {
        let port = match Computer::of(file) {
            Computer::A => self.a_port,
            Computer::B => self.vehicle_port,
        };
        self.stage_in(None, &tcp(port), name, file, vehicle, extra)
    }

    /// A vehicle stage (in `netns`, if given) on the router at `router`.
    fn stage_in(
        &self,
        netns: Option<&NetNs>,
        router: &str,
        name: &str,
        file: &str,
        vehicle: &str,
        extra: &[&str],
    ) -> Proc {
        let v = router;
        let log = self.log.to_str().unwrap();
        let stage = name.split('-').next().unwrap();
        let stage = if stage == "vehicle" {
            "vehicle-sim"
        } else {
            stage
        };
        let mut args = vec![
            stage,
            "--config",
            file,
            "--connect",
            v,
            "--log",
            log,
            "--vehicle",
            vehicle,
        ];
        if !extra.contains(&"--metrics") {
            args.extend(["--metrics", "127.0.0.1:0"]);
        }
        args.extend_from_slice(extra);
        Proc::start_in(netns, &self.dir, name, &args)
    }
}

/// The vehicle's two computers, each with its router (deploy/vehicle/computer-a, computer-b).
#[derive(Clone, Copy, PartialEq, Eq)]
enum Computer {
    A,
    B,
}

impl Computer {
    fn dir(self) -> &'static str {
        match self {
            Computer::A => "computer-a",
            Computer::B => "computer-b",
        }
    }

    fn router_name(self) -> &'static str {
        match self {
            Computer::A => "router-a",
            Computer::B => "router-b",
        }
    }

    /// The computer a deploy/vehicle/ config file is for.
    fn of(file: &str) -> Computer {
        if file.contains("/computer-a/") {
            Computer::A
        } else {
            Computer::B
        }
    }
}

async fn client(port: u16) -> zenoh::Session {
    client_at(&tcp(port)).await
}

async fn client_at(endpoint: &str) -> zenoh::Session {
    open_session(&ZenohOpts {
        mode: lidar_ins::service::Mode::Client,
        listen: vec![],
        connect: vec![endpoint.into()],
        ..Default::default()
    })
    .await
    .unwrap()
}

/// Wait until every named stage's liveliness token is visible.
async fn wait_alive(session: &zenoh::Session, vehicle: &Name, stages: &[String]) {
    let t0 = Instant::now();
    loop {
        let mut alive = Vec::new();
        for key in [keys::health_all(vehicle), keys::health_all(&keys::fleet())] {
            let replies = session.liveliness().get(key).await.unwrap();
            while let Ok(r) = replies.recv_async().await {
                if let Ok(s) = r.result() {
                    alive.push(
                        s.key_expr()
                            .as_str()
                            .rsplit('/')
                            .next()
                            .unwrap()
                            .to_string(),
                    );
                }
            }
        }
        if stages.iter().all(|s| alive.contains(s)) {
            return;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "stages not alive: {alive:?} of {stages:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn rows_of(samples: &[FusionStateMsg]) -> Vec<Row> {
    samples
        .iter()
        .map(|m| {
            let (x, p) = m.to_filter();
            Row::of(&x, &p)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deploy_layout_as_processes_equals_offline_with_one_and_three_extractors() {
    let _shared = SOAK.read().await;
    let l = layout("same", 30.0);
    let offline = run(&l.header, &l.records, Aiding::All, 100_000_000).unwrap();
    let _routers = l.routers();
    let _map = l.map_server();
    let session = client(l.vehicle_port).await;
    for workers in [1u32, 3] {
        let name = format!("car-w{workers}");
        let vehicle = Name::vehicle(&name).unwrap();
        let states = subscribe(&session, keys::fusion_state(&vehicle))
            .await
            .unwrap();
        let mut fusion = l.stage("fusion", &cfg("vehicle/computer-b/fusion.toml"), &name, &[]);
        let _prop = l.stage(
            "propagator",
            &cfg("vehicle/computer-a/propagator.toml"),
            &name,
            &[],
        );
        let shards = workers.to_string();
        let mut extractors = Vec::new();
        let mut expect = vec![
            "fusion".to_string(),
            "propagator".into(),
            "map-server".into(),
        ];
        for k in 0..workers {
            let ks = k.to_string();
            extractors.push(l.stage(
                &format!("extractor-{k}"),
                &cfg("vehicle/computer-a/extractor.toml"),
                &name,
                &["--shards", &shards, "--serve", &ks],
            ));
            expect.push(format!("extractor-{k}"));
        }
        wait_alive(&session, &vehicle, &expect).await;
        let mut sim = l.stage(
            "vehicle-sim",
            &cfg("vehicle/computer-a/vehicle-sim.toml"),
            &name,
            &["--paced", "--shards", &shards],
        );
        let t0 = Instant::now();
        assert!(
            sim.wait(Duration::from_secs(240)),
            "the paced replay did not finish"
        );
        assert!(
            fusion.wait(Duration::from_secs(30)),
            "fusion did not finish"
        );
        eprintln!(
            "{workers} extractor process(es): replay through the processes in {:.1} s",
            t0.elapsed().as_secs_f64()
        );
        let mut got = Vec::new();
        while got.len() < offline.rows.len() {
            let s = tokio::time::timeout(Duration::from_secs(10), states.recv_async())
                .await
                .expect("snapshots missing")
                .unwrap();
            got.push(decode::<FusionStateMsg>(&s.payload().to_bytes()).unwrap());
        }
        let rows = rows_of(&got);
        common::assert_same_trajectory(
            &rows,
            &offline.rows,
            &format!("{workers} extractor process(es)"),
        );
    }
    session.close().await.unwrap();
}

/// Everything queued on a subscriber, discarded.
fn drain(s: &lidar_ins::service::Sub) {
    while let Ok(Some(_)) = s.try_recv() {}
}

/// Messages of `sub` from now on, decoded, until `done` holds for them (or 30 s pass: fail
/// naming `what`).
async fn until<T: serde::de::DeserializeOwned + lidar_ins::msg::Validate>(
    sub: &lidar_ins::service::Sub,
    what: &str,
    mut done: impl FnMut(&Vec<T>) -> bool,
) -> Vec<T> {
    let t0 = Instant::now();
    let mut got = Vec::new();
    loop {
        while let Ok(Some(s)) = sub.try_recv() {
            got.extend(decode::<T>(&s.payload().to_bytes()).ok());
        }
        if done(&got) {
            return got;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{what}: not within 30 s"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Until a killed stage's liveliness token is withdrawn.
async fn wait_gone(session: &zenoh::Session, vehicle: &Name, stage: &str) {
    let t0 = Instant::now();
    loop {
        let replies = session
            .liveliness()
            .get(keys::health(vehicle, stage))
            .await
            .unwrap();
        if replies.recv_async().await.is_err() {
            return;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{stage} still alive"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Position error of a snapshot against the log's truth (m, horizontal).
fn horizontal_error(records: &[Record], m: &FusionStateMsg) -> f64 {
    error_at(records, m.t_ns, &m.p_g_i)
}

/// Horizontal distance of `p_g_i` at `t_ns` from the log's truth (m).
fn error_at(records: &[Record], t_ns: i64, p_g_i: &[f64; 3]) -> f64 {
    let t = records
        .iter()
        .filter_map(|r| match r {
            Record::Truth(t) => Some(t),
            _ => None,
        })
        .min_by_key(|t| (t.t_ns - t_ns).abs())
        .unwrap();
    assert!((t.t_ns - t_ns).abs() <= 50_000_000);
    let dt = (t_ns - t.t_ns) as f64 * 1e-9;
    let p = t.p_g_i + t.v_g_i * dt;
    (p.x - p_g_i[0]).hypot(p.y - p_g_i[1])
}

/// Live, real time: an extractor, fusion and the propagator are each killed (SIGKILL) and
/// started again. The extractor's lines resume; while fusion is down the propagator says dead
/// reckoning, and the restarted fusion resumes from the propagator's state (its snapshots stay
/// on the truth); the restarted propagator re-bases on fusion's next snapshot.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_stages_come_back() {
    let _shared = SOAK.read().await;
    let l = layout("kill", 34.0);
    let _routers = l.routers();
    let _map = l.map_server();
    let session = client(l.vehicle_port).await;
    let name = "car-k";
    let vehicle = Name::vehicle(name).unwrap();
    let fusion_cfg = cfg("vehicle/computer-b/fusion.toml");
    let prop_cfg = cfg("vehicle/computer-a/propagator.toml");
    let ex_cfg = cfg("vehicle/computer-a/extractor.toml");
    let prop_args = ["--stale-after-ms", "1000"];
    let ex_args = ["--shards", "1"];
    let mut fusion = l.stage("fusion", &fusion_cfg, name, &[]);
    let mut prop = l.stage("propagator", &prop_cfg, name, &prop_args);
    let mut ex = l.stage("extractor-0", &ex_cfg, name, &ex_args);
    let states = subscribe(&session, keys::fusion_state(&vehicle))
        .await
        .unwrap();
    let nav = subscribe(&session, keys::nav(&vehicle)).await.unwrap();
    let lines = subscribe(&session, keys::lines_all(&vehicle))
        .await
        .unwrap();
    wait_alive(
        &session,
        &vehicle,
        &[
            "fusion".into(),
            "propagator".into(),
            "extractor-0".into(),
            "map-server".into(),
        ],
    )
    .await;
    let _sim = l.stage(
        "vehicle-sim",
        &cfg("vehicle/computer-a/vehicle-sim.toml"),
        name,
        &["--shards", "1"],
    );
    let lines_n = |v: &Vec<lidar_ins::msg::LinesMsg>| v.len();
    until(&lines, "lines flow", |v| lines_n(v) > 0).await;
    until(&states, "snapshots flow", |v: &Vec<FusionStateMsg>| {
        !v.is_empty()
    })
    .await;

    // the extractor
    ex.kill();
    wait_gone(&session, &vehicle, "extractor-0").await;
    drain(&lines);
    let _ex = l.stage("extractor-0", &ex_cfg, name, &ex_args);
    until(&lines, "lines after the extractor's restart", |v| {
        lines_n(v) > 10
    })
    .await;

    // fusion
    fusion.kill();
    let dead_reckoning = |v: &Vec<NavMsg>| {
        v.last()
            .is_some_and(|n| n.status == lidar_ins::msg::NavStatus::DeadReckoning)
    };
    until(&nav, "dead reckoning while fusion is down", dead_reckoning).await;
    wait_gone(&session, &vehicle, "fusion").await;
    drain(&states);
    let _fusion = l.stage("fusion", &fusion_cfg, name, &[]);
    let resumed = until(&states, "snapshots after fusion's restart", |v| {
        v.len() > 10
    })
    .await;
    // resumed, not restarted from the initial state (which is ~100 m behind by now): on the
    // truth within its own (dead-reckoning-grown) covariance
    for m in &resumed {
        let err = horizontal_error(&l.records, m);
        let (x, p) = m.to_filter();
        let sigma_h = (p[(0, 0)] + p[(1, 1)]).sqrt();
        assert!(
            err < 5.0 && err < 4.0 * sigma_h.max(0.05),
            "resumed fusion at {} ns is off the truth by {err:.2} m (σ {sigma_h:.2} m)",
            x.t_ns
        );
    }
    let fused = |v: &Vec<NavMsg>| {
        v.last()
            .is_some_and(|n| n.status == lidar_ins::msg::NavStatus::Fused)
    };
    until(&nav, "fused again", fused).await;

    // the propagator
    prop.kill();
    wait_gone(&session, &vehicle, "propagator").await;
    drain(&nav);
    let _prop = l.stage("propagator", &prop_cfg, name, &prop_args);
    let navs = until(
        &nav,
        "nav after the propagator's restart",
        |v: &Vec<NavMsg>| v.len() > 100 && fused(v),
    )
    .await;
    let last = navs.last().unwrap();
    assert_eq!(last.status, lidar_ins::msg::NavStatus::Fused);
    assert!(
        last.t_ns - last.base_t_ns < 1_000_000_000,
        "re-based on a recent snapshot"
    );
    session.close().await.unwrap();
}

/// The map server acknowledges an update only once it is on disk: killed right after the
/// acknowledgement, it serves the update after its restart.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_server_keeps_an_acknowledged_update_across_a_kill() {
    let _shared = SOAK.read().await;
    let l = layout("map", 1.0);
    let _routers = l.routers();
    let session = client(l.fleet_port).await;
    let mut server = l.map_server();
    let mut plane = l.header.map[0];
    plane.id = 900_001;
    let up = MapUpdate {
        id: "deploy-1".into(),
        sender: "test".into(),
        comment: String::new(),
        expected_tiles: vec![],
        ops: vec![MapOp::Add(plane), MapOp::Retire(l.header.map[1].id)],
    };
    let t0 = Instant::now();
    let ack = loop {
        match lidar_ins::service::map_server::send_update(&session, &up, Duration::from_secs(5))
            .await
        {
            Ok(a) => break a,
            Err(e) => {
                assert!(t0.elapsed() < Duration::from_secs(30), "{e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    };
    let MapUpdateAck::Applied { version: 1, .. } = &ack else {
        panic!("{ack:?}")
    };
    server.kill();
    let _server = l.map_server();
    let center = [plane.extent.origin.x, plane.extent.origin.y];
    let t0 = Instant::now();
    let reply = loop {
        match lidar_ins::service::map_client::fetch_map(&session, center, 50.0).await {
            Ok(r) => break r,
            Err(e) => {
                assert!(t0.elapsed() < Duration::from_secs(30), "{e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    };
    assert_eq!(reply.version, 1);
    assert!(reply.planes.contains(&plane));
    assert!(reply.planes.iter().all(|p| p.id != l.header.map[1].id));
    session.close().await.unwrap();
}

/// `lidar-ins map-update` as a process: FILE with the fleet config (whose metrics address the
/// client must not bind), on the fleet router; its exit status and stdout.
fn map_update_cli(l: &Layout, file: &Path, timeout_ms: u64) -> (bool, String, String) {
    let out = Command::new(BIN)
        .args(["map-update", "--config", &cfg("fleet/map-server.toml")])
        .args(["--connect", &tcp(l.fleet_port)])
        .arg(file)
        .args(["--timeout-ms", &timeout_ms.to_string()])
        .current_dir(ROOT)
        .output()
        .unwrap();
    let text = |b: &[u8]| String::from_utf8_lossy(b).to_string();
    (out.status.success(), text(&out.stdout), text(&out.stderr))
}

/// The history of the map server's SQLite store (`--file map.json` → `map.db`), read beside it.
fn history(l: &Layout) -> Vec<lidar_ins::store::HistoryEntry> {
    use lidar_ins::store::MapBackend;
    lidar_ins::store::sqlite::SqliteStore::open(&l.map.with_extension("db"))
        .unwrap()
        .history(0)
        .unwrap()
}

/// Retrying an update after a timeout or a crash is safe: the client is killed right after the
/// server applied its update, the server is killed and restarted, and the same file sent again
/// gets the acknowledgement of the first application; the update is in the history once.
/// A stale update (another id) conflicts and the client exits non-zero.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retried_update_id_applies_once_across_client_and_server_kills() {
    let _shared = SOAK.read().await;
    let l = layout("retry", 1.0);
    let _routers = l.routers();
    let session = client(l.fleet_port).await;
    let mut server = l.map_server();
    let t0 = Instant::now();
    while lidar_ins::service::map_client::fetch_map(&session, [0.0, 0.0], 10.0)
        .await
        .is_err()
    {
        assert!(t0.elapsed() < Duration::from_secs(30), "no map server");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let (file, up) = new_wall_update(&l, 900_002, "retry-1");
    let MapOp::Add(plane) = up.ops[0].clone() else {
        unreachable!()
    };
    // the client, killed as soon as the server has applied its update
    let mut first = Proc::start(
        &l.dir,
        "map-update-1",
        &[
            "map-update",
            "--connect",
            &tcp(l.fleet_port),
            file.to_str().unwrap(),
        ],
    );
    let t0 = Instant::now();
    while history(&l).is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the update never applied"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    first.kill();
    server.kill();
    let _server = l.map_server();
    let t0 = Instant::now();
    let (ok, ack, err) = loop {
        let r = map_update_cli(&l, &file, 2000);
        if r.0 || t0.elapsed() > Duration::from_secs(30) {
            break r;
        }
    };
    assert!(ok, "{err}");
    let h = history(&l);
    assert_eq!(h.len(), 1, "applied once");
    let ack: MapUpdateAck = serde_json::from_str(&ack).unwrap();
    assert_eq!(
        ack,
        MapUpdateAck::Applied {
            version: h[0].version,
            tiles: h[0].tiles.clone()
        }
    );
    let again = map_update_cli(&l, &file, 2000);
    assert!(again.0, "{}", again.2);
    assert_eq!(serde_json::from_str::<MapUpdateAck>(&again.1).unwrap(), ack);
    // another id changing the new wall on the tile versions before the update: a conflict,
    // exit status 1
    let stale = MapUpdate {
        id: "retry-2".into(),
        ops: vec![MapOp::Change(plane)],
        ..up
    };
    std::fs::write(&file, serde_json::to_string(&stale).unwrap()).unwrap();
    let (ok, _, err) = map_update_cli(&l, &file, 2000);
    assert!(!ok && err.contains("conflict"), "{err}");
    assert_eq!(history(&l).len(), 1);
    session.close().await.unwrap();
}

/// A map-update file adding a copy of the first mapped wall as plane `id`, update id `uid`.
fn new_wall_update(l: &Layout, id: u32, uid: &str) -> (PathBuf, MapUpdate) {
    let mut plane = l.header.map[0];
    plane.id = id;
    let up = MapUpdate {
        id: uid.into(),
        sender: "test".into(),
        comment: "a new wall".into(),
        expected_tiles: vec![],
        ops: vec![MapOp::Add(plane)],
    };
    let file = l.dir.join(format!("{uid}.json"));
    std::fs::write(&file, serde_json::to_string(&up).unwrap()).unwrap();
    (file, up)
}

/// A network namespace joined to this one by a veth pair (`10.77.N.1` here, `10.77.N.2`
/// there): a second machine whose cable the test can pull (`ip link set … down`).
struct NetNs {
    name: String,
    here: String,
    there_ip: String,
}

fn ip(args: &[&str]) {
    let st = Command::new("ip")
        .args(args)
        .status()
        .expect("iproute2's ip");
    assert!(
        st.success(),
        "ip {}: {st} (the test runs as root)",
        args.join(" ")
    );
}

impl NetNs {
    fn new(tag: &str) -> NetNs {
        let n = std::process::id() % 250 + 1;
        let name = format!("lins-{tag}-{n}");
        let (here, there) = (format!("lv{tag}{n}a"), format!("lv{tag}{n}b"));
        let _ = Command::new("ip")
            .args(["netns", "del", &name])
            .stderr(Stdio::null())
            .status();
        ip(&["netns", "add", &name]);
        ip(&["link", "add", &here, "type", "veth", "peer", "name", &there]);
        ip(&["link", "set", &there, "netns", &name]);
        ip(&["addr", "add", &format!("10.77.{n}.1/30"), "dev", &here]);
        ip(&[
            "-n",
            &name,
            "addr",
            "add",
            &format!("10.77.{n}.2/30"),
            "dev",
            &there,
        ]);
        ip(&["-n", &name, "link", "set", "lo", "up"]);
        let ns = NetNs {
            name,
            here,
            there_ip: format!("10.77.{n}.2"),
        };
        ns.cable(true);
        ip(&["-n", &ns.name, "link", "set", &there, "up"]);
        ns
    }

    /// Plug (true) or pull (false) the cable: this side of the veth up or down.
    fn cable(&self, plugged: bool) {
        ip(&[
            "link",
            "set",
            &self.here,
            if plugged { "up" } else { "down" },
        ]);
    }
}

impl Drop for NetNs {
    fn drop(&mut self) {
        let _ = Command::new("ip")
            .args(["netns", "del", &self.name])
            .status();
        // gone with the namespace, usually
        let _ = Command::new("ip")
            .args(["link", "del", &self.here])
            .stderr(Stdio::null())
            .status();
    }
}

/// One gauge of a Prometheus text page at `addr` (None: unreachable or absent).
fn scrape(addr: &str, name: &str) -> Option<f64> {
    use std::io::{Read, Write};
    let mut c = std::net::TcpStream::connect(addr).ok()?;
    c.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    write!(c, "GET /metrics HTTP/1.0\r\nHost: {addr}\r\n\r\n").ok()?;
    let mut text = String::new();
    c.read_to_string(&mut text).ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
}

/// The fleet on its own machine (a network namespace): with the cable to the vehicle pulled
/// for longer than Zenoh's lease, fusion goes on navigating on its cached map; a map update
/// applied meanwhile (its notice lost with the link) reaches fusion after the cable is back.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_partitioned_fleet_leaves_the_vehicle_navigating_and_its_update_arrives_after() {
    let _shared = SOAK.read().await;
    if !root_or_skip("a_partitioned_fleet_…") {
        return;
    }
    let l = layout("partition", 60.0);
    let ns = NetNs::new("p");
    let fleet_ep = format!("tcp/{}:{}", ns.there_ip, l.fleet_port);
    let fleet_local = tcp(l.fleet_port);
    let _fleet_router = l.fleet_router(Some(&ns), &[&fleet_ep, &fleet_local]);
    let _vehicle_routers = l.vehicle_routers(None, &fleet_ep);
    let _server = l.map_server_in(Some(&ns), &fleet_local);
    let session = client(l.vehicle_port).await;
    let name = "car-p";
    let vehicle = Name::vehicle(name).unwrap();
    let metrics = format!("127.0.0.1:{}", common::free_port());
    let _fusion = l.stage(
        "fusion",
        &cfg("vehicle/computer-b/fusion.toml"),
        name,
        &["--metrics", &metrics],
    );
    let _ex = l.stage(
        "extractor-0",
        &cfg("vehicle/computer-a/extractor.toml"),
        name,
        &["--shards", "1"],
    );
    let states = subscribe(&session, keys::fusion_state(&vehicle))
        .await
        .unwrap();
    wait_alive(
        &session,
        &vehicle,
        &["fusion".into(), "extractor-0".into(), "map-server".into()],
    )
    .await;
    let _sim = l.stage(
        "vehicle-sim",
        &cfg("vehicle/computer-a/vehicle-sim.toml"),
        name,
        &["--shards", "1"],
    );
    until(&states, "snapshots flow", |v: &Vec<FusionStateMsg>| {
        v.len() > 20
    })
    .await;
    assert_eq!(scrape(&metrics, "lins_fusion_map_version"), Some(0.0));

    // pull the cable; apply an update on the fleet side meanwhile
    ns.cable(false);
    let t_cut = Instant::now();
    let (file, _) = new_wall_update(&l, 900_003, "partition-1");
    let mut sent = Proc::start_in(
        Some(&ns),
        &l.dir,
        "map-update",
        &[
            "map-update",
            "--connect",
            &fleet_local,
            file.to_str().unwrap(),
        ],
    );
    assert!(
        sent.wait(Duration::from_secs(20)),
        "map-update did not finish"
    );
    // navigating on the cached map through the partition, longer than the 10 s lease
    drain(&states);
    let during = until(
        &states,
        "snapshots while cut off",
        |_: &Vec<FusionStateMsg>| t_cut.elapsed() > Duration::from_secs(14),
    )
    .await;
    assert!(
        during.len() > 50,
        "{} snapshots while cut off",
        during.len()
    );
    let worst = during
        .iter()
        .map(|m| horizontal_error(&l.records, m))
        .fold(0.0, f64::max);
    assert!(worst < 1.0, "off the truth by {worst:.2} m while cut off");
    println!(
        "cut off for 14 s: {} snapshots, worst horizontal error {worst:.3} m",
        during.len()
    );
    assert_eq!(scrape(&metrics, "lins_fusion_map_version"), Some(0.0));

    // plug it back: the missed update arrives
    ns.cable(true);
    let t_heal = Instant::now();
    while scrape(&metrics, "lins_fusion_map_version") != Some(1.0) {
        assert!(
            t_heal.elapsed() < Duration::from_secs(30),
            "fusion still on version {:?} 30 s after the partition healed",
            scrape(&metrics, "lins_fusion_map_version")
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    println!(
        "update in fusion's map {:.1} s after the cable was plugged back; refetches {:?}",
        t_heal.elapsed().as_secs_f64(),
        scrape(&metrics, "lins_fusion_map_refetches_total")
    );
    session.close().await.unwrap();
}

/// Whether this process may create network namespaces (root); if not, says that `test` is
/// skipped and why.
fn root_or_skip(test: &str) -> bool {
    let uid = Command::new("id").arg("-u").output().ok();
    let root = uid.is_some_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
    if !root {
        eprintln!("SKIPPED {test}: needs root (it creates network namespaces and veth pairs)");
    }
    root
}

/// An HTTP GET of `path` at `addr`: the status code and the body (None: unreachable).
fn http_get(addr: &str, path: &str) -> Option<(u16, String)> {
    use std::io::{Read, Write};
    let mut c = std::net::TcpStream::connect(addr).ok()?;
    c.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    write!(c, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").ok()?;
    let mut text = String::new();
    c.read_to_string(&mut text).ok()?;
    let code = text.split_whitespace().nth(1)?.parse().ok()?;
    let body = text.split_once("\r\n\r\n")?.1.to_string();
    Some((code, body))
}

/// The value of metric `name` with (at least) the labels `labels` in a Prometheus text page.
fn metric(page: &str, name: &str, labels: &[(&str, &str)]) -> Option<f64> {
    page.lines().filter(|l| !l.starts_with('#')).find_map(|l| {
        let (series, value) = l.rsplit_once(' ')?;
        let rest = series.strip_prefix(name)?;
        if !(rest.is_empty() || rest.starts_with('{')) {
            return None;
        }
        let all = labels
            .iter()
            .all(|(k, v)| rest.contains(&format!("{k}=\"{v}\"")));
        all.then(|| value.parse().ok()).flatten()
    })
}

/// What the propagator says about itself, over HTTP: `/health`'s code and its entry, and from
/// `/metrics` the nav published so far, the silence and the snapshots applied.
#[derive(Debug, Clone)]
struct PropagatorLook {
    code: u16,
    status: String,
    detail: String,
    nav_published: f64,
    since_fusion_s: f64,
    dead_reckoning: f64,
    applied: f64,
}

fn look_at_propagator(addr: &str) -> Option<PropagatorLook> {
    let (code, body) = http_get(addr, "/health")?;
    let h: serde_json::Value = serde_json::from_str(&body).ok()?;
    let entry = &h["propagator"];
    let (_, page) = http_get(addr, "/metrics")?;
    let nav = [("stage", "propagator"), ("output", "nav")];
    Some(PropagatorLook {
        code,
        status: entry["status"].as_str()?.into(),
        detail: entry["detail"].as_str()?.into(),
        nav_published: metric(&page, "lins_messages_published_total", &nav)?,
        since_fusion_s: metric(&page, "lins_propagator_since_fusion_update_seconds", &[])?,
        dead_reckoning: metric(&page, "lins_propagator_dead_reckoning", &[])?,
        applied: metric(
            &page,
            "lins_propagator_rebases_total",
            &[("outcome", "applied")],
        )
        .unwrap_or(0.0),
    })
}

/// The silence a dead-reckoning detail states ("… fusion silent for 3.4 s"), in seconds.
fn stated_silence(detail: &str) -> Option<f64> {
    let s = detail.split("silent for ").nth(1)?;
    s.trim_end_matches(" s").parse().ok()
}

/// Every stage process still running, and no log with a panic.
fn assert_no_panic(dir: &Path, procs: &mut [&mut Proc]) {
    for p in procs.iter_mut() {
        assert!(p.child.try_wait().unwrap().is_none(), "{} exited", p.name);
        let log = std::fs::read_to_string(dir.join(format!("{}.log", p.name))).unwrap();
        assert!(!log.contains("panicked"), "{} panicked:\n{log}", p.name);
    }
}

/// Horizontal errors of the navigation messages queued on `nav` (drained), against the truth,
/// with their status.
fn nav_errors(records: &[Record], nav: &lidar_ins::service::Sub) -> Vec<(i64, f64, NavMsg)> {
    let mut out = Vec::new();
    while let Ok(Some(s)) = nav.try_recv() {
        if let Ok(m) = decode::<NavMsg>(&s.payload().to_bytes()) {
            out.push((m.t_ns, error_at(records, m.t_ns, &m.p_g_i), m));
        }
    }
    out
}

/// The vehicle's two computers on two machines, as deploy/ ships them: computer B (its router,
/// fusion, and the fleet's router and map server behind it) in a network namespace, computer A
/// (its router linked to B's over the veth; the sensors, the extractor, and the propagator
/// beside the IMU) in this one. The propagator sits on the IMU's side of the cut so that it
/// navigates through it (on B, a cut A ↔ B would take the IMU from fusion and propagator
/// alike). With the cable pulled for
/// longer than Zenoh's 10 s lease (so both routers drop the link, not just wait), fusion hears
/// nothing; the propagator goes on publishing the navigation state by dead reckoning and says
/// so on `/health` (HTTP 503, `degraded`, "fusion silent for … s" as its metric reads); once
/// the cable is back fusion resumes, the propagator re-bases on its snapshots (`ok` again), and
/// the position error returns to the accuracy it had before the cut.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn computers_a_and_b_partitioned_the_propagator_dead_reckons_and_fusion_resumes() {
    let _shared = SOAK.read().await;
    if !root_or_skip("computers_a_and_b_partitioned_…") {
        return;
    }
    let l = layout("ab", 75.0);
    let ns = NetNs::new("ab");
    // computer B: the fleet behind it, its router on the veth and on its own loopback, fusion
    let fleet_b = tcp(l.fleet_port);
    let mut fleet = l.fleet_router(Some(&ns), &[&fleet_b]);
    let mut server = l.map_server_in(Some(&ns), &fleet_b);
    let [mut router_b, mut router_a] = l.vehicle_routers(Some(&ns), &fleet_b);
    let name = "car-ab";
    let vehicle = Name::vehicle(name).unwrap();
    let (fusion_cfg, b_local) = (cfg("vehicle/computer-b/fusion.toml"), tcp(l.vehicle_port));
    let mut fusion = l.stage_in(Some(&ns), &b_local, "fusion", &fusion_cfg, name, &[]);
    // computer A: the propagator, the extractor, the sensors, on A's router
    let prop_http = format!("127.0.0.1:{}", common::free_port());
    let prop_cfg = cfg("vehicle/computer-a/propagator.toml");
    let mut prop = l.stage("propagator", &prop_cfg, name, &["--metrics", &prop_http]);
    let ex_cfg = cfg("vehicle/computer-a/extractor.toml");
    let ex_args = ["--shards", "1"];
    let mut ex = l.stage("extractor-0", &ex_cfg, name, &ex_args);
    let session = client(l.a_port).await;
    let states = subscribe(&session, keys::fusion_state(&vehicle))
        .await
        .unwrap();
    let nav = subscribe(&session, keys::nav(&vehicle)).await.unwrap();
    let stages = ["fusion", "propagator", "extractor-0", "map-server"];
    wait_alive(&session, &vehicle, &stages.map(String::from)).await;
    let sim_cfg = cfg("vehicle/computer-a/vehicle-sim.toml");
    let mut sim = l.stage("vehicle-sim", &sim_cfg, name, &ex_args);

    // fused: the propagator re-based on fusion's snapshots, `ok`
    let before = until(&states, "snapshots flow", |v: &Vec<FusionStateMsg>| {
        v.len() > 60
    })
    .await;
    let ok = |l: &Option<PropagatorLook>| l.as_ref().is_some_and(|l| l.code == 200);
    assert!(
        ok(&look_at_propagator(&prop_http)),
        "propagator not ok while fused"
    );
    let worst_before = before[20..]
        .iter()
        .map(|m| horizontal_error(&l.records, m))
        .fold(0.0, f64::max);
    let nav_before = nav_errors(&l.records, &nav);
    assert!(nav_before
        .iter()
        .all(|n| n.2.status == lidar_ins::msg::NavStatus::Fused));

    // pull the cable for longer than the lease
    const CUT_S: f64 = 15.0;
    ns.cable(false);
    let t_cut = Instant::now();
    let mut during: Vec<(f64, PropagatorLook)> = Vec::new();
    let mut nav_during = Vec::new();
    while t_cut.elapsed().as_secs_f64() < CUT_S {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let at = t_cut.elapsed().as_secs_f64();
        during.push((
            at,
            look_at_propagator(&prop_http).expect("propagator's HTTP"),
        ));
        nav_during.extend(nav_errors(&l.records, &nav));
    }
    for (at, p) in during.iter().step_by(5) {
        println!(
            "  +{at:4.1} s: HTTP {} {:9} silence {:5.2} s, nav published {}",
            p.code, p.status, p.since_fusion_s, p.nav_published
        );
    }
    let (t_degraded, first_degraded) = during
        .iter()
        .find(|(_, p)| p.code == 503)
        .cloned()
        .expect("the propagator never said degraded while cut off");
    let last = &during.last().unwrap().1;
    // nav all through the cut (no stall), and `ok` only while fusion is fresh
    let mut stall = (during[0].0, 0.0_f64);
    for w in during.windows(2) {
        if w[1].1.nav_published > w[0].1.nav_published {
            stall.0 = w[1].0;
        } else {
            stall.1 = f64::max(stall.1, w[1].0 - stall.0);
        }
        // (health and metrics are read one after the other: a few IMU steps of slack)
        let p = &w[1].1;
        let stale = p.since_fusion_s > 2.0 + 0.05;
        assert!(p.code == 503 || !stale, "ok with a stale fusion: {p:?}");
    }
    assert!(
        stall.1 < 1.0,
        "no nav published for {:.1} s while cut off",
        stall.1
    );
    assert!(
        t_degraded < 3.0,
        "degraded only {t_degraded:.1} s after the cut (stale after 2 s)"
    );
    for (at, p) in during.iter().filter(|(at, _)| *at >= t_degraded) {
        assert_eq!(
            (p.code, p.status.as_str()),
            (503, "degraded"),
            "at {at:.1} s"
        );
        assert!(
            p.detail.contains("dead reckoning: fusion silent for"),
            "{}",
            p.detail
        );
        assert_eq!(p.dead_reckoning, 1.0);
        // the detail states the silence the metric reads, to the tenth of a second
        let stated = stated_silence(&p.detail).unwrap();
        assert!(
            (stated - p.since_fusion_s).abs() <= 0.11,
            "{} vs {}",
            p.detail,
            p.since_fusion_s
        );
    }
    // nav at the IMU rate all through the cut, dead reckoning
    let rate = (last.nav_published - first_degraded.nav_published) / (CUT_S - t_degraded);
    assert!(rate > 80.0, "{rate:.0} nav/s while cut off");
    assert!(
        last.since_fusion_s > CUT_S - 3.0,
        "silence {} s",
        last.since_fusion_s
    );
    let dr: Vec<_> = nav_during
        .iter()
        .filter(|n| n.2.status == lidar_ins::msg::NavStatus::DeadReckoning)
        .collect();
    assert!(
        dr.len() as f64 > 80.0 * (CUT_S - t_degraded - 1.0),
        "{} dead-reckoning nav",
        dr.len()
    );
    let worst_dr = dr.iter().map(|n| n.1).fold(0.0, f64::max);
    assert!(dr.iter().all(|n| n.1.is_finite()));
    println!(
        "cut: degraded at +{t_degraded:.1} s (\"{}\"), end of cut \"{}\" (metric {:.2} s); \
         {rate:.0} nav/s, longest pause {:.2} s; {} dead-reckoning nav, worst horizontal error {worst_dr:.2} m \
         (σ_h at the end {:.2} m)",
        first_degraded.detail,
        last.detail,
        last.since_fusion_s,
        stall.1,
        dr.len(),
        dr.last()
            .map_or(0.0, |n| n.2.sigma_p[0].hypot(n.2.sigma_p[1])),
    );

    // plug it back: fusion resumes, the propagator re-bases on it, `ok` again
    ns.cable(true);
    let t_heal = Instant::now();
    drain(&states);
    let mut back = None;
    while back.is_none() {
        assert!(
            t_heal.elapsed() < Duration::from_secs(40),
            "propagator not ok 40 s after the cable is back: {:?}",
            look_at_propagator(&prop_http)
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
        let p = look_at_propagator(&prop_http).expect("propagator's HTTP");
        if p.code == 200 {
            back = Some((t_heal.elapsed().as_secs_f64(), p));
        }
    }
    let (t_ok, ok_look) = back.unwrap();
    assert_eq!(
        (ok_look.status.as_str(), ok_look.detail.as_str()),
        ("ok", "fused")
    );
    assert!(ok_look.applied > last.applied, "re-based on fusion again");
    let _ = nav_errors(&l.records, &nav);
    // the accuracy after recovery, over the next 8 s
    let t_after = Instant::now();
    let after = until(
        &states,
        "snapshots after the heal",
        |_: &Vec<FusionStateMsg>| t_after.elapsed() > Duration::from_secs(8),
    )
    .await;
    let nav_after = nav_errors(&l.records, &nav);
    assert!(after.len() > 40, "{} snapshots after the heal", after.len());
    let errs: Vec<f64> = after
        .iter()
        .map(|m| horizontal_error(&l.records, m))
        .collect();
    let worst_after = errs.iter().copied().fold(0.0, f64::max);
    let worst_nav_after = nav_after.iter().map(|n| n.1).fold(0.0, f64::max);
    println!(
        "heal: propagator ok at +{t_ok:.1} s; fusion horizontal error before the cut \
         ≤ {worst_before:.3} m, after the heal ≤ {worst_after:.3} m (first {:.3} m) over {} \
         snapshots; nav after ≤ {worst_nav_after:.3} m over {} messages",
        errs[0],
        after.len(),
        nav_after.len()
    );
    assert!(nav_after
        .iter()
        .all(|n| n.2.status == lidar_ins::msg::NavStatus::Fused));
    assert!(
        worst_after < 1.0,
        "off the truth by {worst_after:.2} m after the heal"
    );
    assert!(
        worst_nav_after < 1.0,
        "nav off the truth by {worst_nav_after:.2} m after the heal"
    );
    assert_no_panic(
        &l.dir,
        &mut [
            &mut fleet,
            &mut server,
            &mut router_b,
            &mut fusion,
            &mut router_a,
            &mut prop,
            &mut ex,
            &mut sim,
        ],
    );
    session.close().await.unwrap();
}

/// The impairment between computers A and B, in user space: this kernel has no `sch_netem`
/// (`tc qdisc add … netem` answers "Specified qdisc kind is unknown"), and the stages speak
/// Zenoh over TCP (the crate is built without `transport_udp`). A TCP forwarder cannot lose
/// bytes without breaking the stream, so it does to each direction of each connection what
/// loss and jitter do to a TCP stream: every chunk read is held a random 0–`JITTER_MS` ms
/// (seeded ChaCha8, order kept: a stream cannot reorder), and 1 % of chunks a further
/// `RTO_MS` ms, as a lost segment waits for its retransmission (Linux's minimum RTO).
mod impair {
    use rand::{Rng, SeedableRng};
    use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
    use std::sync::Arc;
    use std::time::Duration;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio::time::Instant;

    pub const JITTER_MS: u64 = 50;
    pub const LOSS: f64 = 0.01;
    pub const RTO_MS: u64 = 200;

    /// Chunks forwarded and chunks held as lost, over every connection.
    #[derive(Default)]
    pub struct Counts {
        pub chunks: AtomicU64,
        pub lost: AtomicU64,
    }

    /// Forward every connection to `listen` on to `upstream`, impaired; seeds from `seed`.
    pub async fn proxy(listen: &str, upstream: String, seed: u64) -> Arc<Counts> {
        let l = tokio::net::TcpListener::bind(listen).await.unwrap();
        let counts = Arc::new(Counts::default());
        let c = counts.clone();
        tokio::spawn(async move {
            let mut n = 0u64;
            while let Ok((down, _)) = l.accept().await {
                let Ok(up) = tokio::net::TcpStream::connect(&upstream).await else {
                    continue;
                };
                let (dr, dw) = down.into_split();
                let (ur, uw) = up.into_split();
                tokio::spawn(direction(dr, uw, seed + 2 * n, c.clone()));
                tokio::spawn(direction(ur, dw, seed + 2 * n + 1, c.clone()));
                n += 1;
            }
        });
        counts
    }

    /// One direction: chunks read, each due at max(previous due, read + delay), written when due.
    async fn direction(
        mut from: tokio::net::tcp::OwnedReadHalf,
        mut to: tokio::net::tcp::OwnedWriteHalf,
        seed: u64,
        counts: Arc<Counts>,
    ) {
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<(Instant, Vec<u8>)>();
        let writer = tokio::spawn(async move {
            while let Some((due, chunk)) = rx.recv().await {
                tokio::time::sleep_until(due).await;
                if to.write_all(&chunk).await.is_err() {
                    return;
                }
            }
        });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut last_due = Instant::now();
        let mut buf = vec![0u8; 64 * 1024];
        while let Ok(n) = from.read(&mut buf).await {
            if n == 0 {
                break;
            }
            let mut delay = Duration::from_micros(rng.random_range(0..=JITTER_MS * 1000));
            counts.chunks.fetch_add(1, Relaxed);
            if rng.random_bool(LOSS) {
                counts.lost.fetch_add(1, Relaxed);
                delay += Duration::from_millis(RTO_MS);
            }
            last_due = last_due.max(Instant::now() + delay);
            if tx.send((last_due, buf[..n].to_vec())).is_err() {
                break;
            }
        }
        drop(tx);
        let _ = writer.await;
    }
}

/// Measurements (count) that arrived more than `age_s` behind the newest IMU sample, from
/// fusion's `lins_fusion_measurement_age_seconds` histogram (`age_s` a bucket bound).
fn arrived_older_than(page: &str, age_s: f64) -> f64 {
    let total = metric(page, "lins_fusion_measurement_age_seconds_count", &[]).unwrap();
    let le = format!("{age_s}");
    let below = metric(
        page,
        "lins_fusion_measurement_age_seconds_bucket",
        &[("le", &le)],
    );
    total - below.unwrap_or_else(|| panic!("no bucket le={le}"))
}

/// The vehicle's network between computers A (its router; sensors, extractor, propagator) and
/// B (its router, fusion) with 1 % loss and 0–50 ms jitter on the sensor path, both ways: A's
/// router reaches B's through `impair::proxy` (see there: netem is unavailable on this kernel,
/// and over TCP a loss shows as a 200 ms retransmission wait). Everything fusion hears from A
/// (IMU, GNSS, wheel speed, the extractor's lines) shares that one impaired router link, as
/// in the shipped layout; measurements later than fusion's 300 ms window are dropped and
/// counted — as many as fusion's own arrival-age histogram says arrived that late. The
/// estimate stays on the truth all along, finite, with no restart or resumption.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn loss_and_jitter_on_the_sensor_path_are_counted_late_and_the_state_stays_right() {
    let _shared = SOAK.read().await;
    let l = layout("jitter", 45.0);
    let fleet = tcp(l.fleet_port);
    let _fleet = l.fleet_router(None, &[&fleet]);
    let _map = l.map_server();
    let proxy_port = common::free_port();
    let impaired = impair::proxy(
        &format!("127.0.0.1:{proxy_port}"),
        format!("127.0.0.1:{}", l.vehicle_port),
        15,
    )
    .await;
    let _b = l.router_in(None, Computer::B, &[&tcp(l.vehicle_port)], &fleet);
    std::thread::sleep(Duration::from_millis(300));
    let _a = l.router_in(None, Computer::A, &[&tcp(l.a_port)], &tcp(proxy_port));
    let session = client(l.vehicle_port).await;
    let name = "car-j";
    let vehicle = Name::vehicle(name).unwrap();
    let fusion_http = format!("127.0.0.1:{}", common::free_port());
    let fusion_cfg = cfg("vehicle/computer-b/fusion.toml");
    let fusion_args = ["--metrics", &fusion_http];
    let mut fusion = l.stage("fusion", &fusion_cfg, name, &fusion_args);
    let prop_cfg = cfg("vehicle/computer-a/propagator.toml");
    let mut prop = l.stage("propagator", &prop_cfg, name, &[]);
    let ex_cfg = cfg("vehicle/computer-a/extractor.toml");
    let one = ["--shards", "1"];
    let mut ex = l.stage("extractor-0", &ex_cfg, name, &one);
    let states = subscribe(&session, keys::fusion_state(&vehicle))
        .await
        .unwrap();
    let stages = ["fusion", "propagator", "extractor-0", "map-server"];
    wait_alive(&session, &vehicle, &stages.map(String::from)).await;
    let sim_cfg = cfg("vehicle/computer-a/vehicle-sim.toml");
    let mut sim = l.stage("vehicle-sim", &sim_cfg, name, &one);

    let t0 = Instant::now();
    let got = until(&states, "30 s of snapshots", |_: &Vec<FusionStateMsg>| {
        t0.elapsed() > Duration::from_secs(30)
    })
    .await;
    let (_, page) = http_get(&fusion_http, "/metrics").expect("fusion's /metrics");
    let late = metric(&page, "lins_fusion_late_measurements_dropped_total", &[]).unwrap();
    let lines_in = metric(
        &page,
        "lins_messages_received_total",
        &[("stage", "fusion"), ("input", "lines")],
    )
    .unwrap_or(0.0);
    let surely_late = arrived_older_than(&page, 0.32768);
    let maybe_late = arrived_older_than(&page, 0.16384);
    let errs: Vec<f64> = got[20..]
        .iter()
        .map(|m| horizontal_error(&l.records, m))
        .collect();
    let worst = errs.iter().copied().fold(0.0, f64::max);
    let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
    let chunks = impaired.chunks.load(std::sync::atomic::Ordering::Relaxed);
    let lost = impaired.lost.load(std::sync::atomic::Ordering::Relaxed);
    println!(
        "impaired: {chunks} chunks through the proxy, {lost} held as lost; fusion: {lines_in} \
         lines messages, {late} measurements dropped late (arrival age > 0.328 s: \
         {surely_late}, > 0.164 s: {maybe_late}); {} snapshots, horizontal error after the \
         first 2 s: RMS {rms:.3} m, worst {worst:.3} m",
        got.len()
    );
    assert!(lost > 0 && chunks > 1000, "{lost} of {chunks} chunks held");
    // every measurement that arrived past the window is counted, and only those
    assert!(
        late >= surely_late,
        "{late} counted late, {surely_late} arrived > 0.328 s late"
    );
    assert!(
        late <= maybe_late,
        "{late} counted late, {maybe_late} arrived > 0.164 s late"
    );
    assert!(got.len() > 250, "{} snapshots in 30 s", got.len());
    for m in &got {
        let (x, p) = m.to_filter();
        assert!(
            x.is_finite() && p.iter().all(|v| v.is_finite()),
            "non-finite at {}",
            m.t_ns
        );
        assert_ne!(
            m.integrity,
            lidar_ins::msg::Integrity::Lost,
            "lost at {}",
            m.t_ns
        );
    }
    assert!(
        worst < 1.0,
        "off the truth by {worst:.2} m with loss and jitter"
    );
    let log = std::fs::read_to_string(l.dir.join("fusion.log")).unwrap();
    assert!(
        !log.contains("resumed"),
        "fusion restarted or resumed:\n{log}"
    );
    assert_no_panic(&l.dir, &mut [&mut fusion, &mut prop, &mut ex, &mut sim]);
    session.close().await.unwrap();
}

/// The soak's drive: urban-canyon's blocks driven again and again (the street pattern goes on
/// as the city does, so the map grows with the distance), a 200 s GNSS outage in every 600 s.
fn soak_drive(seconds: f64, seed: u64) -> (Header, Vec<Record>) {
    let mut sc = common::scenario("urban-canyon", None);
    let laps = (seconds / 600.0).ceil().max(1.0) as usize;
    sc.drive.segments = (0..laps).flat_map(|_| sc.drive.segments.clone()).collect();
    sc.gnss.outages_s = (0..laps)
        .map(|k| [200.0 + 600.0 * k as f64, 400.0 + 600.0 * k as f64])
        .collect();
    sc.duration_s = Some(seconds);
    let policy = lidar_ins::sim::sensors::ScanPolicy::All;
    lidar_ins::sim::sensors::simulate(&sc, seed, policy, 10.0).unwrap()
}

/// Resident memory of a process and its anonymous part (kB, from /proc; None once it has
/// gone). The rest is file-backed: the binary's pages as its code paths are first run.
fn rss_kb(pid: u32) -> Option<(u64, u64)> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| -> Option<u64> {
        let line = status.lines().find(|l| l.starts_with(name))?;
        line.split_whitespace().nth(1)?.parse().ok()
    };
    Some((field("VmRSS:")?, field("RssAnon:")?))
}

/// RSS samples of one process: (drive time s, RSS kB, anonymous kB).
struct RssTrack {
    name: String,
    pid: u32,
    samples: Vec<(f64, u64, u64)>,
}

impl RssTrack {
    /// The RSS once the warm-up is over, the largest after it, the last, and the growth from
    /// the first to the last (a fraction).
    fn after(&self, warm_s: f64) -> (u64, u64, u64, f64) {
        let warm: Vec<u64> = self
            .samples
            .iter()
            .filter(|(t, _, _)| *t >= warm_s)
            .map(|s| s.1)
            .collect();
        let (first, last) = (warm[0], *warm.last().unwrap());
        let max = warm.iter().copied().max().unwrap();
        (first, max, last, last as f64 / first as f64 - 1.0)
    }

    /// The anonymous memory (heap, stacks) once the warm-up is over and at the end.
    fn anon_after(&self, warm_s: f64) -> (u64, u64) {
        let mut warm = self.samples.iter().filter(|(t, _, _)| *t >= warm_s);
        let first = warm.next().map_or(0, |s| s.2);
        (first, warm.next_back().map_or(first, |s| s.2))
    }
}

impl RssTrack {
    /// About `n` samples spread over the drive, "time s: MB" (how a growth came about).
    fn series(&self, n: usize) -> String {
        let step = (self.samples.len() / n).max(1);
        let picked = self.samples.iter().step_by(step).chain(self.samples.last());
        let mb = |kb: u64| kb as f64 / 1024.0;
        let text: Vec<String> = picked
            .map(|(t, kb, anon)| format!("{t:.0} s: {:.1} (anon {:.1})", mb(*kb), mb(*anon)))
            .collect();
        text.join(", ")
    }
}

/// The sum over every series of `name` with (at least) the labels `labels`.
fn metric_sum(page: &str, name: &str, labels: &[(&str, &str)]) -> f64 {
    page.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let (series, value) = l.rsplit_once(' ')?;
            let rest = series.strip_prefix(name)?;
            let ours = rest.is_empty() || rest.starts_with('{');
            let all = labels
                .iter()
                .all(|(k, v)| rest.contains(&format!("{k}=\"{v}\"")));
            (ours && all).then(|| value.parse::<f64>().ok()).flatten()
        })
        .sum()
}

/// A count from fusion's closing line (`fusion: FusionCounts { imu: N, … }`).
fn fusion_count(log: &str, field: &str) -> u64 {
    let line = log
        .lines()
        .find(|l| l.starts_with("fusion: FusionCounts"))
        .unwrap_or_else(|| panic!("fusion's counts not in its log:\n{log}"));
    let at = line.find(&format!(" {field}: ")).unwrap() + field.len() + 3;
    let digits: String = line[at..]
        .chars()
        .take_while(char::is_ascii_digit)
        .collect();
    digits.parse().unwrap()
}

/// What the log holds, by the key it travels on.
struct LogCounts {
    imu: u64,
    gnss: u64,
    odom: u64,
    scans: u64,
}

fn log_counts(records: &[Record]) -> LogCounts {
    let mut c = LogCounts {
        imu: 0,
        gnss: 0,
        odom: 0,
        scans: 0,
    };
    for r in records {
        match r {
            Record::Imu(_) => c.imu += 1,
            Record::Gnss(_) => c.gnss += 1,
            Record::Odom(_) => c.odom += 1,
            Record::Scan { .. } => c.scans += 1,
            _ => {}
        }
    }
    c
}

/// Soak (issue 15 §3): a long drive at 10× real time through every process of the layout
/// (the three routers, the map server, fusion, the propagator, two extractor processes, the
/// simulated vehicle). Every process's resident memory stays flat once the drive's first
/// 5 minutes are over (growth to the end ≤ 5 %), none panics or exits early, and the counters
/// agree along the path: each message of the log arrived where it was sent or was counted
/// missing there (IMU at fusion and the propagator, scans at the extractors, GNSS — by its
/// `seq`, so the outages count nothing — and wheel speed at fusion), every
/// extracted line reached fusion, every fusion snapshot reached the propagator, nothing was
/// refused. `LIDAR_INS_SOAK_S` sets the drive (default 600 s: a minute at 10×; the closing
/// note's hour: 3600), `LIDAR_INS_SOAK_SPEED` the multiple of real time (default 10).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_long_drive_at_ten_times_real_time_keeps_every_process_flat() {
    let env = |k: &str, d: f64| std::env::var(k).map_or(d, |v| v.parse().unwrap());
    let (drive_s, speed) = (
        env("LIDAR_INS_SOAK_S", 600.0),
        env("LIDAR_INS_SOAK_SPEED", 10.0),
    );
    let warm_s = f64::min(300.0, drive_s / 2.0);
    let _alone = SOAK.write().await;
    let t_sim = Instant::now();
    let l = layout_of("soak", soak_drive(drive_s, 23));
    println!(
        "soak: {drive_s} s drive ({} records, {} map planes) simulated in {:.1} s",
        l.records.len(),
        l.header.map.len(),
        t_sim.elapsed().as_secs_f64()
    );
    let mut procs = l.routers();
    procs.push(l.map_server());
    let name = "car-soak";
    let vehicle = Name::vehicle(name).unwrap();
    let http: Vec<String> = (0..4)
        .map(|_| format!("127.0.0.1:{}", common::free_port()))
        .collect();
    let fusion_cfg = cfg("vehicle/computer-b/fusion.toml");
    procs.push(l.stage("fusion", &fusion_cfg, name, &["--metrics", &http[0]]));
    let prop_cfg = cfg("vehicle/computer-a/propagator.toml");
    procs.push(l.stage("propagator", &prop_cfg, name, &["--metrics", &http[1]]));
    let ex_cfg = cfg("vehicle/computer-a/extractor.toml");
    for k in 0..2 {
        let (ks, m) = (k.to_string(), &http[2 + k]);
        let args = ["--shards", "2", "--serve", &ks, "--metrics", m];
        procs.push(l.stage(&format!("extractor-{k}"), &ex_cfg, name, &args));
    }
    let session = client(l.vehicle_port).await;
    let stages = [
        "fusion",
        "propagator",
        "extractor-0",
        "extractor-1",
        "map-server",
    ];
    wait_alive(&session, &vehicle, &stages.map(String::from)).await;
    let sim_cfg = cfg("vehicle/computer-a/vehicle-sim.toml");
    let pace = speed.to_string();
    let sim_args = ["--speed", &pace, "--shards", "2"];
    procs.push(l.stage("vehicle-sim", &sim_cfg, name, &sim_args));

    let imu_total = log_counts(&l.records).imu;
    let clock = DriveClock {
        metrics: http[1].clone(),
        imu_total,
        drive_s,
    };
    let tracks = soak_watch(&mut procs, &clock, drive_s / speed).await;
    soak_report_memory(&tracks, warm_s);
    soak_check_counters(&l, &http);
    soak_report_router_drops(&l);
    let (ended, mut running): (Vec<&mut Proc>, Vec<&mut Proc>) = procs
        .iter_mut()
        .partition(|p| ["vehicle-sim", "fusion"].contains(&&*p.name));
    for p in ended {
        let log = std::fs::read_to_string(l.dir.join(format!("{}.log", p.name))).unwrap();
        assert!(!log.contains("panicked"), "{} panicked:\n{log}", p.name);
    }
    assert_no_panic(&l.dir, &mut running);
    session.close().await.unwrap();
}

/// The soak runs alone: it loads both cores on purpose, and the other tests of this file time
/// what they see (each holds the read side).
static SOAK: tokio::sync::RwLock<()> = tokio::sync::RwLock::const_new(());

/// Drive time as the propagator has heard it: its IMU samples so far, of the log's (wall
/// time would count the source's loading and any stall as driving).
struct DriveClock {
    metrics: String,
    imu_total: u64,
    drive_s: f64,
}

impl DriveClock {
    fn now_s(&self) -> Option<f64> {
        let page = http_get(&self.metrics, "/metrics")?.1;
        let imu = metric_sum(&page, "lins_messages_received_total", &[("input", "imu")]);
        Some(imu / self.imu_total as f64 * self.drive_s)
    }
}

/// Every process's RSS every 2 s of wall time while the simulated vehicle drives, against
/// drive time (`clock`); then waits for fusion to finish (its end-of-log). `wall_s`: the
/// drive's length in wall time.
async fn soak_watch(procs: &mut [Proc], clock: &DriveClock, wall_s: f64) -> Vec<RssTrack> {
    let mut tracks: Vec<RssTrack> = procs
        .iter()
        .map(|p| RssTrack {
            name: p.name.clone(),
            pid: p.child.id(),
            samples: Vec::new(),
        })
        .collect();
    let t0 = Instant::now();
    let limit = Duration::from_secs_f64(wall_s * 1.5 + 60.0);
    let mut at = 0.0;
    loop {
        let mut done = |n: &str| {
            let p = procs.iter_mut().find(|p| p.name == n).unwrap();
            p.child.try_wait().unwrap().is_some()
        };
        let (driving, fused) = (!done("vehicle-sim"), done("fusion"));
        if !driving && fused {
            break;
        }
        // the drive's memory, up to 5 s of drive before its end: as the source goes the others
        // tear their links down, and the routers page in their link-closing code then (router A
        // +0.8 MB at the end of a 600 s drive, router B +0.7 MB file-backed at the end of an
        // hour, each flat before)
        if driving {
            at = clock.now_s().unwrap_or(at);
        }
        if driving && at < clock.drive_s - 5.0 {
            for t in &mut tracks {
                if let Some((kb, anon)) = rss_kb(t.pid) {
                    t.samples.push((at, kb, anon));
                }
            }
        }
        assert!(t0.elapsed() < limit, "the soak's drive did not end");
        tokio::time::sleep(Duration::from_secs(2)).await;
    }
    for p in procs
        .iter_mut()
        .filter(|p| ["vehicle-sim", "fusion"].contains(&&*p.name))
    {
        assert!(p.child.wait().unwrap().success(), "{} failed", p.name);
    }
    tracks
}

/// Each process's RSS after the warm-up (start, peak, end, growth), asserted flat.
fn soak_report_memory(tracks: &[RssTrack], warm_s: f64) {
    let mut flat = true;
    for t in tracks {
        let (first, max, last, growth) = t.after(warm_s);
        let (anon0, anon1) = t.anon_after(warm_s);
        let mb = |kb: u64| kb as f64 / 1024.0;
        println!(
            "  {:14} RSS at {warm_s:.0} s {:7.1} MB, peak after {:7.1} MB, at the end {:7.1} MB: \
             {:+.2} % ({} samples); anonymous {:.1} → {:.1} MB",
            t.name,
            mb(first),
            mb(max),
            mb(last),
            growth * 100.0,
            t.samples.len(),
            mb(anon0),
            mb(anon1)
        );
        flat &= growth <= 0.05;
        if growth > 0.02 {
            println!("    {}", t.series(10));
        }
    }
    assert!(
        flat,
        "a process's RSS grew by more than 5 % after the warm-up"
    );
}

/// What each router says it dropped (`lins_router_dropped_messages_total`), printed: the
/// sensor messages lost on their way are dropped here or in the sending process's own queue.
fn soak_report_router_drops(l: &Layout) {
    for name in ["router-fleet", "router-b", "router-a"] {
        let log = std::fs::read_to_string(l.dir.join(format!("{name}.log"))).unwrap();
        let addr = log
            .split("metrics on http://")
            .nth(1)
            .and_then(|r| r.split('/').next())
            .unwrap_or_else(|| panic!("{name} names no metrics address:\n{log}"));
        let page = http_get(addr, "/metrics").expect("a router's /metrics").1;
        let n = |labels: &[(&str, &str)]| {
            metric_sum(&page, "lins_router_dropped_messages_total", labels) as u64
        };
        println!(
            "  {name}: dropped {} messages by congestion ({} of them puts), {} by access control",
            n(&[("reason", "congestion")]),
            n(&[("reason", "congestion"), ("message", "put")]),
            n(&[("reason", "access-control")]),
        );
    }
}

/// The counters of the path, against the log and against each other (see the soak test).
fn soak_check_counters(l: &Layout, http: &[String]) {
    let sent = log_counts(&l.records);
    let fusion_log = std::fs::read_to_string(l.dir.join("fusion.log")).unwrap();
    let page = |a: &str| http_get(a, "/metrics").expect("a stage's /metrics").1;
    let (prop, ex) = (page(&http[1]), [page(&http[2]), page(&http[3])]);
    let ex_sum = |name: &str| -> u64 { ex.iter().map(|p| metric_sum(p, name, &[]) as u64).sum() };
    let (recv, missing) = (
        "lins_messages_received_total",
        "lins_messages_missing_total",
    );
    let imu = [("input", "imu")];
    let f = |k: &str| fusion_count(&fusion_log, k);
    let arrived = [
        ("IMU at fusion", f("imu"), f("imu_missing"), sent.imu),
        (
            "wheel speed at fusion",
            f("odom"),
            f("odom_missing"),
            sent.odom,
        ),
        ("GNSS at fusion", f("gnss"), f("gnss_missing"), sent.gnss),
        (
            "IMU at the propagator",
            metric_sum(&prop, recv, &imu) as u64,
            metric_sum(&prop, missing, &imu) as u64,
            sent.imu,
        ),
        (
            "scans at the extractors",
            ex_sum(recv),
            ex_sum(missing),
            sent.scans,
        ),
    ];
    for (what, got, gaps, of) in arrived {
        println!(
            "  {what}: {got} of {of} arrived, {gaps} counted missing, {} lost at the end",
            of as i64 - (got + gaps) as i64
        );
    }
    let (lines_out, rebases) = (
        ex_sum("lins_messages_published_total"),
        metric_sum(&prop, "lins_propagator_rebases_total", &[]) as u64,
    );
    let refused = metric_sum(&prop, "lins_messages_rejected_total", &[]) as u64
        + ex_sum("lins_messages_rejected_total");
    println!(
        "  lines: {lines_out} out of the extractors, {} at fusion; \
         snapshots: {} from fusion, {rebases} re-bases; refused: fusion {}, others {refused}",
        f("lines"),
        f("snapshots"),
        f("rejected"),
    );
    // every sample arrived or was counted missing; only the last of a stream (one per scan
    // shard) can go unnoticed, having no successor to show its gap
    for (what, got, gaps, of) in arrived {
        let accounted = got + gaps;
        assert!(
            accounted <= of && of - accounted <= 2,
            "{what}: {got} arrived + {gaps} counted missing of {of} sent"
        );
    }
    assert_eq!(
        f("lines"),
        lines_out,
        "lines at fusion (they block: none lost)"
    );
    assert_eq!(rebases, f("snapshots"), "snapshots at the propagator");
    assert_eq!((f("rejected"), refused), (0, 0), "refused");
}
