"""SH evaluation throughput (directions per second) at orders 5 and 10.

Prints figures only. Baseline in the same run: one numpy pass that normalises
the same directions (the floor any evaluator pays to touch its input).
    .venv/bin/python benchmarks/bench_sh.py
"""
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from core.sh import eval_sh  # noqa: E402


def best_of(fn, repeats=5):
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main():
    rng = np.random.default_rng(1)
    n = 200_000
    dirs = rng.normal(size=(n, 3))
    base = best_of(lambda: dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    print(f"load average {os.getloadavg()[0]:.2f}; {n} directions")
    print(f"baseline normalise: {n / base / 1e6:.1f} M dirs/s")
    for order in (5, 10):
        t = best_of(lambda: eval_sh(dirs, order))
        print(f"eval_sh order {order:2d}: {n / t / 1e6:.2f} M dirs/s "
              f"({t / n * 1e9:.0f} ns/dir, {t / n / order ** 2 * 1e9:.1f} ns/coefficient, "
              f"{t / base:.1f}x the normalise pass)")


if __name__ == "__main__":
    main()
