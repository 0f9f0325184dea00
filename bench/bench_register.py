"""Registration throughput against the read-only decode of the same photos, side by side.

    PYTHONPATH=src python bench/bench_register.py                       # 120 slices 1000x800, 2 threads
    PYTHONPATH=src python bench/bench_register.py --baseline-module /tmp/old_register.py

In ONE process, on the same seeded simulated run (``grindstack.simulate``, seed 2026,
split none, 24-bit colour BMP, generated once and cached under ``--workdir``), with the same
thread count, in this order:

(a) read-only: decode every photo with ``io.read_slice`` (the reader registration uses) on a
    pool of ``--threads`` (the page cache is warmed first);
(b) ``register_specimen`` fiducial; (c) ``register_specimen`` intensity;
(a) again (the machine may be shared: ``--repeat`` interleaves the runs; the ratios use the
    median registration run and the median of the read-only runs);
(d) the floor of any registration that writes its slices: each photo decoded (once, and twice
    as the slab jobs do) and its crop written as the registered PNG, with no fit and no warp
    (interleaved with the others, median of ``--repeat``). Each ratio is also given in CPU
    time, which a shared machine disturbs less than the short read-only wall times.

It prints slices/s of each, the ratios (b)/(a) and (c)/(a) (issue #19 asks >= 0.5), the
error of (b) against the simulator's truth (RMS over a 9x9 grid on the crop, as the suite's
"RMS px over crop"), and the CPU time per slice of every step (``time.thread_time`` of the
calling worker, summed over the run, divided by the slices; nested steps are listed "of
which"). The steps are timed by wrapping the register module's functions, in one more run of
each configuration on one thread after the timed runs: the wrappers cost time of their own,
and with more than one thread pass 1 fits on worker processes, which they cannot follow. The
CPU times of the timed runs include those worker processes'.

``--baseline-module FILE`` also runs (b) and (c) with another copy of the register module
(a one-file register.py of a commit before it became a package, e.g. ``git show
631718f:src/grindstack/register.py > FILE``), interleaved with the current
one, so that before and after are measured side by side; their outputs are then compared
byte for byte (registered PNGs, ``transforms.tsv``, ``crop.json``). ``--pystackreg`` adds
the pystackreg baseline (slow: ~0.65 s a slice).
"""

from __future__ import annotations

import argparse
import csv
import filecmp
import hashlib
import importlib.util
import json
import logging
import resource
import shutil
import sys
import time
import types
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from grindstack import io
from grindstack import register as R
from grindstack.geometry import Rigid
from grindstack.imaging import channel_mean
from grindstack.params import RegisterParams
from grindstack.register.pass2 import PNG_ATTRIBUTES

# (step name, function name in the register module, parent step or None)
STEPS = [
    ("phase 1: datum (register_datum)", "register_datum", None),
    ("pass 1 per slice (_fit_slice)", "_fit_slice", None),
    ("  decode for the fit (read_slice_view)", "read_slice_view", "fit"),
    ("decode (read_slice: the datum, pass 2)", "read_slice", None),
    ("block_mask", "block_mask", None),
    ("fiducial fit (fit_fiducial_edges)", "fit_fiducial_edges", None),
    ("  fit: coarse lines (RANSAC)", "_coarse_line", "fit"),
    ("  fit: edge gradient strips", "_edge_gradient", "fit"),
    ("  fit: sub-pixel peaks", "_subpixel_edge_positions", "fit"),
    ("  fit: robust line fits", "_robust_edge_fit", "fit"),
    ("intensity registration", "register_intensity_detail", None),
    ("pass 2 per slice (_warp_and_write)", "_warp_and_write", None),
    ("  warp (warp_slice)", "warp_slice", "pass2"),
    ("  PNG encode + write (write_image)", "write_image", "pass2"),
    ("  digest (hash of the photo: SHA-1, now CRC-32)", "hashlib.sha1", "pass2"),
    ("  grey average-down of the slice (grey_average_down, compiled since round 6)", "grey_average_down", "pass2"),
    ("  photo digest (photo_digest: every 8th row, since round 3)", "photo_digest", "pass2"),
    ("  cut-out of a file view packed (_packed, since round 3)", "_packed", "pass2"),
    ("phase 3: plan (register_plan)", "register_plan", None),
    ("crop (footprints, auto crop, checks)", "_automatic_crop", None),
    ("  footprints (footprint_in_datum; worker threads)", "footprint_in_datum", "plan"),
    ("phase 5: finish (register_finish)", "register_finish", None),
    ("  continuity (stack_continuity)", "stack_continuity", "finish"),
    ("reports (table, drift/residual plots)", "_write_reports", None),
]


