"""An object's size without its stray vertices: the diagonal of its body's box.

A stray vertex (a sliver face reaching to x = 1e7 from a broken import or a
slip of the mouse) makes an object's box as large as the stray's reach; the ray
lift, which is capped by the object's own size (blender/geometry.py,
``LOCAL_REACH``), would follow it, and every origin of the object would rise
by metres.  ``body_diagonal`` leaves such vertices out by a gap in distance:

* the distances r of the vertices from their per-axis median, sorted;
* the body ends before the first vertex, past the nearer half, whose distance
  is more than ``gap`` times the one before (a jump that no surface spread over
  the object makes);
* the diagonal of the box of the vertices kept.

Where no such gap exists (every ordinary mesh: the farthest vertex is within
``gap`` times the median distance, found in linear time) the answer is the
plain box's diagonal, bit for bit.
"""
import numpy as np


def body_diagonal(points, gap):
    """The diagonal (float) of the box of ``points`` (N, 3) without the vertices
    beyond a ``gap``-fold jump in distance from their median (the module doc)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(p):
        return 0.0
    full = float(np.sqrt(((p.max(axis=0) - p.min(axis=0)) ** 2).sum()))
    if len(p) < 4:
        return full
    r = np.sqrt(((p - np.median(p, axis=0)) ** 2).sum(axis=1))
    half = len(r) // 2
    r_half = float(np.partition(r, half)[half])
    if r_half <= 0.0 or float(r.max()) <= gap * r_half:
        return full                               # no jump can lie past the nearer half
    order = np.argsort(r, kind="stable")
    s = r[order]
    jumps = np.flatnonzero(s[half + 1:] > gap * s[half:-1])
    if not jumps.size:
        return full
    kept = p[order[:half + 1 + int(jumps[0])]]
    return float(np.sqrt(((kept.max(axis=0) - kept.min(axis=0)) ** 2).sum()))
