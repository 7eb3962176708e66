"""Where PRT data lives on a mesh, and the only code that writes it.

* Transfer: FLOAT_COLOR, POINT-domain attributes ``.prt_transfer_00``,
  ``.prt_transfer_04``, ... holding four coefficients each (RGBA = c, c+1, c+2,
  c+3; the name gives the first index). The leading "." marks them internal.
* Relit colours: the FLOAT_COLOR attribute ``prt_relit``, created before
  the transfer attributes so it sits right after the user's own colours; POINT,
  or CORNER where the albedo differs between the corners of a vertex (texture
  seams, material borders: blender/materials.py).
* Irradiance: ``prt_irradiance`` (FLOAT_COLOR, the domain of ``prt_relit``), the
  relit colour before the albedo, (T . L + suns) / pi, so that a material can
  multiply its own Base Color by it (operators/use_in_material.py).  Written
  with ``prt_relit``, in the same transaction, whenever a bake or relight writes it.
* Suns (sun-aware bakes, core.sun): ``.prt_sun`` (FLOAT_COLOR, POINT) holds
  the visible fraction of up to four suns (RGBA = sun 0..3, in [0, 1]; 0 where
  the sun is below the vertex's horizon), and ``.prt_sun_normal`` the world
  vertex normal the bake used (RGB; A = 0), so a relight can shade the suns
  without the depsgraph.  The suns themselves are in the metadata ("sun").
* Domain (docs/meshes.md): a smooth mesh stores all of it per vertex (POINT); a
  mesh whose corner normals differ from its vertex normals (flat faces, sharp
  edges, custom normals) per face corner (CORNER: the same names, in the CORNER
  domain; metadata "domain"); a mesh baked through modifiers that change its
  topology on a hidden store mesh, one loose vertex per evaluated item (POINT
  attributes; metadata "store": "evaluated"; the mesh's ID property
  ``_prt_store`` points at it, blender/evaluated.py copies ``prt_relit`` from it
  onto the evaluated mesh), while the mesh itself keeps ``prt_relit`` per vertex
  (the base-level colours: each vertex that of the stored item in
  ``.prt_base_item``) and the metadata.  ``Placement`` says which, for a write.
* Metadata: the ID property ``_prt_lighting`` on the mesh (underscore: hidden in
  the Custom Properties panel): format version, order, mode, rays, topology
  fingerprint, the object it was baked for, the colours that were active before,
  and the last bake's figures.

Writes validate everything first (shapes, finiteness) and only then touch the
mesh, so a mesh is either fully written or left as it was: a bake is written
under staging names (``.prt_stage_*``, ``stage_bake``) and swapped in by renames
(``finish_bake``), so running out of memory or Ctrl-C half-way loses nothing.
"""
import json

import numpy as np

from ..core.errors import PRTError
from .topology import topology_fingerprint

TRANSFER_PREFIX = ".prt_transfer_"
RELIT = "prt_relit"
IRRADIANCE = "prt_irradiance"
DOMAINS = ('POINT', 'CORNER')
SUN = ".prt_sun"
SUN_NORMAL = ".prt_sun_normal"
MAX_SUNS = 4
META_KEY = "_prt_lighting"
FORMAT_VERSION = 1          # per vertex of the mesh: what every earlier version wrote
FORMAT_CORNERS = 2          # per corner, or on an evaluated bake's store mesh
READABLE_VERSIONS = (FORMAT_VERSION, FORMAT_CORNERS)
EVALUATED = "evaluated"     # metadata "store" of an evaluated bake
STORE_KEY = "_prt_store"    # ID property of the mesh: the store mesh of an evaluated bake
BASE_ITEM = ".prt_base_item"
#: Attributes the evaluated mesh gets from the store (blender/evaluated.py).
RENDERED = (RELIT, IRRADIANCE)


class StorageError(PRTError):
    """User-facing problem with stored PRT data (not baked, stale, corrupt)."""


def transfer_names(num_coeffs):
    return [f"{TRANSFER_PREFIX}{c:02d}" for c in range(0, num_coeffs, 4)]


