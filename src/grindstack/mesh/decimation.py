"""Decimation (pipeline step 5, :func:`decimate_mesh`, :func:`bounded_decimate`):
fast-simplification quadric collapse in slabs or pymeshlab's quadric decimation, the
repair of what a collapse breaks (:func:`edge_topology`), and the surface deviation it
introduced (:func:`surface_deviation`, :func:`point_surface_distances`).
"""

from __future__ import annotations

import fast_simplification
import numpy as np
import pymeshlab

from grindstack.io import InputError
from grindstack.mesh.measures import compact_mesh, connected_components
from grindstack.meshio import pymeshlab_meshset as _meshset


def point_surface_distances(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Distance (mm) from every point to the nearest point of the surface ``(verts,
    faces)`` (pymeshlab ``get_hausdorff_distance``: exact point-to-triangle distances).

    Parameters
    ----------
    points : ndarray (n, 3)
        Points (mm).
    verts, faces : ndarray
        The surface (mm).
    """
    pts = np.ascontiguousarray(np.asarray(points, np.float64))
    if len(pts) == 0:
        return np.zeros(0)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=pts))
    ms.add_mesh(
        pymeshlab.Mesh(vertex_matrix=np.asarray(verts, np.float64), face_matrix=np.asarray(faces, np.int32))
    )
    both = np.concatenate([pts, np.asarray(verts, np.float64)])
    diag = float(np.linalg.norm(both.max(axis=0) - both.min(axis=0)))
    ms.get_hausdorff_distance(
        sampledmesh=0,
        targetmesh=1,
        savesample=False,
        samplevert=True,
        sampleedge=False,
        sampleface=False,
        samplenum=len(pts),
        maxdist=pymeshlab.PureValue(max(2.0 * diag, 1e-9)),
    )
    return np.asarray(ms.mesh(0).vertex_scalar_array(), np.float64)


def surface_deviation(
    original_verts: np.ndarray,
    decimated_verts: np.ndarray,
    decimated_faces: np.ndarray,
    max_samples: int = 300_000,
) -> dict:
    """Distance (mm) from the original vertices to the decimated *surface*
    (:func:`point_surface_distances`; at most ``max_samples`` vertices, a regular
    subsample beyond that): mean, RMS, 95th percentile and max.

    Parameters
    ----------
    original_verts : ndarray (n, 3)
        Vertices of the mesh before decimation (mm).
    decimated_verts, decimated_faces : ndarray
        The decimated mesh (mm).
    max_samples : int
        Most original vertices measured.
    """
    ov = np.asarray(original_verts, np.float64)
    if len(ov) > max_samples:
        ov = ov[:: int(np.ceil(len(ov) / max_samples))]
    d = point_surface_distances(ov, decimated_verts, decimated_faces)
    return {
        "mean_mm": float(d.mean()) if len(d) else 0.0,
        "rms_mm": float(np.sqrt(np.mean(d * d))) if len(d) else 0.0,
        "p95_mm": float(np.percentile(d, 95)) if len(d) else 0.0,
        "max_mm": float(d.max()) if len(d) else 0.0,
        "samples": int(len(d)),
        "method": "pymeshlab get_hausdorff_distance (original vertices -> decimated surface)",
    }


def edge_topology(faces: np.ndarray) -> dict:
    """Edge counts of a triangle mesh with numpy (no pymeshlab copy of big meshes):
    ``boundary_edges`` (used by one face), ``non_manifold_edges`` (used by more than
    two) and ``inconsistent_edges`` (two faces traversing it in the same direction, i.e.
    incoherent orientation)."""
    f = np.asarray(faces, np.int64)
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    n = int(f.max()) + 1 if len(f) else 1
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key = lo * n + hi
    directed = np.where(a < b, 1, -1).astype(np.int8)
    order = np.argsort(key, kind="stable")
    key, directed = key[order], directed[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    count = np.diff(np.r_[start, len(key)])
    dirsum = np.add.reduceat(directed.astype(np.int64), start)
    return {
        "edges": int(len(start)),
        "boundary_edges": int((count == 1).sum()),
        "non_manifold_edges": int((count > 2).sum()),
        "inconsistent_edges": int(((count == 2) & (dirsum != 0)).sum()),
    }


def _topology_ok(ms_or_faces) -> bool:
    if isinstance(ms_or_faces, np.ndarray):
        t = edge_topology(ms_or_faces)
        return t["boundary_edges"] == 0 and t["non_manifold_edges"] == 0
    t = ms_or_faces.get_topological_measures()
    return (
        t["boundary_edges"] == 0 and t["non_two_manifold_edges"] == 0 and t["non_two_manifold_vertices"] == 0
    )


def _repair_after_collapse(verts, faces):
    """Repair what fast-simplification's unconstrained collapses leave on thin parts:
    duplicate faces (zero-volume fins), faces on non-manifold edges, non-manifold
    vertices, then close the small holes this leaves and drop shards of fewer than 4
    faces (which no closed surface has) that the repairs cut off (pymeshlab). Returns
    ``(verts, faces, ok)`` where ``ok`` says the result is closed and manifold."""
    if _topology_ok(np.asarray(faces)):
        return verts, faces, True
    ms = _meshset(verts, faces)
    if _topology_ok(ms):
        return verts, faces, True
    v, f = verts, faces
    for _ in range(2):
        ms.meshing_remove_duplicate_faces()
        ms.meshing_repair_non_manifold_edges(method="Remove Faces")
        ms.meshing_repair_non_manifold_vertices(vertdispratio=0)
        ms.meshing_close_holes(maxholesize=60, newfaceselected=False, selfintersection=False)
        m = ms.current_mesh()
        v, f = np.asarray(m.vertex_matrix(), np.float64), np.asarray(m.face_matrix(), np.int64)
        # a face or two cut off by the repairs cannot be closed: drop such shards (numpy;
        # pymeshlab's component filter crashed here now and then)
        n, lab = connected_components(v, f)
        small = np.bincount(lab, minlength=n) < 4
        if small.any():
            v, f = compact_mesh(v, f[~small[lab]])
        ms = _meshset(v, f)
        if _topology_ok(ms):
            break
    return v, f, _topology_ok(ms)


FAST_PASS_FACES = 250_000  # faces per fast-simplification pass (memory ~ 350 bytes per face)


def _collapse_representatives(n: int, collapses: np.ndarray) -> np.ndarray:
    """Final representative of every vertex after fast-simplification's collapse history
    (``collapses[i] = (i0, i1)``: ``i1`` was merged into ``i0``, which was alive then)."""
    rep = np.arange(n, dtype=np.int64)
    if len(collapses):
        rep[collapses[:, 1]] = collapses[:, 0]
    while True:  # path compression: a survivor of one collapse may be merged later
        nxt = rep[rep]
        if np.array_equal(nxt, rep):
            return rep
        rep = nxt


def fast_simplify(
    verts: np.ndarray, faces: np.ndarray, target: int, *, max_faces: int = FAST_PASS_FACES
) -> tuple[np.ndarray, np.ndarray]:
    """Quadric edge-collapse decimation to about ``target`` faces with fast-simplification,
    in bounded memory.

    fast-simplification holds about 350 bytes per face (its vertex, triangle and
    reference arrays, kept until its next call), so a mesh of more than ``max_faces``
    faces is decimated in z-slabs of at most ``max_faces`` faces (by face centroid), one
    after the other, each to the same fraction of its faces (:func:`_slab_pass`). The
    vertices a slab shares with another slab (its seam) must not move: fast-simplification
    never merges a border vertex into an interior one, only border vertices into each
    other, so its collapse history (``return_collapses``) is replayed without the
    collapses that touch a seam vertex. The other collapses, and so the positions of the
    vertices they keep, are those fast-simplification made; the slabs stay welded at
    identical seam vertices, so a closed mesh stays closed. Each seam keeps one ring of
    undecimated triangles: further passes with the slab boundaries moved by half a slab
    decimate those rings and bring the count to the target (within 1 %; once the mesh has
    no more than ``max_faces`` faces, with one plain pass). Meshes up to ``max_faces``
    faces take one plain pass.

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm).
    target : int
        Faces wanted.
    max_faces : int
        Most faces decimated in one fast-simplification call (memory).
    """
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    if len(faces) <= max_faces:
        dv, df = fast_simplification.simplify(verts, faces.astype(np.int32), target_count=int(target))
        return np.asarray(dv, np.float64), np.asarray(df, np.int64)
    v, f = verts, faces
    for k in range(6):
        v, f = _slab_pass(v, f, target, max_faces, shifted=bool(k % 2))
        if len(f) <= 1.01 * target or len(f) <= max_faces:
            break
    if len(f) > 1.01 * target:  # small enough now for one plain pass
        v, f = fast_simplify(v, f, target, max_faces=max(max_faces, len(f)))
    return v, f


def _slab_pass(verts, faces, target: int, max_faces: int, *, shifted: bool):
    """One pass of :func:`fast_simplify` over z-slabs (``shifted``: the first slab is half
    as thick, so the seams fall in the middle of the unshifted pass's slabs)."""
    n = len(faces)
    ratio = min(1.0, float(target) / n)
    n_slabs = int(np.ceil(n / max_faces))
    order = np.argsort(verts[faces, 2].mean(axis=1), kind="stable")
    step = n / n_slabs
    cuts = np.arange(1, n_slabs) * step
    if shifted:
        cuts = np.concatenate([[0.5 * step], cuts + 0.5 * step])
    chunks = np.split(order, np.round(cuts).astype(np.int64))
    slab_of_face = np.empty(n, np.int32)
    for k, chunk in enumerate(chunks):
        slab_of_face[chunk] = k
    lo = np.full(len(verts), len(chunks), np.int32)
    hi = np.full(len(verts), -1, np.int32)
    for c in range(3):
        np.minimum.at(lo, faces[:, c], slab_of_face)
        np.maximum.at(hi, faces[:, c], slab_of_face)
    seam = lo != hi  # used by faces of more than one slab
    del lo, hi, slab_of_face, order
    pos = verts.copy()
    out = []
    for k, chunk in enumerate(chunks):
        local, lf = np.unique(faces[chunk], return_inverse=True)
        lf = lf.reshape(-1, 3)
        dv, df, coll = fast_simplification.simplify(
            verts[local], lf.astype(np.int32), target_count=max(1, int(round(len(lf) * ratio))),
            return_collapses=True,
        )
        coll = np.asarray(coll, np.int64).reshape(-1, 2)
        # the vertices used after the full history are the output vertices, in index order
        full = _collapse_representatives(len(local), coll)[lf]
        alive = (full[:, 0] != full[:, 1]) & (full[:, 1] != full[:, 2]) & (full[:, 0] != full[:, 2])
        used = np.unique(full[alive])
        if len(used) != len(dv) or not np.array_equal(used[np.asarray(df, np.int64)], full[alive]):
            raise RuntimeError(f"fast-simplification's collapse history does not explain its output (slab {k})")
        del full, alive
        fixed = seam[local]
        keep = ~(fixed[coll[:, 0]] | fixed[coll[:, 1]])
        rep = _collapse_representatives(len(local), coll[keep])
        free = ~fixed[used]
        pos[local[used[free]]] = np.asarray(dv, np.float64)[free]
        f = rep[lf]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        out.append(local[f])
    return compact_mesh(pos, np.concatenate(out))


DECIMATORS = ("auto", "fast", "quadric")
_NO_DEVIATION = {"mean_mm": 0.0, "rms_mm": 0.0, "p95_mm": 0.0, "max_mm": 0.0, "samples": 0, "method": "none"}


def decimation_target(n_faces: int, ratio: float, target_faces: int = 0) -> int:
    """The face count to decimate to: ``target_faces`` (if > 0, at most ``n_faces``), else
    ``ratio`` (0, 1] of ``n_faces``, rounded.

    Parameters
    ----------
    n_faces : int
        Faces of the mesh.
    ratio : float
        Share of the faces kept, used when ``target_faces`` is 0.
    target_faces : int
        Faces wanted (0 = use ``ratio``).
    """
    if target_faces and target_faces > 0:
        return min(n_faces, int(target_faces))
    if not (0.0 < ratio <= 1.0):
        raise InputError(f"mesh.decimate_ratio must be in (0, 1], not {ratio!r}")
    return int(round(n_faces * float(ratio)))


def _fast_decimate(verts, faces, target: int):
    """fast-simplification to ``target`` faces, then :func:`_repair_after_collapse`:
    ``(verts, faces, closed_and_manifold)``."""
    dv, df = fast_simplify(verts, faces, target)
    dv, df = compact_mesh(np.asarray(dv, np.float64), np.asarray(df, np.int64))
    return _repair_after_collapse(dv, df)


def _quadric_decimate(verts, faces, target: int):
    """pymeshlab's topology-preserving quadric edge collapse to ``target`` faces."""
    ms = _meshset(verts, faces)
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=target, preservetopology=True, optimalplacement=True, autoclean=True
    )
    m = ms.current_mesh()
    return compact_mesh(np.asarray(m.vertex_matrix(), np.float64), np.asarray(m.face_matrix(), np.int64))


