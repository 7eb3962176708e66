"""Timings of core.rotation (prints only; no asserts).

Run: .venv/bin/python benchmarks/bench_rotation.py
"""
import os
import sys
import timeit

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from core.rotation import rotate_coeffs, sh_rotation_blocks, sh_rotation_matrix  # noqa: E402


def best(fn, number):
    """Best of 5 repeats, seconds per call."""
    return min(timeit.repeat(fn, number=number, repeat=5)) / number


def main():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    print("core.rotation benchmark (best of 5)")
    for order in (5, 10, 20):
        n = 200 if order <= 10 else 20
        tb = best(lambda: sh_rotation_blocks(R, order), n)
        td = best(lambda: sh_rotation_matrix(R, order), n)
        D = sh_rotation_matrix(R, order)
        err = np.max(np.abs(D @ D.T - np.eye(order * order)))
        print(f"  order {order:2d}: blocks {tb * 1e3:8.3f} ms   dense D {td * 1e3:8.3f} ms"
              f"   max|D D^T - I| = {err:.1e}")
    c = rng.normal(size=(25, 3))
    tr = best(lambda: rotate_coeffs(c, R), 1000)
    print(f"  rotate_coeffs (25, 3): {tr * 1e6:8.1f} us per call (includes building the blocks)")


if __name__ == "__main__":
    main()
