"""The fiducial method: the sawn block's two polished perpendicular faces show in every
photo as two straight sharp edges meeting at a corner. The coarse block outline gives a
RANSAC line per edge; each edge is then located to sub-pixel precision on every full-res
row/column (peak of the smoothed gradient profile, log-parabola interpolation) and fitted by
iterative inlier least squares (:func:`fit_fiducial_edges`, ``corner="auto"`` picks the best
corner); :func:`rigid_from_fiducials` is the transform that puts the corner and the edge
angles where they are on the datum photo."""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from grindstack.geometry import Rigid
from grindstack.imaging import channel_mean
from grindstack.params import RegisterParams
from grindstack.register.helpers import COARSE_FACTOR, block_mask, image_centre

CORNERS = ("top-left", "top-right", "bottom-left", "bottom-right")

RANSAC_STOP_PROBABILITY = 0.9999  # coarse lines: stop once a line this certainly has the most inliers


class FiducialError(ValueError):
    """The fiducial edges cannot be found in an image."""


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


def _ransac_trials(n_inliers: int, n_points: int, probability: float) -> float:
    """RANSAC's trial count once the best line has ``n_inliers`` of ``n_points``
    (``skimage.measure.fit._dynamic_max_trials`` for two-point samples)."""
    eps = float(np.spacing(1))
    nom = min(max(1 - probability, eps), 1 - eps)  # np.clip's values, without its overhead
    denom = min(max(1 - (n_inliers / n_points) ** 2, eps), 1 - eps)
    return np.ceil(np.log(nom) / np.log(denom))


_PICKS: dict[tuple[int, int], tuple[np.random.Generator, list[np.ndarray]]] = {}
_PICKS_LOCK = threading.Lock()
_RANSAC_BATCH = 16  # trials evaluated at once (the coarse lines mostly stop after 5-10)


def _ransac_picks(n: int, seed: int, start: int, stop: int) -> np.ndarray:
    """Draws ``start`` to ``stop`` (from 0) of ``rng.choice(n, 2, replace=False)`` with
    ``rng = np.random.default_rng(seed)``, as a ``(stop - start, 2)`` array: RANSAC's samples
    depend only on the point count and the seed, so they are drawn once per process (a draw
    takes ~40 us, more than the rest of a trial) and kept."""
    with _PICKS_LOCK:
        rng, picks = _PICKS.setdefault((n, seed), (np.random.default_rng(seed), []))
        while len(picks) < stop:
            picks.append(rng.choice(n, 2, replace=False))
        return np.array(picks[start:stop])


def _ransac_batch(pts: np.ndarray, picks: np.ndarray, threshold: float):
    """The lines through the point pairs ``picks`` (``LineModelND`` of two points: origin the
    mean, direction the unit difference) and, per line, the inliers (distance below
    ``threshold``), their count and the sum of squared distances of all points."""
    sample = pts[picks]  # (trials, 2 points, 2)
    origin = (sample[:, 0] + sample[:, 1]) / 2
    direction = (sample[:, 1] - origin) - (sample[:, 0] - origin)
    norm = np.sqrt(direction[:, 0] * direction[:, 0] + direction[:, 1] * direction[:, 1])
    direction /= np.where(norm != 0, norm, 1.0)[:, None]
    r = pts[None] - origin[:, None]
    along = r[..., 0] * direction[:, None, 0] + r[..., 1] * direction[:, None, 1]
    off = r - along[..., None] * direction[:, None]
    residuals = np.sqrt(off[..., 0] * off[..., 0] + off[..., 1] * off[..., 1])
    inliers = residuals < threshold
    return inliers, np.count_nonzero(inliers, axis=1), np.einsum("ij,ij->i", residuals, residuals)


