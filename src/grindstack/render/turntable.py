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
import dataclasses
import gzip
import json
import logging
import math
import os
import re
import struct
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
from grindstack.params import RenderParams, resolve_preset

_LOG = logging.getLogger(__name__)

#: Framing margin: the bounding sphere's diameter is this fraction smaller than the frame.
FRAME_MARGIN = 0.06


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
        import bpy  # noqa: F401  # must load before pymeshlab (Embree symbol clash)
    return meshio.read_mesh(Path(path))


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
    """A disk area light at :func:`area_light_pose`, shining at the centre."""
    import bpy

    pos, x, y, z = area_light_pose(centre, direction, distance)
    light = bpy.data.lights.new(name, type="AREA")
    light.shape = "DISK"
    light.size = float(size)
    light.energy = float(power)
    obj = bpy.data.objects.new(name, light)
    bpy.context.scene.collection.objects.link(obj)
    obj.matrix_world = _look_at_matrix(pos, x, y, z)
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


@dataclasses.dataclass(frozen=True)
class SceneSettings:
    """The resolved settings of one turntable scene: the render parameters with the preset
    applied, as the child process reads them from its JSON job (:meth:`from_job`).

    Parameters
    ----------
    frames : int
        Frames per full turn.
    fps : float
        Playback rate, frames per second.
    resolution : (int, int)
        Width and height of the frames, px.
    samples : int
        Cycles samples per pixel of the video frames.
    denoise : bool
        OpenImageDenoise on.
    denoise_prefilter, denoise_quality : str
        OpenImageDenoise's prefilter and quality (the preset's).
    max_bounces : int
        Total light-path bounces (diffuse and glossy get half each, at least 1).
    seed : int
        Cycles noise seed.
    roughness : float
        Principled BSDF roughness, 0-1.
    background : (float, float, float)
        World colour, linear RGB 0-1.
    shadow_catcher : bool
        A ground plane that shows only the shadows.
    elevation_deg : float
        Camera elevation above the turning plane, degrees.
    axis : str
        Rotation axis, ``x``, ``y`` or ``z`` (lower case).
    direction : int
        Turning direction, 1 or -1.
    threads : int
        CPU threads of Cycles.
    """

    frames: int
    fps: float
    resolution: tuple[int, int]
    samples: int
    denoise: bool
    denoise_prefilter: str = "FAST"
    denoise_quality: str = "HIGH"
    max_bounces: int = 4
    seed: int = 0
    roughness: float = 0.55
    background: tuple[float, ...] = (0.05, 0.05, 0.06)
    shadow_catcher: bool = False
    elevation_deg: float = 20.0
    axis: str = "z"
    direction: int = 1
    threads: int = 1

    @classmethod
    def from_job(cls, job: dict) -> SceneSettings:
        """The scene settings of a JSON job written by :func:`turntable_job`."""
        p = job["params"]
        return cls(
            frames=job["frames"], fps=job["fps"], resolution=tuple(p["resolution"]),
            samples=p["samples"], denoise=p["denoise"], denoise_prefilter=p["denoise_prefilter"],
            denoise_quality=p["denoise_quality"], max_bounces=p["max_bounces"], seed=job["seed"],
            roughness=job["roughness"], background=tuple(job["background"]),
            shadow_catcher=job["shadow_catcher"], elevation_deg=job["elevation_deg"],
            axis=job["axis"], direction=job["direction"], threads=job["threads"],
        )


# ---------------------------------------------------------------------------- pure scene steps


def scene_framing(vertices_mm: np.ndarray, resolution_px: tuple[int, int]) -> dict:
    """The framing of the orthographic camera on the bounding sphere of all the vertices.

    Parameters
    ----------
    vertices_mm : ndarray (n, 3)
        Every part's vertices, mm.
    resolution_px : (int, int)
        Width and height of the frames, px.

    Returns
    -------
    dict with ``centre_mm`` (list of 3 floats), ``radius_mm``, ``ortho_scale_mm`` (the view's
    width along the longer side, mm), ``px_per_mm`` and ``model_size_mm`` (largest extent).
    """
    centre, radius = bounding_sphere(vertices_mm)
    model_size = float((vertices_mm.max(0) - vertices_mm.min(0)).max())
    ortho = ortho_scale_mm(radius, resolution_px)
    return {
        "centre_mm": [float(x) for x in centre],
        "radius_mm": radius,
        "ortho_scale_mm": ortho,
        "px_per_mm": max(resolution_px) / ortho,
        "model_size_mm": model_size,
    }


