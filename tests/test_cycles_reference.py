"""PRT against independent references: Cycles DIFFUSE vertex bakes and the
brute-force per-texel integral of evaluation/references.py.

Every error is core.error.rel_rmse.  The figures in the comments were measured
on the 2-core development machine with bpy 5.3.1 (they are deterministic: fixed
Cycles and PRT seeds); tolerances leave room for Cycles' own noise, which is
about 2% at 64 spp, 1.3% at 128, 0.9% at 256, 0.6% at 512 and 0.4% at 1024
on these scenes (measured against 2048 spp), and for the geometry floor of FIELD_NOTES ("What
'correct' can mean against Cycles").

Scenes: a smooth UV sphere 24x12 (266 vertices) and Suzanne (no subdivision,
507 vertices) 0.55 over a 16x16 grid plane of size 4 (289 vertices), under
Blender's bundled forest HDRI (1024x512) turned 0.6 rad about Z, or a constant
world.  Cycles bakes are cached per module (the scenes are rebuilt the same way
in every test).
"""
import numpy as np
import pytest

from blender_helpers import (constant_world, ensure_node_tree, module, relit_colors, select_only, snapshot,
                             uv_sphere)

bpy = pytest.importorskip("bpy")

SPHERE_SPP = 1024
SHADOW_SPP = 512
FOREST_ROTATION = (0.0, 0.0, 0.6)
ALBEDO = (0.8, 0.35, 0.1)

_CYCLES = {}        # (scene key, what) -> Cycles bake


@pytest.fixture(scope="module")
def refs(ext):
    return module(ext, "references")


@pytest.fixture(scope="module")
def demo(ext):
    return module(ext, "demo_scene")


@pytest.fixture(scope="module")
def rel_rmse(ext):
    return module(ext, "core.error").rel_rmse


@pytest.fixture
def scene(ext):
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


def cached(key, fn):
    if key not in _CYCLES:
        _CYCLES[key] = fn()
    return _CYCLES[key]


# --------------------------------------------------------------------------
# scenes

def forest(scene, demo):
    return demo.make_world(scene, demo.bundled_hdri("forest"), rotation=FOREST_ROTATION)


def principled(obj):
    return next(n for n in obj.data.materials[0].node_tree.nodes if n.type == 'BSDF_PRINCIPLED')


def no_specular(obj):
    """Albedo exactly 1 for a white Principled (no specular layer), so that PRT's
    relit colours compare with Cycles' DIRECT-only bakes, which exclude albedo."""
    principled(obj).inputs["Specular IOR Level"].default_value = 0.0
    return obj


def white_sphere(scene, demo):
    forest(scene, demo)
    return no_specular(uv_sphere(color=(1.0, 1.0, 1.0)))


def colored_sphere(scene, demo, world=True):
    """Principled with Specular IOR Level 0: its diffuse albedo is exactly the
    Base Color (measured: Cycles COLOR / DIRECT = Base Color x 1.0000002); the
    default specular layer takes about 4% off (see the xfail test below)."""
    if world:
        forest(scene, demo)
    obj = uv_sphere(color=ALBEDO)
    principled(obj).inputs["Specular IOR Level"].default_value = 0.0
    return obj


def suzanne_over_plane(scene, demo, world=True):
    if world:
        forest(scene, demo)
    suz, plane = demo.suzanne_over_plane(suzanne_color=(1.0, 1.0, 1.0), ground_color=(1.0, 1.0, 1.0))
    return no_specular(suz), no_specular(plane)


def prt(objects, mode, order, rays=256, dering='AUTO'):
    select_only(bpy.context, list(objects))
    bpy.ops.prt.bake(mode=mode, order=order, rays=rays, dering=dering)
    return {o.name: relit_colors(o.data) for o in objects}


def sphere_cycles(scene, refs, obj):
    return cached(("white sphere", "DIRECT"),
                  lambda: refs.cycles_bake(scene, [obj], samples=SPHERE_SPP)[obj.name])


def shadow_cycles(scene, refs, suz, plane):
    return cached(("suzanne over plane", "DIRECT"),
                  lambda: refs.cycles_bake(scene, [plane, suz], samples=SHADOW_SPP))


# --------------------------------------------------------------------------
# unshadowed and albedo

