"""Isosurface meshes of a reconstructed volume, in millimetres.

Pipeline (:func:`mesh_specimen` runs all of it on files):

0. the volume is an ndarray (a TIFF read whole) or a lazy one read slab by slab
   (:func:`is_lazy`: an OME-Zarr level, ``zarr.Array``): every pass over its voxels (grey
   levels, occupancy box, boundary occupancy) reads slabs of :data:`SLAB_VOXELS`, so an
   OME-Zarr volume is never held whole; the files are the same bytes either way,
1. optional average-down of the volume (:func:`downsample_volume`; of a lazy volume a
   :class:`BlockMeanView`, averaged when read),
2. marching cubes at the threshold with the true anisotropic voxel spacing
   (:func:`isosurface`): vertex coordinates are ``(x, y, z)`` in mm =
   ``(column * sx, row * sy, slice * sz)``; faces wind counter-clockwise seen from
   outside (normals point out of the bright material). The volume is meshed in z-chunks
   cropped to the bounding box of above-threshold voxels (seams are welded exactly), so
   the memory needed is a small multiple of one chunk, not of the volume. With
   ``close_boundary`` the volume is padded by one voxel of background, so the surface is
   capped where the fossil meets the first/last ground slice or the crop's sides and the
   mesh is watertight (printable),
3. clean-up (:func:`clean_mesh`): islands enclosing less than ``min_island_mm3``, with
   fewer than ``min_island_faces`` faces or below ``min_island_fraction`` of the largest
   component's volume are removed, or only the ``keep_largest`` biggest components are
   kept,
4. shrink-free smoothing (:func:`smooth_mesh`, Taubin or HC Laplacian, pymeshlab),
5. decimation (:func:`decimate_mesh`, fast-simplification quadric collapse) with the
   surface deviation it introduced measured by pymeshlab's Hausdorff filter,
6. export (:func:`export_mesh`): binary PLY (optionally with vertex colours), binary
   STL, OBJ (all in mm) and glTF binary (``.glb``, :func:`export_glb`, several parts
   each with its own material).

glTF's unit is the metre and its up axis is +Y. The ``.glb`` vertex data are in mm in the
grindstack axes (accessor min/max therefore read in mm); every node carries
``scale = 0.001`` (mm -> m) and a rotation of -90 degrees about x (grindstack's +z, the
grinding direction, becomes glTF's +Y), so glTF viewers and Blender's importer show the
specimen upright and at its true size in metres.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

import fast_simplification
import numpy as np
import pymeshlab
from scipy.sparse import coo_matrix, diags
from scipy.sparse.csgraph import connected_components as graph_components
from scipy.spatial import cKDTree
from skimage.filters import threshold_otsu
from skimage.measure import marching_cubes

from grindstack.imaging import block_mean, block_origin_mm, read_threshold
from grindstack.io import InputError, atomic_path, read_volume_tiff, write_json
from grindstack.meshio import export_mesh
from grindstack.meshio import pymeshlab_meshset as _meshset
from grindstack.omezarr import open_volume
from grindstack.params import MeshParams
from grindstack.pieces import VolumeView, matrix_spread, piece_evidence, save_png, screen_compact, verdict
from grindstack.qc import Check, check, clear_failure_evidence, gate

MIN_FACES = 100  # a surface with fewer faces is treated as "no surface"
SMOOTH_METHODS = ("taubin", "hc", "none")


# ----------------------------------------------------------------------------- parts


# ----------------------------------------------------------------------------- grey levels


#: Voxels read at a time by every pass over a volume that touches voxels (grey levels,
#: occupancy box, boundary occupancy, level search; the results do not depend on it): the
#: slab budget. A pass over an OME-Zarr volume holds one slab of its voxels (uint8: 16 MB),
#: never the volume.
SLAB_VOXELS = 16_000_000

#: Voxels per marching-cubes chunk by default (:func:`chunk_ranges`): a chunk is held as
#: float32 (64 MB) with marching cubes' own arrays. The chunking sets the vertex order, so
#: changing it changes the files (not the surface).
MARCH_CHUNK_VOXELS = 16_000_000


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


# ----------------------------------------------------------------------------- volume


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
        key = key if isinstance(key, tuple) else (key,)
        key = key + (slice(None),) * (3 - len(key))
        f, src, squeeze = self.factor, [], []
        for axis, (k, n) in enumerate(zip(key, self.shape, strict=True)):
            if isinstance(k, (int, np.integer)):
                i = int(k) + n if k < 0 else int(k)
                k = slice(i, i + 1)
                squeeze.append(axis)
            start, stop, step = k.indices(n)
            if step != 1:
                raise ValueError("BlockMeanView takes contiguous slices only")
            src.append(slice(start * f, max(start, stop) * f))
        out = block_mean(np.asarray(self.source[tuple(src)]), f, dtype=np.float32)
        return out.squeeze(axis=tuple(squeeze)) if squeeze else out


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


# ----------------------------------------------------------------------------- isosurface


def level_for(volume: np.ndarray, threshold: float) -> float:
    """The marching-cubes level. For integer volumes and an integral threshold the level
    is ``threshold + 0.5``: it classifies the voxels exactly as ``volume > threshold``
    does, and no vertex falls on (or within float32 rounding of) a voxel corner, which
    would pinch the surface and make seams between z-chunks ambiguous. For float
    volumes the level is moved up by 1e-5 (relative) while some voxel equals it."""
    t = float(threshold)
    if np.issubdtype(volume.dtype, np.integer):
        return t + 0.5 if t == round(t) else t
    # float volumes (e.g. averaged down): step off grey levels that occur exactly
    # (marching cubes works in float32 and pinches the surface there)
    for _ in range(8):
        lv = np.float32(t)
        if not any(np.any(sub == lv) for _, sub in iter_slabs(volume)):
            break
        t = float(lv) + max(abs(float(lv)), 1.0) * 1e-5
    return t


def _occupancy_box(volume: np.ndarray, level: float, chunk: int):
    """Bounding box (z0, z1, y0, y1, x0, x1; exclusive ends) of voxels > level, and the
    volume's minimum, in one pass of ``chunk`` slices at a time."""
    nz, ny, nx = volume.shape
    zany = np.zeros(nz, bool)
    yany = np.zeros(ny, bool)
    xany = np.zeros(nx, bool)
    vmin = np.inf
    for z0, sub in iter_slabs(volume, chunk):
        m = sub > level
        zany[z0 : z0 + chunk] = m.any(axis=(1, 2))
        yany |= m.any(axis=(0, 2))
        xany |= m.any(axis=(0, 1))
        vmin = min(vmin, float(sub.min()))
    if not zany.any():
        return None, vmin

    def span(a):
        idx = np.flatnonzero(a)
        return int(idx[0]), int(idx[-1]) + 1

    (z0, z1), (y0, y1), (x0, x1) = span(zany), span(yany), span(xany)
    return (z0, z1, y0, y1, x0, x1), vmin


@dataclass(frozen=True)
class MeshingWindow:
    """The part of a volume that is meshed: the box of above-threshold voxels with one voxel
    of their below-threshold neighbours (start inclusive, end exclusive, in voxels), seen
    through ``pad`` slices/rows/columns of ``pad_value`` background on every side (1 with
    ``close_boundary``, so the surface is capped there). Virtual slice ``k`` of the window is
    original slice ``z0 + k - pad``."""

    z0: int
    z1: int
    y0: int
    y1: int
    x0: int
    x1: int
    pad: int
    pad_value: float

    @property
    def depth(self) -> int:
        """Number of virtual slices (with the padding)."""
        return (self.z1 - self.z0) + 2 * self.pad

    @property
    def shape_yx(self) -> tuple[int, int]:
        """Rows and columns of a virtual slice (with the padding)."""
        return (self.y1 - self.y0 + 2 * self.pad, self.x1 - self.x0 + 2 * self.pad)


def meshing_window(volume: np.ndarray, level: float, close_boundary: bool, chunk_slices: int = 0):
    """The :class:`MeshingWindow` of ``volume`` at the marching-cubes ``level``, or None
    when no voxel is above it.

    Parameters
    ----------
    volume : ndarray (nz, ny, nx)
        Grey volume.
    level : float
        Marching-cubes level (:func:`level_for`).
    close_boundary : bool
        Pad with one voxel of background (a capped, watertight surface).
    chunk_slices : int
        Slices read at a time while looking for the voxels above the level (0 = a slab of
        :data:`SLAB_VOXELS`; the window does not depend on it).
    """
    box, vmin = _occupancy_box(volume, level, chunk_slices if chunk_slices and chunk_slices > 0 else slab_step(volume))
    if box is None:
        return None
    nz, ny, nx = volume.shape
    z0, z1, y0, y1, x0, x1 = box
    # one voxel of below-threshold neighbours around the box (the surface lies between)
    z0, y0, x0 = max(z0 - 1, 0), max(y0 - 1, 0), max(x0 - 1, 0)
    z1, y1, x1 = min(z1 + 1, nz), min(y1 + 1, ny), min(x1 + 1, nx)
    pad_value = vmin if vmin < level else 2.0 * level - _extremes(volume)[1]
    return MeshingWindow(z0, z1, y0, y1, x0, x1, 1 if close_boundary else 0, pad_value)


def window_slab(volume: np.ndarray, window: MeshingWindow, a: int, b: int) -> np.ndarray:
    """Virtual slices ``a..b`` (inclusive) of the window as float32, padding included.

    Parameters
    ----------
    volume : ndarray (nz, ny, nx)
        The volume the window looks into.
    window : MeshingWindow
        The window (:func:`meshing_window`).
    a, b : int
        First and last virtual slice.
    """
    p = window.pad
    out = np.full((b - a + 1,) + window.shape_yx, window.pad_value, np.float32)
    lo, hi = max(a, p), min(b, window.depth - 1 - p)
    if hi >= lo:
        src = volume[window.z0 + lo - p : window.z0 + hi - p + 1, window.y0 : window.y1, window.x0 : window.x1]
        out[lo - a : hi - a + 1, p : p + src.shape[1], p : p + src.shape[2]] = src
    return out


