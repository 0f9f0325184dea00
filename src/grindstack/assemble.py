"""Part and counterpart: several grinding runs of one split nodule merged into one model.

A nodule splits along the fossil; each half is ground separately, the counterpart from the
other side. :func:`assemble_parts` places every part's mesh in the frame of the first part
(the reference) and writes the merged model.

Frames
------
Every part's mesh is in its own frame, in mm: vertex ``(x, y, z) = (column * px, row * px,
stack_position * dz)`` of the part's registered, cropped slices; slice 0 (the first ground
surface, the split face) is at ``z = 0`` and ``z`` increases into the part. Each slice
stands for a slab of thickness ``dz`` centred on its plane, so the split face itself lies
at ``z = -dz / 2`` (where the mesh of a ``close_boundary`` volume is capped).

Placements (4x4 matrices acting on column vectors ``(x, y, z, 1)`` in mm, mapping the
part's frame into the reference part's frame):

``identity``
    The part's frame is the reference frame (the first part, normally).
manual ``{"mirror": "none"|"x"|"y"|"z", "rotate_deg": [rx, ry, rz], "translate_mm": [tx, ty, tz]}``
    ``M = T(t) @ Rz(rz) @ Ry(ry) @ Rx(rx) @ S(mirror)``: first the mirror (the named
    coordinate changes sign, about the origin), then the rotations about the *fixed*
    x, then y, then z axes through the origin (extrinsic x-y-z Euler angles in degrees,
    right-handed: a positive angle turns y towards z about x, z towards x about y, x
    towards y about z), then the translation in mm. A mirrored part has its triangles
    re-wound so that normals still point outwards. See :func:`manual_matrix`.
``auto``
    The first ground surfaces of this part and of the reference are the two faces of one
    split. The part's first registered slice, mirrored (it is seen from the other side)
    and resampled to the reference's pixel size, is registered to the reference's first
    registered slice by a rigid 2D transform searched over the full circle
    (:func:`match_faces`; with the second registered slices of both, the two faces are
    extrapolated to the split and matched where they show the fossil, which removes the
    bias of the slice spacing between the two first slices). The part is then turned
    over and put face to face with the reference:
    ``z' = -z - (dz_ref + dz_part) / 2 - gap_mm`` (its split face meets the reference's
    at ``z = -dz_ref / 2``, ``gap_mm`` of material lost in splitting between them), see
    :func:`face_to_face_matrix`. Optionally the in-plane placement is refined by a rigid
    2D ICP of the two meshes' walls near the contact plane (:func:`refine_seam_icp`),
    kept only if it lowers the seam mismatch.

2D match convention (``placement.json`` ``match_2d``): a point ``q`` (column, row) of the
part's first registered slice maps to the reference's first registered slice at
``p = R(angle_deg) @ Mx @ (s * q) + (dx_px, dy_px)`` in reference pixels, with
``s = pixel_size_part / pixel_size_ref``, ``Mx = diag(-1, 1)`` (the mirror, ``x -> -x``)
and ``R(a) = [[cos a, -sin a], [sin a, cos a]]`` about the origin (pixel (0, 0)'s
centre; ``y`` points down, so a positive angle turns clockwise on screen, as in
:mod:`grindstack.geometry`).

Quality: ``ncc`` is the normalised cross-correlation of the two face images at the
optimum (over their overlap); ``second_peak_ratio`` is the best correlation of the
coarse angle search at least :data:`PEAK_SEPARATION_DEG` away from the best angle,
divided by the best one (1 = ambiguous). A match with ``ncc < WEAK_NCC`` or
``second_peak_ratio > AMBIGUOUS_RATIO`` is logged as a warning (check the placement).
"""

from __future__ import annotations

import logging
import math
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

from grindstack.io import InputError, read_image, registered_stack, write_json
from grindstack.render import PART_PALETTE

_LOG = logging.getLogger("grindstack.assemble")

#: A 2D face match with a normalised cross-correlation below this is weak (warning).
WEAK_NCC = 0.5
#: A 2D face match whose second-best angle peak reaches this fraction of the best is ambiguous (warning).
AMBIGUOUS_RATIO = 0.9
#: An ICP correction is kept only if the face NCC under it drops by less than this.
ICP_NCC_TOLERANCE = 0.005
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
#: Colours (linear RGB 0..1) of parts without a configured colour, in order: the
#: renderer's palette, so a part has the same colour in the .glb/.ply and the turntable.
PALETTE = PART_PALETTE
MIRRORS = ("none", "x", "y", "z")


# ============================================================================ matrices


