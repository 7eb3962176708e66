"""The bake settings exist once (bake/settings.py SETTINGS): the Scene properties,
the prt.bake operator's properties, BakeSettings and the CLI's options are all
built from that table, and agree in names, defaults, ranges and items."""
import dataclasses
import types

import pytest

from blender_helpers import module

bpy = pytest.importorskip("bpy")

#: Every setting of the command line away from its default (--order auto, flags set).
NON_DEFAULT = ["--mode", "UNSHADOWED", "--order", "auto", "--rays", "17", "--dering", "NONE",
               "--seed", "3", "--bounces", "1", "--suns", "off", "--sun-rays", "3",
               "--tolerance", "0.1", "--noise-target", "0.004", "--first-rays", "8",
               "--no-leave-out", "--force", "--ray-engine", "bvhtree", "--all-rays", "--denoise",
               "--target", "image", "--image-size", "256", "--uv-map", "Lights", "--texel-density", "64",
               "--no-atlas"]


@pytest.fixture(scope="module")
def S(ext):
    return module(ext, "settings")


def scene_rna():
    return bpy.types.Scene.bl_rna.properties["prt_lighting"].fixed_type.properties


def operator_rna():
    return bpy.ops.prt.bake.get_rna_type().properties


def items(prop):
    return [(i.identifier, i.name, i.description) for i in prop.enum_items]


def close(a, b):
    """Equal, floats to single precision (what a float property stores)."""
    if isinstance(a, float) or isinstance(b, float):
        return a == pytest.approx(b, rel=1e-6)
    return a == b


def same_settings(a, b):
    a, b = dataclasses.asdict(a), dataclasses.asdict(b)
    return a.keys() == b.keys() and all(close(a[k], b[k]) for k in a)


def test_scene_and_operator_properties_are_the_table(S):
    scene, op = scene_rna(), operator_rna()
    assert {p.identifier for p in scene} - {"rna_type", "name", "live"} == set(S.UI_NAMES)
    assert {p.identifier for p in op} - {"rna_type"} == set(S.UI_NAMES)
    assert len(S.UI_NAMES) == 19       # with ray_engine and early_stop (issue 17), the lightmap five (23: atlas), denoise (25)
    for name in S.UI_NAMES:
        s, a, b = S.BY_NAME[name], scene[name], op[name]
        assert a.type == b.type and a.name == b.name == s.label, name
        assert a.description == b.description == s.help, name
        assert close(a.default, s.default) and close(b.default, s.default), name
        if s.items:
            assert items(a) == items(b) == [tuple(i) for i in s.items], name
        elif s.type not in (bool, str):
            assert (a.hard_min, a.hard_max) == pytest.approx(
                (s.min if s.min is not None else a.hard_min, s.max if s.max is not None else a.hard_max)), name
            low, high = s.accept or (a.hard_min, a.hard_max)
            assert (b.hard_min, b.hard_max) == pytest.approx((low, high)), name
            assert b.hard_min <= a.hard_min and a.hard_max <= b.hard_max, name     # the operator is wider
            if s.soft_min is not None:
                assert a.soft_min == b.soft_min == s.soft_min, name
            if s.soft_max is not None:
                assert a.soft_max == b.soft_max == s.soft_max, name
            if s.precision is not None:
                assert a.precision == b.precision == s.precision, name


def test_bake_settings_are_the_table(S):
    fields = dataclasses.fields(S.BakeSettings)
    assert [f.name for f in fields] == [s.name for s in S.SETTINGS if s.field]
    assert {f.name: f.default for f in fields} == {s.name: s.default for s in S.SETTINGS if s.field}
    # the properties' defaults make the default BakeSettings, on the panel and on the operator
    scene, op = scene_rna(), operator_rna()
    for rna in (scene, op):
        props = types.SimpleNamespace(**{n: rna[n].default for n in S.UI_NAMES})
        assert same_settings(S.from_properties(props), S.BakeSettings())
    props = types.SimpleNamespace(**{n: scene[n].default for n in S.UI_NAMES})
    props.auto_order = True
    assert S.from_properties(props).order == S.AUTO


def test_panel_ranges_are_what_the_bake_accepts(S):
    """At the ends of the panel's ranges the bake's validation passes; a ray count,
    sun ray count, bounce count or order one past the end is refused."""
    base = {"mode": 'INTERREFLECTED'}
    for s in S.SETTINGS:
        if not s.ui or s.items or s.type is bool:
            continue
        for value in (s.min, s.max):
            if value is not None:
                S.BakeSettings(**base, **{s.name: value}).validate()
    for name in ("rays", "sun_rays", "bounces", "order"):
        with pytest.raises(S.BakeInputError):
            S.BakeSettings(**base, **{name: S.BY_NAME[name].max + 1}).validate()


def test_command_line_is_the_table(ext, S):
    cli = module(ext, "cli")
    parser = cli.build_parser()
    assert S.from_arguments(parser.parse_args(["bake"])) == S.BakeSettings()
    demo_size = module(ext, "evaluation.demo_scene").DEMO_IMAGE_SIZE      # the demo floor's lightmap
    assert S.from_arguments(parser.parse_args(["demo"])) == S.BakeSettings(image_size=demo_size)
    bake = parser._subparsers._group_actions[0].choices["bake"]
    actions = {a.dest: a for a in bake._actions}
    for s in S.SETTINGS:
        if s.cli is None:
            continue
        assert actions[s.dest].option_strings == [s.cli]
        if s.items and s.cli_type is None:
            assert list(actions[s.dest].choices) == [i[0] for i in s.items]
    # every setting given on the command line changes its field, and a worker's command
    # line (cli_arguments) gives it the very same settings
    args = parser.parse_args(["bake", *NON_DEFAULT])
    settings = S.from_arguments(args)
    default = S.BakeSettings()
    changed = {s.name for s in S.SETTINGS if s.cli and getattr(settings, s.name) != getattr(default, s.name)}
    assert changed == {s.name for s in S.SETTINGS if s.cli}
    forwarded = S.cli_arguments(args)
    assert S.from_arguments(parser.parse_args(["bake", *forwarded])) == settings
    assert S.cli_arguments(parser.parse_args(["bake"])).count("--force") == 0
