//! The embedded map store: one SQLite file in WAL mode (readers never wait for the writer;
//! `synchronous=FULL` so an acknowledged update survives a power cut), planes indexed by the
//! R*Tree module for region queries, one writer at a time (`BEGIN IMMEDIATE`). Updates given at
//! the same time through any of this process's handles of one file are group-committed
//! ([`group`]): several in one transaction, each in a savepoint of its own, one durable commit.

mod group;

use super::{
    apply_in, evidence_bytes, evidence_from_bytes, footprint, from_json, map_file, meets,
    plane_bytes, plane_from_bytes, settle_batch, share, tile_counts, to_json, HistoryEntry,
    MapBackend, Pass, PassPage, Region, Request, StoreError, Summary, TileRow, Txn,
};
use crate::map::store::MapFile;
use crate::map::update::{Limits, MapUpdate, Tile, TileVersion, UpdateAck};
use crate::map::Plane;
use group::{Answer, WriteQueue};
use rusqlite::{params, Connection, OptionalExtension, TransactionBehavior};
use std::path::Path;
use std::sync::Arc;

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS planes (id INTEGER PRIMARY KEY, body BLOB NOT NULL);
CREATE VIRTUAL TABLE IF NOT EXISTS plane_index USING rtree(id, min_n, max_n, min_e, max_e);
CREATE TABLE IF NOT EXISTS tiles (tile_n INTEGER NOT NULL, tile_e INTEGER NOT NULL,
  version INTEGER NOT NULL, planes INTEGER NOT NULL, PRIMARY KEY (tile_n, tile_e)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS history (version INTEGER PRIMARY KEY, id TEXT NOT NULL,
  entry TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS acks (id TEXT PRIMARY KEY, request TEXT NOT NULL, ack TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS passes (seq INTEGER PRIMARY KEY, id TEXT NOT NULL UNIQUE,
  vehicle TEXT NOT NULL, map_version INTEGER NOT NULL, time_ns INTEGER NOT NULL,
  evidence BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS pass_horizon (one INTEGER PRIMARY KEY CHECK (one = 0),
  seq INTEGER NOT NULL);
";

/// The memory map's upper bound: the file's size up to this (a city of 1 M planes is ~0.4 GB).
const MMAP_BYTES: i64 = 1 << 30;

pub struct SqliteStore {
    conn: Connection,
    /// The updates of every handle of this file in this process, group-committed.
    writes: Arc<WriteQueue>,
}

impl SqliteStore {
    /// Open (creating when missing) the store at `path`.
    pub fn open(path: &Path) -> Result<SqliteStore, StoreError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .map_err(|e| StoreError::Refused(format!("{}: {e}", dir.display())))?;
        }
        let setup = || -> rusqlite::Result<Connection> {
            let conn = Connection::open(path)?;
            conn.busy_timeout(std::time::Duration::from_secs(5))?;
            conn.pragma_update(None, "journal_mode", "WAL")?;
            conn.pragma_update(None, "synchronous", "FULL")?;
            // reads from the page cache the kernel already holds, not through read(2) into a
            // second copy (a region query touches a few scattered pages of a large file)
            conn.pragma_update(None, "mmap_size", MMAP_BYTES)?;
            conn.execute_batch(SCHEMA)?;
            Ok(conn)
        };
        let conn = setup().map_err(|e| open_error(path, e))?;
        Ok(SqliteStore {
            conn,
            writes: WriteQueue::of(path),
        })
    }
}

fn meta(c: &Connection, key: &str) -> Result<Option<String>, StoreError> {
    Ok(c.prepare_cached("SELECT value FROM meta WHERE key = ?1")?
        .query_row([key], |r| r.get(0))
        .optional()?)
}

/// SQLite's "unable to open database file" says neither which file nor why: name the path and
/// add what the file system says (a read-only disk, a missing permission).
fn open_error(path: &Path, e: rusqlite::Error) -> StoreError {
    let why = match std::fs::OpenOptions::new().append(true).open(path) {
        Err(io) => format!("{e} ({io})"),
        Ok(_) => e.to_string(),
    };
    StoreError::Open {
        path: path.to_path_buf(),
        why,
    }
}

/// One update's reads and writes, in the batch's transaction on `tx`.
struct SqliteTxn<'a> {
    tx: &'a Connection,
    base: u64,
}

impl Txn for SqliteTxn<'_> {
    fn prior_ack(&mut self, id: &str) -> Result<Option<(String, UpdateAck)>, StoreError> {
        let row: Option<(String, String)> = self
            .tx
            .prepare_cached("SELECT request, ack FROM acks WHERE id = ?1")?
            .query_row([id], |r| Ok((r.get(0)?, r.get(1)?)))
            .optional()?;
        row.map(|(req, ack)| Ok((req, from_json("ack", &ack)?)))
            .transpose()
    }

    fn plane(&mut self, id: u32) -> Result<Option<Plane>, StoreError> {
        let b: Option<Vec<u8>> = self
            .tx
            .prepare_cached("SELECT body FROM planes WHERE id = ?1")?
            .query_row([id], |r| r.get(0))
            .optional()?;
        b.map(|b| plane_from_bytes(&b)).transpose()
    }

    fn lock_tiles(&mut self, tiles: &[Tile]) -> Result<Vec<TileRow>, StoreError> {
        // BEGIN IMMEDIATE already holds the only write lock
        let mut q = self.tx.prepare_cached(
            "SELECT version, planes FROM tiles WHERE tile_n = ?1 AND tile_e = ?2",
        )?;
        tiles
            .iter()
            .map(|t| {
                let row = q
                    .query_row([t[0], t[1]], |r| {
                        Ok(TileRow {
                            version: r.get::<_, i64>(0)? as u64,
                            planes: r.get::<_, i64>(1)? as u64,
                        })
                    })
                    .optional()?;
                Ok(row.unwrap_or_default())
            })
            .collect()
    }

    fn next_version(&mut self) -> Result<u64, StoreError> {
        let top: Option<i64> = self
            .tx
            .prepare_cached("SELECT max(version) FROM history")?
            .query_row([], |r| r.get(0))?;
        Ok(self.base.max(top.unwrap_or(0) as u64) + 1)
    }

    fn write_plane(&mut self, id: u32, plane: Option<&Plane>) -> Result<(), StoreError> {
        self.tx
            .prepare_cached("DELETE FROM planes WHERE id = ?1")?
            .execute([id])?;
        self.tx
            .prepare_cached("DELETE FROM plane_index WHERE id = ?1")?
            .execute([id])?;
        if let Some(p) = plane {
            insert_plane(self.tx, p)?;
        }
        Ok(())
    }

    fn write_tile(&mut self, tile: Tile, row: TileRow) -> Result<(), StoreError> {
        self.tx
            .prepare_cached(
                "INSERT OR REPLACE INTO tiles (tile_n, tile_e, version, planes) \
                 VALUES (?1, ?2, ?3, ?4)",
            )?
            .execute(params![
                tile[0],
                tile[1],
                row.version as i64,
                row.planes as i64
            ])?;
        Ok(())
    }

    fn record(&mut self, entry: &HistoryEntry) -> Result<(), StoreError> {
        self.tx
            .prepare_cached("INSERT INTO history (version, id, entry) VALUES (?1, ?2, ?3)")?
            .execute(params![entry.version as i64, entry.id, to_json(entry)])?;
        Ok(())
    }

    fn record_ack(&mut self, id: &str, request: &str, ack: &UpdateAck) -> Result<(), StoreError> {
        self.tx
            .prepare_cached("INSERT INTO acks (id, request, ack) VALUES (?1, ?2, ?3)")?
            .execute(params![id, request, to_json(ack)])?;
        Ok(())
    }
}

