"""Scene geometry adapter: BVH from the depsgraph, bake targets, occlusion callback.

Runs the bpy module headless. The numbers checked are physical: the view factor
of a square occluder, zero self-shadow on convex objects at extreme scales and
placements, and shadows cast by instances, modifiers and other objects.
"""
import math

import numpy as np
import pytest

from blender_helpers import bm_mesh, link_object, module

bpy = pytest.importorskip("bpy")
import bmesh  # noqa: E402


@pytest.fixture(scope="module")
def G(ext):
    return module(ext, "geometry")


# --- helpers ---------------------------------------------------------------------------

link = link_object


def grid_mesh(name, half, n, z=0.0):
    """An n x n vertex grid over [-half, half]^2 at height z, normals +Z."""
    xs = np.linspace(-half, half, n)
    verts = [(x, y, z) for y in xs for x in xs]
    faces = [(j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i)
             for j in range(n - 1) for i in range(n - 1)]
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts, [], faces)
    me.update()
    return me


def uv_sphere(name, radius=1.0):
    return bm_mesh(name, lambda bm: bmesh.ops.create_uvsphere(
        bm, u_segments=32, v_segments=16, radius=radius))


def bevelled_cube(name):
    def build(bm):
        bmesh.ops.create_cube(bm, size=2.0)
        bmesh.ops.bevel(bm, geom=bm.verts[:] + bm.edges[:], offset=0.2, segments=3,
                        affect='EDGES', profile=0.5)
    return bm_mesh(name, build)


def cube(name, size=2.0):
    return bm_mesh(name, lambda bm: bmesh.ops.create_cube(bm, size=size))


def geometry_nodes_cubes(ob, spacing):
    """Give ob a Geometry Nodes modifier that replaces it with two cube *instances*
    (not realised), on a two-point Mesh Line along +Y."""
    ng = bpy.data.node_groups.new("TwoCubes", 'GeometryNodeTree')
    ng.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    ng.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    nodes, links = ng.nodes, ng.links
    out = nodes.new('NodeGroupOutput')
    line = nodes.new('GeometryNodeMeshLine')
    line.inputs['Count'].default_value = 2
    line.inputs['Offset'].default_value = (0, spacing, 0)
    box = nodes.new('GeometryNodeMeshCube')
    iop = nodes.new('GeometryNodeInstanceOnPoints')
    links.new(line.outputs['Mesh'], iop.inputs['Points'])
    links.new(box.outputs['Mesh'], iop.inputs['Instance'])
    links.new(iop.outputs['Instances'], out.inputs[0])
    ob.modifiers.new("TwoCubes", 'NODES').node_group = ng


def scene_geometry(G):
    return G.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get())


def nearest_vertex(target, xy):
    d = np.linalg.norm(target.positions[:, :2] - np.asarray(xy, float), axis=1)
    return int(np.argmin(d))


def up_rays(target, ids):
    """Occlusion of the straight-up ray (+Z) from each vertex in ids."""
    ids = np.asarray(ids)
    dirs = np.zeros((len(ids), 1, 3))
    dirs[..., 2] = 1.0
    return target.occlusion(ids)(dirs)[:, 0]


def local_frames(normals):
    a = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    t = np.cross(normals, a)
    t /= np.linalg.norm(t, axis=1)[:, None]
    return t, np.cross(normals, t)


def hemisphere(normals, local):
    """Local directions (R, 3) (z along the normal) turned onto each normal: (V, R, 3)."""
    t, b = local_frames(normals)
    return (local[None, :, :1] * t[:, None] + local[None, :, 1:2] * b[:, None]
            + local[None, :, 2:] * normals[:, None])


def fibonacci_cosine(n):
    """Cosine-weighted spherical Fibonacci directions about +Z (low discrepancy)."""
    i = np.arange(n) + 0.5
    r = np.sqrt(i / n)
    phi = 2 * np.pi * ((i * (np.sqrt(5) - 1) / 2) % 1.0)
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - r * r)], axis=1)


