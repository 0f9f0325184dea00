"""The turntable job: the checked parameters, the Blender child process that renders the MP4,
the poster and the ``.blend`` scene (:func:`render_turntable`), and the child's side of it
(:func:`_turntable_job`, run by ``python -m grindstack.render``).
"""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

from grindstack.framing import (
    auto_scale_bar_mm,
    camera_basis,
    draw_scale_bar,
    frame_angles_deg,
)
from grindstack.io import InputError, Mp4Writer, read_image, write_image
from grindstack.palette import palette_colour
from grindstack.params import RenderParams, resolve_preset
from grindstack.render.blend import _save_blend
from grindstack.render.devices import GPU_BACKENDS, _configure_device, _quiet, select_device
from grindstack.render.scene import build_scene, read_mesh
from grindstack.render.scene_plan import SceneSettings

_LOG = logging.getLogger(__name__)


def _render_png(scene, png: Path, frame: float) -> np.ndarray:
    import bpy

    fi = int(math.floor(frame))
    scene.frame_set(fi, subframe=frame - fi)
    scene.render.filepath = str(png)
    with _quiet():
        bpy.ops.render.render(write_still=True)
    img = read_image(png)
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    return img[:, :, :3]


def existing_mesh_paths(mesh_paths) -> list[Path]:
    """The mesh files as paths, checked to exist.

    Parameters
    ----------
    mesh_paths : list of path-like
        At least one mesh file.
    """
    paths = [Path(p) for p in mesh_paths]
    if not paths:
        raise InputError("render_turntable needs at least one mesh file")
    for p in paths:
        if not p.exists():
            raise InputError(f"{p}: mesh file does not exist (make it with the mesh rule first)")
    return paths


def checked_preset(params: RenderParams) -> dict:
    """Validate the turn (axis, frames, direction) and resolve the preset
    (:func:`resolve_preset`: a resolution or sample count that is None is the preset's).

    Parameters
    ----------
    params : RenderParams
        The turntable's parameters.
    """
    camera_basis(str(params.axis).lower(), params.elevation_deg)  # validates the axis
    frame_angles_deg(params.frames, params.direction)  # validates frames and direction
    resolution = None if params.resolution is None else tuple(params.resolution)
    return resolve_preset(params.preset, {"samples": params.samples, "resolution": resolution,
                                          "denoise": params.denoise})


def part_colour_list(n_parts: int, part_colours: list | None, base_colour) -> list[list[float]]:
    """One linear RGB colour (0-1) per part.

    Parameters
    ----------
    n_parts : int
        Number of parts.
    part_colours : list of RGB triples or None
        The parts' own colours (one each); None: ``base_colour`` for the first part, then
        :func:`grindstack.palette.palette_colour`.
    base_colour : RGB triple
        The first part's colour when ``part_colours`` is None.
    """
    if part_colours is not None and len(part_colours) != n_parts:
        raise InputError(
            f"render part_colours has {len(part_colours)} colours for {n_parts} parts; "
            "give one [r, g, b] per part"
        )
    if part_colours is not None:
        return [[float(c) for c in part_colours[i]][:3] for i in range(n_parts)]
    return [list(base_colour) if i == 0 else list(palette_colour(i)) for i in range(n_parts)]


def parse_scale_bar_mm(scale_bar_mm) -> float | str:
    """The scale bar's length in mm (0.0: off) or ``"auto"``.

    Parameters
    ----------
    scale_bar_mm : str, float or None
        ``auto``, a length in mm, or 0, None, False, ``off``, ``none`` (no bar).
    """
    bar = str(scale_bar_mm).strip().lower()
    if scale_bar_mm in (None, False) or bar in ("0", "0.0", "off", "none", "false"):
        return 0.0
    if bar == "auto":
        return "auto"
    try:
        return float(scale_bar_mm)
    except (TypeError, ValueError):
        raise InputError(
            f"render.scale_bar_mm must be auto, a length in mm or 0, not {scale_bar_mm!r}"
        ) from None


def turntable_job(mesh_paths: list[Path], outputs: tuple[Path, Path, Path], params: RenderParams,
                  preset: dict, colours: list, scale_bar_mm: float | str, threads: int) -> dict:
    """The JSON job of the render child process (:func:`_turntable_job` reads it).

    Parameters
    ----------
    mesh_paths : list of Path
        The meshes (mm).
    outputs : (Path, Path, Path)
        The video, the poster and the ``.blend``.
    params : RenderParams
        The turntable's parameters.
    preset : dict
        The resolved preset (:func:`checked_preset`).
    colours : list of RGB
        One colour per part (:func:`part_colour_list`).
    scale_bar_mm : float or "auto"
        :func:`parse_scale_bar_mm`'s value.
    threads : int
        CPU threads of Cycles.
    """
    out_mp4, out_poster, out_blend = outputs
    return {
        "mesh_paths": [str(p) for p in mesh_paths],
        "out_mp4": str(out_mp4),
        "out_poster": str(out_poster),
        "out_blend": str(out_blend),
        "colours": colours,
        "params": {**preset, "resolution": list(preset["resolution"])},
        "frames": int(params.frames),
        "fps": float(params.fps),
        "seed": int(params.seed),
        "device": str(params.device),
        "roughness": float(params.roughness),
        "background": [float(c) for c in params.background][:3],
        "shadow_catcher": bool(params.shadow_catcher),
        "elevation_deg": float(params.elevation_deg),
        "axis": str(params.axis).lower(),
        "direction": int(params.direction),
        "scale_bar_mm": scale_bar_mm,
        "threads": int(threads),
        "preset": params.preset,
    }


