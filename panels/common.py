"""Drawing shared by the panels."""
import json

from ..bake.settings import RAY_ENGINE_ITEMS, UI_NAMES
from ..bake import stale
from ..blender import lightmap_store, storage, targets
from .lightmap import draw_lightmap

ENGINE_NAMES = {key: name for key, name, _ in RAY_ENGINE_ITEMS}


def draw_progress(layout, context):
    wm = context.window_manager
    if not getattr(wm, "prt_progress_text", ""):
        return False
    if hasattr(layout, "progress"):
        layout.progress(factor=wm.prt_progress, type='BAR', text=wm.prt_progress_text)
    else:
        layout.label(text=wm.prt_progress_text)
    layout.label(text="Esc cancels; nothing is written until the bake ends", icon='INFO')
    return True


def draw_settings(layout, settings):
    col = layout.column(align=True)
    col.prop(settings, "mode")
    row = col.row(align=True)
    sub = row.row(align=True)
    sub.enabled = not settings.auto_order
    sub.prop(settings, "order")
    row.prop(settings, "auto_order", text="Auto", toggle=True)
    if settings.auto_order:
        col.prop(settings, "tolerance")
    row = col.row()
    row.enabled = settings.mode in ('SHADOWED', 'INTERREFLECTED')
    row.prop(settings, "rays")
    row.prop(settings, "noise_target", text="Noise")
    if settings.mode == 'INTERREFLECTED':
        col.prop(settings, "bounces")
    col.prop(settings, "dering")
    row = col.row(align=True)
    row.prop(settings, "suns")
    sub = row.row()
    sub.enabled = settings.suns != 'OFF' and settings.mode != 'UNSHADOWED'
    sub.prop(settings, "sun_rays", text="Rays")
    row = col.row()
    row.enabled = settings.mode != 'UNSHADOWED'
    row.prop(settings, "ray_engine")
    row.prop(settings, "early_stop", text="Early Stop")
    sub = row.row()
    sub.enabled = settings.early_stop and settings.mode == 'SHADOWED'
    sub.prop(settings, "denoise", text="Denoise")
    col.prop(settings, "target")
    if settings.target == 'IMAGE':
        row = col.row(align=True)
        row.prop(settings, "image_size", text="Size")
        row.prop(settings, "uv_map", text="UV")
        col.prop(settings, "texel_density", text="Texels per Metre")
        col.prop(settings, "atlas", text="Atlas (small lightmaps share images)")


def draw_actions(layout, context):
    settings = context.scene.prt_lighting
    if draw_progress(layout, context):
        return
    op = layout.operator("prt.bake", icon='RENDER_STILL')
    for name in UI_NAMES:           # every bake setting of the panel (bake/settings.py)
        setattr(op, name, getattr(settings, name))
    row = layout.row(align=True)
    row.operator("prt.relight", icon='LIGHT_SUN')
    row.operator("prt.toggle", text="Toggle", icon='ARROW_LEFTRIGHT')
    row.operator("prt.clear", text="Clear", icon='X')


def draw_last_bake(layout, obj):
    mapped = obj is not None and obj.type == 'MESH' and lightmap_store.is_baked(obj.data)
    if mapped:
        draw_lightmap(layout, obj)
    if obj is None or obj.type != 'MESH' or not storage.is_baked(obj.data):
        if not mapped:
            layout.label(text="Not baked")
        return
    try:
        meta = storage.read_meta(obj.data)
    except storage.StorageError as exc:
        layout.label(text=str(exc), icon='ERROR')
        return
    last = meta.get("last_bake", {})
    col = layout.column(align=True)
    col.label(text=f"{meta.get('mode', '?').title()}, order {meta.get('order')}, "
                   f"{last.get('vertices', '?')} vertices")
    where = targets.describe_store(obj, meta)
    if where:
        col.label(text=where[0], icon=where[1])
    reason = stale.reason_for(obj, meta)        # the last relight skipped it (bake/stale.py)
    if reason:
        col.label(text=f"Needs a re-bake: {reason}", icon='ERROR')
    col.label(text=f"Rays cast {last.get('rays_cast', 0):,} (skipped {last.get('rays_skipped', 0):,})")
    if last.get("ray_engine"):
        col.label(text=f"Cast by {ENGINE_NAMES.get(last['ray_engine'], last['ray_engine'])}")
    left = last.get("leave_out") or {}
    if left.get("vertices_analytic"):
        col.label(text=f"Analytic (nothing above) {left['vertices_analytic']:,} vertices")
    if left.get("rays_culled"):
        col.label(text=f"Not cast (meet no object) {left['rays_culled']:,} rays")
    if last.get("order_requested") == "AUTO":
        col.label(text=f"Auto order {meta.get('order')} (tolerance "
                       f"{(last.get('order_choice') or {}).get('tolerance', 0):.1%})")
    secs = last.get("seconds", {})
    if secs:
        col.label(text=f"Time {sum(secs.values()):.2f} s (world and BVH shared by the objects baked together)")
    est = last.get("error_estimate")
    if est:
        col.label(text=f"Estimated error {est['total']:.1%} "
                       f"(noise {est['noise']:.1%}, truncation {est['truncation']:.1%})")
    inter = last.get("interreflection")
    if inter:
        per = inter.get("seconds_per_bounce") or []
        col.label(text=f"{inter['bounces']} bounce(s), gather {inter.get('seconds_gather', 0):.2f} s, "
                       f"{(sum(per) / len(per) if per else 0.0):.3f} s per bounce")
        src = inter.get("sources")
        if src:
            col.label(text=f"Bounce sources {src['vertex_sources']:,} vertices, {src['point_sources']:,} "
                           f"points, {src['rays_cast']:,} rays")
    col.label(text=f"Showing {meta.get('display', 'RELIT').lower()} colours")


def draw_live(layout, context, add_control=False):
    """The "Live" toggle and the "Rotate lighting" control: the Z rotation of
    the world's Mapping node (keyframe it to animate the lighting)."""
    from .. import live
    scene = context.scene
    col = layout.column(align=True)
    col.prop(scene.prt_lighting, "live")
    mapping = live.rotation_mapping(scene.world)
    if mapping is not None:
        col.prop(mapping.inputs["Rotation"], "default_value", index=2, text="Rotate lighting")
    elif live.environment_texture(scene.world) is not None:
        if add_control:
            col.operator("prt.add_world_rotation", icon='ORIENTATION_GIMBAL')
        else:
            col.label(text="No Mapping node: add one in the World panel")


def world_summary(context):
    text = getattr(context.window_manager, "prt_world_info", "")
    return json.loads(text) if text else None
