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
