"""Grey images and volumes: the shared array steps of every stage.

One place for what registration, the volume build, retouching, meshing, assemblies and the
renders all need: a grey value from a colour photo (:func:`to_grey` for the volume's channel,
:func:`channel_mean` for registration), inversion so the fossil is bright, the integral block
mean (:func:`block_mean`, :func:`average_down`), background flattening, the grey/colour
decision for a stack (:func:`is_grey`, :func:`resolve_modality`) and reading the threshold
file. Arrays are ``(h, w)`` slices or ``(z, y, x)`` volumes.

Layer: above :mod:`grindstack.io`; imports nothing else from grindstack.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter
from skimage.measure import block_reduce

from grindstack.io import InputError
from grindstack.params import VolumeParams

try:  # the volume slab's passes fused in C (setup.py); without it numpy computes the same bytes
    from grindstack import _slab
except ImportError:
    _slab = None

__all__ = ["BILINEAR_TARGET_GAIN", "average_down", "bilinear_fractions", "block_mean", "block_origin_mm",
           "average_down_slice", "channel_mean", "equalise_bilinear_noise", "equalise_warped", "flatten_background",
           "invert", "is_grey", "read_threshold", "resolve_modality", "to_grey"]

_VOLUME = VolumeParams()  # the defaults: the config schema's

#: Rec. 709 luma weights
LUMINANCE_WEIGHTS = (0.2126, 0.7152, 0.0722)
_CHANNELS = {"red": 0, "green": 1, "blue": 2}


def channel_weights(channel) -> tuple[float, float, float] | int:
    """Resolve a ``channel`` setting: an index for red/green/blue, else 3 weights summing to 1.

    ``channel`` is ``"red"``, ``"green"``, ``"blue"``, ``"luminance"`` (Rec. 709) or a list
    of three non-negative weights ``[w_r, w_g, w_b]`` (normalised to sum 1).
    """
    if isinstance(channel, str):
        key = channel.lower()
        if key in _CHANNELS:
            return _CHANNELS[key]
        if key == "luminance":
            return LUMINANCE_WEIGHTS
        raise InputError(
            f"volume.channel {channel!r} is not one of red, green, blue, luminance or a list of 3 weights"
        )
    try:
        w = [float(v) for v in channel]
    except TypeError:
        raise InputError(f"volume.channel {channel!r}: expected a name or a list of 3 weights") from None
    if len(w) != 3 or min(w) < 0 or sum(w) <= 0:
        raise InputError(f"volume.channel {channel!r}: give 3 non-negative weights [w_r, w_g, w_b], not all 0")
    s = sum(w)
    return tuple(v / s for v in w)


def to_grey(rgb: np.ndarray, channel=_VOLUME.channel) -> np.ndarray:
    """One grey channel of a colour slice, in the input dtype (its dynamic range kept).

    Parameters
    ----------
    rgb : ndarray ``(h, w, 3)`` (or ``(h, w)`` / ``(h, w, 1)`` grey), uint8/uint16
    channel : str or sequence of 3 floats
        ``red``/``green``/``blue`` (that channel, exactly), ``luminance`` (Rec. 709
        weights 0.2126, 0.7152, 0.0722) or weights ``[w_r, w_g, w_b]`` normalised to sum 1.
        Grey inputs are returned as they are whatever the channel.

    Returns
    -------
    ndarray ``(h, w)``, same dtype (weighted sums rounded to the nearest integer).
    """
    a = np.asarray(rgb)
    if a.ndim == 2:
        return a.copy()
    if a.shape[2] < 3:
        return a[:, :, 0].copy()
    w = channel_weights(channel)
    if isinstance(w, int):
        return np.ascontiguousarray(a[:, :, w])
    g = a[:, :, 0] * w[0] + a[:, :, 1] * np.float32(w[1]) + a[:, :, 2] * np.float32(w[2])
    if a.dtype.kind in "ui":
        info = np.iinfo(a.dtype)
        return np.clip(np.rint(g), info.min, info.max).astype(a.dtype)
    return g.astype(a.dtype)


def invert(grey: np.ndarray) -> np.ndarray:
    """Invert a grey image in its dtype range (``max - v``), so dark calcite becomes bright."""
    a = np.asarray(grey)
    if a.dtype.kind in "ui":
        return (np.iinfo(a.dtype).max - a).astype(a.dtype)
    return 1.0 - a



def average_down(volume_or_slice: np.ndarray, *factor: int, dtype=np.float64) -> np.ndarray:
    """Integral average-down: the mean of each block of ``factor`` samples per axis.

    Parameters
    ----------
    volume_or_slice : ndarray
        2-D slice or 3-D ``(z, y, x)`` volume.
    *factor : int
        One factor for every axis, or one per axis (``average_down(v, 2)`` or
        ``average_down(v, 1, 2, 2)``).
    dtype : numpy dtype
        Type of the means and of the result (float64, or float32 where a float32 result is
        wanted and the volume is large; the sums of integer samples are exact in both).

    Returns
    -------
    ndarray of ``dtype``
        Size ``n // f`` along each axis. **Partial edge blocks are dropped** (the last
        ``n % f`` rows/columns/slices), so every output sample is a mean of exactly
        ``prod(factor)`` inputs and the voxel size is exactly ``f`` times the input's.
    """
    a = np.asarray(volume_or_slice)
    if not factor:
        factor = (1,)
    f = tuple(int(v) for v in factor)
    if len(f) == 1:
        f = f * a.ndim
    if len(f) != a.ndim or min(f) < 1:
        raise ValueError(f"average_down: need {a.ndim} factors >= 1, got {factor}")
    if any(n < k for n, k in zip(a.shape, f, strict=True)):
        raise InputError(f"average-down factor {f} is larger than the data {a.shape}")
    if all(k == 1 for k in f):
        return a.astype(dtype)
    return block_mean(a, f, dtype=dtype)


def _compiled(a: np.ndarray) -> bool:
    """The fused C passes (:mod:`grindstack._slab`) take this array: built, a 2-D uint8/uint16
    slice of at least 2 x 2 pixels."""
    return (_slab is not None and a.ndim == 2 and a.dtype in (np.dtype(np.uint8), np.dtype(np.uint16))
            and min(a.shape) >= 2)


def average_down_slice(grey: np.ndarray, factor: int) -> np.ndarray:
    """``average_down(grey, factor).astype(np.float32)`` of a 2-D slice, bit for bit; an integer
    slice in one fused pass (exact integer block sums, divided in double, rounded to float32:
    what the float64 means and their cast give), without the float64 temporaries."""
    a = np.asarray(grey)
    k = int(factor)
    if k > 1 and _compiled(a) and min(a.shape) >= k:
        out = np.empty((a.shape[0] // k, a.shape[1] // k), np.float32)
        _slab.block_means(np.ascontiguousarray(a), k, False, out)
        return out
    return average_down(a, k).astype(np.float32)


#: photos of more pixels than this have their background blur computed on a coarser grid
#: (:func:`background_blur`); smaller ones get the exact Gaussian, as they always did
COARSE_BLUR_MIN_PIXELS = 4_000_000


def _up_weights(n: int, k: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Of :func:`_linear_up` to ``n`` pixels from ``m`` block centres: the indices ``i0``, ``i1``
    of each pixel's two centres and their weights ``w`` and ``1 - w`` (float32)."""
    pos = np.clip((np.arange(n) + 0.5) / k - 0.5, 0, m - 1)
    i0 = np.floor(pos).astype(np.intp)
    i1 = np.minimum(i0 + 1, m - 1)
    w = (pos - i0).astype(np.float32)
    return i0, i1, w, 1 - w