def _ransac_line_inliers(pts: np.ndarray, threshold: float, max_trials: int, probability: float,
                         seed: int) -> np.ndarray:
    """The inliers of the best RANSAC line through ``pts`` (``(n, 2)``, n >= 2), as
    ``skimage.measure.ransac(pts, LineModelND, min_samples=2, residual_threshold=threshold,
    max_trials=max_trials, stop_probability=probability, rng=seed)[1]`` (the same random
    samples, :func:`_ransac_picks`, the same choice of the best line, ties to the smaller sum
    of squared distances, and the same stop), with the trials evaluated in batches
    (:func:`_ransac_batch`) instead of one model object each: the coarse lines took 5 ms of
    a photo's fit, now ~1 ms. The distances are the same expressions, evaluated without
    BLAS, so a line may differ from skimage's in the last bit: a point exactly at the
    threshold, or a tie between two lines, could then come out otherwise; it never did
    (``tests/test_register.py`` compares them on quantised outlines with outliers, and the
    registration benchmark's outputs are the same bytes)."""
    n = len(pts)
    best_num, best_sum, best = 0, np.inf, np.zeros(n, bool)
    trials = 0
    while trials < max_trials:
        stop = int(min(max_trials, trials + _RANSAC_BATCH))
        inliers, counts, sums = _ransac_batch(pts, _ransac_picks(n, seed, trials, stop), threshold)
        for k in range(stop - trials):
            trials += 1
            count, rsum = int(counts[k]), float(sums[k])
            if count > best_num or (count == best_num and rsum < best_sum):
                best_num, best_sum, best = count, rsum, inliers[k]
                max_trials = min(max_trials, _ransac_trials(best_num, n, probability))
                if best_sum <= 0:  # skimage's stop_residuals_sum=0: every point on the line
                    return best
            if trials >= max_trials:
                break
    return best


def _coarse_line(mask: np.ndarray, side: str, factor: int, rng_seed: int = 0):
    """RANSAC line through the coarse boundary. Returns (a, b, inlier mask over lines,
    score) with ``pos = a + b t``; ``None`` when there are too few points."""
    t, pos, valid, has = _coarse_boundary(mask, side, factor)
    idx = np.flatnonzero(valid)
    if idx.size < 8 or has.sum() == 0:
        return None
    pts = np.column_stack([t[idx], pos[idx]])
    inl = _ransac_line_inliers(pts, 0.75 * factor, 200, RANSAC_STOP_PROBABILITY, rng_seed)
    if inl.sum() < 6:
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
    ok &= _erode_line(_erode_line(ok))
    ok[:3] = False
    ok[-3:] = False
    return ok


def _erode_line(ok: np.ndarray) -> np.ndarray:
    """``ndi.binary_erosion(ok)`` of a 1-d mask (neighbours either side, outside False) as
    two shifted ands: the same values, without scipy's per-call set-up (~40 us, twice an edge)."""
    out = ok.copy()
    if out.size:
        out[1:] &= ok[:-1]
        out[:-1] &= ok[1:]
        out[0] = out[-1] = False
    return out


@functools.lru_cache(maxsize=16)
def _gaussian_weights(sigma: float, order: int) -> np.ndarray:
    """The correlation weights ``ndi.gaussian_filter1d`` uses (truncate 4), read off its
    response to a unit impulse (each weight times 1, plus zeros: exact; a correlation's
    impulse response is its weights reversed), computed once."""
    r = int(4.0 * sigma + 0.5)
    impulse = np.zeros(2 * r + 1)
    impulse[r] = 1.0
    w = ndi.gaussian_filter1d(impulse, sigma, order=order, mode="constant")[::-1].copy()
    w.flags.writeable = False
    return w


def _gaussian_filter(a: np.ndarray, sigmas: tuple[float, float], orders: tuple[int, int]) -> np.ndarray:
    """``ndi.gaussian_filter(a, sigmas, order=orders, mode="nearest")`` of a 2-d array, bit
    for bit: the same correlations along axis 0 then 1, into an array of ``a``'s type, with
    the weights computed once instead of on every call (~0.2 ms a call, most of the cost on
    the strips of the fit)."""
    out = np.empty(a.shape, a.dtype)
    ndi.correlate1d(a, _gaussian_weights(sigmas[0], orders[0]), 0, out, "nearest", 0.0, 0)
    ndi.correlate1d(out, _gaussian_weights(sigmas[1], orders[1]), 1, out, "nearest", 0.0, 0)
    return out


_ALONG_RADIUS = 4  # the radius of the gradient's smoothing along the edge: sigma 1 px, truncate 4
_BAND_LINES = 96  # lines per rectangle of :func:`_edge_gradient_band`


