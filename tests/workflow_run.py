"""Running the Snakemake workflow from tests: `smk` (one snakemake call in a work folder),
`test_config` (the small `.test` configuration copied into a folder) and `copy_run` (a
finished run copied whole, for a test that changes it)."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = [sys.executable, "-m", "snakemake"]


def smk(workdir, *args, check=True):
    """``snakemake -s Snakefile --directory workdir *args``; with ``check`` an error shows its output."""
    cmd = [*SNAKEMAKE, "-s", str(REPO / "Snakefile"), "--directory", str(workdir), *args]
    env = dict(os.environ, MPLBACKEND="Agg")
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=workdir)
    if check and r.returncode != 0:
        raise AssertionError(f"snakemake {' '.join(args)} failed:\n{r.stdout[-4000:]}\n{r.stderr[-6000:]}")
    return r


def test_config(dst: Path) -> Path:
    """``dst`` with the `.test` configuration in ``dst/config``."""
    shutil.copytree(REPO / ".test" / "config", dst / "config")
    return dst


test_config.__test__ = False  # a helper, not a test


def copy_run(run: Path, dst: Path) -> Path:
    """A finished run (config, results, retouch and Snakemake's records) copied to ``dst``
    with its files' times, so that Snakemake sees it as complete there too (a clone at
    another path does not rerun: tests/test_layers.py)."""
    shutil.copytree(run, dst, symlinks=True)
    return dst
