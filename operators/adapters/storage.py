"""Where PRT data lives on a mesh, and the only code that writes it.

* Transfer: FLOAT_COLOR, POINT-domain attributes ``.prt_transfer_00``,
  ``.prt_transfer_04``, ... holding four coefficients each (RGBA = c, c+1, c+2,
  c+3; the name gives the first index). The leading "." marks them internal.
* Relit colours: the FLOAT_COLOR POINT attribute ``prt_relit``, created before
  the transfer attributes so it sits right after the user's own colours.
* Metadata: the ID property ``_prt_lighting`` on the mesh (underscore: hidden in
  the Custom Properties panel): format version, order, mode, rays, topology
  fingerprint, the object it was baked for, the colours that were active before,
  and the last bake's figures.

Writes validate everything first (shapes, finiteness) and only then touch the
mesh, so a mesh is either fully written or left as it was.
"""
import hashlib
import json

import numpy as np

TRANSFER_PREFIX = ".prt_transfer_"
RELIT = "prt_relit"
META_KEY = "_prt_lighting"
FORMAT_VERSION = 1


class StorageError(Exception):
    """User-facing problem with stored PRT data (not baked, stale, corrupt)."""


def transfer_names(num_coeffs):
    return [f"{TRANSFER_PREFIX}{c:02d}" for c in range(0, num_coeffs, 4)]


def topology_fingerprint(mesh):
    """Hash of the mesh's connectivity (not positions): counts, edges, faces."""
    h = hashlib.sha1()
    nv, ne, nl, np_ = len(mesh.vertices), len(mesh.edges), len(mesh.loops), len(mesh.polygons)
    h.update(np.array([nv, ne, nl, np_], dtype=np.int64).tobytes())
    if nl:
        corner = np.empty(nl, dtype=np.int32)
        mesh.loops.foreach_get("vertex_index", corner)
        h.update(corner.tobytes())
    if np_:
        starts = np.empty(np_, dtype=np.int32)
        mesh.polygons.foreach_get("loop_start", starts)
        h.update(starts.tobytes())
    if ne:
        ev = np.empty(2 * ne, dtype=np.int32)
        mesh.edges.foreach_get("vertices", ev)
        h.update(ev.tobytes())
    return h.hexdigest()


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


def check_writable(mesh, transfer, relit):
    """Raise StorageError unless transfer/relit can be stored on this mesh as they are."""
    nv = len(mesh.vertices)
    if transfer.ndim != 2 or transfer.shape[0] != nv:
        raise StorageError(f"Mesh '{mesh.name}': transfer has shape {transfer.shape}, the mesh has {nv} vertices")
    if relit.shape != (nv, 3):
        raise StorageError(f"Mesh '{mesh.name}': relit colours have shape {relit.shape}, expected ({nv}, 3)")
    if not np.all(np.isfinite(transfer)) or not np.all(np.isfinite(relit)):
        raise StorageError(f"Mesh '{mesh.name}': non-finite values in the bake; nothing was written")
    big = np.finfo(np.float32).max
    if np.abs(transfer).max(initial=0.0) > big or np.abs(relit).max(initial=0.0) > big:
        raise StorageError(f"Mesh '{mesh.name}': values exceed float32 range; nothing was written")


def write_bake(mesh, transfer, relit, meta):
    """Store transfer (V, n), relit colours (V, 3) and metadata in one go.

    Call check_writable for every mesh of a bake first; this function then only
    performs writes that cannot fail on valid input.
    """
    check_writable(mesh, transfer, relit)
    old = read_meta(mesh) if is_baked(mesh) else None
    if old is not None:
        active, render = old.get("original_active", ""), old.get("original_render", "")
    else:
        active, render = _color_state(mesh)
    names = transfer_names(transfer.shape[1])
    for attr_name in [a.name for a in mesh.color_attributes]:
        if attr_name.startswith(TRANSFER_PREFIX) and attr_name not in names:
            mesh.color_attributes.remove(mesh.color_attributes[attr_name])
    _write_relit_attr(mesh, relit)
    t32 = transfer.astype(np.float32)
    for k, name in enumerate(names):
        _float_color_point(mesh, name).data.foreach_set("color", _rgba(t32[:, 4 * k:4 * k + 4]))
    meta = dict(meta, format_version=FORMAT_VERSION, num_coeffs=int(transfer.shape[1]),
                fingerprint=topology_fingerprint(mesh), original_active=active,
                original_render=render)
    _write_meta(mesh, meta)
    mesh.update()


def _write_relit_attr(mesh, relit):
    state = _color_state(mesh)
    rgba = np.ones((relit.shape[0], 4), dtype=np.float32)
    rgba[:, :3] = relit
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
        if name.startswith(TRANSFER_PREFIX) or name == RELIT:
            mesh.color_attributes.remove(mesh.color_attributes[name])
    if meta is not None:
        _set_color_state(mesh, meta.get("original_active", ""), meta.get("original_render", ""))
        del mesh[META_KEY]
    mesh.update()
