"""The world render (blender/world_render.py, world_tree.py; issue 14): any world
Cycles can render lights the bake, against independent references.

* The capture's orientation: a world that shows its own direction projects to
  the closed-form SH coefficients of that function.
* Each node family (every Sky Texture type of this Blender, graded and mixed
  HDRIs, procedural skies, two Backgrounds, a Light Path world) against a
  Cycles DIFFUSE DIRECT vertex bake of a sphere over a ground.
* The Sky Texture's sun: found with the direction the node is set to and the
  power a Cycles bake of a plane facing it measures.
"""
import math

import numpy as np
import pytest

from blender_helpers import diffuse_material, module, modules, relit_colors, select_only, uv_sphere

bpy = pytest.importorskip("bpy")

ORDER = 5


@pytest.fixture(scope="module")
def M(ext):
    return modules(ext, "world", "world_render", "world_tree", "compat", "references", "storage",
                   "core.error", "core.projection", "core.sh", "core.rotation", "worlds")


@pytest.fixture
def scene(ext, M):
    bpy.ops.wm.read_homefile(use_empty=True)
    module(ext, "cache").clear_all()
    return bpy.context.scene


def cycles(M, scene, objects, samples):
    """The Cycles reference, its world importance map at a fixed 2048 instead
    of Automatic (the map only steers Cycles' samples: its noise, not its mean;
    measured on these worlds at 96 spp: within 1.2% of Automatic, and 3-7x
    faster to build, 6 s against 20-42 s on the busy test machine; at 1024
    sunrise's sun was 14% noisy)."""
    scene.world.cycles.sampling_method = 'MANUAL'
    scene.world.cycles.sample_map_resolution = 2048
    out = M.references.cycles_bake(scene, objects, samples=samples)
    return np.concatenate([out[o.name] for o in objects])


def sphere_over_ground():
    sphere = uv_sphere(segments=16, rings=8, radius=0.5, location=(0, 0, 0.6))
    diffuse_material(sphere, (1.0, 1.0, 1.0))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=6, y_subdivisions=6, size=3.0)
    ground = bpy.context.object
    diffuse_material(ground, (1.0, 1.0, 1.0))
    return [sphere, ground]


def test_capture_orientation_is_the_projection_convention(scene, M):
    """World colour = Generated direction / 2 + 0.5: its SH coefficients are
    c_00 = sqrt(pi) per channel and, for channel k, the band-1 coefficient of
    x_k / 2, (2 pi / 3) / 2 ... against Y_1 (Condon-Shortley signs)."""
    world, tree, bg, _ = M.worlds.new_world(scene, "Direction")
    coord = tree.nodes.new("ShaderNodeTexCoord")
    half = tree.nodes.new("ShaderNodeVectorMath")
    half.operation = 'MULTIPLY_ADD'
    half.inputs[1].default_value = (0.5, 0.5, 0.5)
    half.inputs[2].default_value = (0.5, 0.5, 0.5)
    tree.links.new(coord.outputs["Generated"], half.inputs[0])
    tree.links.new(half.outputs[0], bg.inputs["Color"])
    c, info = M.world.world_lighting(scene, 3, dering="NONE")
    assert info["path"] == "render" and "ShaderNodeVectorMath" in info["reason"]
    expected = np.zeros((9, 3))
    expected[0] = math.sqrt(math.pi)
    k = math.sqrt(3.0 / (4.0 * math.pi)) * (2.0 * math.pi / 3.0)     # integral of Y_1 * (x / 2)
    # Y_1^-1 = -c y, Y_1^0 = c z, Y_1^1 = -c x (index l(l+1)+m: 1, 2, 3)
    expected[1, 1], expected[2, 2], expected[3, 0] = -k, k, -k
    np.testing.assert_allclose(c, expected, atol=2e-3 * math.sqrt(math.pi))


def _sky_types():
    prop = bpy.types.ShaderNodeTexSky.bl_rna.properties["sky_type"]
    return [e.identifier for e in prop.enum_items]


FAMILIES = [("sky", t) for t in ("PREETHAM", "HOSEK_WILKIE", "NISHITA", "SINGLE_SCATTERING",
                                 "MULTIPLE_SCATTERING")] + [
    ("graded_hdri", None), ("graded_simple", None), ("procedural", None),
    ("two_backgrounds", None), ("light_path", None)]


@pytest.mark.parametrize("family,sky_type", FAMILIES, ids=[f"{f}-{t}" if t else f for f, t in FAMILIES])
def test_node_family_against_cycles(scene, M, family, sky_type):
    if sky_type is not None and sky_type not in _sky_types():
        pytest.skip(f"no {sky_type} sky in Blender {bpy.app.version_string}")
    objects = sphere_over_ground()
    build = getattr(M.worlds, family)
    build(scene, sky_type=sky_type) if sky_type else build(scene)
    select_only(bpy.context, objects)
    bpy.ops.prt.bake(mode='SHADOWED', order=ORDER, rays=64)
    relit = np.concatenate([relit_colors(o.data) for o in objects])
    ref = cycles(M, scene, objects, 96)
    err = M.error.rel_rmse(relit, ref)
    _, info = M.world.world_lighting(scene, ORDER, suns="AUTO")
    assert info["path"] == "render", info.get("reason")
    print(f"{family} {sky_type or ''}: rel_rmse {err:.4f} against Cycles 96 spp, "
          f"render {info['render']['resolution']}")
    assert err < 0.08, err


def test_sky_sun_has_the_set_direction_and_the_power_cycles_sees(scene, M):
    """The sun disc of a sun-disc sky at 12 degrees: its direction is the one
    the node is set to (world_tree.sun_direction; measured in Cycles: +Y at
    rotation 0), and its power P is what a Cycles bake of a plane facing it
    gains when the disc is switched on: pi (E_on - E_off) = P."""
    el, turn = math.radians(12.0), 0.9
    kind = sorted(M.compat.sky_types_with_sun_disc())[0]
    world, nodes = M.worlds.sky(scene, sky_type=kind, elevation=el, rotation=turn)
    _, info = M.world.world_lighting(scene, ORDER, suns="AUTO")
    sun = info["suns"][0]
    want = M.world_tree.sun_direction(el, turn)
    angle = math.degrees(math.acos(min(1.0, float(np.dot(sun["direction"], want)))))
    assert angle < 0.05, angle
    # The render resolves the disc: its radius is the disc's own (sun_size / 2)
    # plus the texel footprint, not a coarse texel.
    assert sun["radius_degrees"] < 0.6, sun
    rendered = info["render"]
    assert rendered["resolution"] == [1024, 512] and rendered["refined"][0]["core"]["samples"] >= 1024

    # A one-face plane facing the sun, lit by the sky with and without the disc.
    bpy.ops.mesh.primitive_plane_add(size=0.2)
    plane = bpy.context.object
    up = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, want)
    plane.rotation_mode = 'AXIS_ANGLE'
    plane.rotation_axis_angle = (math.acos(float(want @ up)), *(axis / np.linalg.norm(axis)))
    diffuse_material(plane, (1.0, 1.0, 1.0))
    on = cycles(M, scene, [plane], 256).mean(axis=0)
    nodes["sky"].sun_disc = False
    off = cycles(M, scene, [plane], 256).mean(axis=0)
    power = np.pi * (on - off)
    print(f"sun {kind}: {angle:.4f} deg off, radius {sun['radius_degrees']:.3f} deg, power "
          f"{np.round(sun['power'], 3)} against Cycles {np.round(power, 3)}")
    np.testing.assert_allclose(sun["power"], power, rtol=0.03)
