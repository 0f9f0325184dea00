"""The common crop box, in datum-photo pixels ``[x0, y0, x1, y1)``: the coarse footprints of
the registered photos in the datum frame, the largest rectangle inside their intersection
(cut to the block side of the datum's fiducial edges), an explicit ``register.crop`` parsed
and checked against every photo, and the automatic box shrunk until it reads inside them all."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage as ndi

from grindstack.geometry import Rigid, warp_matrix_for_output
from grindstack.io import InputError
from grindstack.register.fiducial import FiducialFit, _sides_of


def largest_rectangle(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Largest axis-aligned rectangle of True pixels: ``(x0, y0, x1, y1)`` exclusive
    ends; ``(0, 0, 0, 0)`` for an empty mask (histogram-stack algorithm). The column heights
    are updated with numpy a row at a time and scanned as a Python list (indexing a numpy
    array element by element took ~7x longer: 0.1 s for a 200x250 mask)."""
    h, w = mask.shape
    column = np.zeros(w, np.int64)
    best_area, best = 0, (0, 0, 0, 0)
    for y in range(h):
        column = np.where(mask[y], column + 1, 0)
        heights = column.tolist()
        heights.append(0)
        stack: list[int] = []
        for x, hx in enumerate(heights):
            while stack and heights[stack[-1]] >= hx:
                hh = heights[stack.pop()]
                left = stack[-1] + 1 if stack else 0
                area = hh * (x - left)
                if area > best_area:
                    best_area, best = area, (left, y - hh + 1, x, y + 1)
            stack.append(x)
    return best


def footprint_in_datum(mask_coarse: np.ndarray, transform: Rigid, factor: int, out_shape) -> np.ndarray:
    """Warp a coarse mask of photo ``i`` into the datum frame (coarse grid of
    ``out_shape``), nearest neighbour, False outside the photo.

    The same pixels as ``ndi.affine_transform(mask_coarse.astype(np.uint8), m_rc,
    offset=off, output_shape=out_shape, order=0, cval=0) > 0`` (the coarse map below), as
    whole-array numpy operations (~1.2 ms against ~0.2 ms a 200x250 mask, once per slice in
    the plan): scipy's coordinates, ``(off + row m00) + col m01`` in that order, read
    the input where they lie in ``[0, n - 1]`` (mode ``constant``), at ``floor(c + 0.5)``
    (order 0); ``tests/test_register.py`` compares both on random masks and transforms.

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
    m_rc, off = _coarse_map(transform, factor)
    h, w = (int(v) for v in out_shape)
    if mask_coarse.size == 0:
        return np.zeros((h, w), bool)  # nothing to read: all outside
    r = np.arange(h, dtype=float)[:, None]
    c = np.arange(w, dtype=float)[None, :]
    rows = (off[0] + r * m_rc[0, 0]) + c * m_rc[0, 1]  # scipy's order: the offset, then row, column
    cols = (off[1] + r * m_rc[1, 0]) + c * m_rc[1, 1]
    hi_r, hi_c = mask_coarse.shape[0] - 1, mask_coarse.shape[1] - 1
    inside = rows >= 0
    inside &= rows <= hi_r
    inside &= cols >= 0
    inside &= cols <= hi_c
    rows += 0.5  # floor(c + 0.5) is the truncation where c >= 0, the only values read
    cols += 0.5
    flat = rows.astype(np.intp)
    np.clip(flat, 0, hi_r, out=flat)
    ci = cols.astype(np.intp)
    np.clip(ci, 0, hi_c, out=ci)
    flat *= mask_coarse.shape[1]
    flat += ci
    out = np.asarray(mask_coarse, bool).ravel().take(flat)
    out &= inside
    return out


def _coarse_map(transform: Rigid, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """The map of the coarse datum grid (row, column) to the photo's coarse grid, as
    ``ndi.affine_transform``'s ``(matrix, offset)``."""
    m = warp_matrix_for_output(transform)  # datum (x, y) -> photo (x, y), full-res
    # coarse datum j -> full p = (j + 0.5) f - 0.5 -> photo q = M p -> coarse (q + 0.5)/f - 0.5
    s = np.diag([factor, factor, 1.0])
    s[:2, 2] = 0.5 * factor - 0.5
    sinv = np.linalg.inv(s)
    mc = sinv @ m @ s
    m_rc = np.array([[mc[1, 1], mc[1, 0]], [mc[0, 1], mc[0, 0]]])
    off = np.array([mc[1, 2], mc[0, 2]])
    return m_rc, off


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
