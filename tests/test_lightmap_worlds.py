"""Lightmaps under worlds Cycles renders and on an imported floor (issue 23): the
one-quad floor under Suzanne (evaluation/lightmaps.floor_scene, subdivided once),
a 128 px lightmap at order 5, rendered top-down through Use in Material against
Cycles' Diffuse Direct pass of the same view at 64 spp (docs/lightmaps.md has the
figures)."""
import os

import pytest

bpy = pytest.importorskip("bpy")

from blender_helpers import module, select_only  # noqa: E402

#: (floor, shadow) relative RMSE allowed; measured at load 12 in the comment.
LIMITS = {
    "sky": (0.045, 0.11),        # measured 2.8% / 8.2% (the aureole's band limit, the sun's penumbra)
    "graded": (0.065, 0.09),     # measured 4.3% / 5.9% (half of the floor's is pixel noise)
    "obj": (0.04, 0.06),         # measured 2.7% / 3.3%, as the floor Blender made itself
}


def _obj_floor(lm, scene, floor, tmp_path):
    """The floor written to OBJ and imported again (Y up on disk: the importer turns
    it, and gives it custom normals and its UVs), in the old floor's place."""
    path = os.path.join(str(tmp_path), "floor.obj")
    select_only(bpy.context, [floor])
    bpy.ops.wm.obj_export(filepath=path, export_selected_objects=True, export_materials=False)
    bpy.data.objects.remove(floor)
    bpy.ops.wm.obj_import(filepath=path)
    floor = bpy.context.selected_objects[0]
    floor.data.materials.clear()
    floor.data.materials.append(lm.white_diffuse("Imported floor"))
    assert [u.name for u in floor.data.uv_layers] == ["UVMap"] and len(floor.data.vertices) == 4
    return floor


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(LIMITS))
def test_a_floor_lightmap_against_cycles(ext, case, tmp_path):
    lm = module(ext, "evaluation.lightmaps")
    worlds = module(ext, "evaluation.worlds")
    scene, occ, floor = lm.floor_scene(subdivisions=1)
    if case == "sky":
        worlds.sky(scene)                   # sun at 10 degrees: a long, hard shadow
    elif case == "graded":
        worlds.graded_hdri(scene)           # forest graded, mixed 35% with sunset
    else:
        floor = _obj_floor(lm, scene, floor, tmp_path)
    ref = lm.render_passes(scene, 128, 64, [occ], passes=("Diffuse Direct",))["Diffuse Direct"]
    select_only(bpy.context, [floor])
    assert bpy.ops.prt.bake(target='IMAGE', image_size=128) == {'FINISHED'}
    assert bpy.ops.prt.use_in_material() == {'FINISHED'}
    prt = lm.render_passes(scene, 128, 16, [occ], passes=("Emit",))["Emit"]
    floor_err, shadow_err, shadow_px = lm.compare(prt, ref)
    print(f"{case}: floor {floor_err:.2%}, shadow {shadow_err:.2%} ({shadow_px} px)")
    assert shadow_px > 200
    assert floor_err < LIMITS[case][0] and shadow_err < LIMITS[case][1], (floor_err, shadow_err)
