"""The crop's coarse footprints (``grindstack.register.crop``): the numpy nearest-neighbour
warp is scipy's ``affine_transform(order=0)``, pixel for pixel."""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from grindstack.geometry import Rigid
from grindstack.register.crop import _coarse_map, footprint_in_datum
from grindstack.register.fiducial import _erode_line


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
