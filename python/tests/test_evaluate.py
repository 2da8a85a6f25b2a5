"""autointervene.evaluate (the wheel's `sim` feature) against the command line's `sim eval`: the
same episodes of the same package, memory and thresholds give the same results and summary.
The setup is the command line's own simulator test's (cli/tests/cli/simulator.rs): a package
made by sim/tests/sim_package.py, one demonstration and one calibration episode of seed 5 at
48x36, a 3 s time limit."""
import json
import pathlib
import subprocess
import sys

import pytest

import autointervene

ROOT = pathlib.Path(__file__).resolve().parents[2]
ENGINE = "[monitor]\nviews = 3\nchunk_steps = 8\n"


@pytest.fixture(scope="module")
def deployment(tmp_path_factory, cli):
    work = tmp_path_factory.mktemp("sim")
    pkg = work / "pkg"
    subprocess.run([sys.executable, str(ROOT / "sim" / "tests" / "sim_package.py"), str(pkg)],
                   check=True)
    demos = work / "demos"
    cli("sim", "demos", "--task", "transfer", "--seed", "5", "--episodes", "1", "--width", "48",
        "--height", "36", "--calibration", "1", "--out", demos)
    engine = work / "engine.toml"
    engine.write_text(ENGINE)
    mem, th = work / "m.aimem", work / "thresholds.json"
    cli("memory", "build", "--config", engine, "--policy", pkg, "--out", mem, demos / "train")
    cli("calibrate", "--backend", "cpu", "--config", engine, "--policy", pkg, "--memory", mem,
        "--out", th, demos / "calibration")
    cfg = work / "eval.toml"
    cfg.write_text(ENGINE + "[runtime]\ntime_limit_s = 3.0\n")
    return {"work": work, "pkg": pkg, "mem": mem, "th": th, "cfg": cfg}


def _comparable(path):
    """episodes.jsonl or summary.json without wall-clock times, recordings by file name."""
    text = path.read_text()
    rows = [json.loads(l) for l in text.splitlines()] if path.suffix == ".jsonl" else [json.loads(text)]
    rows.sort(key=lambda r: r.get("episode", -1))
    for r in rows:
        r.pop("wall_s", None)
        if "recording" in r:
            r["recording"] = pathlib.Path(r["recording"]).name
    return rows


def test_evaluate_is_the_command_lines_evaluation(deployment, cli):
    d = deployment
    common = dict(episodes=3, seed=5, perturbation="random", monitor="autointervene",
                  width=48, height=36)
    cli_out, py_out = d["work"] / "cli", d["work"] / "py"
    cli("sim", "eval", "--task", "transfer", "--seed", "5", "--episodes", "3", "--perturbation",
        "random", "--width", "48", "--height", "36", "--monitor", "autointervene", "--policy",
        d["pkg"], "--memory", d["mem"], "--thresholds", d["th"], "--config", d["cfg"], "--out",
        cli_out)
    summary = autointervene.evaluate("transfer", d["pkg"], d["mem"], d["th"], d["cfg"], py_out,
                                     jobs=2, **common)
    assert summary["success"]["episodes"] == 3
    assert summary["episodes"] == [200000, 200002]
    assert _comparable(py_out / "episodes.jsonl") == _comparable(cli_out / "episodes.jsonl")
    assert _comparable(py_out / "summary.json") == _comparable(cli_out / "summary.json")
    summary.pop("wall_s")
    assert [summary] == _comparable(py_out / "summary.json")
    # Resumable: the same call again runs nothing and returns the same summary.
    again = autointervene.evaluate("transfer", d["pkg"], d["mem"], d["th"], d["cfg"], py_out,
                                   **common)
    again.pop("wall_s")
    assert again == summary


@pytest.mark.parametrize("arg, value, words", [
    ("task", "juggling", "unknown task"),
    ("perturbation", "earthquake", "unknown perturbation"),
    ("monitor", "oracle", "unknown monitor"),
    ("episodes", 0, "at least 1"),
])
def test_bad_arguments_are_value_errors_naming_them(deployment, arg, value, words):
    d = deployment
    kwargs = dict(task="transfer", episodes=1, width=48, height=36)
    kwargs[arg] = value
    task = kwargs.pop("task")
    with pytest.raises(ValueError, match=f"`{arg}`.*{words}"):
        autointervene.evaluate(task, d["pkg"], d["mem"], d["th"], d["cfg"],
                               d["work"] / f"bad-{arg}", **kwargs)
