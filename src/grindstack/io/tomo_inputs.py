"""Which reader a ``raw_dir`` needs: photographs, or a tomographic volume (DICOM series,
NIfTI, NRRD, a signed or float multi-page TIFF) read by :mod:`grindstack.tomo`.
"""

from __future__ import annotations

import os
from pathlib import Path

import OpenImageIO as oiio

from grindstack.io.discovery import _hidden_or_system_name
from grindstack.io.images import _open

#: ``raw_dir`` files read as one tomographic volume by :mod:`grindstack.tomo` (a DICOM
#: series is a folder; a multi-page TIFF is tomographic when its pixels are signed or float).
NIFTI_SUFFIXES = (".nii", ".nii.gz")
NRRD_SUFFIXES = (".nrrd", ".nhdr")
TIFF_SUFFIXES = (".tif", ".tiff")


def is_dicom_file(path: Path) -> bool:
    """A DICOM Part 10 file: ``DICM`` after the 128-byte preamble.

    Parameters
    ----------
    path : Path
        Any file.
    """
    try:
        with open(path, "rb") as fh:
            fh.seek(128)
            return fh.read(4) == b"DICM"
    except OSError:
        return False


def visible_files(folder: Path) -> list[Path]:
    """The regular files of ``folder`` in name order, hidden and system files left out.

    Parameters
    ----------
    folder : Path
        A folder.
    """
    folder = Path(folder)
    with os.scandir(folder) as entries:  # DirEntry.is_file: no stat per file (a dry run lists 30,000)
        names = sorted(e.name for e in entries if e.is_file() and not _hidden_or_system_name(e.name))
    return [folder / n for n in names]


def is_signed_or_float(path: Path) -> bool:
    """Whether an image's pixels are signed integers or floating point (header only).

    Parameters
    ----------
    path : Path
        An image file (e.g. a multi-page TIFF).
    """
    inp = _open(path)
    try:
        base = inp.spec().format.basetype
    finally:
        inp.close()
    return base in (oiio.INT8, oiio.INT16, oiio.INT32, oiio.HALF, oiio.FLOAT, oiio.DOUBLE)


def tomo_kind(raw_dir: Path) -> str | None:
    """Which tomographic reader a ``raw_dir`` needs, or None for photographs.

    Parameters
    ----------
    raw_dir : Path
        The sheet's ``raw_dir``: a folder (photos, or a DICOM series when its first file is
        DICOM) or a single file (NIfTI ``.nii``/``.nii.gz``, NRRD ``.nrrd``/``.nhdr``, a
        multi-page TIFF).

    Returns
    -------
    str or None
        ``dicom``, ``nifti``, ``nrrd``, ``tiff`` (any multi-page TIFF: the caller decides with
        :func:`is_signed_or_float` whether it is read as photos or as a volume) or None.
    """
    p = Path(raw_dir)
    name = p.name.lower()
    if p.is_file():
        if name.endswith(NIFTI_SUFFIXES):
            return "nifti"
        if name.endswith(NRRD_SUFFIXES):
            return "nrrd"
        if name.endswith(TIFF_SUFFIXES):
            return "tiff"
        return None  # a single DICOM file is one slice: the series is its folder
    if p.is_dir():
        files = visible_files(p)
        if files and is_dicom_file(files[0]):
            return "dicom"
    return None
