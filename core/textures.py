"""Image textures sampled per point as Cycles samples them (CPU kernel), and
the Mapping node's transform of texture coordinates.

``sample(texels, uv, interpolation, extension)``
    texels (H, W, C) with rows bottom-up (``image.pixels`` order: row 0 is
    v = 0), uv (N, 2) -> (N, C).  Texel i covers [i, i + 1) / W, its centre at
    (i + 0.5) / W:

    * LINEAR: bilinear between the four nearest centres;
    * CLOSEST: the texel the point lies in;
    * CUBIC (and SMART, which Cycles' CPU kernel samples as cubic): the uniform
      cubic B-spline over the 4 x 4 nearest centres;
    * extension REPEAT (wraps), EXTEND (the edge texels continue), CLIP (taps
      outside the image are zero), MIRROR (repeats mirrored).

``mapping(vectors, kind, location, rotation, scale)``
    The Mapping node: POINT ``R (v s) + t``, TEXTURE ``R^-1 (v - t) / s``,
    VECTOR ``R (v s)``, NORMAL ``normalize(R (v / s))``, with R the XYZ Euler
    rotation (Rz Ry Rx).

Pure numpy: never imports bpy or mathutils.
"""
import numpy as np

__all__ = ["INTERPOLATIONS", "EXTENSIONS", "sample", "mapping", "euler_xyz"]

INTERPOLATIONS = ("LINEAR", "CLOSEST", "CUBIC", "SMART")
EXTENSIONS = ("REPEAT", "EXTEND", "CLIP", "MIRROR")


def _wrap(i, n, extension):
    """Texel indices i (any integers) -> valid indices, and a mask of the taps
    that exist (False only for CLIP outside the image)."""
    if extension == 'REPEAT':
        return np.mod(i, n), None
    if extension == 'MIRROR':
        m = np.mod(i, 2 * n)
        return np.where(m < n, m, 2 * n - 1 - m), None
    if extension == 'EXTEND':
        return np.clip(i, 0, n - 1), None
    inside = (i >= 0) & (i < n)
    return np.clip(i, 0, n - 1), inside


def _bspline_weights(t):
    """Uniform cubic B-spline weights of taps -1, 0, 1, 2 at fraction t: (N, 4)."""
    t2, t3 = t * t, t * t * t
    return np.stack([(1.0 - 3.0 * t + 3.0 * t2 - t3) / 6.0,
                     (4.0 - 6.0 * t2 + 3.0 * t3) / 6.0,
                     (1.0 + 3.0 * t + 3.0 * t2 - 3.0 * t3) / 6.0,
                     t3 / 6.0], axis=1)


def sample(texels, uv, interpolation='LINEAR', extension='REPEAT'):
    """texels (H, W, C) rows bottom-up, uv (N, 2) -> (N, C) float64 (see module doc)."""
    tex = np.asarray(texels)
    if tex.ndim != 3:
        raise ValueError(f"texels must be (H, W, C), got {tex.shape}")
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"unknown interpolation {interpolation!r}")
    if extension not in EXTENSIONS:
        raise ValueError(f"unknown extension {extension!r}")
    h, w, ch = tex.shape
    uv = np.nan_to_num(np.asarray(uv, dtype=np.float64).reshape(-1, 2), nan=0.0, posinf=0.0, neginf=0.0)
    x, y = uv[:, 0] * w, uv[:, 1] * h
    if interpolation == 'CLOSEST':
        ix, mx = _wrap(np.floor(x).astype(np.int64), w, extension)
        iy, my = _wrap(np.floor(y).astype(np.int64), h, extension)
        out = tex[iy, ix].astype(np.float64)
        keep = None if mx is None else (mx & my)
    else:
        x, y = x - 0.5, y - 0.5
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0
        x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
        if interpolation == 'LINEAR':
            offsets = (0, 1)
            wx = np.stack([1.0 - fx, fx], axis=1)
            wy = np.stack([1.0 - fy, fy], axis=1)
        else:
            offsets = (-1, 0, 1, 2)
            wx, wy = _bspline_weights(fx), _bspline_weights(fy)
        out = np.zeros((len(uv), ch))
        for b, dy in enumerate(offsets):
            iy, my = _wrap(y0 + dy, h, extension)
            for a, dx in enumerate(offsets):
                ix, mx = _wrap(x0 + dx, w, extension)
                weight = wx[:, a] * wy[:, b]
                if mx is not None:
                    weight = weight * (mx & my)
                out += weight[:, None] * tex[iy, ix]
        keep = None
    if keep is not None:
        out = np.where(keep[:, None], out, 0.0)
    return out


def euler_xyz(rotation):
    """The rotation matrix of an XYZ Euler (Blender's default order): Rz Ry Rx."""
    ax, ay, az = (float(a) for a in rotation)
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def mapping(vectors, kind, location=(0, 0, 0), rotation=(0, 0, 0), scale=(1, 1, 1)):
    """The Mapping node on (N, 3) vectors (see module doc)."""
    v = np.asarray(vectors, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(location, dtype=np.float64)
    s = np.asarray(scale, dtype=np.float64)
    r = euler_xyz(rotation)
    if kind == 'POINT':
        return (v * s) @ r.T + t
    if kind == 'TEXTURE':
        safe = np.where(s != 0.0, s, 1.0)
        return np.where(s != 0.0, ((v - t) @ r) / safe, 0.0)
    if kind == 'VECTOR':
        return (v * s) @ r.T
    if kind == 'NORMAL':
        safe = np.where(s != 0.0, s, 1.0)
        n = np.where(s != 0.0, v / safe, 0.0) @ r.T
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.where(length > 0.0, n / np.where(length > 0.0, length, 1.0), 0.0)
    raise ValueError(f"unknown mapping type {kind!r}")
