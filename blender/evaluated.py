"""Evaluated bakes: results that live on what the modifiers make (docs/meshes.md).

A mesh whose modifiers change the topology (Subdivision Surface, Mirror, Array,
Solidify, Bevel, Geometry Nodes, ...) is baked on its evaluated mesh, item by
item (one value per evaluated vertex, or per evaluated corner).  Those values
cannot live on the mesh itself (it has other elements), so:

* a **store**: a hidden mesh ``.PRT <mesh>`` with one loose vertex per evaluated
  item, whose POINT attributes hold the transfer and ``prt_relit`` (written by
  storage.py like any baked mesh), and a hidden object ``.PRT <object>`` showing
  it, linked to no collection (it does not render); the baked mesh points at the
  store through its ID property ``_prt_store``;
* a Geometry Nodes modifier **"PRT Lighting"** at the end of the stack (pinned
  last), running the hidden group ``.PRT Lighting (points)`` or ``(corners)``:
  when the store has exactly as many items as the evaluated mesh, it copies
  ``prt_relit`` from the store onto the evaluated mesh by index (Object Info >
  Sample Index > Store Named Attribute, in the POINT or CORNER domain); when not
  (a modifier or the mesh was edited, or the render uses another Subdivision
  level than the viewport), it leaves the evaluated mesh as the stack made it,
  with the mesh's own ``prt_relit``: the base-level colours (each vertex that of
  its nearest evaluated vertex), which the modifiers interpolate.

Cycles and Eevee render the evaluated mesh, so they show ``prt_relit``; a relight
writes the store, which re-evaluates the modifier; all of it is saved with the
file.  This module builds and removes those data-blocks; storage.py decides when.
"""
import bpy

MODIFIER = "PRT Lighting"
GROUPS = {'POINT': ".PRT Lighting (points)", 'CORNER': ".PRT Lighting (corners)"}
STORE_PREFIX = ".PRT "
#: Version of the node groups' content; a group of another version is rebuilt.
GROUP_VERSION = 1
_GROUP_TAG = "_prt_group_version"


# --- the store ---------------------------------------------------------------------

def new_store_mesh(mesh_name, items):
    """A new, hidden mesh of ``items`` loose vertices (at the origin), for storage.py."""
    store = bpy.data.meshes.new(STORE_PREFIX + mesh_name)
    store.vertices.add(int(items))
    return store


def remove_mesh(mesh):
    """Remove a store mesh nothing uses any more (already removed: nothing to do)."""
    try:
        if mesh is not None and mesh.users == 0:
            bpy.data.meshes.remove(mesh)
    except ReferenceError:
        pass


def _store_object(obj, store_mesh):
    """The hidden object that shows the store mesh to Object Info (in no collection)."""
    name = STORE_PREFIX + obj.name
    holder = _modifier_store_object(obj)
    if holder is None:
        holder = bpy.data.objects.new(name, store_mesh)
    else:
        holder.data = store_mesh
    return holder


def _modifier_store_object(obj):
    mod = obj.modifiers.get(MODIFIER)
    if mod is None or mod.type != 'NODES' or mod.node_group is None:
        return None
    value = _get_input(mod, _store_socket(mod.node_group))
    return value if isinstance(value, bpy.types.Object) else None


# --- the modifier -------------------------------------------------------------------

def link(obj, store_mesh, domain, names):
    """Put (or update) the "PRT Lighting" modifier on ``obj``: copy ``names`` (colour
    attributes of the store mesh) onto the evaluated mesh in ``domain``."""
    holder = _store_object(obj, store_mesh)
    group = ensure_group(domain, names)
    mod = obj.modifiers.get(MODIFIER)
    if mod is not None and mod.type != 'NODES':
        obj.modifiers.remove(mod)
        mod = None
    if mod is None:
        mod = obj.modifiers.new(MODIFIER, 'NODES')
    if mod.node_group is not group:
        mod.node_group = group
    if hasattr(mod, "use_pin_to_last"):
        mod.use_pin_to_last = True
    mod.show_in_editmode = False
    _set_input(mod, _store_socket(group), holder)
    obj.update_tag()
    return mod


def unlink(obj):
    """Remove the "PRT Lighting" modifier (and the node groups nothing uses any more)."""
    mod = obj.modifiers.get(MODIFIER)
    if mod is not None and mod.type == 'NODES' and (mod.node_group is None
                                                    or mod.node_group.name in GROUPS.values()):
        obj.modifiers.remove(mod)
    for name in GROUPS.values():
        group = bpy.data.node_groups.get(name)
        if group is not None and group.users == 0:
            bpy.data.node_groups.remove(group)


def remove_store(store):
    """Remove a store mesh and the hidden objects showing it."""
    try:
        holders = [o for o in bpy.data.objects if o.data == store]
    except ReferenceError:
        return
    for holder in holders:
        bpy.data.objects.remove(holder)
    remove_mesh(store)


