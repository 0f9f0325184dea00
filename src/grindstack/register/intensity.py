"""The intensity method (stacks without edges, and the fallback for photos whose edges are
not found): rigid registration by phase correlation with an angle search, refined by a
robust Gauss-Newton (Lucas-Kanade) fit (:func:`register_intensity`), and the search range a
fit must lie in (:func:`outside_search_range`); and the chain along the stack, with drift
control: the runs away from the datum (:func:`runs_from_datum`) and the keyframes registered
to the datum directly as well (:func:`keyframes`, every ``KEYFRAME_EVERY`` slices)."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage as ndi

from grindstack.geometry import Rigid
from grindstack.imaging import channel_mean
from grindstack.params import RegisterParams
from grindstack.register.helpers import _block_mean_f32, _erode_cross, image_centre

KEYFRAME_EVERY = 5  # intensity method: direct registration to the datum every k slices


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


def register_intensity_detail(moving: np.ndarray, reference: np.ndarray,
                              max_angle_deg: float = RegisterParams.max_angle_deg) -> tuple[Rigid, float]:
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
    from skimage.filters import window  # lazily: it imports scipy.signal and scipy.stats (~1.6 s), which
    # every registration job would pay for at start-up, though only intensity registration uses it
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


def register_intensity(moving: np.ndarray, reference: np.ndarray,
                       max_angle_deg: float = RegisterParams.max_angle_deg) -> Rigid:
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