def fibonacci_hemisphere(n, zmin):
    """Directions spread over the hemisphere z in (zmin, 1], grazing ones included."""
    i = np.arange(n) + 0.5
    z = zmin + (1 - zmin) * i / n
    phi = i * np.pi * (3 - np.sqrt(5))
    s = np.sqrt(1 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def view_factor_corner(a, b, c):
    """View factor from a differential area to a parallel a x b rectangle at height c,
    with one corner of the rectangle straight above the element."""
    A, B = a / c, b / c
    sa, sb = math.sqrt(1 + A * A), math.sqrt(1 + B * B)
    return (A / sa * math.atan(B / sa) + B / sb * math.atan(A / sb)) / (2 * math.pi)


def view_factor_rectangle(x0, y0, x1, x2, y1, y2, c):
    """Element at (x0, y0) below the rectangle [x1, x2] x [y1, y2] at height c,
    with the element's projection inside it: the sum of four corner rectangles."""
    return sum(view_factor_corner(a, b, c)
               for a in (x0 - x1, x2 - x0) for b in (y0 - y1, y2 - y0))


# --- occlusion: a square above a plane ---------------------------------------------------

PLACEMENTS = [  # (scale, offset from the origin)
    (1.0, 0.0),
    (1e-3, 0.0),
    (1e3, 1e4),
    (1.0, 1e4),
    (1.0, 1e5),
]


def square_over_plane(scale, offset):
    """Receiver grid (half-size 3, 25 x 25 vertices) and a square occluder of side 2
    at height 1 over [-1, 1]^2, uniformly scaled and moved by (0.6, -0.3, 1) offset:
    the normals point along the far coordinate, the worst case for float32."""
    shift = np.array([0.6, -0.3, 1.0]) * offset
    recv = link("Receiver", grid_mesh("Receiver", 3.0, 25), tuple(shift), (scale,) * 3)
    link("Occluder", grid_mesh("Occluder", 1.0, 2, z=1.0), tuple(shift), (scale,) * 3)
    return recv, shift


@pytest.mark.parametrize("scale,offset", PLACEMENTS)
def test_square_occluder_view_factor(G, clean_scene, scale, offset):
    recv, shift = square_over_plane(scale, offset)
    geo = scene_geometry(G)
    tgt = geo.target(recv)
    local = (tgt.positions - shift) / scale

    # Straight up: blocked exactly for the vertices under the square.
    up = up_rays(tgt, np.arange(tgt.vertex_count))
    inside = (np.abs(local[:, 0]) < 0.999) & (np.abs(local[:, 1]) < 0.999)
    outside = (np.abs(local[:, 0]) > 1.001) | (np.abs(local[:, 1]) > 1.001)
    assert up[inside].all()
    assert not up[outside].any()

    # Cosine-weighted fraction of blocked directions = the view factor (closed form).
    dirs = fibonacci_cosine(4096)
    for xy in [(0.0, 0.0), (0.5, 0.25), (-2.0, 0.0)]:
        v = nearest_vertex(tgt, np.asarray(shift[:2]) + scale * np.asarray(xy))
        assert np.allclose(local[v, :2], xy)
        frac = tgt.occlusion([v])(dirs[None])[0].mean()
        if xy == (-2.0, 0.0):   # outside the footprint: the square minus the strip beyond it
            exact = (view_factor_rectangle(-2, 0, -2, 1, -1, 1, 1)
                     - view_factor_rectangle(-2, 0, -2, -1, -1, 1, 1))
        else:
            exact = view_factor_rectangle(xy[0], xy[1], -1, 1, -1, 1, 1)
        print(f'scale {scale:g} offset {offset:g} at {xy}: blocked {frac:.4f}, exact {exact:.4f}, '
              f'error {frac / exact - 1:+.2%}')
        assert frac == pytest.approx(exact, rel=0.02), (xy, frac, exact)
    # Every ray is cast or culled (it meets no object's box), and the plane's rays
    # that leave sideways past the square are culled -- except far from the origin,
    # where the boxes' float32 padding exceeds the lift of the plane's ray origins,
    # so the plane's own box counts as above them and nothing is culled.
    assert tgt.cast_count + tgt.culled_count >= tgt.vertex_count + 3 * 4096
    assert (tgt.culled_count > 0) == (offset / scale < 1e3)


def test_same_mesh_occludes_itself_beyond_adjacent_faces(G, clean_scene):
    """Only the vertex's own faces are skipped, not its whole object."""
    me = grid_mesh("Both", 3.0, 7)
    bm = bmesh.new()
    bm.from_mesh(me)
    quad = [bm.verts.new(p) for p in ((-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1))]
    bm.faces.new(quad)
    bm.to_mesh(me)
    bm.free()
    ob = link("Both", me)
    tgt = scene_geometry(G).target(ob)
    ids = [nearest_vertex(tgt, (0, 0)), nearest_vertex(tgt, (2, 2))]
    assert up_rays(tgt, ids).tolist() == [True, False]


def test_recast_past_adjacent_faces(G, clean_scene):
    """A ray that first crosses a face around its own vertex is cast on from behind it:
    it is blocked only if something lies beyond."""
    # A V-groove: walls z = x and z = -x around the crease vertex at the origin.
    verts = [(0, 0, 0), (0, -1, 0), (1, 0, 1), (0, 1, 0), (-1, 0, 1)]
    faces = [(0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 1)]
    me = bpy.data.meshes.new("Groove")
    me.from_pydata(verts, [], faces)
    me.shade_smooth()           # vertex normals (the POINT layout): the crease's own faces are all 4
    me.update()
    groove = link("Groove", me)
    d = np.array([[[1.0, 0.0, 0.2]]])   # above the vertex normal's plane, under the wall's

    tgt = scene_geometry(G).target(groove)
    assert tgt.normals[0] == pytest.approx([0, 0, 1])
    assert not tgt.occlusion([0])(d)[0, 0]
    assert tgt.cast_count > 1                      # the re-cast is counted

    link("Wall", grid_mesh("Wall", 2.0, 2, z=0.0), location=(3, 0, 0)).rotation_euler = (0, math.pi / 2, 0)
    tgt = scene_geometry(G).target(groove)
    assert tgt.occlusion([0])(d)[0, 0]


def test_occlusion_checks_shape_and_skips_nan_rows(G, clean_scene):
    ob = link("Receiver", grid_mesh("Receiver", 1.0, 3))
    link("Lid", grid_mesh("Lid", 2.0, 2, z=1.0))
    tgt = scene_geometry(G).target(ob)
    with pytest.raises(ValueError):
        tgt.occlusion([0, 1])(np.zeros((3, 4, 3)))
    # core.transfer sends rows of NaN for vertices it skips: nothing is cast for them.
    dirs = np.zeros((3, 4, 3))
    dirs[..., 2] = 1.0
    dirs[1] = np.nan
    dirs[2, 3] = np.nan
    blocked = tgt.occlusion([0, 4, 8])(dirs)
    assert blocked.tolist() == [[True] * 4, [False] * 4, [True, True, True, False]]
    assert tgt.cast_count == 7


# --- self-shadow acne ----------------------------------------------------------------------

@pytest.mark.parametrize("shape", ["sphere", "bevelled cube"])
@pytest.mark.parametrize("scale,offset", [(1.0, 0.0), (1e-3, 0.0), (1e3, 1e4), (1.0, 1e5)])
def test_no_self_shadow_on_convex_objects(G, clean_scene, shape, scale, offset):
    me = uv_sphere("S") if shape == "sphere" else bevelled_cube("S")
    ob = link("Convex", me, tuple(np.array([1.0, 0.7, -0.3]) * offset), (scale,) * 3)
    tgt = scene_geometry(G).target(ob)
    assert np.allclose(np.linalg.norm(tgt.normals, axis=1), 1.0)
    # 128 directions per vertex over its upper hemisphere, down to 0.06 degrees.
    dirs = hemisphere(tgt.normals, fibonacci_hemisphere(128, 1e-3))
    blocked = tgt.occlusion(np.arange(tgt.vertex_count))(dirs)
    assert blocked.shape == (tgt.vertex_count, 128)
    assert blocked.sum() == 0
    # and rays into the object (within 37 degrees of -normal) are blocked by its far side
    into = -hemisphere(tgt.normals, fibonacci_hemisphere(16, 0.8))
    assert tgt.occlusion(np.arange(tgt.vertex_count))(into).all()


# --- what casts shadows ------------------------------------------------------------------------

def test_instances_modifiers_nodes_curves_and_other_objects_cast_shadows(G, clean_scene):
    recv = link("Receiver", grid_mesh("Receiver", 10.0, 41))   # vertices every 0.5
    # A cube with a Subdivision Surface: the limit surface pulls its corners in.
    sub = link("Subdivided", cube("Cube"), (-6, -6, 3))
    sub.modifiers.new("Subdivision", 'SUBSURF').levels = 3
    # A linked duplicate (shares the mesh) and an Array modifier on it.
    dup = link("LinkedDup", sub.data, (6, -6, 3))
    arr = dup.modifiers.new("Array", 'ARRAY')
    arr.relative_offset_displace = (0, 2, 0)          # a second copy at y = -2
    # A collection instance of an object that is not in the scene itself.
    coll = bpy.data.collections.new("Props")
    link("Prop", cube("Prop"), collection=coll)
    empty = bpy.data.objects.new("PropInstance", None)
    empty.instance_type = 'COLLECTION'
    empty.instance_collection = coll
    empty.location = (-6, 6, 3)
    bpy.context.scene.collection.objects.link(empty)
    # A plain second object, a bevelled curve, and a hidden object (no shadow).
    link("Other", cube("Other"), (6, 6, 3))
    cu = bpy.data.curves.new("Rod", 'CURVE')
    cu.dimensions = '3D'
    cu.bevel_depth = 0.4
    sp = cu.splines.new('POLY')
    sp.points.add(1)
    sp.points[0].co = (-2, 0, 0, 1)
    sp.points[1].co = (2, 0, 0, 1)
    link("Rod", cu, (0, 0, 3))
    link("Hidden", cube("Hidden"), (0, 6, 3)).hide_viewport = True
    # Geometry Nodes instances: unit cubes at (-9, -2, 3) and (-9, 2, 3).
    geometry_nodes_cubes(link("Nodes", cube("Nodes"), (-9, -2, 3)), 4.0)

    geo = scene_geometry(G)
    tgt = geo.target(recv)
    probe = {
        "subsurf centre": ((-6, -6), True),
        "subsurf corner": ((-5, -5), False),    # under the cube's corner, outside its limit surface
        "dup": ((6, -6), True),
        "array copy": ((6, -2), True),
        "between copies": ((6, -4), False),
        "collection instance": ((-6, 6), True),
        "other object": ((6, 6), True),
        "curve": ((1.5, 0), True),
        "curve end": ((3, 0), False),
        "hidden": ((0, 6), False),
        "open": ((0, -6), False),
        "nodes instance 1": ((-9, -2), True),
        "nodes instance 2": ((-9, 2), True),
        "between nodes instances": ((-9, 0), False),
        "nodes' own cube, replaced": ((-9, -3), False),
    }
    ids = [nearest_vertex(tgt, xy) for xy, _ in probe.values()]
    got = dict(zip(probe, up_rays(tgt, ids).tolist()))
    assert got == {k: v for k, (_, v) in probe.items()}

    assert geo.polygon_range(empty) is None        # instances belong to no original object
    assert geo.polygon_range(coll.objects["Prop"]) is None
    start, stop = geo.polygon_range(recv)
    assert stop - start == 2 * 40 * 40             # quads as two triangles each
    assert geo.num_polygons > stop - start
    assert geo.diagonal > 20 and geo.seconds > 0


def test_deforming_modifier_is_baked_as_evaluated(G, clean_scene):
    ob = link("Dented", grid_mesh("Dented", 1.0, 5))
    mod = ob.modifiers.new("Displace", 'DISPLACE')   # no texture: moves along the normals
    mod.strength, mod.mid_level = 0.5, 0.0
    tgt = scene_geometry(G).target(ob)
    assert tgt.vertex_count == 25
    assert np.allclose(tgt.positions[:, 2], 0.5)


# --- errors ----------------------------------------------------------------------------------------

def test_topology_changing_modifier_bakes_the_evaluated_mesh(G, clean_scene):
    """A topology-changing modifier is no longer refused: the target is the
    evaluated mesh, stored per evaluated item (blender/evaluated.py)."""
    ob = link("Blocky", cube("Blocky"))
    ob.modifiers.new("Smoothing", 'SUBSURF')
    ob.modifiers.new("Bend", 'SIMPLE_DEFORM')
    tgt = scene_geometry(G).target(ob)
    assert tgt.placement.evaluated is not None and tgt.vertex_count == 26
    assert tgt.placement.items == 26 and len(tgt.placement.evaluated["base_map"]) == 8
    ob.modifiers["Smoothing"].show_viewport = False
    tgt = scene_geometry(G).target(ob)
    assert tgt.vertex_count == 8 and tgt.placement.evaluated is None


def test_faceless_hidden_and_non_mesh_targets_raise(G, clean_scene):
    me = bpy.data.meshes.new("Edges")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0)], [(0, 1), (1, 2)], [])
    wire = link("Wire", me)
    hidden = link("Hidden", cube("Hidden"))
    hidden.hide_viewport = True
    cu = bpy.data.curves.new("C", 'CURVE')
    curve = link("Curve", cu)
    geo = scene_geometry(G)
    with pytest.raises(G.GeometryError, match="'Wire' has no faces"):
        geo.target(wire)
    with pytest.raises(G.GeometryError, match="'Hidden' is not in the evaluated scene"):
        geo.target(hidden)
    with pytest.raises(G.GeometryError, match="only mesh objects"):
        geo.target(curve)
    assert geo.num_polygons == 0 and geo.diagonal == 0.0


