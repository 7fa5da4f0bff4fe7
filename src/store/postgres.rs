//! The fleet's map store on PostgreSQL: several map-server replicas share one database. Plane
//! footprints are PostgreSQL's built-in `box` under a GiST index (the map's frame G is a local
//! NED plane, so a box overlap is the whole region test: PostGIS would add geodesy the frame
//! does not need). Updates lock their tiles' rows (`SELECT … FOR UPDATE`, sorted) so updates
//! of different tiles run concurrently; versions come from a sequence (increasing, with gaps
//! where a transaction rolled back).

use super::{
    apply_in, footprint, from_json, map_file, meets, plane_bytes, plane_from_bytes, tile_counts,
    to_json, HistoryEntry, MapBackend, Region, StoreError, Summary, TileRow, Txn,
};
use crate::map::store::MapFile;
use crate::map::update::{tile_of_point, Limits, MapUpdate, Tile, TileVersion, UpdateAck};
use crate::map::Plane;
use ::postgres::error::SqlState;
use ::postgres::{Client, NoTls, Statement, Transaction};
use std::collections::{BTreeMap, HashMap};

const SCHEMA: &str = "
SELECT pg_advisory_xact_lock(744701);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS planes (id BIGINT PRIMARY KEY, footprint BOX NOT NULL,
  body BYTEA NOT NULL);
CREATE INDEX IF NOT EXISTS planes_footprint ON planes USING gist (footprint);
CREATE TABLE IF NOT EXISTS tiles (tile_n INT NOT NULL, tile_e INT NOT NULL,
  version BIGINT NOT NULL, planes BIGINT NOT NULL, PRIMARY KEY (tile_n, tile_e));
CREATE TABLE IF NOT EXISTS history (version BIGINT PRIMARY KEY, id TEXT NOT NULL,
  entry TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS acks (id TEXT PRIMARY KEY, request TEXT NOT NULL, ack TEXT NOT NULL);
CREATE SEQUENCE IF NOT EXISTS map_version;
";

/// The store's version: the newest applied update's, or the loaded map file's.
macro_rules! version_sql {
    () => {
        "greatest((SELECT coalesce(max(version), 0) FROM history), \
         (SELECT coalesce(max(value::bigint), 0) FROM meta WHERE key = 'base_version'))"
    };
}
const VERSION: &str = concat!("SELECT ", version_sql!());

/// A region's planes (by the GiST index on footprints), its changed tiles and the store's
/// version, as arrays in one row.
const REGION: &str = concat!(
    "SELECT coalesce((SELECT array_agg(body ORDER BY id) FROM planes \
      WHERE footprint && box(point($1, $2), point($3, $4))), '{}'), \
    coalesce(t.n, '{}'), coalesce(t.e, '{}'), coalesce(t.v, '{}'), ",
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

impl PgStore {
    /// Connect to `url` and create the tables when missing (under an advisory lock: replicas
    /// starting together do not race).
    pub fn open(url: &str) -> Result<PgStore, StoreError> {
        let mut client = connect(url)?;
        let mut tx = client.transaction()?;
        tx.batch_execute(SCHEMA)?;
        tx.commit()?;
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
        self.statements = Statements::default(); // they belong to the old connection
        self.reconnects += 1;
        Ok(())
    }
}

struct PgTxn<'a> {
    tx: Transaction<'a>,
    statements: &'a mut Statements,
}

impl PgTxn<'_> {
    fn st(&mut self, sql: &'static str) -> Result<Statement, StoreError> {
        self.statements.get(&mut self.tx, sql)
    }
}

impl Txn for PgTxn<'_> {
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
        let update = self.st(
            "UPDATE planes SET footprint = box(point($2, $3), point($4, $5)), body = $6 \
             WHERE id = $1",
        )?;
        let f = footprint(p);
        let (id, body) = (id as i64, plane_bytes(p));
        let args: [&(dyn ::postgres::types::ToSql + Sync); 6] =
            [&id, &f[0], &f[2], &f[1], &f[3], &body];
        if self.tx.execute(&update, &args)? == 0 {
            let insert =
                self.st("INSERT INTO planes VALUES ($1, box(point($2, $3), point($4, $5)), $6)")?;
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
            let mut t = PgTxn {
                tx: self.client.transaction()?,
                statements: &mut self.statements,
            };
            match apply_in(&mut t, up, time_ns, limits) {
                Ok(ack) => {
                    t.tx.commit()?;
                    return Ok(ack);
                }
                Err(e) if retryable(&e) && attempt < 5 => attempt += 1,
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

    fn history(&mut self, after: u64) -> Result<Vec<HistoryEntry>, StoreError> {
        self.reconnecting(|s| s.history_once(after))
    }

    fn load(&mut self, file: &MapFile) -> Result<(), StoreError> {
        self.reconnecting(|s| s.load_once(file))
    }

    fn export(&mut self) -> Result<MapFile, StoreError> {
        self.reconnecting(|s| s.export_once())
    }
}

/// One batch of planes in one statement (arrays unnested server-side).
fn insert_planes(tx: &mut Transaction<'_>, planes: &[Plane]) -> Result<(), StoreError> {
    let f: Vec<[f64; 4]> = planes.iter().map(footprint).collect();
    let col = |k: usize| f.iter().map(|x| x[k]).collect::<Vec<f64>>();
    let ids: Vec<i64> = planes.iter().map(|p| p.id as i64).collect();
    let bodies: Vec<Vec<u8>> = planes.iter().map(plane_bytes).collect();
    tx.execute(
        "INSERT INTO planes SELECT i, box(point(a, c), point(b, d)), x FROM \
         unnest($1::bigint[], $2::float8[], $3::float8[], $4::float8[], $5::float8[], \
         $6::bytea[]) AS t(i, a, b, c, d, x)",
        &[&ids, &col(0), &col(1), &col(2), &col(3), &bodies],
    )?;
    Ok(())
}
