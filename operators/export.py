"""prt.export (File > Export > PRT Lighting (.glb + web viewer)): the baked meshes
to FOLDER/scene.glb with their transfer, and the web viewer beside it
(bake/export_job.py, docs/export.md).  It changes nothing in the file."""
import bpy

from ..core.errors import PRTError
from ..bake import export_job


class PRT_OT_export(bpy.types.Operator):
    bl_idname = "prt.export"
    bl_label = "Export PRT (.glb + viewer)"
    bl_description = ("Write the baked meshes with their transfer to scene.glb in a folder, with a web "
                      "viewer that relights them in real time")
    bl_options = {'REGISTER'}

    directory: bpy.props.StringProperty(name="Folder", subtype='DIR_PATH',
                                        description="An existing folder for scene.glb and the viewer")
    filter_folder: bpy.props.BoolProperty(default=True, options={'HIDDEN'})
    order: bpy.props.IntProperty(name="Order", default=0, min=0, max=64,
                                 description="Export fewer bands (e.g. 3: 9 coefficients); 0 = as baked")
    viewer: bpy.props.BoolProperty(name="Web Viewer", default=True,
                                   description="Write index.html and its scripts beside scene.glb")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        try:
            report = export_job.export_scene(context.scene, bpy.path.abspath(self.directory),
                                             order=self.order or None, viewer=self.viewer)
        except PRTError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Exported {len(report['objects'])} mesh(es) to {report['glb']} "
                              f"({report['bytes']:,} bytes)")
        return {'FINISHED'}


def menu_entry(self, context):
    self.layout.operator(PRT_OT_export.bl_idname, text="PRT Lighting (.glb + web viewer)")


def add_menu():
    bpy.types.TOPBAR_MT_file_export.append(menu_entry)


def remove_menu():
    bpy.types.TOPBAR_MT_file_export.remove(menu_entry)


classes = (PRT_OT_export,)