def turn_keyframes(axis: str, direction: int) -> tuple[int, list[float]]:
    """The Euler index of the rotation axis and the pivot's rotation (radians) at the end of
    the turn (the start is 0 on every axis).

    Parameters
    ----------
    axis : str
        ``x``, ``y`` or ``z``.
    direction : int
        1 or -1.
    """
    ai = "xyz".index(axis)
    rot = [0.0, 0.0, 0.0]
    rot[ai] = direction * 2 * math.pi
    return ai, rot


def playback_rate(fps: float) -> tuple[int, float]:
    """Blender's ``(render.fps, render.fps_base)`` for a rate of ``fps`` frames per second
    (``fps / fps_base == fps`` also for a fractional rate).

    Parameters
    ----------
    fps : float
        Frames per second, > 0.
    """
    rate = max(1, int(round(fps)))
    return rate, rate / float(fps)


def camera_placement(centre_mm: np.ndarray, radius_mm: float, axis: str, elevation_deg: float) -> dict:
    """Where the orthographic camera stands: 4 radii from the centre along ``back``.

    Parameters
    ----------
    centre_mm : ndarray (3,)
        Centre of the bounding sphere, mm.
    radius_mm : float
        Its radius, mm.
    axis : str
        Rotation axis, ``x``, ``y`` or ``z``.
    elevation_deg : float
        Camera elevation, degrees.

    Returns
    -------
    dict with the unit vectors ``right``, ``up``, ``back``, the ``location`` (mm) and the
    ``clip_start`` and ``clip_end`` distances (mm).
    """
    right, up, back = camera_basis(axis, elevation_deg)
    return {
        "right": right, "up": up, "back": back,
        "location": centre_mm + back * (4.0 * radius_mm),
        "clip_start": max(1e-3, 0.05 * radius_mm),
        "clip_end": 40.0 * radius_mm,
    }


def studio_lights(radius_mm: float, right: np.ndarray, up: np.ndarray, back: np.ndarray) -> list[tuple]:
    """The key, fill and rim disk lights, placed relative to the camera and the bounding
    sphere. Power scales with distance², so the look does not depend on the model's size.

    Parameters
    ----------
    radius_mm : float
        Radius of the bounding sphere, mm.
    right, up, back : ndarray (3,)
        The camera's unit vectors (:func:`grindstack.framing.camera_basis`).

    Returns
    -------
    list of ``(name, direction, distance_mm, size_mm, power_w)``; ``direction`` (not unit)
    points from the centre to the light.
    """
    ld = 5.0 * radius_mm
    key_irr = 3.0
    return [
        ("key", -right * 0.75 + up * 0.75 + back * 0.9, ld, 2.0 * radius_mm, key_irr * math.pi * ld**2),
        ("fill", right * 1.0 - up * 0.05 + back * 0.7, ld, 4.0 * radius_mm, 0.3 * key_irr * math.pi * ld**2),
        ("rim", right * 0.4 + up * 0.8 - back * 1.0, ld, 1.5 * radius_mm, 1.2 * key_irr * math.pi * ld**2),
    ]


def area_light_pose(centre_mm, direction, distance_mm: float) -> tuple[np.ndarray, ...]:
    """Position and axes of an area light ``distance_mm`` from the centre along ``direction``,
    shining back at it (area lights shine along their local -Z, so local Z is ``direction``).

    Parameters
    ----------
    centre_mm : array (3,)
        What the light points at, mm.
    direction : array (3,)
        From the centre to the light (any length).
    distance_mm : float
        Distance of the light from the centre, mm.

    Returns
    -------
    (position_mm, x, y, z) : the light's location and its local unit axes.
    """
    d = np.array(direction, float)
    d /= np.linalg.norm(d)
    pos = np.asarray(centre_mm) + d * distance_mm
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, d)
    x /= np.linalg.norm(x)
    return pos, x, np.cross(d, x), d


