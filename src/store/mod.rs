//! The fleet map on a database: one [`MapBackend`] trait, two backends — [`sqlite`] (embedded,
//! one file, WAL, the R*Tree module) and [`postgres`] (a server several map-server replicas
//! share) — and the update logic they share ([`apply_in`] over a [`Txn`]), so both enforce the
//! same rules: per-tile compare-and-set, ids chosen by the sender (a repeated id gets the first
//! acknowledgement), limits, and an audit entry for every applied update.
//!
//! The store also keeps the fleet's change-detection evidence ([`Pass`]): each accepted pass
//! appended once (by its identity) under a sequence number that orders every replica's
//! reading of it the same way, and pruned by age ([`MapBackend::prune_passes`]).
//!
//! Synchronous like the core (the map server calls it off its async workers); the clock is the
//! caller's (`time_ns`).

pub mod postgres;
pub mod sqlite;

use crate::geo::Datum;
use crate::map::store::{MapFile, FORMAT};
use crate::map::update::{tile_of, Limits, MapOp, MapUpdate, Tile, TileVersion, UpdateAck};
use crate::map::Plane;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("sqlite: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("postgres: {}", postgres_message(.0))]
    Postgres(#[from] ::postgres::Error),
    #[error("map store content: {0}")]
    Corrupt(String),
    #[error("{path}: cannot open the map store: {why}")]
    Open { path: PathBuf, why: String },
    #[error("{0}")]
    Refused(String),
    /// The PostgreSQL server has not got an extension the store needs (PostGIS): named with
    /// the Debian package that provides it for the server's major version.
    #[error(
        "PostgreSQL {server_major} has no '{extension}' extension: install it on the \
         database server (Debian: apt-get install {package})"
    )]
    MissingExtension {
        extension: &'static str,
        server_major: u32,
        package: String,
    },
    /// A concurrent transaction changed what this one read; the backend tries again.
    #[error("{0}")]
    Retry(String),
    /// The failure of a whole group commit (several senders' updates in one transaction:
    /// [`MapBackend::apply_batch`]), one shared error for each of them: none was acknowledged
    /// (the transaction was not committed), and sending one again with the same id is safe.
    #[error("{0}")]
    Batch(std::sync::Arc<StoreError>),
    /// The caller whose thread was applying this update's group commit panicked before it
    /// answered: the outcome is unknown, and sending the update again with the same id is safe.
    #[error("the map store's writer stopped before answering: send the update again (same id)")]
    WriterLost,
}

/// Which database holds the map (the map server's `[map_server.store]`).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(tag = "backend", rename_all = "lowercase", deny_unknown_fields)]
pub enum StoreConfig {
    /// An SQLite file (created when missing).
    Sqlite { path: PathBuf },
    /// A PostgreSQL connection string (`host=/run/postgresql dbname=lidar_ins`, or a
    /// `postgresql://` URL); the tables are created when missing.
    Postgres { url: String },
}

impl StoreConfig {
    /// `sqlite:PATH` or `postgres:URL` (the command line's `--store`).
    pub fn parse(s: &str) -> Result<StoreConfig, BadStoreSpec> {
        match s.split_once(':') {
            Some(("sqlite", p)) => Ok(StoreConfig::Sqlite { path: p.into() }),
            Some(("postgres", u)) => Ok(StoreConfig::Postgres { url: u.into() }),
            _ => Err(BadStoreSpec(s.to_string())),
        }
    }

    pub fn open(&self) -> Result<Box<dyn MapBackend>, StoreError> {
        Ok(match self {
            StoreConfig::Sqlite { path } => Box::new(sqlite::SqliteStore::open(path)?),
            StoreConfig::Postgres { url } => Box::new(postgres::PgStore::open(url)?),
        })
    }
}

/// A `--store` that names no backend.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("store '{0}': use sqlite:PATH or postgres:URL")]
pub struct BadStoreSpec(pub String);

/// The planes of a region with the versions of its tiles.
#[derive(Debug, Clone, PartialEq)]
pub struct Region {
    /// The map version: the newest applied update's.
    pub version: u64,
    /// The tiles meeting the query square that were ever changed, by tile.
    pub tiles: Vec<TileVersion>,
    /// The planes whose footprint meets the query square, by id.
    pub planes: Vec<Plane>,
}

