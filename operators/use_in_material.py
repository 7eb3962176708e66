"""prt.use_in_material: make renders (Eevee and Cycles) show the relit colours.

``prt_relit`` is outgoing radiance (albedo x irradiance / pi, what a Cycles
DIFFUSE bake gives), so it is shown as light, not lit again: a Color Attribute
node reading ``prt_relit`` feeds an Emission shader of strength 1, and a Mix
Shader (Fac 1) puts it over whatever the material's output had before::

    your surface shader --> Mix Shader [1]
    Color Attribute (prt_relit) --> Emission --> Mix Shader [2] --> Material Output . Surface

A material whose albedo a texture drives (a linked Principled Base Color or
Diffuse Color) is wired through the lighting alone instead, so that it renders
textured at full resolution and PRT-lit: ``prt_irradiance`` (the relit colour
before the albedo) times the material's own colour chain, linked from the very
socket that feeds the shader, with the diffuse closure's weight (Principled:
x0.9626 at the defaults, blender/materials.py) as the Emission's strength::

    Color Attribute (prt_irradiance) --> Mix (Multiply, Factor 1) [A]
    your Base Color chain -------------> Mix [B] --> Emission --> Mix Shader [2]

Its Emission then equals ``prt_relit`` wherever the chain is read per corner,
and between the corners it follows the texture.

Nothing of the user's tree is removed or changed: their shader stays linked,
into the Mix's first input (Fac 0 shows it again), and the albedo PRT reads
(blender/materials.py) looks through this Mix to it.  An output
whose Surface was unlinked gets the Emission directly.  Every Material Output
that Cycles or Eevee would render is wired.  Running it again changes nothing;
``remove=True`` (or Ctrl-Z: the operator is one undo step) puts the old link
back and deletes exactly the nodes it added (named "PRT Relit ...").

A lightmap-baked object (Bake to Image, docs/lightmaps.md) is wired the same
way, an Image Texture of its relit (or irradiance) image on the lightmap's UV
map (Linear, EXTEND) in place of the Color Attribute, the UVs mapped into the
object's rectangle of its atlas (blender/atlas_nodes.py); a material it shares
with another object is left alone with a warning (it cannot show two images),
unless every object using it is in the same atlas image.

A material also used by an unbaked object is left alone with a warning (that
object has no ``prt_relit`` and would render black); an empty slot gets a new
material with Blender's default Principled BSDF under the mix (the albedo PRT
reads stays that of Cycles' default surface); an object without slots gets an
emission-only material.  Note that the wired objects emit: in Cycles they also
light their surroundings.
"""
import bpy
from bpy.props import BoolProperty

from ..blender import atlas_nodes, lightmap_atlas, lightmap_store, linked, material_nodes, materials, storage
from ..blender.world_nodes import input_socket
from ..blender.compat import ensure_node_tree

PREFIX = "PRT Relit"
ATTRIBUTE_NODE = f"{PREFIX} Attribute"
EMISSION_NODE = f"{PREFIX} Emission"
MULTIPLY_NODE = f"{PREFIX} Multiply"
MIX_NODE = materials.RELIT_MIX          # materials looks through it to the user shader
UV_NODE = f"{PREFIX} UV"


def _ours(node):
    return node.name.startswith(PREFIX)


