"""Benchmark of grindstack.render.

* Cycles turntable, preview preset (16 samples, OIDN, 480x480 px) on 2 CPU threads, for a
  mesh of about 200k faces: seconds per frame (goal <= 1.5 s). The CPU time of the render
  process is printed too, since wall time depends on what else the machine runs.
* Virtual X-ray of a 250 x 500 x 400 (z, y, x) volume at 480 px, in fossil mode (threshold
  115: the body and its inclusions, the matrix black), mean and max: frames per second
  (goal >= 5 here; the paper-scale bar, bench/suite.py's X-ray row, is 14).

Run: ``PYTHONPATH=src python bench/bench_render.py [--frames 8] [--skip-turntable]``
"""

from __future__ import annotations

import argparse
import logging
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import ndimage
from skimage.measure import marching_cubes

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from grindstack import render, xray  # noqa: E402
from grindstack.io import write_volume_tiff  # noqa: E402
from grindstack.meshio import export_mesh  # noqa: E402
from grindstack.params import RenderParams  # noqa: E402


def bumpy_mesh(n: int = 210, spacing_mm: float = 0.036):
    """A lumpy ellipsoid with ridges (a fake fossil), marching cubes, in mm."""
    rng = np.random.default_rng(0)
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float32) / n - 0.5
    r = np.sqrt((x / 0.42) ** 2 + (y / 0.3) ** 2 + (z / 0.22) ** 2)
    noise = ndimage.gaussian_filter(rng.standard_normal((n, n, n)).astype(np.float32), 4) * 6
    field = 1 - r + 0.05 * np.sin(x * 60) + 0.08 * noise
    v, f, _, _ = marching_cubes(field, 0.0, spacing=(spacing_mm,) * 3)
    return v[:, ::-1].copy(), f[:, ::-1].copy()


def write_ply(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    export_mesh(np.asarray(v, float), np.asarray(f), ply=path)


def fossil_volume(shape=(250, 500, 400)):
    """uint8 volume: a bright lumpy body with inclusions in a dark, slightly noisy matrix."""
    rng = np.random.default_rng(1)
    small = tuple(s // 8 for s in shape)
    blob = ndimage.gaussian_filter(rng.standard_normal(small).astype(np.float32), 1.5)
    blob = ndimage.zoom(blob, [s / t for s, t in zip(shape, small, strict=True)], order=1)
    z, y, x = (np.linspace(-1, 1, s, dtype=np.float32) for s in shape)
    r = np.sqrt(z[:, None, None] ** 2 / 0.5 + y[None, :, None] ** 2 / 0.8 + x[None, None, :] ** 2 / 0.6)
    body = (1 - r) * 3 + blob * 4
    return np.clip(30 + 170 * (body > 0) + 40 * (blob > 0.25), 0, 255).astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--skip-turntable", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="folder to keep the outputs in")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    log = logging.getLogger("bench")
    out = args.keep or Path(tempfile.mkdtemp(prefix="bench_render_"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"load average at start: {os.getloadavg()}")

    if not args.skip_turntable:
        v, f = bumpy_mesh()
        write_ply(out / "fossil.ply", v, f)
        print(f"turntable mesh: {len(v)} vertices, {len(f)} faces")
        c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        res = render.render_turntable(
            [out / "fossil.ply"], out / "tt.mp4", out / "tt_poster.png", out / "tt.blend",
            RenderParams(preset="preview", frames=args.frames), threads=2, log=log,
        )
        wall = time.perf_counter() - t0
        c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime)
        print(
            f"turntable preview {res['resolution'][0]}x{res['resolution'][1]}, {res['samples']} samples, "
            f"denoise {res['denoise']}, 2 threads: {res['seconds_per_frame']:.2f} s/frame (goal <= 1.5); "
            f"whole job {wall:.1f} s incl. poster ({res['poster_samples']} samples) and start-up; "
            f"render process CPU {cpu:.1f} s"
        )
        print(f"load average after turntable: {os.getloadavg()}")

    vol = fossil_volume()
    write_volume_tiff(out / "vol.tif", vol, (40.0, 20.0, 20.0))
    for threads in (1, 2):
        for mode in ("fossil", "mean", "max"):
            res = xray.xray_video(out / "vol.tif", out / f"xr_{mode}.mp4", out / f"xr_{mode}.png",
                                  xray.xray_settings(frames=12, mode=mode), max_size=480, threshold=115,
                                  threads=threads, log=log)
            print(
                f"x-ray {vol.shape} -> {res['size']} px, {mode}, {threads} thread(s): "
                f"{res['frames_per_second']:.1f} frames/s (goal >= 5); whole job {res['seconds_total']:.1f} s"
            )
    print(f"outputs in {out}")


if __name__ == "__main__":
    main()
