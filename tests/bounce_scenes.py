"""Scenes of the bounce tests and benchmark (issue 16): built with bpy, small.

``sphere_wall_floor``: a white sphere beside a red wall on a grey floor, the
wall and the floor single quads (as artists model them), the wall's normal
facing away from the sphere.  ``cornell_room``: a closed box room (each wall a
grid, normals inward) with a red and a green wall and two boxes, lit through
an opening in the ceiling.
"""
import numpy as np


def _plane(bpy, name, size, location, rotation=(0.0, 0.0, 0.0), cuts=0, color=None):
    from blender_helpers import diffuse_material
    if cuts:
        bpy.ops.mesh.primitive_grid_add(x_subdivisions=cuts + 1, y_subdivisions=cuts + 1, size=1.0,
                                        location=location, rotation=rotation)
    else:
        bpy.ops.mesh.primitive_plane_add(size=1.0, location=location, rotation=rotation)
    obj = bpy.context.object
    obj.name = name
    obj.scale = (size[0], size[1], 1.0)
    bpy.ops.object.transform_apply(location=False, rotation=False, scale=True)
    if color is not None:
        diffuse_material(obj, color)
    return obj


def world_normal(obj):
    """The world normal of the first polygon of ``obj``."""
    n = np.array(obj.matrix_world.to_3x3().inverted().transposed() @ obj.data.polygons[0].normal)
    return n / np.linalg.norm(n)


def sphere_wall_floor(bpy, cuts=0, wall_faces_sphere=False, segments=24, rings=12, lift=0.0):
    """(sphere, wall, floor): sphere r = 0.5 resting on the floor at the origin
    (``lift`` above it), wall 2 m high at x = -0.8 (normal -X, away from the
    sphere, unless ``wall_faces_sphere``), floor 4 x 4 m; ``cuts`` subdivides
    wall and floor."""
    from blender_helpers import diffuse_material, uv_sphere
    sphere = uv_sphere(segments=segments, rings=rings, radius=0.5, location=(0.0, 0.0, 0.5 + lift))
    diffuse_material(sphere, (0.8, 0.8, 0.8))
    # A plane's normal is +Z; turned by -90 deg about Y it is -X, by +90 deg +X.
    turn = np.pi / 2 if wall_faces_sphere else -np.pi / 2
    wall = _plane(bpy, "Wall", (2.0, 4.0), (-0.8, 0.0, 1.0), (0.0, turn, 0.0), cuts,
                  (0.8, 0.1, 0.08))
    floor = _plane(bpy, "Floor", (4.0, 4.0), (0.0, 0.0, 0.0), cuts=cuts, color=(0.5, 0.5, 0.5))
    bpy.context.view_layer.update()
    assert (world_normal(wall)[0] > 0.99) == wall_faces_sphere
    return sphere, wall, floor


def cornell_room(bpy, cuts=5, opening=0.35, lift=0.02):
    """A closed room 2 x 2 x 2 m, one mesh (a subdivided cube with ``cuts`` cuts
    per edge, normals inward, flat shaded): the wall at x = -1 red, at x = +1
    green, the rest light grey, a square opening of half-size ``opening`` in the
    ceiling that lets the world in; two boxes, each face with its own vertices,
    ``lift`` above the floor.  One mesh, so that the room's corners share their
    vertices (a vertex on another object's plane is a contact case of its own).
    Returns [room, box, box]."""
    import bmesh
    from blender_helpers import diffuse_material
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=2.0)
    bmesh.ops.subdivide_edges(bm, edges=bm.edges[:], cuts=cuts, use_grid_fill=True)
    bmesh.ops.translate(bm, verts=bm.verts[:], vec=(0.0, 0.0, 1.0))
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    bm.normal_update()
    top = [f for f in bm.faces if f.calc_center_median().z > 1.999
           and abs(f.calc_center_median().x) < opening and abs(f.calc_center_median().y) < opening]
    bmesh.ops.delete(bm, geom=top, context='FACES')
    for f in bm.faces:
        f.material_index = 1 if f.normal.x > 0.99 else 2 if f.normal.x < -0.99 else 0
    me = bpy.data.meshes.new("Room")
    bm.to_mesh(me)
    bm.free()
    room = bpy.data.objects.new("Room", me)
    bpy.context.scene.collection.objects.link(room)
    for name, rgb in (("Grey", (0.7, 0.7, 0.7)), ("Red", (0.75, 0.08, 0.06)), ("Green", (0.1, 0.6, 0.1))):
        diffuse_material(room, rgb, name=name)
    objs = [room]
    for name, size, loc in (("BoxA", (0.5, 0.5, 0.8), (-0.4, 0.35, 0.4)),
                            ("BoxB", (0.5, 0.5, 0.5), (0.4, -0.35, 0.25))):
        bpy.ops.mesh.primitive_cube_add(size=1.0, location=(loc[0], loc[1], loc[2] + lift))
        box = bpy.context.object
        box.name = name
        box.scale = size
        bpy.ops.object.transform_apply(location=False, rotation=False, scale=True)
        bm = bmesh.new()
        bm.from_mesh(box.data)
        bmesh.ops.split_edges(bm, edges=bm.edges[:])
        bm.to_mesh(box.data)
        bm.free()
        diffuse_material(box, (0.7, 0.7, 0.7))
        objs.append(box)
    bpy.context.view_layer.update()
    return objs
