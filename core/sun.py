"""Suns: compact, very bright clusters of an equirect map, taken out of the SH.

Band-limited SH cannot hold a sun's sharp shadow (FIELD_NOTES "The sun").  A
sun-aware bake therefore splits the map into

    original = residual + sum over suns of (compact excess),

projects the residual to SH as usual and treats each sun as a directional
light with its own shadow rays; the relit value is

    albedo * ( T . L_residual  +  sum_s P_s max(N . s, 0) V_s ) / pi.

Detection (``detect_suns``), on an (H, W, 3) equirect map (README conventions,
row 0 at +Z):

1. Luminance Y (Rec.709 weights) and the solid angle of each texel, the
   projection's own quadrature weights (Fejer rows x 2 pi / W), so that
   "power" here is exactly what core.projection integrates: the residual's
   band-0 coefficient plus the suns' power times Y_00 is the original's.
2. Candidates: texels with ``Y > threshold x median`` (the solid-angle
   weighted median luminance; at least ``PEAK_FLOOR x`` the peak, for a black
   map with a lamp).  They are grouped into connected clusters: 8-neighbours,
   wrapping around in phi, and across the poles (row -1 of column c is row 0
   of column c + W/2).
3. Compactness: a cluster is compact when its power-weighted spread about its
   centroid, as the radius of the uniform disc with the same second moment
   (``sqrt(2 mean theta^2)``), is at most ``max_radius`` (3 degrees).  A
   cluster that is not compact is split: its texels above twice the level are
   grouped again, and so on until every piece is compact or nothing is left.
   So a sun inside a bright glow is found as its core, and a wide bright
   region (forest's sky patch) is never taken as a whole.
4. Each compact piece is replaced by the local sky level: the per-channel
   median of the ring of texels up to two texels around it (never above the
   texel's own value).  Its power is the excess moved out, ``P = integral
   (L - fill) dw`` per channel (>= 0), so residual + suns = original exactly;
   its direction is the centroid of the excess luminance (image space), its
   share the excess luminance over the map's total.
5. Selection: AUTO keeps the pieces with at least ``min_share`` (1%) of the
   power, brightest first, at most ``MAX_SUNS``; a count n keeps the n
   brightest compact pieces whatever their share; OFF keeps none.

The reported angular radius adds Cycles' bilinear texel footprint to the
spread, ``sqrt(2 (mean theta^2 + h^2 / 3))`` with ``h^2`` the mean texel solid
angle: a one-texel sun has radius 0.82 h (a tent of half-width h has a
per-axis variance h^2 / 6), which is the disc that ``disc_directions`` jitters
shadow rays over.  Only the point spread decides compactness.

The world direction of an image direction d is ``R^T d`` (README: world
direction w looks the image up at R w); ``in_world`` applies it and the
Background strength.

Measured on Blender's bundled maps at 1024x512 (tests/test_sun.py and the
README "Sun-aware PRT"): sunrise one sun (57% of the power, 0.4 deg), sunset
one (2.3%), city one (22%), forest one small compact sun (about 6%) while its
wide sky patch (9 deg) stays in the SH.

Pure numpy: never imports bpy or mathutils.
"""
import math
from dataclasses import dataclass, field

import numpy as np

from .projection import equirect_uv_to_direction, fejer_row_weights

__all__ = [
    "MAX_SUNS", "THRESHOLD", "MAX_RADIUS", "MIN_SHARE", "LUMA",
    "Sun", "Detection", "parse_mode", "detect_suns", "bright_clusters", "in_world",
    "texel_solid_angles",
    "disc_directions", "sun_term", "sun_weights", "sun_colour", "visibility_std",
]

