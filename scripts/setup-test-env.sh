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
  # chromium (the report test, evaluation/tests/report.rs) without its recommends: they add 105
  # packages (systemd, avahi, cups helpers, perl; ~30 MB) that headless use does not need.
  norec=""; rest=""
  for p in $missing; do case $p in chromium) norec="$norec $p" ;; *) rest="$rest $p" ;; esac; done
  [ -z "$rest" ] || DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $rest
  [ -z "$norec" ] || DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $norec
  $SUDO apt-get clean
fi

# Disk: the venv takes 6.5 GB (torch's CUDA libraries, which its PyPI wheel requires even on a
# machine without a GPU, are 3.4 GB of it) and the tests' build about 4.5 GB more; pip holds the
# downloaded wheels until it has installed them all, so an install peaks about 3 GB above its end
# state. No pip cache: it would keep a second copy of every wheel (a CI run once ran out of disk
# here). Say so before starting rather than fail half-way with ENOSPC.
need_gb=14
free_gb=$(df -Pk . | awk 'NR==2 {printf "%d", $4 / 1048576}')
if [ ! -x .venv/bin/python ] && [ "$free_gb" -lt "$need_gb" ]; then
  echo "warning: ${free_gb} GB free on $(df -P . | awk 'NR==2 {print $6}'); a fresh test environment" \
    "and build need about ${need_gb} GB (venv 6.5 GB, install peak +3 GB, cargo build 4.5 GB)" >&2
fi
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
pip_install() { .venv/bin/python -m pip install -q --no-cache-dir "$@"; }
echo "== pip install -r scripts/requirements-test.txt"
pip_install --upgrade pip
# torch and its CUDA wheels first, alone: the downloads of one step are freed when it ends, so two
# steps lower the install's peak by about the size of the second one's wheels.
pip_install "$(grep -E '^torch==' scripts/requirements-test.txt)"
pip_install -r scripts/requirements-test.txt
# sim: libmujoco from the mujoco wheel, linked into .venv/mujoco-lib (MUJOCO_DYNAMIC_LINK_DIR).
scripts/setup-mujoco.sh
# runtime: LeRobot 0.4.4 as an overlay over .venv (scripts/requirements-lerobot04.txt says why).
want=$(sha256sum scripts/requirements-lerobot04.txt | cut -d' ' -f1)
if [ "$(cat .lerobot04/.installed 2>/dev/null)" != "$want" ]; then
  echo "== pip install --no-deps --target .lerobot04 -r scripts/requirements-lerobot04.txt"
  rm -rf .lerobot04
  .venv/bin/python -m pip install -q --no-cache-dir --no-deps --target .lerobot04 -r scripts/requirements-lerobot04.txt
  echo "$want" > .lerobot04/.installed
fi
