#!/usr/bin/env bash
# Load benchmark of `chaoslab serve` on loopback, in three groups, each on a
# fresh server and database:
#
#   A. GET /v1/jobs/{id} per second with the queue idle, closed loop (as fast
#      as CONNECTIONS clients go) and at READ_RATE;
#   B. while a long sweep computes on every core: GET at SUBMIT_RATE (the
#      floor this machine sets for any request while its cores compute) and
#      POST /v1/jobs at SUBMIT_RATE (the other worker slot runs the submitted
#      jobs meanwhile);
#   C. POST /v1/jobs closed loop, then at SUBMIT_RATE with a queue so deep
#      that both worker slots run tiny jobs back to back.
#
# Each phase reports latency percentiles and the CPU time the hypervisor
# stole from this machine meanwhile (/proc/stat). Every run is bounded in
# time (DURATION seconds) and targets only 127.0.0.1.
#
# The load generator is oha (crates.io; installed into target/oha when
# missing, which takes a few minutes), or wrk (Debian) with LOADGEN=wrk
# (closed loop only: groups A and C).
#
# BACKENDS says which databases, one after the other in this run (default
# both, so their figures come from the same machine state): sqlite, a
# fresh file per group; postgres, a fresh database per group on a
# throwaway PostgreSQL cluster the script starts on a free loopback port
# from the installed binaries (as the postgres user when run as root; its
# settings are PostgreSQL's defaults, fsync and synchronous commits on), or
# on BENCH_POSTGRES (a server URL whose user may create databases).
#
#   scripts/bench-server.sh
#   BACKENDS=postgres DURATION=20 CONNECTIONS=64 scripts/bench-server.sh
#   SERVER_ARGS=--worker-idle scripts/bench-server.sh    # extra flags for the server
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
duration=${DURATION:-10}
connections=${CONNECTIONS:-32}
read_rate=${READ_RATE:-15000}
submit_rate=${SUBMIT_RATE:-2000}
workers=${WORKERS:-2}
loadgen=${LOADGEN:-oha}
backends=${BACKENDS:-sqlite postgres}

bin=${CHAOSLAB_BIN:-}
if [ -z "$bin" ]; then
    (cd "$root" && cargo build --release --quiet -p chaoslab-server)
    bin=$root/target/release/chaoslab
fi
case "$loadgen" in
oha)
    oha=$(command -v oha || echo "$root/target/oha/bin/oha")
    [ -x "$oha" ] || cargo install --locked --quiet --root "$root/target/oha" oha
    ;;
wrk)
    command -v wrk >/dev/null || { apt-get update -qq && apt-get install -y -qq wrk; }
    ;;
*) echo "LOADGEN must be oha or wrk" >&2; exit 2 ;;
esac

work=$(mktemp -d)
chmod 755 "$work"
server=
# start_postgres, pg_base, pg_own, psql_bin
. "$root/scripts/lib/throwaway-postgres.sh"
backend=sqlite
database=
stop_server() {
    if [ -n "$server" ]; then
        kill "$server" 2>/dev/null || true
        wait "$server" 2>/dev/null || true
        errors=$((errors + $(grep -c ' ERROR ' "$work/server.log" || true)))
        server=
    fi
}
errors=0
cleanup() {
    stop_server
    if [ -n "$pg_own" ]; then $pg_own >/dev/null 2>&1 || true; fi
    rm -rf "$work"
}
trap cleanup EXIT
start_server() {
    stop_server
    rm -f "$work"/chaoslab.db* "$work/stdout" "$work/server.log"
    : >"$work/stdout"
    if [ "$backend" = postgres ]; then
        local name=bench_$RANDOM$RANDOM
        "$psql_bin" -q "$pg_base/postgres" -c "CREATE DATABASE $name" >/dev/null
        database=$pg_base/$name
    else
        database=$work/chaoslab.db
    fi
    CHAOSLAB_LOG=${CHAOSLAB_LOG:-info} "$bin" serve --bind 127.0.0.1:0 --database "$database" \
        --slots "$workers" ${SERVER_ARGS:-} >"$work/stdout" 2>"$work/server.log" &
    server=$!
    for _ in $(seq 1 300); do [ -s "$work/stdout" ] && break; sleep 0.1; done
    address=$(head -n 1 "$work/stdout" | sed -n 's/^listening on //p')
    [ -n "$address" ] || { cat "$work/server.log" >&2; exit 1; }
}
submit() { # spec -> job id
    curl -sf -X POST -H 'content-type: application/json' -d "$1" "$address/v1/jobs" | sed -n 's/^{"id":"\([^"]*\)".*/\1/p'
}
wait_until() { # id jq-free pattern, up to 60 s
    for _ in $(seq 1 600); do
        grep -q "$2" <<<"$(curl -sf "$address/v1/jobs/$1" || true)" && return 0
        sleep 0.1
    done
    echo "job $1 never matched $2" >&2
    exit 1
}

