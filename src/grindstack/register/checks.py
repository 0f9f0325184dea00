"""The registration's QC: the neighbour shifts and the jumps off the stack's smooth course,
the continuity breaks between registered neighbours, the slices that shrink the crop, and
the checks and their limits (:func:`registration_checks`, gated by :mod:`grindstack.qc`)."""

from __future__ import annotations

import numpy as np

from grindstack.qc import Check, check, share
from grindstack.register.intensity import _normalise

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
    return shift_of_spectra(shift_spectrum(prev_small), shift_spectrum(small), factor)


def shift_spectrum(small: np.ndarray) -> tuple[np.ndarray, bool, np.ndarray | None]:
    """What :func:`neighbour_shift_px` and the neighbour correlation need of one average-down,
    computed once per slice where a stack is walked: the normalised average-down, whether it
    is featureless (standard deviation below 1e-3), and its ``rfft2`` (None if featureless)."""
    a = _normalise(small)
    flat = bool(a.std() < 1e-3)
    return a, flat, None if flat else np.fft.rfft2(a)


def shift_of_spectra(prev: tuple, this: tuple, factor: int = SHIFT_FACTOR) -> np.ndarray:
    """:func:`neighbour_shift_px` from the two slices' :func:`shift_spectrum`."""
    (a, a_flat, fa), (_, b_flat, fb) = prev, this
    if a_flat or b_flat:
        return np.array([np.nan, np.nan])
    f = fa * np.conj(fb)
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
