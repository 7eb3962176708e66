"""Lightmap atlases: small square lightmaps packed into shared images (a shelf packer).

``pack(sizes, atlas_size, margin)`` places square tiles of ``sizes`` texels a side
into as few ``atlas_size`` x ``atlas_size`` images as a shelf packer finds, each
tile's cell ``size + margin`` wide, the tile in its middle: so two tiles are at
least ``margin`` texels apart and every tile ``margin // 2`` from the image's
edge.  Tiles go biggest first (ties: the lower index first), left to right along
a shelf as high as its first tile, a new shelf above when one is full, a new
image when the shelves reach the top: deterministic, and for power-of-two sizes
(what texel density gives) the shelves are filled without holes.  Each image is
then shrunk to the least area its tiles still fit: a power-of-two width, and
the height its shelves reach (a few small objects get a small image, not a
whole ``atlas_size``).

``padded(tile, gutter)`` is a tile with its border texels repeated ``gutter``
times outwards (what an Image Texture's EXTEND reads past a lone image's edge),
so bilinear filtering of UVs in 0..1 reads only its own tile.  Pure numpy.
"""
from typing import NamedTuple

import numpy as np


class AtlasError(ValueError):
    """A tile that cannot fit an atlas image (the message says which)."""


class Packing(NamedTuple):
    """``image`` (N,) the atlas image of each tile, ``x``, ``y`` (N,) the texel of the
    tile's lower-left corner in it (columns from the left, rows from v = 0),
    ``widths``, ``heights`` (K,) each image's size."""
    image: np.ndarray
    x: np.ndarray
    y: np.ndarray
    widths: np.ndarray
    heights: np.ndarray


def _shelves(sizes, order, width, height, margin):
    """Shelf-pack tiles ``order`` of ``sizes`` into ``width`` x ``height`` images: (image, x, y)."""
    n = len(sizes)
    image, x, y = (np.zeros(n, dtype=np.int64) for _ in range(3))
    half = margin // 2
    k, cx, cy, shelf = 0, 0, 0, 0       # image, cursor, shelf bottom, shelf height
    for i in order:
        cell = int(sizes[i]) + margin
        if cx + cell > width:           # the shelf is full: the next one above
            cx, cy, shelf = 0, cy + shelf, 0
        if cy + cell > height:          # the image is full: a new one
            k, cx, cy, shelf = k + 1, 0, 0, 0
        image[i], x[i], y[i] = k, cx + half, cy + half
        cx += cell
        shelf = max(shelf, cell)
    return image, x, y


def pack(sizes, atlas_size, margin, min_side=16):
    """Pack square tiles of ``sizes`` (N,) texels a side into atlas images of at
    most ``atlas_size`` a side (Packing); ``margin`` (even) texels between tiles.
    Raises AtlasError when a tile with its margin is larger than ``atlas_size``.

    Each image is then made as small as its tiles allow: the power-of-two width
    (at least ``min_side``) whose shelves give the least area (ties: the
    squarer), and the height its shelves reach (a multiple of 4)."""
    sizes = np.asarray(sizes, dtype=np.int64).reshape(-1)
    atlas_size, margin = int(atlas_size), int(margin)
    if margin < 0 or margin % 2:
        raise AtlasError(f"The margin between atlas tiles must be even and not negative, got {margin}")
    if len(sizes) and sizes.min() < 1:
        raise AtlasError(f"Atlas tiles must be at least 1 texel a side, got {int(sizes.min())}")
    big = np.flatnonzero(sizes + margin > atlas_size)
    if len(big):
        raise AtlasError(f"A {int(sizes[big[0]])} px lightmap with its {margin} px margin does not "
                         f"fit a {atlas_size} px atlas image")
    order = sorted(range(len(sizes)), key=lambda i: (-int(sizes[i]), i))
    image, x, y = _shelves(sizes, order, atlas_size, atlas_size, margin)
    count = int(image.max()) + 1 if len(sizes) else 0
    widths = np.full(count, atlas_size, dtype=np.int64)
    heights = np.full(count, atlas_size, dtype=np.int64)
    half = margin // 2
    for k in range(count):          # each image as small as its tiles allow
        members = [i for i in order if image[i] == k]
        best = None
        width = max(int(min_side), 1)
        while True:
            width = min(width, atlas_size)
            if int(sizes[members].max()) + margin <= width:
                sub_image, sub_x, sub_y = _shelves(sizes, members, width, atlas_size, margin)
                if not sub_image[members].any():
                    top = int((sub_y[members] + sizes[members]).max()) + half
                    height = min(max(-(-top // 4) * 4, int(min_side)), atlas_size)
                    key = (width * height, max(width, height))      # ties: the squarer
                    if best is None or key < best[0]:
                        best = (key, width, height, sub_x[members], sub_y[members])
            if width >= atlas_size:
                break
            width *= 2
        _, widths[k], heights[k], x[members], y[members] = best
    return Packing(image, x, y, widths, heights)


def padded(tile, gutter):
    """(s + 2g, s + 2g, C): ``tile`` (s, s, C) with its border texels repeated
    ``gutter`` times outwards."""
    g = int(gutter)
    return np.pad(np.asarray(tile), ((g, g), (g, g), (0, 0)), mode="edge")


def paste(atlas, tile, x, y, gutter):
    """Write ``tile`` (s, s, C) with its gutter (``padded``) into ``atlas`` (H, W, C)
    with its lower-left texel at (x, y); in place."""
    g = int(gutter)
    s = tile.shape[0]
    atlas[y - g:y + s + g, x - g:x + s + g] = padded(tile, g)


def blank(atlas, size, x, y, gutter, value=0.0):
    """Set a tile's texels and its gutter in ``atlas`` to ``value``; in place."""
    g = int(gutter)
    atlas[y - g:y + size + g, x - g:x + size + g] = value


def transform(size, x, y, width, height):
    """((scale u, scale v), (offset u, offset v)): a UV in 0..1 of a ``size`` tile at
    (x, y) in a ``width`` x ``height`` image is ``uv * scale + offset`` there."""
    w, h = float(width), float(height)
    return (size / w, size / h), (x / w, y / h)