@pytest.mark.slow
@pytest.mark.parametrize("order, tol", [
    # Measured against 1024 spp: order 3 2.45%, order 5 1.16% (1.18% at 512
    # spp); against the exact integral 2.41% and 1.07%: the rest is Cycles
    # noise (~0.4% at 1024 spp) added in quadrature.
    (3, 0.03),
    (5, 0.015),
])
def test_unshadowed_sphere_against_cycles_direct(scene, demo, refs, rel_rmse, order, tol):
    obj = white_sphere(scene, demo)
    cycles = sphere_cycles(scene, refs, obj)
    err = rel_rmse(prt([obj], 'UNSHADOWED', order)["Sphere"], cycles)
    print(f"sphere/forest unshadowed order {order} vs Cycles {SPHERE_SPP} spp: {err:.4f}")
    assert err < tol


@pytest.mark.slow
def test_direct_color_includes_the_albedo(scene, demo, refs, rel_rmse):
    obj = colored_sphere(scene, demo)
    color = cached(("colored sphere", "DIRECT+COLOR"),
                   lambda: refs.cycles_bake(scene, [obj], samples=SPHERE_SPP, with_color=True)["Sphere"])
    direct = cached(("colored sphere", "DIRECT"),
                    lambda: refs.cycles_bake(scene, [obj], samples=SPHERE_SPP)["Sphere"])
    relit = prt([obj], 'UNSHADOWED', 5)["Sphere"]
    exact = refs.exact_reference(scene, [obj], with_color=True)["Sphere"]
    err, err_exact = rel_rmse(relit, color), rel_rmse(exact, color)
    # per channel: the albedo is in both, channel by channel
    ratio = color.mean(axis=0) / relit.mean(axis=0)
    print(f"coloured sphere/forest order 5 vs Cycles DIRECT+COLOR {SPHERE_SPP} spp: {err:.4f}; "
          f"exact {err_exact:.4f}; channel ratios {ratio}")
    # Measured: PRT 1.37%, exact 0.42%, channel ratios within 0.1% of 1.
    assert err < 0.02
    assert err_exact < 0.012
    np.testing.assert_allclose(ratio, 1.0, atol=0.01)
    # Same seed and samples, so the same paths: COLOR is DIRECT x albedo exactly
    # (measured to 2e-7), and DIRECT alone has no albedo in it.
    np.testing.assert_allclose(color / direct, np.broadcast_to(ALBEDO, color.shape), rtol=1e-4)


def _diffuse_bsdf(obj):
    mat = bpy.data.materials.new("DiffuseBSDF")
    nt = ensure_node_tree(mat)
    nt.nodes.clear()
    d = nt.nodes.new("ShaderNodeBsdfDiffuse")
    d.inputs["Color"].default_value = (*ALBEDO, 1.0)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(d.outputs["BSDF"], out.inputs["Surface"])
    obj.data.materials[0] = mat


@pytest.mark.parametrize("material", [
    # Measured Cycles DIFFUSE COLOR: Base Color x 0.9626 for the default Principled
    # (the specular layer's share, see core.microfacet), 0.770 for an empty slot
    # (Cycles' default surface), the Color of a Diffuse BSDF.
    "default principled", "empty slot", "diffuse bsdf", "rough principled",
    "principled no specular",
])
def test_albedo_matches_cycles_diffuse_color(scene, refs, rel_rmse, material):
    """Constant world 1, flat-shaded sphere: Cycles DIRECT is exactly 1, so DIRECT+COLOR
    is the diffuse albedo Cycles uses; PRT's relit colour is its albedo."""
    constant_world(scene, (1.0, 1.0, 1.0))
    obj = uv_sphere(color=ALBEDO)
    bpy.ops.object.shade_flat()
    if material == "empty slot":
        obj.data.materials[0] = None
    elif material == "diffuse bsdf":
        _diffuse_bsdf(obj)
    elif material == "rough principled":
        principled(obj).inputs["Roughness"].default_value = 1.0
    elif material == "principled no specular":
        principled(obj).inputs["Specular IOR Level"].default_value = 0.0
    # flat: PRT stores per face corner (docs/meshes.md), so Cycles bakes per corner too
    color = refs.cycles_bake(scene, [obj], samples=16, with_color=True, domain='CORNER')["Sphere"]
    relit = prt([obj], 'UNSHADOWED', 3)["Sphere"]
    err = rel_rmse(relit, color)
    print(f"{material}: PRT vs Cycles DIRECT+COLOR {err:.4f}")
    assert err < 0.005


# --------------------------------------------------------------------------
# shadows

