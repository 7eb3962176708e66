"""What the bounce light costs against the shadowed bake, in the same run
(prints only; nothing is asserted).  Issue 16: bake/bounces.py.

Scenes (tests/bounce_scenes.py):
  issue  a white sphere (24 x 12, 266 vertices) beside a red wall (a single quad
         facing away) on a grey floor (a single quad), forest HDRI, only the
         sphere baked; order 5, 128 rays, 2 bounces;
  demo   Suzanne subdivided once over a 48 x 48 grid, both baked (4,413
         vertices), forest; order 5, 128 rays, 3 bounces;
  room   the closed room with two boxes, everything baked, uniform world;
         order 3, 128 rays, 4 bounces.

Per scene, best of --repeat interleaved runs (CPU time, process_time, and wall
time): the shadowed bake, the interreflected bake and their ratio; the
interreflected bake's parts (receivers' rays + sources = "gather", bounces) and
counts (point and vertex sources, their rays).  ``--cycles`` adds the error
of both against a Cycles DIFFUSE DIRECT+INDIRECT+COLOR bake (256 spp, the
same bounce count).  ``--sweep`` measures, on the issue scene, what the
choices of core/bounce_sources.POINT_RATIO and CELL and bake/bounces.POINT_RAYS
cost and give (against Cycles).

Run: .venv/bin/python benchmarks/bench_bounce.py [--scenes issue,demo,room] [--repeat 3] [--cycles] [--sweep]
"""
import argparse
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="prt_user_"))

from blender_helpers import module  # noqa: E402  (the extension's modules by name)


def build(ext, name):
    """(baked objects, objects compared with Cycles, bounces, order)."""
    import bpy
    import bounce_scenes
    from blender_helpers import constant_world
    demo = module(ext, "evaluation.demo_scene")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    if name == "issue":
        sphere, _, _ = bounce_scenes.sphere_wall_floor(bpy)
        demo.make_world(scene, demo.bundled_hdri("forest"))
        return [sphere], [sphere], 2, 5
    if name == "demo":
        _, objs = demo.build("forest", subdivisions=1)
        return objs, objs[:1], 3, 5
    if name == "room":
        objs = bounce_scenes.cornell_room(bpy, cuts=4, opening=0.5)
        constant_world(scene)
        return objs, objs[1:], 4, 3
    raise SystemExit(f"unknown scene {name!r}")


def bake(ext, objs, **kw):
    """(CPU seconds, wall seconds, report) of one bake through BakeJob."""
    import bpy
    job = module(ext, "bake.job").BakeJob(bpy.context, objs,
                                       module(ext, "bake.settings").BakeSettings(skip_unchanged=False, **kw))
    c0, w0 = time.process_time(), time.perf_counter()
    report = job.run()
    return time.process_time() - c0, time.perf_counter() - w0, report


def relit(objs):
    from blender_helpers import relit_colors
    return np.concatenate([relit_colors(o.data) for o in objs])


def cycles(ext, objs, bounces, samples=256):
    import bpy
    c = bpy.context.scene.cycles
    c.max_bounces = c.diffuse_bounces = bounces
    c.glossy_bounces = c.transmission_bounces = c.volume_bounces = c.transparent_max_bounces = 0
    ref = module(ext, "evaluation.references").cycles_bake(bpy.context.scene, objs, samples=samples,
                                                        with_color=True, indirect=True)
    return np.concatenate([ref[o.name] for o in objs])


