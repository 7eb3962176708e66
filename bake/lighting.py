"""The bake's lighting: the world read at the bake's order (and at the reference
order of the error estimate), the suns taken out of it, and order 'AUTO' (the
smallest order whose estimated error meets the tolerance).  Sets the job's
``lighting``, ``lighting_high``, ``world_info``, ``suns`` and, with suns,
``plain_lighting`` / ``plain_high`` (the world without the suns taken out)."""
import time

import numpy as np

from ..core import dering as core_dering

from ..core import adaptive
from ..core import sun as core_sun
from ..core.error import truncation_order
from ..blender import targets as mesh_targets
from ..blender import world
from . import suns as sun_shadows
from .results import jsonable
from .settings import AUTO_ORDERS, RAY_MODES


def read_world(job, order):
    """The bake's lighting at ``order`` and at its truncation reference order."""
    s = job.settings
    t0 = time.perf_counter()
    job.lighting, job.world_info = world.world_lighting(job.scene, order, dering=s.dering, suns=s.sun_mode)
    job.lighting_high, info_high = world.world_lighting(job.scene, truncation_order(order), dering=s.dering,
                                                        suns=s.sun_mode)
    job.suns = sun_shadows.world_suns(job.world_info)
    infos = [job.world_info, info_high]
    if job.suns:       # the plain SH lighting, for the estimate without the suns
        job.plain_lighting, info = world.world_lighting(job.scene, order, dering=s.dering, suns='OFF')
        infos.append(info)
        job.plain_high, info = world.world_lighting(job.scene, truncation_order(order), dering=s.dering,
                                                    suns='OFF')
        infos.append(info)
    if s.mode == 'INTERREFLECTED' and core_sun.parse_mode(s.suns) != 'OFF':
        job.world_info["sun_note"] = ("suns stay in the SH in Interreflected mode (its transfer "
                                      "holds the bounces, the sun's direct part cannot be split off)")
    job.add_seconds("world", t0)
    for info in infos:      # every projection of the bake: the stages add up to "world"
        for stage, sec in info.get("seconds", {}).items():
            job.seconds[f"world_{stage}"] = job.seconds.get(f"world_{stage}", 0.0) + sec
    job.cache_hits["world_projection"] += int(bool(job.world_info.get("cache_hit"))) + \
        int(bool(info_high.get("cache_hit")))


def choose_order(job, targets):
    """Order 'AUTO': the smallest order whose estimated error meets the tolerance
    (core.adaptive.choose_order), over all objects of the job together; then the
    world at that order."""
    s = job.settings
    t0 = time.perf_counter()
    top = max(AUTO_ORDERS)
    raw, _ = world.world_lighting(job.scene, truncation_order(top), dering='NONE', suns=s.sun_mode)
    cache = {}

    def lighting_for(order):
        if order not in cache:
            cache[order] = core_dering.dering_for_diffuse(raw[:order * order], s.dering)[0]
        return cache[order]

    normals = np.concatenate([t.normals for t in targets])
    albedo = np.concatenate([np.broadcast_to(mesh_targets.element_albedo(o, t)[0],
                                             (t.vertex_count, 3)) for o, t in zip(job.objects, targets)])
    noise = s.noise_target if s.mode in RAY_MODES else 0.0
    order, choice = adaptive.choose_order(normals, lighting_for, float(s.tolerance), noise=noise,
                                          albedo=albedo, reference=truncation_order,
                                          orders=AUTO_ORDERS)
    job.add_seconds("order_choice", t0)
    s.order = int(order)
    job.order_choice = jsonable(choice)
    read_world(job, s.order)


def estimate_lighting(job, order):
    """The reference lighting of the estimate: the bake's world (suns taken out as
    the bake takes them out) at truncation_order(order), not deringed; kept on
    the job."""
    suns = getattr(job.settings, "sun_mode", 'OFF')
    key = (int(order), str(suns))
    if key not in job.estimate_lightings:
        job.estimate_lightings[key] = world.world_lighting(job.scene, truncation_order(order),
                                                           dering='NONE', suns=suns)[0]
    return job.estimate_lightings[key]