#: Suns stored per mesh (one RGBA attribute).
MAX_SUNS = 4
#: Candidate texels: luminance above this many times the median.
THRESHOLD = 100.0
#: ... and above this fraction of the peak (a black map with one lamp).
PEAK_FLOOR = 1e-3
#: Largest point spread (disc radius, radians) of a cluster taken as a sun.
MAX_RADIUS = math.radians(3.0)
#: AUTO keeps suns with at least this share of the map's power.
MIN_SHARE = 0.01
#: Rec.709 / Linear sRGB luminance weights.
LUMA = np.array([0.2126, 0.7152, 0.0722])
#: Texels around a sun whose median is the local sky level.
RING = 2
_GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
# Neighbour offsets (row, column) for clusters and rings.
_NEIGHBOURS = tuple((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc)


@dataclass(frozen=True)
class Sun:
    """One extracted sun.

    direction: (3,) unit vector (image space from ``detect_suns``, world space
               after ``in_world``); radius: angular radius in radians (disc
               equivalent, texel footprint included); power: (3,) RGB
               ``integral (L - fill) dw``; share: its luminance share of the
               map's total power; texels: how many texels it covered; peak: its
               brightest luminance; spread: the point spread (radians) that
               was judged for compactness.
    """
    direction: tuple
    radius: float
    power: tuple
    share: float
    texels: int
    peak: float
    spread: float

    def as_dict(self):
        return {"direction": [float(x) for x in self.direction], "radius": float(self.radius),
                "radius_degrees": math.degrees(self.radius),
                "power": [float(x) for x in self.power], "share": float(self.share),
                "texels": int(self.texels), "peak": float(self.peak), "spread": float(self.spread)}

    @classmethod
    def from_dict(cls, d):
        return cls(direction=tuple(float(x) for x in d["direction"]), radius=float(d["radius"]),
                   power=tuple(float(x) for x in d["power"]), share=float(d["share"]),
                   texels=int(d.get("texels", 0)), peak=float(d.get("peak", 0.0)),
                   spread=float(d.get("spread", 0.0)))


@dataclass
class Detection:
    """What ``detect_suns`` found: the suns (brightest first), the residual map
    (float32, same shape as the input) and facts about the search."""
    suns: list
    residual: np.ndarray
    info: dict = field(default_factory=dict)

    def facts(self):
        """The search's summary for a report: median, level, peak, note (those
        known) and the number of compact clusters judged."""
        out = {k: self.info.get(k) for k in ("median", "level", "peak", "note")
               if self.info.get(k) is not None}
        out["clusters"] = len(self.info.get("candidates", []))
        return out


def parse_mode(value):
    """'AUTO', 'OFF' or a count 1..MAX_SUNS (int or digits); 0 means 'OFF'.

    Raises ValueError with a clear message otherwise.
    """
    if isinstance(value, str):
        v = value.strip().upper()
        if v in ("AUTO", "OFF"):
            return v
        if v.isdigit():
            value = int(v)
        else:
            raise ValueError(f"suns must be AUTO, OFF or a count 0..{MAX_SUNS}, got {value!r}")
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"suns must be AUTO, OFF or a count 0..{MAX_SUNS}, got {value!r}")
    n = int(value)
    if not 0 <= n <= MAX_SUNS:
        raise ValueError(f"suns must be AUTO, OFF or a count 0..{MAX_SUNS}, got {n}")
    return "OFF" if n == 0 else n


def texel_solid_angles(H, W):
    """(H,) solid angle of one texel per row: the projection's quadrature weights
    (Fejer rows x 2 pi / W); they sum to 4 pi over the map."""
    return fejer_row_weights(H) * (2.0 * np.pi / W)


# ---------------------------------------------------------------------------
# clusters

