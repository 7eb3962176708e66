"""One object's texels as bake elements: a lightmap's ``TexelTarget``.

It has the interface of bake_target.BakeTarget (``positions``, ``normals``,
``offsets``, ``ray_origins``, ``occlusion``, ``hits``, the self-hit rule), so the
bake's passes (shadowed, suns, the error estimate, early stop, leave-out) run on
it unchanged; an element is a baked texel of a UV map (core.raster: every texel
a UV triangle touches, at a point inside that triangle).

* **Where**: the world position interpolated over the texel's triangle
  (barycentrics from core.raster), as Cycles' image bake places its samples
  (kernel/integrator/init_from_bake.h: a point on the primitive at the pixel's
  barycentrics).
* **Normal**: the normal the render shades with, the mesh's corner normals
  interpolated over the triangle (smooth, flat and custom normals alike).
* **Rays**: start at the point lifted by the scene's ray offset along that
  normal; a hit on the texel's own triangle is stepped past (Cycles skips the
  primitive it bakes), every other triangle blocks.  Rays can meet the own
  triangle only where the shading normal is not the face's (smooth shading).
* **Contact** (rules 3-5 of contact.py, at the texel's point: texel_contact.py):
  a texel lying on a surface that faces it (a cube's bottom face on the floor,
  the floor under it) is blocked in every direction; one hovering within the
  ray offset over a surface, or lying edge-on on one, has its origin moved in
  front of it.  Found once, on first use, only for texels inside another
  object's box.

``texel_target(geometry, obj, uv_map, size)`` builds one from the scene's tree.
"""
import hashlib
import threading
from typing import NamedTuple

import numpy as np

from ..core import raster
from . import casting, lightmap_uv, materials, topology
from .contact import ContactElements
from .texel_contact import texel_contact
from .geometry import GeometryError


class TexelLayout:
    """The texels as the albedo reads them: each texel interpolates the values of
    its triangle's face corners (``mean_over_items`` of per-corner values)."""
    domain = 'CORNER'
    per_vertex = False

    def __init__(self, corner_count, triangle_loops, triangles, bary):
        self.items = int(corner_count)
        self.elements = len(triangles)
        self._loops = triangle_loops[triangles]         # (E, 3) corners of each texel's triangle
        self._bary = bary

    def mean_over_items(self, values):
        values = np.asarray(values, dtype=np.float64)
        return np.einsum("ek,ek...->e...", self._bary, values[self._loops])


class TexelPlacement:
    """Where a texel bake's results go: one value per baked texel (the lightmap
    store, blender/lightmap_store.py), never on the mesh's attributes."""
    domain = 'TEXEL'
    evaluated = None
    of_item = None
    obj = None

    def __init__(self, count):
        self.items = self.elements = int(count)

    def to_items(self, values):
        return values


class TexelTarget(ContactElements):
    """The texels of one object's lightmap as bake elements (see the module doc).

    ``pixels`` (E,) the texel of each element in the ``size`` x ``size`` image (row
    major from v = 0), ``triangle`` (E,) its triangle (local index), ``bary`` (E, 3),
    ``uv_map`` the UV map, ``raster`` the core.raster.Raster.
    """

    def __init__(self, scene, rec, found, uv_map, corner_normals, triangle_loops, corner_count):
        self.scene = scene
        self.object_name = rec.name
        self.raster = found
        self.size = found.size
        self.uv_map = uv_map
        self.pixels = found.pixels
        self.triangle = found.triangles
        self.bary = found.bary
        self.vertex_count = len(found.pixels)
        self.mesh_vertex_count = rec.vertex_count
        self.triangle_range = (rec.start, rec.stop)
        self.layout = TexelLayout(corner_count, triangle_loops, self.triangle, self.bary)
        self.placement = TexelPlacement(self.vertex_count)
        self.evaluated_mesh = lambda: None
        self.cast_count = 0
        self.culled_count = 0
        self._lock = threading.Lock()
        self._box = rec.box
        self._world_tris = rec.positions[rec.triangles]                     # (T, 3, 3)
        corners = self._world_tris[self.triangle]
        self.positions = np.einsum("ek,ekc->ec", self.bary, corners)
        local_n = np.einsum("ek,ekc->ec", self.bary, corner_normals[triangle_loops[self.triangle]])
        self.normals = world_normals(rec.matrix, local_n)
        self.offsets = scene.ray_offset(self.positions, self.normals, rec.box)
        self._tri_normals = np.cross(self._world_tris[:, 1] - self._world_tris[:, 0],
                                     self._world_tris[:, 2] - self._world_tris[:, 0])
        self.nudges = None

    def count_rays(self, cast=0, culled=0):
        with self._lock:
            self.cast_count += int(cast)
            self.culled_count += int(culled)

    def ray_origins(self, ids, shifted=True):
        ids = np.asarray(ids, dtype=np.int64)
        origins = self.positions[ids] + self.normals[ids] * self.offsets[ids, None]
        if shifted:
            self.shift_origins(origins, ids)
        return origins

    def find_contact(self):
        """Contact rules 3-5 on texels (texel_contact.py; the scene's BVH): ContactElements."""
        return texel_contact(self, self._box)

    def owns(self, ids, local):
        """(n,) bool: whether triangle ``local[i]`` is texel ``ids[i]``'s own."""
        return self.triangle[np.asarray(ids)] == np.asarray(local)

    def triangle_corners(self, local):
        return self._world_tris[local]

    def triangle_normals(self):
        return self._tri_normals

    def may_hit_own_faces(self):
        """(E,) bool: rays can meet the own triangle only where the shading normal
        leans from the face's (a ray in its hemisphere may then go below the face)."""
        g = self._tri_normals[self.triangle]
        length = np.sqrt((g * g).sum(axis=1))
        cos = np.abs((g * self.normals).sum(axis=1)) / np.where(length > 0, length, 1.0)
        return (length == 0) | (cos < 1.0 - 1e-9)

    def occlusion(self, ids, cull=True):
        return casting.occlusion(self, ids, cull)

    def hits(self, ids, cull=True):
        return casting.hits(self, ids, cull)


