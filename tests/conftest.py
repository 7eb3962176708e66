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
