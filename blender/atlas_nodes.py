"""The shader nodes that find a lightmap's rectangle in its atlas (blender/lightmap_atlas.py).

Between the lightmap's UV Map node and its Image Texture::

    UV Map --> Vector Math (Maximum 0) --> Vector Math (Minimum 1) --> Vector Math (Multiply Add) --> Image Texture
               Attribute (Object, _prt_atlas_scale) ----------------------------> [B]
               Attribute (Object, _prt_atlas_offset) ---------------------------> [C]

The UVs are clamped to 0..1 (what EXTEND reads past a lone image's edge), then
mapped into the object's rectangle by the mesh's own custom properties, so one
material can serve every object of an atlas.  The nodes are named "PRT Relit
Atlas ...", so Use in Material's remove (and Ctrl-Z) takes them out with the rest.
"""
from . import lightmap_atlas

PREFIX = "PRT Relit Atlas"
SCALE_NODE = f"{PREFIX} Scale"
OFFSET_NODE = f"{PREFIX} Offset"
LOW_NODE = f"{PREFIX} Clamp Low"
HIGH_NODE = f"{PREFIX} Clamp High"
PLACE_NODE = f"{PREFIX} Place"
#: The names Use in Material gives its lightmap nodes (operators/use_in_material.py).
IMAGE_NODE = "PRT Relit Attribute"
UV_NODE = "PRT Relit UV"
MULTIPLY_NODE = "PRT Relit Multiply"


def ensure_node(nodes, name, kind):
    """The node ``name`` of type ``kind`` in ``nodes``: the one there (replaced if
    it is of another type) or a new one, named and labelled ``name``."""
    node = nodes.get(name)
    if node is not None and node.bl_idname != kind:
        nodes.remove(node)
        node = None
    node = node or nodes.new(kind)
    node.name = node.label = name
    return node


def add_transform(tree, uv_node, image_node):
    """Put the rectangle's mapping between ``uv_node`` and ``image_node`` (idempotent)."""
    nodes, links = tree.nodes, tree.links
    scale = ensure_node(nodes, SCALE_NODE, "ShaderNodeAttribute")
    offset = ensure_node(nodes, OFFSET_NODE, "ShaderNodeAttribute")
    for node, key in ((scale, lightmap_atlas.SCALE_KEY), (offset, lightmap_atlas.OFFSET_KEY)):
        node.attribute_type, node.attribute_name = 'OBJECT', key
    low = ensure_node(nodes, LOW_NODE, "ShaderNodeVectorMath")
    low.operation = 'MAXIMUM'
    low.inputs[1].default_value = (0.0, 0.0, 0.0)
    high = ensure_node(nodes, HIGH_NODE, "ShaderNodeVectorMath")
    high.operation = 'MINIMUM'
    high.inputs[1].default_value = (1.0, 1.0, 1.0)
    place = ensure_node(nodes, PLACE_NODE, "ShaderNodeVectorMath")
    place.operation = 'MULTIPLY_ADD'
    links.new(uv_node.outputs["UV"], low.inputs[0])
    links.new(low.outputs["Vector"], high.inputs[0])
    links.new(high.outputs["Vector"], place.inputs[0])
    links.new(scale.outputs["Vector"], place.inputs[1])
    links.new(offset.outputs["Vector"], place.inputs[2])
    links.new(place.outputs["Vector"], image_node.inputs["Vector"])
    x, y = image_node.location
    for k, node in enumerate((low, high, place)):
        node.location = (x - 540.0 + 160.0 * k, y - 300.0)
    scale.location, offset.location = (x - 540.0, y - 480.0), (x - 380.0, y - 480.0)
    uv_node.location = (x - 740.0, y - 300.0)


def point_materials(obj, relit, irradiance):
    """Make ``obj``'s wired lightmap materials show ``relit`` (or, where the material
    is textured, ``irradiance``) through the rectangle mapping (after a bake moved
    the lightmap into or out of an atlas)."""
    for slot in obj.material_slots:
        tree = slot.material.node_tree if slot.material is not None else None
        node = tree.nodes.get(IMAGE_NODE) if tree is not None else None
        if node is None or node.bl_idname != "ShaderNodeTexImage":
            continue
        node.image = irradiance if MULTIPLY_NODE in tree.nodes else relit
        uv = tree.nodes.get(UV_NODE)
        if uv is not None:
            add_transform(tree, uv, node)
