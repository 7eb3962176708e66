"""Properties > Object Data: bake, relight, toggle, clear and the last bake's figures."""
import bpy

from .common import draw_actions, draw_last_bake


class PRT_PT_object_data(bpy.types.Panel):
    bl_label = "PRT Lighting"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "data"

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type == 'MESH'

    def draw(self, context):
        draw_actions(self.layout, context)
        self.layout.operator("prt.use_in_material", icon='MATERIAL')
        draw_last_bake(self.layout.box(), context.object)


classes = (PRT_PT_object_data,)