def objects_of(mesh):
    return [o for o in bpy.data.objects if o.type == 'MESH' and o.data is mesh]


# --- node groups ------------------------------------------------------------------------

def _store_socket(group):
    for item in group.interface.items_tree:
        if getattr(item, "in_out", None) == 'INPUT' and item.socket_type == 'NodeSocketObject':
            return item.identifier
    return None


def _set_input(mod, identifier, value):
    """A Geometry Nodes modifier input: an ID property up to 4.x, ``properties.inputs``
    from 5.0 (where the ID-property way raises TypeError)."""
    props = getattr(mod, "properties", None)
    if props is not None and hasattr(props, "inputs"):
        getattr(props.inputs, identifier).value = value
    else:
        mod[identifier] = value


def _get_input(mod, identifier):
    if identifier is None:
        return None
    props = getattr(mod, "properties", None)
    if props is not None and hasattr(props, "inputs"):
        sock = getattr(props.inputs, identifier, None)
        return None if sock is None else sock.value
    return mod.get(identifier)


def _socket(sockets, name, kind=None):
    """The enabled socket called ``name`` (of type ``kind``): nodes keep hidden
    sockets of other types under the same name (Compare, Switch before 4.1)."""
    for s in sockets:
        if s.name == name and getattr(s, "enabled", True) and (kind is None or s.type == kind):
            return s
    raise LookupError(f"no socket '{name}' ({kind})")


def ensure_group(domain, names):
    """The shared node group copying ``names`` onto the evaluated mesh in ``domain``."""
    name = GROUPS[domain]
    group = bpy.data.node_groups.get(name)
    want = [GROUP_VERSION, sorted(names)]
    if group is not None and group.get(_GROUP_TAG) == str(want):
        return group
    if group is None:
        group = bpy.data.node_groups.new(name, 'GeometryNodeTree')
    _build_group(group, domain, names)
    group[_GROUP_TAG] = str(want)
    return group


def _build_group(group, domain, names):
    group.nodes.clear()
    group.interface.clear()
    group.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    group.interface.new_socket("Store", in_out='INPUT', socket_type='NodeSocketObject')
    group.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    N, L = group.nodes, group.links
    g_in, g_out = N.new("NodeGroupInput"), N.new("NodeGroupOutput")
    info = N.new("GeometryNodeObjectInfo")
    info.transform_space = 'ORIGINAL'
    L.new(g_in.outputs[1], info.inputs["Object"])
    store = info.outputs["Geometry"]
    # Store items == evaluated items?
    size_store, size_here = N.new("GeometryNodeAttributeDomainSize"), N.new("GeometryNodeAttributeDomainSize")
    L.new(store, size_store.inputs["Geometry"])
    L.new(g_in.outputs[0], size_here.inputs["Geometry"])
    same = N.new("FunctionNodeCompare")
    same.data_type, same.operation = 'INT', 'EQUAL'
    L.new(size_store.outputs["Point Count"], _socket(same.inputs, "A", 'INT'))
    L.new(size_here.outputs["Point Count" if domain == 'POINT' else "Face Corner Count"],
          _socket(same.inputs, "B", 'INT'))
    index = N.new("GeometryNodeInputIndex")
    geom = g_in.outputs[0]
    for attr in names:
        read = N.new("GeometryNodeInputNamedAttribute")
        read.data_type = 'FLOAT_COLOR'
        read.inputs["Name"].default_value = attr
        sample = N.new("GeometryNodeSampleIndex")
        sample.data_type, sample.domain = 'FLOAT_COLOR', 'POINT'
        L.new(store, sample.inputs["Geometry"])
        L.new(_socket(read.outputs, "Attribute", 'RGBA'), _socket(sample.inputs, "Value", 'RGBA'))
        L.new(index.outputs[0], sample.inputs["Index"])
        write = N.new("GeometryNodeStoreNamedAttribute")
        write.data_type, write.domain = 'FLOAT_COLOR', domain
        write.inputs["Name"].default_value = attr
        L.new(geom, write.inputs["Geometry"])
        L.new(_socket(sample.outputs, "Value", 'RGBA'), _socket(write.inputs, "Value", 'RGBA'))
        geom = write.outputs["Geometry"]
    switch = N.new("GeometryNodeSwitch")
    switch.input_type = 'GEOMETRY'
    L.new(same.outputs["Result"], switch.inputs["Switch"])
    L.new(g_in.outputs[0], _socket(switch.inputs, "False", 'GEOMETRY'))
    L.new(geom, _socket(switch.inputs, "True", 'GEOMETRY'))
    L.new(_socket(switch.outputs, "Output", 'GEOMETRY'), g_out.inputs[0])
    for i, node in enumerate(N):
        node.location = (200.0 * i, 0.0)
