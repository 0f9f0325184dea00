"""The per-pixel features of trained segmentation (:class:`SliceFeatures`): the filter bank of a
registered colour slice, a band of rows at a time, its pyramid for the wide responses and the
shared features its neighbouring slices take (the package's docstring lists them)."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy import ndimage as ndi
from skimage.filters import sobel

__all__ = ["CONTRAST_SIGMAS", "NEIGHBOURS", "SHARED_CACHE_PX", "SIGMAS", "SliceFeatures", "band_planes",
           "neighbour_features", "pixel_features", "slice_features"]

#: σ (px) of the multiscale features
SIGMAS = (1.0, 2.0, 4.0, 8.0, 16.0)
#: (fine σ, neighbourhood σ) pairs of the local contrast features, px (σ 2 against σ 16: the
#: outer edge of a reduction halo, matrix darker than the bright halo beside it; bench/results.md
#: "Trained segmentation, seed 13")
CONTRAST_SIGMAS = ((1.0, 32.0), (4.0, 32.0), (2.0, 16.0))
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
#: slices of at most this many pixels keep their shared features (the neighbours' part of the
#: feature vector, 60 bytes a pixel for RGB) once computed (:meth:`SliceFeatures.shared_planes`):
#: each slice's are then computed once, not once for each of the 4 slices it neighbours (a
#: prediction job holds 5 slices' at once: ~0.6 GB at this size); larger slices recompute them
SHARED_CACHE_PX = 2_500_000
#: the own responses of a channel, in ``multiscale_basic_features``' order: (σ, 0 Gaussian /
#: 1 gradient magnitude (on the pyramid only) / 2, 3 Hessian eigenvalues, larger first)
_OWN = tuple((s, q) for s in SIGMAS for q in range(4) if q != 1 or s >= _PYRAMID_FROM)
#: the neighbours get the Gaussians at σ 1 and 2 (and the contrasts)
_SHARED = ((1.0, 0), (2.0, 0))
_N_SHARED = len(_SHARED)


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

    The ``own`` features (60 for RGB) are ``skimage.feature.multiscale_basic_features``' at
    the 5 σ, in its order (per channel, σ by σ: Gaussian, gradient magnitude at σ >= 8 only,
    the two Hessian eigenvalues, larger first), then the local contrasts (σ 1, then σ 4,
    against σ 32, then σ 2 against σ 16; channel by channel). The ``shared`` ones (15), which
    the slices ±1 and ±2 give: per channel the Gaussians at σ 1 and 2, then the contrasts. The properties ``own`` and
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
