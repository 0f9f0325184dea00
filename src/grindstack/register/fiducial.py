"""Registration and cropping of a slice stack.

Every photo of a grinding run is aligned to a datum photo before anything else.

* **Fiducial method** (default): the sawn block's two polished perpendicular faces show in
  every photo as two straight sharp edges (light matrix against dark resin) meeting at a
  corner. Each edge is located to sub-pixel precision on every row/column (peak of the
  smoothed gradient profile, log-parabola interpolation), a line is fitted robustly
  (RANSAC on the coarse block outline, then iterative inlier least squares at full
  resolution) and the rigid transform that puts the corner and the edge angles where they
  are on the datum photo is computed.
* **Intensity method** (stacks without edges, and the fallback for photos whose edges are
  not found): rigid registration by phase correlation with an angle search, refined by a
  robust Gauss-Newton (Lucas-Kanade) fit, chained along the stack with drift control
  (every ``KEYFRAME_EVERY`` slices a direct registration to the datum corrects the chain).
* **Manual corrections** (TSV) are composed after the automatic transform.
* **Crop**: one box for all slices, in datum-photo pixels ``[x0, y0, x1, y1)``.

Transforms follow :mod:`grindstack.geometry`: ``G_i`` maps photo ``i`` onto the datum
photo, about the image centre.

:func:`register_specimen` runs these steps in order: :func:`check_register_params`, the
method (``auto``: :func:`choose_method`), pass 1 (the fiducial fits with the intensity
fallback, or the intensity chain with :func:`keyframes` and :func:`spread_drift_correction`),
:func:`apply_corrections`, the crop (explicit, or automatic and
:func:`shrink_crop_to_photos`), the table (:func:`write_transforms_tsv`) and plots, pass 2
(warp and write, :func:`stack_continuity`), and the gates (:func:`registration_checks`).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import math
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # the object-oriented API (no pyplot state): safe in a worker thread
from PIL import Image
from scipy import ndimage as ndi
from skimage.filters import threshold_otsu, window
from skimage.measure import LineModelND, ransac
from threadpoolctl import threadpool_limits

from grindstack.geometry import Rigid, warp_matrix_for_output
from grindstack.imaging import block_mean, channel_mean, is_grey
from grindstack.io import (
    InputError,
    SliceFile,
    atomic_path,
    json_default,
    read_slice,
    write_image,
    write_json,
    write_transforms_tsv,
)
from grindstack.params import Correction, RegisterParams, read_corrections
from grindstack.qc import Check, check, clear_failure_evidence, share
from grindstack.qc import gate as qc_gate

try:  # the compiled warp kernel (setup.py); without it warp_slice uses Pillow: the same bytes, slower
    from grindstack import _warp
except ImportError:
    _warp = None

CORNERS = ("top-left", "top-right", "bottom-left", "bottom-right")
METHODS = ("auto", "fiducial", "intensity", "none")
AUTO_SAMPLE = 7  # method auto: slices (datum included) whose fiducial fits are compared
COARSE_FACTOR = 4  # block outline and auto corner are found on a 4x average-down
KEYFRAME_EVERY = 5  # intensity method: direct registration to the datum every k slices
# Registered slices are lossless PNG, stored without deflate compression: writing takes
# ~3 ms instead of ~28 ms (zlib level 1, the best filter) per 812x592 colour slice, which
# is what lets registration keep up with reading; the files are ~1.7x larger (1.44 MB vs
# 0.83 MB there). For smaller files use {"png:compressionLevel": 1, "png:filter": 64}.
PNG_ATTRIBUTES = {"png:compressionLevel": 0, "png:filter": 8}  # filter 8 = NONE
RANSAC_STOP_PROBABILITY = 0.9999  # coarse lines: stop once a line this certainly has the most inliers

_log = logging.getLogger("grindstack.register")


class FiducialError(ValueError):
    """The fiducial edges cannot be found in an image."""


# ============================================================================ helpers


@contextlib.contextmanager
def single_threaded_blas():
    """Run a block with the BLAS (numpy's and scipy's OpenBLAS) limited to one thread.

    The fit calls small LAPACK routines (``polyfit``, SVD, 3x3 inverses) all the time;
    OpenBLAS then keeps its worker thread spinning (``sched_yield``), which on a 2-core
    machine takes a core away from the registration's own thread pool (measured: the
    process used twice the CPU time of its working thread). threadpoolctl restores the
    previous thread counts afterwards."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def _block_mean_f32(grey: np.ndarray, factor: int) -> np.ndarray:
    """Block mean by an integer factor as float32 (the image trimmed to a multiple).

    Bit for bit :func:`grindstack.imaging.block_mean` (``dtype=float32``; numpy's reduction
    adds each block row left to right, then the rows top to bottom, then divides), ~7x faster
    for the small factors registration uses: the sums run as whole-array float32 additions of
    strided views, in that order. Other factors, and an average-down one block wide or high
    (where numpy reorders the sum), go to ``block_mean``. ``tests/test_register.py`` checks
    the identity."""
    if factor <= 1:
        return grey
    h, w = grey.shape[0] // factor, grey.shape[1] // factor
    if factor > 5 or h < 2 or w < 2 or grey.ndim != 2 or grey.dtype != np.float32 or grey.strides[1] != 4:
        return block_mean(grey, factor, dtype=np.float32)
    v = grey[: h * factor, : w * factor].reshape(h, factor, w, factor)
    rows = v[:, :, :, 0].copy()
    for col in range(1, factor):
        rows += v[:, :, :, col]
    out = rows[:, 0].copy()
    for row in range(1, factor):
        out += rows[:, row]
    out /= np.float32(factor * factor)
    return out


def image_centre(shape) -> tuple[float, float]:
    """Centre ``((W-1)/2, (H-1)/2)`` of an image of shape ``(H, W, ...)``."""
    return ((shape[1] - 1) / 2.0, (shape[0] - 1) / 2.0)


