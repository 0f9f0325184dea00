"""The whole mesh pipeline: on arrays (:func:`mesh_volume`, steps 1-5 timed, with the checks)
and on files (:func:`mesh_specimen`: reads the volume and its threshold, moves the mesh into
the registered frame, exports it, writes the removed islands, the piece thumbnails and the
stats, and gates on the checks).
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from grindstack.imaging import block_origin_mm, read_threshold
from grindstack.io import InputError, atomic_path, read_volume_tiff, write_json
from grindstack.mesh.checks import boundary_occupancy, mesh_checks
from grindstack.mesh.decimation import bounded_decimate
from grindstack.mesh.islands import piece_records, split_islands
from grindstack.mesh.measures import face_area_volume, mesh_stats
from grindstack.mesh.slabs import _grey_pass, _no_surface, downsample_volume, grey_sample, summary_of_sample
from grindstack.mesh.smoothing import SMOOTH_METHODS, smooth_mesh
from grindstack.mesh.surface import isosurface
from grindstack.mesh.tube_level import tube_raise
from grindstack.meshio import export_mesh
from grindstack.omezarr import open_volume
from grindstack.params import MeshParams
from grindstack.pieces import VolumeView, matrix_spread, save_png
from grindstack.qc import clear_failure_evidence, gate

MIN_FACES = 100  # a surface with fewer faces is treated as "no surface"


def mesh_volume(
    volume: np.ndarray,
    threshold: float,
    spacing_um_zyx: tuple[float, float, float],
    params: MeshParams | None = None,
    *,
    log=None,
    stages: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Array-level pipeline of :func:`mesh_specimen`: ``(verts mm, faces, stats)``;
    ``stages``, where given, gets each step's mesh (:func:`grindstack.fidelity.stage_meshes`).

    Parameters
    ----------
    volume : ndarray (nz, ny, nx)
        Grey volume; the fossil is brighter than ``threshold``.
    threshold : float
        Grey level of the surface.
    spacing_um_zyx : (sz, sy, sx)
        Voxel spacing in µm (slice spacing, row pitch, column pitch).
    params : MeshParams, optional
        The ``mesh`` config (default: the schema's defaults).
    log : logging.Logger, optional
        Where the steps report.
    """
    params = MeshParams() if params is None else params
    v, f, stats, _ = _mesh_pipeline([volume], threshold, spacing_um_zyx, params, log=log, stages=stages)
    pop_thumbnails(stats["islands"])
    return v, f, stats


def _timed(timings: dict, key: str, step, *args, **kwargs):
    """``step(*args, **kwargs)``, the seconds it took stored in ``timings[key]``."""
    t = time.perf_counter()
    out = step(*args, **kwargs)
    timings[key] = time.perf_counter() - t
    return out


def volume_view(volume, threshold: float, spacing_mm_zyx, origin_mm_xyz, sample=None) -> VolumeView:
    """The :class:`grindstack.pieces.VolumeView` of a meshed volume, for :func:`split_islands`:
    the matrix's spread from ``sample`` (voxels of it) or from :func:`grey_sample`."""
    spread = matrix_spread(grey_sample(volume) if sample is None else sample, threshold)
    return VolumeView(volume, float(threshold), tuple(float(s) for s in spacing_mm_zyx),
                      tuple(float(o) for o in origin_mm_xyz), spread)


