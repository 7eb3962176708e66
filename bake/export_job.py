"""Exporting baked meshes for real time (docs/export.md): ``export_scene(scene,
folder)`` writes ``folder/scene.glb`` (blender/gltf_export.py: Blender's glTF
exporter, the transfer as custom attributes, the lighting in the scene's extras)
and the web viewer beside it (``index.html``, its script and the vendored
three.js, copied from the extension's ``viewer/`` folder).

What is exported is what a relight would write (bake/relight_job.py): the world's
SH lighting now (deringed as the scene's Deringing setting says; for sun-aware
bakes the residual, the suns apart with their stored visibility), so a viewer
computing ``albedo * max(T . L / pi + sum_s P_s max(N . s, 0) V_s / pi, 0)`` per
vertex (N the normal the bake used) shows what ``prt_relit`` holds.  ``order`` exports fewer bands (the
transfer's first order² coefficients and the lighting at that order).

Everything is checked before the folder is touched: one clear error each for
nothing baked, a missing or unwritable folder, a bake the mesh no longer fits.

Lightmap-baked objects (Bake to Image; an object with both goes as its lightmap,
as Use in Material shows it) go through bake/lightmap_export.py: the transfer as
half-float data textures in files beside scene.glb, the relit lightmap as an
unlit base colour texture.
"""
import os
import shutil

import numpy as np

from ..blender import files, gltf_export, storage, targets
from . import lightmap_export
from . import suns as sun_shadows
from .errors import BakeInputError
from .relight_job import SunRelight, cached_transfer, stored_channels

GLB_NAME = "scene.glb"
VIEWER_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "viewer")
#: Format of extras["prt"]; a reader refuses other versions.
EXTRAS_FORMAT = 1
#: Bands the web viewer reads at most: WebGL2 guarantees 16 vertex attributes,
#: order 7 needs 13 (49 coefficients) plus position, normal, albedo.
VIEWER_MAX_ORDER = 7


def check_folder(folder, what="the output folder"):
    """An existing, writable folder (FileError, one clear line, otherwise)."""
    if folder is None or not str(folder).strip():
        raise files.FileError(f"{what} is empty: give a folder")
    if not os.path.isdir(folder):
        if os.path.exists(folder):
            raise files.FileError(f"{what} '{folder}' is a file, not a folder: give a folder")
        raise files.FileError(f"{what} '{folder}' does not exist: make it first, or give another")
    files.check_output_folder(folder, what)


def baked_objects(objects):
    lightmapped = set(lightmap_export.baked(objects))
    objs = [o for o in objects if o.type == 'MESH' and (storage.is_baked(o.data) or o in lightmapped)]
    if not objs:
        raise BakeInputError("No baked mesh in the scene: bake first (Bake PRT), then export")
    return objs


def _export_mesh(obj, order, sun_relight):
    """(gltf_export.ExportMesh, an entry for extras) of one baked object."""
    transfer, meta, _ = cached_transfer(obj.data, obj)
    if stored_channels(meta) != 1:
        raise BakeInputError(f"'{obj.name}' has a coloured interreflected bake (one transfer per "
                             f"colour channel), which export does not write yet")
    n = min(transfer.shape[1], order * order)
    items = len(transfer)
    (albedo, _, albedo_domain), _ = targets.item_colors(obj, meta, np.ones((items, 3), dtype=np.float32))
    sun = None
    stored = sun_shadows.stored_suns(meta)
    if stored is not None:
        mode, rays, _ = stored
        current = sun_shadows.world_suns(sun_relight.world(mode)[1])
        if current:
            vis = sun_shadows.reuse_visibility(obj.data, meta, current, rays)
            if vis is None:
                raise BakeInputError(f"The suns moved since '{obj.name}' was baked or relit: press "
                                     f"Relight first (it casts their shadows again), then export")
            sun = (vis[:, :storage.MAX_SUNS], storage.read_sun(obj.data, len(current))[1])
    entry = {"name": obj.name, "order": int(round(np.sqrt(n))), "baked_order": int(meta.get("order") or 0),
             "mode": meta.get("mode"), "domain": meta.get("domain", 'POINT'), "items": int(items),
             "store": meta.get("store", "mesh"), "suns": 0 if sun is None else int(sun[0].shape[1])}
    return gltf_export.ExportMesh(obj, transfer[:, :n], meta.get("domain", 'POINT'),
                                  np.asarray(albedo)[:, :3], albedo_domain, sun), entry


def _flat(values):
    return [float(x) for x in np.asarray(values, dtype=np.float64).ravel()]