def chunk_ranges(window: MeshingWindow, chunk_slices: int = 0) -> list[tuple[int, int]]:
    """The ``(first, last)`` virtual slices (inclusive) of each marching-cubes chunk;
    neighbouring chunks share their boundary slice. ``chunk_slices`` slices per chunk, or
    (0) about :data:`MARCH_CHUNK_VOXELS` (16 million) voxels per chunk and at least 4 slices."""
    h, w = window.shape_yx
    step = int(chunk_slices) if chunk_slices and chunk_slices > 0 else max(4, MARCH_CHUNK_VOXELS // (h * w))
    starts = list(range(0, max(window.depth - 1, 1), step))
    return [(a, min(a + step, window.depth - 1)) for a in starts]


def _march_chunk(volume: np.ndarray, window: MeshingWindow, level: float, a: int, b: int):
    """Marching cubes on virtual slices ``a..b``: ``(a, b, verts, faces)`` with the vertices
    as (virtual slice, window row, window column), float64; empty when no surface crosses."""
    data = window_slab(volume, window, a, b)
    if not (data.min() < level < data.max()):
        return a, b, np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64)
    # allow_degenerate: skimage would otherwise merge float32-coincident vertices,
    # which can make non-manifold vertices; zero-area triangles are harmless here
    v, f, _, _ = marching_cubes(data, level=level, gradient_direction="descent", allow_degenerate=True)
    v = v.astype(np.float64)
    v[:, 0] += a
    return a, b, v, f.astype(np.int64)


def seam_matches(top_index: np.ndarray, top_yx: np.ndarray, bottom_yx: np.ndarray) -> np.ndarray:
    """For each vertex on a chunk's bottom plane (its (row, column) in ``bottom_yx``), the
    index ``top_index`` of the vertex at exactly the same place on the previous chunk's top
    plane (``top_yx``), or -1 when there is none.

    Parameters
    ----------
    top_index : ndarray of int (n,)
        Mesh indices of the previous chunk's top-plane vertices.
    top_yx, bottom_yx : ndarray (n, 2), (m, 2)
        (row, column) in the window's voxels of the top-plane and the bottom-plane vertices.
    """
    keys = np.concatenate([top_yx, bottom_yx])
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    owner = np.full(inv.max() + 1, -1, np.int64)
    owner[inv[: len(top_yx)]] = top_index
    return owner[inv[len(top_yx) :]]


def weld_chunks(chunks) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Join the chunks of :func:`_march_chunk` (an iterable of ``(a, b, verts, faces)``, in
    order) into one mesh: a vertex on a chunk's first plane that the previous chunk has on
    its last plane (same position exactly) is that vertex. Returns ``(verts, faces)``, or
    ``(None, None)`` when no chunk has a surface."""
    verts_list, faces_list = [], []
    offset = 0
    prev_top = None  # (global indices, yx keys) of the previous chunk's top-plane vertices
    for a, b, v, f in chunks:
        if len(v) == 0:
            prev_top = None
            continue
        remap = np.arange(len(v), dtype=np.int64) + offset
        keep = np.ones(len(v), bool)
        if prev_top is not None and a > 0:
            bottom = np.flatnonzero(v[:, 0] == a)
            if len(bottom):
                match = seam_matches(prev_top[0], prev_top[1], v[bottom, 1:])
                found = match >= 0
                keep[bottom[found]] = False
                remap[bottom[found]] = match[found]
        # compact the kept vertices
        new_index = np.cumsum(keep) - 1 + offset
        remap[keep] = new_index[keep]
        verts_list.append(v[keep])
        faces_list.append(remap[f])
        top = np.flatnonzero(v[:, 0] == b)
        prev_top = (remap[top], v[top, 1:])
        offset += int(keep.sum())
    if not verts_list:
        return None, None
    return np.concatenate(verts_list), np.concatenate(faces_list)


def window_to_mm(verts_window: np.ndarray, window: MeshingWindow, spacing_mm_zyx, origin_mm_xyz) -> np.ndarray:
    """Vertices from (virtual slice, window row, window column) to ``(x, y, z)`` mm.

    Parameters
    ----------
    verts_window : ndarray (N, 3)
        Vertices in the window's voxels, as :func:`weld_chunks` gives them.
    window : MeshingWindow
        The window they are in.
    spacing_mm_zyx : (sz, sy, sx)
        Voxel spacing in mm.
    origin_mm_xyz : (x, y, z)
        Position (mm) of the centre of the volume's voxel ``(0, 0, 0)``.
    """
    sz, sy, sx = (float(s) for s in spacing_mm_zyx)
    ox, oy, oz = (float(o) for o in origin_mm_xyz)
    p = window.pad
    verts = np.empty_like(verts_window)
    verts[:, 0] = (verts_window[:, 2] + (window.x0 - p)) * sx + ox
    verts[:, 1] = (verts_window[:, 1] + (window.y0 - p)) * sy + oy
    verts[:, 2] = (verts_window[:, 0] + (window.z0 - p)) * sz + oz
    return verts


def isosurface(
    volume: np.ndarray,
    threshold: float,
    spacing_mm_zyx: tuple[float, float, float],
    close_boundary: bool = True,
    *,
    origin_mm_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0),
    chunk_slices: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes isosurface of a ``(z, y, x)`` volume at ``threshold``.

    Parameters
    ----------
    volume : ndarray (nz, ny, nx), zarr.Array or BlockMeanView
        Grey volume (any real dtype), material brighter than ``threshold``; a lazy one
        (:func:`is_lazy`) is read slab by slab.
    threshold : float
        Grey level of the surface.
    spacing_mm_zyx : (sz, sy, sx)
        Voxel spacing in mm (slice spacing, row pitch, column pitch).
    close_boundary : bool
        Pad the volume with one voxel of background on every side before meshing, so the
        surface is capped where the material touches the volume's boundary (watertight).
    origin_mm_xyz : (x, y, z)
        Added to all vertices (position of voxel ``(0, 0, 0)``'s centre in mm).
    chunk_slices : int
        Slices per marching-cubes chunk (memory ~ 4 bytes x chunk x ny x nx); 0 = about
        16 million voxels per chunk.

    Returns
    -------
    verts_xyz_mm : float64 (N, 3)
        ``(column * sx, row * sy, slice * sz) + origin`` in mm.
    faces : int64 (M, 3)
        Triangles, counter-clockwise seen from outside (outward normals).

    Raises
    ------
    InputError
        When the threshold gives no surface (nothing, or without ``close_boundary`` all, above it).
    """
    volume = volume if is_lazy(volume) else np.asarray(volume)
    if volume.ndim != 3 or min(volume.shape) < 2:
        raise InputError(
            f"the volume must be 3-D with at least 2 voxels on every axis, got shape {tuple(volume.shape)}"
        )
    level = level_for(volume, threshold)
    window = meshing_window(volume, level, close_boundary, chunk_slices)
    if window is None:
        raise _no_surface(volume, threshold, "an empty surface: no voxel is brighter than it")
    # skimage's marching cubes holds the GIL, so chunks run one after the other (lazily:
    # one float32 chunk in memory at a time)
    chunks = (_march_chunk(volume, window, level, a, b) for a, b in chunk_ranges(window, chunk_slices))
    vz, faces = weld_chunks(chunks)
    if vz is None:
        raise _no_surface(volume, threshold, "an empty surface: every voxel is brighter than it")
    # skimage's 'descent' faces are wound for (z, y, x) with the opposite handedness; after
    # the (z, y, x) -> (x, y, z) reflection they are counter-clockwise seen from outside
    # (positive enclosed volume for bright material), so the winding is kept as it is.
    return window_to_mm(vz, window, spacing_mm_zyx, origin_mm_xyz), np.ascontiguousarray(faces)


# ----------------------------------------------------------------------------- measures


def _face_terms(verts: np.ndarray, faces: np.ndarray):
    """Per-face area, signed volume term (divergence theorem) and the edge cross product."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    return area, vol, cross


def face_area_volume(verts: np.ndarray, faces: np.ndarray, chunk: int = 1 << 18):
    """Per-face area (mm²) and signed volume term (mm³) of :func:`_face_terms`, computed
    in chunks of faces so the temporaries stay small for big meshes."""
    n = len(faces)
    area = np.empty(n, np.float64)
    vol = np.empty(n, np.float64)
    for i in range(0, n, chunk):
        a, v, _ = _face_terms(verts, faces[i : i + chunk])
        area[i : i + chunk], vol[i : i + chunk] = a, v
    return area, vol


def connected_components(verts: np.ndarray, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of a triangle mesh (vertices joined by edges): ``(n,
    label per face)``."""
    n = len(verts)
    if len(faces) == 0:
        return 0, np.zeros(0, np.int64)
    idx = np.int32 if n < 2**31 - 1 else np.int64
    rows = np.concatenate([faces[:, 0], faces[:, 1]]).astype(idx, copy=False)
    cols = np.concatenate([faces[:, 1], faces[:, 2]]).astype(idx, copy=False)
    g = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n)).tocsr()
    del rows, cols
    _, vlab = graph_components(g, directed=False)
    flab = vlab[faces[:, 0]]
    uniq, flab = np.unique(flab, return_inverse=True)
    return len(uniq), flab.reshape(-1)


