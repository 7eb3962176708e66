"""core.raster (conservative UV rasterisation) and core.dilate (the island margin),
against independent references: polygon clipping of each texel square by its
triangle, and dense sampling of the triangles."""
import numpy as np
import pytest

from core import dilate, raster


def clip_area(tri, x0, y0):
    """Area of the unit square at (x0, y0) clipped by triangle ``tri`` (3, 2)
    (Sutherland-Hodgman), and whether anything of it is left (touching counts)."""
    poly = [np.array([x0, y0]), np.array([x0 + 1, y0]), np.array([x0 + 1, y0 + 1]), np.array([x0, y0 + 1])]
    t = np.asarray(tri, dtype=np.float64)
    if (t[1, 0] - t[0, 0]) * (t[2, 1] - t[0, 1]) - (t[1, 1] - t[0, 1]) * (t[2, 0] - t[0, 0]) < 0:
        t = t[::-1]
    for k in range(3):
        a, b = t[k], t[(k + 1) % 3]
        side = lambda p: (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])  # noqa: E731
        out = []
        for i in range(len(poly)):
            p, q = poly[i], poly[(i + 1) % len(poly)]
            sp, sq = side(p), side(q)
            if sp >= -1e-12:
                out.append(p)
            if (sp >= -1e-12) != (sq >= -1e-12):
                out.append(p + (q - p) * (sp / (sp - sq)))
        poly = out
        if not poly:
            return 0.0, False
    xy = np.array(poly)
    area = 0.5 * abs(np.dot(xy[:, 0], np.roll(xy[:, 1], -1)) - np.dot(xy[:, 1], np.roll(xy[:, 0], -1)))
    return area, True


def random_triangles(rng, count, size):
    centre = rng.uniform(0.1, 0.9, (count, 1, 2))
    return centre + rng.normal(0, 3.0 / size, (count, 3, 2))


def test_every_touched_texel_is_baked_and_no_other():
    rng = np.random.default_rng(1)
    size = 32
    uv = random_triangles(rng, 12, size)
    r = raster.rasterize(uv, size)
    got = set(r.pixels.tolist())
    touched = set()
    for t, tri in enumerate(uv * size):
        lo, hi = np.floor(tri.min(0)).astype(int), np.floor(tri.max(0)).astype(int)
        for j in range(max(lo[1], 0), min(hi[1], size - 1) + 1):
            for i in range(max(lo[0], 0), min(hi[0], size - 1) + 1):
                if clip_area(tri, i, j)[1]:
                    touched.add(j * size + i)
    assert got == touched
    # Each texel's triangle touches it, and its point lies inside that triangle.
    for pix, t, b in zip(r.pixels, r.triangles, r.bary):
        assert clip_area(uv[t] * size, pix % size, pix // size)[1]
        assert (b > 0).all() and abs(b.sum() - 1) < 1e-12


def test_a_texel_goes_to_the_triangle_over_its_centre_at_its_centre():
    size = 16
    quad = np.array([[(0, 0), (1, 0), (1, 1)], [(0, 0), (1, 1), (0, 1)]], dtype=np.float64) * 0.5 + 0.25
    r = raster.rasterize(quad, size)
    # 8 x 8 texels inside, and the ring whose closed squares touch the border
    assert len(r.pixels) == 9 * 9 and r.overlap == 0
    centre = np.stack([r.pixels % size + 0.5, r.pixels // size + 0.5], 1) / size
    point = np.einsum("ek,ekc->ec", r.bary, quad[r.triangles])
    assert (point >= 0.25).all() and (point <= 0.75).all()
    # texels inside, off the diagonal, are baked within the inset of their own centre
    inner = (np.abs(centre[:, 0] - centre[:, 1]) > 1e-9) & (centre > 0.25).all(1) & (centre < 0.75).all(1)
    assert inner.sum() == 8 * 8 - 8
    assert np.abs(point - centre)[inner].max() < 2e-3 / size * 2
    below = centre[:, 0] > centre[:, 1]
    assert (r.triangles[below & inner] == 0).all() and (r.triangles[~below & inner] == 1).all()


def test_stacked_uvs_are_overlaps_a_shared_edge_is_not():
    tri = np.array([[(0.1, 0.1), (0.9, 0.1), (0.5, 0.9)]])
    assert raster.rasterize(np.concatenate([tri, tri]), 32).overlap > 100
    mirrored = np.concatenate([tri, tri[:, ::-1]])
    assert raster.rasterize(mirrored, 32).overlap > 100
    quad = np.array([[(0.1, 0.1), (0.9, 0.1), (0.9, 0.9)], [(0.1, 0.1), (0.9, 0.9), (0.1, 0.9)]])
    assert raster.rasterize(quad, 32).overlap == 0


def test_zero_area_sliver_outside_and_subtexel_islands():
    size = 8
    line = np.array([[(0.3, 0.3), (0.6, 0.6), (0.45, 0.45)]])
    r = raster.rasterize(line, size)
    assert r.degenerate == 1 and len(r.pixels) >= 2
    np.testing.assert_allclose(r.bary, 1.0 / 3.0)
    # A triangle much smaller than a texel still gets the texel it lies in.
    tiny = np.array([[(0.51, 0.51), (0.511, 0.51), (0.51, 0.511)]])
    r = raster.rasterize(tiny, size)
    assert r.pixels.tolist() == [4 * size + 4]
    # Half outside the image: only the texels inside, counted as outside.
    half = np.array([[(-0.5, 0.0), (0.5, 0.0), (0.0, 0.5)]])
    r = raster.rasterize(half, size)
    assert r.outside == 1 and len(r.pixels) and (r.pixels % size < 4).all()
    assert np.isfinite(r.bary).all()


def test_margin_copies_a_nearest_texel_and_never_an_island():
    mask = np.zeros((9, 9), dtype=bool)
    mask[4, 4] = True
    src = dilate.source_map(mask, 2)
    assert (src[2:7, 2:7] == 4 * 9 + 4).all() and (src[:2] < 0).all() and (src[7:] < 0).all()
    # Two islands: each keeps its own texels; a gap pixel copies a 4-neighbour.
    mask = np.zeros((1, 7), dtype=bool)
    mask[0, [0, 1, 5, 6]] = True
    src = dilate.source_map(mask, 3)
    assert src[0].tolist() == [0, 1, 1, 1, 5, 5, 6]
    values = np.arange(4, dtype=np.float32)[:, None]
    img = dilate.fill(values, np.flatnonzero(mask.ravel()), src)
    assert img[0, :, 0].tolist() == [0, 1, 1, 1, 2, 2, 3]


def test_bilinear_reads_only_baked_or_margin_texels():
    """Bilinear filtering anywhere inside the triangles reads 4 texels around the
    sample; with a margin of 1 they are all filled (the seam rule)."""
    rng = np.random.default_rng(4)
    size = 64
    uv = random_triangles(rng, 20, size)
    r = raster.rasterize(uv, size)
    src = dilate.source_map(raster.image_mask(r), 1)
    b = rng.dirichlet((1, 1, 1), (len(uv), 200))
    pts = np.einsum("tsk,tkc->tsc", b, uv).reshape(-1, 2) * size - 0.5
    ok = (pts >= 0).all(1) & (pts <= size - 1).all(1)
    i0, j0 = np.floor(pts[ok]).astype(int).T
    for dj in (0, 1):
        for di in (0, 1):
            assert (src[np.minimum(j0 + dj, size - 1), np.minimum(i0 + di, size - 1)] >= 0).all()
