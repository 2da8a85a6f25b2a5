#!/usr/bin/env python3
"""usage: grasps.py ROLLOUT_DIR [ROLLOUT_DIR ...]

Where Potato Transfer rollouts fail, from their recordings (`sim eval` folders of MCAP files):
picks, handovers and successes by where the potato lies (its x in the episode's
`/episode/start` layout, in the four bands docs/results.md uses), and how each grasp closes.
A grasp's close is the first step whose gripper command drops below 0.055 (the grippers open at
0.062): the right gripper's first close after 1.5 s (the pick), the left gripper's first close
after the simulator's `pick` event (the handover). At that step it prints the median over
rollouts of the largest joint difference between the arm's command and its measured position
(rad; an arm that has arrived and stopped is at about 0.001, one still moving or blocked is
behind) and of the largest joint torque (N m), split by whether the grasp held (the `pick` /
`handover` world event followed).

State and action layout (docs/recording.md): action[0:6] left joints, [6] left gripper,
[7:13] right joints, [13] right gripper; state[0:7] and [7:14] the same measured, [14:28] torques."""
import glob, json, sys

import numpy as np
from mcap.reader import make_reader

BANDS = [(0.0, 0.325), (0.325, 0.34), (0.34, 0.355), (0.355, 1.0)]
CLOSED = 0.055


def load(path):
    steps, events, x = [], [], None
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["/step", "/world", "/episode/start",
                                                             "/episode/end"]):
            j = json.loads(m.data)
            if ch.topic == "/step":
                steps.append((j["time"], np.array(j["state"]), np.array(j["action"])))
            elif ch.topic == "/world":
                events.append(((j.get("detail") or {}).get("name") or j["kind"], j["time"]))
            elif ch.topic == "/episode/start":
                pot = j["setup"]["detail"]["scene"]["layout"]["potato"]
                x = pot[0] if isinstance(pot, list) else pot["x"]
            else:
                events.append((j["outcome"], None))
    return steps, events, x


def close_at(steps, after, gripper, joints, torques):
    for i in range(1, len(steps)):
        t, s, a = steps[i]
        if t > after and a[gripper] < CLOSED <= steps[i - 1][2][gripper]:
            return np.abs(a[joints] - s[joints]).max(), np.abs(s[torques]).max()
    return None


def main(dirs):
    for d in dirs:
        rows, grasps = [], {("pick", True): [], ("pick", False): [], ("handover", True): [],
                            ("handover", False): []}
        for p in sorted(glob.glob(f"{d}/*.mcap")):
            steps, events, x = load(p)
            names = {n for n, _ in events}
            rows.append((x, names))
            c = close_at(steps, 1.5, 13, slice(7, 13), slice(21, 27))
            if c:
                grasps["pick", "pick" in names].append(c)
            if "pick" in names:
                t_pick = next(t for n, t in events if n == "pick")
                c = close_at(steps, t_pick, 6, slice(0, 6), slice(14, 20))
                if c:
                    grasps["handover", "handover" in names].append(c)
        print(f"{d}: {len(rows)} rollouts")
        for lo, hi in BANDS:
            r = [n for x, n in rows if lo <= x < hi]
            print(f"  potato x in [{lo:.3f}, {hi:.3f}): {len(r):3d} rollouts, "
                  f"{sum('pick' in n for n in r):3d} picked, "
                  f"{sum('handover' in n for n in r):3d} handed over, "
                  f"{sum('success' in n for n in r):3d} succeeded")
        for (grasp, held), v in grasps.items():
            if v:
                lag, torque = np.median(np.array(v), axis=0)
                print(f"  {grasp} {'held' if held else 'failed'}: {len(v)} closes, command - arm "
                      f"{lag:.3f} rad, torque {torque:.2f} N m (medians)")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
