//! `lidar-ins bench map --planes N`: the map stores at city scale. A grid of 60 m blocks on a
//! 100 m pitch (4 façades each) is loaded into each backend; then measured in the store (no
//! Zenoh): start to first answer (open + first region query), region queries of r = 100 m (also
//! through Zenoh: a map server and a client on loopback), 10-plane updates acknowledged
//! durably, concurrent senders on distinct tiles (in the store, and through Zenoh: each sender a
//! client session of its own, the map server applying for all), and this process's peak RSS.

use crate::map::update::{Limits, MapOp, MapUpdate, TileVersion, UpdateAck};
use crate::map::Plane;
use crate::store::{map_file, MapBackend, StoreConfig};
use anyhow::{Context as _, Result};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::time::Instant;

#[derive(Debug, Clone, Serialize)]
pub struct MapBench {
    pub backend: String,
    pub planes: usize,
    pub load_s: f64,
    pub start_to_first_answer_ms: f64,
    pub region_r100_p50_us: f64,
    pub region_r100_p99_us: f64,
    pub region_r100_planes_mean: f64,
    /// The same queries through Zenoh: a map server on the store, a client session on loopback
    /// TCP (query, store, reply, decode).
    pub zenoh_region_r100_p50_us: f64,
    pub zenoh_region_r100_p99_us: f64,
    pub update_10_planes_p50_ms: f64,
    pub update_10_planes_p99_ms: f64,
    pub senders: usize,
    pub concurrent_updates_per_s: f64,
    pub concurrent_all_applied: bool,
    /// The same senders (on other tiles) through Zenoh: a session each, a map server on the
    /// store (query, store, durable commit, reply), as a deployed fleet sends.
    pub zenoh_concurrent_updates_per_s: f64,
    pub zenoh_concurrent_all_applied: bool,
    /// Peak resident memory of this process (the embedded store's; a PostgreSQL server's own
    /// memory is not in it), MB.
    pub peak_rss_mb: f64,
}

/// The walls of block (i, j): 4 façades of a 60 m square at (100 i, 100 j).
fn block(i: u32, j: u32, first_id: u32) -> [Plane; 4] {
    let (n, e) = (100.0 * i as f64, 100.0 * j as f64);
    let c = [
        [n, e],
        [n, e + 60.0],
        [n + 60.0, e + 60.0],
        [n + 60.0, e],
        [n, e],
    ];
    std::array::from_fn(|k| Plane {
        sigma_d: 0.05,
        sigma_normal: 0.002,
        ..Plane::vertical_wall(first_id + k as u32, c[k], c[k + 1], -12.0, 1.0)
    })
}

/// About `n` planes: a square grid of blocks.
pub fn city(n: usize) -> Vec<Plane> {
    let side = ((n as f64 / 4.0).sqrt().ceil() as u32).max(1);
    let mut out = Vec::with_capacity(n + 4);
    'grid: for i in 0..side {
        for j in 0..side {
            if out.len() >= n {
                break 'grid;
            }
            out.extend(block(i, j, out.len() as u32 + 1));
        }
    }
    out.truncate(n);
    out
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn applied(ack: UpdateAck) -> Result<Vec<TileVersion>> {
    match ack {
        UpdateAck::Applied { tiles, .. } => Ok(tiles),
        other => anyhow::bail!("bench update not applied: {other:?}"),
    }
}

/// Run the benchmark on `cfg` (an empty store).
pub fn bench_store(
    cfg: &StoreConfig,
    backend: &str,
    planes: usize,
    senders: usize,
) -> Result<MapBench> {
    let map = city(planes);
    let side_m = 100.0 * ((planes as f64 / 4.0).sqrt().ceil());
    let t = Instant::now();
    cfg.open()?.load(&map_file(0, None, map.clone()))?;
    let load_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut s = cfg.open()?;
    s.warm_index()?;
    s.region([side_m / 2.0, side_m / 2.0], 100.0)?;
    let start_ms = t.elapsed().as_secs_f64() * 1e3;
    let (p50, p99, mean) = region_queries(s.as_mut(), side_m)?;
    let z = zenoh_bench(cfg, side_m, &map, 1000, 0)?;
    let (u50, u99) = updates_of_10(s.as_mut(), &map)?;
    let (rate, all) = concurrent(cfg, &map, senders)?;
    // last: its thousand updates would stand in the way of the figures above
    let zs = zenoh_bench(cfg, side_m, &map, 0, senders)?;
    Ok(MapBench {
        backend: backend.into(),
        planes: map.len(),
        load_s,
        start_to_first_answer_ms: start_ms,
        region_r100_p50_us: p50,
        region_r100_p99_us: p99,
        region_r100_planes_mean: mean,
        zenoh_region_r100_p50_us: z.region_p50_us,
        zenoh_region_r100_p99_us: z.region_p99_us,
        update_10_planes_p50_ms: u50,
        update_10_planes_p99_ms: u99,
        senders,
        concurrent_updates_per_s: rate,
        concurrent_all_applied: all,
        zenoh_concurrent_updates_per_s: zs.updates_per_s,
        zenoh_concurrent_all_applied: zs.all_applied,
        peak_rss_mb: peak_rss_mb(),
    })
}

