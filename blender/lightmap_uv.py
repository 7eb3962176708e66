"""Which UV map a texel bake (lightmap) uses, and the ``PRT Lightmap`` UV map made
with Blender's Lightmap Pack where a mesh has none fit for it.

A lightmap needs every face on its own texels.  ``choose(obj, name, size)``
takes the UV map named ``name`` (an error when it does not exist), else the
mesh's active render UV map; where there is none, or its UVs overlap (two faces
on one texel: mirrored or stacked UVs), it makes (or refreshes) a UV map named
``PRT Lightmap`` with Lightmap Pack and says so.  The user's own UV maps are
never changed: the new map is added beside them, and the active and render UV
maps, the face selection, the object selection and the mode are put back.
"""
import numpy as np

from ..core import raster
from ..core.errors import PRTError

#: The UV map a texel bake makes where the mesh has none fit for a lightmap.
LIGHTMAP_UV = "PRT Lightmap"
#: Lightmap Pack's margin between islands (PREF_MARGIN_DIV, in its own units).
PACK_MARGIN = 0.2


class LightmapUVError(PRTError):
    """A UV map that cannot hold a lightmap; the message is meant for the user."""


def loop_uvs(mesh, name):
    """UVs (C, 2) float64 per face corner of the UV map ``name`` of ``mesh``."""
    layer = mesh.uv_layers.get(name)
    if layer is None:
        raise LightmapUVError(f"Mesh '{mesh.name}' has no UV map '{name}'")
    buf = np.empty(len(mesh.loops) * 2, dtype=np.float32)
    if len(buf):
        layer.uv.foreach_get("vector", buf)
    return buf.reshape(-1, 2).astype(np.float64)


def loop_triangles(mesh):
    """(T, 3) int64: the corners (loops) of each loop triangle."""
    mesh.calc_loop_triangles()
    tris = mesh.loop_triangles
    buf = np.empty(len(tris) * 3, dtype=np.int32)
    if len(tris):
        tris.foreach_get("loops", buf)
    return buf.reshape(-1, 3).astype(np.int64)


def triangle_uvs(mesh, name):
    """UVs (T, 3, 2) of the loop triangles of ``mesh`` on UV map ``name``."""
    return loop_uvs(mesh, name)[loop_triangles(mesh)]


#: Overlaps are looked for at most at this size (they are geometric: a finer
#: image only finds more texels of the same overlaps).
OVERLAP_SIZE = 1024


#: A UV map with more than this fraction of its triangles of zero area is collapsed.
COLLAPSED = 0.5


def overlap(mesh, name, size):
    """How many texels of a ``size`` image (at most OVERLAP_SIZE) two faces of UV
    map ``name`` cover."""
    return raster.rasterize(triangle_uvs(mesh, name), min(int(size), OVERLAP_SIZE)).overlap


def unfit(mesh, name, size):
    """Why UV map ``name`` cannot hold a lightmap (overlaps, or collapsed), or None."""
    found = raster.rasterize(triangle_uvs(mesh, name), min(int(size), OVERLAP_SIZE))
    tris = max(len(mesh.loop_triangles), 1)
    if found.degenerate > COLLAPSED * tris:
        return f"UV map '{name}' is collapsed ({found.degenerate} of {tris} triangles have no area)"
    if found.overlap:
        return f"UV map '{name}' overlaps ({found.overlap} texels are covered by two faces)"
    return None


def render_uv(mesh):
    """The name of the mesh's active render UV map, or None."""
    for layer in mesh.uv_layers:
        if layer.active_render:
            return layer.name
    return mesh.uv_layers.active.name if mesh.uv_layers.active is not None else None


def choose(obj, name, size, evaluated=None):
    """(UV map name, note or None): the UV map the lightmap of ``obj`` uses.

    ``name``: the setting ('' for the active render UV map).  ``evaluated``: the
    evaluated mesh (modifiers on), whose UVs the bake reads; overlaps are
    looked for there.  The note says when ``PRT Lightmap`` was made.
    """
    mesh = obj.data
    if name:
        if mesh.uv_layers.get(name) is None:
            have = ", ".join(f"'{u.name}'" for u in mesh.uv_layers) or "none"
            raise LightmapUVError(f"'{obj.name}' has no UV map '{name}' (it has {have}): pick one of "
                                  f"its UV maps, or leave UV Map empty to use its render UV map")
        chosen = name
    else:
        chosen = render_uv(mesh)
    if chosen is not None:
        why = unfit(evaluated if evaluated is not None else mesh, chosen, size)
        if why is None:
            return chosen, None
    else:
        why = "it has no UV map"
    pack(obj)
    found = unfit(obj.data, LIGHTMAP_UV, size)
    if found:
        raise LightmapUVError(f"'{obj.name}': Lightmap Pack could not unwrap it ({found}); "
                              f"unwrap it by hand into a UV map without overlaps")
    return LIGHTMAP_UV, (f"'{obj.name}': {why}, so its lightmap uses the new UV map "
                         f"'{LIGHTMAP_UV}' (Lightmap Pack); your UV maps are unchanged")


def pack(obj):
    """Make (or refresh) the ``PRT Lightmap`` UV map of ``obj`` with Lightmap Pack,
    leaving everything else as it was."""
    import bpy
    mesh = obj.data
    if not len(mesh.polygons):
        raise LightmapUVError(f"'{obj.name}' has no faces to unwrap")
    view_layer = bpy.context.view_layer
    active_obj = view_layer.objects.active
    selected = [o for o in view_layer.objects if o.select_get()]
    mode = obj.mode
    active_uv = mesh.uv_layers.active.name if mesh.uv_layers.active is not None else None
    render = render_uv(mesh)
    face_select = np.empty(len(mesh.polygons), dtype=bool)
    mesh.polygons.foreach_get("select", face_select)
    layer = mesh.uv_layers.get(LIGHTMAP_UV) or mesh.uv_layers.new(name=LIGHTMAP_UV, do_init=False)
    if layer is None:
        raise LightmapUVError(f"'{obj.name}' cannot take another UV map (Blender allows 8)")
    mesh.uv_layers.active = layer
    try:
        for o in selected:
            o.select_set(False)
        obj.select_set(True)
        view_layer.objects.active = obj
        bpy.ops.object.mode_set(mode='EDIT')
        bpy.ops.mesh.select_all(action='SELECT')
        bpy.ops.uv.lightmap_pack(PREF_CONTEXT='ALL_FACES', PREF_MARGIN_DIV=PACK_MARGIN)
        bpy.ops.object.mode_set(mode='OBJECT')
    except RuntimeError as exc:
        raise LightmapUVError(f"Lightmap Pack could not unwrap '{obj.name}': {exc}") from exc
    finally:
        if obj.mode != 'OBJECT':
            bpy.ops.object.mode_set(mode='OBJECT')
        mesh = obj.data
        mesh.polygons.foreach_set("select", face_select)
        if active_uv is not None and active_uv in mesh.uv_layers:
            mesh.uv_layers.active = mesh.uv_layers[active_uv]
        if render is not None and render in mesh.uv_layers:
            mesh.uv_layers[render].active_render = True
        obj.select_set(False)
        for o in selected:
            o.select_set(True)
        view_layer.objects.active = active_obj
        if mode != 'OBJECT' and mode in ('EDIT', 'SCULPT', 'VERTEX_PAINT', 'WEIGHT_PAINT'):
            bpy.ops.object.mode_set(mode=mode)
        mesh.update()
