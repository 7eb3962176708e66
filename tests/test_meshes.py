"""Meshes as artists have them (issue 15, geometry): flat faces and contact per face
corner against Cycles CORNER bakes, an unapplied Subdivision Surface against a
Cycles bake of an applied copy, and smooth meshes exactly as before.

Figures (docs/meshes.md) are rel_rmse per face corner; Cycles' own noise at these
sample counts is a few percent on these small meshes, so the tolerances are the
issue's (6%, 8%) and the measured figures are well inside them.
"""
import os
import subprocess
import sys

import numpy as np
import pytest

from blender_helpers import module, select_only

bpy = pytest.importorskip("bpy")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: main as this branch last merged it, without issue 15's geometry: the per-vertex bake
#: that smooth meshes must still give bit for bit.  A later change that moves per-vertex
#: results on purpose updates it.
BEFORE = "cd4bebe"


@pytest.fixture
def M(ext):
    bpy.ops.wm.read_homefile(use_empty=True)
    ns = type("M", (), {})()
    for name in ("demo_scene", "references", "storage", "evaluated", "world", "relight_job"):
        setattr(ns, name, module(ext, name))
    ns.error = module(ext, "core.error")
    module(ext, "cache").clear_all()
    ns.scene = bpy.context.scene
    return ns


def forest(M):
    M.demo_scene.make_world(M.scene, M.demo_scene.bundled_hdri("forest"), rotation=(0.0, 0.0, 0.6))


def ground_and_cube(M, height):
    """A 6 m ground (8 x 8 quads) and the default (flat) cube of 1 m, its bottom
    ``height`` above the ground (0: resting on it, as snapping puts it)."""
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=8, y_subdivisions=8, size=6.0)
    ground = bpy.context.object
    ground.name = "Ground"
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.3, 0.2, 0.5 + height))
    cube = bpy.context.object
    cube.name = "Cube"
    for o in (ground, cube):
        o.data.materials.append(M.demo_scene.principled(o.name, (0.8, 0.8, 0.8)))
    return ground, cube


def colors(mesh, name="prt_relit", channels=3):
    attr = mesh.attributes[name]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)[:, :channels].astype(np.float64)


@pytest.mark.parametrize("height,tol", [(0.3, 0.06), (0.0, 0.06)])
def test_flat_cube_per_corner_against_cycles(M, height, tol):
    """The default cube above a ground (height 0.3) and resting on it (0): per face
    corner within 6% of a Cycles CORNER bake, the corners touching the ground too
    (the cube's bottom lies on the ground: no light, as in Cycles)."""
    forest(M)
    ground, cube = ground_and_cube(M, height)
    select_only(bpy.context, [ground, cube])
    bpy.ops.prt.bake(mode='SHADOWED', order=8, rays=256, suns='OFF')
    meta = M.storage.read_meta(cube.data)
    assert meta["domain"] == 'CORNER' and meta["last_bake"]["elements"] == 24
    got = colors(cube.data)
    assert got.shape == (24, 3)
    ref = M.references.cycles_bake(M.scene, [cube], samples=128, with_color=True, domain='CORNER')["Cube"]
    err = M.error.rel_rmse(got, ref)
    z = np.array([cube.data.vertices[loop.vertex_index].co.z for loop in cube.data.loops])
    low = z < 0                                   # the corners at the bottom (touching at height 0)
    err_low = M.error.rel_rmse(got[low], ref[low])
    print(f"\nflat cube at {height}: {err:.2%} per corner, bottom corners {err_low:.2%}")
    assert err < tol and err_low < tol
    if height == 0.0:
        assert meta["last_bake"]["elements_in_contact"] == 4
        bottom = np.array([p.normal.z < -0.5 for p in cube.data.polygons])
        on_ground = np.repeat(bottom, [p.loop_total for p in cube.data.polygons])
        np.testing.assert_array_equal(got[on_ground], 0.0)
        assert np.abs(ref[on_ground]).max() < 1e-3           # Cycles: black too


def smooth_cube_bake(M, height, rays):
    """The cube of ground_and_cube, smooth-shaded (so baked per vertex), baked."""
    forest(M)
    ground, cube = ground_and_cube(M, height)
    cube.data.shade_smooth()
    select_only(bpy.context, [ground, cube])
    bpy.ops.prt.bake(mode='SHADOWED', order=8, rays=rays, suns='OFF')
    assert "domain" not in M.storage.read_meta(cube.data)
    return cube


