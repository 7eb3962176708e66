"""What the world render needs to know of a world's node tree, without rendering.

``analyse(world, output, reason)`` walks the nodes that feed the World Output's
Surface (world_nodes.upstream_nodes, plus every node of the node groups among
them) and returns a ``Capture``:

* **Checks.**  A tree Cycles cannot render as the artist means it is refused
  with a WorldError that names the node: an invalid link, an image texture
  without an image or with a missing file, a node group without a tree, an
  unknown node.  Nothing has been created or changed when it is raised.
* **Fingerprint.**  A hash of everything the render depends on: for every such
  node its type, name, mute state and settings (enums, numbers, strings, curve
  and ramp points, texture mappings, referenced objects' placements and text
  blocks), its inputs' values and links, and for images their identity
  (world_images.image_identity: the file, its modification time and size, or
  the packed or in-memory pixels), plus the colour working space.  Node
  positions, selection and labels do not count.  An unchanged world has the
  same fingerprint; the rendered map is cached under it.
* **What diffuse rays see.**  Light Path outputs that differ between the
  camera rays of the capture and the diffuse rays PRT stands for are listed
  with the diffuse ray's value (``DIFFUSE_RAY``); the render replaces them
  (world_render).  Nodes whose output depends on the camera or the ray in ways
  that cannot be replaced by a constant (OSL Script, Camera Data, Texture
  Coordinate's Camera and Window outputs) give a warning that names them.
* **A factored rotation.**  When every direction the tree reads comes through
  one Mapping node that only turns it (Texture Coordinate . Generated ->
  Mapping, world_nodes.mapping_rotation), or the tree's only direction-reading
  node is a Sky Texture whose sun rotation is a turn about Z, the render is made
  with that turn set to zero and the turn R is applied to the SH afterwards, as
  for an image (world direction w looks the render up at R w).  So turning the
  Mapping or the sun's rotation relights without a new render.
* **Sun hints.**  The image-space direction and size of each Sky Texture's sun
  disc where its lookup vector can be followed (unlinked, or a chain of turning
  Mapping nodes), so the render refines it even when the coarse pass has no
  sample on it.

Measured (bpy 4.2.23 and 5.3.1, Cycles DIFFUSE DIRECT bakes of a sphere under a
world whose Strength is a Light Path output): diffuse rays that reach the world
see Is Camera Ray 0, Is Diffuse Ray 1, Is Reflection Ray 1, Ray Depth 2,
Diffuse Depth 1 (camera rays: 1, 0, 0, 1, 0); every other output is 0 for both,
and Ray Length is the same for both (0 in 4.2, 3.4e38 in 5.3), whether world
importance sampling is on or off.
"""
import hashlib
import math
import os
from dataclasses import dataclass, field

import numpy as np

from ..core import rotation
from . import compat
from .world_images import image_identity, working_space
from .world_nodes import (NeedsRender, WorldError, describe, find_output, follow_vector,
                          input_socket, linked_from, mapping_rotation, upstream_nodes)

__all__ = ["DIFFUSE_RAY", "Capture", "analyse", "tree_nodes", "turning_mapping", "sun_direction"]

#: Light Path outputs (identifiers) whose value for a diffuse ray differs from a
#: camera ray's, with the diffuse ray's value (module doc: measured).
DIFFUSE_RAY = {"Is Camera Ray": 0.0, "Is Diffuse Ray": 1.0, "Is Reflection Ray": 1.0,
               "Ray Depth": 2.0, "Diffuse Depth": 1.0}

#: Node settings that do not change what renders (layout and UI); inside a
#: node's structs (curves, ramps, mappings) only _STRUCT_SKIP is left out.
_UI_PROPS = frozenset((
    "rna_type", "name", "label", "location", "location_absolute", "width", "width_hidden",
    "height", "dimensions", "select", "show_options", "show_preview", "hide", "show_texture",
    "use_custom_color", "color", "color_tag", "parent", "type", "inputs", "outputs",
    "internal_links", "warning_propagation", "bl_idname", "bl_label", "bl_description",
    "bl_icon", "bl_static_type", "bl_width_default", "bl_width_min", "bl_width_max",
    "bl_height_default", "bl_height_min", "bl_height_max", "is_active_output",
    "interface", "node_tree", "image", "object", "script", "filepath", "bytecode",
    "bytecode_hash", "is_expanded", "id_data", "is_readonly"))