def render_turntable(
    mesh_paths: list[Path],
    out_mp4: Path,
    out_poster: Path,
    out_blend: Path,
    params: RenderParams,
    *,
    part_colours: list | None = None,
    threads: int = 1,
    log=None,
) -> dict:
    """Ray-trace a turntable video of one mesh or several parts with Blender Cycles.

    Parameters
    ----------
    mesh_paths : list of Path
        Meshes in mm (PLY, STL or OBJ). Several paths are parts of one assembly, shown in
        their stored positions, each in its own colour.
    out_mp4, out_poster, out_blend : Path
        The video (H.264), the poster PNG (the view at 1/8 turn rendered with more samples)
        and the Blender scene (units mm, animation keyed) for tweaking by hand.
    params : RenderParams
        The ``render`` section's turntable keys (preset, frames, resolution, samples, look,
        turn, scale bar, device); see :class:`grindstack.params.RenderParams`.
    part_colours : list of RGB triples (linear, 0-1), optional
        One colour per part; default ``params.base_colour`` for the first part, then a palette.
    threads : int
        CPU threads of Cycles.
    log : logging.Logger
        One line per frame with its render time.

    Returns
    -------
    dict with ``device``, ``backend``, ``frames``, ``seconds_per_frame``, ``seconds_total``,
    ``samples``, ``resolution``, ``px_per_mm``, ``scale_bar_mm``, framing numbers.
    """
    log = log or _LOG
    t_start = time.perf_counter()
    mesh_paths = existing_mesh_paths(mesh_paths)
    preset = checked_preset(params)
    colours = part_colour_list(len(mesh_paths), part_colours, params.base_colour)
    bar_mm = parse_scale_bar_mm(params.scale_bar_mm)
    select_device(params.device, {b: ["any"] for b in GPU_BACKENDS})  # validates the name only
    job = turntable_job(mesh_paths, (out_mp4, out_poster, out_blend), params, preset, colours, bar_mm, threads)
    result = _run_blender_job(job, log)
    result["seconds_total"] = time.perf_counter() - t_start
    return result


