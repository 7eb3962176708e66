"""The bake settings, once: one table (SETTINGS) of every field's name, type,
default, range, enum items, label, help and CLI flag.  From it are built
BakeSettings (here), the Scene properties and the prt.bake operator's properties
(properties.bake_properties), the panel's copy onto the operator (UI_NAMES) and
the bake command's argparse options and worker command lines (cli.py,
``argparse_options`` / ``cli_arguments``); tests/test_settings.py proves they agree.

This module imports core/ only (no bpy, no blender/), so that ``python cli.py``
can build its parser before bpy is imported.
"""
import argparse
import dataclasses
from dataclasses import dataclass

from ..core import interreflection
from ..core import sun as core_sun
from ..core.sh import MAX_ORDER, check_order
from .errors import BakeInputError

MODES = ('UNSHADOWED', 'SHADOWED', 'INTERREFLECTED')
RAY_MODES = ('SHADOWED', 'INTERREFLECTED')      # modes that cast rays
MAX_RAYS = 65536
#: Default shadow rays per vertex and sun (measured: 8 jittered rays beat 1 by up to
#: 2% of rel_rmse under a one-texel sun at 64x128, where Cycles' bilinear
#: footprint makes a penumbra; at 1024x512 sunrise they are within 0.1%).
SUN_RAYS = 8
MAX_SUN_RAYS = 1024
#: ``BakeSettings.order`` for the Auto order (core.adaptive.choose_order).
AUTO = 'AUTO'
#: Orders the Auto order chooses from.
AUTO_ORDERS = range(1, 17)
NO_SHARES_MESSAGE = ("Chunked bakes (--chunk, --workers, merge) support SHADOWED and UNSHADOWED "
                     "only: bounce light needs the whole scene's transfer")

MODE_ITEMS = (
    ('SHADOWED', "Shadowed", "Cast rays for self- and scene shadowing (Sloan 2002)"),
    ('UNSHADOWED', "Unshadowed", "Analytic cosine transfer, no rays"),
    ('INTERREFLECTED', "Interreflected",
     "Shadowed plus diffuse light bounced between the baked objects (Sloan 2002)"),
)
SUN_ITEMS = (
    ('AUTO', "Auto", "Take compact, very bright suns out of the SH and shadow them with rays "
                     "(a wide bright sky stays in the SH)"),
    ('OFF', "Off", "Everything in the SH"),
    ('1', "1 Sun", "The brightest compact cluster"),
    ('2', "2 Suns", "The two brightest compact clusters"),
    ('3', "3 Suns", "The three brightest compact clusters"),
    ('4', "4 Suns", "The four brightest compact clusters"),
)
#: The ray engines (blender/rays.py, which says what each does).
RAY_ENGINE_ITEMS = (
    ('AUTO', "Auto", "Embree where its wheel is installed (Linux x64, Windows x64, macOS 13+), "
                     "else Blender's BVHTree"),
    ('BVHTREE', "BVHTree", "Blender's mathutils BVHTree: one Python call per ray"),
    ('EMBREE', "Embree", "Intel Embree (embreex): whole batches of rays in C, on every core"),
)
TARGET_ITEMS = (
    ('VERTEX', "Vertex Colors", "One value per vertex (or face corner), in colour attributes"),
    ('IMAGE', "Image", "One value per texel of a UV map: a relightable lightmap image per object"),
)
MIN_IMAGE_SIZE = 16
MAX_IMAGE_SIZE = 16384
DERING_ITEMS = (
    ('AUTO', "Auto", "Window the lighting only when its reconstruction goes negative"),
    ('NONE', "None", "Use the projected coefficients as they are"),
    ('HANNING', "Hanning", "Always apply a Hanning window"),
    ('LANCZOS', "Lanczos", "Always apply a Lanczos (sinc) window"),
)


def parse_order(text):
    """--order: a whole number or 'auto'."""
    if str(text).strip().lower() == "auto":
        return AUTO
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"order must be a whole number or 'auto', got '{text}'") from None


def parse_target(text):
    """--target: vertex or image (any case)."""
    value = str(text).strip().upper()
    if value not in ('VERTEX', 'IMAGE'):
        raise argparse.ArgumentTypeError(f"must be vertex or image, got '{text}'")
    return value


