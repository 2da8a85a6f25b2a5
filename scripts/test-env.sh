# Sourced by scripts/test.sh (and handy in a shell): points the build and the tests at the
# Python venv made by scripts/setup-test-env.sh.
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
export AUTOINTERVENE_PYTHON="$root/.venv/bin/python"
export PATH="$root/.venv/bin:$PATH"
