"""Suggested retouching for threshold users (issue #27): where one threshold is fooled.

From the grey volume *before* retouch masks (fossil bright, as the volume and the retouch
templates see it) and its threshold, three kinds of artefacts of serial grinding are
found and suggested in the retouch colours (:mod:`grindstack.retouch`):

* **red (erase) -- stray grains**: small bright blobs above the threshold (dark in the
  photo) that do not continue into the neighbouring slices;
* **red (erase) -- ghosts**: above-threshold matrix that repeats the fossil of the next
  slices (1-3 beneath the ground surface, seen through translucent calcite) at a lower
  contrast than that fossil has there;
* **green (brighten) -- halo losses**: below-threshold regions locally brighter than their
  surroundings (darker in the photo) that continue the above-threshold fossil of this or
  the neighbouring slices (fossil bleached in a reduction halo).

Everything here works on numpy arrays ``(z, y, x)``; :func:`write_suggestions` writes the
paint layers (RGBA PNG, pure red / green, transparent elsewhere) for review -- never into
the user's ``retouch/`` folder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from grindstack.imaging import flatten_background, to_grey
from grindstack.imaging import invert as invert_grey
from grindstack.io import InputError, read_image, write_image
from grindstack.params import SuggestParams, VolumeParams

__all__ = ["SuggestParams", "contrast_levels", "grey_stack", "suggest", "suggest_ghosts", "suggest_grains",
           "suggest_halo", "suggestion_rgba", "suggestion_sheet", "write_suggestions"]

_VOLUME = VolumeParams()  # the defaults: the config schema's

RED = (255, 0, 0, 255)
GREEN = (0, 255, 0, 255)


def grey_stack(slice_paths: list[Path], *, channel=_VOLUME.channel, invert: bool = True, flatten_sigma_px: float = 0
               ) -> np.ndarray:
    """The registered slices as the volume sees them before masks: grey ``channel``,
    inverted (fossil bright), background-flattened; float32 ``(n, h, w)``."""
    planes = []
    for p in slice_paths:
        g = to_grey(read_image(p), channel)
        g = invert_grey(g) if invert else g
        planes.append((flatten_background(g, flatten_sigma_px) if flatten_sigma_px else g).astype(np.float32))
    return np.stack(planes)


def contrast_levels(vol: np.ndarray, threshold: float) -> tuple[float, float]:
    """Typical matrix and fossil grey levels: the medians below and above ``threshold``."""
    above = vol > threshold
    if not above.any() or above.all():
        raise InputError(f"suggest: no voxel lies on one side of the threshold {threshold:g}; "
                         "set threshold.value between the matrix and the fossil first")
    return float(np.median(vol[~above])), float(np.median(vol[above]))


def _persistence(above: np.ndarray, reach: int) -> np.ndarray:
    """For each voxel, on how many of the slices ``k - reach .. k + reach`` the threshold
    holds there (within 1 px, for the drift of a surface between slices)."""
    near = ndimage.binary_dilation(above, _plane_only())
    pad = np.pad(near, ((reach, reach), (0, 0), (0, 0)))
    return sum(pad[i:i + len(above)].astype(np.uint8) for i in range(2 * reach + 1))


def suggest_grains(above: np.ndarray, p: SuggestParams) -> np.ndarray:
    """Red for stray grains: above-threshold pixels that the threshold holds on at most
    ``p.grain_slices`` of the slices around them, in blobs no larger than a disc of
    ``p.grain_radius_px``; grown by 1 px over the blob's above-threshold rim."""
    brief = above & (_persistence(above, p.grain_slices) <= p.grain_slices)
    lab, _ = ndimage.label(brief, ndimage.generate_binary_structure(3, 1) & _plane_only())
    sizes = np.bincount(lab.ravel())
    small = sizes <= np.pi * p.grain_radius_px ** 2
    small[0] = False
    red = small[lab]
    return ndimage.binary_dilation(red, _plane_only(), iterations=1) & above


