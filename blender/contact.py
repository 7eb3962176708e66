"""Where a bake element touches another surface (geometry.py's contact rules 3 to 5).

Three cases, both found with the scene's BVH (``find_nearest_range``) around the
element's point, among the triangles that are not around its own vertex:

* **Pressed** (rule 3): every one of the element's own faces, near its point,
  lies *on* a surface that faces it (normals at least 120 degrees apart): a
  face lying on another, like a cube's bottom on the ground, or the sole of a
  foot on a floor.  Every ray of it would start inside the contact, so none
  gets through: the element is blocked in every direction (zero transfer, no
  sun), as Cycles bakes it.
* **Behind** (rule 4): the element touches a surface it partly faces (the rim
  of a smooth-shaded box standing on the ground: its averaged normal points
  out and down), so lifting the ray origin along the normal would put it under
  that surface, where every upward ray hits the surface from below.  The origin
  is moved back in front of the surface, one offset above it: the rays that go
  under the surface are blocked by it, the others leave.  A point already
  behind the surface (a chin dipping through the ground) is left alone: it
  sees what is behind, as it does in Cycles.
* **Edge-on** (rule 5): the element's point lies on a surface it does not face
  (normals at right angles or facing the same way, but its lift leaves the origin
  less than ``ON_SURFACE`` offsets above that surface): the bottom row of a
  cube's side face whose vertices are its own (an applied Edge Split, or a mesh
  imported from OBJ, FBX or glTF) resting on the ground.  Its origin would lie
  on the ground, where every ray meets the ground at once (black, where Cycles,
  which starts the rays inside the face, gives about the light of the row
  above).  The origin is moved one offset in front of that surface, along its
  normal (in the element's own plane where they are at right angles).

Elements of the CORNER layout are all tested (self-contact too: two parts of one
mesh).  POINT elements (smooth meshes) are tested only where they lie inside
another object's box, so a smooth mesh that touches nothing bakes bit for bit as
before, and the test costs nothing there.
"""
import weakref

import numpy as np
from mathutils import Vector

from ..core.near_boxes import box_pairs, triangle_distance

#: A point within this many ray offsets of a surface lies on it.
ON_SURFACE = 0.25
#: Normals at least this opposed (cosine) press face to face.
FACE_TO_FACE = -0.5
#: How far around the element's point (in ray offsets) contact is looked for.
REACH = 2.0
#: Normals within this of right angles (cosine) meet edge-on (rule 5), not face to face.
EDGE_ON = 1e-6


def contact_state(target, scene, own_box):
    """(pressed (E,) bool, the facing triangle of each pressed element (E,) int64,
    origin shifts (E, 3) or None) of a BakeTarget."""
    count = target.vertex_count
    pressed = np.zeros(count, dtype=bool)
    facing_tri = np.zeros(count, dtype=np.int64)
    ids = _candidates(target, scene, own_box)
    if not ids.size:
        return pressed, facing_tri, None
    per_vertex = target.layout.per_vertex
    nudges = target.nudges
    points = target.positions[ids] + (nudges[ids] if nudges is not None else 0.0)
    near_rows = np.flatnonzero(_near_other(target, scene, ids, points))
    if not near_rows.size:          # nothing within reach: no rule applies, no query is needed
        target.count_rays(cast=len(ids))
        return pressed, facing_tri, None
    shifts = np.zeros((count, 3))
    vertex = target.layout.vertex
    start, stop = target.triangle_range
    around = vertex[target.own_triangles()]             # (T, 3) vertex ids of this object's triangles
    near = scene.bvh.find_nearest_range
    origins = target.ray_origins(ids, shifted=False)

    def facing(point, n, reach, i, below=-EDGE_ON):
        """Surfaces near ``point`` whose normal's cosine with n is below ``below``
        (default: those that face it): [(dot, location, normal, index)]."""
        out = []
        for loc, normal, idx, _ in near(point, reach):
            if start <= idx < stop and (per_vertex or (around[idx - start] == vertex[i]).any()):
                continue        # this object's own faces (POINT), or those at this vertex (CORNER)
            if idx == 0:        # geometry.SENTINEL
                continue
            d = normal.dot(n)
            if d < below:
                out.append((d, loc, normal, idx))
        return out

    for row in near_rows.tolist():
        i = int(ids[row])
        n = Vector(target.normals[i].tolist())
        off = float(target.offsets[i])
        p = points[row]
        around_p = facing(p.tolist(), n, REACH * off, i, below=ON_SURFACE)      # one query, rules 3-5
        found = [f for f in around_p if f[0] < -EDGE_ON]
        shift = _edge_on([f for f in around_p if (f[1] - Vector(p.tolist())).length <= ON_SURFACE * off],
                         origins[row], off)
        if shift is not None:
            shifts[i] = shift
        if not found:
            continue
        best = min(found, key=lambda f: f[0])
        if best[0] < FACE_TO_FACE and all(
                any(f[0] < FACE_TO_FACE for f in facing(q, n, ON_SURFACE * off, i))
                for q in _samples(target, i, off)):
            pressed[i] = True
            facing_tri[i] = best[3]
            continue
        # rule 4: the origin in front of the most opposed surface, one offset above it,
        # unless the point itself is behind it (geometry passing through a surface:
        # it sees what is behind, as in Cycles)
        n_s = np.array(best[2])
        loc = np.array(best[1])
        if float((np.asarray(p) - loc) @ n_s) < -ON_SURFACE * off:
            continue
        height = float((origins[row] + shifts[i] - loc) @ n_s)
        if height < off:
            shifts[i] += (off - height) * n_s
    target.count_rays(cast=len(ids))
    return pressed, facing_tri, (shifts if shifts.any() else None)


