"""The diffuse albedo of the objects' materials, per face corner and per vertex.

``mesh_albedo(obj, mesh)`` reads, for every face corner, the albedo a Cycles
DIFFUSE bake with COLOR would use there: each face takes its own material
(``material_index``, through the object's slots, whether linked to the object
or to the data); the shader behind the Material Output is a Principled BSDF
(Base Color times the diffuse closure's weight, core.microfacet) or a Diffuse
BSDF (Color).  A linked colour input is evaluated at each corner
(blender/material_nodes.py: image textures at the corner's UV, colour nodes);
where it cannot be, the albedo falls back to the input's own (unlinked) value
and a warning names the node.  ``Albedo.point`` averages the corners of each
vertex (as Cycles' POINT-domain bake averages its corners).

``vertex_albedo(obj, mesh)`` is the per-vertex part, with the notes.
"""
from dataclasses import dataclass, field

import numpy as np

from ..core import microfacet
from . import compat, material_nodes, topology


def _input(node, name, default):
    sock = node.inputs.get(name)
    if sock is None:
        return default, False
    value = sock.default_value
    return (value[:] if hasattr(value, "__len__") else value), sock.is_linked


#: Name prefix of the Mix Shader prt.use_in_material puts over the user's shader.
RELIT_MIX = "PRT Relit Mix"


def _surface_shader(tree):
    """The shader linked to the Surface of the material output Cycles would use."""
    outs = [n for n in tree.nodes if n.type == 'OUTPUT_MATERIAL']
    outs.sort(key=lambda n: (n.target not in {'ALL', 'CYCLES'}, not n.is_active_output))
    for out in outs:
        sock = out.inputs.get("Surface")
        if sock is not None and sock.is_linked:
            node = sock.links[0].from_node
            while True:
                if node.type == 'REROUTE' and node.inputs[0].is_linked:
                    node = node.inputs[0].links[0].from_node
                elif (node.type == 'MIX_SHADER' and node.name.startswith(RELIT_MIX)
                      and node.inputs[1].is_linked):
                    # prt.use_in_material's mix: the user's shader is its first input
                    node = node.inputs[1].links[0].from_node
                else:
                    return node
    return None


def _principled_weight(node):
    """(weight of the diffuse closure from the unlinked inputs, names of the linked ones)."""
    values = {}
    linked = []
    for name, key, default in (("Roughness", "roughness", 0.5), ("IOR", "ior", 1.5),
                               ("Specular IOR Level", "specular_ior_level", 0.5),
                               ("Metallic", "metallic", 0.0), ("Transmission Weight", "transmission", 0.0)):
        values[key], is_linked = _input(node, name, default)
        if is_linked:
            linked.append(name)
    return microfacet.principled_diffuse_weight(**values), linked


def principled_albedo(node):
    """Diffuse albedo of a Principled BSDF as Cycles' DIFFUSE COLOR pass sees it:
    Base Color times the diffuse closure's weight (the specular layer takes its
    share: x0.9626 at the defaults), see core.microfacet.  A linked Base Color is
    read as its unlinked value here (mesh_albedo evaluates it per corner)."""
    base, base_linked = _input(node, "Base Color", (0.8, 0.8, 0.8, 1.0))
    weight, linked = _principled_weight(node)
    linked = (["Base Color"] if base_linked else []) + linked
    note = "principled" if not linked else f"principled; linked {', '.join(linked)} read as unlinked values"
    return np.array(base[:3], dtype=np.float64) * weight, note


def _shader_input(node):
    """(the colour input that carries the albedo, its weight, the names of the
    other linked inputs, read as unlinked) of a Principled or Diffuse BSDF, or
    None for any other shader."""
    if node.type == 'BSDF_PRINCIPLED':
        weight, linked = _principled_weight(node)
        return node.inputs["Base Color"], weight, linked
    if node.type == 'BSDF_DIFFUSE':
        return node.inputs["Color"], 1.0, []
    return None