fn insert_plane(tx: &Connection, p: &Plane) -> Result<(), StoreError> {
    let f = footprint(p);
    tx.prepare_cached("INSERT INTO planes (id, body) VALUES (?1, ?2)")?
        .execute(params![p.id, plane_bytes(p)])?;
    tx.prepare_cached("INSERT INTO plane_index VALUES (?1, ?2, ?3, ?4, ?5)")?
        .execute(params![p.id, f[0], f[1], f[2], f[3]])?;
    Ok(())
}

impl MapBackend for SqliteStore {
    fn summary(&mut self) -> Result<Summary, StoreError> {
        let planes: i64 = self
            .conn
            .query_row("SELECT count(*) FROM planes", [], |r| r.get(0))?;
        let datum = meta(&self.conn, "datum")?
            .map(|d| from_json("datum", &d))
            .transpose()?;
        Ok(Summary {
            version: Self::version_in(&self.conn)?,
            planes: planes as u64,
            datum,
        })
    }

    fn region(&mut self, center: [f64; 2], radius: f64) -> Result<Region, StoreError> {
        let r = radius.max(0.0);
        let tx = self.conn.transaction()?; // one snapshot for planes, tiles and version
        let planes = region_planes(&tx, center, r)?;
        let tiles = region_tiles(&tx, center, r)?;
        let s = SqliteStore::version_in(&tx)?;
        tx.finish()?;
        Ok(Region {
            version: s,
            tiles,
            planes,
        })
    }

