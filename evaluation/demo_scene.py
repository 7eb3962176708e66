"""The built-in demo scene: Suzanne over a plane under one of Blender's HDRIs,
and a preview render of the relit colours."""
import os

import bpy

from ..blender.compat import ensure_node_tree

HDRIS = ("city", "courtyard", "forest", "interior", "night", "studio", "sunrise", "sunset")


def bundled_hdri(name):
    """Path of one of the HDRIs Blender ships in datafiles/studiolights/world."""
    if name not in HDRIS:
        raise ValueError(f"Unknown bundled HDRI '{name}'; choose one of {', '.join(HDRIS)}")
    folder = bpy.utils.system_resource('DATAFILES', path="studiolights/world")
    path = os.path.join(folder or "", f"{name}.exr")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"Blender's bundled HDRI is missing: {path}")
    return path


def make_world(scene, image_path, rotation=(0.0, 0.0, 0.0), strength=1.0, name="PRT World"):
    """Texture Coordinate > Mapping > Environment Texture > Background > World Output."""
    world = bpy.data.worlds.new(name)
    scene.world = world
    ensure_node_tree(world)
    nodes = world.node_tree.nodes
    links = world.node_tree.links
    nodes.clear()
    coord = nodes.new("ShaderNodeTexCoord")
    mapping = nodes.new("ShaderNodeMapping")
    env = nodes.new("ShaderNodeTexEnvironment")
    bg = nodes.new("ShaderNodeBackground")
    out = nodes.new("ShaderNodeOutputWorld")
    env.image = bpy.data.images.load(image_path, check_existing=True)
    mapping.inputs["Rotation"].default_value = rotation
    bg.inputs["Strength"].default_value = strength
    links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
    links.new(mapping.outputs["Vector"], env.inputs["Vector"])
    links.new(env.outputs["Color"], bg.inputs["Color"])
    links.new(bg.outputs["Background"], out.inputs["Surface"])
    return world


def principled(name, color):
    mat = bpy.data.materials.new(name)
    ensure_node_tree(mat)
    bsdf = next(n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    return mat


def suzanne_over_plane(subdivisions=0, grid=16, suzanne_color=(0.8, 0.8, 0.8),
                       ground_color=(0.7, 0.7, 0.7)):
    """Suzanne (subdivided `subdivisions` times, modifier applied) over a 4 m grid of
    grid x grid quads, each with a Principled material; returns (suzanne, plane).
    The demo scene, the benchmarks and the tests share this one scene."""
    bpy.ops.mesh.primitive_monkey_add(size=1.0, location=(0.0, 0.0, 0.55), rotation=(0.35, 0.0, 0.0))
    suzanne = bpy.context.object
    suzanne.name = "Suzanne"
    if subdivisions:
        mod = suzanne.modifiers.new("Subdivision", 'SUBSURF')
        mod.levels = subdivisions
        bpy.ops.object.modifier_apply(modifier=mod.name)
    bpy.ops.object.shade_smooth()
    suzanne.data.materials.append(principled("Suzanne", suzanne_color))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=grid, y_subdivisions=grid, size=4.0)
    plane = bpy.context.object
    plane.name = "Ground"
    plane.data.materials.append(principled("Ground", ground_color))
    return suzanne, plane


def build(hdri="forest", subdivisions=1):
    """Build the demo scene in an empty file; returns (scene, [suzanne, plane])."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    suzanne, plane = suzanne_over_plane(subdivisions, grid=48)
    make_world(scene, bundled_hdri(hdri), rotation=(0.0, 0.0, 0.6))
    cam_data = bpy.data.cameras.new("Camera")
    cam = bpy.data.objects.new("Camera", cam_data)
    scene.collection.objects.link(cam)
    cam.location = (2.6, -3.4, 2.1)
    cam.rotation_euler = (1.13, 0.0, 0.65)
    scene.camera = cam
    for obj in scene.objects:
        obj.select_set(obj.type == 'MESH')
    bpy.context.view_layer.objects.active = suzanne
    return scene, [suzanne, plane]


def render_relit_png(scene, path, resolution=(640, 400), samples=16):
    """Render the relit colours (emission from prt_relit) to a PNG; the scene is
    left as it was (the preview material is a view-layer override)."""
    from ..blender import storage
    mat = bpy.data.materials.new("PRT Preview")
    ensure_node_tree(mat)
    nt = mat.node_tree
    nt.nodes.clear()
    attr = nt.nodes.new("ShaderNodeVertexColor")
    attr.layer_name = storage.RELIT
    emit = nt.nodes.new("ShaderNodeEmission")
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(attr.outputs["Color"], emit.inputs["Color"])
    nt.links.new(emit.outputs["Emission"], out.inputs["Surface"])
    r = scene.render
    saved = (r.engine, r.resolution_x, r.resolution_y, r.filepath, r.image_settings.file_format)
    layer = bpy.context.view_layer
    try:
        r.engine = 'CYCLES'
        scene.cycles.samples = samples
        scene.cycles.device = 'CPU'
        r.resolution_x, r.resolution_y = resolution
        r.resolution_percentage = 100
        r.image_settings.file_format = 'PNG'
        r.filepath = path
        layer.material_override = mat
        bpy.ops.render.render(write_still=True)
    finally:
        layer.material_override = None
        r.engine, r.resolution_x, r.resolution_y, r.filepath, r.image_settings.file_format = saved
        bpy.data.materials.remove(mat)
    return path