class Placement:
    """Where a bake's values go: ``domain`` 'POINT' or 'CORNER', ``of_item`` (D,)
    the bake element of each stored item (None: one per vertex), ``items`` D,
    and for an evaluated bake ``evaluated`` ({"signature": the evaluated mesh's
    topology_signature, "base_map": (V,) the item whose colour each vertex of the
    mesh shows}) and ``obj``, the object whose modifiers make it."""

    def __init__(self, domain='POINT', of_item=None, items=None, evaluated=None, obj=None):
        self.domain = domain
        self.of_item = None if of_item is None else np.asarray(of_item, dtype=np.int64)
        self.items = int(items if items is not None else len(self.of_item))
        self.elements = self.items if self.of_item is None else (int(self.of_item.max()) + 1
                                                                  if len(self.of_item) else 0)
        self.evaluated = evaluated
        self.obj = obj

    def to_items(self, values):
        """Per-element values spread to the stored items."""
        return values if self.of_item is None or values is None else np.asarray(values)[self.of_item]

    @property
    def format_version(self):
        return FORMAT_VERSION if self.domain == 'POINT' and self.evaluated is None else FORMAT_CORNERS


def domain_count(mesh, domain):
    """Values per attribute of ``mesh`` in ``domain`` (vertices or corners)."""
    if domain not in DOMAINS:
        raise StorageError(f"Mesh '{mesh.name}': unknown colour domain {domain!r}")
    return len(mesh.loops) if domain == 'CORNER' else len(mesh.vertices)


def _where(mesh, meta=None):
    """(the mesh holding the attributes, their domain) of a baked mesh."""
    meta = (read_meta(mesh) or {}) if meta is None else meta
    if meta.get("store") == EVALUATED:
        store = mesh.get(STORE_KEY)
        if store is None or not hasattr(store, "color_attributes"):
            raise StorageError(f"Mesh '{mesh.name}': the store of its evaluated bake is missing; re-bake")
        return store, 'POINT'
    return mesh, meta.get("domain", 'POINT')


def stored_items(mesh, meta=None):
    """How many values each PRT attribute of a baked mesh holds."""
    where, domain = _where(mesh, meta)
    return domain_count(where, domain)


def _placement_of(mesh, placement):
    if placement is None:
        return Placement('POINT', None, len(mesh.vertices))
    return placement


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


def _float_color(mesh, name, domain='POINT'):
    attr = mesh.color_attributes.get(name)
    if attr is not None and (attr.data_type != 'FLOAT_COLOR' or attr.domain != domain):
        mesh.color_attributes.remove(attr)
        attr = None
    if attr is None:
        attr = mesh.color_attributes.new(name, 'FLOAT_COLOR', domain)
    return attr


def check_colors(mesh, relit, irradiance=None, domain='POINT', count=None):
    """Raise StorageError unless relit (and irradiance) are (count, 3) arrays of
    finite values for ``domain`` ('POINT': one per vertex, 'CORNER': per face corner;
    an evaluated bake: one per stored item)."""
    meta = read_meta(mesh) if count is None and is_baked(mesh) else None
    if count is not None:
        n = int(count)
    elif meta is not None and meta.get("store") == EVALUATED:
        n = stored_items(mesh, meta)
    else:
        n = domain_count(mesh, domain)
    for what, values in (("relit colours", relit), ("irradiance", irradiance)):
        if values is None:
            continue
        if np.shape(values) != (n, 3):
            raise StorageError(f"Mesh '{mesh.name}': {what} have shape {np.shape(values)}, expected "
                               f"({n}, 3) for the {domain} domain")
        # One pass: the largest magnitude is NaN where any value is, inf where one is.
        big = np.finfo(np.float32).max
        top = float(np.abs(values).max(initial=0.0))
        if top > big:
            raise StorageError(f"Mesh '{mesh.name}': the {what} exceed the float32 range ({big:.3g}) "
                               f"of colour attributes: the world is too bright, lower its Strength; "
                               f"nothing was written")
        if not np.isfinite(top):
            raise StorageError(f"Mesh '{mesh.name}': {what} are invalid; nothing was written")


def _rgba(values, alpha=0.0):
    """(V, k<=4) float -> flat (V*4,) float32 RGBA, padding with 0 (``alpha``: 1 for colours)."""
    v = values.shape[0]
    out = np.empty((v, 4), dtype=np.float32)     # every column set below: no fill pass
    out[:, :values.shape[1]] = values
    if values.shape[1] < 4:
        out[:, values.shape[1]:3] = 0.0
        out[:, 3] = alpha
    return out.ravel()


