"""Scenario "artefacts" (issue #27): threshold-only against segment.method trained from strokes
on 3 slices, scored like ``bench/bench_artefacts.py`` (photos brought back to the ideal frame
with the simulator's own jitter; mesh of the volume at its threshold against the true surface,
both the bare marching-cubes surface and the mesh of the workflow's mesh pipeline: islands,
grain screen, smoothing, decimation with the defaults).

Strokes are painted from the truth as a careful user would (README "Fossil from matrix": paint
where it matters): green traced along the middle of the fossil (its skeleton: the thin shell
and spines too) and inside its thick parts, red hugging its outline 2-3 px outside it, red on
the grains and ghosts and dabs on far matrix.

    PYTHONPATH=src python bench/bench_segment.py [--width 240 --height 200 --slices 40 --seed 7 --kind rf]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage
from skimage.morphology import skeletonize

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_artefacts import ideal_volume, surface_scores  # noqa: E402

from grindstack.geometry import warp_matrix_for_output  # noqa: E402
from grindstack.io import read_image  # noqa: E402
from grindstack.mesh import mesh_volume, point_surface_distances  # noqa: E402
from grindstack.segment import (  # noqa: E402
    ProbabilityPlanes,
    leave_one_slice_out,
    slice_features,
    train_classifier,
    training_samples,
)
from grindstack.simulate import simulate_run  # noqa: E402
from grindstack.simulate.artefacts import artefact_masks  # noqa: E402
from grindstack.simulate.truth import load_truth, truth_surface_mm  # noqa: E402
from grindstack.volume.threshold import auto_threshold  # noqa: E402


def ideal_photos(run_dir: Path) -> list[np.ndarray]:
    """The colour photos of a run in its ideal frame (uint8), un-jittered by the truth."""
    truth = load_truth(run_dir)
    out = []
    for k, name in enumerate(truth["files"]):
        m = warp_matrix_for_output(truth["jitters"][k].inverse())
        rc = np.array([[m[1, 1], m[1, 0]], [m[0, 1], m[0, 0]]])
        img = read_image(run_dir / "photos" / name)
        chans = [ndimage.affine_transform(img[..., c].astype(np.float32), rc, [m[1, 2], m[0, 2]], order=1,
                                          mode="nearest") for c in range(img.shape[2])]
        out.append(np.clip(np.stack(chans, axis=-1), 0, 255).astype(np.uint8))
    return out


def strokes(fossil: np.ndarray, junk: np.ndarray) -> np.ndarray:
    """Labels (0 matrix, 1 fossil, -1 none) of one slice, painted from the truth: green on the
    fossil's skeleton and its inside a px in, red on the ring 2-3 px outside its outline, over
    the grains and ghosts (``junk``) and in a grid of short strokes on the far matrix."""
    h, w = fossil.shape
    rows = (np.arange(h)[:, None] % 6) < 3
    green = skeletonize(fossil) | ndimage.binary_erosion(fossil, iterations=1)
    ring = ndimage.binary_dilation(fossil, iterations=3) & ~ndimage.binary_dilation(fossil, iterations=1)
    far = ~ndimage.binary_dilation(fossil, iterations=15) & rows & ((np.arange(w)[None, :] % 8) < 4)
    red = (ring | ndimage.binary_dilation(junk) | far) & ~fossil
    lab = np.full((h, w), -1, np.int8)
    lab[red] = 0
    lab[green] = 1
    return lab


def stroked_slices(fossil: np.ndarray, grain: np.ndarray) -> list[int]:
    """The 3 slices a careful user strokes: spread over the fossil (1/6, 1/2, 5/6 of the slices
    that hold it), the one nearest a slice that shows a grain moved onto it when none does
    (README: paint on grains)."""
    zs = np.nonzero(fossil.any(axis=(1, 2)))[0]
    stroked = [int(zs[len(zs) // 6]), int(zs[len(zs) // 2]), int(zs[(5 * len(zs)) // 6])]
    with_grain = np.nonzero(grain.any(axis=(1, 2)))[0]
    if len(with_grain) and not any(grain[k].any() for k in stroked):
        j, k = min(((j, int(k)) for j in range(3) for k in with_grain), key=lambda t: abs(stroked[t[0]] - t[1]))
        stroked[j] = k
    return sorted(stroked)


def workflow_scores(vol: np.ndarray, threshold: float, run_dir: Path) -> dict:
    """As :func:`bench_artefacts.surface_scores`, for the mesh the workflow's mesh pipeline
    makes of ``vol`` (``mesh_volume`` with the defaults: islands, grain screen, smoothing,
    decimation) against the true surface (point to triangle distances, px)."""
    truth = load_truth(run_dir)
    px, dz = float(truth["pixel_size_um"]), float(truth["slice_spacing_um"])
    v, f, _ = mesh_volume(vol, float(threshold), (dz, px, px))
    tv, tf = truth_surface_mm(run_dir)
    d_tm = point_surface_distances(tv, v, f) / (px / 1000.0)
    d_mt = point_surface_distances(v, tv, tf) / (px / 1000.0)
    return {"truth_to_mesh_px": float(d_tm.mean()), "mesh_to_truth_px": float(d_mt.mean()),
            "truth_lost_3px": float((d_tm > 3).mean()), "mesh_extra_3px": float((d_mt > 3).mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_artefacts"))
    ap.add_argument("--width", type=int, default=240)
    ap.add_argument("--height", type=int, default=200)
    ap.add_argument("--slices", type=int, default=40)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--kind", default="rf", choices=["rf", "hgb"])
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    out = a.out / f"{a.width}x{a.height}x{a.slices}_{a.seed}"
    if not (out / "whole" / "truth" / "artefacts.npz").exists():
        simulate_run(out, seed=a.seed, n_slices=a.slices, height=a.height, width=a.width, pixel_size_um=40.0,
                     slice_spacing_um=40.0, split="none", image_format="png", scenario="artefacts")
    run = out / "whole"
    vol, inside = ideal_volume(run)
    t = auto_threshold(vol[inside], "yen")
    print(f"threshold only (Yen {t:.1f}):", surface_scores(vol, t, run))
    print("threshold only, mesh pipeline:", workflow_scores(vol, t, run))
    photos = ideal_photos(run)
    fossil = np.load(run / "truth" / "fossil.npz")["fossil"]
    art = artefact_masks(run)
    n = len(photos)
    stroked = stroked_slices(fossil, art["grain"])
    labels = {k: strokes(fossil[k], art["grain"][k] | art["ghost"][k]) for k in stroked}
    t0 = time.time()
    cache = {}

    def feats(i):
        if i not in cache:
            cache[i] = slice_features(photos[i], threads=a.threads)
        return cache[i]
    X, y, s = training_samples(labels, feats, n, samples_per_class=20000, seed=0)
    model = train_classifier(X, y, kind=a.kind, seed=0, threads=a.threads)
    loso = leave_one_slice_out(X, y, s, kind=a.kind, seed=0, threads=a.threads)
    t_train = time.time() - t0
    planes = ProbabilityPlanes(photos.__getitem__, n, model, threads=a.threads)
    t0 = time.time()
    prob = []
    for k in range(n):
        p = planes(k)
        if k in labels:  # the painted pixels are forced, as in the workflow
            p = np.where(labels[k] == 1, 255.0, np.where(labels[k] == 0, 0.0, p))
        prob.append(np.where(inside[k], p, 0.0))
    t_pred = time.time() - t0
    prob = np.stack(prob).astype(np.float32)
    print(f"trained ({a.kind}, strokes on slices {stroked}): train + LOSO {t_train:.1f} s, predict {t_pred:.1f} s "
          f"({n / t_pred:.2f} slices/s at {a.width}x{a.height}); LOSO {loso['per_class']}")
    print("trained:", surface_scores(prob, 128.0, run))
    print("trained, mesh pipeline:", workflow_scores(prob, 128.0, run))
    return 0


if __name__ == "__main__":
    sys.exit(main())