@dataclass(frozen=True)
class Setting:
    """One bake setting.  ``min``/``max``, ``soft_min``/``soft_max``: the panel's
    (Scene property's) range; ``accept``: the prt.bake operator's wider hard limits,
    so that an out-of-range value from a script gets the bake's clear error
    (BakeSettings.validate) instead of being clamped silently."""
    name: str                   # BakeSettings field, property name, argparse dest
    default: object
    type: type = int            # int, float, bool or str (an enum of ``items``)
    label: str = ""             # the property's name in the UI
    help: str = ""              # its tooltip
    items: tuple = None         # enum items: (identifier, name, description)
    min: object = None
    max: object = None
    soft_min: object = None
    soft_max: object = None
    precision: int = None
    accept: tuple = None        # (min, max) of the operator's property
    cli: str = None             # the flag of `prt bake` / `prt demo`; None: not on the command line
    cli_help: str = None
    cli_type: object = None     # argparse type (default: ``type``; enums: choices)
    cli_metavar: str = None
    cli_negate: bool = False    # a flag that sets the field False (store_true)
    ui: bool = True             # a Scene.prt_lighting and prt.bake property
    field: bool = True          # a BakeSettings field

    @property
    def dest(self):
        """The argparse dest of the flag."""
        return self.cli[2:].replace("-", "_")


