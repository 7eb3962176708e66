"""Lightmaps in the real-time export (bake/lightmap_export.py, docs/export.md):
Suzanne baked per vertex over a floor baked to an image.  The files hold the
lightmap's transfer (half-float data textures) and its relit image (an unlit
base colour texture); the viewer in a real browser relights the floor per texel
as Blender's relight rendered by Cycles does, shadow under Suzanne included."""
import io
import json
import os

import numpy as np
import pytest

from blender_helpers import modules
import browser
from test_export import RESOLUTION, build_scene, cycles_relit, objects_mask, read_glb

bpy = pytest.importorskip("bpy")

SIZE = 128


@pytest.fixture(scope="module")
def m(ext):
    return modules(ext, "demo_scene", "core.error", "blender.lightmap_store", "blender.gltf_export",
                   "bake.lightmap_export")


@pytest.fixture(scope="module")
def exported(ext, m, tmp_path_factory):
    """Suzanne per vertex and the floor to a 128 px lightmap, order 5, exported."""
    folder = tmp_path_factory.mktemp("export_lightmap")
    scene_blend = build_scene(m, str(folder))
    vertex = str(folder / "vertex.blend")
    assert ext.cli.main(["bake", scene_blend, "--objects", "Suzanne", "--order", "5", "--rays", "64",
                         "--suns", "OFF", "--output", vertex]) == 0
    baked = str(folder / "baked.blend")
    assert ext.cli.main(["bake", vertex, "--objects", "Ground", "--order", "5", "--rays", "64", "--suns", "OFF",
                         "--target", "image", "--image-size", str(SIZE), "--output", baked]) == 0
    out = folder / "out"
    out.mkdir()
    assert ext.cli.main(["export", baked, "--out", str(out), "--report", str(folder / "report.json")]) == 0
    return {"baked": baked, "out": out, "folder": folder,
            "report": json.loads((folder / "report.json").read_text())}


def _glb_image(path, gltf, index):
    """The decoded PNG (H, W, 3) 0..1 of the glb's image ``index``, rows from the top."""
    from PIL import Image
    import struct
    data = open(path, "rb").read()
    n = struct.unpack_from("<I", data, 12)[0]
    binary = data[20 + n + 8:]
    view = gltf["bufferViews"][gltf["images"][index]["bufferView"]]
    start = view.get("byteOffset", 0)
    png = binary[start:start + view["byteLength"]]
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64) / 255.0


def _blender_pixels(image):
    w, h = image.size
    px = np.empty(w * h * 4, dtype=np.float32)
    image.pixels.foreach_get(px)
    return px.reshape(h, w, 4)[::-1, :, :3].astype(np.float64)        # rows from the top


def _data(path, info):
    size, blocks = info["size"], info["blocks"]
    raw = np.fromfile(path, dtype="<f2")
    assert raw.size == blocks * size * size * 4
    return raw.reshape(blocks, size, size, 4).astype(np.float64)


