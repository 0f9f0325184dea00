"""One volume slab at full photo size, in-process (issue #31 item 1): does a slab job grow with
the whole stack, and what do cold reads and the PNG decode cost it?

    PYTHONPATH=src .venv/bin/python bench/bench_volume_slab.py --photos /work/bigdata/scale600/whole/photos \\
        --work /work/bigdata/slabbench [--unique 52] [--stacks 150 600] [--repeats 2]

The first ``--unique`` photos are written once as registered slices would be (uncompressed
PNG, as grindstack.register.pass2 writes them); a stack of N slices is a folder of N hard
links cycling over them, with a ``transforms.tsv`` (a sub-pixel shift and 0.05° on every slice, so the resampling noise is equalised as after
a real registration)
and a ``crop.json``. The slab of stack positions ``[50, 100)`` (``scale.slab_slices`` 50; fewer
with fewer ``--unique``, so that each of its slices is a file of its own) is
built from each stack with :func:`grindstack.volume.build_volume_slab` and the benchmark's
``volume.xy_factor: 3``, warm (its files just read) and cold (their pages dropped from the
page cache with ``posix_fadvise(DONTNEED)`` first), interleaved; recorded: CPU s, wall s and
MB read from the disk (``/proc/self/io`` ``read_bytes``). Then the part a fused warp-and-slab
job would save: the read and decode of the slab's 50 PNGs alone (warm and cold).
"""

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from grindstack.io import read_image, registered_stack, write_image
from grindstack.params import VolumeParams
from grindstack.volume import build_volume_slab, resampling_maps

SLAB = [50, 100]  # [50, 50 + min(50, --unique)): every slice of the slab its own file
PNG_ATTRIBUTES = {"png:compressionLevel": 0, "png:filter": 8}  # grindstack.register.pass2's: uncompressed


def read_bytes() -> int:
    """Bytes this process has read from the disk (not the page cache)."""
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("read_bytes"):
            return int(line.split()[1])
    return 0


def evict(paths) -> None:
    """Drop the files' pages from the page cache (a later read goes to the disk)."""
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def make_slices(photos: Path, out: Path, n: int) -> list[Path]:
    """The first ``n`` photos as registered-slice PNGs (written once, kept)."""
    out.mkdir(parents=True, exist_ok=True)
    src = sorted(photos.glob("*.bmp"))[:n]
    if len(src) < n:
        raise SystemExit(f"{photos}: {len(src)} photos, --unique {n} needs that many")
    done = []
    for p in src:
        q = out / f"{p.stem}.png"
        if not q.exists():
            write_image(q, read_image(p), attributes=PNG_ATTRIBUTES)
        done.append(q)
    return done


def make_stack(unique: list[Path], root: Path, n: int) -> tuple[Path, Path, Path]:
    """A registered stack of ``n`` slices: hard links cycling over ``unique``."""
    d = root / f"stack{n}"
    shutil.rmtree(d, ignore_errors=True)
    (d / "slices").mkdir(parents=True)
    rows = ["slice\tname\tfile\tdx_px\tdy_px\tangle_deg\tresidual_px\tmethod\tmanual\tdropped"]
    for i in range(n):
        name = f"slice_{i + 1:04d}"
        os.link(unique[i % len(unique)], d / "slices" / f"{name}.png")
        rows.append(f"{i}\t{name}\t{name}.bmp\t0.300000\t-0.200000\t0.050000\t0.000000\tfiducial\t0\t0")
    (d / "transforms.tsv").write_text("\n".join(rows) + "\n")
    h, w = read_image(unique[0]).shape[:2]
    (d / "crop.json").write_text(json.dumps({"x0": 0, "y0": 0, "width": w, "height": h,
                                             "photo_width": w, "photo_height": h}))
    return d / "slices", d / "transforms.tsv", d / "crop.json"


def measure(fn, cold_paths) -> dict:
    if cold_paths is not None:
        evict(cold_paths)
    b, c, t = read_bytes(), time.process_time(), time.perf_counter()
    fn()
    return {"cpu_s": time.process_time() - c, "wall_s": time.perf_counter() - t, "disk_mb": (read_bytes() - b) / 1e6}


def slab_run(stack, out: Path):
    slices, tsv, crop = stack
    paths, _, dropped = registered_stack(slices, tsv)
    shutil.rmtree(out, ignore_errors=True)
    params = VolumeParams(xy_factor=3)
    warps = resampling_maps(tsv, crop)  # sub-pixel warps, as a real registration's: the noise equalised
    build_volume_slab(paths, tuple(SLAB), out, params, pixel_size_um=13.0, slice_spacing_um=40.0, dropped_positions=dropped,
                      warps=warps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--photos", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--unique", type=int, default=52)
    ap.add_argument("--stacks", type=int, nargs="+", default=[150, 600])
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    SLAB[1] = SLAB[0] + min(50, a.unique)
    unique = make_slices(a.photos, a.work / "unique", a.unique)
    stacks = {n: make_stack(unique, a.work, n) for n in a.stacks}
    rows = []
    for rep in range(a.repeats):
        for n, stack in stacks.items():
            slab_paths = registered_stack(*stack[:2])[0][SLAB[0]:SLAB[1]]
            for mode in ("warm", "cold"):
                r = measure(lambda s=stack: slab_run(s, a.work / "slab.zarr"), slab_paths if mode == "cold" else None)
                rows.append({"what": "build_volume_slab", "stack": n, "mode": mode, "rep": rep, **r})
                print(rows[-1], flush=True)
        for mode in ("warm", "cold"):
            paths = registered_stack(*stacks[a.stacks[0]][:2])[0][SLAB[0]:SLAB[1]]
            r = measure(lambda p=paths: [read_image(q) for q in p], paths if mode == "cold" else None)
            rows.append({"what": f"read {SLAB[1] - SLAB[0]} PNGs", "stack": a.stacks[0], "mode": mode, "rep": rep, **r})
            print(rows[-1], flush=True)
    print("\n| what | stack | mode | CPU s (median) | wall s (median) | MB from disk |\n|---|---:|---|---:|---:|---:|")
    keys = sorted({(r["what"], r["stack"], r["mode"]) for r in rows})
    for k in keys:
        sel = [r for r in rows if (r["what"], r["stack"], r["mode"]) == k]
        print(f"| {k[0]} | {k[1]} | {k[2]} | {np.median([r['cpu_s'] for r in sel]):.2f} | "
              f"{np.median([r['wall_s'] for r in sel]):.2f} | {np.median([r['disk_mb'] for r in sel]):.0f} |")
    (a.work / "bench_volume_slab.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
