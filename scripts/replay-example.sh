#!/usr/bin/env bash
# A second example, on the bundled example data: build a visual-action memory from demonstrations,
# calibrate per-mode thresholds on held-out demonstrations, and replay two recorded rollouts
# through the monitor (a nominal one, and one where the scene is perturbed mid-task so the
# policy must hand control to the operator and get it back).
#
#   scripts/replay-example.sh  (writes into out/; the main job, on the simulator, is scripts/demo.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
# The binary includes the simulator, which links libmujoco (from the mujoco wheel, into .venv).
scripts/setup-mujoco.sh
cargo build --release -q -p autointervene
bin=target/release/autointervene
data=examples/data
mkdir -p out

"$bin" memory build --config examples/config.toml --out out/example.aimem "$data/demos"
"$bin" memory info out/example.aimem
"$bin" calibrate --config examples/config.toml --memory out/example.aimem \
  --out out/thresholds.json "$data/calibration"
echo "thresholds (out/thresholds.json):"
cat out/thresholds.json

for rollout in nominal perturbed; do
  "$bin" replay --config examples/config.toml --memory out/example.aimem \
    --thresholds out/thresholds.json --start policy "$data/rollouts/$rollout.safetensors" \
    > "out/$rollout.jsonl"
  python3 - "out/$rollout.jsonl" <<'PY'
import json, sys
events = [json.loads(line) for line in open(sys.argv[1])]
switches = [(e["frame"], e["authority"]) for prev, e in zip([None] + events, events)
            if prev is not None and prev["authority"] != e["authority"]]
op = sum(1 for e in events if e["mode"] == "operator")
print(f"{sys.argv[1]}: {len(events)} evaluations, {op} under operator control")
for frame, who in switches:
    print(f"  frame {frame}: control -> {who}")
if not switches:
    print("  the policy kept control throughout")
PY
done