@pytest.mark.slow
def test_shadowed_plane_under_suzanne_against_cycles(scene, demo, refs, rel_rmse):
    suz, plane = suzanne_over_plane(scene, demo)
    cycles = shadow_cycles(scene, refs, suz, plane)
    shadowed = prt([plane, suz], 'SHADOWED', 5, rays=256)
    unshadowed = prt([plane, suz], 'UNSHADOWED', 5)
    e = {(n, m): rel_rmse(r[n], cycles[n]) for m, r in (("shadowed", shadowed), ("unshadowed", unshadowed))
         for n in ("Ground", "Suzanne")}
    print("order 5, 256 rays, vs Cycles", SHADOW_SPP, "spp:", {k: round(v, 4) for k, v in e.items()})
    # Measured: Ground 2.8% shadowed against 11.7% unshadowed; Suzanne 8.1%
    # (FIELD_NOTES: ~7% on Suzanne subdivided once; without subdivision its
    # creases put the exact integral itself 6.3% off Cycles) against 67%.
    assert e["Ground", "shadowed"] < 0.05
    assert e["Suzanne", "shadowed"] < 0.11
    assert e["Ground", "shadowed"] < 0.5 * e["Ground", "unshadowed"]
    assert e["Suzanne", "shadowed"] < 0.25 * e["Suzanne", "unshadowed"]
    # The shadow is where Suzanne is: under her the plane is darker than at its rim.
    co = np.array([v.co[:] for v in plane.data.vertices])
    under = np.hypot(co[:, 0], co[:, 1]) < 0.4
    rim = np.abs(co[:, :2]).max(axis=1) > 1.8
    for colors in (shadowed["Ground"], cycles["Ground"]):
        assert colors[under].mean() < 0.7 * colors[rim].mean()


# --------------------------------------------------------------------------
# the exact reference

@pytest.mark.slow
def test_exact_reference_against_cycles(scene, demo, refs, rel_rmse):
    obj = white_sphere(scene, demo)
    cycles = sphere_cycles(scene, refs, obj)
    exact = refs.exact_reference(scene, [obj])["Sphere"]
    unshadowed = refs.exact_reference(scene, [obj], shadowed=False)["Sphere"]
    coarse = refs.exact_reference(scene, [obj], resolution=(32, 64), shadowed=False)["Sphere"]
    e_sphere = rel_rmse(exact, cycles)
    # A convex sphere does not shadow itself: every upper-hemisphere ray escapes.
    assert rel_rmse(unshadowed, exact) < 1e-9
    # The texel sum has converged: 32x64 against 64x128 (measured 0.1%).
    e_res = rel_rmse(coarse, unshadowed)

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    suz, plane = suzanne_over_plane(scene, demo)
    cycles = shadow_cycles(scene, refs, suz, plane)
    exact = refs.exact_reference(scene, [plane, suz], resolution=(32, 64))
    e_plane = rel_rmse(exact["Ground"], cycles["Ground"])
    e_suz = rel_rmse(exact["Suzanne"], cycles["Suzanne"])
    print(f"exact vs Cycles: sphere {e_sphere:.4f} ({SPHERE_SPP} spp), 32x64 vs 64x128 {e_res:.4f}; "
          f"Ground {e_plane:.4f}, Suzanne {e_suz:.4f} ({SHADOW_SPP} spp)")
    # Measured: sphere 0.41% (the smooth-sphere floor of FIELD_NOTES plus
    # Cycles noise), Ground 0.70% (about the Cycles noise at 512 spp), Suzanne
    # without subdivision 6.3% (its crease floor; 1.2% when subdivided once,
    # below the 4.2% of FIELD_NOTES' prototype).
    assert e_res < 0.003
    assert e_sphere < 0.012
    assert e_plane < 0.02
    assert e_suz < 0.09


def test_prt_converges_to_the_exact_reference(scene, demo, refs, rel_rmse):
    obj = white_sphere(scene, demo)
    exact = refs.exact_reference(scene, [obj], shadowed=False)["Sphere"]
    errs = [rel_rmse(prt([obj], 'UNSHADOWED', order)["Sphere"], exact) for order in (3, 5, 8)]
    # Measured: 2.41%, 1.07%, 0.57%.
    print("sphere unshadowed vs exact, orders 3/5/8:", [round(e, 4) for e in errs])
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.008

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    suz, plane = suzanne_over_plane(scene, demo)
    exact = refs.exact_reference(scene, [plane], resolution=(32, 64))["Ground"]
    errs = [rel_rmse(prt([plane], 'SHADOWED', order, rays=256)["Ground"], exact) for order in (3, 5, 8)]
    # Measured (256 rays): 3.7%, 2.8%, 1.7%.
    print("plane shadowed vs exact, orders 3/5/8:", [round(e, 4) for e in errs])
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.025


