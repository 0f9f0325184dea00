"""The volume slab's fused C passes (grindstack._slab) give the numpy path's bytes (#31)."""

import numpy as np
import pytest

from grindstack import imaging
from grindstack.params import VolumeParams
from grindstack.volume.slices import grey_slice

_slab = pytest.importorskip("grindstack._slab", reason="the C extension is not built (setup.py build_ext)")


def _rotation(deg, dx, dy, shape):
    t = np.deg2rad(deg)
    c, s = np.cos(t), np.sin(t)
    cx, cy = (shape[1] - 1) / 2, (shape[0] - 1) / 2
    return np.array([[c, -s, cx - c * cx + s * cy + dx], [s, c, cy - s * cx - c * cy + dy], [0, 0, 1.0]])


def _slice(shape, dtype, seed):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    base = 120 + 60 * np.sin(xx / 30.0) * np.cos(yy / 24.0) + 50 * ((xx - shape[1] / 2) ** 2 < 200)
    scale = 257 if dtype == np.uint16 else 1
    noise = rng.normal(0, 25, shape + ((3,) if len(shape) == 2 and seed % 2 else ()))
    a = (base[..., None] if noise.ndim == 3 else base) + noise
    if shape[0] > 10:  # clipped at both ends
        a[:3] = -50
        a[-2:] = 400
    return np.clip(a * scale, 0, np.iinfo(dtype).max).astype(dtype)


def _both(monkeypatch, f):
    """``f()`` with the compiled passes and with numpy alone."""
    fused = f()
    with monkeypatch.context() as m:
        m.setattr(imaging, "_slab", None)
        plain = f()
    return fused, plain


def _same(a, b):
    assert a.dtype == b.dtype and a.shape == b.shape
    assert a.tobytes() == b.tobytes(), f"{np.count_nonzero(a != b)} values differ"


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("shape", [(97, 131), (2, 2), (2, 5), (64, 3)])
def test_equalise_warped_is_the_numpy_steps_bit_for_bit(monkeypatch, dtype, shape):
    g = _slice(shape, dtype, 2)
    for m in (_rotation(0.5, 3.3, -1.7, shape), _rotation(-2.1, 0.25, 0.5, shape), _rotation(0, 0.5, 0.0, shape)):
        fused, plain = _both(monkeypatch, lambda m=m: imaging.equalise_warped(g, m))
        _same(fused, plain)
        assert not np.array_equal(fused, g) or shape == (2, 2)  # it did filter


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("shape,sigma", [((300, 240), 25.0), ((301, 247), 25.0), ((299, 250), 40.0), ((130, 90), 17.0)])
def test_flatten_background_fused_is_the_numpy_steps_bit_for_bit(monkeypatch, dtype, shape, sigma):
    monkeypatch.setattr(imaging, "COARSE_BLUR_MIN_PIXELS", 1000)  # the coarse grid at test sizes
    g = _slice(shape, dtype, 4)
    assert imaging._fused_background_blur(g, sigma) is not None
    fused, plain = _both(monkeypatch, lambda: imaging.flatten_background(g, sigma))
    _same(fused, plain)
    assert not np.array_equal(fused, g)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("k", [2, 3, 5])
def test_average_down_slice_is_average_down_as_float32(monkeypatch, dtype, k):
    g = _slice((103, 77), dtype, 6)
    fused, plain = _both(monkeypatch, lambda: imaging.average_down_slice(g, k))
    _same(fused, plain)
    _same(fused, imaging.average_down(g, k).astype(np.float32))


def test_grey_slice_planes_fused_equal_numpy(monkeypatch):
    """uint8 RGB with a rotation warp, with and without flattening, with a retouch mask; uint16 grey."""
    monkeypatch.setattr(imaging, "COARSE_BLUR_MIN_PIXELS", 1000)
    rgb, grey16 = _slice((240, 301), np.uint8, 1), _slice((241, 300), np.uint16, 2)
    erase = np.zeros(rgb.shape[:2], bool)
    erase[10:40, 20:90] = True
    brighten = np.zeros_like(erase)
    brighten[100:120, 5:30] = True
    cases = [(rgb, VolumeParams(channel="red", invert=True, flatten_sigma_px=25.0, xy_factor=3), [(erase, brighten)]),
             (rgb, VolumeParams(channel="luminance", invert=True, flatten_sigma_px=0.0, xy_factor=3), []),
             (grey16, VolumeParams(channel="red", invert=False, flatten_sigma_px=25.0, xy_factor=2), []),
             (grey16, VolumeParams(channel="red", invert=False, flatten_sigma_px=0.0, xy_factor=1), [])]
    for img, params, layers in cases:
        m = _rotation(0.7, 1.4, -0.3, img.shape[:2])
        fused, plain = _both(monkeypatch, lambda img=img, params=params, layers=layers, m=m:
                             grey_slice(img, params, layers, 200, None, m))
        _same(fused, plain)
        assert fused.dtype == np.float32


def test_kernels_refuse_what_they_cannot_take():
    g = np.zeros((4, 4), np.uint8)
    with pytest.raises(ValueError):
        _slab.equalise(np.zeros((1, 4), np.uint8), np.zeros((1, 4), np.uint8), (0.0,) * 6,
                       np.zeros(1025, np.float32))
    with pytest.raises(TypeError):
        _slab.subtract_level(g, np.zeros((4, 4)), 0.0, g.copy())  # a float64 blur
    with pytest.raises(ValueError):
        _slab.block_means(g, 5, False, np.zeros((0, 0), np.float32))