def check_sun(mesh, sun, rows=None):
    """sun = (visibility (V, S<=4) in [0, 1], normals (V, 3)), all finite; V is
    ``rows`` (default: the values the mesh stores)."""
    nv = stored_items(mesh) if rows is None else int(rows)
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


def check_writable(mesh, transfer, relit, sun=None, irradiance=None, domain='POINT', placement=None):
    """Raise StorageError unless transfer/relit (and the optional sun data and
    irradiance, see write_bake) can be stored on this mesh as they are: the
    transfer and the sun data one row per element of ``placement`` (default: per
    vertex), relit and irradiance one per item of ``domain`` (of the store's items
    for an evaluated bake)."""
    placement = _placement_of(mesh, placement)
    nv = placement.elements
    if placement.evaluated is None and domain_count(mesh, placement.domain) != placement.items:
        raise StorageError(f"Mesh '{mesh.name}': the bake has {placement.items} values per "
                           f"{placement.domain.lower()}, the mesh {domain_count(mesh, placement.domain)}")
    if sun is not None:
        check_sun(mesh, sun, nv)
    if transfer.ndim != 2 or transfer.shape[0] != nv:
        raise StorageError(f"Mesh '{mesh.name}': transfer has shape {transfer.shape}, the mesh has {nv} vertices")
    n = placement.items if placement.evaluated is not None else domain_count(mesh, domain)
    if relit.shape != (n, 3):
        raise StorageError(f"Mesh '{mesh.name}': relit colours have shape {relit.shape}, expected ({n}, 3)")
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
    if irradiance is not None:
        check_colors(mesh, relit, irradiance, domain, n)


def write_bake(mesh, transfer, relit, meta, sun=None, irradiance=None, domain='POINT', placement=None):
    """Store transfer (V, n), relit colours (V or L, 3) and metadata in one go.

    sun: None (a bake without suns: any old sun attributes are removed) or
    (visibility (V, S<=4), world normals (V, 3)) for ``.prt_sun`` and
    ``.prt_sun_normal``.  irradiance: the relit colours before the albedo, in
    the same ``domain`` as relit ('POINT' or 'CORNER'), or None.
    The same as ``finish_bake(mesh, stage_bake(...), meta)``: a failure while
    the data is written leaves the mesh as it was.
    """
    finish_bake(mesh, stage_bake(mesh, transfer, relit, sun, irradiance, domain, placement), meta)


# --- transactional writes: stage every new attribute, then swap them in --------------

#: New attributes are written under this prefix first (hidden, internal).
STAGE_PREFIX = ".prt_stage_"


class Staged:
    """A bake written under staging names (``stage_bake``), waiting for
    ``finish_bake`` (swap in) or ``discard_staged`` (forget)."""

    def __init__(self, mesh_name, pairs, num_coeffs, state, placement=None, store=None):
        self.mesh_name = mesh_name
        self.pairs = pairs              # [(staging name, final name)] on the mesh
        self.num_coeffs = num_coeffs
        self.state = state              # (active, render colour) before anything was staged
        self.placement = placement
        self.store = store              # the new store mesh of an evaluated bake


def _staging_name(final):
    return STAGE_PREFIX + final.lstrip(".")


def _remove_staging(mesh):
    for name in [a.name for a in mesh.attributes if a.name.startswith(STAGE_PREFIX)]:
        mesh.attributes.remove(mesh.attributes[name])


#: ID property of a store mesh being staged: the name of the mesh it is for.
_STAGED_FOR = "_prt_staged_for"


def _remove_staged_stores(mesh_name):
    import bpy
    for store in [m for m in bpy.data.meshes if m.get(_STAGED_FOR) == mesh_name and m.users == 0]:
        bpy.data.meshes.remove(store)


def _relit_rgba(relit):
    return _rgba(np.asarray(relit, dtype=np.float32), alpha=1.0)


