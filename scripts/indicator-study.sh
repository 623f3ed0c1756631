#!/usr/bin/env bash
# The README's study of L beside the chaos indicators: runs the three
# sweeps examples/indicators-duffing-fig3b.json, -duffing-poincare.json
# and -five-bar-fig7.json with `chaoslab run`, draws the
# figure through a live server's own plot endpoint (the PNG committed as
# docs/indicators-duffing.png), and prints the table of measured figures.
#
#   scripts/indicator-study.sh            # results and figure in $OUT (default target/indicator-study)
#   CHAOSLAB_BIN=target/debug/chaoslab scripts/indicator-study.sh
#
# Without CHAOSLAB_BIN it builds the release binary. The five-bar sweep is
# the long one (about 3 minutes on 2 cores with the test-profile binary).
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
out=${OUT:-$root/target/indicator-study}
mkdir -p "$out"
bin=${CHAOSLAB_BIN:-}
if [ -z "$bin" ]; then
    (cd "$root" && cargo build --release --quiet -p chaoslab-server)
    bin=$root/target/release/chaoslab
fi

for name in indicators-duffing-fig3b indicators-duffing-poincare indicators-five-bar-fig7; do
    started=$(date +%s.%N)
    "$bin" run "$root/examples/$name.json" >"$out/$name.json"
    echo "$name: $(echo "$(date +%s.%N) - $started" | bc) s, load $(cut -d' ' -f1-3 /proc/loadavg)" >&2
done

# The figure, from the server exactly as a client would get it.
work=$(mktemp -d)
CHAOSLAB_LOG=warn "$bin" serve --bind 127.0.0.1:0 --database "$work/db" --slots 1 \
    >"$work/stdout" 2>"$work/stderr" &
server=$!
cleanup() {
    kill "$server" 2>/dev/null || true
    wait "$server" 2>/dev/null || true
    rm -rf "$work"
}
trap cleanup EXIT
for _ in $(seq 1 100); do
    [ -s "$work/stdout" ] && break
    sleep 0.1
done
address=$(head -n 1 "$work/stdout" | sed -n 's/^listening on //p')
id=$(curl -sf -H 'content-type: application/json' \
    --data @"$root/examples/indicators-duffing-poincare.json" "$address/v1/jobs" |
    python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])')
for _ in $(seq 1 600); do
    status=$(curl -sf "$address/v1/jobs/$id" | python3 -c 'import json, sys; print(json.load(sys.stdin)["status"])')
    [ "$status" = succeeded ] && break
    sleep 1
done
curl -sf -o "$out/indicators-duffing.png" \
    "$address/v1/jobs/$id/plot?kind=indicators&format=png&width=1200&height=1100"
echo "figure: $out/indicators-duffing.png" >&2

python3 "$root/scripts/indicator_study.py" "$out"
