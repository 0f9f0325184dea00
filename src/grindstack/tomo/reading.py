"""Reading a tomographic ``raw_dir``: the reader its kind needs, the voxel size settled between
the header and the sheet, non-finite voxels, the files it is read from, and the cheap header
probe of the workflow's planning (:func:`read_tomo`, :func:`probe_tomo`).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import nrrd
import numpy as np
import tifffile

from grindstack.io import InputError, check_image_header, tomo_kind, visible_files
from grindstack.tomo.base import (
    GANTRY_TILT_POLICIES,
    NON_FINITE_POLICIES,
    SPACING_TOLERANCE,
    TomoVolume,
    _nibabel,
    _pydicom,
)
from grindstack.tomo.dicom import check_dicom_claims, read_dicom_series
from grindstack.tomo.files import NRRD_TYPE_BYTES, read_nifti, read_nrrd, read_tiff_stack

READERS = {"dicom": read_dicom_series, "nifti": read_nifti, "nrrd": read_nrrd, "tiff": read_tiff_stack}


def resolve_spacing(header_um_zyx, *, slice_spacing_um: float | None, pixel_size_um: float | None,
                    where: str) -> tuple[tuple[float, float, float], str]:
    """The voxel size to use: the header's, checked against the sheet's, or the sheet's.

    Parameters
    ----------
    header_um_zyx : tuple of 3 float or None
        Spacing from the file, µm ``(z, y, x)``.
    slice_spacing_um, pixel_size_um : float or None
        The sheet's columns (µm), when filled.
    where : str
        What to name in errors (the file and specimen).

    Returns
    -------
    (spacing_um_zyx, source)
        ``source`` is ``header``, ``sheet`` or ``header and sheet``.
    """
    sheet = None
    if slice_spacing_um is not None and pixel_size_um is not None:
        sheet = (float(slice_spacing_um), float(pixel_size_um), float(pixel_size_um))
    elif (slice_spacing_um is None) != (pixel_size_um is None) and header_um_zyx is None:
        raise InputError(f"{where}: the file has no voxel spacing and the sheet gives only one of slice_spacing_um "
                         "and pixel_size_um; fill both columns")
    if header_um_zyx is None:
        if sheet is None:
            raise InputError(f"{where}: the file has no voxel spacing; fill the sheet columns slice_spacing_um "
                             "and pixel_size_um (µm)")
        return sheet, "sheet"
    head = tuple(float(v) for v in header_um_zyx)
    given = [("slice_spacing_um", slice_spacing_um, head[0]), ("pixel_size_um", pixel_size_um, head[1]),
             ("pixel_size_um", pixel_size_um, head[2])]
    for col, value, h in given:
        if value is not None and abs(float(value) - h) > SPACING_TOLERANCE * h:
            raise InputError(f"{where}: the sheet's {col} {float(value):g} µm disagrees with the file's header "
                             f"({h:g} µm; voxel z, y, x = {head[0]:g}, {head[1]:g}, {head[2]:g} µm) by more than "
                             f"{100 * SPACING_TOLERANCE:g} %; empty the column to use the header, or fix it")
    return head, "header and sheet" if slice_spacing_um is not None or pixel_size_um is not None else "header"


def settle_non_finite(tv: TomoVolume, policy: str) -> TomoVolume:
    """A float volume's NaN and ±inf voxels: an error naming their count (``refuse``), or
    set to the volume's lowest finite value (``minimum``), logged and recorded.

    Parameters
    ----------
    tv : TomoVolume
        The volume as read.
    policy : str
        ``refuse`` or ``minimum`` (``tomography.non_finite``).
    """
    if tv.volume.dtype.kind != "f":
        return tv
    bad = ~np.isfinite(tv.volume)
    n = int(np.count_nonzero(bad))
    if n == 0:
        return tv
    n_nan = int(np.count_nonzero(np.isnan(tv.volume)))
    what = f"{n:,} of {tv.volume.size:,} voxels are not finite ({n_nan:,} NaN, {n - n_nan:,} ±inf)"
    if policy == "refuse" or n == tv.volume.size:
        fix = ("set tomography.non_finite: minimum to give them the volume's lowest finite value, or fix the file"
               if n < tv.volume.size else "no voxel has a value: export the volume again")
        raise InputError(f"{tv.path}: {what}; they have no grey level for the threshold and the mesh: {fix}")
    vol = tv.volume if tv.volume.flags.writeable else tv.volume.copy()
    low = float(np.min(vol, where=~bad, initial=np.inf))
    vol[bad] = low
    record = {**tv.record, "non_finite": {"voxels": n, "nan": n_nan, "inf": n - n_nan, "set_to": low}}
    return replace(tv, volume=vol, notes=(*tv.notes, f"{what}: set to the lowest finite value {low:g}"),
                   record=record)


def read_tomo(raw_dir: Path, *, slice_spacing_um: float | None = None, pixel_size_um: float | None = None,
              gantry_tilt: str = GANTRY_TILT_POLICIES[0],
              non_finite: str = NON_FINITE_POLICIES[0]) -> tuple[TomoVolume, tuple[float, float, float], str]:
    """Read a tomographic ``raw_dir`` and settle its voxel size.

    Parameters
    ----------
    raw_dir : Path
        A DICOM series folder, or a NIfTI, NRRD or multi-page TIFF file.
    slice_spacing_um, pixel_size_um : float, optional
        The sheet's spacing columns (µm); checked against the header (1 %).
    gantry_tilt : str
        A gantry-tilted DICOM series: ``correct`` (resampled) or ``refuse``
        (:func:`read_dicom_series`).
    non_finite : str
        NaN/±inf voxels of a float volume: ``refuse`` or ``minimum`` (:func:`settle_non_finite`).

    Returns
    -------
    (TomoVolume, spacing_um_zyx, spacing_source)
    """
    kind = tomo_kind(Path(raw_dir))
    if kind is None:
        raise InputError(f"{raw_dir}: not a DICOM series, NIfTI, NRRD or TIFF file; fix the raw_dir column")
    if kind == "dicom":
        tv = read_dicom_series(Path(raw_dir), gantry_tilt=gantry_tilt)
    else:
        tv = READERS[kind](Path(raw_dir))
    tv = settle_non_finite(tv, non_finite)
    spacing, source = resolve_spacing(tv.spacing_um_zyx, slice_spacing_um=slice_spacing_um,
                                      pixel_size_um=pixel_size_um, where=str(raw_dir))
    return tv, spacing, source


def source_files(raw_dir: Path) -> list[Path]:
    """The files a tomographic input is read from: the file itself, and for a detached NRRD
    header (``.nhdr``) also its data file (so replacing the data reruns the specimen).

    Parameters
    ----------
    raw_dir : Path
        A DICOM series folder, or a NIfTI, NRRD or TIFF file.
    """
    p = Path(raw_dir)
    if p.is_dir():
        return visible_files(p)
    files = [p]
    if p.suffix.lower() == ".nhdr":
        data = nrrd.read_header(str(p)).get("data file")
        if isinstance(data, str) and " " not in data.strip() and data.strip().upper() != "LIST":
            files.append(p.parent / data.strip())  # relative to the header, as NRRD says
    return files


def probe_tomo(raw_dir: Path) -> tuple[int, int, int, int]:
    """``(slices, height, width, bytes per voxel)`` of a tomographic input from its
    header(s) alone (cheap: for resource estimates when the workflow is planned).

    Parameters
    ----------
    raw_dir : Path
        A DICOM series folder, or a NIfTI, NRRD or TIFF file.
    """
    p = Path(raw_dir)
    kind = tomo_kind(p)
    if kind == "dicom":
        files = visible_files(p) if p.is_dir() else [p]
        ds = _pydicom().dcmread(files[0], stop_before_pixels=True)
        check_dicom_claims(p, [(files[0], ds)], [files[0].stat().st_size], len(files))
        return len(files), int(ds.Rows), int(ds.Columns), max(1, int(getattr(ds, "BitsAllocated", 16)) // 8)
    if kind == "nifti":
        img = _nibabel().load(str(p))
        x, y, z = (int(v) for v in img.shape[:3])
        return z, y, x, np.dtype(img.get_data_dtype()).itemsize
    if kind == "nrrd":
        h = nrrd.read_header(str(p))
        x, y, z = (int(v) for v in h["sizes"][:3])
        return z, y, x, NRRD_TYPE_BYTES.get(str(h.get("type", "")).lower(), 4)
    check_image_header(p, "export the stack again (as a multi-page TIFF, NIfTI or NRRD file)")
    with tifffile.TiffFile(p) as tf:
        page = tf.pages[0]
        return len(tf.pages), int(page.shape[0]), int(page.shape[1]), np.dtype(page.dtype).itemsize