/// What the store holds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub version: u64,
    pub planes: u64,
    pub datum: Option<Datum>,
}

/// One plane before and after an update (None: absent).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlaneChange {
    pub id: u32,
    pub before: Option<Plane>,
    pub after: Option<Plane>,
}

/// An applied update, as the history keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HistoryEntry {
    pub version: u64,
    pub id: String,
    pub sender: String,
    pub comment: String,
    /// When the store applied it (ns since the Unix epoch, the server's clock).
    pub time_ns: i64,
    pub tiles: Vec<TileVersion>,
    pub changes: Vec<PlaneChange>,
}

/// One accepted pass of a vehicle's change-detection evidence, as the store keeps it.
#[derive(Debug, Clone, PartialEq)]
pub struct Pass {
    /// The pass's identity ([`crate::map::change::pass_id`]): stored once, whoever sends it.
    pub id: String,
    pub vehicle: String,
    /// The map version the pass was formed against.
    pub map_version: u64,
    /// When a map server received it (ns since the Unix epoch, that server's clock).
    pub time_ns: i64,
    pub evidence: crate::map::change::PassEvidence,
}

/// Stored passes after a sequence number, read in one snapshot with the pruning horizon.
#[derive(Debug, Clone, PartialEq)]
pub struct PassPage {
    /// Every pass numbered up to this was pruned (0: none ever was).
    pub horizon: u64,
    /// (sequence number, pass), in sequence order: the order every reader takes them in.
    pub passes: Vec<(u64, Pass)>,
}

/// One update with what [`MapBackend::apply`] takes besides it (an element of
/// [`MapBackend::apply_batch`]).
#[derive(Debug, Clone)]
pub struct Request {
    pub up: MapUpdate,
    pub time_ns: i64,
    pub limits: Limits,
}

/// A map store.
pub trait MapBackend: Send {
    fn summary(&mut self) -> Result<Summary, StoreError>;
    /// The planes whose footprint meets the square `center ± radius` (north, east, m).
    fn region(&mut self, center: [f64; 2], radius: f64) -> Result<Region, StoreError>;
    /// Ready this handle for region queries before it serves them: a backend whose index is
    /// read through a memory map (SQLite) touches its pages once here, so that the first
    /// queries of a new process do not each fault them in. The default does nothing.
    fn warm_index(&mut self) -> Result<(), StoreError> {
        Ok(())
    }
    /// One plane by id (`None` when the store has no such plane).
    fn plane(&mut self, id: u32) -> Result<Option<Plane>, StoreError>;
    /// Apply `up` (see [`apply_in`]); `Applied` is returned only once durably committed.
    fn apply(
        &mut self,
        up: &MapUpdate,
        time_ns: i64,
        limits: &Limits,
    ) -> Result<UpdateAck, StoreError>;
    /// Apply several updates in order, each answered as [`MapBackend::apply`] answers it
    /// (every `Applied` durably committed before this returns): a backend that can commits
    /// them together (SQLite and PostgreSQL: group commit, a savepoint per update), the others
    /// one at a time (this default).
    fn apply_batch(&mut self, batch: &[Request]) -> Vec<Result<UpdateAck, StoreError>> {
        batch
            .iter()
            .map(|r| self.apply(&r.up, r.time_ns, &r.limits))
            .collect()
    }
    /// Applied updates with a version above `after`, oldest first.
    fn history(&mut self, after: u64) -> Result<Vec<HistoryEntry>, StoreError>;
    /// Load a map file into an empty store (its version becomes the store's base version).
    fn load(&mut self, file: &MapFile) -> Result<(), StoreError>;
    /// Every plane, as a map file.
    fn export(&mut self) -> Result<MapFile, StoreError>;
    /// Append a pass unless one of its id is stored: its sequence number, or `None` for a
    /// pass stored already. Numbers increase in commit order (a reader that has seen number
    /// `n` never later finds a pass below `n` it had not seen).
    fn add_pass(&mut self, pass: &Pass) -> Result<Option<u64>, StoreError>;
    /// The passes numbered above `after`, oldest first, at most `limit`.
    fn passes(&mut self, after: u64, limit: usize) -> Result<PassPage, StoreError>;
    /// Delete the passes up to the newest one received before `before_ns`: the horizon after.
    fn prune_passes(&mut self, before_ns: i64) -> Result<u64, StoreError>;
}