def _bake_values(transfer, relit, sun, irradiance, spread):
    """[(final name, thunk giving the flat RGBA float32 values, is a colour)]: the
    transfer and sun per element spread to the items (``spread``), the colours as
    given (already per colour item)."""
    values = [(RELIT, lambda: _relit_rgba(relit), True)]
    if irradiance is not None:
        values.append((IRRADIANCE, lambda: _relit_rgba(irradiance), True))
    for k, name in enumerate(transfer_names(transfer.shape[1])):
        values.append((name, lambda k=k: _rgba(spread(np.asarray(transfer[:, 4 * k:4 * k + 4],
                                                                 dtype=np.float32))), False))
    if sun is not None:
        vis, normals = sun
        values.append((SUN, lambda: _rgba(spread(np.asarray(vis, dtype=np.float32))), False))
        if normals is not None:
            values.append((SUN_NORMAL, lambda: _rgba(spread(np.asarray(normals, dtype=np.float32))), False))
    return values


def stage_bake(mesh, transfer, relit, sun=None, irradiance=None, domain='POINT', placement=None):
    """Write a bake's attributes under staging names (an evaluated bake: on a new
    store mesh, plus the base-level colours on the mesh); nothing the user, a
    relight or a render reads changes.  ``transfer`` and ``sun`` have one row per
    element of ``placement`` (default: per vertex), ``relit`` and ``irradiance``
    one per item of ``domain`` (check_writable).  Any failure on the way (memory,
    Ctrl-C) removes what was staged and re-raises, so the mesh is as it was.
    Returns a Staged."""
    placement = _placement_of(mesh, placement)
    check_writable(mesh, transfer, relit, sun, irradiance, domain, placement)
    state = _color_state(mesh)
    _remove_staging(mesh)                   # leftovers of a crash, if any
    _remove_staged_stores(mesh.name)
    values = _bake_values(transfer, relit, sun, irradiance, placement.to_items)
    colour_domain = domain
    pairs = []
    store = None
    try:
        if placement.evaluated is None:
            target, domain = mesh, placement.domain
        else:
            from . import evaluated
            target, domain = evaluated.new_store_mesh(mesh.name, placement.items), 'POINT'
            colour_domain = 'POINT'
            store = target
            store[_STAGED_FOR] = mesh.name
            base = np.asarray(placement.evaluated["base_map"], dtype=np.int64)
            values_here = [(RELIT, lambda: _relit_rgba(np.asarray(relit)[base])),
                           (BASE_ITEM, lambda: base.astype(np.int32))]
            for final, data in values_here:
                tmp = _staging_name(final)
                kind = 'INT' if final == BASE_ITEM else 'FLOAT_COLOR'
                attr = mesh.attributes.new(tmp, kind, 'POINT')
                pairs.append((tmp, final))
                attr.data.foreach_set("value" if kind == 'INT' else "color", data())
        for final, data, colour in values:
            tmp = final if store is not None else _staging_name(final)
            attr = target.color_attributes.new(tmp, 'FLOAT_COLOR', colour_domain if colour else domain)
            if store is None:
                pairs.append((tmp, final))
            attr.data.foreach_set("color", data())
    except BaseException:
        _remove_staging(mesh)
        if store is not None:
            import bpy
            bpy.data.meshes.remove(store)
        _set_color_state(mesh, *state)
        raise
    _set_color_state(mesh, *state)   # creating an attribute can steal the active colour
    return Staged(mesh.name, pairs, int(transfer.shape[1]), state, placement, store)


def discard_staged(mesh, staged=None):
    """Remove a staged bake (or any staging leftovers): the mesh is as before."""
    state = _color_state(mesh)
    _remove_staging(mesh)
    _remove_staged_stores(mesh.name)
    _set_color_state(mesh, *state)


def _remove_prt_attributes(mesh):
    for name in [a.name for a in mesh.attributes]:
        if name.startswith(TRANSFER_PREFIX) or name in (RELIT, IRRADIANCE, SUN, SUN_NORMAL, BASE_ITEM):
            mesh.attributes.remove(mesh.attributes[name])


def _drop_store(mesh):
    """Forget the mesh's evaluated-bake store, its object and its modifier."""
    old = mesh.get(STORE_KEY)
    if old is None:
        return
    from . import evaluated
    del mesh[STORE_KEY]
    for obj in evaluated.objects_of(mesh):
        evaluated.unlink(obj)
    evaluated.remove_store(old)


