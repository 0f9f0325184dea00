"""Registration's fast paths give what they replace: the crop's coarse footprints
(``grindstack.register.crop``, numpy) are scipy's ``affine_transform(order=0)`` pixel for
pixel, the edge lines' erosion is scipy's, pass 2's photo digest (read from a view of the
BMP file) is the same for the same pixels in any layout, the crop's largest rectangle is the
largest (and the first found of the largest), and the grey of a uint8 photo is numpy's float32
channel mean bit for bit."""

from __future__ import annotations

import zlib

import numpy as np
from scipy import ndimage as ndi

import grindstack.params  # noqa: F401  (sets the largest image size the photo reader checks against)
from grindstack import io
from grindstack.geometry import Rigid
from grindstack.imaging import channel_mean
from grindstack.register.crop import _coarse_map, footprint_in_datum, largest_rectangle
from grindstack.register.fiducial import _erode_line
from grindstack.register.pass2 import DIGEST_ROW_STEP, photo_digest


def _scipy_footprint(mask, transform, factor, shape):
    m_rc, off = _coarse_map(transform, factor)
    return ndi.affine_transform(mask.astype(np.uint8), m_rc, offset=off, output_shape=shape, order=0, cval=0) > 0


def _random_transform(rng, kind, centre, factor):
    if kind == 0:  # small turns and shifts, as registration makes
        return Rigid(float(rng.uniform(-3, 3)), float(rng.uniform(-30, 30)), float(rng.uniform(-30, 30)), centre)
    if kind == 1:  # no turn, shifts of quarter coarse pixels: coordinates exactly at the rounding ties
        return Rigid(0.0, float(rng.integers(-20, 20) * factor / 4), float(rng.integers(-20, 20) * factor / 4), centre)
    # right angles and 45 degrees: coordinates at the borders of the input, sines of 1e-16
    return Rigid(float(rng.choice([90.0, -90.0, 180.0, 45.0])), float(rng.integers(-8, 8)),
                 float(rng.integers(-8, 8)), centre)


def test_footprint_is_scipys_nearest_neighbour_warp():
    rng = np.random.default_rng(2026)
    differ = []
    for k in range(1500):
        h, w = (int(v) for v in rng.integers(3, 50, 2))
        mask = rng.random((h, w)) < rng.uniform(0.2, 0.95)
        factor = int(rng.choice([1, 2, 4, 5]))
        g = _random_transform(rng, k % 3, ((w * factor - 1) / 2, (h * factor - 1) / 2), factor)
        shape = (int(rng.integers(1, 60)), int(rng.integers(1, 60))) if k % 4 == 0 else (h, w)
        got, want = footprint_in_datum(mask, g, factor, shape), _scipy_footprint(mask, g, factor, shape)
        assert got.dtype == bool and got.shape == shape
        if not np.array_equal(got, want):
            differ.append((k, g, factor))
    assert not differ, differ[:3]


def test_footprint_of_a_block_mask_moved_by_whole_pixels():
    mask = np.zeros((20, 25), bool)
    mask[5:15, 4:20] = True
    got = footprint_in_datum(mask, Rigid(0.0, 8.0, -4.0, (49.5, 39.5)), 4, (20, 25))
    want = np.zeros((20, 25), bool)
    want[4:14, 6:22] = True  # 2 coarse pixels right, 1 up
    assert np.array_equal(got, want)
    assert not footprint_in_datum(np.zeros((0, 0), bool), Rigid(0.0, 0.0, 0.0, (0.0, 0.0)), 4, (3, 4)).any()


def test_erode_line_is_scipys_binary_erosion_twice():
    rng = np.random.default_rng(5)
    for n in list(range(0, 8)) + [50, 1000]:
        for p in (0.5, 0.9, 1.0):
            ok = rng.random(n) < p
            want = ok & ndi.binary_erosion(ok, iterations=2)
            assert np.array_equal(ok & _erode_line(_erode_line(ok)), want), (n, p)


