//! The fleet's map store on PostgreSQL with PostGIS: several map-server replicas share one
//! database. Each plane's footprint is a PostGIS `geometry` under a GiST index; region queries
//! take the index's candidates with `&&` against `ST_MakeEnvelope`. Updates lock their tiles'
//! rows (`SELECT … FOR UPDATE`, sorted) so updates of different tiles run concurrently;
//! versions come from a sequence (increasing, with gaps where a transaction rolled back).
//!
//! The map server's waiting updates are group-committed ([`MapBackend::apply_batch`]): one
//! transaction, a savepoint per update (a refused or failed update is rolled back alone), one
//! commit — one WAL flush for the batch, not one per update — and every answer only after it.
//! A batch holds its tiles' locks until that commit, in its updates' order rather than sorted,
//! so two replicas' batches can deadlock: PostgreSQL fails one wait, and that batch commits
//! what it did and goes on in a new transaction (`PgStore::one_transaction`). Every update
//! writes (its ack at least), so each savepoint is a subtransaction: the map server's 64 per
//! batch fit the 64 a session keeps in shared memory (past it, other sessions' snapshots look
//! them up in `pg_subtrans`).
//!
//! # The geometries' frame (said here only)
//! The map frame G is a local NED plane, not a geodetic reference system, so footprints carry
//! [`SRID`] 0 — PostGIS's "no reference system": plain Cartesian coordinates, in metres, with
//! `x` = north and `y` = east (the order of [`footprint`] and of `MapQuery::center_ne_m`), down
//! dropped. PostGIS then measures (`ST_Length`, `ST_Area`, `ST_Distance`) in metres of G and
//! never reprojects; a geodetic SRID such as 4326 would measure in degrees or on a spheroid,
//! wrong for G. Because x is north, `ST_X` of a point is its north coordinate (mind this when
//! viewing the table in a GIS, which draws x to the right).
//!
//! A footprint is the plane's horizontal trace: the convex hull of its rectangle's four
//! corners projected on (north, east) — a `LINESTRING` for a vertical wall, a `POLYGON` for a
//! tilted plane (a `POINT` if degenerate), built by [`trace_wkb`]. Its bounding box is exactly
//! [`footprint`]'s, the region test both backends share ([`super::MapBackend::region`]:
//! footprints meeting the square `center ± r`); the index's boxes are single precision rounded
//! outwards, so `&&` finds a superset and [`meets`] keeps exactly the planes the SQLite
//! backend returns.
//!
//! # An older database
//! A database whose `planes.footprint` is the built-in `box` of earlier versions is migrated in
//! place when opened, in the schema transaction (all or nothing): the footprints are computed
//! again from the stored planes and the GiST index rebuilt on the geometry.

use super::{
    apply_in, evidence_bytes, evidence_from_bytes, footprint, from_json, map_file, meets,
    plane_bytes, plane_from_bytes, settle_batch, share, tile_counts, to_json, HistoryEntry,
    MapBackend, Pass, PassPage, Region, Request, Settled, StoreError, Summary, TileRow, Txn,
};
use crate::map::store::MapFile;
use crate::map::update::{tile_of_point, Limits, MapUpdate, Tile, TileVersion, UpdateAck};
use crate::map::Plane;
use ::postgres::error::SqlState;
use ::postgres::types::ToSql;
use ::postgres::{Client, NoTls, Statement, Transaction};
use std::collections::{BTreeMap, HashMap};

/// The spatial reference of every footprint: 0, local Cartesian metres of G (module doc).
pub const SRID: i32 = 0;

/// [`SRID`] as SQL text, for the statements (`concat!` takes literals only); tests/map_db.rs
/// checks the stored geometries' SRID against [`SRID`].
macro_rules! srid_sql {
    () => {
        "0"
    };
}

/// The Debian package of PostGIS for a server of this major version (Debian's naming).
pub fn postgis_package(server_major: u32) -> String {
    format!("postgresql-{server_major}-postgis-3")
}

