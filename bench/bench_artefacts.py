"""Scenario "artefacts" (issue #27 items 7, 8): how far one threshold is from the truth, and
how much of the artefacts the suggested retouching finds.

Simulates one run (``split: none``), brings its photos back to the ideal frame with the
simulator's own jitter (registration is not what is measured), makes the default grey
volume (red, inverted, 25 px background flattening), thresholds it (Yen) and meshes it;
then scores the mesh against the true surface and the suggestions against the truth masks.

    PYTHONPATH=src python bench/bench_artefacts.py [--width 520 --height 420 --slices 80]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from grindstack.geometry import warp_matrix_for_output
from grindstack.imaging import flatten_background, to_grey
from grindstack.imaging import invert as invert_grey
from grindstack.io import read_image
from grindstack.mesh import isosurface
from grindstack.simulate import simulate_run
from grindstack.simulate.artefacts import artefact_masks
from grindstack.simulate.runs import block_distance
from grindstack.simulate.truth import load_truth, truth_surface_mm
from grindstack.suggest import suggest
from grindstack.volume.threshold import auto_threshold


def ideal_volume(run_dir: Path, flatten_px: float = 25.0) -> tuple[np.ndarray, np.ndarray]:
    """The default grey volume (float32, fossil bright) of a run in its ideal frame, and
    the block's inside (bool): the photos un-jittered by the truth, red, inverted, flattened."""
    truth = load_truth(run_dir)
    h, w = int(truth["height"]), int(truth["width"])
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    vol, inside = [], []
    for k, name in enumerate(truth["files"]):
        m = warp_matrix_for_output(truth["jitters"][k].inverse())  # ideal p reads photo J(p)
        rc = np.array([[m[1, 1], m[1, 0]], [m[0, 1], m[0, 0]]])
        grey = invert_grey(to_grey(read_image(run_dir / "photos" / name), "red"))
        grey = ndimage.affine_transform(grey.astype(np.float32), rc, [m[1, 2], m[0, 2]], order=1, mode="nearest")
        blk = block_distance(truth["block"], xs, ys, k)[0] > 6
        grey = np.where(blk, grey, np.median(grey[blk]))  # as a crop to the block would
        vol.append(flatten_background(grey, flatten_px) if flatten_px else grey)
        inside.append(blk)
    return np.stack(vol).astype(np.float32), np.stack(inside)


def surface_scores(vol: np.ndarray, threshold: float, run_dir: Path) -> dict:
    """Mesh of ``vol`` at ``threshold`` against the true surface, in px: mean distances both
    ways, the share of the true surface farther than 3 px from the mesh (lost) and of the
    mesh farther than 3 px from the truth (extra)."""
    truth = load_truth(run_dir)
    px = float(truth["pixel_size_um"]) / 1000.0
    dz = float(truth["slice_spacing_um"]) / 1000.0
    v, _ = isosurface(vol, threshold, (dz, px, px), True)
    tv, _ = truth_surface_mm(run_dir)
    d_tm = cKDTree(v).query(tv)[0] / px
    d_mt = cKDTree(tv).query(v)[0] / px
    return {"truth_to_mesh_px": float(d_tm.mean()), "mesh_to_truth_px": float(d_mt.mean()),
            "truth_lost_3px": float((d_tm > 3).mean()), "mesh_extra_3px": float((d_mt > 3).mean())}


def voxel_scores(above: np.ndarray, run_dir: Path) -> dict:
    """What the threshold keeps of each truth class (share of its voxels above it)."""
    fossil = np.load(Path(run_dir) / "truth" / "fossil.npz")["fossil"]
    art = artefact_masks(run_dir)
    inter = (above & fossil).sum()
    return {"dice": float(2 * inter / (above.sum() + fossil.sum())),
            "fossil_kept": float(above[fossil].mean()), "halo_lost_kept": float(above[art["halo_lost"]].mean()),
            "ghost_kept": float(above[art["ghost"]].mean()), "grain_kept": float(above[art["grain"]].mean()),
            "voxels": {nm: int(a.sum()) for nm, a in art.items()} | {"fossil": int(fossil.sum())}}


def suggestion_scores(red: np.ndarray, green: np.ndarray, above: np.ndarray, run_dir: Path) -> dict:
    """Suggestions against the truth: red's cover of grain and ghost voxels (all of them and
    those above the threshold) and of fossil voxels; green's recovery of the halo-lost
    fossil (green or kept above the threshold, not red) and the share of green on matrix;
    and the threshold's Dice before and after the suggestions are applied."""
    fossil = np.load(Path(run_dir) / "truth" / "fossil.npz")["fossil"]
    art = artefact_masks(run_dir)
    junk = art["grain"] | art["ghost"]
    after = (above & ~red) | green

    def dice(m):
        return float(2 * (m & fossil).sum() / (m.sum() + fossil.sum()))

    return {"red_on_grain_ghost": float(red[junk].mean()), "red_on_grain_ghost_above": float(red[junk & above].mean()),
            "red_on_grain": float(red[art["grain"]].mean()), "red_on_ghost": float(red[art["ghost"]].mean()),
            "red_on_fossil": float(red[fossil].mean()), "green_recovers_halo_lost": float(after[art["halo_lost"]].mean()),
            "green_on_matrix": float((green & ~fossil).sum() / max(green.sum(), 1)),
            "dice_before": dice(above), "dice_after": dice(after)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_artefacts"))
    ap.add_argument("--width", type=int, default=520)
    ap.add_argument("--height", type=int, default=420)
    ap.add_argument("--slices", type=int, default=80)
    ap.add_argument("--seed", type=int, default=20261213)
    a = ap.parse_args(argv)
    out = a.out / f"{a.width}x{a.height}x{a.slices}_{a.seed}"
    if not (out / "whole" / "truth" / "artefacts.npz").exists():
        t0 = time.time()
        simulate_run(out, seed=a.seed, n_slices=a.slices, height=a.height, width=a.width, pixel_size_um=40.0,
                     slice_spacing_um=40.0, split="none", image_format="png", scenario="artefacts")
        print(f"simulated in {time.time() - t0:.1f} s")
    run = out / "whole"
    vol, inside = ideal_volume(run)
    t = auto_threshold(vol[inside], "yen")
    print(f"yen threshold {t:.1f}")
    print("voxels:", voxel_scores(vol > t, run))
    print("surface:", surface_scores(vol, t, run))
    t0 = time.time()
    red, green = suggest(vol, t)
    print(f"suggested in {time.time() - t0:.1f} s")
    print("suggestions:", suggestion_scores(red, green, vol > t, run))
    after = np.where(red, 0.0, np.where(green, 255.0, vol))
    print("surface after suggestions:", surface_scores(after, t, run))
    return 0


if __name__ == "__main__":
    sys.exit(main())
