"""The GIL is released while the engine works: a Python thread keeps running during one long
call (a thread that held the GIL through a native call would not run at all), and monitors
shared between threads give the same results as one thread alone."""
import threading
import time

import numpy as np

import autointervene as ai

CFG = ai.Config.parse("[monitor]\nviews = 3\nchunk_steps = 10\nk = 16\nj = 4\nb = 40\nm = 3\n")


def _ticks_during(call):
    done = threading.Event()
    count = [0]

    def tick():
        while not done.is_set():
            count[0] += 1

    t = threading.Thread(target=tick)
    t.start()
    time.sleep(0.05)
    before = count[0]
    start = time.perf_counter()
    result = call()
    elapsed = time.perf_counter() - start
    during = count[0] - before
    done.set()
    t.join()
    return result, during, elapsed


def _big(rng, steps=20000, dim=128):
    return ai.Trajectory(rng.normal(size=(steps, 3, dim)).astype(np.float32),
                         rng.normal(size=(steps, 14)).astype(np.float32), name="big")


def test_python_runs_during_a_memory_build():
    traj = _big(np.random.default_rng(0))
    mem, ticks, elapsed = _ticks_during(lambda: ai.Memory.build([traj] * 6, CFG))
    assert len(mem) == 6 * (20000 - 9)
    # A held GIL gives the ticker no turn at all during the call; released, it counts freely.
    assert elapsed > 0.02, elapsed
    assert ticks > 1000, (ticks, elapsed)


def test_python_runs_during_evaluate():
    rng = np.random.default_rng(1)
    mem = ai.Memory.build([_big(rng)] * 10, CFG)
    monitor = ai.Monitor(mem, CFG, None, backend="cpu", start="operator", threads=1,
                         switching=False)
    q = rng.normal(size=(3, 128)).astype(np.float32)
    chunk = rng.normal(size=(10, 14)).astype(np.float32)

    def many():
        return [monitor.evaluate(q, chunk, 0) for _ in range(5)]

    _, ticks, elapsed = _ticks_during(many)
    assert ticks > 1000, (ticks, elapsed)


def test_threads_sharing_a_monitor_and_threads_with_their_own_agree():
    rng = np.random.default_rng(2)
    mem = ai.Memory.build([_big(rng, 3000, 32)], CFG)
    queries = [(rng.normal(size=(3, 32)), rng.normal(size=(10, 14))) for _ in range(40)]
    alone = ai.Monitor(mem, CFG, None, backend="cpu", start="operator", switching=False)
    # What a call alone decides (the smoothed risk depends on the calls before it in the same
    # control interval, so threads sharing a monitor are compared on the scores).
    key = lambda e: (e.visual_support, e.action_risk, e.references)
    want = [key(alone.evaluate(q, c, 0)) for q, c in queries]
    results = {}

    def work(i, monitor):
        results[i] = [key(monitor.evaluate(q, c, 0)) for q, c in queries]

    shared = ai.Monitor(mem, CFG, None, backend="cpu", start="operator", switching=False)
    threads = [threading.Thread(target=work, args=(i, shared if i % 2 else
                                                   ai.Monitor(mem, CFG, None, backend="cpu",
                                                              start="operator", switching=False)))
               for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(4):
        assert results[i] == want
