"""Command line of PRT Lighting: one argument parser for both ways in.

Inside Blender (the extension registers it as the CLI command ``prt``)::

    blender scene.blend -c prt bake --order 5

From a checkout with the bpy module (the checkout is loaded as the extension)::

    python cli.py demo --out out/
"""
import argparse
import os
import sys

try:
    from .core.errors import PRTError
except ImportError:     # run as a script (python cli.py): only the parser and the early workers
    PRTError = Exception

EXT_ID = "prt_lighting"
REPO_MODULE = "prt_checkout"


def load_checkout_as_extension(checkout=None, repo_module=REPO_MODULE):
    """Load a source checkout as a real extension, as Blender does, and return it.

    A symlink named ``prt_lighting`` to the checkout goes into a temporary folder,
    which becomes a user extension repository; the add-on is then enabled as
    ``bl_ext.<repo_module>.prt_lighting``.
    """
    import importlib
    import tempfile

    import bpy  # noqa: F401  (must come first: it provides addon_utils)
    import addon_utils

    module_name = f"bl_ext.{repo_module}.{EXT_ID}"
    if module_name in sys.modules and addon_utils.check(module_name)[1]:
        return sys.modules[module_name]
    checkout = os.path.abspath(checkout or os.path.dirname(os.path.abspath(__file__)))
    repos = bpy.context.preferences.extensions.repos
    repo = next((r for r in repos if r.module == repo_module), None)
    if repo is None:
        folder = tempfile.mkdtemp(prefix="prt_ext_repo_")
        os.symlink(checkout, os.path.join(folder, EXT_ID))
        repos.new(name=repo_module, module=repo_module, custom_directory=folder, source='USER')
    addon_utils.enable(module_name, default_set=True, handle_error=_raise)
    return importlib.import_module(module_name)


def _raise(exc):
    raise exc


