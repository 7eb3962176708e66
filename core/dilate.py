"""The island margin of a lightmap: texels around the baked ones take a baked
texel's value, as Cycles' bake margin (EXTEND) does, so bilinear filtering at an
island's edge never reads an unbaked texel.

``source_map(mask, margin)`` dilates the *index* of the texel each pixel copies,
once per bake, so every relight is one gather (``fill``).  Each ring of the
margin copies from an already-filled 4-neighbour first (left, right, below,
above), then from a diagonal one, so a pixel copies a nearest baked texel of
its own side of the seam.  Texels of another island are never overwritten: the
margin only grows into pixels no triangle touches.
"""
import numpy as np

#: Neighbour offsets (dj, di) in the order a pixel prefers them.
NEIGHBOURS = ((0, -1), (0, 1), (-1, 0), (1, 0), (-1, -1), (-1, 1), (1, -1), (1, 1))


def source_map(mask, margin):
    """(size, size) int64: the baked texel index (row-major pixel) each pixel takes
    its value from, -1 where none (farther than ``margin`` rings from any baked
    texel).  ``mask`` (size, size) bool: the baked texels."""
    mask = np.asarray(mask, dtype=bool)
    h, w = mask.shape
    src = np.where(mask, np.arange(h * w).reshape(h, w), -1)
    for _ in range(int(margin)):
        empty = src < 0
        if not empty.any():
            break
        new = src.copy()
        taken = ~empty
        for dj, di in NEIGHBOURS:
            # the neighbour at (j + dj, i + di) of every pixel, -1 off the image
            shifted = np.full_like(src, -1)
            ys = slice(max(dj, 0), h + min(dj, 0))
            yd = slice(max(-dj, 0), h + min(-dj, 0))
            xs = slice(max(di, 0), w + min(di, 0))
            xd = slice(max(-di, 0), w + min(-di, 0))
            shifted[yd, xd] = src[ys, xs]
            put = ~taken & (shifted >= 0)
            new[put] = shifted[put]
            taken |= put
        src = new
    return src


def fill(values, pixels, source, background=0.0):
    """An image (size, size, C) float32 from per-texel ``values`` (E, C) at
    ``pixels`` (E,): every pixel copies its ``source`` texel (source_map), the
    rest ``background``."""
    h, w = source.shape
    return gather(values, pixel_elements(pixels, source), background).reshape(h, w, -1)


def gather(values, element, background=0.0):
    """(P, C) float32: ``values[element]``, ``background`` where element < 0."""
    values = np.asarray(values, dtype=np.float32).reshape(len(values), -1)
    padded = np.empty((len(values) + 1, values.shape[1]), dtype=np.float32)
    padded[:-1] = values
    padded[-1] = background
    return padded.take(np.where(element >= 0, element, len(values)), axis=0)


def pixel_elements(pixels, source):
    """(P,) int64 the element each pixel of ``source`` (source_map) shows, -1 for none."""
    h, w = source.shape
    lookup = np.full(h * w, -1, dtype=np.int64)
    lookup[pixels] = np.arange(len(pixels))
    flat = source.ravel()
    return np.where(flat >= 0, lookup[np.maximum(flat, 0)], -1)
