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

Face match
----------
:func:`match_faces` finds that match in six steps:

1. Both slices become :func:`face_image` (inverted red, background removed); the part's
   is resampled to the reference's pixel size (:func:`rescale_to_pixel_size`) and
   mirrored (columns reversed) (:func:`_face_pair`).
2. Coarse search on average-downs of about ``coarse_size_px``: every ``coarse_step_deg``
   over 360 degrees, the rotated image is correlated with the reference by masked
   normalised cross-correlation over all shifts (scikit-image's masked FFT correlation,
   overlap at least ``overlap_ratio``); the two images may differ in size
   (:func:`_coarse_search`).
3. The ``n_candidates`` best angle peaks (at least :data:`PEAK_SEPARATION_DEG` apart,
   scoring at least :data:`CANDIDATE_FRACTION` of the best; :func:`_angle_peaks`) are
   refined by maximising the NCC (cubic-spline resampling, Nelder-Mead over the angle
   about the matched pixels' centroid and the shift; :func:`_refine`) on average-downs
   of about :data:`MEDIUM_SIZE_PX`.
4. With the next registered slices (``reference_next_rgb``, ``part_next_rgb``), each is
   then refined at full resolution between the two faces extrapolated linearly to ``e``
   slice spacings in front of their first slices (:func:`face_depth_images`; the same
   ``e`` for both, fitted in ``extrapolation_slices`` with the angle and shift) and
   over the pixels where either first slice shows the fossil (:func:`_structure_mask`
   of both, the part's placed by the medium match; :func:`_extrapolated_match`). The
   first slices are not the split plane but lie one slice spacing apart across it, and
   each shows translucent ghosts of the slices behind it, on opposite sides of the
   split: the fossil's change with depth biases a match of the first slices (mostly its
   angle), and so does the rest of the faces (matrix texture, grains, block edges),
   which differs between the two halves. Extrapolated, both faces stand for the same
   plane. This match is kept only if the two faces change alike with depth
   (:func:`_depth_consistency` at least :data:`DEPTH_CONSISTENCY_MIN`; not so where, say,
   a reduction halo appears in one next slice, or the fossil changes faster than
   linearly from slice to slice).
5. Otherwise (or without the next slices) the whole first-slice face images are
   matched at full resolution, as they are (``e = 0``).
6. The candidate with the best NCC of the two first-slice face images over their whole
   overlap under its full-resolution match wins; that NCC is ``ncc``
   (:func:`_face_match_result`).

Merged model
------------
Each half's own mesh is capped at its first ground slice (``close_boundary``); put face
to face, the two caps would lie inside the fossil and the area would count the split
twice. The reference and its ``auto`` parts are therefore joined in voxel space
(:func:`join_fields`, :func:`join_seams_mesh`): their volumes, normalised about their own
thresholds, go on one grid (the reference's voxels unchanged, each part resampled through
its placement, the slab between the two first slices interpolated between them) and are
meshed once, so the model is one closed surface that is capped only where one face alone
shows fossil. ``placement.json`` ``merged`` gives its area, volume and topology and, per
seam, the cap area of the halves' own meshes that is not in it and that stays.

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
from scipy.optimize import minimize
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from skimage.filters import threshold_otsu
from skimage.registration._masked_phase_cross_correlation import cross_correlate_masked
from skimage.transform import rescale

from grindstack.imaging import average_down, block_origin_mm, read_threshold, to_grey
from grindstack.io import InputError, read_image, read_volume_tiff, registered_stack, write_json
from grindstack.mesh import (
    compact_mesh,
    connected_components,
    face_area_volume,
    level_for,
    mesh_stats,
    mesh_volume,
    point_surface_distances,
)
from grindstack.meshio import MeshPart, export_glb, export_mesh, read_mesh, vertex_normals
from grindstack.palette import palette_colour
from grindstack.params import MeshParams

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
    the triangles so that normals keep pointing out of the material.

    Parameters
    ----------
    verts : ndarray (N, 3)
        Vertices, mm.
    faces : ndarray (M, 3)
        Triangles (vertex indices).
    matrix : ndarray (4, 4)
        Acting on column vectors ``(x, y, z, 1)`` in mm.
    """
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

    Parameters
    ----------
    rgb : ndarray (h, w, 3) or (h, w)
        A registered slice (uint8/uint16 or float 0..1).
    channel : str or sequence of 3 floats
        The grey channel (:func:`grindstack.imaging.to_grey`).
    smooth_sigma_px : float
        Gaussian smoothing (px); 0 = none.
    background_sigma_px : float, optional
        Gaussian (px) of the background removed.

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

    Parameters
    ----------
    rgb, next_rgb : ndarray (h, w, 3)
        The first registered slice and the next one (one slice spacing deeper), one size.
    channel, smooth_sigma_px, background_sigma_px
        As :func:`face_image` (px).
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

    Parameters
    ----------
    image : ndarray (h, w) or (h, w, c)
    from_um, to_um : float
        Pixel sizes (µm) of the image and of the result.

    Returns
    -------
    image : ndarray
        Resampled, in the input dtype (the input itself if the sizes are equal).
    matrix : ndarray (3, 3)
        Source pixel ``(x, y, 1)`` -> resampled pixel coordinates (rescale aligns pixel
        edges: ``x' = (x + 0.5) * w' / w - 0.5``).
    """
    factor = float(from_um) / float(to_um)
    if abs(factor - 1.0) < 1e-9:
        return image, np.eye(3)
    out = rescale(image, factor, order=1, anti_aliasing=factor < 1, preserve_range=True).astype(image.dtype)
    sx, sy = out.shape[1] / image.shape[1], out.shape[0] / image.shape[0]
    return out, np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def warp_image(image: np.ndarray, out_to_in_xy: np.ndarray, out_shape, *, order: int = 1, cval: float = 0.0,
               prefiltered: bool = False) -> np.ndarray:
    """Resample ``image`` at ``A(p)`` for every output pixel ``p = (x, y)``, where ``A`` is
    the 3x3 matrix ``out_to_in_xy`` (scipy ``affine_transform``; row/column order handled).

    Parameters
    ----------
    image : ndarray (h, w)
    out_to_in_xy : ndarray (3, 3)
        Output pixel ``(x, y, 1)`` -> input pixel (x the column, y the row).
    out_shape : (rows, columns)
    order : int
        Spline order of the interpolation.
    cval : float
        Value outside the input.
    prefiltered : bool
        ``image`` already holds the spline coefficients (:func:`scipy.ndimage.spline_filter`).
    """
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
    channel="red", coarse_size_px: int = 100, coarse_step_deg: float = 2.0, overlap_ratio: float = 0.3,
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
             reference_pixel_size_um: float, part_pixel_size_um: float, channel="red") -> float:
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
                       reference_pixel_size_um: float, part_pixel_size_um: float, channel="red") -> dict:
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


# ============================================================================ seam (meshes)


def _seam_walls(verts, faces, z_lo, z_hi, max_abs_nz=0.8):
    """``(x, y)`` of the wall vertices (not the flat caps) with ``z_lo <= z <= z_hi``."""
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
    correction (in mm, acting on ``(x, y, 1)``), and the seam distance before and after.

    Parameters
    ----------
    ref_xy, part_xy : ndarray (N, 2)
        Wall points (mm) of the reference and of the placed part near the seam.
    iterations : int
        At most this many ICP steps.
    reject_factor : float
        Pairs farther apart than this times the median pair distance are left out.
    """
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


# ============================================================================ seam join (volumes)


#: A face of a part's mesh near its split face with ``|n_z|`` above this is part of its cap.
CAP_MIN_ABS_NZ = 0.9
#: The joined model's volume may differ from the parts' sum (plus the gap filled) by this
#: fraction of the sum plus :data:`JOIN_SLAB_FRACTION` of a slab of the seam's fossil area.
JOIN_VOLUME_TOLERANCE = 0.03
JOIN_SLAB_FRACTION = 1.0


@dataclass
class SeamField:
    """A part's volume as a field for the seam join: ``(V - level) / scale`` (float32,
    ``(z, y, x)``), so the part's surface is the field's level 0; voxel ``(k, j, i)``'s
    centre is at ``origin_mm + (i * sx, j * sy, k * sz)`` in the part's mesh frame."""

    field: np.ndarray
    spacing_mm_zyx: tuple[float, float, float]
    origin_mm_xyz: tuple[float, float, float]
    level: float
    scale: float
    pad: float