def _march_volume(holder: list, threshold: float, spacing_um_zyx, params: MeshParams, timings: dict, log=None):
    """Steps 1 and 2 (tube-aware level, average-down, marching cubes) on the volume popped
    from ``holder``. Returns ``(verts, faces, spacing_mm_zyx, grey, occupancy, view, tube)``:
    the spacing of the volume meshed, the volume's :func:`grey_summary`, the meshed volume's
    :func:`boundary_occupancy` and its :class:`grindstack.pieces.VolumeView` (the only
    reference left to the volume: the caller drops it after the clean-up; both of the
    volume, not of the raised level) and the report of
    :func:`grindstack.mesh.tube_level.tube_raise` (``mesh.tube_level``)."""
    volume = holder.pop()
    f = int(params.downsample)
    spacing_mm = np.asarray(spacing_um_zyx, np.float64) / 1000.0
    sample, lo, hi = _grey_pass(volume, 2_000_000)
    grey = summary_of_sample(sample, lo, hi)
    # marching cubes meshes the tube-aware level (a view of the volume), the island rules judge the volume
    marched, tube = _timed(timings, "tube_level_s", tube_raise, volume, threshold, sample, float(params.tube_level),
                           log=log)
    vol = _timed(timings, "downsample_s", downsample_volume, volume, f)
    origin = tuple(((f - 1) / 2.0) * spacing_mm[::-1])  # x, y, z of the first block's centre
    spacing_ds = spacing_mm * f
    v, fc = _timed(timings, "marching_cubes_s", isosurface, vol if marched is volume else
                   downsample_volume(marched, f), threshold, tuple(spacing_ds), params.close_boundary,
                   origin_mm_xyz=origin)
    del marched
    occupancy = boundary_occupancy(vol, threshold)
    # the matrix's spread in the volume meshed (an average-down lowers it)
    view = volume_view(vol, threshold, spacing_ds, origin, sample if f == 1 else None)
    del volume, vol, sample
    if len(fc) < MIN_FACES:
        raise _no_surface(grey, threshold, f"a tiny surface of {len(fc)} faces")
    if log:
        log.info("marching cubes: %d vertices, %d faces", len(v), len(fc))
    return v, fc, spacing_ds, grey, occupancy, view, tube


def smoothing_report(method: str, iterations: int, volume_before_mm3: float, volume_after_mm3: float) -> dict:
    """The ``smoothing`` entry of the stats: the method, the passes, the enclosed volume
    (mm³) before and after, and its change (% of the volume before; 0 when that is 0).

    Parameters
    ----------
    method : str
        Smoothing method.
    iterations : int
        Smoothing passes.
    volume_before_mm3, volume_after_mm3 : float
        Enclosed volume (mm³) before and after smoothing.
    """
    change = 100.0 * (volume_after_mm3 - volume_before_mm3) / volume_before_mm3 if volume_before_mm3 else 0.0
    return {"method": method, "iterations": int(iterations), "volume_before_mm3": volume_before_mm3,
            "volume_after_mm3": volume_after_mm3, "volume_change_pct": change}


def _log_mesh(log, stats: dict) -> None:
    dev = stats["decimation"]
    log.info("mesh: %d faces, %.4g mm³, %.4g mm², watertight=%s, %d component(s); decimation deviation mean "
             "%.3g mm, p95 %.3g mm", stats["faces"], stats["volume_mm3"], stats["area_mm2"], stats["watertight"],
             stats["components"], dev["mean_mm"], dev["p95_mm"])


def _mesh_pipeline(holder: list, threshold: float, spacing_um_zyx, params: MeshParams, log=None,
                   stages: dict | None = None):
    """The pipeline of :func:`mesh_volume`; ``holder`` is a one-item list with the volume,
    emptied at the start so the volume's memory can be released after marching cubes.
    ``stages``, where given, gets each step's mesh (``marching_cubes``, ``islands``,
    ``smoothed``, ``decimated``). Returns ``(verts, faces, stats, (removed_verts, removed_faces))``."""
    stages = {} if stages is None else stages
    if params.smooth_method not in SMOOTH_METHODS:
        raise InputError(
            f"mesh.smooth_method must be one of {', '.join(SMOOTH_METHODS)}, not {params.smooth_method!r}"
        )
    timings = {}
    v, fc, spacing_ds, grey, occupancy, view, tube = _march_volume(holder, threshold, spacing_um_zyx, params, timings, log)
    stages["marching_cubes"] = (v, fc)
    v, fc, rv, rf, islands = _timed(
        timings, "clean_s", split_islands, v, fc, min_island_mm3=params.min_island_mm3,
        min_island_voxels=params.min_island_voxels, voxel_mm3=float(np.prod(spacing_ds)),
        voxel_mm=float(np.max(spacing_ds)), min_island_faces=params.min_island_faces,
        min_island_fraction=params.min_island_fraction, keep_largest=params.keep_largest,
        keep_elongated=params.keep_elongated, view=view, log=log, screen_grains=params.screen_grains)
    islands["matrix"] = view.spread
    del view  # the volume's memory can go now
    if len(fc) < MIN_FACES:
        raise _no_surface(grey, threshold, f"only {len(fc)} faces after island removal")
    stages["islands"] = (v, fc)
    raw_volume = float(face_area_volume(v, fc)[1].sum())
    v, fc = _timed(timings, "smooth_s", smooth_mesh, v, fc, method=params.smooth_method,
                   iterations=params.smooth_iterations,
                   max_shift_mm=float(params.smooth_max_shift_voxels) * float(spacing_ds.min()))
    stages["smoothed"] = (v, fc)
    smooth_volume = float(face_area_volume(v, fc)[1].sum())
    v, fc, dev = _timed(timings, "decimate_s", bounded_decimate, v, fc, ratio=params.decimate_ratio,
                        target_faces=params.decimate_faces,
                        max_mean_mm=float(params.decimate_max_mean_voxels) * float(spacing_ds.min()), log=log)
    stages["decimated"] = (v, fc)
    stats = _timed(timings, "stats_s", mesh_stats, v, fc)
    stats.update(
        threshold=float(threshold),
        spacing_mm=dict(zip(("z", "y", "x"), spacing_ds.tolist(), strict=True)),
        source_spacing_um=dict(zip(("z", "y", "x"), (float(s) for s in spacing_um_zyx), strict=True)),
        downsample=int(params.downsample),
        grey_levels=grey,
        smoothing=smoothing_report(params.smooth_method, params.smooth_iterations, raw_volume, smooth_volume),
        decimation=dev,
        islands=islands,
        box_occupancy=occupancy,
        tube_level=tube,
        timings_s=timings,
    )
    if log:
        _log_mesh(log, stats)
    return v, fc, stats, (rv, rf)


