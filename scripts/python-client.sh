#!/usr/bin/env bash
# The Python client and the remote examples, as a lab would use them.
#
# 1. `pip install ./clients/python` in a fresh virtual environment under
#    target/ (recreated every run), and the package imports with nothing
#    but the standard library beside it;
# 2. pandas, pytest and matplotlib added, then the client's tests
#    (clients/python/tests: the real binary on free ports with temporary
#    databases, with and without tokens, killed and restarted under wait());
# 3. a server started here, and both examples run against it on reduced
#    work: the shell one (`chaoslab submit --wait`) and the Figure 7 heat
#    map (examples/python/figure7_study.py --reduced).
#
# Uses CHAOSLAB_BIN (which .ci/run exports), else builds the debug binary.
#
#   scripts/python-client.sh
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
venv=${PYTHON_CLIENT_VENV:-$root/target/python-client-venv}
pip_quiet=(--quiet --disable-pip-version-check)

bin=${CHAOSLAB_BIN:-}
if [ -z "$bin" ]; then
    (cd "$root" && cargo build --quiet -p chaoslab-server)
    bin=$root/target/debug/chaoslab
fi
export CHAOSLAB_BIN=$bin

work=$(mktemp -d)
server=
cleanup() {
    if [ -n "$server" ]; then
        kill "$server" 2>/dev/null || true
        wait "$server" 2>/dev/null || true
    fi
    rm -rf "$work"
    # What an in-tree build leaves behind.
    rm -rf "$root/clients/python/build" "$root/clients/python/src/chaoslab_client.egg-info"
}
trap cleanup EXIT

# 1. A fresh environment: the client alone, no runtime dependency.
python3 -m venv --clear "$venv"
"$venv/bin/pip" install "${pip_quiet[@]}" "$root/clients/python"
"$venv/bin/python" - <<'EOF'
import importlib.metadata as m, sys
import chaoslab
requires = m.requires("chaoslab-client") or []
runtime = [r for r in requires if "extra ==" not in r]
assert runtime == [], f"runtime dependencies: {runtime}"
assert "pandas" not in sys.modules
print(f"chaoslab-client {chaoslab.__version__} installed, no runtime dependency")
EOF

# 2. The test extras and the example's plotting, then the client's tests.
"$venv/bin/pip" install "${pip_quiet[@]}" "$root/clients/python[test]" 'matplotlib>=3.6'
(cd "$root/clients/python" && "$venv/bin/python" -m pytest -q -p no:cacheprovider tests)

# 3. The examples against a live server.
CHAOSLAB_LOG=warn "$bin" serve --bind 127.0.0.1:0 --database "$work/chaoslab.db" --slots 2 \
    >"$work/stdout" 2>"$work/server.log" &
server=$!
for _ in $(seq 1 300); do
    if [ -s "$work/stdout" ]; then break; fi
    if ! kill -0 "$server" 2>/dev/null; then
        echo "chaoslab serve exited:" >&2
        cat "$work/server.log" >&2
        exit 1
    fi
    sleep 0.1
done
url=$(head -n 1 "$work/stdout" | sed -n 's/^listening on //p')
if [ -z "$url" ]; then
    echo "no 'listening on' line from chaoslab serve" >&2
    exit 1
fi
export CHAOSLAB_URL=$url

CHAOSLAB="$bin" bash "$root/examples/shell/submit-wait.sh" \
    "$root/examples/fig3-duffing-uniformity.json" "$work/shell"
test -s "$work/shell/result.json" && test -s "$work/shell/result.csv" && test -s "$work/shell/figure.svg"

"$venv/bin/python" "$root/examples/python/figure7_study.py" --reduced -o "$work/figure7.png"
test -s "$work/figure7.png"
cp "$work/figure7.png" "$root/target/figure7-reduced.png"
echo "python client: tests and examples passed"
