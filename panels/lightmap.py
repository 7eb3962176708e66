"""The Last bake box's lines for a lightmap (Bake to Image, docs/lightmaps.md):
what was baked, an image that no longer matches it, and why the last relight
skipped it (bake/stale.py)."""
from ..bake import stale
from ..blender import lightmap_atlas, lightmap_store, stored_meta


def draw_lightmap(layout, obj):
    """Lines for ``obj``'s lightmap (the caller checked lightmap_store.is_baked)."""
    col = layout.column(align=True)
    try:
        meta = stored_meta.read_lightmap_meta_shared(obj.data)
    except lightmap_store.LightmapStoreError as exc:
        col.label(text=str(exc), icon='ERROR')
        return
    size = int(meta.get("size", 0))
    col.label(text=f"Lightmap {size} px on UV map '{meta.get('uv_map', '?')}', "
                   f"{meta.get('mode', '?').title()} order {meta.get('order')}, "
                   f"{int(meta.get('elements', 0)):,} texels", icon='IMAGE_DATA')
    at = lightmap_atlas.placement(meta)         # an atlas member's image is the whole atlas
    expected = (size, size) if at is None else (int(at["width"]), int(at["height"]))
    for image, name in zip(lightmap_store.images(obj.data, meta),
                           (meta.get("relit_image"), meta.get("irradiance_image"))):
        if image is None:
            col.label(text=f"Image '{name}' is missing: Relight makes it again", icon='INFO')
        elif tuple(image.size) != expected:
            col.label(text=f"Image '{image.name}' is {image.size[0]} x {image.size[1]}, baked at "
                           f"{expected[0]} x {expected[1]}: Relight writes it back at that size", icon='INFO')
    reason = stale.lightmap_reason_for(obj)        # the last relight skipped it
    if reason:
        col.label(text=f"Needs a re-bake: {reason}", icon='ERROR')