def test_constant_world_is_analytic(scene, demo, refs, rel_rmse):
    L = np.array([0.5, 1.0, 2.0]) * 1.5
    constant_world(scene, (0.5, 1.0, 2.0), strength=1.5)
    obj = no_specular(uv_sphere(color=ALBEDO))
    for shadowed in (True, False):
        np.testing.assert_allclose(refs.exact_reference(scene, [obj], shadowed=shadowed)["Sphere"],
                                   np.broadcast_to(L, (len(obj.data.vertices), 3)), rtol=1e-12)
    got = refs.exact_reference(scene, [obj], with_color=True, resolution=(8, 16))["Sphere"]
    np.testing.assert_allclose(got, np.broadcast_to(L * ALBEDO, got.shape), rtol=1e-7)  # float32 colours


@pytest.mark.slow
def test_constant_world_occlusion_against_cycles(scene, demo, refs, rel_rmse):
    """Ambient occlusion of the plane under Suzanne: the visibility part alone."""
    constant_world(scene, (1.0, 1.0, 1.0))
    suz, plane = suzanne_over_plane(scene, demo, world=False)
    cycles = refs.cycles_bake(scene, [plane], samples=128)["Ground"]
    exact = refs.exact_reference(scene, [plane], resolution=(32, 64))["Ground"]
    err = rel_rmse(exact, cycles)
    print(f"constant world, plane under Suzanne: exact vs Cycles 128 spp {err:.4f}, "
          f"min {exact.min():.3f} / {cycles.min():.3f}")
    # Measured 0.5%; the darkest vertex 0.429 against 0.430.
    assert err < 0.01
    assert abs(exact.min() - cycles.min()) < 0.03


def test_mirror_ball_world_matches_equirect(scene, ext, refs, rel_rmse, tmp_path):
    """The same smooth sky as a mirror ball and as an equirect map gives the same
    exact reference (no Cycles: the two readers of one function)."""
    core = module(ext, "core")
    proj = core.projection
    b = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])

    def sky(d):
        return (0.3 + 0.2 * d[..., 2:3] + 2.0 * np.exp((d @ b - 1.0) / 0.1)[..., None]) \
            * np.array([1.0, 0.8, 0.6])

    eq = sky(proj.equirect_directions(256, 512)).astype(np.float32)
    n = 512
    u = (np.arange(n) + 0.5) / n
    d, inside = proj.mirrorball_to_direction(u[None, :], 1.0 - u[:, None])
    ball = np.where(inside[..., None], sky(d), 0.0).astype(np.float32)
    results = {}
    for name, img, projection in (("eq", eq, "EQUIRECTANGULAR"), ("ball", ball, "MIRROR_BALL")):
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        path = tmp_path / f"{name}.exr"
        core.hdri.write_exr(path, img)
        world = constant_world(scene)
        nt = world.node_tree
        env = nt.nodes.new("ShaderNodeTexEnvironment")
        env.image = bpy.data.images.load(str(path))
        env.projection = projection
        bg = next(nd for nd in nt.nodes if nd.type == 'BACKGROUND')
        nt.links.new(env.outputs["Color"], bg.inputs["Color"])
        obj = uv_sphere()
        results[name] = refs.exact_reference(scene, [obj], shadowed=False)["Sphere"]
    err = rel_rmse(results["ball"], results["eq"])
    print(f"mirror ball vs equirect exact reference: {err:.5f}")
    assert err < 0.005


@pytest.mark.slow
def test_noise_of_cycles(scene, demo, refs, rel_rmse):
    """The helper's figure (64 against 128 spp, independent seeds) is about
    sqrt(1.5) sigma_64, and a 64-spp bake against the 1024-spp one is about
    sqrt(1 + 1/16) sigma_64: the two agree to their ratio of 1.19."""
    obj = white_sphere(scene, demo)
    high = sphere_cycles(scene, refs, obj)
    noise = refs.noise_of_cycles(scene, [obj], samples=64)
    low = refs.cycles_bake(scene, [obj], samples=64)["Sphere"]
    direct = rel_rmse(low, high)
    print(f"Cycles noise, sphere/forest: 64 vs 128 spp {noise:.4f}, 64 vs {SPHERE_SPP} spp {direct:.4f}")
    assert 0.005 < noise < 0.05
    assert 0.8 < noise / direct < 1.6


# --------------------------------------------------------------------------
# the references themselves

