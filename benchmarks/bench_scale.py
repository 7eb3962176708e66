"""Production scenes (issue 24), as ratios measured in one run (prints only; no asserts).

Sections (``--sections``, default relight,relight_cost,bake):

relight  The 400-prop scene: ``--props`` icospheres (subdivisions 3, 162 vertices
         each, flat shaded, so stored per face corner) over a 64x64 ground grid,
         forest HDRI, order 5, all baked; against the very same triangles joined into
         one object (and the ground), baked the same way.  The time of
         relight_job.relight_objects over all of them (transfer in memory, best of
         ``--repeat``, interleaved), props against joined; then Live's relight
         (live.relight_scene with force) the same way.
relight_cost  One grid of 250k vertices (issue 26): relight_objects against one matmul
         plus one RGBA fill and one foreach_set, interleaved, best of 15.
contact  (not in the default) Contact rules 3-5 for the ``--contact-props`` (100) scene:
         the elements in reach found at once against each asked one by one.
bake     The props scene for each count of ``--bake-props`` (default 100,400) baked
         (default settings: shadowed, suns Auto, early stop, Embree) in batches
         (bake/batches.py), the same with every object alone (no batches: the bake
         before them) and the same triangles joined; wall time of BakeJob.run,
         against the joined object, interleaved.
memory   (not in the default) A smooth UV sphere over a grid (default 961k vertices in
         all: ``--sphere 700``, ``--grid 693``), default settings, order 5: bake time,
         peak RSS above the process with the meshes built, per vertex and per stage;
         against the bare cost of 256 embreex rays per vertex in 2 threads.
         ``--vertices N``: about N vertices, half in each (the 10M case: 10000000);
         ``--no-bare``: no bare rays; ``--share I/N``: one farm share's bake instead.
floor    (not in the default) The memory section's scene (``--sphere``, ``--grid``,
         ``--vertices``), no bake: what the estimator's own per-ray work costs at 256
         rays from every vertex, against the memory section's bare loop, all in 2
         threads in one run: Embree alone on the bake's own directions (made
         beforehand), then with their directions made (core.sampling), then with the
         SH basis and its two sums at every ray (core.sh, as core.transfer makes them);
         and the bare loop's own rays through Embree alone. The least work of a bake
         that casts every ray and sums the basis at each: how near "no worse than the
         bare cost" can come without changing the values.

Run: .venv/bin/python benchmarks/bench_scale.py [--sections relight,relight_cost,bake] [--props 400]
     [--reuse: the relight section relights the bakes of an earlier run]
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


def load():
    import bpy  # noqa: F401
    import cli
    ext = cli.load_checkout_as_extension()
    names = {"job": "bake", "settings": "bake", "relight_job": "bake", "demo_scene": "evaluation",
             "storage": "blender", "rays": "blender", "batches": "bake", "sampling": "core", "sh": "core"}
    M = {n: importlib.import_module(f"{ext.__name__}.{pkg}.{n}") for n, pkg in names.items()}
    M["live"] = importlib.import_module(f"{ext.__name__}.live")
    return M


def settings(M, **kw):
    base = {"order": 5, "skip_unchanged": False}
    base.update(kw)
    return M["settings"].BakeSettings(**base)


def props_scene(M, props, joined):
    """The ground and ``props`` flat icospheres on a square lattice above it; with
    ``joined`` the icospheres are one object.  Returns the mesh objects."""
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    M["demo_scene"].make_world(scene, M["demo_scene"].bundled_hdri("forest"))
    side = int(np.ceil(np.sqrt(props)))
    size = 1.2 * side
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=63, y_subdivisions=63, size=size)
    ground = bpy.context.object
    ground.name = "Ground"
    objs = []
    for i in range(props):
        x, y = (i % side - (side - 1) / 2) * 1.2, (i // side - (side - 1) / 2) * 1.2
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=0.4, location=(x, y, 0.45))
        o = bpy.context.object
        o.name = f"Prop{i:03d}"
        objs.append(o)
    if joined:
        bpy.ops.object.select_all(action='DESELECT')
        for o in objs:
            o.select_set(True)
        bpy.context.view_layer.objects.active = objs[0]
        bpy.ops.object.join()
        objs = [bpy.context.object]
        objs[0].name = "Props"
    for o in objs:
        for p in o.data.polygons:
            p.use_smooth = False
    return [ground] + objs


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def section_relight(M, props, repeat, rays, reuse=False):
    import bpy
    print(f"\n== relight: {props} props of 162 vertices against them joined, order 5 ==")
    files = {}
    for joined in (False, True):
        path = os.path.join(tempfile.gettempdir(), f"prt_scale_{'joined' if joined else 'props'}.blend")
        if reuse and os.path.exists(path):
            files[joined] = path
            continue
        objs = props_scene(M, props, joined)
        t, _ = timed(lambda: M["job"].BakeJob(bpy.context, objs, settings(M, rays=rays)).run())
        bpy.ops.wm.save_as_mainfile(filepath=path)
        files[joined] = path
        print(f"  baked {'joined' if joined else 'props '} ({len(objs)} objects, {rays} rays): {t:.1f} s")
    best = {}
    for kind in ("relight_objects", "live"):
        for _ in range(repeat):
            for joined in (False, True):
                bpy.ops.wm.open_mainfile(filepath=files[joined])
                scene = bpy.context.scene
                objs = [o for o in scene.objects if o.type == 'MESH']
                if kind == "relight_objects":
                    fn = lambda: M["relight_job"].relight_objects(scene, objs)
                else:
                    fn = lambda: M["live"].relight_scene(scene, force=True)
                fn()                                    # warm: transfers and world in memory
                ts = [timed(fn)[0] for _ in range(5)]
                best[kind, joined] = min(best.get((kind, joined), 1e9), min(ts))
        p, j = best[kind, False], best[kind, True]
        print(f"  {kind}: props {p * 1e3:.1f} ms, joined {j * 1e3:.1f} ms: {p / j:.2f}x (target 2x)")
    return best


def section_relight_cost(M, grid=500, repeat=15):
    """Issue 26: one object of grid^2 vertices (UNSHADOWED bake, order 5): relight_objects
    against one float32 (V x 25) @ (25 x 3) matmul plus one RGBA fill and one
    foreach_set, interleaved, best of ``repeat``; the matmul with numpy's OpenBLAS
    held to one thread as the relight holds it (bake/blas_threads.py) and as it
    comes (two threads)."""
    import bpy
    blas = importlib.import_module(M["job"].__name__.rsplit(".", 1)[0] + ".blas_threads")
    print(f"\n== relight cost: {grid * grid:,} vertices, order 5 ==")
    bpy.ops.wm.read_homefile(use_empty=True)
    M["demo_scene"].make_world(bpy.context.scene, M["demo_scene"].bundled_hdri("forest"))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=grid - 1, y_subdivisions=grid - 1, size=4.0)
    obj = bpy.context.object
    nv = len(obj.data.vertices)
    M["job"].BakeJob(bpy.context, [obj], settings(M, mode='UNSHADOWED')).run()
    scene = bpy.context.scene
    R = M["relight_job"]
    R.relight_objects(scene, [obj])
    transfer, _, _ = R.cached_transfer(obj.data)
    lig = (np.random.default_rng(0).normal(size=(25, 3)) / np.pi).astype(np.float32)
    attr = obj.data.color_attributes["prt_relit"]
    rgba = np.ones((nv, 4), dtype=np.float32)

    def limit():
        rgba[:, :3] = transfer @ lig
        attr.data.foreach_set("color", rgba.ravel())

    def limit_one():
        with blas.one_thread():
            limit()
    best = {}
    for _ in range(repeat):
        for name, fn in (("limit, BLAS as it comes", limit), ("limit, one BLAS thread", limit_one),
                         ("relight_objects", lambda: R.relight_objects(scene, [obj]))):
            best[name] = min(best.get(name, 1e9), timed(fn)[0])
    rel = best["relight_objects"]
    for name in ("limit, BLAS as it comes", "limit, one BLAS thread"):
        print(f"  {name}: {best[name] * 1e3:.1f} ms; relight {rel * 1e3:.1f} ms = {rel / best[name]:.2f}x "
              f"(bound 3x)")
    return best


def rss_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def fast_grid(name, side, size):
    """A flat grid of side x side vertices and (side - 1)^2 quads, ``size`` across,
    built with foreach_set (Blender's primitive is slow at millions of vertices)."""
    import bpy
    t = np.linspace(-size / 2, size / 2, side, dtype=np.float32)
    co = np.zeros((side, side, 3), np.float32)
    co[..., 0], co[..., 1] = t[None, :], t[:, None]
    vid = np.arange(side * side, dtype=np.int32).reshape(side, side)
    quads = np.stack([vid[:-1, :-1], vid[:-1, 1:], vid[1:, 1:], vid[1:, :-1]], axis=-1).reshape(-1)
    me = bpy.data.meshes.new(name)
    me.vertices.add(side * side)
    me.vertices.foreach_set("co", co.ravel())
    me.loops.add(len(quads))
    me.loops.foreach_set("vertex_index", quads)
    me.polygons.add(len(quads) // 4)
    me.polygons.foreach_set("loop_start", np.arange(0, len(quads), 4, dtype=np.int32))
    me.update(calc_edges=True)
    return me


def sphere_scene(M, grid, sphere):
    """The memory section's scene: a smooth UV sphere (``sphere`` segments and rings)
    over a grid x grid ground, 8 across, forest HDRI. Returns [sphere, ground]."""
    import bpy
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from blender_helpers import fast_uv_sphere
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    M["demo_scene"].make_world(scene, M["demo_scene"].bundled_hdri("forest"))
    ball = bpy.data.objects.new("Sphere", fast_uv_sphere("Sphere", sphere, sphere))
    ball.location.z = 1.05
    scene.collection.objects.link(ball)
    ground = bpy.data.objects.new("Grid", fast_grid("Grid", grid, 8.0))
    scene.collection.objects.link(ground)
    bpy.context.view_layer.update()
    return [ball, ground]


#: Rays per vertex of the bare loop and the floor section (the bake's default).
BARE_RAYS = 256


def embree_scene(objs):
    """An embreex scene of ``objs``' world triangles; with each object's world vertex
    positions and normals (float64, stacked), and one random corner per vertex (the
    bare loop's origins)."""
    from embreex import mesh_construction, rtcore_scene
    tris, pos, nrm = [], [], []
    for o in objs:
        me = o.data
        me.calc_loop_triangles()
        co = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
        no = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("normal", no)
        mw = np.asarray(o.matrix_world, dtype=np.float32)
        co = co.reshape(-1, 3) @ mw[:3, :3].T + mw[:3, 3]
        lt = np.empty(len(me.loop_triangles) * 3, np.int32)
        me.loop_triangles.foreach_get("vertices", lt)
        tris.append(co[lt.reshape(-1, 3)])
        pos.append(co)
        nrm.append(no.reshape(-1, 3) @ mw[:3, :3].T)
    tris = np.concatenate(tris).astype(np.float32)
    emb = rtcore_scene.EmbreeScene()
    mesh_construction.TriangleMesh(emb, tris)
    pos = np.concatenate(pos).astype(np.float64)
    pts = tris.reshape(-1, 3)[np.random.default_rng(0).integers(0, tris.shape[0] * 3, len(pos))]
    return emb, pos, np.concatenate(nrm).astype(np.float64), pts


def bare_batch(pts, a, chunk):
    """The bare loop's rays of origins a..a+chunk: BARE_RAYS random directions (the
    whole sphere) from each random corner, nudged off it: (origins, directions) float32."""
    o = np.repeat(pts[a:a + chunk], BARE_RAYS, axis=0) + np.float32(1e-3)
    d = np.random.default_rng(a).normal(size=o.shape).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d


def bare_rays(emb, pts, a, chunk, pre=None):
    """The bare loop's Embree occlusion of ``bare_batch``, made here or taken from
    ``pre`` (made beforehand). Returns how many rays were occluded."""
    o, d = bare_batch(pts, a, chunk) if pre is None else pre[a]
    return int((emb.run(o, d, query='OCCLUDED') >= 0).sum())


def section_floor(M, grid, sphere):
    """What the estimator's own per-ray work costs against the bare loop (see the
    module docstring): chunks of 256 vertices, 2 threads, one run."""
    from concurrent.futures import ThreadPoolExecutor
    objs = sphere_scene(M, grid, sphere)
    emb, pos, nrm, pts = embree_scene(objs)
    smp, shm = M["sampling"], M["sh"]
    nv, order, chunk = len(pos), 5, 256
    n = order * order
    unit, _ = smp.normalize_normals(nrm)
    seeds = smp.vertex_seeds(0, np.arange(nv))
    ids = np.arange(BARE_RAYS, dtype=np.float64)
    starts = range(0, nv, chunk)
    print(f"\n== floor: {nv:,} vertices, {nv * BARE_RAYS / 1e6:.1f}M rays ({BARE_RAYS} a vertex), order 5, "
          f"2 threads, load {os.getloadavg()[0]:.2f} ==")

    def dirs(a):
        return smp.directions_at("low_discrepancy", BARE_RAYS, ids, unit[a:a + chunk], seeds[a:a + chunk])

    def cast(a, d):
        o = np.repeat((pos[a:a + chunk] + 1e-4 * unit[a:a + chunk]).astype(np.float32), BARE_RAYS, axis=0)
        return emb.run(o, np.ascontiguousarray(d.reshape(-1, 3), dtype=np.float32), query='OCCLUDED') == 0

    def with_basis(a):          # core.transfer's pass 2, blocks of 20 vertices
        d = dirs(a)
        occ = cast(a, d).reshape(-1, BARE_RAYS)
        s_all, s_vis = np.zeros((len(d), n)), np.zeros((len(d), n))
        for r0 in range(0, len(d), 20):
            comp = np.moveaxis(d[r0:r0 + 20], 2, 0)
            y = shm.eval_sh_components(comp[0], comp[1], comp[2], order).reshape(n, -1, BARE_RAYS)
            vis = (~occ[r0:r0 + 20]).astype(np.float64)
            s_all[r0:r0 + 20] = y.sum(axis=2).T
            s_vis[r0:r0 + 20] = np.einsum("nkb,kb->kn", y, vis)
        return float(s_vis.sum() + s_all.sum())

    bare_starts = range(0, nv, 4096)        # the memory section's bare chunks

    def timed(fn, over=starts):
        t0 = time.perf_counter()
        with ThreadPoolExecutor(2) as pool:
            list(pool.map(fn, over))
        return time.perf_counter() - t0

    def timed_bare(pre=None):
        return timed(lambda a: bare_rays(emb, pts, a, 4096, pre), bare_starts)
    made = {a: dirs(a) for a in starts}
    t_bare = timed_bare()
    label = "bare loop (the memory section's)"
    print(f"  {label:<52} {t_bare:6.1f} s")
    rows = [("Embree alone, the bake's own directions", lambda a: int(cast(a, made[a]).sum())),
            ("+ their directions (core.sampling)", lambda a: int(cast(a, dirs(a)).sum())),
            ("+ the SH basis and its two sums at every ray", with_basis)]
    for name, fn in rows:
        t = timed(fn)
        print(f"  {name:<52} {t:6.1f} s  {t / t_bare:.2f}x bare")
    made.clear()
    made_bare = {a: bare_batch(pts, a, 4096) for a in bare_starts}
    t = timed_bare(made_bare)
    label = "the bare loop's own rays, Embree alone"
    print(f"  {label:<52} {t:6.1f} s  {t / t_bare:.2f}x bare")
    made_bare.clear()
    t2 = timed_bare()
    print(f"  {'bare loop again':<52} {t2:6.1f} s")


def section_memory(M, grid, sphere, bare=True, share=None):
    """A smooth UV sphere (``sphere`` segments and rings) over a grid x grid ground,
    default settings, order 5: the bake's wall time and the peak RSS above the
    process with the meshes built, per vertex, and per stage of the bake (the
    progress text the job yields; the commit apart), sampled every 5 ms; then the
    bare cost of the same number of rays (256 per vertex, random directions from
    each vertex, Embree occlusion in 2 threads) over the same triangles."""
    import threading
    import bpy
    objs = sphere_scene(M, grid, sphere)
    ball, ground = objs
    nv = sum(len(o.data.vertices) for o in objs)
    base = rss_bytes()
    print(f"\n== memory{'' if share is None else f' of share {share[0]}/{share[1]}'}: {nv:,} vertices (sphere {len(ball.data.vertices):,}, ground "
          f"{len(ground.data.vertices):,}), default settings, order 5 ==")
    print(f"  RSS with the meshes built: {base / 2**20:.0f} MB")
    state = {"stage": "start", "peak": {}, "stop": False}

    def sample():
        while not state["stop"]:
            r = rss_bytes()
            st = state["stage"]
            state["peak"][st] = max(state["peak"].get(st, 0), r)
            time.sleep(0.005)
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.perf_counter()
    job = M["job"].BakeJob(bpy.context, objs, settings(M), share=share)
    for _, text in job.steps():
        state["stage"] = text
    if share is None:
        state["stage"] = "commit (writes)"
        job.commit()
    else:                                   # a farm share: its part file, as `bake --chunk` writes it
        state["stage"] = "write_part"
        job.write_part(os.path.join(tempfile.mkdtemp(prefix="prt_share_"), "part.npz"))
    t_bake = time.perf_counter() - t0
    state["stage"] = "after"
    time.sleep(0.05)
    state["stop"] = True
    th.join()
    peak = max(state["peak"].values())
    print(f"  bake {t_bake:.1f} s; peak RSS {peak / 2**20:.0f} MB, +{(peak - base) / 2**20:.0f} MB over the "
          f"meshes: {(peak - base) / nv:.0f} bytes per vertex")
    for o in objs:                  # what each object cast, and what the early stop did
        rep = job.results[o.name].report
        stop = rep.get("early_stop") or {}
        print(f"  {o.name}: {rep['rays_cast']:,} rays; early stop {'on' if stop.get('used') else 'off'} "
              f"(predicted {stop.get('predicted_saving', 0):.0%} fewer rays, set by {stop.get('binding')})")
    for st, r in state["peak"].items():
        print(f"    {st:<28} peak +{(r - base) / 2**20:7.0f} MB  ({(r - base) / nv:6.0f} B/vertex)")
    sys.stdout.flush()
    if not bare:
        return peak - base, t_bake, None
    from concurrent.futures import ThreadPoolExecutor
    emb, _, _, pts = embree_scene(objs)
    t0 = time.perf_counter()
    with ThreadPoolExecutor(2) as pool:
        list(pool.map(lambda a: bare_rays(emb, pts, a, 4096), range(0, nv, 4096)))
    t_bare = time.perf_counter() - t0
    print(f"  bare embreex, {BARE_RAYS} rays per vertex in 2 threads: {t_bare:.1f} s; bake / bare {t_bake / t_bare:.2f}x")
    return peak - base, t_bake, t_bare


def section_contact(M, props, repeat):
    """Contact rules 3-5 (blender/contact.py) for every object of the props scene,
    each on a fresh scene geometry: as shipped (the elements in reach found at once,
    core/near_boxes.py, and only those asked of the BVHTree one by one) against
    every candidate asked one by one (the loop before), interleaved, best of
    ``repeat``; with the props 5 cm above the ground (touching nothing) and resting
    on it (their bottom vertex on the ground).  The two must agree bit for bit."""
    import bpy
    contact = importlib.import_module(M["job"].__name__.rsplit(".", 2)[0] + ".blender.contact")
    geometry = importlib.import_module(M["job"].__name__.rsplit(".", 2)[0] + ".blender.geometry")
    real = contact._near_other
    every = lambda tgt, scene, ids, points: np.ones(len(ids), dtype=bool)   # noqa: E731
    for lift, name in ((0.45, "5 cm above the ground"), (0.4, "resting on the ground")):
        objs = props_scene(M, props, False)
        for o in objs[1:]:
            o.location.z = lift
        bpy.context.view_layer.update()
        print(f"\n== contact: {props} props of 162 vertices (flat: per corner), {name} ==")
        best, states = {}, {}
        for _ in range(repeat):
            for case, fn in (("at once", real), ("one by one", every)):
                contact._near_other = fn
                try:
                    geo = geometry.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get())
                    targets = [geo.target(o) for o in objs]
                    t0 = time.perf_counter()
                    out = [(tgt.pressed.copy(), tgt.ray_origins(np.arange(tgt.vertex_count)))
                           for tgt in targets]
                    t = time.perf_counter() - t0
                finally:
                    contact._near_other = real
                best[case] = min(best.get(case, 1e9), t)
                states[case] = out
        same = all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
                   for a, b in zip(states["at once"], states["one by one"]))
        pressed = sum(int(p.sum()) for p, _ in states["at once"])
        print(f"  contact for {len(objs)} objects: at once {best['at once']:.2f} s, one by one "
              f"{best['one by one']:.2f} s: {best['one by one'] / best['at once']:.1f}x faster; "
              f"bit for bit the same: {same}; {pressed} elements pressed")