def decimate_mesh(verts: np.ndarray, faces: np.ndarray, *, ratio: float = 0.25, target_faces: int = 0,
                  measure: bool = True, method: str = "auto", log=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Quadric edge-collapse decimation to ``target_faces`` faces (if > 0) or to
    ``ratio`` of the faces kept (``ratio`` 1 and no target: unchanged).

    ``method``: ``fast`` = fast-simplification (fast, but its collapses are not
    topology-checked: on thin parts it can leave a few non-manifold edges, which are
    repaired); ``quadric`` = pymeshlab ``meshing_decimation_quadric_edge_collapse`` with
    topology preservation (about 10x slower); ``auto`` (default) = ``fast``, and
    ``quadric`` instead when the input was closed and manifold but the repaired fast
    result is not (a printable mesh stays printable).

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm).
    ratio : float
        Share (0, 1] of the faces kept, when ``target_faces`` is 0.
    target_faces : int
        Faces wanted (0 = use ``ratio``).
    measure : bool
        Measure the surface deviation (mm) the decimation introduced.
    method : str
        ``auto``, ``fast`` or ``quadric`` (above).
    log : logging.Logger, optional
        Told when ``auto`` falls back to ``quadric``.

    Returns
    -------
    (verts, faces, deviation)
        ``deviation`` is :func:`surface_deviation` (zeros when nothing was decimated or
        ``measure`` is false) plus the face counts before and after and the method used.
    """
    n = len(faces)
    target = decimation_target(n, ratio, target_faces)
    if target >= n:
        return verts, faces, {**_NO_DEVIATION, "faces_before": n, "faces_after": n, "decimator": "none"}
    if method not in DECIMATORS:
        raise InputError(f"decimation method must be auto, fast or quadric, not {method!r}")
    if method in ("auto", "fast"):
        input_ok = _topology_ok(np.asarray(faces)) if method == "auto" else False
        dv, df, ok = _fast_decimate(verts, faces, target)
        used = "fast-simplification"
        if method == "auto" and input_ok and not ok:
            if log:
                log.info("fast-simplification broke the closed surface; using pymeshlab's "
                         "topology-preserving quadric")
            method = "quadric"
    if method == "quadric":
        dv, df = _quadric_decimate(verts, faces, target)
        used = "pymeshlab quadric (topology preserving)"
    dev = surface_deviation(verts, dv, df) if measure else dict(_NO_DEVIATION)
    dev.update(faces_before=int(n), faces_after=int(len(df)), decimator=used)
    return dv, df, dev


DECIMATE_RETRIES = 2  # beyond its error bound decimation keeps twice the faces, at most this often (0.25 -> 0.5 -> 1)


def bounded_decimate(verts: np.ndarray, faces: np.ndarray, *, ratio: float = 0.25, target_faces: int = 0,
                     max_mean_mm: float = 0.0, log=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """:func:`decimate_mesh` with an error bound: when the surface deviation it measures
    (mean, original vertices to the decimated surface) exceeds ``max_mean_mm``, the mesh is
    decimated again from the original to twice the faces kept, at most
    :data:`DECIMATE_RETRIES` times (the last: no decimation). The deviation gains
    ``bound_mm`` and ``targets`` (the face counts tried).

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm).
    ratio, target_faces
        As :func:`decimate_mesh`.
    max_mean_mm : float
        Largest mean deviation (mm) accepted (0 = no bound).
    log : logging.Logger, optional
    """
    n = len(faces)
    target = decimation_target(n, ratio, target_faces)
    targets = []
    for attempt in range(DECIMATE_RETRIES + 1):
        targets.append(int(target))
        dv, df, dev = decimate_mesh(verts, faces, target_faces=target if target < n else 0,
                                    ratio=1.0 if target >= n else ratio, log=log)
        if not max_mean_mm or dev["mean_mm"] <= max_mean_mm or target >= n:
            break
        if log:
            log.info("decimation to %d faces moved the surface by %.3g mm on average (> %.3g mm): keeping more faces",
                     len(df), dev["mean_mm"], max_mean_mm)
        target = n if attempt + 1 == DECIMATE_RETRIES else min(n, 2 * target)
    dev.update(bound_mm=float(max_mean_mm), targets=targets)
    return dv, df, dev
