"""PRT's default bake against Cycles at equal error, and against a bare BVHTree loop
(issue 17). Prints only; every figure is a ratio within one run, each section
repeated ``--repeat`` times, with the load average (os.getloadavg) beside it.

Sections (``--sections``, default all):

cycles  Suzanne subdivided twice over a 60x60 ground, Blender's courtyard HDRI:
        PRT's default bake (suns Auto, order 5, 256 rays, ray engine Auto,
        early stop) and Cycles DIFFUSE (DIRECT) vertex bakes at several sample
        counts, all against a high-sample Cycles reference
        (``--reference-samples``, default 1024). Cycles' time for PRT's error is
        interpolated in log-log between the two sample counts around it. Also
        the same bake with the BVHTree engine, without the early stop (``--all-rays``), and with
        ``--denoise`` (issue 25: half the rays and the filter, where its gate lets it).
bunny   With ``--bunny-obj PATH``, the Stanford bunny (an OBJ file, not shipped
        here) resting on the stand-in's ground. Without it, a stand-in:
        Suzanne subdivided three times (31,658 vertices, 63k triangles) with a
        clouds-texture displacement, smooth-shaded, on a 50x50 ground (2,601
        vertices), courtyard. The default bake against the bare
        ``BVHTree.ray_cast`` loop over 256 rays of every vertex (the same
        origins and directions; its time from its rate on ``--loop-sample``
        rays of random vertices), and the accuracy of both the default bake and
        the plain 256-ray BVHTree bake against Cycles (``--bunny-samples``).
paper   The seed paper's case (benchmarks/bench_bake.py: Suzanne subdivided twice
        over an 88x88 grid, forest, 15,879 vertices, order 5): the default bake
        against the bare 256-ray loop, and its error against Cycles
        (``--reference-samples``); bunny and paper also bake with ``--all-rays``
        (the early stop's own effect) and on the BVHTree engine.
relight Relighting a 250k-vertex grid (bench_bake.section_relight at 500x500)
        against one float32 matmul plus one foreach_set, in the same run.

Run: .venv/bin/python benchmarks/bench_vs_cycles.py [--sections cycles,bunny,paper,relight]
     [--repeat 3] [--reference-samples 1024] [--cycles-samples 8,16,32,64]
"""
import argparse
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import bench_bake  # noqa: E402  (its loader, scenes and relight section)


def load_average():
    return os.getloadavg()[0]


def irradiance(job, objs):
    """PRT's relit colours before the albedo (what a Cycles DIRECT bake gives), one
    row per vertex: the bake's own ``irradiance``. The scenes here are stored per
    vertex (POINT); a per-corner bake would need a CORNER reference, so it stops."""
    out = []
    for o in objs:
        res = job.results[o.name]
        domain = getattr(res.placement, "domain", 'POINT')
        if domain != 'POINT':
            raise SystemExit(f"'{o.name}' was baked per {domain}; this benchmark's Cycles "
                             f"references are per vertex")
        out.append(np.asarray(res.placement.to_items(res.irradiance) if res.placement is not None
                              else res.irradiance, dtype=np.float64))
    return np.concatenate(out)


def prt_bake(M, objs, **kw):
    """(seconds, irradiance, report) of a bake with the defaults and ``kw``."""
    import bpy
    t0 = time.perf_counter()
    job = M["job"].BakeJob(bpy.context, objs, M["settings"].BakeSettings(skip_unchanged=False, **kw))
    rep = job.run()
    return time.perf_counter() - t0, irradiance(job, objs), rep


def warm_up(M, objs):
    """One small bake first, untimed: the world's projection and sun detection are
    then cached for every timed bake alike (the first bake of a process pays them)."""
    prt_bake(M, objs, rays=16)


def cycles(M, scene, objs, samples, seed=7, keep=None):
    """(seconds, Cycles DIRECT bake of every vertex); ``keep``: a file where the
    bake is kept between runs (the references: the same scene, samples and seed)."""
    if keep and os.path.isfile(keep):
        z = np.load(keep)
        return float(z["seconds"]), z["values"]
    t0 = time.perf_counter()
    c = M["references"].cycles_bake(scene, objs, samples=samples, seed=seed)
    out = time.perf_counter() - t0, np.concatenate([c[o.name] for o in objs])
    if keep:
        np.savez(keep, seconds=out[0], values=out[1])
    return out


def reference_file(name, samples):
    import bpy
    return os.path.join(tempfile.gettempdir(), f"prt_bench_vs_cycles_{name}_{samples}_{bpy.app.version_string}.npz")


