"""The pure scene steps (no Blender): the framing, the turn's keyframes and playback rate, the
camera and light placements, the shadow plane and the render and Cycles settings, as numbers,
from the resolved :class:`SceneSettings` of one turntable.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from grindstack.framing import (
    bounding_sphere,
    camera_basis,
    ortho_scale_mm,
)

#: Framing margin: the bounding sphere's diameter is this fraction smaller than the frame.
FRAME_MARGIN = 0.06


@dataclasses.dataclass(frozen=True, kw_only=True)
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
    seed: int
    roughness: float
    background: tuple[float, ...]
    shadow_catcher: bool
    elevation_deg: float
    axis: str
    direction: int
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
