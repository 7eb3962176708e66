"""``prt farm-submit``: the .blend and its meshes as Blender sees them, then
submit.run posts the prt-bake job (the parser is cli.py's)."""
import os

from . import submit


def farm_submit(args):
    """Exit code of farm-submit; submit.FarmError for bad input or a Manager that refuses."""
    import bpy
    if args.file and not os.path.isfile(args.file):
        raise submit.FarmError(f"no such file: {args.file}")
    objects = args.objects
    if not objects:
        if args.file:
            bpy.ops.wm.open_mainfile(filepath=os.path.abspath(args.file))
        names = [o.name for o in bpy.context.scene.objects if o.select_get() and o.type == 'MESH']
        if not names:
            raise submit.FarmError("no mesh is selected in the file: give --objects")
        commas = [n for n in names if "," in n]
        if commas:
            raise submit.FarmError(f"the selected mesh '{commas[0]}' has a comma in its name, which a "
                                   f"comma-separated list cannot carry: rename it")
        objects = ",".join(names)
    blend = args.file or bpy.data.filepath
    if not blend:
        raise submit.FarmError("give the .blend to bake (a path on storage the Workers share)")
    blend = os.path.abspath(blend)
    output = os.path.abspath(args.output) if args.output else None
    settings = submit.job_settings(blend, objects, args.shares, args.bake_args, output)
    name = args.name or f"PRT bake {os.path.basename(blend)}"
    return submit.run(args.manager, settings, name, args.priority, wait=args.wait, timeout=args.timeout)