def _near_other(target, scene, ids, points):
    """(len(ids),) bool: whether a triangle that ``facing`` would not skip may lie
    within ``REACH`` offsets of each element's point (in float64, with a margin for
    the tree's float32: a superset of what the tree finds), found for all elements
    at once (core.near_boxes).  Elements without one have no surface in reach, so no rule
    applies to them; only the others need the tree's per-element queries."""
    radii = REACH * target.offsets[ids]
    coords = float(np.abs(points).max()) if len(points) else 0.0
    radii = radii * (1.0 + 1e-3) + 16.0 * float(np.spacing(np.float32(max(coords, 1.0))))
    lows, highs = scene.boxes()
    low, high = points.min(axis=0) - radii.max(), points.max(axis=0) + radii.max()
    near = np.zeros(len(ids), dtype=bool)
    kept = []
    for b in np.flatnonzero(((lows <= high) & (highs >= low)).all(axis=1)).tolist():
        b_low, b_high = _triangle_boxes(scene, b)
        inside = np.flatnonzero(((b_low <= high) & (b_high >= low)).all(axis=1))
        kept.append((inside + scene.surfaces[b].tri_start - 1, b_low[inside], b_high[inside]))
    if not kept:
        return near
    rows, tri_low, tri_high = (np.concatenate(x) for x in zip(*kept))
    element, k = box_pairs(points, radii, tri_low, tri_high)
    tri = rows[k] + 1                                       # the tree's index (0 is the sentinel)
    start, stop = target.triangle_range
    own = (tri >= start) & (tri < stop)
    if target.layout.per_vertex:
        skip = own
    else:
        vertex = target.layout.vertex
        around = vertex[target.own_triangles()]
        at = around[np.where(own, tri - start, 0)]
        skip = own & (at == vertex[ids[element]][:, None]).any(axis=1)
    element, k = element[~skip], k[~skip]
    skip = triangle_distance(points[element], scene.points[scene.triangles[rows[k]]]) > radii[element]
    near[element[~skip]] = True
    return near


def _triangle_boxes(scene, b):
    """(lows, highs) (T, 3) float32, rounded outwards, of the triangles of the
    scene's surface ``b``: found once per scene geometry and surface, in blocks
    (a 10M-triangle ground's corners would be 720 MB at once)."""
    held = _BOXES.setdefault(scene, {})
    if b not in held:
        surface = scene.surfaces[b]
        lo, hi = [], []
        for a in range(surface.tri_start - 1, surface.tri_stop - 1, 1 << 20):
            corners = scene.points[scene.triangles[a:min(a + (1 << 20), surface.tri_stop - 1)]]
            for out, value, way in ((lo, corners.min(axis=1), -np.inf), (hi, corners.max(axis=1), np.inf)):
                v32 = value.astype(np.float32)
                out.append(np.where((v32 > value) if way < 0 else (v32 < value), np.nextafter(v32, np.float32(way)),
                                    v32))
        held[b] = (np.concatenate(lo), np.concatenate(hi))
    return held[b]