def finish_bake(mesh, staged, meta):
    """Swap a staged bake in: remove every old PRT attribute, rename the staged
    ones, link an evaluated bake's store, write the metadata.  No new data is
    written here, only removals, renames and links, so it does not run out of
    memory half-way."""
    old = read_meta(mesh) if is_baked(mesh) else None
    if old is not None:
        active, render = old.get("original_active", ""), old.get("original_render", "")
    else:
        active, render = staged.state
    state = staged.state
    placement = staged.placement or Placement('POINT', None, len(mesh.vertices))
    _remove_prt_attributes(mesh)
    for tmp, final in staged.pairs:
        mesh.attributes[tmp].name = final
    extra = {"domain": placement.domain}
    if staged.store is not None:
        from . import evaluated
        del staged.store[_STAGED_FOR]
        old_store = mesh.get(STORE_KEY)
        mesh[STORE_KEY] = staged.store
        if placement.obj is not None:
            evaluated.link(placement.obj, staged.store, placement.domain, RENDERED)
        if old_store is not None and old_store != staged.store:
            evaluated.remove_mesh(old_store)        # no user left once the link moved on
        extra.update(store=EVALUATED, items=placement.items,
                     evaluated_signature=list(placement.evaluated["signature"]))
    else:
        _drop_store(mesh)
        if placement.domain == 'POINT':
            extra = {}              # a per-vertex bake's metadata, as every version wrote it
    meta = {k: v for k, v in meta.items() if k not in ("domain", "store", "items", "evaluated_signature")}
    meta = dict(meta, format_version=placement.format_version, num_coeffs=int(staged.num_coeffs),
                fingerprint=topology_fingerprint(mesh), original_active=active,
                original_render=render, **extra)
    _write_meta(mesh, meta)
    _set_color_state(mesh, *state)
    mesh.update()


def _write_relit_attr(mesh, relit, irradiance=None, domain='POINT', meta=None, rgba=False):
    """Write prt_relit (and prt_irradiance) in ``domain``: both buffers are made before
    either attribute is touched; an irradiance left from an earlier write that is not renewed
    is removed.  An evaluated bake's go to its store (POINT), its base-level colours here."""
    where, _ = _where(mesh, meta)
    if where is not mesh:
        domain = 'POINT'
    size = {(domain_count(mesh, domain) * 4,)}
    if rgba and (where is not mesh or {np.shape(relit), np.shape(irradiance)} != size):
        raise StorageError(f"Mesh '{mesh.name}': relit RGBA buffers of the wrong size; nothing was written")
    buffers = [(RELIT, relit if rgba else _relit_rgba(relit))]
    if irradiance is not None:
        buffers.append((IRRADIANCE, irradiance if rgba else _relit_rgba(irradiance)))
    ca = where.color_attributes
    attrs = [ca.get(name) for name, _ in buffers]       # all there: no active colour can move
    if all(a is not None and a.data_type == 'FLOAT_COLOR' and a.domain == domain for a in attrs) \
            and (irradiance is not None or IRRADIANCE not in ca) and where is mesh:
        for attr, (_, rgba) in zip(attrs, buffers):
            attr.data.foreach_set("color", rgba)
        return
    state = _color_state(mesh)
    for name, rgba in buffers:
        _float_color(where, name, domain).data.foreach_set("color", rgba)
    if irradiance is None and IRRADIANCE in where.color_attributes:
        where.color_attributes.remove(where.color_attributes[IRRADIANCE])
    if where is not mesh:
        base = mesh.attributes.get(BASE_ITEM)
        if base is not None and len(base.data) == len(mesh.vertices):
            idx = np.empty(len(base.data), dtype=np.int32)
            base.data.foreach_get("value", idx)
            if len(idx) and 0 <= idx.min() and idx.max() < len(relit):
                _float_color(mesh, RELIT).data.foreach_set("color", _relit_rgba(np.asarray(relit)[idx]))
        where.update()
    _set_color_state(mesh, *state)   # creating an attribute can steal the active colour


