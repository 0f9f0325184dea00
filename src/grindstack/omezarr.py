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

Layer: files (beside :mod:`grindstack.io`): it imports nothing of grindstack above it.
"""

from __future__ import annotations

from pathlib import Path

import zarr

from grindstack.io import InputError

NGFF_VERSION = "0.4"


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
