"""The one place where Blender versions differ (4.2 LTS .. 5.x)."""


def ensure_node_tree(idblock):
    """Node tree of a world or material. 5.x creates it with the ID; 4.2 creates it
    when use_nodes is switched on (use_nodes is deprecated in 5.x, so it is only
    touched when there is no tree)."""
    if getattr(idblock, "node_tree", None) is None:
        idblock.use_nodes = True
    return idblock.node_tree