_STRUCT_SKIP = frozenset(("rna_type", "select", "id_data"))
#: Nodes whose outputs are functions of their inputs alone (or constants): a
#: turn of the direction entering them turns what leaves them.
_PURE = frozenset((
    "ShaderNodeBackground", "ShaderNodeEmission", "ShaderNodeAddShader", "ShaderNodeMixShader",
    "ShaderNodeMix", "ShaderNodeMixRGB", "ShaderNodeMath", "ShaderNodeVectorMath",
    "ShaderNodeVectorRotate", "ShaderNodeMapping", "ShaderNodeHueSaturation", "ShaderNodeGamma",
    "ShaderNodeBrightContrast", "ShaderNodeInvert", "ShaderNodeRGBCurve", "ShaderNodeVectorCurve",
    "ShaderNodeFloatCurve", "ShaderNodeValToRGB", "ShaderNodeRGBToBW", "ShaderNodeSeparateColor",
    "ShaderNodeCombineColor", "ShaderNodeSeparateRGB", "ShaderNodeCombineRGB",
    "ShaderNodeSeparateHSV", "ShaderNodeCombineHSV", "ShaderNodeSeparateXYZ",
    "ShaderNodeCombineXYZ", "ShaderNodeClamp", "ShaderNodeMapRange", "ShaderNodeBlackbody",
    "ShaderNodeWavelength", "ShaderNodeValue", "ShaderNodeRGB", "ShaderNodeLightPath",
    "ShaderNodeNormal"))
#: Nodes that read the camera or the ray in ways a constant cannot stand for.
_CAMERA_NODES = {"ShaderNodeScript": "an OSL script can read the ray type and the camera",
                 "ShaderNodeCameraData": "it reads the camera"}
_CAMERA_COORDS = ("Camera", "Window")
_IMAGE_NODES = ("ShaderNodeTexImage", "ShaderNodeTexEnvironment")


@dataclass
class Capture:
    """What ``analyse`` found (module doc).

    rotation:    (3, 3) R applied after the render (identity when nothing is
                 factored): world direction w looks the render up at R @ w.
    edits:       the render copy's changes that factor R out: (node name,
                 "input" or "prop", key, value), and the Volume unlinked.
    light_path:  [(tree name, node name, {output: diffuse value})] to replace.
    hints:       [(image-space unit direction, angular radius, why)] of sun discs.
    """
    fingerprint: str
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    rotation_source: dict = None
    edits: list = field(default_factory=list)
    light_path: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    hints: list = field(default_factory=list)
    unresolved_suns: list = field(default_factory=list)
    nodes: int = 0
    time_dependent: bool = False

    def facts(self):
        """The parts a report shows."""
        out = {"fingerprint": self.fingerprint[:16], "nodes": self.nodes,
               "rotation_factored": self.rotation_source}
        if self.light_path:
            out["light_path"] = [{"node": n, "tree": t, "as_diffuse_ray": v}
                                 for t, n, v in self.light_path]
        if self.unresolved_suns:
            out["suns_found_by_search"] = list(self.unresolved_suns)
        return out


def tree_nodes(tree, seen=None):
    """Every node of ``tree`` and of the node groups in it, recursively, as
    (tree, node) pairs (each group tree once)."""
    seen = set() if seen is None else seen
    out = []
    for node in tree.nodes:
        out.append((tree, node))
        sub = getattr(node, "node_tree", None) if node.bl_idname == "ShaderNodeGroup" else None
        if sub is not None and sub.as_pointer() not in seen:
            seen.add(sub.as_pointer())
            out.extend(tree_nodes(sub, seen))
    return out


