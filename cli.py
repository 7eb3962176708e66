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

    import addon_utils
    import bpy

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
    return p


def main(argv):
    """Entry point inside the extension package (both ways in end here)."""
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    # Script mode: `python cli.py ...` (or `blender -b --python cli.py -- ...`).
    args = sys.argv[1:]
    if "--" in args:
        args = args[args.index("--") + 1:]
    os.environ.setdefault("BLENDER_USER_RESOURCES",
                          __import__("tempfile").mkdtemp(prefix="prt_user_"))
    ext = load_checkout_as_extension()
    sys.exit(ext.cli.main(args))