def material_albedo(material):
    """(rgb, note): the diffuse albedo a Cycles Diffuse bake with COLOR would use,
    from the unlinked values (a linked colour reads as its own value; see
    mesh_albedo for textures).

    An empty material slot renders with Cycles' default surface (a default
    Principled BSDF, Base Color 0.8; before Blender 5.0 a diffuse 0.8, see compat).
    """
    if material is None:
        if not compat.cycles_default_surface_is_principled():
            return np.full(3, 0.8), "empty slot: Cycles' default surface (diffuse 0.8)"
        return principled_default(), "empty slot: Cycles' default surface"
    tree = getattr(material, "node_tree", None)
    if tree is None or not compat.uses_nodes(material):
        return np.array(material.diffuse_color[:3], dtype=np.float64), "viewport colour (no nodes)"
    node = _surface_shader(tree)
    if node is None:
        return np.zeros(3), "nothing linked to the Surface output: black"
    if node.type == 'BSDF_PRINCIPLED':
        return principled_albedo(node)
    if node.type == 'BSDF_DIFFUSE':
        color, is_linked = _input(node, "Color", (0.8, 0.8, 0.8, 1.0))
        note = "diffuse; linked Color read as its unlinked value" if is_linked else "diffuse"
        return np.array(color[:3], dtype=np.float64), note
    return np.ones(3), f"surface shader '{node.name}' ({node.type}) is not read; white used"


def principled_default():
    return np.full(3, 0.8) * microfacet.principled_diffuse_weight()


def albedo_source(material):
    """(the shader node, its colour input that carries the albedo, the closure
    weight, the other linked inputs) of a material whose albedo a texture can
    drive; None otherwise."""
    tree = getattr(material, "node_tree", None) if material is not None else None
    if tree is None or not compat.uses_nodes(material):
        return None
    node = _surface_shader(tree)
    found = _shader_input(node) if node is not None else None
    return None if found is None else (node, *found)


def _linked_source(material):
    """albedo_source of a material whose albedo colour is linked (read per corner),
    else None (one colour: material_albedo)."""
    source = albedo_source(material)
    return source if source is not None and source[1].is_linked else None


def _slot_albedo(material, points):
    """(albedo (N, 3) at the points, note, warnings) of one material slot."""
    rgb, note = material_albedo(material)
    source = _linked_source(material)
    if source is None:
        return np.broadcast_to(rgb, (points.count, 3)), note, []
    node, socket, weight, others = source
    try:
        color = material_nodes.evaluate(socket, points)
    except (material_nodes.Unreadable, AttributeError, KeyError, TypeError, ValueError) as exc:
        # (the other errors: a node this Blender version builds differently; never stop a bake)
        if not isinstance(exc, material_nodes.Unreadable):
            exc = f"a node on the way could not be evaluated ({type(exc).__name__}: {exc})"
        own = ", ".join(f"{c:.3g}" for c in socket.default_value[:3])
        return (np.broadcast_to(rgb, (points.count, 3)), note,
                [f"material '{material.name}': the {socket.name} of '{node.name}' cannot be read per "
                 f"corner: {exc}; its own value ({own}) is used instead"])
    feeder = material_nodes.linked_from(socket).node
    note = f"{node.type.split('_')[-1].lower()}; {socket.name} evaluated per corner (from '{feeder.name}')"
    if others:
        note += f"; linked {', '.join(others)} read as unlinked values"
    return np.maximum(color, 0.0) * weight, note, []      # Cycles clamps a BSDF's colour at 0


@dataclass
class Albedo:
    """The albedo of one mesh: ``corner`` (L, 3) per face corner, ``point`` (V, 3)
    the mean over each vertex's corners (1 for a vertex without faces),
    ``corner_vert`` (L,) the vertex of each corner, and what was read (notes) or
    could not be (warnings, each naming the material and node)."""
    corner: np.ndarray
    point: np.ndarray
    corner_vert: np.ndarray
    notes: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    #: True when some vertex's corners differ (texture seams, material borders):
    #: one colour per vertex cannot hold the albedo there.
    varies_within_vertices: bool = field(init=False)

    def __post_init__(self):
        self.varies_within_vertices = (self.corner_vert is not None and bool(len(self.corner))
                                       and not np.allclose(self.corner, self.point[self.corner_vert],
                                                           rtol=1e-6, atol=1e-9))

    @classmethod
    def uniform(cls, rgb, vertices, corners, notes, warnings=()):
        """One albedo on every corner and vertex (read-only broadcasts; no
        ``corner_vert``, which a uniform albedo never needs)."""
        rgb = np.asarray(rgb, dtype=np.float64).reshape(3)
        return cls(np.broadcast_to(rgb, (corners, 3)), np.broadcast_to(rgb, (vertices, 3)), None,
                   list(notes), list(warnings))

    def apply(self, irradiance, domain='POINT'):
        """(relit, irradiance, domain) to store: the irradiance (lighting before the
        albedo; (V, 3) for 'POINT', (L, 3) for 'CORNER') times the albedo.  Per
        vertex where every vertex's corners agree; else per corner, each corner's
        albedo times its vertex's irradiance."""
        irr = np.asarray(irradiance)
        if self.corner_vert is None:        # uniform: one colour (3,), no per-item product
            rgb = self.point[0] if len(self.point) else np.ones(3)
            relit = irr if np.all(rgb == 1.0) else irr * rgb.astype(irr.dtype)
            return relit, irr, domain
        if domain == 'POINT' and not self.varies_within_vertices:
            return irr * self.point.astype(irr.dtype, copy=False), irr, 'POINT'
        if domain == 'POINT':
            irr = irr[self.corner_vert]
        return irr * self.corner.astype(irr.dtype, copy=False), irr, 'CORNER'


