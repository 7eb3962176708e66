"""Bounce light off the whole visible scene (issue 16; core/bounce_sources.py,
blender/bounce_scene.py, bake/bounces.py).

* Pure numpy: vertex normals in closed form, the classification of hits
  (sides, point sources on coarse triangles, flat corners, self-hits), the
  depth order of the nodes, the gather restricted to its first rows.
* Against Cycles DIFFUSE DIRECT + INDIRECT + COLOR, one test per cause of
  issue 16, each under a uniform world (so the SH band limit plays no part and
  the bounce is all that differs from the shadowed bake): an object outside
  the bake, a back face, a coarse mesh.  Then the issue's scene under forest
  and a closed room with every object baked.
"""
import importlib
import json
import time

import numpy as np
import pytest

from core import bounce_sources as bs
from core import interreflection as ir


# --------------------------------------------------------------------------
# core

def test_vertex_normals_are_angle_weighted():
    # A cube corner: three faces meet at right angles, whatever their triangulation.
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1]], float)
    # faces x=0, y=0, z=0 around the origin, the z=0 face split in two triangles (outward: -x, -y, -z)
    tri = np.array([[0, 3, 2], [3, 6, 2], [0, 1, 3], [1, 5, 3], [0, 2, 1], [2, 4, 1]])
    n = bs.vertex_normals(p, tri)
    np.testing.assert_allclose(n[0], -np.ones(3) / np.sqrt(3), atol=1e-12)
    flat = bs.vertex_normals(np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [3, 3, 0]], float),
                             np.array([[0, 1, 2], [1, 3, 2]]))
    np.testing.assert_allclose(flat, np.tile([0, 0, 1.0], (4, 1)), atol=1e-12)


def _scene():
    """A small triangle (vertices 0-2, the receivers' own surface), a large one
    (3-5) facing +z, and a flat corner (6-8) whose vertex normals are tilted."""
    p = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0],
                  [-5, -5, 1], [5, -5, 1], [0, 5, 1],
                  [2, 2, 2], [2.2, 2, 2], [2, 2.2, 2]], float)
    tri = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    normals = np.tile([0, 0, 1.0], (9, 1))
    normals[6:] = np.array([1, 1, 1]) / np.sqrt(3)
    albedo = np.tile([0.5, 0.25, 0.125], (9, 1))
    smooth = np.array([True, False, False])
    return bs.Surfaces(p, tri, smooth, normals, albedo)


def test_classify_sides_points_and_corners():
    s = _scene()
    nodes = bs.Nodes(s, receivers=np.array([0, 1, 2]))      # the small triangle is baked
    up, down = np.array([0, 0, 1.0]), np.array([0, 0, -1.0])
    # Ray 0 from far below meets the small triangle's back: three back-side vertex
    # sources, normals flipped.  Ray 1 meets it from above: the receivers.  Ray 2
    # meets the big triangle's back after 0.5 (longest edge 14 > 2 x 0.5): a point
    # source at the hit, normal -z.  Ray 3 meets it after 100: its corners.
    senders = np.array([0, 0, 1, 2])
    own = np.full((4, 1), -1)
    tri = np.array([1, 1, 2, 2])                                  # BVH indices (row + 1)
    loc = np.array([[0.02, 0.02, 0], [0.02, 0.02, 0], [1, 1, 1], [1, 1, 1]], float)
    dirs = np.array([up, down, up, up])
    nodes.classify(senders, own, tri, loc, dirs, np.array([3.0, 3.0, 0.5, 100.0]), depth=1, points=True)
    rec, cor, bar, alb = nodes.gather_entries()
    np.testing.assert_array_equal(rec, senders)
    assert nodes.kinds == {bs.RECEIVER: 3, bs.VERTEX: 3 + 3, bs.POINT: 1}
    np.testing.assert_array_equal(cor[1], [0, 1, 2])             # front: the baked vertices
    np.testing.assert_allclose(alb, np.tile([0.5, 0.25, 0.125], (4, 1)))
    ids, kind, pos, nrm, lift, own_v = nodes.level(1).arrays()
    row = {int(i): k for k, i in enumerate(ids)}
    back = [row[int(i)] for i in cor[0]]                          # three new back-side nodes
    assert (kind[back] == bs.VERTEX).all() and len(set(cor[0])) == 3 and cor[0].min() >= 3
    np.testing.assert_allclose(nrm[back], np.tile(down, (3, 1)))  # the flipped normal
    np.testing.assert_allclose(pos[back], s.points[[0, 1, 2]])
    np.testing.assert_allclose(bar[0].sum(), 1.0)
    point = row[int(cor[2][0])]
    assert len(set(cor[2])) == 1 and kind[point] == bs.POINT
    np.testing.assert_allclose(bar[2], [1, 0, 0])
    np.testing.assert_allclose(nrm[point], down)                  # seen from below: -z
    np.testing.assert_allclose(lift[point], down)
    # at the centre of its cell (at most CELL x the ray length wide) on the plane z = 1
    assert pos[point][2] == pytest.approx(1.0) and np.abs(pos[point][:2] - 1).max() <= bs.CELL * 0.5
    assert own_v[point].tolist() == [3, 4, 5]                     # its triangle's corners
    far = [row[int(i)] for i in cor[3]]                           # a long ray: the corners
    assert (kind[far] == bs.VERTEX).all()
    np.testing.assert_allclose(pos[far], s.points[[3, 4, 5]])
    # Without points, the same coarse hit reads the corners.
    nodes.classify([2], [[-1]], [2], [[1, 1, 1]], [up], [0.5], depth=2)
    assert nodes.gather_entries()[1][-1].tolist() == cor[3].tolist()