def _write_bmp(path, rgb, bottom_up=True):
    """A plain 24-bit BMP (BITMAPINFOHEADER, rows padded to 4 bytes)."""
    h, w = rgb.shape[:2]
    stride = (w * 3 + 3) // 4 * 4
    rows = np.zeros((h, stride), np.uint8)
    rows[:, : w * 3] = rgb[:, :, ::-1].reshape(h, w * 3)
    if bottom_up:
        rows = rows[::-1]
    size = 54 + rows.size
    header = (b"BM" + size.to_bytes(4, "little") + bytes(4) + (54).to_bytes(4, "little") + (40).to_bytes(4, "little")
              + w.to_bytes(4, "little") + (h if bottom_up else -h).to_bytes(4, "little", signed=True)
              + (1).to_bytes(2, "little") + (24).to_bytes(2, "little") + bytes(4) + rows.size.to_bytes(4, "little")
              + bytes(16))
    path.write_bytes(header + rows.tobytes())


def test_photo_digest_is_the_same_for_the_same_pixels_in_any_layout(tmp_path):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (37, 29, 3), dtype=np.uint8)  # 29 * 3 bytes a row: padded rows
    want = f"{zlib.crc32(np.ascontiguousarray(rgb[::DIGEST_ROW_STEP])):08x}"
    for bottom_up in (True, False):
        path = tmp_path / f"p{int(bottom_up)}.bmp"
        _write_bmp(path, rgb, bottom_up)
        s = io.SliceFile(path=path, number=1)
        view = io.read_slice_view(s)
        assert not view.flags.c_contiguous  # the file's bytes, not a decoded copy
        assert np.array_equal(view, rgb) and np.array_equal(io.read_slice(s), rgb)
        assert photo_digest(view) == photo_digest(io.read_slice(s)) == want
    assert photo_digest(rgb) == want and photo_digest(rgb[:, :, 0]) == f"{zlib.crc32(rgb[::DIGEST_ROW_STEP, :, 0].copy()):08x}"
    other = rgb.copy()
    other[DIGEST_ROW_STEP, 3, 1] ^= 1  # one value on a row the digest reads
    assert photo_digest(other) != want


def _largest_area(mask):
    """Brute force: the area of the largest all-True axis-aligned rectangle."""
    h, w = mask.shape
    return max([(y1 - y0) * (x1 - x0) for y0 in range(h) for y1 in range(y0 + 1, h + 1)
                for x0 in range(w) for x1 in range(x0 + 1, w + 1) if mask[y0:y1, x0:x1].all()], default=0)


def test_largest_rectangle_is_the_largest():
    rng = np.random.default_rng(31)
    for k in range(300):
        h, w = (int(v) for v in rng.integers(0, 9, 2))
        mask = rng.random((h, w)) < rng.uniform(0.3, 1.0)
        if k % 3 == 0 and h and w:
            mask = ndi.binary_dilation(mask)
        x0, y0, x1, y1 = got = largest_rectangle(mask)
        area = _largest_area(mask)
        assert all(type(v) is int for v in got)
        assert (x1 - x0) * (y1 - y0) == area, (mask, got)
        assert area == 0 or mask[y0:y1, x0:x1].all(), (mask, got)
    yy, xx = np.mgrid[0:60, 0:80]
    ellipse = (yy - 30) ** 2 / 28 ** 2 + (xx - 40) ** 2 / 38 ** 2 < 1
    x0, y0, x1, y1 = largest_rectangle(ellipse)
    assert ellipse[y0:y1, x0:x1].all()
    for grown in ((x0 - 1, y0, x1, y1), (x0, y0 - 1, x1, y1), (x0, y0, x1 + 1, y1), (x0, y0, x1, y1 + 1)):
        a, b, c, d = grown
        assert a < 0 or b < 0 or not ellipse[b:d, a:c].all()


def test_channel_mean_of_uint8_is_numpys_float32_mean():
    every_sum = np.array([[[r, g, b] for b in range(256)] for r in range(256) for g in (0, 1, 127, 255)], np.uint8)
    rng = np.random.default_rng(7)
    bgr_view = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)[::-1, :, ::-1]
    for a in (every_sum, bgr_view, bgr_view[::4, 1::4], rng.integers(0, 256, (9, 7, 2), dtype=np.uint8),
              rng.integers(0, 256, (9, 7, 4), dtype=np.uint8), np.full((2, 3, 256), 255, np.uint8)):
        got, want = channel_mean(a), a.mean(axis=2, dtype=np.float32)
        assert got.dtype == np.float32 and np.array_equal(got.view(np.uint32), want.view(np.uint32))
