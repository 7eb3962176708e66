"""Albedo per vertex from the objects' materials (Principled BSDF base colour)."""
import numpy as np

from ..core import microfacet
from . import compat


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


def principled_albedo(node):
    """Diffuse albedo of a Principled BSDF as Cycles' DIFFUSE COLOR pass sees it:
    Base Color times the diffuse closure's weight (the specular layer takes its
    share: x0.9626 at the defaults), see core.microfacet."""
    base, base_linked = _input(node, "Base Color", (0.8, 0.8, 0.8, 1.0))
    values = {}
    linked = ["Base Color"] if base_linked else []
    for name, key, default in (("Roughness", "roughness", 0.5), ("IOR", "ior", 1.5),
                               ("Specular IOR Level", "specular_ior_level", 0.5),
                               ("Metallic", "metallic", 0.0), ("Transmission Weight", "transmission", 0.0)):
        values[key], is_linked = _input(node, name, default)
        if is_linked:
            linked.append(name)
    weight = microfacet.principled_diffuse_weight(**values)
    rgb = np.ones(3) if base_linked else np.array(base[:3], dtype=np.float64)
    note = "principled" if not linked else f"principled; linked {', '.join(linked)} read as unlinked values"
    if base_linked:
        note += " (white base)"
    return rgb * weight, note


def material_albedo(material):
    """(rgb, note): the diffuse albedo a Cycles Diffuse bake with COLOR would use.

    An empty material slot renders with Cycles' default surface (a default
    Principled BSDF, Base Color 0.8; before Blender 5.0 a diffuse 0.8, see compat). A linked input (a texture) cannot be read
    per vertex here: its unlinked value is used (white for Base Color) and the
    note says so.
    """
    if material is None:
        if not compat.cycles_default_surface_is_principled():
            return np.full(3, 0.8), "empty slot: Cycles' default surface (diffuse 0.8)"
        return principled_default(), "empty slot: Cycles' default surface"
    tree = getattr(material, "node_tree", None)
    if tree is None or not getattr(material, "use_nodes", True):
        return np.array(material.diffuse_color[:3], dtype=np.float64), "viewport colour (no nodes)"
    node = _surface_shader(tree)
    if node is None:
        return np.zeros(3), "nothing linked to the Surface output: black"
    if node.type == 'BSDF_PRINCIPLED':
        return principled_albedo(node)
    if node.type == 'BSDF_DIFFUSE':
        color, is_linked = _input(node, "Color", (0.8, 0.8, 0.8, 1.0))
        if is_linked:
            return np.ones(3), f"'{node.name}' Color is linked; white used"
        return np.array(color[:3], dtype=np.float64), "diffuse"
    return np.ones(3), f"surface shader '{node.name}' ({node.type}) is not read; white used"


def principled_default():
    return np.full(3, 0.8) * microfacet.principled_diffuse_weight()


def vertex_albedo(obj, mesh):
    """(V, 3) albedo: each vertex averages the albedo of the faces around it."""
    slots = [s.material for s in obj.material_slots]
    nv = len(mesh.vertices)
    if not slots:
        return np.ones((nv, 3)), ["no material"]
    per_slot = [material_albedo(m) for m in slots]
    colors = np.array([c for c, _ in per_slot])
    notes = sorted({n for _, n in per_slot})
    if len(slots) == 1 or len(mesh.polygons) == 0:
        return np.repeat(colors[:1], nv, axis=0), notes
    mat_index = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("material_index", mat_index)
    mat_index = np.clip(mat_index, 0, len(slots) - 1)
    loop_total = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", loop_total)
    corner_vert = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corner_vert)
    corner_color = colors[np.repeat(mat_index, loop_total)]
    acc = np.zeros((nv, 3))
    cnt = np.zeros(nv)
    np.add.at(acc, corner_vert, corner_color)
    np.add.at(cnt, corner_vert, 1.0)
    out = np.ones((nv, 3))
    has = cnt > 0
    out[has] = acc[has] / cnt[has, None]
    return out, notes
