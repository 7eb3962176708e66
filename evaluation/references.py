"""Independent references for PRT bakes: a Cycles bake and a brute-force integral.

Both give, per vertex, what a PRT bake approximates (README "Conventions")::

    albedo * (1/pi) * integral L(w) V(w) max(N.w, 0) dw

and neither uses spherical harmonics.

``cycles_bake(scene, objects, samples, with_color, indirect, seed)``
    Cycles DIFFUSE bake to vertex colours (FIELD_NOTES "Reference bake"):
    pass_filter {'DIRECT'} (no albedo) or {'DIRECT', 'COLOR'} (albedo
    included), plus 'INDIRECT' for bounced light.  Cycles CPU, fixed seed,
    no adaptive sampling.  Leaves no clutter: render settings, selection,
    active object, colour attributes and materials are restored, and the
    temporary attribute and material are removed.

``exact_reference(scene, objects, resolution, with_color, shadowed)``
    Brute force over the texels of the world image area-averaged to
    ``resolution``: one visibility ray per texel direction and vertex
    (operators/adapters/geometry.py, the same ray caster as the bake), summed
    with the clamped cosine and the texel's exact solid angle.  Constant
    worlds are analytic: L times the visible fraction of the cosine lobe,
    which is exactly 1 when unshadowed.

``noise_of_cycles(scene, objects, samples, ...)``
    Cycles' own noise: rel_rmse of an N-sample bake against a 2N-sample bake
    with another seed.

Every error figure is ``core.error.rel_rmse``.

Measured (bpy 5.3.1, 2-core machine, forest HDRI; tests/test_cycles_reference.py):
exact_reference against Cycles is 0.41% on a smooth 24x12 UV sphere (1024 spp),
0.7% on a plane shadowed by Suzanne (512 spp) and 6.3% on unsubdivided Suzanne
(the crease floor of FIELD_NOTES; 1.2% subdivided once).  32x64 and 64x128
texels agree to 0.12%.  Cost: about 4096 rays per vertex at 64x128, 1-2 s for
the 266-vertex sphere.  Cycles' own noise there: 2.3% at 64 spp, 0.4% at 1024.

Albedo: with_color uses materials.vertex_albedo (the Principled Base Color), as
the bake does.  Cycles' DIFFUSE COLOR pass is the diffuse closure weight, which a
Principled BSDF's dielectric specular layer lowers (Base Color x 0.9626 at the
defaults); with Specular IOR Level 0 the two agree exactly.
"""
import math

import numpy as np

from ..core import projection
from ..core.error import rel_rmse
from ..core.errors import PRTError
from ..blender import geometry, world
from ..blender import targets as mesh_targets
from ..blender.compat import ensure_node_tree

__all__ = ["ReferenceInputError", "cycles_bake", "exact_reference", "noise_of_cycles",
           "texel_quadrature", "DEFAULT_RESOLUTION"]

DEFAULT_RESOLUTION = (64, 128)
#: Vertices per chunk of the brute-force sum (each chunk casts about
#: chunk * H * W / 2 rays at once).
CHUNK = 32
_TMP_ATTRIBUTE = "PRT Reference Bake"
_TMP_MATERIAL = "PRT Reference White"
# Settings groups the bake may touch; every writable plain property is restored.
_SETTING_GROUPS = ("render", "render.bake", "cycles")


class ReferenceInputError(PRTError):
    """Objects or a scene the references cannot handle; the message says why."""


# ---------------------------------------------------------------------------
# helpers

def _mesh_objects(objects):
    objects = list(objects)
    if not objects:
        raise ReferenceInputError("No objects given")
    bad = [o.name for o in objects if o.type != 'MESH']
    if bad:
        raise ReferenceInputError(f"Only mesh objects have vertex references: {', '.join(bad)}")
    seen = {}
    for o in objects:
        other = seen.setdefault(o.data.as_pointer(), o)
        if other is not o:
            raise ReferenceInputError(
                f"'{o.name}' and '{other.name}' share mesh '{o.data.name}'; a vertex bake "
                f"stores one result per mesh, so give them single-user meshes")
    return objects


def _resolve(scene, dotted):
    obj = scene
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def _plain_properties(struct):
    """Writable non-pointer RNA properties of a struct, as comparable values."""
    out = {}
    for prop in struct.bl_rna.properties:
        if prop.is_readonly or prop.type in ('POINTER', 'COLLECTION') or prop.identifier == "rna_type":
            continue
        try:
            value = getattr(struct, prop.identifier)
        except (AttributeError, TypeError):
            continue
        if not isinstance(value, (str, int, float, bool, set)):
            try:
                value = tuple(value)
            except TypeError:
                continue
        out[prop.identifier] = value
    return out


