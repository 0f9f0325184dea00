"""Synthetic serial-grinding runs: the demo data and the test oracle of grindstack.

A phantom fossil (a trilobite-like shell with genal spines, plus a thin curving
graptolite-like tube) is defined analytically in millimetres, so it can be voxelised at
any pixel size and slice spacing.  It sits in a sawn nodule block (matrix) set in dark
resin; each grinding step is "photographed" with everything the real method fights:
random rigid jitter of the photo, lighting drift, vignetting, defocus, sensor noise, a
light reduction halo, translucent calcite that shows a ghost of the fossil a few slices
deeper, and stray dark grains in the matrix.

``scenario`` (see *Scenarios* below) picks what the photos look like: ``"demo"`` (the
above; byte-identical to what it always was for a seed), or one of the ways real stacks
differ (issue #14): ``"blockface"`` (a large pink specimen, a :class:`SolidPhantom`, in a
clear embedding block with rough curved sides, a moving numbered card, a dark frame border,
no fiducial corner), ``"filled"`` (a solid fossil filling most of the block), ``"tube"``
(the demo plus a separate thin helical tube), ``"uneven"`` (the demo under strong uneven
lighting), ``"artefacts"`` (the demo's fossil with the seed paper's three artefacts at
strengths where one threshold fails, issue #27) and ``"spines"`` (the demo with six thin
spines and the thin tube: the mesh-fidelity phantom).  Each writes its own extra truth; scenario-only random draws come from their own
streams, so ``"tube"`` and ``"uneven"`` keep the demo's fossil, blocks and jitter.

Frames and conventions
----------------------
* Physical (phantom) coordinates ``(X, Y, Z)`` in mm are those of the *part's* ideal frame
  (for ``split="none"``: of the whole run): ``X = x * pixel_size``, ``Y = y * pixel_size``
  where ``(x, y)`` are pixel coordinates (column, row) of the ideal, un-jittered photo;
  ``Z`` is the grinding depth.  The whole nodule is sampled on planes
  ``Z_j = j * slice_spacing`` for ``j = 0 .. n_slices - 1`` ("whole planes").
* ``split="pair"``: the nodule is split between whole planes ``j_s - 1`` and ``j_s``
  (``j_s = n_slices // 2``).  The **part** photographs planes ``j_s, j_s + 1, ...``
  (slice ``k`` = plane ``j_s + k``, grinding towards +Z); the **counterpart** is turned
  over and photographs planes ``j_s - 1, j_s - 2, ...`` (slice ``k`` = plane
  ``j_s - 1 - k``, grinding towards -Z), mounted in its own resin block: its photos are
  mirror images of the part's, rotated and shifted.
* Every run's ideal voxel ``(x, y, k)`` maps into the part's ideal voxel frame by its
  :class:`Placement` (identity for the part and for a ``"whole"`` run)::

      x' = (W - 1) - x   if mirror_x else x          (mirror about the image centre column)
      (x_p, y_p) = R(rotation_deg) @ ((x', y) - c) + c + translation_px
      k_p = z_sign * k + z_offset_slices            (counterpart: k_p = -k - 1)

  with ``c = ((W - 1) / 2, (H - 1) / 2)`` and ``R`` the rotation of
  :mod:`grindstack.geometry` (positive = clockwise on screen).  ``truth.json`` stores
  these numbers under ``"placement"`` plus the equivalent 4x4 matrices
  ``matrix_voxel`` (acting on ``(x, y, k, 1)``, result in part voxels) and
  ``matrix_mm`` (acting on ``(x * px, y * px, k * dz, 1)`` in mm, result in the part's mm
  frame -- the frame of grindstack meshes).  Negative part slice indices lie on the
  counterpart side of the split; ``whole_fossil.npz`` covers part slices
  ``first_part_slice .. n_part - 1`` (``first_part_slice = -j_s``).
* Photo ``i`` of a run shows the ideal slice ``i`` moved by the jitter ``J_i``
  (:class:`grindstack.geometry.Rigid`, about the image centre): an ideal point ``p``
  appears at ``J_i(p)``.  ``jitter.tsv`` holds exactly the ``J_i`` that were applied.

Outputs of :func:`simulate_run` (``<run>`` is ``part`` and ``counterpart``, or ``whole``)::

    out_dir/simulation.json            all parameters (inputs, phantom, runs, placements)
    out_dir/whole_fossil.npz           "fossil": bool (n_slices, H, W) in the part frame,
                                       "first_part_slice": part slice index of row 0
    out_dir/<run>/photos/slice_0001.<fmt> ...   8-bit RGB photos (bmp 24-bit, png, jpg)
    out_dir/<run>/truth/fossil.npz     "fossil": bool (n, H, W), ideal frame, row k = photo k
    out_dir/<run>/truth/jitter.tsv     slice (0-based), file, angle_deg, dx_px, dy_px
    out_dir/<run>/truth/truth.json     see :func:`simulate_run`
    out_dir/<run>/truth/thin_tube.npz  scenario "tube": "tube": bool (n, H, W), the thin tube alone

truth.json
----------
Each run's ``truth/truth.json`` holds: ``run``, ``run_index``, ``seed``,
``pixel_size_um``, ``slice_spacing_um``, ``width``, ``height``, ``n_slices``,
``image_format``, ``files`` (photo names, slice order), ``whole_planes``
(``{"first", "step"}``: whole-nodule plane of slice k is ``first + step * k``),
``fiducial`` (``corner`` name, ``corner_xy_px`` in the ideal frame,
``edge_directions``: unit vectors along the two polished edges away from the corner
-- first the top/bottom edge, then the left/right one --, ``edge_lengths_px``,
``tilt_deg``), ``block`` (the full block description incl. rough sides),
``stray_grains`` (list of ``centre_xy_px``, ``radius_px``, ``slices`` [first, last]
inclusive), ``halo`` (ellipsoid, see :func:`halo_mask`), ``placement`` (see
:class:`Placement`; identity for part/whole), ``lighting`` (per-slice RGB gains),
``blur_sigma_px`` (per slice), ``max_shift_px``, ``max_angle_deg``, ``ghost``.

Scenarios
---------
Every non-demo truth.json (and simulation.json) holds ``scenario``.

* ``"blockface"`` (``split="none"`` only): block-face photos of a large pink/red/white
  solid specimen (a :class:`SolidPhantom`) in a clear white-bluish embedding block
  with rough, curved sides and no polished corner; a dark photo-frame border fixed
  to the sensor; a white card with the slice number in dark digits that moves up to
  ``BF_CARD_MOVE_PX`` (and 1.5 deg) on its own; camera jitter of at most
  ``BF_MAX_SHIFT_PX`` / ``BF_MAX_ANGLE_DEG``.  Truth keys: ``fiducial`` None,
  ``block`` (``kind: "blockface"``, see :func:`blockface_block_distance`),
  ``block_area_px`` and ``specimen_frame_fraction`` per slice, ``card`` (per photo:
  ``text``, ``centre_xy_px`` / ``angle_deg`` in the ideal frame,
  ``centre_photo_xy_px`` / ``photo_angle_offset_deg`` as photographed; see
  :func:`card_mask`), ``frame_border`` (``width_px``), ``contrast`` (per-channel
  means/stds of specimen and embedding, ``threshold_channel`` that separates them,
  ``specimen_darker``), ``halo`` None, ``stray_grains`` [].
* ``"filled"``: a solid, ribbed calcite-filled fossil that fills ~60-70 % of the
  block at its widest (the counterpart turns only 2-6 deg so it fits there too).
  Truth key ``fill`` (per slice ``block_area_px``, ``fossil_area_px``,
  ``fraction``; ``max_fraction``).
* ``"tube"``: the demo's fossil plus a thin helical tube (radius
  ``THIN_TUBE_RADIUS_PX``) beside it, >= 6 px from it in every plane.  Truth key
  ``thin_tube`` (``radius_px``/``radius_mm``, ``centreline_mm_part``,
  ``centreline_run_xyk`` (x, y px and slice k of this run), ``length_mm``,
  ``volume_mm3`` (whole tube, analytic), ``volume_mm3_in_run_voxels``,
  ``slices_present``, ``min_gap_px`` (to the rest of the fossil)) and
  ``truth/thin_tube.npz`` (``tube``: bool ``(n, H, W)``, a subset of ``fossil``).
* ``"spines"`` (issue #28): the demo's fossil with ``THIN_SPINES`` thin spines of radius
  ``THIN_SPINE_RADIUS_PX`` from inside the shell's thoracic margin outwards
  (:func:`_thin_spines`) and the thin helical tube of ``"tube"``, drawn smaller where they
  do not fit; no reduction halo (its ``strength`` is 0), so what the mesh misses is the
  mesh's and the threshold's doing.  Truth keys ``thin_tube`` (as ``"tube"``, with ``truth/thin_tube.npz``) and
  ``thin_spines`` (``radius_px``/``radius_mm``, ``count``, per spine
  ``centreline_mm_part`` and ``centreline_run_xyk``).
* ``"uneven"``: the demo with strong uneven lighting: a ramp of
  ``UNEVEN_GRADIENT`` (40 %: 0.8 .. 1.2) across the frame and a vignette of
  0.42-0.5 (the demo's: 0.14), both changing slowly from slice to slice.  Truth key
  ``uneven_lighting`` (``spec``, ``per_slice``; :func:`lighting_field` rebuilds
  the multiplicative field of each photo).
* ``"artefacts"``: the demo's fossil; a reduction halo (an ellipsoid over the cephalon
  side, ``halo["model"] == "uniform"``) bleaching matrix and fossil alike by
  ``1 - ART_HALO_KEEP`` in its core (the fossil keeps 40 % of its contrast); a translucent
  region (``artefacts["translucent"]``, an ellipse over the pygidium side) where the
  fossil 1, 2, 3 slices beneath shows at ``ART_GHOST_CONTRAST`` (40, 27, 15 %) of its
  contrast; dark bluish pyrite grains (``ART_PYRITE_RGB``, radius 1.5-3.5 px, 1-2 slices,
  a quarter touching the fossil: ``stray_grains[i]["touching"]``).  Truth key
  ``artefacts`` (the model, ``voxels`` per mask) and ``truth/artefacts.npz`` (see
  :func:`artefact_masks`).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy import ndimage

from grindstack import geometry
from grindstack.geometry import Rigid, warp_matrix_for_output
from grindstack.imaging import text_mask
from grindstack.io import InputError, atomic_path, write_image, write_json
from grindstack.mesh import isosurface

MAX_SHIFT_PX = 15.0
MAX_ANGLE_DEG = 2.0
GHOST_SLICES = (1, 2, 3)  # translucency: how many slices below the surface show through
GHOST_WEIGHTS = (0.45, 0.33, 0.22)
GHOST_SIGMA_PX = (0.9, 1.5, 2.1)
GHOST_STRENGTH = 0.30
RUN_INDEX = {"whole": 0, "part": 1, "counterpart": 2}
RUN_CORNER = {"whole": "top-left", "part": "top-left", "counterpart": "top-right"}
IMAGE_FORMATS = ("bmp", "png", "jpg")
SCENARIOS = ("demo", "blockface", "filled", "tube", "uneven", "artefacts", "spines")
# Unit vectors (in an untilted block) along the two polished edges, away from the corner:
# first the edge along the top/bottom of the photo, then the one along the left/right.
_CORNER_DIRS = {
    "top-left": ((1.0, 0.0), (0.0, 1.0)),
    "top-right": ((-1.0, 0.0), (0.0, 1.0)),
    "bottom-left": ((1.0, 0.0), (0.0, -1.0)),
    "bottom-right": ((-1.0, 0.0), (0.0, -1.0)),
}

# Colours (display-referred RGB in 0..1)
MATRIX_RGB = np.array([0.71, 0.67, 0.60], np.float32)
STAIN_RGB = np.array([0.05, 0.02, -0.02], np.float32)  # ochre/iron staining direction
FOSSIL_RGB = np.array([0.30, 0.245, 0.205], np.float32)
GRAIN_RGB = np.array([0.17, 0.155, 0.15], np.float32)
BLEACH_RGB = np.array([0.93, 0.91, 0.86], np.float32)
RIND_RGB = np.array([0.56, 0.43, 0.31], np.float32)
RESIN_RGB = np.array([0.065, 0.075, 0.11], np.float32)


# ============================================================================ phantom


@dataclass(frozen=True)
class Phantom:
    """Analytic phantom fossil in millimetres (part / whole-run frame).

    Parameters
    ----------
    centre_mm : (X, Y, Z) of the trilobite's centre; Z is the depth of its mid-height.
    heading_deg : direction of the head (the body axis ``u``) in the XY plane, measured
        from +X towards +Y.
    length_mm : body length (cephalon front to pygidium end).
    height_mm : dome height along Z (apex at ``Z0 - h/2``, margin at ``Z0 + h/2``).
    shell_mm : wall thickness of the shell (normal to the shell).
    spine_base_mm, spine_tip_mm : diameters of the genal spines at base and tip.
    tube_points_mm : polyline of the graptolite-like tube's axis, ``(X, Y, Z)`` each.
    tube_diameter_mm : tube diameter (thecae add up to ~35 %).
    thin_tubes : extra thin tubes of constant radius (scenarios ``"tube"`` and
        ``"spines"``), each ``(points, radius_mm)`` with ``points`` a dense polyline
        ``((X, Y, Z), ...)`` in mm; empty for the demo.
    thin_spines : extra thin spines on the body's margin (scenario ``"spines"``), in the
        format of ``thin_tubes``; empty for the demo.
    """

    centre_mm: tuple[float, float, float]
    heading_deg: float
    length_mm: float
    height_mm: float
    shell_mm: float
    spine_base_mm: float
    spine_tip_mm: float
    tube_points_mm: tuple[tuple[float, float, float], ...]
    tube_diameter_mm: float
    thin_tubes: tuple = ()
    thin_spines: tuple = ()

    # -------------------------------------------------------------- body geometry
    def _dims(self):
        L = self.length_mm
        wc = 0.5 * L  # cephalon half-width
        lc, lp = 0.32 * L, 0.2 * L
        u_front, u_back = 0.5 * L, -0.5 * L
        return L, wc, lc, lp, u_front, u_back, u_front - lc, u_back + lp

    def to_local(self, X, Y):
        """Body coordinates ``(u, v)`` (mm): ``u`` along the axis (head +), ``v`` lateral."""
        h = math.radians(self.heading_deg)
        dx, dy = X - self.centre_mm[0], Y - self.centre_mm[1]
        return dx * math.cos(h) + dy * math.sin(h), -dx * math.sin(h) + dy * math.cos(h)

    def to_global(self, u, v, w):
        """Body coordinates (mm) to the part frame (mm).

        Parameters
        ----------
        u, v, w : float or ndarray
            Along the body axis (towards the head), across it and along Z, in mm.
        """
        h = math.radians(self.heading_deg)
        X0, Y0, Z0 = self.centre_mm
        return (X0 + u * math.cos(h) - v * math.sin(h), Y0 + u * math.sin(h) + v * math.cos(h), Z0 + w)

    def half_width(self, u):
        """Half-width (mm) of the body outline at axial position ``u``; 0 outside."""
        L, wc, lc, lp, u_front, u_back, u_c, u_p = self._dims()
        u = np.asarray(u, dtype=np.float32)
        ceph = wc * np.sqrt(np.clip(1.0 - ((u - u_c) / lc) ** 2, 0.0, None))
        t = (u - u_p) / (u_c - u_p)
        n_seg = 9
        saw = (t * n_seg) % 1.0  # pleural tips point backwards
        thor = wc * (0.62 + 0.28 * t) + 0.025 * wc * (1.0 - saw) ** 2
        pyg = 0.62 * wc * np.sqrt(np.clip(1.0 - ((u_p - u) / lp) ** 2, 0.0, None))
        return np.where(u >= u_c, ceph, np.where(u >= u_p, thor, pyg)).astype(np.float32)

    def dome(self, u, v):
        """Dome height fraction ``h`` in [0, 1] (1 = apex) and the half-width ``W``."""
        L, wc, lc, lp, u_front, u_back, u_c, u_p = self._dims()
        W = self.half_width(u)
        with np.errstate(divide="ignore", invalid="ignore"):
            rho = np.where(W > 0, np.abs(v) / np.maximum(W, 1e-9), 2.0)
        base = np.sqrt(np.clip(1.0 - rho * rho, 0.0, None))
        # axial lobe (glabella on the cephalon, rhachis on thorax and pygidium)
        in_ceph = u >= u_c
        a_ceph = 0.27 * wc * np.sqrt(np.clip(1.0 - ((u - u_c) / (0.9 * lc)) ** 2, 0.0, None))
        a_body = 0.2 * wc * np.clip((u - u_back) / (u_c - u_back), 0.15, 1.0) ** 0.5
        a = np.where(in_ceph, a_ceph, a_body)
        with np.errstate(divide="ignore", invalid="ignore"):
            axial = np.sqrt(np.clip(1.0 - (v / np.maximum(a, 1e-9)) ** 2, 0.0, None))
        h = 0.7 * base + 0.3 * axial * (base > 0)
        # thoracic (and pygidial) segmentation: transverse furrows
        t = (u - u_back) / (u_c - u_back)
        furrow = 0.5 - 0.5 * np.cos(2 * np.pi * t * 12.0)
        h = h - np.where(~in_ceph, 0.025 * furrow * base, 0.0)
        # eyes
        ue, ve, se = u_c + 0.35 * lc, 0.55 * wc, 0.07 * L
        h = h + 0.2 * np.exp(-((u - ue) ** 2 + (np.abs(v) - ve) ** 2) / (2 * se * se)) * (base > 0)
        return np.clip(h, 0.0, 1.0).astype(np.float32), W

    def spines(self):
        """Polylines ``(points (n, 3) mm, radii (n,) mm)`` of the genal spines and tube."""
        L, wc, lc, lp, u_front, u_back, u_c, u_p = self._dims()
        H = self.height_mm
        out = []
        s = np.linspace(0, 1, 12)[:, None]
        for side in (-1.0, 1.0):
            p0 = np.array([u_c + 0.02 * L, side * 0.95 * wc, 0.44 * H])
            p1 = np.array([u_c - 0.2 * L, side * 1.07 * wc, 0.5 * H])
            p2 = np.array([u_c - 0.56 * L, side * 0.99 * wc, 0.38 * H])
            local = (1 - s) ** 2 * p0 + 2 * s * (1 - s) * p1 + s * s * p2
            pts = np.stack(self.to_global(local[:, 0], local[:, 1], local[:, 2]), axis=1)
            radii = 0.5 * (self.spine_base_mm + (self.spine_tip_mm - self.spine_base_mm) * s[:, 0])
            out.append((pts, radii))
        return out

    def tube(self):
        """The tube's polyline ``(points (n, 3) mm, radii (n,) mm)`` with thecae."""
        ctrl = np.asarray(self.tube_points_mm, dtype=float)
        t_ctrl = np.linspace(0, 1, len(ctrl))
        t = np.linspace(0, 1, 90)
        pts = np.stack([np.interp(t, t_ctrl, ctrl[:, i]) for i in range(3)], axis=1)
        # smooth the polyline (Chaikin-like) so the tube curves gently
        for _ in range(3):
            pts[1:-1] = 0.25 * pts[:-2] + 0.5 * pts[1:-1] + 0.25 * pts[2:]
        arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        lam = 4.0 * self.tube_diameter_mm
        radii = 0.5 * self.tube_diameter_mm * (1 + 0.35 * np.clip(np.sin(2 * np.pi * arc / lam), 0, None) ** 2)
        return pts, radii

    def thin_tube_polylines(self) -> list:
        """The extra thin tubes as ``(points (n, 3) mm, radii (n,) mm)``."""
        out = []
        for pts, r in self.thin_tubes:
            p = np.asarray(pts, dtype=float)
            out.append((p, np.full(len(p), float(r))))
        return out

    def thin_spine_polylines(self) -> list:
        """The extra thin spines as ``(points (n, 3) mm, radii (n,) mm)``."""
        return [(np.asarray(pts, dtype=float), np.full(len(pts), float(r))) for pts, r in self.thin_spines]

    def polylines(self) -> list:
        """Every tube-like part: genal spines, the graptolite tube, thin tubes and thin spines."""
        return self.spines() + [self.tube()] + self.thin_tube_polylines() + self.thin_spine_polylines()

    def extent_mm(self) -> float:
        """Radius (mm, in XY) around the centre that holds the whole fossil."""
        L, wc, lc, lp, u_front, u_back, u_c, u_p = self._dims()
        pts = [np.array([[self.centre_mm[0], self.centre_mm[1]]])]
        u = np.linspace(u_back, u_front, 200)
        Wd = self.half_width(u)
        for sgn in (-1, 1):
            pts.append(np.stack(self.to_global(u, sgn * Wd, 0.0)[:2], axis=1))
        for p, r in self.polylines():
            pts.append(p[:, :2] + 0 * r[:, None])
        allp = np.concatenate(pts)
        d = np.hypot(allp[:, 0] - self.centre_mm[0], allp[:, 1] - self.centre_mm[1])
        return float(d.max() + self.spine_base_mm + self.tube_diameter_mm)

    def z_range_mm(self) -> tuple[float, float]:
        zs = [self.centre_mm[2] - 0.5 * self.height_mm - self.shell_mm,
              self.centre_mm[2] + 0.5 * self.height_mm + self.shell_mm]
        for p, r in self.polylines():
            zs += [float((p[:, 2] - r).min()), float((p[:, 2] + r).max())]
        return min(zs), max(zs)

    # -------------------------------------------------------------- signed distance
    def sdf_mm(self, X: np.ndarray, Y: np.ndarray, Z_mm: float, grid_spacing_mm: float) -> np.ndarray:
        """Approximate signed distance (mm, negative inside) of the fossil on the plane
        ``Z = Z_mm``, sampled at the 2-D grids ``X``, ``Y`` (mm; a regular grid of spacing
        ``grid_spacing_mm``, possibly rotated/mirrored -- the shell's slope is estimated
        from neighbouring grid points).

        Parameters
        ----------
        X, Y : ndarray
            Plane coordinates in mm (part frame).
        Z_mm : float
            Depth of the plane in mm.
        grid_spacing_mm : float
            Spacing of the grid in mm.
        """
        X = np.asarray(X, np.float32)
        Y = np.asarray(Y, np.float32)
        big = np.float32(1e3)
        out = np.full(X.shape, big, np.float32)
        X0, Y0, Z0 = self.centre_mm
        w = np.float32(Z_mm - Z0)
        H = self.height_mm
        if abs(w) <= 0.5 * H + 2 * self.shell_mm:
            u, v = self.to_local(X, Y)
            h, W = self.dome(u, v)
            ws = (H * (0.5 - h)).astype(np.float32)
            gy, gx = np.gradient(ws, grid_spacing_mm) if min(ws.shape) > 1 else (0 * ws, 0 * ws)
            slope = np.sqrt(1.0 + gx * gx + gy * gy)
            d = np.abs(w - ws) / slope - 0.5 * self.shell_mm
            L = self.length_mm
            outside = np.maximum(np.abs(v) - W, np.maximum(u - 0.5 * L, -0.5 * L - u))
            out = np.minimum(out, np.maximum(d, outside).astype(np.float32))
        for pts, radii in self.polylines():
            out = np.minimum(out, _polyline_sdf(X, Y, Z_mm, pts, radii))
        return out

    def voxelise(self, *, width: int, height: int, planes_z_mm, pixel_size_um: float,
                 placement: Placement | None = None) -> np.ndarray:
        """Bool fossil mask ``(n_planes, height, width)`` of a run's ideal frame.

        ``placement`` maps the run's pixels into the phantom's (part) frame; ``None`` is
        the identity.  A pixel is fossil where the signed distance at its centre is < 0.

        Parameters
        ----------
        width, height : int
            Photo size in px.
        planes_z_mm : sequence of float
            Depths (mm) of the planes.
        pixel_size_um : float
            Pixel size in µm.
        placement : Placement, optional
            The run's placement.
        """
        grid = _RunGrid(self, width, height, pixel_size_um, placement)
        return np.stack([grid.sdf_px(z) < 0 for z in planes_z_mm])


