//! The map store's one test suite, run on both backends: SQLite (a real file) and PostgreSQL
//! (a real server: `tests/services.sh` starts one and exports `LIDAR_INS_PG`; each test makes
//! its own database). Without `LIDAR_INS_PG` the PostgreSQL cases skip, unless
//! `LIDAR_INS_REQUIRE_PG` is set (as `tests/run` does): then they fail.

use lidar_ins::conventions::Vec3;
use lidar_ins::map::update::{tile_of, Limits, MapOp, MapUpdate, TileVersion, UpdateAck};
use lidar_ins::map::{Plane, Rect};
use lidar_ins::store::postgres::PgStore;
use lidar_ins::store::{revert_update, MapBackend, Request, StoreConfig, StoreError};

#[macro_use]
mod common;
use common::{postgres_config, sqlite_config};

/// A wall of 20 m along east at `north`, starting at `east`.
fn wall(id: u32, north: f64, east: f64) -> Plane {
    Plane {
        sigma_d: 0.03,
        sigma_normal: 0.0035,
        ..Plane::vertical_wall(id, [north, east], [north, east + 20.0], -10.0, 1.0)
    }
}

/// 50 walls 100 m apart northwards (ids 1..=50; wall k in tile [⌊100(k-1)/250⌋, 0]).
fn city() -> Vec<Plane> {
    (0..50)
        .map(|k| wall(k + 1, 100.0 * k as f64 + 5.0, 10.0))
        .collect()
}

fn update(id: &str, expected: &[TileVersion], ops: Vec<MapOp>) -> MapUpdate {
    MapUpdate {
        id: id.into(),
        sender: "vehicle-7".into(),
        comment: format!("test {id}"),
        expected_tiles: expected.to_vec(),
        ops,
    }
}

fn ids(s: &mut dyn MapBackend, center: [f64; 2], r: f64) -> Vec<u32> {
    s.region(center, r)
        .unwrap()
        .planes
        .iter()
        .map(|p| p.id)
        .collect()
}

/// A fresh store with the city loaded (base version 0).
fn loaded(cfg: &StoreConfig) -> Box<dyn MapBackend> {
    let mut s = cfg.open().unwrap();
    let file = lidar_ins::store::map_file(0, None, city());
    s.load(&file).unwrap();
    s
}

fn applied(ack: &UpdateAck) -> (u64, Vec<TileVersion>) {
    match ack {
        UpdateAck::Applied { version, tiles } => (*version, tiles.clone()),
        other => panic!("not applied: {other:?}"),
    }
}

fn rejected(ack: UpdateAck) -> String {
    match ack {
        UpdateAck::Rejected { reason } => reason,
        other => panic!("not rejected: {other:?}"),
    }
}

fn load_query_export(cfg: &StoreConfig) {
    let mut s = loaded(cfg);
    assert_eq!(ids(s.as_mut(), [1005.0, 20.0], 60.0), vec![11]);
    assert_eq!(ids(s.as_mut(), [1005.0, 20.0], 150.0), vec![10, 11, 12]);
    assert!(ids(s.as_mut(), [1000.0, 500.0], 100.0).is_empty());
    // a footprint touching the square's edge is in: the exact test, not the index's bounds
    assert_eq!(ids(s.as_mut(), [1005.0, 60.0], 30.0), vec![11]);
    assert_eq!(ids(s.as_mut(), [1005.0, 60.001], 29.999), Vec::<u32>::new());
    let r = s.region([0.0, 0.0], 100.0).unwrap();
    assert_eq!((r.version, r.tiles.len()), (0, 0), "no tile changed yet");
    let back = s.export().unwrap();
    assert_eq!(back.planes, city());
    assert_eq!(s.summary().unwrap().planes, 50);
    let again = s.load(&lidar_ins::store::map_file(0, None, city()));
    assert!(again.is_err(), "a second load into a full store is refused");
}

fn updates_of_different_tiles_never_conflict(cfg: &StoreConfig) {
    let mut s = loaded(cfg);
    let t_south = tile_of(&wall(1, 5.0, 10.0));
    let t_north = tile_of(&wall(50, 4905.0, 10.0));
    assert_ne!(t_south, t_north);
    // two senders who both saw the map at version 0
    let a = update("a", &[], vec![MapOp::Change(wall(1, 6.0, 10.0))]);
    let b = update("b", &[], vec![MapOp::Retire(50)]);
    let (va, ta) = applied(&s.apply(&a, 1, &Limits::default()).unwrap());
    let (vb, tb) = applied(&s.apply(&b, 2, &Limits::default()).unwrap());
    assert!(vb > va);
    assert_eq!(
        ta,
        vec![TileVersion {
            tile: t_south,
            version: va
        }]
    );
    assert_eq!(
        tb,
        vec![TileVersion {
            tile: t_north,
            version: vb
        }]
    );
    // a third who saw tile south at 0 conflicts, and learns its version
    let c = update("c", &[], vec![MapOp::Retire(2)]);
    let ack = s.apply(&c, 3, &Limits::default()).unwrap();
    assert_eq!(ack, UpdateAck::Conflict { tiles: ta.clone() });
    let c2 = update("c2", &ta, vec![MapOp::Retire(2)]);
    applied(&s.apply(&c2, 4, &Limits::default()).unwrap());
    let r = s.region([0.0, 0.0], 100.0).unwrap();
    assert_eq!(r.version, vb + 1);
    assert_eq!(r.tiles.len(), 1);
    assert_eq!(r.planes.iter().map(|p| p.id).collect::<Vec<_>>(), vec![1]);
    assert_eq!(r.planes[0], wall(1, 6.0, 10.0));
}

fn rejections_name_the_plane_and_the_rule(cfg: &StoreConfig) {
    let mut s = loaded(cfg);
    let l = Limits::default();
    let dup = s.apply(
        &update("r1", &[], vec![MapOp::Add(wall(3, 9.0, 0.0))]),
        1,
        &l,
    );
    assert_eq!(
        rejected(dup.unwrap()),
        "plane 3: Add of a plane that exists"
    );
    let bad = Plane {
        d: -1.0,
        ..wall(77, 9.0, 0.0)
    };
    let why = rejected(
        s.apply(&update("r2", &[], vec![MapOp::Add(bad)]), 1, &l)
            .unwrap(),
    );
    assert!(why.starts_with("plane 77: d must be >= 0"), "{why}");
    let gone = s.apply(&update("r3", &[], vec![MapOp::Retire(999)]), 1, &l);
    assert!(rejected(gone.unwrap()).starts_with("plane 999: no such plane"));
    let many: Vec<MapOp> = (0..1001).map(|k| MapOp::Retire(k + 1)).collect();
    let why = rejected(s.apply(&update("r4", &[], many), 1, &l).unwrap());
    assert_eq!(why, "1001 operations: an update holds 1 to 1000");
    // tile [0, 0] holds walls 1..=3 (north 5, 105, 205 m): a limit of 4 planes per tile
    let tight = Limits {
        max_planes_per_tile: 4,
        ..l
    };
    let two = vec![
        MapOp::Add(wall(60, 30.0, 50.0)),
        MapOp::Add(wall(61, 40.0, 50.0)),
    ];
    let why = rejected(s.apply(&update("r5", &[], two), 1, &tight).unwrap());
    assert_eq!(
        why,
        "plane 60: tile [0, 0] would hold 5 planes, the limit is 4 per tile"
    );
    // nothing of a rejected update was applied
    assert_eq!(s.export().unwrap().planes, city());
    assert_eq!(s.summary().unwrap().version, 0);
    assert!(s.history(0).unwrap().is_empty());
}

