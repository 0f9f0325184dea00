""":func:`match_faces`, the 2D face match of a part onto the reference in six steps (see *Face
match* in the package docstring): the face pair, the coarse angle peaks, their refinement
at medium and full resolution with the faces extrapolated to the split, and the chosen
candidate (:class:`FaceMatch`); the NCC of a placement (:func:`face_ncc`) and the seam's
cross-section figure (:func:`seam_cross_section`).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage as ndi
from skimage.filters import threshold_otsu

from grindstack.assemble.faces import (
    _depth_pair,
    _face_unnormalised,
    _normalised,
    face_image,
    rescale_to_pixel_size,
    warp_image,
)
from grindstack.assemble.matrices import match_parameters
from grindstack.assemble.ncc import _coarse_search, _ncc_objective, _refine
from grindstack.imaging import average_down
from grindstack.params import VolumeParams

_LOG = logging.getLogger("grindstack.assemble")
#: Coarse angle peaks below this fraction of the best are not refined.
CANDIDATE_FRACTION = 0.75
#: Angle peaks of the coarse search closer than this are the same peak.
PEAK_SEPARATION_DEG = 20.0
#: The coarse peaks are first refined on average-downs of about this many pixels (larger side).
MEDIUM_SIZE_PX = 200
#: Structure mask of a face image (where it shows the fossil): smoothed by this (px), ...
STRUCTURE_SMOOTH_PX = 2.0
#: ... above the mean by this many standard deviations, ...
STRUCTURE_THRESHOLD = 3.0
#: ... dilated by this (px).
STRUCTURE_DILATE_PX = 10
#: With fewer structure pixels than these (count, fraction of the face) the whole faces are matched.
STRUCTURE_MIN_PIXELS = 500
STRUCTURE_MIN_FRACTION = 0.005
#: Range of the extrapolation of both faces towards the split (slice spacings in front of
#: the first slices), fitted by the correlation: 0.5 is the plane midway between the two
#: first slices; the translucent ghosts of deeper slices add about their depth's mean.
EXTRAPOLATION_SLICES = (0.0, 2.0)
#: The faces are extrapolated only if their changes with depth correlate at least this much
#: (smoothed by DEPTH_CONSISTENCY_SIGMA_PX px; see _depth_consistency).
DEPTH_CONSISTENCY_MIN = 0.05
DEPTH_CONSISTENCY_SIGMA_PX = 3.0


# ============================================================================ 2D match


@dataclass
class FaceMatch:
    """Result of :func:`match_faces`.

    ``matrix_px`` maps a pixel ``(x, y, 1)`` of the part's (moving) first registered slice
    to the reference's first registered slice (mirror included); ``angle_deg``,
    ``dx_px``, ``dy_px`` per the module docstring; ``ncc`` at the optimum (full
    resolution), ``coarse_ncc`` and ``second_peak_ratio`` of the coarse angle search,
    ``coarse_factor`` its average-down, ``candidates`` the refined peaks
    ``(angle_deg, ncc)``; ``extrapolation_slices`` the ``e`` of the full-resolution match
    (0: the first slices as they are), ``depth_consistency`` how alike the two faces change
    with depth (:func:`_depth_consistency`; NaN without the next slices), ``refine_ncc``
    the correlation the full-resolution match maximised, over ``refine_pixels`` pixels.
    """

    matrix_px: np.ndarray
    angle_deg: float
    dx_px: float
    dy_px: float
    mirror: str
    ncc: float
    coarse_ncc: float
    second_peak_ratio: float
    coarse_factor: int
    scale: float
    candidates: list
    extrapolation_slices: float = 0.0
    depth_consistency: float = float("nan")
    refine_ncc: float = float("nan")
    refine_pixels: int = 0

    def to_json(self) -> dict:
        d = asdict(self)
        d["matrix_px"] = np.asarray(self.matrix_px).tolist()
        return d


def _structure_mask(img: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Where a face image shows the fossil: smoothed by :data:`STRUCTURE_SMOOTH_PX`, above
    :data:`STRUCTURE_THRESHOLD` standard deviations, dilated by :data:`STRUCTURE_DILATE_PX`."""
    s = ndi.gaussian_filter(img, STRUCTURE_SMOOTH_PX)
    if not mask.any():
        return mask.copy()
    v = s[mask]
    hot = (s > v.mean() + STRUCTURE_THRESHOLD * v.std()) & mask
    return ndi.binary_dilation(hot, iterations=STRUCTURE_DILATE_PX) & mask


