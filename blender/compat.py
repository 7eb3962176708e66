"""The one place where Blender versions differ (4.2 LTS .. 5.x).

Every difference here was found by running the same code on bpy 4.2.23, 4.5.17,
5.0.1, 5.1.2, 5.2.4 and 5.3.1. Differences that need no code (measured, so
nobody has to re-check them):

* ``mesh.color_attributes`` lists attributes grouped by domain (POINT before
  CORNER) up to 5.0, in creation order from 5.1. Code here looks attributes up
  by name and never by position.
* ``mathutils.Color`` has no ``from_acescg_to_scene_linear`` or
  ``from_rec2020_linear_to_scene_linear`` in 4.2; images in those spaces are
  then read through Blender's loader, which converts them itself.
* ``World.use_nodes`` and ``Material.use_nodes`` are deprecated in 5.x (see
  ensure_node_tree, uses_nodes).
* The Sky Texture (measured on 4.2.23 and 5.3.1): 4.2 has ``sky_type``
  PREETHAM, HOSEK_WILKIE and NISHITA (the default); 5.3 has
  SINGLE_SCATTERING (4.2's NISHITA), MULTIPLE_SCATTERING (the default),
  PREETHAM and HOSEK_WILKIE.  The sun-disc types (NISHITA; SINGLE_ and
  MULTIPLE_SCATTERING) have ``sun_disc``, ``sun_size``, ``sun_intensity``,
  ``sun_elevation``, ``sun_rotation``, ``altitude``, ``air_density``,
  ``ozone_density`` and 4.2's ``dust_density``, named ``aerosol_density`` in
  5.3; ``altitude`` defaults to 0 in 4.2 and 100 in 5.3.  PREETHAM and
  HOSEK_WILKIE use ``sun_direction`` and ``turbidity`` (and ground_albedo)
  and ignore ``sun_rotation``.  In both versions a sun-disc sky with
  ``sun_rotation`` phi is the sky at 0 turned about Z: L_phi(w) = L_0(Rz(phi) w)
  (rendered, within the render's noise), with the sun at +Y for rotation 0.
  See sky_types_with_sun_disc.
* bpy *as a Python module* (not Blender itself) before 5.0 fails in its own
  exit code once a property with a Python ``update`` callback was registered
  (even if unregistered again), or while a Python function is in
  ``bpy.app.handlers`` or ``bpy.app.timers``: 4.2.23 dies with SIGSEGV, 4.5.17
  hangs; 5.0 and later exit cleanly. ``exit_process`` is the way out of a
  script or test run for that reason.
"""
import os
import sys

import bpy


def version():
    return tuple(bpy.app.version)


def ensure_node_tree(idblock):
    """Node tree of a world or material. 5.x creates it with the ID; 4.2 creates it
    when use_nodes is switched on (use_nodes is deprecated in 5.x, so it is only
    touched when there is no tree)."""
    if getattr(idblock, "node_tree", None) is None:
        idblock.use_nodes = True
    return idblock.node_tree


def uses_nodes(idblock):
    """Whether Cycles renders a material's node tree: ``use_nodes`` in 4.x; always
    in 5.x, where the property is deprecated (reading it warns) and a tree is
    always used."""
    if version() >= (5, 0, 0):
        return True
    return bool(getattr(idblock, "use_nodes", True))


def sky_types_with_sun_disc():
    """The Sky Texture types with a sun disc turned by ``sun_rotation`` (see
    the module doc): every type this Blender has except PREETHAM and
    HOSEK_WILKIE (NISHITA in 4.2; SINGLE_SCATTERING and MULTIPLE_SCATTERING in 5.x)."""
    prop = bpy.types.ShaderNodeTexSky.bl_rna.properties["sky_type"]
    return frozenset(e.identifier for e in prop.enum_items) - {"PREETHAM", "HOSEK_WILKIE"}


def cycles_premultiplied_alpha_modes(is_float):
    """Image alpha modes whose colour Cycles multiplies by alpha when an
    Environment Texture samples the image.

    Measured with uniform maps of alpha 0.5 against a Cycles DIFFUSE bake:

    * from 5.1: byte and float images, Straight only (a byte image's codes,
      floor(c a / 255), before linearising);
    * 4.2 to 5.0: byte images Straight *and* Premultiplied (the stored codes
      are multiplied again), float images never (Straight EXRs render with
      their stored colour, although ``image.pixels`` holds it premultiplied).
    """
    if version() >= (5, 1, 0):
        return frozenset({"STRAIGHT"})
    return frozenset() if is_float else frozenset({"STRAIGHT", "PREMUL"})


def cycles_default_surface_is_principled():
    """What an empty material slot renders with in Cycles: a default Principled
    BSDF (Base Color 0.8, so DIFFUSE COLOR 0.770) from 5.0, a plain diffuse 0.8
    before (measured DIRECT+COLOR bakes: 0.800 on 4.2.23 and 4.5.17, 0.770 on
    5.0.1 to 5.3.1)."""
    return version() >= (5, 0, 0)


def crashes_at_exit():
    """True where this bpy module segfaults at interpreter exit after add-ons
    registered Python callbacks (see module doc): the bpy module before 5.0."""
    return not bpy.app.binary_path and version() < (5, 0, 0)


def exit_process(code):
    """End a script run with exit status code: sys.exit, except where the bpy
    module would crash at exit, where stdout and stderr are flushed and the
    process ends without interpreter finalisation (nothing of ours is pending
    then: files are written and closed by the time a command returns)."""
    code = int(code or 0)
    if crashes_at_exit():
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:
                pass
        os._exit(code)
    sys.exit(code)
