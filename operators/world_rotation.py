"""prt.add_world_rotation: give the world a Mapping node for the "Rotate lighting" control."""
import bpy

from .. import live
from ..core.errors import PRTError


class PRT_OT_add_world_rotation(bpy.types.Operator):
    bl_idname = "prt.add_world_rotation"
    bl_label = "Add Rotation Control"
    bl_description = ("Put Texture Coordinate > Mapping in front of the world's Environment Texture, "
                      "so the lighting can be turned (and keyframed) from the PRT panel")
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        if context.scene is None or context.scene.world is None:
            cls.poll_message_set("The scene has no world: add one in the World properties first")
            return False
        return True

    def execute(self, context):
        try:
            live.add_rotation_mapping(context.scene.world)
        except PRTError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        return {'FINISHED'}


classes = (PRT_OT_add_world_rotation,)
