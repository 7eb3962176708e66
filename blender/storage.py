"""Where PRT data lives on a mesh, and the only code that writes it.

* Transfer: FLOAT_COLOR, POINT-domain attributes ``.prt_transfer_00``,
  ``.prt_transfer_04``, ... holding four coefficients each (RGBA = c, c+1, c+2,
  c+3; the name gives the first index). The leading "." marks them internal.
* Relit colours: the FLOAT_COLOR POINT attribute ``prt_relit``, created before
  the transfer attributes so it sits right after the user's own colours.
* Suns (sun-aware bakes, core.sun): ``.prt_sun`` (FLOAT_COLOR, POINT) holds
  the visible fraction of up to four suns (RGBA = sun 0..3, in [0, 1]; 0 where
  the sun is below the vertex's horizon), and ``.prt_sun_normal`` the world
  vertex normal the bake used (RGB; A = 0), so a relight can shade the suns
  without the depsgraph.  The suns themselves are in the metadata ("sun").
* Metadata: the ID property ``_prt_lighting`` on the mesh (underscore: hidden in
  the Custom Properties panel): format version, order, mode, rays, topology
  fingerprint, the object it was baked for, the colours that were active before,
  and the last bake's figures.

Writes validate everything first (shapes, finiteness) and only then touch the
mesh, so a mesh is either fully written or left as it was: a bake is written
under staging names (``.prt_stage_*``, ``stage_bake``) and swapped in by renames
(``finish_bake``), so running out of memory or Ctrl-C half-way loses nothing.
"""
import hashlib
import json

import numpy as np

from ..core.errors import PRTError

TRANSFER_PREFIX = ".prt_transfer_"
RELIT = "prt_relit"
SUN = ".prt_sun"
SUN_NORMAL = ".prt_sun_normal"
MAX_SUNS = 4
META_KEY = "_prt_lighting"
FORMAT_VERSION = 1


class StorageError(PRTError):
    """User-facing problem with stored PRT data (not baked, stale, corrupt)."""


def transfer_names(num_coeffs):
    return [f"{TRANSFER_PREFIX}{c:02d}" for c in range(0, num_coeffs, 4)]


def _int_array(mesh, attribute, count, collection, prop):
    """An int32 array of the mesh's topology: the internal attribute (``.corner_vert``,
    ``.edge_verts``: a plain copy, ~50x faster at 1M corners) where there is one,
    else the element collection's property."""
    out = np.empty(count, dtype=np.int32)
    attr = mesh.attributes.get(attribute) if hasattr(mesh, "attributes") else None
    if attr is not None and attr.data_type in ('INT', 'INT32_2D') and len(attr.data) * (
            2 if attr.data_type == 'INT32_2D' else 1) == count:
        attr.data.foreach_get("value", out)
    else:
        collection.foreach_get(prop, out)
    return out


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


def _check_value(values):
    """A check value of an int32 array: its values, two to a 64-bit word, times
    odd 64-bit weights fixed per position, summed modulo 2**64. A change of any
    value, or two values swapped, changes it (but for a 2**-60 chance); a third
    of zlib.crc32's time (a relight reads two such arrays per mesh)."""
    v = np.ascontiguousarray(values, dtype=np.int32)
    if v.size % 2:
        v = np.append(v, np.int32(-1))
    words = v.view(np.uint64)
    w = _weights(words.size)
    with np.errstate(over="ignore"):
        return int(np.dot(words, w))


def _weights(count):
    if _WEIGHTS[0] is None or _WEIGHTS[0].size < count:
        size = max(count, 2 * (0 if _WEIGHTS[0] is None else _WEIGHTS[0].size))
        _WEIGHTS[0] = np.random.default_rng(0x70B0).integers(0, 2 ** 63, size, dtype=np.uint64) * 2 + 1
    return _WEIGHTS[0][:count]


_WEIGHTS = [None]


def read_meta(mesh):
    """The stored metadata as a plain dict, or None when the mesh was never baked."""
    raw = mesh.get(META_KEY)
    if raw is None:
        return None
    try:
        return json.loads(raw)
    except (TypeError, ValueError) as exc:
        raise StorageError(f"Mesh '{mesh.name}': PRT metadata is unreadable ({exc}); re-bake") from exc


def _write_meta(mesh, meta):
    mesh[META_KEY] = json.dumps(meta, sort_keys=True)


def is_baked(mesh):
    return META_KEY in mesh


