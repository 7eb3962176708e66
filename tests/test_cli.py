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
    # Measured about 10 s here (two shadowed bakes of ~2k vertices at 256 rays, then
    # the 640x400 preview render);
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
        rgb = px.reshape(h, w, img.channels)[..., :3]
        assert (w, h) == (640, 400)
        assert rgb.var() > 1e-4, "the preview is a flat image"
        assert rgb.reshape(-1, 3).max(axis=0).min() > 0.05, "the preview is black"
    finally:
        bpy.data.images.remove(img)

    rep = json.loads(report.read_text())
    assert set(rep) >= {"objects", "world"}
    assert isinstance(rep["world"], dict) and rep["world"]["kind"] == "IMAGE"
    assert os.path.basename(rep["world"]["filepath"]) == "forest.exr"
    names = [o["name"] for o in rep["objects"]]
    assert sorted(names) == ["Ground", "Suzanne"]
    for o in rep["objects"]:
        assert set(o) >= {"name", "vertices", "order", "mode", "rays_cast", "rays_skipped",
                          "seconds", "error_estimate"}
        assert (o["order"], o["mode"]) == (5, "SHADOWED")
        assert o["vertices"] > 100
        assert o["rays_cast"] > 0 and o["rays_skipped"] >= 0
        assert o["rays_cast"] + o["rays_skipped"] >= o["vertices"] * 256 * 0.99
        assert isinstance(o["seconds"], dict) and o["seconds"]
        assert all(isinstance(v, (int, float)) and v >= 0 for v in o["seconds"].values())
        assert set(o["error_estimate"]) == {"noise", "truncation", "total"}
        assert 0.0 < o["error_estimate"]["total"] < 0.5

    scene = open_blend(blend)
    vertices = {o["name"]: o["vertices"] for o in rep["objects"]}
    for name in ("Suzanne", "Ground"):
        obj = scene.objects[name]
        assert len(obj.data.vertices) == vertices[name]
        relit = relit_colors(obj.data)
        assert np.all(np.isfinite(relit)) and relit.mean() > 0.05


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
