#!/usr/bin/env bash
# A study from the shell: submit a spec to a chaoslab server, wait for it
# with a progress bar, and keep its result, its CSV grid and its figure.
# The exit status of `chaoslab submit --wait` says how it went: 0 the job
# succeeded, 1 it failed or was cancelled, 2 the spec is bad (the field
# errors on stderr), 3 the server could not be reached.
#
#   CHAOSLAB_URL=http://lab-server:8080 examples/shell/submit-wait.sh [SPEC] [OUTDIR]
#
# SPEC defaults to the Figure 3b sweep (401 forcing amplitudes, under a
# second of server time); CHAOSLAB names the binary (default: chaoslab).
set -uo pipefail

chaoslab=${CHAOSLAB:-chaoslab}
here=$(cd "$(dirname "$0")" && pwd)
spec=${1:-$here/../fig3-duffing-uniformity.json}
out=${2:-.}
mkdir -p "$out"

# --key makes the submission safe to repeat: running this script again
# with the same spec finds the job it made instead of making another.
key="submit-wait-$(sha256sum "$spec" | cut -c1-16)"
"$chaoslab" submit "$spec" --wait --key "$key" --output "$out/result.json"
status=$?
case $status in
    0) ;;
    1) echo "the job failed or was cancelled" >&2; exit 1 ;;
    2) echo "the spec was refused: $spec" >&2; exit 2 ;;
    3) echo "no server at ${CHAOSLAB_URL:-http://127.0.0.1:8080}" >&2; exit 3 ;;
    *) exit "$status" ;;
esac

# The same key again gives the job's id without a second job.
id=$("$chaoslab" submit "$spec" --key "$key")
"$chaoslab" status "$id"
"$chaoslab" result "$id" --format csv --output "$out/result.csv"
"$chaoslab" plot "$id" --output "$out/figure.svg"
echo "job $id: $out/result.json, $out/result.csv, $out/figure.svg"
