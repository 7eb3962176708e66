"""Build the installable extension zips with Blender's own extension tool.

``python cli.py build --out DIR`` ends here. The steps:

1. Fetch the wheels of every bundled distribution (``BUNDLED``: OpenEXR, which
   reads EXR files, and embreex, the Embree ray engine) for Blender's Pythons
   and platforms with
   ``pip download --only-binary=:all: --no-deps --platform ... --python-version ...``
   into a wheel cache outside git (default ``build/wheels``; a wheel already in
   the cache is used without asking the index, ``--refresh-wheels`` asks again).
   numpy is never bundled: Blender ships it (hence ``--no-deps``).
2. Copy the checkout into a temporary staging folder and add the generated
   ``platforms`` and ``wheels`` lists to the staged manifest only; the checkout's
   ``blender_manifest.toml`` is never written.
3. ``blender_ext.py validate`` the staged folder, then ``blender_ext.py build
   --split-platforms``: one zip per platform, each holding the wheels of every
   Python for that platform (Blender installs the one matching its Python).
4. Validate each zip again and check that it holds exactly one wheel of each
   bundled distribution per Python and no development files.

``blender_ext.py`` is the one the bpy module ships
(``<scripts>/addons_core/bl_pkg/cli/blender_ext.py``) and runs under plain
Python; the extension tags are checked against Blender's own list, as
``blender -c extension build`` would.
"""
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile

#: Blender's Python per release line: the wheels bundled for each.
PYTHONS = {
    "3.11": "Blender 4.2 to 5.0",
    "3.13": "Blender 5.1 and later",
}
#: Blender platform -> pip platform tags accepted for it (pip also accepts older
#: macOS versions than the one named). Blender 4.2 needs glibc 2.28 and macOS 11.2.
PLATFORMS = {
    "linux-x64": ("manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"),
    "windows-x64": ("win_amd64",),
    "macos-arm64": ("macosx_11_0_arm64",),
    "macos-x64": ("macosx_11_0_x86_64",),
}
#: The bundled distributions; the same ranges the development set-up installs.
OPENEXR_SPEC = "OpenEXR>=3.3,<4"
EMBREEX_SPEC = "embreex==4.4.*"
#: embreex's macOS wheels are for macOS 13 and later (on macOS 11-12, and on
#: linux-arm64 and windows-arm64, for which it has no wheels, the extension's ray
#: engine Auto falls back to Blender's BVHTree: blender/rays.py).
EMBREEX_PLATFORMS = dict(PLATFORMS, **{"macos-arm64": ("macosx_13_0_arm64",),
                                       "macos-x64": ("macosx_13_0_x86_64",)})
#: Distribution name (as in wheel file names, lower case) -> (spec, platform tags).
BUNDLED = {"openexr": (OPENEXR_SPEC, PLATFORMS), "embreex": (EMBREEX_SPEC, EMBREEX_PLATFORMS)}
WHEEL_DIR = "wheels"            # inside the extension
MANIFEST = "blender_manifest.toml"
GENERATED_KEYS = ("platforms", "wheels")

# Never worth copying into the staging folder (the manifest's
# paths_exclude_pattern keeps everything else that is not shipped out of the zip).
_STAGE_SKIP = {".git", ".hypothesis", ".pytest_cache", "__pycache__", "build", "dist", "out"}

_WHEEL_RE = re.compile(r"^(?P<dist>[^-]+)-(?P<ver>[^-]+)(-\d[^-]*)?-(?P<py>[^-]+)-(?P<abi>[^-]+)-(?P<plat>[^-]+)\.whl$")


class BuildError(Exception):
    pass


def checkout_root():
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def blender_scripts_dir():
    try:
        import bpy
    except ImportError as exc:
        raise BuildError("building needs the bpy module (it ships blender_ext.py)") from exc
    return bpy.utils.system_resource('SCRIPTS')


def blender_ext_tool():
    """(blender_ext.py, Blender's valid-tags file) of the running bpy."""
    scripts = blender_scripts_dir()
    tool = os.path.join(scripts, "addons_core", "bl_pkg", "cli", "blender_ext.py")
    tags = os.path.join(scripts, "modules", "_bpy_internal", "extensions", "tags.py")
    if not os.path.isfile(tool):
        raise BuildError(f"Blender's extension tool is missing: {tool}")
    return tool, (tags if os.path.isfile(tags) else "")


def platform_of_this_machine():
    """This machine as a Blender platform name ("linux-x64", "macos-arm64", ...)."""
    import platform
    system = {"darwin": "macos"}.get(platform.system().lower(), platform.system().lower())
    machine = {"x86_64": "x64", "amd64": "x64", "aarch64": "arm64"}.get(
        platform.machine().lower(), platform.machine().lower())
    return f"{system}-{machine}"


def parse_wheel(filename):
    m = _WHEEL_RE.match(os.path.basename(filename))
    if m is None:
        raise BuildError(f"not a wheel file name: {filename}")
    return m.groupdict()


