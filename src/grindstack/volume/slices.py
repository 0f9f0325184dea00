"""One registered slice to its grey plane, and the stack's bookkeeping.

A slice: grey (one channel or weighted), inverted, retouched (:func:`retouch_slice`), cut to a
dissection's box (:func:`cut_to_roi`), averaged down (:func:`grey_slice`). The stack: the
slices kept and dropped (:func:`check_stack`), the modality settled on the first slice
(:func:`settle_modality`), the retouch masks of the kept slices (:func:`masks_of_kept_slices`),
dropped slices filled (:func:`fill_stack`), the z average-down (:func:`average_z_blocks`,
:func:`iter_z_blocks`) and the output voxel size (:func:`voxel_size_um`).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from grindstack.imaging import (
    average_down_slice,
    equalise_warped,
    flatten_background,
    resolve_modality,
    to_grey,
)
from grindstack.imaging import invert as invert_grey
from grindstack.io import InputError, fill_positions, read_image
from grindstack.params import VolumeParams
from grindstack.retouch import apply_mask


def cut_to_roi(grey: np.ndarray, roi: list[int] | None, roi_mode: str) -> np.ndarray:
    """A slice with the background (0) outside (``keep``) or inside (``remove``) a box.

    Parameters
    ----------
    grey : ndarray (y, x)
        The grey slice.
    roi : [x0, y0, x1, y1] or None
        The box in px (x1, y1 exclusive); None returns ``grey`` itself.
    roi_mode : str
        ``keep`` (the box is kept, the rest cleared) or ``remove`` (the box is cleared).
    """
    if roi is None:
        return grey
    x0, y0, x1, y1 = roi
    if roi_mode == "keep":
        kept = np.zeros_like(grey)
        kept[y0:y1, x0:x1] = grey[y0:y1, x0:x1]
        return kept
    grey = grey.copy()
    grey[y0:y1, x0:x1] = 0
    return grey



def retouch_slice(grey: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]], fossil_level: int) -> np.ndarray:
    """Apply retouch masks to a grey slice: erased pixels become 0, brightened ones ``fossil_level``.

    Parameters
    ----------
    grey : ndarray (y, x)
        The grey slice (fossil bright).
    layers : list of (erase, brighten)
        Boolean masks of the slice, applied in order (whole specimen, then dissection).
    fossil_level : int
        Grey level of brightened pixels.
    """
    for erase, brighten in layers:
        grey = apply_mask(grey, erase, brighten, background=0, fossil_level=fossil_level)
    return grey


def grey_slice(image: np.ndarray, params: VolumeParams, layers: list[tuple[np.ndarray, np.ndarray]],
               fossil_level: int, dissection: dict | None, resampled=None) -> np.ndarray:
    """One registered slice to its plane of the volume (before the z average-down).

    grey (channel) -> invert -> resampling noise equalised (given ``resampled``) -> retouch
    masks -> background flattening (masks re-applied, so masked pixels end exactly at their
    level) -> dissection ROI -> xy average-down.

    Parameters
    ----------
    image : ndarray (y, x) or (y, x, c)
        The registered slice.
    params : VolumeParams
        Settled (no ``auto``: see :func:`settle_modality`).
    layers : list of (erase, brighten)
        The slice's retouch masks (:func:`retouch_slice`).
    fossil_level : int
        Grey level of brightened mask pixels.
    dissection : dict or None
        Of :func:`check_dissection` (its ``roi`` and ``roi_mode``).
    resampled : ndarray (3, 3), optional
        The inverse map of the slice's registration warp (its sub-pixel parts:
        :func:`grindstack.imaging.bilinear_fractions`): the slice is brought to the noise gain
        of a half-pixel warp, back in its own dtype (:func:`grindstack.imaging.equalise_warped`).

    Returns
    -------
    ndarray (y // xy_factor, x // xy_factor), float32
    """
    grey = to_grey(image, params.channel)
    if params.invert:
        grey = invert_grey(grey)
    if resampled is not None:  # back to the slice's own dtype: the steps below clip as they did
        grey = equalise_warped(grey, resampled)
    grey = retouch_slice(grey, layers, fossil_level)
    if params.flatten_sigma_px and params.flatten_sigma_px > 0:
        grey = flatten_background(grey, params.flatten_sigma_px)
        grey = retouch_slice(grey, layers, fossil_level)
    if dissection is not None:
        grey = cut_to_roi(grey, dissection["roi"], dissection["roi_mode"])
    return average_down_slice(grey, int(params.xy_factor))


# ----------------------------------------------------------------------------- the stack


def check_stack(n_kept: int, dropped_positions: Sequence[int], params: VolumeParams) -> tuple[list[int], int]:
    """The dropped positions (sorted, unique) and the number of positions of the full stack.

    Parameters
    ----------
    n_kept : int
        Slices registration kept.
    dropped_positions : sequence of int
        0-based positions, in the full stack, of the slices it dropped.
    params : VolumeParams
        Its ``xy_factor`` and ``z_factor`` (voxels) are checked too.

    Raises
    ------
    InputError
        No slices, a factor below 1, a dropped position outside the stack or a z factor larger
        than the stack.
    """
    if not n_kept:
        raise InputError("build_volume: no registered slices")
    xy_factor, z_factor = int(params.xy_factor), int(params.z_factor)
    if xy_factor < 1 or z_factor < 1:
        raise InputError(f"volume.xy_factor/z_factor must be integers >= 1, got {xy_factor}, {z_factor}")
    dropped = sorted(set(int(p) for p in dropped_positions))
    n_total = n_kept + len(dropped)
    if dropped and (dropped[0] < 0 or dropped[-1] >= n_total):
        raise InputError(f"dropped slice positions {dropped} lie outside the stack of {n_total} positions")
    if n_total < z_factor:
        raise InputError(f"volume.z_factor {z_factor} is larger than the stack ({n_total} slices)")
    return dropped, n_total


def settle_modality(slice_paths: list[Path], first: np.ndarray, params: VolumeParams) -> tuple[VolumeParams, str]:
    """``params`` with ``invert`` and ``flatten_sigma_px`` settled from the first and middle slices.

    Parameters
    ----------
    slice_paths : list of Path
        The kept slices (the middle one is read when there are more than two).
    first : ndarray
        The first slice, already read.
    params : VolumeParams
        As configured (``auto`` allowed).

    Returns
    -------
    (VolumeParams, str)
        The settled parameters (``invert`` bool, ``flatten_sigma_px`` float px) and the
        modality, ``colour`` or ``grey`` (:func:`grindstack.imaging.resolve_modality`).
    """
    middle = read_image(slice_paths[len(slice_paths) // 2]) if len(slice_paths) > 2 else first
    invert, sigma, modality = resolve_modality([first, middle], params.invert, params.flatten_sigma_px)
    return dataclasses.replace(params, invert=invert, flatten_sigma_px=sigma), modality


def masks_of_kept_slices(masks: dict[str, Path], names: list[str], log: logging.Logger) -> dict[str, Path]:
    """The retouch masks whose slice is in the volume; the others (of dropped slices) are logged.

    Parameters
    ----------
    masks : dict
        ``{slice name: mask path}`` (:func:`grindstack.retouch.find_masks` accepts the names of
        dropped slices too: there is nothing to apply those to).
    names : list of str
        Names (stems) of the kept slices.
    log : logging.Logger
    """
    for name in sorted(set(masks) - set(names)):
        log.warning("retouch mask %s: slice %r is not in the volume (dropped by registration?); ignored",
                    masks[name], name)
    kept = set(names)
    return {k: v for k, v in masks.items() if k in kept}


def fill_stack(n_total: int, dropped: Sequence[int], plane: Callable[[int], np.ndarray],
               positions: range | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Each position of the full stack with its plane, a dropped one the mean of its neighbours.

    Parameters
    ----------
    n_total : int
        Positions in the full stack.
    dropped : sequence of int
        The dropped positions (:func:`fill_positions`).
    plane : callable
        ``plane(k)``: the float plane of kept slice ``k``; each is asked for once (the two
        neighbours of a gap are held, nothing more).
    positions : range, optional
        Only these positions (a slab; default all): a dropped one at its edge still takes
        the kept neighbours beyond the edge.

    Yields
    ------
    (int, ndarray)
        The position and its plane.
    """
    cache: dict[int, np.ndarray] = {}
    sources = fill_positions(n_total, dropped)
    for pos, lo, hi in (sources if positions is None else [sources[p] for p in positions]):
        for k in list(cache):
            if k not in (lo, hi):
                del cache[k]
        for k in (lo, hi):
            if k is not None and k not in cache:
                cache[k] = plane(k)
        parts = [cache[k] for k in {lo, hi} if k is not None]
        yield pos, parts[0] if len(parts) == 1 else (parts[0] + parts[1]) / 2


def average_z_blocks(planes: Iterable[tuple[int, np.ndarray]], z_factor: int, dtype: np.dtype,
                     slice_range: list[int] | None = None) -> tuple[list[np.ndarray], int]:
    """Average every ``z_factor`` consecutive planes into one slice of ``dtype`` (rounded, clipped).

    Parameters
    ----------
    planes : iterable of (position, ndarray)
        The full stack's planes in order (:func:`fill_stack`).
    z_factor : int
        Planes (slices) per output slice.
    dtype : numpy dtype
        Integer type of the output.
    slice_range : [first, last], optional
        Positions outside it (a dissection's slices) become background (0) before averaging.

    Returns
    -------
    (list of ndarray, int)
        The output slices and the number of planes left over at the end (a partial block,
        dropped).
    """
    n = [0]

    def counted():
        for item in planes:
            n[0] += 1
            yield item

    out = list(iter_z_blocks(counted(), z_factor, dtype, slice_range))
    return out, n[0] % int(z_factor)


def iter_z_blocks(planes: Iterable[tuple[int, np.ndarray]], z_factor: int, dtype: np.dtype,
                  slice_range: list[int] | None = None) -> Iterator[np.ndarray]:
    """:func:`average_z_blocks` one output slice at a time (the planes of a partial block at
    the end are read, and dropped).

    Parameters
    ----------
    planes : iterable of (position, ndarray)
        The planes in order (:func:`fill_stack`).
    z_factor : int
        Planes (slices) per output slice.
    dtype : numpy dtype
        Integer type of the output.
    slice_range : [first, last], optional
        Positions outside it become background (0) before averaging.
    """
    info = np.iinfo(dtype)
    acc, count = None, 0
    for pos, data in planes:
        if slice_range is not None and not (slice_range[0] <= pos <= slice_range[1]):
            data = np.zeros_like(data)
        acc = data.astype(np.float64) if acc is None else acc + data
        count += 1
        if count == z_factor:
            yield np.clip(np.rint(acc / z_factor), info.min, info.max).astype(dtype)
            acc, count = None, 0


def voxel_size_um(params: VolumeParams, pixel_size_um: float, slice_spacing_um: float) -> tuple[float, float, float]:
    """The output voxel size ``(z, y, x)`` in µm.

    Parameters
    ----------
    params : VolumeParams
        Its ``xy_factor`` and ``z_factor`` (px and slices per voxel).
    pixel_size_um : float
        Pixel size of the registered slices, µm.
    slice_spacing_um : float
        Grinding step, µm.
    """
    xy_factor, z_factor = int(params.xy_factor), int(params.z_factor)
    return (float(slice_spacing_um) * z_factor, float(pixel_size_um) * xy_factor, float(pixel_size_um) * xy_factor)
