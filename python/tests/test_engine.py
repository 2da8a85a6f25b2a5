"""The package gives exactly the command line's memory, thresholds and events on the bundled
example data (the command line is the reference: SPEC section 9's contract), through every
way in: files, directories, numpy arrays, the replay function and a hand-written loop over
Monitor.evaluate on SPEC section 6's schedule."""
import json

import numpy as np
import pytest
from safetensors.numpy import load_file

import autointervene as ai
from conftest import CONFIG, DATA


def test_memory_from_files_matches_memory_info(example, tmp_path):
    mem = ai.Memory.build(DATA / "demos", ai.Config.load(CONFIG), out=tmp_path / "m.aimem")
    cli_info = json.loads(example["info"])
    assert mem.info() == cli_info
    # The file written by the package is the command line's, byte for byte.
    assert (tmp_path / "m.aimem").read_bytes() == example["memory"].read_bytes()
    opened = ai.Memory.open(example["memory"])
    assert opened.info() == cli_info
    assert len(opened) == cli_info["entries"]
    assert opened.trajectories == [f"demo_{i:03d}" for i in range(12)]
    assert (opened.views, opened.chunk_steps, opened.action_dim) == (3, 40, 14)
    np.testing.assert_array_equal(opened.sigma, np.array(cli_info["sigma"]))


def _arrays(path):
    """A trajectory file read by the safetensors package, handed over as numpy arrays."""
    from safetensors import safe_open
    t = load_file(str(path))
    with safe_open(str(path), "np") as f:
        meta = f.metadata() or {}
    success = {"true": True, "false": False}.get(meta.get("success"))
    return ai.Trajectory(t["embeddings"], t.get("actions"), t.get("proposals"), name=path.stem,
                         task=meta.get("task"), source=meta.get("source"), success=success)


def test_memory_from_numpy_arrays_matches_files(example):
    demos = sorted((DATA / "demos").glob("*.safetensors"))
    mem = ai.Memory.build([_arrays(p) for p in demos], str(CONFIG))
    assert mem.info() == json.loads(example["info"])


def test_calibrate_gives_the_command_lines_thresholds(example):
    thr = ai.calibrate(example["memory"], CONFIG, DATA / "calibration", backend="cpu")
    assert thr.to_json() == example["thresholds"].read_text()
    assert thr == ai.Thresholds.load(example["thresholds"])
    # The same from arrays.
    cals = sorted((DATA / "calibration").glob("*.safetensors"))
    thr2 = ai.calibrate(ai.Memory.open(example["memory"]), ai.Config.load(CONFIG),
                        [_arrays(p) for p in cals], backend="cpu")
    assert thr2 == thr
    d = thr.to_dict()
    assert set(d) == {"policy", "operator"}
    assert d["policy"]["samples"] > 0 and d["operator"]["samples"] > 0


@pytest.mark.parametrize("rollout", ["nominal", "perturbed"])
@pytest.mark.parametrize("start", ["policy", "operator"])
def test_replay_gives_the_command_lines_events(example, rollout, start):
    events = ai.replay(example["memory"], CONFIG, example["thresholds"],
                       DATA / "rollouts" / f"{rollout}.safetensors", start=start, backend="cpu")
    assert [e.to_json() for e in events] == example["events"][rollout, start]


def test_a_memory_with_the_compact_tier_replays_the_same_events(example, tmp_path):
    """The int8 tier changes what a pruned search reads, never what it finds: the command
    line's events of the memory without it, from both starts, and its file matches the command
    line's `memory build --compact-tier`."""
    mem = ai.Memory.build(DATA / "demos", CONFIG, compact_tier=True, out=tmp_path / "c.aimem")
    info = mem.info()
    assert info["compact"] is True
    assert json.loads(example["info"])["compact"] is False
    assert info["bytes"] > json.loads(example["info"])["bytes"]
    for rollout in ("nominal", "perturbed"):
        for start in ("policy", "operator"):
            events = ai.replay(tmp_path / "c.aimem", CONFIG, example["thresholds"],
                               DATA / "rollouts" / f"{rollout}.safetensors", start=start,
                               backend="cpu")
            assert [e.to_json() for e in events] == example["events"][rollout, start]


def _schedule_loop(monitor, traj, config, start):
    """SPEC section 6 by hand: evaluate at the warm-up step (policy start) or 0, then every
    stride of the authority after each decision."""
    sched = config.to_dict()["schedule"]
    hz = sched["policy_action_hz"]
    stride = {"policy": round(hz / sched["policy_eval_hz"]),
              "operator": round(hz / sched["operator_eval_hz"])}
    monitor.reset(start)
    t = round(sched["warmup_s"] * hz) if start == "policy" else 0
    out = []
    emb, props = traj["embeddings"], traj["proposals"]
    while t < emb.shape[0]:
        e = monitor.evaluate(emb[t], props[t], t)
        out.append(e)
        assert e.authority == monitor.authority
        t += stride[e.authority]
    return out


