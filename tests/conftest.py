"""Test set-up: core tests run on numpy alone; Blender tests load the checkout
as a real extension (bl_ext.<repo>.prt_lighting), exactly as Blender would."""
import os
import sys
import tempfile

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

# Sandbox Blender's user config before bpy is imported anywhere.
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="prt_user_"))


@pytest.fixture(scope="session")
def ext():
    """The extension package, loaded through Blender's extension system."""
    pytest.importorskip("bpy")
    import cli
    return cli.load_checkout_as_extension()


@pytest.fixture
def clean_scene(ext):
    """An empty home file; extensions stay enabled."""
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    yield bpy.context.scene


_SESSION = {}


def pytest_sessionfinish(session, exitstatus):
    _SESSION["exitstatus"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """The bpy module before 5.0 crashes (4.2) or hangs (4.5) at interpreter exit
    once the extension registered its callbacks (blender/compat.py):
    there, end the run here with pytest's own exit status."""
    compat = next((m for name, m in list(sys.modules.items())
                   if name.endswith(".prt_lighting.blender.compat")), None)
    if compat is not None and "exitstatus" in _SESSION and compat.crashes_at_exit():
        compat.exit_process(_SESSION["exitstatus"])
