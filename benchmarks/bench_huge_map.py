"""An 8192 x 4096 EXR world: time and peak memory of reading and projecting it (prints only).

The map (a smooth sky plus a one-texel sun, half floats, written once to a temporary
folder) is read the way a bake reads it: Blender image -> Environment Texture ->
blender.world.world_lighting (OpenEXR reader, sanitize in place,
projection by rows), with the sun detection off and on (the default bake's AUTO).
Printed per run: wall time by stage, the tracemalloc peak of numpy/Python memory
and the resident-memory peak above the process before the call (RSS sampled every
5 ms), each also as a multiple of the float32 image (402 MB).

Run: .venv/bin/python benchmarks/bench_huge_map.py [--width 8192] [--order 5]
"""
import argparse
import gc
import os
import sys
import tempfile
import time
import tracemalloc

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="prt_user_"))

from bench_large_mesh import MB, PeakRSS  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=8192)
    ap.add_argument("--order", type=int, default=5)
    args = ap.parse_args(argv)
    W, H = args.width, args.width // 2

    import bpy
    import cli
    ext = cli.load_checkout_as_extension()
    world = sys.modules[ext.__name__ + ".blender.world"]
    cache = sys.modules[ext.__name__ + ".blender.cache"]
    hdri = sys.modules[ext.__name__ + ".core.hdri"]

    folder = tempfile.mkdtemp(prefix="prt_huge_")
    path = os.path.join(folder, f"huge_{W}x{H}.exr")
    t0 = time.perf_counter()
    theta = (np.arange(H) + 0.5) * np.pi / H
    img = np.empty((H, W, 3), dtype=np.float16)
    img[:] = (1.0 + 0.5 * np.cos(theta)).astype(np.float16)[:, None, None]
    img[H // 4, W // 3] = 6e4
    hdri.write_exr(path, img, half=True)
    del img
    print(f"wrote {path} ({os.path.getsize(path) / MB:.1f} MB) in {time.perf_counter() - t0:.1f} s")
    image_bytes = H * W * 3 * 4

    for suns in ('OFF', 'AUTO'):
        bpy.ops.wm.read_homefile(use_empty=True)
        cache.clear_all()
        scene = bpy.context.scene
        w = bpy.data.worlds.new("W")
        scene.world = w
        if w.node_tree is None:
            w.use_nodes = True
        nt = w.node_tree
        bg = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeBackground")
        env = nt.nodes.new("ShaderNodeTexEnvironment")
        env.image = bpy.data.images.load(path, check_existing=False)
        nt.links.new(env.outputs["Color"], bg.inputs["Color"])
        gc.collect()
        tracemalloc.start()
        with PeakRSS() as rss:
            c, info = world.world_lighting(scene, args.order, dering='AUTO', cache=False, suns=suns)
        _, traced = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        stages = ", ".join(f"{k} {v:.2f} s" for k, v in info["seconds"].items())
        print(f"suns {suns:4s}: {rss.seconds:5.2f} s ({stages}); traced peak {traced / MB:5.0f} MB "
              f"= {traced / image_bytes:.2f} x image; RSS peak +{rss.added / MB:5.0f} MB "
              f"= {rss.added / image_bytes:.2f} x image; reader {info['reader']}, "
              f"{len(info.get('suns') or [])} sun(s)")
        assert np.all(np.isfinite(c))
    os.remove(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
