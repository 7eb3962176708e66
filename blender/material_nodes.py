"""Evaluate what drives a shader input (a Base Color, a Diffuse Color) per
sample point, in numpy, as Cycles would shade it.

``evaluate(socket, points)`` follows the links into ``socket`` and computes the
subgraph at every point of ``points`` (a ``Points``: the face corners of one
material, with their UV maps).  Read:

* Image Texture (FLAT projection; its image: ``texture_images``), its Vector
  from a UV Map node, a Texture Coordinate's UV, or nothing (the active render
  UV map), through any number of Mapping nodes;
* Mix (colour, float and uniform-factor vector), Mix RGB, Color Ramp,
  Hue/Saturation/Value, Invert, Gamma, Brightness/Contrast, RGB Curves, RGB,
  Value, reroutes and muted nodes (their internal links, as Blender passes them).

Colour Ramp and RGB Curves are tabulated with Blender's own ``evaluate`` into
the 256 entries Cycles uses and looked up as Cycles does (core.color_nodes).
Anything else raises ``Unreadable`` naming the node, and the caller falls back
to the input's own value.
"""
import numpy as np

from ..core import color_nodes, textures
from . import texture_images, world_nodes

__all__ = ["Unreadable", "Points", "evaluate", "linked_from"]


class Unreadable(Exception):
    """A node on the way cannot be evaluated; ``node`` names it."""

    def __init__(self, node, why):
        self.node = node
        super().__init__(f"{world_nodes.describe(node)} {why}")


class Points:
    """The sample points: ``count`` face corners of ``mesh`` (``corners``: loop
    indices), their UV maps read on demand."""

    def __init__(self, mesh, corners):
        self.mesh = mesh
        self.corners = np.asarray(corners, dtype=np.int64)
        self.count = len(self.corners)
        self._uv = {}

    def uv(self, name, node):
        """(N, 2) UVs of the map ``name`` ('' or None: the active render map)."""
        layers = self.mesh.uv_layers
        if not name:
            layer = next((l for l in layers if l.active_render), None) or layers.active
        else:
            layer = layers.get(name)
        if layer is None:
            what = f"UV map '{name}'" if name else "a UV map"
            raise Unreadable(node, f"needs {what}, which mesh '{self.mesh.name}' does not have")
        if layer.name not in self._uv:
            buf = np.empty(len(self.mesh.loops) * 2, dtype=np.float32)
            layer.data.foreach_get("uv", buf)
            self._uv[layer.name] = buf.reshape(-1, 2)[self.corners].astype(np.float64)
        return self._uv[layer.name]


def linked_from(socket):
    """The output socket feeding input ``socket`` (reroutes followed, muted links
    ignored: world_nodes.linked_from), or None when it is unlinked; Unreadable
    for an invalid link or a reroute loop."""
    try:
        found = world_nodes.linked_from(socket, socket.node)
    except world_nodes.WorldError as exc:
        raise Unreadable(socket.node, f"cannot be followed: {exc}") from None
    return None if found is None else found[1]


# --- values and their conversions ----------------------------------------------------

def _kind(socket):
    t = socket.type
    if t in ('RGBA', 'VECTOR', 'VALUE'):
        return t
    if t in ('INT', 'BOOLEAN'):
        return 'VALUE'
    return t


def _convert(value, have, want, n):
    """A value of kind ``have`` as kind ``want``: (N, 3) colours/vectors or (N,)."""
    if have == want:
        return value
    if want == 'VALUE':
        return color_nodes.luminance(value) if have == 'RGBA' else value.mean(axis=1)
    if have == 'VALUE':
        return np.repeat(np.asarray(value, dtype=np.float64).reshape(-1, 1), 3, axis=1)
    return value                                    # colour <-> vector: as it is


def _constant(socket, n):
    v = socket.default_value
    kind = _kind(socket)
    if kind == 'VALUE':
        return np.full(n, float(v))
    return np.broadcast_to(np.array(v[:3], dtype=np.float64), (n, 3))


