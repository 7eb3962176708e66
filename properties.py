"""Settings the panels show: Scene.prt_lighting (saved with the file) and the
bake progress on the WindowManager (never saved).  The bake settings' bpy
properties, the Scene's and the prt.bake operator's, are built here from the one
table in bake/settings.py (``bake_properties``): bake/ itself calls no bpy."""
import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

from .bake.settings import SETTINGS


def bake_properties(operator=False):
    """The bpy properties of the bake settings (bake/settings.py SETTINGS), as
    annotations: the Scene's, or with ``operator`` the prt.bake operator's (its
    wider hard limits, ``Setting.accept``)."""
    out = {}
    for s in SETTINGS:
        if not s.ui:
            continue
        kw = {"name": s.label, "description": s.help, "default": s.default}
        if s.items:
            out[s.name] = EnumProperty(items=s.items, **kw)
            continue
        if s.type is bool:
            out[s.name] = BoolProperty(**kw)
            continue
        if s.type is str:
            out[s.name] = StringProperty(**kw)
            continue
        low, high = s.accept if operator and s.accept else (s.min, s.max)
        for key, value in (("min", low), ("max", high), ("soft_min", s.soft_min),
                           ("soft_max", s.soft_max), ("precision", s.precision)):
            if value is not None:
                kw[key] = value
        out[s.name] = (FloatProperty if s.type is float else IntProperty)(**kw)
    return out


class PRT_SceneSettings(bpy.types.PropertyGroup):
    __annotations__ = {
        **bake_properties(),
        "live": BoolProperty(name="Live", description="Relight the baked objects whenever the world's "
                             "rotation, strength or image changes, and on every frame", default=False,
                             update=lambda self, context: _live_toggled(self, context)),
    }


def _live_toggled(settings, context):
    from . import live
    live.set_live(settings.id_data, settings.live)


classes = (PRT_SceneSettings,)


def remember_world(context, world_info):
    """Keep a short summary of the last projection for the World panel (not saved)."""
    import json
    keys = ("kind", "image", "resolution", "order", "bands_used", "strength", "reader", "sanitized",
            "path", "reason")
    summary = {k: world_info.get(k) for k in keys}
    render = world_info.get("render") or {}
    summary["render"] = {k: render.get(k) for k in ("quality", "resolution", "samples", "seconds",
                                                    "cache_hit", "renders")} if render else None
    dering = world_info.get("dering") or {}
    summary["dering"] = {k: dering.get(k) for k in ("mode", "window", "min_before", "min_after")}
    wm = context.window_manager
    if wm is not None and hasattr(wm, "prt_world_info"):
        wm.prt_world_info = json.dumps(summary, default=str)


def attach():
    bpy.types.Scene.prt_lighting = PointerProperty(type=PRT_SceneSettings)
    bpy.types.WindowManager.prt_progress = FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0,
                                                         subtype='FACTOR', options={'SKIP_SAVE'})
    bpy.types.WindowManager.prt_progress_text = StringProperty(name="Progress", options={'SKIP_SAVE'})
    bpy.types.WindowManager.prt_world_info = StringProperty(name="Projected world (JSON)",
                                                            options={'SKIP_SAVE'})


def detach():
    for owner, name in ((bpy.types.Scene, "prt_lighting"), (bpy.types.WindowManager, "prt_progress"),
                        (bpy.types.WindowManager, "prt_progress_text"),
                        (bpy.types.WindowManager, "prt_world_info")):
        if hasattr(owner, name):
            delattr(owner, name)