def _downscale(img: np.ndarray, f: int) -> np.ndarray:
    """Block mean by ``f`` (partial edge blocks dropped), as float32."""
    return average_down(np.asarray(img, np.float32), f).astype(np.float32)


def _coarse_to_full(f: int) -> np.ndarray:
    """3x3: coarse pixel (average-down by f) -> full-resolution pixel (block centre)."""
    return np.array([[f, 0, (f - 1) / 2.0], [0, f, (f - 1) / 2.0], [0, 0, 1.0]])


@dataclass(frozen=True)
class _FacePair:
    """The two first-slice face images as :func:`match_faces` matches them.

    ``reference``, ``reference_mask``: the reference's :func:`face_image` and valid
    pixels; ``part``, ``part_mask``: the part's, resampled to the reference's pixel size
    and mirrored (columns reversed), with ``part_filtered`` its cubic-spline
    coefficients; ``part_to_matched`` (3x3) maps a part pixel ``(x, y, 1)`` to that
    mirrored, resampled image; ``scale`` is the part's pixel size over the reference's.
    The unnormalised faces, the part's background sigma (px), the pixel sizes (µm) and
    the channel are kept for the next slices (:func:`_depth_faces`)."""

    reference: np.ndarray
    reference_mask: np.ndarray
    part: np.ndarray
    part_mask: np.ndarray
    part_filtered: np.ndarray
    part_to_matched: np.ndarray
    scale: float
    reference_unnormalised: tuple[np.ndarray, np.ndarray]
    part_unnormalised: tuple[np.ndarray, np.ndarray]
    background_sigma_px: float
    reference_pixel_size_um: float
    part_pixel_size_um: float
    channel: object


def _column_mirror(width_px: int) -> np.ndarray:
    """3x3: pixel ``(x, y, 1)`` of an image ``width_px`` wide -> the same pixel of the
    image with its columns reversed (``x -> width_px - 1 - x``)."""
    return np.array([[-1.0, 0, width_px - 1], [0, 1, 0], [0, 0, 1]])


def _face_pair(reference_rgb, part_rgb, reference_pixel_size_um, part_pixel_size_um, channel) -> _FacePair:
    """The :class:`_FacePair` of two first registered slices (step 1 of :func:`match_faces`)."""
    ref_u = _face_unnormalised(reference_rgb, channel, 1.0, None)
    fix, fix_mask = _normalised(*ref_u)
    grey_part = np.asarray(part_rgb)
    scale = float(part_pixel_size_um) / float(reference_pixel_size_um)
    resampled, s_mat = rescale_to_pixel_size(grey_part, part_pixel_size_um, reference_pixel_size_um)
    if resampled.dtype != grey_part.dtype:
        resampled = resampled.astype(grey_part.dtype)
    bg_sigma = 0.08 * max(fix.shape)
    part_u = _face_unnormalised(resampled, channel, 1.0, bg_sigma)
    mov, mov_mask = _normalised(*part_u)
    mov, mov_mask = mov[:, ::-1].copy(), mov_mask[:, ::-1].copy()
    return _FacePair(
        reference=fix, reference_mask=fix_mask, part=mov, part_mask=mov_mask,
        part_filtered=ndi.spline_filter(mov.astype(np.float64), order=3),
        part_to_matched=_column_mirror(mov.shape[1]) @ s_mat, scale=scale, reference_unnormalised=ref_u,
        part_unnormalised=part_u, background_sigma_px=bg_sigma, reference_pixel_size_um=reference_pixel_size_um,
        part_pixel_size_um=part_pixel_size_um, channel=channel)