def seam_field(volume: np.ndarray, threshold: float, spacing_um_zyx, origin_mm_xyz=(0.0, 0.0, 0.0)) -> SeamField:
    """The normalised field of one part's volume (see :class:`SeamField`).

    The level is the one the part's own mesh used (:func:`grindstack.mesh.level_for`);
    the scale is half the difference of the median grey above and below it, so that
    the fossil is near +1 and the matrix near -1 in every part (an affine map: the
    surface within each part lies exactly where its own mesh put it; only across the
    split, where the field is interpolated between the two parts' first slices, does the
    scale matter). ``pad`` is the field's minimum (the background that
    :func:`grindstack.mesh.isosurface` pads with).

    Parameters
    ----------
    volume : ndarray (z, y, x)
        The part's grey volume.
    threshold : float
        The grey level its own mesh used.
    spacing_um_zyx : (sz, sy, sx)
        Voxel spacing, µm.
    origin_mm_xyz : (x, y, z)
        Voxel ``(0, 0, 0)``'s centre in the part's mesh frame, mm.
    """
    vol = np.asarray(volume)
    level = level_for(vol, float(threshold))
    sample = vol[:, ::2, ::2].astype(np.float32).ravel()
    above, below = sample[sample > level], sample[sample <= level]
    scale = 0.5 * (float(np.median(above)) - float(np.median(below))) if len(above) and len(below) else 0.0
    if not np.isfinite(scale) or scale <= 0:
        scale = max(abs(level), 1.0)
    field = (vol.astype(np.float32) - np.float32(level)) / np.float32(scale)
    vmin, vmax = float(field.min()), float(field.max())
    pad = vmin if vmin < 0 else -vmax  # as isosurface: the minimum, or mirrored about the level
    sz, sy, sx = (float(s) / 1000.0 for s in spacing_um_zyx)
    return SeamField(field, (sz, sy, sx), tuple(float(o) for o in origin_mm_xyz), float(level), float(scale),
                     float(pad))


def _check_face_to_face(matrix: np.ndarray, name: str) -> None:
    m = np.asarray(matrix, float)
    if not (np.allclose(m[2, :3], [0.0, 0.0, -1.0], atol=1e-9) and np.allclose(m[:2, 2], 0.0, atol=1e-9)
            and np.allclose(m[3], [0, 0, 0, 1])):
        raise InputError(f"assembly part {name!r}: the seam join needs a face-to-face placement (turned over "
                         f"about an in-plane axis, z' = c - z), not {m.tolist()}")


def _first_slice_z_mm(part: SeamField, matrix: np.ndarray, ref: SeamField) -> float:
    """z (mm, the reference's frame) of a part's first slice placed by ``matrix``
    (``z' = c - z``); an error unless it lies below the reference's first slice."""
    z0p = float(matrix[2, 3]) - part.origin_mm_xyz[2]
    oz = ref.origin_mm_xyz[2]
    if z0p >= oz - 1e-9:
        raise InputError(f"the seam join: a part's first slice (z = {z0p:.4f} mm) is not below the "
                         f"reference's (z = {oz:.4f} mm): the placement does not put the halves face to face")
    return z0p


def _placed_box_voxels(part: SeamField, matrix: np.ndarray, ref: SeamField):
    """``(lo, hi)``: the in-plane box of the part's voxels above its level (any slice),
    placed by ``matrix``, in the reference's voxel indices ``(i, j)`` (floor, ceil); None
    if the part has no such voxel."""
    occ = np.argwhere(np.any(part.field > 0, axis=0))
    if len(occ) == 0:
        return None
    _, psy, psx = part.spacing_mm_zyx
    pox, poy, _ = part.origin_mm_xyz
    _, sy, sx = ref.spacing_mm_zyx
    ox, oy, _ = ref.origin_mm_xyz
    (r0, c0), (r1, c1) = occ.min(axis=0), occ.max(axis=0)
    corners = np.array([[c0, r0], [c1, r0], [c0, r1], [c1, r1]], float) * [psx, psy] + [pox, poy]
    xy = corners @ matrix[:2, :2].T + matrix[:2, 3]
    return np.floor((xy.min(axis=0) - [ox, oy]) / [sx, sy]), np.ceil((xy.max(axis=0) - [ox, oy]) / [sx, sy])


def _deepest_grid_slice(part: SeamField, z0p: float, ref: SeamField) -> int:
    """The reference grid's slice index (0 = the reference's first slice, negative below)
    at or below the background slice beyond the part's last one (its first at ``z0p`` mm)."""
    z_deep = z0p - part.field.shape[0] * part.spacing_mm_zyx[0]
    return int(math.floor((z_deep - ref.origin_mm_xyz[2]) / ref.spacing_mm_zyx[0] + 1e-9))


@dataclass(frozen=True)
class _JoinGrid:
    """The joined field's grid: index ``(i0, j0, k_min)`` of its voxel ``(0, 0, 0)`` on the
    reference's grid, its size ``(ni, nj, nk)`` and per part ``(matrix, z of its first
    slice in mm)`` (None for a part with no voxel above its level)."""

    i0: int
    j0: int
    k_min: int
    ni: int
    nj: int
    nk: int
    placements: list


def _join_grid(ref: SeamField, parts: list[tuple[SeamField, np.ndarray]], margin: int) -> _JoinGrid:
    """The grid of :func:`join_fields`: the reference's voxels, extended in-plane to each
    part's placed box (plus ``margin`` voxels) and in z down to below each part's last slice."""
    nzr, nyr, nxr = ref.field.shape
    lo, hi = np.array([0.0, 0.0]), np.array([nxr - 1.0, nyr - 1.0])
    k_min = 0
    placements = []
    for p, m in parts:
        m = np.asarray(m, float)
        z0p = _first_slice_z_mm(p, m, ref)
        box = _placed_box_voxels(p, m, ref)
        if box is None:
            placements.append(None)
            continue
        lo, hi = np.minimum(lo, box[0]), np.maximum(hi, box[1])
        k_min = min(k_min, _deepest_grid_slice(p, z0p, ref))
        placements.append((m, z0p))
    i0, j0 = int(lo[0]) - margin, int(lo[1]) - margin
    return _JoinGrid(i0=i0, j0=j0, k_min=k_min, ni=int(hi[0]) + margin - i0 + 1, nj=int(hi[1]) + margin - j0 + 1,
                     nk=nzr - k_min, placements=placements)


def _grid_to_part_rc(matrix: np.ndarray, part: SeamField, x0_mm: float, y0_mm: float, sx_mm: float,
                     sy_mm: float) -> np.ndarray:
    """3x3: ``(row, column)`` of the joined grid (voxel ``(0, 0)`` at ``(x0_mm, y0_mm)``,
    spacing ``sx_mm``, ``sy_mm``) -> ``(row, column)`` of the part's slices, through the
    in-plane part of ``matrix`` (part frame -> reference frame, mm)."""
    m = matrix
    _, psy, psx = part.spacing_mm_zyx
    pox, poy, _ = part.origin_mm_xyz
    # output (i, j) -> reference (x, y) mm -> part (x, y) mm -> part (column, row)
    grid = np.array([[sx_mm, 0.0, x0_mm], [0.0, sy_mm, y0_mm], [0.0, 0.0, 1.0]])
    inv = np.linalg.inv(np.array([[m[0, 0], m[0, 1], m[0, 3]], [m[1, 0], m[1, 1], m[1, 3]], [0.0, 0.0, 1.0]]))
    pix = np.array([[1.0 / psx, 0.0, -pox / psx], [0.0, 1.0 / psy, -poy / psy], [0.0, 0.0, 1.0]])
    swap = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return swap @ pix @ inv @ grid @ swap


def _part_plane_sampler(part_field: np.ndarray, grid_to_part_rc: np.ndarray, shape_yx, pad: float):
    """``plane(s)``: the part's slice ``s`` resampled onto the joined grid's plane (bilinear,
    ``pad`` outside it), the last three kept."""
    cache: dict[int, np.ndarray] = {}
    h = grid_to_part_rc

    def plane(s: int) -> np.ndarray:
        if s not in cache:
            if len(cache) > 2:
                cache.pop(min(cache))
            cache[s] = ndi.affine_transform(part_field[s], h[:2, :2], offset=h[:2, 2], output_shape=shape_yx,
                                            order=1, mode="grid-constant", cval=pad)
        return cache[s]

    return plane


def _slab_weight(z_mm: float, z_ref_first_mm: float, z_part_first_mm: float) -> float:
    """Weight of the reference's first slice at ``z_mm`` between the two first slices
    (1 at the reference's, 0 at the part's; the part's weight is 1 minus it)."""
    return (z_mm - z_part_first_mm) / (z_ref_first_mm - z_part_first_mm)


def _interpolated_part_slice(s: float, n_slices: int, plane, pad: float):
    """The part's field at fractional slice index ``0 <= s < n_slices`` (linear between
    slices; beyond the last one towards the background ``pad``)."""
    s0 = min(int(math.floor(s + 1e-9)), n_slices - 1)
    t = s - s0
    nxt = plane(s0 + 1) if s0 + 1 < n_slices else pad
    return plane(s0) if t < 1e-9 else (1.0 - t) * plane(s0) + t * nxt