def _plane_only() -> np.ndarray:
    """A 3x3x3 structure connecting pixels within a slice only (8-connected)."""
    s = np.zeros((3, 3, 3), bool)
    s[1] = True
    return s


def suggest_ghosts(vol: np.ndarray, above: np.ndarray, levels: tuple[float, float], p: SuggestParams
                   ) -> np.ndarray:
    """Red for ghosts: above-threshold pixels at least ``p.ghost_drop`` of the contrast
    fainter than the above-threshold fossil at the same place 1..``p.ghost_depth`` slices
    beneath (both smoothed by 0.7 px; seeds of at least 3x3 px), grown over the faint
    above-threshold pixels (under ``p.ghost_faint`` of the contrast) connected to them."""
    contrast = levels[1] - levels[0]
    sm = ndimage.gaussian_filter(vol, (0, 0.7, 0.7))
    seed = np.zeros_like(above)
    for d in range(1, min(p.ghost_depth, len(vol) - 1) + 1):
        seed[:-d] |= above[:-d] & above[d:] & (sm[d:] - sm[:-d] >= p.ghost_drop * contrast)
    seed = ndimage.binary_opening(seed, _plane_only())
    lab, _ = ndimage.label(seed | (above & (sm < levels[0] + p.ghost_faint * contrast)), _plane_only())
    hit = np.zeros(lab.max() + 1, bool)
    hit[np.unique(lab[seed])] = True
    hit[0] = False
    return hit[lab]


def _local_background(vol: np.ndarray, below: np.ndarray, sigma_px: float) -> np.ndarray:
    """Each slice's local matrix level: a Gaussian mean of its below-threshold pixels."""
    w = below.astype(np.float32)
    num = ndimage.gaussian_filter(vol * w, (0, sigma_px, sigma_px))
    den = ndimage.gaussian_filter(w, (0, sigma_px, sigma_px))
    return num / np.maximum(den, 1e-3)


def _local_contrast(sm: np.ndarray, below: np.ndarray, p: _Scaled) -> np.ndarray:
    """How far each pixel lies above its slice's local matrix level, in grey levels: the
    level is the Gaussian mean (``p.background_px``) of the below-threshold pixels, taken
    four times, each time without the pixels more than ``0.4 * p.halo_scale`` grey levels
    above the previous level."""
    matrix, lc = below, np.zeros_like(sm)
    for _ in range(4):
        lc = sm - _local_background(sm, matrix, p.background_px)
        matrix = below & (lc < 0.4 * p.halo_scale)
    return lc


def suggest_halo(vol: np.ndarray, above: np.ndarray, red: np.ndarray, levels: tuple[float, float],
                 p: SuggestParams) -> np.ndarray:
    """Green for halo losses: below-threshold pixels at least ``p.halo_contrast`` of the
    contrast above their local matrix level (:func:`_local_contrast`), opened by a 3x3
    cross (matrix texture is finer), in pieces of a slice that touch the kept fossil
    (above the threshold and not red) in this or a neighbouring slice and reach
    ``p.halo_seed`` of the contrast somewhere; grown back by 1 px over pixels at half
    ``p.halo_contrast``."""
    contrast = levels[1] - levels[0]
    below = ~above
    sm = ndimage.gaussian_filter(vol, (0, 0.7, 0.7))
    h = p.halo_contrast * contrast
    lc = _local_contrast(sm, below, _Scaled(p.background_px, h))
    cross = np.zeros((3, 3, 3), bool)
    cross[1] = ndimage.generate_binary_structure(2, 1)
    cand = ndimage.binary_opening(below & (lc >= h), cross)
    lab, _ = ndimage.label(cand, _plane_only())
    touch = ndimage.binary_dilation(above & ~red, np.ones((3, 3, 3), bool)) & cand
    hit = np.zeros(lab.max() + 1, bool)
    hit[np.unique(lab[touch])] = True
    strong = np.zeros_like(hit)
    strong[np.unique(lab[cand & (lc >= p.halo_seed * contrast)])] = True
    hit &= strong
    hit[0] = False
    return ndimage.binary_dilation(hit[lab], _plane_only()) & below & (lc >= 0.5 * h) & ~red


