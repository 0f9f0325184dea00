"""Videos: MP4 (H.264, yuv420p) writing that plays in any browser, and a decoding probe.
"""

from __future__ import annotations

from pathlib import Path

import imageio_ffmpeg
import numpy as np

from grindstack.io.writing import atomic_path


class Mp4Writer:
    """Write RGB uint8 frames to an MP4 (H.264, yuv420p) that plays in any browser.

    Frames must all have one size; odd widths/heights are padded by one pixel (black) so
    the size is even, as yuv420p requires. The file appears under its name only when
    :meth:`close` succeeds (atomic). Use as a context manager::

        with Mp4Writer(path, fps=12) as w:
            for frame in frames:
                w.write(frame)
    """

    def __init__(self, path: Path, fps: float, quality_crf: int = 20):
        self.path = Path(path)
        self.fps = fps
        self.crf = quality_crf
        self.frames = 0
        self.size = None  # (width, height) after padding
        self._gen = None
        self._ctx = None
        self._tmp = None

    def __enter__(self):
        self._ctx = atomic_path(self.path)
        self._tmp = self._ctx.__enter__()
        return self

    def _start(self, h: int, w: int):
        self.size = (w + (w % 2), h + (h % 2))
        self._gen = imageio_ffmpeg.write_frames(
            str(self._tmp),
            self.size,
            fps=self.fps,
            codec="libx264",
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            macro_block_size=1,
            output_params=["-crf", str(self.crf), "-preset", "veryfast", "-movflags", "+faststart"],
            ffmpeg_log_level="error",
        )
        self._gen.send(None)

    def write(self, frame: np.ndarray) -> None:
        f = np.asarray(frame)
        if f.ndim == 2:
            f = np.repeat(f[:, :, None], 3, axis=2)
        if f.dtype != np.uint8:
            raise TypeError("Mp4Writer frames must be uint8 RGB")
        f = f[:, :, :3]
        if self._gen is None:
            self._start(*f.shape[:2])
        w, h = self.size
        if f.shape[:2] != (h, w):
            if f.shape[0] > h or f.shape[1] > w:
                raise ValueError(f"frame size {f.shape[1]}x{f.shape[0]} differs from the first frame's")
            pad = np.zeros((h, w, 3), np.uint8)
            pad[: f.shape[0], : f.shape[1]] = f
            f = pad
        self._gen.send(np.ascontiguousarray(f))
        self.frames += 1

    def __exit__(self, exc_type, exc, tb):
        if self._gen is not None:
            self._gen.close()
        if self.frames == 0 and exc_type is None:
            exc_type, exc = ValueError, ValueError(f"{self.path}: no frames written")
        self._ctx.__exit__(exc_type, exc, tb)
        if exc is not None and exc_type is ValueError and self.frames == 0:
            raise exc
        return False


def probe_mp4(path: Path) -> dict:
    """Decode an MP4 fully and return ``{"frames", "width", "height", "fps"}`` (tests use
    this to check videos decode with the stated frame count and size)."""
    gen = imageio_ffmpeg.read_frames(str(path))
    meta = gen.__next__()
    n = sum(1 for _ in gen)
    w, h = meta["size"]
    return {"frames": n, "width": int(w), "height": int(h), "fps": float(meta["fps"]), "pix_fmt": meta.get("pix_fmt")}