def _join_part(field: np.ndarray, k_ref: int, ref: SeamField, part: SeamField, matrix: np.ndarray, z0p: float,
               xy0_mm: tuple[float, float], pad: float) -> dict:
    """Put one part into the joined ``field`` below the reference's first slice (grid slice
    ``k_ref``), by the maximum; its first slice is at ``z0p`` mm. Returns its seam record."""
    sz, sy, sx = ref.spacing_mm_zyx
    oz = ref.origin_mm_xyz[2]
    psz, npz = part.spacing_mm_zyx[0], part.field.shape[0]
    plane = _part_plane_sampler(part.field, _grid_to_part_rc(matrix, part, *xy0_mm, sx, sy), field.shape[1:], pad)
    first = plane(0)
    ref_first = field[k_ref].copy()
    for k in range(k_ref - 1, -1, -1):
        z = oz + (k - k_ref) * sz
        s = (z0p - z) / psz  # the part's (fractional) slice index at this grid slice
        if s < 0:  # between the two first slices: interpolated between them
            w = _slab_weight(z, oz, z0p)
            val = w * ref_first + (1.0 - w) * first
        elif s < npz - 1e-9:  # within the part, or between its last slice and the background beyond
            val = _interpolated_part_slice(s, npz, plane, pad)
        else:
            continue
        np.maximum(field[k], val, out=field[k])
    return {"ref_first": ref_first > 0, "part_first": first > 0, "z_ref_first_mm": oz, "z_part_first_mm": z0p,
            "z_split_mm": 0.5 * (oz + z0p), "gap_filled_mm": (oz - z0p) - 0.5 * (sz + psz)}


def join_fields(ref: SeamField, parts: list[tuple[SeamField, np.ndarray]], *, margin: int = 1) -> dict:
    """One field on the reference's voxel grid holding the reference and the parts
    placed face to face with it, so that the two halves of a split are meshed as one.

    Parameters
    ----------
    ref : SeamField
        The reference part (slices ``k >= 0`` of the output grid are its slices, exactly).
    parts : list of (SeamField, matrix)
        Parts placed face to face with the reference: ``matrix`` (4x4, mm) maps the
        part's mesh frame into the reference's own frame, ``z' = c - z`` with an in-plane
        rigid (mirrored) motion (what :func:`face_to_face_matrix` and the seam ICP give).
    margin : int
        Background voxels added around the parts' boxes in-plane.

    Returns
    -------
    dict
        ``field`` (float32 ``(z, y, x)``, level 0), ``spacing_mm_zyx`` (the reference's),
        ``origin_mm_xyz`` (voxel ``(0, 0, 0)``'s centre in the reference's frame), ``pad``,
        ``grid_index0`` (that voxel's index on the reference's grid), ``seams``: per part
        (None if it has no voxel above its level) the first slices' fossil masks on the
        output grid at the split (``ref_first``, ``part_first``; bool ``(y, x)``), the z
        of both first slices, ``z_split_mm`` (midway between them) and the gap filled.

    Notes
    -----
    The grid keeps the reference's voxels where they are (x, y and z spacing and phase);
    each part's slices are resampled onto it in-plane (bilinear, through the placement)
    and interpolated linearly in z where the grid's slices fall between the part's. Grid
    slices between the two first slices are interpolated linearly between the reference's
    first slice and the part's, as marching cubes interpolates between neighbouring
    slices: the halves are joined where both show fossil, and where only one does its
    surface closes in the gap (the cap that stays). Outside a part's volume the field is
    the background (``pad``), so its crop's sides and last slice are capped as in its own
    mesh. Several parts are combined by their maximum (the union of the solids).
    """
    sz, sy, sx = ref.spacing_mm_zyx
    ox, oy, oz = ref.origin_mm_xyz
    nzr, nyr, nxr = ref.field.shape
    pad = float(min([ref.pad] + [p.pad for p, _ in parts]))
    g = _join_grid(ref, parts, margin)
    field = np.full((g.nk, g.nj, g.ni), pad, np.float32)
    kr = -g.k_min  # grid slice of the reference's slice 0
    field[kr:, -g.j0 : -g.j0 + nyr, -g.i0 : -g.i0 + nxr] = ref.field
    x0, y0 = ox + g.i0 * sx, oy + g.j0 * sy
    seams = [None if pl is None else _join_part(field, kr, ref, p, *pl, (x0, y0), pad)
             for (p, _), pl in zip(parts, g.placements, strict=True)]
    return {"field": field, "spacing_mm_zyx": (sz, sy, sx), "origin_mm_xyz": (x0, y0, oz + g.k_min * sz),
            "pad": pad, "seams": seams, "grid_index0": (g.i0, g.j0, g.k_min)}