class _Evaluator:
    def __init__(self, points):
        self.points = points
        self.n = points.count
        self.memo = {}

    def input(self, node, name, want=None):
        """The value arriving at input ``name`` of ``node`` (an identifier or a name)."""
        sock = next((s for s in node.inputs if s.identifier == name), None) or node.inputs.get(name)
        if sock is None:
            raise Unreadable(node, f"has no input '{name}'")
        want = want or _kind(sock)
        src = linked_from(sock)
        if src is None:
            return _convert(_constant(sock, self.n), _kind(sock), want, self.n)
        return _convert(self.output(src), _kind(src), want, self.n)

    def output(self, socket):
        key = socket.as_pointer()
        if key not in self.memo:
            self.memo[key] = self._compute(socket)
        return self.memo[key]

    def _compute(self, socket):
        node = socket.node
        if node.mute:
            for link in node.internal_links:
                if link.to_socket.identifier == socket.identifier:
                    src = linked_from(link.from_socket)
                    value = (_constant(link.from_socket, self.n) if src is None else self.output(src))
                    have = _kind(link.from_socket if src is None else src)
                    return _convert(value, have, _kind(socket), self.n)
            raise Unreadable(node, "is muted and passes nothing to this output")
        fn = _NODES.get(node.bl_idname)
        if fn is None:
            raise Unreadable(node, "is not a node PRT can evaluate")
        return fn(self, node, socket)


# --- the nodes --------------------------------------------------------------------

def _image(ev, node, socket):
    if node.image is None:
        raise Unreadable(node, "has no image")
    if node.projection != 'FLAT':
        raise Unreadable(node, f"uses {node.projection} projection (only Flat is read)")
    src = linked_from(node.inputs["Vector"])
    uv = ev.points.uv("", node) if src is None else ev.output(src)[:, :2]
    try:
        texels = texture_images.read(node.image)
    except texture_images.ImageUnreadable as exc:
        raise Unreadable(node, f"cannot be read: {exc}") from None
    alpha_linked = node.outputs["Alpha"].is_linked
    rgb, alpha = texture_images.sample(node, texels, uv, alpha_linked)
    return alpha if socket.identifier == "Alpha" else rgb


def _uv_vector(uv):
    return np.concatenate([uv, np.zeros((len(uv), 1))], axis=1)


def _uv_map(ev, node, socket):
    return _uv_vector(ev.points.uv(node.uv_map, node))


def _tex_coord(ev, node, socket):
    if socket.identifier != "UV":
        raise Unreadable(node, f"output '{socket.name}' is not read (only UV)")
    return _uv_vector(ev.points.uv("", node))


def _mapping(ev, node, socket):
    vec = ev.input(node, "Vector", 'VECTOR')
    kind = node.vector_type
    loc = ev.input(node, "Location", 'VECTOR') if kind in ('POINT', 'TEXTURE') else np.zeros((ev.n, 3))
    rot, scale = ev.input(node, "Rotation", 'VECTOR'), ev.input(node, "Scale", 'VECTOR')
    if not (np.ptp(loc, axis=0).max(initial=0) == 0 and np.ptp(rot, axis=0).max(initial=0) == 0
            and np.ptp(scale, axis=0).max(initial=0) == 0):
        raise Unreadable(node, "has a location, rotation or scale that varies over the surface")
    first = (lambda a: a[0]) if ev.n else (lambda a: np.zeros(3))
    return textures.mapping(vec, kind, first(loc), first(rot), first(scale))


def _mix(ev, node, socket):
    kind = node.data_type
    if kind == 'RGBA':
        fac = ev.input(node, "Factor_Float", 'VALUE')
        return color_nodes.mix(node.blend_type, fac, ev.input(node, "A_Color", 'RGBA'),
                               ev.input(node, "B_Color", 'RGBA'), clamp=node.clamp_result,
                               clamp_factor=node.clamp_factor)
    if kind == 'FLOAT':
        fac = ev.input(node, "Factor_Float", 'VALUE')
        fac = np.clip(fac, 0.0, 1.0) if node.clamp_factor else fac
        return (1.0 - fac) * ev.input(node, "A_Float", 'VALUE') + fac * ev.input(node, "B_Float", 'VALUE')
    if kind == 'VECTOR' and node.factor_mode == 'UNIFORM':
        fac = ev.input(node, "Factor_Float", 'VALUE')[:, None]
        fac = np.clip(fac, 0.0, 1.0) if node.clamp_factor else fac
        return (1.0 - fac) * ev.input(node, "A_Vector", 'VECTOR') + fac * ev.input(node, "B_Vector", 'VECTOR')
    raise Unreadable(node, f"mixes {kind} values with a {node.factor_mode.lower()} factor, which is not read")


