"""A volume read slab by slab, its grey levels and its average-down (pipeline steps 0 and 1).

An ndarray or a lazy volume (:func:`is_lazy`: an OME-Zarr level, a :class:`BlockMeanView`) is
read in slabs of :data:`SLAB_VOXELS` voxels (:func:`iter_slabs`) by every pass over its voxels;
:func:`grey_summary` and :func:`grey_sample` describe its grey levels (the no-surface message
quotes them), :func:`downsample_volume` averages it down.
"""

from __future__ import annotations

import numpy as np
from skimage.filters import threshold_otsu

from grindstack.imaging import block_mean
from grindstack.io import InputError

#: Voxels read at a time by every pass over a volume that touches voxels (grey levels,
#: occupancy box, boundary occupancy, level search; the results do not depend on it): the
#: slab budget. A pass over an OME-Zarr volume holds one slab of its voxels (uint8: 16 MB),
#: never the volume.
SLAB_VOXELS = 16_000_000



def is_lazy(volume) -> bool:
    """True for a volume read slab by slab on demand (a ``zarr.Array``, a
    :class:`BlockMeanView`): anything with ``shape``, ``dtype`` and slicing that is not an
    ndarray."""
    return not isinstance(volume, np.ndarray) and all(hasattr(volume, a) for a in ("shape", "dtype", "__getitem__"))


