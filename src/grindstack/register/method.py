"""``register.method: auto``: a grey stack is not registered (``none``); photographs get the
fiducial method only when a sample of slices shows a consistent fiducial corner
(:func:`choose_method`), else intensity."""

from __future__ import annotations

import math

import numpy as np

from grindstack.geometry import Rigid
from grindstack.imaging import is_grey
from grindstack.io import InputError, SliceFile, read_slice
from grindstack.params import RegisterParams
from grindstack.register.crop import auto_crop, footprint_in_datum
from grindstack.register.fiducial import FiducialError, FiducialFit, fit_fiducial_edges, rigid_from_fiducials
from grindstack.register.helpers import COARSE_FACTOR, block_mask, image_centre

AUTO_SAMPLE = 7  # method auto: slices (datum included) whose fiducial fits are compared

# limits of the automatic method choice (fiducial only where a consistent corner is seen)
AUTO_CORNER_SPREAD = 0.12  # corner position across the sample: at most this share of the photo diagonal...
AUTO_CORNER_SPREAD_MIN_PX = 60.0  # ... or this many px, whichever is larger (photos move between slices)
AUTO_EDGE_LENGTH_RATIO = 0.65  # each edge's inlier length at least this share of the datum's
AUTO_CROP_BLOCK_SHARE = 0.5  # the crop of the sample keeps at least this share of the datum's block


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


def choose_method(slices: list[SliceFile], datum: int = RegisterParams.datum, corner: str = RegisterParams.corner, *,
                  max_angle_deg: float = RegisterParams.max_angle_deg, crop_margin_px: int = RegisterParams.crop_margin_px,
                  sample: int = AUTO_SAMPLE) -> tuple[str, dict]:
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
    method, figures, _ = choose_method_and_fit(slices, datum, corner, max_angle_deg=max_angle_deg,
                                               crop_margin_px=crop_margin_px, sample=sample)
    return method, figures


def choose_method_and_fit(slices: list[SliceFile], datum: int, corner: str, *, max_angle_deg: float,
                          crop_margin_px: int, sample: int = AUTO_SAMPLE, datum_img: np.ndarray | None = None,
                          ) -> tuple[str, dict, FiducialFit | None]:
    """:func:`choose_method`, with the datum's fiducial fit it made (None where the method
    is not fiducial), so that the registration's first phase does not fit the datum photo a
    second time; ``datum_img``: the datum photo where the caller has read it already."""
    n = len(slices)
    idx = sample_indices(n, datum, sample)
    figures: dict = {"sample": [slices[i].name for i in idx]}
    dimg = read_slice(slices[datum]) if datum_img is None else datum_img
    if is_grey(dimg, read_slice(slices[n // 2])):
        figures["reason"] = ("a grey stack (CT or other tomography: already aligned), not registered; set "
                             "register_method: intensity in the sheet for grey serial sections that need it")
        return "none", figures, None
    dmask = block_mask(dimg, COARSE_FACTOR)
    try:
        dfit = fit_fiducial_edges(dimg, corner, mask=dmask)
    except FiducialError as e:
        figures["reason"] = f"no fiducial corner on the datum photo {slices[datum].name} ({e})"
        return "intensity", figures, None
    method = _judge_fiducial_sample(slices, idx, datum, dimg, dmask, dfit, max_angle_deg, crop_margin_px, figures)
    return method, figures, dfit if method == "fiducial" else None