class _SceneState:
    """Render settings, selection and active object, restored on exit."""

    def __init__(self, scene, view_layer):
        self.scene = scene
        self.view_layer = view_layer
        self.settings = {g: _plain_properties(_resolve(scene, g)) for g in _SETTING_GROUPS}
        self.selected = {o.name: o.select_get(view_layer=view_layer) for o in view_layer.objects}
        active = view_layer.objects.active
        self.active = active.name if active is not None else None

    def restore(self):
        for group, values in self.settings.items():
            struct = _resolve(self.scene, group)
            now = _plain_properties(struct)
            for name, value in values.items():
                if now.get(name) != value:
                    try:
                        setattr(struct, name, value)
                    except (AttributeError, TypeError, ValueError):
                        pass
        objs = self.view_layer.objects
        for o in objs:
            want = self.selected.get(o.name, False)
            if o.select_get(view_layer=self.view_layer) != want:
                o.select_set(want, view_layer=self.view_layer)
        objs.active = objs.get(self.active) if self.active is not None else None


def _color_state(mesh):
    ca = mesh.color_attributes
    active = ca.active_color_name if ca.active_color is not None else None
    idx = ca.render_color_index
    render = ca[idx].name if 0 <= idx < len(ca) else None
    attrs = mesh.attributes
    generic = attrs.active.name if attrs.active is not None else None
    return active, render, generic


def _restore_color_state(mesh, state):
    active, render, generic = state
    ca = mesh.color_attributes
    if active is not None and active in ca:
        ca.active_color_name = active
    if render is not None:
        for i, a in enumerate(ca):
            if a.name == render:
                ca.render_color_index = i
                break
    if generic is not None and generic in mesh.attributes:
        mesh.attributes.active = mesh.attributes[generic]


def _unique_name(existing, base):
    name, i = base, 1
    while name in existing:
        name = f"{base}.{i:03d}"
        i += 1
    return name