def test_per_vertex_cube_was_far_off(M):
    """The case of the issue: the same cube baked per vertex (smooth shading, so one
    averaged normal per vertex) is far from Cycles' per-corner bake; the CORNER
    layout is what fixes it (the figure behind the 53% of the issue)."""
    cube = smooth_cube_bake(M, 0.3, rays=64)
    per_vertex = colors(cube.data)[[loop.vertex_index for loop in cube.data.loops]]
    cube.data.shade_flat()
    ref = M.references.cycles_bake(M.scene, [cube], samples=64, with_color=True, domain='CORNER')["Cube"]
    err = M.error.rel_rmse(per_vertex, ref)
    print(f"\nsmooth (per vertex) cube against Cycles per corner: {err:.1%}")
    assert err > 0.25


def job_bake(ext, objects, **kw):
    """A bake of ``objects`` through BakeJob, unchanged objects baked again."""
    J, S = module(ext, "job"), module(ext, "settings")
    return J.BakeJob(bpy.context, objects, S.BakeSettings(skip_unchanged=False, **kw)).run()


def without_contact_rules(monkeypatch, ext):
    """Contact rules 3-5 off: nothing pressed, no origin moved (the bake before them)."""
    def none(target, scene, own_box):
        n = target.vertex_count
        return np.zeros(n, dtype=bool), np.zeros(n, dtype=np.int64), None
    monkeypatch.setattr(module(ext, "bake_target"), "contact_state", none)


def test_smooth_box_resting_on_the_ground_against_cycles(M, ext, monkeypatch):
    """A smooth-shaded box resting on the ground, per vertex against Cycles' POINT
    bake (its corners averaged): contact rules 3-4 put the bottom rim's ray origins
    above the ground and black out the vertices pressed on it.  What is left is
    Cycles' per-corner average at the rim, which one origin per vertex cannot give
    (docs/meshes.md: 11% overall).  The same bake with the rules off, in this run
    against the same Cycles bake, is the baseline the rules must beat by a margin
    (measured: 11.8% and 63% against 14.4% and 82%)."""
    cube = smooth_cube_bake(M, 0.0, rays=128)
    got = colors(cube.data)
    ref = M.references.cycles_bake(M.scene, [cube], samples=128, with_color=True)["Cube"]
    with monkeypatch.context() as m:
        without_contact_rules(m, ext)
        job_bake(ext, [bpy.data.objects["Ground"], cube], mode='SHADOWED', order=8, rays=128, suns='OFF')
        before = colors(cube.data)
    low = np.array([v.co.z < 0 for v in cube.data.vertices])
    err, err_before = M.error.rel_rmse(got, ref), M.error.rel_rmse(before, ref)
    low_err, low_before = M.error.rel_rmse(got[low], ref[low]), M.error.rel_rmse(before[low], ref[low])
    print(f"\nsmooth box resting on the ground, per vertex: {err:.1%}, bottom vertices {low_err:.0%}"
          f" (without the contact rules {err_before:.1%} and {low_before:.0%})")
    assert err < 0.125 and low_err < 0.70
    assert err < err_before - 0.015 and low_err < low_before - 0.1


def test_unapplied_subdivision_against_cycles_of_an_applied_copy(M):
    """Suzanne with an unapplied Subdivision Surface (level 2) over a ground: the
    evaluated mesh's relit colours (what renders) within 8% of a Cycles bake of a
    copy with the modifier applied."""
    forest(M)
    suzanne, ground = M.demo_scene.suzanne_over_plane(0, grid=16)
    mod = suzanne.modifiers.new("Subdivision", 'SUBSURF')
    mod.levels = mod.render_levels = 2
    select_only(bpy.context, [suzanne, ground])
    bpy.ops.prt.bake(mode='SHADOWED', order=8, rays=128, suns='OFF')
    got = colors(suzanne.evaluated_get(bpy.context.evaluated_depsgraph_get()).data)
    copy = suzanne.copy()
    copy.data = suzanne.data.copy()
    M.scene.collection.objects.link(copy)
    copy.modifiers.remove(copy.modifiers["PRT Lighting"])
    select_only(bpy.context, [copy])
    bpy.ops.object.modifier_apply(modifier="Subdivision")
    suzanne.hide_render = True                     # the copy stands in its place
    suzanne.hide_set(True)
    ref = M.references.cycles_bake(M.scene, [copy], samples=64, with_color=True)[copy.name]
    assert ref.shape == got.shape
    err = M.error.rel_rmse(got, ref)
    print(f"\nSuzanne, unapplied Subdivision level 2: {err:.2%}")
    assert err < 0.08


