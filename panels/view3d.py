"""3D View sidebar tab "PRT": the one-click path."""
import bpy

from .common import draw_actions, draw_last_bake, draw_live, draw_settings


class PRT_PT_view3d(bpy.types.Panel):
    bl_label = "PRT Lighting"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "PRT"

    def draw(self, context):
        draw_settings(self.layout, context.scene.prt_lighting)
        draw_actions(self.layout, context)
        draw_live(self.layout.box(), context)
        draw_last_bake(self.layout.box(), context.object)


classes = (PRT_PT_view3d,)
