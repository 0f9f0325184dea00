"""Memory at scale: peak RSS of registration and volume building for 250 and 1,000 slices.

    .venv/bin/python bench/bench_scale.py [--slices 250 1000] [--width 1000 --height 800]

Generates simulated runs (seeded, cached under bench/cache/), then runs each stage in its
own process and prints its peak RSS beside the size of one colour slice and of the whole
colour stack. Streaming means the peak stays roughly flat as the slice count grows (the
grey output volume, one byte per voxel, is the only part that grows).
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / "bench" / "cache"

STAGE = r"""
import json, resource, sys, time
from pathlib import Path
from grindstack import io
from grindstack.params import RegisterParams, VolumeParams
from grindstack.register import register_specimen
from grindstack.volume import build_volume
stage, run, out = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
t0 = time.perf_counter()
if stage == "register":
    slices = io.discover_slices(run / "photos")
    io.check_slices(slices)
    register_specimen(slices, out / "slices", transforms_tsv=out / "transforms.tsv", crop_json=out / "crop.json",
                      drift_png=out / "drift.png", residual_png=out / "residual.png", threads=2,
                      params=RegisterParams(method="fiducial"))
else:
    paths, names, dropped = io.registered_stack(out / "slices", out / "transforms.tsv")
    build_volume(paths, out / "v.tif", out / "v.nrrd", out / "v.json", VolumeParams(invert=True, flatten_sigma_px=0),
                 pixel_size_um=25, slice_spacing_um=40, dropped_positions=dropped)
print(json.dumps({"seconds": time.perf_counter() - t0,
                  "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def simulated(n: int, w: int, h: int) -> Path:
    d = CACHE / f"scale_{n}_{w}x{h}"
    if not (d / "whole" / "photos").is_dir():
        from grindstack.simulate import simulate_run

        simulate_run(d, seed=11, n_slices=n, height=h, width=w, pixel_size_um=25, slice_spacing_um=40, split="none")
    return d / "whole"


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--slices", type=int, nargs="+", default=[250, 1000])
    ap.add_argument("--width", type=int, default=1000)
    ap.add_argument("--height", type=int, default=800)
    a = ap.parse_args()
    rows = []
    for n in a.slices:
        t0 = time.perf_counter()
        run = simulated(n, a.width, a.height)
        sim_s = time.perf_counter() - t0
        out = CACHE / f"out_{n}_{a.width}x{a.height}"
        for stage in ("register", "volume"):
            r = subprocess.run([sys.executable, "-c", STAGE, stage, str(run), str(out)], capture_output=True, text=True)
            if r.returncode:
                raise SystemExit(r.stderr[-3000:])
            res = json.loads(r.stdout.strip().splitlines()[-1])
            rows.append((stage, n, res["seconds"], res["peak_mb"]))
        print(f"(simulated {n} slices in {sim_s:.0f} s, cached)", file=sys.stderr)
    slice_mb = a.width * a.height * 3 / 1e6
    print(f"one colour slice: {slice_mb:.1f} MB")
    print("| stage | slices | seconds | slices/s | peak RSS MB | colour stack MB | peak / slice | peak / stack |")
    print("|---|---|---|---|---|---|---|---|")
    for stage, n, s, mb in rows:
        stack = n * slice_mb
        print(f"| {stage} | {n} | {s:.1f} | {n / s:.1f} | {mb:.0f} | {stack:.0f} | {mb / slice_mb:.0f} | {mb / stack:.3f} |")


if __name__ == "__main__":
    main()