SETTINGS = (
    Setting("mode", 'SHADOWED', str, "Mode", items=MODE_ITEMS, cli="--mode"),
    Setting("order", 5, int, "Order", "SH bands 0..order-1 (order 5 = 25 coefficients)",
            min=1, max=MAX_ORDER, soft_min=1, soft_max=12, accept=(0, 100000), cli="--order",
            cli_type=parse_order,
            cli_help="SH order (bands 0..order-1), default 5; 'auto' picks the smallest "
                     "order whose estimated error meets --tolerance"),
    Setting("auto_order", False, bool, "Auto Order",
            "Bake the smallest order whose estimated error meets the tolerance (a constant world "
            "needs band 0 only)", field=False),
    Setting("rays", 256, int, "Rays", "Visibility rays per vertex", min=1, max=MAX_RAYS, soft_min=1,
            soft_max=4096, accept=(0, 10 ** 9), cli="--rays",
            cli_help="visibility rays per vertex, default 256"),
    Setting("dering", 'AUTO', str, "Deringing", items=DERING_ITEMS, cli="--dering"),
    Setting("seed", 0, int, "Seed", "Seed of the per-vertex sample sets", min=0, cli="--seed"),
    Setting("chunk", 256, ui=False),        # vertices per step of the ray loop, at most
    Setting("bounces", 2, int, "Bounces", "Diffuse bounces between the baked objects "
            "(Interreflected mode; 0 = shadowed)", min=0, max=interreflection.MAX_BOUNCES, soft_max=8,
            accept=(0, 10 ** 6), cli="--bounces",
            cli_help="diffuse bounces between the baked objects (INTERREFLECTED), default 2"),
    # Sun-aware (core.sun, bake/suns.py): 'AUTO', 'OFF' or a count 1..4 (core.sun.parse_mode).
    Setting("suns", 'AUTO', str, "Suns", "Sun-aware PRT: suns as directional lights with their own "
            "shadow rays", items=SUN_ITEMS, cli="--suns", cli_type=str.upper, cli_metavar="AUTO|OFF|N",
            cli_help="sun-aware PRT: take compact suns out of the SH and shadow them with "
                     "rays (AUTO, OFF or a count 1-4), default AUTO"),
    Setting("sun_rays", SUN_RAYS, int, "Sun Rays", "Shadow rays per vertex and sun, over its disc",
            min=1, max=MAX_SUN_RAYS, soft_min=1, soft_max=64, accept=(0, 10 ** 9), cli="--sun-rays",
            cli_help="shadow rays per vertex and sun, jittered over its disc, default 8"),
    # Leave-out and speed (core.adaptive; docs "Leave-out and speed"):
    Setting("tolerance", 0.05, float, "Tolerance", "Auto order: the estimated relative error to meet",
            min=0.001, max=0.5, precision=3, accept=(0.0, 1.0), cli="--tolerance",
            cli_help="--order auto: the estimated relative error to meet, default 0.05"),
    Setting("noise_target", 0.0, float, "Noise Target",
            "Adaptive rays: a vertex stops casting once its estimated error is below this fraction "
            "of the object's level (0: every vertex casts all its rays)",
            min=0.0, max=0.5, precision=4, accept=(0.0, 1.0), cli="--noise-target",
            cli_help="adaptive rays: a vertex stops casting once its estimated relit error "
                     "is below this fraction of the object's RMS level, e.g. 0.005 "
                     "(default 0: --rays at every vertex the bound test leaves)"),
    Setting("first_rays", 32, ui=False, cli="--first-rays",
            cli_help="rays of the first adaptive round, default 32"),
    Setting("leave_out", True, bool, ui=False, cli="--no-leave-out", cli_negate=True,
            cli_help="cast rays even where nothing can occlude (no bound test)"),
    Setting("skip_unchanged", True, bool, ui=False, cli="--force", cli_negate=True,
            cli_help="bake even when nothing changed since the stored bake"),
    Setting("ray_batch", 256, ui=False),    # rays per occlusion call (results depend on it: fixed)
    # The ray engine and the early stop (issue 17; blender/rays.py, core/stopping.py):
    Setting("ray_engine", 'AUTO', str, "Ray Engine", "What casts the rays: Embree (fast, on every "
            "core) where its wheel is installed, or Blender's BVHTree", items=RAY_ENGINE_ITEMS,
            cli="--ray-engine", cli_type=str.upper, cli_metavar="AUTO|BVHTREE|EMBREE",
            cli_help="AUTO (Embree where its wheel is installed, else Blender's BVHTree), BVHTREE "
                     "or EMBREE; default AUTO"),
    Setting("early_stop", True, bool, "Early Stop", "A vertex stops casting once its noise, under any "
            "world, is within what the full Rays leave at a half-shadowed vertex (Rays stays the cap)",
            cli="--all-rays", cli_negate=True,
            cli_help="cast --rays at every vertex the bound test leaves (no early stop: by default "
                     "a vertex stops once its noise, under any world, is within twice what --rays "
                     "leave at a half-shadowed vertex, in variance)"),
    # Fewer rays at equal error (issue 25; bake/denoised.py, core/denoise.py):
    Setting("denoise", False, bool, "Denoise", "Cast half the rays and filter the transfer across the "
            "surface, stopped at shadow edges, contact and creases; where the filter is predicted to "
            "leave more error than every ray, every ray is cast (with Early Stop; Rays stays the cap)",
            cli="--denoise",
            cli_help="cast half of --rays and denoise the transfer across the surface (SHADOWED, with the "
                     "early stop); an object the filter would not help is baked with every ray"),

    # Texel bakes (lightmaps, issue 23; docs/lightmaps.md):
    Setting("target", 'VERTEX', str, "Bake to", "Where the transfer is baked", items=TARGET_ITEMS,
            cli="--target", cli_type=parse_target, cli_metavar="vertex|image",
            cli_help="bake to vertex colours (VERTEX, default) or to a lightmap image per object "
                     "through a UV map (IMAGE)"),
    Setting("image_size", 1024, int, "Image Size", "Lightmap pixels per side (Bake to Image)",
            min=MIN_IMAGE_SIZE, max=MAX_IMAGE_SIZE, soft_min=64, soft_max=4096, accept=(0, 10 ** 6),
            cli="--image-size", cli_help=f"lightmap pixels per side (--target image), default 1024, "
                                         f"{MIN_IMAGE_SIZE} to {MAX_IMAGE_SIZE}"),
    Setting("texel_density", 0.0, float, "Texel Density", "Lightmap texels per metre, the same "
            "for every object: each image is the power of two that gives its surface this density, at "
            "most Image Size (0: every image is Image Size)", min=0.0, max=100000.0, soft_max=1024.0,
            precision=1, accept=(0.0, 1e9), cli="--texel-density",
            cli_help="lightmap texels per metre for every object (--target image): each image the "
                     "power of two that gives it, at most --image-size; default 0 (off)"),
    Setting("atlas", True, bool, "Atlas", "Lightmaps at most a quarter of the Image Size (Texel "
            "Density makes small objects' small) share atlas images, each object in its own rectangle, "
            "instead of an image each", cli="--no-atlas", cli_negate=True,
            cli_help="give every lightmap its own image (--target image): by default lightmaps at most "
                     "a quarter of --image-size are packed into shared atlas images"),
    Setting("uv_map", "", str, "UV Map", "The UV map the lightmap uses (empty: the mesh's render UV "
            "map; none, or overlapping UVs: a new 'PRT Lightmap' UV map made with Lightmap Pack)",
            cli="--uv-map", cli_metavar="NAME",
            cli_help="the UV map of the lightmap (--target image); default: each mesh's render UV map"),)