class _Parser(argparse.ArgumentParser):
    """A usage error is one line (with where to find the options), not the usage block."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (`{self.prog} --help` lists the options)\n")


def build_parser():
    """The one parser for `blender -c prt ...` and `python cli.py ...`."""
    p = _Parser(prog="prt", description="PRT Lighting: bake and relight SH transfer")
    sub = p.add_subparsers(dest="command", required=True)

    def bake_options(sp):       # every bake setting on the command line (bake/settings.py)
        for flag, kw in _bake_settings().argparse_options():
            sp.add_argument(flag, **kw)

    sp = sub.add_parser("bake", help="bake transfer on meshes of a .blend and relight them")
    sp.add_argument("file", nargs="?", help=".blend to open (default: the file Blender has open)")
    sp.add_argument("--objects", help="comma-separated object names (default: the selected meshes)")
    bake_options(sp)
    sp.add_argument("--output", help="where to save (default: save the input file in place)")
    sp.add_argument("--report", help="write the bake report JSON here")
    sp.add_argument("--chunk", metavar="I/N",
                    help="bake only share I of N (0 <= I < N) and write it to --chunk-out; "
                         "the file is not saved (join the shares with `merge`)")
    sp.add_argument("--chunk-out", metavar="PART", help="where --chunk writes its share (.npz)")
    sp.add_argument("--workers", type=_bake_settings().cli_number(int, 1), default=1,
                    help="bake in this many processes (shares of the vertices, merged); "
                         "the same result as one process")
    sp.set_defaults(func=cmd_bake)

    sp = sub.add_parser("merge", help="join the shares of a chunked bake (bake --chunk I/N) into a .blend")
    sp.add_argument("parts", nargs="+", metavar="PART", help="every share's part file, once each")
    sp.add_argument("--blend", help="the .blend the shares were baked from (default: the path "
                                    "stored in the parts)")
    sp.add_argument("--output", help="where to save (default: save the .blend in place)")
    sp.add_argument("--report", help="write the bake report JSON here")
    sp.set_defaults(func=cmd_merge)

    sp = sub.add_parser("farm-submit", help="bake on a Flamenco render farm: submit a prt-bake job "
                                            "(farm/flamenco/prt_bake.js, docs/farm.md)")
    sp.add_argument("file", nargs="?", help=".blend to bake, on storage the Workers share "
                                            "(default: the file Blender has open)")
    sp.add_argument("--manager", default="http://localhost:8080/", help="the Manager's URL "
                                                                         "(default: http://localhost:8080/)")
    sp.add_argument("--objects", help="comma-separated mesh names (default: the file's selected meshes)")
    sp.add_argument("--shares", type=int, help="bake tasks (default: the job type's, 8)")
    sp.add_argument("--bake-args", help='further bake options, shell syntax: --bake-args="--order 5 --rays 256"')
    sp.add_argument("--output", help="where the merged .blend is saved (default: FILE_prt.blend beside FILE)")
    sp.add_argument("--name", help="job name (default: PRT bake FILE)")
    sp.add_argument("--priority", type=int, default=50)
    sp.add_argument("--wait", action="store_true", help="wait for the job's end and say how it ended")
    sp.add_argument("--timeout", type=float, help="--wait at most this many seconds")
    sp.set_defaults(func=cmd_farm_submit)

    sp = sub.add_parser("relight", help="relight baked meshes under the file's current world")
    sp.add_argument("file", nargs="?")
    sp.add_argument("--output")
    sp.add_argument("--report")
    sp.set_defaults(func=cmd_relight)

    sp = sub.add_parser("demo", help="bake and relight the built-in demo scene, save .blend, PNG, report")
    sp.add_argument("--out", default="out", help="output folder (default: ./out)")
    sp.add_argument("--hdri", default="forest", help="bundled HDRI name (default: forest)")
    bake_options(sp)
    sp.set_defaults(func=cmd_demo)

    sp = sub.add_parser("build", help="build the extension zips (one per platform, OpenEXR bundled); "
                                      "from a source checkout only")
    sp.add_argument("--out", default="dist", help="output folder for the zips (default: ./dist)")
    sp.add_argument("--wheel-cache", help="where downloaded wheels are kept (default: build/wheels)")
    sp.add_argument("--openexr", default=None, help="pip requirement of the bundled OpenEXR")
    sp.add_argument("--refresh-wheels", action="store_true",
                    help="ask the package index again even for wheels already in the cache")
    sp.set_defaults(func=cmd_build)

    sp = sub.add_parser("benchmark", help="error against run time: PRT bakes on a grid of orders and rays, "
                                          "and Cycles bakes, against an independent reference")
    sp.add_argument("file", nargs="?", help=".blend to open (default: the file Blender has open, "
                                            "else the built-in demo scene)")
    sp.add_argument("--objects", help="comma-separated object names (default: the selected meshes; "
                                      "the demo: Suzanne and Ground)")
    sp.add_argument("--orders", default="2,3,5,8", help="SH orders, default 2,3,5,8")
    sp.add_argument("--rays", default="16,64,256", help="rays per vertex (the budget), default 16,64,256")
    sp.add_argument("--reference", default="exact", metavar="exact|cycles:N",
                    help="exact (brute force per texel, no SH) or a Cycles bake at N samples; default exact")
    sp.add_argument("--resolution", default="64x128", metavar="HxW",
                    help="texels of the exact reference (and its own-error check at half), default 64x128")
    sp.add_argument("--cycles-samples", default="16,64,256",
                    help="Cycles bakes on the same axes, samples each (default 16,64,256; 'none' for none)")
    sp.add_argument("--modes", default="SHADOWED", help="bake modes, comma-separated, default SHADOWED")
    sp.add_argument("--suns", default="OFF", type=str.upper,
                    help="sun-aware rows: comma-separated values of bake --suns (OFF, AUTO, N); "
                         "default OFF (plain SH; other values add SHADOWED+SUNS rows)")
    sp.add_argument("--bake-option", action="append", default=[], metavar="KEY=VALUE",
                    help="any other BakeSettings field for every PRT bake (e.g. noise_target=0)")
    sp.add_argument("--hdri", default="forest", help="bundled HDRI of the demo scene (default: forest)")
    sp.add_argument("--seed", type=_bake_settings().cli_number(int, 0), default=0)
    sp.add_argument("--no-reference-noise", action="store_true",
                    help="skip measuring the reference's own error")
    sp.add_argument("--out", default="benchmark", help="output folder (default: ./benchmark)")
    sp.set_defaults(func=cmd_benchmark)
    return p


def main(argv, early_workers=None):
    """Entry point inside the extension package (both ways in end here).
    early_workers: the worker processes of `bake --workers W` that the script
    started before bpy was imported (start_workers_early)."""
    args = build_parser().parse_args(list(argv))
    args.early_workers = early_workers
    try:
        return args.func(args)
    except PRTError as exc:     # every user-fixable error, whichever part of PRT raised it
        print(f"prt {args.command}: error: {exc}", file=sys.stderr)
        return 2


class CliError(PRTError):
    """A bad command line or a failed worker; the message says what to change."""


def _bake_settings():
    """bake/settings.py, the table of the bake settings: the package's, or when this
    file runs as a script (python cli.py, before bpy is imported) the checkout's,
    imported without bpy under a package name of its own."""
    import importlib
    if __package__:
        return importlib.import_module(f"{__package__}.bake.settings")
    name = "_prt_checkout_without_bpy"
    if name not in sys.modules:
        import types
        package = types.ModuleType(name)
        package.__path__ = [os.path.dirname(os.path.abspath(__file__))]
        sys.modules[name] = package
    return importlib.import_module(f"{name}.bake.settings")


def _open(path):
    """Open the .blend (or keep the one Blender has open), after checking it is one
    this Blender can read and save without loss (blender/files.py)."""
    import bpy
    from .blender import files
    if path:
        files.check_blend(path, bpy.app.version_file)
        try:
            bpy.ops.wm.open_mainfile(filepath=os.path.abspath(path))
        except RuntimeError as exc:
            raise CliError(f"Blender could not open '{path}' (damaged or cut short?): "
                           f"{_blender_message(exc)}") from None
    files.check_opened(bpy.data.filepath or path, bpy.data.version, bpy.app.version_file)
    return bpy.context.scene


def _blender_message(exc):
    """The reason in a bpy.ops RuntimeError ("Error: Loading ... failed: reason")."""
    text = str(exc).strip().removeprefix("Error:").strip()
    return text.rsplit("': ", 1)[-1] if "': " in text else text


def _check_outputs(args):
    """Before any work: every output this command writes can be written (--output
    a .blend, --report, --chunk-out)."""
    from .blender import files
    files.check_output_file(getattr(args, "output", None), "--output", suffix=".blend")
    files.check_output_file(getattr(args, "report", None), "--report")
    files.check_output_file(getattr(args, "chunk_out", None), "--chunk-out")


def _save_target(output):
    """Where the .blend will be saved (--output, else the open file, in place),
    checked before any work."""
    import bpy
    from .blender import files
    if not (output or bpy.data.filepath):
        raise CliError("nothing to save to: give --output")
    if not output:
        files.check_output_file(bpy.data.filepath, "the .blend (saved in place)")
    return output or bpy.data.filepath


def _save(path):
    import bpy
    target = _save_target(path)
    os.makedirs(os.path.dirname(os.path.abspath(target)), exist_ok=True)
    try:
        bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(target), check_existing=False)
    except RuntimeError as exc:
        raise CliError(f"Blender could not save '{target}': {_blender_message(exc)}") from None
    return target


def _write_report(path, report):
    import json
    import bpy
    if not path:
        return
    report = dict(report, blender=bpy.app.version_string)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    text = json.dumps(report, indent=2)     # all of it, before the file is touched
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)


def _settings(args):
    return _bake_settings().from_arguments(args)


def _bake(context, objects, args):
    from .bake.job import BakeJob
    from .blender.progress import Progress
    return BakeJob(context, objects, _settings(args)).run(Progress(context, "PRT bake"))


_ENGINE_NAMES = {"EMBREE": "Embree", "BVHTREE": "BVHTree"}


def _summary(report):
    shared = report.get("seconds", {})
    engine = report.get("ray_engine") or {}
    cast_by = (f", rays cast by {_ENGINE_NAMES.get(engine.get('engine'), engine.get('engine'))} "
               f"({engine.get('threads')} thread(s))" if engine.get("threads") else "")
    print(f"  world {shared.get('world', 0.0):.2f} s, BVH {shared.get('bvh_build', 0.0):.2f} s{cast_by}")
    render = (report.get("world") or {}).get("render")
    if render:              # a world rendered by Cycles (blender/world_render.py)
        took = "cached" if render.get("cache_hit") else f"{render.get('seconds', 0.0):.2f} s"
        print(f"  world rendered by Cycles at {'x'.join(map(str, render.get('resolution') or []))}, {took}")
    for o in report["objects"]:
        est = o["error_estimate"]["total"]
        est = "unknown" if est is None else f"{est:.1%}"
        print(f"  {o['name']}: {o['vertices']} vertices, {o['mode'].lower()} order {o['order']}, "
              f"{o['rays_cast']} rays, {sum(o['seconds'].values()):.2f} s, estimated error {est}")
    _print_warnings(report)


def _print_warnings(report):
    for warning in report.get("warnings", ()):
        print(f"WARNING: {warning}", flush=True)


def _named_objects(scene, names):
    missing = [n for n in names if n not in scene.objects]
    if missing:
        meshes = sorted(o.name for o in scene.objects if o.type == 'MESH')
        have = ", ".join(meshes[:12]) + (", ..." if len(meshes) > 12 else "") if meshes else "none"
        raise CliError(f"no object named {', '.join(repr(n) for n in missing)} in the scene "
                       f"(its meshes: {have})")
    return [scene.objects[n] for n in names]


def _object_names(text):
    """--objects A,B as a list of names; an --objects that names none is an error,
    not a silent fall-back to the selection."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise CliError(f"--objects {text!r} names no object: give comma-separated names, "
                       f"or leave --objects out to bake the selected meshes")
    return names


