"""What the X-ray projects: the modes, the fossil ramp, one placed volume (:class:`XrayPart`),
the region of it that is projected, and the scene's box and frame size.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import ndimage

from grindstack.io import InputError

#: X-ray projections (``render.xray_mode``): ``fossil`` projects the volume prepared like
#: the mesh (matrix black, the fossil's thickness as brightness), ``mean`` and ``max`` the
#: whole grey volume.
XRAY_MODES = ("fossil", "mean", "max")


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


def _part_region(p: XrayPart, mode: str, log) -> dict:
    """One part's checked volume, spacing, placement and the box of it to project (in fossil
    mode the fossil's region, see :func:`_fossil_region`)."""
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
    return reg


def _scene_box(regions: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """``(min, max)`` corners (x, y, z mm) of every part's (cropped) box of voxel edges, placed."""
    corners = []
    for reg in regions:
        lo_xyz, hi_xyz = reg["lo"][::-1], reg["hi"][::-1]
        a = reg["origin"] + (lo_xyz - 0.5) * reg["s_xyz"]
        b = reg["origin"] + (hi_xyz - 0.5) * reg["s_xyz"]
        c = np.array([[(a, b)[i][0], (a, b)[j][1], (a, b)[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        corners.append(c @ reg["m"][:3, :3].T + reg["m"][:3, 3])
    corners = np.concatenate(corners)
    return corners.min(0), corners.max(0)


def _frame_size(radius_mm: float, voxel_mm: float, size: int | None, resolution) -> tuple[int, int]:
    """``(width, height)`` px of the frames, even: ``resolution``, else a ``size`` square, else
    a square of about one pixel per voxel across the bounding sphere (at most 480 px)."""
    if resolution is None:
        if size is None:
            size = int(min(480, math.ceil(2 * radius_mm / voxel_mm)))
        resolution = (size, size)
    w, h = (int(v) + int(v) % 2 for v in resolution)
    if min(w, h) < 2:
        raise InputError(f"X-ray frame size {w}x{h} is too small")
    return w, h
