"""Turntable videos: Blender Cycles renders of meshes and "virtual X-ray" projections.

Two products share one rotation convention so that the same frame shows the specimen from
the same side:

* :func:`render_turntable` ray-traces one mesh or several parts (PLY/STL/OBJ in mm) with
  Blender Cycles (``bpy`` as a Python module, imported lazily) and writes an MP4, a poster
  PNG and the ``.blend`` scene.
* :func:`xray_video` projects the volume (mean or maximum intensity, numpy/scipy only) from
  the same sequence of angles.

Rotation convention
-------------------
World coordinates are the mesh coordinates in mm: ``(x, y, z) = (column * sx, row * sy,
slice * sz)``. For rotation ``axis`` ``z`` the camera looks along ``+y`` (it stands on the
``-y`` side), image right is ``+x`` and image up is ``+z``; for ``x`` (``y``) the roles are
permuted cyclically: up ``+x`` (``+y``), right ``+y`` (``+z``), camera on the ``-z`` (``-x``)
side. ``elevation_deg`` raises the camera towards the axis' ``+`` end (it looks down on the
model). Frame ``i`` of ``frames`` shows the model rotated by ``direction * 360 * i / frames``
degrees about the axis through the centre of its bounding sphere, right-handed (counter-
clockwise seen from the ``+`` end of the axis for ``direction=+1``). The last frame is one step
before 360°, so the video loops without a repeated frame.

Both products use an orthographic projection framed on the bounding sphere (centre and
radius), so the model stays inside the frame at every angle and the scale bar (turntable)
is true everywhere in the picture.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import itertools
import logging
import math
import os
import tempfile
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from grindstack import meshio
from grindstack.meshio import read_ply
from grindstack.palette import palette_colour

from .io import InputError, Mp4Writer, atomic_path, read_image, read_volume_tiff, write_image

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



# ============================================================================ geometry


def camera_basis(axis: str = "z", elevation_deg: float = 20.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The camera's right, up and back unit vectors in world coordinates.

    ``back`` points from the model towards the camera (the camera looks along ``-back``).
    ``right x up = back`` (right-handed), matching Blender's camera axes (local X, Y, Z).

    Parameters
    ----------
    axis : {"x", "y", "z"}
        Rotation axis of the turntable; at zero elevation it is the image's up direction.
    elevation_deg : float
        Camera elevation above the plane perpendicular to the axis, in degrees.
    """
    try:
        i = "xyz".index(axis.lower())
    except (ValueError, AttributeError):
        raise InputError(f"render axis must be 'x', 'y' or 'z', not {axis!r}") from None
    e = np.eye(3)
    a = e[i]  # up at zero elevation
    right = e[(i + 1) % 3]
    back0 = -e[(i + 2) % 3]
    el = math.radians(float(elevation_deg))
    back = math.cos(el) * back0 + math.sin(el) * a
    up = -math.sin(el) * back0 + math.cos(el) * a
    return right, up, back


def axis_rotation(axis: str, angle_deg: float) -> np.ndarray:
    """3x3 right-handed rotation about the world ``axis`` by ``angle_deg`` degrees."""
    i = "xyz".index(axis.lower())
    t = math.radians(angle_deg)
    c, s = math.cos(t), math.sin(t)
    j, k = (i + 1) % 3, (i + 2) % 3
    r = np.eye(3)
    r[j, j], r[j, k], r[k, j], r[k, k] = c, -s, s, c
    return r


def frame_angles_deg(frames: int, direction: int = 1) -> np.ndarray:
    """Model rotation of each frame: ``direction * 360 * i / frames`` degrees."""
    if int(frames) < 1:
        raise InputError(f"render frames must be at least 1, not {frames}")
    if direction not in (1, -1):
        raise InputError(f"render direction must be 1 or -1, not {direction!r}")
    return direction * 360.0 * np.arange(int(frames)) / int(frames)


