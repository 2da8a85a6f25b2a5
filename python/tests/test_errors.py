"""Every error path: wrong dtype, rank, shape, NaN or infinity is a ValueError naming the
argument; engine errors (files, configs, memories, thresholds, packages) are
AutoInterveneError with the command line's message; nothing crashes the interpreter."""
import numpy as np
import pytest

import autointervene as ai
from conftest import CONFIG, DATA


@pytest.fixture(scope="module")
def monitor(example):
    return ai.Monitor(example["memory"], CONFIG, example["thresholds"], backend="cpu")


EMB = np.ones((3, 64), np.float32)
CHUNK = np.zeros((40, 14), np.float32)


def test_memory_shape_is_what_the_tests_assume(monitor):
    assert (monitor.memory.views, monitor.memory.dim) == (3, 64)


@pytest.mark.parametrize(
    "emb, chunk, arg, words",
    [
        (EMB.astype(np.int64), CHUNK, "embeddings", "float array"),
        (EMB.astype(bool), CHUNK, "embeddings", "got dtype"),
        (EMB[0], CHUNK, "embeddings", "expected 2 dimensions"),
        (EMB[:2], CHUNK, "embeddings", "[C, D] = [3, 64]"),
        (np.ones((3, 63), np.float32), CHUNK, "embeddings", "got [3, 63]"),
        (np.ones((3, 0), np.float32), CHUNK, "embeddings", "empty shape"),
        (EMB, CHUNK[:39], "chunk", "H >= H_r = 40"),
        (EMB, np.zeros((40, 7), np.float32), "chunk", "A = 14"),
        (EMB, CHUNK[None], "chunk", "expected 2 dimensions"),
        (EMB, "not an array", "chunk", "expected 2 dimensions"),
        (EMB, [[object()] * 14] * 40, "chunk", "got dtype"),
    ],
)
def test_bad_arrays_are_value_errors_naming_the_argument(monitor, emb, chunk, arg, words):
    with pytest.raises(ValueError) as e:
        monitor.evaluate(emb, chunk, 30)
    assert f"`{arg}`" in str(e.value) and words in str(e.value), str(e.value)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_name_their_index(monitor, bad):
    emb = EMB.copy()
    emb[2, 5] = bad
    with pytest.raises(ValueError, match=r"`embeddings`: holds .* at index \[2, 5\]"):
        monitor.evaluate(emb, CHUNK, 30)
    chunk = CHUNK.copy()
    chunk[39, 13] = bad  # anywhere in the chunk, not only the compared prefix
    with pytest.raises(ValueError, match=r"`chunk`: holds .* at index \[39, 13\]"):
        monitor.evaluate(EMB, chunk, 30)
    big = np.zeros((50, 14), np.float32)
    big[45, 0] = bad
    with pytest.raises(ValueError, match=r"\[45, 0\]"):
        monitor.evaluate(EMB, big, 30)
    # float64 NaN is caught too (before the cast).
    with pytest.raises(ValueError, match="`embeddings`"):
        monitor.evaluate(np.where(emb == 1, 1.0, bad), CHUNK, 30)


def test_a_zero_view_vector_is_an_engine_error(monitor):
    emb = EMB.copy()
    emb[1] = 0
    with pytest.raises(ai.AutoInterveneError, match="zero"):
        monitor.evaluate(emb, CHUNK, 30)


def test_the_monitor_still_works_after_refusals(monitor, example):
    from safetensors.numpy import load_file
    t = load_file(str(DATA / "rollouts" / "nominal.safetensors"))
    monitor.reset("policy")
    e = monitor.evaluate(t["embeddings"][30], t["proposals"][30], 30)
    assert e.visual_support is not None


