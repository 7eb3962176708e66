"""Any world Cycles can render, as an equirectangular map: the world reader's
general path (world.read_environment takes it for every tree that is not the
direct Environment Texture chain).

How the map is made (``Plan.load``):

1. A copy of the world (world_tree.analyse said what to change in it): Light
   Path outputs replaced by the values a diffuse ray has, the factored turn set
   to zero, the world volume unlinked, animation replaced by the values of the
   frame, world importance sampling off (it only speeds up surfaces).
2. A temporary scene that holds only that world and a panoramic
   equirectangular camera at the origin, turned so that the image follows
   core.projection's convention (measured: a world showing its own
   Generated direction renders to the direction of each pixel centre, within
   the box filter's area average); Cycles on the CPU, a box pixel filter one
   pixel wide (each pixel is the area average of the world over it), a fixed
   seed, no adaptive sampling, no denoising, no clamping.
3. A coarse pass of ``rows`` x 2 ``rows`` pixels (128 rows up to order 16, 8
   rows per band above; 32 for PREVIEW) at up to 16 samples per pixel.
4. Fine crops: around each Sky Texture sun disc (world_tree's hints) and each
   compact cluster of very bright texels of the coarse pass
   (core.sun.bright_clusters), a border render of the same camera at
   ``fine_rows`` (512 rows, 0.35 degree texels as Blender's bundled HDRIs; more
   for a smaller sun disc, up to 1024; 128 for PREVIEW) with up to 64
   samples per pixel, and the disc's own texels (core.refine.core_box) once
   more with up to 4096; core.refine composes the map.  So a sun disc a
   fraction of a coarse texel wide gets its power and direction from thousands
   of samples per texel (tests/test_world_render.py checks them against the sun the Sky
   Texture is set to).
5. Everything temporary is removed (scene, camera, world copy, node group
   copies, the Render Result image when there was none, the EXR files); the
   user's scenes and render settings are never touched.  The passes share
   one Cycles session (persistent data): a Sky Texture's precomputation, which
   costs about a second (measured), is made once per map.  A temporary scene's
   render is kept apart from the user's own render result (Blender keeps one
   per scene; measured in 4.2 and 5.3).

Maps are cached (blender/cache.Cache "world renders") under world_tree's
fingerprint, the quality and the resolution: an unchanged world is not
rendered again.  Cycles' console output is silenced while it renders.
"""
import contextlib
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from ..core import hdri, refine
from ..core import sun as core_sun
from . import cache, world_tree
from .world_images import exr_reader_available
from .world_nodes import WorldError, input_socket

__all__ = ["QUALITIES", "Plan", "plan", "is_cached", "render_count"]

QUALITIES = ("FULL", "PREVIEW")
#: Coarse rows (the map is 2 rows wide) up to order 16; 8 rows per band above.
BASE_ROWS = {"FULL": 128, "PREVIEW": 32}
ROWS_PER_BAND = 8
#: Rows of the fine map where suns and bright clusters are refined.
FINE_ROWS = {"FULL": 512, "PREVIEW": 128}
MAX_FINE_ROWS = 1024
#: Fine texels across a Sky Texture's sun disc, at least.
SUN_TEXELS = 1.5
#: Samples per pixel of the coarse pass: at most this, and about BASE_BUDGET in all.
BASE_SAMPLES = 16
BASE_BUDGET = 1 << 19
#: ... when a Sky Texture's sun cannot be located from its settings (found by search only).
SEARCH_SAMPLES = 64
#: Samples per pixel of a fine crop: at most this, about REFINE_BUDGET per crop, at least 16.
REFINE_SAMPLES = {"FULL": 64, "PREVIEW": 16}
REFINE_BUDGET = 1 << 18
#: ... and of a crop's bright core (its sun disc): at most this, about CORE_BUDGET, at least 256.
CORE_SAMPLES = {"FULL": 4096, "PREVIEW": 1024}
CORE_BUDGET = 1 << 18
#: A core is the crop's texels above CORE_THRESHOLD x its median, up to MAX_CORE fine texels wide.
CORE_THRESHOLD = 100.0
MAX_CORE = 16
#: Coarse texels around a refined place; clusters wider than MAX_CLUSTER are not refined.
MARGIN = 2
MAX_CLUSTER = 8
MAX_BOXES = 8

_MAPS = cache.Cache("world renders", max_entries=4, max_bytes=512 << 20)
_STATS = {"renders": 0}
_CAMERA_EULER = (math.pi / 2.0, 0.0, -math.pi / 2.0)      # camera x forward -> world +X, up +Z