def _run_blender_job(job: dict, log) -> dict:
    """Run :func:`_turntable_job` in a child Python process.

    Blender (``bpy``) keeps global state and bundles libraries (Embree, OpenImageIO, ...)
    that clash with modules a caller may already have loaded (pymeshlab), so the render
    runs in a fresh interpreter. Its log lines are relayed to ``log``.
    """

    with tempfile.TemporaryDirectory(prefix="grindstack_blender_") as tmpdir:
        job_path = Path(tmpdir) / "job.json"
        res_path = Path(tmpdir) / "result.json"
        job_path.write_text(json.dumps({**job, "result": str(res_path)}))
        env = dict(os.environ)
        pkg_root = str(Path(__file__).resolve().parents[2])  # src/, above grindstack/render/
        env["PYTHONPATH"] = pkg_root + os.pathsep + env.get("PYTHONPATH", "") if env.get("PYTHONPATH") else pkg_root
        proc = subprocess.Popen(
            [sys.executable, "-m", "grindstack.render", str(job_path)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        tail = []
        for line in proc.stderr:
            line = line.rstrip("\n")
            if line.startswith("GSLOG "):
                log.info("%s", line[6:])
            elif line.strip():
                tail = (tail + [line])[-30:]
        rc = proc.wait()
        if res_path.exists():
            res = json.loads(res_path.read_text())
            if "error" in res:
                cls = InputError if res.get("input_error") else RuntimeError
                raise cls(res["error"])
            return res
        raise RuntimeError(f"Blender render process failed (exit {rc}):\n" + "\n".join(tail))


def scale_bar_length_mm(scale_bar_mm: float | str, model_size_mm: float) -> float:
    """The bar's length, mm: :func:`grindstack.framing.auto_scale_bar_mm` for ``"auto"``.

    Parameters
    ----------
    scale_bar_mm : float or "auto"
        The job's value (0: no bar).
    model_size_mm : float
        The model's largest extent, mm.
    """
    return auto_scale_bar_mm(model_size_mm) if scale_bar_mm == "auto" else scale_bar_mm


def burn_scale_bar(image: np.ndarray, bar_mm: float, px_per_mm: float) -> tuple[np.ndarray, dict | None]:
    """The image with the scale bar drawn in (none when ``bar_mm`` is 0) and the bar's geometry.

    Parameters
    ----------
    image : ndarray (h, w, 3) uint8
        A rendered frame.
    bar_mm : float
        Length of the bar, mm; 0: no bar (the image is returned as it is, with None).
    px_per_mm : float
        Scale of the frame, px per mm.
    """
    if bar_mm > 0:
        return draw_scale_bar(image, bar_mm, px_per_mm)
    return image, None


def turntable_result(job: dict, device: tuple[str, str | None], seconds_per_frame: float,
                     bar_mm: float, bar_info: dict | None, framing: dict) -> dict:
    """What the render child process reports to :func:`render_turntable`.

    Parameters
    ----------
    job : dict
        The JSON job (:func:`turntable_job`).
    device : (str, str or None)
        ``("CPU", None)`` or ``("GPU", backend)``.
    seconds_per_frame : float
        Mean render time of a video frame, s.
    bar_mm : float
        The scale bar's length, mm (0: none).
    bar_info : dict or None
        The bar's geometry in the poster (:func:`grindstack.framing.draw_scale_bar`).
    framing : dict
        :func:`scene_framing`'s numbers.
    """
    params = job["params"]
    return {
        "device": device[0],
        "backend": device[1],
        "frames": job["frames"],
        "fps": job["fps"],
        "seconds_per_frame": seconds_per_frame,
        "samples": params["samples"],
        "poster_samples": params["poster_samples"],
        "resolution": list(params["resolution"]),
        "denoise": bool(params["denoise"]),
        "preset": job["preset"],
        "scale_bar_mm": float(bar_mm),
        "scale_bar": bar_info,
        **framing,
    }


def _read_parts(mesh_paths: list[str], colours: list, log) -> list[tuple]:
    """``(name, vertices_mm, triangles, colour)`` of each mesh file."""
    parts = []
    for p, colour in zip(mesh_paths, colours, strict=True):
        t0 = time.perf_counter()
        v, f = read_mesh(Path(p))
        parts.append((Path(p).stem, v, f, tuple(colour)))
        log.info("mesh %s: %d vertices, %d faces, colour %s (read in %.2f s)", p, len(v), len(f),
                 tuple(colour), time.perf_counter() - t0)
    return parts


def _render_video(scene, job: dict, bar_mm: float, px_per_mm: float, tmp: Path, log) -> list[float]:
    """Render the frames into the MP4; their render times, s."""
    frames = job["frames"]
    times = []
    with Mp4Writer(Path(job["out_mp4"]), fps=job["fps"]) as writer:
        for i in range(frames):
            t0 = time.perf_counter()
            img = _render_png(scene, tmp / f"frame_{i:05d}.png", i + 1)
            writer.write(burn_scale_bar(img, bar_mm, px_per_mm)[0])
            dt = time.perf_counter() - t0
            times.append(dt)
            log.info("frame %d/%d rendered in %.2f s", i + 1, frames, dt)
    return times


def _render_poster(scene, job: dict, bar_mm: float, px_per_mm: float, tmp: Path, log) -> dict | None:
    """Render the poster (1/8 turn, the preset's poster samples); the scale bar's geometry."""
    t0 = time.perf_counter()
    samples = job["params"]["poster_samples"]
    scene.cycles.samples = samples
    poster = _render_png(scene, tmp / "poster.png", 1 + job["frames"] / 8.0)
    img, bar_info = burn_scale_bar(poster, bar_mm, px_per_mm)
    write_image(Path(job["out_poster"]), img)
    log.info("poster (%d samples) rendered in %.2f s", samples, time.perf_counter() - t0)
    return bar_info


def _turntable_job(job: dict) -> dict:
    """The Blender side of :func:`render_turntable` (runs in the child process)."""
    log = logging.getLogger("grindstack.render.blender")
    import bpy  # first: before anything that loads another Embree

    parts = _read_parts(job["mesh_paths"], job["colours"], log)
    framing = build_scene(parts, SceneSettings.from_job(job))
    scene = bpy.context.scene
    device = _configure_device(scene, job["device"], log)
    scene.frame_set(1)
    _save_blend(Path(job["out_blend"]))
    log.info("saved Blender scene %s", job["out_blend"])
    bar_mm = scale_bar_length_mm(job["scale_bar_mm"], framing["model_size_mm"])
    with tempfile.TemporaryDirectory(prefix="grindstack_render_") as tmpdir:
        times = _render_video(scene, job, bar_mm, framing["px_per_mm"], Path(tmpdir), log)
        bar_info = _render_poster(scene, job, bar_mm, framing["px_per_mm"], Path(tmpdir), log)
    spf = float(np.mean(times))
    log.info("turntable: %d frames, %.2f s per frame on %s", job["frames"], spf, device[1] or "CPU")
    return turntable_result(job, device, spf, bar_mm, bar_info, framing)


def _child_main(job_path: str) -> int:

    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("GSLOG %(message)s"))
    root = logging.getLogger("grindstack")
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    job = json.loads(Path(job_path).read_text())
    try:
        res = _turntable_job(job)
    except InputError as e:
        res = {"error": str(e), "input_error": True}
    except Exception as e:  # noqa: BLE001 - reported to the parent with the traceback
        res = {"error": f"{type(e).__name__}: {e}\n{traceback.format_exc()}"}
    Path(job["result"]).write_text(json.dumps(res))
    return 0