def _neighbour_ids(rows, cols, H, W, dr, dc):
    """Flat ids of the (dr, dc) neighbours, wrapping in phi and across the poles."""
    r = rows + dr
    c = cols + dc
    over = r < 0
    under = r >= H
    c = np.where(over | under, c + W // 2, c)
    r = np.where(over, -r - 1, np.where(under, 2 * H - 1 - r, r))
    return r * W + np.mod(c, W)


def _components(ids, H, W):
    """Connected components of a sorted array of flat texel ids: labels (n,)
    (the smallest position in each component), by vectorised union-find."""
    n = ids.size
    parent = np.arange(n)
    if n < 2:
        return parent
    rows, cols = np.divmod(ids, W)
    ea, eb = [], []
    for dr, dc in _NEIGHBOURS:
        t = _neighbour_ids(rows, cols, H, W, dr, dc)
        pos = np.minimum(np.searchsorted(ids, t), n - 1)
        hit = ids[pos] == t
        ea.append(np.flatnonzero(hit))
        eb.append(pos[hit])
    a = np.concatenate(ea)
    b = np.concatenate(eb)
    while a.size:
        pa, pb = parent[a], parent[b]
        diff = pa != pb
        if not diff.any():
            break
        np.minimum.at(parent, np.maximum(pa, pb)[diff], np.minimum(pa, pb)[diff])
        while True:                      # pointer jumping to the roots
            up = parent[parent]
            if np.array_equal(up, parent):
                break
            parent = up
    return parent


def _spread(weights, dirs):
    """(unit centroid, disc-equivalent spread sqrt(2 mean theta^2)) of weighted dirs."""
    v = weights @ dirs
    norm = np.linalg.norm(v)
    if not norm > 0:
        return None, math.inf
    s = v / norm
    chord = np.linalg.norm(dirs - s, axis=1)
    theta = 2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0))
    mean_sq = float(weights @ (theta * theta)) / float(weights.sum())
    return s, math.sqrt(2.0 * mean_sq)


def _compact_pieces(ids, lum_flat, dirs_flat, omega_flat, level, max_radius, H, W):
    """Split the candidate texels into compact pieces (arrays of flat ids)."""
    pieces = []
    stack = [(ids, level)]
    while stack:
        sub, lev = stack.pop()
        labels = _components(sub, H, W)
        order = np.argsort(labels, kind="stable")
        cuts = np.flatnonzero(np.diff(labels[order])) + 1
        for part in np.split(sub[order], cuts):
            part = np.sort(part)
            w = lum_flat[part] * omega_flat[part]
            _, spread = _spread(w, dirs_flat[part])
            if spread <= max_radius:
                pieces.append(part)
                continue
            higher = part[lum_flat[part] > 2.0 * lev]
            if higher.size:
                stack.append((higher, 2.0 * lev))
    return pieces


def _ring(part, taken, H, W):
    """Flat ids within RING texels of a piece, outside every piece."""
    rows, cols = np.divmod(part, W)
    ring = []
    for dr in range(-RING, RING + 1):
        for dc in range(-RING, RING + 1):
            if dr or dc:
                ring.append(_neighbour_ids(rows, cols, H, W, dr, dc))
    ring = np.unique(np.concatenate(ring))
    return ring[~taken[ring]]


class _Directions:
    """Pixel-centre directions of flat texel ids, computed on demand (``d[ids]``)."""

    def __init__(self, H, W):
        self.H, self.W = H, W

    def __getitem__(self, ids):
        rows, cols = np.divmod(np.asarray(ids), self.W)
        u = (cols + 0.5) / self.W
        v = 1.0 - (rows + 0.5) / self.H
        return equirect_uv_to_direction(u, v)


#: Image rows per block where detect_suns converts to float64.
_ROW_BLOCK = 64


