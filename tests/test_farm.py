"""The prt-bake Flamenco job type (farm/flamenco/prt_bake.js) on a real farm: a
headless Flamenco 3.9 Manager and two Workers on loopback (tests/flamenco_farm.py),
whose "Blender" is tests/farm_blender_standin.py, the same command line run through
cli.py.  Jobs go in through `prt farm-submit` and farm/submit.py.  Skips where the
Flamenco binaries (<repo>/../shared/flamenco) are absent.

The jobs are submitted before the Workers start: a Worker that finds no task waits
20 s before it asks again.  Each task costs a Worker about 5 s more (Flamenco waits
2 s after a task and 3 s before it asks for the next), so the jobs are few."""
import os
import subprocess
import sys

import pytest

import flamenco_farm
from blender_helpers import module
from flamenco_farm import submit

REASON = flamenco_farm.missing_binaries()
pytestmark = pytest.mark.skipif(REASON is not None, reason=REASON or "")

bpy = pytest.importorskip("bpy")

from test_chunks import CLI, assert_same, ok, run_cli, scene_file, stored  # noqa: E402,F401

TIMEOUT = 240
OBJECTS = "Ball,Ground"


@pytest.fixture(scope="module")
def farm(tmp_path_factory):
    """A Manager now; the Workers come with `jobs`. Ended by the processes' ids
    afterwards, also when a test failed."""
    f = flamenco_farm.Farm(tmp_path_factory.mktemp("farm"))
    try:
        f.start_manager()
        yield f
    finally:
        pids = f.pids()
        assert f.stop() == []
        for name, pid in pids.items():          # each one gone, by its id
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)


