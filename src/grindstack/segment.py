"""Trained segmentation: fossil from matrix by a classifier trained on a few painted strokes.

Where one grey threshold cannot separate the fossil (a reduction halo bleaches it to the
matrix's grey, ghosts of the slices beneath shine through translucent calcite, dark grains
threshold as fossil), ``segment.method: trained`` learns it from the retouch strokes: the
**green** pixels of ``retouch/<specimen>/<slice>.png`` are fossil samples, the **red** ones
matrix samples (:func:`stroke_labels`); slices without a mask file are unlabelled. Each
object of ``segment.objects`` (``{name: "#RRGGBB"}``) is one more class (2, 3, ... in its
order), sampled from the pixels of its colour (:func:`grindstack.retouch.load_strokes`); an
object's reconstruction is then its class's probability (:func:`probability_planes`).

Features (:func:`slice_features`, computed once per slice and reused for its neighbours)
-------------------------------------------------------------------------------------
Per pixel of the registered colour slice, every channel (0..1):

* ``skimage.feature.multiscale_basic_features`` at σ = 1, 2, 4, 8, 16 px: Gaussian
  intensity, gradient magnitude and the two Hessian eigenvalues (texture);
* local contrast: the Gaussian at σ 1 and 4 px minus the neighbourhood mean at σ 32 px
  (bleached fossil in a halo is still darker than the halo around it);
* of the slices ±1 and ±2 (a ghost is the next slices' fossil showing through): their
  intensities and local contrasts (:func:`neighbour_features`).

Classifier (:func:`train_classifier`)
-------------------------------------
scikit-learn's ``RandomForestClassifier`` (60 trees, leaves of at least 2 samples), seeded,
on at most ``samples_per_class`` pixels per class drawn evenly from the stroked slices, with
unweighted classes: the strokes' own class shares are the prior. Balanced class weights
(each class weighted by the inverse of its share) were measured worse on the artefact
scenario (``bench/bench_segment.py``, strokes as README "Fossil from matrix" asks for: red
hugging the outline and on the matrix, green along thin parts): they weight the few fossil
pixels ~16-fold, so matrix texture, grains and the ring just outside the outline reach 0.5
(mesh -> truth 1.41 / 1.93 px against 0.60 / 0.79 px unweighted on seeds 7 / 11). Chosen over ``HistGradientBoostingClassifier`` (60 iterations) by a measured
comparison on the halo phantom of ``tests/test_segment.py`` (2 shared cores): accuracy on an
unstroked slice 0.95 (forest) against 0.98 (boosting), but fitting 0.75 s against 2.7 s and
predicting 442,368 pixels of 150 features 3.3 s against 31 s: prediction runs over every pixel
of every slice, so it decides (the forest's trees are evaluated in parallel by the job's
threads; the boosting's per-sample loop was not competitive here).

Prediction (:class:`ProbabilityPlanes`) gives the fossil probability 0..255 of every pixel
of a slice; the volume is then made of these planes (threshold 128 unless set).
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import joblib
import numpy as np
from scipy import ndimage as ndi
from skimage.feature import multiscale_basic_features
from threadpoolctl import threadpool_limits

from grindstack.io import InputError, atomic_path, read_image, write_json
from grindstack.params import SegmentParams
from grindstack.qc import check, gate
from grindstack.retouch import check_object_colours, load_mask, load_strokes

__all__ = [
    "CONTRAST_SIGMAS",
    "NEIGHBOURS",
    "SIGMAS",
    "ProbabilityPlanes",
    "leave_one_slice_out",
    "make_classifier",
    "neighbour_features",
    "probability_planes",
    "pixel_features",
    "predict_probability",
    "slice_features",
    "stroke_labels",
    "train_classifier",
    "train_from_strokes",
    "training_samples",
]

_SEGMENT = SegmentParams()  # the defaults: the config schema's

_LOG = logging.getLogger("grindstack.segment")

#: σ (px) of the multiscale features
SIGMAS = (1.0, 2.0, 4.0, 8.0, 16.0)
#: (fine σ, neighbourhood σ) pairs of the local contrast features, px
CONTRAST_SIGMAS = ((1.0, 32.0), (4.0, 32.0))
#: the neighbouring slices whose features every pixel also gets (offsets in the stack)
NEIGHBOURS = (-2, -1, 1, 2)
#: pixels predicted per batch (bounds the feature matrix held at once)
_BATCH = 200_000


def _unit(image: np.ndarray) -> np.ndarray:
    """A slice as float32 ``(h, w, c)`` in 0..1 (integer types scaled by their maximum)."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None]
    if np.issubdtype(img.dtype, np.integer):
        return img.astype(np.float32) / float(np.iinfo(img.dtype).max)
    return img.astype(np.float32)