def test_point_sources_are_shared_within_a_cell():
    """Hits on a coarse triangle share a source per cell, the cell's size set by
    the ray length: close to one another from afar, one source; from close by,
    several; the two sides never share."""
    s = _scene()
    nodes = bs.Nodes(s, receivers=np.array([0, 1, 2]))
    up = np.array([0, 0, 1.0])
    near = np.array([[0.0, 0.0, 1], [0.01, 0.0, 1], [0.3, 0.0, 1]])
    for dist in (1.0, 0.02):
        nodes.classify([0, 0, 0], np.full((3, 1), -1), [2, 2, 2], near, np.tile(up, (3, 1)),
                       np.full(3, dist), depth=1, points=True)
    far, close = nodes.gather_entries()[1][:3, 0], nodes.gather_entries()[1][3:, 0]
    assert far[0] == far[1] == far[2]                             # cells of 0.25-0.5 from 1 away
    assert close[0] != close[2] and not set(close) & set(far)
    nodes.classify([0], [[-1]], [2], near[:1], [-up], [1.0], depth=1, points=True)
    assert nodes.gather_entries()[1][-1, 0] not in set(far)       # the front side: another node
    assert nodes.kinds[bs.POINT] == len(set(far) | set(close)) + 1


def test_flat_corners_and_self_hits():
    s = _scene()
    nodes = bs.Nodes(s, receivers=np.zeros(0, dtype=np.int64))
    down = np.array([0, 0, -1.0])
    # The flat triangle 6-8 (face normal +z, vertex normals tilted): its corners get
    # the face normal, just inside the triangle; a smooth one would share them.
    nodes.classify([0], [[-1]], [3], [[2.05, 2.05, 2]], [down], [10.0], depth=1)
    ids, kind, pos, nrm, _, _ = nodes.level(1).arrays()
    np.testing.assert_allclose(nrm, np.tile([0, 0, 1.0], (3, 1)), atol=1e-12)
    centre = s.points[6:9].mean(axis=0)
    np.testing.assert_allclose(pos, s.points[6:9] + bs.INSET * (centre - s.points[6:9]), atol=1e-12)
    # A source's own triangle: its back is a self-hit (nothing), its front blocks.
    before = len(nodes.gather_entries()[0])
    nodes.classify([0, 0], [[7, -1, -1], [7, -1, -1]], [3, 3], [[2.05, 2.05, 2]] * 2,
                   [-down, down], [0.1, 0.1], depth=2)
    rec = nodes.gather_entries()[0]
    assert len(rec) == before + 1


