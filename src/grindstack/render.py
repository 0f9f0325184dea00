"""Turntable videos: Blender Cycles renders of meshes, turning like the virtual X-ray.

Two products share one rotation convention so that the same frame shows the specimen from
the same side:

* :func:`render_turntable` ray-traces one mesh or several parts (PLY/STL/OBJ in mm) with
  Blender Cycles (``bpy`` as a Python module, imported lazily) and writes an MP4, a poster
  PNG and the ``.blend`` scene.
* :func:`grindstack.xray.xray_video` projects the volume from the same sequence of angles.

The rotation convention and the framing (orthographic, on the bounding sphere, so the scale
bar is true everywhere in the picture) are :mod:`grindstack.framing`'s, shared with the X-ray.
"""

from __future__ import annotations

import contextlib
import importlib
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

from grindstack import meshio
from grindstack.framing import (
    auto_scale_bar_mm,
    bounding_sphere,
    camera_basis,
    draw_scale_bar,
    frame_angles_deg,
    ortho_scale_mm,
)
from grindstack.io import InputError, Mp4Writer, atomic_path, read_image, write_image
from grindstack.palette import palette_colour

_LOG = logging.getLogger(__name__)

#: Framing margin: the bounding sphere's diameter is this fraction smaller than the frame.
FRAME_MARGIN = 0.06

#: Presets. A preset supplies the values of ``samples``, ``resolution`` and ``denoise``
#: that :func:`render_turntable` is not given (None), plus light-path bounces and the
#: poster's sample count.
PRESETS: dict[str, dict] = {
    "preview": {
        "samples": 16,
        "resolution": (480, 480),
        "denoise": True,
        "max_bounces": 2,
        "poster_samples": 64,
        "denoise_prefilter": "FAST",
        "denoise_quality": "FAST",
    },
    "publication": {
        "samples": 256,
        "resolution": (1920, 1080),
        "denoise": True,
        "max_bounces": 8,
        "poster_samples": 512,
        "denoise_prefilter": "ACCURATE",
        "denoise_quality": "HIGH",
    },
}

GPU_BACKENDS = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")



# ============================================================================ devices


def select_device(requested: str, available: dict[str, list[str]]) -> tuple[str, str | None]:
    """Choose the Cycles device.

    Parameters
    ----------
    requested : str
        ``"auto"`` (a GPU if there is one, else the CPU), ``"cpu"``, ``"gpu"`` (a GPU or an
        error) or a backend name (``"optix"``, ``"cuda"``, ``"hip"``, ``"oneapi"``,
        ``"metal"``: that backend or an error).
    available : dict
        Backend name -> names of the GPU devices it found (empty list: none).

    Returns
    -------
    (device, backend) : ("CPU", None) or ("GPU", backend), backends preferred in the order
    OPTIX, CUDA, HIP, ONEAPI, METAL.
    """
    req = str(requested).strip().lower()
    found = [b for b in GPU_BACKENDS if available.get(b)]
    if req == "cpu":
        return "CPU", None
    if req in ("auto", "gpu"):
        if found:
            return "GPU", found[0]
        if req == "auto":
            return "CPU", None
        raise InputError(
            f"render.device is 'gpu' but Cycles found no GPU (checked {', '.join(GPU_BACKENDS)}); "
            "set render.device: auto (uses the CPU when there is no GPU) or cpu"
        )
    if req.upper() in GPU_BACKENDS:
        if available.get(req.upper()):
            return "GPU", req.upper()
        raise InputError(
            f"render.device is {requested!r} but Cycles found no {req.upper()} device "
            f"(found: {', '.join(found) or 'no GPU'}); set render.device: auto, gpu or cpu"
        )
    raise InputError(f"render.device must be auto, cpu, gpu or a backend name, not {requested!r}")


def _available_gpus() -> dict[str, list[str]]:
    import bpy

    prefs = bpy.context.preferences.addons["cycles"].preferences
    out: dict[str, list[str]] = {}
    for backend in GPU_BACKENDS:
        try:
            prefs.compute_device_type = backend
        except (TypeError, ValueError):
            continue
        try:
            prefs.refresh_devices()
        except Exception:  # noqa: BLE001 - a broken driver must not stop CPU rendering
            continue
        out[backend] = [d.name for d in prefs.devices if d.type == backend]
    return out


