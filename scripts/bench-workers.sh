#!/usr/bin/env bash
# Benchmarks of `chaoslab worker` fleets on one PostgreSQL database, each
# scenario on a fresh database with an API-only `chaoslab serve --slots
# 0` and single-thread workers, all on loopback on this machine:
#
#   sweep     the Figure 7 sweep (examples/fig7-five-bar-sweep.json, 407
#             five-bar points, shards sized by the work model; SWEEP_SPEC
#             names another spec file, e.g. one with "shard_points") with 1 and
#             then 2 workers: wall time from the first claim to the job's
#             completion, the speed-up, and whether both results are the
#             same bytes;
#   tiny      TINY_JOBS (10,000) tiny logistic simulations submitted over
#             128 keep-alive connections (scripts/lib/post-many.py) while 2
#             workers run them: jobs per second from the first submission
#             to the last success, the load generator on the same 2 cores;
#   drain     the same TINY_JOBS queued first with no worker running, then
#             2 workers started: jobs per second from the first claim to
#             the last success, the queue's own rate without the load
#             generator's;
#   overhead  one worker, a 2,000-point sweep in shards of one point whose
#             computation is replaced by nothing (the hidden
#             --test-executor sleep:0): the time from one shard's
#             completion to the next's, which is the queue's cost per
#             shard (claim, checkpoint, complete), p50, p90 and mean;
#   sleep     shards of one point that sleeps 200 ms in place of compute
#             (--test-executor sleep:200), 40 per worker, with 1, 2, 4, 8
#             and 16 worker processes: shards per second from the first
#             claim to the last completion, against W times one worker's.
#
# Timestamps come from the database's own rows (jobs.created_at,
# tasks.started_at and finished_at, written by the processes, in
# microseconds), so the polling here adds nothing to them. PostgreSQL is a
# throwaway cluster started from the installed binaries on a free loopback
# port (as the postgres user when run as root) with its default settings
# (fsync and synchronous commits on) unless PG_OPTIONS adds some, or
# BENCH_POSTGRES (a server URL whose user may create databases).
#
#   scripts/bench-workers.sh
#   SCENARIOS="sleep" SLEEP_WORKERS="1 4 16" scripts/bench-workers.sh
#   PG_OPTIONS="-c synchronous_commit=off" SCENARIOS=tiny scripts/bench-workers.sh
#
# PG_STATS=1 loads pg_stat_statements into the throwaway cluster and prints,
# after each scenario, its statements by total execution time (calls, rows,
# ms) and the transactions committed: where PostgreSQL's share goes.
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
# Under the kernel's autogroup scheduling (sched_autogroup_enabled), a nice
# value only ranks the processes of one session: a build at nice 19 in
# another session still gets a whole session's share of the cores. So the
# session's own weight follows this script's nice value (`nice -n -5
# scripts/bench-workers.sh` then means what it says); as root only.
if [ -w /proc/self/autogroup ] && [ "$(id -u)" -eq 0 ]; then
    echo "$(nice)" >/proc/self/autogroup 2>/dev/null || true
fi
scenarios=${SCENARIOS:-sweep tiny drain overhead sleep}
tiny_jobs=${TINY_JOBS:-10000}
sleep_workers=${SLEEP_WORKERS:-1 2 4 8 16}

bin=${CHAOSLAB_BIN:-}
if [ -z "$bin" ]; then
    (cd "$root" && cargo build --release --quiet -p chaoslab-server)
    bin=$root/target/release/chaoslab
fi