# --- positions and normals -------------------------------------------------------------------------

def test_world_positions_match_matrix_world(G, clean_scene):
    parent = bpy.data.objects.new("Parent", None)
    bpy.context.scene.collection.objects.link(parent)
    parent.location = (1, -2, 3)
    parent.rotation_euler = (0.3, 0.2, 1.1)
    ob = link("Child", uv_sphere("Child"), (0.5, 0.25, -4), (2.0, 0.5, 1.5))
    ob.rotation_euler = (1.0, -0.4, 0.7)
    ob.parent = parent
    bpy.context.view_layer.update()
    tgt = scene_geometry(G).target(ob)
    co = np.array([v.co for v in ob.data.vertices], dtype=np.float64)
    m = np.array(ob.matrix_world)
    assert tgt.object_name == "Child"
    assert np.allclose(tgt.positions, co @ m[:3, :3].T + m[:3, 3], rtol=0, atol=1e-9)
    assert np.allclose([ob.matrix_world @ v.co for v in ob.data.vertices][:10], tgt.positions[:10], atol=1e-5)


def test_mirrored_object_keeps_outward_normals(G, clean_scene):
    twin = link("Twin", uv_sphere("Twin"), (4, 0, 0), (2.0, 1.0, 0.5))
    mirror = link("Mirror", twin.data, (-4, 0, 0), (-2.0, 1.0, 0.5))
    geo = scene_geometry(G)
    nt, nm = geo.target(twin).normals, geo.target(mirror).normals
    flip = np.array([-1.0, 1.0, 1.0])
    assert np.allclose(nm, nt * flip, atol=1e-6)   # the mirror image of the twin's normals
    for ob, n in ((twin, nt), (mirror, nm)):
        q = geo.target(ob).positions - np.array(ob.location)
        assert (np.einsum("ij,ij->i", n, q) > 0).all()          # outward
        exact = q / np.array([4.0, 1.0, 0.25])                 # ellipsoid gradient
        exact /= np.linalg.norm(exact, axis=1)[:, None]
        assert np.einsum("ij,ij->i", n, exact).min() > 0.99
    # and, alone in the scene, the mirrored one casts no shadow on itself
    twin.hide_viewport = True
    tgt = scene_geometry(G).target(mirror)
    dirs = hemisphere(tgt.normals, fibonacci_hemisphere(32, 1e-2))
    assert tgt.occlusion(np.arange(tgt.vertex_count))(dirs).sum() == 0


