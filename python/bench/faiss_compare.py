#!/usr/bin/env python3
"""The same memory searched by AutoIntervene and by FAISS (issue 13, item 4).

    python python/bench/faiss_compare.py [--demos 52] [--steps 1000] [--dim 1024]
                                         [--queries 30] [--threads 2] [--data pooled|random]

Builds a memory of `demos` trajectories of `steps` steps (C = 3 views of `dim`, A = 14,
H_r = 40, f16 storage, the paper's config), with either pooled-CNN-like features (`pooled`:
the generator of `engine::synthetic::pooled_features` written again in numpy: all non-negative,
any two frames at cosine ~0.8, the same phase of another demonstration ~0.96, consecutive
frames ~0.99) or random views (`random`). Queries are `queries` consecutive frames (a 30 Hz
stream) of a demonstration the memory does not hold.

Timed, per query, with the same `threads`:
  ours       - Monitor.evaluate in operator mode (global retrieval of the exact K = 16
               neighbours by min-over-views cosine, certified pruning, warm start; plus scoring);
  faiss-full - what a FAISS user must run for the same exact neighbours with IndexFlatIP:
               each view's index searched for all N entries (k = N), the elementwise minimum
               over views, the top K;
  faiss-ta   - the smart FAISS user: per-view top-k' searches with k' doubling from 64, each
               candidate's three views scored exactly, until no unseen entry can beat the
               K-th (an unseen entry scores at most the smallest k'-th score over the views):
               Fagin's threshold algorithm, also exact.
Checks that the FAISS neighbours hold every reference the monitor reports, and that the two
FAISS variants agree. Prints medians, FAISS's time over ours, and a JSON line. Needs
`pip install faiss-cpu` beside the autointervene wheel.
"""
import argparse
import json
import os
import platform
import statistics
import time

import numpy as np


def pooled(rng_shared, n_traj, steps, c, d, seed):
    """[n_traj, steps, C, D] pooled-feature-like embeddings (see the module docstring)."""
    anchors_n = 12
    mu = 1.0 + 0.5 * rng_shared.uniform(-1, 1, size=(c, d))
    anchors = 0.9 * rng_shared.uniform(-1, 1, size=(anchors_n, c, d))
    phase = np.linspace(0.0, anchors_n - 1, steps)
    p0 = np.minimum(np.floor(phase).astype(int), anchors_n - 2)
    w = (phase - p0)[:, None, None]
    base = mu[None] + anchors[p0] * (1 - w) + anchors[p0 + 1] * w  # [steps, C, D]
    out = np.empty((n_traj, steps, c, d), dtype=np.float32)
    for i in range(n_traj):
        r = np.random.default_rng([seed, i])
        scene = 0.35 * r.uniform(-1, 1, size=(1, c, d))
        noise = 0.15 * r.uniform(-1, 1, size=(steps, c, d))
        out[i] = np.maximum(base + scene + noise, 0.0)
    return out