def is_omezarr(path: Path) -> bool:
    """True when ``path`` is an OME-Zarr volume (a ``.zarr`` folder), not a TIFF."""
    path = Path(path)
    return path.suffix == ".zarr" or path.is_dir()


def volume_name(path: Path) -> str:
    """The reconstruction's name of a volume file: ``whole`` for ``whole.tif`` and
    ``whole.ome.zarr`` (the mesh's object name in the OBJ and GLB)."""
    name = Path(path).name
    for suffix in (".ome.zarr", ".zarr"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return Path(path).stem


def _input_paths(volume_path, threshold_json, volume_json) -> tuple[Path, Path, Path]:
    """``(volume, threshold JSON, volume JSON)`` of :func:`mesh_specimen` as paths, the
    volume's JSON beside a TIFF by default (an OME-Zarr volume must name it)."""
    volume_path = Path(volume_path)
    if volume_json is None and is_omezarr(volume_path):
        raise InputError(f"{volume_path}: an OME-Zarr volume needs its summary JSON (volume_json=<recon>.json)")
    return volume_path, Path(threshold_json), volume_path.with_suffix(".json") if volume_json is None else Path(volume_json)


def _read_specimen(volume_path: Path, threshold_json: Path, log=None):
    """The threshold, the volume (in a one-item list, see :func:`_mesh_pipeline`) and its
    spacing (µm, z y x). An OME-Zarr volume is its level 0 opened, not read: every step
    reads slabs of it."""
    if not volume_path.exists():
        raise InputError(f"{volume_path}: volume file does not exist")
    threshold = read_threshold(threshold_json)
    if is_omezarr(volume_path):
        volume, spacing_um = open_volume(volume_path, 0)
    else:
        volume, spacing_um = read_volume_tiff(volume_path)
    if log:
        log.info("%s: volume %s %s, spacing %s µm (z, y, x), threshold %g", volume_path, tuple(volume.shape),
                 volume.dtype, spacing_um, threshold)
    return threshold, [volume], spacing_um


def shift_to_registered_frame(verts: np.ndarray, removed_verts: np.ndarray, stats: dict, shift_mm_xyz):
    """Move the mesh, the removed islands and the boxes in ``stats`` (updated in place, with
    ``origin_shift_mm_xyz``) by ``shift_mm_xyz`` (:func:`grindstack.imaging.block_origin_mm`). Returns
    ``(verts, removed_verts)``.

    Parameters
    ----------
    verts, removed_verts : ndarray (n, 3)
        The mesh's and the removed islands' vertices (mm).
    stats : dict
        The stats of :func:`_mesh_pipeline` (``bbox_mm`` and ``islands``).
    shift_mm_xyz : (x, y, z)
        The shift (mm).
    """
    shift = shift_mm_xyz
    if any(shift):
        verts = verts + np.asarray(shift)
        for key in ("min", "max"):
            stats["bbox_mm"][key] = (np.asarray(stats["bbox_mm"][key]) + shift).tolist()
    stats["origin_shift_mm_xyz"] = list(shift)
    if any(shift) and len(removed_verts):
        removed_verts = removed_verts + np.asarray(shift)
    for r in piece_records(stats["islands"]):
        for key in ("min", "max"):
            r["bbox_mm"][key] = (np.asarray(r["bbox_mm"][key]) + shift).tolist()
    return verts, removed_verts


def pop_thumbnails(islands: dict) -> list[tuple[dict, np.ndarray]]:
    """Take the thumbnails (RGB arrays) out of the pieces the rule judged in ``islands``
    (:func:`island_report`): ``[(record, image), ...]``, kept pieces first."""
    out = []
    for r in islands.get("kept_by_rule", []) + islands.get("rejected_by_rule", []):
        img = r.pop("thumbnail", None)
        if img is not None:
            out.append((r, img))
    return out


def write_piece_thumbnails(islands: dict, folder: Path) -> None:
    """Write the thumbnail of every piece the rule judged (kept: ``kept_01.png``...,
    removed: ``removed_01.png``...) into ``folder``, replaced whole (written beside it
    first: a killed job leaves the old folder or none), and record each file's path in its
    piece's ``thumbnail``."""
    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    counts = {"kept": 0, "removed": 0}
    kept_ids = {id(r) for r in islands.get("kept_by_rule", [])}
    for r, img in pop_thumbnails(islands):
        kind = "kept" if id(r) in kept_ids else "removed"
        counts[kind] += 1
        name = f"{kind}_{counts[kind]:02d}.png"
        save_png(img, tmp / name)
        r["thumbnail"] = str(folder / name)
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)


