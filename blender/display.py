"""What the viewport shows: relit or original colours (attributes + Solid shading);
for lightmaps (blender/lightmap_store.py) the PRT Mix Shader that Use in Material
put over the material's own shader (Fac 1 relit, 0 original)."""
from . import lightmap_store, materials, storage


def showing(obj):
    """'RELIT' or 'ORIGINAL': what a baked object shows now."""
    meta = storage.read_meta(obj.data) if storage.is_baked(obj.data) else lightmap_store.read_meta(obj.data)
    return (meta or {}).get("display", 'RELIT')


def show_lightmap(obj, which):
    """Relit or original on a lightmap-baked object: the Fac of its PRT mixes."""
    for slot in obj.material_slots:
        tree = slot.material.node_tree if slot.material is not None else None
        for node in (tree.nodes if tree is not None else ()):
            if node.name.startswith(materials.RELIT_MIX):
                node.inputs["Fac"].default_value = 1.0 if which == 'RELIT' else 0.0
    lightmap_store.update_meta(obj.data, display=which)


def show(context, objects, which):
    """Make 'RELIT' or 'ORIGINAL' colours active on the baked objects' meshes and
    set the Solid shading colour type of every 3D View to match."""
    for obj in objects:
        if lightmap_store.is_baked(obj.data):
            show_lightmap(obj, which)
    objects = [o for o in objects if storage.is_baked(o.data)]
    if not objects:
        return
    for obj in objects:
        storage.show(obj.data, which)
    has_own = any(storage.read_meta(o.data).get("original_active") for o in objects)
    screen = getattr(context, "screen", None)
    for area in (screen.areas if screen else ()):
        if area.type == 'VIEW_3D':
            area.spaces.active.shading.color_type = 'VERTEX' if which == 'RELIT' or has_own else 'MATERIAL'
            area.tag_redraw()
