"""What a bake produces, typed: ObjectResult (one object's arrays and report
entry, filled by the passes), ShareArrays (the per-vertex arrays of a share of a
chunked bake) and JobReport (the job's report); ``as_dict`` gives the report
JSON, with the same keys as ever.  Also the JSON helpers shared by every report
(``jsonable``, ``report_warnings``)."""
from dataclasses import dataclass, field

import numpy as np


@dataclass
class ShareArrays:
    """A share's own per-vertex arrays (vertex ids ``ids`` of the object), as a part
    file stores them beside the transfer (parts.PER_VERTEX_ARRAYS), and the share's
    draw of the error estimate (estimate.draw_replicates, or None)."""
    ids: np.ndarray
    noise: np.ndarray
    miss: np.ndarray
    rays: np.ndarray
    open: np.ndarray
    valid: np.ndarray
    estimate_draw: dict = None


@dataclass
class ObjectResult:
    """One object's bake in memory, until commit writes it.

    transfer: (V, n) or, for a share, (len(share.ids), n); relit (V, 3) or None for
    a share; report: the object's entry of the report (JSON), which the passes
    extend; meta: metadata the passes add to the stored bake (sun, channels,
    bounces); sun: (visibility, normals) to store, or None; skipped: the stored
    bake was unchanged, only relit; sun_changed: (skipped) the sun visibility must
    be written again; irradiance (V, 3): relit before the albedo (what
    ``prt_irradiance`` stores; the stored relit colours are the irradiance times
    the per-corner albedo, blender/materials.Albedo.apply)."""
    object: object
    transfer: np.ndarray
    relit: np.ndarray
    fingerprint: str
    report: dict
    irradiance: np.ndarray = None
    share: ShareArrays = None
    skipped: bool = False
    meta: dict = field(default_factory=dict)
    sun: tuple = None
    sun_changed: bool = False
    placement: object = None        # where it is stored (storage.Placement: vertex, corner, evaluated)

    @property
    def name(self):
        return self.object.name


@dataclass
class JobReport:
    """The report of a committed bake: per object its own stages; the job-wide
    stages (world, BVH build) in ``seconds``, counted once."""
    objects: list
    seconds: dict
    world: dict
    cache_hits: dict
    order_choice: dict = None
    auto_order: bool = False
    nonfinite_vertices: dict = None     # object name -> vertices, triangles left out (core.nonfinite)
    ray_engine: dict = None     # {"setting", "engine", "threads"} (blender/rays.py)

    def as_dict(self):
        rep = {"objects": self.objects, "seconds": {k: round(v, 6) for k, v in self.seconds.items()},
               "world": jsonable(self.world), "cache_hits": dict(self.cache_hits),
               "ray_engine": self.ray_engine}
        if self.auto_order:
            rep["order_choice"] = self.order_choice
        if self.nonfinite_vertices:
            rep["nonfinite_vertices"] = dict(self.nonfinite_vertices)
        rep["warnings"] = report_warnings(rep)
        return rep


_SANITIZED_LABELS = (("nan", "NaN"), ("posinf", "+Inf"), ("neginf", "-Inf"), ("negative", "negative"))


def report_warnings(report):
    """What a bake or relight report must tell the user, as sentences (issue 6):
    world texels replaced by 0 while reading (NaN, +Inf, -Inf, negative: the
    counts), relit values clamped at 0 (ringing: the count), and vertices without
    a normal (loose or degenerate geometry: they get zero transfer, so black).
    The operators report each as a WARNING, the CLI prints them."""
    out = []
    world_info = report.get("world") or {}
    counts = world_info.get("sanitized") or {}
    bad = [(int(counts.get(key) or 0), label) for key, label in _SANITIZED_LABELS]
    if any(n for n, _ in bad):
        what = ", ".join(f"{n} {label}" for n, label in bad if n)
        where = f"image '{world_info['image']}'" if world_info.get("image") else "colour"
        out.append(f"World {where}: {what} texel value(s) replaced by 0")
    out.extend(world_info.get("warnings") or [])       # a rendered world's (blender/world_tree.py)
    left_out = report.get("nonfinite_vertices") or {}
    baked = {o["name"] for o in report.get("objects", [])}
    for name, n in sorted(left_out.items()):
        out.append(f"'{name}': {n['vertices']} vertex(es) with a NaN or infinite coordinate left out"
                   f"{' (zero transfer: black)' if name in baked else ''}, with the {n['triangles']} "
                   f"triangle(s) that use them (no shadow from those); fix the mesh to have them back")
    for o in report.get("objects", []):
        if o.get("clamped_values"):
            out.append(f"'{o['name']}': {o['clamped_values']} negative relit value(s) (SH ringing) "
                       f"clamped to 0")
        out.extend(o.get("mesh_warnings") or ())      # blender/targets.py: modifiers
        out.extend((o.get("lightmap") or {}).get("lightmap_warnings") or ())   # PRT Lightmap made
        out.extend(f"'{o['name']}': {w}" for w in o.get("albedo_warnings") or ())
        invalid = int((o.get("leave_out") or {}).get("vertices_invalid") or 0)
        invalid -= (left_out.get(o["name"]) or {}).get("vertices", 0)   # told above
        if invalid:
            out.append(f"'{o['name']}': {invalid} vertex(es) without a normal (loose or degenerate "
                       f"geometry) have zero transfer and stay black")
    return out


def jsonable(value):
    """``value`` with numpy arrays and scalars turned into plain JSON values."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)