@dataclass(frozen=True)
class SolidPhantom:
    """A solid specimen in millimetres (scenarios ``"filled"`` and ``"blockface"``): the
    union of superellipsoid lobes, each a tuple ``(X, Y, Z, a, b, c, heading_deg,
    exponent, rib_count, rib_amplitude)``: centre (mm), semi-axes (mm; ``a`` along
    ``heading_deg``, measured from +X towards +Y, ``c`` along Z), the exponent of the
    in-plane superellipse (2 = ellipse, larger = squarer) and radial ribs (the outline's
    radius times ``1 + rib_amplitude * cos(rib_count * phi)``).  The first lobe is the
    main body (its centre, heading and size stand in for the trilobite's in the layout)."""

    lobes: tuple[tuple[float, ...], ...]
    kind: str = "solid"

    @property
    def centre_mm(self) -> tuple[float, float, float]:
        return tuple(float(v) for v in self.lobes[0][:3])

    @property
    def heading_deg(self) -> float:
        return float(self.lobes[0][6])

    @property
    def length_mm(self) -> float:
        return 2.0 * float(max(self.lobes[0][3], self.lobes[0][4]))

    @property
    def height_mm(self) -> float:
        return 2.0 * float(self.lobes[0][5])

    def to_global(self, u, v, w):
        """Body coordinates (mm) to the part frame (mm).

        Parameters
        ----------
        u, v, w : float or ndarray
            Along the body axis (towards the head), across it and along Z, in mm.
        """
        h = math.radians(self.heading_deg)
        X0, Y0, Z0 = self.centre_mm
        return (X0 + u * math.cos(h) - v * math.sin(h), Y0 + u * math.sin(h) + v * math.cos(h), Z0 + w)

    def extent_mm(self) -> float:
        X0, Y0, _ = self.centre_mm
        return float(max(math.hypot(lb[0] - X0, lb[1] - Y0) + max(lb[3], lb[4]) * (1 + abs(lb[9]))
                         for lb in self.lobes))

    def z_range_mm(self) -> tuple[float, float]:
        return (float(min(lb[2] - lb[5] for lb in self.lobes)), float(max(lb[2] + lb[5] for lb in self.lobes)))

    def sdf_mm(self, X: np.ndarray, Y: np.ndarray, Z_mm: float, grid_spacing_mm: float) -> np.ndarray:
        """Approximate signed distance (mm, negative inside; first order: exact sign and
        exact near the surface) on the plane ``Z = Z_mm`` (see :meth:`Phantom.sdf_mm`).

        Parameters
        ----------
        X, Y : ndarray
            Plane coordinates in mm (part frame).
        Z_mm : float
            Depth of the plane in mm.
        grid_spacing_mm : float
            Spacing of the grid in mm (unused: the lobes' distance is analytic).
        """
        X = np.asarray(X, np.float32)
        out = np.full(X.shape, 1e3, np.float32)
        for lobe in self.lobes:
            if abs(Z_mm - lobe[2]) < 1.5 * lobe[5]:  # beyond: far outside
                out = np.minimum(out, _lobe_sdf(X, np.asarray(Y, np.float32), Z_mm, lobe))
        return out

    #: the same voxelisation as the trilobite's (its signed distance on the photo grid)
    voxelise = Phantom.voxelise

    def to_json(self) -> dict:
        return {"kind": self.kind, "lobes": [list(lb) for lb in self.lobes],
                "lobe_fields": ["X_mm", "Y_mm", "Z_mm", "a_mm", "b_mm", "c_mm", "heading_deg", "exponent",
                                "rib_count", "rib_amplitude"]}


def _lobe_sdf(X, Y, Z, lobe) -> np.ndarray:
    """First-order signed distance ``(rho - 1) / |grad rho|`` of one superellipsoid lobe
    (``rho = sqrt(r_xy^2 + (z / c)^2)``, ``r_xy`` the superellipse norm divided by the
    rib factor; the ribs' own slope is left out of the gradient)."""
    cx, cy, cz, a, b, c, hd, n, nr, ar = (float(v) for v in lobe)
    h = math.radians(hd)
    dx, dy = X - np.float32(cx), Y - np.float32(cy)
    x = dx * np.float32(math.cos(h)) + dy * np.float32(math.sin(h))
    y = -dx * np.float32(math.sin(h)) + dy * np.float32(math.cos(h))
    zc = np.float32((Z - cz) / c)
    f = (1.0 + ar * np.cos(nr * np.arctan2(y / b, x / a))).astype(np.float32) if nr and ar else np.float32(1.0)
    xa = np.maximum(np.abs(x) / (a * f), 1e-6)
    yb = np.maximum(np.abs(y) / (b * f), 1e-6)
    r2 = (xa**n + yb**n) ** (1.0 / n)
    r3 = np.sqrt(r2 * r2 + zc * zc)
    common = r2 ** (1.0 - n) * r2 / r3
    gx = xa ** (n - 1) / (a * f) * common
    gy = yb ** (n - 1) / (b * f) * common
    gz = abs(zc) / (c * r3)
    gn = np.maximum(np.sqrt(gx * gx + gy * gy + gz * gz), 0.5 / max(a, b, c))
    return ((r3 - 1.0) / gn).astype(np.float32)


def _polyline_sdf(X, Y, Z, pts, radii):
    """Signed distance to a tapered tube (round cones between polyline vertices); only
    segments within reach of the plane ``Z`` are evaluated, and only on the part of the
    grid near them (elsewhere the value is a large positive number)."""
    out = np.full(X.shape, 1e3, np.float32)
    active = [i for i in range(len(pts) - 1)
              if min(pts[i][2], pts[i + 1][2]) - max(radii[i], radii[i + 1]) <= Z
              <= max(pts[i][2], pts[i + 1][2]) + max(radii[i], radii[i + 1])]
    if not active:
        return out
    sel = np.array([pts[i] for i in active] + [pts[i + 1] for i in active])
    pad = float(max(radii)) * 2 + 1e-3
    inb = ((X >= sel[:, 0].min() - pad) & (X <= sel[:, 0].max() + pad)
           & (Y >= sel[:, 1].min() - pad) & (Y <= sel[:, 1].max() + pad))
    rows, cols = np.flatnonzero(inb.any(axis=1)), np.flatnonzero(inb.any(axis=0))
    if rows.size == 0 or cols.size == 0:
        return out
    win = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    out[win] = _polyline_sdf_full(X[win], Y[win], Z, pts, radii, active)
    return out


def _polyline_sdf_full(X, Y, Z, pts, radii, active):
    out = np.full(X.shape, 1e3, np.float32)
    for i in active:
        a, b = pts[i], pts[i + 1]
        ra, rb = radii[i], radii[i + 1]
        ab = b - a
        L2 = float(ab @ ab) or 1e-12
        dx, dy, dz = X - np.float32(a[0]), Y - np.float32(a[1]), np.float32(Z - a[2])
        t = np.clip((dx * ab[0] + dy * ab[1] + dz * ab[2]) / L2, 0.0, 1.0).astype(np.float32)
        ex, ey, ez = dx - t * ab[0], dy - t * ab[1], dz - t * ab[2]
        d = np.sqrt(ex * ex + ey * ey + ez * ez) - (ra + t * (rb - ra))
        out = np.minimum(out, d.astype(np.float32))
    return out


def make_phantom(*, width: int, height: int, n_slices: int, pixel_size_um: float, slice_spacing_um: float,
                 fit_radius_px: float, centre_px: tuple[float, float], split_z_mm: float,
                 rng: np.random.Generator) -> Phantom:
    """A phantom that fits a disc of ``fit_radius_px`` around ``centre_px`` (part frame),
    with its mid-height close to ``split_z_mm`` and its dome spanning about half of the
    ground depth.  Wall and spine sizes follow the sampling: wall ~4 px (and >= 2.5
    slices), spines from ~5 px to 2 px diameter, tube ~4 px.

    Parameters
    ----------
    width, height : int
        Photo size in px.
    n_slices : int
        Whole planes of the nodule.
    pixel_size_um, slice_spacing_um : float
        Sampling in µm.
    fit_radius_px : float
        Radius (px) of the disc the fossil must fit.
    centre_px : (float, float)
        Centre ``(x, y)`` in px of that disc, part frame.
    split_z_mm : float
        Depth (mm) of the split between part and counterpart.
    rng : numpy.random.Generator
        Draws the heading and the side of the tube.
    """
    px = pixel_size_um / 1000.0
    dz = slice_spacing_um / 1000.0
    depth = n_slices * dz
    shell = max(4.0 * px, 2.5 * dz)
    heading = float(rng.uniform(-120, -60) if rng.random() < 0.5 else rng.uniform(60, 120))
    side = 1.0 if rng.random() < 0.5 else -1.0
    L = 1.0
    for _ in range(4):  # the extent is ~linear in L: rescale to fit
        ph = _phantom_with(L, heading, side, centre_px, px, split_z_mm, min(0.72 * depth, 0.35 * L), shell)
        L *= fit_radius_px * px / ph.extent_mm()
    return _phantom_with(L, heading, side, centre_px, px, split_z_mm, min(0.72 * depth, 0.35 * L), shell)


def _phantom_with(L, heading, side, centre_px, px, split_z_mm, height_mm, shell) -> Phantom:
    z0 = split_z_mm + 0.05 * height_mm
    proto = Phantom((centre_px[0] * px, centre_px[1] * px, z0), heading, L, height_mm, shell,
                    5.0 * px, 2.0 * px, ((0.0, 0.0, 0.0),), 4.0 * px)
    # tube: a gentle arc behind and beside the pygidium, inclined through the split
    local = np.array([
        [-0.40 * L, side * 0.62 * L, -0.30 * height_mm],
        [-0.62 * L, side * 0.30 * L, -0.05 * height_mm],
        [-0.68 * L, -side * 0.10 * L, 0.20 * height_mm],
        [-0.60 * L, -side * 0.45 * L, 0.45 * height_mm],
    ])
    g = proto.to_global(local[:, 0], local[:, 1], local[:, 2])
    tube = tuple((float(a), float(b), float(c)) for a, b, c in zip(*g, strict=True))
    return Phantom(tuple(float(v) for v in proto.centre_mm), heading, float(L), float(height_mm), float(shell),
                   5.0 * px, 2.0 * px, tube, 4.0 * px)


class _RunGrid:
    """The fossil evaluated on one run's ideal pixel grid (only inside its bounding box)."""

    def __init__(self, phantom: Phantom, width: int, height: int, pixel_size_um: float,
                 placement: Placement | None):
        self.phantom = phantom
        self.px = pixel_size_um / 1000.0
        self.shape = (height, width)
        placement = placement or Placement.identity(width, height)
        centre_part = np.array(phantom.centre_mm[:2]) / self.px
        c = placement.from_part_xy(centre_part[None])[0]
        r = phantom.extent_mm() / self.px + 4
        x0, x1 = max(0, int(c[0] - r)), min(width, int(c[0] + r) + 2)
        y0, y1 = max(0, int(c[1] - r)), min(height, int(c[1] + r) + 2)
        self.box = (y0, y1, x0, x1)
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        pp = placement.to_part_xy(np.stack([xs.ravel(), ys.ravel()], axis=1))
        self.X = (pp[:, 0] * self.px).reshape(xs.shape).astype(np.float32)
        self.Y = (pp[:, 1] * self.px).reshape(xs.shape).astype(np.float32)

    def sdf_px(self, z_mm: float) -> np.ndarray:
        """Signed distance in pixels on the full ``(H, W)`` grid (large outside the box)."""
        out = np.full(self.shape, 1e4, np.float32)
        y0, y1, x0, x1 = self.box
        if y1 > y0 and x1 > x0:
            out[y0:y1, x0:x1] = self.phantom.sdf_mm(self.X, self.Y, z_mm, self.px) / self.px
        return out


# ============================================================================ placement


@dataclass(frozen=True)
class Placement:
    """Maps a run's ideal voxel ``(x, y, k)`` into the part's ideal voxel frame (see the
    module docstring): mirror ``x`` about the centre column (if ``mirror_x``), rotate by
    ``rotation_deg`` about the image centre, shift by ``translation_px``;
    ``k_part = z_sign * k + z_offset_slices``."""

    mirror_x: bool
    rotation_deg: float
    translation_px: tuple[float, float]
    centre_px: tuple[float, float]
    z_sign: int
    z_offset_slices: int

    @staticmethod
    def identity(width: int, height: int) -> Placement:
        return Placement(False, 0.0, (0.0, 0.0), ((width - 1) / 2.0, (height - 1) / 2.0), 1, 0)

    def matrix_2d(self) -> np.ndarray:
        """3x3 matrix on ``(x, y, 1)``: run ideal pixel -> part ideal pixel."""
        c = np.asarray(self.centre_px, float)
        s = np.diag([-1.0 if self.mirror_x else 1.0, 1.0])
        a = math.radians(self.rotation_deg)
        r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        m = np.eye(3)
        m[:2, :2] = r @ s
        m[:2, 2] = c + np.asarray(self.translation_px, float) - r @ s @ c
        return m

    def matrix_voxel(self) -> np.ndarray:
        """4x4 matrix on ``(x, y, k, 1)``: run ideal voxel -> part ideal voxel."""
        m2 = self.matrix_2d()
        m = np.eye(4)
        m[:2, :2] = m2[:2, :2]
        m[:2, 3] = m2[:2, 2]
        m[2, 2] = self.z_sign
        m[2, 3] = self.z_offset_slices
        return m

    def matrix_mm(self, pixel_size_um: float, slice_spacing_um: float) -> np.ndarray:
        """4x4 matrix on ``(x*px, y*px, k*dz, 1)`` in mm -> part frame in mm."""
        d = np.diag([pixel_size_um / 1000.0, pixel_size_um / 1000.0, slice_spacing_um / 1000.0, 1.0])
        return d @ self.matrix_voxel() @ np.linalg.inv(d)

    def to_part_xy(self, xy: np.ndarray) -> np.ndarray:
        m = self.matrix_2d()
        p = np.atleast_2d(np.asarray(xy, float))
        return p @ m[:2, :2].T + m[:2, 2]

    def from_part_xy(self, xy: np.ndarray) -> np.ndarray:
        m = np.linalg.inv(self.matrix_2d())
        p = np.atleast_2d(np.asarray(xy, float))
        return p @ m[:2, :2].T + m[:2, 2]

    def to_json(self, pixel_size_um: float, slice_spacing_um: float) -> dict:
        d = asdict(self)
        d["mirror_axis"] = "x" if self.mirror_x else None
        d["reference_run"] = "part"
        d["matrix_voxel"] = self.matrix_voxel().tolist()
        d["matrix_mm"] = self.matrix_mm(pixel_size_um, slice_spacing_um).tolist()
        return d

    @staticmethod
    def from_json(d: dict) -> Placement:
        return Placement(bool(d["mirror_x"]), float(d["rotation_deg"]), tuple(d["translation_px"]),
                         tuple(d["centre_px"]), int(d["z_sign"]), int(d["z_offset_slices"]))


# ============================================================================ image ops


def apply_jitter(image: np.ndarray, jitter: Rigid, *, order: int = 1, mode: str = "reflect") -> np.ndarray:
    """Resample an ideal-frame image into the photo frame of ``jitter`` (``J``): the
    output at photo pixel ``q`` is the input at ``J^-1(q)``, so an ideal point ``p``
    appears at ``J(p)``.  ``image`` is ``(H, W)`` or ``(H, W, C)``; output float32.

    Parameters
    ----------
    image : ndarray ``(H, W)`` or ``(H, W, C)``
        Ideal-frame image.
    jitter : Rigid
        The photo's jitter ``J``.
    order : int
        Spline order of the resampling (1 = bilinear).
    mode : str
        How samples outside the image are filled (:func:`scipy.ndimage.affine_transform`).
    """
    a = np.linalg.inv(jitter.matrix())  # photo (x, y) -> ideal (x, y)
    img = np.asarray(image, dtype=np.float32)
    mat = np.eye(img.ndim)
    off = np.zeros(img.ndim)
    mat[:2, :2] = [[a[1, 1], a[1, 0]], [a[0, 1], a[0, 0]]]  # (row, col) order
    off[:2] = [a[1, 2], a[0, 2]]
    return ndimage.affine_transform(img, mat, offset=off, order=order, mode=mode, output=np.float32)


