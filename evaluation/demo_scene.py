"""The built-in demo scene: Suzanne over a plane under one of Blender's HDRIs,
and a preview render of the relit colours.

`prt demo` (command_line/commands.py) builds it with a floor of one quad
(``build(ground_grid=1)``) and bakes that floor to a lightmap of
``DEMO_IMAGE_SIZE`` px (Suzanne per vertex): four vertex colours cannot hold the
shadow Suzanne casts, an image can (docs/lightmaps.md)."""
import os

import bpy

from ..blender.compat import ensure_node_tree

#: The side of the demo floor's lightmap: 4 m in 256 texels (1.6 cm each) holds
#: Suzanne's soft shadow, and its bake costs about what the demo's old vertex
#: floor of 48 x 48 quads and its render did (docs/cli.md#demo).
DEMO_IMAGE_SIZE = 256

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


def build(hdri="forest", subdivisions=1, ground_grid=48):
    """Build the demo scene in an empty file; returns (scene, [suzanne, plane]).
    ``ground_grid``: quads per side of the 4 m ground (1: one quad, the demo's
    lightmapped floor; its mesh is named "Ground", so are its images)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    suzanne, plane = suzanne_over_plane(subdivisions, grid=ground_grid)
    if ground_grid == 1:
        plane.data.name = "Ground"
    make_world(scene, bundled_hdri(hdri), rotation=(0.0, 0.0, 0.6))
    cam_data = bpy.data.cameras.new("Camera")
    cam = bpy.data.objects.new("Camera", cam_data)
    scene.collection.objects.link(cam)
    if ground_grid == 1:    # the lightmapped floor: from higher up, the shadow under Suzanne shows
        cam.location = (2.6, -3.4, 3.4)
        cam.rotation_euler = (0.936, 0.0, 0.653)       # towards (0, 0, 0.25)
    else:
        cam.location = (2.6, -3.4, 2.1)
        cam.rotation_euler = (1.13, 0.0, 0.65)
    scene.camera = cam
    for obj in scene.objects:
        obj.select_set(obj.type == 'MESH')
    bpy.context.view_layer.objects.active = suzanne
    return scene, [suzanne, plane]


def render_relit_png(scene, path, resolution=(640, 400), samples=16):
    """Render the scene through its own materials, as Use in Material wired them
    (the relit colours, or a lightmap image, as emission), to a PNG.  Only the
    camera's view of that emission is needed, so the render bounces no light,
    does not importance-sample the world, estimates no emission for light
    sampling and does not denoise (an emission-only frame has no path noise):
    the same picture, 5-10x sooner.  The scene's settings are put back."""
    r = scene.render
    cyc = scene.cycles
    world = scene.world.cycles if scene.world is not None else None
    mats = [m for m in bpy.data.materials if hasattr(m, "cycles")]
    saved = (r.engine, r.resolution_x, r.resolution_y, r.resolution_percentage, r.filepath,
             r.image_settings.file_format, cyc.samples, cyc.device, cyc.max_bounces, cyc.use_denoising)
    saved_world = world.sampling_method if world is not None else None
    saved_mats = [m.cycles.emission_sampling for m in mats]
    try:
        r.engine = 'CYCLES'
        cyc.samples, cyc.device, cyc.max_bounces, cyc.use_denoising = samples, 'CPU', 0, False
        if world is not None:
            world.sampling_method = 'NONE'
        for m in mats:
            m.cycles.emission_sampling = 'NONE'
        r.resolution_x, r.resolution_y = resolution
        r.resolution_percentage = 100
        r.image_settings.file_format = 'PNG'
        r.filepath = path
        bpy.ops.render.render(write_still=True)
    finally:
        (r.engine, r.resolution_x, r.resolution_y, r.resolution_percentage, r.filepath,
         r.image_settings.file_format, cyc.samples, cyc.device, cyc.max_bounces, cyc.use_denoising) = saved
        if world is not None:
            world.sampling_method = saved_world
        for m, value in zip(mats, saved_mats):
            m.cycles.emission_sampling = value
    return path