@pytest.mark.parametrize("rollout", ["nominal", "perturbed"])
def test_monitor_evaluate_on_the_schedule_gives_the_same_events(example, rollout):
    config = ai.Config.load(CONFIG)
    monitor = ai.Monitor(ai.Memory.open(example["memory"]), config,
                         ai.Thresholds.load(example["thresholds"]), backend="cpu")
    traj = load_file(str(DATA / "rollouts" / f"{rollout}.safetensors"))
    for start in ("policy", "operator"):
        got = [e.to_json() for e in _schedule_loop(monitor, traj, config, start)]
        assert got == example["events"][rollout, start]
    # float64 and strided inputs give the same decisions as float32 contiguous ones.
    emb64 = traj["embeddings"].astype(np.float64)
    monitor.reset("policy")
    a = monitor.evaluate(traj["embeddings"][30], traj["proposals"][30], 30)
    monitor.reset("policy")
    wide = np.zeros((3, 2 * emb64.shape[2]))
    wide[:, ::2] = emb64[30]
    b = monitor.evaluate(wide[:, ::2], np.asfortranarray(traj["proposals"][30]), 30)
    assert a.to_json() == b.to_json()


def test_the_perturbed_rollout_hands_over_and_back(example):
    """What the example is about, read from the events: the nominal rollout stays with the
    policy; the perturbed one is cut in to the operator and handed back."""
    events = ai.replay(example["memory"], CONFIG, example["thresholds"],
                       DATA / "rollouts" / "perturbed.safetensors", backend="cpu")
    switches = [e.authority for e in events if e.switched]
    assert switches[:2] == ["operator", "policy"]
    nominal = ai.replay(example["memory"], CONFIG, example["thresholds"],
                        DATA / "rollouts" / "nominal.safetensors", backend="cpu")
    assert not any(e.switched for e in nominal)
    e = events[0]
    d = e.to_dict()
    assert d["frame"] == e.frame == 30
    assert d["references"] == [list(r) for r in e.references]
    assert e.mode == "policy" and e.reason in ("accepted", "rejected")


def test_forced_authority_and_switching_off(example):
    monitor = ai.Monitor(example["memory"], CONFIG, example["thresholds"], backend="cpu")
    traj = load_file(str(DATA / "rollouts" / "perturbed.safetensors"))
    assert monitor.authority == "policy"
    monitor.force_authority("operator")
    assert monitor.authority == "operator"
    e = monitor.evaluate(traj["embeddings"][0], traj["proposals"][0], 0)
    assert e.mode == "operator"
    monitor.set_switching(False)
    monitor.reset("policy")
    for t in range(30, traj["embeddings"].shape[0], 6):
        assert monitor.evaluate(traj["embeddings"][t], traj["proposals"][t], t).authority == "policy"


def test_append_adds_entries_and_keeps_order(example, tmp_path):
    base = ai.Memory.build(sorted((DATA / "demos").glob("*.safetensors"))[:6], CONFIG)
    grown = base.append(sorted((DATA / "demos").glob("*.safetensors"))[6:], out=tmp_path / "g.aimem")
    assert grown.info() == json.loads(example["info"])
    assert len(base) < len(grown)
    assert ai.Memory.open(tmp_path / "g.aimem").info() == grown.info()


def test_thresholds_round_trip(tmp_path):
    t = ai.Thresholds(0.9, 2.5, 0.8, 3.0)
    assert t.policy == {"visual_support": 0.9, "action_risk": 2.5, "samples": 0}
    t.save(tmp_path / "t.json")
    assert ai.Thresholds.load(tmp_path / "t.json") == t
    assert ai.Thresholds.parse(t.to_json()) == t


def test_trajectory_save_is_read_by_the_command_line(tmp_path, cli):
    rng = np.random.default_rng(0)
    t = ai.Trajectory(rng.normal(size=(50, 3, 8)).astype(np.float32),
                      rng.normal(size=(50, 14)).astype(np.float32), name="x", task="t1",
                      source="demo", success=True)
    t.save(tmp_path / "x.safetensors")
    cfg = tmp_path / "c.toml"
    cfg.write_text(CONFIG.read_text().replace("chunk_steps = 40", "chunk_steps = 10"))
    cli("memory", "build", "--config", cfg, "--out", tmp_path / "x.aimem", tmp_path / "x.safetensors")
    info = ai.Memory.open(tmp_path / "x.aimem").info()
    assert info["entries"] == 41 and info["tasks"] == [["t1", 41]]
    back = ai.Trajectory.load(tmp_path / "x.safetensors")
    np.testing.assert_array_equal(back.embeddings, t.embeddings)
    assert back.task == "t1" and back.steps == 50


def test_task_restriction(tmp_path):
    rng = np.random.default_rng(1)
    mk = lambda task, n: ai.Trajectory(rng.normal(size=(60, 3, 8)), rng.normal(size=(60, 14)),
                                       name=n, task=task)
    cfg = ai.Config.parse(CONFIG.read_text().replace("chunk_steps = 40", "chunk_steps = 10"))
    mem = ai.Memory.build([mk("a", "a0"), mk("b", "b0")], cfg)
    monitor = ai.Monitor(mem, cfg, ai.Thresholds(0.0, 1e9, 0.0, 1e9), backend="cpu", task="b",
                         start="operator")
    e = monitor.evaluate(rng.normal(size=(3, 8)), rng.normal(size=(10, 14)), 0)
    assert e.references and all(name == "b0" for name, _ in e.references)
    with pytest.raises(ai.AutoInterveneError, match="task \"c\" has no entries"):
        ai.Monitor(mem, cfg, None, backend="cpu", task="c")
