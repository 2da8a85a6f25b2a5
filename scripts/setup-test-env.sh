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
# sim: libmujoco from the mujoco wheel, linked into .venv/mujoco-lib (MUJOCO_DYNAMIC_LINK_DIR).
scripts/setup-mujoco.sh