fn a_repeated_id_gets_the_first_answer_and_applies_once(cfg: &StoreConfig) {
    let mut s = loaded(cfg);
    let up = update("once", &[], vec![MapOp::Add(wall(100, 12.0, 50.0))]);
    let first = s.apply(&up, 10, &Limits::default()).unwrap();
    applied(&first);
    drop(s);
    let mut s = cfg.open().unwrap(); // a restarted server
    assert_eq!(s.apply(&up, 20, &Limits::default()).unwrap(), first);
    assert_eq!(s.history(0).unwrap().len(), 1);
    assert_eq!(s.summary().unwrap().planes, 51);
    let other = update("once", &[], vec![MapOp::Retire(100)]);
    let why = rejected(s.apply(&other, 30, &Limits::default()).unwrap());
    assert_eq!(why, "update id 'once' was used for another update");
}

fn history_and_revert(cfg: &StoreConfig) {
    let mut s = loaded(cfg);
    let l = Limits::default();
    let (v1, t1) = applied(
        &s.apply(&update("h1", &[], vec![MapOp::Retire(1)]), 111, &l)
            .unwrap(),
    );
    let at_v1 = s.export().unwrap().planes;
    let ops = vec![
        MapOp::Add(wall(200, 20.0, 60.0)),
        MapOp::Change(wall(2, 106.0, 10.0)),
    ];
    applied(&s.apply(&update("h2", &t1, ops), 222, &l).unwrap());
    applied(
        &s.apply(&update("h3", &[], vec![MapOp::Retire(40)]), 333, &l)
            .unwrap(),
    );
    let h = s.history(0).unwrap();
    assert_eq!(
        h.iter().map(|e| e.id.as_str()).collect::<Vec<_>>(),
        ["h1", "h2", "h3"]
    );
    assert_eq!(
        (h[0].time_ns, h[0].sender.as_str(), h[0].comment.as_str()),
        (111, "vehicle-7", "test h1")
    );
    assert_eq!(h[0].changes[0].before, Some(wall(1, 5.0, 10.0)));
    assert_eq!(h[0].changes[0].after, None);
    assert_eq!(h[1].changes.len(), 2);
    let undo = revert_update(&s.history(v1).unwrap(), v1, "undo".into());
    assert_eq!(undo.ops.len(), 3, "{:?}", undo.ops);
    applied(&s.apply(&undo, 444, &l).unwrap());
    assert_eq!(s.export().unwrap().planes, at_v1);
    assert_eq!(
        s.history(0).unwrap().len(),
        4,
        "the revert is an update of its own"
    );
}

/// Senders on distinct tiles, each with its own connection, at once: all applied, each once.
fn concurrent_senders_on_distinct_tiles(cfg: &StoreConfig) {
    drop(loaded(cfg));
    let senders = 8;
    let per = 5;
    std::thread::scope(|sc| {
        for k in 0..senders {
            sc.spawn(move || {
                let mut s = cfg.open().unwrap();
                let mut seen: Vec<TileVersion> = vec![];
                for j in 0..per {
                    // sender k works in its own tile, 2 km east of the others': it knows the
                    // tile's version from its own previous update, and nobody else's matters
                    let p = wall(1000 + k * 100 + j, 30.0 + j as f64, 2000.0 * (k + 1) as f64);
                    let up = update(&format!("s{k}-{j}"), &seen, vec![MapOp::Add(p)]);
                    seen = applied(&s.apply(&up, 1, &Limits::default()).unwrap()).1;
                }
            });
        }
    });
    let mut s = cfg.open().unwrap();
    let h = s.history(0).unwrap();
    assert_eq!(h.len(), (senders * per) as usize);
    assert_eq!(s.summary().unwrap().planes, 50 + (senders * per) as u64);
}

