"""Textured albedo, several materials per object and the irradiance attribute
(issue 15), against Cycles' own bakes and renders.

The albedo PRT reads per face corner (blender/materials.py, material_nodes.py)
is compared with a Cycles DIFFUSE bake of the COLOR pass alone to a CORNER
attribute: the albedo Cycles shades with, at each corner's UV."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from blender_helpers import module, modules, relit_colors, select_only, snapshot  # noqa: E402


@pytest.fixture(scope="module")
def M(ext):
    m = modules(ext, "materials", "material_nodes", "references", "storage", "job", "settings", "relight_job",
                "demo_scene", "core.error", "core.color_nodes")
    m.use_in_material = module(ext, "operators.use_in_material")
    m.ext = ext
    return m


@pytest.fixture
def scene(clean_scene):
    clean_scene.world = bpy.data.worlds.new("Black")
    return clean_scene


def rel(a, b, M):
    return M.error.rel_rmse(np.asarray(a), np.asarray(b))


def color_grid(size=128):
    img = bpy.data.images.new("Grid", size, size)
    img.generated_type = 'COLOR_GRID'
    return img


def random_image(name, w=24, h=16, float_buffer=False, seed=1, colorspace=None):
    img = bpy.data.images.new(name, w, h, float_buffer=float_buffer)
    if colorspace:
        img.colorspace_settings.name = colorspace        # (this regenerates the pixels: first)
    px = np.random.default_rng(seed).uniform(0.0, 1.0, (h, w, 4)).astype(np.float32)
    px[..., 3] = 1.0
    img.pixels.foreach_set(px.ravel())
    img.pack()
    return img


def material(name, shader="ShaderNodeBsdfDiffuse"):
    """A material of one shader (Diffuse: the albedo is exactly its Color);
    returns (material, tree, shader node, its colour input)."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        if n.bl_idname != "ShaderNodeOutputMaterial":
            nt.nodes.remove(n)
    out = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    sh = nt.nodes.new(shader)
    nt.links.new(sh.outputs[0], out.inputs["Surface"])
    return mat, nt, sh, sh.inputs["Base Color" if "Principled" in shader else "Color"]


def image_node(nt, image, interpolation='Linear', extension='REPEAT'):
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.interpolation = interpolation
    tex.extension = extension
    return tex


def suzanne(name="Suzanne", location=(0, 0, 0), smooth=False):
    bpy.ops.mesh.primitive_monkey_add(location=location)
    obj = bpy.context.object
    obj.name = name
    if smooth:
        bpy.ops.object.shade_smooth()
    return obj


def grid(name, location):
    """A 7 x 7 vertex grid; its UVs k/6 put no corner on a texel edge of the
    24 x 16 and 20 x 12 test images (there Cycles' float UV may fall either side)."""
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=6, y_subdivisions=6, size=1.0, location=location)
    obj = bpy.context.object
    obj.name = name
    return obj


def cycles_albedo(M, scene, objects, domain='CORNER'):
    return M.references.cycles_bake(scene, objects, samples=1, color_only=True, domain=domain)


def corner_albedo(M, obj):
    return M.materials.mesh_albedo(obj, obj.data)


