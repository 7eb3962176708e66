"""Benchmark: reading and projecting a large equirect HDRI.

Writes a synthetic 4096 x 2048 float32 (and half) EXR to a temp dir, then
prints the seconds for read_exr, for project_equirect at orders 5 and 10 with
and without the automatic downsample, for the downsample alone, for a mirror
ball, and for AUTO deringing.  Prints figures only; asserts nothing about time.

    .venv/bin/python benchmarks/bench_projection.py [--width 4096] [--repeat 3]
"""
import argparse
import math
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from core.dering import dering  # noqa: E402
from core.hdri import read_exr, sanitize, write_exr  # noqa: E402
from core.projection import (  # noqa: E402
    downsample_area,
    equirect_directions,
    project_equirect,
    project_mirror_ball,
    required_resolution,
)


def best_of(fn, repeat):
    times = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def synthetic_sky(H, W):
    """Sky gradient, a sun of 5e4 (about 0.5 degrees) and some noise, float32."""
    rng = np.random.default_rng(0)
    img = np.empty((H, W, 3), np.float32)
    sun = np.array([0.4, -0.6, 0.5])
    sun /= np.linalg.norm(sun)
    for r0 in range(0, H, 256):                      # row blocks keep memory low
        d = equirect_directions(min(256, H - r0), W)  # directions of these rows: recompute theta
        theta = (np.arange(r0, r0 + d.shape[0]) + 0.5) * math.pi / H
        phi = math.pi - 2 * math.pi * (np.arange(W) + 0.5) / W
        st = np.sin(theta)[:, None]
        d = np.stack(np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), np.cos(theta)[:, None]), -1)
        base = (1.0 + 0.6 * d[..., 2:3]) * np.array([0.5, 0.7, 1.0])
        glow = 5e4 * (d @ sun > math.cos(math.radians(0.5)))[..., None]
        img[r0:r0 + d.shape[0]] = base + glow + 0.05 * rng.random(d.shape)
    return img


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=4096)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    W = args.width
    H = W // 2
    print(f"synthetic equirect {W} x {H}, float32 RGB; best of {args.repeat}")
    img = synthetic_sky(H, W)
    with tempfile.TemporaryDirectory(prefix="prt_bench_") as tmp:
        for half in (False, True):
            path = os.path.join(tmp, f"sky_{'half' if half else 'float'}.exr")
            t = time.perf_counter()
            write_exr(path, img, half=half)
            t_write = time.perf_counter() - t
            t_read, got = best_of(lambda: read_exr(path), args.repeat)
            t_san, _ = best_of(lambda: sanitize(got), 1)
            if not half:
                img = got                          # project what the float file holds
            print(f"  {'half ' if half else 'float'} EXR {os.path.getsize(path) / 1e6:7.1f} MB:"
                  f" write {t_write:6.3f} s, read_exr {t_read:6.3f} s, sanitize {t_san:6.3f} s")

    print("project_equirect (exact O(H W L) quadrature):")
    full = {}
    for order in (5, 10):
        t_full, c_full = best_of(lambda: project_equirect(img, order, downsample=False), args.repeat)
        t_auto, c_auto = best_of(lambda: project_equirect(img, order), args.repeat)
        full[order] = c_full
        err = np.linalg.norm(c_auto - c_full) / np.linalg.norm(c_full)
        print(f"  order {order:2d}: full res {t_full:6.3f} s | downsample=True {t_auto:6.3f} s"
              f" (required {required_resolution(order)}), relative difference {err:.2e}")
    Hr, Wr = required_resolution(10)
    t_ds, small = best_of(lambda: downsample_area(img, H // 8, W // 8), args.repeat)
    t_dsf, _ = best_of(lambda: downsample_area(img, Hr, Wr), args.repeat)
    print(f"  downsample_area alone: integer factor 8 {t_ds:6.3f} s, fractional to {Hr}x{Wr} {t_dsf:6.3f} s")
    for order in (5, 10):
        t_small, _ = best_of(lambda: project_equirect(small, order, downsample=False), args.repeat)
        print(f"  order {order:2d} on the {small.shape[1]}x{small.shape[0]} map: {t_small * 1e3:7.2f} ms")

    S = 1024
    ball = np.ones((S, S, 3), np.float32)
    for order in (5, 10):
        t_mb, _ = best_of(lambda: project_mirror_ball(ball, order, downsample=False), 1)
        t_mba, _ = best_of(lambda: project_mirror_ball(ball, order), 1)
        print(f"  project_mirror_ball {S}x{S} order {order:2d}: full {t_mb:6.3f} s, downsample=True {t_mba:6.3f} s")

    for order in (5, 10):
        t_dr, (_, info) = best_of(lambda: dering(full[order], "AUTO"), 1)
        print(f"  dering AUTO order {order:2d}: {t_dr:6.3f} s (min {info['min_before']:.3g} ->"
              f" {info['min_after']:.3g}, cutoff {info['cutoff']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