def _edge_gradient(grey: np.ndarray, side: str, lo: int, hi: int, sigma_px: float,
                   first: int = 0, stop: int | None = None) -> np.ndarray:
    """The smoothed gradient across the edge in the strip ``[lo, hi)`` (along the normal)
    on the lines ``[first, stop)`` (all by default), as ``(lines, along)`` (row 0 = line
    ``first``), signed so that the step from resin into the block is positive.

    The smoothing along the edge (sigma 1 px, radius 4) reads 4 lines either side, so the
    values on lines at least 4 from ``first`` and ``stop`` (or at the image border) are the
    same bits as those of the whole strip: :func:`_edge_gradient_band` takes only the
    rectangles the sub-pixel peaks read, with that margin."""
    if side in ("top", "bottom"):
        strip = channel_mean(grey[lo:hi, first:stop])
        g = _gaussian_filter(strip, (sigma_px, 1.0), (1, 0))
        g = g.T  # (lines, along)
    else:
        strip = channel_mean(grey[first:stop, lo:hi])
        g = _gaussian_filter(strip, (1.0, sigma_px), (0, 1))
    if side in ("bottom", "right"):
        g = -g
    return g


def _edge_gradient_band(grey: np.ndarray, side: str, lo: int, hi: int, sigma_px: float, tt: np.ndarray,
                        centre: np.ndarray, half: int) -> np.ndarray:
    """The gradient of :func:`_edge_gradient` (strip ``[lo, hi)``) where
    :func:`_subpixel_edge_positions` reads it: on the lines ``tt`` (sorted), within ``half``
    of ``centre`` (strip coordinates), as ``(lines tt[0]..tt[-1], strip)`` with zeros
    elsewhere. Computed in runs of :data:`_BAND_LINES` lines, each on the rectangle its
    band needs plus the filters' radius (the band of a tilted edge moves across the strip),
    so the values read are the same bits as those of the whole strip, for ~half the pixels."""
    n_across = hi - lo
    r_across = int(4.0 * sigma_px + 0.5)  # the derivative's radius across the edge
    g = None
    for j0 in range(0, tt.size, _BAND_LINES):
        t0, t1 = int(tt[j0]), int(tt[min(j0 + _BAND_LINES, tt.size) - 1])
        c = centre[j0: j0 + _BAND_LINES]
        c_lo, c_hi = max(0, int(c.min()) - half), min(n_across - 1, int(c.max()) + half)
        r0, r1 = max(0, c_lo - r_across), min(n_across, c_hi + r_across + 1)
        first = max(0, t0 - _ALONG_RADIUS)
        part = _edge_gradient(grey, side, lo + r0, lo + r1, sigma_px, first, t1 + _ALONG_RADIUS + 1)
        if g is None:
            g = np.zeros((int(tt[-1] - tt[0]) + 1, n_across), part.dtype)
        g[t0 - tt[0]: t1 + 1 - tt[0], c_lo: c_hi + 1] = part[t0 - first: t1 + 1 - first, c_lo - r0: c_hi + 1 - r0]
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
    # (integer and NaN-free clips as np.minimum/np.maximum: the same values without np.clip's overhead)
    cols = np.minimum(np.maximum(centre[:, None] + offs[None, :], 0), g.shape[1] - 1)
    win = g[tt[:, None], cols]
    k = np.argmax(win, axis=1)
    good = (k > 0) & (k < win.shape[1] - 1)
    rows = np.arange(tt.size)
    kk = np.minimum(np.maximum(k, 1), win.shape[1] - 2)
    y0, y1, y2 = win[rows, kk - 1], win[rows, kk], win[rows, kk + 1]
    peak = y1
    positive = peak > 0
    good &= positive
    if good.sum() < 20:
        raise FiducialError(f"the {side} edge has no contrast")
    good &= peak > 0.35 * np.median(peak[good])
    with np.errstate(divide="ignore", invalid="ignore"):
        pos_log = (y0 > 0) & positive & (y2 > 0)
        l0, l1, l2 = np.log(np.where(pos_log, y0, 1)), np.log(np.where(pos_log, y1, 1)), np.log(np.where(pos_log, y2, 1))
        den_log = l0 - 2 * l1 + l2
        den_lin = y0 - 2 * y1 + y2
        d = np.where(pos_log & (den_log < 0), 0.5 * (l0 - l2) / den_log, 0.5 * (y0 - y2) / den_lin)
    d = np.minimum(np.maximum(np.nan_to_num(d), -0.5), 0.5)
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
            return aa, bb, inl  # the line of these inliers: fitted again, the same bits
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
    g = _edge_gradient_band(grey, side, lo, hi, sigma_px, tt, np.rint(pred).astype(int) - lo, half)
    pos, good = _subpixel_edge_positions(g, tt - tt[0], pred, lo, half, side)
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


def fit_fiducial_edges(image: np.ndarray, corner: str = RegisterParams.corner, *, factor: int = COARSE_FACTOR,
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
