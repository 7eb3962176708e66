"""Scene builders and snapshots shared by the Blender tests."""
import hashlib
import os

import numpy as np


def on_ci():
    """Whether the tests run under CI (env CI=true, as .ci/run and CI services set):
    there a missing prerequisite fails instead of skipping."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def snapshot(mesh):
    """Everything a bake could touch on a mesh, as comparable plain data."""
    import bpy  # noqa: F401
    attrs = {}
    for a in mesh.attributes:
        n = len(a.data)
        if a.data_type in {'FLOAT_COLOR', 'BYTE_COLOR'}:
            buf = np.empty(n * 4, dtype=np.float32)
            a.data.foreach_get("color", buf)
        elif a.data_type in {'FLOAT_VECTOR'}:
            buf = np.empty(n * 3, dtype=np.float32)
            a.data.foreach_get("vector", buf)
        elif a.data_type in {'FLOAT', 'INT', 'BOOLEAN'}:
            buf = np.empty(n, dtype=np.float64)
            a.data.foreach_get("value", buf)
        else:
            buf = np.zeros(0)
        attrs[a.name] = (a.domain, a.data_type, hashlib.sha1(buf.tobytes()).hexdigest())
    ca = mesh.color_attributes
    return {
        "attributes": attrs,
        "props": {k: str(mesh[k]) for k in mesh.keys()},
        "active_color": ca.active_color_name if ca.active_color is not None else None,
        "render_color_index": ca.render_color_index,
        "counts": (len(mesh.vertices), len(mesh.edges), len(mesh.polygons)),
    }


def bm_mesh(name, build, smooth=True):
    """A mesh built by ``build(bm)`` on a new bmesh; smooth (vertex normals, the POINT
    layout) unless ``smooth`` is False (flat faces: the CORNER layout, core.corners)."""
    import bmesh
    import bpy
    bm = bmesh.new()
    build(bm)
    for f in bm.faces:
        f.smooth = smooth
    me = bpy.data.meshes.new(name)
    bm.to_mesh(me)
    bm.free()
    return me


def delete_first_vertex(obj):
    """A topology edit after a bake: the mesh's first vertex deleted (bmesh)."""
    import bmesh
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bm.verts.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.verts[0]], context='VERTS')
    bm.to_mesh(obj.data)
    bm.free()
    obj.data.update()


def suzanne_scene(ext, grid, hdri="forest"):
    """The demo's Suzanne over a ground of ``grid`` x ``grid`` under a bundled HDRI,
    both selected, in an empty home file: (context, [suzanne, ground])."""
    import bpy
    demo = module(ext, "demo_scene")
    bpy.ops.wm.read_homefile(use_empty=True)
    suzanne, ground = demo.suzanne_over_plane(0, grid=grid)
    demo.make_world(bpy.context.scene, demo.bundled_hdri(hdri))
    select_only(bpy.context, [suzanne, ground])
    return bpy.context, [suzanne, ground]


def link_object(name, mesh, location=(0, 0, 0), scale=(1, 1, 1), collection=None):
    """A new object of ``mesh`` linked into ``collection`` (the scene's by default)."""
    import bpy
    obj = bpy.data.objects.new(name, mesh)
    (collection or bpy.context.scene.collection).objects.link(obj)
    obj.location = location
    obj.scale = scale
    return obj


def equirect_directions(H, W):
    """Texel-centre directions (H, W, 3) of an H x W equirect map, from the README's
    mapping (azimuth pi - 2 pi u, elevation (v - 0.5) pi, row 0 at the top), written
    out here rather than taken from core.projection."""
    u = (np.arange(W) + 0.5) / W
    v = 1.0 - (np.arange(H) + 0.5) / H
    phi = np.pi - 2.0 * np.pi * u
    el = (v - 0.5) * np.pi
    return np.stack(np.broadcast_arrays(np.cos(el)[:, None] * np.cos(phi)[None],
                                        np.cos(el)[:, None] * np.sin(phi)[None],
                                        np.sin(el)[:, None]), axis=-1)


def ensure_node_tree(idblock):
    if getattr(idblock, "node_tree", None) is None:
        idblock.use_nodes = True
    return idblock.node_tree


def constant_world(scene, rgb=(1.0, 1.0, 1.0), strength=1.0):
    import bpy
    world = bpy.data.worlds.new("Constant")
    scene.world = world
    ensure_node_tree(world)
    bg = next(n for n in world.node_tree.nodes if n.type == 'BACKGROUND')
    bg.inputs["Color"].default_value = (*rgb, 1.0)
    bg.inputs["Strength"].default_value = strength
    return world


def image_world(scene, image, strength=1.0):
    """World Output <- Background (Strength) <- Environment Texture (image)."""
    import bpy
    world = bpy.data.worlds.new("Image")
    scene.world = world
    nt = ensure_node_tree(world)
    bg = next(n for n in nt.nodes if n.type == 'BACKGROUND')
    bg.inputs["Strength"].default_value = strength
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.image = image
    nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    return world