def normalise(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--demos", type=int, default=52)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--dim", type=int, default=1024)
    ap.add_argument("--queries", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--data", choices=["pooled", "random"], default="pooled")
    ap.add_argument("--k", type=int, default=16)
    args = ap.parse_args()

    import faiss
    import autointervene as ai

    faiss.omp_set_num_threads(args.threads)
    c, d, h, a, k = 3, args.dim, 40, 14, args.k
    rng = np.random.default_rng(0)
    if args.data == "pooled":
        emb = pooled(np.random.default_rng(42), args.demos + 1, args.steps, c, d, 7)
    else:
        emb = rng.uniform(-0.5, 0.5, size=(args.demos + 1, args.steps, c, d)).astype(np.float32)
    held_out, emb = emb[-1], emb[:-1]
    acts = np.sin(np.arange(args.steps)[:, None] * 0.01 + np.arange(a)[None]).astype(np.float32)
    cfg = ai.Config()
    demos = [ai.Trajectory(emb[i], acts, name=f"d{i:05d}") for i in range(args.demos)]
    mem = ai.Memory.build(demos, cfg, dtype="f16")
    per = args.steps - h + 1
    n = len(mem)
    assert n == args.demos * per
    # FAISS gets the rows the memory holds: entry (i, u) is step u of trajectory i, normalised
    # and rounded to f16 as stored, then widened to f32 (IndexFlatIP's storage).
    views = normalise(emb[:, :per]).astype(np.float16).astype(np.float32)
    views = views.reshape(n, c, d)
    indices = []
    for v in range(c):
        ix = faiss.IndexFlatIP(d)
        ix.add(np.ascontiguousarray(views[:, v]))
        indices.append(ix)
    del emb, demos

    monitor = ai.Monitor(mem, cfg, ai.Thresholds(-2.0, 1e9, -2.0, 1e9), backend="cpu",
                         start="operator", switching=False, threads=args.threads)
    chunk = np.ascontiguousarray(acts[:h])
    t_ours, t_full, t_ta = [], [], []
    checked = 0
    for j in range(args.queries + 1):
        q = normalise(held_out[(args.steps // 3 + j) % args.steps])  # [C, D]
        t0 = time.perf_counter()
        e = monitor.evaluate(q, chunk, j)
        t1 = time.perf_counter()
        # faiss-full
        full = np.full(n, np.inf, dtype=np.float32)
        for v in range(c):
            dist, idx = indices[v].search(q[v:v + 1], n)
            s = np.empty(n, dtype=np.float32)
            s[idx[0]] = dist[0]
            np.minimum(full, s, out=full)
        top_full = np.argsort(-full, kind="stable")[:k]
        t2 = time.perf_counter()
        # faiss-ta
        kp = 64
        while True:
            lists, kth = [], []
            for v in range(c):
                dist, idx = indices[v].search(q[v:v + 1], min(kp, n))
                lists.append(idx[0])
                kth.append(dist[0][-1])
            cand = np.unique(np.concatenate(lists))
            sc = np.min(np.einsum("ncd,cd->nc", views[cand], q), axis=1)
            order = np.argsort(-sc, kind="stable")
            if len(cand) >= k and (sc[order[k - 1]] > min(kth) or kp >= n):
                top_ta = cand[order[:k]]
                break
            kp *= 2
        t3 = time.perf_counter()
        if j == 0:
            continue  # warm-up
        t_ours.append(t1 - t0)
        t_full.append(t2 - t1)
        t_ta.append(t3 - t2)
        assert set(top_full.tolist()) == set(top_ta.tolist()), f"query {j}: FAISS variants differ"
        top = set(top_full.tolist())
        for name, u in e.references:
            entry = int(name[1:]) * per + u
            assert entry in top, f"query {j}: reference {name}@{u} not among FAISS's top {k}"
            checked += 1
    m = {key: statistics.median(v) * 1e3 for key, v in
         (("ours_ms", t_ours), ("faiss_full_ms", t_full), ("faiss_ta_ms", t_ta))}
    out = {"data": args.data, "entries": n, "C": c, "D": d, "K": k, "threads": args.threads,
           "queries": args.queries, "references_checked": checked,
           "machine": platform.processor() or platform.machine(), "cores": os.cpu_count(),
           **{key: round(v, 3) for key, v in m.items()},
           "faiss_full_over_ours": round(m["faiss_full_ms"] / m["ours_ms"], 2),
           "faiss_ta_over_ours": round(m["faiss_ta_ms"] / m["ours_ms"], 2)}
    print(f"{args.data}, N = {n}, C = {c}, D = {d}, {args.threads} threads: ours "
          f"{m['ours_ms']:.2f} ms, FAISS full {m['faiss_full_ms']:.2f} ms "
          f"({out['faiss_full_over_ours']}x), FAISS threshold algorithm {m['faiss_ta_ms']:.2f} ms "
          f"({out['faiss_ta_over_ours']}x); {checked} references checked")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
