"""A large-mesh UNSHADOWED bake and relight: time and peak memory (prints only).

Scene: one UV sphere of about --vertices vertices (default 1M) under a constant
world, baked UNSHADOWED at --order (default 5) through the same BakeJob the
operators use, then relit with ``relight_job.relight_objects``. Printed per stage:
wall time, the job's own stage seconds, and the resident memory: the peak above
the baseline (RSS sampled every 5 ms by a thread, plus ru_maxrss). The baseline is
the process after the mesh is built, so the figures are what the bake and the
relight themselves add. The result is checked against the closed form (albedo x
constant for a constant world), so a fast wrong answer cannot pass.

Run: .venv/bin/python benchmarks/bench_large_mesh.py [--vertices 1000000] [--order 5]
"""
import argparse
import math
import os
import resource
import sys
import tempfile
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="prt_user_"))

MB = 1024.0 * 1024.0


def rss_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakRSS:
    """Peak resident memory while the block runs, sampled by a thread."""

    def __init__(self, period=0.005):
        self.period = period

    def __enter__(self):
        self.base = rss_bytes()
        self.peak = self.base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        self.t0 = time.perf_counter()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, rss_bytes())
            time.sleep(self.period)

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, rss_bytes())
        self.added = self.peak - self.base


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vertices", type=int, default=1_000_000)
    ap.add_argument("--order", type=int, default=5)
    args = ap.parse_args(argv)

    import bpy
    import cli
    from blender_helpers import constant_world, diffuse_material, fast_uv_sphere, relit_colors, select_only
    ext = cli.load_checkout_as_extension()
    bake_job = sys.modules[ext.__name__ + ".bake.job"]
    bake_settings = sys.modules[ext.__name__ + ".bake.settings"]
    relight_job = sys.modules[ext.__name__ + ".bake.relight_job"]

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    rgb, albedo = np.array([0.5, 1.0, 2.0]), np.array([0.2, 0.4, 0.8])
    constant_world(scene, tuple(rgb), strength=1.0)
    seg = int(round(math.sqrt(args.vertices)))
    t0 = time.perf_counter()
    obj = bpy.data.objects.new("Big", fast_uv_sphere("Big", seg, seg))
    scene.collection.objects.link(obj)
    print(f"mesh built in {time.perf_counter() - t0:.1f} s (foreach_set; the UV sphere primitive "
          f"is far slower)")
    diffuse_material(obj, albedo, "Diffuse")               # albedo exactly this colour
    select_only(bpy.context, [obj])
    nv = len(obj.data.vertices)
    maxrss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(f"mesh: {nv} vertices, {len(obj.data.polygons)} faces; order {args.order}; "
          f"process RSS before the bake {rss_bytes() / MB:.0f} MB")

    settings = bake_settings.BakeSettings(mode='UNSHADOWED', order=args.order)
    with PeakRSS() as bake:
        job = bake_job.BakeJob(bpy.context, [obj], settings)
        for _ in job.steps():
            pass
        report = job.commit()
    with PeakRSS() as relight:
        relight_job.relight_objects(scene, [obj])
    maxrss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    got = relit_colors(obj.data)
    err = float(np.abs(got - albedo * rgb).max() / np.abs(albedo * rgb).max())
    stages = report["objects"][0]["seconds"]
    print(f"bake:    {bake.seconds:6.2f} s wall, peak RSS +{bake.added / MB:6.0f} MB "
          f"({bake.added / nv:.0f} bytes/vertex)")
    print("         job stages: " + ", ".join(f"{k} {v:.3f}" for k, v in report.get("seconds", {}).items()
                                              if not k.startswith("world_")))
    print("         object stages: " + ", ".join(f"{k} {v:.3f}" for k, v in stages.items()
                                                 if not k.startswith("world_")))
    print(f"relight: {relight.seconds:6.2f} s wall, peak RSS +{relight.added / MB:6.0f} MB "
          f"({relight.added / nv:.0f} bytes/vertex)")
    print(f"ru_maxrss: {maxrss0 / MB:.0f} MB before, {maxrss1 / MB:.0f} MB after")
    print(f"max relative error against albedo x constant: {err:.2e}")
    return 0 if err < 1e-5 else 1


if __name__ == "__main__":
    sys.exit(main())
