"""Face images for the 2D match: the first registered slice as an inverted, background-free
grey image (:func:`face_image`), the two faces extrapolated towards the split
(:func:`face_depth_images`), resampling to another pixel size
(:func:`rescale_to_pixel_size`) and rigid warps (:func:`warp_image`).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi
from skimage.transform import rescale

from grindstack.imaging import to_grey
from grindstack.params import VolumeParams

# ============================================================================ face images


def face_image(
    rgb: np.ndarray,
    *,
    channel=VolumeParams.channel,
    smooth_sigma_px: float = 1.0,
    background_sigma_px: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The representation of a first ground surface used for matching the two faces.

    The grey channel is inverted (dark calcite fossil becomes bright), lightly smoothed,
    and the slowly varying background (lighting, vignetting, matrix staining, which differ
    between the two faces) is removed by subtracting a masked Gaussian of
    ``background_sigma_px`` (default 8 % of the larger image side). Pixels that are 0 in
    every channel (outside the photo after registration) are invalid.

    Parameters
    ----------
    rgb : ndarray (h, w, 3) or (h, w)
        A registered slice (uint8/uint16 or float 0..1).
    channel : str or sequence of 3 floats
        The grey channel (:func:`grindstack.imaging.to_grey`).
    smooth_sigma_px : float
        Gaussian smoothing (px); 0 = none.
    background_sigma_px : float, optional
        Gaussian (px) of the background removed.

    Returns
    -------
    image : float32 (h, w)
        Zero outside the valid mask, unit standard deviation inside.
    mask : bool (h, w)
        Valid pixels.
    """
    return _normalised(*_face_unnormalised(rgb, channel, smooth_sigma_px, background_sigma_px))


