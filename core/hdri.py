"""Reading (and, for tests, writing) HDR environment images as EXR files.

Images are float32 arrays (H, W, 3) with row 0 at the top of the image, which
is +Z for an equirectangular map (README "Conventions"): EXR files store rows
top-down, so nothing is flipped here.  (Blender's ``image.pixels`` run
bottom-up; that is the Blender adapters' business, not this module's.)

The OpenEXR module (3.x API) is imported inside the functions, so ``core``
imports without it.
"""
import os

import numpy as np

from .errors import PRTError

__all__ = ["HDRIError", "read_exr", "write_exr", "sanitize"]


class HDRIError(PRTError, ValueError):
    """A missing, unreadable or colourless HDRI file.  The message names the path."""


def _pick_colour_channels(names):
    """Choose the channel names that make the colour, from one part's channel names.

    Returns ("rgb", (r, g, b)) or ("y", (y,)), or None.  Plain "R", "G", "B"
    win; then layered names "<layer>.R/.G/.B" (Blender's multilayer files),
    preferring a layer whose name contains "Combined", then the first layer in
    sorted order; then a luminance channel "Y" (or "<layer>.Y").  Matching is
    exact first and case-insensitive as a fallback.
    """
    names = list(names)

    def find(pool, fold):
        key = (lambda s: s.lower()) if fold else (lambda s: s)
        by_key = {}
        for n in pool:
            by_key.setdefault(key(n), n)
        rgb = [key(c) for c in "RGB"]
        if all(k in by_key for k in rgb):
            return "rgb", tuple(by_key[k] for k in rgb)
        prefixes = set()
        for n in pool:
            head, dot, tail = n.rpartition(".")
            if dot and key(tail) == key("R"):
                prefixes.add(head)
        layered = []
        for p in prefixes:
            want = [key(p + "." + c) for c in "RGB"]
            if all(k in by_key for k in want):
                layered.append((p, tuple(by_key[k] for k in want)))
        if layered:
            layered.sort(key=lambda item: ("combined" not in item[0].lower(), item[0]))
            return "rgb", layered[0][1]
        if key("Y") in by_key:
            return "y", (by_key[key("Y")],)
        ys = sorted(n for n in pool if n.rpartition(".")[1] and key(n.rpartition(".")[2]) == key("Y"))
        if ys:
            return "y", (ys[0],)
        return None

    return find(names, False) or find(names, True)


