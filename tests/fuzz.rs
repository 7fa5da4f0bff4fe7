//! Fuzzing of every decoder of outside input (issue 15 §2): wire messages, the JSON-Lines log,
//! CARMEN logs, CDR, rosbag2 MCAP and sqlite3 bags, the extractor on arbitrary scans, and map
//! updates. Each target runs `LIDAR_INS_FUZZ_INPUTS` inputs (default 100 000) from seeds made by
//! the project's writers and simulator, mutated; no input may panic, take longer than
//! [`engine::HANG_LIMIT`] or allocate beyond the target's bound. The seed is printed
//! (`LIDAR_INS_FUZZ_SEED`); a failure prints the command that replays its input.
//! Long run: `LIDAR_INS_FUZZ_INPUTS=10000000 cargo test --release --test fuzz -- --nocapture`.

#[path = "fuzz/engine.rs"]
mod engine;
#[path = "fuzz/extract.rs"]
mod extract;
#[path = "fuzz/gen.rs"]
mod gen;
#[path = "fuzz/logs.rs"]
mod logs;
#[path = "fuzz/map_update.rs"]
mod map_update;
#[path = "fuzz/regressions.rs"]
mod regressions;
#[path = "fuzz/ros.rs"]
mod ros;
#[path = "fuzz/seeds.rs"]
mod seeds;
#[path = "fuzz/wire.rs"]
mod wire;

use engine::fuzz;

#[global_allocator]
static ALLOC: engine::Accounting = engine::Accounting;

#[test]
fn wire() {
    fuzz(wire::target(), wire::check);
}

#[test]
fn log() {
    let dir = seeds::scratch("log");
    fuzz(logs::log_target(), |d| logs::log_check(dir.path(), d));
}

#[test]
fn carmen() {
    let dir = seeds::scratch("carmen");
    fuzz(logs::carmen_target(), |d| logs::carmen_check(dir.path(), d));
}

#[test]
fn extractor() {
    let mut ex = extract::Extractors::default();
    fuzz(extract::target(), |d| ex.check(d));
}

#[test]
fn map_update() {
    let dir = seeds::scratch("map");
    fuzz(map_update::target(), |d| map_update::check(dir.path(), d));
}

#[test]
fn cdr() {
    fuzz(ros::cdr_target(), ros::cdr_check);
}

#[test]
fn ros_mcap() {
    let bag = ros::McapDir::new();
    fuzz(ros::mcap_target(), |d| bag.check(d));
}

#[test]
fn ros_db3() {
    let dir = seeds::scratch("db3");
    fuzz(ros::db3_target(), |d| ros::db3_check(dir.path(), d));
}
