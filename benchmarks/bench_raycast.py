"""Ray casting: a bare BVHTree.ray_cast loop against the occlusion callback (prints only).

Scene: Suzanne subdivided once (Subdivision Surface applied, about 2k vertices) over
a ground plane. Every vertex casts 256 cosine-weighted rays about its normal, in
chunks of 64 vertices, as the transfer estimator does. The bare loop casts the very
same rays (same origins, same directions) from pre-made lists; the callback also
pays for converting the numpy directions, the self-hit rules and the result array.

Both rates are given in wall-clock and in CPU time: on a busy shared machine the CPU
time ratio is the steadier one.

Run: .venv/bin/python benchmarks/bench_raycast.py [--rays 256] [--chunk 64] [--repeat 5]
"""
import argparse
import importlib
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="prt_user_"))


def cosine_directions(normals, rays, rng):
    """(V, rays, 3) cosine-weighted Fibonacci directions, randomly turned per vertex."""
    i = np.arange(rays) + 0.5
    r = np.sqrt(i / rays)
    spin = rng.uniform(0, 2 * np.pi, size=(len(normals), 1))
    phi = 2 * np.pi * ((i * (np.sqrt(5) - 1) / 2) % 1.0) + spin
    x, y, z = r * np.cos(phi), r * np.sin(phi), np.broadcast_to(np.sqrt(1 - r * r), phi.shape)
    a = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    t = np.cross(normals, a)
    t /= np.linalg.norm(t, axis=1)[:, None]
    b = np.cross(normals, t)
    return x[..., None] * t[:, None] + y[..., None] * b[:, None] + z[..., None] * normals[:, None]


def build_scene(levels=1):
    import bmesh
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    bm = bmesh.new()
    bmesh.ops.create_monkey(bm)
    me = bpy.data.meshes.new("Suzanne")
    bm.to_mesh(me)
    bm.free()
    suzanne = bpy.data.objects.new("Suzanne", me)
    scene.collection.objects.link(suzanne)
    suzanne.modifiers.new("Subdivision", 'SUBSURF').levels = levels
    dg = bpy.context.evaluated_depsgraph_get()
    applied = bpy.data.meshes.new_from_object(suzanne.evaluated_get(dg))
    suzanne.modifiers.clear()
    suzanne.data = applied
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=5.0)
    plane = bpy.data.meshes.new("Plane")
    bm.to_mesh(plane)
    bm.free()
    ground = bpy.data.objects.new("Plane", plane)
    scene.collection.objects.link(ground)
    ground.location = (0, 0, -1.0)
    return suzanne


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rays", type=int, default=256)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    import bpy
    import cli
    ext = cli.load_checkout_as_extension()
    G = importlib.import_module(ext.__name__ + ".blender.geometry")

    suzanne = build_scene()
    builds = []
    for _ in range(args.repeat):
        geo = G.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get())
        builds.append(geo.seconds)
    tgt = geo.target(suzanne)
    V, R, K = tgt.vertex_count, args.rays, args.chunk
    dirs = cosine_directions(tgt.normals, R, np.random.default_rng(1))
    chunks = [np.arange(s, min(s + K, V)) for s in range(0, V, K)]
    total = V * R

    print(f"bench_raycast: Suzanne (subdivided once) over a plane, {V} vertices, "
          f"{geo.num_polygons} triangles in the BVH, {R} rays/vertex, chunks of {K}")
    print(f"  BVH build (from_depsgraph): best {min(builds) * 1e3:.1f} ms of {args.repeat}")

    # The same rays, as lists, for the bare loop.
    origins = np.repeat(tgt.ray_origins(np.arange(V)), R, axis=0)
    flat_dirs = dirs.reshape(-1, 3)

    for label, clock in (("wall", time.perf_counter), ("CPU", time.process_time)):
        bare, callback = [], []
        for _ in range(args.repeat):   # interleaved, so load changes hit both alike
            bare.append(G.bare_raycast_rate(geo.bvh, origins, flat_dirs, clock=clock))
            before = tgt.cast_count
            t0 = clock()
            out = [tgt.occlusion(ids)(dirs[ids]) for ids in chunks]
            callback.append(total / max(clock() - t0, 1e-9))
            casts = tgt.cast_count - before
            blocked = np.concatenate(out).mean()
        b, c = max(bare), max(callback)
        print(f"  [{label:4s} time] bare ray_cast loop {b / 1e6:.3f} M rays/s, occlusion callback "
              f"{c / 1e6:.3f} M rays/s (best of {args.repeat}): bare / callback = {b / c:.3f}x "
              f"(target: within 1.25x)")
    print(f"  re-casts past adjacent faces: {casts - total} = {(casts - total) / total:.2%} of the rays")
    print(f"  rays blocked: {blocked:.1%}")
    print(f"  a {V}-vertex bake at {R} rays: ~{total / c:.2f} s of ray casting")

    build_scene(levels=3)   # the same scene, finer: BVH build time as the mesh grows
    dg = bpy.context.evaluated_depsgraph_get()
    big = [G.SceneGeometry.from_depsgraph(dg) for _ in range(args.repeat)]
    print(f"  BVH build, Suzanne subdivided 3 times: {big[0].num_polygons} triangles in "
          f"{min(g.seconds for g in big) * 1e3:.1f} ms (best of {args.repeat})")


if __name__ == "__main__":
    main()
