"""Tomographic inputs as they come: DICOM series, NIfTI, NRRD and multi-page TIFF.

A tomographic ``raw_dir`` is read once into a ``(z, y, x)`` volume in its own type
(int16 Hounsfield units, float32 reconstructions, uint16 grey) with its voxel spacing
from the file's header. The field's readers do the work: pydicom (DICOM), nibabel
(NIfTI), pynrrd (NRRD) and tifffile (ImageJ / OME TIFF).

Units: spacings are returned in µm, ``(z, y, x)``, whatever the file uses (DICOM and
NIfTI/NRRD are usually mm). Arrays are ``(z, y, x)``: x is the file's first (fastest)
image axis, the DICOM column / NRRD first axis; z is the slice axis. A NIfTI volume is
turned to RAS+ first (:func:`to_ras`: x right, y anterior, z superior), so a mirrored
affine does not mirror the object; a gantry-tilted DICOM series is resampled onto its true
geometry (:func:`shear_onto_grid`). What a reader changes is in ``TomoVolume.record``.

This module sits at the io layer: it imports only :mod:`grindstack.io` and third-party
libraries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import nrrd
import numpy as np
import tifffile

from grindstack.io import InputError, check_claimed_size, check_image_header, tomo_kind, visible_files


# The readers are imported on first use, not with this module: the workflow's planning
# (grindstack.project) imports it for the header probe, and pydicom and nibabel together
# would add about half a second to every `snakemake -n` of a project that has no CT at all.
def _pydicom():
    """The pydicom module (imported on first use, see above)."""
    import pydicom
    import pydicom.errors
    import pydicom.multival

    return pydicom


def _nibabel():
    """The nibabel module (imported on first use, see above)."""
    import nibabel
    import nibabel.orientations

    return nibabel


def _ndimage():
    """scipy.ndimage (imported on first use, see above: it adds ~0.4 s; only a gantry-tilted
    DICOM series needs it)."""
    import scipy.ndimage

    return scipy.ndimage


#: What ``tomography.gantry_tilt`` and ``tomography.non_finite`` accept (first: the default).
GANTRY_TILT_POLICIES = ("correct", "refuse")
NON_FINITE_POLICIES = ("refuse", "minimum")

#: Relative tolerance of spacing checks: sheet vs header, and even slice steps in a series.
SPACING_TOLERANCE = 0.01
#: µm per unit of length, for the unit names the formats use.
UM_PER_UNIT = {"mm": 1000.0, "millimeter": 1000.0, "millimetre": 1000.0, "um": 1.0, "µm": 1.0,
               "micron": 1.0, "micrometer": 1.0, "\\u00b5m": 1.0, "m": 1e6, "meter": 1e6, "nm": 1e-3,
               "cm": 1e4}


@dataclass(frozen=True)
class TomoVolume:
    """A tomographic volume as read from its file(s).

    Attributes
    ----------
    volume : ndarray (z, y, x) in the file's own type and units.
    spacing_um_zyx : voxel size in µm; None where the file has no spacing.
    kind : ``dicom``, ``nifti``, ``nrrd`` or ``tiff``.
    path : the ``raw_dir`` (folder of a DICOM series, else the file).
    files : the files read, in slice order.
    units : the voxel values' units (``HU`` for CT DICOM, else ``grey``).
    window : display range ``(low, high)`` in those units from the header, or None.
    notes : what was decided while reading (for the log).
    record : what the reader changed, for the volume's JSON (``gantry_tilt``, ``orientation``,
        ``non_finite``; each only where it applies).
    """

    volume: np.ndarray
    spacing_um_zyx: tuple[float, float, float] | None
    kind: str
    path: Path
    files: tuple[Path, ...]
    units: str = "grey"
    window: tuple[float, float] | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)
    record: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- DICOM


def _slice_normal(ds) -> np.ndarray | None:
    iop = getattr(ds, "ImageOrientationPatient", None)
    if iop is None or len(iop) != 6:
        return None
    row, col = np.asarray(iop[:3], float), np.asarray(iop[3:], float)
    n = np.cross(row, col)
    return n / np.linalg.norm(n) if np.linalg.norm(n) > 0 else None


def _dicom_position_mm(ds, normal: np.ndarray | None) -> float | None:
    ipp = getattr(ds, "ImagePositionPatient", None)
    if ipp is None or normal is None:
        return None
    return float(np.dot(np.asarray(ipp, float), normal))


def _read_dicom_files(files: list[Path]) -> list[tuple[Path, object]]:
    out = []
    for f in files:
        try:
            out.append((f, _pydicom().dcmread(f)))
        except (_pydicom().errors.InvalidDicomError, OSError, ValueError, EOFError) as e:
            raise InputError(f"{f}: not a readable DICOM file ({e}); move it out of the DICOM series folder") from None
    return out


def _check_one_series(folder: Path, datasets) -> None:
    series = {}
    for f, ds in datasets:
        series.setdefault(str(getattr(ds, "SeriesInstanceUID", "")), []).append(f.name)
    if len(series) > 1:
        shown = "; ".join(f"{uid or '(no UID)'}: {len(n)} files, e.g. {n[0]}" for uid, n in series.items())
        raise InputError(f"{folder}: holds {len(series)} DICOM series ({shown}); give each series a folder of its own")
    shapes = {(int(ds.Rows), int(ds.Columns)) for _, ds in datasets}
    if len(shapes) > 1:
        raise InputError(f"{folder}: the DICOM slices have different sizes {sorted(shapes)}; a series has one size")


def _order_dicom(folder: Path, datasets) -> tuple[list, list[float] | None, str]:
    """The series in slice order (positions along the slice normal; else InstanceNumber)."""
    normal = _slice_normal(datasets[0][1])
    pos = [_dicom_position_mm(ds, normal) for _, ds in datasets]
    if None not in pos:
        order = np.argsort(pos, kind="stable")
        return [datasets[i] for i in order], [pos[i] for i in order], "ImagePositionPatient"
    numbers = [getattr(ds, "InstanceNumber", None) for _, ds in datasets]
    if None in numbers:
        raise InputError(f"{folder}: the DICOM files have neither ImagePositionPatient/ImageOrientationPatient nor "
                         "InstanceNumber, so their order is unknown; export the series with positions")
    order = np.argsort([int(n) for n in numbers], kind="stable")
    return [datasets[i] for i in order], None, "InstanceNumber"


def check_even_steps(positions_mm: list[float], names: list[str], where: Path) -> float:
    """The slice step of a series (mm), or an error naming the slices of a gap or uneven step.

    Parameters
    ----------
    positions_mm : list of float
        Slice positions along the slice normal, ascending, in mm.
    names : list of str
        The slices' file names, in the same order.
    where : Path
        The series folder (for the message).

    Returns
    -------
    float
        The median step in mm.
    """
    steps = np.diff(np.asarray(positions_mm, float))
    if steps.size == 0:
        raise InputError(f"{where}: a DICOM series needs at least 2 slices")
    dup = [f"{names[i]} and {names[i + 1]}" for i in np.flatnonzero(steps <= 1e-6)]
    if dup:
        raise InputError(f"{where}: slices at the same position: {'; '.join(dup[:5])}; remove the duplicates")
    step = float(np.median(steps))
    bad = np.flatnonzero(np.abs(steps - step) > SPACING_TOLERANCE * step)
    if bad.size:
        shown = "; ".join(f"{names[i]} -> {names[i + 1]}: {steps[i]:.4g} mm" for i in bad[:5])
        raise InputError(f"{where}: the slice positions are not evenly spaced (step {step:.4g} mm; {shown}); "
                         "a slice is missing or the series mixes spacings: export the complete series")
    return step


def _dicom_dtype(stored: np.dtype, slope: float, intercept: float, lo: int, hi: int) -> np.dtype:
    """The smallest type that holds ``stored * slope + intercept`` exactly (float32 else)."""
    if slope != int(slope) or intercept != int(intercept):
        return np.dtype(np.float32)
    a, b = sorted((lo * slope + intercept, hi * slope + intercept))
    for dt in (stored, np.dtype(np.int16), np.dtype(np.int32)):
        info = np.iinfo(dt)
        if info.min <= a and b <= info.max:
            return np.dtype(dt)
    return np.dtype(np.float32)


def _dicom_window(ds) -> tuple[float, float] | None:
    c, w = getattr(ds, "WindowCenter", None), getattr(ds, "WindowWidth", None)
    if c is None or w is None:
        return None
    c = float(c[0] if isinstance(c, _pydicom().multival.MultiValue) else c)
    w = float(w[0] if isinstance(w, _pydicom().multival.MultiValue) else w)
    return (c - w / 2, c + w / 2) if w > 0 else None


def _rescale_of(ordered) -> tuple[float, float]:
    """The series' common (RescaleSlope, RescaleIntercept), or an error naming the file that differs."""
    scales = [(float(ds.get("RescaleSlope", 1) or 1), float(ds.get("RescaleIntercept", 0) or 0)) for _, ds in ordered]
    for (f, _), sc in zip(ordered, scales, strict=True):
        if sc != scales[0]:
            raise InputError(f"{f}: its RescaleSlope/RescaleIntercept {sc} differ from {ordered[0][0].name}'s "
                             f"{scales[0]}; the series has no common value scale")
    return scales[0]


