//! Shared by the integration tests: simulated drives, temporary folders, trajectory equality.
// each test binary uses its own subset of these
#![allow(dead_code, unused_macros)]

use lidar_ins::log::{Header, Record};
use lidar_ins::replay::Row;
use lidar_ins::sim::scenario::Scenario;
use lidar_ins::sim::sensors::{simulate, ScanPolicy};

/// Each store test case `f(&StoreConfig)` as two tests, `sqlite::f` and `postgres::f` (skipped
/// without a PostgreSQL, see [`postgres_config`]); the calling file imports `sqlite_config`
/// and `postgres_config`.
macro_rules! on_both_backends {
    ($($case:ident),* $(,)?) => {
        mod sqlite {
            $(#[test] fn $case() { let (c, _d) = super::sqlite_config(stringify!($case)); super::$case(&c); })*
        }
        mod postgres {
            $(#[test] fn $case() { if let Some(c) = super::postgres_config(stringify!($case)) { super::$case(&c); } })*
        }
    };
}

/// A built-in scenario (or TOML file) shortened to `seconds` (`None`: the whole drive).
pub fn scenario(name: &str, seconds: Option<f64>) -> Scenario {
    let mut sc = Scenario::load(name).unwrap_or_else(|e| panic!("scenario {name}: {e}"));
    if seconds.is_some() {
        sc.duration_s = seconds;
    }
    sc
}

/// A scenario's first `seconds` simulated with `seed`, every scan in the log.
pub fn drive(name: &str, seconds: f64, seed: u64) -> (Header, Vec<Record>) {
    drive_with(name, seconds, seed, ScanPolicy::All)
}

pub fn drive_with(
    name: &str,
    seconds: f64,
    seed: u64,
    policy: ScanPolicy,
) -> (Header, Vec<Record>) {
    let sc = scenario(name, Some(seconds));
    simulate(&sc, seed, policy, 10.0).unwrap_or_else(|e| panic!("simulate {name}: {e}"))
}

/// A temporary folder, removed when dropped.
pub fn temp_dir(tag: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("lidar-ins-{tag}-"))
        .tempdir()
        .unwrap()
}

/// A log file of a header and its records.
pub fn write_log(path: &std::path::Path, h: &Header, recs: &[Record]) {
    lidar_ins::log::write_log(path, h, recs).unwrap();
}

/// Positions, velocities, attitudes to 1e-9 and position covariances to 1e-12, row by row.
pub fn assert_same_trajectory(rows: &[Row], offline: &[Row], what: &str) {
    assert_eq!(rows.len(), offline.len(), "{what}: row count");
    for (a, b) in rows.iter().zip(offline) {
        assert_eq!(a.t_ns, b.t_ns, "{what}");
        assert!(
            (a.p_g_i - b.p_g_i).norm() < 1e-9,
            "{what} at {}: {:?} vs {:?}",
            a.t_ns,
            a.p_g_i,
            b.p_g_i
        );
        assert!((a.v_g_i - b.v_g_i).norm() < 1e-9, "{what} at {}", a.t_ns);
        assert!(a.q_g_i.angle_to(&b.q_g_i) < 1e-9, "{what} at {}", a.t_ns);
        assert!((a.p_pos - b.p_pos).norm() < 1e-12, "{what} at {}", a.t_ns);
    }
}

/// A TCP port free on loopback now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The Python with the independent tools (tests/python/requirements.txt): `$LIDAR_INS_PYTHON`,
/// else the venv tests/run makes in target/pyenv.
pub fn python() -> std::path::PathBuf {
    let p = std::env::var_os("LIDAR_INS_PYTHON").map_or_else(
        || std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/pyenv/bin/python"),
        std::path::PathBuf::from,
    );
    assert!(
        p.exists(),
        "Python for the independent tools not found at {}: run tests/run (it creates the venv \
         and installs tests/python/requirements.txt), or set LIDAR_INS_PYTHON",
        p.display()
    );
    p
}

/// A map store in a fresh SQLite file, in the folder returned with it.
pub fn sqlite_config(tag: &str) -> (lidar_ins::store::StoreConfig, tempfile::TempDir) {
    let dir = temp_dir(&format!("db-{tag}"));
    let path = dir.path().join("map.db");
    (lidar_ins::store::StoreConfig::Sqlite { path }, dir)
}

/// A fresh database on the test server (`tests/services.sh`), or None (skip) when none is
/// configured and none is required.
pub fn postgres_config(tag: &str) -> Option<lidar_ins::store::StoreConfig> {
    let Ok(base) = std::env::var("LIDAR_INS_PG") else {
        assert!(
            std::env::var_os("LIDAR_INS_REQUIRE_PG").is_none(),
            "LIDAR_INS_REQUIRE_PG is set but LIDAR_INS_PG is not: no PostgreSQL to test on"
        );
        eprintln!("skipped: set LIDAR_INS_PG (tests/services.sh) to test the PostgreSQL store");
        return None;
    };
    let db = format!("t_{tag}_{}", std::process::id());
    let mut admin =
        ::postgres::Client::connect(&format!("{base} dbname=postgres"), ::postgres::NoTls)
            .unwrap_or_else(|e| panic!("PostgreSQL at '{base}': {e}"));
    admin
        .batch_execute(&format!("DROP DATABASE IF EXISTS {db}"))
        .unwrap();
    admin
        .batch_execute(&format!("CREATE DATABASE {db}"))
        .unwrap();
    Some(lidar_ins::store::StoreConfig::Postgres {
        url: format!("{base} dbname={db}"),
    })
}

/// `log` replayed with GNSS + LIDAR from data only (no initial state), on the 10 Hz grid.
pub fn run_from_data(
    h: &Header,
    recs: &[Record],
    cfg: &lidar_ins::fusion::navigator::NavigatorConfig,
    kidnap: Option<lidar_ins::selfinit::Kidnap>,
) -> lidar_ins::selfinit::SelfRun {
    lidar_ins::selfinit::run_self(
        h,
        recs,
        lidar_ins::replay::Aiding::GnssLidar,
        lidar_ins::eval::EPOCH_NS,
        cfg,
        kidnap,
    )
    .unwrap()
}