def _configure_device(scene, requested: str, log) -> tuple[str, str | None]:
    import bpy

    with _quiet():
        available = _available_gpus() if str(requested).lower() != "cpu" else {}
    device, backend = select_device(requested, available)
    prefs = bpy.context.preferences.addons["cycles"].preferences
    if device == "GPU":
        prefs.compute_device_type = backend
        prefs.refresh_devices()
        for d in prefs.devices:
            d.use = d.type == backend
        names = [d.name for d in prefs.devices if d.use]
        log.info("Cycles device: GPU %s (%s)", backend, ", ".join(names))
    else:
        log.info("Cycles device: CPU")
    scene.cycles.device = device
    return device, backend


@contextlib.contextmanager
def _quiet():
    """Silence Blender's C-level stdout chatter (render progress lines)."""
    try:
        fd = os.dup(1)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)


# ============================================================================ meshes


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(n, 3)`` float (mm) and triangles ``(m, 3)`` int of a PLY, STL, OBJ or
    ``.glb`` file (:func:`grindstack.meshio.read_mesh`), with ``bpy`` loaded first, as
    pymeshlab (STL, OBJ) must come after it in a process that renders.

    Parameters
    ----------
    path : Path
        The mesh file.
    """
    if Path(path).suffix.lower() not in (".ply", ".glb"):
        importlib.import_module("bpy")  # must load before pymeshlab (Embree symbol clash)
    return meshio.read_mesh(Path(path))


def resolve_preset(preset: str, given: dict) -> dict:
    """The preset's values, overridden by every value in ``given`` that is not None (an
    explicit value wins even when it equals another preset's)."""
    if preset not in PRESETS:
        raise InputError(f"render.preset must be one of {', '.join(PRESETS)}, not {preset!r}")
    p = dict(PRESETS[preset])
    p.update({key: value for key, value in given.items() if value is not None})
    if int(p["samples"]) < 1:
        raise InputError(f"render.samples must be at least 1, not {p['samples']}")
    w, h = (int(v) for v in p["resolution"])
    if w < 16 or h < 16:
        raise InputError(f"render.resolution {w}x{h} is too small (at least 16x16 px)")
    p["resolution"] = (w + w % 2, h + h % 2)
    p["poster_samples"] = max(int(p["samples"]), min(4 * int(p["samples"]), int(p["poster_samples"])))
    return p


# ============================================================================ Blender scene


def _new_mesh_object(name: str, verts: np.ndarray, faces: np.ndarray):
    import bpy

    me = bpy.data.meshes.new(name)
    nv, nf = len(verts), len(faces)
    me.vertices.add(nv)
    me.vertices.foreach_set("co", np.ascontiguousarray(verts, np.float32).ravel())
    me.loops.add(3 * nf)
    me.loops.foreach_set("vertex_index", np.ascontiguousarray(faces, np.int32).ravel())
    me.polygons.add(nf)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * nf, 3, dtype=np.int32))
    me.update(calc_edges=True)
    me.validate(clean_customdata=False)
    if hasattr(me, "shade_smooth"):
        me.shade_smooth()
    else:  # pragma: no cover - Blender < 4.1
        me.polygons.foreach_set("use_smooth", np.ones(nf, bool))
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _material(name: str, colour, roughness: float):
    import bpy

    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # pragma: no cover - older Blender
        mat.use_nodes = True
    bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Base Color"].default_value = (*[float(c) for c in colour[:3]], 1.0)
    bsdf.inputs["Roughness"].default_value = float(roughness)
    bsdf.inputs["Subsurface Weight"].default_value = 0.0
    bsdf.inputs["Metallic"].default_value = 0.0
    mat.diffuse_color = (*[float(c) for c in colour[:3]], 1.0)
    return mat


def _look_at_matrix(location, right, up, back):
    from mathutils import Matrix

    m = Matrix.Identity(4)
    for i in range(3):
        m[i][0], m[i][1], m[i][2], m[i][3] = right[i], up[i], back[i], location[i]
    return m


