"""What a bake's elements are for one object, and where their results are stored.

Three cases (docs/meshes.md):

* **POINT on the mesh** (smooth meshes, as always): one element per vertex of the
  mesh, stored per vertex.
* **CORNER on the mesh** (flat faces, sharp edges, custom split normals, Smooth by
  Angle): one element per distinct (vertex, corner normal) pair
  (``core.corners``), stored per face corner.
* **Evaluated** (modifiers that change the topology: Subdivision Surface,
  Multiresolution, Mirror, Array, Solidify, Bevel, Geometry Nodes, ...): the
  elements of the *evaluated* mesh (POINT or CORNER as above), stored per
  evaluated item on a hidden store mesh that the object's "PRT Lighting"
  Geometry Nodes modifier copies onto the evaluated mesh
  (``blender/evaluated.py``).

``read_corners(mesh)`` reads what the CORNER decision needs; ``placement_for``
turns a layout into the ``storage.Placement`` the writes use; ``element_albedo``
gives the albedo per bake element, ``stored_colors`` and ``item_colors`` the
colours a bake and a relight store (``prt_relit`` and ``prt_irradiance``, with
blender/materials.Albedo); ``check_evaluated`` refuses an evaluated bake whose
modifier stack now gives another topology.
"""
import numpy as np

from ..core import corners
from . import materials, storage, topology
from .evaluated import MODIFIER


def read_corners(mesh):
    """(corner vertices (C,), corner normals (C, 3) float32, loop-triangle corners (T, 3)),
    or None where every corner normal is its vertex's (``normals_domain`` POINT).
    Blender 4.1+ and 5.x both have ``Mesh.corner_normals`` and ``normals_domain``."""
    if getattr(mesh, "normals_domain", 'POINT') == 'POINT' or not len(mesh.loops):
        return None
    nl = len(mesh.loops)
    cv = topology.corner_vertices(mesh)
    cn = np.empty(nl * 3, dtype=np.float32)
    mesh.corner_normals.foreach_get("vector", cn)
    tris = mesh.loop_triangles
    tl = np.empty(len(tris) * 3, dtype=np.int32)
    if len(tris):
        tris.foreach_get("loops", tl)
    return cv.astype(np.int64), cn.reshape(nl, 3), tl.reshape(-1, 3).astype(np.int64)


def mesh_layout(vertex_normals, triangles, corner_data):
    """The core.corners.Layout of a mesh from its vertex normals (V, 3), loop
    triangles as vertex ids and ``read_corners``' result."""
    if corner_data is None:
        return corners.point_layout(len(vertex_normals), vertex_normals, triangles)
    cv, cn, tl = corner_data
    return corners.element_layout(cv, cn, vertex_normals, tl, triangles)


def placement_for(layout, obj=None, evaluated=None):
    """The storage.Placement of a layout: per vertex or per corner of the mesh, or
    (``evaluated``: the signature and base map of the evaluated mesh) on the store
    mesh of an evaluated bake of ``obj``."""
    return storage.Placement(layout.domain, None if layout.per_vertex else layout.of_item,
                             layout.items, evaluated=evaluated, obj=obj)


def render_differences(obj):
    """Modifiers of ``obj`` that render with other settings than the viewport shows,
    as phrases ("'Subdivision' renders at level 2, the viewport shows 1")."""
    out = []
    for mod in obj.modifiers:
        if mod.name == MODIFIER:
            continue
        if bool(mod.show_viewport) != bool(mod.show_render):
            out.append(f"'{mod.name}' is {'on' if mod.show_render else 'off'} in renders and "
                       f"{'on' if mod.show_viewport else 'off'} in the viewport")
        elif mod.show_render and hasattr(mod, "render_levels") and hasattr(mod, "levels") \
                and mod.render_levels != mod.levels:
            out.append(f"'{mod.name}' renders at level {mod.render_levels}, the viewport shows {mod.levels}")
    return out


def per_vertex(target, normals, albedo):
    """A target's per-element normals and albedo (E, 3) as one per vertex of its mesh
    (the bounce's sources read surfaces per vertex): a CORNER layout's elements at a
    vertex averaged (the normal renormalised)."""
    layout = target.layout
    if layout.per_vertex:
        return normals, albedo
    count = np.bincount(layout.vertex, minlength=target.mesh_vertex_count).astype(np.float64)[:, None]
    out = []
    for values in (normals, np.broadcast_to(albedo, (layout.elements, 3))):
        acc = np.zeros((target.mesh_vertex_count, 3))
        np.add.at(acc, layout.vertex, values)
        out.append(acc / np.maximum(count, 1.0))
    n = out[0]
    length = np.sqrt((n * n).sum(axis=1))[:, None]
    out[0] = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    return out[0], out[1]


def report_entry(obj, target):
    """What a bake report says about where an object's results went, and what the
    user should know about it (``mesh_warnings``)."""
    placement = target.placement
    entry = {"vertices": int(target.mesh_vertex_count), "domain": placement.domain,
             "elements": int(target.vertex_count)}
    if placement.domain != 'POINT' or placement.evaluated is not None:
        entry["items"] = int(placement.items)
    if placement.evaluated is not None:
        entry["store"] = storage.EVALUATED
    if target.contact_count:
        entry["elements_in_contact"] = int(target.contact_count)
    differ = render_differences(getattr(obj, "original", None) or obj)
    if differ:
        shows = ("the base-level colours the modifiers interpolate" if placement.evaluated is not None
                 else "the colours the modifiers interpolate")
        entry["mesh_warnings"] = [
            f"'{obj.name}': {'; '.join(differ)}. The bake follows the viewport, so a render shows "
            f"{shows} where its mesh differs: set the render settings equal to the viewport's "
            f"before baking to bake exactly what renders"]
    return entry


