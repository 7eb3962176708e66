"""Walking a world's shader node tree: the helpers the world reader, the world
render (world_tree, world_render) and live relighting share.

Rules (as Cycles evaluates the tree): the World Output Cycles uses is the one of
target Cycles, else All, the active one among equals, else the first
(``find_output``); reroutes are transparent and muted links count as absent
(``linked_from``); an invalid link is an error that names both nodes.

``WorldError`` is the one error of everything that reads the world: the world
cannot light the scene, and the message names the node, image or file involved.
``NeedsRender`` (a WorldError) says a valid tree is not the chain the direct
reader follows; the reader catches it and renders the world instead.

The Mapping helpers give the rotation R of a chain of Mapping nodes that only
turn the lookup direction (world direction w looks the texture up at R @ w;
world.py's module doc has the conventions).
"""
import numpy as np

from ..core import rotation
from ..core.errors import PRTError

__all__ = ["WorldError", "NeedsRender", "describe", "linked_from", "find_output", "input_socket",
           "upstream_nodes", "unsupported", "mapping_rotation", "follow_vector"]

#: Reroute chains longer than this are a loop.
_MAX_REROUTES = 1000


class WorldError(PRTError):
    """The world cannot be read as environment lighting; the message says why
    and names the node, image or file involved."""


def describe(node):
    """``'Name' (ShaderNodeType)``, how messages name a node."""
    return f"'{node.name}' ({node.bl_idname})"


def linked_from(socket, owner):
    """(node, from_socket) feeding an input socket, through reroutes, or None.

    ``owner`` is the node the socket belongs to (for messages).  Muted links are
    treated as absent; an invalid link is refused with a WorldError.
    """
    seen = 0
    while True:
        if not socket.is_linked:        # cheap; ``socket.links`` scans every link of the tree
            return None
        links = [lk for lk in socket.links if not getattr(lk, "is_muted", False)]
        if not links:
            return None
        link = links[0]
        if not link.is_valid:
            raise WorldError(
                f"The link into '{socket.name}' of node '{owner.name}' is invalid "
                f"(from node {describe(link.from_node)}); fix or remove it")
        node = link.from_node
        if node.bl_idname == "NodeReroute":
            socket, owner = node.inputs[0], node
            seen += 1
            if seen > _MAX_REROUTES:
                raise WorldError(f"Reroute loop at node '{node.name}'")
            continue
        return node, link.from_socket


def find_output(tree, world):
    """The World Output Cycles renders: target CYCLES preferred over ALL, then
    the active one, then the first (Blender's ntreeShaderOutputNode rule)."""
    best = None
    for node in tree.nodes:
        if node.bl_idname != "ShaderNodeOutputWorld":
            continue
        target = getattr(node, "target", "ALL")
        if target not in ("ALL", "CYCLES"):
            continue
        if best is None:
            best = node
            continue
        btarget = getattr(best, "target", "ALL")
        if target == "CYCLES" and btarget == "ALL":
            best = node
        elif target == btarget and node.is_active_output and not best.is_active_output:
            best = node
    if best is None:
        raise WorldError(
            f"World '{world.name}' has no World Output node for Cycles "
            "(target All or Cycles); add one and connect a Background to it")
    return best


def input_socket(node, identifier):
    """An input socket by identifier, even when unavailable (``inputs[name]``
    does not find sockets hidden by the node's mode, e.g. a Vector Mapping's
    Location)."""
    for sock in node.inputs:
        if sock.identifier == identifier:
            return sock
    raise WorldError(f"Node {describe(node)} has no input '{identifier}'")


def upstream_nodes(node, inputs=None):
    """Every node that feeds ``node`` (through reroutes, not through muted
    links), nearest first, each once, as (node, via) where ``via`` is the
    (consumer node, input socket) it was first reached through.  ``inputs``
    limits the start to those input sockets of ``node`` (default all).
    Invalid links raise a WorldError naming the nodes."""
    found = []
    seen = {node.as_pointer()}
    todo = [(node, sock) for sock in (inputs if inputs is not None else node.inputs)]
    while todo:
        owner, sock = todo.pop(0)
        src = linked_from(sock, owner)
        if src is None:
            continue
        n = src[0]
        key = n.as_pointer()
        if key in seen:
            continue
        seen.add(key)
        found.append((n, (owner, sock)))
        todo.extend((n, s) for s in n.inputs)
    return found


# --------------------------------------------------------------------------
# The direct chain's vector: Mapping nodes that only turn the lookup direction