def section_bake(M, props, repeat):
    """``props`` (a list of counts): each count's props bake in batches (bake/batches.py),
    the same without batches (every object alone: the bake before issue 24's
    batches) and the same triangles joined, in one run."""
    import bpy
    batches = M["batches"]
    out = {}
    M["job"].BakeJob(bpy.context, props_scene(M, 4, False), settings(M)).run()    # warm-up: world, imports
    for count in props:
        print(f"\n== bake: {count} props of 162 vertices against them joined, default settings, order 5 ==")
        best = {}
        for _ in range(repeat):
            for case in ("batched", "unbatched", "joined"):
                objs = props_scene(M, count, case == "joined")
                small = batches.SMALL_OBJECT
                if case == "unbatched":
                    batches.SMALL_OBJECT = 0          # every object alone
                try:
                    t, job = timed(lambda: M["job"].BakeJob(bpy.context, objs, settings(M)).run())
                finally:
                    batches.SMALL_OBJECT = small
                best[case] = min(best.get(case, 1e9), t)
                print(f"  {case:<9}: {t:.1f} s")
        print(f"  {count} props: batched {best['batched']:.1f} s = {best['batched'] / best['joined']:.2f}x, "
              f"unbatched {best['unbatched']:.1f} s = {best['unbatched'] / best['joined']:.2f}x the joined "
              f"object's {best['joined']:.1f} s (target 1.3x)")
        out[count] = best
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sections", default="relight,relight_cost,bake")
    ap.add_argument("--props", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--bake-props", default="100,400", help="bake: the prop counts, comma-separated")
    ap.add_argument("--relight-rays", type=int, default=32,
                    help="rays of the bakes the relight section relights (the relight does not depend on them)")
    ap.add_argument("--grid", type=int, default=693, help="memory: the ground's vertices per side")
    ap.add_argument("--sphere", type=int, default=700, help="memory: the sphere's segments (and rings)")
    ap.add_argument("--contact-props", type=int, default=100, help="contact: the prop count")
    ap.add_argument("--vertices", type=int, default=0,
                    help="memory: about this many vertices, half in the sphere and half in the grid "
                         "(overrides --grid and --sphere)")
    ap.add_argument("--share", default=None, help="memory: bake only this share I/N (as `bake --chunk I/N`)")
    ap.add_argument("--no-bare", action="store_true", help="memory: skip the bare embreex rays")
    ap.add_argument("--reuse", action="store_true", help="relight: the bakes of an earlier run, if there")
    args = ap.parse_args()
    M = load()
    import bpy
    print(f"bench_scale: {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, bpy {bpy.app.version_string}, "
          f"load average {os.getloadavg()[0]:.2f}")
    sections = args.sections.split(",")
    if "relight" in sections:
        section_relight(M, args.props, args.repeat, args.relight_rays, args.reuse)
    if "relight_cost" in sections:
        section_relight_cost(M)
    if "contact" in sections:
        section_contact(M, args.contact_props, args.repeat)
    if "bake" in sections:
        section_bake(M, [int(p) for p in args.bake_props.split(",")], args.repeat)
    grid, sphere = args.grid, args.sphere
    if args.vertices:
        grid = sphere = int(round(np.sqrt(args.vertices / 2)))
    if "memory" in sections:
        share = None if args.share is None else tuple(int(x) for x in args.share.split("/"))
        section_memory(M, grid, sphere, bare=not args.no_bare, share=share)
    if "floor" in sections:
        section_floor(M, grid, sphere)
    print(f"\nload average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
