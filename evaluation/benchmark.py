"""Error against run time: PRT bakes on a grid of orders and ray counts, and Cycles
bakes at a few sample counts, each timed and measured against one independent
reference (README "Error against run time").

``run(context, objects, out_dir, orders, rays, reference, ...)`` writes

- ``benchmark.csv``: one row per bake: ``order, rays, mode, seconds, relight_ms,
  rays_cast, rel_rmse, max_rel_err, error_estimate`` and a few more columns
  (``estimate_noise``, ``estimate_truncation``, ``estimate_seconds``,
  ``dot_ms``, ``samples``, and ``rel_rmse_vs_cycles``, the error against the
  run's most-sampled Cycles bake: a second, independent reference); Cycles rows have mode ``CYCLES``, order 0 and their
  samples in ``rays``/``samples``, and their ``relight_ms`` is the bake itself
  (Cycles has to bake again for every change of lighting);
- ``benchmark.json``: the same rows with per-object errors and the stage
  breakdown of every bake, the reference and its own error, the machine and the
  scene;
- ``error_vs_time.png``: log-log rel_rmse against bake seconds, one line per
  order (points along it are the ray counts), the Cycles bakes on the same axes.

The reference is ``exact`` (references.exact_reference: no SH, one visibility ray
per texel of the map area-averaged to ``resolution``) or ``cycles:N`` (a Cycles
DIFFUSE DIRECT+COLOR vertex bake at N samples).  Its own error is reported too:
Cycles N against 2N samples on a subset (the smallest object), and for the exact
reference the half resolution against the full one.

Rows are identified by ``mode``: ``SHADOWED``/``UNSHADOWED`` (plain SH: suns
left in the SH), ``SHADOWED+SUNS`` etc. for sun-aware bakes (``suns`` other
than OFF; BakeSettings.suns), ``CYCLES``.  More kinds of bake become more modes:
pass extra BakeSettings fields with ``bake_options``.

matplotlib is an optional, benchmark-only dependency: without it the PNG is
skipped (the CSV and JSON are still written) and the result says why.

Every error is core.error.rel_rmse over all vertices of all objects together;
the estimate is pooled the same way (core.error.pool).
"""
import csv
import dataclasses
import datetime
import json
import os
import platform
import time

import numpy as np

from ..core import error as core_error
from ..core.errors import PRTError
from ..bake import job as bake_job, relight_job, settings as bake_settings
from ..bake.results import jsonable
from . import references

CSV_COLUMNS = ("order", "rays", "mode", "seconds", "relight_ms", "rays_cast", "rel_rmse",
               "max_rel_err", "error_estimate", "estimate_noise", "estimate_truncation",
               "estimate_seconds", "dot_ms", "samples", "rel_rmse_vs_cycles")
DEFAULT_ORDERS = (2, 3, 5, 8)
DEFAULT_RAYS = (16, 64, 256)
DEFAULT_CYCLES_SAMPLES = (16, 64, 256)
RELIGHT_REPEATS = 3
#: Report stages that are parts of others (world = its capture, projection and
#: dering; the bound test and its tree are inside "rays").
NESTED_STAGES = frozenset({"world", "bound_test", "bound_tree"})


class BenchmarkError(PRTError):
    """Bad benchmark input; the message says what to change."""


def parse_reference(text):
    """'exact' -> ('exact', None); 'cycles:N' -> ('cycles', N)."""
    t = str(text).strip().lower()
    if t == "exact":
        return "exact", None
    if t.startswith("cycles"):
        _, _, n = t.partition(":")
        try:
            samples = int(n) if n else 1024
        except ValueError:
            raise BenchmarkError(f"reference '{text}': the samples after 'cycles:' must be a whole number") from None
        if samples < 1:
            raise BenchmarkError(f"reference '{text}': samples must be at least 1")
        return "cycles", samples
    raise BenchmarkError(f"unknown reference '{text}'; use 'exact' or 'cycles:N'")


