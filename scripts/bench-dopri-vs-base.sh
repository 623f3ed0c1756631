#!/usr/bin/env bash
# The Figure 7-sized Dormand-Prince sweep (407 five-bar points, one
# thread) of an older commit beside this checkout's, in one run: the base
# commit's `benches/sweep_scaling.rs` (its 1-thread figure) and this
# checkout's `benches/lanes_dopri.rs` (the scalar path and the lanes)
# take turns, round after round, so that load hits all three alike.
#
# Issue 14 asks for the sweep "2.5 times faster on one thread than today's
# figure", the figure of the day it was filed: 19ee649 is the last commit
# before the first lanes commit (18e9ac2), so it is the default base.
#
#   scripts/bench-dopri-vs-base.sh            # base 19ee649, 5 rounds
#   ROUNDS=9 scripts/bench-dopri-vs-base.sh 19ee649
#
# The base is checked out as a git worktree under ${TMPDIR:-/tmp} and built
# there in release (its own target directory); both benches assert their
# own thread/lane results byte for byte. The base's bytes are not compared
# with this checkout's: 18e9ac2 reordered the five-bar's arithmetic, so the
# two trajectories agree to rounding only.
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
base=${1:-19ee649}
rounds=${ROUNDS:-5}
base_dir="${TMPDIR:-/tmp}/chaoslab-base-$base"

cd "$root"
if [ ! -d "$base_dir" ]; then
    git worktree add -q --detach "$base_dir" "$base"
fi
bench_binary() { # DIR BENCH -> path of the built bench executable
    (cd "$1" && cargo bench -p chaoslab-worker --bench "$2" --no-run --message-format=json 2>/dev/null) |
        grep -o '"executable":"[^"]*'"$2"'-[^"]*"' | tail -n 1 | cut -d'"' -f4
}
old=$(bench_binary "$base_dir" sweep_scaling)
new=$(bench_binary "$root" lanes_dopri)
test -x "$old" && test -x "$new"

echo "round | base $base, 1 thread | scalar path | lanes"
for round in $(seq 1 "$rounds"); do
    o=$("$old" | sed -n 's/.*1 thread(s): \([0-9.]*\) s/\1/p')
    out=$(CHAOSLAB_BENCH_ROUNDS=1 "$new")
    s=$(echo "$out" | sed -n 's/.*scalar path.*1 thread: \([0-9.]*\) s/\1/p')
    l=$(echo "$out" | sed -n 's/.*lanes, 1 thread: \([0-9.]*\) s/\1/p')
    echo "$round | $o | $s | $l"
done
