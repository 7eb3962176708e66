"""Leave out what a scene does not need: open hemispheres, adaptive rays, Auto order.

Three rules decide how much work a vertex gets.  All three are per vertex (or per
object) and depend on nothing else in its chunk, so a bake split into any chunks,
in one process or many, gives bit-identical results under a fixed seed.

1. Open hemispheres: an exact bound test, no rays (``OccluderCells``)
    A ray leaves its vertex p from the origin o = p + lift * n (the geometry
    adapter's ray offset) in a direction w with w.n > 0, so every point of it
    lies strictly above the plane {x : n.(x - p) = lift}.  A triangle all of
    whose corners lie at height ``n.(q - p) <= lift / 2`` can therefore not be
    hit, and if that holds for every corner in the scene, nothing can occlude
    the vertex's upper hemisphere: its transfer is exactly the analytic
    unshadowed one, which is also exactly what any number of rays would give
    (core.transfer's estimator returns Tu bit for bit when no ray is blocked).
    The margin lift / 2 covers the float32 storage of the BVH (the adapter's
    lift is at least twice the float32 rounding along the normal), and a
    further ``sqrt(3) ulp32(max |coordinate|)`` is taken off for points far
    from the vertex.  The test is conservative, never wrong: a vertex it calls
    open is open.  (Hits on the vertex's own triangles are skipped by the ray
    caster anyway, and the vertex's neighbours lie at or below its tangent
    plane on any convex patch.)  A lone convex mesh (every vertex normal
    inside the normal cone of its faces, as Blender's averaged normals are)
    has every vertex open, so it casts no rays at all.
    Cost: the scene's corner points are sorted into at most ``max_cells``
    boxes; a box wholly below the plane clears its points at once, a box
    wholly above blocks the vertex at once, and only boxes the plane cuts are
    tested point by point.

    Probe rays would be the other way to find open vertices, and they are not
    exact: k probe rays that all escape miss any occluder smaller than about
    1/k of the cosine lobe.  That rule is used below, and said so, only as
    the stopping rule of rule 2, never to declare a hemisphere open.

2. Adaptive rays per vertex (``adaptive_transfer``)
    Rays come in rounds.  Round j casts an independent, freshly randomised
    low-discrepancy set (core.sampling, seeds ``round_seeds(seed, j, ids)``;
    round 0 uses the bake's own ``vertex_seeds(seed, ids)``, so a bake without
    a target is exactly the plain fixed-ray bake) of R_j rays; the cumulative
    counts are ``first`` and then ``rays / growth**k`` up to the per-vertex
    budget ``rays`` (``ray_rounds``: 32, 256 for a budget of 256; 32, 256, 1024
    for 1024).  After each round a vertex
    stops when its estimated relit error (the standard error of
    ``(T . L) / pi`` under the bake's lighting, pooled over its rounds,
    ``calibrated_std``) is at most the target ``tol``.  Where all of a
    vertex's rays agree (all escape or all are blocked) the estimate is 0, so
    it stops after the first round: open vertices get few rays, vertices
    across shadow edges get the full budget.  This is the non-exact part: an
    occluder (or a gap) smaller than about 1/first of the cosine lobe can be
    missed by a first round that all agrees, which biases that vertex by that
    fraction; the benchmark measures the resulting error against a dense
    reference (benchmarks/bench_bake.py).
    Rounds are pooled with the fixed weights ``R_j ** 1.5`` (inverse-variance
    weights for an error falling like R^-0.75, as low-discrepancy sets do
    across shadow edges); fixed weights keep the pooled estimate unbiased.

3. Auto order (``choose_order``)
    The smallest order whose estimated error, hypot(truncation, noise
    target), meets a tolerance.  Truncation is estimated as in the bake's
    report (core.error.estimate): the unshadowed relit colours under the
    lighting cut at order L against those at the reference order, relative to
    the RMS relit level.  A constant world has no energy beyond band 0, so
    its truncation is 0 at order 1 and Auto bakes band 0 only.

Pure numpy: never imports bpy or mathutils.
"""
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from . import transfer as _transfer
from .node_slabs import node_slabs
from .relight import relight
from .sampling import normalize_normals, vertex_seeds
from .support_points import certainly_above, support_points
from .transfer import LD_STD_CALIBRATION, unshadowed_transfer

