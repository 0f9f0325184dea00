"""DICOM series: the files read and ordered along the slice normal, one series and even steps
checked, the header's claims checked before decoding, the pixels rescaled into one type, and a
gantry-tilted series resampled onto its true geometry (:func:`read_dicom_series`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from grindstack.io import InputError, check_claimed_size, visible_files
from grindstack.tomo.base import SPACING_TOLERANCE, TomoVolume, _ndimage, _pydicom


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


def read_dicom_series(folder: Path, *, gantry_tilt: str) -> TomoVolume:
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
