"""An equirect map made of a coarse render and fine crops of it.

A world rendered by Cycles into an equirect image (blender/world_render.py) is
sampled at a modest resolution and a few samples per pixel: enough for the
band-limited SH of a sky, not for a sun disc smaller than a coarse texel, whose
power would be a handful of lucky samples.  So compact, very bright places are
rendered again at a finer resolution with many samples (a border render of the
same camera), and the map is composed here:

    fine map = every coarse texel repeated factor x factor times,
               then each fine crop pasted over its box.

Repeating a texel keeps the map's integral: its factor^2 sub-texels subtend
exactly its solid angle (rows split evenly in polar angle, columns in azimuth),
so a coarse texel that is an area average stays one.  Pixels are area averages
(the render's box pixel filter), so a crop replaces exactly the light of its
box.

Boxes are in coarse texels: rows ``[r0, r1)`` (row 0 at +Z), columns
``[c0, c1)`` where ``c0`` may be negative or ``c1`` above W (the box wraps
around the seam at u = 0); a box touching a pole spans every column.  A box is
rendered with the camera turned by ``shift`` coarse columns (``render_shift``)
so that it lies inside the image; column c of the turned render is column
c - shift of the map.

Inside a fine crop, the texels of a sun disc's edge carry nearly all of the
noise of its power (each is a fraction of a sun-bright pixel), so the disc's
own texels (``core_box``: the crop's texels above a threshold times its median,
one texel wider) are rendered once more with many more samples, and pasted
last.

Pure numpy (never imports bpy).
"""
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Box", "box_around", "cluster_box", "core_box", "merge_boxes", "render_shift", "compose"]


@dataclass(frozen=True)
class Box:
    """Coarse texel rows [r0, r1), columns [c0, c1) (may wrap), and why it is refined."""
    r0: int
    r1: int
    c0: int
    c1: int
    why: str = ""

    @property
    def rows(self):
        return self.r1 - self.r0

    @property
    def cols(self):
        return self.c1 - self.c0

    def as_dict(self):
        return {"rows": [self.r0, self.r1], "cols": [self.c0, self.c1], "why": self.why}


def _full_width(r0, r1, W, why):
    return Box(r0, r1, 0, W, why)