def bounding_sphere(points_mm: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (bounding-box centre) and radius (largest distance of a point from it) in mm."""
    p = np.asarray(points_mm, dtype=float).reshape(-1, 3)
    centre = (p.min(0) + p.max(0)) / 2
    radius = float(np.sqrt(((p - centre) ** 2).sum(1).max()))
    return centre, max(radius, 1e-9)


def ortho_scale_mm(radius_mm: float, resolution: tuple[int, int], margin: float = FRAME_MARGIN) -> float:
    """Width (mm) of the orthographic view along the image's longer side so that a sphere
    of ``radius_mm`` fits the shorter side with ``margin``."""
    w, h = resolution
    return 2.0 * radius_mm * (1.0 + margin) * max(w, h) / min(w, h)


def auto_scale_bar_mm(model_size_mm: float) -> float:
    """A round length (1, 2 or 5 x 10^k mm) closest (in ratio) to a fifth-to-quarter of the
    model's size."""
    target = model_size_mm / 4.5
    k = math.floor(math.log10(target))
    cands = [m * 10.0**e for e in (k - 1, k, k + 1) for m in (1, 2, 5)]
    return min(cands, key=lambda c: abs(math.log(c / target)))


# ============================================================================ scale bar

_GLYPHS = {
    "0": ["01110", "10001", "10011", "10101", "11001", "10001", "01110"],
    "1": ["00100", "01100", "00100", "00100", "00100", "00100", "01110"],
    "2": ["01110", "10001", "00001", "00010", "00100", "01000", "11111"],
    "3": ["11111", "00010", "00100", "00010", "00001", "10001", "01110"],
    "4": ["00010", "00110", "01010", "10010", "11111", "00010", "00010"],
    "5": ["11111", "10000", "11110", "00001", "00001", "10001", "01110"],
    "6": ["00110", "01000", "10000", "11110", "10001", "10001", "01110"],
    "7": ["11111", "00001", "00010", "00100", "01000", "01000", "01000"],
    "8": ["01110", "10001", "10001", "01110", "10001", "10001", "01110"],
    "9": ["01110", "10001", "10001", "01111", "00001", "00010", "01100"],
    ".": ["00000", "00000", "00000", "00000", "00000", "01100", "01100"],
    "m": ["00000", "00000", "11010", "10101", "10101", "10101", "10101"],
    " ": ["000"] * 7,
}


def text_mask(text: str, scale: int = 1) -> np.ndarray:
    """Boolean bitmap of ``text`` (digits, '.', 'm', ' ') in a 5x7 font, 1 px spacing."""
    cols = []
    for ch in text:
        g = _GLYPHS.get(ch)
        if g is None:
            raise ValueError(f"no glyph for {ch!r}")
        cols.append(np.array([[c == "1" for c in row] for row in g]))
        cols.append(np.zeros((7, 1), bool))
    m = np.concatenate(cols[:-1], axis=1) if cols else np.zeros((7, 0), bool)
    return np.kron(m, np.ones((scale, scale), bool))


def format_mm(length_mm: float) -> str:
    return f"{length_mm:g} mm"


def draw_scale_bar(
    image: np.ndarray, length_mm: float, px_per_mm: float, colour=None
) -> tuple[np.ndarray, dict]:
    """Burn a horizontal scale bar of ``length_mm`` with its label into the bottom-left
    corner of an RGB uint8 image (returns a copy and the bar's geometry).

    The bar is ``round(length_mm * px_per_mm)`` pixels long. Its colour is white on dark
    backgrounds and black on light ones unless ``colour`` is given.
    """
    img = np.array(image, copy=True)
    h, w = img.shape[:2]
    bar_px = int(round(length_mm * px_per_mm))
    margin = max(2, round(0.04 * min(w, h)))
    thick = max(2, round(min(w, h) / 120))
    scale = max(1, round(min(w, h) / 150))
    if bar_px < 2 or bar_px > w - 2 * margin:
        raise InputError(
            f"scale bar of {length_mm:g} mm is {bar_px} px at {px_per_mm:.3g} px/mm and does not fit a "
            f"{w} px wide frame; choose another render.scale_bar_mm (or auto, or 0 for none)"
        )
    if colour is None:
        corner = img[h - 2 * margin - 7 * scale - thick : h, : margin + bar_px].reshape(-1, img.shape[2])
        colour = (0, 0, 0) if corner[:, :3].mean() > 128 else (255, 255, 255)
    colour = np.asarray(colour, np.uint8)[: img.shape[2]]
    y1 = h - margin
    y0 = y1 - thick
    x0 = margin
    img[y0:y1, x0 : x0 + bar_px] = colour
    label = text_mask(format_mm(length_mm), scale)
    ly1 = y0 - max(2, thick)
    ly0 = ly1 - label.shape[0]
    lw = min(label.shape[1], w - x0)
    if ly0 >= 0:
        region = img[ly0:ly1, x0 : x0 + lw]
        region[label[:, :lw]] = colour
    return img, {"x0": x0, "y0": y0, "y1": y1, "length_px": bar_px, "colour": tuple(int(c) for c in colour)}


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


def _resolve_params(preset: str, given: dict) -> dict:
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
    params = _resolve_params(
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
    import json
    import subprocess
    import sys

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
    import json
    import traceback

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


# ============================================================================ virtual X-ray

#: X-ray projections (``render.xray_mode``): ``fossil`` projects the volume prepared like
#: the mesh (matrix black, the fossil's thickness as brightness), ``mean`` and ``max`` the
#: whole grey volume.
XRAY_MODES = ("fossil", "mean", "max")

#: Fossil mode: width of the soft ramp above the threshold, as a fraction of the volume's
#: grey range (4 grey levels of an 8-bit volume).
FOSSIL_RAMP_FRACTION = 4.0 / 255.0

#: Fossil mode: the projected value shown at full scale is this percentile of the projected
#: fossil over the whole turn (one contrast for the video).
FOSSIL_FULL_SCALE_PERCENTILE = 99.5


def _check_mode(mode: str) -> str:
    if mode not in XRAY_MODES:
        raise InputError(f"render.xray_mode must be one of {', '.join(XRAY_MODES)}, not {mode!r}")
    return mode


def fossil_ramp(grey, threshold: float, ramp: float) -> np.ndarray:
    """The fossil mode's grey-level transfer (float32): 0 at and below ``threshold``, a soft
    (quadratic) ramp over ``ramp`` grey levels above it, then linear with slope 1:
    ``g - threshold - ramp / 2``. Continuous with a continuous slope, so voxels that
    just pass the threshold (noise, matrix speckle) add almost nothing while the fossil
    adds its excess over the threshold."""
    g = np.asarray(grey, np.float32) - np.float32(threshold)
    w = np.float32(max(float(ramp), 1e-6))
    out = np.where(g >= w, g - w / 2, g * g / (2 * w))
    out[g <= 0] = 0.0
    return out.astype(np.float32, copy=False)


def _ramp_lut(dtype, threshold: float, ramp: float) -> np.ndarray | None:
    """:func:`fossil_ramp` of every value of an 8- or 16-bit unsigned dtype (None for others)."""
    dt = np.dtype(dtype)
    if dt not in (np.dtype(np.uint8), np.dtype(np.uint16)):
        return None
    return fossil_ramp(np.arange(np.iinfo(dt).max + 1, dtype=np.float32), threshold, ramp)


@dataclasses.dataclass
class XrayPart:
    """One volume of an X-ray scene.

    Attributes
    ----------
    volume : ndarray (z, y, x), grey levels (fossil bright).
    spacing_um_zyx : voxel size in µm.
    matrix_mm : 4x4 (column vectors, mm) from the volume's registered frame to the scene
        (an assembly's placement); None = identity.
    origin_mm : (x, y, z) mm of voxel (0, 0, 0)'s centre in the registered frame (nonzero
        for averaged-down volumes, as for their meshes).
    threshold : grey level of the fossil (fossil mode).
    keep_points_mm : (n, 3) x, y, z mm in the registered frame, optional: in fossil mode
        only the connected above-threshold regions within ``keep_radius_vox`` voxels of a
        point are kept (pass the mesh's vertices: the X-ray then shows exactly the pieces
        the mesh kept, without the matrix speckle its clean-up removed).
    keep_radius_vox : int, see ``keep_points_mm``.
    name : for messages.
    """

    volume: np.ndarray
    spacing_um_zyx: tuple
    matrix_mm: np.ndarray | None = None
    origin_mm: tuple = (0.0, 0.0, 0.0)
    threshold: float | None = None
    keep_points_mm: np.ndarray | None = None
    keep_radius_vox: int = 1
    name: str = "volume"


def _above_bbox(vol: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(lo, hi) zyx index bounds (hi exclusive) of the voxels above ``threshold``, or None."""
    nz = vol.shape[0]
    anyz = np.zeros(nz, bool)
    anyy = np.zeros(vol.shape[1], bool)
    anyx = np.zeros(vol.shape[2], bool)
    step = max(1, int(4e7 // max(1, vol.shape[1] * vol.shape[2])))
    for z0 in range(0, nz, step):
        m = vol[z0 : z0 + step] > threshold
        anyz[z0 : z0 + step] = m.any(axis=(1, 2))
        anyy |= m.any(axis=(0, 2))
        anyx |= m.any(axis=(0, 1))
    if not anyz.any():
        return None
    lo = np.array([np.argmax(a) for a in (anyz, anyy, anyx)])
    hi = np.array([len(a) - np.argmax(a[::-1]) for a in (anyz, anyy, anyx)])
    return lo, hi


def _fossil_region(part: XrayPart, s_zyx: np.ndarray, log=None) -> dict:
    """Crop box (zyx, hi exclusive) and keep mask (bool over the crop, or None) of a part's
    fossil: the above-threshold voxels, or only the connected pieces the keep points touch."""
    from scipy import ndimage

    vol, t = part.volume, float(part.threshold)
    shape = np.array(vol.shape)
    info: dict = {"threshold": t}
    if part.keep_points_mm is None:
        box = _above_bbox(vol, t)
        if box is None:
            raise InputError(
                f"{part.name}: no voxel is above the threshold {t:g} (grey range {vol.min()}-{vol.max()}); "
                "the fossil X-ray would be empty: check the threshold (threshold.json) or use render.xray_mode mean"
            )
        lo, hi = box
        return {"lo": lo, "hi": hi, "mask": None, **info}
    pts = np.asarray(part.keep_points_mm, float).reshape(-1, 3) - np.asarray(part.origin_mm, float)
    idx = np.rint(pts[:, ::-1] / s_zyx).astype(np.int64)  # zyx voxel index
    r = max(1, int(part.keep_radius_vox))
    inside = np.all((idx >= -r) & (idx < shape + r), axis=1)
    if inside.mean() < 0.5:
        raise InputError(
            f"{part.name}: {100 * (1 - inside.mean()):.0f} % of the mesh's vertices lie outside the volume "
            f"{tuple(int(v) for v in shape)} (z, y, x); the mesh is not of this volume: rerun the mesh rule"
        )
    idx = idx[inside]
    lo = np.maximum(0, idx.min(0) - r - 2)
    hi = np.minimum(shape, idx.max(0) + r + 3)
    sub = vol[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    labels, n = ndimage.label(sub > t, structure=np.ones((3, 3, 3), bool))
    kept = np.zeros(n + 1, bool)
    rel = idx - lo
    sub_shape = np.array(sub.shape)
    for dz in range(-r, r + 1):
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                q = rel + (dz, dy, dx)
                ok = np.all((q >= 0) & (q < sub_shape), axis=1)
                kept[labels[q[ok, 0], q[ok, 1], q[ok, 2]]] = True
    kept[0] = False
    info.update(components=int(n), kept_components=int(kept.sum()))
    if not kept.any():
        raise InputError(
            f"{part.name}: no voxel above the threshold {t:g} lies at the mesh's surface; the mesh was made "
            "with another threshold or volume: rerun the mesh rule"
        )
    mask = kept[labels]
    del labels
    box = _above_bbox(mask.view(np.uint8), 0)
    blo, bhi = np.maximum(0, box[0] - 1), np.minimum(sub_shape, box[1] + 1)
    mask = mask[blo[0] : bhi[0], blo[1] : bhi[1], blo[2] : bhi[2]]
    info["kept_voxels"] = int(mask.sum())
    if log:
        log.info("%s: %d above-threshold pieces, %d kept (those of the mesh), %d voxels", part.name, n,
                 info["kept_components"], info["kept_voxels"])
    return {"lo": lo + blo, "hi": lo + bhi, "mask": mask, **info}


def _block_mean(slab, shape_zyx, f_zyx: tuple[int, int, int]) -> np.ndarray:
    """Average the volume given by ``slab(z0, z1)`` (float32 slices ``z0:z1``) over blocks
    of ``f_zyx`` voxels (edge-padded), z-chunk by z-chunk."""
    fz, fy, fx = f_zyx
    nz, ny, nx = shape_zyx
    oz, oy, ox = -(-nz // fz), -(-ny // fy), -(-nx // fx)
    out = np.empty((oz, oy, ox), np.float32)
    for bz in range(oz):
        chunk = slab(bz * fz, min(nz, (bz + 1) * fz))
        pad = ((0, fz - chunk.shape[0]), (0, oy * fy - ny), (0, ox * fx - nx))
        if any(p[1] for p in pad):
            chunk = np.pad(chunk, pad, mode="edge")
        out[bz] = chunk.reshape(fz, oy, fy, ox, fx).mean(axis=(0, 2, 4))
    return out


class XrayProjector:
    """Orthographic projections of one volume, or of several placed volumes (an assembly),
    at turntable angles.

    The scene is resampled once onto a grid of (near-)isotropic voxels about the output
    pixel size (block-averaged and anti-aliased when shrinking), honouring the physical
    voxel size and each part's placement. Each projection is a shear-warp: slices along the
    grid axis closest to the viewing direction are shifted (bilinear; summed per sub-pixel
    phase, see :func:`_sum_sheared`) and accumulated, then one 2-D affine warp gives the
    image. Memory: the prepared part as float32 (shrunk by the block average) plus up to
    three copies of the grid (bounded by the output size, about ``(size / 1.9)^3`` voxels
    each).

    Modes: ``mean`` and ``max`` project the grey volume; ``fossil`` projects it prepared as
    for the mesh: each part's voxels mapped by :func:`fossil_ramp` around its threshold
    (matrix 0), only the pieces the mesh kept when ``keep_points_mm`` are given, and the
    image is the line integral (grey levels x mm), so the fossil's thickness shows as
    brightness. The volume is cropped to the fossil first, which also makes it faster.

    Framing: ``centre_mm`` and ``radius_mm`` (the turntable's bounding sphere of the mesh
    vertices; pass them so the X-ray frames match the turntable's pixel for pixel) or, by
    default, the bounding sphere of the projected box. Frames are ``resolution`` (w, h) or
    ``size`` x ``size`` px; ``size`` default: the sphere's diameter in the finest voxel
    size, at most 480. The view is Blender's orthographic camera of
    :func:`render_turntable`: ``ortho_scale_mm`` along the longer side.

    Parameters
    ----------
    volume, spacing_um_zyx : one volume (z, y, x) and its voxel size in µm; or ``parts``.
    parts : list of :class:`XrayPart`.
    mode : {"fossil", "mean", "max"}
    threshold, keep_points_mm : fossil mode, for ``volume`` (see :class:`XrayPart`).
    axis, elevation_deg, direction : rotation convention (see module docstring).
    """

    def __init__(self, volume=None, spacing_um_zyx=None, *, parts=None, mode="mean", threshold=None,
                 keep_points_mm=None, size=None, resolution=None, centre_mm=None, radius_mm=None, axis="z",
                 elevation_deg=20.0, direction=1, log=None):
        from scipy import ndimage

        self.mode = _check_mode(mode)
        if parts is None:
            parts = [XrayPart(volume, spacing_um_zyx, threshold=threshold, keep_points_mm=keep_points_mm)]
        elif volume is not None:
            raise ValueError("give either volume or parts")
        self.axis = str(axis).lower()
        self.basis = camera_basis(self.axis, elevation_deg)
        self.direction = direction
        regions = []
        for p in parts:
            vol = np.asarray(p.volume)
            if vol.ndim != 3 or min(vol.shape) < 1:
                raise InputError(f"X-ray needs a 3-D volume, got shape {vol.shape} ({p.name})")
            s_zyx = np.asarray(p.spacing_um_zyx, float) / 1000.0  # mm
            if np.any(s_zyx <= 0):
                raise InputError(f"voxel spacing must be positive, got {tuple(p.spacing_um_zyx)} µm ({p.name})")
            m = np.eye(4) if p.matrix_mm is None else np.asarray(p.matrix_mm, float)
            if mode == "fossil":
                if p.threshold is None:
                    raise InputError(f"{p.name}: the fossil X-ray needs the specimen's threshold (threshold.json); "
                                     "give it, or set render.xray_mode to mean or max")
                reg = _fossil_region(p, s_zyx, log)
            else:
                reg = {"lo": np.zeros(3, int), "hi": np.array(vol.shape), "mask": None}
            reg.update(part=p, vol=vol, s_xyz=s_zyx[::-1], m=m, origin=np.asarray(p.origin_mm, float))
            regions.append(reg)
        # the scene box: every part's (cropped) box of voxel edges, placed
        corners = []
        for reg in regions:
            lo_xyz, hi_xyz = reg["lo"][::-1], reg["hi"][::-1]
            a = reg["origin"] + (lo_xyz - 0.5) * reg["s_xyz"]
            b = reg["origin"] + (hi_xyz - 0.5) * reg["s_xyz"]
            c = np.array([[(a, b)[i][0], (a, b)[j][1], (a, b)[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
            corners.append(c @ reg["m"][:3, :3].T + reg["m"][:3, 3])
        corners = np.concatenate(corners)
        bmin, bmax = corners.min(0), corners.max(0)
        if centre_mm is None:
            self.centre = (bmin + bmax) / 2
            self.radius = float(np.linalg.norm(bmax - bmin) / 2)
        else:
            self.centre = np.asarray(centre_mm, float)
            self.radius = float(radius_mm)
        s_min = min(float(reg["s_xyz"].min()) for reg in regions)
        if resolution is None:
            if size is None:
                size = int(min(480, math.ceil(2 * self.radius / s_min)))
            resolution = (size, size)
        w, h = (int(v) + int(v) % 2 for v in resolution)
        if min(w, h) < 2:
            raise InputError(f"X-ray frame size {w}x{h} is too small")
        self.width, self.height = w, h
        self.size = max(w, h)
        self.pix_mm = ortho_scale_mm(self.radius, (w, h)) / max(w, h)
        pitch = max(self.pix_mm, s_min)
        extent = bmax - bmin
        n_new = np.maximum(1, np.round(extent / pitch)).astype(int)
        self.h = extent / n_new  # grid pitch per axis (xyz)
        self.grid_origin = bmin + 0.5 * self.h  # centre of grid voxel (0, 0, 0), scene mm
        grid_shape = tuple(int(v) for v in n_new[::-1])
        self.vol = None
        self.part_info = []
        for reg in regions:
            self._add(reg, grid_shape, single=len(regions) == 1, ndimage=ndimage)
        self.grid_shape = grid_shape
        self._by_axis: dict[int, np.ndarray] = {0: self.vol}

    def _add(self, reg: dict, grid_shape, *, single: bool, ndimage) -> None:
        """Prepare one part (transfer, block mean, anti-alias) and resample it into the grid."""
        p, vol, s_xyz, m = reg["part"], reg["vol"], reg["s_xyz"], reg["m"]
        lo, hi, mask = reg["lo"], reg["hi"], reg["mask"]
        sub = vol[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        info = {k: v for k, v in reg.items() if k in ("threshold", "components", "kept_components", "kept_voxels")}
        info.update(name=p.name, crop_zyx=[lo.tolist(), hi.tolist()])
        if self.mode == "fossil":
            t = float(p.threshold)
            ramp = FOSSIL_RAMP_FRACTION * max(1.0, float(vol.max()) - float(vol.min()))
            lut = _ramp_lut(vol.dtype, t, ramp)
            info["ramp_grey_levels"] = ramp

            def slab(z0, z1):
                g = sub[z0:z1]
                out = lut[g] if lut is not None else fossil_ramp(g, t, ramp)
                if mask is not None:
                    out *= mask[z0:z1]
                return out
        else:

            def slab(z0, z1):
                return sub[z0:z1].astype(np.float32)

        m_inv = np.linalg.inv(m)
        r3 = m_inv[:3, :3]
        # grid pitch seen in the part's voxel axes: block-average by the integral factor
        step_xyz = np.linalg.norm(r3 @ np.diag(self.h), axis=1)
        f_xyz = np.maximum(1, np.floor(step_xyz / s_xyz)).astype(int)
        if np.any(f_xyz > 1):
            data = _block_mean(slab, sub.shape, tuple(f_xyz[::-1]))
        else:
            data = slab(0, sub.shape[0])
        s_cur = s_xyz * f_xyz
        o_cur = reg["origin"] + (lo[::-1] + (f_xyz - 1) / 2) * s_xyz  # centre of data voxel (0, 0, 0)
        sigma_zyx = np.maximum(0.0, (step_xyz / s_cur - 1) / 2)[::-1]
        if np.any(sigma_zyx > 0.05):
            data = ndimage.gaussian_filter(data, sigma_zyx, output=np.float32, mode="nearest")
        # grid index (xyz) -> scene -> part frame -> data index: u = A idx + c. A part alone
        # and unmoved fills the grid exactly (edge values extend it); placed parts blend to 0
        # half a voxel beyond their box ("grid-constant": "constant" would cut a dark seam
        # between two halves that meet)
        a_xyz = (r3 @ np.diag(self.h)) / s_cur[:, None]
        c_xyz = (r3 @ self.grid_origin + m_inv[:3, 3] - o_cur) / s_cur
        a_zyx, c_zyx = a_xyz[::-1, ::-1], c_xyz[::-1]
        diagonal = np.allclose(a_zyx - np.diag(np.diag(a_zyx)), 0.0, atol=1e-12)
        identity = single and np.allclose(m, np.eye(4))
        with warnings.catch_warnings():  # 1-D matrix = diagonal (fast path), as intended
            warnings.simplefilter("ignore", UserWarning)
            out = ndimage.affine_transform(
                data, np.diag(a_zyx) if diagonal else a_zyx, offset=c_zyx, output_shape=grid_shape,
                output=np.float32, order=1, mode="nearest" if identity else "grid-constant", cval=0.0,
            )
        del data
        if self.vol is None:
            self.vol = out
        else:
            self.vol += out
        self.part_info.append(info)

    def _slices(self, k_arr: int) -> np.ndarray:
        if k_arr not in self._by_axis:
            self._by_axis[k_arr] = np.ascontiguousarray(np.moveaxis(self.vol, k_arr, 0))
        return self._by_axis[k_arr]

    def project(self, angle_deg: float, mode: str | None = None) -> np.ndarray:
        """Projection (float32, ``height x width``) with the model turned by ``angle_deg``.

        ``fossil`` (the default of a projector made in fossil mode): line integral of the
        prepared volume along the ray (grey levels above the threshold x mm). ``mean``:
        line integral through the volume divided by the bounding-sphere diameter (the mean
        along the ray over the sphere; volume intensity units). ``max``: maximum along the
        ray. ``mean`` and ``max`` need a projector of the grey volume (mode mean or max).
        """
        from scipy import ndimage

        mode = self.mode if mode is None else _check_mode(mode)
        if (mode == "fossil") != (self.mode == "fossil"):
            raise InputError(f"this X-ray projector was prepared for mode {self.mode}; make one for mode {mode}")
        rot = axis_rotation(self.axis, angle_deg)
        right, up, back = (rot.T @ v for v in self.basis)
        cx, cy = (self.width - 1) / 2, (self.height - 1) / 2
        q0 = self.grid_origin - self.centre
        g = np.stack([right * self.h, -up * self.h]) / self.pix_mm  # 2x3 over xyz index
        g0 = np.array([right @ q0 / self.pix_mm + cx, cy - up @ q0 / self.pix_mm])
        k_xyz = int(np.argmax(np.abs(back) / self.h))
        k_arr = 2 - k_xyz
        ab_arr = [ax for ax in range(3) if ax != k_arr]
        a_mat = g[:, [2 - ax for ax in ab_arr]]
        t = g[:, k_xyz]
        a_inv = np.linalg.inv(a_mat)
        sigma = a_inv @ t
        vol = self._slices(k_arr)
        nk, na, nb = vol.shape
        o = -np.minimum(0.0, sigma * (nk - 1))
        ext = np.ceil(np.abs(sigma) * (nk - 1)).astype(int) + 2
        if mode != "max":
            inter = _sum_sheared(vol, sigma, o, (na + ext[0], nb + ext[1]))
        else:
            inter = np.zeros((na + ext[0], nb + ext[1]), np.float32)
            buf = np.empty((na, nb), np.float32)
            for j in range(nk):
                s = vol[j]
                sh = j * sigma + o
                ia, ib = (int(v) for v in np.floor(sh))
                fa, fb = sh[0] - ia, sh[1] - ib
                shifted = np.zeros((na + 1, nb + 1), np.float32)
                for da, db, w in ((0, 0, (1 - fa) * (1 - fb)), (1, 0, fa * (1 - fb)),
                                  (0, 1, (1 - fa) * fb), (1, 1, fa * fb)):
                    if w > 1e-6:
                        np.multiply(s, w, out=buf)
                        shifted[da : da + na, db : db + nb] += buf
                view = inter[ia : ia + na + 1, ib : ib + nb + 1]
                np.maximum(view, shifted, out=view)
        step_mm = self.h[k_xyz] / abs(back[k_xyz])  # ray length per slice
        if mode == "mean":
            inter *= step_mm / (2 * self.radius)
        elif mode == "fossil":
            inter *= step_mm
        swap = np.array([[0.0, 1.0], [1.0, 0.0]])
        matrix = a_inv @ swap
        offset = o - a_inv @ g0
        return ndimage.affine_transform(
            inter, matrix, offset=offset, output_shape=(self.height, self.width),
            output=np.float32, order=1, mode="constant", cval=0.0,
        )


#: Sub-pixel phases of the summing shear-warp: each slice's shift is rounded to 1/SHEAR_PHASES
#: of a voxel (at most 1/8 voxel off) and added without interpolation to the accumulator of
#: its phase; each accumulator is then shifted (bilinear) once. One pass per slice instead of
#: eight, for the same image to within that rounding.
SHEAR_PHASES = 4


def _sum_sheared(vol: np.ndarray, sigma: np.ndarray, o: np.ndarray, shape) -> np.ndarray:
    """``sum_j shift(vol[j], j * sigma + o)`` (bilinear shifts) into an array of ``shape``."""
    nk, na, nb = vol.shape
    q = SHEAR_PHASES
    acc: dict[tuple[int, int], np.ndarray] = {}
    for j in range(nk):
        qa, qb = (int(v) for v in np.rint((j * sigma + o) * q))
        ia, pa = divmod(qa, q)
        ib, pb = divmod(qb, q)
        a = acc.get((pa, pb))
        if a is None:
            a = acc[(pa, pb)] = np.zeros(shape, np.float32)
        view = a[ia : ia + na, ib : ib + nb]
        np.add(view, vol[j], out=view)
    out = np.zeros(shape, np.float32)
    tmp = np.empty(shape, np.float32)
    for (pa, pb), a in acc.items():
        fa, fb = pa / q, pb / q
        for da, db, w in ((0, 0, (1 - fa) * (1 - fb)), (1, 0, fa * (1 - fb)), (0, 1, (1 - fa) * fb), (1, 1, fa * fb)):
            if w > 1e-6:
                np.multiply(a[: shape[0] - da, : shape[1] - db], w, out=tmp[: shape[0] - da, : shape[1] - db])
                out[da:, db:] += tmp[: shape[0] - da, : shape[1] - db]
    return out


def xray_contrast(images: list[np.ndarray], mode: str = "mean") -> tuple[float, float]:
    """One contrast (lo, hi) for a whole sequence of projections, so the video does not
    flicker. ``fossil``: 0 (the matrix is black) to the 99.5th percentile of the projected
    fossil; ``mean``/``max``: the 0.5th to 99.8th percentile of the projected values."""
    vals = np.concatenate([im[::2, ::2].ravel() for im in images])
    vals = vals[vals > 0]
    if vals.size == 0:
        return 0.0, 1.0
    if mode == "fossil":
        hi = float(np.percentile(vals, FOSSIL_FULL_SCALE_PERCENTILE))
        return 0.0, hi if hi > 0 else float(vals.max())
    lo, hi = np.percentile(vals, [0.5, 99.8])
    if hi <= lo:
        lo, hi = 0.0, float(vals.max()) or 1.0
    return float(lo), float(hi)


def xray_colormap_lut(name: str | None) -> np.ndarray | None:
    """(256, 3) uint8 RGB table of a matplotlib colormap, or None for ``grey``/``gray``."""
    if name is None or str(name).lower() in ("grey", "gray", "greys_r", "gray_r"):
        return None
    import matplotlib

    try:
        cmap = matplotlib.colormaps[str(name)]
    except KeyError:
        raise InputError(
            f"render.xray_colormap {name!r} is not a matplotlib colormap; use grey or one such as inferno, "
            "magma, viridis, bone, hot (https://matplotlib.org/stable/users/explain/colors/colormaps.html)"
        ) from None
    return (np.asarray(cmap(np.linspace(0.0, 1.0, 256)))[:, :3] * 255.0 + 0.5).astype(np.uint8)


def xray_display(img: np.ndarray, lo: float, hi: float, gamma: float = 1.0, lut: np.ndarray | None = None):
    """Display a projection: ``((img - lo) / (hi - lo)) ** gamma`` clipped to 0-1 as uint8
    grey ``(h, w)``, or RGB ``(h, w, 3)`` through a colormap ``lut``. Pixels where nothing
    projects (<= 0) are 0."""
    out = np.clip((img - lo) / max(hi - lo, 1e-30), 0.0, 1.0)
    out[img <= 0] = 0.0
    if gamma != 1.0:
        np.power(out, float(gamma), out=out)
    u8 = (out * 255.0 + 0.5).astype(np.uint8)
    return u8 if lut is None else lut[u8]


def _to_uint8(img: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return xray_display(img, lo, hi)


def _project_all(proj: XrayProjector, angles, mode: str | None, threads: int, log=None) -> list[np.ndarray]:
    if threads > 1 and len(angles) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=int(threads)) as ex:
            return list(ex.map(lambda a: proj.project(a, mode), angles))
    return [proj.project(a, mode) for a in angles]


#: Display gamma of the fossil X-ray: (projection / full scale) ** gamma. Below 1 it lifts
#: the faint thin parts (spines, a shell seen face-on); 0.7 keeps the matrix speckle the
#: mesh kept near the fossil under 10 % of full scale on the demo.
FOSSIL_GAMMA = 0.7


def _gamma(gamma, mode: str) -> float:
    g = (FOSSIL_GAMMA if mode == "fossil" else 1.0) if gamma is None else float(gamma)
    if not 0 < g <= 10:
        raise InputError(f"render.xray_gamma must be a number in (0, 10], not {gamma!r}")
    return g


def xray_frames(
    volume: np.ndarray,
    spacing_um_zyx,
    *,
    frames: int,
    axis: str = "z",
    elevation_deg: float = 20,
    direction: int = 1,
    mode: str = "fossil",
    threshold: float | None = None,
    keep_points_mm: np.ndarray | None = None,
    size: int | None = None,
    resolution=None,
    centre_mm=None,
    radius_mm=None,
    gamma: float | None = None,
    colormap: str | None = None,
    threads: int = 1,
) -> Iterator[np.ndarray]:
    """Yield ``frames`` uint8 X-ray frames of a turntable: grey ``(h, w)``, or RGB with a
    ``colormap``.

    Projections of ``volume`` (z, y, x; voxel size ``spacing_um_zyx`` in µm) from the
    turntable's angles and framing (see :class:`XrayProjector` for the modes and
    ``threshold``/``keep_points_mm``, the framing ``centre_mm``/``radius_mm`` and
    ``size``/``resolution``). The contrast is set once for the whole sequence
    (:func:`xray_contrast`), so the video does not flicker; ``gamma`` (default
    :data:`FOSSIL_GAMMA` in fossil mode, else 1) brightens the thin, faint parts.
    """
    mode = _check_mode(mode)
    g = _gamma(gamma, mode)
    lut = xray_colormap_lut(colormap)
    angles = frame_angles_deg(frames, direction)
    proj = XrayProjector(volume, spacing_um_zyx, mode=mode, threshold=threshold, keep_points_mm=keep_points_mm,
                         size=size, resolution=resolution, centre_mm=centre_mm, radius_mm=radius_mm, axis=axis,
                         elevation_deg=elevation_deg, direction=direction)
    imgs = _project_all(proj, angles, mode, threads)
    lo, hi = xray_contrast(imgs, mode)
    for im in imgs:
        yield xray_display(im, lo, hi, g, lut)


def _read_threshold(threshold, threshold_json) -> float | None:
    if threshold is not None:
        return float(threshold)
    if threshold_json is None:
        return None
    import json

    path = Path(threshold_json)
    try:
        return float(json.loads(path.read_text())["threshold"])  # other keys may come and go
    except FileNotFoundError:
        raise InputError(f"{path}: threshold file does not exist; run the threshold step first") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a threshold JSON with a numeric 'threshold' ({exc})") from None


def _volume_origin_mm(volume_tif: Path, spacing_um_zyx) -> tuple[float, float, float]:
    """(x, y, z) mm of voxel (0, 0, 0)'s centre in the registered frame, exactly as the mesh
    stage places an averaged-down volume's mesh (from the volume's JSON sidecar)."""
    from .mesh import _block_origin_mm

    return _block_origin_mm(Path(volume_tif).with_suffix(".json"), spacing_um_zyx)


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


def xray_video(
    volume_tif: Path,
    out_mp4: Path,
    out_poster: Path,
    *,
    frames: int = 36,
    fps: float = 12,
    mode: str = "fossil",
    threshold: float | None = None,
    threshold_json: Path | None = None,
    mesh_ply: Path | None = None,
    keep_radius_vox: int = 1,
    axis: str = "z",
    elevation_deg: float = 20,
    direction: int = 1,
    resolution=None,
    max_size: int = 480,
    gamma: float | None = None,
    colormap: str | None = "grey",
    threads: int = 1,
    log=None,
) -> dict:
    """Write a virtual X-ray turntable of a volume TIFF: MP4 and a poster PNG (1/8 turn).

    ``mode`` ``fossil`` (default) needs the specimen's ``threshold`` (or its
    ``threshold_json``) and projects the volume prepared as for the mesh (see
    :class:`XrayProjector`). With ``mesh_ply`` (the reconstruction's mesh, in the
    registered frame) the fossil X-ray keeps only the pieces the mesh kept and is framed
    exactly as :func:`render_turntable` frames that mesh, so at the same ``resolution``
    (w, h) the two videos match frame for frame; without it, it is framed on the fossil.
    ``mean`` and ``max`` show the whole block and are framed on it (as before this mode
    existed). Frames are ``resolution`` or ``max_size`` square. Angles and view directions
    are the turntable's for the same ``frames``, ``axis``, ``elevation_deg`` and
    ``direction``. ``gamma`` (default :data:`FOSSIL_GAMMA` = 0.7 in fossil mode, else 1) and ``colormap`` (a
    matplotlib colormap name; ``grey``) set the display. Returns frame count, size, mm per
    pixel, frames per second achieved (projection only), the contrast and the framing.
    """
    log = log or _LOG
    t0 = time.perf_counter()
    mode = _check_mode(mode)
    g = _gamma(gamma, mode)
    lut = xray_colormap_lut(colormap)
    angles = frame_angles_deg(frames, direction)
    thr = _read_threshold(threshold, threshold_json)
    vol, spacing = read_volume_tiff(Path(volume_tif))
    log.info("X-ray of %s: shape %s, spacing %s µm, mode %s%s", volume_tif, vol.shape, spacing, mode,
             f", threshold {thr:g}" if mode == "fossil" and thr is not None else "")
    centre = radius = verts = None
    origin = _volume_origin_mm(volume_tif, spacing)
    if mesh_ply is not None and mode == "fossil":
        verts, _ = read_ply(Path(mesh_ply))
        centre, radius = bounding_sphere(verts)  # exactly the turntable's framing
    if resolution is None:
        resolution = (max_size, max_size)
    part = XrayPart(vol, spacing, origin_mm=origin, threshold=thr,
                    keep_points_mm=verts if mode == "fossil" else None, keep_radius_vox=keep_radius_vox,
                    name=str(volume_tif))
    proj = XrayProjector(parts=[part], mode=mode, resolution=resolution, centre_mm=centre, radius_mm=radius,
                         axis=str(axis).lower(), elevation_deg=elevation_deg, direction=direction, log=log)
    del vol, part
    t1 = time.perf_counter()
    log.info("resampled to %s voxels of %s mm (x, y, z) in %.2f s", proj.grid_shape, np.round(proj.h, 4), t1 - t0)
    res = _write_xray(proj, angles, Path(out_mp4), Path(out_poster), fps=fps, gamma=g, lut=lut,
                      direction=direction, threads=threads, log=log, t0=t0, t1=t1)
    res.update(colormap=colormap or "grey", threshold=thr, framed_on="volume" if verts is None else "mesh")
    return res


def xray_assembly_video(
    placement_json: Path,
    volumes: list[Path],
    thresholds: list,
    part_meshes: list[Path],
    out_mp4: Path,
    out_poster: Path,
    *,
    part_names: list[str] | None = None,
    frames: int = 36,
    fps: float = 12,
    mode: str = "fossil",
    keep_radius_vox=1,
    axis: str = "z",
    elevation_deg: float = 20,
    direction: int = 1,
    resolution=(480, 480),
    gamma: float | None = None,
    colormap: str | None = "grey",
    threads: int = 1,
    log=None,
) -> dict:
    """Virtual X-ray of an assembly: every part's volume placed by its ``matrix_mm`` in
    ``placement_json`` (the assembly's record, mm, registered frame -> reference frame)
    and projected together. The fossil X-ray is framed like the assembly's turntable (the
    bounding sphere of the placed ``part_meshes``, the ``parts/`` PLYs in the order of
    ``placement.json``); ``mean`` and ``max`` on the placed blocks.

    ``volumes`` and ``thresholds`` (a grey level or a ``threshold.json`` path) are per
    part, in the assembly's order; ``keep_radius_vox`` one number or one per part.
    ``part_names``, when given, must equal the names in ``placement_json`` (a stale
    placement is an error). Other parameters as :func:`xray_video`.
    """
    import json

    log = log or _LOG
    t0 = time.perf_counter()
    mode = _check_mode(mode)
    g = _gamma(gamma, mode)
    lut = xray_colormap_lut(colormap)
    angles = frame_angles_deg(frames, direction)
    placement_json = Path(placement_json)
    recs = json.loads(placement_json.read_text())["parts"]
    names = [r["name"] for r in recs]
    if part_names is not None and list(part_names) != names:
        raise InputError(f"{placement_json}: parts {names} differ from the assembly's {list(part_names)}; "
                         "rerun the assemble rule")
    if not (len(volumes) == len(thresholds) == len(part_meshes) == len(recs)):
        raise InputError(f"{placement_json}: {len(recs)} parts, but {len(volumes)} volumes, {len(thresholds)} "
                         f"thresholds and {len(part_meshes)} placed meshes were given")
    radii = keep_radius_vox if isinstance(keep_radius_vox, (list, tuple)) else [keep_radius_vox] * len(recs)
    parts, allv = [], []
    for rec, tif, thr, ply, r in zip(recs, volumes, thresholds, part_meshes, radii, strict=True):
        m = np.asarray(rec["matrix_mm"], float)
        vol, spacing = read_volume_tiff(Path(tif))
        t = _read_threshold(None, thr) if isinstance(thr, (str, os.PathLike)) else _read_threshold(thr, None)
        v, _ = read_ply(Path(ply))
        allv.append(v)
        keep = None
        if mode == "fossil":
            inv = np.linalg.inv(m)
            keep = v @ inv[:3, :3].T + inv[:3, 3]  # back to the part's registered frame
        parts.append(XrayPart(vol, spacing, matrix_mm=m, origin_mm=_volume_origin_mm(tif, spacing), threshold=t,
                              keep_points_mm=keep, keep_radius_vox=int(r), name=f"{rec['name']} ({tif})"))
        log.info("part %s: volume %s %s, spacing %s µm, threshold %s", rec["name"], tif, vol.shape, spacing, t)
    centre, radius = bounding_sphere(np.concatenate(allv)) if mode == "fossil" else (None, None)
    proj = XrayProjector(parts=parts, mode=mode, resolution=resolution, centre_mm=centre, radius_mm=radius,
                         axis=str(axis).lower(), elevation_deg=elevation_deg, direction=direction, log=log)
    del parts
    t1 = time.perf_counter()
    log.info("resampled %d parts to %s voxels of %s mm (x, y, z) in %.2f s", len(recs), proj.grid_shape,
             np.round(proj.h, 4), t1 - t0)
    res = _write_xray(proj, angles, Path(out_mp4), Path(out_poster), fps=fps, gamma=g, lut=lut,
                      direction=direction, threads=threads, log=log, t0=t0, t1=t1)
    res.update(colormap=colormap or "grey", framed_on="placed meshes" if mode == "fossil" else "placed volumes")
    return res


def side_by_side_video(left_mp4: Path, right_mp4: Path, out_mp4: Path, *, fps: float = 12, log=None) -> dict:
    """Write ``left | right`` (e.g. turntable | X-ray) frame by frame into one MP4, for talks.

    Both videos must have the same number of frames and the same height (the workflow's
    turntable and X-ray of one reconstruction do: same frames, angles and resolution)."""
    import imageio_ffmpeg

    log = log or _LOG
    left_mp4, right_mp4 = Path(left_mp4), Path(right_mp4)
    gl, gr = imageio_ffmpeg.read_frames(str(left_mp4)), imageio_ffmpeg.read_frames(str(right_mp4))
    ml, mr = next(gl), next(gr)
    (wl, hl), (wr, hr) = ml["size"], mr["size"]
    if hl != hr:
        raise InputError(f"{left_mp4} is {wl}x{hl} px and {right_mp4} {wr}x{hr} px: side by side needs the same "
                         "height; render both with the same render.resolution (rerun them)")
    n = 0
    with Mp4Writer(Path(out_mp4), fps=fps) as w:
        for fl, fr in itertools.zip_longest(gl, gr):
            if fl is None or fr is None:
                raise InputError(f"{left_mp4} and {right_mp4} have different frame counts; render both with the "
                                 "same render.frames (rerun them)")
            a = np.frombuffer(fl, np.uint8).reshape(hl, wl, 3)
            b = np.frombuffer(fr, np.uint8).reshape(hr, wr, 3)
            w.write(np.concatenate([a, b], axis=1))
            n += 1
    log.info("side by side: %d frames of %dx%d px -> %s", n, wl + wr, hl, out_mp4)
    return {"frames": n, "width": wl + wr, "height": hl}


if __name__ == "__main__":
    import sys

    sys.exit(_child_main(sys.argv[1]))
