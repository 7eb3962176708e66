"""What identifies a mesh's topology (its connectivity, not its positions): the
stored bake's fingerprint, and a cheap signature for in-memory caches and for
an evaluated bake's check that its modifiers still give the same mesh."""
import hashlib

import numpy as np


def _int_array(mesh, attribute, count, collection, prop, out=None):
    """An int32 array of the mesh's topology: the internal attribute (``.corner_vert``,
    ``.edge_verts``: a plain copy, ~50x faster at 1M corners) where there is one,
    else the element collection's property (into ``out``, (count,) int32, if given)."""
    out = np.empty(count, dtype=np.int32) if out is None else out
    attr = mesh.attributes.get(attribute) if hasattr(mesh, "attributes") else None
    if attr is not None and attr.data_type in ('INT', 'INT32_2D') and len(attr.data) * (
            2 if attr.data_type == 'INT32_2D' else 1) == count:
        attr.data.foreach_get("value", out)
    else:
        collection.foreach_get(prop, out)
    return out


def corner_vertices(mesh):
    """The vertex of every face corner (C,) int32."""
    return _int_array(mesh, ".corner_vert", len(mesh.loops), mesh.loops, "vertex_index")


def topology_fingerprint(mesh):
    """Hash of the mesh's connectivity (not positions): counts, edges, faces."""
    h = hashlib.sha1()
    nv, ne, nl, np_ = len(mesh.vertices), len(mesh.edges), len(mesh.loops), len(mesh.polygons)
    h.update(np.array([nv, ne, nl, np_], dtype=np.int64).tobytes())
    if nl:
        h.update(_int_array(mesh, ".corner_vert", nl, mesh.loops, "vertex_index").tobytes())
    if np_:
        starts = np.empty(np_, dtype=np.int32)
        mesh.polygons.foreach_get("loop_start", starts)
        h.update(starts.tobytes())
    if ne:
        h.update(_int_array(mesh, ".edge_verts", 2 * ne, mesh.edges, "vertices").tobytes())
    return h.hexdigest()


def topology_signature(mesh):
    """A cheap check value of the connectivity (counts, corner vertices, edges; CRC32),
    for in-memory caches: it changes whenever topology_fingerprint's inputs that
    matter do (a vertex reorder, an edge rotation), at a tenth of its cost."""
    nv, ne, nl, np_ = len(mesh.vertices), len(mesh.edges), len(mesh.loops), len(mesh.polygons)
    corner = _check_value(_int_array(mesh, ".corner_vert", nl, mesh.loops, "vertex_index")) if nl else 0
    edges = _check_value(_int_array(mesh, ".edge_verts", 2 * ne, mesh.edges, "vertices")) if ne else 0
    return (nv, ne, nl, np_, corner, edges)


def corner_signature(mesh):
    """Counts and a check value of the corner vertices only: what a relight's stored
    values depend on (one per vertex or per corner, each corner at its vertex), at a
    third of topology_signature's cost (no edges: a relight runs it per object)."""
    nl = len(mesh.loops)
    corner = _check_value(_int_array(mesh, ".corner_vert", nl, mesh.loops, "vertex_index")) if nl else 0
    return (len(mesh.vertices), len(mesh.edges), nl, len(mesh.polygons), corner)


def corner_signatures(meshes):
    """corner_signature of each of ``meshes``, the same values, with the corner
    vertices of all read into one buffer and their check values made at once (a
    relight of 400 props makes 400: the per-mesh numpy calls were half its cost)."""
    counts = np.array([len(m.loops) for m in meshes], dtype=np.int64)
    words = (counts + 1) // 2                           # each padded to whole words, as _check_value
    starts = np.concatenate([[0], np.cumsum(words)[:-1]]).astype(np.int64)
    buf = np.full(2 * int(words.sum()), -1, dtype=np.int32)
    for m, a, n in zip(meshes, starts.tolist(), counts.tolist()):
        if n:
            _int_array(m, ".corner_vert", n, m.loops, "vertex_index", out=buf[2 * a:2 * a + n])
    values = np.zeros(len(meshes), dtype=np.uint64)
    full = np.flatnonzero(words)
    if len(full):
        w = buf.view(np.uint64)
        pos = np.arange(len(w)) - np.repeat(starts, words)
        values[full] = np.add.reduceat(w * _weights(int(words.max()))[pos], starts[full])   # wraps mod 2**64
    return [(len(m.vertices), len(m.edges), int(n), len(m.polygons), int(v) if n else 0)
            for m, n, v in zip(meshes, counts.tolist(), values.tolist())]


def _check_value(values):
    """A check value of an int32 array: its values, two to a 64-bit word, times
    odd 64-bit weights fixed per position, summed modulo 2**64. A change of any
    value, or two values swapped, changes it (but for a 2**-60 chance); a third
    of zlib.crc32's time (a relight reads two such arrays per mesh)."""
    v = np.ascontiguousarray(values, dtype=np.int32)
    if v.size % 2:
        v = np.append(v, np.int32(-1))
    words = v.view(np.uint64)
    # integer products wrap modulo 2**64 without a warning (no errstate needed)
    return int(np.dot(words, _weights(words.size)))


def _weights(count):
    if _WEIGHTS[0] is None or _WEIGHTS[0].size < count:
        size = max(count, 2 * (0 if _WEIGHTS[0] is None else _WEIGHTS[0].size))
        _WEIGHTS[0] = np.random.default_rng(0x70B0).integers(0, 2 ** 63, size, dtype=np.uint64) * 2 + 1
    return _WEIGHTS[0][:count]


_WEIGHTS = [None]
