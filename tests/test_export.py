"""Export for real time (bake/export_job.py, blender/gltf_export.py, viewer/):
the .glb holds the stored transfer, the web viewer in a real browser matches
Blender's own relight rendered by Cycles, and bad input gets one clear error."""
import json
import math
import os
import struct
import subprocess

import numpy as np
import pytest

from blender_helpers import modules, select_only, snapshot
import browser

bpy = pytest.importorskip("bpy")

RESOLUTION = (256, 160)


@pytest.fixture(scope="module")
def m(ext):
    return modules(ext, "storage", "world", "relight_job", "demo_scene", "core.rotation", "core.error",
                   "bake.export_job", "blender.gltf_export")


def read_glb(path):
    """(the glTF JSON, {mesh name: {attribute: (count, k) float array}}) of a .glb."""
    data = open(path, "rb").read()
    assert data[:4] == b"glTF"
    n = struct.unpack_from("<I", data, 12)[0]
    gltf = json.loads(data[20:20 + n])
    binary = data[20 + n + 8:]
    kinds = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
    dtypes = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}

    def accessor(i):
        acc = gltf["accessors"][i]
        view = gltf["bufferViews"][acc["bufferView"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        k = kinds[acc["type"]]
        dt = dtypes[acc["componentType"]]
        return np.frombuffer(binary, dtype=dt, count=acc["count"] * k, offset=start).reshape(acc["count"], k)

    meshes = {}
    for mesh in gltf["meshes"]:
        (prim,) = mesh["primitives"]
        meshes[mesh["name"]] = {name: accessor(i) for name, i in prim["attributes"].items()}
    return gltf, meshes


def build_scene(m, folder):
    """Suzanne (2k vertices) over a ground (2.4k) under forest (Strength 0.5), a camera;
    saved as scene.blend."""
    scene, objects = m.demo_scene.build("forest", subdivisions=1)
    # Strength 0.5: nothing brighter than 1, which the Standard view (and the viewer) would clip.
    next(n for n in scene.world.node_tree.nodes if n.type == 'BACKGROUND').inputs["Strength"].default_value = 0.5
    scene.render.resolution_x, scene.render.resolution_y = RESOLUTION
    scene.render.resolution_percentage = 100
    path = os.path.join(folder, "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    return path


@pytest.fixture(scope="module")
def exported(ext, m, tmp_path_factory):
    """Suzanne over a ground baked at order 5 and exported with the CLI."""
    folder = tmp_path_factory.mktemp("export")
    scene_blend = build_scene(m, str(folder))
    baked = str(folder / "baked.blend")
    assert ext.cli.main(["bake", scene_blend, "--objects", "Suzanne,Ground", "--order", "5", "--rays", "64",
                         "--suns", "OFF", "--output", baked]) == 0
    out = folder / "out"
    out.mkdir()
    assert ext.cli.main(["export", baked, "--out", str(out), "--report", str(folder / "report.json")]) == 0
    return {"baked": baked, "out": out, "folder": folder,
            "report": json.loads((folder / "report.json").read_text())}


@pytest.fixture(scope="module")
def browser_process():
    b = browser.Chromium()
    yield b
    b.close()


@pytest.fixture(scope="module")
def chromium(browser_process, exported):
    """The exported folder's pages in headless Chromium."""
    site = browser.Site(browser_process, exported["out"])
    yield site
    site.close()


def cycles_relit(scene, angle_degrees, path):
    """Blender's own relight with the world's Mapping turned by ``angle_degrees``
    about Z, rendered through Use in Material by Cycles (emission: a few samples):
    linear RGBA (H, W, 4), row 0 at the top."""
    mapping = next(n for n in scene.world.node_tree.nodes if n.type == 'MAPPING')
    rot = mapping.inputs["Rotation"].default_value
    base = rot[2]
    rot[2] = base + math.radians(angle_degrees)
    try:
        from blender_helpers import module
        import cli
        relight_job = module(cli.load_checkout_as_extension(), "relight_job")
        relight_job.relight_objects(scene, scene.objects)
        select_only(bpy.context, [o for o in scene.objects if o.type == 'MESH'])
        bpy.ops.prt.use_in_material()
        r = scene.render
        r.engine = 'CYCLES'
        scene.cycles.samples = 2             # emission only, each sample at the pixel centre
        scene.cycles.max_bounces = 0
        scene.cycles.use_denoising = False
        scene.world.cycles.sampling_method = 'NONE'     # no importance map: nothing is lit
        scene.cycles.device = 'CPU'
        scene.cycles.filter_width = 0.01        # the pixel's centre, as a rasteriser samples it
        r.film_transparent = True
        scene.view_settings.view_transform = 'Standard'
        r.image_settings.file_format = 'OPEN_EXR'
        r.image_settings.color_depth = '32'
        r.filepath = path
        bpy.ops.render.render(write_still=True)
    finally:
        rot[2] = base
    img = bpy.data.images.load(path)
    w, h = img.size
    px = np.empty(w * h * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(h, w, 4)[::-1].astype(np.float64)


def objects_mask(alpha):
    """Pixels fully on an object, one pixel in from every silhouette."""
    full = alpha > 0.999
    inner = full.copy()
    inner[1:] &= full[:-1]
    inner[:-1] &= full[1:]
    inner[:, 1:] &= full[:, :-1]
    inner[:, :-1] &= full[:, 1:]
    return inner


def test_the_viewer_matches_blenders_relight_at_0_and_90_degrees(exported, chromium, m):
    bpy.ops.wm.open_mainfile(filepath=exported["baked"])
    scene = bpy.context.scene
    errors, refs = {}, {}
    for angle in (0, 90):
        ref = cycles_relit(scene, angle, str(exported["folder"] / f"cycles_{angle}.exr"))
        shot = chromium.linear_shot(f"angle={angle}&nohud", RESOLUTION)
        assert shot.shape[:2] == ref.shape[:2]
        mask = objects_mask(ref[..., 3])
        assert mask.mean() > 0.5                # the ground fills most of the frame
        errors[angle] = m.error.rel_rmse(shot[mask], ref[mask][:, :3])
        refs[angle] = (ref[..., :3], mask)
    print("viewer against Cycles, relative RMSE over the objects' pixels:", errors)
    assert errors[0] < 0.03 and errors[90] < 0.03, errors
    # The sense of the turn is tested: turned the other way, the viewer is far off.
    ref90, mask = refs[90]
    wrong = m.error.rel_rmse(chromium.linear_shot("angle=-90&nohud", RESOLUTION)[mask], ref90[mask])
    print("turned the other way:", wrong)
    assert wrong > 0.06, wrong
    assert chromium.errors == [] and chromium.outside == []


def _world_positions(obj, mesh=None):
    mesh = obj.data if mesh is None else mesh
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
    mesh.vertices.foreach_get("co", co)
    mw = np.array(obj.matrix_world, dtype=np.float64)
    return co.reshape(-1, 3) @ mw[:3, :3].T + mw[:3, 3]


def _blender_frame(gltf_positions):
    """glTF (Y up) positions -> Blender's world frame (Z up)."""
    p = np.asarray(gltf_positions, dtype=np.float64)
    return np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1)


def _matched(glb_positions, positions):
    from scipy.spatial import cKDTree
    dist, idx = cKDTree(positions).query(_blender_frame(glb_positions))
    assert dist.max() < 1e-5
    assert len(np.unique(idx)) == len(idx)          # a one-to-one match
    return idx


def _glb_transfer(attrs, count):
    blocks = [attrs[f"_PRT_T{k}"] for k in range((count + 3) // 4)]
    return np.concatenate(blocks, axis=1)


def test_the_glb_holds_the_stored_transfer_and_reproduces_the_relit_colours(exported, m):
    """Per vertex: _PRT_T* equal the stored transfer; albedo x max(T . L / pi, 0) with
    the extras' lighting gives the prt_relit the bake stored."""
    gltf, meshes = read_glb(os.path.join(exported["out"], "scene.glb"))
    extras = gltf["scenes"][0]["extras"]["prt"]
    assert extras["order"] == 5 and extras["coefficients"] == 25 and extras["suns"] == []
    lighting = np.asarray(extras["lighting"]).reshape(25, 3)
    bpy.ops.wm.open_mainfile(filepath=exported["baked"])
    assert np.allclose(extras["world_rotation_euler"], [0.0, 0.0, 0.6], atol=1e-6)
    for name in ("Suzanne", "Ground"):
        obj = bpy.data.objects[name]
        attrs = meshes[m.gltf_export.TEMP_PREFIX + name]
        assert set(extras["transfer_attributes"]) == {f"_PRT_T{k}" for k in range(7)} <= set(attrs)
        stored, _ = m.storage.read_transfer(obj.data)
        idx = _matched(attrs["POSITION"], _world_positions(obj))
        assert len(np.unique(idx)) == len(obj.data.vertices) == len(idx)      # one glTF vertex each
        t = _glb_transfer(attrs, 25)
        assert np.array_equal(t[:, :25], stored[idx]) and not t[:, 25:].any()
        relit = np.empty(len(obj.data.vertices) * 4, dtype=np.float32)
        obj.data.color_attributes["prt_relit"].data.foreach_get("color", relit)
        relit = relit.reshape(-1, 4)[idx, :3]
        mine = attrs["_PRT_ALBEDO"][:, :3] * np.maximum(t[:, :25].astype(np.float64) @ lighting / np.pi, 0.0)
        assert m.error.rel_rmse(mine, relit) < 1e-5
        assert np.abs(mine - relit).max() < 1e-5 * np.abs(relit).max()


def test_export_leaves_the_file_as_it_was(exported, m, tmp_path):
    bpy.ops.wm.open_mainfile(filepath=exported["baked"])
    scene = bpy.context.scene

    def state():
        return {"ids": {k: sorted(x.name for x in getattr(bpy.data, k))
                        for k in ("meshes", "objects", "collections", "materials", "cameras", "scenes")},
                "meshes": {me.name: snapshot(me) for me in bpy.data.meshes},
                "scene_keys": sorted(scene.keys()), "active_collection": bpy.context.view_layer.active_layer_collection.name,
                "users": {c.name: c.users for c in bpy.data.cameras}, "dirty": bpy.data.is_dirty}
    before = state()
    digest = open(exported["baked"], "rb").read()
    assert bpy.ops.prt.export(directory=str(tmp_path)) == {'FINISHED'}
    assert os.path.getsize(tmp_path / "scene.glb") > 0 and (tmp_path / "index.html").is_file()
    assert (tmp_path / "three" / "three.module.js").is_file() and (tmp_path / "three" / "LICENSE").is_file()
    assert state() == before
    assert open(exported["baked"], "rb").read() == digest


def test_fewer_bands_are_the_first_coefficients(exported, ext, m, tmp_path):
    out = tmp_path / "order3"
    out.mkdir()
    assert ext.cli.main(["export", exported["baked"], "--out", str(out), "--order", "3", "--no-viewer"]) == 0
    assert sorted(os.listdir(out)) == ["scene.glb"]
    gltf, meshes = read_glb(str(out / "scene.glb"))
    extras = gltf["scenes"][0]["extras"]["prt"]
    assert extras["order"] == 3 and len(extras["lighting"]) == 27
    full_gltf, full = read_glb(os.path.join(exported["out"], "scene.glb"))
    attrs, full_attrs = meshes[".PRT export Suzanne"], full[".PRT export Suzanne"]
    assert {k for k in attrs if k.startswith("_PRT_T")} == {"_PRT_T0", "_PRT_T1", "_PRT_T2"}
    assert np.array_equal(attrs["POSITION"], full_attrs["POSITION"])
    t = _glb_transfer(attrs, 9)
    assert np.array_equal(t[:, :9], _glb_transfer(full_attrs, 25)[:, :9]) and not t[:, 9:].any()
    # The lighting at order 3 is the world's own (deringed for 3 bands, as a bake at order 3 reads it).
    bpy.ops.wm.open_mainfile(filepath=exported["baked"])
    own, _ = m.world.world_lighting(bpy.context.scene, 3, dering=bpy.context.scene.prt_lighting.dering)
    assert np.allclose(np.reshape(extras["lighting"], (9, 3)), own, rtol=1e-9, atol=1e-12)
    # 4 VEC4 float attributes fewer: 64 bytes per glTF vertex.
    vertices = sum(len(a["POSITION"]) for a in meshes.values())
    saved = os.path.getsize(os.path.join(exported["out"], "scene.glb")) - os.path.getsize(out / "scene.glb")
    assert abs(saved - 64 * vertices) < 0.01 * saved, (saved, vertices)     # the rest: JSON


def test_the_viewers_rotation_is_blenders_sh_rotation(chromium, m):
    """rotateLightingZ in the page against core.rotation: a Mapping turned by a about Z
    gives world coefficients D(Rz(a))^T c (docs/conventions.md)."""
    rng = np.random.default_rng(3)
    c = rng.normal(size=(36, 3))
    page = chromium.open("nohud")
    for degrees in (37.0, -90.0):
        got = np.asarray(page.evaluate("([c, d]) => Array.from(window.prt.rotateLightingZ(c, 6, d))",
                                       [c.ravel().tolist(), degrees])).reshape(36, 3)
        a = math.radians(degrees)
        rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        want = m.rotation.sh_rotation_matrix(rz, 6).T @ c
        assert np.allclose(got, want, atol=1e-12)
        s = np.array([0.3, 0.4, math.sqrt(0.75)])
        d = page.evaluate("([s, d]) => window.prt.rotateDirectionZ(s, d)", [s.tolist(), degrees])
        assert np.allclose(d, rz.T @ s, atol=1e-12)        # the sun where the turned world has it
    page.close()


def test_dragging_turns_the_lighting(chromium):
    """A drag of 180 px to the right turns the lighting by 90 degrees (0.5 degree a
    pixel): the picture is then ?angle=90's."""
    page = chromium.open("nohud", RESOLUTION)
    before = page.screenshot()
    page.mouse.move(40, 100)
    page.mouse.down()
    for x in range(40, 221, 20):
        page.mouse.move(x, 100)
    page.mouse.up()
    assert page.evaluate("window.prt.viewer.angle") == 90
    dragged = page.screenshot()
    page.close()
    target = chromium.open("angle=90&nohud", RESOLUTION)
    assert dragged == target.screenshot() != before
    target.close()


def test_the_export_is_in_file_export(ext):
    draws = getattr(bpy.types.TOPBAR_MT_file_export.draw, "_draw_funcs", [])
    assert any(getattr(f, "__module__", "").endswith("operators.export") for f in draws)


# --- bad input: one clear error each, nothing written ------------------------------------

def _export_error(ext, capsys, argv):
    capsys.readouterr()
    rc = ext.cli.main(argv)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert rc == 2 and len(err) == 1 and err[0].startswith("prt export: error: "), (rc, err)
    assert "Traceback" not in err[0]
    return err[0]


def test_an_unbaked_scene_is_refused(ext, m, capsys, tmp_path):
    blend = build_scene(m, str(tmp_path))
    out = tmp_path / "out"
    out.mkdir()
    line = _export_error(ext, capsys, ["export", blend, "--out", str(out)])
    assert "No baked mesh in the scene: bake first" in line
    assert os.listdir(out) == []
    with pytest.raises(RuntimeError, match="No baked mesh in the scene"):
        bpy.ops.prt.export(directory=str(out))
    assert os.listdir(out) == []


def test_a_missing_output_folder_is_refused(ext, exported, capsys, tmp_path):
    missing = tmp_path / "no such folder"
    line = _export_error(ext, capsys, ["export", exported["baked"], "--out", str(missing)])
    assert f"--out '{missing}' does not exist" in line
    assert not missing.exists()
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.prt.export(directory=str(missing))
    assert not missing.exists()


@pytest.fixture
def read_only(tmp_path):
    """A folder nothing can be written into: chmod 555, and chattr +i where the
    tests run as root (root ignores permission bits), or skip."""
    folder = tmp_path / "read only"
    folder.mkdir()
    os.chmod(folder, 0o555)
    immutable = os.access(folder, os.W_OK) and \
        subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0
    try:
        if os.access(folder, os.W_OK) and not immutable:
            pytest.skip("cannot make a read-only folder here")
        yield folder
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(folder)])
        os.chmod(folder, 0o755)


def test_a_read_only_output_folder_is_refused(ext, exported, capsys, read_only):
    line = _export_error(ext, capsys, ["export", exported["baked"], "--out", str(read_only)])
    assert "is not writable" in line and str(read_only) in line
    assert os.listdir(read_only) == []


def test_per_corner_and_evaluated_bakes_export_as_the_render_has_them(ext, m, tmp_path):
    """A flat cube (stored per face corner) and a sphere under a live Subdivision
    Surface (stored per evaluated vertex on its store mesh): each glTF vertex holds
    the transfer of its corner, resp. of its evaluated vertex."""
    from blender_helpers import constant_world, uv_sphere
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    constant_world(scene, (0.6, 0.7, 0.8))
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(2.0, 0.5, 0.5))
    cube = bpy.context.object
    cube.name = "Cube"
    sphere = uv_sphere("Ball", segments=12, rings=6, location=(0.0, 0.0, 1.0), color=(0.5, 0.6, 0.7))
    sphere.modifiers.new("Subdivision", 'SUBSURF').levels = 1
    blend = str(tmp_path / "s.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    baked = str(tmp_path / "baked.blend")
    assert ext.cli.main(["bake", blend, "--objects", "Cube,Ball", "--order", "3", "--rays", "16",
                         "--suns", "OFF", "--output", baked]) == 0
    assert ext.cli.main(["export", baked, "--out", str(tmp_path), "--no-viewer"]) == 0
    gltf, meshes = read_glb(str(tmp_path / "scene.glb"))
    bpy.ops.wm.open_mainfile(filepath=baked)
    cube, sphere = bpy.data.objects["Cube"], bpy.data.objects["Ball"]
    from scipy.spatial import cKDTree

    # The cube: per corner; a glTF vertex is a (position, face normal) pair.
    meta = m.storage.read_meta(cube.data)
    assert meta["domain"] == 'CORNER'
    stored, _ = m.storage.read_transfer(cube.data)
    me = cube.data
    cv = np.empty(len(me.loops), dtype=np.int64)
    me.loops.foreach_get("vertex_index", cv)
    cn = np.empty(len(me.loops) * 3)
    me.corner_normals.foreach_get("vector", cn)
    keys = np.concatenate([_world_positions(cube)[cv], cn.reshape(-1, 3)], axis=1)
    attrs = meshes[".PRT export Cube"]
    assert len(attrs["POSITION"]) == 24
    glb_keys = np.concatenate([_blender_frame(attrs["POSITION"]), _blender_frame(attrs["NORMAL"])], axis=1)
    dist, idx = cKDTree(keys).query(glb_keys)
    assert dist.max() < 1e-4
    t = _glb_transfer(attrs, 9)[:, :9]
    assert np.array_equal(t, stored[idx])
    assert len({tuple(r) for r in np.round(t, 5)}) > 8      # the corners of a vertex differ

    # The sphere: per evaluated vertex (its store), as many as the modifiers make.
    meta = m.storage.read_meta(sphere.data)
    assert meta.get("store") == "evaluated"
    stored, _ = m.storage.read_transfer(sphere.data)
    evaluated = sphere.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
    assert len(stored) == len(evaluated.vertices) > len(sphere.data.vertices)
    attrs = meshes[".PRT export Ball"]
    idx = _matched(attrs["POSITION"], _world_positions(sphere, evaluated))
    assert sorted(idx) == list(range(len(evaluated.vertices)))
    assert np.array_equal(_glb_transfer(attrs, 9)[:, :9], stored[idx])
    lighting = np.reshape(gltf["scenes"][0]["extras"]["prt"]["lighting"], (9, 3))
    relit = np.empty(len(evaluated.vertices) * 4, dtype=np.float32)
    evaluated.color_attributes["prt_relit"].data.foreach_get("color", relit)
    mine = attrs["_PRT_ALBEDO"][:, :3] * np.maximum(stored[idx] @ lighting / np.pi, 0.0)
    assert m.error.rel_rmse(mine, relit.reshape(-1, 4)[idx, :3]) < 1e-5


def test_sun_aware_bakes_export_their_suns_and_the_viewer_adds_them(ext, m, tmp_path, request):
    """Sunrise (a compact sun, taken out of the SH): the glb's suns and visibility
    with the residual lighting give the stored prt_relit, and the viewer's picture
    matches Cycles' render of it."""
    scene, _ = m.demo_scene.build("sunrise", subdivisions=1)    # 1: no two vertices coincide
    scene.render.resolution_x, scene.render.resolution_y = RESOLUTION
    blend = str(tmp_path / "s.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    baked = str(tmp_path / "baked.blend")
    assert ext.cli.main(["bake", blend, "--objects", "Suzanne,Ground", "--order", "3", "--rays", "32",
                         "--suns", "AUTO", "--output", baked]) == 0
    out = tmp_path / "out"
    out.mkdir()
    assert ext.cli.main(["export", baked, "--out", str(out)]) == 0
    gltf, meshes = read_glb(str(out / "scene.glb"))
    extras = gltf["scenes"][0]["extras"]["prt"]
    assert len(extras["suns"]) >= 1 and extras["sun_attribute"] == "_PRT_SUN"
    lighting = np.reshape(extras["lighting"], (9, 3))
    bpy.ops.wm.open_mainfile(filepath=baked)
    obj = bpy.data.objects["Suzanne"]
    attrs = meshes[".PRT export Suzanne"]
    idx = _matched(attrs["POSITION"], _world_positions(obj))
    normals = attrs["_PRT_SUN_N"][:, :3].astype(np.float64)           # the bake's, Blender's frame
    irr = _glb_transfer(attrs, 9)[:, :9].astype(np.float64) @ lighting / np.pi
    for s, sun in enumerate(extras["suns"]):
        cos = np.maximum(normals @ np.asarray(sun["direction"]), 0.0)
        irr += np.outer(cos * attrs["_PRT_SUN"][:, s], sun["power"]) / np.pi
    assert attrs["_PRT_SUN"][:, 0].min() < 0.5 < attrs["_PRT_SUN"][:, 0].max()     # shadowed and lit
    relit = np.empty(len(obj.data.vertices) * 4, dtype=np.float32)
    obj.data.color_attributes["prt_relit"].data.foreach_get("color", relit)
    mine = attrs["_PRT_ALBEDO"][:, :3] * np.maximum(irr, 0.0)
    assert m.error.rel_rmse(mine, relit.reshape(-1, 4)[idx, :3]) < 1e-5

    ref = cycles_relit(bpy.context.scene, 0, str(tmp_path / "cycles.exr"))
    site = browser.Site(request.getfixturevalue("browser_process"), out)
    try:
        shot = site.linear_shot("nohud", RESOLUTION)
    finally:
        site.close()
    mask = objects_mask(ref[..., 3]) & (ref[..., :3].max(axis=-1) < 1.0)      # not clipped by the view
    error = m.error.rel_rmse(shot[mask], ref[mask][:, :3])
    print("sun-aware viewer against Cycles:", error)
    assert error < 0.03
