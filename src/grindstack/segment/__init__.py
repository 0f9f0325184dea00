"""Trained segmentation: fossil from matrix by a classifier trained on a few painted strokes.

Where one grey threshold cannot separate the fossil (a reduction halo bleaches it to the
matrix's grey, ghosts of the slices beneath shine through translucent calcite, dark grains
threshold as fossil), ``segment.method: trained`` learns it from the retouch strokes: the
**green** pixels of ``retouch/<specimen>/<slice>.png`` are fossil samples, the **red** ones
matrix samples (:func:`stroke_labels`); slices without a mask file are unlabelled. Each
object of ``segment.objects`` (``{name: "#RRGGBB"}``) is one more class (2, 3, ... in its
order), sampled from the pixels of its colour (:func:`grindstack.retouch.load_strokes`); an
object's reconstruction is then its class's probability (:func:`probability_planes`).

Features (:class:`SliceFeatures`, a band of rows at a time)
-----------------------------------------------------------
Per pixel of the registered colour slice, every channel (0..1), 120 for RGB:

* at σ = 1, 2, 4, 8, 16 px: the Gaussian and its two Hessian eigenvalues (texture), at σ 8
  and 16 px also its gradient magnitude (Sobel), as ``skimage.feature.multiscale_basic_features``
  computes them (``own``: 51);
* local contrast: the Gaussian at σ 1 and 4 px minus the neighbourhood mean at σ 32 px
  (bleached fossil in a halo is still darker than the halo around it), and at σ 2 px minus
  the mean at σ 16 px (the halo's outer edge: matrix darker than the bright halo beside it) (9);
* of the slices ±1 and ±2 (a ghost is the next slices' fossil showing through): per channel
  their Gaussians at σ 1 and 2 px and local contrasts (:func:`neighbour_features`;
  ``shared``: 4 x 15; bench/results.md "Trained segmentation, round 3" for what was dropped).

Cost and memory: responses at σ >= 8 px (and the σ 16 and 32 px means) are computed once per slice
on the image averaged down by σ/4 px blocks, where their Gaussian is 4 px wide (a pyramid),
and brought back bilinearly; those at σ 1, 2 and 4 px at full size, for the band of rows
being predicted (:data:`_BATCH` pixels) only, channel by channel in the job's threads. A slice
costs its pyramid (~16 bytes a pixel for RGB) and the band's matrix, never a whole slice's
features; the shared features a slice gives its neighbours are computed once and kept (60 bytes
a pixel for RGB) for slices of at most :data:`SHARED_CACHE_PX` pixels, recomputed for each
neighbour's band on larger ones.

Classifier (:func:`train_classifier`)
-------------------------------------
scikit-learn's ``ExtraTreesClassifier`` (extremely randomized trees: 14, leaves of at least 2
samples, a quarter of the features tried at each split), seeded, on at most
``samples_per_class`` pixels per class drawn evenly from the stroked slices, with unweighted
classes: the strokes' own class shares are the prior. On the artefact scenario
(``bench/bench_segment.py``, seeds 7, 11, 13) as good as the random forest of 20 trees it
replaced, fitted ~4x faster (its splits draw thresholds instead of sorting every feature).
Balanced class weights were worse there (they weight the few fossil pixels ~16-fold: matrix
texture, grains and the ring outside the outline reach 0.5). A forest was chosen over
``HistGradientBoostingClassifier`` on the halo phantom of ``tests/test_segment.py``: accuracy
on an unstroked slice 0.95 against 0.98, but predicting 442,368 pixels 3.3 s against 31 s, and
prediction runs over every pixel of every slice (the trees run in the job's threads).

Prediction (:class:`ProbabilityPlanes`) gives the fossil probability 0..255 of every pixel
of a slice; the volume is then made of these planes (threshold 128 unless set). Coarse to fine
(:func:`_coarse_to_fine`): the forest is asked at every 4th pixel of every 4th row; where the
four corners of a cell and of its 8 neighbour cells are all below 10 % or all above 90 %, the
cell is interpolated, elsewhere every pixel is asked (about 28 % of the pixels of the
benchmark's slices; under 0.001 % of them moved across 128 there).

The package's modules: :mod:`~grindstack.segment.features` (the filter bank) and
:mod:`~grindstack.segment.model` (samples, classifier, prediction, model files, the jobs'
entry points). This ``__init__`` holds the API (``__all__``), each name loaded from its
module on first use (:func:`grindstack.lazy_api`).
"""

from typing import TYPE_CHECKING

from grindstack import lazy_api

if TYPE_CHECKING:  # the API's names for readers and checkers; each is loaded on first use (below)
    from grindstack.segment.features import (
        CONTRAST_SIGMAS,
        NEIGHBOURS,
        SHARED_CACHE_PX,
        SIGMAS,
        neighbour_features,
        pixel_features,
        slice_features,
    )
    from grindstack.segment.model import (
        ProbabilityPlanes,
        leave_one_slice_out,
        make_classifier,
        predict_probability,
        probability_planes,
        stroke_labels,
        train_classifier,
        train_from_strokes,
        training_samples,
    )

__all__ = [
    "CONTRAST_SIGMAS",
    "NEIGHBOURS",
    "ProbabilityPlanes",
    "SHARED_CACHE_PX",
    "SIGMAS",
    "leave_one_slice_out",
    "make_classifier",
    "neighbour_features",
    "pixel_features",
    "predict_probability",
    "probability_planes",
    "slice_features",
    "stroke_labels",
    "train_classifier",
    "train_from_strokes",
    "training_samples",
]

#: each name is loaded from its module on first use (the model module imports the feature module)
__getattr__, __dir__ = lazy_api(__name__, {
    "CONTRAST_SIGMAS": "features",
    "NEIGHBOURS": "features",
    "ProbabilityPlanes": "model",
    "SHARED_CACHE_PX": "features",
    "SIGMAS": "features",
    "leave_one_slice_out": "model",
    "make_classifier": "model",
    "neighbour_features": "features",
    "pixel_features": "features",
    "predict_probability": "model",
    "probability_planes": "model",
    "slice_features": "features",
    "stroke_labels": "model",
    "train_classifier": "model",
    "train_from_strokes": "model",
    "training_samples": "model",
})
