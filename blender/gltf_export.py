"""A .glb of baked meshes with their transfer, through Blender's own glTF exporter.

``write_glb(path, scene, meshes, extras)`` exports temporary copies, never the
user's data: each ``ExportMesh`` becomes a new mesh (the object's evaluated mesh
as the depsgraph has it, modifiers applied, moved into world space) on a new
object in a new collection, with the PRT values as custom attributes, which
``bpy.ops.export_scene.gltf(export_attributes=True)`` writes as glTF vertex
attributes (names that start with "_"):

* ``_PRT_T0``, ``_PRT_T1``, ...: FLOAT_COLOR (glTF VEC4 float), coefficients
  4k..4k+3 of the transfer (zero past the last one), in the bake's domain
  (POINT per vertex, CORNER per face corner: the exporter splits vertices where
  the corners differ, as the render shades them);
* ``_PRT_ALBEDO``: FLOAT_COLOR (RGB, A = 1), the albedo the relight multiplies by
  (per corner where it differs within a vertex, blender/materials.py);
* ``_PRT_SUN``: FLOAT_COLOR, the stored visible fraction of suns 0..3, and
  ``_PRT_SUN_N`` the world normal the bake shaded them with (RGB, Blender's
  frame; sun-aware bakes only).

A lightmap-baked object (``ExportMesh.lightmap``, a ``LightmapTexture``) has no
PRT vertex attributes: its temporary mesh keeps only the lightmap's UV map
(glTF ``TEXCOORD_0``) and gets a material whose Surface is an Image Texture of
the relit lightmap (8-bit sRGB, Linear, Extend): Blender's exporter writes that as
an unlit glTF material (KHR_materials_unlit) with the image as its
``baseColorTexture``, so any engine shows the static lighting; the object's
``extras`` (node extras, ``Object3D.userData`` in three.js) say where its
relightable transfer lives (bake/lightmap_export.py writes those files).  Every
other mesh's UV maps are dropped, as before.

The scene's active camera goes along (a temporary object showing its camera
data), and ``extras`` become the glTF scene's ``extras["prt"]`` (a temporary
custom property of the scene, removed afterwards).  Whatever happens, the
temporaries are removed and the view layer's active collection restored: the
user's file is left as it was.  Geometry is in world space (identity node
transforms), Y up as glTF wants; the PRT data (transfer, lighting, suns) keep
Blender's world frame, +Z up (= glTF +Y).
"""
import numpy as np

import bpy

from ..core.errors import PRTError
from . import compat

TRANSFER_ATTR = "_PRT_T{}"
ALBEDO_ATTR = "_PRT_ALBEDO"
SUN_ATTR = "_PRT_SUN"
SUN_NORMAL_ATTR = "_PRT_SUN_N"
EXTRAS_KEY = "prt"
TEMP_PREFIX = ".PRT export "


class ExportError(PRTError):
    """An export that cannot be written (nothing baked, the exporter failed...)."""


class LightmapTexture:
    """A lightmap-baked object's texture: ``uv_map`` (the evaluated mesh's UV map
    name), ``pixels`` (H, W, 3) display values 0..1 (sRGB-encoded, rows bottom-up
    as Blender's images), ``extras`` (a dict of plain values: the node's extras)."""

    def __init__(self, uv_map, pixels, extras):
        self.uv_map, self.extras = uv_map, extras
        self.pixels = np.asarray(pixels, dtype=np.float32)


class ExportMesh:
    """One object's values to export: ``transfer`` (D, n) per stored item of
    ``domain``; ``albedo`` (A, 3) per item of ``albedo_domain``; ``sun`` None or
    (visibility (D, S<=4), world normals (D, 3)) per stored item.  With
    ``lightmap`` (a LightmapTexture) there are no vertex values: transfer and
    albedo are None."""

    def __init__(self, obj, transfer, domain, albedo, albedo_domain, sun=None, lightmap=None):
        self.obj, self.domain, self.albedo_domain = obj, domain, albedo_domain
        self.lightmap = lightmap
        self.transfer = None if transfer is None else np.asarray(transfer, dtype=np.float32)
        self.albedo = None if albedo is None else np.asarray(albedo, dtype=np.float32)
        self.sun = None if sun is None else tuple(np.asarray(a, dtype=np.float32) for a in sun)


