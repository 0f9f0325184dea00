"""Clean-up (pipeline step 3): the mesh's pieces measured (:func:`measure_components`), the
small ones removed and the long thin ones (tubes, spines) spared or judged against the volume
(:func:`classify_islands`, :func:`judge_pieces`), with the report of what was removed
(:func:`split_islands`, :func:`island_report`, :func:`clean_mesh`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np
from scipy.spatial import cKDTree

from grindstack.io import InputError
from grindstack.mesh.measures import compact_mesh, connected_components, face_area_volume
from grindstack.params import MeshParams
from grindstack.pieces import VolumeView, piece_evidence, screen_compact, verdict

ELONGATED_ASPECT = 6.0  # a piece this many times longer than thick is a tube/spine: kept by default...
ELONGATED_AXES = 3.0  # ... when rod-shaped (longest principal axis this many times the next)...
ELONGATED_MIN_VOXELS = 10.0  # ... and at least this many voxels long
REPORT_PIECES = 10  # the stats list this many of the largest removed pieces (every kept-by-rule piece)
REMOVED_WARN_SHARE = 0.05  # removing more than this share of the kept volume is a warning...
REMOVED_PIECE_WARN = 0.01  # ... and so is removing one piece of this share of the largest kept piece
SCREEN_CLEAR_SIGMA = 1.5  # a piece the grain screen removed with its core at most this far above the threshold
# (matrix sigmas) is matrix speckle beyond doubt (speckle 0.1-1.5, fossil >= 3 measured; #28): not a warning


def _component_shapes(verts: np.ndarray, faces: np.ndarray, flab: np.ndarray, n: int, comp_vol: np.ndarray):
    """Per component: bounding box (mm) and elongation (length of the longest principal
    axis over the diameter of the cylinder of that length and the component's volume)."""
    vlab = np.full(len(verts), -1, np.int64)
    vlab[faces.reshape(-1)] = np.repeat(flab, 3)
    used = vlab >= 0
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    np.minimum.at(lo, vlab[used], verts[used])
    np.maximum.at(hi, vlab[used], verts[used])
    cnt = np.bincount(vlab[used], minlength=n).astype(float)
    mean = np.stack([np.bincount(vlab[used], weights=verts[used, k], minlength=n) for k in range(3)], 1)
    mean /= np.maximum(cnt, 1)[:, None]
    d = verts[used] - mean[vlab[used]]
    cov = np.zeros((n, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(vlab[used], weights=d[:, a] * d[:, b], minlength=n)
    cov /= np.maximum(cnt, 1)[:, None, None]
    evals = np.maximum(np.linalg.eigvalsh(cov), 0)  # ascending
    length = np.maximum(2.0 * np.sqrt(3.0 * evals[:, -1]), 1e-12)  # extent of a uniform rod with that variance
    diameter = 2.0 * np.sqrt(np.maximum(comp_vol, 0) / (np.pi * length))
    rod = np.sqrt(evals[:, -1] / np.maximum(evals[:, -2], 1e-24))  # rod-like, not a plate: second axis short too
    return lo, hi, length / np.maximum(diameter, 1e-12), length, rod


@dataclass(frozen=True)
class Components:
    """The connected pieces of a mesh, measured (one entry per piece in each array).

    ``face_label``: the piece of each face; ``volume_mm3``: the absolute volume each encloses
    (divergence theorem; approximate for an open piece); ``faces``: its face count;
    ``lo_mm``/``hi_mm``: its bounding box (n, 3); ``elongation``: its length over its
    thickness; ``length_mm``: the extent of its longest principal axis; ``rod``: how much
    longer that axis is than the next (see :func:`_component_shapes`)."""

    n: int
    face_label: np.ndarray
    volume_mm3: np.ndarray
    faces: np.ndarray
    lo_mm: np.ndarray
    hi_mm: np.ndarray
    elongation: np.ndarray
    length_mm: np.ndarray
    rod: np.ndarray


def measure_components(verts: np.ndarray, faces: np.ndarray) -> Components:
    """The :class:`Components` of a mesh (vertices in mm) found on its face-vertex graph.

    Raises
    ------
    InputError
        When the mesh has no faces.
    """
    n, flab = connected_components(verts, faces)
    if n == 0:
        raise InputError("the mesh has no faces to clean")
    _, fvol = face_area_volume(verts, faces)
    comp_vol = np.abs(np.bincount(flab, weights=fvol, minlength=n))
    comp_faces = np.bincount(flab, minlength=n)
    lo, hi, elong, length, rod = _component_shapes(verts, faces, flab, n, comp_vol)
    return Components(n, flab, comp_vol, comp_faces, lo, hi, elong, length, rod)


def island_floor_mm3(volume_mm3: np.ndarray, min_island_mm3: float, min_island_voxels: float, voxel_mm3: float,
                     min_island_fraction: float) -> float:
    """The smallest volume (mm³) a piece must enclose to be kept: the largest of the floors.

    Parameters
    ----------
    volume_mm3 : ndarray
        The volume each piece encloses (mm³).
    min_island_mm3 : float
        Absolute floor (mm³).
    min_island_voxels, voxel_mm3 : float
        Floor in voxels, and the volume of one voxel (mm³).
    min_island_fraction : float
        Floor as a share of the largest piece's volume.
    """
    return max(float(min_island_mm3), float(min_island_voxels) * float(voxel_mm3),
               float(min_island_fraction) * float(volume_mm3.max()))


def is_elongated(comps: Components, voxel_mm: float) -> np.ndarray:
    """Per piece: a tube or spine, i.e. longer than ``ELONGATED_ASPECT`` times its
    thickness, rod-shaped (its longest principal axis ``ELONGATED_AXES`` times the next, not
    a plate) and at least ``ELONGATED_MIN_VOXELS`` voxels of ``voxel_mm`` (mm) long."""
    return ((comps.elongation >= ELONGATED_ASPECT) & (comps.rod >= ELONGATED_AXES)
            & (comps.length_mm >= ELONGATED_MIN_VOXELS * voxel_mm))


def classify_islands(comps: Components, floor_mm3: float, *, min_island_faces: int = MeshParams.min_island_faces,
                     keep_largest: int = MeshParams.keep_largest, keep_elongated: bool = MeshParams.keep_elongated,
                     voxel_mm: float = 0.0, judge=None, screen=None) -> tuple[np.ndarray, np.ndarray]:
    """Which pieces are kept: ``(keep, spared)`` per piece, ``spared`` the kept pieces below
    the floors that are kept by the rule (their shape, and the evidence ``judge`` finds).

    Parameters
    ----------
    comps : Components
        The pieces (:func:`measure_components`).
    floor_mm3 : float
        Smallest volume (mm³) a piece must enclose (:func:`island_floor_mm3`).
    min_island_faces : int
        Smallest face count of a kept piece.
    keep_largest : int
        Keep only the N pieces enclosing the most volume instead (0 = use the floors).
    keep_elongated : bool
        Judge pieces below the floors that are tubes or spines (:func:`is_elongated`).
    voxel_mm : float
        The largest voxel side (mm), for :func:`is_elongated`.
    judge : callable, optional
        ``judge(candidates, keep)`` -> bool per candidate (indices of the elongated pieces
        below the floors; ``keep`` the pieces kept by size): which of them the volume shows
        to be fossil (:func:`judge_pieces`). None: the shape alone decides (a mesh without
        its volume).
    screen : callable, optional
        ``screen(keep)`` -> the pieces kept by size that stay kept (stray grains out:
        :func:`grindstack.pieces.screen_compact`); None: size alone.
    """
    spared = np.zeros(comps.n, bool)
    if keep_largest and keep_largest > 0:
        keep = np.zeros(comps.n, bool)
        keep[np.argsort(-comps.volume_mm3, kind="stable")[: int(keep_largest)]] = True
        return keep, spared
    keep = (comps.volume_mm3 >= floor_mm3) & (comps.faces >= int(min_island_faces))
    keep = screen(keep) if screen is not None else keep
    if keep_elongated:
        candidates = np.flatnonzero(~keep & is_elongated(comps, voxel_mm))
        if judge is not None and len(candidates):
            candidates = candidates[np.asarray(judge(candidates, keep.copy()), bool)]
        spared[candidates] = True
        keep |= spared
    return keep, spared


def piece_vertices(verts: np.ndarray, faces: np.ndarray, comps: Components, c: int) -> np.ndarray:
    """The vertices (mm) of piece ``c``."""
    return verts[np.unique(faces[comps.face_label == c])]


def judge_pieces(view: VolumeView, verts: np.ndarray, faces: np.ndarray, comps: Components, px_mm: float,
                 records: dict):
    """A ``judge`` for :func:`classify_islands`: each candidate's
    :func:`grindstack.pieces.piece_evidence` in ``view`` (its distance to the kept piece
    enclosing the most volume, in in-plane pixels of ``px_mm``) and
    :func:`grindstack.pieces.verdict`, stored in ``records[c]`` (with ``kept`` and ``why``)."""
    def judge(candidates, keep):
        sized = np.flatnonzero(keep)
        body = sized[np.argmax(comps.volume_mm3[sized])] if len(sized) else int(np.argmax(comps.volume_mm3))
        tree = cKDTree(piece_vertices(verts, faces, comps, body))
        out = []
        for c in candidates:
            pv = piece_vertices(verts, faces, comps, int(c))
            ev = piece_evidence(view, pv, float(tree.query(pv)[0].min()) / px_mm)
            ev["kept"], ev["why"] = verdict(ev)
            records[int(c)] = ev
            out.append(ev["kept"])
        return out

    return judge


def island_judges(view: VolumeView, verts: np.ndarray, faces: np.ndarray, comps: Components, voxel_mm: float,
                  records: dict, screen_grains: bool):
    """``(judge, screen)`` for :func:`classify_islands` from the ``view`` of the volume:
    :func:`judge_pieces` and :func:`grindstack.pieces.screen_compact` (stray grains kept by
    size; None without ``screen_grains``), both filling ``records``."""
    screen = partial(screen_compact, view, verts, faces, comps.face_label, comps.volume_mm3,
                     elongated=is_elongated(comps, voxel_mm), records=records) if screen_grains else None
    return judge_pieces(view, verts, faces, comps, float(view.spacing_mm_zyx[2]), records), screen


def _piece_record(comps: Components, c: int) -> dict:
    return {"volume_mm3": float(comps.volume_mm3[c]), "faces": int(comps.faces[c]),
            "bbox_mm": {"min": comps.lo_mm[c].tolist(), "max": comps.hi_mm[c].tolist()},
            "elongation": float(comps.elongation[c])}


def judged_records(comps: Components, records: dict, kept: bool) -> list[dict]:
    """The pieces the rule judged (``records``: :func:`judge_pieces`' evidence by piece) and
    kept (every one: a user checks each piece a rule kept) or removed (the ``REPORT_PIECES``
    largest), largest first: :func:`_piece_record` with the evidence and the verdict
    (``why``); the thumbnail stays an array (``thumbnail``) until it is written."""
    chosen = [c for c, ev in records.items() if bool(ev["kept"]) == kept]
    chosen.sort(key=lambda c: (-comps.volume_mm3[c], c))
    return [{**_piece_record(comps, c), **{k: v for k, v in records[c].items() if k != "kept"}}
            for c in (chosen if kept else chosen[:REPORT_PIECES])]


def _removed_group(comps: Components, chosen: np.ndarray) -> dict:
    """``removed`` (pieces), ``mm3`` (their volume) and ``largest`` (:func:`_piece_record` of
    the largest, None when none) of the pieces ``chosen`` (bool per piece)."""
    idx = np.flatnonzero(chosen)
    big = int(idx[np.argmax(comps.volume_mm3[idx])]) if len(idx) else None
    return {"removed": int(len(idx)), "mm3": float(comps.volume_mm3[idx].sum()),
            "largest": _piece_record(comps, big) if big is not None else None}


def removal_groups(comps: Components, keep: np.ndarray, records: dict) -> dict:
    """The removed pieces by why they went, counted in full (the lists of the report stop at
    ``REPORT_PIECES``): ``by_size`` (below the floors, including tubes the evidence did not
    spare) and ``by_screen`` (kept by size, then removed by the grain screen:
    :func:`grindstack.pieces.screen_compact`), each :func:`_removed_group`; ``by_screen`` also
    has ``clear`` / ``clear_mm3``, the screened pieces that are speckle beyond doubt (core
    <= :data:`SCREEN_CLEAR_SIGMA` sigma), and ``unclear_largest``, the largest of the others."""
    screened = np.zeros(comps.n, bool)
    clear = np.zeros(comps.n, bool)
    for c, ev in records.items():
        if ev.get("rule") == "compact" and not ev["kept"]:
            screened[c] = True
            clear[c] = float(ev["contrast_sigma"]) <= SCREEN_CLEAR_SIGMA
    screen = _removed_group(comps, screened)
    screen.update(clear=int(clear.sum()), clear_mm3=float(comps.volume_mm3[clear].sum()),
                  unclear_largest=_removed_group(comps, screened & ~clear)["largest"])
    return {"by_size": _removed_group(comps, ~keep & ~screened), "by_screen": screen}


def island_report(comps: Components, keep: np.ndarray, spared: np.ndarray, floor_mm3: float,
                  records: dict | None = None) -> dict:
    """The clean-up's report of the pieces ``keep`` keeps (``spared``: kept by the rule).

    Parameters
    ----------
    comps : Components
        The pieces (:func:`measure_components`).
    keep, spared : ndarray of bool
        Per piece, from :func:`classify_islands`.
    floor_mm3 : float
        The volume floor applied (mm³).
    records : dict, optional
        The evidence of the pieces the rule judged (:func:`judge_pieces`) or screened
        (:func:`grindstack.pieces.screen_compact`).

    Returns
    -------
    dict
        ``components``, ``kept``, ``removed``, ``kept_elongated`` (pieces below the floors
        kept by the rule), ``kept_mm3``, ``largest_kept_mm3``, ``removed_mm3``,
        ``floor_mm3``, ``largest_removed`` (up to ``REPORT_PIECES``, largest first:
        ``volume_mm3``, ``faces``, ``bbox_mm`` ``{"min", "max"}``, ``elongation``),
        ``by_size`` / ``by_screen`` (the removed pieces by why they went, in full:
        :func:`removal_groups`), and ``kept_by_rule`` / ``rejected_by_rule``: the pieces the
        rule judged and kept or removed (:func:`judged_records`; ``rule``: ``evidence``, or
        ``shape`` when no volume was there to judge by).
    """
    records = records or {}
    gone = np.flatnonzero(~keep)
    order = gone[np.argsort(-comps.volume_mm3[gone], kind="stable")]
    by_rule = judged_records(comps, records, True) if records else [
        _piece_record(comps, int(c)) for c in np.flatnonzero(spared)]
    return {
        "components": int(comps.n), "kept": int(keep.sum()), "removed": int(len(gone)),
        "kept_elongated": int(spared.sum()), "kept_mm3": float(comps.volume_mm3[keep].sum()),
        "largest_kept_mm3": float(comps.volume_mm3[keep].max()),
        "removed_mm3": float(comps.volume_mm3[gone].sum()), "floor_mm3": floor_mm3,
        "largest_removed": [_piece_record(comps, int(c)) for c in order[:REPORT_PIECES]],
        **removal_groups(comps, keep, records),
        "rule": "evidence" if records or not spared.any() else "shape",
        "kept_by_rule": by_rule, "rejected_by_rule": judged_records(comps, records, False),
    }


def piece_records(report: dict) -> list[dict]:
    """Every piece record of an :func:`island_report` (each with its ``bbox_mm``): the
    largest removed, the groups' largest, and those the rule judged (to move them with the mesh)."""
    groups = [report.get(k) or {} for k in ("by_size", "by_screen")]
    extra = [g[k] for g in groups for k in ("largest", "unclear_largest") if g.get(k)]
    return report["largest_removed"] + extra + report.get("kept_by_rule", []) + report.get("rejected_by_rule", [])


def _log_islands(log, report: dict) -> None:
    size, screen = report["by_size"], report["by_screen"]
    log.info("clean-up: %d components, kept %d (%d of them below the size floor %.3g mm³ but kept by the rule), "
             "removed %d below the floors (%.4g mm³) and %d by the grain screen (%.4g mm³; kept %.4g mm³)",
             report["components"], report["kept"], report["kept_elongated"], report["floor_mm3"], size["removed"],
             size["mm3"], screen["removed"], screen["mm3"], report["kept_mm3"])
    for r in report["largest_removed"][:3]:
        log.info("  removed island %.4g mm³, %d faces, bbox %s .. %s mm", r["volume_mm3"], r["faces"],
                 np.round(r["bbox_mm"]["min"], 3).tolist(), np.round(r["bbox_mm"]["max"], 3).tolist())
    for label, key in (("kept", "kept_by_rule"), ("removed", "rejected_by_rule")):
        for r in report[key]:
            log.info("  %s by the rule: %.4g mm³ at %s .. %s mm: %s", label, r["volume_mm3"],
                     np.round(r["bbox_mm"]["min"], 3).tolist(), np.round(r["bbox_mm"]["max"], 3).tolist(),
                     r.get("why", "elongated (no volume to judge by)"))


def _largest_note(comps: Components) -> str:
    return (f"(the largest of the {comps.n} components encloses {comps.volume_mm3.max():.3g} mm³ in "
            f"{comps.faces.max()} faces); lower mesh.min_island_voxels / mesh.min_island_mm3 / "
            "mesh.min_island_faces or the threshold")


def split_islands(verts: np.ndarray, faces: np.ndarray, *, min_island_mm3: float = MeshParams.min_island_mm3,
                  min_island_voxels: float = 0.0, voxel_mm3: float = 0.0, voxel_mm: float = 0.0,
                  min_island_faces: int = MeshParams.min_island_faces, min_island_fraction: float =
                  MeshParams.min_island_fraction, keep_largest: int = MeshParams.keep_largest, keep_elongated: bool =
                  MeshParams.keep_elongated, view: VolumeView | None = None, log=None, screen_grains: bool =
                  MeshParams.screen_grains):
    """Split a mesh into the pieces kept and the islands removed, and say which.

    Components are found on the face-vertex graph (:func:`measure_components`). With
    ``keep_largest > 0`` the N largest are kept; otherwise a piece is removed when it
    encloses less than the floor of :func:`island_floor_mm3` or has fewer than
    ``min_island_faces`` faces (matrix speckle that passes the threshold makes many small
    islands), unless it is a tube or spine (:func:`is_elongated`), ``keep_elongated``, and the
    ``view`` of the volume shows it is fossil (:mod:`grindstack.pieces`; it screens stray grains too). The inner surface of
    a cavity is its own component (negative signed volume): a cavity below these sizes is filled.

    Parameters
    ----------
    verts, faces : ndarray
        The mesh (mm).
    min_island_mm3, min_island_voxels, voxel_mm3, min_island_fraction : float
        The volume floors (mm³; voxels of ``voxel_mm3`` mm³; share of the largest piece's
        volume); 0 turns a floor off.
    voxel_mm : float
        The largest voxel side (mm): a tube must be at least ``ELONGATED_MIN_VOXELS`` of them long.
    min_island_faces, keep_largest : int
        The face-count floor (0 = off); keep only the N largest components (0 = use the floors).
    keep_elongated, screen_grains : bool
        Keep elongated pieces below the floors (with ``view``: those the volume shows to be fossil); screen
        compact pieces kept by size for stray grains (with ``view``: :func:`grindstack.pieces.screen_compact`).
    view : VolumeView, optional
        The volume the mesh was made from (None: the shape alone decides).

    Returns
    -------
    (kept_verts, kept_faces, removed_verts, removed_faces, report)
        ``report``: :func:`island_report`. Raises InputError when nothing would be left.
    """
    verts, faces = compact_mesh(np.asarray(verts, np.float64), np.asarray(faces))
    comps = measure_components(verts, faces)
    floor = island_floor_mm3(comps.volume_mm3, min_island_mm3, min_island_voxels, voxel_mm3, min_island_fraction)
    records = {}  # the evidence of the pieces the rule judged (filled by the judge)
    judge, screen = island_judges(view, verts, faces, comps, voxel_mm, records, screen_grains) if view else (None, None)
    keep, spared = classify_islands(comps, floor, min_island_faces=min_island_faces, keep_largest=keep_largest,
                                    keep_elongated=keep_elongated, voxel_mm=voxel_mm, judge=judge, screen=screen)
    if not keep.any():
        raise InputError(
            f"no component is left after removing islands below {floor:.3g} mm³ (min_island_voxels="
            f"{min_island_voxels:g}, min_island_mm3={min_island_mm3:g}, min_island_fraction={min_island_fraction:g}) "
            f"/ min_island_faces={min_island_faces} " + _largest_note(comps))
    report = island_report(comps, keep, spared, floor, records)
    if log:
        _log_islands(log, report)
    kv, kf = compact_mesh(verts, faces[keep[comps.face_label]])
    removed = compact_mesh(verts, faces[~keep[comps.face_label]]) if report["removed"] else (
        np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    return kv, kf, *removed, report


def clean_mesh(verts: np.ndarray, faces: np.ndarray, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """The kept pieces of :func:`split_islands` (same keywords)."""
    v, f, _, _, _ = split_islands(verts, faces, **kwargs)
    return v, f
