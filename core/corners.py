"""Bake elements: one per distinct (vertex, corner normal) pair of a mesh.

A smooth mesh is baked per vertex (the POINT domain): every corner's normal is
its vertex's normal.  Where corner normals differ from vertex normals (flat
faces, sharp edges, custom split normals, Smooth by Angle), one vertex carries
several normals, and a single value per vertex would stand for a normal no face
has.  Then the mesh is baked per *element*, a distinct (vertex, corner normal)
pair, and results are stored per face corner (the CORNER domain): a flat-shaded
cube has 24 elements (3 per vertex), a cylinder with sharp caps 2 per rim
vertex, a smooth mesh with one sharp seam 2 per seam vertex and 1 elsewhere.
Corners that share a vertex and a normal share an element, so they share the
rays.

``element_layout(corner_vert, corner_normals, vertex_normals, tri_corners)``
gives the ``Layout``: the domain, the element of every stored item (vertex or
corner), each element's vertex and normal, and the loop triangles as element
indices (the triangles each element's rays start from: its own faces, the ones
the self-hit rule skips).
"""
import numpy as np

#: Corner normals within this angle of their vertex normal (1 - cos) count as the
#: vertex normal: a smooth mesh stays POINT, also after float noise in custom normals.
SAME_NORMAL = 1e-6
#: How far a CORNER element's ray origin is moved into its own faces, in ray offsets
#: (contact_nudges): ten times its lift off the face, so the origin lies nearly on
#: the face, as Cycles' does (it starts a corner's rays from a point moved 1e-4 of
#: the way into the triangle, lifted only as rounding needs).  Where other faces
#: meet at the vertex (fins on one edge, a concave corner's apex), what the origin
#: sees depends on the ratio of lift to move: at 1 : 1 three fins at 120 degrees saw
#: 0.91 of the sky from their shared edge's end, Cycles 0.85; at 1 : 10, 0.86.
NUDGE_OFFSETS = 10.0


class Layout:
    """How a mesh's bake elements map onto its stored items.

    ``domain``: 'POINT' (items are vertices, one element each, identity maps) or
    'CORNER' (items are face corners).  ``of_item`` (D,) the element of each item,
    ``vertex`` (E,) each element's vertex, ``normals`` (E, 3) each element's local
    normal, ``triangles`` (T, 3) the loop triangles as element ids, ``first_item``
    (E,) one item of each element (the lowest), ``items`` D.
    """

    def __init__(self, domain, of_item, vertex, normals, triangles):
        self.domain = domain
        self.of_item = np.asarray(of_item, dtype=np.int64)
        self.vertex = np.asarray(vertex, dtype=np.int64)
        self.normals = normals
        self.triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        self.items = len(self.of_item)
        self.elements = len(self.vertex)
        first = np.full(self.elements, self.items, dtype=np.int64)
        np.minimum.at(first, self.of_item, np.arange(self.items))
        self.first_item = first

    @property
    def per_vertex(self):
        return self.domain == 'POINT'

    def to_items(self, values):
        """Per-element values (E, ...) spread to the stored items (D, ...)."""
        if values is None:
            return None
        values = np.asarray(values)
        return values if self.per_vertex else values[self.of_item]

    def to_elements(self, values):
        """Per-item values (D, ...) (as stored) back to one per element."""
        if values is None:
            return None
        values = np.asarray(values)
        return values if self.per_vertex else values[self.first_item]

    def mean_over_items(self, values):
        """Per-item values (D, k) averaged over each element's items (E, k); an
        element whose items all agree gets their value exactly."""
        values = np.asarray(values, dtype=np.float64)
        if self.per_vertex:
            return values
        acc = np.zeros((self.elements,) + values.shape[1:])
        np.add.at(acc, self.of_item, values)
        count = np.bincount(self.of_item, minlength=self.elements).astype(np.float64)
        mean = acc / np.maximum(count, 1.0).reshape((-1,) + (1,) * (values.ndim - 1))
        first = values[self.first_item]
        lo = np.full_like(first, np.inf)
        hi = np.full_like(first, -np.inf)
        np.minimum.at(lo, self.of_item, values)
        np.maximum.at(hi, self.of_item, values)
        return np.where(lo == hi, first, mean)