/// Answers of a batch's updates, by their index in the batch.
pub(crate) type Settled = Vec<(usize, Result<UpdateAck, StoreError>)>;

/// A batch's answers by index, settled by `step` transaction after transaction: `step` is
/// given the indices still unanswered, in order, and returns the answers its transaction
/// settled (those it leaves go into the next one). A step must settle at least one answer,
/// except a step that only opened a lost connection again (the backend allows one per batch):
/// so the loop ends.
pub(crate) fn settle_batch(
    n: usize,
    mut step: impl FnMut(&[usize]) -> Settled,
) -> Vec<Result<UpdateAck, StoreError>> {
    let mut answers: Vec<Option<Result<UpdateAck, StoreError>>> = (0..n).map(|_| None).collect();
    loop {
        let open: Vec<usize> = (0..n).filter(|&i| answers[i].is_none()).collect();
        if open.is_empty() {
            break;
        }
        for (i, a) in step(&open) {
            answers[i] = Some(a);
        }
    }
    answers
        .into_iter()
        .map(|a| a.expect("the loop ends when every update is answered"))
        .collect()
}

/// The same failure for each of the `open` updates of a batch (the error itself for a batch of
/// one): none of them was acknowledged, and each may be sent again under its id.
pub(crate) fn share(e: StoreError, open: &[usize]) -> Settled {
    if let [i] = open {
        return vec![(*i, Err(e))];
    }
    let e = std::sync::Arc::new(e);
    open.iter()
        .map(|&i| (i, Err(StoreError::Batch(e.clone()))))
        .collect()
}

/// A PostgreSQL error as its server said it (the client's own Display of a server error is
/// only "db error"): severity, message, SQLSTATE, and the detail and hint when given.
fn postgres_message(e: &::postgres::Error) -> String {
    let Some(db) = e.as_db_error() else {
        return e.to_string();
    };
    let mut m = format!("{} {}: {}", db.severity(), db.code().code(), db.message());
    for (label, part) in [("detail", db.detail()), ("hint", db.hint())] {
        if let Some(p) = part {
            m.push_str(&format!(" ({label}: {p})"));
        }
    }
    m
}

/// One tile's row: the version of the last update that changed it, and its plane count.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TileRow {
    pub version: u64,
    pub planes: u64,
}

/// The reads and writes of one update's transaction, as each backend does them.
pub trait Txn {
    /// The request and acknowledgement recorded under an update id.
    fn prior_ack(&mut self, id: &str) -> Result<Option<(String, UpdateAck)>, StoreError>;
    fn plane(&mut self, id: u32) -> Result<Option<Plane>, StoreError>;
    /// The planes of several ids (those the store has), by id: one statement where a round
    /// trip to the database is the cost.
    fn planes(&mut self, ids: &[u32]) -> Result<BTreeMap<u32, Plane>, StoreError> {
        let mut out = BTreeMap::new();
        for &id in ids {
            if let Some(p) = self.plane(id)? {
                out.insert(id, p);
            }
        }
        Ok(out)
    }
    /// Read a tile's row and hold it until the transaction ends (sorted order: no deadlock).
    fn lock_tiles(&mut self, tiles: &[Tile]) -> Result<Vec<TileRow>, StoreError>;
    fn next_version(&mut self) -> Result<u64, StoreError>;
    /// Insert, replace (`Some`) or delete (`None`) a plane and its index entry.
    fn write_plane(&mut self, id: u32, plane: Option<&Plane>) -> Result<(), StoreError>;
    fn write_tile(&mut self, tile: Tile, row: TileRow) -> Result<(), StoreError>;
    fn record(&mut self, entry: &HistoryEntry) -> Result<(), StoreError>;
    fn record_ack(&mut self, id: &str, request: &str, ack: &UpdateAck) -> Result<(), StoreError>;
}

/// The planes an update leaves, per plane id it touches: (before, after).
type Resolved = BTreeMap<u32, (Option<Plane>, Option<Plane>)>;