def _pow2(n):
    return 1 << max(0, int(math.ceil(math.log2(max(1, n)))))


@dataclass
class Plan:
    """How one world will be rendered (``plan``); ``load()`` renders it (or
    takes it from the cache) and returns (map (H, W, 3) float32, facts)."""
    world: object
    output: str
    capture: world_tree.Capture
    quality: str
    rows: int
    fine_rows: int
    samples: int
    frame: float
    key: tuple

    @property
    def rotation(self):
        return self.capture.rotation

    def facts(self):
        """What the report says before anything is rendered."""
        return dict(self.capture.facts(), quality=self.quality, base=[2 * self.rows, self.rows],
                    samples=self.samples, fine_rows=self.fine_rows)

    def load(self):
        found = _MAPS.get(self.key)
        if found is not None:
            image, facts = found
            return image, dict(facts, cache_hit=True)
        image, facts = _render_map(self)
        image.setflags(write=False)
        _MAPS.put(self.key, (image, facts), size=image.nbytes)
        return image, dict(facts, cache_hit=False)


def plan(world, output, order=None, quality="FULL", frame=None):
    """The Plan of ``world`` (rendered through World Output ``output``) for SH
    order ``order`` (None: any up to 16); WorldError (naming the node) when
    Cycles cannot render it as meant (world_tree.analyse)."""
    quality = str(quality).upper()
    if quality not in QUALITIES:
        raise ValueError(f"quality must be one of {QUALITIES}, got {quality!r}")
    capture = world_tree.analyse(world, output)
    rows = BASE_ROWS[quality]
    if order is not None and quality == "FULL":
        rows = max(rows, _pow2(ROWS_PER_BAND * int(order)))
    fine = FINE_ROWS[quality]
    if quality == "FULL" and capture.hints:
        smallest = min(r for _, r, _ in capture.hints)
        if smallest > 0:
            fine = max(fine, _pow2(SUN_TEXELS * math.pi / (2.0 * smallest)))
        fine = min(fine, MAX_FINE_ROWS)
    fine = max(fine, rows)
    samples = max(1, min(BASE_SAMPLES, BASE_BUDGET // (2 * rows * rows)))
    if capture.unresolved_suns:
        samples = max(samples, SEARCH_SAMPLES)
    frame = None if frame is None else float(frame)
    key = ("render", capture.fingerprint, quality, rows, fine, samples,
           frame if capture.time_dependent else None)
    return Plan(world=world, output=output.name, capture=capture, quality=quality, rows=rows,
                fine_rows=fine, samples=samples, frame=frame, key=key)


def _samples(pixels, most, budget, least):
    return int(min(most, max(least, budget // max(1, pixels))))


def is_cached(key):
    """Whether the map of a Plan's (or a rendered Environment's) key is cached."""
    return key in _MAPS


def render_count():
    """How many world maps were rendered (not taken from the cache) so far."""
    return _STATS["renders"]


# --------------------------------------------------------------------------
# Rendering

def _render_map(p):
    t0 = time.perf_counter()
    H, W = p.rows, 2 * p.rows
    f = max(1, p.fine_rows // H)
    refined = []
    with _Session(p.world, p.capture, p.frame) as session:
        base = session.render(W, H, p.samples)
        boxes = [refine.box_around(d, r, H, W, MARGIN, why) for d, r, why in p.capture.hints]
        for ids in core_sun.bright_clusters(np.nan_to_num(base, nan=0.0, posinf=0.0))[:MAX_BOXES]:
            box = refine.cluster_box(ids, H, W, MARGIN, MAX_CLUSTER, why="bright cluster")
            if box is not None:
                boxes.append(box)
        crops, cores = [], []
        for box in refine.merge_boxes(boxes, W)[:MAX_BOXES]:
            k = refine.render_shift(box, W)
            spp = _samples(box.rows * box.cols * f * f, REFINE_SAMPLES[p.quality], REFINE_BUDGET, 16)
            crop = session.render(W * f, H * f, spp, box=box, factor=f, shift=k)
            crops.append((box, crop))
            entry = dict(box.as_dict(), samples=spp)
            core = refine.core_box(crop, box, f, CORE_THRESHOLD, MAX_CORE, why="bright core")
            if core is not None:
                cspp = _samples(core.rows * core.cols, CORE_SAMPLES[p.quality], CORE_BUDGET, 256)
                cores.append((core, session.render(W * f, H * f, cspp, box=core, factor=1,
                                                   shift=k * f)))
                entry["core"] = dict(core.as_dict(), samples=cspp)
            refined.append(entry)
        renders = session.count
    image = (refine.compose(base, crops, f, cores) if crops
             else np.ascontiguousarray(base, dtype=np.float32))
    _STATS["renders"] += 1
    facts = dict(p.facts(), resolution=[int(image.shape[1]), int(image.shape[0])],
                 refined=refined, renders=renders, seconds=time.perf_counter() - t0)
    return image, facts


@contextlib.contextmanager
def _quiet():
    """Cycles' progress lines off the console (file descriptor 1) while it renders."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (AttributeError, OSError, ValueError):
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        try:
            sys.stdout.flush()
        except (AttributeError, OSError, ValueError):
            pass
        os.dup2(saved, 1)
        os.close(saved)


def _sync_values(source_tree, tree):
    """The node values of an evaluated tree (this frame's animation and
    drivers) into the copy, whose own animation is cleared."""
    for node in tree.nodes:
        src = source_tree.nodes.get(node.name)
        if src is None:
            continue
        pairs = list(zip(node.inputs, src.inputs)) + list(zip(node.outputs, src.outputs))
        for sock, ssock in pairs:             # outputs: Value and RGB nodes keep theirs there
            if not hasattr(sock, "default_value") or (not sock.is_output and sock.is_linked):
                continue
            try:
                sock.default_value = ssock.default_value
            except (AttributeError, TypeError, ValueError):
                pass
        for prop in node.bl_rna.properties:
            if prop.is_readonly or prop.type not in ('FLOAT', 'INT', 'BOOLEAN', 'ENUM'):
                continue
            try:
                value = getattr(src, prop.identifier)
                if getattr(node, prop.identifier) != value:
                    setattr(node, prop.identifier, value)
            except (AttributeError, TypeError, ValueError):
                pass


def _replace_light_path(tree, node_name, values):
    node = tree.nodes[node_name]
    for identifier, value in values.items():
        out = next(o for o in node.outputs if o.identifier == identifier)
        targets = [lk.to_socket for lk in out.links]
        if not targets:
            continue
        const = tree.nodes.new("ShaderNodeValue")
        const.name = const.label = f"PRT {identifier}"
        const.outputs[0].default_value = value
        for sock in targets:
            tree.links.new(const.outputs[0], sock)


class _Session:
    """The temporary world copy, scene and camera of one map (module doc); the
    renders of its passes; everything removed on exit."""

    def __init__(self, world, capture, frame):
        self.source = world
        self.capture = capture
        self.frame = frame
        self.count = 0
        self._made = []                  # (collection name, ID) to remove, in reverse

    def __enter__(self):
        import bpy
        if bpy.app.is_job_running('RENDER'):
            raise WorldError("The world cannot be rendered for PRT Lighting while a render is "
                             "running; bake or relight when it has finished")
        self.had_result = any(im.type == 'RENDER_RESULT' for im in bpy.data.images)
        self.dir = tempfile.mkdtemp(prefix="prt_world_")
        try:
            self._build(bpy)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _make(self, kind, idblock):
        self._made.append((kind, idblock))
        return idblock

    def _build(self, bpy):
        original = getattr(self.source, "original", None) or self.source
        world = self._make("worlds", original.copy())
        world.name = "PRT World Capture"
        for idb in (world, world.node_tree):
            if idb is not None and idb.animation_data is not None:
                idb.animation_data_clear()
        if getattr(self.source, "is_evaluated", False) and self.source.node_tree is not None:
            _sync_values(self.source.node_tree, world.node_tree)
        self._edit(world)
        world.cycles.sampling_method = 'NONE'
        scene = self._make("scenes", bpy.data.scenes.new("PRT World Capture"))
        scene.world = world
        if self.frame is not None:
            scene.frame_current = int(math.floor(self.frame))
        r = scene.render
        try:
            r.engine = 'CYCLES'
        except TypeError:
            raise WorldError("Cycles is not available in this Blender: PRT Lighting renders "
                             "worlds other than Environment Texture chains with it") from None
        r.resolution_percentage = 100
        r.use_persistent_data = True          # the passes after the first skip the world's sync
        r.use_compositing = False
        r.use_sequencer = False
        r.film_transparent = False
        r.image_settings.file_format = 'OPEN_EXR'
        r.image_settings.color_depth = '32'
        c = scene.cycles
        c.device = 'CPU'
        c.use_adaptive_sampling = False
        c.use_denoising = False
        c.seed = 0
        c.use_animated_seed = False
        c.pixel_filter_type = 'BOX'
        c.filter_width = 1.0
        c.sample_clamp_direct = 0.0
        c.sample_clamp_indirect = 0.0
        c.film_exposure = 1.0
        cam_data = self._make("cameras", bpy.data.cameras.new("PRT World Capture"))
        cam_data.type = 'PANO'
        cam_data.panorama_type = 'EQUIRECTANGULAR'
        cam = self._make("objects", bpy.data.objects.new("PRT World Capture", cam_data))
        scene.collection.objects.link(cam)
        scene.camera = cam
        self.scene, self.camera = scene, cam

    def _edit(self, world):
        """The Capture's changes on the copy (world_tree.Capture)."""
        tree = world.node_tree
        for name, kind, key, value in self.capture.edits:
            node = tree.nodes[name]
            if kind == "input":
                input_socket(node, key).default_value = value
            elif kind == "prop":
                setattr(node, key, value)
            else:                                          # "unlink"
                for lk in list(input_socket(node, key).links):
                    tree.links.remove(lk)
        groups = {}
        if any(t is not None for t, _, _ in self.capture.light_path):
            self._copy_groups(tree, groups)
        for t, name, values in self.capture.light_path:
            _replace_light_path(tree if t is None else groups[t], name, values)

    def _copy_groups(self, tree, groups):
        """Copies of the node groups that hold a Light Path node (recursively),
        put in place of the originals in ``tree``: {original name: copy}."""
        for node in tree.nodes:
            sub = node.node_tree if node.bl_idname == "ShaderNodeGroup" else None
            if sub is None:
                continue
            if sub.name not in groups and any(n.bl_idname == "ShaderNodeLightPath"
                                              for _, n in world_tree.tree_nodes(sub)):
                groups[sub.name] = self._make("node_groups", sub.copy())
                self._copy_groups(groups[sub.name], groups)
            if sub.name in groups:
                node.node_tree = groups[sub.name]

    def render(self, W, H, samples, box=None, factor=1, shift=0):
        """One Cycles render of the world: (h, w, 3) float32, row 0 at +Z; the
        whole W x H map, or the fine pixels of ``box`` (core.refine) with the
        camera turned by ``shift`` coarse columns."""
        import bpy
        r = self.scene.render
        r.resolution_x, r.resolution_y = int(W), int(H)
        self.scene.cycles.samples = int(samples)
        turn = 2.0 * math.pi * shift / (W // factor)
        self.camera.rotation_euler = (_CAMERA_EULER[0], _CAMERA_EULER[1], _CAMERA_EULER[2] + turn)
        r.use_border = box is not None
        r.use_crop_to_border = box is not None
        if box is not None:
            f, k = int(factor), int(shift)
            # A quarter pixel inside each edge: Blender truncates border x size to pixels.
            r.border_min_x = ((box.c0 + k) * f + 0.25) / W
            r.border_max_x = min(1.0, ((box.c1 + k) * f + 0.25) / W)
            r.border_min_y = (H - box.r1 * f + 0.25) / H
            r.border_max_y = min(1.0, (H - box.r0 * f + 0.25) / H)
        self.count += 1
        path = os.path.join(self.dir, f"pass_{self.count}.exr")
        r.filepath = path
        with _quiet():
            bpy.ops.render.render(write_still=True, scene=self.scene.name)
        image = _read_exr(path)
        if box is not None:
            want = (box.rows * factor, box.cols * factor)
            if image.shape[:2] != want:
                raise WorldError(f"The world render gave a {image.shape[1]}x{image.shape[0]} "
                                 f"crop where {want[1]}x{want[0]} was asked for")
        return image

    def __exit__(self, *exc):
        import bpy
        for kind, idblock in reversed(self._made):
            try:
                getattr(bpy.data, kind).remove(idblock)
            except (ReferenceError, RuntimeError):
                pass
        self._made.clear()
        if not self.had_result:
            for im in [im for im in bpy.data.images if im.type == 'RENDER_RESULT']:
                bpy.data.images.remove(im)
        shutil.rmtree(self.dir, ignore_errors=True)
        return False


def _read_exr(path):
    """(H, W, 3) float32 of a rendered EXR, rows top-down."""
    if exr_reader_available():
        try:
            return np.ascontiguousarray(hdri.read_exr(path), dtype=np.float32)
        except hdri.HDRIError as exc:
            raise WorldError(f"The world render could not be read: {exc}") from None
    import bpy
    image = bpy.data.images.load(path, check_existing=False)
    try:
        w, h = (int(x) for x in image.size)
        buf = np.empty(len(image.pixels), dtype=np.float32)
        image.pixels.foreach_get(buf)
        ch = buf.size // max(1, w * h)
        return np.ascontiguousarray(buf.reshape(h, w, ch)[::-1, :, :3])
    finally:
        bpy.data.images.remove(image)