@dataclass(frozen=True)
class _DepthFaces:
    """Both faces with their change with depth (:func:`face_depth_images`), for the
    extrapolation to the split (step 4 of :func:`match_faces`).

    Per face (the part's resampled and mirrored as in :class:`_FacePair`): the face image,
    its depth change (next slice minus first, same scale) and the pixels valid in both
    slices; where each first slice shows the fossil (:func:`_structure_mask`), and the
    fewest pixels a match over the fossil needs (else the whole faces are used)."""

    reference_face: np.ndarray
    reference_depth_change: np.ndarray
    reference_mask: np.ndarray
    part_face: np.ndarray
    part_depth_change: np.ndarray
    part_mask: np.ndarray
    reference_structure: np.ndarray
    part_structure: np.ndarray
    min_structure_pixels: float


def _depth_faces(pair: _FacePair, reference_rgb, part_rgb, reference_next_rgb, part_next_rgb,
                 log) -> _DepthFaces | None:
    """The :class:`_DepthFaces` of the two first slices and their next ones; None without
    both next slices, or (a warning) if they differ in size from the first ones."""
    if reference_next_rgb is None or part_next_rgb is None:
        return None
    ref_next, part_next = np.asarray(reference_next_rgb), np.asarray(part_next_rgb)
    ref_shape, part_shape = np.asarray(reference_rgb).shape, np.asarray(part_rgb).shape
    if ref_next.shape != ref_shape or part_next.shape != part_shape:
        log.warning("face match: the next slices differ in size from the first ones (%s, %s vs %s, %s); "
                    "matching the first slices as they are", ref_next.shape, part_next.shape, ref_shape, part_shape)
        return None
    ref_face, ref_change, ref_mask = _depth_pair(pair.reference_unnormalised,
                                                 _face_unnormalised(ref_next, pair.channel, 1.0, None))
    nxt, _ = rescale_to_pixel_size(part_next, pair.part_pixel_size_um, pair.reference_pixel_size_um)
    part_next_u = _face_unnormalised(nxt.astype(part_next.dtype), pair.channel, 1.0, pair.background_sigma_px)
    part_face, part_change, part_mask = _depth_pair(pair.part_unnormalised, part_next_u)
    return _DepthFaces(
        reference_face=ref_face, reference_depth_change=ref_change, reference_mask=ref_mask,
        part_face=part_face[:, ::-1].copy(), part_depth_change=part_change[:, ::-1].copy(),
        part_mask=part_mask[:, ::-1].copy(),
        reference_structure=_structure_mask(pair.reference, pair.reference_mask),
        part_structure=_structure_mask(pair.part, pair.part_mask),
        min_structure_pixels=max(STRUCTURE_MIN_PIXELS, STRUCTURE_MIN_FRACTION * float(ref_mask.sum())))


def _average_down_factor(shape_px: tuple[int, ...], size_px: float) -> int:
    """The average-down factor (>= 1) that brings the largest of the sizes ``shape_px``
    (the sides of both images) to about ``size_px``."""
    return max(1, int(round(max(shape_px) / float(size_px))))


