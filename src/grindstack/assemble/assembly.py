""":func:`assemble_parts`, assembly's entry: it checks and reads the parts, places each one
(identity, manual or ``auto``), joins the reference and its ``auto`` parts at their seams,
writes the placed parts, the merged model (GLB, PLY, ...) and ``placement.json``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from grindstack.assemble.auto import _auto_place
from grindstack.assemble.match import _LOG
from grindstack.assemble.matrices import manual_matrix, transform_mesh
from grindstack.assemble.seams import _check_join, _face_area_volume_of, join_seams_mesh
from grindstack.io import InputError, read_image, registered_stack, write_json
from grindstack.mesh import compact_mesh, mesh_stats
from grindstack.meshio import MeshPart, export_glb, export_mesh, read_mesh
from grindstack.palette import palette_colour
from grindstack.params import AssemblyParams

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
                   parts_dir: Path, gap_mm: float = AssemblyParams.gap_mm, icp_refine: bool = AssemblyParams.icp_refine,
                   join_seams: bool = True, mesh_params: dict | None = None, log=None) -> dict:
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