def cmd_bake(args):
    import bpy
    if args.chunk and args.workers != 1:
        raise CliError("--chunk bakes one share in this process; it cannot be combined with --workers")
    if bool(args.chunk) != bool(args.chunk_out):
        raise CliError("--chunk I/N and --chunk-out PART go together")
    _check_outputs(args)
    scene = _open(args.file)
    if not args.chunk:
        _save_target(args.output)
    if args.objects is not None:
        objects = _named_objects(scene, _object_names(args.objects))
    else:
        objects = [o for o in scene.objects if o.select_get()]
    if args.chunk:
        return _bake_chunk(bpy.context, objects, args)
    if args.workers > 1:
        report = _bake_parallel(bpy.context, objects, args, getattr(args, "early_workers", None))
    else:
        report = _bake(bpy.context, objects, args)
    _summary(report)
    print(f"saved {_save(args.output)}")
    _write_report(args.report, report)
    return 0


def _bake_chunk(context, objects, args):
    """bake --chunk I/N --chunk-out PART: one share, written as a part; nothing saved."""
    from .bake import parts as bake_parts
    from .bake.job import BakeJob
    from .blender.progress import Progress
    share = bake_parts.parse_chunk(args.chunk)
    spec = bake_parts.format_chunk(*share)
    job = BakeJob(context, objects, _settings(args), share=share)
    Progress(context, f"PRT bake share {spec}").follow(job.steps())
    header = job.write_part(args.chunk_out)
    rays = sum(o["rays_cast"] for o in header["objects"])
    print(f"share {spec}: {rays} rays; wrote {args.chunk_out}")
    _write_report(args.report, {"part": header})
    return 0