def compact_mesh(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop degenerate faces (repeated vertex) and unreferenced vertices."""
    faces = np.asarray(faces)
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = faces[ok]
    used = np.zeros(len(verts), bool)
    used[faces.reshape(-1)] = True
    idx = np.cumsum(used) - 1
    return np.ascontiguousarray(verts[used]), np.ascontiguousarray(idx[faces])


def mesh_stats(verts: np.ndarray, faces: np.ndarray) -> dict:
    """Size, area (mm²), enclosed volume (mm³, divergence theorem), bounding box (mm),
    component count and topology of a mesh. ``watertight`` is true when pymeshlab's
    topological measures report no boundary edge and no non-manifold edge or vertex."""
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces)
    area, vol = face_area_volume(verts, faces)
    topo = _meshset(verts, faces).get_topological_measures()
    n_comp, _ = connected_components(verts, faces)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    watertight = (
        topo["boundary_edges"] == 0
        and topo["non_two_manifold_edges"] == 0
        and topo["non_two_manifold_vertices"] == 0
    )
    return {
        "vertices": int(len(verts)),
        "faces": int(len(faces)),
        "area_mm2": float(area.sum()),
        "volume_mm3": float(vol.sum()),
        "watertight": bool(watertight),
        "components": int(n_comp),
        "boundary_edges": int(topo["boundary_edges"]),
        "non_manifold_edges": int(topo["non_two_manifold_edges"]),
        "non_manifold_vertices": int(topo["non_two_manifold_vertices"]),
        "genus": int(topo["genus"]) if topo.get("genus", -1) is not None else None,
        "bbox_mm": {"min": lo.tolist(), "max": hi.tolist(), "size": (hi - lo).tolist()},
    }


# ----------------------------------------------------------------------------- clean-up


ELONGATED_ASPECT = 6.0  # a piece this many times longer than thick is a tube/spine: kept by default...
ELONGATED_AXES = 3.0  # ... when rod-shaped (longest principal axis this many times the next)...
ELONGATED_MIN_VOXELS = 10.0  # ... and at least this many voxels long
REPORT_PIECES = 10  # the stats list this many of the largest removed pieces
REMOVED_WARN_SHARE = 0.05  # removing more than this share of the kept volume is a warning...
REMOVED_PIECE_WARN = 0.01  # ... and so is removing one piece of this share of the largest kept piece


def _component_shapes(verts: np.ndarray, faces: np.ndarray, flab: np.ndarray, n: int, comp_vol: np.ndarray):
    """Per component: bounding box (mm) and elongation (length of the longest principal
    axis over the diameter of the cylinder of that length and the component's volume)."""
    vlab = np.full(len(verts), -1, np.int64)
    vlab[faces.reshape(-1)] = np.repeat(flab, 3)
    used = vlab >= 0
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    np.minimum.at(lo, vlab[used], verts[used])
    np.maximum.at(hi, vlab[used], verts[used])
    cnt = np.bincount(vlab[used], minlength=n).astype(float)
    mean = np.stack([np.bincount(vlab[used], weights=verts[used, k], minlength=n) for k in range(3)], 1)
    mean /= np.maximum(cnt, 1)[:, None]
    d = verts[used] - mean[vlab[used]]
    cov = np.zeros((n, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(vlab[used], weights=d[:, a] * d[:, b], minlength=n)
    cov /= np.maximum(cnt, 1)[:, None, None]
    evals = np.maximum(np.linalg.eigvalsh(cov), 0)  # ascending
    length = np.maximum(2.0 * np.sqrt(3.0 * evals[:, -1]), 1e-12)  # extent of a uniform rod with that variance
    diameter = 2.0 * np.sqrt(np.maximum(comp_vol, 0) / (np.pi * length))
    rod = np.sqrt(evals[:, -1] / np.maximum(evals[:, -2], 1e-24))  # rod-like, not a plate: second axis short too
    return lo, hi, length / np.maximum(diameter, 1e-12), length, rod


@dataclass(frozen=True)
class Components:
    """The connected pieces of a mesh, measured (one entry per piece in each array).

    ``face_label``: the piece of each face; ``volume_mm3``: the absolute volume each encloses
    (divergence theorem; approximate for an open piece); ``faces``: its face count;
    ``lo_mm``/``hi_mm``: its bounding box (n, 3); ``elongation``: its length over its
    thickness; ``length_mm``: the extent of its longest principal axis; ``rod``: how much
    longer that axis is than the next (see :func:`_component_shapes`)."""

    n: int
    face_label: np.ndarray
    volume_mm3: np.ndarray
    faces: np.ndarray
    lo_mm: np.ndarray
    hi_mm: np.ndarray
    elongation: np.ndarray
    length_mm: np.ndarray
    rod: np.ndarray


def measure_components(verts: np.ndarray, faces: np.ndarray) -> Components:
    """The :class:`Components` of a mesh (vertices in mm) found on its face-vertex graph.

    Raises
    ------
    InputError
        When the mesh has no faces.
    """
    n, flab = connected_components(verts, faces)
    if n == 0:
        raise InputError("the mesh has no faces to clean")
    _, fvol = face_area_volume(verts, faces)
    comp_vol = np.abs(np.bincount(flab, weights=fvol, minlength=n))
    comp_faces = np.bincount(flab, minlength=n)
    lo, hi, elong, length, rod = _component_shapes(verts, faces, flab, n, comp_vol)
    return Components(n, flab, comp_vol, comp_faces, lo, hi, elong, length, rod)


def island_floor_mm3(volume_mm3: np.ndarray, min_island_mm3: float, min_island_voxels: float, voxel_mm3: float,
                     min_island_fraction: float) -> float:
    """The smallest volume (mm³) a piece must enclose to be kept: the largest of the floors.

    Parameters
    ----------
    volume_mm3 : ndarray
        The volume each piece encloses (mm³).
    min_island_mm3 : float
        Absolute floor (mm³).
    min_island_voxels, voxel_mm3 : float
        Floor in voxels, and the volume of one voxel (mm³).
    min_island_fraction : float
        Floor as a share of the largest piece's volume.
    """
    return max(float(min_island_mm3), float(min_island_voxels) * float(voxel_mm3),
               float(min_island_fraction) * float(volume_mm3.max()))


def is_elongated(comps: Components, voxel_mm: float) -> np.ndarray:
    """Per piece: a tube or spine, i.e. longer than ``ELONGATED_ASPECT`` times its
    thickness, rod-shaped (its longest principal axis ``ELONGATED_AXES`` times the next, not
    a plate) and at least ``ELONGATED_MIN_VOXELS`` voxels of ``voxel_mm`` (mm) long."""
    return ((comps.elongation >= ELONGATED_ASPECT) & (comps.rod >= ELONGATED_AXES)
            & (comps.length_mm >= ELONGATED_MIN_VOXELS * voxel_mm))


def classify_islands(comps: Components, floor_mm3: float, *, min_island_faces: int = 0, keep_largest: int = 0,
                     keep_elongated: bool = True, voxel_mm: float = 0.0, judge=None,
                     screen=None) -> tuple[np.ndarray, np.ndarray]:
    """Which pieces are kept: ``(keep, spared)`` per piece, ``spared`` the kept pieces below
    the floors that are kept by the rule (their shape, and the evidence ``judge`` finds).

    Parameters
    ----------
    comps : Components
        The pieces (:func:`measure_components`).
    floor_mm3 : float
        Smallest volume (mm³) a piece must enclose (:func:`island_floor_mm3`).
    min_island_faces : int
        Smallest face count of a kept piece.
    keep_largest : int
        Keep only the N pieces enclosing the most volume instead (0 = use the floors).
    keep_elongated : bool
        Judge pieces below the floors that are tubes or spines (:func:`is_elongated`).
    voxel_mm : float
        The largest voxel side (mm), for :func:`is_elongated`.
    judge : callable, optional
        ``judge(candidates, keep)`` -> bool per candidate (indices of the elongated pieces
        below the floors; ``keep`` the pieces kept by size): which of them the volume shows
        to be fossil (:func:`judge_pieces`). None: the shape alone decides (a mesh without
        its volume).
    screen : callable, optional
        ``screen(keep)`` -> the pieces kept by size that stay kept (stray grains out:
        :func:`grindstack.pieces.screen_compact`); None: size alone.
    """
    spared = np.zeros(comps.n, bool)
    if keep_largest and keep_largest > 0:
        keep = np.zeros(comps.n, bool)
        keep[np.argsort(-comps.volume_mm3, kind="stable")[: int(keep_largest)]] = True
        return keep, spared
    keep = (comps.volume_mm3 >= floor_mm3) & (comps.faces >= int(min_island_faces))
    keep = screen(keep) if screen is not None else keep
    if keep_elongated:
        candidates = np.flatnonzero(~keep & is_elongated(comps, voxel_mm))
        if judge is not None and len(candidates):
            candidates = candidates[np.asarray(judge(candidates, keep.copy()), bool)]
        spared[candidates] = True
        keep |= spared
    return keep, spared


def piece_vertices(verts: np.ndarray, faces: np.ndarray, comps: Components, c: int) -> np.ndarray:
    """The vertices (mm) of piece ``c``."""
    return verts[np.unique(faces[comps.face_label == c])]


def judge_pieces(view: VolumeView, verts: np.ndarray, faces: np.ndarray, comps: Components, px_mm: float,
                 records: dict):
    """A ``judge`` for :func:`classify_islands`: each candidate's
    :func:`grindstack.pieces.piece_evidence` in ``view`` (its distance to the kept piece
    enclosing the most volume, in in-plane pixels of ``px_mm``) and
    :func:`grindstack.pieces.verdict`, stored in ``records[c]`` (with ``kept`` and ``why``)."""
    def judge(candidates, keep):
        sized = np.flatnonzero(keep)
        body = sized[np.argmax(comps.volume_mm3[sized])] if len(sized) else int(np.argmax(comps.volume_mm3))
        tree = cKDTree(piece_vertices(verts, faces, comps, body))
        out = []
        for c in candidates:
            pv = piece_vertices(verts, faces, comps, int(c))
            ev = piece_evidence(view, pv, float(tree.query(pv)[0].min()) / px_mm)
            ev["kept"], ev["why"] = verdict(ev)
            records[int(c)] = ev
            out.append(ev["kept"])
        return out

    return judge


def island_judges(view: VolumeView, verts: np.ndarray, faces: np.ndarray, comps: Components, voxel_mm: float,
                  records: dict, screen_grains: bool = True):
    """``(judge, screen)`` for :func:`classify_islands` from the ``view`` of the volume:
    :func:`judge_pieces` and :func:`grindstack.pieces.screen_compact` (stray grains kept by
    size; None without ``screen_grains``), both filling ``records``."""
    screen = partial(screen_compact, view, verts, faces, comps.face_label, comps.volume_mm3,
                     elongated=is_elongated(comps, voxel_mm), records=records) if screen_grains else None
    return judge_pieces(view, verts, faces, comps, float(view.spacing_mm_zyx[2]), records), screen


def _piece_record(comps: Components, c: int) -> dict:
    return {"volume_mm3": float(comps.volume_mm3[c]), "faces": int(comps.faces[c]),
            "bbox_mm": {"min": comps.lo_mm[c].tolist(), "max": comps.hi_mm[c].tolist()},
            "elongation": float(comps.elongation[c])}


def judged_records(comps: Components, records: dict, kept: bool) -> list[dict]:
    """The pieces the rule judged (``records``: :func:`judge_pieces`' evidence by piece) and
    kept (or removed), largest first: :func:`_piece_record` with the evidence and the
    verdict (``why``); the thumbnail stays an array (``thumbnail``) until it is written."""
    chosen = [c for c, ev in records.items() if bool(ev["kept"]) == kept]
    chosen.sort(key=lambda c: (-comps.volume_mm3[c], c))
    return [{**_piece_record(comps, c), **{k: v for k, v in records[c].items() if k != "kept"}}
            for c in chosen[:REPORT_PIECES]]


def island_report(comps: Components, keep: np.ndarray, spared: np.ndarray, floor_mm3: float,
                  records: dict | None = None) -> dict:
    """The clean-up's report of the pieces ``keep`` keeps (``spared``: kept by the rule).

    Parameters
    ----------
    comps : Components
        The pieces (:func:`measure_components`).
    keep, spared : ndarray of bool
        Per piece, from :func:`classify_islands`.
    floor_mm3 : float
        The volume floor applied (mm³).
    records : dict, optional
        The evidence of the pieces the rule judged (:func:`judge_pieces`).

    Returns
    -------
    dict
        ``components``, ``kept``, ``removed``, ``kept_elongated`` (pieces below the floors
        kept by the rule), ``kept_mm3``, ``largest_kept_mm3``, ``removed_mm3``,
        ``floor_mm3``, ``largest_removed`` (up to ``REPORT_PIECES``, largest first:
        ``volume_mm3``, ``faces``, ``bbox_mm`` ``{"min", "max"}``, ``elongation``), and
        ``kept_by_rule`` / ``rejected_by_rule``: the pieces the rule judged and kept or
        removed (:func:`judged_records`; ``rule``: ``evidence``, or ``shape`` when no
        volume was there to judge by).
    """
    records = records or {}
    gone = np.flatnonzero(~keep)
    order = gone[np.argsort(-comps.volume_mm3[gone], kind="stable")]
    by_rule = judged_records(comps, records, True) if records else [
        _piece_record(comps, int(c)) for c in np.flatnonzero(spared)[:REPORT_PIECES]]
    return {
        "components": int(comps.n), "kept": int(keep.sum()), "removed": int(len(gone)),
        "kept_elongated": int(spared.sum()), "kept_mm3": float(comps.volume_mm3[keep].sum()),
        "largest_kept_mm3": float(comps.volume_mm3[keep].max()),
        "removed_mm3": float(comps.volume_mm3[gone].sum()), "floor_mm3": floor_mm3,
        "largest_removed": [_piece_record(comps, int(c)) for c in order[:REPORT_PIECES]],
        "rule": "evidence" if records or not spared.any() else "shape",
        "kept_by_rule": by_rule, "rejected_by_rule": judged_records(comps, records, False),
    }


def _log_islands(log, report: dict) -> None:
    log.info("clean-up: %d components, kept %d (%d of them below the size floor %.3g mm³ but kept by the rule), "
             "removed %d enclosing %.4g mm³ in all (kept %.4g mm³)", report["components"], report["kept"],
             report["kept_elongated"], report["floor_mm3"], report["removed"], report["removed_mm3"],
             report["kept_mm3"])
    for r in report["largest_removed"][:3]:
        log.info("  removed island %.4g mm³, %d faces, bbox %s .. %s mm", r["volume_mm3"], r["faces"],
                 np.round(r["bbox_mm"]["min"], 3).tolist(), np.round(r["bbox_mm"]["max"], 3).tolist())
    for label, key in (("kept", "kept_by_rule"), ("removed", "rejected_by_rule")):
        for r in report[key]:
            log.info("  %s by the rule: %.4g mm³ at %s .. %s mm: %s", label, r["volume_mm3"],
                     np.round(r["bbox_mm"]["min"], 3).tolist(), np.round(r["bbox_mm"]["max"], 3).tolist(),
                     r.get("why", "elongated (no volume to judge by)"))


def _largest_note(comps: Components) -> str:
    return (f"(the largest of the {comps.n} components encloses {comps.volume_mm3.max():.3g} mm³ in "
            f"{comps.faces.max()} faces); lower mesh.min_island_voxels / mesh.min_island_mm3 / "
            "mesh.min_island_faces or the threshold")


def split_islands(verts: np.ndarray, faces: np.ndarray, *, min_island_mm3: float = 0.0,
                  min_island_voxels: float = 0.0, voxel_mm3: float = 0.0, voxel_mm: float = 0.0,
                  min_island_faces: int = 0, min_island_fraction: float = 0.0, keep_largest: int = 0,
                  keep_elongated: bool = True, view: VolumeView | None = None, log=None, screen_grains: bool = True):
    """Split a mesh into the pieces kept and the islands removed, and say which.

    Components are found on the face-vertex graph (:func:`measure_components`). With
    ``keep_largest > 0`` the N largest are kept; otherwise a piece is removed when it
    encloses less than the floor of :func:`island_floor_mm3` or has fewer than
    ``min_island_faces`` faces (matrix speckle that passes the threshold makes many small
    islands), unless it is a tube or spine (:func:`is_elongated`), ``keep_elongated``, and the
    ``view`` of the volume shows it is fossil (:mod:`grindstack.pieces`; it screens stray grains too). The inner surface of
    a cavity is its own component (negative signed volume): a cavity below these sizes is filled.

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm).
    min_island_mm3, min_island_voxels, voxel_mm3, min_island_fraction : float
        The volume floors (mm³; voxels of ``voxel_mm3`` mm³; share of the largest piece's
        volume); 0 turns a floor off.
    voxel_mm : float
        The largest voxel side (mm): a tube must be at least ``ELONGATED_MIN_VOXELS`` of them long.
    min_island_faces, keep_largest : int
        The face-count floor (0 = off); keep only the N largest components (0 = use the floors).
    keep_elongated, screen_grains : bool
        Keep elongated pieces below the floors (with ``view``: those the volume shows to be fossil); screen
        compact pieces kept by size for stray grains (with ``view``: :func:`grindstack.pieces.screen_compact`).
    view : VolumeView, optional
        The volume the mesh was made from (None: the shape alone decides).

    Returns
    -------
    (kept_verts, kept_faces, removed_verts, removed_faces, report)
        ``report``: :func:`island_report`.

    Raises
    ------
    InputError
        When nothing would be left.
    """
    verts, faces = compact_mesh(np.asarray(verts, np.float64), np.asarray(faces))
    comps = measure_components(verts, faces)
    floor = island_floor_mm3(comps.volume_mm3, min_island_mm3, min_island_voxels, voxel_mm3, min_island_fraction)
    records = {}  # the evidence of the pieces the rule judged (filled by the judge)
    judge, screen = island_judges(view, verts, faces, comps, voxel_mm, records, screen_grains) if view else (None, None)
    keep, spared = classify_islands(comps, floor, min_island_faces=min_island_faces, keep_largest=keep_largest,
                                    keep_elongated=keep_elongated, voxel_mm=voxel_mm, judge=judge, screen=screen)
    if not keep.any():
        raise InputError(
            f"no component is left after removing islands below {floor:.3g} mm³ (min_island_voxels="
            f"{min_island_voxels:g}, min_island_mm3={min_island_mm3:g}, min_island_fraction={min_island_fraction:g}) "
            f"/ min_island_faces={min_island_faces} " + _largest_note(comps))
    report = island_report(comps, keep, spared, floor, records)
    if log:
        _log_islands(log, report)
    kv, kf = compact_mesh(verts, faces[keep[comps.face_label]])
    removed = compact_mesh(verts, faces[~keep[comps.face_label]]) if report["removed"] else (
        np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    return kv, kf, *removed, report


def clean_mesh(verts: np.ndarray, faces: np.ndarray, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """The kept pieces of :func:`split_islands` (same keywords)."""
    v, f, _, _, _ = split_islands(verts, faces, **kwargs)
    return v, f


def boundary_occupancy(volume, threshold: float) -> dict[str, float]:
    """Share of each of the volume box's six faces (``z0``, ``z1``, ``y0``, ``y1``, ``x0``,
    ``x1``) whose voxels lie above ``threshold``: a surface that runs along most of all six
    is the block, not a fossil. Read slab by slab."""
    nz, ny, nx = (int(n) for n in volume.shape)
    count = dict.fromkeys(("z0", "z1", "y0", "y1", "x0", "x1"), 0)
    for z0, sub in iter_slabs(volume):
        m = sub > threshold
        if z0 == 0:
            count["z0"] = int(np.count_nonzero(m[0]))
        if z0 + len(m) == nz:
            count["z1"] = int(np.count_nonzero(m[-1]))
        for key, face in (("y0", m[:, 0]), ("y1", m[:, -1]), ("x0", m[:, :, 0]), ("x1", m[:, :, -1])):
            count[key] += int(np.count_nonzero(face))
    size = {"z0": ny * nx, "z1": ny * nx, "y0": nz * nx, "y1": nz * nx, "x0": nz * ny, "x1": nz * ny}
    return {k: float(np.float64(count[k]) / size[k]) for k in count}


KEPT_FAR_PX = 10.0  # a piece kept by the rule farther than this (in-plane px) from the body is a warning


def kept_by_rule_check(islands: dict, figure: str | None) -> Check:
    """The ``kept_by_rule`` check: how many pieces below the size floors the island rule
    kept (:func:`split_islands`), each listed with its box (mm), evidence and thumbnail in
    the stats; a warning when one lies farther than :data:`KEPT_FAR_PX` from the main body
    or was kept by its shape alone (no volume to judge by), otherwise ok with the record."""
    kept = islands.get("kept_by_rule", [])
    far = [r for r in kept if r.get("body_distance_px", np.inf) > KEPT_FAR_PX]
    where = "; ".join(f"{np.round(r['bbox_mm']['min'], 2).tolist()} .. {np.round(r['bbox_mm']['max'], 2).tolist()} mm"
                      + (f" ({r['body_distance_px']:.0f} px from the body)" if "body_distance_px" in r else "")
                      for r in kept)
    bad = bool(far) or (bool(kept) and islands.get("rule") == "shape")
    message = (f"{len(kept)} piece(s) below the size floors kept as thin tubes or spines: {where}" if kept else "")
    c = check("mesh", "kept_by_rule", len(kept), f"kept pieces within {KEPT_FAR_PX:g} px of the body", unit="pieces",
              bad=bad, level="warning", message=message,
              fix="look at their thumbnails in the QC report (mesh/<recon>_pieces/); if they are not fossil, set "
                  "mesh.keep_elongated: false or raise the threshold", figure=figure)
    return c if bad or not kept else replace(c, message=message)  # ok: the decision stays on record


BLOCK_FACE_SHARE = 0.5  # the mesh is the block when every face of the box is at least this much fossil
SMOOTH_WARN_PCT = 2.0  # smoothing that changes the volume by more than this (%) is a warning


def mesh_checks(stats: dict, islands: dict, occupancy: dict[str, float], *, close_boundary: bool,
                figures: dict[str, str]) -> list:
    """The mesh gates (see :mod:`grindstack.qc`): the mesh is the block, the islands removed
    (what and how much) and whether a capped mesh is watertight.

    Parameters
    ----------
    stats : dict
        :func:`mesh_stats` of the final mesh.
    islands : dict
        The report of :func:`split_islands`.
    occupancy : dict
        :func:`boundary_occupancy` of the volume at the threshold.
    close_boundary : bool
        ``mesh.close_boundary`` (a capped mesh should be watertight).
    figures : dict
        ``contact_sheet`` and ``removed``: what to look at.
    """
    least = min(occupancy.values())
    out = [check("mesh", "mesh_is_block", round(100 * least, 2),
                 f"< {100 * BLOCK_FACE_SHARE:.0f} % fossil on at least one face of the volume box", unit="%",
                 bad=least >= BLOCK_FACE_SHARE,
                 message=f"the surface runs along all six faces of the volume box (each at least {100 * least:.0f} % "
                         f"above the threshold): the mesh is the block, not the fossil",
                 fix="change the threshold (sheet column threshold), the channel, invert or flatten_sigma_px",
                 figure=figures.get("contact_sheet"))]
    share = islands["removed_mm3"] / islands["kept_mm3"] if islands["kept_mm3"] else 0.0
    big = islands["largest_removed"][0] if islands["largest_removed"] else None
    big_share = big["volume_mm3"] / islands["largest_kept_mm3"] if big and islands.get("largest_kept_mm3") else 0.0
    out.append(check(
        "mesh", "islands_removed", islands["removed"],
        f"removed volume <= {100 * REMOVED_WARN_SHARE:g} % of the kept, no removed piece >= "
        f"{100 * REMOVED_PIECE_WARN:g} % of the largest", unit="pieces",
        bad=share > REMOVED_WARN_SHARE or big_share >= REMOVED_PIECE_WARN, level="warning",
        message=f"{islands['removed']} pieces below {islands['floor_mm3']:.3g} mm³ were removed, "
                f"{islands['removed_mm3']:.3g} mm³ in all ({100 * share:.1f} % of the kept volume; "
                f"{islands.get('kept_elongated', 0)} below the floors kept by the rule)"
                + (f"; the largest {big['volume_mm3']:.3g} mm³ at {np.round(big['bbox_mm']['min'], 2).tolist()} .. "
                   f"{np.round(big['bbox_mm']['max'], 2).tolist()} mm" if big else ""),
        fix="look at them in the removed-islands PLY; keep them with a lower mesh.min_island_voxels / "
            "min_island_fraction (sheet column min_island_voxels)", figure=figures.get("removed")))
    out.append(kept_by_rule_check(islands, figures.get("pieces")))
    change = float(stats.get("smoothing", {}).get("volume_change_pct", 0.0))
    out.append(check("mesh", "smoothing_volume_change", round(change, 3), f"within ±{SMOOTH_WARN_PCT:g} %", unit="%",
                     bad=abs(change) > SMOOTH_WARN_PCT, level="warning",
                     message=f"smoothing changed the enclosed volume by {change:+.1f} % (thin parts, a voxel or two "
                             "across, shrink)",
                     fix="lower mesh.smooth_iterations, or set mesh.smooth_method: none for wire-thin structures"))
    out.append(Check("mesh", "components", stats["components"], "informative", unit="pieces"))
    out.append(check("mesh", "watertight", bool(stats["watertight"]), "true with close_boundary",
                     bad=close_boundary and not stats["watertight"], level="warning",
                     message=f"the capped mesh is not watertight ({stats['boundary_edges']} boundary and "
                             f"{stats['non_manifold_edges']} non-manifold edges)",
                     fix="it will not print as is: repair it in a mesh editor, or report the specimen"))
    return out


# ----------------------------------------------------------------------------- smoothing


def smooth_mesh(
    verts: np.ndarray,
    faces: np.ndarray,
    *,
    method: str = "taubin",
    iterations: int = 10,
    taubin_lambda: float = 0.5,
    taubin_mu: float = -0.53,
    max_shift_mm: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Shrink-free smoothing with pymeshlab: ``taubin`` (λ|μ smoothing,
    ``apply_coord_taubin_smoothing``, ``iterations`` λ/μ step pairs) or ``hc`` (HC
    Laplacian, ``apply_coord_hc_laplacian_smoothing``, applied ``iterations`` times), or
    ``none``. Faces are unchanged; the enclosed volume changes by well under 1 % for
    voxel-scale staircase removal (checked in the tests).

    With ``max_shift_mm`` > 0 the smoothing is constrained: no vertex ends further than
    that from where marching cubes put it (Taubin: after every λ/μ step pair, so the
    surface relaxes within the band; HC: at the end). Marching cubes' vertices lie on
    the true surface within a fraction of a voxel; unconstrained smoothing pulls thin
    tubes and spine tips in by more than that (the pipeline uses ``mesh.smooth_max_shift_voxels``
    of the smallest voxel side).

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm).
    method : str
        ``taubin``, ``hc`` or ``none``.
    iterations : int
        Passes (λ/μ step pairs for Taubin); 0 = none.
    taubin_lambda, taubin_mu : float
        Taubin's shrinking and inflating step factors.
    max_shift_mm : float
        Largest distance (mm) a vertex may move (0 = unconstrained).
    """
    if method not in SMOOTH_METHODS:
        raise InputError(f"mesh.smooth_method must be one of {', '.join(SMOOTH_METHODS)}, not {method!r}")
    if method == "none" or iterations <= 0:
        return verts, faces
    if method == "taubin":
        return _taubin(verts, faces, taubin_lambda, taubin_mu, int(iterations), max_shift_mm), np.asarray(faces)
    ms = _meshset(verts, faces)
    for _ in range(int(iterations)):
        ms.apply_coord_hc_laplacian_smoothing()
    m = ms.current_mesh()
    return clamp_shift(np.asarray(verts, np.float64), np.asarray(m.vertex_matrix(), np.float64),
                       max_shift_mm), np.asarray(faces)


def clamp_shift(start: np.ndarray, moved: np.ndarray, max_shift_mm: float) -> np.ndarray:
    """``moved`` with every vertex's displacement from ``start`` shortened to at most
    ``max_shift_mm`` (0 = unchanged), in place."""
    if max_shift_mm and max_shift_mm > 0:
        d = moved - start
        n = np.sqrt(np.einsum("ij,ij->i", d, d))
        far = n > max_shift_mm
        moved[far] = start[far] + d[far] * (max_shift_mm / n[far])[:, None]
    return moved


def _taubin(verts, faces, lam: float, mu: float, steps: int, max_shift_mm: float = 0.0) -> np.ndarray:
    """Taubin λ|μ smoothing with the uniform umbrella operator, as pymeshlab's
    ``apply_coord_taubin_smoothing`` (same result, checked in the tests) but with a scipy
    sparse matrix: about 10x faster and without a pymeshlab copy of a big mesh; with
    ``max_shift_mm`` the vertices are held within that of their start (:func:`clamp_shift`)."""
    n = len(verts)
    f = np.asarray(faces, np.int64)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    adj = coo_matrix((np.ones(len(rows), np.float32), (rows, cols)), shape=(n, n)).tocsr()
    adj = adj + adj.T
    adj.data[:] = 1.0  # each neighbour once
    deg = np.asarray(adj.sum(axis=1)).reshape(-1)
    deg[deg == 0] = 1.0
    w = (diags(1.0 / deg) @ adj).tocsr()
    start = np.asarray(verts, np.float64)
    v = start.copy()
    for _ in range(steps):
        v += lam * (w @ v - v)
        v += mu * (w @ v - v)
        clamp_shift(start, v, max_shift_mm)
    return v


# ----------------------------------------------------------------------------- decimation


def point_surface_distances(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Distance (mm) from every point to the nearest point of the surface ``(verts,
    faces)`` (pymeshlab ``get_hausdorff_distance``: exact point-to-triangle distances).

    Parameters
    ----------
    points : ndarray (n, 3)
        Points (mm).
    verts, faces : ndarray
        The surface (mm).
    """
    pts = np.ascontiguousarray(np.asarray(points, np.float64))
    if len(pts) == 0:
        return np.zeros(0)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=pts))
    ms.add_mesh(
        pymeshlab.Mesh(vertex_matrix=np.asarray(verts, np.float64), face_matrix=np.asarray(faces, np.int32))
    )
    both = np.concatenate([pts, np.asarray(verts, np.float64)])
    diag = float(np.linalg.norm(both.max(axis=0) - both.min(axis=0)))
    ms.get_hausdorff_distance(
        sampledmesh=0,
        targetmesh=1,
        savesample=False,
        samplevert=True,
        sampleedge=False,
        sampleface=False,
        samplenum=len(pts),
        maxdist=pymeshlab.PureValue(max(2.0 * diag, 1e-9)),
    )
    return np.asarray(ms.mesh(0).vertex_scalar_array(), np.float64)


def surface_deviation(
    original_verts: np.ndarray,
    decimated_verts: np.ndarray,
    decimated_faces: np.ndarray,
    max_samples: int = 300_000,
) -> dict:
    """Distance (mm) from the original vertices to the decimated *surface*
    (:func:`point_surface_distances`; at most ``max_samples`` vertices, a regular
    subsample beyond that): mean, RMS, 95th percentile and max.

    Parameters
    ----------
    original_verts : ndarray (n, 3)
        Vertices of the mesh before decimation (mm).
    decimated_verts, decimated_faces : ndarray
        The decimated mesh (mm).
    max_samples : int
        Most original vertices measured.
    """
    ov = np.asarray(original_verts, np.float64)
    if len(ov) > max_samples:
        ov = ov[:: int(np.ceil(len(ov) / max_samples))]
    d = point_surface_distances(ov, decimated_verts, decimated_faces)
    return {
        "mean_mm": float(d.mean()) if len(d) else 0.0,
        "rms_mm": float(np.sqrt(np.mean(d * d))) if len(d) else 0.0,
        "p95_mm": float(np.percentile(d, 95)) if len(d) else 0.0,
        "max_mm": float(d.max()) if len(d) else 0.0,
        "samples": int(len(d)),
        "method": "pymeshlab get_hausdorff_distance (original vertices -> decimated surface)",
    }


def edge_topology(faces: np.ndarray) -> dict:
    """Edge counts of a triangle mesh with numpy (no pymeshlab copy of big meshes):
    ``boundary_edges`` (used by one face), ``non_manifold_edges`` (used by more than
    two) and ``inconsistent_edges`` (two faces traversing it in the same direction, i.e.
    incoherent orientation)."""
    f = np.asarray(faces, np.int64)
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    n = int(f.max()) + 1 if len(f) else 1
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key = lo * n + hi
    directed = np.where(a < b, 1, -1).astype(np.int8)
    order = np.argsort(key, kind="stable")
    key, directed = key[order], directed[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    count = np.diff(np.r_[start, len(key)])
    dirsum = np.add.reduceat(directed.astype(np.int64), start)
    return {
        "edges": int(len(start)),
        "boundary_edges": int((count == 1).sum()),
        "non_manifold_edges": int((count > 2).sum()),
        "inconsistent_edges": int(((count == 2) & (dirsum != 0)).sum()),
    }


def _topology_ok(ms_or_faces) -> bool:
    if isinstance(ms_or_faces, np.ndarray):
        t = edge_topology(ms_or_faces)
        return t["boundary_edges"] == 0 and t["non_manifold_edges"] == 0
    t = ms_or_faces.get_topological_measures()
    return (
        t["boundary_edges"] == 0 and t["non_two_manifold_edges"] == 0 and t["non_two_manifold_vertices"] == 0
    )


def _repair_after_collapse(verts, faces):
    """Repair what fast-simplification's unconstrained collapses leave on thin parts:
    duplicate faces (zero-volume fins), faces on non-manifold edges, non-manifold
    vertices, then close the small holes this leaves and drop shards of fewer than 4
    faces (which no closed surface has) that the repairs cut off (pymeshlab). Returns
    ``(verts, faces, ok)`` where ``ok`` says the result is closed and manifold."""
    if _topology_ok(np.asarray(faces)):
        return verts, faces, True
    ms = _meshset(verts, faces)
    if _topology_ok(ms):
        return verts, faces, True
    v, f = verts, faces
    for _ in range(2):
        ms.meshing_remove_duplicate_faces()
        ms.meshing_repair_non_manifold_edges(method="Remove Faces")
        ms.meshing_repair_non_manifold_vertices(vertdispratio=0)
        ms.meshing_close_holes(maxholesize=60, newfaceselected=False, selfintersection=False)
        m = ms.current_mesh()
        v, f = np.asarray(m.vertex_matrix(), np.float64), np.asarray(m.face_matrix(), np.int64)
        # a face or two cut off by the repairs cannot be closed: drop such shards (numpy;
        # pymeshlab's component filter crashed here now and then)
        n, lab = connected_components(v, f)
        small = np.bincount(lab, minlength=n) < 4
        if small.any():
            v, f = compact_mesh(v, f[~small[lab]])
        ms = _meshset(v, f)
        if _topology_ok(ms):
            break
    return v, f, _topology_ok(ms)


FAST_PASS_FACES = 250_000  # faces per fast-simplification pass (memory ~ 350 bytes per face)


def _collapse_representatives(n: int, collapses: np.ndarray) -> np.ndarray:
    """Final representative of every vertex after fast-simplification's collapse history
    (``collapses[i] = (i0, i1)``: ``i1`` was merged into ``i0``, which was alive then)."""
    rep = np.arange(n, dtype=np.int64)
    if len(collapses):
        rep[collapses[:, 1]] = collapses[:, 0]
    while True:  # path compression: a survivor of one collapse may be merged later
        nxt = rep[rep]
        if np.array_equal(nxt, rep):
            return rep
        rep = nxt


def fast_simplify(
    verts: np.ndarray, faces: np.ndarray, target: int, *, max_faces: int = FAST_PASS_FACES
) -> tuple[np.ndarray, np.ndarray]:
    """Quadric edge-collapse decimation to about ``target`` faces with fast-simplification,
    in bounded memory.

    fast-simplification holds about 350 bytes per face (its vertex, triangle and
    reference arrays, kept until its next call), so a mesh of more than ``max_faces``
    faces is decimated in z-slabs of at most ``max_faces`` faces (by face centroid), one
    after the other, each to the same fraction of its faces (:func:`_slab_pass`). The
    vertices a slab shares with another slab (its seam) must not move: fast-simplification
    never merges a border vertex into an interior one, only border vertices into each
    other, so its collapse history (``return_collapses``) is replayed without the
    collapses that touch a seam vertex. The other collapses, and so the positions of the
    vertices they keep, are those fast-simplification made; the slabs stay welded at
    identical seam vertices, so a closed mesh stays closed. Each seam keeps one ring of
    undecimated triangles: further passes with the slab boundaries moved by half a slab
    decimate those rings and bring the count to the target (within 1 %; once the mesh has
    no more than ``max_faces`` faces, with one plain pass). Meshes up to ``max_faces``
    faces take one plain pass.

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm).
    target : int
        Faces wanted.
    max_faces : int
        Most faces decimated in one fast-simplification call (memory).
    """
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    if len(faces) <= max_faces:
        dv, df = fast_simplification.simplify(verts, faces.astype(np.int32), target_count=int(target))
        return np.asarray(dv, np.float64), np.asarray(df, np.int64)
    v, f = verts, faces
    for k in range(6):
        v, f = _slab_pass(v, f, target, max_faces, shifted=bool(k % 2))
        if len(f) <= 1.01 * target or len(f) <= max_faces:
            break
    if len(f) > 1.01 * target:  # small enough now for one plain pass
        v, f = fast_simplify(v, f, target, max_faces=max(max_faces, len(f)))
    return v, f


def _slab_pass(verts, faces, target: int, max_faces: int, *, shifted: bool):
    """One pass of :func:`fast_simplify` over z-slabs (``shifted``: the first slab is half
    as thick, so the seams fall in the middle of the unshifted pass's slabs)."""
    n = len(faces)
    ratio = min(1.0, float(target) / n)
    n_slabs = int(np.ceil(n / max_faces))
    order = np.argsort(verts[faces, 2].mean(axis=1), kind="stable")
    step = n / n_slabs
    cuts = np.arange(1, n_slabs) * step
    if shifted:
        cuts = np.concatenate([[0.5 * step], cuts + 0.5 * step])
    chunks = np.split(order, np.round(cuts).astype(np.int64))
    slab_of_face = np.empty(n, np.int32)
    for k, chunk in enumerate(chunks):
        slab_of_face[chunk] = k
    lo = np.full(len(verts), len(chunks), np.int32)
    hi = np.full(len(verts), -1, np.int32)
    for c in range(3):
        np.minimum.at(lo, faces[:, c], slab_of_face)
        np.maximum.at(hi, faces[:, c], slab_of_face)
    seam = lo != hi  # used by faces of more than one slab
    del lo, hi, slab_of_face, order
    pos = verts.copy()
    out = []
    for k, chunk in enumerate(chunks):
        local, lf = np.unique(faces[chunk], return_inverse=True)
        lf = lf.reshape(-1, 3)
        dv, df, coll = fast_simplification.simplify(
            verts[local], lf.astype(np.int32), target_count=max(1, int(round(len(lf) * ratio))),
            return_collapses=True,
        )
        coll = np.asarray(coll, np.int64).reshape(-1, 2)
        # the vertices used after the full history are the output vertices, in index order
        full = _collapse_representatives(len(local), coll)[lf]
        alive = (full[:, 0] != full[:, 1]) & (full[:, 1] != full[:, 2]) & (full[:, 0] != full[:, 2])
        used = np.unique(full[alive])
        if len(used) != len(dv) or not np.array_equal(used[np.asarray(df, np.int64)], full[alive]):
            raise RuntimeError(f"fast-simplification's collapse history does not explain its output (slab {k})")
        del full, alive
        fixed = seam[local]
        keep = ~(fixed[coll[:, 0]] | fixed[coll[:, 1]])
        rep = _collapse_representatives(len(local), coll[keep])
        free = ~fixed[used]
        pos[local[used[free]]] = np.asarray(dv, np.float64)[free]
        f = rep[lf]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        out.append(local[f])
    return compact_mesh(pos, np.concatenate(out))


DECIMATORS = ("auto", "fast", "quadric")
_NO_DEVIATION = {"mean_mm": 0.0, "rms_mm": 0.0, "p95_mm": 0.0, "max_mm": 0.0, "samples": 0, "method": "none"}


def decimation_target(n_faces: int, ratio: float, target_faces: int = 0) -> int:
    """The face count to decimate to: ``target_faces`` (if > 0, at most ``n_faces``), else
    ``ratio`` (0, 1] of ``n_faces``, rounded.

    Parameters
    ----------
    n_faces : int
        Faces of the mesh.
    ratio : float
        Share of the faces kept, used when ``target_faces`` is 0.
    target_faces : int
        Faces wanted (0 = use ``ratio``).
    """
    if target_faces and target_faces > 0:
        return min(n_faces, int(target_faces))
    if not (0.0 < ratio <= 1.0):
        raise InputError(f"mesh.decimate_ratio must be in (0, 1], not {ratio!r}")
    return int(round(n_faces * float(ratio)))


def _fast_decimate(verts, faces, target: int):
    """fast-simplification to ``target`` faces, then :func:`_repair_after_collapse`:
    ``(verts, faces, closed_and_manifold)``."""
    dv, df = fast_simplify(verts, faces, target)
    dv, df = compact_mesh(np.asarray(dv, np.float64), np.asarray(df, np.int64))
    return _repair_after_collapse(dv, df)


def _quadric_decimate(verts, faces, target: int):
    """pymeshlab's topology-preserving quadric edge collapse to ``target`` faces."""
    ms = _meshset(verts, faces)
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=target, preservetopology=True, optimalplacement=True, autoclean=True
    )
    m = ms.current_mesh()
    return compact_mesh(np.asarray(m.vertex_matrix(), np.float64), np.asarray(m.face_matrix(), np.int64))


def decimate_mesh(verts: np.ndarray, faces: np.ndarray, *, ratio: float = 0.25, target_faces: int = 0,
                  measure: bool = True, method: str = "auto", log=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Quadric edge-collapse decimation to ``target_faces`` faces (if > 0) or to
    ``ratio`` of the faces kept (``ratio`` 1 and no target: unchanged).

    ``method``: ``fast`` = fast-simplification (fast, but its collapses are not
    topology-checked: on thin parts it can leave a few non-manifold edges, which are
    repaired); ``quadric`` = pymeshlab ``meshing_decimation_quadric_edge_collapse`` with
    topology preservation (about 10x slower); ``auto`` (default) = ``fast``, and
    ``quadric`` instead when the input was closed and manifold but the repaired fast
    result is not (a printable mesh stays printable).

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm).
    ratio : float
        Share (0, 1] of the faces kept, when ``target_faces`` is 0.
    target_faces : int
        Faces wanted (0 = use ``ratio``).
    measure : bool
        Measure the surface deviation (mm) the decimation introduced.
    method : str
        ``auto``, ``fast`` or ``quadric`` (above).
    log : logging.Logger, optional
        Told when ``auto`` falls back to ``quadric``.

    Returns
    -------
    (verts, faces, deviation)
        ``deviation`` is :func:`surface_deviation` (zeros when nothing was decimated or
        ``measure`` is false) plus the face counts before and after and the method used.
    """
    n = len(faces)
    target = decimation_target(n, ratio, target_faces)
    if target >= n:
        return verts, faces, {**_NO_DEVIATION, "faces_before": n, "faces_after": n, "decimator": "none"}
    if method not in DECIMATORS:
        raise InputError(f"decimation method must be auto, fast or quadric, not {method!r}")
    if method in ("auto", "fast"):
        input_ok = _topology_ok(np.asarray(faces)) if method == "auto" else False
        dv, df, ok = _fast_decimate(verts, faces, target)
        used = "fast-simplification"
        if method == "auto" and input_ok and not ok:
            if log:
                log.info("fast-simplification broke the closed surface; using pymeshlab's "
                         "topology-preserving quadric")
            method = "quadric"
    if method == "quadric":
        dv, df = _quadric_decimate(verts, faces, target)
        used = "pymeshlab quadric (topology preserving)"
    dev = surface_deviation(verts, dv, df) if measure else dict(_NO_DEVIATION)
    dev.update(faces_before=int(n), faces_after=int(len(df)), decimator=used)
    return dv, df, dev


DECIMATE_RETRIES = 2  # beyond its error bound decimation keeps twice the faces, at most this often (0.25 -> 0.5 -> 1)


def bounded_decimate(verts: np.ndarray, faces: np.ndarray, *, ratio: float = 0.25, target_faces: int = 0,
                     max_mean_mm: float = 0.0, log=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """:func:`decimate_mesh` with an error bound: when the surface deviation it measures
    (mean, original vertices to the decimated surface) exceeds ``max_mean_mm``, the mesh is
    decimated again from the original to twice the faces kept, at most
    :data:`DECIMATE_RETRIES` times (the last: no decimation). The deviation gains
    ``bound_mm`` and ``targets`` (the face counts tried).

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm).
    ratio, target_faces
        As :func:`decimate_mesh`.
    max_mean_mm : float
        Largest mean deviation (mm) accepted (0 = no bound).
    log : logging.Logger, optional
    """
    n = len(faces)
    target = decimation_target(n, ratio, target_faces)
    targets = []
    for attempt in range(DECIMATE_RETRIES + 1):
        targets.append(int(target))
        dv, df, dev = decimate_mesh(verts, faces, target_faces=target if target < n else 0,
                                    ratio=1.0 if target >= n else ratio, log=log)
        if not max_mean_mm or dev["mean_mm"] <= max_mean_mm or target >= n:
            break
        if log:
            log.info("decimation to %d faces moved the surface by %.3g mm on average (> %.3g mm): keeping more faces",
                     len(df), dev["mean_mm"], max_mean_mm)
        target = n if attempt + 1 == DECIMATE_RETRIES else min(n, 2 * target)
    dev.update(bound_mm=float(max_mean_mm), targets=targets)
    return dv, df, dev


# ----------------------------------------------------------------------------- export


# ----------------------------------------------------------------------------- entry


def mesh_volume(
    volume: np.ndarray,
    threshold: float,
    spacing_um_zyx: tuple[float, float, float],
    params: MeshParams | None = None,
    *,
    log=None,
    stages: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Array-level pipeline of :func:`mesh_specimen`: ``(verts mm, faces, stats)``;
    ``stages``, where given, gets each step's mesh (:func:`grindstack.fidelity.stage_meshes`).

    Parameters
    ----------
    volume : ndarray (nz, ny, nx)
        Grey volume; the fossil is brighter than ``threshold``.
    threshold : float
        Grey level of the surface.
    spacing_um_zyx : (sz, sy, sx)
        Voxel spacing in µm (slice spacing, row pitch, column pitch).
    params : MeshParams, optional
        The ``mesh`` config (default: the schema's defaults).
    log : logging.Logger, optional
        Where the steps report.
    """
    params = MeshParams() if params is None else params
    v, f, stats, _ = _mesh_pipeline([volume], threshold, spacing_um_zyx, params, log=log, stages=stages)
    pop_thumbnails(stats["islands"])
    return v, f, stats


def _timed(timings: dict, key: str, step, *args, **kwargs):
    """``step(*args, **kwargs)``, the seconds it took stored in ``timings[key]``."""
    t = time.perf_counter()
    out = step(*args, **kwargs)
    timings[key] = time.perf_counter() - t
    return out


def volume_view(volume, threshold: float, spacing_mm_zyx, origin_mm_xyz, sample=None) -> VolumeView:
    """The :class:`grindstack.pieces.VolumeView` of a meshed volume, for :func:`split_islands`:
    the matrix's spread from ``sample`` (voxels of it) or from :func:`grey_sample`."""
    spread = matrix_spread(grey_sample(volume) if sample is None else sample, threshold)
    return VolumeView(volume, float(threshold), tuple(float(s) for s in spacing_mm_zyx),
                      tuple(float(o) for o in origin_mm_xyz), spread)


def _march_volume(holder: list, threshold: float, spacing_um_zyx, params: MeshParams, timings: dict, log=None):
    """Steps 1 and 2 (average-down, marching cubes) on the volume popped from ``holder``.
    Returns ``(verts, faces, spacing_mm_zyx, grey, occupancy, view)``: the spacing of the
    volume meshed, the volume's :func:`grey_summary`, the meshed volume's
    :func:`boundary_occupancy` and its :class:`grindstack.pieces.VolumeView` (the only
    reference left to the volume: the caller drops it after the clean-up)."""
    volume = holder.pop()
    f = int(params.downsample)
    spacing_mm = np.asarray(spacing_um_zyx, np.float64) / 1000.0
    vol = _timed(timings, "downsample_s", downsample_volume, volume, f)
    origin = tuple(((f - 1) / 2.0) * spacing_mm[::-1])  # x, y, z of the first block's centre
    spacing_ds = spacing_mm * f
    v, fc = _timed(timings, "marching_cubes_s", isosurface, vol, threshold, tuple(spacing_ds), params.close_boundary,
                   origin_mm_xyz=origin)
    sample, lo, hi = _grey_pass(volume, 2_000_000)
    grey = summary_of_sample(sample, lo, hi)
    occupancy = boundary_occupancy(vol, threshold)
    # the matrix's spread in the volume meshed (an average-down lowers it)
    view = volume_view(vol, threshold, spacing_ds, origin, sample if f == 1 else None)
    del volume, vol, sample
    if len(fc) < MIN_FACES:
        raise _no_surface(grey, threshold, f"a tiny surface of {len(fc)} faces")
    if log:
        log.info("marching cubes: %d vertices, %d faces", len(v), len(fc))
    return v, fc, spacing_ds, grey, occupancy, view


def smoothing_report(method: str, iterations: int, volume_before_mm3: float, volume_after_mm3: float) -> dict:
    """The ``smoothing`` entry of the stats: the method, the passes, the enclosed volume
    (mm³) before and after, and its change (% of the volume before; 0 when that is 0).

    Parameters
    ----------
    method : str
        Smoothing method.
    iterations : int
        Smoothing passes.
    volume_before_mm3, volume_after_mm3 : float
        Enclosed volume (mm³) before and after smoothing.
    """
    change = 100.0 * (volume_after_mm3 - volume_before_mm3) / volume_before_mm3 if volume_before_mm3 else 0.0
    return {"method": method, "iterations": int(iterations), "volume_before_mm3": volume_before_mm3,
            "volume_after_mm3": volume_after_mm3, "volume_change_pct": change}


def _log_mesh(log, stats: dict) -> None:
    dev = stats["decimation"]
    log.info("mesh: %d faces, %.4g mm³, %.4g mm², watertight=%s, %d component(s); decimation deviation mean "
             "%.3g mm, p95 %.3g mm", stats["faces"], stats["volume_mm3"], stats["area_mm2"], stats["watertight"],
             stats["components"], dev["mean_mm"], dev["p95_mm"])


def _mesh_pipeline(holder: list, threshold: float, spacing_um_zyx, params: MeshParams, log=None,
                   stages: dict | None = None):
    """The pipeline of :func:`mesh_volume`; ``holder`` is a one-item list with the volume,
    emptied at the start so the volume's memory can be released after marching cubes.
    ``stages``, where given, gets each step's mesh (``marching_cubes``, ``islands``,
    ``smoothed``, ``decimated``). Returns ``(verts, faces, stats, (removed_verts, removed_faces))``."""
    stages = {} if stages is None else stages
    if params.smooth_method not in SMOOTH_METHODS:
        raise InputError(
            f"mesh.smooth_method must be one of {', '.join(SMOOTH_METHODS)}, not {params.smooth_method!r}"
        )
    timings = {}
    v, fc, spacing_ds, grey, occupancy, view = _march_volume(holder, threshold, spacing_um_zyx, params, timings, log)
    stages["marching_cubes"] = (v, fc)
    v, fc, rv, rf, islands = _timed(
        timings, "clean_s", split_islands, v, fc, min_island_mm3=params.min_island_mm3,
        min_island_voxels=params.min_island_voxels, voxel_mm3=float(np.prod(spacing_ds)),
        voxel_mm=float(np.max(spacing_ds)), min_island_faces=params.min_island_faces,
        min_island_fraction=params.min_island_fraction, keep_largest=params.keep_largest,
        keep_elongated=params.keep_elongated, view=view, log=log, screen_grains=params.screen_grains)
    islands["matrix"] = view.spread
    del view  # the volume's memory can go now
    if len(fc) < MIN_FACES:
        raise _no_surface(grey, threshold, f"only {len(fc)} faces after island removal")
    stages["islands"] = (v, fc)
    raw_volume = float(face_area_volume(v, fc)[1].sum())
    v, fc = _timed(timings, "smooth_s", smooth_mesh, v, fc, method=params.smooth_method,
                   iterations=params.smooth_iterations,
                   max_shift_mm=float(params.smooth_max_shift_voxels) * float(spacing_ds.min()))
    stages["smoothed"] = (v, fc)
    smooth_volume = float(face_area_volume(v, fc)[1].sum())
    v, fc, dev = _timed(timings, "decimate_s", bounded_decimate, v, fc, ratio=params.decimate_ratio,
                        target_faces=params.decimate_faces,
                        max_mean_mm=float(params.decimate_max_mean_voxels) * float(spacing_ds.min()), log=log)
    stages["decimated"] = (v, fc)
    stats = _timed(timings, "stats_s", mesh_stats, v, fc)
    stats.update(
        threshold=float(threshold),
        spacing_mm=dict(zip(("z", "y", "x"), spacing_ds.tolist(), strict=True)),
        source_spacing_um=dict(zip(("z", "y", "x"), (float(s) for s in spacing_um_zyx), strict=True)),
        downsample=int(params.downsample),
        grey_levels=grey,
        smoothing=smoothing_report(params.smooth_method, params.smooth_iterations, raw_volume, smooth_volume),
        decimation=dev,
        islands=islands,
        box_occupancy=occupancy,
        timings_s=timings,
    )
    if log:
        _log_mesh(log, stats)
    return v, fc, stats, (rv, rf)


def is_omezarr(path: Path) -> bool:
    """True when ``path`` is an OME-Zarr volume (a ``.zarr`` folder), not a TIFF."""
    path = Path(path)
    return path.suffix == ".zarr" or path.is_dir()


def volume_name(path: Path) -> str:
    """The reconstruction's name of a volume file: ``whole`` for ``whole.tif`` and
    ``whole.ome.zarr`` (the mesh's object name in the OBJ and GLB)."""
    name = Path(path).name
    for suffix in (".ome.zarr", ".zarr"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return Path(path).stem


def _input_paths(volume_path, threshold_json, volume_json) -> tuple[Path, Path, Path]:
    """``(volume, threshold JSON, volume JSON)`` of :func:`mesh_specimen` as paths, the
    volume's JSON beside a TIFF by default (an OME-Zarr volume must name it)."""
    volume_path = Path(volume_path)
    if volume_json is None and is_omezarr(volume_path):
        raise InputError(f"{volume_path}: an OME-Zarr volume needs its summary JSON (volume_json=<recon>.json)")
    return volume_path, Path(threshold_json), volume_path.with_suffix(".json") if volume_json is None else Path(volume_json)


def _read_specimen(volume_path: Path, threshold_json: Path, log=None):
    """The threshold, the volume (in a one-item list, see :func:`_mesh_pipeline`) and its
    spacing (µm, z y x). An OME-Zarr volume is its level 0 opened, not read: every step
    reads slabs of it."""
    if not volume_path.exists():
        raise InputError(f"{volume_path}: volume file does not exist")
    threshold = read_threshold(threshold_json)
    if is_omezarr(volume_path):
        volume, spacing_um = open_volume(volume_path, 0)
    else:
        volume, spacing_um = read_volume_tiff(volume_path)
    if log:
        log.info("%s: volume %s %s, spacing %s µm (z, y, x), threshold %g", volume_path, tuple(volume.shape),
                 volume.dtype, spacing_um, threshold)
    return threshold, [volume], spacing_um


def shift_to_registered_frame(verts: np.ndarray, removed_verts: np.ndarray, stats: dict, shift_mm_xyz):
    """Move the mesh, the removed islands and the boxes in ``stats`` (updated in place, with
    ``origin_shift_mm_xyz``) by ``shift_mm_xyz`` (:func:`grindstack.imaging.block_origin_mm`). Returns
    ``(verts, removed_verts)``.

    Parameters
    ----------
    verts, removed_verts : ndarray (n, 3)
        The mesh's and the removed islands' vertices (mm).
    stats : dict
        The stats of :func:`_mesh_pipeline` (``bbox_mm`` and ``islands``).
    shift_mm_xyz : (x, y, z)
        The shift (mm).
    """
    shift = shift_mm_xyz
    if any(shift):
        verts = verts + np.asarray(shift)
        for key in ("min", "max"):
            stats["bbox_mm"][key] = (np.asarray(stats["bbox_mm"][key]) + shift).tolist()
    stats["origin_shift_mm_xyz"] = list(shift)
    if any(shift) and len(removed_verts):
        removed_verts = removed_verts + np.asarray(shift)
    isl = stats["islands"]
    for r in isl["largest_removed"] + isl.get("kept_by_rule", []) + isl.get("rejected_by_rule", []):
        for key in ("min", "max"):
            r["bbox_mm"][key] = (np.asarray(r["bbox_mm"][key]) + shift).tolist()
    return verts, removed_verts


def pop_thumbnails(islands: dict) -> list[tuple[dict, np.ndarray]]:
    """Take the thumbnails (RGB arrays) out of the pieces the rule judged in ``islands``
    (:func:`island_report`): ``[(record, image), ...]``, kept pieces first."""
    out = []
    for r in islands.get("kept_by_rule", []) + islands.get("rejected_by_rule", []):
        img = r.pop("thumbnail", None)
        if img is not None:
            out.append((r, img))
    return out


def write_piece_thumbnails(islands: dict, folder: Path) -> None:
    """Write the thumbnail of every piece the rule judged (kept: ``kept_01.png``...,
    removed: ``removed_01.png``...) into ``folder``, replaced whole (written beside it
    first: a killed job leaves the old folder or none), and record each file's path in its
    piece's ``thumbnail``."""
    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    counts = {"kept": 0, "removed": 0}
    kept_ids = {id(r) for r in islands.get("kept_by_rule", [])}
    for r, img in pop_thumbnails(islands):
        kind = "kept" if id(r) in kept_ids else "removed"
        counts[kind] += 1
        name = f"{kind}_{counts[kind]:02d}.png"
        save_png(img, tmp / name)
        r["thumbnail"] = str(folder / name)
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)


def _gate_mesh(stats: dict, close_boundary: bool, *, contact_png, removed_ply, specimen: str, qc_strict: bool,
               qc_failed_dir, pieces_dir=None, log=None) -> dict:
    """:func:`mesh_checks` of the mesh through :func:`grindstack.qc.gate` (raises when strict and failing)."""
    checks = mesh_checks(stats, stats["islands"], stats["box_occupancy"], close_boundary=close_boundary,
                         figures={"contact_sheet": str(contact_png) if contact_png else None,
                                  "removed": str(removed_ply) if removed_ply else None,
                                  "pieces": str(pieces_dir) if pieces_dir else None})
    return gate(checks, specimen=specimen, strict=qc_strict, log=log,
                evidence=(Path(qc_failed_dir), []) if qc_failed_dir else None)


EMPTY_PLY = (b"ply\nformat binary_little_endian 1.0\ncomment no island was removed\n"
             b"element vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
             b"element face 0\nproperty list uchar int vertex_indices\nend_header\n")


def write_removed_islands(verts: np.ndarray, faces: np.ndarray, path: Path) -> None:
    """The islands the clean-up removed as a binary PLY (mm); a valid PLY without elements when none was.

    Parameters
    ----------
    verts, faces : ndarray
        The removed islands (mm; no faces when none was removed).
    path : Path
        The PLY file (written atomically).
    """
    if len(faces):
        export_mesh(verts, faces, ply=path)
    else:
        with atomic_path(Path(path)) as tmp:
            tmp.write_bytes(EMPTY_PLY)


def _write_side_files(removed_verts, removed_faces, removed_ply: Path | None, qc_failed_dir: Path | None) -> None:
    """The removed islands' PLY (when asked for), and the QC failure evidence of an earlier
    run cleared (the mesh passed)."""
    if removed_ply is not None:
        write_removed_islands(removed_verts, removed_faces, removed_ply)
    if qc_failed_dir:
        clear_failure_evidence(qc_failed_dir)


def _write_stats(stats: dict, stats_json: Path, timing_json: Path | None, volume_tif: Path, threshold_json: Path):
    """The stats JSON (without the timings, byte-identical run to run) and the timing JSON
    (the key ``volume_tif`` names the volume read, a TIFF or an OME-Zarr folder)."""
    stats["volume_tif"] = str(volume_tif)
    stats["threshold_json"] = str(threshold_json)
    stats["units"] = {"ply_stl_obj": "mm", "glb": "m (mm vertex data, node scale 0.001, z-up rotated to glTF +Y)"}
    timings = stats.pop("timings_s")
    write_json(stats_json, stats)
    if timing_json is not None:
        write_json(timing_json, {"volume_tif": str(volume_tif), "timings_s": timings})
    stats["timings_s"] = timings


def mesh_specimen(
    volume_path: Path, threshold_json: Path, params: MeshParams | None = None, *,
    out_ply: Path, out_stl: Path, out_obj: Path, out_glb: Path, stats_json: Path, timing_json: Path | None = None,
    removed_ply: Path | None = None, contact_png: Path | None = None, qc_strict: bool = True,
    qc_failed_dir: Path | None = None, specimen: str = "", volume_json: Path | None = None,
    pieces_dir: Path | None = None, log=None,
) -> dict:
    """Mesh a volume at the threshold in ``threshold_json``; write the mesh files and the
    stats JSON. Returns the stats. An OME-Zarr volume is read slab by slab (level 0,
    :data:`SLAB_VOXELS`), never whole; a TIFF whole. The same array gives the same files.

    Parameters
    ----------
    volume_path, threshold_json : Path
        The volume (``<recon>.ome.zarr``, or a TIFF; spacing in µm) and its ``threshold.json``.
    params : MeshParams, optional
        The ``mesh`` config (default: the schema's defaults).
    out_ply, out_stl, out_obj, out_glb : Path
        The mesh as PLY, STL, OBJ (mm) and GLB (metres via node scale).
    stats_json, timing_json : Path
        The stats (byte-identical run to run) and the seconds each step took (``{"timings_s": ...}``).
    removed_ply, pieces_dir : Path, optional
        The islands removed by the clean-up (same frame; an empty PLY when none), and the
        thumbnails of the pieces the island rule judged (:func:`write_piece_thumbnails`).
    contact_png : Path, optional
        The contact sheet the QC points to.
    qc_strict, qc_failed_dir, specimen
        :func:`mesh_checks` go through :func:`grindstack.qc.gate` (under ``"qc"``): strict, a mesh that is the
        block stops here, the checks go to ``qc_failed_dir``; ``specimen`` names it (default: from the path).
    volume_json : Path, optional
        The volume's ``<recon>.json`` (its average-down places the mesh in the registered
        frame, :func:`grindstack.imaging.block_origin_mm`; required with an OME-Zarr, default
        beside a TIFF; a missing file = not averaged down).

    Raises
    ------
    InputError
        Naming the files when the threshold gives no usable surface (grey levels, a suggestion).
    """
    params = MeshParams() if params is None else params
    t0 = time.perf_counter()
    volume_path, threshold_json, volume_json = _input_paths(volume_path, threshold_json, volume_json)
    threshold, holder, spacing_um = _read_specimen(volume_path, threshold_json, log)
    read_s = time.perf_counter() - t0
    try:
        v, f, stats, (rv, rf) = _mesh_pipeline(holder, threshold, spacing_um, params, log=log)
    except InputError as exc:
        raise InputError(f"{volume_path} with {threshold_json}: {exc}") from None
    # an averaged-down volume's first voxel is at the centre of a block of registered voxels: into that frame
    v, rv = shift_to_registered_frame(v, rv, stats, block_origin_mm(volume_json, spacing_um))
    write_piece_thumbnails(stats["islands"], pieces_dir) if pieces_dir is not None else pop_thumbnails(stats["islands"])
    stats["qc"] = _gate_mesh(stats, params.close_boundary, contact_png=contact_png, removed_ply=removed_ply,
                             specimen=specimen or volume_path.parent.parent.name, qc_strict=qc_strict,
                             qc_failed_dir=qc_failed_dir, pieces_dir=pieces_dir, log=log)
    t = time.perf_counter()
    export_mesh(v, f, ply=out_ply, stl=out_stl, obj=out_obj, glb=out_glb, name=volume_name(volume_path))
    _write_side_files(rv, rf, removed_ply, qc_failed_dir)
    stats["timings_s"].update(read_s=read_s, export_s=time.perf_counter() - t, total_s=time.perf_counter() - t0)
    _write_stats(stats, stats_json, timing_json, volume_path, threshold_json)
    return stats