BY_NAME = {s.name: s for s in SETTINGS}
#: The properties the panel copies from Scene.prt_lighting onto the prt.bake operator.
UI_NAMES = tuple(s.name for s in SETTINGS if s.ui)


class _Rules:
    """What BakeSettings knows beyond its fields (which come from SETTINGS)."""

    @property
    def sun_mode(self):
        """The suns setting as core.sun.parse_mode reads it; 'OFF' for INTERREFLECTED
        (the stored transfer then includes bounces, which the sun's direct part
        cannot be split from)."""
        mode = core_sun.parse_mode(self.suns)
        return 'OFF' if self.mode == 'INTERREFLECTED' else mode

    @property
    def auto_order(self):
        return isinstance(self.order, str) and self.order.upper() == AUTO

    def validate(self, vertices=None):
        """Raise BakeInputError for any bad setting; ``vertices`` (the selection's
        vertex count, if known) puts the memory an over-large order would need in
        the message in total, not only per vertex."""
        if self.mode not in MODES:
            raise BakeInputError(f"Unknown bake mode '{self.mode}'; use one of {', '.join(MODES)}")
        engines = tuple(i[0] for i in RAY_ENGINE_ITEMS)
        if str(self.ray_engine).upper() not in engines:
            raise BakeInputError(f"Unknown ray engine '{self.ray_engine}'; use one of {', '.join(engines)}")
        if self.auto_order:
            if not 0.0 < float(self.tolerance) < 1.0:
                raise BakeInputError(f"The Auto order's tolerance must be between 0 and 1 "
                                     f"(a relative error), got {self.tolerance}")
        if not 0.0 <= float(self.noise_target) < 1.0:
            raise BakeInputError(f"The noise target must be between 0 and 1 (a relative error; "
                                 f"0 casts every ray), got {self.noise_target}")
        if int(self.first_rays) < 2:
            raise BakeInputError(f"The first adaptive round needs at least 2 rays, got {self.first_rays}")
        try:
            if not self.auto_order:
                check_order(self.order)
        except ValueError as exc:
            n = int(self.order) ** 2 if int(self.order) > 0 else 0
            total = ""
            if vertices and n:
                total = (f" ({megabytes(vertices * n * 4)} stored and "
                         f"{megabytes(vertices * n * 16)} working for the {vertices} selected vertices)")
            raise BakeInputError(f"{exc}: order {self.order} needs {n} coefficients per vertex, "
                                 f"{n * 4} bytes stored and {n * 8 * 2} bytes of working memory "
                                 f"per vertex{total}") from exc
        if self.mode in RAY_MODES and not 1 <= int(self.rays) <= MAX_RAYS:
            raise BakeInputError(f"Rays per vertex must be between 1 and {MAX_RAYS}, got {self.rays}")
        try:
            core_sun.parse_mode(self.suns)
        except ValueError as exc:
            raise BakeInputError(str(exc)) from exc
        if isinstance(self.sun_rays, bool) or not 1 <= int(self.sun_rays) <= MAX_SUN_RAYS:
            raise BakeInputError(f"Sun rays per vertex must be between 1 and {MAX_SUN_RAYS}, "
                                 f"got {self.sun_rays}")
        if str(self.target).upper() not in ('VERTEX', 'IMAGE'):
            raise BakeInputError(f"Unknown bake target '{self.target}'; use VERTEX or IMAGE")
        if self.target == 'IMAGE':
            if isinstance(self.image_size, bool) or not MIN_IMAGE_SIZE <= int(self.image_size) <= MAX_IMAGE_SIZE:
                raise BakeInputError(f"The lightmap image size must be between {MIN_IMAGE_SIZE} and "
                                     f"{MAX_IMAGE_SIZE} pixels per side, got {self.image_size}")
            if not 0.0 <= float(self.texel_density) < float("inf"):
                raise BakeInputError(f"The texel density must be 0 (off) or texels per metre, "
                                     f"got {self.texel_density}")
            if self.mode == 'INTERREFLECTED':
                raise BakeInputError("Bake to Image supports SHADOWED and UNSHADOWED: the bounces "
                                     "(INTERREFLECTED) are baked per vertex only so far")
        if self.mode == 'INTERREFLECTED' and not 0 <= int(self.bounces) <= interreflection.MAX_BOUNCES:
            raise BakeInputError(f"Bounces must be between 0 and {interreflection.MAX_BOUNCES}, "
                                 f"got {self.bounces}")


