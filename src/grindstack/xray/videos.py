"""The X-ray videos of the workflow: the volume read (an OME-Zarr level within
:data:`XRAY_MAX_VOXELS`, its threshold and display), the parts of an assembly placed, and the MP4
and poster written (:func:`xray_video`, :func:`xray_assembly_video`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import zarr

from grindstack.framing import bounding_sphere, frame_angles_deg
from grindstack.imaging import block_origin_mm, read_threshold
from grindstack.io import InputError, Mp4Writer, read_volume_tiff, write_image
from grindstack.meshio import read_ply
from grindstack.omezarr import level_spacing_um, open_level
from grindstack.palette import xray_colormap_lut
from grindstack.params import RenderParams, XrayParams
from grindstack.xray.frames import XRAY_DEFAULTS, _gamma, _project_all, xray_contrast, xray_display
from grindstack.xray.parts import XrayPart, _check_mode
from grindstack.xray.projector import XrayProjector

_LOG = logging.getLogger(__name__)


#: The X-ray reads an OME-Zarr volume's level 0 when it has at most this many voxels, else
#: the finest level within it (its spacing and translation from the NGFF metadata, so the
#: X-ray keeps its size in mm): 256 Mi voxels, 256 MiB of uint8 (a few times that while
#: it is resampled).
XRAY_MAX_VOXELS = 2**28


def _threshold_of(threshold, threshold_json) -> float | None:
    """The threshold given as a number, else read from ``threshold_json``, else None."""
    if threshold is not None:
        return float(threshold)
    return None if threshold_json is None else read_threshold(Path(threshold_json))


def _level_translation_um(path: Path, level: int) -> np.ndarray:
    """The NGFF ``translation`` (µm, z y x) of one level of an OME-Zarr volume (0 without one)."""
    ds = zarr.open_group(str(path), mode="r").attrs["multiscales"][0]["datasets"][level]
    t = [c["translation"] for c in ds["coordinateTransformations"] if c["type"] == "translation"]
    return np.asarray(t[0] if t else (0.0, 0.0, 0.0), float)


def xray_level(volume_path: Path, max_voxels: int | None = None) -> int:
    """The level of an OME-Zarr volume the X-ray reads: 0 when it has at most ``max_voxels``
    (default :data:`XRAY_MAX_VOXELS`) voxels, else the finest level within it (the coarsest
    when none is)."""
    max_voxels = XRAY_MAX_VOXELS if max_voxels is None else int(max_voxels)
    n = len(level_spacing_um(Path(volume_path)))
    for level in range(n):
        if math.prod(open_level(Path(volume_path), level).shape) <= max_voxels:
            return level
    return n - 1


def read_xray_volume(volume_path: Path, volume_json: Path | None = None, max_voxels: int | None = None, log=None):
    """``(volume, spacing_um_zyx, origin_mm_xyz)`` the X-ray projects: a TIFF read whole, or
    the level of an OME-Zarr folder :func:`xray_level` picks (only that level is read).
    ``origin_mm_xyz`` is voxel (0, 0, 0)'s centre in the registered frame, exactly as the
    mesh stage places an averaged-down volume's mesh (from ``volume_json``), plus the
    level's NGFF translation.

    Parameters
    ----------
    volume_path : Path
        ``<recon>.ome.zarr`` (or a volume TIFF).
    volume_json : Path, optional
        The volume's ``<recon>.json`` (its average-down factors); default beside a TIFF
        (required with an OME-Zarr); a missing file = not averaged down.
    max_voxels : int, optional
        The voxel budget (default :data:`XRAY_MAX_VOXELS`).
    log : logging.Logger, optional
        Told which level is read.
    """
    path = Path(volume_path)
    if path.suffix != ".zarr" and not path.is_dir():
        vol, spacing = read_volume_tiff(path)
        return vol, spacing, block_origin_mm(path.with_suffix(".json") if volume_json is None else volume_json, spacing)
    if volume_json is None:
        raise InputError(f"{path}: an OME-Zarr volume needs its summary JSON (volume_json=<recon>.json)")
    level = xray_level(path, max_voxels)
    spacing = level_spacing_um(path)
    origin = np.asarray(block_origin_mm(Path(volume_json), spacing[0]))  # voxel (0, 0, 0) of level 0
    origin = origin + _level_translation_um(path, level)[::-1] / 1000.0
    vol = open_level(path, level)[...]
    if log and level:
        log.info("%s: level %d, %s voxels, read (level 0 is over the X-ray's voxel budget)", path, level, vol.shape)
    return vol, spacing[level], tuple(float(v) for v in origin)


def _write_xray(proj: XrayProjector, angles, out_mp4: Path, out_poster: Path, *, fps, gamma, lut, direction,
                threads, log, t0, t1) -> dict:
    imgs = _project_all(proj, angles, proj.mode, threads)
    t2 = time.perf_counter()
    lo, hi = xray_contrast(imgs, proj.mode)
    with Mp4Writer(out_mp4, fps=fps) as w:
        for im in imgs:
            w.write(xray_display(im, lo, hi, gamma, lut))
    poster = xray_display(proj.project(direction * 45.0), lo, hi, gamma, lut)
    if poster.ndim == 2:
        poster = np.repeat(poster[:, :, None], 3, axis=2)
    write_image(Path(out_poster), poster)
    fps_achieved = len(angles) / max(t2 - t1, 1e-9)
    log.info("X-ray (%s): %d frames of %dx%d px in %.2f s (%.1f frames/s); contrast %.4g-%.4g, gamma %g",
             proj.mode, len(angles), proj.width, proj.height, t2 - t1, fps_achieved, lo, hi, gamma)
    return {
        "frames": len(angles),
        "size": proj.size,
        "resolution": [proj.width, proj.height],
        "mm_per_px": proj.pix_mm,
        "px_per_mm": 1.0 / proj.pix_mm,
        "mode": proj.mode,
        "frames_per_second": fps_achieved,
        "seconds_resample": t1 - t0,
        "seconds_total": time.perf_counter() - t0,
        "contrast": [lo, hi],
        "gamma": gamma,
        "centre_mm": [float(v) for v in proj.centre],
        "radius_mm": proj.radius,
        "grid_zyx": list(proj.grid_shape),
        "parts": proj.part_info,
    }


def xray_settings(**changes) -> XrayParams:
    """The X-ray's settings with the ``render`` section's defaults (the schema's), but for
    ``gamma`` and ``resolution`` None (the mode's gamma; the video's own frame size), with
    ``changes`` (field names of :class:`grindstack.params.XrayParams`) applied: for callers
    outside the workflow, which takes its settings from the config."""
    base = XrayParams(frames=RenderParams.frames, fps=RenderParams.fps, mode=XRAY_DEFAULTS["mode"], gamma=None,
                      colormap=XRAY_DEFAULTS["colormap"], axis=RenderParams.axis,
                      elevation_deg=RenderParams.elevation_deg, direction=RenderParams.direction, resolution=None)
    return dataclasses.replace(base, **changes)


def _display_settings(x: XrayParams):
    """``(mode, gamma, colour lookup table, angles in degrees)`` of an X-ray video, checked."""
    mode = _check_mode(x.mode)
    return mode, _gamma(x.gamma, mode), xray_colormap_lut(x.colormap), frame_angles_deg(x.frames, x.direction)


def _placed_part(rec: dict, tif, thr, ply, keep_radius_vox: int, mode: str, log,
                 volume_json=None) -> tuple[XrayPart, np.ndarray]:
    """One assembly part for the X-ray: its volume (:func:`read_xray_volume`) placed by
    ``rec["matrix_mm"]``, its threshold (a grey level or a ``threshold.json``), and the
    vertices of its placed mesh."""
    m = np.asarray(rec["matrix_mm"], float)
    vol, spacing, origin = read_xray_volume(Path(tif), volume_json, log=log)
    t = _threshold_of(None, thr) if isinstance(thr, (str, os.PathLike)) else _threshold_of(thr, None)
    v, _ = read_ply(Path(ply))
    keep = None
    if mode == "fossil":
        inv = np.linalg.inv(m)
        keep = v @ inv[:3, :3].T + inv[:3, 3]  # back to the part's registered frame
    log.info("part %s: volume %s %s, spacing %s µm, threshold %s", rec["name"], tif, vol.shape, spacing, t)
    part = XrayPart(vol, spacing, matrix_mm=m, origin_mm=origin, threshold=t,
                    keep_points_mm=keep, keep_radius_vox=int(keep_radius_vox), name=f"{rec['name']} ({tif})")
    return part, v


def _placement_records(placement_json: Path, part_names, n_volumes: int, n_thresholds: int, n_meshes: int) -> list:
    """The parts of an assembly's ``placement.json``, checked against the inputs given."""
    recs = json.loads(placement_json.read_text())["parts"]
    names = [r["name"] for r in recs]
    if part_names is not None and list(part_names) != names:
        raise InputError(f"{placement_json}: parts {names} differ from the assembly's {list(part_names)}; "
                         "rerun the assemble rule")
    if not (n_volumes == n_thresholds == n_meshes == len(recs)):
        raise InputError(f"{placement_json}: {len(recs)} parts, but {n_volumes} volumes, {n_thresholds} "
                         f"thresholds and {n_meshes} placed meshes were given")
    return recs


def xray_video(
    volume_path: Path,
    out_mp4: Path,
    out_poster: Path,
    settings: XrayParams | None = None,
    *,
    threshold: float | None = None,
    threshold_json: Path | None = None,
    mesh_ply: Path | None = None,
    keep_radius_vox: int = 1,
    max_size: int = 480,
    threads: int = 1,
    volume_json: Path | None = None,
    log=None,
) -> dict:
    """Write a virtual X-ray turntable of a volume (read by :func:`read_xray_volume` with
    ``volume_json``): MP4 and a poster PNG (1/8 turn).

    ``mode`` ``fossil`` (default) needs the specimen's ``threshold`` (or its
    ``threshold_json``) and projects the volume prepared as for the mesh (see
    :class:`XrayProjector`). With ``mesh_ply`` (the reconstruction's mesh, in the
    registered frame) the fossil X-ray keeps only the pieces the mesh kept and is framed
    exactly as :func:`render_turntable` frames that mesh, so at the same ``resolution``
    (w, h) the two videos match frame for frame; without it, it is framed on the fossil.
    ``mean`` and ``max`` show the whole block and are framed on it.

    ``settings`` (the workflow's :meth:`grindstack.project.Project.xray_params`; None:
    :func:`xray_settings`'s defaults) holds the display: ``mode``; frames of ``resolution``
    (None: ``max_size`` square); angles and view directions the turntable's for the same
    ``frames``, ``axis``, ``elevation_deg`` and ``direction``; ``fps``; ``gamma`` (None:
    ``render.xray_gamma``'s default, 0.7, in fossil mode, else 1) and ``colormap`` (a
    matplotlib colormap name; ``grey``). Returns frame count, size, mm per pixel, frames per
    second achieved (projection only), the contrast and the framing.
    """
    log = log or _LOG
    t0 = time.perf_counter()
    x = settings or xray_settings()
    mode, g, lut, angles = _display_settings(x)
    thr = _threshold_of(threshold, threshold_json)
    vol, spacing, origin = read_xray_volume(Path(volume_path), volume_json, log=log)
    log.info("X-ray of %s: shape %s, spacing %s µm, mode %s%s", volume_path, vol.shape, spacing, mode,
             f", threshold {thr:g}" if mode == "fossil" and thr is not None else "")
    verts = read_ply(Path(mesh_ply))[0] if mesh_ply is not None and mode == "fossil" else None
    centre, radius = bounding_sphere(verts) if verts is not None else (None, None)  # the turntable's framing
    resolution = x.resolution or (max_size, max_size)
    part = XrayPart(vol, spacing, origin_mm=origin, threshold=thr,
                    keep_points_mm=verts if mode == "fossil" else None, keep_radius_vox=keep_radius_vox,
                    name=str(volume_path))
    proj = XrayProjector(parts=[part], mode=mode, resolution=resolution, centre_mm=centre, radius_mm=radius,
                         axis=str(x.axis).lower(), elevation_deg=x.elevation_deg, direction=x.direction, log=log)
    del vol, part
    t1 = time.perf_counter()
    log.info("resampled to %s voxels of %s mm (x, y, z) in %.2f s", proj.grid_shape, np.round(proj.h, 4), t1 - t0)
    res = _write_xray(proj, angles, Path(out_mp4), Path(out_poster), fps=x.fps, gamma=g, lut=lut,
                      direction=x.direction, threads=threads, log=log, t0=t0, t1=t1)
    res.update(colormap=x.colormap or "grey", threshold=thr, framed_on="volume" if verts is None else "mesh")
    return res


def xray_assembly_video(
    placement_json: Path,
    volumes: list[Path],
    thresholds: list,
    part_meshes: list[Path],
    out_mp4: Path,
    out_poster: Path,
    settings: XrayParams | None = None,
    *,
    part_names: list[str] | None = None,
    keep_radius_vox=1,
    threads: int = 1,
    volume_jsons: list[Path] | None = None,
    log=None,
) -> dict:
    """Virtual X-ray of an assembly: every part's volume placed by its ``matrix_mm`` in
    ``placement_json`` (the assembly's record, mm, registered frame -> reference frame)
    and projected together. The fossil X-ray is framed like the assembly's turntable (the
    bounding sphere of the placed ``part_meshes``, the ``parts/`` PLYs in the order of
    ``placement.json``); ``mean`` and ``max`` on the placed blocks.

    ``volumes`` and ``thresholds`` (a grey level or a ``threshold.json`` path) are per
    part, in the assembly's order (``volume_jsons`` their ``<recon>.json``, needed with
    OME-Zarr volumes, see :func:`read_xray_volume`); ``keep_radius_vox`` one number or one per part.
    ``part_names``, when given, must equal the names in ``placement_json`` (a stale
    placement is an error). ``settings`` as :func:`xray_video`'s (a ``resolution`` of None:
    480 px square). Other parameters as :func:`xray_video`.
    """

    log = log or _LOG
    t0 = time.perf_counter()
    x = settings or xray_settings()
    mode, g, lut, angles = _display_settings(x)
    resolution = x.resolution or (480, 480)
    recs = _placement_records(Path(placement_json), part_names, len(volumes), len(thresholds), len(part_meshes))
    radii = keep_radius_vox if isinstance(keep_radius_vox, (list, tuple)) else [keep_radius_vox] * len(recs)
    jsons = [None] * len(recs) if volume_jsons is None else volume_jsons
    placed = [_placed_part(rec, tif, thr, ply, r, mode, log, js)
              for rec, tif, thr, ply, r, js in zip(recs, volumes, thresholds, part_meshes, radii, jsons, strict=True)]
    parts, allv = [x[0] for x in placed], [x[1] for x in placed]
    centre, radius = bounding_sphere(np.concatenate(allv)) if mode == "fossil" else (None, None)
    proj = XrayProjector(parts=parts, mode=mode, resolution=resolution, centre_mm=centre, radius_mm=radius,
                         axis=str(x.axis).lower(), elevation_deg=x.elevation_deg, direction=x.direction, log=log)
    del parts
    t1 = time.perf_counter()
    log.info("resampled %d parts to %s voxels of %s mm (x, y, z) in %.2f s", len(recs), proj.grid_shape,
             np.round(proj.h, 4), t1 - t0)
    res = _write_xray(proj, angles, Path(out_mp4), Path(out_poster), fps=x.fps, gamma=g, lut=lut,
                      direction=x.direction, threads=threads, log=log, t0=t0, t1=t1)
    res.update(colormap=x.colormap or "grey", framed_on="placed meshes" if mode == "fossil" else "placed volumes")
    return res
