"""Lightmaps (issue 23): the acceptance scene measured once, with its figures
(prints only; nothing is asserted).

1. Suzanne (subdivided twice) over the one-quad floor (6 m), sunset, order 5,
   default settings: a top-down orthographic Cycles render of the floor through
   Use in Material, against Cycles' Diffuse Direct pass of the same view
   (--spp, default 512), over the floor and in the shadow under Suzanne; the
   same for the vertex bake (today's behaviour) in the same run.
2. The default cube resting on the floor, seen at an angle: its faces against
   Cycles (away from the silhouette).
3. Cost per ray: the floor's texel bake against a vertex bake of the floor
   subdivided into a grid of about as many vertices as the lightmap has texels.
4. A --relight-size px lightmap relight (default 1024) against one float32
   (E x 25) @ (25 x 3) matmul plus one image write (foreach_set and pack) of
   the same size, in the same run.
5. Storage: the .blend size with the lightmap against without it.
6. Against Cycles' image bake (--skip it: the slowest): the floor's lightmap
   (--bake-size, default 256) against a Cycles DIFFUSE/DIRECT image bake at
   --ref-spp (default 1024) as the reference; then Cycles image bakes at 8, 16,
   32, ... samples until one is as close to the reference as PRT is, and the
   time of each against PRT's bake time, in the same run.

Run: .venv/bin/python benchmarks/bench_lightmap.py [--size 512] [--spp 512] [--render 512]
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


def floor_case(ext, size, render, spp):
    import bpy
    lm = mod(ext, "evaluation.lightmaps")
    store = mod(ext, "blender.lightmap_store")
    out = {}
    scene, occ, floor = lm.floor_scene(subdivisions=2)
    t0 = time.perf_counter()
    ref = lm.render_passes(scene, render, spp, [occ], passes=("Diffuse Direct",))["Diffuse Direct"]
    out["cycles_render_seconds"] = time.perf_counter() - t0
    select([floor])
    t0 = time.perf_counter()
    bpy.ops.prt.bake(mode='SHADOWED', order=5, target='VERTEX')
    out["vertex_bake_seconds"] = time.perf_counter() - t0
    bpy.ops.prt.use_in_material()
    prt = lm.render_passes(scene, render, 16, [occ], passes=("Emit",))["Emit"]
    out["vertex_floor"], out["vertex_shadow"], _ = lm.compare(prt, ref)
    bpy.ops.prt.use_in_material(remove=True)
    t0 = time.perf_counter()
    bpy.ops.prt.bake(mode='SHADOWED', order=5, target='IMAGE', image_size=size)
    out["image_bake_seconds"] = time.perf_counter() - t0
    meta = store.read_meta(floor.data)
    last = meta["last_bake"]
    out["image_rays_cast"] = last["rays_cast"]
    out["texels"] = meta["elements"]
    bpy.ops.prt.use_in_material()
    prt = lm.render_passes(scene, render, 16, [occ], passes=("Emit",))["Emit"]
    out["image_floor"], out["image_shadow"], out["shadow_pixels"] = lm.compare(prt, ref)
    path = os.path.join(tempfile.mkdtemp(), "floor.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    with_map = os.path.getsize(path)
    select([floor])
    bpy.ops.prt.clear()
    bpy.ops.wm.save_as_mainfile(filepath=path)
    out["blend_bytes_lightmap"] = with_map - os.path.getsize(path)
    out["store_bytes_per_texel"] = store.bytes_per_texel(int(meta["values"]))
    return out


def cube_case(ext, size, render, spp):
    import bpy
    from scipy.ndimage import binary_erosion
    lm = mod(ext, "evaluation.lightmaps")
    rel_rmse = mod(ext, "core.error").rel_rmse
    scene, cube, floor = lm.floor_scene(occluder='CUBE')
    select([cube])
    bpy.ops.prt.bake(mode='SHADOWED', order=5, target='IMAGE', image_size=size)
    lm.angle_camera(scene)
    ref = lm.render_passes(scene, render // 2, spp, [floor], passes=("Diffuse Direct",))["Diffuse Direct"]
    bpy.ops.prt.use_in_material()
    prt = lm.render_passes(scene, render // 2, 16, [floor], passes=("Emit",))["Emit"]
    on = binary_erosion((ref.mean(2) > 0) & (prt.mean(2) > 0), iterations=2)
    return {"cube_faces": rel_rmse(prt[on], ref[on]), "cube_pixels": int(on.sum())}


def ray_cost(ext, size):
    """Seconds per cast ray: the texel bake of the floor against a vertex bake of
    a grid floor with about as many vertices (same occluder, same settings)."""
    import bpy
    lm = mod(ext, "evaluation.lightmaps")
    store, storage = mod(ext, "blender.lightmap_store"), mod(ext, "blender.storage")
    out = {}
    scene, occ, floor = lm.floor_scene(subdivisions=2)
    select([floor])
    t0 = time.perf_counter()
    bpy.ops.prt.bake(mode='SHADOWED', order=5, target='IMAGE', image_size=size, suns='OFF', early_stop=False)
    t_img = time.perf_counter() - t0
    rays_img = store.read_meta(floor.data)["last_bake"]["rays_cast"]
    bpy.data.objects.remove(floor)
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=size - 1, y_subdivisions=size - 1, size=6.0)
    grid = bpy.context.object
    select([grid])
    t0 = time.perf_counter()
    bpy.ops.prt.bake(mode='SHADOWED', order=5, target='VERTEX', suns='OFF', early_stop=False)
    t_vert = time.perf_counter() - t0
    rays_vert = storage.read_meta(grid.data)["last_bake"]["rays_cast"]
    out.update(texel_seconds_per_mray=t_img / rays_img * 1e6, vertex_seconds_per_mray=t_vert / rays_vert * 1e6,
               texel_over_vertex=(t_img / rays_img) / (t_vert / rays_vert), texel_rays=rays_img,
               vertex_rays=rays_vert)
    return out


def cycles_bake_case(ext, size, ref_spp):
    import bpy
    from scipy.ndimage import binary_erosion
    lm = mod(ext, "evaluation.lightmaps")
    store, tt = mod(ext, "blender.lightmap_store"), mod(ext, "blender.texel_target")
    raster, rel_rmse = mod(ext, "core.raster"), mod(ext, "core.error").rel_rmse
    scene, occ, floor = lm.floor_scene(subdivisions=2)
    t0 = time.perf_counter()
    ref = lm.cycles_image_bake(floor, size, ref_spp, seed=1)     # its own seed
    out = {"reference_spp": ref_spp, "reference_seconds": time.perf_counter() - t0}
    select([floor])
    t0 = time.perf_counter()
    bpy.ops.prt.bake(mode='SHADOWED', order=5, target='IMAGE', image_size=size)
    out["prt_seconds"] = time.perf_counter() - t0
    img = store.images(floor.data)[1]
    px = np.empty(size * size * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    ours = px.reshape(size, size, 4)[..., :3]
    inside = binary_erosion(raster.image_mask(tt.read_texels(floor.data, "UVMap", size).raster),
                            iterations=2)
    out["prt_error"] = rel_rmse(ours[inside], ref[inside])
    runs = []
    spp = 8
    while spp <= ref_spp // 2:
        t0 = time.perf_counter()
        c = lm.cycles_image_bake(floor, size, spp)
        runs.append({"spp": spp, "seconds": time.perf_counter() - t0,
                     "error": rel_rmse(c[inside], ref[inside])})
        if runs[-1]["error"] <= out["prt_error"]:
            break
        spp *= 2
    out["cycles"] = runs
    reach = [r for r in runs if r["error"] <= out["prt_error"]]
    out["prt_over_cycles_at_equal_error"] = out["prt_seconds"] / reach[0]["seconds"] if reach else None
    return out


def relight_cost(ext, size, repeat):
    import bpy
    lm = mod(ext, "evaluation.lightmaps")
    store = mod(ext, "blender.lightmap_store")
    relight = mod(ext, "bake.lightmap_relight")
    relight_job = mod(ext, "bake.relight_job")
    scene, occ, floor = lm.floor_scene(subdivisions=0)
    select([floor])
    bpy.ops.prt.bake(mode='UNSHADOWED', order=5, target='IMAGE', image_size=size, suns='OFF')
    mapping = next(n for n in scene.world.node_tree.nodes if n.type == 'MAPPING')
    times, base = [], []
    for k in range(repeat):
        mapping.inputs["Rotation"].default_value[2] = 0.1 * (k + 1)
        t0 = time.perf_counter()
        relight.relight([floor], None, relight_job.SunRelight(scene, 5, 'AUTO'), fresh_albedo=False)
        times.append(time.perf_counter() - t0)
        t = np.random.default_rng(k).random((size * size, 25), dtype=np.float32)
        lig = np.random.default_rng(k).random((25, 3)).astype(np.float32)
        image = store.images(floor.data)[0]
        t0 = time.perf_counter()
        rgb = t @ lig
        store.set_pixels(image, rgb.reshape(size, size, 3))
        base.append(time.perf_counter() - t0)
    return {"relight_seconds": min(times), "matmul_plus_write_seconds": min(base),
            "relight_ratio": min(times) / min(base), "relight_size": size}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--render", type=int, default=512)
    parser.add_argument("--spp", type=int, default=512)
    parser.add_argument("--relight-size", type=int, default=1024)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--bake-size", type=int, default=256)
    parser.add_argument("--ref-spp", type=int, default=1024)
    parser.add_argument("--skip", nargs="*", default=(),
                        choices=("floor", "cube", "rays", "relight", "cycles_bake"))
    args = parser.parse_args()
    import cli
    ext = cli.load_checkout_as_extension()
    out = {"load": os.getloadavg()}
    if "floor" not in args.skip:
        out["floor"] = floor_case(ext, args.size, args.render, args.spp)
    if "cube" not in args.skip:
        out["cube"] = cube_case(ext, args.size, args.render, args.spp)
    if "rays" not in args.skip:
        out["rays"] = ray_cost(ext, 256)
    if "relight" not in args.skip:
        out["relight"] = relight_cost(ext, args.relight_size, args.repeat)
    if "cycles_bake" not in args.skip:
        out["cycles_bake"] = cycles_bake_case(ext, args.bake_size, args.ref_spp)
    out["load_after"] = os.getloadavg()
    print(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