def time_at_error(curve, err):
    """Cycles' time for ``err``, from [(samples, seconds, error)], log-log between
    the two points around it (extrapolated along the nearest segment outside)."""
    pts = sorted(curve, key=lambda p: p[0])
    t = np.log([p[1] for p in pts])
    e = np.log([p[2] for p in pts])
    x = np.log(err)
    if x > e[0]:
        i, how = 0, "extrapolated above its highest error"
    elif x < e[-1]:
        i, how = len(pts) - 2, "extrapolated below its lowest error"
    else:
        i = max(k for k in range(len(pts) - 1) if e[k] >= x)
        how = f"between {pts[i][0]} and {pts[i + 1][0]} spp"
    slope = (t[i + 1] - t[i]) / (e[i + 1] - e[i]) if e[i + 1] != e[i] else 0.0
    return float(np.exp(t[i] + slope * (x - e[i]))), how


def bare_loop_seconds(M, objs, rays=256, sample=200_000, seed=0):
    """Seconds of a bare BVHTree.ray_cast loop over ``rays`` rays of every vertex,
    from its rate on ``sample`` of those rays (random vertices), and its us/ray."""
    import bpy
    G, S = M["geometry"], M["sampling"]
    geo = G.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get(), 'BVHTREE')
    rng = np.random.default_rng(seed)
    total, origins, dirs = 0, [], []
    per_obj = max(1, sample // (rays * len(objs)))
    for o in objs:
        tgt = geo.target(o)
        total += tgt.vertex_count * rays
        ids = np.sort(rng.choice(tgt.vertex_count, size=min(per_obj, tgt.vertex_count), replace=False))
        dirs.append(S.cosine_hemisphere(rays, tgt.normals[ids], S.vertex_seeds(0, ids)).reshape(-1, 3))
        origins.append(np.repeat(tgt.ray_origins(ids), rays, axis=0))
    rate = G.bare_raycast_rate(geo.bvh, np.concatenate(origins), np.concatenate(dirs))
    return total / rate, 1e6 / rate


def describe(rep):
    """Engine, threads, rays cast per object and what the early stop did for each
    (on, or off where the pilot predicts too small a saving: bake/early_stop.py)."""
    e = rep.get("ray_engine") or {}
    cast = sum(o["rays_cast"] for o in rep["objects"])
    stop = ", ".join(f"{o['name']} {o['rays_cast']:,}" for o in rep["objects"])
    stops = [(o["name"], o["early_stop"]) for o in rep["objects"] if o.get("early_stop")]
    dn = [(o["name"], o["denoise"]) for o in rep["objects"] if o.get("denoise")]
    filtered = "; denoise: " + ", ".join(
        f"{n} {'filtered' if d['used'] else 'every ray'} (gate {(d.get('gate') or d.get('patch') or {}).get('worst_ratio')}"
        f"{'' if d.get('gate') else ' on the patch'})" for n, d in dn) \
        if dn else ""
    how = "; ".join(f"{n} {'on' if d.get('used', True) else 'off'} (pilot predicts "
                    f"{d.get('predicted_saving', 0):.0%} fewer rays)" for n, d in stops)
    if stops:
        how = f"; early stop set by '{stops[0][1].get('binding')}': {how}"
    return f"{e.get('engine')} ({e.get('threads')} threads), {cast:,} rays ({stop}){how}{filtered}"


# --- the scenes ---------------------------------------------------------------------

def courtyard_scene(M):
    import bpy
    D = M["demo_scene"]
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    objs = list(D.suzanne_over_plane(2, grid=60))
    D.make_world(scene, D.bundled_hdri("courtyard"))
    return scene, objs


def bunny_scene(M):
    """Suzanne subdivided three times and displaced by clouds, on a 50x50 ground."""
    import bpy
    D = M["demo_scene"]
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    suzanne, ground = D.suzanne_over_plane(3, grid=50)
    tex = bpy.data.textures.new("Scan noise", 'CLOUDS')
    tex.noise_scale = 0.08
    mod = suzanne.modifiers.new("Scan", 'DISPLACE')
    mod.texture, mod.strength, mod.mid_level = tex, 0.03, 0.5
    bpy.context.view_layer.objects.active = suzanne
    bpy.ops.object.modifier_apply(modifier=mod.name)
    suzanne.name = "Scan"
    D.make_world(scene, D.bundled_hdri("courtyard"))
    return scene, [suzanne, ground]


def read_obj(path):
    """(vertices (V, 3), triangles (T, 3)) of a Wavefront OBJ: its ``v`` and ``f``
    lines (polygons fanned into triangles; ``a/b/c`` corners read by vertex)."""
    verts, tris = [], []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            part = line.split()
            if not part:
                continue
            if part[0] == "v":
                verts.append([float(x) for x in part[1:4]])
            elif part[0] == "f":
                ids = [int(c.split("/")[0]) for c in part[1:]]
                ids = [i - 1 if i > 0 else len(verts) + i for i in ids]
                tris += [[ids[0], ids[k], ids[k + 1]] for k in range(1, len(ids) - 1)]
    return np.array(verts), np.array(tris, dtype=np.int64)


def real_bunny_scene(M, path):
    """The Stanford bunny (an OBJ at ``path``: 35,947 vertices, 69,451 triangles),
    smooth-shaded, about 1.6 m long, resting on the stand-in's 50x50 ground."""
    import bpy
    D = M["demo_scene"]
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    bunny, ground = D.suzanne_over_plane(0, grid=50)      # its Suzanne gets the bunny's mesh
    verts, tris = read_obj(path)
    verts = verts[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])     # OBJ's y up -> Blender's z up
    verts = (verts - verts.mean(axis=0)) * (1.6 / np.ptp(verts[:, 0]))
    verts[:, 2] -= verts[:, 2].min() - 0.002                     # resting just above the ground
    mesh = bpy.data.meshes.new("Bunny")
    mesh.from_pydata(verts.tolist(), [], tris.tolist())
    mesh.shade_smooth()
    mesh.materials.append(bunny.data.materials[0])
    bunny.data, bunny.name = mesh, "Bunny"
    bunny.location, bunny.rotation_euler = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    D.make_world(scene, D.bundled_hdri("courtyard"))
    return scene, [bunny, ground]