def _gate_mesh(stats: dict, close_boundary: bool, *, contact_png, removed_ply, specimen: str, qc_strict: bool,
               qc_failed_dir, pieces_dir=None, log=None) -> dict:
    """:func:`mesh_checks` of the mesh through :func:`grindstack.qc.gate` (raises when strict and failing)."""
    checks = mesh_checks(stats, stats["islands"], stats["box_occupancy"], close_boundary=close_boundary,
                         figures={"contact_sheet": str(contact_png) if contact_png else None,
                                  "removed": str(removed_ply) if removed_ply else None,
                                  "pieces": str(pieces_dir) if pieces_dir else None})
    return gate(checks, specimen=specimen, strict=qc_strict, log=log,
                evidence=(Path(qc_failed_dir), []) if qc_failed_dir else None)


EMPTY_PLY = (b"ply\nformat binary_little_endian 1.0\ncomment no island was removed\n"
             b"element vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
             b"element face 0\nproperty list uchar int vertex_indices\nend_header\n")


def write_removed_islands(verts: np.ndarray, faces: np.ndarray, path: Path) -> None:
    """The islands the clean-up removed as a binary PLY (mm); a valid PLY without elements when none was.

    Parameters
    ----------
    verts, faces : ndarray
        The removed islands (mm; no faces when none was removed).
    path : Path
        The PLY file (written atomically).
    """
    if len(faces):
        export_mesh(verts, faces, ply=path)
    else:
        with atomic_path(Path(path)) as tmp:
            tmp.write_bytes(EMPTY_PLY)


def _write_side_files(removed_verts, removed_faces, removed_ply: Path | None, qc_failed_dir: Path | None) -> None:
    """The removed islands' PLY (when asked for), and the QC failure evidence of an earlier
    run cleared (the mesh passed)."""
    if removed_ply is not None:
        write_removed_islands(removed_verts, removed_faces, removed_ply)
    if qc_failed_dir:
        clear_failure_evidence(qc_failed_dir)


def _write_stats(stats: dict, stats_json: Path, timing_json: Path | None, volume_path: Path, threshold_json: Path):
    """The stats JSON (without the timings, byte-identical run to run) and the timing JSON
    (the key ``volume_path`` names the volume read, a TIFF or an OME-Zarr folder)."""
    stats["volume_path"] = str(volume_path)
    stats["threshold_json"] = str(threshold_json)
    stats["units"] = {"ply_stl_obj": "mm", "glb": "m (mm vertex data, node scale 0.001, z-up rotated to glTF +Y)"}
    timings = stats.pop("timings_s")
    write_json(stats_json, stats)
    if timing_json is not None:
        write_json(timing_json, {"volume_path": str(volume_path), "timings_s": timings})
    stats["timings_s"] = timings