def errors(est: list[Rigid], truth: list[Rigid], box) -> dict:
    """Errors of the estimated transforms against the truth: at the image centre (RMS, max,
    px), over a 9x9 grid on the crop (RMS, px; points of the datum frame mapped back to the
    photo by each transform) and of the angle (RMS, max, degrees)."""
    c = truth[0].centre
    x0, y0, x1, y1 = box
    gx, gy = np.meshgrid(np.linspace(x0, x1 - 1, 9), np.linspace(y0, y1 - 1, 9))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    ec, eg, ea = [], [], []
    for g, t in zip(est, truth, strict=True):
        ec.append(float(np.linalg.norm(g.apply([c]) - t.apply([c]))))
        eg.append(float(np.sqrt(np.mean(np.sum((g.inverse().apply(grid) - t.inverse().apply(grid)) ** 2, axis=1)))))
        ea.append(g.angle_deg - t.angle_deg)
    return {"rms_centre": float(np.sqrt(np.mean(np.square(ec)))), "max_centre": float(np.max(ec)),
            "rms_crop": float(np.sqrt(np.mean(np.square(eg)))), "rms_angle": float(np.sqrt(np.mean(np.square(ea)))),
            "max_angle": float(np.max(np.abs(ea)))}


def read_tsv(path: Path, centre) -> list[Rigid]:
    """The transforms of a ``transforms.tsv``, as :class:`Rigid` about ``centre``."""
    with open(path) as fh:
        return [Rigid(float(r["angle_deg"]), float(r["dx_px"]), float(r["dy_px"]), centre)
                for r in csv.DictReader(fh, delimiter="\t")]


def run_pystackreg(slices, centre, warp: bool = False) -> list[Rigid]:
    """pystackreg RIGID_BODY, each slice to the previous, chained: read + fit, and with
    ``warp`` each photo's channels transformed too (``StackReg.transform``, as registration
    warps the colour photo; nothing is written)."""
    from pystackreg import StackReg

    sr = StackReg(StackReg.RIGID_BODY)
    prev = None
    out = [Rigid.identity(centre)]
    acc = np.eye(3)
    for i, s in enumerate(slices):
        img = io.read_slice(s)
        grey = channel_mean(img).astype(np.float64)
        if i > 0:
            tmat = sr.register(prev, grey)  # output (reference) coordinates -> moving-image coordinates
            acc = acc @ tmat
            out.append(Rigid.from_matrix(np.linalg.inv(acc), centre))
        if warp:
            chans = img if img.ndim == 3 else img[:, :, None]
            for c in range(chans.shape[2]):
                sr.transform(chans[:, :, c].astype(np.float64), tmat=acc)
        prev = grey
    return out


class StepTimer:
    """Wrap functions of a register module to sum the CPU time of the calling thread per step
    (restored by :meth:`restore`)."""

    def __init__(self, module):
        self.module = module
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._saved: list[tuple[object, str, object]] = []
        for label, name, _ in STEPS:
            if name.startswith("hashlib."):
                proxy = types.SimpleNamespace(**{k: getattr(hashlib, k) for k in dir(hashlib) if not k.startswith("__")})
                # the digest's hash: SHA-1 now, BLAKE2b before (a --baseline-module may use it)
                proxy.sha1 = self._wrap(label, hashlib.sha1)
                proxy.blake2b = self._wrap(label, hashlib.blake2b)
                # ... and zlib's CRC-32 (the digest since the registration fast round)
                zproxy = types.SimpleNamespace(**{k: getattr(zlib, k) for k in dir(zlib) if not k.startswith("__")})
                zproxy.crc32 = self._wrap(label, zlib.crc32)
                for owner in owners(module):
                    if hasattr(owner, "hashlib"):
                        self._swap(owner, "hashlib", proxy)
                    if hasattr(owner, "zlib"):
                        self._swap(owner, "zlib", zproxy)
                continue
            for owner in owners(module):
                if hasattr(owner, name):
                    self._swap(owner, name, self._wrap(label, getattr(owner, name)))

    def _swap(self, owner, name, value):
        self._saved.append((owner, name, getattr(owner, name)))
        setattr(owner, name, value)

    def _wrap(self, label, fn):
        def timed(*a, **k):
            t = time.thread_time()
            try:
                return fn(*a, **k)
            finally:
                self.seconds[label] = self.seconds.get(label, 0.0) + time.thread_time() - t
                self.calls[label] = self.calls.get(label, 0) + 1
        return timed

    def restore(self):
        for owner, name, value in reversed(self._saved):
            setattr(owner, name, value)


