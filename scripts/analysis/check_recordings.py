#!/usr/bin/env python3
"""Checks recordings against docs/recording.md and SPEC.md sections 5-6, reading them with the
PyPI `mcap` package alone (no project code): what a reader of the files may rely on.

    check_recordings.py [--min-files N] DIR_OR_FILE...

Walks every `.mcap` under the given folders (temporary `.aitmp` files are not recordings) and
checks each one:

* `/episode/start` is the first message in write order and in log time, `/episode/end` the last;
  no message is stamped outside [start, end].
* `/authority`: the first is `episode_start`, at the start's time, to the start's authority; each
  later one changes who is in control (one per change); every cause is one the docs list; each
  is stamped at or after its cause (the switching `/evaluation`, the `/operator` command, the
  `/fault`, `/episode/end`) and written after it; the `/step` rows follow the authority in force.
* `/evaluation`: its `frame` is its `/proposal`'s `step`; `accepted` follows SPEC 5 from its
  scores and thresholds; the counter follows SPEC 5; a monitor switch happens exactly when the
  counter reaches L and only where the episode's switching allows it; consecutive evaluations
  are one stride of the mode after the decision apart (SPEC 6), or a whole number of strides
  (skipped evaluations), or restart after a forced change of authority.
* `/episode/end`'s counters: steps, operator steps, evaluations, monitor cut-ins and cut-outs.
* Segments: steps within [first_step, end_step), the cut-out's `/authority` when the cut-out is
  the monitor's or the operator's.

Prints one line per problem and a summary; exits 1 on any problem (or fewer than --min-files
recordings).
"""
import argparse
import json
import os
import sys
import tomllib

from mcap.reader import make_reader

CAUSES = {"episode_start", "monitor", "operator", "fault", "episode_end"}
REASONS = {"accepted", "rejected", "empty", "exhausted"}
EPS = 1e-9


def recordings(paths):
    for p in paths:
        if os.path.isfile(p):
            yield p
            continue
        for root, _, files in os.walk(p):
            for f in sorted(files):
                if f.endswith(".mcap"):
                    yield os.path.join(root, f)


def read(path):
    """Messages in write order: (topic, log_time_ns, record)."""
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic.startswith("/camera/"):
                rec = None
            else:
                rec = json.loads(message.data)
            out.append((channel.topic, message.log_time, rec))
    return out


