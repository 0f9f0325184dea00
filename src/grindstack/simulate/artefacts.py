"""Scenario ``"artefacts"`` (issue #27): the demo's fossil under the seed paper's three
artefacts at strengths where one threshold fails -- a strong uniform reduction halo, a
translucent region where the fossil beneath shows through, dark pyrite grains (a quarter
touching the fossil) -- drawn into the ideal slices, and their per-voxel truth masks
(:func:`artefact_masks`).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from grindstack.simulate.phantom import Placement, _RunGrid
from grindstack.simulate.photo import BLEACH_RGB, FOSSIL_RGB, MATRIX_RGB, RIND_RGB, STAIN_RGB
from grindstack.simulate.runs import _footprint, _halo_rho, _RunSpec, _Setup, _write_npz, block_distance

if TYPE_CHECKING:  # (annotations only: it imports this module)
    from grindstack.simulate.renderer import _Renderer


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
