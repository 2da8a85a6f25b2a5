#!/usr/bin/env python3
"""A float64 evaluation of SPEC.md, written from the page alone, for checking `autointervene`.

Brute force on purpose: every score over every entry in float64 with numpy, stable sorts for
every tie-break. It reads the same inputs as the command line (trajectory files, the TOML
config) and prints the same outputs:

    spec_reference.py calibrate --config CFG --out THRESH.json --memory-trajs DEMO... --cal CAL...
    spec_reference.py replay --config CFG --thresholds THRESH.json --start policy|operator \
        [--forced] --memory-trajs DEMO... --query QUERY

Needs numpy and safetensors.
"""

import argparse
import glob
import json
import os
import sys
import tomllib

import numpy as np
from safetensors import safe_open

DEFAULTS = {
    "monitor": dict(views=3, chunk_steps=40, k=16, j=16, b=40, m=3, w=5, l_pol=2, l_op=2, u_win=6,
                    groups=[{"name": "left", "dims": [0, 7]}, {"name": "right", "dims": [7, 14]}]),
    "schedule": dict(policy_action_hz=30.0, policy_eval_hz=5.0, operator_eval_hz=30.0, warmup_s=1.0),
    "calibration": dict(alpha_s_pol=0.05, alpha_r_pol=0.05, alpha_s_op=0.30, alpha_r_op=0.30),
}


def load_config(path):
    with open(path, "rb") as f:
        raw = tomllib.load(f)
    cfg = {k: dict(v) for k, v in DEFAULTS.items()}
    for section, values in raw.items():
        cfg[section].update(values)
    return cfg


def expand(args):
    out = []
    for a in args:
        if os.path.isdir(a):
            out += sorted(glob.glob(os.path.join(a, "*.safetensors")), key=os.path.basename)
        else:
            out.append(a)
    return out


def load(path):
    with safe_open(path, "np") as f:
        t = {k: f.get_tensor(k).astype(np.float64) for k in f.keys()}
    t["name"] = os.path.splitext(os.path.basename(path))[0]
    return t


class Memory:
    """SPEC section 2."""

    def __init__(self, paths, h):
        self.h = h
        trajs = [load(p) for p in paths]
        trajs = [t for t in trajs if t["embeddings"].shape[0] >= h]
        self.names = [t["name"] for t in trajs]
        emb, act, traj_of, u_of, self.last = [], [], [], [], []
        for i, t in enumerate(trajs):
            n = t["embeddings"].shape[0] - h + 1
            self.last.append(n - 1)
            e = t["embeddings"][:n]
            emb.append(e / np.linalg.norm(e, axis=2, keepdims=True))
            act.append(np.stack([t["actions"][u:u + h] for u in range(n)]))
            traj_of += [i] * n
            u_of += list(range(n))
        self.emb = np.concatenate(emb)          # [N, C, D]
        self.act = np.concatenate(act)          # [N, H_r, A]
        self.traj = np.array(traj_of)
        self.u = np.array(u_of)
        allact = np.concatenate([t["actions"] for t in trajs])
        sigma = allact.std(axis=0)              # population (ddof = 0)
        sigma[sigma < 1e-6] = 1.0
        self.sigma = sigma
        self.first = {i: int(np.argmax(self.traj == i)) for i in range(len(trajs))}

    def similarities(self, q):
        """s_t(m) for every entry: min over views of the dot products."""
        return np.einsum("ncd,cd->nc", self.emb, q).min(axis=1)