def _face_slots(mesh, slots):
    """(L,) the material slot of every corner (material_index of its face,
    clipped to the slots)."""
    n = len(mesh.polygons)
    mat_index = np.zeros(n, dtype=np.int32)
    if n:
        mesh.polygons.foreach_get("material_index", mat_index)
    loop_total = np.empty(n, dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", loop_total)
    return np.repeat(np.clip(mat_index, 0, max(slots - 1, 0)), loop_total)


def mesh_albedo(obj, mesh):
    """The Albedo of ``mesh`` (obj's own mesh, or its evaluated mesh) under obj's
    material slots (see module doc)."""
    nv, nl = len(mesh.vertices), len(mesh.loops)
    slots = [s.material for s in obj.material_slots]
    if not slots:
        return Albedo.uniform(np.ones(3), nv, nl, ["no material"])
    same = _same_colour_everywhere(slots)
    if same is not None:        # nothing to read per corner (a relight's common case)
        return Albedo.uniform(same[0], nv, nl, same[1])
    corner_vert = topology.corner_vertices(mesh)
    corner = np.ones((nl, 3))
    notes, warnings = set(), []
    slot_of = _face_slots(mesh, len(slots)) if len(slots) > 1 else np.zeros(nl, dtype=np.int32)
    done = {}
    for k, material in enumerate(slots):
        ids = np.flatnonzero(slot_of == k)
        if not len(ids) and len(slots) > 1:
            continue
        key = material.as_pointer() if material is not None else None
        values, note, warn = _slot_albedo(material, material_nodes.Points(mesh, ids))
        corner[ids] = values
        notes.add(note)
        if key not in done:
            warnings.extend(warn)
            done[key] = True
    cnt = np.bincount(corner_vert, minlength=nv).astype(np.float64)
    acc = np.stack([np.bincount(corner_vert, corner[:, c], minlength=nv) for c in range(3)], axis=1)
    point = np.ones((nv, 3))
    has = cnt > 0
    point[has] = acc[has] / cnt[has, None]
    return Albedo(corner, point, corner_vert, sorted(notes), warnings)


def _same_colour_everywhere(slots):
    """(rgb, note) when every slot's albedo is one unlinked colour and all slots
    agree, so every corner has it; else None."""
    colour, notes = None, set()
    for material in slots:
        if _linked_source(material) is not None:
            return None
        rgb, note = material_albedo(material)
        rgb = np.asarray(rgb, dtype=np.float64)
        if colour is not None and not np.array_equal(colour, rgb):
            return None
        colour = rgb
        notes.add(note)
    return colour, sorted(notes)


def vertex_albedo(obj, mesh):
    """(V, 3) albedo: each vertex averages the albedo of its face corners; and the
    notes (the warnings are in mesh_albedo's Albedo)."""
    albedo = mesh_albedo(obj, mesh)
    return albedo.point, albedo.notes


def corner_albedo(obj, mesh):
    """(L, 3) albedo per face corner (each corner its face's material, textures
    read at the corner); and the notes (the warnings are in mesh_albedo's Albedo)."""
    albedo = mesh_albedo(obj, mesh)
    return albedo.corner, albedo.notes
