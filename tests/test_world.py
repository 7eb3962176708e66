"""blender.world: reading the world's lighting (bpy headless).

The Cycles test checks the rotation convention independently of SH: a
brute-force sum over the texels of the Environment (w = R^T d) against a
Cycles DIFFUSE/DIRECT vertex bake.
"""
import importlib
import math
import os
import re
import struct
import types
import zlib

import numpy as np
import pytest

from blender_helpers import ensure_node_tree, equirect_directions, module


# --------------------------------------------------------------------------
# Helpers

@pytest.fixture
def world_mod(ext):
    mod = module(ext, "world")
    module(ext, "cache").clear_all()
    return mod


@pytest.fixture
def core(ext):
    ns = types.SimpleNamespace()
    for name in ("hdri", "projection", "rotation", "sh"):
        setattr(ns, name, importlib.import_module(f"{ext.__name__}.core.{name}"))
    return ns


def write_png(path, img, bits=8):
    """img (H, W, 3|4) in [0, 1], rows top-down -> PNG of code values round(img * max)."""
    h, w, c = img.shape
    top = (1 << bits) - 1
    q = np.clip(np.round(img * top), 0, top).astype(">u2" if bits == 16 else np.uint8)
    raw = b"".join(b"\x00" + q[r].tobytes() for r in range(h))

    def chunk(tag, data):
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))
    ihdr = struct.pack(">IIBBBBB", w, h, bits, 2 if c == 3 else 6, 0, 0, 0)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
                + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def write_hdr(path, img):
    """Flat (not run-length) Radiance RGBE, rows top-down ("-Y H +X W")."""
    h, w, _ = img.shape
    v = img.astype(np.float64).max(axis=2)
    m, e = np.frexp(v)
    ok = v > 1e-30
    scale = np.where(ok, m * 256.0 / np.where(ok, v, 1.0), 0.0)
    rgbe = np.zeros((h, w, 4), np.uint8)
    rgbe[..., :3] = np.clip(np.floor(img * scale[..., None]), 0, 255)
    rgbe[..., 3] = np.where(ok, e + 128, 0)
    with open(path, "wb") as f:
        f.write(f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {h} +X {w}\n".encode() + rgbe.tobytes())


def srgb_to_linear(c):
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def texel_directions(H, W):
    """Texel-centre directions (H, W, 3) and exact solid angles (H,), from the
    README mapping (not from core.projection)."""
    d = equirect_directions(H, W)
    edges = np.pi / 2 - np.arange(H + 1) * np.pi / H
    dom = (2.0 * np.pi / W) * (np.sin(edges[:-1]) - np.sin(edges[1:]))
    return d, dom


def test_image(H=8, W=16, seed=0):
    """Distinct, positive texels; row 0 (top) the brightest."""
    rng = np.random.default_rng(seed)
    img = rng.uniform(0.1, 1.0, size=(H, W, 3)).astype(np.float32)
    img[0] += 5.0
    return img


test_image.__test__ = False


def build_world(scene, image=None, projection="EQUIRECTANGULAR", euler=None,
                vector_type="POINT", strength=1.0, texcoord=True, name="W"):
    """World Output <- Background <- [Environment <- [Mapping <- [TexCoord]]]."""
    import bpy
    world = bpy.data.worlds.new(name)
    scene.world = world
    nt = ensure_node_tree(world)
    bg = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeBackground")
    bg.inputs["Strength"].default_value = strength
    nodes = types.SimpleNamespace(tree=nt, background=bg,
                                  output=next(n for n in nt.nodes
                                              if n.bl_idname == "ShaderNodeOutputWorld"))
    if image is None:
        return world, nodes
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.image = image
    env.projection = projection
    nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    nodes.env = env
    upstream = env.inputs["Vector"]
    if euler is not None:
        mp = nt.nodes.new("ShaderNodeMapping")
        mp.vector_type = vector_type
        mp.inputs["Rotation"].default_value = euler
        nt.links.new(mp.outputs["Vector"], upstream)
        upstream = mp.inputs["Vector"]
        nodes.mapping = mp
    if texcoord:
        tc = nt.nodes.new("ShaderNodeTexCoord")
        nt.links.new(tc.outputs["Generated"], upstream)
        nodes.texcoord = tc
    return world, nodes


def load_image(path):
    import bpy
    return bpy.data.images.load(str(path), check_existing=False)


def bake_sphere(scene, segments, rings, samples, smooth=True):
    """Cycles DIFFUSE/DIRECT vertex bake of a white UV sphere at the origin:
    (per-vertex RGB (V, 3), vertex normals (V, 3)).  Flat shading makes a
    uniform world bake to exactly its value (no ray enters the sphere)."""
    import bpy
    bpy.ops.mesh.primitive_uv_sphere_add(segments=segments, ring_count=rings, radius=1.0)
    obj = bpy.context.active_object
    if smooth:
        bpy.ops.object.shade_smooth()
    mat = bpy.data.materials.new("White")
    bsdf = next(n for n in ensure_node_tree(mat).nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    bsdf.inputs["Base Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    obj.data.materials.append(mat)
    attr = obj.data.color_attributes.new("Bake", "FLOAT_COLOR", "POINT")
    obj.data.color_attributes.active_color = attr
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    bpy.ops.object.bake(type="DIFFUSE", pass_filter={"DIRECT"}, target="VERTEX_COLORS")
    n = len(obj.data.vertices)
    buf = np.empty(n * 4, np.float32)
    attr.data.foreach_get("color", buf)
    normals = np.empty(n * 3, np.float32)
    obj.data.vertices.foreach_get("normal", normals)
    return (buf.reshape(n, 4)[:, :3].astype(np.float64),
            normals.reshape(n, 3).astype(np.float64))


EULER = (0.4, -0.7, 1.9)


# --------------------------------------------------------------------------
# EXR, orientation, rotation

def test_exr_image_and_mapping_rotation(clean_scene, world_mod, core, tmp_path):
    img = test_image()
    path = tmp_path / "env.exr"
    core.hdri.write_exr(path, img)
    _, nodes = build_world(clean_scene, load_image(path), euler=EULER, strength=2.5)
    env = world_mod.read_environment(clean_scene)
    assert env.kind == "IMAGE" and env.projection == "EQUIRECTANGULAR"
    assert env.image.dtype == np.float32 and env.image.shape == img.shape
    np.testing.assert_array_equal(env.image, img)            # rows top-down, as stored
    assert env.strength == pytest.approx(2.5)
    E = core.rotation.euler_to_matrix(EULER)
    np.testing.assert_allclose(env.rotation, E, atol=1e-12)   # Point: w looks up E w
    s = env.source
    assert s["reader"] == "OpenEXR" and s["filepath"] == str(path)
    assert s["size"] == [16, 8] and s["world"] == "W"
    assert s["environment"] == nodes.env.name and s["mapping"][0]["node"] == nodes.mapping.name
    assert s["sanitized"] == {"nan": 0, "posinf": 0, "neginf": 0, "negative": 0}
    hash(env.key)

    # Texture type is the inverse; Vector and Normal rotate like Point.
    for vtype, expect in (("TEXTURE", E.T), ("VECTOR", E), ("NORMAL", E)):
        nodes.mapping.vector_type = vtype
        np.testing.assert_allclose(world_mod.read_environment(clean_scene).rotation, expect,
                                   atol=1e-12, err_msg=vtype)
    # A uniform positive scale and (on Vector) a location leave directions alone.
    nodes.mapping.vector_type = "POINT"
    nodes.mapping.inputs["Location"].default_value = (1.0, 2.0, 3.0)
    nodes.mapping.vector_type = "VECTOR"
    nodes.mapping.inputs["Scale"].default_value = (3.0, 3.0, 3.0)
    np.testing.assert_allclose(world_mod.read_environment(clean_scene).rotation, E, atol=1e-12)


def test_top_row_is_up_and_rotation_applied_in_sh(clean_scene, world_mod, core, tmp_path):
    H, W = 16, 32
    img = np.full((H, W, 3), 0.1, np.float32)
    img[:2] = 4.0                                             # bright top rows
    path = tmp_path / "top.exr"
    core.hdri.write_exr(path, img)
    _, nodes = build_world(clean_scene, load_image(path), euler=(0.0, 0.0, 0.0), strength=1.0)
    c, info = world_mod.world_lighting(clean_scene, 3, dering="NONE")
    rec = core.projection.reconstruct
    up, down = rec(c, np.array([0.0, 0.0, 1.0])), rec(c, np.array([0.0, 0.0, -1.0]))
    assert np.all(up > 2 * down)                              # bright top row -> +Z
    # Turned half a turn about X: world +Z looks up the image's -Z (dark).
    nodes.mapping.inputs["Rotation"].default_value = (math.pi, 0.0, 0.0)
    c2, _ = world_mod.world_lighting(clean_scene, 3, dering="NONE")
    assert np.all(rec(c2, np.array([0.0, 0.0, 1.0])) < rec(c2, np.array([0.0, 0.0, -1.0])) / 2)

    # General rotation and strength, applied in SH space: L_world(w) = s * L_img(R w).
    nodes.mapping.inputs["Rotation"].default_value = EULER
    nodes.background.inputs["Strength"].default_value = 3.0
    order = 4
    cw, info = world_mod.world_lighting(clean_scene, order, dering="NONE")
    env = world_mod.read_environment(clean_scene)
    ci = core.projection.project_equirect(env.image, order)
    dirs = np.random.default_rng(1).normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    np.testing.assert_allclose(rec(cw, dirs), 3.0 * rec(ci, dirs @ env.rotation.T),
                               rtol=1e-9, atol=1e-9)
    assert info["strength"] == 3.0 and info["kind"] == "IMAGE" and info["order"] == order
    assert info["bands_used"] == order and info["rotation_euler"] == pytest.approx(list(EULER))
    assert np.allclose(info["rotation_matrix"], env.rotation)


# --------------------------------------------------------------------------
# Independent check against Cycles

def test_rotation_convention_against_cycles_bake(clean_scene, world_mod, core, tmp_path):
    """Measured (relative RMS against Cycles): 0.6% with the Environment's R,
    75% with R^T; 256 spp, 16x8 sphere, 32x16 map, Closest lookup, about 3 s."""
    H, W = 16, 32
    d, dom = texel_directions(H, W)
    b = np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])
    blob = np.exp((d @ b - 1.0) / 0.05)
    img = ((0.2 + 0.1 * d[..., 2:3]) * np.array([0.6, 0.8, 1.0])
           + blob[..., None] * np.array([8.0, 6.0, 3.0])).astype(np.float32)
    path = tmp_path / "blob.exr"
    core.hdri.write_exr(path, img)
    scene = clean_scene
    _, nodes = build_world(scene, load_image(path), euler=EULER, strength=2.0)
    nodes.env.interpolation = "Closest"     # piecewise-constant texels, as summed below

    cycles, normals = bake_sphere(scene, 16, 8, 256)
    env = world_mod.read_environment(scene)
    radiance = env.image.reshape(-1, 3).astype(np.float64) * env.strength
    dflat = d.reshape(-1, 3)
    weights = np.repeat(dom, W)

    def brute(R):
        w = dflat @ R                       # rows are R^T d: world direction of each texel
        return (np.clip(normals @ w.T, 0.0, None) * weights) @ radiance / np.pi

    def rel(a, ref):
        return float(np.sqrt(np.mean((a - ref) ** 2)) / np.sqrt(np.mean(ref ** 2)))

    err = rel(brute(env.rotation), cycles)
    err_opposite = rel(brute(env.rotation.T), cycles)
    print(f"Cycles vs brute force: R {err:.4f}, R^T {err_opposite:.4f}")
    assert err < 0.02
    assert err_opposite > 0.3


@pytest.mark.parametrize("fmt, mode, code, premultiplied, as_stored", [
    # Premultiplied bytes: floor(153 * 128 / 255) = 76 (or 76 -> 38), then linearised.
    ("png", "STRAIGHT", 0.6, srgb_to_linear(76 / 255), srgb_to_linear(0.6)),
    ("png", "PREMUL", 76 / 255, srgb_to_linear(38 / 255), srgb_to_linear(76 / 255)),
    ("png", "CHANNEL_PACKED", 0.6, None, srgb_to_linear(0.6)),
    ("exr", "STRAIGHT", 0.6, 0.3, 0.6),
    ("exr", "PREMUL", 0.6, None, 0.6),
])
def test_alpha_as_cycles_samples_it(ext, clean_scene, world_mod, core, tmp_path, fmt, mode, code,
                                    premultiplied, as_stored):
    """A uniform map with alpha 0.5: the Environment's value equals a Cycles bake.
    Which modes Cycles premultiplies depends on the Blender version (compat)."""
    compat = module(ext, "compat")
    modes = compat.cycles_premultiplied_alpha_modes(fmt == "exr")
    expect = premultiplied if mode in modes else as_stored
    img = np.concatenate([np.full((8, 16, 3), code), np.full((8, 16, 1), 0.5)], axis=2)
    path = tmp_path / f"alpha.{fmt}"
    if fmt == "png":
        write_png(path, img)
    else:
        core.hdri.write_exr(path, img.astype(np.float32))
    image = load_image(path)
    image.alpha_mode = mode
    build_world(clean_scene, image, texcoord=False)
    env = world_mod.read_environment(clean_scene)
    assert env.source["alpha_below_one"] == (128 if env.source["reader"] == "blender" else 0)
    np.testing.assert_allclose(env.image, expect, rtol=5e-3)
    cycles, _ = bake_sphere(clean_scene, 8, 4, 16, smooth=False)
    np.testing.assert_allclose(cycles.mean(axis=0), env.image.mean(axis=(0, 1)), rtol=0.01)


# --------------------------------------------------------------------------
# Constant worlds, missing worlds, refusals

def test_constant_world(clean_scene, world_mod):
    _, nodes = build_world(clean_scene)
    nodes.background.inputs["Color"].default_value = (0.2, 0.3, 0.4, 1.0)
    nodes.background.inputs["Strength"].default_value = 2.0
    env = world_mod.read_environment(clean_scene)
    assert env.kind == "CONSTANT" and env.image is None and env.key is None
    np.testing.assert_allclose(env.color, [0.2, 0.3, 0.4], rtol=1e-6)
    c, info = world_mod.world_lighting(clean_scene, 5, dering="AUTO")
    assert c.shape == (25, 3) and c.dtype == np.float64
    np.testing.assert_allclose(c[0], 2.0 * np.array([0.2, 0.3, 0.4]) * math.sqrt(4 * math.pi),
                               rtol=1e-6)
    assert np.all(c[1:] == 0.0)
    assert info["kind"] == "CONSTANT" and info["bands_used"] == 1 and info["strength"] == 2.0


def test_world_without_node_tree_uses_world_color(ext, world_mod):
    fake_world = types.SimpleNamespace(name="Old", node_tree=None, color=(0.5, 0.25, 0.125))
    scene = types.SimpleNamespace(name="S", world=fake_world)
    env = world_mod.read_environment(scene)
    assert env.kind == "CONSTANT" and env.strength == 1.0
    np.testing.assert_allclose(env.color, [0.5, 0.25, 0.125])
    assert "world.color" in env.source["note"]


def test_no_world(clean_scene, world_mod):
    assert clean_scene.world is None
    with pytest.raises(world_mod.WorldError, match="has no world"):
        world_mod.read_environment(clean_scene)
    with pytest.raises(world_mod.WorldError, match="has no world"):
        world_mod.world_lighting(clean_scene, 3)


def test_other_chains_are_rendered_naming_the_node(clean_scene, world_mod, core, tmp_path):
    """Every tree the direct chain cannot follow goes to the Cycles render
    (blender/world_render.py, issue 14); the reason names the node.  Read with
    load_image=False: nothing is rendered here."""
    path = tmp_path / "e.exr"
    core.hdri.write_exr(path, test_image())
    world, nodes = build_world(clean_scene, load_image(path), euler=EULER)
    nt = nodes.tree

    def rendered_because(pattern):
        env = world_mod.read_environment(clean_scene, load_image=False)
        assert env.source["path"] == "render", env.source
        assert env.kind == "IMAGE" and env.projection == "EQUIRECTANGULAR"
        assert re.search(pattern, env.source["reason"]), env.source["reason"]
        return env

    def direct():
        env = world_mod.read_environment(clean_scene, load_image=False)
        assert env.source.get("path", "direct") == "direct", env.source
        return env

    # Sky Texture in place of the environment.
    sky = nt.nodes.new("ShaderNodeTexSky")
    sky.name = "My Sky"
    nt.links.new(sky.outputs["Color"], nodes.background.inputs["Color"])
    rendered_because(r"'My Sky' \(ShaderNodeTexSky\)")

    # A Mix between the texture and the Background.
    mix = nt.nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    mix.name = "Tint"
    nt.links.new(nodes.env.outputs["Color"], mix.inputs[6])
    nt.links.new(mix.outputs[2], nodes.background.inputs["Color"])
    rendered_because(r"'Tint' \(ShaderNodeMix\)")
    nt.links.new(nodes.env.outputs["Color"], nodes.background.inputs["Color"])
    direct()                                                          # the chain again

    # A linked Strength.
    val = nt.nodes.new("ShaderNodeValue")
    val.name = "Power"
    link = nt.links.new(val.outputs[0], nodes.background.inputs["Strength"])
    rendered_because(r"Strength .*'Power'")
    link.is_muted = True                                              # muted = unlinked
    direct()
    nt.links.remove(link)

    # Mapping: location on Point, non-uniform and negative scales, linked rotation.
    mp = nodes.mapping
    mp.inputs["Location"].default_value = (0.0, 0.5, 0.0)
    rendered_because(f"Mapping node '{mp.name}'.*Location")
    mp.vector_type = "TEXTURE"
    rendered_because("Location")
    mp.vector_type = "POINT"
    mp.inputs["Location"].default_value = (0.0, 0.0, 0.0)
    for scale in ((1.0, 2.0, 1.0), (-1.0, -1.0, -1.0), (0.0, 0.0, 0.0)):
        mp.inputs["Scale"].default_value = scale
        rendered_because(f"Mapping node '{mp.name}'.*scale")
    mp.inputs["Scale"].default_value = (1.0, 1.0, 1.0)
    comb = nt.nodes.new("ShaderNodeCombineXYZ")
    link = nt.links.new(comb.outputs[0], mp.inputs["Rotation"])
    rendered_because("Rotation of Mapping node")
    nt.links.remove(link)

    # Texture Coordinate through another output.
    nt.links.new(nodes.texcoord.outputs["Object"], mp.inputs["Vector"])
    rendered_because("'Object' output")
    # Something else in the vector chain.
    vr = nt.nodes.new("ShaderNodeVectorRotate")
    nt.links.new(vr.outputs[0], mp.inputs["Vector"])
    rendered_because("ShaderNodeVectorRotate")
    nt.links.new(nodes.texcoord.outputs["Generated"], mp.inputs["Vector"])

    # A muted Mapping passes the vector through; a reroute is transparent.
    mp.mute = True
    np.testing.assert_allclose(direct().rotation, np.eye(3))
    mp.mute = False
    rr = nt.nodes.new("NodeReroute")
    nt.links.new(nodes.env.outputs["Color"], rr.inputs[0])
    nt.links.new(rr.outputs[0], nodes.background.inputs["Color"])
    env = direct()
    np.testing.assert_allclose(env.rotation, core.rotation.euler_to_matrix(EULER), atol=1e-12)

    # An emission shader instead of the Background.
    em = nt.nodes.new("ShaderNodeEmission")
    nt.links.new(em.outputs[0], nodes.output.inputs["Surface"])
    rendered_because("ShaderNodeEmission")

    # What stays an error: an image texture without an image, or with a missing file.
    nt.links.new(nodes.background.outputs[0], nodes.output.inputs["Surface"])
    img = nt.nodes.new("ShaderNodeTexImage")
    img.name = "Empty Image"
    mix2 = nt.nodes.new("ShaderNodeMixRGB")
    nt.links.new(img.outputs["Color"], mix2.inputs[1])
    nt.links.new(mix2.outputs[0], nodes.background.inputs["Color"])
    with pytest.raises(world_mod.WorldError, match=r"'Empty Image' \(ShaderNodeTexImage\) has no image"):
        world_mod.read_environment(clean_scene, load_image=False)


def test_output_for_cycles_is_followed(clean_scene, world_mod):
    """Target Cycles wins over All, whichever is active (Blender's rule)."""
    _, nodes = build_world(clean_scene)
    nt = nodes.tree
    nodes.background.inputs["Color"].default_value = (0.1, 0.1, 0.1, 1.0)
    bg2 = nt.nodes.new("ShaderNodeBackground")
    bg2.inputs["Color"].default_value = (0.7, 0.7, 0.7, 1.0)
    out2 = nt.nodes.new("ShaderNodeOutputWorld")
    out2.target = "CYCLES"
    nt.links.new(bg2.outputs[0], out2.inputs["Surface"])
    env = world_mod.read_environment(clean_scene)
    assert env.source["output"] == out2.name
    np.testing.assert_allclose(env.color, 0.7, rtol=1e-6)
    out2.target = "EEVEE"
    env = world_mod.read_environment(clean_scene)
    assert env.source["output"] == nodes.output.name
    np.testing.assert_allclose(env.color, 0.1, rtol=1e-6)


def test_missing_image_file_is_named(clean_scene, world_mod, core, tmp_path):
    path = tmp_path / "gone.exr"
    core.hdri.write_exr(path, test_image())
    build_world(clean_scene, load_image(path))
    os.remove(path)
    with pytest.raises(world_mod.WorldError, match=str(path)):
        world_mod.read_environment(clean_scene)
    with pytest.raises(world_mod.WorldError, match=str(path)):
        world_mod.world_lighting(clean_scene, 3)


# --------------------------------------------------------------------------
# Readers: packed, Blender pixels, fallback, colour spaces

def test_packed_exr_goes_through_blender_pixels(clean_scene, world_mod, core, tmp_path):
    img = test_image()
    path = tmp_path / "packed.exr"
    core.hdri.write_exr(path, img)
    image = load_image(path)
    image.pack()
    os.remove(path)
    build_world(clean_scene, image, texcoord=False)
    env = world_mod.read_environment(clean_scene)
    assert env.source["reader"] == "blender" and env.source["packed"] is True
    assert env.source["texture_coordinate"].startswith("unlinked")
    np.testing.assert_array_equal(env.rotation, np.eye(3))
    np.testing.assert_array_equal(env.image, img)
    assert env.key[0][0] == "packed"


def test_exr_blender_fallback_matches_openexr(clean_scene, world_mod, core, tmp_path, monkeypatch):
    img = test_image(seed=3)
    path = tmp_path / "both.exr"
    core.hdri.write_exr(path, img)
    build_world(clean_scene, load_image(path))
    a = world_mod.read_environment(clean_scene)
    monkeypatch.setattr(importlib.import_module(world_mod.__package__ + ".world_images"),
                        "exr_reader_available", lambda: False)
    b = world_mod.read_environment(clean_scene)
    assert (a.source["reader"], b.source["reader"]) == ("OpenEXR", "blender")
    np.testing.assert_array_equal(a.image, b.image)
    assert a.key != b.key


def test_exr_colour_space_converted_like_blender(clean_scene, world_mod, core, tmp_path,
                                                 monkeypatch):
    """An EXR tagged ACEScg: the OpenEXR path's matrix equals Blender's own conversion."""
    img = test_image(seed=4)
    path = tmp_path / "aces.exr"
    core.hdri.write_exr(path, img)
    image = load_image(path)
    image.colorspace_settings.name = "ACEScg"
    build_world(clean_scene, image)
    a = world_mod.read_environment(clean_scene)
    import mathutils
    if not hasattr(mathutils.Color, "from_acescg_to_scene_linear"):
        # Blender 4.2 has no ACEScg conversion in mathutils: Blender's loader reads it.
        assert a.source["reader"] == "blender" and a.source["colorspace"] == "ACEScg"
        assert not np.allclose(a.image, img, rtol=1e-2)
        return
    assert a.source["reader"] == "OpenEXR" and a.source["colorspace"] == "ACEScg"
    monkeypatch.setattr(importlib.import_module(world_mod.__package__ + ".world_images"),
                        "exr_reader_available", lambda: False)
    b = world_mod.read_environment(clean_scene)
    assert not np.allclose(a.image, img, rtol=1e-2)          # really converted
    np.testing.assert_allclose(a.image, b.image, rtol=2e-3, atol=1e-4)


def test_png_and_hdr_match_exr(clean_scene, world_mod, core, tmp_path):
    """Blender's pixels (bottom-up, byte sRGB code values) come out like the EXR."""
    H, W = 6, 10
    rng = np.random.default_rng(7)
    codes = rng.integers(0, 256, size=(H, W, 3)) / 255.0
    codes[0] = 1.0                                            # white top row
    codes[-1] = 0.0                                           # black bottom row
    linear = srgb_to_linear(codes).astype(np.float32)

    exr = tmp_path / "ref.exr"
    core.hdri.write_exr(exr, linear)
    build_world(clean_scene, load_image(exr), name="E")
    ref = world_mod.read_environment(clean_scene).image
    np.testing.assert_array_equal(ref, linear)

    # 8-bit sRGB PNG: Blender gives code/255 unconverted; the adapter linearises.
    png8 = tmp_path / "a8.png"
    write_png(png8, codes, bits=8)
    image8 = load_image(png8)
    assert not image8.is_float and image8.colorspace_settings.name == "sRGB"
    build_world(clean_scene, image8, name="P8")
    env8 = world_mod.read_environment(clean_scene)
    assert env8.source["reader"] == "blender"
    np.testing.assert_allclose(env8.image, ref, rtol=1e-5, atol=1e-6)

    # 8-bit Non-Color PNG: code values as they are.
    image8.colorspace_settings.name = "Non-Color"
    np.testing.assert_allclose(world_mod.read_environment(clean_scene).image, codes, atol=1e-6)

    # 16-bit PNG: a float image, which Blender itself linearises (OCIO) at load.
    png16 = tmp_path / "a16.png"
    write_png(png16, codes, bits=16)
    image16 = load_image(png16)
    assert image16.is_float
    build_world(clean_scene, image16, name="P16")
    np.testing.assert_allclose(world_mod.read_environment(clean_scene).image, ref,
                               rtol=2e-3, atol=2e-4)

    # Radiance .hdr (RGBE: about 1/256 of the brightest channel of each texel).
    hdr = tmp_path / "a.hdr"
    write_hdr(hdr, 3.0 * linear)
    build_world(clean_scene, load_image(hdr), name="H")
    envh = world_mod.read_environment(clean_scene)
    assert envh.source["reader"] == "blender"
    tol = 3.0 * linear.max(axis=2, keepdims=True) / 128 + 1e-6
    assert np.all(np.abs(envh.image - 3.0 * ref) <= tol)


def test_mirror_ball_recognised(clean_scene, world_mod, core, tmp_path):
    path = tmp_path / "ball.exr"
    core.hdri.write_exr(path, np.full((32, 32, 3), 0.5, np.float32))
    build_world(clean_scene, load_image(path), projection="MIRROR_BALL")
    env = world_mod.read_environment(clean_scene)
    assert env.projection == "MIRROR_BALL"
    c, info = world_mod.world_lighting(clean_scene, 3, dering="NONE")
    assert info["projection"] == "MIRROR_BALL"
    assert np.all(np.isfinite(c))
    assert c[0] == pytest.approx(np.full(3, 0.5 * math.sqrt(4 * math.pi)), rel=0.05)


# --------------------------------------------------------------------------
# Bad texels, cache

def test_nan_texels_counted_never_propagated(clean_scene, world_mod, core, tmp_path):
    img = test_image()
    img[2, 3, 0] = np.nan
    img[4, 5, :] = np.inf
    img[5, 1, 2] = -2.0
    path = tmp_path / "bad.exr"
    core.hdri.write_exr(path, img)
    build_world(clean_scene, load_image(path), euler=EULER)
    c, info = world_mod.world_lighting(clean_scene, 4, dering="AUTO")
    assert np.all(np.isfinite(c))
    assert info["sanitized"] == {"nan": 1, "posinf": 3, "neginf": 0, "negative": 1}
    env = world_mod.read_environment(clean_scene)
    assert np.all(np.isfinite(env.image)) and env.image.min() >= 0.0


def test_projection_cache(clean_scene, world_mod, core, tmp_path):
    path = tmp_path / "cache.exr"
    core.hdri.write_exr(path, test_image())
    _, nodes = build_world(clean_scene, load_image(path), euler=EULER)
    c1, i1 = world_mod.world_lighting(clean_scene, 3, dering="NONE")
    c2, i2 = world_mod.world_lighting(clean_scene, 3, dering="NONE")
    assert not i1["cache_hit"] and i2["cache_hit"]
    np.testing.assert_array_equal(c1, c2)
    assert i2["reader"] == "OpenEXR" and i2["resolution"] == [16, 8]
    assert i2["sanitized"] == i1["sanitized"]
    # Rotation and strength are applied after the cache: still a hit.
    nodes.mapping.inputs["Rotation"].default_value = (0.0, 0.0, 1.0)
    nodes.background.inputs["Strength"].default_value = 2.0
    c3, i3 = world_mod.world_lighting(clean_scene, 3, dering="NONE")
    assert i3["cache_hit"]
    np.testing.assert_allclose(c3[0], 2.0 * c1[0])
    # Another order, a disabled cache, a rewritten file: misses.
    assert not world_mod.world_lighting(clean_scene, 4, dering="NONE")[1]["cache_hit"]
    assert not world_mod.world_lighting(clean_scene, 3, dering="NONE", cache=False)[1]["cache_hit"]
    core.hdri.write_exr(path, 2.0 * test_image())
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    c4, i4 = world_mod.world_lighting(clean_scene, 3, dering="NONE")
    assert not i4["cache_hit"]
    np.testing.assert_allclose(c4[0], 2.0 * c3[0])
