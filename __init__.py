"""PRT Lighting: precomputed radiance transfer with spherical harmonics."""
import bpy

from . import live, operators, panels, properties
from .blender import cache

# One class list, registered in this order and unregistered in reverse.
classes = (*properties.classes, *operators.classes, *panels.classes)

_cli_handle = None


def register():
    global _cli_handle
    if getattr(register, "_done", False):
        unregister()
    for cls in classes:
        bpy.utils.register_class(cls)
    properties.attach()
    operators.export.add_menu()     # File > Export
    live.register()         # live relighting handlers (depsgraph, frame change, load)
    from . import cli
    _cli_handle = bpy.utils.register_cli_command("prt", cli.main)
    register._done = True


def unregister():
    global _cli_handle
    if not getattr(register, "_done", False):
        return
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    live.unregister()
    operators.export.remove_menu()
    cache.clear_all()       # every in-memory cache of the extension (blender/cache.py)
    properties.detach()
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
    register._done = False
