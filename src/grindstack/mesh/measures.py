"""Measures of a triangle mesh: area and enclosed volume (:func:`face_area_volume`), connected
components (:func:`connected_components`), unused vertices dropped (:func:`compact_mesh`) and
the stats every mesh carries (:func:`mesh_stats`).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components as graph_components

from grindstack.meshio import pymeshlab_meshset as _meshset


def _face_terms(verts: np.ndarray, faces: np.ndarray):
    """Per-face area, signed volume term (divergence theorem) and the edge cross product."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    return area, vol, cross


def face_area_volume(verts: np.ndarray, faces: np.ndarray, chunk: int = 1 << 18):
    """Per-face area (mm²) and signed volume term (mm³) of :func:`_face_terms`, computed
    in chunks of faces so the temporaries stay small for big meshes."""
    n = len(faces)
    area = np.empty(n, np.float64)
    vol = np.empty(n, np.float64)
    for i in range(0, n, chunk):
        a, v, _ = _face_terms(verts, faces[i : i + chunk])
        area[i : i + chunk], vol[i : i + chunk] = a, v
    return area, vol


def connected_components(verts: np.ndarray, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of a triangle mesh (vertices joined by edges): ``(n,
    label per face)``."""
    n = len(verts)
    if len(faces) == 0:
        return 0, np.zeros(0, np.int64)
    idx = np.int32 if n < 2**31 - 1 else np.int64
    rows = np.concatenate([faces[:, 0], faces[:, 1]]).astype(idx, copy=False)
    cols = np.concatenate([faces[:, 1], faces[:, 2]]).astype(idx, copy=False)
    g = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n)).tocsr()
    del rows, cols
    _, vlab = graph_components(g, directed=False)
    flab = vlab[faces[:, 0]]
    uniq, flab = np.unique(flab, return_inverse=True)
    return len(uniq), flab.reshape(-1)


def compact_mesh(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop degenerate faces (repeated vertex) and unreferenced vertices."""
    faces = np.asarray(faces)
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = faces[ok]
    used = np.zeros(len(verts), bool)
    used[faces.reshape(-1)] = True
    idx = np.cumsum(used) - 1
    return np.ascontiguousarray(verts[used]), np.ascontiguousarray(idx[faces])


def mesh_stats(verts: np.ndarray, faces: np.ndarray) -> dict:
    """Size, area (mm²), enclosed volume (mm³, divergence theorem), bounding box (mm),
    component count and topology of a mesh. ``watertight`` is true when pymeshlab's
    topological measures report no boundary edge and no non-manifold edge or vertex."""
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces)
    area, vol = face_area_volume(verts, faces)
    topo = _meshset(verts, faces).get_topological_measures()
    n_comp, _ = connected_components(verts, faces)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    watertight = (
        topo["boundary_edges"] == 0
        and topo["non_two_manifold_edges"] == 0
        and topo["non_two_manifold_vertices"] == 0
    )
    return {
        "vertices": int(len(verts)),
        "faces": int(len(faces)),
        "area_mm2": float(area.sum()),
        "volume_mm3": float(vol.sum()),
        "watertight": bool(watertight),
        "components": int(n_comp),
        "boundary_edges": int(topo["boundary_edges"]),
        "non_manifold_edges": int(topo["non_two_manifold_edges"]),
        "non_manifold_vertices": int(topo["non_two_manifold_vertices"]),
        "genus": int(topo["genus"]) if topo.get("genus", -1) is not None else None,
        "bbox_mm": {"min": lo.tolist(), "max": hi.tolist(), "size": (hi - lo).tolist()},
    }
