"""The installable extension: `python cli.py build` makes per-platform zips with
Blender's own extension tool; each is checked for what it holds, and the one for
this machine is installed into a clean bpy (a subprocess with its own user
folder) with `package_install_files`, enabled, and baked from the installed
copy, once with the bundled OpenEXR and embreex (the HDRI read by OpenEXR, the
rays cast by Embree) and once with both hidden (Blender's image loader and
Blender's BVHTree)."""
import hashlib
import json
import os
import re
import subprocess
import sys
import tomllib

import pytest

pytest.importorskip("bpy")

from tools import extension_build as eb  # noqa: E402  (pure Python, no bpy at import)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MANIFEST = os.path.join(ROOT, "blender_manifest.toml")


def _sha1(path):
    with open(path, "rb") as f:
        return hashlib.sha1(f.read()).hexdigest()


def _manifest():
    with open(MANIFEST, "rb") as f:
        return tomllib.load(f)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Run the real command once; returns (out_dir, {platform: zip_contents}, log)."""
    out = tmp_path_factory.mktemp("dist")
    before = _sha1(MANIFEST)
    res = subprocess.run([sys.executable, os.path.join(ROOT, "cli.py"), "build", "--out", str(out)],
                         cwd=str(out), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert _sha1(MANIFEST) == before, "the build modified the checkout's manifest"
    zips = {}
    for name in os.listdir(out):
        info = eb.zip_contents(os.path.join(out, name))
        info["path"] = os.path.join(out, name)
        zips[info["platforms"][0]] = info
    return out, zips, res.stdout


def test_one_zip_per_platform_named_by_blender(built):
    out, zips, _ = built
    m = _manifest()
    expected = {f"{m['id']}-{m['version']}-{p.replace('-', '_')}.zip" for p in eb.PLATFORMS}
    assert set(os.listdir(out)) == expected
    assert set(zips) == {"linux-x64", "windows-x64", "macos-arm64", "macos-x64"}


def _expected_sources():
    """Every file that should ship: the package's Python sources, the Flamenco
    job type (farm/flamenco/prt_bake.js) beside the client that submits it, and the
    web viewer that export copies (viewer/: its page, script and three.js)."""
    files = {"__init__.py", "cli.py", "live.py", "properties.py", "blender_manifest.toml"}
    for folder, _, names in os.walk(os.path.join(ROOT, "viewer")):
        files.update(os.path.relpath(os.path.join(folder, n), ROOT).replace(os.sep, "/") for n in names)
    for top in ("core", "blender", "bake", "command_line", "evaluation", "operators", "panels", "farm"):
        for folder, dirs, names in os.walk(os.path.join(ROOT, top)):
            dirs[:] = [d for d in dirs if d != "__pycache__"]
            for n in names:
                if n.endswith((".py", ".js")):
                    files.add(os.path.relpath(os.path.join(folder, n), ROOT).replace(os.sep, "/"))
    return files


def test_zip_holds_the_sources_and_no_dev_files(built):
    _, zips, _ = built
    sources = _expected_sources()
    for platform, info in zips.items():
        files = set(info["files"])
        non_wheels = {f for f in files if not f.startswith("wheels/")}
        assert non_wheels == sources, (platform, sorted(non_wheels ^ sources))
        for f in files:
            assert not re.search(r"(^|/)(tests|\.ci|benchmarks|tools|docs|__pycache__)/", f), f
            assert not os.path.basename(f).startswith("."), f
            assert not f.endswith((".md", ".pyc", ".zip", ".blend", ".blend1")), f
        assert eb.check_zip(info) == [], platform


def test_wheels_present_where_intended(built):
    _, zips, _ = built
    want = {"linux-x64": "manylinux", "windows-x64": "win_amd64",
            "macos-arm64": "arm64", "macos-x64": "x86_64"}
    versions = {}
    for platform, info in zips.items():
        wheels = [os.path.basename(w) for w in info["wheels"]]
        for dist in ("openexr", "embreex"):
            tags = sorted(eb.parse_wheel(w)["py"] for w in wheels if eb.parse_wheel(w)["dist"].lower() == dist)
            assert tags == ["cp311", "cp313"], (platform, dist, wheels)
        for w in wheels:
            d = eb.parse_wheel(w)
            assert d["dist"].lower() in ("openexr", "embreex") and want[platform] in d["plat"], (platform, w)
            versions.setdefault(d["dist"].lower(), set()).add(d["ver"])
        assert not any("numpy" in w.lower() for w in info["files"])
        gen = info["manifest"]["build"]["generated"]
        assert gen["platforms"] == [platform]
        assert sorted(os.path.basename(w) for w in gen["wheels"]) == sorted(wheels)
        assert info["manifest"]["blender_version_min"] == _manifest()["blender_version_min"]
    assert all(len(v) == 1 for v in versions.values()) and len(versions) == 2


def test_checkout_manifest_rules_and_no_committed_wheels():
    m = _manifest()
    assert "wheels" not in m and "platforms" not in m          # generated at build time
    assert re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", m["id"])
    assert len(m["tagline"]) <= 64 and not m["tagline"].endswith(".")
    assert re.fullmatch(r"\d+\.\d+\.\d+", m["blender_version_min"])
    for key, reason in m["permissions"].items():
        assert len(reason) <= 64 and not reason.endswith("."), key
    assert "files" in m["permissions"]
    res = subprocess.run(["git", "ls-files", "*.whl", "*.zip"], cwd=ROOT, capture_output=True, text=True)
    if res.returncode == 0:
        assert res.stdout.strip() == ""
        ign = subprocess.run(["git", "check-ignore", "-q", "build/wheels/x.whl"], cwd=ROOT)
        assert ign.returncode == 0, "the wheel cache must be ignored by git"


def test_checkout_validates_with_blender_ext():
    """The checkout itself is a valid extension source (no wheels listed)."""
    tool, tags = eb.blender_ext_tool()
    res = subprocess.run([sys.executable, tool, "validate", ROOT, "--valid-tags", tags],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


# --------------------------------------------------------------------------
# Installed into a clean bpy

_PROBE = r'''
import importlib, importlib.machinery, json, logging, os, site, sys
zip_path, user_dir, work = sys.argv[1:4]
os.environ["BLENDER_USER_RESOURCES"] = user_dir

# The venv has OpenEXR and embreex too: only the copies the extension installed may
# be found, and only while the gate is open.
VENV_SITE = [os.path.realpath(p) for p in site.getsitepackages()]
class OpenEXRGate:
    open = False
    def find_spec(self, name, path=None, target=None):
        if name not in ("OpenEXR", "Imath", "embreex"):
            return None
        if not self.open:
            raise ModuleNotFoundError(f"{name} hidden by the test", name=name)
        paths = [p for p in sys.path if os.path.realpath(p) not in VENV_SITE]
        spec = importlib.machinery.PathFinder.find_spec(name, paths)
        if spec is None:
            raise ModuleNotFoundError(f"{name} not installed by the extension", name=name)
        return spec
gate = OpenEXRGate()
sys.meta_path.insert(0, gate)

records = []
class Keep(logging.Handler):
    def emit(self, record):
        records.append((record.levelname, record.getMessage()))

import bpy
out = {"blender": bpy.app.version_string, "python": list(sys.version_info[:2])}
res = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                               enable_on_install=True)
out["install"] = sorted(res)
name = "bl_ext.user_default.prt_lighting"
ext = importlib.import_module(name)
out["module_file"] = ext.__file__
import addon_utils
out["enabled"] = bool(addon_utils.check(name)[1])
logging.getLogger(name).addHandler(Keep())
logging.getLogger(name).setLevel(logging.INFO)
local = os.path.join(user_dir, "extensions", ".local")
out["installed_site_files"] = sorted(
    os.path.relpath(os.path.join(d, f), local) for d, _, fs in os.walk(local) for f in fs
    if f.startswith(("OpenEXR", "Imath", "embreex", "mesh_construction", "rtcore")))

demo = importlib.import_module(name + ".evaluation.demo_scene")
world = importlib.import_module(name + ".blender.world")
import numpy as np

def bake(tag):
    records.clear()
    scene, objects = demo.build(hdri="forest")
    for o in scene.objects:
        o.select_set(o in objects)
    bpy.context.view_layer.objects.active = objects[0]
    importlib.import_module(name + ".blender.cache").clear_all()
    bpy.ops.prt.bake(mode="SHADOWED", order=3, rays=32)
    mesh = objects[0].data
    attr = mesh.color_attributes["prt_relit"]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    _, info = world.world_lighting(scene, 3, cache=False)
    np.save(os.path.join(work, tag + ".npy"), buf)
    storage = importlib.import_module(name + ".blender.storage")
    return {"reader": info["reader"], "log": list(records), "vertices": len(mesh.vertices),
            "relit_mean": float(buf.reshape(-1, 4)[:, :3].mean()),
            "ray_engine": storage.read_meta(mesh)["last_bake"]["ray_engine"]}

out["hidden"] = bake("hidden")
gate.open = True
out["bundled"] = bake("bundled")
import OpenEXR
import embreex
out["openexr_file"] = OpenEXR.__file__
out["embreex_file"] = embreex.__file__
cli = importlib.import_module(name + ".cli")
out["cli_build_rc"] = cli.main(["build", "--out", os.path.join(work, "nope")])
# farm-submit runs from the installed copy, which holds the job type too
out["job_type_file"] = importlib.import_module(name + ".farm.submit").JOB_TYPE_FILE
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(work, "farm.blend"))
out["farm_submit_rc"] = cli.main(["farm-submit", os.path.join(work, "farm.blend"), "--manager",
                                  "http://127.0.0.1:9/"])
print("PROBE " + json.dumps(out))
# The bpy module before 5.0 crashes or hangs at exit after add-ons registered
# callbacks; the installed extension's compat module knows.
importlib.import_module(name + ".blender.compat").exit_process(0)
'''


@pytest.fixture(scope="module")
def installed(built, tmp_path_factory):
    _, zips, _ = built
    platform = eb.platform_of_this_machine()
    if platform not in zips:
        pytest.skip(f"no zip for this machine's platform {platform}")
    work = tmp_path_factory.mktemp("installed")
    user = work / "user"
    user.mkdir()
    script = work / "probe.py"
    script.write_text(_PROBE)
    env = {k: v for k, v in os.environ.items() if k not in ("BLENDER_USER_RESOURCES", "PYTHONPATH", "PRT_RAY_ENGINE")}
    res = subprocess.run([sys.executable, str(script), zips[platform]["path"], str(user), str(work)],
                         cwd=str(work), env=env, capture_output=True, text=True, timeout=600)
    line = next((ln for ln in res.stdout.splitlines() if ln.startswith("PROBE ")), None)
    assert res.returncode == 0 and line, res.stdout[-4000:] + res.stderr[-4000:]
    return json.loads(line[len("PROBE "):]), work, str(user), res


def test_installed_copy_is_enabled_and_not_the_checkout(installed):
    out, _, user, _ = installed
    assert out["install"] == ["FINISHED"] and out["enabled"]
    assert os.path.realpath(out["module_file"]).startswith(os.path.realpath(user))
    assert not os.path.realpath(out["module_file"]).startswith(ROOT + os.sep)


def test_only_the_wheel_for_this_python_is_installed(installed):
    out, _, user, _ = installed
    cp = "cpython-{}{}".format(*out["python"])
    so = [f for f in out["installed_site_files"] if f.endswith((".so", ".pyd"))]
    openexr = [f for f in so if "OpenEXR" in f]
    embree = [f for f in so if "embreex" in f]
    assert len(openexr) == 1 and cp in openexr[0], out["installed_site_files"]
    assert len(embree) == 3 and all(cp in f for f in embree), out["installed_site_files"]
    assert os.path.realpath(out["openexr_file"]).startswith(os.path.realpath(user))
    assert os.path.realpath(out["embreex_file"]).startswith(os.path.realpath(user))


def test_bake_from_installed_copy_with_both_exr_readers(installed):
    import numpy as np
    out, work, _, _ = installed
    hidden, bundled = out["hidden"], out["bundled"]
    assert hidden["reader"] == "blender" and bundled["reader"] == "OpenEXR"
    assert hidden["ray_engine"] == "BVHTREE" and bundled["ray_engine"] == "EMBREE"
    assert any(lvl == "WARNING" and "OpenEXR" in msg and "Blender" in msg for lvl, msg in hidden["log"]), \
        hidden["log"]
    assert any("read with OpenEXR" in msg for _, msg in bundled["log"]), bundled["log"]
    a, b = np.load(work / "hidden.npy"), np.load(work / "bundled.npy")
    assert a.size == 4 * hidden["vertices"] and np.all(np.isfinite(a)) and a.max() > 0.0
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_build_is_refused_from_the_installed_copy(installed):
    out, _, _, res = installed
    assert out["cli_build_rc"] == 2
    assert "source checkout" in res.stderr


def test_farm_submit_runs_from_the_installed_copy(installed):
    out, _, user, res = installed
    assert os.path.isfile(out["job_type_file"])
    assert os.path.realpath(out["job_type_file"]).startswith(os.path.realpath(user))
    # the selected meshes of the saved demo scene, then a Manager that is not there
    assert out["farm_submit_rc"] == 2
    assert "prt farm-submit: error: cannot reach the Flamenco Manager at http://127.0.0.1:9/" in res.stderr
