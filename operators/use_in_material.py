"""prt.use_in_material: make renders (Eevee and Cycles) show the relit colours.

``prt_relit`` is outgoing radiance (albedo x irradiance / pi, what a Cycles
DIFFUSE bake gives), so it is shown as light, not lit again: a Color Attribute
node reading ``prt_relit`` feeds an Emission shader of strength 1, and a Mix
Shader (Fac 1) puts it over whatever the material's output had before::

    your surface shader --> Mix Shader [1]
    Color Attribute (prt_relit) --> Emission --> Mix Shader [2] --> Material Output . Surface

Nothing of the user's tree is removed or changed: their shader stays linked,
into the Mix's first input (Fac 0 shows it again), and the albedo PRT reads
(blender/materials.py) looks through this Mix to it.  An output
whose Surface was unlinked gets the Emission directly.  Every Material Output
that Cycles or Eevee would render is wired.  Running it again changes nothing;
``remove=True`` (or Ctrl-Z: the operator is one undo step) puts the old link
back and deletes exactly the nodes it added (named "PRT Relit ...").

A material also used by an unbaked object is left alone with a warning (that
object has no ``prt_relit`` and would render black); an empty slot gets a new
material with Blender's default Principled BSDF under the mix (the albedo PRT
reads stays that of Cycles' default surface); an object without slots gets an
emission-only material.  Note that the wired objects emit: in Cycles they also
light their surroundings.
"""
import bpy
from bpy.props import BoolProperty

from ..blender import linked, materials, storage
from ..blender.compat import ensure_node_tree

PREFIX = "PRT Relit"
ATTRIBUTE_NODE = f"{PREFIX} Attribute"
EMISSION_NODE = f"{PREFIX} Emission"
MIX_NODE = materials.RELIT_MIX          # materials looks through it to the user shader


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


def wire(material, attribute=storage.RELIT):
    """Wire ``attribute`` into the material (see module doc); returns False if it
    already was."""
    if is_wired(material):
        return False
    tree = ensure_node_tree(material)
    nodes, links = tree.nodes, tree.links
    outs = render_outputs(tree)
    if not outs:
        out = nodes.new("ShaderNodeOutputMaterial")
        out.location = (300.0, 0.0)
        outs = [out]
    attr = nodes.get(ATTRIBUTE_NODE) or nodes.new("ShaderNodeVertexColor")
    attr.name = attr.label = ATTRIBUTE_NODE
    attr.layer_name = attribute
    emit = nodes.get(EMISSION_NODE) or nodes.new("ShaderNodeEmission")
    emit.name = emit.label = EMISSION_NODE
    emit.inputs["Strength"].default_value = 1.0
    if not emit.inputs["Color"].is_linked:
        links.new(attr.outputs["Color"], emit.inputs["Color"])
    x, y = outs[0].location
    attr.location, emit.location = (x - 560.0, y - 260.0), (x - 360.0, y - 220.0)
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
                      "mixed over your shader) into the selected baked objects' materials")
    bl_options = {'REGISTER', 'UNDO'}

    remove: BoolProperty(name="Remove", default=False,
                         description="Take the PRT nodes out again and restore the old links")

    def execute(self, context):
        objs = [o for o in context.selected_objects if o.type == 'MESH' and storage.is_baked(o.data)]
        if not objs:
            self.report({'ERROR'}, "No baked mesh is selected: bake first, then select it")
            return {'CANCELLED'}
        changed, skipped, not_saved = [], [], []
        baked_ids = {o.as_pointer() for o in bpy.data.objects
                     if o.type == 'MESH' and storage.is_baked(o.data)}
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
                if wire(mat):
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
