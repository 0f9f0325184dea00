"""Shrink-free smoothing (pipeline step 4, :func:`smooth_mesh`): Taubin or HC Laplacian
(pymeshlab), each vertex's shift optionally clamped (:func:`clamp_shift`).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, diags

from grindstack.io import InputError
from grindstack.meshio import pymeshlab_meshset as _meshset

SMOOTH_METHODS = ("taubin", "hc", "none")


def smooth_mesh(
    verts: np.ndarray,
    faces: np.ndarray,
    *,
    method: str = "taubin",
    iterations: int = 10,
    taubin_lambda: float = 0.5,
    taubin_mu: float = -0.53,
    max_shift_mm: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Shrink-free smoothing with pymeshlab: ``taubin`` (λ|μ smoothing,
    ``apply_coord_taubin_smoothing``, ``iterations`` λ/μ step pairs) or ``hc`` (HC
    Laplacian, ``apply_coord_hc_laplacian_smoothing``, applied ``iterations`` times), or
    ``none``. Faces are unchanged; the enclosed volume changes by well under 1 % for
    voxel-scale staircase removal (checked in the tests).

    With ``max_shift_mm`` > 0 the smoothing is constrained: no vertex ends further than
    that from where marching cubes put it (Taubin: after every λ/μ step pair, so the
    surface relaxes within the band; HC: at the end). Marching cubes' vertices lie on
    the true surface within a fraction of a voxel; unconstrained smoothing pulls thin
    tubes and spine tips in by more than that (the pipeline uses ``mesh.smooth_max_shift_voxels``
    of the smallest voxel side).

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm).
    method : str
        ``taubin``, ``hc`` or ``none``.
    iterations : int
        Passes (λ/μ step pairs for Taubin); 0 = none.
    taubin_lambda, taubin_mu : float
        Taubin's shrinking and inflating step factors.
    max_shift_mm : float
        Largest distance (mm) a vertex may move (0 = unconstrained).
    """
    if method not in SMOOTH_METHODS:
        raise InputError(f"mesh.smooth_method must be one of {', '.join(SMOOTH_METHODS)}, not {method!r}")
    if method == "none" or iterations <= 0:
        return verts, faces
    if method == "taubin":
        return _taubin(verts, faces, taubin_lambda, taubin_mu, int(iterations), max_shift_mm), np.asarray(faces)
    ms = _meshset(verts, faces)
    for _ in range(int(iterations)):
        ms.apply_coord_hc_laplacian_smoothing()
    m = ms.current_mesh()
    return clamp_shift(np.asarray(verts, np.float64), np.asarray(m.vertex_matrix(), np.float64),
                       max_shift_mm), np.asarray(faces)


def clamp_shift(start: np.ndarray, moved: np.ndarray, max_shift_mm: float) -> np.ndarray:
    """``moved`` with every vertex's displacement from ``start`` shortened to at most
    ``max_shift_mm`` (0 = unchanged), in place."""
    if max_shift_mm and max_shift_mm > 0:
        d = moved - start
        n = np.sqrt(np.einsum("ij,ij->i", d, d))
        far = n > max_shift_mm
        moved[far] = start[far] + d[far] * (max_shift_mm / n[far])[:, None]
    return moved


def _taubin(verts, faces, lam: float, mu: float, steps: int, max_shift_mm: float = 0.0) -> np.ndarray:
    """Taubin λ|μ smoothing with the uniform umbrella operator, as pymeshlab's
    ``apply_coord_taubin_smoothing`` (same result, checked in the tests) but with a scipy
    sparse matrix: about 10x faster and without a pymeshlab copy of a big mesh; with
    ``max_shift_mm`` the vertices are held within that of their start (:func:`clamp_shift`)."""
    n = len(verts)
    f = np.asarray(faces, np.int64)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    adj = coo_matrix((np.ones(len(rows), np.float32), (rows, cols)), shape=(n, n)).tocsr()
    adj = adj + adj.T
    adj.data[:] = 1.0  # each neighbour once
    deg = np.asarray(adj.sum(axis=1)).reshape(-1)
    deg[deg == 0] = 1.0
    w = (diags(1.0 / deg) @ adj).tocsr()
    start = np.asarray(verts, np.float64)
    v = start.copy()
    for _ in range(steps):
        v += lam * (w @ v - v)
        v += mu * (w @ v - v)
        clamp_shift(start, v, max_shift_mm)
    return v