def _used(world, out):
    """(tree, node) of every node the Surface depends on: upstream of it in the
    world's tree (tree None), and all nodes of the node groups among those
    (their group tree)."""
    nodes = [(None, n) for n, _ in upstream_nodes(out, [out.inputs["Surface"]])]
    found = list(nodes)
    seen = set()
    for _, node in nodes:
        if node.bl_idname == "ShaderNodeGroup":
            if node.node_tree is None:
                raise WorldError(f"World '{world.name}': node group {describe(node)} has no "
                                 "node tree; assign one or remove the node")
            if node.node_tree.as_pointer() not in seen:
                seen.add(node.node_tree.as_pointer())
                found.extend(tree_nodes(node.node_tree, seen))
    return found


# --------------------------------------------------------------------------
# Checks

def _check(world, used):
    for tree, node in used:
        if node.bl_idname == "NodeUndefined":
            raise WorldError(f"World '{world.name}': node '{node.name}' is of a type this Blender "
                             "does not know (made by a newer version, or by an add-on that is off)")
        if node.bl_idname in _IMAGE_NODES:
            image = node.image
            if image is None:
                raise WorldError(f"World '{world.name}': {describe(node)} has no image; assign "
                                 "one or remove the node")
            image_identity(image, node)          # raises for a missing file, naming the node
    groups = {t.as_pointer(): t for t, _ in used if t is not None}
    for tree in groups.values():
        for link in tree.links:
            if not link.is_valid:
                raise WorldError(f"World '{world.name}': the link from {describe(link.from_node)} "
                                 f"to {describe(link.to_node)} in node group '{tree.name}' is "
                                 "invalid; fix or remove it")


# --------------------------------------------------------------------------
# Fingerprint

def _value(v):
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (str, int, bool)) or v is None:
        return v
    if isinstance(v, set):
        return tuple(sorted(v))
    try:
        return tuple(_value(x) for x in v)
    except TypeError:
        return str(v)


def _struct(struct, depth=0, skip=frozenset()):
    """The settings of an RNA struct (a node, its curve mapping, colour ramp,
    texture mapping ...) as plain nested tuples; ID blocks by name (images,
    objects and scripts are added by ``_node``)."""
    out = []
    ignored = _UI_PROPS if depth == 0 else _STRUCT_SKIP
    for prop in struct.bl_rna.properties:
        key = prop.identifier
        if key in ignored or key in skip:
            continue
        try:
            value = getattr(struct, key)
        except (AttributeError, TypeError):
            continue
        if prop.type == 'POINTER':
            if value is None or depth >= 4:
                continue
            out.append((key, ("id", value.name) if hasattr(value, "users") else
                        _struct(value, depth + 1)))
        elif prop.type == 'COLLECTION':
            if depth < 4:
                out.append((key, tuple(_struct(item, depth + 1) for item in value)))
        else:
            out.append((key, _value(value)))
    return tuple(out)


def _file_stamp(path):
    import bpy
    full = os.path.normpath(bpy.path.abspath(path))
    try:
        st = os.stat(full)
    except OSError:
        return (full, None)
    return (full, st.st_mtime_ns, st.st_size)


def _node(node, skip):
    """One node's fingerprint material (module doc); ``skip`` the factored
    (node name, kind, key) values, left out."""
    props = frozenset(k for n, kind, k in skip if n == node.name and kind == "prop")
    items = [node.bl_idname, node.name, bool(node.mute), _struct(node, skip=props)]
    image = getattr(node, "image", None) if node.bl_idname in _IMAGE_NODES else None
    if image is not None:
        items.append(("image", image_identity(image, node)))
    obj = getattr(node, "object", None)
    if obj is not None and hasattr(obj, "matrix_world"):
        items.append(("object", obj.name, _value([tuple(r) for r in obj.matrix_world])))
    for key in ("script", "ies"):
        text = getattr(node, key, None)
        if text is not None and hasattr(text, "as_string"):
            items.append((key, hashlib.sha1(text.as_string().encode()).hexdigest()))
    path = getattr(node, "filepath", None)
    if isinstance(path, str) and path:
        items.append(("file", _file_stamp(path)))
    sub = getattr(node, "node_tree", None) if node.bl_idname == "ShaderNodeGroup" else None
    if sub is not None:
        items.append(("group", sub.name))
    for sock in node.inputs:
        src = linked_from(sock, node)
        if src is not None:
            items.append((sock.identifier, "link", src[0].name, src[1].identifier))
        elif (node.name, "input", sock.identifier) in skip:
            items.append((sock.identifier, "factored"))
        elif hasattr(sock, "default_value"):
            items.append((sock.identifier, _value(sock.default_value)))
    for sock in node.outputs:              # Value and RGB nodes keep their value here
        if hasattr(sock, "default_value"):
            items.append(("out", sock.identifier, _value(sock.default_value)))
    return tuple(items)


