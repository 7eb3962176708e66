"""What the real-time export costs (docs/export.md), printed (no asserts):

size   The .glb's bytes per glTF vertex at each exported order (the demo scene,
       Suzanne subdivided once over a 48x48 grid, forest, baked once at the highest
       order and exported with --order 2..N: the same vertices each time), against
       the bytes of the geometry alone (positions, normals, indices: the file with
       no PRT attribute, measured by exporting the same meshes without them).
frame  The web viewer's frame in headless Chromium (SwiftShader: software WebGL2 on
       the CPU, so an upper bound for any GPU) at each order: milliseconds per frame
       with the lighting turned every frame, against the same meshes drawn with
       three's unlit MeshBasicMaterial in the same page (the baseline), two ways:
       `animate` (one frame per requestAnimationFrame, timed by performance.now
       over --frames frames; Chromium started with vsync and the frame-rate limit
       off) and `sync` (each frame drawn then one pixel read back).  Runs are
       interleaved PRT / baseline, --repeats times; the medians are printed.
lightmap  The same with the floor baked to a --lightmap-size lightmap (Suzanne per
       vertex): its data file's bytes per pixel, and the frame relit per texel in
       the fragment shader against the baseline (the floor drawn unlit with the
       glTF's own relit lightmap texture, Suzanne with MeshBasicMaterial).

Run: .venv/bin/python benchmarks/bench_export.py [--orders 2,3,5,7] [--size 640x400] [--frames 120]
     [--subdivisions 1] [--sections size,frame,lightmap]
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
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sections", default="size,frame,lightmap")
    ap.add_argument("--lightmap-size", type=int, default=512)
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
    sections = args.sections.split(",")
    chromium = browser.Chromium(UNCAPPED)
    rows, frames = [], []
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
            rows.append((order, rep["bytes"], vertices, (geometry + indices) / vertices))
            if "frame" in sections:
                frames.append((f"vertex, order {order}", frame_times(chromium, out, width, height, args)))
        if "lightmap" in sections:
            lm_out, lm_rep = lightmap_export(ext, blend, work, args)
            lm_gltf, _ = read_glb(lm_rep["glb"])
            png = sum(lm_gltf["bufferViews"][im["bufferView"]]["byteLength"] for im in lm_gltf.get("images", []))
            px = args.lightmap_size ** 2
            print(f"lightmap: {args.lightmap_size} px, order {max(orders)}: data file "
                  f"{lm_rep['lightmap_bytes']:,} bytes = {lm_rep['lightmap_bytes'] / px:.0f} bytes per pixel; "
                  f"the relit PNG in the .glb {png:,} bytes = {png / px:.2f} bytes per pixel; "
                  f".glb {lm_rep['bytes']:,} bytes")
            frames.append((f"floor lightmap {args.lightmap_size} px, order {max(orders)}",
                           frame_times(chromium, lm_out, width, height, args)))
    finally:
        chromium.close()
    if "size" in sections:
        print(f"{'order':>5} {'coeffs':>6} {'glb bytes':>10} {'vertices':>8} {'B/vertex':>8} {'geometry B/v':>12}")
        for order, size, vertices, geo in rows:
            print(f"{order:>5} {order * order:>6} {size:>10,} {vertices:>8} {size / vertices:>8.1f} {geo:>12.1f}")
    if frames:
        print(f"frame at {width}x{height}, medians of {args.repeats} interleaved runs of {args.frames} frames (ms):")
        print(f"{'scene':>34} {'animate':>8} {'baseline':>8} {'ratio':>6}   {'sync':>6} {'baseline':>8} {'ratio':>6}")
        for name, (a, a0, sy, sy0) in frames:
            print(f"{name:>34} {a:>8.2f} {a0:>8.2f} {a / a0:>6.2f}   {sy:>6.2f} {sy0:>8.2f} {sy / sy0:>6.2f}")
    print("load average:", " ".join(f"{x:.2f}" for x in os.getloadavg()))


#: Chromium flags for timing frames: no vsync, no 60 fps cap on requestAnimationFrame.
UNCAPPED = ["--disable-gpu-vsync", "--disable-frame-rate-limit"]


def frame_times(chromium, folder, width, height, args):
    """(animate PRT, animate baseline, sync PRT, sync baseline) medians, ms per frame."""
    import statistics
    import browser
    site = browser.Site(chromium, folder)
    try:
        page = site.open("nohud", (width, height))
        page.evaluate(f"window.prt.viewer.animate({args.frames // 4})")                   # warm-up
        page.evaluate(f"window.prt.viewer.animate({args.frames // 4}, true)")
        runs = []
        for _ in range(args.repeats):
            runs.append((page.evaluate(f"window.prt.viewer.animate({args.frames})"),
                         page.evaluate(f"window.prt.viewer.animate({args.frames}, true)"),
                         page.evaluate(f"window.prt.viewer.benchmark({args.frames // 2})"),
                         page.evaluate(f"window.prt.viewer.benchmark({args.frames // 2}, true)")))
        page.close()
        assert not site.errors, site.errors
    finally:
        site.close()
    return tuple(statistics.median(r[k] for r in runs) for k in range(4))


def lightmap_export(ext, blend, work, args):
    """Suzanne per vertex, the floor to a lightmap, exported: (folder, report)."""
    from importlib import import_module
    import bpy
    export_job = import_module(ext.__name__ + ".bake.export_job")
    order = max(int(x) for x in args.orders.split(","))
    vertex = os.path.join(work, "lm_vertex.blend")
    baked = os.path.join(work, "lm_baked.blend")
    common = ["--order", str(order), "--rays", str(args.rays), "--suns", "OFF"]
    assert ext.cli.main(["bake", blend, "--objects", "Suzanne", *common, "--output", vertex]) == 0
    assert ext.cli.main(["bake", vertex, "--objects", "Ground", *common, "--target", "image",
                         "--image-size", str(args.lightmap_size), "--output", baked]) == 0
    bpy.ops.wm.open_mainfile(filepath=baked)
    out = os.path.join(work, "lightmap")
    os.makedirs(out)
    return out, export_job.export_scene(bpy.context.scene, out)


if __name__ == "__main__":
    main()