def test_depth_order_and_rows():
    """Nodes of depth d + 1 come after those of depth d, so a bounce that only
    depth <= D reads is the first count_through(D) rows of the gather."""
    s = _scene()
    nodes = bs.Nodes(s, receivers=np.array([0, 1, 2]))
    nodes.classify([0], [[-1]], [2], [[1, 1, 1]], [[0, 0, 1.0]], [0.5], depth=1, points=True)
    first = nodes.count_through(1)
    nodes.classify([first - 1], [[3, 4, 5]], [3], [[2.05, 2.05, 2]], [[0, 0, -1.0]], [1.0], depth=2)
    assert (first, nodes.count_through(2), nodes.count) == (4, 7, 7)
    ids2 = nodes.level(2).arrays()[0]
    assert ids2.min() >= first
    rng = np.random.default_rng(0)
    V = 30
    rec = np.sort(rng.integers(0, V, 200))
    g = ir.build_gather(rec, rng.integers(0, V, (200, 3)), rng.dirichlet([1, 1, 1], 200),
                        rng.uniform(0, 1, (200, 3)), 8, V)
    t = rng.normal(size=(V, 9, 3))
    full = ir.gather(g, t)
    steps = ir.iter_gather(g, t, rows=12)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            part = done.value
            break
    np.testing.assert_allclose(part[:12], full[:12], rtol=1e-13, atol=1e-15)
    assert not part[12:].any()


# --------------------------------------------------------------------------
# Blender, against Cycles

@pytest.fixture
def bpy_mod(ext):
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy


def _mods(ext):
    from blender_helpers import module
    return module(ext, "references"), module(ext, "demo_scene")


def _bake(bpy, objs, read, **kw):
    from blender_helpers import relit_colors, select_only
    select_only(bpy.context, objs)
    t0 = time.perf_counter()
    bpy.ops.prt.bake(**kw)
    seconds = time.perf_counter() - t0
    return {o.name: relit_colors(o.data) for o in read}, seconds


def _cycles(bpy, refs, objs, bounces, samples=256, seed=0):
    from blender_helpers import select_only
    select_only(bpy.context, objs)
    c = bpy.context.scene.cycles
    c.max_bounces = c.diffuse_bounces = bounces
    c.glossy_bounces = c.transmission_bounces = c.volume_bounces = c.transparent_max_bounces = 0
    return refs.cycles_bake(bpy.context.scene, objs, samples=samples, with_color=True, indirect=True,
                            seed=seed)


def _rel(a, b):
    from core.error import rel_rmse
    return float(rel_rmse(a, b))


def _sphere_and_wall(bpy, faces_sphere, cuts=8):
    from blender_helpers import constant_world
    from bounce_scenes import sphere_wall_floor
    constant_world(bpy.context.scene)
    sphere, wall, floor = sphere_wall_floor(bpy, cuts=cuts, wall_faces_sphere=faces_sphere,
                                            segments=16, rings=8)
    bpy.data.objects.remove(floor)
    return sphere, wall


def _info(obj):
    return json.loads(obj.data["_prt_lighting"])["last_bake"]["interreflection"]


SETTINGS = dict(order=3, rays=128)


def test_an_object_outside_the_bake_bounces_as_if_baked(bpy_mod, ext):
    """Cause 1: only the sphere is baked; the red wall beside it (a grid that faces
    it) sends its light back as Cycles has it, and as when it is baked too."""
    bpy = bpy_mod
    refs, _ = _mods(ext)
    sphere, wall = _sphere_and_wall(bpy, faces_sphere=True)
    cycles = _cycles(bpy, refs, [sphere], 1)["Sphere"]
    shadowed, _ = _bake(bpy, [sphere], [sphere], mode='SHADOWED', **SETTINGS)
    alone, _ = _bake(bpy, [sphere], [sphere], mode='INTERREFLECTED', bounces=1, **SETTINGS)
    info = _info(sphere)
    assert "prt_relit" not in wall.data.color_attributes and "_prt_lighting" not in wall.data
    both, _ = _bake(bpy, [sphere, wall], [sphere], mode='INTERREFLECTED', bounces=1, **SETTINGS)
    e_sh, e_alone = _rel(shadowed["Sphere"], cycles), _rel(alone["Sphere"], cycles)
    print(f"\nunbaked wall: shadowed {e_sh:.4f}, interreflected (sphere alone) {e_alone:.4f}, "
          f"(with the wall) {_rel(both['Sphere'], cycles):.4f}; sources {info['sources']}")
    assert info["sources"]["vertex_sources"] > 0 and info["sources"]["rays_cast"] > 0
    assert e_alone < 0.25 * e_sh and e_alone < 0.025
    assert _rel(alone["Sphere"], both["Sphere"]) < 0.02
    facing = np.array([v.co.x for v in sphere.data.vertices]) < -0.2
    bleed = (alone["Sphere"] - shadowed["Sphere"])[facing].mean(axis=0)
    assert bleed[0] > 3 * bleed[2]                                 # red light from the wall


