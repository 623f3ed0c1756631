#!/usr/bin/env bash
# Load benchmark of `chaoslab serve` on loopback: GET /v1/jobs/{id} per
# second (queue idle), then job submissions per second (the dispatcher
# running the submitted jobs meanwhile, on the same cores), each closed-loop
# (as fast as CONNECTIONS clients go) and at a fixed target rate, with
# latency percentiles. Every run is bounded in time (DURATION seconds) and
# targets only 127.0.0.1.
#
# The load generator is oha (crates.io; installed into target/oha when
# missing, which takes a few minutes), or wrk (Debian) with LOADGEN=wrk.
#
#   scripts/bench-server.sh
#   DURATION=20 CONNECTIONS=64 READ_RATE=15000 SUBMIT_RATE=2000 scripts/bench-server.sh
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
duration=${DURATION:-10}
connections=${CONNECTIONS:-32}
read_rate=${READ_RATE:-15000}
submit_rate=${SUBMIT_RATE:-2000}
workers=${WORKERS:-2}
loadgen=${LOADGEN:-oha}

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
CHAOSLAB_LOG=${CHAOSLAB_LOG:-info} "$bin" serve --bind 127.0.0.1:0 --database "$work/chaoslab.db" \
    --workers "$workers" >"$work/stdout" 2>"$work/server.log" &
server=$!
cleanup() {
    kill "$server" 2>/dev/null || true
    wait "$server" 2>/dev/null || true
    rm -rf "$work"
}
trap cleanup EXIT
for _ in $(seq 1 300); do [ -s "$work/stdout" ] && break; sleep 0.1; done
address=$(head -n 1 "$work/stdout" | sed -n 's/^listening on //p')
[ -n "$address" ] || { cat "$work/server.log" >&2; exit 1; }

spec='{"kind":"simulate","model":{"type":"logistic","r":3.7},"time":{"transient":10,"duration":50}}'
id=$(curl -sf -X POST -H 'content-type: application/json' -d "$spec" "$address/v1/jobs" | sed -n 's/^{"id":"\([^"]*\)".*/\1/p')
for _ in $(seq 1 100); do
    curl -sf "$address/v1/jobs/$id" | grep -q '"status":"succeeded"' && break
    sleep 0.05
done

summary() { grep -E 'Success rate|Requests/sec|50.00%|99.00%|99.90%|^ *\[[0-9]{3}\] [0-9]+ responses' || true; }
get() { # rate (0: closed loop)
    local q=()
    [ "$1" -gt 0 ] && q=(-q "$1")
    if [ "$loadgen" = oha ]; then
        "$oha" --no-tui -z "${duration}s" -c "$connections" "${q[@]}" "$address/v1/jobs/$id" | summary
    else
        wrk -t2 -c"$connections" -d"${duration}s" --latency "$address/v1/jobs/$id"
    fi
}
post() {
    local q=()
    [ "$1" -gt 0 ] && q=(-q "$1")
    if [ "$loadgen" = oha ]; then
        "$oha" --no-tui -z "${duration}s" -c "$connections" "${q[@]}" -m POST -T application/json -d "$spec" "$address/v1/jobs" | summary
    else
        printf 'wrk.method = "POST"\nwrk.body = %s\nwrk.headers["Content-Type"] = "application/json"\n' "'$spec'" >"$work/post.lua"
        wrk -t2 -c"$connections" -d"${duration}s" --latency -s "$work/post.lua" "$address/v1/jobs"
    fi
}

echo "== machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(uname -sr)"
echo "== server: $bin serve --workers $workers (release), CHAOSLAB_LOG=${CHAOSLAB_LOG:-info}; load: $loadgen, $connections connections, ${duration}s"
echo "== GET /v1/jobs/{id}, closed loop"
get 0
if [ "$loadgen" = oha ]; then
    echo "== GET /v1/jobs/{id} at $read_rate/s"
    get "$read_rate"
fi
echo "== POST /v1/jobs, closed loop (the dispatcher runs the jobs meanwhile)"
post 0
if [ "$loadgen" = oha ]; then
    echo "== POST /v1/jobs at $submit_rate/s"
    post "$submit_rate"
fi
counts=$(curl -sf "$address/healthz" >/dev/null && sqlite3 "$work/chaoslab.db" "SELECT status || ' ' || count(*) FROM jobs GROUP BY status" 2>/dev/null | tr '\n' ',' || true)
echo "== jobs by status after the run: ${counts%,}"
echo "== error lines in the server log: $(grep -c ' ERROR ' "$work/server.log" || true)"
