#!/usr/bin/env bash
# Schemathesis against a live `chaoslab serve`: no server error, and every
# response conforms to openapi/openapi.json (schema, status code, content
# type, headers).
#
# Creates a venv under target/ (reused between runs), builds the release
# binary unless CHAOSLAB_BIN names one, starts the server on a free
# loopback port with a temporary database and a bearer token, runs a
# bounded number of examples, and stops the server. Small worker limits keep
# generated jobs cheap: any spec Schemathesis makes up is either refused
# (422) or runs in milliseconds.
#
#   scripts/schemathesis.sh            # defaults: 100 examples per operation
#   SCHEMATHESIS_MAX_EXAMPLES=200 scripts/schemathesis.sh
#   SCHEMATHESIS_ARGS="--phases fuzzing" scripts/schemathesis.sh   # extra options
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
venv=${SCHEMATHESIS_VENV:-$root/target/schemathesis-venv}
examples=${SCHEMATHESIS_MAX_EXAMPLES:-100}
seed=${SCHEMATHESIS_SEED:-1}

if [ ! -x "$venv/bin/schemathesis" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check 'schemathesis>=4.32,<5'
fi

bin=${CHAOSLAB_BIN:-}
if [ -z "$bin" ]; then
    (cd "$root" && cargo build --release --quiet -p chaoslab-server)
    bin=$root/target/release/chaoslab
fi

work=$(mktemp -d)
token="schemathesis-$$-$RANDOM"
CHAOSLAB_TOKEN=$token CHAOSLAB_LOG=${CHAOSLAB_LOG:-warn} "$bin" serve \
    --bind 127.0.0.1:0 --database "$work/chaoslab.db" --slots 2 \
    --max-sweep-points 8 --max-steps 200000 --max-samples 5000 \
    --max-evaluations 16 --max-analyze-points 5000 --max-body-bytes 1048576 \
    >"$work/stdout" 2>"$work/server.log" &
server=$!
cleanup() {
    kill "$server" 2>/dev/null || true
    wait "$server" 2>/dev/null || true
    rm -rf "$work"
}
trap cleanup EXIT

for _ in $(seq 1 300); do
    if [ -s "$work/stdout" ]; then break; fi
    if ! kill -0 "$server" 2>/dev/null; then
        echo "chaoslab serve exited:" >&2
        cat "$work/server.log" >&2
        exit 1
    fi
    sleep 0.1
done
address=$(head -n 1 "$work/stdout" | sed -n 's/^listening on //p')
if [ -z "$address" ]; then
    echo "no 'listening on' line from chaoslab serve" >&2
    exit 1
fi
echo "schemathesis against $address ($examples examples per operation)"

# The two event streams never end, so a request to them can only time out:
# tests/server/events.rs covers them instead.
status=0
"$venv/bin/schemathesis" run "$root/openapi/openapi.json" \
    --url "$address" \
    --header "Authorization: Bearer $token" \
    --checks not_a_server_error,response_schema_conformance,status_code_conformance,content_type_conformance,response_headers_conformance \
    --max-examples "$examples" \
    --seed "$seed" \
    --request-timeout 30 \
    --exclude-operation-id getEvents --exclude-operation-id getJobEvents \
    --no-color ${SCHEMATHESIS_ARGS:-} || status=$?

if grep -q -E 'panicked|ERROR' "$work/server.log"; then
    echo "the server logged errors:" >&2
    grep -m 20 -E 'panicked|ERROR' "$work/server.log" >&2 || true
    status=1
fi
exit "$status"
