#!/usr/bin/env bash
# The Python package's tests (called by scripts/test.sh after cargo test, in its environment):
# builds the wheel with maturin, installs it into .venv, runs pytest on python/tests (which
# compares the package with the command line binary target/debug/autointervene, built by
# cargo test) and the LeRobot example. With the cargo feature `sim` (`autointervene.evaluate`;
# it links libmujoco, found through the extension's rpath into the `mujoco` wheel, which is
# why auditwheel, which would copy it into the wheel, is skipped).
#
# The wheel is built with the dev profile (maturin's default; `target/debug`, where `cargo
# test` left its units compiled with the same profile settings; those whose features differ
# from the workspace-wide `--all-features` build are compiled again: about 4 minutes in CI on
# 2 cores). Not `--profile test`: cargo builds a library as a test harness
# under that profile, and the result does not load as an extension module. Timings for
# BENCHMARKS.md come from a release wheel (`pip install ./python`).
set -euo pipefail
cd "$(dirname "$0")/.."
echo "== python: maturin build ($(date +%T))"
rm -rf target/wheels
.venv/bin/maturin build --quiet --strip --auditwheel skip --features sim -m python/Cargo.toml -o target/wheels
.venv/bin/python -m pip install -q --no-cache-dir --force-reinstall --no-deps target/wheels/autointervene-*.whl
echo "== python: pytest ($(date +%T))"
[ -x target/debug/autointervene ] || cargo build -q --bin autointervene
AUTOINTERVENE_BIN="${AUTOINTERVENE_BIN:-$PWD/target/debug/autointervene}" \
  .venv/bin/python -m pytest -q -p no:cacheprovider python/tests
