"""The chunk protocol as a user (or a render farm) runs it: `bake --chunk I/N
--chunk-out PART` in separate processes, `merge PARTS... --output OUT.blend`, and
`bake --workers N`; all give the bit-identical result of one process under a fixed
seed.  Runs `python cli.py ...` in subprocesses; files are inspected in-process."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from blender_helpers import module, select_only, uv_sphere

bpy = pytest.importorskip("bpy")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLI = os.path.join(ROOT, "cli.py")
TIMEOUT = 600
BAKE = ["--objects", "Ball,Ground", "--order", "4", "--rays", "96", "--seed", "5", "--noise-target", "0.005"]


def run_cli(args, cwd):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(cwd / "user_resources"))
    return subprocess.run([sys.executable, CLI, *args], cwd=str(cwd), env=env, capture_output=True,
                          text=True, timeout=TIMEOUT)


def ok(proc):
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def scene_file(ext, tmp_path_factory):
    demo = module(ext, "demo_scene")
    folder = tmp_path_factory.mktemp("chunks")
    bpy.ops.wm.read_homefile(use_empty=True)
    demo.make_world(bpy.context.scene, demo.bundled_hdri("forest"), rotation=(0.0, 0.0, 0.6))
    ball = uv_sphere("Ball", segments=16, rings=8, location=(0.0, 0.0, 1.1), color=(0.8, 0.5, 0.2))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=14, y_subdivisions=14, size=4.0)
    bpy.context.object.name = "Ground"
    select_only(bpy.context, [ball])
    path = folder / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False)
    bpy.ops.wm.read_homefile(use_empty=True)
    return path


def stored(path):
    """{object: (transfer bytes, relit bytes)} of a saved bake."""
    bpy.ops.wm.open_mainfile(filepath=str(path))
    out = {}
    for name in ("Ball", "Ground"):
        mesh = bpy.data.objects[name].data
        attrs = {}
        for a in mesh.color_attributes:
            if a.name.startswith(".prt_transfer_") or a.name == "prt_relit":
                buf = np.empty(len(a.data) * 4, dtype=np.float32)
                a.data.foreach_get("color", buf)
                attrs[a.name] = buf
        meta = json.loads(mesh["_prt_lighting"])
        out[name] = (attrs, meta)
    bpy.ops.wm.read_homefile(use_empty=True)
    return out


@pytest.fixture(scope="module")
def single(scene_file):
    folder = scene_file.parent
    ok(run_cli(["bake", str(scene_file), *BAKE, "--output", str(folder / "one.blend"),
                "--report", str(folder / "one.json")], folder))
    return stored(folder / "one.blend"), json.loads((folder / "one.json").read_text())


def assert_same(a, b):
    assert a.keys() == b.keys()
    for name in a:
        attrs_a, meta_a = a[name]
        attrs_b, meta_b = b[name]
        assert sorted(attrs_a) == sorted(attrs_b)
        for k in attrs_a:
            assert np.array_equal(attrs_a[k], attrs_b[k]), f"{name} {k} differs"
        assert meta_a["bake_fingerprint"] == meta_b["bake_fingerprint"]


@pytest.mark.slow
def test_chunks_and_merge_equal_one_process(scene_file, single, tmp_path):
    parts = []
    for i in range(3):
        part = tmp_path / f"p{i}.npz"
        proc = ok(run_cli(["bake", str(scene_file), *BAKE, "--chunk", f"{i}/3", "--chunk-out", str(part)],
                          tmp_path))
        assert f"share {i}/3" in proc.stdout and part.is_file()
        parts.append(str(part))
    before = scene_file.read_bytes()
    out = tmp_path / "merged.blend"
    # any order of the parts; the .blend comes from the parts' header
    ok(run_cli(["merge", parts[2], parts[0], parts[1], "--output", str(out),
                "--report", str(tmp_path / "m.json")], tmp_path))
    assert scene_file.read_bytes() == before
    assert_same(single[0], stored(out))
    rep = json.loads((tmp_path / "m.json").read_text())
    one = {o["name"]: o for o in single[1]["objects"]}
    for o in rep["objects"]:
        assert o["rays_cast"] == one[o["name"]]["rays_cast"] > 0
        assert o["leave_out"] == one[o["name"]]["leave_out"]
        assert o["merged_parts"] == 3
        # The error estimate is drawn per share (a stratum per share that holds the
        # object's vertices, cast in the chunk processes; the merge casts nothing):
        # its own sample, not the single one's, but an estimate of the same error.
        d, d1 = o["error_estimate_detail"], one[o["name"]]["error_estimate_detail"]
        assert d["method"] == "replicates" and d["strata"] in (2, 3)
        assert abs(d["vertices"] - d1["vertices"]) <= 3 and d["rays_cast"] > 0
        assert 0.5 < o["error_estimate"]["total"] / one[o["name"]]["error_estimate"]["total"] < 2.0


@pytest.mark.slow
def test_workers_equal_one_process(scene_file, single, tmp_path):
    out = tmp_path / "par.blend"
    ok(run_cli(["bake", str(scene_file), *BAKE, "--workers", "2", "--output", str(out),
                "--report", str(tmp_path / "w.json")], tmp_path))
    assert_same(single[0], stored(out))
    # a non-default option reaches the workers and the merge (every setting travels)
    out2 = tmp_path / "par2.blend"
    ok(run_cli(["bake", str(scene_file), *BAKE, "--first-rays", "16", "--suns", "OFF", "--workers", "2",
                "--output", str(out2)], tmp_path))
    ok(run_cli(["bake", str(scene_file), *BAKE, "--first-rays", "16", "--suns", "OFF",
                "--output", str(tmp_path / "one2.blend")], tmp_path))
    assert_same(stored(tmp_path / "one2.blend"), stored(out2))
    rep = json.loads((tmp_path / "w.json").read_text())
    assert rep["workers"]["count"] == 2 and len(rep["workers"]["parts"]) == 2
    # `python cli.py bake FILE --workers 2` starts its worker before importing bpy,
    # on the file itself, with an even split
    assert rep["workers"]["started_early"] is True
    assert [p["chunk"] for p in rep["workers"]["parts"]] == [
        ",".join(str(i) for i in range(k, 32, 2)) + "/32" for k in (0, 1)]
    assert [o["rays_cast"] for o in rep["objects"]] == [o["rays_cast"] for o in single[1]["objects"]]
    assert sum(p["rays_cast"] for p in rep["workers"]["parts"]) > 0


@pytest.mark.slow
def test_interreflected_workers_are_refused_before_any_worker_starts(scene_file, tmp_path):
    proc = run_cli(["bake", str(scene_file), *BAKE[:2], "--mode", "INTERREFLECTED", "--rays", "16",
                    "--workers", "2", "--output", str(tmp_path / "x.blend")], tmp_path)
    assert proc.returncode == 2 and "support SHADOWED and UNSHADOWED only" in proc.stderr
    assert "Saved copy" not in proc.stdout and not (tmp_path / "x.blend").exists()


def test_merge_refuses_bad_parts(scene_file, tmp_path):
    p0, p1 = tmp_path / "p0.npz", tmp_path / "p1.npz"
    for i, p in enumerate((p0, p1)):
        ok(run_cli(["bake", str(scene_file), *BAKE, "--chunk", f"{i}/2", "--chunk-out", str(p)], tmp_path))
    proc = run_cli(["merge", str(p0), "--output", str(tmp_path / "x.blend")], tmp_path)
    assert proc.returncode == 2 and "Missing shares of 2: 1/2" in proc.stderr
    proc = run_cli(["merge", str(p0), str(p0), str(p1), "--output", str(tmp_path / "x.blend")], tmp_path)
    assert proc.returncode == 2 and "given twice" in proc.stderr
    (tmp_path / "junk.npz").write_bytes(b"not a part")
    proc = run_cli(["merge", str(tmp_path / "junk.npz"), "--output", str(tmp_path / "x.blend")], tmp_path)
    assert proc.returncode == 2 and "not a PRT bake part" in proc.stderr
    # the scene changed after the shares were baked: refused, nothing saved
    bpy.ops.wm.open_mainfile(filepath=str(scene_file))
    bpy.data.objects["Ground"].location.z -= 0.2
    moved = tmp_path / "moved.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(moved), check_existing=False)
    bpy.ops.wm.read_homefile(use_empty=True)
    proc = run_cli(["merge", str(p0), str(p1), "--blend", str(moved), "--output", str(tmp_path / "x.blend")],
                   tmp_path)
    assert proc.returncode == 2 and "changed since" in proc.stderr
    assert not (tmp_path / "x.blend").exists()
    proc = run_cli(["bake", str(scene_file), *BAKE, "--chunk", "2/2", "--chunk-out", str(p0)], tmp_path)
    assert proc.returncode == 2 and "0 <= I < N" in proc.stderr
    proc = run_cli(["bake", str(scene_file), *BAKE, "--chunk", "0/2"], tmp_path)
    assert proc.returncode == 2 and "go together" in proc.stderr


def test_share_ids_cover_every_vertex_once(ext):
    P = module(ext, "parts")
    bake_input_error = module(ext, "errors").BakeInputError
    for nv, n, off in ((1, 1, 0), (1000, 3, 0), (1000, 3, 5), (130, 8, 2)):
        ids = np.concatenate([P.share_ids(nv, i, n, off) for i in range(n)])
        assert np.array_equal(np.sort(ids), np.arange(nv))
    # several shares at once are the union of the single ones
    both = P.share_ids(5000, (1, 4), 6, 3)
    assert np.array_equal(both, np.sort(np.concatenate([P.share_ids(5000, i, 6, 3) for i in (1, 4)])))
    assert P.parse_chunk("2/5") == ((2,), 5) and P.parse_chunk("3-5/8") == ((3, 4, 5), 8)
    assert P.parse_chunk("1,6/8") == ((1, 6), 8) and P.format_chunk((3, 4, 5), 8) == "3-5/8"
    for bad in ("3", "5/5", "-1/4", "2-9/8", "a/b"):
        with pytest.raises(bake_input_error):
            P.parse_chunk(bad)


def test_split_shares_give_this_process_its_head_start(ext):
    C = module(ext, "command_line.workers")
    for workers, verts, rays in ((2, 15000, 256), (2, 15000, 4096), (3, 100, 16), (4, 10 ** 6, 1024)):
        own, theirs, n = C.split_shares(workers, verts, rays)
        assert n == 16 * workers and len(theirs) == workers - 1 and all(theirs)
        assert sorted(own + sum(theirs, [])) == list(range(n))
        assert len(own) >= n / workers - 1          # never less than an even share
    # a short bake gives this process more; a long one about an even split
    short = len(C.split_shares(2, 15000, 64)[0])
    long_ = len(C.split_shares(2, 15000, 8192)[0])
    assert short > long_ >= 16


@pytest.mark.slow
def test_workers_started_by_the_bake_equal_one_process(scene_file, single, tmp_path):
    """With bpy already imported (as inside Blender), the bake itself starts its
    worker, on a saved copy of the scene, with a head-start split."""
    out = tmp_path / "late.blend"
    code = ("import runpy, sys; import bpy; sys.argv = sys.argv[1:]; "
            "runpy.run_path(sys.argv[0], run_name='__main__')")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user_resources"))
    ok(subprocess.run([sys.executable, "-c", code, CLI, "bake", str(scene_file), *BAKE, "--workers", "2",
                       "--output", str(out), "--report", str(tmp_path / "late.json")],
                      cwd=str(tmp_path), env=env, capture_output=True, text=True, timeout=TIMEOUT))
    assert_same(single[0], stored(out))
    rep = json.loads((tmp_path / "late.json").read_text())
    assert rep["workers"]["started_early"] is False and len(rep["workers"]["parts"]) == 2


@pytest.mark.slow
def test_auto_order_chunks_equal_one_process(scene_file, tmp_path):
    auto = ["--objects", "Ball,Ground", "--order", "auto", "--tolerance", "0.03", "--rays", "48"]
    ok(run_cli(["bake", str(scene_file), *auto, "--output", str(tmp_path / "one.blend")], tmp_path))
    parts = [str(tmp_path / f"p{i}.npz") for i in range(2)]
    for i, part in enumerate(parts):
        ok(run_cli(["bake", str(scene_file), *auto, "--chunk", f"{i}/2", "--chunk-out", part], tmp_path))
    ok(run_cli(["merge", *parts, "--output", str(tmp_path / "m.blend")], tmp_path))
    one, merged = stored(tmp_path / "one.blend"), stored(tmp_path / "m.blend")
    assert_same(one, merged)
    assert one["Ball"][1]["order_requested"] == "AUTO" and one["Ball"][1]["order"] > 1
