"""The parser of `prt` and its dispatch: `prt X-Y` runs commands.cmd_X_Y.

One parser for both ways in (cli.py, the entry point): Blender's ``prt`` command
and ``python cli.py``.  In script mode this module is imported before bpy, from
the checkout (cli.py), to answer --help and usage errors at once and to start the
workers of `bake --workers` early; it imports nothing that needs bpy.
"""
import argparse
import os
import sys

from ..core.errors import PRTError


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

    sp = sub.add_parser("merge", help="join the shares of a chunked bake (bake --chunk I/N) into a .blend")
    sp.add_argument("parts", nargs="+", metavar="PART", help="every share's part file, once each")
    sp.add_argument("--blend", help="the .blend the shares were baked from (default: the path "
                                    "stored in the parts)")
    sp.add_argument("--output", help="where to save (default: save the .blend in place)")
    sp.add_argument("--report", help="write the bake report JSON here")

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

    sp = sub.add_parser("relight", help="relight baked meshes under the file's current world")
    sp.add_argument("file", nargs="?")
    sp.add_argument("--output")
    sp.add_argument("--report")

    sp = sub.add_parser("export", help="write OUT/scene.glb (the transfer as glTF vertex attributes, the "
                                       "lighting in its extras) and a web viewer beside it (docs/export.md)")
    sp.add_argument("file", nargs="?", help="baked .blend (default: the file Blender has open)")
    sp.add_argument("--out", required=True, help="output folder (must exist)")
    sp.add_argument("--order", type=int, help="export fewer bands: the first ORDER² coefficients "
                                              "(default: the baked order)")
    sp.add_argument("--no-viewer", action="store_true", help="write scene.glb only")
    sp.add_argument("--report", help="write the export's report (JSON) here")

    sp = sub.add_parser("demo", help="bake and relight the built-in demo scene, save .blend, PNG, report")
    sp.add_argument("--out", default="out", help="output folder (default: ./out)")
    sp.add_argument("--hdri", default="forest", help="bundled HDRI name (default: forest)")
    bake_options(sp)
    sp.set_defaults(image_size=256)     # the floor's lightmap (evaluation/demo_scene.DEMO_IMAGE_SIZE)

    sp = sub.add_parser("build", help="build the extension zips (one per platform, OpenEXR bundled); "
                                      "from a source checkout only")
    sp.add_argument("--out", default="dist", help="output folder for the zips (default: ./dist)")
    sp.add_argument("--wheel-cache", help="where downloaded wheels are kept (default: build/wheels)")
    sp.add_argument("--openexr", default=None, help="pip requirement of the bundled OpenEXR")
    sp.add_argument("--refresh-wheels", action="store_true",
                    help="ask the package index again even for wheels already in the cache")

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
    return p


def main(argv, early_workers=None):
    """Entry point inside the extension package (both ways in end here).
    early_workers: the worker processes of `bake --workers W` that the script
    started before bpy was imported (start_workers_early)."""
    args = build_parser().parse_args(list(argv))
    args.early_workers = early_workers
    from . import commands
    try:
        return getattr(commands, "cmd_" + args.command.replace("-", "_"))(args)
    except PRTError as exc:     # every user-fixable error, whichever part of PRT raised it
        print(f"prt {args.command}: error: {exc}", file=sys.stderr)
        return 2


def _own(name):
    """A bpy-free module of the package this one is in (``bake.settings``,
    ``command_line.workers``): the extension's, or in script mode the checkout's,
    imported without bpy under a name of its own (cli.py)."""
    import importlib
    return importlib.import_module(f"{__package__.rsplit('.', 1)[0]}.{name}")


def _bake_settings():
    """bake/settings.py: the table of the bake settings."""
    return _own("bake.settings")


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
    workers = _own("command_line.workers")
    own, theirs, count = workers.split_shares(args.workers, 1, 1, startup=0.0)
    return workers.Workers(os.path.abspath(args.file), args, args.workers, own, theirs, count, binary="")
