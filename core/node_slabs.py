"""Slabs of the occluder cells' nodes: a tighter bound on how far a node's points
reach along a normal than the node's box gives, where the points lie on a surface.

A node's points are taken about its box centre c.  Each node gets an axis a (the
direction its points spread least along: the normal of a patch of surface), the
range [w_lo, w_hi] of a.(q - c) over its points and the largest distance of a
point from the line c + t a, r.  Then for any unit n, with s = n.a,

    n.q <= n.c + |n - s a| r + max(s w_lo, s w_hi)

for every point q of the node, whatever the axis; the axis only makes it tight.
A box bounds n.q by n.c + |n|.half, which for a small patch of a smooth surface
tilted against n is loose by about the patch's size; the slab is loose by the patch's
size times the angle between n and the patch.  On a smooth sphere, a vertex's
tangent plane therefore cuts boxes out to where the surface has fallen below it by a
box's size, and slabs only out to a few patch radii (the exact open-hemisphere test,
core.adaptive.OccluderCells, walks as many nodes as the plane cuts: a number that
grew with the mesh's density for boxes alone).

The bound is used only to leave nodes out of the walk, with a slack above the
rounding of computing it and of the walk's own point products, so the test's answer
is the same, bit for bit, with or without the slabs.

Pure numpy: never imports bpy or mathutils.
"""
import numpy as np

__all__ = ["NodeSlabs", "node_slabs"]

#: Slabs are made for the levels whose nodes hold at most this many points (above
#: them a node spans too much of a curved surface for its slab to be thin).
MAX_NODE_POINTS = 1024
#: Points per block when the slabs are made (bounds the temporaries).
_BLOCK = 1 << 18


class NodeSlabs:
    """The slabs of one level's nodes: ``table`` (N, 6) float64, per node its axis
    (3), w_lo, w_hi and r (one gather a walk step)."""

    def __init__(self, table):
        self.table = table

    def upper(self, n, height, node, slack):
        """(M,) upper bounds of n[i].q over the points q of node[i], given
        height[i] = n[i].c of the node's centre (the walk has it already)."""
        t = self.table[node]
        a = t[:, :3]
        s = np.einsum("ij,ij->i", n, a)
        perp = n - s[:, None] * a
        tilt = np.sqrt(np.einsum("ij,ij->i", perp, perp))
        along = np.maximum(s * t[:, 3], s * t[:, 4])
        return height + tilt * t[:, 5] + along + slack


def _axes(d):
    """The least-spread direction of each node's offsets d (N, m, 3): unit (N, 3)."""
    cov = np.einsum("nmi,nmj->nij", d, d)
    _, vec = np.linalg.eigh(cov)
    return vec[:, :, 0]


def node_slabs(points, levels, leaf):
    """The slabs of the tree's levels (core.adaptive.OccluderCells: ``points`` sorted
    and padded to a whole tree, ``levels`` (center, half) root first, ``leaf`` points a
    leaf): a list as long as ``levels``, None for the levels above MAX_NODE_POINTS."""
    out = [None] * len(levels)
    per = int(leaf)
    for li in range(len(levels) - 1, -1, -1):
        if per > MAX_NODE_POINTS:
            break
        center = levels[li][0]
        nodes = len(center)
        table = np.empty((nodes, 6))
        step = max(1, _BLOCK // per)
        for a in range(0, nodes, step):
            b = min(nodes, a + step)
            d = points[a * per:b * per].reshape(b - a, per, 3) - center[a:b, None]
            ax = _axes(d)
            w = np.einsum("nmj,nj->nm", d, ax)
            u = d - w[..., None] * ax[:, None]
            table[a:b, :3], table[a:b, 3], table[a:b, 4] = ax, w.min(axis=1), w.max(axis=1)
            table[a:b, 5] = np.sqrt(np.einsum("nmj,nmj->nm", u, u).max(axis=1))
        out[li] = NodeSlabs(table)
        per *= 2
    return out