def slab_step(volume) -> int:
    """Slices of ``volume`` per slab of :data:`SLAB_VOXELS` voxels read (a
    :class:`BlockMeanView` reads ``factor³`` source voxels per voxel)."""
    per_slice = int(volume.shape[1]) * int(volume.shape[2]) * int(getattr(volume, "read_factor", 1))
    return max(1, SLAB_VOXELS // max(1, per_slice))


def iter_slabs(volume, step: int = 0):
    """``(z0, slab)`` of consecutive z-slabs ``volume[z0:z0 + step]`` (ndarray, zarr array or
    view); ``step`` 0 = :func:`slab_step`."""
    step = int(step) if step and step > 0 else slab_step(volume)
    for z0 in range(0, int(volume.shape[0]), step):
        yield z0, np.asarray(volume[z0 : z0 + step])


def _extremes(volume) -> tuple[float, float]:
    """``(min, max)`` of a volume, slab by slab."""
    lo, hi = np.inf, -np.inf
    for _, sub in iter_slabs(volume):
        lo, hi = min(lo, float(sub.min())), max(hi, float(sub.max()))
    return lo, hi


def _grey_pass(volume, max_samples: int):
    """One pass over the volume: ``(sample, min, max)`` of :func:`grey_sample`."""
    nz, ny, nx = (int(n) for n in volume.shape)
    per_slice = ny * nx
    step = max(1, (nz * per_slice) // max_samples)
    parts, lo, hi = [], np.inf, -np.inf
    for z0, sub in iter_slabs(volume):
        first = z0 * per_slice
        start = -(-first // step) * step - first  # the first sampled flat index in this slab
        parts.append(sub.reshape(-1)[start::step].copy())  # a copy: a view would keep the slab
        lo, hi = min(lo, float(sub.min())), max(hi, float(sub.max()))
    return np.concatenate(parts), lo, hi


def grey_sample(volume, max_samples: int = 2_000_000) -> np.ndarray:
    """Every ``step``-th voxel of the volume in C order (``volume.reshape(-1)[::step]``,
    ``step = max(1, size // max_samples)``), gathered slab by slab."""
    return _grey_pass(volume, max_samples)[0]


def grey_summary(volume, max_samples: int = 2_000_000) -> dict:
    """Grey-level summary of a volume (min, max, percentiles, Otsu threshold), computed
    on a regular subsample of at most ``max_samples`` voxels (:func:`grey_sample`); read
    slab by slab, in one pass (an ndarray, a ``zarr.Array`` or a :class:`BlockMeanView`)."""
    return summary_of_sample(*_grey_pass(volume, max_samples))


def summary_of_sample(sample: np.ndarray, vmin: float, vmax: float) -> dict:
    """:func:`grey_summary` of a sample of the volume's voxels and the volume's extremes."""
    p = np.percentile(sample, [1, 5, 50, 95, 99])
    try:
        otsu = float(threshold_otsu(sample))
    except ValueError:  # a single grey level
        otsu = float(sample[0])
    return {
        "min": vmin,
        "max": vmax,
        "p1": float(p[0]),
        "p5": float(p[1]),
        "p50": float(p[2]),
        "p95": float(p[3]),
        "p99": float(p[4]),
        "otsu": otsu,
    }


def _no_surface(volume, threshold: float, why: str) -> InputError:
    g = volume if isinstance(volume, dict) else grey_summary(volume)
    return InputError(
        f"threshold {threshold:g} gives {why}. The volume's grey levels span {g['min']:g}..{g['max']:g} "
        f"(1/5/50/95/99th percentiles {g['p1']:g}/{g['p5']:g}/{g['p50']:g}/{g['p95']:g}/{g['p99']:g}); "
        f"choose a threshold between the background and the fossil, e.g. Otsu's {g['otsu']:.4g} "
        "(threshold.value in the config or the specimen sheet)"
    )




# ----------------------------------------------------------------------------- average-down


class BlockMeanView:
    """A ``(z, y, x)`` volume averaged down by ``factor`` on every axis, computed on demand:
    ``view[z0:z1, y0:y1, x0:x1]`` reads only the source blocks under it
    (``source[z0*f:z1*f, y0*f:y1*f, x0*f:x1*f]``) and averages them as
    :func:`downsample_volume` does (float32, the same values: every block is averaged on
    its own). Trailing voxels that do not fill a whole block are dropped."""

    def __init__(self, source, factor: int):
        self.source = source
        self.factor = int(factor)
        self.shape = tuple(int(n) // self.factor for n in source.shape)
        self.dtype = np.dtype(np.float32)
        self.ndim = 3
        self.read_factor = self.factor**3  # source voxels read per voxel

    def __getitem__(self, key) -> np.ndarray:
        f = self.factor
        box, squeeze = view_box(key, self.shape, "BlockMeanView")
        out = block_mean(np.asarray(self.source[tuple(slice(a * f, b * f) for a, b in box)]), f, dtype=np.float32)
        return out.squeeze(axis=tuple(squeeze)) if squeeze else out


def view_box(key, shape: tuple[int, ...], view: str) -> tuple[list[tuple[int, int]], list[int]]:
    """The box a lazy volume view is asked for: ``key`` (ints and contiguous slices, missing
    axes whole) against its ``shape`` as ``[(start, stop)]`` per axis, and the axes an int
    asked for (to squeeze). A step other than 1 is an error naming ``view``."""
    key = key if isinstance(key, tuple) else (key,)
    key = key + (slice(None),) * (len(shape) - len(key))
    box, squeeze = [], []
    for axis, (k, n) in enumerate(zip(key, shape, strict=True)):
        if isinstance(k, (int, np.integer)):
            i = int(k) + n if k < 0 else int(k)
            k = slice(i, i + 1)
            squeeze.append(axis)
        start, stop, step = k.indices(n)
        if step != 1:
            raise ValueError(f"{view} takes contiguous slices only")
        box.append((start, max(start, stop)))
    return box, squeeze


def downsample_volume(volume, factor: int, chunk_blocks: int = 16):
    """Average down a ``(z, y, x)`` volume by an integral ``factor`` on every axis
    (``skimage.measure.block_reduce`` mean, float32 result). Trailing voxels that do not
    fill a whole block are dropped. The voxel ``(k, j, i)`` of the result is centred at
    ``((k + (f-1)/2) * f ...)`` original voxels, i.e. spacing ``f * s`` and an origin
    offset of ``(f - 1) / 2`` original voxels (:func:`mesh_specimen` applies it).
    Works in z-chunks so the float temporary stays small. A lazy volume (:func:`is_lazy`:
    a ``zarr.Array``) gives a :class:`BlockMeanView` of it, computed slab by slab when read.

    Parameters
    ----------
    volume : ndarray (nz, ny, nx) or zarr.Array
        Grey volume.
    factor : int
        Voxels averaged per axis (1 = the volume itself).
    chunk_blocks : int
        Blocks of ``factor`` slices averaged at a time.
    """
    f = int(factor)
    if f < 1:
        raise InputError(f"mesh.downsample must be an integer >= 1, not {factor!r}")
    if f == 1:
        return volume
    nz, ny, nx = (n // f for n in volume.shape)
    if min(nz, ny, nx) < 2:
        raise InputError(
            f"mesh.downsample {f} leaves fewer than 2 voxels on an axis of a {tuple(volume.shape)} volume"
        )
    if is_lazy(volume):
        return BlockMeanView(volume, f)
    out = np.empty((nz, ny, nx), np.float32)
    step = f * chunk_blocks
    for z0 in range(0, nz * f, step):
        z1 = min(z0 + step, nz * f)
        block = volume[z0:z1, : ny * f, : nx * f]
        out[z0 // f : z1 // f] = block_mean(block, f, dtype=np.float32)
    return out
