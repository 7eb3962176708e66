"""Live relighting and interreflection costs (prints only; nothing is asserted).

1. Live relight of a large baked grid (default 1M vertices, order 5) when the
   world's Mapping rotation changes, against the limit measured in the same run:
   one float32 (V x 25) @ (25 x 3) matmul plus one ``foreach_set`` of the RGBA
   ``prt_relit`` attribute.  The live figure is the handler's own work (world
   signature, the rotate_coeffs from the cached projection, matmul, clamp, checks,
   write), from ``live.last_event()``; the second figure is the wall time of the
   whole ``view_layer.update()`` that triggered it.
2. Interreflection on Suzanne (subdivided once) over a plane, forest HDRI,
   order 5, 128 rays: the shadowed bake, the gather (hit-recording rays) and the
   time per bounce.

Run: .venv/bin/python benchmarks/bench_live.py [--grid 1000] [--repeat 5] [--skip-bounce]
"""
import argparse
import importlib
import json
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="prt_user_"))


def mod(ext, name):
    return importlib.import_module(f"{ext.__name__}.{name}")


def bench_live(ext, grid, repeat):
    import bpy
    import bmesh
    storage = mod(ext, "blender.storage")
    transfer = mod(ext, "core.transfer")
    live = mod(ext, "live")
    demo = mod(ext, "evaluation.demo_scene")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    world = demo.make_world(scene, demo.bundled_hdri("forest"))
    mapping = next(n for n in world.node_tree.nodes if n.type == 'MAPPING')
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=grid, y_segments=grid, size=10.0)
    # a gentle bump, so the normals (hence the relit colours) vary
    for v in bm.verts:
        v.co.z = 0.3 * np.sin(v.co.x) * np.cos(v.co.y)
    me = bpy.data.meshes.new("Grid")
    bm.to_mesh(me)
    bm.free()
    obj = bpy.data.objects.new("Grid", me)
    scene.collection.objects.link(obj)
    nv = len(me.vertices)
    # The transfer is written directly (an unshadowed bake of 1M vertices would
    # also estimate truncation at order 10, which is not what is measured here).
    normals = np.empty(nv * 3, dtype=np.float32)
    me.vertex_normals.foreach_get("vector", normals)
    t = transfer.unshadowed_transfer(normals.reshape(nv, 3).astype(np.float64), 5)
    storage.write_bake(me, t, np.zeros((nv, 3), dtype=np.float32),
                       {"order": 5, "mode": "UNSHADOWED", "rays": 0, "seed": 0, "dering": "AUTO",
                        "object": obj.name, "bake_id": "bench-live"})   # as a bake writes it
    del t
    scene.prt_lighting.live = True            # first live relight: reads the transfer once

    # The limit: matmul + foreach_set, on the same data.
    t32, _ = storage.read_transfer(me)
    t32 = np.ascontiguousarray(t32)
    lighting = np.random.default_rng(0).normal(size=(25, 3)).astype(np.float32)
    attr = me.color_attributes[storage.RELIT]
    rgba = np.ones((nv, 4), dtype=np.float32)
    base = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = t32 @ lighting
        rgba[:, :3] = out
        attr.data.foreach_set("color", rgba.ravel())
        base.append(time.perf_counter() - t0)
    limit = min(base)

    own, wall, hits = [], [], []
    for i in range(repeat):
        mapping.inputs["Rotation"].default_value[2] = 0.1 * (i + 1)
        t0 = time.perf_counter()
        bpy.context.view_layer.update()
        wall.append(time.perf_counter() - t0)
        ev = live.last_event()
        own.append(ev["seconds"]["total"])
        hits.append(ev["cache_hit"])
    print(f"live relight, {nv:,} vertices, order 5 (best of {repeat}):")
    print(f"  limit (matmul + foreach_set)      {limit * 1e3:8.1f} ms")
    print(f"  live handler (rotation)           {min(own) * 1e3:8.1f} ms   ratio {min(own) / limit:.2f}"
          f"   (median {np.median(own) / limit:.2f})")
    print(f"  whole view_layer.update()         {min(wall) * 1e3:8.1f} ms   ratio {min(wall) / limit:.2f}")
    print(f"  projection cache hits             {sum(hits)}/{len(hits)}")
    ev = live.last_event()
    print("  last event seconds:", json.dumps({k: round(v * 1e3, 2) for k, v in ev["seconds"].items()}),
          "(ms)")


def bench_bounce(ext, rays):
    import bpy
    demo = mod(ext, "evaluation.demo_scene")
    from blender_helpers import select_only
    scene, objects = demo.build(hdri="forest")
    select_only(bpy.context, objects)
    nv = sum(len(o.data.vertices) for o in objects)
    t0 = time.perf_counter()
    bpy.ops.prt.bake(mode='SHADOWED', order=5, rays=rays)
    shadowed = time.perf_counter() - t0
    t0 = time.perf_counter()
    bpy.ops.prt.bake(mode='INTERREFLECTED', order=5, rays=rays, bounces=3)
    total = time.perf_counter() - t0
    meta = json.loads(objects[0].data["_prt_lighting"])
    info = meta["last_bake"]["interreflection"]
    per = info["seconds_per_bounce"]
    print(f"interreflection, demo scene ({nv:,} vertices), order 5, {rays} rays, 3 bounces:")
    print(f"  shadowed bake                     {shadowed:8.2f} s")
    print(f"  interreflected bake               {total:8.2f} s")
    print(f"  gather ({info['gather_rays']:,} rays, {info['gather_hits']:,} hits, "
          f"{info['gather_entries']:,} entries)  {info['seconds_gather']:6.2f} s")
    print(f"  per bounce                        {np.mean(per) * 1e3:8.1f} ms  ({', '.join(f'{x * 1e3:.1f}' for x in per)})")
    print(f"  channels stored                   {info['channels']}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", type=int, default=1000, help="grid segments per side (1000: ~1M vertices)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--rays", type=int, default=128)
    ap.add_argument("--skip-bounce", action="store_true")
    ap.add_argument("--skip-live", action="store_true")
    args = ap.parse_args()
    import cli
    ext = cli.load_checkout_as_extension()
    if not args.skip_live:
        bench_live(ext, args.grid, args.repeat)
    if not args.skip_bounce:
        bench_bounce(ext, args.rays)


if __name__ == "__main__":
    main()
