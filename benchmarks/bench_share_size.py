"""How big a farm share may be (issue 24): the peak memory and wall time of one
share task, and of the merge, as a function of the scene's and the share's vertex
counts (prints only; no asserts).

The scene is bench_scale's memory scene: a smooth UV sphere over a flat grid, half
the vertices each, forest HDRI, default settings, order 5, saved once per size.
Each share is the farm task's own command, run here as a child process:
``python cli.py bake FILE --objects Sphere,Grid --chunk I/N --chunk-out part.npz``
(what a Worker runs, through Blender instead of Python); its peak RSS is the
child's ``ru_maxrss`` (os.wait4), its time the wall time of the whole command
(Python, bpy, the file, the world, the BVH, the share's rays).  The merge is
``python cli.py merge parts --blend FILE --output out.blend``.  A share of N runs
share 0 only (the shares are interleaved blocks of 64 vertices: they cost the
same); N = 1 is the whole bake in one share.

Run: .venv/bin/python benchmarks/bench_share_size.py [--vertices 100000,400000] [--shares 1,4,16]
     [--merge]
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "tests"))


def scene_file(M, folder, vertices):
    """Save the sphere-over-grid scene of about ``vertices`` vertices; (path, count)."""
    import bpy
    import bench_scale
    from blender_helpers import fast_uv_sphere
    side = int(round(np.sqrt(vertices / 2)))
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    M["demo_scene"].make_world(scene, M["demo_scene"].bundled_hdri("forest"))
    ball = bpy.data.objects.new("Sphere", fast_uv_sphere("Sphere", side, side))
    ball.location.z = 1.05
    scene.collection.objects.link(ball)
    ground = bpy.data.objects.new("Grid", bench_scale.fast_grid("Grid", side, 8.0))
    scene.collection.objects.link(ground)
    nv = len(ball.data.vertices) + len(ground.data.vertices)
    path = os.path.join(folder, f"scene_{nv}.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False)
    return path, nv


def run(cmd):
    """(wall seconds, peak RSS bytes) of a child process; SystemExit when it fails."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    t = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{out.decode()[-3000:]}")
    return t, usage.ru_maxrss * 1024


def bare_blender(path):
    """Peak RSS of Python with bpy and the file open, nothing baked (what the meshes
    and Blender hold before a share starts)."""
    code = ("import bpy, sys; bpy.ops.wm.open_mainfile(filepath=sys.argv[1]); "
            "bpy.context.evaluated_depsgraph_get()")
    return run([sys.executable, "-c", code, path])[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vertices", default="100000,400000", help="scene sizes, comma-separated")
    ap.add_argument("--shares", default="1,4,16", help="share counts N (share 0 of N is run)")
    ap.add_argument("--merge", action="store_true", help="also merge N = max(--shares) (runs every share)")
    a = ap.parse_args()
    import bench_scale
    M = bench_scale.load()
    cli = os.path.join(ROOT, "cli.py")
    print(f"bench_share_size: {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"{'scene V':>10} {'N':>4} {'share V':>10} {'wall s':>8} {'peak MB':>8} {'over bare MB':>12} "
          f"{'B/scene V':>10} {'load':>5}")
    with tempfile.TemporaryDirectory(prefix="share_size_") as folder:
        for vertices in [int(v) for v in a.vertices.split(",")]:
            path, nv = scene_file(M, folder, vertices)
            bare = bare_blender(path)
            print(f"{nv:>10,} {'-':>4} {'(open)':>10} {'':>8} {bare / 2**20:>8.0f}")
            shares = [int(n) for n in a.shares.split(",")]
            for n in shares:
                part = os.path.join(folder, f"part_{nv}_{n}_0.npz")
                t, peak = run([sys.executable, cli, "bake", path, "--objects", "Sphere,Grid",
                               "--chunk", f"0/{n}", "--chunk-out", part])
                print(f"{nv:>10,} {n:>4} {nv // n:>10,} {t:>8.1f} {peak / 2**20:>8.0f} "
                      f"{(peak - bare) / 2**20:>12.0f} {(peak - bare) / nv:>10.0f} {os.getloadavg()[0]:>5.1f}",
                      flush=True)
            if a.merge:
                n = max(shares)
                parts = [os.path.join(folder, f"part_{nv}_{n}_{i}.npz") for i in range(n)]
                for i in range(1, n):
                    run([sys.executable, cli, "bake", path, "--objects", "Sphere,Grid",
                         "--chunk", f"{i}/{n}", "--chunk-out", parts[i]])
                size = sum(os.path.getsize(p) for p in parts)
                t, peak = run([sys.executable, cli, "merge", *parts, "--blend", path,
                               "--output", os.path.join(folder, "merged.blend")])
                print(f"  merge of {n} parts ({size / 2**20:.0f} MB, {size / nv:.0f} B/vertex): {t:.1f} s, "
                      f"peak {peak / 2**20:.0f} MB, {(peak - bare) / 2**20:.0f} MB over the open file "
                      f"({(peak - bare) / nv:.0f} B/vertex)", flush=True)
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