def export_scene(scene, folder, order=None, objects=None, viewer=True, dering=None, **exporter):
    """Write ``folder/scene.glb`` (and the viewer, unless ``viewer`` is False) for
    every baked mesh of ``objects`` (default: the scene's).  ``order``: export
    fewer bands (default: each bake's own).  Returns a report dict."""
    check_folder(folder)
    objs = baked_objects(scene.objects if objects is None else objects)
    lightmapped = set(lightmap_export.baked(objs))
    metas = [lightmap_export.read_meta(o) if o in lightmapped else storage.read_meta(o.data) for o in objs]
    baked = max(int(m.get("order") or 0) for m in metas)
    if order is not None and not 1 <= int(order) <= baked:
        raise BakeInputError(f"--order {order}: give 1 to {baked} (the highest baked order)")
    order = baked if order is None else int(order)
    modes = {SunRelight.lighting_mode(m) for m in metas}
    if len(modes) > 1:
        raise BakeInputError("The baked meshes use different sun settings (sun-aware and not): "
                             "bake them with the same Suns setting, then export")
    mode = modes.pop()
    sun_relight = SunRelight(scene, order, dering or scene.prt_lighting.dering)
    lighting, info = sun_relight.world(mode)
    meshes, entries, data = [], [], []
    depsgraph = None
    for obj in objs:
        if obj in lightmapped:
            if depsgraph is None:
                import bpy
                depsgraph = bpy.context.evaluated_depsgraph_get()
            mesh, entry, blocks = lightmap_export.export_mesh(obj, order, lighting, sun_relight, len(data),
                                                              depsgraph)
            data.append(blocks)
        else:
            mesh, entry = _export_mesh(obj, order, sun_relight)
        meshes.append(mesh)
        entries.append(entry)
    suns = sun_shadows.world_suns(info) if mode != 'OFF' else []
    render = scene.render
    scale = render.resolution_percentage / 100.0
    extras = {
        "format": EXTRAS_FORMAT,
        "order": order,
        "coefficients": order * order,
        "lighting": _flat(np.asarray(lighting)[:order * order]),
        "lighting_layout": "RGB per SH coefficient, index l(l+1)+m, Blender world frame (+Z up = glTF +Y)",
        "relight": "albedo * max(T . L / pi + sum_s P_s max(N . s, 0) V_s / pi, 0), then the sRGB transfer",
        "transfer_attributes": gltf_export.transfer_attribute_names(order * order),
        "albedo_attribute": gltf_export.ALBEDO_ATTR,
        "sun_attribute": gltf_export.SUN_ATTR if suns else "",
        "sun_normal_attribute": gltf_export.SUN_NORMAL_ATTR if suns else "",
        "suns": [{"direction": _flat(s.direction), "power": _flat(s.power), "radius": float(s.radius)}
                 for s in suns[:4]],
        "world_rotation_euler": _flat(info.get("rotation_euler") or (0.0, 0.0, 0.0)),
        "world_rotation_matrix": _flat(info.get("rotation_matrix") or np.eye(3)),
        "world_strength": float(info.get("strength") or 1.0),
        "resolution": [int(render.resolution_x * scale), int(render.resolution_y * scale)],
        "view_transform": scene.view_settings.view_transform,
        "objects": entries,
    }
    path = os.path.join(os.path.abspath(folder), GLB_NAME)
    gltf_export.write_glb(path, scene, meshes, extras, **exporter)
    written = [path] + lightmap_export.write_data(os.path.abspath(folder), data)
    if viewer:
        written += copy_viewer(folder)
    vertices = sum(len(m.transfer) for m in meshes if m.transfer is not None)
    return {"glb": path, "bytes": os.path.getsize(path), "order": order, "objects": entries,
            "lightmap_bytes": int(sum(b.nbytes for _, b in data)),
            "stored_items": int(vertices), "suns": len(suns), "files": written,
            "world": {"path": info.get("path"), "sun_mode": mode}}


def copy_viewer(folder):
    """Copy the web viewer (index.html, its script, vendored three.js) into ``folder``."""
    out = []
    for dirpath, _, names in os.walk(VIEWER_DIR):
        rel = os.path.relpath(dirpath, VIEWER_DIR)
        target = os.path.join(folder, rel) if rel != "." else folder
        os.makedirs(target, exist_ok=True)
        for name in sorted(names):
            if name.endswith((".py", ".pyc")):
                continue
            shutil.copyfile(os.path.join(dirpath, name), os.path.join(target, name))
            out.append(os.path.join(target, name))
    return out

