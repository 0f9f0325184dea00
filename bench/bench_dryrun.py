"""Dry-run time of the workflow for many specimens (goal, #31 item 5: 50 specimens x 600 slices <= 5 s).

    .venv/bin/python bench/bench_dryrun.py [--specimens 50] [--slices 600] [--repeat 1]

Makes a scratch folder with N specimen folders of numbered PNGs (the dry run reads only the
first photo's header, ``--first-photo`` in size, and counts files; the others are 8x8), a
sheet listing them, and times `snakemake -n` (wall and CPU) beside a baseline `snakemake -n`
on the 2-specimen demo sheet (same run; with ``--repeat``, interleaved, the best of each). Prints the job count of each and the jobs per rule of the
many-specimen run (Snakemake's job table: what a cluster would be given).
"""

import argparse
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from grindstack.io import write_image

REPO = Path(__file__).resolve().parents[1]


def dry_run(workdir: Path) -> tuple[float, float, dict[str, int]]:
    """Wall and CPU seconds of ``snakemake -n --quiet rules`` in ``workdir`` and its job table
    ``{rule: jobs}``."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "--directory", str(workdir), "-n", "--quiet",
         "rules"],
        capture_output=True, text=True,
    )
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime
    if r.returncode != 0:
        raise SystemExit(r.stderr[-3000:])
    jobs = {}
    for line in (r.stdout + r.stderr).splitlines():
        m = re.match(r"^(\w+)\s+(\d+)$", line.strip())
        if m and m.group(1) != "total":
            jobs[m.group(1)] = int(m.group(2))
    return dt, cpu, jobs


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--specimens", type=int, default=50)
    ap.add_argument("--slices", type=int, default=600)
    ap.add_argument("--first-photo", default="8x8", metavar="WxH",
                    help="size of each specimen's first photo, the one the dry run reads (3000x2400: the "
                         "paper-scale stacks, registered in five phases of slab jobs; 8x8: one job each)")
    ap.add_argument("--repeat", type=int, default=1, help="dry runs of each, interleaved (the best counts)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = tmp / "baseline"
        shutil.copytree(REPO / "config", base / "config")
        big = tmp / "many"
        shutil.copytree(REPO / "config", big / "config")
        w, h = (int(v) for v in a.first_photo.split("x"))
        first = tmp / "first.png"  # the one header the dry run reads: the specimen's photo size
        write_image(first, np.zeros((h, w, 3), np.uint8))
        write_image(tmp / "rest.png", np.zeros((8, 8, 3), np.uint8))
        src = (tmp / "rest.png").read_bytes()
        rows = ["specimen\traw_dir\tslice_spacing_um\tpixel_size_um"]
        for s in range(a.specimens):
            d = big / "photos" / f"sp{s:03d}"
            d.mkdir(parents=True)
            shutil.copyfile(first, d / "slice_0001.png")
            for k in range(2, a.slices + 1):
                (d / f"slice_{k:04d}.png").write_bytes(src)
            rows.append(f"sp{s:03d}\tphotos/sp{s:03d}\t40\t25")
        (big / "config" / "specimens.tsv").write_text("\n".join(rows) + "\n")
        cfg = (big / "config" / "config.yaml").read_text()
        cfg = cfg[: cfg.index("\nassemblies:")] + "\nassemblies: {}\n" + cfg[cfg.index("\nrender:"):]
        (big / "config" / "config.yaml").write_text(cfg)
        runs = [(dry_run(base), dry_run(big)) for _ in range(max(1, a.repeat))]
    t_base, t_big = min(b[0] for b, _ in runs), min(m[0] for _, m in runs)
    c_base, c_big = min(b[1] for b, _ in runs), min(m[1] for _, m in runs)
    jobs_base, jobs_big = runs[0][0][2], runs[0][1][2]
    print(f"load average {os.getloadavg()[0]:.1f} (2 cores: wall is noisy, CPU less so)")
    print("| case | specimens | slices | jobs | dry-run s | CPU s | ratio to baseline |")
    print("|---|---|---|---|---|---|---|")
    print(f"| demo sheet (baseline) | 2 | 40 | {sum(jobs_base.values())} | {t_base:.2f} | {c_base:.2f} | 1.00 |")
    print(f"| many specimens | {a.specimens} | {a.slices} | {sum(jobs_big.values())} | {t_big:.2f} | {c_big:.2f} "
          f"| {t_big / t_base:.2f} |")
    print("jobs per rule (many specimens): " + ", ".join(f"{k} {v}" for k, v in sorted(jobs_big.items())))
    print(f"goal <= 5 s: {'met' if t_big <= 5 else 'NOT met'}")


if __name__ == "__main__":
    main()
