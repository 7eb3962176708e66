"""prt.relight: relight every baked object from its stored transfer. Never bakes."""
import bpy

from ..core.errors import PRTError
from ..bake import relight_job
from ..properties import remember_world


class PRT_OT_relight(bpy.types.Operator):
    bl_idname = "prt.relight"
    bl_label = "Relight"
    bl_description = "Recompute the relit colours of every baked object under the current world"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        settings = context.scene.prt_lighting
        try:
            report = relight_job.relight_objects(context.scene, context.scene.objects, dering=settings.dering)
        except PRTError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        remember_world(context, report["world"])
        self.report({'INFO'}, f"Relit {len(report['objects'])} object(s)")
        for warning in report.get("warnings", ()):
            self.report({'WARNING'}, f"PRT relight: {warning}")
        return {'FINISHED'}


classes = (PRT_OT_relight,)