def cycles_bake_points(obj):
    """Where Cycles' vertex-colour bake really shades each corner: the first
    triangle holding it, at the corner nudged towards the triangle's centre by
    max(max |P|, 1) 1e-4 (Cycles' bake_offset_towards_center, world space).
    Returns (triangle corner loops (L, 3), barycentric weights (L, 3))."""
    mesh = obj.data
    mesh.calc_loop_triangles()
    tris = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
    mesh.loop_triangles.foreach_get("loops", tris)
    tris = tris.reshape(-1, 3)
    first = np.full(len(mesh.loops), -1)
    for t in range(len(tris) - 1, -1, -1):
        first[tris[t]] = t
    co = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    mw = np.array(obj.matrix_world)
    co = co.reshape(-1, 3) @ mw[:3, :3].T + mw[:3, 3]
    cv = np.empty(len(mesh.loops), dtype=np.int64)
    mesh.loops.foreach_get("vertex_index", cv)
    loops = tris[first]
    verts = co[cv[loops]]                                      # (L, 3 corners, 3)
    own = (loops == np.arange(len(mesh.loops))[:, None])
    p = verts[own]
    to_c = verts.mean(axis=1) - p
    d = np.linalg.norm(to_c, axis=1, keepdims=True)
    q = p + to_c / d * np.minimum(d, np.maximum(np.abs(p).max(axis=1, keepdims=True), 1.0) * 1e-4)
    a, b, c = verts[:, 0], verts[:, 1], verts[:, 2]
    v1, v2, vp = b - a, c - a, q - a
    d11, d12, d22 = (v1 * v1).sum(1), (v1 * v2).sum(1), (v2 * v2).sum(1)
    dp1, dp2 = (vp * v1).sum(1), (vp * v2).sum(1)
    den = d11 * d22 - d12 * d12
    wb, wc = (d22 * dp1 - d12 * dp2) / den, (d11 * dp2 - d12 * dp1) / den
    return loops, np.stack([1.0 - wb - wc, wb, wc], axis=1)


def bake_points_albedo(M, obj):
    """PRT's albedo evaluated at Cycles' bake points (cycles_bake_points) instead
    of the corners: the node maths compared with Cycles without the offset."""
    loops, weights = cycles_bake_points(obj)
    mesh = obj.data
    nodes = M.material_nodes

    class Nudged(nodes.Points):
        def uv(self, name, node):
            layer = mesh.uv_layers.get(name) if name else next(l for l in mesh.uv_layers if l.active_render)
            buf = np.empty(len(mesh.loops) * 2, dtype=np.float32)
            layer.data.foreach_get("uv", buf)
            uv = buf.reshape(-1, 2).astype(np.float64)
            return np.einsum("lk,lkc->lc", weights, uv[loops])[self.corners]

    mat = obj.material_slots[0].material
    node, socket, weight, _ = M.materials.albedo_source(mat)
    # negative channels are 0, as a BSDF's colour in Cycles and in mesh_albedo
    return np.maximum(nodes.evaluate(socket, Nudged(mesh, np.arange(len(mesh.loops)))), 0.0) * weight


def assert_match_at_bake_points(M, scene, objs, label="", tol=1e-3):
    """PRT's albedo at Cycles' bake points against Cycles' COLOR pass, per object."""
    ref = cycles_albedo(M, scene, objs)
    errs = {o.name: rel(bake_points_albedo(M, o), ref[o.name], M) for o in objs}
    print(label, {k: f"{v:.1e}" for k, v in errs.items()})
    assert max(errs.values()) < tol, errs
    return ref


# --- the albedo per corner against Cycles -------------------------------------------------

def test_image_texture_albedo_matches_cycles_per_corner_and_vertex(M, scene):
    obj = suzanne()
    mat, nt, bsdf, base = material("Grid", "ShaderNodeBsdfPrincipled")
    nt.links.new(image_node(nt, color_grid()).outputs["Color"], base)
    obj.data.materials.append(mat)
    alb = corner_albedo(M, obj)
    ref = cycles_albedo(M, scene, [obj])[obj.name]
    err = rel(alb.corner, ref, M)
    print(f"image texture, per corner: rel_rmse {err:.4f}, mean albedo {ref.mean():.4f}")
    assert err < 0.01
    assert 0.1 < ref.mean() < 0.2                         # a colour grid: FIELD_NOTES' ~0.15
    assert alb.warnings == [] and alb.varies_within_vertices       # UV seams
    point = cycles_albedo(M, scene, [obj], domain='POINT')[obj.name]
    assert rel(alb.point, point, M) < 0.01
    white = M.materials.material_albedo(mat)[0]          # what the bake read before issue 15
    assert rel(np.broadcast_to(white, ref.shape), ref, M) > 1.0


