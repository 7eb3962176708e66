"""Tests of core.hdri: EXR reading and writing, sanitising.

Files are written both with write_exr and directly with the OpenEXR module
(the independent reference for what a file holds), in tmp_path.
"""
import os

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

OpenEXR = pytest.importorskip("OpenEXR")

from core.hdri import HDRIError, read_exr, sanitize, write_exr  # noqa: E402


def rgb_image(H=5, W=7, seed=0):
    rng = np.random.default_rng(seed)
    img = (rng.random((H, W, 3)) * 100).astype(np.float32)
    img[0, 0] = [1e4, 0.5, 0.0]        # a distinct top-left texel
    return img


def contiguous(channels):
    # OpenEXR's Python binding ignores numpy strides: a non-contiguous view
    # such as img[..., 0] is written as if it were contiguous (garbage).
    return {k: np.ascontiguousarray(v) for k, v in channels.items()}


def write_raw(path, channels, header=None):
    head = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    head.update(header or {})
    OpenEXR.File(head, contiguous(channels)).write(str(path))


def test_core_imports_without_openexr_at_module_level():
    import core.hdri
    src = open(core.hdri.__file__).read()
    assert "\nimport OpenEXR" not in src and "\nfrom OpenEXR" not in src


@pytest.mark.parametrize("half", [False, True])
@pytest.mark.parametrize("alpha", [False, True])
def test_round_trip(tmp_path, half, alpha):
    img = rgb_image()
    data = np.concatenate([img, np.full(img.shape[:2] + (1,), 0.25, np.float32)], axis=2) if alpha else img
    path = tmp_path / "env.exr"
    write_exr(path, data, half=half)
    got = read_exr(path)
    assert got.dtype == np.float32 and got.shape == img.shape
    expect = img.astype(np.float16).astype(np.float32) if half else img
    np.testing.assert_array_equal(got, expect)          # alpha ignored, nothing flipped
    # what the file holds, read directly
    raw = OpenEXR.File(str(path), separate_channels=True).parts[0].channels
    assert set(raw) == ({"R", "G", "B", "A"} if alpha else {"R", "G", "B"})
    assert raw["R"].pixels.dtype == (np.float16 if half else np.float32)


def test_rows_are_top_down_as_stored(tmp_path):
    H, W = 4, 6
    R = np.zeros((H, W), np.float32)
    R[0] = 1.0                          # the first stored scanline
    path = tmp_path / "top.exr"
    write_raw(path, {"R": R, "G": R, "B": R})
    got = read_exr(path)
    assert np.all(got[0] == 1.0) and np.all(got[1:] == 0.0)


def test_mixed_half_and_float_channels(tmp_path):
    img = rgb_image()
    path = tmp_path / "mixed.exr"
    write_raw(path, {"R": img[..., 0], "G": img[..., 1].astype(np.float16), "B": img[..., 2]})
    got = read_exr(path)
    np.testing.assert_array_equal(got[..., 0], img[..., 0])
    np.testing.assert_array_equal(got[..., 1], img[..., 1].astype(np.float16).astype(np.float32))


def test_luminance_only_gives_grey(tmp_path):
    Y = rgb_image()[..., 0]
    for half in (False, True):
        path = tmp_path / f"y{half}.exr"
        write_exr(path, Y, half=half)
        got = read_exr(path)
        want = Y.astype(np.float16).astype(np.float32) if half else Y
        for c in range(3):
            np.testing.assert_array_equal(got[..., c], want)


def test_uint_channels(tmp_path):
    R = np.arange(12, dtype=np.uint32).reshape(3, 4)
    path = tmp_path / "u.exr"
    write_raw(path, {"R": R, "G": R, "B": R})
    np.testing.assert_array_equal(read_exr(path)[..., 2], R.astype(np.float32))


def test_multipart_reads_the_first_part(tmp_path):
    a = rgb_image(seed=1)
    b = rgb_image(seed=2)
    path = tmp_path / "multi.exr"
    parts = [OpenEXR.Part({}, contiguous({"R": a[..., 0], "G": a[..., 1], "B": a[..., 2]}), "beauty"),
             OpenEXR.Part({}, contiguous({"R": b[..., 0], "G": b[..., 1], "B": b[..., 2]}), "other")]
    OpenEXR.File(parts).write(str(path))
    assert len(OpenEXR.File(str(path), separate_channels=True).parts) == 2
    np.testing.assert_array_equal(read_exr(path), a)


def test_layered_channel_names(tmp_path):
    a = rgb_image(seed=3)
    path = tmp_path / "layers.exr"
    write_raw(path, {"View.Diffuse.R": a[..., 2], "View.Diffuse.G": a[..., 2], "View.Diffuse.B": a[..., 2],
                     "View.Combined.R": a[..., 0], "View.Combined.G": a[..., 1], "View.Combined.B": a[..., 2]})
    np.testing.assert_array_equal(read_exr(path), a)


def test_missing_file_names_the_path(tmp_path):
    path = tmp_path / "nope" / "missing.exr"
    with pytest.raises(HDRIError) as err:
        read_exr(path)
    assert str(path) in str(err.value)
    assert isinstance(err.value, ValueError)
    with pytest.raises(HDRIError, match="found"):
        read_exr(tmp_path)             # a directory is not a file


