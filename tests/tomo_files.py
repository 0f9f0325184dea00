"""Tomographic test files written by the field's own libraries: a DICOM CT series
(pydicom), NIfTI (nibabel), NRRD (pynrrd) and TIFF (tifffile), with known spacing and values."""

from __future__ import annotations

from pathlib import Path

import nibabel
import nrrd
import numpy as np
import tifffile
from pydicom.dataset import FileDataset, FileMetaDataset
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid


def write_dicom_series(folder: Path, hu: np.ndarray, spacing_mm_zyx, *, names=None, intercept: float = -1024.0,
                       positions_mm=None, window=None, series_uid: str | None = None,
                       drift_mm_yx=(0.0, 0.0), orientation=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0)) -> list[Path]:
    """Write ``hu`` (z, y, x; HU) as a CT series of uint16 pixels with RescaleIntercept.

    ``names`` gives each slice's file name (default slice order), ``positions_mm`` each
    slice's z position (default ``k * spacing``); ``drift_mm_yx`` moves slice k's
    ImagePositionPatient by ``k * drift`` in y and x (a gantry-tilted series), ``orientation``
    is the ImageOrientationPatient (row direction, then column direction)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    dz, dy, dx = (float(v) for v in spacing_mm_zyx)
    stored = np.asarray(hu, np.int32) - int(intercept)
    assert stored.min() >= 0 and stored.max() < 65536
    series_uid = series_uid or generate_uid()
    study_uid = generate_uid()
    out = []
    for k in range(hu.shape[0]):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        name = names[k] if names is not None else f"slice_{k:04d}.dcm"
        ds = FileDataset(str(folder / name), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID, ds.SOPInstanceUID = CTImageStorage, meta.MediaStorageSOPInstanceUID
        ds.Modality, ds.SeriesInstanceUID, ds.StudyInstanceUID = "CT", series_uid, study_uid
        ds.InstanceNumber = k + 1
        z = positions_mm[k] if positions_mm is not None else k * dz
        ds.ImagePositionPatient = [k * float(drift_mm_yx[1]), k * float(drift_mm_yx[0]), float(z)]
        ds.ImageOrientationPatient = [float(v) for v in orientation]
        ds.PixelSpacing = [dy, dx]
        ds.SliceThickness = dz
        ds.Rows, ds.Columns = hu.shape[1], hu.shape[2]
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
        ds.RescaleIntercept, ds.RescaleSlope = intercept, 1.0
        if window is not None:
            ds.WindowCenter, ds.WindowWidth = (window[0] + window[1]) / 2, window[1] - window[0]
        ds.PixelData = np.ascontiguousarray(stored[k].astype(np.uint16)).tobytes()
        ds.save_as(folder / name, enforce_file_format=True)
        out.append(folder / name)
    return out


def write_nifti(path: Path, vol_zyx: np.ndarray, spacing_mm_zyx, *, axes: str = "RAS") -> Path:
    """``vol_zyx`` as NIfTI (array axes x, y, z; pixdim in mm), in its own dtype.

    ``axes`` stores the same object another way: the file's axes i, j, k point along these
    world directions (``LAS``: i mirrored, a negative determinant; ``ARS``: i and j swapped),
    the voxels reordered to match, so every ``axes`` describes one object in the world."""
    dz, dy, dx = (float(v) for v in spacing_mm_zyx)
    data = np.transpose(vol_zyx, (2, 1, 0))  # (x, y, z) = RAS
    ornt = nibabel.orientations.axcodes2ornt(tuple(axes))
    to_file = nibabel.orientations.ornt_transform(nibabel.orientations.axcodes2ornt(("R", "A", "S")), ornt)
    data = nibabel.orientations.apply_orientation(data, to_file)
    affine = np.diag([dx, dy, dz, 1.0]) @ nibabel.orientations.inv_ornt_aff(to_file, vol_zyx.shape[::-1])
    img = nibabel.Nifti1Image(np.ascontiguousarray(data), affine)
    img.header.set_xyzt_units("mm")
    nibabel.save(img, str(path))
    return Path(path)


def write_nrrd(path: Path, vol_zyx: np.ndarray, spacing_mm_zyx) -> Path:
    """``vol_zyx`` as NRRD (axes x, y, z; space directions in mm)."""
    dz, dy, dx = (float(v) for v in spacing_mm_zyx)
    header = {"space": "left-posterior-superior", "space directions": np.diag([dx, dy, dz]),
              "space units": ["mm", "mm", "mm"], "kinds": ["domain"] * 3, "encoding": "gzip"}
    nrrd.write(str(path), np.ascontiguousarray(np.transpose(vol_zyx, (2, 1, 0))), header, index_order="F")
    return Path(path)


def box_volume(shape=(20, 24, 28), box=((4, 14), (5, 17), (6, 22)), inside=700, outside=-1000, dtype=np.int16):
    """A box of ``inside`` in ``outside`` (z, y, x index ranges, exclusive ends)."""
    vol = np.full(shape, outside, dtype)
    (z0, z1), (y0, y1), (x0, x1) = box
    vol[z0:z1, y0:y1, x0:x1] = inside
    return vol


def write_tiff_claiming(path: Path, height: int, width: int, dtype=np.int16, pages: int = 2) -> Path:
    """A tiny multi-page TIFF whose every page's header claims ``height`` x ``width`` pixels
    (a corrupt or malicious header: a few hundred bytes claiming gigabytes)."""
    tifffile.imwrite(path, np.zeros((pages, 2, 2), dtype))
    with tifffile.TiffFile(path, mode="r+") as tf:
        for page in tf.pages:
            page.tags["ImageWidth"].overwrite(width)
            page.tags["ImageLength"].overwrite(height)
            page.tags["RowsPerStrip"].overwrite(height)
    return Path(path)