def transfer_attribute_names(num_coeffs):
    return [TRANSFER_ATTR.format(k) for k in range((int(num_coeffs) + 3) // 4)]


def _count(mesh, domain):
    return len(mesh.loops) if domain == 'CORNER' else len(mesh.vertices)


def _rgba(values, alpha=0.0):
    v = np.asarray(values, dtype=np.float32)
    out = np.full((v.shape[0], 4), alpha, dtype=np.float32)
    out[:, :3] = 0.0
    out[:, :v.shape[1]] = v
    return out.ravel()


def _put(mesh, name, domain, values, alpha=0.0):
    attr = mesh.attributes.new(name, 'FLOAT_COLOR', domain)
    attr.data.foreach_set("color", _rgba(values, alpha))


def world_mesh(obj, depsgraph):
    """A new mesh: ``obj``'s evaluated mesh in world space (temporary, caller removes)."""
    mesh = bpy.data.meshes.new_from_object(obj.evaluated_get(depsgraph), preserve_all_data_layers=True,
                                           depsgraph=depsgraph)
    mesh.name = TEMP_PREFIX + obj.name
    matrix = obj.matrix_world
    mesh.transform(matrix)
    if matrix.determinant() < 0.0:
        mesh.flip_normals()
    mesh.materials.clear()
    return mesh


def _keep_uv_map(mesh, keep=None):
    """Remove every UV map of the temporary ``mesh`` but ``keep`` (a name)."""
    for layer in [uv for uv in mesh.uv_layers if uv.name != keep]:
        mesh.uv_layers.remove(layer)
    if keep is not None and mesh.uv_layers.get(keep) is None:
        raise ExportError(f"'{mesh.name[len(TEMP_PREFIX):]}': its lightmap's UV map '{keep}' is gone: "
                          f"bake it again")


def _lightmap_material(item, made_images, made_materials):
    """A temporary unlit material showing ``item.lightmap``'s relit image."""
    lm = item.lightmap
    h, w = lm.pixels.shape[:2]
    image = bpy.data.images.new(f"{TEMP_PREFIX}{item.obj.name}", w, h, alpha=False)
    made_images.append(image)
    rgba = np.ones((h, w, 4), dtype=np.float32)
    rgba[..., :3] = np.clip(lm.pixels[..., :3], 0.0, 1.0)
    image.pixels.foreach_set(rgba.ravel())
    image.update()
    mat = bpy.data.materials.new(f"{TEMP_PREFIX}{item.obj.name}")
    made_materials.append(mat)
    tree = compat.ensure_node_tree(mat)
    nodes, links = tree.nodes, tree.links
    nodes.clear()
    out = nodes.new('ShaderNodeOutputMaterial')
    tex = nodes.new('ShaderNodeTexImage')
    tex.image, tex.interpolation, tex.extension = image, 'Linear', 'EXTEND'
    uv = nodes.new('ShaderNodeUVMap')
    uv.uv_map = lm.uv_map
    links.new(uv.outputs["UV"], tex.inputs["Vector"])
    links.new(tex.outputs["Color"], out.inputs["Surface"])      # a colour straight out: unlit
    return mat


def _fill(item, mesh):
    """Write one ExportMesh's attributes onto its temporary mesh."""
    name = item.obj.name
    _keep_uv_map(mesh, None if item.lightmap is None else item.lightmap.uv_map)
    if item.lightmap is not None:      # one material (the lightmap's) for every face
        mesh.polygons.foreach_set("material_index", np.zeros(len(mesh.polygons), dtype=np.int32))
        return
    for what, domain, rows in (("transfer", item.domain, len(item.transfer)),
                               ("albedo", item.albedo_domain, len(item.albedo))):
        if _count(mesh, domain) != rows:
            raise ExportError(f"'{name}': its mesh now has {_count(mesh, domain)} values per "
                              f"{domain.lower()}, the bake's {what} {rows}: re-bake it")
    n = item.transfer.shape[1]
    for k, attr in enumerate(transfer_attribute_names(n)):
        _put(mesh, attr, item.domain, item.transfer[:, 4 * k:4 * k + 4])
    _put(mesh, ALBEDO_ATTR, item.albedo_domain, item.albedo, alpha=1.0)
    if item.sun is not None:
        _put(mesh, SUN_ATTR, item.domain, item.sun[0])
        _put(mesh, SUN_NORMAL_ATTR, item.domain, item.sun[1])


def exporter_options(path, **extra):
    """The exporter's arguments, those this Blender's exporter knows (4.2 .. 5.x)."""
    wanted = dict(filepath=path, export_format='GLB', export_attributes=True, export_extras=True,
                  export_cameras=True, export_lights=False, export_materials='EXPORT',
                  export_vertex_color='NONE', export_colors=False, export_all_vertex_colors=False,
                  export_texcoords=True, export_image_format='AUTO', export_normals=True,
                  export_yup=True, export_apply=False, use_active_collection=True,
                  use_active_collection_with_nested=False, use_selection=False, use_visible=False,
                  use_active_scene=True, export_animations=False, **extra)
    known = {p.identifier for p in bpy.ops.export_scene.gltf.get_rna_type().properties}
    return {k: v for k, v in wanted.items() if k in known}


def write_glb(path, scene, meshes, extras, view_layer=None, **options):
    """Export ``meshes`` (ExportMesh) and the scene's camera to ``path`` (.glb);
    ``extras`` (a dict of plain values) go into the glTF scene's extras["prt"].
    ``options``: more exporter arguments (e.g. Draco compression)."""
    view_layer = view_layer or bpy.context.view_layer
    depsgraph = bpy.context.evaluated_depsgraph_get()
    made_meshes, made_objects, made_images, made_materials = [], [], [], []
    collection = bpy.data.collections.new(TEMP_PREFIX.strip())
    layer_before = view_layer.active_layer_collection
    had_key = EXTRAS_KEY in scene.keys()
    old_value = scene.get(EXTRAS_KEY) if had_key else None
    try:
        scene.collection.children.link(collection)
        for item in meshes:
            mesh = world_mesh(item.obj, depsgraph)
            made_meshes.append(mesh)
            _fill(item, mesh)
            if item.lightmap is not None:
                mesh.materials.append(_lightmap_material(item, made_images, made_materials))
            obj = bpy.data.objects.new(mesh.name, mesh)
            made_objects.append(obj)
            if item.lightmap is not None:
                obj[EXTRAS_KEY] = item.lightmap.extras
            collection.objects.link(obj)
        if scene.camera is not None and scene.camera.type == 'CAMERA':
            cam = bpy.data.objects.new(TEMP_PREFIX + scene.camera.name, scene.camera.data)
            cam.matrix_world = scene.camera.matrix_world
            made_objects.append(cam)
            collection.objects.link(cam)
        scene[EXTRAS_KEY] = extras
        view_layer.active_layer_collection = _layer_collection(view_layer.layer_collection, collection)
        try:
            bpy.ops.export_scene.gltf(**exporter_options(path, **options))
        except RuntimeError as exc:
            raise ExportError(f"Blender's glTF exporter failed on '{path}': {exc}") from None
    finally:
        if had_key:
            scene[EXTRAS_KEY] = old_value
        elif EXTRAS_KEY in scene.keys():
            del scene[EXTRAS_KEY]
        try:
            view_layer.active_layer_collection = layer_before
        except (TypeError, ReferenceError, RuntimeError):
            pass
        for obj in made_objects:
            bpy.data.objects.remove(obj)
        for mesh in made_meshes:
            bpy.data.meshes.remove(mesh)
        for mat in made_materials:
            bpy.data.materials.remove(mat)
        for image in made_images:
            bpy.data.images.remove(image)
        bpy.data.collections.remove(collection)
    return path


def _layer_collection(layer, collection):
    if layer.collection == collection:
        return layer
    for child in layer.children:
        found = _layer_collection(child, collection)
        if found is not None:
            return found
    return None
