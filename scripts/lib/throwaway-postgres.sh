# Sourced by the benchmark scripts: start_postgres starts a throwaway
# PostgreSQL cluster under "$work/pg" (the caller's temporary folder) on a
# free loopback port, unless pg_base already names a server
# (BENCH_POSTGRES). It sets pg_base (a URL without a database), pg_own
# (the command that stops the cluster, for the caller's cleanup) and
# psql_bin. As root the cluster runs as the postgres user, which initdb
# requires. $1: max_connections (default 200); PG_OPTIONS: more server
# settings, e.g. "-c synchronous_commit=off".
pg_base=${BENCH_POSTGRES:-}
pg_own=
psql_bin=$(command -v psql || ls -d /usr/lib/postgresql/*/bin/psql 2>/dev/null | tail -n 1 || true)

start_postgres() {
    [ -n "$pg_base" ] && return 0
    local bin port connections=${1:-200} run=()
    bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)
    [ -x "$bin/initdb" ] || { echo "no PostgreSQL binaries: install postgresql or set BENCH_POSTGRES" >&2; exit 1; }
    [ "$(id -u)" -eq 0 ] && run=(runuser -u postgres --)
    mkdir "$work/pg"
    [ "$(id -u)" -eq 0 ] && chown postgres: "$work/pg"
    "${run[@]}" "$bin/initdb" -D "$work/pg/data" -U postgres --auth=trust -E UTF8 --locale=C >/dev/null
    port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    "${run[@]}" "$bin/pg_ctl" -D "$work/pg/data" -l "$work/pg/log" -w \
        -o "-p $port -k $work/pg -c listen_addresses=127.0.0.1 -c max_connections=$connections ${PG_OPTIONS:-}" start >/dev/null
    pg_own="${run[*]} $bin/pg_ctl -D $work/pg/data -m fast -w stop"
    pg_base="postgres://postgres@127.0.0.1:$port"
    psql_bin=$bin/psql
}