def parse_int_list(text, name, minimum=1):
    try:
        values = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise BenchmarkError(f"--{name} must be comma-separated whole numbers, got '{text}'") from None
    if not values or min(values) < minimum:
        raise BenchmarkError(f"--{name} needs whole numbers >= {minimum}, got '{text}'")
    return values


def parse_resolution(text):
    try:
        h, w = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise BenchmarkError(f"--resolution must be HxW (e.g. 64x128), got '{text}'") from None
    if h < 2 or w < 2:
        raise BenchmarkError(f"--resolution must be at least 2x2, got '{text}'")
    return h, w


# ---------------------------------------------------------------------------
# machine and scene

def machine_info():
    model = None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except (OSError, AttributeError):
        load = None
    info = {"cpu_model": model or platform.processor() or None, "nproc": os.cpu_count(),
            "load_average": load, "platform": platform.platform(), "python": platform.python_version(),
            "numpy": np.__version__,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    try:
        import bpy
        info["blender"] = bpy.app.version_string
    except ImportError:
        pass
    return info


def scene_info(scene, objects):
    import bpy
    objs = []
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for o in objects:
        ev = o.evaluated_get(depsgraph)
        mesh = ev.to_mesh()
        try:
            mesh.calc_loop_triangles()
            tris = len(mesh.loop_triangles)
        finally:
            ev.to_mesh_clear()
        objs.append({"name": o.name, "vertices": len(o.data.vertices), "triangles": tris})
    env = None
    try:
        from ..blender import world
        e = world.read_environment(scene, load_image=False)
        env = {"kind": e.kind, "image": e.source.get("image"), "filepath": e.source.get("filepath"),
               "strength": e.strength, "projection": getattr(e, "projection", None)}
    except Exception as exc:                # described, not fatal: the bake reports the world too
        env = {"error": str(exc)}
    occluders = [o.name for o in scene.objects if o.type == 'MESH' and o not in objects]
    return {"file": bpy.data.filepath or None, "scene": scene.name, "objects": objs,
            "other_meshes": occluders, "world": env}


# ---------------------------------------------------------------------------
# the measurements

def _stack(values, names):
    return np.concatenate([np.asarray(values[n], dtype=np.float64) for n in names])


def _errors(values, ref, names):
    per = {n: {"rel_rmse": core_error.rel_rmse(values[n], ref[n]),
               "max_rel_err": core_error.max_rel_err(values[n], ref[n])} for n in names}
    a, b = _stack(values, names), _stack(ref, names)
    return core_error.rel_rmse(a, b), core_error.max_rel_err(a, b), per


def _mode_name(mode, suns):
    return mode if str(suns).upper() == "OFF" else f"{mode}+SUNS"


def _settings(mode, order, rays, seed, suns, options):
    fields = {f.name for f in dataclasses.fields(bake_settings.BakeSettings)}
    kw = {"mode": mode, "order": int(order), "rays": int(rays), "seed": int(seed)}
    if "skip_unchanged" in fields:
        kw["skip_unchanged"] = False        # every bake of the grid is a real bake
    if "suns" in fields:
        kw["suns"] = suns
    elif str(suns).upper() != "OFF":
        raise BenchmarkError("this build has no sun-aware bakes (BakeSettings.suns); use --suns OFF")
    for key, value in (options or {}).items():
        if key not in fields:
            raise BenchmarkError(f"unknown bake option '{key}'; BakeSettings has {', '.join(sorted(fields))}")
        kw[key] = value
    return bake_settings.BakeSettings(**kw)


def _relight_ms(scene, objects):
    """Wall time of relighting every object under the current world (world read from
    the projection cache, dot products, attribute writes): best of a few."""
    best = float("inf")
    dot = float("inf")
    for _ in range(RELIGHT_REPEATS):
        t0 = time.perf_counter()
        rep = relight_job.relight_objects(scene, objects)
        best = min(best, time.perf_counter() - t0)
        dot = min(dot, sum(o["seconds"].get("relight", 0.0) for o in rep["objects"]))
    return 1000.0 * best, 1000.0 * dot


def _stages(report):
    out = {k: float(v) for k, v in report.get("seconds", {}).items()}
    for o in report["objects"]:
        for k, v in o.get("seconds", {}).items():
            out[k] = out.get(k, 0.0) + float(v)
    return out


def prt_row(context, scene, objects, ref, mode, order, rays, seed=0, suns="OFF", options=None):
    """Bake once (committed: the relight timing reads the stored transfer) and measure."""
    names = [o.name for o in objects]
    settings = _settings(mode, order, rays, seed, suns, options)
    t0 = time.perf_counter()
    job = bake_job.BakeJob(context, objects, settings)
    report = job.run()
    seconds = time.perf_counter() - t0
    relit = {n: job.results[n].relit for n in names}
    rmse, mx, per = _errors(relit, ref, names)
    objs = report["objects"]
    est = [dict(o["error_estimate"], level=(o.get("error_estimate_detail") or {}).get("level"))
           for o in objs]
    if all(e.get("level") is not None for e in est):
        pooled = core_error.pool(est, [o["vertices"] for o in objs])
    else:                                   # no level: the largest per-object figure
        pooled = max((o["error_estimate"] for o in objs), key=lambda e: e.get("total") or 0.0)
    relight_ms, dot_ms = _relight_ms(scene, objects)
    stages = _stages(report)
    for o in objs:
        per[o["name"]]["error_estimate"] = o["error_estimate"]
    return {
        "order": int(order), "rays": int(rays) if mode in bake_settings.RAY_MODES else 0,
        "mode": _mode_name(mode, suns), "seconds": seconds, "relight_ms": relight_ms,
        "rays_cast": int(sum(o.get("rays_cast", 0) for o in objs)),
        "rel_rmse": rmse, "max_rel_err": mx, "error_estimate": pooled.get("total"),
        "estimate_noise": pooled.get("noise"), "estimate_truncation": pooled.get("truncation"),
        "estimate_seconds": stages.get("error_estimate", 0.0), "dot_ms": dot_ms, "samples": 0,
        "objects": per, "stages": stages,
        "stages_unaccounted": seconds - sum(v for k, v in stages.items() if k not in NESTED_STAGES),
        "estimate_rays": int(sum((o.get("error_estimate_detail") or {}).get("rays_cast", 0) for o in objs)),
        "settings": {k: (v if isinstance(v, (int, float, str, bool)) or v is None else str(v))
                     for k, v in dataclasses.asdict(settings).items()},
        "_values": {n: np.array(v, dtype=np.float64) for n, v in relit.items()},
    }


def cycles_row(scene, objects, ref, samples, seed=0):
    names = [o.name for o in objects]
    t0 = time.perf_counter()
    vals = references.cycles_bake(scene, objects, samples=int(samples), with_color=True, seed=seed)
    seconds = time.perf_counter() - t0
    rmse, mx, per = _errors(vals, ref, names)
    return {"order": 0, "rays": int(samples), "mode": "CYCLES", "seconds": seconds,
            "relight_ms": 1000.0 * seconds, "rays_cast": 0, "rel_rmse": rmse, "max_rel_err": mx,
            "error_estimate": None, "estimate_noise": None, "estimate_truncation": None,
            "estimate_seconds": 0.0, "dot_ms": None, "samples": int(samples), "objects": per,
            "_values": vals}


def reference_values(scene, objects, kind, samples, resolution, seed=0):
    """(values {name: (V, 3)}, description dict with its timing and own error)."""
    t0 = time.perf_counter()
    if kind == "exact":
        vals = references.exact_reference(scene, objects, resolution=resolution, with_color=True)
        desc = {"kind": "exact", "resolution": list(resolution),
                "what": "brute force per vertex: one visibility ray per texel of the map "
                        "area-averaged to the resolution, no SH, albedo included"}
    else:
        vals = references.cycles_bake(scene, objects, samples=samples, with_color=True, seed=seed + 7)
        desc = {"kind": "cycles", "samples": int(samples),
                "what": "Cycles DIFFUSE bake, DIRECT+COLOR, POINT-domain FLOAT_COLOR, CPU"}
    desc["seconds"] = time.perf_counter() - t0
    return vals, desc


def reference_noise(scene, objects, kind, samples, resolution, ref, seed=0):
    """The reference's own error, on the smallest object (a subset of the scene)."""
    small = min(objects, key=lambda o: len(o.data.vertices))
    t0 = time.perf_counter()
    if kind == "cycles":
        noise = references.noise_of_cycles(scene, [small], samples=samples, with_color=True, seed=seed + 11)
        out = {"what": f"Cycles {samples} against {2 * samples} samples (other seeds)",
               "objects": [small.name], "rel_rmse": noise}
    else:
        half = (max(2, resolution[0] // 2), max(2, resolution[1] // 2))
        coarse = references.exact_reference(scene, [small], resolution=half, with_color=True)[small.name]
        out = {"what": f"exact at {half[0]}x{half[1]} against {resolution[0]}x{resolution[1]} texels",
               "objects": [small.name], "rel_rmse": core_error.rel_rmse(coarse, ref[small.name])}
    out["seconds"] = time.perf_counter() - t0
    return out


# ---------------------------------------------------------------------------
# output

def write_csv(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow(["" if r.get(c) is None else (f"{r[c]:.6g}" if isinstance(r[c], float) else r[c])
                        for c in CSV_COLUMNS])


def plot(path, rows, title=None):
    """The error-vs-time plot; returns a description of what was drawn (axes,
    scales, line labels), or {"skipped": reason} without matplotlib."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        return {"skipped": f"matplotlib is not installed ({exc}); "
                           "pip install matplotlib for the plot"}
    from matplotlib.ticker import FuncFormatter
    fig, ax = plt.subplots(figsize=(8.0, 5.8), dpi=110)
    labels = []
    prt = [r for r in rows if r["mode"] != "CYCLES"]
    groups = sorted({(r["mode"], r["order"]) for r in prt})
    cmap = plt.get_cmap("viridis")
    for i, (mode, order) in enumerate(groups):
        pts = sorted((r for r in prt if (r["mode"], r["order"]) == (mode, order)), key=lambda r: r["rays"])
        color = cmap(i / max(len(groups) - 1, 1) * 0.85)
        style = "--" if "SUNS" in mode or mode == "UNSHADOWED" else "-"
        label = f"PRT order {order}" + ("" if mode == "SHADOWED" else f" ({mode.lower()})")
        x = [max(r["seconds"], 1e-4) for r in pts]
        y = [max(r["rel_rmse"], 1e-6) for r in pts]
        ax.plot(x, y, style, marker="o", color=color, label=label)
        for r, xi, yi in zip(pts, x, y):
            if r["rays"]:
                ax.annotate(f"{r['rays']}", (xi, yi), textcoords="offset points", xytext=(4, 4),
                            fontsize=7, color=color)
        est = [(xi, r["error_estimate"]) for r, xi in zip(pts, x) if r.get("error_estimate")]
        if est:
            ax.plot([e[0] for e in est], [e[1] for e in est], ":", marker="x", color=color,
                    alpha=0.6, linewidth=1)
        labels.append(label)
    cyc = sorted((r for r in rows if r["mode"] == "CYCLES"), key=lambda r: r["samples"])
    if cyc:
        x = [r["seconds"] for r in cyc]
        ax.plot(x, [r["rel_rmse"] for r in cyc], "-", marker="s", color="black", label="Cycles bake")
        for r in cyc:
            ax.annotate(f"{r['samples']} spp", (r["seconds"], r["rel_rmse"]), textcoords="offset points",
                        xytext=(4, -10), fontsize=7)
        labels.append("Cycles bake")
    if any(r.get("error_estimate") for r in prt):
        ax.plot([], [], ":", marker="x", color="gray", label="PRT's own error estimate")
    ax.set_xscale("log")
    ax.set_yscale("log")
    def minor(fmt):             # label the 2s and 5s of each decade
        return FuncFormatter(lambda v, _: fmt(v) if f"{v:.1e}"[0] in "25" else "")
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(minor(lambda v: f"{v:g}"))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{100 * v:g}%"))
    ax.yaxis.set_minor_formatter(minor(lambda v: f"{100 * v:g}%"))
    ax.tick_params(which="minor", labelsize=7)
    ax.set_xlabel("bake time (s), points along a line: rays per vertex")
    ax.set_ylabel("relative RMSE against the reference")
    ax.grid(True, which="both", alpha=0.3)
    if prt:
        relight = float(np.median([r["relight_ms"] for r in prt]))
        cycles_s = min((r["seconds"] for r in cyc), default=None)
        text = (f"PRT: a change of lighting is a relight, ~{relight:.0f} ms here (dot products "
                f"+ attribute writes), no new bake.")
        if cycles_s is not None:
            text += f"\nCycles: every change of lighting is a new bake (>= {cycles_s:.1f} s here)."
        fig.text(0.01, 0.01, text, fontsize=7.5, ha="left", va="bottom")
    ax.legend(fontsize=8, loc="best")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path)
    info = {"path": path, "axes": len(fig.axes), "xscale": ax.get_xscale(), "yscale": ax.get_yscale(),
            "xlabel": ax.get_xlabel(), "ylabel": ax.get_ylabel(), "lines": labels,
            "size_px": [int(round(v)) for v in fig.get_size_inches() * fig.dpi]}
    plt.close(fig)
    return info


def table(rows):
    """The rows as a Markdown table (the README's)."""
    head = ("| mode | order | rays | bake s | rays cast | rel RMSE | max err | estimate | "
            "vs Cycles | relight ms |")
    out = [head, "|" + "---|" * 10]
    for r in rows:
        est = "" if r.get("error_estimate") is None else f"{r['error_estimate']:.1%}"
        rays = f"{r['samples']} spp" if r["mode"] == "CYCLES" else (r["rays"] or "")
        vs = "" if r.get("rel_rmse_vs_cycles") is None else f"{r['rel_rmse_vs_cycles']:.1%}"
        out.append(f"| {r['mode'].lower()} | {r['order'] or ''} | {rays} | {r['seconds']:.2f} | "
                   f"{r['rays_cast']:,} | {r['rel_rmse']:.1%} | {r['max_rel_err']:.0%} | {est} | "
                   f"{vs} | {r['relight_ms']:.0f} |")
    return "\n".join(out)


# ---------------------------------------------------------------------------

def run(context, objects, out_dir, orders=DEFAULT_ORDERS, rays=DEFAULT_RAYS, reference="exact",
        resolution=references.DEFAULT_RESOLUTION, cycles_samples=DEFAULT_CYCLES_SAMPLES,
        modes=("SHADOWED",), suns=("OFF",), seed=0, bake_options=None, reference_noise_check=True,
        log=print):
    """Run the benchmark on ``objects`` of the context's scene; write the three files.

    Returns the JSON document (also written), with "files" naming what was written.
    """
    scene = context.scene
    objects = bake_job.mesh_objects(objects)
    kind, ref_samples = parse_reference(reference) if isinstance(reference, str) else reference
    for m in modes:
        if m not in bake_settings.MODES:
            raise BenchmarkError(f"unknown mode '{m}'; use {', '.join(bake_settings.MODES)}")
    os.makedirs(out_dir, exist_ok=True)
    t_all = time.perf_counter()
    doc = {"machine": machine_info(), "scene": scene_info(scene, objects)}
    log(f"benchmark: reference {kind}{'' if ref_samples is None else f':{ref_samples}'} on {', '.join(o.name for o in objects)}")
    ref, desc = reference_values(scene, objects, kind, ref_samples, tuple(resolution), seed)
    log(f"  reference: {desc['seconds']:.1f} s")
    if reference_noise_check:
        desc["own_error"] = reference_noise(scene, objects, kind, ref_samples, tuple(resolution), ref, seed)
        log(f"  reference's own error: {desc['own_error']['rel_rmse']:.2%} ({desc['own_error']['what']})")
    doc["reference"] = desc

    rows = []
    for mode in modes:
        for sun in suns:
            ray_list = rays if mode in bake_settings.RAY_MODES else [0]
            for order in orders:
                for r in ray_list:
                    row = prt_row(context, scene, objects, ref, mode, order, max(int(r), 1), seed, sun,
                                  bake_options)
                    rows.append(row)
                    log(f"  {row['mode'].lower()} order {order} rays {row['rays']}: {row['seconds']:.2f} s, "
                        f"error {row['rel_rmse']:.2%} (estimate {row['error_estimate'] or 0:.2%}), "
                        f"relight {row['relight_ms']:.1f} ms")
    if cycles_samples:
        # Cycles' first bake of a session also loads its kernels: not part of any row.
        references.cycles_bake(scene, objects[:1], samples=1, with_color=True, seed=seed)
    for n in cycles_samples or ():
        row = cycles_row(scene, objects, ref, n, seed)
        rows.append(row)
        log(f"  cycles {n} spp: {row['seconds']:.2f} s, error {row['rel_rmse']:.2%}")

    # The second reference: every bake against the most-sampled Cycles bake of the run.
    cyc_rows = [r for r in rows if r["mode"] == "CYCLES"]
    top = max(cyc_rows, key=lambda r: r["samples"]) if cyc_rows else None
    names = [o.name for o in objects]
    top_values = None if top is None else _stack(top["_values"], names)
    for r in rows:
        values = r.pop("_values")
        r["rel_rmse_vs_cycles"] = (None if top is None or r is top
                                   else core_error.rel_rmse(_stack(values, names), top_values))
    if top is not None:
        doc["second_reference"] = f"rel_rmse_vs_cycles: against the Cycles bake at {top['samples']} spp"

    csv_path = os.path.join(out_dir, "benchmark.csv")
    json_path = os.path.join(out_dir, "benchmark.json")
    png_path = os.path.join(out_dir, "error_vs_time.png")
    write_csv(csv_path, rows)
    ref_label = "exact" if kind == "exact" else f"cycles:{ref_samples}"
    doc["reference"]["label"] = ref_label
    title = (f"{', '.join(o.name for o in objects)} - reference {ref_label} - "
             f"{doc['machine'].get('cpu_model') or 'cpu'}, {doc['machine'].get('nproc')} cores")
    doc["plot"] = plot(png_path, rows, title)
    doc["rows"] = rows
    doc["columns"] = list(CSV_COLUMNS)
    doc["seconds_total"] = time.perf_counter() - t_all
    doc["files"] = {"csv": csv_path, "json": json_path,
                    "png": png_path if "skipped" not in doc["plot"] else None}
    doc["notes"] = [
        "seconds: wall time of the whole bake (world projection, BVH build, rays, relight, "
        "attribute writes and the bake's own error estimate, estimate_seconds)",
        "relight_ms: relighting every object under the current world from the stored transfer "
        "(projection cached, dot products, attribute writes), best of "
        f"{RELIGHT_REPEATS}; dot_ms: the dot products alone; Cycles rows: the bake (a lighting "
        "change needs a new bake)",
        "error_estimate: what the bake predicted (pooled over the objects); rel_rmse: measured "
        "against the reference",
    ]
    with open(json_path, "w") as f:
        json.dump(jsonable(doc), f, indent=2)
    log(f"benchmark: wrote {csv_path}, {json_path}" + (f", {png_path}" if doc["files"]["png"] else
                                                        f" (no plot: {doc['plot'].get('skipped')})"))
    return doc
