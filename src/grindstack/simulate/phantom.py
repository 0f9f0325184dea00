"""The simulator's phantom fossils, analytic in millimetres (part / whole-run frame).

:class:`Phantom` is the demo's trilobite-like shell with genal spines and a graptolite-like
tube (plus the thin tubes and spines of scenarios ``"tube"`` and ``"spines"``);
:class:`SolidPhantom` the solid specimen of ``"filled"`` and ``"blockface"``. Both give a
signed distance on any plane (``sdf_mm``) and a voxel mask (``voxelise``).
:func:`make_phantom` fits the trilobite to a disc. A run's :class:`Placement` maps its ideal
voxels into the part's frame, and :class:`_RunGrid` evaluates a phantom on a run's pixel
grid. :func:`phantom_from_json` reads a phantom back from ``simulation.json``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

# ============================================================================ phantom


def body_to_part(centre_mm, heading_deg: float, u, v, w):
    """A phantom's body coordinates (mm: along its axis, across it, along Z) to the part frame
    (mm), for a body centred at ``centre_mm`` and turned by ``heading_deg``."""
    h = math.radians(heading_deg)
    X0, Y0, Z0 = centre_mm
    return (X0 + u * math.cos(h) - v * math.sin(h), Y0 + u * math.sin(h) + v * math.cos(h), Z0 + w)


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
        return body_to_part(self.centre_mm, self.heading_deg, u, v, w)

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
        return body_to_part(self.centre_mm, self.heading_deg, u, v, w)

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


# ----------------------------------------------------------------------------- simulation.json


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