    /// Every page of the R*Tree's nodes, once (1 M planes: 66 MB, about 20 ms): a region
    /// query walks several nodes, and in a new process each first touch of a page of the
    /// memory map is a page fault, which made the p99 of its first 2000 queries up to 5× the
    /// steady one. `count(*)` reads each node's page without decoding it.
    fn warm_index(&mut self) -> Result<(), StoreError> {
        self.conn
            .query_row("SELECT count(*) FROM plane_index_node", [], |r| {
                r.get::<_, i64>(0)
            })?;
        Ok(())
    }

    fn plane(&mut self, id: u32) -> Result<Option<Plane>, StoreError> {
        let b: Option<Vec<u8>> = self
            .conn
            .prepare_cached("SELECT body FROM planes WHERE id = ?1")?
            .query_row([id], |r| r.get(0))
            .optional()?;
        b.map(|b| plane_from_bytes(&b)).transpose()
    }

    fn apply(
        &mut self,
        up: &MapUpdate,
        time_ns: i64,
        limits: &Limits,
    ) -> Result<UpdateAck, StoreError> {
        let req = Request {
            up: up.clone(),
            time_ns,
            limits: *limits,
        };
        let conn = &self.conn;
        self.writes.submit(req, |batch| apply_batch(conn, batch))
    }

    /// The whole batch into the file's queue at once: committed with as few fsyncs as the
    /// queue's bounds allow (one per 64 updates), also when one thread gives them all.
    fn apply_batch(&mut self, batch: &[Request]) -> Vec<Answer> {
        let conn = &self.conn;
        self.writes
            .submit_all(batch.to_vec(), |b| apply_batch(conn, b))
    }

    fn history(&mut self, after: u64) -> Result<Vec<HistoryEntry>, StoreError> {
        let mut q = self
            .conn
            .prepare("SELECT entry FROM history WHERE version > ?1 ORDER BY version")?;
        let rows = q.query_map([after as i64], |r| r.get::<_, String>(0))?;
        rows.map(|e| from_json("history entry", &e?)).collect()
    }

