#!/usr/bin/env bash
# CI's short fuzz run: every target of fuzz/ for a fixed time budget (about 50 s in all) from
# the committed seeds in fuzz/corpus/ with a fixed mutation seed (SGWAM_FUZZ_SEED, default 0) so that
# CI does not change with the date. Fails on any panic or any input slower than 2 s; the
# inputs are left in fuzz/findings/. The longer run is documented in docs/limits.md.
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_PER_TARGET="${SGWAM_FUZZ_SECONDS:-10}"
# the engine's target directory, so the dependencies built for the tests are reused
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target}"
cargo run --quiet --manifest-path fuzz/Cargo.toml -- all --seconds "$SECONDS_PER_TARGET" --seed "${SGWAM_FUZZ_SEED:-0}"