def _worker_command(blend, args, indices, count, part, binary=None):
    """The command line of one worker process: `bake BLEND --chunk I,J,../N --chunk-out
    PART` with this bake's settings, run the way this process runs (``binary``: the
    Blender binary, or "" for the bpy module with this checkout's cli.py; default: as
    bpy says)."""
    if binary is None:
        import bpy
        binary = getattr(bpy.app, "binary_path", "") or ""
    if binary and os.path.basename(binary).lower().startswith("blender"):
        head = [binary, "--background", blend, "--command", "prt"]
        file_args = []
    else:
        head = [sys.executable, os.path.join(os.path.dirname(os.path.abspath(__file__)), "cli.py")]
        file_args = [blend]
    objects = getattr(args, "worker_objects", None)   # as this process resolved them, or
    if objects is None and args.objects:               # as given (the selection is the file's)
        objects = _object_names(args.objects)
    return head + ["bake"] + file_args + _bake_settings().cli_arguments(args) + (
        ["--objects", ",".join(objects)] if objects else []) + [
        "--chunk", f"{','.join(str(int(i)) for i in indices)}/{count}", "--chunk-out", part]


class Workers:
    """The W - 1 worker processes of `bake --workers W`, each baking its shares into a
    part file in a temporary folder; ``own`` are this process's shares of ``count``.
    ``scene_copy``: True when ``blend`` is a copy of the scene saved for the workers
    (in a folder of its own, removed with them), False when it is the user's file."""

    def __init__(self, blend, args, workers, own, theirs, count, binary=None, scene_copy=False):
        import subprocess
        import tempfile
        self.folder = tempfile.mkdtemp(prefix="prt_workers_")
        self.blend, self.scene_copy = blend, scene_copy
        self.own, self.count = own, count
        self.parts = [os.path.join(self.folder, f"part_{i}.npz") for i in range(workers)]
        self.procs = []
        for i in range(1, workers):
            log = open(os.path.join(self.folder, f"worker_{i}.log"), "w")
            cmd = _worker_command(blend, args, theirs[i - 1], count, self.parts[i], binary)
            self.procs.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                                env=dict(os.environ)), log, i))

    def wait(self):
        """Wait for every worker; the messages (with their logs) of those that failed.
        (No exception here: an early Workers is made by the script's own copy of
        this module, whose CliError is not the extension's.)"""
        failed = []
        for proc, log, i in self.procs:
            proc.wait()
            log.close()
            if proc.returncode != 0:
                with open(os.path.join(self.folder, f"worker_{i}.log")) as f:
                    failed.append(f"worker {i}/{len(self.parts)} exited with {proc.returncode}:\n"
                                  f"{f.read()[-4000:]}")
        return failed

    def close(self):
        """Stop any worker still running and remove the folder (and the scene copy)."""
        import shutil
        for proc, log, _ in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if not log.closed:
                log.close()
        shutil.rmtree(self.folder, ignore_errors=True)
        if self.scene_copy:
            shutil.rmtree(os.path.dirname(self.blend), ignore_errors=True)


