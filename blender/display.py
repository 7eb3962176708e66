"""What the viewport shows: relit or original colours (attributes + Solid shading)."""
from . import storage


def show(context, objects, which):
    """Make 'RELIT' or 'ORIGINAL' colours active on the baked objects' meshes and
    set the Solid shading colour type of every 3D View to match."""
    for obj in objects:
        storage.show(obj.data, which)
    has_own = any(storage.read_meta(o.data).get("original_active") for o in objects)
    screen = getattr(context, "screen", None)
    for area in (screen.areas if screen else ()):
        if area.type == 'VIEW_3D':
            area.spaces.active.shading.color_type = 'VERTEX' if which == 'RELIT' or has_own else 'MATERIAL'
            area.tag_redraw()
