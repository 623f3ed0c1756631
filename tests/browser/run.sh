#!/usr/bin/env bash
# The dashboard in headless Chromium, end to end.
#
# Installs what is missing (Debian's chromium, the npm packages pinned in
# package-lock.json), builds the release binary unless CHAOSLAB_BIN names
# one, and runs dashboard.mjs twice against `chaoslab serve` on a free
# loopback port with a temporary database: once with a bearer token (the
# page must ask for it and send it), once with a token of scope `read`
# beside an admin's (the page must show the admin's job and who submitted
# it, and offer no form or button), once without, saving the screenshot
# (docs/dashboard.png unless SCREENSHOT says otherwise; SCREENSHOT= skips).
#
#   tests/browser/run.sh
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
chromium=${CHROMIUM:-/usr/bin/chromium}
screenshot=${SCREENSHOT-$root/docs/dashboard.png}

if [ ! -x "$chromium" ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
fi
if ! command -v node >/dev/null || ! command -v npm >/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nodejs npm >/dev/null
fi
if [ ! -d "$here/node_modules/playwright-core" ]; then
    (cd "$here" && npm ci --no-audit --no-fund --loglevel=error)
fi

bin=${CHAOSLAB_BIN:-}
if [ -z "$bin" ]; then
    (cd "$root" && cargo build --release --quiet -p chaoslab-server)
    bin=$root/target/release/chaoslab
fi

work=$(mktemp -d)
server=
stop() {
    if [ -n "$server" ]; then
        kill "$server" 2>/dev/null || true
        wait "$server" 2>/dev/null || true
        server=
    fi
}
cleanup() {
    stop
    rm -rf "$work"
}
trap cleanup EXIT

# Starts a server on a fresh database; sets $server and $address.
start() {
    local name=$1
    shift
    mkdir -p "$work/$name"
    env "$@" CHAOSLAB_LOG=${CHAOSLAB_LOG:-warn} "$bin" serve \
        --bind 127.0.0.1:0 --database "$work/$name/chaoslab.db" --workers 2 \
        >"$work/$name/stdout" 2>"$work/$name/server.log" &
    server=$!
    for _ in $(seq 1 300); do
        if [ -s "$work/$name/stdout" ]; then break; fi
        if ! kill -0 "$server" 2>/dev/null; then
            echo "chaoslab serve exited:" >&2
            cat "$work/$name/server.log" >&2
            exit 1
        fi
        sleep 0.1
    done
    address=$(head -n 1 "$work/$name/stdout" | sed -n 's/^listening on //p')
    if [ -z "$address" ]; then
        echo "no 'listening on' line from chaoslab serve" >&2
        exit 1
    fi
}

# Runs the script; on failure prints the server's log.
drive() {
    local name=$1
    shift
    if ! env "$@" CHAOSLAB_URL="$address" CHROMIUM="$chromium" node "$here/dashboard.mjs"; then
        echo "--- server log ($name)" >&2
        tail -n 50 "$work/$name/server.log" >&2
        exit 1
    fi
    if grep -q -E 'panicked|ERROR' "$work/$name/server.log"; then
        echo "the server logged errors ($name):" >&2
        grep -m 20 -E 'panicked|ERROR' "$work/$name/server.log" >&2 || true
        exit 1
    fi
}

token="browser-$$-$RANDOM"
echo "== with a bearer token"
start token CHAOSLAB_TOKEN="$token"
drive token CHAOSLAB_TOKEN="$token" SCREENSHOT=
stop

echo "== with a token that may only read"
admin="admin-$$-$RANDOM"
reader="reader-$$-$RANDOM"
{
    printf '%s ops admin\n' "$(printf %s "$admin" | sha256sum | cut -d' ' -f1)"
    printf '%s wall-screen read\n' "$(printf %s "$reader" | sha256sum | cut -d' ' -f1)"
} >"$work/tokens"
chmod 600 "$work/tokens"
start scoped CHAOSLAB_TOKENS="$work/tokens"
job=$(curl -sf -X POST "$address/v1/jobs" -H "Authorization: Bearer $admin" \
    -H 'Content-Type: application/json' --data @"$root/examples/fig7-five-bar-sweep.json" |
    sed -n 's/^{"id":"\([0-9a-f-]*\)".*/\1/p')
if [ -z "$job" ]; then
    echo "the admin token's submission failed" >&2
    exit 1
fi
drive scoped CHAOSLAB_TOKEN="$reader" READ_ONLY=1 OTHER_JOB="$job" OTHER_NAME=ops SCREENSHOT=
stop

echo "== without authentication"
start open
drive open SCREENSHOT="$screenshot"
stop