def _color_state(mesh):
    ca = mesh.color_attributes
    active = ca.active_color_name if ca.active_color is not None else ""
    idx = ca.render_color_index
    render = ca[idx].name if 0 <= idx < len(ca) else ""
    return active, render


def _set_color_state(mesh, active, render):
    ca = mesh.color_attributes
    if active and active in ca:
        ca.active_color_name = active
    if render and render in ca:
        for i, a in enumerate(ca):
            if a.name == render:
                ca.render_color_index = i
                break


def _float_color_point(mesh, name):
    attr = mesh.color_attributes.get(name)
    if attr is not None and (attr.data_type != 'FLOAT_COLOR' or attr.domain != 'POINT'):
        mesh.color_attributes.remove(attr)
        attr = None
    if attr is None:
        attr = mesh.color_attributes.new(name, 'FLOAT_COLOR', 'POINT')
    return attr


def _rgba(values):
    """(V, k<=4) float -> flat (V*4,) float32 RGBA, padding with 0 (alpha 1 for colours)."""
    v = values.shape[0]
    out = np.zeros((v, 4), dtype=np.float32)
    out[:, :values.shape[1]] = values
    return out.ravel()


def check_sun(mesh, sun):
    """sun = (visibility (V, S<=4) in [0, 1], normals (V, 3)), all finite."""
    nv = len(mesh.vertices)
    vis, normals = (np.asarray(a, dtype=np.float64) for a in sun)
    if vis.ndim != 2 or vis.shape[0] != nv or not 1 <= vis.shape[1] <= MAX_SUNS:
        raise StorageError(f"Mesh '{mesh.name}': sun visibility has shape {vis.shape}, expected "
                           f"({nv}, 1..{MAX_SUNS})")
    if normals.shape != (nv, 3):
        raise StorageError(f"Mesh '{mesh.name}': sun normals have shape {normals.shape}, expected ({nv}, 3)")
    if not (np.all(np.isfinite(vis)) and np.all(np.isfinite(normals))):
        raise StorageError(f"Mesh '{mesh.name}': non-finite sun data in the bake; nothing was written")
    if vis.size and (vis.min() < 0.0 or vis.max() > 1.0):
        raise StorageError(f"Mesh '{mesh.name}': sun visibility outside [0, 1]; nothing was written")


def check_writable(mesh, transfer, relit, sun=None):
    """Raise StorageError unless transfer/relit (and the optional sun data, see
    write_bake) can be stored on this mesh as they are."""
    if sun is not None:
        check_sun(mesh, sun)
    nv = len(mesh.vertices)
    if transfer.ndim != 2 or transfer.shape[0] != nv:
        raise StorageError(f"Mesh '{mesh.name}': transfer has shape {transfer.shape}, the mesh has {nv} vertices")
    if relit.shape != (nv, 3):
        raise StorageError(f"Mesh '{mesh.name}': relit colours have shape {relit.shape}, expected ({nv}, 3)")
    big = np.finfo(np.float32).max
    if not np.all(np.isfinite(transfer)) or not np.all(np.isfinite(relit)):
        if np.all(np.isfinite(transfer)) and not np.isnan(relit).any():
            # relit colours overflowed float32 (+-Inf, no NaN): a world too bright to store
            raise StorageError(f"Mesh '{mesh.name}': the relit colours exceed the float32 range "
                               f"({big:.3g}) of colour attributes: the world is too bright, lower its "
                               f"Strength; nothing was written")
        raise StorageError(f"Mesh '{mesh.name}': non-finite values in the bake; nothing was written")
    if np.abs(transfer).max(initial=0.0) > big or np.abs(relit).max(initial=0.0) > big:
        raise StorageError(f"Mesh '{mesh.name}': values exceed float32 range ({big:.3g}); "
                           f"the world is too bright, lower its Strength; nothing was written")


def write_bake(mesh, transfer, relit, meta, sun=None):
    """Store transfer (V, n), relit colours (V, 3) and metadata in one go.

    sun: None (a bake without suns: any old sun attributes are removed) or
    (visibility (V, S<=4), world normals (V, 3)) for ``.prt_sun`` and
    ``.prt_sun_normal``.
    The same as ``finish_bake(mesh, stage_bake(mesh, transfer, relit, sun), meta)``:
    a failure while the data is written leaves the mesh as it was.
    """
    finish_bake(mesh, stage_bake(mesh, transfer, relit, sun), meta)


# --- transactional writes: stage every new attribute, then swap them in --------------

#: New attributes are written under this prefix first (hidden, internal).
STAGE_PREFIX = ".prt_stage_"


