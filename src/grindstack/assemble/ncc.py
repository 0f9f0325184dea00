"""The correlation search of the 2D face match: the coarse masked-NCC search over angles
and shifts (:func:`_coarse_search`) and the refinement of a candidate by maximising the
NCC (Nelder-Mead over angle, shift and, with the next slices, the extrapolation towards
the split; :func:`_refine`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi
from scipy.optimize import minimize
from skimage.registration._masked_phase_cross_correlation import cross_correlate_masked

from grindstack.assemble.faces import warp_image
from grindstack.assemble.matrices import _affine, _rot2

# ----------------------------------------------------------------------------- 2D match: NCC search and refinement


def _masked_ncc_map(mov, mov_mask, fix, fix_mask, overlap_ratio):
    return cross_correlate_masked(mov, fix, mov_mask, fix_mask, mode="full", axes=(0, 1),
                                  overlap_ratio=overlap_ratio)


def _coarse_search(fix, fix_mask, mov, mov_mask, step_deg, overlap_ratio):
    """Full-circle search on coarse images: for each angle the best masked-NCC shift.
    Returns ``angles, scores, transforms`` (3x3, moving coarse px -> fixed coarse px)."""
    h, w = mov.shape
    big = int(math.ceil(math.hypot(h, w))) + 2
    c_l = np.array([(big - 1) / 2.0, (big - 1) / 2.0])
    c_m = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    angles = np.arange(0.0, 360.0, step_deg)
    scores, mats = [], []
    for ang in angles:
        # rotated canvas: u = R(ang) (q - c_m) + c_l  <=>  q = R(-ang) (u - c_l) + c_m
        rinv = _rot2(-ang)
        a_inv = _affine(rinv, c_m - rinv @ c_l)
        rot = warp_image(mov, a_inv, (big, big), order=1)
        rmask = warp_image(mov_mask.astype(np.float32), a_inv, (big, big), order=1) > 0.999
        xc = _masked_ncc_map(rot, rmask, fix, fix_mask, overlap_ratio)
        k = int(np.nanargmax(xc))
        iy, ix = np.unravel_index(k, xc.shape)
        shift = np.array(fix.shape) - 1 - np.array([iy, ix])  # fix(p) ~ rot(p - shift), (dy, dx)
        r = _rot2(ang)
        mats.append(_affine(r, c_l - r @ c_m + shift[::-1]))
        scores.append(float(xc.flat[k]))
    return angles, np.asarray(scores), mats


def _ncc_objective(fix, fix_mask, mov_filtered, mov_mask, order, general=None):
    """Negative NCC of ``fix`` and the moving image sampled at ``T^-1(p)``, as a function
    of ``(angle_deg, tx, ty)`` of ``T(q) = R q + t`` (or of nothing, for a fixed 3x3
    ``general`` moving -> fixed matrix)."""
    h, w = fix.shape
    yy, xx = np.nonzero(fix_mask)
    pts = np.stack([xx, yy]).astype(np.float64)
    fv = fix[yy, xx].astype(np.float64)
    mh, mw = mov_filtered.shape

    def value(params):
        if general is not None:
            inv = np.linalg.inv(general)
            q = inv[:2, :2] @ pts + inv[:2, 2:3]
        else:
            ang, tx, ty = params
            q = _rot2(-ang) @ (pts - np.array([[tx], [ty]]))
        inside = (q[0] >= 0) & (q[0] <= mw - 1) & (q[1] >= 0) & (q[1] <= mh - 1)
        if inside.sum() < 50:
            return 1.0
        qi = q[:, inside]
        mv = ndi.map_coordinates(mov_filtered, [qi[1], qi[0]], order=order, prefilter=False)
        mm = ndi.map_coordinates(mov_mask.astype(np.float32), [qi[1], qi[0]], order=1) > 0.999
        if mm.sum() < 50:
            return 1.0
        a, b = fv[inside][mm], mv[mm]
        a = a - a.mean()
        b = b - b.mean()
        return -float(a @ b / (math.sqrt(float(a @ a) * float(b @ b)) + 1e-12))

    return value


#: The angle of :func:`_refine` is searched in hundredths of a degree (~ a tenth of a pixel at 500 px).
_ANGLE_UNITS_PER_DEG = 100.0


@dataclass(frozen=True)
class _RefineProblem:
    """What :func:`_refine` maximises the NCC over: the fixed pixels ``pts`` (``(2, n)``,
    x and y) with their ``centroid`` and values ``fixed`` (and depth changes
    ``fixed_depth``), the moving image ``moving`` and its depth change ``moving_depth``
    (spline-prefiltered to ``order``), the moving mask ``moving_mask`` (float32), the
    extrapolations tried (``extrapolations``, slice spacings, with their ``powers``
    ``1, e, e²``) and the start ``t0`` (3x3, moving -> fixed pixels)."""

    pts: np.ndarray
    centroid: np.ndarray
    fixed: np.ndarray
    fixed_depth: np.ndarray | None
    moving: np.ndarray
    moving_depth: np.ndarray | None
    moving_mask: np.ndarray
    order: int
    extrapolations: np.ndarray
    powers: np.ndarray
    t0: np.ndarray


def _spline_prefiltered(img: np.ndarray, order: int) -> np.ndarray:
    """``img`` as float64, spline-prefiltered for interpolation of ``order`` (> 1)."""
    return ndi.spline_filter(img.astype(np.float64), order=order) if order > 1 else img.astype(np.float64)


def _extrapolation_grid(extrapolation, depth: bool) -> np.ndarray:
    """The extrapolations ``e`` (slice spacings) tried: 201 from ``extrapolation[0]`` to
    ``extrapolation[1]`` with depth changes, else ``extrapolation[0]`` alone."""
    if depth:
        return np.linspace(extrapolation[0], extrapolation[1], 201)
    return np.array([float(extrapolation[0])])


def _refine_problem(fix, sel, mov, mov_mask, t0, fix_depth, mov_depth, extrapolation, order) -> _RefineProblem:
    """The :class:`_RefineProblem` of :func:`_refine`'s arguments (depth changes used only
    if both are given and the extrapolation range is not empty)."""
    yy, xx = np.nonzero(sel)
    pts = np.stack([xx, yy]).astype(np.float64)
    centroid = pts.mean(axis=1) if pts.shape[1] else np.zeros(2)
    depth = fix_depth is not None and mov_depth is not None and extrapolation[1] > extrapolation[0]
    es = _extrapolation_grid(extrapolation, depth)
    return _RefineProblem(
        pts=pts, centroid=centroid, fixed=fix[yy, xx].astype(np.float64),
        fixed_depth=fix_depth[yy, xx].astype(np.float64) if depth else None,
        moving=_spline_prefiltered(mov, order),
        moving_depth=_spline_prefiltered(mov_depth, order) if depth else None,
        moving_mask=mov_mask.astype(np.float32), order=order, extrapolations=es,
        powers=np.stack([np.ones_like(es), es, es * es]), t0=np.asarray(t0, float))


def _refine_transform(x: np.ndarray, centroid: np.ndarray, t0: np.ndarray) -> np.ndarray:
    """``t0`` followed by a rotation by ``x[0]`` hundredths of a degree about ``centroid``
    and a shift by ``x[1:]`` pixels (3x3, moving -> fixed pixels)."""
    r = _rot2(x[0] / _ANGLE_UNITS_PER_DEG)
    return _affine(r, centroid - r @ centroid + x[1:]) @ t0


def _matched_samples(problem: _RefineProblem, transform: np.ndarray):
    """Indices of the fixed pixels whose preimage under ``transform`` lies inside the
    moving image and its mask, with those preimages ``[rows, columns]``; None below 50."""
    inv = np.linalg.inv(transform)
    q = inv[:2, :2] @ problem.pts + inv[:2, 2:3]
    mh, mw = problem.moving.shape
    idx = np.nonzero((q[0] >= 0) & (q[0] <= mw - 1) & (q[1] >= 0) & (q[1] <= mh - 1))[0]
    if idx.size < 50:
        return None
    idx = idx[ndi.map_coordinates(problem.moving_mask, [q[1, idx], q[0, idx]], order=1) > 0.999]
    if idx.size < 50:
        return None
    return idx, [q[1, idx], q[0, idx]]


def _ncc_of_centred(a: np.ndarray, b: np.ndarray) -> float:
    """Normalised cross-correlation of two zero-mean vectors."""
    return float(a @ b / (math.sqrt(float(a @ a) * float(b @ b)) + 1e-12))


def _extrapolated_ncc(a0, b0, ad, bd, powers: np.ndarray) -> np.ndarray:
    """NCC of ``a0 - e ad`` and ``b0 - e bd`` (zero-mean vectors) for every ``e`` of
    ``powers = (1, e, e²)``: ``a.b``, ``a.a`` and ``b.b`` are quadratics in ``e``."""
    ab = np.array([a0 @ b0, -(a0 @ bd + ad @ b0), ad @ bd]) @ powers
    aa = np.array([a0 @ a0, -2.0 * (a0 @ ad), ad @ ad]) @ powers
    bb = np.array([b0 @ b0, -2.0 * (b0 @ bd), bd @ bd]) @ powers
    return ab / (np.sqrt(np.maximum(aa * bb, 0.0)) + 1e-12)


def _refine_cost(problem: _RefineProblem, x: np.ndarray) -> tuple[float, float]:
    """``(-NCC, e)`` of :func:`_refine` at the parameters ``x`` (best ``e`` of the grid)."""
    es = problem.extrapolations
    samples = _matched_samples(problem, _refine_transform(x, problem.centroid, problem.t0))
    if samples is None:
        return 1.0, float(es[0])
    idx, coords = samples
    a0 = problem.fixed[idx] - problem.fixed[idx].mean()
    b0 = ndi.map_coordinates(problem.moving, coords, order=problem.order, prefilter=False)
    b0 -= b0.mean()
    if problem.fixed_depth is None:
        return -_ncc_of_centred(a0, b0), float(es[0])
    ad = problem.fixed_depth[idx] - problem.fixed_depth[idx].mean()
    bd = ndi.map_coordinates(problem.moving_depth, coords, order=problem.order, prefilter=False)
    bd -= bd.mean()
    ncc = _extrapolated_ncc(a0, b0, ad, bd, problem.powers)
    k = int(np.argmax(ncc))
    return -float(ncc[k]), float(es[k])


def _refine(fix, sel, mov, mov_mask, t0: np.ndarray, *, fix_depth=None, mov_depth=None,
            extrapolation=(0.0, 0.0), order: int = 3, step=(0.5, 0.7), xatol: float = 1e-3,
            fatol: float = 1e-9) -> tuple[np.ndarray, float, float]:
    """Nelder-Mead maximisation of the NCC of ``fix`` (over the pixels ``sel``) and the
    moving image sampled at ``T^-1(p)``, from the 3x3 ``t0`` (moving -> fixed pixels).

    ``T`` is searched as ``t0`` followed by a rotation about the centroid of ``sel`` and a
    shift (well conditioned: the angle barely moves the centroid). With depth changes
    (``fix_depth``, ``mov_depth``, see :func:`face_depth_images`) both faces are
    extrapolated by the same ``e`` slice spacings towards the split,
    ``fix - e * fix_depth`` against ``mov - e * mov_depth``, and for each ``T`` the
    correlation is maximised over ``e`` in ``extrapolation = (e_min, e_max)`` (a fine grid:
    the correlation of images linear in ``e`` needs only six dot products). ``step``: the
    initial simplex, degrees and pixels; ``xatol`` and ``fatol`` the Nelder-Mead
    tolerances (pixels and hundredths of a degree; correlation).

    Returns ``(T, ncc, e)``.
    """
    problem = _refine_problem(fix, sel, mov, mov_mask, t0, fix_depth, mov_depth, extrapolation, order)
    x0 = np.zeros(3)
    simplex = np.array([x0, [step[0] * _ANGLE_UNITS_PER_DEG, 0, 0], [0, step[1], 0], [0, 0, step[1]]])
    res = minimize(lambda x: _refine_cost(problem, x)[0], x0, method="Nelder-Mead",
                   options={"initial_simplex": simplex, "xatol": xatol, "fatol": fatol, "maxiter": 1000})
    value, e = _refine_cost(problem, res.x)
    return _refine_transform(res.x, problem.centroid, problem.t0), -value, e