def _weighted_median_rows(lum, omega_row):
    """_weighted_median(lum.ravel(), row weights broadcast), bit for bit, without
    materialising the per-texel weights or the sorted values (3 fewer full-size
    float64 arrays)."""
    W = lum.shape[1]
    order = np.argsort(lum, axis=None)
    cum = np.empty(order.size)
    step = 1 << 20
    for a in range(0, order.size, step):
        cum[a:a + step] = omega_row[order[a:a + step] // W]
    np.cumsum(cum, out=cum)
    if cum.size == 0 or cum[-1] <= 0:
        return 0.0
    return float(lum.ravel()[order[np.searchsorted(cum, 0.5 * cum[-1])]])


def _weighted_median(values, weights):
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    if cum.size == 0 or cum[-1] <= 0:
        return 0.0
    return float(values[order][np.searchsorted(cum, 0.5 * cum[-1])])


def detect_suns(image, mode="AUTO", *, threshold=THRESHOLD, max_radius=MAX_RADIUS,
                min_share=MIN_SHARE, max_suns=MAX_SUNS):
    """Find compact, very bright clusters of an equirect map (module docstring).

    image: (H, W, 3) finite, non-negative radiance, row 0 at +Z.
    mode: 'AUTO', 'OFF' or a count (see ``parse_mode``).
    Returns a Detection: suns in image space (brightest first), the residual
    map (float32) with their texels replaced by the local sky level, and info
    (median, threshold, total power, the compact candidates with why each was
    kept or not).
    """
    mode = parse_mode(mode)
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] < 3:
        raise ValueError(f"image must have shape (H, W, 3), got {img.shape}")
    img = img[..., :3]
    if not np.isfinite(img).all():
        raise ValueError("image must be finite (sanitize it first)")
    H, W = img.shape[:2]
    omega_row = texel_solid_angles(H, W)
    info = {"mode": mode, "resolution": [int(W), int(H)], "threshold": float(threshold),
            "max_radius": float(max_radius), "min_share": float(min_share), "candidates": []}
    # Row blocks: no full-size float64 copy of the image (an 8192 x 4096 map
    # would need 805 MB for each; issue 6 "huge maps").
    lum = np.empty((H, W))
    total_rgb = np.zeros(3)
    for r0 in range(0, H, _ROW_BLOCK):
        blk = img[r0:r0 + _ROW_BLOCK].astype(np.float64)
        lum[r0:r0 + _ROW_BLOCK] = np.clip(blk @ LUMA, 0.0, None)
        total_rgb += np.einsum("hwc,h->c", np.clip(blk, 0.0, None), omega_row[r0:r0 + _ROW_BLOCK])
    omega = np.broadcast_to(omega_row[:, None], (H, W))
    total = float(total_rgb @ LUMA)
    median = _weighted_median_rows(lum, omega_row)
    peak = float(lum.max(initial=0.0))
    level = max(threshold * median, PEAK_FLOOR * peak)
    residual = np.array(img, dtype=np.float32)
    info.update(median=median, peak=peak, level=level, total_power=total_rgb.tolist())
    if mode == "OFF" or total <= 0.0 or peak <= level:
        return Detection([], residual, info)

    lum_flat = lum.ravel()
    omega_flat = omega.ravel()
    ids = np.flatnonzero(lum_flat > level)
    dirs_flat = _Directions(H, W)
    pieces = _compact_pieces(ids, lum_flat, dirs_flat, omega_flat, level, max_radius, H, W)
    taken = np.zeros(H * W, dtype=bool)
    for part in pieces:
        taken[part] = True
    flat = img.reshape(-1, 3)
    global_fill = None

    found = []
    for part in pieces:
        ring = _ring(part, taken, H, W)
        if ring.size:
            fill = np.median(flat[ring].astype(np.float64), axis=0)
        else:
            if global_fill is None:
                global_fill = np.array([_weighted_median(flat[:, c].astype(np.float64), omega_flat)
                                        for c in range(3)])
            fill = global_fill
        values = flat[part].astype(np.float64)
        filled = np.minimum(values, fill[None, :])
        excess = values - filled
        power = excess.T @ omega_flat[part]
        w = (excess @ LUMA) * omega_flat[part]
        if not w.sum() > 0:
            continue
        s, spread = _spread(w, dirs_flat[part])
        h2 = float(omega_flat[part].mean())
        radius = math.sqrt(spread * spread + 2.0 * h2 / 3.0)
        sun = Sun(direction=tuple(float(x) for x in s), radius=radius,
                  power=tuple(float(x) for x in power), share=float(w.sum() / total),
                  texels=int(part.size), peak=float(lum_flat[part].max()), spread=spread)
        found.append((sun, part, filled))
    found.sort(key=lambda f: -f[0].share)

    if mode == "AUTO":
        keep = [f for f in found if f[0].share >= min_share][:max_suns]
    else:
        keep = found[:min(int(mode), max_suns)]
    kept = {id(f[1]) for f in keep}
    for sun, part, _ in found:
        entry = sun.as_dict()
        if id(part) in kept:
            entry["kept"] = True
        elif mode == "AUTO" and sun.share < min_share:
            entry["kept"] = False
            entry["reason"] = f"share {sun.share:.2%} below {min_share:.0%}"
        else:
            entry["kept"] = False
            entry["reason"] = f"only {max_suns if mode == 'AUTO' else mode} sun(s) kept"
        info["candidates"].append(entry)
    info["candidates"] = info["candidates"][:16]
    flat_res = residual.reshape(-1, 3)
    for _, part, filled in keep:
        flat_res[part] = filled.astype(np.float32)
    if isinstance(mode, int) and len(keep) < mode:
        info["note"] = f"{mode} sun(s) asked for, {len(keep)} compact cluster(s) found"
    return Detection([f[0] for f in keep], residual, info)