/// Replay the operations on the current planes; a reason naming the plane and rule if one
/// does not apply.
fn resolve(tx: &mut impl Txn, ops: &[MapOp]) -> Result<Result<Resolved, String>, StoreError> {
    let ids: Vec<u32> = ops.iter().map(MapOp::plane_id).collect();
    let stored = tx.planes(&ids)?;
    let mut out: Resolved = BTreeMap::new();
    for op in ops {
        let id = op.plane_id();
        let now = match out.get(&id) {
            Some((_, after)) => *after,
            None => {
                let p = stored.get(&id).copied();
                out.insert(id, (p, p));
                p
            }
        };
        let after = match (op, now) {
            (MapOp::Add(p), None) | (MapOp::Change(p), Some(_)) => Some(*p),
            (MapOp::Retire(_), Some(_)) => None,
            (MapOp::Add(_), Some(_)) => {
                return Ok(Err(format!("plane {id}: Add of a plane that exists")))
            }
            _ => {
                return Ok(Err(format!(
                    "plane {id}: no such plane to change or retire"
                )))
            }
        };
        out.get_mut(&id).expect("inserted above").1 = after;
    }
    Ok(Ok(out))
}

/// Every tile a resolved update touches (before and after of each plane), sorted.
fn touched(r: &Resolved) -> Vec<Tile> {
    let set: BTreeSet<Tile> = r
        .values()
        .flat_map(|(b, a)| b.iter().chain(a.iter()).map(tile_of))
        .collect();
    set.into_iter().collect()
}

/// The tiles the operations name: each new plane's and each existing plane's, sorted.
fn op_tiles(tx: &mut impl Txn, ops: &[MapOp]) -> Result<Vec<Tile>, StoreError> {
    let ids: Vec<u32> = ops.iter().map(MapOp::plane_id).collect();
    let mut set: BTreeSet<Tile> = tx.planes(&ids)?.values().map(tile_of).collect();
    for op in ops {
        if let MapOp::Add(p) | MapOp::Change(p) = op {
            set.insert(tile_of(p));
        }
    }
    Ok(set.into_iter().collect())
}

/// Planes per tile after the update; a reason naming a plane added to a tile over the limit.
fn count_planes(
    r: &Resolved,
    tiles: &[Tile],
    rows: &[TileRow],
    limits: &Limits,
) -> Result<BTreeMap<Tile, u64>, String> {
    let mut count: BTreeMap<Tile, i64> = tiles
        .iter()
        .zip(rows)
        .map(|(t, r)| (*t, r.planes as i64))
        .collect();
    for (b, a) in r.values() {
        b.iter()
            .for_each(|p| *count.entry(tile_of(p)).or_default() -= 1);
        a.iter()
            .for_each(|p| *count.entry(tile_of(p)).or_default() += 1);
    }
    for (id, (_, a)) in r {
        if let Some(p) = a {
            let n = count[&tile_of(p)];
            if n as u64 > limits.max_planes_per_tile {
                return Err(format!(
                    "plane {id}: tile {:?} would hold {n} planes, the limit is {} per tile",
                    tile_of(p),
                    limits.max_planes_per_tile
                ));
            }
        }
    }
    Ok(count
        .into_iter()
        .map(|(t, n)| (t, n.max(0) as u64))
        .collect())
}

/// The conflicting tiles' current versions (empty: every touched tile is as expected).
fn conflicts(up: &MapUpdate, tiles: &[Tile], rows: &[TileRow]) -> Vec<TileVersion> {
    let expected: BTreeMap<Tile, u64> = up
        .expected_tiles
        .iter()
        .map(|t| (t.tile, t.version))
        .collect();
    tiles
        .iter()
        .zip(rows)
        .filter(|(t, r)| expected.get(*t).copied().unwrap_or(0) != r.version)
        .map(|(t, r)| TileVersion {
            tile: *t,
            version: r.version,
        })
        .collect()
}

/// Apply an update in an open transaction (the caller commits whatever this returns, and rolls
/// back on `Err`): the prior answer for a known id; else limits, the operations, the tiles'
/// versions and plane counts are checked; an applied update writes its planes, tiles and
/// history entry. Every answer is recorded under the update's id.
pub fn apply_in(
    tx: &mut impl Txn,
    up: &MapUpdate,
    time_ns: i64,
    limits: &Limits,
) -> Result<UpdateAck, StoreError> {
    let request = serde_json::to_string(up).map_err(|e| StoreError::Corrupt(e.to_string()))?;
    if let Some((req, ack)) = tx.prior_ack(&up.id)? {
        if req == request {
            return Ok(ack);
        }
        return Ok(UpdateAck::Rejected {
            reason: format!("update id '{}' was used for another update", up.id),
        });
    }
    let ack = decide(tx, up, time_ns, limits)?;
    tx.record_ack(&up.id, &request, &ack)?;
    Ok(ack)
}