@dataclasses.dataclass(frozen=True)
class SliceFeatures:
    """The features of one slice: ``own`` (h, w, n_own) and the reduced ``shared`` set
    (h, w, n_shared) that its neighbours use, both float32."""

    own: np.ndarray
    shared: np.ndarray


def slice_features(image: np.ndarray, *, threads: int = 1) -> SliceFeatures:
    """The per-pixel features of one registered slice (see the module docstring).

    Parameters
    ----------
    image : ndarray (h, w) or (h, w, c)
        The registered slice (uint8/uint16 or float 0..1).
    threads : int
        Worker threads of the filter bank.
    """
    img = _unit(image)
    base = multiscale_basic_features(img, intensity=True, edges=True, texture=True, sigma_min=SIGMAS[0],
                                     sigma_max=SIGMAS[-1], num_sigma=len(SIGMAS), channel_axis=-1,
                                     workers=max(1, int(threads)))
    contrast = []
    for fine, wide in CONTRAST_SIGMAS:
        for c in range(img.shape[2]):
            ch = img[:, :, c]
            contrast.append(ndi.gaussian_filter(ch, fine) - ndi.gaussian_filter(ch, wide))
    contrast = np.stack(contrast, axis=-1).astype(np.float32)
    # multiscale_basic_features: per channel, the intensities (one per σ) come first
    per_channel = base.shape[-1] // img.shape[2]
    intensity = base[..., [c * per_channel + k for c in range(img.shape[2]) for k in range(len(SIGMAS))]]
    shared = np.concatenate([intensity, contrast], axis=-1).astype(np.float32)
    return SliceFeatures(np.concatenate([base.astype(np.float32), contrast], axis=-1), shared)


def neighbour_features(n: int, i: int) -> list[int]:
    """The stack indices whose shared features slice ``i`` of ``n`` gets (:data:`NEIGHBOURS`),
    clamped at the stack's ends (the first slice uses itself for its missing ones)."""
    return [min(max(i + d, 0), n - 1) for d in NEIGHBOURS]


def pixel_features(feats: Callable[[int], SliceFeatures], n: int, i: int,
                   where: tuple[np.ndarray, np.ndarray] | slice | None = None) -> np.ndarray:
    """The feature matrix ``(pixels, n_features)`` of slice ``i``: its own features and its
    neighbours' shared ones, at the pixels ``where`` (row/col index arrays, a row slice of
    the slice, or None: every pixel)."""
    def pick(a):
        if where is None:
            return a.reshape(-1, a.shape[-1])
        if isinstance(where, slice):
            return a[where].reshape(-1, a.shape[-1])
        return a[where]
    parts = [pick(feats(i).own)] + [pick(feats(j).shared) for j in neighbour_features(n, i)]
    return np.concatenate(parts, axis=1)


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
        for cls in range(n_classes):
            r, c = np.nonzero(lab == cls)
            if len(r) > per_slice:
                pick = np.sort(rng.choice(len(r), per_slice, replace=False))
                r, c = r[pick], c[pick]
            if len(r):
                xs.append(pixel_features(feats, n, i, (r, c)))
                ys.append(np.full(len(r), cls, np.int8))
                ss.append(np.full(len(r), i, np.int32))
    if not xs:
        return np.zeros((0, 0), np.float32), np.zeros(0, np.int8), np.zeros(0, np.int32)
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(ss)


