#!/usr/bin/env bash
# The one command that runs every test of the project on a fresh Debian machine.
# It installs what the tests need (Debian packages, a Python venv with the PyPI wheels that the
# conformance tests drive), then runs format, lint and the whole test suite.
#
#   scripts/test.sh            everything (what CI runs)
#   SKIP_INSTALL=1 scripts/test.sh   reuse an environment installed by an earlier run
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)

if [ "${SKIP_INSTALL:-0}" != 1 ]; then
  scripts/setup-test-env.sh
fi
# shellcheck source=/dev/null
source scripts/test-env.sh
# A clean build gains nothing from incremental compilation's bookkeeping.
export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"

echo "== cargo fmt --check ($(date +%T))"
cargo fmt --all -- --check
echo "== cargo clippy ($(date +%T))"
cargo clippy --workspace --all-targets --all-features -- -D warnings
echo "== cargo test ($(date +%T))"
cargo test --workspace --all-features --no-fail-fast
# The Python package (python/): wheel built and installed, pytest against the command line.
scripts/test-python.sh
# Coverage-guided fuzzing of every reader of outside bytes (libFuzzer on the stable toolchain,
# its own instrumented build in target/fuzz): 5 s per target from the committed corpus; a crash
# fails the run and is kept in fuzz/regressions/ (README.md, "Hostile inputs").
echo "== fuzzing ($(date +%T))"
scripts/fuzz.sh "${FUZZ_SECONDS:-5}"
echo "== all tests passed ($(date +%T))"
