"""Virtual X-ray videos: the volume seen through, as on a radiograph, turning like the
turntable (same frames, angles, framing and size; :mod:`grindstack.framing`).

:class:`XrayProjector` resamples one volume, or several placed volumes (an assembly), onto a
near-isotropic grid and projects it orthographically by shear-warp; :func:`xray_video` and
:func:`xray_assembly_video` write the MP4 and a poster. Modes: ``fossil`` (the volume prepared
like the mesh: matrix black, the fossil's thickness as brightness), ``mean`` and ``max`` (of the
whole grey volume). numpy/scipy only.

Layer: outputs.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
import warnings
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import zarr
from scipy import ndimage

from grindstack.framing import axis_rotation, bounding_sphere, camera_basis, frame_angles_deg, ortho_scale_mm
from grindstack.imaging import block_origin_mm, read_threshold
from grindstack.io import InputError, Mp4Writer, read_volume_tiff, write_image
from grindstack.meshio import read_ply
from grindstack.omezarr import level_spacing_um, open_level
from grindstack.palette import xray_colormap_lut

_LOG = logging.getLogger(__name__)

# ============================================================================ virtual X-ray

#: X-ray projections (``render.xray_mode``): ``fossil`` projects the volume prepared like
#: the mesh (matrix black, the fossil's thickness as brightness), ``mean`` and ``max`` the
#: whole grey volume.
XRAY_MODES = ("fossil", "mean", "max")

#: The X-ray reads an OME-Zarr volume's level 0 when it has at most this many voxels, else
#: the finest level within it (its spacing and translation from the NGFF metadata, so the
#: X-ray keeps its size in mm): 256 Mi voxels, 256 MiB of uint8 (a few times that while
#: it is resampled).
XRAY_MAX_VOXELS = 2**28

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

        self.mode = _check_mode(mode)
        if parts is None:
            parts = [XrayPart(volume, spacing_um_zyx, threshold=threshold, keep_points_mm=keep_points_mm)]
        elif volume is not None:
            raise ValueError("give either volume or parts")
        self.axis = str(axis).lower()
        self.basis = camera_basis(self.axis, elevation_deg)
        self.direction = direction
        regions = [_part_region(p, mode, log) for p in parts]
        bmin, bmax = _scene_box(regions)
        if centre_mm is None:
            self.centre = (bmin + bmax) / 2
            self.radius = float(np.linalg.norm(bmax - bmin) / 2)
        else:
            self.centre = np.asarray(centre_mm, float)
            self.radius = float(radius_mm)
        s_min = min(float(reg["s_xyz"].min()) for reg in regions)
        self.width, self.height = _frame_size(self.radius, s_min, size, resolution)
        self.size = max(self.width, self.height)
        self.pix_mm = ortho_scale_mm(self.radius, (self.width, self.height)) / self.size
        extent = bmax - bmin
        n_new = np.maximum(1, np.round(extent / max(self.pix_mm, s_min))).astype(int)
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
            inter = _max_sheared(vol, sigma, o, (na + ext[0], nb + ext[1]))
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


def _max_sheared(vol: np.ndarray, sigma: np.ndarray, o: np.ndarray, shape) -> np.ndarray:
    """Maximum over the slices of ``vol`` (``k, a, b``), slice ``j`` shifted by ``j * sigma + o``
    pixels (bilinear) into an image of ``shape``: the max-intensity shear step."""
    nk, na, nb = vol.shape
    inter = np.zeros(shape, np.float32)
    buf = np.empty((na, nb), np.float32)
    for j in range(nk):
        sh = j * sigma + o
        ia, ib = (int(v) for v in np.floor(sh))
        fa, fb = sh[0] - ia, sh[1] - ib
        shifted = np.zeros((na + 1, nb + 1), np.float32)
        for da, db, w in ((0, 0, (1 - fa) * (1 - fb)), (1, 0, fa * (1 - fb)),
                          (0, 1, (1 - fa) * fb), (1, 1, fa * fb)):
            if w > 1e-6:
                np.multiply(vol[j], w, out=buf)
                shifted[da : da + na, db : db + nb] += buf
        view = inter[ia : ia + na + 1, ib : ib + nb + 1]
        np.maximum(view, shifted, out=view)
    return inter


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


def _display_settings(mode: str, gamma, colormap, frames: int, direction: int):
    """``(mode, gamma, colour lookup table, angles in degrees)`` of an X-ray video, checked."""
    mode = _check_mode(mode)
    return mode, _gamma(gamma, mode), xray_colormap_lut(colormap), frame_angles_deg(frames, direction)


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
    ``mean`` and ``max`` show the whole block and are framed on it. Frames are ``resolution``
    or ``max_size`` square. Angles and view directions are the turntable's for the same
    ``frames``, ``axis``, ``elevation_deg`` and ``direction``. ``gamma`` (default :data:`FOSSIL_GAMMA` = 0.7 in fossil mode, else 1) and ``colormap`` (a
    matplotlib colormap name; ``grey``) set the display. Returns frame count, size, mm per
    pixel, frames per second achieved (projection only), the contrast and the framing.
    """
    log = log or _LOG
    t0 = time.perf_counter()
    mode, g, lut, angles = _display_settings(mode, gamma, colormap, frames, direction)
    thr = _threshold_of(threshold, threshold_json)
    vol, spacing, origin = read_xray_volume(Path(volume_path), volume_json, log=log)
    log.info("X-ray of %s: shape %s, spacing %s µm, mode %s%s", volume_path, vol.shape, spacing, mode,
             f", threshold {thr:g}" if mode == "fossil" and thr is not None else "")
    verts = read_ply(Path(mesh_ply))[0] if mesh_ply is not None and mode == "fossil" else None
    centre, radius = bounding_sphere(verts) if verts is not None else (None, None)  # the turntable's framing
    resolution = resolution or (max_size, max_size)
    part = XrayPart(vol, spacing, origin_mm=origin, threshold=thr,
                    keep_points_mm=verts if mode == "fossil" else None, keep_radius_vox=keep_radius_vox,
                    name=str(volume_path))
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
    placement is an error). Other parameters as :func:`xray_video`.
    """

    log = log or _LOG
    t0 = time.perf_counter()
    mode, g, lut, angles = _display_settings(mode, gamma, colormap, frames, direction)
    recs = _placement_records(Path(placement_json), part_names, len(volumes), len(thresholds), len(part_meshes))
    radii = keep_radius_vox if isinstance(keep_radius_vox, (list, tuple)) else [keep_radius_vox] * len(recs)
    jsons = [None] * len(recs) if volume_jsons is None else volume_jsons
    placed = [_placed_part(rec, tif, thr, ply, r, mode, log, js)
              for rec, tif, thr, ply, r, js in zip(recs, volumes, thresholds, part_meshes, radii, jsons, strict=True)]
    parts, allv = [x[0] for x in placed], [x[1] for x in placed]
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