def farm_submit(farm, *args):
    """`python cli.py farm-submit ...` against the farm, running (a Popen)."""
    cmd = [sys.executable, CLI, "farm-submit", "--manager", farm.url, *args]
    return subprocess.Popen(cmd, cwd=farm.folder, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def submitted(proc):
    """The id farm-submit printed (at once, before it waits)."""
    seen = []
    for line in proc.stdout:
        if line.startswith("submitted job "):
            return line.split()[2]
        seen.append(line)
    raise AssertionError(f"farm-submit did not submit: {''.join(seen)}\n{proc.stderr.read()}")


def finished(proc):
    out, err = proc.communicate(timeout=TIMEOUT)
    return proc.returncode, out, err


@pytest.fixture(scope="module")
def jobs(farm, scene_file):
    """Two jobs with their outputs in one folder, then two Workers:
    baked: no shares, no bake options (the job type's defaults), `farm-submit --wait`;
    missing: 2 shares naming an object that is not in the file, `farm-submit --wait`."""
    out = os.path.join(farm.shared, "out")
    procs = {}
    try:
        procs["baked"] = farm_submit(farm, str(scene_file), "--objects", OBJECTS,
                                     "--output", os.path.join(out, "baked.blend"), "--wait", "--timeout", str(TIMEOUT))
        procs["missing"] = farm_submit(farm, str(scene_file), "--objects", "Ball,Nope", "--shares", "2",
                                       "--bake-args=--rays 16 --suns 'OFF'", "--output",
                                       os.path.join(out, "missing.blend"), "--wait", "--timeout", str(TIMEOUT))
        ids = {name: submitted(p) for name, p in procs.items()}
        farm.start_workers(2)
        yield {"ids": ids, "procs": procs, "out": out}
    finally:
        for p in procs.values():        # a farm-submit still waiting (a failed test)
            if p.poll() is None:
                p.kill()
            p.communicate()


@pytest.fixture(scope="module")
def one_process(scene_file):
    """The same bake (the defaults) in one process."""
    folder = scene_file.parent
    ok(run_cli(["bake", str(scene_file), "--objects", OBJECTS, "--output", str(folder / "defaults.blend")], folder))
    return stored(folder / "defaults.blend")


def test_farm_bake_with_the_defaults_equals_one_process(farm, jobs, one_process):
    code, out, err = finished(jobs["procs"]["baked"])
    assert code == 0, f"{out}\n{err}"
    job = farm.manager.job(jobs["ids"]["baked"])
    s = job["settings"]
    merged = os.path.join(jobs["out"], "baked.blend")
    assert s["shares"] == 8 and s["bake_args"] == "" and s["output"] == merged
    assert f"completed; saved {merged}" in out
    assert_same(one_process, stored(merged))
    tasks = farm.manager.tasks(job["id"])
    assert sorted(t["name"] for t in tasks) == sorted([f"bake share {i}/8" for i in range(8)] + ["merge 8 shares"])
    assert {t["worker"]["name"] for t in tasks} == {"worker-0", "worker-1"}
    # its own parts folder (named by the output, the time and the job's id), its parts only
    parts = s["parts"]
    assert os.path.dirname(parts) == os.path.join(jobs["out"], "prt_parts")
    assert os.path.basename(parts).startswith("baked_") and parts.endswith(job["id"][:8])
    assert sorted(os.listdir(parts)) == sorted(f"share_{i}.npz" for i in range(8))


def test_missing_object_fails_the_job_with_the_cli_message(farm, jobs):
    code, out, err = finished(jobs["procs"]["missing"])
    assert code == 1, f"{out}\n{err}"
    job = farm.manager.job(jobs["ids"]["missing"])
    assert job["status"] == "failed"
    message = "prt bake: error: no object named Nope in the scene"
    failed = submit.failed_tasks(farm.manager, job["id"])
    assert failed and all(t["name"].startswith("bake share ") for t, _ in failed)
    assert message in farm.manager.log_tail(failed[0][0]["id"])     # the task's log on the Manager
    assert message in out and "failed on worker worker-" in out      # and what farm-submit says
    assert not os.path.exists(os.path.join(jobs["out"], "missing.blend"))
    # the bake options reached the share's command line, split as a shell would
    command = farm.manager.request("GET", f"api/v3/tasks/{failed[0][0]['id']}")["commands"][0]
    args = command["parameters"]["args"]
    assert args[:5] == ["--command", "prt", "bake", "--objects", "Ball,Nope"]
    assert args[5:9] == ["--rays", "16", "--suns", "OFF"] and args[9] == "--chunk"
    # two jobs, one output folder: each its own parts folder
    baked_parts = farm.manager.job(jobs["ids"]["baked"])["settings"]["parts"]
    assert job["settings"]["parts"] != baked_parts
    assert os.path.dirname(job["settings"]["parts"]) == os.path.dirname(baked_parts)


@pytest.mark.parametrize("settings, message", [
    ({"shares": 0}, "shares: the number of bake tasks must be a whole number of at least 1, got 0"),
    ({"shares": "many"}, 'shares: the number of bake tasks must be a whole number of at least 1, got "many"'),
    ({"shares": 300}, "shares: 300 bake tasks is more than 256"),
    ({"objects": " , "}, "objects: name the meshes to bake, comma-separated"),
    ({"objects": "Ball,Ball"}, "objects: 'Ball' is named twice"),
    ({"bake_args": "--chunk 1/2"}, "bake_args: '--chunk' would set --chunk, which the job sets itself"),
    ({"bake_args": "--order 3 --out=x.blend"}, "bake_args: '--out=x.blend' would set --output"),
    ({"bake_args": "--mode INTERREFLECTED"}, "--mode INTERREFLECTED cannot be baked in shares"),
    ({"bake_args": "--order 'five"}, "bake_args: cannot split"),
    ({"bake_args": 5}, "bake_args: expected text, got 5"),
    ({"output": "/tmp/x.png"}, "output: '/tmp/x.png' is not a .blend file name"),
    ({"output": "SCENE"}, "output: give another path than blendfile"),
    ({"blendfile": ""}, "blendfile: give the .blend to bake"),
    ({"blendfile": "/tmp/scene.txt"}, "blendfile: '/tmp/scene.txt' is not a .blend file"),
    ({"blendfile": "scenes/a.blend"}, "blendfile: 'scenes/a.blend' is a relative path; give the full path"),
    ({"output": "out.blend"}, "output: 'out.blend' is a relative path"),
])
def test_the_job_type_checks_every_setting(farm, scene_file, settings, message):
    s = {"blendfile": str(scene_file), "objects": OBJECTS,
         "output": os.path.join(farm.shared, "never", "x.blend"), **settings}
    if s["output"] == "SCENE":
        s["output"] = str(scene_file)
    with pytest.raises(submit.FarmError) as exc:
        farm.manager.submit(submit.new_job("refused", s))
    assert str(exc.value).startswith("the Manager refused the job: ") and message in str(exc.value)
    assert " at compileJob (" not in str(exc.value)      # the engine's position is cut off


def paused(farm, settings):
    """Submit a job that no Worker takes (initial status paused): its compiled form."""
    job = dict(submit.new_job("paused", settings), initial_status="paused")
    return farm.manager.submit(job)


def test_the_job_type_fills_in_defaults_and_compiles_one_task_per_share(farm):
    job = paused(farm, {"blendfile": "{jobs}/shot/scene.flamenco.blend", "objects": " Ball , Ground,"})
    assert job["status"] == "paused"
    s = job["settings"]
    assert (s["objects"], s["shares"], s["bake_args"]) == ("Ball,Ground", 8, "")
    assert s["output"] == "{jobs}/shot/scene_prt.blend"       # beside the file, '.flamenco' dropped
    assert s["parts"].startswith("{jobs}/shot/prt_parts/scene_prt_") and s["parts"].endswith(job["id"][:8])
    tasks = {t["name"]: farm.manager.request("GET", f"api/v3/tasks/{t['id']}")
             for t in farm.manager.tasks(job["id"])}
    parts = [f"{s['parts']}/share_{i}.npz" for i in range(8)]
    for i in range(8):
        (command,) = tasks[f"bake share {i}/8"]["commands"]
        assert command["name"] == "blender-render"
        p = command["parameters"]
        assert (p["exe"], p["exeArgs"], p["argsBefore"], p["blendfile"]) == (
            "{blender}", "{blenderArgs}", [], "{jobs}/shot/scene.flamenco.blend")
        assert p["args"] == ["--command", "prt", "bake", "--objects", "Ball,Ground",
                             "--chunk", f"{i}/8", "--chunk-out", parts[i]]
    (command,) = tasks["merge 8 shares"]["commands"]
    assert command["parameters"]["blendfile"] == ""            # merge opens --blend itself
    assert command["parameters"]["args"] == ["--command", "prt", "merge", *parts, "--blend",
                                             "{jobs}/shot/scene.flamenco.blend", "--output", s["output"]]
    # a Windows path is a full path too
    assert paused(farm, {"blendfile": "C:\\proj\\a.blend", "objects": "Ball"})["settings"]["output"] == \
        "C:/proj/a_prt.blend"


def test_farm_submit_says_what_is_wrong(farm, scene_file, tmp_path):
    proc = subprocess.run([sys.executable, CLI, "farm-submit", str(scene_file), "--manager", farm.url,
                           "--objects", OBJECTS, "--shares", "0"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "prt farm-submit: error: the Manager refused the job: shares: " in proc.stderr
    # another job type name: the Manager does not know it, and the message says how to install it
    with pytest.raises(submit.FarmError, match=r"it has no job type 'prt-nope': install prt_bake.js "
                                                r"\(in the extension's farm/flamenco/ folder\) into the Manager's"):
        farm.manager.submit(submit.new_job("x", {"blendfile": str(scene_file)}, job_type="prt-nope"))
    with pytest.raises(submit.FarmError, match="cannot reach the Flamenco Manager at http://127.0.0.1:9/"):
        submit.Manager("http://127.0.0.1:9/", timeout=2).version()


def test_farm_submit_takes_the_selected_meshes(ext, farm, scene_file, capsys):
    cli, command = module(ext, "cli"), module(ext, "farm.command")
    try:
        assert command.selected_meshes(str(scene_file)) == "Ball"      # the file's selection
        bpy.data.objects["Ground"].select_set(True)
        bpy.data.objects["Ground"].name = "Ground, east"
        with pytest.raises(command.submit.FarmError, match="'Ground, east' has a comma in its name"):
            command.selected_meshes()
        for o in bpy.data.objects:
            o.select_set(False)
        with pytest.raises(command.submit.FarmError, match="no mesh is selected in the file: give --objects"):
            command.selected_meshes()
        bpy.ops.wm.read_homefile(use_empty=True)
        assert cli.main(["farm-submit", "--manager", farm.url]) == 2
        assert "prt farm-submit: error: give the .blend to bake" in capsys.readouterr().err
        assert cli.main(["farm-submit", str(scene_file) + ".gone", "--manager", farm.url]) == 2
        assert "prt farm-submit: error: no such file: " in capsys.readouterr().err
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)


def test_addon_fills_objects_and_output_from_the_scene(farm, scene_file):
    """Blender's Flamenco add-on evaluates each setting's `eval` with these names
    (job_types_propgroup.JobTypePropertyGroup.locals); here with bpy, as it would."""
    from pathlib import Path
    jt = farm.manager.request("GET", "api/v3/jobs/type/prt-bake")
    settings = {s["key"]: s for s in jt["settings"]}
    assert settings.keys() == {"blendfile", "objects", "shares", "bake_args", "output"}
    assert settings["blendfile"]["visible"] == "web"        # the add-on sets it to the packed file
    assert settings["shares"]["default"] == 8 and settings["bake_args"]["default"] == ""
    for key in ("objects", "output"):                        # re-evaluated on submission
        assert settings[key]["evalInfo"]["showLinkButton"] is True
    bpy.ops.wm.open_mainfile(filepath=str(scene_file))
    try:
        bpy.ops.object.camera_add()
        for name in ("Ball", "Ground"):
            bpy.data.objects[name].select_set(True)
        assert {o.type for o in bpy.context.selected_objects} == {"MESH", "CAMERA"}
        names = {"bpy": bpy, "C": bpy.context, "jobname": "job", "Path": Path,
                 "abspath": lambda p: Path(bpy.path.abspath(str(p))).absolute(),
                 "last_n_dir_parts": lambda n, f=None: Path(), "settings": None}
        objects = eval(settings["objects"]["eval"], {}, names)
        output = eval(settings["output"]["eval"], {}, names)
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)
    assert sorted(objects.split(",")) == ["Ball", "Ground"]
    assert output == str(Path(scene_file).parent / "scene_prt.blend")


def test_standin_runs_the_blender_command_line_through_cli():
    import farm_blender_standin as S
    assert S.translate(["-b", "-y", "/s/a b.blend", "--command", "prt", "bake", "--objects", "A",
                        "--chunk", "0/2"]) == ["bake", "/s/a b.blend", "--objects", "A", "--chunk", "0/2"]
    assert S.translate(["-b", "-y", "--command", "prt", "merge", "p.npz", "--blend", "/s/a.blend"]) == [
        "merge", "p.npz", "--blend", "/s/a.blend"]
    for bad in (["-b", "x.blend"], ["-b", "--python", "x.py", "--command", "prt", "bake"],
                ["-b", "--command", "other", "bake"]):
        with pytest.raises(SystemExit):
            S.translate(bad)
