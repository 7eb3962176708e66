"""prt.clear: remove exactly what bake and relight added."""
import bpy

from ..blender import storage
from .toggle import baked_objects


class PRT_OT_clear(bpy.types.Operator):
    bl_idname = "prt.clear"
    bl_label = "Clear PRT"
    bl_description = "Remove the baked transfer and relit colours from the selected meshes"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        objs = baked_objects(context.selected_objects)
        if not objs:
            self.report({'ERROR'}, "No baked mesh selected")
            return {'CANCELLED'}
        for obj in objs:
            storage.clear(obj.data)
        self.report({'INFO'}, f"Cleared PRT data from {len(objs)} mesh(es)")
        return {'FINISHED'}


classes = (PRT_OT_clear,)
