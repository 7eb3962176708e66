"""Stand-in for the Blender binary on a test farm (tests only; there is no Blender here).

Flamenco's `blender-render` command runs ``{blender} {blenderArgs} FILE --command prt
ARGS...``.  The test Manager sets ``blender`` to the Python that runs the tests and
``blenderArgs`` to ``this-file -b -y``, so a Worker runs::

    PYTHON farm_blender_standin.py -b -y [FILE] --command prt ARGS...

and this runs the same command line through the checkout's cli.py, in place of this
process (so that a Worker that stops the task stops the bake)::

    PYTHON cli.py ARGS[0] [FILE] ARGS[1:]       (bake, relight, benchmark: FILE opened)
    PYTHON cli.py ARGS                          (merge: it opens --blend itself)
"""
import os
import sys

CLI = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "cli.py")
#: Blender options that take no value and may come before FILE.
FLAGS = {"-b", "--background", "-y", "--enable-autoexec", "--factory-startup", "-noaudio"}
#: `prt` commands whose first positional argument is the .blend Blender has open.
OPENS_FILE = {"bake", "relight", "benchmark", "farm-submit"}


def translate(argv):
    """The cli.py arguments for a Blender command line (without the executable)."""
    for flag in ("--command", "-c"):
        if flag in argv:
            at = argv.index(flag)
            break
    else:
        raise SystemExit(f"stand-in: no --command in {argv}")
    before, after = argv[:at], argv[at + 1:]
    unknown = [a for a in before if a.startswith("-") and a not in FLAGS]
    files = [a for a in before if not a.startswith("-")]
    if unknown or len(files) > 1 or not after or after[0] != "prt" or len(after) < 2:
        raise SystemExit(f"stand-in: cannot run {argv}")
    command, rest = after[1], after[2:]
    if files and command in OPENS_FILE:
        return [command, files[0], *rest]
    return [command, *rest]


if __name__ == "__main__":
    args = translate(sys.argv[1:])
    sys.stdout.flush()
    os.execv(sys.executable, [sys.executable, CLI, *args])