const TABLES: &str = concat!(
    "
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS planes (id BIGINT PRIMARY KEY, footprint geometry(Geometry, ",
    srid_sql!(),
    ") NOT NULL,
  body BYTEA NOT NULL);
CREATE TABLE IF NOT EXISTS tiles (tile_n INT NOT NULL, tile_e INT NOT NULL,
  version BIGINT NOT NULL, planes BIGINT NOT NULL, PRIMARY KEY (tile_n, tile_e));
CREATE TABLE IF NOT EXISTS history (version BIGINT PRIMARY KEY, id TEXT NOT NULL,
  entry TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS acks (id TEXT PRIMARY KEY, request TEXT NOT NULL, ack TEXT NOT NULL);
CREATE SEQUENCE IF NOT EXISTS map_version;
CREATE TABLE IF NOT EXISTS passes (seq BIGINT PRIMARY KEY, id TEXT NOT NULL UNIQUE,
  vehicle TEXT NOT NULL, map_version BIGINT NOT NULL, time_ns BIGINT NOT NULL,
  evidence BYTEA NOT NULL);
CREATE TABLE IF NOT EXISTS pass_horizon (one INT PRIMARY KEY CHECK (one = 0), seq BIGINT NOT NULL);
"
);

/// Takes the `passes` table for one writer at a time (readers go on): a pass's number is the
/// newest plus one, taken and committed under it, so numbers become visible in order — a
/// sequence's would not (a later number can commit first, and a reader that saw it would
/// never look below it again).
const LOCK_PASSES: &str = "LOCK TABLE passes IN SHARE ROW EXCLUSIVE MODE";

/// The newest pass number ever given: the newest row's, or the horizon when all were pruned.
macro_rules! last_pass_sql {
    () => {
        "greatest((SELECT coalesce(max(seq), 0) FROM passes), \
         (SELECT coalesce(max(seq), 0) FROM pass_horizon))"
    };
}

const ADD_PASS: &str = concat!(
    "INSERT INTO passes (seq, id, vehicle, map_version, time_ns, evidence) SELECT ",
    last_pass_sql!(),
    " + 1, $1::text, $2::text, $3::bigint, $4::bigint, $5::bytea \
     ON CONFLICT (id) DO NOTHING RETURNING seq"
);

const INDEXES: &str =
    "CREATE INDEX IF NOT EXISTS planes_footprint ON planes USING gist (footprint);";

/// A footprint from its WKB ([`trace_wkb`]) as SQL, in [`SRID`].
macro_rules! trace_sql {
    ($wkb:literal) => {
        concat!("ST_GeomFromWKB(", $wkb, ", ", srid_sql!(), ")")
    };
}

/// Rows of (id, footprint WKB, body) from arrays, for bulk writes.
macro_rules! unnest_planes {
    () => {
        "unnest($1::bigint[], $2::bytea[], $3::bytea[]) AS t(i, g, x)"
    };
}

/// The store's version: the newest applied update's, or the loaded map file's.
macro_rules! version_sql {
    () => {
        "greatest((SELECT coalesce(max(version), 0) FROM history), \
         (SELECT coalesce(max(value::bigint), 0) FROM meta WHERE key = 'base_version'))"
    };
}
const VERSION: &str = concat!("SELECT ", version_sql!());

/// A region's planes (the GiST index's candidates: footprints whose box overlaps the query
/// square's), its changed tiles and the store's version, as arrays in one row. `$1..$4`: the
/// square's min north, min east, max north, max east; `$5..$8`: its tiles' rows and columns.
pub const REGION: &str = concat!(
    "SELECT coalesce((SELECT array_agg(body ORDER BY id) FROM planes \
      WHERE footprint && ST_MakeEnvelope($1, $2, $3, $4, ",
    srid_sql!(),
    ")), '{}'), coalesce(t.n, '{}'), coalesce(t.e, '{}'), coalesce(t.v, '{}'), ",
    version_sql!(),
    " FROM (SELECT array_agg(tile_n ORDER BY tile_n, tile_e) AS n, \
      array_agg(tile_e ORDER BY tile_n, tile_e) AS e, \
      array_agg(version ORDER BY tile_n, tile_e) AS v FROM tiles \
      WHERE tile_n BETWEEN $5 AND $6 AND tile_e BETWEEN $7 AND $8 AND version > 0) t"
);

pub struct PgStore {
    url: String,
    client: Client,
    /// Connections opened again after the server closed one.
    pub reconnects: u64,
    /// Every statement, prepared once per connection: a statement given as text is prepared
    /// again on each call (a round trip more, and a new plan).
    statements: Statements,
}

/// Prepared statements by their text (all `&'static str`), of one connection.
#[derive(Default)]
struct Statements(HashMap<&'static str, Statement>);

impl Statements {
    /// `sql` prepared on `c` (the connection or a transaction of it), once.
    fn get(
        &mut self,
        c: &mut impl ::postgres::GenericClient,
        sql: &'static str,
    ) -> Result<Statement, StoreError> {
        if let Some(s) = self.0.get(sql) {
            return Ok(s.clone());
        }
        let s = c.prepare(sql)?;
        self.0.insert(sql, s.clone());
        Ok(s)
    }
}

/// Open a connection. Its prepared statements always use their generic plan: with PostgreSQL's
/// default choice, [`REGION`] was planned again at every call (its generic plan's estimate is a
/// little above the custom one's, so the custom plan always wins), 0.36 ms of planning for
/// 0.1 ms of execution (`EXPLAIN ANALYZE` at 1 M planes); the generic plan is the same one.
fn connect(url: &str) -> Result<Client, StoreError> {
    let mut client = Client::connect(url, NoTls)?;
    client.batch_execute("SET plan_cache_mode = force_generic_plan")?;
    Ok(client)
}

/// The schema, in one transaction under an advisory lock (replicas starting together do not
/// race): PostGIS, the tables, an older `box` footprint column migrated, the indexes.
fn create_schema(tx: &mut Transaction<'_>) -> Result<(), StoreError> {
    tx.batch_execute("SELECT pg_advisory_xact_lock(744701)")?;
    create_postgis(tx)?;
    tx.batch_execute(TABLES)?;
    if footprint_is_box(tx)? {
        migrate_box_footprints(tx)?;
    }
    tx.batch_execute(INDEXES)?;
    Ok(())
}

/// `CREATE EXTENSION IF NOT EXISTS postgis`; a server without it, or a role that may not
/// create it, is named with the remedy rather than left as the server's bare error.
fn create_postgis(tx: &mut Transaction<'_>) -> Result<(), StoreError> {
    // installed already (every open but the first): skip the scan of the server's extension
    // folder that `pg_available_extensions` is (~4 ms)
    let installed = "SELECT 1 FROM pg_extension WHERE extname = 'postgis'";
    if tx.query_opt(installed, &[])?.is_some() {
        return Ok(());
    }
    let available = tx
        .query_opt(
            "SELECT 1 FROM pg_available_extensions WHERE name = 'postgis'",
            &[],
        )?
        .is_some();
    if !available {
        let num: String = tx.query_one("SHOW server_version_num", &[])?.get(0);
        let server_major = num.parse::<u32>().map_or(0, |n| n / 10_000);
        return Err(StoreError::MissingExtension {
            extension: "postgis",
            server_major,
            package: postgis_package(server_major),
        });
    }
    match tx.batch_execute("CREATE EXTENSION IF NOT EXISTS postgis") {
        Err(e) if e.code() == Some(&SqlState::INSUFFICIENT_PRIVILEGE) => {
            let why = e
                .as_db_error()
                .map_or(e.to_string(), |d| d.message().to_string());
            Err(StoreError::Refused(format!(
                "PostgreSQL: this role may not create the extension 'postgis' ({why}): a \
                 superuser runs `CREATE EXTENSION postgis` once in this database"
            )))
        }
        r => Ok(r?),
    }
}

/// Load PostGIS's library into the connection's server process now, as part of opening it: a
/// process loads it at its first PostGIS call (20–30 ms here, `\timing` in psql), which would
/// otherwise fall on the connection's first region query or update (`bench map` opens its 100
/// senders' connections before its clock starts; their first updates then paid it).
fn load_postgis(client: &mut Client) -> Result<(), StoreError> {
    client.batch_execute("SELECT postgis_lib_version()")?;
    Ok(())
}

/// Is `planes.footprint` the built-in `box` of the schema before PostGIS?
fn footprint_is_box(tx: &mut Transaction<'_>) -> Result<bool, StoreError> {
    let row = tx.query_one(
        "SELECT EXISTS (SELECT 1 FROM pg_attribute WHERE attrelid = 'planes'::regclass \
         AND attname = 'footprint' AND NOT attisdropped AND atttypid = 'box'::regtype)",
        &[],
    )?;
    Ok(row.get(0))
}

/// Replace the `box` footprints by geometries computed again from the stored planes (a box
/// keeps only the bounding box, not the trace), 10 000 planes per statement; the caller's
/// transaction makes it all or nothing, and [`INDEXES`] then builds the GiST index anew.
fn migrate_box_footprints(tx: &mut Transaction<'_>) -> Result<(), StoreError> {
    tx.batch_execute(concat!(
        "DROP INDEX IF EXISTS planes_footprint; \
         ALTER TABLE planes DROP COLUMN footprint; \
         ALTER TABLE planes ADD COLUMN footprint geometry(Geometry, ",
        srid_sql!(),
        ");"
    ))?;
    let mut after = 0i64;
    loop {
        let rows = tx.query(
            "SELECT id, body FROM planes WHERE id > $1 ORDER BY id LIMIT 10000",
            &[&after],
        )?;
        let Some(last) = rows.last() else { break };
        after = last.get(0);
        let planes = rows
            .iter()
            .map(|r| plane_from_bytes(r.get(1)))
            .collect::<Result<Vec<_>, _>>()?;
        write_planes(
            tx,
            &planes,
            concat!(
                "UPDATE planes p SET footprint = ",
                trace_sql!("g"),
                " FROM ",
                unnest_planes!(),
                " WHERE p.id = t.i"
            ),
        )?;
    }
    tx.batch_execute("ALTER TABLE planes ALTER COLUMN footprint SET NOT NULL")?;
    Ok(())
}

impl PgStore {
    /// Connect to `url`, create PostGIS and the tables when missing and migrate an older
    /// schema ([`create_schema`]).
    pub fn open(url: &str) -> Result<PgStore, StoreError> {
        let mut client = connect(url)?;
        let mut tx = client.transaction()?;
        create_schema(&mut tx)?;
        tx.commit()?;
        load_postgis(&mut client)?;
        Ok(PgStore {
            url: url.to_string(),
            client,
            reconnects: 0,
            statements: Statements::default(),
        })
    }

    /// `op` on a live connection, once more on a new one if the server closed it meanwhile.
    fn reconnecting<R>(
        &mut self,
        mut op: impl FnMut(&mut PgStore) -> Result<R, StoreError>,
    ) -> Result<R, StoreError> {
        if self.client.is_closed() {
            self.reopen()?;
        }
        match op(self) {
            Err(e) if self.client.is_closed() || connection_lost(&e) => {
                self.reopen()?;
                op(self)
            }
            r => r,
        }
    }

    fn reopen(&mut self) -> Result<(), StoreError> {
        self.client = connect(&self.url)?;
        load_postgis(&mut self.client)?;
        self.statements = Statements::default(); // they belong to the old connection
        self.reconnects += 1;
        Ok(())
    }
}

/// One update's reads and writes, in its own transaction or in a batch's (in a savepoint).
struct PgTxn<'a, 'c> {
    tx: &'a mut Transaction<'c>,
    statements: &'a mut Statements,
}

impl PgTxn<'_, '_> {
    fn st(&mut self, sql: &'static str) -> Result<Statement, StoreError> {
        self.statements.get(&mut *self.tx, sql)
    }
}

impl Txn for PgTxn<'_, '_> {
    fn prior_ack(&mut self, id: &str) -> Result<Option<(String, UpdateAck)>, StoreError> {
        let st = self.st("SELECT request, ack FROM acks WHERE id = $1")?;
        let row = self.tx.query_opt(&st, &[&id])?;
        row.map(|r| Ok((r.get(0), from_json("ack", r.get(1))?)))
            .transpose()
    }

    fn plane(&mut self, id: u32) -> Result<Option<Plane>, StoreError> {
        let st = self.st("SELECT body FROM planes WHERE id = $1")?;
        let row = self.tx.query_opt(&st, &[&(id as i64)])?;
        row.map(|r| plane_from_bytes(r.get(0))).transpose()
    }

    fn planes(&mut self, ids: &[u32]) -> Result<BTreeMap<u32, Plane>, StoreError> {
        let st = self.st("SELECT id, body FROM planes WHERE id = ANY($1)")?;
        let ids: Vec<i64> = ids.iter().map(|&i| i as i64).collect();
        let mut out = BTreeMap::new();
        for r in self.tx.query(&st, &[&ids])? {
            out.insert(r.get::<_, i64>(0) as u32, plane_from_bytes(r.get(1))?);
        }
        Ok(out)
    }

    fn lock_tiles(&mut self, tiles: &[Tile]) -> Result<Vec<TileRow>, StoreError> {
        let insert = self.st("INSERT INTO tiles VALUES ($1, $2, 0, 0) ON CONFLICT DO NOTHING")?;
        let select = self
            .st("SELECT version, planes FROM tiles WHERE tile_n = $1 AND tile_e = $2 FOR UPDATE")?;
        let mut out = Vec::with_capacity(tiles.len());
        for t in tiles {
            self.tx.execute(&insert, &[&t[0], &t[1]])?;
            let r = self.tx.query_one(&select, &[&t[0], &t[1]])?;
            out.push(TileRow {
                version: r.get::<_, i64>(0) as u64,
                planes: r.get::<_, i64>(1) as u64,
            });
        }
        Ok(out)
    }

    fn next_version(&mut self) -> Result<u64, StoreError> {
        let st = self.st("SELECT nextval('map_version')")?;
        let r = self.tx.query_one(&st, &[])?;
        Ok(r.get::<_, i64>(0) as u64)
    }

    /// A changed plane's row is updated in place (one statement, not a delete and an insert);
    /// a new plane is inserted only when no row was updated, so a concurrent insert of the same
    /// id still fails as a unique violation (retried, then refused as `Add` of a plane that
    /// exists) rather than being overwritten, as `INSERT … ON CONFLICT DO UPDATE` would.
    fn write_plane(&mut self, id: u32, plane: Option<&Plane>) -> Result<(), StoreError> {
        let Some(p) = plane else {
            let st = self.st("DELETE FROM planes WHERE id = $1")?;
            self.tx.execute(&st, &[&(id as i64)])?;
            return Ok(());
        };
        let update = self.st(concat!(
            "UPDATE planes SET footprint = ",
            trace_sql!("$2"),
            ", body = $3 WHERE id = $1"
        ))?;
        let (id, wkb, body) = (id as i64, trace_wkb(p), plane_bytes(p));
        let args: [&(dyn ToSql + Sync); 3] = [&id, &wkb, &body];
        if self.tx.execute(&update, &args)? == 0 {
            let insert = self.st(concat!(
                "INSERT INTO planes (id, footprint, body) VALUES ($1, ",
                trace_sql!("$2"),
                ", $3)"
            ))?;
            self.tx.execute(&insert, &args)?;
        }
        Ok(())
    }

    fn write_tile(&mut self, tile: Tile, row: TileRow) -> Result<(), StoreError> {
        let st = self
            .st("UPDATE tiles SET version = $3, planes = $4 WHERE tile_n = $1 AND tile_e = $2")?;
        self.tx.execute(
            &st,
            &[
                &tile[0],
                &tile[1],
                &(row.version as i64),
                &(row.planes as i64),
            ],
        )?;
        Ok(())
    }

    fn record(&mut self, entry: &HistoryEntry) -> Result<(), StoreError> {
        let st = self.st("INSERT INTO history VALUES ($1, $2, $3)")?;
        self.tx
            .execute(&st, &[&(entry.version as i64), &entry.id, &to_json(entry)])?;
        Ok(())
    }

    fn record_ack(&mut self, id: &str, request: &str, ack: &UpdateAck) -> Result<(), StoreError> {
        let st = self.st("INSERT INTO acks VALUES ($1, $2, $3)")?;
        self.tx.execute(&st, &[&id, &request, &to_json(ack)])?;
        Ok(())
    }
}

/// A concurrent transaction won a race this one can retry (the same id or plane id inserted
/// meanwhile, a deadlock, the planes moved between reading and locking).
/// The server ended the session (shut down, terminated it) or the link broke.
fn connection_lost(e: &StoreError) -> bool {
    match e {
        StoreError::Postgres(e) => {
            e.is_closed()
                || e.code().is_some_and(|c| {
                    *c == SqlState::ADMIN_SHUTDOWN
                        || *c == SqlState::CRASH_SHUTDOWN
                        || *c == SqlState::CANNOT_CONNECT_NOW
                })
        }
        _ => false,
    }
}

/// Times an update that lost a race ([`retryable`]) is tried again before its error is the
/// answer.
const RETRIES: u32 = 5;

fn retryable(e: &StoreError) -> bool {
    match e {
        StoreError::Retry(_) => true,
        StoreError::Postgres(e) => e.code().is_some_and(|c| {
            *c == SqlState::UNIQUE_VIOLATION
                || *c == SqlState::T_R_DEADLOCK_DETECTED
                || *c == SqlState::T_R_SERIALIZATION_FAILURE
        }),
        _ => false,
    }
}

/// The store's operations, once each, on the connection as it is.
impl PgStore {
    fn summary_once(&mut self) -> Result<Summary, StoreError> {
        let v: i64 = self.client.query_one(VERSION, &[])?.get(0);
        let n: i64 = self
            .client
            .query_one("SELECT count(*) FROM planes", &[])?
            .get(0);
        let datum = self
            .client
            .query_opt("SELECT value FROM meta WHERE key = 'datum'", &[])?
            .map(|r| from_json("datum", r.get(0)))
            .transpose()?;
        Ok(Summary {
            version: v as u64,
            planes: n as u64,
            datum,
        })
    }

    fn region_once(&mut self, center: [f64; 2], radius: f64) -> Result<Region, StoreError> {
        let r = radius.max(0.0);
        let (lo, hi) = (
            tile_of_point([center[0] - r, center[1] - r]),
            tile_of_point([center[0] + r, center[1] + r]),
        );
        let stmt = self.statements.get(&mut self.client, REGION)?;
        // one statement: one snapshot of planes, tiles and version, one round trip
        let row = self.client.query_one(
            &stmt,
            &[
                &(center[0] - r),
                &(center[1] - r),
                &(center[0] + r),
                &(center[1] + r),
                &lo[0],
                &hi[0],
                &lo[1],
                &hi[1],
            ],
        )?;
        let bodies: Vec<&[u8]> = row.get(0);
        let mut planes = Vec::with_capacity(bodies.len());
        for b in bodies {
            let p = plane_from_bytes(b)?;
            if meets(&footprint(&p), center, r) {
                planes.push(p);
            }
        }
        let (n, e, v): (Vec<i32>, Vec<i32>, Vec<i64>) = (row.get(1), row.get(2), row.get(3));
        let tiles = (0..n.len().min(e.len()).min(v.len()))
            .map(|k| TileVersion {
                tile: [n[k], e[k]],
                version: v[k] as u64,
            })
            .collect();
        Ok(Region {
            version: row.get::<_, i64>(4) as u64,
            tiles,
            planes,
        })
    }

    fn plane_once(&mut self, id: u32) -> Result<Option<Plane>, StoreError> {
        let st = self
            .statements
            .get(&mut self.client, "SELECT body FROM planes WHERE id = $1")?;
        let row = self.client.query_opt(&st, &[&(id as i64)])?;
        row.map(|r| plane_from_bytes(r.get(0))).transpose()
    }

    fn apply_once(
        &mut self,
        up: &MapUpdate,
        time_ns: i64,
        limits: &Limits,
    ) -> Result<UpdateAck, StoreError> {
        let mut attempt = 0;
        loop {
            let mut tx = self.client.transaction()?;
            let mut t = PgTxn {
                tx: &mut tx,
                statements: &mut self.statements,
            };
            match apply_in(&mut t, up, time_ns, limits) {
                Ok(ack) => {
                    tx.commit()?;
                    return Ok(ack);
                }
                Err(e) if retryable(&e) && attempt < RETRIES => attempt += 1,
                Err(e) => return Err(e),
            }
        }
    }

    fn history_once(&mut self, after: u64) -> Result<Vec<HistoryEntry>, StoreError> {
        self.client
            .query(
                "SELECT entry FROM history WHERE version > $1 ORDER BY version",
                &[&(after as i64)],
            )?
            .iter()
            .map(|r| from_json("history entry", r.get(0)))
            .collect()
    }

    fn load_once(&mut self, file: &MapFile) -> Result<(), StoreError> {
        let mut tx = self.client.transaction()?;
        tx.execute(
            "LOCK TABLE planes, history, meta, tiles IN EXCLUSIVE MODE",
            &[],
        )?;
        let n: i64 = tx
            .query_one(
                "SELECT (SELECT count(*) FROM planes) + (SELECT count(*) FROM history)",
                &[],
            )?
            .get(0);
        if n > 0 {
            return Err(StoreError::Refused(
                "the store is not empty: load into a new one".into(),
            ));
        }
        for chunk in file.planes.chunks(10_000) {
            insert_planes(&mut tx, chunk)?;
        }
        let counts: Vec<_> = tile_counts(&file.planes).into_iter().collect();
        let (tn, te, tc): (Vec<i32>, Vec<i32>, Vec<i64>) = (
            counts.iter().map(|c| c.0[0]).collect(),
            counts.iter().map(|c| c.0[1]).collect(),
            counts.iter().map(|c| c.1 as i64).collect(),
        );
        tx.execute(
            "INSERT INTO tiles SELECT n, e, 0, c FROM unnest($1::int[], $2::int[], $3::bigint[]) \
             AS t(n, e, c)",
            &[&tn, &te, &tc],
        )?;
        tx.execute("DELETE FROM meta", &[])?;
        let base = file.version.to_string();
        tx.execute("INSERT INTO meta VALUES ('base_version', $1)", &[&base])?;
        if let Some(d) = &file.datum {
            tx.execute("INSERT INTO meta VALUES ('datum', $1)", &[&to_json(d)])?;
        }
        tx.execute(
            "SELECT setval('map_version', greatest($1::bigint, 1), $1::bigint > 0)",
            &[&(file.version as i64)],
        )?;
        tx.commit()?;
        Ok(())
    }

    fn add_pass_once(&mut self, pass: &Pass) -> Result<Option<u64>, StoreError> {
        let mut tx = self.client.transaction()?;
        tx.batch_execute(LOCK_PASSES)?;
        let st = self.statements.get(&mut tx, ADD_PASS)?;
        let row = tx.query_opt(
            &st,
            &[
                &pass.id,
                &pass.vehicle,
                &(pass.map_version as i64),
                &pass.time_ns,
                &evidence_bytes(&pass.evidence),
            ],
        )?;
        tx.commit()?;
        Ok(row.map(|r| r.get::<_, i64>(0) as u64))
    }

    fn passes_once(&mut self, after: u64, limit: usize) -> Result<PassPage, StoreError> {
        // one snapshot for the rows and the horizon
        let mut tx = self
            .client
            .build_transaction()
            .isolation_level(::postgres::IsolationLevel::RepeatableRead)
            .read_only(true)
            .start()?;
        let st = self.statements.get(
            &mut tx,
            "SELECT seq, id, vehicle, map_version, time_ns, evidence FROM passes \
             WHERE seq > $1 ORDER BY seq LIMIT $2",
        )?;
        let rows = tx.query(&st, &[&(after as i64), &(limit as i64)])?;
        let mut passes = Vec::with_capacity(rows.len());
        for r in rows {
            let pass = Pass {
                id: r.get(1),
                vehicle: r.get(2),
                map_version: r.get::<_, i64>(3) as u64,
                time_ns: r.get(4),
                evidence: evidence_from_bytes(r.get(5))?,
            };
            passes.push((r.get::<_, i64>(0) as u64, pass));
        }
        let h: i64 = tx
            .query_one("SELECT coalesce(max(seq), 0) FROM pass_horizon", &[])?
            .get(0);
        tx.commit()?;
        Ok(PassPage {
            horizon: h.max(0) as u64,
            passes,
        })
    }

    fn prune_passes_once(&mut self, before_ns: i64) -> Result<u64, StoreError> {
        let mut tx = self.client.transaction()?;
        tx.batch_execute(LOCK_PASSES)?;
        let row = tx.query_one(
            "SELECT (SELECT coalesce(max(seq), 0) FROM pass_horizon), \
             (SELECT max(seq) FROM passes WHERE time_ns < $1)",
            &[&before_ns],
        )?;
        let (horizon, newest): (i64, Option<i64>) = (row.get(0), row.get(1));
        let Some(h) = newest.filter(|h| *h > horizon) else {
            return Ok(horizon.max(0) as u64);
        };
        tx.execute("DELETE FROM passes WHERE seq <= $1", &[&h])?;
        tx.execute(
            "INSERT INTO pass_horizon VALUES (0, $1) ON CONFLICT (one) DO UPDATE SET seq = $1",
            &[&h],
        )?;
        tx.commit()?;
        Ok(h as u64)
    }

    fn export_once(&mut self) -> Result<MapFile, StoreError> {
        let s = self.summary()?;
        let planes = self
            .client
            .query("SELECT body FROM planes ORDER BY id", &[])?
            .iter()
            .map(|r| plane_from_bytes(r.get(0)))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(map_file(s.version, s.datum, planes))
    }
}

/// What a batch has tried so far: each update's retries after a lost race, and whether the
/// connection was opened again (once per batch, as [`PgStore::reconnecting`] does per call).
struct Tries {
    attempts: Vec<u32>,
    reconnected: bool,
}

/// One update's outcome in a batch's transaction ([`in_savepoint`]).
enum Step {
    /// Its answer, or its own failure (its savepoint rolled back: no trace of it).
    Done(Result<UpdateAck, StoreError>),
    /// It lost a race to another transaction ([`retryable`]); its savepoint was rolled back.
    Again(StoreError),
    /// The transaction is unusable (the connection lost, a rollback refused).
    Broken(StoreError),
}

/// A savepoint for the batch's first update; each next one releases the previous (kept until
/// then: one round trip per update, not two) and opens its own.
const FIRST_SAVEPOINT: &str = "SAVEPOINT an_update";
const NEXT_SAVEPOINT: &str = "RELEASE an_update; SAVEPOINT an_update";

/// One update of a batch in a savepoint of its own (`begin` opens it): an answered update keeps
/// its writes and its tiles' locks until the batch commits; a failed one is rolled back to the
/// savepoint, which also clears the aborted state PostgreSQL leaves after a failed statement,
/// so the batch's others go on.
fn in_savepoint(
    tx: &mut Transaction<'_>,
    statements: &mut Statements,
    r: &Request,
    begin: &str,
) -> Step {
    if let Err(e) = tx.batch_execute(begin) {
        return Step::Broken(e.into());
    }
    let mut t = PgTxn {
        tx: &mut *tx,
        statements,
    };
    let e = match apply_in(&mut t, &r.up, r.time_ns, &r.limits) {
        Ok(ack) => return Step::Done(Ok(ack)),
        Err(e) => e,
    };
    match tx.batch_execute("ROLLBACK TO an_update") {
        Err(_) => Step::Broken(e),
        Ok(()) if retryable(&e) => Step::Again(e),
        Ok(()) => Step::Done(Err(e)),
    }
}

/// The batch's transactions, each on a live connection (a lost one opened again once per
/// batch, the transaction then done again: nothing of it was acknowledged, and an update that
/// did commit answers again with its recorded acknowledgement).
impl PgStore {
    /// One transaction over the `open` updates of `batch` ([`PgStore::one_transaction`]): the
    /// answers it settles; when it failed as a whole (the commit, the connection), the same
    /// error for each of them — none was acknowledged.
    fn batch_step(&mut self, batch: &[Request], open: &[usize], tries: &mut Tries) -> Settled {
        if self.client.is_closed() {
            if let Err(e) = self.reopen() {
                return share(e, open);
            }
        }
        match self.one_transaction(batch, open, &mut tries.attempts) {
            Ok(settled) => settled,
            Err(e) if connection_lost(&e) && !tries.reconnected => {
                tries.reconnected = true;
                match self.reopen() {
                    Ok(()) => Vec::new(),
                    Err(e) => share(e, open),
                }
            }
            Err(e) => share(e, open),
        }
    }

    /// The `open` updates in order, each in its savepoint, then one commit; every answer is
    /// given only once that commit succeeded. An update that lost a race to another replica's
    /// transaction is tried again in place if it is the transaction's first answered one; after
    /// others it ends the transaction there (those are committed, it and the rest go into the
    /// next): its wait may be a deadlock on their locks, which trying again here would repeat.
    fn one_transaction(
        &mut self,
        batch: &[Request],
        open: &[usize],
        attempts: &mut [u32],
    ) -> Result<Settled, StoreError> {
        let mut tx = self.client.transaction()?;
        let (mut settled, mut acks) = (Vec::new(), Vec::new());
        let mut begin = FIRST_SAVEPOINT;
        for &i in open {
            loop {
                let step = in_savepoint(&mut tx, &mut self.statements, &batch[i], begin);
                begin = NEXT_SAVEPOINT;
                match step {
                    Step::Done(Ok(ack)) => acks.push((i, ack)),
                    Step::Done(Err(e)) => settled.push((i, Err(e))),
                    Step::Again(_) if !acks.is_empty() => return commit(tx, settled, acks),
                    Step::Again(_) if attempts[i] < RETRIES => {
                        attempts[i] += 1;
                        continue;
                    }
                    Step::Again(e) => settled.push((i, Err(e))),
                    Step::Broken(e) => return Err(e),
                }
                break;
            }
        }
        commit(tx, settled, acks)
    }
}

/// Commit a batch's transaction, then its answers: the failures settled before, and the
/// acknowledgements, which only a successful commit makes true.
fn commit(
    tx: Transaction<'_>,
    mut settled: Settled,
    acks: Vec<(usize, UpdateAck)>,
) -> Result<Settled, StoreError> {
    tx.commit()?;
    settled.extend(acks.into_iter().map(|(i, a)| (i, Ok(a))));
    Ok(settled)
}

/// Each operation on a live connection: a connection the server closed (a restart, a fail-over,
/// an administrator's `pg_terminate_backend`) is opened again and the operation tried once more.
/// Retrying `apply` is safe: an update that committed before the connection died answers the
/// retry with its recorded acknowledgement (its id), and one that did not is applied once.
impl MapBackend for PgStore {
    fn summary(&mut self) -> Result<Summary, StoreError> {
        self.reconnecting(|s| s.summary_once())
    }

    fn region(&mut self, center: [f64; 2], radius: f64) -> Result<Region, StoreError> {
        self.reconnecting(|s| s.region_once(center, radius))
    }

    fn plane(&mut self, id: u32) -> Result<Option<Plane>, StoreError> {
        self.reconnecting(|s| s.plane_once(id))
    }

    fn apply(
        &mut self,
        up: &MapUpdate,
        time_ns: i64,
        limits: &Limits,
    ) -> Result<UpdateAck, StoreError> {
        self.reconnecting(|s| s.apply_once(up, time_ns, limits))
    }

    /// The whole batch in one transaction ([`PgStore::batch_step`]): one commit (one WAL
    /// flush) for the map server's waiting updates instead of one each.
    fn apply_batch(&mut self, batch: &[Request]) -> Vec<Result<UpdateAck, StoreError>> {
        let mut tries = Tries {
            attempts: vec![0; batch.len()],
            reconnected: false,
        };
        settle_batch(batch.len(), |open| self.batch_step(batch, open, &mut tries))
    }

    fn history(&mut self, after: u64) -> Result<Vec<HistoryEntry>, StoreError> {
        self.reconnecting(|s| s.history_once(after))
    }

    fn load(&mut self, file: &MapFile) -> Result<(), StoreError> {
        self.reconnecting(|s| s.load_once(file))
    }

    fn export(&mut self) -> Result<MapFile, StoreError> {
        self.reconnecting(|s| s.export_once())
    }

    /// Retrying is safe: a pass that committed before the connection died is found by its id.
    fn add_pass(&mut self, pass: &Pass) -> Result<Option<u64>, StoreError> {
        self.reconnecting(|s| s.add_pass_once(pass))
    }

    fn passes(&mut self, after: u64, limit: usize) -> Result<PassPage, StoreError> {
        self.reconnecting(|s| s.passes_once(after, limit))
    }

    fn prune_passes(&mut self, before_ns: i64) -> Result<u64, StoreError> {
        self.reconnecting(|s| s.prune_passes_once(before_ns))
    }
}

/// One batch of planes in one statement (arrays unnested server-side).
fn insert_planes(tx: &mut Transaction<'_>, planes: &[Plane]) -> Result<(), StoreError> {
    write_planes(
        tx,
        planes,
        concat!(
            "INSERT INTO planes (id, footprint, body) SELECT i, ",
            trace_sql!("g"),
            ", x FROM ",
            unnest_planes!()
        ),
    )
}

/// `sql` (over [`unnest_planes`]'s rows) with the planes' ids, footprints and bodies as arrays.
fn write_planes(tx: &mut Transaction<'_>, planes: &[Plane], sql: &str) -> Result<(), StoreError> {
    let ids: Vec<i64> = planes.iter().map(|p| p.id as i64).collect();
    let traces: Vec<Vec<u8>> = planes.iter().map(trace_wkb).collect();
    let bodies: Vec<Vec<u8>> = planes.iter().map(plane_bytes).collect();
    tx.execute(sql, &[&ids, &traces, &bodies])?;
    Ok(())
}

/// A plane's footprint as WKB (little-endian, 2-D; x north, y east): its rectangle projected on
/// the horizontal, the parallelogram `o, o + u, o + u + v, o + v` — convex, so the four points'
/// hull — as a `POLYGON`; when it has no area (a vertical wall), the `LINESTRING` between the
/// two projected corners farthest apart (a `POINT` if they coincide). Its vertices are projected
/// corners, so its bounding box is exactly [`footprint`]'s. Built here rather than by PostGIS
/// (`ST_ConvexHull` through GEOS cost 5.5 µs a plane, +5 s on loading 1 M planes).
pub fn trace_wkb(p: &Plane) -> Vec<u8> {
    let (o, u, v) = (p.extent.origin.xy(), p.extent.u.xy(), p.extent.v.xy());
    let k = [o, o + u, o + u + v, o + v];
    let mut out = vec![1u8]; // little-endian
    let put = |out: &mut Vec<u8>, pts: &[nalgebra::Vector2<f64>]| {
        for q in pts {
            out.extend(q.x.to_le_bytes());
            out.extend(q.y.to_le_bytes());
        }
    };
    if u.perp(&v) != 0.0 {
        out.extend(3u32.to_le_bytes()); // POLYGON, one ring of 5 points (closed)
        out.extend(1u32.to_le_bytes());
        out.extend(5u32.to_le_bytes());
        put(&mut out, &[k[0], k[1], k[2], k[3], k[0]]);
        return out;
    }
    let pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];
    let far = pairs
        .into_iter()
        .max_by(|a, b| {
            (k[a.0] - k[a.1])
                .norm_squared()
                .total_cmp(&(k[b.0] - k[b.1]).norm_squared())
        })
        .unwrap_or((0, 0));
    if k[far.0] == k[far.1] {
        out.extend(1u32.to_le_bytes()); // POINT
        put(&mut out, &[k[0]]);
    } else {
        out.extend(2u32.to_le_bytes()); // LINESTRING of 2 points
        out.extend(2u32.to_le_bytes());
        put(&mut out, &[k[far.0], k[far.1]]);
    }
    out
}