fn region_queries(s: &mut dyn MapBackend, side_m: f64) -> Result<(f64, f64, f64)> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (mut us, mut found) = (Vec::new(), 0usize);
    for _ in 0..2000 {
        let c = [rng.random_range(0.0..side_m), rng.random_range(0.0..side_m)];
        let t = Instant::now();
        found += s.region(c, 100.0)?.planes.len();
        us.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let mean = found as f64 / us.len() as f64;
    Ok((percentile(&mut us, 0.5), percentile(&mut us, 0.99), mean))
}

/// What the bench measures through Zenoh.
struct ZenohFigures {
    region_p50_us: f64,
    region_p99_us: f64,
    updates_per_s: f64,
    all_applied: bool,
}

/// Through Zenoh, sessions of this process on loopback TCP (scouting off) with a map server on
/// the store: `queries` region queries from one client (p50, p99 in µs; NaN for none), then
/// `senders` clients of a session each sending 10 one-plane updates to their own tile (tiles
/// the in-store senders do not use), all at once: updates per second over all, and whether
/// every one was applied.
fn zenoh_bench(
    cfg: &StoreConfig,
    side_m: f64,
    map: &[Plane],
    queries: usize,
    senders: usize,
) -> Result<ZenohFigures> {
    use crate::service::{map_client::fetch_map, map_server, open_session, Ctx, ZenohOpts};
    let mine = tiles_of_senders(map, senders, senders)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let port = std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port();
        let ep = format!("tcp/127.0.0.1:{port}");
        let server = open_session(&ZenohOpts {
            listen: vec![ep.clone()],
            ..Default::default()
        })
        .await?;
        let client_opts = ZenohOpts {
            connect: vec![ep],
            ..Default::default()
        };
        let client = open_session(&client_opts).await?;
        let (stop_tx, stop) = tokio::sync::watch::channel(false);
        let serve = map_server::MapServe {
            store: cfg.clone(),
            seed: None,
            limits: Default::default(),
            changes: Default::default(),
        };
        let ctx = Ctx {
            session: server.clone(),
            vehicle: crate::msg::keys::fleet(),
            telemetry: Default::default(),
            stop,
        };
        let task = tokio::spawn(map_server::run(ctx, serve));
        let t0 = Instant::now();
        while fetch_map(&client, [side_m / 2.0, side_m / 2.0], 100.0)
            .await
            .is_err()
        {
            anyhow::ensure!(t0.elapsed().as_secs() < 30, "the map server did not answer");
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let mut us = Vec::new();
        for _ in 0..queries {
            let c = [rng.random_range(0.0..side_m), rng.random_range(0.0..side_m)];
            let t = Instant::now();
            fetch_map(&client, c, 100.0).await?;
            us.push(t.elapsed().as_secs_f64() * 1e6);
        }
        let mut sessions = Vec::new();
        for _ in 0..senders {
            sessions.push(open_session(&client_opts).await?);
        }
        // each session's route to the server's queryable is in place before the clock starts
        for s in &sessions {
            fetch_map(s, [side_m / 2.0, side_m / 2.0], 1.0).await?;
        }
        let t = Instant::now();
        let sent = sessions.iter().zip(&mine).enumerate().map(|(k, (s, p))| {
            let s = s.clone();
            let p = *p;
            tokio::spawn(async move { send_ten_zenoh(&s, k, &p).await })
        });
        let sent: Vec<_> = sent.collect();
        let mut all_applied = true;
        for h in sent {
            all_applied &= matches!(h.await, Ok(Ok(())));
        }
        let updates_per_s = (senders * 10) as f64 / t.elapsed().as_secs_f64();
        let (region_p50_us, region_p99_us) = match us.is_empty() {
            true => (f64::NAN, f64::NAN),
            false => (percentile(&mut us, 0.5), percentile(&mut us, 0.99)),
        };
        for s in sessions {
            s.close().await.map_err(anyhow::Error::msg)?;
        }
        let _ = stop_tx.send(true);
        task.await??;
        client.close().await.map_err(anyhow::Error::msg)?;
        server.close().await.map_err(anyhow::Error::msg)?;
        Ok(ZenohFigures {
            region_p50_us,
            region_p99_us,
            updates_per_s,
            all_applied,
        })
    })
}

/// One plane in each of `n` tiles of the city, after the first tile and the next `skip`
/// (the first is the 10-plane updates' tile).
fn tiles_of_senders(map: &[Plane], skip: usize, n: usize) -> Result<Vec<Plane>> {
    let mut by_tile: std::collections::BTreeMap<_, Plane> = Default::default();
    for p in map {
        by_tile.entry(crate::map::update::tile_of(p)).or_insert(*p);
    }
    let mine: Vec<Plane> = by_tile.values().skip(1 + skip).take(n).copied().collect();
    anyhow::ensure!(mine.len() == n, "the city has fewer tiles than senders");
    Ok(mine)
}

