"""Leave-out and speed of the bake, as ratios measured in one run (prints only; no asserts).

Sections (``--sections``, default all):

overhead  Bake cost per vertex-ray against a bare ``BVHTree.ray_cast`` loop over the
          very same rays (same origins, same directions), on the demo scene
          (Suzanne subdivided once over a 48x48 grid, forest HDRI), order 5, a fixed
          256 rays per vertex, no open-hemisphere test: the shadowed loop as the
          pipeline runs it (directions, occlusion callback, basis sums, error
          estimate), with every ray cast ('cast all') and with the rays that meet no
          object's box culled ('as baked', the default); per object and for the whole
          scene.  CPU and wall time; interleaved repeats, best of each.
rays      Rays for the same transfer error, on the demo scene: relit values (white,
          the demo's world, order 5) against a dense reference (low-discrepancy,
          4096 rays, another seed), error core.error.rel_rmse.  Plain cosine-random
          sampling at a fixed R per vertex (the baseline) against this bake
          (low-discrepancy rays, the exact bound test, adaptive rounds up to a 1024
          budget) at several noise targets; the baseline's rays for the same error
          are interpolated in log-log on its curve.
parallel  The CLI, `bake --workers 1` against `--workers 2`, on the seed paper's
          case (below), wall time of the whole command, the load average before and
          after, and whether the two results are bit-identical.
paper     The seed paper's case: 15,694 vertices, order 5, shadowed (Pentium 4:
          94.92 s).  Here Suzanne subdivided twice (7,958 vertices) over an 88x88
          grid (7,744): 15,702 vertices, forest HDRI.  This bake's time and error
          against a Cycles DIFFUSE (DIRECT) vertex bake at 1024 samples, next to a
          plain fixed-ray bake and Cycles at fewer samples.
relight   Relighting 1M vertices at order 5 (relight_job.relight_objects with the
          transfer kept in memory) against the limit, one float32 (1M x 25) @
          (25 x 3) matmul plus one foreach_set of the RGBA attribute, measured in
          the same run; peak memory (ru_maxrss) of the process.

Run: .venv/bin/python benchmarks/bench_bake.py [--sections overhead,rays,parallel,paper,relight]
"""
import argparse
import importlib
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="prt_user_"))

ORDER = 5
LAYOUT = {"job": "bake", "settings": "bake", "relight_job": "bake", "geometry": "blender", "demo_scene": "evaluation",
          "storage": "blender", "world": "blender", "references": "evaluation"}


def load():
    import bpy  # noqa: F401
    import cli
    ext = cli.load_checkout_as_extension()
    mods = {}
    for name in ("job", "settings", "relight_job", "geometry", "demo_scene", "storage", "world", "references"):
        mods[name] = importlib.import_module(f"{ext.__name__}.{LAYOUT[name]}.{name}")
    for name in ("adaptive", "sampling", "error", "transfer"):
        mods[name] = importlib.import_module(f"{ext.__name__}.core.{name}")
    return mods


def settings(M, **kw):
    P = M["settings"]
    base = {"order": ORDER, "rays": 256, "skip_unchanged": False}
    if "suns" in P.BakeSettings.__dataclass_fields__:
        base["suns"] = "OFF"
    base.update(kw)
    return P.BakeSettings(**base)


def load_average():
    return os.getloadavg()[0]


def demo(M, subdivisions=1, grid=None):
    import bpy
    scene, objs = M["demo_scene"].build(subdivisions=subdivisions)
    if grid:
        ground = objs[1]
        mat = ground.data.materials[0]
        bpy.data.objects.remove(ground)
        bpy.ops.mesh.primitive_grid_add(x_subdivisions=grid, y_subdivisions=grid, size=4.0)
        ground = bpy.context.object
        ground.name = "Ground"
        ground.data.materials.append(mat)
        objs[1] = ground
        for o in scene.objects:
            o.select_set(o.type == 'MESH')
    return scene, objs


# --- overhead ----------------------------------------------------------------------

