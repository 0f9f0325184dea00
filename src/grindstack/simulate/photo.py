"""The simulator's camera and colours: the photo jitter limits, the translucency (ghost)
model of the demo, the RGB of matrix, fossil, grains, bleaching, rind and resin;
:func:`apply_jitter` and :func:`render_photo` (defocus, jitter, lighting gain, vignette,
sensor noise) and smooth random fields (:func:`_smooth_noise`).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from grindstack.geometry import Rigid

MAX_SHIFT_PX = 15.0
MAX_ANGLE_DEG = 2.0
GHOST_SLICES = (1, 2, 3)  # translucency: how many slices below the surface show through
GHOST_WEIGHTS = (0.45, 0.33, 0.22)
GHOST_SIGMA_PX = (0.9, 1.5, 2.1)
GHOST_STRENGTH = 0.30

# Colours (display-referred RGB in 0..1)
MATRIX_RGB = np.array([0.71, 0.67, 0.60], np.float32)
STAIN_RGB = np.array([0.05, 0.02, -0.02], np.float32)  # ochre/iron staining direction
FOSSIL_RGB = np.array([0.30, 0.245, 0.205], np.float32)
GRAIN_RGB = np.array([0.17, 0.155, 0.15], np.float32)
BLEACH_RGB = np.array([0.93, 0.91, 0.86], np.float32)
RIND_RGB = np.array([0.56, 0.43, 0.31], np.float32)
RESIN_RGB = np.array([0.065, 0.075, 0.11], np.float32)


# ============================================================================ image ops


def apply_jitter(image: np.ndarray, jitter: Rigid, *, order: int = 1, mode: str = "reflect") -> np.ndarray:
    """Resample an ideal-frame image into the photo frame of ``jitter`` (``J``): the
    output at photo pixel ``q`` is the input at ``J^-1(q)``, so an ideal point ``p``
    appears at ``J(p)``.  ``image`` is ``(H, W)`` or ``(H, W, C)``; output float32.

    Parameters
    ----------
    image : ndarray ``(H, W)`` or ``(H, W, C)``
        Ideal-frame image.
    jitter : Rigid
        The photo's jitter ``J``.
    order : int
        Spline order of the resampling (1 = bilinear).
    mode : str
        How samples outside the image are filled (:func:`scipy.ndimage.affine_transform`).
    """
    a = np.linalg.inv(jitter.matrix())  # photo (x, y) -> ideal (x, y)
    img = np.asarray(image, dtype=np.float32)
    mat = np.eye(img.ndim)
    off = np.zeros(img.ndim)
    mat[:2, :2] = [[a[1, 1], a[1, 0]], [a[0, 1], a[0, 0]]]  # (row, col) order
    off[:2] = [a[1, 2], a[0, 2]]
    return ndimage.affine_transform(img, mat, offset=off, order=order, mode=mode, output=np.float32)


def render_photo(ideal_rgb: np.ndarray, jitter: Rigid, *, rng: np.random.Generator, blur_sigma_px: float = 0.7,
                 gain_rgb=(1.0, 1.0, 1.0), vignette: np.ndarray | None = None,
                 noise_sigma: float = 0.01) -> np.ndarray:
    """Photograph an ideal slice: defocus blur (Gaussian, ``blur_sigma_px``), the rigid
    jitter, lighting gain per channel, vignetting (``(H, W)`` factor) and sensor noise
    (Gaussian, ``noise_sigma`` plus a signal-dependent part), quantised to uint8 RGB.

    ``ideal_rgb`` is float RGB in 0..1 in the ideal frame.

    Parameters
    ----------
    ideal_rgb : ndarray ``(H, W, 3)``
        Float RGB in 0..1, ideal frame.
    jitter : Rigid
        The photo's jitter (see :func:`apply_jitter`).
    rng : numpy.random.Generator
        Draws the sensor noise.
    blur_sigma_px : float
        Defocus blur in px.
    gain_rgb : sequence of 3 float
        Lighting gain per channel.
    vignette : ndarray ``(H, W)``, optional
        Light factor of each photo pixel.
    noise_sigma : float
        Signal-independent noise (0..1 scale).
    """
    img = ndimage.gaussian_filter(np.asarray(ideal_rgb, np.float32), (blur_sigma_px, blur_sigma_px, 0),
                                  mode="reflect", truncate=3.0)
    img = np.stack([apply_jitter(img[:, :, c], jitter) for c in range(img.shape[2])], axis=2)
    img *= np.asarray(gain_rgb, np.float32)
    if vignette is not None:
        img *= vignette[:, :, None]
    sig = noise_sigma + 0.012 * np.sqrt(np.clip(img, 0, 1))
    noise = rng.standard_normal(img.shape, dtype=np.float32) * 0.8
    noise += 0.6 * rng.standard_normal(img.shape[:2], dtype=np.float32)[:, :, None]
    img += sig * noise
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _interp_matrix(n_out: int, n_in: int, f: int) -> np.ndarray:
    pos = np.arange(n_out) / f + 1.0
    i0 = np.clip(np.floor(pos).astype(int), 0, n_in - 2)
    t = (pos - i0).astype(np.float32)
    m = np.zeros((n_out, n_in), np.float32)
    m[np.arange(n_out), i0] = 1 - t
    m[np.arange(n_out), i0 + 1] = t
    return m


def _smooth_noise(rng: np.random.Generator, shape, sigma_px: float) -> np.ndarray:
    """Gaussian noise smoothed with ``sigma_px``, normalised to unit std (float32).
    Large sigmas are made on a coarse grid and interpolated up."""
    h, w = shape
    f = max(1, int(sigma_px / 3))
    ch, cw = h // f + 3, w // f + 3
    a = ndimage.gaussian_filter(rng.standard_normal((ch, cw), dtype=np.float32), sigma_px / f, mode="wrap")
    if f > 1:  # separable linear interpolation as two small matrix products
        a = _interp_matrix(h, ch, f) @ a @ _interp_matrix(w, cw, f).T
    else:
        a = a[:h, :w]
    # float64 statistics: numpy 2 accumulates float32 sums differently from numpy 1
    a = a - a.mean(dtype=np.float64)
    return (a / (a.std(dtype=np.float64) + 1e-9)).astype(np.float32)