def start_workers_early(argv):
    """`python cli.py bake FILE --workers W` (W > 1): start the workers now, before this
    process imports bpy, so that their start-up (Python, bpy, the file: about 0.7 s
    here) runs alongside this process's own, and split the shares evenly. Returns
    the Workers, or None where this does not apply (the bake then starts them itself,
    from a saved copy of the file)."""
    import contextlib
    import io
    if "bpy" in sys.modules:    # inside Blender (`blender --python cli.py`): the bake starts them
        return None
    try:    # silently: main() parses again and prints the help or the usage error, once
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            args = build_parser().parse_args(list(argv))
    except SystemExit:
        return None
    if (args.command != "bake" or args.workers <= 1 or args.chunk or args.chunk_out
            or args.mode == "INTERREFLECTED" or not args.file or not os.path.isfile(args.file)):
        return None             # (Interreflected bakes have no shares: the bake says so)
    own, theirs, count = split_shares(args.workers, 1, 1, startup=0.0)
    return Workers(os.path.abspath(args.file), args, args.workers, own, theirs, count, binary="")


def _format_chunk(indices, count):
    from .bake import parts as bake_parts
    return bake_parts.format_chunk(indices, count)


#: Seconds a worker process needs before it casts its first ray (Python, bpy, the
#: file, the world and the BVH; measured 1.5-2.5 s here), and a bake's cost per ray:
#: only used to give this process, which starts at once, a larger share.
WORKER_STARTUP_SECONDS = 2.0
SECONDS_PER_RAY = 2.0e-6
SHARES_PER_WORKER = 16