@dataclass(frozen=True)
class _Scaled:
    """:func:`_local_contrast`'s settings in grey levels."""

    background_px: float
    halo_scale: float


def suggest(vol: np.ndarray, threshold: float, p: SuggestParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Suggested retouching of a grey volume ``(z, y, x)`` (fossil bright, before masks) at
    its ``threshold``: bool ``(red, green)`` of the same shape (red: erase grains and
    ghosts; green: brighten halo losses)."""
    p = p or SuggestParams()
    vol = np.asarray(vol, np.float32)
    above = vol > threshold
    levels = contrast_levels(vol, threshold)
    red = suggest_grains(above, p) | suggest_ghosts(vol, above, levels, p)
    green = suggest_halo(vol, above, red, levels, p) & ~red
    return red, green


def suggestion_rgba(red: np.ndarray, green: np.ndarray) -> np.ndarray:
    """One slice's paint layer: pure red / green (the retouch colours), transparent elsewhere."""
    out = np.zeros(red.shape + (4,), np.uint8)
    out[green] = GREEN
    out[red] = RED
    return out


def write_suggestions(names: list[str], red: np.ndarray, green: np.ndarray, out_dir: Path) -> dict:
    """Write ``out_dir/<name>.png`` for every slice with a suggestion; returns the counts
    (``slices``: ``{name: {"red_px", "green_px"}}``, totals ``red_px``, ``green_px``)."""
    out_dir = Path(out_dir)
    if "retouch" in out_dir.resolve().parts[-2:-1]:
        raise InputError(f"{out_dir}: suggestions must not be written into the user's retouch folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    slices = {}
    for k, name in enumerate(names):
        r, g = int(red[k].sum()), int(green[k].sum())
        if r or g:
            write_image(out_dir / f"{name}.png", suggestion_rgba(red[k], green[k]))
            slices[name] = {"red_px": r, "green_px": g}
    return {"slices": slices, "red_px": int(red.sum()), "green_px": int(green.sum())}


def _thumbnail(grey: np.ndarray, red: np.ndarray, green: np.ndarray, lo: float, hi: float, step: int) -> np.ndarray:
    """One slice's thumbnail: the grey (as photographed: fossil dark) with red and green laid over it."""
    g = 1.0 - np.clip((grey[::step, ::step] - lo) / max(hi - lo, 1e-6), 0, 1)
    rgb = np.repeat((g * 255).astype(np.uint8)[:, :, None], 3, axis=2)
    rgb[green[::step, ::step]] = (0, 200, 0)
    rgb[red[::step, ::step]] = (230, 0, 0)
    return rgb


def suggestion_sheet(vol: np.ndarray, red: np.ndarray, green: np.ndarray, names: list[str], counts: dict,
                     out_png: Path, n_panels: int = 6, width_px: int = 240) -> list[str]:
    """Thumbnails (side by side, ``width_px`` wide each) of the ``n_panels`` slices with the
    most suggested pixels, for the QC report; returns their names in the sheet's order."""
    order = sorted(counts["slices"], key=lambda nm: -(counts["slices"][nm]["red_px"] + counts["slices"][nm]["green_px"]))
    picked = sorted(order[:n_panels], key=names.index)
    lo, hi = np.percentile(vol[:: max(1, len(vol) // 8)], [1, 99])
    step = max(1, int(np.ceil(vol.shape[2] / width_px)))
    panels = [_thumbnail(vol[names.index(nm)], red[names.index(nm)], green[names.index(nm)], lo, hi, step)
              for nm in picked]
    if not panels:
        panels = [np.zeros((8, 8, 3), np.uint8)]
    gap = np.full((panels[0].shape[0], 4, 3), 255, np.uint8)
    sheet = np.concatenate([x for pnl in panels for x in (pnl, gap)][:-1], axis=1)
    write_image(Path(out_png), sheet)
    return picked