def run_scene(ext, name, repeat, with_cycles):
    objs, compared, bounces, order = build(ext, name)
    nv = sum(len(o.data.vertices) for o in objs)
    ref = cycles(ext, compared, bounces) if with_cycles else None
    rel = module(ext, "core.error").rel_rmse
    best = {}
    errors = {}
    for _ in range(repeat):
        for mode in ('SHADOWED', 'INTERREFLECTED'):
            cpu, wall, report = bake(ext, objs, mode=mode, order=order, rays=128, bounces=bounces)
            old = best.get(mode)
            if old is None or cpu < old[0]:
                best[mode] = (cpu, wall, report)
            if ref is not None:
                errors[mode] = float(rel(relit(compared), ref))
    sh, ir = best['SHADOWED'], best['INTERREFLECTED']
    info = ir[2]["objects"][0]["interreflection"]
    src = info["sources"]
    print(f"\n[{name}] {nv:,} vertices baked, {bounces} bounces, order {order}, 128 rays")
    print(f"  shadowed bake        {sh[0]:7.2f} s CPU ({sh[1]:.2f} s wall)")
    print(f"  interreflected bake  {ir[0]:7.2f} s CPU ({ir[1]:.2f} s wall)   {ir[0] / sh[0]:.2f}x the shadowed")
    print(f"    gather (receivers' rays + sources) {info['seconds_gather']:.2f} s wall, of which sources "
          f"{src['seconds']:.2f} s; bounces {', '.join(f'{x:.3f}' for x in info['seconds_per_bounce'])} s")
    print(f"    receivers' rays {info['gather_rays']:,} ({info['gather_rays_culled']:,} culled), hits "
          f"{info['gather_hits']:,}, gather entries {info['gather_entries']:,}")
    print(f"    sources: {src['point_sources']:,} points x {src['point_source_rays']} rays, "
          f"{src['vertex_sources']:,} vertices x {src['vertex_source_rays']} rays; cast "
          f"{src['rays_cast']:,}, culled {src['rays_culled']:,}; by depth {src['levels']}")
    if errors:
        print(f"  against Cycles 256 spp: shadowed {errors['SHADOWED']:.4f}, interreflected "
              f"{errors['INTERREFLECTED']:.4f} ({errors['INTERREFLECTED'] / errors['SHADOWED']:.3f}x)")


def sweep(ext):
    """POINT_RATIO, CELL and POINT_RAYS on the issue scene: error against Cycles, cost."""
    import bpy
    import bounce_scenes
    nodes = module(ext, "core.bounce_sources")
    bpass = module(ext, "bake.bounces")
    demo = module(ext, "evaluation.demo_scene")
    rel = module(ext, "core.error").rel_rmse
    saved = nodes.POINT_RATIO, nodes.CELL, bpass.POINT_RAYS
    print("\n[sweep] the issue scene, order 5, 128 rays, 2 bounces; error against Cycles 256 spp; "
          "(ratio, cell, point rays)")
    choices = [(np.inf, 0.5, 32)] + [(r, 0.5, 32) for r in (8.0, 4.0, 2.0, 1.0)] + \
        [(2.0, c, 32) for c in (0.125, 0.25, 1.0)] + [(2.0, 0.5, k) for k in (8, 16, 64)]
    for cuts in (0, 6):
        bpy.ops.wm.read_homefile(use_empty=True)
        sphere, wall, floor = bounce_scenes.sphere_wall_floor(bpy, cuts=cuts)
        demo.make_world(bpy.context.scene, demo.bundled_hdri("forest"))
        objs = [sphere, wall, floor] if cuts else [sphere]
        ref = cycles(ext, [sphere], 2)
        cpu, _, _ = bake(ext, objs, mode='SHADOWED', order=5, rays=128)
        what = "single quads, the sphere baked" if not cuts else f"{cuts + 1} x {cuts + 1} grids, all baked"
        print(f"  wall and floor {what}: shadowed {float(rel(relit([sphere]), ref)):.4f} ({cpu:.2f} s CPU)")
        for ratio, cell, rays in choices:
            nodes.POINT_RATIO, nodes.CELL, bpass.POINT_RAYS = ratio, cell, rays
            cpu, _, report = bake(ext, objs, mode='INTERREFLECTED', order=5, rays=128, bounces=2)
            src = report["objects"][0]["interreflection"]["sources"]
            print(f"    ({ratio:>4}, {cell:5}, {rays:2d}): {float(rel(relit([sphere]), ref)):.4f}, "
                  f"{cpu:.2f} s CPU, {src['point_sources']:,} points, {src['rays_cast']:,} source rays")
    nodes.POINT_RATIO, nodes.CELL, bpass.POINT_RAYS = saved


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="issue,demo,room")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cycles", action="store_true")
    ap.add_argument("--sweep", action="store_true")
    args = ap.parse_args()
    import cli
    ext = cli.load_checkout_as_extension(ROOT)
    print(f"load average {os.getloadavg()[0]:.1f}")
    for name in [n for n in args.scenes.split(",") if n]:
        run_scene(ext, name, args.repeat, args.cycles)
    if args.sweep:
        sweep(ext)
    print(f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
