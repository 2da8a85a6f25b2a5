"""Shared fixtures: the command-line binary (the reference the package must agree with), the
bundled example data, and scratch directories."""
import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
DATA = EXAMPLES / "data"
CONFIG = EXAMPLES / "config.toml"


def _binary():
    env = os.environ.get("AUTOINTERVENE_BIN")
    if env:
        return pathlib.Path(env)
    for profile in ("debug", "release"):
        p = ROOT / "target" / profile / "autointervene"
        if p.exists():
            return p
    subprocess.run(["cargo", "build", "-q", "--bin", "autointervene"], cwd=ROOT, check=True)
    return ROOT / "target" / "debug" / "autointervene"


@pytest.fixture(scope="session")
def cli():
    """Runs the command line; returns its stdout (bytes)."""
    binary = _binary()

    def run(*args):
        r = subprocess.run([str(binary), "--log", "error", *map(str, args)], capture_output=True)
        assert r.returncode == 0, f"autointervene {' '.join(map(str, args))}: {r.stderr.decode()}"
        return r.stdout

    return run


@pytest.fixture(scope="session")
def example(tmp_path_factory, cli):
    """The README's replay example through the command line: memory, thresholds, events."""
    out = tmp_path_factory.mktemp("cli")
    mem = out / "example.aimem"
    thr = out / "thresholds.json"
    cli("memory", "build", "--config", CONFIG, "--out", mem, DATA / "demos")
    cli("calibrate", "--backend", "cpu", "--config", CONFIG, "--memory", mem, "--out", thr,
        DATA / "calibration")
    events = {}
    for rollout in ("nominal", "perturbed"):
        for start in ("policy", "operator"):
            lines = cli("replay", "--backend", "cpu", "--config", CONFIG, "--memory", mem,
                        "--thresholds", thr, "--start", start,
                        DATA / "rollouts" / f"{rollout}.safetensors")
            events[rollout, start] = lines.decode().splitlines()
    info = cli("memory", "info", "--json", mem)
    return {"memory": mem, "thresholds": thr, "events": events, "info": info}