/// One burst at once, each sender on its own connection (SQLite group-commits what arrives
/// together): senders on distinct tiles, racers changing one plane of one tile who all saw it
/// at version 0, and senders of one update under one id. Every distinct sender is applied,
/// exactly one racer wins and the others get `Conflict` with the winner's version, the repeated
/// id is applied once and each of its senders gets that one answer; and after a restart every
/// acknowledged update is in the history with its planes.
fn a_burst_of_senders_is_answered_each_and_every_ack_kept(cfg: &StoreConfig) {
    drop(loaded(cfg));
    let (distinct, racers) = (24, 6);
    let burst = burst_of("", distinct, racers, 4);
    let barrier = std::sync::Barrier::new(burst.len());
    let acks: Vec<UpdateAck> = std::thread::scope(|sc| {
        let handles: Vec<_> = burst
            .iter()
            .map(|up| {
                let (mut s, barrier) = (cfg.open().unwrap(), &barrier);
                sc.spawn(move || {
                    barrier.wait();
                    s.apply(up, 1, &Limits::default()).unwrap()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    burst_answered(&acks, distinct, racers);
    burst_kept(cfg, &burst, &acks, distinct + 2);
}

/// A burst of senders: `distinct` adding a wall each in a tile of its own, `racers` moving
/// wall 1 north by a different amount each (staying in tile [0, 0]) who all saw its tile at
/// version 0, and last `repeats` senders of one update under one id; ids begin with `tag`.
fn burst_of(tag: &str, distinct: usize, racers: usize, repeats: usize) -> Vec<MapUpdate> {
    let mut burst: Vec<MapUpdate> = (0..distinct as u32)
        .map(|k| {
            let p = wall(2000 + k, 30.0, 2000.0 * (k + 1) as f64);
            update(&format!("{tag}d{k}"), &[], vec![MapOp::Add(p)])
        })
        .collect();
    burst.extend((0..racers).map(|r| {
        let p = wall(1, 5.0 + 0.1 * (r + 1) as f64, 10.0);
        update(&format!("{tag}race{r}"), &[], vec![MapOp::Change(p)])
    }));
    let twice = update(
        &format!("{tag}twice"),
        &[],
        vec![MapOp::Add(wall(3000, 30.0, -2000.0))],
    );
    burst.extend((0..repeats).map(|_| twice.clone()));
    burst
}

/// A burst's answers ([`burst_of`]): every distinct sender applied, exactly one racer wins and
/// the others get `Conflict` with the winner's version, the repeated id one answer, applied.
/// The versions applied, in order.
fn burst_answered(acks: &[UpdateAck], distinct: usize, racers: usize) -> Vec<u64> {
    let t0 = tile_of(&wall(1, 5.0, 10.0));
    let (race, rep) = acks[distinct..].split_at(racers);
    let mut versions: Vec<u64> = acks[..distinct].iter().map(|a| applied(a).0).collect();
    let winners: Vec<usize> = (0..race.len())
        .filter(|&r| matches!(race[r], UpdateAck::Applied { .. }))
        .collect();
    assert_eq!(winners.len(), 1, "one racer wins: {race:?}");
    let (v_win, _) = applied(&race[winners[0]]);
    let lost = UpdateAck::Conflict {
        tiles: vec![TileVersion {
            tile: t0,
            version: v_win,
        }],
    };
    for (r, a) in race.iter().enumerate().filter(|(r, _)| *r != winners[0]) {
        assert_eq!(*a, lost, "racer {r}");
    }
    assert!(
        rep.iter().all(|a| *a == rep[0]),
        "one answer for one id: {rep:?}"
    );
    versions.extend([v_win, applied(&rep[0]).0]);
    versions.sort();
    versions
}

/// After a restart: `entries` in the history, each acknowledged update of the burst among
/// them under its id, and its planes in the store.
fn burst_kept(cfg: &StoreConfig, burst: &[MapUpdate], acks: &[UpdateAck], entries: usize) {
    let mut s = cfg.open().unwrap();
    let h = s.history(0).unwrap();
    assert_eq!(h.len(), entries, "each applied update once");
    for (up, a) in burst.iter().zip(acks) {
        let UpdateAck::Applied { version, .. } = a else {
            continue;
        };
        let e = h
            .iter()
            .find(|e| e.version == *version)
            .expect("in the history");
        assert_eq!(e.id, up.id);
        for op in &up.ops {
            let (MapOp::Add(p) | MapOp::Change(p)) = op else {
                unreachable!()
            };
            assert_eq!(s.plane(p.id).unwrap().as_ref(), Some(p), "update {}", up.id);
        }
    }
}

/// A batch with refused updates in the middle: applied, a conflict (its tile changed by the
/// first), an invalid plane, an `Add` of a plane that exists, applied, the first again (its
/// answer), the first's id for another update, applied at the first's version, applied.
fn mixed_batch() -> Vec<Request> {
    let t0 = TileVersion {
        tile: tile_of(&wall(1, 5.0, 10.0)),
        version: 1,
    };
    let bad = Plane {
        sigma_d: -1.0,
        ..wall(300, 30.0, 4000.0)
    };
    let first = update("m-first", &[], vec![MapOp::Change(wall(1, 6.0, 10.0))]);
    let ups = [
        first.clone(),
        update("m-conflict", &[], vec![MapOp::Retire(2)]),
        update("m-invalid", &[], vec![MapOp::Add(bad)]),
        update("m-exists", &[], vec![MapOp::Add(wall(20, 30.0, 8000.0))]),
        update("m-north", &[], vec![MapOp::Retire(50)]),
        first,
        update("m-first", &[], vec![MapOp::Retire(4)]),
        update("m-after", &[t0], vec![MapOp::Retire(2)]),
        update("m-east", &[], vec![MapOp::Add(wall(400, 30.0, 6000.0))]),
    ];
    ups.into_iter()
        .enumerate()
        .map(|(k, up)| Request {
            up,
            time_ns: 100 + k as i64,
            limits: Limits::default(),
        })
        .collect()
}

/// A second empty store of `cfg`'s backend (its folder, for SQLite), the city loaded.
fn twin(cfg: &StoreConfig, tag: &str) -> (Box<dyn MapBackend>, Option<tempfile::TempDir>) {
    let (c, dir) = match cfg {
        StoreConfig::Sqlite { .. } => {
            let (c, d) = sqlite_config(tag);
            (c, Some(d))
        }
        StoreConfig::Postgres { .. } => (postgres_config(tag).unwrap(), None),
    };
    (loaded(&c), dir)
}

/// [`mixed_batch`] as one batch: each refused update answered for itself, the others applied,
/// and the answers, history, planes and tiles exactly those of the same updates applied one by
/// one on another store; the batch given again is answered the same and changes nothing.
fn a_batch_answers_each_refusal_alone_as_one_by_one(cfg: &StoreConfig) {
    let batch = mixed_batch();
    let mut s = loaded(cfg);
    let acks: Vec<UpdateAck> = s
        .apply_batch(&batch)
        .into_iter()
        .map(Result::unwrap)
        .collect();
    let (v1, t1) = applied(&acks[0]);
    assert_eq!(v1, 1);
    assert_eq!(acks[1], UpdateAck::Conflict { tiles: t1 });
    assert!(
        rejected(acks[2].clone()).starts_with("plane 300: "),
        "{:?}",
        acks[2]
    );
    assert_eq!(
        rejected(acks[3].clone()),
        "plane 20: Add of a plane that exists"
    );
    assert_eq!(applied(&acks[4]).0, 2);
    assert_eq!(
        acks[5], acks[0],
        "a repeated id in the batch: the first answer"
    );
    let why = rejected(acks[6].clone());
    assert_eq!(why, "update id 'm-first' was used for another update");
    assert_eq!((applied(&acks[7]).0, applied(&acks[8]).0), (3, 4));

    let (mut one, _dir) = twin(cfg, "batch_twin");
    let singly: Vec<UpdateAck> = batch
        .iter()
        .map(|r| one.apply(&r.up, r.time_ns, &r.limits).unwrap())
        .collect();
    assert_eq!(acks, singly, "the answers of one by one");
    let whole = |s: &mut dyn MapBackend| (s.history(0).unwrap(), s.export().unwrap().planes);
    let tiles = |s: &mut dyn MapBackend| s.region([2500.0, 3000.0], 4000.0).unwrap().tiles;
    assert_eq!(whole(s.as_mut()), whole(one.as_mut()), "history and planes");
    assert_eq!(tiles(s.as_mut()), tiles(one.as_mut()), "tile versions");
    let before = whole(s.as_mut());
    let again: Vec<UpdateAck> = s
        .apply_batch(&batch)
        .into_iter()
        .map(Result::unwrap)
        .collect();
    assert_eq!(again, acks, "each id's first answer");
    assert_eq!(whole(s.as_mut()), before, "nothing applied twice");
}

/// A PostgreSQL store on its own database, the city loaded and then `setup` run (triggers),
/// with a client of the same database (for locks) and its connection string.
fn pg_loaded(tag: &str, setup: &str) -> Option<(PgStore, ::postgres::Client, String)> {
    let Some(StoreConfig::Postgres { url }) = postgres_config(tag) else {
        return None;
    };
    let mut s = PgStore::open(&url).unwrap();
    s.load(&lidar_ins::store::map_file(0, None, city()))
        .unwrap();
    let mut sql = ::postgres::Client::connect(&url, ::postgres::NoTls).unwrap();
    sql.batch_execute(setup).unwrap();
    Some((s, sql, url))
}

/// The ids of the store's history, oldest first.
fn history_ids(s: &mut dyn MapBackend) -> Vec<String> {
    s.history(0).unwrap().into_iter().map(|e| e.id).collect()
}

fn req(id: &str, ops: Vec<MapOp>) -> Request {
    Request {
        up: update(id, &[], ops),
        time_ns: 1,
        limits: Limits::default(),
    }
}

/// A new wall `id` (above the city's 1..=50) far east, `k` km: each `k` in a tile of its own.
fn far(id: u32, k: u32) -> MapOp {
    MapOp::Add(wall(id, 30.0, 1000.0 * k as f64))
}

/// A statement failing in a batch (a trigger refusing plane 666 after the update wrote plane
/// 665) fails that update alone, rolled back to its savepoint: PostgreSQL's aborted transaction
/// goes on, the others are applied and nothing of the failed one is kept, not even its id.
#[test]
fn postgres_a_failing_statement_in_a_batch_fails_that_update_alone() {
    let Some((mut s, mut sql, _)) = pg_loaded(
        "batch_statement",
        "CREATE FUNCTION refuse() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN \
         IF NEW.id = 666 THEN RAISE EXCEPTION 'refused by the test'; END IF; RETURN NEW; END $$; \
         CREATE TRIGGER refuse BEFORE INSERT ON planes FOR EACH ROW EXECUTE FUNCTION refuse();",
    ) else {
        return;
    };
    let batch = [
        req("a", vec![far(110, 1)]),
        req("fails", vec![far(665, 2), far(666, 2)]),
        req("b", vec![far(120, 3)]),
    ];
    let a = s.apply_batch(&batch);
    let why = a[1].as_ref().unwrap_err().to_string();
    assert!(why.contains("refused by the test"), "{why}");
    // the failed update had taken version 2 from the sequence: a gap, as when applied alone
    assert_eq!(applied(a[0].as_ref().unwrap()).0, 1);
    assert_eq!(applied(a[2].as_ref().unwrap()).0, 3);
    assert_eq!(history_ids(&mut s), ["a", "b"]);
    assert_eq!(
        s.plane(665).unwrap(),
        None,
        "the failed update's first write undone"
    );
    let n: i64 = sql
        .query_one("SELECT count(*) FROM acks WHERE id = 'fails'", &[])
        .unwrap()
        .get(0);
    assert_eq!(
        n, 0,
        "a failed update is not recorded: sent again, it is applied"
    );
}

/// A batch whose COMMIT fails (a deferred trigger refuses one update's history row at commit)
/// answers every update with that error and keeps none of them; the same updates without the
/// refused one are then applied (no id was recorded).
#[test]
fn postgres_a_batch_whose_commit_fails_acknowledges_none() {
    let Some((mut s, _, _)) = pg_loaded(
        "batch_commit",
        "CREATE FUNCTION poison() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN \
         IF NEW.id = 'poison' THEN RAISE EXCEPTION 'refused at commit by the test'; END IF; \
         RETURN NULL; END $$; \
         CREATE CONSTRAINT TRIGGER at_commit AFTER INSERT ON history \
         DEFERRABLE INITIALLY DEFERRED FOR EACH ROW EXECUTE FUNCTION poison();",
    ) else {
        return;
    };
    let (a, b) = (req("a", vec![far(110, 1)]), req("b", vec![far(120, 3)]));
    let poison = req("poison", vec![far(130, 2)]);
    let answers = s.apply_batch(&[a.clone(), poison, b.clone()]);
    for r in &answers {
        // the server's message is in the error's text, as a user reads it
        let e = r.as_ref().unwrap_err();
        assert!(matches!(e, StoreError::Batch(_)), "one shared error: {e:?}");
        assert!(
            e.to_string().contains("refused at commit by the test"),
            "{e}"
        );
    }
    assert!(s.history(0).unwrap().is_empty(), "none kept");
    assert_eq!(s.plane(110).unwrap(), None);
    let answers = s.apply_batch(&[a, b]);
    assert!(answers
        .iter()
        .all(|r| matches!(r, Ok(UpdateAck::Applied { .. }))));
}

/// Another transaction holds tile [3, 0] and then waits for tile [0, 0], which the batch's
/// first update holds while its second waits for [3, 0]: PostgreSQL breaks the deadlock by
/// failing the batch's wait, and the batch commits its first update there (the other goes on,
/// no error of its own) and applies its second in a new transaction, after the other's.
#[test]
fn postgres_a_batch_in_a_deadlock_commits_what_it_did_and_goes_on() {
    let Some((mut s, mut sql, url)) = pg_loaded("batch_deadlock", "") else {
        return;
    };
    let lock = |n: i32| format!("SELECT 1 FROM tiles WHERE tile_n = {n} AND tile_e = 0 FOR UPDATE");
    let mut other = sql.transaction().unwrap();
    other.batch_execute(&lock(3)).unwrap();
    let batch = [
        req("south", vec![MapOp::Change(wall(1, 6.0, 10.0))]),
        req("north", vec![MapOp::Change(wall(10, 906.0, 10.0))]),
    ];
    let mut watch = ::postgres::Client::connect(&url, ::postgres::NoTls).unwrap();
    let answers = std::thread::scope(|sc| {
        let batcher = sc.spawn(|| s.apply_batch(&batch));
        let t0 = std::time::Instant::now();
        while !waits_for_a_lock(&mut watch) {
            assert!(
                t0.elapsed().as_secs() < 10,
                "the batch never waited for [3, 0]"
            );
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        other.batch_execute(&lock(0)).expect("the batch gave way");
        other.commit().unwrap();
        batcher.join().unwrap()
    });
    let versions: Vec<u64> = answers
        .iter()
        .map(|a| applied(a.as_ref().unwrap()).0)
        .collect();
    assert_eq!(versions, [1, 2]);
    assert_eq!(history_ids(&mut s), ["south", "north"]);
}

/// A batch on a connection the server closed (`pg_terminate_backend`) goes through on a new
/// one, each update applied once.
#[test]
fn postgres_a_batch_on_a_closed_connection_is_applied_on_a_new_one() {
    let Some((mut s, mut sql, _)) = pg_loaded("batch_reconnect", "") else {
        return;
    };
    terminate_others(&mut sql);
    let answers = s.apply_batch(&[req("a", vec![far(110, 1)]), req("b", vec![far(120, 3)])]);
    let versions: Vec<u64> = answers
        .iter()
        .map(|a| applied(a.as_ref().unwrap()).0)
        .collect();
    assert_eq!((versions, s.reconnects), (vec![1, 2], 1));
    assert_eq!(history_ids(&mut s), ["a", "b"]);
}

/// Close, from the server, the one other session of `sql`'s database: the store's.
fn terminate_others(sql: &mut ::postgres::Client) {
    let n: i64 = sql
        .query_one(
            "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity \
             WHERE datname = current_database() AND pid <> pg_backend_pid()",
            &[],
        )
        .unwrap()
        .get(0);
    assert_eq!(n, 1, "the store's one connection");
}

/// Is a session of this database (other than `watch`'s) waiting for a row lock?
fn waits_for_a_lock(watch: &mut ::postgres::Client) -> bool {
    watch
        .query_one(
            "SELECT count(*) FROM pg_stat_activity WHERE datname = current_database() \
             AND pid <> pg_backend_pid() AND wait_event_type = 'Lock'",
            &[],
        )
        .unwrap()
        .get::<_, i64>(0)
        > 0
}

/// The server closes the store's connection, as a restart or a fail-over does (here
/// `pg_terminate_backend`, a real server-side close): the next query and the next update go
/// through on a new connection, and the update, sent again, is still applied once.
#[test]
fn postgres_a_connection_the_server_closed_is_opened_again() {
    let Some(StoreConfig::Postgres { url }) = postgres_config("reconnect") else {
        return;
    };
    let mut s = lidar_ins::store::postgres::PgStore::open(&url).unwrap();
    s.load(&lidar_ins::store::map_file(0, None, city()))
        .unwrap();
    let before = ids(&mut s, [0.0, 0.0], 50.0);
    assert!(!before.is_empty());
    let terminate =
        || terminate_others(&mut ::postgres::Client::connect(&url, ::postgres::NoTls).unwrap());
    terminate();
    assert_eq!(ids(&mut s, [0.0, 0.0], 50.0), before);
    assert_eq!(s.reconnects, 1);
    terminate();
    let up = update("reconnect-1", &[], vec![MapOp::Retire(before[0])]);
    let (v, _) = applied(&s.apply(&up, 0, &Limits::default()).unwrap());
    assert_eq!(s.reconnects, 2);
    terminate();
    let again = s.apply(&up, 0, &Limits::default()).unwrap();
    assert_eq!(applied(&again).0, v, "the retry gets the first answer");
    assert_eq!(s.history(0).unwrap().len(), 1, "applied once");
    assert!(!ids(&mut s, [0.0, 0.0], 50.0).contains(&before[0]));
    assert_eq!(s.reconnects, 3);
}

on_both_backends!(
    load_query_export,
    updates_of_different_tiles_never_conflict,
    rejections_name_the_plane_and_the_rule,
    a_repeated_id_gets_the_first_answer_and_applies_once,
    history_and_revert,
    concurrent_senders_on_distinct_tiles,
    a_burst_of_senders_is_answered_each_and_every_ack_kept,
    a_burst_through_the_map_server_over_zenoh_is_answered_and_kept,
    a_batch_answers_each_refusal_alone_as_one_by_one,
);

/// A map server on `cfg` over its own session listening on `port`: its stop and its task.
async fn map_server(
    cfg: &StoreConfig,
    port: u16,
) -> (
    tokio::sync::watch::Sender<bool>,
    tokio::task::JoinHandle<anyhow::Result<()>>,
) {
    use lidar_ins::service::{map_server, open_session, Ctx, ZenohOpts};
    let session = open_session(&ZenohOpts {
        listen: vec![format!("tcp/127.0.0.1:{port}")],
        ..Default::default()
    })
    .await
    .unwrap();
    let (stop_tx, stop) = tokio::sync::watch::channel(false);
    let ctx = Ctx {
        session,
        vehicle: lidar_ins::msg::keys::fleet(),
        telemetry: Default::default(),
        stop,
    };
    let serve = map_server::MapServe {
        store: cfg.clone(),
        seed: None,
        limits: Default::default(),
        changes: Default::default(),
    };
    (stop_tx, tokio::spawn(map_server::run(ctx, serve)))
}

/// A client session of the server on `port`, once it answers region queries.
async fn client_of(port: u16) -> zenoh::Session {
    use lidar_ins::service::{map_client::fetch_map, open_session, ZenohOpts};
    let s = open_session(&ZenohOpts {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        ..Default::default()
    })
    .await
    .unwrap();
    let t0 = std::time::Instant::now();
    while fetch_map(&s, [0.0, 0.0], 1.0).await.is_err() {
        assert!(t0.elapsed().as_secs() < 30, "the map server did not answer");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    s
}

/// [`a_burst_of_senders_is_answered_each_and_every_ack_kept`] as the fleet sends: every sender
/// a Zenoh session of its own (loopback, scouting off), all through one running map server at
/// once. Every distinct sender is applied, one racer wins and the others get `Conflict` with
/// its version, the repeated id gets one answer; each applied update is announced once, the
/// notices in version order; after a restart of the server every acknowledged update is in
/// the history with its planes, and the repeated id is answered the same again.
fn a_burst_through_the_map_server_over_zenoh_is_answered_and_kept(cfg: &StoreConfig) {
    use lidar_ins::msg::{decode, keys, MapNotice};
    use lidar_ins::service::map_server::send_update;
    drop(loaded(cfg));
    let (distinct, racers) = (40, 6);
    let burst = burst_of("z", distinct, racers, 4);
    let twice = burst.last().unwrap().clone();
    let wait = std::time::Duration::from_secs(30);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let port = common::free_port();
    let (acks, notices) = rt.block_on(async {
        let (stop, server) = map_server(cfg, port).await;
        let listener = client_of(port).await;
        let heard = listener
            .declare_subscriber(keys::map_notices())
            .await
            .unwrap();
        let mut clients = Vec::new();
        for _ in &burst {
            clients.push(client_of(port).await);
        }
        let go = std::sync::Arc::new(tokio::sync::Barrier::new(burst.len()));
        let sent: Vec<_> = burst
            .iter()
            .zip(&clients)
            .map(|(up, s)| {
                let (up, s, go) = (up.clone(), s.clone(), go.clone());
                tokio::spawn(async move {
                    go.wait().await;
                    send_update(&s, &up, wait).await.unwrap()
                })
            })
            .collect();
        let mut acks = Vec::new();
        for h in sent {
            acks.push(h.await.unwrap());
        }
        // the notices of the applied (one each), and a moment more for any other
        let (mut notices, t) = (Vec::new(), std::time::Instant::now());
        let mut more = true;
        while more || t.elapsed().as_millis() < 300 {
            match heard.try_recv() {
                Ok(Some(n)) => notices.push(decode::<MapNotice>(&n.payload().to_bytes()).unwrap()),
                _ => tokio::time::sleep(std::time::Duration::from_millis(20)).await,
            }
            more = notices.len() < distinct + 2 && t.elapsed().as_secs() < 10;
        }
        stop.send(true).unwrap();
        server.await.unwrap().unwrap();
        for s in clients.into_iter().chain([listener]) {
            s.close().await.unwrap();
        }
        (acks, notices)
    });
    let versions = burst_answered(&acks, distinct, racers);
    let noticed: Vec<u64> = notices.iter().map(|n| n.version).collect();
    assert_eq!(
        noticed, versions,
        "each applied update noticed once, in order"
    );
    for (up, a) in burst.iter().zip(&acks) {
        if let UpdateAck::Applied { version, tiles } = a {
            let n = notices.iter().find(|n| n.version == *version).unwrap();
            assert_eq!(&n.tiles, tiles, "the notice of {} names its tiles", up.id);
        }
    }

    // a restarted server: every acknowledged update in the history, the repeat answered again
    let again = rt.block_on(async {
        let port = common::free_port();
        let (stop, server) = map_server(cfg, port).await;
        let s = client_of(port).await;
        let a = send_update(&s, &twice, wait).await.unwrap();
        stop.send(true).unwrap();
        server.await.unwrap().unwrap();
        s.close().await.unwrap();
        a
    });
    assert_eq!(
        again,
        acks[acks.len() - 1],
        "the repeated id's answer after a restart"
    );
    drop(rt);
    burst_kept(cfg, &burst, &acks, distinct + 2);
}

/// A wall from `a` to `b` (north, east), 10 m high.
fn wall_ab(id: u32, a: [f64; 2], b: [f64; 2]) -> Plane {
    Plane {
        sigma_d: 0.03,
        sigma_normal: 0.0035,
        ..Plane::vertical_wall(id, a, b, -10.0, 1.0)
    }
}

/// A tilted roof: a `w × h` rectangle at `a` (north, east) turned by `theta` from north, rising
/// 3 m across `h`; its horizontal trace is the `w × h` rectangle.
fn roof(id: u32, a: [f64; 2], w: f64, h: f64, theta: f64) -> Plane {
    let (c, s) = (theta.cos(), theta.sin());
    let origin = Vec3::new(a[0], a[1], -10.0);
    let u = Vec3::new(w * c, w * s, 0.0);
    let v = Vec3::new(-h * s, h * c, -3.0);
    let mut normal = u.cross(&v).normalize();
    let mut d = normal.dot(&origin);
    if d < 0.0 {
        (normal, d) = (-normal, -d);
    }
    Plane {
        id,
        normal,
        d,
        extent: Rect { origin, u, v },
        sigma_d: 0.05,
        sigma_normal: 0.002,
        vertical: false,
    }
}

/// `n` planes over 2 km × 2 km: walls in every direction (a diagonal one's bounding box is
/// wider than its trace), every fifth a tilted roof, every seventh an axis-aligned wall on
/// whole metres (region squares whose edges fall exactly on it are tested).
fn varied_map(n: u32, seed: u64) -> Vec<Plane> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (1..=n)
        .map(|id| {
            let a = [rng.random_range(0.0..2000.0), rng.random_range(0.0..2000.0)];
            let theta = rng.random_range(0.0..std::f64::consts::TAU);
            let len = rng.random_range(1.0..60.0);
            if id % 5 == 0 {
                roof(id, a, len, rng.random_range(2.0..30.0), theta)
            } else if id % 7 == 0 {
                let a = [a[0].round(), a[1].round()];
                wall_ab(id, a, [a[0], a[1] + len.round()])
            } else {
                wall_ab(id, a, [a[0] + len * theta.cos(), a[1] + len * theta.sin()])
            }
        })
        .collect()
}

/// The bounding box (min n, max n, min e, max e) of a plane's corners, computed here.
fn corner_box(p: &Plane) -> [f64; 4] {
    let k = p.extent.corners();
    let (n, e) = (k.map(|c| c.x), k.map(|c| c.y));
    let min = |v: [f64; 4]| v.into_iter().fold(f64::INFINITY, f64::min);
    let max = |v: [f64; 4]| v.into_iter().fold(f64::NEG_INFINITY, f64::max);
    [min(n), max(n), min(e), max(e)]
}

/// The trait's promise, by brute force over the whole map: the planes whose footprint (the
/// corners' bounding box) meets the square `center ± r`, edges included, by id.
fn brute_region(map: &[Plane], center: [f64; 2], r: f64) -> Vec<u32> {
    let mut out: Vec<u32> = map
        .iter()
        .filter(|p| {
            let b = corner_box(p);
            b[1] >= center[0] - r
                && b[0] <= center[0] + r
                && b[3] >= center[1] - r
                && b[2] <= center[1] + r
        })
        .map(|p| p.id)
        .collect();
    out.sort();
    out
}

/// Random squares, and squares whose edge falls exactly on a footprint's edge.
fn region_queries(map: &[Plane], seed: u64) -> Vec<([f64; 2], f64)> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut q: Vec<([f64; 2], f64)> = (0..300)
        .map(|_| {
            let c = [
                rng.random_range(-50.0..2050.0),
                rng.random_range(-50.0..2050.0),
            ];
            (c, rng.random_range(0.5..150.0))
        })
        .collect();
    for p in map.iter().filter(|p| p.id % 7 == 0).take(40) {
        let b = corner_box(p);
        q.push(([b[1] + 8.0, b[2]], 8.0)); // touches the north edge
        q.push(([b[0], b[2] - 4.0], 4.0)); // touches the west (low east) end
        q.push(([b[1] + 8.0, b[3] + 8.0], 8.0)); // touches a corner
    }
    q
}

/// Both backends answer every region with the same planes, and those are exactly the trait's
/// promise (brute force above): PostGIS's `&&` on single-precision index boxes finds a
/// superset, the exact test keeps the same set as SQLite's R*Tree path (the promise is about
/// the footprint's box, so a diagonal wall whose box meets the square is in on both).
#[test]
fn both_backends_answer_the_same_regions_as_brute_force() {
    let Some(pg) = postgres_config("same_regions") else {
        return;
    };
    let (lite, _dir) = sqlite_config("same_regions");
    let map = varied_map(2000, 3);
    let file = lidar_ins::store::map_file(0, None, map.clone());
    let (mut a, mut b) = (lite.open().unwrap(), pg.open().unwrap());
    a.load(&file).unwrap();
    b.load(&file).unwrap();
    let (mut found, mut edges) = (0, 0);
    for (c, r) in region_queries(&map, 4) {
        let want = brute_region(&map, c, r);
        assert_eq!(ids(a.as_mut(), c, r), want, "sqlite at {c:?} r {r}");
        assert_eq!(ids(b.as_mut(), c, r), want, "postgres at {c:?} r {r}");
        found += want.len();
        edges += usize::from(r == 8.0 || r == 4.0) * want.len();
    }
    println!("{found} planes found over the queries, {edges} by edge-touching squares");
    assert!(found > 1000 && edges >= 120, "{found} {edges}");
}

/// The PostgreSQL store really keeps PostGIS geometries: `geometry_columns` lists the
/// footprint (SRID 0, 2-D), its index is GiST, the region statement's generic plan (the one the
/// store runs) scans that index, and PostGIS's own functions on the stored geometries give back
/// each plane's trace: a wall's endpoints and length, a roof's rectangle (area, perimeter),
/// and the corners' bounding box; after updates too (a changed wall, an added one).
#[test]
fn postgres_footprints_are_postgis_geometries_under_gist() {
    let Some(StoreConfig::Postgres { url }) = postgres_config("postgis") else {
        return;
    };
    let mut map = varied_map(3000, 11);
    let mut s = lidar_ins::store::postgres::PgStore::open(&url).unwrap();
    s.load(&lidar_ins::store::map_file(0, None, map.clone()))
        .unwrap();
    let changed = wall_ab(1, [500.0, 500.0], [530.0, 540.0]);
    let added = wall_ab(9001, [10.0, 20.0], [13.0, 24.0]);
    let ops = vec![MapOp::Change(changed), MapOp::Add(added)];
    applied(
        &s.apply(&update("pg1", &[], ops), 1, &Limits::default())
            .unwrap(),
    );
    map[0] = changed;
    map.push(added);
    let mut sql = ::postgres::Client::connect(&url, ::postgres::NoTls).unwrap();
    assert_catalog(&mut sql);
    assert_generic_plan_scans_the_index(&mut sql);
    for p in &map {
        assert_trace(&mut sql, p);
    }
}

fn assert_catalog(sql: &mut ::postgres::Client) {
    let r = sql
        .query_one(
            "SELECT type, srid, coord_dimension FROM geometry_columns \
             WHERE f_table_name = 'planes' AND f_geometry_column = 'footprint'",
            &[],
        )
        .unwrap();
    let col: (String, i32, i32) = (r.get(0), r.get(1), r.get(2));
    let srid = lidar_ins::store::postgres::SRID;
    assert_eq!(col, ("GEOMETRY".into(), srid, 2));
    let am: Vec<String> = sql
        .query(
            "SELECT am.amname::text FROM pg_index i JOIN pg_class c ON c.oid = i.indexrelid \
             JOIN pg_am am ON am.oid = c.relam JOIN pg_attribute a ON a.attrelid = i.indrelid \
             AND a.attnum = ANY (i.indkey) \
             WHERE i.indrelid = 'planes'::regclass AND a.attname = 'footprint'",
            &[],
        )
        .unwrap()
        .iter()
        .map(|r| r.get(0))
        .collect();
    assert_eq!(am, ["gist"]);
}

fn assert_generic_plan_scans_the_index(sql: &mut ::postgres::Client) {
    sql.batch_execute("ANALYZE planes; SET plan_cache_mode = force_generic_plan")
        .unwrap();
    let region = lidar_ins::store::postgres::REGION;
    sql.batch_execute(&format!("PREPARE region AS {region}"))
        .unwrap();
    let plan: Vec<String> = sql
        .query(
            "EXPLAIN EXECUTE region(900, 900, 1100, 1100, 3, 4, 3, 4)",
            &[],
        )
        .unwrap()
        .iter()
        .map(|r| r.get(0))
        .collect();
    let plan = plan.join("\n");
    println!("{plan}");
    assert!(
        plan.contains("Index Scan on planes_footprint")
            || plan.contains("Index Scan using planes_footprint"),
        "{plan}"
    );
}

/// The stored geometry of `p`, read with PostGIS's functions, against its extent.
fn assert_trace(sql: &mut ::postgres::Client, p: &Plane) {
    let r = sql
        .query_one(
            "SELECT ST_GeometryType(footprint), ST_AsText(footprint), ST_Length(footprint), \
             ST_Area(footprint), ST_Perimeter(footprint), ST_XMin(footprint), \
             ST_XMax(footprint), ST_YMin(footprint), ST_YMax(footprint), ST_SRID(footprint) \
             FROM planes WHERE id = $1",
            &[&(p.id as i64)],
        )
        .unwrap();
    let (kind, text): (String, String) = (r.get(0), r.get(1));
    let f = |k: usize| r.get::<_, f64>(k);
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + b.abs());
    let bbox = corner_box(p);
    let got = [f(5), f(6), f(7), f(8)];
    assert!(
        (0..4).all(|k| close(got[k], bbox[k])),
        "plane {}: {got:?} vs {bbox:?}",
        p.id
    );
    assert_eq!(r.get::<_, i32>(9), lidar_ins::store::postgres::SRID);
    let (u, v) = (p.extent.u.xy(), p.extent.v.xy());
    if v.norm() < 1e-12 {
        assert_eq!(kind, "ST_LineString", "plane {}: {text}", p.id);
        assert!(
            close(f(2), u.norm()),
            "plane {}: length {} vs {}",
            p.id,
            f(2),
            u.norm()
        );
        let pts = points_of(&text);
        let (a, b) = (p.extent.origin.xy(), p.extent.origin.xy() + u);
        let near = |q: [f64; 2], c: nalgebra::Vector2<f64>| close(q[0], c.x) && close(q[1], c.y);
        assert_eq!(pts.len(), 2, "{text}");
        assert!(
            (near(pts[0], a) && near(pts[1], b)) || (near(pts[0], b) && near(pts[1], a)),
            "plane {}: {text} vs {a:?}–{b:?}",
            p.id
        );
    } else {
        assert_eq!(kind, "ST_Polygon", "plane {}: {text}", p.id);
        let area = (u.x * v.y - u.y * v.x).abs();
        assert!(close(f(3), area), "plane {}: area {} vs {area}", p.id, f(3));
        assert!(close(f(4), 2.0 * (u.norm() + v.norm())), "plane {}", p.id);
    }
}

/// The points of a WKT `LINESTRING(x y,x y)` or `POLYGON((…))`.
fn points_of(wkt: &str) -> Vec<[f64; 2]> {
    let inner = wkt.trim_start_matches(|c: char| c.is_ascii_alphabetic() || c == '(');
    inner
        .trim_end_matches(')')
        .split(',')
        .map(|pt| {
            let xy: Vec<f64> = pt.split_whitespace().map(|x| x.parse().unwrap()).collect();
            [xy[0], xy[1]]
        })
        .collect()
}

/// PostGIS is not a trusted extension: a role that may not create it is told so with the
/// remedy (a typed refusal, not the server's bare error), and once a superuser has created it in
/// the database the same role opens the store (`IF NOT EXISTS` then asks for no privilege).
#[test]
fn postgres_a_role_that_may_not_create_postgis_is_told_the_remedy() {
    let Some(StoreConfig::Postgres { url }) = postgres_config("role") else {
        return;
    };
    let role = format!("plain_{}", std::process::id());
    let mut admin = ::postgres::Client::connect(&url, ::postgres::NoTls).unwrap();
    admin
        .batch_execute(&format!(
            "DROP ROLE IF EXISTS {role}; CREATE ROLE {role} LOGIN; \
             GRANT ALL ON SCHEMA public TO {role}"
        ))
        .unwrap();
    let as_role = format!("{url} user={role}"); // libpq: the last `user` wins
    let err = match lidar_ins::store::postgres::PgStore::open(&as_role) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a plain role created PostGIS"),
    };
    println!("{err}");
    assert!(
        err.contains("may not create the extension 'postgis'")
            && err.contains("a superuser runs `CREATE EXTENSION postgis` once"),
        "{err}"
    );
    admin.batch_execute("CREATE EXTENSION postgis").unwrap();
    let mut s = lidar_ins::store::postgres::PgStore::open(&as_role).unwrap();
    s.load(&lidar_ins::store::map_file(0, None, city()))
        .unwrap();
    assert_eq!(ids(&mut s, [1005.0, 20.0], 60.0), vec![11]);
}

/// The schema before PostGIS (footprints as the built-in `box`), as that version created it.
const BOX_SCHEMA: &str = "
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE planes (id BIGINT PRIMARY KEY, footprint BOX NOT NULL, body BYTEA NOT NULL);
CREATE INDEX planes_footprint ON planes USING gist (footprint);
CREATE TABLE tiles (tile_n INT NOT NULL, tile_e INT NOT NULL,
  version BIGINT NOT NULL, planes BIGINT NOT NULL, PRIMARY KEY (tile_n, tile_e));
CREATE TABLE history (version BIGINT PRIMARY KEY, id TEXT NOT NULL, entry TEXT NOT NULL);
CREATE TABLE acks (id TEXT PRIMARY KEY, request TEXT NOT NULL, ack TEXT NOT NULL);
CREATE SEQUENCE map_version;
INSERT INTO meta VALUES ('base_version', '0');
";

/// A database of the `box` schema is migrated when opened: the footprint becomes a PostGIS
/// geometry under GiST, every plane is kept and found by the same regions as on SQLite, and
/// updates apply; a second open finds nothing to migrate.
#[test]
fn postgres_a_box_schema_is_migrated_to_postgis() {
    let Some(StoreConfig::Postgres { url }) = postgres_config("migrate") else {
        return;
    };
    let map = varied_map(500, 21);
    let mut old = ::postgres::Client::connect(&url, ::postgres::NoTls).unwrap();
    old.batch_execute(BOX_SCHEMA).unwrap();
    for p in &map {
        let b = corner_box(p);
        old.execute(
            "INSERT INTO planes VALUES ($1, box(point($2, $3), point($4, $5)), $6)",
            &[
                &(p.id as i64),
                &b[0],
                &b[2],
                &b[1],
                &b[3],
                &lidar_ins::store::plane_bytes(p),
            ],
        )
        .unwrap();
    }
    for (t, n) in lidar_ins::store::tile_counts(&map) {
        old.execute(
            "INSERT INTO tiles VALUES ($1, $2, 0, $3)",
            &[&t[0], &t[1], &(n as i64)],
        )
        .unwrap();
    }
    let mut s = lidar_ins::store::postgres::PgStore::open(&url).unwrap();
    assert_catalog(&mut old);
    assert_eq!(s.export().unwrap().planes, map);
    for (c, r) in region_queries(&map, 22) {
        assert_eq!(
            ids(&mut s, c, r),
            brute_region(&map, c, r),
            "at {c:?} r {r}"
        );
    }
    let up = update("after-migration", &[], vec![MapOp::Retire(map[0].id)]);
    applied(&s.apply(&up, 1, &Limits::default()).unwrap());
    drop(s);
    let mut s = lidar_ins::store::postgres::PgStore::open(&url).unwrap();
    assert_eq!(s.summary().unwrap().planes, 499);
    for p in &map[1..] {
        assert_trace(&mut old, p);
    }
}

/// A small tmpfs mounted for the test (root), unmounted when dropped.
struct SmallDisk {
    dir: tempfile::TempDir,
}

impl SmallDisk {
    fn mount(bytes: u64) -> SmallDisk {
        let dir = common::temp_dir("small-disk");
        Self::mount_cmd(
            &["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"],
            &dir,
        );
        SmallDisk { dir }
    }

    fn mount_cmd(args: &[&str], dir: &tempfile::TempDir) {
        let st = std::process::Command::new("mount")
            .args(args)
            .arg(dir.path())
            .status()
            .expect("mount");
        assert!(st.success(), "mount {args:?}: {st} (the test runs as root)");
    }

    fn read_only(&self, ro: bool) {
        let opt = if ro { "remount,ro" } else { "remount,rw" };
        Self::mount_cmd(&["-o", opt], &self.dir);
    }

    /// Fill the disk with a file of zeros until it refuses more.
    fn fill(&self) -> std::path::PathBuf {
        use std::io::Write;
        let path = self.dir.path().join("filler");
        let mut f = std::fs::File::create(&path).unwrap();
        let chunk = vec![0u8; 4096];
        while f.write_all(&chunk).and_then(|_| f.sync_data()).is_ok() {}
        path
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg(self.dir.path())
            .status();
    }
}

/// The map server's disk full, then read-only: each update is refused with that reason (the
/// map server turns it into `Rejected`, "not applied; retry with the same id"), nothing
/// acknowledged before is lost, no part of the refused update is kept, and the same update
/// applies once there is room again.
#[test]
fn a_full_or_read_only_disk_refuses_updates_and_loses_nothing() {
    let disk = SmallDisk::mount(4 << 20);
    let cfg = StoreConfig::Sqlite {
        path: disk.dir.path().join("map.db"),
    };
    let mut s = loaded(&cfg);
    let first = update("before", &[], vec![MapOp::Add(wall(100, 12.0, 50.0))]);
    let (_, tiles) = applied(&s.apply(&first, 10, &Limits::default()).unwrap());
    let many: Vec<MapOp> = (0..1000)
        .map(|k| {
            MapOp::Add(wall(
                1000 + k,
                40.0 * (k / 40) as f64,
                300.0 + 25.0 * (k % 40) as f64,
            ))
        })
        .collect();
    let big = update("while-full", &[], many);
    let filler = disk.fill();
    let err = s
        .apply(&big, 20, &Limits::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("full"), "{err}");
    drop(s);
    let mut s = cfg.open().unwrap(); // a restarted server
    assert_eq!(
        s.summary().unwrap().planes,
        51,
        "nothing of the refused update kept"
    );
    assert_eq!(
        s.history(0).unwrap().len(),
        1,
        "the acknowledged update kept"
    );
    std::fs::remove_file(filler).unwrap();
    applied(&s.apply(&big, 30, &Limits::default()).unwrap());
    assert_eq!(s.summary().unwrap().planes, 1051);

    // a read-only remount needs the files closed (Linux refuses it with writers open): the
    // server restarted onto a read-only disk either cannot open the store or cannot write
    drop(s);
    disk.read_only(true);
    let late = update("while-read-only", &tiles, vec![MapOp::Retire(100)]);
    let err = match cfg.open() {
        Err(e) => e.to_string(),
        Ok(mut s) => s
            .apply(&late, 40, &Limits::default())
            .unwrap_err()
            .to_string(),
    };
    println!("read-only disk: {err}");
    assert!(
        err.contains("Read-only file system") && err.contains("map.db"),
        "{err}"
    );
    disk.read_only(false);
    let mut s = cfg.open().unwrap();
    assert_eq!(s.history(0).unwrap().len(), 2);
    assert_eq!(s.summary().unwrap().planes, 1051);
    applied(&s.apply(&late, 50, &Limits::default()).unwrap());
}
