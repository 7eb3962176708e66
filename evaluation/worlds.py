"""Worlds beyond the Environment Texture chain, for tests and measurements of the
world render (blender/world_render.py, issue 14; docs/worlds.md).

Each builder makes a new World, assigns it to ``scene`` and returns
(world, {role: node}).  They use only Blender's bundled HDRIs
(demo_scene.bundled_hdri), so they work on any machine with bpy.
"""
import math

import bpy

from ..blender.compat import ensure_node_tree
from .demo_scene import bundled_hdri

__all__ = ["WORLDS", "new_world", "sky", "graded_hdri", "graded_simple", "procedural",
           "two_backgrounds", "light_path", "default_sky_type"]


def new_world(scene, name):
    """An empty world (World Output and Background only) on ``scene``:
    (world, tree, background, output)."""
    world = bpy.data.worlds.new(name)
    scene.world = world
    tree = ensure_node_tree(world)
    bg = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeBackground")
    out = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputWorld")
    return world, tree, bg, out


def _env(tree, name, vector=None):
    env = tree.nodes.new("ShaderNodeTexEnvironment")
    env.image = bpy.data.images.load(bundled_hdri(name), check_existing=True)
    if vector is not None:
        tree.links.new(vector, env.inputs["Vector"])
    return env


def _mapping(tree, rotation):
    coord = tree.nodes.new("ShaderNodeTexCoord")
    mapping = tree.nodes.new("ShaderNodeMapping")
    mapping.inputs["Rotation"].default_value = rotation
    tree.links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
    return mapping


def default_sky_type():
    """The Sky Texture type a new node gets in this Blender (NISHITA in 4.2,
    MULTIPLE_SCATTERING in 5.x; blender/compat.py)."""
    tree = bpy.data.node_groups.new("PRT probe", "ShaderNodeTree")
    try:
        return tree.nodes.new("ShaderNodeTexSky").sky_type
    finally:
        bpy.data.node_groups.remove(tree)


def sky(scene, sky_type=None, elevation=math.radians(10.0), rotation=0.6, strength=1.0,
        sun_disc=True):
    """Sky Texture > Background: the default outdoor sky, its sun low."""
    world, tree, bg, _ = new_world(scene, "Sky")
    node = tree.nodes.new("ShaderNodeTexSky")
    if sky_type is not None:
        node.sky_type = sky_type
    if hasattr(node, "sun_elevation"):
        node.sun_elevation = elevation
        node.sun_rotation = rotation
        node.sun_disc = sun_disc
    if node.sky_type in ("PREETHAM", "HOSEK_WILKIE"):
        c = math.cos(elevation)
        node.sun_direction = (c * math.sin(rotation), c * math.cos(rotation), math.sin(elevation))
    bg.inputs["Strength"].default_value = strength
    tree.links.new(node.outputs["Color"], bg.inputs["Color"])
    return world, {"sky": node, "background": bg}


def graded_hdri(scene, first="forest", second="sunset", mix=0.35, rotation=(0.0, 0.0, 0.6)):
    """Two HDRIs on one Mapping; the first graded through Hue/Saturation and RGB
    Curves, then mixed with the second (Mix, factor ``mix``)."""
    world, tree, bg, _ = new_world(scene, "Graded HDRI")
    mapping = _mapping(tree, rotation)
    a = _env(tree, first, vector=mapping.outputs["Vector"])
    b = _env(tree, second, vector=mapping.outputs["Vector"])
    hue = tree.nodes.new("ShaderNodeHueSaturation")
    hue.inputs["Hue"].default_value = 0.55
    hue.inputs["Saturation"].default_value = 1.4
    hue.inputs["Value"].default_value = 1.2
    curves = tree.nodes.new("ShaderNodeRGBCurve")
    curve = curves.mapping.curves[3]                  # the combined (C) curve
    curve.points.new(0.5, 0.62)
    curves.mapping.update()
    mixer = tree.nodes.new("ShaderNodeMix")
    mixer.data_type = 'RGBA'
    mixer.inputs["Factor"].default_value = mix
    tree.links.new(a.outputs["Color"], hue.inputs["Color"])
    tree.links.new(hue.outputs["Color"], curves.inputs["Color"])
    tree.links.new(curves.outputs["Color"], mixer.inputs[6])
    tree.links.new(b.outputs["Color"], mixer.inputs[7])
    tree.links.new(mixer.outputs[2], bg.inputs["Color"])
    return world, {"mapping": mapping, "first": a, "second": b, "hue": hue, "curves": curves,
                   "mix": mixer, "background": bg}