class Staged:
    """A bake written under staging names (``stage_bake``), waiting for
    ``finish_bake`` (swap in) or ``discard_staged`` (forget)."""

    def __init__(self, mesh_name, pairs, num_coeffs, state):
        self.mesh_name = mesh_name
        self.pairs = pairs              # [(staging name, final name)]
        self.num_coeffs = num_coeffs
        self.state = state              # (active, render colour) before anything was staged


def _staging_name(final):
    return STAGE_PREFIX + final.lstrip(".")


def _remove_staging(mesh):
    for name in [a.name for a in mesh.color_attributes if a.name.startswith(STAGE_PREFIX)]:
        mesh.color_attributes.remove(mesh.color_attributes[name])


def stage_bake(mesh, transfer, relit, sun=None):
    """Write a bake's attributes under staging names; nothing the user, a relight
    or a render reads changes.  Any failure on the way (memory, Ctrl-C) removes
    what was staged and re-raises, so the mesh is as it was.  Returns a Staged."""
    check_writable(mesh, transfer, relit, sun)
    state = _color_state(mesh)
    _remove_staging(mesh)                   # leftovers of a crash, if any

    def relit_rgba():
        rgba = np.ones((relit.shape[0], 4), dtype=np.float32)
        rgba[:, :3] = relit
        return rgba.ravel()
    values = [(RELIT, relit_rgba)]
    for k, name in enumerate(transfer_names(transfer.shape[1])):
        values.append((name, lambda k=k: _rgba(np.asarray(transfer[:, 4 * k:4 * k + 4], dtype=np.float32))))
    if sun is not None:
        vis, normals = sun
        values.append((SUN, lambda: _rgba(np.asarray(vis, dtype=np.float32))))
        if normals is not None:
            values.append((SUN_NORMAL, lambda: _rgba(np.asarray(normals, dtype=np.float32))))
    pairs = []
    try:
        for final, data in values:
            tmp = _staging_name(final)
            attr = mesh.color_attributes.new(tmp, 'FLOAT_COLOR', 'POINT')
            pairs.append((tmp, final))
            attr.data.foreach_set("color", data())
    except BaseException:
        _remove_staging(mesh)
        _set_color_state(mesh, *state)
        raise
    _set_color_state(mesh, *state)   # creating an attribute can steal the active colour
    return Staged(mesh.name, pairs, int(transfer.shape[1]), state)


def discard_staged(mesh, staged=None):
    """Remove a staged bake (or any staging leftovers): the mesh is as before."""
    state = _color_state(mesh)
    _remove_staging(mesh)
    _set_color_state(mesh, *state)


def finish_bake(mesh, staged, meta):
    """Swap a staged bake in: remove every old PRT attribute, rename the staged
    ones, write the metadata.  No new data is written here, only removals and
    renames, so it does not run out of memory half-way."""
    old = read_meta(mesh) if is_baked(mesh) else None
    if old is not None:
        active, render = old.get("original_active", ""), old.get("original_render", "")
    else:
        active, render = staged.state
    state = staged.state
    for name in [a.name for a in mesh.color_attributes]:
        if name.startswith(TRANSFER_PREFIX) or name in (RELIT, SUN, SUN_NORMAL):
            mesh.color_attributes.remove(mesh.color_attributes[name])
    for tmp, final in staged.pairs:
        mesh.color_attributes[tmp].name = final
    meta = dict(meta, format_version=FORMAT_VERSION, num_coeffs=int(staged.num_coeffs),
                fingerprint=topology_fingerprint(mesh), original_active=active,
                original_render=render)
    _write_meta(mesh, meta)
    _set_color_state(mesh, *state)
    mesh.update()


def _write_relit_attr(mesh, relit):
    state = _color_state(mesh)
    rgba = np.empty((relit.shape[0], 4), dtype=np.float32)
    rgba[:, :3] = relit
    rgba[:, 3] = 1.0
    _float_color_point(mesh, RELIT).data.foreach_set("color", rgba.ravel())
    _set_color_state(mesh, *state)   # creating an attribute can steal the active colour


