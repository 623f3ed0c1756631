#!/usr/bin/env bash
# Runs every cargo-fuzz target for a bounded time and fails on any crash.
#
# The targets live in fuzz/ (a workspace of its own, so `cargo test
# --workspace` never builds them); their seed corpus is committed under
# fuzz/corpus/ and copied to target/fuzz-corpus/ first, so what a run finds
# never dirties the repository. cargo-fuzz is installed if missing.
# libFuzzer's instrumentation needs nightly; without a nightly toolchain the
# stable one is used with RUSTC_BOOTSTRAP=1 (which allows nightly flags),
# and without the address sanitizer, which needs nightly's runtime.
#
#   scripts/fuzz.sh                  # every target, 60 s each
#   FUZZ_SECONDS=300 scripts/fuzz.sh spec_parser
#
# A crash is saved under fuzz/artifacts/TARGET/; reproduce it with
#   cargo +nightly fuzz run TARGET fuzz/artifacts/TARGET/crash-...
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
seconds=${FUZZ_SECONDS:-60}
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    targets=(spec_parser point_file uniformity)
fi

if ! command -v cargo-fuzz >/dev/null; then
    cargo install cargo-fuzz --locked --quiet
fi

toolchain=()
sanitizer=()
if rustup toolchain list 2>/dev/null | grep -q '^nightly'; then
    toolchain=(+nightly)
else
    echo "no nightly toolchain: fuzzing on stable with RUSTC_BOOTSTRAP=1, no sanitizer" >&2
    export RUSTC_BOOTSTRAP=1
    sanitizer=(--sanitizer none)
fi

cd "$root"
cargo "${toolchain[@]}" fuzz build "${sanitizer[@]}" --fuzz-dir fuzz
for target in "${targets[@]}"; do
    corpus="$root/target/fuzz-corpus/$target"
    mkdir -p "$corpus"
    cp -n "$root/fuzz/corpus/$target/"* "$corpus/" 2>/dev/null || true
    echo "fuzzing $target for ${seconds} s"
    cargo "${toolchain[@]}" fuzz run "${sanitizer[@]}" --fuzz-dir fuzz "$target" "$corpus" \
        -- -max_total_time="$seconds" -print_final_stats=1 2>&1 | tail -n 12
done