def check(path):
    problems = []

    def bad(msg):
        problems.append(f"{path}: {msg}")

    msgs = read(path)
    if not msgs:
        return [f"{path}: no messages"]
    topics = [m[0] for m in msgs]
    if topics[0] != "/episode/start":
        bad(f"the first message is {topics[0]}, not /episode/start")
    if topics[-1] != "/episode/end":
        bad(f"the last message is {topics[-1]}, not /episode/end")
    start = next(r for t, _, r in msgs if t == "/episode/start")
    end = next(r for t, _, r in msgs if t == "/episode/end")
    t_start = min(lt for t, lt, _ in msgs if t == "/episode/start")
    t_end = max(lt for t, lt, _ in msgs if t == "/episode/end")
    for t, lt, _ in msgs:
        if lt < t_start:
            bad(f"{t} at log time {lt / 1e9:.3f} s precedes /episode/start ({t_start / 1e9:.3f} s)")
            break
    for t, lt, _ in msgs:
        if lt > t_end:
            bad(f"{t} at log time {lt / 1e9:.3f} s follows /episode/end ({t_end / 1e9:.3f} s)")
            break
    segment = next((r for t, _, r in msgs if t == "/segment"), None)
    config = tomllib.loads(start["config"]) if start.get("config") else {}
    mon = config.get("monitor", {})
    sched = config.get("schedule", {})
    hz = sched.get("policy_action_hz", 30.0)
    stride = {
        "policy": max(1, round(hz / sched.get("policy_eval_hz", 5.0))),
        "operator": max(1, round(hz / sched.get("operator_eval_hz", 30.0))),
    }
    warmup = round(sched.get("warmup_s", 1.0) * hz)
    limit = {"policy": mon.get("l_pol", 2), "operator": mon.get("l_op", 2)}
    switching = start.get("switching")

    # Write-order index of every message, to check causes come first.
    indexed = list(enumerate(msgs))
    auth = [(i, lt, r) for i, (t, lt, r) in indexed if t == "/authority"]
    evals = [(i, lt, r) for i, (t, lt, r) in indexed if t == "/evaluation"]
    ops = [(i, lt, r) for i, (t, lt, r) in indexed if t == "/operator"]
    faults = [(i, lt, r) for i, (t, lt, r) in indexed if t == "/fault"]
    steps = [r for t, _, r in msgs if t == "/step"]
    proposals = {r["id"]: r for t, _, r in msgs if t == "/proposal"}

    # --- /authority ---
    if segment is None:
        if not auth:
            bad("no /authority message (the start is recorded)")
        else:
            i0, lt0, a0 = auth[0]
            if a0["cause"] != "episode_start" or a0["to"] != start["start"] or lt0 != t_start:
                bad(f"the first /authority is {a0} at {lt0 / 1e9:.3f} s, not the start "
                    f"({start['start']}, episode_start, {t_start / 1e9:.3f} s)")
    for k, (i, lt, a) in enumerate(auth):
        if a["cause"] not in CAUSES:
            bad(f"/authority cause {a['cause']!r} is not documented")
        if k > 0 and a["to"] == auth[k - 1][2]["to"]:
            bad(f"/authority at step {a['step']} repeats {a['to']} (one message per change)")
        if segment is not None and k == 0:
            continue
        cause = a["cause"]
        if cause == "monitor":
            c = [e for e in evals if e[2]["switched"] and e[2]["authority"] == a["to"]
                 and e[0] < i]
            c = c[-1] if c else None
            if c is None:
                bad(f"monitor /authority to {a['to']} at step {a['step']}: no switching "
                    "/evaluation written before it")
            elif c[1] > lt:
                bad(f"monitor /authority at {lt / 1e9:.3f} s precedes its evaluation "
                    f"({c[1] / 1e9:.3f} s)")
        elif cause == "operator":
            want = {"policy": {"hand_back"}, "operator": {"take_over", "e_stop"}}[a["to"]]
            c = [o for o in ops if o[2]["command"]["command"] in want and o[0] < i]
            if not c:
                bad(f"operator /authority to {a['to']} at step {a['step']}: no command before it")
            elif c[-1][1] > lt:
                bad(f"operator /authority at {lt / 1e9:.3f} s precedes its command "
                    f"({c[-1][1] / 1e9:.3f} s)")
        elif cause == "fault":
            c = [f for f in faults if f[0] < i]
            if not c:
                bad(f"fault /authority at step {a['step']}: no /fault before it")
            elif c[-1][1] > lt:
                bad(f"fault /authority at {lt / 1e9:.3f} s precedes its fault")
        elif cause == "episode_end":
            if a["to"] != "operator" or lt != t_end:
                bad(f"episode_end /authority {a} is not to the operator at the end's time")
        elif cause == "episode_start" and k > 0:
            bad("a second episode_start /authority")
    # The steps follow the authority in force (the record's step is the first step it runs).
    if auth and segment is None:
        changes = sorted((a["step"], k, a["to"]) for k, (_, _, a) in enumerate(auth))
        for s in steps:
            who = None
            for st, _, to in changes:
                if st <= s["step"]:
                    who = to
            if who is not None and s["authority"] != who:
                bad(f"/step {s['step']} ran under {s['authority']}, the /authority in force "
                    f"says {who}")
                break

    # --- /evaluation ---
    prev = None
    forced_between = set()
    for _, _, a in auth:
        if a["cause"] in ("operator", "fault"):
            forced_between.add(a["step"])
    for i, lt, e in evals:
        if e["reason"] not in REASONS:
            bad(f"evaluation of frame {e['frame']}: reason {e['reason']!r}")
        p = proposals.get(e["proposal"])
        if p is not None and p["step"] != e["frame"]:
            bad(f"evaluation of frame {e['frame']} scored proposal {e['proposal']} of step "
                f"{p['step']}")
        ts, tr = e.get("threshold_support"), e.get("threshold_risk")
        if e["reason"] in ("accepted", "rejected") and ts is not None and tr is not None:
            ok = e["visual_support"] >= ts and e["action_risk_smoothed"] <= tr
            if ok != e["accepted"]:
                bad(f"evaluation of frame {e['frame']}: accepted = {e['accepted']} but s = "
                    f"{e['visual_support']} vs {ts}, r_bar = {e['action_risk_smoothed']} vs {tr}")
        if e["accepted"] and e["reason"] != "accepted":
            bad(f"evaluation of frame {e['frame']}: accepted with reason {e['reason']}")
        mode = e["mode"]
        if prev is not None and prev["authority"] == mode and not prev["switched"]:
            before = prev["counter"]
        else:
            before = 0
        if mode == "policy":
            want = 0 if e["accepted"] else before + 1
        else:
            want = before + 1 if e["accepted"] else 0
        switched = e["switched"]
        # A segment's first evaluation comes without the ones before it.
        cut = segment is not None and prev is None
        if switched and not cut:
            if want < limit[mode]:
                bad(f"evaluation of frame {e['frame']} switched with counter {want} < L")
            if switching is not None and switching != "monitor":
                bad(f"evaluation of frame {e['frame']} switched though switching is {switching}")
            other = "operator" if mode == "policy" else "policy"
            if e["authority"] != other:
                bad(f"evaluation of frame {e['frame']} switched but authority {e['authority']}")
        elif not cut and e["counter"] != want:
            # (After a forced change the monitor starts from a fresh counter.)
            if not any(prev and prev["frame"] < s <= e["frame"] for s in forced_between):
                bad(f"evaluation of frame {e['frame']}: counter {e['counter']}, SPEC 5 gives {want}")
        if switching == "monitor" and not switched and not cut and want >= limit[mode]:
            bad(f"evaluation of frame {e['frame']}: counter reached L without a switch")
        if prev is None and segment is None:
            first = warmup if start["start"] == "policy" else 0
            if e["frame"] < first:
                bad(f"the first evaluation is at frame {e['frame']}, before {first} (SPEC 6)")
        if prev is not None:
            gap = e["frame"] - prev["frame"]
            st = stride[prev["authority"]]
            forced = any(prev["frame"] < s <= e["frame"] for s in forced_between)
            if not forced and (gap < st or gap % st):
                bad(f"evaluations at frames {prev['frame']} and {e['frame']}: {gap} steps "
                    f"apart, not a multiple of the {prev['authority']} stride {st} (SPEC 6)")
        prev = e

    # --- counters ---
    stats = end["stats"]
    if stats["steps"] != len(steps):
        bad(f"stats.steps {stats['steps']} but {len(steps)} /step rows")
    n_op = sum(1 for s in steps if s["authority"] == "operator")
    if stats["operator_steps"] != n_op:
        bad(f"stats.operator_steps {stats['operator_steps']} but {n_op} operator rows")
    if stats["evaluations"] != len(evals):
        bad(f"stats.evaluations {stats['evaluations']} but {len(evals)} /evaluation messages")
    if segment is None:
        cut_ins = sum(1 for _, _, a in auth if a["cause"] == "monitor" and a["to"] == "operator")
        cut_outs = sum(1 for _, _, a in auth if a["cause"] == "monitor" and a["to"] == "policy")
        if stats["cut_ins"] != cut_ins or stats["cut_outs"] != cut_outs:
            bad(f"stats cut_ins/cut_outs {stats['cut_ins']}/{stats['cut_outs']} but the "
                f"/authority records give {cut_ins}/{cut_outs}")
    else:
        lo, hi = segment["first_step"], segment["end_step"]
        if any(not lo <= s["step"] < hi for s in steps):
            bad(f"segment steps outside [{lo}, {hi})")
        if segment["cut_out"] in ("monitor", "operator"):
            if not any(a["step"] == hi and a["to"] == "policy" and a["cause"] == segment["cut_out"]
                       for _, _, a in auth):
                bad(f"segment cut out by {segment['cut_out']} at step {hi} without its /authority")
        if start["start"] != "operator":
            bad("a segment's /episode/start must say start = operator")
    return problems


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="+")
    ap.add_argument("--min-files", type=int, default=1)
    a = ap.parse_args()
    n = 0
    problems = []
    for p in recordings(a.paths):
        n += 1
        problems += check(p)
    for line in problems:
        print(line)
    print(f"{n} recordings, {len(problems)} problems")
    if n < a.min_files:
        print(f"fewer than {a.min_files} recordings")
        return 1
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