def read_transfer(mesh):
    """(transfer (V, n) float32, meta). StorageError when missing or stale."""
    meta = read_meta(mesh)
    if meta is None:
        raise StorageError(f"Mesh '{mesh.name}' has no PRT bake; bake it first")
    if meta.get("format_version") != FORMAT_VERSION:
        raise StorageError(f"Mesh '{mesh.name}': PRT data of format {meta.get('format_version')} "
                           f"is not readable by this version ({FORMAT_VERSION}); re-bake")
    if meta.get("fingerprint") != topology_fingerprint(mesh):
        raise StorageError(f"Mesh '{mesh.name}' changed topology since it was baked; re-bake it")
    n = int(meta["num_coeffs"])
    nv = len(mesh.vertices)
    out = np.empty((nv, 4 * len(transfer_names(n))), dtype=np.float32)
    buf = np.empty(nv * 4, dtype=np.float32)
    for k, name in enumerate(transfer_names(n)):
        attr = mesh.color_attributes.get(name)
        if attr is None or attr.domain != 'POINT' or attr.data_type != 'FLOAT_COLOR':
            raise StorageError(f"Mesh '{mesh.name}': transfer attribute '{name}' is missing; re-bake")
        attr.data.foreach_get("color", buf)
        out[:, 4 * k:4 * k + 4] = buf.reshape(nv, 4)
    return out[:, :n], meta


def _remove_sun(mesh):
    for name in (SUN, SUN_NORMAL):
        attr = mesh.color_attributes.get(name)
        if attr is not None:
            mesh.color_attributes.remove(attr)


def _write_sun_attrs(mesh, visibility, normals=None):
    state = _color_state(mesh)
    vis = np.asarray(visibility, dtype=np.float32)
    _float_color_point(mesh, SUN).data.foreach_set("color", _rgba(vis))
    if normals is not None:
        _float_color_point(mesh, SUN_NORMAL).data.foreach_set(
            "color", _rgba(np.asarray(normals, dtype=np.float32)))
    _set_color_state(mesh, *state)


def read_sun(mesh, count):
    """(visibility (V, count) float32, world normals (V, 3) float32) of a
    sun-aware bake; StorageError when the attributes are missing."""
    nv = len(mesh.vertices)
    out = []
    for name in (SUN, SUN_NORMAL):
        attr = mesh.color_attributes.get(name)
        if attr is None or attr.domain != 'POINT' or attr.data_type != 'FLOAT_COLOR':
            raise StorageError(f"Mesh '{mesh.name}': sun attribute '{name}' is missing; re-bake")
        buf = np.empty(nv * 4, dtype=np.float32)
        attr.data.foreach_get("color", buf)
        out.append(buf.reshape(nv, 4))
    return out[0][:, :int(count)], out[1][:, :3]


def write_sun(mesh, visibility, normals=None):
    """Replace the stored sun visibility (V, S<=4) (a relight that re-cast the
    sun rays); the mesh must already be baked with suns."""
    normals = read_sun(mesh, 0)[1] if normals is None else normals
    check_sun(mesh, (visibility, normals))
    _write_sun_attrs(mesh, visibility, normals)
    mesh.update()


def write_relit(mesh, relit):
    """Write relit colours (V, 3) into prt_relit; the mesh must already be baked."""
    if relit.shape != (len(mesh.vertices), 3) or not np.all(np.isfinite(relit)):
        raise StorageError(f"Mesh '{mesh.name}': relit colours are invalid; nothing was written")
    _write_relit_attr(mesh, relit)
    mesh.update()


def update_meta(mesh, **changes):
    meta = read_meta(mesh)
    if meta is None:
        raise StorageError(f"Mesh '{mesh.name}' has no PRT bake")
    meta.update(changes)
    _write_meta(mesh, meta)


def show(mesh, which):
    """Make 'RELIT' or 'ORIGINAL' colours the active and render colour attribute."""
    meta = read_meta(mesh)
    if meta is None:
        raise StorageError(f"Mesh '{mesh.name}' has no PRT bake")
    if which == 'RELIT':
        if RELIT not in mesh.color_attributes:
            raise StorageError(f"Mesh '{mesh.name}' has no '{RELIT}' colours; relight it first")
        _set_color_state(mesh, RELIT, RELIT)
    else:
        _set_color_state(mesh, meta.get("original_active", ""), meta.get("original_render", ""))
    meta["display"] = which
    _write_meta(mesh, meta)


def clear(mesh):
    """Remove exactly what bake and relight added, restoring the active colours."""
    meta = read_meta(mesh) if is_baked(mesh) else None
    for name in [a.name for a in mesh.color_attributes]:
        if name.startswith((TRANSFER_PREFIX, STAGE_PREFIX)) or name in (RELIT, SUN, SUN_NORMAL):
            mesh.color_attributes.remove(mesh.color_attributes[name])
    if meta is not None:
        _set_color_state(mesh, meta.get("original_active", ""), meta.get("original_render", ""))
        del mesh[META_KEY]
    mesh.update()