__all__ = [
    "OccluderCells",
    "ray_rounds",
    "round_seeds",
    "calibrated_std",
    "adaptive_transfer",
    "AdaptiveResult",
    "relit_level",
    "choose_order",
]

_GOLDEN = 0x9E3779B97F4A7C15
_MASK64 = (1 << 64) - 1


# --- 1. the exact open-hemisphere test --------------------------------------------

class OccluderCells:
    """The scene's occluder points in a tree of boxes, for ``open_hemisphere``.

    points: (P, 3) world positions of every corner of every triangle that can
    occlude (more points only make the test more conservative).  The points are
    sorted along a Morton (Z-order) curve and cut into leaves of ``leaf``
    consecutive points; a complete binary tree of boxes sits over the leaves
    (each box is the exact box of its points), built with a few numpy
    reductions, no Python loop over nodes.
    """

    def __init__(self, points, leaf=16):
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        self.count = len(pts)
        self.leaf = int(leaf)
        self.levels = []           # (lo, hi) per level, root first
        self.slabs = []            # core.node_slabs, per level
        if not self.count:
            self.points = pts
            self.margin = 0.0
            return
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        q = ((pts - lo) / np.where(hi > lo, hi - lo, 1.0) * 1023.0).astype(np.uint64)
        codes = _morton(q)
        order = np.argsort(codes, kind="stable")
        pts = pts[order]
        # Where a point falls on the curve (``_near_leaves``).
        self._codes, self._lo, self._span = codes[order], lo, np.where(hi > lo, hi - lo, 1.0)
        nleaf = -(-self.count // self.leaf)
        depth = max(0, int(np.ceil(np.log2(nleaf)))) if nleaf > 1 else 0
        total_leaves = 1 << depth
        pad = total_leaves * self.leaf - self.count
        if pad:                     # repeat the last point: a duplicate changes no answer
            pts = np.concatenate([pts, np.repeat(pts[-1:], pad, axis=0)])
        self.points = pts
        self.support = support_points(pts[:self.count])
        grid = pts.reshape(total_leaves, self.leaf, 3)
        los, his = [grid.min(axis=1)], [grid.max(axis=1)]
        while len(los[-1]) > 1:
            a, b = los[-1], his[-1]
            los.append(np.minimum(a[0::2], a[1::2]))
            his.append(np.maximum(b[0::2], b[1::2]))
        for a, b in zip(reversed(los), reversed(his)):
            self.levels.append((0.5 * (a + b), 0.5 * (b - a)))
        # float32 rounding of any stored corner, along any unit normal.
        big = float(np.abs(pts).max())
        self.margin = float(np.sqrt(3.0) * np.spacing(np.float32(big)))
        # The nodes' slabs (core.node_slabs) leave out of the walk nodes the plane
        # only cuts by their box; the slack is above the rounding of either bound
        # and of the points' products, so the answers are the boxes' alone.
        self.slabs = node_slabs(pts, self.levels, self.leaf)
        self._slack = 64.0 * np.finfo(np.float64).eps * np.sqrt(3.0) * big

    @property
    def cells(self):
        return len(self.levels[-1][0]) if self.levels else 0

    def open_hemisphere(self, positions, normals, lift, block=512):
        """(K,) bool: True where no occluder point lies above the vertex's ray plane.

        positions, normals: (K, 3) world vertex positions and normals (need not be
        unit; zero or non-finite normals give False); lift: (K,) ray-origin offset
        along the normal (the rays start at p + lift n).
        """
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        unit, valid = normalize_normals(normals)
        k = len(p)
        if not self.count:
            return valid.copy()
        thr = 0.5 * np.broadcast_to(np.asarray(lift, dtype=np.float64), (k,)) - self.margin
        open_ = valid & (thr > 0)
        idx = np.flatnonzero(open_)
        base = np.einsum("ij,ij->i", unit[idx], p[idx]) + thr[idx]      # each row's ray plane
        # A support point above the plane settles it at once (the walk would find
        # it, or another); only the rest walk the tree.
        above = certainly_above(self.support, unit[idx], base)
        open_[idx[above]] = False
        idx, base = idx[~above], base[~above]
        for b0 in range(0, len(idx), block):
            sel = idx[b0:b0 + block]
            open_[sel] = ~self._blocked(unit[sel], base[b0:b0 + block], p[sel])
        return open_

    def _near_leaves(self, p, width=1):
        """(K, 2 width + 1) leaf indices around each point's place on the Morton curve."""
        q = np.clip(np.nan_to_num((p - self._lo) / self._span * 1023.0), 0.0, 1023.0).astype(np.uint64)
        leaf = np.searchsorted(self._codes, _morton(q)) // self.leaf
        return np.clip(leaf[:, None] + np.arange(-width, width + 1), 0, len(self.points) // self.leaf - 1)

    def _blocked(self, n, base, p=None):
        """Whether some point q has n.q > base, per row, by walking the tree.

        With the rows' positions ``p``, the leaves next to each on the curve are
        tested first, by the very test the walk ends with: most blocked vertices
        are blocked by points near them (on the scan of benchmarks/bench_vs_cycles
        87%), and a point above the plane blocks whichever way it is found, so
        the answer is the walk's (5x faster there)."""
        m = len(n)
        blocked = np.zeros(m, dtype=bool)
        if p is not None and m:
            near = self._near_leaves(p)
            rows = np.repeat(np.arange(m), near.shape[1])
            pts = self.points.reshape(-1, self.leaf, 3)[near.ravel()]
            h = np.einsum("rlj,rj->rl", pts, n[rows]).max(axis=1)
            blocked = (h > base[rows]).reshape(m, -1).any(axis=1)
        v = np.flatnonzero(~blocked)
        node = np.zeros(len(v), dtype=np.int64)
        absn = np.abs(n)
        for depth, (center, half) in enumerate(self.levels):
            if not len(v):
                return blocked
            nv = n[v]
            mid = np.einsum("ij,ij->i", nv, center[node])
            reach = np.einsum("ij,ij->i", absn[v], half[node])
            b = base[v]
            whole = (mid - reach) > b          # the box is wholly above: blocked
            if whole.any():
                blocked[v[whole]] = True
            keep = ((mid + reach) > b) & ~blocked[v]
            if self.slabs[depth] is not None and keep.any():      # the box's cut, by the slab
                k = np.flatnonzero(keep)
                keep[k] = self.slabs[depth].upper(nv[k], mid[k], node[k], self._slack) > b[k]
            v, node = v[keep], node[keep]
            if depth + 1 < len(self.levels):
                v = np.repeat(v, 2)
                node = np.repeat(2 * node, 2) + np.tile(np.array([0, 1]), len(node))
        if len(v):                              # leaves the plane cuts: their points
            step = max(1, 4_000_000 // (self.leaf * 3))
            for s in range(0, len(v), step):
                vv, nn = v[s:s + step], node[s:s + step]
                pts = self.points.reshape(-1, self.leaf, 3)[nn]          # (r, leaf, 3)
                h = np.einsum("rlj,rj->rl", pts, n[vv]).max(axis=1)
                hit = h > base[vv]
                if hit.any():
                    blocked[vv[hit]] = True
        return blocked


    def occluded_fraction_bound(self, positions, normals, lift, cap=0.25, block=256):
        """(K,) float: an upper bound on the cosine-weighted fraction of each vertex's
        hemisphere that the occluders can cover (0 where the hemisphere is open).

        Walks the same tree: a box wholly below the ray plane adds nothing; a box
        wholly above, or a leaf with a point above, adds the cosine-weighted
        fraction of the cone its bounding sphere subtends,
        ``2 (1 - cos a) max(0, cos(max(t - a, 0)))`` (a the sphere's half-angle,
        t its angle from the normal; the cap's solid angle times the largest
        cosine on it, over pi), and 1 when the vertex is inside the sphere.  The
        sum is a union bound; vertices reaching ``cap`` stop early and get 1.
        """
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        unit, valid = normalize_normals(normals)
        k = len(p)
        out = np.ones(k)
        if not self.count:
            out[valid] = 0.0
            return out
        thr = 0.5 * np.broadcast_to(np.asarray(lift, dtype=np.float64), (k,)) - self.margin
        idx = np.flatnonzero(valid & (thr > 0))
        for b0 in range(0, len(idx), block):
            sel = idx[b0:b0 + block]
            out[sel] = self._fraction(unit[sel], p[sel], thr[sel], cap)
        return out

    def _fraction(self, n, p, thr, cap):
        m = len(n)
        base = np.einsum("ij,ij->i", n, p) + thr
        total = np.zeros(m)
        v = np.arange(m)
        node = np.zeros(m, dtype=np.int64)
        absn = np.abs(n)
        last = len(self.levels) - 1

        def add(vv, center, radius):
            d_vec = center - p[vv]
            d = np.sqrt(np.einsum("ij,ij->i", d_vec, d_vec))
            inside = d <= radius
            sin_a = np.where(inside, 1.0, radius / np.where(inside, 1.0, d))
            cos_a = np.sqrt(np.maximum(0.0, 1.0 - sin_a * sin_a))
            cos_t = np.einsum("ij,ij->i", d_vec, n[vv]) / np.where(d > 0, d, 1.0)
            t = np.arccos(np.clip(cos_t, -1.0, 1.0))
            a = np.arcsin(np.clip(sin_a, 0.0, 1.0))
            f = 2.0 * (1.0 - cos_a) * np.maximum(0.0, np.cos(np.maximum(t - a, 0.0)))
            f = np.where(inside, 1.0, np.minimum(f, 1.0))
            np.add.at(total, vv, f)

        for depth, (center, half) in enumerate(self.levels):
            if not len(v):
                break
            c = center[node]
            mid = np.einsum("ij,ij->i", n[v], c)
            reach = np.einsum("ij,ij->i", absn[v], half[node])
            b = base[v]
            above = (mid + reach) > b
            whole = (mid - reach) > b
            radius = np.sqrt(np.einsum("ij,ij->i", half[node], half[node]))
            # A box wholly above counts as its bounding sphere once that sphere is
            # small as seen from the vertex (half-angle below ~17 degrees);
            # nearer, its children give a tighter bound.
            dist = np.sqrt(np.einsum("ij,ij->i", c - p[v], c - p[v]))
            small = whole & (radius < 0.3 * dist)
            if small.any():
                add(v[small], c[small], radius[small])
            cut = above & ~small
            if depth == last:
                if cut.any():
                    vv, nn = v[cut], node[cut]
                    pts = self.points.reshape(-1, self.leaf, 3)[nn]
                    up = np.einsum("rlj,rj->rl", pts, n[vv]) > base[vv, None]
                    hit = up.any(axis=1)
                    if hit.any():      # the sphere of the points above the plane only
                        pts, up = pts[hit], up[hit, :, None]
                        lo = np.where(up, pts, np.inf).min(axis=1)
                        hi = np.where(up, pts, -np.inf).max(axis=1)
                        add(vv[hit], 0.5 * (lo + hi), 0.5 * np.sqrt(((hi - lo) ** 2).sum(axis=1)))
                break
            keep = cut & (total[v] < cap)
            v, node = v[keep], node[keep]
            v = np.repeat(v, 2)
            node = np.repeat(2 * node, 2) + np.tile(np.array([0, 1]), len(node))
        total = np.where(total >= cap, 1.0, total)
        return np.minimum(total, 1.0)


def _morton(q):
    """30-bit Morton codes of (P, 3) uint64 grid coordinates below 1024."""
    def spread(x):
        x = x & np.uint64(0x3FF)
        x = (x | (x << np.uint64(16))) & np.uint64(0x030000FF)
        x = (x | (x << np.uint64(8))) & np.uint64(0x0300F00F)
        x = (x | (x << np.uint64(4))) & np.uint64(0x030C30C3)
        x = (x | (x << np.uint64(2))) & np.uint64(0x09249249)
        return x
    return (spread(q[:, 0]) << np.uint64(2)) | (spread(q[:, 1]) << np.uint64(1)) | spread(q[:, 2])


# --- 2. adaptive rays ---------------------------------------------------------------

def ray_rounds(rays, first=32, growth=4, adaptive=True):
    """Ray counts of the rounds, as differences of the cumulative counts
    ``first, rays / growth**k, ..., rays / growth, rays`` (only those above
    ``2 * first``): the last round is the largest, so a vertex that needs the
    whole budget loses little to pooling (measured: with cumulative counts growing
    from the bottom, 32, 128, 512, ..., the pooled estimate at the budget was
    10-25% less efficient than one set of the same size).

    Without ``adaptive`` (or when rays < 2 * first) there is one round of ``rays``.
    """
    rays = int(rays)
    first = int(first)
    if not adaptive or 2 * first > rays:
        return [rays]
    growth = max(int(growth), 2)
    marks = [rays]
    total = rays // growth
    while total > 2 * first:
        marks.append(total)
        total //= growth
    cumulative = [first] + sorted(marks)
    return [b - a for a, b in zip([0] + cumulative[:-1], cumulative)]


def round_seeds(seed, round_index, vertex_ids):
    """Per-vertex seeds of round j: the bake's own seeds for j = 0, independent
    streams (a splitmix64 step of the base seed per round) after that."""
    if round_index == 0:
        return vertex_seeds(seed, vertex_ids)
    base = (int(seed) + (int(round_index) * _GOLDEN)) & _MASK64
    base ^= 0xD1B54A32D192ED03
    return vertex_seeds(base, vertex_ids)


def calibrated_std(relit_std, rays, sampler="low_discrepancy"):
    """The estimated standard error of a relit value from ``relit_std``.

    ``relit_std`` is the iid standard error (core.transfer); iid rays
    (sampler="random") need nothing more.  Low-discrepancy rays converge faster
    and are scaled by ``LD_STD_CALIBRATION`` interpolated in log R (power law
    0.85 R^-0.25 outside the table, capped at 1).
    """
    s = np.asarray(relit_std, dtype=np.float64)
    if sampler == "random":
        return s.copy()
    return s * _ld_factor(rays)


def _ld_factor(rays):
    r = float(rays)
    keys = np.array(sorted(LD_STD_CALIBRATION), dtype=np.float64)
    vals = np.array([LD_STD_CALIBRATION[int(k)] for k in keys])
    if r <= keys[0]:
        f = vals[0] * (r / keys[0]) ** -0.25
    elif r >= keys[-1]:
        f = vals[-1] * (r / keys[-1]) ** -0.25
    else:
        f = float(np.exp(np.interp(np.log(r), np.log(keys), np.log(vals))))
    return min(1.0, float(f))


@dataclass
class AdaptiveResult:
    """One chunk of K vertices.

    transfer     (K, n) float64, the pooled shadowed transfer (analytic where open).
    noise        (K, 3) float64, estimated standard error of the white relit value
                 (T . L) / pi under the bake's lighting (``calibrated_std``, pooled).
    rays         (K,) int64, rays cast per vertex (0 where open or invalid).
    open         (K,) bool, exact open hemisphere (bound test): analytic, no rays.
    valid        (K,) bool, the normal is usable (else transfer 0, no rays).
    rays_cast    int, sum of ``rays``.
    miss         (K, 3) float64, estimated error of vertices whose rays all agreed
                 (what they may have missed, see ``adaptive_transfer``); 0 elsewhere.
    """
    transfer: np.ndarray
    noise: np.ndarray
    rays: np.ndarray
    open: np.ndarray
    valid: np.ndarray
    rays_cast: int
    miss: Optional[np.ndarray] = None


def adaptive_transfer(normals, order, rays, occluded_for: Callable, vertex_ids, seed, lighting,
                      tol=0.0, *, first=32, growth=4, open_mask=None, occluded_bound=None,
                      sampler="low_discrepancy", ray_batch=256):
    """Shadowed transfer of K vertices with the adaptive schedule (module docstring).

    normals (K, 3); order; rays: per-vertex budget; occluded_for(rows) -> the
    occlusion callback (core.transfer's contract) for the chunk rows ``rows``
    (an int array into 0..K-1); vertex_ids (K,) global vertex indices (seeds);
    seed: the bake's seed; lighting (m, 3) for the error estimate; tol: stop a
    vertex once its estimated relit standard error (each channel) is at most
    tol (absolute, in relit units); tol <= 0 casts the full budget in one round.
    open_mask (K,) bool: vertices known open (analytic, no rays).
    occluded_bound (K,) float: an upper bound on the cosine-weighted fraction of
    the hemisphere the occluders can cover (``OccluderCells.occluded_fraction_bound``);
    it sharpens the estimate of what agreeing rays may have missed.

    What agreeing rays may have missed: N stratified rays that all escape (or all
    are blocked) can miss an occluder (or a gap) of up to about 1/N of the cosine
    lobe, and an occluder no larger than ``occluded_bound``.  Such a vertex carries
    the estimate ``mu * min(1/N, bound)`` (``miss``; mu its unshadowed white relit
    value, per channel; for all-blocked vertices the bound is 1/N), and it takes
    part in the stopping rule like the noise, so a first round that agrees is not
    enough where something large enough might hide between the rays.
    """
    unit, valid = normalize_normals(normals)
    k = len(unit)
    ids = np.asarray(vertex_ids, dtype=np.int64)
    n = int(order) ** 2
    # Exactly what core.transfer gives a vertex none of whose rays is blocked.
    unshadowed = unshadowed_transfer(np.asarray(normals, dtype=np.float64), order)
    transfer = unshadowed.copy()
    noise = np.zeros((k, 3))
    miss = np.zeros((k, 3))
    per_vertex = np.zeros(k, dtype=np.int64)
    open_ = np.zeros(k, dtype=bool) if open_mask is None else np.asarray(open_mask, dtype=bool) & valid
    active = np.flatnonzero(valid & ~open_)
    adaptive = tol is not None and tol > 0 and lighting is not None
    schedule = ray_rounds(rays, first, growth, adaptive)
    if active.size:
        nrm = np.asarray(normals, dtype=np.float64)
        acc_t = np.zeros((active.size, n))
        acc_w = np.zeros(active.size)
        acc_v = np.zeros((active.size, 3))
        n_occ = np.zeros(active.size, dtype=np.int64)
        if lighting is not None:
            lk = np.zeros((n, 3))
            lig = np.asarray(lighting, dtype=np.float64)
            lk[:min(n, len(lig))] = lig[:min(n, len(lig))]
            mu = np.abs(transfer[active] @ lk) / np.pi
        else:
            mu = np.zeros((active.size, 3))
        bound = (np.ones(active.size) if occluded_bound is None
                 else np.asarray(occluded_bound, dtype=np.float64)[active])
        live = np.arange(active.size)          # positions in `active` still casting
        for j, rj in enumerate(schedule):
            rows = active[live]
            res = _transfer.shadowed_transfer(nrm[rows], order, rj, occluded_for(rows),
                                    round_seeds(seed, j, ids[rows]), lighting,
                                    sampler=sampler, ray_batch=ray_batch)
            std = (np.zeros((len(rows), 3)) if res.relit_std is None
                   else calibrated_std(res.relit_std, rj, sampler))
            per_vertex[rows] += rj
            if j == 0:
                # One round only: its own estimate, bit for bit (no pooling arithmetic).
                transfer[rows] = res.transfer
                noise[rows] = std
            w = float(rj) ** 1.5
            acc_t[live] += w * res.transfer
            acc_w[live] += w
            acc_v[live] += (w * w) * (std * std)
            n_occ[live] += np.rint(res.occluded_fraction * rj).astype(np.int64)
            if j > 0:
                transfer[rows] = acc_t[live] / acc_w[live, None]
                noise[rows] = np.sqrt(acc_v[live]) / acc_w[live, None]
            # What agreeing rays may have missed (see the docstring).
            cast = per_vertex[rows]
            clear = n_occ[live] == 0
            agree = clear | (n_occ[live] == cast)
            frac = np.where(clear, np.minimum(1.0 / cast, bound[live]), 1.0 / cast)
            miss[rows] = np.where(agree[:, None], mu[live] * frac[:, None], 0.0)
            if j + 1 == len(schedule):
                break
            est = np.maximum(noise[rows], miss[rows]).max(axis=1)
            live = live[~(est <= tol)]
            if not live.size:
                break
        # Rays that all agree give Tu or 0 in every round: keep them exact, whatever
        # the pooling arithmetic would round them to.
        clear = active[n_occ == 0]
        transfer[clear] = unshadowed[clear]
        transfer[active[n_occ == per_vertex[active]]] = 0.0
    return AdaptiveResult(transfer=transfer, noise=noise, rays=per_vertex, open=open_,
                          valid=valid, rays_cast=int(per_vertex.sum()), miss=miss)


def relit_level(normals, order, lighting):
    """RMS of the white unshadowed relit values (all vertices, all channels): the
    level that relative targets and tolerances refer to."""
    unit, valid = normalize_normals(normals)
    if not valid.any():
        return 0.0
    rel = relight(unshadowed_transfer(unit[valid], order), lighting).astype(np.float64)
    return float(np.sqrt(np.mean(rel * rel)))


# --- 3. Auto order ------------------------------------------------------------------

def _subsample(count, limit):
    if count <= limit:
        return np.arange(count)
    return np.unique(np.linspace(0, count - 1, limit).round().astype(np.int64))


def choose_order(normals, lighting_for: Callable, tolerance, noise=0.0, albedo=1.0,
                 reference: Optional[Callable] = None, orders=range(1, 17), sample=4096):
    """The smallest order whose estimated error meets ``tolerance``.

    normals (V, 3); lighting_for(L) -> (L^2, 3) lighting at order L (deringed
    as the bake would); noise: the noise part expected at any order (the
    adaptive target); albedo: scalar, (3,) or (V, 3); reference(L): the order
    the truncation of L is measured against (default max(2L, L + 4)).
    Returns (order, {"tolerance", "noise", "candidates": [{"order",
    "truncation", "total"}], "reason"}).  Candidates are tried in increasing
    order and the search stops at the first that meets the tolerance; when
    none does, the one with the smallest estimate is chosen and the reason
    says so.
    """
    reference = reference or (lambda L: max(2 * L, L + 4))
    unit, valid = normalize_normals(normals)
    pick = _subsample(len(unit), sample)
    pick = pick[valid[pick]]
    alb = np.asarray(albedo, dtype=np.float64)
    if alb.ndim == 2:
        alb = alb[pick]
    nrm = unit[pick]
    noise = float(noise or 0.0)
    rows, best = [], None
    cache = {}

    def relit_at(L):
        if L not in cache:
            cache[L] = relight(unshadowed_transfer(nrm, L), lighting_for(L), alb).astype(np.float64)
        return cache[L]

    for L in orders:
        if not len(nrm):
            trunc = 0.0
        else:
            cut = relit_at(L)
            full = relit_at(int(reference(L)))
            level = np.sqrt(np.mean(cut * cut))
            trunc = float(np.sqrt(np.mean((full - cut) ** 2)) / level) if level > 0 else 0.0
        total = float(np.hypot(trunc, noise))
        rows.append({"order": int(L), "truncation": trunc, "total": total})
        if best is None or total < best["total"] - 1e-15:
            best = rows[-1]
        if total <= tolerance:
            reason = (f"order {L} is the smallest whose estimated error {total:.2%} "
                      f"(truncation {trunc:.2%}, noise target {noise:.2%}) meets the tolerance "
                      f"{tolerance:.2%}")
            if trunc == 0.0 and L == 1:
                reason += "; the lighting has no energy beyond band 0 (a constant world)"
            return int(L), {"tolerance": float(tolerance), "noise": noise, "candidates": rows,
                            "reason": reason}
    reason = (f"no order up to {rows[-1]['order']} meets the tolerance {tolerance:.2%}; "
              f"order {best['order']} has the smallest estimated error ({best['total']:.2%})")
    if noise > tolerance:
        reason += f" (the noise target {noise:.2%} alone exceeds it)"
    return best["order"], {"tolerance": float(tolerance), "noise": noise, "candidates": rows,
                           "reason": reason}
