"""Every CLI command given missing, wrong and odd arguments, as a user would type
them (issue 19): each ends with exit status 2 and one line on stderr, naming the
file or option, no traceback, and nothing on disk changed (no partial output, the
.blend untouched).

Most cases run ``cli.main`` in this process (fast: a small scene, no bake); a few
run ``python cli.py`` for what only the script does (the help printed once)."""
import functools
import hashlib
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import pytest

from blender_helpers import constant_world, module, on_ci, select_only, uv_sphere

bpy = pytest.importorskip("bpy")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLI = os.path.join(ROOT, "cli.py")


def newer_blend(src, dst):
    """A copy of the uncompressed .blend ``src`` whose header says Blender 9.99 saved
    it (the version digits patched, as a file from a future Blender would have)."""
    data = bytearray(open(src, "rb").read())
    m = re.match(rb"BLENDER(?:[_-][vV](\d{3})|\d\d-\d\d[vV](\d{4}))", bytes(data[:20]))
    assert m, bytes(data[:20])
    group = 1 if m.group(1) else 2
    digits = b"999" if group == 1 else b"0999"
    data[m.start(group):m.end(group)] = digits
    open(dst, "wb").write(data)


def _part_variants(folder, good):
    """Part files that are not good parts, by name."""
    raw = open(good, "rb").read()
    (folder / "cut.npz").write_bytes(raw[:len(raw) * 2 // 3])
    (folder / "junk.npz").write_bytes(bytes(range(256)) * 4)
    (folder / "empty.npz").write_bytes(b"")
    np.savez(folder / "other.npz", a=np.zeros(3))
    np.save(folder / "array.npy", np.zeros(3))
    (folder / "text.json").write_text("{}")
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(bytes(arrays["header"]).decode())

    def variant(name, drop=None, **changes):
        h = dict(header, **changes)
        for key in [k for k, v in changes.items() if v is None]:
            del h[key]
        a = dict(arrays, header=np.frombuffer(json.dumps(h).encode(), dtype=np.uint8))
        a.pop(drop, None)
        np.savez(folder / name, **a)
    variant("v1.npz", version=1)
    variant("other_format.npz", format="someone-elses-format")
    variant("no_count.npz", count=None)
    variant("no_arrays.npz", drop="transfer_0")


@pytest.fixture(scope="module")
def files(ext, tmp_path_factory):
    """A folder of inputs: scene.blend (sphere A, selected, constant world), and
    files that are not what a command wants."""
    folder = tmp_path_factory.mktemp("cli errors")
    bpy.ops.wm.read_homefile(use_empty=True)
    constant_world(bpy.context.scene)
    a = uv_sphere("A", segments=8, rings=4)
    select_only(bpy.context, [a])
    blend = folder / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), check_existing=False)
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / "plain.blend"), check_existing=False,
                                copy=True, compress=False)
    newer_blend(folder / "plain.blend", folder / "newer.blend")
    raw = blend.read_bytes()
    (folder / "cut.blend").write_bytes(raw[:len(raw) // 2])
    (folder / "empty.blend").write_bytes(b"")
    (folder / "picture.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    (folder / "blocker").write_text("a file where a folder would have to be")
    (folder / "a folder.blend").mkdir()
    assert ext.cli.main(["bake", str(blend), "--chunk", "0/1", "--chunk-out", str(folder / "part.npz"),
                         "--rays", "8", "--order", "2"]) == 0
    _part_variants(folder, folder / "part.npz")
    bpy.ops.wm.read_homefile(use_empty=True)
    return folder


def tree(folder):
    """Every file under ``folder`` with its content hash."""
    out = {}
    for base, _, names in os.walk(folder):
        for name in names:
            path = os.path.join(base, name)
            out[os.path.relpath(path, folder)] = hashlib.sha1(open(path, "rb").read()).hexdigest()
    return out


def run_main(ext, capsys, argv):
    """(exit status, stderr) of ``prt ARGV`` run in this process."""
    try:
        rc = ext.cli.main(argv)
    except SystemExit as exc:           # argparse: a usage error
        rc = exc.code
    return rc, capsys.readouterr().err


def assert_one_clear_line(rc, err, command, *fragments):
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, (rc, err)
    assert len(lines) == 1, err
    assert lines[0].startswith(f"prt {command}: error: ") or lines[0].startswith(f"prt: error: "), err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


@pytest.fixture(autouse=True)
def _fresh_file_after(ext):
    yield
    bpy.ops.wm.read_homefile(use_empty=True)


B = "{d}/scene.blend"
O = ["--output", "{d}/out.blend"]
CASES = [
    # bake: the input file
    (["bake", "{d}/picture.png", *O], "is not a .blend file (it looks like a PNG image)", "picture.png"),
    (["bake", "{d}/a folder.blend", *O], "is a folder, not a .blend file", "a folder.blend"),
    (["bake", "{d}/missing.blend", *O], "No such file", "missing.blend"),
    (["bake", "{d}/empty.blend", *O], "is not a .blend file (it is empty)", "empty.blend"),
    (["bake", "{d}/cut.blend", *O], "Blender could not open", "cut.blend"),
    (["bake", "{d}/newer.blend", *O], "saved by Blender 9.99, newer than this Blender", "newer.blend"),
    # bake: objects
    (["bake", B, "--objects", "Nope", *O], "no object named 'Nope' in the scene (its meshes: A)"),
    (["bake", B, "--objects", ",", *O], "names no object"),
    (["bake", B, "--objects", "", *O], "names no object"),
    # bake: outputs
    (["bake", B, "--output", "{d}"], "is a folder: give a file name in it"),
    (["bake", B, "--output", "{d}/out.png"], "does not end in .blend"),
    (["bake", B, "--output", "{d}/blocker/sub/out.blend"], "is a file, so no folder can be made", "blocker"),
    (["bake", B, *O, "--report", "{d}"], "--report", "is a folder"),
    (["bake", B, "--chunk", "0/2", "--chunk-out", "{d}"], "--chunk-out", "is a folder"),
    (["bake", B, "--chunk", "0/2"], "go together"),
    (["bake", B, "--chunk", "5/2", "--chunk-out", "{d}/p.npz"], "0 <= I < N"),
    # bake: numbers (the parser, or the bake's own checks)
    (["bake", B, *O, "--rays", "0"], "--rays: must be at least 1, got 0"),
    (["bake", B, *O, "--rays", "many"], "--rays: must be a whole number, got 'many'"),
    (["bake", B, *O, "--rays", str(10 ** 12)], "Rays per vertex must be between 1 and"),
    (["bake", B, *O, "--order", "0"], "SH order must be at least 1"),
    (["bake", B, *O, "--order", "-3"], "SH order must be at least 1"),
    (["bake", B, *O, "--order", "100000"], "above the maximum"),
    (["bake", B, *O, "--bounces", "-1"], "--bounces: must be at least 0"),
    (["bake", B, *O, "--seed", "-1"], "--seed: must be at least 0"),
    (["bake", B, *O, "--sun-rays", "0"], "--sun-rays: must be at least 1"),
    (["bake", B, *O, "--suns", "9"], "suns must be AUTO, OFF or a count"),
    (["bake", B, *O, "--tolerance", "nan"], "--tolerance: must be a finite number"),
    (["bake", B, *O, "--order", "auto", "--tolerance", "0"], "--tolerance: must be at least 0.001, got 0"),
    (["bake", B, *O, "--order", "auto", "--tolerance", "1.5"], "tolerance must be between 0 and 1"),
    (["bake", B, *O, "--noise-target", "inf"], "--noise-target: must be a finite number"),
    (["bake", B, *O, "--noise-target", "-0.5"], "--noise-target: must be at least 0.0"),
    (["bake", B, *O, "--noise-target", "2"], "noise target must be between 0 and 1"),
    (["bake", B, *O, "--workers", "0"], "--workers: must be at least 1"),
    (["bake", B, *O, "--mode", "SHADY"], "--mode: invalid choice"),
    # merge
    (["merge", "{d}/missing.npz", *O], "No such part file", "missing.npz"),
    (["merge", "{d}", *O], "is a folder, not a part file"),
    (["merge", "{d}/cut.npz", *O], "is damaged or cut short", "cut.npz"),
    (["merge", "{d}/junk.npz", *O], "is not a PRT bake part (not an .npz archive)", "junk.npz"),
    (["merge", "{d}/empty.npz", *O], "not an .npz archive: it is empty", "empty.npz"),
    (["merge", "{d}/picture.png", *O], "it looks like a PNG image", "picture.png"),
    (["merge", "{d}/scene.blend", *O], "it looks like a .blend file", "scene.blend"),
    (["merge", "{d}/array.npy", *O], "it looks like a NumPy array", "array.npy"),
    (["merge", "{d}/text.json", *O], "it looks like a JSON text", "text.json"),
    (["merge", "{d}/other.npz", *O], "is an .npz archive but not a PRT bake part (no header)", "other.npz"),
    (["merge", "{d}/other_format.npz", *O], "is an .npz archive but not a PRT bake part", "other_format.npz"),
    (["merge", "{d}/v1.npz", *O], "format version 1, this PRT Lighting reads version 2", "v1.npz"),
    (["merge", "{d}/no_count.npz", *O], "damaged or cut short (its header lacks fields)", "no_count.npz"),
    (["merge", "{d}/no_arrays.npz", *O], "the arrays of object 0 are missing", "no_arrays.npz"),
    (["merge", "{d}/part.npz", "--blend", "{d}/picture.png", *O], "is not a .blend file", "picture.png"),
    (["merge", "{d}/part.npz", "--blend", "{d}/newer.blend", *O], "newer than this Blender"),
    (["merge", "{d}/part.npz", "--output", "{d}/out.png"], "does not end in .blend"),
    # relight
    (["relight", "{d}/picture.png", *O], "is not a .blend file", "picture.png"),
    (["relight", "{d}/newer.blend", *O], "newer than this Blender"),
    (["relight", B, *O], "No baked mesh among the objects: bake first"),
    (["relight", B, "--output", "{d}/blocker"], "does not end in .blend"),
    # demo, benchmark, build: folders and names
    (["demo", "--out", "{d}/picture.png"], "--out", "is a file, not a folder"),
    (["demo", "--out", "{d}/blocker/sub"], "is a file, so no folder can be made"),
    (["demo", "--out", "{d}/demo", "--hdri", "moon"], "--hdri 'moon' is not one of Blender's bundled HDRIs"),
    (["demo", "--out", "{d}/demo", "--rays", "-4"], "--rays: must be at least 1"),
    (["benchmark", "--out", "{d}/picture.png"], "is a file, not a folder"),
    (["benchmark", "--out", "{d}/bench", "--hdri", "moon"], "not one of Blender's bundled HDRIs"),
    (["benchmark", "--out", "{d}/bench", "--orders", "x"], "--orders must be comma-separated whole numbers"),
    (["benchmark", "--out", "{d}/bench", "--seed", "-2"], "--seed: must be at least 0"),
    (["benchmark", B, "--out", "{d}/bench", "--objects", "Nope"], "no object named 'Nope'"),
    (["build", "--out", "{d}/picture.png"], "is a file, not a folder"),
    # the command itself
    (["bake-it"], "invalid choice: 'bake-it'"),
    ([], "the following arguments are required: command"),
]


@pytest.mark.parametrize("argv, fragments", [(c[0], c[1:]) for c in CASES],
                         ids=[" ".join(c[0])[:60] for c in CASES])
def test_bad_arguments_give_one_line_and_change_nothing(ext, files, capsys, argv, fragments):
    argv = [a.format(d=files) for a in argv]
    before = tree(files)
    rc, err = run_main(ext, capsys, argv)
    assert_one_clear_line(rc, err, argv[0] if argv else "", *fragments)
    assert tree(files) == before, "files were written or changed"


def test_paths_with_spaces_and_non_ascii_characters(ext, files, capsys, tmp_path):
    """bake, bake --chunk, merge and relight with every path in a folder named with
    spaces, accents and CJK characters."""
    folder = tmp_path / "my scenes" / "szene ü ß 東京"
    folder.mkdir(parents=True)
    blend = folder / "scène 1.blend"
    blend.write_bytes((files / "scene.blend").read_bytes())
    out, part, merged = folder / "out é.blend", folder / "tëil 0.npz", folder / "merged ü.blend"
    assert ext.cli.main(["bake", str(blend), "--objects", "A", "--rays", "8", "--order", "2",
                         "--output", str(out), "--report", str(folder / "rép.json")]) == 0
    assert ext.cli.main(["bake", str(blend), "--rays", "8", "--order", "2", "--chunk", "0/1",
                         "--chunk-out", str(part)]) == 0
    assert ext.cli.main(["merge", str(part), "--output", str(merged)]) == 0
    assert ext.cli.main(["relight", str(merged)]) == 0
    assert json.loads((folder / "rép.json").read_text(encoding="utf-8"))["objects"][0]["name"] == "A"
    bpy.ops.wm.open_mainfile(filepath=str(merged))
    assert "prt_relit" in bpy.data.objects["A"].data.color_attributes


#: An unprivileged user (nobody) the read-only cases run as where root cannot make a
#: folder read-only (no chattr, as in many containers).
NOBODY = 65534


def _drop_to_nobody():
    os.setgid(NOBODY)
    os.setuid(NOBODY)


@functools.lru_cache(maxsize=None)
def _can_drop_to_nobody():
    """Whether this process (root) can start this Python, with bpy, as NOBODY (a
    user namespace may not map it; the interpreter may sit in root's home)."""
    if not hasattr(os, "setuid") or os.geteuid() != 0:
        return False
    try:
        return subprocess.run([sys.executable, "-c", "import bpy"], capture_output=True, cwd="/",
                              preexec_fn=_drop_to_nobody, timeout=300).returncode == 0
    except OSError:
        return False


class ReadOnly:
    """A folder ``folder`` holding a copy of scene.blend that the command cannot
    write into, the inputs folder ``inputs`` ({d}) and ``run(argv) -> (rc, stderr)``."""

    def __init__(self, folder, inputs, run):
        self.folder, self.inputs, self.run = folder, inputs, run


def _as_nobody(inputs, home):
    """run(argv): ``python cli.py ARGV`` in a child process that runs as NOBODY."""
    def run(argv):
        env = dict(os.environ, HOME=str(home), BLENDER_USER_RESOURCES=str(home / "user"))
        proc = subprocess.run([sys.executable, CLI, *argv], cwd=str(home), env=env, capture_output=True,
                              text=True, timeout=600, preexec_fn=_drop_to_nobody)
        return proc.returncode, proc.stderr
    return run


def _read_only_copy(files, base, chattr=True):
    """base/"read only" holding a copy of scene.blend, chmod 555; chattr +i as well
    where that is needed (root) and works.  (folder, immutable)."""
    folder = base / "read only"
    folder.mkdir()
    (folder / "scene.blend").write_bytes((files / "scene.blend").read_bytes())
    os.chmod(folder, 0o555)
    immutable = chattr and os.access(folder, os.W_OK) and shutil.which("chattr") is not None and \
        subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0
    return folder, immutable


def _nobody_inputs(files):
    """A world-readable copy of the inputs and a home for NOBODY: (base, inputs, home)."""
    base = pathlib.Path(tempfile.mkdtemp(prefix="prt_ro_"))
    os.chmod(base, 0o755)
    inputs = base / "inputs"
    shutil.copytree(files, inputs)
    for path in [inputs, *inputs.iterdir()]:
        os.chmod(path, 0o755 if path.is_dir() else 0o644)
    home = base / "home"
    home.mkdir()
    os.chown(home, NOBODY, NOBODY)
    return base, inputs, home


@pytest.fixture
def read_only(ext, files, tmp_path, capsys):
    """A ReadOnly: chmod 555 (enough for a user who is not root); as root, chattr +i
    as well, or, where chattr is missing or fails (containers), the command run as
    an unprivileged user in a child process over world-readable copies of the
    inputs (forced with env PRT_TEST_READ_ONLY=nobody).  Skips where none of these
    works, but fails under CI (env CI=true)."""
    base = None
    folder, immutable = _read_only_copy(files, tmp_path)
    if os.environ.get("PRT_TEST_READ_ONLY") == "nobody" or (os.access(folder, os.W_OK) and not immutable):
        if immutable:
            subprocess.run(["chattr", "-i", str(folder)])
        os.chmod(folder, 0o755)
        immutable = False
        if not _can_drop_to_nobody():
            if on_ci():
                pytest.fail("CI: cannot make a read-only folder here (root without chattr, "
                            "and no unprivileged user to run the command as)")
            pytest.skip("cannot make a read-only folder here (as root: no chattr, and this Python "
                        "does not run as an unprivileged user)")
        base, inputs, home = _nobody_inputs(files)
        folder, _ = _read_only_copy(files, base, chattr=False)
        ro = ReadOnly(folder, inputs, _as_nobody(inputs, home))
    else:
        ro = ReadOnly(folder, files, lambda argv: run_main(ext, capsys, argv))
    try:
        yield ro
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(folder)])
        os.chmod(folder, 0o755)
        if base is not None:
            shutil.rmtree(base, ignore_errors=True)


@pytest.mark.parametrize("argv", [
    ["bake", "{d}/scene.blend", "--output", "{ro}/out.blend"],
    ["bake", "{d}/scene.blend", "--output", "{ro}/new folder/out.blend"],
    ["bake", "{d}/scene.blend", "--output", "{d}/x.blend", "--report", "{ro}/report.json"],
    ["bake", "{d}/scene.blend", "--chunk", "0/2", "--chunk-out", "{ro}/part.npz"],
    ["bake", "{ro}/scene.blend"],                               # in place
    ["relight", "{ro}/scene.blend"],
    ["demo", "--out", "{ro}/demo"],
])
def test_read_only_folders_are_refused_before_any_work(read_only, argv):
    inputs, folder = read_only.inputs, read_only.folder
    argv = [a.format(d=inputs, ro=folder) for a in argv]
    before, before_ro = tree(inputs), tree(folder)
    rc, err = read_only.run(argv)
    assert_one_clear_line(rc, err, argv[0], "is not writable", str(folder))
    assert tree(inputs) == before and tree(folder) == before_ro


def test_a_newer_blend_opened_by_blender_is_refused(ext):
    """`blender newer.blend -c prt bake`: Blender opens it (with a warning) before the
    command runs; the command sees bpy.data.version and refuses before anything."""
    files = module(ext, "files")
    with pytest.raises(files.FileError, match=r"saved by Blender 5\.4\.1, newer than this Blender \(5\.3\.31\)"):
        files.check_opened("x.blend", (5, 4, 1), (5, 3, 31))
    with pytest.raises(files.FileError, match=r"5\.3\.32, newer"):
        files.check_opened("x.blend", (5, 3, 32), (5, 3, 31))
    files.check_opened("x.blend", (4, 2, 68), (5, 3, 31))
    files.check_opened("x.blend", (5, 3, 31), (5, 3, 31))


def test_blend_versions_read_from_the_header(ext, files, tmp_path):
    """The version in the header, plain, gzip (old Blenders) and zstd (5.x saves
    compressed), against bpy's own numbers for the file it wrote."""
    import gzip
    mod = module(ext, "files")
    own = tuple(bpy.app.version_file[:2])
    assert mod.blend_version(str(files / "plain.blend")) == own
    assert mod.blend_version(str(files / "scene.blend")) in (own, None)     # zstd (5.x) or plain (4.2)
    assert mod.blend_version(str(files / "newer.blend")) == (9, 99)
    (tmp_path / "old.blend").write_bytes(gzip.compress(b"BLENDER_v279REND" + bytes(32)))
    assert mod.blend_version(str(tmp_path / "old.blend")) == (2, 79)
    with pytest.raises(mod.FileError, match="is not a .blend file"):
        mod.blend_version(str(files / "part.npz"))


# --- the script: `python cli.py ...` --------------------------------------------

def script(args, tmp_path):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    return subprocess.run([sys.executable, CLI, *args], cwd=str(tmp_path), env=env, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.parametrize("args", [["--help"], ["bake", "--help"], ["merge", "--help"]])
def test_help_is_printed_once(tmp_path, args):
    proc = script(args, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("usage: prt") == 1, proc.stdout
    assert proc.stderr == ""


def test_script_usage_error_is_one_line(tmp_path):
    proc = script(["bake", "scene.blend", "--rays", "lots"], tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "prt bake: error: argument --rays: must be a whole number, got 'lots' "
        "(`prt bake --help` lists the options)"]


def test_script_error_is_one_line_without_traceback(files, tmp_path):
    proc = script(["bake", str(files / "picture.png"), "--output", str(tmp_path / "x.blend")], tmp_path)
    assert proc.returncode == 2, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error" in line.lower()]
    assert errors == [f"prt bake: error: '{files / 'picture.png'}' is not a .blend file "
                      f"(it looks like a PNG image)"], proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "x.blend").exists()