    fn load(&mut self, file: &MapFile) -> Result<(), StoreError> {
        let tx = self
            .conn
            .transaction_with_behavior(TransactionBehavior::Immediate)?;
        let n: i64 = tx.query_row(
            "SELECT (SELECT count(*) FROM planes) + (SELECT count(*) FROM history)",
            [],
            |r| r.get(0),
        )?;
        if n > 0 {
            return Err(StoreError::Refused(
                "the store is not empty: load into a new one".into(),
            ));
        }
        for p in &file.planes {
            insert_plane(&tx, p)?;
        }
        for (t, n) in tile_counts(&file.planes) {
            tx.execute(
                "INSERT INTO tiles (tile_n, tile_e, version, planes) VALUES (?1, ?2, 0, ?3)",
                params![t[0], t[1], n as i64],
            )?;
        }
        let datum = file.datum.as_ref().map(to_json);
        tx.execute("DELETE FROM meta", [])?;
        tx.execute(
            "INSERT INTO meta (key, value) VALUES ('base_version', ?1)",
            [file.version.to_string()],
        )?;
        if let Some(d) = datum {
            tx.execute("INSERT INTO meta (key, value) VALUES ('datum', ?1)", [d])?;
        }
        tx.commit()?;
        Ok(())
    }

    fn export(&mut self) -> Result<MapFile, StoreError> {
        let s = self.summary()?;
        let mut q = self.conn.prepare("SELECT body FROM planes ORDER BY id")?;
        let rows = q.query_map([], |r| r.get::<_, Vec<u8>>(0))?;
        let planes = rows
            .map(|b| plane_from_bytes(&b?))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(map_file(s.version, s.datum, planes))
    }

    fn add_pass(&mut self, pass: &Pass) -> Result<Option<u64>, StoreError> {
        // the write lock first: numbers are taken and committed one writer at a time
        let tx = self
            .conn
            .transaction_with_behavior(TransactionBehavior::Immediate)?;
        let next = last_pass_number(&tx)? + 1;
        let n = tx
            .prepare_cached(
                "INSERT OR IGNORE INTO passes (seq, id, vehicle, map_version, time_ns, evidence) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            )?
            .execute(params![
                next as i64,
                pass.id,
                pass.vehicle,
                pass.map_version as i64,
                pass.time_ns,
                evidence_bytes(&pass.evidence)
            ])?;
        tx.commit()?;
        Ok((n == 1).then_some(next))
    }

    fn passes(&mut self, after: u64, limit: usize) -> Result<PassPage, StoreError> {
        let tx = self.conn.transaction()?; // one snapshot for the rows and the horizon
        let mut q = tx.prepare_cached(
            "SELECT seq, id, vehicle, map_version, time_ns, evidence FROM passes \
             WHERE seq > ?1 ORDER BY seq LIMIT ?2",
        )?;
        let mut rows = q.query(params![after as i64, limit as i64])?;
        let mut passes = Vec::new();
        while let Some(r) = rows.next()? {
            let evidence =
                evidence_from_bytes(r.get_ref(5)?.as_blob().map_err(rusqlite::Error::from)?)?;
            let pass = Pass {
                id: r.get(1)?,
                vehicle: r.get(2)?,
                map_version: r.get::<_, i64>(3)? as u64,
                time_ns: r.get(4)?,
                evidence,
            };
            passes.push((r.get::<_, i64>(0)? as u64, pass));
        }
        drop(rows);
        drop(q);
        let horizon = pass_horizon(&tx)?;
        tx.finish()?;
        Ok(PassPage { horizon, passes })
    }

    fn prune_passes(&mut self, before_ns: i64) -> Result<u64, StoreError> {
        let tx = self
            .conn
            .transaction_with_behavior(TransactionBehavior::Immediate)?;
        let horizon = pass_horizon(&tx)?;
        let newest: Option<i64> = tx.query_row(
            "SELECT max(seq) FROM passes WHERE time_ns < ?1",
            [before_ns],
            |r| r.get(0),
        )?;
        let Some(h) = newest.map(|h| h as u64).filter(|h| *h > horizon) else {
            return Ok(horizon);
        };
        tx.execute("DELETE FROM passes WHERE seq <= ?1", [h as i64])?;
        tx.execute(
            "INSERT OR REPLACE INTO pass_horizon (one, seq) VALUES (0, ?1)",
            [h as i64],
        )?;
        tx.commit()?;
        Ok(h)
    }
}

/// Every pass numbered up to this was pruned.
fn pass_horizon(c: &Connection) -> Result<u64, StoreError> {
    let h: Option<i64> = c
        .prepare_cached("SELECT seq FROM pass_horizon WHERE one = 0")?
        .query_row([], |r| r.get(0))
        .optional()?;
    Ok(h.unwrap_or(0).max(0) as u64)
}

/// The newest pass number ever given: the newest row's, or the horizon when all were pruned.
fn last_pass_number(c: &Connection) -> Result<u64, StoreError> {
    let top: Option<i64> = c
        .prepare_cached("SELECT max(seq) FROM passes")?
        .query_row([], |r| r.get(0))?;
    Ok((top.unwrap_or(0).max(0) as u64).max(pass_horizon(c)?))
}

/// Busy refusals a batch's `BEGIN IMMEDIATE` is tried again after (each after the 5 s busy
/// timeout): SQLite's busy handler is not fair, so under writers of other processes one can
/// wait past the timeout while others keep taking the lock; a refusal changed nothing.
const BUSY_RETRIES: u32 = 5;

fn is_busy(e: &rusqlite::Error) -> bool {
    e.sqlite_error_code() == Some(rusqlite::ErrorCode::DatabaseBusy)
}

/// A batch's transaction on the write lock (`BEGIN IMMEDIATE`), rolled back when dropped
/// uncommitted. Statements run on the connection itself (a savepoint per update inside).
struct WriteTxn<'c> {
    c: &'c Connection,
}