def bright_clusters(image, threshold=THRESHOLD):
    """The candidate texels of ``detect_suns`` (luminance above ``threshold`` x
    the solid-angle weighted median and above PEAK_FLOOR x the peak), grouped
    into connected clusters as it groups them (8-neighbours, wrapping in phi
    and across the poles), before any compactness test: a list of sorted flat
    texel ids, the most powerful cluster first.  A black or uniform map has none."""
    img = np.asarray(image)[..., :3]
    H, W = img.shape[:2]
    lum = np.clip(img.astype(np.float64) @ LUMA, 0.0, None)
    omega_row = texel_solid_angles(H, W)
    peak = float(lum.max(initial=0.0))
    level = max(threshold * _weighted_median_rows(lum, omega_row), PEAK_FLOOR * peak)
    ids = np.flatnonzero(lum.ravel() > level)
    if not ids.size:
        return []
    labels = _components(ids, H, W)
    order = np.argsort(labels, kind="stable")
    cuts = np.flatnonzero(np.diff(labels[order])) + 1
    parts = [np.sort(p) for p in np.split(ids[order], cuts)]
    power = [float(lum.ravel()[p] @ omega_row[p // W]) for p in parts]
    return [parts[i] for i in np.argsort(power)[::-1]]


def in_world(suns, rotation, strength=1.0):
    """Suns in world space: direction R^T d (README: world direction w looks the
    image up at R w), power x strength.  share, radius and the rest unchanged."""
    R = np.asarray(rotation, dtype=np.float64)
    out = []
    for sun in suns:
        d = R.T @ np.asarray(sun.direction, dtype=np.float64)
        d /= np.linalg.norm(d)
        out.append(Sun(direction=tuple(float(x) for x in d), radius=sun.radius,
                       power=tuple(float(x) * float(strength) for x in sun.power), share=sun.share,
                       texels=sun.texels, peak=sun.peak * float(strength), spread=sun.spread))
    return out


# ---------------------------------------------------------------------------
# shadow rays and shading

def _seed_angles(seeds):
    s = np.asarray(seeds, dtype=np.uint64)
    return (s >> np.uint64(11)).astype(np.float64) * (2.0 * np.pi / float(1 << 53))


def disc_directions(direction, radius, n, seeds):
    """n shadow-ray directions within a sun's disc for each of K vertices: (K, n, 3).

    One ray is the centre itself.  More rays are a Vogel (golden-angle) spiral,
    uniform in solid angle over the cap of the given angular radius, turned
    about the centre by a per-vertex angle from ``seeds`` (K,) uint64, so
    neighbouring vertices do not share one pattern.
    """
    if isinstance(n, bool) or int(n) != n or int(n) < 1:
        raise ValueError(f"rays per sun must be a positive whole number, got {n!r}")
    n = int(n)
    s = np.asarray(direction, dtype=np.float64)
    s = s / np.linalg.norm(s)
    k = np.asarray(seeds).shape[0]
    if n == 1:
        return np.broadcast_to(s, (k, 1, 3)).copy()
    # tangent frame of s (Duff et al. 2017)
    sign = math.copysign(1.0, s[2])
    a = -1.0 / (sign + s[2])
    b = s[0] * s[1] * a
    t1 = np.array([1.0 + sign * s[0] * s[0] * a, sign * b, -sign * s[0]])
    t2 = np.array([b, sign + s[1] * s[1] * a, -s[1]])
    i = np.arange(n, dtype=np.float64)
    cos_r = 1.0 - (i + 0.5) / n * (1.0 - math.cos(float(radius)))
    sin_r = np.sqrt(np.clip(1.0 - cos_r * cos_r, 0.0, None))
    ang = i[None, :] * _GOLDEN_ANGLE + _seed_angles(seeds)[:, None]       # (K, n)
    out = (cos_r[None, :, None] * s
           + (sin_r * np.cos(ang))[..., None] * t1
           + (sin_r * np.sin(ang))[..., None] * t2)
    return out


def sun_term(normals, directions, powers, visibility, albedo=1.0):
    """The suns' share of the relit colour: albedo * sum_s P_s max(N.s, 0) V_s / pi.

    normals (V, 3) unit (zero rows give 0), directions (S, 3) unit, powers
    (S, 3) RGB, visibility (V, S) in [0, 1]; albedo scalar, (3,) or (V, 3).
    Returns (V, 3) float64.
    """
    return sun_colour(sun_weights(normals, directions, visibility), powers, albedo)


def sun_weights(normals, directions, visibility, dtype=np.float64):
    """max(N.s, 0) V_s per sun and vertex: (S, V) of ``dtype``, one contiguous row
    per sun (a relight keeps them, float32, while the suns stay where they are).
    Rows of elementwise products: no BLAS call (OpenBLAS threads make small
    products slow on a busy machine)."""
    n = np.asarray(normals, dtype=dtype)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    vis = np.asarray(visibility, dtype=dtype).reshape(n.shape[0], -1)
    if vis.shape[1] < d.shape[0]:
        raise ValueError(f"visibility has {vis.shape[1]} suns, directions {d.shape[0]}")
    cols = [np.ascontiguousarray(n[:, i]) for i in range(3)]
    out = np.empty((d.shape[0], n.shape[0]), dtype=dtype)
    for s, (x, y, z) in enumerate(d.tolist()):
        row = out[s]
        np.multiply(cols[0], dtype(x), out=row)
        row += cols[1] * dtype(y)
        row += cols[2] * dtype(z)
        np.maximum(row, 0.0, out=row)
        row *= vis[:, s]
    return out


def sun_colour(weights, powers, albedo=1.0):
    """albedo * sum_s P_s w_s / pi from ``sun_weights`` (S, V): (V, 3) of their dtype."""
    w = np.asarray(weights)
    p = np.asarray(powers, dtype=np.float64).reshape(-1, 3) / np.pi
    alb = np.asarray(albedo, dtype=np.float64)
    if alb.ndim < 2:
        p = p * np.broadcast_to(alb, (3,))
    out = np.zeros((3, w.shape[1]), dtype=w.dtype)
    for c in range(3):
        for s in range(p.shape[0]):
            out[c] += w[s] * w.dtype.type(p[s, c])
    out = out.T
    if alb.ndim == 2:
        out = out * alb.astype(w.dtype)
    return out


def visibility_std(visibility, rays):
    """Standard error of a visible fraction estimated from ``rays`` rays
    (binomial, sqrt(V (1 - V) / rays)); 0 for a single ray, where the hard
    shadow is the model, not an estimate."""
    v = np.asarray(visibility, dtype=np.float64)
    if int(rays) <= 1:
        return np.zeros_like(v)
    return np.sqrt(np.clip(v * (1.0 - v), 0.0, None) / int(rays))