def section_overhead(M, repeat):
    import bpy
    G, A, S = M["geometry"], M["adaptive"], M["sampling"]
    scene, objs = demo(M)
    geo = G.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get())
    lighting, _ = M["world"].world_lighting(scene, ORDER)
    rays = 256
    print(f"\n== overhead: demo scene, order {ORDER}, {rays} rays per vertex, no open-hemisphere test ==")
    print("  'cast all' culls nothing (every ray through ray_cast: the per-ray overhead); 'as baked'")
    print("  culls the rays that meet no object's box (core.culling), as the bake does by default.")
    rows = []
    total = {}
    for obj in objs:
        tgt = geo.target(obj)
        nv = tgt.vertex_count
        ids = np.arange(nv)
        seeds = S.vertex_seeds(0, ids)
        dirs = S.cosine_hemisphere(rays, tgt.normals, seeds).reshape(-1, 3)
        origins = np.repeat(tgt.ray_origins(ids), rays, axis=0)

        def bake_loop(cull):
            for a in range(0, nv, 256):
                sub = ids[a:a + 256]
                A.adaptive_transfer(tgt.normals[sub], ORDER, rays,
                                    lambda r, sub=sub: tgt.occlusion(sub[r], cull=cull), sub, 0, lighting, 0.0)
        dirs3 = S.cosine_hemisphere(rays, tgt.normals, seeds)

        def callback_loop():
            for a in range(0, nv, 256):
                sub = ids[a:a + 256]
                occ = tgt.occlusion(sub, cull=False)
                for r0 in range(0, rays, 256):
                    occ(dirs3[sub, r0:r0 + 256])
        tgt.culled_count = 0
        bake_loop(True)
        culled = tgt.culled_count / float(nv * rays)
        for label, clock in (("CPU", time.process_time), ("wall", time.perf_counter)):
            bare, all_, baked, cb = [], [], [], []
            for _ in range(repeat):
                bare.append(G.bare_raycast_rate(geo.bvh, origins, dirs, clock=clock))
                t0 = clock()
                callback_loop()
                cb.append(nv * rays / (clock() - t0))
                t0 = clock()
                bake_loop(False)
                all_.append(nv * rays / (clock() - t0))
                t0 = clock()
                bake_loop(True)
                baked.append(nv * rays / (clock() - t0))
            b, c, k, d = max(bare), max(baked), max(cb), max(all_)
            rows.append((obj.name, label, b, c))
            t = total.setdefault(label, [0.0, 0.0, 0.0])
            t[0] += nv * rays / b
            t[1] += nv * rays / d
            t[2] += nv * rays / c
            print(f"  {obj.name:8s} [{label:4s}] bare loop {1e6 / b:.3f} us/ray; occlusion callback "
                  f"{1e6 / k:.3f} ({b / k:.2f}x); bake, cast all {1e6 / d:.3f} ({b / d:.3f}x); "
                  f"bake as baked {1e6 / c:.3f} us per vertex-ray ({b / c:.3f}x, {culled:.0%} culled)")
    for label, (tb, td, tc) in total.items():
        print(f"  scene    [{label:4s}] bake / bare loop over every vertex-ray: cast all {td / tb:.3f}x, "
              f"as baked {tc / tb:.3f}x (target: within 1.25x)")
    return rows


# --- rays for the same error ---------------------------------------------------------