work=$(mktemp -d)
chmod 755 "$work"
# start_postgres, pg_base, pg_own, psql_bin
. "$root/scripts/lib/throwaway-postgres.sh"
api=
fleet=()
stop_all() {
    local pid
    for pid in "${fleet[@]}" $api; do kill "$pid" 2>/dev/null || true; done
    for pid in "${fleet[@]}" $api; do wait "$pid" 2>/dev/null || true; done
    fleet=()
    api=
}
cleanup() {
    stop_all
    # BENCH_LOGS=DIR keeps the processes' logs (with WORKER_LOG=info, one
    # line per task started and done, with its time) and PostgreSQL's log.
    if [ -n "${BENCH_LOGS:-}" ]; then
        mkdir -p "$BENCH_LOGS" && cp "$work"/*.log "$BENCH_LOGS"/ 2>/dev/null || true
        cp "$work/pg/log" "$BENCH_LOGS/postgres.log" 2>/dev/null || true
    fi
    if [ -n "$pg_own" ]; then $pg_own >/dev/null 2>&1 || true; fi
    rm -rf "$work"
}
trap cleanup EXIT

# A fresh database and an API-only node on it.
fresh() {
    stop_all
    local name=bench_$RANDOM$RANDOM
    "$psql_bin" -q "$pg_base/postgres" -c "CREATE DATABASE $name" >/dev/null
    database=$pg_base/$name
    pg_reset
    : >"$work/api.out"
    # No floor on a shard's work: overhead and sleep measure the queue's
    # cost per shard with shards of one point of nothing on purpose.
    CHAOSLAB_LOG=warn "$bin" serve --bind 127.0.0.1:0 --database "$database" --slots 0 \
        --min-shard-seconds 0 >"$work/api.out" 2>"$work/api.log" &
    api=$!
    for _ in $(seq 1 300); do [ -s "$work/api.out" ] && break; sleep 0.1; done
    address=$(head -n 1 "$work/api.out" | sed -n 's/^listening on //p')
    [ -n "$address" ] || { cat "$work/api.log" >&2; exit 1; }
}
# start_workers N [worker flags]: N single-thread workers (WORKER_THREADS
# threads each, an observation only), each running.
start_workers() {
    local n=$1 i
    shift
    for i in $(seq 1 "$n"); do
        : >"$work/w$i.out"
        CHAOSLAB_LOG=${WORKER_LOG:-warn} "$bin" worker --database "$database" --slots "${WORKER_THREADS:-1}" --name "w$i" "$@" \
            >"$work/w$i.out" 2>"$work/w$i.log" &
        fleet+=("$!")
    done
    for i in $(seq 1 "$n"); do
        for _ in $(seq 1 300); do grep -q running "$work/w$i.out" && break; sleep 0.1; done
        grep -q running "$work/w$i.out" || { cat "$work/w$i.log" >&2; exit 1; }
    done
}
submit() { # spec -> job id
    curl -sf -X POST -H 'content-type: application/json' --data-binary "$1" "$address/v1/jobs" |
        sed -n 's/^{"id":"\([^"]*\)".*/\1/p'
}
sql() { "$psql_bin" -At "$database" -c "$1"; }
# Waits for a job's end, polled twice a second as wait_tiny does: each poll
# is a psql process and a PostgreSQL backend, and ten a second took some
# 10 % of the two cores from two computing workers (top: the workers at
# 88 to 91 % each, the rest in short-lived processes).
wait_job() { # id, up to 900 s
    local status
    for _ in $(seq 1 1800); do
        status=$(sql "SELECT status FROM jobs WHERE id = '$1'")
        case "$status" in
        succeeded) return 0 ;;
        failed | cancelled) echo "job $1 $status" >&2; exit 1 ;;
        esac
        sleep 0.5
    done
    echo "job $1 never finished" >&2
    exit 1
}
# Seconds from the job's first claim to its completion.
job_seconds() {
    sql "SELECT (j.finished_at - MIN(t.started_at)) / 1e6 FROM jobs j JOIN tasks t ON t.job_id = j.id
         WHERE j.id = '$1' GROUP BY j.finished_at"
}
say() { echo "== $*"; }
# Submits TINY_JOBS tiny simulations to $address, 128 connections at once
# (scripts/lib/post-many.py: curl -Z reaches only ~600/s here); prints the
# rate of submissions.
submit_tiny() {
    printf '%s' '{"kind":"simulate","model":{"type":"logistic","r":3.7},"time":{"transient":10,"duration":50}}' >"$work/tiny.json"
    local before after
    before=$(awk '{ print $14 + $15 + $16 + $17 }' /proc/$$/stat)
    python3 "$root/scripts/lib/post-many.py" "$address/v1/jobs" "$work/tiny.json" "$tiny_jobs" 128
    after=$(awk '{ print $14 + $15 + $16 + $17 }' /proc/$$/stat)
    echo "$before $after $(getconf CLK_TCK)" >"$work/loadgen.cpu"
}
# Waits until TINY_JOBS jobs succeeded (polled twice a second: the figures
# come from the rows' own times, and each poll costs PostgreSQL a backend).
wait_tiny() {
    for _ in $(seq 1 1200); do
        [ "$(sql "SELECT COUNT(*) FROM jobs WHERE status = 'succeeded'")" -ge "$tiny_jobs" ] && return 0
        sleep 0.5
    done
}
# CPU seconds (user + system) spent so far by the API node, the workers and
# the PostgreSQL cluster's processes: on a machine others load too, the
# cost of a job that wall time cannot give.
# `cpu_seconds` is the total; `cpu_seconds api`, `workers`, `postgres` a part.
cpu_seconds() {
    local pids=() postmaster
    case "${1:-all}" in api | all) pids+=($api) ;; esac
    case "${1:-all}" in workers | all) pids+=("${fleet[@]}") ;; esac
    if [ -f "$work/pg/data/postmaster.pid" ] && { [ "${1:-all}" = all ] || [ "$1" = postgres ]; }; then
        postmaster=$(head -n 1 "$work/pg/data/postmaster.pid")
        pids+=("$postmaster" $(pgrep -P "$postmaster" || true))
    fi
    for pid in "${pids[@]}"; do cat "/proc/$pid/stat" 2>/dev/null || true; done |
        awk -v hz="$(getconf CLK_TCK)" '{ sub(/^.*\) /, ""); t += $12 + $13 } END { printf "%.2f\n", t / hz }'
}
cpu_parts() { echo "$(cpu_seconds api) $(cpu_seconds workers) $(cpu_seconds postgres)"; }
pg_stats=${PG_STATS:-}
if [ -n "$pg_stats" ]; then
    PG_OPTIONS="${PG_OPTIONS:-} -c shared_preload_libraries=pg_stat_statements -c pg_stat_statements.track=all"
