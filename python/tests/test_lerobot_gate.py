"""examples/python/lerobot_gate.py end to end: a randomly initialised LeRobot ACT in a rollout
loop where the monitor decides. The scene is perturbed at step 70: the monitor must cut in to
the operator after it (L_pol = 2 rejected evaluations, 6 steps apart), and hand control back
once the operator has restored the scene (30 operator steps later)."""
import re
import subprocess
import sys

import pytest

from conftest import ROOT

pytest.importorskip("lerobot")


def test_the_gate_cuts_in_after_the_perturbation_and_hands_back():
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "python" / "lerobot_gate.py")],
                       capture_output=True, text=True, timeout=900)
    print(r.stdout[-3000:])
    assert r.returncode == 0, r.stderr
    assert "51.6 M parameters" in r.stdout  # LeRobot's ACT (ResNet-18 backbone), not a stand-in
    m = re.search(r"switches: step (\d+) -> operator, step (\d+) -> policy", r.stdout)
    assert m, r.stdout[-2000:]
    cut_in, cut_out = int(m.group(1)), int(m.group(2))
    assert 70 < cut_in <= 90, cut_in           # the second rejected evaluation after step 70
    assert cut_out > cut_in + 30, (cut_in, cut_out)  # not before the operator restored the scene
    lines = [l for l in r.stdout.splitlines() if l.startswith("step ")]
    # Every evaluation before the perturbation was accepted by the policy.
    before = [l for l in lines if int(l.split()[1]) < 70]
    assert before and all("accepted" in l and l.endswith("-> policy") for l in before), before
    # Under the operator, evaluations come every step (30 Hz background proposals).
    op = [int(l.split()[1]) for l in lines if l.split()[2] == "operator"]
    assert op == list(range(op[0], op[0] + len(op)))
