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
Per pixel of the registered colour slice, every channel (0..1), 105 for RGB:

* at σ = 1, 2, 4, 8, 16 px: the Gaussian and its two Hessian eigenvalues (texture), at σ 8
  and 16 px also its gradient magnitude (Sobel), as ``skimage.feature.multiscale_basic_features``
  computes them (``own``: 51);
* local contrast: the Gaussian at σ 1 and 4 px minus the neighbourhood mean at σ 32 px
  (bleached fossil in a halo is still darker than the halo around it) (6);
* of the slices ±1 and ±2 (a ghost is the next slices' fossil showing through): per channel
  their Gaussians at σ 1 and 2 px and local contrasts (:func:`neighbour_features`;
  ``shared``: 4 x 12; bench/results.md "Trained segmentation, round 3" for what was dropped).

Cost and memory: responses at σ >= 8 px (and the σ 32 px mean) are computed once per slice
on the image averaged down by σ/4 px blocks, where their Gaussian is 4 px wide (a pyramid),
and brought back bilinearly; those at σ 1, 2 and 4 px at full size, for the band of rows
being predicted (:data:`_BATCH` pixels) only, channel by channel in the job's threads. A slice
costs its pyramid (~16 bytes a pixel for RGB) and the band's matrix, never a whole slice's
features; the shared features a slice gives its neighbours are computed once and kept (48 bytes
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
"""

from __future__ import annotations

import importlib.metadata
import json
import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi
from skimage.filters import sobel
from threadpoolctl import threadpool_limits

from grindstack.io import InputError, atomic_path, read_image, write_json
from grindstack.params import SegmentParams
from grindstack.qc import check, gate
from grindstack.retouch import check_object_colours, load_strokes

__all__ = [
    "CONTRAST_SIGMAS",
    "NEIGHBOURS",
    "SHARED_CACHE_PX",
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
#: σ from which a response is computed on an image averaged down by σ/4 (blocks of σ/4 px) and
#: brought back to full size bilinearly: its Gaussian is then _PYRAMID_SIGMA = 4 px wide there
#: (the pyramid; measured on bench_segment's artefact stack: from σ 8 with 4 px as good as the
#: full-size bank, from σ 4 with 2 px worse: mesh -> truth 1.70 px against 1.45)
_PYRAMID_FROM = 8.0
_PYRAMID_SIGMA = 4.0
#: coarse-to-fine prediction: the forest is asked at every _STEP-th row and column; the pixels
#: of a cell whose four corners are all below _SURE[0] or all above _SURE[1] (0..255) are
#: interpolated, every other pixel (and those of the cells beside an unsure one) predicted
_STEP = 4
_SURE = (0.1 * 255, 0.9 * 255)
#: slices of at most this many pixels keep their shared features (the neighbours' part of the
#: feature vector, 48 bytes a pixel for RGB) once computed (:meth:`SliceFeatures.shared_planes`):
#: each slice's are then computed once, not once for each of the 4 slices it neighbours (a
#: prediction job holds 5 slices' at once: ~0.6 GB at this size); larger slices recompute them
SHARED_CACHE_PX = 2_500_000
#: the own responses of a channel, in ``multiscale_basic_features``' order: (σ, 0 Gaussian /
#: 1 gradient magnitude (on the pyramid only) / 2, 3 Hessian eigenvalues, larger first)
_OWN = tuple((s, q) for s in SIGMAS for q in range(4) if q != 1 or s >= _PYRAMID_FROM)
#: the neighbours get the Gaussians at σ 1 and 2 (and the contrasts)
_SHARED = ((1.0, 0), (2.0, 0))
_N_SHARED = len(_SHARED)
#: the leave-one-slice-out fits see at most this many samples (every k-th of the other slices'):
#: on the 1000x800 benchmark's 26,000 a fit, 1/4 of the cost, the accuracies within 1.3 points
#: (bench/results.md, "Trained segmentation, round 2")
_LOSO_FIT = 10_000


def _unit(image: np.ndarray) -> np.ndarray:
    """A slice as float32 ``(h, w, c)`` in 0..1 (integer types scaled by their maximum)."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None]
    if np.issubdtype(img.dtype, np.integer):
        return img.astype(np.float32) / float(np.iinfo(img.dtype).max)
    return img.astype(np.float32)


def _responses(g: np.ndarray, edges: bool = True) -> list[np.ndarray | None]:
    """Gradient magnitude (``skimage.filters.sobel``) and the two Hessian eigenvalues (larger
    first, from ``np.gradient`` twice as ``multiscale_basic_features``) of a Gaussian-filtered
    channel ``g`` (2-D), per pixel of its grid."""
    gr, gc = _gradient(g, 0), _gradient(g, 1)
    hrr, hrc, hcc = _gradient(gr, 0), _gradient(gr, 1), _gradient(gc, 1)
    half = np.add(hrr, hcc, out=gr)
    half *= 0.5
    root = np.subtract(hrr, hcc, out=hrr)
    np.square(root, out=root)
    root *= 0.25
    root += np.square(hrc, out=hrc)
    np.sqrt(root, out=root)
    return [sobel(g) if edges else None, half + root, np.subtract(half, root, out=hcc)]


def _gradient(f: np.ndarray, axis: int) -> np.ndarray:
    """``np.gradient(f, axis=axis)`` of a 2-D float32 array (>= 2 samples along it): same numbers, ~2.5x faster."""
    f = np.moveaxis(f, axis, 0)
    out = np.empty_like(f)
    np.subtract(f[2:], f[:-2], out=out[1:-1])
    out[1:-1] *= np.float32(0.5)
    np.subtract(f[1], f[0], out=out[0])
    np.subtract(f[-1], f[-2], out=out[-1])
    return np.moveaxis(out, 0, axis)


def _block_mean(ch: np.ndarray, d: int) -> np.ndarray:
    """A 2-D channel averaged down by blocks of ``d`` x ``d`` px (the last, partial blocks
    averaged over the pixels they hold)."""
    h, w = ch.shape
    hp, wp = -(-h // d) * d, -(-w // d) * d
    pad = np.pad(ch, ((0, hp - h), (0, wp - w)), mode="edge")
    return pad.reshape(hp // d, d, wp // d, d).mean(axis=(1, 3), dtype=np.float32)


def _axis_weights(n_fine: int, n_coarse: int, d: int, start: int = 0, stop: int | None = None):
    """Bilinear interpolation of a grid averaged down by ``d`` at the fine pixels
    ``start..stop`` of an axis: the lower coarse index, the upper and the upper's weight (the
    block centres lie at ``d * k + (d - 1) / 2``; clamped at the ends)."""
    u = (np.arange(start, n_fine if stop is None else stop, dtype=np.float32) - (d - 1) / 2.0) / d
    u = np.clip(u, 0, n_coarse - 1)
    i0 = np.minimum(u.astype(np.intp), n_coarse - 1)
    return i0, np.minimum(i0 + 1, n_coarse - 1), (u - i0).astype(np.float32)


def _coarse_sigma(sigma: float, d: int) -> float:
    """σ on a grid averaged down by blocks of ``d`` px that gives σ px at full size (a block
    mean already blurs by a box of variance (d² - 1) / 12 px²)."""
    return float(np.sqrt(sigma ** 2 - (d * d - 1) / 12.0) / d)


def _upsample(plane: np.ndarray, d: int, r0: int, r1: int, shape: tuple[int, int], out: np.ndarray) -> None:
    """Write the rows ``r0..r1`` of a plane averaged down by ``d`` (full size ``shape``),
    bilinear from the block centres, into ``out (r1 - r0, w)``."""
    a0, a1, wa = _axis_weights(shape[0], plane.shape[0], d, r0, r1)
    rows = plane[a0] + wa[:, None] * (plane[a1] - plane[a0])
    b0, b1, wb = _axis_weights(shape[1], plane.shape[1], d)
    np.add(rows[:, b0], wb[None, :] * (rows[:, b1] - rows[:, b0]), out=out)


class SliceFeatures:
    """The features of one slice, computed a band of rows at a time (:meth:`planes`): the
    responses at σ >= 8 px and the neighbourhood means of the local contrasts are kept on
    grids averaged down by σ/4 (a pyramid: 1/4 of the slice's pixels at σ 8, 1/16 at σ 16,
    1/64 at σ 32) and brought back bilinearly; those at σ 1, 2 and 4 px are computed at full
    size for the rows asked for (with a margin of 4σ + 2 rows).

    The ``own`` features (57 for RGB) are ``skimage.feature.multiscale_basic_features``' at
    the 5 σ, in its order (per channel, σ by σ: Gaussian, gradient magnitude at σ >= 8 only,
    the two Hessian eigenvalues, larger first), then the local contrasts (σ 1, then σ 4,
    against σ 32; channel by channel). The ``shared`` ones (12), which the slices ±1 and ±2
    give: per channel the Gaussians at σ 1 and 2, then the contrasts. The properties ``own`` and
    ``shared`` are the whole slice's ``(h, w, k)`` (for small slices and tests)."""

    def __init__(self, image: np.ndarray, threads: int = 1):
        self.image, self.threads = np.asarray(image), max(1, int(threads))
        self.h, self.w = self.image.shape[:2]
        self.channels = 1 if self.image.ndim == 2 else self.image.shape[2]
        full = _unit(self.image)
        self.fine = tuple(s for s in SIGMAS if s < _PYRAMID_FROM)
        # σ -> (d, per channel [gaussian, sobel, e1, e2] on the grid averaged down by d): made when the
        # own planes are first asked for (:meth:`_pyramid`; a slice that is only a neighbour needs none)
        self.coarse: dict | None = None
        self.wide = {}  # neighbourhood σ -> (d, per channel its Gaussian), reflected at the edges
        for wide in sorted({w for _, w in CONTRAST_SIGMAS}):
            d = int(wide / _PYRAMID_SIGMA)
            self.wide[wide] = (d, [ndi.gaussian_filter(_block_mean(full[:, :, c], d), _coarse_sigma(wide, d),
                                                       mode="reflect") for c in range(self.channels)])
        self._shared: np.ndarray | None = None  # the whole slice's shared planes, once asked for

    def _pyramid(self) -> dict:
        full, coarse = _unit(self.image), {}
        for s in SIGMAS:
            if s >= _PYRAMID_FROM:
                d = int(s / _PYRAMID_SIGMA)
                gs = [ndi.gaussian_filter(_block_mean(full[:, :, c], d), _coarse_sigma(s, d), mode="nearest")
                      for c in range(self.channels)]
                coarse[s] = (d, [[g] + [r / d ** (1 + (q > 0)) for q, r in enumerate(_responses(g))]
                                 for g in gs])  # per fine px, as at full size
        return coarse

    @property
    def n_own(self) -> int:
        return self.channels * (len(_OWN) + len(CONTRAST_SIGMAS))

    @property
    def n_shared(self) -> int:
        return self.channels * (_N_SHARED + len(CONTRAST_SIGMAS))

    def planes(self, r0: int, r1: int, *, own: bool = True, out: np.ndarray | None = None) -> np.ndarray:
        """The features of rows ``r0..r1`` as planes ``(k, r1 - r0, w)`` float32 (``own``:
        :attr:`n_own` of them, else the :attr:`n_shared`), in the order of the class
        docstring, written into ``out`` when given."""
        which = _OWN if own else _SHARED  # (σ, response) per channel
        if own and self.coarse is None:
            self.coarse = self._pyramid()
        per = len(which)
        out = np.empty((self.channels * (per + len(CONTRAST_SIGMAS)), r1 - r0, self.w), np.float32) \
            if out is None else out
        margin = int(4 * max(self.fine) + 2) if self.fine else 0
        a = max(0, r0 - margin)
        band = _unit(self.image[a:min(self.h, r1 + margin)])
        if self.threads > 1 and self.channels > 1:  # channel by channel in the job's threads
            with ThreadPoolExecutor(min(self.threads, self.channels)) as pool:
                list(pool.map(lambda c: self._channel_planes(c, which, band, a, r0, r1, out), range(self.channels)))
        else:
            for c in range(self.channels):
                self._channel_planes(c, which, band, a, r0, r1, out)
        return out

    def _channel_planes(self, c: int, which: tuple, band: np.ndarray, a: int, r0: int, r1: int,
                        out: np.ndarray) -> None:
        """:meth:`planes`' planes of channel ``c`` (``which``: its (σ, response) pairs; ``band``:
        the unit image from row ``a``, the margin included) written into ``out``."""
        per = len(which)
        narrow = {}  # σ -> its Gaussian at rows r0..r1, for the contrasts
        for s in dict.fromkeys(sg for sg, _ in which):
            dst = {q: c * per + which.index((s, q)) for q in range(4) if (s, q) in which}
            if s in (self.coarse or {}):
                d, lv = self.coarse[s]
                for q, o in dst.items():
                    _upsample(lv[c][q], d, r0, r1, (self.h, self.w), out[o])
            elif self._shared is not None and (s, 0) in _SHARED:  # the same numbers, kept
                self._from_kept(c, s, dst, r0, r1, out)
            elif self._shared is not None and s in (f for f, _ in CONTRAST_SIGMAS):
                self._from_contrast(c, s, dst, r0, r1, out)
            else:
                g = ndi.gaussian_filter(band[:, :, c], s, mode="nearest")
                resp = [g] + (_responses(g, edges=1 in dst) if len(dst) > 1 else [])
                for q, o in dst.items():
                    out[o] = resp[q][r0 - a:r1 - a]
            narrow[s] = out[dst[0]]
        o = self.channels * per
        mean = np.empty((r1 - r0, self.w), np.float32)
        for wide, (d, lv) in self.wide.items():
            _upsample(lv[c], d, r0, r1, (self.h, self.w), mean)  # once for the contrasts that share it
            for q, (fine, w) in enumerate(CONTRAST_SIGMAS):
                if w == wide:
                    dst = out[o + q * self.channels + c]
                    if fine not in narrow:  # a σ the shared features lack
                        if fine in (self.coarse or {}):
                            d2, lv2 = self.coarse[fine]
                            _upsample(lv2[c][0], d2, r0, r1, (self.h, self.w), dst)
                        else:
                            dst[:] = ndi.gaussian_filter(band[:, :, c], fine, mode="nearest")[r0 - a:r1 - a]
                        narrow[fine] = dst.copy()
                    np.subtract(narrow[fine], mean, out=dst)

    def _from_kept(self, c: int, s: float, dst: dict[int, int], r0: int, r1: int, out: np.ndarray) -> None:
        """Own planes ``dst`` (response -> plane) of channel ``c`` at σ ``s`` from the kept shared
        planes: those they hold copied, the other responses of their Gaussian computed from its
        rows ``r0 - 2 .. r1 + 2`` (what the gradients and Sobel reach: the band's numbers)."""
        kept = {q: c * _N_SHARED + _SHARED.index((s, q)) for q in range(4) if (s, q) in _SHARED}
        for q, k in kept.items():
            out[dst[q]] = self._shared[k, r0:r1]
        rest = [q for q in dst if q not in kept]
        if rest:
            m0, m1 = max(0, r0 - 2), min(self.h, r1 + 2)
            resp = [None, *_responses(self._shared[kept[0], m0:m1], edges=1 in rest)]
            for q in rest:
                out[dst[q]] = resp[q][r0 - m0:r1 - m0]

    def _from_contrast(self, c: int, s: float, dst: dict[int, int], r0: int, r1: int, out: np.ndarray) -> None:
        """Own planes ``dst`` of channel ``c`` at σ ``s`` (a contrast's σ the kept planes lack) from
        the kept contrast plus its neighbourhood mean (rows ``r0 - 2 .. r1 + 2``): no full-size Gaussian."""
        q, wide = next((q, w) for q, (f, w) in enumerate(CONTRAST_SIGMAS) if f == s)
        m0, m1 = max(0, r0 - 2), min(self.h, r1 + 2)
        d, lv = self.wide[wide]
        g = np.empty((m1 - m0, self.w), np.float32)
        _upsample(lv[c], d, m0, m1, (self.h, self.w), g)
        g += self._shared[self.channels * _N_SHARED + q * self.channels + c, m0:m1]
        resp = [g] + (_responses(g, edges=1 in dst) if len(dst) > 1 else [])
        for k, o in dst.items():
            out[o] = resp[k][r0 - m0:r1 - m0]

    def shared_planes(self, r0: int, r1: int, out: np.ndarray) -> np.ndarray:
        """The shared planes of rows ``r0..r1`` (:meth:`planes` with ``own=False``) written into
        ``out``: copied from the whole slice's, computed band by band on the first call and kept,
        for a slice of at most :data:`SHARED_CACHE_PX` pixels; computed for these rows else."""
        if self.h * self.w > SHARED_CACHE_PX:
            return self.planes(r0, r1, own=False, out=out)
        if self._shared is None:
            kept = np.empty((self.n_shared, self.h, self.w), np.float32)
            step = _band_rows(self.w)
            for a in range(0, self.h, step):
                self.planes(a, min(self.h, a + step), own=False, out=kept[:, a:a + step])
            self._shared = kept  # complete: from now on the own planes take theirs from it
        out[...] = self._shared[:, r0:r1]
        return out

    def rows(self, r0: int, r1: int, *, own: bool = True) -> np.ndarray:
        """:meth:`planes` as ``(r1 - r0, w, k)``."""
        return np.moveaxis(self.planes(r0, r1, own=own), 0, -1)

    @property
    def own(self) -> np.ndarray:
        return self.rows(0, self.h)

    @property
    def shared(self) -> np.ndarray:
        return self.rows(0, self.h, own=False)


def slice_features(image: np.ndarray, *, threads: int = 1) -> SliceFeatures:
    """The per-pixel features of one registered slice (see the module docstring and
    :class:`SliceFeatures`; the pyramid levels are computed here, the full-size responses
    when a band of rows is asked for).

    Parameters
    ----------
    image : ndarray (h, w) or (h, w, c)
        The registered slice (uint8/uint16 or float 0..1).
    threads : int
        The job's threads: the filter bank of a band runs channel by channel in them (the
        forest uses them too).
    """
    return SliceFeatures(image, threads=threads)


def neighbour_features(n: int, i: int) -> list[int]:
    """The stack indices whose shared features slice ``i`` of ``n`` gets (:data:`NEIGHBOURS`),
    clamped at the stack's ends (the first slice uses itself for its missing ones)."""
    return [min(max(i + d, 0), n - 1) for d in NEIGHBOURS]


def _band_rows(w: int) -> int:
    """Rows of a band of :data:`_BATCH` pixels (a multiple of :data:`_STEP`)."""
    return max(_STEP, (_BATCH // max(1, w)) // _STEP * _STEP)


def band_planes(feats: Callable[[int], SliceFeatures], n: int, i: int, r0: int, r1: int) -> np.ndarray:
    """The features of rows ``r0..r1`` of slice ``i`` as planes ``(n_features, r1 - r0, w)``:
    its own, then each neighbour's (:func:`neighbour_features`) shared ones."""
    f = feats(i)
    out = np.empty((f.n_own + len(NEIGHBOURS) * f.n_shared, r1 - r0, f.w), np.float32)
    f.planes(r0, r1, out=out[:f.n_own])
    for q, j in enumerate(neighbour_features(n, i)):
        o = f.n_own + q * f.n_shared
        feats(j).shared_planes(r0, r1, out[o:o + f.n_shared])
    return out


def pixel_features(feats: Callable[[int], SliceFeatures], n: int, i: int,
                   where: tuple[np.ndarray, np.ndarray] | slice | None = None) -> np.ndarray:
    """The feature matrix ``(pixels, n_features)`` of slice ``i``: its own features and its
    neighbours' shared ones, at the pixels ``where`` (row/col index arrays, a row slice of
    the slice, or None: every pixel), computed a band of rows at a time."""
    f = feats(i)
    if where is None or isinstance(where, slice):
        r0, r1, _ = (where or slice(None)).indices(f.h)
        planes = band_planes(feats, n, i, r0, r1)
        return np.ascontiguousarray(planes.reshape(len(planes), -1).T)
    r, c = np.asarray(where[0]), np.asarray(where[1])
    out = np.zeros((len(r), f.n_own + len(NEIGHBOURS) * f.n_shared), np.float32)
    step = _band_rows(f.w)
    for b0 in range(0, f.h, step):
        m = (r >= b0) & (r < b0 + step)
        if m.any():
            lo, hi = int(r[m].min()), int(r[m].max()) + 1
            out[m] = band_planes(feats, n, i, lo, hi)[:, r[m] - lo, c[m]].T
    return out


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