def _add_area_light(name, centre, direction, distance, size, power):
    import bpy

    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    pos = np.asarray(centre) + d * distance
    light = bpy.data.lights.new(name, type="AREA")
    light.shape = "DISK"
    light.size = float(size)
    light.energy = float(power)
    obj = bpy.data.objects.new(name, light)
    bpy.context.scene.collection.objects.link(obj)
    # Area lights shine along their local -Z: local Z = d (pointing away from the model).
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, d)
    x /= np.linalg.norm(x)
    y = np.cross(d, x)
    obj.matrix_world = _look_at_matrix(pos, x, y, d)
    return obj


def _fcurves(obj) -> list:
    """The F-curves of an object's action (Blender 5's layered actions)."""
    ad = obj.animation_data
    act = ad.action if ad else None
    if act is None:
        return []
    curves = []
    for layer in act.layers:
        for strip in layer.strips:
            bag = strip.channelbag(ad.action_slot)
            if bag is not None:
                curves += list(bag.fcurves)
    return curves


def build_scene(
    parts: list[tuple[str, np.ndarray, np.ndarray, tuple]],
    *,
    frames: int,
    fps: float,
    resolution: tuple[int, int],
    samples: int,
    denoise: bool,
    denoise_prefilter: str = "FAST",
    denoise_quality: str = "HIGH",
    max_bounces: int = 4,
    seed: int = 0,
    roughness: float = 0.55,
    background=(0.05, 0.05, 0.06),
    shadow_catcher: bool = False,
    elevation_deg: float = 20.0,
    axis: str = "z",
    direction: int = 1,
    threads: int = 1,
) -> dict:
    """Build the turntable scene in the current (emptied) Blender session.

    ``parts`` are ``(name, vertices_mm, triangles, colour)``. Returns the framing
    (``centre_mm``, ``radius_mm``, ``ortho_scale_mm``, ``px_per_mm``, ``model_size_mm``).
    """
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.preferences.edit.keyframe_new_interpolation_type = "LINEAR"
    scene = bpy.context.scene
    scene.name = "turntable"
    us = scene.unit_settings
    us.system = "METRIC"
    us.length_unit = "MILLIMETERS"
    us.scale_length = 0.001  # 1 Blender unit = 1 mm

    allv = np.concatenate([p[1] for p in parts])
    centre, radius = bounding_sphere(allv)
    model_size = float((allv.max(0) - allv.min(0)).max())

    pivot = bpy.data.objects.new("turntable_pivot", None)
    pivot.empty_display_type = "PLAIN_AXES"
    pivot.empty_display_size = radius * 0.3
    scene.collection.objects.link(pivot)
    pivot.location = tuple(centre)
    for name, v, f, colour in parts:
        obj = _new_mesh_object(name, v, f)
        obj.data.materials.append(_material(f"{name}_material", colour, roughness))
        obj.parent = pivot
        obj.location = tuple(-centre)

    # Rotation: linear keyframes 0 at frame 1 and a full turn at frame frames+1.
    ai = "xyz".index(axis)
    pivot.rotation_mode = "XYZ"
    pivot.rotation_euler = (0.0, 0.0, 0.0)
    pivot.keyframe_insert("rotation_euler", index=ai, frame=1)
    rot = [0.0, 0.0, 0.0]
    rot[ai] = direction * 2 * math.pi
    pivot.rotation_euler = rot
    pivot.keyframe_insert("rotation_euler", index=ai, frame=frames + 1)
    # Blender's keyframes are Bezier (ease in/out) whatever the preference says: frame i
    # would show 56° instead of 90° at a quarter turn. Make them linear, so frame i is at
    # 360 i / frames degrees, as the X-ray's.
    for fc in _fcurves(pivot):
        for key in fc.keyframe_points:
            key.interpolation = "LINEAR"
    scene.frame_start, scene.frame_end = 1, frames
    scene.render.fps = max(1, int(round(fps)))
    scene.render.fps_base = scene.render.fps / float(fps)

    # Camera: orthographic, framed on the bounding sphere.
    right, up, back = camera_basis(axis, elevation_deg)
    cam_data = bpy.data.cameras.new("camera")
    cam_data.type = "ORTHO"
    ortho = ortho_scale_mm(radius, resolution)
    cam_data.ortho_scale = ortho
    cam_data.sensor_fit = "AUTO"
    dist = 4.0 * radius
    cam_data.clip_start = max(1e-3, 0.05 * radius)
    cam_data.clip_end = 40.0 * radius
    cam = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(cam)
    cam.matrix_world = _look_at_matrix(centre + back * dist, right, up, back)
    scene.camera = cam

    # Studio lights, placed relative to the camera and the bounding sphere. Power scales
    # with distance^2 so the look does not depend on the model's size in mm.
    ld = 5.0 * radius
    key_irr = 3.0
    a_ = -right * 0.75 + up * 0.75 + back * 0.9
    _add_area_light("key", centre, a_, ld, 2.0 * radius, key_irr * math.pi * ld**2)
    _add_area_light("fill", centre, right * 1.0 - up * 0.05 + back * 0.7, ld, 4.0 * radius,
                    0.3 * key_irr * math.pi * ld**2)
    _add_area_light("rim", centre, right * 0.4 + up * 0.8 - back * 1.0, ld, 1.5 * radius,
                    1.2 * key_irr * math.pi * ld**2)

    if shadow_catcher:
        a_vec = np.eye(3)[ai]
        bpy.ops.mesh.primitive_plane_add(size=40.0 * radius, location=tuple(centre - a_vec * radius * 1.01))
        plane = bpy.context.active_object
        plane.name = "shadow_catcher"
        plane.rotation_euler = {0: (0, math.pi / 2, 0), 1: (-math.pi / 2, 0, 0), 2: (0, 0, 0)}[ai]
        plane.is_shadow_catcher = True

    world = bpy.data.worlds.new("background")
    bg = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Color"].default_value = (*[float(c) for c in background[:3]], 1.0)
    bg.inputs["Strength"].default_value = 1.0
    scene.world = world

    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y = resolution
    r.resolution_percentage = 100
    r.film_transparent = False
    r.use_persistent_data = True
    r.threads_mode = "FIXED"
    r.threads = max(1, int(threads))
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "RGB"
    r.image_settings.color_depth = "8"
    r.filepath = "//turntable_frames/frame_"
    c = scene.cycles
    c.samples = int(samples)
    c.preview_samples = min(int(samples), 32)
    c.use_adaptive_sampling = True
    c.seed = int(seed)
    c.use_animated_seed = False
    c.use_denoising = bool(denoise)
    c.denoiser = "OPENIMAGEDENOISE"
    c.denoising_prefilter = denoise_prefilter
    c.denoising_quality = denoise_quality
    c.use_light_tree = False  # three lights and a plain world: the tree costs ~30 % here
    c.denoising_use_gpu = False
    # Blender 5.2's default ("AUTOMATIC", blue noise at these sample counts) renders ~6 % slower
    # per frame here than the tabulated Sobol pattern that 5.0 used by default
    c.sampling_pattern = "TABULATED_SOBOL"
    c.max_bounces = int(max_bounces)
    c.diffuse_bounces = max(1, int(max_bounces) // 2)
    c.glossy_bounces = max(1, int(max_bounces) // 2)
    c.transmission_bounces = 0
    c.volume_bounces = 0
    c.transparent_max_bounces = 2
    c.caustics_reflective = False
    c.caustics_refractive = False
    scene.view_settings.view_transform = "AgX"
    with contextlib.suppress(TypeError, ValueError):
        scene.view_settings.look = "AgX - Medium High Contrast"
    px_per_mm = max(resolution) / ortho
    return {
        "centre_mm": [float(x) for x in centre],
        "radius_mm": radius,
        "ortho_scale_mm": ortho,
        "px_per_mm": px_per_mm,
        "model_size_mm": model_size,
    }


def _save_blend(path: Path) -> None:
    import bpy

    with atomic_path(path) as tmp:
        tmp.unlink()  # Blender would keep the empty placeholder as a .blend1 backup
        with _quiet():
            bpy.ops.wm.save_as_mainfile(filepath=str(tmp), copy=True, compress=True)
        stray = Path(str(tmp) + "1")
        if stray.exists():
            stray.unlink()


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


def render_turntable(
    mesh_paths: list[Path],
    out_mp4: Path,
    out_poster: Path,
    out_blend: Path,
    *,
    part_colours: list | None = None,
    preset: str = "preview",
    frames: int = 36,
    fps: float = 12,
    resolution=None,
    samples: int | None = None,
    denoise: bool | None = None,
    seed: int = 0,
    device: str = "auto",
    base_colour=(0.8, 0.72, 0.6),
    roughness: float = 0.55,
    background=(0.05, 0.05, 0.06),
    shadow_catcher: bool = False,
    elevation_deg: float = 20,
    axis: str = "z",
    direction: int = 1,
    scale_bar_mm="auto",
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
    part_colours : list of RGB triples (linear, 0-1), optional
        One colour per part; default ``base_colour`` for the first part, then a palette.
    preset : {"preview", "publication"}
        ``preview``: 16 samples, 480x480 px; ``publication``: 256 samples, 1920x1080 px,
        deeper light paths and a 512-sample poster. **Rule:** ``samples``, ``resolution``
        and ``denoise`` not given (None) take the preset's values; a given value is used
        as given.
    frames, fps : int, float
        Frames per full turn (frame ``i`` at ``direction * 360 * i / frames`` degrees) and
        playback rate.
    samples, denoise, seed : int, bool, int
        Cycles path-tracing samples per pixel, OpenImageDenoise, noise seed.
    device : {"auto", "cpu", "gpu"} or a backend name
        See :func:`select_device`. CPU rendering uses ``threads`` threads.
    base_colour, roughness : Principled BSDF base colour (linear RGB) and roughness;
        subsurface weight is 0.
    background : RGB (linear), the world colour seen behind the model.
    shadow_catcher : bool, a ground plane under the bounding sphere that only shows shadows.
    elevation_deg, axis, direction : see the module's rotation convention.
    scale_bar_mm : "auto", a length in mm, or 0
        Burned into every frame and the poster (bottom left). ``auto``: a round length near
        a fifth to a quarter of the model's largest extent. The camera is orthographic, so
        the bar is true for every depth.
    threads : int, CPU threads of Cycles.
    log : logging.Logger, one line per frame with its render time.

    Returns
    -------
    dict with ``device``, ``backend``, ``frames``, ``seconds_per_frame``, ``seconds_total``,
    ``samples``, ``resolution``, ``px_per_mm``, ``scale_bar_mm``, framing numbers.
    """
    log = log or _LOG
    t_start = time.perf_counter()
    mesh_paths = [Path(p) for p in mesh_paths]
    if not mesh_paths:
        raise InputError("render_turntable needs at least one mesh file")
    for p in mesh_paths:
        if not p.exists():
            raise InputError(f"{p}: mesh file does not exist (make it with the mesh rule first)")
    axis = str(axis).lower()
    camera_basis(axis, elevation_deg)  # validates the axis
    frame_angles_deg(frames, direction)  # validates frames and direction
    params = resolve_preset(
        preset,
        {"samples": samples, "resolution": None if resolution is None else tuple(resolution), "denoise": denoise},
    )
    if part_colours is not None and len(part_colours) != len(mesh_paths):
        raise InputError(
            f"render part_colours has {len(part_colours)} colours for {len(mesh_paths)} parts; "
            "give one [r, g, b] per part"
        )
    colours = []
    for i in range(len(mesh_paths)):
        if part_colours is not None:
            colours.append([float(c) for c in part_colours[i]][:3])
        else:
            colours.append(list(base_colour) if i == 0 else list(palette_colour(i)))
    bar = str(scale_bar_mm).strip().lower()
    if scale_bar_mm in (None, False) or bar in ("0", "0.0", "off", "none", "false"):
        bar_mm = 0.0
    elif bar == "auto":
        bar_mm = "auto"
    else:
        try:
            bar_mm = float(scale_bar_mm)
        except (TypeError, ValueError):
            raise InputError(
                f"render.scale_bar_mm must be auto, a length in mm or 0, not {scale_bar_mm!r}"
            ) from None
    select_device(device, {b: ["any"] for b in GPU_BACKENDS})  # validates the name only
    job = {
        "mesh_paths": [str(p) for p in mesh_paths],
        "out_mp4": str(out_mp4),
        "out_poster": str(out_poster),
        "out_blend": str(out_blend),
        "colours": colours,
        "params": {**params, "resolution": list(params["resolution"])},
        "frames": int(frames),
        "fps": float(fps),
        "seed": int(seed),
        "device": str(device),
        "roughness": float(roughness),
        "background": [float(c) for c in background][:3],
        "shadow_catcher": bool(shadow_catcher),
        "elevation_deg": float(elevation_deg),
        "axis": axis,
        "direction": int(direction),
        "scale_bar_mm": bar_mm,
        "threads": int(threads),
        "preset": preset,
    }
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
        pkg_root = str(Path(__file__).resolve().parents[1])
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


def _turntable_job(job: dict) -> dict:
    """The Blender side of :func:`render_turntable` (runs in the child process)."""
    log = logging.getLogger("grindstack.render.blender")
    import bpy  # first: before anything that loads another Embree

    params = job["params"]
    params["resolution"] = tuple(params["resolution"])
    frames = job["frames"]
    parts = []
    for p, colour in zip(job["mesh_paths"], job["colours"], strict=True):
        t0 = time.perf_counter()
        v, f = read_mesh(Path(p))
        parts.append((Path(p).stem, v, f, tuple(colour)))
        log.info("mesh %s: %d vertices, %d faces, colour %s (read in %.2f s)", p, len(v), len(f),
                 tuple(colour), time.perf_counter() - t0)
    framing = build_scene(
        parts,
        frames=frames,
        fps=job["fps"],
        resolution=params["resolution"],
        samples=params["samples"],
        denoise=params["denoise"],
        denoise_prefilter=params["denoise_prefilter"],
        denoise_quality=params["denoise_quality"],
        max_bounces=params["max_bounces"],
        seed=job["seed"],
        roughness=job["roughness"],
        background=job["background"],
        shadow_catcher=job["shadow_catcher"],
        elevation_deg=job["elevation_deg"],
        axis=job["axis"],
        direction=job["direction"],
        threads=job["threads"],
    )
    scene = bpy.context.scene
    dev, backend = _configure_device(scene, job["device"], log)
    scene.frame_set(1)
    _save_blend(Path(job["out_blend"]))
    log.info("saved Blender scene %s", job["out_blend"])

    bar_mm = job["scale_bar_mm"]
    if bar_mm == "auto":
        bar_mm = auto_scale_bar_mm(framing["model_size_mm"])
    px_per_mm = framing["px_per_mm"]
    bar_info = None

    def finish(img):
        nonlocal bar_info
        if bar_mm > 0:
            img, bar_info = draw_scale_bar(img, bar_mm, px_per_mm)
        return img

    times = []
    with tempfile.TemporaryDirectory(prefix="grindstack_render_") as tmpdir:
        tmp = Path(tmpdir)
        with Mp4Writer(Path(job["out_mp4"]), fps=job["fps"]) as writer:
            for i in range(frames):
                t0 = time.perf_counter()
                img = _render_png(scene, tmp / f"frame_{i:05d}.png", i + 1)
                writer.write(finish(img))
                dt = time.perf_counter() - t0
                times.append(dt)
                log.info("frame %d/%d rendered in %.2f s", i + 1, frames, dt)
        t0 = time.perf_counter()
        scene.cycles.samples = params["poster_samples"]
        poster = _render_png(scene, tmp / "poster.png", 1 + frames / 8.0)
        write_image(Path(job["out_poster"]), finish(poster))
        log.info("poster (%d samples) rendered in %.2f s", params["poster_samples"], time.perf_counter() - t0)
    spf = float(np.mean(times))
    log.info("turntable: %d frames, %.2f s per frame on %s", frames, spf, backend or "CPU")
    return {
        "device": dev,
        "backend": backend,
        "frames": frames,
        "fps": job["fps"],
        "seconds_per_frame": spf,
        "samples": params["samples"],
        "poster_samples": params["poster_samples"],
        "resolution": list(params["resolution"]),
        "denoise": bool(params["denoise"]),
        "preset": job["preset"],
        "scale_bar_mm": float(bar_mm),
        "scale_bar": bar_info,
        **framing,
    }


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


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1]))
