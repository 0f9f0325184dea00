""":func:`simulate_run`, the simulator's entry: it checks the request, then makes the demo
and the scenarios photographed like it (each run's photos and truth, ``whole_fossil.npz``
and ``simulation.json``; scenario ``"blockface"`` is made by
:mod:`grindstack.simulate.blockface`).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from grindstack.io import InputError, write_json
from grindstack.params import SimulateParams
from grindstack.simulate.artefacts import _artefact_truth
from grindstack.simulate.blockface import _simulate_blockface
from grindstack.simulate.phantom import Phantom, _phantom_json, _RunGrid
from grindstack.simulate.photo import GHOST_STRENGTH, MAX_ANGLE_DEG, MAX_SHIFT_PX
from grindstack.simulate.renderer import _Renderer, draw_jitter
from grindstack.simulate.runs import (
    _ghost_json,
    _PhotoLog,
    _RunSpec,
    _Setup,
    _setup_json,
    _truth_head,
    _write_npz,
    block_distance,
)
from grindstack.simulate.scenarios import THIN_SPINE_RADIUS_PX, _layout, _thin_tube_truth, _uneven_slice

IMAGE_FORMATS = ("bmp", "png", "jpg")
SCENARIOS = ("demo", "blockface", "filled", "tube", "uneven", "artefacts", "spines")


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
                 slice_spacing_um: float, split: str = SimulateParams.split,
                 image_format: str = SimulateParams.image_format, scenario: str = SimulateParams.scenario,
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
