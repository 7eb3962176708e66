"""core.refine (coarse map + fine crops) and core.sun.bright_clusters: numpy only."""
import math

import numpy as np
import pytest

from core import projection, refine, sun


def _omega(H, W):
    """Exact solid angle of one texel per row, (2 pi / W)(cos theta0 - cos theta1)."""
    edges = np.cos(np.arange(H + 1) * np.pi / H)
    return (edges[:-1] - edges[1:]) * (2.0 * np.pi / W)


def test_compose_keeps_the_integral_and_pastes_crops():
    rng = np.random.default_rng(0)
    H, W, f = 16, 32, 4
    coarse = rng.uniform(0.1, 2.0, size=(H, W, 3)).astype(np.float32)
    fine = refine.compose(coarse, [], f)
    assert fine.shape == (H * f, W * f, 3)
    # Repeating texels keeps the map's integral with the exact texel solid angles.
    a = np.einsum("hwc,h->c", coarse.astype(np.float64), _omega(H, W))
    b = np.einsum("hwc,h->c", fine.astype(np.float64), _omega(H * f, W * f))
    np.testing.assert_allclose(a, b, rtol=1e-12)
    # A crop that wraps around the seam lands on both edges.
    box = refine.Box(3, 5, W - 1, W + 2)
    crop = np.full((box.rows * f, box.cols * f, 3), 7.0, np.float32)
    out = refine.compose(coarse, [(box, crop)], f)
    assert np.all(out[3 * f:5 * f, (W - 1) * f:] == 7.0) and np.all(out[3 * f:5 * f, :2 * f] == 7.0)
    assert np.all(out[3 * f:5 * f, 2 * f:(W - 1) * f] != 7.0)
    with pytest.raises(ValueError, match="shape"):
        refine.compose(coarse, [(box, crop[:-1])], f)
    # A core (fine texels) is pasted last.
    core = refine.Box(13, 14, 2, 3)
    out = refine.compose(coarse, [(box, crop)], f, cores=[(core, np.zeros((1, 1, 3)))])
    assert np.all(out[13, 2] == 0.0) and out[13, 3, 0] == 7.0


def test_box_around_a_direction():
    H, W = 64, 128
    d = projection.equirect_uv_to_direction(0.3, 0.6)
    box = refine.box_around(d, math.radians(1.0), H, W, 2)
    row, col = (1 - 0.6) * H, 0.3 * W
    assert box.r0 < row < box.r1 and box.c0 < col < box.c1
    assert box.rows <= 2 * (2 + 1 / 2.8125 * 1) + 2 and box.cols < 12
    # Near the seam the columns run past the edge; near a pole the box spans every column.
    seam = refine.box_around(projection.equirect_uv_to_direction(0.001, 0.5), 0.01, H, W, 2)
    assert seam.c0 < 0 < seam.c1
    pole = refine.box_around(np.array([0.01, 0.0, 1.0]), 0.01, H, W, 2)
    assert (pole.r0, pole.c0, pole.c1) == (0, 0, W)


def test_cluster_boxes_merge_and_shift():
    H, W = 32, 64
    ids = np.array([5 * W + 63, 5 * W + 0, 6 * W + 0])            # across the seam
    box = refine.cluster_box(ids, H, W, 1, 8)
    assert (box.r0, box.r1) == (4, 8) and (box.c0, box.c1) == (62, 66)
    assert refine.cluster_box(np.arange(10 * W, 10 * W + 20), H, W, 1, 8) is None   # too wide
    shift = refine.render_shift(box, W)
    assert 0 <= box.c0 + shift and box.c1 + shift <= W
    other = refine.Box(6, 9, 64, 67)                               # the same place, one turn on
    merged = refine.merge_boxes([box, other, refine.Box(20, 22, 10, 12)], W)
    assert len(merged) == 2
    m = next(b for b in merged if b.r0 == 4)
    assert (m.r1, m.cols) == (9, 5)


def test_core_box_finds_the_bright_texels():
    crop = np.ones((24, 24, 3))
    crop[10:12, 7:9] = 1e5
    core = refine.core_box(crop, refine.Box(2, 8, 30, 36), 4, 100.0, 16)
    assert (core.r0, core.r1, core.c0, core.c1) == (2 * 4 + 9, 2 * 4 + 13, 30 * 4 + 6, 30 * 4 + 10)
    assert refine.core_box(np.ones((8, 8, 3)), refine.Box(0, 2, 0, 2), 4, 100.0, 16) is None


def test_bright_clusters_are_the_candidates_of_detect_suns():
    H, W = 64, 128
    img = np.full((H, W, 3), 0.5, np.float32)
    img[20, 10] = img[20, 11] = 1e4               # the brighter cluster
    img[40, W - 1] = img[40, 0] = 3e3             # across the seam: one cluster
    clusters = sun.bright_clusters(img)
    assert [sorted(c.tolist()) for c in clusters] == [[20 * W + 10, 20 * W + 11], [40 * W, 40 * W + W - 1]]
    assert sun.bright_clusters(np.full((H, W, 3), 0.5, np.float32)) == []
    det = sun.detect_suns(img, "AUTO")
    assert len(det.suns) == 2 and det.facts()["clusters"] == 2
