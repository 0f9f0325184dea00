"""Benchmark of mesh fidelity (issue #28; not a test): every simulator scenario with a
fossil truth through the real workflow with the shipped defaults, each mesh stage measured
against the simulator's own true surface, both ways, in in-plane pixels.

One scratch workflow (``--out``, default ``/tmp/bench_fidelity``) with the shipped
``config/config.yaml`` (only its ``simulate``, ``assemblies`` and ``dissections`` entries
replaced) simulates each case (``simulate_run`` through the workflow's own ``simulate``
rule), registers, builds the volume, thresholds and meshes it (``--cores``, default 2), and
assembles the split pair. Then, per specimen, :func:`grindstack.fidelity.specimen_stages`
re-runs the mesh stages on the workflow's volume at its threshold with the shipped ``mesh``
settings -- marching cubes, its largest piece alone (the reference), island removal,
smoothing, decimation -- and the exported ``whole.ply`` and ``whole.glb`` are read back;
each is compared (:func:`grindstack.fidelity.compare_surfaces`) with the run's true surface
(:func:`grindstack.simulate.truth.truth_surface_mm`, the phantom's signed distance sampled on
``--z-oversample`` planes per slice, in the registered, cropped frame). The pair's merged
model is compared with the whole, unsplit fossil (:func:`grindstack.simulate.truth.unsplit_truth_surface_mm`).

Cases: demo, tube, filled, uneven and spines as single runs, spines as a part/counterpart
pair (``spines_pair``). ``blockface`` is left out: its shipped defaults stop at the
threshold gate (no mesh; see tests/test_qc.py), and the project has no atlas scenario.

Writes ``<out>/fidelity.json`` (every figure, the kept pieces with their distances) and
``<out>/fidelity_results.md`` (one table per case, as pasted into bench/results.md).

    PYTHONPATH=src python bench/bench_fidelity.py [--n 60 --width 640 --height 512 --px 12 --dz 30]
        [--cases demo spines spines_pair] [--out /tmp/bench_fidelity] [--cores 2] [--reuse]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from grindstack import fidelity as F
from grindstack.meshio import read_mesh
from grindstack.params import MeshParams
from grindstack.simulate.truth import load_truth, truth_surface_mm, unsplit_truth_surface_mm

REPO = Path(__file__).resolve().parents[1]
CASES = {  # name: (scenario, split)
    "demo": ("demo", "none"), "tube": ("tube", "none"), "filled": ("filled", "none"),
    "uneven": ("uneven", "none"), "spines": ("spines", "none"), "spines_pair": ("spines", "pair"),
}


def _sim(a, scenario: str, split: str) -> dict:
    return {"seed": a.seed, "n_slices": a.n, "height": a.height, "width": a.width, "pixel_size_um": a.px,
            "slice_spacing_um": a.dz, "split": split, "image_format": "png", "scenario": scenario}


def _specimens(cases: list[str]) -> list[tuple[str, str, str]]:
    """``(specimen, case, run)`` of every meshed run."""
    out = []
    for c in cases:
        runs = ("part", "counterpart") if CASES[c][1] == "pair" else ("whole",)
        out += [(c if r == "whole" else f"{c}_{r}", c, r) for r in runs]
    return out


def write_workflow(a, cases: list[str]) -> list[str]:
    """The scratch config and sheet under ``a.out``; returns the targets."""
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    cfg.update(simulate={c: _sim(a, *CASES[c]) for c in cases}, assemblies={}, dissections={})
    targets = []
    for c in cases:
        if CASES[c][1] == "pair":
            cfg["assemblies"][c] = {"parts": [{"part": f"{c}_part"}, {"part": f"{c}_counterpart", "placement": "auto"}],
                                    "gap_mm": 0.0, "icp_refine": True}
            targets.append(f"results/assemblies/{c}/merged.ply")
    (a.out / "config").mkdir(parents=True, exist_ok=True)
    (a.out / "config" / "config.yaml").write_text(yaml.safe_dump(cfg))
    lines = ["specimen\traw_dir\tslice_spacing_um\tpixel_size_um"]
    for sp, c, run in _specimens(cases):
        lines.append(f"{sp}\tresults/simulated/{c}/{run}/photos\t{a.dz:g}\t{a.px:g}")
        targets.append(f"results/{sp}/mesh/whole_stats.json")
    (a.out / "config" / "specimens.tsv").write_text("\n".join(lines) + "\n")
    return targets


def run_workflow(a, targets: list[str]) -> float:
    t = time.time()
    cmd = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "--directory", str(a.out),
           "--cores", str(a.cores), "--keep-going", *targets]
    r = subprocess.run(cmd, capture_output=True, text=True)
    (a.out / "snakemake.log").write_text(r.stdout + r.stderr)
    if r.returncode:
        print(f"workflow failed for some targets (rc {r.returncode}); see {a.out / 'snakemake.log'}", file=sys.stderr)
    return time.time() - t


def _crop(a, sp: str) -> tuple[int, int, int, int]:
    c = json.loads((a.out / f"results/{sp}/registered/crop.json").read_text())
    return c["x0"], c["y0"], c["x1"], c["y1"]


def measure_specimen(a, sp: str, case: str, run: str, params: MeshParams) -> dict | None:
    """Every stage of one specimen's mesh against its run's truth (None: no mesh)."""
    res = a.out / "results" / sp
    if not (res / "mesh" / "whole.ply").exists():
        return None
    run_dir = a.out / f"results/simulated/{case}/{run}"
    px = load_truth(run_dir)["pixel_size_um"] / 1000.0
    tv, tf = truth_surface_mm(run_dir, _crop(a, sp), z_oversample=a.z_oversample)
    stages = F.specimen_stages(res / "volume" / "whole.ome.zarr", res / "threshold" / "threshold.json",
                               res / "volume" / "whole.json", params)
    stages["exported_ply"] = read_mesh(res / "mesh" / "whole.ply")
    glb = read_mesh(res / "mesh" / "whole.glb")
    figs = F.measure_stages(stages, tv, tf, px)
    ply = stages["exported_ply"]
    same = glb[1].shape == ply[1].shape and np.array_equal(glb[1], ply[1]) and np.allclose(glb[0], ply[0], atol=1e-6)
    # the GLB read back: measured only where it differs from the PLY (float32 vertices, same faces)
    figs["exported_glb (= PLY)" if same else "exported_glb"] = figs["exported_ply"] if same else \
        F.compare_surfaces(*glb, tv, tf, px)
    return figs


def measure_merged(a, case: str) -> dict | None:
    ply = a.out / f"results/assemblies/{case}/merged.ply"
    if not ply.exists():
        return None
    px = a.px / 1000.0
    tv, tf = unsplit_truth_surface_mm(a.out / f"results/simulated/{case}", _crop(a, f"{case}_part"),
                                      z_oversample=a.z_oversample)
    return {"merged": F.compare_surfaces(*read_mesh(ply), tv, tf, px)}


def _far_pieces(figs: dict) -> str:
    rows = [c for c in figs.get("exported_ply", figs.get("merged", {})).get("components", []) if c["far"]]
    return "; ".join(f"{c['faces']} faces, {c['area_mm2']:.4f} mm², median {c['median_px']:.1f} px" for c in rows)


def report(a, figures: dict, wall_s: float) -> str:
    head = (f"{a.n} slices of {a.width}×{a.height} px, {a.px:g} µm pixels, {a.dz:g} µm slices, seed {a.seed}; "
            f"truth sampled on {a.z_oversample} planes per slice; workflow {wall_s:.0f} s on {a.cores} cores\n\n")
    parts = [head]
    for name, figs in figures.items():
        if figs is None:
            parts.append(f"**{name}**: no mesh (the workflow stopped; see snakemake.log)\n\n")
            continue
        parts.append(F.stage_table(figs, name))
        far = _far_pieces(figs)
        parts.append(f"\nfar pieces (exported): {far}\n\n" if far else "\n")
    return "".join(parts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_fidelity"))
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=512)
    ap.add_argument("--px", type=float, default=12.0)
    ap.add_argument("--dz", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--z-oversample", type=int, default=3)
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--reuse", action="store_true", help="measure the outputs already in --out")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    targets = write_workflow(a, a.cases)
    wall = 0.0 if a.reuse else run_workflow(a, targets)
    params = MeshParams.from_dict(yaml.safe_load((a.out / "config" / "config.yaml").read_text())["mesh"])
    figures = {}
    for sp, case, run in _specimens(a.cases):
        t = time.time()
        figures[sp] = measure_specimen(a, sp, case, run, params)
        print(f"measured {sp} in {time.time() - t:.0f} s", file=sys.stderr, flush=True)
    for c in a.cases:
        if CASES[c][1] == "pair":
            figures[f"{c} (merged)"] = measure_merged(a, c)
    (a.out / "fidelity.json").write_text(json.dumps(figures, indent=1))
    text = report(a, figures, wall)
    (a.out / "fidelity_results.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
