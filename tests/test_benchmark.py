"""`prt benchmark`: error against run time, end to end on a small scene.

Tiny settings (Suzanne without subdivision over an 8x8 grid, the exact
reference at 16x32 texels, orders 2 and 5, 8 and 64 rays, Cycles at 4 and 16
samples) keep it to a few tens of seconds.  Measured here (deterministic: fixed
seeds), rel_rmse against the exact reference: order 2 27% (8 rays) and 25% (64),
order 5 17% and 5.8%; Cycles 19% at 4 spp and 8.7% at 16.
"""
import csv
import json
import struct

import numpy as np
import pytest

from blender_helpers import module

bpy = pytest.importorskip("bpy")

REQUIRED = ["order", "rays", "mode", "seconds", "relight_ms", "rays_cast", "rel_rmse",
            "max_rel_err", "error_estimate"]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def small_scene(ext, path):
    demo = module(ext, "demo_scene")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    demo.make_world(scene, demo.bundled_hdri("forest"), rotation=(0.0, 0.0, 0.6))
    demo.suzanne_over_plane(grid=8)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))


def png_size(data):
    assert data[:8] == PNG_SIGNATURE, "not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def bench(ext, tmp_path_factory):
    """Run the benchmark once through the CLI; the tests read its files."""
    tmp = tmp_path_factory.mktemp("bench")
    blend = tmp / "small.blend"
    small_scene(ext, blend)
    out = tmp / "out"
    code = ext.cli.main(["benchmark", str(blend), "--objects", "Suzanne,Ground", "--orders", "2,5",
                         "--rays", "8,64", "--reference", "exact", "--resolution", "16x32",
                         "--cycles-samples", "4,16", "--out", str(out)])
    assert code == 0
    with open(out / "benchmark.csv", newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames
        rows = list(reader)
    return {"out": out, "header": header, "rows": rows,
            "json": json.loads((out / "benchmark.json").read_text())}


def _prt(rows, order, rays):
    (row,) = [r for r in rows if r["mode"] == "SHADOWED" and int(r["order"]) == order
              and int(r["rays"]) == rays]
    return row


def test_writes_all_three_files(bench):
    for name in ("benchmark.csv", "benchmark.json", "error_vs_time.png"):
        assert (bench["out"] / name).stat().st_size > 100, name


def test_csv_has_the_columns_and_one_row_per_bake(bench):
    assert set(REQUIRED) <= set(bench["header"])
    rows = bench["rows"]
    assert sorted((r["mode"], int(r["order"]), int(r["rays"])) for r in rows) == [
        ("CYCLES", 0, 4), ("CYCLES", 0, 16),
        ("SHADOWED", 2, 8), ("SHADOWED", 2, 64), ("SHADOWED", 5, 8), ("SHADOWED", 5, 64)]
    for r in rows:
        for col in ("seconds", "relight_ms", "rel_rmse", "max_rel_err"):
            v = float(r[col])
            assert np.isfinite(v) and v > 0, (col, r)
        assert float(r["max_rel_err"]) >= float(r["rel_rmse"])
        if r["mode"] == "SHADOWED":
            est = float(r["error_estimate"])
            assert 0 < est < 1
            # the bake cast rays, at most the budget on the 507 + 81 vertices
            assert 0 < int(r["rays_cast"]) <= 588 * int(r["rays"])
        else:
            assert r["error_estimate"] == ""
            # Cycles bakes again for every change of lighting: its relight is the bake
            assert float(r["relight_ms"]) == pytest.approx(1000 * float(r["seconds"]), rel=1e-3)


def test_error_falls_as_order_and_rays_grow(bench):
    rows = bench["rows"]
    err = {(o, n): float(_prt(rows, o, n)["rel_rmse"]) for o in (2, 5) for n in (8, 64)}
    assert err[5, 64] < 0.6 * err[2, 64]        # order: measured 5.8% against 25%
    assert err[5, 64] < 0.6 * err[5, 8]         # rays: 5.8% against 17%
    assert err[2, 64] <= err[2, 8]              # order 2 is truncation-bound: 25% against 27%
    cyc = {int(r["rays"]): float(r["rel_rmse"]) for r in rows if r["mode"] == "CYCLES"}
    assert cyc[16] < 0.7 * cyc[4]               # Cycles noise: 8.7% against 19%


def test_estimates_track_the_measured_error(bench):
    for r in bench["rows"]:
        if r["mode"] == "SHADOWED":
            ratio = float(r["error_estimate"]) / float(r["rel_rmse"])
            assert 0.5 < ratio < 2.0, r


def test_json_has_rows_machine_scene_and_the_references_own_error(bench):
    doc = bench["json"]
    assert len(doc["rows"]) == len(bench["rows"])
    assert set(REQUIRED) <= set(doc["columns"])
    m = doc["machine"]
    assert m["nproc"] >= 1 and m["date"] and m["python"] and m["blender"]
    names = [o["name"] for o in doc["scene"]["objects"]]
    assert names == ["Suzanne", "Ground"]
    assert [o["vertices"] for o in doc["scene"]["objects"]] == [507, 81]
    assert doc["scene"]["world"]["image"] == "forest.exr"
    ref = doc["reference"]
    assert ref["kind"] == "exact" and ref["resolution"] == [16, 32]
    assert 0 < ref["own_error"]["rel_rmse"] < 0.1          # 8x16 against 16x32 texels
    for row in doc["rows"]:
        assert set(row["objects"]) == {"Suzanne", "Ground"}
        if row["mode"] == "SHADOWED":
            # the stage breakdown of the bake, and it adds up to the bake's wall time
            assert {"world_capture", "world_projection", "bvh_build", "rays", "relight",
                    "attribute_writes", "error_estimate"} <= set(row["stages"])
            assert abs(row["stages_unaccounted"]) < 0.1 * row["seconds"] + 0.05


def test_png_is_a_real_plot_with_axes(bench):
    doc = bench["json"]
    plot = doc["plot"]
    assert plot["axes"] == 1 and plot["xscale"] == "log" and plot["yscale"] == "log"
    assert {"PRT order 2", "PRT order 5", "Cycles bake"} <= set(plot["lines"])
    data = (bench["out"] / "error_vs_time.png").read_bytes()
    w, h = png_size(data)
    assert (w, h) == tuple(plot["size_px"])
    import matplotlib.image as mpimg
    img = mpimg.imread(str(bench["out"] / "error_vs_time.png"))[..., :3]
    assert img.shape[:2] == (h, w)
    gray = img.mean(axis=2)
    assert gray.var() > 1e-3, "a flat image"
    dark = gray < 0.3
    # the axes box: long dark vertical and horizontal lines (the spines)
    assert (dark.mean(axis=0) > 0.5).sum() >= 2, "no vertical axis lines"
    assert (dark.mean(axis=1) > 0.5).sum() >= 2, "no horizontal axis lines"
    # and coloured data lines (viridis), not only black and white
    sat = img.max(axis=2) - img.min(axis=2)
    assert (sat > 0.3).mean() > 0.002


def test_the_open_file_without_a_file_argument(ext, bench, tmp_path):
    """As `blender small.blend -c prt benchmark ...`: the open file, its selected meshes."""
    bpy.ops.wm.open_mainfile(filepath=str(bench["out"].parent / "small.blend"))
    out = tmp_path / "open"
    code = ext.cli.main(["benchmark", "--orders", "2", "--rays", "8", "--resolution", "8x16",
                         "--cycles-samples", "none", "--no-reference-noise", "--out", str(out)])
    assert code == 0
    doc = json.loads((out / "benchmark.json").read_text())
    assert doc["scene"]["file"].endswith("small.blend")
    assert [o["name"] for o in doc["scene"]["objects"]] == ["Ground"]     # selected when saved


def test_demo_scene_without_a_file(ext, tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)            # no file open: the demo scene
    out = tmp_path / "demo"
    code = ext.cli.main(["benchmark", "--orders", "2", "--rays", "8", "--resolution", "8x16",
                         "--cycles-samples", "none", "--no-reference-noise", "--out", str(out)])
    assert code == 0
    doc = json.loads((out / "benchmark.json").read_text())
    assert [o["name"] for o in doc["scene"]["objects"]] == ["Suzanne", "Ground"]
    assert [r["mode"] for r in doc["rows"]] == ["SHADOWED"]
    assert "own_error" not in doc["reference"]


@pytest.mark.parametrize("argv, message", [
    (["--reference", "photon:3"], "unknown reference"),
    (["--orders", "2,x"], "--orders"),
    (["--rays", "0"], "--rays"),
    (["--resolution", "64"], "--resolution"),
    (["--bake-option", "nope"], "KEY=VALUE"),
])
def test_bad_arguments_fail_clearly(ext, tmp_path, capsys, argv, message):
    code = ext.cli.main(["benchmark", "--out", str(tmp_path)] + argv)
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "benchmark.csv").exists()
