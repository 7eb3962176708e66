"""Chunked bakes (``bake --chunk I/N``, ``--workers``, ``merge``): which vertices
belong to which share, the --chunk spelling, and the part files a share is
written to and merged from."""
import dataclasses
import json

import numpy as np

from .errors import BakeInputError
from .results import jsonable
from .settings import BakeSettings


# --- shares, parts and merging -----------------------------------------------------

#: Vertices per block of a share: block b of the job (numbered across its objects in
#: order) belongs to share b mod N, so every share samples the whole scene.
SHARE_BLOCK = 64
PART_FORMAT = "prt-lighting-bake-part"
PART_VERSION = 2          # 2: parts carry their share's error-estimate draw


def normal_share(share):
    """(indices, N) from (I, N) or (iterable of I, N), checked."""
    idx, count = share
    idx = (int(idx),) if np.isscalar(idx) else tuple(sorted({int(i) for i in idx}))
    count = int(count)
    if count < 1 or not idx or idx[0] < 0 or idx[-1] >= count:
        raise BakeInputError(f"Chunk {format_chunk(idx, count)}: need N >= 1 and 0 <= I < N")
    return idx, count


def share_ids(nv, index, count, block_offset=0, block=SHARE_BLOCK):
    """Vertex ids (sorted) of share ``index`` (an index or several) of ``count`` of an
    object with nv vertices whose first block is block number ``block_offset`` of the job."""
    indices, count = normal_share((index, count))
    blocks = np.arange(-(-nv // block))
    mine = blocks[np.isin((blocks + block_offset) % count, indices)]
    if not len(mine):
        return np.zeros(0, dtype=np.int64)
    ids = (mine[:, None] * block + np.arange(block)[None, :]).ravel()
    return ids[ids < nv].astype(np.int64)


def parse_chunk(text):
    """'I/N', 'I-J/N' (shares I to J) or 'I,J,K/N' -> ((indices), N), with a clear error."""
    try:
        spec, n = str(text).split("/")
        idx = []
        for item in spec.split(","):
            a, _, b = item.partition("-")
            idx += list(range(int(a), int(b) + 1)) if b else [int(a)]
        n = int(n)
    except ValueError:
        raise BakeInputError(f"--chunk takes I/N (share I of N, counted from 0; or I-J/N, "
                             f"I,J/N), got '{text}'") from None
    if n < 1 or not idx or min(idx) < 0 or max(idx) >= n:
        raise BakeInputError(f"--chunk {text}: need N >= 1 and 0 <= I < N")
    return tuple(sorted(set(idx))), n


def format_chunk(indices, count):
    """The --chunk spelling of shares ``indices`` of ``count``."""
    idx = sorted(int(i) for i in ((indices,) if np.isscalar(indices) else indices))
    if len(idx) > 1 and idx == list(range(idx[0], idx[-1] + 1)):
        return f"{idx[0]}-{idx[-1]}/{count}"
    return f"{','.join(str(i) for i in idx)}/{count}"


def _blend_path():
    import bpy
    return bpy.data.filepath or None


def settings_dict(s, order_requested):
    """Every field of the settings (whatever fields BakeSettings has), as JSON."""
    d = jsonable(dataclasses.asdict(s))
    d["order"] = order_requested
    return d


def job_part(job):
    """A share's results as a part: (header dict, {name: numpy array})."""
    if job.share is None:
        raise BakeInputError("Only a share of a bake (--chunk I/N) makes a part")
    s = job.settings
    header = {"format": PART_FORMAT, "version": PART_VERSION,
              "chunk": format_chunk(*job.share), "shares": list(job.share[0]),
              "count": job.share[1],
              "blend": _blend_path(), "objects": [], "settings": settings_dict(s, job.order_requested),
              "order": s.order, "order_choice": job.order_choice, "ray_engine": job.ray_engine,
              "seconds": {k: round(v, 6) for k, v in job.seconds.items()}}
    arrays = {}
    for k, res in enumerate(job.results.values()):
        rep, share = res.report, res.share
        header["objects"].append({"name": rep["name"], "vertices": rep["vertices"],
                                  "fingerprint": res.fingerprint, "rays_cast": rep["rays_cast"],
                                  "rays_culled": int(job.culled.get(rep["name"], 0)),
                                  "estimate_rays": int((share.estimate_draw or {}).get("rays", 0)),
                                  "seconds": {a: round(b, 6) for a, b in
                                              job.object_seconds.get(rep["name"], {}).items()}})
        per_vertex = {"ids": share.ids, "transfer": res.transfer, "noise": share.noise, "miss": share.miss,
                      "rays": share.rays, "open": share.open, "valid": share.valid}
        for key in ("ids",) + PER_VERTEX_ARRAYS:
            arrays[f"{key}_{k}"] = np.asarray(per_vertex[key])
        draw = share.estimate_draw
        if draw is not None:
            for key in ("ids", "weights", "reps", "noises"):
                if draw[key] is not None:
                    arrays[f"est_{key}_{k}"] = np.asarray(draw[key])
    return header, arrays


def settings_from_part(header):
    """The BakeSettings a part was baked with."""
    d = dict(header["settings"])
    known = {f.name for f in dataclasses.fields(BakeSettings)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise BakeInputError(f"{header.get('path', 'A part')} was baked by another version of PRT "
                             f"Lighting (settings {', '.join(unknown)}): bake the parts again")
    return BakeSettings(**d)


def write_part(path, header, arrays):
    """One share of a bake as an uncompressed .npz: a JSON header and, per object k,
    ids_k (global vertex ids), transfer_k (float64), noise_k, miss_k, rays_k, open_k, valid_k,
    and for shadowed bakes the share's error-estimate draw (estimate.draw_replicates):
    est_ids_k, est_weights_k, est_reps_k and est_noises_k."""
    import os
    payload = {"header": np.frombuffer(json.dumps(jsonable(header)).encode("utf-8"), dtype=np.uint8)}
    payload.update(arrays)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.abspath(path) + ".tmp"
    try:                        # a complete part or none (no .tmp left behind either)
        with open(tmp, "wb") as f:
            np.savez(f, **payload)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def read_part(path):
    """(header, arrays) of a part file, with one clear line, naming the file, for
    anything else: a missing file or a folder, a file that is not an .npz archive
    (it says what it looks like), one damaged or cut short, an .npz that is no
    part, a part of another format version, one without a header field or an
    object's arrays."""
    header, arrays = _load_npz(path)
    if not isinstance(header, dict) or header.get("format") != PART_FORMAT:
        raise BakeInputError(f"'{path}' is an .npz archive but not a PRT bake part")
    if header.get("version") != PART_VERSION:
        raise BakeInputError(f"'{path}' is a bake part of format version {header.get('version')}, "
                             f"this PRT Lighting reads version {PART_VERSION}: bake the parts again "
                             f"with this version")
    objects = header.get("objects")
    if any(k not in header for k in ("count", "shares", "settings", "order")) or \
            not isinstance(objects, list) or \
            any(not isinstance(o, dict) or "name" not in o or "fingerprint" not in o for o in objects):
        raise BakeInputError(_damaged(path, "its header lacks fields"))
    for k in range(len(objects)):
        if any(f"{key}_{k}" not in arrays for key in ("ids",) + PER_VERTEX_ARRAYS):
            raise BakeInputError(_damaged(path, f"the arrays of object {k} are missing"))
    header["path"] = str(path)
    return header, arrays


def _damaged(path, why):
    return f"'{path}' is damaged or cut short ({why}): bake its share again (bake --chunk)"


def _load_npz(path):
    """(decoded JSON header, other arrays) of an .npz file with a "header" array."""
    import os
    import zipfile
    from ..blender.files import file_kind
    if os.path.isdir(path):
        raise BakeInputError(f"'{path}' is a folder, not a part file (bake --chunk-out writes those)")
    if not os.path.isfile(path):
        raise BakeInputError(f"No such part file: {path}")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != b"PK\x03\x04":           # every zip (np.savez) starts so
        kind = file_kind(path) if magic else None
        what = ": it is empty" if not magic else f": it looks like {kind}" if kind else ""
        raise BakeInputError(f"'{path}' is not a PRT bake part (not an .npz archive{what})")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "header" not in z.files:
                raise BakeInputError(f"'{path}' is an .npz archive but not a PRT bake part (no header)")
            header = json.loads(bytes(z["header"]).decode("utf-8"))
            return header, {k: z[k] for k in z.files if k != "header"}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise BakeInputError(_damaged(path, exc)) from None


def check_parts(parts):
    """Parts that belong together and cover every share exactly once; returns
    (settings, object names)."""
    if not parts:
        raise BakeInputError("merge needs at least one part")
    first = parts[0][0]
    count = int(first["count"])
    seen = {}
    for header, _ in parts:
        n = int(header["count"])
        if n != count:
            raise BakeInputError(f"Parts of different splits: {first['path']} is of {count} shares, "
                                 f"{header['path']} of {n}")
        if header["settings"] != first["settings"] or header["order"] != first["order"]:
            raise BakeInputError(f"{header['path']} was baked with other settings than {first['path']}")
        if header.get("ray_engine") != first.get("ray_engine"):
            raise BakeInputError(f"{header['path']} was cast by the {header.get('ray_engine')} ray engine, "
                                 f"{first['path']} by {first.get('ray_engine')}: bake every share with "
                                 f"the same --ray-engine")
        names = [o["name"] for o in header["objects"]]
        prints = [o["fingerprint"] for o in header["objects"]]
        if names != [o["name"] for o in first["objects"]] or \
                prints != [o["fingerprint"] for o in first["objects"]]:
            raise BakeInputError(f"{header['path']} and {first['path']} are of different scenes or objects")
        for i in header["shares"]:
            if i in seen:
                raise BakeInputError(f"Share {i}/{n} is given twice: {seen[i]} and {header['path']}")
            seen[i] = header["path"]
    missing = sorted(set(range(count)) - set(seen))
    if missing:
        raise BakeInputError(f"Missing shares of {count}: {', '.join(f'{m}/{count}' for m in missing)}")
    return settings_from_part(first), [o["name"] for o in first["objects"]]


#: The per-vertex arrays of a part, in the order merge_parts fills them.
PER_VERTEX_ARRAYS = ("transfer", "noise", "miss", "rays", "open", "valid")


def merge_parts(parts, name, fingerprint, order, out):
    """Fill ``out``, the full per-vertex arrays of object ``name`` (PER_VERTEX_ARRAYS
    order: transfer (V, n), noise, miss, rays, open, valid), from the parts (checked)."""
    nv, n = out[0].shape
    covered = np.zeros(nv, dtype=np.int64)
    for header, arrays in parts:
        names = [o["name"] for o in header["objects"]]
        if name not in names:
            raise BakeInputError(f"Part {header['path']} has no object '{name}'")
        k = names.index(name)
        entry = header["objects"][k]
        if entry["fingerprint"] != fingerprint or int(header["order"]) != int(order):
            raise BakeInputError(
                f"'{name}' changed since {header['path']} was baked (mesh, placement, occluders, "
                f"world or settings differ): bake the parts again from this file")
        ids = arrays[f"ids_{k}"].astype(np.int64)
        t = arrays[f"transfer_{k}"]
        if t.shape != (len(ids), n) or (len(ids) and (ids.min() < 0 or ids.max() >= nv)):
            raise BakeInputError(f"Part {header['path']}: '{name}' has arrays of the wrong shape")
        for key, dest in zip(PER_VERTEX_ARRAYS, out):
            dest[ids] = arrays[f"{key}_{k}"]
        np.add.at(covered, ids, 1)
    if not (covered == 1).all():
        raise BakeInputError(f"The parts do not cover every vertex of '{name}' exactly once")


def estimate_draws(parts, name):
    """The error-estimate draws (estimate.draw_replicates) of object ``name``, one per
    part, or None if the parts carry none (an unshadowed bake)."""
    draws = []
    for header, arrays in parts:
        k = [o["name"] for o in header["objects"]].index(name)
        if f"est_ids_{k}" not in arrays:
            return None
        entry = header["objects"][k]
        draws.append({"ids": arrays[f"est_ids_{k}"].astype(np.int64), "weights": arrays[f"est_weights_{k}"],
                      "reps": arrays[f"est_reps_{k}"], "noises": arrays.get(f"est_noises_{k}"),
                      "rays": int(entry.get("estimate_rays", 0))})
    return draws