def graded_simple(scene, name="courtyard"):
    """An HDRI through Gamma, Bright/Contrast and a Multiply by a colour, with
    Add of a constant: the other colour nodes of issue 14."""
    world, tree, bg, _ = new_world(scene, "Graded simple")
    env = _env(tree, name)
    gamma = tree.nodes.new("ShaderNodeGamma")
    gamma.inputs["Gamma"].default_value = 1.4
    bc = tree.nodes.new("ShaderNodeBrightContrast")
    bc.inputs["Bright"].default_value = 0.05
    bc.inputs["Contrast"].default_value = 0.2
    mul = tree.nodes.new("ShaderNodeMix")
    mul.data_type = 'RGBA'
    mul.blend_type = 'MULTIPLY'
    mul.inputs["Factor"].default_value = 1.0
    mul.inputs[7].default_value = (1.0, 0.8, 0.6, 1.0)
    add = tree.nodes.new("ShaderNodeMix")
    add.data_type = 'RGBA'
    add.blend_type = 'ADD'
    add.inputs["Factor"].default_value = 1.0
    add.inputs[7].default_value = (0.05, 0.05, 0.1, 1.0)
    tree.links.new(env.outputs["Color"], gamma.inputs["Color"])
    tree.links.new(gamma.outputs["Color"], bc.inputs["Color"])
    tree.links.new(bc.outputs["Color"], mul.inputs[6])
    tree.links.new(mul.outputs[2], add.inputs[6])
    tree.links.new(add.outputs[2], bg.inputs["Color"])
    return world, {"environment": env, "gamma": gamma, "bright_contrast": bc, "multiply": mul,
                   "add": add, "background": bg}


def procedural(scene, rotation=(0.0, 0.0, 0.0)):
    """A procedural sky: a Gradient Texture along +Z through a Color Ramp
    (ground, horizon, zenith), darkened by Noise Texture clouds."""
    world, tree, bg, _ = new_world(scene, "Procedural")
    coord = tree.nodes.new("ShaderNodeTexCoord")
    up = tree.nodes.new("ShaderNodeMapping")             # turns the gradient's +X to +Z
    up.inputs["Rotation"].default_value = (0.0, math.pi / 2.0, rotation[2])
    grad = tree.nodes.new("ShaderNodeTexGradient")
    grad.gradient_type = 'LINEAR'
    to01 = tree.nodes.new("ShaderNodeMapRange")           # the gradient (z, clamped) squared-ish
    to01.interpolation_type = 'SMOOTHSTEP'
    ramp = tree.nodes.new("ShaderNodeValToRGB")
    elems = ramp.color_ramp.elements
    elems[0].position, elems[0].color = 0.0, (0.05, 0.04, 0.03, 1.0)      # below the horizon
    elems[1].position, elems[1].color = 1.0, (0.15, 0.35, 1.2, 1.0)       # zenith
    mid = elems.new(0.04)
    mid.color = (1.6, 1.3, 0.9, 1.0)                                      # horizon glow
    noise = tree.nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 3.0
    clouds = tree.nodes.new("ShaderNodeMix")
    clouds.data_type = 'RGBA'
    clouds.blend_type = 'MULTIPLY'
    clouds.inputs["Factor"].default_value = 0.6
    tree.links.new(coord.outputs["Generated"], up.inputs["Vector"])
    tree.links.new(up.outputs["Vector"], grad.inputs["Vector"])
    tree.links.new(grad.outputs["Color"], to01.inputs["Value"])
    tree.links.new(coord.outputs["Generated"], noise.inputs["Vector"])
    tree.links.new(to01.outputs["Result"], ramp.inputs["Fac"])
    tree.links.new(ramp.outputs["Color"], clouds.inputs[6])
    tree.links.new(noise.outputs["Color"], clouds.inputs[7])
    tree.links.new(clouds.outputs[2], bg.inputs["Color"])
    return world, {"gradient": grad, "ramp": ramp, "noise": noise, "mapping": up, "background": bg}


def two_backgrounds(scene, name="sunrise"):
    """Two Backgrounds through an Add Shader: an HDRI at half strength plus a
    constant blue."""
    world, tree, bg, out = new_world(scene, "Two backgrounds")
    env = _env(tree, name)
    bg.inputs["Strength"].default_value = 0.5
    tree.links.new(env.outputs["Color"], bg.inputs["Color"])
    blue = tree.nodes.new("ShaderNodeBackground")
    blue.inputs["Color"].default_value = (0.2, 0.3, 0.6, 1.0)
    blue.inputs["Strength"].default_value = 0.5
    add = tree.nodes.new("ShaderNodeAddShader")
    tree.links.new(bg.outputs[0], add.inputs[0])
    tree.links.new(blue.outputs[0], add.inputs[1])
    tree.links.new(add.outputs[0], out.inputs["Surface"])
    return world, {"environment": env, "background": bg, "blue": blue, "add": add}


def light_path(scene, light="courtyard", backdrop=(0.5, 0.5, 0.5)):
    """The Light Path trick: the camera sees a plain backdrop, everything else
    (diffuse rays among them) the HDRI ``light``."""
    world, tree, bg, out = new_world(scene, "Light Path")
    env = _env(tree, light)
    tree.links.new(env.outputs["Color"], bg.inputs["Color"])
    plain = tree.nodes.new("ShaderNodeBackground")
    plain.inputs["Color"].default_value = (*backdrop, 1.0)
    path = tree.nodes.new("ShaderNodeLightPath")
    mix = tree.nodes.new("ShaderNodeMixShader")
    tree.links.new(path.outputs["Is Camera Ray"], mix.inputs["Fac"])
    tree.links.new(bg.outputs[0], mix.inputs[1])
    tree.links.new(plain.outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], out.inputs["Surface"])
    return world, {"environment": env, "light_path": path, "mix": mix, "lighting": bg,
                   "backdrop": plain}


#: name -> builder(scene), the worlds docs/worlds.md measures.
WORLDS = {"sky": sky, "graded_hdri": graded_hdri, "graded_simple": graded_simple,
          "procedural": procedural, "two_backgrounds": two_backgrounds, "light_path": light_path}