fn decide(
    tx: &mut impl Txn,
    up: &MapUpdate,
    time_ns: i64,
    limits: &Limits,
) -> Result<UpdateAck, StoreError> {
    let reject = |reason: String| Ok(UpdateAck::Rejected { reason });
    if let Err(why) = limits.check(up) {
        return reject(why.to_string());
    }
    let tiles = op_tiles(tx, &up.ops)?;
    let rows = tx.lock_tiles(&tiles)?;
    // versions first: a sender with a stale view learns the tiles to re-read
    let conflicting = conflicts(up, &tiles, &rows);
    if !conflicting.is_empty() {
        return Ok(UpdateAck::Conflict { tiles: conflicting });
    }
    // read under the tiles' locks; a plane moved into another tile meanwhile: start again
    let resolved = match resolve(tx, &up.ops)? {
        Ok(r) if touched(&r).iter().all(|t| tiles.contains(t)) => r,
        Ok(_) => return Err(StoreError::Retry("the planes moved meanwhile".into())),
        Err(why) => return reject(why),
    };
    let counts = match count_planes(&resolved, &tiles, &rows, limits) {
        Ok(c) => c,
        Err(why) => return reject(why),
    };
    let version = tx.next_version()?;
    write(tx, &resolved, &counts, version)?;
    let new_tiles: Vec<TileVersion> = tiles
        .iter()
        .map(|t| TileVersion { tile: *t, version })
        .collect();
    tx.record(&HistoryEntry {
        version,
        id: up.id.clone(),
        sender: up.sender.clone(),
        comment: up.comment.clone(),
        time_ns,
        tiles: new_tiles.clone(),
        changes: resolved
            .iter()
            .map(|(id, (b, a))| PlaneChange {
                id: *id,
                before: *b,
                after: *a,
            })
            .collect(),
    })?;
    Ok(UpdateAck::Applied {
        version,
        tiles: new_tiles,
    })
}

fn write(
    tx: &mut impl Txn,
    resolved: &Resolved,
    counts: &BTreeMap<Tile, u64>,
    version: u64,
) -> Result<(), StoreError> {
    for (id, (b, a)) in resolved {
        if b != a {
            tx.write_plane(*id, a.as_ref())?;
        }
    }
    for (tile, planes) in counts {
        tx.write_tile(
            *tile,
            TileRow {
                version,
                planes: *planes,
            },
        )?;
    }
    Ok(())
}

/// The update that takes the map back to its state at `version`, from the history after it:
/// each plane changed since goes back to its state before the first such change. Its expected
/// tiles are the current versions (the newest entry touching each tile).
pub fn revert_update(history: &[HistoryEntry], version: u64, id: String) -> MapUpdate {
    let mut first_before: BTreeMap<u32, Option<Plane>> = BTreeMap::new();
    let mut last_after: BTreeMap<u32, Option<Plane>> = BTreeMap::new();
    let mut tiles: BTreeMap<Tile, u64> = BTreeMap::new();
    for e in history.iter().filter(|e| e.version > version) {
        for c in &e.changes {
            first_before.entry(c.id).or_insert(c.before);
            last_after.insert(c.id, c.after);
        }
        for t in &e.tiles {
            let v = tiles.entry(t.tile).or_default();
            *v = (*v).max(t.version);
        }
    }
    let ops = first_before
        .iter()
        .filter_map(|(id, target)| match (last_after[id], target) {
            (Some(_), None) => Some(MapOp::Retire(*id)),
            (None, Some(t)) => Some(MapOp::Add(*t)),
            (Some(c), Some(t)) if c != *t => Some(MapOp::Change(*t)),
            _ => None,
        })
        .collect();
    MapUpdate {
        id,
        sender: String::new(),
        comment: format!("revert to version {version}"),
        expected_tiles: tiles
            .into_iter()
            .map(|(tile, version)| TileVersion { tile, version })
            .collect(),
        ops,
    }
}