def shadow_plane(centre_mm: np.ndarray, radius_mm: float, axis_index: int) -> tuple[float, tuple, tuple]:
    """Size (mm), location (mm) and Euler rotation (radians) of the shadow-catcher plane: just
    below the bounding sphere along the rotation axis, facing along it.

    Parameters
    ----------
    centre_mm : ndarray (3,)
        Centre of the bounding sphere, mm.
    radius_mm : float
        Its radius, mm.
    axis_index : int
        The rotation axis, 0 (x), 1 (y) or 2 (z).
    """
    a_vec = np.eye(3)[axis_index]
    location = tuple(centre_mm - a_vec * radius_mm * 1.01)
    rotation = {0: (0, math.pi / 2, 0), 1: (-math.pi / 2, 0, 0), 2: (0, 0, 0)}[axis_index]
    return 40.0 * radius_mm, location, rotation


def render_settings(settings: SceneSettings) -> dict:
    """The scene's ``render`` attributes (nested dict: ``image_settings``), in the order set.

    Parameters
    ----------
    settings : SceneSettings
        Uses ``resolution`` (px) and ``threads``.
    """
    return {
        "engine": "CYCLES",
        "resolution_x": settings.resolution[0],
        "resolution_y": settings.resolution[1],
        "resolution_percentage": 100,
        "film_transparent": False,
        "use_persistent_data": True,
        "threads_mode": "FIXED",
        "threads": max(1, int(settings.threads)),
        "image_settings": {"file_format": "PNG", "color_mode": "RGB", "color_depth": "8"},
        "filepath": "//turntable_frames/frame_",
    }


