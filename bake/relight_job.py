"""Relighting baked meshes from their stored transfer (the Relight operator, the
CLI's relight, live relight), in one pass over the scene: each object's bake
is loaded once (``load_objects``: the metadata decoded once while it is unchanged,
stored_meta.read_meta_shared; the transfer kept in memory, checked against the bake id
and the corner signature), the lighting and the suns read once and shared, the
products of the small objects made as one (``STACK_ROWS``), and each object's
colours checked, then written in one call (relight_loaded).  An object whose
bake no longer fits it is skipped and named (bake/stale.py), the others are
relit.  SunRelight is the suns' part.  Not to be confused with core/relight.py
(the numerics) or operators/relight.py (the operator)."""
import time

import numpy as np

from ..core import interreflection
from ..core import relight as core_relight
from ..core import sun as core_sun
from ..blender import cache, geometry, materials, rays, storage, stored_meta, targets, topology, world
from . import blas_threads, lightmap_relight
from . import stale as stale_bakes
from . import suns as sun_shadows
from .errors import BakeInputError
from .results import jsonable, report_warnings


# --- the transfer kept in memory between relights --------------------------------

#: Bytes of transfer kept at most (oldest entries dropped first).
TRANSFER_CACHE_BYTES = 1 << 30


class Baked:
    """What a relight keeps of one baked mesh: the transfer as stored (float32,
    read-only), the bake id and corner signature it was read under, and, while
    the suns stay where they were, the sun weights (S, V) and the key they were
    made under."""
    __slots__ = ("bake_id", "signature", "transfer", "sun_key", "sun_weights", "bound")

    def __init__(self, bake_id, signature, transfer):
        self.bake_id, self.signature, self.transfer = bake_id, signature, transfer
        self.sun_key = self.sun_weights = self.bound = None


#: mesh pointer -> Baked; see load.
_TRANSFER_CACHE = cache.Cache("relight transfers", max_bytes=TRANSFER_CACHE_BYTES)


def remember_transfer(mesh, bake_id, transfer_values):
    t32 = np.array(transfer_values, dtype=np.float32)
    t32.setflags(write=False)
    _TRANSFER_CACHE.put(mesh.as_pointer(), Baked(bake_id, topology.corner_signature(mesh), t32),
                        size=t32.nbytes)


def load(obj, depsgraph=None, signature=None):
    """(Baked, meta, cache hit) of a baked object; stale.NeedsRebake when its bake
    no longer fits it (bake/stale.py says why, in an artist's words).  ``signature``:
    its mesh's topology.corner_signature, if made (load_objects makes all at once).

    The metadata is decoded once while its stored string is unchanged, the
    transfer read from the mesh once (storage.read_transfer, which checks the
    topology fingerprint) and then kept in memory, keyed by the mesh's pointer;
    an entry is used only while the mesh's metadata carries the same ``bake_id``
    (every bake writes a new one, undo restores the old one) and its corner
    signature (counts, corner vertices) is unchanged, so any topology edit makes
    the next relight do the full check.  An evaluated bake is checked against
    what the modifiers give now, a bake of the mesh itself against modifiers that
    now change the mesh."""
    mesh = obj.data
    try:
        meta = stored_meta.read_meta_shared(mesh)
    except storage.StorageError as exc:
        raise stale_bakes.NeedsRebake(obj.name, "its PRT data is unreadable") from exc
    if meta is None:
        raise storage.StorageError(f"Mesh '{mesh.name}' has no PRT bake; bake it first")
    if isinstance(obj, _MeshOnly):
        pass                            # a mesh alone: no modifiers to check against
    elif meta.get("store") == storage.EVALUATED:
        try:
            targets.check_evaluated(obj, meta, depsgraph)
        except storage.StorageError as exc:
            raise stale_bakes.NeedsRebake(obj.name, stale_bakes.MODIFIERS_CHANGED) from exc
    elif len(obj.modifiers):
        stale_bakes.check_modifiers(obj, meta, depsgraph)
    signature = topology.corner_signature(mesh) if signature is None else signature
    entry = _TRANSFER_CACHE.get(mesh.as_pointer())
    bake_id = meta.get("bake_id")
    if (entry is not None and bake_id is not None and entry.bake_id == bake_id
            and entry.signature == signature and meta.get("format_version") in storage.READABLE_VERSIONS):
        return entry, meta, True
    if meta.get("fingerprint") != topology.topology_fingerprint(mesh):
        raise stale_bakes.NeedsRebake(obj.name, stale_bakes.EDITED)
    try:
        t, _ = storage.read_transfer(mesh, meta)
    except storage.StorageError as exc:
        raise stale_bakes.NeedsRebake(obj.name, f"its PRT data cannot be used ({exc})") from exc
    t32 = np.array(t, dtype=np.float32)
    t32.setflags(write=False)
    entry = Baked(bake_id, signature, t32)
    if bake_id is not None:
        _TRANSFER_CACHE.put(mesh.as_pointer(), entry, size=t32.nbytes)
    return entry, meta, False