def mesh_specimen(
    volume_path: Path, threshold_json: Path, params: MeshParams | None = None, *,
    out_ply: Path, out_stl: Path, out_obj: Path, out_glb: Path, stats_json: Path, timing_json: Path | None = None,
    removed_ply: Path | None = None, contact_png: Path | None = None, qc_strict: bool = True,
    qc_failed_dir: Path | None = None, specimen: str = "", volume_json: Path | None = None,
    pieces_dir: Path | None = None, log=None,
) -> dict:
    """Mesh a volume at the threshold in ``threshold_json``; write the mesh files and the
    stats JSON. Returns the stats. An OME-Zarr volume is read slab by slab (level 0,
    :data:`SLAB_VOXELS`), never whole; a TIFF whole. The same array gives the same files.

    Parameters
    ----------
    volume_path, threshold_json : Path
        The volume (``<recon>.ome.zarr``, or a TIFF; spacing in µm) and its ``threshold.json``.
    params : MeshParams, optional
        The ``mesh`` config (default: the schema's defaults).
    out_ply, out_stl, out_obj, out_glb : Path
        The mesh as PLY, STL, OBJ (mm) and GLB (metres via node scale).
    stats_json, timing_json : Path
        The stats (byte-identical run to run) and the seconds each step took (``{"timings_s": ...}``).
    removed_ply, pieces_dir : Path, optional
        The islands removed by the clean-up (same frame; an empty PLY when none), and the
        thumbnails of the pieces the island rule judged (:func:`write_piece_thumbnails`).
    contact_png : Path, optional
        The contact sheet the QC points to.
    qc_strict, qc_failed_dir, specimen
        :func:`mesh_checks` go through :func:`grindstack.qc.gate` (under ``"qc"``): strict, a mesh that is the
        block stops here, the checks go to ``qc_failed_dir``; ``specimen`` names it (default: from the path).
    volume_json : Path, optional
        The volume's ``<recon>.json`` (its average-down places the mesh in the registered
        frame, :func:`grindstack.imaging.block_origin_mm`; required with an OME-Zarr, default
        beside a TIFF; a missing file = not averaged down).

    Raises
    ------
    InputError
        Naming the files when the threshold gives no usable surface (grey levels, a suggestion).
    """
    params = MeshParams() if params is None else params
    t0 = time.perf_counter()
    volume_path, threshold_json, volume_json = _input_paths(volume_path, threshold_json, volume_json)
    threshold, holder, spacing_um = _read_specimen(volume_path, threshold_json, log)
    read_s = time.perf_counter() - t0
    try:
        v, f, stats, (rv, rf) = _mesh_pipeline(holder, threshold, spacing_um, params, log=log)
    except InputError as exc:
        raise InputError(f"{volume_path} with {threshold_json}: {exc}") from None
    # an averaged-down volume's first voxel is at the centre of a block of registered voxels: into that frame
    v, rv = shift_to_registered_frame(v, rv, stats, block_origin_mm(volume_json, spacing_um))
    write_piece_thumbnails(stats["islands"], pieces_dir) if pieces_dir is not None else pop_thumbnails(stats["islands"])
    stats["qc"] = _gate_mesh(stats, params.close_boundary, contact_png=contact_png, removed_ply=removed_ply,
                             specimen=specimen or volume_path.parent.parent.name, qc_strict=qc_strict,
                             qc_failed_dir=qc_failed_dir, pieces_dir=pieces_dir, log=log)
    t = time.perf_counter()
    export_mesh(v, f, ply=out_ply, stl=out_stl, obj=out_obj, glb=out_glb, name=volume_name(volume_path))
    _write_side_files(rv, rf, removed_ply, qc_failed_dir)
    stats["timings_s"].update(read_s=read_s, export_s=time.perf_counter() - t, total_s=time.perf_counter() - t0)
    _write_stats(stats, stats_json, timing_json, volume_path, threshold_json)
    return stats
