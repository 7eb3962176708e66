"""`prt export BAKED.blend --out DIR` (command_line/parser.py parses it,
commands.cmd_export calls ``run``): the output folder checked before the file is opened, then
bake/export_job.export_scene writes DIR/scene.glb and the web viewer."""
from ..bake import export_job


def run(args, open_blend, write_report):
    """``open_blend(path)`` opens the .blend (checked) and returns its scene;
    ``write_report(path, report)`` writes --report."""
    from ..blender import files
    export_job.check_folder(args.out, "--out")
    files.check_output_file(args.report, "--report")
    scene = open_blend(args.file)
    report = export_job.export_scene(scene, args.out, order=args.order, viewer=not args.no_viewer)
    sizes = ", ".join(f"{o['name']} ({o['items']} values, order {o['order']})" for o in report["objects"])
    print(f"exported {len(report['objects'])} mesh(es): {sizes}")
    print(f"wrote {report['glb']} ({report['bytes']:,} bytes)" +
          ("" if args.no_viewer else "; open index.html beside it through a web server"))
    write_report(args.report, report)
    return 0