def owners(module) -> list:
    """Where a register module's functions are looked up: the module itself (a one-file
    register.py, as before the package), or each module of the package ``grindstack.register``
    (a function is looked up in the module that calls it)."""
    if not hasattr(module, "__path__"):
        return [module]
    for name in getattr(module, "__all__", []):  # the package loads its modules on first use (lazy_api)
        getattr(module, name)
    return [m for n, m in sorted(sys.modules.items()) if n.startswith(module.__name__ + ".")]


def entry(module):
    """The module's ``register_specimen`` (the package has it in ``grindstack.register.specimen``)."""
    if hasattr(module, "register_specimen"):
        return module.register_specimen
    return importlib.import_module(f"{module.__name__}.specimen").register_specimen


def load_module(path: Path, name: str = "baseline_register"):
    """Import another copy of the register module from a file (it imports the rest of grindstack)."""
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def simulated_run(workdir: Path, n: int, width: int, height: int, seed: int) -> Path:
    """The ``whole`` folder of a cached simulated run (generated on first use)."""
    from grindstack import simulate

    root = workdir / f"sim_none_{n}_{width}x{height}_seed{seed}"
    if not (root / "simulation.json").exists():
        t = time.perf_counter()
        shutil.rmtree(root, ignore_errors=True)
        simulate.simulate_run(root, seed=seed, n_slices=n, height=height, width=width, pixel_size_um=40.0,
                              slice_spacing_um=40.0, split="none", image_format="bmp")
        print(f"(simulated {n} slices {width}x{height} in {time.perf_counter() - t:.0f} s, cached in {root})")
    return root / "whole"


def read_only(slices, threads: int, reader=io.read_slice) -> dict:
    """Decode every photo with ``reader`` on ``threads`` workers: wall and CPU seconds."""
    t, c = time.perf_counter(), cpu_seconds()
    with ThreadPoolExecutor(threads) as pool:
        for _ in pool.map(reader, slices):
            pass
    return {"wall": time.perf_counter() - t, "cpu": cpu_seconds() - c}


def floor_run(slices, threads: int, box, out: Path, decodes: int = 1) -> dict:
    """The floor of any registration that writes its slices: each photo decoded ``decodes``
    times and its crop box (no fit, no warp) written as the registered PNG is, on ``threads``
    workers: wall and CPU seconds."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    x0, y0, x1, y1 = box

    def one(s):
        for _ in range(decodes - 1):
            io.read_slice(s)
        img = io.read_slice(s)
        io.write_image(out / f"{s.name}.png", np.ascontiguousarray(img[y0:y1, x0:x1]), attributes=PNG_ATTRIBUTES)

    return read_only(slices, threads, one)  # the same pool and timing as the read-only run


def cpu_seconds() -> float:
    """CPU seconds of this process and of its children that have ended (pass 1's worker
    processes, :func:`grindstack.register.pass1.fit_workers`, end with the call)."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + ru.ru_utime + ru.ru_stime


def register_once(module, slices, out: Path, method: str, threads: int, steps: bool = False) -> dict:
    """``register_specimen`` of ``module`` (:func:`entry`) into ``out``: wall, CPU (with the
    worker processes'), and with ``steps`` the steps timed (:class:`StepTimer`; its wrappers
    cost time of their own and cannot follow a fit into a worker process, so the timed runs
    have none)."""
    shutil.rmtree(out, ignore_errors=True)
    timer = StepTimer(module) if steps else None
    try:
        t, c = time.perf_counter(), cpu_seconds()
        entry(module)(slices, out / "slices", transforms_tsv=out / "transforms.tsv",
                      crop_json=out / "crop.json", drift_png=out / "drift.png",
                      residual_png=out / "residual.png", params=RegisterParams(method=method),
                      threads=threads)
        wall, cpu = time.perf_counter() - t, cpu_seconds() - c
    finally:
        if timer:
            timer.restore()
    return {"wall": wall, "cpu": cpu, "steps": dict(timer.seconds) if timer else {}, "out": out}


