"""Sun-aware PRT against plain SH: error against bake time (prints and writes a CSV;
nothing is asserted).

Scene: Suzanne (no subdivision, 507 vertices) 0.55 over a 16x16 grid plane of
size 4 (289 vertices), the world turned 0.6 rad about Z.  Worlds: Blender's
bundled sunrise, sunset and forest, and a synthetic 64x128 map (dim sky plus
one texel of 1e6).  Per world and order: a shadowed bake with suns OFF and one
with suns AUTO (the same rays, seed and adaptive settings), each against a
Cycles DIFFUSE/DIRECT bake of the same objects and against the exact per-texel
integral (evaluation/references.py).  Every error is
core.error.rel_rmse over both objects.

The CSV has the columns of the error-vs-time benchmark (README "Error against
run time": order, rays, mode, seconds, relight_ms, rays_cast, rel_rmse,
max_rel_err, error_estimate) plus world, suns, sun_rays_cast, rel_rmse_exact,
exact_vs_cycles and error_estimate_without_suns, so these rows can join that
table (mode SHADOWED, suns AUTO) when it exists.

Run: .venv/bin/python benchmarks/bench_sun.py [--orders 3,5,8,12] [--spp 512]
     [--worlds sunrise,sunset,forest,synthetic] [--out bench_sun.csv]
"""
import argparse
import csv
import importlib
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="prt_user_"))

COLUMNS = ("world", "order", "rays", "mode", "suns", "seconds", "relight_ms", "rays_cast",
           "sun_rays_cast", "rel_rmse", "max_rel_err", "rel_rmse_exact", "exact_vs_cycles",
           "error_estimate", "error_estimate_without_suns")


def mod(ext, name):
    return importlib.import_module(f"{ext.__name__}.{name}")


def scene_for(ext, image_path):
    import bpy
    demo = mod(ext, "evaluation.demo_scene")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    demo.make_world(scene, image_path, rotation=(0.0, 0.0, 0.6))
    suz, plane = demo.suzanne_over_plane(suzanne_color=(1.0, 1.0, 1.0), ground_color=(1.0, 1.0, 1.0))
    return scene, [plane, suz]


def synthetic_map(ext, folder):
    proj = mod(ext, "core.projection")
    hdri = mod(ext, "core.hdri")
    d = proj.equirect_directions(64, 128)
    img = ((0.05 + 0.05 * np.clip(d[..., 2:3], 0, None)) * np.array([0.8, 0.9, 1.0])).astype(np.float32)
    img[16, 80] = 1e6
    path = os.path.join(folder, "one_texel_sun_64x128.exr")
    hdri.write_exr(path, img)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orders", default="3,5,8,12")
    ap.add_argument("--rays", type=int, default=256)
    ap.add_argument("--spp", type=int, default=512)
    ap.add_argument("--worlds", default="sunrise,sunset,forest,synthetic")
    ap.add_argument("--out", default="bench_sun.csv")
    args = ap.parse_args(argv)
    import bpy
    import cli
    ext = cli.load_checkout_as_extension()
    refs = mod(ext, "evaluation.references")
    bake_job, bake_settings = mod(ext, "bake.job"), mod(ext, "bake.settings")
    relight_job = mod(ext, "bake.relight_job")
    demo = mod(ext, "evaluation.demo_scene")
    error = mod(ext, "core.error")
    from blender_helpers import relit_colors, select_only
    folder = tempfile.mkdtemp(prefix="prt_bench_sun_")
    rows = []
    for name in args.worlds.split(","):
        path = synthetic_map(ext, folder) if name == "synthetic" else demo.bundled_hdri(name)
        scene, objects = scene_for(ext, path)
        t0 = time.perf_counter()
        cyc = refs.cycles_bake(scene, objects, samples=args.spp)
        t_cycles = time.perf_counter() - t0
        res = (64, 128)
        t0 = time.perf_counter()
        ex = refs.exact_reference(scene, objects, resolution=res)
        t_exact = time.perf_counter() - t0
        cycles = np.concatenate([cyc[o.name] for o in objects])
        exact = np.concatenate([ex[o.name] for o in objects])
        e_floor = error.rel_rmse(exact, cycles)
        print(f"{name}: Cycles {args.spp} spp {t_cycles:.1f} s, exact {res[0]}x{res[1]} {t_exact:.1f} s, "
              f"exact vs Cycles {e_floor:.4f}", flush=True)
        for order in (int(x) for x in args.orders.split(",")):
            for suns in ("OFF", "AUTO"):
                select_only(bpy.context, objects)
                settings = bake_settings.BakeSettings(mode='SHADOWED', order=order, rays=args.rays, suns=suns)
                if hasattr(settings, "skip_unchanged"):
                    settings.skip_unchanged = False
                t0 = time.perf_counter()
                report = bake_job.BakeJob(bpy.context, objects, settings).run()
                seconds = time.perf_counter() - t0
                relit = np.concatenate([relit_colors(o.data) for o in objects])
                t0 = time.perf_counter()
                relight_job.relight_objects(scene, objects)
                relight_ms = 1000.0 * (time.perf_counter() - t0)
                objs = report["objects"]
                est = [o.get("error_estimate", {}).get("total") for o in objs]
                without = [(o.get("error_estimate_without_suns") or {}).get("total") for o in objs]
                row = {"world": name, "order": order, "rays": args.rays, "mode": "SHADOWED", "suns": suns,
                       "seconds": round(seconds, 3), "relight_ms": round(relight_ms, 2),
                       "rays_cast": sum(o["rays_cast"] for o in objs),
                       "sun_rays_cast": sum(o.get("sun_rays_cast", 0) for o in objs),
                       "rel_rmse": round(error.rel_rmse(relit, cycles), 5),
                       "max_rel_err": round(error.max_rel_err(relit, cycles), 5),
                       "rel_rmse_exact": round(error.rel_rmse(relit, exact), 5),
                       "exact_vs_cycles": round(e_floor, 5),
                       "error_estimate": max((e for e in est if e is not None), default=None),
                       "error_estimate_without_suns": max((e for e in without if e is not None),
                                                          default=None)}
                rows.append(row)
                print("  " + ", ".join(f"{k} {row[k]}" for k in COLUMNS[1:]), flush=True)
    with open(args.out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {args.out} ({len(rows)} rows); {bpy.app.version_string}, {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
