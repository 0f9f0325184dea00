"""Framing shared by the turntable and the virtual X-ray: the camera's axes, the turn's
angles, the bounding sphere, the orthographic scale, and the scale bar burned into frames.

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
radius), so the model stays inside the frame at every angle and the scale bar is true
everywhere in the picture.

Layer: foundations (numpy, :mod:`grindstack.glyphs`, :mod:`grindstack.io` and :mod:`grindstack.params`).
"""

from __future__ import annotations

import math

import numpy as np

from grindstack.glyphs import text_mask
from grindstack.io import InputError
from grindstack.params import RenderParams

__all__ = ["auto_scale_bar_mm", "axis_rotation", "bounding_sphere", "camera_basis", "draw_scale_bar",
           "frame_angles_deg", "ortho_scale_mm"]

_RENDER = RenderParams()  # the defaults: the config schema's

#: Framing margin: the bounding sphere's diameter is this fraction smaller than the frame.
FRAME_MARGIN = 0.06


def camera_basis(axis: str = _RENDER.axis, elevation_deg: float = _RENDER.elevation_deg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def frame_angles_deg(frames: int, direction: int = _RENDER.direction) -> np.ndarray:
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


# ----------------------------------------------------------------------------- scale bar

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
