"""Marching cubes at the threshold, in z-chunks, in mm (pipeline step 2, :func:`isosurface`).

The marching level (:func:`level_for`), the box of above-threshold voxels meshed with its
padding (:class:`MeshingWindow`, :func:`meshing_window`, :func:`window_slab`), the chunks of
:data:`MARCH_CHUNK_VOXELS` (:func:`chunk_ranges`), their exact seam welding
(:func:`seam_matches`, :func:`weld_chunks`) and the window's voxels to mm (:func:`window_to_mm`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skimage.measure import marching_cubes

from grindstack.io import InputError
from grindstack.mesh.slabs import _extremes, _no_surface, is_lazy, iter_slabs, slab_step
from grindstack.params import MeshParams

#: Voxels per marching-cubes chunk by default (:func:`chunk_ranges`): a chunk is held as
#: float32 (64 MB) with marching cubes' own arrays. The chunking sets the vertex order, so
#: changing it changes the files (not the surface).
MARCH_CHUNK_VOXELS = 16_000_000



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
    close_boundary: bool = MeshParams.close_boundary,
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