def test_a_back_face_bounces_as_cycles_shades_it(bpy_mod, ext):
    """Cause 2: the wall's normal faces away from the sphere, both are baked: its
    back sends back the light that side receives, the same as a wall turned to
    face the sphere (the same surface), and as Cycles has it."""
    bpy = bpy_mod
    refs, _ = _mods(ext)
    sphere, wall = _sphere_and_wall(bpy, faces_sphere=False)
    cycles = _cycles(bpy, refs, [sphere], 1)
    shadowed, _ = _bake(bpy, [sphere, wall], [sphere], mode='SHADOWED', **SETTINGS)
    inter, _ = _bake(bpy, [sphere, wall], [sphere], mode='INTERREFLECTED', bounces=1, **SETTINGS)
    info = _info(sphere)
    wall.rotation_euler[1] += np.pi                              # the same plane, facing the sphere
    bpy.context.view_layer.update()
    turned, _ = _bake(bpy, [sphere, wall], [sphere], mode='INTERREFLECTED', bounces=1, **SETTINGS)
    e_sh, e_in = _rel(shadowed["Sphere"], cycles["Sphere"]), _rel(inter["Sphere"], cycles["Sphere"])
    print(f"\nback face: shadowed {e_sh:.4f}, interreflected {e_in:.4f}, against the turned wall "
          f"{_rel(inter['Sphere'], turned['Sphere']):.4f}; sources {info['sources']}")
    assert e_in < 0.25 * e_sh and e_in < 0.025
    assert _rel(inter["Sphere"], turned["Sphere"]) < 0.02


def test_a_coarse_floor_bounces_the_light_of_its_hit_points(bpy_mod, ext, monkeypatch):
    """Cause 3: a sphere on a floor (both baked, uniform world): with the floor a
    single quad the sphere gets the same bounce as with a 12 x 12 grid, and as
    Cycles has it; interpolated from the quad's four corners it would not."""
    from blender_helpers import constant_world
    from bounce_scenes import sphere_wall_floor
    bpy = bpy_mod
    refs, _ = _mods(ext)
    results = {}
    for cuts in (0, 11):
        bpy.ops.wm.read_homefile(use_empty=True)
        constant_world(bpy.context.scene)
        # 5 cm above the floor: a vertex touching it is a contact case of its own
        # (issue 15), whose rays start under the floor.
        sphere, wall, floor = sphere_wall_floor(bpy, cuts=cuts, segments=16, rings=8, lift=0.05)
        bpy.data.objects.remove(wall)
        if cuts == 0:
            cycles = _cycles(bpy, refs, [sphere], 2)["Sphere"]
            shadowed, _ = _bake(bpy, [sphere, floor], [sphere], mode='SHADOWED', **SETTINGS)
        results[cuts], _ = _bake(bpy, [sphere, floor], [sphere], mode='INTERREFLECTED', bounces=2,
                                 **SETTINGS)
        if cuts == 0:
            info = _info(sphere)
            # No point sources: the quad's four corners are all the bounce can read.
            nodes = importlib.import_module(f"{ext.__name__}.core.bounce_sources")
            monkeypatch.setattr(nodes, "POINT_RATIO", np.inf)
            corners, _ = _bake(bpy, [sphere, floor], [sphere], mode='INTERREFLECTED', bounces=2,
                               **SETTINGS)
            monkeypatch.undo()
    e_sh, e0, e11, e_c = (_rel(x["Sphere"], cycles) for x in (shadowed, results[0], results[11], corners))
    print(f"\ncoarse floor: shadowed {e_sh:.4f}, single quad {e0:.4f}, 12 x 12 grid {e11:.4f}, "
          f"single quad read at its corners {e_c:.4f}; sources {info['sources']}")
    assert info["sources"]["point_sources"] > 0 and e_c > 3 * e0
    assert e0 < 0.25 * e_sh and e0 < 0.025 and e11 < 0.025
    assert _rel(results[0]["Sphere"], results[11]["Sphere"]) < 0.02