def render_photo(ideal_rgb: np.ndarray, jitter: Rigid, *, rng: np.random.Generator, blur_sigma_px: float = 0.7,
                 gain_rgb=(1.0, 1.0, 1.0), vignette: np.ndarray | None = None,
                 noise_sigma: float = 0.01) -> np.ndarray:
    """Photograph an ideal slice: defocus blur (Gaussian, ``blur_sigma_px``), the rigid
    jitter, lighting gain per channel, vignetting (``(H, W)`` factor) and sensor noise
    (Gaussian, ``noise_sigma`` plus a signal-dependent part), quantised to uint8 RGB.

    ``ideal_rgb`` is float RGB in 0..1 in the ideal frame.

    Parameters
    ----------
    ideal_rgb : ndarray ``(H, W, 3)``
        Float RGB in 0..1, ideal frame.
    jitter : Rigid
        The photo's jitter (see :func:`apply_jitter`).
    rng : numpy.random.Generator
        Draws the sensor noise.
    blur_sigma_px : float
        Defocus blur in px.
    gain_rgb : sequence of 3 float
        Lighting gain per channel.
    vignette : ndarray ``(H, W)``, optional
        Light factor of each photo pixel.
    noise_sigma : float
        Signal-independent noise (0..1 scale).
    """
    img = ndimage.gaussian_filter(np.asarray(ideal_rgb, np.float32), (blur_sigma_px, blur_sigma_px, 0),
                                  mode="reflect", truncate=3.0)
    img = np.stack([apply_jitter(img[:, :, c], jitter) for c in range(img.shape[2])], axis=2)
    img *= np.asarray(gain_rgb, np.float32)
    if vignette is not None:
        img *= vignette[:, :, None]
    sig = noise_sigma + 0.012 * np.sqrt(np.clip(img, 0, 1))
    noise = rng.standard_normal(img.shape, dtype=np.float32) * 0.8
    noise += 0.6 * rng.standard_normal(img.shape[:2], dtype=np.float32)[:, :, None]
    img += sig * noise
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _interp_matrix(n_out: int, n_in: int, f: int) -> np.ndarray:
    pos = np.arange(n_out) / f + 1.0
    i0 = np.clip(np.floor(pos).astype(int), 0, n_in - 2)
    t = (pos - i0).astype(np.float32)
    m = np.zeros((n_out, n_in), np.float32)
    m[np.arange(n_out), i0] = 1 - t
    m[np.arange(n_out), i0 + 1] = t
    return m


def _smooth_noise(rng: np.random.Generator, shape, sigma_px: float) -> np.ndarray:
    """Gaussian noise smoothed with ``sigma_px``, normalised to unit std (float32).
    Large sigmas are made on a coarse grid and interpolated up."""
    h, w = shape
    f = max(1, int(sigma_px / 3))
    ch, cw = h // f + 3, w // f + 3
    a = ndimage.gaussian_filter(rng.standard_normal((ch, cw), dtype=np.float32), sigma_px / f, mode="wrap")
    if f > 1:  # separable linear interpolation as two small matrix products
        a = _interp_matrix(h, ch, f) @ a @ _interp_matrix(w, cw, f).T
    else:
        a = a[:h, :w]
    # float64 statistics: numpy 2 accumulates float32 sums differently from numpy 1
    a = a - a.mean(dtype=np.float64)
    return (a / (a.std(dtype=np.float64) + 1e-9)).astype(np.float32)


# ============================================================================ run layout


@dataclass
class _PhotoLog:
    """What a simulated run records of each photo it writes (the jitter table, the file
    names, lighting gains and blur per slice) and the truth files made from it."""

    run_dir: Path
    fmt: str
    rows: list = field(default_factory=list)
    files: list = field(default_factory=list)
    gains: list = field(default_factory=list)
    blurs: list = field(default_factory=list)

    def write(self, k: int, img: np.ndarray, jit: Rigid, gain_rgb, blur: float) -> None:
        """Write photo ``k`` and note its jitter, gains and blur."""
        name = f"slice_{k + 1:04d}.{self.fmt}"
        write_image(self.run_dir / "photos" / name, img)
        self.rows.append(f"{k}\t{name}\t{jit.angle_deg!r}\t{jit.dx_px!r}\t{jit.dy_px!r}")
        self.files.append(name)
        self.gains.append([round(v, 6) for v in gain_rgb])
        self.blurs.append(blur)

    def write_truth(self, fossil: np.ndarray) -> Path:
        """Write ``truth/fossil.npz`` and ``truth/jitter.tsv``; returns the truth folder."""
        tdir = self.run_dir / "truth"
        _write_npz(tdir / "fossil.npz", fossil=fossil)
        with atomic_path(tdir / "jitter.tsv") as tmp:
            tmp.write_text("slice\tfile\tangle_deg\tdx_px\tdy_px\n" + "\n".join(self.rows) + "\n")
        return tdir


@dataclass
class _RunSpec:
    name: str
    index: int
    n: int
    plane0: int  # whole plane of slice 0
    step: int  # +1 or -1
    placement: Placement
    corner: str
    block: dict
    grains: list
    halo: dict
    drift: dict
    scenario: str = "demo"
    uneven: dict | None = None  # scenario "uneven": the slowly changing lighting (see _uneven_slice)
    artefacts: dict | None = None  # scenario "artefacts": its translucent region (see _artefact_layout)

    def plane(self, k: int) -> int:
        return self.plane0 + self.step * k


@dataclass(frozen=True)
class _Setup:
    """What every run of one simulation shares: the random seed, the number of whole
    planes, the photo size (px), the pixel size and slice spacing (µm) and the image
    format (``"bmp"``, ``"png"`` or ``"jpg"``)."""

    seed: int
    n_slices: int
    height: int
    width: int
    pixel_size_um: float
    slice_spacing_um: float
    image_format: str = "bmp"

    @property
    def px_mm(self) -> float:
        """Pixel size in mm."""
        return self.pixel_size_um / 1000.0

    @property
    def dz_mm(self) -> float:
        """Slice spacing in mm."""
        return self.slice_spacing_um / 1000.0


def _margin_px(width: int, height: int) -> float:
    r = math.hypot(width - 1, height - 1) / 2
    return MAX_SHIFT_PX + 2 * math.sin(math.radians(MAX_ANGLE_DEG) / 2) * r + 6.0


def _make_block(rng, width, height, corner) -> dict:
    """Block rectangle (tilted, in the ideal frame) whose jittered image stays inside."""
    m = _margin_px(width, height)
    tilt = float(rng.uniform(-3.5, 3.5))
    c, s = abs(math.cos(math.radians(tilt))), abs(math.sin(math.radians(tilt)))
    aw, ah = width - 1 - 2 * m, height - 1 - 2 * m
    # la*c + lb*s <= aw ; la*s + lb*c <= ah
    det = c * c - s * s
    la, lb = (aw * c - ah * s) / det, (ah * c - aw * s) / det
    la, lb = 0.99 * la, 0.99 * lb
    rough = 0.045 * min(la, lb)
    da0, db0 = _CORNER_DIRS[corner]
    rot = np.array([[math.cos(math.radians(tilt)), -math.sin(math.radians(tilt))],
                    [math.sin(math.radians(tilt)), math.cos(math.radians(tilt))]])
    da, db = rot @ np.array(da0), rot @ np.array(db0)
    centre = np.array([(width - 1) / 2, (height - 1) / 2])
    cornerxy = centre - 0.5 * la * da - 0.5 * lb * db
    rough_seed = [int(v) for v in rng.integers(0, 2**31, 2)]
    return {"corner": corner, "tilt_deg": tilt, "corner_xy_px": cornerxy.tolist(),
            "edge_directions": [da.tolist(), db.tolist()], "edge_lengths_px": [float(la), float(lb)],
            "rough_amplitude_px": float(rough), "rough_seed": rough_seed,
            "rough_knot_slices": 25, "margin_px": float(m)}


_ROUGH_CACHE: dict = {}


