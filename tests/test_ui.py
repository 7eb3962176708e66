"""The UI path headless: panels draw the expected controls, and the modal bake
(timer steps, Esc) behaves as in Blender, driven with synthetic events."""
import types

import numpy as np
import pytest

from blender_helpers import constant_world, relit_colors, select_only, snapshot, uv_sphere


class Recorder:
    """Stands in for bpy.types.UILayout and records what a panel draws."""

    def __init__(self, log=None):
        self.log = [] if log is None else log

    def _child(self, *a, **k):
        return Recorder(self.log)

    row = column = box = split = _child

    def operator(self, idname, **kw):
        props = types.SimpleNamespace()
        self.log.append(("operator", idname, props))
        return props

    def prop(self, data, name, **kw):
        assert hasattr(data, name), name
        self.log.append(("prop", name))

    def label(self, text="", **kw):
        self.log.append(("label", text))

    def progress(self, **kw):
        self.log.append(("progress", kw.get("factor")))

    def __setattr__(self, name, value):   # enabled, active, alignment ...
        object.__setattr__(self, name, value)


def draw(panel_cls, context):
    layout = Recorder()
    panel_cls.draw(types.SimpleNamespace(layout=layout), context)
    return layout.log


@pytest.fixture
def scene(ext):
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    constant_world(bpy.context.scene, (0.5, 0.5, 0.5))
    obj = uv_sphere()
    select_only(bpy.context, [obj])
    return bpy.context


def test_panels_draw_settings_actions_and_last_bake(ext, scene):
    import bpy
    panels = ext.panels
    log = draw(panels.view3d.PRT_PT_view3d, scene)
    ops = [e[1] for e in log if e[0] == "operator"]
    assert ops == ["prt.bake", "prt.relight", "prt.toggle", "prt.clear"]
    assert {"mode", "order", "rays", "dering"} <= {e[1] for e in log if e[0] == "prop"}
    assert ("label", "Not baked") in log
    settings = scene.scene.prt_lighting
    settings.order, settings.rays = 3, 32
    bake_props = next(e[2] for e in log if e[1] == "prt.bake")
    log = draw(panels.view3d.PRT_PT_view3d, scene)
    bake_props = next(e[2] for e in log if e[1] == "prt.bake")
    assert (bake_props.order, bake_props.rays) == (3, 32)

    bpy.ops.prt.bake(mode='UNSHADOWED', order=3)
    labels = [e[1] for e in draw(panels.object_data.PRT_PT_object_data, scene) if e[0] == "label"]
    assert any("Unshadowed, order 3" in t for t in labels), labels
    assert any(t.startswith("Estimated error") for t in labels), labels
    assert any(t.startswith("Time ") for t in labels), labels
    world_labels = [e[1] for e in draw(panels.world.PRT_PT_world, scene) if e[0] == "label"]
    assert any("CONSTANT" in t for t in world_labels), world_labels


def test_panel_shows_the_rays_left_uncast(ext, scene):
    import bpy
    sphere = scene.object
    sphere.location.z = 1.2
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=8, y_subdivisions=8, size=6.0)
    ground = bpy.context.object
    select_only(bpy.context, [sphere, ground])
    bpy.context.view_layer.objects.active = ground
    bpy.ops.prt.bake(mode='SHADOWED', order=2, rays=16, suns='OFF')
    culled = ext.blender.storage.read_meta(ground.data)["last_bake"]["leave_out"]["rays_culled"]
    assert culled > 0
    labels = [e[1] for e in draw(ext.panels.object_data.PRT_PT_object_data, bpy.context) if e[0] == "label"]
    assert f"Not cast (meet no object) {culled:,} rays" in labels, labels


