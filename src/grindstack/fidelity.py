"""Mesh fidelity against a true surface (issue #28): how far a mesh lies from the truth and
how much of the truth it misses, stage by stage.

Both directions are measured on area-weighted samples of a surface (points inside every
triangle, each weighted by its share of the triangle's area), with exact point-to-triangle
distances to the other surface (:func:`grindstack.mesh.point_surface_distances`):

* **mesh -> truth** (``mesh_to_truth``): where the mesh's surface lies off the true surface
  (a speckle chain kept as a piece, a surface pulled in by smoothing);
* **truth -> mesh** (``truth_to_mesh``): where the true surface is missed (a spine cut
  off, a tube removed); ``far_share`` of it is the share of the true surface "lost".

Every figure is in **in-plane pixels** (px): Euclidean distances in mm divided by the
pixel size of the slice plane, whatever the slice spacing (with anisotropic voxels, e.g.
12 µm pixels and 30 µm slices, a distance of 1 px is 12 µm in any direction; a slice
spacing is 2.5 px). Per figure: the area-weighted ``mean_px``, ``p95_px`` (weighted 95th
percentile), ``max_px`` and ``far_share`` (share of the area farther than ``far_px``, 3 px
by default). ``components`` lists the mesh's connected pieces with their own mesh -> truth
figures; a piece whose median lies farther than ``far_px`` from any true surface is
``far`` (matrix speckle kept as a fossil part).

The stages (:func:`stage_meshes`) are the mesh pipeline's own functions with a
specimen's :class:`~grindstack.params.MeshParams`: plain marching cubes, its largest
piece alone (a reference: no island rule, no smoothing, no decimation), island removal,
smoothing and decimation (the mesh the workflow writes, before the frame shift and export).

The true surface of a simulated run is the simulator's own
(:func:`grindstack.simulate.truth.truth_surface_mm`, the phantom's signed distance, sampled
finer than the slices with ``z_oversample``), never a surface built from a reconstruction.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from grindstack import mesh as M
from grindstack.imaging import block_origin_mm, read_threshold
from grindstack.omezarr import open_volume
from grindstack.params import MeshParams

__all__ = [
    "FAR_PX",
    "Distances",
    "surface_samples",
    "directed_distances",
    "point_distances_mm",
    "summarise",
    "component_figures",
    "compare_surfaces",
    "stage_meshes",
    "specimen_stages",
    "measure_stages",
    "stage_table",
]

FAR_PX = 3.0  # farther than this from the other surface counts as "far" / "lost"
EXACT_WITHIN_PX = 6.0  # distances up to this are exact point-to-triangle ones (:func:`point_distances_mm`)
_BARY = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])


@dataclass(frozen=True)
class Distances:
    """One direction's distances: ``d_px`` per sample (in-plane px), ``weight`` (mm² of
    surface each sample stands for) and ``face`` (the sampled surface's face of each)."""

    d_px: np.ndarray
    weight: np.ndarray
    face: np.ndarray


def surface_samples(verts: np.ndarray, faces: np.ndarray, max_samples: int = 1_000_000):
    """Area-weighted sample points of a triangle mesh: four points inside every face (its
    centroid and three points towards its corners) each weighing a quarter of the face's
    area, or only the centroid (the whole area) where four per face would exceed
    ``max_samples``. Returns ``(points (n, 3), weights (n,) mm², face index (n,))``.

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm).
    max_samples : int
        Most points drawn.
    """
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    area = M.face_area_volume(v, f)[0]
    bary = _BARY if 4 * len(f) <= max_samples else _BARY[:1]
    tri = v[f]  # (m, 3 corners, 3 xyz)
    pts = np.einsum("sc,mcx->msx", bary, tri).reshape(-1, 3)
    w = np.repeat(area / len(bary), len(bary))
    return pts, w, np.repeat(np.arange(len(f)), len(bary))


def directed_distances(verts: np.ndarray, faces: np.ndarray, target_verts: np.ndarray, target_faces: np.ndarray,
                       px_mm: float, max_samples: int = 1_000_000) -> Distances:
    """Distances (in-plane px) from the surface ``(verts, faces)`` (sampled by
    :func:`surface_samples`) to the surface ``(target_verts, target_faces)``.

    Parameters
    ----------
    verts, faces : ndarray
        The surface sampled (mm).
    target_verts, target_faces : ndarray
        The surface measured to (mm).
    px_mm : float
        The in-plane pixel size (mm): the unit of the distances.
    max_samples : int
        See :func:`surface_samples`.
    """
    pts, w, face = surface_samples(verts, faces, max_samples)
    d = point_distances_mm(pts, target_verts, target_faces, EXACT_WITHIN_PX * float(px_mm)) / float(px_mm)
    return Distances(d, w, face)


def point_distances_mm(points: np.ndarray, verts: np.ndarray, faces: np.ndarray, exact_within_mm: float) -> np.ndarray:
    """Distance (mm) from points to a surface: exact point-to-triangle distances
    (:func:`grindstack.mesh.point_surface_distances`) for every point that may lie within
    ``exact_within_mm`` of it; for the rest (far pieces, lost parts: they matter only as
    far) the distance to the nearest of a coarse sample of the surface's vertices and face
    centroids (one per cube of ``exact_within_mm / 4``; a cKDTree), too long by at most
    ``sqrt(3)`` such cubes plus half the surface's longest edge (about 2.6 + 1.5 px for the
    default 6 px on a marching-cubes mesh of 2.5 px slices). Exact searches are slow for far
    points (pymeshlab widens its grid search until it meets a face).

    Parameters
    ----------
    points : ndarray (n, 3)
        Points (mm).
    verts, faces : ndarray
        The surface (mm).
    exact_within_mm : float
        Points nearer than this (by the samples' lower bound) get exact distances.
    """
    pts = np.asarray(points, np.float64)
    v, f = np.asarray(verts, np.float64), np.asarray(faces, np.int64)
    samples = np.concatenate([v[f].mean(axis=1), v])
    edges = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2)
    gap = 0.5 * float(edges.max()) if len(f) else 0.0
    cell = 0.25 * float(exact_within_mm)
    ijk = np.floor(samples / cell).astype(np.int64)
    ijk -= ijk.min(axis=0) if len(ijk) else 0
    span = ijk.max(axis=0) + 1 if len(ijk) else np.ones(3, np.int64)
    _, first = np.unique((ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2], return_index=True)
    d_coarse, _ = cKDTree(samples[first]).query(pts)  # >= the fine distance, by at most sqrt(3) cells
    near = d_coarse - np.sqrt(3.0) * cell - gap <= exact_within_mm
    d = d_coarse
    d[near] = M.point_surface_distances(pts[near], v, f)
    return d