def box_around(direction, radius, H, W, margin, why=""):
    """The coarse texels within ``radius + margin`` texels (radius in radians,
    margin in coarse texels) of ``direction`` on an (H, W) map (module doc)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    texel = math.pi / H
    reach = radius / texel + margin                      # in rows
    row = (0.5 - math.asin(max(-1.0, min(1.0, d[2]))) / math.pi) * H
    r0 = max(0, int(math.floor(row - reach)))
    r1 = min(H, int(math.ceil(row + reach)))
    cos_el = math.sqrt(max(0.0, 1.0 - d[2] * d[2]))
    if r0 == 0 or r1 == H or cos_el * W < 4.0 * reach:
        return _full_width(r0, r1, W, why)
    col = (math.pi - math.atan2(d[1], d[0])) / (2.0 * math.pi) * W
    half = reach / cos_el * (W / (2.0 * H))              # columns are 2 pi / W wide
    return Box(r0, r1, int(math.floor(col - half)), int(math.ceil(col + half)), why)


def cluster_box(ids, H, W, margin, max_size, why=""):
    """The box around a cluster of flat texel ids, ``margin`` texels wider on
    every side, or None when the cluster itself spans more than ``max_size``
    texels in rows or columns (a wide bright region is well sampled as it is)."""
    rows, cols = np.divmod(np.asarray(ids), W)
    lo, hi = int(rows.min()), int(rows.max()) + 1
    u = np.unique(cols)
    gaps = np.diff(np.concatenate([u, [u[0] + W]]))     # circular gaps after each column
    k = int(np.argmax(gaps))
    start = int(u[(k + 1) % u.size])                     # the span starts after the widest gap
    span = W - int(gaps[k]) + 1
    if hi - lo > max_size or span > max_size:
        return None
    r0, r1 = max(0, lo - margin), min(H, hi + margin)
    if r0 == 0 or r1 == H:
        return _full_width(r0, r1, W, why)
    c0 = start - margin
    c1 = start + span + margin
    if c1 - c0 >= W:
        return _full_width(r0, r1, W, why)
    return Box(r0, r1, c0, c1, why)


def core_box(crop, box, factor, threshold, max_size, why=""):
    """The fine texels of a crop (of coarse ``box``) whose luminance is above
    ``threshold`` x the crop's median, one texel wider on every side, as a Box
    in *fine* texels; None when there are none or they span more than
    ``max_size`` fine texels."""
    lum = np.asarray(crop, dtype=np.float64)[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
    rows, cols = np.nonzero(lum > threshold * float(np.median(lum)))
    if not rows.size:
        return None
    r0, r1 = max(0, int(rows.min()) - 1), min(lum.shape[0], int(rows.max()) + 2)
    c0, c1 = max(0, int(cols.min()) - 1), min(lum.shape[1], int(cols.max()) + 2)
    if r1 - r0 > max_size or c1 - c0 > max_size:
        return None
    f = int(factor)
    return Box(box.r0 * f + r0, box.r0 * f + r1, box.c0 * f + c0, box.c0 * f + c1, why)


def _overlap(a, b, W):
    if a.r1 <= b.r0 or b.r1 <= a.r0:
        return False
    if a.cols >= W or b.cols >= W:
        return True
    for s in (-W, 0, W):
        if a.c0 < b.c1 + s and b.c0 + s < a.c1:
            return True
    return False


def _union(a, b, W):
    r0, r1 = min(a.r0, b.r0), max(a.r1, b.r1)
    why = "; ".join(x for x in (a.why, b.why) if x)
    if a.cols >= W or b.cols >= W:
        return _full_width(r0, r1, W, why)
    # bring b next to a (the shift that overlaps), then take the hull
    s = min((-W, 0, W), key=lambda t: abs((b.c0 + b.c1) / 2 + t - (a.c0 + a.c1) / 2))
    c0, c1 = min(a.c0, b.c0 + s), max(a.c1, b.c1 + s)
    if c1 - c0 >= W:
        return _full_width(r0, r1, W, why)
    return Box(r0, r1, c0, c1, why)


def merge_boxes(boxes, W):
    """Overlapping boxes joined into one (their hull), until none overlap."""
    out = list(boxes)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                if _overlap(out[i], out[j], W):
                    out[i] = _union(out[i], out[j], W)
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return out


def render_shift(box, W):
    """Coarse columns to turn the camera by so that the box lies inside
    [0, W): its centre goes to the middle of the image (0 for a full-width box)."""
    if box.cols >= W:
        return 0
    return W // 2 - (box.c0 + box.c1) // 2


def compose(coarse, crops, factor, cores=()):
    """The fine map: ``coarse`` (H, W, C) with every texel repeated ``factor``
    times along both axes, then each crop pasted over its box, then each core.

    crops: (Box, (box.rows * factor, box.cols * factor, C) array) pairs, boxes
    in coarse texels; cores: the same with boxes in fine texels (``core_box``);
    a crop's columns start at its box's c0 (wrapped into the map).  Returns
    float32 (H factor, W factor, C)."""
    f = int(factor)
    fine = np.repeat(np.repeat(np.asarray(coarse, dtype=np.float32), f, axis=0), f, axis=1)
    for scale, pieces in ((f, crops), (1, cores)):
        for box, crop in pieces:
            crop = np.asarray(crop, dtype=np.float32)
            want = (box.rows * scale, box.cols * scale)
            if crop.shape[:2] != want:
                raise ValueError(f"crop of {box} has shape {crop.shape[:2]}, expected {want}")
            cols = np.mod(np.arange(box.c0 * scale, box.c1 * scale), fine.shape[1])
            fine[box.r0 * scale:box.r1 * scale, cols] = crop
    return fine
