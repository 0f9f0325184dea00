"""Scenario "artefacts" (issue #27): threshold-only against segment.method trained from strokes
on 3 slices, scored like ``bench/bench_artefacts.py`` (photos brought back to the ideal frame
with the simulator's own jitter; mesh of the volume at its threshold against the true surface).

Strokes are painted from the truth as a user would: green along the fossil a px inside its
outline, red on a ring 2-4 px outside it, on the grains and ghosts, and on far matrix.

    PYTHONPATH=src python bench/bench_segment.py [--width 240 --height 200 --slices 40 --seed 7 --kind rf]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_artefacts import ideal_volume, surface_scores  # noqa: E402

from grindstack.geometry import warp_matrix_for_output  # noqa: E402
from grindstack.io import read_image  # noqa: E402
from grindstack.segment import (  # noqa: E402
    ProbabilityPlanes,
    leave_one_slice_out,
    slice_features,
    train_classifier,
    training_samples,
)
from grindstack.simulate import simulate_run  # noqa: E402
from grindstack.simulate.artefacts import artefact_masks  # noqa: E402
from grindstack.simulate.truth import load_truth  # noqa: E402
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
    """Labels (0 matrix, 1 fossil, -1 none) of one slice, painted from the truth."""
    h, w = fossil.shape
    rows = (np.arange(h)[:, None] % 10) < 3
    green = ndimage.binary_erosion(fossil, iterations=1)
    ring = ndimage.binary_dilation(fossil, iterations=4) & ~ndimage.binary_dilation(fossil, iterations=2)
    far = ~ndimage.binary_dilation(fossil, iterations=15) & rows & ((np.arange(w)[None, :] % 20) < 4)
    red = ((ring & ((np.arange(w)[None, :] % 12) < 6)) | ndimage.binary_erosion(junk) | far) & ~fossil
    lab = np.full((h, w), -1, np.int8)
    lab[red] = 0
    lab[green] = 1
    return lab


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
    print("threshold only:", surface_scores(vol, t, run))
    photos = ideal_photos(run)
    fossil = np.load(run / "truth" / "fossil.npz")["fossil"]
    art = artefact_masks(run)
    n = len(photos)
    zs = np.nonzero(fossil.any(axis=(1, 2)))[0]  # the slices that hold fossil, spread over them
    stroked = [int(zs[len(zs) // 6]), int(zs[len(zs) // 2]), int(zs[(5 * len(zs)) // 6])]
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
