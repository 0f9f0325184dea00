"""Chunked volumes on disk: OME-Zarr (OME-NGFF 0.4 on Zarr format 2), the volume store that
no stage has to hold whole.

Layout of ``<name>.ome.zarr/`` (a folder):

- a Zarr group whose ``.zattrs`` carry NGFF 0.4 ``multiscales``: axes ``z, y, x`` of type
  ``space`` in ``micrometer``; one dataset per level, ``"0"`` (full resolution), ``"1"``, ...;
  each with a ``scale`` transformation (the voxel size in µm, z y x) and, for the averaged-down
  levels, a ``translation`` (µm) that puts a coarse voxel's centre at the centre of the block
  of level-0 voxels it averages;
- each level an array ``(z, y, x)`` of the volume's dtype, chunked in a few slices by tiles.

napari (``napari-ome-zarr``) and Fiji (``File > Import > HDF5/N5/Zarr/OME-NGFF``) open it
with its voxel size.

Writing (:class:`OmeZarrWriter`, :func:`write_ome_zarr`): level 0 arrives in z order, a few
slices at a time (a volume slab's store, :func:`write_slab`, or an array), and every coarser
level is made in the same pass: level ``k`` is the block mean of level 0 over blocks of
``2**k`` samples per axis (an axis stops halving at one sample; partial edge blocks dropped,
as :func:`grindstack.imaging.block_mean`), rounded to the nearest integer and clipped for
integer types (the sums of integer samples are exact in float64, so the values are those of
a direct block mean of level 0), down to a largest side of at most :data:`COARSEST_PX` px or
:data:`MAX_LEVELS` levels. Nothing holds more than a few slices of level 0. Chunks of
:data:`CHUNK_ZYX` (clipped to the shape), Blosc lz4 with byte shuffle, ``/``-separated chunk
keys (NGFF 0.4). The folder is written under a temporary sibling name and renamed at the end.

:func:`stream_tiff` and :func:`stream_nrrd` write the TIFF (Fiji) and NRRD (3D Slicer)
exports from a level, a few slices at a time: the bytes of
:func:`grindstack.io.write_volume_tiff` and :func:`grindstack.io.write_volume_nrrd`.

Layer: files (beside :mod:`grindstack.io`): it imports nothing of grindstack above it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import zarr
from numcodecs import Blosc

from grindstack.io import InputError, write_volume_nrrd_planes, write_volume_tiff_pages

__all__ = ["level_spacing_um", "open_level", "open_volume", "read_slab", "slab_writer", "stacked_shape",
           "stream_nrrd", "stream_tiff", "volume_display", "write_ome_zarr", "z_blocks"]

NGFF_VERSION = "0.4"
#: Chunk shape (z, y, x) of every level, clipped to the level's shape.
CHUNK_ZYX = (8, 512, 512)
#: Levels are added while the largest side exceeds this (px) ...
COARSEST_PX = 256
#: ... up to this many levels in all (level 0 included).
MAX_LEVELS = 6
#: The group attribute holding grindstack's own display metadata (window, value units).
DISPLAY_ATTR = "grindstack"


def _multiscales(path: Path) -> dict:
    """The first ``multiscales`` entry of an OME-Zarr group (an :class:`InputError` naming
    the folder when there is none)."""
    try:
        group = zarr.open_group(str(path), mode="r")
    except (FileNotFoundError, zarr.errors.GroupNotFoundError, ValueError) as e:
        raise InputError(f"{path}: not an OME-Zarr volume ({e}); rebuild it (snakemake --forcerun volume)") from None
    ms = group.attrs.get("multiscales")
    if not ms:
        raise InputError(f"{path}: an OME-Zarr group without 'multiscales' metadata; rebuild it")
    return ms[0]


def level_spacing_um(path: Path) -> list[tuple[float, float, float]]:
    """The voxel size ``(z, y, x)`` in µm of each level, finest first."""
    out = []
    for ds in _multiscales(Path(path))["datasets"]:
        scale = next(t["scale"] for t in ds["coordinateTransformations"] if t["type"] == "scale")
        out.append(tuple(float(v) for v in scale))
    return out


def open_level(path: Path, level: int = 0) -> zarr.Array:
    """One level of an OME-Zarr volume, opened read-only: a ``(z, y, x)`` array whose slices
    (``arr[a:b]``) read only the chunks they touch."""
    ms = _multiscales(Path(path))
    datasets = ms["datasets"]
    if not 0 <= level < len(datasets):
        raise InputError(f"{path}: has {len(datasets)} level(s), no level {level}")
    return zarr.open_array(str(Path(path) / datasets[level]["path"]), mode="r")


def open_volume(path: Path, level: int = 0) -> tuple[zarr.Array, tuple[float, float, float]]:
    """``(array, spacing_um_zyx)`` of one level of an OME-Zarr volume."""
    return open_level(path, level), level_spacing_um(path)[level]


def volume_display(path: Path) -> tuple[tuple[float, float] | None, str | None]:
    """The display window and value units an OME-Zarr volume was written with (tomographic
    volumes; ``(None, None)`` for photographs'), as :func:`grindstack.io.read_volume_display`
    gives them for the TIFF."""
    _multiscales(Path(path))
    meta = zarr.open_group(str(path), mode="r").attrs.get(DISPLAY_ATTR) or {}
    window = meta.get("window")
    return (tuple(float(v) for v in window) if window else None), meta.get("values")


# ----------------------------------------------------------------------------- writing


def chunks_of(shape: Sequence[int]) -> tuple[int, ...]:
    """The chunk shape of a level: :data:`CHUNK_ZYX` clipped to ``shape`` (at least 1)."""
    return tuple(max(1, min(int(c), int(n))) for c, n in zip(CHUNK_ZYX, shape, strict=True))


def level_factors(shape: Sequence[int]) -> list[tuple[int, int, int]]:
    """The block size ``(fz, fy, fx)`` (level-0 voxels per voxel) of each level, finest first.

    Every level halves each axis that still has 2 samples or more, until the largest side is at
    most :data:`COARSEST_PX` or there are :data:`MAX_LEVELS` levels.

    Parameters
    ----------
    shape : (int, int, int)
        Level 0's shape ``(z, y, x)``.
    """
    factors = [(1, 1, 1)]
    while len(factors) < MAX_LEVELS:
        f = factors[-1]
        if max(n // k for n, k in zip(shape, f, strict=True)) <= COARSEST_PX:
            break
        factors.append(tuple(k * 2 if n // (k * 2) >= 1 else k for n, k in zip(shape, f, strict=True)))
    return factors


def level_transforms(spacing_um: Sequence[float], factor: Sequence[int]) -> list[dict]:
    """The NGFF 0.4 ``coordinateTransformations`` of a level: its voxel size (µm) and, for a
    coarse level, the translation (µm) from level 0's first voxel centre to the centre of the
    block the coarse voxel averages.

    Parameters
    ----------
    spacing_um : (float, float, float)
        Level 0's voxel size ``(z, y, x)``, µm.
    factor : (int, int, int)
        The level's block size (:func:`level_factors`).
    """
    out = [{"type": "scale", "scale": [float(s) * k for s, k in zip(spacing_um, factor, strict=True)]}]
    if any(k > 1 for k in factor):
        out.append({"type": "translation",
                    "translation": [(k - 1) / 2 * float(s) for s, k in zip(spacing_um, factor, strict=True)]})
    return out


def _compressor() -> Blosc:
    return Blosc(cname="lz4", clevel=5, shuffle=Blosc.SHUFFLE)


def _create_array(group: zarr.Group, name: str, shape: Sequence[int], dtype) -> zarr.Array:
    return group.create_array(name, shape=tuple(int(n) for n in shape), chunks=chunks_of(shape), dtype=np.dtype(dtype),
                              compressors=_compressor(), chunk_key_encoding={"name": "v2", "separator": "/"},
                              fill_value=0)


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; it replaces ``path`` only if the block
    completes (a killed job leaves no half-written store under the final name)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_UMASK)
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / "x")
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def _rounded(mean: np.ndarray, dtype: np.dtype) -> np.ndarray:
    if dtype.kind in "ui":
        info = np.iinfo(dtype)
        return np.clip(np.rint(mean), info.min, info.max).astype(dtype)
    return mean.astype(dtype)


def _xy_sums(a: np.ndarray, by: int, bx: int) -> np.ndarray:
    """Block sums (float64: exact for integer samples) over ``by`` x ``bx`` px, partial blocks dropped."""
    ny, nx = a.shape[0] // by, a.shape[1] // bx
    if by == bx == 1:
        return a.astype(np.float64)
    return a[: ny * by, : nx * bx].reshape(ny, by, nx, bx).sum(axis=(1, 3), dtype=np.float64)


class _Level:
    """One level being written: the z sums of its current block and the slices not yet written
    (less than a chunk)."""

    def __init__(self, array: zarr.Array, factor: tuple[int, int, int]):
        self.array, self.factor = array, factor
        self.n_voxels = factor[0] * factor[1] * factor[2]
        self.acc: np.ndarray | None = None
        self.count = 0
        self.pending = np.empty((array.chunks[0], *array.shape[1:]), array.dtype)  # the current chunk run
        self.n_pending = 0
        self.written = 0

    def add(self, sums: np.ndarray, dtype: np.dtype) -> None:
        """Add the block sums (level 0: the slice itself) of the next level-0 slice."""
        if self.written + self.n_pending >= self.array.shape[0]:
            return  # the trailing level-0 slices of a partial z block
        if self.n_voxels == 1:
            self._push(sums)
            return
        if self.acc is None:
            self.acc = sums.copy()
        else:
            self.acc += sums
        self.count += 1
        if self.count == self.factor[0]:
            self._push(_rounded(self.acc / self.n_voxels, dtype))
            self.acc, self.count = None, 0

    def _push(self, plane: np.ndarray) -> None:
        self.pending[self.n_pending] = plane
        self.n_pending += 1
        if self.n_pending == self.pending.shape[0]:
            self.flush()

    def flush(self) -> None:
        """Write the slices made so far."""
        if self.n_pending:
            self.array[self.written:self.written + self.n_pending] = self.pending[:self.n_pending]
            self.written += self.n_pending
            self.n_pending = 0


class OmeZarrWriter:
    """An OME-Zarr volume (NGFF 0.4, Zarr format 2) written from level 0's slices in z order.

    Use as a context manager; :meth:`write` takes the next slices (any number); leaving the
    block writes the metadata and renames the folder into place (an error leaves nothing).

    Parameters
    ----------
    path : Path
        The ``<name>.ome.zarr`` folder.
    shape : (int, int, int)
        Level 0's shape ``(z, y, x)``.
    dtype : numpy dtype
        The voxels' type (every level keeps it).
    spacing_um : (float, float, float)
        Level 0's voxel size ``(z, y, x)``, µm.
    window, values : optional
        Display window and value units (tomography), kept in the group's ``grindstack`` attrs.
    """

    def __init__(self, path: Path, shape: Sequence[int], dtype, spacing_um: Sequence[float], *,
                 window: tuple[float, float] | None = None, values: str | None = None):
        self.path, self.shape, self.dtype = Path(path), tuple(int(n) for n in shape), np.dtype(dtype)
        self.spacing = tuple(float(s) for s in spacing_um)
        self.factors = level_factors(self.shape)
        self.display = {"window": [float(v) for v in window] if window is not None else None, "values": values}
        self._z = 0

    def __enter__(self) -> OmeZarrWriter:
        self._atomic = atomic_dir(self.path)
        self._tmp = self._atomic.__enter__()
        self.group = zarr.open_group(str(self._tmp), mode="w", zarr_format=2)
        self.levels = [_Level(_create_array(self.group, str(k), self.level_shape(k), self.dtype), f)
                       for k, f in enumerate(self.factors)]
        return self

    def level_shape(self, k: int) -> tuple[int, int, int]:
        """Shape ``(z, y, x)`` of level ``k``."""
        return tuple(n // f for n, f in zip(self.shape, self.factors[k], strict=True))

    def write(self, block: np.ndarray) -> None:
        """Add the next slices ``(n, y, x)`` of level 0."""
        block = np.asarray(block)
        if block.ndim != 3 or block.shape[1:] != self.shape[1:] or self._z + block.shape[0] > self.shape[0]:
            raise ValueError(f"{self.path}: slices {block.shape} do not continue a volume of {self.shape} at z {self._z}")
        for plane in block.astype(self.dtype, copy=False):
            self.levels[0].add(plane, self.dtype)
            sums, prev = plane, (1, 1, 1)
            for level, f in zip(self.levels[1:], self.factors[1:], strict=True):
                sums = _xy_sums(sums, f[1] // prev[1], f[2] // prev[2])
                level.add(sums, self.dtype)
                prev = f
        self._z += block.shape[0]

    def metadata(self) -> list[dict]:
        """The NGFF datasets: ``path`` and ``coordinateTransformations`` of each level."""
        return [{"path": str(k), "coordinateTransformations": level_transforms(self.spacing, f)}
                for k, f in enumerate(self.factors)]

    def levels_info(self) -> list[dict]:
        """Per level: ``path``, ``shape_zyx``, ``scale_um_zyx`` and ``translation_um_zyx``."""
        out = []
        for k, f in enumerate(self.factors):
            ts = level_transforms(self.spacing, f)
            out.append({"path": str(k), "shape_zyx": list(self.level_shape(k)), "scale_um_zyx": ts[0]["scale"],
                        "translation_um_zyx": ts[1]["translation"] if len(ts) > 1 else [0.0, 0.0, 0.0]})
        return out

    def _finish(self) -> None:
        # ome-zarr only writes the multiscales metadata here: imported on the first volume
        # finished, not by every job that imports this module (~2 s of CPU at start-up)
        from ome_zarr.format import FormatV04
        from ome_zarr.writer import write_multiscales_metadata

        if self._z != self.shape[0]:
            raise ValueError(f"{self.path}: {self._z} of {self.shape[0]} slices were written")
        for level in self.levels:
            level.flush()
        axes = [{"name": a, "type": "space", "unit": "micrometer"} for a in "zyx"]
        write_multiscales_metadata(self.group, self.metadata(), fmt=FormatV04(), axes=axes,
                                   name=self.path.name.split(".")[0])
        if self.display["window"] is not None or self.display["values"] is not None:
            self.group.attrs[DISPLAY_ATTR] = self.display

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                self._finish()
        except BaseException as e:
            self._atomic.__exit__(type(e), e, e.__traceback__)
            raise
        return bool(self._atomic.__exit__(exc_type, exc, tb))


def z_blocks(source, step: int | None = None) -> Iterator[np.ndarray]:
    """The slices of a volume a few at a time, in z order: ``source`` is one array (numpy or
    Zarr) or a sequence of them stacked along z (the slabs of a volume).

    Parameters
    ----------
    source : array or sequence of arrays ``(z, y, x)``
        Read ``step`` slices at a time (default each array's z chunk, else 8).
    step : int, optional
        Slices per block.
    """
    arrays = [source] if hasattr(source, "shape") else list(source)
    for a in arrays:
        n = step or (a.chunks[0] if hasattr(a, "chunks") else CHUNK_ZYX[0])
        for z in range(0, a.shape[0], n):
            yield np.asarray(a[z:z + n])


def stacked_shape(source) -> tuple[tuple[int, int, int], np.dtype]:
    """Shape and dtype of :func:`z_blocks`' volume (the arrays must agree in y, x and type)."""
    arrays = [source] if hasattr(source, "shape") else list(source)
    if not arrays or any(a.shape[1:] != arrays[0].shape[1:] or a.dtype != arrays[0].dtype for a in arrays):
        raise InputError("the volume's slabs differ in size or type (or there are none); rebuild the slabs")
    return (sum(int(a.shape[0]) for a in arrays), *(int(n) for n in arrays[0].shape[1:])), np.dtype(arrays[0].dtype)


def write_ome_zarr(path: Path, source, spacing_um: Sequence[float], *, window: tuple[float, float] | None = None,
                   values: str | None = None) -> list[dict]:
    """Write an OME-Zarr volume from an array or from slabs, a few slices at a time.

    Parameters
    ----------
    path : Path
        The ``<name>.ome.zarr`` folder (written atomically).
    source : array or sequence of arrays ``(z, y, x)``
        Level 0 (see :func:`z_blocks`).
    spacing_um : (float, float, float)
        Voxel size ``(z, y, x)``, µm.
    window, values : optional
        Display window and value units (:func:`volume_display`).

    Returns
    -------
    list of dict
        Per level: ``path``, ``shape_zyx``, ``scale_um_zyx``, ``translation_um_zyx``.
    """
    shape, dtype = stacked_shape(source)
    with OmeZarrWriter(path, shape, dtype, spacing_um, window=window, values=values) as w:
        for block in z_blocks(source):
            w.write(block)
    return w.levels_info()


def stream_tiff(source, out_tif: Path, spacing_um: Sequence[float], *, window: tuple[float, float] | None = None,
                values: str | None = None) -> None:
    """The volume TIFF of :func:`grindstack.io.write_volume_tiff` (same bytes), written from a
    level (or slabs, :func:`z_blocks`) a few slices at a time.

    Parameters
    ----------
    source : array or sequence of arrays ``(z, y, x)``
        E.g. ``open_level(path, 0)``.
    out_tif : Path
        The TIFF.
    spacing_um : (float, float, float)
        Voxel size ``(z, y, x)``, µm.
    window, values : optional
        ImageJ display range and value units.
    """
    shape, dtype = stacked_shape(source)
    pages = (p for block in z_blocks(source) for p in block)
    write_volume_tiff_pages(out_tif, pages, shape, dtype, spacing_um, window=window, values=values)


def stream_nrrd(source, out_nrrd: Path, spacing_um: Sequence[float]) -> None:
    """The NRRD of :func:`grindstack.io.write_volume_nrrd` (same bytes), written from a level
    (or slabs, :func:`z_blocks`) a few slices at a time.

    Parameters
    ----------
    source : array or sequence of arrays ``(z, y, x)``
        E.g. ``open_level(path, 0)``.
    out_nrrd : Path
        The NRRD.
    spacing_um : (float, float, float)
        Voxel size ``(z, y, x)``, µm.
    """
    shape, dtype = stacked_shape(source)
    planes = (p for block in z_blocks(source) for p in block)
    write_volume_nrrd_planes(out_nrrd, planes, shape, dtype, spacing_um)


# ----------------------------------------------------------------------------- slab stores


@contextlib.contextmanager
def slab_writer(path: Path, shape: Sequence[int], dtype) -> Iterator[zarr.Array]:
    """A slab store being written: yields a plain Zarr (format 2) array ``(z, y, x)`` (chunks
    :func:`chunks_of`, Blosc lz4) to fill and give attrs; it gets its name only when the block
    completes (:func:`read_slab`).

    Parameters
    ----------
    path : Path
        The ``<slab>.zarr`` folder.
    shape : (int, int, int)
        The slab's slices of the volume (z may be 0: a last slab shorter than a z block).
    dtype : numpy dtype
        The voxels' type.
    """
    shape = tuple(int(n) for n in shape)
    with atomic_dir(Path(path)) as tmp:
        yield zarr.create_array(str(tmp), shape=shape, chunks=chunks_of(shape), dtype=np.dtype(dtype),
                                compressors=_compressor(), chunk_key_encoding={"name": "v2", "separator": "/"},
                                fill_value=0, zarr_format=2)


def write_slab(path: Path, planes: np.ndarray, attrs: dict) -> None:
    """A slab store of ``planes`` ``(z, y, x)`` with the JSON-able ``attrs`` (:func:`slab_writer`)."""
    planes = np.asarray(planes)
    with slab_writer(path, planes.shape, planes.dtype) as arr:
        if planes.size:
            arr[...] = planes
        arr.attrs.update(attrs)


def read_slab(path: Path) -> tuple[zarr.Array, dict]:
    """``(array, attrs)`` of a slab store of :func:`write_slab`, opened read-only."""
    try:
        arr = zarr.open_array(str(path), mode="r")
    except (FileNotFoundError, zarr.errors.ArrayNotFoundError, ValueError) as e:
        raise InputError(f"{path}: not a volume slab ({e}); rebuild it (snakemake --forcerun volume_slab)") from None
    return arr, dict(arr.attrs)