@pytest.mark.slow
def test_issue_scene_sphere_alone_against_cycles(bpy_mod, ext):
    """The issue's case: a white sphere beside a red wall (a single quad facing away)
    on a grey floor (a single quad), forest HDRI, only the sphere baked, 2 bounces:
    at most 0.6 x the shadowed bake's error against Cycles (it was 0.99 x)."""
    from bounce_scenes import sphere_wall_floor
    bpy = bpy_mod
    refs, demo = _mods(ext)
    sphere, _, _ = sphere_wall_floor(bpy)
    demo.make_world(bpy.context.scene, demo.bundled_hdri("forest"))
    cycles = _cycles(bpy, refs, [sphere], 2, samples=128)["Sphere"]          # noise about 1.4%
    shadowed, t_sh = _bake(bpy, [sphere], [sphere], mode='SHADOWED', order=5, rays=128)
    inter, t_in = _bake(bpy, [sphere], [sphere], mode='INTERREFLECTED', order=5, rays=128, bounces=2)
    e_sh, e_in = _rel(shadowed["Sphere"], cycles), _rel(inter["Sphere"], cycles)
    print(f"\nissue scene: shadowed {e_sh:.4f} ({t_sh:.2f} s), interreflected {e_in:.4f} ({t_in:.2f} s), "
          f"ratio {e_in / e_sh:.3f}; {_info(sphere)}")
    assert e_in <= 0.6 * e_sh
    assert e_in < 0.06


@pytest.mark.slow
def test_closed_room_all_baked_against_cycles(bpy_mod, ext):
    """A closed room (one mesh, red and green walls, an opening in the ceiling)
    with two boxes, everything baked, 4 bounces, uniform world: within 10% of
    Cycles.  The reference is the mean of two Cycles bakes with other seeds,
    whose difference measures its own noise (a few % in this room, more on the
    boxes' dark faces); the error is taken net of that noise.  The room's
    vertices on its concave edges are reported apart: their own rays leave
    through the other wall (the receivers' self-hit rule in geometry.py, a
    contact case of issue 15)."""
    from blender_helpers import constant_world
    from bounce_scenes import cornell_room
    bpy = bpy_mod
    refs, _ = _mods(ext)
    objs = cornell_room(bpy, cuts=4, opening=0.5)
    constant_world(bpy.context.scene)
    runs = [_cycles(bpy, refs, objs, 4, samples=512, seed=k) for k in (0, 1)]
    cycles = {o.name: 0.5 * (runs[0][o.name] + runs[1][o.name]) for o in objs}
    shadowed, _ = _bake(bpy, objs, objs, mode='SHADOWED', order=3, rays=128)
    inter, seconds = _bake(bpy, objs, objs, mode='INTERREFLECTED', order=3, rays=128, bounces=4)
    room = objs[0]
    n = np.array([v.normal for v in room.data.vertices])
    edge = np.abs(n).max(axis=1) < 0.999
    pick = {o.name: (~edge if o is room else slice(None)) for o in objs}

    def picked(d, names):
        return np.concatenate([d[name][pick[name]] for name in names])

    def net(result, names):
        """(error, the reference's noise, the error net of it) over objects ``names``."""
        e = _rel(picked(result, names), picked(cycles, names))
        noise = 0.5 * _rel(picked(runs[0], names), picked(runs[1], names))   # of the mean of two
        return e, noise, float(np.sqrt(max(e * e - noise * noise, 0.0)))

    names = [o.name for o in objs]
    errors = {name: (round(_rel(shadowed[name][pick[name]], cycles[name][pick[name]]), 4),
                     *(round(x, 4) for x in net(inter, [name]))) for name in names}
    every = net(inter, names)
    level = picked(inter, names).mean(axis=0) / picked(cycles, names).mean(axis=0)
    print(f"\nroom ({sum(len(o.data.vertices) for o in objs)} vertices, {int(edge.sum())} on the room's "
          f"edges): bake {seconds:.2f} s; (shadowed, interreflected, Cycles' noise, net) {errors}; all "
          f"{every}, level {level}; the edges {_rel(inter['Room'][edge], cycles['Room'][edge]):.3f}; "
          f"{_info(room)}")
    assert every[2] < 0.10 and every[0] < 0.10
    np.testing.assert_allclose(level, 1.0, atol=0.05)
    for name, (e_sh, e_in, _, e_net) in errors.items():
        assert e_net < 0.10 and e_in < 0.3 * e_sh, name
