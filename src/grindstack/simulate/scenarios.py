"""The layout of a simulation photographed like the demo (:func:`_layout`): the blocks, the
counterpart's placement, the room the fossil has, each run's planes, grains, halo and
lighting (:func:`_run_spec`), and the fossil of each scenario -- the demo's trilobite, the
block-filling solid of ``"filled"``, the thin helical tube of ``"tube"``, the thin spines of
``"spines"`` -- with the thin tube's truth, and the strong uneven lighting of ``"uneven"``
(:func:`uneven_field`, :func:`lighting_field`).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy import ndimage

from grindstack.io import InputError
from grindstack.params import SimulateParams
from grindstack.simulate.artefacts import _artefact_layout
from grindstack.simulate.phantom import (
    Phantom,
    Placement,
    SolidPhantom,
    _polyline_sdf,
    _RunGrid,
    make_phantom,
)
from grindstack.simulate.runs import (
    RUN_CORNER,
    RUN_INDEX,
    _block_coords,
    _drift,
    _footprint,
    _make_block,
    _place_grains,
    _RunSpec,
    _Setup,
)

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
        raise InputError(f"simulate: run {truth.get('run')!r} (scenario {truth.get('scenario', SimulateParams.scenario)!r}) "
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


def _layout(setup: _Setup, split: str, scenario: str = SimulateParams.scenario):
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