def _coarse_grid(sigma_px: float, size: int) -> tuple[int, float] | None:
    """The coarse grid of :func:`background_blur`: its block size ``k`` and the Gaussian's
    remaining width there, or None where the exact Gaussian is used (small photos, sigma < 16)."""
    k = int(sigma_px // 8)
    if size <= COARSE_BLUR_MIN_PIXELS or k < 2:
        return None
    return k, math.sqrt(max(sigma_px ** 2 - (k ** 2 - 1) / 12.0, 0.0)) / k


def _linear_up(a: np.ndarray, n: int, k: int, axis: int) -> np.ndarray:
    """Linear interpolation along ``axis`` of values at the centres of blocks of ``k`` pixels
    back to ``n`` pixels (constant beyond the first and last centre)."""
    i0, i1, w, w1 = _up_weights(n, k, a.shape[axis])
    shape = [n if ax == axis else 1 for ax in range(2)]
    w, w1 = w.reshape(shape), w1.reshape(shape)
    lo, hi = np.take(a, i0, axis=axis), np.take(a, i1, axis=axis)
    lo *= w1  # in place: the same products and sum as lo * (1 - w) + hi * w, fewer full-size copies
    hi *= w
    lo += hi
    return lo


def background_blur(f: np.ndarray, sigma_px: float) -> np.ndarray:
    """The Gaussian blur (``sigma_px``, reflecting edges) that estimates a slice's background.

    Up to :data:`COARSE_BLUR_MIN_PIXELS` pixels (or below sigma 16 px) it is
    ``scipy.ndimage.gaussian_filter`` itself. Above, the blur is computed on a grid of
    ``k = sigma // 8`` times fewer pixels per axis (block means, a Gaussian of the remaining
    width ``sqrt(sigma² - (k² - 1) / 12) / k``, linear interpolation back): on a 3000 x 2400
    photo at sigma 25 px it is 8x faster and within 0.11 DN of the exact blur (mean 0.009 DN),
    so 0.8 % of the flattened pixels differ by 1 DN.
    """
    grid = _coarse_grid(sigma_px, f.size)
    if grid is None:
        return gaussian_filter(f, float(sigma_px), mode="reflect")
    k, s = grid
    h, w = f.shape
    padded = np.pad(f, ((0, -h % k), (0, -w % k)), mode="symmetric")
    small = padded.reshape(padded.shape[0] // k, k, padded.shape[1] // k, k).mean(axis=(1, 3), dtype=np.float32)
    blur = gaussian_filter(small, s, mode="reflect")
    return _linear_up(_linear_up(blur, h, k, 0), w, k, 1).astype(np.float32, copy=False)


def _fused_background_blur(a: np.ndarray, sigma_px: float) -> np.ndarray | None:
    """:func:`background_blur` of ``a.astype(np.float32)`` bit for bit, for an integer slice on
    the coarse grid, in two fused passes (block means, then both linear interpolations); None
    where it does not apply (no compiled passes, the exact Gaussian, block sums that float32
    would not hold exactly)."""
    grid = _coarse_grid(sigma_px, a.size) if _compiled(a) else None
    if grid is None or min(a.shape) < grid[0] or grid[0] ** 2 * int(np.iinfo(a.dtype).max) >= 2 ** 24:
        return None
    k, s = grid
    h, w = a.shape
    small = np.empty((-(-h // k), -(-w // k)), np.float32)
    _slab.block_means(np.ascontiguousarray(a), k, True, small)
    blur = np.ascontiguousarray(gaussian_filter(small, s, mode="reflect"), np.float32)
    out = np.empty((h, w), np.float32)
    _slab.linear_up2(blur, out, *_up_weights(h, k, blur.shape[0]), *_up_weights(w, k, blur.shape[1]))
    return out


def flatten_background(grey_slice: np.ndarray, sigma_px: float, *, mode: str = "subtract") -> np.ndarray:
    """Reduce slow background variations (reduction halos, uneven lighting).

    A heavily blurred copy (Gaussian, ``sigma_px`` px, much larger than the fossil's
    structures; :func:`background_blur`) estimates the local background; it is subtracted (``mode="subtract"``:
    ``v - blur + mean(blur)``) or divided out (``mode="divide"``: ``v / blur * mean(blur)``).
    The result is clipped to the dtype range and returned in the input dtype.
    ``sigma_px <= 0`` returns the slice unchanged.
    """
    a = np.asarray(grey_slice)
    if sigma_px is None or sigma_px <= 0:
        return a.copy()
    if mode == "subtract" and (blur := _fused_background_blur(a, float(sigma_px))) is not None:
        out = np.empty(a.shape, a.dtype)  # the same float32 steps as below, in one pass
        _slab.subtract_level(np.ascontiguousarray(a), blur, float(blur.mean(dtype=np.float64)), out)
        return out
    f = a.astype(np.float32)
    blur = background_blur(f, float(sigma_px))
    level = float(blur.mean(dtype=np.float64))  # float64: numpy 2 sums float32 differently
    if mode == "subtract":
        out = np.subtract(f, blur, out=f)  # f - blur + level, in place (f is this function's copy)
        out += level
    elif mode == "divide":
        out = f / np.maximum(blur, 1e-3) * level
    else:
        raise ValueError(f"flatten mode must be 'subtract' or 'divide', not {mode!r}")
    if a.dtype.kind in "ui":
        info = np.iinfo(a.dtype)
        np.rint(out, out=out)
        return np.clip(out, info.min, info.max, out=out).astype(a.dtype)
    return out.astype(a.dtype)


AUTO_FLATTEN_PX = 25.0  # flatten_sigma_px: auto on colour photographs (1 mm at 40 µm/px)


GREY_CHROMA = 0.02  # a stack whose colour channels differ by less than this share of full scale is grey


def is_grey(*images: np.ndarray) -> bool:
    """One channel, or colour channels that hardly differ (mean of max - min over the pixels
    below ``GREY_CHROMA`` of full scale): a grey stack, maybe saved as RGB. Grinding photos
    (beige matrix, bluish resin, reddish fossils) are far above it. All ``images`` (slices of
    one stack, e.g. the first and the middle one) must be grey."""
    for image in images:
        a = np.asarray(image)
        if a.ndim == 2 or a.shape[2] == 1:
            continue
        step = max(1, (a.shape[0] * a.shape[1]) // 200_000)
        flat = a.reshape(-1, a.shape[2])[::step, :3].astype(np.float64)
        full = float(np.iinfo(a.dtype).max) if a.dtype.kind in "ui" else 1.0
        if float(np.mean(flat.max(axis=1) - flat.min(axis=1))) > GREY_CHROMA * full:
            return False
    return True


def resolve_modality(images, invert, flatten_sigma_px) -> tuple[bool, float, str]:
    """``(invert, flatten_sigma_px, modality)`` with ``auto`` settled from ``images`` (a
    slice or a list of slices of the stack, see :func:`is_grey`): colour
    photographs of a ground block (dark fossil in a light matrix, uneven lighting) are
    inverted and flattened; grey stacks (CT and other tomography, segmented stacks: bright is
    dense, even) are not. ``modality`` is ``"colour"`` or ``"grey"``."""
    grey = is_grey(*(images if isinstance(images, list | tuple) else [images]))
    if isinstance(invert, str):
        if invert != "auto":
            raise InputError(f"volume.invert {invert!r}: must be true, false or auto")
        invert = not grey
    if isinstance(flatten_sigma_px, str):
        if flatten_sigma_px != "auto":
            raise InputError(f"volume.flatten_sigma_px {flatten_sigma_px!r}: must be a number of px or auto")
        flatten_sigma_px = 0.0 if grey else AUTO_FLATTEN_PX
    return bool(invert), float(flatten_sigma_px or 0), "grey" if grey else "colour"


def channel_mean(image: np.ndarray) -> np.ndarray:
    """Mean of the channels as float32 ``(h, w)`` (registration's grey: every channel counts)."""
    a = np.asarray(image)
    if a.ndim == 2:
        return a.astype(np.float32)
    if a.shape[2] == 1:
        return a[:, :, 0].astype(np.float32)
    # = a.mean(axis=2, dtype=float32) bit for bit (integer sums are exact in float32 up to
    # 2**24), but ~5x faster than numpy's reduction over a short last axis
    if a.dtype == np.uint8 and a.shape[2] <= 256:
        # the same: the channel sum in integers (exact in uint16), converted (exactly) and
        # divided in float32; ~20 % faster than float32 sums of the uint8 channels
        t = np.add(a[:, :, 0], a[:, :, 1], dtype=np.uint16)
        for c in range(2, a.shape[2]):
            t += a[:, :, c]
        s = t.astype(np.float32)
        s /= np.float32(a.shape[2])
        return s
    s = a[:, :, 0].astype(np.float32)
    for c in range(1, a.shape[2]):
        s += a[:, :, c]
    s /= np.float32(a.shape[2])
    return s


def block_mean(a: np.ndarray, factor, *, dtype=np.float64) -> np.ndarray:
    """The mean of each block of ``factor`` samples per axis (``skimage.measure.block_reduce``).

    Parameters
    ----------
    a : ndarray
        Any number of axes.
    factor : int or tuple of int
        Block size, one for all axes or one per axis; the trailing samples that do not fill a
        whole block are dropped.
    dtype : numpy dtype
        Type in which the means are computed and returned.
    """
    a = np.asarray(a)
    f = (int(factor),) * a.ndim if np.isscalar(factor) else tuple(int(k) for k in factor)
    crop = tuple(slice(0, (n // k) * k) for n, k in zip(a.shape, f, strict=True))
    return block_reduce(a[crop], block_size=f, func=np.mean, func_kwargs={"dtype": dtype}).astype(dtype, copy=False)


def read_threshold(path: Path) -> float:
    """The grey level in a ``threshold.json`` (key ``threshold``), with a clear error."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        return float(doc["threshold"])
    except FileNotFoundError:
        raise InputError(f"{path}: threshold file does not exist; run the threshold step first") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a threshold JSON with a numeric 'threshold' ({exc})") from None


def block_origin_mm(volume_json: Path, spacing_um_zyx) -> tuple[float, float, float]:
    """``(x, y, z)`` mm of the first voxel's centre of an averaged-down volume in the frame of
    the registered slices.

    Parameters
    ----------
    volume_json : Path
        The volume's sidecar JSON (written with the TIFF by the volume rule, and an input of
        every rule that reads it), holding its ``xy_factor`` and ``z_factor``. A volume
        without one (a TIFF made elsewhere) is taken as not averaged down: origin 0.
    spacing_um_zyx : sequence of 3 float
        Voxel size of the averaged volume, µm, ``(z, y, x)``.

    Raises
    ------
    InputError
        The sidecar exists but is not JSON.
    """
    path = Path(volume_json)
    if not path.exists():
        return (0.0, 0.0, 0.0)
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: the volume's sidecar JSON cannot be read ({exc}); it is written with the "
                         "volume TIFF: rerun the volume rule") from None
    fz, fxy = int(meta.get("z_factor", 1)), int(meta.get("xy_factor", 1))
    sz, sy, sx = (float(v) / 1000.0 for v in spacing_um_zyx)  # mm, of the averaged volume
    return ((fxy - 1) / 2 * sx / fxy, (fxy - 1) / 2 * sy / fxy, (fz - 1) / 2 * sz / fz)


# ----------------------------------------------------------------------------- resampling noise

#: The noise gain (output variance over input variance, per axis) every registered slice is
#: brought to: bilinear weights ``(1 - f, f)`` give ``(1 - f)^2 + f^2``, least (0.5) at a
#: half-pixel offset, so 0.5 is the gain no slice can avoid.
BILINEAR_TARGET_GAIN = 0.5


def bilinear_fractions(inverse_map: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """The sub-pixel parts ``(fx, fy)`` (float32, ``shape``) of the photo coordinates each
    output pixel of a bilinear warp reads: ``inverse_map`` (3x3, ``(x, y)`` order, pixel
    centres at integers) maps output pixel ``(x, y)`` to the photo pixel it samples
    (:func:`grindstack.geometry.warp_matrix_for_output`). Zero for an identity or an
    integral shift; with a rotation they vary across the slice."""
    h, w = int(shape[0]), int(shape[1])
    out = []
    for rx, ry, c in _fraction_coefficients(inverse_map):
        u = (np.arange(w, dtype=np.float32) * rx)[None, :] + (np.arange(h, dtype=np.float32) * ry + c)[:, None]
        u -= np.floor(u)
        out.append(u)
    return out[0], out[1]


def _fraction_coefficients(inverse_map: np.ndarray) -> list[tuple[np.float32, np.float32, np.float32]]:
    """Per axis (x, y) of :func:`bilinear_fractions`, the float32 coefficients of the photo
    coordinate ``x rx + (y ry + c)``: the map's row, its constant reduced to its sub-pixel part
    first (float32 then holds the rest to ~1e-4 px)."""
    m = np.asarray(inverse_map, float)
    return [(np.float32(row[0]), np.float32(row[1]), np.float32(row[2] - math.floor(row[2]))) for row in m[:2]]


def compensation_weight(f: np.ndarray, target_gain: float = BILINEAR_TARGET_GAIN) -> np.ndarray:
    """The side weight ``a`` of the symmetric filter ``[a, 1 - 2a, a]`` that brings a bilinear
    resampling at sub-pixel offset ``f`` to the noise gain ``target_gain`` per axis (white
    noise): the cascade's taps ``[a p, p + a (q - 2p), q + a (p - 2q), a q]`` (``p = 1 - f``,
    ``q = f``) have squares summing to the target. 0 at ``f = 0.5``, 1/6 at ``f = 0``."""
    q = np.asarray(f, np.float64)
    p = 1.0 - q
    a2 = p * p + (q - 2 * p) ** 2 + (p - 2 * q) ** 2 + q * q
    a1 = 4.0 * (p * q - p * p - q * q)
    a0 = p * p + q * q - float(target_gain)
    disc = np.sqrt(np.maximum(a1 * a1 - 4 * a2 * a0, 0.0))
    return np.clip((-a1 - disc) / (2 * a2), 0.0, 0.25)


_WEIGHT_STEPS = 1024  # the weight is looked up at f in steps of 1/1024 (a changes < 4e-4 a step)


@functools.lru_cache(maxsize=4)
def _weight_table(target_gain: float) -> np.ndarray:
    return compensation_weight(np.arange(_WEIGHT_STEPS + 1) / _WEIGHT_STEPS, target_gain).astype(np.float32)


def _second_difference(g: np.ndarray, axis: int) -> np.ndarray:
    """``left + right - 2 centre`` along ``axis`` (1: x, 0: y) of a 2-D float32 array, the border
    pixels repeated; on the rows or columns themselves, not on a transposed view (the same sums,
    about twice as fast on 3000x2400)."""
    lap = np.empty_like(g)
    if axis == 1:
        np.add(g[:, :-2], g[:, 2:], out=lap[:, 1:-1])
        lap[:, 1:-1] -= 2 * g[:, 1:-1]
        lap[:, 0], lap[:, -1] = g[:, 1] - g[:, 0], g[:, -2] - g[:, -1]
    else:
        np.add(g[:-2], g[2:], out=lap[1:-1])
        lap[1:-1] -= 2 * g[1:-1]
        lap[0], lap[-1] = g[1] - g[0], g[-2] - g[-1]
    return lap


def equalise_bilinear_noise(grey: np.ndarray, fx: np.ndarray, fy: np.ndarray,
                            target_gain: float = BILINEAR_TARGET_GAIN) -> np.ndarray:
    """A bilinearly resampled slice (sub-pixel parts ``fx``, ``fy`` per pixel,
    :func:`bilinear_fractions`) filtered so its noise gain is ``target_gain`` on each axis
    whatever its offsets: a symmetric 3-tap filter per pixel and axis
    (:func:`compensation_weight`, from a table; the border pixels repeat). Symmetric, so
    edges stay where they are; float32."""
    table = _weight_table(float(target_gain))
    g = np.asarray(grey, np.float32)
    for axis, f in ((1, fx), (0, fy)):
        idx = np.multiply(f, _WEIGHT_STEPS, dtype=np.float32)
        idx += 0.5
        a = table[idx.astype(np.intp)]
        lap = _second_difference(g, axis)
        lap *= a
        g = g + lap  # (1 - 2a) g + a (left + right)
    return g


def equalise_warped(grey: np.ndarray, inverse_map: np.ndarray,
                    target_gain: float = BILINEAR_TARGET_GAIN) -> np.ndarray:
    """:func:`equalise_bilinear_noise` of a slice warped with ``inverse_map``
    (:func:`bilinear_fractions`), back in the slice's dtype (integers rounded and clipped).

    An integer slice goes through one fused pass (:mod:`grindstack._slab`: the fractions per
    pixel, both 3-tap filters, the rounding), bit for bit the numpy steps without their
    full-size temporaries; other slices, or without the compiled passes, the numpy steps.
    """
    g = np.asarray(grey)
    m = np.asarray(inverse_map, float)
    if _compiled(g) and np.isfinite(m[:2]).all() and np.abs(m[:2, :2]).max() * sum(g.shape) < 1e30:
        coeffs = tuple(float(v) for axis in _fraction_coefficients(m) for v in axis)  # as bilinear_fractions has them
        out = np.empty(g.shape, g.dtype)
        _slab.equalise(np.ascontiguousarray(g), out, coeffs, _weight_table(float(target_gain)))
        return out
    values = equalise_bilinear_noise(g, *bilinear_fractions(inverse_map, g.shape), target_gain)
    if g.dtype.kind in "ui":
        info = np.iinfo(g.dtype)
        return np.clip(np.rint(values), info.min, info.max).astype(g.dtype)
    return values.astype(g.dtype)