def _decoded(f: Path, ds) -> np.ndarray:
    """One file's pixel data, or an error naming the file and its transfer syntax."""
    try:
        return ds.pixel_array
    except (NotImplementedError, RuntimeError, ValueError, AttributeError) as e:
        syntax = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
        name = getattr(syntax, "name", syntax) or "unknown"
        raise InputError(f"{f}: its pixel data cannot be decoded (transfer syntax {name}: {e}); export the series "
                         "uncompressed, or install the pydicom decoder plugin the message names") from None


def _pixels_int16(ordered, intercept: int) -> np.ndarray | None:
    """Fast path (slope 1, whole intercept): every slice decoded straight into one int16
    array with the intercept added, or None when a value does not fit int16."""
    first = ordered[0][1]
    out = np.empty((len(ordered), int(first.Rows), int(first.Columns)), np.int16)
    for k, (f, ds) in enumerate(ordered):
        a = _decoded(f, ds)
        lo, hi = int(a.min()), int(a.max())
        if a.dtype.kind not in "iu" or lo + intercept < -32768 or hi + intercept > 32767:
            return None
        if a.dtype.itemsize <= 2 and hi <= 32767:  # the stored values are int16 values too
            np.add(a.view(np.int16) if a.dtype == np.uint16 else a, np.int16(intercept), out=out[k],
                   casting="unsafe")
        else:
            np.add(a, np.int64(intercept), out=out[k], casting="unsafe")
    return out


