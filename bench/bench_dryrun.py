"""Dry-run time of the workflow for many specimens (goal: 50 specimens x 300 slices <= 5 s).

    .venv/bin/python bench/bench_dryrun.py [--specimens 50] [--slices 300]

Makes a scratch folder with N specimen folders of tiny numbered BMPs (the dry run reads
only the first header and counts files), a sheet listing them, and times `snakemake -n`
beside a baseline `snakemake -n` on the 2-specimen demo sheet (same run).
"""

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from grindstack.io import write_image

REPO = Path(__file__).resolve().parents[1]


def dry_run(workdir: Path) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "--directory", str(workdir), "-n", "--quiet"],
        capture_output=True, text=True,
    )
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(r.stderr[-3000:])
    return dt


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--specimens", type=int, default=50)
    ap.add_argument("--slices", type=int, default=300)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = tmp / "baseline"
        shutil.copytree(REPO / "config", base / "config")
        big = tmp / "many"
        shutil.copytree(REPO / "config", big / "config")
        img = np.zeros((8, 8, 3), np.uint8)
        rows = ["specimen\traw_dir\tslice_spacing_um\tpixel_size_um"]
        for s in range(a.specimens):
            d = big / "photos" / f"sp{s:03d}"
            d.mkdir(parents=True)
            write_image(d / "slice_0001.bmp", img)
            src = (d / "slice_0001.bmp").read_bytes()
            for k in range(2, a.slices + 1):
                (d / f"slice_{k:04d}.bmp").write_bytes(src)
            rows.append(f"sp{s:03d}\tphotos/sp{s:03d}\t40\t25")
        (big / "config" / "specimens.tsv").write_text("\n".join(rows) + "\n")
        cfg = (big / "config" / "config.yaml").read_text()
        cfg = cfg[: cfg.index("\nassemblies:")] + "\nassemblies: {}\n" + cfg[cfg.index("\nrender:"):]
        (big / "config" / "config.yaml").write_text(cfg)
        t_base = dry_run(base)
        t_big = dry_run(big)
    print("| case | specimens | slices | dry-run s | ratio to baseline |")
    print("|---|---|---|---|---|")
    print(f"| demo sheet (baseline) | 2 | 40 | {t_base:.2f} | 1.00 |")
    print(f"| many specimens | {a.specimens} | {a.slices} | {t_big:.2f} | {t_big / t_base:.2f} |")
    print(f"goal <= 5 s: {'met' if t_big <= 5 else 'NOT met'}")


if __name__ == "__main__":
    main()
