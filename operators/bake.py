"""prt.bake: bake transfer on the selected meshes, then relight them.

Headless (and from scripts) it runs synchronously in execute(). In the UI,
invoke() runs the same job as a modal operator on a timer: a progress bar in the
panel, status-bar text, Esc cancels and writes nothing, and finishing makes one
undo step.
"""
import time
import traceback

import bpy

from ..core.errors import PRTError
from ..bake.job import BakeJob
from ..bake.settings import from_properties
from ..blender import display
from ..blender.progress import Progress
from ..properties import bake_properties, remember_world

STEP_SECONDS = 0.08   # work per timer tick; keeps the UI responsive


class PRT_OT_bake(bpy.types.Operator):
    bl_idname = "prt.bake"
    bl_label = "Bake PRT"
    bl_description = "Bake spherical-harmonic transfer on the selected meshes and relight them"
    bl_options = {'REGISTER', 'UNDO'}

    # Built from the one table of bake settings (bake/settings.py), with wide hard
    # limits: out-of-range values get a clear error from the bake's validation
    # instead of being clamped silently.
    __annotations__ = bake_properties(operator=True)

    def _make_job(self, context):
        return BakeJob(context, context.selected_objects, from_properties(self))

    def _finished(self, context, report):
        remember_world(context, report["world"])
        baked = [context.scene.objects[o["name"]] for o in report["objects"]]
        display.show(context, baked, 'RELIT')
        rays = sum(o["rays_cast"] for o in report["objects"])
        est = max((o["error_estimate"]["total"] for o in report["objects"]), default=0.0)
        self.report({'INFO'}, f"PRT bake: {len(report['objects'])} object(s), {rays} rays, "
                              f"estimated error {est:.1%}")
        for warning in report.get("warnings", ()):
            self.report({'WARNING'}, f"PRT bake: {warning}")

    def _fail(self, exc):
        if not isinstance(exc, PRTError):
            traceback.print_exc()
        self.report({'ERROR'}, f"PRT bake failed, nothing was changed: {exc}")
        return {'CANCELLED'}

    def execute(self, context):
        with Progress(context, "PRT bake") as progress:
            try:
                report = self._make_job(context).run(progress)
            except Exception as exc:  # report every failure; the job wrote nothing
                return self._fail(exc)
        self._finished(context, report)
        return {'FINISHED'}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            self._job = self._make_job(context)
        except Exception as exc:
            return self._fail(exc)
        self._steps = self._job.steps()
        self._progress = Progress(context, "PRT bake")
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.02, window=context.window)
        wm.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def _cleanup(self, context):
        context.window_manager.event_timer_remove(self._timer)
        self._progress.end()
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()

    def modal(self, context, event):
        if event.type == 'ESC':
            self._steps.close()
            self._cleanup(context)
            self.report({'WARNING'}, "PRT bake cancelled; nothing was changed")
            return {'CANCELLED'}
        if event.type != 'TIMER':
            return {'RUNNING_MODAL'}
        deadline = time.perf_counter() + STEP_SECONDS
        try:
            while True:                      # at least one step per tick
                fraction, text = next(self._steps)
                self._progress.update(fraction, text)
                if time.perf_counter() >= deadline:
                    break
        except StopIteration:
            try:
                report = self._job.commit()
            except Exception as exc:
                self._cleanup(context)
                return self._fail(exc)
            self._cleanup(context)
            self._finished(context, report)
            return {'FINISHED'}
        except Exception as exc:
            self._cleanup(context)
            return self._fail(exc)
        for area in context.screen.areas:
            if area.type in {'PROPERTIES', 'VIEW_3D', 'STATUSBAR'}:
                area.tag_redraw()
        return {'RUNNING_MODAL'}


classes = (PRT_OT_bake,)