def test_uv_map_mapping_and_colour_node_chain_match_cycles(M, scene):
    obj = suzanne()
    second = obj.data.uv_layers.new(name="Second")
    uv = np.empty(len(obj.data.loops) * 2, dtype=np.float32)
    second.data.foreach_get("uv", uv)
    second.data.foreach_set("uv", uv * 0.6 + 0.3)
    mat, nt, _, color = material("Chain")
    uvn = nt.nodes.new("ShaderNodeUVMap")
    uvn.uv_map = "Second"
    mp = nt.nodes.new("ShaderNodeMapping")
    mp.inputs["Location"].default_value = (0.1, -0.2, 0.0)
    mp.inputs["Rotation"].default_value = (0.0, 0.0, 0.4)
    mp.inputs["Scale"].default_value = (1.7, 1.2, 1.0)
    tex = image_node(nt, color_grid(64), 'Cubic', 'MIRROR')
    nt.links.new(uvn.outputs["UV"], mp.inputs["Vector"])
    nt.links.new(mp.outputs["Vector"], tex.inputs["Vector"])
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.interpolation = 'EASE'
    ramp.color_ramp.elements[0].color = (0.1, 0.3, 0.8, 1.0)
    ramp.color_ramp.elements[1].color = (1.0, 0.9, 0.2, 1.0)
    ramp.color_ramp.elements.new(0.4).color = (0.9, 0.1, 0.1, 1.0)
    nt.links.new(tex.outputs["Color"], ramp.inputs["Fac"])          # colour -> float: luminance
    mix = nt.nodes.new("ShaderNodeMix")
    mix.data_type, mix.blend_type = 'RGBA', 'OVERLAY'
    mix.inputs["Factor"].default_value = 0.7
    sock = {s.identifier: s for s in mix.inputs}
    nt.links.new(ramp.outputs["Color"], sock["A_Color"])
    nt.links.new(tex.outputs["Color"], sock["B_Color"])
    hsv = nt.nodes.new("ShaderNodeHueSaturation")
    hsv.inputs["Hue"].default_value, hsv.inputs["Saturation"].default_value = 0.6, 1.3
    nt.links.new(next(o for o in mix.outputs if o.identifier == "Result_Color"), hsv.inputs["Color"])
    curves = nt.nodes.new("ShaderNodeRGBCurve")
    curves.mapping.curves[3].points.new(0.3, 0.6)
    curves.mapping.curves[0].points.new(0.5, 0.3)
    curves.mapping.update()
    nt.links.new(hsv.outputs["Color"], curves.inputs["Color"])
    bc = nt.nodes.new("ShaderNodeBrightContrast")
    bc.inputs["Bright"].default_value, bc.inputs["Contrast"].default_value = 0.05, 0.2
    nt.links.new(curves.outputs["Color"], bc.inputs["Color"])
    gamma = nt.nodes.new("ShaderNodeGamma")
    gamma.inputs["Gamma"].default_value = 1.4
    nt.links.new(bc.outputs["Color"], gamma.inputs["Color"])
    inv = nt.nodes.new("ShaderNodeInvert")
    inv.inputs["Fac"].default_value = 0.2
    nt.links.new(gamma.outputs["Color"], inv.inputs["Color"])
    reroute = nt.nodes.new("NodeReroute")
    nt.links.new(inv.outputs["Color"], reroute.inputs[0])
    nt.links.new(reroute.outputs[0], color)
    obj.data.materials.append(mat)
    alb = corner_albedo(M, obj)
    ref = cycles_albedo(M, scene, [obj])[obj.name]
    err, exact = rel(alb.corner, ref, M), rel(bake_points_albedo(M, obj), ref, M)
    print(f"UV Map > Mapping > Image (cubic, mirror) > ramp/mix/HSV/curves/BC/gamma/invert: {err:.4f} "
          f"at the corners, {exact:.2e} at Cycles' bake points")
    assert alb.warnings == []
    assert err < 0.01 and exact < 1e-3


