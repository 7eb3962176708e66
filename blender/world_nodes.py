"""Walking a world's shader node tree: the helpers the world reader, the world
render (world_tree, world_render) and live relighting share.

Rules (as Cycles evaluates the tree): the World Output Cycles uses is the one of
target Cycles, else All, the active one among equals, else the first
(``find_output``); reroutes are transparent and muted links count as absent
(``linked_from``); an invalid link is an error that names both nodes.

``WorldError`` is the one error of everything that reads the world: the world
cannot light the scene, and the message names the node, image or file involved.
"""
from ..core.errors import PRTError

__all__ = ["WorldError", "describe", "linked_from", "find_output", "input_socket",
           "upstream_nodes"]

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
