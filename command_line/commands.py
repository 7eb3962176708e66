"""The commands of `prt` (parser.py parses and dispatches: `prt X` runs ``cmd_X``):
bake (one process, a share with --chunk, or --workers W processes), merge,
farm-submit, relight, demo, build and benchmark.  Each raises a core.errors.PRTError for
anything the user can fix; parser.main prints it."""
import os

from ..core.errors import PRTError
from ..bake.settings import RAY_ENGINE_ITEMS, from_arguments
from .workers import Workers, split_shares


class CliError(PRTError):
    """A bad command line or a failed worker; the message says what to change."""


def _open(path):
    """Open the .blend (or keep the one Blender has open), after checking it is one
    this Blender can read and save without loss (blender/files.py)."""
    import bpy
    from ..blender import files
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
    from ..blender import files
    files.check_output_file(getattr(args, "output", None), "--output", suffix=".blend")
    files.check_output_file(getattr(args, "report", None), "--report")
    files.check_output_file(getattr(args, "chunk_out", None), "--chunk-out")


def _save_target(output):
    """Where the .blend will be saved (--output, else the open file, in place),
    checked before any work."""
    import bpy
    from ..blender import files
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
    return from_arguments(args)


def _bake(context, objects, args):
    from ..bake.job import BakeJob
    from ..blender.progress import Progress
    return BakeJob(context, objects, _settings(args)).run(Progress(context, "PRT bake"))


_ENGINE_NAMES = {key: name for key, name, _ in RAY_ENGINE_ITEMS}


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
        lightmap = o.get("lightmap")
        what = (f"{lightmap['texels']} texels of a {lightmap['image_size']} px lightmap on UV map "
                f"'{lightmap['uv_map']}'" if lightmap else f"{o['vertices']} vertices")
        print(f"  {o['name']}: {what}, {o['mode'].lower()} order {o['order']}, "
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
    from ..bake import parts as bake_parts
    from ..bake.job import BakeJob
    from ..blender.progress import Progress
    share = bake_parts.parse_chunk(args.chunk)
    spec = bake_parts.format_chunk(*share)
    job = BakeJob(context, objects, _settings(args), share=share)
    Progress(context, f"PRT bake share {spec}").follow(job.steps())
    header = job.write_part(args.chunk_out)
    rays = sum(o["rays_cast"] for o in header["objects"])
    print(f"share {spec}: {rays} rays; wrote {args.chunk_out}")
    _write_report(args.report, {"part": header})
    return 0


def _format_chunk(indices, count):
    from ..bake import parts as bake_parts
    return bake_parts.format_chunk(indices, count)


def _bake_parallel(context, objects, args, workers=None):
    """bake --workers W: this process bakes its shares while W - 1 worker processes
    bake the others (`bake --chunk I,J../N`), then the shares are merged here.  Under
    a fixed seed the result is bit-identical to a bake in one process.  ``workers``:
    the Workers started before bpy was imported (start_workers_early), if any."""
    import tempfile
    import time
    import bpy
    from ..bake import parts as bake_parts
    from ..bake.job import BakeJob
    from ..bake.settings import NO_SHARES_MESSAGE
    from ..blender.progress import Progress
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
    from ..bake import parts as bake_parts
    from ..bake.job import BakeJob
    from ..blender.progress import Progress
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
    from ..farm import command, submit
    try:
        return command.farm_submit(args)
    except submit.FarmError as exc:
        raise CliError(str(exc)) from exc


def cmd_relight(args):
    from ..bake import relight_job
    _check_outputs(args)
    scene = _open(args.file)
    _save_target(args.output)
    report = relight_job.relight_objects(scene, scene.objects, dering=scene.prt_lighting.dering)
    _print_warnings(report)
    print(f"relit {len(report['objects'])} object(s); saved {_save(args.output)}")
    _write_report(args.report, report)
    return 0


def cmd_export(args):
    """export: scene.glb and the web viewer (command_line/export.py)."""
    from . import export
    return export.run(args, _open, _write_report)


def cmd_demo(args):
    import bpy
    from ..blender import files
    from ..evaluation import demo_scene
    _check_hdri(args.hdri)
    files.check_output_folder(args.out, "--out")
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    scene, (suzanne, ground) = demo_scene.build(hdri=args.hdri, ground_grid=1)
    report = _bake_demo(bpy.context, suzanne, ground, _settings(args))
    _summary(report)
    for obj in scene.objects:
        obj.select_set(obj.type == 'MESH')
    bpy.ops.prt.use_in_material()           # the render (and demo.blend) show the bake
    blend = _save(os.path.join(out, "demo.blend"))
    png = demo_scene.render_relit_png(scene, os.path.join(out, "demo.png"))
    report["outputs"] = {"blend": blend, "png": png}
    _write_report(os.path.join(out, "report.json"), report)
    print(f"demo: wrote {blend}, {png} and {os.path.join(out, 'report.json')}")
    return 0


def _bake_demo(context, suzanne, ground, settings):
    """The demo's two bakes: Suzanne as the options say (per vertex by default),
    the one-quad floor to an image lightmap (--image-size, the demo's default
    DEMO_IMAGE_SIZE); each casts against the whole scene.  One report of both."""
    from dataclasses import replace
    from ..bake.job import BakeJob
    from ..blender.progress import Progress
    reports = [BakeJob(context, [obj], s).run(Progress(context, f"PRT bake {obj.name}"))
               for obj, s in ((suzanne, settings), (ground, replace(settings, target='IMAGE')))]
    report = dict(reports[0])
    report["objects"] = [o for r in reports for o in r["objects"]]
    report["warnings"] = list(dict.fromkeys(w for r in reports for w in r.get("warnings", ())))
    return report


def _check_hdri(name):
    from ..evaluation import demo_scene
    if name not in demo_scene.HDRIS:
        raise CliError(f"--hdri {name!r} is not one of Blender's bundled HDRIs: "
                       f"{', '.join(demo_scene.HDRIS)}")


def cmd_build(args):
    from ..blender import files
    files.check_output_folder(args.out, "--out")
    try:
        from ..tools import extension_build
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
    from ..evaluation import benchmark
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
    from ..blender import files
    files.check_output_folder(args.out, "--out")
    if args.file or bpy.data.filepath:      # a file given, or the one Blender has open
        scene = _open(args.file)
        if args.objects is not None:
            objects = _named_objects(scene, _object_names(args.objects))
        else:
            objects = [o for o in scene.objects if o.select_get() and o.type == 'MESH']
    else:
        from ..evaluation import demo_scene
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
