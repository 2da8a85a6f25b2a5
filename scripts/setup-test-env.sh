#!/usr/bin/env bash
# Installs what the tests need: Debian packages (scripts/apt-packages.txt) and a Python venv in
# .venv with the wheels in scripts/requirements-test.txt. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

pkgs=$(grep -v '^\s*#' scripts/apt-packages.txt | tr '\n' ' ')
missing=""
for p in $pkgs; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  echo "== apt-get install$missing"
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing
fi

if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
echo "== pip install -r scripts/requirements-test.txt"
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -r scripts/requirements-test.txt
# sim: mujoco-rs links libmujoco.so from MUJOCO_DYNAMIC_LINK_DIR (.cargo/config.toml points it
# at .venv/mujoco-lib); the wheel ships only the versioned library, so link both names.
_mj=$(ls .venv/lib/python3*/site-packages/mujoco/libmujoco.so.* 2>/dev/null | head -n 1)
if [ -z "$_mj" ]; then
  echo "setup-test-env: the mujoco wheel has no libmujoco.so.*" >&2
  exit 1
fi
mkdir -p .venv/mujoco-lib
ln -sf "$(cd "$(dirname "$_mj")" && pwd)/$(basename "$_mj")" ".venv/mujoco-lib/$(basename "$_mj")"
ln -sf "$(basename "$_mj")" .venv/mujoco-lib/libmujoco.so
