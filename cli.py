"""Command line of PRT Lighting: the entry point of both ways in.

Inside Blender (the extension registers ``main`` as the CLI command ``prt``)::

    blender scene.blend -c prt bake --order 5

From a checkout with the bpy module (the checkout is loaded as the extension)::

    python cli.py demo --out out/

The parser, the commands and the worker processes of `bake --workers` are the
package command_line/ (parser.py, commands.py, workers.py); this file only
enters it: ``main`` and ``build_parser`` are the parser's, and in script mode it
answers --help and usage errors and starts early workers before bpy loads, then
loads the checkout as the extension (``load_checkout_as_extension``, also used by
the tests and benchmarks) and runs its ``main``.
"""
import os
import sys

EXT_ID = "prt_lighting"
REPO_MODULE = "prt_checkout"
#: The name the checkout is imported under in script mode, before bpy (_script_module).
SCRIPT_PACKAGE = "_prt_checkout_without_bpy"

if __package__:     # the extension's own cli.py: Blender's `prt` command, the tests
    from .command_line.parser import build_parser, main  # noqa: F401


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


def _raise(exc):
    raise exc


def _script_module(name):
    """A bpy-free module of this checkout (``command_line.parser``) in script mode,
    imported under SCRIPT_PACKAGE so that the package's own __init__ (which needs
    bpy) does not run."""
    import importlib
    import types
    if SCRIPT_PACKAGE not in sys.modules:
        package = types.ModuleType(SCRIPT_PACKAGE)
        package.__path__ = [os.path.dirname(os.path.abspath(__file__))]
        sys.modules[SCRIPT_PACKAGE] = package
    return importlib.import_module(f"{SCRIPT_PACKAGE}.{name}")


if __name__ == "__main__":
    # Script mode: `python cli.py ...` (or `blender -b --python cli.py -- ...`).
    args = sys.argv[1:]
    if "--" in args:
        args = args[args.index("--") + 1:]
    parser = _script_module("command_line.parser")
    try:            # --help and usage errors: answered before bpy loads (it takes seconds)
        parser.build_parser().parse_args(args)
    except SystemExit as exc:
        sys.exit(exc.code)
    os.environ.setdefault("BLENDER_USER_RESOURCES",
                          __import__("tempfile").mkdtemp(prefix="prt_user_"))
    early = parser.start_workers_early(args)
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
