"""A tomographic input (DICOM series, NIfTI, NRRD, multi-page TIFF) to the calibrated volume.

The stage that replaces registration and the per-slice volume build for tomography: the
file is read once (:mod:`grindstack.tomo`), its voxel size settled from the header (and
the sheet), and the volume written in its own type and units (int16 HU stays int16 HU,
float32 stays float32) with a display window, so thresholds, histograms and contact
sheets are in those units. A tomographic stack is already aligned (registration
``none``), and by default not inverted and not flattened; each decision is logged and
recorded in the volume's JSON.

Units: spacing in µm ``(z, y, x)``; arrays ``(z, y, x)``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from grindstack.imaging import average_down, flatten_background
from grindstack.io import InputError, write_json, write_volume_nrrd, write_volume_tiff
from grindstack.omezarr import write_ome_zarr
from grindstack.params import VolumeParams, check_dissection
from grindstack.tomo import TOMO_REGISTER_METHODS, TomoVolume, read_tomo

__all__ = ["build_tomo_volume"]

_VOLUME = VolumeParams()  # the defaults: the config schema's

_LOG = logging.getLogger("grindstack.tomo_volume")

#: Display window from the data when neither the sheet nor the header gives one (percentiles).
WINDOW_PERCENTILES = (0.5, 99.5)


def tomo_decisions(invert, flatten_sigma_px, register_method: str, *, where: str) -> tuple[bool, float, list[str]]:
    """Settle ``auto`` for a tomographic stack: not inverted, not flattened, not registered.

    Parameters
    ----------
    invert : bool or "auto"
        Sheet/config ``invert``.
    flatten_sigma_px : float or "auto"
        Sheet/config ``flatten_sigma_px`` (px).
    register_method : str
        Sheet/config ``register_method``; only ``auto`` and ``none`` are accepted.
    where : str
        The specimen (for messages).

    Returns
    -------
    (invert, flatten_sigma_px, notes)
    """
    if register_method not in TOMO_REGISTER_METHODS:
        raise InputError(f"{where}: register_method {register_method!r} is not available for a tomographic input "
                         "(DICOM, NIfTI, NRRD, signed or float TIFF), which is one aligned volume; "
                         "empty the register_method cell or set it to none")
    inv = False if invert == "auto" else bool(invert)
    sigma = 0.0 if flatten_sigma_px == "auto" else float(flatten_sigma_px or 0)
    notes = ["registration: none (a tomographic volume is already aligned)",
             f"invert: {inv} ({'auto: bright is dense' if invert == 'auto' else 'from the sheet/config'})",
             f"background flattening: {sigma:g} px ({'auto: off' if flatten_sigma_px == 'auto' else 'from the sheet/config'})"]
    return inv, sigma, notes


def display_window(volume: np.ndarray, sheet_window, header_window) -> tuple[tuple[float, float], str]:
    """The display window (low, high) in the volume's units and where it came from.

    Parameters
    ----------
    volume : ndarray
        The volume (for the percentile window).
    sheet_window : (low, high) or None
        The sheet's ``window`` column.
    header_window : (low, high) or None
        The file's own window (DICOM WindowCenter/WindowWidth).
    """
    if sheet_window is not None:
        return (float(sheet_window[0]), float(sheet_window[1])), "sheet"
    if header_window is not None:
        return (float(header_window[0]), float(header_window[1])), "header"
    step = max(1, volume.size // 2_000_000)
    lo, hi = np.percentile(volume.reshape(-1)[::step], WINDOW_PERCENTILES)
    hi = hi if hi > lo else lo + 1
    return (float(lo), float(hi)), f"data ({WINDOW_PERCENTILES[0]:g}-{WINDOW_PERCENTILES[1]:g} percentile)"


def _in_dtype(data: np.ndarray, dtype: np.dtype) -> np.ndarray:
    if dtype.kind in "ui":
        info = np.iinfo(dtype)
        return np.clip(np.rint(data), info.min, info.max).astype(dtype)
    return data.astype(np.float32)


def prepare_tomo_array(vol: np.ndarray, *, invert: bool, flatten_sigma_px: float, xy_factor: int, z_factor: int,
                       dissection: dict | None) -> np.ndarray:
    """Invert, flatten, cut a dissection and average down, keeping the volume's type.

    Parameters
    ----------
    vol : ndarray (z, y, x)
        The volume as read (any integer type or float).
    invert : bool
        ``low + high - v`` (the volume's own range).
    flatten_sigma_px : float
        Per-slice background flattening sigma, px (0 = off).
    xy_factor, z_factor : int
        Integral average-down factors (partial edge blocks dropped).
    dissection : dict or None
        Checked dissection (``slices``, ``roi``, ``roi_mode``); outside it the volume's
        minimum (background).

    Returns
    -------
    ndarray
        int16/uint8/uint16 stays itself (other integers become int16 or float32 when they do
        not fit), float becomes float32.
    """
    dtype = vol.dtype if vol.dtype in (np.uint8, np.uint16, np.int16) else np.dtype(np.float32)
    if vol.dtype.kind in "iu" and dtype == np.float32 and vol.min() >= -32768 and vol.max() <= 32767:
        dtype = np.dtype(np.int16)
    out = vol
    lo, hi = vol.min(), vol.max()
    if invert:
        out = (float(lo) + float(hi)) - out.astype(np.float64)
    if flatten_sigma_px > 0:
        out = np.stack([flatten_background(s.astype(np.float32), flatten_sigma_px) for s in out])
    if dissection is not None:
        out = np.array(out, dtype=np.float64)
        if dissection["slices"] is not None:
            a, b = dissection["slices"]
            out[:a], out[b + 1:] = lo, lo
        if dissection["roi"] is not None:
            x0, y0, x1, y1 = dissection["roi"]
            keep = np.zeros(out.shape[1:], bool)
            keep[y0:y1, x0:x1] = True
            out[:, ~keep if dissection["roi_mode"] == "keep" else keep] = lo
    if xy_factor > 1 or z_factor > 1:
        out = average_down(out, z_factor, xy_factor, xy_factor)
    return _in_dtype(np.asarray(out), np.dtype(dtype)) if out is not vol or vol.dtype != dtype else vol


def _summary(tv: TomoVolume, vol: np.ndarray, spacing, spacing_source: str, window, window_source: str, *,
             invert: bool, flatten_sigma_px: float, xy_factor: int, z_factor: int, diss, notes) -> dict:
    rng = [vol.min().item(), vol.max().item()]
    return {"shape_zyx": [int(v) for v in vol.shape], "spacing_um_zyx": list(spacing), "dtype": str(vol.dtype),
            "grey_range": rng, "values": tv.units, "modality": "tomographic", "source": tv.kind,
            "raw_dir": str(tv.path), "n_files": len(tv.files), "spacing_source": spacing_source,
            "window": list(window), "window_source": window_source, "invert": bool(invert),
            "flatten_sigma_px": float(flatten_sigma_px), "register_method": "none", "xy_factor": xy_factor,
            "z_factor": z_factor, "n_slices_in": int(tv.volume.shape[0]), "dropped_positions": [], "n_masks": 0,
            "dissection": diss, "decisions": list(notes), "reading": dict(tv.record)}


def _write_volume(vol: np.ndarray, spacing, window, units: str, outs, summary: dict) -> None:
    """The TIFF (with the display window and units), the NRRD, the OME-Zarr if asked for (the
    summary then names it and its levels) and the JSON summary."""
    out_tif, out_nrrd, out_json, out_zarr = outs
    write_volume_tiff(out_tif, vol, spacing, window=window, values=units)
    write_volume_nrrd(out_nrrd, vol, spacing)
    if out_zarr is not None:
        summary.update(ome_zarr=str(out_zarr),
                       levels=write_ome_zarr(Path(out_zarr), vol, spacing, window=window, values=units))
    write_json(out_json, summary)


def _tomo_dissection(dissection: dict | None, shape, where: str) -> dict | None:
    """The dissection checked against the volume (slices and roi; masks are for photographs)."""
    if not dissection:
        return None
    if dissection.get("mask_dir") or dissection.get("masks"):
        raise InputError(f"dissection {dissection.get('name')!r}: retouch masks are not supported for a "
                         f"tomographic input ({where}); use slices and roi")
    return check_dissection(dissection, shape[0], shape[1:])


def build_tomo_volume(raw_dir: Path, out_tif: Path, out_nrrd: Path, out_json: Path, *,
                      slice_spacing_um: float | None = None, pixel_size_um: float | None = None,
                      invert=_VOLUME.invert, flatten_sigma_px=_VOLUME.flatten_sigma_px,
                      register_method: str = "auto", xy_factor: int = _VOLUME.xy_factor,
                      z_factor: int = _VOLUME.z_factor, window=None, dissection: dict | None = None,
                      log: logging.Logger | None = None, out_zarr: Path | None = None,
                      tomography: dict | None = None) -> dict:
    """Read a tomographic input and write its calibrated volume (TIFF, NRRD, JSON, OME-Zarr).

    Parameters
    ----------
    raw_dir : Path
        DICOM series folder, or NIfTI, NRRD or multi-page TIFF file.
    out_tif, out_nrrd, out_json : Path
        Outputs, as :func:`grindstack.volume.build_volume` writes them; the TIFF carries
        the display window and the value units in its ImageJ metadata.
    slice_spacing_um, pixel_size_um : float, optional
        Sheet spacing (µm): used when the header has none, else checked against it (1 %).
    invert, flatten_sigma_px, register_method :
        See :func:`tomo_decisions`.
    xy_factor, z_factor : int
        Average-down factors.
    window : (low, high), optional
        Display window from the sheet, in the volume's units.
    dissection : dict, optional
        ``slices``/``roi``/``roi_mode`` as for photographs; masks are not supported.
    log : logging.Logger, optional
    out_zarr : Path, optional
        Also the OME-Zarr volume (:func:`grindstack.omezarr.write_ome_zarr`, the layout of the
        photographs' volumes, in the volume's own type, with the display window and units);
        the JSON then names it (``ome_zarr``) and its ``levels``.
    tomography : dict, optional
        ``gantry_tilt`` (``correct`` or ``refuse``) and ``non_finite`` (``refuse`` or
        ``minimum``), the config's ``tomography`` section (:func:`grindstack.tomo.read_tomo`);
        what the reader changed is logged and recorded in the JSON (``reading``).

    Returns
    -------
    dict
        The JSON summary.
    """
    log = log or _LOG
    where = str(raw_dir)
    inv, sigma, notes = tomo_decisions(invert, flatten_sigma_px, register_method, where=where)
    tv, spacing_in, spacing_source = read_tomo(Path(raw_dir), slice_spacing_um=slice_spacing_um,
                                               pixel_size_um=pixel_size_um, **(tomography or {}))
    for note in (*tv.notes, *notes):
        log.info("%s: %s", where, note)
    log.info("%s: %s volume %s %s, voxel %s µm (z, y, x) from the %s", where, tv.kind, tv.volume.shape,
             tv.volume.dtype, tuple(round(v, 4) for v in spacing_in), spacing_source)
    diss = _tomo_dissection(dissection, tv.volume.shape, where)
    vol = prepare_tomo_array(tv.volume, invert=inv, flatten_sigma_px=sigma, xy_factor=int(xy_factor),
                             z_factor=int(z_factor), dissection=diss)
    spacing = (spacing_in[0] * z_factor, spacing_in[1] * xy_factor, spacing_in[2] * xy_factor)
    win, win_source = display_window(vol, window, tv.window)
    log.info("%s: display window %g .. %g %s (from the %s)", where, *win, tv.units, win_source)
    summary = _summary(tv, vol, spacing, spacing_source, win, win_source, invert=inv, flatten_sigma_px=sigma,
                       xy_factor=int(xy_factor), z_factor=int(z_factor), diss=diss, notes=notes)
    _write_volume(vol, spacing, win, tv.units, (out_tif, out_nrrd, out_json, out_zarr), summary)
    return summary