def world_normals(matrix, local):
    """Local normals (E, 3) to unit world normals (inverse transpose); zero stays zero."""
    n = np.asarray(local, dtype=np.float64) @ np.linalg.inv(np.asarray(matrix)[:3, :3])
    length = np.sqrt((n * n).sum(axis=1))
    return np.divide(n, length[:, None], out=np.zeros_like(n), where=length[:, None] > 1e-12)


def corner_normals(mesh):
    """(C, 3) float64: the normal the render shades each face corner with."""
    buf = np.empty(len(mesh.loops) * 3, dtype=np.float32)
    if len(buf):
        mesh.corner_normals.foreach_get("vector", buf)
    return buf.reshape(-1, 3).astype(np.float64)


def uv_digest(uv, size):
    """What identifies a lightmap's texels: the UV triangles (as float32) and the size."""
    h = hashlib.sha1(str(int(size)).encode())
    h.update(np.ascontiguousarray(uv, dtype=np.float32).tobytes())
    return h.hexdigest()


class Texels(NamedTuple):
    """A mesh's texels on one UV map: ``raster`` (core.raster.Raster), ``loops``
    (T, 3) the corners of each loop triangle, ``corner_count``, ``digest`` (uv_digest)."""
    raster: object
    loops: np.ndarray
    corner_count: int
    digest: str

    def layout(self):
        return TexelLayout(self.corner_count, self.loops, self.raster.triangles, self.raster.bary)


def read_texels(mesh, uv_map, size, digest_only=False):
    """The Texels of ``mesh`` (an evaluated mesh: what renders) on UV map ``uv_map``
    (``digest_only``: just its uv_digest, without rasterising)."""
    loops = lightmap_uv.loop_triangles(mesh)
    uv = lightmap_uv.loop_uvs(mesh, uv_map)[loops]
    if digest_only:
        return uv_digest(uv, size)
    return Texels(raster.rasterize(uv, size), loops, len(mesh.loops), uv_digest(uv, size))


def evaluated_mesh(obj, depsgraph=None):
    """The mesh ``obj`` renders (its modifiers applied); ``depsgraph`` None: the context's."""
    if depsgraph is None:
        import bpy
        depsgraph = bpy.context.evaluated_depsgraph_get()
    original = getattr(obj, "original", None) or obj
    return original.evaluated_get(depsgraph).data


def world_area(obj, mesh):
    """The world surface area of ``mesh`` (``obj``'s evaluated mesh) in square metres."""
    loops = lightmap_uv.loop_triangles(mesh)
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
    mesh.vertices.foreach_get("co", co)
    m = np.array(obj.matrix_world, dtype=np.float64)
    world = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    p = world[topology.corner_vertices(mesh)[loops]]
    return float(np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum() / 2.0)


def texel_albedo(obj, mesh, texels):
    """(albedo per texel (E, 3), notes): the face corners' albedo (blender/materials.py)
    interpolated over each texel's triangle."""
    values, notes = materials.corner_albedo(obj, mesh)
    values = np.broadcast_to(np.asarray(values, dtype=np.float64), (texels.corner_count, 3))
    return texels.layout().mean_over_items(values), notes


def texel_target(geometry, obj, uv_map, size):
    """The TexelTarget of ``obj`` on UV map ``uv_map`` at ``size`` x ``size`` texels,
    read from the evaluated mesh (its modifiers' UVs)."""
    rec = geometry.checked_record(obj)
    mesh = evaluated_mesh(obj, geometry.depsgraph)
    texels = read_texels(mesh, uv_map, size)
    corner_vert = topology.corner_vertices(mesh)
    if len(texels.loops) != len(rec.triangles) or not np.array_equal(corner_vert[texels.loops], rec.triangles):
        raise GeometryError(f"'{obj.name}': some faces have a NaN or infinite vertex, so its "
                            f"lightmap cannot be baked; fix its mesh first")
    if not len(texels.raster.pixels):
        raise lightmap_uv.LightmapUVError(f"'{obj.name}': UV map '{uv_map}' covers no texel of the "
                                          f"image (its UVs lie outside 0..1)")
    target = TexelTarget(geometry, rec, texels.raster, uv_map, corner_normals(mesh), texels.loops,
                         texels.corner_count)
    target.texels = texels
    if rec.signature is not None:           # modifiers: the albedo reads the evaluated mesh
        target.evaluated_mesh = lambda: evaluated_mesh(obj, geometry.depsgraph)
    return target


def scene_texel_target(obj, uv_map, size, engine='AUTO'):
    """A TexelTarget in the current scene (a relight whose suns moved casts from it)."""
    import bpy
    from .geometry import SceneGeometry
    geometry = SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get(), engine)
    return texel_target(geometry, obj, uv_map, size)