def _mix_rgb(ev, node, socket):
    return color_nodes.mix(node.blend_type, ev.input(node, "Fac", 'VALUE'), ev.input(node, "Color1", 'RGBA'),
                           ev.input(node, "Color2", 'RGBA'), clamp=node.use_clamp)


def _table(ramp_or_mapping, fn, size=color_nodes.TABLE_SIZE):
    return np.array([fn(i / (size - 1)) for i in range(size)], dtype=np.float64)


def _color_ramp(ev, node, socket):
    ramp = node.color_ramp
    table = _table(ramp, lambda x: tuple(ramp.evaluate(x)))
    rgba = color_nodes.ramp_lookup(table, ev.input(node, "Fac", 'VALUE'),
                                   interpolate=ramp.interpolation != 'CONSTANT')
    return rgba[:, 3] if socket.identifier == "Alpha" else rgba[:, :3]


def _rgb_curves(ev, node, socket):
    mapping = node.mapping
    mapping.initialize()
    curves = mapping.curves
    # Cycles' range: the first and last points' x over the four curves
    lo = min(c.points[0].location[0] for c in curves)
    hi = max(c.points[len(c.points) - 1].location[0] for c in curves)
    span = hi - lo

    def entry(t):
        x = lo + t * span
        c = mapping.evaluate(curves[3], x)
        return tuple(mapping.evaluate(curves[k], c) for k in range(3))
    table = _table(mapping, entry)
    return color_nodes.rgb_curves(table, lo, hi, ev.input(node, "Fac", 'VALUE'), ev.input(node, "Color", 'RGBA'),
                                  extrapolate=mapping.extend == 'EXTRAPOLATED')


def _hsv(ev, node, socket):
    return color_nodes.hue_saturation_value(ev.input(node, "Hue", 'VALUE'), ev.input(node, "Saturation", 'VALUE'),
                                            ev.input(node, "Value", 'VALUE'), ev.input(node, "Fac", 'VALUE'),
                                            ev.input(node, "Color", 'RGBA'))


def _invert(ev, node, socket):
    return color_nodes.invert(ev.input(node, "Fac", 'VALUE'), ev.input(node, "Color", 'RGBA'))


def _gamma(ev, node, socket):
    return color_nodes.gamma(ev.input(node, "Color", 'RGBA'), ev.input(node, "Gamma", 'VALUE'))


def _bright_contrast(ev, node, socket):
    return color_nodes.bright_contrast(ev.input(node, "Color", 'RGBA'), ev.input(node, "Bright", 'VALUE'),
                                       ev.input(node, "Contrast", 'VALUE'))


def _constant_node(ev, node, socket):
    return _constant(socket, ev.n)


_NODES = {
    "ShaderNodeTexImage": _image,
    "ShaderNodeUVMap": _uv_map,
    "ShaderNodeTexCoord": _tex_coord,
    "ShaderNodeMapping": _mapping,
    "ShaderNodeMix": _mix,
    "ShaderNodeMixRGB": _mix_rgb,
    "ShaderNodeValToRGB": _color_ramp,
    "ShaderNodeRGBCurve": _rgb_curves,
    "ShaderNodeHueSaturation": _hsv,
    "ShaderNodeInvert": _invert,
    "ShaderNodeGamma": _gamma,
    "ShaderNodeBrightContrast": _bright_contrast,
    "ShaderNodeRGB": _constant_node,
    "ShaderNodeValue": _constant_node,
}


def evaluate(socket, points):
    """The value arriving at input ``socket`` at every point: (N, 3) for a colour
    or vector input, (N,) for a float.  Unreadable names the first node that
    cannot be evaluated."""
    ev = _Evaluator(points)
    kind = _kind(socket)
    src = linked_from(socket)
    if src is None:
        return np.array(_constant(socket, points.count))
    return np.array(_convert(ev.output(src), _kind(src), kind, points.count), dtype=np.float64)
