#!/usr/bin/env bash
# A sweep posted to `chaoslab serve` on its defaults (SQLite, one slot per
# core, each slot's pool as many threads as there are slots, so one sweep
# may use every core; its threads at nice 0 as `chaoslab run`'s are, the
# job cut into shards by the work model as any posted sweep is) beside
# `chaoslab run` of the same spec (one process, every core), wall time of
# each, for one or more release binaries taking turns (a before/after
# pair: CHAOSLAB_BINS="/tmp/chaoslab-main target/release/chaoslab"), and
# whether every run gave the same result bytes.
#
# The spec is the Figure 7-sized sweep of worker/benches/common/fig7.rs
# (407 five-bar points, Dormand-Prince 1e-9 with projection, 0.5 s
# transient, 1 s sampled at 2000 points) unless SPEC names a file
# (examples/fig7-five-bar-sweep.json is the full one, 110 revolutions a
# point). ROUNDS (2) turns of every binary; the serve time is from the
# POST to the job's `succeeded`, polled every 20 ms.
#
#   scripts/bench-serve-sweep.sh
#   CHAOSLAB_BINS="/tmp/chaoslab-main target/release/chaoslab" scripts/bench-serve-sweep.sh
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
rounds=${ROUNDS:-2}
bins=${CHAOSLAB_BINS:-}
if [ -z "$bins" ]; then
    (cd "$root" && cargo build --release --quiet -p chaoslab-server)
    bins=$root/target/release/chaoslab
fi

work=$(mktemp -d)
server=
cleanup() {
    if [ -n "$server" ]; then kill "$server" 2>/dev/null || true; wait "$server" 2>/dev/null || true; fi
    rm -rf "$work"
}
trap cleanup EXIT

if [ -n "${SPEC:-}" ]; then
    cp "$SPEC" "$work/spec.json"
else
    cat >"$work/spec.json" <<'EOF'
{"kind": "sweep",
 "base": {"model": {"type": "five_bar", "total_length": 0.48},
          "integrator": {"method": "dopri5", "rtol": 1e-9, "atol": 1e-9},
          "time": {"transient": 0.5, "duration": 1.0},
          "sampling": {"count": 2000},
          "portrait": {"x": "x4_dm", "y": "x4_dot"}},
 "axes": [{"param": "omega_rpm", "from": 40, "to": 400, "count": 37},
          {"param": "l3", "from": 0.01, "to": 0.16, "count": 11}]}
EOF
fi

now() { date +%s.%N; }
elapsed() { python3 -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.2f}')" "$1" "$2"; }
load() { uptime | sed 's/.*load average: //'; }
# The result's SHA-256 (its first 16 hex digits), without the newline
# `chaoslab run` ends its output with.
digest() { python3 -c "import hashlib, sys; print(hashlib.sha256(open(sys.argv[1], 'rb').read().rstrip(b'\\n')).hexdigest()[:16])" "$1"; }

serve_once() { # bin -> prints "seconds sha256 shards"
    local bin=$1 address id status t0 t1 i
    rm -f "$work"/serve.db* "$work/serve.out"
    : >"$work/serve.out"
    CHAOSLAB_LOG=warn "$bin" serve --bind 127.0.0.1:0 --database "$work/serve.db" \
        --worker-nice 0 --insecure-no-auth >"$work/serve.out" 2>"$work/serve.log" &
    server=$!
    for _ in $(seq 1 300); do [ -s "$work/serve.out" ] && break; sleep 0.1; done
    address=$(head -n 1 "$work/serve.out" | sed -n 's/^listening on //p')
    [ -n "$address" ] || { cat "$work/serve.log" >&2; exit 1; }
    t0=$(now)
    id=$(curl -sf -X POST -H 'content-type: application/json' --data-binary @"$work/spec.json" \
        "$address/v1/jobs" | sed -n 's/^{"id":"\([^"]*\)".*/\1/p')
    [ -n "$id" ] || { echo "the POST failed" >&2; exit 1; }
    for i in $(seq 1 60000); do
        status=$(curl -sf "$address/v1/jobs/$id" | sed -n 's/.*"status":"\([a-z]*\)".*/\1/p')
        case "$status" in
        succeeded) break ;;
        failed | cancelled) echo "job $id $status" >&2; exit 1 ;;
        esac
        sleep 0.02
    done
    t1=$(now)
    curl -sf "$address/v1/jobs/$id/result" -o "$work/serve.json"
    kill "$server"
    wait "$server" 2>/dev/null || true
    server=
    echo "$(elapsed "$t0" "$t1") $(digest "$work/serve.json")"
}

run_once() { # bin -> prints "seconds sha256"
    local bin=$1 t0 t1
    t0=$(now)
    "$bin" run "$work/spec.json" -o "$work/run.json" 2>/dev/null
    t1=$(now)
    echo "$(elapsed "$t0" "$t1") $(digest "$work/run.json")"
}

echo "== $(nproc) cores; load $(load)"
digests=()
for round in $(seq 1 "$rounds"); do
    for bin in $bins; do
        read -r s d <<<"$(serve_once "$bin")"
        digests+=("$d")
        echo "== round $round, $bin: serve: $s s (sha256 $d...); load $(load)"
        read -r s d <<<"$(run_once "$bin")"
        digests+=("$d")
        echo "== round $round, $bin: run: $s s (sha256 $d...); load $(load)"
    done
done
if [ "$(printf '%s\n' "${digests[@]}" | sort -u | wc -l)" -eq 1 ]; then
    echo "== every run gave the same bytes"
else
    echo "== the runs gave DIFFERENT bytes: ${digests[*]}"
    exit 1
fi
