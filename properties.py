"""Settings the panels show: Scene.prt_lighting (saved with the file) and the
bake progress on the WindowManager (never saved)."""
import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

from .blender import rays
from .core.sh import MAX_ORDER

MODE_ITEMS = (
    ('SHADOWED', "Shadowed", "Cast rays for self- and scene shadowing (Sloan 2002)"),
    ('UNSHADOWED', "Unshadowed", "Analytic cosine transfer, no rays"),
    ('INTERREFLECTED', "Interreflected",
     "Shadowed plus diffuse light bounced between the baked objects (Sloan 2002)"),
)
SUN_ITEMS = (
    ('AUTO', "Auto", "Take compact, very bright suns out of the SH and shadow them with rays "
                     "(a wide bright sky stays in the SH)"),
    ('OFF', "Off", "Everything in the SH"),
    ('1', "1 Sun", "The brightest compact cluster"),
    ('2', "2 Suns", "The two brightest compact clusters"),
    ('3', "3 Suns", "The three brightest compact clusters"),
    ('4', "4 Suns", "The four brightest compact clusters"),
)
DERING_ITEMS = (
    ('AUTO', "Auto", "Window the lighting only when its reconstruction goes negative"),
    ('NONE', "None", "Use the projected coefficients as they are"),
    ('HANNING', "Hanning", "Always apply a Hanning window"),
    ('LANCZOS', "Lanczos", "Always apply a Lanczos (sinc) window"),
)


class PRT_SceneSettings(bpy.types.PropertyGroup):
    mode: EnumProperty(name="Mode", items=MODE_ITEMS, default='SHADOWED')
    order: IntProperty(name="Order", description="SH bands 0..order-1 (order 5 = 25 coefficients)",
                       default=5, min=1, max=MAX_ORDER, soft_max=12)
    rays: IntProperty(name="Rays", description="Visibility rays per vertex", default=256, min=1,
                      soft_max=4096, max=65536)
    dering: EnumProperty(name="Deringing", items=DERING_ITEMS, default='AUTO')
    seed: IntProperty(name="Seed", description="Seed of the per-vertex sample sets", default=0, min=0)
    auto_order: BoolProperty(name="Auto Order", default=False,
                             description="Bake the smallest order whose estimated error meets the "
                                         "tolerance (a constant world needs band 0 only)")
    tolerance: FloatProperty(name="Tolerance", default=0.05, min=0.001, max=0.5, precision=3,
                             description="Auto order: the estimated relative error to meet")
    noise_target: FloatProperty(name="Noise Target", default=0.0, min=0.0, max=0.5, precision=4,
                                description="Adaptive rays: a vertex stops casting once its estimated "
                                            "error is below this fraction of the object's level "
                                            "(0: every vertex casts all its rays)")
    bounces: IntProperty(name="Bounces", description="Diffuse bounces between the baked objects "
                         "(Interreflected mode; 0 = shadowed)", default=2, min=0, max=64, soft_max=8)
    suns: EnumProperty(name="Suns", items=SUN_ITEMS, default='AUTO',
                       description="Sun-aware PRT: suns as directional lights with their own shadow rays")
    sun_rays: IntProperty(name="Sun Rays", description="Shadow rays per vertex and sun, over its disc",
                          default=8, min=1, max=1024, soft_max=64)
    early_stop: BoolProperty(name="Early Stop", default=True,
                             description="A vertex stops casting once more rays would not change its "
                                         "error under any of the test worlds (Rays stays the cap)")
    ray_engine: EnumProperty(name="Ray Engine", items=rays.ENGINE_ITEMS, default='AUTO',
                             description="What casts the rays: Embree (fast, on every core) where "
                                         "its wheel is installed, or Blender's BVHTree")
    live: BoolProperty(name="Live", description="Relight the baked objects whenever the world's "
                       "rotation, strength or image changes, and on every frame", default=False,
                       update=lambda self, context: _live_toggled(self, context))


def _live_toggled(settings, context):
    from . import live
    live.set_live(settings.id_data, settings.live)


classes = (PRT_SceneSettings,)


def remember_world(context, world_info):
    """Keep a short summary of the last projection for the World panel (not saved)."""
    import json
    keys = ("kind", "image", "resolution", "order", "bands_used", "strength", "reader", "sanitized")
    summary = {k: world_info.get(k) for k in keys}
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
