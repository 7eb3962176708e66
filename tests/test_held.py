"""What a finished object keeps until the commit (bake/held.py, issue 24): float32
transfer, relit colours and sun visibility, and the stored bake bit for bit the one
the float64 results give; kept as they are where the commit must see them whole."""
import numpy as np
import pytest

from blender_helpers import module, suzanne_scene


@pytest.fixture
def scene(ext):
    return suzanne_scene(ext, grid=12)


def test_held_results_are_float32_and_the_stored_bake_is_the_float64_one(ext, scene):
    J, S, ST = (module(ext, n) for n in ("job", "settings", "storage"))
    context, objs = scene
    settings = S.BakeSettings(order=3, rays=64, skip_unchanged=False, suns='AUTO')
    # A share covering every vertex is not cut to float32 (its part file keeps
    # float64): the same rays, an independent path to the float64 transfer.
    whole = J.BakeJob(context, objs, settings, share=(0, 1))
    for _ in whole.steps():
        pass
    job = J.BakeJob(context, objs, settings)
    for _ in job.steps():
        pass
    for o in objs:
        res, ref = job.results[o.name], whole.results[o.name]
        assert ref.transfer.dtype == np.float64
        assert res.transfer.dtype == np.float32 and res.relit.dtype == np.float32
        assert res.irradiance.dtype == np.float64       # the stored colours are made from it
        assert np.array_equal(res.transfer, ref.transfer[np.argsort(ref.share.ids)].astype(np.float32))
        if res.sun is not None:
            assert res.sun[0].dtype == np.float32
    job.commit()
    for o in objs:
        stored, _ = ST.read_transfer(o.data)
        res = job.results[o.name]
        expect = res.placement.to_items(whole.results[o.name].transfer[np.argsort(whole.results[o.name].share.ids)])
        assert np.array_equal(stored, expect.astype(np.float32))


def test_only_values_float32_holds_unchanged_in_kind_are_cut(ext):
    H = module(ext, "bake.held")
    assert H.storable(np.array([[1.0, -3e38]])) and not H.storable(np.array([[1.0, 1e39]]))
    assert not H.storable(np.array([np.nan])) and not H.storable(np.array([-np.inf]))
    assert H.storable(np.zeros((0, 4)))


def _stored_colours(mesh):
    """Every PRT colour attribute of ``mesh`` (transfer, colours, suns), as float32 arrays."""
    out = {}
    for attr in mesh.color_attributes:
        if attr.name.startswith(("prt", ".prt")):
            buf = np.empty(len(attr.data) * 4, dtype=np.float32)
            attr.data.foreach_get("color", buf)
            out[attr.name] = buf
    return out


def test_what_is_let_go_changes_no_stored_value(ext, monkeypatch):
    """The targets let go once their batch is done, the scene's geometry and ray tree
    before the commit, the own-face test in blocks of triangles (issue 24): the
    stored bake is bit for bit the one of a job that holds everything to the end
    and tests own faces over the whole object at once."""
    import weakref
    J, S, H, BT, G = (module(ext, n) for n in ("job", "settings", "bake.held", "blender.bake_target",
                                                "blender.geometry"))
    context, objs = suzanne_scene(ext, grid=12, hdri="sunset")
    settings = S.BakeSettings(order=3, rays=64, skip_unchanged=False, suns='AUTO')
    stored, reports, refs = {}, {}, []
    for case in ("held to the end", "let go"):
        with monkeypatch.context() as m:
            if case == "held to the end":
                m.setattr(H, "let_go", lambda job, targets, k: None)
                m.setattr(J.BakeJob, "release_scene", lambda self: None)
                m.setattr(BT, "OWN_FACE_BLOCK", 1 << 40)
            else:
                m.setattr(BT, "OWN_FACE_BLOCK", 7)          # many blocks, one not full
                made = G.SceneGeometry.target

                def target(self, obj):
                    t = made(self, obj)
                    refs.append(weakref.ref(t))
                    return t
                m.setattr(G.SceneGeometry, "target", target)
            job = J.BakeJob(context, objs, settings)
            for _ in job.steps():
                pass
            if case == "let go":
                # No target outlives the passes, freed by reference counts alone (no
                # collection of cycles needed, which would come at no set time).
                assert refs and all(r() is None for r in refs)
                assert job.geometry.built_engine is None and job.geometry.points is None
                assert all(r.sun is None or r.sun[1].dtype == np.float32 for r in job.results.values())
            reports[case] = job.commit()
            stored[case] = {o.name: _stored_colours(o.data) for o in objs}
    for o in objs:
        a, b = stored["held to the end"][o.name], stored["let go"][o.name]
        # three transfer blocks at order 3, the relit colours and irradiance, the sun and its normals
        assert a.keys() == b.keys() and len(a) == 7 and ".prt_sun_normal" in a, sorted(a)
        for name in a:
            assert np.array_equal(a[name].view(np.int32), b[name].view(np.int32)), (o.name, name)
    for case in reports:
        assert reports[case]["ray_engine"]["threads"] == reports["held to the end"]["ray_engine"]["threads"]
        assert [r["rays_cast"] for r in reports[case]["objects"]] == \
            [r["rays_cast"] for r in reports["held to the end"]["objects"]]


def test_the_own_face_test_in_blocks_is_the_whole_objects(ext, scene, monkeypatch):
    """BakeTarget.may_hit_own_faces over blocks of triangles gives the very same
    answer as over every triangle at once."""
    BT, G = module(ext, "blender.bake_target"), module(ext, "blender.geometry")
    import bpy
    context, objs = scene
    answers = []
    for block in (1 << 40, 1000, 3):
        monkeypatch.setattr(BT, "OWN_FACE_BLOCK", block)
        geo = G.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get())
        answers.append([geo.target(o).may_hit_own_faces() for o in objs])
    assert 0 < sum(int(a.sum()) for a in answers[0]) < sum(len(a) for a in answers[0])
    for got in answers[1:]:
        assert all(np.array_equal(a, b) for a, b in zip(answers[0], got))