def test_the_lightmap_goes_in_relightable_and_lit(exported, ext, m, tmp_path):
    out = exported["out"]
    gltf, meshes = read_glb(str(out / "scene.glb"))
    extras = gltf["scenes"][0]["extras"]["prt"]
    ground = next(n for n in gltf["nodes"] if n.get("name") == ".PRT export Ground")
    info = ground["extras"]["prt"]["lightmap"]
    assert info["size"] == SIZE and info["blocks"] == 8 and info["coefficients"] == 25
    attrs = meshes[".PRT export Ground"]
    assert "TEXCOORD_0" in attrs and not any(k.startswith("_PRT_") for k in attrs)
    assert "TEXCOORD_0" not in meshes[".PRT export Suzanne"]         # vertex bakes: no UVs, as before
    # What it costs: 8 bytes per 4 coefficients and 8 for the albedo, per pixel.
    path = out / info["file"]
    assert os.path.getsize(path) == m.lightmap_export.bytes_per_texel(5) * SIZE * SIZE == 64 * SIZE * SIZE
    assert exported["report"]["lightmap_bytes"] == os.path.getsize(path)

    bpy.ops.wm.open_mainfile(filepath=exported["baked"])
    mesh = bpy.data.objects["Ground"].data
    relit = _blender_pixels(m.lightmap_store.images(mesh)[0])       # Blender's own relight of the floor
    # The data file relit with the file's lighting: Blender's image, to half floats' precision.
    data = _data(path, info)
    lighting = np.reshape(extras["lighting"], (25, 3))
    t = data[:7].transpose(1, 2, 0, 3).reshape(SIZE, SIZE, 28)[..., :25]
    mine = data[7, ..., :3] * np.maximum(t @ lighting / np.pi, 0.0)
    covered = data[7, ..., 3] == 1.0
    assert covered.mean() > 0.9 and not data[:, ~covered].any()
    err = m.error.rel_rmse(mine[covered], relit[covered])
    print("lightmap relit from the exported data textures vs Blender's image:", err)
    assert err < 2e-3
    assert relit.min() < 0.6 * np.median(relit[covered])             # the shadow under Suzanne is in it
    # The relit lightmap, the unlit material's base colour: Blender's image with the sRGB transfer.
    (mat,) = [gltf["materials"][p["material"]] for me in gltf["meshes"] for p in me["primitives"]
              if "material" in p]
    assert "KHR_materials_unlit" in mat["extensions"]
    tex = gltf["textures"][mat["pbrMetallicRoughness"]["baseColorTexture"]["index"]]
    png = _glb_image(str(out / "scene.glb"), gltf, tex["source"])
    assert png.shape == (SIZE, SIZE, 3)
    assert np.abs(browser.srgb_to_linear(png) - relit)[covered].max() < 0.01
    assert np.abs(png - m.lightmap_export.srgb(relit)).max() <= 1.01 / 255

    # Fewer bands: the first 9 coefficients and the albedo, 32 bytes per pixel.
    small = tmp_path / "order3"
    small.mkdir()
    assert ext.cli.main(["export", exported["baked"], "--out", str(small), "--order", "3", "--no-viewer"]) == 0
    assert sorted(os.listdir(small)) == ["scene.glb", info["file"]]
    g3, _ = read_glb(str(small / "scene.glb"))
    info3 = next(n for n in g3["nodes"] if n.get("name") == ".PRT export Ground")["extras"]["prt"]["lightmap"]
    assert info3["blocks"] == 4 and os.path.getsize(small / info["file"]) == 32 * SIZE * SIZE
    d3 = _data(small / info["file"], info3)
    assert np.array_equal(d3[:2], data[:2]) and np.array_equal(d3[2, ..., 0], data[2, ..., 0])
    assert not d3[2, ..., 1:].any() and np.array_equal(d3[3], data[7])


def test_the_export_of_a_lightmap_leaves_the_file_as_it_was(exported, tmp_path):
    bpy.ops.wm.open_mainfile(filepath=exported["baked"])

    def state():
        return ({k: sorted(x.name for x in getattr(bpy.data, k))
                 for k in ("meshes", "objects", "collections", "materials", "images", "scenes")},
                bpy.data.is_dirty)
    before = state()
    assert bpy.ops.prt.export(directory=str(tmp_path)) == {'FINISHED'}
    assert (tmp_path / "scene.lightmap0.bin").is_file()
    assert state() == before


@pytest.fixture(scope="module")
def chromium(exported):
    b = browser.Chromium()
    site = browser.Site(b, exported["out"])
    yield site
    site.close()
    b.close()


def _floor_mask(chromium, query):
    """The pixels where the floor shows (drawn with Suzanne hidden, unchanged with her)."""
    page = chromium.open(query, RESOLUTION)
    both = page.screenshot()
    page.evaluate("""() => { const v = window.prt.viewer;
        v.scene.traverse((o) => { if (o.isMesh && !(o.userData.prt && o.userData.prt.lightmap)) o.visible = false; });
        v.draw(); }""")
    alone = page.screenshot()
    page.close()
    from PIL import Image
    a, b = (np.asarray(Image.open(io.BytesIO(x)).convert("RGB"), dtype=np.int16) for x in (both, alone))
    return (a == b).all(axis=-1) & (b > 0).any(axis=-1)


