#!/usr/bin/env python3
"""Makes a synthetic bimanual data set in the trajectory format of SPEC.md section 1.

The task is a smooth walk through phases: every camera view's embedding is a smooth function of
the task phase plus noise, the 14 actions (two 7-dim arms) are smooth functions of the phase.
Demonstrations go into the memory, held-out demonstrations calibrate, and rollouts are what a
deployed policy would record: a nominal one, and a perturbed one where, mid-task, the scene
shifts (the object moved) and the policy's proposals go wrong, an operator corrects, and the
scene returns to a supported state.

    python3 scripts/make_example_data.py --out examples/data            # the bundled set
    python3 scripts/make_example_data.py --out /tmp/d --seed 7 --dim 96  # another one

Needs numpy and safetensors.
"""

import argparse
import os

import numpy as np
from safetensors.numpy import save_file


def phase_features(phase, centers, width):
    """Smooth bumps over the task phase, shape [T, K]."""
    return np.exp(-0.5 * ((phase[:, None] - centers[None, :]) / width) ** 2)


class Task:
    def __init__(self, rng, views, dim, action_dim, n_bumps=10):
        self.views, self.dim, self.action_dim = views, dim, action_dim
        self.centers = np.linspace(0.0, 1.0, n_bumps)
        self.width = 0.8 / n_bumps
        self.basis = rng.normal(size=(views, n_bumps, dim))
        self.view_offset = rng.normal(size=(views, dim)) * 0.5
        self.action_basis = rng.normal(size=(n_bumps, action_dim)) * 0.6
        # A direction the scene moves along when perturbed.
        self.shift = rng.normal(size=(views, dim))

    def embeddings(self, phase, rng, noise, shifted=None):
        f = phase_features(phase, self.centers, self.width)  # [T, K]
        e = np.einsum("tk,ckd->tcd", f, self.basis) + self.view_offset[None]
        e = e + noise * rng.normal(size=e.shape)
        if shifted is not None:
            e = e + shifted[:, None, None] * self.shift[None]
        return e

    def actions(self, phase, rng, noise, style):
        f = phase_features(phase, self.centers, self.width)
        a = f @ self.action_basis + style[None, :]
        return a + noise * rng.normal(size=a.shape)


def progress(rng, steps, jitter):
    """A monotone phase in [0, 1] with a demonstrator-specific speed profile."""
    speed = 1.0 + jitter * np.sin(np.linspace(0, np.pi * rng.uniform(1, 3), steps) + rng.uniform(0, 6))
    speed = np.clip(speed, 0.2, None)
    p = np.cumsum(speed)
    return (p - p[0]) / (p[-1] - p[0])


def proposals_from(actions, horizon, rng, noise):
    t = actions.shape[0]
    idx = np.minimum(np.arange(t)[:, None] + np.arange(horizon)[None, :], t - 1)
    return actions[idx] + noise * rng.normal(size=(t, horizon, actions.shape[1]))


def save(path, embeddings, actions, proposals=None, meta=None, f16=False):
    tensors = {
        "embeddings": embeddings.astype(np.float16 if f16 else np.float32),
        "actions": actions.astype(np.float32),
    }
    if proposals is not None:
        tensors["proposals"] = proposals.astype(np.float32)
    save_file(tensors, path, metadata=meta or {})


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output directory (demos/, calibration/, rollouts/ inside)")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--dim", type=int, default=64)
    ap.add_argument("--actions", type=int, default=14)
    ap.add_argument("--demos", type=int, default=12)
    ap.add_argument("--calibration", type=int, default=4)
    ap.add_argument("--steps", type=int, default=250)
    ap.add_argument("--horizon", type=int, default=42, help="proposal horizon H' (>= H_r = 40)")
    ap.add_argument("--task", default="towel_folding")
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    task = Task(rng, args.views, args.dim, args.actions)
    dirs = {k: os.path.join(args.out, k) for k in ("demos", "calibration", "rollouts")}
    for d in dirs.values():
        os.makedirs(d, exist_ok=True)

    def demo(i, folder, prefix, with_proposals, f16):
        steps = args.steps + int(rng.integers(-20, 21))
        phase = progress(rng, steps, 0.35)
        style = rng.normal(size=args.actions) * 0.05
        emb = task.embeddings(phase, rng, 0.15)
        act = task.actions(phase, rng, 0.02, style)
        prop = None
        if with_proposals:
            # A recording with proposals stops where the last full chunk of the episode starts:
            # later proposals would run past the end of the task.
            prop = proposals_from(act, args.horizon, rng, 0.03)
            keep = steps - args.horizon
            emb, act, prop = emb[:keep], act[:keep], prop[:keep]
        meta = {"task": args.task, "source": "demo", "success": "true"}
        save(os.path.join(folder, f"{prefix}_{i:03d}.safetensors"), emb, act, prop, meta, f16)

    for i in range(args.demos):
        demo(i, dirs["demos"], "demo", False, f16=(i % 3 == 2))
    for i in range(args.calibration):
        demo(i, dirs["calibration"], "cal", True, f16=False)

    # Nominal rollout: a policy that behaves like the demonstrations (recorded, like the
    # calibration demonstrations, up to the start of the episode's last full chunk).
    steps = args.steps
    keep = steps - args.horizon
    phase = progress(rng, steps, 0.3)
    style = rng.normal(size=args.actions) * 0.05
    emb = task.embeddings(phase, rng, 0.15)
    act = task.actions(phase, rng, 0.02, style)
    prop = proposals_from(act, args.horizon, rng, 0.03)
    emb, act, prop = emb[:keep], act[:keep], prop[:keep]
    save(os.path.join(dirs["rollouts"], "nominal.safetensors"), emb, act, prop,
         {"task": args.task, "source": "demo", "success": "true"})

    # Perturbed rollout: between 40% and 55% of the task the object has moved (the scene shifts
    # away from every demonstration) and the policy proposes the wrong motion for the left arm;
    # afterwards the operator has restored a supported state and the policy is right again.
    phase = progress(rng, steps, 0.3)
    bump = np.clip((phase - 0.40) / 0.03, 0, 1) * np.clip((0.55 - phase) / 0.03, 0, 1)
    emb = task.embeddings(phase, rng, 0.15, shifted=1.2 * bump)
    act = task.actions(phase, rng, 0.02, style)
    prop = proposals_from(act, args.horizon, rng, 0.03)
    wrong = np.zeros(args.actions)
    wrong[: args.actions // 2] = 1.5
    prop = prop + bump[:, None, None] * wrong[None, None, :]
    emb, act, prop = emb[:keep], act[:keep], prop[:keep]
    save(os.path.join(dirs["rollouts"], "perturbed.safetensors"), emb, act, prop,
         {"task": args.task, "source": "demo", "success": "true"})


if __name__ == "__main__":
    main()