def _dicom_pixels(ordered) -> np.ndarray:
    """The slices' pixel data stacked and rescaled (RescaleSlope/Intercept) in a type
    that keeps the values exactly: int16 when they fit (CT in HU), else a wider integer
    or float32."""
    slope, intercept = _rescale_of(ordered)
    if slope == 1 and intercept == int(intercept):
        out = _pixels_int16(ordered, int(intercept))
        if out is not None:
            return out
    raw = np.stack([_decoded(f, ds) for f, ds in ordered])
    if slope == 1 and intercept == 0:
        return raw
    dt = _dicom_dtype(raw.dtype, slope, intercept, int(raw.min()), int(raw.max()))
    out = raw.astype(dt)
    if slope != 1:
        out *= dt.type(slope)
    if intercept:
        out += dt.type(intercept)
    return out


def dicom_claim(ds) -> tuple[int, str]:
    """The bytes of pixel data one DICOM file's header claims (Rows × Columns ×
    SamplesPerPixel × BitsAllocated × NumberOfFrames), and that claim in words."""
    rows, cols = int(ds.Rows), int(ds.Columns)
    spp, bits = int(ds.get("SamplesPerPixel", 1) or 1), int(ds.get("BitsAllocated", 16) or 16)
    frames = int(ds.get("NumberOfFrames", 1) or 1)
    words = f"{rows}×{cols} pixels × {spp} sample(s) × {bits} bits" + (f" × {frames} frames" if frames > 1 else "")
    if spp == 3 and str(ds.get("PhotometricInterpretation", "")) == "YBR_FULL_422":
        spp = 2  # chroma subsampled 2:1 in rows: 2 samples per pixel on average
    return -(-rows * cols * spp * bits * frames // 8), words


def _pixel_bytes(ds) -> int | None:
    """Length of a dataset's pixel data element (bytes), None when it has none."""
    for tag in ("PixelData", "FloatPixelData", "DoubleFloatPixelData"):
        if tag in ds:
            return len(ds[tag].value or b"")
    return None


def check_dicom_claims(where: Path, datasets, data_bytes, n_slices: int) -> None:
    """Before any pixel is decoded or allocated: every file holds the pixel data its header
    claims (uncompressed transfer syntaxes; compressed data have no fixed length), and the
    series' claimed size is within :func:`grindstack.io.image_size_limit_mb`.

    Parameters
    ----------
    where : Path
        The series folder.
    datasets : list of (Path, Dataset)
        The files, read (the pixel data may be left out).
    data_bytes : list of int or None
        Bytes of pixel data each file holds (at most: its file size), None where unknown.
    n_slices : int
        Slices of the series.
    """
    for (f, ds), have in zip(datasets, data_bytes, strict=True):
        need, words = dicom_claim(ds)
        syntax = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
        native = syntax is None or not _pydicom().uid.UID(syntax).is_encapsulated
        if have is not None and native and have < need:
            raise InputError(f"{f}: its header claims {words} = {need:,} bytes of pixel data, but the file holds "
                             f"only {have:,} bytes; it is truncated or its Rows/Columns are wrong: export the series again")
    need, words = dicom_claim(datasets[0][1])
    check_claimed_size(where, need * n_slices, f"{n_slices} slices of {words}",
                       "export the series again (its Rows/Columns may be wrong), or a cropped or binned copy")


def inplane_offsets_mm(ordered) -> np.ndarray | None:
    """Each slice's ImagePositionPatient relative to the first's, in the image plane.

    Parameters
    ----------
    ordered : list of (Path, Dataset)
        The series in slice order.

    Returns
    -------
    ndarray (n, 2) or None
        mm along the column direction (y, down the rows) and the row direction (x); zero for
        a series stacked straight along its slice normal; None without positions.
    """
    iop = getattr(ordered[0][1], "ImageOrientationPatient", None)
    ipps = [getattr(ds, "ImagePositionPatient", None) for _, ds in ordered]
    if iop is None or len(iop) != 6 or any(p is None or len(p) != 3 for p in ipps):
        return None
    row, col = np.asarray(iop[:3], float), np.asarray(iop[3:], float)
    d = np.asarray(ipps, float) - np.asarray(ipps[0], float)
    return np.stack([d @ (col / np.linalg.norm(col)), d @ (row / np.linalg.norm(row))], axis=1)


def settle_gantry_tilt(where: Path, offsets_mm, positions_mm, pixel_mm_yx, policy: str):
    """The in-plane shift of each slice (px) that puts a gantry-tilted series on its true
    geometry, or an error naming the tilt (``policy`` ``refuse``).

    Parameters
    ----------
    where : Path
        The series folder.
    offsets_mm : ndarray (n, 2) or None
        :func:`inplane_offsets_mm`.
    positions_mm : list of float or None
        Slice positions along the slice normal, ascending.
    pixel_mm_yx : (float, float) or None
        PixelSpacing (row, column), mm.
    policy : str
        ``correct`` or ``refuse`` (``tomography.gantry_tilt``).

    Returns
    -------
    (shifts_px_yx, record, note)
        All None for a series stacked straight (offsets below 1 % of a pixel).
    """
    if offsets_mm is None or positions_mm is None:
        return None, None, None
    scale = np.asarray(pixel_mm_yx if pixel_mm_yx is not None else (1.0, 1.0), float)
    shifts = np.round(offsets_mm / scale, 6)
    if np.abs(shifts).max() <= SPACING_TOLERANCE:
        return None, None, None
    per_slice = (offsets_mm[-1] - offsets_mm[0]) / (len(offsets_mm) - 1)
    angle = math.degrees(math.atan2(float(np.hypot(*per_slice)), (positions_mm[-1] - positions_mm[0]) /
                                    (len(positions_mm) - 1)))
    words = (f"gantry-tilted by {angle:.2f}° (ImagePositionPatient moves {per_slice[0]:.4g} mm in y and "
             f"{per_slice[1]:.4g} mm in x per slice, off the slice normal)")
    if policy == "refuse" or pixel_mm_yx is None:
        fix = ("set tomography.gantry_tilt: correct to resample it onto the true geometry, or export it with the "
               "scanner's tilt correction" if pixel_mm_yx is not None else "it has no PixelSpacing to correct it "
               "with: export it with the scanner's tilt correction")
        raise InputError(f"{where}: the series is {words}, so its slices are sheared; {fix}")
    record = {"angle_deg": round(angle, 4), "corrected": True, "shift_mm_per_slice_yx": [round(float(v), 6) for v in
              per_slice], "method": "each slice shifted in its plane (linear interpolation) onto a grid holding "
              "every slice whole"}
    return shifts, record, f"{words}: each slice shifted in its plane onto the true geometry"


def shear_onto_grid(vol: np.ndarray, shifts_px_yx: np.ndarray, fill) -> tuple[np.ndarray, tuple[int, int]]:
    """Each slice moved in its plane by its shift, onto one grid that holds every slice whole.

    Parameters
    ----------
    vol : ndarray (z, y, x)
        The slices as stored.
    shifts_px_yx : ndarray (z, 2)
        Where each slice's first pixel lies on the true grid, px (y, x), slice 0's at 0.
    fill : number
        The value of the grid outside a slice (the background: the volume's minimum).

    Returns
    -------
    (volume, origin_px_yx)
        The volume in ``vol``'s type (linear interpolation, rounded for integers; values stay
        within the slices' range) and the grid's first pixel in slice 0's pixels (y, x).
    """
    shifts = np.asarray(shifts_px_yx, float)
    lo, hi = np.floor(shifts.min(axis=0)).astype(int), np.ceil(shifts.max(axis=0)).astype(int)
    shape = (vol.shape[1] + int(hi[0] - lo[0]), vol.shape[2] + int(hi[1] - lo[1]))
    out = np.empty((vol.shape[0], *shape), vol.dtype)
    for k in range(vol.shape[0]):
        moved = _ndimage().affine_transform(vol[k].astype(np.float32), np.ones(2), offset=lo - shifts[k],
                                            output_shape=shape, order=1, mode="grid-constant", cval=float(fill))
        out[k] = np.rint(moved) if vol.dtype.kind in "iu" else moved
    return out, (int(lo[0]), int(lo[1]))


def _dicom_step_mm(folder: Path, ordered, positions, notes: list[str]) -> float | None:
    """The slice step (mm): from the positions (checked even), else the header's."""
    if positions is not None:
        return check_even_steps(positions, [f.name for f, _ in ordered], folder)
    first = ordered[0][1]
    dz = getattr(first, "SpacingBetweenSlices", None) or getattr(first, "SliceThickness", None)
    notes.append("no slice positions: slice step from SpacingBetweenSlices/SliceThickness")
    return float(dz) if dz is not None else None


def read_dicom_series(folder: Path, *, gantry_tilt: str = "correct") -> TomoVolume:
    """Read a DICOM series (one folder) into a volume with its spacing.

    Parameters
    ----------
    folder : Path
        Folder of one series' files (any names; hidden and system files are skipped).
    gantry_tilt : str
        ``correct``: a gantry-tilted series (slice positions moving in the image plane) is
        resampled onto its true geometry (:func:`shear_onto_grid`); ``refuse``: an error
        naming the tilt angle.

    Returns
    -------
    TomoVolume
        Slices ordered by their position along the slice normal (not by file name); values
        rescaled to modality units (HU for CT) in int16 when they fit; spacing
        (slice step, PixelSpacing row, PixelSpacing column) in µm.
    """
    folder = Path(folder)
    datasets = _read_dicom_files(visible_files(folder))
    _check_one_series(folder, datasets)
    check_dicom_claims(folder, datasets, [_pixel_bytes(ds) for _, ds in datasets], len(datasets))
    ordered, positions, how = _order_dicom(folder, datasets)
    first = ordered[0][1]
    notes = [f"{len(ordered)} DICOM slices ordered by {how}"]
    dz_mm = _dicom_step_mm(folder, ordered, positions, notes)
    ps = getattr(first, "PixelSpacing", None)
    pixel_mm = None if ps is None else (float(ps[0]), float(ps[1]))
    spacing = None if pixel_mm is None or not dz_mm else (dz_mm * 1000.0, pixel_mm[0] * 1000.0, pixel_mm[1] * 1000.0)
    shifts, tilt, note = settle_gantry_tilt(folder, inplane_offsets_mm(ordered), positions, pixel_mm, gantry_tilt)
    vol = _dicom_pixels(ordered)
    record = {}
    if shifts is not None:
        vol, origin = shear_onto_grid(vol, shifts, vol.min())
        record["gantry_tilt"] = {**tilt, "grid_origin_px_yx": list(origin), "shape_zyx": list(vol.shape)}
        notes.append(f"{note} (grid {vol.shape[1]}x{vol.shape[2]} px, its first pixel at {origin} px of slice 0's)")
    units = "HU" if str(getattr(first, "Modality", "")).upper() == "CT" else "grey"
    return TomoVolume(vol, spacing, "dicom", folder, tuple(f for f, _ in ordered), units, _dicom_window(first),
                      tuple(notes), record)


# ----------------------------------------------------------------------------- NIfTI, NRRD, TIFF


def _um_per(unit, path: Path, default: str = "mm") -> float:
    u = str(unit or default).strip().lower()
    if u in ("unknown", ""):
        u = default
    if u not in UM_PER_UNIT:
        raise InputError(f"{path}: unknown length unit {unit!r} in the header; expected mm, um or m")
    return UM_PER_UNIT[u]


def _as_3d(data: np.ndarray, path: Path) -> np.ndarray:
    """An (x, y, z[, 1]) array as (x, y, z), or an error for other shapes."""
    a = np.asarray(data)
    while a.ndim > 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != 3:
        raise InputError(f"{path}: holds a {a.ndim}-D image of shape {a.shape}; grindstack reads 3-D volumes "
                         "(one channel, one time point)")
    return a


def _as_zyx(data: np.ndarray, path: Path) -> np.ndarray:
    """An (x, y, z[, 1]) array as (z, y, x)."""
    return np.ascontiguousarray(np.transpose(_as_3d(data, path), (2, 1, 0)))


def _nifti_affine(img) -> np.ndarray | None:
    """The header's voxel-to-world affine (the sform, else the qform), None where it sets neither."""
    for get in (img.get_sform, img.get_qform):
        affine, code = get(coded=True)
        if code and affine is not None and np.all(np.isfinite(affine)):
            return affine
    return None


def to_ras(data_xyz: np.ndarray, zooms_xyz, affine: np.ndarray) -> tuple[np.ndarray, tuple, dict, str]:
    """A NIfTI volume turned to RAS+ (nibabel's closest canonical orientation: x to the right,
    y anterior, z superior, as NIfTI viewers show it), so that a file with a mirrored axis
    (negative determinant) gives the object and not its mirror image.

    Parameters
    ----------
    data_xyz : ndarray (x, y, z)
        The voxels as stored (file axes i, j, k).
    zooms_xyz : tuple of 3 float
        Voxel size along i, j, k.
    affine : ndarray (4, 4)
        Voxel-to-world (RAS) affine of the header.

    Returns
    -------
    (data_xyz, zooms_xyz, record, note)
        Axes reversed and reordered (no resampling: an oblique affine is turned to its
        closest axes); the stored orientation (``LAS``, ...) and what was done.
    """
    orient = _nibabel().orientations
    ornt = orient.io_orientation(affine)
    stored = "".join(str(c) for c in orient.ornt2axcodes(ornt))
    det = float(np.linalg.det(affine[:3, :3]))
    record = {"stored": stored, "volume": "RAS", "determinant": "negative" if det < 0 else "positive",
              "reversed": [], "reordered": False}
    if stored == "RAS":
        return data_xyz, tuple(zooms_xyz), record, "orientation RAS+ (x right, y anterior, z superior) as stored"
    zooms = [0.0, 0.0, 0.0]
    for i, (axis, _) in enumerate(ornt):
        zooms[int(axis)] = float(zooms_xyz[i])
    record.update(reversed=["ijk"[i] for i in range(3) if ornt[i, 1] < 0],
                  reordered=bool(np.any(ornt[:, 0] != np.arange(3))))
    why = "a negative determinant: one axis mirrored" if det < 0 else "a positive determinant"
    note = (f"orientation {stored} ({why}) turned to RAS+ (x right, y anterior, z superior): file axes "
            f"{', '.join(record['reversed']) or 'none'} reversed{', axes reordered' if record['reordered'] else ''}")
    return orient.apply_orientation(data_xyz, ornt), tuple(zooms), record, note


def read_nifti(path: Path) -> TomoVolume:
    """Read a NIfTI volume (``.nii``, ``.nii.gz``) with nibabel.

    Parameters
    ----------
    path : Path
        The file. Voxel values are scaled by ``scl_slope``/``scl_inter`` when the header
        sets them (float then), else kept in their stored type; spacing from ``pixdim`` in
        the header's length unit (mm when unset).
    """
    path = Path(path)
    try:
        img = _nibabel().load(str(path))
    except Exception as e:  # noqa: BLE001 - nibabel raises several types for a bad file
        raise InputError(f"{path}: not a readable NIfTI file ({e}); export it again") from None
    data = _as_3d(np.asanyarray(img.dataobj), path)
    zooms = tuple(float(v) for v in img.header.get_zooms()[:3])
    affine = _nifti_affine(img)
    if affine is None:
        orientation = {"stored": None, "volume": "as stored"}
        note = "the header sets no orientation (sform_code and qform_code 0): read as stored, x = the file's i axis"
    else:
        data, zooms, orientation, note = to_ras(data, zooms, affine)
    vol = np.ascontiguousarray(np.transpose(data, (2, 1, 0)))
    dx, dy, dz = zooms
    scale = _um_per(img.header.get_xyzt_units()[0], path)
    spacing = (dz * scale, dy * scale, dx * scale) if min(dx, dy, dz) > 0 else None
    spacing = None if spacing is None else tuple(round(v, 4) for v in spacing)
    return TomoVolume(vol, spacing, "nifti", path, (path,), notes=(f"NIfTI {vol.shape} {vol.dtype}", note),
                      record={"orientation": orientation})


def read_nrrd(path: Path) -> TomoVolume:
    """Read an NRRD volume (``.nrrd``, or a detached ``.nhdr`` header) with pynrrd.

    Parameters
    ----------
    path : Path
        The file. Spacing from ``space directions`` (lengths of the axis vectors, in
        ``space units``, mm when unset) or ``spacings``.
    """
    path = Path(path)
    try:
        data, header = nrrd.read(str(path), index_order="F")
    except Exception as e:  # noqa: BLE001 - pynrrd raises several types for a bad file
        raise InputError(f"{path}: not a readable NRRD file ({e}); export it again") from None
    vol = _as_zyx(data, path)
    units = header.get("space units")
    scale = _um_per(units[0] if units is not None and len(units) else None, path)
    spacing = None
    if header.get("space directions") is not None:
        dirs = [np.asarray(d, float) for d in header["space directions"]]
        lengths = [float(np.linalg.norm(d)) for d in dirs if np.all(np.isfinite(d))]
        if len(lengths) >= 3:
            spacing = (lengths[2] * scale, lengths[1] * scale, lengths[0] * scale)
    elif header.get("spacings") is not None:
        sx, sy, sz = (float(v) for v in header["spacings"][:3])
        spacing = (sz * scale, sy * scale, sx * scale)
    return TomoVolume(vol, spacing, "nrrd", path, (path,), notes=(f"NRRD {vol.shape} {vol.dtype}",))


def tiff_spacing_um(tf: tifffile.TiffFile) -> tuple[float, float, float] | None:
    """The voxel size of an ImageJ or OME TIFF in µm ``(z, y, x)``, or None.

    Parameters
    ----------
    tf : tifffile.TiffFile
        The open file.
    """
    if tf.is_ome and tf.ome_metadata:
        meta = tifffile.xml2dict(tf.ome_metadata).get("OME", {}).get("Image", {})
        pixels = (meta[0] if isinstance(meta, list) else meta).get("Pixels", {})
        try:
            sizes = [float(pixels[f"PhysicalSize{a}"]) * _um_per(pixels.get(f"PhysicalSize{a}Unit", "µm"), Path(
                tf.filename), "um") for a in "ZYX"]
        except KeyError:
            return None
        return tuple(sizes)
    meta = tf.imagej_metadata
    if not meta or "spacing" not in meta:
        return None
    page = tf.pages[0]
    scale = _um_per(meta.get("unit", "micron"), Path(tf.filename), "um")
    xr, yr = (page.tags.get(t) for t in ("XResolution", "YResolution"))
    if xr is None or yr is None or not xr.value[0] or not yr.value[0]:
        return None
    return (round(float(meta["spacing"]) * scale, 6), round(yr.value[1] / yr.value[0] * scale, 6),
            round(xr.value[1] / xr.value[0] * scale, 6))


def read_tiff_stack(path: Path) -> TomoVolume:
    """Read a multi-page grey TIFF (any pixel type) with tifffile, spacing from its
    ImageJ or OME metadata.

    Parameters
    ----------
    path : Path
        The file.
    """
    path = Path(path)
    fix = "export the stack again (as a multi-page TIFF, NIfTI or NRRD file)"
    check_image_header(path, fix)  # the photo path's header checks (a header claiming more than the file holds)
    with tifffile.TiffFile(path) as tf:
        series = tf.series[0]
        check_claimed_size(path, int(np.prod(series.shape, dtype=np.int64)) * series.dtype.itemsize,
                           f"{' × '.join(str(v) for v in series.shape)} pixels of {series.dtype}", fix)
        vol = tf.asarray()
        spacing = tiff_spacing_um(tf)
    if vol.ndim != 3:
        raise InputError(f"{path}: is a {vol.ndim}-D TIFF of shape {vol.shape}; a tomographic TIFF is a grey "
                         "stack of pages (z, y, x): for colour pages fill the sheet columns slice_spacing_um and "
                         "pixel_size_um, so that its pages are read as photographs")
    return TomoVolume(np.ascontiguousarray(vol), spacing, "tiff", path, (path,), notes=(f"TIFF {vol.shape} {vol.dtype}",))


#: Bytes per voxel of NRRD's ``type`` names (for resource estimates).
NRRD_TYPE_BYTES = {**dict.fromkeys(("uchar", "signed char", "int8", "uint8", "char"), 1),
                   **dict.fromkeys(("short", "ushort", "int16", "uint16", "unsigned short", "short int"), 2),
                   **dict.fromkeys(("int", "uint", "int32", "uint32", "float", "unsigned int"), 4),
                   **dict.fromkeys(("double", "int64", "uint64", "longlong"), 8)}

READERS = {"dicom": read_dicom_series, "nifti": read_nifti, "nrrd": read_nrrd, "tiff": read_tiff_stack}


# ----------------------------------------------------------------------------- spacing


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
