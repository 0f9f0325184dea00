"""Benchmark of grindstack.register on a simulated grinding run.

    PYTHONPATH=src python bench/bench_register.py --slices 60 --width 1000 --height 800

Generates (once, cached under --workdir) a seeded simulated run (split: none), then
registers it with the fiducial and the intensity method (threads = --threads) and with
pystackreg (rigid body, each slice to the previous, on a grey version) as a baseline,
compares every result with the simulator's truth (``expected_registration``) and prints
a markdown table: RMS / max displacement error at the image centre, RMS over the crop
(the transform difference evaluated on a grid over the crop), RMS angle error, time and
slices per second. Also the plain read-only throughput of the same files.
"""

from __future__ import annotations

import argparse
import csv
import logging
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from grindstack import io
from grindstack import register as R
from grindstack.geometry import Rigid


def errors(est: list[Rigid], truth: list[Rigid], box) -> dict:
    c = truth[0].centre
    x0, y0, x1, y1 = box
    gx, gy = np.meshgrid(np.linspace(x0, x1 - 1, 9), np.linspace(y0, y1 - 1, 9))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    ec, eg, ea = [], [], []
    for g, t in zip(est, truth, strict=True):
        ec.append(float(np.linalg.norm(g.apply([c]) - t.apply([c]))))
        # points of the datum frame (crop) mapped back to the photo by each transform
        eg.append(float(np.sqrt(np.mean(np.sum((g.inverse().apply(grid) - t.inverse().apply(grid)) ** 2, axis=1)))))
        ea.append(g.angle_deg - t.angle_deg)
    return {"rms_centre": float(np.sqrt(np.mean(np.square(ec)))), "max_centre": float(np.max(ec)),
            "rms_crop": float(np.sqrt(np.mean(np.square(eg)))), "rms_angle": float(np.sqrt(np.mean(np.square(ea)))),
            "max_angle": float(np.max(np.abs(ea)))}


def read_tsv(path: Path, centre) -> list[Rigid]:
    with open(path) as fh:
        return [Rigid(float(r["angle_deg"]), float(r["dx_px"]), float(r["dy_px"]), centre)
                for r in csv.DictReader(fh, delimiter="\t")]


def run_pystackreg(slices, centre) -> list[Rigid]:
    from pystackreg import StackReg

    sr = StackReg(StackReg.RIGID_BODY)
    prev = None
    out = [Rigid.identity(centre)]
    acc = np.eye(3)
    for i, s in enumerate(slices):
        grey = R.to_grey(io.read_slice(s)).astype(np.float64)
        if i > 0:
            # tmat maps output (reference) coordinates to moving-image coordinates
            tmat = sr.register(prev, grey)
            acc = acc @ tmat  # reference 0 -> photo i
            out.append(Rigid.from_matrix(np.linalg.inv(acc), centre))
        prev = grey
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--slices", type=int, default=60)
    ap.add_argument("--width", type=int, default=1000)
    ap.add_argument("--height", type=int, default=800)
    ap.add_argument("--seed", type=int, default=20261213)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/grindstack_bench_register"))
    ap.add_argument("--no-baseline", action="store_true", help="skip pystackreg")
    ap.add_argument("--methods", default="fiducial,intensity")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from grindstack import simulate

    run_root = args.workdir / f"sim_{args.seed}_{args.slices}_{args.width}x{args.height}"
    run = run_root / "whole"
    if not (run / "truth").exists():
        t = time.perf_counter()
        simulate.simulate_run(run_root, seed=args.seed, n_slices=args.slices, height=args.height, width=args.width,
                              pixel_size_um=40.0, slice_spacing_um=40.0, split="none", image_format="bmp")
        print(f"simulated {args.slices} slices {args.width}x{args.height} in {time.perf_counter() - t:.1f} s")
    slices = io.discover_slices(run / "photos")
    truth = simulate.expected_registration(run, datum=0)
    centre = truth[0].centre
    n = len(slices)

    import matplotlib.pyplot  # noqa: F401  (import cost outside the timings)

    t = time.perf_counter()
    with ThreadPoolExecutor(args.threads) as pool:
        for _ in pool.map(io.read_slice, slices):
            pass
    t_read = time.perf_counter() - t
    rows = []
    box_for_errors = None
    for method in [m for m in args.methods.split(",") if m]:
        out = args.workdir / f"out_{method}"
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        R.register_specimen(slices, out / "slices", transforms_tsv=out / "transforms.tsv",
                            crop_json=out / "crop.json", drift_png=out / "drift.png",
                            residual_png=out / "residual.png", method=method, threads=args.threads)
        dt = time.perf_counter() - t
        import json

        crop = json.loads((out / "crop.json").read_text())
        box = (crop["x0"], crop["y0"], crop["x1"], crop["y1"])
        box_for_errors = box_for_errors or box
        e = errors(read_tsv(out / "transforms.tsv", centre), truth, box_for_errors)
        rows.append((f"grindstack {method} (read+fit+warp+write)", e, dt))
    if not args.no_baseline:
        t = time.perf_counter()
        est = run_pystackreg(slices, centre)
        dt = time.perf_counter() - t
        rows.append(("pystackreg RIGID_BODY, previous (read+fit only)", errors(est, truth, box_for_errors), dt))

    print(f"\n{n} slices, {args.width}x{args.height} colour BMP, threads={args.threads}; crop {box_for_errors}\n")
    print("| method | RMS err centre (px) | max err centre (px) | RMS err over crop (px) | RMS angle err (deg) "
          "| max angle err (deg) | time (s) | slices/s |")
    print("|---|---|---|---|---|---|---|---|")
    for name, e, dt in rows:
        print(f"| {name} | {e['rms_centre']:.3f} | {e['max_centre']:.3f} | {e['rms_crop']:.3f} | "
              f"{e['rms_angle']:.4f} | {e['max_angle']:.4f} | {dt:.2f} | {n / dt:.1f} |")
    print(f"| plain read-only ({args.threads} threads) | | | | | | {t_read:.2f} | {n / t_read:.1f} |")
    for name, _e, dt in rows:
        if name.startswith("grindstack"):
            print(f"\n{name}: {n / dt:.1f} slices/s = {t_read / dt:.2f} x read-only throughput")


if __name__ == "__main__":
    main()
