"""The ``auto`` placement of a part (:func:`_auto_place`): the face match, its weak-match
warnings, the part turned face to face with the reference, and the optional rigid 2D ICP of
the two meshes' walls near the contact plane (:func:`refine_seam_icp`), kept only if it
lowers the seam mismatch without lowering the face NCC.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from grindstack.assemble.match import FaceMatch, face_ncc, match_faces, seam_cross_section
from grindstack.assemble.matrices import _affine, face_to_face_matrix, transform_mesh
from grindstack.meshio import vertex_normals

#: A 2D face match with a normalised cross-correlation below this is weak (warning).
WEAK_NCC = 0.5
#: A 2D face match whose second-best angle peak reaches this fraction of the best is ambiguous (warning).
AMBIGUOUS_RATIO = 0.9
#: An ICP correction is kept only if the face NCC under it drops by less than this.
ICP_NCC_TOLERANCE = 0.005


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


# ----------------------------------------------------------------------------- auto placement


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