def _fingerprint(world, out, used, skip):
    parts = [("output", out.name), ("working_space", working_space()),
             ("blender", tuple(compat.version()))]
    keyed = [("" if tree is None else tree.name, node.name, tree is None, node) for tree, node in used]
    parts.extend((name, n, _node(node, skip if is_top else set()))
                 for name, n, is_top, node in sorted(keyed, key=lambda k: k[:2]))
    return hashlib.sha1(repr(parts).encode()).hexdigest()


# --------------------------------------------------------------------------
# Light Path and the camera

def _ray_dependence(world, used):
    """(Light Path replacements, warnings naming the nodes) (module doc)."""
    replace, warnings = [], []
    for tree, node in used:
        if node.bl_idname == "ShaderNodeLightPath":
            values = {o.identifier: DIFFUSE_RAY[o.identifier] for o in node.outputs
                      if o.identifier in DIFFUSE_RAY and o.is_linked}
            if values:
                replace.append((None if tree is None else tree.name, node.name, values))
        elif node.bl_idname in _CAMERA_NODES:
            warnings.append(f"World '{world.name}': {describe(node)} is lit as a camera at the "
                            f"world's origin sees it, which diffuse rays may not "
                            f"({_CAMERA_NODES[node.bl_idname]})")
        elif node.bl_idname == "ShaderNodeTexCoord":
            used_out = [o.name for o in node.outputs if o.identifier in _CAMERA_COORDS and o.is_linked]
            if used_out:
                warnings.append(f"World '{world.name}': {describe(node)} is used through its "
                                f"{' and '.join(used_out)} output: lit as PRT's own capture "
                                "camera at the origin sees it, not as your scene camera does")
    return replace, warnings


# --------------------------------------------------------------------------
# The factored rotation

def _sky_turns_about_z(node):
    return node.bl_idname == "ShaderNodeTexSky" and node.sky_type in compat.sky_types_with_sun_disc()


def _consumers(used, of):
    """(node, input socket identifier) pairs fed by node ``of``."""
    out = []
    for tree, node in used:
        for sock in node.inputs:
            src = linked_from(sock, node)
            if src is not None and src[0] == of:
                out.append((node, sock.identifier, src[1].identifier))
    return out


def _factored_rotation(world, used):
    """(R, edits, description) of the turn that can be taken out of the render
    (module doc), or (identity, [], None)."""
    none = (np.eye(3), [], None)
    top = [node for tree, node in used if tree is None]
    if len(top) != len(used):
        return none                                   # node groups: not followed
    coords = [n for n in top if n.bl_idname == "ShaderNodeTexCoord"]
    readers = []                                      # texture nodes reading the direction itself
    for node in top:
        t = node.bl_idname
        if t == "ShaderNodeTexCoord" or node.mute:
            if node.mute and t != "ShaderNodeTexCoord":
                return none
            continue
        if t.startswith("ShaderNodeTex"):
            vec = next((sock for sock in node.inputs if sock.identifier == "Vector"), None)
            if vec is not None and linked_from(vec, node) is None:
                readers.append(node)
        elif t not in _PURE:
            return none
    if not coords and len(readers) == 1 and _sky_turns_about_z(readers[0]):
        sky = readers[0]
        phi = float(sky.sun_rotation)
        R = rotation.euler_to_matrix(np.array([0.0, 0.0, phi]))   # L_phi(w) = L_0(Rz(phi) w), measured
        return R, [(sky.name, "prop", "sun_rotation", 0.0)], {
            "node": sky.name, "what": "sun rotation", "angle": phi}
    if len(coords) != 1 or readers:
        return none
    fed = _consumers(used, coords[0])
    if len(fed) != 1 or fed[0][2] != "Generated" or fed[0][0].bl_idname != "ShaderNodeMapping" \
            or fed[0][1] != "Vector":
        return none
    mapping = fed[0][0]
    try:
        R, desc = mapping_rotation(mapping, world)
    except NeedsRender:
        return none
    return R, [(mapping.name, "input", "Rotation", (0.0, 0.0, 0.0))], dict(desc, what="mapping rotation")


