"""The volume built slab by slab: :func:`build_volume_slab` makes the slices of one slab of stack
positions into a slab store (with its :func:`slab_summary`), and :func:`build_volume` is it and
:func:`~grindstack.volume.gather.gather_volume` on one slab of the whole stack. The
registration's resampling maps (:func:`resampling_maps`) and the segmentation's probability
planes reach the slices here.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import logging
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from grindstack.geometry import Rigid, warp_matrix_for_output
from grindstack.imaging import BILINEAR_TARGET_GAIN, average_down
from grindstack.io import InputError, read_image
from grindstack.omezarr import slab_writer
from grindstack.params import RetouchParams, VolumeParams, check_dissection
from grindstack.retouch import KeyMasks, check_object_colours, find_masks
from grindstack.segment import probability_planes
from grindstack.volume.gather import gather_volume
from grindstack.volume.slices import (
    check_stack,
    cut_to_roi,
    fill_stack,
    grey_slice,
    iter_z_blocks,
    masks_of_kept_slices,
    retouch_slice,
    settle_modality,
    voxel_size_um,
)

_LOG = logging.getLogger("grindstack.volume")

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
    colours: dict[str, tuple[int, int, int]] = dataclasses.field(default_factory=dict)  # trained: the objects' strokes
    own_object: str | None = None  # trained: the object whose probability the planes are (None: the fossil's)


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
    resampled = kept.warps[i] if kept.warps is not None else None
    return grey_slice(img, kept.params, layers, kept.fossil_level, kept.dissection, resampled)


def resampling_maps(transforms_tsv: Path, crop_json: Path) -> list[np.ndarray] | None:
    """Per kept slice of ``transforms_tsv`` (in order) the inverse map of its registration warp
    into the crop of ``crop_json`` (:func:`grindstack.geometry.warp_matrix_for_output`, about
    the photo's centre), or None when no kept slice was resampled off the pixel grid (every
    transform an integral shift: ``register.method: none``): nothing to equalise.
    ``crop_json`` may be the registration's ``plan.json`` instead (its ``box`` and photo
    ``shape``: the same numbers, known before every slab is warped)."""
    crop = json.loads(Path(crop_json).read_text(encoding="utf-8"))
    if "box" in crop and "shape" in crop:  # plan.json
        crop = {"x0": crop["box"][0], "y0": crop["box"][1], "photo_width": crop["shape"][1],
                "photo_height": crop["shape"][0]}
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
    prob = retouch_slice(prob, _class_layers(kept, i), 255)
    if kept.dissection is not None:
        prob = cut_to_roi(prob, kept.dissection["roi"], kept.dissection["roi_mode"])
    return average_down(prob, int(kept.params.xy_factor)).astype(np.float32)


def _class_layers(kept: _KeptSlices, i: int) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """The painted pixels a trained plane forces, as ``(to 0, to 255)`` layers: each painted
    pixel is its own class's only. Into the fossil's probability red 0, green 255 and the
    objects' colours 0; into an object's, its own colour 255 and red, green and the other
    objects' colours 0 (objects' strokes from the slice's own mask of the specimen's folder)."""
    layers = _mask_layers(kept, i)
    painted = kept.keys[0].objects(kept.paths[i].stem, kept.colours)
    own = painted.pop(kept.own_object, None) if kept.own_object is not None else None
    if kept.own_object is None:
        return layers + [(m, None) for m in painted.values()]
    zero = [e | b for e, b in layers] + list(painted.values())
    return [(np.logical_or.reduce(zero), own)] if zero else ([(None, own)] if own is not None else [])


def _stroke_colours(model: Sequence[Path]) -> dict[str, tuple[int, int, int]]:
    """The objects' stroke colours of a ``segment_train`` record (its ``segment.objects``)."""
    objects = json.loads(Path(model[1]).read_text(encoding="utf-8")).get("params", {}).get("objects") or {}
    return check_object_colours(objects, str(model[1])) if objects else {}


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
             fossil_level, log: logging.Logger, interpolate: bool = RetouchParams.interpolate) -> tuple[_KeptSlices, list[int], int, str]:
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
                      warps: Sequence[np.ndarray] | None = None, interpolate: bool = RetouchParams.interpolate,
                      model: Sequence[Path] = (), threads: int = 1, model_object: str | None = None) -> dict:
    """The slices of one slab of the volume, to a slab store (:func:`grindstack.omezarr.write_slab`).

    The planes of the stack positions ``[a, b)`` go through :func:`build_volume`'s steps (grey,
    invert, masks, flattening, dissection, xy average-down, dropped positions filled from their
    kept neighbours, read beyond the slab's edge where needed, z average-down) and are written
    with :func:`slab_summary` and the slab's grey range as attrs.
    :func:`~grindstack.volume.gather.gather_volume` joins the slabs.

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
        force their pixels to 0 and 255, each into its own class only, ``_class_layers``; ``fossil_level`` is 255). The attrs count each
        slice's pixels near probability 0.5 (``uncertain_pixels``: the slices to paint next).
    threads, model_object : int, str or None
        The prediction's threads; an object of ``segment.objects``: its probability instead (trained only).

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
        kept.probability = probability_planes(slice_paths, model, threads=threads, object_name=model_object)
        kept.colours, kept.own_object = _stroke_colours(model), model_object  # objects' strokes forced too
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


def build_volume(slice_paths: list[Path], out_tif: Path, out_nrrd: Path, out_json: Path, params: VolumeParams, *,
                 pixel_size_um: float, slice_spacing_um: float, dropped_positions: Sequence[int] = (),
                 masks: dict[str, Path] | None = None, dissection: dict | None = None,
                 fossil_level: int | None = None, log: logging.Logger | None = None,
                 out_zarr: Path | None = None, warps: Sequence[np.ndarray] | None = None,
                 interpolate: bool = RetouchParams.interpolate) -> None:
    """Build the calibrated grey volume of a specimen (or of one of its dissections).

    One slab (:func:`build_volume_slab`) of the whole stack in a temporary store beside
    ``out_tif``, gathered by :func:`~grindstack.volume.gather.gather_volume`.

    Parameters
    ----------
    slice_paths : list of Path
        Registered, cropped slices (all one size and dtype) in stack order; the slices
        that registration kept.
    out_tif, out_nrrd, out_json : Path
        Outputs: ImageJ TIFF (Fiji opens it calibrated in µm), NRRD (3D Slicer, mm) and a
        JSON summary (:func:`~grindstack.volume.gather.summary_of_slabs`).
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
