#!/usr/bin/env python3
"""Per-call overhead of Monitor.evaluate from Python against the same Rust call.

    python python/bench/overhead.py [--demos 30] [--steps 900] [--dim 512] [--repeats 2000]

Builds a memory of `demos` synthetic demonstrations of `steps` steps (C = 3 views of `dim`,
A = 14, H_r = 40; the paper's config otherwise), then times one proposal's evaluation
`repeats` times (in ten interleaved blocks of Rust and Python calls), in each mode with
switching off (a steady state: the policy mode's
windows are initialised once, then reused):
  rust   - Monitor._time_rust_evaluate: the engine's evaluate in a Rust loop (no Python);
  python - monitor.evaluate(embeddings, chunk, step) from a Python loop (argument checks,
           the query built from the numpy buffers, the GIL released and taken back, the
           Evaluation object).
Prints the medians and the overhead (python - rust) in microseconds, and a JSON line.
"""
import argparse
import json
import platform
import statistics
import time

import numpy as np

import autointervene as ai


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--demos", type=int, default=30)
    ap.add_argument("--steps", type=int, default=900)
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=2000)
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()

    rng = np.random.default_rng(0)
    cfg = ai.Config()
    demos = []
    for i in range(args.demos):
        # Smooth trajectories (a random walk), so windows and neighbours mean something.
        emb = np.cumsum(rng.normal(scale=0.05, size=(args.steps, 3, args.dim)), axis=0)
        emb += rng.normal(size=(1, 3, args.dim))
        act = np.cumsum(rng.normal(scale=0.01, size=(args.steps, 14)), axis=0)
        demos.append(ai.Trajectory(emb.astype(np.float32), act.astype(np.float32), name=f"d{i}"))
    mem = ai.Memory.build(demos, cfg)
    step = 300
    q = demos[3].embeddings[step] + rng.normal(scale=0.01, size=(3, args.dim)).astype(np.float32)
    chunk = np.ascontiguousarray(demos[3].actions[step:step + 40]) + 0.001
    out = {"entries": len(mem), "C": 3, "D": args.dim, "H_r": 40, "repeats": args.repeats,
           "machine": platform.processor() or platform.machine(), "python": platform.python_version()}
    for mode in ("policy", "operator"):
        monitor = ai.Monitor(mem, cfg, ai.Thresholds(0.0, 1e9, 0.0, 1e9), backend=args.backend,
                             start=mode, switching=False, threads=args.threads)
        monitor.evaluate(q, chunk, step)  # windows initialised, caches warm
        # Interleaved blocks (Rust, then Python, ten times), so that drift of the machine over
        # the run (a shared VM, frequency) falls on both alike.
        rust, py = [], []
        block = max(args.repeats // 10, 1)
        for _ in range(10):
            rust += monitor._time_rust_evaluate(q, chunk, step, block)
            for _ in range(block):
                t0 = time.perf_counter()
                monitor.evaluate(q, chunk, step)
                py.append(time.perf_counter() - t0)
        r, p = statistics.median(rust) * 1e6, statistics.median(py) * 1e6
        out[mode] = {"rust_us": round(r, 2), "python_us": round(p, 2),
                     "overhead_us": round(p - r, 2), "backend": monitor.backend}
        print(f"{mode:8s} ({monitor.backend}): rust {r:9.2f} us  python {p:9.2f} us  "
              f"overhead {p - r:7.2f} us per call ({p / r:.3f}x)")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