spec='{"kind":"simulate","model":{"type":"logistic","r":3.7},"time":{"transient":10,"duration":50}}'
# About a minute of CPU on each of 2 cores (60 Duffing points of 2 s each),
# longer than group B on this machine; a faster or wider one finishes
# sooner, and group B's figures then say less.
sweep='{"kind":"sweep","base":{"model":{"type":"duffing"},"integrator":{"method":"rk4","step":0.0628},"time":{"transient":0,"duration":2.4e6},"sampling":{"count":2000}},"axes":[{"param":"F","from":0.3,"to":0.6,"count":60}]}'

# Jobs completed per second while the queue stayed deep (group C), from the
# server's own log: the rate of claim + run + complete of tiny jobs, and
# its inverse, the time one job costs the dispatcher.
claim_complete() {
    python3 - "$work/server.log" <<'PY'
import re, sys
from datetime import datetime
times = []
for line in open(sys.argv[1], errors="replace"):
    if "job succeeded" in line and "held=true" in line:
        stamp = line.split()[0].rstrip("Z")[:26]
        times.append(datetime.fromisoformat(stamp))
if len(times) < 100:
    print("too few jobs")
else:
    times.sort()
    # The busiest stretch: the middle 80 % of completions.
    lo, hi = times[len(times) // 10], times[len(times) * 9 // 10]
    n = len(times) * 8 // 10
    span = (hi - lo).total_seconds()
    print(f"{n / span:.0f} jobs/s, {1000 * span / n:.2f} ms per job")
PY
}
steal_ms() { awk '/^cpu /{print $9 * 10}' /proc/stat; }
summary() { grep -E 'Success rate|Requests/sec|50.00%|99.00%|99.90%|^ *\[[0-9]{3}\] [0-9]+ responses' || true; }
load() { # rate (0: closed loop), then oha's request arguments
    local rate=$1 q=() before
    shift
    [ "$rate" -gt 0 ] && q=(-q "$rate")
    before=$(steal_ms)
    if [ "$loadgen" = oha ]; then
        "$oha" --no-tui -z "${duration}s" -c "$connections" "${q[@]}" "$@" | summary
    else
        local url=${*: -1}
        if [ "$#" -gt 1 ]; then
            printf 'wrk.method = "POST"\nwrk.body = %s\nwrk.headers["Content-Type"] = "application/json"\n' "'$spec'" >"$work/post.lua"
            wrk -t2 -c"$connections" -d"${duration}s" --latency -s "$work/post.lua" "$url"
        else
            wrk -t2 -c"$connections" -d"${duration}s" --latency "$url"
        fi
    fi
    echo "  steal: $(($(steal_ms) - before)) ms of CPU taken by the hypervisor"
}
get() { load "$1" "$address/v1/jobs/$2"; }
post() { load "$1" -m POST -T application/json -d "$spec" "$address/v1/jobs"; }

echo "== machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(uname -sr)"
echo "== load average before: $(cut -d' ' -f1-3 /proc/loadavg)"
for backend in $backends; do
[ "$backend" = postgres ] && start_postgres
echo "==== backend: $backend"
echo "== server: $bin serve --slots $workers ${SERVER_ARGS:+$SERVER_ARGS }(release), CHAOSLAB_LOG=${CHAOSLAB_LOG:-info}; load: $loadgen, $connections connections, ${duration}s per phase"

start_server
id=$(submit "$spec")
wait_until "$id" '"status":"succeeded"'
echo "== A. GET /v1/jobs/{id}, closed loop, queue idle"
get 0 "$id"
if [ "$loadgen" = oha ]; then
    echo "== A. GET /v1/jobs/{id} at $read_rate/s, queue idle"
    get "$read_rate" "$id"

    start_server
    id=$(submit "$spec")
    wait_until "$id" '"status":"succeeded"'
    long=$(submit "$sweep")
    wait_until "$long" '"progress":{"done":[1-9]'
    echo "== B. GET /v1/jobs/{id} at $submit_rate/s while a sweep computes on every core"
    get "$submit_rate" "$id"
    echo "== B. POST /v1/jobs at $submit_rate/s while a sweep computes on every core"
    post "$submit_rate"
    # Still running unless the machine is much faster than this one.
    curl -s -X POST -H 'content-type: application/json' "$address/v1/jobs/$long/cancel" >/dev/null || true
fi

start_server
echo "== C. POST /v1/jobs, closed loop (the dispatcher runs the jobs meanwhile)"
post 0
if [ "$loadgen" = oha ]; then
    echo "== C. POST /v1/jobs at $submit_rate/s, queue deep (both slots run tiny jobs back to back)"
    post "$submit_rate"
fi
count_sql="SELECT status || ' ' || count(*) FROM jobs GROUP BY status"
if [ "$backend" = postgres ]; then
    counts=$("$psql_bin" -Atq "$database" -c "$count_sql" 2>/dev/null | tr '\n' ',' || true)
else
    counts=$(sqlite3 "$work/chaoslab.db" "$count_sql" 2>/dev/null | tr '\n' ',' || true)
fi
echo "== C. jobs by status after the run: ${counts%,}"
echo "== C. claim+complete per job: $(claim_complete) (tiny jobs, both slots, from the log of this group)"
stop_server
echo "== error lines in the server logs so far: $errors"
echo "== load average after $backend: $(cut -d' ' -f1-3 /proc/loadavg)"
done
