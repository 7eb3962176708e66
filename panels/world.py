"""Properties > World: the lighting settings and what was projected."""
import bpy

from .common import draw_live, world_summary


class PRT_PT_world(bpy.types.Panel):
    bl_label = "PRT Lighting"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "world"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.prt_lighting
        layout.prop(settings, "order")
        layout.prop(settings, "dering")
        draw_live(layout.box(), context, add_control=True)
        info = world_summary(context)
        if not info:
            layout.label(text="Nothing projected yet")
            return
        col = layout.column(align=True)
        render = info.get("render")
        if info.get("path") == "render" and render:
            col.label(text="Path: Cycles render of the world", icon='RENDER_STILL')
            res = render.get("resolution") or [0, 0]
            took = "cached" if render.get("cache_hit") else f"{render.get('seconds') or 0.0:.2f} s"
            col.label(text=f"Rendered {res[0]}x{res[1]}, {took}")
        else:
            col.label(text=f"Path: direct ({info.get('image') or info.get('kind')})")
        if info.get("resolution"):
            col.label(text=f"At {info['resolution'][1]}x{info['resolution'][0]}, order {info.get('order')}")
        dering = info.get("dering") or {}
        if "min_before" in dering:
            col.label(text=f"Minimum {dering['min_before']:.3g} -> {dering['min_after']:.3g}")


classes = (PRT_PT_world,)
