"""Registered slices to a calibrated grey volume, and the fossil/matrix threshold.

Pipeline of :func:`build_volume`, one slice at a time (the colour stack is never held)::

    read slice -> grey (one channel or weighted) -> invert (fossil bright)
      -> retouch masks -> optional background flattening (masks re-applied)
      -> dissection ROI -> xy average-down -> fill dropped slices -> dissection slice range
      -> z average-down -> round -> TIFF (Fiji) + NRRD (3D Slicer) + JSON

built slab by slab: :func:`build_volume_slab` makes the slices of one slab of stack positions
``[a, b)`` (a whole number of z blocks; a dropped slice at its edge is filled from kept
neighbours beyond it) into a slab store, :func:`gather_volume` joins the slabs into the
OME-Zarr (:mod:`grindstack.omezarr`, levels averaged down by 2) and streams the TIFF and NRRD
from it; :func:`build_volume` is the two on one slab of the whole stack. No step holds more
than a few slices (the old build's TIFF, NRRD and JSON bytes are kept exactly).

The steps: :func:`check_stack`, :func:`settle_modality` (``auto`` invert and flattening),
:func:`check_dissection`, :func:`masks_of_kept_slices`, then per slice :func:`grey_slice`
(:func:`retouch_slice`, :func:`cut_to_roi`), :func:`fill_stack`, :func:`average_z_blocks`,
:func:`iter_z_blocks`, :func:`voxel_size_um`, :func:`slab_summary` and :func:`summary_of_slabs`.
The threshold (:func:`choose_threshold`, on the OME-Zarr in two passes a few slices at a
time, :func:`volume_stats` and :func:`histogram_and_above`):
:func:`grey_range`, :func:`pick_threshold`, :func:`fossil_mode_excess`, the figures
(:func:`plot_histogram`, :func:`plot_contact_sheet`), :func:`threshold_checks` and
:func:`threshold_record`. The parameters come whole, as :class:`grindstack.params.VolumeParams`
and :class:`grindstack.params.ThresholdParams`.

Units: pixel size and slice spacing in µm; the voxel size of the output is
``(slice_spacing_um * z_factor, pixel_size_um * xy_factor, pixel_size_um * xy_factor)``
(z, y, x) µm. Arrays are ``(z, y, x)``.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import logging
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from skimage import filters

from grindstack.geometry import Rigid, warp_matrix_for_output
from grindstack.imaging import (
    BILINEAR_TARGET_GAIN,
    average_down,
    bilinear_fractions,
    equalise_bilinear_noise,
    flatten_background,
    resolve_modality,
    to_grey,
)
from grindstack.imaging import invert as invert_grey
from grindstack.io import (
    InputError,
    atomic_path,
    fill_positions,
    read_image,
    read_volume_display,
    read_volume_tiff,
    write_json,
)
from grindstack.omezarr import (
    open_level,
    open_volume,
    read_slab,
    slab_writer,
    stacked_shape,
    stream_nrrd,
    stream_tiff,
    volume_display,
    write_ome_zarr,
    z_blocks,
)
from grindstack.params import ThresholdParams, VolumeParams
from grindstack.qc import check, clear_failure_evidence, gate
from grindstack.retouch import KeyMasks, apply_mask, find_masks
from grindstack.segment import probability_planes

_LOG = logging.getLogger("grindstack.volume")


# ----------------------------------------------------------------------------- dissection


def dissection_slice_range(name: str, slices, n_total: int) -> list[int] | None:
    """The ``[first, last]`` stack positions of a dissection, checked against the stack.

    Parameters
    ----------
    name : str
        The dissection's name (for the message).
    slices : [first, last] or None
        0-based stack positions, both included; None: the whole stack.
    n_total : int
        Positions in the full stack (kept and dropped slices).

    Raises
    ------
    InputError
        Not two integers, or not ``0 <= first <= last < n_total``.
    """
    if slices is None:
        return None
    try:
        first, last = (int(v) for v in slices)
    except (TypeError, ValueError):
        raise InputError(f"dissection {name!r}: slices must be [first, last], not {slices!r}") from None
    if not (0 <= first <= last < n_total):
        raise InputError(
            f"dissection {name!r}: slices [{first}, {last}] lie outside the stack, which has "
            f"{n_total} slices (positions 0..{n_total - 1}, first <= last)"
        )
    return [first, last]


def dissection_roi_px(name: str, roi, hw: tuple[int, int]) -> list[int] | None:
    """The ``[x0, y0, x1, y1)`` box (px of the registered slices) of a dissection, checked.

    Parameters
    ----------
    name : str
        The dissection's name (for the message).
    roi : [x0, y0, x1, y1] or None
        The box in px, x1 and y1 exclusive; None: no box.
    hw : (int, int)
        Height and width of the registered slices, px.

    Raises
    ------
    InputError
        Not four integers, an empty box or one reaching outside the slices.
    """
    if roi is None:
        return None
    h, w = hw
    try:
        x0, y0, x1, y1 = (int(v) for v in roi)
    except (TypeError, ValueError):
        raise InputError(f"dissection {name!r}: roi must be [x0, y0, x1, y1], not {roi!r}") from None
    if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
        raise InputError(
            f"dissection {name!r}: roi [x0, y0, x1, y1] = [{x0}, {y0}, {x1}, {y1}] lies (partly) outside "
            f"the registered slices, which are {w}x{h} px (x in 0..{w}, y in 0..{h}, x1/y1 exclusive, "
            "x0 < x1, y0 < y1)"
        )
    return [x0, y0, x1, y1]


def check_dissection(dissection: dict, n_total: int, hw: tuple[int, int]) -> dict:
    """A dissection of the sheet, checked against the stack it cuts.

    Parameters
    ----------
    dissection : dict
        ``{"name", "mask_dir", "slices", "roi", "roi_mode"}``, optionally ``"interpolate"``
        (see :func:`build_volume`).
    n_total : int
        Positions in the full stack (kept and dropped slices).
    hw : (int, int)
        Height and width of the registered slices, px.

    Returns
    -------
    dict
        ``{"name", "mask_dir", "interpolate", "slices", "roi", "roi_mode"}``: slices ``[first, last]`` or None
        (:func:`dissection_slice_range`), roi ``[x0, y0, x1, y1]`` px or None
        (:func:`dissection_roi_px`), roi_mode ``keep`` (the default) or ``remove``.
    """
    name = dissection.get("name", "?")
    roi_mode = dissection.get("roi_mode") or "keep"
    if roi_mode not in ("keep", "remove"):
        raise InputError(f"dissection {name!r}: roi_mode must be 'keep' or 'remove', not {roi_mode!r}")
    if dissection.get("mask_dir") and not Path(dissection["mask_dir"]).is_dir():
        raise InputError(f"dissection {name!r}: mask_dir {str(dissection['mask_dir'])!r} is not a folder (the "
                         "dissection would equal the whole specimen); create it with the masks or fix the path")
    return {"name": name, "mask_dir": dissection.get("mask_dir"), "interpolate": bool(dissection.get("interpolate")),
            "slices": dissection_slice_range(name, dissection.get("slices"), n_total),
            "roi": dissection_roi_px(name, dissection.get("roi"), hw), "roi_mode": roi_mode}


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


# ----------------------------------------------------------------------------- one slice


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


def _as_dtype(values: np.ndarray, dtype) -> np.ndarray:
    """``values`` rounded and clipped into an integer ``dtype``'s range (float dtypes: cast)."""
    dtype = np.dtype(dtype)
    if dtype.kind in "ui":
        info = np.iinfo(dtype)
        return np.clip(np.rint(values), info.min, info.max).astype(dtype)
    return values.astype(dtype)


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
    resampled : (ndarray, ndarray), optional
        The sub-pixel parts ``(fx, fy)`` of the slice's registration warp
        (:func:`grindstack.imaging.bilinear_fractions`): the slice is brought to the noise gain
        of a half-pixel warp (:func:`grindstack.imaging.equalise_bilinear_noise`).

    Returns
    -------
    ndarray (y // xy_factor, x // xy_factor), float32
    """
    grey = to_grey(image, params.channel)
    if params.invert:
        grey = invert_grey(grey)
    if resampled is not None:  # back to the slice's own dtype: the steps below clip as they did
        grey = _as_dtype(equalise_bilinear_noise(grey, *resampled), grey.dtype)
    grey = retouch_slice(grey, layers, fossil_level)
    if params.flatten_sigma_px and params.flatten_sigma_px > 0:
        grey = flatten_background(grey, params.flatten_sigma_px)
        grey = retouch_slice(grey, layers, fossil_level)
    if dissection is not None:
        grey = cut_to_roi(grey, dissection["roi"], dissection["roi_mode"])
    return average_down(grey, int(params.xy_factor)).astype(np.float32)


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


# ----------------------------------------------------------------------------- pipeline


@dataclasses.dataclass
class _KeptSlices:
    """The kept slices and what each gets on its way into the volume (one build's state)."""

    paths: list[Path]
    first: np.ndarray
    params: VolumeParams  # settled
    sources: tuple[dict[str, Path], dict[str, Path]]  # whole-specimen and dissection masks
    fossil_level: int
    dissection: dict | None
    log: logging.Logger
    keys: tuple[KeyMasks, KeyMasks]  # the sources as key slices (interpolated between where asked)
    counts: dict[str, int] = dataclasses.field(default_factory=lambda: {"erase": 0, "brighten": 0})
    counted: set[int] | None = None  # kept slices whose masked pixels are counted (a slab's own); None: all
    warps: list[np.ndarray] | None = None  # per kept slice its warp's inverse map (resampling noise equalised)
    interpolated: int = 0  # (counted) slices that got an interpolated mask
    probability: Callable[[int], np.ndarray] | None = None  # segment.method trained: kept index -> 0..255 plane
    uncertain: dict[str, int] = dataclasses.field(default_factory=dict)  # slice -> pixels near probability 0.5


def _read_kept_slice(kept: _KeptSlices, i: int) -> np.ndarray:
    p, first = kept.paths[i], kept.first
    img = first if i == 0 else read_image(p)
    if img.shape[:2] != first.shape[:2] or img.dtype != first.dtype:
        h, w = first.shape[:2]
        raise InputError(
            f"{p}: is {img.shape[1]}x{img.shape[0]} {img.dtype} but {kept.paths[0].name} is "
            f"{w}x{h} {first.dtype}; all registered slices must have one size and bit depth"
        )
    return img


def _mask_layers(kept: _KeptSlices, i: int) -> list[tuple[np.ndarray, np.ndarray]]:
    layers, name = [], kept.paths[i].stem
    count = kept.counted is None or i in kept.counted
    any_interpolated = False
    for source, keys in zip(kept.sources, kept.keys, strict=True):
        layer = keys.layer(name)
        if layer is None:
            continue
        erase, brighten, interpolated = layer
        layers.append((erase, brighten))
        if count:
            kept.counts["erase"] += int(erase.sum())
            kept.counts["brighten"] += int(brighten.sum())
        any_interpolated |= bool(interpolated)
        if interpolated:
            kept.log.info("slice %s: mask interpolated between key masks %s and %s: erase %d px, brighten %d px",
                          name, *(source[k] for k in keys.interval(name)), erase.sum(), brighten.sum())
        else:
            kept.log.info("mask %s: erase %d px, brighten %d px", source[name], erase.sum(), brighten.sum())
    if count and any_interpolated:  # a slice, once, whichever of its sources were interpolated
        kept.interpolated += 1
    return layers


def _kept_plane(kept: _KeptSlices, i: int) -> np.ndarray:
    if kept.probability is not None:
        return _probability_plane(kept, i)
    img = _read_kept_slice(kept, i)
    layers = _mask_layers(kept, i)
    resampled = bilinear_fractions(kept.warps[i], img.shape[:2]) if kept.warps is not None else None
    return grey_slice(img, kept.params, layers, kept.fossil_level, kept.dissection, resampled)


def resampling_maps(transforms_tsv: Path, crop_json: Path) -> list[np.ndarray] | None:
    """Per kept slice of ``transforms_tsv`` (in order) the inverse map of its registration warp
    into the crop of ``crop_json`` (:func:`grindstack.geometry.warp_matrix_for_output`, about
    the photo's centre), or None when no kept slice was resampled off the pixel grid (every
    transform an integral shift: ``register.method: none``): nothing to equalise."""
    crop = json.loads(Path(crop_json).read_text(encoding="utf-8"))
    if "photo_width" not in crop:
        raise InputError(f"{crop_json}: has no photo_width/photo_height (made by an older registration); "
                         "rerun the register rule for this specimen")
    centre = ((crop["photo_width"] - 1) / 2.0, (crop["photo_height"] - 1) / 2.0)
    with open(transforms_tsv, encoding="utf-8", newline="") as fh:
        rows = [r for r in csv.DictReader(fh, delimiter="\t") if str(r.get("dropped", "0")).strip().lower() not in ("1", "true")]
    rigid = [Rigid(float(r["angle_deg"]), float(r["dx_px"]), float(r["dy_px"]), centre) for r in rows]
    maps = [warp_matrix_for_output(t, int(crop["x0"]), int(crop["y0"])) for t in rigid]
    on_grid = all(abs(t.angle_deg) < 1e-9 and float(t.dx_px).is_integer() and float(t.dy_px).is_integer()
                  for t in rigid)
    return None if on_grid else maps


def _resampling_record(kept: _KeptSlices) -> dict:
    """What the volume did about the resampling's low-pass (its JSON's ``resampling``)."""
    if kept.warps is None:
        return {"equalised": False, "reason": "no registration warps off the pixel grid"
                if kept.params.equalise_resampling else "volume.equalise_resampling: false"}
    return {"equalised": True, "target_noise_gain_per_axis": BILINEAR_TARGET_GAIN,
            "filter": "symmetric 3-tap [a, 1-2a, a] per pixel and axis from the warp's sub-pixel offset"}


def _probability_plane(kept: _KeptSlices, i: int) -> np.ndarray:
    """A trained specimen's plane: the fossil probability (0..255) of the kept slice, the
    painted pixels forced (red 0, green 255), the dissection's ROI, the xy average-down."""
    prob = kept.probability(i)
    if kept.counted is None or i in kept.counted:
        kept.uncertain[kept.paths[i].stem] = int(np.count_nonzero(np.abs(prob - 127.5) < 0.15 * 255))
    prob = retouch_slice(prob, _mask_layers(kept, i), 255)
    if kept.dissection is not None:
        prob = cut_to_roi(prob, kept.dissection["roi"], kept.dissection["roi_mode"])
    return average_down(prob, int(kept.params.xy_factor)).astype(np.float32)


def _gather_masks(masks: dict[str, Path] | None, dissection: dict | None, names: list[str], n_total: int,
                  hw: tuple[int, int], log: logging.Logger) -> tuple[dict | None, dict, dict]:
    diss, diss_masks = None, {}
    if dissection:
        diss = check_dissection(dissection, n_total, hw)
        if dissection.get("masks") is not None:
            diss_masks = dict(dissection["masks"])
        elif diss["mask_dir"]:
            diss_masks = find_masks(Path(diss["mask_dir"]), names, hw, log=log)
    return diss, masks_of_kept_slices(dict(masks or {}), names, log), masks_of_kept_slices(diss_masks, names, log)


def _prepare(slice_paths: list[Path], params: VolumeParams, dropped_positions: Sequence[int], masks, dissection,
             fossil_level, log: logging.Logger, interpolate: bool = False) -> tuple[_KeptSlices, list[int], int, str]:
    """The build's state from the whole stack (every slab job settles the same modality from the
    same first and middle slices)."""
    dropped, n_total = check_stack(len(slice_paths), dropped_positions, params)
    first = read_image(slice_paths[0])
    settled, modality = settle_modality(slice_paths, first, params)
    log.info("volume of %s: %s", "a grey (tomographic) stack" if modality == "grey" else "colour photographs",
             f"invert {settled.invert}, background flattening sigma {settled.flatten_sigma_px:g} px")
    names = [p.stem for p in slice_paths]
    hw = first.shape[:2]
    diss, masks, diss_masks = _gather_masks(masks, dissection, names, n_total, hw, log)
    fossil = np.iinfo(first.dtype).max if fossil_level is None else int(fossil_level)
    gone = set(dropped)
    where = dict(zip(names, (q for q in range(n_total) if q not in gone), strict=False))  # stack positions
    keys = (KeyMasks(masks, where, hw, interpolate=interpolate, log=log),
            KeyMasks(diss_masks, where, hw, interpolate=bool(diss and diss["interpolate"]), log=log))
    kept = _KeptSlices(slice_paths, first, settled, (masks, diss_masks), fossil, diss, log, keys)
    return kept, dropped, n_total, modality


def slab_range(positions, n_total: int, z_factor: int) -> range:
    """The stack positions ``[a, b)`` of a slab, checked: inside the stack, starting on a z
    block and a whole number of z blocks long except at the end of the stack.

    Parameters
    ----------
    positions : (int, int or None) or range or None
        ``[a, b)`` (``b`` None: to the end of the stack); None: the whole stack.
    n_total : int
        Positions in the full stack.
    z_factor : int
        Slices per z block of the volume.
    """
    if positions is None:
        return range(0, n_total)
    a, b = (positions.start, positions.stop) if isinstance(positions, range) else positions
    a, b = int(a), (n_total if b is None else int(b))  # b None: to the end of the stack
    if not (0 <= a < b <= n_total) or a % z_factor or ((b - a) % z_factor and b != n_total):
        raise InputError(f"volume slab positions [{a}, {b}) do not fit a stack of {n_total} positions in z blocks "
                         f"of {z_factor} (0 <= a < b <= {n_total}, a and b - a multiples of {z_factor} except at "
                         "the end); the slab size (scale.slab_slices) must be a multiple of volume.z_factor")
    return range(a, b)


def slab_summary(kept: _KeptSlices, own: range, kept_positions: list[int], modality: str, dropped: list[int],
                 spacing_um: tuple[float, float, float]) -> dict:
    """A slab store's attrs: its positions, the volume's settings (the same in every slab) and
    its own share of the masks (those of the kept slices at its positions; a neighbour read to
    fill a dropped slice at its edge counts in its own slab).

    Parameters
    ----------
    kept : _KeptSlices
        The build's state (its ``counts`` are the slab's own).
    own : range
        The slab's positions.
    kept_positions : list of int
        The stack position of each kept slice.
    modality : str
        ``colour`` or ``grey``.
    dropped : list of int
        The whole stack's dropped positions.
    spacing_um : tuple of 3 float
        The volume's voxel size, µm.
    """
    p, diss = kept.params, kept.dissection
    names = {kept.paths[i].stem for i, pos in enumerate(kept_positions) if pos in own}
    n_own = [sum(1 for name in source if name in names) for source in kept.sources]
    return {
        "positions": [own.start, own.stop], "spacing_um_zyx": list(spacing_um),
        "settings": {"channel": p.channel if isinstance(p.channel, str) else [float(v) for v in p.channel],
                     "invert": bool(p.invert), "modality": modality, "xy_factor": int(p.xy_factor),
                     "z_factor": int(p.z_factor), "flatten_sigma_px": float(p.flatten_sigma_px or 0),
                     "n_slices_in": len(kept.paths), "dropped_positions": dropped,
                     "resampling": _resampling_record(kept), "interpolate": kept.keys[0].interpolate},
        "n_masks": n_own[0] + n_own[1], "n_dissection_masks": n_own[1], "masked_pixels": dict(kept.counts),
        "n_interpolated": kept.interpolated,
        "segment": "threshold" if kept.probability is None else "trained", "uncertain_pixels": dict(kept.uncertain),
        "dissection": None if diss is None else {
            "name": diss["name"], "mask_dir": str(diss["mask_dir"]) if diss["mask_dir"] else None,
            "interpolate": diss["interpolate"], "slices": diss["slices"], "roi": diss["roi"],
            "roi_mode": diss["roi_mode"]},
    }


def _write_slab_planes(out_store: Path, slices: Iterator[np.ndarray], shape: tuple[int, int, int], dtype,
                       summary: Callable[[], dict]) -> dict:
    """Write the slab's slices a chunk at a time; its attrs: ``summary()`` (made once the slices
    are read) with the grey range and the count of planes left over."""
    lo, hi = None, None
    with slab_writer(out_store, shape, dtype) as arr:
        z, run = 0, []
        for sl in slices:
            lo = int(sl.min()) if lo is None else min(lo, int(sl.min()))
            hi = int(sl.max()) if hi is None else max(hi, int(sl.max()))
            run.append(sl)
            if len(run) == arr.chunks[0]:
                arr[z:z + len(run)] = np.stack(run)
                z, run = z + len(run), []
        if run:
            arr[z:z + len(run)] = np.stack(run)
        attrs = dict(summary(), grey_range=None if lo is None else [lo, hi])
        arr.attrs.update(attrs)
    return attrs


def build_volume_slab(slice_paths: list[Path], positions, out_store: Path, params: VolumeParams, *,
                      pixel_size_um: float, slice_spacing_um: float, dropped_positions: Sequence[int] = (),
                      masks: dict[str, Path] | None = None, dissection: dict | None = None,
                      fossil_level: int | None = None, log: logging.Logger | None = None,
                      warps: Sequence[np.ndarray] | None = None, interpolate: bool = False,
                      model: Sequence[Path] = (), threads: int = 1) -> dict:
    """The slices of one slab of the volume, to a slab store (:func:`grindstack.omezarr.write_slab`).

    The planes of the stack positions ``[a, b)`` go through :func:`build_volume`'s steps (grey,
    invert, masks, flattening, dissection, xy average-down, dropped positions filled from their
    kept neighbours, read beyond the slab's edge where needed, z average-down) and are written
    with :func:`slab_summary` and the slab's grey range as attrs. :func:`gather_volume` joins
    the slabs.

    Parameters
    ----------
    slice_paths : list of Path
        All kept registered slices of the stack (not only the slab's), in stack order.
    positions : (int, int), range or None
        The slab's positions ``[a, b)`` (:func:`slab_range`); None: the whole stack.
    out_store : Path
        The slab's ``.zarr`` folder (written atomically).
    params, pixel_size_um, slice_spacing_um, dropped_positions, masks, dissection, fossil_level, log, warps, interpolate :
        As for :func:`build_volume` (the whole stack's: every slab job passes the same; ``masks``
        and the dissection's ``masks`` may be only the slab's own, with the nearest key masks
        on each side where interpolating).
    model : (Path, Path), optional
        ``segment.method: trained``: the ``segment_train`` model and record; each plane is
        then the fossil probability (0..255, :func:`grindstack.segment.probability_planes`)
        instead of the grey (channel, inversion and flattening do not apply; the masks still
        force their pixels, to 0 and 255; ``fossil_level`` is 255). The attrs count each
        slice's pixels near probability 0.5 (``uncertain_pixels``: the slices to paint next).
    threads : int
        The prediction's threads (trained only).

    Returns
    -------
    dict
        The slab's attrs.
    """
    log = log or _LOG
    slice_paths = [Path(p) for p in slice_paths]
    kept, dropped, n_total, modality = _prepare(slice_paths, params, dropped_positions, masks, dissection,
                                                255 if model else fossil_level, log, interpolate)
    kept.warps = _checked_warps(warps, params, len(slice_paths))
    if model:
        kept.probability = probability_planes(slice_paths, model, threads=threads)
    z_factor, xy = int(params.z_factor), int(params.xy_factor)
    own = slab_range(positions, n_total, z_factor)
    kept_positions = [q for q in range(n_total) if q not in set(dropped)]
    kept.counted = {i for i, q in enumerate(kept_positions) if q in own}
    planes = fill_stack(n_total, dropped, functools.partial(_kept_plane, kept), positions=own)
    slices = iter_z_blocks(planes, z_factor, kept.first.dtype, kept.dissection["slices"] if kept.dissection else None)
    h, w = kept.first.shape[:2]
    spacing = voxel_size_um(params, pixel_size_um, slice_spacing_um)
    attrs = _write_slab_planes(Path(out_store), slices, (len(own) // z_factor, h // xy, w // xy), kept.first.dtype,
                               lambda: slab_summary(kept, own, kept_positions, modality, dropped, spacing))
    log.info("volume slab %s: positions [%d, %d), %d slices", out_store, own.start, own.stop, len(own) // z_factor)
    return attrs


def _checked_warps(warps, params: VolumeParams, n_kept: int) -> list[np.ndarray] | None:
    """The warps' inverse maps to equalise the resampling noise with (None: off, or none given)."""
    if warps is None or not params.equalise_resampling:
        return None
    if len(warps) != n_kept:
        raise InputError(f"{len(warps)} registration warps for {n_kept} kept slices: the transforms table does not "
                         "match the registered slices; rerun the register rule for this specimen")
    return [np.asarray(m, float) for m in warps]


def _check_slabs(attrs: list[dict], stores: list[Path]) -> None:
    """The slabs cover the stack once, in order, and were made with one set of settings."""
    end = 0
    for a, store in zip(attrs, stores, strict=True):
        same = all(a[k] == attrs[0][k] for k in ("settings", "spacing_um_zyx", "dissection"))
        if a["positions"][0] != end or not same:
            raise InputError(f"{store}: slab at positions {a['positions']} does not follow the slab ending at {end} "
                             "with the same settings; rebuild the volume slabs (snakemake --forcerun volume_slab)")
        end = a["positions"][1]
    n_total = attrs[0]["settings"]["n_slices_in"] + len(attrs[0]["settings"]["dropped_positions"])
    if end != n_total:
        raise InputError(f"the volume slabs {stores[0]} .. {stores[-1]} end at position {end}, the stack has "
                         f"{n_total}; rebuild them (snakemake --forcerun volume_slab)")


def summary_of_slabs(attrs: list[dict], shape: Sequence[int], dtype) -> dict:
    """The volume's JSON summary from its slabs' attrs (shape, voxel size in µm, grey range,
    settings, masks, dissection).

    Parameters
    ----------
    attrs : list of dict
        The slabs' attrs (:func:`slab_summary`), in stack order.
    shape : (int, int, int)
        The volume's shape.
    dtype : numpy dtype
        Its type.
    """
    ranges = [a["grey_range"] for a in attrs if a["grey_range"] is not None]
    counts = {k: sum(a["masked_pixels"][k] for a in attrs) for k in ("erase", "brighten")}
    diss = attrs[0]["dissection"]
    if diss is not None:
        diss = {"name": diss["name"], "mask_dir": diss["mask_dir"], "interpolate": diss.get("interpolate", False),
                "n_masks": sum(a["n_dissection_masks"] for a in attrs),
                "slices": diss["slices"], "roi": diss["roi"], "roi_mode": diss["roi_mode"]}
    return {"shape_zyx": [int(v) for v in shape], "spacing_um_zyx": list(attrs[0]["spacing_um_zyx"]),
            "dtype": str(np.dtype(dtype)), "grey_range": [min(r[0] for r in ranges), max(r[1] for r in ranges)],
            **attrs[0]["settings"], "n_masks": sum(a["n_masks"] for a in attrs), "masked_pixels": counts,
            "n_interpolated": sum(a.get("n_interpolated", 0) for a in attrs),
            "segment": attrs[0].get("segment", "threshold"),
            "uncertain_pixels": {k: v for a in attrs for k, v in a.get("uncertain_pixels", {}).items()},
            "dissection": diss}


def gather_volume(slab_stores: Sequence[Path], out_zarr: Path | None, out_tif: Path, out_nrrd: Path, out_json: Path,
                  *, log: logging.Logger | None = None) -> dict:
    """Join a volume's slabs: the OME-Zarr, the TIFF and NRRD streamed from it, the JSON summary.

    Parameters
    ----------
    slab_stores : sequence of Path
        The slab stores of :func:`build_volume_slab`, covering the stack (any order).
    out_zarr : Path or None
        The ``<recon>.ome.zarr`` folder (:func:`grindstack.omezarr.write_ome_zarr`); None:
        none (the exports are streamed from the slabs).
    out_tif, out_nrrd, out_json : Path
        As for :func:`build_volume`; the JSON (:func:`summary_of_slabs`) names the OME-Zarr
        (``ome_zarr``) and its ``levels`` when there is one.
    log : logging.Logger, optional

    Returns
    -------
    dict
        The summary.
    """
    log = log or _LOG
    slabs = sorted(((*read_slab(Path(p)), Path(p)) for p in slab_stores), key=lambda s: s[1]["positions"][0])
    if not slabs:
        raise InputError("gather_volume: no volume slabs")
    arrays, attrs, stores = (list(v) for v in zip(*slabs, strict=True))
    _check_slabs(attrs, stores)
    shape, dtype = stacked_shape(arrays)
    summary = summary_of_slabs(attrs, shape, dtype)
    spacing = tuple(summary["spacing_um_zyx"])
    source, levels = arrays, None
    if out_zarr is not None:
        levels = write_ome_zarr(Path(out_zarr), arrays, spacing)
        source = open_level(Path(out_zarr), 0)
    stream_tiff(source, Path(out_tif), spacing)
    stream_nrrd(source, Path(out_nrrd), spacing)
    if levels is not None:
        summary.update(ome_zarr=str(out_zarr), levels=levels)
    write_json(out_json, summary)
    left = (attrs[-1]["positions"][1] - attrs[-1]["positions"][0]) % summary["z_factor"]
    if left:
        log.info("volume: the last %d stack position(s) do not fill a z block of %d and are dropped", left,
                 summary["z_factor"])
    log.info("volume %s: shape %s, voxel %.3g x %.3g x %.3g um (z, y, x), %d masks, %d dropped slices filled",
             out_tif, tuple(shape), *spacing, summary["n_masks"], len(summary["dropped_positions"]))
    return summary


def build_volume(slice_paths: list[Path], out_tif: Path, out_nrrd: Path, out_json: Path, params: VolumeParams, *,
                 pixel_size_um: float, slice_spacing_um: float, dropped_positions: Sequence[int] = (),
                 masks: dict[str, Path] | None = None, dissection: dict | None = None,
                 fossil_level: int | None = None, log: logging.Logger | None = None,
                 out_zarr: Path | None = None, warps: Sequence[np.ndarray] | None = None,
                 interpolate: bool = False) -> None:
    """Build the calibrated grey volume of a specimen (or of one of its dissections).

    One slab (:func:`build_volume_slab`) of the whole stack in a temporary store beside
    ``out_tif``, gathered by :func:`gather_volume`.

    Parameters
    ----------
    slice_paths : list of Path
        Registered, cropped slices (all one size and dtype) in stack order; the slices
        that registration kept.
    out_tif, out_nrrd, out_json : Path
        Outputs: ImageJ TIFF (Fiji opens it calibrated in µm), NRRD (3D Slicer, mm) and a
        JSON summary (:func:`summary_of_slabs`).
    params : VolumeParams
        Channel, invert, xy/z average-down factors and background flattening (``auto``
        settled by :func:`settle_modality`).
    pixel_size_um, slice_spacing_um : float
        Input pixel size and grinding step, µm.
    dropped_positions : sequence of int
        0-based positions, in the full stack, of slices registration dropped. The full
        stack has ``len(slice_paths) + len(dropped_positions)`` positions; each dropped one
        is filled with the mean of its nearest kept neighbours so the z spacing stays true.
    masks : dict, optional
        ``{slice name: mask path}`` from :func:`grindstack.retouch.find_masks`.
    dissection : dict, optional
        ``{"name", "mask_dir", "slices": [first, last] or None, "roi": [x0, y0, x1, y1] or
        None, "roi_mode": "keep"|"remove"}``, optionally ``"masks"`` (``{slice name: path}``
        already found; else they are found in ``mask_dir``) and ``"interpolate"`` (its masks
        are key slices, as ``interpolate`` makes the specimen's). Its masks are applied on top of
        ``masks``; voxels outside the slice range and outside (keep) / inside (remove) the
        ROI become background. The volume keeps the whole specimen's shape and spacing.
    fossil_level : int, optional
        Grey level of brightened mask pixels (default the dtype maximum).
    log : logging.Logger, optional
    out_zarr : Path, optional
        Also the OME-Zarr volume (``<recon>.ome.zarr``); default none.
    warps : sequence of ndarray, optional
        Per kept slice its warp's inverse map (:func:`resampling_maps`): with
        ``params.equalise_resampling`` each slice gets the noise gain of a half-pixel warp.
    interpolate : bool
        ``masks`` are key slices, interpolated between (:class:`grindstack.retouch.KeyMasks`).
    """
    parent = Path(out_tif).parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{Path(out_tif).stem}.slab.", dir=parent))
    try:
        store = tmp / "whole.zarr"
        build_volume_slab(slice_paths, None, store, params, pixel_size_um=pixel_size_um,
                          slice_spacing_um=slice_spacing_um, dropped_positions=dropped_positions, masks=masks,
                          dissection=dissection, fossil_level=fossil_level, log=log, warps=warps,
                          interpolate=interpolate)
        gather_volume([store], out_zarr, out_tif, out_nrrd, out_json, log=log)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ----------------------------------------------------------------------------- threshold


def auto_threshold(values: np.ndarray, method: str = "yen") -> float:
    """Automatic fossil/matrix threshold of grey values (``yen`` | ``otsu`` | ``li`` |
    ``triangle``), computed by scikit-image. Foreground (fossil) is ``value > threshold``.

    Yen's maximum-entropy threshold is the default: a fossil is usually a small fraction
    of the block, and Otsu then tends to split the matrix's own light and dark patches
    (measured on the simulator: Dice with the true fossil 0.72-0.86 for Yen, 0.11-0.67
    for Otsu).

    Parameters
    ----------
    values : ndarray
        Grey values (any shape; uint8 ones are binned by whole grey levels).
    method : str
        ``yen``, ``otsu``, ``li`` or ``triangle``.

    Returns
    -------
    float
        The threshold (grey level); the value itself for a constant input.
    """
    funcs = {
        "yen": filters.threshold_yen,
        "otsu": filters.threshold_otsu,
        "li": filters.threshold_li,
        "triangle": filters.threshold_triangle,
    }
    if method not in funcs:
        raise InputError(f"threshold.method {method!r} is not one of {', '.join(funcs)}")
    v = np.asarray(values).ravel()
    if v.min() == v.max():
        return float(v.min())
    kwargs = {"nbins": 256} if method in ("yen", "otsu", "triangle") and v.dtype == np.uint8 else {}
    return float(funcs[method](v, **kwargs))


FRACTION_ABOVE_MAX = 0.50  # above this share of voxels: an error unless the histogram shows a fossil mode
FRACTION_ABOVE_ALWAYS = 0.85  # ... and above this always an error (the surface would be the block)
FRACTION_ABOVE_MIN = 1e-5  # below this share (0.001 %) an error: nothing would be meshed
MODE_EXCESS = 3.0  # a fossil mode: at least this many times the voxels the main mode's own tail explains


def fossil_mode_excess(values: np.ndarray, threshold: float, bins: int = 256) -> float:
    """How clearly the histogram has a mode of its own on the far side of ``threshold``.

    The main mode is the histogram's highest peak. Its flank between the peak and the
    threshold is fitted (log counts, a parabola: exact for a Gaussian mode, a straight line
    when the flank is not concave) and extrapolated past the threshold; the voxels found
    there (in bins holding at least 20 voxels and 0.01 % of them) are divided by the number
    that extrapolation predicts, and the largest ratio is returned. A unimodal histogram
    split in its tail gives about 1; a fossil (or matrix) mode of its own gives much more.

    Parameters
    ----------
    values : ndarray
        Grey values (sampled voxels).
    threshold : float
        The threshold (grey level).
    bins : int
        Histogram bins over the values' range.
    """
    v = np.asarray(values, np.float64).ravel()
    lo, hi = float(v.min()), float(v.max())
    if hi <= lo:
        return 1.0
    counts, edges = np.histogram(v, bins=bins, range=(lo, hi))
    centres = 0.5 * (edges[:-1] + edges[1:])
    k = int(np.argmax(counts))
    up = centres[k] <= threshold  # the far side lies above the threshold
    flank = (centres >= centres[k]) & (centres <= threshold) if up else (centres <= centres[k]) & (centres > threshold)
    far = centres > threshold if up else centres <= threshold
    sel = flank & (counts > 0)
    at_t = counts[min(bins - 1, int(np.searchsorted(edges, threshold, side="right")) - 1)]
    if sel.sum() < 4 or at_t > 0.5 * counts[k]:
        return 1.0  # the threshold cuts through the main mode itself
    x, y, w = centres[sel], np.log(counts[sel]), np.sqrt(counts[sel])
    coef = np.polyfit(x, y, 2, w=w)
    if coef[0] >= 0:  # not concave: a straight line through the outer half of the flank
        xs = np.sort(x)
        outer = (x >= xs[len(xs) // 2]) if up else (x <= xs[(len(xs) - 1) // 2])
        coef = np.r_[0.0, np.polyfit(x[outer], y[outer], 1, w=w[outer])]
    if (up and coef[0] == 0 and coef[1] >= 0) or (not up and coef[0] == 0 and coef[1] <= 0):
        return 1.0  # a flank that does not fall: no separate mode can be told apart
    pred = np.exp(np.clip(np.polyval(coef, centres[far]), None, np.log(counts[k] + 1.0)))
    obs = counts[far].astype(float)
    solid = obs >= max(20.0, 1e-4 * v.size)  # bins with enough voxels to tell a mode from noise
    if not solid.any():
        return 1.0
    return float(np.max(obs[solid] / (pred[solid] + 1.0)))


def threshold_checks(fraction_above: float, excess: float, *, threshold: float, figures: dict[str, str],
                     automatic: bool = True) -> list:
    """The threshold gates (see :mod:`grindstack.qc`): the share of voxels above the
    threshold and whether the histogram shows a fossil mode.

    Parameters
    ----------
    fraction_above : float
        Share (0..1) of the volume's voxels above the threshold.
    excess : float
        :func:`fossil_mode_excess` of the volume at the threshold.
    threshold : float
        The threshold (grey level).
    figures : dict
        ``histogram`` and ``contact_sheet``: the figures to name.
    automatic : bool
        The threshold was chosen automatically (the fossil-mode check is made only then: an
        explicit threshold is the user's choice, e.g. a bone level in a CT).
    """
    look = f"{figures.get('histogram')} and {figures.get('contact_sheet')}"
    fix_high = ("the surface would be most of the block: try another volume channel (sheet column channel, "
                "e.g. green or luminance), invert (sheet column invert: true if the fossil is dark, false for CT), "
                "background flattening (sheet column flatten_sigma_px: larger than the fossil, or 0 = off) or an "
                "explicit threshold (sheet column threshold)")
    pct = 100 * fraction_above
    bimodal = excess >= MODE_EXCESS
    high = fraction_above > FRACTION_ABOVE_ALWAYS or (fraction_above > FRACTION_ABOVE_MAX and not bimodal)
    out = [check("threshold", "fraction_above", round(pct, 4),
                 f"{100 * FRACTION_ABOVE_MIN:g} % .. {100 * FRACTION_ABOVE_MAX:.0f} % of voxels", unit="%",
                 bad=high or fraction_above > FRACTION_ABOVE_MAX or fraction_above < FRACTION_ABOVE_MIN,
                 level="error" if high or fraction_above < FRACTION_ABOVE_MIN else "warning",
                 message=f"{pct:.3g} % of the voxels lie above the threshold {threshold:.4g}"
                 + (" (the histogram shows two modes: a fossil filling most of the block?)"
                    if fraction_above > FRACTION_ABOVE_MAX and not high else ""),
                 fix=fix_high if fraction_above > FRACTION_ABOVE_MAX else
                 "almost nothing would be meshed: lower the threshold (sheet column threshold) or check the "
                 "channel and invert", figure=look)]
    out.append(check("threshold", "fossil_mode", round(float(excess), 2),
                     f">= {MODE_EXCESS:g} x the main mode's tail", unit="x", bad=automatic and not bimodal,
                     level="warning",
                     message=f"the histogram has no separate fossil mode (the voxels beyond the threshold are "
                             f"{excess:.2g} x what the main mode's own tail explains)",
                     fix="the threshold may cut matrix noise: check the contact sheet; try another channel, "
                         "invert or flattening, or give the threshold explicitly", figure=look))
    return out


def _sample_voxels(vol: np.ndarray, max_voxels: int = 2_000_000) -> np.ndarray:
    flat = vol.reshape(-1)
    if flat.size <= max_voxels:
        return flat
    step = int(np.ceil(flat.size / max_voxels))
    return flat[::step]


@dataclasses.dataclass
class VolumeStats:
    """What the threshold needs of a volume, from one pass over it a few slices at a time
    (:func:`volume_stats`): its grey range, the voxels the automatic method sees (every
    voxel up to 2 million, else every ``step``-th in memory order, exactly as
    ``vol.reshape(-1)[::step]``), and the range of the histogram's sample (up to 20 million)."""

    size: int
    grey_range: tuple[int, int] | tuple[float, float]
    sample: np.ndarray
    hist_step: int
    hist_range: tuple[float, float]


def _sample_step(size: int, max_voxels: int) -> int:
    return 1 if size <= max_voxels else int(np.ceil(size / max_voxels))


def _strided(block: np.ndarray, offset: int, step: int) -> np.ndarray:
    """The voxels of ``block`` (starting at flat index ``offset``) whose flat index is a multiple of ``step``."""
    return block.reshape(-1)[(-offset) % step::step]


def volume_stats(vol, max_sample: int = 2_000_000, max_hist: int = 20_000_000) -> VolumeStats:
    """:class:`VolumeStats` of a volume read a few slices at a time.

    Parameters
    ----------
    vol : array ``(z, y, x)``
        numpy or Zarr (:func:`grindstack.omezarr.z_blocks`).
    max_sample, max_hist : int
        Voxels sampled for the automatic threshold and for the histogram.
    """
    size = int(np.prod(vol.shape))
    step, hstep = _sample_step(size, max_sample), _sample_step(size, max_hist)
    lo = hi = hlo = hhi = None
    parts, offset = [], 0
    for block in z_blocks(vol):
        h = _strided(block, offset, hstep)
        blo, bhi = block.min(), block.max()
        lo, hi = (blo, bhi) if lo is None else (min(lo, blo), max(hi, bhi))
        if h.size:
            hlo, hhi = (h.min(), h.max()) if hlo is None else (min(hlo, h.min()), max(hhi, h.max()))
        parts.append(_strided(block, offset, step).copy())
        offset += block.size
    rng = (int(lo), int(hi)) if np.dtype(vol.dtype).kind in "ui" else (float(lo), float(hi))
    return VolumeStats(size, rng, np.concatenate(parts), hstep, (hlo, hhi))


def histogram_and_above(vol, threshold: float, stats: VolumeStats) -> tuple[np.ndarray, np.ndarray, float, float,
                                                                             float]:
    """The histogram of the sampled voxels (:func:`plot_histogram`'s bins) and the share of all
    voxels above ``threshold``, from a second pass a few slices at a time.

    Parameters
    ----------
    vol : array ``(z, y, x)``
        numpy or Zarr.
    threshold : float
        The threshold.
    stats : VolumeStats
        Of the first pass.

    Returns
    -------
    (counts, edges, x0, x1, fraction_above)
    """
    edges, x0, x1 = _histogram_edges(stats.hist_range, np.dtype(vol.dtype))
    counts = np.zeros(len(edges) - 1, np.int64)
    above, offset = 0, 0
    for block in z_blocks(vol):
        counts += np.histogram(_strided(block, offset, stats.hist_step), bins=len(edges) - 1,
                               range=(edges[0], edges[-1]))[0]
        above += int(np.count_nonzero(block > threshold))
        offset += block.size
    return counts, edges, x0, x1, above / stats.size


def grey_range(vol: np.ndarray) -> tuple[int, int] | tuple[float, float]:
    """The volume's lowest and highest value (ints for integer volumes, floats otherwise).

    Parameters
    ----------
    vol : ndarray
        The volume (grey levels, or its units: HU for a CT).
    """
    if vol.dtype.kind in "ui":
        return int(vol.min()), int(vol.max())
    return float(vol.min()), float(vol.max())


def pick_threshold(sample: np.ndarray, grey_limits: tuple[float, float], params: ThresholdParams,
                   where: Path | str = "the volume") -> tuple[float, str]:
    """The threshold and how it was chosen: ``params.value`` when given, else ``params.method``.

    Parameters
    ----------
    sample : ndarray
        Voxels the automatic method sees (grey levels).
    grey_limits : (low, high)
        The volume's grey range (:func:`grey_range`); an explicit value must lie in it.
    params : ThresholdParams
        ``value`` (``auto`` or a grey level) and ``method``.
    where : Path or str
        The volume (for the message).

    Returns
    -------
    (float, str)
        The threshold (grey level) and ``value`` or the method's name.

    Raises
    ------
    InputError
        A value that is not a number, or one outside the grey range.
    """
    value = params.value
    if value is None or (isinstance(value, str) and value.lower() == "auto"):
        return auto_threshold(sample, params.method), params.method
    try:
        t = float(value)
    except (TypeError, ValueError):
        raise InputError(f"threshold.value {value!r}: give 'auto' or a grey level") from None
    lo, hi = grey_limits
    if not (lo <= t <= hi):
        raise InputError(
            f"threshold.value {value} lies outside the grey range [{lo}, {hi}] of {where}; "
            f"choose a level between {lo} and {hi} (see the histogram) or 'auto'"
        )
    return t, "value"


def threshold_record(threshold: float, method: str, grey_limits, fraction_above: float, excess: float, qc,
                     units: str | None, window) -> dict:
    """The ``threshold.json`` document.

    Parameters
    ----------
    threshold : float
        Grey level (fossil is ``grey > threshold``).
    method : str
        ``value`` or the automatic method.
    grey_limits : (low, high)
        The volume's grey range.
    fraction_above : float
        Share (0..1) of voxels above the threshold.
    excess : float
        :func:`fossil_mode_excess` at the threshold.
    qc : dict
        The gates' record (:func:`grindstack.qc.gate`).
    units, window :
        The values' units and display window (tomographic volumes only; recorded when
        ``units`` is given).
    """
    doc = {"threshold": threshold, "method": method, "grey_range": list(grey_limits),
           "fraction_above": fraction_above, "fossil_mode_excess": excess, "qc": qc}
    if units:
        doc.update(units=units, window=list(window) if window else None)
    return doc


def open_threshold_volume(path: Path) -> tuple[object, tuple[float, float, float], tuple[float, float] | None,
                                                str | None]:
    """``(volume, spacing_um_zyx, window, units)`` of an OME-Zarr volume (a folder ``*.zarr``:
    level 0, opened lazily) or a volume TIFF (read whole); window and units are those of a
    tomographic volume (None for photographs').

    Parameters
    ----------
    path : Path
        ``<recon>.ome.zarr`` or ``<recon>.tif``.
    """
    path = Path(path)
    if path.suffix == ".zarr" or path.is_dir():
        vol, spacing = open_volume(path, 0)
        window, units = volume_display(path)
        return vol, tuple(spacing), window, units
    vol, spacing = read_volume_tiff(path)
    window, units = read_volume_display(path)  # tomographic volumes only (None for photographs)
    return vol, spacing, window, units


def choose_threshold(
    volume_path: Path,
    out_json: Path,
    histogram_png: Path,
    contact_png: Path,
    params: ThresholdParams | None = None,
    *,
    qc_strict: bool = True,
    qc_failed_dir: Path | None = None,
    specimen: str = "",
    log: logging.Logger | None = None,
) -> float:
    """Choose the grey level separating fossil (above) from matrix, and show it.

    Parameters
    ----------
    volume_path : Path
        The volume of :func:`build_volume`: its ``<recon>.ome.zarr`` (read a few slices at a
        time, level 0) or its TIFF (read whole); see :func:`open_threshold_volume`.
    out_json, histogram_png, contact_png : Path
        :func:`threshold_record`; the grey histogram (log counts) with the threshold marked;
        ``params.contact_sheet_slices`` evenly spaced slices, the above-threshold region
        tinted and outlined (:func:`plot_contact_sheet`).
    params : ThresholdParams, optional
        ``value`` (``auto`` or a grey level in the volume's range), ``method`` (for ``auto``,
        on up to 2 million sampled voxels) and ``contact_sheet_slices``; default the schema's.
    qc_strict, qc_failed_dir, specimen :
        The gates (:func:`threshold_checks`, stored under ``"qc"`` in ``out_json``): with
        ``qc_strict`` an error stops here after copying the figures to ``qc_failed_dir``.

    Returns
    -------
    float
        The threshold (grey level; fossil is ``grey > threshold``).
    """
    params = ThresholdParams() if params is None else params
    log = log or _LOG
    vol, spacing, window, units = open_threshold_volume(Path(volume_path))
    stats = volume_stats(vol)
    lo, hi = stats.grey_range
    sample = stats.sample
    t, used = pick_threshold(sample, (lo, hi), params, volume_path)
    counts, edges, x0, x1, frac = histogram_and_above(vol, t, stats)
    excess = fossil_mode_excess(sample, t)
    in_units = f" {units}" if units else ""
    plot_histogram_counts(counts, edges, (x0, x1), t, histogram_png, sampled=stats.hist_step > 1,
                          title=f"{Path(volume_path).name}: threshold {t:.4g}{in_units} ({used})", units=units)
    plot_contact_sheet(vol, t, contact_png, n_slices=params.contact_sheet_slices, spacing_um_zyx=spacing,
                       window=window, units=units, grey_max=hi)
    log.info("threshold %s: %.4g%s (%s), grey range [%s, %s], %.2f %% of voxels above, fossil mode %.3g x the "
             "main mode's tail", volume_path, t, in_units, used, lo, hi, 100 * frac, excess)
    checks = threshold_checks(frac, excess, threshold=t, automatic=used != "value",
                              figures={"histogram": str(histogram_png), "contact_sheet": str(contact_png)})
    qc = gate(checks, specimen=specimen or Path(out_json).parent.parent.name, strict=qc_strict, log=log,
              evidence=(Path(qc_failed_dir), [histogram_png, contact_png]) if qc_failed_dir else None)
    write_json(out_json, threshold_record(t, used, (lo, hi), frac, excess, qc, units, window))
    if qc_failed_dir:
        clear_failure_evidence(qc_failed_dir)
    return t


def _histogram_edges(sample_range: tuple[float, float], dtype: np.dtype) -> tuple[np.ndarray, float, float]:
    """Edges and x range: whole grey levels from 0 for unsigned volumes (photographs), 512 bins
    over the sample's range for signed and float ones (HU, reconstructions)."""
    if dtype.kind == "u":
        hi = 255 if dtype == np.uint8 else max(int(sample_range[1]), 1)
        width = 1 if dtype == np.uint8 else max(1, int(np.ceil((hi + 1) / 512)))  # whole grey levels per bin
        bins = int(np.ceil((hi + 1) / width))
        return np.histogram_bin_edges([], bins=bins, range=(0, bins * width)), 0.0, float(hi + 1)
    lo, hi = float(sample_range[0]), float(sample_range[1])
    hi = hi if hi > lo else lo + 1
    pad = 0.02 * (hi - lo)  # the end bins stay visible
    return np.histogram_bin_edges([], bins=512, range=(lo, hi)), lo - pad, hi + pad


def _histogram_bins(v: np.ndarray, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Counts, edges and x range of :func:`_histogram_edges`."""
    edges, x0, x1 = _histogram_edges((v.min(), v.max()), dtype)
    counts, edges = np.histogram(v, bins=len(edges) - 1, range=(edges[0], edges[-1]))
    return counts, edges, x0, x1


def plot_histogram(vol: np.ndarray, threshold: float, out_png: Path, *, title: str = "",
                   units: str | None = None) -> None:
    """Histogram of the grey values (log counts) with the threshold as a vertical line.

    Parameters
    ----------
    vol : ndarray
        The volume (any real type; signed and float values are binned over their range).
    threshold : float
        The threshold, in the volume's units.
    out_png : Path
        The figure.
    title : str
        Figure title.
    units : str, optional
        The values' units (``HU``); the x axis says them.
    """
    v = _sample_voxels(vol, 20_000_000)
    counts, edges, x0, x1 = _histogram_bins(v, vol.dtype)
    plot_histogram_counts(counts, edges, (x0, x1), threshold, out_png, sampled=v.size < vol.size, title=title,
                          units=units)


def plot_histogram_counts(counts: np.ndarray, edges: np.ndarray, x_range: tuple[float, float], threshold: float,
                          out_png: Path, *, sampled: bool = False, title: str = "", units: str | None = None) -> None:
    """The histogram figure of :func:`plot_histogram` from its counts.

    Parameters
    ----------
    counts, edges : ndarray
        Voxels per bin and the bins' edges.
    x_range : (float, float)
        The x axis' range.
    threshold : float
        The threshold, in the volume's units.
    out_png : Path
        The figure.
    sampled : bool
        The counts are of sampled voxels (the y axis says so).
    title : str
        Figure title.
    units : str, optional
        The values' units (``HU``); the x axis says them.
    """
    matplotlib.use("Agg")

    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    ax.stairs(np.maximum(counts, 0.8), edges, fill=True, color="0.45", baseline=0.8)
    ax.set_yscale("log")
    ax.axvline(threshold, color="tab:red", lw=1.5, label=f"threshold {threshold:.4g}" + (f" {units}" if units else ""))
    ax.set_xlabel(f"value ({units})" if units else "grey level")
    ax.set_ylabel("voxels" + (" (sampled)" if sampled else ""))
    ax.set_xlim(*x_range)
    ax.legend(loc="upper right")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(Path(out_png)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def contact_sheet_zs(nz: int, n_slices: int) -> np.ndarray:
    """The slice numbers (z indices) a contact sheet shows: ``n_slices`` evenly spaced, ends included.

    Parameters
    ----------
    nz : int
        Slices in the volume.
    n_slices : int
        Slices asked for (at least 1, at most ``nz`` are shown; repeats are dropped).
    """
    n = max(1, min(int(n_slices), nz))
    return np.unique(np.linspace(0, nz - 1, n).round().astype(int))


def contact_sheet_grid(n_panels: int) -> tuple[int, int]:
    """``(rows, columns)`` of a contact sheet of ``n_panels`` panels (a little wider than tall).

    Parameters
    ----------
    n_panels : int
        Panels (slices) shown.
    """
    cols = int(np.ceil(np.sqrt(n_panels * 1.3)))
    return int(np.ceil(n_panels / cols)), cols


def display_range(vol: np.ndarray, window: tuple[float, float] | None, grey_max=None) -> tuple[float, float]:
    """The grey range a slice is shown in: ``window`` if given, else 0 to the maximum (255 for 8 bit).

    Parameters
    ----------
    vol : ndarray
        The volume (numpy, or Zarr when ``grey_max`` is given).
    window : (low, high), optional
        Display range in the volume's units.
    grey_max : number, optional
        The volume's maximum, when known (else it is read from ``vol``).
    """
    if window is not None:
        return window
    return 0, 255 if vol.dtype == np.uint8 else max(int(vol.max() if grey_max is None else grey_max), 1)


def slice_label(z: int, spacing_um_zyx: tuple[float, float, float] | None) -> str:
    """``slice k``, with its depth in mm when the voxel size (µm) is known.

    Parameters
    ----------
    z : int
        Slice number (z index of the volume).
    spacing_um_zyx : tuple of 3 float, optional
        Voxel size in µm.
    """
    label = f"slice {z}"
    if spacing_um_zyx is not None:
        label += f"  (z = {z * spacing_um_zyx[0] / 1000:.2f} mm)"
    return label


def _draw_slice_panel(ax, sl: np.ndarray, threshold: float, vrange: tuple[float, float], colour, outline,
                      label: str) -> None:
    h, w = sl.shape
    above = sl > threshold
    ax.imshow(sl, cmap="gray", vmin=vrange[0], vmax=vrange[1], interpolation="nearest")
    overlay = np.zeros((h, w, 4), np.float32)
    overlay[above] = (*colour, 0.35)
    ax.imshow(overlay, interpolation="nearest")
    if above.any() and not above.all():
        ax.contour(above.astype(np.float32), levels=[0.5], colors=[outline], linewidths=0.8)
    ax.set_title(label, fontsize=8)


def plot_contact_sheet(
    vol: np.ndarray,
    threshold: float,
    out_png: Path,
    *,
    n_slices: int = 12,
    spacing_um_zyx: tuple[float, float, float] | None = None,
    colour=(0.1, 0.9, 1.0),
    outline=(1.0, 0.85, 0.0),
    window: tuple[float, float] | None = None,
    units: str | None = None,
    grey_max=None,
) -> None:
    """Contact sheet: ``n_slices`` evenly spaced slices (grey, :func:`contact_sheet_zs`), the
    region above ``threshold`` tinted (translucent cyan) and outlined (yellow), labelled
    ``slice k`` (z index of the volume) and its depth in mm.

    Parameters
    ----------
    vol : ndarray (z, y, x)
        The volume.
    threshold : float
        In the volume's units.
    out_png : Path
        The figure.
    n_slices : int
        Slices shown.
    spacing_um_zyx : tuple of 3 float, optional
        Voxel size in µm (labels the depth in mm).
    colour, outline : RGB
        Tint and outline colours.
    window : (low, high), optional
        Display range in the volume's units (tomography: the header's or the sheet's window);
        default 0 to the maximum.
    units : str, optional
        The values' units, named in the title.
    grey_max : number, optional
        The volume's maximum when known (:func:`display_range`); ``vol`` may then be a Zarr
        array, of which only the shown slices are read.
    """
    matplotlib.use("Agg")

    zs = contact_sheet_zs(vol.shape[0], n_slices)
    rows, cols = contact_sheet_grid(len(zs))
    h, w = vol.shape[1:]
    panel_w = 2.6
    panel_h = panel_w * h / w + 0.3
    fig, axes = plt.subplots(rows, cols, figsize=(cols * panel_w, rows * panel_h), dpi=100, squeeze=False)
    vrange = display_range(vol, window, grey_max)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, z in zip(axes.ravel(), zs, strict=False):
        _draw_slice_panel(ax, np.asarray(vol[z]), threshold, vrange, colour, outline, slice_label(z, spacing_um_zyx))
    shown = "" if window is None else f"; window {window[0]:g} .. {window[1]:g}"
    fig.suptitle(f"above threshold {threshold:.4g}{' ' + units if units else ''}: cyan, outlined yellow{shown}",
                 fontsize=9)
    fig.tight_layout()
    with atomic_path(Path(out_png)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
