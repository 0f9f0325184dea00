"""Volume files: ImageJ hyperstack TIFFs calibrated in microns (Fiji) and gzip NRRDs (3D Slicer),
written whole or slice by slice to the same bytes, and read back.
"""

from __future__ import annotations

import io as io_module
import re
import zlib
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import nrrd
import numpy as np
import tifffile

from grindstack.io.images import InputError
from grindstack.io.writing import atomic_path


def _pixels_per_um(size_um: float) -> tuple[int, int]:
    """The TIFF resolution rational (pixels per µm) of a pixel size, exact for decimal
    sizes (a float 1/2000 would be stored as 2147484/4294967295, read back as 1999.9997)."""
    f = 1 / Fraction(str(float(size_um)))
    if f.numerator > 0xFFFFFFFF or f.denominator > 0xFFFFFFFF:
        f = f.limit_denominator(0xFFFFFFFF)
    return f.numerator, f.denominator


#: Volume types written: photographs' uint8/uint16, and tomography's int16 (HU) and float32.
VOLUME_DTYPES = (np.uint8, np.uint16, np.int16, np.float32)


def _check_volume(shape, dtype) -> None:
    if len(shape) != 3 or np.dtype(dtype) not in VOLUME_DTYPES:
        raise TypeError(f"volume must be 3-D uint8/uint16/int16/float32, got {tuple(shape)} {np.dtype(dtype)}")


def write_volume_tiff(path: Path, volume: np.ndarray, spacing_um_zyx: tuple[float, float, float], *,
                      window: tuple[float, float] | None = None, values: str | None = None) -> None:
    """Write a ``(z, y, x)`` volume as an ImageJ hyperstack TIFF that Fiji opens calibrated
    in microns (pixel width/height from the resolution tags, voxel depth from the ImageJ
    ``spacing``).

    Parameters
    ----------
    path : Path
        The TIFF (written atomically).
    volume : ndarray (z, y, x)
        uint8 or uint16 (photographs), int16 (CT in HU) or float32 (reconstructions).
    spacing_um_zyx : tuple of 3 float
        Voxel size, µm.
    window : (low, high), optional
        Display range in the volume's units (ImageJ ``min``/``max``: Fiji opens it so).
    values : str, optional
        The voxel values' units (e.g. ``HU``), stored as ImageJ metadata ``values``.
    """
    vol = np.ascontiguousarray(volume)
    _check_volume(vol.shape, vol.dtype)
    write_volume_tiff_pages(path, iter(vol), vol.shape, vol.dtype, spacing_um_zyx, window=window, values=values)


def write_volume_tiff_pages(path: Path, pages: Iterable[np.ndarray], shape: tuple[int, int, int], dtype,
                            spacing_um_zyx: tuple[float, float, float], *, window: tuple[float, float] | None = None,
                            values: str | None = None) -> None:
    """:func:`write_volume_tiff` from the volume's slices, one at a time (the same bytes; the
    volume is never held). Above 4 GB tifffile writes ImageJ's own large-stack layout (one
    IFD, the slices contiguous after it), which Fiji opens natively.

    Parameters
    ----------
    path : Path
        The TIFF (written atomically).
    pages : iterable of ndarray (y, x)
        The ``shape[0]`` slices in z order, each of ``dtype``.
    shape : (int, int, int)
        The volume's shape ``(z, y, x)``.
    dtype : numpy dtype
        One of :data:`VOLUME_DTYPES`.
    spacing_um_zyx, window, values :
        As for :func:`write_volume_tiff`.
    """
    _check_volume(shape, dtype)
    sz, sy, sx = (float(v) for v in spacing_um_zyx)
    metadata = {"spacing": sz, "unit": "micron", "axes": "ZYX"}
    if window is not None:
        metadata.update(min=float(window[0]), max=float(window[1]))
    if values is not None:
        metadata["values"] = str(values)
    with atomic_path(path) as tmp:
        tifffile.imwrite(
            tmp,
            (np.ascontiguousarray(p, dtype=dtype) for p in pages),
            shape=tuple(int(v) for v in shape),
            dtype=np.dtype(dtype),
            imagej=True,
            resolution=(_pixels_per_um(sx), _pixels_per_um(sy)),
            metadata=metadata,
        )


def read_volume_display(path: Path) -> tuple[tuple[float, float] | None, str | None]:
    """The display window and value units stored by :func:`write_volume_tiff`.

    Parameters
    ----------
    path : Path
        A volume TIFF.

    Returns
    -------
    (window, values)
        ``(low, high)`` or None, and the units (``HU``, ``grey``) or None (photographs'
        volumes store neither).
    """
    with tifffile.TiffFile(Path(path)) as tf:
        meta = tf.imagej_metadata or {}
    window = (float(meta["min"]), float(meta["max"])) if "min" in meta and "max" in meta else None
    values = str(meta["values"]) if "values" in meta else None
    return window, values


