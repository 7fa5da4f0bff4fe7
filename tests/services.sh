# Servers the tests need, sourced by tests/run (which defines apt_install and SUDO): a throwaway
# PostgreSQL with PostGIS for the map store's PostgreSQL backend (tests/map_db.rs runs the same
# suite on SQLite and PostgreSQL). Debian's `postgresql` is installed when missing, then the
# PostGIS package of the server's major version (`postgresql-15-postgis-3` for PostgreSQL 15;
# the store runs `CREATE EXTENSION postgis` in each database it opens). The cluster lives in a
# temporary folder, listens on a unix socket only, and is stopped and removed on exit.
# Exports LIDAR_INS_PG (a libpq connection string without dbname: each test creates its own
# database) and LIDAR_INS_REQUIRE_PG=1, so tests needing PostgreSQL fail rather than skip.

pg_bin() { ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1; }

start_postgres() {
  [ -n "$(pg_bin)" ] || apt_install postgresql
  local bin dir major
  bin=$(pg_bin)
  major=$(basename "$(dirname "$bin")")
  apt_install "postgresql-$major-postgis-3" # a no-op when installed
  dir=$(mktemp -d /tmp/lidar-ins-pg.XXXXXX)
  local as=()
  if [ "$(id -u)" -eq 0 ]; then # initdb refuses to run as root
    chown postgres "$dir"
    as=(runuser -u postgres --)
  fi
  "${as[@]}" "$bin/initdb" -D "$dir/data" -U lidar_ins -A trust >"$dir/initdb.log"
  "${as[@]}" "$bin/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w \
    -o "-k $dir -c listen_addresses='' -c max_connections=200" start >/dev/null
  export LIDAR_INS_PG="host=$dir user=lidar_ins"
  export LIDAR_INS_REQUIRE_PG=1
  LIDAR_INS_PG_STOP="${as[*]} $bin/pg_ctl -D $dir/data -m immediate stop; rm -rf $dir"
  trap 'eval "$LIDAR_INS_PG_STOP" >/dev/null 2>&1' EXIT
  echo "PostgreSQL for the tests: $LIDAR_INS_PG (PostGIS: postgresql-$major-postgis-3)"
}

start_postgres
