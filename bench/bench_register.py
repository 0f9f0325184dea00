"""Benchmark of grindstack.register on a simulated grinding run.

    PYTHONPATH=src python bench/bench_register.py --slices 60 --width 1000 --height 800

Generates (once, cached under --workdir) a seeded simulated run (split: none), then
registers it with the fiducial and the intensity method (threads = --threads) and with
pystackreg (rigid body, each slice to the previous, on a grey version) as a baseline,
compares every result with the simulator's truth (``expected_registration``) and prints
a markdown table: RMS / max displacement error at the image centre, RMS over the crop
(the transform difference evaluated on a grid over the crop), RMS angle error, time and
slices per second, CPU time per slice (less sensitive to other processes on a shared
machine than the wall time) and the peak resident memory. Also the plain read-only
throughput of the same files (grindstack.io.read_slice, i.e. OpenImageIO, and the BMP
fast path registration uses), and whether the goals are met:

* fiducial: >= 20 slices/s end to end with 2 threads, RMS error <= 0.25 px / 0.02 deg,
  peak memory <= ~20 slices.
"""

from __future__ import annotations

import argparse
import csv
import logging
import resource
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from grindstack import io
from grindstack import register as R
from grindstack.geometry import Rigid
from grindstack.imaging import channel_mean
from grindstack.params import RegisterParams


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
        grey = channel_mean(io.read_slice(s)).astype(np.float64)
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

    def read_only(reader) -> tuple[float, float]:
        t, c = time.perf_counter(), time.process_time()
        with ThreadPoolExecutor(args.threads) as pool:
            for _ in pool.map(reader, slices):
                pass
        return time.perf_counter() - t, time.process_time() - c

    read_only(io.read_slice)  # page cache warm
    t_read, c_read = read_only(lambda sl: io.read_image_oiio(sl.path, sl.page))
    t_fast, c_fast = read_only(io.read_slice)
    slice_bytes = io.read_slice(slices[0]).nbytes
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    rows = []
    cpu, rss, sizes = {}, {}, {}
    box_for_errors = None
    for method in [m for m in args.methods.split(",") if m]:
        out = args.workdir / f"out_{method}"
        shutil.rmtree(out, ignore_errors=True)
        t, c = time.perf_counter(), time.process_time()
        R.register_specimen(slices, out / "slices", transforms_tsv=out / "transforms.tsv",
                            crop_json=out / "crop.json", drift_png=out / "drift.png",
                            residual_png=out / "residual.png", params=RegisterParams(method=method),
                            threads=args.threads)
        dt, dc = time.perf_counter() - t, time.process_time() - c
        cpu[method] = dc
        rss[method] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        sizes[method] = float(np.mean([p.stat().st_size for p in (out / "slices").glob("*.png")]))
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
    print(f"| plain read-only, OpenImageIO ({args.threads} threads) | | | | | | {t_read:.2f} | "
          f"{n / t_read:.1f} |")
    print(f"| plain read-only, io.read_slice (Pillow BMP path) ({args.threads} threads) | | | | | | {t_fast:.2f} | "
          f"{n / t_fast:.1f} |")
    print(f"\nread-only CPU: OpenImageIO {c_read / n * 1e3:.1f} ms/slice, io.read_slice {c_fast / n * 1e3:.1f} ms/slice")
    for name, e, dt in rows:
        if not name.startswith("grindstack"):
            continue
        method = name.split()[1]
        print(f"\n{name}: {n / dt:.1f} slices/s, wall {dt / n * 1e3:.1f} ms/slice, CPU {cpu[method] / n * 1e3:.1f} ms/slice "
              f"({cpu[method] / dt:.2f} cores busy); {t_read / dt:.2f} x OpenImageIO read-only throughput, "
              f"{t_fast / dt:.2f} x io.read_slice read-only throughput; peak RSS {rss[method] / 2**20:.0f} MiB "
              f"(= {rss[method] / slice_bytes:.1f} photos; {rss0 / 2**20:.0f} MiB before registering); "
              f"mean PNG {sizes[method] / 1e6:.2f} MB")
        if method == "fiducial":
            goals = [
                (f"speed >= 20 slices/s (threads={args.threads})", n / dt >= 20, f"{n / dt:.1f} slices/s"),
                ("CPU <= 100 ms/slice (= 20 slices/s on 2 fully used cores)", cpu[method] / n <= 0.100,
                 f"{cpu[method] / n * 1e3:.1f} ms/slice"),
                ("RMS error at the centre <= 0.25 px", e["rms_centre"] <= 0.25, f"{e['rms_centre']:.3f} px"),
                ("RMS angle error <= 0.02 deg", e["rms_angle"] <= 0.02, f"{e['rms_angle']:.4f} deg"),
                ("peak memory <= ~20 photos", rss[method] <= 20 * slice_bytes + rss0,
                 f"{(rss[method] - rss0) / slice_bytes:.1f} photos above the {rss0 / 2**20:.0f} MiB before"),
            ]
            print("\nGOALS (fiducial):")
            for label, ok, value in goals:
                print(f"  [{'MET' if ok else 'NOT MET'}] {label}: {value}")


if __name__ == "__main__":
    main()