def cycles_settings(settings: SceneSettings) -> dict:
    """The scene's ``cycles`` attributes, in the order set.

    Parameters
    ----------
    settings : SceneSettings
        Uses ``samples``, ``seed``, ``denoise``, ``denoise_prefilter``, ``denoise_quality`` and
        ``max_bounces``.
    """
    bounces = int(settings.max_bounces)
    return {
        "samples": int(settings.samples),
        "preview_samples": min(int(settings.samples), 32),
        "use_adaptive_sampling": True,
        "seed": int(settings.seed),
        "use_animated_seed": False,
        "use_denoising": bool(settings.denoise),
        "denoiser": "OPENIMAGEDENOISE",
        "denoising_prefilter": settings.denoise_prefilter,
        "denoising_quality": settings.denoise_quality,
        "use_light_tree": False,  # three lights and a plain world: the tree costs ~30 % here
        "denoising_use_gpu": False,
        # Blender 5.2's default ("AUTOMATIC", blue noise at these sample counts) renders ~6 %
        # slower per frame here than the tabulated Sobol pattern that 5.0 used by default
        "sampling_pattern": "TABULATED_SOBOL",
        "max_bounces": bounces,
        "diffuse_bounces": max(1, bounces // 2),
        "glossy_bounces": max(1, bounces // 2),
        "transmission_bounces": 0,
        "volume_bounces": 0,
        "transparent_max_bounces": 2,
        "caustics_reflective": False,
        "caustics_refractive": False,
    }


# ---------------------------------------------------------------------------- Blender scene steps


def _apply_settings(target, settings: dict) -> None:
    """Set ``target``'s attributes in order; a dict value sets a nested struct's."""
    for name, value in settings.items():
        if isinstance(value, dict):
            _apply_settings(getattr(target, name), value)
        else:
            setattr(target, name, value)


def _empty_mm_scene():
    """Empty the Blender session; its scene ``turntable`` in mm (1 Blender unit = 1 mm)."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.preferences.edit.keyframe_new_interpolation_type = "LINEAR"
    scene = bpy.context.scene
    scene.name = "turntable"
    us = scene.unit_settings
    us.system = "METRIC"
    us.length_unit = "MILLIMETERS"
    us.scale_length = 0.001  # 1 Blender unit = 1 mm
    return scene


def _add_parts(scene, parts: list[tuple], centre_mm: np.ndarray, radius_mm: float, roughness: float):
    """The pivot (an empty at the centre) and the parts, each with its material, under it."""
    import bpy

    pivot = bpy.data.objects.new("turntable_pivot", None)
    pivot.empty_display_type = "PLAIN_AXES"
    pivot.empty_display_size = radius_mm * 0.3
    scene.collection.objects.link(pivot)
    pivot.location = tuple(centre_mm)
    for name, v, f, colour in parts:
        obj = _new_mesh_object(name, v, f)
        obj.data.materials.append(_material(f"{name}_material", colour, roughness))
        obj.parent = pivot
        obj.location = tuple(-centre_mm)
    return pivot


def _key_turn(scene, pivot, settings: SceneSettings) -> None:
    """Linear keyframes: rotation 0 at frame 1, a full turn at frame frames + 1."""
    ai, end = turn_keyframes(settings.axis, settings.direction)
    pivot.rotation_mode = "XYZ"
    pivot.rotation_euler = (0.0, 0.0, 0.0)
    pivot.keyframe_insert("rotation_euler", index=ai, frame=1)
    pivot.rotation_euler = end
    pivot.keyframe_insert("rotation_euler", index=ai, frame=settings.frames + 1)
    # Blender's keyframes are Bezier (ease in/out) whatever the preference says: frame i
    # would show 56° instead of 90° at a quarter turn. Make them linear, so frame i is at
    # 360 i / frames degrees, as the X-ray's.
    for fc in _fcurves(pivot):
        for key in fc.keyframe_points:
            key.interpolation = "LINEAR"
    scene.frame_start, scene.frame_end = 1, settings.frames
    scene.render.fps, scene.render.fps_base = playback_rate(settings.fps)


def _add_camera(scene, placement: dict, ortho_mm: float) -> None:
    """The orthographic camera at ``placement`` (:func:`camera_placement`)."""
    import bpy

    cam_data = bpy.data.cameras.new("camera")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = ortho_mm
    cam_data.sensor_fit = "AUTO"
    cam_data.clip_start = placement["clip_start"]
    cam_data.clip_end = placement["clip_end"]
    cam = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(cam)
    cam.matrix_world = _look_at_matrix(placement["location"], placement["right"], placement["up"],
                                       placement["back"])
    scene.camera = cam


def _add_shadow_catcher(centre_mm: np.ndarray, radius_mm: float, axis_index: int) -> None:
    import bpy

    size, location, rotation = shadow_plane(centre_mm, radius_mm, axis_index)
    bpy.ops.mesh.primitive_plane_add(size=size, location=location)
    plane = bpy.context.active_object
    plane.name = "shadow_catcher"
    plane.rotation_euler = rotation
    plane.is_shadow_catcher = True


def _add_world(scene, background) -> None:
    import bpy

    world = bpy.data.worlds.new("background")
    bg = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Color"].default_value = (*[float(c) for c in background[:3]], 1.0)
    bg.inputs["Strength"].default_value = 1.0
    scene.world = world


def _set_render_and_colour(scene, settings: SceneSettings) -> None:
    """Cycles, the output format and the AgX view transform."""
    _apply_settings(scene.render, render_settings(settings))
    _apply_settings(scene.cycles, cycles_settings(settings))
    scene.view_settings.view_transform = "AgX"
    with contextlib.suppress(TypeError, ValueError):
        scene.view_settings.look = "AgX - Medium High Contrast"


def build_scene(parts: list[tuple[str, np.ndarray, np.ndarray, tuple]], settings: SceneSettings) -> dict:
    """Build the turntable scene in the current (emptied) Blender session.

    Parameters
    ----------
    parts : list of (name, vertices_mm, triangles, colour)
        The meshes (vertices in mm) and their linear RGB colours.
    settings : SceneSettings
        Frames, rate, resolution, Cycles and look.

    Returns
    -------
    The framing (:func:`scene_framing`).
    """
    scene = _empty_mm_scene()
    framing = scene_framing(np.concatenate([p[1] for p in parts]), settings.resolution)
    centre, radius = np.asarray(framing["centre_mm"]), framing["radius_mm"]
    pivot = _add_parts(scene, parts, centre, radius, settings.roughness)
    _key_turn(scene, pivot, settings)
    cam = camera_placement(centre, radius, settings.axis, settings.elevation_deg)
    _add_camera(scene, cam, framing["ortho_scale_mm"])
    for name, direction, distance, size, power in studio_lights(radius, cam["right"], cam["up"], cam["back"]):
        _add_area_light(name, centre, direction, distance, size, power)
    if settings.shadow_catcher:
        _add_shadow_catcher(centre, radius, "xyz".index(settings.axis))
    _add_world(scene, settings.background)
    _set_render_and_colour(scene, settings)
    return framing


#: The .blend fields Blender fills from the clock, not from the scene: each node's
#: ``identifier`` (random, seeded with the time in µs; it must only be unique within its node
#: tree) and each mesh's ``face_sets_color_seed`` (a hash of the time in s, the colours sculpt
#: mode gives face sets). :func:`stable_blend` sets them from their order in the file.
CLOCK_FIELDS = (("bNode", "identifier"), ("Mesh", "face_sets_color_seed"))
#: Pointer pairs Blender orders by their address in memory (which differs between runs): the
#: two vertices of each edge of the window layout. :func:`stable_blend` orders them by their
#: (reproducible) value in the file; Blender sorts them again when it reads the file.
ADDRESS_ORDERED = (("ScrEdge", "v1", "v2"),)
_STABLE_STRUCTS = {f[0] for f in CLOCK_FIELDS + ADDRESS_ORDERED}
_BHEAD = struct.Struct("<4siQqq")  # file format 1 (Blender 5): code, SDNA index, old address, length, count


def blend_blocks(data: bytes) -> list[tuple[bytes, int, int, int, int]]:
    """``(code, sdna_index, length, count, data_offset)`` of each block of an uncompressed
    ``.blend`` of file format 1 (Blender 5: ``BLENDER17-01v``), up to ``ENDB``."""
    if data[:13] != b"BLENDER17-01v":
        raise ValueError(f"not an uncompressed .blend of file format 1: {data[:17]!r}")
    out, off = [], 17
    while off + _BHEAD.size <= len(data):
        code, sdna, _, length, count = _BHEAD.unpack_from(data, off)
        out.append((code, sdna, length, count, off + _BHEAD.size))
        if code == b"ENDB":
            break
        off += _BHEAD.size + length
    return out


def _dna_strings(data: bytes, p: int, tag: bytes) -> tuple[list[str], int]:
    """The NUL-terminated strings of a DNA1 section (``NAME``, ``TYPE``) at ``p``, and the offset after them."""
    if data[p:p + 4] != tag:
        raise ValueError(f"the .blend's DNA1 block has no {tag.decode()} section where expected")
    (n,), p, out = struct.unpack_from("<i", data, p + 4), p + 8, []
    for _ in range(n):
        end = data.index(b"\0", p)
        out.append(data[p:end].decode("ascii"))
        p = end + 1
    return out, p


def blend_struct_fields(data: bytes, dna_offset: int) -> list[tuple[str, int, dict[str, tuple[int, int]]]]:
    """The file's SDNA (the ``DNA1`` block at ``dna_offset``): per struct index its name,
    its size and ``{field: (offset, size)}`` (array names like ``name[64]`` by their bare name)."""
    def align(q):
        return dna_offset + ((q - dna_offset + 3) & ~3)  # the sections start 4-aligned in the block
    names, p = _dna_strings(data, dna_offset + 4, b"NAME")
    types, p = _dna_strings(data, align(p), b"TYPE")
    p = align(p)
    sizes = struct.unpack_from(f"<{len(types)}h", data, p + 4)
    p = align(p + 4 + 2 * len(types))
    (n_structs,), p, out = struct.unpack_from("<i", data, p + 4), p + 8, []
    for _ in range(n_structs):
        t, n_fields = struct.unpack_from("<hh", data, p)
        pairs, p, fields, off = struct.unpack_from(f"<{2 * n_fields}h", data, p + 4), p + 4 + 4 * n_fields, {}, 0
        for ft, fn in zip(pairs[::2], pairs[1::2], strict=True):
            name = names[fn]
            size = 8 if name.startswith(("*", "(*")) else sizes[ft]
            size *= math.prod(int(d) for d in re.findall(r"\[(\d+)\]", name))
            fields[re.sub(r"^[*(]+|[\[()].*$", "", name)] = (off, size)  # *next, name[64], (*func)()
            off += size
        out.append((types[t], sizes[t], fields))
    return out


def stable_blend(data: bytes) -> bytes:
    """An uncompressed ``.blend`` made the same bytes for the same scene: the fields Blender
    fills from the clock (:data:`CLOCK_FIELDS`) numbered 1, 2, ... in file order (node
    identifiers stay unique within each tree: they are unique in the file), and the pointer
    pairs it orders by memory address (:data:`ADDRESS_ORDERED`) ordered by their file value."""
    blocks = blend_blocks(data)
    dna = next((b for b in blocks if b[0] == b"DNA1"), None)
    if dna is None:
        raise ValueError("the .blend has no DNA1 block")
    structs = blend_struct_fields(data, dna[4])
    out, counter = bytearray(data), 0
    for _, sdna, length, count, offset in blocks:
        name, size, fields = structs[sdna] if 0 <= sdna < len(structs) else ("", 0, {})
        if name not in _STABLE_STRUCTS or size * count > length:
            continue  # (the big blocks, a mesh's arrays, are none of these)
        numbered = [fields[f] for s, f in CLOCK_FIELDS if s == name and f in fields]
        ordered = [(fields[a], fields[b]) for s, a, b in ADDRESS_ORDERED if s == name and a in fields and b in fields]
        for base in range(offset, offset + count * size, size):
            for at, width in numbered:
                counter += 1
                out[base + at: base + at + width] = counter.to_bytes(width, "little")
            for (pa, width), (pb, _) in ordered:
                va, vb = bytes(out[base + pa: base + pa + width]), bytes(out[base + pb: base + pb + width])
                if int.from_bytes(va, "little") > int.from_bytes(vb, "little"):
                    out[base + pa: base + pa + width], out[base + pb: base + pb + width] = vb, va
    return bytes(out)


@contextlib.contextmanager
def _automatic_threads(scene):
    """The scene set to Blender's automatic thread count for the while (the .blend then does
    not depend on the job's threads, and opened elsewhere uses that machine's cores)."""
    mode, threads = scene.render.threads_mode, scene.render.threads
    scene.render.threads_mode, scene.render.threads = "AUTO", 1
    try:
        yield
    finally:
        scene.render.threads_mode, scene.render.threads = mode, threads


def _save_blend(path: Path) -> None:
    """Save the scene as ``path``, the same bytes for the same scene whatever the job's
    threads: saved uncompressed (:func:`_automatic_threads`), the clock's fields numbered
    (:func:`stable_blend`), then gzip-compressed with no time stamp (Blender reads gzip
    .blend files; its own zstd compression is not in Python 3.13)."""
    import bpy

    with atomic_path(path) as tmp:
        raw = tmp.with_name(f"{tmp.stem}.raw.blend")
        try:
            with _quiet(), _automatic_threads(bpy.context.scene):
                bpy.ops.wm.save_as_mainfile(filepath=str(raw), copy=True, compress=False)
            data = stable_blend(raw.read_bytes())
        finally:
            for stray in (raw, Path(str(raw) + "1")):  # Blender's .blend1 backup, if it made one
                stray.unlink(missing_ok=True)
        tmp.write_bytes(gzip.compress(data, compresslevel=6, mtime=0))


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


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1]))