def make_classifier(kind: str = "rf", *, seed: int = _SEGMENT.seed, threads: int = 1,
                    trees: int = _SEGMENT.trees):
    """A fresh, seeded classifier with unweighted classes (the module docstring says why):
    ``rf`` (RandomForestClassifier, the default) or ``hgb`` (HistGradientBoostingClassifier)."""
    # imported here: scikit-learn's ensembles take ~1.5 s to import, which every volume slab job
    # (the volume stage imports this module) would pay, though only trained specimens use them
    from sklearn.ensemble import HistGradientBoostingClassifier, RandomForestClassifier

    if kind == "rf":
        return RandomForestClassifier(n_estimators=int(trees), min_samples_leaf=2, random_state=seed,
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


def train_classifier(X: np.ndarray, y: np.ndarray, *, kind: str = "rf", seed: int = _SEGMENT.seed,
                     threads: int = 1, trees: int = _SEGMENT.trees):
    """Fit :func:`make_classifier` on the samples (threads limited to ``threads``)."""
    model = make_classifier(kind, seed=seed, threads=threads, trees=trees)
    with threadpool_limits(limits=max(1, int(threads))):
        model.fit(X, y)
    return model


def leave_one_slice_out(X: np.ndarray, y: np.ndarray, s: np.ndarray, *, kind: str = "rf",
                        seed: int = _SEGMENT.seed, threads: int = 1, trees: int = 20,
                        class_names: Sequence[str] = ("matrix", "fossil")) -> dict:
    """Accuracy on each labelled slice of a model trained on the others' strokes (a lighter
    model of ``trees`` trees: one fit per labelled slice; the check asks whether the strokes
    agree, not how good the final model is).

    Returns ``{"per_class": {"matrix": a, "fossil": a, <object>: a ...} or None, "per_slice":
    {i: a}}`` (shares 0..1 of the held-out stroke pixels classified as painted, by
    ``class_names`` of the classes 0, 1, ...; None with fewer than two labelled slices)."""
    slices = sorted(set(s.tolist()))
    if len(slices) < 2:
        return {"per_class": None, "per_slice": {}}
    right = {c: [0, 0] for c in range(len(class_names))}
    per_slice = {}
    for i in slices:
        test = s == i
        if len(set(y[~test].tolist())) < 2:
            continue
        pred = train_classifier(X[~test], y[~test], kind=kind, seed=seed, threads=threads,
                                trees=trees).predict(X[test])
        ok = pred == y[test]
        per_slice[int(i)] = float(ok.mean())
        for cls in right:
            m = y[test] == cls
            right[cls][0] += int(ok[m].sum())
            right[cls][1] += int(m.sum())
    per_class = {name: (right[c][0] / right[c][1] if right[c][1] else None) for c, name in enumerate(class_names)}
    return {"per_class": per_class, "per_slice": per_slice}


def predict_probability(model, feats: Callable[[int], SliceFeatures], n: int, i: int, *,
                        threads: int = 1, cls: int = 1) -> np.ndarray:
    """The probability of class ``cls`` (1: the fossil; 2, 3, ...: an object) of every pixel of
    slice ``i``, float32 ``(h, w)`` in 0..255, predicted a batch of rows at a time."""
    h, w = feats(i).own.shape[:2]
    rows = max(1, _BATCH // max(1, w))
    out = np.empty((h, w), np.float32)
    fossil = list(model.classes_).index(cls)
    with threadpool_limits(limits=max(1, int(threads))):
        for r0 in range(0, h, rows):
            sl = slice(r0, min(h, r0 + rows))
            out[sl] = model.predict_proba(pixel_features(feats, n, i, sl))[:, fossil].reshape(-1, w) * 255.0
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
    with atomic_path(Path(path)) as tmp:
        joblib.dump(model, tmp)


def read_model(path: Path, version: str | None = None):
    """Load a classifier of :func:`write_model`; ``version`` (the scikit-learn that made it)
    must be the installed one."""
    if version is not None and version != _sklearn_version():
        raise InputError(f"{path}: made by scikit-learn {version} but {_sklearn_version()} is installed; "
                         "rerun segment_train (delete the file)")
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
            if colours:
                erase, brighten, objects, _ = load_strokes(Path(path), hw, colours)
                objects = list(objects.values())
            else:
                (erase, brighten, _), objects = load_mask(Path(path), hw), []
            if erase.any() or brighten.any() or any(m.any() for m in objects):
                labels[index[name]] = stroke_labels(erase, brighten, objects)
    return labels


def accuracy_checks(loso: dict, names: list[str], min_accuracy: float, where: str) -> list:
    """QC of the leave-one-slice-out accuracy: a warning when a class is below ``min_accuracy``
    (naming the slices whose strokes the model disagrees with) or when it cannot be measured."""
    per_class = loso["per_class"]
    if per_class is None:
        return [check("segment", "loso_accuracy", None, f">= {100 * min_accuracy:g} %", bad=True, level="warning",
                      message="strokes on one slice only: the leave-one-slice-out accuracy cannot be measured",
                      fix=f"paint strokes on a second slice ({where})")]
    worst = min((a for a in per_class.values() if a is not None), default=None)
    bad_slices = [names[i] for i, a in sorted(loso["per_slice"].items()) if a < min_accuracy]
    classes = ", ".join(f"{name} {_pct(a)}" for name, a in per_class.items())
    return [check("segment", "loso_accuracy", None if worst is None else round(100 * worst, 2),
                  f">= {100 * min_accuracy:g} %", unit="%", bad=worst is None or worst < min_accuracy,
                  level="warning",
                  message=(f"leave-one-slice-out accuracy ({classes}) is below {100 * min_accuracy:g} %; the model "
                           f"disagrees with the strokes of {', '.join(bad_slices) or 'no single slice'}"),
                  fix=f"check those strokes (red = matrix, green = fossil) or paint more on other slices ({where})")]


def _pct(a) -> str:
    return "n/a" if a is None else f"{100 * a:.1f} %"


def _reader(paths: list[Path]) -> Callable[[int], SliceFeatures]:
    cache: dict[int, SliceFeatures] = {}

    def feats(i: int) -> SliceFeatures:
        if i not in cache:
            cache[i] = slice_features(read_image(paths[i]), threads=feats.threads)
        return cache[i]
    feats.threads = 1
    return feats


def train_from_strokes(slice_paths: list[Path], masks: dict[str, Path], params: SegmentParams, out_model: Path,
                       out_json: Path, *, where: str, specimen: str, threads: int = 1,
                       log: logging.Logger | None = None) -> dict:
    """The ``segment_train`` job: read the stroked slices and their neighbours ±2 only, train
    the classifier, write it (:func:`write_model`) and its record (class counts, feature
    importances, leave-one-slice-out accuracy per class and per slice, QC checks).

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
        "classifier": "RandomForestClassifier", "scikit_learn": _sklearn_version(),
        # without objects, the record of the two-class model as before
        "params": {k: v for k, v in params.as_dict().items() if k != "objects" or v},
        **({"classes": classes} if objects else {}),
        "stroked_slices": [names[i] for i in sorted(labels)],
        "class_counts": {name: int((y == k).sum()) for k, name in enumerate(classes)},
        "stroke_pixels": {names[i]: {name: int((lab == k).sum()) for k, name in enumerate(classes)}
                          for i, lab in sorted(labels.items())},
        "n_features": int(X.shape[1]), "feature_importances": [round(float(v), 6) for v in model.feature_importances_],
        "loso_accuracy": {"per_class": loso["per_class"],
                          "per_slice": {names[i]: a for i, a in sorted(loso["per_slice"].items())}},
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
