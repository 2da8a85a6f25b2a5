#!/usr/bin/env python3
"""usage: support_probe.py [--after S] [--by-outcome] ROLLOUT_DIR_OR_FILE...

Does the calibrated monitor see a perturbation? Reads unassisted rollouts (`sim eval
--monitor none`: the monitor scores every evaluation, nobody takes over) with the PyPI `mcap`
reader alone and counts, per perturbation, the policy-mode evaluations whose visual support
`s` is below the recorded threshold `theta_s^pol` ("support rejects") and those the monitor
would not accept at all (support or smoothed risk). For perturbed episodes only the
evaluations from S seconds (default 0.5) after the recorded `/world` perturbation event count;
for nominal episodes every evaluation (a perturbation that never fired, such as a box shift
due after a handover the policy never made, counts as nominal). `--by-outcome` splits every
group by the episode's outcome. Prints one JSON object."""
import json
import os
import sys
from collections import defaultdict

from mcap.reader import make_reader


def rollout(path):
    kind, t_pert, success, evals = "none", None, None, []
    with open(path, "rb") as f:
        for _schema, ch, msg in make_reader(f).iter_messages(
                topics=["/world", "/evaluation", "/episode/start", "/episode/end"]):
            d = json.loads(msg.data)
            if ch.topic == "/world" and d.get("kind") == "perturbation" and t_pert is None:
                kind, t_pert = d["detail"]["kind"], d["time"]
            elif ch.topic == "/episode/end":
                success = d["outcome"] == "success"
            elif ch.topic == "/evaluation" and d["mode"] == "policy" and d["visual_support"] is not None:
                evals.append((d["time"], d["visual_support"], d["threshold_support"], d["accepted"]))
    return kind, t_pert, success, evals


def main():
    args = sys.argv[1:]
    after, split = 0.5, False
    while args[:1] in (["--after"], ["--by-outcome"]):
        if args[0] == "--after":
            after, args = float(args[1]), args[2:]
        else:
            split, args = True, args[1:]
    if not args:
        sys.exit(__doc__)
    paths = []
    for a in args:
        if os.path.isdir(a):
            paths += sorted(os.path.join(a, n) for n in os.listdir(a) if n.endswith(".mcap"))
        else:
            paths.append(a)
    acc = defaultdict(lambda: {"episodes": 0, "successes": 0, "evaluations": 0,
                               "support_rejects": 0, "not_accepted": 0, "supports": []})
    for p in paths:
        kind, t0, success, evals = rollout(p)
        if split:
            kind = f"{kind} ({'success' if success else 'failure'})"
        a = acc[kind]
        a["episodes"] += 1
        a["successes"] += bool(success)
        for t, s, th, ok in evals:
            if t0 is not None and t < t0 + after:
                continue
            a["evaluations"] += 1
            a["support_rejects"] += s < th
            a["not_accepted"] += not ok
            a["supports"].append(s)
    out = {}
    for k, a in sorted(acc.items()):
        n = max(1, a["evaluations"])
        sup = sorted(a.pop("supports"))
        a["support_reject_share"] = a["support_rejects"] / n
        a["not_accepted_share"] = a["not_accepted"] / n
        a["median_support"] = sup[len(sup) // 2] if sup else None
        out[k] = a
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