def paper_scene(M):
    import bpy
    scene, objs = bench_bake.demo(M, subdivisions=2, grid=88)
    return bpy.context.scene, objs


# --- the sections -------------------------------------------------------------------

def section_cycles(M, args):
    scene, objs = courtyard_scene(M)
    nv = sum(len(o.data.vertices) for o in objs)
    E = M["error"]
    print(f"\n== cycles: Suzanne subdivided twice over a 60x60 ground ({nv:,} vertices), courtyard; "
          f"reference Cycles {args.reference_samples} spp ==")
    t_ref, ref = cycles(M, scene, objs, args.reference_samples, seed=0,
                        keep=reference_file("courtyard", args.reference_samples))
    print(f"  reference: {t_ref:.1f} s (kept in the temp folder for later runs)")
    warm_up(M, objs)
    ratios = []
    for rep in range(args.repeat):
        la = load_average()
        curve = []
        for spp in args.cycles_samples:
            t, c = cycles(M, scene, objs, spp)
            curve.append((spp, t, E.rel_rmse(c, ref)))
        t_prt, irr, report = prt_bake(M, objs)
        err = E.rel_rmse(irr, ref)
        t_cyc, how = time_at_error(curve, err)
        ratios.append(t_prt / t_cyc)
        print(f"  run {rep + 1} (load {la:.2f}): " + "; ".join(f"Cycles {s} spp {t:.2f} s {e:.2%}"
                                                           for s, t, e in curve))
        print(f"    PRT default: {t_prt:.2f} s, {err:.2%} ({describe(report)}); Cycles at {err:.2%}: "
              f"{t_cyc:.2f} s ({how}); PRT / Cycles = {t_prt / t_cyc:.2f}x (target: at most 0.5x)")
        for label, kw in (("BVHTree engine", dict(ray_engine='BVHTREE')),
                          ("no early stop", dict(early_stop=False)),
                          ("--denoise", dict(denoise=True))):
            t, irr2, rep2 = prt_bake(M, objs, **kw)
            err2 = E.rel_rmse(irr2, ref)
            t_cyc2, _ = time_at_error(curve, err2)
            print(f"    PRT {label}: {t:.2f} s, {err2:.2%} ({describe(rep2)}); "
                  f"{t / t_cyc:.2f}x Cycles at PRT default's error, {t / t_cyc2:.2f}x Cycles at its own")
    print(f"  PRT / Cycles at PRT's error over {args.repeat} runs: "
          f"{min(ratios):.2f}-{max(ratios):.2f}x (load at the end {load_average():.2f})")
    return ratios


