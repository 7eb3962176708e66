"""The batch ray engine (blender/rays.py, issue 17): Embree (embreex) and Blender's
BVHTree behind one interface, against closed-form answers and against each other;
threads never change an answer; the bake, the report, the panel and the CLI say
which engine ran; a missing Embree gives one clear error (or Auto's fallback)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from blender_helpers import constant_world, module, on_ci, select_only, uv_sphere

bpy = pytest.importorskip("bpy")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENGINES = ("BVHTREE", "EMBREE")


@pytest.fixture
def R(ext):
    """The ray engines' module, with Embree there: without it the Embree items skip,
    but under CI (env CI=true), whose set-up installs embreex, they fail (else the
    "5.3 on Embree" leg would quietly run the BVHTree)."""
    rays = module(ext, "rays")
    ok, why = rays.embree_status()
    if not ok:
        if on_ci():
            pytest.fail(f"CI: embreex does not import ({why}); .ci/setup installs it")
        pytest.skip(f"embreex is not installed here ({why})")
    return rays


def unit_quad(z=0.0):
    """Corners and triangles of the square [0, 1]^2 at height z, after a sentinel
    (triangle 0, a point) as the scene geometry lays it out."""
    pts = np.array([[0, 0, z], [1, 0, z], [1, 1, z], [0, 1, z], [0, 0, z]], dtype=np.float64)
    tris = np.array([[4, 4, 4], [0, 1, 2], [0, 2, 3]])
    return pts, tris


@pytest.mark.parametrize("name", ENGINES)
def test_engine_answers_match_the_closed_form(R, name):
    eng = R.make_engine(*unit_quad(z=1.0), name)
    assert eng.name == name
    o = np.array([[0.75, 0.25, 0.0], [0.25, 0.75, 0.0], [2.0, 2.0, 0.0], [0.5, 0.5, 2.0]])
    d = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0]])
    tri, t = eng.intersect(o, d)
    assert tri.tolist() == [1, 2, R.SENTINEL, R.SENTINEL]            # the last one points away
    np.testing.assert_allclose(t[:2], [1.0, 1.0], rtol=1e-6)
    assert np.isinf(t[2:]).all()
    assert eng.occluded(o, d).tolist() == [True, True, False, False]
    assert eng.first_triangles(o, d).tolist() == [1, 2, 0, 0]
    # tfar before the quad, tnear past it: no hit; a segment across it: a hit.
    assert eng.occluded(o[:2], d[:2], tfar=0.9).tolist() == [False, False]
    assert eng.occluded(o[:2], d[:2], tnear=1.1).tolist() == [False, False]
    tri, t = eng.intersect(o[:2], d[:2], tnear=0.5, tfar=np.array([2.0, 0.7]))
    assert tri.tolist() == [1, 0]
    np.testing.assert_allclose(t[0], 1.0, rtol=1e-6)                 # from the origin, not tnear
    # index: several rays per origin, or any origin per ray.
    dirs = np.array([[0, 0, 1.0], [0, 0, -1.0]] * 2)
    assert eng.occluded(o[:2], dirs, 2).tolist() == [True, False, True, False]
    assert eng.occluded(o, dirs[:3], np.array([2, 0, 0])).tolist() == [False, False, True]


def scene_rays(ext, rays_per_vertex=24):
    """Suzanne over a ground: the geometry and rays from every Suzanne vertex."""
    demo = module(ext, "demo_scene")
    sampling = module(ext, "core.sampling")
    G = module(ext, "geometry")
    bpy.ops.wm.read_homefile(use_empty=True)
    suzanne, _ = demo.suzanne_over_plane(1, grid=12)
    geo = G.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get(), 'BVHTREE')
    tgt = geo.target(suzanne)
    ids = np.arange(tgt.vertex_count)
    dirs = sampling.cosine_hemisphere(rays_per_vertex, tgt.normals, sampling.vertex_seeds(3, ids))
    return geo, tgt, tgt.ray_origins(ids), dirs


def test_embree_and_bvhtree_agree_ray_for_ray(ext, R):
    geo, tgt, origins, dirs = scene_rays(ext)
    flat = dirs.reshape(-1, 3)
    per = dirs.shape[1]
    answers = {}
    for name in ENGINES:
        eng = R.make_engine(*geo.engine_arrays, name)
        answers[name] = eng.intersect(origins, flat, per) + (eng.occluded(origins, flat, per),)
    (tb, db, ob), (te, de, oe) = answers["BVHTREE"], answers["EMBREE"]
    n = len(flat)
    assert n > 40000 and 0.2 < ob.mean() < 0.9
    assert np.count_nonzero(tb != te) <= n * 1e-4, np.count_nonzero(tb != te)
    assert np.count_nonzero(ob != oe) <= n * 1e-4
    same = (tb == te) & (tb != R.SENTINEL)
    np.testing.assert_allclose(de[same], db[same], rtol=1e-4, atol=1e-5 * geo.diagonal)
    assert np.array_equal(ob, tb != R.SENTINEL) and np.array_equal(oe, te != R.SENTINEL)


def test_threads_never_change_an_answer(ext, R):
    geo, tgt, origins, dirs = scene_rays(ext, rays_per_vertex=40)
    flat = dirs.reshape(-1, 3)
    assert len(flat) > 4 * R.PIECE_RAYS
    one = R.EmbreeEngine(*geo.engine_arrays, threads=1)
    four = R.EmbreeEngine(*geo.engine_arrays, threads=4)
    for a, b in zip(one.intersect(origins, flat, 40), four.intersect(origins, flat, 40)):
        assert np.array_equal(a, b)
    assert np.array_equal(one.occluded(origins, flat, 40), four.occluded(origins, flat, 40))
    four.close()


def sphere_over_ground():
    bpy.ops.wm.read_homefile(use_empty=True)
    constant_world(bpy.context.scene, (1.0, 0.9, 0.8))
    ball = uv_sphere("Ball", segments=16, rings=8, location=(0.0, 0.0, 1.1))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=10, y_subdivisions=10, size=4.0)
    ground = bpy.context.object
    ground.name = "Ground"
    select_only(bpy.context, [ball, ground])
    return [ball, ground]


def test_bakes_on_both_engines_agree_within_their_noise(ext, R):
    J, S = module(ext, "job"), module(ext, "settings")
    E = module(ext, "core.error")
    objs = sphere_over_ground()
    out = {}
    for name in ENGINES:
        job = J.BakeJob(bpy.context, objs, S.BakeSettings(order=3, rays=64, ray_engine=name,
                                                          skip_unchanged=False))
        rep = job.run()
        assert rep["ray_engine"]["engine"] == name and rep["ray_engine"]["setting"] == name
        assert all(o["ray_engine"] == name for o in rep["objects"])
        meta = module(ext, "storage").read_meta(objs[1].data)
        assert meta["last_bake"]["ray_engine"] == name
        out[name] = (np.concatenate([job.results[o.name].relit for o in objs]),
                     max(o["error_estimate"]["noise"] for o in rep["objects"]))
    (a, noise_a), (b, noise_b) = out["BVHTREE"], out["EMBREE"]
    assert noise_a > 0
    # Same origins, directions and self-hit rules: the two differ far less than their noise.
    assert E.rel_rmse(b, a) < 0.1 * min(noise_a, noise_b), (E.rel_rmse(b, a), noise_a)


def test_embree_asked_for_and_missing_is_one_clear_error(ext, monkeypatch):
    rays = module(ext, "rays")
    J, S = module(ext, "job"), module(ext, "settings")
    PRTError = module(ext, "core.errors").PRTError
    objs = sphere_over_ground()
    monkeypatch.setattr(rays, "embree_status", lambda: (False, "ModuleNotFoundError: embreex"))
    monkeypatch.delenv(rays.ENV_OVERRIDE, raising=False)
    before = module(ext, "storage").is_baked(objs[0].data)
    with pytest.raises(PRTError, match="Embree ray engine is not available here.*BVHTree"):
        J.BakeJob(bpy.context, objs, S.BakeSettings(order=2, rays=8, ray_engine='EMBREE'))
    assert module(ext, "storage").is_baked(objs[0].data) == before
    # Auto falls back to the BVHTree, and says so.
    rep = J.BakeJob(bpy.context, objs, S.BakeSettings(order=2, rays=8)).run()
    assert rep["ray_engine"] == {"setting": "AUTO", "engine": "BVHTREE", "threads": 1}
    with pytest.raises(PRTError, match="Unknown ray engine"):
        S.BakeSettings(ray_engine='OPTIX').validate()


def test_panel_says_which_engine_cast(ext, R):
    from test_ui import draw
    objs = sphere_over_ground()
    bpy.context.view_layer.objects.active = objs[1]
    for name, label in (("EMBREE", "Cast by Embree"), ("BVHTREE", "Cast by BVHTree")):
        bpy.ops.prt.bake(mode='SHADOWED', order=2, rays=8, suns='OFF', ray_engine=name)
        labels = [e[1] for e in draw(ext.panels.object_data.PRT_PT_object_data, bpy.context)
                  if e[0] == "label"]
        assert label in labels, labels


def test_cli_ray_engine_option(ext, tmp_path):
    sphere_over_ground()
    path = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False)
    report = tmp_path / "r.json"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "cli.py"), "bake", str(path),
                           "--objects", "Ball,Ground", "--order", "2", "--rays", "8",
                           "--ray-engine", "bvhtree", "--output", str(tmp_path / "out.blend"),
                           "--report", str(report)], capture_output=True, text=True, env=env,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rep = json.loads(report.read_text())
    assert rep["ray_engine"]["engine"] == "BVHTREE"
    assert "BVHTree" in proc.stdout, proc.stdout


def test_sun_rays_in_threads_are_one_threads(ext, R):
    """The sun pass casts its chunks in the engine's threads (bake/suns.py,
    core.parallel): the visibility is one thread's bit for bit, and real (some
    vertices lit, some in Suzanne's shadow on the ground)."""
    suns, core_sun = module(ext, "suns"), module(ext, "core.sun")
    demo, G = module(ext, "demo_scene"), module(ext, "geometry")
    bpy.ops.wm.read_homefile(use_empty=True)
    _, ground = demo.suzanne_over_plane(1, grid=40)
    geo = G.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get(), 'EMBREE')
    tgt = geo.target(ground)
    tgt.pressed, tgt.may_hit_own_faces()          # built before the threads (bake/threads.cast_threads)
    sky = [core_sun.Sun(direction=tuple(np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])),
                        radius=0.02, power=(1.0, 1.0, 1.0), share=0.5, texels=1, peak=1.0, spread=0.0),
           core_sun.Sun(direction=(0.0, 0.6, 0.8), radius=0.05, power=(1.0, 1.0, 1.0), share=0.2,
                        texels=1, peak=1.0, spread=0.0)]

    def run(workers):
        gen = suns.cast_visibility(tgt, sky, 8, seed=5, chunk=97, workers=workers)
        while True:
            try:
                next(gen)
            except StopIteration as stop:
                return stop.value
    (v1, c1), (v2, c2) = run(1), run(2)
    assert np.array_equal(v1, v2) and c1 == c2 == tgt.vertex_count * 2 * 8
    assert (v1 == 1.0).mean() > 0.5 and (v1 == 0.0).any()


def test_unshadowed_bake_with_suns_builds_no_engine(ext):
    """An UNSHADOWED bake casts no ray, so it never builds the ray engine, suns or
    not (the sun pass's threads are asked of the engine only when it casts)."""
    J, S, demo = module(ext, "job"), module(ext, "settings"), module(ext, "demo_scene")
    objs = sphere_over_ground()
    demo.make_world(bpy.context.scene, demo.bundled_hdri("sunset"))
    job = J.BakeJob(bpy.context, objs, S.BakeSettings(mode='UNSHADOWED', order=3, skip_unchanged=False))
    for _ in job.steps():
        pass
    assert job.suns and job.results["Ball"].report["suns"]
    assert job.engine_info()["threads"] is None