def _read_colors(mesh, meta, names, what):
    """Flat float32 RGBA rows (D, 4) of each colour attribute ``names`` of a baked mesh."""
    where, domain = _where(mesh, meta)
    count = domain_count(where, domain)
    out = []
    for name in names:
        attr = where.color_attributes.get(name)
        if attr is None or attr.domain != domain or attr.data_type != 'FLOAT_COLOR' \
                or len(attr.data) != count:
            raise StorageError(f"Mesh '{mesh.name}': {what} attribute '{name}' is missing; re-bake")
        buf = np.empty(count * 4, dtype=np.float32)
        attr.data.foreach_get("color", buf)
        out.append(buf.reshape(count, 4))
    return out


def read_transfer(mesh, meta=None):
    """(transfer (D, n) float32 per stored item, meta (given: the mesh's, if read)).
    StorageError when missing or stale."""
    meta = read_meta(mesh) if meta is None else meta
    if meta is None:
        raise StorageError(f"Mesh '{mesh.name}' has no PRT bake; bake it first")
    if meta.get("format_version") not in READABLE_VERSIONS:
        raise StorageError(f"Mesh '{mesh.name}': PRT data of format {meta.get('format_version')} "
                           f"is not readable by this version ({FORMAT_CORNERS}); re-bake")
    if meta.get("fingerprint") != topology_fingerprint(mesh):
        raise StorageError(f"Mesh '{mesh.name}' changed topology since it was baked; re-bake it")
    n = int(meta["num_coeffs"])
    blocks = _read_colors(mesh, meta, transfer_names(n), "transfer")
    return np.concatenate(blocks, axis=1)[:, :n], meta


def _write_sun_attrs(mesh, visibility, normals=None):
    where, domain = _where(mesh)
    state = _color_state(mesh)
    vis = np.asarray(visibility, dtype=np.float32)
    _float_color(where, SUN, domain).data.foreach_set("color", _rgba(vis))
    if normals is not None:
        _float_color(where, SUN_NORMAL, domain).data.foreach_set(
            "color", _rgba(np.asarray(normals, dtype=np.float32)))
    _set_color_state(mesh, *state)


def read_sun(mesh, count, meta=None):
    """(visibility (D, count) float32, world normals (D, 3) float32) of a
    sun-aware bake, per stored item; StorageError when the attributes are missing."""
    vis, normals = _read_colors(mesh, meta, (SUN, SUN_NORMAL), "sun")
    return vis[:, :int(count)], normals[:, :3]


def write_sun(mesh, visibility, normals=None):
    """Replace the stored sun visibility (D, S<=4) (a relight that re-cast the
    sun rays); the mesh must already be baked with suns."""
    normals = read_sun(mesh, 0)[1] if normals is None else normals
    check_sun(mesh, (visibility, normals))
    _write_sun_attrs(mesh, visibility, normals)
    _where(mesh)[0].update()
    mesh.update()


def write_relit(mesh, relit, irradiance=None, domain='POINT', placement=None, meta=None, checked=False):
    """Write relit colours (one per item of ``domain``) into prt_relit and the
    irradiance (the same shape) into prt_irradiance; the mesh must already be
    baked.  With the ``placement`` of an evaluated bake (a skipped re-bake), a
    deleted "PRT Lighting" modifier is put back.  ``meta``: the mesh's, if read;
    ``checked``: these values were checked (a relight checks all before any write),
    both may be flat RGBA float32 buffers then (alpha 1; a mesh baked on itself)."""
    meta = read_meta(mesh) if meta is None else meta
    if not checked:
        check_colors(mesh, relit, irradiance, domain, stored_items(mesh, meta) if (meta or {}).get("store") else None)
    _write_relit_attr(mesh, relit, irradiance, domain, meta, rgba=checked and np.ndim(relit) == 1)
    if placement is not None and placement.evaluated is not None and placement.obj is not None:
        from . import evaluated
        evaluated.link(placement.obj, _where(mesh, meta)[0], placement.domain, RENDERED)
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
    """Remove exactly what bake and relight added (an evaluated bake's store and
    modifier too), restoring the active colours."""
    meta = read_meta(mesh) if is_baked(mesh) else None
    _remove_prt_attributes(mesh)
    _remove_staging(mesh)
    _drop_store(mesh)
    if meta is not None:
        _set_color_state(mesh, meta.get("original_active", ""), meta.get("original_render", ""))
        del mesh[META_KEY]
    mesh.update()