fi
# With PG_STATS: the statements since the scenario's fresh database, by
# total time, and the commits.
pg_report() {
    [ -n "$pg_stats" ] || return 0
    "$psql_bin" -q "$pg_base/postgres" -c "CREATE EXTENSION IF NOT EXISTS pg_stat_statements" >/dev/null
    "$psql_bin" -P pager=off "$pg_base/postgres" -c "SELECT calls, rows, round(total_exec_time::numeric, 0) AS ms,
        round((total_exec_time / calls)::numeric, 3) AS ms_each, left(regexp_replace(query, '\s+', ' ', 'g'), 110) AS query
        FROM pg_stat_statements ORDER BY total_exec_time DESC LIMIT 14"
    sql "SELECT 'commits ' || xact_commit || ', rollbacks ' || xact_rollback FROM pg_stat_database WHERE datname = current_database()"
}
pg_reset() {
    [ -n "$pg_stats" ] || return 0
    "$psql_bin" -q "$pg_base/postgres" -c "CREATE EXTENSION IF NOT EXISTS pg_stat_statements" -c "SELECT pg_stat_statements_reset()" >/dev/null
}
say "$(uptime)"
say "$(nproc) cores; $("$bin" --version 2>/dev/null || echo chaoslab)"
start_postgres 400

for scenario in $scenarios; do
    case "$scenario" in
    sweep)
        spec=$(cat "${SWEEP_SPEC:-$root/examples/fig7-five-bar-sweep.json}")
        declare -A seconds digest
        for w in 1 2; do
            fresh
            start_workers "$w"
            id=$(submit "$spec")
            wait_job "$id"
            seconds[$w]=$(printf '%.1f' "$(job_seconds "$id")")
            digest[$w]=$(curl -sf "$address/v1/jobs/$id/result" | sha256sum | cut -c1-16)
            shards=$(sql "SELECT COUNT(*) FROM tasks WHERE job_id = '$id'")
            say "sweep, $w single-thread worker(s): ${seconds[$w]} s, $shards shards, result sha256 ${digest[$w]}; $(uptime | sed 's/.*load/load/')"
        done
        python3 -c "import sys; a, b = map(float, sys.argv[1:]); print(f'== sweep speed-up, 2 workers over 1: {a / b:.2f}x')" "${seconds[1]}" "${seconds[2]}"
        [ "${digest[1]}" = "${digest[2]}" ] && say "sweep: the same bytes on 1 and 2 workers" ||
            { say "sweep: 1 and 2 workers gave DIFFERENT bytes"; exit 1; }
        ;;
    drain)
        fresh
        submit_tiny >/dev/null
        [ "$(sql "SELECT COUNT(*) FROM jobs WHERE status = 'queued'")" -ge "$tiny_jobs" ] ||
            { say "drain: not every job was queued"; exit 1; }
        pg_reset
        parts_before=$(cpu_parts)
        start_workers 2
        wait_tiny
        parts_after=$(cpu_parts)
        sql "SELECT COUNT(*), (MAX(j.finished_at) - (SELECT MIN(started_at) FROM tasks)) / 1e6 FROM jobs j WHERE status = 'succeeded'" |
            python3 -c "