def _normalised(f: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero mean, unit standard deviation over ``mask``, 0 outside it (a new array)."""
    f = f.copy()
    if mask.any():
        f[mask] -= f[mask].mean()
        f /= f[mask].std() + 1e-6
    f[~mask] = 0.0
    return f, mask


def _face_unnormalised(rgb, channel, smooth_sigma_px, background_sigma_px) -> tuple[np.ndarray, np.ndarray]:
    """:func:`face_image` before its normalisation (inverted, smoothed, background removed)."""
    a = np.asarray(rgb)
    grey = to_grey(a, channel).astype(np.float32)
    top = float(np.iinfo(a.dtype).max) if a.dtype.kind in "ui" else 1.0
    g = 1.0 - grey / top
    mask = np.any(a.reshape(a.shape[0], a.shape[1], -1) > 0, axis=2)
    mask = ndi.binary_erosion(mask, iterations=2, border_value=1)
    if background_sigma_px is None:
        background_sigma_px = 0.08 * max(g.shape)
    w = mask.astype(np.float32)
    num, den = _wide_gaussian(g * w, background_sigma_px), _wide_gaussian(w, background_sigma_px)
    bg = num / np.maximum(den, 1e-6)
    if smooth_sigma_px > 0:
        g = ndi.gaussian_filter(g, smooth_sigma_px)
    return np.where(mask, g - bg, 0.0).astype(np.float32), mask


def _wide_gaussian(img: np.ndarray, sigma: float) -> np.ndarray:
    """``ndi.gaussian_filter(img, sigma, mode="constant")`` for a wide ``sigma``: computed on
    block sums of ``k = sigma // 8`` pixels (zero padded, as the constant mode) with
    ``sigma / k`` and interpolated back (bilinear), some fifty times faster; the
    difference is far below the image noise for the smooth backgrounds it is used for."""
    k = int(sigma // 8)
    if k < 2:
        return ndi.gaussian_filter(img, sigma, mode="constant")
    h, w = img.shape
    hb, wb = -(-h // k), -(-w // k)
    pad = np.zeros((hb * k, wb * k), np.float64)
    pad[:h, :w] = img
    low = pad.reshape(hb, k, wb, k).mean(axis=(1, 3))
    low = ndi.gaussian_filter(low, sigma / k, mode="constant")
    yy = (np.arange(h) + 0.5) / k - 0.5
    xx = (np.arange(w) + 0.5) / k - 0.5
    out = ndi.map_coordinates(low, np.meshgrid(yy, xx, indexing="ij"), order=1, mode="nearest")
    return out.astype(np.float32)


def face_depth_images(
    rgb: np.ndarray,
    next_rgb: np.ndarray,
    *,
    channel=VolumeParams.channel,
    smooth_sigma_px: float = 1.0,
    background_sigma_px: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`face_image` of a first registered slice and its change with depth.

    Returns ``(image, depth_change, mask)``: ``image`` as :func:`face_image` of ``rgb``;
    ``depth_change`` the (equally processed) next registered slice minus the first, on
    the same scale as ``image``, so that ``image - e * depth_change`` is the face
    extrapolated linearly to ``e`` slice spacings in front of the first slice (towards the
    split); ``mask`` the pixels valid in both slices.

    Parameters
    ----------
    rgb, next_rgb : ndarray (h, w, 3)
        The first registered slice and the next one (one slice spacing deeper), one size.
    channel, smooth_sigma_px, background_sigma_px
        As :func:`face_image` (px).
    """
    return _depth_pair(_face_unnormalised(rgb, channel, smooth_sigma_px, background_sigma_px),
                       _face_unnormalised(next_rgb, channel, smooth_sigma_px, background_sigma_px))


def _depth_pair(first, second) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`face_depth_images` from the two slices' :func:`_face_unnormalised`."""
    (f0, m0), (f1, m1) = first, second
    mask = m0 & m1
    if not mask.any():
        z = np.zeros_like(f0)
        return z, z.copy(), mask
    mean0 = f0[mask].mean()
    scale = 1.0 / (f0[mask].std() + 1e-6)
    img = np.where(mask, (f0 - mean0) * scale, 0.0).astype(np.float32)
    d = np.where(mask, (f1 - f0) * scale, 0.0).astype(np.float32)
    d[mask] -= d[mask].mean()
    return img, d, mask


def rescale_to_pixel_size(image: np.ndarray, from_um: float, to_um: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample a ``(h, w)`` image from pixel size ``from_um`` to ``to_um``
    (:func:`skimage.transform.rescale`, bilinear, anti-aliased).

    Parameters
    ----------
    image : ndarray (h, w) or (h, w, c)
    from_um, to_um : float
        Pixel sizes (µm) of the image and of the result.

    Returns
    -------
    image : ndarray
        Resampled, in the input dtype (the input itself if the sizes are equal).
    matrix : ndarray (3, 3)
        Source pixel ``(x, y, 1)`` -> resampled pixel coordinates (rescale aligns pixel
        edges: ``x' = (x + 0.5) * w' / w - 0.5``).
    """
    factor = float(from_um) / float(to_um)
    if abs(factor - 1.0) < 1e-9:
        return image, np.eye(3)
    out = rescale(image, factor, order=1, anti_aliasing=factor < 1, preserve_range=True).astype(image.dtype)
    sx, sy = out.shape[1] / image.shape[1], out.shape[0] / image.shape[0]
    return out, np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def warp_image(image: np.ndarray, out_to_in_xy: np.ndarray, out_shape, *, order: int = 1, cval: float = 0.0,
               prefiltered: bool = False) -> np.ndarray:
    """Resample ``image`` at ``A(p)`` for every output pixel ``p = (x, y)``, where ``A`` is
    the 3x3 matrix ``out_to_in_xy`` (scipy ``affine_transform``; row/column order handled).

    Parameters
    ----------
    image : ndarray (h, w)
    out_to_in_xy : ndarray (3, 3)
        Output pixel ``(x, y, 1)`` -> input pixel (x the column, y the row).
    out_shape : (rows, columns)
    order : int
        Spline order of the interpolation.
    cval : float
        Value outside the input.
    prefiltered : bool
        ``image`` already holds the spline coefficients (:func:`scipy.ndimage.spline_filter`).
    """
    m = np.asarray(out_to_in_xy, float)
    m_rc = np.array([[m[1, 1], m[1, 0]], [m[0, 1], m[0, 0]]])
    off = np.array([m[1, 2], m[0, 2]])
    return ndi.affine_transform(image, m_rc, offset=off, output_shape=tuple(out_shape), order=order,
                                mode="constant", cval=cval, prefilter=not prefiltered)