def manual_matrix(mirror: str = "none", rotate_deg=(0.0, 0.0, 0.0), translate_mm=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The 4x4 matrix of a manual placement: mirror, then rotate, then translate.

    Parameters
    ----------
    mirror : {"none", "x", "y", "z"}
        Coordinate whose sign is flipped (mirror about the plane through the origin
        normal to that axis), applied first.
    rotate_deg : (rx, ry, rz)
        Rotations in degrees about the fixed x, then y, then z axis through the origin
        (extrinsic x-y-z; ``R = Rz @ Ry @ Rx``), right-handed.
    translate_mm : (tx, ty, tz)
        Translation in mm, applied last.

    Returns
    -------
    ndarray (4, 4)
        ``T @ R @ S`` acting on column vectors ``(x, y, z, 1)`` in mm.
    """
    from scipy.spatial.transform import Rotation

    mirror = "none" if mirror in (None, False) else str(mirror).lower()
    if mirror not in MIRRORS:
        raise InputError(f"placement mirror {mirror!r}: must be one of {', '.join(MIRRORS)}")
    rot = [float(v) for v in rotate_deg]
    tr = [float(v) for v in translate_mm]
    if len(rot) != 3 or len(tr) != 3:
        raise InputError(f"placement rotate_deg {rotate_deg!r} / translate_mm {translate_mm!r}: give 3 numbers each")
    s = np.eye(4)
    if mirror != "none":
        k = "xyz".index(mirror)
        s[k, k] = -1.0
    r = np.eye(4)
    r[:3, :3] = Rotation.from_euler("xyz", rot, degrees=True).as_matrix()  # lowercase = extrinsic
    t = np.eye(4)
    t[:3, 3] = tr
    return t @ r @ s


def transform_points(verts: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Apply a 4x4 matrix to ``(N, 3)`` points (mm)."""
    v = np.asarray(verts, np.float64)
    m = np.asarray(matrix, np.float64)
    return v @ m[:3, :3].T + m[:3, 3]


def transform_mesh(verts: np.ndarray, faces: np.ndarray, matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply a 4x4 matrix to a mesh; a mirroring matrix (negative determinant) re-winds
    the triangles so that normals keep pointing out of the material."""
    v = transform_points(verts, matrix)
    f = np.asarray(faces, np.int64)
    if np.linalg.det(np.asarray(matrix, float)[:3, :3]) < 0:
        f = f[:, ::-1]
    return v, np.ascontiguousarray(f)


def face_to_face_matrix(
    match_px: np.ndarray,
    *,
    ref_pixel_size_um: float,
    part_pixel_size_um: float,
    ref_slice_spacing_um: float,
    part_slice_spacing_um: float,
    gap_mm: float = 0.0,
) -> np.ndarray:
    """The 4x4 placement (mm) of a part turned over onto the reference, face to face.

    Parameters
    ----------
    match_px : ndarray (3, 3)
        The 2D match: the part's first-slice pixel ``(x, y, 1)`` -> reference first-slice
        pixel (includes the mirror; determinant < 0).
    ref_pixel_size_um, part_pixel_size_um : float
        Pixel sizes of the two registered stacks.
    ref_slice_spacing_um, part_slice_spacing_um : float
        Slice spacings.
    gap_mm : float
        Material lost between the two split faces (mm).

    Returns
    -------
    ndarray (4, 4)
        ``(x, y)`` from the match (in mm; its linear part projected onto the nearest
        orthogonal matrix), ``z' = -z - (dz_ref + dz_part) / 2 - gap_mm``. Its rotation
        part has determinant +1: turning a block over is a proper rigid motion.
    """
    pr, pp = ref_pixel_size_um / 1000.0, part_pixel_size_um / 1000.0
    m = np.asarray(match_px, float)
    lin = m[:2, :2] * (pr / pp)
    u, _, vt = np.linalg.svd(lin)
    lin = u @ vt  # nearest orthogonal matrix (the rescale is only exact up to rounding)
    out = np.eye(4)
    out[:2, :2] = lin
    out[:2, 3] = m[:2, 2] * pr
    out[2, 2] = -1.0
    out[2, 3] = -(ref_slice_spacing_um + part_slice_spacing_um) / 2000.0 - float(gap_mm)
    return out


def match_parameters(match_px: np.ndarray, scale: float) -> dict:
    """``angle_deg, dx_px, dy_px`` of a mirrored 2D match (see the module docstring):
    ``p = R(angle) @ diag(-1, 1) @ (scale * q) + (dx, dy)``."""
    m = np.asarray(match_px, float)
    lin = m[:2, :2] / scale
    angle = math.degrees(math.atan2(-lin[1, 0], lin[1, 1]))
    return {"angle_deg": angle, "dx_px": float(m[0, 2]), "dy_px": float(m[1, 2]), "mirror": "x"}


def _rot2(angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def _affine(lin: np.ndarray, t) -> np.ndarray:
    m = np.eye(3)
    m[:2, :2] = lin
    m[:2, 2] = t
    return m


# ============================================================================ face images


def face_image(
    rgb: np.ndarray,
    *,
    channel="red",
    smooth_sigma_px: float = 1.0,
    background_sigma_px: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The representation of a first ground surface used for matching the two faces.

    The grey channel is inverted (dark calcite fossil becomes bright), lightly smoothed,
    and the slowly varying background (lighting, vignetting, matrix staining, which differ
    between the two faces) is removed by subtracting a masked Gaussian of
    ``background_sigma_px`` (default 8 % of the larger image side). Pixels that are 0 in
    every channel (outside the photo after registration) are invalid.

    Returns
    -------
    image : float32 (h, w)
        Zero outside the valid mask, unit standard deviation inside.
    mask : bool (h, w)
        Valid pixels.
    """
    return _normalised(*_face_unnormalised(rgb, channel, smooth_sigma_px, background_sigma_px))


def _normalised(f: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero mean, unit standard deviation over ``mask``, 0 outside it (a new array)."""
    f = f.copy()
    if mask.any():
        f[mask] -= f[mask].mean()
        f /= f[mask].std() + 1e-6
    f[~mask] = 0.0
    return f, mask


def _face_unnormalised(rgb, channel, smooth_sigma_px, background_sigma_px) -> tuple[np.ndarray, np.ndarray]:
    """:func:`face_image` before its normalisation (inverted, smoothed, background removed)."""
    from grindstack.volume import to_grey

    a = np.asarray(rgb)
    grey = to_grey(a, channel).astype(np.float32)
    top = float(np.iinfo(a.dtype).max) if a.dtype.kind in "ui" else 1.0
    g = 1.0 - grey / top
    mask = np.any(a.reshape(a.shape[0], a.shape[1], -1) > 0, axis=2)
    mask = ndi.binary_erosion(mask, iterations=2, border_value=1)
    if background_sigma_px is None:
        background_sigma_px = 0.08 * max(g.shape)
    w = mask.astype(np.float32)
    num, den = _wide_gaussian(g * w, background_sigma_px), _wide_gaussian(w, background_sigma_px)
    bg = num / np.maximum(den, 1e-6)
    if smooth_sigma_px > 0:
        g = ndi.gaussian_filter(g, smooth_sigma_px)
    return np.where(mask, g - bg, 0.0).astype(np.float32), mask


def _wide_gaussian(img: np.ndarray, sigma: float) -> np.ndarray:
    """``ndi.gaussian_filter(img, sigma, mode="constant")`` for a wide ``sigma``: computed on
    block sums of ``k = sigma // 8`` pixels (zero padded, as the constant mode) with
    ``sigma / k`` and interpolated back (bilinear), some fifty times faster; the
    difference is far below the image noise for the smooth backgrounds it is used for."""
    k = int(sigma // 8)
    if k < 2:
        return ndi.gaussian_filter(img, sigma, mode="constant")
    h, w = img.shape
    hb, wb = -(-h // k), -(-w // k)
    pad = np.zeros((hb * k, wb * k), np.float64)
    pad[:h, :w] = img
    low = pad.reshape(hb, k, wb, k).mean(axis=(1, 3))
    low = ndi.gaussian_filter(low, sigma / k, mode="constant")
    yy = (np.arange(h) + 0.5) / k - 0.5
    xx = (np.arange(w) + 0.5) / k - 0.5
    out = ndi.map_coordinates(low, np.meshgrid(yy, xx, indexing="ij"), order=1, mode="nearest")
    return out.astype(np.float32)


def face_depth_images(
    rgb: np.ndarray,
    next_rgb: np.ndarray,
    *,
    channel="red",
    smooth_sigma_px: float = 1.0,
    background_sigma_px: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`face_image` of a first registered slice and its change with depth.

    Returns ``(image, depth_change, mask)``: ``image`` as :func:`face_image` of ``rgb``;
    ``depth_change`` the (equally processed) next registered slice minus the first, on
    the same scale as ``image``, so that ``image - e * depth_change`` is the face
    extrapolated linearly to ``e`` slice spacings in front of the first slice (towards the
    split); ``mask`` the pixels valid in both slices.
    """
    return _depth_pair(_face_unnormalised(rgb, channel, smooth_sigma_px, background_sigma_px),
                       _face_unnormalised(next_rgb, channel, smooth_sigma_px, background_sigma_px))


def _depth_pair(first, second) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`face_depth_images` from the two slices' :func:`_face_unnormalised`."""
    (f0, m0), (f1, m1) = first, second
    mask = m0 & m1
    if not mask.any():
        z = np.zeros_like(f0)
        return z, z.copy(), mask
    mean0 = f0[mask].mean()
    scale = 1.0 / (f0[mask].std() + 1e-6)
    img = np.where(mask, (f0 - mean0) * scale, 0.0).astype(np.float32)
    d = np.where(mask, (f1 - f0) * scale, 0.0).astype(np.float32)
    d[mask] -= d[mask].mean()
    return img, d, mask


def rescale_to_pixel_size(image: np.ndarray, from_um: float, to_um: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample a ``(h, w)`` image from pixel size ``from_um`` to ``to_um``
    (:func:`skimage.transform.rescale`, bilinear, anti-aliased).

    Returns the image and the 3x3 matrix mapping source pixel ``(x, y, 1)`` to resampled
    pixel coordinates (rescale aligns pixel edges: ``x' = (x + 0.5) * w' / w - 0.5``)."""
    from skimage.transform import rescale

    factor = float(from_um) / float(to_um)
    if abs(factor - 1.0) < 1e-9:
        return image, np.eye(3)
    out = rescale(image, factor, order=1, anti_aliasing=factor < 1, preserve_range=True).astype(image.dtype)
    sx, sy = out.shape[1] / image.shape[1], out.shape[0] / image.shape[0]
    return out, np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def warp_image(image: np.ndarray, out_to_in_xy: np.ndarray, out_shape, *, order: int = 1, cval: float = 0.0,
               prefiltered: bool = False) -> np.ndarray:
    """Resample ``image`` at ``A(p)`` for every output pixel ``p = (x, y)``, where ``A`` is
    the 3x3 matrix ``out_to_in_xy`` (scipy ``affine_transform``; row/column order handled)."""
    m = np.asarray(out_to_in_xy, float)
    m_rc = np.array([[m[1, 1], m[1, 0]], [m[0, 1], m[0, 0]]])
    off = np.array([m[1, 2], m[0, 2]])
    return ndi.affine_transform(image, m_rc, offset=off, output_shape=tuple(out_shape), order=order,
                                mode="constant", cval=cval, prefilter=not prefiltered)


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


def _masked_ncc_map(mov, mov_mask, fix, fix_mask, overlap_ratio):
    from skimage.registration._masked_phase_cross_correlation import cross_correlate_masked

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
    from scipy.optimize import minimize

    yy, xx = np.nonzero(sel)
    pts = np.stack([xx, yy]).astype(np.float64)
    centre = pts.mean(axis=1) if pts.shape[1] else np.zeros(2)
    f0 = fix[yy, xx].astype(np.float64)
    depth = fix_depth is not None and mov_depth is not None and extrapolation[1] > extrapolation[0]
    fd = fix_depth[yy, xx].astype(np.float64) if depth else None

    def prefiltered(img):
        return ndi.spline_filter(img.astype(np.float64), order=order) if order > 1 else img.astype(np.float64)

    m0 = prefiltered(mov)
    md = prefiltered(mov_depth) if depth else None
    if depth:
        es = np.linspace(extrapolation[0], extrapolation[1], 201)
    else:
        es = np.array([float(extrapolation[0])])
    powers = np.stack([np.ones_like(es), es, es * es])
    mmask = mov_mask.astype(np.float32)
    mh, mw = mov.shape
    t0 = np.asarray(t0, float)
    scale_deg = 100.0  # the angle is searched in units of 0.01 degree (~ a pixel's tenth at 500 px)

    def transform(x):
        r = _rot2(x[0] / scale_deg)
        return _affine(r, centre - r @ centre + x[1:]) @ t0

    def evaluate(x):
        inv = np.linalg.inv(transform(x))
        q = inv[:2, :2] @ pts + inv[:2, 2:3]
        idx = np.nonzero((q[0] >= 0) & (q[0] <= mw - 1) & (q[1] >= 0) & (q[1] <= mh - 1))[0]
        if idx.size < 50:
            return 1.0, float(es[0])
        idx = idx[ndi.map_coordinates(mmask, [q[1, idx], q[0, idx]], order=1) > 0.999]
        if idx.size < 50:
            return 1.0, float(es[0])
        coords = [q[1, idx], q[0, idx]]
        a0 = f0[idx] - f0[idx].mean()
        b0 = ndi.map_coordinates(m0, coords, order=order, prefilter=False)
        b0 -= b0.mean()
        if not depth:
            return -float(a0 @ b0 / (math.sqrt(float(a0 @ a0) * float(b0 @ b0)) + 1e-12)), float(es[0])
        ad = fd[idx] - fd[idx].mean()
        bd = ndi.map_coordinates(md, coords, order=order, prefilter=False)
        bd -= bd.mean()
        # a = a0 - e ad, b = b0 - e bd: a.b, a.a, b.b are quadratics in e
        ab = np.array([a0 @ b0, -(a0 @ bd + ad @ b0), ad @ bd]) @ powers
        aa = np.array([a0 @ a0, -2.0 * (a0 @ ad), ad @ ad]) @ powers
        bb = np.array([b0 @ b0, -2.0 * (b0 @ bd), bd @ bd]) @ powers
        ncc = ab / (np.sqrt(np.maximum(aa * bb, 0.0)) + 1e-12)
        k = int(np.argmax(ncc))
        return -float(ncc[k]), float(es[k])

    x0 = np.zeros(3)
    simplex = np.array([x0, [step[0] * scale_deg, 0, 0], [0, step[1], 0], [0, 0, step[1]]])
    res = minimize(lambda x: evaluate(x)[0], x0, method="Nelder-Mead",
                   options={"initial_simplex": simplex, "xatol": xatol, "fatol": fatol, "maxiter": 1000})
    value, e = evaluate(res.x)
    return transform(res.x), -value, e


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
    from grindstack.volume import average_down

    return average_down(np.asarray(img, np.float32), f).astype(np.float32)


def _coarse_to_full(f: int) -> np.ndarray:
    """3x3: coarse pixel (average-down by f) -> full-resolution pixel (block centre)."""
    return np.array([[f, 0, (f - 1) / 2.0], [0, f, (f - 1) / 2.0], [0, 0, 1.0]])


def match_faces(
    reference_rgb: np.ndarray,
    part_rgb: np.ndarray,
    *,
    reference_pixel_size_um: float,
    part_pixel_size_um: float,
    channel="red",
    coarse_size_px: int = 100,
    coarse_step_deg: float = 2.0,
    overlap_ratio: float = 0.3,
    n_candidates: int = 3,
    reference_next_rgb: np.ndarray | None = None,
    part_next_rgb: np.ndarray | None = None,
    extrapolation_slices: tuple[float, float] = EXTRAPOLATION_SLICES,
    log=None,
) -> FaceMatch:
    """Register the mirrored first slice of a part (e.g. the counterpart) onto the
    reference's first slice: rigid 2D over the full circle.

    1. Both slices become :func:`face_image` (inverted red, background removed); the part's
       is resampled to the reference's pixel size (:func:`rescale_to_pixel_size`) and
       mirrored (columns reversed).
    2. Coarse search on average-downs of about ``coarse_size_px``: every ``coarse_step_deg``
       over 360 degrees, the rotated image is correlated with the reference by masked
       normalised cross-correlation over all shifts (scikit-image's masked FFT correlation,
       overlap at least ``overlap_ratio``); the two images may differ in size.
    3. The ``n_candidates`` best angle peaks (at least :data:`PEAK_SEPARATION_DEG` apart,
       scoring at least :data:`CANDIDATE_FRACTION` of the best) are refined by maximising
       the NCC (cubic-spline resampling, Nelder-Mead over the angle about the matched
       pixels' centroid and the shift) on average-downs of about :data:`MEDIUM_SIZE_PX`.
    4. With the next registered slices (``reference_next_rgb``, ``part_next_rgb``), each is
       then refined at full resolution between the two faces extrapolated linearly to ``e``
       slice spacings in front of their first slices (:func:`face_depth_images`; the same
       ``e`` for both, fitted in ``extrapolation_slices`` with the angle and shift) and
       over the pixels where either first slice shows the fossil (:func:`_structure_mask`
       of both, the part's placed by the medium match). The first slices are not the split
       plane but lie one slice spacing apart across it, and each shows translucent ghosts
       of the slices behind it, on opposite sides of the split: the fossil's change with
       depth biases a match of the first slices (mostly its angle), and so does the rest of
       the faces (matrix texture, grains, block edges), which differs between the two
       halves. Extrapolated, both faces stand for the same plane. This match is kept only
       if the two faces change alike with depth (:func:`_depth_consistency` at least
       :data:`DEPTH_CONSISTENCY_MIN`; not so where, say, a reduction halo appears in one
       next slice, or the fossil changes faster than linearly from slice to slice).
    5. Otherwise (or without the next slices) the whole first-slice face images are
       matched at full resolution, as they are (``e = 0``).
    6. The candidate with the best NCC of the two first-slice face images over their whole
       overlap under its full-resolution match wins; that NCC is ``ncc``.

    Parameters
    ----------
    reference_rgb, part_rgb : ndarray (h, w, 3)
        First registered slices (any sizes).
    reference_pixel_size_um, part_pixel_size_um : float
        Their pixel sizes.
    reference_next_rgb, part_next_rgb : ndarray (h, w, 3), optional
        The next registered slice of each (one slice spacing further from the split, the
        size of the first). Both or neither.

    Returns
    -------
    FaceMatch
    """
    log = log or _LOG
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
    w_r = mov.shape[1]
    mirror = np.array([[-1.0, 0, w_r - 1], [0, 1, 0], [0, 0, 1]])
    pre = mirror @ s_mat  # part pixel -> mirrored resampled pixel

    depth = None
    if reference_next_rgb is not None and part_next_rgb is not None:
        ref_next, part_next = np.asarray(reference_next_rgb), np.asarray(part_next_rgb)
        if ref_next.shape != np.asarray(reference_rgb).shape or part_next.shape != grey_part.shape:
            log.warning("face match: the next slices differ in size from the first ones (%s, %s vs %s, %s); "
                        "matching the first slices as they are", ref_next.shape, part_next.shape,
                        np.asarray(reference_rgb).shape, grey_part.shape)
        else:
            fe, fd, fem = _depth_pair(ref_u, _face_unnormalised(ref_next, channel, 1.0, None))
            nxt, _ = rescale_to_pixel_size(part_next, part_pixel_size_um, reference_pixel_size_um)
            part_next_u = _face_unnormalised(nxt.astype(part_next.dtype), channel, 1.0, bg_sigma)
            me, md, mem = _depth_pair(part_u, part_next_u)
            depth = (fe, fd, fem, me[:, ::-1].copy(), md[:, ::-1].copy(), mem[:, ::-1].copy())

    f = max(1, int(round(max(fix.shape + mov.shape) / float(coarse_size_px))))
    cf, cfm = _downscale(fix, f), _downscale(fix_mask, f) > 0.999
    cm, cmm = _downscale(mov, f), _downscale(mov_mask, f) > 0.999
    t0 = time.perf_counter()
    angles, scores, mats = _coarse_search(cf, cfm, cm, cmm, coarse_step_deg, overlap_ratio)
    t1 = time.perf_counter()
    # angle peaks, best first, separated by PEAK_SEPARATION_DEG
    is_max = (scores >= np.roll(scores, 1)) & (scores >= np.roll(scores, -1))
    order = [i for i in np.argsort(scores)[::-1] if is_max[i]]
    peaks = []
    for i in order:
        d = [abs((angles[i] - angles[j] + 180) % 360 - 180) for j in peaks]
        if all(x >= PEAK_SEPARATION_DEG for x in d):
            peaks.append(int(i))
        if len(peaks) >= max(2, n_candidates):
            break
    best_coarse = float(scores[peaks[0]])
    second = float(scores[peaks[1]]) if len(peaks) > 1 else 0.0
    ratio = second / best_coarse if best_coarse > 0 else 1.0
    d = _coarse_to_full(f)
    fmed = max(1, int(round(max(fix.shape + mov.shape) / float(MEDIUM_SIZE_PX))))
    dm = _coarse_to_full(fmed)
    if fmed > 1:
        med = (_downscale(fix, fmed), _downscale(fix_mask, fmed) > 0.999,
               _downscale(mov, fmed), _downscale(mov_mask, fmed) > 0.999)
    else:
        med = (fix, fix_mask, mov, mov_mask)
    if depth is not None:
        fe, fd, fem, me, md, mem = depth
        fix_structure, mov_structure = _structure_mask(fix, fix_mask), _structure_mask(mov, mov_mask)
        min_pixels = max(STRUCTURE_MIN_PIXELS, STRUCTURE_MIN_FRACTION * float(fem.sum()))
    movf = ndi.spline_filter(mov.astype(np.float64), order=3)
    cands = []
    for i in peaks[:n_candidates]:
        if scores[i] < CANDIDATE_FRACTION * best_coarse:
            continue
        t_coarse = d @ mats[i] @ np.linalg.inv(d)  # at full resolution
        t_med, ncc_med, _ = _refine(*med, np.linalg.inv(dm) @ t_coarse @ dm, xatol=0.02, fatol=1e-6)
        t_full = dm @ t_med @ np.linalg.inv(dm)
        t = None
        e, consistency, n_px = 0.0, float("nan"), int(fix_mask.sum())
        if depth is not None:
            placed = warp_image(mov_structure.astype(np.float32), np.linalg.inv(t_full), fix.shape,
                                order=1) > 0.5
            sel = (fix_structure | placed) & fem
            if sel.sum() < min_pixels:
                sel = fem
            t_x, ncc_x, e_x = _refine(fe, sel, me, mem, t_full, fix_depth=fd, mov_depth=md,
                                      extrapolation=extrapolation_slices, step=(0.1, 0.5), xatol=0.005)
            consistency = _depth_consistency(fd, md, mem, sel, t_x)
            if consistency >= DEPTH_CONSISTENCY_MIN:
                t, e, n_px = t_x, e_x, int(sel.sum())
            else:
                log.info("face match candidate %.1f deg: the two faces do not change alike with depth "
                         "(consistency %.3f < %.2f), so they are not extrapolated to the split; the first "
                         "slices are matched as they are", angles[i], consistency, DEPTH_CONSISTENCY_MIN)
        if t is None:
            t, ncc_x, _ = _refine(fix, fix_mask, mov, mov_mask, t_full, step=(0.1, 0.5), xatol=0.005)
            ncc = ncc_x
        else:
            ncc = -_ncc_objective(fix, fix_mask, movf, mov_mask, 3, general=t)(None)
        cands.append({"t": t, "ncc": float(ncc), "coarse_angle_deg": float(angles[i]),
                      "extrapolation_slices": e, "depth_consistency": consistency, "refine_ncc": float(ncc_x),
                      "refine_pixels": n_px})
        log.debug("face match candidate %.1f deg (coarse NCC %.3f): medium NCC %.4f; refined NCC %.4f over "
                  "%d px, faces extrapolated %.2f slices (depth consistency %.3f); face NCC %.4f", angles[i],
                  scores[i], ncc_med, ncc_x, n_px, e, consistency, ncc)
    best = max(cands, key=lambda c: c["ncc"])
    log.debug("face match: coarse search %.2f s, refinement %.2f s", t1 - t0, time.perf_counter() - t1)
    matrix = best["t"] @ pre
    par = match_parameters(matrix, scale)
    return FaceMatch(
        matrix_px=matrix, angle_deg=par["angle_deg"], dx_px=par["dx_px"], dy_px=par["dy_px"], mirror="x",
        ncc=best["ncc"], coarse_ncc=best_coarse, second_peak_ratio=float(ratio), coarse_factor=f, scale=scale,
        candidates=[{"coarse_angle_deg": c["coarse_angle_deg"],
                     "angle_deg": match_parameters(c["t"] @ pre, scale)["angle_deg"],
                     **{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                        for k, v in c.items() if k not in ("t", "coarse_angle_deg")}} for c in cands],
        extrapolation_slices=best["extrapolation_slices"], depth_consistency=best["depth_consistency"],
        refine_ncc=best["refine_ncc"], refine_pixels=best["refine_pixels"],
    )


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
             reference_pixel_size_um: float, part_pixel_size_um: float, channel="red") -> float:
    """Normalised cross-correlation of the two :func:`face_image` under a given 2D match
    (``matrix_px``: part first-slice pixel -> reference pixel, mirror included)."""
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
    pixels by the 2D match (for overlays and the seam cross-section)."""
    a = np.asarray(part_rgb, np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    inv = np.linalg.inv(np.asarray(matrix_px, float))
    out = np.stack([warp_image(a[:, :, c], inv, reference_rgb.shape[:2], order=1, cval=np.nan)
                    for c in range(a.shape[2])], axis=2)
    return out


def seam_cross_section(reference_rgb: np.ndarray, part_rgb: np.ndarray, matrix_px: np.ndarray, *,
                       reference_pixel_size_um: float, part_pixel_size_um: float, channel="red") -> dict:
    """Compare the fossil cross-sections of the two split faces after the 2D match.

    Each face is thresholded (Otsu on the background-flattened, inverted grey of
    :func:`face_image`, computed on the reference's pixels and the placed part's), over
    the pixels both faces cover. Returns ``xor_mm2`` (area that is fossil on one face
    only), ``union_mm2`` and ``xor_fraction`` (xor / union)."""
    from skimage.filters import threshold_otsu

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


# ============================================================================ seam (meshes)


def _seam_walls(verts, faces, z_lo, z_hi, max_abs_nz=0.8):
    """``(x, y)`` of the wall vertices (not the flat caps) with ``z_lo <= z <= z_hi``."""
    from grindstack.mesh import vertex_normals

    v = np.asarray(verts, float)
    sel = (v[:, 2] >= z_lo) & (v[:, 2] <= z_hi)
    if not sel.any():
        return np.zeros((0, 2))
    n = vertex_normals(v, np.asarray(faces, np.int64))
    sel &= np.abs(n[:, 2]) <= max_abs_nz
    return v[sel, :2]


def seam_distance_mm(ref_xy: np.ndarray, part_xy: np.ndarray) -> float:
    """Symmetric mean nearest-neighbour distance (mm) between two point sets in the
    contact plane (the fossil walls of both parts just beside the seam)."""
    from scipy.spatial import cKDTree

    if len(ref_xy) < 3 or len(part_xy) < 3:
        return float("nan")
    d1, _ = cKDTree(ref_xy).query(part_xy)
    d2, _ = cKDTree(part_xy).query(ref_xy)
    return float(0.5 * (d1.mean() + d2.mean()))


def refine_seam_icp(ref_xy: np.ndarray, part_xy: np.ndarray, *, iterations: int = 40,
                    reject_factor: float = 3.0) -> tuple[np.ndarray, float, float]:
    """Rigid 2D ICP (rotation about z + in-plane translation) of the part's wall points
    near the seam onto the reference's.

    Nearest neighbours by :class:`scipy.spatial.cKDTree`, pairs farther than
    ``reject_factor`` x the median distance rejected, the best rotation by
    :meth:`scipy.spatial.transform.Rotation.align_vectors` (Kabsch). Returns the 3x3
    correction (in mm, acting on ``(x, y, 1)``), and the seam distance before and after."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    before = seam_distance_mm(ref_xy, part_xy)
    tree = cKDTree(ref_xy)
    total = np.eye(3)
    cur = np.asarray(part_xy, float).copy()
    for _ in range(iterations):
        d, idx = tree.query(cur)
        keep = d <= reject_factor * max(np.median(d), 1e-9)
        if keep.sum() < 10:
            break
        a, b = cur[keep], ref_xy[idx[keep]]
        ca, cb = a.mean(axis=0), b.mean(axis=0)
        a3 = np.column_stack([a - ca, np.zeros(len(a))])
        b3 = np.column_stack([b - cb, np.zeros(len(b))])
        rot, _ = Rotation.align_vectors(b3, a3)
        r = rot.as_matrix()[:2, :2]
        step = _affine(r, cb - r @ ca)
        cur = cur @ r.T + step[:2, 2]
        total = step @ total
        if np.linalg.norm(step[:2, 2]) < 1e-6 and abs(math.atan2(r[1, 0], r[0, 0])) < 1e-7:
            break
    after = seam_distance_mm(ref_xy, cur)
    return total, before, after


# ============================================================================ entry


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", str(name)).strip("-") or "part"


def _first_slices(part: dict, what: str) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """``(first, next, dropped0)``: the first kept registered slice of a part, the next one
    if it is the adjacent stack position (else None), and whether stack position 0 was
    dropped."""
    name = part["name"]
    slices_dir, tsv = part.get("slices_dir"), part.get("transforms_tsv")
    if slices_dir is None or not Path(slices_dir).is_dir():
        raise InputError(f"assembly part {name!r}: registered slices folder {slices_dir} does not exist "
                         f"(needed for {what}); run the register rule for this part")
    if tsv is None or not Path(tsv).is_file():
        raise InputError(f"assembly part {name!r}: {tsv} does not exist (needed for {what}); "
                         "run the register rule for this part")
    try:
        paths, names, dropped = registered_stack(Path(slices_dir), Path(tsv))
    except InputError as exc:
        raise InputError(f"assembly part {name!r}: {exc}") from None
    if not paths:
        raise InputError(f"assembly part {name!r}: {tsv} lists no kept slices")
    gone = set(dropped)
    kept = [i for i in range(len(names)) if i not in gone]
    nxt = read_image(paths[1]) if len(paths) > 1 and kept[1] == kept[0] + 1 else None
    return read_image(paths[0]), nxt, (0 in gone)


def _colour(part: dict, i: int) -> list[float]:
    c = part.get("colour")
    if c is None:
        return [float(v) for v in PALETTE[i % len(PALETTE)]]
    c = [float(v) for v in c]
    if len(c) != 3 or min(c) < 0 or max(c) > 1:
        raise InputError(f"assembly part {part['name']!r}: colour {part.get('colour')!r} must be [r, g, b] in 0..1")
    return c


def assemble_parts(
    parts: list[dict],
    *,
    out_glb: Path,
    out_ply: Path,
    out_stl: Path,
    placement_json: Path,
    parts_dir: Path,
    gap_mm: float = 0.0,
    icp_refine: bool = True,
    log=None,
) -> dict:
    """Place the parts of an assembly in the first part's frame and merge their meshes.

    Parameters
    ----------
    parts : list of dict
        ``{"name", "mesh_ply", "slices_dir", "transforms_tsv", "pixel_size_um",
        "slice_spacing_um", "placement", "colour"}`` each; ``placement`` is
        ``"identity"``, ``"auto"`` (relative to the first part) or
        ``{"mirror", "rotate_deg", "translate_mm"}`` (see :func:`manual_matrix`);
        ``colour`` ``[r, g, b]`` (0..1) or None (then :data:`PALETTE`). The first part is
        the reference and may not be ``auto``.
    out_glb : Path
        Merged model, one object and material per part (glTF binary).
    out_ply : Path
        Merged mesh (binary PLY, mm) with per-vertex colours (each part its colour).
    out_stl : Path
        All parts concatenated in one binary STL (mm).
    placement_json : Path
        Per part: the 4x4 matrix (mm), the placement kind, the 2D match, its quality,
        the seam mismatch and the ICP refinement.
    parts_dir : Path
        Created; ``{index:02d}_{name}.ply`` per part, placed, mm, binary PLY.
    gap_mm : float
        Material lost between the split faces (auto placement), mm.
    icp_refine : bool
        Refine auto placements by ICP of the walls near the contact plane.
    log : logging.Logger, optional

    Returns
    -------
    dict
        The content of ``placement_json``.
    """
    from grindstack.mesh import MeshPart, export_glb, export_mesh, read_mesh

    log = log or _LOG
    parts = list(parts)
    if len(parts) < 1:
        raise InputError("assembly: no parts")
    gap_mm = float(gap_mm)
    if gap_mm < 0:
        raise InputError(f"assembly gap_mm {gap_mm}: must be >= 0")
    names = [str(p.get("name", f"part{i}")) for i, p in enumerate(parts)]
    for i, p in enumerate(parts):
        p.setdefault("name", names[i])
        mesh = p.get("mesh_ply")
        if mesh is None or not Path(mesh).is_file():
            raise InputError(f"assembly part {names[i]!r}: mesh {mesh} does not exist; run the mesh rule for it")
        for key in ("pixel_size_um", "slice_spacing_um"):
            if float(p.get(key, 0) or 0) <= 0:
                raise InputError(f"assembly part {names[i]!r}: {key} must be a positive number, not {p.get(key)!r}")
    kinds = []
    for i, p in enumerate(parts):
        pl = p.get("placement", "identity" if i == 0 else "auto")
        if isinstance(pl, str):
            if pl not in ("identity", "auto"):
                raise InputError(f"assembly part {names[i]!r}: placement {pl!r} must be identity, auto or "
                                 "{mirror, rotate_deg, translate_mm}")
            if pl == "auto" and i == 0:
                raise InputError(f"assembly part {names[i]!r}: the first part is the reference and cannot be "
                                 "placed automatically; give it placement identity (or a manual placement)")
            kinds.append(pl)
        elif isinstance(pl, dict):
            unknown = set(pl) - {"mirror", "rotate_deg", "translate_mm"}
            if unknown:
                raise InputError(f"assembly part {names[i]!r}: unknown placement keys {sorted(unknown)}")
            kinds.append("manual")
        else:
            raise InputError(f"assembly part {names[i]!r}: placement {pl!r} must be identity, auto or a mapping")

    meshes = []
    for i, p in enumerate(parts):
        v, f = read_mesh(Path(p["mesh_ply"]))
        if len(f) == 0:
            raise InputError(f"assembly part {names[i]!r}: mesh {p['mesh_ply']} has no faces")
        meshes.append((v, f))
        log.info("part %d %s: %d vertices, %d faces, placement %s", i, names[i], len(v), len(f), kinds[i])

    ref = parts[0]
    ref_matrix = np.eye(4) if kinds[0] == "identity" else manual_matrix(**_manual_args(ref["placement"]))
    ref_face = None
    records = []
    placed = []
    for i, p in enumerate(parts):
        rec = {"index": i, "name": names[i], "placement": kinds[i], "mesh_ply": str(p["mesh_ply"]),
               "pixel_size_um": float(p["pixel_size_um"]), "slice_spacing_um": float(p["slice_spacing_um"]),
               "colour": _colour(p, i)}
        v, f = meshes[i]
        if kinds[i] == "identity":
            m = np.eye(4)
        elif kinds[i] == "manual":
            rec["manual"] = _manual_args(p["placement"])
            m = manual_matrix(**rec["manual"])
        else:
            if ref_face is None:
                ref_face, ref_next, dropped0 = _first_slices(ref, f"the automatic placement of {names[i]!r}")
                if dropped0:
                    log.warning("part %s: its first slice was dropped by registration; the face match uses the "
                                "first kept slice", names[0])
            face, face_next, dropped0 = _first_slices(p, "its automatic placement")
            if dropped0:
                log.warning("part %s: its first slice was dropped by registration; the face match uses the "
                            "first kept slice", names[i])
            m, auto_rec = _auto_place(ref, p, ref_face, face, meshes[0], meshes[i], gap_mm=gap_mm,
                                      icp_refine=icp_refine, log=log, name=names[i], ref_name=names[0],
                                      ref_next=ref_next, face_next=face_next)
            rec.update(auto_rec)
            m = ref_matrix @ m
        rec["matrix_mm"] = np.asarray(m).tolist()
        pv, pf = transform_mesh(v, f, m)
        rec["vertices"], rec["faces"] = int(len(pv)), int(len(pf))
        rec["bounds_mm"] = [pv.min(axis=0).tolist(), pv.max(axis=0).tolist()]
        placed.append((pv, pf))
        records.append(rec)

    # ------------------------------------------------------------------ outputs
    parts_dir = Path(parts_dir)
    parts_dir.mkdir(parents=True, exist_ok=True)
    for rec, (pv, pf) in zip(records, placed, strict=True):
        path = parts_dir / f"{rec['index']:02d}_{_safe_name(rec['name'])}.ply"
        export_mesh(pv, pf, ply=path)
        rec["placed_ply"] = str(path)
    mesh_parts = [MeshPart(rec["name"], pv, pf, (*rec["colour"], 1.0))
                  for rec, (pv, pf) in zip(records, placed, strict=True)]
    export_glb(mesh_parts, Path(out_glb))
    off = np.cumsum([0] + [len(pv) for pv, _ in placed])
    all_v = np.concatenate([pv for pv, _ in placed])
    all_f = np.concatenate([pf + o for (_, pf), o in zip(placed, off[:-1], strict=True)])
    colours = np.concatenate([np.tile(np.round(np.asarray(rec["colour"]) * 255).astype(np.uint8), (len(pv), 1))
                              for rec, (pv, _) in zip(records, placed, strict=True)])
    export_mesh(all_v, all_f, ply=Path(out_ply), vertex_colours=colours)
    export_mesh(all_v, all_f, stl=Path(out_stl))
    doc = {
        "reference": names[0],
        "gap_mm": gap_mm,
        "icp_refine": bool(icp_refine),
        "units": {"matrix_mm": "4x4 on column vectors (x, y, z, 1) in mm: part frame -> reference frame",
                  "match_2d": "part first-slice pixel q -> reference pixel p = R(angle) diag(-1,1) (s q) + (dx, dy)",
                  "seam": "mm (distances), mm2 (areas)"},
        "bounds_mm": [all_v.min(axis=0).tolist(), all_v.max(axis=0).tolist()],
        "vertices": int(len(all_v)),
        "faces": int(len(all_f)),
        "outputs": {"glb": str(out_glb), "ply": str(out_ply), "stl": str(out_stl), "parts_dir": str(parts_dir)},
        "parts": records,
    }
    write_json(placement_json, doc)
    log.info("assembly: %d parts, %d vertices, %d faces -> %s", len(records), len(all_v), len(all_f), out_glb)
    return doc


def _manual_args(pl: dict) -> dict:
    return {"mirror": pl.get("mirror", "none") or "none",
            "rotate_deg": [float(v) for v in pl.get("rotate_deg", (0.0, 0.0, 0.0))],
            "translate_mm": [float(v) for v in pl.get("translate_mm", (0.0, 0.0, 0.0))]}


def _auto_place(ref, part, ref_face, face, ref_mesh, part_mesh, *, gap_mm, icp_refine, log, name, ref_name,
                ref_next=None, face_next=None):
    """Automatic placement of ``part`` relative to the reference's own frame (``ref_next``,
    ``face_next``: the next registered slices, for the extrapolation of the faces to the
    split; see :func:`match_faces`)."""
    px_r, px_p = float(ref["pixel_size_um"]), float(part["pixel_size_um"])
    dz_r, dz_p = float(ref["slice_spacing_um"]), float(part["slice_spacing_um"])
    channel = ref.get("channel") or "red"  # the volume channel: where the fossil stands out
    if ref_next is None or face_next is None:
        log.info("part %s: no adjacent second registered slice on %s; the face match uses the first slices "
                 "as they are", name, ref_name if ref_next is None else name)
        ref_next = face_next = None
    match = match_faces(ref_face, face, reference_pixel_size_um=px_r, part_pixel_size_um=px_p, channel=channel,
                        reference_next_rgb=ref_next, part_next_rgb=face_next, log=log)
    log.info("part %s onto %s: face match angle %.3f deg, shift (%.2f, %.2f) px, mirror x, NCC %.3f, "
             "second peak ratio %.3f (faces extrapolated %.2f slices towards the split, depth consistency "
             "%.3f; refined NCC %.3f over %d px)", name, ref_name, match.angle_deg, match.dx_px, match.dy_px,
             match.ncc, match.second_peak_ratio, match.extrapolation_slices, match.depth_consistency,
             match.refine_ncc, match.refine_pixels)
    weak = match.ncc < WEAK_NCC or match.second_peak_ratio > AMBIGUOUS_RATIO
    if weak:
        log.warning("part %s: the automatic face match is weak (NCC %.3f, bound %.2f; second peak ratio %.3f, "
                    "bound %.2f): check the assembly and give a manual placement if it is wrong",
                    name, match.ncc, WEAK_NCC, match.second_peak_ratio, AMBIGUOUS_RATIO)
    m = face_to_face_matrix(match.matrix_px, ref_pixel_size_um=px_r, part_pixel_size_um=px_p,
                            ref_slice_spacing_um=dz_r, part_slice_spacing_um=dz_p, gap_mm=gap_mm)
    cross = seam_cross_section(ref_face, face, match.matrix_px, reference_pixel_size_um=px_r,
                               part_pixel_size_um=px_p, channel=channel)
    # walls of both meshes within `band` of the split face
    z_seam = -dz_r / 2000.0
    band = 2.0 * max(dz_r, dz_p) / 1000.0
    ref_xy = _seam_walls(*ref_mesh, z_seam, z_seam + band)
    pv, pf = transform_mesh(*part_mesh, m)
    part_xy = _seam_walls(pv, pf, z_seam - gap_mm - band, z_seam - gap_mm)
    seam_before = seam_distance_mm(ref_xy, part_xy)
    icp = {"applied": False, "requested": bool(icp_refine), "delta_angle_deg": 0.0, "delta_translation_mm": [0.0, 0.0],
           "seam_mismatch_mm_before": seam_before, "seam_mismatch_mm_after": seam_before, "band_mm": band,
           "points": [int(len(ref_xy)), int(len(part_xy))]}
    if icp_refine and len(ref_xy) >= 20 and len(part_xy) >= 20:
        corr, before, after = refine_seam_icp(ref_xy, part_xy)
        dang = math.degrees(math.atan2(corr[1, 0], corr[0, 0]))
        icp.update(delta_angle_deg=dang, delta_translation_mm=corr[:2, 2].tolist(), seam_mismatch_mm_after=after)
        # the correction in the reference's first-slice pixels, composed after the 2D match
        px_mm = px_r / 1000.0
        corr_px = np.diag([1 / px_mm, 1 / px_mm, 1.0]) @ corr @ np.diag([px_mm, px_mm, 1.0])
        ncc_icp = face_ncc(ref_face, face, corr_px @ match.matrix_px, reference_pixel_size_um=px_r,
                           part_pixel_size_um=px_p, channel=channel)
        icp["face_ncc_after"] = ncc_icp
        if np.isfinite(after) and after < before and ncc_icp >= match.ncc - ICP_NCC_TOLERANCE:
            c4 = np.eye(4)
            c4[:2, :2] = corr[:2, :2]
            c4[:2, 3] = corr[:2, 2]
            m = c4 @ m
            icp["applied"] = True
            log.info("part %s: seam ICP applied (%.3f deg, %.4f mm): seam mismatch %.4f -> %.4f mm", name, dang,
                     float(np.linalg.norm(corr[:2, 2])), before, after)
        else:
            log.info("part %s: seam ICP rejected (%.3f deg, %.4f mm; seam mismatch %.4f -> %.4f mm, face NCC "
                     "%.4f -> %.4f)", name, dang, float(np.linalg.norm(corr[:2, 2])), before, after, match.ncc,
                     ncc_icp)
    elif icp_refine:
        log.warning("part %s: too few wall vertices near the seam for ICP (%d, %d); not refined", name,
                    len(ref_xy), len(part_xy))
    seam_final = icp["seam_mismatch_mm_after"] if icp["applied"] else seam_before
    rec = {
        "match_2d": {"angle_deg": match.angle_deg, "dx_px": match.dx_px, "dy_px": match.dy_px, "mirror": "x",
                     "scale": match.scale, "matrix_px": match.matrix_px.tolist(),
                     "reference_pixel_size_um": px_r, "part_pixel_size_um": px_p,
                     "extrapolation_slices": match.extrapolation_slices,
                     "depth_consistency": (match.depth_consistency if np.isfinite(match.depth_consistency)
                                           else None), "refine_ncc": match.refine_ncc,
                     "refine_pixels": match.refine_pixels, "candidates": match.candidates},
        "quality": {"ncc": match.ncc, "coarse_ncc": match.coarse_ncc, "second_peak_ratio": match.second_peak_ratio,
                    "weak": bool(weak), "weak_ncc_below": WEAK_NCC, "ambiguous_ratio_above": AMBIGUOUS_RATIO},
        "seam": {"mismatch_mm": seam_final, "cross_section": cross, "z_mm": z_seam, "gap_mm": gap_mm},
        "icp": icp,
    }
    return m, rec
