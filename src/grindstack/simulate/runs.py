"""What the runs of one simulation share and record: the sampling (:class:`_Setup`), a run's
plan (:class:`_RunSpec`, with its run index and fiducial corner) and photo log
(:class:`_PhotoLog`); the sawn block with its polished corner and rough sides
(:func:`block_distance`), the stray grains and the reduction halo and their truth masks
(:func:`stray_grain_mask`, :func:`halo_mask`), the lighting drift; the keys that open the
truth files, and their ``.npz`` writer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from grindstack.geometry import Rigid
from grindstack.io import atomic_path, write_image
from grindstack.params import SimulateParams
from grindstack.simulate.phantom import Placement, _RunGrid
from grindstack.simulate.photo import GHOST_SLICES, GHOST_WEIGHTS, MAX_ANGLE_DEG, MAX_SHIFT_PX

RUN_INDEX = {"whole": 0, "part": 1, "counterpart": 2}
RUN_CORNER = {"whole": "top-left", "part": "top-left", "counterpart": "top-right"}
# Unit vectors (in an untilted block) along the two polished edges, away from the corner:
# first the edge along the top/bottom of the photo, then the one along the left/right.
_CORNER_DIRS = {
    "top-left": ((1.0, 0.0), (0.0, 1.0)),
    "top-right": ((-1.0, 0.0), (0.0, 1.0)),
    "bottom-left": ((1.0, 0.0), (0.0, -1.0)),
    "bottom-right": ((-1.0, 0.0), (0.0, -1.0)),
}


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
    scenario: str = SimulateParams.scenario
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
    image_format: str = SimulateParams.image_format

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


def _lighting_gains(drift: dict, t: float) -> list[float]:
    """Per-channel RGB gains of the lighting drift (:func:`_drift`) at ``t`` (0..1 through the run)."""
    d = drift
    gain = 1.0 + d["amplitude"] * math.sin(2 * math.pi * t * d["cycles"] + d["phase"]) + d["trend"] * (t - 0.5)
    return [gain * (1.0 + d["colour_amplitude"] * math.sin(2 * math.pi * t * d["colour_cycles"] + p))
            for p in d["colour_phase"]]


# ----------------------------------------------------------------------------- truth files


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


def _truth_head(run: str, run_index: int, setup: _Setup, n: int, files: list, plane0: int, step: int) -> dict:
    """The keys that open every run's ``truth.json``."""
    return {"run": run, "run_index": run_index, "seed": setup.seed, "pixel_size_um": setup.pixel_size_um,
            "slice_spacing_um": setup.slice_spacing_um, "width": setup.width, "height": setup.height,
            "n_slices": n, "image_format": setup.image_format, "files": files,
            "whole_planes": {"first": plane0, "step": step}}