@pytest.mark.parametrize(
    "call, exc, words",
    [
        (lambda: ai.Config.load("/nonexistent/c.toml"), ai.AutoInterveneError, "/nonexistent/c.toml"),
        (lambda: ai.Config.parse("[monitor]\nk = 0\n"), ai.AutoInterveneError, "k"),
        (lambda: ai.Config.parse("[monitor]\nbogus = 1\n"), ai.AutoInterveneError, "bogus"),
        (lambda: ai.Memory.open("/nonexistent/m.aimem"), ai.AutoInterveneError, "/nonexistent/m.aimem"),
        (lambda: ai.Memory.open(CONFIG), ai.AutoInterveneError, str(CONFIG)),
        (lambda: ai.Memory.open(DATA), ai.AutoInterveneError, "not a regular file"),
        (lambda: ai.Thresholds.load(CONFIG), ai.AutoInterveneError, str(CONFIG)),
        (lambda: ai.Thresholds.parse('{"policy": 1}', "t.json"), ai.AutoInterveneError, "t.json"),
        (lambda: ai.Thresholds(float("nan"), 1, 1, 1), ValueError, "policy_visual_support"),
        (lambda: ai.Memory.build([], CONFIG), ValueError, "no trajectories"),
        (lambda: ai.Memory.build([42], CONFIG), ValueError, "got int"),
        (lambda: ai.Memory.build(DATA / "demos", 42), ValueError, "`config`"),
        (lambda: ai.Memory.build(DATA / "demos", CONFIG, dtype="f8"), ValueError, "`dtype`"),
        (lambda: ai.Memory.build("/nonexistent/dir", CONFIG), ai.AutoInterveneError, "/nonexistent/dir"),
        (lambda: ai.Memory.build(DATA / "rollouts" / "nominal.safetensors",
                                 ai.Config.parse(CONFIG.read_text().replace("views = 3", "views = 2"))),
         ai.AutoInterveneError, "monitor.views = 2"),
        (lambda: ai.Trajectory(np.ones((5, 3, 8)), np.ones((4, 14))), ValueError, "T = 4"),
        (lambda: ai.Trajectory(np.ones((5, 3, 8))), ValueError, "needs `actions`"),
        (lambda: ai.Trajectory(np.ones((5, 3, 8)), np.ones((5, 14)), np.ones((5, 40, 7))),
         ValueError, "A = 7"),
        (lambda: ai.Trajectory(np.ones((5, 3, 8)), np.ones((5, 14)), source="robot"), ValueError, "`source`"),
        (lambda: ai.Trajectory(np.zeros((5, 3, 8)), np.ones((5, 14))), ai.AutoInterveneError, "zero"),
        (lambda: ai.Trajectory.load(DATA / "demos" / "demo_000.safetensors", role="query", chunk_steps=40),
         ai.AutoInterveneError, "proposals"),
    ],
)
def test_engine_and_argument_errors(call, exc, words):
    with pytest.raises(exc) as e:
        call()
    assert words in str(e.value), str(e.value)


def test_monitor_construction_errors(example):
    with pytest.raises(ValueError, match="`backend`"):
        ai.Monitor(example["memory"], CONFIG, backend="tpu")
    with pytest.raises(ValueError, match="`start`"):
        ai.Monitor(example["memory"], CONFIG, start="robot")
    with pytest.raises(ValueError, match="`thresholds`"):
        ai.Monitor(example["memory"], CONFIG, 3)
    with pytest.raises(ValueError, match="`memory`"):
        ai.Monitor(3, CONFIG)
    other = ai.Config.parse(CONFIG.read_text().replace("chunk_steps = 40", "chunk_steps = 30"))
    with pytest.raises(ai.AutoInterveneError, match="H_r"):
        ai.Monitor(example["memory"], other)
    m = ai.Monitor(example["memory"], CONFIG, backend="cpu")
    with pytest.raises(ValueError, match="`mode`"):
        m.force_authority("nobody")


def test_calibrate_and_replay_errors(example):
    with pytest.raises(ai.AutoInterveneError, match="proposals"):
        ai.calibrate(example["memory"], CONFIG, DATA / "demos" / "demo_000.safetensors", backend="cpu")
    with pytest.raises(ai.AutoInterveneError, match="/nonexistent"):
        ai.replay(example["memory"], CONFIG, "/nonexistent/t.json",
                  DATA / "rollouts" / "nominal.safetensors")
    with pytest.raises(ValueError, match="one trajectory"):
        ai.replay(example["memory"], CONFIG, example["thresholds"],
                  [DATA / "rollouts" / "nominal.safetensors"] * 2)


def test_errors_match_the_command_lines(cli, tmp_path):
    """The exception message is the command line's error line (without `error: `)."""
    import subprocess
    from conftest import _binary
    bad = tmp_path / "bad.toml"
    bad.write_text("[monitor]\nviews = 0\n")
    r = subprocess.run([str(_binary()), "--log", "error", "memory", "build", "--config", str(bad),
                        "--out", str(tmp_path / "m"), str(DATA / "demos")], capture_output=True)
    assert r.returncode != 0
    line = r.stderr.decode().strip().splitlines()[-1]
    with pytest.raises(ai.AutoInterveneError) as e:
        ai.Config.load(bad)
    assert line == f"error: {e.value}"