def test_loose_vertices_get_zero_normals(G, clean_scene):
    me = grid_mesh("Loose", 1.0, 2)
    bm = bmesh.new()
    bm.from_mesh(me)
    bm.verts.new((5, 5, 5))
    bm.to_mesh(me)
    bm.free()
    ob = link("Loose", me)
    tgt = scene_geometry(G).target(ob)
    assert tgt.vertex_count == 5
    assert np.allclose(tgt.normals[:4], [0, 0, 1]) and np.all(tgt.normals[4] == 0)
    assert tgt.scene.diagonal == pytest.approx(math.sqrt(8))   # the loose vertex is no surface
    assert len(tgt.adjacent_triangles(4)) == 0 and len(tgt.adjacent_triangles(0)) >= 1


def test_vertex_normals_helper_matches_mesh(G, clean_scene):
    me = uv_sphere("N")
    n = G.mesh_vertex_normals(me)
    co = np.array([v.co for v in me.vertices])
    assert n.shape == (len(me.vertices), 3)
    assert np.einsum("ij,ij->i", n, co / np.linalg.norm(co, axis=1)[:, None]).min() > 0.99


def test_ray_offset_rule(G, clean_scene):
    link("Receiver", grid_mesh("Receiver", 1.0, 2))
    geo = scene_geometry(G)
    d = geo.diagonal
    assert d == pytest.approx(math.sqrt(8))
    p = [[0, 0, 0], [1e4, 0, 0], [0, -1e5, 0], [1e4, 0, 0]]
    n = [[0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    off = geo.ray_offset(p, n)
    assert off[0] == pytest.approx(G.OFFSET_RELATIVE * d)
    assert off[1] == pytest.approx(G.OFFSET_ULPS * 2.0 ** -10)   # float32 spacing at 1e4
    assert off[2] == pytest.approx(G.OFFSET_ULPS * 2.0 ** -7)    # and at 1e5
    assert off[3] == pytest.approx(G.OFFSET_RELATIVE * d)       # only the normal's axis counts
    # without normals: the worst direction
    assert geo.ray_offset(p)[1] == pytest.approx(math.sqrt(3) * G.OFFSET_ULPS * 2.0 ** -10)


def test_bare_raycast_rate(G, clean_scene):
    link("Receiver", grid_mesh("Receiver", 1.0, 2))
    geo = scene_geometry(G)
    o = np.zeros((2000, 3))
    o[:, 2] = 1.0
    d = np.tile([0.0, 0.0, -1.0], (2000, 1))
    assert G.bare_raycast_rate(geo.bvh, o, d) > 1e4


def test_target_in_edit_mode_raises(G, clean_scene):
    ob = link("Editing", grid_mesh("Editing", 1.0, 3))
    bpy.context.view_layer.objects.active = ob
    bpy.ops.object.mode_set(mode='EDIT')
    try:
        with pytest.raises(G.GeometryError, match="'Editing' is in Edit Mode"):
            scene_geometry(G).target(ob)
    finally:
        bpy.ops.object.mode_set(mode='OBJECT')
    assert scene_geometry(G).target(ob).vertex_count == 9


def test_callback_matches_a_plain_reference_loop(G, ext, clean_scene):
    """The fast callback (sentinel, vectorised self-hit test, re-cast from the plane hit)
    gives exactly what a plain loop gives: cast, and step past own-face hits."""
    suzanne = link("Suzanne", bm_mesh("Suzanne", lambda bm: bmesh.ops.create_monkey(bm)))
    link("Ground", grid_mesh("Ground", 3.0, 2, z=-0.8))
    geo = scene_geometry(G)
    tgt = geo.target(suzanne)
    rng = np.random.default_rng(3)
    ids = np.arange(0, tgt.vertex_count, 2)
    local = fibonacci_cosine(24)
    dirs = hemisphere(tgt.normals[ids], local)
    dirs += rng.normal(scale=0.05, size=dirs.shape)          # de-correlate the vertices
    got = np.concatenate([tgt.occlusion(ids[s:s + 40])(dirs[s:s + 40]) for s in range(0, len(ids), 40)])

    ref = np.zeros(got.shape, dtype=bool)
    for row, v in enumerate(ids):
        adj = set(tgt.adjacent_triangles(v).tolist())
        o = tgt.ray_origins([v])[0]
        for j, d in enumerate(dirs[row]):
            d = d / np.linalg.norm(d)
            t, blocked = 0.0, True
            for _ in range(module(ext, "casting").MAX_RECASTS):
                _, _, idx, dist = geo.bvh.ray_cast((o + d * t).tolist(), d.tolist())
                if idx is None:
                    blocked = False
                    break
                if idx not in adj:
                    break
                t += dist + tgt.offsets[v]
            ref[row, j] = blocked
    assert 0.2 < ref.mean() < 0.8
    assert tgt.cast_count > got.size                          # some rays were re-cast
    assert (got != ref).sum() == 0