def wheel_matches_platform(filename, platform):
    """Does the wheel's platform tag serve this Blender platform?"""
    tags = parse_wheel(filename)["plat"].split(".")
    system, arch = platform.split("-")
    for t in tags:
        if system == "linux" and "linux" in t and t.endswith("x86_64") and arch == "x64":
            return True
        if system == "windows" and t == "win_amd64" and arch == "x64":
            return True
        if system == "macos" and t.startswith("macosx_"):
            if t.endswith("universal2") or t.endswith({"x64": "x86_64", "arm64": "arm64"}[arch]):
                return True
    return False


def _pip_download(spec, python, platform_tags, dest, cache_dir, offline, log):
    cmd = [sys.executable, "-m", "pip", "download", "--disable-pip-version-check", "-q",
           "--only-binary=:all:", "--no-deps", "--implementation", "cp",
           "--python-version", python, "--dest", dest, "--find-links", cache_dir]
    for tag in platform_tags:
        cmd += ["--platform", tag]
    if offline:
        cmd.append("--no-index")
    cmd.append(spec)
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0 and not offline:
        log(res.stdout + res.stderr)
    return res.returncode == 0


def fetch_wheels(cache_dir, spec=OPENEXR_SPEC, refresh=False, log=print, platforms=PLATFORMS):
    """Download (or take from the cache) one wheel of ``spec`` per (Python, platform),
    ``platforms`` the pip tags of each Blender platform.

    Returns {(python, platform): path in cache_dir}. All must be the same
    version of the distribution.
    """
    os.makedirs(cache_dir, exist_ok=True)
    found = {}
    for python in PYTHONS:
        for platform, tags in platforms.items():
            with tempfile.TemporaryDirectory(prefix="prt_wheel_") as dest:
                ok = (not refresh) and _pip_download(spec, python, tags, dest, cache_dir, True, log)
                how = "cache"
                if not ok:
                    how = "index"
                    if not _pip_download(spec, python, tags, dest, cache_dir, False, log):
                        raise BuildError(f"pip could not fetch {spec} for Python {python} on "
                                         f"{platform} ({', '.join(tags)})")
                names = [n for n in os.listdir(dest) if n.endswith(".whl")]
                if len(names) != 1:
                    raise BuildError(f"expected one wheel for Python {python} {platform}, got {names}")
                name = names[0]
                target = os.path.join(cache_dir, name)
                if not os.path.exists(target):
                    shutil.copy2(os.path.join(dest, name), target)
            info = parse_wheel(name)
            cp = "cp" + python.replace(".", "")
            if not wheel_matches_platform(name, platform) or info["py"] not in (cp, "abi3"):
                raise BuildError(f"pip chose {name} for Python {python} {platform}")
            found[(python, platform)] = target
            log(f"build: {name} for Python {python} ({PYTHONS[python]}), {platform} [{how}]")
    versions = {parse_wheel(p)["ver"] for p in found.values()}
    if len(versions) != 1:
        raise BuildError(f"{spec} resolved to different versions per target: {sorted(versions)}; "
                         "pin one with --openexr or --embreex")
    return found


def stage_source(src, stage):
    """Copy the checkout into stage (without VCS data, venvs, caches, outputs)."""
    def ignore(folder, names):
        top = os.path.abspath(folder) == os.path.abspath(src)
        skip = {n for n in names if n in _STAGE_SKIP or n.endswith(".pyc")}
        if top:
            skip |= {n for n in names if n.startswith(".venv")}
        return skip
    shutil.copytree(src, stage, ignore=ignore, symlinks=False)


def add_generated_lists(manifest_path, platforms, wheel_paths):
    """Insert ``platforms`` and ``wheels`` (top-level keys) into a manifest copy."""
    with open(manifest_path, "rb") as f:
        data = tomllib.load(f)
    present = [k for k in GENERATED_KEYS if k in data]
    if present:
        raise BuildError(f"{MANIFEST} must not set {', '.join(present)}: the build generates them")
    with open(manifest_path, encoding="utf-8") as f:
        lines = f.read().splitlines(keepends=True)
    at = next((i for i, ln in enumerate(lines) if ln.lstrip().startswith("[")), len(lines))
    block = ["\n", "# Generated by `python cli.py build` in the staged copy.\n",
             "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]\n",
             "wheels = [\n", *(f'  "{w}",\n' for w in wheel_paths), "]\n", "\n"]
    with open(manifest_path, "w", encoding="utf-8") as f:
        f.write("".join(lines[:at] + block + lines[at:]))
    with open(manifest_path, "rb") as f:
        check = tomllib.load(f)
    if check.get("wheels") != list(wheel_paths) or check.get("platforms") != list(platforms):
        raise BuildError("could not add the generated lists to the staged manifest")


def _run_tool(args, log):
    tool, tags = blender_ext_tool()
    cmd = [sys.executable, tool, *args]
    if tags and args[0] in ("validate", "build"):
        cmd += ["--valid-tags", tags]
    res = subprocess.run(cmd, capture_output=True, text=True)
    out = (res.stdout + res.stderr).strip()
    if res.returncode != 0:
        raise BuildError(f"blender_ext.py {args[0]} failed:\n{out}")
    # Its "created:" line names the temporary folder; the summary names the real paths.
    return "\n".join(ln for ln in out.splitlines() if not ln.startswith("created:"))