def _against_loop(M, args, scene, objs, label, reference_samples):
    E = M["error"]
    nv = sum(len(o.data.vertices) for o in objs)
    t_ref, ref = cycles(M, scene, objs, reference_samples, seed=0, keep=reference_file(label, reference_samples))
    print(f"  {label}: {nv:,} vertices; Cycles {reference_samples} spp reference {t_ref:.1f} s")
    warm_up(M, objs)
    ratios = []
    for rep in range(args.repeat):
        la = load_average()
        t_loop, us = bare_loop_seconds(M, objs, sample=args.loop_sample, seed=rep)
        t_prt, irr, report = prt_bake(M, objs)
        t_all, irr_all, rep_all = prt_bake(M, objs, early_stop=False)
        t_old, irr_old, rep_old = prt_bake(M, objs, ray_engine='BVHTREE', early_stop=False)
        t_dn, irr_dn, rep_dn = prt_bake(M, objs, denoise=True)
        ratios.append(t_prt / t_loop)
        print(f"  run {rep + 1} (load {la:.2f}): bare BVHTree loop, 256 rays x {nv:,} vertices: "
              f"{t_loop:.1f} s ({us:.2f} us/ray)")
        print(f"    PRT default: {t_prt:.2f} s = {t_prt / t_loop:.3f}x the loop, {E.rel_rmse(irr, ref):.2%} "
              f"against Cycles ({describe(report)})")
        print(f"    PRT --all-rays (no early stop): {t_all:.2f} s = {t_all / t_loop:.3f}x the loop, "
              f"{E.rel_rmse(irr_all, ref):.2%} against Cycles ({describe(rep_all)}); default / --all-rays "
              f"{t_prt / t_all:.2f}x")
        print(f"    PRT BVHTree, every ray: {t_old:.2f} s = {t_old / t_loop:.3f}x the loop, "
              f"{E.rel_rmse(irr_old, ref):.2%} against Cycles ({describe(rep_old)})")
        print(f"    PRT --denoise: {t_dn:.2f} s = {t_dn / t_loop:.3f}x the loop, "
              f"{E.rel_rmse(irr_dn, ref):.2%} against Cycles ({describe(rep_dn)})")
    print(f"  default bake / bare loop over {args.repeat} runs: {min(ratios):.3f}-{max(ratios):.3f}x")
    return ratios


def section_bunny(M, args):
    print("\n== bunny-like: a dense scanned-like mesh (Suzanne subdivided three times, displaced) "
          "on a 50x50 ground, courtyard; target: at most 0.2x the bare loop ==")
    if args.bunny_obj:
        print(f"   (the real Stanford bunny from {args.bunny_obj})")
        scene, objs = real_bunny_scene(M, args.bunny_obj)
        return _against_loop(M, args, scene, objs, "bunny", args.bunny_samples)
    scene, objs = bunny_scene(M)
    return _against_loop(M, args, scene, objs, "scan", args.bunny_samples)


def section_paper(M, args):
    print("\n== the seed paper's case (bench_bake.py), order 5, forest; "
          "target: at most 0.5x the bare loop, at most 8.5% against Cycles ==")
    scene, objs = paper_scene(M)
    return _against_loop(M, args, scene, objs, "paper", args.reference_samples)


def section_relight(M, args):
    print("\n== relight: 250,000 vertices (target: at most 3x the matmul + foreach_set limit) ==")
    out = []
    for rep in range(args.repeat):
        print(f"  run {rep + 1} (load {load_average():.2f})")
        lim, rel = bench_bake.section_relight(M, grid=500)
        out.append(rel / lim)
    print(f"  relight / limit over {args.repeat} runs: {min(out):.2f}-{max(out):.2f}x")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", default="cycles,bunny,paper,relight")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--reference-samples", type=int, default=1024)
    ap.add_argument("--bunny-obj", default=None,
                    help="the Stanford bunny as an OBJ file (e.g. data/stanford-bunny.obj of "
                         "github.com/alecjacobson/common-3d-test-models; not shipped here): "
                         "the bunny section bakes it instead of the stand-in")
    ap.add_argument("--bunny-samples", type=int, default=256,
                    help="Cycles samples of the bunny-like scene's reference (default 256)")
    ap.add_argument("--cycles-samples", default="8,16,32,64",
                    type=lambda s: [int(x) for x in s.split(",")])
    ap.add_argument("--loop-sample", type=int, default=200_000,
                    help="rays of the bare loop actually cast (its time is scaled to every vertex)")
    args = ap.parse_args()
    M = bench_bake.load()
    import bpy
    print(f"bench_vs_cycles: {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, bpy "
          f"{bpy.app.version_string}, load average {load_average():.2f}")
    sections = args.sections.split(",")
    for name in ("cycles", "bunny", "paper", "relight"):
        if name in sections:
            globals()[f"section_{name}"](M, args)
    print(f"\nload average at the end: {load_average():.2f}")


if __name__ == "__main__":
    main()