def _weighted_percentile(d: np.ndarray, w: np.ndarray, q: float) -> float:
    order = np.argsort(d)
    cw = np.cumsum(w[order])
    i = int(np.searchsorted(cw, q / 100.0 * cw[-1]))
    return float(d[order][min(i, len(d) - 1)])


def summarise(dist: Distances, far_px: float = FAR_PX) -> dict:
    """Area-weighted ``mean_px``, ``p95_px``, ``max_px``, ``far_share`` (share of the
    area farther than ``far_px``) and ``area_mm2`` of one direction's distances."""
    d, w = dist.d_px, dist.weight
    total = float(w.sum())
    if d.size == 0 or total <= 0:
        return {"mean_px": float("nan"), "p95_px": float("nan"), "max_px": float("nan"), "far_share": float("nan"),
                "area_mm2": 0.0}
    return {"mean_px": float((d * w).sum() / total), "p95_px": _weighted_percentile(d, w, 95.0),
            "max_px": float(d.max()), "far_share": float(w[d > far_px].sum() / total), "area_mm2": total}


def component_figures(verts: np.ndarray, faces: np.ndarray, dist: Distances, far_px: float = FAR_PX) -> list[dict]:
    """Per connected piece of the mesh (largest area first): ``faces``, ``area_mm2``,
    ``mean_px``, ``median_px``, ``max_px`` of its mesh -> truth distances and ``far``
    (its median is beyond ``far_px``: no true surface near the piece)."""
    n, flab = M.connected_components(np.asarray(verts), np.asarray(faces))
    lab = flab[dist.face]
    n_faces = np.bincount(flab, minlength=n)
    order = np.argsort(lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(n + 1))
    out = []
    for c in range(n):
        sel = order[bounds[c]:bounds[c + 1]]
        d, w = dist.d_px[sel], dist.weight[sel]
        if d.size == 0:
            continue
        med = _weighted_percentile(d, w, 50.0)
        out.append({"component": int(c), "faces": int(n_faces[c]), "area_mm2": float(w.sum()),
                    "mean_px": float((d * w).sum() / max(w.sum(), 1e-300)), "median_px": med,
                    "max_px": float(d.max()), "far": bool(med > far_px)})
    return sorted(out, key=lambda r: -r["area_mm2"])


def compare_surfaces(verts: np.ndarray, faces: np.ndarray, truth_verts: np.ndarray, truth_faces: np.ndarray,
                     px_mm: float, *, far_px: float = FAR_PX, max_samples: int = 1_000_000) -> dict:
    """A mesh against the true surface, both ways (see the module docstring):
    ``{"mesh_to_truth", "truth_to_mesh"}`` (each :func:`summarise`), ``components``
    (:func:`component_figures`), ``far_pieces`` (how many are ``far``) and ``far_px``.

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm, the truth's frame).
    truth_verts, truth_faces : ndarray
        The true surface (mm).
    px_mm : float
        In-plane pixel size (mm): the figures' unit.
    far_px : float
        Distance (px) beyond which a point is far (mesh) or lost (truth).
    max_samples : int
        Most sample points per surface (:func:`surface_samples`).
    """
    mt = directed_distances(verts, faces, truth_verts, truth_faces, px_mm, max_samples)
    tm = directed_distances(truth_verts, truth_faces, verts, faces, px_mm, max_samples)
    comps = component_figures(verts, faces, mt, far_px)
    return {"mesh_to_truth": summarise(mt, far_px), "truth_to_mesh": summarise(tm, far_px),
            "components": comps, "far_pieces": int(sum(c["far"] for c in comps)), "far_px": float(far_px)}