impl<'c> WriteTxn<'c> {
    fn begin(c: &'c Connection) -> Result<WriteTxn<'c>, StoreError> {
        let mut attempt = 0;
        loop {
            match c.execute_batch("BEGIN IMMEDIATE") {
                Err(e) if is_busy(&e) && attempt < BUSY_RETRIES => attempt += 1,
                r => return Ok(r.map(|()| WriteTxn { c })?),
            }
        }
    }

    /// `COMMIT`: returns once the commit is durable (WAL, `synchronous=FULL`: fsync'd).
    fn commit(self) -> Result<(), StoreError> {
        Ok(self.c.execute_batch("COMMIT")?)
    }
}

impl Drop for WriteTxn<'_> {
    fn drop(&mut self) {
        if !self.c.is_autocommit() {
            // nothing to do about a failed rollback: SQLite undoes the transaction anyway
            // when the connection closes or the next one begins on a hot journal
            let _ = self.c.execute_batch("ROLLBACK");
        }
    }
}

/// Apply a batch in as few transactions as it takes, each committed durably before any of its
/// updates is answered. One update's rejection, conflict or error touches only that update
/// (its savepoint is rolled back); an error that ends the whole transaction (SQLite rolls back
/// on a full disk, for one) fails that update, and the others are applied in a new one.
fn apply_batch(c: &Connection, batch: &[Request]) -> Vec<Answer> {
    settle_batch(batch.len(), |open| one_transaction(c, batch, open))
}

/// One transaction over the `open` updates of `batch`: the answers it settles — all of them,
/// or, when an update's error ended the transaction, that update's and the errors before it
/// (the others, rolled back unanswered, go into the next transaction).
fn one_transaction(c: &Connection, batch: &[Request], open: &[usize]) -> Vec<(usize, Answer)> {
    let tx = match WriteTxn::begin(c) {
        Ok(tx) => tx,
        Err(e) => return share(e, open),
    };
    let base = match base_version(c) {
        Ok(b) => b,
        Err(e) => return share(e, open),
    };
    let (mut settled, mut acks) = (Vec::new(), Vec::new());
    for &i in open {
        match in_savepoint(c, base, &batch[i]) {
            Ok(Ok(ack)) => acks.push((i, ack)),
            Ok(Err(e)) => settled.push((i, Err(e))),
            Err(e) => {
                settled.push((i, Err(e)));
                return settled;
            }
        }
    }
    let committed: Vec<usize> = acks.iter().map(|(i, _)| *i).collect();
    match tx.commit() {
        Ok(()) => settled.extend(acks.into_iter().map(|(i, a)| (i, Ok(a)))),
        Err(e) => settled.extend(share(e, &committed)),
    }
    settled
}

