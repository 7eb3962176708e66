"""The bake's settings (BakeSettings) and their validation."""
from dataclasses import dataclass

from ..core import interreflection
from ..core import sun as core_sun
from ..core.sh import check_order
from . import suns as sun_shadows
from .errors import BakeInputError

MODES = ('UNSHADOWED', 'SHADOWED', 'INTERREFLECTED')
RAY_MODES = ('SHADOWED', 'INTERREFLECTED')      # modes that cast rays
MAX_RAYS = 65536
#: ``BakeSettings.order`` for the Auto order (core.adaptive.choose_order).
AUTO = 'AUTO'
#: Orders the Auto order chooses from.
AUTO_ORDERS = range(1, 17)
NO_SHARES_MESSAGE = ("Chunked bakes (--chunk, --workers, merge) support SHADOWED and UNSHADOWED "
                     "only: bounce light needs the whole scene's transfer")


@dataclass
class BakeSettings:
    mode: str = 'SHADOWED'
    order: int = 5
    rays: int = 256
    dering: str = 'AUTO'
    seed: int = 0
    chunk: int = 256
    bounces: int = 2        # INTERREFLECTED only
    # Sun-aware (core.sun, bake/suns.py; README "Sun-aware PRT"):
    suns: object = 'AUTO'   # 'AUTO', 'OFF' or a count 1..4 (core.sun.parse_mode)
    sun_rays: int = sun_shadows.DEFAULT_RAYS   # shadow rays per vertex and sun, over its disc

    @property
    def sun_mode(self):
        """The suns setting as core.sun.parse_mode reads it; 'OFF' for INTERREFLECTED
        (the stored transfer then includes bounces, which the sun's direct part
        cannot be split from)."""
        mode = core_sun.parse_mode(self.suns)
        return 'OFF' if self.mode == 'INTERREFLECTED' else mode
    # Leave-out and speed (core.adaptive; README "Leave-out and speed"):
    tolerance: float = 0.05     # order 'AUTO': the estimated error to meet
    noise_target: float = 0.0   # adaptive rays: stop a vertex once its estimated relit error is
    #                             below this fraction of the object's RMS relit level; 0 (the
    #                             default) casts `rays` at every vertex the bound test leaves
    first_rays: int = 32        # rays of the first adaptive round
    leave_out: bool = True      # exact open-hemisphere test: analytic transfer, no rays
    skip_unchanged: bool = True  # skip a bake whose inputs all match the stored fingerprint
    ray_batch: int = 256        # rays per occlusion call (results depend on it: fixed)

    @property
    def auto_order(self):
        return isinstance(self.order, str) and self.order.upper() == AUTO

    def validate(self, vertices=None):
        """Raise BakeInputError for any bad setting; ``vertices`` (the selection's
        vertex count, if known) puts the memory an over-large order would need in
        the message in total, not only per vertex."""
        if self.mode not in MODES:
            raise BakeInputError(f"Unknown bake mode '{self.mode}'; use one of {', '.join(MODES)}")
        if self.auto_order:
            if not 0.0 < float(self.tolerance) < 1.0:
                raise BakeInputError(f"The Auto order's tolerance must be between 0 and 1 "
                                     f"(a relative error), got {self.tolerance}")
        if not 0.0 <= float(self.noise_target) < 1.0:
            raise BakeInputError(f"The noise target must be between 0 and 1 (a relative error; "
                                 f"0 casts every ray), got {self.noise_target}")
        if int(self.first_rays) < 2:
            raise BakeInputError(f"The first adaptive round needs at least 2 rays, got {self.first_rays}")
        try:
            if not self.auto_order:
                check_order(self.order)
        except ValueError as exc:
            n = int(self.order) ** 2 if int(self.order) > 0 else 0
            total = ""
            if vertices and n:
                total = (f" ({megabytes(vertices * n * 4)} stored and "
                         f"{megabytes(vertices * n * 16)} working for the {vertices} selected vertices)")
            raise BakeInputError(f"{exc}: order {self.order} needs {n} coefficients per vertex, "
                                 f"{n * 4} bytes stored and {n * 8 * 2} bytes of working memory "
                                 f"per vertex{total}") from exc
        if self.mode in RAY_MODES and not 1 <= int(self.rays) <= MAX_RAYS:
            raise BakeInputError(f"Rays per vertex must be between 1 and {MAX_RAYS}, got {self.rays}")
        try:
            core_sun.parse_mode(self.suns)
        except ValueError as exc:
            raise BakeInputError(str(exc)) from exc
        if isinstance(self.sun_rays, bool) or not 1 <= int(self.sun_rays) <= sun_shadows.MAX_RAYS:
            raise BakeInputError(f"Sun rays per vertex must be between 1 and {sun_shadows.MAX_RAYS}, "
                                 f"got {self.sun_rays}")
        if self.mode == 'INTERREFLECTED' and not 0 <= int(self.bounces) <= interreflection.MAX_BOUNCES:
            raise BakeInputError(f"Bounces must be between 0 and {interreflection.MAX_BOUNCES}, "
                                 f"got {self.bounces}")


def megabytes(n):
    return f"{n / 2 ** 20:,.1f} MB" if n < 2 ** 30 else f"{n / 2 ** 30:,.1f} GB"
