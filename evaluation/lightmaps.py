"""Lightmap measurements (issue 23; tests and benchmarks/bench_lightmap.py only):
Suzanne over a one-quad floor, a top-down orthographic Cycles render of the floor
through Use in Material (the relit image as emission) against Cycles' own
Diffuse Direct pass of the same view (white Diffuse BSDF: the pass is
(1/pi) integral L V cos, what the relit image holds)."""
import os
import tempfile

import bpy
import numpy as np

from ..blender.compat import ensure_node_tree
from . import demo_scene


def white_diffuse(name="PRT White"):
    """A material of one white Diffuse BSDF (Diffuse Direct = relit irradiance)."""
    mat = bpy.data.materials.new(name)
    tree = ensure_node_tree(mat)
    tree.nodes.clear()
    bsdf = tree.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return mat


def floor_scene(hdri="sunset", subdivisions=2, occluder="SUZANNE", floor_size=6.0):
    """An empty file with a world, an occluder over a one-quad floor (Blender's
    default plane scaled to 6 m as in issue 23, its own UV map) and a top-down
    orthographic camera;
    returns (scene, occluder, floor).  ``occluder``: 'SUZANNE' (subdivided
    ``subdivisions`` times, smooth) or 'CUBE' (the default cube resting on the floor)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    demo_scene.make_world(scene, demo_scene.bundled_hdri(hdri))
    if occluder == 'CUBE':
        bpy.ops.mesh.primitive_cube_add(size=0.6, location=(0.0, 0.0, 0.3))
        occ = bpy.context.object
    else:
        bpy.ops.mesh.primitive_monkey_add(size=1.0, location=(0.0, 0.0, 0.55), rotation=(0.35, 0.0, 0.0))
        occ = bpy.context.object
        if subdivisions:
            mod = occ.modifiers.new("Subdivision", 'SUBSURF')
            mod.levels = subdivisions
            bpy.ops.object.modifier_apply(modifier=mod.name)
        bpy.ops.object.shade_smooth()
    occ.data.materials.append(white_diffuse("Occluder"))
    bpy.ops.mesh.primitive_plane_add(size=floor_size)
    floor = bpy.context.object
    floor.name = "Floor"
    floor.data.materials.append(white_diffuse("Floor"))
    top_down_camera(scene, floor_size)
    return scene, occ, floor


def top_down_camera(scene, width):
    """The scene's camera: orthographic, ``width`` metres across, looking down at
    the origin from 5 m."""
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    cam.data.type = 'ORTHO'
    cam.data.ortho_scale = width
    cam.location = (0.0, 0.0, 5.0)
    scene.camera = cam
    return cam


def angle_camera(scene, target=(0.0, 0.0, 0.3)):
    """A perspective camera looking down at the cube from a corner (seams in view)."""
    from mathutils import Vector
    cam = scene.camera
    cam.data.type = 'PERSP'
    cam.location = (1.6, -1.6, 1.4)
    cam.rotation_euler = (Vector(target) - cam.location).to_track_quat('-Z', 'Y').to_euler()


def read_pass(path, name):
    """(H, W, 3) float64 of a render pass of a multilayer EXR, top row first."""
    import OpenEXR
    with OpenEXR.File(path) as f:       # 5.x writes one part per pass
        for part in f.parts:
            key = next((k for k in part.channels if k.endswith(name)), None)
            if key is not None:
                return np.asarray(part.channels[key].pixels, dtype=np.float64)[..., :3]
    raise KeyError(f"no pass '{name}' in {path}")


def render_passes(scene, size, samples, hide_from_camera, passes=("Emit", "Diffuse Direct"), seed=0):
    """Render the scene's camera to a multilayer EXR and read ``passes``."""
    r = scene.render
    r.engine = 'CYCLES'
    scene.cycles.device = 'CPU'
    scene.cycles.samples = int(samples)
    scene.cycles.use_denoising = False
    scene.cycles.seed = seed
    scene.cycles.max_bounces = 0 if "Diffuse Direct" in passes else 1
    r.resolution_x = r.resolution_y = int(size)
    r.resolution_percentage = 100
    layer = bpy.context.view_layer
    layer.use_pass_emit = True
    layer.use_pass_diffuse_direct = True
    visible = {}
    for obj in hide_from_camera:
        visible[obj.name] = obj.visible_camera
        obj.visible_camera = False
    settings = r.image_settings
    if hasattr(settings, "media_type"):
        settings.media_type = 'MULTI_LAYER_IMAGE'
    settings.file_format = 'OPEN_EXR_MULTILAYER'
    settings.color_depth = '32'
    path = os.path.join(tempfile.mkdtemp(prefix="prt_lightmap_"), "render.exr")
    r.filepath = path
    try:
        bpy.ops.render.render(write_still=True)
    finally:
        for obj in hide_from_camera:
            obj.visible_camera = visible[obj.name]
    names = {"Diffuse Direct": "Diffuse Direct" if bpy.app.version >= (5, 0, 0) else "DiffDir",
             "Emit": "Emission" if bpy.app.version >= (5, 0, 0) else "Emit"}
    out = {p: read_pass(path, names.get(p, p)) for p in passes}
    os.remove(path)
    return out


def compare(prt, cycles, shadow_fraction=0.85):
    """(rel RMSE over the floor, rel RMSE in the shadow): luminance-free, per
    channel; the shadow is where Cycles is below ``shadow_fraction`` of its median."""
    from ..core.error import rel_rmse
    lum = cycles.mean(axis=2)
    floor = lum > 0
    shadow = floor & (lum < shadow_fraction * np.median(lum[floor]))
    return rel_rmse(prt[floor], cycles[floor]), rel_rmse(prt[shadow], cycles[shadow]), int(shadow.sum())


def cycles_image_bake(obj, size, samples, uv_map=None, margin=16, seed=0):
    """Cycles' own image bake of ``obj`` (DIFFUSE, DIRECT: the light without the
    colour, what the irradiance image holds): (size, size, 3) float64, rows from
    v = 0.  The object's first material gets a temporary active Image Texture node."""
    scene = bpy.context.scene
    image = bpy.data.images.new("PRT Cycles Bake", size, size, alpha=False, float_buffer=True)
    mat = obj.material_slots[0].material
    nodes = mat.node_tree.nodes
    node = nodes.new("ShaderNodeTexImage")
    node.image = image
    nodes.active = node
    if uv_map is not None:
        obj.data.uv_layers.active = obj.data.uv_layers[uv_map]
    for o in bpy.context.view_layer.objects:
        o.select_set(o is obj)
    bpy.context.view_layer.objects.active = obj
    scene.render.engine = 'CYCLES'
    scene.cycles.device = 'CPU'
    scene.cycles.samples = int(samples)
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False     # every texel its samples
    scene.cycles.seed = int(seed)
    scene.render.bake.margin = margin
    try:
        bpy.ops.object.bake(type='DIFFUSE', pass_filter={'DIRECT'}, target='IMAGE_TEXTURES')
        px = np.empty(size * size * 4, dtype=np.float32)
        image.pixels.foreach_get(px)
        return px.reshape(size, size, 4)[..., :3].astype(np.float64)
    finally:
        nodes.remove(node)
        bpy.data.images.remove(image)