import sys
n, span = sys.stdin.read().strip().split('|')
n, span = int(n), float(span)
b, a = (list(map(float, x.split())) for x in sys.argv[1:3])
parts = ', '.join(f'{name} {1000 * (y - x) / n:.2f} ms' for name, x, y in zip(('API node', 'workers', 'PostgreSQL'), b, a))
print(f'== drain, 2 workers: {n} queued jobs succeeded in {span:.2f} s from the first claim: {n / span:.0f} jobs/s; CPU per job: {parts}')" \
                "$parts_before" "$parts_after"
        say "drain: $(uptime | sed 's/.*load/load/')"
        pg_report
        ;;
    tiny)
        fresh
        start_workers 2
        cpu_before=$(cpu_seconds)
        parts_before=$(cpu_parts)
        started=$(date +%s.%N)
        submit_tiny >/dev/null
        submitted=$(date +%s.%N)
        wait_tiny
        cpu_after=$(cpu_seconds)
        parts_after=$(cpu_parts)
        python3 -c "
import sys
b, a = (list(map(float, x.split())) for x in sys.argv[1:3])
n = int(sys.argv[3])
print('== tiny jobs, CPU per job: ' + ', '.join(f'{name} {1000 * (y - x) / n:.2f} ms' for name, x, y in zip(('API node', 'workers', 'PostgreSQL'), b, a)))" \
            "$parts_before" "$parts_after" "$tiny_jobs"
        sql "SELECT COUNT(*), (MAX(finished_at) - MIN(created_at)) / 1e6 FROM jobs WHERE status = 'succeeded'" |
            python3 -c "
