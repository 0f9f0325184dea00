"""The classifier of trained segmentation: samples from the strokes, the forest, its
leave-one-slice-out accuracy, coarse-to-fine prediction (:class:`ProbabilityPlanes`), the model
files and the two jobs' entry points (:func:`train_from_strokes`, :func:`probability_planes`)."""

from __future__ import annotations

import importlib.metadata
import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi
from threadpoolctl import threadpool_limits

from grindstack.io import InputError, atomic_path, read_image, write_json
from grindstack.params import SegmentParams
from grindstack.qc import check, gate
from grindstack.retouch import check_object_colours, load_strokes
from grindstack.segment.features import (
    _STEP,
    NEIGHBOURS,
    SliceFeatures,
    _band_rows,
    band_planes,
    pixel_features,
    slice_features,
)

__all__ = ["ProbabilityPlanes", "accuracy_checks", "check_classes", "leave_one_slice_out", "make_classifier",
           "predict_probability", "probability_planes", "read_model", "stroke_labels", "stroked_slices",
           "train_classifier", "train_from_strokes", "training_samples", "write_model"]

_SEGMENT = SegmentParams()  # the defaults: the config schema's

_LOG = logging.getLogger("grindstack.segment")

#: coarse-to-fine prediction: the pixels of a cell whose four corners (every _STEP-th row and
#: column) are all below _SURE[0] or all above _SURE[1] (0..255) are interpolated
_SURE = (0.1 * 255, 0.9 * 255)
#: the leave-one-slice-out fits see at most this many samples (every k-th of the other slices'):
#: on the 1000x800 benchmark's 26,000 a fit, 1/4 of the cost, the accuracies within 1.3 points
#: (bench/results.md, "Trained segmentation, round 2")
_LOSO_FIT = 10_000


def stroke_labels(erase: np.ndarray, brighten: np.ndarray, objects: Sequence[np.ndarray] = ()) -> np.ndarray:
    """Labels of a mask's pixels: 0 = matrix (red), 1 = fossil (green), 2 + k = the ``k``-th
    object's colour, -1 = unlabelled."""
    labels = np.full(erase.shape, -1, np.int8)
    labels[erase] = 0
    labels[brighten] = 1
    for k, pixels in enumerate(objects):
        labels[pixels] = 2 + k
    return labels