/// One update in a savepoint of its own: released when it is answered, rolled back (no trace
/// left for the batch's others) when it fails. `Err`: the batch's transaction is gone or in
/// an unknown state, the update failed with that error.
fn in_savepoint(c: &Connection, base: u64, r: &Request) -> Result<Answer, StoreError> {
    c.prepare_cached("SAVEPOINT an_update")?.execute([])?;
    let mut t = SqliteTxn { tx: c, base };
    let answer = apply_in(&mut t, &r.up, r.time_ns, &r.limits).and_then(|ack| {
        c.prepare_cached("RELEASE an_update")?.execute([])?;
        Ok(ack)
    });
    match answer {
        Ok(ack) => Ok(Ok(ack)),
        Err(e) if c.is_autocommit() => Err(e),
        Err(e) => match c.execute_batch("ROLLBACK TO an_update; RELEASE an_update") {
            Ok(()) => Ok(Err(e)),
            Err(_) => Err(e),
        },
    }
}

/// The loaded map file's version (the first update's is one above it).
fn base_version(c: &Connection) -> Result<u64, StoreError> {
    Ok(meta(c, "base_version")?
        .and_then(|v| v.parse().ok())
        .unwrap_or(0))
}

impl SqliteStore {
    /// The store's version in one cached statement (parsing a statement per call cost more
    /// than running it).
    fn version_in(c: &Connection) -> Result<u64, StoreError> {
        let v: i64 = c.prepare_cached(VERSION)?.query_row([], |r| r.get(0))?;
        Ok(v.max(0) as u64)
    }
}

/// The newest applied update's version, or the loaded map file's (`base_version`).
const VERSION: &str = "SELECT max(coalesce((SELECT max(version) FROM history), 0), \
     coalesce((SELECT CAST(value AS INTEGER) FROM meta WHERE key = 'base_version'), 0))";

/// The planes whose footprint meets the square `center ± r`, by id: the R*Tree's candidates,
/// then the exact test (the R*Tree keeps 32-bit bounds rounded outwards). Sorted here, not by
/// the statement (its temporary B-tree cost more than the sort).
fn region_planes(c: &Connection, center: [f64; 2], r: f64) -> Result<Vec<Plane>, StoreError> {
    let mut q = c.prepare_cached(
        "SELECT p.body FROM plane_index i JOIN planes p ON p.id = i.id \
         WHERE i.max_n >= ?1 AND i.min_n <= ?2 AND i.max_e >= ?3 AND i.min_e <= ?4",
    )?;
    let mut rows = q.query(params![
        center[0] - r,
        center[0] + r,
        center[1] - r,
        center[1] + r
    ])?;
    let mut planes = Vec::new();
    while let Some(row) = rows.next()? {
        let p = plane_from_bytes(row.get_ref(0)?.as_blob().map_err(rusqlite::Error::from)?)?;
        if meets(&footprint(&p), center, r) {
            planes.push(p);
        }
    }
    planes.sort_by_key(|p| p.id);
    Ok(planes)
}

/// Rows of tiles up to which a region's tiles are read one row of tiles (one `tile_n`) at a
/// time; a larger region reads the whole range at once.
const TILE_ROWS_SEEK: i64 = 64;