def cached_transfer(mesh, obj=None):
    """(transfer (V, n) float32 read-only, meta, cache hit) of a baked mesh (load);
    StorageError (stale.NeedsRebake) when its bake no longer fits it."""
    if obj is None:
        obj = _MeshOnly(mesh)
    entry, meta, hit = load(obj)
    return entry.transfer, meta, hit


class _MeshOnly:
    """A mesh seen as an object without modifiers (cached_transfer without obj)."""
    modifiers = ()

    def __init__(self, mesh):
        self.data, self.name = mesh, mesh.name


class Loaded:
    """The baked objects a relight works on: ``entries`` [(obj, Baked, meta)], the
    lightmaps ``maps`` [(obj, lightmap_relight.Entry)], the ``stale`` ones
    [(name, reason)] it skips, and the transfer cache ``hits``."""

    def __init__(self):
        self.entries, self.maps, self.stale, self.hits = [], [], [], 0

    @property
    def order(self):
        return max([_order(meta, b.transfer) for _, b, meta in self.entries] +
                   [int(found.meta["order"]) for _, found in self.maps])

    def skip(self, obj, meta, exc):
        reason = exc.reason if isinstance(exc, stale_bakes.NeedsRebake) else str(exc)
        self.stale.append((obj.name, reason))
        stale_bakes.flag(obj, meta, reason)


def load_objects(objects, depsgraph=None, fresh_albedo=True, maps=True):
    """Loaded: every baked mesh object of ``objects``, each loaded once (load), and
    with ``maps`` every lightmap-baked one (load_maps)."""
    out = Loaded()
    baked = [obj for obj in objects if obj.type == 'MESH' and storage.is_baked(obj.data)]
    for obj, signature in zip(baked, topology.corner_signatures([obj.data for obj in baked])):
        try:
            entry, meta, hit = load(obj, depsgraph, signature)
        except storage.StorageError as exc:
            try:
                meta = stored_meta.read_meta_shared(obj.data)
            except storage.StorageError:
                meta = None
            out.skip(obj, meta, exc)
            continue
        out.hits += hit
        out.entries.append((obj, entry, meta))
    if maps:
        load_maps(out, objects, depsgraph, fresh_albedo)
    return out


def load_maps(loaded, objects, depsgraph=None, fresh_albedo=True):
    """Add the lightmap-baked objects of ``objects`` to ``loaded`` (a Loaded); one
    whose UVs or faces changed is skipped as stale."""
    for obj in lightmap_relight.baked(objects):
        try:
            loaded.maps.append((obj, lightmap_relight.entry(obj, depsgraph, fresh_albedo)))
        except stale_bakes.NeedsRebake as exc:      # the panel shows it (stale.lightmap_reason_for)
            loaded.stale.append((obj.name, exc.reason))
            stale_bakes.flag_lightmap(obj, exc.reason)
            continue
        stale_bakes.unflag_lightmap(obj)


# --- relighting ---------------------------------------------------------------------