def read_exr(path):
    """Read the first part of an EXR file as float32 (H, W, 3), rows top-down.

    Half, float and uint channels are accepted; RGB or RGBA (alpha is
    ignored); a luminance-only file ("Y") gives grey (R = G = B = Y; chroma
    channels RY/BY, if any, are ignored).  Only the first part of a multi-part
    file is read, and its data window (the pixels stored) is returned as is.
    Values are returned unchanged: NaN, Inf and negatives pass through (see
    :func:`sanitize`).

    Raises HDRIError, naming the path, when the file is missing, is not a
    readable EXR, has no colour or luminance channels, or has subsampled
    colour channels.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise HDRIError(f"HDRI file not found: {path}")
    try:
        import OpenEXR
    except ImportError as exc:  # pragma: no cover - the venv has it
        raise HDRIError(f"cannot read {path}: the OpenEXR Python module is not installed") from exc
    try:
        exr = OpenEXR.File(path, separate_channels=True)
        parts = exr.parts
        if not parts:
            raise HDRIError(f"EXR file has no image parts: {path}")
        part = parts[0]
        channels = dict(part.channels)
    except HDRIError:
        raise
    except Exception as exc:  # OpenEXR raises RuntimeError / ValueError
        raise HDRIError(f"cannot read EXR file {path}: {exc}") from exc

    choice = _pick_colour_channels(channels.keys())
    if choice is None:
        found = ", ".join(sorted(channels)) or "none"
        raise HDRIError(f"EXR file has no RGB or Y channels (found: {found}): {path}")
    kind, chosen = choice
    planes = []
    for name in chosen:
        ch = channels[name]
        if getattr(ch, "xSampling", 1) != 1 or getattr(ch, "ySampling", 1) != 1:
            raise HDRIError(f"EXR channel {name!r} is subsampled, which is not supported: {path}")
        px = np.asarray(ch.pixels)
        if px.ndim != 2:
            raise HDRIError(f"EXR channel {name!r} has unexpected shape {px.shape}: {path}")
        planes.append(px)
    shape = planes[0].shape
    if any(p.shape != shape for p in planes):
        raise HDRIError(f"EXR colour channels differ in size: {path}")
    out = np.empty(shape + (3,), dtype=np.float32)
    if kind == "rgb":
        for c, p in enumerate(planes):
            out[..., c] = p
    else:
        out[...] = planes[0][..., None]
    return out


def write_exr(path, image, half=False):
    """Write an image as a single-part, ZIP-compressed scanline EXR.

    image: (H, W, 3) -> R, G, B; (H, W, 4) -> R, G, B, A; (H, W) or (H, W, 1)
    -> Y (luminance).  Row 0 is the top row.  half=True stores 16-bit floats.
    """
    import OpenEXR

    path = os.fspath(path)
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    dtype = np.float16 if half else np.float32
    if img.ndim == 2:
        names = ("Y",)
        planes = (img,)
    elif img.ndim == 3 and img.shape[2] in (3, 4):
        names = "RGBA"[: img.shape[2]]
        planes = tuple(img[..., c] for c in range(img.shape[2]))
    else:
        raise ValueError(f"image must be (H, W), (H, W, 3) or (H, W, 4), got shape {img.shape}")
    if img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"image must not be empty, got shape {img.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        channels = {n: np.ascontiguousarray(p, dtype=dtype) for n, p in zip(names, planes)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, channels).write(path)


#: Values cleaned per block by sanitize (bounds its temporaries to a few MB).
_SANITIZE_BLOCK = 1 << 20


def sanitize(image, copy=True):
    """Replace NaN, +Inf, -Inf and negative values by 0, and count them.

    Returns (clean, counts): clean is a float32 array of the input's shape,
    counts is a dict {"nan", "posinf", "neginf", "negative"} of the number of
    *values* (channel samples, not pixels) replaced.  "negative" counts finite
    values below 0 only; -0.0 becomes +0.0 and is not counted.  Values too
    large for float32 (from a float64 input) become +Inf on conversion and are
    counted as "posinf".

    copy=True (default): clean is a new array and the input is never modified.
    copy=False: a writeable, C-contiguous float32 input is cleaned in place and
    returned (any other input is still copied), so an 8192 x 4096 map costs no
    second full-size array.  Either way the work goes block by block, so the
    temporaries (masks) stay a few MB whatever the size of the image.
    """
    img = np.asarray(image)
    in_place = (not copy and img.dtype == np.float32 and img.flags.c_contiguous
                and img.flags.writeable)
    if not in_place:
        with np.errstate(over="ignore", invalid="ignore"):
            img = img.astype(np.float32, copy=True)
    flat = img.reshape(-1)
    counts = {"nan": 0, "posinf": 0, "neginf": 0, "negative": 0}
    for start in range(0, flat.size, _SANITIZE_BLOCK):
        block = flat[start:start + _SANITIZE_BLOCK]
        nan = np.isnan(block)
        posinf = np.isposinf(block)
        neginf = np.isneginf(block)
        negative = block < 0  # NaN compares False; -Inf is excluded below
        negative &= ~neginf
        counts["nan"] += int(np.count_nonzero(nan))
        counts["posinf"] += int(np.count_nonzero(posinf))
        counts["neginf"] += int(np.count_nonzero(neginf))
        counts["negative"] += int(np.count_nonzero(negative))
        bad = nan | posinf | neginf | negative | (block == 0)  # (== 0) turns -0.0 into +0.0
        block[bad] = 0.0
    return img, counts
