"""Which lightmaps of a bake share atlas images, and their staged images
(docs/lightmaps.md, Atlases; the packer is core/atlas.py, the .blend side
blender/lightmap_atlas.py).

* A lightmap goes into an atlas when ``atlas`` is on and its side is at most a
  quarter of the Image Size (``SMALL``; Texel Density makes small objects'
  lightmaps small): so with the margins at least 9 share an image.
* An object already in an atlas whose lightmap keeps its size is baked again
  **in place**: its rectangle in the same atlas, the other members untouched.
* The other small lightmaps of the bake, when there are at least two, are packed
  into **new** atlases (each at most Image Size, as small as its tiles allow); a
  lone one keeps an image of its own.  An object that leaves an atlas has its
  old rectangle set to 0 there, and an atlas left without members is removed.
* Tiles have a gutter of half the island margin (lightmap_job.MARGIN) each, so
  two lightmaps are a whole margin apart, each tile's border repeated into its
  gutter, so bilinear filtering (and the mip levels up to 8 texels) never reads
  a neighbour.

The staging is all-or-nothing with the rest of the bake: every atlas image the
bake writes (new or in place) is made under a staging name first, and swapped
in by ``finish`` after every object's stage succeeded.
"""
import numpy as np

from ..core import atlas as core_atlas
from ..blender import lightmap_atlas, lightmap_store

#: A lightmap at most Image Size / SMALL a side goes into an atlas.
SMALL = 4


class Plan:
    """``where`` {object name: atlas entry}, ``groups`` [Group]: the atlases the bake
    writes; a name missing from ``where`` keeps an image of its own."""

    def __init__(self):
        self.where = {}
        self.groups = []


class Group:
    """One atlas the bake writes: ``name`` (the relit image's, None for a new atlas
    until ``finish`` names it), ``width``, ``height``, ``members`` [object name],
    ``staged``."""

    def __init__(self, name, irradiance_name, width, height):
        self.name, self.irradiance_name = name, irradiance_name
        self.width, self.height = int(width), int(height)
        self.members = []
        self.staged = (None, None)


def _in_place(res, size):
    """(relit name, irradiance name, entry) of an object's atlas when it can be
    re-baked in place there, else None."""
    mesh = res.object.data
    meta = lightmap_store.read_meta(mesh) if lightmap_store.is_baked(mesh) else None
    at = lightmap_atlas.placement(meta)
    if at is None or int(meta["size"]) != int(size):
        return None
    relit = lightmap_atlas.image(meta.get("relit_image"))
    irr = lightmap_atlas.image(meta.get("irradiance_image"))
    if relit is None or irr is None or tuple(relit.size) != (at["width"], at["height"]):
        return None
    return meta["relit_image"], meta["irradiance_image"], at


def plan(settings, results, sizes, gutter):
    """The Plan of a bake's texel ``results``, ``sizes`` {name: lightmap side};
    ``gutter``: each tile's, texels."""
    out = Plan()
    if not settings.atlas:
        return out
    small = [r for r in results if sizes[r.name] <= int(settings.image_size) // SMALL]
    fresh, kept = [], {}
    for res in small:
        found = _in_place(res, sizes[res.name])
        if found is None or int(found[2]["gutter"]) != int(gutter):
            fresh.append(res)
            continue
        relit, irr, at = found
        if relit not in kept:
            kept[relit] = Group(relit, irr, at["width"], at["height"])
            out.groups.append(kept[relit])
        kept[relit].members.append(res.name)
        out.where[res.name] = dict(at, gutter=int(at["gutter"]))
    if len(fresh) >= 2:
        packing = core_atlas.pack([sizes[r.name] for r in fresh], int(settings.image_size), 2 * int(gutter))
        new = [Group(None, None, w, h) for w, h in zip(packing.widths, packing.heights)]
        out.groups += new
        for i, res in enumerate(fresh):
            group = new[int(packing.image[i])]
            group.members.append(res.name)
            out.where[res.name] = {"x": int(packing.x[i]), "y": int(packing.y[i]),
                                   "width": group.width, "height": group.height, "gutter": int(gutter)}
    return out


def stage(plan_, tiles):
    """Make every atlas image of ``plan_`` under a staging name; ``tiles`` {name:
    (relit tile, irradiance tile)}.  On failure what was made is removed."""
    made = []
    try:
        for k, group in enumerate(plan_.groups):
            pair = []
            for which, name in ((0, group.name), (1, group.irradiance_name)):
                old = lightmap_atlas.image(name)
                base = lightmap_atlas.read_pixels(old) if old is not None else \
                    np.zeros((group.height, group.width, 3), dtype=np.float32)
                lightmap_atlas.paste_tiles(base, [(tiles[m][which], plan_.where[m]) for m in group.members])
                image = lightmap_atlas.stage_image(f"atlas {k} {which}", base)
                made.append(image)
                pair.append(image)
            group.staged = tuple(pair)
    except BaseException:
        lightmap_store.discard(made)
        raise
    return made


def finish(plan_):
    """Swap the staged atlases in (new ones get the next free names); returns {object
    name: (relit name, irradiance name)} of every atlas member of the bake."""
    out = {}
    for group in plan_.groups:
        if group.name is None:
            group.name, group.irradiance_name = lightmap_atlas.new_names()
        relit = lightmap_atlas.swap_in(group.staged[0], group.name)
        irr = lightmap_atlas.swap_in(group.staged[1], group.irradiance_name)
        for m in group.members:
            out[m] = (relit, irr)
    return out
