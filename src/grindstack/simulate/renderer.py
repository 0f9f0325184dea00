"""The demo's ideal slices and their photos: the matrix texture fields that evolve slowly with
depth (:class:`_Texture`), :class:`_Renderer` (matrix, fossil, translucent ghost, stray
grains, reduction halo, weathered rind and resin of one run's slices, photographed with its
lighting) and each photo's jitter (:func:`draw_jitter`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from grindstack.geometry import Rigid
from grindstack.simulate.artefacts import _artefact_slice
from grindstack.simulate.phantom import Phantom, _RunGrid
from grindstack.simulate.photo import (
    BLEACH_RGB,
    FOSSIL_RGB,
    GHOST_SIGMA_PX,
    GHOST_SLICES,
    GHOST_STRENGTH,
    GHOST_WEIGHTS,
    GRAIN_RGB,
    MATRIX_RGB,
    MAX_ANGLE_DEG,
    MAX_SHIFT_PX,
    RESIN_RGB,
    RIND_RGB,
    STAIN_RGB,
    _smooth_noise,
    render_photo,
)
from grindstack.simulate.runs import _halo_rho, _lighting_gains, _RunSpec, block_distance
from grindstack.simulate.scenarios import _uneven_slice, uneven_field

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
