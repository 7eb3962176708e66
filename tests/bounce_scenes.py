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


def sphere_wall_floor(bpy, cuts=0, wall_faces_sphere=False, segments=24, rings=12):
    """(sphere, wall, floor): sphere r = 0.5 resting on the floor at the origin,
    wall 2 m high at x = -0.8 (normal -X, away from the sphere, unless
    ``wall_faces_sphere``), floor 4 x 4 m; ``cuts`` subdivides wall and floor."""
    from blender_helpers import diffuse_material, uv_sphere
    sphere = uv_sphere(segments=segments, rings=rings, radius=0.5, location=(0.0, 0.0, 0.5))
    diffuse_material(sphere, (0.8, 0.8, 0.8))
    # A plane's normal is +Z; turned by -90 deg about Y it is -X, by +90 deg +X.
    turn = np.pi / 2 if wall_faces_sphere else -np.pi / 2
    wall = _plane(bpy, "Wall", (2.0, 4.0), (-0.8, 0.0, 1.0), (0.0, turn, 0.0), cuts,
                  (0.8, 0.1, 0.08))
    floor = _plane(bpy, "Floor", (4.0, 4.0), (0.0, 0.0, 0.0), cuts=cuts, color=(0.5, 0.5, 0.5))
    bpy.context.view_layer.update()
    assert (world_normal(wall)[0] > 0.99) == wall_faces_sphere
    return sphere, wall, floor


def cornell_room(bpy, cuts=5):
    """A closed room 2 x 2 x 2 m (walls are ``cuts``-subdivided grids, normals
    inward), red wall at x = -1, green at x = +1, the rest white-grey, a square
    opening in the ceiling; two boxes inside.  Returns the list of objects."""
    from blender_helpers import diffuse_material
    objs = []
    specs = [  # name, size, location, rotation (normal inward), colour
        ("Floor", (2, 2), (0, 0, 0), (0, 0, 0), (0.7, 0.7, 0.7)),
        ("Back", (2, 2), (0, 1, 1), (np.pi / 2, 0, 0), (0.7, 0.7, 0.7)),
        ("Front", (2, 2), (0, -1, 1), (-np.pi / 2, 0, 0), (0.7, 0.7, 0.7)),
        ("Red", (2, 2), (-1, 0, 1), (0, np.pi / 2, 0), (0.75, 0.08, 0.06)),
        ("Green", (2, 2), (1, 0, 1), (0, -np.pi / 2, 0), (0.1, 0.6, 0.1)),
    ]
    for name, size, loc, rot, col in specs:
        objs.append(_plane(bpy, name, size, loc, rot, cuts, col))
    # The ceiling: a grid with its middle faces removed (the opening), normal down.
    ceiling = _plane(bpy, "Ceiling", (2, 2), (0, 0, 2), (np.pi, 0, 0), cuts, (0.7, 0.7, 0.7))
    import bmesh
    bm = bmesh.new()
    bm.from_mesh(ceiling.data)
    middle = [f for f in bm.faces if abs(f.calc_center_median().x) < 0.35
              and abs(f.calc_center_median().y) < 0.35]
    bmesh.ops.delete(bm, geom=middle, context='FACES_ONLY')
    bm.to_mesh(ceiling.data)
    bm.free()
    objs.append(ceiling)
    for name, size, loc, col in (("BoxA", (0.5, 0.5, 0.6), (-0.4, 0.3, 0.3), (0.7, 0.7, 0.7)),
                                 ("BoxB", (0.45, 0.45, 0.45), (0.45, -0.35, 0.225), (0.7, 0.7, 0.7))):
        bpy.ops.mesh.primitive_cube_add(size=1.0, location=loc)
        box = bpy.context.object
        box.name = name
        box.scale = size
        bpy.ops.object.transform_apply(location=False, rotation=False, scale=True)
        diffuse_material(box, col)
        objs.append(box)
    bpy.context.view_layer.update()
    return objs