BakeSettings = dataclasses.make_dataclass(
    "BakeSettings", [(s.name, object if s.items else s.type, dataclasses.field(default=s.default))
                     for s in SETTINGS if s.field],
    bases=(_Rules,), namespace={"__module__": __name__,
                                "__doc__": "The settings of one bake: the fields of SETTINGS."})


def megabytes(n):
    return f"{n / 2 ** 20:,.1f} MB" if n < 2 ** 30 else f"{n / 2 ** 30:,.1f} GB"


def from_properties(props):
    """BakeSettings from Scene.prt_lighting or the prt.bake operator (Auto Order on:
    order 'AUTO')."""
    settings = BakeSettings(**{s.name: getattr(props, s.name) for s in SETTINGS if s.ui and s.field})
    if props.auto_order:
        settings.order = AUTO
    return settings


def from_arguments(args):
    """BakeSettings from the parsed options of `prt bake` (argparse_options)."""
    values = {}
    for s in SETTINGS:
        if s.cli:
            value = getattr(args, s.dest)
            values[s.name] = (not value) if s.cli_negate else value
    return BakeSettings(**values)


def argparse_options():
    """(flag, keyword arguments of ArgumentParser.add_argument) of every setting on
    the command line, in table order."""
    out = []
    for s in SETTINGS:
        if not s.cli:
            continue
        if s.cli_negate or s.type is bool:
            kw = {"action": "store_true"}
        elif s.items and s.cli_type is None:
            kw = {"choices": tuple(i[0] for i in s.items), "default": s.default}
        else:
            kw = {"type": s.cli_type or cli_number(s.type, s.min), "default": s.default}
        if s.cli_metavar:
            kw["metavar"] = s.cli_metavar
        if s.cli_help:
            kw["help"] = s.cli_help
        out.append((s.cli, kw))
    return out


def cli_number(kind, low=None):
    """An argparse type: a finite number of ``kind`` (int or float), at least ``low``;
    a bad value is a usage error naming the flag. (For the settings, the upper
    limits and the mode-dependent rules are BakeSettings.validate's.)"""
    def number(text):
        try:
            value = kind(text)
        except ValueError:
            what = "a whole number" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"must be {what}, got '{text}'") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise argparse.ArgumentTypeError(f"must be a finite number, got '{text}'")
        if low is not None and value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {text}")
        return value
    number.__name__ = kind.__name__             # argparse's fallback message names the type
    return number


def cli_arguments(args):
    """The flags that give a worker process these parsed settings (every setting
    on the command line, with this run's value)."""
    out = []
    for s in SETTINGS:
        if not s.cli:
            continue
        value = getattr(args, s.dest)
        if s.cli_negate or s.type is bool:
            if value:
                out.append(s.cli)
        elif value is not None:
            out += [s.cli, repr(value) if isinstance(value, float) else str(value)]
    return out