def section_rays(M, budget=1024):
    import bpy
    G, A, E = M["geometry"], M["adaptive"], M["error"]
    scene, objs = demo(M)
    geo = G.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get())
    lighting, _ = M["world"].world_lighting(scene, ORDER)
    targets = [geo.target(o) for o in objs]
    cells = A.OccluderCells(geo.points)
    nv = sum(t.vertex_count for t in targets)
    print(f"\n== rays for the same error: demo scene ({nv} vertices), order {ORDER}, relit (white) "
          f"rel_rmse against a 4096-ray low-discrepancy reference ==")

    def bake(rays, sampler="low_discrepancy", seed=0, tol_rel=0.0, leave_out=False, first=32):
        relit, cast = [], 0
        for tgt in targets:
            n = tgt.vertex_count
            ids = np.arange(n)
            tol = tol_rel * A.relit_level(tgt.normals, ORDER, lighting)
            out = np.zeros((n, ORDER * ORDER))
            for a in range(0, n, 256):
                sub = ids[a:a + 256]
                mask = bound = None
                if leave_out:       # as shadowed.adaptive_chunk does
                    pos, nrm, lift = tgt.positions[sub], tgt.normals[sub], tgt.offsets[sub]
                    mask = cells.open_hemisphere(pos, nrm, lift)
                    bound = np.ones(len(sub))
                    rest = np.flatnonzero(~mask)
                    if len(rest):
                        bound[rest] = cells.occluded_fraction_bound(pos[rest], nrm[rest], lift[rest],
                                                                    cap=1.0 / first)
                res = A.adaptive_transfer(tgt.normals[sub], ORDER, rays,
                                          lambda r, sub=sub, tgt=tgt: tgt.occlusion(sub[r]), sub, seed,
                                          lighting, tol, first=first, open_mask=mask,
                                          occluded_bound=bound, sampler=sampler)
                out[sub] = res.transfer
                cast += res.rays_cast
            relit.append(out @ lighting / np.pi)
        return np.concatenate(relit), cast

    t0 = time.perf_counter()
    cache = os.path.join(tempfile.gettempdir(), "prt_bench_bake_reference.npz")
    if os.path.isfile(cache):
        z = np.load(cache)
        ref, ref2 = z["ref"], z["ref2"]
    else:
        ref, _ = bake(4096, seed=99)
        ref2, _ = bake(4096, seed=98)
        np.savez(cache, ref=ref, ref2=ref2)
    print(f"  reference: {time.perf_counter() - t0:.0f} s for two; its own error (seed 98 vs 99, "
          f"divide by sqrt 2 for one): {E.rel_rmse(ref2, ref):.2e}")
    curves = {}
    for sampler in ("random", "low_discrepancy"):
        pts = []
        for r in (32, 64, 128, 256, 512, 1024, 2048):
            if sampler == "low_discrepancy" and r > 1024:
                continue
            relit, cast = bake(r, sampler=sampler, seed=1)
            pts.append((cast / nv, E.rel_rmse(relit, ref)))
        curves[sampler] = pts
        print(f"  fixed {sampler:16s}: " + ", ".join(f"{r:.0f} rays {e:.2e}" for r, e in pts))
    def rays_for(curve, err):
        c = np.array(curve)
        le, lr = np.log(c[:, 1]), np.log(c[:, 0])
        if err > c[0, 1]:
            return None, "above its curve"
        if err < c[-1, 1]:       # extrapolate along the last segment
            slope = (le[-1] - le[-2]) / (lr[-1] - lr[-2])
            return float(np.exp(lr[-1] + (np.log(err) - le[-1]) / slope)), "extrapolated"
        return float(np.exp(np.interp(-np.log(err), -le, lr))), "interpolated"

    print("  plain low-discrepancy rays (this bake's default: a fixed budget, the exact bound test) "
          "against random sampling at the same error:")
    for r, e in curves["random"]:
        ld, how = rays_for(curves["low_discrepancy"], e)
        print(f"    random {r:5.0f} rays: error {e:.2e}; low-discrepancy needs {ld or float('nan'):6.1f} "
              f"({r / ld if ld else float('nan'):.1f}x fewer, {how})")
    out = []
    for budget_now, tols in ((budget, (0.02, 0.01, 0.005, 0.0025, 0.00125)), (256, (0.01, 0.005, 0.0025))):
        print(f"  this bake (low-discrepancy, bound test, adaptive rounds 32 -> {budget_now}):")
        for tol in tols:
            relit, cast = bake(budget_now, seed=1, tol_rel=tol, leave_out=True)
            err = E.rel_rmse(relit, ref)
            mean = cast / nv
            need, how = rays_for(curves["random"], err)
            ld, how_ld = rays_for(curves["low_discrepancy"], err)
            out.append((budget_now, tol, mean, err, need, ld))
            print(f"    noise target {tol:.4f}: {mean:7.1f} rays/vertex, error {err:.2e}; random sampling "
                  f"needs {need or float('nan'):.0f} for it ({need / mean if need else float('nan'):.1f}x, {how}), "
                  f"plain low-discrepancy {ld or float('nan'):.0f} ({ld / mean if ld else float('nan'):.2f}x, {how_ld})")
    return out


