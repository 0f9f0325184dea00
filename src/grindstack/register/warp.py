"""Warping a photo into the crop (:func:`warp_slice`): the compiled bilinear kernel
``grindstack._warp`` (``src/grindstack/_warp.c``), and Pillow's affine transform in 32-bit
integer mode as the reference it reproduces bit for bit and the fallback where it is not built."""

from __future__ import annotations

import functools
import logging
import math

import numpy as np
from PIL import Image

from grindstack.geometry import Rigid, warp_matrix_for_output
from grindstack.imaging import channel_mean
from grindstack.register.helpers import _block_mean_f32

_log = logging.getLogger("grindstack.register")  # the whole stage logs as one

try:  # the compiled warp kernel (setup.py); without it warp_slice uses Pillow: the same bytes, slower
    from grindstack import _warp
except ImportError:
    _warp = None


def _warp_setup(image: np.ndarray, transform: Rigid, crop_box):
    """What both warp paths share: the photo as ``(h, w, c)``, whether it was 2-d, the
    output ``(oh, ow, c)`` (zeros when nothing is read, else uninitialised), the cut-out of
    the photo the output reads (None when it reads nothing) and the inverse map of output
    pixel centres to cut-out coordinates in Pillow's convention (``(a0, a1, a2, a3, a4,
    a5)``, the ``Image.AFFINE`` data)."""
    x0, y0, x1, y1 = (int(v) for v in crop_box)
    arr = np.asarray(image)
    squeeze = arr.ndim == 2
    if squeeze:
        arr = arr[:, :, None]
    if arr.dtype.kind not in "ui" or arr.dtype.itemsize > 2:
        raise TypeError(f"warp_slice expects uint8 or uint16 images, got {arr.dtype}")
    h, w = arr.shape[:2]
    m = warp_matrix_for_output(transform, x0, y0)  # output (x, y) -> photo (x, y)
    ow, oh = x1 - x0, y1 - y0
    # the photo pixels the output reads: bounding box of the mapped output corners, 2 px margin
    q = np.array([[0, 0, 1], [ow - 1, 0, 1], [0, oh - 1, 1], [ow - 1, oh - 1, 1]], float) @ m.T
    sx0 = int(min(max(math.floor(q[:, 0].min()) - 2, 0), w))
    sy0 = int(min(max(math.floor(q[:, 1].min()) - 2, 0), h))
    sx1 = int(max(min(math.ceil(q[:, 0].max()) + 3, w), sx0))
    sy1 = int(max(min(math.ceil(q[:, 1].max()) + 3, h), sy0))
    if sx1 <= sx0 or sy1 <= sy0 or ow <= 0 or oh <= 0:
        return arr, squeeze, np.zeros((oh, ow, arr.shape[2]), arr.dtype), None, None
    out = np.empty((oh, ow, arr.shape[2]), arr.dtype)  # either path writes every value
    a = m[:2, :2]
    # source coordinates relative to the cut-out; Pillow samples at pixel centres (+0.5)
    t = m[:2, 2] - np.array([sx0, sy0], float) + 0.5 - a @ np.array([0.5, 0.5])
    coeffs = (a[0, 0], a[0, 1], t[0], a[1, 0], a[1, 1], t[1])
    return arr, squeeze, out, arr[sy0:sy1, sx0:sx1], tuple(float(c) for c in coeffs)


def _warp_channels_pillow(src: np.ndarray, out: np.ndarray, coeffs: tuple[float, ...]) -> None:
    """Pillow's affine transform of each channel of ``src`` in 32-bit integer mode into
    ``out`` (see :func:`_warp_slice_pillow`)."""
    oh, ow = out.shape[:2]
    scaled = np.empty(src.shape[:2], np.int32)  # one buffer for every channel (Pillow copies it)
    for c in range(src.shape[2]):
        np.left_shift(src[:, :, c], 8, out=scaled, dtype=np.int32)
        scaled += 128
        f = np.asarray(Image.fromarray(scaled).transform((ow, oh), Image.AFFINE, coeffs, resample=Image.BILINEAR))
        # 0 outside the photo (128 >> 8 = 0 would need a source pixel); straight into the output
        np.right_shift(f, 8, out=out[:, :, c], casting="unsafe")


def _warp_slice_pillow(image: np.ndarray, transform: Rigid, crop_box) -> np.ndarray:
    """:func:`warp_slice` with Pillow, the reference the compiled kernel reproduces bit for
    bit (and the fallback where ``grindstack._warp`` is not built).

    Pillow's affine transform of each channel in 32-bit integer mode (``"I"``), on values
    scaled by 256 with 128 added, so that Pillow's truncation of the bilinear value to an
    integer becomes rounding after the shift back by 8 bits (Pillow's native 8-bit RGB
    transform truncates: values -0.5 DN on average). Only the part of the photo the crop box
    reads is converted, through one int32 buffer, and Pillow's result is shifted straight
    into the output. Pillow's per-pixel work is ~7 ms a channel of an 812x592 crop. The other
    exact paths measured were all slower (one thread, 1000x800 colour slice): OpenImageIO 3.2
    ``ImageBufAlgo.warp`` (triangle) 198 ms; ``scipy.ndimage.affine_transform(order=1)``
    18 ms a channel (106 ms on the 3-d array); scikit-image's ``_warp_fast`` 7.3 ms a channel
    plus the float conversion; a numpy gather in float32 67 ms. Pillow's 8-bit RGB transform
    (13 ms for all three channels) truncates, and its ``I;16`` bilinear is not exact, so
    neither can be used.

    Parameters and result as :func:`warp_slice`.
    """
    arr, squeeze, out, src, coeffs = _warp_setup(image, transform, crop_box)
    if src is not None:
        _warp_channels_pillow(src, out, coeffs)
    return out[:, :, 0] if squeeze else out