/// The changed tiles meeting the square `center ± r`, by tile. The key is (tile_n, tile_e): a
/// range on both columns seeks only on tile_n and walks every tile_e of those rows (200 rows of
/// a 50 km city per row), so each row of tiles is read by its own seek on (tile_n, tile_e).
fn region_tiles(c: &Connection, center: [f64; 2], r: f64) -> Result<Vec<TileVersion>, StoreError> {
    let lo = crate::map::update::tile_of_point([center[0] - r, center[1] - r]);
    let hi = crate::map::update::tile_of_point([center[0] + r, center[1] + r]);
    let row = |r: &rusqlite::Row| {
        Ok(TileVersion {
            tile: [r.get(0)?, r.get(1)?],
            version: r.get::<_, i64>(2)? as u64,
        })
    };
    if hi[0] as i64 - lo[0] as i64 >= TILE_ROWS_SEEK {
        let mut q = c.prepare_cached(
            "SELECT tile_n, tile_e, version FROM tiles WHERE tile_n BETWEEN ?1 AND ?2 \
             AND tile_e BETWEEN ?3 AND ?4 AND version > 0 ORDER BY tile_n, tile_e",
        )?;
        let rows = q.query_map(params![lo[0], hi[0], lo[1], hi[1]], row)?;
        return Ok(rows.collect::<Result<_, _>>()?);
    }
    let mut q = c.prepare_cached(
        "SELECT tile_n, tile_e, version FROM tiles WHERE tile_n = ?1 \
         AND tile_e BETWEEN ?2 AND ?3 AND version > 0 ORDER BY tile_e",
    )?;
    let mut out = Vec::new();
    for n in lo[0]..=hi[0] {
        for t in q.query_map(params![n, lo[1], hi[1]], row)? {
            out.push(t?);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::update::{tile_of, MapOp};

    /// A wall of 20 m along east at (north, east): walls 1..=3 are 100 m apart in tile [0, 0].
    fn wall(id: u32, north: f64, east: f64) -> Plane {
        Plane::vertical_wall(id, [north, east], [north, east + 20.0], -10.0, 1.0)
    }

    fn store() -> (SqliteStore, tempfile::TempDir) {
        let dir = tempfile::tempdir().unwrap();
        let mut s = SqliteStore::open(&dir.path().join("map.db")).unwrap();
        let walls = (0..3).map(|k| wall(k + 1, 5.0 + 100.0 * k as f64, 10.0));
        s.load(&map_file(0, None, walls.collect())).unwrap();
        (s, dir)
    }

    fn req(id: &str, expected: &[TileVersion], ops: Vec<MapOp>) -> Request {
        Request {
            up: MapUpdate {
                id: id.into(),
                sender: "test".into(),
                comment: String::new(),
                expected_tiles: expected.to_vec(),
                ops,
            },
            time_ns: 1,
            limits: Limits::default(),
        }
    }

    fn history_ids(s: &mut SqliteStore) -> Vec<String> {
        s.history(0).unwrap().into_iter().map(|e| e.id).collect()
    }

    /// Neighbours in the same far tile east (tiles of 250 m): never in each other's way.
    fn far(id: u32, k: u32) -> MapOp {
        MapOp::Add(wall(id, 30.0, 1000.0 * k as f64))
    }

    /// In one batch: applied, rejected (an Add of a plane that exists), applied, a conflict
    /// (tile [0, 0] changed by the first), the first again (its own answer), applied: each
    /// answered for itself, and the rejected one left no trace.
    #[test]
    fn warming_the_index_reads_it_and_changes_no_answer() {
        let (mut s, _dir) = store();
        let before = s.region([105.0, 20.0], 10.0).unwrap();
        s.warm_index().unwrap();
        assert_eq!(s.region([105.0, 20.0], 10.0).unwrap(), before);
        assert_eq!(before.planes.len(), 1);
        let empty_dir = tempfile::tempdir().unwrap();
        let mut empty = SqliteStore::open(&empty_dir.path().join("map.db")).unwrap();
        empty.warm_index().unwrap();
    }

    #[test]
    fn a_rejected_update_in_a_batch_leaves_its_neighbours_applied() {
        let (mut s, _dir) = store();
        let t0 = tile_of(&wall(1, 5.0, 10.0));
        let v1 = TileVersion {
            tile: t0,
            version: 1,
        };
        let first = req("first", &[], vec![MapOp::Change(wall(1, 6.0, 10.0))]);
        let batch = [
            first.clone(),
            req(
                "dup",
                &[v1],
                vec![far(50, 1), MapOp::Add(wall(2, 9.0, 0.0))],
            ),
            req("next", &[], vec![far(60, 2)]),
            req("late", &[], vec![MapOp::Retire(3)]),
            first,
            req("last", &[], vec![far(70, 3)]),
        ];
        let a: Vec<UpdateAck> = apply_batch(&s.conn, &batch)
            .into_iter()
            .map(Result::unwrap)
            .collect();
        assert_eq!(
            a[0],
            UpdateAck::Applied {
                version: 1,
                tiles: vec![v1]
            }
        );
        let UpdateAck::Rejected { reason } = &a[1] else {
            panic!("{:?}", a[1])
        };
        assert_eq!(reason, "plane 2: Add of a plane that exists");
        assert!(
            matches!(a[2], UpdateAck::Applied { version: 2, .. }),
            "{:?}",
            a[2]
        );
        assert_eq!(a[3], UpdateAck::Conflict { tiles: vec![v1] });
        assert_eq!(a[4], a[0], "a repeated id in the batch: the first answer");
        assert!(
            matches!(a[5], UpdateAck::Applied { version: 3, .. }),
            "{:?}",
            a[5]
        );
        assert_eq!(history_ids(&mut s), ["first", "next", "last"]);
        assert_eq!(s.plane(50).unwrap(), None, "nothing of the rejected update");
        assert!(s.plane(60).unwrap().is_some() && s.plane(70).unwrap().is_some());
    }

    /// An update whose statement fails (a trigger refuses plane 666 after plane 665 was
    /// written) fails alone, its savepoint rolled back; one whose failure ends the whole
    /// transaction (the trigger's ROLLBACK for plane 667) fails alone too: the others, rolled
    /// back with it, are applied again in the next transaction.
    #[test]
    fn an_update_failing_in_a_batch_fails_alone_even_when_it_ends_the_transaction() {
        let (mut s, _dir) = store();
        s.conn
            .execute_batch(
                "CREATE TEMP TRIGGER refuse BEFORE INSERT ON planes \
                 WHEN NEW.id = 666 BEGIN SELECT RAISE(ABORT, 'refused by the test'); END; \
                 CREATE TEMP TRIGGER end_all BEFORE INSERT ON planes \
                 WHEN NEW.id = 667 BEGIN SELECT RAISE(ROLLBACK, 'ended by the test'); END;",
            )
            .unwrap();
        let batch = [
            req("a", &[], vec![far(10, 1)]),
            req("fails", &[], vec![far(665, 2), far(666, 2)]),
            req("b", &[], vec![far(20, 3)]),
            req("ends", &[], vec![far(667, 4)]),
            req("c", &[], vec![far(30, 5)]),
        ];
        let a = apply_batch(&s.conn, &batch);
        let err = |k: usize| a[k].as_ref().unwrap_err().to_string();
        assert!(err(1).contains("refused by the test"), "{}", err(1));
        assert!(err(3).contains("ended by the test"), "{}", err(3));
        for k in [0, 2, 4] {
            assert!(
                matches!(a[k], Ok(UpdateAck::Applied { .. })),
                "{k}: {:?}",
                a[k]
            );
        }
        assert_eq!(history_ids(&mut s), ["a", "b", "c"]);
        assert_eq!(
            s.plane(665).unwrap(),
            None,
            "the failed update's first write undone"
        );
        let known: i64 = s
            .conn
            .query_row(
                "SELECT count(*) FROM acks WHERE id IN ('fails', 'ends')",
                [],
                |r| r.get(0),
            )
            .unwrap();
        assert_eq!(
            known, 0,
            "a failed update is not recorded: sent again, it is applied"
        );
    }
}
