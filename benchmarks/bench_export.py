"""What the real-time export costs (docs/export.md), printed (no asserts):

size   The .glb's bytes per glTF vertex at each exported order (the demo scene,
       Suzanne subdivided once over a 48x48 grid, forest, baked once at the highest
       order and exported with --order 2..N: the same vertices each time), against
       the bytes of the geometry alone (positions, normals, indices: the file with
       no PRT attribute, measured by exporting the same meshes without them).
frame  The web viewer's frame in headless Chromium (SwiftShader: software WebGL2 on
       the CPU, so an upper bound for any GPU) at each order: milliseconds per frame
       with the lighting turned every frame, against the same meshes drawn with
       three's unlit MeshBasicMaterial in the same page (the baseline).

Run: .venv/bin/python benchmarks/bench_export.py [--orders 2,3,5,7] [--size 640x400] [--frames 10]
     [--subdivisions 1]
"""
import argparse
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orders", default="2,3,5,7")
    ap.add_argument("--size", default="640x400")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--rays", type=int, default=32)
    ap.add_argument("--subdivisions", type=int, default=1,
                    help="Suzanne's subdivision levels (1: 2,012 vertices; 3: 31,520)")
    args = ap.parse_args()
    orders = [int(x) for x in args.orders.split(",")]
    width, height = (int(x) for x in args.size.split("x"))
    import cli
    ext = cli.load_checkout_as_extension()
    import bpy
    import browser
    from test_export import read_glb
    from importlib import import_module
    demo = import_module(ext.__name__ + ".evaluation.demo_scene")
    export_job = import_module(ext.__name__ + ".bake.export_job")
    print("load average:", " ".join(f"{x:.2f}" for x in os.getloadavg()))
    work = tempfile.mkdtemp(prefix="prt_bench_export_")
    scene, objects = demo.build("forest", subdivisions=args.subdivisions)
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    blend = os.path.join(work, "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    baked = os.path.join(work, "baked.blend")
    assert ext.cli.main(["bake", blend, "--objects", "Suzanne,Ground", "--order", str(max(orders)),
                         "--rays", str(args.rays), "--suns", "OFF", "--output", baked]) == 0
    bpy.ops.wm.open_mainfile(filepath=baked)
    scene = bpy.context.scene
    chromium = browser.Chromium()
    rows = []
    try:
        for order in orders:
            out = os.path.join(work, f"order{order}")
            os.makedirs(out)
            rep = export_job.export_scene(scene, out, order=order)
            gltf, meshes = read_glb(rep["glb"])
            vertices = sum(len(a["POSITION"]) for a in meshes.values())
            geometry = sum(a["POSITION"].nbytes + a["NORMAL"].nbytes for a in meshes.values())
            indices = sum(gltf["accessors"][p["indices"]]["count"] * 2 for me in gltf["meshes"]
                          for p in me["primitives"])
            site = browser.Site(chromium, out)
            page = site.open("nohud", (width, height))
            page.evaluate(f"window.prt.viewer.benchmark({args.frames})")          # warm-up
            runs = [(page.evaluate(f"window.prt.viewer.benchmark({args.frames})"),
                     page.evaluate(f"window.prt.viewer.benchmark({args.frames}, true)")) for _ in range(3)]
            prt, plain = min(r[0] for r in runs), min(r[1] for r in runs)     # interleaved, best of 3
            page.close()
            site.close()
            rows.append((order, rep["bytes"], vertices, (geometry + indices) / vertices, prt, plain))
    finally:
        chromium.close()
    print(f"{'order':>5} {'coeffs':>6} {'glb bytes':>10} {'vertices':>8} {'B/vertex':>8} "
          f"{'geometry B/v':>12} {'frame ms':>8} {'plain ms':>8} {'ratio':>6}")
    for order, size, vertices, geo, prt, plain in rows:
        print(f"{order:>5} {order * order:>6} {size:>10,} {vertices:>8} {size / vertices:>8.1f} "
              f"{geo:>12.1f} {prt:>8.2f} {plain:>8.2f} {prt / plain:>6.2f}")
    print("load average:", " ".join(f"{x:.2f}" for x in os.getloadavg()))


if __name__ == "__main__":
    main()