def compare_outputs(a: Path, b: Path) -> str:
    """Byte comparison of two registration outputs: PNGs, transforms.tsv, crop.json."""
    names = sorted(p.name for p in (a / "slices").glob("*.png"))
    same = [n for n in names if (b / "slices" / n).is_file() and filecmp.cmp(a / "slices" / n, b / "slices" / n,
                                                                           shallow=False)]
    px = 0
    for n in sorted(set(names) - set(same)):
        px += int(np.count_nonzero(io.read_image(a / "slices" / n) != io.read_image(b / "slices" / n)))
    tsv = filecmp.cmp(a / "transforms.tsv", b / "transforms.tsv", shallow=False)
    # crop.json names its figures by path: compare with each run's folder taken out
    crop = (a / "crop.json").read_text().replace(str(a), "OUT") == (b / "crop.json").read_text().replace(str(b), "OUT")
    return (f"{len(same)}/{len(names)} PNGs byte-identical ({px} differing values in the others), "
            f"transforms.tsv {'identical' if tsv else 'DIFFERS'}, crop.json {'identical' if crop else 'DIFFERS'}")


def _step_table(results: dict[str, dict], n: int) -> None:
    cols = list(results)
    print("\nCPU ms per slice of each step, from one more run of each on ONE thread with the steps timed (thread "
          "time of the worker that ran it; indented: of which; the wrappers add time of their own)\n")
    print("| step | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for label, _, _ in STEPS:
        vals = [results[c]["steps"].get(label) for c in cols]
        if all(v is None for v in vals):
            continue
        print(f"| {label} | " + " | ".join("" if v is None else f"{v / n * 1e3:.2f}" for v in vals) + " |")
    print("| **whole run: process CPU** | " + " | ".join(f"**{results[c]['cpu'] / n * 1e3:.2f}**" for c in cols) + " |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--slices", type=int, default=120)
    ap.add_argument("--width", type=int, default=1000)
    ap.add_argument("--height", type=int, default=800)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/grindstack_bench_register"))
    ap.add_argument("--run", type=Path, help="an existing simulated run's whole/ folder (instead of --workdir's)")
    ap.add_argument("--methods", default="fiducial,intensity")
    ap.add_argument("--baseline-module", type=Path, help="another register.py to run side by side (before/after)")
    ap.add_argument("--baseline-io", type=Path, help="another io.py: its read_slice and write_image for the baseline "
                                                     "module, and its read_slice for a read-only baseline run")
    ap.add_argument("--pystackreg", action="store_true", help="also the pystackreg baseline (slow)")
    ap.add_argument("--repeat", type=int, default=1, help="registration runs per configuration (median shown)")
    ap.add_argument("--check-threads", default="", help="e.g. 1,4: rerun fiducial (current) with these thread "
                                                        "counts and compare the outputs byte for byte")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from grindstack.simulate.truth import expected_registration

    run = args.run or simulated_run(args.workdir, args.slices, args.width, args.height, args.seed)
    slices = io.discover_slices(run / "photos", order="ascending", allow_gaps=False)
    truth = expected_registration(run, datum=0)
    centre = truth[0].centre
    n = len(slices)
    import matplotlib.figure  # noqa: F401  (import cost outside the timings)

    modules = {"current": R}
    readers = {"current": io.read_slice}
    if args.baseline_module:
        modules["baseline"] = load_module(args.baseline_module)
    if args.baseline_io:
        old_io = load_module(args.baseline_io, "baseline_io")
        readers["baseline"] = old_io.read_slice
        if "baseline" in modules:
            modules["baseline"].read_slice, modules["baseline"].write_image = old_io.read_slice, old_io.write_image
    methods = [m for m in args.methods.split(",") if m]
    read_only(slices, args.threads)  # page cache warm
    reads = {tag: [read_only(slices, args.threads, reader)] for tag, reader in readers.items()}
    runs: dict[str, list[dict]] = {}
    floors: dict[int, list[dict]] = {1: [], 2: []}  # the floor, by decodes per photo
    box = None
    for _ in range(args.repeat):  # interleaved: current, baseline and floor see the same machine load
        for method in methods:
            for tag, mod in modules.items():
                r = register_once(mod, slices, args.workdir / f"out_{method}_{tag}", method, args.threads)
                runs.setdefault(f"{method} ({tag})", []).append({**r, "tag": tag})
                if box is None:
                    c = json.loads((r["out"] / "crop.json").read_text())
                    box = (c["x0"], c["y0"], c["x1"], c["y1"])
        for decodes, rr in floors.items():
            rr.append(floor_run(slices, args.threads, box, args.workdir / f"out_floor_{decodes}", decodes))
        for tag, reader in readers.items():
            reads[tag].append(read_only(slices, args.threads, reader))
    # each configuration's median run (by wall time); read-only: the median of its runs
    results = {name: sorted(rr, key=lambda r: r["wall"])[len(rr) // 2] for name, rr in runs.items()}
    floor = {d: sorted(rr, key=lambda r: r["wall"])[len(rr) // 2] for d, rr in floors.items()}
    t_read = {tag: float(np.median([r["wall"] for r in rr])) for tag, rr in reads.items()}
    c_read = float(np.median([r["cpu"] for r in reads["current"]]))  # CPU: steadier on a shared machine

    print(f"\n{n} slices {args.width}x{args.height} 24-bit colour BMP ({run}), threads={args.threads}\n")
    print("| run | time (s) | slices/s | ratio to read-only | CPU ms/slice | cores busy | RMS err over crop (px) "
          "| max err centre (px) | RMS angle err (deg) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for tag, rr in reads.items():
        for k, r in enumerate(rr):
            print(f"| (a) read-only decode, read_slice ({tag}), run {k + 1} | {r['wall']:.2f} | {n / r['wall']:.1f} | | "
                  f"{r['cpu'] / n * 1e3:.2f} | {r['cpu'] / r['wall']:.2f} | | | |")
    for name, r in results.items():
        e = errors(read_tsv(r["out"] / "transforms.tsv", centre), truth, box)
        r["errors"] = e
        print(f"| ({'b' if name.startswith('fiducial') else 'c'}) register_specimen {name} | {r['wall']:.2f} | "
              f"{n / r['wall']:.1f} | **{t_read.get(r['tag'], t_read['current']) / r['wall']:.3f}** "
              f"(CPU {c_read / r['cpu']:.3f}) | {r['cpu'] / n * 1e3:.2f} | "
              f"{r['cpu'] / r['wall']:.2f} | {e['rms_crop']:.4f} | {e['max_centre']:.4f} | {e['rms_angle']:.5f} |")
    # the floor: what registration costs at the least, with fitting and warping free
    for decodes, what in ((1, "one decode"), (2, "two decodes, as the slab jobs (fit, warp) read each photo")):
        r = floor[decodes]
        print(f"| (d) floor: decode + write the cropped PNG, no fit, no warp ({what}) | {r['wall']:.2f} | "
              f"{n / r['wall']:.1f} | {t_read['current'] / r['wall']:.3f} (CPU {c_read / r['cpu']:.3f}) | "
              f"{r['cpu'] / n * 1e3:.2f} | {r['cpu'] / r['wall']:.2f} | | | |")
    print("\nratio to the floor (the floor's time / the registration's; issue #31 asks >= 0.25 in wall and CPU):")
    for name, r in results.items():
        print(f"  {name}: " + ", ".join(
            f"{what}: wall {floor[d]['wall'] / r['wall']:.3f}, CPU {floor[d]['cpu'] / r['cpu']:.3f}"
            for d, what in ((1, "one-decode floor"), (2, "two-decode floor"))))
    if args.pystackreg:
        t = time.perf_counter()
        e = errors(run_pystackreg(slices, centre), truth, box)
        dt = time.perf_counter() - t
        print(f"| pystackreg RIGID_BODY to previous (read + fit only, 1 thread) | {dt:.2f} | {n / dt:.1f} | "
              f"{t_read['current'] / dt:.3f} | | | {e['rms_crop']:.4f} | {e['max_centre']:.4f} | {e['rms_angle']:.5f} |")
    print("\nratio = read-only time with the same reader (current: io.read_slice; baseline: --baseline-io's, if given; "
          "median of the runs before, between and after: " + ", ".join(f"{k} {v:.2f} s" for k, v in t_read.items())
          + ") / registration time (CPU: the read-only run's median CPU time / the run's); goal (issue #19) >= 0.5 "
          "with an RMS error over the crop <= 0.02 px (fiducial)")
    _step_table({name: register_once(modules[r["tag"]], slices, args.workdir / f"out_steps_{name.split()[0]}_{r['tag']}",
                                     name.split()[0], 1, steps=True) for name, r in results.items()}, n)
    for k in [int(v) for v in args.check_threads.split(",") if v]:
        r = register_once(R, slices, args.workdir / f"out_fiducial_threads{k}", "fiducial", k)
        print(f"\nfiducial (current) with threads={k}: {r['wall']:.2f} s ({n / r['wall']:.1f} slices/s, CPU "
              f"{r['cpu'] / n * 1e3:.2f} ms/slice) vs threads={args.threads}: "
              + compare_outputs(r["out"], results["fiducial (current)"]["out"]))
    if "baseline" in modules:
        print()
        for method in methods:
            print(f"{method}: current vs baseline outputs: "
                  + compare_outputs(results[f"{method} (current)"]["out"], results[f"{method} (baseline)"]["out"]))


if __name__ == "__main__":
    main()