def training_samples(labels: dict[int, np.ndarray], feats: Callable[[int], SliceFeatures], n: int, *,
                     samples_per_class: int, seed: int, n_classes: int = 2
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The training pixels: at most ``samples_per_class`` per class (``0 .. n_classes - 1``),
    drawn (seeded) evenly from the labelled slices. Returns ``X (m, n_features)``, ``y (m,)``
    and the slice index of each sample."""
    rng = np.random.default_rng(seed)
    per_slice = max(1, samples_per_class // max(1, len(labels)))
    xs, ys, ss = [], [], []
    for i in sorted(labels):
        lab = labels[i]
        picks = []
        for cls in range(n_classes):
            r, c = np.nonzero(lab == cls)
            if len(r) > per_slice:
                pick = np.sort(rng.choice(len(r), per_slice, replace=False))
                r, c = r[pick], c[pick]
            picks.append((r, c, cls))
        if sum(len(r) for r, _, _ in picks):  # both classes' features in one pass over the slice
            xs.append(pixel_features(feats, n, i, (np.concatenate([p[0] for p in picks]),
                                                   np.concatenate([p[1] for p in picks]))))
            ys += [np.full(len(r), cls, np.int8) for r, _, cls in picks]
            ss.append(np.full(len(xs[-1]), i, np.int32))
    if not xs:
        return np.zeros((0, 0), np.float32), np.zeros(0, np.int8), np.zeros(0, np.int32)
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(ss)


def make_classifier(kind: str = "et", *, seed: int = _SEGMENT.seed, threads: int = 1,
                    trees: int = _SEGMENT.trees):
    """A fresh, seeded classifier with unweighted classes (the module docstring says why): ``et``
    (ExtraTreesClassifier, the default), ``rf`` (RandomForestClassifier) or ``hgb`` (boosting)."""
    # imported here: scikit-learn's ensembles take ~1.5 s to import, which every volume slab job
    # (the volume stage imports this module) would pay, though only trained specimens use them
    from sklearn.ensemble import ExtraTreesClassifier, HistGradientBoostingClassifier, RandomForestClassifier

    if kind in ("et", "rf"):
        forest = ExtraTreesClassifier if kind == "et" else RandomForestClassifier
        return forest(n_estimators=int(trees), min_samples_leaf=2, max_features=0.25, random_state=seed,
                      n_jobs=max(1, int(threads)))
    return HistGradientBoostingClassifier(max_iter=int(trees), learning_rate=0.1, max_leaf_nodes=31,
                                          early_stopping=False, random_state=seed)


def check_classes(y: np.ndarray, where: str, objects: dict[str, str] | None = None) -> None:
    """Both classes, and each object of ``objects`` (``{name: "#RRGGBB"}``, classes 2, 3, ...),
    need strokes: else a one-line error naming the folder and the fix."""
    missing = [name for cls, name in ((1, "fossil (green)"), (0, "matrix (red)")) if not np.any(y == cls)]
    if missing:
        raise InputError(f"{where}: segment.method trained, but no {' and no '.join(missing)} strokes were found; "
                         "paint a few strokes of each class (green on fossil, red on matrix) on 1-3 slices")
    lost = [f"{name!r} ({colour})" for k, (name, colour) in enumerate((objects or {}).items()) if not np.any(y == 2 + k)]
    if lost:
        raise InputError(f"{where}: segment.objects {', '.join(lost)}: no strokes of that colour were found; paint a "
                         "few strokes in the object's colour (exactly it, a hard brush) on it on 1-3 slices, or "
                         "remove the object from segment.objects")


def train_classifier(X: np.ndarray, y: np.ndarray, *, kind: str = "et", seed: int = _SEGMENT.seed,
                     threads: int = 1, trees: int = _SEGMENT.trees):
    """Fit :func:`make_classifier` on the samples (threads limited to ``threads``)."""
    model = make_classifier(kind, seed=seed, threads=threads, trees=trees)
    with threadpool_limits(limits=max(1, int(threads))):
        model.fit(X, y)
    return model


def leave_one_slice_out(X: np.ndarray, y: np.ndarray, s: np.ndarray, *, kind: str = "et",
                        seed: int = _SEGMENT.seed, threads: int = 1, trees: int = 10,
                        class_names: Sequence[str] = ("matrix", "fossil"), max_fit: int = _LOSO_FIT) -> dict:
    """Accuracy on each labelled slice of a model trained on the others' strokes (a lighter
    model of ``trees`` trees on at most ``max_fit`` of the other slices' samples, every k-th:
    one fit per labelled slice; the check asks whether the strokes agree, not how good the
    final model is; every held-out sample is classified).

    Returns ``{"per_class": {"matrix": a, "fossil": a, <object>: a ...} or None, "per_slice":
    {i: a}, "per_slice_class": {i: {"matrix": a, "fossil": a, ...}}}`` (shares 0..1 of the
    held-out stroke pixels classified as painted, by ``class_names`` of the classes 0, 1, ...;
    None with fewer than two labelled slices, or for a class without strokes on that slice).
    ``per_slice`` pools a slice's classes (the matrix's many strokes dominate it);
    ``per_slice_class`` is what :func:`accuracy_checks` names slices by."""
    slices = sorted(set(s.tolist()))
    if len(slices) < 2:
        return {"per_class": None, "per_slice": {}, "per_slice_class": {}}
    right = {c: [0, 0] for c in range(len(class_names))}
    per_slice, per_slice_class = {}, {}
    for i in slices:
        test = s == i
        if len(set(y[~test].tolist())) < 2:
            continue
        every = max(1, -(-int((~test).sum()) // max(1, int(max_fit))))
        pred = train_classifier(X[~test][::every], y[~test][::every], kind=kind, seed=seed, threads=threads,
                                trees=trees).predict(X[test])
        ok = pred == y[test]
        per_slice[int(i)] = float(ok.mean())
        per_slice_class[int(i)] = {}
        for cls, name in enumerate(class_names):
            m = y[test] == cls
            right[cls][0] += int(ok[m].sum())
            right[cls][1] += int(m.sum())
            per_slice_class[int(i)][name] = float(ok[m].mean()) if m.any() else None
    per_class = {name: (right[c][0] / right[c][1] if right[c][1] else None) for c, name in enumerate(class_names)}
    return {"per_class": per_class, "per_slice": per_slice, "per_slice_class": per_slice_class}


def _cells(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The coarse grid of an axis of ``n`` px (every :data:`_STEP`-th pixel and the last), and
    per pixel its cell (the grid point at or before it) and its weight towards the next point."""
    grid = np.arange(0, n, _STEP)
    if grid[-1] != n - 1:
        grid = np.append(grid, n - 1)
    px = np.arange(n)
    cell = np.minimum(np.searchsorted(grid, px, side="right") - 1, len(grid) - 2)
    return grid, cell, ((px - grid[cell]) / (grid[cell + 1] - grid[cell])).astype(np.float32)


