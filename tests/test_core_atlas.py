"""core/atlas.py: the shelf packer of lightmap atlases and the tiles' gutters."""
import numpy as np
import pytest

from core import atlas


def cells(p, sizes, margin):
    """Each tile's rectangle grown by half the margin: (x0, y0, x1, y1) per tile."""
    h = margin // 2
    return np.stack([p.x - h, p.y - h, p.x + sizes + h, p.y + sizes + h], axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tiles_never_overlap_keep_their_margin_and_stay_inside(seed):
    rng = np.random.default_rng(seed)
    sizes = rng.choice([16, 32, 64, 128, 20, 50], 300)
    margin = 16
    p = atlas.pack(sizes, 1024, margin)
    r = cells(p, sizes, margin)
    assert (r[:, :2] >= 0).all() and (r[:, 2] <= p.widths[p.image]).all() and \
        (r[:, 3] <= p.heights[p.image]).all()
    assert (p.widths <= 1024).all() and (p.heights <= 1024).all()
    for k in range(len(p.widths)):
        m = np.flatnonzero(p.image == k)
        a = r[m]
        # two grown rectangles never overlap (they may touch): tiles >= margin apart
        ox = (a[:, None, 0] < a[None, :, 2]) & (a[None, :, 0] < a[:, None, 2])
        oy = (a[:, None, 1] < a[None, :, 3]) & (a[None, :, 1] < a[:, None, 3])
        both = ox & oy
        np.fill_diagonal(both, False)
        assert not both.any()
    # the texels covered equal the sum of the tiles (no double counting), per image
    for k in range(len(p.widths)):
        cover = np.zeros((p.heights[k], p.widths[k]), dtype=int)
        for i in np.flatnonzero(p.image == k):
            cover[p.y[i]:p.y[i] + sizes[i], p.x[i]:p.x[i] + sizes[i]] += 1
        assert cover.max() == 1


def test_deterministic_and_few_images_for_400_props():
    rng = np.random.default_rng(5)
    sizes = rng.choice([16, 32, 64], 400, p=[0.5, 0.35, 0.15])
    a, b = atlas.pack(sizes, 1024, 16), atlas.pack(sizes, 1024, 16)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)
    cells_area = ((sizes + 16) ** 2).sum()
    assert len(a.widths) <= int(np.ceil(cells_area / 1024 ** 2)) + 1      # shelves of powers of two: no holes
    assert len(a.widths) <= 3
    # the images hold little beyond the cells: at most 1.25x their area
    assert (a.widths * a.heights).sum() <= 1.25 * cells_area


def test_a_few_small_tiles_get_a_small_image_and_a_too_big_one_a_clear_error():
    p = atlas.pack([16, 16, 16], 1024, 16)
    # 3 cells of 32: exactly their area (a 32 px wide column of three shelves)
    assert (p.image == 0).all() and p.widths[0] * p.heights[0] == 3 * 32 * 32, p
    one = atlas.pack([48], 64, 16)
    assert (one.widths[0], one.heights[0]) == (64, 64)
    assert list(atlas.pack([16] * 40, 1024, 16).widths) == [256]        # 8 a shelf, 5 shelves: 256 x 160
    assert list(atlas.pack([16] * 40, 1024, 16).heights) == [160]
    with pytest.raises(atlas.AtlasError, match="does not fit a 64 px atlas"):
        atlas.pack([16, 64], 64, 16)
    with pytest.raises(atlas.AtlasError, match="even"):
        atlas.pack([16], 64, 3)


def bilinear_extend(img, uv):
    """Bilinear samples of ``img`` (H, W, C) at UVs (N, 2) with EXTEND (Cycles' image texture)."""
    h, w = img.shape[:2]
    x, y = uv[:, 0] * w - 0.5, uv[:, 1] * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]

    def at(j, i):
        return img[np.clip(j, 0, h - 1), np.clip(i, 0, w - 1)]
    return ((1 - fx) * (1 - fy) * at(y0, x0) + fx * (1 - fy) * at(y0, x0 + 1)
            + (1 - fx) * fy * at(y0 + 1, x0) + fx * fy * at(y0 + 1, x0 + 1))


def test_uvs_in_a_tile_read_what_the_lone_image_reads_and_never_a_neighbour():
    """A bright tile between dark ones: bilinear samples of UVs in 0..1 (edges and
    corners included) through the atlas transform equal the tile's own image's with
    EXTEND, to float rounding; no neighbour's value ever enters."""
    rng = np.random.default_rng(3)
    sizes = np.array([32, 16, 32, 16, 32])
    p = atlas.pack(sizes, 256, 16)
    width, height = int(p.widths[0]), int(p.heights[0])
    tiles = [rng.uniform(0.0, 0.01, (s, s, 3)) for s in sizes]
    tiles[2] = rng.uniform(100.0, 101.0, (32, 32, 3))           # the bright one
    img = np.zeros((height, width, 3))
    for t, x, y, k in zip(tiles, p.x, p.y, p.image):
        assert k == 0
        atlas.paste(img, t, int(x), int(y), 8)
    uv = np.concatenate([rng.uniform(0, 1, (2000, 2)), [[0, 0], [1, 1], [0, 1], [1, 0], [0.5, 1.0]]])
    for i, t in enumerate(tiles):
        scale, off = atlas.transform(sizes[i], p.x[i], p.y[i], width, height)
        got = bilinear_extend(img, uv * np.array(scale) + np.array(off))
        np.testing.assert_allclose(got, bilinear_extend(t, uv), rtol=1e-9, atol=1e-12)
        if i != 2:
            assert got.max() < 0.011
    atlas.blank(img, 32, int(p.x[2]), int(p.y[2]), 8)
    assert img.max() < 0.011
