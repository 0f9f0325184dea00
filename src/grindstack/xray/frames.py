"""From projections to frames: one contrast for a whole turn, the display gamma and colormap,
and the frames of a turntable (:func:`xray_frames`).
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from grindstack.framing import frame_angles_deg
from grindstack.io import InputError
from grindstack.palette import xray_colormap_lut
from grindstack.params import RenderParams, schema_defaults
from grindstack.xray.parts import _check_mode
from grindstack.xray.projector import XrayProjector

#: Fossil mode: the projected value shown at full scale is this percentile of the projected
#: fossil over the whole turn (one contrast for the video).
FOSSIL_FULL_SCALE_PERCENTILE = 99.5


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
        with ThreadPoolExecutor(max_workers=int(threads)) as ex:
            return list(ex.map(lambda a: proj.project(a, mode), angles))
    return [proj.project(a, mode) for a in angles]


#: The virtual X-ray's defaults, ``{"mode", "gamma", "colormap"}``: the schema's ``render.xray_*``
#: (:class:`grindstack.params.XrayParams` has none of its own). The fossil gamma,
#: (projection / full scale) ** gamma, below 1 lifts the faint thin parts (spines, a shell seen
#: face-on); the default 0.7 keeps the matrix speckle the mesh kept near the fossil under 10 % of
#: full scale on the demo.
XRAY_DEFAULTS = {k.removeprefix("xray_"): v for k, (_, v) in schema_defaults("render").items() if k.startswith("xray_")}


def _gamma(gamma, mode: str) -> float:
    g = (XRAY_DEFAULTS["gamma"] if mode == "fossil" else 1.0) if gamma is None else float(gamma)
    if not 0 < g <= 10:
        raise InputError(f"render.xray_gamma must be a number in (0, 10], not {gamma!r}")
    return g


def xray_frames(
    volume: np.ndarray,
    spacing_um_zyx,
    *,
    frames: int,
    axis: str = RenderParams.axis,
    elevation_deg: float = RenderParams.elevation_deg,
    direction: int = RenderParams.direction,
    mode: str = XRAY_DEFAULTS["mode"],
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
    ``render.xray_gamma``'s in fossil mode, else 1) brightens the thin, faint parts.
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
