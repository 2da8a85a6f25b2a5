#!/usr/bin/env bash
# MuJoCo for the `sim` crate, which every build of the `autointervene` binary includes:
# mujoco-rs links libmujoco dynamically from MUJOCO_DYNAMIC_LINK_DIR (.cargo/config.toml points
# it at .venv/mujoco-lib) and the binaries find it there at run time through their rpath
# (sim/build.rs, cli/build.rs). The library comes from the `mujoco` PyPI wheel (pinned in
# scripts/requirements-test.txt), which ships only the versioned file, so both names are linked.
# Run by scripts/setup-test-env.sh and scripts/demo.sh; safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."
want=$(grep -E '^mujoco==' scripts/requirements-test.txt | head -n 1)
if [ -z "$want" ]; then
  echo "setup-mujoco: scripts/requirements-test.txt pins no mujoco version" >&2
  exit 1
fi
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
have=$(.venv/bin/python -c 'import importlib.metadata as m; print("mujoco==" + m.version("mujoco"))' 2>/dev/null || true)
if [ "$have" != "$want" ]; then
  echo "== pip install $want"
  .venv/bin/python -m pip install -q --no-cache-dir "$want"
fi
_mj=$(ls .venv/lib/python3*/site-packages/mujoco/libmujoco.so.* 2>/dev/null | head -n 1)
if [ -z "$_mj" ]; then
  echo "setup-mujoco: the mujoco wheel has no libmujoco.so.*" >&2
  exit 1
fi
mkdir -p .venv/mujoco-lib
ln -sf "$(cd "$(dirname "$_mj")" && pwd -P)/$(basename "$_mj")" ".venv/mujoco-lib/$(basename "$_mj")"
ln -sf "$(basename "$_mj")" .venv/mujoco-lib/libmujoco.so