# --------------------------------------------------------------------------
# Sun hints

def sun_direction(elevation, turn):
    """Image-space direction of a Sky Texture's sun (elevation, sun rotation):
    +Y at rotation 0, turning as Rz(-rotation) (module doc)."""
    c = math.cos(elevation)
    return np.array([c * math.sin(turn), c * math.cos(turn), math.sin(elevation)])


def _sun_hints(world, used, edits):
    """(hints, unresolved): sun discs of Sky Textures in the render's image space."""
    hints, unresolved = [], []
    zeroed = {(n, k) for n, kind, k, _ in edits if kind == "prop"}
    factored_maps = {n for n, kind, k, _ in edits if kind == "input"}
    for tree, node in used:
        if not _sky_turns_about_z(node) or not node.sun_disc or node.mute:
            continue
        turn = 0.0 if (node.name, "sun_rotation") in zeroed else float(node.sun_rotation)
        s_tex = sun_direction(float(node.sun_elevation), turn)
        R = np.eye(3)
        if tree is None:
            try:
                src = linked_from(input_socket(node, "Vector"), node)
                if src is not None and src[0].name in factored_maps:
                    R = np.eye(3)                     # its turn is taken out of the render
                else:
                    R, _ = follow_vector(node, world, {}, f"vector of Sky Texture '{node.name}'")
            except NeedsRender:
                unresolved.append(node.name)
                continue
        else:
            unresolved.append(node.name)
            continue
        d = np.asarray(R, dtype=np.float64).T @ s_tex     # the texture looks up at R d
        hints.append((d / np.linalg.norm(d), 0.5 * float(node.sun_size), f"sun of Sky Texture '{node.name}'"))
    return hints, unresolved


# --------------------------------------------------------------------------

def analyse(world, out):
    """The Capture of ``world`` rendered through World Output ``out`` (module
    doc); WorldError (naming the node) when Cycles cannot render it as meant."""
    used = _used(world, out)
    _check(world, used)
    R, edits, rot_desc = _factored_rotation(world, used)
    skip = {(n, kind, k) for n, kind, k, _ in edits}
    vol = out.inputs.get("Volume")
    warnings = []
    if vol is not None and linked_from(vol, out) is not None:
        edits.append((out.name, "unlink", "Volume", None))
        warnings.append(f"World '{world.name}': the world volume is ignored")
    light_path, camera_warnings = _ray_dependence(world, used)
    hints, unresolved = _sun_hints(world, used, edits)
    timed = any(node.bl_idname in _IMAGE_NODES and node.image is not None
                and node.image.source in ("SEQUENCE", "MOVIE") for _, node in used)
    return Capture(fingerprint=_fingerprint(world, out, used, skip), rotation=rotation.check_rotation(R),
                   rotation_source=rot_desc, edits=edits, light_path=light_path,
                   warnings=warnings + camera_warnings, hints=hints, unresolved_suns=unresolved,
                   nodes=len(used), time_dependent=timed)


def turning_mapping(world):
    """The Mapping node whose turn the render of ``world`` leaves out and the
    SH applies (module doc), or None: what "Rotate lighting" turns for a
    rendered world.  Cheap enough for a panel: no fingerprint, no checks."""
    tree = getattr(world, "node_tree", None)
    if tree is None:
        return None
    try:
        _, _, desc = _factored_rotation(world, _used(world, find_output(tree, world)))
    except WorldError:
        return None
    if desc and desc.get("what") == "mapping rotation":
        return tree.nodes.get(desc["node"])
    return None