/// 50 updates changing the same 10 planes (of one tile) by a centimetre each time.
fn updates_of_10(s: &mut dyn MapBackend, map: &[Plane]) -> Result<(f64, f64)> {
    let tile = crate::map::update::tile_of(&map[0]);
    let ten: Vec<Plane> = map
        .iter()
        .filter(|p| crate::map::update::tile_of(p) == tile)
        .take(10)
        .copied()
        .collect();
    let mut seen = Vec::new();
    let mut ms = Vec::new();
    for k in 0..50 {
        let ops = ten
            .iter()
            .map(|p| {
                MapOp::Change(Plane {
                    sigma_d: p.sigma_d + 0.001 * (k + 1) as f64,
                    ..*p
                })
            })
            .collect();
        let up = MapUpdate {
            id: format!("bench-10-{k}"),
            sender: "bench".into(),
            comment: String::new(),
            expected_tiles: seen.clone(),
            ops,
        };
        let t = Instant::now();
        seen = applied(s.apply(&up, 0, &Limits::default())?)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok((percentile(&mut ms, 0.5), percentile(&mut ms, 0.99)))
}

/// `senders` threads, each with its own connection and its own tile, 10 one-plane updates
/// each: updates per second over all, and whether every one was applied.
fn concurrent(cfg: &StoreConfig, map: &[Plane], senders: usize) -> Result<(f64, bool)> {
    let mine = tiles_of_senders(map, 0, senders)?;
    let stores = mine
        .iter()
        .map(|_| cfg.open())
        .collect::<Result<Vec<_>, _>>()?;
    let t = Instant::now();
    let results: Vec<Result<()>> = std::thread::scope(|sc| {
        let handles: Vec<_> = stores
            .into_iter()
            .zip(&mine)
            .enumerate()
            .map(|(k, (mut s, p))| sc.spawn(move || send_ten(s.as_mut(), k, p)))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("sender panicked")))
            })
            .collect()
    });
    let rate = (senders * 10) as f64 / t.elapsed().as_secs_f64();
    Ok((rate, results.iter().all(|r| r.is_ok())))
}

/// Sender `k`'s `j`-th update of its plane `p` (a millimetre more of `sigma_d` each time), at
/// the tile versions `seen`.
fn nth_update(k: usize, j: usize, p: &Plane, seen: Vec<TileVersion>) -> MapUpdate {
    MapUpdate {
        id: format!("bench-c-{k}-{j}"),
        sender: format!("sender-{k}"),
        comment: String::new(),
        expected_tiles: seen,
        ops: vec![MapOp::Change(Plane {
            sigma_d: p.sigma_d + 0.001 * (j + 1) as f64,
            ..*p
        })],
    }
}

fn send_ten(s: &mut dyn MapBackend, k: usize, p: &Plane) -> Result<()> {
    let mut seen = Vec::new();
    for j in 0..10 {
        seen = applied(s.apply(&nth_update(k, j, p, seen), 0, &Limits::default())?)?;
    }
    Ok(())
}

/// [`send_ten`] through a map server (ids of their own: `bench-z-`).
async fn send_ten_zenoh(s: &zenoh::Session, k: usize, p: &Plane) -> Result<()> {
    let mut seen = Vec::new();
    for j in 0..10 {
        let up = MapUpdate {
            id: format!("bench-z-{k}-{j}"),
            ..nth_update(k, j, p, seen)
        };
        let wait = std::time::Duration::from_secs(30);
        seen = applied(crate::service::map_server::send_update(s, &up, wait).await?)?;
    }
    Ok(())
}

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Both backends: SQLite in a temporary folder, and PostgreSQL when `pg` (a connection string
/// without dbname; default `$LIDAR_INS_PG`) is given: a fresh database `bench_map_<pid>` there.
pub fn bench_map(planes: usize, senders: usize, pg: Option<String>) -> Result<Vec<MapBench>> {
    let pg = pg.or_else(|| std::env::var("LIDAR_INS_PG").ok());
    let pg = pg.as_deref();
    let dir = tempfile::Builder::new()
        .prefix("lidar-ins-bench-map-")
        .tempdir()?;
    let sqlite = StoreConfig::Sqlite {
        path: dir.path().join("map.db"),
    };
    let mut out = vec![bench_store(&sqlite, "sqlite", planes, senders)?];
    if let Some(base) = pg {
        let db = format!("bench_map_{}", std::process::id());
        let mut admin =
            ::postgres::Client::connect(&format!("{base} dbname=postgres"), ::postgres::NoTls)
                .with_context(|| format!("PostgreSQL at '{base}'"))?;
        admin.batch_execute(&format!("DROP DATABASE IF EXISTS {db}"))?;
        admin.batch_execute(&format!("CREATE DATABASE {db}"))?;
        let cfg = StoreConfig::Postgres {
            url: format!("{base} dbname={db}"),
        };
        let r = bench_store(&cfg, "postgres", planes, senders);
        admin.batch_execute(&format!("DROP DATABASE IF EXISTS {db}"))?;
        out.push(r?);
    }
    Ok(out)
}