def _reads_reversed(src: np.ndarray) -> bool:
    """Whether the kernel reads ``src`` as it is: rows of packed pixels whose channels are
    stored in reverse order (a view of a BMP file's BGR pixels in RGB order,
    :func:`grindstack.io.read_slice_view`), which a kernel built since registration round 3
    takes (``REVERSED_CHANNELS``); an older build gets a packed copy (the same bytes)."""
    c = src.shape[2]
    return (bool(getattr(_warp, "REVERSED_CHANNELS", 0)) and c > 1
            and src.strides[1:] == (c * src.itemsize, -src.itemsize))


def _packed(src: np.ndarray) -> np.ndarray:
    """``src`` ``(h, w, c)`` as a C-contiguous copy, copied channel by channel: for a view
    of a BMP file (channels reversed, rows bottom-up: :func:`grindstack.io.read_slice_view`)
    ~6x faster than ``np.ascontiguousarray``, whose copy of a reversed last axis takes numpy's
    slow strided loop. The same values."""
    out = np.empty(src.shape, src.dtype)
    for c in range(src.shape[2]):
        out[:, :, c] = src[:, :, c]
    return out


@functools.cache
def _warn_no_kernel() -> None:
    _log.warning("grindstack._warp (the compiled warp kernel) is not built: registration warps with Pillow, "
                 "the same bytes about 5x slower; rebuild with `pip install --no-deps --no-build-isolation -e .` "
                 "(needs a C compiler)")


def warp_slice(image: np.ndarray, transform: Rigid, crop_box) -> np.ndarray:
    """Resample ``image`` with ``transform`` (photo -> datum) into ``crop_box`` =
    ``(x0, y0, x1, y1)`` (datum pixels, x1/y1 exclusive). Bilinear, per channel, dtype
    and channels kept, values rounded to the nearest integer (error <= 0.5 DN plus the
    bilinear arithmetic). Pixels from outside the photo are 0.

    Implementation: the compiled kernel ``grindstack._warp.affine_bilinear``
    (``src/grindstack/_warp.c``, built by ``setup.py``), one pass over all channels of the
    part of the photo the crop box reads, straight into the output, the GIL released; a view
    of a BMP file (:func:`grindstack.io.read_slice_view`, channels in reverse order) is read
    in place, anything else not made of rows of packed pixels is copied first. It is
    exact to :func:`_warp_slice_pillow` (Pillow 13's affine transform in 32-bit integer mode
    of the values scaled by 256 plus 128, shifted back by 8 bits, so that Pillow's
    truncation becomes rounding to nearest): bit for bit the same double-precision
    expressions per output pixel (the pixel-centre ``+0.5``, the outside test, ``FLOOR``,
    the edge clamping, the lerp order, the truncation), so registered slices are the same
    bytes as with Pillow, at any thread count (``tests/test_warp_kernel.py``). Measured
    (thread CPU time, median of 100, a shared 2-core Xeon) on a 1000x800 photo warped into an
    812x592 crop at 0.7 degrees: 6.6 ms against 39 ms with Pillow for uint8 colour (5.9x),
    9.3 ms against 38 ms for uint16 colour (4.0x), 3.7 ms against 13.9 ms for uint8 grey (3.8x).
    Where the extension is not built (no C compiler) this falls back on
    :func:`_warp_slice_pillow`, with a warning once; signed images (int8, int16) always
    take that path.

    Parameters
    ----------
    image : ndarray
        The photo, uint8 or uint16, ``(h, w)`` or ``(h, w, c)``.
    transform : Rigid
        ``G`` (photo -> datum, about the image centre).
    crop_box : tuple of int
        ``(x0, y0, x1, y1)`` in datum pixels.
    """
    arr, squeeze, out, src, coeffs = _warp_setup(image, transform, crop_box)
    if src is not None:
        if _warp is not None and arr.dtype in (np.dtype(np.uint8), np.dtype(np.uint16)):
            if src.strides[1:] != (src.shape[2] * src.itemsize, src.itemsize) and not _reads_reversed(src):
                src = _packed(src)  # the kernel reads rows of packed pixels
            _warp.affine_bilinear(src, out, coeffs)
        else:
            if _warp is None:
                _warn_no_kernel()
            _warp_channels_pillow(src, out, coeffs)
    return out[:, :, 0] if squeeze else out


def grey_average_down(image: np.ndarray, factor: int) -> np.ndarray:
    """The grey average-down of a registered slice for the neighbour shifts:
    ``_block_mean_f32(channel_mean(image), factor)`` (float32 ``(h // factor, w // factor)``)
    bit for bit. With the compiled kernel (``grindstack._warp.grey_average_down``) in one pass
    over a C-contiguous uint8/uint16 slice (0.5 ms against numpy's 1.2 ms for a 900x700 colour
    slice); anything else, and a build without it, goes the numpy way.
    ``tests/test_warp_kernel.py`` checks the identity."""
    a = np.asarray(image)
    fn = getattr(_warp, "grey_average_down", None)
    if (fn is None or a.dtype not in (np.dtype(np.uint8), np.dtype(np.uint16)) or not a.flags.c_contiguous
            or a.ndim not in (2, 3) or (a.ndim == 3 and not 1 <= a.shape[2] <= 256) or factor < 1):
        return _block_mean_f32(channel_mean(a), factor)
    out = np.empty((a.shape[0] // factor, a.shape[1] // factor), np.float32)
    fn(a, int(factor), out)
    return out
