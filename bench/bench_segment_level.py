"""Issue #27, trained segmentation: can a level calibrated per model from its leave-one-slice-out
predictions replace the fixed 128? Scenario "artefacts", strokes and forest of
``bench/bench_segment.py`` (3 stroked slices, 60 trees, seed 0); the leave-one-slice-out models
(20 trees, as ``grindstack.segment.leave_one_slice_out``) give the fossil probability (0..255) of
each held-out stroke pixel, from which the candidate levels are:

* ``eer``: the level where the share of held-out green below it equals the share of held-out
  red at or above it (the errors balanced);
* ``youden``: the level that maximises the share of green above minus the share of red above
  (best separates green from red);
* ``accuracy``: the level that classifies most held-out stroke pixels as painted;
* ``f1``: the level of the best F1 score of the fossil class.

Each is scored, beside 128 and the ``--levels`` given, through the workflow's mesh pipeline
(``bench_segment.workflow_scores``) of the full model's probability volume (strokes forced):

    PYTHONPATH=src python bench/bench_segment_level.py --seed 11 [--levels 144 160]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_segment as B  # noqa: E402
from bench_artefacts import ideal_volume  # noqa: E402

import grindstack.segment as seg  # noqa: E402


def held_out(X: np.ndarray, y: np.ndarray, s: np.ndarray, threads: int) -> tuple[np.ndarray, np.ndarray]:
    """The fossil probability (0..255) of every stroke pixel from the model trained on the
    other slices' strokes (20 trees), and its label."""
    ps, ys = [], []
    for i in sorted(set(s.tolist())):
        t = s == i
        m = seg.train_classifier(X[~t], y[~t], seed=0, threads=threads, trees=20)
        ps.append(m.predict_proba(X[t])[:, list(m.classes_).index(1)] * 255.0)
        ys.append(y[t])
    return np.concatenate(ps), np.concatenate(ys)


def candidate_levels(p: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """The calibrated levels of the module docstring from held-out probabilities ``p`` and labels."""
    levels = np.arange(1, 255)
    g, r = p[y == 1], p[y == 0]
    miss = np.array([(g < v).mean() for v in levels])
    fa = np.array([(r >= v).mean() for v in levels])
    tp = np.array([(g >= v).sum() for v in levels])
    fp = np.array([(r >= v).sum() for v in levels])
    acc = (tp + np.array([(r < v).sum() for v in levels])) / len(p)
    f1 = 2 * tp / (2 * tp + fp + (len(g) - tp))
    return {"eer": float(levels[np.argmin(np.abs(miss - fa))]), "youden": float(levels[np.argmax(1 - miss - fa)]),
            "accuracy": float(levels[np.argmax(acc)]), "f1": float(levels[np.argmax(f1)])}


def main(argv=None) -> int:
    ap = B.stack_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--levels", type=float, nargs="*", default=[])
    a = ap.parse_args(argv)
    run = B.simulated(a)
    _, inside = ideal_volume(run)
    photos, labels = B.ideal_photos(run), B.stroked(run)
    n, cache = len(photos), {}

    def feats(i):
        if i not in cache:
            cache[i] = seg.slice_features(photos[i], threads=a.threads)
        return cache[i]
    t0 = time.process_time()
    X, y, s = seg.training_samples(labels, feats, n, samples_per_class=20000, seed=0)
    model = seg.train_classifier(X, y, seed=0, threads=a.threads)
    p, yy = held_out(X, y, s, a.threads)
    cands = candidate_levels(p, yy)
    print(f"seed {a.seed}: strokes on {sorted(labels)}, held-out green {int((yy == 1).sum())}, red "
          f"{int((yy == 0).sum())}; at 128 green missed {(p[yy == 1] < 128).mean():.3f}, red kept "
          f"{(p[yy == 0] >= 128).mean():.4f}; levels {cands} (train + LOSO CPU {time.process_time() - t0:.0f} s)")
    cache.clear()
    planes = seg.ProbabilityPlanes(photos.__getitem__, n, model, threads=a.threads)
    prob = np.stack([np.where(inside[k], np.where(labels[k] == 1, 255.0, np.where(labels[k] == 0, 0.0, q))
                              if k in labels else q, 0.0) for k, q in ((k, planes(k)) for k in range(n))])
    for name, level in sorted({"fixed": 128.0, **cands, **{f"given {v:g}": v for v in a.levels}}.items(),
                              key=lambda t: t[1]):
        print(f"seed {a.seed} level {level:g} ({name}):", B.workflow_scores(prob.astype(np.float32), level, run),
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