import sys
n, span = sys.stdin.read().strip().split('|')
n, span = int(n), float(span)
submit = float(sys.argv[2]) - float(sys.argv[1])
cpu = float(sys.argv[4]) - float(sys.argv[3])
print(f'== tiny jobs, 2 workers: {n} succeeded in {span:.2f} s from the first submission: {n / span:.0f} jobs/s '
      f'(submissions alone: {n / submit:.0f}/s); CPU {cpu:.1f} s in all (API node, workers, PostgreSQL, '
      f'the load generator not counted): {1000 * cpu / n:.2f} ms per job, {2 * n / cpu:.0f} jobs/s if they had both cores')" \
                "$started" "$submitted" "$cpu_before" "$cpu_after"
        read -r lg_before lg_after hz <"$work/loadgen.cpu"
        say "tiny: the load generator's CPU $(python3 -c "import sys; b, a, hz, n = map(float, sys.argv[1:]); print(f'{1000 * (a - b) / hz / n:.2f}')" "$lg_before" "$lg_after" "$hz" "$tiny_jobs") ms per job"
        say "tiny: $(uptime | sed 's/.*load/load/')"
        pg_report
        # With PG_STATS also the timeline: jobs submitted, claimed and
        # succeeded in each half second from the first submission.
        [ -z "$pg_stats" ] || sql "WITH t0 AS (SELECT MIN(created_at) AS t FROM jobs)
            SELECT b * 0.5 || ' s: submitted ' || COUNT(*) FILTER (WHERE k = 'c') || ', claimed '
                || COUNT(*) FILTER (WHERE k = 's') || ', succeeded ' || COUNT(*) FILTER (WHERE k = 'f')
            FROM (SELECT 'c' AS k, created_at AS at FROM jobs UNION ALL SELECT 's', started_at FROM jobs
                  UNION ALL SELECT 'f', finished_at FROM jobs) e, t0
            CROSS JOIN LATERAL (SELECT ((e.at - t0.t) / 500000)::int8 AS b) x GROUP BY b ORDER BY b"
        # and each worker's claims: how many, their sizes, the time from one
        # to the next, and from a claim to the last completion of its tasks.
        [ -z "$pg_stats" ] || sql "WITH c AS (SELECT worker, started_at, COUNT(*) AS n,
                MAX(finished_at) - started_at AS span FROM tasks GROUP BY worker, started_at),
            g AS (SELECT *, started_at - LAG(started_at) OVER (PARTITION BY worker ORDER BY started_at) AS gap FROM c)
            SELECT worker || ': ' || COUNT(*) || ' claims, ' || round(AVG(n), 1) || ' tasks each; gap p50 '
                || round((percentile_cont(0.5) WITHIN GROUP (ORDER BY gap) / 1000)::numeric, 1) || ' ms, p90 '
                || round((percentile_cont(0.9) WITHIN GROUP (ORDER BY gap) / 1000)::numeric, 1) || ' ms; claim to last completion p50 '
                || round((percentile_cont(0.5) WITHIN GROUP (ORDER BY span) / 1000)::numeric, 1) || ' ms'
            FROM g GROUP BY worker ORDER BY worker"
        ;;
    overhead)
        fresh
        start_workers 1 --test-executor sleep:0
        pg_reset
        cpu_before=$(cpu_seconds)
        id=$(submit '{"kind":"sweep","base":{"model":{"type":"logistic"},"time":{"transient":10,"duration":50}},"axes":[{"param":"r","from":3.0,"to":4.0,"count":2000}],"shard_points":1}')
        wait_job "$id"
        cpu_after=$(cpu_seconds)
        sql "SELECT finished_at FROM tasks WHERE job_id = '$id' ORDER BY finished_at" | python3 -c "
import statistics, sys
t = [int(x) for x in sys.stdin.read().split()]
d = sorted((b - a) / 1000 for a, b in zip(t, t[1:]))
p = lambda q: d[min(len(d) - 1, int(q * len(d)))]
cpu = float(sys.argv[2]) - float(sys.argv[1])
print(f'== queue overhead per shard (claim, checkpoint, complete), 1 worker, {len(t)} shards: '
      f'p50 {p(0.5):.2f} ms, p90 {p(0.9):.2f} ms, p99 {p(0.99):.2f} ms, mean {statistics.mean(d):.2f} ms; '
      f'CPU {1000 * cpu / len(t):.2f} ms per shard (worker, API node, PostgreSQL)')" "$cpu_before" "$cpu_after"
        say "overhead: $(uptime | sed 's/.*load/load/')"
        pg_report
        ;;
    sleep)
        one=
        for w in $sleep_workers; do
            fresh
            start_workers "$w" --test-executor sleep:200
            points=$((40 * w))
            id=$(submit "{\"kind\":\"sweep\",\"base\":{\"model\":{\"type\":\"logistic\"},\"time\":{\"transient\":10,\"duration\":50}},\"axes\":[{\"param\":\"r\",\"from\":3.0,\"to\":4.0,\"count\":$points}],\"shard_points\":1}")
            wait_job "$id"
            rate=$(sql "SELECT COUNT(*) / ((MAX(finished_at) - MIN(started_at)) / 1e6) FROM tasks WHERE job_id = '$id'")
            [ -z "$one" ] && [ "$w" = 1 ] && one=$rate
            python3 -c "
import sys
w, rate, one = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
share = f', {rate / (w * float(one)):.2f} of {w} x one worker' if one else ''
print(f'== sleep shards (200 ms), {w} workers: {rate:.2f} shards/s{share}')" "$w" "$rate" "${one:-}"
            say "sleep $w: $(uptime | sed 's/.*load/load/')"
        done
        ;;
    *) echo "unknown scenario $scenario (sweep, tiny, drain, overhead, sleep)" >&2; exit 2 ;;
    esac
done
stop_all
grep -h ' ERROR ' "$work"/*.log | head -5 || true