def read_volume_tiff(path: Path) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Read a volume TIFF written by :func:`write_volume_tiff` (or any ImageJ stack).
    Returns ``(volume_zyx, (sz, sy, sx) in µm)``."""
    path = Path(path)
    with tifffile.TiffFile(path) as tf:
        vol = tf.asarray()
        meta = tf.imagej_metadata or {}
        page = tf.pages[0]
        unit = str(meta.get("unit", "micron")).lower()
        scale = {"micron": 1.0, "um": 1.0, "µm": 1.0, "\\u00b5m": 1.0, "mm": 1000.0, "nm": 1e-3}.get(unit)
        if scale is None:
            raise InputError(f"{path}: unknown length unit {unit!r} in the ImageJ metadata")

        def res(tag):
            t = page.tags.get(tag)
            if t is None:
                return 1.0
            num, den = t.value
            return den / num if num else 1.0

        # TIFF stores resolution as a rational: round off its last-digit noise.
        sx, sy = round(res("XResolution") * scale, 6), round(res("YResolution") * scale, 6)
        sz = round(float(meta.get("spacing", 1.0)) * scale, 6)
    if vol.ndim == 2:
        vol = vol[None]
    return vol, (sz, sy, sx)


def write_volume_nrrd(path: Path, volume: np.ndarray, spacing_um_zyx: tuple[float, float, float]) -> None:
    """Write a ``(z, y, x)`` volume as NRRD for 3D Slicer: axes in x, y, z order, spacing
    in millimetres (Slicer's unit), gzip-compressed."""
    vol = np.ascontiguousarray(volume)
    write_volume_nrrd_planes(path, iter(vol), vol.shape, vol.dtype, spacing_um_zyx)


def _nrrd_header(shape: tuple[int, int, int], dtype, spacing_um_zyx) -> bytes:
    """The header :func:`write_volume_nrrd` writes, without pynrrd's time stamp (so that the
    same volume always gives the same bytes; provenance, with its time, is in the sidecar)."""
    sz, sy, sx = (float(v) / 1000.0 for v in spacing_um_zyx)
    header = {
        "space": "left-posterior-superior",
        "space directions": np.diag([sx, sy, sz]),
        "space origin": np.zeros(3),
        "space units": ["mm", "mm", "mm"],
        "kinds": ["domain", "domain", "domain"],
        "encoding": "gzip",
    }
    nz, ny, nx = (int(v) for v in shape)
    # pynrrd's own header fields (type, endian, dimension, sizes) from a zero-strided stand-in of
    # the (x, y, z) array: its shape and dtype are all they read
    stand_in = np.lib.stride_tricks.as_strided(np.zeros(1, dtype), shape=(nx, ny, nz), strides=(0, 0, 0))
    buf = io_module.BytesIO()
    nrrd.writer._write_header(buf, nrrd.writer._handle_header(stand_in, header, "F"))
    return re.sub(rb"\n# on [^\n]*\(GMT\)\.\n", b"\n", buf.getvalue(), count=1)


def write_volume_nrrd_planes(path: Path, planes: Iterable[np.ndarray], shape: tuple[int, int, int], dtype,
                             spacing_um_zyx: tuple[float, float, float]) -> None:
    """:func:`write_volume_nrrd` from the volume's slices, one at a time: pynrrd's header, then
    the slices (x fastest, then y, then z: the NRRD's Fortran order of ``(x, y, z)``) through one
    gzip stream at pynrrd's level 6. The bytes are those of the whole-array write: deflate's
    output does not depend on how its input is cut (checked by the tests).

    Parameters
    ----------
    path : Path
        The NRRD (written atomically).
    planes : iterable of ndarray (y, x)
        The ``shape[0]`` slices in z order.
    shape : (int, int, int)
        The volume's shape ``(z, y, x)``.
    dtype : numpy dtype
        The voxels' type.
    spacing_um_zyx : tuple of 3 float
        Voxel size, µm.
    """
    dtype = np.dtype(dtype)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(_nrrd_header(shape, dtype, spacing_um_zyx))
            gz = zlib.compressobj(6, zlib.DEFLATED, zlib.MAX_WBITS | 16)
            for plane in planes:
                fh.write(gz.compress(np.ascontiguousarray(plane, dtype=dtype).tobytes()))
            fh.write(gz.flush())


def read_volume_nrrd(path: Path) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Read an NRRD written by :func:`write_volume_nrrd`: ``(volume_zyx, spacing µm zyx)``."""
    data, header = nrrd.read(str(path), index_order="F")
    dirs = np.asarray(header["space directions"], dtype=float)
    sx, sy, sz = (float(np.linalg.norm(dirs[i])) * 1000.0 for i in range(3))
    return np.ascontiguousarray(np.transpose(data, (2, 1, 0))), (sz, sy, sx)