def zip_contents(path):
    """What a built zip holds: files, wheels, and its generated manifest lists."""
    with zipfile.ZipFile(path) as z:
        names = sorted(z.namelist())
        manifest = tomllib.loads(z.read(MANIFEST).decode("utf-8"))
    generated = manifest.get("build", {}).get("generated", {})
    return {
        "zip": os.path.basename(path),
        "bytes": os.path.getsize(path),
        "files": names,
        "wheels": sorted(n for n in names if n.endswith(".whl")),
        "platforms": generated.get("platforms", manifest.get("platforms")),
        "manifest": manifest,
    }


#: Paths that must never be in a zip (tests, CI, benchmarks, docs, dev tools).
FORBIDDEN = re.compile(r"(^|/)(tests|\.ci|benchmarks|tools|docs|__pycache__|\.git)(/|$)"
                       r"|(^|/)\.[^/]+$|\.(md|pyc|blend1|zip)$")


def check_zip(info):
    """Problems with a built zip (empty list when it is as intended)."""
    problems = [f"dev file {n}" for n in info["files"] if FORBIDDEN.search(n)]
    platforms = info["platforms"] or []
    if len(platforms) != 1:
        return problems + [f"expected one platform, found {platforms}"]
    platform = platforms[0]
    wheels = [os.path.basename(w) for w in info["wheels"]]
    for w in wheels:
        d = parse_wheel(w)
        if d["dist"].lower() not in BUNDLED:
            problems.append(f"unexpected wheel {w}")
        elif not wheel_matches_platform(w, platform):
            problems.append(f"wheel {w} is not for {platform}")
    for dist in BUNDLED:
        for python in PYTHONS:
            cp = "cp" + python.replace(".", "")
            n = sum(1 for w in wheels if parse_wheel(w)["py"] == cp and parse_wheel(w)["dist"].lower() == dist)
            if n != 1:
                problems.append(f"{n} {dist} wheels for Python {python} on {platform}, expected 1")
    listed = [os.path.basename(w) for w in info["manifest"]["build"]["generated"]["wheels"]]
    if sorted(listed) != sorted(wheels):
        problems.append(f"manifest lists {listed}, zip holds {wheels}")
    return problems


def build(out_dir, source=None, cache_dir=None, spec=OPENEXR_SPEC, refresh=False, log=print,
          embreex_spec=EMBREEX_SPEC):
    """Build the per-platform zips into out_dir; returns their zip_contents()."""
    source = os.path.abspath(source or checkout_root())
    cache_dir = os.path.abspath(cache_dir or os.path.join(source, "build", WHEEL_DIR))
    out_dir = os.path.abspath(out_dir)
    specs = {"openexr": spec, "embreex": embreex_spec}
    wheels = {}
    for dist, (_, platforms) in BUNDLED.items():
        found = fetch_wheels(cache_dir, spec=specs[dist], refresh=refresh, log=log, platforms=platforms)
        wheels.update({(dist,) + key: path for key, path in found.items()})
    with tempfile.TemporaryDirectory(prefix="prt_build_") as tmp:
        stage = os.path.join(tmp, "prt_lighting")
        stage_source(source, stage)
        os.makedirs(os.path.join(stage, WHEEL_DIR), exist_ok=True)
        rel = []
        for path in sorted(set(wheels.values())):
            shutil.copy2(path, os.path.join(stage, WHEEL_DIR))
            rel.append(f"./{WHEEL_DIR}/{os.path.basename(path)}")
        add_generated_lists(os.path.join(stage, MANIFEST), list(PLATFORMS), rel)
        log(_run_tool(["validate", stage], log))
        built = os.path.join(tmp, "zips")
        os.makedirs(built)
        log(_run_tool(["build", "--source-dir", stage, "--output-dir", built, "--split-platforms"], log))
        zips = sorted(os.path.join(built, n) for n in os.listdir(built) if n.endswith(".zip"))
        if len(zips) != len(PLATFORMS):
            raise BuildError(f"expected {len(PLATFORMS)} zips, blender_ext.py made {zips}")
        results = []
        for z in zips:
            _run_tool(["validate", z], log)
            info = zip_contents(z)
            problems = check_zip(info)
            if problems:
                raise BuildError(f"{info['zip']}: " + "; ".join(problems))
            results.append(info)
        os.makedirs(out_dir, exist_ok=True)
        for z, info in zip(zips, results):
            target = os.path.join(out_dir, os.path.basename(z))
            shutil.move(z, target)
            info["path"] = target
    for info in results:
        log(f"build: {info['path']} ({info['bytes'] / 1e6:.2f} MB, {len(info['files'])} files, "
            f"wheels: {', '.join(os.path.basename(w) for w in info['wheels'])})")
    return results