def split_shares(workers, vertices, rays, startup=WORKER_STARTUP_SECONDS):
    """(shares of this process, [shares of each worker process], N): N = 16 per
    process; this process, which is ``startup`` seconds ahead of its workers, takes
    enough more that all should finish together (an even split for 0). Each
    process's shares are spread over 0..N-1."""
    count = SHARES_PER_WORKER * workers
    work = max(vertices * rays * SECONDS_PER_RAY, 1e-9)
    others = workers - 1
    # own: p T = s + (1 - p) T / others  ->  p = (s + T / others) / (T + T / others)
    p = (startup + work / others) / (work + work / others)
    own = int(round(min(max(p, 1.0 / workers), 0.9) * count))
    own = min(max(own, 1), count - others)
    # Spread evenly over 0..N-1 (every other share for an even split of two): shares
    # next to each other hold neighbouring blocks, so interleaving evens out their cost.
    mine = [k * count // own for k in range(own)]
    rest = sorted(set(range(count)) - set(mine))
    per = [rest[i::others] for i in range(others)]
    return mine, per, count


def _bake_parallel(context, objects, args, workers=None):
    """bake --workers W: this process bakes its shares while W - 1 worker processes
    bake the others (`bake --chunk I,J../N`), then the shares are merged here.  Under
    a fixed seed the result is bit-identical to a bake in one process.  ``workers``:
    the Workers started before bpy was imported (start_workers_early), if any."""
    import tempfile
    import time
    import bpy
    from .bake import parts as bake_parts
    from .bake.job import BakeJob
    from .bake.settings import NO_SHARES_MESSAGE
    from .blender.progress import Progress
    t_start = time.perf_counter()
    settings = _settings(args)
    if settings.mode == 'INTERREFLECTED':       # before any worker or copy of the scene
        raise CliError(NO_SHARES_MESSAGE)
    try:
        probe = BakeJob(context, objects, settings)
        if probe.all_unchanged():      # nothing to cast: relight in this process
            return BakeJob(context, objects, settings).run(Progress(context, "PRT bake"))
        count = int(args.workers)
        if workers is None:
            args.worker_objects = [o.name for o in probe.objects]
            blend = os.path.join(tempfile.mkdtemp(prefix="prt_scene_"), "scene.blend")
            bpy.ops.wm.save_as_mainfile(filepath=blend, copy=True, check_existing=False)
            nverts = sum(len(o.data.vertices) for o in probe.objects)
            own, theirs, nshares = split_shares(count, nverts,
                                                settings.rays if settings.mode != 'UNSHADOWED' else 1)
            workers = Workers(blend, args, count, own, theirs, nshares, scene_copy=True)
        job = BakeJob(context, probe.objects, settings, share=(workers.own, workers.count))
        Progress(context, f"PRT bake share {_format_chunk(workers.own, workers.count)}").follow(job.steps())
        job.write_part(workers.parts[0])
        t_own = time.perf_counter() - t_start
        failed = workers.wait()
        if failed:
            raise CliError("\n".join(failed))
        t_workers = time.perf_counter() - t_start
        loaded = [bake_parts.read_part(p) for p in workers.parts]
        merged = BakeJob(context, probe.objects, bake_parts.check_parts(loaded)[0], parts=loaded)
        report = merged.run(Progress(context, "PRT merge"))
        report["workers"] = {"count": count, "started_early": not workers.scene_copy,
                             "seconds_own_share": round(t_own, 3),
                             "seconds_all_shares": round(t_workers, 3),
                             "seconds_total": round(time.perf_counter() - t_start, 3),
                             "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                             "parts": [{"chunk": h["chunk"], "rays_cast": sum(o["rays_cast"] for o in h["objects"]),
                                        "seconds": h["seconds"]} for h, _ in loaded]}
        return report
    finally:
        if workers is not None:
            workers.close()


def cmd_merge(args):
    """merge PARTS... --output OUT.blend: join the shares of a chunked bake."""
    import bpy
    from .bake import parts as bake_parts
    from .bake.job import BakeJob
    from .blender.progress import Progress
    _check_outputs(args)
    loaded = [bake_parts.read_part(p) for p in args.parts]
    settings, names = bake_parts.check_parts(loaded)
    blend = args.blend or loaded[0][0].get("blend")
    if not blend:
        raise CliError("the parts do not say which .blend they were baked from: give --blend")
    scene = _open(blend)
    _save_target(args.output)
    objects = _named_objects(scene, names)
    report = BakeJob(bpy.context, objects, settings, parts=loaded).run(Progress(bpy.context, "PRT merge"))
    _summary(report)
    print(f"merged {len(loaded)} part(s); saved {_save(args.output)}")
    _write_report(args.report, report)
    return 0


def cmd_farm_submit(args):
    """farm-submit: post a prt-bake job to a Flamenco Manager (farm/command.py)."""
    from .farm import command, submit
    try:
        return command.farm_submit(args)
    except submit.FarmError as exc:
        raise CliError(str(exc)) from exc


def cmd_relight(args):
    from .bake import relight_job
    _check_outputs(args)
    scene = _open(args.file)
    _save_target(args.output)
    report = relight_job.relight_objects(scene, scene.objects, dering=scene.prt_lighting.dering)
    _print_warnings(report)
    print(f"relit {len(report['objects'])} object(s); saved {_save(args.output)}")
    _write_report(args.report, report)
    return 0


