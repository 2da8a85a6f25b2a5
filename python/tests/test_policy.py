"""Policy.load / propose / embed / reset on a package made by sim/tests/sim_package.py (an
ACT-style ONNX network), checked against onnxruntime's Python API running the same network
on the same preprocessed inputs (an independent peer), and every observation error."""
import os
import subprocess
import sys

import numpy as np
import pytest

import autointervene as ai
from conftest import ROOT

pytestmark = pytest.mark.skipif(not os.environ.get("ORT_DYLIB_PATH"),
                                reason="ORT_DYLIB_PATH is not set (source scripts/test-env.sh)")

MEAN = np.array([0.485, 0.456, 0.406], np.float32)[:, None, None]
STD = np.array([0.229, 0.224, 0.225], np.float32)[:, None, None]


@pytest.fixture(scope="module")
def package(tmp_path_factory):
    out = tmp_path_factory.mktemp("pkg")
    subprocess.run([sys.executable, str(ROOT / "sim" / "tests" / "sim_package.py"), str(out)],
                   check=True)
    return out


def _observation(seed):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, size=(3, 3, 36, 48), dtype=np.uint8)
    state = rng.normal(scale=0.3, size=28).astype(np.float32)
    return images, state


def _reference(package, images, state):
    import onnxruntime as ort
    sess = ort.InferenceSession(str(package / "act.onnx"), providers=["CPUExecutionProvider"])
    x = ((images.astype(np.float32) / 255.0 - MEAN) / STD)[None]
    action, emb = sess.run(["action", "embeddings"],
                           {"observation.images": x, "observation.state": state[None]})
    return emb[0], action[0]


def test_propose_matches_onnxruntime(package):
    policy = ai.Policy.load(package, threads=1)
    assert policy.cameras == ["overhead", "left_wrist", "right_wrist"]
    assert (policy.embedding_dim, policy.horizon, policy.action_dim) == (8, 24, 14)
    assert policy.image_size == (36, 48)
    for seed in range(3):
        images, state = _observation(seed)
        emb, chunk = policy.propose(images, state)
        ref_emb, ref_chunk = _reference(package, images, state)
        assert emb.shape == (3, 8) and chunk.shape == (24, 14)
        assert emb.dtype == np.float32 and chunk.dtype == np.float32
        np.testing.assert_allclose(emb, ref_emb, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(chunk, ref_chunk, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(policy.embed(images, state), ref_emb, rtol=1e-4, atol=1e-5)
    # Float images on [0, 1] are the same observation.
    images, state = _observation(7)
    a = policy.propose(images, state)[1]
    b = policy.propose(images.astype(np.float32) / 255.0, state.astype(np.float64))[1]
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    policy.reset()
    policy.reseed(3)


def test_a_policy_proposal_goes_straight_into_a_monitor(package, tmp_path):
    """The round trip a Python rollout loop makes: the package's embeddings and chunk are a
    query of a memory built from the same package's outputs."""
    policy = ai.Policy.load(package, threads=1)
    steps = 60
    emb = np.zeros((steps, 3, 8), np.float32)
    act = np.zeros((steps, 14), np.float32)
    for t in range(steps):
        images, state = _observation(100 + t)
        e, c = policy.propose(images, state)
        emb[t], act[t] = e, c[0]
    cfg = ai.Config.parse("[monitor]\nviews = 3\nchunk_steps = 24\nk = 4\nj = 1\nb = 40\nm = 2\n")
    mem = ai.Memory.build(ai.Trajectory(emb, act, name="d0"), cfg)
    monitor = ai.Monitor(mem, cfg, ai.Thresholds(0.0, 1e9, 0.0, 1e9), backend="cpu")
    images, state = _observation(130)
    e, chunk = policy.propose(images, state)
    ev = monitor.evaluate(e, chunk, 30)
    assert ev.accepted and ev.authority == "policy"
    # The memory holds this very observation's embeddings at u = 30: similarity 1.
    assert ("d0", 30) in ev.references or ev.visual_support > 0.99


@pytest.mark.parametrize(
    "images, state, arg, words",
    [
        (np.zeros((2, 3, 36, 48), np.uint8), np.zeros(28), "images", "C = 3"),
        (np.zeros((3, 36, 48, 3), np.uint8), np.zeros(28), "images", "transpose(0, 3, 1, 2)"),
        (np.zeros((3, 3, 36), np.uint8), np.zeros(28), "images", "got [3, 3, 36]"),
        (np.full((3, 3, 36, 48), 2.0, np.float32), np.zeros(28), "images", "[0, 1]"),
        (np.full((3, 3, 36, 48), np.nan, np.float32), np.zeros(28), "images", "index [0, 0, 0, 0]"),
        (np.zeros((3, 3, 36, 48), np.int16), np.zeros(28), "images", "got dtype"),
        (np.zeros((3, 3, 36, 48), np.uint8), np.zeros(14), "state", "[28]"),
        (np.zeros((3, 3, 36, 48), np.uint8), np.zeros((1, 28)), "state", "1 dimensions"),
        (np.zeros((3, 3, 36, 48), np.uint8), np.full(28, np.inf), "state", "index [0]"),
    ],
)
def test_bad_observations_are_value_errors(package, images, state, arg, words):
    policy = ai.Policy.load(package, threads=1)
    with pytest.raises(ValueError) as e:
        policy.propose(images, state)
    assert f"`{arg}`" in str(e.value) and words in str(e.value), str(e.value)


def test_wrong_image_size_is_the_adapters_error(package):
    policy = ai.Policy.load(package, threads=1)
    with pytest.raises(ai.AutoInterveneError, match="resize"):
        policy.propose(np.zeros((3, 3, 30, 40), np.uint8), np.zeros(28, np.float32))


def test_load_errors(package, tmp_path):
    with pytest.raises(ai.AutoInterveneError, match="/nonexistent/pkg"):
        ai.Policy.load("/nonexistent/pkg")
    with pytest.raises(ValueError, match="`runtime`"):
        ai.Policy.load(package, runtime="jax")
    with pytest.raises(ValueError, match="`device`"):
        ai.Policy.load(package, device="tpu")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "policy.toml").write_text((package / "policy.toml").read_text().replace("dim = 8", "dim = 9"))
    (broken / "act.onnx").write_bytes((package / "act.onnx").read_bytes())
    with pytest.raises(ai.AutoInterveneError, match="embedding"):
        ai.Policy.load(broken)