class NeedsRender(WorldError):
    """The tree is valid but is not the chain a reader follows (the message says
    which node, and why); the world reader then renders the world with Cycles
    instead (world_render)."""


def unsupported(node, role, world):
    """NeedsRender: ``node`` feeds ``role`` where the direct chain has no place for it."""
    return NeedsRender(
        f"World '{world.name}': node {describe(node)} feeds the {role}, which is not the "
        "World Output <- Background <- Environment Texture <- Mapping <- Texture "
        "Coordinate (Generated) chain")


# A Mapping's Location must be exactly zero; its scales may differ by round-off.
_SCALE_RTOL = 1e-6


def mapping_rotation(node, world):
    """R of one Mapping node (direction w is looked up at R @ w) and a
    description; NeedsRender when the node does more than turn a direction
    (linked values, a Location, a non-uniform or negative scale: see world.py)."""
    socks = {name: input_socket(node, name) for name in ("Location", "Rotation", "Scale")}
    for name, sock in socks.items():
        if not sock.enabled:
            continue
        src = linked_from(sock, node)
        if src is not None:
            raise NeedsRender(
                f"World '{world.name}': the {name} of Mapping node '{node.name}' is linked "
                f"(from {describe(src[0])}); only constant Mapping values can be followed")
    vtype = node.vector_type

    def value(name, default):
        sock = socks[name]
        return np.array(sock.default_value if sock.enabled else default, dtype=np.float64)
    euler = value("Rotation", (0.0, 0.0, 0.0))
    scale = value("Scale", (1.0, 1.0, 1.0))
    loc = value("Location", (0.0, 0.0, 0.0))
    if not (np.all(np.isfinite(euler)) and np.all(np.isfinite(scale)) and np.all(np.isfinite(loc))):
        raise WorldError(f"Mapping node '{node.name}' has non-finite values")
    if vtype in ("POINT", "TEXTURE") and np.any(loc != 0.0):
        raise NeedsRender(
            f"Mapping node '{node.name}' ({vtype.title()}) has a non-zero Location "
            f"{tuple(round(float(x), 6) for x in loc)}: a world texture looks up "
            "directions, and a translated direction is not a rotation of the "
            "environment")
    s0 = float(scale[0])
    if not (s0 > 0.0 and np.all(np.abs(scale - s0) <= _SCALE_RTOL * abs(s0))):
        raise NeedsRender(
            f"Mapping node '{node.name}' has scale {tuple(round(float(x), 6) for x in scale)}: "
            "only a uniform positive scale leaves directions unchanged (a non-uniform "
            "or negative scale distorts or mirrors the environment)")
    E = rotation.euler_to_matrix(euler)
    R = E.T if vtype == "TEXTURE" else E
    return R, {"node": node.name, "vector_type": vtype, "rotation_euler": euler.tolist()}


def follow_vector(tex_node, world, source, role):
    """Compose the Mapping chain feeding a texture's Vector input up to Texture
    Coordinate . Generated (or an unlinked Vector): (R, mapping descriptions),
    also stored in ``source["mapping"]`` and ``source["texture_coordinate"]``.
    NeedsRender names the node that is not such a chain; ``role`` names the
    texture in that message (e.g. "vector of Environment Texture 'X'")."""
    R = np.eye(3)
    mappings = []
    sock, owner = input_socket(tex_node, "Vector"), tex_node
    while True:
        src = linked_from(sock, owner)
        if src is None:
            source["texture_coordinate"] = "unlinked (Generated)"
            break
        node, out = src
        if node.bl_idname == "ShaderNodeMapping":
            if node.mute:
                mappings.append({"node": node.name, "muted": True})
            else:
                Rm, desc = mapping_rotation(node, world)
                R = R @ Rm          # the nearest the texture is applied last
                mappings.append(desc)
            sock, owner = input_socket(node, "Vector"), node
            continue
        if node.bl_idname == "ShaderNodeTexCoord" and not node.mute:
            if out.identifier != "Generated":
                raise NeedsRender(
                    f"World '{world.name}': Texture Coordinate '{node.name}' is used through its "
                    f"'{out.name}' output; only Generated (the view direction) can be followed")
            source["texture_coordinate"] = node.name
            break
        if node.mute:
            raise NeedsRender(f"World '{world.name}': node {describe(node)} in the texture's "
                              "vector chain is muted")
        raise unsupported(node, role, world)
    source["mapping"] = mappings
    return R, mappings