def _white_material(bpy):
    mat = bpy.data.materials.new(_unique_name(bpy.data.materials, _TMP_MATERIAL))
    tree = ensure_node_tree(mat)
    for node in tree.nodes:
        if node.type == 'BSDF_PRINCIPLED':
            node.inputs["Base Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    mat.diffuse_color = (1.0, 1.0, 1.0, 1.0)
    return mat


def _read_colors(attr):
    n = len(attr.data)
    buf = np.empty(n * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(n, 4)[:, :3].astype(np.float64)


# ---------------------------------------------------------------------------
# Cycles

def cycles_bake(scene, objects, samples=64, with_color=False, indirect=False, seed=0, domain='POINT',
                color_only=False):
    """Cycles DIFFUSE vertex bake of ``objects``: {obj.name: (V, 3) float64}
    ((L, 3), one per face corner, with ``domain='CORNER'``; FIELD_NOTES: Cycles bakes
    into the active colour attribute's domain, each corner its own face's value, the
    reference for flat faces and sharp edges).

    DIRECT gives (1/pi) integral L V max(N.w, 0) dw; with_color=True adds the
    COLOR pass (the diffuse albedo); indirect=True adds bounced light;
    color_only=True bakes the COLOR pass alone (the albedo Cycles shades with,
    textures included).  The
    bake goes into a temporary FLOAT_COLOR attribute (of ``domain``), active during the
    bake; objects without a material slot get a temporary white Principled
    material.  Afterwards scene, render settings, selection, active object,
    active/render colour attributes and materials are as before.  ``scene``
    must be the context's scene (the bake operator renders that one).
    """
    import bpy
    objects = _mesh_objects(objects)
    if scene != bpy.context.scene:
        raise ReferenceInputError(f"cycles_bake bakes the context scene '{bpy.context.scene.name}', "
                              f"not '{scene.name}'")
    samples = int(samples)
    if samples < 1:
        raise ReferenceInputError(f"samples must be at least 1, got {samples}")
    if domain not in ('POINT', 'CORNER'):
        raise ReferenceInputError(f"domain must be POINT or CORNER, got {domain!r}")
    passes = set() if color_only else {'DIRECT'}
    if with_color or color_only:
        passes.add('COLOR')
    if indirect:
        passes.add('INDIRECT')

    view_layer = bpy.context.view_layer
    state = _SceneState(scene, view_layer)
    temps = []              # (mesh, attribute name, colour state, added material?)
    material = None
    try:
        for obj in objects:
            mesh = obj.data
            colors = _color_state(mesh)
            name = _unique_name(mesh.attributes, _TMP_ATTRIBUTE)
            attr = mesh.color_attributes.new(name, 'FLOAT_COLOR', domain)
            added = False
            temps.append([mesh, name, colors, added])
            mesh.color_attributes.active_color = attr
            if len(obj.material_slots) == 0:
                if material is None:
                    material = _white_material(bpy)
                mesh.materials.append(material)
                temps[-1][3] = True

        for o in view_layer.objects:
            o.select_set(False)
        for obj in objects:
            obj.select_set(True)
        view_layer.objects.active = objects[0]

        render = scene.render
        render.engine = 'CYCLES'
        cyc = scene.cycles
        cyc.device = 'CPU'
        cyc.samples = samples
        cyc.seed = int(seed)
        cyc.use_animated_seed = False
        cyc.use_adaptive_sampling = False
        cyc.use_denoising = False
        bpy.ops.object.bake(type='DIFFUSE', pass_filter=passes, target='VERTEX_COLORS')
        return {obj.name: _read_colors(mesh.color_attributes[name])
                for obj, (mesh, name, _, _) in zip(objects, temps)}
    finally:
        for mesh, name, colors, added in temps:
            attr = mesh.color_attributes.get(name)
            if attr is not None:
                mesh.color_attributes.remove(attr)
            _restore_color_state(mesh, colors)
            if added:
                # The mesh had no materials.  clear(), unlike pop(), also shrinks
                # the slot count of the objects using the mesh (measured in 5.3:
                # after pop() the object keeps an empty slot).
                mesh.materials.clear()
        if material is not None:
            bpy.data.materials.remove(material)
        state.restore()


def noise_of_cycles(scene, objects, samples=64, with_color=False, indirect=False, seed=0):
    """Cycles' own noise: rel_rmse of an N-sample bake against a 2N-sample one.

    The two bakes use different seeds (seed, seed + 1), so their errors are
    independent; for noise that falls like 1/sqrt(N) the figure is
    sqrt(1.5) x the N-sample bake's own relative noise (and sqrt(3) x the
    2N-sample one's).  All given objects are pooled; pass a few small ones.
    """
    a = cycles_bake(scene, objects, samples, with_color, indirect, seed)
    b = cycles_bake(scene, objects, 2 * int(samples), with_color, indirect, seed + 1)
    names = list(a)
    return rel_rmse(np.concatenate([a[n] for n in names]), np.concatenate([b[n] for n in names]))


# ---------------------------------------------------------------------------
# Brute force

def texel_quadrature(H, W):
    """Pixel-centre directions (H*W, 3) and exact solid angles (H*W,) of an equirect grid.

    Row j spans polar angles [j pi / H, (j+1) pi / H]; its texels subtend
    (2 pi / W)(cos theta0 - cos theta1) each, summing to 4 pi.
    """
    dirs = projection.equirect_directions(H, W).reshape(-1, 3)
    edges = np.cos(np.arange(H + 1) * np.pi / H)
    omega = (edges[:-1] - edges[1:]) * (2.0 * np.pi / W)
    return dirs, np.repeat(omega, W)


def _environment_texels(env, resolution):
    """Image-space texel directions (T, 3), solid angles (T,), radiance (T, 3)."""
    H, W = (int(x) for x in resolution)
    if H < 1 or W < 1:
        raise ReferenceInputError(f"resolution must be positive, got {resolution}")
    img = env.load_image()
    if env.projection == "MIRROR_BALL":
        dirs, omega = texel_quadrature(H, W)
        rad = _mirror_ball_average(img, H, W)
        return dirs, omega, rad.reshape(-1, 3) * env.strength
    h0, w0 = img.shape[:2]
    H, W = min(H, h0), min(W, w0)
    small = projection.downsample_area(img, H, W)
    dirs, omega = texel_quadrature(H, W)
    return dirs, omega, small.reshape(-1, 3) * env.strength


def _mirror_ball_average(img, H, W, sub=4):
    """Mean radiance over each equirect texel of a mirror-ball image (sub^2 nearest lookups)."""
    h0, w0 = img.shape[:2]
    off = (np.arange(sub) + 0.5) / sub
    u = (np.arange(W)[:, None] + off[None, :]).ravel() / W
    v = 1.0 - (np.arange(H)[:, None] + off[None, :]).ravel() / H
    d = projection.equirect_uv_to_direction(u[None, :], v[:, None])      # (H sub, W sub, 3)
    bu, bv = projection.direction_to_mirrorball(d)
    col = np.clip((bu * w0).astype(np.int64), 0, w0 - 1)
    row = np.clip(((1.0 - bv) * h0).astype(np.int64), 0, h0 - 1)
    vals = np.asarray(img[row, col], dtype=np.float64)
    return vals.reshape(H, sub, W, sub, 3).mean(axis=(1, 3))


def _visible_sum(occluded, normals, dirs, weights):
    """Sum over directions of (1 - blocked) * max(N.w, 0) * weights for K vertices.

    normals (K, 3), dirs (T, 3), weights (T, C): returns (K, C).  Only directions
    in each vertex's upper hemisphere are cast (padded to the chunk's widest).
    """
    cos = normals @ dirs.T                                     # (K, T)
    up = cos > 0.0
    counts = up.sum(axis=1)
    K, C = normals.shape[0], weights.shape[1]
    width = int(counts.max(initial=0))
    if width == 0:
        return np.zeros((K, C))
    # column indices of each row's upper directions, padded with its first one
    order = np.argsort(~up, axis=1, kind="stable")[:, :width]
    valid = np.arange(width)[None, :] < counts[:, None]
    order = np.where(valid, order, order[:, :1])
    ray_dirs = dirs[order]                                     # (K, width, 3)
    blocked = occluded(ray_dirs)
    c = np.take_along_axis(cos, order, axis=1) * (valid & ~blocked)
    return np.einsum("kr,krc->kc", c, weights[order])


def exact_reference(scene, objects, resolution=DEFAULT_RESOLUTION, with_color=False,
                    shadowed=True, chunk=CHUNK, depsgraph=None):
    """Brute-force per-vertex integral, no SH: {obj.name: (V, 3) float64}, per stored
    item of the bake (a face corner for a CORNER bake, core.corners), with the
    bake's own ray origins and self-hit rules (geometry.BakeTarget).

    value = albedo * sum_texels L_t V_t max(N.w_t, 0) Omega_t / pi over the
    world image area-averaged to ``resolution`` (H, W) (never upsampled), with
    w = R^T d the world direction of image direction d (the Mapping rotation R)
    and one visibility ray per texel in the vertex's upper hemisphere
    (shadowed=False drops the rays: the unshadowed integral).  A constant world
    is L * (visible share of the cosine lobe, over the same direction set), so
    exactly L unshadowed.  Albedo is materials.vertex_albedo when with_color.
    Rays: about H * W / 2 per vertex (4096 at 64 x 128).

    Not independent of the bake: it shares its ray origins, self-hit and contact
    rules, world reader and albedo, so it measures the SH and sampling error only.
    A test of a geometry feature (origins, contact, layouts), of the world reader
    or of the albedo compares with ``cycles_bake`` instead (tests/test_contact.py
    checks this reference against Cycles where the contact rules decide).
    """
    import bpy
    objects = _mesh_objects(objects)
    try:
        env = world.read_environment(scene)
    except world.WorldError as exc:
        raise ReferenceInputError(str(exc)) from exc
    if env.kind == "CONSTANT":
        dirs, omega = texel_quadrature(*(int(x) for x in resolution))
        radiance = None
        const = np.asarray(env.color, dtype=np.float64) * env.strength
    else:
        d_img, omega, radiance = _environment_texels(env, resolution)
        dirs = d_img @ env.rotation             # rows R^T d
        const = None

    # The geometry gives the evaluated world-space normals (and the rays).
    if depsgraph is None:
        depsgraph = bpy.context.evaluated_depsgraph_get()
    try:
        geo = geometry.SceneGeometry.from_depsgraph(depsgraph)
        targets = [geo.target(o) for o in objects]
    except geometry.GeometryError as exc:
        raise ReferenceInputError(str(exc)) from exc

    never = _never_blocked
    out = {}
    for obj, target in zip(objects, targets):
        normals = target.normals
        nv = target.vertex_count
        values = np.zeros((nv, 3))
        for start in range(0, nv, int(chunk)):
            ids = np.arange(start, min(nv, start + int(chunk)))
            occ = target.occlusion(ids) if shadowed else never
            if const is not None:
                # visible share of the cosine lobe on this direction set, times L
                vis = _visible_sum(occ, normals[ids], dirs, omega[:, None])[:, 0]
                full = np.clip(normals[ids] @ dirs.T, 0.0, None) @ omega
                share = np.divide(vis, full, out=np.zeros_like(vis), where=full > 0)
                values[ids] = share[:, None] * const[None, :]
            elif shadowed:
                values[ids] = _visible_sum(occ, normals[ids], dirs, radiance * omega[:, None]) / math.pi
            else:
                cos = np.clip(normals[ids] @ dirs.T, 0.0, None)
                values[ids] = cos @ (radiance * omega[:, None]) / math.pi
        if with_color:
            albedo, _ = mesh_targets.element_albedo(obj, target)
            values *= albedo
        out[obj.name] = target.placement.to_items(values)
    return out


def _never_blocked(dirs):
    return np.zeros(np.asarray(dirs).shape[:2], dtype=bool)
