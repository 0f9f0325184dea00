"""The two "done when" checks of issue #28 on a finished ``bench/bench_fidelity.py`` run (not a
test): read ``<out>/fidelity.json``, each specimen's exported ``whole.ply`` and its mesh stats
(``results/<specimen>/mesh/whole_stats.json``, whose ``islands.kept_by_rule`` is the list the
QC report shows: :func:`grindstack.qc.judged_pieces`), and print two Markdown tables.

(a) **What smoothing + decimation add** (bar: 0.1 px mean). The fair reference is the
``islands`` stage, marching cubes of the very pieces that are kept, before smoothing: raw
marching cubes holds the matrix speckle the island rules then remove (its mesh -> truth mean
is ~10 px), and its truth -> mesh side counts as covered the true surface that removed pieces
covered, so a difference against it measures the island rules, not the processing. Per
specimen: mesh -> truth of all kept pieces, truth -> mesh, and the body alone (the largest
piece's own mesh -> truth mean; also against ``largest_piece``, the largest marching-cubes piece
by itself), each after decimation and in the exported PLY, minus the same at ``islands``.

(b) **Kept pieces off the true surface** (bar: none farther than 3 px, unless the QC report
lists it as kept by a rule). Per specimen: the exported mesh's pieces and the largest median
distance to the truth of any of them; every "far" piece (median > 3 px) with its box, and
whether a ``kept_by_rule`` record's box (grown by two voxels) holds it; and the pieces kept by
the rule with their own distance to the truth (the exported piece inside the record's box).

    PYTHONPATH=src python bench/fidelity_checks.py --out /tmp/bench_fidelity
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from grindstack import mesh as M
from grindstack.meshio import read_mesh

BAR_PX = 0.1  # smoothing + decimation may add this much mean distance (px)
FAR_PX = 3.0  # a kept piece farther than this (median, px) from the truth is "far"
GROW_VOXELS = 2.0  # a record's box is grown by this many voxels when matching pieces to it


def _stage_means(figs: dict, stage: str) -> tuple[float, float, float]:
    r = figs[stage]
    return r["mesh_to_truth"]["mean_px"], r["truth_to_mesh"]["mean_px"], r["components"][0]["mean_px"]


def processing_rows(figures: dict) -> list[str]:
    """Table (a): per specimen and processed stage, the three means and their change from ``islands``."""
    rows = ["| specimen | stage | mesh→truth mean px (Δ) | truth→mesh mean px (Δ) | body mean px (Δ) "
            "| body Δ vs largest MC piece | ≤ 0.1 px |", "|---|---|---|---|---|---|---|"]
    for sp, figs in figures.items():
        if not figs or "islands" not in figs:
            continue
        base = _stage_means(figs, "islands")
        lp = figs["largest_piece"]["mesh_to_truth"]["mean_px"]
        rows.append(f"| {sp} | islands (reference) | {base[0]:.3f} | {base[1]:.3f} | {base[2]:.3f} | "
                    f"{base[2] - lp:+.3f} | |")
        for stage in ("smoothed", "decimated", "exported_ply"):
            m = _stage_means(figs, stage)
            d = [a - b for a, b in zip(m, base, strict=True)]
            ok = max(*d, m[2] - lp) <= BAR_PX
            rows.append(f"| {sp} | {stage} | {m[0]:.3f} ({d[0]:+.3f}) | {m[1]:.3f} ({d[1]:+.3f}) | "
                        f"{m[2]:.3f} ({d[2]:+.3f}) | {m[2] - lp:+.3f} | {'yes' if ok else '**no**'} |")
    return rows


def piece_boxes(verts: np.ndarray, faces: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(lo, hi)`` (mm) of each connected piece, in :func:`grindstack.mesh.connected_components`' order
    (the ``component`` ids of :func:`grindstack.fidelity.component_figures`)."""
    n, flab = M.connected_components(verts, faces)
    out = []
    for c in range(n):
        p = verts[np.unique(faces[flab == c])]
        out.append((p.min(axis=0), p.max(axis=0)))
    return out


def _inside(box, record: dict, grow_mm: float) -> bool:
    lo, hi = box
    rlo, rhi = np.asarray(record["bbox_mm"]["min"]) - grow_mm, np.asarray(record["bbox_mm"]["max"]) + grow_mm
    return bool(np.all(lo >= rlo) and np.all(hi <= rhi))


def _fmt_box(box) -> str:
    return f"{np.round(box[0], 2).tolist()} .. {np.round(box[1], 2).tolist()} mm"


def piece_row(out: Path, sp: str, figs: dict) -> str:
    """Table (b)'s row of one specimen (see the module docstring)."""
    stats = json.loads((out / f"results/{sp}/mesh/whole_stats.json").read_text())
    rules = stats["islands"].get("kept_by_rule", [])
    grow = GROW_VOXELS * max(stats["spacing_mm"].values())
    comps = figs["exported_ply"]["components"]
    boxes = piece_boxes(*read_mesh(out / f"results/{sp}/mesh/whole.ply"))
    far = []
    for c in comps:
        if c["median_px"] > FAR_PX:
            listed = any(_inside(boxes[c["component"]], r, grow) for r in rules)
            far.append(f"{c['faces']} faces at {_fmt_box(boxes[c['component']])}, median {c['median_px']:.1f} px, "
                       f"{'listed as kept by the rule' if listed else '**not listed**'}")
    ruled = []
    for r in rules:
        inside = [c for c in comps if _inside(boxes[c["component"]], r, grow)]
        med = max((c["median_px"] for c in inside), default=float("nan"))
        ruled.append(f"{r['volume_mm3']:.2g} mm³, {r.get('body_distance_px', float('nan')):.1f} px from the body, "
                     f"median {med:.2f} px from the truth")
    worst = max(c["median_px"] for c in comps)
    ok = all("not listed" not in f for f in far)
    return (f"| {sp} | {len(comps)} | {worst:.2f} | {'; '.join(far) or 'none'} | "
            f"{len(rules)}{': ' + '; '.join(ruled) if ruled else ''} | {'yes' if ok else '**no**'} |")


def piece_rows(out: Path, figures: dict) -> list[str]:
    """Table (b): one row per exported specimen mesh, then the merged pairs (pieces only)."""
    rows = ["| specimen | kept pieces (exported) | worst piece median px | far pieces (median > 3 px) "
            "| kept by the rule (qc.json) | holds |", "|---|---|---|---|---|---|"]
    for sp, figs in figures.items():
        if figs and "exported_ply" in figs:
            rows.append(piece_row(out, sp, figs))
        elif figs and "merged" in figs:
            comps = figs["merged"]["components"]
            far = [c for c in comps if c["far"]]
            rows.append(f"| {sp} | {len(comps)} | {max(c['median_px'] for c in comps):.2f} | "
                        f"{len(far) or 'none'} | (the halves') | {'yes' if not far else '**see halves**'} |")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_fidelity"))
    a = ap.parse_args(argv)
    figures = json.loads((a.out / "fidelity.json").read_text())
    text = "\n".join([*processing_rows(figures), "", *piece_rows(a.out, figures)]) + "\n"
    (a.out / "fidelity_checks.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
