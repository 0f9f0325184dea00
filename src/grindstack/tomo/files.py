"""Single-file volumes: NIfTI (turned to RAS+, :func:`to_ras`), NRRD and multi-page TIFF (ImageJ /
OME spacing), and the bytes per voxel of NRRD's type names.
"""

from __future__ import annotations

from pathlib import Path

import nrrd
import numpy as np
import tifffile

from grindstack.io import InputError, check_claimed_size, check_image_header
from grindstack.tomo.base import UM_PER_UNIT, TomoVolume, _nibabel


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
