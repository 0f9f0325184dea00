"""OME-Zarr volumes for the tests (NGFF 0.4 on Zarr format 2, as the volume rule writes them:
level "0" the array, each further level averaged down by 2 on every axis)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from grindstack.imaging import block_mean


def write_omezarr(path: Path, volume: np.ndarray, spacing_um_zyx, *, levels: int = 2,
                  chunks=(8, 256, 256)) -> Path:
    """Write ``volume`` (z, y, x) with ``levels`` levels and its NGFF metadata; returns ``path``.

    Parameters
    ----------
    path : Path
        The ``.ome.zarr`` folder.
    volume : ndarray (z, y, x)
        Level 0.
    spacing_um_zyx : (dz, dy, dx)
        Voxel size of level 0 in µm.
    levels : int
        Number of levels (level k averaged down by 2**k, rounded to the volume's dtype).
    chunks : tuple
        Chunk shape (clipped to each level's shape).
    """
    group = zarr.open_group(str(path), mode="w", zarr_format=2)
    s0 = np.asarray(spacing_um_zyx, float)
    datasets, level = [], np.asarray(volume)
    for k in range(levels):
        if k:
            level = block_mean(level, 2, dtype=np.float32)
            level = np.rint(level).astype(volume.dtype) if np.issubdtype(volume.dtype, np.integer) else level
        arr = group.create_array(str(k), shape=level.shape, dtype=level.dtype,
                                 chunks=tuple(min(c, n) for c, n in zip(chunks, level.shape, strict=True)))
        arr[:] = level
        t = [{"type": "scale", "scale": (s0 * 2**k).tolist()}]
        if k:
            t.append({"type": "translation", "translation": (s0 * (2**k - 1) / 2).tolist()})
        datasets.append({"path": str(k), "coordinateTransformations": t})
    axes = [{"name": a, "type": "space", "unit": "micrometer"} for a in "zyx"]
    group.attrs["multiscales"] = [{"version": "0.4", "axes": axes, "datasets": datasets}]
    return Path(path)