def diffuse_material(obj, rgb, name=None):
    """Append a material that is one Diffuse BSDF of colour rgb (the bake's albedo is
    exactly rgb) to obj; returns it."""
    import bpy
    mat = bpy.data.materials.new(name or obj.name + "Diffuse")
    nt = ensure_node_tree(mat)
    for n in list(nt.nodes):
        if n.bl_idname != "ShaderNodeOutputMaterial":
            nt.nodes.remove(n)
    out = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    d = nt.nodes.new("ShaderNodeBsdfDiffuse")
    d.inputs["Color"].default_value = (*rgb, 1.0)
    nt.links.new(d.outputs["BSDF"], out.inputs["Surface"])
    obj.data.materials.append(mat)
    return mat


def uv_sphere(name="Sphere", segments=24, rings=12, radius=1.0, location=(0, 0, 0), color=None):
    import bpy
    bpy.ops.mesh.primitive_uv_sphere_add(segments=segments, ring_count=rings, radius=radius,
                                         location=location)
    obj = bpy.context.object
    obj.name = name
    bpy.ops.object.shade_smooth()
    if color is not None:
        mat = bpy.data.materials.new(name + "Mat")
        ensure_node_tree(mat)
        bsdf = next(n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
        bsdf.inputs["Base Color"].default_value = (*color, 1.0)
        obj.data.materials.append(mat)
    return obj


def select_only(context, objects):
    for o in context.scene.objects:
        o.select_set(o in objects)
    if objects:
        context.view_layer.objects.active = objects[0]


def relit_colors(mesh, name="prt_relit"):
    attr = mesh.color_attributes[name]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)[:, :3].astype(np.float64)


def fast_uv_sphere(name, segments, rings):
    """A UV sphere (segments x (rings - 1) + 2 vertices, quads and pole triangles)
    built with foreach_set: Blender's primitive takes ~16 s at 100k vertices."""
    S, R = int(segments), int(rings)
    theta = np.arange(1, R) * np.pi / R
    phi = np.arange(S) * 2 * np.pi / S
    ring = np.stack([np.sin(theta)[:, None] * np.cos(phi), np.sin(theta)[:, None] * np.sin(phi),
                     np.broadcast_to(np.cos(theta)[:, None], (R - 1, S))], axis=-1).reshape(-1, 3)
    co = np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]])
    top, bottom = 0, len(co) - 1
    vid = 1 + np.arange((R - 1) * S).reshape(R - 1, S)
    nxt = np.roll(vid, -1, axis=1)
    quads = np.stack([vid[:-1], vid[1:], nxt[1:], nxt[:-1]], axis=-1).reshape(-1, 4)
    tri_top = np.stack([np.full(S, top), vid[0], nxt[0]], axis=-1)
    tri_bot = np.stack([vid[-1], np.full(S, bottom), nxt[-1]], axis=-1)
    loops = np.concatenate([tri_top.ravel(), quads.ravel(), tri_bot.ravel()]).astype(np.int32)
    sizes = np.concatenate([np.full(S, 3), np.full(len(quads), 4), np.full(S, 3)])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32)
    import bpy
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(co))
    me.vertices.foreach_set("co", co.astype(np.float32).ravel())
    me.loops.add(len(loops))
    me.loops.foreach_set("vertex_index", loops)
    me.polygons.add(len(sizes))
    me.polygons.foreach_set("loop_start", starts)
    me.update(calc_edges=True)
    return me


#: Where each module of the extension lives (see docs/design.md), by its short name.
MODULES = {
    **{n: "blender." + n for n in ("world", "world_nodes", "world_images", "world_tree",
                                   "world_render", "geometry",
                                   "materials", "storage", "compat", "progress", "display",
                                   "cache", "files", "linked", "material_nodes", "texture_images", "targets",
                                   "evaluated", "rays", "bake_target", "casting")},
    **{n: "bake." + n for n in ("job", "settings", "errors", "results", "lighting", "shadowed", "suns",
                                "bounces", "fingerprint", "parts", "estimate", "relight_job",
                                "early_stop")},
    **{n: "evaluation." + n for n in ("benchmark", "references", "demo_scene", "worlds")},
    "live": "live", "properties": "properties", "cli": "cli",
}


def modules(ext, *names):
    """A namespace of the extension's modules ``names`` (as for ``module``), each
    under the last part of its name: ``modules(ext, "world", "core.sh").sh``."""
    import types
    return types.SimpleNamespace(**{n.rsplit(".", 1)[-1]: module(ext, n) for n in names})


def module(ext, name):
    """The extension's module ``name`` (a short name from MODULES, or a dotted path
    inside the package such as ``core.sh``)."""
    import importlib
    return importlib.import_module(f"{ext.__name__}.{MODULES.get(name, name)}")
