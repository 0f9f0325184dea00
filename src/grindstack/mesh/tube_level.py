"""A tube-aware level for thin structures blurred below the threshold (pipeline step 1b, #28).

Thin spines and tubes (radius ~1.5 px) rising out of the grinding plane show in each slice
as short bright streaks whose core the registration's resampling and partial volume bring
down to the threshold: marching cubes at the threshold loses them. :func:`tube_raise` raises
such voxels by ``delta`` matrix sigmas before marching cubes (a "tube-aware hysteresis"):

1. **Noise guard** (:func:`noise_guard`, on the mesh stage's grey sample): only a volume with
   a measurable matrix noise and a partial-volume range is touched; a binary, quantised or
   CT volume goes to marching cubes as it is (the same array, the same files).
2. **Candidates**: voxels with a grey in ``(threshold - delta sigma, threshold]``, narrow and
   tube-like in their slice: the 2-D Hessian ridge response (:func:`ridge_response`, Sato's
   measure by differences of the slice smoothed to each of :data:`RIDGE_SCALES`) more than
   :data:`RIDGE_K` robust spreads above its median over the voxels below the threshold (from
   a regular sample of tiles, :func:`ridge_reference`), its best scale at most
   :data:`NARROW_MAX_PX`. The filter runs only on the tiles of :data:`TILE_PX` that hold
   band voxels next to (one tile, one slice) a body piece: most of a slice has none.
3. **Runs**: connected candidates (26-neighbourhood) are raised when the run touches a body
   piece (at least :data:`ANCHOR_VOXELS` voxels above the threshold), spans at least
   :data:`MIN_SLICES` slices and its brightest voxel is at most :data:`CORE_BELOW_SIGMA`
   under the threshold.

The volume is read slab by slab (:func:`grindstack.mesh.slabs.iter_slabs`' slabs, each with
:data:`HALO_SLICES` slices of its neighbours on both sides): the body pieces and the runs are
labelled within a slab and its halo, so a run or piece longer than the halo is judged on the
part of it the halo holds (a whole-volume labelling could see its far end touch the body or
reach the size). The raised voxels are kept as indices per slice, and :class:`RaisedView`
adds the raise when the marching-cubes chunks read the volume; the island rules judge the
original volume. Memory: one slab with its halo, ~14 bytes a voxel, never the volume.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from grindstack.mesh.slabs import grey_sample, slab_step, view_box
from grindstack.pieces import matrix_spread

#: Gaussian scales (px) of the per-slice Hessian ridge response.
RIDGE_SCALES = (1.0, 2.0, 3.0)
#: A candidate's best scale is at most this (px): a narrow ridge, not the edge of a wide body.
NARROW_MAX_PX = 2.0
#: A candidate's ridge response is more than this many robust spreads above its median.
RIDGE_K = 5.0
#: A run is raised only when its brightest voxel is at most this many sigmas under the threshold.
CORE_BELOW_SIGMA = 0.5
#: A body piece (the runs must touch one) has at least this many voxels above the threshold.
ANCHOR_VOXELS = 64
#: A run is raised only when it spans at least this many slices.
MIN_SLICES = 2
#: Side (px) of the tiles the ridge filter runs on.
TILE_PX = 32
#: Slices of the neighbouring slabs read with each slab to label the runs and pieces.
HALO_SLICES = 3
#: The regular sample the ridge response's median and spread come from: this share of the
#: volume's tiles, at least :data:`REFERENCE_MIN_TILES` and at most :data:`REFERENCE_TILES`
#: of them, on at most :data:`REFERENCE_SLICES` evenly spaced slices.
REFERENCE_SHARE = 0.05
REFERENCE_MIN_TILES = 32
REFERENCE_TILES = 512
REFERENCE_SLICES = 32

_ST = np.ones((3, 3, 3), bool)

__all__ = ["RaisedView", "noise_guard", "ridge_reference", "ridge_response", "tube_raise"]


def noise_guard(sample: np.ndarray, threshold: float, spread: dict) -> tuple[bool, str]:
    """``(on, why)``: whether the volume has a measurable matrix noise and partial-volume range,
    judged on the sampled voxels at or below the threshold: at least 16 distinct grey levels,
    a matrix sigma of at least 2 grey steps (the smallest step between its levels) and at
    least 1 % of them within 1 sigma under the threshold. A binary or few-level volume
    (synthetic, quantised CT) or one without a partial-volume band (CT) fails."""
    s = np.asarray(sample).reshape(-1)
    below = s[s <= threshold]
    if np.issubdtype(below.dtype, np.integer) and len(below):  # counting, not sorting
        lo = int(below.min())
        levels = (np.flatnonzero(np.bincount((below - lo).astype(np.int64))) + lo).astype(np.float64)
    else:
        levels = np.unique(below.astype(np.float64))
    below = below.astype(np.float64)
    step = float(np.diff(levels).min()) if len(levels) > 1 else 0.0
    sigma = float(spread["sigma"])
    band = float(np.mean(below > threshold - sigma)) if len(below) else 0.0
    why = (f"{len(levels)} grey levels below the threshold, sigma {sigma:.3g} = {sigma / step if step else 0:.2g} "
           f"steps, {100 * band:.2g} % within 1 sigma under it")
    return bool(len(levels) >= 16 and step > 0 and sigma >= 2 * step and band >= 0.01), why


def ridge_response(image: np.ndarray, scales=RIDGE_SCALES) -> tuple[np.ndarray, np.ndarray]:
    """Bright-ridge response of a 2-D image and whether its best scale is narrow: per scale s,
    ``s² max(0, -λ_min)`` with λ_min the smaller eigenvalue of the Hessian (Sato's 2-D
    measure), the Hessian by central differences of the image smoothed to s (a cascade of
    Gaussian filters, each scale from the previous one); ``(max over the scales, best scale
    <= NARROW_MAX_PX)``."""
    g = np.asarray(image, np.float32)
    best = np.zeros(g.shape, np.float32)
    narrow = np.zeros(g.shape, bool)
    done = 0.0
    for s in scales:
        g = ndimage.gaussian_filter(g, float(np.sqrt(s * s - done * done)))
        done = s
        p = np.pad(g, 1, mode="reflect")
        c = p[1:-1, 1:-1]
        hrr = p[2:, 1:-1] + p[:-2, 1:-1] - 2 * c
        hcc = p[1:-1, 2:] + p[1:-1, :-2] - 2 * c
        hrc = np.float32(0.25) * (p[2:, 2:] + p[:-2, :-2] - p[2:, :-2] - p[:-2, 2:])
        r = np.float32(s * s) * np.maximum(np.sqrt(np.float32(0.25) * (hrr - hcc) ** 2 + hrc**2) - 0.5 * (hrr + hcc), 0)
        if s <= NARROW_MAX_PX:
            narrow |= r > best
        else:
            narrow &= best >= r
        np.maximum(best, r, out=best)
    return best, narrow


def _margin(scales) -> int:
    """Pixels around a tile the filter needs for exact values (the cascade's ``gaussian_filter``
    radii and the differences' one)."""
    done, m = 0.0, 1
    for s in scales:
        m += int(4.0 * float(np.sqrt(s * s - done * done)) + 0.5)
        done = s
    return m


def _tile_boxes(tiles: np.ndarray, shape_yx, margin: int) -> list[tuple[int, int, int, int]]:
    """The pixel boxes ``(y0, y1, x0, x1)`` to filter for ``tiles``: one per group of touching
    tiles, or the box of them all where that filters fewer pixels (margins included)."""
    ny, nx = shape_yx
    t = TILE_PX
    lab, _ = ndimage.label(tiles, np.ones((3, 3), bool))
    boxes = [(b[0].start * t, min(b[0].stop * t, ny), b[1].start * t, min(b[1].stop * t, nx))
             for b in ndimage.find_objects(lab)]
    if len(boxes) < 2:
        return boxes

    def padded(b):
        return (min(b[1] + margin, ny) - max(b[0] - margin, 0)) * (min(b[3] + margin, nx) - max(b[2] - margin, 0))

    one = (min(b[0] for b in boxes), max(b[1] for b in boxes), min(b[2] for b in boxes), max(b[3] for b in boxes))
    return [one] if padded(one) <= sum(padded(b) for b in boxes) else boxes


def _tile_responses(image: np.ndarray, tiles: np.ndarray, scales) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ridge_response` of ``image`` on the ``tiles`` (a bool grid of :data:`TILE_PX` tiles)
    only, each group of touching tiles filtered with its margin (the values are those of the
    whole image there); 0 and False elsewhere."""
    resp = np.zeros(image.shape, np.float32)
    narrow = np.zeros(image.shape, bool)
    ny, nx = image.shape
    m = _margin(scales)
    for y0, y1, x0, x1 in _tile_boxes(tiles, (ny, nx), m):
        py0, px0 = max(y0 - m, 0), max(x0 - m, 0)
        r, n = ridge_response(image[py0 : min(y1 + m, ny), px0 : min(x1 + m, nx)], scales)
        resp[y0:y1, x0:x1] = r[y0 - py0 : y1 - py0, x0 - px0 : x1 - px0]
        narrow[y0:y1, x0:x1] = n[y0 - py0 : y1 - py0, x0 - px0 : x1 - px0]
    keep = _tile_pixels(tiles, (ny, nx))
    return resp * keep, narrow & keep


def _tile_pixels(tiles: np.ndarray, shape_yx) -> np.ndarray:
    """The pixels (bool, ``shape_yx``) of the :data:`TILE_PX` tiles set in ``tiles``."""
    return np.kron(tiles, np.ones((TILE_PX, TILE_PX), bool))[: shape_yx[0], : shape_yx[1]]


def _tile_grid(shape_yx) -> tuple[int, int]:
    return -(-int(shape_yx[0]) // TILE_PX), -(-int(shape_yx[1]) // TILE_PX)


def ridge_reference(volume, threshold: float, scales=RIDGE_SCALES) -> tuple[float, float]:
    """``(median, robust spread)`` of the ridge response over the voxels at or below the
    threshold, from a regular sample of tiles (:data:`REFERENCE_SHARE` of them, within
    :data:`REFERENCE_MIN_TILES`..:data:`REFERENCE_TILES`) on at most
    :data:`REFERENCE_SLICES` evenly spaced slices (each slice's grid thinned evenly, its phase
    moving from slice to slice); the spread is 1.4826 x the median absolute deviation (at
    least 1e-12)."""
    nz = int(volume.shape[0])
    gy, gx = _tile_grid(volume.shape[1:])
    slices = np.unique(np.linspace(0, nz - 1, min(nz, REFERENCE_SLICES)).round().astype(int))
    tiles = min(REFERENCE_TILES, max(REFERENCE_MIN_TILES, REFERENCE_SHARE * nz * gy * gx))
    every = max(1, int(np.ceil(len(slices) * gy / (tiles / gx))))  # whole rows of tiles: one margin per row
    values = []
    for i, z in enumerate(slices):
        pick = np.zeros((gy, gx), bool)
        pick[(np.arange(gy) + 3 * i) % every == 0] = True
        if not pick.any():
            continue
        image = np.asarray(volume[int(z)])
        r, _ = _tile_responses(image, pick, scales)
        values.append(r[_tile_pixels(pick, image.shape) & (image <= threshold)])
    v = np.concatenate(values) if values else np.zeros(0, np.float32)
    if not len(v):
        return 0.0, 1e-12
    med = float(np.median(v))
    return med, max(1.4826 * float(np.median(np.abs(v - med))), 1e-12)


def _dilate(mask: np.ndarray) -> np.ndarray:
    """``mask`` grown by one voxel in the 26-neighbourhood (a separable 3 x 3 x 3 maximum)."""
    return ndimage.maximum_filter(mask.view(np.uint8), size=3).view(bool)


def _active_tiles(anchor: np.ndarray, band: np.ndarray) -> np.ndarray:
    """``(slices, tile rows, tile columns)``: the tiles holding band voxels within one tile and
    one slice of a body piece's voxels."""
    nz, ny, nx = anchor.shape
    gy, gx = _tile_grid((ny, nx))

    def any_in_tiles(mask):
        pad = np.zeros((nz, gy * TILE_PX, gx * TILE_PX), bool)
        pad[:, :ny, :nx] = mask
        return pad.reshape(nz, gy, TILE_PX, gx, TILE_PX).any(axis=(2, 4))

    return _dilate(any_in_tiles(anchor)) & any_in_tiles(band)


def _slab_raise(sub: np.ndarray, threshold: float, sigma: float, delta: float, ref, scales):
    """The raised voxels of one slab (with its halo): ``(mask, runs raised, runs refused)``."""
    above = sub > threshold
    lab_a, _ = ndimage.label(above, _ST)
    anchor = above & (np.bincount(lab_a.ravel())[lab_a] >= ANCHOR_VOXELS)
    del lab_a
    band = ~above & (sub > threshold - delta * sigma)
    del above
    active = _active_tiles(anchor, band)
    cand = np.zeros(sub.shape, bool)
    med, spread = ref
    for z in np.flatnonzero(active.any(axis=(1, 2))):
        r, narrow = _tile_responses(sub[z], active[z], scales)
        cand[z] = band[z] & narrow & ((r - med) / spread > RIDGE_K)
    del band
    lab, n = ndimage.label(cand, _ST)
    if n == 0:
        return cand, 0, 0
    touches = np.bincount(lab[_dilate(anchor) & cand], minlength=n + 1)[1:] > 0
    core = np.bincount(lab[cand & (sub >= threshold - CORE_BELOW_SIGMA * sigma)], minlength=n + 1)[1:] > 0
    span = np.array([sl[0].stop - sl[0].start for sl in ndimage.find_objects(lab)])
    ok = touches & core & (span >= MIN_SLICES)
    return np.concatenate([[False], ok])[lab], int(ok.sum()), int((~ok).sum())


def _raise_amount(dtype, delta: float, sigma: float) -> float:
    """The grey added to a raised voxel: ``delta`` sigma, rounded to a whole grey step (at
    least 1) for an integer volume (so the marching level stays the integer volume's)."""
    amount = float(delta) * float(sigma)
    return float(max(1, round(amount))) if np.issubdtype(np.dtype(dtype), np.integer) else amount


def tube_raise(volume, threshold: float, sample: np.ndarray, delta: float, scales=RIDGE_SCALES, log=None):
    """The volume marching cubes should mesh and the report: ``(volume or RaisedView, report)``.
    ``volume`` itself (the same object) when ``delta`` is 0, the guard is off or no voxel is
    raised; otherwise a :class:`RaisedView` of it (module docstring).

    Parameters
    ----------
    volume : ndarray or lazy volume (z, y, x)
        The grey volume (read slab by slab).
    threshold : float
        The surface's grey level.
    sample : ndarray or None
        A regular sample of the volume's voxels (:func:`grindstack.mesh.slabs.grey_sample`;
        None: taken here).
    delta : float
        The raise in matrix sigmas (``mesh.tube_level``; 0 = off).
    """
    sample = grey_sample(volume) if sample is None else sample
    spread = matrix_spread(sample, threshold)
    sigma = float(spread["sigma"])
    on, why = noise_guard(sample, threshold, spread) if delta > 0 else (False, "mesh.tube_level is 0")
    report = {"delta_sigma": float(delta), "guard": "on" if on else "off", "why": why, "voxels_raised": 0,
              "runs_raised": 0, "runs_refused": 0, "raise_grey": 0.0}
    if not on:
        return volume, report
    amount = _raise_amount(volume.dtype, delta, sigma)
    ref = ridge_reference(volume, threshold, scales)
    nz, step, h = int(volume.shape[0]), max(1, slab_step(volume) - 2 * HALO_SLICES), HALO_SLICES
    raised = {}
    for z0 in range(0, nz, step):
        a, b = max(0, z0 - h), min(nz, z0 + step + h)
        mask, runs, refused = _slab_raise(np.asarray(volume[a:b]), threshold, sigma, delta, ref, scales)
        report["runs_raised"] += runs
        report["runs_refused"] += refused
        for z in range(z0, min(z0 + step, nz)):
            idx = np.flatnonzero(mask[z - a]).astype(np.int64)
            if len(idx):
                raised[z] = idx
    n = int(sum(len(i) for i in raised.values()))
    report.update(voxels_raised=n, raise_grey=amount, sigma=sigma, ridge_median=ref[0], ridge_spread=ref[1])
    if log:
        log.info("tube level: %d voxels raised by %g (%g sigma) in %d runs (%d refused); %s", n, amount, delta,
                 report["runs_raised"], report["runs_refused"], why)
    return (RaisedView(volume, raised, amount) if n else volume), report


class RaisedView:
    """``source`` with ``amount`` added on the voxels ``raised`` (slice -> flat indices in the
    slice), computed when read: ``view[z0:z1, y0:y1, x0:x1]`` reads the source there. An
    integer source is seen as a wider integer type (its marching level is unchanged), a float
    one as float32."""

    def __init__(self, source, raised: dict, amount: float):
        self.source, self.raised, self.amount = source, raised, amount
        self.shape = tuple(int(n) for n in source.shape)
        src = np.dtype(source.dtype)
        self.dtype = np.dtype(np.int32 if src.itemsize <= 2 else np.int64) if np.issubdtype(src, np.integer) \
            else np.dtype(np.float32)
        self.ndim = 3

    def __getitem__(self, key) -> np.ndarray:
        box, squeeze = view_box(key, self.shape, "RaisedView")
        (z0, z1), (y0, y1), (x0, x1) = box
        out = np.asarray(self.source[z0:z1, y0:y1, x0:x1]).astype(self.dtype)
        nx = self.shape[2]
        for z in range(z0, z1):
            idx = self.raised.get(z)
            if idx is None:
                continue
            ys, xs = np.divmod(idx, nx)
            m = (ys >= y0) & (ys < y1) & (xs >= x0) & (xs < x1)
            out[z - z0, ys[m] - y0, xs[m] - x0] += self.dtype.type(self.amount)
        return out.squeeze(axis=tuple(squeeze)) if squeeze else out