class Monitor:
    """SPEC sections 3-5."""

    def __init__(self, mem, cfg, thresholds, start, switching):
        self.mem, self.cfg = mem, cfg["monitor"]
        self.th = thresholds
        self.switching = switching
        self.groups = [tuple(g["dims"]) for g in self.cfg["groups"]]
        self.authority = start
        self.c = 0
        self.history = []
        self.windows = None   # list of [traj, u]
        self.since = None

    def switch(self, mode):
        self.authority = mode
        self.c = 0
        self.history = []
        self.windows = None

    def evaluate(self, e_raw, proposal, step):
        m, cfg = self.mem, self.cfg
        q = e_raw / np.linalg.norm(e_raw, axis=1, keepdims=True)
        a_t = proposal[: m.h]
        s_all = m.similarities(q)
        mode = self.authority
        exhausted = False
        if mode == "operator":
            scope = np.arange(len(s_all))
        else:
            if self.windows is None:
                best = []
                for i in range(len(m.names)):
                    idx = np.nonzero(m.traj == i)[0]
                    j = idx[int(np.argmax(s_all[idx]))]   # first maximum: smaller u
                    best.append((-s_all[j], i, int(m.u[j])))
                best.sort()
                self.windows = [[i, u] for (_, i, u) in best[: cfg["j"]]]
                self.since = step
            scope = []
            for i, u in self.windows:
                end = min(u + cfg["b"] - 1, m.last[i])
                scope += [m.first[i] + v for v in range(u, end + 1)]
            scope = np.array(sorted(set(scope)))
            exhausted = all(u == m.last[i] for i, u in self.windows)
        if len(scope) == 0:
            scores = None
        else:
            order = np.lexsort((scope, -s_all[scope]))
            nn = scope[order[: cfg["k"]]]
            best_g, best_mean, best_p = None, None, None
            for g, (lo, hi) in enumerate(self.groups):
                d = np.sqrt((((a_t[None, :, lo:hi] - m.act[nn][:, :, lo:hi]) / m.sigma[lo:hi]) ** 2).sum(axis=(1, 2)))
                o = np.lexsort((nn, d))[: cfg["m"]]
                mean = d[o].mean()
                if best_mean is None or mean > best_mean:
                    best_g, best_mean, best_p = g, mean, (nn[o], d[o])
            refs = best_p[0]
            scores = dict(s=float(s_all[refs].mean()), r=float(best_mean), g=best_g,
                          refs=[(m.names[m.traj[e]], int(m.u[e])) for e in refs],
                          ref_entries=refs)
        if scores is not None and mode == "policy" and step - self.since >= cfg["u_win"]:
            for w in self.windows:
                for e in scores["ref_entries"]:
                    if m.traj[e] == w[0]:
                        w[1] = max(w[1], int(m.u[e]))
            self.since = step
        rbar = None
        if scores is not None:
            self.history.append(scores["r"])
            self.history = self.history[-cfg["w"]:]
            rbar = float(np.mean(self.history))
        if scores is None:
            reason = "empty"
        elif exhausted:
            reason = "exhausted"
        elif self.th is None:
            reason = "rejected"
        else:
            th = self.th[mode]
            ok = scores["s"] >= th["visual_support"] and rbar <= th["action_risk"]
            reason = "accepted" if ok else "rejected"
        accepted = reason == "accepted"
        if mode == "policy":
            self.c = 0 if accepted else self.c + 1
            if self.switching and self.c >= cfg["l_pol"]:
                self.switch("operator")
        else:
            self.c = self.c + 1 if accepted else 0
            if self.switching and self.c >= cfg["l_op"]:
                self.switch("policy")
        return {
            "frame": step, "mode": mode,
            "visual_support": None if scores is None else scores["s"],
            "action_risk": None if scores is None else scores["r"],
            "action_risk_smoothed": rbar,
            "group": None if scores is None else scores["g"],
            "references": [] if scores is None else [list(x) for x in scores["refs"]],
            "accepted": accepted, "reason": reason, "counter": self.c, "authority": self.authority,
        }


def replay(mon, cfg, traj, start):
    """SPEC section 6."""
    sch = cfg["schedule"]
    stride = {"policy": round(sch["policy_action_hz"] / sch["policy_eval_hz"]),
              "operator": round(sch["policy_action_hz"] / sch["operator_eval_hz"])}
    t = round(sch["warmup_s"] * sch["policy_action_hz"]) if start == "policy" else 0
    events = []
    while t < traj["embeddings"].shape[0]:
        ev = mon.evaluate(traj["embeddings"][t], traj["proposals"][t], t)
        events.append(ev)
        t += stride[ev["authority"]]
    return events


def calibrate(mem, cfg, cal_paths):
    """SPEC section 7."""
    c = cfg["calibration"]
    out = {}
    for mode, a_s, a_r in (("policy", c["alpha_s_pol"], c["alpha_r_pol"]),
                           ("operator", c["alpha_s_op"], c["alpha_r_op"])):
        s, r = [], []
        for p in cal_paths:
            mon = Monitor(mem, cfg, None, mode, switching=False)
            for ev in replay(mon, cfg, load(p), mode):
                if ev["reason"] not in ("empty", "exhausted"):
                    s.append(ev["visual_support"])
                    r.append(ev["action_risk_smoothed"])
        out[mode] = {"visual_support": float(np.quantile(s, a_s)),
                     "action_risk": float(np.quantile(r, 1 - a_r)), "samples": len(s)}
    return out


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("calibrate")
    c.add_argument("--config", required=True)
    c.add_argument("--out", required=True)
    c.add_argument("--memory-trajs", nargs="+", required=True)
    c.add_argument("--cal", nargs="+", required=True)
    r = sub.add_parser("replay")
    r.add_argument("--config", required=True)
    r.add_argument("--thresholds", required=True)
    r.add_argument("--start", choices=["policy", "operator"], required=True)
    r.add_argument("--forced", action="store_true")
    r.add_argument("--memory-trajs", nargs="+", required=True)
    r.add_argument("--query", required=True)
    args = ap.parse_args()
    cfg = load_config(args.config)
    mem = Memory(expand(args.memory_trajs), cfg["monitor"]["chunk_steps"])
    if args.cmd == "calibrate":
        with open(args.out, "w") as f:
            json.dump(calibrate(mem, cfg, expand(args.cal)), f, indent=2)
    else:
        with open(args.thresholds) as f:
            th = json.load(f)
        mon = Monitor(mem, cfg, th, args.start, switching=not args.forced)
        for ev in replay(mon, cfg, load(args.query), args.start):
            sys.stdout.write(json.dumps(ev) + "\n")


if __name__ == "__main__":
    main()
