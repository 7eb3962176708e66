"""Albedo per vertex from the objects' materials (Principled BSDF base colour)."""
import numpy as np


def material_albedo(material):
    """(rgb, note): the Principled BSDF base colour of a material, or white.

    A linked Base Color (a texture) cannot be read per vertex here; it counts as
    white and the note says so.
    """
    if material is None:
        return np.ones(3), "no material"
    tree = getattr(material, "node_tree", None)
    if tree is None:
        return np.array(material.diffuse_color[:3], dtype=np.float64), "viewport colour"
    for node in tree.nodes:
        if node.type == 'BSDF_PRINCIPLED':
            sock = node.inputs.get("Base Color")
            if sock.is_linked:
                return np.ones(3), f"'{node.name}' Base Color is linked; white used"
            return np.array(sock.default_value[:3], dtype=np.float64), "principled"
    return np.ones(3), "no Principled BSDF; white used"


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