def coarse_grey(image: np.ndarray, factor: int) -> np.ndarray:
    """Grey version of every ``factor``-th pixel (the centres of ``factor`` blocks):
    a cheap ``(h // factor, w // factor)`` preview of a colour photo."""
    h, w = image.shape[:2]
    o = factor // 2
    return channel_mean(image[o::factor, o::factor][: h // factor, : w // factor])


def block_mask(grey: np.ndarray, factor: int = COARSE_FACTOR) -> np.ndarray:
    """Coarse mask of the light block (Otsu threshold on an average-down, holes filled,
    largest component). Shape ``(h // factor, w // factor)``. ``grey`` may also be a
    ``(h, w, c)`` photo (then every ``factor``-th pixel is used: faster)."""
    small = _block_mean_f32(grey, factor) if grey.ndim == 2 else coarse_grey(grey, factor)
    small = ndi.uniform_filter(small, 3)
    if float(small.max() - small.min()) < 1e-6:
        return np.zeros(small.shape, bool)
    mask = _open_cross(small > threshold_otsu(small))
    lab, n = ndi.label(mask)
    if n == 0:
        return mask
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return _fill_holes(lab == int(np.argmax(sizes)))


def _open_cross(mask: np.ndarray) -> np.ndarray:
    """``ndi.binary_opening(mask, iterations=1)`` (the 4-neighbour cross, outside = False)
    as whole-array boolean operations on shifted views: the same pixels, ~10x faster on the
    coarse masks registration makes."""
    if min(mask.shape) < 3:
        return ndi.binary_opening(mask, iterations=1)
    ero = _erode_cross(mask)
    out = ero.copy()
    out[1:] |= ero[:-1]
    out[:-1] |= ero[1:]
    out[:, 1:] |= ero[:, :-1]
    out[:, :-1] |= ero[:, 1:]
    return out


def _erode_cross(mask: np.ndarray) -> np.ndarray:
    """``ndi.binary_erosion(mask, iterations=1)`` (the 4-neighbour cross, outside = False) of
    a 2-d mask at least 3 px on each side, as whole-array boolean operations."""
    ero = mask.copy()
    ero[0, :] = ero[-1, :] = ero[:, 0] = ero[:, -1] = False  # a neighbour outside is False
    ero[1:-1, 1:-1] &= mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    return ero


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """``ndi.binary_fill_holes(mask)``: the background parts not 4-connected to the image
    border become True. By labelling the background once instead of growing the outside
    (``binary_fill_holes`` dilates from the border until nothing changes)."""
    lab, n = ndi.label(~mask)
    if n == 0:
        return mask
    outside = np.zeros(n + 1, bool)
    for edge in (lab[0], lab[-1], lab[:, 0], lab[:, -1]):
        outside[edge] = True
    outside[0] = True  # label 0: the mask itself
    return ~outside[lab] | mask


# ============================================================================ fiducial edges


@dataclass(frozen=True)
class EdgeLine:
    """A fitted edge. ``horizontal`` edges are ``y = a + b x``, vertical ones ``x = a + b y``.

    ``angle_deg`` is the edge's rotation from its axis in the geometry convention
    (positive = clockwise on screen). ``angle_var_deg2`` is the variance of that angle
    from the fit. ``residual_px`` is the RMS perpendicular distance of the inliers.
    """

    side: str  # top | bottom | left | right
    a: float
    b: float
    residual_px: float
    inliers: int
    candidates: int
    angle_var_deg2: float

    @property
    def horizontal(self) -> bool:
        return self.side in ("top", "bottom")

    @property
    def angle_deg(self) -> float:
        return math.degrees(math.atan(self.b)) if self.horizontal else -math.degrees(math.atan(self.b))


@dataclass(frozen=True)
class FiducialFit:
    """The two fiducial edges of one photo.

    ``corner_xy`` is the corner point (intersection of the two lines) in pixels;
    ``angle_h_deg``/``angle_v_deg`` the rotations of the horizontal and vertical edge
    (geometry convention: positive = clockwise); ``residual_px`` the RMS of the inlier
    distances over both edges; ``shape`` the image ``(height, width)``.
    """

    corner: str
    corner_xy: tuple[float, float]
    h: EdgeLine
    v: EdgeLine
    shape: tuple[int, int]

    @property
    def angle_h_deg(self) -> float:
        return self.h.angle_deg

    @property
    def angle_v_deg(self) -> float:
        return self.v.angle_deg

    @property
    def residual_px(self) -> float:
        n = self.h.inliers + self.v.inliers
        return float(math.sqrt((self.h.residual_px**2 * self.h.inliers + self.v.residual_px**2 * self.v.inliers) / n))

    @property
    def inliers(self) -> tuple[int, int]:
        return (self.h.inliers, self.v.inliers)


def _sides_of(corner: str) -> tuple[str, str]:
    """The two sides of the block a corner joins: ``("top"|"bottom", "left"|"right")``."""
    vert, horiz = corner.split("-")
    return vert, horiz  # ("top"|"bottom", "left"|"right")


def _coarse_boundary(mask: np.ndarray, side: str, factor: int):
    """Per line of the coarse mask: the block boundary seen from ``side``, in full-res
    pixels. Returns (line coordinate (full-res), boundary position, valid, has_block)."""
    m = mask if side in ("top", "bottom") else mask.T  # lines = columns of m
    n_along, n_lines = m.shape
    has = m.any(axis=0)
    if side in ("top", "left"):
        first = np.argmax(m, axis=0)
        valid = has & (first > 0)
        pos = first * factor - 0.5
    else:
        last = n_along - 1 - np.argmax(m[::-1], axis=0)
        valid = has & (last < n_along - 1)
        pos = (last + 1) * factor - 0.5
    t = (np.arange(n_lines) + 0.5) * factor - 0.5
    return t, pos.astype(float), valid, has


def _coarse_line(mask: np.ndarray, side: str, factor: int, rng_seed: int = 0):
    """RANSAC line through the coarse boundary. Returns (a, b, inlier mask over lines,
    score) with ``pos = a + b t``; ``None`` when there are too few points."""
    t, pos, valid, has = _coarse_boundary(mask, side, factor)
    idx = np.flatnonzero(valid)
    if idx.size < 8 or has.sum() == 0:
        return None
    pts = np.column_stack([t[idx], pos[idx]])
    model, inl = ransac(
        pts, LineModelND, min_samples=2, residual_threshold=0.75 * factor, max_trials=200,
        stop_probability=RANSAC_STOP_PROBABILITY, rng=np.random.default_rng(rng_seed),
    )
    if model is None or inl is None or inl.sum() < 6:
        return None
    ti, pi = pts[inl, 0], pts[inl, 1]
    b, a = np.polyfit(ti, pi, 1)
    # one more consensus step against the least-squares line: the inlier set no longer
    # depends on which random sample RANSAC happened to stop at (it stops early)
    again = np.abs(pts[:, 1] - (a + b * pts[:, 0])) < 0.75 * factor
    if again.sum() >= 6 and not np.array_equal(again, inl):
        inl = again
        b, a = np.polyfit(pts[inl, 0], pts[inl, 1], 1)
    inlier_lines = np.zeros(t.size, bool)
    inlier_lines[idx[inl]] = True
    score = inl.sum() / has.sum()
    return float(a), float(b), inlier_lines, float(score)


def _intersect(h: tuple[float, float], v: tuple[float, float]) -> tuple[float, float]:
    """Intersection of ``y = ah + bh x`` and ``x = av + bv y``."""
    ah, bh = h
    av, bv = v
    y = (ah + bh * av) / (1.0 - bh * bv)
    x = av + bv * y
    return float(x), float(y)


def _edge_lines(n_lines: int, side: str, line_idx_ok: np.ndarray, corner_xy, factor: int, corner: str) -> np.ndarray:
    """Which full-res lines (columns for a horizontal edge, rows for a vertical one) to look
    for the edge on: those of the coarse line's inliers, away from the corner (the other
    edge), from the ends of the inlier run and from the image border (3 lines)."""
    horizontal = side in ("top", "bottom")
    t = np.arange(n_lines)
    ok = line_idx_ok[np.minimum(t // factor, line_idx_ok.size - 1)] & (t // factor < line_idx_ok.size)
    margin = 2 * factor + 4
    tc = corner_xy[0] if horizontal else corner_xy[1]
    vert, horiz = _sides_of(corner)
    forward = (horiz == "left") if horizontal else (vert == "top")  # block extends to larger t
    beyond = t > tc + margin if forward else t < tc - margin
    ok &= beyond
    ok &= ndi.binary_erosion(ok, iterations=2)
    ok[:3] = False
    ok[-3:] = False
    return ok


def _edge_gradient(grey: np.ndarray, side: str, lo: int, hi: int, sigma_px: float) -> np.ndarray:
    """The smoothed gradient across the edge in the strip ``[lo, hi)`` (along the normal),
    as ``(lines, along)``, signed so that the step from resin into the block is positive."""
    if side in ("top", "bottom"):
        strip = channel_mean(grey[lo:hi, :])
        g = ndi.gaussian_filter(strip, (sigma_px, 1.0), order=(1, 0), mode="nearest")
        g = g.T  # (lines, along)
    else:
        strip = channel_mean(grey[:, lo:hi])
        g = ndi.gaussian_filter(strip, (1.0, sigma_px), order=(0, 1), mode="nearest")
    if side in ("bottom", "right"):
        g = -g
    return g


def _subpixel_edge_positions(g: np.ndarray, tt: np.ndarray, pred: np.ndarray, lo: int, half: int,
                             side: str) -> tuple[np.ndarray, np.ndarray]:
    """The edge position (px, image coordinates) on each line ``tt``: the peak of the
    gradient ``g`` (:func:`_edge_gradient`, strip starting at ``lo``) within ``half`` px of
    the predicted position ``pred``, interpolated by a parabola through the logarithms of
    the three values at the peak (exact for a Gaussian-blurred step), or through the values
    where one is not positive. Returns the positions and which lines have a clear peak (not
    at the window's end, and at least 0.35 of the median peak height).

    Raises
    ------
    FiducialError
        Fewer than 20 lines with a positive peak.
    """
    centre = np.rint(pred).astype(int) - lo
    offs = np.arange(-half, half + 1)
    cols = np.clip(centre[:, None] + offs[None, :], 0, g.shape[1] - 1)
    win = g[tt[:, None], cols]
    k = np.argmax(win, axis=1)
    good = (k > 0) & (k < win.shape[1] - 1)
    rows = np.arange(tt.size)
    kk = np.clip(k, 1, win.shape[1] - 2)
    y0, y1, y2 = win[rows, kk - 1], win[rows, kk], win[rows, kk + 1]
    peak = y1
    good &= peak > 0
    if good.sum() < 20:
        raise FiducialError(f"the {side} edge has no contrast")
    good &= peak > 0.35 * np.median(peak[good])
    with np.errstate(divide="ignore", invalid="ignore"):
        pos_log = np.all([y0 > 0, y1 > 0, y2 > 0], axis=0)
        l0, l1, l2 = np.log(np.where(pos_log, y0, 1)), np.log(np.where(pos_log, y1, 1)), np.log(np.where(pos_log, y2, 1))
        den_log = l0 - 2 * l1 + l2
        den_lin = y0 - 2 * y1 + y2
        d = np.where(pos_log & (den_log < 0), 0.5 * (l0 - l2) / den_log, 0.5 * (y0 - y2) / den_lin)
    d = np.clip(np.nan_to_num(d), -0.5, 0.5)
    return cols[rows, kk] + d + lo, good


def _robust_edge_fit(tt: np.ndarray, pos: np.ndarray, a: float, b: float, side: str) -> tuple[float, float, np.ndarray]:
    """Least-squares line ``pos = aa + bb tt`` through the edge positions, starting from the
    coarse line ``a + b tt`` and iterating the inliers (within 3.5 robust sigmas, at least
    0.15 px) until they no longer change (at most 12 rounds). Returns ``(aa, bb, inliers)``.

    Raises
    ------
    FiducialError
        Fewer than 20 inlier lines.
    """
    r = pos - (a + b * tt)
    inl = np.abs(r - np.median(r)) < 2.0
    for _ in range(12):
        if inl.sum() < 20:
            raise FiducialError(f"the {side} edge is not straight ({int(inl.sum())} inlier lines)")
        bb, aa = np.polyfit(tt[inl], pos[inl], 1)
        r = pos - (aa + bb * tt)
        sig = 1.4826 * np.median(np.abs(r[inl]))
        new = np.abs(r) < max(3.5 * sig, 0.15)
        if np.array_equal(new, inl):
            break
        inl = new
    bb, aa = np.polyfit(tt[inl], pos[inl], 1)
    return aa, bb, inl


def _edge_line(side: str, tt: np.ndarray, pos: np.ndarray, aa: float, bb: float, inl: np.ndarray,
               candidates: int) -> EdgeLine:
    """The :class:`EdgeLine` of a fit: RMS perpendicular residual (px) of the inliers and
    the variance (deg²) of the edge angle from the slope's least-squares variance (the
    residual taken as at least 0.01 px)."""
    r = (pos - (aa + bb * tt))[inl] / math.sqrt(1 + bb * bb)
    rms = float(np.sqrt(np.mean(r**2)))
    ti = tt[inl]
    sxx = float(np.sum((ti - ti.mean()) ** 2))
    var_b = max(rms, 0.01) ** 2 / max(sxx, 1e-9)
    var_deg2 = math.degrees(1.0) ** 2 * var_b / (1 + bb * bb) ** 2
    return EdgeLine(side, float(aa), float(bb), rms, int(inl.sum()), candidates, float(var_deg2))


def _refine_edge(grey, side, a, b, line_idx_ok, corner_xy, factor, corner, sigma_px=1.0):
    """Sub-pixel edge positions along full-res lines near the coarse line
    ``pos = a + b t`` and a robust least-squares line fit."""
    h, w = grey.shape[:2]
    horizontal = side in ("top", "bottom")
    n_along = h if horizontal else w
    ok = _edge_lines(w if horizontal else h, side, line_idx_ok, corner_xy, factor, corner)
    tt = np.flatnonzero(ok)
    if tt.size < 20:
        raise FiducialError(f"the {side} edge is visible on only {tt.size} lines")
    half = factor + 3
    pred = a + b * tt
    lo = int(max(0, np.floor(pred.min()) - half - 4))
    hi = int(min(n_along, np.ceil(pred.max()) + half + 5))
    if hi - lo < 2 * half + 3:
        raise FiducialError(f"the {side} edge lies at the image border")
    g = _edge_gradient(grey, side, lo, hi, sigma_px)
    pos, good = _subpixel_edge_positions(g, tt, pred, lo, half, side)
    tt, pos = tt[good].astype(float), pos[good]
    aa, bb, inl = _robust_edge_fit(tt, pos, a, b, side)
    return _edge_line(side, tt, pos, aa, bb, inl, int(ok.sum()))


def corner_fit_score(fit: FiducialFit) -> float:
    """How good a pair of fiducial edges is, to choose the corner: the share of the
    candidate lines that are inliers, times the edges' length (inliers over the photo's
    height + width, counted fully from half of it), over the RMS residual + 0.05 px."""
    frac = (fit.h.inliers + fit.v.inliers) / max(1, fit.h.candidates + fit.v.candidates)
    length = (fit.h.inliers + fit.v.inliers) / (fit.shape[0] + fit.shape[1])
    return frac * min(1.0, 2 * length) / (fit.residual_px + 0.05)


def _best_corner_fit(grey: np.ndarray, factor: int, mask: np.ndarray) -> FiducialFit:
    """:func:`fit_fiducial_edges` at every corner; the fit with the best
    :func:`corner_fit_score` (the first of equals, in the order of ``CORNERS``)."""
    best, errors = None, []
    for cand in CORNERS:
        try:
            fit = fit_fiducial_edges(grey, cand, factor=factor, mask=mask)
        except FiducialError as e:
            errors.append(f"{cand}: {e}")
            continue
        score = corner_fit_score(fit)
        if best is None or score > best[0]:
            best = (score, fit)
    if best is None:
        raise FiducialError("no corner with two straight perpendicular edges (" + "; ".join(errors) + ")")
    return best[1]


def fit_fiducial_edges(image: np.ndarray, corner: str = "auto", *, factor: int = COARSE_FACTOR,
                       mask: np.ndarray | None = None) -> FiducialFit:
    """Find the two perpendicular fiducial edges of a photo and fit them.

    Parameters
    ----------
    image : ndarray
        ``(h, w)`` or ``(h, w, c)`` photo; the block is light, the resin dark.
    corner : str
        Where the fiducial corner lies on the block: ``top-left`` (resin above and left
        of the block), ``top-right``, ``bottom-left``, ``bottom-right``, or ``auto``.
    factor : int
        Average-down factor of the coarse block outline.
    mask : ndarray, optional
        The coarse block mask (:func:`block_mask`), if already computed.

    Returns
    -------
    FiducialFit

    Raises
    ------
    FiducialError
        When an edge cannot be found (hidden, no contrast, not straight) or the edges are
        not perpendicular within 2 degrees.
    """
    grey = image  # (h, w) or (h, w, c): converted to grey only where needed
    if mask is None:
        mask = block_mask(grey, factor)
    if corner == "auto":
        return _best_corner_fit(grey, factor, mask)
    if corner not in CORNERS:
        raise ValueError(f"corner must be auto or one of {', '.join(CORNERS)}, not {corner!r}")
    vside, hside = _sides_of(corner)
    ch = _coarse_line(mask, vside, factor)
    cv = _coarse_line(mask, hside, factor)
    if ch is None or ch[3] < 0.2:
        raise FiducialError(f"the {vside} edge of the block is not found")
    if cv is None or cv[3] < 0.2:
        raise FiducialError(f"the {hside} edge of the block is not found")
    cxy = _intersect(ch[:2], cv[:2])
    eh = _refine_edge(grey, vside, ch[0], ch[1], ch[2], cxy, factor, corner)
    ev = _refine_edge(grey, hside, cv[0], cv[1], cv[2], cxy, factor, corner)
    if abs(eh.angle_deg - ev.angle_deg) > 2.0:
        raise FiducialError(
            f"the edges are not perpendicular ({eh.angle_deg:.2f} vs {ev.angle_deg:.2f} deg)"
        )
    x, y = _intersect((eh.a, eh.b), (ev.a, ev.b))
    return FiducialFit(corner, (x, y), eh, ev, (int(grey.shape[0]), int(grey.shape[1])))


def rigid_from_fiducials(fit: FiducialFit, datum_fit: FiducialFit) -> Rigid:
    """The rigid transform ``G`` (about the image centre) that maps the photo of ``fit``
    onto the datum photo: it turns the edges by the fit-quality weighted mean of the two
    edge-angle differences and then puts the corner on the datum's corner."""
    dh = datum_fit.angle_h_deg - fit.angle_h_deg
    dv = datum_fit.angle_v_deg - fit.angle_v_deg
    wh = 1.0 / (fit.h.angle_var_deg2 + datum_fit.h.angle_var_deg2 + 1e-12)
    wv = 1.0 / (fit.v.angle_var_deg2 + datum_fit.v.angle_var_deg2 + 1e-12)
    angle = (wh * dh + wv * dv) / (wh + wv)
    c = np.asarray(image_centre(fit.shape))
    rot = Rigid(angle, 0.0, 0.0, (float(c[0]), float(c[1])))
    moved = rot.apply(np.asarray(fit.corner_xy))[0]
    d = np.asarray(datum_fit.corner_xy) - moved
    return Rigid(float(angle), float(d[0]), float(d[1]), (float(c[0]), float(c[1])))


# ============================================================================ intensity


def _phase_corr_peak(f_ref: np.ndarray, mov: np.ndarray) -> tuple[float, np.ndarray]:
    """Peak height and integer shift (dy, dx) of the phase correlation of ``mov`` with
    the reference spectrum ``f_ref``: ``ref(p) ~ mov(p - shift)``."""
    f = f_ref * np.conj(np.fft.rfft2(mov))
    f /= np.abs(f) + 1e-9
    r = np.fft.irfft2(f, s=mov.shape)
    k = int(np.argmax(r))
    iy, ix = np.unravel_index(k, r.shape)
    sy = iy if iy <= r.shape[0] // 2 else iy - r.shape[0]
    sx = ix if ix <= r.shape[1] // 2 else ix - r.shape[1]
    return float(r.flat[k]), np.array([sy, sx], float)


def _warp_grey(img: np.ndarray, a: Rigid, centre_s, scale: float) -> np.ndarray:
    """Sample ``img`` (a scaled image) at ``A(j)`` where ``A`` is the full-res rigid map
    ``a`` expressed in scaled coordinates (rotation about ``centre_s``, shift / scale)."""
    ang = math.radians(a.angle_deg)
    ca, sa = math.cos(ang), math.sin(ang)
    cx, cy = centre_s
    tx, ty = a.dx_px / scale, a.dy_px / scale
    # (x', y') = R (x - c) + c + t   -> ndimage (row, col) form
    # y' = sa*(x-cx) + ca*(y-cy) + cy + ty ; x' = ca*(x-cx) - sa*(y-cy) + cx + tx  (ndimage: row, col)
    m_rc = np.array([[ca, sa], [-sa, ca]])
    off = np.array([cy + ty - ca * cy - sa * cx, cx + tx - ca * cx + sa * cy])
    return ndi.affine_transform(img, m_rc, offset=off, order=1, mode="constant", cval=np.nan, output=np.float32)


def _normalise(g: np.ndarray) -> np.ndarray:
    """``g`` as float32 with mean 0 and standard deviation 1."""
    g = g.astype(np.float32)
    return (g - g.mean()) / (g.std() + 1e-6)


def _lk_refine(ref: np.ndarray, mov: np.ndarray, a: Rigid, scale: float, centre_full, iters: int = 15) -> tuple[Rigid, float]:
    """Robust Gauss-Newton refinement of the map ``A`` (reference -> moving photo
    coordinates, full-res units) on images average-downed by ``scale``. Returns the
    refined ``A`` and the normalised cross-correlation of the overlap."""
    cs = ((centre_full[0] + 0.5) / scale - 0.5, (centre_full[1] + 0.5) / scale - 0.5)
    ref = ndi.gaussian_filter(ref, 1.0)
    mov = ndi.gaussian_filter(mov, 1.0)
    gy_r, gx_r = np.gradient(ref)
    h, w = ref.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    xc, yc = xx - cs[0], yy - cs[1]
    border = 2
    inner = np.zeros(ref.shape, bool)
    inner[border:-border, border:-border] = True
    ncc, last = 0.0, None
    gain = bias = 0.0
    for it in range(iters):
        out = _warp_grey(mov, a, cs, scale)
        valid = inner & np.isfinite(out)
        o = np.where(valid, out, 0.0).astype(np.float32)
        gy_o, gx_o = np.gradient(o)
        gx = 0.5 * (gx_r + gx_o)
        gy = 0.5 * (gy_r + gy_o)
        valid &= np.isfinite(gx) & np.isfinite(gy)
        v = valid & (_erode_cross(valid) if min(valid.shape) >= 3 else ndi.binary_erosion(valid, iterations=1))
        rv = ref[v]
        e = o[v] - (1.0 + gain) * rv - bias  # photometric gain/offset fitted alongside
        ang = math.radians(a.angle_deg)
        ca, sa = math.cos(ang), math.sin(ang)
        dxa = -sa * xc[v] - ca * yc[v]  # d/dphi of R(x - c)
        dya = ca * xc[v] - sa * yc[v]
        gxv, gyv = gx[v], gy[v]
        jac = np.column_stack([gxv * dxa + gyv * dya, gxv, gyv, -rv, -np.ones_like(rv)])
        s = 1.4826 * np.median(np.abs(e)) + 1e-6
        if it < 4:  # Huber first (convex), then Tukey's biweight (ignores changed areas)
            wgt = np.minimum(1.0, 1.345 * s / (np.abs(e) + 1e-12))
        else:
            wgt = np.clip(1.0 - (e / (4.685 * s)) ** 2, 0.0, None) ** 2
        jw = jac * wgt[:, None]
        hmat = jw.T @ jac
        rhs = -(jw.T @ e)
        try:
            delta = np.linalg.solve(hmat, rhs)
        except np.linalg.LinAlgError:
            break
        a = Rigid(a.angle_deg + math.degrees(delta[0]), a.dx_px + delta[1] * scale, a.dy_px + delta[2] * scale,
                  a.centre)
        gain += delta[3]
        bias += delta[4]
        last = (rv, o, v)  # the correlation of the last completed step is computed once, after the loop
        if it >= 4 and abs(delta[1]) < 1e-3 and abs(delta[2]) < 1e-3 and abs(delta[0]) * max(h, w) < 1e-3:
            break
    if last is not None:
        rv, o, v = last
        ncc = float(np.corrcoef(rv, o[v])[0, 1]) if rv.size > 10 else 0.0
    return a, ncc


def angle_search_step(max_angle_deg: float) -> float:
    """The step (degrees) of the intensity method's angle search over ``±max_angle_deg``."""
    max_angle = abs(float(max_angle_deg))
    return max(0.25, 2 * max_angle / 24) if max_angle > 0 else 1.0


def search_range_px(shape) -> tuple[float, float]:
    """The largest shift ``(x, y)`` (px) the intensity method's phase correlation can tell
    from its wrapped alias: half the photo on each axis."""
    return shape[1] / 2.0, shape[0] / 2.0


def outside_search_range(t: Rigid, max_angle_deg: float, shape) -> str:
    """Why an intensity fit ``t`` lies outside its own search (its angle more than one search
    step beyond ``±max_angle_deg``, the refinement's reach; its shift beyond
    :func:`search_range_px`), or "" inside it: such a fit has failed."""
    lim = abs(float(max_angle_deg)) + angle_search_step(max_angle_deg)
    sx, sy = search_range_px(shape)
    why = []
    if abs(t.angle_deg) > lim:
        why.append(f"angle {t.angle_deg:.1f} deg (search ±{abs(float(max_angle_deg)):g})")
    if abs(t.dx_px) > sx or abs(t.dy_px) > sy:
        why.append(f"shift ({t.dx_px:.0f}, {t.dy_px:.0f}) px (search ±{sx:g}, ±{sy:g})")
    return ", ".join(why)


def register_intensity_detail(moving: np.ndarray, reference: np.ndarray, max_angle_deg: float = 3.0) -> tuple[Rigid, float]:
    """:func:`register_intensity` that also returns the final normalised cross-correlation
    of the overlap (a quality score in [-1, 1]).

    Parameters
    ----------
    moving, reference : ndarray
        The two photos, ``(h, w)`` or ``(h, w, c)``, of one size.
    max_angle_deg : float
        The rotations searched, ``±max_angle_deg`` degrees.
    """
    gm, gr = channel_mean(moving), channel_mean(reference)
    if gm.shape != gr.shape:
        raise ValueError(f"images differ in size: {gm.shape} vs {gr.shape}")
    centre = image_centre(gm.shape)
    big = max(gm.shape)
    f0 = max(1, int(round(big / 256)))
    rs, ms = _normalise(_block_mean_f32(gr, f0)), _normalise(_block_mean_f32(gm, f0))
    win = window("hann", rs.shape).astype(np.float32)
    f_ref = np.fft.rfft2(rs * win)
    cs = ((centre[0] + 0.5) / f0 - 0.5, (centre[1] + 0.5) / f0 - 0.5)
    max_angle = abs(float(max_angle_deg))
    step = angle_search_step(max_angle)
    angles = np.arange(-max_angle, max_angle + 1e-9, step) if max_angle > 0 else np.array([0.0])
    best = (-1.0, 0.0, np.zeros(2))
    for ang in angles:
        # A (reference -> moving) turns by -ang
        warped = _warp_grey(ms, Rigid(-ang, 0, 0, centre), cs, f0)
        warped = np.nan_to_num(warped)
        pk, sh = _phase_corr_peak(f_ref, warped * win)
        if pk > best[0]:
            best = (pk, float(ang), sh)
    _, ang, sh = best
    # ref(p) ~ warped(p - sh) = mov(A0(p - sh)): A = A0 o T(-sh)
    a0 = Rigid(-ang, 0.0, 0.0, centre)
    a = a0.compose(Rigid(0.0, -sh[1] * f0, -sh[0] * f0, centre))
    scales = [s for s in (8, 4, 2, 1) if 96 <= big / s <= 640][-2:] or [1]
    # refine from the phase-correlation estimate and from the identity (a strong artefact
    # can win the phase correlation); keep the start that ends with the better correlation
    s = scales[0]
    r_s, m_s = _normalise(_block_mean_f32(gr, s)), _normalise(_block_mean_f32(gm, s))
    a, ncc = max((_lk_refine(r_s, m_s, start, float(s), centre) for start in (a, Rigid.identity(centre))),
                 key=lambda r: r[1])
    for s in scales[1:]:
        r_s, m_s = _normalise(_block_mean_f32(gr, s)), _normalise(_block_mean_f32(gm, s))
        a, ncc = _lk_refine(r_s, m_s, a, float(s), centre)
    return a.inverse(), ncc


def register_intensity(moving: np.ndarray, reference: np.ndarray, max_angle_deg: float = 3.0) -> Rigid:
    """Rigid transform (about the image centre) that maps ``moving`` onto ``reference``.

    A coarse search over angles in ``±max_angle_deg`` scores each angle by the peak of the
    phase correlation (Hann-windowed, 256 px average-down), which also gives the shift;
    a robust Gauss-Newton (Lucas-Kanade, Huber weights) fit on 4x and 2x average-downs
    refines angle and shift to sub-pixel precision.

    Parameters
    ----------
    moving, reference : ndarray
        The two photos, ``(h, w)`` or ``(h, w, c)``, of one size.
    max_angle_deg : float
        The rotations searched, ``±max_angle_deg`` degrees.
    """
    return register_intensity_detail(moving, reference, max_angle_deg)[0]


# ============================================================================ warping


def _warp_setup(image: np.ndarray, transform: Rigid, crop_box):
    """What both warp paths share: the photo as ``(h, w, c)``, whether it was 2-d, the
    output ``(oh, ow, c)`` (zeros when nothing is read, else uninitialised), the cut-out of
    the photo the output reads (None when it reads nothing) and the inverse map of output
    pixel centres to cut-out coordinates in Pillow's convention (``(a0, a1, a2, a3, a4,
    a5)``, the ``Image.AFFINE`` data)."""
    x0, y0, x1, y1 = (int(v) for v in crop_box)
    arr = np.asarray(image)
    squeeze = arr.ndim == 2
    if squeeze:
        arr = arr[:, :, None]
    if arr.dtype.kind not in "ui" or arr.dtype.itemsize > 2:
        raise TypeError(f"warp_slice expects uint8 or uint16 images, got {arr.dtype}")
    h, w = arr.shape[:2]
    m = warp_matrix_for_output(transform, x0, y0)  # output (x, y) -> photo (x, y)
    ow, oh = x1 - x0, y1 - y0
    # the photo pixels the output reads: bounding box of the mapped output corners, 2 px margin
    q = np.array([[0, 0, 1], [ow - 1, 0, 1], [0, oh - 1, 1], [ow - 1, oh - 1, 1]], float) @ m.T
    sx0 = int(min(max(math.floor(q[:, 0].min()) - 2, 0), w))
    sy0 = int(min(max(math.floor(q[:, 1].min()) - 2, 0), h))
    sx1 = int(max(min(math.ceil(q[:, 0].max()) + 3, w), sx0))
    sy1 = int(max(min(math.ceil(q[:, 1].max()) + 3, h), sy0))
    if sx1 <= sx0 or sy1 <= sy0 or ow <= 0 or oh <= 0:
        return arr, squeeze, np.zeros((oh, ow, arr.shape[2]), arr.dtype), None, None
    out = np.empty((oh, ow, arr.shape[2]), arr.dtype)  # either path writes every value
    a = m[:2, :2]
    # source coordinates relative to the cut-out; Pillow samples at pixel centres (+0.5)
    t = m[:2, 2] - np.array([sx0, sy0], float) + 0.5 - a @ np.array([0.5, 0.5])
    coeffs = (a[0, 0], a[0, 1], t[0], a[1, 0], a[1, 1], t[1])
    return arr, squeeze, out, arr[sy0:sy1, sx0:sx1], tuple(float(c) for c in coeffs)


def _warp_channels_pillow(src: np.ndarray, out: np.ndarray, coeffs: tuple[float, ...]) -> None:
    """Pillow's affine transform of each channel of ``src`` in 32-bit integer mode into
    ``out`` (see :func:`_warp_slice_pillow`)."""
    oh, ow = out.shape[:2]
    scaled = np.empty(src.shape[:2], np.int32)  # one buffer for every channel (Pillow copies it)
    for c in range(src.shape[2]):
        np.left_shift(src[:, :, c], 8, out=scaled, dtype=np.int32)
        scaled += 128
        f = np.asarray(Image.fromarray(scaled).transform((ow, oh), Image.AFFINE, coeffs, resample=Image.BILINEAR))
        # 0 outside the photo (128 >> 8 = 0 would need a source pixel); straight into the output
        np.right_shift(f, 8, out=out[:, :, c], casting="unsafe")


def _warp_slice_pillow(image: np.ndarray, transform: Rigid, crop_box) -> np.ndarray:
    """:func:`warp_slice` with Pillow, the reference the compiled kernel reproduces bit for
    bit (and the fallback where ``grindstack._warp`` is not built).

    Pillow's affine transform of each channel in 32-bit integer mode (``"I"``), on values
    scaled by 256 with 128 added, so that Pillow's truncation of the bilinear value to an
    integer becomes rounding after the shift back by 8 bits (Pillow's native 8-bit RGB
    transform truncates: values -0.5 DN on average). Only the part of the photo the crop box
    reads is converted, through one int32 buffer, and Pillow's result is shifted straight
    into the output. Pillow's per-pixel work is ~7 ms a channel of an 812x592 crop. The other
    exact paths measured were all slower (one thread, 1000x800 colour slice): OpenImageIO 3.2
    ``ImageBufAlgo.warp`` (triangle) 198 ms; ``scipy.ndimage.affine_transform(order=1)``
    18 ms a channel (106 ms on the 3-d array); scikit-image's ``_warp_fast`` 7.3 ms a channel
    plus the float conversion; a numpy gather in float32 67 ms. Pillow's 8-bit RGB transform
    (13 ms for all three channels) truncates, and its ``I;16`` bilinear is not exact, so
    neither can be used.

    Parameters and result as :func:`warp_slice`.
    """
    arr, squeeze, out, src, coeffs = _warp_setup(image, transform, crop_box)
    if src is not None:
        _warp_channels_pillow(src, out, coeffs)
    return out[:, :, 0] if squeeze else out


@functools.cache
def _warn_no_kernel() -> None:
    _log.warning("grindstack._warp (the compiled warp kernel) is not built: registration warps with Pillow, "
                 "the same bytes about 5x slower; rebuild with `pip install --no-deps --no-build-isolation -e .` "
                 "(needs a C compiler)")


def warp_slice(image: np.ndarray, transform: Rigid, crop_box) -> np.ndarray:
    """Resample ``image`` with ``transform`` (photo -> datum) into ``crop_box`` =
    ``(x0, y0, x1, y1)`` (datum pixels, x1/y1 exclusive). Bilinear, per channel, dtype
    and channels kept, values rounded to the nearest integer (error <= 0.5 DN plus the
    bilinear arithmetic). Pixels from outside the photo are 0.

    Implementation: the compiled kernel ``grindstack._warp.affine_bilinear``
    (``src/grindstack/_warp.c``, built by ``setup.py``), one pass over all channels of the
    part of the photo the crop box reads, straight into the output, the GIL released. It is
    exact to :func:`_warp_slice_pillow` (Pillow 13's affine transform in 32-bit integer mode
    of the values scaled by 256 plus 128, shifted back by 8 bits, so that Pillow's
    truncation becomes rounding to nearest): bit for bit the same double-precision
    expressions per output pixel (the pixel-centre ``+0.5``, the outside test, ``FLOOR``,
    the edge clamping, the lerp order, the truncation), so registered slices are the same
    bytes as with Pillow, at any thread count (``tests/test_warp_kernel.py``). Measured
    (thread CPU time, median of 100, a shared 2-core Xeon) on a 1000x800 photo warped into an
    812x592 crop at 0.7 degrees: 6.6 ms against 39 ms with Pillow for uint8 colour (5.9x),
    9.3 ms against 38 ms for uint16 colour (4.0x), 3.7 ms against 13.9 ms for uint8 grey (3.8x).
    Where the extension is not built (no C compiler) this falls back on
    :func:`_warp_slice_pillow`, with a warning once; signed images (int8, int16) always
    take that path.

    Parameters
    ----------
    image : ndarray
        The photo, uint8 or uint16, ``(h, w)`` or ``(h, w, c)``.
    transform : Rigid
        ``G`` (photo -> datum, about the image centre).
    crop_box : tuple of int
        ``(x0, y0, x1, y1)`` in datum pixels.
    """
    arr, squeeze, out, src, coeffs = _warp_setup(image, transform, crop_box)
    if src is not None:
        if _warp is not None and arr.dtype in (np.dtype(np.uint8), np.dtype(np.uint16)):
            if src.strides[1:] != (src.shape[2] * src.itemsize, src.itemsize):
                src = np.ascontiguousarray(src)  # the kernel reads rows of packed pixels
            _warp.affine_bilinear(src, out, coeffs)
        else:
            if _warp is None:
                _warn_no_kernel()
            _warp_channels_pillow(src, out, coeffs)
    return out[:, :, 0] if squeeze else out


# ============================================================================ crop


def largest_rectangle(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Largest axis-aligned rectangle of True pixels: ``(x0, y0, x1, y1)`` exclusive
    ends; ``(0, 0, 0, 0)`` for an empty mask (histogram-stack algorithm)."""
    h, w = mask.shape
    heights = np.zeros(w + 1, int)
    best = (0, (0, 0, 0, 0))
    for y in range(h):
        heights[:w] = np.where(mask[y], heights[:w] + 1, 0)
        stack: list[int] = []
        for x in range(w + 1):
            while stack and heights[stack[-1]] >= heights[x]:
                top = stack.pop()
                hh = heights[top]
                left = stack[-1] + 1 if stack else 0
                area = hh * (x - left)
                if area > best[0]:
                    best = (area, (left, y - hh + 1, x, y + 1))
            stack.append(x)
    return best[1]


def footprint_in_datum(mask_coarse: np.ndarray, transform: Rigid, factor: int, out_shape) -> np.ndarray:
    """Warp a coarse mask of photo ``i`` into the datum frame (coarse grid of
    ``out_shape``), nearest neighbour, False outside the photo.

    Parameters
    ----------
    mask_coarse : ndarray of bool
        The photo's mask on the coarse grid (pixel centres at ``(j + 0.5) factor - 0.5``).
    transform : Rigid
        ``G`` (photo -> datum, full-res px).
    factor : int
        The coarse grid's average-down factor.
    out_shape : tuple of int
        The coarse datum grid ``(h // factor, w // factor)``.
    """
    m = warp_matrix_for_output(transform)  # datum (x, y) -> photo (x, y), full-res
    # coarse datum j -> full p = (j + 0.5) f - 0.5 -> photo q = M p -> coarse (q + 0.5)/f - 0.5
    s = np.diag([factor, factor, 1.0])
    s[:2, 2] = 0.5 * factor - 0.5
    sinv = np.linalg.inv(s)
    mc = sinv @ m @ s
    m_rc = np.array([[mc[1, 1], mc[1, 0]], [mc[0, 1], mc[0, 0]]])
    off = np.array([mc[1, 2], mc[0, 2]])
    return ndi.affine_transform(mask_coarse.astype(np.uint8), m_rc, offset=off, output_shape=out_shape, order=0,
                                cval=0) > 0


def auto_crop(footprint: np.ndarray, factor: int, *, datum_fit: FiducialFit | None = None,
              margin_px: int = 6, image_shape=None) -> tuple[int, int, int, int]:
    """The automatic crop box ``(x0, y0, x1, y1)`` in datum pixels.

    ``footprint`` is the coarse (``factor``) intersection of every registered slice's
    footprint in the datum frame (block masks for the fiducial method, photo rectangles
    otherwise). It is eroded by one coarse pixel (conservative), cut to the block side of
    the datum's fiducial lines inset by ``margin_px`` (if ``datum_fit`` is given), and
    the largest axis-aligned rectangle inside is returned in full-res pixels.

    Parameters
    ----------
    footprint : ndarray of bool
        The coarse common footprint.
    factor : int
        Its average-down factor.
    datum_fit : FiducialFit, optional
        The datum's fiducial edges (fiducial method).
    margin_px : int
        Inset (full-res px) from the datum's edges.
    image_shape : tuple, optional
        The photo's ``(h, w, ...)``: with ``factor == 1`` the box is clipped to it.
    """
    fp = ndi.binary_erosion(footprint, iterations=1, border_value=0) if factor > 1 else footprint.copy()
    if datum_fit is not None:
        fp = _fiducial_side(fp, factor, datum_fit, margin_px)
    x0, y0, x1, y1 = largest_rectangle(fp)
    if x1 <= x0 or y1 <= y0:
        raise InputError("automatic crop: the registered slices share no common block area; "
                         "check the transforms (drift.png) or give an explicit register.crop")
    box = (x0 * factor, y0 * factor, x1 * factor, y1 * factor)
    if image_shape is not None and factor == 1:
        box = (box[0], box[1], min(box[2], image_shape[1]), min(box[3], image_shape[0]))
    return box


def _fiducial_side(fp: np.ndarray, factor: int, datum_fit: FiducialFit, margin_px: int) -> np.ndarray:
    """``fp`` (coarse) cut to the block side of the datum's fiducial lines, inset by
    ``margin_px`` (full-res px)."""
    fp = fp.copy()
    hc, wc = fp.shape
    jy, jx = np.mgrid[0:hc, 0:wc]
    vert, horiz = _sides_of(datum_fit.corner)
    reach = 0.5 * factor * math.sqrt(2)  # the coarse pixel's half diagonal
    for edge, sign in ((datum_fit.h, 1 if vert == "top" else -1), (datum_fit.v, 1 if horiz == "left" else -1)):
        # signed distance into the block from the edge line, at coarse pixel centres (full-res px)
        px, py = (jx + 0.5) * factor - 0.5, (jy + 0.5) * factor - 0.5
        if edge.horizontal:
            d = (py - (edge.a + edge.b * px)) / math.sqrt(1 + edge.b**2)
        else:
            d = (px - (edge.a + edge.b * py)) / math.sqrt(1 + edge.b**2)
        fp &= sign * d - reach >= margin_px
    return fp


def check_crop(box, transforms: dict[str, Rigid], shape) -> None:
    """Raise :class:`InputError` if the crop box (datum pixels) reads outside any slice's
    photo after warping, naming the slice and by how much.

    Parameters
    ----------
    box : tuple of int
        ``(x0, y0, x1, y1)`` in datum pixels.
    transforms : dict of str to Rigid
        Slice name -> ``G`` (photo -> datum).
    shape : tuple
        The photos' ``(h, w, ...)``.
    """
    x0, y0, x1, y1 = box
    h, w = shape[:2]
    if not (x1 > x0 and y1 > y0):
        raise InputError(f"register.crop {list(box)}: x1 must exceed x0 and y1 must exceed y0")
    corners = np.array([[x0, y0], [x1 - 1, y0], [x0, y1 - 1], [x1 - 1, y1 - 1]], float)
    worst = None
    for name, g in transforms.items():
        q = g.inverse().apply(corners)
        over = max(float(np.max(-q[:, 0])), float(np.max(q[:, 0] - (w - 1))),
                   float(np.max(-q[:, 1])), float(np.max(q[:, 1] - (h - 1))))
        if over > 1e-6 and (worst is None or over > worst[1]):
            worst = (name, over)
    if worst is not None:
        raise InputError(
            f"register.crop {list(box)} leaves the photo of slice {worst[0]} by {worst[1]:.1f} px after "
            f"registration (photos are {w}x{h}); choose a smaller box or crop: auto"
        )


# ============================================================================ method choice and QC

# limits of the automatic method choice (fiducial only where a consistent corner is seen)
AUTO_CORNER_SPREAD = 0.12  # corner position across the sample: at most this share of the photo diagonal...
AUTO_CORNER_SPREAD_MIN_PX = 60.0  # ... or this many px, whichever is larger (photos move between slices)
AUTO_EDGE_LENGTH_RATIO = 0.65  # each edge's inlier length at least this share of the datum's
AUTO_CROP_BLOCK_SHARE = 0.5  # the crop of the sample keeps at least this share of the datum's block
# registration gates
CROP_SHARE_ERROR = 0.25  # a crop keeping less of the photo than this is an error
FALLBACK_WARN, FALLBACK_ERROR = 0.10, 0.30  # share of slices that fell back to intensity
JUMP_PX = 3.0  # a registered slice this far (px) off the stack's smooth course is a jump
JUMP_ERROR_SHARE = 0.05  # ... an error when more than this share of the pairs jump (and more than 2)
RESIDUAL_WARN_SHARE = 0.10  # share of slices above register.residual_threshold_px
SHIFT_FACTOR = 4  # neighbour shifts are measured on a 4x average-down of the registered slices
# continuity: the correlation of each registered slice's average-down with its neighbour's
CONTINUITY_DROP = 0.3  # a neighbour pair correlating this much less than the stack's median is a break...
CONTINUITY_ERROR_R = 0.25  # ... an error when it correlates less than this (unrelated images)
CONTINUITY_MIN_TYPICAL = 0.5  # below this median correlation the stack has too little continuity to check


def sample_indices(n: int, datum: int, sample: int) -> list[int]:
    """``sample`` evenly spaced slice indices of a stack of ``n`` (first and last
    included), and the datum, sorted without repeats.

    Parameters
    ----------
    n : int
        Slices in the stack.
    datum : int
        The datum's index.
    sample : int
        How many evenly spaced indices.
    """
    return sorted({datum, *np.linspace(0, n - 1, min(n, sample)).round().astype(int).tolist()})


def _fit_sample(slices: list[SliceFile], idx: list[int], datum: int, dmask: np.ndarray,
                dfit: FiducialFit) -> tuple[dict[int, FiducialFit], dict[str, str], list[np.ndarray]]:
    """Fit the datum's corner on the sampled slices ``idx``: the fits (index -> fit, the
    datum's included), the slices whose edges are not found (name -> why) and the coarse
    block footprints in the datum frame (the datum's first)."""
    f = COARSE_FACTOR
    fits, failed = {datum: dfit}, {}
    footprints = [footprint_in_datum(dmask, Rigid.identity(image_centre(dfit.shape)), f, dmask.shape)]
    for i in idx:
        if i == datum:
            continue
        img = read_slice(slices[i])
        m = block_mask(img, f)
        try:
            fits[i] = fit_fiducial_edges(img, dfit.corner, mask=m)
        except FiducialError as e:
            failed[slices[i].name] = str(e)
            continue
        footprints.append(footprint_in_datum(m, rigid_from_fiducials(fits[i], dfit), f, dmask.shape))
    return fits, failed, footprints


def corner_consistency(fits: dict[int, FiducialFit], dfit: FiducialFit) -> tuple[float, float, float]:
    """How consistent the sampled fiducial fits are with the datum's ``dfit``: the largest
    distance (px) of a corner from the datum's, the largest difference (degrees) of an edge
    angle from the datum's, and the smallest ratio of an edge's inlier count to the datum's."""
    spread = max(math.dist(ft.corner_xy, dfit.corner_xy) for ft in fits.values())
    angle = max(max(abs(ft.angle_h_deg - dfit.angle_h_deg), abs(ft.angle_v_deg - dfit.angle_v_deg))
                for ft in fits.values())
    length = min(min(ft.h.inliers / max(1, dfit.h.inliers), ft.v.inliers / max(1, dfit.v.inliers))
                 for ft in fits.values())
    return spread, angle, length


def crop_block_share(footprints: list[np.ndarray], dmask: np.ndarray, dfit: FiducialFit, crop_margin_px: int) -> float:
    """The share of the datum's block (coarse mask ``dmask``) that the automatic crop of the
    footprints keeps; 0 when they leave no crop.

    Parameters
    ----------
    footprints : list of ndarray of bool
        The sampled slices' coarse block footprints in the datum frame.
    dmask : ndarray of bool
        The datum's coarse block mask (``COARSE_FACTOR``).
    dfit : FiducialFit
        The datum's fiducial edges.
    crop_margin_px : int
        Inset (px) of the crop from the datum's edges.
    """
    f = COARSE_FACTOR
    fp = np.logical_and.reduce(footprints)
    try:
        x0, y0, x1, y1 = auto_crop(fp, f, datum_fit=dfit, margin_px=crop_margin_px)
        return (x1 - x0) * (y1 - y0) / max(1.0, float(dmask.sum()) * f * f)
    except InputError:
        return 0.0


def fiducial_problems(*, n_failed: int, n_sampled: int, spread_px: float, spread_limit_px: float,
                      angle_deg: float, max_angle_deg: float, length_ratio: float, block_share: float) -> list[str]:
    """Why a sample shows no consistent fiducial corner, one phrase per limit exceeded
    (empty: consistent).

    Parameters
    ----------
    n_failed, n_sampled : int
        Sampled slices whose edges are not found, and all sampled slices.
    spread_px, spread_limit_px : float
        The corner's largest distance from the datum's (px), and its limit.
    angle_deg, max_angle_deg : float
        The largest edge angle difference (degrees), and ``register.max_angle_deg`` (the
        limit is twice that).
    length_ratio : float
        The shortest edge's inliers over the datum's (limit ``AUTO_EDGE_LENGTH_RATIO``).
    block_share : float
        The share of the datum's block the crop keeps (limit ``AUTO_CROP_BLOCK_SHARE``).
    """
    problems = []
    if n_failed:
        problems.append(f"edges not found on {n_failed} of {n_sampled} sampled slices")
    if spread_px > spread_limit_px:
        problems.append(f"the corner moves {spread_px:.0f} px across the sample (limit {spread_limit_px:.0f} px)")
    if angle_deg > 2 * max_angle_deg:
        problems.append(f"the edge angles differ by {angle_deg:.1f} deg (limit {2 * max_angle_deg:g})")
    if length_ratio < AUTO_EDGE_LENGTH_RATIO:
        problems.append(f"an edge is only {100 * length_ratio:.0f} % as long as on the datum "
                        f"(limit {100 * AUTO_EDGE_LENGTH_RATIO:.0f} %)")
    if block_share < AUTO_CROP_BLOCK_SHARE:
        problems.append(f"the crop would keep {100 * block_share:.0f} % of the block "
                        f"(limit {100 * AUTO_CROP_BLOCK_SHARE:.0f} %)")
    return problems


def _judge_fiducial_sample(slices, idx, datum, dimg, dmask, dfit, max_angle_deg, crop_margin_px,
                           figures: dict) -> str:
    """Fit the sample, fill ``figures`` with the measures and the reason, and return
    ``"fiducial"`` or ``"intensity"`` (:func:`choose_method`)."""
    fits, failed, footprints = _fit_sample(slices, idx, datum, dmask, dfit)
    h, w = dimg.shape[:2]
    spread, angle, length = corner_consistency(fits, dfit)
    crop_block = crop_block_share(footprints, dmask, dfit, crop_margin_px)
    spread_lim = max(AUTO_CORNER_SPREAD_MIN_PX, AUTO_CORNER_SPREAD * math.hypot(w, h))
    figures.update(corner=dfit.corner, fitted=len(fits), failed=failed, corner_spread_px=round(spread, 2),
                   corner_spread_limit_px=round(spread_lim, 2), edge_angle_spread_deg=round(angle, 3),
                   edge_length_ratio=round(length, 3), crop_block_share=round(crop_block, 3))
    problems = fiducial_problems(n_failed=len(failed), n_sampled=len(idx), spread_px=spread,
                                 spread_limit_px=spread_lim, angle_deg=angle, max_angle_deg=max_angle_deg,
                                 length_ratio=length, block_share=crop_block)
    if problems:
        figures["reason"] = "no consistent fiducial corner: " + "; ".join(problems)
        return "intensity"
    figures["reason"] = (f"a consistent {dfit.corner} corner on all {len(idx)} sampled slices (corner spread "
                         f"{spread:.1f} px, edge angles within {angle:.2f} deg, crop keeps "
                         f"{100 * crop_block:.0f} % of the block)")
    return "fiducial"


def choose_method(slices: list[SliceFile], datum: int = 0, corner: str = "auto", *, max_angle_deg: float = 3.0,
                  crop_margin_px: int = 6, sample: int = AUTO_SAMPLE) -> tuple[str, dict]:
    """Decide between the fiducial and the intensity method from a sample of slices.

    A grey stack (one channel, or equal colour channels: CT and other tomography) is
    already aligned: ``none``. For photographs, fiducial is chosen only when they show a
    consistent fiducial corner: both edges
    found on the datum and on every sampled slice (perpendicular within 2 degrees, which
    :func:`fit_fiducial_edges` enforces), the corner within ``AUTO_CORNER_SPREAD`` of the
    photo diagonal of the datum's, the edge angles within ``2 * max_angle_deg`` of the
    datum's, each edge at least ``AUTO_EDGE_LENGTH_RATIO`` as long (inliers) as on the datum,
    and an automatic crop of the sample that keeps at least ``AUTO_CROP_BLOCK_SHARE`` of the
    datum's block. Otherwise intensity.

    Parameters
    ----------
    slices : list of SliceFile
        The stack, in order (dropped slices already removed).
    datum : int
        Index of the datum slice in ``slices``.
    corner : str
        ``register.corner`` (``auto`` or a corner name).
    max_angle_deg, crop_margin_px : float, int
        The registration settings (rotation range in degrees; crop margin in px).
    sample : int
        How many evenly spaced slices (the datum included) are compared.

    Returns
    -------
    (method, figures)
        ``"fiducial"``, ``"intensity"`` or ``"none"``, and the figures of the decision with a
        one-line ``reason``.
    """
    n = len(slices)
    idx = sample_indices(n, datum, sample)
    figures: dict = {"sample": [slices[i].name for i in idx]}
    dimg = read_slice(slices[datum])
    if is_grey(dimg, read_slice(slices[n // 2])):
        figures["reason"] = ("a grey stack (CT or other tomography: already aligned), not registered; set "
                             "register_method: intensity in the sheet for grey serial sections that need it")
        return "none", figures
    dmask = block_mask(dimg, COARSE_FACTOR)
    try:
        dfit = fit_fiducial_edges(dimg, corner, mask=dmask)
    except FiducialError as e:
        figures["reason"] = f"no fiducial corner on the datum photo {slices[datum].name} ({e})"
        return "intensity", figures
    method = _judge_fiducial_sample(slices, idx, datum, dimg, dmask, dfit, max_angle_deg, crop_margin_px, figures)
    return method, figures


def neighbour_shift_px(prev_small: np.ndarray, small: np.ndarray, factor: int = SHIFT_FACTOR) -> np.ndarray:
    """The shift ``(dy, dx)`` (px, full resolution) of a registered slice against the
    previous one: phase correlation of their average-downs (``factor``), with a parabola
    through the peak for the sub-pixel part. NaN for a featureless pair.

    Parameters
    ----------
    prev_small, small : ndarray
        The grey average-downs of the previous and of this registered slice.
    factor : int
        Their average-down factor (the shift is returned in full-res px).
    """
    a, b = _normalise(prev_small), _normalise(small)
    if a.std() < 1e-3 or b.std() < 1e-3:
        return np.array([np.nan, np.nan])
    f = np.fft.rfft2(a) * np.conj(np.fft.rfft2(b))
    f /= np.abs(f) + 1e-9
    r = np.fft.irfft2(f, s=a.shape)
    iy, ix = np.unravel_index(int(np.argmax(r)), r.shape)
    shift = []
    for axis, i in ((0, iy), (1, ix)):
        n = r.shape[axis]
        idx = [(i - 1) % n, i, (i + 1) % n]
        v = r[idx, ix] if axis == 0 else r[iy, idx]
        den = v[0] - 2 * v[1] + v[2]
        sub = 0.5 * (v[0] - v[2]) / den if den < 0 else 0.0
        shift.append((i if i <= n // 2 else i - n) + sub)
    return np.asarray(shift, float) * factor


def jump_deviation_px(shifts: np.ndarray, window: int = 7) -> np.ndarray:
    """How far each registered slice lies off the stack's smooth course (px): the
    neighbour shifts (``(n, 2)``, the first row zero) are summed into a position along the
    stack, and its distance from a running median (``window`` slices) is returned. A
    slice registered wrongly stands out; the fossil's own slow change of shape (which
    moves the correlation peak a little from slice to slice) and drift follow the median."""
    s = np.nan_to_num(np.asarray(shifts, float).reshape(-1, 2))
    pos = np.cumsum(s, axis=0)
    n, half = len(pos), window // 2
    trend = np.array([np.median(pos[max(0, i - half): i + half + 1], axis=0) for i in range(n)])
    return np.hypot(*(pos - trend).T) if n else np.zeros(0)


def is_photographic(image: np.ndarray, min_levels: int = 32) -> bool:
    """True when an image has at least ``min_levels`` distinct values (a photograph or a
    scan, with noise), False for a rendered or segmented image with a few flat levels."""
    a = np.asarray(image)
    step = max(1, a.size // 200_000)
    return len(np.unique(a.reshape(-1)[::step])) >= min_levels


def blame_for_crop(footprints: dict[int, np.ndarray], region: np.ndarray | None = None, *,
                   min_share: float = 0.02) -> list[tuple[int, float]]:
    """Slices that shrink the common area most: for each slice, the share of the photo that
    every *other* slice covers but it does not (what dropping or correcting it would win),
    largest first; only those above ``min_share``. ``footprints`` are coarse masks in the
    datum frame; ``region`` limits the count (the block side of the datum's edges).

    Parameters
    ----------
    footprints : dict of int to ndarray of bool
        Slice index -> coarse footprint in the datum frame.
    region : ndarray of bool, optional
        Where the crop may lie.
    min_share : float
        The smallest share of the photo (0..1) worth naming.
    """
    if not footprints:
        return []
    keys = list(footprints)
    cover = np.zeros(next(iter(footprints.values())).shape, np.int32)
    for k in keys:
        cover += footprints[k]
    almost = cover == len(keys) - 1
    if region is not None:
        almost &= region
    out = []
    for k in keys:
        gain = float(np.mean(almost & ~footprints[k]))
        if gain >= min_share:
            out.append((k, gain))
    return sorted(out, key=lambda t: -t[1])


def _fallback_check(kept: list[dict], figures: dict[str, str]) -> Check:
    """The share of the kept slices that fell back to intensity registration."""
    n = len(kept)
    fb = [r["name"] for r in kept if r["method"] == "intensity-fallback"]
    fb_share = share(len(fb), n)
    return check(
        "registration", "fallback_share", round(100 * fb_share, 2),
        f"<= {100 * FALLBACK_WARN:.0f} % (error above {100 * FALLBACK_ERROR:.0f} %)", unit="%",
        bad=fb_share > FALLBACK_WARN, level="error" if fb_share > FALLBACK_ERROR else "warning",
        message=f"{len(fb)} of {n} slices ({100 * fb_share:.0f} %) fell back to intensity registration "
                f"(first: {', '.join(fb[:5])})",
        fix="the photos probably show no consistent fiducial corner: set register_method: intensity in the "
            "sheet (or register.method: auto)", figure=figures.get("drift"))


def _jump_check(rows: list[dict], shifts: dict[int, float], method: str, figures: dict[str, str]) -> Check:
    """The registered slices more than ``JUMP_PX`` off the stack's smooth course (the worst
    six named); gated for the fiducial method only."""
    jumps = [(i, s) for i, s in shifts.items() if np.isfinite(s) and s > JUMP_PX]
    names = {r["slice"]: r["name"] for r in rows}
    n_pairs = max(1, len([s for s in shifts.values() if np.isfinite(s)]))
    worst = sorted(jumps, key=lambda t: -t[1])[:6]
    too_many = len(jumps) > max(2, JUMP_ERROR_SHARE * n_pairs)
    return check(
        "registration", "jumps", len(jumps), f"registered slices <= {JUMP_PX:g} px off the stack's course "
        f"(error when more than {100 * JUMP_ERROR_SHARE:.0f} % of the pairs)", unit="slices",
        # only the fiducial method is checked: the intensity method aligns neighbours by their content
        # (what this measures), and the fossil's own change of shape moves it a little on CT-like stacks
        bad=bool(jumps) and method == "fiducial", level="error" if too_many else "warning",
        message=f"{len(jumps)} registered slice(s) lie more than {JUMP_PX:g} px off the stack's smooth course "
                f"({', '.join(f'{names[i]} {s:.1f} px' for i, s in worst)})",
        fix="the fiducial edges were probably found on something else: set register_method: intensity in the "
            "sheet, or add dx_px/dy_px corrections for those slices in config/registration/<specimen>.tsv (or fix "
            "their correction rows there)",
        figure=figures.get("drift"))


def continuity_breaks(active: list[int], corr, datum: int) -> tuple[float, list[int], list[tuple[int, list[int]]]]:
    """Where the registered stack breaks: the neighbour pairs whose correlation
    (:func:`stack_continuity`, per active slice with the previous one) lies more than
    ``CONTINUITY_DROP`` below the stack's median.

    Returns
    -------
    (typical, outliers, breaks)
        The median pair correlation (NaN without pairs); the slices unlike both neighbours
        (low pairs on either side: one slice registered wrongly); and the other low pairs
        as ``(k, far side)``: ``k`` indexes ``active`` (the pair ``active[k-1], active[k]``)
        and ``far side`` lists the slices beyond it seen from the datum (up to the next
        break), which moved together.
    """
    c = np.asarray(corr, float)
    pairs = c[1:] if len(c) > 1 else np.zeros(0)
    typical = float(np.nanmedian(pairs)) if np.isfinite(pairs).any() else float("nan")
    low = np.zeros(len(c), bool)
    if np.isfinite(typical):
        low[1:] = np.nan_to_num(pairs, nan=np.inf) < typical - CONTINUITY_DROP
    inner = [k for k in range(1, len(c) - 1) if low[k] and low[k + 1]]
    ks = [k for k in np.flatnonzero(low).tolist() if k not in inner and k - 1 not in inner]
    breaks = []
    for k in ks:  # the far side runs to the next break away from the datum
        if active[k - 1] >= datum:
            far = active[k:min([j for j in ks if j > k], default=len(c))]
        else:
            far = active[max([j for j in ks if j < k], default=0):k]
        breaks.append((k, far))
    return typical, [active[k] for k in inner], breaks


def _continuity_check(rows: list[dict], active: list[int], corr, datum: int, figures: dict[str, str]) -> Check:
    """The registered neighbours that correlate far less than the stack's typical pair
    (:func:`continuity_breaks`): a slice unlike both neighbours, or a break after which
    the slices are turned or moved against those before."""
    names = {r["slice"]: r["name"] for r in rows}
    typical, outliers, breaks = continuity_breaks(active, corr, datum)
    c = np.asarray(corr, float)
    checkable = np.isfinite(typical) and typical >= CONTINUITY_MIN_TYPICAL
    low_r = [c[active.index(i)] for i in outliers] + [c[k] for k, _ in breaks]
    what = [f"{names[i]} is unlike both neighbours (r = {c[active.index(i)]:.2f})" for i in outliers[:6]]
    what += [f"{names[active[k - 1]]} -> {names[active[k]]} (r = {c[k]:.2f}): "
             f"{_name_range([names[i] for i in far])} moved against the rest" for k, far in breaks[:4]]
    return check(
        "registration", "continuity", None if not np.isfinite(typical) else round(typical, 3),
        f"each registered slice correlates with a neighbour within {CONTINUITY_DROP:g} of the stack's median "
        f"pair (error below r = {CONTINUITY_ERROR_R:g})", unit="r (median)",
        bad=bool(checkable and (outliers or breaks)),
        level="error" if low_r and min(low_r) < CONTINUITY_ERROR_R else "warning",
        message=f"registered neighbours that do not match (the stack's median r = {typical:.2f}): " + "; ".join(what),
        fix="those slices were registered wrongly (or are not of this stack): drop them (drop: 1 in "
            "config/registration/<specimen>.tsv), correct their transforms there (angle_deg, dx_px, dy_px), or "
            "try the other register_method in the sheet; look at drift.png", figure=figures.get("drift"))


def _name_range(names: list[str]) -> str:
    """``a`` or ``a-b (n slices)``: a run of slice names, for a message."""
    return names[0] if len(names) == 1 else f"{names[0]}-{names[-1]} ({len(names)} slices)"


def _residual_check(kept: list[dict], residual_threshold_px: float, figures: dict[str, str]) -> Check:
    """The share of the kept slices whose fiducial fit residual exceeds the threshold (px)."""
    n = len(kept)
    res = [r["name"] for r in kept if np.isfinite(r["residual_px"]) and r["residual_px"] > residual_threshold_px]
    return check(
        "registration", "residual_share", round(100 * share(len(res), n), 2),
        f"<= {100 * RESIDUAL_WARN_SHARE:.0f} % of slices above {residual_threshold_px:g} px", unit="%",
        bad=share(len(res), n) > RESIDUAL_WARN_SHARE, level="warning",
        message=f"{len(res)} of {n} slices have a fiducial fit residual above {residual_threshold_px:g} px "
                f"(first: {', '.join(res[:5])})",
        fix="check those slices' edges (dust, chips) and add corrections or drop them",
        figure=figures.get("residual"))


def _crop_share_check(box, shape, crop_source: str, crop_blame: str, figures: dict[str, str]) -> Check:
    """The crop's share of the photo (an automatic crop below ``CROP_SHARE_ERROR`` is an error)."""
    x0, y0, x1, y1 = box
    crop_share = (x1 - x0) * (y1 - y0) / float(shape[0] * shape[1])
    return check(
        "registration", "crop_share", round(100 * crop_share, 2), f">= {100 * CROP_SHARE_ERROR:.0f} % of the photo",
        unit="%", bad=crop_share < CROP_SHARE_ERROR and crop_source == "auto",
        message=f"the common crop is {x1 - x0} x {y1 - y0} px, {100 * crop_share:.1f} % of the "
                f"{shape[1]} x {shape[0]} px photo",
        fix=crop_blame or "a few slices are probably registered wrongly (look for jumps) or the edges were found "
            "on something else: set register_method: intensity in the sheet, drop or correct the slices named in "
            "the log, or give an explicit crop", figure=figures.get("drift"))


def _duplicate_check(duplicates: list[tuple[str, str]], n: int, photographic: bool) -> Check:
    """Photos that are exact copies of another (``n`` kept slices)."""
    all_same = len(duplicates) >= n - 1 and n > 1
    return check(
        "registration", "duplicate_photos", len(duplicates), "0 photos that are exact copies", unit="pairs",
        # photographs never repeat to the bit (sensor noise); rendered or segmented stacks with few grey
        # levels (a synthetic test cube) may: there copies are only reported, unless all are one image
        bad=bool(duplicates) and (photographic or all_same),
        message=("every photo of the stack is the same image" if all_same else
                 f"{len(duplicates)} photo(s) are exact copies of another: "
                 + ", ".join(f"{a} = {b}" for a, b in duplicates[:5])),
        fix="replace the copied photos with the right ones, or drop the copies (drop: 1 in "
            "config/registration/<specimen>.tsv)")


def registration_checks(*, rows: list[dict], method: str, choice: dict | None, box, shape,
                        block_px: float | None, shifts: dict[int, float], duplicates: list[tuple[str, str]],
                        residual_threshold_px: float, figures: dict[str, str], crop_blame: str = "",
                        crop_source: str = "auto", photographic: bool = True, continuity=None,
                        out_of_range: list[tuple[int, int, str]] = ()) -> list[Check]:
    """The registration gates (see :mod:`grindstack.qc`): method and why, fallbacks, jumps
    between registered neighbours, residuals, the crop's share of the photo and of the block,
    photos that are exact copies of each other, the continuity of registered neighbours and
    the fits outside their search range.

    Parameters
    ----------
    rows : list of dict
        The transforms table (one dict per slice: ``name``, ``method``, ``residual_px``,
        ``dropped``).
    method : str
        The method used (after ``auto`` was resolved); ``choice`` the figures of that decision.
    box : tuple
        The crop ``(x0, y0, x1, y1)``; ``shape`` the photos' ``(h, w, ...)``.
    block_px : float or None
        The datum's block area in px (fiducial method), for the crop's share of the block.
    shifts : dict
        Slice index -> how far (px) the registered slice lies off the stack's smooth course
        (:func:`jump_deviation_px`).
    duplicates : list of (name, name)
        Pairs of slices whose photos are identical.
    residual_threshold_px : float
        ``register.residual_threshold_px``.
    figures : dict
        ``drift``, ``residual``: the figures to name.
    crop_blame : str
        The slices that shrink the automatic crop most (:func:`blame_for_crop`), as text.
    crop_source : str
        ``auto`` or ``explicit`` (an explicit crop is the user's choice: its share is not gated).
    photographic : bool
        The images have the many grey levels of a photograph (:func:`is_photographic`): exact
        copies are then an error; in rendered or segmented stacks only when all are one image.
    continuity : (list of int, ndarray, int), optional
        The active slices, each one's correlation with the previous (:func:`stack_continuity`)
        and the datum, for :func:`continuity_breaks`.
    out_of_range : list of (int, int, str)
        The intensity fits outside their search, ``(slice, reference, why)``
        (:func:`outside_search_range`).
    """
    kept = [r for r in rows if not r["dropped"]]
    out = [Check("registration", "method", method, "auto: fiducial only with a consistent corner",
                 message=(choice or {}).get("reason", "")),
           _fallback_check(kept, figures),
           _jump_check(rows, shifts, method, figures),
           _residual_check(kept, residual_threshold_px, figures),
           _crop_share_check(box, shape, crop_source, crop_blame, figures)]
    if block_px:
        x0, y0, x1, y1 = box
        out.append(Check("registration", "crop_block_share", round(100 * (x1 - x0) * (y1 - y0) / block_px, 2),
                         "informative", unit="%"))
    out.append(_duplicate_check(duplicates, len(kept), photographic))
    out += [_continuity_check(rows, *continuity, figures)] if continuity is not None else []
    return out + [_search_range_check(rows, out_of_range, figures)]


def _search_range_check(rows: list[dict], out_of_range: list[tuple[int, int, str]], figures: dict[str, str]) -> Check:
    """The intensity fits that lie outside their own search range: failed fits (an error)."""
    names = {r["slice"]: r["name"] for r in rows}
    what = "; ".join(f"{names[i]} against {names[j]}: {why}" for i, j, why in out_of_range[:6])
    return check(
        "registration", "search_range", len(out_of_range), "0 intensity fits outside register.max_angle_deg "
        "(one search step of slack) or beyond half the photo's shift", unit="fits", bad=bool(out_of_range),
        message=f"{len(out_of_range)} intensity fit(s) lie outside their own search range (the search did not find "
                f"them, the refinement ran beyond it: failed fits, right only by chance): {what}",
        fix="look at those registered slices: if the photos really turn or move that much, raise "
            "register.max_angle_deg so the search covers it; otherwise drop them (drop: 1 in "
            "config/registration/<specimen>.tsv) or correct them there (angle_deg, dx_px, dy_px)",
        figure=figures.get("drift"))


# ============================================================================ entry function


def _parse_crop(crop, shape) -> tuple[int, int, int, int] | None:
    """``register.crop`` as a box inside the datum photo, or None for ``auto``."""
    if crop is None or (isinstance(crop, str) and crop.strip().lower() == "auto"):
        return None
    if isinstance(crop, str):
        parts = crop.replace("[", " ").replace("]", " ").replace(",", " ").split()
    else:
        parts = list(crop)
    try:
        vals = [float(v) for v in parts]
    except (TypeError, ValueError):
        raise InputError(f"register.crop {crop!r}: must be auto or [x0, y0, x1, y1] in datum-photo pixels") from None
    if len(vals) != 4 or any(v != int(v) for v in vals):
        raise InputError(f"register.crop {crop!r}: must be auto or four whole numbers [x0, y0, x1, y1]")
    x0, y0, x1, y1 = (int(v) for v in vals)
    h, w = shape[:2]
    if x1 <= x0 or y1 <= y0:
        raise InputError(f"register.crop {[x0, y0, x1, y1]}: x1 must exceed x0 and y1 must exceed y0")
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        raise InputError(f"register.crop {[x0, y0, x1, y1]} leaves the datum photo ({w}x{h} px); "
                         "x0, y0 >= 0, x1 <= width, y1 <= height")
    return x0, y0, x1, y1


def _toward_datum(i: int, datum: int, active: set[int]) -> int | None:
    """The nearest active slice from ``i`` towards the datum (the datum itself at most)."""
    step = -1 if i > datum else 1
    j = i + step
    while j != datum + step and 0 <= j:
        if j in active:
            return j
        j += step
    return None


def _displacement_px(a: Rigid, b: Rigid, shape) -> float:
    """How far apart (px) two transforms put the photo's corners, at most."""
    h, w = shape[:2]
    pts = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    return float(np.max(np.linalg.norm(a.apply(pts) - b.apply(pts), axis=1)))


def _scaled(r: Rigid, alpha: float) -> Rigid:
    """The fraction ``alpha`` of a transform (angle and shift scaled, same centre)."""
    return Rigid(r.angle_deg * alpha, r.dx_px * alpha, r.dy_px * alpha, r.centre)


def _plot_drift(path: Path, rows: list[dict]) -> None:
    """``drift.png``: dx, dy and angle of every slice's transform, fallbacks circled."""
    idx = np.array([r["slice"] for r in rows])
    keep = np.array([not r["dropped"] for r in rows])
    fig = Figure(figsize=(8, 6.5))
    axes = fig.subplots(3, 1, sharex=True)
    for ax, key, label in zip(axes, ("dx_px", "dy_px", "angle_deg"), ("dx (px)", "dy (px)", "angle (deg)"), strict=True):
        v = np.array([r[key] for r in rows], float)
        ax.plot(idx[keep], v[keep], ".-", lw=1, ms=3)
        fb = np.array([r["method"] == "intensity-fallback" for r in rows]) & keep
        if fb.any():
            ax.plot(idx[fb], v[fb], "o", mfc="none", color="C3", label="intensity fallback")
            ax.legend(loc="best", fontsize=8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_title("Registration transforms G_i (photo -> datum, about the image centre)")
    axes[-1].set_xlabel("slice index")
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.08, top=0.95, hspace=0.12)  # (tight_layout: 2x slower)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)


def _plot_residual(path: Path, rows: list[dict], threshold_px: float) -> None:
    """``residual.png``: every slice's fiducial fit residual against the threshold (px)."""
    idx = np.array([r["slice"] for r in rows])
    res = np.array([r["residual_px"] for r in rows], float)
    fig = Figure(figsize=(8, 3.5))
    ax = fig.subplots()
    ok = np.isfinite(res)
    ax.plot(idx[ok], res[ok], ".-", lw=1, ms=4, label="fiducial fit residual (RMS of inliers)")
    bad = ok & (res > threshold_px)
    if bad.any():
        ax.plot(idx[bad], res[bad], "o", color="C3", label="above threshold")
    ax.axhline(threshold_px, color="C3", ls="--", lw=1, label=f"threshold {threshold_px:g} px")
    nores = ~ok
    if nores.any():
        ax.plot(idx[nores], np.zeros(nores.sum()), "x", color="0.5", label="no fiducial fit (intensity / none / dropped)")
    ax.set_xlabel("slice index")
    ax.set_ylabel("residual (px)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.14, top=0.96)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)


def _blas_single_threaded(func):
    """Decorator: run ``func`` inside :func:`single_threaded_blas`."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with single_threaded_blas():
            return func(*args, **kwargs)

    return wrapper


@dataclass(frozen=True)
class _Stack:
    """The photos of one run as the registration sees them: the slices in order, their names,
    the datum's index, the photos' shape (the datum photo's), the manual corrections and the
    slices they drop (``active``: the indices of the others, in order). Photos are read when
    needed (:meth:`read`)."""

    slices: list[SliceFile]
    names: list[str]
    datum: int
    shape: tuple[int, ...]
    corrections: dict[str, Correction]
    corrections_tsv: Path | str | None
    dropped: set[int]
    active: list[int]

    @property
    def centre(self) -> tuple[float, float]:
        return image_centre(self.shape)

    def read(self, i: int) -> np.ndarray:
        """Read the photo of slice ``i``, which must have the datum photo's size."""
        img = read_slice(self.slices[i])
        shape = self.shape
        if img.shape != shape:
            raise InputError(f"{self.slices[i].path}: size {img.shape[1]}x{img.shape[0]}x{img.shape[2]} differs "
                             f"from the datum photo's {shape[1]}x{shape[0]}x{shape[2]}")
        return img


@dataclass
class _Found:
    """Pass 1, per active slice: the automatic transform ``G_i`` (photo -> datum), how it was
    found, the fiducial fit residual (px; fiducial slices only) and the packed coarse block
    mask (fiducial method); the datum's fiducial fit (fiducial method); and every intensity
    fit the transforms were made of, ``(slice, reference, transform)`` (``searched``: each
    one the result of a search, see :func:`outside_search_range`)."""

    auto: dict[int, Rigid]
    method: dict[int, str]
    residual: dict[int, float] = field(default_factory=dict)
    masks: dict[int, np.ndarray] = field(default_factory=dict)
    datum_fit: FiducialFit | None = None
    searched: list[tuple[int, int, Rigid]] = field(default_factory=list)


def check_register_params(params: RegisterParams, n_slices: int) -> None:
    """Raise :class:`InputError` for a setting of ``register`` outside its allowed values,
    or a datum that is not a slice index (``n_slices`` in the stack)."""
    if params.method not in METHODS:
        raise InputError(f"register.method {params.method!r}: must be one of {', '.join(METHODS)}")
    if params.corner != "auto" and params.corner not in CORNERS:
        raise InputError(f"register.corner {params.corner!r}: must be auto or one of {', '.join(CORNERS)}")
    if params.fallback not in ("intensity", "none"):
        raise InputError(f"register.fallback {params.fallback!r}: must be intensity or none")
    if params.intensity_reference not in ("neighbour", "datum"):
        raise InputError(f"register.intensity_reference {params.intensity_reference!r}: must be neighbour or datum")
    if n_slices == 0:
        raise InputError("register: no slices")
    if not (0 <= int(params.datum) < n_slices):
        raise InputError(f"register.datum {params.datum}: must be a slice index from 0 to {n_slices - 1}")


# ============================================================================ phase documents
#
# The registration runs in five phases (register_specimen runs them in one process; the
# workflow runs the slab phases as one job per slab):
#   register_datum  (per specimen) -> datum document (JSON)
#   register_fit    (per slab)     -> fit document (.npz): pass 1 for the slab's slices
#   register_plan   (per specimen) -> plan document (JSON): chains, corrections, crop, table, plots
#   register_warp   (per slab)     -> the slab's PNGs and its warp document (.npz)
#   register_finish (per specimen) -> continuity, checks and gate, crop.json, the slices folder
# A document handed over in memory is exactly the one its file reads back as (JSON round
# trip; arrays), so the workflow's results are register_specimen's, byte for byte.


def _jsonable(doc: dict) -> dict:
    """``doc`` as it reads back from its JSON file (numpy scalars as numbers, tuples as lists)."""
    return json.loads(json.dumps(doc, default=json_default))


def _rigid_row(r: Rigid) -> list[float]:
    """A transform as ``[angle_deg, dx_px, dy_px, centre x, centre y]``."""
    return [float(r.angle_deg), float(r.dx_px), float(r.dy_px), float(r.centre[0]), float(r.centre[1])]


def _rigid_of(row) -> Rigid:
    """The transform of a :func:`_rigid_row` (a list or an array row)."""
    a, dx, dy, cx, cy = (float(v) for v in row)
    return Rigid(a, dx, dy, (cx, cy))


def fiducial_fit_from_document(doc: dict) -> FiducialFit:
    """The :class:`FiducialFit` of its document (``dataclasses.asdict`` of it, as JSON)."""
    return FiducialFit(**{**doc, "corner_xy": tuple(doc["corner_xy"]), "h": EdgeLine(**doc["h"]),
                          "v": EdgeLine(**doc["v"]), "shape": tuple(doc["shape"])})


def _save_npz(path: Path, doc: dict[str, np.ndarray]) -> None:
    """Write arrays as one ``.npz`` (uncompressed, no pickle), atomically."""
    with atomic_path(Path(path)) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **doc)


def _load_npz(path: Path, kind: str) -> dict[str, np.ndarray]:
    """Read a ``.npz`` document of ``kind`` (``fit`` or ``warp``) whole, without pickle."""
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            doc = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a registration {kind} document ({e}); delete it and rerun") from None
    if str(doc.get("kind", "")) != kind:
        raise InputError(f"{path}: not a registration {kind} document; delete it and rerun")
    return doc


def save_fit(path: Path, doc: dict[str, np.ndarray]) -> None:
    """Write a :func:`register_fit` document (``registered/plan/fit_<slab>.npz``) atomically."""
    _save_npz(path, doc)


def load_fit(path: Path) -> dict[str, np.ndarray]:
    """Read a :func:`register_fit` document (what :func:`save_fit` wrote)."""
    return _load_npz(path, "fit")


def save_warp(path: Path, doc: dict[str, np.ndarray]) -> None:
    """Write a :func:`register_warp` document (``registered/plan/warp_<slab>.npz``) atomically."""
    _save_npz(path, doc)


def load_warp(path: Path) -> dict[str, np.ndarray]:
    """Read a :func:`register_warp` document (what :func:`save_warp` wrote)."""
    return _load_npz(path, "warp")


def _stack_of(slices: list[SliceFile], doc: dict) -> _Stack:
    """The stack a datum or plan document describes, on the photos ``slices`` (an
    :class:`InputError` when they are not those the document was made from)."""
    names = [s.name for s in slices]
    if names != list(doc["names"]):
        raise InputError(f"the photos ({len(names)}: {', '.join(names[:3])} ...) are not those the registration's "
                         f"documents were made from ({len(doc['names'])}: {', '.join(doc['names'][:3])} ...); "
                         "rerun the registration from its first step (register_datum)")
    corrections = {nm: Correction(**c) for nm, c in doc.get("corrections", {}).items()}
    dropped = {int(i) for i in doc["dropped"]}
    active = [i for i in range(len(names)) if i not in dropped]
    return _Stack(slices, names, int(doc["datum"]), tuple(int(v) for v in doc["shape"]), corrections,
                  doc.get("corrections_tsv"), dropped, active)


# ============================================================================ phase 1: the datum


def _open_stack(slices: list[SliceFile], datum: int, corrections_tsv: Path | None) -> tuple[_Stack, np.ndarray]:
    """Read the corrections and the datum photo (a dropped datum is an :class:`InputError`):
    the stack and the datum photo."""
    names = [s.name for s in slices]
    corrections = read_corrections(Path(corrections_tsv), names) if corrections_tsv else {}
    dropped = {i for i, nm in enumerate(names) if corrections.get(nm, Correction()).drop}
    if datum in dropped:
        raise InputError(f"{corrections_tsv}: the datum slice {names[datum]} is dropped; "
                         "choose another register.datum or keep it")
    active = [i for i in range(len(slices)) if i not in dropped]
    img = read_slice(slices[datum])
    tsv = str(corrections_tsv) if corrections_tsv else None
    return _Stack(slices, names, datum, tuple(img.shape), corrections, tsv, dropped, active), img


def _resolve_method(stack: _Stack, params: RegisterParams, log: logging.Logger) -> tuple[str, dict | None]:
    """``register.method``, with ``auto`` decided by :func:`choose_method` (and its figures)."""
    if params.method != "auto":
        return params.method, None
    method, choice = choose_method([stack.slices[i] for i in stack.active], stack.active.index(stack.datum),
                                   params.corner, max_angle_deg=params.max_angle_deg,
                                   crop_margin_px=params.crop_margin_px)
    log.info("register.method auto -> %s: %s", method, choice["reason"])
    return method, choice


def _fit_datum(stack: _Stack, datum_img: np.ndarray, corner: str, log: logging.Logger) -> FiducialFit:
    """The datum photo's fiducial fit (:class:`InputError` without edges)."""
    dmask = block_mask(datum_img, COARSE_FACTOR)
    try:
        datum_fit = fit_fiducial_edges(datum_img, corner, mask=dmask)
    except FiducialError as e:
        raise InputError(
            f"{stack.slices[stack.datum].path}: the fiducial edges of the datum photo are not found ({e}); "
            "set register.corner, choose another register.datum, or use register.method: intensity"
        ) from None
    log.info("datum %s: corner %s at (%.2f, %.2f), edges %.4f / %.4f deg, residual %.3f px",
             stack.names[stack.datum], datum_fit.corner, *datum_fit.corner_xy, datum_fit.angle_h_deg,
             datum_fit.angle_v_deg, datum_fit.residual_px)
    return datum_fit


@_blas_single_threaded
def register_datum(slices: list[SliceFile], *, params: RegisterParams, corrections_tsv: Path | None = None,
                   threads: int = 1, log: logging.Logger | None = None) -> dict:
    """Phase 1 of the registration (one job per specimen): check the settings, read the
    corrections and the datum photo, resolve the method (``auto``: :func:`choose_method`)
    and fit the datum's fiducial edges (fiducial method).

    Parameters
    ----------
    slices : list of SliceFile
        The photos, in stack order.
    params : RegisterParams
        The ``register`` section.
    corrections_tsv : Path, optional
        The manual corrections (:func:`read_corrections`).
    threads : int
        Worker threads (named in the log; the later phases use them).
    log : logging.Logger, optional

    Returns
    -------
    dict
        The datum document (JSON-able): the slice ``names``, the ``datum``, the photos'
        ``shape``, the ``corrections`` and the slices they drop (``dropped``), the
        ``method`` and its ``choice``, the datum's fiducial fit (``datum_fit``,
        ``dataclasses.asdict``; None but for the fiducial method) and ``photographic``
        (:func:`is_photographic` of the datum photo).
    """
    log = log or _log
    check_register_params(params, len(slices))
    stack, datum_img = _open_stack(slices, int(params.datum), corrections_tsv)
    method, choice = _resolve_method(stack, params, log)
    log.info("registering %d slices (%d dropped) by %s, datum %s, threads %d",
             len(slices), len(stack.dropped), method, stack.names[stack.datum], max(1, int(threads)))
    datum_fit = _fit_datum(stack, datum_img, params.corner, log) if method == "fiducial" else None
    return _jsonable({
        "names": stack.names, "datum": stack.datum, "shape": list(stack.shape),
        "corrections": {nm: asdict(c) for nm, c in stack.corrections.items()},
        "corrections_tsv": stack.corrections_tsv, "dropped": sorted(stack.dropped),
        "method": method, "choice": choice, "datum_fit": None if datum_fit is None else asdict(datum_fit),
        "photographic": is_photographic(datum_img)})


# ============================================================================ phase 2: pass 1 by slab


def _fit_slice(stack: _Stack, corner: str, i: int):
    """Slice ``i``'s fiducial fit at ``corner`` (None and why where the edges are not
    found) and its coarse block mask: ``(i, fit, mask, error)``."""
    g = stack.read(i)
    m = block_mask(g, COARSE_FACTOR)
    try:
        return i, fit_fiducial_edges(g, corner, mask=m), m, None
    except FiducialError as e:
        return i, None, m, str(e)


def _fallback_registration(stack: _Stack, max_angle_deg: float, i: int):
    """Slice ``i`` (its edges not found) registered by intensity to its neighbour towards
    the datum (which may lie in another slab): ``(i, neighbour, transform)``."""
    j = _toward_datum(i, stack.datum, set(stack.active))
    return i, j, register_intensity(stack.read(i), stack.read(j), max_angle_deg)


def _fit_fiducial_slab(stack: _Stack, datum_fit: FiducialFit, inside: list[int], params: RegisterParams,
                       pool: ThreadPoolExecutor) -> dict[str, np.ndarray]:
    """Pass 1 of the fiducial method for the slices ``inside``: each one's transform
    (:func:`rigid_from_fiducials`), fit residual and packed coarse block mask, or why its
    edges are not found; for those (with ``fallback: intensity``) the intensity transform to
    the neighbour towards the datum, which :func:`register_plan` composes after the
    neighbour's."""
    n = len(inside)
    transform, residual = np.full((n, 5), np.nan), np.full(n, np.nan)
    ok, masks, errors = np.zeros(n, bool), [], []
    for k, (_, fit, m, err) in enumerate(pool.map(functools.partial(_fit_slice, stack, datum_fit.corner), inside)):
        masks.append(np.packbits(m))
        errors.append(err or "")
        if fit is not None:
            ok[k] = True
            transform[k] = _rigid_row(rigid_from_fiducials(fit, datum_fit))
            residual[k] = fit.residual_px
    failed = [i for i, good in zip(inside, ok, strict=True) if not good] if params.fallback == "intensity" else []
    towards, relative = np.full(n, -1, np.int64), np.full((n, 5), np.nan)
    row = {i: k for k, i in enumerate(inside)}
    for i, j, t in pool.map(functools.partial(_fallback_registration, stack, params.max_angle_deg), failed):
        towards[row[i]], relative[row[i]] = j, _rigid_row(t)
    packed = -(-(stack.shape[0] // COARSE_FACTOR) * (stack.shape[1] // COARSE_FACTOR) // 8)
    return {"index": np.array(inside, np.int64), "ok": ok, "transform": transform, "residual": residual,
            "error": np.array(errors, dtype=str), "mask": np.array(masks, np.uint8).reshape(n, packed),
            "towards": towards, "relative": relative}


def _pair_registration(stack: _Stack, dgrey: np.ndarray, params: RegisterParams, i: int):
    """Slice ``i`` registered by intensity to its reference (the datum, or its neighbour
    towards the datum): ``(i, reference index, transform, ncc)``."""
    if params.intensity_reference == "datum":
        ref_i = stack.datum
    else:
        ref_i = _toward_datum(i, stack.datum, set(stack.active))
    ref = dgrey if ref_i == stack.datum else stack.read(ref_i)
    t, ncc = register_intensity_detail(stack.read(i), ref, params.max_angle_deg)
    return i, ref_i, t, ncc


def _direct_registration(stack: _Stack, dgrey: np.ndarray, max_angle_deg: float, i: int):
    """Slice ``i`` registered by intensity to the datum: ``(i, transform, ncc)``."""
    return (i, *register_intensity_detail(stack.read(i), dgrey, max_angle_deg))


def _fit_intensity_slab(stack: _Stack, inside: list[int], positions: range, params: RegisterParams,
                        pool: ThreadPoolExecutor) -> dict[str, np.ndarray]:
    """Pass 1 of the intensity method for the slices ``inside``: each one (but the datum)
    registered to its reference (:func:`_pair_registration`) and, with ``intensity_reference:
    neighbour``, the keyframes among them (:func:`keyframes`) to the datum directly."""
    others = [i for i in inside if i != stack.datum]
    keys = ([i for i in keyframes(stack.active, stack.datum) if i in positions]
            if params.intensity_reference == "neighbour" else [])
    dgrey = channel_mean(stack.read(stack.datum)) if others else None
    pair = list(pool.map(functools.partial(_pair_registration, stack, dgrey, params), others))
    direct = list(pool.map(functools.partial(_direct_registration, stack, dgrey, params.max_angle_deg), keys))
    return {"index": np.array(others, np.int64), "reference": np.array([p[1] for p in pair], np.int64),
            "pair": np.array([_rigid_row(p[2]) for p in pair], float).reshape(-1, 5),
            "ncc": np.array([p[3] for p in pair], float),
            "key_index": np.array(keys, np.int64),
            "direct": np.array([_rigid_row(d[1]) for d in direct], float).reshape(-1, 5),
            "direct_ncc": np.array([d[2] for d in direct], float)}


@_blas_single_threaded
def register_fit(slices: list[SliceFile], positions: range, datum_doc: dict, *, params: RegisterParams,
                 threads: int = 1, log: logging.Logger | None = None) -> dict[str, np.ndarray]:
    """Phase 2 of the registration (one job per slab): pass 1 for the kept slices at the stack
    ``positions`` (reading the photos of neighbours and of the datum wherever they lie).

    Parameters
    ----------
    slices : list of SliceFile
        The photos, in stack order (all of them).
    positions : range
        The slab's stack positions ``[a, b)`` (dropped slices included).
    datum_doc : dict
        :func:`register_datum`'s document.
    params : RegisterParams
        The ``register`` section.
    threads : int
        Worker threads.
    log : logging.Logger, optional

    Returns
    -------
    dict of str to ndarray
        The fit document (:func:`save_fit`): per slice fitted (``index``), for the fiducial
        method the transform ``[angle, dx, dy, cx, cy]``, residual, packed coarse mask, or
        the error text and the fallback's neighbour (``towards``) and ``relative``
        transform; for the intensity method the ``reference`` and ``pair`` transform (and
        ``ncc``), and the keyframes' (``key_index``) ``direct`` transforms.
    """
    log = log or _log
    stack = _stack_of(slices, datum_doc)
    inside = [i for i in stack.active if i in positions]
    method = datum_doc["method"]
    doc = {"kind": np.array("fit"), "method": np.array(method),
           "positions": np.array([positions.start, positions.stop], np.int64)}
    with ThreadPoolExecutor(max_workers=max(1, int(threads))) as pool:
        if method == "fiducial":
            doc |= _fit_fiducial_slab(stack, fiducial_fit_from_document(datum_doc["datum_fit"]), inside, params, pool)
        elif method == "intensity":
            doc |= _fit_intensity_slab(stack, inside, positions, params, pool)
    log.info("pass 1 (%s) of %d slices at positions %d-%d", method, len(inside), positions.start,
             positions.stop - 1)
    return doc


# ============================================================================ phase 3: the plan


def runs_from_datum(active: list[int], datum: int) -> list[tuple[int, list[int]]]:
    """The active slices after the datum (going up) and before it (going down), each in
    the order they are chained from the datum: ``[(1, up), (-1, down)]``."""
    return [(direction, [i for i in (active if direction == 1 else active[::-1]) if (i - datum) * direction > 0])
            for direction in (1, -1)]


def keyframes(active: list[int], datum: int, every: int = KEYFRAME_EVERY) -> list[int]:
    """The slices registered directly to the datum as well (every ``every``-th active slice
    along each run from the datum), in the order of ``active``.

    Parameters
    ----------
    active : list of int
        The slices kept, in order.
    datum : int
        The datum's index.
    every : int
        Keyframe spacing, in active slices.
    """
    step = {i: s for _, run in runs_from_datum(active, datum) for s, i in enumerate(run, start=1)}
    return [i for i in active if i != datum and step[i] % every == 0]


def spread_drift_correction(chain: list[Rigid], keyframe: Rigid) -> list[Rigid]:
    """Correct the chained transforms since the last keyframe (``chain``, the keyframe's
    own last) by the drift their end shows against the keyframe's direct registration: the
    error ``E = keyframe o chain[-1]^-1`` is applied in equal fractions, ``k / n`` of it to
    the ``k``-th of ``n`` (so the last becomes the keyframe's transform)."""
    e = keyframe.compose(chain[-1].inverse())
    return [_scaled(e, k / len(chain)).compose(g) for k, g in enumerate(chain, start=1)]




def _chain_run(stack: _Stack, run: list[int], pair: dict, direct: dict, found: _Found, log: logging.Logger) -> None:
    """Chain the neighbour registrations along ``run`` (away from the datum); at each
    keyframe whose direct registration is trusted (ncc >= 0.5, within 2 px of the chain),
    spread the drift since the last keyframe (:func:`spread_drift_correction`)."""
    since = []
    for i in run:
        j, t, _ = pair[i]
        found.auto[i] = found.auto[j].compose(t)
        found.method[i] = "intensity"
        found.searched.append((i, j, t))
        since.append(i)
        if i not in direct:
            continue
        d, dncc = direct[i]
        disc = _displacement_px(d, found.auto[i], stack.shape)
        chain_ncc = float(np.median([pair[m_i][2] for m_i in since]))
        if dncc >= 0.5 and disc <= 2.0:
            corrected = spread_drift_correction([found.auto[m_i] for m_i in since], d)
            found.auto.update(zip(since, corrected, strict=True))
            found.searched.append((i, stack.datum, d))
            log.info("keyframe %s: chained drift %.2f px corrected against the datum", stack.names[i], disc)
        else:
            log.info("keyframe %s: direct registration to the datum not trusted "
                     "(ncc %.3f vs %.3f between neighbours, discrepancy %.1f px); chain kept",
                     stack.names[i], dncc, chain_ncc, disc)
        since = []


# ---------------------------------------------------------------------------- corrections and crop


def apply_corrections(auto: dict[int, Rigid], corrections: dict[str, Correction], names: list[str],
                      active: list[int], centre: tuple[float, float]) -> tuple[dict[int, Rigid], set[int]]:
    """Compose each slice's manual correction after its automatic transform.

    Parameters
    ----------
    auto : dict of int to Rigid
        Slice index -> automatic transform ``G_i`` (photo -> datum).
    corrections : dict of str to Correction
        Slice name -> manual correction (:func:`read_corrections`).
    names : list of str
        The slice names, by index.
    active : list of int
        The slices kept (not dropped), in order.
    centre : (float, float)
        The image centre (px) the corrections turn about.

    Returns
    -------
    (final, manual)
        Slice index -> final transform ``C_i o G_i``, and the slices with a non-zero correction.
    """
    final: dict[int, Rigid] = {}
    manual = set()
    for i in active:
        c = corrections.get(names[i])
        g = auto[i]
        if c is not None and (c.dx_px or c.dy_px or c.angle_deg):
            g = Rigid(c.angle_deg, c.dx_px, c.dy_px, centre).compose(g)
            manual.add(i)
        final[i] = g
    return final, manual


def shrink_crop_to_photos(box, transforms: dict[str, Rigid], shape, max_steps: int = 16) -> tuple[int, ...]:
    """The automatic crop box (datum px) shrunk by one pixel on every side at a time, at
    most ``max_steps`` times, until it reads inside every slice's photo (the coarse
    footprints are conservative but not exact); an :class:`InputError` naming the slice
    when it still leaves one (:func:`check_crop`).

    Parameters
    ----------
    box : tuple of int
        ``(x0, y0, x1, y1)`` in datum pixels.
    transforms : dict of str to Rigid
        Slice name -> final ``G`` (photo -> datum).
    shape : tuple
        The photos' ``(h, w, ...)``.
    max_steps : int
        How many 1 px steps at most.
    """
    for _ in range(max_steps):
        try:
            check_crop(box, transforms, shape)
            return box
        except InputError:
            box = (box[0] + 1, box[1] + 1, box[2] - 1, box[3] - 1)
    check_crop(box, transforms, shape)
    return box


def _unpacked_footprint(masks: dict[int, np.ndarray], final: dict[int, Rigid], coarse_shape, i: int) -> np.ndarray:
    """Slice ``i``'s coarse footprint in the datum frame: its block mask (fiducial method)
    or its whole photo, warped by its final transform."""
    m = (np.unpackbits(masks[i], count=coarse_shape[0] * coarse_shape[1]).reshape(coarse_shape).astype(bool)
         if i in masks else np.ones(coarse_shape, bool))
    return footprint_in_datum(m, final[i], COARSE_FACTOR, coarse_shape)


def _automatic_crop(stack: _Stack, found: _Found, final: dict[int, Rigid], margin_px: int,
                    pool: ThreadPoolExecutor, *, blame, keep_evidence, log: logging.Logger):
    """The automatic crop box and, when it keeps less than ``CROP_SHARE_ERROR`` of the
    photo, the slices to blame (text). ``blame(footprints, region)`` names the slices that
    shrink the crop (:func:`_crop_blame_text`); ``keep_evidence(message)`` saves the plots
    when there is no common crop (then an :class:`InputError`)."""
    f, shape = COARSE_FACTOR, stack.shape
    coarse_shape = (shape[0] // f, shape[1] // f)
    task = functools.partial(_unpacked_footprint, found.masks, final, coarse_shape)
    fps = dict(zip(stack.active, pool.map(task, stack.active), strict=True))
    fp = np.logical_and.reduce(list(fps.values()))
    region = auto_crop_region(coarse_shape, f, found.datum_fit, margin_px)
    try:
        box = auto_crop(fp, f, datum_fit=found.datum_fit, margin_px=margin_px)
    except InputError as exc:
        why = blame(fps, region)
        keep_evidence(why or str(exc))
        if not why:
            raise
        raise InputError(why) from None
    crop_blame = ""
    if (box[2] - box[0]) * (box[3] - box[1]) < CROP_SHARE_ERROR * shape[0] * shape[1]:
        crop_blame = blame(fps, region)
        if crop_blame:
            log.warning("%s", crop_blame)
    del fps
    named = {stack.names[i]: final[i] for i in stack.active}
    return shrink_crop_to_photos(box, named, shape), crop_blame


def _choose_crop(stack: _Stack, method: str, params: RegisterParams, found: _Found, final: dict[int, Rigid],
                 manual: set[int], pool: ThreadPoolExecutor, *, blame, keep_evidence, log: logging.Logger):
    """The crop box (datum px), its source (``auto`` or ``explicit``) and the slices blamed
    for a small automatic crop (text): the whole frame when nothing moved (method none, no
    corrections: an already aligned CT loses no border), else ``register.crop`` checked
    against every photo, or the automatic crop (:func:`_automatic_crop`)."""
    shape = stack.shape
    box = _parse_crop(params.crop, shape)
    crop_blame = ""
    if box is None and method == "none" and not manual:
        box, source = (0, 0, shape[1], shape[0]), "auto"
    elif box is None:
        box, crop_blame = _automatic_crop(stack, found, final, params.crop_margin_px, pool, blame=blame,
                                          keep_evidence=keep_evidence, log=log)
        source = "auto"
    else:
        check_crop(box, {stack.names[i]: final[i] for i in stack.active}, shape)
        source = "explicit"
    box = tuple(int(v) for v in box)
    x0, y0, x1, y1 = box
    log.info("crop %s: [%d, %d, %d, %d) = %d x %d px", source, x0, y0, x1, y1, x1 - x0, y1 - y0)
    return box, source, crop_blame




def _check_fit_coverage(stack: _Stack, method: str, docs: list[dict], params: RegisterParams) -> None:
    """An :class:`InputError` unless the fit documents hold, once each, every slice pass 1
    fits by ``method`` (and every keyframe): a missing or stale slab document."""
    want = stack.active if method == "fiducial" else [i for i in stack.active if i != stack.datum]
    keys = keyframes(stack.active, stack.datum) if method == "intensity" and params.intensity_reference == "neighbour" else []
    got = [i for d in docs for i in d["index"].tolist()]
    got_keys = [i for d in docs for i in d.get("key_index", np.zeros(0, np.int64)).tolist()]
    methods = {str(d["method"]) for d in docs}
    if sorted(got) != want or sorted(got_keys) != keys or methods - {method}:
        missing = sorted(set(want) - set(got)) or sorted(set(keys) - set(got_keys))
        raise InputError(f"the registration's fit documents (methods {sorted(methods)}) do not hold pass 1 of "
                         f"the {len(want)} slices to fit by {method} ({len(got)} fitted; missing "
                         f"{[stack.names[i] for i in missing[:5]]}): rerun register_fit for every slab")


def _fall_back_to_intensity(stack: _Stack, found: _Found, failed: dict[int, str], relative: dict[int, tuple],
                            params: RegisterParams, log: logging.Logger) -> None:
    """Register the slices whose edges were not found (``failed``: index -> why) by
    intensity against their neighbour towards the datum (``relative``: index -> (neighbour,
    transform)), nearest the datum first (an :class:`InputError` with ``register.fallback: none``)."""
    for i in sorted(failed, key=lambda k: abs(k - stack.datum)):
        if params.fallback == "none":
            raise InputError(
                f"{stack.slices[i].path}: fiducial edges not found ({failed[i]}); set register.fallback: "
                f"intensity, or drop the slice in the corrections file"
            )
        j, t = relative[i]
        if j < 0:
            raise InputError(f"slice {stack.names[i]}: its fit document has no intensity fallback (made with "
                             "register.fallback: none); rerun register_fit")
        found.auto[i] = found.auto[j].compose(t)
        found.method[i] = "intensity-fallback"
        found.searched.append((i, j, t))
        log.warning("slice %s: fiducial edges not found (%s); registered by intensity against "
                    "slice %s instead (method intensity-fallback)", stack.names[i], failed[i], stack.names[j])


def _fiducial_found(stack: _Stack, datum_fit: FiducialFit, docs: list[dict], params: RegisterParams,
                    log: logging.Logger) -> _Found:
    """Pass 1 of the fiducial method from the slabs' fit documents, with the fallback
    slices chained towards the datum (:func:`_fall_back_to_intensity`)."""
    found = _Found({}, {}, datum_fit=datum_fit)
    failed, relative = {}, {}
    for d in docs:
        for k, i in enumerate(d["index"].tolist()):
            found.masks[i] = d["mask"][k]
            if d["ok"][k]:
                found.auto[i] = _rigid_of(d["transform"][k])
                found.residual[i] = float(d["residual"][k])
                found.method[i] = "fiducial"
            else:
                failed[i] = str(d["error"][k])
                relative[i] = (int(d["towards"][k]), _rigid_of(d["relative"][k]))
    _fall_back_to_intensity(stack, found, failed, relative, params, log)
    return found


def _intensity_found(stack: _Stack, docs: list[dict], params: RegisterParams, log: logging.Logger) -> _Found:
    """Pass 1 of the intensity method from the slabs' fit documents: each slice to the
    datum, or chained through its neighbours towards the datum with keyframes correcting
    the drift (:func:`_chain_run`)."""
    pair, direct = {}, {}
    for d in docs:
        for k, i in enumerate(d["index"].tolist()):
            pair[i] = (int(d["reference"][k]), _rigid_of(d["pair"][k]), float(d["ncc"][k]))
        for k, i in enumerate(d["key_index"].tolist()):
            direct[i] = (_rigid_of(d["direct"][k]), float(d["direct_ncc"][k]))
    found = _Found({stack.datum: Rigid.identity(stack.centre)}, {stack.datum: "intensity"})
    if params.intensity_reference == "datum":
        for i in stack.active:
            if i != stack.datum:
                found.auto[i], found.method[i] = pair[i][1], "intensity"
                found.searched.append((i, pair[i][0], pair[i][1]))
        return found
    for _, run in runs_from_datum(stack.active, stack.datum):
        _chain_run(stack, run, pair, direct, found, log)
    return found


def _found_from_fits(stack: _Stack, method: str, datum_fit: FiducialFit | None, fit_docs, params: RegisterParams,
                     log: logging.Logger) -> _Found:
    """Pass 1's result (every kept slice's automatic transform) from the fit documents
    (dicts, or paths read with :func:`load_fit`)."""
    if method == "none":
        return _Found({i: Rigid.identity(stack.centre) for i in stack.active}, {i: "none" for i in stack.active})
    docs = [load_fit(d) if isinstance(d, str | Path) else d for d in fit_docs]
    _check_fit_coverage(stack, method, docs, params)
    if method == "fiducial":
        return _fiducial_found(stack, datum_fit, docs, params, log)
    return _intensity_found(stack, docs, params, log)


def _write_reports(rows: list[dict], transforms_tsv: Path, drift_png: Path, residual_png: Path,
                   threshold_px: float) -> None:
    """The transforms table and the drift and residual plots."""
    write_transforms_tsv(transforms_tsv, rows)
    _plot_drift(drift_png, rows)
    _plot_residual(residual_png, rows, threshold_px)


def _correct_and_crop(stack: _Stack, method: str, params: RegisterParams, found: _Found, pool: ThreadPoolExecutor,
                      reports: tuple, specimen: str, log: logging.Logger):
    """The corrections (:func:`apply_corrections`) and the crop (:func:`_choose_crop`; on a
    failure the plots go to ``qc_failed_dir``): ``final, manual, (box, source, crop_blame)``.
    ``reports`` = ``(drift_png, residual_png, qc_failed_dir)``."""
    final, manual = apply_corrections(found.auto, stack.corrections, stack.names, stack.active, stack.centre)
    manual |= stack.dropped
    drift_png, residual_png, qc_failed_dir = reports
    keep_evidence = functools.partial(
        _keep_registration_evidence, qc_failed_dir, final, stack.names, stack.slices, found.residual,
        found.method, manual, stack.dropped, drift_png, residual_png, params.residual_threshold_px)
    blame = functools.partial(_crop_blame_text, names=stack.names, manual=manual,
                              corrections_tsv=stack.corrections_tsv, specimen=specimen)
    crop = _choose_crop(stack, method, params, found, final, manual, pool, blame=blame,
                        keep_evidence=keep_evidence, log=log)
    return final, manual, crop


def _plan_document(stack: _Stack, datum_doc: dict, found: _Found, final: dict[int, Rigid], manual: set[int],
                   crop: tuple) -> dict:
    """The plan document (JSON-able): what :func:`register_warp` and :func:`register_finish` need."""
    box, source, crop_blame = crop
    f, masks = COARSE_FACTOR, found.masks
    block_px = float(np.unpackbits(masks[stack.datum]).sum()) * f * f if stack.datum in masks else None
    return _jsonable({
        "names": stack.names, "datum": stack.datum, "shape": list(stack.shape), "dropped": sorted(stack.dropped),
        "method": datum_doc["method"], "choice": datum_doc["choice"], "photographic": datum_doc["photographic"],
        "active": stack.active, "final": [_rigid_row(final[i]) for i in stack.active],
        "residual": [found.residual.get(i) for i in stack.active],
        "methods": [found.method[i] for i in stack.active], "manual": sorted(manual),
        "box": list(box), "source": source, "crop_blame": crop_blame, "block_px": block_px,
        "searched": [[i, j, *_rigid_row(t)] for i, j, t in found.searched]})


def _plan_parts(plan: dict) -> tuple[dict[int, Rigid], dict[int, float], dict[int, str], set[int]]:
    """A plan document's final transforms, residuals, methods (by slice index) and manual slices."""
    active = plan["active"]
    final = {i: _rigid_of(r) for i, r in zip(active, plan["final"], strict=True)}
    residual = {i: r for i, r in zip(active, plan["residual"], strict=True) if r is not None}
    return final, residual, dict(zip(active, plan["methods"], strict=True)), set(plan["manual"])


@_blas_single_threaded
def register_plan(slices: list[SliceFile], datum_doc: dict, fit_docs, *, params: RegisterParams,
                  transforms_tsv: Path, drift_png: Path, residual_png: Path, qc_failed_dir: Path | None = None,
                  specimen: str = "", threads: int = 1, log: logging.Logger | None = None) -> dict:
    """Phase 3 of the registration (one job per specimen; it reads no photo): every kept
    slice's transform from the fit documents (fallbacks chained nearest the datum first,
    intensity runs chained with keyframe drift correction), the corrections, the crop, and
    the transforms table and drift and residual plots.

    Parameters
    ----------
    slices : list of SliceFile
        The photos, in stack order (only their names and paths are used).
    datum_doc : dict
        :func:`register_datum`'s document.
    fit_docs : list of dict or Path
        Every slab's :func:`register_fit` document (or its file).
    params : RegisterParams
        The ``register`` section.
    transforms_tsv, drift_png, residual_png : Path
        The transforms table and the two QC plots, written here.
    qc_failed_dir : Path, optional
        Where the plots go when no common crop is found.
    specimen : str
        Names the specimen in the crop's messages.
    threads : int
        Worker threads (the crop's footprints).
    log : logging.Logger, optional

    Returns
    -------
    dict
        The plan document (JSON-able): ``active`` slices, their ``final`` transforms
        ``[angle, dx, dy, cx, cy]``, ``residual`` (None where none), ``methods``, the
        ``manual`` and ``dropped`` slices, the crop ``box``, its ``source`` and
        ``crop_blame``, ``block_px``, the intensity fits used (``searched``: ``[slice,
        reference, angle, dx, dy, cx, cy]``), and the datum document's names, datum, shape,
        method, choice and photographic.
    """
    log = log or _log
    stack = _stack_of(slices, datum_doc)
    method = datum_doc["method"]
    datum_fit = fiducial_fit_from_document(datum_doc["datum_fit"]) if datum_doc["datum_fit"] else None
    found = _found_from_fits(stack, method, datum_fit, fit_docs, params, log)
    with ThreadPoolExecutor(max_workers=max(1, int(threads))) as pool:
        final, manual, crop = _correct_and_crop(stack, method, params, found, pool,
                                                (drift_png, residual_png, qc_failed_dir), specimen, log)
    rows = _transform_rows(stack.names, stack.slices, final, found.residual, found.method, manual, stack.dropped)
    _write_reports(rows, transforms_tsv, drift_png, residual_png, params.residual_threshold_px)
    return _plan_document(stack, datum_doc, found, final, manual, crop)


# ============================================================================ phase 4: pass 2 by slab


def _warp_and_write(stack: _Stack, final: dict[int, Rigid], box, slices_dir: Path, i: int):
    """Pass 2 for slice ``i``: warp its photo into the crop, write the PNG; return the
    photo's digest and a grey average-down (``SHIFT_FACTOR``) of the registered slice
    (None when too small) for the neighbour shifts.

    The digest (SHA-1 of the photo's pixels, hex) only finds photos that are exact copies of
    another (:func:`stack_continuity`), which needs no collision resistance: SHA-1 (OpenSSL,
    ~2 ms a 1000x800 colour photo) is 2.5x faster than BLAKE2b here."""
    img = stack.read(i)
    out = warp_slice(img, final[i], box)
    write_image(slices_dir / f"{stack.names[i]}.png", out, attributes=PNG_ATTRIBUTES)
    small = _block_mean_f32(channel_mean(out), SHIFT_FACTOR) if min(out.shape[:2]) >= 8 * SHIFT_FACTOR else None
    return hashlib.sha1(np.ascontiguousarray(img)).hexdigest(), small  # the pixels' buffer, not a copy


def _warp_document(inside: list[int], written: list, box, positions: range) -> dict[str, np.ndarray]:
    """The warp document of a slab: per slice warped (``index``) the photo's ``digest`` and
    the registered slice's grey average-down (``small``, stacked; empty when the crop is too
    small for one, ``has_small`` false)."""
    w, h = box[2] - box[0], box[3] - box[1]
    has_small = min(h, w) >= 8 * SHIFT_FACTOR
    if has_small and written:
        small = np.stack([s for _, s in written])
    else:
        small = np.zeros((len(written), *((h // SHIFT_FACTOR, w // SHIFT_FACTOR) if has_small else (0, 0))), np.float32)
    return {"kind": np.array("warp"), "positions": np.array([positions.start, positions.stop], np.int64),
            "index": np.array(inside, np.int64), "digest": np.array([d for d, _ in written], dtype=str),
            "small": small, "has_small": np.array(has_small)}


@_blas_single_threaded
def register_warp(slices: list[SliceFile], positions: range, plan: dict, out_dir: Path, *, threads: int = 1,
                  log: logging.Logger | None = None) -> dict[str, np.ndarray]:
    """Phase 4 of the registration (one job per slab): pass 2 for the kept slices at the
    stack ``positions``: each photo warped into the crop and written to ``out_dir/{name}.png``.

    Parameters
    ----------
    slices : list of SliceFile
        The photos, in stack order (all of them).
    positions : range
        The slab's stack positions ``[a, b)``.
    plan : dict
        :func:`register_plan`'s document.
    out_dir : Path
        The slab's folder of registered slices.
    threads : int
        Worker threads (at most this many photos in memory at once).
    log : logging.Logger, optional

    Returns
    -------
    dict of str to ndarray
        The warp document (:func:`save_warp`): the continuity evidence of the slab's slices
        (photo digests and grey average-downs) for :func:`stack_continuity`.
    """
    log = log or _log
    stack = _stack_of(slices, plan)
    final, _, _, _ = _plan_parts(plan)
    box = tuple(int(v) for v in plan["box"])
    inside = [i for i in stack.active if i in positions]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(max_workers=max(1, int(threads))) as pool:
        written = list(pool.map(functools.partial(_warp_and_write, stack, final, box, out_dir), inside))
    log.info("pass 2: %d slices at positions %d-%d into %s", len(inside), positions.start, positions.stop - 1,
             out_dir)
    return _warp_document(inside, written, box, positions)


# ============================================================================ phase 5: checks and records


def neighbour_correlation(prev_small: np.ndarray, small: np.ndarray) -> float:
    """The Pearson correlation of two registered neighbours' grey average-downs (NaN for a
    featureless pair): near 1 for neighbours that show the same rock in the same place,
    near 0 for a slice turned or moved against its neighbour."""
    a, b = _normalise(prev_small), _normalise(small)
    if a.std() < 1e-3 or b.std() < 1e-3:
        return float("nan")
    return float(np.mean(a * b))


def stack_continuity(names: list[str], active: list[int], written) -> tuple[list[tuple[str, str]], np.ndarray,
                                                                               np.ndarray]:
    """Photos that are exact copies, how far each registered slice lies off the stack's
    smooth course (px, :func:`jump_deviation_px`), and how well it correlates with the
    previous one (:func:`neighbour_correlation`).

    Parameters
    ----------
    names : list of str
        The slice names, by index.
    active : list of int
        The slices kept, in order.
    written : iterable of (str, ndarray or None)
        Per active slice, in order: the photo's digest and the registered slice's grey
        average-down (None when too small), as :func:`_warp_and_write` returns them.

    Returns
    -------
    (duplicates, deviations, correlation)
        ``(copy, original)`` name pairs; one deviation per active slice (zeros when the
        last slice has no average-down); per active slice the correlation with the previous
        kept slice (NaN for the first, and where there are no average-downs).
    """
    steps, seen, duplicates, corr, prev = [], {}, [], [], None
    for i, (digest, small) in zip(active, written, strict=True):
        if digest in seen:
            duplicates.append((names[i], names[seen[digest]]))
        seen.setdefault(digest, i)
        ok = prev is not None and small is not None
        steps.append(neighbour_shift_px(prev, small) if ok else np.zeros(2))
        corr.append(neighbour_correlation(prev, small) if ok else float("nan"))
        prev = small
    dev = jump_deviation_px(np.array(steps)) if steps and prev is not None else np.zeros(len(active))
    return duplicates, dev, np.array(corr, float)


def _continuity_evidence(warp_docs, active: list[int]):
    """Per kept slice in stack order, the photo's digest and the registered slice's grey
    average-down (None when too small), from the slabs' warp documents in stack order
    (dicts, or paths read one at a time with :func:`load_warp`)."""
    expected = iter(active)
    for n, d in enumerate(warp_docs):
        doc = load_warp(d) if isinstance(d, str | Path) else d
        has_small = bool(doc["has_small"])
        for k, i in enumerate(doc["index"].tolist()):
            if i != next(expected, None):
                raise InputError(f"{d if isinstance(d, str | Path) else f'warp document {n}'}: slice {i} is not the "
                                 "next kept slice of the plan (the slabs' warp documents out of order or stale); "
                                 "rerun register_warp for every slab")
            yield str(doc["digest"][k]), (doc["small"][k] if has_small else None)
    rest = next(expected, None)
    if rest is not None:
        raise InputError(f"the slabs' warp documents lack slice {rest} and after: rerun register_warp for every slab")


def link_slices(slab_dirs: list[Path], names: list[str], slices_dir: Path) -> None:
    """Make ``slices_dir`` the folder of registered slices: a hard link to each slice's PNG in
    the slab folders (a copy where the file system refuses the link). It is made beside
    ``slices_dir`` and renamed into place, replacing an earlier one.

    Parameters
    ----------
    slab_dirs : list of Path
        The slabs' folders (:func:`register_warp`).
    names : list of str
        The kept slices: each has one ``{name}.png`` among the slab folders.
    slices_dir : Path
        The folder to make.
    """
    found: dict[str, list[Path]] = {}
    for d in map(Path, slab_dirs):
        for png in d.glob("*.png"):
            found.setdefault(png.stem, []).append(png)
    bad = [nm for nm in names if len(found.get(nm, ())) != 1]
    if bad:
        where = "in two slab folders" if found.get(bad[0]) else "missing from the slab folders"
        folders = f" under {Path(slab_dirs[0]).parent}" if slab_dirs else ""
        raise InputError(f"registered slice {bad[0]}.png {where}{folders}; rerun register_warp for every slab")
    slices_dir = Path(slices_dir)
    tmp = slices_dir.with_name(f".{slices_dir.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        for nm in names:
            src = found[nm][0]
            try:
                os.link(src, tmp / src.name)
            except OSError:
                shutil.copy2(src, tmp / src.name)
        shutil.rmtree(slices_dir, ignore_errors=True)
        os.replace(tmp, slices_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _crop_document(stack: _Stack, plan: dict, shifts: dict[int, float]) -> dict:
    """``crop.json`` without its ``qc``: the box, the photos' size (the transforms' centre),
    its source, the datum, the method and why, and each slice's jump off the stack's course (px)."""
    x0, y0, x1, y1 = plan["box"]
    return {"x0": x0, "y0": y0, "x1": x1, "y1": y1, "width": x1 - x0, "height": y1 - y0,
            "photo_width": stack.shape[1], "photo_height": stack.shape[0], "source": plan["source"],
            "datum": stack.names[stack.datum], "method": plan["method"], "method_choice": plan["choice"],
            "jump_px": {stack.names[i]: round(v, 3) for i, v in shifts.items() if np.isfinite(v)}}


def _remove_dropped_images(slices_dir: Path, stack: _Stack) -> None:
    """Delete the registered images of dropped slices left from an earlier run."""
    for i in stack.dropped:
        stale = slices_dir / f"{stack.names[i]}.png"
        if stale.exists():
            stale.unlink()


def _warn_high_residuals(stack: _Stack, residual: dict[int, float], threshold_px: float,
                         log: logging.Logger) -> None:
    """Log the slices whose fiducial fit residual exceeds the threshold (px)."""
    high = [(stack.names[i], residual[i]) for i in stack.active if residual.get(i, 0.0) > threshold_px]
    for nm, r in high:
        log.warning("slice %s: fiducial fit residual %.3f px exceeds register.residual_threshold_px %.3g",
                    nm, r, threshold_px)
    if high:
        log.warning("%d slice(s) above the residual threshold: %s; check them (residual.png) and add "
                    "corrections if needed", len(high), ", ".join(nm for nm, _ in high))


def _plan_checks(stack: _Stack, plan: dict, warp_docs, params: RegisterParams, figures: dict[str, str]):
    """The continuity over the whole stack (:func:`stack_continuity`) and the registration
    checks (:func:`registration_checks`): ``(checks, shifts)``."""
    final, residual, methods, manual = _plan_parts(plan)
    duplicates, deviations, corr = stack_continuity(stack.names, stack.active,
                                                    _continuity_evidence(warp_docs, stack.active))
    shifts = dict(zip(stack.active, deviations.tolist(), strict=True))
    rows = _transform_rows(stack.names, stack.slices, final, residual, methods, manual, stack.dropped)
    checks = registration_checks(
        rows=rows, method=plan["method"], choice=plan["choice"], box=tuple(plan["box"]), shape=stack.shape,
        block_px=plan["block_px"], shifts=shifts, duplicates=duplicates,
        residual_threshold_px=params.residual_threshold_px, figures=figures,
        crop_blame=plan["crop_blame"] if plan["source"] == "auto" else "", crop_source=plan["source"],
        photographic=plan["photographic"], continuity=(stack.active, corr, stack.datum),
        out_of_range=_fits_out_of_range(plan, params.max_angle_deg, stack.shape, manual))
    return checks, shifts


def _fits_out_of_range(plan: dict, max_angle_deg: float, shape, manual: set[int]) -> list[tuple[int, int, str]]:
    """The plan's intensity fits outside their own search (:func:`outside_search_range`),
    ``(slice, reference, why)``; slices with a manual correction are the user's."""
    out = []
    for i, j, *row in plan.get("searched", []):
        why = outside_search_range(_rigid_of(row), max_angle_deg, shape)
        if why and i not in manual:
            out.append((int(i), int(j), why))
    return out


def register_finish(slices: list[SliceFile], plan: dict, warp_docs, *, params: RegisterParams, slices_dir: Path,
                    crop_json: Path, transforms_tsv: Path, drift_png: Path, residual_png: Path,
                    slab_dirs: list[Path] | None = None, qc_strict: bool = True, qc_failed_dir: Path | None = None,
                    specimen: str = "", log: logging.Logger | None = None) -> list[dict]:
    """Phase 5 of the registration (one job per specimen): the continuity over all slabs in
    stack order, the registration checks and their gate, ``crop.json`` and (given
    ``slab_dirs``) ``slices_dir`` made of hard links to the slabs' PNGs (:func:`link_slices`).

    Parameters
    ----------
    slices : list of SliceFile
        The photos, in stack order.
    plan : dict
        :func:`register_plan`'s document.
    warp_docs : list of dict or Path
        Every slab's :func:`register_warp` document (or its file), in stack order.
    params : RegisterParams
        The ``register`` section.
    slices_dir : Path
        The folder of registered slices (the slabs' folder itself without ``slab_dirs``).
    crop_json, transforms_tsv, drift_png, residual_png : Path
        The crop and checks (written), the table and the plots (named, and kept on a failure).
    slab_dirs : list of Path, optional
        The slabs' folders of PNGs, linked into ``slices_dir``.
    qc_strict : bool
        An error of the checks stops the registration (:class:`grindstack.qc.QCError`) after
        copying the plots and the table to ``qc_failed_dir``.
    specimen : str
        Names the stack in the QC lines (default: the parent folder of ``slices_dir``).
    log : logging.Logger, optional

    Returns
    -------
    list of dict
        The checks, as stored in ``crop_json``.
    """
    log, slices_dir = log or _log, Path(slices_dir)
    stack = _stack_of(slices, plan)
    checks, shifts = _plan_checks(stack, plan, warp_docs, params, {"drift": str(drift_png), "residual": str(residual_png)})
    doc = _crop_document(stack, plan, shifts)
    doc["qc"] = qc_gate(checks, specimen=specimen or slices_dir.parent.name, strict=qc_strict, log=log,
                        evidence=(Path(qc_failed_dir), [drift_png, residual_png, transforms_tsv])
                        if qc_failed_dir else None)
    if slab_dirs is not None:
        link_slices(slab_dirs, [stack.names[i] for i in stack.active], slices_dir)
    write_json(crop_json, doc)
    if qc_failed_dir:
        clear_failure_evidence(qc_failed_dir)
    if slab_dirs is None:
        _remove_dropped_images(slices_dir, stack)
    _warn_high_residuals(stack, _plan_parts(plan)[1], params.residual_threshold_px, log)
    log.info("registered %d slices into %s", len(stack.active), slices_dir)
    return doc["qc"]


# ============================================================================ entry function


@_blas_single_threaded
def register_specimen(slices: list[SliceFile], out_dir: Path, *, params: RegisterParams, transforms_tsv: Path,
                      crop_json: Path, drift_png: Path, residual_png: Path, corrections_tsv: Path | None = None,
                      threads: int = 1, qc_strict: bool = True, qc_failed_dir: Path | None = None,
                      specimen: str = "", log: logging.Logger | None = None) -> list[dict]:
    """Register and crop a slice stack; write ``out_dir/{name}.png`` for every kept slice.

    The five phases in one process, one slab holding the whole stack (:func:`register_datum`,
    :func:`register_fit`, :func:`register_plan`, :func:`register_warp`,
    :func:`register_finish`): pass 1 reads one photo at a time and finds its transform
    ``G_i`` (photo -> datum); pass 2 reads each photo again, warps it into the common crop
    box and writes a lossless PNG. At most ``threads`` photos are in memory at once (plus
    the datum). ``method="auto"`` chooses fiducial or intensity per stack
    (:func:`choose_method`); the result is checked (:func:`registration_checks`). Dropped
    slices have empty (nan) transforms and no image.

    Parameters
    ----------
    slices : list of SliceFile
        The photos, in stack order.
    out_dir : Path
        Folder of the registered slices.
    params : RegisterParams
        The ``register`` section (method, corner, datum, fallback, crop, ...).
    transforms_tsv, crop_json, drift_png, residual_png : Path
        The transforms table (columns ``grindstack.io.TRANSFORM_COLUMNS``), the crop and the checks (under
        ``"qc"``), and the two QC plots.
    corrections_tsv : Path, optional
        The manual corrections (:func:`read_corrections`).
    threads : int
        Worker threads.
    qc_strict : bool
        An error of the checks stops the registration (:class:`grindstack.qc.QCError`) after
        copying the plots and the table to ``qc_failed_dir``.
    specimen : str
        Names the stack in the QC lines (default: the parent folder of ``out_dir``).
    log : logging.Logger, optional

    Returns
    -------
    list of dict
        The checks, as stored in ``crop_json``.

    Raises
    ------
    InputError
        Bad parameters, a bad corrections file, a datum photo without findable edges
        (fiducial method), a slice without edges when ``fallback: none``, an explicit crop
        that leaves a photo, and slices that leave no common crop (naming them).
    """
    out_dir, whole = Path(out_dir), range(len(slices))
    specimen = specimen or out_dir.parent.name
    datum = register_datum(slices, params=params, corrections_tsv=corrections_tsv, threads=threads, log=log)
    fit = register_fit(slices, whole, datum, params=params, threads=threads, log=log)
    plan = register_plan(slices, datum, [fit], params=params, transforms_tsv=transforms_tsv, drift_png=drift_png,
                         residual_png=residual_png, qc_failed_dir=qc_failed_dir, specimen=specimen, threads=threads,
                         log=log)
    warp = register_warp(slices, whole, plan, out_dir, threads=threads, log=log)
    return register_finish(slices, plan, [warp], params=params, slices_dir=out_dir, crop_json=crop_json,
                           transforms_tsv=transforms_tsv, drift_png=drift_png, residual_png=residual_png,
                           qc_strict=qc_strict, qc_failed_dir=qc_failed_dir, specimen=specimen, log=log)


def _crop_blame_text(fps, region, names, manual, corrections_tsv, specimen) -> str:
    """The slices that empty (or shrink most) the common crop, named with their correction
    rows and the fix, or "" when no slice stands out (:func:`blame_for_crop`)."""
    blamed = blame_for_crop(fps, region)
    if not blamed:
        return ""
    what = ", ".join(
        f"{names[i]} ({100 * g:.0f} % of the photo"
        + (f"; it has a correction row in {corrections_tsv}" if i in manual else "") + ")"
        for i, g in blamed[:6])
    return (f"the common crop of the registered slices is emptied by slice(s) {what}: drop them "
            f"(drop: 1 in config/registration/{specimen}.tsv) or correct their transforms; look at drift.png")


def _transform_rows(names, slices, final, residual, meth, manual, dropped) -> list[dict]:
    """The transforms table, one dict per slice (NaN transforms where a slice has none)."""
    rows = []
    for i, name in enumerate(names):
        g = final.get(i)
        rows.append({
            "slice": i, "name": name, "file": str(slices[i].path),
            "dx_px": g.dx_px if g else float("nan"), "dy_px": g.dy_px if g else float("nan"),
            "angle_deg": g.angle_deg if g else float("nan"),
            "residual_px": residual.get(i, float("nan")),
            "method": meth.get(i, "none"), "manual": int(i in manual), "dropped": int(i in dropped),
        })
    return rows


def auto_crop_region(coarse_shape, factor: int, datum_fit: FiducialFit | None, margin_px: int) -> np.ndarray | None:
    """The coarse region the automatic crop may use (block side of the datum's fiducial
    lines), or None without a fiducial fit.

    Parameters
    ----------
    coarse_shape : tuple of int
        The coarse datum grid.
    factor : int
        Its average-down factor.
    datum_fit : FiducialFit or None
        The datum's fiducial edges.
    margin_px : int
        Inset (full-res px) from the edges.
    """
    if datum_fit is None:
        return None
    return _fiducial_side(np.ones(coarse_shape, bool), factor, datum_fit, margin_px)


def _keep_registration_evidence(folder, final, names, slices, residual, meth, manual, dropped, drift_png,
                                residual_png, threshold_px, message) -> None:
    """A failed registration: draw the drift and residual plots into ``folder`` (they are
    what the user needs, and Snakemake removes the failed job's outputs)."""
    if not folder:
        return
    folder = Path(folder)
    rows = _transform_rows(names, slices, final, residual, meth, manual, dropped)
    folder.mkdir(parents=True, exist_ok=True)
    _plot_drift(folder / Path(drift_png).name, rows)
    _plot_residual(folder / Path(residual_png).name, rows, threshold_px)
    write_json(folder / "checks.json", [{"stage": "registration", "name": "crop", "level": "error", "value": None,
                                        "limit": "a common crop", "message": message, "fix": "", "strict": True}])
