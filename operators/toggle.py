"""prt.toggle: show the relit colours or the original ones."""
import bpy

from ..core.errors import PRTError
from ..blender import display, lightmap_store, storage


def baked_objects(objects):
    """Meshes with a PRT bake: vertex colours or a lightmap."""
    return [o for o in objects if o.type == 'MESH'
            and (storage.is_baked(o.data) or lightmap_store.is_baked(o.data))]


class PRT_OT_toggle(bpy.types.Operator):
    bl_idname = "prt.toggle"
    bl_label = "Toggle Relit / Original"
    bl_description = "Switch the displayed and rendered colours between the relit and the original ones"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        objs = baked_objects(context.scene.objects)
        if not objs:
            self.report({'ERROR'}, "No baked mesh in the scene: bake first")
            return {'CANCELLED'}
        target = 'ORIGINAL' if display.showing(objs[0]) == 'RELIT' else 'RELIT'
        try:
            display.show(context, objs, target)
        except PRTError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Showing {target.lower()} colours")
        return {'FINISHED'}


classes = (PRT_OT_toggle,)