def _settings(scene):
    out = {}
    for group in (scene.render, scene.render.bake, scene.cycles, scene.render.image_settings):
        for p in group.bl_rna.properties:
            if p.is_readonly or p.type in ('POINTER', 'COLLECTION'):
                continue
            try:
                v = getattr(group, p.identifier)
            except (AttributeError, TypeError):
                continue
            out[(group.bl_rna.identifier, p.identifier)] = v if isinstance(v, (str, int, float, bool, set)) \
                else tuple(v)
    return out


def _state(scene):
    layer = bpy.context.view_layer
    return {
        "settings": _settings(scene),
        "meshes": {o.name: snapshot(o.data) for o in scene.objects if o.type == 'MESH'},
        "attr_active": {o.name: getattr(o.data.attributes.active, "name", None)
                        for o in scene.objects if o.type == 'MESH'},
        "slots": {o.name: [getattr(s.material, "name", None) for s in o.material_slots]
                  for o in scene.objects},
        "materials": sorted(m.name for m in bpy.data.materials),
        "meshes_data": sorted(m.name for m in bpy.data.meshes),
        "images": sorted(i.name for i in bpy.data.images),
        "selected": sorted(o.name for o in scene.objects if o.select_get()),
        "active": getattr(layer.objects.active, "name", None),
        "world": scene.world.name if scene.world else None,
        "frame": scene.frame_current,
    }


@pytest.mark.slow
def test_references_leave_no_clutter(scene, refs):
    constant_world(scene, (0.7, 0.8, 0.9))
    a = uv_sphere("A", segments=12, rings=6, color=(0.5, 0.5, 0.5))
    paint = a.data.color_attributes.new("Paint", 'BYTE_COLOR', 'CORNER')
    a.data.color_attributes.new("Mask", 'FLOAT_COLOR', 'POINT')
    a.data.color_attributes.active_color = paint
    a.data.color_attributes.render_color_index = 1
    a.data.attributes.new("weight", 'FLOAT', 'POINT')
    a.data.attributes.active = a.data.attributes["weight"]
    b = uv_sphere("B", segments=12, rings=6, location=(3.0, 0.0, 0.0))   # no material slot
    c = uv_sphere("C", segments=8, rings=4, location=(0.0, 3.0, 0.0))    # not baked
    select_only(bpy.context, [c])
    scene.render.engine = 'BLENDER_WORKBENCH'
    scene.cycles.samples = 17
    scene.cycles.seed = 5
    scene.cycles.use_adaptive_sampling = True
    scene.render.bake.use_pass_color = False
    before = _state(scene)

    for kwargs in ({}, {"with_color": True, "indirect": True, "seed": 3}):
        out = refs.cycles_bake(scene, [a, b], samples=4, **kwargs)
        assert set(out) == {"A", "B"} and out["A"].shape == (len(a.data.vertices), 3)
        assert np.all(np.isfinite(out["A"])) and out["B"].mean() > 0.1
        assert _state(scene) == before
    out = refs.exact_reference(scene, [a, b], resolution=(8, 16), with_color=True)
    assert out["A"].shape == (len(a.data.vertices), 3)
    assert _state(scene) == before
    assert refs.noise_of_cycles(scene, [b], samples=2) >= 0.0
    assert _state(scene) == before

    # A failing bake restores everything too: an object outside the view layer.
    d = bpy.data.objects.new("Outside", bpy.data.meshes.new("Outside"))
    d.data.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    before = _state(scene)
    with pytest.raises(RuntimeError):
        refs.cycles_bake(scene, [a, d], samples=2)
    assert _state(scene) == before
    assert "PRT Reference Bake" not in d.data.attributes and len(d.data.materials) == 0


def test_bad_input(scene, refs):
    constant_world(scene)
    a = uv_sphere("A")
    twin = bpy.data.objects.new("Twin", a.data)
    scene.collection.objects.link(twin)
    empty = bpy.data.objects.new("Empty", None)
    scene.collection.objects.link(empty)
    with pytest.raises(refs.ReferenceInputError, match="Empty"):
        refs.exact_reference(scene, [a, empty])
    with pytest.raises(refs.ReferenceInputError, match="share mesh"):
        refs.cycles_bake(scene, [a, twin])
    with pytest.raises(refs.ReferenceInputError, match="No objects"):
        refs.cycles_bake(scene, [])
    scene.world = None
    with pytest.raises(refs.ReferenceInputError, match="no world"):
        refs.exact_reference(scene, [a])
