"""blender/cache.py: every in-memory cache of the extension, bounded, and emptied
together on file load (live.py's load_post handler)."""
import uuid

import pytest

from blender_helpers import constant_world, module, uv_sphere

bpy = pytest.importorskip("bpy")


def test_bounds_drop_the_oldest_but_keep_the_newest(ext):
    cache = module(ext, "cache")
    name = f"test cache {uuid.uuid4().hex}"
    c = cache.Cache(name, max_entries=2, max_bytes=100)
    for k in "abc":
        c.put(k, k, size=10)
    assert c.keys() == ["b", "c"]                 # max_entries
    c.put("big", 0, size=95)
    assert c.keys() == ["big"]                    # max_bytes, the newest stays
    c.put("huge", 1, size=1000)
    assert c.keys() == ["huge"] and cache.sizes()[name] == 1
    with pytest.raises(ValueError):
        cache.Cache(name)
    cache.clear_all()
    assert len(c) == 0


def test_load_empties_every_cache(ext):
    cache, live = module(ext, "cache"), module(ext, "live")
    relight_job = module(ext, "relight_job")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    constant_world(scene, (0.5, 0.6, 0.7))
    ball = uv_sphere("Ball", segments=8, rings=4)
    ball.select_set(True)
    bpy.ops.prt.bake(mode='UNSHADOWED', order=2)
    relight_job.relight_objects(scene, [ball])
    live.relight_scene(scene, force=True)
    mine = {"relight transfers", "live albedos", "live lighting applied"}
    assert mine <= set(cache.names())
    filled = {name for name, n in cache.sizes().items() if n}
    assert mine <= filled, filled
    bpy.ops.wm.read_homefile(use_empty=True)          # load_post
    assert not any(cache.sizes().values()), cache.sizes()
