"""The merged model of the joined halves meshed once (:func:`join_seams_mesh`): the caps that
stay where one face alone shows fossil (:func:`cap_faces`), the pieces kept, each vertex's
part, the checks of the join against the halves' own meshes and the per-seam records of
``placement.json``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from grindstack.assemble.join import SeamField, _check_face_to_face, join_fields, seam_field
from grindstack.imaging import block_origin_mm, read_threshold
from grindstack.io import InputError, read_volume_tiff
from grindstack.mesh import (
    compact_mesh,
    connected_components,
    face_area_volume,
    mesh_stats,
    mesh_volume,
    point_surface_distances,
    tube_raise,
)
from grindstack.params import MeshParams

# ============================================================================ seam join (volumes): the merged mesh


#: A face of a part's mesh near its split face with ``|n_z|`` above this is part of its cap.
CAP_MIN_ABS_NZ = 0.9
#: The joined model's volume may differ from the parts' sum (plus the gap filled) by this
#: fraction of the sum plus :data:`JOIN_SLAB_FRACTION` of a slab of the seam's fossil area.
JOIN_VOLUME_TOLERANCE = 0.03
JOIN_SLAB_FRACTION = 1.0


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


def _load_seam_field(part: dict, name: str, tube_level: float = 0.0) -> SeamField:
    """The :class:`SeamField` of an assembly part from its ``volume_tif`` and ``threshold``
    (a number) or ``threshold_json``; the volume's averaged-down origin from its JSON sidecar;
    with ``tube_level`` > 0 the volume raised as the part's own mesh was
    (:func:`grindstack.mesh.tube_raise`)."""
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
    if tube_level > 0:
        vol = np.asarray(tube_raise(vol, thr, None, tube_level)[0][:, :, :])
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
    limit below it); the pieces the parts' meshes do not have are left out afterwards. The
    tube-aware level (``mesh.tube_level``) is off: the normalised field has no matrix grey noise
    for its guard to judge; the parts' volumes are raised as their own meshes were, before
    their fields are made (:func:`_load_seam_field`)."""
    kw = _mesh_kwargs(mesh_params, log)
    # the joined field is normalised (fossil +1, matrix -1, the gap interpolated): no matrix grey
    # noise for the tube-aware level's guard to judge (it raised the matrix there); each part's
    # volume was raised before its field was made (_load_seam_field)
    kw["tube_level"] = 0.0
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
    tube = float(MeshParams(**_mesh_kwargs(mesh_params, log)).tube_level)
    ref = _load_seam_field(ref_part, ref_name, tube)
    fields = []
    for _, p, nm, m in joined:
        _check_face_to_face(m, nm)
        fields.append((_load_seam_field(p, nm, tube), m))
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
