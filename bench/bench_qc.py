"""What the plausibility gates cost: registration (method auto, with the gates), threshold and
mesh of a paper-scale run, against the same stages of a baseline revision without them, side
by side, alternating runs on the same machine.

    .venv/bin/python bench/bench_qc.py [--baseline b422f6e] [--slices 60] [--rounds 2]

The baseline's code is checked out into a temporary git worktree and imported from there
(``PYTHONPATH``) by the same interpreter; the data are the suite's cached simulated run
(``bench/cache/``, made by ``bench/suite.py`` or here on first use). Prints seconds per
stage and the ratio current / baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

CHILD = r"""
import json, sys, time
from pathlib import Path
from grindstack.io import discover_slices
from grindstack.register.specimen import register_specimen
from grindstack.volume import choose_threshold
try:
    from grindstack.volume.build import build_volume
except ImportError:  # a baseline revision before the volume package
    from grindstack.volume import build_volume
from grindstack.mesh import mesh_specimen
run, out, baseline = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3] == "1"
sl = discover_slices(run / "photos", order="ascending", allow_gaps=False)
if baseline:  # the baseline revision takes the register config as keywords
    kw = {"method": "fiducial"}
else:
    from grindstack.params import RegisterParams
    kw = {"params": RegisterParams(method="auto"), "specimen": "bench"}
t = {}
t0 = time.perf_counter()
register_specimen(sl, out / "slices", transforms_tsv=out / "t.tsv", crop_json=out / "crop.json",
                  drift_png=out / "drift.png", residual_png=out / "residual.png", threads=2, **kw)
t["register"] = time.perf_counter() - t0
names = sorted((out / "slices").glob("*.png"))
vkw = {"invert": True, "flatten_sigma_px": 25}
if baseline:  # the baseline revision takes the volume config as keywords
    build_volume(names, out / "v.tif", out / "v.nrrd", out / "v.json", pixel_size_um=40, slice_spacing_um=40, **vkw)
else:
    from grindstack.params import VolumeParams
    build_volume(names, out / "v.tif", out / "v.nrrd", out / "v.json", VolumeParams(**vkw), pixel_size_um=40,
                 slice_spacing_um=40)
t0 = time.perf_counter()
choose_threshold(out / "v.tif", out / "thr.json", out / "h.png", out / "c.png")
t["threshold"] = time.perf_counter() - t0
t0 = time.perf_counter()
if baseline:  # the baseline revision takes the mesh config as keywords
    mkw = {"min_island_fraction": 0.002}
else:
    from grindstack.params import MeshParams
    mkw = {"params": MeshParams(min_island_fraction=0.002, min_island_voxels=64, min_island_mm3=0),
           "removed_ply": out / "removed.ply"}
mesh_specimen(out / "v.tif", out / "thr.json", out_ply=out / "m.ply", out_stl=out / "m.stl", out_obj=out / "m.obj",
              out_glb=out / "m.glb", stats_json=out / "s.json", **mkw)
t["mesh"] = time.perf_counter() - t0
print("RESULT " + json.dumps(t))
"""


def run_child(src: Path, run: Path, baseline: bool) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_qc_") as out:
        env = {**os.environ, "PYTHONPATH": str(src), "MPLBACKEND": "Agg"}
        r = subprocess.run([sys.executable, "-c", CHILD, str(run), out, "1" if baseline else "0"],
                           capture_output=True, text=True, env=env)
        if r.returncode != 0:
            raise SystemExit(r.stderr[-3000:])
        line = next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT "))
        return json.loads(line[7:])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default="b422f6e", help="git revision without the gates")
    ap.add_argument("--slices", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args(argv)
    from suite import simulated  # the suite's cached paper-scale runs

    run = simulated(a.slices, "none", 2026) / "whole"
    wt = Path(tempfile.mkdtemp(prefix="bench_qc_base_"))
    shutil.rmtree(wt)
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "-q", "--detach", str(wt), a.baseline], check=True)
    try:
        res = {"current": [], "baseline": []}
        for _ in range(a.rounds):
            res["baseline"].append(run_child(wt / "src", run, True))
            res["current"].append(run_child(REPO / "src", run, False))
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(wt)], check=False)
    print(f"{a.slices} slices of 1000x800 colour BMP, {a.rounds} alternating rounds, best of each "
          f"(load average now {os.getloadavg()[0]:.2f})")
    print("| stage | baseline s | with gates s | ratio |\n|---|---|---|---|")
    tot_b = tot_c = 0.0
    for stage in ("register", "threshold", "mesh"):
        b = min(r[stage] for r in res["baseline"])
        c = min(r[stage] for r in res["current"])
        tot_b, tot_c = tot_b + b, tot_c + c
        print(f"| {stage} | {b:.2f} | {c:.2f} | {c / b:.3f} |")
    print(f"| all three | {tot_b:.2f} | {tot_c:.2f} | {tot_c / tot_b:.3f} |")


if __name__ == "__main__":
    t = time.perf_counter()
    main()
    print(f"({time.perf_counter() - t:.0f} s)")