def test_the_viewer_relights_the_lightmap_as_blender_does_at_0_and_90_degrees(exported, chromium, m):
    bpy.ops.wm.open_mainfile(filepath=exported["baked"])
    scene = bpy.context.scene
    errors, shadows = {}, {}
    for angle in (0, 90):
        ref = cycles_relit(scene, angle, str(exported["folder"] / f"cycles_{angle}.exr"))
        query = f"angle={angle}&nohud"
        shot = chromium.linear_shot(query, RESOLUTION)
        mask = objects_mask(ref[..., 3])
        errors[angle] = m.error.rel_rmse(shot[mask], ref[mask][:, :3])
        # The shadow under Suzanne: the floor's darkest pixels, in the viewer as in Cycles.
        floor = _floor_mask(chromium, query) & mask
        lum = ref[..., :3].mean(axis=-1)
        shadow = floor & (lum < 0.8 * np.median(lum[floor]))
        shadows[angle] = (int(shadow.sum()), m.error.rel_rmse(shot[shadow], ref[shadow][:, :3]),
                          float(shot[shadow].mean() / np.median(shot[floor], axis=0).mean()))
    print("viewer (per-texel floor) against Cycles over the objects' pixels:", errors)
    print("shadow under Suzanne: (pixels, error there, its level against the floor's median):", shadows)
    assert errors[0] < 0.03 and errors[90] < 0.03, errors
    for px, err, level in shadows.values():
        assert px > 100 and err < 0.05 and level < 0.75, shadows
    assert chromium.errors == [] and chromium.outside == []


def test_a_sun_aware_lightmap_is_refused(ext, m, capsys, tmp_path):
    scene, _ = m.demo_scene.build("sunrise", subdivisions=0)
    blend = str(tmp_path / "s.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    baked = str(tmp_path / "baked.blend")
    assert ext.cli.main(["bake", blend, "--objects", "Ground", "--order", "2", "--rays", "8", "--suns", "AUTO",
                         "--target", "image", "--image-size", "16", "--output", baked]) == 0
    out = tmp_path / "out"
    out.mkdir()
    capsys.readouterr()
    assert ext.cli.main(["export", baked, "--out", str(out)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "'Ground' has a sun-aware lightmap" in err[0], err
    assert os.listdir(out) == []


def test_a_lightmap_over_two_materials_is_one_primitive_with_both_albedos(ext, m, tmp_path):
    """A cube with two materials: one glTF primitive (the lightmap's material on
    every face), and the albedo block holds each material's colour."""
    from blender_helpers import constant_world, diffuse_material
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    constant_world(scene, (0.5, 0.5, 0.5))
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.0, 0.0, 0.5))
    cube = bpy.context.object
    cube.name = "Box"
    diffuse_material(cube, (0.8, 0.2, 0.1), "Red")
    diffuse_material(cube, (0.1, 0.3, 0.9), "Blue")
    cube.data.polygons.foreach_set("material_index", np.array([0, 1, 0, 1, 0, 1], dtype=np.int32))
    blend = str(tmp_path / "s.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    baked = str(tmp_path / "baked.blend")
    assert ext.cli.main(["bake", blend, "--objects", "Box", "--order", "2", "--rays", "8", "--suns", "OFF",
                         "--target", "image", "--image-size", "32", "--output", baked]) == 0
    assert ext.cli.main(["export", baked, "--out", str(tmp_path), "--no-viewer"]) == 0
    gltf, _ = read_glb(str(tmp_path / "scene.glb"))
    (mesh,) = gltf["meshes"]
    assert len(mesh["primitives"]) == 1 and len(gltf["materials"]) == 1
    info = next(n for n in gltf["nodes"] if "mesh" in n)["extras"]["prt"]["lightmap"]
    albedo = _data(tmp_path / info["file"], info)[-1]
    colours = {tuple(np.round(c[:3], 2)) for c in albedo.reshape(-1, 4) if c[3] == 1.0}
    assert {(0.8, 0.2, 0.1), (0.1, 0.3, 0.9)} <= colours, colours


def test_a_lightmap_whose_uvs_changed_is_refused(exported, tmp_path):
    bpy.ops.wm.open_mainfile(filepath=exported["baked"])
    uv = bpy.data.objects["Ground"].data.uv_layers.active.data
    uv[0].uv = (uv[0].uv[0] + 0.01, uv[0].uv[1])
    with pytest.raises(RuntimeError, match="'Ground': its UV map 'UVMap' or its faces changed since its lightmap"):
        bpy.ops.prt.export(directory=str(tmp_path))
    assert os.listdir(tmp_path) == []
