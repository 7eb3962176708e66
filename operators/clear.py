"""prt.clear: remove exactly what bake and relight added."""
import bpy

from ..blender import lightmap_atlas, lightmap_store, linked, storage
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
        kept = [o for o in objs if linked.not_saved(o.data)]
        if kept:    # linked: a clear would not be saved, the bake would be back on reopening
            level = {'ERROR'} if len(kept) == len(objs) else {'WARNING'}
            self.report(level, "Not cleared, the change would not be saved in this file: "
                        + "; ".join(f"'{o.name}' ({linked.not_saved(o.data)})" for o in kept))
            if len(kept) == len(objs):
                return {'CANCELLED'}
            objs = [o for o in objs if o not in kept]
        for obj in objs:
            storage.clear(obj.data)
            if lightmap_store.is_baked(obj.data):   # an atlas member: only its rectangle is cleared
                lightmap_atlas.release(obj.data)
                lightmap_atlas.remove_rectangle(obj.data)
            lightmap_store.clear(obj.data)
        self.report({'INFO'}, f"Cleared PRT data from {len(objs)} mesh(es)")
        return {'FINISHED'}


classes = (PRT_OT_clear,)