def contact_nudges(positions, normals, triangles, offsets):
    """Moves (E, 3) of ray origins into each element's own faces (geometry.py's
    contact rule 1): towards the mean centroid of the element's own triangles
    (``triangles`` (T, 3) element ids), in its tangent plane, ``NUDGE_OFFSETS``
    times ``offsets`` (E,) long at most and half the distance to that centroid
    where the faces are smaller."""
    pos = np.asarray(positions, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    cent = pos[tri].mean(axis=1)
    acc = np.zeros_like(pos)
    for j in range(3):
        np.add.at(acc, tri[:, j], cent)
    count = np.bincount(tri.ravel(), minlength=len(pos)).astype(np.float64)
    to_c = acc / np.maximum(count, 1.0)[:, None] - pos
    to_c -= (to_c * normals).sum(axis=1)[:, None] * normals
    length = np.sqrt((to_c * to_c).sum(axis=1))
    step = np.minimum(NUDGE_OFFSETS * np.asarray(offsets, dtype=np.float64), 0.5 * length)
    scale = np.divide(step, length, out=np.zeros_like(length), where=length > 0)
    return to_c * scale[:, None]


def point_layout(vertex_count, vertex_normals, triangles):
    """The POINT layout: one element per vertex (today's per-vertex bake)."""
    ids = np.arange(int(vertex_count), dtype=np.int64)
    return Layout('POINT', ids, ids, vertex_normals, triangles)


def needs_corners(corner_vert, corner_normals, vertex_normals, tol=SAME_NORMAL):
    """Whether any corner normal differs from its vertex normal by more than ``tol``
    (1 - cos of the angle)."""
    if not len(corner_vert):
        return False
    vn = np.asarray(vertex_normals, dtype=np.float64)[corner_vert]
    cn = np.asarray(corner_normals, dtype=np.float64)
    # Unit normals: 1 - cos = |a - b|^2 / 2; zero-length ones (degenerate faces) compare as-is.
    diff = cn - vn
    return bool(((diff * diff).sum(axis=1) > 2.0 * tol).any())


def corner_layout(corner_vert, corner_normals, tri_corners):
    """The CORNER layout: one element per distinct (vertex, corner normal) pair,
    the normals compared bit for bit (Blender gives every corner of a smooth fan
    the same normal, so a fan is one element)."""
    corner_vert = np.asarray(corner_vert, dtype=np.int64)
    cn = np.ascontiguousarray(corner_normals, dtype=np.float32).reshape(-1, 3)
    key = np.empty(len(corner_vert), dtype=[("v", np.int64), ("x", np.float32), ("y", np.float32),
                                            ("z", np.float32)])
    key["v"] = corner_vert
    key["x"], key["y"], key["z"] = cn[:, 0], cn[:, 1], cn[:, 2]
    # np.unique sorts by vertex first, so the elements come in vertex order.
    _, first, of_item = np.unique(key, return_index=True, return_inverse=True)
    of_item = of_item.ravel()
    tri = of_item[np.asarray(tri_corners, dtype=np.int64).reshape(-1, 3)]
    return Layout('CORNER', of_item, corner_vert[first], cn[first].astype(np.float64), tri)


def element_layout(corner_vert, corner_normals, vertex_normals, tri_corners, tri_vertices,
                   tol=SAME_NORMAL):
    """POINT when every corner normal is its vertex normal (within ``tol``), else
    CORNER (see the module doc)."""
    if corner_normals is None or not needs_corners(corner_vert, corner_normals, vertex_normals, tol):
        return point_layout(len(vertex_normals), vertex_normals, tri_vertices)
    return corner_layout(corner_vert, corner_normals, tri_corners)
