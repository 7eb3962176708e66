"""``prt farm-submit``: the .blend and its meshes as Blender sees them, then
submit.run posts the prt-bake job (the parser is command_line/parser.py's)."""
import os

from . import submit


def farm_submit(args):
    """Exit code of farm-submit; submit.FarmError for bad input or a Manager that refuses."""
    import bpy
    if args.file and not os.path.isfile(args.file):
        raise submit.FarmError(f"no such file: {args.file}")
    blend = args.file or bpy.data.filepath
    if not blend:
        raise submit.FarmError("give the .blend to bake (a path on storage the Workers share)")
    blend = os.path.abspath(blend)
    objects = args.objects or selected_meshes(blend if args.file else None)
    output = os.path.abspath(args.output) if args.output else None
    settings = submit.job_settings(blend, objects, args.shares, args.bake_args, output)
    name = args.name or f"PRT bake {os.path.basename(blend)}"
    return submit.run(args.manager, settings, name, args.priority, wait=args.wait, timeout=args.timeout)


def selected_meshes(blend=None):
    """The selected meshes of ``blend`` (opened first) or of the open file, as the
    job's comma-separated ``objects``."""
    import bpy
    if blend:
        bpy.ops.wm.open_mainfile(filepath=blend)
    names = [o.name for o in bpy.context.scene.objects if o.select_get() and o.type == 'MESH']
    if not names:
        raise submit.FarmError("no mesh is selected in the file: give --objects")
    commas = [n for n in names if "," in n]
    if commas:
        raise submit.FarmError(f"the selected mesh '{commas[0]}' has a comma in its name, which a "
                               f"comma-separated list cannot carry: rename it")
    return ",".join(names)