/// A change proposal (`map::change`) as an update expecting the current versions of the tiles
/// within a tile of its plane: applied now or later (a review), it conflicts if the map there
/// changed meanwhile; a plane already gone expects nothing (the store answers the first answer
/// if this proposal was applied).
pub fn proposal_at_current_tiles(
    store: &mut dyn MapBackend,
    p: &crate::map::change::Proposal,
) -> Result<MapUpdate, StoreError> {
    let center = match p.update.ops.first() {
        Some(MapOp::Add(pl) | MapOp::Change(pl)) => pl.extent.center(),
        _ => match store.plane(p.plane_id)? {
            Some(q) => q.extent.center(),
            None => return Ok(p.at_tiles(Vec::new())),
        },
    };
    let tiles = store
        .region([center.x, center.y], crate::map::update::TILE_M)?
        .tiles;
    Ok(p.at_tiles(tiles))
}

/// A change proposal as an update ([`proposal_at_current_tiles`]) if the map about its plane
/// has not changed since version `known` (the newest the proposer has settled): `None` when a
/// tile there is newer, so a proposal made before another replica's change is not applied on
/// top of it (it is made again, or not, once the proposer has caught up).
pub fn proposal_if_unchanged_since(
    store: &mut dyn MapBackend,
    p: &crate::map::change::Proposal,
    known: u64,
) -> Result<Option<MapUpdate>, StoreError> {
    let up = proposal_at_current_tiles(store, p)?;
    Ok(up
        .expected_tiles
        .iter()
        .all(|t| t.version <= known)
        .then_some(up))
}

/// A pass's evidence as stored (postcard).
pub fn evidence_bytes(ev: &crate::map::change::PassEvidence) -> Vec<u8> {
    postcard::to_stdvec(ev).expect("in-memory serialization of plain data does not fail")
}

pub fn evidence_from_bytes(b: &[u8]) -> Result<crate::map::change::PassEvidence, StoreError> {
    postcard::from_bytes(b).map_err(|e| StoreError::Corrupt(format!("pass row: {e}")))
}

/// Apply a change proposal at the current tile versions ([`proposal_at_current_tiles`]; the
/// same proposal again gets the first answer, its id being the change's).
pub fn apply_proposal(
    store: &mut dyn MapBackend,
    p: &crate::map::change::Proposal,
    limits: &Limits,
    time_ns: i64,
) -> Result<UpdateAck, StoreError> {
    let up = proposal_at_current_tiles(store, p)?;
    store.apply(&up, time_ns, limits)
}

/// The footprint (north, east) of a plane's extent: `[min_n, max_n, min_e, max_e]`.
pub fn footprint(p: &Plane) -> [f64; 4] {
    let mut f = [
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    ];
    for c in p.extent.corners() {
        f[0] = f[0].min(c.x);
        f[1] = f[1].max(c.x);
        f[2] = f[2].min(c.y);
        f[3] = f[3].max(c.y);
    }
    f
}

/// Does the footprint meet the square `center ± radius`? (The exact test after an index's
/// coarser one: both backends answer the same planes.)
pub fn meets(f: &[f64; 4], center: [f64; 2], radius: f64) -> bool {
    f[1] >= center[0] - radius
        && f[0] <= center[0] + radius
        && f[3] >= center[1] - radius
        && f[2] <= center[1] + radius
}

/// Plane counts per tile of a map file (the tiles' rows of a freshly loaded store).
pub fn tile_counts(planes: &[Plane]) -> BTreeMap<Tile, u64> {
    let mut out = BTreeMap::new();
    for p in planes {
        *out.entry(tile_of(p)).or_insert(0) += 1;
    }
    out
}

/// A map file of the given content.
pub fn map_file(version: u64, datum: Option<Datum>, planes: Vec<Plane>) -> MapFile {
    MapFile {
        format: FORMAT.into(),
        version,
        datum,
        planes,
    }
}

/// A plane as stored (postcard: compact and fast to decode).
pub fn plane_bytes(p: &Plane) -> Vec<u8> {
    postcard::to_stdvec(p).expect("in-memory serialization of plain data does not fail")
}

pub fn plane_from_bytes(b: &[u8]) -> Result<Plane, StoreError> {
    postcard::from_bytes(b).map_err(|e| StoreError::Corrupt(format!("plane row: {e}")))
}

pub fn to_json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).expect("in-memory serialization of plain data does not fail")
}

pub fn from_json<T: serde::de::DeserializeOwned>(what: &str, s: &str) -> Result<T, StoreError> {
    serde_json::from_str(s).map_err(|e| StoreError::Corrupt(format!("{what}: {e}")))
}