def _modal_driver(ext, context, **settings):
    """An object that runs PRT_OT_bake's invoke-time state and modal() unchanged."""
    bake = ext.operators.bake
    from_progress = ext.blender.progress
    op = types.SimpleNamespace(reports=[])
    op.report = lambda kinds, msg: op.reports.append((set(kinds), msg))
    for name in ("_cleanup", "_fail", "_finished", "modal"):
        setattr(op, name, types.MethodType(getattr(bake.PRT_OT_bake, name), op))
    op._job = ext.bake.job.BakeJob(context, context.selected_objects, ext.bake.settings.BakeSettings(**settings))
    op._steps = op._job.steps()
    op._progress = from_progress.Progress(context, "PRT bake")
    op._timer = context.window_manager.event_timer_add(0.5, window=context.window)
    return op


def test_modal_bake_steps_on_timer_and_shows_progress(ext, scene, monkeypatch):
    monkeypatch.setattr(ext.operators.bake, "STEP_SECONDS", 0.0)   # one step per tick
    op = _modal_driver(ext, scene, mode='SHADOWED', order=2, rays=8, chunk=16)
    tick = types.SimpleNamespace(type='TIMER')
    results, fractions = [], []
    for _ in range(10000):
        r = op.modal(scene, tick)
        results.append(r)
        fractions.append(scene.window_manager.prt_progress)
        if r != {'RUNNING_MODAL'}:
            break
    assert results[-1] == {'FINISHED'} and len(results) > 3
    assert fractions[:-1] == sorted(fractions[:-1]) and 0 < fractions[-2] <= 1
    assert scene.window_manager.prt_progress_text == ""          # progress ended
    obj = scene.scene.objects["Sphere"]
    np.testing.assert_allclose(relit_colors(obj.data), 0.5, rtol=1e-5)   # lone sphere: unoccluded
    assert any("estimated error" in m for _, m in op.reports)


def test_modal_bake_escape_cancels_and_writes_nothing(ext, scene, monkeypatch):
    monkeypatch.setattr(ext.operators.bake, "STEP_SECONDS", 0.0)   # one step per tick
    obj = scene.scene.objects["Sphere"]
    before = snapshot(obj.data)
    op = _modal_driver(ext, scene, mode='SHADOWED', order=2, rays=8, chunk=16)
    assert op.modal(scene, types.SimpleNamespace(type='TIMER')) == {'RUNNING_MODAL'}
    assert op.modal(scene, types.SimpleNamespace(type='ESC')) == {'CANCELLED'}
    assert snapshot(obj.data) == before
    assert any('WARNING' in k and "nothing was changed" in m for k, m in op.reports)


def test_toggle_switches_the_solid_shading_colour(ext, scene):
    import bpy
    view = next(a for a in scene.screen.areas if a.type == 'VIEW_3D').spaces.active
    view.shading.color_type = 'MATERIAL'
    bpy.ops.prt.bake(mode='UNSHADOWED', order=2)
    assert view.shading.color_type == 'VERTEX'       # the bake shows its result
    bpy.ops.prt.toggle()        # bake shows relit; toggle -> original (the sphere has no own colours)
    assert view.shading.color_type == 'MATERIAL'
    bpy.ops.prt.toggle()        # -> relit
    assert view.shading.color_type == 'VERTEX'


def test_world_panel_says_which_path_and_the_render(ext, scene):
    """Direct (the constant world of the fixture) or rendered by Cycles (a
    procedural sky: blender/world_render.py), with the render's size and time."""
    import bpy
    from blender_helpers import module
    panels = ext.panels
    bpy.ops.prt.bake(mode='UNSHADOWED', order=2)
    labels = [e[1] for e in draw(panels.world.PRT_PT_world, scene) if e[0] == "label"]
    assert any(t.startswith("Path: direct") for t in labels), labels
    module(ext, "cache").clear_all()          # the next bake renders the world again
    module(ext, "worlds").procedural(scene.scene)
    bpy.ops.prt.bake(mode='UNSHADOWED', order=2)
    labels = [e[1] for e in draw(panels.world.PRT_PT_world, scene) if e[0] == "label"]
    assert "Path: Cycles render of the world" in labels, labels
    shown = next(t for t in labels if t.startswith("Rendered "))
    assert shown.startswith("Rendered 256x128, ") and shown.endswith(" s"), shown