# --- the seed paper's case --------------------------------------------------------------

def paper_file(M, folder):
    import bpy
    scene, objs = demo(M, subdivisions=2, grid=88)
    nv = sum(len(o.data.vertices) for o in objs)
    path = os.path.join(folder, "paper.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False)
    return path, nv


def section_paper(M, folder, cycles_samples=(16, 64, 256), reference_samples=1024):
    import bpy
    P, E = M["job"], M["error"]
    path, nv = paper_file(M, folder)
    scene = bpy.context.scene
    objs = [scene.objects["Suzanne"], scene.objects["Ground"]]
    print(f"\n== the seed paper's case: {nv} vertices (paper: 15,694), order {ORDER}, shadowed; "
          f"paper: 94.92 s on a Pentium 4 ==")
    print(f"  load average {load_average():.2f}")
    t0 = time.perf_counter()
    ref = M["references"].cycles_bake(scene, objs, samples=reference_samples)
    t_ref = time.perf_counter() - t0
    ref_all = np.concatenate([ref[o.name] for o in objs])
    print(f"  Cycles {reference_samples} spp (the reference): {t_ref:.1f} s")
    for spp in cycles_samples:
        t0 = time.perf_counter()
        c = M["references"].cycles_bake(scene, objs, samples=spp, seed=7)
        t = time.perf_counter() - t0
        err = E.rel_rmse(np.concatenate([c[o.name] for o in objs]), ref_all)
        print(f"  Cycles {spp:5d} spp: {t:6.1f} s, error {err:.2%}")
    rows = []
    for label, kw in (("256 rays, no leave-out", dict(rays=256, leave_out=False)),
                      ("256 rays (the defaults)", dict(rays=256)),
                      ("1024 rays", dict(rays=1024)),
                      ("adaptive, 1024 budget, target 0.005", dict(rays=1024, noise_target=0.005))):
        t0 = time.perf_counter()
        job = P.BakeJob(bpy.context, objs, settings(M, **kw))
        rep = job.run()
        t = time.perf_counter() - t0
        white = np.concatenate([job.results[o.name].transfer @ job.lighting / np.pi for o in objs])
        err = E.rel_rmse(white, ref_all)
        cast = sum(o["rays_cast"] for o in rep["objects"])
        rows.append((label, t, err, cast))
        print(f"  PRT {label:34s}: {t:6.1f} s, {cast / nv:6.1f} rays/vertex, error {err:.2%} "
              f"(estimated {max(o['error_estimate']['total'] or 0 for o in rep['objects']):.2%})")
    return rows


def section_parallel(M, folder):
    import bpy
    path = os.path.join(folder, "paper.blend")
    if not os.path.isfile(path):
        path, _ = paper_file(M, folder)
    bpy.ops.wm.read_homefile(use_empty=True)
    print("\n== parallel: `python cli.py bake paper.blend --workers N` (whole command, wall time) ==")
    env = dict(os.environ)
    results = {}
    for rays, noise in ((256, None), (1024, None)):
        for workers in (1, 2):
            out = os.path.join(folder, f"par_{rays}_{workers}.blend")
            cmd = [sys.executable, os.path.join(ROOT, "cli.py"), "bake", path, "--objects", "Suzanne,Ground",
                   "--order", str(ORDER), "--rays", str(rays), "--suns", "OFF", "--workers", str(workers),
                   "--output", out, "--report", out + ".json"]
            if noise is not None:
                cmd += ["--noise-target", noise]
            la = load_average()
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            t = time.perf_counter() - t0
            if proc.returncode:
                print(proc.stdout[-2000:], proc.stderr[-2000:])
                raise SystemExit("CLI bake failed")
            results[rays, workers] = (t, out)
            print(f"  rays {rays:5d}, workers {workers}: {t:6.1f} s "
                  f"(load average {la:.2f} before, {load_average():.2f} after)")
        t1, o1 = results[rays, 1]
        t2, o2 = results[rays, 2]
        same = same_bake(o1, o2)
        print(f"    speed-up {t1 / t2:.2f}x; results bit-identical: {same}")
    return results


def same_bake(a, b):
    import bpy
    data = []
    for path in (a, b):
        bpy.ops.wm.open_mainfile(filepath=path)
        arrs = {}
        for name in ("Suzanne", "Ground"):
            for attr in bpy.data.objects[name].data.color_attributes:
                if attr.name.startswith(".prt_transfer") or attr.name == "prt_relit":
                    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
                    attr.data.foreach_get("color", buf)
                    arrs[name, attr.name] = buf
        data.append(arrs)
    bpy.ops.wm.read_homefile(use_empty=True)
    return data[0].keys() == data[1].keys() and all(np.array_equal(data[0][k], data[1][k]) for k in data[0])


# --- relight 1M ---------------------------------------------------------------------------

def section_relight(M, grid=1000, repeat=7):
    import bpy
    P, R = M["job"], M["relight_job"]
    print(f"\n== relight: {grid * grid:,} vertices, order {ORDER} ==")
    bpy.ops.wm.read_homefile(use_empty=True)
    M["demo_scene"].make_world(bpy.context.scene, M["demo_scene"].bundled_hdri("forest"))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=grid - 1, y_subdivisions=grid - 1, size=4.0)
    obj = bpy.context.object
    nv = len(obj.data.vertices)
    t0 = time.perf_counter()
    P.BakeJob(bpy.context, [obj], settings(M, mode='UNSHADOWED')).run()
    print(f"  UNSHADOWED bake of {nv:,} vertices: {time.perf_counter() - t0:.1f} s; "
          f"peak RSS so far {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    scene = bpy.context.scene
    R.relight_objects(scene, [obj])                       # warm: world projection, transfer in memory
    t_lim, t_rel = [], []
    transfer, _, _ = R.cached_transfer(obj.data)
    lig = (np.random.default_rng(0).normal(size=(ORDER * ORDER, 3)) / np.pi).astype(np.float32)
    attr = obj.data.color_attributes["prt_relit"]
    rgba = np.ones((nv, 4), dtype=np.float32)
    breakdown = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = transfer @ lig
        rgba[:, :3] = out
        attr.data.foreach_set("color", rgba.ravel())
        t_lim.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        rep = R.relight_objects(scene, [obj])
        t_rel.append(time.perf_counter() - t0)
        breakdown = rep["objects"][0]["seconds"]
    lim, rel = min(t_lim), min(t_rel)
    print(f"  limit (matmul + RGBA fill + foreach_set): {lim * 1e3:.1f} ms; relight_objects: "
          f"{rel * 1e3:.1f} ms (best of {repeat}): {rel / lim:.2f}x the limit (target: within 3x); "
          f"cache hits {rep['cache_hits']}")
    print("  relight stages: " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in breakdown.items()))
    print(f"  peak memory (ru_maxrss) of this process: "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    return lim, rel


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sections", default="overhead,rays,parallel,paper,relight")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default=None, help="folder for the scene files (default: a temp folder)")
    args = ap.parse_args()
    sections = args.sections.split(",")
    folder = args.out or tempfile.mkdtemp(prefix="prt_bench_bake_")
    os.makedirs(folder, exist_ok=True)
    M = load()
    import bpy
    print(f"bench_bake: {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, bpy {bpy.app.version_string}, "
          f"load average {load_average():.2f}")
    if "overhead" in sections:
        section_overhead(M, args.repeat)
    if "rays" in sections:
        section_rays(M)
    if "paper" in sections:
        section_paper(M, folder)
    if "parallel" in sections:
        section_parallel(M, folder)
    if "relight" in sections:
        section_relight(M)
    print(f"\nload average at the end: {load_average():.2f}")


if __name__ == "__main__":
    main()
