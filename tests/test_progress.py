"""blender/progress.py: Progress as a context manager, with sub-ranges."""
import pytest

from blender_helpers import module

bpy = pytest.importorskip("bpy")


def test_sub_ranges_map_onto_the_whole_and_exit_ends(ext, capsys):
    progress = module(ext, "progress")
    wm = bpy.context.window_manager
    with progress.Progress(bpy.context, "PRT test") as p:
        with p.range(0.2, 0.8) as sub:
            sub.update(0.5, "half")
            assert wm.prt_progress == pytest.approx(0.5)
            assert wm.prt_progress_text == "PRT test: half (50%)"
            sub.range(0.5, 1.0).update(0.5)
            assert wm.prt_progress == pytest.approx(0.2 + 0.75 * 0.6)
        p.update(1.5)                                   # clamped
        assert wm.prt_progress == 1.0
    assert wm.prt_progress == 0.0 and wm.prt_progress_text == ""
    printed = capsys.readouterr().out.splitlines()
    assert printed == ["PRT test: half (50%)", "PRT test (65%)", "PRT test (100%)"]


def test_follow_shows_every_step_and_returns_the_value(ext):
    progress = module(ext, "progress")
    seen = []

    def steps():
        yield 0.0, "a"
        yield 0.5, "b"
        return "done"

    p = progress.Progress(bpy.context, "PRT test")
    p.show = lambda f, text="": seen.append((f, text))
    assert p.range(0.5, 1.0).follow(steps()) == "done"
    assert seen == [(0.5, "a"), (0.75, "b")]
    assert progress.Range().follow(steps()) == "done"     # a bare Range shows nothing