def cap_faces(verts: np.ndarray, faces: np.ndarray, z_face_mm: float, band_mm: float, facing: int) -> np.ndarray:
    """Faces of a part's mesh that cap it at its split face: centroid within ``band_mm``
    of ``z_face_mm`` and unit normal ``facing * n_z > CAP_MIN_ABS_NZ`` (``facing`` -1: the
    cap looks down, towards ``-z``; +1: up). Returns a boolean mask over the faces.

    Parameters
    ----------
    verts : ndarray (N, 3)
        Vertices, mm.
    faces : ndarray (M, 3)
    z_face_mm : float
        The split face's z, mm.
    band_mm : float
        Half-depth of the band around it, mm.
    facing : {-1, +1}
        Which way the cap looks.
    """
    v = np.asarray(verts, float)
    f = np.asarray(faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    ln = np.linalg.norm(n, axis=1)
    nz = np.divide(n[:, 2], ln, out=np.zeros(len(f)), where=ln > 0)
    zc = (a[:, 2] + b[:, 2] + c[:, 2]) / 3.0
    return (np.abs(zc - z_face_mm) <= band_mm) & (facing * nz > CAP_MIN_ABS_NZ)


def _cap_accounting(verts, faces, z_face_mm, band_mm, facing, other_first, grid) -> dict:
    """Area (mm²) of a part's cap faces that face the other half's fossil (``other_first``:
    its first slice's fossil mask on the joined grid ``(x0, y0, sx, sy)``) and of those
    that do not, with the removed ones' bounding box (mm)."""
    sel = cap_faces(verts, faces, z_face_mm, band_mm, facing)
    area, _ = face_area_volume(np.asarray(verts, float), np.asarray(faces, np.int64)[sel])
    cen = np.asarray(verts, float)[np.asarray(faces, np.int64)[sel]].mean(axis=1)
    x0, y0, sx, sy = grid
    ii = np.rint((cen[:, 0] - x0) / sx).astype(np.int64)
    jj = np.rint((cen[:, 1] - y0) / sy).astype(np.int64)
    inside = (ii >= 0) & (jj >= 0) & (ii < other_first.shape[1]) & (jj < other_first.shape[0])
    facing_other = np.zeros(len(cen), bool)
    facing_other[inside] = other_first[jj[inside], ii[inside]]
    removed = cen[facing_other]
    return {"cap_faces": int(sel.sum()), "cap_area_mm2": float(area.sum()),
            "removed_mm2": float(area[facing_other].sum()), "kept_mm2": float(area[~facing_other].sum()),
            "removed_bbox_mm": ([removed.min(axis=0).tolist(), removed.max(axis=0).tolist()] if len(removed)
                                else None)}


def _keep_parts_pieces(verts, faces, part_meshes, tol_mm: float, log):
    """Keep the components of the joined mesh that lie on the parts' own meshes (median
    vertex distance to them at most ``tol_mm``): the pieces the parts' island rules kept.
    Returns ``(verts, faces, report)``; the dropped pieces are counted and logged."""
    n, lab = connected_components(verts, faces)
    if n <= 1:
        return verts, faces, {"components": int(n), "dropped": 0, "dropped_volume_mm3": 0.0, "tolerance_mm": tol_mm}
    off = np.cumsum([0] + [len(v) for v, _ in part_meshes])
    pv = np.concatenate([np.asarray(v, float) for v, _ in part_meshes])
    pf = np.concatenate([np.asarray(f, np.int64) + o for (_, f), o in zip(part_meshes, off[:-1], strict=True)])
    d = point_surface_distances(verts, pv, pf)
    vlab = np.full(len(verts), -1, np.int64)
    vlab[faces.reshape(-1)] = np.repeat(lab, 3)
    med = np.array([np.median(d[vlab == c]) for c in range(n)])
    keep = med <= tol_mm
    _, vol = _face_area_volume_of_each(verts, faces)
    comp_vol = np.bincount(lab, weights=vol, minlength=n)
    dropped = np.flatnonzero(~keep)
    rep = {"components": int(n), "kept": int(keep.sum()), "dropped": int(len(dropped)),
           "dropped_volume_mm3": float(np.abs(comp_vol[dropped]).sum()),
           "largest_dropped_mm3": sorted((float(abs(x)) for x in comp_vol[dropped]), reverse=True)[:5],
           "tolerance_mm": tol_mm}
    if len(dropped):
        log.info("seam join: %d of %d pieces of the joined mesh (%.4g mm³ in all, the largest %s mm³) are not in "
                 "the parts' own meshes (their island rules removed them) and are left out; %d kept", len(dropped), n,
                 rep["dropped_volume_mm3"], ", ".join(f"{x:.3g}" for x in rep["largest_dropped_mm3"]),
                 int(keep.sum()))
    v2, f2 = compact_mesh(verts, faces[keep[lab]])
    # and the other way round: every piece of the parts' meshes must be in the joined model
    missing, missing_vol = 0, 0.0
    for pv_, pf_ in part_meshes:
        pf_ = np.asarray(pf_, np.int64)
        m, plab = connected_components(pv_, pf_)
        dp = point_surface_distances(pv_, v2, f2)
        pvl = np.full(len(pv_), -1, np.int64)
        pvl[pf_.reshape(-1)] = np.repeat(plab, 3)
        _, pvol = _face_area_volume_of_each(pv_, pf_)
        cvol = np.bincount(plab, weights=pvol, minlength=m)
        for c in range(m):
            if np.median(dp[pvl == c]) > tol_mm and abs(cvol[c]) > 0:
                missing += 1
                missing_vol += float(abs(cvol[c]))
    rep.update(parts_pieces_missing=missing, parts_pieces_missing_volume_mm3=missing_vol)
    if missing:
        log.warning("seam join: %d piece(s) of the parts' own meshes (%.4g mm³ in all) are not in the joined model "
                    "(below the island limits after the counterpart's resampling); they are in parts/", missing,
                    missing_vol)
    return v2, f2, rep


def _face_area_volume_of_each(verts, faces):
    return face_area_volume(np.asarray(verts, float), np.asarray(faces, np.int64))


def _face_area_volume_of(verts, faces) -> tuple[float, float]:
    """Total area (mm²) and enclosed volume (mm³) of a mesh."""
    a, v = face_area_volume(np.asarray(verts, float), np.asarray(faces, np.int64))
    return float(a.sum()), float(v.sum())


def _check_join(report: dict, own_meshes: dict, names: list[str], log) -> None:
    """Plausibility of the joined model against the parts' own meshes (adds the figures
    to ``report["check"]``): its volume must be their sum plus the gap it filled, within
    :data:`JOIN_VOLUME_TOLERANCE` of the sum plus :data:`JOIN_SLAB_FRACTION` of a slice
    spacing's slab of the split faces' fossil (where the halves' surfaces close across
    the split, their own caps and the joined model's lie up to a slab apart); otherwise
    the placement or the volumes do not belong together (an error). Not watertight is a
    warning."""
    st = report["stats"]
    idx = sorted(own_meshes)
    areas, vols = zip(*(_face_area_volume_of(*own_meshes[i]) for i in idx), strict=True)
    dz = report["field"]["spacing_mm_zyx"][0]
    fill = sum(s.get("fossil_on_both_faces_mm2", 0.0) * s.get("gap_filled_mm", 0.0) for s in report["seams"])
    union = sum(s.get("fossil_on_both_faces_mm2", 0.0) + s.get("fossil_on_reference_face_only_mm2", 0.0)
                + s.get("fossil_on_part_face_only_mm2", 0.0) for s in report["seams"])
    expected = float(sum(vols)) + fill
    bound = JOIN_VOLUME_TOLERANCE * abs(float(sum(vols))) + JOIN_SLAB_FRACTION * union * dz
    removed = sum(s.get("cap_area_removed_mm2", 0.0) for s in report["seams"])
    report["check"] = {"parts_volume_mm3": list(vols), "parts_area_mm2": list(areas), "gap_fill_mm3": fill,
                       "expected_volume_mm3": expected, "volume_mm3": st["volume_mm3"],
                       "volume_difference_mm3": st["volume_mm3"] - expected, "volume_bound_mm3": bound,
                       "parts_area_less_removed_caps_mm2": float(sum(areas)) - removed, "area_mm2": st["area_mm2"]}
    log.info("seam join: joined model %.4g mm³, %.4g mm² (parts %s: %.4g mm³, %.4g mm² less %.4g mm² of facing "
             "caps = %.4g mm²), watertight=%s, %d component(s)", st["volume_mm3"], st["area_mm2"],
             "+".join(names[i] for i in idx), float(sum(vols)), float(sum(areas)), removed,
             float(sum(areas)) - removed, st["watertight"], st["components"])
    if abs(st["volume_mm3"] - expected) > bound:
        raise InputError(f"assembly {'+'.join(names[i] for i in idx)}: the joined model encloses "
                         f"{st['volume_mm3']:.4g} mm³, the parts' own meshes {sum(vols):.4g} mm³ plus "
                         f"{fill:.4g} mm³ of gap filled (difference {st['volume_mm3'] - expected:.4g} mm³, limit "
                         f"{bound:.4g} mm³): the halves overlap or the volumes are not the ones meshed; check "
                         "the placement (placement.json, merged.glb) and the parts' volumes and thresholds")
    if not st["watertight"]:
        log.warning("seam join: the joined model is not watertight (%d boundary edges, %d non-manifold edges, %d "
                    "non-manifold vertices)", st["boundary_edges"], st["non_manifold_edges"],
                    st["non_manifold_vertices"])


def _load_seam_field(part: dict, name: str) -> SeamField:
    """The :class:`SeamField` of an assembly part from its ``volume_tif`` and ``threshold``
    (a number) or ``threshold_json``; the volume's averaged-down origin from its JSON sidecar."""
    tif = part.get("volume_tif")
    if tif is None or not Path(tif).is_file():
        raise InputError(f"assembly part {name!r}: volume {tif} does not exist; the seam join meshes the halves "
                         "from their volumes (run the volume rule, or pass join_seams=False)")
    if part.get("threshold") is not None:
        thr = float(part["threshold"])
    elif part.get("threshold_json") is not None:
        thr = read_threshold(Path(part["threshold_json"]))
    else:
        raise InputError(f"assembly part {name!r}: no threshold (threshold or threshold_json) for the seam join")
    vol, spacing_um = read_volume_tiff(Path(tif))
    return seam_field(vol, thr, spacing_um, block_origin_mm(Path(tif).with_suffix(".json"), spacing_um))


def _mesh_kwargs(mesh_params: dict | None, log) -> dict:
    """The keys of ``mesh_params`` (the ``mesh`` config) that :class:`grindstack.params.MeshParams` has."""
    params = dict(mesh_params or {})
    accepted = set(MeshParams().as_dict())
    unknown = sorted(set(params) - accepted)
    if unknown:
        log.info("seam join: mesh keys not used by the joined mesh: %s", ", ".join(unknown))
    kw = {k: v for k, v in params.items() if k in accepted}
    kw["close_boundary"] = True
    return kw


def _joined_mesh_kwargs(mesh_params: dict | None, log) -> tuple[dict, dict]:
    """``(kwargs, relative)``: the :func:`grindstack.mesh.mesh_volume` keywords of the joined
    mesh and the relative island rules they switch off.

    The island rules relative to the largest piece (a fraction of it, the N largest) would
    judge the joined fossil, larger than either half, and drop pieces the parts' meshes
    keep: they are off here, and the joined model keeps the pieces the parts' meshes keep.
    The absolute ones are halved (the counterpart's resampling smooths a piece near the
    limit below it); the pieces the parts' meshes do not have are left out afterwards."""
    kw = _mesh_kwargs(mesh_params, log)
    relative = {k: kw[k] for k in ("min_island_fraction", "keep_largest") if kw.get(k)}
    kw.update({k: 0 for k in relative})
    for k in ("min_island_mm3", "min_island_voxels", "min_island_faces"):
        if kw.get(k):
            kw[k] = type(kw[k])(kw[k] / 2)
    return kw, relative


def _vertex_part_labels(verts: np.ndarray, z_split_mm: float, part_indices: list[int],
                        part_verts: list[np.ndarray]) -> np.ndarray:
    """Per vertex the index of the part it belongs to: the reference (0) at or above
    ``z_split_mm``, else the part (``part_indices``) whose own mesh's vertices
    (``part_verts``, the reference's frame) are nearest."""
    labels = np.zeros(len(verts), np.int64)
    below = verts[:, 2] < z_split_mm
    if below.any():
        trees = [cKDTree(pv) for pv in part_verts]
        d = np.stack([t.query(verts[below])[0] for t in trees])
        labels[below] = np.asarray(part_indices)[np.argmin(d, axis=0)]
    return labels


def _fossil_bbox_mm(fossil: np.ndarray, grid, z_mm: float) -> list[list[float]]:
    """Bounding box ``[[x, y, z], [x, y, z]]`` (mm) of a non-empty mask on the joined grid
    ``(x0, y0, sx, sy)`` (mm) at height ``z_mm``."""
    jj, ii = np.nonzero(fossil)
    return [[float(grid[0] + ii.min() * grid[2]), float(grid[1] + jj.min() * grid[3]), z_mm],
            [float(grid[0] + ii.max() * grid[2]), float(grid[1] + jj.max() * grid[3]), z_mm]]


def _seam_record(seam: dict, ref_mesh, part_mesh, ref_dz_mm: float, part_dz_mm: float, grid, names, log) -> dict:
    """The report of one seam (logged): the fossil area (mm²) on both first slices and on
    one only, and each half's cap that faces the other half's fossil (removed) or not
    (kept). ``grid``: ``(x0, y0, sx, sy)`` mm of the joined grid; ``names``: (reference, part)."""
    ref_name, nm = names
    px2 = grid[2] * grid[3]
    a, b = seam["ref_first"], seam["part_first"]
    band = max(ref_dz_mm, part_dz_mm)
    ref_cap = _cap_accounting(*ref_mesh, seam["z_ref_first_mm"] - ref_dz_mm / 2, band, -1, b, grid)
    part_cap = _cap_accounting(*part_mesh, seam["z_part_first_mm"] + part_dz_mm / 2, band, +1, a, grid)
    both = a & b
    rec = {"part": nm, "z_split_mm": seam["z_split_mm"],
           "z_first_slices_mm": [seam["z_ref_first_mm"], seam["z_part_first_mm"]],
           "gap_filled_mm": seam["gap_filled_mm"],
           "fossil_on_both_faces_mm2": float(both.sum() * px2),
           "fossil_on_reference_face_only_mm2": float((a & ~b).sum() * px2),
           "fossil_on_part_face_only_mm2": float((b & ~a).sum() * px2),
           "caps": {ref_name: ref_cap, nm: part_cap},
           "cap_area_removed_mm2": ref_cap["removed_mm2"] + part_cap["removed_mm2"],
           "cap_area_kept_mm2": ref_cap["kept_mm2"] + part_cap["kept_mm2"]}
    if both.any():
        rec["overlap_bbox_mm"] = _fossil_bbox_mm(both, grid, seam["z_split_mm"])
    _log_seam(rec, ref_cap, part_cap, ref_name, log)
    return rec


def _log_seam(rec: dict, ref_cap: dict, part_cap: dict, ref_name: str, log) -> None:
    """Log one seam record of :func:`_seam_record` with the two halves' caps."""
    nm = rec["part"]
    log.info("seam %s | %s at z = %.4f mm: fossil on both faces %.4g mm² (joined: the facing caps, %.4g mm² of "
             "%s's and %.4g mm² of %s's, are not in the merged model), on one face only %.4g + %.4g mm² (capped: "
             "%.4g mm² of caps kept)", ref_name, nm, rec["z_split_mm"], rec["fossil_on_both_faces_mm2"],
             ref_cap["removed_mm2"], ref_name, part_cap["removed_mm2"], nm,
             rec["fossil_on_reference_face_only_mm2"], rec["fossil_on_part_face_only_mm2"], rec["cap_area_kept_mm2"])


def _seam_records(j: dict, joined, fields, own_meshes, ref_name: str, log) -> list[dict]:
    """The seam reports of :func:`join_seams_mesh`, one per joined part, logged."""
    sz, sy, sx = j["spacing_mm_zyx"]
    grid = (j["origin_mm_xyz"][0], j["origin_mm_xyz"][1], sx, sy)
    seams = []
    for (i, _, nm, _), (pf, _), s in zip(joined, fields, j["seams"], strict=True):
        if s is None:
            seams.append({"part": nm, "overlap_mm2": 0.0, "note": "the part has no voxel above its threshold"})
            continue
        seams.append(_seam_record(s, own_meshes[0], own_meshes[i], sz, pf.spacing_mm_zyx[0], grid, (ref_name, nm),
                                  log))
    return seams


def join_seams_mesh(ref_part: dict, ref_name: str, joined: list[tuple[int, dict, str, np.ndarray]], own_meshes,
                    *, mesh_params: dict | None, log) -> tuple:
    """Mesh the reference and the parts placed face to face with it as one closed surface.

    Parameters
    ----------
    ref_part : dict
        The reference part (``volume_tif`` and ``threshold`` or ``threshold_json``).
    ref_name : str
    joined : list of (index, part, name, matrix)
        The parts joined to it, ``matrix`` (4x4, mm) into the reference's own frame.
    own_meshes : dict
        The parts' meshes ``(verts, faces)`` (mm) in the reference's own frame, by index,
        0 the reference.
    mesh_params : dict or None
        The ``mesh`` config (:func:`_joined_mesh_kwargs`).
    log : logging.Logger

    Returns
    -------
    tuple
        ``(verts, faces, labels, report)`` in the reference's own frame, ``labels`` per
        vertex the index of the part it belongs to; ``report`` per seam (positions and
        boxes in mm in the reference's own frame): the fossil area on both first slices
        and on one only, and per half the area of its own mesh's cap that faces the other
        half's fossil (``removed_mm2``: not in the joined model) and that does not
        (``kept_mm2``).
    """
    t0 = time.perf_counter()
    ref = _load_seam_field(ref_part, ref_name)
    fields = []
    for _, p, nm, m in joined:
        _check_face_to_face(m, nm)
        fields.append((_load_seam_field(p, nm), m))
    j = join_fields(ref, fields)
    sz, sy, sx = j["spacing_mm_zyx"]
    log.info("seam join: one field of %s voxels (z, y, x) at %.4g x %.4g x %.4g mm from %s and %s",
             "x".join(str(s) for s in j["field"].shape), sz, sy, sx, ref_name, ", ".join(nm for _, _, nm, _ in joined))
    kw, relative = _joined_mesh_kwargs(mesh_params, log)
    v, f, _ = mesh_volume(j["field"], 0.0, tuple(1000.0 * s for s in j["spacing_mm_zyx"]), MeshParams(**kw), log=log)
    v = v + np.asarray(j["origin_mm_xyz"])
    del j["field"]
    v, f, islands = _keep_parts_pieces(v, f, [own_meshes[0]] + [own_meshes[i] for i, _, _, _ in joined],
                                       1.5 * max(sz, sy, sx, *(pf.spacing_mm_zyx[0] for pf, _ in fields)), log)
    islands["relative_rules_replaced"] = relative
    z_split = max((s["z_split_mm"] for s in j["seams"] if s is not None), default=-np.inf)
    labels = _vertex_part_labels(v, z_split, [i for i, _, _, _ in joined], [own_meshes[i][0] for i, _, _, _ in joined])
    seams = _seam_records(j, joined, fields, own_meshes, ref_name, log)
    report = {"method": "volumes joined at the split and meshed once (grindstack.assemble.join_fields)",
              "parts": [ref_name] + [nm for _, _, nm, _ in joined], "seams": seams,
              "field": {"spacing_mm_zyx": list(j["spacing_mm_zyx"]), "origin_mm_xyz": list(j["origin_mm_xyz"]),
                        "reference_level": ref.level, "reference_scale": ref.scale,
                        "part_levels": [pf.level for pf, _ in fields], "part_scales": [pf.scale for pf, _ in fields]},
              "mesh_params": {k: v_ for k, v_ in kw.items() if k != "threads"}, "islands": islands,
              "stats": mesh_stats(v, f), "seconds": time.perf_counter() - t0}
    return v, f, labels, report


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


#: Two first slices whose mean difference is below this fraction of the full grey range
#: are the same photo: different grinding runs never come this close.
SAME_FACE_FRACTION = 0.005


def _check_distinct_halves(ref: dict, part: dict, ref_face: np.ndarray, face: np.ndarray) -> None:
    """An automatic placement needs two different grinding runs: a part's first slice that
    is (nearly) the reference's own image would be matched to a mirrored copy of itself,
    with a confident score and a meaningless placement."""
    same_dir = (ref.get("slices_dir") is not None and part.get("slices_dir") is not None
                and Path(ref["slices_dir"]).resolve() == Path(part["slices_dir"]).resolve())
    same = same_dir
    if not same and ref_face.shape == face.shape:
        full = 65535.0 if ref_face.dtype == np.uint16 or face.dtype == np.uint16 else 255.0
        diff = np.abs(ref_face.astype(np.float32) - face.astype(np.float32)).mean() / full
        same = bool(diff < SAME_FACE_FRACTION)
    if same:
        raise InputError(
            f"assembly part {part['name']!r}: its first registered slice is the same image as that of the "
            f"reference {ref['name']!r} ({'the same folder' if same_dir else 'identical pixels'}), so the automatic "
            "placement would match the part to a mirrored copy of itself; the two parts must be different grinding "
            "runs (part and counterpart): give the counterpart its own raw_dir in the specimen sheet"
        )


def _colour(part: dict, i: int) -> list[float]:
    c = part.get("colour")
    if c is None:
        return [float(v) for v in palette_colour(i)]
    c = [float(v) for v in c]
    if len(c) != 3 or min(c) < 0 or max(c) > 1:
        raise InputError(f"assembly part {part['name']!r}: colour {part.get('colour')!r} must be [r, g, b] in 0..1")
    return c


@dataclass(frozen=True)
class _AssemblyOptions:
    """The options of :func:`assemble_parts`: ``gap_mm`` (mm), ``icp_refine``,
    ``join_seams``, ``mesh_params`` (the ``mesh`` config, or None)."""

    gap_mm: float
    icp_refine: bool
    join_seams: bool
    mesh_params: dict | None


@dataclass(frozen=True)
class _AssemblyOutputs:
    """The output paths of :func:`assemble_parts` (as given; ``parts_dir`` a Path)."""

    glb: Path
    ply: Path
    stl: Path
    placement_json: Path
    parts_dir: Path


@dataclass(frozen=True)
class _Placements:
    """The parts placed: ``ref_matrix`` (the reference's own placement, 4x4 mm), per part
    its ``records`` (``placement.json``) and ``placed`` mesh ``(verts, faces)`` (mm, the
    reference's frame), and ``own_matrices`` ``(index, matrix)`` of the automatic
    placements into the reference's own frame (before its placement)."""

    ref_matrix: np.ndarray
    records: list[dict]
    placed: list[tuple[np.ndarray, np.ndarray]]
    own_matrices: list[tuple[int, np.ndarray]]


def _check_parts(parts: list[dict], gap_mm) -> tuple[list[str], float]:
    """``(names, gap_mm)`` of an assembly after checking it: at least one part, a gap
    ``>= 0`` mm, every part's mesh a file and its pixel size and slice spacing positive.
    A part without a name gets ``part<i>`` (set in its dict)."""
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
    return names, gap_mm


def _placement_kind(placement, index: int, name: str) -> str:
    """``"identity"``, ``"auto"`` or ``"manual"`` (a mapping) of a part's ``placement``
    setting; ``index`` 0 is the reference, which cannot be ``auto``."""
    if isinstance(placement, str):
        if placement not in ("identity", "auto"):
            raise InputError(f"assembly part {name!r}: placement {placement!r} must be identity, auto or "
                             "{mirror, rotate_deg, translate_mm}")
        if placement == "auto" and index == 0:
            raise InputError(f"assembly part {name!r}: the first part is the reference and cannot be "
                             "placed automatically; give it placement identity (or a manual placement)")
        return placement
    if isinstance(placement, dict):
        unknown = set(placement) - {"mirror", "rotate_deg", "translate_mm"}
        if unknown:
            raise InputError(f"assembly part {name!r}: unknown placement keys {sorted(unknown)}")
        return "manual"
    raise InputError(f"assembly part {name!r}: placement {placement!r} must be identity, auto or a mapping")


def _placement_kinds(parts: list[dict], names: list[str]) -> list[str]:
    """Each part's :func:`_placement_kind` (default: the first ``identity``, the others ``auto``)."""
    return [_placement_kind(p.get("placement", "identity" if i == 0 else "auto"), i, names[i])
            for i, p in enumerate(parts)]


def _read_part_meshes(parts: list[dict], names: list[str], kinds: list[str], log) -> list[tuple]:
    """Each part's own mesh ``(verts, faces)`` (mm); an error if one has no faces."""
    meshes = []
    for i, p in enumerate(parts):
        v, f = read_mesh(Path(p["mesh_ply"]))
        if len(f) == 0:
            raise InputError(f"assembly part {names[i]!r}: mesh {p['mesh_ply']} has no faces")
        meshes.append((v, f))
        log.info("part %d %s: %d vertices, %d faces, placement %s", i, names[i], len(v), len(f), kinds[i])
    return meshes


def _warn_first_slice_dropped(name: str, log) -> None:
    log.warning("part %s: its first slice was dropped by registration; the face match uses the "
                "first kept slice", name)


def _reference_slices(ref: dict, ref_name: str, for_name: str, log) -> tuple:
    """The reference's first registered slice and the next (or None), read for the
    automatic placement of part ``for_name``."""
    ref_face, ref_next, dropped0 = _first_slices(ref, f"the automatic placement of {for_name!r}")
    if dropped0:
        _warn_first_slice_dropped(ref_name, log)
    return ref_face, ref_next


def _auto_matrix(parts, i: int, ref_slices, meshes, names, options: _AssemblyOptions, log):
    """The automatic placement of part ``i`` (:func:`_auto_place`) from its first
    registered slices and the reference's (``ref_slices``): ``(matrix, record)``."""
    ref, p = parts[0], parts[i]
    face, face_next, dropped0 = _first_slices(p, "its automatic placement")
    _check_distinct_halves(ref, p, ref_slices[0], face)
    if dropped0:
        _warn_first_slice_dropped(names[i], log)
    return _auto_place(ref, p, ref_slices[0], face, meshes[0], meshes[i], gap_mm=options.gap_mm,
                       icp_refine=options.icp_refine, log=log, name=names[i], ref_name=names[0],
                       ref_next=ref_slices[1], face_next=face_next)


def _part_record(part: dict, index: int, name: str, kind: str) -> dict:
    """The start of a part's ``placement.json`` record: what it is and how it is placed."""
    return {"index": index, "name": name, "placement": kind, "mesh_ply": str(part["mesh_ply"]),
            "pixel_size_um": float(part["pixel_size_um"]), "slice_spacing_um": float(part["slice_spacing_um"]),
            "colour": _colour(part, index)}


def _place_parts(parts, names, kinds, meshes, options: _AssemblyOptions, log) -> _Placements:
    """Every part's placement and placed mesh (see the module docstring, *Frames*)."""
    ref_matrix = np.eye(4) if kinds[0] == "identity" else manual_matrix(**_manual_args(parts[0]["placement"]))
    ref_slices = None
    records, placed, own_matrices = [], [], []
    for i, p in enumerate(parts):
        rec = _part_record(p, i, names[i], kinds[i])
        if kinds[i] == "identity":
            m = np.eye(4)
        elif kinds[i] == "manual":
            rec["manual"] = _manual_args(p["placement"])
            m = manual_matrix(**rec["manual"])
        else:
            if ref_slices is None:
                ref_slices = _reference_slices(parts[0], names[0], names[i], log)
            m, auto_rec = _auto_matrix(parts, i, ref_slices, meshes, names, options, log)
            rec.update(auto_rec)
            own_matrices.append((i, m))
            m = ref_matrix @ m
        rec["matrix_mm"] = np.asarray(m).tolist()
        pv, pf = transform_mesh(*meshes[i], m)
        rec["vertices"], rec["faces"] = int(len(pv)), int(len(pf))
        rec["bounds_mm"] = [pv.min(axis=0).tolist(), pv.max(axis=0).tolist()]
        placed.append((pv, pf))
        records.append(rec)
    return _Placements(ref_matrix=ref_matrix, records=records, placed=placed, own_matrices=own_matrices)


def _write_placed_parts(placements: _Placements, parts_dir: Path) -> None:
    """``{index:02d}_{name}.ply`` per placed part into ``parts_dir`` (created); the path
    goes into the part's record as ``placed_ply``."""
    parts_dir.mkdir(parents=True, exist_ok=True)
    for rec, (pv, pf) in zip(placements.records, placements.placed, strict=True):
        path = parts_dir / f"{rec['index']:02d}_{_safe_name(rec['name'])}.ply"
        export_mesh(pv, pf, ply=path)
        rec["placed_ply"] = str(path)


def _joined_piece(parts, names, meshes, placements: _Placements, options: _AssemblyOptions, log):
    """The reference and its automatic parts joined at the split (:func:`join_seams_mesh`),
    in the reference's frame, checked (:func:`_check_join`): ``((verts, faces, labels), report)``."""
    own_meshes = {0: meshes[0]}
    for i, m in placements.own_matrices:
        own_meshes[i] = transform_mesh(*meshes[i], m)
    jv, jf, jlab, report = join_seams_mesh(
        parts[0], names[0], [(i, parts[i], names[i], m) for i, m in placements.own_matrices], own_meshes,
        mesh_params=options.mesh_params, log=log)
    jv, jf = transform_mesh(jv, jf, placements.ref_matrix)
    _check_join(report, own_meshes, names, log)
    return (jv, jf, jlab), report


def _merged_pieces(parts, names, meshes, placements: _Placements, options: _AssemblyOptions, log):
    """``(pieces, join_report)``: the merged model's pieces ``(verts, faces, vertex part
    labels)``: the reference and its automatic parts joined at the split (one closed
    surface; unless ``join_seams`` is off), the other parts as placed."""
    pieces = []
    joined_report = None
    if options.join_seams and placements.own_matrices:
        piece, joined_report = _joined_piece(parts, names, meshes, placements, options, log)
        pieces.append(piece)
        in_join = {0} | {i for i, _ in placements.own_matrices}
    else:
        in_join = set()
        if placements.own_matrices:
            log.warning("assembly: seam join off; the merged model is the placed meshes concatenated, with each "
                        "half's cap at the split inside it (its area counts the split twice)")
    for rec, (pv, pf) in zip(placements.records, placements.placed, strict=True):
        if rec["index"] not in in_join:
            pieces.append((pv, pf, np.full(len(pv), rec["index"], np.int64)))
    return pieces, joined_report


def _concatenated(pieces) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(verts, faces, labels)`` of mesh pieces ``(verts, faces, labels)`` put into one mesh."""
    off = np.cumsum([0] + [len(pv) for pv, _, _ in pieces])
    all_v = np.concatenate([pv for pv, _, _ in pieces])
    all_f = np.concatenate([pf + o for (_, pf, _), o in zip(pieces, off[:-1], strict=True)])
    labels = np.concatenate([lab for _, _, lab in pieces])
    return all_v, all_f, labels


def _vertex_colours(records: list[dict], labels: np.ndarray) -> np.ndarray:
    """uint8 RGB per vertex: the colour (0..1) of the part of its label, times 255, rounded."""
    rgb = np.round(np.asarray([rec["colour"] for rec in records]) * 255).astype(np.uint8)
    return rgb[labels]


def _mesh_parts(records: list[dict], verts, faces, labels) -> list[MeshPart]:
    """The merged mesh split by part (a face belongs to its first vertex's part), one
    :class:`grindstack.meshio.MeshPart` per part that has faces, in its colour."""
    face_labels = labels[faces[:, 0]]
    mesh_parts = []
    for rec in records:
        sel = face_labels == rec["index"]
        if sel.any():
            pv, pf = compact_mesh(verts, faces[sel])
            mesh_parts.append(MeshPart(rec["name"], pv, pf, (*rec["colour"], 1.0)))
    return mesh_parts


def _write_merged(records, verts, faces, labels, outputs: _AssemblyOutputs) -> None:
    """The merged model as glTF binary (one object per part), PLY (vertex colours) and STL."""
    colours = _vertex_colours(records, labels)
    export_glb(_mesh_parts(records, verts, faces, labels), Path(outputs.glb))
    export_mesh(verts, faces, ply=Path(outputs.ply), vertex_colours=colours)
    export_mesh(verts, faces, stl=Path(outputs.stl))


def _merged_summary(verts, faces, records, meshes, joined_report, log) -> dict:
    """``placement.json``'s ``merged``: the merged model's :func:`grindstack.mesh.mesh_stats`,
    the parts' own meshes' area (mm²) and volume (mm³) summed and the seam join (logged)."""
    merged = mesh_stats(verts, faces)
    part_area = [float(_face_area_volume_of(*meshes[rec["index"]])[0]) for rec in records]
    part_volume = [float(_face_area_volume_of(*meshes[rec["index"]])[1]) for rec in records]
    merged.update({"joined": joined_report is not None,
                   "parts_area_sum_mm2": float(sum(part_area)), "parts_volume_sum_mm3": float(sum(part_volume))})
    if joined_report is not None:
        removed = sum(s.get("cap_area_removed_mm2", 0.0) for s in joined_report["seams"])
        merged.update({"cap_area_removed_mm2": float(removed),
                       "cap_area_kept_mm2": float(sum(s.get("cap_area_kept_mm2", 0.0)
                                                      for s in joined_report["seams"])),
                       "join": joined_report})
    log.info("merged model: %.4g mm², %.4g mm³, watertight=%s, %d component(s) (the parts' own meshes: %.4g mm², "
             "%.4g mm³)%s", merged["area_mm2"], merged["volume_mm3"], merged["watertight"], merged["components"],
             merged["parts_area_sum_mm2"], merged["parts_volume_sum_mm3"],
             f"; {merged['cap_area_removed_mm2']:.4g} mm² of facing caps joined" if joined_report else "")
    return merged


def _placement_doc(names, options: _AssemblyOptions, verts, faces, outputs: _AssemblyOutputs, merged: dict,
                   records: list[dict]) -> dict:
    """The content of ``placement.json``."""
    return {
        "reference": names[0],
        "gap_mm": options.gap_mm,
        "icp_refine": bool(options.icp_refine),
        "units": {"matrix_mm": "4x4 on column vectors (x, y, z, 1) in mm: part frame -> reference frame",
                  "match_2d": "part first-slice pixel q -> reference pixel p = R(angle) diag(-1,1) (s q) + (dx, dy)",
                  "seam": "mm (distances), mm2 (areas)"},
        "bounds_mm": [verts.min(axis=0).tolist(), verts.max(axis=0).tolist()],
        "vertices": int(len(verts)),
        "faces": int(len(faces)),
        "outputs": {"glb": str(outputs.glb), "ply": str(outputs.ply), "stl": str(outputs.stl),
                    "parts_dir": str(outputs.parts_dir)},
        "merged": merged,
        "parts": records,
    }


def assemble_parts(parts: list[dict], *, out_glb: Path, out_ply: Path, out_stl: Path, placement_json: Path,
                   parts_dir: Path, gap_mm: float = 0.0, icp_refine: bool = True, join_seams: bool = True,
                   mesh_params: dict | None = None, log=None) -> dict:
    """Place the parts of an assembly in the first part's frame and merge their meshes.

    Parameters
    ----------
    parts : list of dict
        ``{"name", "mesh_ply", "slices_dir", "transforms_tsv", "pixel_size_um",
        "slice_spacing_um", "placement", "colour", "channel"}`` each, and for the seam join
        ``volume_tif`` and ``threshold`` or ``threshold_json``; ``placement`` is
        ``"identity"``, ``"auto"`` (relative to the first part) or
        ``{"mirror", "rotate_deg", "translate_mm"}`` (see :func:`manual_matrix`);
        ``colour`` ``[r, g, b]`` (0..1) or None (the palette's). The first part is the
        reference and may not be ``auto``.
    out_glb, out_ply, out_stl : Path
        The merged model (mm): glTF binary with one object and material per part, binary
        PLY with per-vertex colours (each part its colour), binary STL.
    placement_json : Path
        Per part: the 4x4 matrix (mm), the placement kind, the 2D match, its quality,
        the seam mismatch and the ICP refinement; ``merged``: the merged model's area,
        volume, topology and, per seam, the cap area joined (not in the model) and kept.
    parts_dir : Path
        Created; ``{index:02d}_{name}.ply`` per part, placed, mm, binary PLY.
    gap_mm : float
        Material lost between the split faces (auto placement), mm.
    icp_refine : bool
        Refine auto placements by ICP of the walls near the contact plane.
    join_seams : bool
        Join the reference and the ``auto`` parts at the split (:func:`join_seams_mesh`; the
        module docstring, *Merged model*): one closed surface without the facing caps.
        Other parts are added as they are. False: the placed meshes are concatenated.
    mesh_params : dict, optional
        The ``mesh`` config keys for the joined mesh (:func:`grindstack.mesh.mesh_volume`;
        ``close_boundary`` is always on); use the parts' own.
    log : logging.Logger, optional

    Returns
    -------
    dict
        The content of ``placement_json``.
    """
    log = log or _LOG
    parts = list(parts)
    names, gap_mm = _check_parts(parts, gap_mm)
    kinds = _placement_kinds(parts, names)
    meshes = _read_part_meshes(parts, names, kinds, log)
    options = _AssemblyOptions(gap_mm=gap_mm, icp_refine=icp_refine, join_seams=join_seams, mesh_params=mesh_params)
    placements = _place_parts(parts, names, kinds, meshes, options, log)
    outputs = _AssemblyOutputs(out_glb, out_ply, out_stl, placement_json, Path(parts_dir))
    _write_placed_parts(placements, outputs.parts_dir)
    pieces, joined_report = _merged_pieces(parts, names, meshes, placements, options, log)
    all_v, all_f, labels = _concatenated(pieces)
    _write_merged(placements.records, all_v, all_f, labels, outputs)
    merged = _merged_summary(all_v, all_f, placements.records, meshes, joined_report, log)
    doc = _placement_doc(names, options, all_v, all_f, outputs, merged, placements.records)
    write_json(placement_json, doc)
    log.info("assembly: %d parts, %d vertices, %d faces -> %s", len(placements.records), len(all_v), len(all_f),
             out_glb)
    return doc


def _manual_args(pl: dict) -> dict:
    return {"mirror": pl.get("mirror", "none") or "none",
            "rotate_deg": [float(v) for v in pl.get("rotate_deg", (0.0, 0.0, 0.0))],
            "translate_mm": [float(v) for v in pl.get("translate_mm", (0.0, 0.0, 0.0))]}


def _is_weak_match(match: FaceMatch) -> bool:
    """A face match below :data:`WEAK_NCC` or above :data:`AMBIGUOUS_RATIO` (check it)."""
    return match.ncc < WEAK_NCC or match.second_peak_ratio > AMBIGUOUS_RATIO


def _log_face_match(match: FaceMatch, name: str, ref_name: str, weak: bool, log) -> None:
    """Log the face match of part ``name`` onto ``ref_name``, with a warning if it is weak."""
    log.info("part %s onto %s: face match angle %.3f deg, shift (%.2f, %.2f) px, mirror x, NCC %.3f, "
             "second peak ratio %.3f (faces extrapolated %.2f slices towards the split, depth consistency "
             "%.3f; refined NCC %.3f over %d px)", name, ref_name, match.angle_deg, match.dx_px, match.dy_px,
             match.ncc, match.second_peak_ratio, match.extrapolation_slices, match.depth_consistency,
             match.refine_ncc, match.refine_pixels)
    if weak:
        log.warning("part %s: the automatic face match is weak (NCC %.3f, bound %.2f; second peak ratio %.3f, "
                    "bound %.2f): check the assembly and give a manual placement if it is wrong",
                    name, match.ncc, WEAK_NCC, match.second_peak_ratio, AMBIGUOUS_RATIO)


def _seam_band_mm(ref_slice_spacing_um: float, part_slice_spacing_um: float) -> tuple[float, float]:
    """``(z_seam, band)`` (mm): the reference's split face (half a slice spacing in front of
    its first slice) and the depth of the walls compared on either side (two slice spacings)."""
    return -ref_slice_spacing_um / 2000.0, 2.0 * max(ref_slice_spacing_um, part_slice_spacing_um) / 1000.0


def _seam_wall_points(ref_mesh, part_mesh, matrix: np.ndarray, z_seam_mm: float, band_mm: float,
                      gap_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """``(x, y)`` (mm) of the walls of both meshes within ``band_mm`` of the split: the
    reference's above ``z_seam_mm``, the part's (placed by ``matrix``) below the gap."""
    ref_xy = _seam_walls(*ref_mesh, z_seam_mm, z_seam_mm + band_mm)
    pv, pf = transform_mesh(*part_mesh, matrix)
    return ref_xy, _seam_walls(pv, pf, z_seam_mm - gap_mm - band_mm, z_seam_mm - gap_mm)


def _rotation_angle_deg(matrix: np.ndarray) -> float:
    """Angle (degrees) of the rotation of a 2D rigid 3x3 matrix."""
    return math.degrees(math.atan2(matrix[1, 0], matrix[0, 0]))


def _correction_in_pixels(corr_mm: np.ndarray, pixel_mm: float) -> np.ndarray:
    """A 3x3 correction in mm as the same correction in pixels of ``pixel_mm``."""
    return np.diag([1 / pixel_mm, 1 / pixel_mm, 1.0]) @ corr_mm @ np.diag([pixel_mm, pixel_mm, 1.0])


def _in_plane_4x4(corr_mm: np.ndarray) -> np.ndarray:
    """A 3x3 in-plane rigid correction (mm) as a 4x4 matrix that leaves z alone."""
    c4 = np.eye(4)
    c4[:2, :2] = corr_mm[:2, :2]
    c4[:2, 3] = corr_mm[:2, 2]
    return c4


def _icp_improves(seam_before_mm: float, seam_after_mm: float, face_ncc_after: float, face_ncc_before: float) -> bool:
    """An ICP correction is kept if it lowers the seam mismatch and the face NCC drops by
    less than :data:`ICP_NCC_TOLERANCE`."""
    return bool(np.isfinite(seam_after_mm) and seam_after_mm < seam_before_mm
                and face_ncc_after >= face_ncc_before - ICP_NCC_TOLERANCE)


def _seam_icp(ref_xy, part_xy, matrix, match: FaceMatch, faces, *, pixel_sizes_um, channel, icp_refine: bool,
              band_mm: float, name: str, log) -> tuple[np.ndarray, dict]:
    """The placement ``matrix`` refined by the seam ICP (:func:`refine_seam_icp`) if asked
    and if it improves (:func:`_icp_improves`), and the ICP record. ``faces``: the two
    first slices (reference, part); ``pixel_sizes_um``: theirs."""
    seam_before = seam_distance_mm(ref_xy, part_xy)
    icp = {"applied": False, "requested": bool(icp_refine), "delta_angle_deg": 0.0, "delta_translation_mm": [0.0, 0.0],
           "seam_mismatch_mm_before": seam_before, "seam_mismatch_mm_after": seam_before, "band_mm": band_mm,
           "points": [int(len(ref_xy)), int(len(part_xy))]}
    if icp_refine and len(ref_xy) >= 20 and len(part_xy) >= 20:
        corr, before, after = refine_seam_icp(ref_xy, part_xy)
        dang = _rotation_angle_deg(corr)
        icp.update(delta_angle_deg=dang, delta_translation_mm=corr[:2, 2].tolist(), seam_mismatch_mm_after=after)
        # the correction in the reference's first-slice pixels, composed after the 2D match
        corr_px = _correction_in_pixels(corr, pixel_sizes_um[0] / 1000.0)
        ncc_icp = face_ncc(*faces, corr_px @ match.matrix_px, reference_pixel_size_um=pixel_sizes_um[0],
                           part_pixel_size_um=pixel_sizes_um[1], channel=channel)
        icp["face_ncc_after"] = ncc_icp
        if _icp_improves(before, after, ncc_icp, match.ncc):
            matrix = _in_plane_4x4(corr) @ matrix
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
    return matrix, icp


def _auto_record(match: FaceMatch, pixel_sizes_um, weak: bool, seam: dict, icp: dict) -> dict:
    """The ``placement.json`` record of an automatic placement: the 2D match, its quality,
    the seam and the ICP. ``pixel_sizes_um``: (reference, part)."""
    return {
        "match_2d": {"angle_deg": match.angle_deg, "dx_px": match.dx_px, "dy_px": match.dy_px, "mirror": "x",
                     "scale": match.scale, "matrix_px": match.matrix_px.tolist(),
                     "reference_pixel_size_um": pixel_sizes_um[0], "part_pixel_size_um": pixel_sizes_um[1],
                     "extrapolation_slices": match.extrapolation_slices,
                     "depth_consistency": (match.depth_consistency if np.isfinite(match.depth_consistency)
                                           else None), "refine_ncc": match.refine_ncc,
                     "refine_pixels": match.refine_pixels, "candidates": match.candidates},
        "quality": {"ncc": match.ncc, "coarse_ncc": match.coarse_ncc, "second_peak_ratio": match.second_peak_ratio,
                    "weak": bool(weak), "weak_ncc_below": WEAK_NCC, "ambiguous_ratio_above": AMBIGUOUS_RATIO},
        "seam": seam,
        "icp": icp,
    }


def _auto_place(ref, part, ref_face, face, ref_mesh, part_mesh, *, gap_mm, icp_refine, log, name, ref_name,
                ref_next=None, face_next=None):
    """Automatic placement of ``part`` relative to the reference's own frame (``ref_next``,
    ``face_next``: the next registered slices, for the extrapolation of the faces to the
    split; see :func:`match_faces`). Returns the 4x4 matrix (mm) and the part's record."""
    px_r, px_p = float(ref["pixel_size_um"]), float(part["pixel_size_um"])
    dz_r, dz_p = float(ref["slice_spacing_um"]), float(part["slice_spacing_um"])
    channel = ref.get("channel") or "red"  # the volume channel: where the fossil stands out
    if ref_next is None or face_next is None:
        log.info("part %s: no adjacent second registered slice on %s; the face match uses the first slices "
                 "as they are", name, ref_name if ref_next is None else name)
        ref_next = face_next = None
    match = match_faces(ref_face, face, reference_pixel_size_um=px_r, part_pixel_size_um=px_p, channel=channel,
                        reference_next_rgb=ref_next, part_next_rgb=face_next, log=log)
    weak = _is_weak_match(match)
    _log_face_match(match, name, ref_name, weak, log)
    m = face_to_face_matrix(match.matrix_px, ref_pixel_size_um=px_r, part_pixel_size_um=px_p,
                            ref_slice_spacing_um=dz_r, part_slice_spacing_um=dz_p, gap_mm=gap_mm)
    cross = seam_cross_section(ref_face, face, match.matrix_px, reference_pixel_size_um=px_r,
                               part_pixel_size_um=px_p, channel=channel)
    z_seam, band = _seam_band_mm(dz_r, dz_p)
    ref_xy, part_xy = _seam_wall_points(ref_mesh, part_mesh, m, z_seam, band, gap_mm)
    m, icp = _seam_icp(ref_xy, part_xy, m, match, (ref_face, face), pixel_sizes_um=(px_r, px_p), channel=channel,
                       icp_refine=icp_refine, band_mm=band, name=name, log=log)
    seam_final = icp["seam_mismatch_mm_after"] if icp["applied"] else icp["seam_mismatch_mm_before"]
    seam = {"mismatch_mm": seam_final, "cross_section": cross, "z_mm": z_seam, "gap_mm": gap_mm}
    return m, _auto_record(match, (px_r, px_p), weak, seam, icp)
