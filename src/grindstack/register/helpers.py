"""What every part of the registration shares: the BLAS held to one thread, the fast
float32 block mean, the image centre the transforms turn about, and the coarse block mask
(Otsu on an average-down, holes filled, largest component) with its morphology helpers."""

from __future__ import annotations

import contextlib
import functools

import numpy as np
from scipy import ndimage as ndi
from skimage.filters import threshold_otsu
from threadpoolctl import threadpool_limits

from grindstack.imaging import block_mean, channel_mean

COARSE_FACTOR = 4  # block outline and auto corner are found on a 4x average-down


@contextlib.contextmanager
def single_threaded_blas():
    """Run a block with the BLAS (numpy's and scipy's OpenBLAS) limited to one thread.

    The fit calls small LAPACK routines (``polyfit``, SVD, 3x3 inverses) all the time;
    OpenBLAS then keeps its worker thread spinning (``sched_yield``), which on a 2-core
    machine takes a core away from the registration's own thread pool (measured: the
    process used twice the CPU time of its working thread). threadpoolctl restores the
    previous thread counts afterwards."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def _block_mean_f32(grey: np.ndarray, factor: int) -> np.ndarray:
    """Block mean by an integer factor as float32 (the image trimmed to a multiple).

    Bit for bit :func:`grindstack.imaging.block_mean` (``dtype=float32``; numpy's reduction
    adds each block row left to right, then the rows top to bottom, then divides), ~7x faster
    for the small factors registration uses: the sums run as whole-array float32 additions of
    strided views, in that order. Other factors, and an average-down one block wide or high
    (where numpy reorders the sum), go to ``block_mean``. ``tests/test_register.py`` checks
    the identity."""
    if factor <= 1:
        return grey
    h, w = grey.shape[0] // factor, grey.shape[1] // factor
    if factor > 5 or h < 2 or w < 2 or grey.ndim != 2 or grey.dtype != np.float32 or grey.strides[1] != 4:
        return block_mean(grey, factor, dtype=np.float32)
    v = grey[: h * factor, : w * factor].reshape(h, factor, w, factor)
    rows = v[:, :, :, 0].copy()
    for col in range(1, factor):
        rows += v[:, :, :, col]
    out = rows[:, 0].copy()
    for row in range(1, factor):
        out += rows[:, row]
    out /= np.float32(factor * factor)
    return out


def image_centre(shape) -> tuple[float, float]:
    """Centre ``((W-1)/2, (H-1)/2)`` of an image of shape ``(H, W, ...)``."""
    return ((shape[1] - 1) / 2.0, (shape[0] - 1) / 2.0)


def coarse_grey(image: np.ndarray, factor: int) -> np.ndarray:
    """Grey version of every ``factor``-th pixel (the centres of ``factor`` blocks):
    a cheap ``(h // factor, w // factor)`` preview of a colour photo."""
    h, w = image.shape[:2]
    o = factor // 2
    return channel_mean(image[o::factor, o::factor][: h // factor, : w // factor])


def block_mask(grey: np.ndarray, factor: int = COARSE_FACTOR) -> np.ndarray:
    """Coarse mask of the light block (Otsu threshold on an average-down, holes filled,
    largest component). Shape ``(h // factor, w // factor)``. ``grey`` may also be a
    ``(h, w, c)`` photo (then every ``factor``-th pixel is used: faster)."""
    small = _block_mean_f32(grey, factor) if grey.ndim == 2 else coarse_grey(grey, factor)
    small = ndi.uniform_filter(small, 3)
    if float(small.max() - small.min()) < 1e-6:
        return np.zeros(small.shape, bool)
    mask = _open_cross(small > threshold_otsu(small))
    lab, n = ndi.label(mask)
    if n == 0:
        return mask
    if n == 1:  # the usual case: the mask is its largest component (no count of pixels)
        return _fill_holes(mask)
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return _fill_holes(lab == int(np.argmax(sizes)))


def _open_cross(mask: np.ndarray) -> np.ndarray:
    """``ndi.binary_opening(mask, iterations=1)`` (the 4-neighbour cross, outside = False)
    as whole-array boolean operations on shifted views: the same pixels, ~10x faster on the
    coarse masks registration makes."""
    if min(mask.shape) < 3:
        return ndi.binary_opening(mask, iterations=1)
    ero = _erode_cross(mask)
    out = ero.copy()
    out[1:] |= ero[:-1]
    out[:-1] |= ero[1:]
    out[:, 1:] |= ero[:, :-1]
    out[:, :-1] |= ero[:, 1:]
    return out


def _erode_cross(mask: np.ndarray) -> np.ndarray:
    """``ndi.binary_erosion(mask, iterations=1)`` (the 4-neighbour cross, outside = False) of
    a 2-d mask at least 3 px on each side, as whole-array boolean operations."""
    ero = mask.copy()
    ero[0, :] = ero[-1, :] = ero[:, 0] = ero[:, -1] = False  # a neighbour outside is False
    ero[1:-1, 1:-1] &= mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    return ero


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """``ndi.binary_fill_holes(mask)``: the background parts not 4-connected to the image
    border become True. By labelling the background once instead of growing the outside
    (``binary_fill_holes`` dilates from the border until nothing changes). Where every
    background part touches the border the result is ``mask``; where one part does, all but
    that part: without the look-up of every pixel's label (~0.4 ms on a block mask)."""
    lab, n = ndi.label(~mask)
    if n == 0:
        return mask
    outside = np.zeros(n + 1, bool)
    for edge in (lab[0], lab[-1], lab[:, 0], lab[:, -1]):
        outside[edge] = True
    border = np.flatnonzero(outside[1:])
    if border.size == n:  # no holes
        return mask.copy()
    if border.size == 1:  # one background part outside (a block's holes): everything else
        return lab != border[0] + 1
    outside[0] = True  # label 0: the mask itself
    return ~outside[lab] | mask


def _blas_single_threaded(func):
    """Decorator: run ``func`` inside :func:`single_threaded_blas`."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with single_threaded_blas():
            return func(*args, **kwargs)

    return wrapper
