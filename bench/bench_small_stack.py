"""A small stack registered through the workflow, old code and new side by side (issue #31 item 4).

    .venv/bin/python bench/bench_small_stack.py --old /tmp/old --work /tmp/smallstack --rounds 2 [--pystackreg]

One simulated grinding run (``grindstack.simulate.simulate_run``, seed 7, ``split="none"``,
60 photos of 640×512, 12 µm pixels, 30 µm spacing; generated once under ``--work``) is
registered by ``snakemake --cores 2 results/s/registered/crop.json`` in a fresh workflow folder
per run, for the old checkout (``--old``: a ``git archive`` of the old commit, with the compiled
warp kernel copied into its ``src/grindstack``) and for this one, interleaved A B A B. A stack
this small registers in one job (``register_single``: below ``scale.one_job_mpx``). Recorded per
run: the jobs, the sum of their benchmark files' ``s`` (the job time the issue counts) and
``cpu_time``, and the run's wall seconds; then the registered products of the last old and new
runs are compared byte for byte (every file under ``results/s/registered``; the provenance
record, which names the code's digest, is listed apart).

``--pystackreg`` times pystackreg (``bench_register.run_pystackreg``, each slice to the previous)
on the same photos in this process, CPU and wall, twice: read + fit + warp of the colour photo
(the baseline issue #31 names: "pystackreg does read + fit + warp of the same 60 slices"), and
read + fit alone (the stricter one, which the earlier rounds used). Neither writes anything; the
job also writes the registered PNGs and draws the QC plots.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_scale import benchmark_rows  # noqa: E402  (the benchmark files, as the scale benchmark reads them)

REPO = Path(__file__).resolve().parents[1]
LINKED = ("Snakefile", "workflow", "profiles", "src")
SPECIMEN = "s"
TARGET = f"results/{SPECIMEN}/registered/crop.json"


def photos(work: Path, n: int, width: int, height: int) -> Path:
    """The photos of the simulated run (made on first use)."""
    from grindstack.simulate import simulate_run

    root = work / f"sim_{n}_{width}x{height}_seed7"
    if not (root / "simulation.json").is_file():
        shutil.rmtree(root, ignore_errors=True)
        simulate_run(root, seed=7, n_slices=n, height=height, width=width, pixel_size_um=12.0,
                     slice_spacing_um=30.0, split="none", image_format="bmp")
    return root / "whole" / "photos"


def workflow_dir(wd: Path, repo: Path, raw: Path) -> None:
    """A fresh workflow folder running ``repo``'s code on ``raw``."""
    shutil.rmtree(wd, ignore_errors=True)
    (wd / "config").mkdir(parents=True)
    for name in LINKED:
        (wd / name).symlink_to(repo / name)
    cfg = yaml.safe_load((repo / "config" / "config.yaml").read_text())
    cfg["assemblies"], cfg["dissections"] = {}, {}
    (wd / "config" / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    (wd / "config" / "specimens.tsv").write_text(
        "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\tdescription\n"
        f"{SPECIMEN}\t{raw}\t30\t12\tsmall stack benchmark\n")


def run_once(wd: Path, repo: Path, raw: Path) -> dict:
    """Register the stack in a fresh ``wd`` with ``repo``'s code: jobs, job seconds and CPU, wall."""
    workflow_dir(wd, repo, raw)
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(repo / "src"))
    t0 = time.perf_counter()
    with open(wd / "snakemake.log", "w") as fh:
        r = subprocess.run([sys.executable, "-m", "snakemake", "--cores", "2", TARGET], cwd=wd, env=env,
                           stdout=fh, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    if r.returncode:
        raise SystemExit(f"snakemake failed in {wd}, see {wd / 'snakemake.log'}")
    rows = benchmark_rows(wd)
    return {"jobs": sorted(x["rule"] for x in rows), "s": sum(x["s"] for x in rows),
            "cpu": sum(x["cpu_time"] for x in rows), "wall": wall}


def compare(a: Path, b: Path) -> tuple[int, list[str]]:
    """Files compared, and those that differ or are missing on one side (relative paths)."""
    names = sorted({p.relative_to(a) for p in a.rglob("*") if p.is_file()} |
                   {p.relative_to(b) for p in b.rglob("*") if p.is_file()})
    differ = [str(n) for n in names if not ((a / n).is_file() and (b / n).is_file()
                                            and filecmp.cmp(a / n, b / n, shallow=False))]
    return len(names), differ


def pystackreg_run(raw: Path, warp: bool = False) -> dict:
    """pystackreg's read + fit (+ warp) of the photos (``bench_register.run_pystackreg``), CPU and wall."""
    from bench_register import run_pystackreg

    from grindstack.io import discover_slices, read_slice
    from grindstack.params import DiscoveryParams

    slices = discover_slices(raw, order=DiscoveryParams.order, allow_gaps=DiscoveryParams.allow_gaps)
    h, w = read_slice(slices[0]).shape[:2]
    centre = (w / 2, h / 2)  # the fit's rotation centre only (the rate is what is compared)
    c0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    run_pystackreg(slices, centre, warp=warp)
    c1 = resource.getrusage(resource.RUSAGE_SELF)
    return {"cpu": c1.ru_utime - c0.ru_utime + c1.ru_stime - c0.ru_stime, "wall": time.perf_counter() - t0,
            "n": len(slices)}


def report_pystackreg(raw: Path, job_s: float | None) -> None:
    """pystackreg's two runs, and (given the new code's median job seconds) how many times
    faster the job is than each."""
    for warp, what in ((True, "read + fit + warp (3 channels)"), (False, "read + fit")):
        p = pystackreg_run(raw, warp=warp)
        ratio = f"; the job is {p['wall'] / job_s:.1f}x faster (10x: <= {p['wall'] / 10:.2f} s)" if job_s else ""
        print(f"pystackreg {what} of {p['n']} slices: CPU {p['cpu']:.2f} s, wall {p['wall']:.1f} s{ratio}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old", type=Path, required=True, help="the old commit's checkout (git archive)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/smallstack"))
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--slices", type=int, default=60)
    ap.add_argument("--size", default="640x512", help="photo WIDTHxHEIGHT")
    ap.add_argument("--pystackreg", action="store_true")
    ap.add_argument("--pystackreg-only", action="store_true", help="only the pystackreg run")
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.size.split("x"))
    raw = photos(a.work, a.slices, w, h).resolve()
    if a.pystackreg_only:
        report_pystackreg(raw, None)
        return
    runs = {"old": [], "new": []}
    for rnd in range(a.rounds):
        for which in (("old", "new") if rnd % 2 == 0 else ("new", "old")):
            res = run_once(a.work / which, a.old.resolve() if which == "old" else REPO, raw)
            runs[which].append(res)
            print(f"round {rnd} {which}: {len(res['jobs'])} jobs {res['jobs']}, job s {res['s']:.2f}, "
                  f"job CPU s {res['cpu']:.2f}, wall s {res['wall']:.1f}, load {os.getloadavg()[0]:.1f}", flush=True)
    print("| code | jobs | job seconds (benchmark files), each run | median | job CPU s, each run | median | wall s |")
    print("|---|---:|---|---:|---|---:|---|")
    for which, rs in runs.items():
        print(f"| {which} | {len(rs[0]['jobs'])} | {' / '.join(f'{r['s']:.2f}' for r in rs)} | "
              f"{statistics.median(r['s'] for r in rs):.2f} | {' / '.join(f'{r['cpu']:.2f}' for r in rs)} | "
              f"{statistics.median(r['cpu'] for r in rs):.2f} | {' / '.join(f'{r['wall']:.1f}' for r in rs)} |")
    reg = Path("results") / SPECIMEN / "registered"
    n, differ = compare(a.work / "old" / reg, a.work / "new" / reg)
    prov = [d for d in differ if "provenance" in d]
    print(f"registered products compared: {n} files; differ: {[d for d in differ if d not in prov] or 'none'}"
          f"; provenance records that differ (the code digest): {prov or 'none'}")
    if a.pystackreg:
        report_pystackreg(raw, statistics.median(r["s"] for r in runs["new"]))


if __name__ == "__main__":
    main()
