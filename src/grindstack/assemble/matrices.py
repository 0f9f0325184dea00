"""Placement matrices of assembly (4x4, on column vectors ``(x, y, z, 1)`` in mm): a manual
placement (:func:`manual_matrix`), the face-to-face placement of an automatic match
(:func:`face_to_face_matrix`), the 2D match's parameters (:func:`match_parameters`) and
moving points and meshes by a matrix (:func:`transform_mesh`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from grindstack.io import InputError
from grindstack.params import AssemblyParams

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
    gap_mm: float = AssemblyParams.gap_mm,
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
