"""Cosine-weighted hemisphere directions for ray-traced transfer, per vertex.

Every vertex gets its own randomised point set, generated from its own 64-bit
seed by a counter-based generator (splitmix64), so a vertex's directions do not
depend on which other vertices share its chunk, nor on how the ray axis is
split into batches.

Low-discrepancy set (``cosine_hemisphere``)
    The n points are the rank-1 Fibonacci lattice on the unit square,
    ``u_i = ((i + 1/2) / n, frac(i / phi))``, randomised per vertex by a
    Cranley-Patterson shift ``(s1, s2)`` (addition modulo 1).  The square is
    mapped to the unit disk by the area-preserving polar map
    ``r = sqrt(u1), phi = 2 pi u2`` and lifted to the hemisphere by Malley's
    method, ``z = sqrt(1 - r^2)``, which makes the density cos(theta)/pi.
    With the polar map, a rotation of the set about the normal is exactly a
    shift of u2, so the per-vertex random rotation about the normal *is* the
    azimuthal shift s2 (one random angle, uniform on [0, 2 pi)); s1 shifts the
    rings radially.  Each randomised set is still a Fibonacci lattice, and every
    single direction is exactly cosine-distributed, so estimates are unbiased.
    (This is the cosine-weighted "spherical Fibonacci" set.  Measured on the
    analytic half-space occluder, order 5, 200 vertices: Fibonacci or
    Hammersley, each under the polar or the concentric (Shirley-Chiu) disk map
    with a random rotation, all four are within 10% of each other in transfer
    error at 16..1024 rays; this one was the lowest from 64 rays on.)

Random set (``random_cosine_hemisphere``)
    iid cosine-weighted directions (same polar map and lift of iid uniforms),
    kept as the baseline of the benchmark.

Frames (``tangent_frames``)
    Duff et al., "Building an Orthonormal Basis, Revisited" (JCGT 2017): a
    branchless basis that is continuous except across n.z = 0 and has no
    precision loss near n = -Z.

Normals are normalised here (robustly: scaled by their largest component first,
so tiny, denormal and huge components are fine).  A normal that is zero or not
finite is *invalid*: its directions are generated about +Z, and the transfer
code defines its transfer as 0 and casts no rays for it.

Pure numpy: never imports bpy or mathutils.
"""
import numpy as np

__all__ = [
    "normalize_normals",
    "tangent_frames",
    "vertex_seeds",
    "cosine_hemisphere",
    "random_cosine_hemisphere",
    "directions_batch",
    "directions_at",
    "SAMPLERS",
]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_MASK64 = (1 << 64) - 1
#: 1/phi = frac(phi): the Fibonacci lattice's second coordinate step.
_INV_PHI = (np.sqrt(5.0) - 1.0) / 2.0

# Stream slots of a vertex's generator (see _stream): the low-discrepancy set
# uses slots 0 and 1 for its Cranley-Patterson shift; the iid set uses slot
# 16 + 2 i + d for coordinate d of sample i.
_SLOT_SHIFT_RADIAL = 0
_SLOT_SHIFT_AZIMUTH = 1
_SLOT_IID_BASE = 16