# --- albedo ---------------------------------------------------------------------------

def _items_albedo(obj, mesh, domain):
    """Albedo (D, 3) per item of ``mesh`` (the original or the evaluated one)."""
    if domain == 'CORNER':
        return materials.corner_albedo(obj, mesh)
    return materials.vertex_albedo(obj, mesh)


def element_albedo(obj, target):
    """(albedo per bake element (E, 3), notes): each element averages its items
    (a POINT element is a vertex: the faces around it, as before; a CORNER element
    the faces of its corners)."""
    layout = target.layout
    mesh = target.evaluated_mesh()
    mesh = obj.data if mesh is None else mesh
    if storage.domain_count(mesh, layout.domain) != layout.items:
        raise storage.StorageError(f"'{obj.name}' changed while it was being baked; bake it again")
    values, notes = _items_albedo(obj, mesh, layout.domain)
    if layout.per_vertex:
        return values, notes
    return layout.mean_over_items(np.broadcast_to(values, (layout.items, 3))), notes


def albedo_mesh(obj, meta=None, depsgraph=None):
    """The mesh whose items a baked object stores: its own, or its evaluated mesh
    (an evaluated bake)."""
    meta = storage.read_meta(obj.data) if meta is None else meta
    if (meta or {}).get("store") == storage.EVALUATED:
        return _evaluated_mesh(obj, depsgraph)
    return obj.data


def colors(albedo, irradiance, domain, evaluated):
    """(relit, irradiance, domain) to store, from the irradiance per stored item of
    ``domain`` and the materials.Albedo of the mesh: Albedo.apply on the mesh (per
    corner where the albedo differs within a vertex); on an evaluated bake's store
    the items as baked (each evaluated vertex its corners' mean)."""
    if not evaluated:
        return albedo.apply(irradiance, domain)
    irr = np.asarray(irradiance)
    values = albedo.corner if domain == 'CORNER' else albedo.point
    return irr * values.astype(irr.dtype, copy=False), irr, domain


def stored_colors(obj, placement, irradiance):
    """((relit, irradiance, domain), albedo warnings) of a bake: ``irradiance`` per
    bake element, spread to the placement's items."""
    mesh = obj.data if placement.evaluated is None else _evaluated_mesh(obj)
    albedo = materials.mesh_albedo(obj, mesh)
    return colors(albedo, placement.to_items(irradiance), placement.domain,
                  placement.evaluated is not None), albedo.warnings


def item_colors(obj, meta, irradiance, albedo=None):
    """((relit, irradiance, domain), albedo warnings) of a relight: ``irradiance`` per
    stored item; ``albedo`` the materials.Albedo of albedo_mesh (read when None)."""
    albedo = materials.mesh_albedo(obj, albedo_mesh(obj, meta)) if albedo is None else albedo
    return colors(albedo, irradiance, meta.get("domain", 'POINT'),
                  meta.get("store") == storage.EVALUATED), albedo.warnings


def describe_store(obj, meta):
    """(a line for the Object Data panel, its icon) saying where the bake lives and
    whether it still fits, or None for a per-vertex bake on the mesh."""
    if meta.get("store") == storage.EVALUATED:
        try:
            check_evaluated(obj, meta)
        except storage.StorageError:
            return ("Modifiers or mesh changed since the bake: re-bake", 'ERROR')
        per = "corner" if meta.get("domain") == 'CORNER' else "vertex"
        return (f"On the evaluated mesh: {meta.get('items', 0):,} values, one per {per} "
                f"(modifier '{MODIFIER}')", 'MODIFIER')
    if meta.get("domain") == 'CORNER':
        return (f"Per face corner ({len(obj.data.loops):,} values): flat or sharp shading", 'MESH_DATA')
    return None


# --- evaluated bakes ------------------------------------------------------------------

def evaluated_mesh(obj, depsgraph=None):
    """The mesh obj's modifiers give now (the viewport's evaluated mesh)."""
    return _evaluated_mesh(obj, depsgraph)


def _evaluated_mesh(obj, depsgraph=None):
    import bpy
    depsgraph = depsgraph if depsgraph is not None else bpy.context.evaluated_depsgraph_get()
    return obj.evaluated_get(depsgraph).data


def check_evaluated(obj, meta, depsgraph=None):
    """StorageError when an evaluated bake no longer matches what the modifiers give
    (a modifier or the mesh was edited since): its items would land on the wrong
    places, so it must be re-baked."""
    if meta is None or meta.get("store") != storage.EVALUATED:
        return
    sig = list(topology.topology_signature(_evaluated_mesh(obj, depsgraph)))
    if sig != list(meta.get("evaluated_signature") or []):
        raise storage.StorageError(
            f"'{obj.name}': its modifiers now give another mesh than the one baked "
            f"(a modifier or the mesh was edited since); re-bake it")


def base_map(base_positions, evaluated_positions, items_of_vertex):
    """For each vertex of the original mesh, one stored item of the evaluated mesh
    at its nearest evaluated vertex (the fallback colours the modifier stack
    interpolates where the store does not fit, e.g. a render at another
    Subdivision level); ``items_of_vertex`` (V_eval,) one item per evaluated vertex."""
    from mathutils.kdtree import KDTree
    ev = np.asarray(evaluated_positions, dtype=np.float64)
    tree = KDTree(len(ev))
    for i, p in enumerate(ev.tolist()):
        tree.insert(p, i)
    tree.balance()
    nearest = np.array([tree.find(p)[1] for p in np.asarray(base_positions, dtype=np.float64).tolist()],
                       dtype=np.int64)
    return np.asarray(items_of_vertex, dtype=np.int64)[nearest]
