"""The contact rules 3 to 5 of blender/contact.py, applied to texels (a lightmap's
bake elements, texel_target.TexelTarget).

A texel is a point inside one triangle of its face, with the normal the render
shades with there (texel_target.py), so the vertex rules reduce to tests at that
one point, with contact.py's thresholds (``ON_SURFACE``, ``FACE_TO_FACE``,
``REACH``, ``EDGE_ON``; the same names, the same meaning):

* **Pressed** (rule 3): a surface of another object lies within ``ON_SURFACE``
  ray offsets of the texel's point and faces it (normals at least 120 degrees
  apart): the bottom face of a cube resting on the floor, and the floor's texels
  under it.  Every ray would start inside the contact: the texel is blocked in
  every direction (zero transfer, no sun), as a pressed vertex is.  Without this
  a cube's bottom face was lit by the world's lower half through the floor,
  where nothing can ever see it.
* **Behind** (rule 4): a surface the texel faces lies within ``REACH`` offsets
  (a face hovering less than the ray offset over the floor): the origin is moved
  back in front of that surface, one offset above it, unless the point itself is
  behind it (a surface passing through another sees what is behind).
* **Edge-on** (rule 5): the point lies on a surface it does not face (a side
  face's texel within a quarter offset of the floor): the origin is moved one
  offset in front of that surface.

Which texels are tested: those inside another object's box grown by the reach,
as for smooth (POINT) vertices in contact.py, and only other objects' triangles
count, so a texel bake that touches nothing costs nothing more and bakes bit for
bit as before.  Self-contact (one mesh lying on itself) is not looked for on
texels, as for POINT vertices.

``texel_contact(target)`` returns (pressed (E,) bool, the facing triangle of each
pressed texel (E,) int64, origin shifts (E, 3) or None).
"""
import numpy as np
from mathutils import Vector

from .contact import EDGE_ON, FACE_TO_FACE, ON_SURFACE, REACH, near_other_objects

#: The triangle index a miss has (geometry.SENTINEL): never a surface.
_SENTINEL = 0


def texel_contact(target, own_box):
    """(pressed, pressed triangles, shifts or None) of a TexelTarget (module doc)."""
    count = target.vertex_count
    pressed = np.zeros(count, dtype=bool)
    facing_tri = np.zeros(count, dtype=np.int64)
    ids = near_other_objects(target, target.scene, own_box)
    if not ids.size:
        return pressed, facing_tri, None
    start, stop = target.triangle_range
    near = target.scene.bvh.find_nearest_range
    shifts = np.zeros((count, 3))
    reach_on, reach = ON_SURFACE, REACH
    for i, n, p, off in zip(ids.tolist(), target.normals[ids].tolist(), target.positions[ids].tolist(),
                            target.offsets[ids].tolist()):
        n, p = Vector(n), Vector(p)
        surfaces = []               # (cosine with n, location, unit normal, triangle, distance)
        for loc, normal, idx, dist in near(p, reach * off):
            if idx == _SENTINEL or start <= idx < stop:
                continue            # a miss, or this object's own triangles
            d = normal.dot(n)
            if d < ON_SURFACE:
                surfaces.append((d, loc, normal, idx, dist))
        if not surfaces:
            continue
        on = [s for s in surfaces if s[4] <= reach_on * off]
        touching = [s for s in on if s[0] < FACE_TO_FACE]
        if touching:                # rule 3
            pressed[i] = True
            facing_tri[i] = min(touching, key=lambda s: s[0])[3]
            continue
        origin = p + n * off
        shift = Vector((0.0, 0.0, 0.0))
        for d, loc, n_s, _, _ in on:            # rule 5: edge-on surfaces the point lies on
            if d < -EDGE_ON:
                continue
            height = (origin + shift - loc).dot(n_s)
            if -ON_SURFACE * off <= height < ON_SURFACE * off:
                shift += (off - height) * n_s
        faced = [s for s in surfaces if s[0] < -EDGE_ON]
        if faced:                               # rule 4: in front of the most opposed one
            _, loc, n_s, _, _ = min(faced, key=lambda s: s[0])
            if (p - loc).dot(n_s) >= -ON_SURFACE * off:
                height = (origin + shift - loc).dot(n_s)
                if height < off:
                    shift += (off - height) * n_s
        shifts[i] = shift
    target.count_rays(cast=len(ids))
    return pressed, facing_tri, (shifts if shifts.any() else None)
