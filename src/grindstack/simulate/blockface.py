"""Scenario ``"blockface"``: block-face photos of a large pink/red/white solid specimen in a
clear embedding block with rough, curved sides (:func:`blockface_block_distance`,
:func:`block_mask`), a dark photo-frame border, a moving numbered card (:func:`card_mask`)
and small camera jitter; its layout, photos and truth (see *Scenarios* in the package
docstring).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from grindstack.geometry import Rigid
from grindstack.glyphs import text_mask
from grindstack.io import InputError, write_json
from grindstack.params import SimulateParams
from grindstack.simulate.phantom import Placement, SolidPhantom, _RunGrid
from grindstack.simulate.photo import GHOST_SIGMA_PX, GHOST_SLICES, GHOST_WEIGHTS, _smooth_noise, render_photo
from grindstack.simulate.renderer import _Texture
from grindstack.simulate.runs import (
    _drift,
    _ghost_json,
    _lighting_gains,
    _PhotoLog,
    _Setup,
    _setup_json,
    _truth_head,
    _write_npz,
    block_distance,
)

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
        raise InputError(f"simulate: run {truth.get('run')!r} (scenario {truth.get('scenario', SimulateParams.scenario)!r}) "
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
