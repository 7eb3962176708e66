"""Transfer error against ray count, for the two samplers, and relight throughput
(prints only; no asserts).

Scene: K random unit normals, each under its own analytic occluder, the half-space
{w.z < h} with h uniform in [-0.7, 0.7] (so most hemispheres have one straight
shadow edge), order 5.  The reference transfer is a numerical integral (outer over
z split at the clamped cosine's arc changes, inner Gauss-Legendre over the visible
arc; it agrees with scipy's quad_vec to 1e-12, see tests/test_core_transfer.py).

Printed:
  1. relative RMS transfer-coefficient error (RMS over vertices and coefficients,
     divided by the RMS reference coefficient), mean over seeds, for iid
     cosine-weighted rays ("random") and our low-discrepancy set, R = 16..4096,
     with the local log-log slope;
  2. how many times fewer rays the low-discrepancy set needs for the error the
     random set has at R (interpolated in log-log on the low-discrepancy curve);
  3. the same errors for the brief's pure control variate Tu - (pi/R) sum occ Y,
     against the estimator used (see core/transfer.py);
  4. calibration of relit_std: real RMS relit error / RMS relit_std;
  5. core time per ray of shadowed_transfer (trivial occlusion callback);
  6. relight throughput at 1M x 25 (float32 and float64 transfer).

Run: .venv/bin/python benchmarks/bench_sampling.py [--vertices 200] [--seeds 3]
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests"))

from core import sampling as S  # noqa: E402
from core.relight import relight  # noqa: E402
from core.sh import eval_sh  # noqa: E402
from core.transfer import shadowed_transfer, unshadowed_transfer  # noqa: E402
from test_core_transfer import ref_halfspace  # noqa: E402  (the tests' closed-form reference)

ORDER = 5
RAYS = [16, 32, 64, 128, 256, 512, 1024, 2048, 4096]


def pure_cv(normals, h, rays, seeds, sampler):
    """Tu - (pi/R) sum_k occ_k Y(w_k), the plain control variate, for comparison."""
    gen = S.cosine_hemisphere if sampler == "low_discrepancy" else S.random_cosine_hemisphere
    out = unshadowed_transfer(normals, ORDER)
    step = max(1, 2_000_000 // (rays * ORDER * ORDER))
    for a in range(0, len(normals), step):
        b = min(len(normals), a + step)
        d = gen(rays, normals[a:b], seeds[a:b])
        occ = d[..., 2] < h[a:b, None]
        out[a:b] -= (np.pi / rays) * np.einsum("kr,krn->kn", occ, eval_sh(d, ORDER))
    return out


def loglog_rays_for(err_curve, rays, target):
    """Rays at which a decreasing error curve reaches target (log-log interpolation);
    None if target is outside the curve."""
    le, lr = np.log(err_curve), np.log(rays)
    for i in range(len(rays) - 1):
        if le[i] >= np.log(target) >= le[i + 1]:
            t = (np.log(target) - le[i]) / (le[i + 1] - le[i])
            return float(np.exp(lr[i] + t * (lr[i + 1] - lr[i])))
    return None


def best_and_median(fn, repeat=9):
    fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts), float(np.median(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--vertices", type=int, default=200)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--relight-only", action="store_true", help="only part 6")
    args = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.2f} (2-core machine: timings are noisy under load)")
    if args.relight_only:
        return bench_relight(np.random.default_rng(0))

    rng = np.random.default_rng(12345)
    k = args.vertices
    normals = rng.normal(size=(k, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    h = rng.uniform(-0.7, 0.7, k)
    band = np.repeat(np.arange(ORDER), 2 * np.arange(ORDER) + 1)
    lighting = rng.normal(size=(ORDER * ORDER, 3)) / (1.0 + band[:, None]) ** 1.5
    lighting[0] += 2.0
    t0 = time.perf_counter()
    ref = np.array([ref_halfspace(normals[i], h[i], ORDER) for i in range(k)])
    ref_rms = np.sqrt(np.mean(ref ** 2))
    relit_ref = ref @ lighting / np.pi
    print(f"{k} vertices, half-space occluders h in [-0.7, 0.7], order {ORDER}, "
          f"{args.seeds} seeds; reference in {time.perf_counter() - t0:.1f} s")

    def occluded(dirs):
        return dirs[..., 2] < h[:, None]

    err = {s: [] for s in S.SAMPLERS}
    cv = {s: [] for s in S.SAMPLERS}
    calib = {s: [] for s in S.SAMPLERS}
    core_time = {}
    for sampler in S.SAMPLERS:
        for rays in RAYS:
            e, c, re, sd = [], [], [], []
            t = time.perf_counter()
            for seed in range(args.seeds):
                seeds = S.vertex_seeds(1000 + seed, np.arange(k))
                res = shadowed_transfer(normals, ORDER, rays, occluded, seeds, lighting, sampler=sampler)
                e.append(np.sqrt(np.mean((res.transfer - ref) ** 2)))
                re.append(res.transfer @ lighting / np.pi - relit_ref)
                sd.append(res.relit_std)
                if rays in (64, 256, 1024, 4096):
                    c.append(np.sqrt(np.mean((pure_cv(normals, h, rays, seeds, sampler) - ref) ** 2)))
            core_time[sampler, rays] = (time.perf_counter() - t) / (args.seeds * k * rays)
            err[sampler].append(np.mean(e) / ref_rms)
            cv[sampler].append(np.mean(c) / ref_rms if c else None)
            calib[sampler].append(np.sqrt(np.mean(np.square(re))) / np.sqrt(np.mean(np.square(sd))))

    print("\n1. relative RMS transfer error (slope = d log err / d log R)")
    print(f"{'rays':>6} {'random':>10} {'slope':>6} {'low-disc':>10} {'slope':>6} {'ratio':>6}")
    for i, rays in enumerate(RAYS):
        sl = {s: (np.log(err[s][i] / err[s][i - 1]) / np.log(2) if i else float("nan")) for s in S.SAMPLERS}
        print(f"{rays:>6} {err['random'][i]:>10.3e} {sl['random']:>6.2f} "
              f"{err['low_discrepancy'][i]:>10.3e} {sl['low_discrepancy']:>6.2f} "
              f"{err['random'][i] / err['low_discrepancy'][i]:>6.1f}")

    print("\n2. rays the low-discrepancy set needs for the random set's error at R")
    for i, rays in enumerate(RAYS):
        need = loglog_rays_for(np.array(err["low_discrepancy"]), np.array(RAYS), err["random"][i])
        if need is None:
            print(f"{rays:>6}: random error {err['random'][i]:.3e} is below the LD curve's range "
                  f"(LD at 16 rays: {err['low_discrepancy'][0]:.3e}); factor > {rays / 16:.0f}"
                  if err["random"][i] < err["low_discrepancy"][-1] else
                  f"{rays:>6}: LD reaches random's error below 16 rays; factor > {rays / 16:.1f}")
        else:
            print(f"{rays:>6}: {need:7.1f} rays  -> {rays / need:5.1f}x fewer")

    print("\n3. pure control variate (brief) vs the estimator used (relative RMS error)")
    print(f"{'rays':>6} {'random CV':>10} {'used':>10} {'LD CV':>10} {'used':>10}")
    for i, rays in enumerate(RAYS):
        if cv["random"][i] is not None:
            print(f"{rays:>6} {cv['random'][i]:>10.3e} {err['random'][i]:>10.3e} "
                  f"{cv['low_discrepancy'][i]:>10.3e} {err['low_discrepancy'][i]:>10.3e}")

    print("\n4. relit_std calibration: real RMS relit error / RMS relit_std")
    print(f"{'rays':>6} {'random':>8} {'low-disc':>9}")
    for i, rays in enumerate(RAYS):
        print(f"{rays:>6} {calib['random'][i]:>8.3f} {calib['low_discrepancy'][i]:>9.3f}")

    print("\n5. shadowed_transfer core time per ray (trivial callback; includes the pure-CV "
          "comparison only at 64/256/1024/4096, so read the other rows)")
    for (sampler, rays), t in core_time.items():
        if rays in (128, 512, 2048):
            print(f"   {sampler:>16} R={rays:>5}: {t * 1e6:.2f} us/ray")

    bench_relight(rng)


def bench_relight(rng):
    print("\n6. relight throughput, 1M x 25 -> (1M, 3) float32 (best / median of 9)")
    v = 1_000_000
    t64 = rng.normal(size=(v, 25))
    t32 = t64.astype(np.float32)
    lig = rng.normal(size=(25, 3))
    alb = rng.uniform(size=(v, 3))
    for name, t, a in [("float32 transfer", t32, 1.0), ("float64 transfer", t64, 1.0),
                       ("float32 + per-vertex albedo", t32, alb)]:
        b, m = best_and_median(lambda: relight(t, lig, a))
        print(f"   {name:>28}: {b * 1e3:6.1f} ms / {m * 1e3:6.1f} ms  ({v / b / 1e6:.0f} Mverts/s best)")
    scale = np.abs(t64) @ np.abs(lig) / np.pi
    for name, t in [("float32", t32), ("float64", t64)]:
        out = relight(t, lig)
        e = np.max(np.abs(out - t.astype(np.float64) @ lig / np.pi) / scale)
        print(f"   {name} error / sum|T_i L_i|: max {e:.1e}")
    print(f"   load average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