def _averaged_down(image: np.ndarray, mask: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """A face image and its mask averaged down by ``factor``; a coarse pixel is valid only
    if all its full-resolution pixels are."""
    return _downscale(image, factor), _downscale(mask, factor) > 0.999


def _angle_peaks(angles_deg: np.ndarray, scores: np.ndarray, n_peaks: int) -> list[int]:
    """Indices of the local maxima of a circular angle search, best first, each at least
    :data:`PEAK_SEPARATION_DEG` from the better ones, at most ``n_peaks``."""
    is_max = (scores >= np.roll(scores, 1)) & (scores >= np.roll(scores, -1))
    order = [i for i in np.argsort(scores)[::-1] if is_max[i]]
    peaks = []
    for i in order:
        d = [abs((angles_deg[i] - angles_deg[j] + 180) % 360 - 180) for j in peaks]
        if all(x >= PEAK_SEPARATION_DEG for x in d):
            peaks.append(int(i))
        if len(peaks) >= n_peaks:
            break
    return peaks


def _second_peak_ratio(scores: np.ndarray, peaks: list[int]) -> tuple[float, float]:
    """``(best, ratio)``: the best peak's score and the second peak's over it (0 without a
    second peak; 1, ambiguous, if the best is not positive)."""
    best = float(scores[peaks[0]])
    second = float(scores[peaks[1]]) if len(peaks) > 1 else 0.0
    return best, (second / best if best > 0 else 1.0)


def _medium_images(pair: _FacePair) -> tuple[int, tuple]:
    """``(factor, (reference, reference_mask, part, part_mask))``: the faces averaged down
    to about :data:`MEDIUM_SIZE_PX` (as they are if that is no reduction)."""
    factor = _average_down_factor(pair.reference.shape + pair.part.shape, MEDIUM_SIZE_PX)
    if factor > 1:
        return factor, (*_averaged_down(pair.reference, pair.reference_mask, factor),
                        *_averaged_down(pair.part, pair.part_mask, factor))
    return factor, (pair.reference, pair.reference_mask, pair.part, pair.part_mask)


def _match_pixels(depth: _DepthFaces, t_full: np.ndarray) -> np.ndarray:
    """The reference pixels the extrapolated faces are matched over: where either face
    shows the fossil (the part's placed by ``t_full``, moving -> reference pixels) and both
    slices of the reference are valid; all of those if the fossil covers too few."""
    placed = warp_image(depth.part_structure.astype(np.float32), np.linalg.inv(t_full),
                        depth.reference_face.shape, order=1) > 0.5
    sel = (depth.reference_structure | placed) & depth.reference_mask
    if sel.sum() < depth.min_structure_pixels:
        sel = depth.reference_mask
    return sel


def _extrapolated_match(depth: _DepthFaces, t_full: np.ndarray, extrapolation_slices, angle_deg: float, log):
    """Step 4 of :func:`match_faces` for one candidate: the faces extrapolated to the
    split (the same ``e`` for both, fitted in ``extrapolation_slices`` with the angle and
    shift) matched over the fossil from ``t_full``. The first slices lie one slice spacing
    apart across the split, with translucent ghosts of deeper slices on opposite sides;
    the fossil's change with depth biases a match of the first slices as they are.

    Returns ``(t, refine_ncc, e, pixels, consistency)``; ``t`` is None (not extrapolated)
    if the two faces do not change alike with depth (:func:`_depth_consistency` below
    :data:`DEPTH_CONSISTENCY_MIN`)."""
    sel = _match_pixels(depth, t_full)
    t_x, ncc_x, e_x = _refine(depth.reference_face, sel, depth.part_face, depth.part_mask, t_full,
                              fix_depth=depth.reference_depth_change, mov_depth=depth.part_depth_change,
                              extrapolation=extrapolation_slices, step=(0.1, 0.5), xatol=0.005)
    consistency = _depth_consistency(depth.reference_depth_change, depth.part_depth_change, depth.part_mask, sel, t_x)
    if consistency >= DEPTH_CONSISTENCY_MIN:
        return t_x, ncc_x, e_x, int(sel.sum()), consistency
    log.info("face match candidate %.1f deg: the two faces do not change alike with depth "
             "(consistency %.3f < %.2f), so they are not extrapolated to the split; the first "
             "slices are matched as they are", angle_deg, consistency, DEPTH_CONSISTENCY_MIN)
    return None, ncc_x, 0.0, 0, consistency


def _match_candidate(pair: _FacePair, depth: _DepthFaces | None, medium, t_coarse: np.ndarray, *, angle_deg: float,
                     coarse_ncc: float, extrapolation_slices, log) -> dict:
    """One coarse angle peak refined (steps 3 to 5 of :func:`match_faces`): on the medium
    images, then at full resolution (extrapolated, or the first slices as they are).
    ``t_coarse``: the coarse match at full resolution (3x3, moving -> reference pixels)."""
    factor, images = medium
    dm = _coarse_to_full(factor)
    t_med, ncc_med, _ = _refine(*images, np.linalg.inv(dm) @ t_coarse @ dm, xatol=0.02, fatol=1e-6)
    t_full = dm @ t_med @ np.linalg.inv(dm)
    t, e, consistency, n_px = None, 0.0, float("nan"), int(pair.reference_mask.sum())
    if depth is not None:
        t, ncc_x, e_x, n_x, consistency = _extrapolated_match(depth, t_full, extrapolation_slices, angle_deg, log)
        if t is not None:
            e, n_px = e_x, n_x
    if t is None:
        t, ncc_x, _ = _refine(pair.reference, pair.reference_mask, pair.part, pair.part_mask, t_full,
                              step=(0.1, 0.5), xatol=0.005)
        ncc = ncc_x
    else:
        ncc = -_ncc_objective(pair.reference, pair.reference_mask, pair.part_filtered, pair.part_mask, 3,
                              general=t)(None)
    log.debug("face match candidate %.1f deg (coarse NCC %.3f): medium NCC %.4f; refined NCC %.4f over "
              "%d px, faces extrapolated %.2f slices (depth consistency %.3f); face NCC %.4f", angle_deg,
              coarse_ncc, ncc_med, ncc_x, n_px, e, consistency, ncc)
    return {"t": t, "ncc": float(ncc), "coarse_angle_deg": float(angle_deg), "extrapolation_slices": e,
            "depth_consistency": consistency, "refine_ncc": float(ncc_x), "refine_pixels": n_px}


def _face_match_result(cands: list[dict], pair: _FacePair, coarse_ncc: float, ratio: float,
                       coarse_factor: int) -> FaceMatch:
    """The :class:`FaceMatch` of the candidate with the best face NCC (step 6 of
    :func:`match_faces`), in the part's own first-slice pixels."""
    best = max(cands, key=lambda c: c["ncc"])
    pre, scale = pair.part_to_matched, pair.scale
    matrix = best["t"] @ pre
    par = match_parameters(matrix, scale)
    return FaceMatch(
        matrix_px=matrix, angle_deg=par["angle_deg"], dx_px=par["dx_px"], dy_px=par["dy_px"], mirror="x",
        ncc=best["ncc"], coarse_ncc=coarse_ncc, second_peak_ratio=float(ratio), coarse_factor=coarse_factor,
        scale=scale,
        candidates=[{"coarse_angle_deg": c["coarse_angle_deg"],
                     "angle_deg": match_parameters(c["t"] @ pre, scale)["angle_deg"],
                     **{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                        for k, v in c.items() if k not in ("t", "coarse_angle_deg")}} for c in cands],
        extrapolation_slices=best["extrapolation_slices"], depth_consistency=best["depth_consistency"],
        refine_ncc=best["refine_ncc"], refine_pixels=best["refine_pixels"],
    )


def match_faces(
    reference_rgb: np.ndarray, part_rgb: np.ndarray, *, reference_pixel_size_um: float, part_pixel_size_um: float,
    channel=VolumeParams.channel, coarse_size_px: int = 100, coarse_step_deg: float = 2.0, overlap_ratio: float = 0.3,
    n_candidates: int = 3, reference_next_rgb: np.ndarray | None = None, part_next_rgb: np.ndarray | None = None,
    extrapolation_slices: tuple[float, float] = EXTRAPOLATION_SLICES, log=None,
) -> FaceMatch:
    """Register the mirrored first slice of a part (e.g. the counterpart) onto the
    reference's first slice: rigid 2D over the full circle (the steps: *Face match* in
    the module docstring).

    Parameters
    ----------
    reference_rgb, part_rgb : ndarray (h, w, 3)
        First registered slices (any sizes).
    reference_pixel_size_um, part_pixel_size_um : float
        Their pixel sizes (µm).
    channel : str or sequence of 3 floats
        The grey channel of the face images (:func:`grindstack.imaging.to_grey`).
    coarse_size_px : int
        Larger side (px) of the average-downs of the coarse search.
    coarse_step_deg : float
        Angle step (degrees) of the coarse search over the full circle.
    overlap_ratio : float
        Least overlap of the two images (fraction) for a coarse shift.
    n_candidates : int
        How many coarse angle peaks are refined.
    reference_next_rgb, part_next_rgb : ndarray (h, w, 3), optional
        The next registered slice of each (one slice spacing further from the split, the
        size of the first). Both or neither.
    extrapolation_slices : (float, float)
        Range of the extrapolation of both faces towards the split (slice spacings).
    log : logging.Logger, optional

    Returns
    -------
    FaceMatch
    """
    log = log or _LOG
    pair = _face_pair(reference_rgb, part_rgb, reference_pixel_size_um, part_pixel_size_um, channel)
    depth = _depth_faces(pair, reference_rgb, part_rgb, reference_next_rgb, part_next_rgb, log)
    f = _average_down_factor(pair.reference.shape + pair.part.shape, coarse_size_px)
    coarse = (*_averaged_down(pair.reference, pair.reference_mask, f), *_averaged_down(pair.part, pair.part_mask, f))
    t0 = time.perf_counter()
    angles, scores, mats = _coarse_search(*coarse, coarse_step_deg, overlap_ratio)
    t1 = time.perf_counter()
    peaks = _angle_peaks(angles, scores, max(2, n_candidates))
    best_coarse, ratio = _second_peak_ratio(scores, peaks)
    d, medium = _coarse_to_full(f), _medium_images(pair)
    cands = [_match_candidate(pair, depth, medium, d @ mats[i] @ np.linalg.inv(d), angle_deg=angles[i],
                              coarse_ncc=scores[i], extrapolation_slices=extrapolation_slices, log=log)
             for i in peaks[:n_candidates] if not scores[i] < CANDIDATE_FRACTION * best_coarse]
    result = _face_match_result(cands, pair, best_coarse, ratio, f)
    log.debug("face match: coarse search %.2f s, refinement %.2f s", t1 - t0, time.perf_counter() - t1)
    return result


def _depth_consistency(fix_depth, mov_depth, mov_mask, sel, t) -> float:
    """Correlation of the two faces' changes with depth under the match ``t`` (moving ->
    fixed pixels), both smoothed by :data:`DEPTH_CONSISTENCY_SIGMA_PX`, over ``sel``.

    Across a split the two faces change in opposite directions (the fossil seen one slice
    deeper on either side), so the part's change, placed, should correlate with minus the
    reference's: positive where the linear extrapolation to the split holds; changes of one
    face alone (a reduction halo appearing in the next slice, say) bring it down."""
    inv = np.linalg.inv(t)
    s = DEPTH_CONSISTENCY_SIGMA_PX
    a = ndi.gaussian_filter(fix_depth.astype(np.float64), s)
    b = warp_image(ndi.gaussian_filter(mov_depth.astype(np.float64), s), inv, fix_depth.shape, order=1)
    ok = sel & (warp_image(mov_mask.astype(np.float32), inv, fix_depth.shape, order=1) > 0.999)
    if ok.sum() < 50:
        return float("nan")
    x = a[ok] - a[ok].mean()
    y = b[ok] - b[ok].mean()
    return -float(x @ y / (math.sqrt(float(x @ x) * float(y @ y)) + 1e-12))


def face_ncc(reference_rgb: np.ndarray, part_rgb: np.ndarray, matrix_px: np.ndarray, *,
             reference_pixel_size_um: float, part_pixel_size_um: float, channel=VolumeParams.channel) -> float:
    """Normalised cross-correlation of the two :func:`face_image` under a given 2D match.

    Parameters
    ----------
    reference_rgb, part_rgb : ndarray (h, w, 3)
        The first registered slices.
    matrix_px : ndarray (3, 3)
        Part first-slice pixel -> reference pixel, mirror included.
    reference_pixel_size_um, part_pixel_size_um : float
        Their pixel sizes (µm).
    channel : str or sequence of 3 floats
        The grey channel (:func:`grindstack.imaging.to_grey`).
    """
    fix, fix_mask = face_image(reference_rgb, channel=channel)
    resampled, s_mat = rescale_to_pixel_size(np.asarray(part_rgb), part_pixel_size_um, reference_pixel_size_um)
    mov, mov_mask = face_image(resampled.astype(np.asarray(part_rgb).dtype), channel=channel,
                               background_sigma_px=0.08 * max(fix.shape))
    t = np.asarray(matrix_px, float) @ np.linalg.inv(s_mat)  # resampled pixel -> reference pixel
    movf = ndi.spline_filter(mov.astype(np.float64), order=3)
    return -_ncc_objective(fix, fix_mask, movf, mov_mask, 3, general=t)(None)


def place_face(reference_rgb: np.ndarray, part_rgb: np.ndarray, matrix_px: np.ndarray,
               reference_pixel_size_um: float, part_pixel_size_um: float) -> np.ndarray:
    """The part's first slice (all channels) resampled into the reference's first-slice
    pixels by the 2D match (for overlays and the seam cross-section); NaN outside it.

    Parameters
    ----------
    reference_rgb, part_rgb : ndarray (h, w, 3)
        The first registered slices (the reference's gives the output size).
    matrix_px : ndarray (3, 3)
        Part first-slice pixel -> reference pixel, mirror included.
    reference_pixel_size_um, part_pixel_size_um : float
        Their pixel sizes (µm; the match already holds their ratio).
    """
    a = np.asarray(part_rgb, np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    inv = np.linalg.inv(np.asarray(matrix_px, float))
    out = np.stack([warp_image(a[:, :, c], inv, reference_rgb.shape[:2], order=1, cval=np.nan)
                    for c in range(a.shape[2])], axis=2)
    return out


def seam_cross_section(reference_rgb: np.ndarray, part_rgb: np.ndarray, matrix_px: np.ndarray, *,
                       reference_pixel_size_um: float, part_pixel_size_um: float, channel=VolumeParams.channel) -> dict:
    """Compare the fossil cross-sections of the two split faces after the 2D match.

    Each face is thresholded (Otsu on the background-flattened, inverted grey of
    :func:`face_image`, computed on the reference's pixels and the placed part's), over
    the pixels both faces cover. Returns ``xor_mm2`` (area that is fossil on one face
    only), ``union_mm2`` and ``xor_fraction`` (xor / union).

    Parameters
    ----------
    reference_rgb, part_rgb : ndarray (h, w, 3)
        The first registered slices.
    matrix_px : ndarray (3, 3)
        Part first-slice pixel -> reference pixel, mirror included.
    reference_pixel_size_um, part_pixel_size_um : float
        Their pixel sizes (µm; the areas are in the reference's pixels).
    channel : str or sequence of 3 floats
        The grey channel (:func:`grindstack.imaging.to_grey`).
    """
    placed = place_face(reference_rgb, part_rgb, matrix_px, reference_pixel_size_um, part_pixel_size_um)
    valid = np.all(np.isfinite(placed), axis=2)
    placed = np.nan_to_num(placed)
    top = float(np.iinfo(np.asarray(part_rgb).dtype).max) if np.asarray(part_rgb).dtype.kind in "ui" else 1.0
    placed_u = np.clip(np.rint(placed), 0, top).astype(np.asarray(part_rgb).dtype)
    fr, mr = face_image(reference_rgb, channel=channel)
    fp, mp = face_image(placed_u, channel=channel, background_sigma_px=0.08 * max(fr.shape))
    both = mr & mp & valid
    if both.sum() < 100:
        return {"xor_mm2": float("nan"), "union_mm2": float("nan"), "xor_fraction": float("nan")}
    a = fr > threshold_otsu(fr[both])
    b = fp > threshold_otsu(fp[both])
    px2 = (reference_pixel_size_um / 1000.0) ** 2
    xor = float(((a ^ b) & both).sum() * px2)
    union = float(((a | b) & both).sum() * px2)
    return {"xor_mm2": xor, "union_mm2": union, "xor_fraction": xor / union if union else float("nan")}