def _rough_profile(block: dict, side: str, knot: int) -> np.ndarray:
    """One random rough-side profile (px inside the rectangle, 0..~amplitude), sampled
    every pixel along the side from -margin to length + margin."""
    key = (tuple(block["rough_seed"]), side, knot, block["rough_amplitude_px"])
    if key not in _ROUGH_CACHE:
        if len(_ROUGH_CACHE) > 64:
            _ROUGH_CACHE.clear()
        n = int(max(block["edge_lengths_px"]) + 2 * block["margin_px"] + 8)
        rng = np.random.default_rng([*block["rough_seed"], 1 if side == "a" else 2, knot])
        prof = np.zeros(n)
        for sigma, amp in ((45.0, 1.0), (14.0, 0.55), (4.0, 0.3), (1.2, 0.14)):
            f = ndimage.gaussian_filter1d(rng.standard_normal(n), sigma, mode="wrap")
            prof += amp * f / (f.std(dtype=np.float64) + 1e-12)
        # occasional chips: short, deeper notches
        for _ in range(max(1, n // 150)):
            c, w, d = rng.uniform(0, n), rng.uniform(3, 10), rng.uniform(0.8, 1.8)
            prof += d * np.exp(-0.5 * ((np.arange(n) - c) / w) ** 2) * 1.8
        prof = (prof - prof.min()) / (np.ptp(prof) + 1e-12)
        _ROUGH_CACHE[key] = (block["rough_amplitude_px"] * prof).astype(np.float32)
    return _ROUGH_CACHE[key]


def _rough_offset(block: dict, side: str, s: np.ndarray, k: int) -> np.ndarray:
    """How far (px, >= 0) the rough side opposite a polished edge lies inside the full
    rectangle, at position ``s`` (px, from the corner) along it, on slice ``k`` (the
    outline changes slowly with depth)."""
    period = block["rough_knot_slices"]
    k0, f = divmod(int(k), period)
    t = f / period
    p = (1 - t) * _rough_profile(block, side, k0) + t * _rough_profile(block, side, k0 + 1)
    idx = np.asarray(s, np.float32) + block["margin_px"] + 4
    return np.interp(idx, np.arange(p.size, dtype=np.float32), p).astype(np.float32)


def _block_coords(block: dict, xs: np.ndarray, ys: np.ndarray):
    cx, cy = block["corner_xy_px"]
    (ax, ay), (bx, by) = block["edge_directions"]
    dx, dy = xs - cx, ys - cy
    return dx * ax + dy * ay, dx * bx + dy * by


def block_distance(block: dict, xs: np.ndarray, ys: np.ndarray, k: int):
    """Signed distance (px, positive inside) to the block outline on slice ``k`` and the
    distance to the rough sides alone.

    Parameters
    ----------
    block : dict
        A demo block (``truth["block"]``).
    xs, ys : ndarray
        Pixel coordinates (ideal frame, px).
    k : int
        Slice of the run (the rough sides change slowly with depth).
    """
    a, b = _block_coords(block, xs, ys)
    la, lb = block["edge_lengths_px"]
    ra = la - _rough_offset(block, "a", b, k) - a
    rb = lb - _rough_offset(block, "b", a, k) - b
    rough = np.minimum(ra, rb)
    return np.minimum(np.minimum(a, b), rough), rough


# ============================================================================ truth masks


def stray_grain_mask(truth: dict, slice_index: int) -> np.ndarray:
    """Bool ``(H, W)`` mask (ideal frame) of the stray dark grains on one slice: discs of
    ``radius_px`` around ``centre_xy_px`` for grains whose ``slices`` ``[first, last]``
    (inclusive, 0-based) hold ``slice_index``."""
    h, w = int(truth["height"]), int(truth["width"])
    ys, xs = np.mgrid[0:h, 0:w]
    out = np.zeros((h, w), bool)
    for g in truth["stray_grains"]:
        k0, k1 = g["slices"]
        if k0 <= slice_index <= k1:
            cx, cy = g["centre_xy_px"]
            out |= (xs - cx) ** 2 + (ys - cy) ** 2 <= g["radius_px"] ** 2
    return out


def _halo_rho(halo: dict, xs, ys, k):
    cx, cy = halo["centre_xy_px"]
    a, b = halo["semi_axes_px"]
    t = math.radians(halo["angle_deg"])
    dx, dy = xs - cx, ys - cy
    p = (dx * math.cos(t) + dy * math.sin(t)) / a
    q = (-dx * math.sin(t) + dy * math.cos(t)) / b
    r = (k - halo["centre_slice"]) / halo["semi_axis_slices"]
    return np.sqrt(p * p + q * q + r * r)


def halo_mask(truth: dict, slice_index: int) -> np.ndarray:
    """Bool ``(H, W)`` mask (ideal frame) of the reduction halo on one slice: the
    ellipsoid ``(p/a)^2 + (q/b)^2 + ((k - centre_slice)/semi_axis_slices)^2 <= 1`` where
    ``p, q`` are the offsets from ``centre_xy_px`` along and across ``angle_deg``.  The
    bleaching is >= half strength inside it and fades out to normalised radius 1.3."""
    h, w = int(truth["height"]), int(truth["width"])
    if truth.get("halo") is None:  # scenario "blockface": no halo
        return np.zeros((h, w), bool)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    return _halo_rho(truth["halo"], xs, ys, slice_index) <= 1.0


# ============================================================================ rendering


class _Texture:
    """Matrix texture fields in the ideal frame that evolve slowly with depth: each field
    is interpolated between random fields at knots every ``period`` slices."""

    SPECS = {  # name: (sigma_px, knot period in slices)
        "stain": (60.0, 40), "blotch": (18.0, 14), "mottle": (3.5, 6), "grain": (0.8, 2), "crystal": (1.6, 3),
    }

    def __init__(self, seed: int, run_index: int, shape):
        self.seed, self.run_index, self.shape = seed, run_index, shape
        self.cache: dict = {}

    def _knot(self, name, knot):
        key = (name, knot)
        if key not in self.cache:
            sigma, _ = self.SPECS[name]
            rng = np.random.default_rng([self.seed, self.run_index, 7000 + list(self.SPECS).index(name), knot])
            self.cache[key] = _smooth_noise(rng, self.shape, sigma)
        return self.cache[key]

    def field(self, name, k):
        _, period = self.SPECS[name]
        k0, f = divmod(k, period)
        t = f / period
        t = t * t * (3 - 2 * t)
        a = self._knot(name, k0)
        out = a if t == 0 else (1 - t) * a + t * self._knot(name, k0 + 1)
        return out * np.float32(1.0 / math.sqrt((1 - t) ** 2 + t * t))

    def prune(self, k):
        for key in list(self.cache):
            _, period = self.SPECS[key[0]]
            if key[1] < k // period:
                del self.cache[key]


class _Renderer:
    def __init__(self, run: _RunSpec, phantom: Phantom, *, seed, width, height, pixel_size_um,
                 slice_spacing_um):
        self.run, self.seed = run, seed
        self.W, self.H = width, height
        self.px_mm = pixel_size_um / 1000.0
        self.dz_mm = slice_spacing_um / 1000.0
        self.grid = _RunGrid(phantom, width, height, pixel_size_um, run.placement)
        self.tex = _Texture(seed, run.index, (height, width))
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
        self.xs, self.ys = xs, ys
        rng = np.random.default_rng([seed, run.index, 5000])
        self.resin = (RESIN_RGB * (1 + 0.18 * _smooth_noise(rng, (height, width), 25.0))[:, :, None]
                      + 0.012 * _smooth_noise(rng, (height, width), 1.0)[:, :, None]).astype(np.float32)
        vc = np.array([(width - 1) / 2, (height - 1) / 2]) + rng.uniform(-0.08, 0.08, 2) * [width, height]
        rr = ((xs - vc[0]) ** 2 + (ys - vc[1]) ** 2) / (0.25 * (width * width + height * height))
        self.vignette = (1.0 - 0.14 * rr).astype(np.float32)
        self.vignette_centre = [float(v) for v in vc]
        self.cov_cache: dict = {}

    def coverage(self, k: int) -> np.ndarray:
        """Anti-aliased fossil coverage (0..1) of run slice ``k`` (any k, also beyond)."""
        if k not in self.cov_cache:
            sdf = self.grid.sdf_px(self.run.plane(k) * self.dz_mm)
            self.cov_cache[k] = np.clip(0.5 - sdf, 0.0, 1.0).astype(np.float32)
        return self.cov_cache[k]

    def ideal_slice(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Float RGB (H, W, 3) of ideal slice ``k`` and its bool fossil truth."""
        run, tex = self.run, self.tex
        if run.scenario == "artefacts":
            return _artefact_slice(self, k)
        cov = self.coverage(k)
        truth = cov > 0.5
        stain = tex.field("stain", k)
        blotch = tex.field("blotch", k)
        mottle = tex.field("mottle", k)
        grain = tex.field("grain", k)
        crystal = tex.field("crystal", k)
        lum = 1.0 + 0.035 * stain + 0.035 * blotch + 0.03 * mottle + 0.045 * grain
        lum += 0.10 * np.clip(grain - 2.3, 0, None) - 0.18 * np.clip(-grain - 2.5, 0, None)  # speckles
        iron = 0.6 * np.clip(0.7 * stain + 0.5 * blotch - 0.3, 0, None)
        matrix = MATRIX_RGB * lum[:, :, None] + iron[:, :, None] * STAIN_RGB
        # translucent calcite: faint ghost of the fossil a few slices deeper (all of this
        # happens only in the fossil's window; coverage is zero outside it)
        by0, by1, bx0, bx1 = self.grid.box
        pad = 8
        win = (slice(max(0, by0 - pad), min(self.H, by1 + pad)), slice(max(0, bx0 - pad), min(self.W, bx1 + pad)))
        ghost = np.zeros(matrix[win].shape[:2], np.float32)
        for d, wgt, sg in zip(GHOST_SLICES, GHOST_WEIGHTS, GHOST_SIGMA_PX, strict=True):
            ghost += wgt * ndimage.gaussian_filter(self.coverage(k + d)[win], sg, truncate=3.0)
        rgb = matrix
        m = rgb[win]
        m += (GHOST_STRENGTH * ghost)[:, :, None] * (FOSSIL_RGB - m)
        fossil = FOSSIL_RGB * (1.0 + 0.13 * crystal[win] + 0.05 * mottle[win])[:, :, None]
        m += cov[win][:, :, None] * (fossil - m)
        # stray dark grains
        for g in run.grains:
            k0, k1 = g["slices"]
            if k0 <= k <= k1:
                cx, cy = g["centre_xy_px"]
                r = g["radius_px"]
                x0, x1 = max(0, int(cx - r - 3)), min(self.W, int(cx + r + 4))
                y0, y1 = max(0, int(cy - r - 3)), min(self.H, int(cy + r + 4))
                d = np.hypot(self.xs[y0:y1, x0:x1] - cx, self.ys[y0:y1, x0:x1] - cy) - r
                gc = np.clip(0.5 - d, 0, 1)[:, :, None]
                sub = rgb[y0:y1, x0:x1]
                rgb[y0:y1, x0:x1] = sub + gc * (GRAIN_RGB * (1 + 0.1 * crystal[y0:y1, x0:x1, None]) - sub)
        # reduction halo: matrix and (more) fossil bleached
        hw = self._halo_window(k)
        if hw is not None:
            rho = _halo_rho(run.halo, self.xs[hw], self.ys[hw], k)
            hal = np.clip((1.3 - rho) / 0.6, 0, 1)
            hal = hal * hal * (3 - 2 * hal) * run.halo["strength"]
            amount = hal * (0.75 + 0.45 * cov[hw])
            sub = rgb[hw]
            sub += amount[:, :, None] * (BLEACH_RGB * (1 + 0.02 * mottle[hw][:, :, None]) - sub)
        # the block: weathered rind along the rough sides, resin outside
        dist, rough = block_distance(run.block, self.xs, self.ys, k)
        rind = 0.45 * np.exp(-np.clip(rough, 0, None) / 5.0)
        rgb += rind[:, :, None] * (RIND_RGB * (1 + 0.05 * blotch[:, :, None]) - rgb)
        bcov = np.clip(0.5 + dist, 0.0, 1.0)[:, :, None]
        rgb = self.resin + bcov * (rgb - self.resin)
        return rgb, truth

    def _halo_window(self, k):
        h = self.run.halo
        if abs(k - h["centre_slice"]) >= 1.3 * h["semi_axis_slices"]:
            return None
        r = 1.3 * max(h["semi_axes_px"]) + 2
        cx, cy = h["centre_xy_px"]
        x0, x1 = max(0, int(cx - r)), min(self.W, int(cx + r) + 2)
        y0, y1 = max(0, int(cy - r)), min(self.H, int(cy + r) + 2)
        if x1 <= x0 or y1 <= y0:
            return None
        return (slice(y0, y1), slice(x0, x1))

    def photo(self, k: int, jitter: Rigid, rng: np.random.Generator, blur: float) -> np.ndarray:
        rgb, _ = self.ideal_slice(k)
        g = _lighting_gains(self.run.drift, k / max(self.run.n - 1, 1))
        vignette = self.vignette
        if self.run.uneven is not None:  # scenario "uneven": the strong ramp and vignette replace it
            vignette = uneven_field(self.W, self.H, _uneven_slice(self.run.uneven, k, self.run.n))
        return render_photo(rgb, jitter, rng=rng, blur_sigma_px=blur, gain_rgb=g, vignette=vignette,
                            noise_sigma=0.008), g

    def prune(self, k):
        for key in list(self.cov_cache):
            if key < k:
                del self.cov_cache[key]
        self.tex.prune(k)


def draw_jitter(rng: np.random.Generator, width: int, height: int) -> Rigid:
    """One photo's jitter: uniform rotation in ±MAX_ANGLE_DEG and translation in
    ±MAX_SHIFT_PX, about the image centre.  Values are rounded to 1e-6 so that the
    table in ``jitter.tsv`` states them exactly.

    Parameters
    ----------
    rng : numpy.random.Generator
        The photo's random stream.
    width, height : int
        Photo size in px (the rotation is about its centre).
    """
    a = round(float(rng.uniform(-MAX_ANGLE_DEG, MAX_ANGLE_DEG)), 6)
    dx = round(float(rng.uniform(-MAX_SHIFT_PX, MAX_SHIFT_PX)), 6)
    dy = round(float(rng.uniform(-MAX_SHIFT_PX, MAX_SHIFT_PX)), 6)
    return Rigid(a, dx, dy, ((width - 1) / 2.0, (height - 1) / 2.0))


# ============================================================================ layout


def _footprint(grid: _RunGrid, planes_z, dilate_px: int) -> np.ndarray:
    """2-D union of the fossil over the given planes (coarse), dilated."""
    fp = np.zeros(grid.shape, bool)
    for z in planes_z:
        fp |= grid.sdf_px(z) < 2.0
    return ndimage.binary_dilation(fp, iterations=dilate_px) if dilate_px else fp


def _place_grains(rng, block, footprint, n_run, width, height, n_grains=4) -> list:
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    dist, _ = block_distance(block, xs, ys, 0)
    ok = (dist > 12) & ~footprint
    cand = np.flatnonzero(ok.ravel())
    grains = []
    if cand.size == 0:
        return grains
    for _ in range(n_grains):
        i = int(cand[rng.integers(cand.size)])
        r = float(round(rng.uniform(1.6, 3.2), 3))
        span = int(rng.integers(2, 6))
        k0 = int(rng.integers(0, max(1, n_run - span)))
        # float() first: numpy 2 keeps float32 + Python float in float32 (NEP 50)
        grains.append({"centre_xy_px": [float(xs.ravel()[i]) + round(rng.uniform(-0.5, 0.5), 3),
                                        float(ys.ravel()[i]) + round(rng.uniform(-0.5, 0.5), 3)],
                       "radius_px": r, "slices": [k0, min(n_run - 1, k0 + span - 1)]})
    return grains


def _drift(rng) -> dict:
    return {"amplitude": float(rng.uniform(0.03, 0.06)), "cycles": float(rng.uniform(0.4, 1.2)),
            "phase": float(rng.uniform(0, 2 * np.pi)), "trend": float(rng.uniform(-0.08, 0.08)),
            "colour_amplitude": float(rng.uniform(0.015, 0.03)), "colour_cycles": float(rng.uniform(0.3, 1.0)),
            "colour_phase": [float(v) for v in rng.uniform(0, 2 * np.pi, 3)]}


# ----------------------------------------------------------------------------- scenario helpers

THIN_TUBE_RADIUS_PX = 1.5
HELIX_RADIUS_PX = 4.0
HELIX_TURNS = 1.75
HELIX_DEPTH = (0.08, 0.92)  # share of the nodule's depth the helix spans
UNEVEN_GRADIENT = 0.40  # the lighting ramp: 1 -/+ 0.20 across the frame
FILL_MARGIN_PX = 5.0
THIN_SPINE_RADIUS_PX = 1.6
THIN_SPINES = 6
THIN_SPINE_LENGTH = 0.24  # share of the body length


def _inner_block_distance(block: dict, xs, ys):
    """Distance (px) of points inside the block rectangle less the full rough amplitude
    (the block's outline on every slice lies outside it); negative outside."""
    a, b = _block_coords(block, np.asarray(xs, float), np.asarray(ys, float))
    la, lb = block["edge_lengths_px"]
    amp = block["rough_amplitude_px"]
    return np.minimum(np.minimum(a, b), np.minimum(la - amp - a, lb - amp - b))


def _filled_phantom(blocks: dict, placements: dict, setup: _Setup, *, split_z_mm: float,
                    rng: np.random.Generator) -> SolidPhantom:
    """Scenario "filled": one solid ribbed superellipsoid (a calcite-filled shell) aligned
    with the part's block and scaled as large as fits every run's block with
    ``FILL_MARGIN_PX`` to spare (about 60-70 % of the block's area at its widest);
    ``blocks`` in run order."""
    width, height, pixel_size_um = setup.width, setup.height, setup.pixel_size_um
    names = list(blocks)
    px = setup.px_mm
    depth_mm = setup.n_slices * setup.dz_mm
    b = blocks[names[0]]
    da, db = (np.asarray(v) for v in b["edge_directions"])
    la, lb = b["edge_lengths_px"]
    amp = b["rough_amplitude_px"]
    centre = np.asarray(b["corner_xy_px"]) + 0.5 * (la - amp) * da + 0.5 * (lb - amp) * db
    heading = math.degrees(math.atan2(da[1], da[0]))
    exponent = float(round(rng.uniform(2.4, 2.8), 4))
    ribs, rib_amp = int(rng.integers(14, 22)), float(round(rng.uniform(0.015, 0.03), 4))
    c_mm = 0.42 * depth_mm

    def make(s):
        return SolidPhantom(((float(centre[0] * px), float(centre[1] * px), float(split_z_mm),
                              float(s * 0.5 * (la - amp) * px), float(s * 0.5 * (lb - amp) * px), float(c_mm),
                              float(heading), exponent, float(ribs), rib_amp),))

    def fits(ph):
        for nm in names:
            grid = _RunGrid(ph, width, height, pixel_size_um, placements[nm])
            ys, xs = np.nonzero(grid.sdf_px(split_z_mm) < 0.5)
            if xs.size == 0 or _inner_block_distance(blocks[nm], xs, ys).min() < FILL_MARGIN_PX:
                return False
        return True

    lo, hi = 0.3, 0.9  # at most 0.9 of the block's half-sides: ~65-70 % of its area
    if not fits(make(lo)):
        raise InputError(f"simulate: photos of {width}x{height} px are too small for the filled scenario")
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fits(make(mid)) else (lo, mid)
    return make(round(lo, 4))


def _place_helix(phantom, blocks: dict, placements: dict, setup: _Setup, *, rng: np.random.Generator):
    """Scenario "tube": a thin helical tube (radius ``THIN_TUBE_RADIUS_PX``, axis along Z)
    beside the fossil, at least 6 px from it in every plane and inside every run's block;
    ``None`` where there is no room.  Returns ``(points, radius_mm)`` for
    :attr:`Phantom.thin_tubes`."""
    width, height, n_slices, dz = setup.width, setup.height, setup.n_slices, setup.dz_mm
    px = setup.px_mm
    grid = _RunGrid(phantom, width, height, setup.pixel_size_um, None)
    body = np.zeros((height, width), bool)
    for j in range(n_slices):
        body |= grid.sdf_px(j * dz) < 1.0
    need = HELIX_RADIUS_PX + THIN_TUBE_RADIUS_PX + 6.0
    clear = ndimage.distance_transform_edt(~body) - need
    ys, xs = np.mgrid[0:height, 0:width].astype(float)
    room = np.full((height, width), np.inf)
    for nm in blocks:
        q = placements[nm].from_part_xy(np.stack([xs.ravel(), ys.ravel()], axis=1))
        d = _inner_block_distance(blocks[nm], q[:, 0], q[:, 1]).reshape(height, width)
        room = np.minimum(room, d - need - 2.0)
    score = np.minimum(clear, room)
    if score.max() < 0:
        return None
    # the best-centred spot: as far from the fossil as from the block's sides
    iy, ix = np.unravel_index(int(np.argmax(score)), score.shape)
    z0, z1 = (f * (n_slices - 1) * dz for f in HELIX_DEPTH)
    phase = float(rng.uniform(0, 2 * np.pi))
    t = np.linspace(0.0, 1.0, int(48 * HELIX_TURNS) + 1)
    ang = phase + 2 * np.pi * HELIX_TURNS * t
    pts = np.stack([(ix + HELIX_RADIUS_PX * np.cos(ang)) * px, (iy + HELIX_RADIUS_PX * np.sin(ang)) * px,
                    z0 + (z1 - z0) * t], axis=1)
    return (tuple(tuple(round(float(v), 9) for v in p) for p in pts), float(THIN_TUBE_RADIUS_PX * px))


def _thin_tube_truth(phantom, grid: _RunGrid, run: _RunSpec, truth: np.ndarray, dz_mm: float,
                     pixel_size_um: float, slice_spacing_um: float) -> tuple[dict, np.ndarray]:
    """The thin tube's own truth on one run: its mask per slice and figures (see
    :func:`simulate_run`)."""
    (pts, radii), = phantom.thin_tube_polylines()
    px = pixel_size_um / 1000.0
    y0, y1, x0, x1 = grid.box
    tube = np.zeros(truth.shape, bool)
    gaps = []
    for k in range(run.n):
        d = _polyline_sdf(grid.X, grid.Y, run.plane(k) * dz_mm, pts, radii)
        tube[k, y0:y1, x0:x1] = d < 0
        body = truth[k] & ~tube[k]
        if tube[k].any() and body.any():
            gaps.append(float(ndimage.distance_transform_edt(~body)[tube[k]].min()))
    length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    r = float(radii[0])
    run_xy = run.placement.from_part_xy(pts[:, :2] / px)
    run_k = (pts[:, 2] / dz_mm - run.plane0) / run.step
    info = {
        "radius_px": THIN_TUBE_RADIUS_PX, "radius_mm": r,
        "helix": {"radius_px": HELIX_RADIUS_PX, "turns": HELIX_TURNS,
                  "axis_xy_px_part": [float(pts[:, 0].mean() / px), float(pts[:, 1].mean() / px)]},
        "centreline_mm_part": pts.tolist(),
        "centreline_run_xyk": np.column_stack([run_xy, run_k]).tolist(),
        "length_mm": length,
        "volume_mm3": float(math.pi * r * r * length + 4.0 / 3.0 * math.pi * r**3),
        "volume_mm3_in_run_voxels": float(tube.sum() * px * px * slice_spacing_um / 1000.0),
        "slices_present": [int(k) for k in np.flatnonzero(tube.any(axis=(1, 2)))],
        "min_gap_px": float(min(gaps)) if gaps else None,
    }
    return info, tube


def _uneven_spec(rng, width: int, height: int) -> dict:
    """Scenario "uneven": a lamp-side lighting ramp and a strong vignette that change
    slowly from slice to slice (per-slice values: :func:`_uneven_slice`)."""
    direction = float(rng.uniform(0, 360))
    th = math.radians(direction)
    off = float(rng.uniform(0.1, 0.16))  # the hot spot lies on the bright side of the ramp (one lamp)
    return {"direction_deg": direction,
            "direction_turn_deg": float(rng.uniform(15, 30) * (1 if rng.random() < 0.5 else -1)),
            "amplitude": UNEVEN_GRADIENT, "amplitude_wobble": 0.08, "wobble_phase": float(rng.uniform(0, 2 * np.pi)),
            "vignette_strength": float(rng.uniform(0.42, 0.5)),
            "vignette_centre_xy_px": [float((width - 1) / 2 + off * width * math.cos(th)),
                                      float((height - 1) / 2 + off * height * math.sin(th))],
            "vignette_drift_xy_px": [float(rng.uniform(-0.06, 0.06) * width),
                                     float(rng.uniform(-0.06, 0.06) * height)]}


def _uneven_slice(u: dict, k: int, n: int) -> dict:
    t = k / max(n - 1, 1)
    return {"gradient_direction_deg": round(u["direction_deg"] + u["direction_turn_deg"] * t, 6),
            "gradient_amplitude": round(u["amplitude"] * (1 + u["amplitude_wobble"]
                                                         * math.sin(2 * math.pi * 0.7 * t + u["wobble_phase"])), 6),
            "vignette_strength": round(u["vignette_strength"], 6),
            "vignette_centre_xy_px": [round(c + d * t, 6)
                                      for c, d in zip(u["vignette_centre_xy_px"], u["vignette_drift_xy_px"],
                                                      strict=True)]}


def uneven_field(width: int, height: int, sl: dict) -> np.ndarray:
    """Multiplicative lighting ``(H, W)`` of one photo of scenario "uneven" (photo frame):
    ``(1 + A/2 * s) * (1 - V * rr)`` with ``s`` in -1..1 the position along the gradient
    direction between the frame's extreme corners (``A`` = ``gradient_amplitude``, the
    ramp's full range) and ``rr`` the squared distance from the vignette centre over a
    quarter of the squared frame diagonal (``V`` = ``vignette_strength``).

    Parameters
    ----------
    width, height : int
        Photo size in px.
    sl : dict
        One photo's lighting (``truth["uneven_lighting"]["per_slice"][k]``).
    """
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    th = math.radians(sl["gradient_direction_deg"])
    c, s = math.cos(th), math.sin(th)
    half = 0.5 * ((width - 1) * abs(c) + (height - 1) * abs(s))
    ramp = ((xs - (width - 1) / 2) * c + (ys - (height - 1) / 2) * s) / half
    vx, vy = sl["vignette_centre_xy_px"]
    rr = ((xs - vx) ** 2 + (ys - vy) ** 2) / (0.25 * (width * width + height * height))
    return ((1.0 + 0.5 * sl["gradient_amplitude"] * ramp) * (1.0 - sl["vignette_strength"] * rr)).astype(np.float32)


def lighting_field(truth: dict, slice_index: int) -> np.ndarray:
    """The uneven lighting of one photo of a scenario "uneven" run (see
    :func:`uneven_field`), from its truth."""
    sl = truth.get("uneven_lighting")
    if sl is None:
        raise InputError(f"simulate: run {truth.get('run')!r} (scenario {truth.get('scenario', 'demo')!r}) "
                         "has no uneven lighting truth")
    return uneven_field(int(truth["width"]), int(truth["height"]), sl["per_slice"][slice_index])


def _inner_radius(block: dict, centre_xy_px) -> float:
    """Radius (px) of the largest circle about ``centre_xy_px`` (ideal frame) that stays
    inside the block's rectangle less its rough amplitude, with 8 px to spare."""
    a, b = _block_coords(block, np.array(centre_xy_px[0]), np.array(centre_xy_px[1]))
    la, lb = block["edge_lengths_px"]
    rough = block["rough_amplitude_px"]
    return float(min(a, b, la - rough - a, lb - rough - b)) - 8.0


def _counterpart_placement(rng: np.random.Generator, setup: _Setup, scenario: str) -> Placement:
    """The counterpart turned over (mirrored) in its own block: turned 12-28 deg either way
    (2-6 deg for the block-filling fossil of scenario ``"filled"``, which cannot turn far
    in the other block) and shifted by up to 3 % of the frame."""
    width, height = setup.width, setup.height
    rot = float(rng.uniform(12, 28) * (1 if rng.random() < 0.5 else -1))
    tr = rng.uniform(-0.03, 0.03, 2) * [width, height]
    if scenario == "filled":
        rot = math.copysign(float(np.random.default_rng([setup.seed, 99, 2]).uniform(2.0, 6.0)), rot)
    return Placement(True, round(rot, 6), (round(float(tr[0]), 6), round(float(tr[1]), 6)),
                     ((width - 1) / 2.0, (height - 1) / 2.0), -1, -1)


def _room_for_fossil_px(blocks: dict, placements: dict, centre_part_px: np.ndarray) -> float:
    """Radius (px) the fossil may have about ``centre_part_px`` (part frame) so that it lies
    inside every run's block (see :func:`_inner_radius`); ``blocks`` in run order."""
    names = list(blocks)
    radius = _inner_radius(blocks[names[0]], centre_part_px)
    for nm in names[1:]:
        centre = placements[nm].from_part_xy(centre_part_px[None])[0]
        radius = min(radius, _inner_radius(blocks[nm], centre))
    return radius


def _trilobite(setup: _Setup, rng: np.random.Generator, *, fit_radius_px: float, centre_part_px,
               split_z_mm: float) -> Phantom:
    """The demo's phantom (see :func:`make_phantom`) for this simulation's sampling."""
    return make_phantom(width=setup.width, height=setup.height, n_slices=setup.n_slices,
                        pixel_size_um=setup.pixel_size_um, slice_spacing_um=setup.slice_spacing_um,
                        fit_radius_px=fit_radius_px, centre_px=tuple(centre_part_px), split_z_mm=split_z_mm,
                        rng=rng)


def _trilobite_with_thin_tube(setup: _Setup, rng: np.random.Generator, blocks: dict, placements: dict, *,
                              radius_px: float, centre_part_px, split_z_mm: float) -> Phantom:
    """Scenario "tube": the demo's fossil (drawn from ``rng``, as the demo draws it) with a
    thin helical tube beside it; where the helix does not fit, the fossil is drawn again
    from the same random state at 85, 72 or 60 % of ``radius_px``."""
    state = rng.bit_generator.state
    for shrink in (1.0, 0.85, 0.72, 0.6):  # the demo's fossil if the helix fits beside it
        if shrink < 1.0:
            rng.bit_generator.state = state
        phantom = _trilobite(setup, rng, fit_radius_px=shrink * radius_px,
                             centre_part_px=centre_part_px, split_z_mm=split_z_mm)
        tube = _place_helix(phantom, blocks, placements, setup, rng=np.random.default_rng([setup.seed, 99, 3]))
        if tube is not None:
            return replace(phantom, thin_tubes=(tube,))
    raise InputError(f"simulate: no room for the thin tube beside the fossil in {setup.width}x{setup.height} px")


def _thin_spines(phantom: Phantom, px_mm: float) -> tuple:
    """Scenario "spines": ``THIN_SPINES`` thin spines of radius ``THIN_SPINE_RADIUS_PX``,
    three on each side of the thorax, from inside the shell near its margin outwards and
    backwards (``THIN_SPINE_LENGTH`` of the body long), sinking towards the margin's depth
    so each crosses a few slices. Returns ``((points, radius_mm), ...)``."""
    L, wc, lc, lp, u_front, u_back, u_c, u_p = phantom._dims()
    H = phantom.height_mm
    out = []
    s = np.linspace(0.0, 1.0, 24)[:, None]
    for side in (-1.0, 1.0):
        for t in np.linspace(0.2, 0.8, THIN_SPINES // 2):
            u = float(u_p + t * (u_c - u_p))
            W = float(phantom.half_width(u))
            h, _ = phantom.dome(np.float32([u]), np.float32([side * 0.86 * W]))
            p0 = np.array([u, side * 0.86 * W, H * (0.5 - float(h[0]))])
            p2 = np.array([u - 0.25 * THIN_SPINE_LENGTH * L, side * (W + 0.95 * THIN_SPINE_LENGTH * L), 0.45 * H])
            p1 = 0.5 * (p0 + p2) + np.array([0.0, 0.0, 0.1 * H])
            local = (1 - s) ** 2 * p0 + 2 * s * (1 - s) * p1 + s * s * p2
            pts = np.stack(phantom.to_global(local[:, 0], local[:, 1], local[:, 2]), axis=1)
            out.append((tuple(tuple(round(float(v), 9) for v in p) for p in pts), float(THIN_SPINE_RADIUS_PX * px_mm)))
    return tuple(out)


def _trilobite_with_spines(setup: _Setup, rng: np.random.Generator, blocks: dict, placements: dict, *,
                           radius_px: float, centre_part_px, split_z_mm: float) -> Phantom:
    """Scenario "spines": the demo's fossil with six thin spines (:func:`_thin_spines`) and
    the thin helical tube of ``"tube"`` beside it; drawn smaller (from the same random
    state) until spines and helix fit inside every run's block."""
    state = rng.bit_generator.state
    for shrink in (0.8, 0.7, 0.6, 0.5, 0.42):
        rng.bit_generator.state = state
        phantom = _trilobite(setup, rng, fit_radius_px=shrink * radius_px,
                             centre_part_px=centre_part_px, split_z_mm=split_z_mm)
        phantom = replace(phantom, thin_spines=_thin_spines(phantom, setup.px_mm))
        if phantom.extent_mm() > radius_px * setup.px_mm:
            continue
        tube = _place_helix(phantom, blocks, placements, setup, rng=np.random.default_rng([setup.seed, 99, 3]))
        if tube is not None:
            return replace(phantom, thin_tubes=(tube,))
    raise InputError(f"simulate: no room for the spined fossil and its tube in {setup.width}x{setup.height} px; "
                     "use larger photos")


def _scenario_phantom(setup: _Setup, rng: np.random.Generator, scenario: str, blocks: dict, placements: dict, *,
                      radius_px: float, centre_part_px, split_z_mm: float) -> Phantom | SolidPhantom:
    """The fossil of a scenario: the demo's trilobite (also for ``"uneven"``), the
    block-filling solid of ``"filled"`` (after the trilobite's draws, so the streams stay
    as they were), the trilobite with a thin tube (``"tube"``) or with thin spines and a
    thin tube (``"spines"``)."""
    if scenario == "tube":
        return _trilobite_with_thin_tube(setup, rng, blocks, placements, radius_px=radius_px,
                                         centre_part_px=centre_part_px, split_z_mm=split_z_mm)
    if scenario == "spines":
        return _trilobite_with_spines(setup, rng, blocks, placements, radius_px=radius_px,
                                      centre_part_px=centre_part_px, split_z_mm=split_z_mm)
    phantom = _trilobite(setup, rng, fit_radius_px=radius_px, centre_part_px=centre_part_px, split_z_mm=split_z_mm)
    if scenario == "filled":
        phantom = _filled_phantom(blocks, placements, setup, split_z_mm=split_z_mm,
                                  rng=np.random.default_rng([setup.seed, 99, 4]))
    return phantom


def _run_planes(name: str, n_slices: int, j_s: int) -> tuple[int, int, int]:
    """``(n, plane0, step)`` of a run: its number of slices, the whole plane of its slice 0
    and +1/-1 (the part grinds towards +Z from plane ``j_s``, the counterpart towards -Z
    from plane ``j_s - 1``, a whole run from plane 0)."""
    if name == "part":
        return n_slices - j_s, j_s, 1
    if name == "counterpart":
        return j_s, j_s - 1, -1
    return n_slices, 0, 1


def _halo_slices(n: int, plane0: int, step: int, dz_mm: float, z_lo_mm: float, z_hi_mm: float) -> tuple[int, int]:
    """First and last slice of a run whose plane depth lies in ``z_lo_mm .. z_hi_mm`` (the
    fossil's body); the whole run where none does."""
    ks = [k for k in range(n) if z_lo_mm <= (plane0 + step * k) * dz_mm <= z_hi_mm] or list(range(n))
    return ks[0], ks[-1]


def _draw_halo(rr: np.random.Generator, phantom, placement: Placement, setup: _Setup, n: int, plane0: int,
               step: int, scenario: str) -> dict:
    """The reduction halo of a run: an ellipsoid in ``(x, y, slice)`` around part of the
    fossil (its cephalon side), within the slices that hold the fossil's body."""
    px, dz = setup.px_mm, setup.dz_mm
    L_px = phantom.length_mm / px
    u = float(rr.uniform(0.05, 0.3)) * phantom.length_mm
    v = float(rr.uniform(0.25, 0.45)) * phantom.length_mm * (1 if rr.random() < 0.5 else -1)
    gx, gy, _ = phantom.to_global(u, v, 0.0)
    hc = placement.from_part_xy(np.array([[gx / px, gy / px]]))[0]
    z_lo, z_hi = phantom.centre_mm[2] - 0.5 * phantom.height_mm, phantom.centre_mm[2] + 0.5 * phantom.height_mm
    ka, kb = _halo_slices(n, plane0, step, dz, z_lo, z_hi)
    hs = 0.45 if scenario == "filled" else 1.0  # (the filled fossil is ~2.5x the trilobite)
    return {"centre_xy_px": [float(hc[0]), float(hc[1])],
            "semi_axes_px": [float(hs * 0.3 * L_px), float(hs * 0.2 * L_px)],
            "angle_deg": float(rr.uniform(0, 180)),
            "centre_slice": float(ka + rr.uniform(0.35, 0.65) * (kb - ka)),
            "semi_axis_slices": float(max(2.0, 0.45 * (kb - ka + 1))),
            "strength": 0.0 if scenario == "spines" else 0.62}  # (the fidelity phantom: no halo)


def _run_spec(name: str, setup: _Setup, j_s: int, phantom, placement: Placement, block: dict,
              scenario: str) -> _RunSpec:
    """One run of a simulation: its planes, stray grains (clear of the fossil), halo,
    lighting drift and (scenario ``"uneven"``) uneven lighting, each from its own stream."""
    n, plane0, step = _run_planes(name, setup.n_slices, j_s)
    dz = setup.dz_mm
    rr = np.random.default_rng([setup.seed, RUN_INDEX[name], 2])
    grid = _RunGrid(phantom, setup.width, setup.height, setup.pixel_size_um, placement)
    planes = [(plane0 + step * k) * dz for k in np.linspace(0, n - 1, min(n, 12)).round().astype(int)]
    fp = _footprint(grid, planes, 6)
    grains = _place_grains(rr, block, fp, n, setup.width, setup.height)
    halo = _draw_halo(rr, phantom, placement, setup, n, plane0, step, scenario)
    uneven = _uneven_spec(np.random.default_rng([setup.seed, RUN_INDEX[name], 3]), setup.width, setup.height) \
        if scenario == "uneven" else None
    art = None
    if scenario == "artefacts":
        grains, halo, art = _artefact_layout(np.random.default_rng([setup.seed, RUN_INDEX[name], 4]), phantom, grid,
                                             run_planes=(n, plane0, step), setup=setup, block=block, halo=halo,
                                             placement=placement)
    return _RunSpec(name, RUN_INDEX[name], n, plane0, step, placement, RUN_CORNER[name], block,
                    grains, halo, _drift(rr), scenario, uneven, art)


def _layout(setup: _Setup, split: str, scenario: str = "demo"):
    """Phantom, runs (blocks, placements, grains, halo) for one simulation; returns
    ``(phantom, runs, j_s)`` (``j_s``: the whole plane where the part begins, 0 for a
    single run).  Scenario-only random draws come from their own streams, so ``"tube"``
    and ``"uneven"`` show the demo's fossil, blocks and jitter for the same seed."""
    rng = np.random.default_rng([setup.seed, 99])
    width, height = setup.width, setup.height
    j_s = setup.n_slices // 2 if split == "pair" else 0
    names = ["part", "counterpart"] if split == "pair" else ["whole"]
    blocks = {nm: _make_block(np.random.default_rng([setup.seed, RUN_INDEX[nm], 1]), width, height, RUN_CORNER[nm])
              for nm in names}
    centre_part = np.array([(width - 1) / 2, (height - 1) / 2]) + rng.uniform(-0.03, 0.03, 2) * [width, height]
    placements = {nm: Placement.identity(width, height) for nm in names}
    if split == "pair":
        placements["counterpart"] = _counterpart_placement(rng, setup, scenario)
    radius = _room_for_fossil_px(blocks, placements, centre_part)
    if radius < 10:
        raise InputError(f"simulate: photos of {width}x{height} px are too small for the phantom; use >= 120x100")
    dz = setup.dz_mm
    split_z = (j_s - 0.5) * dz if split == "pair" else (setup.n_slices / 2 - 0.5) * dz
    phantom = _scenario_phantom(setup, rng, scenario, blocks, placements, radius_px=radius,
                                centre_part_px=centre_part, split_z_mm=split_z)
    runs = [_run_spec(nm, setup, j_s, phantom, placements[nm], blocks[nm], scenario) for nm in names]
    return phantom, runs, j_s


# ============================================================================ entry


def _image_format(image_format: str) -> str:
    """The short, lower-case name of an image format (``".JPEG"`` -> ``"jpg"``)."""
    fmt = str(image_format).lower().lstrip(".")
    return "jpg" if fmt == "jpeg" else fmt


def _checked_request(*, split: str, image_format: str, n_slices: int, pixel_size_um: float,
                     slice_spacing_um: float, scenario: str) -> str:
    """Refuse a simulation that cannot be made (see :func:`simulate_run`); returns the
    image format's short name (:func:`_image_format`)."""
    if split not in ("pair", "none"):
        raise InputError(f"simulate: split must be 'pair' or 'none', not {split!r}")
    fmt = _image_format(image_format)
    if fmt not in IMAGE_FORMATS:
        raise InputError(f"simulate: image_format must be one of {', '.join(IMAGE_FORMATS)}, not {image_format!r}")
    if n_slices < (4 if split == "pair" else 2):
        raise InputError(f"simulate: n_slices={n_slices} is too few (need >= 4 for a pair)")
    if pixel_size_um <= 0 or slice_spacing_um <= 0:
        raise InputError("simulate: pixel_size_um and slice_spacing_um must be positive")
    if scenario not in SCENARIOS:
        raise InputError(f"simulate: scenario must be one of {', '.join(SCENARIOS)}, not {scenario!r}")
    if scenario == "blockface" and split != "none":
        raise InputError("simulate: scenario 'blockface' is one block-face run: set split: none")
    return fmt


def simulate_run(out_dir: Path, *, seed: int, n_slices: int, height: int, width: int, pixel_size_um: float,
                 slice_spacing_um: float, split: str = "pair", image_format: str = "bmp", scenario: str = "demo",
                 log: logging.Logger | None = None) -> None:
    """Simulate a serial-grinding run (or a part/counterpart pair) into ``out_dir``.

    Parameters
    ----------
    out_dir : Path
        Output folder (see *Outputs* in the module docstring for the layout).
    seed : int
        Random seed; equal seeds give byte-identical outputs.
    n_slices : int
        Slices of the whole nodule (a pair: part ``n - n//2``, counterpart ``n//2``).
    height, width : int
        Photo size in px.
    pixel_size_um, slice_spacing_um : float
        Sampling of the photos and of the grinding, in µm.
    split : {"pair", "none"}
        ``"pair"`` (part + counterpart) or ``"none"`` (one run ``whole``).
    image_format : {"bmp", "png", "jpg"}
        ``"bmp"`` (24-bit), ``"png"`` or ``"jpg"``.
    scenario : {"demo", "blockface", "filled", "tube", "uneven", "artefacts", "spines"}
        ``"demo"`` (default: the demo, byte-identical to what it always was) or one of the
        stacks real data looks like (issue #14), each with its own truth (see *Scenarios*
        in the module docstring); ``"blockface"`` needs ``split="none"``.
    log : logging.Logger, optional
        Receives the progress messages.

    Each run's ``truth/truth.json`` holds the keys listed under *truth.json* in the module
    docstring; every non-demo truth.json (and simulation.json) holds ``scenario``.

    Raises
    ------
    InputError
        An unknown split, image format or scenario, too few slices, a pixel size or slice
        spacing that is not positive, or photos too small for the phantom.
    """
    out_dir = Path(out_dir)
    log = log or logging.getLogger("grindstack.simulate")
    fmt = _checked_request(split=split, image_format=image_format, n_slices=n_slices, pixel_size_um=pixel_size_um,
                           slice_spacing_um=slice_spacing_um, scenario=scenario)
    setup = _Setup(seed, n_slices, height, width, pixel_size_um, slice_spacing_um, fmt)
    if scenario == "blockface":
        _simulate_blockface(out_dir, setup, log)
    else:
        _simulate_runs(out_dir, setup, split, scenario, log)


def _simulate_runs(out_dir: Path, setup: _Setup, split: str, scenario: str, log: logging.Logger) -> None:
    """The demo, and the scenarios photographed like it (all but ``"blockface"``): every
    run's photos and truth, ``whole_fossil.npz`` and ``simulation.json``."""
    t0 = time.time()
    phantom, runs, j_s = _layout(setup, split, scenario)
    truths = {run.name: _render_run(out_dir / run.name, run, phantom, setup, log) for run in runs}
    whole = _whole_fossil(phantom, setup, j_s, truths["part" if split == "pair" else "whole"])
    _write_npz(out_dir / "whole_fossil.npz", fossil=whole, first_part_slice=np.int64(-j_s))
    write_json(out_dir / "simulation.json", _simulation_json(setup, split, scenario, j_s, phantom, runs))
    log.info("simulated %s (%d slices, %dx%d px) in %.1f s", out_dir, setup.n_slices, setup.width, setup.height,
             time.time() - t0)


def _whole_fossil(phantom, setup: _Setup, j_s: int, part_truth: np.ndarray) -> np.ndarray:
    """The whole (unsplit) fossil in the part frame: the ``j_s`` whole planes below the
    split (none for a single run), then the part's truth."""
    if not j_s:
        return part_truth
    grid = _RunGrid(phantom, setup.width, setup.height, setup.pixel_size_um, None)
    below = np.stack([grid.sdf_px(j * setup.dz_mm) < 0 for j in range(j_s)])
    return np.concatenate([below, part_truth])


def _write_npz(path: Path, **arrays) -> None:
    """Write ``arrays`` as a compressed ``.npz`` (atomically)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)


def _setup_json(setup: _Setup) -> dict:
    """The sampling keys that open ``simulation.json``."""
    return {"seed": setup.seed, "n_slices": setup.n_slices, "height": setup.height, "width": setup.width,
            "pixel_size_um": setup.pixel_size_um, "slice_spacing_um": setup.slice_spacing_um}


def _ghost_json(strength: float) -> dict:
    """The translucency model (``ghost``) of the truth files."""
    return {"slices": list(GHOST_SLICES), "weights": list(GHOST_WEIGHTS), "strength": strength}


def _simulation_json(setup: _Setup, split: str, scenario: str, j_s: int, phantom, runs: list) -> dict:
    """``simulation.json`` of the demo and the scenarios photographed like it."""
    ps, dz = setup.pixel_size_um, setup.slice_spacing_um
    sim = {**_setup_json(setup), "split": split, "image_format": setup.image_format,
           "split_plane": j_s, "first_part_slice": -j_s,
           "phantom": _phantom_json(phantom),
           "runs": {r.name: {"n_slices": r.n, "whole_planes": {"first": r.plane0, "step": r.step},
                             "placement": r.placement.to_json(ps, dz), "corner": r.corner} for r in runs},
           "max_shift_px": MAX_SHIFT_PX, "max_angle_deg": MAX_ANGLE_DEG, "ghost": _ghost_json(GHOST_STRENGTH)}
    if scenario != "demo":
        sim["scenario"] = scenario
    return sim


def _photograph_run(ren: _Renderer, run: _RunSpec, setup: _Setup, photos: _PhotoLog,
                    log: logging.Logger) -> np.ndarray:
    """Photograph every slice of a run (each from its own random stream); returns the
    fossil truth, bool ``(n, H, W)``."""
    truth = np.zeros((run.n, setup.height, setup.width), bool)
    t0 = time.time()
    for k in range(run.n):
        rng = np.random.default_rng([setup.seed, run.index, k])
        jit = draw_jitter(rng, setup.width, setup.height)
        blur = round(float(rng.uniform(0.55, 0.95)), 4)
        img, g = ren.photo(k, jit, rng, blur)
        truth[k] = ren.coverage(k) > 0.5
        photos.write(k, img, jit, g, blur)
        ren.prune(k + 1)
        if (k + 1) % 20 == 0 or k + 1 == run.n:
            log.info("%s: %d/%d photos (%.1f s)", run.name, k + 1, run.n, time.time() - t0)
    return truth


def _truth_head(run: str, run_index: int, setup: _Setup, n: int, files: list, plane0: int, step: int) -> dict:
    """The keys that open every run's ``truth.json``."""
    return {"run": run, "run_index": run_index, "seed": setup.seed, "pixel_size_um": setup.pixel_size_um,
            "slice_spacing_um": setup.slice_spacing_um, "width": setup.width, "height": setup.height,
            "n_slices": n, "image_format": setup.image_format, "files": files,
            "whole_planes": {"first": plane0, "step": step}}


def _run_truth_json(run: _RunSpec, setup: _Setup, photos: _PhotoLog) -> dict:
    """``truth.json`` of a run of the demo (and of the scenarios photographed like it, less
    their own keys: :func:`_scenario_truth`)."""
    b = run.block
    info = {
        **_truth_head(run.name, run.index, setup, run.n, photos.files, run.plane0, run.step),
        "fiducial": {"corner": b["corner"], "corner_xy_px": b["corner_xy_px"],
                     "edge_directions": b["edge_directions"], "edge_lengths_px": b["edge_lengths_px"],
                     "tilt_deg": b["tilt_deg"]},
        "block": b, "stray_grains": run.grains, "halo": run.halo,
        "placement": run.placement.to_json(setup.pixel_size_um, setup.slice_spacing_um),
        "lighting": {"gain_rgb": photos.gains, "drift": run.drift}, "blur_sigma_px": photos.blurs,
        "max_shift_px": MAX_SHIFT_PX, "max_angle_deg": MAX_ANGLE_DEG, "ghost": _ghost_json(GHOST_STRENGTH),
    }
    if run.scenario != "demo":  # (the demo's truth stays as it always was)
        info["scenario"] = run.scenario
    return info


def _fill_truth(block: dict, fossil: np.ndarray) -> dict:
    """Scenario "filled": how much of the block the fossil fills on each slice (areas in
    px of the block and of the fossil ``(n, H, W)``, their ratio and its maximum)."""
    n, height, width = fossil.shape
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    blk = [int((block_distance(block, xs, ys, k)[0] > 0).sum()) for k in range(n)]
    fos = [int(v) for v in fossil.sum(axis=(1, 2))]
    return {"block_area_px": blk, "fossil_area_px": fos,
            "fraction": [round(f / max(a, 1), 6) for f, a in zip(fos, blk, strict=True)],
            "max_fraction": round(max(f / max(a, 1) for f, a in zip(fos, blk, strict=True)), 6)}


def _uneven_truth(uneven: dict, n: int, demo_vignette_centre: list) -> dict:
    """Scenario "uneven": the lighting model, its spec and its values on each of ``n`` slices."""
    return {
        "model": "photo = scene * gain_rgb * (1 + A/2 * s) * (1 - V * rr); see grindstack.simulate.uneven_field",
        "spec": uneven, "per_slice": [_uneven_slice(uneven, k, n) for k in range(n)],
        "replaces_vignette": {"strength": 0.14, "centre_xy_px": demo_vignette_centre,
                              "model": "1 - strength * rr (the demo's, same seed)"}}


def _thin_spines_truth(phantom: Phantom, run: _RunSpec, setup: _Setup) -> dict:
    """Scenario "spines": the thin spines' radius and centrelines (mm, part frame; and
    ``(x, y, k)`` of this run)."""
    px, dz = setup.px_mm, setup.dz_mm
    lines = []
    for pts, _ in phantom.thin_spine_polylines():
        xy = run.placement.from_part_xy(pts[:, :2] / px)
        lines.append({"centreline_mm_part": pts.tolist(),
                      "centreline_run_xyk": np.column_stack([xy, (pts[:, 2] / dz - run.plane0) / run.step]).tolist()})
    return {"radius_px": THIN_SPINE_RADIUS_PX, "radius_mm": THIN_SPINE_RADIUS_PX * px, "count": len(lines),
            "spines": lines}


def _scenario_truth(run: _RunSpec, ren: _Renderer, fossil: np.ndarray, setup: _Setup, tdir: Path) -> dict:
    """The truth keys of a scenario run (none for the demo); scenario ``"tube"`` also
    writes ``truth/thin_tube.npz``."""
    if run.scenario == "filled":
        return {"fill": _fill_truth(run.block, fossil)}
    if run.scenario in ("tube", "spines"):
        tinfo, tube = _thin_tube_truth(ren.grid.phantom, ren.grid, run, fossil, ren.dz_mm, setup.pixel_size_um,
                                       setup.slice_spacing_um)
        _write_npz(tdir / "thin_tube.npz", tube=tube)
        if run.scenario == "spines":
            return {"thin_tube": tinfo, "thin_spines": _thin_spines_truth(ren.grid.phantom, run, setup)}
        return {"thin_tube": tinfo}
    if run.uneven is not None:
        return {"uneven_lighting": _uneven_truth(run.uneven, run.n, ren.vignette_centre)}
    if run.scenario == "artefacts":
        return _artefact_truth(ren, run, tdir)
    return {}


def _render_run(run_dir: Path, run: _RunSpec, phantom, setup: _Setup, log: logging.Logger) -> np.ndarray:
    """Photograph one run and write its truth files; returns its fossil truth."""
    ren = _Renderer(run, phantom, seed=setup.seed, width=setup.width, height=setup.height,
                    pixel_size_um=setup.pixel_size_um, slice_spacing_um=setup.slice_spacing_um)
    photos = _PhotoLog(run_dir, setup.image_format)
    truth = _photograph_run(ren, run, setup, photos, log)
    tdir = photos.write_truth(truth)
    info = _run_truth_json(run, setup, photos)
    info.update(_scenario_truth(run, ren, truth, setup, tdir))
    write_json(tdir / "truth.json", info)
    return truth


# ============================================================================ scenario "artefacts"

ART_HALO_KEEP = 0.40  # share of its contrast the fossil keeps in the halo's core
ART_HALO_LOST_AMOUNT = 0.35  # truth "halo_lost": fossil bleached at least this much (keeps < 65 % of its contrast)
ART_GHOST_CONTRAST = (0.40, 0.27, 0.15)  # the fossil 1, 2, 3 slices beneath: share of its contrast that shows
ART_GHOST_SIGMA_PX = (0.6, 0.9, 1.2)
ART_GHOST_TRUTH_MIN = 0.25  # truth "ghost": matrix darkened by ghosts by at least this share of the contrast
ART_PYRITE_RGB = np.array([0.13, 0.14, 0.19], np.float32)  # dark, slightly bluish pyrite
ART_GRAIN_RADIUS_PX = (1.5, 3.5)
ART_GRAIN_PX_PER = 6000.0  # one grain per this many px of photo (at least 8)
ART_TOUCHING = 0.25  # share of the grains that touch the fossil


def _art_region(phantom, placement: Placement, px: float, u: float, v: float, axes: tuple, angle: float) -> dict:
    """An ellipse in the run's ideal frame about the fossil's point ``(u, v)`` (shares of its length)."""
    L = phantom.length_mm
    gx, gy, _ = phantom.to_global(u * L, v * L, 0.0)
    c = placement.from_part_xy(np.array([[gx / px, gy / px]]))[0]
    return {"centre_xy_px": [float(c[0]), float(c[1])],
            "semi_axes_px": [float(axes[0] * L / px), float(axes[1] * L / px)], "angle_deg": float(angle)}


def _art_matrix_grains(rng, block, fp, n_grains: int, n_run: int, shape) -> list:
    """Pyrite grains in the matrix, clear of the fossil, each on 1-2 slices."""
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    cand = np.flatnonzero(((block_distance(block, xs, ys, 0)[0] > 12) & ~fp).ravel())
    grains = []
    for _ in range(n_grains if cand.size else 0):
        i = int(cand[rng.integers(cand.size)])
        k0 = int(rng.integers(0, n_run))
        grains.append({"centre_xy_px": [float(xs.ravel()[i]) + round(float(rng.uniform(-0.5, 0.5)), 3),
                                        float(ys.ravel()[i]) + round(float(rng.uniform(-0.5, 0.5)), 3)],
                       "radius_px": round(float(rng.uniform(*ART_GRAIN_RADIUS_PX)), 3),
                       "slices": [k0, min(n_run - 1, k0 + int(rng.integers(0, 2)))], "touching": False})
    return grains


def _art_touching_grains(rng, grid: _RunGrid, block, n_grains: int, run_planes, dz_mm: float) -> list:
    """Pyrite grains touching the fossil on one slice each: the disc's centre lies its
    radius (+-0.3 px) from the fossil's surface, within ``radius + 1.5`` px of a fossil pixel."""
    n, plane0, step = run_planes
    ys, xs = np.mgrid[0:grid.shape[0], 0:grid.shape[1]].astype(np.float32)
    inside = block_distance(block, xs, ys, 0)[0] > 12
    grains = []
    for _ in range(n_grains):
        r = round(float(rng.uniform(*ART_GRAIN_RADIUS_PX)), 3)
        for _try in range(8):
            k = int(rng.integers(0, n))
            sdf = grid.sdf_px((plane0 + step * k) * dz_mm)
            gap = ndimage.distance_transform_edt(sdf >= 0)  # to the nearest fossil pixel (not a sub-px tube)
            cand = np.flatnonzero(((np.abs(sdf - r) < 0.3) & (gap <= r + 1.5)).ravel() & inside.ravel())
            if cand.size:
                i = int(cand[rng.integers(cand.size)])
                grains.append({"centre_xy_px": [float(xs.ravel()[i]), float(ys.ravel()[i])], "radius_px": r,
                               "slices": [k, k], "touching": True})
                break
    return grains


def _artefact_layout(rng, phantom, grid: _RunGrid, *, run_planes, setup: _Setup, block: dict, halo: dict,
                     placement: Placement):
    """Scenario "artefacts": the run's pyrite grains, its strong reduction halo (over the
    fossil's cephalon side, the fossil keeping ``ART_HALO_KEEP`` of its contrast in its
    core) and its translucent region (over the pygidium side); returns ``(grains, halo, art)``."""
    n, plane0, step = run_planes
    side = 1.0 if rng.random() < 0.5 else -1.0
    halo = {**_art_region(phantom, placement, setup.px_mm, 0.28, 0.12 * side, (0.42, 0.30), rng.uniform(0, 180)),
            "centre_slice": halo["centre_slice"], "semi_axis_slices": float(max(3.0, 1.6 * halo["semi_axis_slices"])),
            "strength": 1.0 - ART_HALO_KEEP, "model": "uniform"}
    art = {"translucent": _art_region(phantom, placement, setup.px_mm, -0.30, -0.10 * side, (0.40, 0.32),
                                      rng.uniform(0, 180)),
           "ghost_contrast": list(ART_GHOST_CONTRAST), "ghost_sigma_px": list(ART_GHOST_SIGMA_PX)}
    planes = [(plane0 + step * k) * setup.dz_mm for k in np.linspace(0, n - 1, min(n, 12)).round().astype(int)]
    n_all = max(8, round(setup.width * setup.height / ART_GRAIN_PX_PER))
    n_touch = round(ART_TOUCHING * n_all)
    grains = _art_matrix_grains(rng, block, _footprint(grid, planes, 6), n_all - n_touch, n, grid.shape)
    grains += _art_touching_grains(rng, grid, block, n_touch, run_planes, setup.dz_mm)
    return grains, halo, art


def _ellipse_weight(region: dict, xs, ys, edge: float = 0.25) -> np.ndarray:
    """1 inside the ellipse ``region``, fading to 0 over ``edge`` (share of its radius) outside."""
    rho = _halo_rho({**region, "centre_slice": 0.0, "semi_axis_slices": 1.0}, xs, ys, 0)
    t = np.clip((1.0 + edge - rho) / edge, 0, 1)
    return (t * t * (3 - 2 * t)).astype(np.float32)


def _art_halo_amount(halo: dict, xs, ys, k: int) -> np.ndarray:
    """How much the halo bleaches each pixel of slice ``k`` (matrix and fossil alike): its
    strength inside the ellipsoid, fading out to normalised radius 1.3."""
    hal = np.clip((1.3 - _halo_rho(halo, xs, ys, k)) / 0.3, 0, 1)
    return (hal * hal * (3 - 2 * hal) * halo["strength"]).astype(np.float32)


def _art_ghost(ren: _Renderer, k: int) -> np.ndarray:
    """Share of the fossil's contrast that the fossil 1-3 slices beneath shows on slice ``k``."""
    keep = np.ones((ren.H, ren.W), np.float32)
    for d, (c, s) in enumerate(zip(ART_GHOST_CONTRAST, ART_GHOST_SIGMA_PX, strict=True), start=1):
        keep *= 1.0 - c * ndimage.gaussian_filter(ren.coverage(k + d), s, truncate=3.0)
    return 1.0 - keep


def _art_grain_cover(grains: list, k: int, xs, ys) -> np.ndarray:
    """Anti-aliased coverage (0..1) of the pyrite grains on slice ``k``."""
    out = np.zeros(xs.shape, np.float32)
    for g in grains:
        if g["slices"][0] <= k <= g["slices"][1]:
            d = np.hypot(xs - g["centre_xy_px"][0], ys - g["centre_xy_px"][1]) - g["radius_px"]
            out = np.maximum(out, np.clip(0.5 - d, 0, 1))
    return out


def _artefact_slice(ren: _Renderer, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Float RGB (H, W, 3) of ideal slice ``k`` of scenario "artefacts" and its fossil truth;
    notes the slice's truth masks (halo-lost fossil, ghost, grain) in ``ren.art_masks``."""
    run, tex, xs, ys = ren.run, ren.tex, ren.xs, ren.ys
    cov = ren.coverage(k)
    stain, blotch, mottle, grain, crystal = (tex.field(nm, k) for nm in ("stain", "blotch", "mottle", "grain",
                                                                         "crystal"))
    lum = 1.0 + 0.035 * stain + 0.035 * blotch + 0.03 * mottle + 0.045 * grain
    iron = 0.6 * np.clip(0.7 * stain + 0.5 * blotch - 0.3, 0, None)
    rgb = MATRIX_RGB * lum[:, :, None] + iron[:, :, None] * STAIN_RGB
    ghost = _ellipse_weight(run.artefacts["translucent"], xs, ys) * _art_ghost(ren, k)
    rgb += ghost[:, :, None] * (FOSSIL_RGB - rgb)
    rgb += cov[:, :, None] * (FOSSIL_RGB * (1.0 + 0.13 * crystal + 0.05 * mottle)[:, :, None] - rgb)
    pyrite = _art_grain_cover(run.grains, k, xs, ys)
    rgb += pyrite[:, :, None] * (ART_PYRITE_RGB * (1 + 0.1 * crystal[:, :, None]) - rgb)
    amount = _art_halo_amount(run.halo, xs, ys, k)
    rgb += amount[:, :, None] * (BLEACH_RGB * (1 + 0.02 * mottle[:, :, None]) - rgb)
    dist, rough = block_distance(run.block, xs, ys, k)
    rind = 0.45 * np.exp(-np.clip(rough, 0, None) / 5.0)
    rgb += rind[:, :, None] * (RIND_RGB * (1 + 0.05 * blotch[:, :, None]) - rgb)
    rgb = ren.resin + np.clip(0.5 + dist, 0.0, 1.0)[:, :, None] * (rgb - ren.resin)
    truth = cov > 0.5
    inside = dist > 0
    masks = getattr(ren, "art_masks", {})
    apart = ~ndimage.binary_dilation(cov > 0, np.ones((3, 3), bool))  # the fossil's own blurred edge is no ghost
    masks[k] = (truth & (amount >= ART_HALO_LOST_AMOUNT) & inside,
                apart & (pyrite <= 0.5) & (ghost >= ART_GHOST_TRUTH_MIN) & inside, ~truth & (pyrite > 0.5) & inside)
    ren.art_masks = masks
    return rgb, truth


def artefact_masks(run_dir: Path) -> dict[str, np.ndarray]:
    """Scenario "artefacts": the per-voxel truth masks of a run, bool ``(n, H, W)`` in its
    ideal frame: ``halo_lost`` (fossil the halo bleaches by >= ``ART_HALO_LOST_AMOUNT``),
    ``ghost`` (matrix that the fossil beneath darkens by >= ``ART_GHOST_TRUTH_MIN`` of the
    fossil's contrast) and ``grain`` (pyrite grains, less the fossil they touch)."""
    with np.load(Path(run_dir) / "truth" / "artefacts.npz") as z:
        return {nm: z[nm] for nm in ("halo_lost", "ghost", "grain")}


def _artefact_truth(ren: _Renderer, run: _RunSpec, tdir: Path) -> dict:
    """Scenario "artefacts": writes ``truth/artefacts.npz`` (:func:`artefact_masks`) and
    returns the truth key ``artefacts`` (the model and the masks' voxel counts)."""
    names = ("halo_lost", "ghost", "grain")
    stacks = {nm: np.stack([ren.art_masks[k][i] for k in range(run.n)]) for i, nm in enumerate(names)}
    _write_npz(tdir / "artefacts.npz", **stacks)
    return {"artefacts": {**run.artefacts, "halo_keep": ART_HALO_KEEP, "halo_lost_amount": ART_HALO_LOST_AMOUNT,
                          "ghost_truth_min": ART_GHOST_TRUTH_MIN, "pyrite_rgb": [float(v) for v in ART_PYRITE_RGB],
                          "grains_touching": sum(bool(g["touching"]) for g in run.grains),
                          "voxels": {nm: int(a.sum()) for nm, a in stacks.items()}}}


# ============================================================================ scenario "blockface"

BF_MAX_SHIFT_PX = 3.0
BF_MAX_ANGLE_DEG = 0.4
BF_CARD_MOVE_PX = 4.0  # the card moves up to this much from photo to photo (plus up to 1.5 deg)
BF_EMBED_RGB = np.array([0.87, 0.90, 0.96], np.float32)  # clear, white-bluish (ice-like) embedding
BF_RIM_RGB = np.array([0.62, 0.67, 0.74], np.float32)
BF_SURROUND_RGB = np.array([0.28, 0.29, 0.32], np.float32)  # the stage around the block
BF_PINK_RGB = np.array([0.88, 0.52, 0.57], np.float32)
BF_RED_RGB = np.array([0.70, 0.17, 0.22], np.float32)
BF_WHITE_RGB = np.array([0.92, 0.74, 0.77], np.float32)
BF_CARD_RGB = np.array([0.97, 0.97, 0.95], np.float32)
BF_INK_RGB = np.array([0.10, 0.10, 0.16], np.float32)
BF_BORDER_FACTOR = 0.06  # the dark photo-frame border: light times this
BF_GHOST_STRENGTH = 0.35
BF_OUTLINE_SAMPLES = 4096
CHANNELS = ("red", "green", "blue")


def blockface_block_distance(block: dict, xs, ys, k: int) -> np.ndarray:
    """Radial distance (px, positive inside) to the rough, curved outline of a
    block-face scenario's embedding block on slice ``k`` (ideal frame): the outline is the
    superellipse ``(|x/a|^n + |y/b|^n)^(1/n) = r(phi, k)`` in the block's tilted axes, with
    ``r = 1 + sum amp * cos(m * phi + phase + rate * k)`` over ``harmonics`` ``[m, amp,
    phase, rate]`` (``phi`` the polar angle of ``(x/a, y/b)``; ``r`` is sampled at
    ``BF_OUTLINE_SAMPLES`` angles and interpolated linearly).

    Parameters
    ----------
    block : dict
        A block-face block (``truth["block"]``, ``kind: "blockface"``).
    xs, ys : ndarray
        Pixel coordinates (ideal frame, px).
    k : int
        Slice (the outline's harmonics drift with ``rate * k``).
    """
    cx, cy = block["centre_xy_px"]
    a, b = block["semi_axes_px"]
    n = block["exponent"]
    t = math.radians(block["tilt_deg"])
    dx, dy = np.asarray(xs, np.float64) - cx, np.asarray(ys, np.float64) - cy
    x = (dx * math.cos(t) + dy * math.sin(t)) / a
    y = (-dx * math.sin(t) + dy * math.cos(t)) / b
    rho = np.maximum((np.abs(x) ** n + np.abs(y) ** n) ** (1.0 / n), 1e-9)
    phi = np.arctan2(y, x)
    table = np.linspace(-np.pi, np.pi, BF_OUTLINE_SAMPLES + 1)
    rt = np.ones_like(table)
    for m, amp, phase, rate in block["harmonics"]:
        rt += amp * np.cos(m * table + phase + rate * k)
    r = np.interp(phi, table, rt)
    return (np.hypot(dx, dy) * (r / rho - 1.0)).astype(np.float32)


def block_mask(truth: dict, slice_index: int) -> np.ndarray:
    """Bool ``(H, W)`` mask (ideal frame) of the block on one slice, for every scenario."""
    h, w = int(truth["height"]), int(truth["width"])
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    if truth["block"].get("kind") == "blockface":
        return blockface_block_distance(truth["block"], xs, ys, slice_index) > 0
    return block_distance(truth["block"], xs, ys, slice_index)[0] > 0


def card_mask(truth: dict, slice_index: int, frame: str = "photo") -> np.ndarray:
    """Bool ``(H, W)`` mask of the numbered card of a block-face run on one photo, in the
    ``"photo"`` frame (where it is seen) or the ``"ideal"`` frame (before the camera
    jitter).

    Parameters
    ----------
    truth : dict
        The run's truth (:func:`load_truth`).
    slice_index : int
        The photo (0-based).
    frame : {"photo", "ideal"}
        Where the mask is drawn.
    """
    card = truth.get("card")
    if card is None:
        raise InputError(f"simulate: run {truth.get('run')!r} (scenario {truth.get('scenario', 'demo')!r}) "
                         "has no numbered card")
    h, w = int(truth["height"]), int(truth["width"])
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    key = "centre_photo_xy_px" if frame == "photo" else "centre_xy_px"
    cx, cy = card[key][slice_index]
    ang = card["angle_deg"][slice_index] + (card["photo_angle_offset_deg"][slice_index] if frame == "photo" else 0)
    t = math.radians(ang)
    u = (xs - cx) * math.cos(t) + (ys - cy) * math.sin(t)
    v = -(xs - cx) * math.sin(t) + (ys - cy) * math.cos(t)
    cw, ch = card["size_px"]
    return (np.abs(u) <= cw / 2) & (np.abs(v) <= ch / 2)


def _card_patch(text: str, cw: int, ch: int, rng) -> np.ndarray:
    """RGB ``(ch, cw, 3)`` of the white card with ``text`` in dark, slanted digits."""
    scale = max(1, int(round(0.55 * ch / 7)))
    m = text_mask(text, scale).astype(np.float32)
    while m.shape[1] > cw - 6 and scale > 1:
        scale -= 1
        m = text_mask(text, scale).astype(np.float32)
    pad = 4 * scale
    m = np.pad(m, pad)
    shear = float(rng.uniform(-0.25, 0.05))  # hand-written: slanted and a little uneven
    rot = math.radians(float(rng.uniform(-4, 4)))
    c0 = np.array(m.shape, float) / 2
    mat = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]]) @ np.array([[1, 0], [shear, 1]])
    m = ndimage.affine_transform(m, mat, offset=c0 - mat @ c0, order=1)
    m = ndimage.gaussian_filter(m, 0.45 * scale)
    m = np.clip(1.6 * m, 0, 1)
    patch = np.ones((ch, cw), np.float32) * 0.0
    oy = (ch - m.shape[0]) // 2 + int(rng.integers(-1, 2))
    ox = (cw - m.shape[1]) // 2 + int(rng.integers(-2, 3))
    y0, x0 = max(0, oy), max(0, ox)
    y1, x1 = min(ch, oy + m.shape[0]), min(cw, ox + m.shape[1])
    patch[y0:y1, x0:x1] = m[y0 - oy:y1 - oy, x0 - ox:x1 - ox]
    return BF_CARD_RGB + patch[:, :, None] * (BF_INK_RGB - BF_CARD_RGB)


def _draw_small_jitter(rng: np.random.Generator, width: int, height: int) -> Rigid:
    a = round(float(rng.uniform(-BF_MAX_ANGLE_DEG, BF_MAX_ANGLE_DEG)), 6)
    dx = round(float(rng.uniform(-BF_MAX_SHIFT_PX, BF_MAX_SHIFT_PX)), 6)
    dy = round(float(rng.uniform(-BF_MAX_SHIFT_PX, BF_MAX_SHIFT_PX)), 6)
    return Rigid(a, dx, dy, ((width - 1) / 2.0, (height - 1) / 2.0))


def _frame_border_px(width: int, height: int) -> int:
    """Width (px) of the dark photo-frame border of a block-face photo: 4 % of its short
    side, at least 4 px."""
    return max(4, int(round(0.04 * min(width, height))))


def _card_centre_xy_px(width: int, height: int, border_px: int, card_size_px: tuple[int, int],
                       top: bool) -> list[float]:
    """Where the numbered card sits (ideal frame, px): right of the block, 3 % of the width
    inside the frame border, 7 % of the height below its top edge (``top``) or above its
    bottom edge."""
    cw, ch = card_size_px
    return [float(width - 1 - border_px - 0.03 * width - cw / 2),
            float(border_px + 0.07 * height + ch / 2 if top else height - 1 - border_px - 0.07 * height - ch / 2)]


def _blockface_outline(rng: np.random.Generator, width: int, height: int) -> dict:
    """The embedding block of a block-face run before it is fitted into the frame: a
    tilted superellipse left of centre with rough, curved sides (harmonics 2-4 and a
    fading series up to 48; see :func:`blockface_block_distance`)."""
    harmonics = [[m, float(rng.uniform(0.02, 0.04)), float(rng.uniform(0, 2 * np.pi)),
                  float(rng.normal(0, 0.01))] for m in (2, 3, 4)]
    harmonics += [[m, float(0.012 * (5.0 / m) ** 0.8 * abs(rng.normal(0.0, 1.0))), float(rng.uniform(0, 2 * np.pi)),
                   float(rng.normal(0, 0.04))] for m in range(5, 49)]
    return {"kind": "blockface",
            "centre_xy_px": [float(0.40 * (width - 1) + rng.uniform(-0.02, 0.02) * width),
                             float((height - 1) / 2 + rng.uniform(-0.03, 0.03) * height)],
            "semi_axes_px": [float(0.28 * width * (1 + rng.uniform(-0.03, 0.03))),
                             float(0.38 * height * (1 + rng.uniform(-0.03, 0.03)))],
            "exponent": float(rng.uniform(2.1, 2.6)), "tilt_deg": float(rng.uniform(-8, 8)),
            "harmonics": harmonics, "outline": "rough and curved (no straight polished faces)"}


def _keep_out_mask(width: int, height: int, border_px: int, card_centre_xy_px, card_size_px) -> np.ndarray:
    """Bool ``(H, W)``: where the block must not reach, so that it stays inside the frame
    border after the camera jitter and clear of the (moving) card, with 6 px to spare."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    edge = np.minimum(np.minimum(xs, width - 1 - xs), np.minimum(ys, height - 1 - ys))
    keep_out = edge < border_px + BF_MAX_SHIFT_PX + 6
    card_r = 0.5 * math.hypot(*card_size_px) + BF_CARD_MOVE_PX + 6
    keep_out |= np.hypot(xs - card_centre_xy_px[0], ys - card_centre_xy_px[1]) < card_r
    return keep_out


def _shrink_block_to_fit(block: dict, keep_out: np.ndarray, slices: list[int]) -> dict:
    """The block with its semi-axes shrunk by 4 % at a time (at most 20 times) until it
    stays out of ``keep_out`` on every one of ``slices``."""
    height, width = keep_out.shape
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    block = dict(block)
    for _ in range(20):
        if not any((blockface_block_distance(block, xs, ys, k) > 0)[keep_out].any() for k in slices):
            return block
        block["semi_axes_px"] = [0.96 * v for v in block["semi_axes_px"]]
    raise InputError(f"simulate: photos of {width}x{height} px leave no room for the blockface block")


def _blockface_specimen(scale: float, centre_px, heading_deg: float, s_min_px: float, setup: _Setup) -> SolidPhantom:
    """The block-face specimen at ``scale``: a large solid body (semi-axes 0.75 and 0.5 of
    ``scale * s_min_px``) with a head towards ``heading_deg``, spanning most of the depth."""
    px, dz = setup.px_mm, setup.dz_mm
    depth = setup.n_slices * dz
    zc = (setup.n_slices - 1) / 2 * dz
    h = math.radians(heading_deg)
    a, b = 0.75 * scale * s_min_px, 0.5 * scale * s_min_px
    hx, hy = centre_px + 0.62 * a * np.array([math.cos(h), math.sin(h)])
    return SolidPhantom((
        (float(centre_px[0] * px), float(centre_px[1] * px), float(zc), float(a * px), float(b * px),
         float(0.46 * depth), heading_deg, 2.2, 3.0, 0.05),
        (float(hx * px), float(hy * px), float(zc + 0.05 * depth), float(0.55 * a * px), float(0.72 * b * px),
         float(0.34 * depth), heading_deg, 2.0, 0.0, 0.0)))


def _specimen_footprint(phantom, setup: _Setup) -> np.ndarray:
    """Bool ``(H, W)``: where the specimen comes within 1 px on up to 16 planes through the run."""
    grid = _RunGrid(phantom, setup.width, setup.height, setup.pixel_size_um, None)
    union = np.zeros((setup.height, setup.width), bool)
    for z in np.linspace(0, (setup.n_slices - 1) * setup.dz_mm, min(setup.n_slices, 16)):
        union |= grid.sdf_px(float(z)) < 1.0
    return union


def _fit_specimen(block: dict, centre_px, heading_deg: float, setup: _Setup, slices: list[int]) -> SolidPhantom:
    """The largest block-face specimen (scale 1.0 down to 0.5 in 0.05 steps) that stays
    6 px inside the block on every one of ``slices``."""
    ys, xs = np.mgrid[0:setup.height, 0:setup.width].astype(np.float32)
    inside = [blockface_block_distance(block, xs, ys, k) > 6 for k in slices]
    s_min = min(block["semi_axes_px"])
    for s in np.linspace(1.0, 0.5, 11):
        ph = _blockface_specimen(float(s), centre_px, heading_deg, s_min, setup)
        union = _specimen_footprint(ph, setup)
        if all(not (union & ~ins).any() for ins in inside):
            return ph
    raise InputError(f"simulate: photos of {setup.width}x{setup.height} px leave no room for the blockface specimen")


def _blockface_layout(setup: _Setup) -> dict:
    """Block, card, specimen and lighting drift of a block-face run (one run, ``whole``)."""
    rng = np.random.default_rng([setup.seed, 99, 1])
    width, height = setup.width, setup.height
    border = _frame_border_px(width, height)
    cw, ch = int(round(0.17 * width)), int(round(0.13 * height))
    if cw < 24 or ch < 14:
        raise InputError(f"simulate: photos of {width}x{height} px are too small for the blockface scenario; "
                         "use >= 160x120")
    card_c = _card_centre_xy_px(width, height, border, (cw, ch), top=bool(rng.random() < 0.5))
    card_angle = float(rng.uniform(-4, 4))
    ks = sorted(set(np.linspace(0, setup.n_slices - 1, min(setup.n_slices, 10)).round().astype(int).tolist()))
    # keep the block clear of the card and inside the frame (after the camera jitter)
    block = _shrink_block_to_fit(_blockface_outline(rng, width, height),
                                 _keep_out_mask(width, height, border, card_c, (cw, ch)), ks)
    # the specimen: a large solid body with a head, filling most of the block's middle
    heading = float(block["tilt_deg"] + 90 + rng.uniform(-25, 25))
    c0 = np.array(block["centre_xy_px"]) + rng.uniform(-0.04, 0.04, 2) * min(block["semi_axes_px"])
    ph = _fit_specimen(block, c0, heading, setup, ks)
    return {"phantom": ph, "block": block, "border_px": border, "card_size_px": [cw, ch], "card_centre_xy_px": card_c,
            "card_angle_deg": card_angle, "drift": _drift(rng)}


class _Coverage:
    """Anti-aliased fossil coverage (0..1, float32 ``(H, W)``) of the whole planes of a
    single run (plane ``k`` at depth ``k * dz_mm``), cached until pruned."""

    def __init__(self, grid: _RunGrid, dz_mm: float):
        self.grid, self.dz_mm = grid, dz_mm
        self.cache: dict = {}

    def __call__(self, k: int) -> np.ndarray:
        if k not in self.cache:
            self.cache[k] = np.clip(0.5 - self.grid.sdf_px(k * self.dz_mm), 0.0, 1.0).astype(np.float32)
        return self.cache[k]

    def prune(self, k: int) -> None:
        """Forget the planes before ``k``."""
        for key in [q for q in self.cache if q < k]:
            del self.cache[key]


@dataclass(frozen=True)
class _BlockfaceStage:
    """What every photo of a block-face run shares: its layout (:func:`_blockface_layout`),
    the ideal-frame pixel coordinates, the stage around the block, the vignette with the
    dark frame border, the specimen's coverage and the texture fields."""

    layout: dict
    xs: np.ndarray
    ys: np.ndarray
    surround: np.ndarray
    vignette: np.ndarray
    coverage: _Coverage
    texture: _Texture


def _stage_surround(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """Float RGB ``(H, W, 3)`` of the dark, faintly mottled stage around the block."""
    return (BF_SURROUND_RGB * (1 + 0.12 * _smooth_noise(rng, (height, width), 30.0))[:, :, None]
            + 0.015 * _smooth_noise(rng, (height, width), 1.2)[:, :, None]).astype(np.float32)


def _frame_border_factor(width: int, height: int, border_px: int) -> np.ndarray:
    """``(H, W)`` light factor of the dark photo-frame border: ``BF_BORDER_FACTOR`` on the
    outer ``border_px`` pixels of each side, 1 inside (1 px linear ramp)."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    edge = np.minimum(np.minimum(xs, width - 1 - xs), np.minimum(ys, height - 1 - ys))
    return BF_BORDER_FACTOR + (1 - BF_BORDER_FACTOR) * np.clip(edge - border_px + 1.0, 0.0, 1.0)


def _framed_vignette(rng: np.random.Generator, width: int, height: int, border_px: int) -> np.ndarray:
    """The block-face photos' fixed light factor ``(H, W)``: a weak vignette (0.10) about a
    centre up to 5 % off the frame's, times the frame border."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    vc = np.array([(width - 1) / 2, (height - 1) / 2]) + rng.uniform(-0.05, 0.05, 2) * [width, height]
    rr = ((xs - vc[0]) ** 2 + (ys - vc[1]) ** 2) / (0.25 * (width * width + height * height))
    return ((1.0 - 0.10 * rr) * _frame_border_factor(width, height, border_px)).astype(np.float32)


def _blockface_stage(setup: _Setup) -> _BlockfaceStage:
    """Lay out a block-face run and make what all its photos share."""
    lay = _blockface_layout(setup)
    width, height = setup.width, setup.height
    grid = _RunGrid(lay["phantom"], width, height, setup.pixel_size_um, None)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    srng = np.random.default_rng([setup.seed, 0, 5000])
    surround = _stage_surround(srng, width, height)
    vignette = _framed_vignette(srng, width, height, lay["border_px"])
    return _BlockfaceStage(lay, xs, ys, surround, vignette, _Coverage(grid, setup.dz_mm),
                           _Texture(setup.seed, 0, (height, width)))


def _ghost_below(coverage, k: int, sigma_scale: float) -> np.ndarray:
    """Translucency: the blurred coverage of the ``GHOST_SLICES`` planes below plane ``k``,
    weighted by ``GHOST_WEIGHTS`` (blur ``sigma_scale * GHOST_SIGMA_PX``)."""
    ghost = np.zeros(coverage(k).shape, np.float32)
    for dd, wgt, sg in zip(GHOST_SLICES, GHOST_WEIGHTS, GHOST_SIGMA_PX, strict=True):
        ghost += wgt * ndimage.gaussian_filter(coverage(k + dd), sigma_scale * sg, truncate=3.0)
    return ghost


def _embedding_rgb(stain: np.ndarray, blotch: np.ndarray, mottle: np.ndarray, ghost: np.ndarray) -> np.ndarray:
    """The clear, white-bluish, faintly cloudy embedding, with a pink ghost of the specimen below."""
    emb = BF_EMBED_RGB * (1 + 0.02 * stain + 0.015 * mottle)[:, :, None]
    emb = emb + (0.04 * np.clip(blotch - 1.0, 0, None))[:, :, None]
    emb += (BF_GHOST_STRENGTH * ghost)[:, :, None] * (BF_PINK_RGB - emb)
    return emb


def _specimen_rgb(stain: np.ndarray, blotch: np.ndarray, mottle: np.ndarray) -> np.ndarray:
    """The block-face specimen's tissue: pink with red (blotches) and white (unstained) parts."""
    red_w = np.clip(1.5 * (blotch - 0.3) + 0.4 * mottle, 0, 1)[:, :, None]
    white_w = np.clip(1.5 * (-stain - 0.2) + 0.2 * mottle, 0, 0.85)[:, :, None]
    spec = BF_PINK_RGB * (1 + 0.04 * mottle)[:, :, None]
    spec = spec + red_w * (BF_RED_RGB - spec)
    return spec + white_w * (BF_WHITE_RGB - spec)


def _block_on_stage(rgb: np.ndarray, block_distance_px: np.ndarray, surround: np.ndarray) -> np.ndarray:
    """The block's content ``rgb`` with a grey rim along its outline, set on the stage
    ``surround`` (anti-aliased over 1 px at the outline)."""
    out = rgb.copy()
    out += (0.45 * np.exp(-np.clip(block_distance_px, 0, None) / 2.5))[:, :, None] * (BF_RIM_RGB - out)
    bcov = np.clip(0.5 + block_distance_px, 0.0, 1.0)[:, :, None]
    return surround + bcov * (out - surround)


def _blockface_scene(k: int, stage: _BlockfaceStage) -> tuple[np.ndarray, np.ndarray]:
    """Float RGB ``(H, W, 3)`` of ideal block-face slice ``k`` (without the card) and the
    block distance (px, positive inside; :func:`blockface_block_distance`)."""
    cov = stage.coverage(k)
    tex = stage.texture
    stain, blotch, mottle = tex.field("stain", k), tex.field("blotch", k), tex.field("mottle", k)
    emb = _embedding_rgb(stain, blotch, mottle, _ghost_below(stage.coverage, k, 2))
    spec = _specimen_rgb(stain, blotch, mottle)
    rgb = emb + cov[:, :, None] * (spec - emb)
    bd = blockface_block_distance(stage.layout["block"], stage.xs, stage.ys, k)
    return _block_on_stage(rgb, bd, stage.surround), bd


def _paste_card(rgb: np.ndarray, patch: np.ndarray, centre_xy_px, angle_deg: float, xs: np.ndarray,
                ys: np.ndarray) -> np.ndarray:
    """``rgb`` with the card image ``patch`` ``(ch, cw, 3)`` laid on it, centred at
    ``centre_xy_px`` and turned by ``angle_deg`` (bilinear, anti-aliased edges)."""
    ch, cw = patch.shape[:2]
    ccx, ccy = centre_xy_px
    t = math.radians(angle_deg)
    u = (xs - ccx) * math.cos(t) + (ys - ccy) * math.sin(t)
    v = -(xs - ccx) * math.sin(t) + (ys - ccy) * math.cos(t)
    alpha = (np.clip(cw / 2 + 0.5 - np.abs(u), 0, 1) * np.clip(ch / 2 + 0.5 - np.abs(v), 0, 1))
    sel = alpha > 0
    coords = [np.clip(v[sel] + (ch - 1) / 2, 0, ch - 1), np.clip(u[sel] + (cw - 1) / 2, 0, cw - 1)]
    samp = np.stack([ndimage.map_coordinates(patch[:, :, c], coords, order=1) for c in range(3)], axis=1)
    out = rgb.copy()
    out[sel] += alpha[sel][:, None] * (samp - out[sel])
    return out


def _lighting_gains(drift: dict, t: float) -> list[float]:
    """Per-channel RGB gains of the lighting drift (:func:`_drift`) at ``t`` (0..1 through the run)."""
    d = drift
    gain = 1.0 + d["amplitude"] * math.sin(2 * math.pi * t * d["cycles"] + d["phase"]) + d["trend"] * (t - 0.5)
    return [gain * (1.0 + d["colour_amplitude"] * math.sin(2 * math.pi * t * d["colour_cycles"] + p))
            for p in d["colour_phase"]]


def _contrast_regions(fossil: np.ndarray, block_distance_px: np.ndarray) -> dict:
    """Where a slice's colours are measured: ``specimen`` (the fossil eroded by 2 px) and
    ``embedding`` (6 px inside the block and more than 6 px from the fossil)."""
    return {"specimen": ndimage.binary_erosion(fossil, iterations=2),
            "embedding": (block_distance_px > 6) & ~ndimage.binary_dilation(fossil, iterations=6)}


def _contrast_truth(sums: dict, counts: dict) -> dict:
    """The ``contrast`` truth of a block-face run from the colour sums of its regions
    (``sums[region]`` = ``[sum, sum of squares]`` per RGB channel over ``counts[region]``
    pixels): means, stds, the separation ``|mean difference| / (sum of the two stds)`` per
    channel and the channel that separates specimen and embedding best."""
    contrast = {}
    for key in sums:
        nn = max(counts[key], 1)
        mean = sums[key][0] / nn
        contrast[key + "_mean_rgb"] = [round(float(x), 5) for x in mean]
        contrast[key + "_std_rgb"] = [round(float(x), 5) for x in np.sqrt(np.maximum(sums[key][1] / nn - mean**2, 0))]
    diff = np.array(contrast["specimen_mean_rgb"]) - np.array(contrast["embedding_mean_rgb"])
    spread = np.array(contrast["specimen_std_rgb"]) + np.array(contrast["embedding_std_rgb"]) + 1e-6
    best = int(np.argmax(np.abs(diff) / spread))
    contrast.update({"separation": [round(float(x), 4) for x in np.abs(diff) / spread],
                     "threshold_channel": CHANNELS[best], "threshold_channel_index": best,
                     "specimen_darker": bool(diff[best] < 0),
                     "note": "ideal-frame scene colours (0..1, before lighting and noise); separation = "
                             "|mean difference| / (sum of the two stds); the red channel barely separates them"})
    return contrast


@dataclass
class _BlockfaceRecord:
    """What a block-face run notes photo by photo for its truth: the fossil, the block's
    area and the specimen's share of the frame, the colour sums of specimen and embedding
    and the card's place on each photo."""

    truth: np.ndarray
    card: dict
    sums: dict = field(default_factory=lambda: {"specimen": np.zeros((2, 3)), "embedding": np.zeros((2, 3))})
    counts: dict = field(default_factory=lambda: {"specimen": 0, "embedding": 0})
    block_area_px: list = field(default_factory=list)
    specimen_share: list = field(default_factory=list)

    @classmethod
    def empty(cls, n_slices: int, height: int, width: int, card_size_px) -> _BlockfaceRecord:
        cw, ch = card_size_px
        card = {"size_px": [cw, ch], "text": [], "centre_xy_px": [], "angle_deg": [], "centre_photo_xy_px": [],
                "photo_angle_offset_deg": [], "ink_rgb": BF_INK_RGB.tolist(), "card_rgb": BF_CARD_RGB.tolist(),
                "moves_px": BF_CARD_MOVE_PX}
        return cls(np.zeros((n_slices, height, width), bool), card)

    def note_scene(self, k: int, rgb: np.ndarray, fossil: np.ndarray, block_distance_px: np.ndarray) -> None:
        """Note slice ``k``'s fossil, block area and colour sums (scene before the card)."""
        height, width = fossil.shape
        self.truth[k] = fossil
        self.block_area_px.append(int((block_distance_px > 0).sum()))
        self.specimen_share.append(round(float(fossil.sum()) / (width * height), 6))
        for key, msk in _contrast_regions(fossil, block_distance_px).items():
            v = rgb[msk].astype(np.float64)
            self.sums[key][0] += v.sum(axis=0)
            self.sums[key][1] += (v * v).sum(axis=0)
            self.counts[key] += int(msk.sum())

    def note_card(self, text: str, centre_xy_px, angle_deg: float, jit: Rigid) -> None:
        """Note the card of a photo: its text, place in the ideal frame and as photographed."""
        ccx, ccy = centre_xy_px
        pc = jit.apply(np.array([[ccx, ccy]]))[0]
        self.card["text"].append(text)
        self.card["centre_xy_px"].append([round(float(ccx), 4), round(float(ccy), 4)])
        self.card["angle_deg"].append(angle_deg)
        self.card["centre_photo_xy_px"].append([float(pc[0]), float(pc[1])])
        self.card["photo_angle_offset_deg"].append(jit.angle_deg)


def _photograph_blockface_slice(k: int, stage: _BlockfaceStage, setup: _Setup, rec: _BlockfaceRecord,
                                photos: _PhotoLog) -> None:
    """Photograph block-face slice ``k`` (its own random stream: jitter, blur, card move,
    card writing, noise) and note it in ``rec`` and ``photos``."""
    lay = stage.layout
    rng = np.random.default_rng([setup.seed, 0, k])
    jit = _draw_small_jitter(rng, setup.width, setup.height)
    blur = round(float(rng.uniform(0.55, 0.95)), 4)
    cdx, cdy = (round(float(v), 4) for v in rng.uniform(-BF_CARD_MOVE_PX, BF_CARD_MOVE_PX, 2))
    cang = round(lay["card_angle_deg"] + float(rng.uniform(-1.5, 1.5)), 4)
    fossil = stage.coverage(k) > 0.5
    rgb, bd = _blockface_scene(k, stage)
    rec.note_scene(k, rgb, fossil, bd)
    # the numbered card (slice number, hand-written), moved a little on every photo
    text = str(k + 1)
    centre = (lay["card_centre_xy_px"][0] + cdx, lay["card_centre_xy_px"][1] + cdy)
    rgb = _paste_card(rgb, _card_patch(text, *lay["card_size_px"], rng), centre, cang, stage.xs, stage.ys)
    rec.note_card(text, centre, cang, jit)
    g = _lighting_gains(lay["drift"], k / max(setup.n_slices - 1, 1))
    img = render_photo(rgb, jit, rng=rng, blur_sigma_px=blur, gain_rgb=g, vignette=stage.vignette, noise_sigma=0.008)
    photos.write(k, img, jit, g, blur)
    stage.coverage.prune(k + 1)
    stage.texture.prune(k + 1)


def _blockface_truth_json(setup: _Setup, lay: dict, photos: _PhotoLog, rec: _BlockfaceRecord) -> dict:
    """``truth.json`` of a block-face run (see *Scenarios* in the module docstring)."""
    placement = Placement.identity(setup.width, setup.height)
    return {
        **_truth_head("whole", 0, setup, setup.n_slices, photos.files, 0, 1), "scenario": "blockface",
        "fiducial": None, "block": lay["block"], "block_area_px": rec.block_area_px,
        "specimen_frame_fraction": rec.specimen_share, "stray_grains": [], "halo": None,
        "placement": placement.to_json(setup.pixel_size_um, setup.slice_spacing_um),
        "lighting": {"gain_rgb": photos.gains, "drift": lay["drift"], "vignette_strength": 0.10},
        "blur_sigma_px": photos.blurs, "max_shift_px": BF_MAX_SHIFT_PX, "max_angle_deg": BF_MAX_ANGLE_DEG,
        "ghost": _ghost_json(BF_GHOST_STRENGTH),
        "frame_border": {"width_px": lay["border_px"], "factor": BF_BORDER_FACTOR,
                         "fixed_to": "photo (moves with nothing)"},
        "card": rec.card, "contrast": _contrast_truth(rec.sums, rec.counts),
    }


def _blockface_simulation_json(setup: _Setup, phantom: SolidPhantom) -> dict:
    """``simulation.json`` of a block-face run."""
    placement = Placement.identity(setup.width, setup.height)
    return {
        **_setup_json(setup), "split": "none", "image_format": setup.image_format, "split_plane": 0,
        "first_part_slice": 0, "scenario": "blockface", "phantom": phantom.to_json(),
        "runs": {"whole": {"n_slices": setup.n_slices, "whole_planes": {"first": 0, "step": 1},
                           "placement": placement.to_json(setup.pixel_size_um, setup.slice_spacing_um),
                           "corner": None}},
        "max_shift_px": BF_MAX_SHIFT_PX, "max_angle_deg": BF_MAX_ANGLE_DEG, "ghost": _ghost_json(BF_GHOST_STRENGTH),
    }


def _simulate_blockface(out_dir: Path, setup: _Setup, log: logging.Logger) -> None:
    """Scenario "blockface" (see :func:`simulate_run`): its photos, truth,
    ``whole_fossil.npz`` and ``simulation.json``."""
    t0 = time.time()
    stage = _blockface_stage(setup)
    rec = _BlockfaceRecord.empty(setup.n_slices, setup.height, setup.width, stage.layout["card_size_px"])
    photos = _PhotoLog(out_dir / "whole", setup.image_format)
    for k in range(setup.n_slices):
        _photograph_blockface_slice(k, stage, setup, rec, photos)
        if (k + 1) % 20 == 0 or k + 1 == setup.n_slices:
            log.info("blockface: %d/%d photos (%.1f s)", k + 1, setup.n_slices, time.time() - t0)
    tdir = photos.write_truth(rec.truth)
    write_json(tdir / "truth.json", _blockface_truth_json(setup, stage.layout, photos, rec))
    _write_npz(out_dir / "whole_fossil.npz", fossil=rec.truth, first_part_slice=np.int64(0))
    write_json(out_dir / "simulation.json", _blockface_simulation_json(setup, stage.layout["phantom"]))
    log.info("simulated %s (blockface, %d slices, %dx%d px) in %.1f s", out_dir, setup.n_slices, setup.width,
             setup.height, time.time() - t0)


# ============================================================================ reading truth


def read_jitter_tsv(path: Path) -> list[dict]:
    """Rows of ``jitter.tsv`` as dicts (``slice`` int, ``file`` str, floats)."""
    lines = Path(path).read_text().strip().splitlines()
    head = lines[0].split("\t")
    out = []
    for ln in lines[1:]:
        d = dict(zip(head, ln.split("\t"), strict=True))
        out.append({"slice": int(d["slice"]), "file": d["file"], "angle_deg": float(d["angle_deg"]),
                    "dx_px": float(d["dx_px"]), "dy_px": float(d["dy_px"])})
    return out


def load_truth(run_dir: Path) -> dict:
    """The truth of one run: ``truth.json``'s keys plus ``fossil`` (bool ``(n, H, W)``),
    ``scenario`` (``"demo"`` where truth.json has none), ``thin_tube_mask`` (scenario
    ``"tube"``: bool ``(n, H, W)``), ``jitter_rows`` (the rows of ``jitter.tsv``), ``jitters`` (the ``J_i`` as
    :class:`~grindstack.geometry.Rigid`) and ``run_dir``."""
    run_dir = Path(run_dir)
    tdir = run_dir / "truth"
    truth = json.loads((tdir / "truth.json").read_text())
    with np.load(tdir / "fossil.npz") as z:
        truth["fossil"] = z["fossil"]
    if (tdir / "thin_tube.npz").exists():
        with np.load(tdir / "thin_tube.npz") as z:
            truth["thin_tube_mask"] = z["tube"]
    truth.setdefault("scenario", "demo")
    rows = read_jitter_tsv(tdir / "jitter.tsv")
    c = ((truth["width"] - 1) / 2.0, (truth["height"] - 1) / 2.0)
    truth["jitter_rows"] = rows
    truth["jitters"] = [Rigid(r["angle_deg"], r["dx_px"], r["dy_px"], c) for r in rows]
    truth["run_dir"] = str(run_dir)
    return truth


def expected_registration(run_dir: Path, datum: int = 0) -> list[Rigid]:
    """The registration a perfect method reports for the run: ``G_i = J_datum o J_i^-1``."""
    return geometry.registration_from_jitter(load_truth(run_dir)["jitters"], datum)


def load_whole_fossil(out_dir: Path) -> tuple[np.ndarray, int]:
    """``(mask (n_slices, H, W), first_part_slice)`` of ``out_dir/whole_fossil.npz``."""
    with np.load(Path(out_dir) / "whole_fossil.npz") as z:
        return z["fossil"], int(z["first_part_slice"])


def _phantom_json(phantom) -> dict:
    if isinstance(phantom, SolidPhantom):
        return phantom.to_json()
    d = asdict(phantom)
    for key in ("thin_tubes", "thin_spines"):
        if not d[key]:
            del d[key]  # (the demo's simulation.json stays as it was)
    return d


def phantom_from_json(d: dict) -> Phantom | SolidPhantom:
    """The phantom stored under ``"phantom"`` in ``simulation.json``: a :class:`Phantom`
    (demo, tube, uneven) or a :class:`SolidPhantom` (``kind: "solid"``: filled, blockface)."""
    if d.get("kind") == "solid":
        return SolidPhantom(tuple(tuple(float(v) for v in lb) for lb in d["lobes"]))
    thin, spines = (tuple((tuple(tuple(float(v) for v in p) for p in pts), float(r)) for pts, r in d.get(key, ()))
                    for key in ("thin_tubes", "thin_spines"))
    return Phantom(tuple(d["centre_mm"]), float(d["heading_deg"]), float(d["length_mm"]), float(d["height_mm"]),
                   float(d["shell_mm"]), float(d["spine_base_mm"]), float(d["spine_tip_mm"]),
                   tuple(tuple(p) for p in d["tube_points_mm"]), float(d["tube_diameter_mm"]), thin, spines)


# ----------------------------------------------------------------------------- demo retouch masks


def truth_retouch_masks(
    run_dir: Path,
    crop_box: tuple[int, int, int, int],
    *,
    datum: int = 0,
    grain_dilate_px: int = 2,
) -> dict[str, np.ndarray]:
    """Retouch masks a careful user would paint on a simulated run, made from its truth.

    Red (erase) over every stray grain, dilated by ``grain_dilate_px`` for the defocus;
    green (brighten) over the fossil where the reduction halo bleaches it. The masks are in
    the registered, cropped frame: the datum photo (ideal frame moved by the datum's
    jitter ``J_datum``) cut to ``crop_box = (x0, y0, x1, y1)``. Returns ``{slice name:
    RGB uint8 mask}`` for the slices that need one (the demo ships these in
    ``retouch/demo_part/``).

    Parameters
    ----------
    run_dir : Path
        A simulated run (``out_dir/<run>``).
    crop_box : (int, int, int, int)
        ``(x0, y0, x1, y1)`` in px of the registered crop.
    datum : int
        The registration's datum slice.
    grain_dilate_px : int
        Dilation (px) of the stray grains' erase masks.
    """
    truth = load_truth(Path(run_dir))
    x0, y0, x1, y1 = (int(v) for v in crop_box)
    m = warp_matrix_for_output(truth["jitters"][datum], x0, y0)  # registered q -> ideal p, (x, y)
    rc = np.array([[m[1, 1], m[1, 0]], [m[0, 1], m[0, 0]]])  # the same map in (row, col)
    off = np.array([m[1, 2], m[0, 2]])
    shape = (y1 - y0, x1 - x0)

    def to_registered(ideal: np.ndarray) -> np.ndarray:
        return ndimage.affine_transform(ideal.astype(np.float32), rc, off, output_shape=shape, order=1) > 0.5

    masks = {}
    for k, name in enumerate(Path(f).stem for f in truth["files"]):
        erase = to_registered(stray_grain_mask(truth, k))
        brighten = to_registered(halo_mask(truth, k) & truth["fossil"][k])
        if grain_dilate_px and erase.any():
            erase = ndimage.binary_dilation(erase, iterations=grain_dilate_px)
        if not (erase.any() or brighten.any()):
            continue
        rgb = np.zeros(shape + (3,), np.uint8)
        rgb[brighten] = (0, 255, 0)
        rgb[erase] = (255, 0, 0)
        masks[name] = rgb
    return masks


# ----------------------------------------------------------------------------- true surface


def truth_sdf_px(run_dir: Path, z_oversample: int = 1) -> np.ndarray:
    """Signed distance (pixels, negative inside; float32 ``(n, H, W)``) of the phantom
    fossil on every slice plane of a simulated run, in the run's ideal frame. Its sign is
    exactly the run's ``truth/fossil.npz`` (a pixel is fossil where it is < 0).

    With ``z_oversample = m > 1`` it is sampled on ``m`` planes per slice, spread evenly
    over the slice's thickness (:func:`oversampled_planes`: ``n * m`` rows, row ``i`` at
    slice ``(i + 0.5) / m - 0.5``; for odd ``m`` slice ``k`` is row ``m * k + (m - 1) / 2``):
    a finer truth for thin parts that lie along the slices."""
    run_dir = Path(run_dir)
    truth = json.loads((run_dir / "truth" / "truth.json").read_text())
    sim = json.loads((run_dir.parent / "simulation.json").read_text())
    phantom = phantom_from_json(sim["phantom"])
    grid = _RunGrid(phantom, int(truth["width"]), int(truth["height"]), float(truth["pixel_size_um"]),
                    Placement.from_json(truth["placement"]))
    dz = float(truth["slice_spacing_um"]) / 1000.0
    first, step = int(truth["whole_planes"]["first"]), int(truth["whole_planes"]["step"])
    ks = oversampled_planes(int(truth["n_slices"]), z_oversample)
    return np.stack([grid.sdf_px((first + step * k) * dz) for k in ks])


def oversampled_planes(n: int, z_oversample: int = 1) -> np.ndarray:
    """Slice positions (in slices) of ``m = z_oversample`` planes per slice spread evenly
    over each of ``n`` slices' thickness: ``(i + 0.5) / m - 0.5`` for ``i < n * m`` (``m = 1``:
    the slices themselves), so a surface capped half a plane beyond the first and last
    row is capped at the stack's outer faces, half a slice out, as grindstack's meshes are."""
    m = max(1, int(z_oversample))
    return (np.arange(n * m) + 0.5) / m - 0.5


def truth_surface_mm(run_dir: Path, crop_box: tuple[int, int, int, int] | None = None, *,
                     datum: int = 0, z_oversample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The true fossil surface of a simulated run as a mesh ``(verts mm, faces)``: the
    zero level of :func:`truth_sdf_px` by marching cubes (linear interpolation of the
    signed distance between voxel centres: sub-voxel accurate where the fossil is
    thicker than a voxel), capped at the first and last slice.

    With ``crop_box = (x0, y0, x1, y1)`` the vertices are in the frame of grindstack's
    meshes of the registered, cropped slices (``x = column * px``, ``y = row * px``,
    ``z = slice * dz``; the ideal frame moved by the datum's jitter ``J_datum``, minus the
    crop origin); without it, in the run's ideal frame.

    Parameters
    ----------
    run_dir : Path
        A simulated run (``out_dir/<run>``).
    crop_box : (int, int, int, int), optional
        ``(x0, y0, x1, y1)`` in px of the registered crop.
    datum : int
        The registration's datum slice.
    z_oversample : int
        Planes of the signed distance per slice (:func:`truth_sdf_px`; the caps lie half a
        slice beyond the first and last slice whatever it is).
    """
    run_dir = Path(run_dir)
    truth = load_truth(run_dir)
    px = float(truth["pixel_size_um"]) / 1000.0
    m = max(1, int(z_oversample))
    dz = float(truth["slice_spacing_um"]) / 1000.0
    sdf = truth_sdf_px(run_dir, m)
    v, f = isosurface(-sdf, 0.0, (dz / m, px, px), True, origin_mm_xyz=(0.0, 0.0, float(oversampled_planes(1, m)[0]) * dz))
    if crop_box is not None:
        m = truth["jitters"][datum].matrix().copy()
        m[:2, 2] -= np.asarray(crop_box[:2], float)
        xy = v[:, :2] / px
        v[:, :2] = (xy @ m[:2, :2].T + m[:2, 2]) * px
    return v, f


def unsplit_truth_surface_mm(out_dir: Path, crop_box: tuple[int, int, int, int] | None = None, *,
                             datum: int = 0, z_oversample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The true surface of the whole, unsplit fossil of a simulated pair (or of a single
    run), as :func:`truth_surface_mm` gives it for one run, in the part's frame: part slice
    ``k`` at ``z = k * dz`` (the counterpart's planes at negative ``k``). With ``crop_box``
    in the frame of the part's registered, cropped slices (the part's datum jitter).

    Parameters
    ----------
    out_dir : Path
        A simulation's output folder.
    crop_box : (int, int, int, int), optional
        ``(x0, y0, x1, y1)`` in px of the part's registered crop.
    datum : int
        The part's registration datum slice.
    z_oversample : int
        Planes of the signed distance per slice spacing (see :func:`truth_surface_mm`).
    """
    out_dir = Path(out_dir)
    sim = json.loads((out_dir / "simulation.json").read_text())
    phantom = phantom_from_json(sim["phantom"])
    width, height = int(sim["width"]), int(sim["height"])
    px = float(sim["pixel_size_um"]) / 1000.0
    dz = float(sim["slice_spacing_um"]) / 1000.0
    first = int(sim["first_part_slice"])
    grid = _RunGrid(phantom, width, height, float(sim["pixel_size_um"]), None)
    m = max(1, int(z_oversample))
    planes = oversampled_planes(int(sim["n_slices"]), m)
    sdf = np.stack([grid.sdf_px(j * dz) for j in planes])
    v, f = isosurface(-sdf, 0.0, (dz / m, px, px), True, origin_mm_xyz=(0.0, 0.0, (first + planes[0]) * dz))
    if crop_box is not None:
        ref = "part" if sim["split"] == "pair" else "whole"
        m = load_truth(out_dir / ref)["jitters"][datum].matrix().copy()
        m[:2, 2] -= np.asarray(crop_box[:2], float)
        xy = v[:, :2] / px
        v[:, :2] = (xy @ m[:2, :2].T + m[:2, 2]) * px
    return v, f
