"""Scene-level settings shown in the panels (Scene.prt_lighting)."""
import bpy

classes = ()


def attach():
    pass


def detach():
    pass