@pytest.mark.parametrize("content", [b"", b"not an exr at all" * 20, "truncated"])
def test_corrupt_file_names_the_path(tmp_path, content):
    path = tmp_path / "bad file.exr"
    if content == "truncated":
        write_exr(tmp_path / "good.exr", rgb_image(64, 64))
        data = (tmp_path / "good.exr").read_bytes()
        content = data[: len(data) // 3]
    path.write_bytes(content)
    with pytest.raises(HDRIError) as err:
        read_exr(path)
    assert str(path) in str(err.value)


def test_colourless_file_names_the_path_and_channels(tmp_path):
    path = tmp_path / "depth.exr"
    write_raw(path, {"Z": np.ones((3, 3), np.float32)})
    with pytest.raises(HDRIError) as err:
        read_exr(path)
    assert str(path) in str(err.value) and "Z" in str(err.value)


def test_write_exr_rejects_bad_shapes(tmp_path):
    with pytest.raises(ValueError):
        write_exr(tmp_path / "x.exr", np.ones((3, 3, 2)))
    with pytest.raises(ValueError):
        write_exr(tmp_path / "x.exr", np.ones(3))


def test_write_exr_handles_non_contiguous_views(tmp_path):
    img = rgb_image(6, 10)
    view = np.concatenate([img, img], axis=1)[:, ::2]     # strided view
    write_exr(tmp_path / "v.exr", view)
    np.testing.assert_array_equal(read_exr(tmp_path / "v.exr"), view)


def test_read_exr_accepts_str_and_pathlike(tmp_path):
    img = rgb_image()
    write_exr(str(tmp_path / "s.exr"), img)
    np.testing.assert_array_equal(read_exr(os.fspath(tmp_path / "s.exr")), img)


def test_nan_and_inf_pass_through_the_reader(tmp_path):
    img = rgb_image()
    img[1, 1] = [np.nan, np.inf, -np.inf]
    img[2, 2, 0] = -3.0
    write_exr(tmp_path / "bad.exr", img)
    got = read_exr(tmp_path / "bad.exr")
    assert np.isnan(got[1, 1, 0]) and got[1, 1, 1] == np.inf and got[1, 1, 2] == -np.inf
    clean, counts = sanitize(got)
    assert counts == {"nan": 1, "posinf": 1, "neginf": 1, "negative": 1}
    assert np.all(np.isfinite(clean)) and clean.min() >= 0


# ---------------------------------------------------------------------------
# sanitize
# ---------------------------------------------------------------------------

def test_sanitize_counts_and_replaces():
    img = np.ones((4, 5, 3), np.float32)
    img[0, 0, 0] = np.nan
    img[0, 1, :] = np.nan
    img[1, 0, 1] = np.inf
    img[1, 1, 2] = -np.inf
    img[2, 0, 0] = -1e-3
    img[2, 1, 0] = -5.0
    img[3, 0, 0] = -0.0
    before = img.copy()
    clean, counts = sanitize(img)
    assert counts == {"nan": 4, "posinf": 1, "neginf": 1, "negative": 2}
    np.testing.assert_array_equal(img, before)                 # never mutates
    assert clean is not img and clean.dtype == np.float32 and clean.shape == img.shape
    assert clean[0, 0, 0] == 0 and clean[1, 0, 1] == 0 and clean[2, 1, 0] == 0
    assert not np.signbit(clean).any()                         # -0.0 became +0.0
    assert clean.sum() == pytest.approx(60 - 9)


def test_sanitize_float64_overflow_counts_as_posinf():
    img = np.array([[1e39, 2.0, -1e39]])
    clean, counts = sanitize(img)
    assert counts == {"nan": 0, "posinf": 1, "neginf": 1, "negative": 0}
    np.testing.assert_array_equal(clean, np.array([[0.0, 2.0, 0.0]], np.float32))


def test_sanitize_clean_input_is_unchanged():
    img = np.random.default_rng(0).random((6, 8, 3)).astype(np.float32)
    clean, counts = sanitize(img)
    np.testing.assert_array_equal(clean, img)
    assert counts == {"nan": 0, "posinf": 0, "neginf": 0, "negative": 0}


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2 ** 31),
    H=st.integers(1, 9),
    W=st.integers(1, 9),
    f64=st.booleans(),
)
def test_sanitize_property(seed, H, W, f64):
    rng = np.random.default_rng(seed)
    img = (rng.normal(size=(H, W, 3)) * 10.0 ** rng.uniform(-30, 30, size=(H, W, 3)))
    specials = rng.choice([np.nan, np.inf, -np.inf, 1.0], size=img.shape, p=[0.1, 0.1, 0.1, 0.7])
    img = np.where(specials == 1.0, img, specials).astype(np.float64 if f64 else np.float32)
    clean, counts = sanitize(img)
    as32 = img.astype(np.float32)
    assert counts["nan"] == np.isnan(as32).sum()
    assert counts["posinf"] == np.isposinf(as32).sum()
    assert counts["neginf"] == np.isneginf(as32).sum()
    assert counts["negative"] == (np.isfinite(as32) & (as32 < 0)).sum()
    assert np.all(np.isfinite(clean)) and np.all(clean >= 0)
    keep = np.isfinite(as32) & (as32 > 0)
    np.testing.assert_array_equal(clean[keep], as32[keep])