def _mix(z):
    """splitmix64 finaliser of a uint64 array (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * _MIX1
        z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def _stream(seeds, slot):
    """Output number ``slot`` (an int or uint64 array broadcasting against
    seeds) of the splitmix64 generator started at each seed."""
    with np.errstate(over="ignore"):
        state = seeds + (np.asarray(slot, dtype=np.uint64) + np.uint64(1)) * _GOLDEN
    return _mix(state)


def _to_unit(bits):
    """uint64 -> float64 uniform on [0, 1) from the top 53 bits."""
    return (bits >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def check_seeds(seeds, k):
    s = np.asarray(seeds)
    if s.shape != (k,):
        raise ValueError(f"seeds must have shape ({k},), one per normal, got {s.shape}")
    if s.dtype != np.uint64:
        if not np.issubdtype(s.dtype, np.integer):
            raise ValueError(f"seeds must be integers (uint64), got dtype {s.dtype}")
        s = s.astype(np.uint64)  # negative ints wrap, which is fine for seeds
    return s


def vertex_seeds(base_seed, vertex_ids):
    """Stable per-vertex seeds: ``splitmix64(splitmix64(base) ^ splitmix64(id))``.

    base_seed: any Python int (taken modulo 2**64).  vertex_ids: integer array
    of global vertex indices.  Returns a uint64 array of the same shape, so
    vertex i gets the same samples in whatever chunk it is baked.
    """
    base = np.uint64(int(base_seed) & _MASK64)
    ids = np.asarray(vertex_ids)
    if ids.size and not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"vertex_ids must be integers, got dtype {ids.dtype}")
    ids = ids.astype(np.uint64)
    with np.errstate(over="ignore"):
        hb = _mix(base + _GOLDEN)
        return _mix((hb ^ _mix(ids + _GOLDEN)) + _GOLDEN)


def normalize_normals(normals):
    """Robust unit normals and their validity.

    normals: (K, 3).  Returns (unit (K, 3) float64, valid (K,) bool).  Rows are
    scaled by their largest absolute component before the length is taken, so
    no square under- or overflows.  Invalid rows (all zero, or any component
    NaN/inf) become +Z and valid = False.
    """
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 2 or n.shape[1] != 3:
        raise ValueError(f"normals must have shape (K, 3), got {n.shape}")
    with np.errstate(invalid="ignore"):
        scale = np.max(np.abs(n), axis=1) if n.shape[0] else np.zeros(0)
        valid = np.isfinite(n).all(axis=1) & (scale > 0)
    m = n[valid] / scale[valid, None]
    m /= np.sqrt(np.einsum("ij,ij->i", m, m))[:, None]
    unit = np.zeros_like(n)
    unit[:, 2] = 1.0
    unit[valid] = m
    return unit, valid


def _frames_of_unit(n):
    """Duff et al. (2017) basis of unit normals: (K, 3, 3), rows (t, b, n)."""
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    sign = np.copysign(1.0, z)
    a = -1.0 / (sign + z)
    b = x * y * a
    f = np.empty(n.shape[:1] + (3, 3))
    f[:, 0, 0] = 1.0 + sign * x * x * a
    f[:, 0, 1] = sign * b
    f[:, 0, 2] = -sign * x
    f[:, 1, 0] = b
    f[:, 1, 1] = sign + y * y * a
    f[:, 1, 2] = -y
    f[:, 2] = n
    return f


def tangent_frames(normals):
    """Right-handed orthonormal frames about normals: (K, 3, 3) float64.

    ``frames[k]`` has rows (tangent, bitangent, normal); a local direction
    (x, y, z) with z along the normal maps to world space as
    ``local @ frames[k]``.  Normals are normalised first; invalid ones get the
    identity frame (+Z).
    """
    unit, _ = normalize_normals(normals)
    return _frames_of_unit(unit)


def _lift(u1, cos_phi, sin_phi):
    """Polar map of the unit square to the disk (radius sqrt(u1), angle phi),
    lifted to the hemisphere (Malley): local cosine-weighted directions as
    components (x, y, z), each shaped like u1."""
    r = np.sqrt(u1)
    return r * cos_phi, r * sin_phi, np.sqrt(1.0 - u1)


def _to_world(local, frames):
    """Local components (x, y, z), each (K, r), to world directions (K, r, 3).

    Written out so that each vertex's result does not depend on the batch shape
    (no BLAS blocking).  The result is a view of component-major storage
    (3, K, r): ``np.moveaxis(dirs, 2, 0)`` gives each component as one
    contiguous array, which is what the ray caster and the SH basis read.
    """
    x, y, z = local
    out = np.empty((3,) + x.shape)
    for c in range(3):
        np.multiply(x, frames[:, None, 0, c], out=out[c])
        out[c] += y * frames[:, None, 1, c]
        out[c] += z * frames[:, None, 2, c]
    return np.moveaxis(out, 0, -1)


def _ld_local(n, i, seeds):
    """Samples ``i`` (a float64 index array, shared by all vertices) of each
    vertex's shifted n-point Fibonacci set, in local coordinates (x, y, z), each
    (K, len(i)).

    The azimuth 2 pi (frac(i / phi) + s2) takes its cosine and sine by angle
    addition from those of the lattice (one per sample, shared by all vertices)
    and of the shift (one per vertex), so no trigonometric function is
    evaluated per ray.
    """
    s1 = _to_unit(_stream(seeds, _SLOT_SHIFT_RADIAL))[:, None]
    s2 = (2.0 * np.pi) * _to_unit(_stream(seeds, _SLOT_SHIFT_AZIMUTH))[:, None]
    u1 = (i + 0.5) / n + s1
    u1 -= np.floor(u1)
    base = (2.0 * np.pi) * np.mod(i * _INV_PHI, 1.0)
    cb, sb, cs, ss = np.cos(base), np.sin(base), np.cos(s2), np.sin(s2)
    return _lift(u1, cb * cs - sb * ss, sb * cs + cb * ss)


def check_count(n):
    if isinstance(n, bool) or int(n) != n or int(n) < 1:
        raise ValueError(f"number of directions must be a positive whole number, got {n!r}")
    return int(n)


def _iid_local(i, seeds):
    """Samples ``i`` (an index array) of each vertex's iid cosine-weighted stream,
    local coordinates: (K, len(i), 3)."""
    slots = np.uint64(_SLOT_IID_BASE) + np.uint64(2) * np.asarray(i).astype(np.uint64)
    u1 = _to_unit(_stream(seeds[:, None], slots[None, :]))
    phi = (2.0 * np.pi) * _to_unit(_stream(seeds[:, None], slots[None, :] + np.uint64(1)))
    return _lift(u1, np.cos(phi), np.sin(phi))


#: Names accepted by ``directions_batch`` (and by transfer.shadowed_transfer).
SAMPLERS = ("low_discrepancy", "random")


def directions_batch(sampler, n, start, stop, unit_normals, seeds):
    """Directions start..stop-1 of the n-direction set of each vertex.

    sampler: "low_discrepancy" (``cosine_hemisphere``) or "random"
    (``random_cosine_hemisphere``).  unit_normals must already be unit (see
    ``normalize_normals``) and seeds uint64 (K,); nothing is validated here.
    The result is bit-identical to the same slice of the full set, which is how
    the transfer code generates its rays batch by batch.  It is a (K, b, 3) view
    of component-major storage (see ``_to_world``).
    """
    return directions_at(sampler, n, np.arange(start, stop, dtype=np.float64), unit_normals, seeds)


def directions_at(sampler, n, indices, unit_normals, seeds):
    """Directions number ``indices`` (an int or float array, shared by all
    vertices) of the n-direction set of each vertex, as ``directions_batch``
    gives them (bit-identical to the same samples of the full set): the
    early-stop rounds (core.stopping) cast strided subsets of the set."""
    i = np.asarray(indices, dtype=np.float64)
    if sampler == "low_discrepancy":
        local = _ld_local(n, i, seeds)
    elif sampler == "random":
        local = _iid_local(i, seeds)
    else:
        raise ValueError(f"unknown sampler {sampler!r}; expected one of {SAMPLERS}")
    return _to_world(local, _frames_of_unit(unit_normals))


def cosine_hemisphere(n, normals, seeds):
    """n cosine-weighted low-discrepancy directions about each normal.

    normals: (K, 3) (normalised here; invalid ones -> directions about +Z).
    seeds: (K,) uint64, e.g. from ``vertex_seeds``.
    Returns (K, n, 3) float64 unit vectors, density cos(theta)/pi about the
    normal; sample i of vertex k depends only on (n, i, normals[k], seeds[k]).
    """
    n = check_count(n)
    unit, _ = normalize_normals(normals)
    seeds = check_seeds(seeds, unit.shape[0])
    return directions_batch("low_discrepancy", n, 0, n, unit, seeds)


def random_cosine_hemisphere(n, normals, seeds):
    """n iid cosine-weighted directions about each normal: (K, n, 3) float64.

    The baseline sampler.  Sample i of vertex k depends only on (i, normals[k],
    seeds[k]), so it is also independent of chunking.
    """
    n = check_count(n)
    unit, _ = normalize_normals(normals)
    seeds = check_seeds(seeds, unit.shape[0])
    return directions_batch("random", n, 0, n, unit, seeds)