def stored_channels(meta):
    """Colour channels of a stored transfer: 3 for a coloured interreflected bake."""
    return int(meta.get("channels", 1) or 1)


def _order(meta, t):
    return int(meta.get("order") or np.sqrt(t.shape[1] // stored_channels(meta)))


def relight_stored(transfer, meta, lighting, albedo):
    """Relit colours (V, 3) float32 of a stored transfer, whatever its channels."""
    return interreflection.relight(transfer, lighting, albedo, stored_channels(meta))


#: Objects of at most this many stored items share one matrix product per relight
#: (their transfers, and sun weights, stacked once and kept: _stacked).
STACK_ROWS = 1 << 16
#: The last stacks made: key (the members' arrays) -> (matrix, row offsets, bound, members).
_STACKS = cache.Cache("relight stacks", max_entries=4, max_bytes=TRANSFER_CACHE_BYTES // 4)


class _Work:
    """One object's part of a relight pass."""
    __slots__ = ("obj", "baked", "meta", "lighting", "weights", "powers", "sun_entry", "irradiance",
                 "albedo", "rgba", "clamped")

    def __init__(self, obj, baked, meta):
        self.obj, self.baked, self.meta = obj, baked, meta
        self.weights = self.powers = self.sun_entry = self.irradiance = self.albedo = self.rgba = None
        self.clamped = 0


def _stacked(works):
    """(matrix (sum V, n + S) float32, row offsets, bound) of the works' transfers and
    sun weights side by side, made once while the same arrays are in use; a single
    work without suns is its own transfer (no copy).  ``bound``: the largest row sum
    of |matrix|, so that no product with a lighting of largest value L exceeds
    bound x L (kept with it: the relight's overflow check without a pass over the
    colours)."""
    if len(works) == 1 and (works[0].weights is None or len(works[0].baked.transfer) > STACK_ROWS):
        baked = works[0].baked          # alone: its transfer as it is (the suns added after)
        if baked.bound is None:
            baked.bound = _row_bound(baked.transfer)
        return baked.transfer, np.array([0, len(baked.transfer)]), baked.bound
    key = tuple((id(w.baked.transfer), id(w.weights)) for w in works)
    found = _STACKS.get(key)
    if found is not None:
        return found[0], found[1], found[2]
    n = works[0].baked.transfer.shape[1]
    s = 0 if works[0].weights is None else works[0].weights.shape[0]
    rows = np.cumsum([0] + [w.baked.transfer.shape[0] for w in works])
    matrix = np.empty((int(rows[-1]), n + s), dtype=np.float32)
    for w, a, b in zip(works, rows[:-1], rows[1:]):
        matrix[a:b, :n] = w.baked.transfer
        if s:
            matrix[a:b, n:] = w.weights.T
    bound = _row_bound(matrix)
    members = [(w.baked.transfer, w.weights) for w in works]      # keeps the ids unique
    _STACKS.put(key, (matrix, rows, bound, members), size=matrix.nbytes)
    return matrix, rows, bound


def _row_bound(matrix, step=1 << 16):
    """The largest row sum of |matrix| (float64), a block of rows at a time."""
    top = 0.0
    for a in range(0, len(matrix), step):
        top = max(top, float(np.abs(matrix[a:a + step], dtype=np.float64).sum(axis=1).max(initial=0.0)))
    return top


class _Product:
    """One matrix product of a relight pass: its works, their row offsets, the
    irradiance in the first three columns of an RGBA buffer (N, 4) float32, and the
    bound on its values (_stacked) times the lighting's largest value."""
    __slots__ = ("members", "rows", "rgba", "bound")


def _products(works):
    """Each work's irradiance (V, 3) float32 (before clamping): T . L / pi plus its
    suns.  The plain-channel float32 ones make one product per lighting and shape
    (the small ones stacked, STACK_ROWS; a large one alone), written straight into
    an RGBA buffer; returns those _Products."""
    groups, products = {}, []
    for w in works:
        t = w.baked.transfer
        if stored_channels(w.meta) == 1 and t.dtype == np.float32 and t.shape[1] <= w.lighting.shape[0]:
            s = 0 if w.weights is None else w.weights.shape[0]
            key = (id(w.lighting), id(w.powers), t.shape[1], s) if t.shape[0] <= STACK_ROWS else id(w)
            groups.setdefault(key, []).append(w)
            continue
        w.irradiance = relight_stored(t, w.meta, w.lighting, 1.0)
        if w.weights is not None:
            w.irradiance = w.irradiance + core_sun.sun_colour(w.weights, w.powers)
    for members in groups.values():
        matrix, rows, bound = _stacked(members)
        first = members[0]
        n = first.baked.transfer.shape[1]
        lk = np.asarray(first.lighting, dtype=np.float64)[:n] / np.pi
        suns = None if first.weights is None else np.asarray(first.powers, dtype=np.float64).reshape(-1, 3) / np.pi
        apart = suns is not None and matrix.shape[1] == n       # a large one: its suns added after
        if suns is not None and not apart:
            lk = np.vstack([lk, suns])
        p = _Product()
        p.members, p.rows = members, rows
        p.rgba = np.empty((len(matrix), 4), dtype=np.float32)
        np.matmul(matrix, lk.astype(np.float32), out=p.rgba[:, :3])
        p.bound = bound * float(np.abs(lk).max(initial=0.0))
        if apart:                       # sum_s P_s w_s / pi, in place (core.sun.sun_colour)
            for c in range(3):
                for k in range(len(suns)):
                    p.rgba[:, c] += first.weights[k] * np.float32(suns[k, c])
            p.bound += float(np.abs(suns).sum(axis=0).max(initial=0.0))   # weights are in [0, 1]
        for w, a, b in zip(members, rows[:-1], rows[1:]):
            w.irradiance = p.rgba[a:b, :3]
        products.append(p)
    return products


def _uniform(w):
    """Whether a work's colours are its irradiance times one colour, on its own mesh."""
    return w.albedo.corner_vert is None and len(w.albedo.point) and w.meta.get("store") != storage.EVALUATED


def _product_colours(p):
    """The RGBA buffers (relit, irradiance) of the works of one product whose albedo
    is one colour each, made for all of them at once in the product's own buffer
    (clamped at 0; checked finite and within float32: by the product's bound where
    that proves it, else value by value): each work's ``rgba`` two flat views, its
    ``clamped`` count."""
    members, rows, irr = p.members, p.rows, p.rgba
    counts = np.zeros(len(members), dtype=np.int64)
    rgb = irr[:, :3]
    if len(rgb) and rgb.min() < 0:      # ringing somewhere: count it per object, clamp
        counts = np.add.reduceat((rgb < 0).sum(axis=1), rows[:-1])
        np.maximum(rgb, 0.0, out=rgb)
    irr[:, 3] = 1.0
    colours = np.array([w.albedo.point[0] for w in members], dtype=np.float64)
    top = max(1.0, float(np.abs(colours).max(initial=0.0)))
    if np.all(colours == 1.0):
        relit = irr                     # white: the same colours
    else:
        relit = irr.copy()
        if len(members) == 1:
            relit[:, :3] *= colours[0].astype(np.float32)
        else:
            relit[:, :3] *= np.repeat(colours.astype(np.float32), np.diff(rows), axis=0)
    # Finite transfer and lighting give finite products no larger than the bound.
    if not (np.isfinite(p.bound) and p.bound * top < 0.5 * np.finfo(np.float32).max):
        for values in (relit, irr):
            _check_rgba(values, [w.obj.data.name for w in members], rows[:-1])
    for w, a, b, c in zip(members, rows[:-1], rows[1:], counts):
        w.rgba = (relit[a:b].ravel(), irr[a:b].ravel())
        w.clamped = int(c)


def _check_rgba(values, names, starts):
    """StorageError unless the RGBA rows (N, 4) are finite and within float32's
    range (what colour attributes hold); the rows from ``starts[k]`` on are mesh
    ``names[k]``'s, for the message."""
    big = np.finfo(np.float32).max
    top = float(np.abs(values).max(initial=0.0))
    if np.isfinite(top) and top <= big:
        return
    bad = ~(np.abs(values) <= big).all(axis=1)
    row = int(np.flatnonzero(bad)[0]) if bad.any() else 0
    name = names[int(np.searchsorted(starts, row, side="right")) - 1]
    raise storage.StorageError(f"Mesh '{name}': the relit colours are invalid or exceed the float32 range "
                               f"({big:.3g}) of colour attributes: the world is too bright, lower its "
                               f"Strength; nothing was written")


def _albedo_reader():
    """albedo(obj, meta) -> materials.Albedo, read once per set of material slots
    where the slots give one colour everywhere (the common case: props sharing
    materials), else per object."""
    memo = {}

    def read(obj, meta):
        mesh = targets.albedo_mesh(obj, meta)
        slots = tuple(0 if s.material is None else s.material.as_pointer() for s in obj.material_slots)
        counts = (len(mesh.vertices), len(mesh.loops))
        found = memo.get(slots)
        if found is not None:
            if counts not in found[1]:
                albedo = found[0]
                found[1][counts] = materials.Albedo.uniform(albedo.point[0], *counts, albedo.notes,
                                                            albedo.warnings)
            return found[1][counts]
        albedo = materials.mesh_albedo(obj, mesh)
        if albedo.corner_vert is None and len(albedo.point):     # uniform: the slots alone decide it
            memo[slots] = (albedo, {counts: albedo})
        return albedo
    return read


def relight_objects(scene, objects, dering='AUTO', albedo_of=None):
    """Relight baked objects from their stored transfer and the current world.

    Every object whose bake still fits it is relit, each checked before any is
    written; the others keep their colours and are named in the report ("stale",
    and a warning).  BakeInputError when no object could be relit.  Returns a
    report dict."""
    return relight_loaded(scene, load_objects(objects), dering, albedo_of)[0]


def relight_loaded(source, loaded, dering='AUTO', albedo_of=None, fresh_albedo=True, pack=True):
    """(report, world info) of relighting ``loaded`` (load_objects) with the world
    of ``source`` (a scene, or live's stand-in for an evaluated world);
    ``albedo_of(obj, meta)``: the materials.Albedo of an object (default: read now,
    once per set of material slots with one colour); ``fresh_albedo`` and ``pack``: the
    lightmaps' (lightmap_relight.relight; live relighting passes False for both)."""
    if not loaded.entries and not loaded.maps:
        if loaded.stale:
            raise BakeInputError("Nothing was relit: " + stale_bakes.warning(loaded.stale))
        raise BakeInputError("No baked mesh among the objects: bake first")
    albedo_of = albedo_of or _albedo_reader()
    t0 = time.perf_counter()
    sun_relight = SunRelight(source, loaded.order, dering)
    # The plain lighting, unless every object is sun-aware (each uses its sun mode's).
    modes = {SunRelight.lighting_mode(meta) for _, _, meta in loaded.entries}
    lighting, info = sun_relight.world(modes.pop() if len(modes) == 1 else 'OFF')
    t_world = time.perf_counter() - t0
    t0 = time.perf_counter()
    works = []
    for obj, baked, meta in loaded.entries:
        w = _Work(obj, baked, meta)
        try:
            w.lighting, w.weights, w.powers, w.sun_entry = sun_relight.prepare(obj, baked, meta, lighting)
        except stale_bakes.NeedsRebake as exc:
            loaded.skip(obj, meta, exc)
            continue
        works.append(w)
    if not works and not loaded.maps:
        raise BakeInputError("Nothing was relit: " + stale_bakes.warning(loaded.stale))
    with blas_threads.one_thread():     # a 2-thread product waits on a busy core (blas_threads)
        stacks = _products(works)
    for w in works:
        w.albedo = albedo_of(w.obj, w.meta)
    for product in stacks:
        if all(_uniform(w) for w in product.members):
            _product_colours(product)
    out, writes = [], []
    for w in works:
        obj, meta = w.obj, w.meta
        if w.rgba is None:
            irradiance, w.clamped = core_relight.clamp_negative(w.irradiance)
            colors, _ = targets.item_colors(obj, meta, irradiance, w.albedo)
            evaluated = meta.get("store") == storage.EVALUATED
            storage.check_colors(obj.data, *colors, count=storage.stored_items(obj.data, meta)
                                 if evaluated else storage.domain_count(obj.data, colors[2]))
            writes.append((obj, colors, meta))
        else:
            writes.append((obj, None, meta))
        entry = {"name": obj.name, "vertices": len(obj.data.vertices), "items": len(w.irradiance),
                 "domain": meta.get("domain", 'POINT'), "order": meta["order"],
                 "mode": meta["mode"], "clamped_values": int(w.clamped),
                 "albedo_warnings": w.albedo.warnings}
        if w.sun_entry is not None:
            entry["suns"] = w.sun_entry
        out.append(entry)
    t_relight = time.perf_counter() - t0
    # Lightmaps (Bake to Image): every one checked, then their images written, before
    # the colour attributes below (whose checks are done).
    out += lightmap_relight.relight([o for o, _ in loaded.maps], None, sun_relight, fresh_albedo=fresh_albedo,
                                    pack=pack, found={o.name: e for o, e in loaded.maps})
    t0 = time.perf_counter()
    for w, (obj, colors, meta) in zip(works, writes):      # every object checked: now write them
        if colors is None:
            storage.write_relit(obj.data, *w.rgba, meta.get("domain", 'POINT'), meta=meta, checked=True)
        else:
            storage.write_relit(obj.data, *colors, meta=meta, checked=True)
        sun_relight.write(obj)
        stale_bakes.unflag(obj)
    t_write = time.perf_counter() - t0
    seconds = {"world": t_world, "relight": t_relight, "attribute_writes": t_write}
    for entry in out:
        if entry.get("target") != "IMAGE":
            entry["seconds"] = seconds      # one pass: the stages are the scene's
    rep = {"objects": out, "world": jsonable(info), "seconds": seconds,
           "stale": [{"name": n, "reason": r} for n, r in loaded.stale],
           "cache_hits": {"transfer": loaded.hits, "world_projection": int(bool(info.get("cache_hit")))}}
    rep["warnings"] = report_warnings(rep)
    told = stale_bakes.warning(loaded.stale)
    if told:
        rep["warnings"].append(told)
    return rep, info


class SunRelight:
    """The suns' part of a relight (adapters/suns.py "Relight policy").

    A mesh baked sun-aware is relit with the residual lighting of the current
    world (same sun mode as baked) plus its suns: from the stored visibility
    when the suns are where they were at the bake, else with the sun rays cast
    again (one BVH of the current scene for all objects, ``rays`` per vertex
    and sun as baked, the bake's seed), and the new visibility is stored.  The
    world and its suns are read once per sun mode and shared by every object;
    each object's sun weights are kept with its transfer (Baked) while its suns
    stay put."""

    def __init__(self, scene, order, dering):
        self.scene, self.order, self.dering = scene, order, dering
        self._lighting = {}
        self._suns = {}
        self._geometry = None
        self.pending = {}

    def world(self, mode):
        """(lighting, info) of the world with the suns of ``mode`` taken out, read once."""
        if mode not in self._lighting:
            self._lighting[mode] = world.world_lighting(self.scene, self.order, dering=self.dering, suns=mode)
        return self._lighting[mode]

    def suns(self, mode):
        """(suns, their key, powers (S, 3), the report's description) of ``mode``, read once."""
        if mode not in self._suns:
            current = sun_shadows.world_suns(self.world(mode)[1])
            key = tuple((tuple(float(x) for x in s.direction), float(s.radius)) for s in current)
            powers = np.array([s.power for s in current], dtype=np.float64).reshape(-1, 3)
            self._suns[mode] = (current, key, powers, sun_shadows.describe(current))
        return self._suns[mode]

    @staticmethod
    def lighting_mode(meta):
        """The sun mode whose residual lighting relights this bake ('OFF': plain)."""
        info = meta.get("sun")
        if not info or info.get("mode", "OFF") == "OFF" or stored_channels(meta) != 1:
            return 'OFF'
        return info["mode"]

    def _target(self, obj, meta):
        import bpy
        try:
            if self._geometry is None:
                # The engine the bake cast with (bit-identical sun rays), where it runs here.
                engine = rays.resolve_or_auto((meta.get("last_bake") or {}).get("ray_engine") or 'AUTO')
                self._geometry = geometry.SceneGeometry.from_depsgraph(
                    bpy.context.evaluated_depsgraph_get(), engine)
            return self._geometry.target(obj)
        except geometry.GeometryError as exc:
            raise BakeInputError(f"The suns moved since '{obj.name}' was baked, so its sun shadows must "
                                 f"be cast again, which needs the object in the scene: {exc}") from exc

    def prepare(self, obj, baked, meta, lighting):
        """(lighting to use, sun weights (S, V) or None, sun powers (S, 3) or None,
        report entry or None) of one object; stale.NeedsRebake when the suns must
        be cast again and the object's mesh no longer is the one baked."""
        mode = self.lighting_mode(meta)
        if mode == 'OFF':
            return lighting, None, None, None
        rays = int(meta["sun"].get("rays", sun_shadows.SUN_RAYS))
        lig, _ = self.world(mode)
        current, suns_key, powers, described = self.suns(mode)
        entry = {"mode": mode, "suns": described, "visibility": "none", "sun_rays_cast": 0}
        if not current:
            return lig, None, None, entry
        key = (meta.get("bake_id"), rays, suns_key)
        if baked.sun_key == key:                    # the same suns over the same bake
            entry["visibility"] = "stored"
            return lig, baked.sun_weights, powers, entry
        vis = sun_shadows.reuse_visibility(obj.data, meta, current, rays)
        normals = None
        if vis is not None:
            try:
                normals = storage.read_sun(obj.data, len(current), meta)[1].astype(np.float64)
            except storage.StorageError:
                vis = None
        if vis is None:
            t0 = time.perf_counter()
            target = self._target(obj, meta)
            spread = target.placement.to_items          # per element -> per stored item
            if target.placement.items != storage.stored_items(obj.data, meta):
                raise stale_bakes.NeedsRebake(obj.name, stale_bakes.EDITED)
            normals = spread(target.normals)
            cast = 0
            if meta.get("mode") == 'UNSHADOWED':
                vis = spread(sun_shadows.unshadowed_visibility(target, current))
            else:
                vis, cast = _generator_value(sun_shadows.cast_visibility(
                    target, current, rays, int(meta.get("seed", 0))))
                vis = spread(vis)
            storage.check_sun(obj.data, (vis, normals))
            self.pending[obj.name] = (vis, normals, sun_shadows.meta_entry(mode, rays, current, meta.get("mode")))
            entry.update(visibility="re-cast", sun_rays_cast=int(cast),
                         seconds=round(time.perf_counter() - t0, 6))
        else:
            entry["visibility"] = "stored"
        weights = core_sun.sun_weights(normals, [s.direction for s in current], vis, np.float32)
        weights.setflags(write=False)
        if obj.name in self.pending:                # re-cast: kept once written
            self.pending[obj.name] += (key, weights, baked)
        else:
            baked.sun_key, baked.sun_weights = key, weights
        return lig, weights, powers, entry

    def write(self, obj):
        if obj.name in self.pending:
            vis, normals, entry, key, weights, baked = self.pending.pop(obj.name)
            storage.write_sun(obj.data, vis, normals)
            storage.update_meta(obj.data, sun=entry)
            baked.sun_key, baked.sun_weights = key, weights


def _generator_value(gen):
    """Run a generator to its end; its return value."""
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            return stop.value