def _coarse_to_fine(planes: np.ndarray, proba: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """The probability ``(R, w)`` of a band of feature planes ``(k, R, w)``: ``proba`` asked
    on the coarse grid (:func:`_cells`), interpolated bilinearly inside the cells whose four
    corners are all sure (below / above :data:`_SURE`) and whose neighbour cells are too,
    asked again at every pixel of the others."""
    k, R, w = planes.shape
    if R < 2 or w < 2:
        return proba(np.ascontiguousarray(planes.reshape(k, -1).T)).reshape(R, w)
    gr, cr, wr = _cells(R)
    gc, cc, wc = _cells(w)
    P = proba(np.ascontiguousarray(planes[:, gr][:, :, gc].reshape(k, -1).T)).reshape(len(gr), len(gc))
    sure = []
    for side in (P < _SURE[0], P > _SURE[1]):
        sure.append(side[:-1, :-1] & side[1:, :-1] & side[:-1, 1:] & side[1:, 1:])
    unsure = ndi.binary_dilation(~(sure[0] | sure[1]), structure=np.ones((3, 3), bool))
    rows = P[cr] + wr[:, None] * (P[cr + 1] - P[cr])
    out = rows[:, cc] + wc[None, :] * (rows[:, cc + 1] - rows[:, cc])
    ask = np.flatnonzero(unsure[cr][:, cc])
    if len(ask):  # gathered by index: half the cost of a boolean mask over the planes
        out.flat[ask] = proba(np.ascontiguousarray(planes.reshape(k, -1)[:, ask].T))
    return out


def predict_probability(model, feats: Callable[[int], SliceFeatures], n: int, i: int, *,
                        threads: int = 1, cls: int = 1) -> np.ndarray:
    """The probability of class ``cls`` (1: the fossil; 2, 3, ...: an object) of every pixel of
    slice ``i``, float32 ``(h, w)`` in 0..255, a band of rows at a time (:func:`_coarse_to_fine`;
    each band's features reach the next band's first grid row, which closes its last cells)."""
    f = feats(i)
    h, w = f.h, f.w
    step = _band_rows(w)
    out = np.empty((h, w), np.float32)
    column = list(model.classes_).index(cls)

    def proba(X):
        return model.predict_proba(X)[:, column].astype(np.float32) * np.float32(255.0)
    with threadpool_limits(limits=max(1, int(threads))):
        for r0 in range(0, h, step):
            r1, r1e = min(h, r0 + step), min(h, r0 + step + 1)
            out[r0:r1] = _coarse_to_fine(band_planes(feats, n, i, r0, r1e), proba)[:r1 - r0]
    return out


class ProbabilityPlanes:
    """Fossil probability planes of a stack, each slice's features computed once and kept
    while its neighbours need them (the last ``2 * max(NEIGHBOURS) + 1`` slices).

    Parameters
    ----------
    read : callable
        ``read(i) -> ndarray``: the registered slice ``i`` (0-based, kept slices).
    n : int
        Number of kept slices.
    model
        A fitted classifier of :func:`train_classifier`.
    threads : int
        The job's threads.
    cls : int
        The class whose probability the planes are (1: the fossil; 2, 3, ...: an object).
    """

    def __init__(self, read: Callable[[int], np.ndarray], n: int, model, *, threads: int = 1, cls: int = 1):
        self.read, self.n, self.model, self.threads, self.cls = read, n, model, int(threads), int(cls)
        self._cache: dict[int, SliceFeatures] = {}

    def features(self, i: int) -> SliceFeatures:
        if i not in self._cache:
            self._cache[i] = slice_features(self.read(i), threads=self.threads)
        return self._cache[i]

    def __call__(self, i: int) -> np.ndarray:
        """The probability plane (0..255, float32) of kept slice ``i`` (slices are asked for
        in stack order: the features of those no neighbour needs any more are dropped)."""
        reach = max(abs(d) for d in NEIGHBOURS)
        for j in [j for j in self._cache if abs(j - i) > reach]:
            del self._cache[j]
        return predict_probability(self.model, self.features, self.n, i, threads=self.threads, cls=self.cls)


def _sklearn_version() -> str:
    """The installed scikit-learn's version, read without importing it."""
    return importlib.metadata.version("scikit-learn")


def write_model(model, path: Path) -> None:
    """Save a fitted classifier with joblib (atomically; scikit-learn's version is recorded
    in the training JSON: a model loads only under the same version)."""
    import joblib  # here, not at the top: only trained specimens' jobs write or read a model (~0.1 s)

    with atomic_path(Path(path)) as tmp:
        joblib.dump(model, tmp)


def read_model(path: Path, version: str | None = None):
    """Load a classifier of :func:`write_model`; ``version`` (the scikit-learn that made it)
    must be the installed one."""
    if version is not None and version != _sklearn_version():
        raise InputError(f"{path}: made by scikit-learn {version} but {_sklearn_version()} is installed; "
                         "rerun segment_train (delete the file)")
    import joblib  # as in write_model

    return joblib.load(Path(path))


# ----------------------------------------------------------------------------- the train job


def stroked_slices(masks: dict[str, Path], names: list[str], hw: tuple[int, int],
                   colours: dict[str, tuple[int, int, int]] | None = None) -> dict[int, np.ndarray]:
    """The labels (:func:`stroke_labels`) of every slice with a mask that holds strokes, by
    stack index (kept slices); with the objects' ``colours``, their strokes too."""
    index = {n: i for i, n in enumerate(names)}
    labels = {}
    for name, path in sorted(masks.items()):
        if name in index:
            erase, brighten, objects, _ = load_strokes(Path(path), hw, colours or {})
            objects = list(objects.values())
            if erase.any() or brighten.any() or any(m.any() for m in objects):
                labels[index[name]] = stroke_labels(erase, brighten, objects)
    return labels


def accuracy_checks(loso: dict, names: list[str], min_accuracy: float, where: str) -> list:
    """QC of the leave-one-slice-out accuracy: a warning when a class is below ``min_accuracy``
    (naming the slices where that class is below it, with its accuracy there: the slices
    whose strokes the model disagrees with) or when it cannot be measured."""
    per_class = loso["per_class"]
    if per_class is None:
        return [check("segment", "loso_accuracy", None, f">= {100 * min_accuracy:g} %", bad=True, level="warning",
                      message="strokes on one slice only: the leave-one-slice-out accuracy cannot be measured",
                      fix=f"paint strokes on a second slice ({where})")]
    worst = min((a for a in per_class.values() if a is not None), default=None)
    weak = [name for name, a in per_class.items() if a is not None and a < min_accuracy]
    bad_slices = _weak_slices(loso.get("per_slice_class", {}), names, weak, min_accuracy)
    classes = ", ".join(f"{name} {_pct(a)}" for name, a in per_class.items())
    return [check("segment", "loso_accuracy", None if worst is None else round(100 * worst, 2),
                  f">= {100 * min_accuracy:g} %", unit="%", bad=worst is None or worst < min_accuracy,
                  level="warning",
                  message=(f"leave-one-slice-out accuracy ({classes}) is below {100 * min_accuracy:g} %; the model "
                           f"disagrees with the strokes of {', '.join(bad_slices) or 'no single slice'}"),
                  fix=f"check those strokes (red = matrix, green = fossil) or paint more on other slices ({where})")]


def _weak_slices(per_slice_class: dict, names: list[str], weak: list[str], limit: float) -> list[str]:
    """``"<slice> (<class> <accuracy>, ...)"`` for each slice where a class of ``weak`` is below
    ``limit`` (the held-out accuracy of that class's strokes on that slice)."""
    out = []
    for i, acc in sorted(per_slice_class.items()):
        low = [f"{c} {_pct(acc.get(c))}" for c in weak if acc.get(c) is not None and acc[c] < limit]
        if low:
            out.append(f"{names[i]} ({', '.join(low)})")
    return out


def _pct(a) -> str:
    return "n/a" if a is None else f"{100 * a:.1f} %"


def _reader(paths: list[Path]) -> Callable[[int], SliceFeatures]:
    """``feats(i)``: the features of slice ``i``, the last ``2 * max(NEIGHBOURS) + 1`` slices
    asked for kept (:func:`training_samples` visits the stroked slices in order, each with its
    neighbours: the memory of a few slices, however many are stroked)."""
    cache: dict[int, SliceFeatures] = {}
    keep = 2 * max(abs(d) for d in NEIGHBOURS) + 1

    def feats(i: int) -> SliceFeatures:
        if i not in cache:
            if len(cache) >= keep:
                del cache[next(iter(cache))]
            cache[i] = slice_features(read_image(paths[i]), threads=feats.threads)
        return cache[i]
    feats.threads = 1
    return feats


def train_from_strokes(slice_paths: list[Path], masks: dict[str, Path], params: SegmentParams, out_model: Path,
                       out_json: Path, *, where: str, specimen: str, threads: int = 1,
                       log: logging.Logger | None = None) -> dict:
    """The ``segment_train`` job: read the stroked slices and their neighbours ±2 only, train
    the classifier, write it (:func:`write_model`) and its record (class counts, feature
    importances, leave-one-slice-out accuracy per class, per slice and per class on each slice, QC
    checks).

    With ``params.objects`` (``{name: "#RRGGBB"}``), each object is one more class (2, 3, ...
    in its order) and the record names the classes (``classes``) and counts them all.

    Raises
    ------
    InputError
        No strokes of a class (fossil, matrix or an object), or a bad object colour, before
        any training.
    """
    log = log or _LOG
    paths = [Path(p) for p in slice_paths]
    names = [p.stem for p in paths]
    hw = read_image(paths[0]).shape[:2]
    objects = dict(params.objects)
    labels = stroked_slices(masks, names, hw, check_object_colours(objects, where) if objects else None)
    check_classes(np.concatenate([lab[lab >= 0] for lab in labels.values()]) if labels else np.zeros(0), where,
                  objects)
    classes = ["matrix", "fossil", *objects]
    feats = _reader(paths)
    feats.threads = threads
    X, y, s = training_samples(labels, feats, len(paths), samples_per_class=params.samples_per_class,
                               seed=params.seed, n_classes=len(classes))
    log.info("training on %d fossil and %d matrix pixels of %d slices (%s), %d features", (y == 1).sum(),
             (y == 0).sum(), len(labels), ", ".join(names[i] for i in sorted(labels)), X.shape[1])
    for k, name in enumerate(objects, start=2):
        log.info("object %s (%s): %d pixels", name, objects[name], (y == k).sum())
    model = train_classifier(X, y, seed=params.seed, threads=threads, trees=params.trees)
    loso = leave_one_slice_out(X, y, s, seed=params.seed, threads=threads, class_names=classes)
    checks = accuracy_checks(loso, names, params.min_accuracy, where)
    write_model(model, out_model)
    record = {
        "classifier": type(model).__name__, "scikit_learn": _sklearn_version(),
        # without objects, the record of the two-class model as before
        "params": {k: v for k, v in params.as_dict().items() if k != "objects" or v},
        **({"classes": classes} if objects else {}),
        "stroked_slices": [names[i] for i in sorted(labels)],
        "class_counts": {name: int((y == k).sum()) for k, name in enumerate(classes)},
        "stroke_pixels": {names[i]: {name: int((lab == k).sum()) for k, name in enumerate(classes)}
                          for i, lab in sorted(labels.items())},
        "n_features": int(X.shape[1]), "feature_importances": [round(float(v), 6) for v in model.feature_importances_],
        "loso_accuracy": {"per_class": loso["per_class"],
                          "per_slice": {names[i]: a for i, a in sorted(loso["per_slice"].items())},
                          "per_slice_class": {names[i]: a for i, a in sorted(loso["per_slice_class"].items())}},
        "qc": gate(checks, specimen=specimen, log=log),
    }
    write_json(Path(out_json), record)
    return record


def probability_planes(slice_paths: Sequence[Path], model_files: Sequence[Path], *, threads: int = 1,
                       object_name: str | None = None) -> ProbabilityPlanes:
    """The probability planes of a stack from the ``segment_train`` outputs ``(model, record)``
    (the record names the scikit-learn that made the model, and its classes): of the fossil,
    or of the object ``object_name`` of ``segment.objects``."""
    paths = [Path(p) for p in slice_paths]
    record = json.loads(Path(model_files[1]).read_text())
    model = read_model(Path(model_files[0]), record["scikit_learn"])
    cls = 1
    if object_name is not None:
        classes = record.get("classes", ["matrix", "fossil"])
        if object_name not in classes[2:]:
            raise InputError(f"{model_files[1]}: the model has no object {object_name!r} (its classes: "
                             f"{', '.join(classes)}); rerun segment_train (delete the file)")
        cls = classes.index(object_name)
    return ProbabilityPlanes(lambda i: read_image(paths[i]), len(paths), model, threads=threads, cls=cls)
