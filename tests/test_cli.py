"""The command line as a user runs it: `python cli.py ...` in a subprocess, with
a sandboxed Blender user folder.  Files are made and inspected in-process."""
import json
import os
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from blender_helpers import module, relit_colors, select_only, uv_sphere

bpy = pytest.importorskip("bpy")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLI = os.path.join(ROOT, "cli.py")
PYTHON = sys.executable          # the venv's interpreter (has bpy)
TIMEOUT = 600

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
BLEND_MAGICS = (b"BLENDER", b"\x28\xb5\x2f\xfd", b"\x1f\x8b")   # plain, zstd, gzip (old)


def run_cli(args, tmp_path):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user_resources"))
    t0 = time.perf_counter()
    proc = subprocess.run([PYTHON, CLI, *args], cwd=str(tmp_path), env=env, capture_output=True,
                          text=True, timeout=TIMEOUT)
    proc.seconds = time.perf_counter() - t0
    return proc


def check_ok(proc):
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"


@pytest.fixture
def demo_mod(ext):
    return module(ext, "demo_scene")


@pytest.fixture
def small_file(ext, demo_mod, tmp_path):
    """scene.blend: spheres A (selected, active) and B under the bundled forest HDRI."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    demo_mod.make_world(scene, demo_mod.bundled_hdri("forest"), rotation=(0.0, 0.0, 0.6))
    a = uv_sphere("A", segments=12, rings=6, color=(0.8, 0.5, 0.2))
    uv_sphere("B", segments=12, rings=6, location=(2.5, 0.0, 0.0), color=(0.5, 0.5, 0.5))
    select_only(bpy.context, [a])
    path = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False)
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def open_blend(path):
    bpy.ops.wm.open_mainfile(filepath=str(path))
    return bpy.context.scene


def color_names(obj):
    return [a.name for a in obj.data.color_attributes]


@pytest.fixture(autouse=True)
def _fresh_file_after(ext):
    yield
    bpy.ops.wm.read_homefile(use_empty=True)


# --------------------------------------------------------------------------

def png_size(data):
    assert data[:8] == PNG_SIGNATURE, data[:8]
    length, tag = struct.unpack(">I4s", data[8:16])
    assert tag == b"IHDR" and length == 13
    return struct.unpack(">II", data[16:24])


@pytest.mark.slow
def test_demo_writes_blend_png_and_report(tmp_path):
    out = tmp_path / "out"
    proc = run_cli(["demo", "--out", str(out)], tmp_path)
    check_ok(proc)
    # Measured 39-57 s at load 12-15 (Suzanne's vertex bake, the floor's 256 px
    # lightmap of 18M rays, the 640x400 preview render without denoising; the old
    # all-vertex demo took 56-64 s alongside it);
    # a demo slower than a minute is worth a look.
    print(f"demo: {proc.seconds:.1f} s")
    assert "demo: wrote" in proc.stdout

    blend, png, report = out / "demo.blend", out / "demo.png", out / "report.json"
    head = blend.read_bytes()[:7]
    assert head == BLEND_MAGICS[0] or head[:4] == BLEND_MAGICS[1] or head[:3] == BLEND_MAGICS[2] + b"\x08", head

    data = png.read_bytes()
    assert png_size(data) == (640, 400)
    img = bpy.data.images.load(str(png))
    try:
        w, h = img.size
        px = np.empty(w * h * img.channels, dtype=np.float32)
        img.pixels.foreach_get(px)
        rgb = px.reshape(h, w, img.channels)[..., :3].astype(np.float64)    # rows bottom-up
        assert (w, h) == (640, 400)
        assert rgb.var() > 1e-4, "the preview is a flat image"
        assert rgb.reshape(-1, 3).max(axis=0).min() > 0.05, "the preview is black"
    finally:
        bpy.data.images.remove(img)

    rep = json.loads(report.read_text())
    assert set(rep) >= {"objects", "world"}
    assert isinstance(rep["world"], dict) and rep["world"]["kind"] == "IMAGE"
    assert os.path.basename(rep["world"]["filepath"]) == "forest.exr"
    objects = {o["name"]: o for o in rep["objects"]}
    assert sorted(objects) == ["Ground", "Suzanne"]
    # Suzanne per vertex, the one-quad floor a 256 px lightmap (the whole image its UVs)
    assert "lightmap" not in objects["Suzanne"] and objects["Suzanne"]["vertices"] > 100
    assert objects["Ground"]["vertices"] == 4
    assert objects["Ground"]["lightmap"]["image_size"] == 256
    assert objects["Ground"]["lightmap"]["texels"] == 256 * 256
    for o in rep["objects"]:
        assert set(o) >= {"name", "vertices", "order", "mode", "rays_cast", "rays_skipped",
                          "seconds", "error_estimate"}
        assert (o["order"], o["mode"]) == (5, "SHADOWED")
        elements = o["lightmap"]["texels"] if "lightmap" in o else o["vertices"]
        assert o["rays_cast"] > 0 and o["rays_skipped"] >= 0
        assert o["rays_cast"] + o["rays_skipped"] >= elements * 256 * 0.99
        assert isinstance(o["seconds"], dict) and o["seconds"]
        assert all(isinstance(v, (int, float)) and v >= 0 for v in o["seconds"].values())
        assert set(o["error_estimate"]) == {"noise", "truncation", "total"}
        assert 0.0 < o["error_estimate"]["total"] < 0.5

    scene = open_blend(blend)
    suzanne, ground = scene.objects["Suzanne"], scene.objects["Ground"]
    assert len(suzanne.data.vertices) == objects["Suzanne"]["vertices"]
    relit = relit_colors(suzanne.data)
    assert np.all(np.isfinite(relit)) and relit.mean() > 0.05
    image = bpy.data.images["PRT Lightmap Ground"]
    assert tuple(image.size) == (256, 256)
    lightmap = np.empty(256 * 256 * 4, dtype=np.float32)
    image.pixels.foreach_get(lightmap)
    lightmap = lightmap.reshape(256, 256, 4)[..., :3].mean(axis=2)       # rows from v = 0
    assert np.all(np.isfinite(lightmap)) and lightmap.mean() > 0.05
    _check_the_render_shows_the_floor_lightmap(scene, ground, lightmap, rgb.mean(axis=2))


def _check_the_render_shows_the_floor_lightmap(scene, ground, lightmap, picture):
    """The shadow under Suzanne is in the lightmap, and demo.png shows it: over the
    floor points the camera sees, the picture's brightness follows the lightmap's
    (rank correlation), and the lightmap's shadowed points are darker in the
    picture too.  A floor lit by its 4 vertex colours fails both."""
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector
    from scipy.stats import spearmanr
    mesh = ground.data
    corners = np.array([tuple(ground.matrix_world @ mesh.vertices[lp.vertex_index].co)
                        for lp in mesh.loops])
    uvs = np.array([tuple(d.uv) for d in mesh.uv_layers["UVMap"].data])
    affine, *_ = np.linalg.lstsq(np.c_[corners[:, :2], np.ones(len(corners))], uvs, rcond=None)
    cam, depsgraph = scene.camera, bpy.context.evaluated_depsgraph_get()
    h, w = picture.shape
    seen_map, seen_png = [], []
    for x in np.linspace(-1.5, 1.5, 61):
        for y in np.linspace(-1.5, 1.5, 61):
            point = Vector((x, y, 0.0))
            ndc = world_to_camera_view(scene, cam, point)
            if not (0.0 < ndc.x < 1.0 and 0.0 < ndc.y < 1.0):
                continue
            ray = point - cam.location
            hit, loc, _, _, obj, _ = scene.ray_cast(depsgraph, cam.location, ray.normalized(),
                                                    distance=ray.length + 1e-3)
            if not hit or obj.name != "Ground" or (loc - point).length > 1e-3:
                continue            # Suzanne is in front of it
            u, v = np.array([x, y, 1.0]) @ affine
            seen_map.append(lightmap[min(int(v * 256), 255), min(int(u * 256), 255)])
            seen_png.append(picture[min(int(ndc.y * h), h - 1), min(int(ndc.x * w), w - 1)])
    seen_map, seen_png = np.array(seen_map), np.array(seen_png)
    assert len(seen_map) > 1500
    shadow = seen_map < 0.8 * np.median(seen_map)
    print(f"demo floor: {len(seen_map)} points seen, {shadow.sum()} in the shadow, lightmap "
          f"{seen_map.min() / np.median(seen_map):.2f} of its median at the darkest, "
          f"{np.median(seen_map[shadow]) / np.median(seen_map):.2f} in the shadow, picture "
          f"{np.median(seen_png[shadow]) / np.median(seen_png[~shadow]):.3f} in the shadow, rank "
          f"correlation {spearmanr(seen_map, seen_png).statistic:.3f}")
    assert shadow.sum() >= 20, "no shadow under Suzanne in the floor's lightmap"
    # The PNG is display-encoded (view transform, sRGB), which compresses the
    # contrast: measured 0.93 where the lightmap's shadowed points are at 0.7.
    assert np.median(seen_png[shadow]) < 0.97 * np.median(seen_png[~shadow]), "demo.png shows no shadow"
    assert spearmanr(seen_map, seen_png).statistic > 0.8


@pytest.mark.slow
def test_bake_named_objects_to_output(small_file, tmp_path):
    out, rep_path = tmp_path / "baked.blend", tmp_path / "r.json"
    before = small_file.read_bytes()
    proc = run_cli(["bake", str(small_file), "--objects", "A", "--order", "3", "--rays", "32",
                    "--output", str(out), "--report", str(rep_path)], tmp_path)
    check_ok(proc)
    print(f"bake: {proc.seconds:.1f} s")
    assert small_file.read_bytes() == before, "the input file was changed"
    rep = json.loads(rep_path.read_text())
    assert [o["name"] for o in rep["objects"]] == ["A"]
    o = rep["objects"][0]
    assert (o["order"], o["mode"], o["vertices"]) == (3, "SHADOWED", 12 * 5 + 2)
    assert o["rays_cast"] + o["rays_skipped"] >= o["vertices"] * 32

    scene = open_blend(out)
    a, b = scene.objects["A"], scene.objects["B"]
    assert "prt_relit" in color_names(a)
    assert "prt_relit" not in color_names(b) and len(b.data.color_attributes) == 0
    assert "_prt_lighting" in a.data and "_prt_lighting" not in b.data
    meta = json.loads(a.data["_prt_lighting"])
    assert (meta["order"], meta["mode"], meta["rays"]) == (3, "SHADOWED", 32)
    relit = relit_colors(a.data)
    assert relit.shape == (o["vertices"], 3) and np.all(relit >= 0) and relit.max() > 0.05
    # the albedo (0.8, 0.5, 0.2) shows in the channel order
    assert np.all(relit.mean(axis=0)[[0, 1]] > relit.mean(axis=0)[[1, 2]])


@pytest.mark.slow
def test_bake_without_objects_bakes_the_selection_in_place(small_file, tmp_path):
    proc = run_cli(["bake", str(small_file), "--mode", "UNSHADOWED", "--order", "2"], tmp_path)
    check_ok(proc)
    assert (tmp_path / "scene.blend1").is_file()          # Blender's backup of the original
    scene = open_blend(small_file)
    assert "prt_relit" in color_names(scene.objects["A"])
    assert "prt_relit" not in color_names(scene.objects["B"])


@pytest.mark.parametrize("args, message", [
    (["--objects", "A,Nope"], "no object named 'Nope'"),
    (["--order", "0"], "at least 1"),
])
def test_bake_bad_input_fails_clearly(small_file, tmp_path, args, message):
    out = tmp_path / "never.blend"
    proc = run_cli(["bake", str(small_file), *args, "--rays", "8", "--output", str(out)], tmp_path)
    assert proc.returncode != 0
    assert message in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert not out.exists()


def test_bake_missing_file_fails_clearly(tmp_path):
    proc = run_cli(["bake", str(tmp_path / "nowhere.blend"), "--output", str(tmp_path / "x.blend")],
                   tmp_path)
    assert proc.returncode != 0
    assert "no such file" in proc.stderr.lower() and "nowhere.blend" in proc.stderr, proc.stderr


@pytest.mark.slow
def test_relight_after_changing_world_strength_scales_colours(small_file, tmp_path):
    baked, stronger, relit = tmp_path / "baked.blend", tmp_path / "stronger.blend", tmp_path / "relit.blend"
    check_ok(run_cli(["bake", str(small_file), "--objects", "A,B", "--order", "3", "--rays", "16",
                      "--output", str(baked)], tmp_path))
    scene = open_blend(baked)
    colors = {n: relit_colors(scene.objects[n].data) for n in ("A", "B")}
    bg = next(n for n in scene.world.node_tree.nodes if n.type == 'BACKGROUND')
    bg.inputs["Strength"].default_value *= 2.5
    bpy.ops.wm.save_as_mainfile(filepath=str(stronger), check_existing=False)

    rep_path = tmp_path / "relight.json"
    proc = run_cli(["relight", str(stronger), "--output", str(relit), "--report", str(rep_path)], tmp_path)
    check_ok(proc)
    assert "relit 2 object(s)" in proc.stdout
    rep = json.loads(rep_path.read_text())
    assert sorted(o["name"] for o in rep["objects"]) == ["A", "B"]
    assert rep["world"]["strength"] == pytest.approx(2.5)
    scene = open_blend(relit)
    for name, before in colors.items():
        np.testing.assert_allclose(relit_colors(scene.objects[name].data), 2.5 * before, rtol=1e-5,
                                   atol=1e-6, err_msg=name)


def test_relight_without_a_bake_fails_clearly(small_file, tmp_path):
    proc = run_cli(["relight", str(small_file), "--output", str(tmp_path / "x.blend")], tmp_path)
    assert proc.returncode != 0
    assert "bake first" in proc.stderr, proc.stderr


def test_report_seconds_are_per_object(small_file, tmp_path):
    rep_path = tmp_path / "r.json"
    check_ok(run_cli(["bake", str(small_file), "--objects", "A,B", "--order", "2", "--rays", "8",
                      "--output", str(tmp_path / "b.blend"), "--report", str(rep_path)], tmp_path))
    a, b = json.loads(rep_path.read_text())["objects"]
    assert a["seconds"]["rays"] != b["seconds"]["rays"]