#: scene geometry -> {surface index: its triangles' boxes}, while the geometry lives.
_BOXES = weakref.WeakKeyDictionary()


def _edge_on(surfaces, origin, off):
    """Rule 5: the shift (3,) that puts ``origin`` one offset ``off`` in front of
    every surface the element's point lies on edge-on (``surfaces``: those within
    ``ON_SURFACE`` offsets, from ``facing``), or None.  The origin must be less than
    ``ON_SURFACE`` offsets above such a surface and not behind it (a point passing
    through a surface is rule 4's, or sees what is behind)."""
    shift = np.zeros(3)
    for d, loc, normal, _ in surfaces:
        if d < -EDGE_ON:
            continue                        # faced: rules 3-4
        n_s = np.array(normal)
        height = float((origin + shift - np.array(loc)) @ n_s)
        if -ON_SURFACE * off <= height < ON_SURFACE * off:
            shift += (off - height) * n_s
    return shift if shift.any() else None


def _samples(target, i, off):
    """Points on the element's own faces near its point: towards each own
    triangle's centre, ``REACH`` offsets away (half the way, on small faces)."""
    tris = target.adjacent_triangles(i) - target.triangle_range[0]
    p = target.positions[i]
    centres = target.positions[target.own_triangles()[tris]].mean(axis=1)
    out = []
    for c in centres:
        d = c - p
        length = float(np.sqrt(d @ d))
        if length > 0:
            out.append((p + d * (min(REACH * off, 0.5 * length) / length)).tolist())
    return out or [p.tolist()]


def _candidates(target, scene, own_box):
    """The elements to test: every one with a normal in the CORNER layout; in the
    POINT layout those inside another object's box grown by the reach."""
    if not target.layout.per_vertex:
        return np.flatnonzero((target.normals * target.normals).sum(axis=1) > 0)
    return near_other_objects(target, scene, own_box)


def near_other_objects(target, scene, own_box):
    """The elements (with a normal) inside another object's box of ``scene``
    grown by (REACH + 1) ray offsets: the only ones a contact rule can touch."""
    has_normal = (target.normals * target.normals).sum(axis=1) > 0
    lows, highs = scene.boxes()
    if len(lows) <= 1:
        return np.zeros(0, dtype=np.int64)
    grow = (REACH + 1.0) * target.offsets[:, None]
    p = target.positions
    inside = np.zeros(len(p), dtype=bool)
    for b in range(len(lows)):
        if b != own_box:
            inside |= ((p >= lows[b] - grow) & (p <= highs[b] + grow)).all(axis=1)
    return np.flatnonzero(inside & has_normal)


class ContactElements:
    """What a bake target (bake_target.BakeTarget, texel_target.TexelTarget) says
    of its elements' contact, rules 3-5: found once, on first use, by the
    target's ``find_contact()`` -> (pressed, pressed triangles, shifts or None)."""

    _pressed = _pressed_tri = _shifts = None

    def _contact(self):
        if self._pressed is None:
            self._pressed, self._pressed_tri, self._shifts = self.find_contact()

    @property
    def pressed(self):
        """(E,) bool: the element lies on another surface facing it (rule 3)."""
        self._contact()
        return self._pressed

    @property
    def pressed_triangles(self):
        """(E,) int64: the triangle each pressed element lies on (0 elsewhere)."""
        self._contact()
        return self._pressed_tri

    @property
    def contact_count(self):
        """Elements found pressed against another surface so far: 0 until tested."""
        return 0 if self._pressed is None else int(self._pressed.sum())

    def pressed_rows(self, ids):
        """Which of these elements are pressed (rule 3), or None when none is."""
        rows = self.pressed[ids]
        return rows if rows.any() else None

    def shift_origins(self, origins, ids):
        """``origins`` of elements ``ids`` moved in front of the surface they sit on or under (rules 4, 5); in place."""
        self._contact()
        if self._shifts is not None:
            origins += self._shifts[ids]
        return origins
