"""Lightmap atlases (issue 23): a scene of many small props over a ground, Bake to
Image with texel density, with atlases against without them, in one run
(prints only; nothing is asserted).

The scene: a one-quad ground (--ground m) and --props cubes of 0.15-0.4 m
scattered on it (turned about Z, a white diffuse material each), the sunset HDRI
(a sun taken out of the SH), order 5, --rays, --density texels per metre,
--image-size.  Measured, each without atlases (--no-atlas: an image per object)
and with them (the default), the same objects baked again from nothing:

* the number of images, the bake time, the relight time (best of --repeat,
  the world brighter each time) and the .blend size;
* a top-down orthographic Cycles render (--render px) through Use in Material
  (Emission, --emit-spp) against Cycles' own Diffuse Direct pass of the same
  view (--spp), away from the silhouettes (the pixel filter's 1.5 px), and the
  two PRT renders against each other.

Run: .venv/bin/python benchmarks/bench_atlas.py [--props 400] [--render 384] [--spp 128]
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
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="prt_user_"))


def mod(ext, name):
    return importlib.import_module(f"{ext.__name__}.{name}")


def select(objects):
    import bpy
    for o in bpy.context.scene.objects:
        o.select_set(o in objects)
    bpy.context.view_layer.objects.active = objects[0]


def props_scene(ext, props, ground_size, seed=0):
    """(scene, ground, props): the ground and ``props`` cubes, a camera from above."""
    import bpy
    lm = mod(ext, "evaluation.lightmaps")
    demo = mod(ext, "evaluation.demo_scene")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    demo.make_world(scene, demo.bundled_hdri("sunset"))
    bpy.ops.mesh.primitive_plane_add(size=ground_size)
    ground = bpy.context.object
    ground.name = "Ground"
    ground.data.materials.append(lm.white_diffuse("Ground"))
    rng = np.random.default_rng(seed)
    n = int(np.ceil(np.sqrt(props)))
    step = 0.9 * ground_size / n
    out = []
    for k in range(props):
        size = float(rng.uniform(0.15, 0.4))
        x = (k % n - (n - 1) / 2) * step + rng.uniform(-0.2, 0.2) * step
        y = (k // n - (n - 1) / 2) * step + rng.uniform(-0.2, 0.2) * step
        bpy.ops.mesh.primitive_cube_add(size=size, location=(x, y, size / 2),
                                        rotation=(0.0, 0.0, float(rng.uniform(0, np.pi))))
        obj = bpy.context.object
        obj.data.materials.append(lm.white_diffuse(f"Prop {k}"))
        out.append(obj)
    lm.top_down_camera(scene, ground_size)
    return scene, ground, out


def prt_images():
    import bpy
    return [i for i in bpy.data.images if i.name.startswith("PRT")]


def one_case(ext, scene, objs, atlas, args):
    import bpy
    out = {}
    select(objs)
    if prt_images():        # each case bakes from nothing (no old images to replace)
        bpy.ops.prt.clear()
        select(objs)
    t0 = time.perf_counter()
    bpy.ops.prt.bake(target='IMAGE', image_size=args.image_size, texel_density=args.density, order=5,
                     rays=args.rays, atlas=atlas)
    out["bake_seconds"] = time.perf_counter() - t0
    images = prt_images()
    out["images"] = len(images)
    out["image_megapixels"] = sum(i.size[0] * i.size[1] for i in images) / 1e6
    store = mod(ext, "blender.lightmap_store")
    out["lightmaps_in_atlases"] = sum(bool(store.read_meta(o.data).get("atlas")) for o in objs)
    # relights under a brighter and brighter world (a turned world would also cast
    # the moved sun's rays again, a bake's work, not a relight's)
    bg = next(n for n in scene.world.node_tree.nodes if n.type == 'BACKGROUND')
    times = []
    for k in range(args.repeat):
        bg.inputs["Strength"].default_value = 1.0 + 0.1 * (k + 1)
        select(objs)
        t0 = time.perf_counter()
        bpy.ops.prt.relight()
        times.append(time.perf_counter() - t0)
    bg.inputs["Strength"].default_value = 1.0
    select(objs)
    bpy.ops.prt.relight()
    out["relight_seconds"] = min(times)
    path = os.path.join(tempfile.mkdtemp(prefix="prt_atlas_"), "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path, copy=True, compress=False)
    out["blend_megabytes"] = os.path.getsize(path) / 2 ** 20
    os.remove(path)
    select(objs)
    bpy.ops.prt.use_in_material()
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--props", type=int, default=400)
    parser.add_argument("--ground", type=float, default=16.0)
    parser.add_argument("--density", type=float, default=32.0)
    parser.add_argument("--image-size", type=int, default=1024)
    parser.add_argument("--rays", type=int, default=64)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--render", type=int, default=384)
    parser.add_argument("--spp", type=int, default=128)
    parser.add_argument("--emit-spp", type=int, default=16)
    args = parser.parse_args()
    import cli
    ext = cli.load_checkout_as_extension()
    import bpy
    from scipy.ndimage import binary_erosion
    lm = mod(ext, "evaluation.lightmaps")
    from core.error import rel_rmse
    out = {"load": os.getloadavg(), "props": args.props, "density": args.density,
           "image_size": args.image_size, "rays": args.rays}
    scene, ground, props = props_scene(ext, args.props, args.ground)
    objs = [ground] + props
    t0 = time.perf_counter()
    ref = lm.render_passes(scene, args.render, args.spp, [], passes=("Diffuse Direct",))["Diffuse Direct"]
    out["cycles_render_seconds"] = time.perf_counter() - t0
    select(props[:1])           # warm-up: the world read and cached once for both cases
    bpy.ops.prt.bake(target='IMAGE', image_size=64, order=5, rays=8)
    bpy.ops.prt.clear()
    renders = {}
    for name, atlas in (("own_images", False), ("atlases", True)):
        out[name] = one_case(ext, scene, objs, atlas, args)
        renders[name] = lm.render_passes(scene, args.render, args.emit_spp, [], passes=("Emit",))["Emit"]
    for name, prt in renders.items():
        mask = binary_erosion((ref.mean(axis=2) > 0) & (prt.mean(axis=2) > 0), iterations=2)
        lum = ref.mean(axis=2)
        grad = np.zeros_like(lum)
        grad[:-1] += np.abs(np.diff(lum, axis=0))
        grad[:, :-1] += np.abs(np.diff(lum, axis=1))
        inner = mask & ~binary_erosion(~(grad > 0.1 * lum[mask].mean()), iterations=1, border_value=1)
        out[name]["render_error"] = rel_rmse(prt[mask], ref[mask])
        out[name]["render_error_off_edges"] = rel_rmse(prt[inner], ref[inner])
    out["atlas_render_vs_own_images_render"] = rel_rmse(renders["atlases"], renders["own_images"])
    a, b = out["atlases"], out["own_images"]
    out["ratios_atlas_over_own"] = {k: a[k] / b[k] for k in ("images", "bake_seconds", "relight_seconds",
                                                             "blend_megabytes")}
    out["load_after"] = os.getloadavg()
    print(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