def test_every_blend_mode_matches_cycles(M, scene):
    a, b = random_image("A", seed=2), random_image("B", 20, 12, seed=3)
    objs = []
    modes = list(M.color_nodes.BLENDS)
    for k, mode in enumerate(modes + ["LEGACY_MULTIPLY", "LEGACY_DODGE"]):
        obj = grid(f"Mix {mode}", (1.2 * (k % 8), 1.2 * (k // 8), 0.0))
        mat, nt, _, color = material(f"Mix {mode}")
        ta, tb = image_node(nt, a), image_node(nt, b)
        fac = 0.3 + 0.05 * k
        if mode.startswith("LEGACY"):
            mix = nt.nodes.new("ShaderNodeMixRGB")
            mix.blend_type = mode.split("_", 1)[1]
            mix.inputs["Fac"].default_value = fac
            nt.links.new(ta.outputs["Color"], mix.inputs["Color1"])
            nt.links.new(tb.outputs["Color"], mix.inputs["Color2"])
            nt.links.new(mix.outputs["Color"], color)
        else:
            mix = nt.nodes.new("ShaderNodeMix")
            mix.data_type, mix.blend_type = 'RGBA', mode
            sock = {s.identifier: s for s in mix.inputs}
            sock["Factor_Float"].default_value = fac
            nt.links.new(ta.outputs["Color"], sock["A_Color"])
            nt.links.new(tb.outputs["Color"], sock["B_Color"])
            nt.links.new(next(o for o in mix.outputs if o.identifier == "Result_Color"), color)
        obj.data.materials.append(mat)
        objs.append(obj)
    assert_match_at_bake_points(M, scene, objs)


@pytest.mark.parametrize("interpolation", ['Linear', 'Closest', 'Cubic'])
def test_interpolation_extension_and_colour_spaces_match_cycles(M, scene, interpolation):
    images = [random_image("sRGB bytes", seed=4), random_image("Float", 16, 20, float_buffer=True, seed=5),
              random_image("Non-Color", seed=6, colorspace="Non-Color")]
    objs = []
    for i, img in enumerate(images):
        for j, ext_mode in enumerate(('REPEAT', 'EXTEND', 'CLIP', 'MIRROR')):
            obj = grid(f"{img.name} {ext_mode}", (1.2 * j, 1.2 * i, 0.0))
            mat, nt, _, color = material(f"{img.name} {ext_mode} {interpolation}")
            mp = nt.nodes.new("ShaderNodeMapping")
            # no corner lands on a texel edge (Cycles' float UV may fall either side of it)
            mp.inputs["Scale"].default_value = (1.7713, 1.6219, 1.0)
            mp.inputs["Location"].default_value = (-0.3137, -0.2871, 0.0)
            coord = nt.nodes.new("ShaderNodeTexCoord")
            tex = image_node(nt, img, interpolation, ext_mode)
            nt.links.new(coord.outputs["UV"], mp.inputs["Vector"])
            nt.links.new(mp.outputs["Vector"], tex.inputs["Vector"])
            nt.links.new(tex.outputs["Color"], color)
            obj.data.materials.append(mat)
            objs.append(obj)
    assert_match_at_bake_points(M, scene, objs, interpolation)


def test_image_alpha_matches_cycles(M, scene):
    """A Straight 8-bit image with alpha: its Color premultiplied where Cycles
    premultiplies (Alpha unlinked), un-premultiplied where the Alpha output is
    used, and the Alpha output itself."""
    img = bpy.data.images.new("Alpha", 24, 16, alpha=True)
    rng = np.random.default_rng(8)
    px = rng.uniform(0.0, 1.0, (16, 24, 4)).astype(np.float32)
    px[..., 3] = rng.uniform(0.2, 1.0, (16, 24))
    img.pixels.foreach_set(px.ravel())
    img.pack()
    img.alpha_mode = 'STRAIGHT'
    objs = []
    for k, how in enumerate(("color", "alpha as factor", "alpha")):
        obj = grid(f"Alpha {how}", (1.2 * k, 0.0, 0.0))
        mat, nt, _, color = material(f"Alpha {how}")
        tex = image_node(nt, img)
        if how == "color":
            nt.links.new(tex.outputs["Color"], color)
        elif how == "alpha":
            nt.links.new(tex.outputs["Alpha"], color)
        else:
            mix = nt.nodes.new("ShaderNodeMixRGB")
            mix.inputs["Color1"].default_value = (0.9, 0.1, 0.1, 1.0)
            nt.links.new(tex.outputs["Alpha"], mix.inputs["Fac"])
            nt.links.new(tex.outputs["Color"], mix.inputs["Color2"])
            nt.links.new(mix.outputs["Color"], color)
        obj.data.materials.append(mat)
        objs.append(obj)
    ref = assert_match_at_bake_points(M, scene, objs)
    # the two Color outputs differ: premultiplied, and not
    colour = bake_points_albedo(M, objs[0])
    assert rel(colour, ref[objs[1].name], M) > 0.1


def test_several_materials_each_face_its_own(M, scene):
    bpy.ops.mesh.primitive_cube_add()
    cube = bpy.context.object
    red, _, _, _ = material("Red")
    red.node_tree.nodes["Diffuse BSDF"].inputs["Color"].default_value = (0.8, 0.1, 0.05, 1.0)
    data_mat, _, _, _ = material("Data")
    textured, nt, _, color = material("Textured", "ShaderNodeBsdfPrincipled")
    nt.links.new(image_node(nt, color_grid(32)).outputs["Color"], color)
    cube.data.materials.append(red)
    cube.data.materials.append(data_mat)
    cube.material_slots[1].link = 'OBJECT'                  # the object's own material wins
    cube.material_slots[1].material = textured
    index = np.array([0, 1, 0, 1, 1, 0], dtype=np.int32)
    cube.data.polygons.foreach_set("material_index", index)
    alb = corner_albedo(M, cube)
    ref = cycles_albedo(M, scene, [cube])[cube.name]
    err = rel(alb.corner, ref, M)
    print(f"two materials (one linked to the object), per corner: {err:.4f}")
    assert err < 0.01
    corner_face = np.repeat(np.arange(6), 4)
    np.testing.assert_allclose(alb.corner[index[corner_face] == 0], [[0.8, 0.1, 0.05]] * 12, atol=1e-7)
    assert alb.varies_within_vertices                        # every cube vertex touches both
    assert rel(alb.point, cycles_albedo(M, scene, [cube], domain='POINT')[cube.name], M) < 0.01


def test_unsupported_node_is_warned_about_by_name(M, scene, monkeypatch):
    obj = grid("Noisy", (0, 0, 0))
    mat, nt, bsdf, base = material("Noisy", "ShaderNodeBsdfPrincipled")
    base.default_value = (0.2, 0.4, 0.6, 1.0)
    noise = nt.nodes.new("ShaderNodeTexNoise")
    noise.name = "My Noise"
    mix = nt.nodes.new("ShaderNodeMixRGB")
    nt.links.new(noise.outputs["Color"], mix.inputs["Color1"])
    nt.links.new(mix.outputs["Color"], base)
    obj.data.materials.append(mat)
    alb = corner_albedo(M, obj)
    assert len(alb.warnings) == 1 and "'My Noise'" in alb.warnings[0] and "'Noisy'" in alb.warnings[0]
    weight = M.materials.principled_albedo(bsdf)[0] / np.array([0.2, 0.4, 0.6])
    np.testing.assert_allclose(alb.corner, np.broadcast_to([0.2, 0.4, 0.6] * weight, alb.corner.shape))
    select_only(bpy.context, [obj])
    rep = M.job.BakeJob(bpy.context, [obj], M.settings.BakeSettings(mode='UNSHADOWED', order=2)).run()
    assert any("'My Noise'" in w for w in rep["warnings"]), rep["warnings"]
    rep = M.relight_job.relight_objects(scene, [obj])
    assert any("'My Noise'" in w for w in rep["warnings"]), rep["warnings"]
    # a node that fails in an unexpected way is a warning too, not a failed bake
    nt.links.new(image_node(nt, color_grid(16)).outputs["Color"], mix.inputs["Color1"])

    def broken(*args, **kwargs):
        raise ValueError("simulated")
    monkeypatch.setattr(M.material_nodes.color_nodes, "mix", broken)
    alb = corner_albedo(M, obj)
    assert len(alb.warnings) == 1 and "ValueError: simulated" in alb.warnings[0]
    np.testing.assert_allclose(alb.corner, np.broadcast_to([0.2, 0.4, 0.6] * weight, alb.corner.shape))


# --- the relit colours and the irradiance -------------------------------------------------

def textured_suzanne_scene(M, scene, smooth):
    M.demo_scene.make_world(scene, M.demo_scene.bundled_hdri("forest"), rotation=(0.0, 0.0, 0.6))
    obj = suzanne(smooth=smooth)
    mat, nt, bsdf, base = material("Grid", "ShaderNodeBsdfPrincipled")
    nt.links.new(image_node(nt, color_grid()).outputs["Color"], base)
    obj.data.materials.append(mat)
    select_only(bpy.context, [obj])
    return obj


def test_textured_suzanne_relit_against_cycles_per_corner(M, scene, smooth=True):
    """Acceptance (issue 15): prt_relit within 15% of Cycles DIFFUSE DIRECT+COLOR per
    corner (smooth-shaded Suzanne: a flat-shaded one also needs the per-corner
    normals of the geometry part of issue 15)."""
    obj = textured_suzanne_scene(M, scene, smooth)
    rep = M.job.BakeJob(bpy.context, [obj], M.settings.BakeSettings(order=5, rays=128)).run()
    mesh = obj.data
    # (attribute handles go stale when the reference bake adds its own: keep plain values)
    domain = mesh.color_attributes[M.storage.RELIT].domain
    assert mesh.color_attributes[M.storage.IRRADIANCE].domain == domain
    relit = relit_colors(mesh)
    irr = relit_colors(mesh, M.storage.IRRADIANCE)
    ref = M.references.cycles_bake(scene, [obj], samples=64, with_color=True, domain='CORNER')[obj.name]
    alb = corner_albedo(M, obj)
    if domain == 'POINT':
        relit, irr = relit[alb.corner_vert], irr[alb.corner_vert]
    err = rel(relit, ref, M)
    untextured = M.references.cycles_bake(scene, [obj], samples=64, with_color=False, domain='CORNER')[obj.name]
    white = rel(irr * M.materials.principled_default() / 0.8, ref, M)     # the texture read as white
    print(f"{'smooth' if smooth else 'flat'} Suzanne, textured: prt_relit {err:.4f} vs Cycles per corner "
          f"(domain {domain}); read as white: {white:.3f}; "
          f"irradiance vs Cycles DIRECT: {rel(irr, untextured, M):.4f}; warnings {rep['warnings']}")
    assert err < 0.15
    np.testing.assert_allclose(relit, irr * alb.corner, rtol=2e-6, atol=1e-7)


def test_irradiance_follows_relight_and_clear_removes_it(M, scene):
    obj = textured_suzanne_scene(M, scene, smooth=True)
    mesh = obj.data
    M.job.BakeJob(bpy.context, [obj], M.settings.BakeSettings(mode='UNSHADOWED', order=3)).run()
    before = relit_colors(mesh, M.storage.IRRADIANCE)
    bg = next(n for n in scene.world.node_tree.nodes if n.type == 'BACKGROUND')
    bg.inputs["Strength"].default_value = 2.0
    M.relight_job.relight_objects(scene, [obj])
    np.testing.assert_allclose(relit_colors(mesh, M.storage.IRRADIANCE), 2.0 * before, rtol=1e-5)
    alb = corner_albedo(M, obj)
    np.testing.assert_allclose(relit_colors(mesh), relit_colors(mesh, M.storage.IRRADIANCE) * alb.corner,
                               rtol=2e-6, atol=1e-7)
    live = module(M.ext, "live")                       # a live relight writes both too
    bg.inputs["Strength"].default_value = 0.5
    live.relight_scene(scene, force=True)
    np.testing.assert_allclose(relit_colors(mesh, M.storage.IRRADIANCE), 0.5 * before, rtol=1e-5)
    np.testing.assert_allclose(relit_colors(mesh), 0.5 * before * alb.corner, rtol=2e-5, atol=1e-7)
    M.storage.clear(mesh)
    assert M.storage.IRRADIANCE not in mesh.color_attributes and M.storage.RELIT not in mesh.color_attributes


def test_nothing_is_half_written_when_a_write_fails(M, scene, monkeypatch):
    obj = textured_suzanne_scene(M, scene, smooth=True)
    mesh = obj.data
    M.job.BakeJob(bpy.context, [obj], M.settings.BakeSettings(mode='UNSHADOWED', order=3)).run()
    before = snapshot(mesh)
    real = M.storage._rgba
    calls = {"n": 0}

    def failing(values, alpha=0.0):
        calls["n"] += 1
        if calls["n"] == 2:                      # the irradiance, after the relit colours
            raise MemoryError("simulated")
        return real(values, alpha)
    monkeypatch.setattr(M.storage, "_rgba", failing)
    bg = next(n for n in scene.world.node_tree.nodes if n.type == 'BACKGROUND')
    bg.inputs["Strength"].default_value = 3.0
    with pytest.raises(MemoryError):
        M.relight_job.relight_objects(scene, [obj])
    assert snapshot(mesh) == before
    calls["n"] = 0
    with pytest.raises(MemoryError):
        M.job.BakeJob(bpy.context, [obj], M.settings.BakeSettings(mode='UNSHADOWED', order=4,
                                                                        skip_unchanged=False)).run()
    assert snapshot(mesh) == before
    monkeypatch.undo()
    with pytest.raises(M.storage.StorageError):
        M.storage.write_relit(mesh, np.zeros((len(mesh.vertices), 3)), np.full((len(mesh.vertices), 3), np.nan))
    assert snapshot(mesh) == before


# --- Use in material renders the texture ----------------------------------------------------

def render(scene, path):
    r = scene.render
    r.engine = 'CYCLES'
    scene.cycles.samples = 32
    scene.cycles.use_denoising = False
    scene.cycles.device = 'CPU'
    scene.cycles.max_bounces = 0                 # direct light only, as the bake
    r.resolution_x = r.resolution_y = 48
    r.film_transparent = True
    r.image_settings.file_format = 'OPEN_EXR'
    r.image_settings.color_depth = '32'
    r.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(path))
    px = np.empty(len(img.pixels), dtype=np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(-1, 4)


def test_use_in_material_renders_the_texture_prt_lit(M, scene, tmp_path):
    obj = textured_suzanne_scene(M, scene, smooth=True)
    bsdf = next(n for n in obj.data.materials[0].node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
    bsdf.inputs["Specular IOR Level"].default_value = 0.0          # a diffuse-only render to compare with
    bpy.ops.object.camera_add(location=(0.0, -4.0, 0.0), rotation=(np.pi / 2, 0.0, 0.0))
    scene.camera = bpy.context.object
    scene.camera.data.lens = 70
    select_only(bpy.context, [obj])
    bpy.ops.prt.bake(mode='SHADOWED', order=5, rays=128)
    truth = render(scene, tmp_path / "material.exr")          # the textured material lit by the world
    bpy.ops.prt.use_in_material()
    nodes = obj.data.materials[0].node_tree.nodes
    assert nodes[M.use_in_material.ATTRIBUTE_NODE].layer_name == M.storage.IRRADIANCE
    prt = render(scene, tmp_path / "prt.exr")
    inside = (truth[:, 3] > 0.999) & (prt[:, 3] > 0.999)
    assert inside.sum() > 300
    err = rel(prt[inside, :3], truth[inside, :3], M)
    # the same PRT lighting without the texture (the irradiance alone, grey albedo) for contrast
    flat = prt[inside, :3].mean(axis=1, keepdims=True)
    detail_truth = truth[inside, :3] / np.maximum(truth[inside, :3].mean(axis=1, keepdims=True), 1e-6)
    detail_prt = prt[inside, :3] / np.maximum(flat, 1e-6)
    corr = np.corrcoef(detail_truth.ravel(), detail_prt.ravel())[0, 1]
    print(f"Use in material render vs the material's own Cycles render: rel_rmse {err:.4f}, "
          f"correlation of the texture's colour pattern {corr:.3f} over {inside.sum()} pixels")
    assert err < 0.2
    assert corr > 0.9
    bpy.ops.prt.use_in_material(remove=True)
    assert not any(n.name.startswith(M.use_in_material.PREFIX) for n in nodes)


def test_use_in_material_wiring_plain_textured_and_older_bakes(M, scene):
    """An untextured material keeps the prt_relit wiring; a textured one gets
    prt_irradiance x its chain, unless the bake predates prt_irradiance."""
    obj = textured_suzanne_scene(M, scene, smooth=True)
    plain, _, _, _ = material("Plain")
    obj.data.materials.append(plain)
    bpy.ops.prt.bake(mode='UNSHADOWED', order=3)
    mesh = obj.data
    mesh.color_attributes.remove(mesh.color_attributes[M.storage.IRRADIANCE])     # as an older bake
    bpy.ops.prt.use_in_material()
    attr_node = M.use_in_material.ATTRIBUTE_NODE
    textured_tree = obj.material_slots[0].material.node_tree
    assert textured_tree.nodes[attr_node].layer_name == M.storage.RELIT
    assert M.use_in_material.MULTIPLY_NODE not in textured_tree.nodes
    bpy.ops.prt.use_in_material(remove=True)
    bpy.ops.prt.relight()
    bpy.ops.prt.use_in_material()
    assert textured_tree.nodes[attr_node].layer_name == M.storage.IRRADIANCE
    mul = textured_tree.nodes[M.use_in_material.MULTIPLY_NODE]
    assert mul.blend_type == 'MULTIPLY' and mul.inputs[0].default_value == 1.0
    bsdf = next(n for n in textured_tree.nodes if n.type == 'BSDF_PRINCIPLED')
    chain = bsdf.inputs["Base Color"].links[0].from_socket
    assert any(lk.from_socket == chain for lk in textured_tree.links if lk.to_node == mul)
    emit = textured_tree.nodes[M.use_in_material.EMISSION_NODE]
    assert emit.inputs["Strength"].default_value == pytest.approx(M.materials.principled_default()[0] / 0.8)
    plain_tree = plain.node_tree
    assert plain_tree.nodes[attr_node].layer_name == M.storage.RELIT
    assert M.use_in_material.MULTIPLY_NODE not in plain_tree.nodes
    bpy.ops.prt.use_in_material()                      # again: nothing changes
    assert len([n for n in textured_tree.nodes if n.name.startswith(M.use_in_material.PREFIX)]) == 4
