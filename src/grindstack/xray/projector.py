"""The projector: one volume or several placed volumes resampled onto a near-isotropic grid and
projected orthographically by shear-warp (:class:`XrayProjector`).
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import ndimage

from grindstack.framing import axis_rotation, camera_basis, ortho_scale_mm
from grindstack.io import InputError
from grindstack.params import RenderParams
from grindstack.xray.parts import (
    XrayPart,
    _block_mean,
    _check_mode,
    _frame_size,
    _part_region,
    _ramp_lut,
    _scene_box,
    fossil_ramp,
)

#: Fossil mode: width of the soft ramp above the threshold, as a fraction of the volume's
#: grey range (4 grey levels of an 8-bit volume).
FOSSIL_RAMP_FRACTION = 4.0 / 255.0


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
                 keep_points_mm=None, size=None, resolution=None, centre_mm=None, radius_mm=None,
                 axis=RenderParams.axis, elevation_deg=RenderParams.elevation_deg, direction=RenderParams.direction,
                 log=None):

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
