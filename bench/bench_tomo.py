"""Benchmark of grindstack.tomo's DICOM series reader against plain pydicom, side by side.

    PYTHONPATH=src python bench/bench_tomo.py --slices 500 --size 512 --repeats 5

Writes (once, cached under --workdir) a CT series of ``--slices`` files of size x size
int16-valued HU (stored unsigned with RescaleIntercept -1024, as scanners write them) with
pydicom, in shuffled file-name order, then times, alternating and best of ``--repeats``:

* ``pydicom``: ``pydicom.dcmread`` + ``.pixel_array`` of every file (nothing else: no
  order, no stacking, no rescale), the floor any reader built on pydicom pays;
* ``pydicom + stack``: the same, stacked into one array in name order;
* ``grindstack``: :func:`grindstack.tomo.read_dicom_series` (one series check, the pixel
  data against the headers' claims, order from ImagePositionPatient, even-spacing check,
  stack, rescale to int16 HU, spacing);
* ``grindstack, gantry-tilted``: the same series written with ImagePositionPatient drifting
  0.35 mm (0.875 px) per slice in y (a tilt of 35°), read and corrected (each slice shifted
  in its plane, :func:`grindstack.tomo.shear_onto_grid`); only with ``--tilt``.

Prints a markdown table and the ratio grindstack / pydicom (goal: at most 2).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import pydicom

from grindstack.tomo.dicom import read_dicom_series

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from tomo_files import write_dicom_series  # noqa: E402 - the tests' DICOM writer


def write_series(folder: Path, n: int, size: int, seed: int = 0, drift_mm: float = 0.0) -> list[Path]:
    """A CT series of ``n`` slices (sphere of bone in soft tissue in air, noise), cached."""
    done = folder.parent / f"{folder.name}.done"  # beside the series: the folder holds DICOM files only
    if done.exists():
        return sorted(p for p in folder.iterdir() if p.suffix == ".dcm")
    rng = np.random.default_rng(seed)
    zz, yy, xx = np.ogrid[:n, :size, :size]
    r = np.sqrt(((zz - n / 2) / n * size) ** 2 + (yy - size / 2) ** 2 + (xx - size / 2) ** 2)
    hu = np.where(r < size * 0.3, 700, np.where(r < size * 0.45, 40, -1000)).astype(np.int16)
    hu += rng.integers(-20, 20, hu.shape, dtype=np.int16)
    names = [f"IM{k:05d}.dcm" for k in rng.permutation(n)]
    files = write_dicom_series(folder, hu, (0.5, 0.4, 0.4), names=names, drift_mm_yx=(drift_mm, 0.0))
    done.write_text("ok")
    return sorted(files)


def time_pydicom(files: list[Path], stack: bool) -> float:
    t = time.perf_counter()
    arrays = [pydicom.dcmread(f).pixel_array for f in files]
    if stack:
        np.stack(arrays)
    return time.perf_counter() - t


def time_grindstack(folder: Path, tilted: bool = False) -> float:
    t = time.perf_counter()
    tv = read_dicom_series(folder, gantry_tilt="correct")
    assert tv.volume.dtype == np.int16 and ("gantry_tilt" in tv.record) == tilted
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--slices", type=int, default=500)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/grindstack-bench-tomo"))
    ap.add_argument("--tilt", action="store_true", help="also time a gantry-tilted copy of the series (corrected)")
    a = ap.parse_args()
    folder = a.workdir / f"ct_{a.slices}x{a.size}"
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    files = write_series(folder, a.slices, a.size)
    print(f"series: {len(files)} files of {a.size}x{a.size} in {folder} ({time.perf_counter() - t0:.1f} s to "
          f"write or find); {platform.processor() or platform.machine()}, pydicom {pydicom.__version__}")
    tilted = a.workdir / f"ct_{a.slices}x{a.size}_tilted"
    if a.tilt:
        tilted.mkdir(parents=True, exist_ok=True)
        write_series(tilted, a.slices, a.size, drift_mm=0.35)
    for f in [*files, *(sorted(tilted.iterdir()) if a.tilt else [])]:  # warm the page cache: all start alike
        f.read_bytes()
    runs = {"pydicom": [], "pydicom + stack": [], "grindstack": [], **({"grindstack, gantry-tilted": []}
                                                                          if a.tilt else {})}
    for _ in range(a.repeats):  # alternating, so a busy moment hits all alike
        runs["pydicom"].append(time_pydicom(files, stack=False))
        runs["pydicom + stack"].append(time_pydicom(files, stack=True))
        runs["grindstack"].append(time_grindstack(folder))
        if a.tilt:
            runs["grindstack, gantry-tilted"].append(time_grindstack(tilted, tilted=True))
    base = min(runs["pydicom"])
    print("\n| reader | best s | all s | slices/s | ratio to pydicom |\n|---|---|---|---|---|")
    for k, v in runs.items():
        print(f"| {k} | {min(v):.2f} | {', '.join(f'{x:.2f}' for x in v)} | {len(files) / min(v):.0f} | "
              f"{min(v) / base:.2f} |")
    ratio = min(runs["grindstack"]) / base
    print(f"\ngrindstack / pydicom: {ratio:.2f} (goal <= 2): {'met' if ratio <= 2 else 'NOT met'}")


if __name__ == "__main__":
    main()
