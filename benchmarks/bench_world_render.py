"""What the world render costs (blender/world_render.py): render time at each
resolution against the direct path's read-and-project time, in the same run
(prints a table; nothing is asserted).

Baseline: Blender's bundled ``forest`` HDRI (1024 x 512 EXR) through the direct
Environment Texture chain, read and projected at order 5 with every cache
cleared (world_lighting's capture + projection + dering).  Then, per world
(evaluation/worlds.py), the map rendered by Cycles with every cache cleared, at
PREVIEW (32 rows, what live relighting shows while the user drags) and FULL for
orders 5, 24 and 40 (128, 256 and 512 coarse rows); each row gives the render's
seconds (coarse pass, fine crops and cores, reading and composing), the number
of Cycles renders, the final map size, and the ratio to the baseline.

Run: .venv/bin/python benchmarks/bench_world_render.py [--worlds sky,graded_hdri,procedural]
     [--repeats 2]
"""
import argparse
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="prt_user_"))

CASES = (("PREVIEW", 5), ("FULL", 5), ("FULL", 24), ("FULL", 40))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", default="sky,graded_hdri,procedural")
    ap.add_argument("--repeats", type=int, default=2, help="best of this many (each from cold caches)")
    args = ap.parse_args(argv)
    import bpy
    import cli
    from blender_helpers import module
    ext = cli.load_checkout_as_extension()
    world, world_render = module(ext, "world"), module(ext, "world_render")
    cache, demo, worlds = module(ext, "cache"), module(ext, "demo_scene"), module(ext, "worlds")

    class Source:                       # a stand-in scene: the quality of the render
        def __init__(self, scene, quality):
            self.name, self.world, self.frame_current = scene.name, scene.world, scene.frame_current
            self.prt_world_quality = quality

    def best(fn):
        out = None
        for _ in range(max(1, args.repeats)):
            cache.clear_all()
            t0 = time.perf_counter()
            info = fn()
            dt = time.perf_counter() - t0
            if out is None or dt < out[0]:
                out = (dt, info)
        return out

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    demo.make_world(scene, demo.bundled_hdri("forest"))
    base, info = best(lambda: world.world_lighting(scene, 5)[1])
    print(f"Blender {bpy.app.version_string}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    print(f"direct path, forest 1024x512, order 5: {base * 1000:.0f} ms "
          f"(read {info['seconds']['capture'] * 1000:.0f}, project {info['seconds']['projection'] * 1000:.0f})")
    print(f"{'world':<14} {'quality':<8} {'order':>5} {'map':>10} {'renders':>7} {'render s':>9} "
          f"{'x direct':>9}")
    for name in args.worlds.split(","):
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        worlds.WORLDS[name](scene)
        for quality, order in CASES:
            def run():
                env = world.read_environment(Source(scene, quality), load_image=True, order=order)
                return env.source["render"]
            dt, facts = best(run)
            size = "x".join(str(x) for x in facts["resolution"])
            print(f"{name:<14} {quality:<8} {order:>5} {size:>10} {facts['renders']:>7} {dt:>9.2f} "
                  f"{dt / base:>9.1f}", flush=True)
    print(f"rendered {world_render.render_count()} maps")


if __name__ == "__main__":
    main()