def _git_has(commit):
    try:
        return subprocess.run(["git", "-C", ROOT, "cat-file", "-e", commit + "^{commit}"],
                              capture_output=True).returncode == 0
    except OSError:
        return False


def prt_attributes(objs):
    return {o.name: {a.name: colors(o.data, a.name, 4) for a in o.data.color_attributes
                     if a.name.startswith((".prt", "prt"))} for o in objs}


def test_smooth_meshes_bake_as_without_the_contact_rules(M, ext, monkeypatch):
    """Smooth Suzanne over a (flat, one-normal) ground, shadowed with suns: every PRT
    attribute bit for bit what the bake with contact rules 3-5 off stores (the rules
    move nothing there: Suzanne's chin dips 1 cm through the ground, a point behind
    a surface keeps its rays).  Needs no history, unlike the test below."""
    M.demo_scene.make_world(M.scene, M.demo_scene.bundled_hdri("sunset"), rotation=(0.0, 0.0, 0.6))
    objs = list(M.demo_scene.suzanne_over_plane(0, grid=8))
    rep = job_bake(ext, objs, mode='SHADOWED', order=5, rays=32)
    now = prt_attributes(objs)
    assert all(".prt_sun" in v for v in now.values())             # the sun path was taken
    assert all(o.get("elements_in_contact", 0) == 0 for o in rep["objects"])
    with monkeypatch.context() as m:
        without_contact_rules(m, ext)
        job_bake(ext, objs, mode='SHADOWED', order=5, rays=32)
        plain = prt_attributes(objs)
    for name, attrs in now.items():
        assert set(attrs) == set(plain[name])
        for attr, values in attrs.items():
            np.testing.assert_array_equal(values, plain[name][attr], err_msg=f"{name} {attr}")


def test_smooth_meshes_bake_bit_for_bit_as_before(M, tmp_path):
    """Smooth Suzanne over a (flat, one-normal) ground, shadowed with suns: every PRT
    attribute bit for bit what the code before issue 15 stores (its checkout baked
    the same file in another process).  Suzanne's chin dips 1 cm through the ground:
    a point behind a surface keeps its rays (contact rule 4 leaves it alone).  Skips
    in a clone without that commit (a shallow one: how CI clones is not ours to
    choose); test_smooth_meshes_bake_as_without_the_contact_rules above needs no history."""
    if not _git_has(BEFORE):
        pytest.skip(f"the pre-issue-15 commit {BEFORE} is not in this repository (a shallow clone)")
    M.demo_scene.make_world(M.scene, M.demo_scene.bundled_hdri("sunset"), rotation=(0.0, 0.0, 0.6))
    suzanne, ground = M.demo_scene.suzanne_over_plane(0, grid=8)
    scene_path = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=scene_path)
    old = tmp_path / "before"
    old.mkdir()
    archive = subprocess.run(["git", "-C", ROOT, "archive", BEFORE], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(old)], input=archive, check=True)
    out = str(tmp_path / "before.blend")
    env = dict(os.environ, PYTHONPATH="")
    subprocess.run([sys.executable, str(old / "cli.py"), "bake", scene_path, "--objects", "Suzanne,Ground",
                    "--order", "5", "--rays", "32", "--output", out], check=True, env=env,
                   capture_output=True, cwd=str(old))
    bpy.ops.wm.open_mainfile(filepath=scene_path)
    objs = [bpy.data.objects["Suzanne"], bpy.data.objects["Ground"]]
    select_only(bpy.context, objs)
    bpy.ops.prt.bake(mode='SHADOWED', order=5, rays=32)
    now = prt_attributes(objs)
    assert all(".prt_sun" in v for v in now.values())             # the sun path was taken
    bpy.ops.wm.open_mainfile(filepath=out)
    for name, attrs in now.items():
        mesh = bpy.data.objects[name].data
        before = {a.name for a in mesh.color_attributes if a.name.startswith((".prt", "prt"))}
        assert before == set(attrs), name
        assert all(a.domain == 'POINT' for a in mesh.color_attributes if a.name in before)
        for attr, values in attrs.items():
            np.testing.assert_array_equal(values, colors(mesh, attr, 4), err_msg=f"{name} {attr}")
