"""Command line of PRT Lighting: one argument parser for both ways in.

Inside Blender (the extension registers it as the CLI command ``prt``)::

    blender scene.blend -c prt bake --order 5

From a checkout with the bpy module (the checkout is loaded as the extension)::

    python cli.py demo --out out/
"""
import argparse
import os
import sys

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


def build_parser():
    """The one parser for `blender -c prt ...` and `python cli.py ...`."""
    p = argparse.ArgumentParser(prog="prt", description="PRT Lighting: bake and relight SH transfer")
    sub = p.add_subparsers(dest="command", required=True)

    def bake_options(sp):
        sp.add_argument("--mode", choices=("SHADOWED", "UNSHADOWED", "INTERREFLECTED"), default="SHADOWED")
        sp.add_argument("--bounces", type=int, default=2,
                        help="diffuse bounces between the baked objects (INTERREFLECTED), default 2")
        sp.add_argument("--order", type=int, default=5, help="SH order (bands 0..order-1), default 5")
        sp.add_argument("--rays", type=int, default=256, help="visibility rays per vertex, default 256")
        sp.add_argument("--dering", choices=("AUTO", "NONE", "HANNING", "LANCZOS"), default="AUTO")
        sp.add_argument("--seed", type=int, default=0)

    sp = sub.add_parser("bake", help="bake transfer on meshes of a .blend and relight them")
    sp.add_argument("file", nargs="?", help=".blend to open (default: the file Blender has open)")
    sp.add_argument("--objects", help="comma-separated object names (default: the selected meshes)")
    bake_options(sp)
    sp.add_argument("--output", help="where to save (default: save the input file in place)")
    sp.add_argument("--report", help="write the bake report JSON here")
    sp.set_defaults(func=cmd_bake)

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
    return p


def main(argv):
    """Entry point inside the extension package (both ways in end here)."""
    args = build_parser().parse_args(list(argv))
    try:
        return args.func(args)
    except CliError as exc:
        print(f"prt {args.command}: error: {exc}", file=sys.stderr)
        return 2


class CliError(Exception):
    pass


def _open(path):
    import bpy
    if path:
        if not os.path.isfile(path):
            raise CliError(f"no such file: {path}")
        bpy.ops.wm.open_mainfile(filepath=os.path.abspath(path))
    return bpy.context.scene


def _save(path):
    import bpy
    target = path or bpy.data.filepath
    if not target:
        raise CliError("nothing to save to: give --output")
    os.makedirs(os.path.dirname(os.path.abspath(target)), exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(target), check_existing=False)
    return target


def _write_report(path, report):
    import json
    import bpy
    if not path:
        return
    report = dict(report, blender=bpy.app.version_string)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(report, f, indent=2)


def _settings(args):
    from .operators.adapters import pipeline
    return pipeline.BakeSettings(mode=args.mode, order=args.order, rays=args.rays,
                                 dering=args.dering, seed=args.seed, bounces=args.bounces)


def _bake(context, objects, args):
    from .operators.adapters import pipeline
    from .operators.adapters.progress import Progress
    try:
        return pipeline.BakeJob(context, objects, _settings(args)).run(Progress(context, "PRT bake"))
    except pipeline.BakeInputError as exc:
        raise CliError(str(exc)) from exc


def _summary(report):
    shared = report.get("seconds", {})
    print(f"  world {shared.get('world', 0.0):.2f} s, BVH {shared.get('bvh_build', 0.0):.2f} s")
    for o in report["objects"]:
        est = o["error_estimate"]["total"]
        est = "unknown" if est is None else f"{est:.1%}"
        print(f"  {o['name']}: {o['vertices']} vertices, {o['mode'].lower()} order {o['order']}, "
              f"{o['rays_cast']} rays, {sum(o['seconds'].values()):.2f} s, estimated error {est}")


def cmd_bake(args):
    import bpy
    scene = _open(args.file)
    if args.objects:
        names = [n.strip() for n in args.objects.split(",") if n.strip()]
        missing = [n for n in names if n not in scene.objects]
        if missing:
            raise CliError(f"no object named {', '.join(missing)} in the scene")
        objects = [scene.objects[n] for n in names]
    else:
        objects = [o for o in scene.objects if o.select_get()]
    report = _bake(bpy.context, objects, args)
    _summary(report)
    print(f"saved {_save(args.output)}")
    _write_report(args.report, report)
    return 0


def cmd_relight(args):
    from .operators.adapters import pipeline
    scene = _open(args.file)
    try:
        report = pipeline.relight_objects(scene, scene.objects, dering=scene.prt_lighting.dering)
    except pipeline.BakeInputError as exc:
        raise CliError(str(exc)) from exc
    print(f"relit {len(report['objects'])} object(s); saved {_save(args.output)}")
    _write_report(args.report, report)
    return 0


def cmd_demo(args):
    import bpy
    from .operators.adapters import demo_scene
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


def cmd_build(args):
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


if __name__ == "__main__":
    # Script mode: `python cli.py ...` (or `blender -b --python cli.py -- ...`).
    args = sys.argv[1:]
    if "--" in args:
        args = args[args.index("--") + 1:]
    os.environ.setdefault("BLENDER_USER_RESOURCES",
                          __import__("tempfile").mkdtemp(prefix="prt_user_"))
    ext = load_checkout_as_extension()
    sys.exit(ext.cli.main(args))