def render_outputs(tree):
    """The Material Output nodes Cycles and Eevee render (a specific target before
    ALL, then the active one, then the first: Blender's rule)."""
    outs = [n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial"]
    chosen = []
    for engine in ('CYCLES', 'EEVEE'):
        cands = [n for n in outs if n.target in (engine, 'ALL')]
        if not cands:
            continue
        cands.sort(key=lambda n: (n.target != engine, not n.is_active_output))
        if cands[0] not in chosen:
            chosen.append(cands[0])
    return chosen


def _surface_source(out):
    links = [lk for lk in out.inputs["Surface"].links if not lk.is_muted]
    return links[0].from_socket if links else None


def is_wired(material):
    tree = material.node_tree if material is not None else None
    if tree is None:
        return False
    outs = render_outputs(tree)
    return bool(outs) and all((src := _surface_source(o)) is not None and _ours(src.node) for o in outs)


def _textured_source(material):
    """(the output socket that feeds the material's albedo input, the closure
    weight) when a texture or any node drives it; None for a plain colour."""
    found = materials.albedo_source(material)
    if found is None:
        return None
    try:
        src = material_nodes.linked_from(found[1])
    except material_nodes.Unreadable:            # an invalid link: render prt_relit as before
        return None
    return None if src is None else (src, found[2])


def _source_node(nodes, lightmap):
    """The node the relit colour comes from: a Color Attribute, or for a lightmap
    (relit image, irradiance image, UV map) an Image Texture (linear, EXTEND: the
    border texels beyond the image) on the lightmap's UV map."""
    kind = "ShaderNodeVertexColor" if lightmap is None else "ShaderNodeTexImage"
    node = atlas_nodes.ensure_node(nodes, ATTRIBUTE_NODE, kind)
    if lightmap is not None:
        node.interpolation, node.extension = 'Linear', 'EXTEND'
        uv = nodes.get(UV_NODE) or nodes.new("ShaderNodeUVMap")
        uv.name = uv.label = UV_NODE
        uv.uv_map = lightmap[2]
        # its rectangle in an atlas (the identity for an image of its own)
        atlas_nodes.add_transform(nodes.id_data, uv, node)
    return node


def wire(material, attribute=storage.RELIT, textured=True, lightmap=None):
    """Wire the relit colours into the material (see module doc): ``attribute``
    into the Emission, or, where a node chain drives the albedo (and
    ``textured``: its meshes have ``prt_irradiance``), ``prt_irradiance`` times
    that chain; ``lightmap`` (relit image, irradiance image, UV map name): the
    images instead of the attributes. Returns False if it already was."""
    if is_wired(material):
        return False
    tree = ensure_node_tree(material)
    nodes, links = tree.nodes, tree.links
    textured = _textured_source(material) if textured and attribute == storage.RELIT else None
    outs = render_outputs(tree)
    if not outs:
        out = nodes.new("ShaderNodeOutputMaterial")
        out.location = (300.0, 0.0)
        outs = [out]
    attr = _source_node(nodes, lightmap)
    if lightmap is None:
        attr.layer_name = attribute if textured is None else storage.IRRADIANCE
    else:
        attr.image = lightmap[0] if textured is None else lightmap[1]
    emit = nodes.get(EMISSION_NODE) or nodes.new("ShaderNodeEmission")
    emit.name = emit.label = EMISSION_NODE
    emit.inputs["Strength"].default_value = 1.0 if textured is None else float(textured[1])
    x, y = outs[0].location
    if not emit.inputs["Color"].is_linked and textured is None:
        links.new(attr.outputs["Color"], emit.inputs["Color"])
    elif not emit.inputs["Color"].is_linked:
        mul = nodes.get(MULTIPLY_NODE) or nodes.new("ShaderNodeMix")
        mul.name = mul.label = MULTIPLY_NODE
        mul.data_type, mul.blend_type, mul.clamp_result = 'RGBA', 'MULTIPLY', False
        input_socket(mul, "Factor_Float").default_value = 1.0
        links.new(attr.outputs["Color"], input_socket(mul, "A_Color"))
        links.new(textured[0], input_socket(mul, "B_Color"))
        links.new(next(o for o in mul.outputs if o.identifier == "Result_Color"), emit.inputs["Color"])
        mul.location = (x - 560.0, y - 120.0)
    attr.location, emit.location = (x - 760.0, y - 260.0), (x - 360.0, y - 220.0)
    if lightmap is not None:
        atlas_nodes.add_transform(tree, nodes[UV_NODE], attr)
    for out in outs:
        src = _surface_source(out)
        if src is not None and _ours(src.node):
            continue
        surface = out.inputs["Surface"]
        if src is None:
            links.new(emit.outputs["Emission"], surface)
            continue
        mix = nodes.new("ShaderNodeMixShader")
        mix.name = mix.label = MIX_NODE
        mix.location = (out.location.x - 180.0, out.location.y)
        mix.inputs["Fac"].default_value = 1.0
        links.new(src, mix.inputs[1])
        links.new(emit.outputs["Emission"], mix.inputs[2])
        links.new(mix.outputs["Shader"], surface)
    return True


def unwire(material):
    """Undo ``wire``: the outputs get their old Surface link back and the added
    nodes go; returns False if there was nothing to undo."""
    tree = material.node_tree if material is not None else None
    if tree is None:
        return False
    ours = [n for n in tree.nodes if _ours(n)]
    if not ours:
        return False
    for out in [n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial"]:
        src = _surface_source(out)
        if src is None or not _ours(src.node):
            continue
        node = src.node
        prior = None
        if node.bl_idname == "ShaderNodeMixShader":
            first = [lk for lk in node.inputs[1].links if not lk.is_muted]
            prior = first[0].from_socket if first else None
        for lk in list(out.inputs["Surface"].links):
            tree.links.remove(lk)
        if prior is not None:
            tree.links.new(prior, out.inputs["Surface"])
    for node in ours:
        tree.nodes.remove(node)
    return True


def _baked(obj):
    return storage.is_baked(obj.data) or lightmap_store.is_baked(obj.data)


def _lightmap(obj):
    """(relit image, irradiance image, UV map) of a lightmap-baked object, else None."""
    if not lightmap_store.is_baked(obj.data):
        return None
    meta = lightmap_store.read_meta(obj.data)
    relit, irradiance = lightmap_store.images(obj.data, meta)
    if relit is not None:
        lightmap_atlas.set_rectangle(obj.data, meta)     # a bake from before atlases has none
    return (relit, irradiance, meta["uv_map"]) if relit is not None else None


def _one_image(material, users):
    """Whether every lightmapped user of ``material`` shows the same atlas image on
    the same UV map (then one material serves them all, each its own rectangle)."""
    found = [_lightmap(o) for o in users]
    if not all(found):
        return False
    metas = [lightmap_store.read_meta(o.data) for o in users]
    return all(lightmap_atlas.placement(m) for m in metas) and len({(f[0].name, f[2]) for f in found}) == 1


def _material_users(material):
    return [o for o in bpy.data.objects if o.type == 'MESH'
            and any(s.material is material for s in o.material_slots)]


def _new_material(obj, with_default_surface):
    mat = bpy.data.materials.new(f"{PREFIX} {obj.name}")
    tree = ensure_node_tree(mat)
    if not with_default_surface:
        for node in [n for n in tree.nodes if n.bl_idname != "ShaderNodeOutputMaterial"]:
            tree.nodes.remove(node)
    return mat


class PRT_OT_use_in_material(bpy.types.Operator):
    bl_idname = "prt.use_in_material"
    bl_label = "Use in Material"
    bl_description = ("Render the relit colours: wire 'prt_relit' (Color Attribute > Emission, "
                      "mixed over your shader; textured materials: 'prt_irradiance' times their "
                      "own Base Color) into the selected baked objects' materials")
    bl_options = {'REGISTER', 'UNDO'}

    remove: BoolProperty(name="Remove", default=False,
                         description="Take the PRT nodes out again and restore the old links")

    def execute(self, context):
        objs = [o for o in context.selected_objects if o.type == 'MESH' and _baked(o)]
        if not objs:
            self.report({'ERROR'}, "No baked mesh is selected: bake first, then select it")
            return {'CANCELLED'}
        changed, skipped, not_saved = [], [], []
        baked_ids = {o.as_pointer() for o in bpy.data.objects if o.type == 'MESH' and _baked(o)}
        for obj in objs:
            if linked.not_saved(obj.data):      # its slots and materials cannot be changed here
                not_saved.append(f"'{obj.name}' ({linked.not_saved(obj.data)})")
                continue
            if self.remove:
                changed += [s.material.name for s in obj.material_slots if s.material is not None
                            and not linked.not_saved(s.material) and unwire(s.material)]
                continue
            if not obj.material_slots:
                obj.data.materials.append(_new_material(obj, with_default_surface=False))
            for slot in obj.material_slots:
                if slot.material is None:
                    slot.material = _new_material(obj, with_default_surface=True)
                mat = slot.material
                if linked.not_saved(mat):
                    not_saved.append(f"'{mat.name}' ({linked.not_saved(mat)})")
                    continue
                others = [o.name for o in _material_users(mat) if o.as_pointer() not in baked_ids]
                if others:
                    skipped.append(f"'{mat.name}' (also used by unbaked {', '.join(sorted(others))})")
                    continue
                lightmap = _lightmap(obj)
                if lightmap is not None or any(_lightmap(o) for o in _material_users(mat)):
                    sharing = [o.name for o in _material_users(mat) if o is not obj]
                    if sharing and not _one_image(mat, _material_users(mat)):
                        # an image of its own, or another atlas: the material shows one image
                        skipped.append(f"'{mat.name}' (its lightmap is '{obj.name}''s own image, and "
                                       f"{', '.join(sorted(sharing))} use the material too)")
                        continue
                if lightmap is not None:
                    if wire(mat, lightmap=lightmap):
                        changed.append(mat.name)
                    continue
                # a bake from before prt_irradiance existed renders prt_relit until relit
                lit = all(storage.IRRADIANCE in o.data.color_attributes for o in _material_users(mat))
                if wire(mat, textured=lit):
                    changed.append(mat.name)
        if skipped:
            self.report({'WARNING'}, "Left alone, they would render black on unbaked objects: "
                                     + "; ".join(skipped) + ". Give the baked object its own material")
        if not_saved:
            self.report({'WARNING'}, "Left alone, changes to them would not be saved in this file: "
                                     + "; ".join(not_saved) + ". Make them local first (Object > "
                                     "Relations > Make Local)")
        verb = "Removed PRT nodes from" if self.remove else "Wired prt_relit into"
        self.report({'INFO'}, f"{verb} {len(changed)} material(s)")
        return {'FINISHED'}


classes = (PRT_OT_use_in_material,)
