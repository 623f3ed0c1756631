#!/usr/bin/env bash
# Validates docker-compose.yml with a real Compose parser, no engine needed:
# Debian's docker-compose package (installed if missing) resolves and
# prints the configuration, failing on any schema or interpolation error.
# Also checks that the Dockerfile's build inputs exist.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"

if ! command -v docker-compose >/dev/null 2>&1; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker-compose >/dev/null
fi

# The token is required at `up` time; any value does for validation.
resolved=$(CHAOSLAB_TOKEN=validation-only docker-compose -f docker-compose.yml config)
echo "$resolved"
for want in 'chaoslab-data' 'healthz' '/var/lib/chaoslab'; do
    grep -q -- "$want" <<<"$resolved" || { echo "docker-compose.yml: expected $want in the resolved config" >&2; exit 1; }
done
# The PostgreSQL profile: a database and a server on it; the plain
# `docker compose up` (no profile) starts the SQLite server alone.
# docker-compose's own Python has PyYAML.
resolved_pg=$(CHAOSLAB_TOKEN=validation-only CHAOSLAB_POSTGRES_PASSWORD=validation-only \
    docker-compose -f docker-compose.yml --profile postgres config)
# The cluster profile: the database, one API-only node, scalable workers.
resolved_cluster=$(CHAOSLAB_TOKEN=validation-only CHAOSLAB_POSTGRES_PASSWORD=validation-only \
    docker-compose -f docker-compose.yml --profile cluster config)
/usr/bin/python3 - "$resolved" "$resolved_pg" "$resolved_cluster" <<'PY'
import sys, yaml
plain, pg, cluster = (yaml.safe_load(text)["services"] for text in sys.argv[1:4])
active = sorted(name for name, s in plain.items() if not s.get("profiles"))
assert active == ["chaoslab"], f"without a profile only the SQLite server starts: {active}"
assert plain["chaoslab"]["environment"]["CHAOSLAB_DATABASE"].startswith("/var/lib/chaoslab/")
for name in ("postgres", "chaoslab-postgres"):
    assert "postgres" in pg[name].get("profiles", []), f"{name} belongs to the postgres profile"
server = pg["chaoslab-postgres"]
url = server["environment"]["CHAOSLAB_DATABASE"]
assert url == "postgres://chaoslab:validation-only@postgres:5432/chaoslab", url
assert "postgres" in server["depends_on"], "the server waits for its database"
assert any("pg_isready" in part for part in pg["postgres"]["healthcheck"]["test"])
url = "postgres://chaoslab:validation-only@postgres:5432/chaoslab"
assert "cluster" in cluster["postgres"]["profiles"], "the cluster has its database"
api, worker = cluster["chaoslab-api"], cluster["worker"]
for name, service in (("chaoslab-api", api), ("worker", worker)):
    assert service.get("profiles") == ["cluster"], f"{name} belongs to the cluster profile"
    assert service["environment"]["CHAOSLAB_DATABASE"] == url, (name, service["environment"])
    assert "postgres" in service["depends_on"], f"{name} waits for its database"
assert str(api["environment"]["CHAOSLAB_SLOTS"]) == "0", "the API node computes nothing"
assert "command" not in api, "the API node runs the image's `serve`"
assert worker["command"] == ["worker"], worker.get("command")
# Scalable: no fixed name, no published port, no probe of a listener.
assert "container_name" not in worker and not worker.get("ports"), worker
# (`disable: true`, which docker-compose 1.29 resolves to test: [NONE])
check = worker["healthcheck"]
assert check.get("disable") is True or check.get("test") == ["NONE"], check
assert str(worker["environment"]["CHAOSLAB_SLOTS"]) == "1"
assert worker["stop_signal"] == "SIGTERM"
print("profiles: OK")
PY
# Without a token the file must refuse to resolve (the server would refuse
# to listen on 0.0.0.0 without one anyway).
if env -u CHAOSLAB_TOKEN docker-compose -f docker-compose.yml config >/dev/null 2>&1; then
    echo "docker-compose.yml resolves without CHAOSLAB_TOKEN" >&2
    exit 1
fi
for path in $(sed -n 's/^COPY \([^-][^ ]*\) .*/\1/p' Dockerfile); do
    [ -e "$path" ] || { echo "Dockerfile copies $path, which does not exist" >&2; exit 1; }
done
echo "docker-compose.yml and Dockerfile: OK"