def _largest_piece(verts: np.ndarray, faces: np.ndarray):
    n, flab = M.connected_components(verts, faces)
    area = np.bincount(flab, weights=M.face_area_volume(verts, faces)[0], minlength=n)
    return M.compact_mesh(verts, faces[flab == int(np.argmax(area))])


def stage_meshes(volume: np.ndarray, threshold: float, spacing_um_zyx, params: MeshParams | None = None) -> dict:
    """The mesh after each stage of the pipeline (:func:`grindstack.mesh.mesh_volume`'s own
    steps and ``params``), in mm, in the volume's frame: ``marching_cubes`` (after the
    average-down), ``largest_piece`` (marching cubes' largest piece alone, the reference),
    ``islands`` (:func:`~grindstack.mesh.islands.split_islands`' kept pieces), ``smoothed`` and
    ``decimated`` (what the workflow exports). Returns ``{stage: (verts, faces)}``.

    Parameters
    ----------
    volume : ndarray (nz, ny, nx)
        Grey volume; the fossil is brighter than ``threshold``.
    threshold : float
        Grey level of the surface.
    spacing_um_zyx : (sz, sy, sx)
        Voxel spacing in µm.
    params : MeshParams, optional
        The specimen's ``mesh`` settings (default: the schema's defaults).
    """
    stages: dict = {}
    M.mesh_volume(volume, threshold, spacing_um_zyx, params, stages=stages)  # the pipeline itself
    v, fc = stages["marching_cubes"]
    return {"marching_cubes": (v, fc), "largest_piece": _largest_piece(v, fc),
            **{k: stages[k] for k in ("islands", "smoothed", "decimated")}}


def specimen_stages(volume_path: Path, threshold_json: Path, volume_json: Path,
                    params: MeshParams | None = None) -> dict:
    """:func:`stage_meshes` of a workflow volume (``<recon>.ome.zarr``, level 0, read slab
    by slab) at the threshold in ``threshold_json``, moved into the registered frame as
    :func:`grindstack.mesh.mesh_specimen` moves its mesh (the ``<recon>.json``'s
    average-down origin): the frame of the exported mesh files.

    Parameters
    ----------
    volume_path, threshold_json, volume_json : Path
        The workflow's volume, its threshold and its summary.
    params : MeshParams, optional
        The specimen's ``mesh`` settings.
    """
    volume, spacing_um = open_volume(Path(volume_path), 0)
    stages = stage_meshes(volume, read_threshold(Path(threshold_json)), spacing_um, params)
    shift = np.asarray(block_origin_mm(Path(volume_json), spacing_um), np.float64)
    return {k: (v + shift, f) for k, (v, f) in stages.items()}


def measure_stages(stages: dict, truth_verts: np.ndarray, truth_faces: np.ndarray, px_mm: float, *,
                   far_px: float = FAR_PX) -> dict:
    """:func:`compare_surfaces` of every ``{stage: (verts, faces)}`` against the truth."""
    return {name: compare_surfaces(v, f, truth_verts, truth_faces, px_mm, far_px=far_px)
            for name, (v, f) in stages.items()}


def stage_table(figures: dict, title: str = "") -> str:
    """A Markdown table of :func:`measure_stages`' figures: per stage, both directions'
    mean, p95 and share beyond ``far_px`` (px), the largest piece's own mesh -> truth mean
    ("body"), the pieces and the far ones."""
    lines = [f"**{title}**", ""] if title else []
    lines += ["| stage | mesh→truth mean px | p95 px | > 3 px % | body mean px | truth→mesh mean px | p95 px "
              "| lost > 3 px % | pieces | far pieces |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in figures.items():
        a, b = r["mesh_to_truth"], r["truth_to_mesh"]
        body = r["components"][0]["mean_px"] if r["components"] else float("nan")
        lines.append(f"| {name} | {a['mean_px']:.2f} | {a['p95_px']:.2f} | {100 * a['far_share']:.2f} | {body:.2f} | "
                     f"{b['mean_px']:.2f} | {b['p95_px']:.2f} | {100 * b['far_share']:.2f} | "
                     f"{len(r['components'])} | {r['far_pieces']} |")
    return "\n".join(lines) + "\n"
