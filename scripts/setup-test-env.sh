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
  # chromium (the report test, runtime/tests/report.rs) without its recommends: they add 105
  # packages (systemd, avahi, cups helpers, perl; ~30 MB) that headless use does not need.
  norec=""; rest=""
  for p in $missing; do case $p in chromium) norec="$norec $p" ;; *) rest="$rest $p" ;; esac; done
  [ -z "$rest" ] || DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $rest
  [ -z "$norec" ] || DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $norec
fi

if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
echo "== pip install -r scripts/requirements-test.txt"
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -r scripts/requirements-test.txt
# sim: libmujoco from the mujoco wheel, linked into .venv/mujoco-lib (MUJOCO_DYNAMIC_LINK_DIR).
scripts/setup-mujoco.sh
# runtime: LeRobot 0.4.4 as an overlay over .venv (scripts/requirements-lerobot04.txt says why).
want=$(sha256sum scripts/requirements-lerobot04.txt | cut -d' ' -f1)
if [ "$(cat .lerobot04/.installed 2>/dev/null)" != "$want" ]; then
  echo "== pip install --no-deps --target .lerobot04 -r scripts/requirements-lerobot04.txt"
  rm -rf .lerobot04
  .venv/bin/python -m pip install -q --no-deps --target .lerobot04 -r scripts/requirements-lerobot04.txt
  echo "$want" > .lerobot04/.installed
fi
