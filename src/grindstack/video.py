"""Slice videos: a registered (or raw) slice stack played as an MP4.

The colour balance is a level equalisation (per-channel low/high percentiles stretched to
0..255) computed **once** for the whole stack, from a sample of up to 30 slices spread
over it, and applied identically to every frame, so the video does not flicker and
changes of colour along the stack stay visible. Frames are optionally resized (with
anti-aliasing) to at most ``max_width`` px, with even dimensions, and written one at a
time as H.264 yuv420p (plays in any browser).
"""

from __future__ import annotations

import itertools
import logging
from pathlib import Path

import imageio_ffmpeg
import numpy as np
from PIL import Image

from grindstack.io import InputError, Mp4Writer, SliceFile, read_image, read_slice
from grindstack.params import RenderParams, VideoParams

__all__ = ["apply_levels", "make_slice_video", "make_volume_video", "sample_indices", "side_by_side_video",
           "stack_levels", "window_frame"]

_VIDEO, _RENDER = VideoParams(), RenderParams()  # the defaults: the config schema's

_LOG = logging.getLogger("grindstack.video")


def _as_rgb(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.shape[2] < 3:
        a = np.repeat(a[:, :, :1], 3, axis=2)
    return a[:, :, :3]


def sample_indices(n: int, max_samples: int = 30) -> np.ndarray:
    """Up to ``max_samples`` slice indices spread evenly over a stack of ``n`` slices."""
    if n <= 0:
        return np.zeros(0, int)
    return np.unique(np.linspace(0, n - 1, min(n, max_samples)).round().astype(int))


def stack_levels(
    images: list[np.ndarray],
    *,
    low_percent: float = 0.5,
    high_percent: float = 99.5,
    max_pixels_per_image: int = 200_000,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel grey levels ``(low, high)`` (each shape ``(3,)``) at the given
    percentiles of all ``images`` together (pixels subsampled for speed)."""
    samples = []
    for img in images:
        rgb = _as_rgb(img).reshape(-1, 3)
        step = max(1, rgb.shape[0] // max_pixels_per_image)
        samples.append(rgb[::step])
    allpix = np.concatenate(samples).astype(np.float64)
    lo = np.percentile(allpix, low_percent, axis=0)
    hi = np.percentile(allpix, high_percent, axis=0)
    return lo, hi


def apply_levels(img: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Stretch each channel linearly so ``low`` -> 0 and ``high`` -> 1 (clipped); a channel
    with ``high <= low`` (a constant one) keeps its value scaled by its dtype maximum.
    Returns float32 RGB in 0..1."""
    rgb = _as_rgb(img).astype(np.float32)
    full = float(np.iinfo(np.asarray(img).dtype).max) if np.asarray(img).dtype.kind in "ui" else 1.0
    lo = np.asarray(low, np.float32).copy()
    hi = np.asarray(high, np.float32).copy()
    flat = hi - lo <= 0
    lo[flat], hi[flat] = 0.0, full
    return np.clip((rgb - lo) / (hi - lo), 0.0, 1.0)


def frame_size(height: int, width: int, max_width: int) -> tuple[int, int]:
    """Output frame size ``(h, w)``: at most ``max_width`` wide (0 = keep), aspect kept,
    both even."""
    if max_width and width > max_width:
        scale = max_width / width
        height, width = max(2, round(height * scale)), int(max_width)
    return max(2, height - height % 2), max(2, width - width % 2)


def make_slice_video(
    image_paths: list[Path],
    out_mp4: Path,
    *,
    fps: float = _VIDEO.fps,
    max_width: int = _VIDEO.max_width,
    low_percent: float = 0.5,
    high_percent: float = 99.5,
    log: logging.Logger | None = None,
) -> None:
    """Write an MP4 of a slice stack, one frame per slice in the given order.

    Parameters
    ----------
    image_paths : list of Path or grindstack.io.SliceFile (pages of a TIFF stack)
        Slice images (8/16-bit, RGB or grey; all one size), in stack order.
    out_mp4 : Path
        The video (H.264 yuv420p, written atomically).
    fps : float
        Frames (slices) per second.
    max_width : int
        Frames wider than this (px) are resized (anti-aliased), aspect kept; 0 = keep.
        Both dimensions are made even (cropping one row/column at most).
    low_percent, high_percent : float
        Percentiles of the stack-wide level equalisation (per channel).
    """
    log = log or _LOG
    paths = [p if isinstance(p, SliceFile) else Path(p) for p in image_paths]
    if not paths:
        raise InputError(f"{out_mp4}: no slices to make a video of")
    idx = sample_indices(len(paths))
    sample = [load_slice_image(paths[i]) for i in idx]
    low, high = stack_levels(sample, low_percent=low_percent, high_percent=high_percent)
    h0, w0 = sample[0].shape[:2]
    del sample
    out_h, out_w = frame_size(h0, w0, max_width)
    log.info("video %s: %d frames, levels low %s high %s (from %d slices), %dx%d -> %dx%d px",
             out_mp4, len(paths), np.round(low, 1).tolist(), np.round(high, 1).tolist(), len(idx),
             w0, h0, out_w, out_h)
    resized = needs_resize(h0, w0, (out_h, out_w), max_width)
    with Mp4Writer(out_mp4, fps=fps) as writer:
        for p in paths:
            img = load_slice_image(p)
            if img.shape[:2] != (h0, w0):
                raise InputError(
                    f"{p}: is {img.shape[1]}x{img.shape[0]} px but {paths[0].name} is {w0}x{h0}; "
                    "all slices of a video must have one size"
                )
            writer.write(slice_frame(img, low, high, (out_h, out_w), resized))


def load_slice_image(p: Path | SliceFile) -> np.ndarray:
    """A slice's pixels: a page of a multi-page TIFF stack, or an image file.

    Parameters
    ----------
    p : Path or grindstack.io.SliceFile
        The image file, or the slice (file and page).
    """
    return read_slice(p) if isinstance(p, SliceFile) else read_image(p)


def needs_resize(height: int, width: int, out_hw: tuple[int, int], max_width: int) -> bool:
    """Whether frames of ``height`` x ``width`` px are resized to ``out_hw`` (not just
    cropped by one row or column to even dimensions).

    Parameters
    ----------
    height, width : int
        The slices' size, px.
    out_hw : (int, int)
        The frame size, px (:func:`frame_size`).
    max_width : int
        The widest frame, px (0 = keep).
    """
    return bool(tuple(out_hw) != (height - height % 2, width - width % 2) or (max_width and width > max_width))


def slice_frame(img: np.ndarray, low: np.ndarray, high: np.ndarray, out_hw: tuple[int, int],
                resized: bool) -> np.ndarray:
    """One video frame of a slice: levels applied (:func:`apply_levels`), as uint8 RGB of
    ``out_hw`` px, resized (anti-aliased) or cropped to it.

    Parameters
    ----------
    img : ndarray (h, w[, c])
        The slice (uint8 or uint16, grey or RGB).
    low, high : ndarray (3,)
        The stack's levels (:func:`stack_levels`), in the slice's grey values.
    out_hw : (int, int)
        The frame's height and width, px.
    resized : bool
        Resize (:func:`needs_resize`), else crop the last row/column of odd sizes.
    """
    out_h, out_w = out_hw
    f = np.clip(np.rint(apply_levels(img, low, high) * 255.0), 0, 255).astype(np.uint8)
    if resized:
        # Pillow's convolution resampling is anti-aliased (its kernel widens with the
        # reduction), ~20x faster than skimage's Gaussian + spline resize and 17x faster
        # than OpenImageIO 3.2's lanczos3 resize (13 vs 234 ms a 1000x800 frame)
        return np.asarray(Image.fromarray(f).resize((out_w, out_h), Image.Resampling.LANCZOS))
    return f[:out_h, :out_w]


def window_frame(slice_2d: np.ndarray, window: tuple[float, float]) -> np.ndarray:
    """One slice of a tomographic volume as an RGB uint8 frame: ``window`` (low, high), in
    the volume's units (e.g. HU), stretched to 0..255 and clipped.

    Parameters
    ----------
    slice_2d : ndarray (y, x)
        Any real type.
    window : (low, high)
        Display window in the slice's units.
    """
    lo, hi = float(window[0]), float(window[1])
    g = np.clip((np.asarray(slice_2d, np.float32) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    return np.repeat(np.rint(g * 255.0).astype(np.uint8)[:, :, None], 3, axis=2)


def make_volume_video(volume: np.ndarray, out_mp4: Path, *, window: tuple[float, float], fps: float = _VIDEO.fps,
                      max_width: int = _VIDEO.max_width, log: logging.Logger | None = None) -> None:
    """Write an MP4 of a ``(z, y, x)`` volume's slices through a display window.

    Parameters
    ----------
    volume : ndarray (z, y, x)
        A tomographic volume in its own type and units.
    out_mp4 : Path
        The video (H.264 yuv420p, written atomically).
    window : (low, high)
        Display window in the volume's units (the volume's own: sheet, header or data).
    fps : float
        Frames (slices) per second.
    max_width : int
        Frames wider than this (px) are resized (anti-aliased), aspect kept; 0 = keep.
    log : logging.Logger, optional
    """
    log = log or _LOG
    vol = np.asarray(volume)
    if vol.ndim != 3 or vol.shape[0] == 0:
        raise InputError(f"{out_mp4}: no slices to make a video of")
    h0, w0 = vol.shape[1:]
    out_h, out_w = frame_size(h0, w0, max_width)
    resized = (out_h, out_w) != (h0 - h0 % 2, w0 - w0 % 2) or (max_width and w0 > max_width)
    log.info("video %s: %d frames, window %g .. %g, %dx%d -> %dx%d px", out_mp4, vol.shape[0], *window,
             w0, h0, out_w, out_h)
    with Mp4Writer(out_mp4, fps=fps) as writer:
        for sl in vol:
            f = window_frame(sl, window)
            if resized:
                f = np.asarray(Image.fromarray(f).resize((out_w, out_h), Image.Resampling.LANCZOS))
            writer.write(np.ascontiguousarray(f[:out_h, :out_w]))
def side_by_side_video(left_mp4: Path, right_mp4: Path, out_mp4: Path, *, fps: float = _RENDER.fps, log=None) -> dict:
    """Write ``left | right`` (e.g. turntable | X-ray) frame by frame into one MP4, for talks.

    Both videos must have the same number of frames and the same height (the workflow's
    turntable and X-ray of one reconstruction do: same frames, angles and resolution)."""
    log = log or _LOG
    left_mp4, right_mp4 = Path(left_mp4), Path(right_mp4)
    gl, gr = imageio_ffmpeg.read_frames(str(left_mp4)), imageio_ffmpeg.read_frames(str(right_mp4))
    ml, mr = next(gl), next(gr)
    (wl, hl), (wr, hr) = ml["size"], mr["size"]
    if hl != hr:
        raise InputError(f"{left_mp4} is {wl}x{hl} px and {right_mp4} {wr}x{hr} px: side by side needs the same "
                         "height; render both with the same render.resolution (rerun them)")
    n = 0
    with Mp4Writer(Path(out_mp4), fps=fps) as w:
        for fl, fr in itertools.zip_longest(gl, gr):
            if fl is None or fr is None:
                raise InputError(f"{left_mp4} and {right_mp4} have different frame counts; render both with the "
                                 "same render.frames (rerun them)")
            a = np.frombuffer(fl, np.uint8).reshape(hl, wl, 3)
            b = np.frombuffer(fr, np.uint8).reshape(hr, wr, 3)
            w.write(np.concatenate([a, b], axis=1))
            n += 1
    log.info("side by side: %d frames of %dx%d px -> %s", n, wl + wr, hl, out_mp4)
    return {"frames": n, "width": wl + wr, "height": hl}