def cmd_demo(args):
    import bpy
    from .blender import files
    from .evaluation import demo_scene
    _check_hdri(args.hdri)
    files.check_output_folder(args.out, "--out")
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    scene, objects = demo_scene.build(hdri=args.hdri)
    report = _bake(bpy.context, objects, args)
    _summary(report)
    blend = _save(os.path.join(out, "demo.blend"))
    png = demo_scene.render_relit_png(scene, os.path.join(out, "demo.png"))
    report["outputs"] = {"blend": blend, "png": png}
    _write_report(os.path.join(out, "report.json"), report)
    print(f"demo: wrote {blend}, {png} and {os.path.join(out, 'report.json')}")
    return 0


def _check_hdri(name):
    from .evaluation import demo_scene
    if name not in demo_scene.HDRIS:
        raise CliError(f"--hdri {name!r} is not one of Blender's bundled HDRIs: "
                       f"{', '.join(demo_scene.HDRIS)}")


def cmd_build(args):
    from .blender import files
    files.check_output_folder(args.out, "--out")
    try:
        from .tools import extension_build
    except ModuleNotFoundError as exc:
        if not (exc.name or "").endswith(".tools"):
            raise
        raise CliError("build runs from a source checkout (python cli.py build), "
                       "not from the installed extension") from None
    try:
        extension_build.build(args.out, cache_dir=args.wheel_cache, refresh=args.refresh_wheels,
                              spec=args.openexr or extension_build.OPENEXR_SPEC)
    except extension_build.BuildError as exc:
        raise CliError(str(exc)) from exc
    return 0


def _option_value(text):
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def cmd_benchmark(args):
    """benchmark: writes OUT/benchmark.csv, benchmark.json and error_vs_time.png."""
    import bpy
    from .evaluation import benchmark
    orders = benchmark.parse_int_list(args.orders, "orders")
    rays = benchmark.parse_int_list(args.rays, "rays")
    cycles = ([] if args.cycles_samples.strip().lower() in ("", "none", "0")
              else benchmark.parse_int_list(args.cycles_samples, "cycles-samples"))
    reference = benchmark.parse_reference(args.reference)
    resolution = benchmark.parse_resolution(args.resolution)
    modes = [m.strip().upper() for m in args.modes.split(",") if m.strip()]
    suns = [v.strip() for v in args.suns.split(",") if v.strip()] or ["OFF"]
    options = {}
    for item in args.bake_option:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise CliError(f"--bake-option needs KEY=VALUE, got '{item}'")
        options[key.strip()] = _option_value(value)
    from .blender import files
    files.check_output_folder(args.out, "--out")
    if args.file or bpy.data.filepath:      # a file given, or the one Blender has open
        scene = _open(args.file)
        if args.objects is not None:
            objects = _named_objects(scene, _object_names(args.objects))
        else:
            objects = [o for o in scene.objects if o.select_get() and o.type == 'MESH']
    else:
        from .evaluation import demo_scene
        _check_hdri(args.hdri)
        scene, objects = demo_scene.build(hdri=args.hdri)
        if args.objects is not None:
            objects = _named_objects(scene, _object_names(args.objects))
    doc = benchmark.run(bpy.context, objects, os.path.abspath(args.out), orders=orders, rays=rays,
                        reference=reference, resolution=resolution, cycles_samples=cycles,
                        modes=modes, suns=suns, seed=args.seed, bake_options=options,
                        reference_noise_check=not args.no_reference_noise)
    print(benchmark.table(doc["rows"]))
    return 0


if __name__ == "__main__":
    # Script mode: `python cli.py ...` (or `blender -b --python cli.py -- ...`).
    args = sys.argv[1:]
    if "--" in args:
        args = args[args.index("--") + 1:]
    try:            # --help and usage errors: answered before bpy loads (it takes seconds)
        build_parser().parse_args(args)
    except SystemExit as exc:
        sys.exit(exc.code)
    os.environ.setdefault("BLENDER_USER_RESOURCES",
                          __import__("tempfile").mkdtemp(prefix="prt_user_"))
    early = start_workers_early(args)
    ext = load_checkout_as_extension()
    # compat.exit_process: the bpy module before 5.0 crashes or hangs at exit.
    compat = __import__("importlib").import_module(ext.__name__ + ".blender.compat")
    try:
        rc = ext.cli.main(args, early)
    except SystemExit as exc:                   # argparse: --help, usage errors
        rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:
        __import__("traceback").print_exc()
        rc = 1
    if early is not None:       # the bake closes them; this covers a bake that never ran
        early.close()
    compat.exit_process(rc)
