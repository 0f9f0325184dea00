"""Scenario "artefacts" (issue #27): threshold-only against segment.method trained from strokes
on 3 slices, scored like ``bench/bench_artefacts.py`` (photos brought back to the ideal frame
with the simulator's own jitter; mesh of the volume at its threshold against the true surface,
both the bare marching-cubes surface and the mesh of the workflow's mesh pipeline: islands,
grain screen, smoothing, decimation with the defaults).

Strokes are painted from the truth as a careful user would (README "Fossil from matrix": paint
where it matters): green traced along the middle of the fossil (its skeleton: the thin shell
and spines too) and inside its thick parts, red hugging its outline 2-3 px outside it, red on
the grains and ghosts, a line of red along the outer edge of the reduction halo (where its
bleaching has faded out: normalised radius 1.25-1.4 of the truth's halo) and dabs on the rest
of the matrix, from 5 px outside the outline on (before 2026-12-24 "seed 13": from 15 px; the
band between was never painted, and the halo's edge in it became fossil).

    PYTHONPATH=src python bench/bench_segment.py [--width 240 --height 200 --slices 40 --seed 7 --kind rf --trees 18]
        [--old REV]

``--old REV`` also scores the segmentation code of git revision REV (its ``segment.py``) on
the same photos and strokes. ``--speed`` instead times train + predict (:func:`timed`) of a
1000x800 artefact stack (10 slices, strokes on 3) for the revision's code and this tree's, A B
A B, prints the ratio, and measures the peak memory (VmHWM) of a predict job and a train job at
3000x2400 px in fresh processes (:func:`job_memory`):

    PYTHONPATH=src python bench/bench_segment.py --speed [--old 6577b0d --rounds 2]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np
from scipy import ndimage
from skimage.morphology import skeletonize

sys.path.insert(0, str(Path(__file__).resolve().parent))

import joblib  # noqa: E402
from bench_artefacts import ideal_volume, surface_scores  # noqa: E402

import grindstack.segment as new_segment  # noqa: E402
from grindstack.geometry import warp_matrix_for_output  # noqa: E402
from grindstack.io import read_image  # noqa: E402
from grindstack.mesh import mesh_volume, point_surface_distances  # noqa: E402
from grindstack.simulate import simulate_run  # noqa: E402
from grindstack.simulate.artefacts import artefact_masks  # noqa: E402
from grindstack.simulate.runs import _halo_rho  # noqa: E402
from grindstack.simulate.truth import load_truth, truth_surface_mm  # noqa: E402
from grindstack.volume.threshold import auto_threshold  # noqa: E402


def ideal_photos(run_dir: Path) -> list[np.ndarray]:
    """The colour photos of a run in its ideal frame (uint8), un-jittered by the truth."""
    truth = load_truth(run_dir)
    out = []
    for k, name in enumerate(truth["files"]):
        m = warp_matrix_for_output(truth["jitters"][k].inverse())
        rc = np.array([[m[1, 1], m[1, 0]], [m[0, 1], m[0, 0]]])
        img = read_image(run_dir / "photos" / name)
        chans = [ndimage.affine_transform(img[..., c].astype(np.float32), rc, [m[1, 2], m[0, 2]], order=1,
                                          mode="nearest") for c in range(img.shape[2])]
        out.append(np.clip(np.stack(chans, axis=-1), 0, 255).astype(np.uint8))
    return out


#: the dabs on the matrix start this many px outside the fossil's outline (the ring reaches 3)
FAR_FROM_PX = 5
#: the line along the halo's outer edge: its normalised radius (the bleaching fades out at 1.3)
HALO_EDGE_RHO = (1.25, 1.4)


def strokes(fossil: np.ndarray, junk: np.ndarray, edge: np.ndarray | None = None) -> np.ndarray:
    """Labels (0 matrix, 1 fossil, -1 none) of one slice, painted from the truth: green on the
    fossil's skeleton and its inside a px in, red on the ring 2-3 px outside its outline, over
    the grains and ghosts (``junk``), along the halo's outer edge (``edge``, the matrix more
    than 1 px from the fossil) and in a grid of short strokes on the matrix from
    :data:`FAR_FROM_PX` out."""
    h, w = fossil.shape
    rows = (np.arange(h)[:, None] % 6) < 3
    green = skeletonize(fossil) | ndimage.binary_erosion(fossil, iterations=1)
    ring = ndimage.binary_dilation(fossil, iterations=3) & ~ndimage.binary_dilation(fossil, iterations=1)
    far = ~ndimage.binary_dilation(fossil, iterations=FAR_FROM_PX) & rows & ((np.arange(w)[None, :] % 8) < 4)
    if edge is not None:
        far |= edge & ~ndimage.binary_dilation(fossil, iterations=1)
    red = (ring | ndimage.binary_dilation(junk) | far) & ~fossil
    lab = np.full((h, w), -1, np.int8)
    lab[red] = 0
    lab[green] = 1
    return lab


def stroked_slices(fossil: np.ndarray, grain: np.ndarray) -> list[int]:
    """The 3 slices a careful user strokes: spread over the fossil (1/6, 1/2, 5/6 of the slices
    that hold it), the one nearest a slice that shows a grain moved onto it when none does
    (README: paint on grains)."""
    zs = np.nonzero(fossil.any(axis=(1, 2)))[0]
    stroked = [int(zs[len(zs) // 6]), int(zs[len(zs) // 2]), int(zs[(5 * len(zs)) // 6])]
    with_grain = np.nonzero(grain.any(axis=(1, 2)))[0]
    if len(with_grain) and not any(grain[k].any() for k in stroked):
        j, k = min(((j, int(k)) for j in range(3) for k in with_grain), key=lambda t: abs(stroked[t[0]] - t[1]))
        stroked[j] = k
    return sorted(stroked)


def workflow_scores(vol: np.ndarray, threshold: float, run_dir: Path) -> dict:
    """As :func:`bench_artefacts.surface_scores`, for the mesh the workflow's mesh pipeline
    makes of ``vol`` (``mesh_volume`` with the defaults: islands, grain screen, smoothing,
    decimation) against the true surface (point to triangle distances, px)."""
    truth = load_truth(run_dir)
    px, dz = float(truth["pixel_size_um"]), float(truth["slice_spacing_um"])
    v, f, _ = mesh_volume(vol, float(threshold), (dz, px, px))
    tv, tf = truth_surface_mm(run_dir)
    d_tm = point_surface_distances(tv, v, f) / (px / 1000.0)
    d_mt = point_surface_distances(v, tv, tf) / (px / 1000.0)
    return {"truth_to_mesh_px": float(d_tm.mean()), "mesh_to_truth_px": float(d_mt.mean()),
            "truth_lost_3px": float((d_tm > 3).mean()), "mesh_extra_3px": float((d_mt > 3).mean())}


def old_module(rev: str) -> types.ModuleType:
    """``grindstack/segment.py`` as it was at git revision ``rev`` (or the file ``rev``),
    loaded as a module of its own."""
    path = Path(rev)
    if not path.is_file():
        root = Path(__file__).resolve().parents[1]
        shown = subprocess.run(["git", "show", f"{rev}:src/grindstack/segment.py"], cwd=root,
                               capture_output=True, text=True)
        if shown.returncode:
            raise SystemExit(f"--old {rev}: that revision has no src/grindstack/segment.py (from 2026-12-24 the "
                             "segmentation is the package grindstack/segment/): check the revision out in a "
                             "worktree of its own (git worktree add) and run its bench_segment.py there")
        text = shown.stdout
        path = Path(tempfile.mkdtemp()) / f"segment_{rev}.py"
        path.write_text(text)
    spec = importlib.util.spec_from_file_location(f"segment_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def halo_edge(run: Path, k: int, shape: tuple[int, int]) -> np.ndarray | None:
    """The band along the outer edge of the run's reduction halo on slice ``k`` (normalised
    radius :data:`HALO_EDGE_RHO` of the truth's halo ellipsoid), or None without a halo."""
    halo = json.loads((run / "truth" / "truth.json").read_text(encoding="utf-8")).get("halo")
    if not halo:
        return None
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    rho = _halo_rho(halo, xs, ys, k)
    return (rho > HALO_EDGE_RHO[0]) & (rho < HALO_EDGE_RHO[1])


def stroked(run: Path) -> dict[int, np.ndarray]:
    """Strokes (:func:`strokes`) on the 3 slices of :func:`stroked_slices`."""
    fossil = np.load(run / "truth" / "fossil.npz")["fossil"]
    art = artefact_masks(run)
    picks = stroked_slices(fossil, art["grain"])
    return {k: strokes(fossil[k], art["grain"][k] | art["ghost"][k], halo_edge(run, k, fossil.shape[1:]))
            for k in picks}


def timed(seg, photos: list[np.ndarray], labels: dict, *, kind: str | None = None, threads: int = 2,
          trees: int | None = None) -> dict:
    """Train (features of the stroked slices and their neighbours, samples, forest of ``trees``
    trees or the schema's default, of ``kind`` or the module's default, leave-one-slice-out) and predict every slice with the module
    ``seg``; process CPU and wall seconds of each part, the planes (0..255, strokes not forced)
    and the LOSO accuracy."""
    n = len(photos)
    c0, w0 = time.process_time(), time.time()
    cache = {}

    def feats(i):
        if i not in cache:
            cache[i] = seg.slice_features(photos[i], threads=threads)
        return cache[i]
    X, y, s = seg.training_samples(labels, feats, n, samples_per_class=20000, seed=0)
    cs = time.process_time()
    forest = {"kind": kind} if kind else {}
    model = seg.train_classifier(X, y, seed=0, threads=threads, **forest, **({"trees": trees} if trees else {}))
    cf = time.process_time()
    loso = seg.leave_one_slice_out(X, y, s, seed=0, threads=threads, **forest)
    cache.clear()
    c1, w1 = time.process_time(), time.time()
    planes = seg.ProbabilityPlanes(photos.__getitem__, n, model, threads=threads)
    probs = [planes(k) for k in range(n)]
    c2, w2 = time.process_time(), time.time()
    print(f"  {seg.__name__}: samples (features of the stroked slices ±2) {cs - c0:.1f}, forest {cf - cs:.1f}, "
          f"LOSO {c1 - cf:.1f}, predict {c2 - c1:.1f} CPU s", flush=True)
    return {"train_cpu": c1 - c0, "train_wall": w1 - w0, "predict_cpu": c2 - c1, "predict_wall": w2 - w1,
            "probs": probs, "loso": loso["per_class"], "model": model}


def score(name: str, r: dict, labels: dict, inside: np.ndarray, run: Path, size: str) -> None:
    """Print the cost and the surface scores of a :func:`timed` result (strokes forced)."""
    prob = []
    for k, p in enumerate(r["probs"]):
        if k in labels:  # the painted pixels are forced, as in the workflow
            p = np.where(labels[k] == 1, 255.0, np.where(labels[k] == 0, 0.0, p))
        prob.append(np.where(inside[k], p, 0.0))
    n = len(prob)
    print(f"{name} (strokes on slices {sorted(labels)}): train + LOSO {r['train_wall']:.1f} s "
          f"(CPU {r['train_cpu']:.1f} s), predict {r['predict_wall']:.1f} s (CPU {r['predict_cpu']:.1f} s, "
          f"{n / r['predict_wall']:.2f} slices/s at {size}); LOSO {r['loso']}")
    print(f"{name}:", surface_scores(np.stack(prob).astype(np.float32), 128.0, run))


def simulated(a) -> Path:
    out = a.out / f"{a.width}x{a.height}x{a.slices}_{a.seed}"
    if not (out / "whole" / "truth" / "artefacts.npz").exists():
        simulate_run(out, seed=a.seed, n_slices=a.slices, height=a.height, width=a.width,
                     pixel_size_um=40.0 * 240 / a.width, slice_spacing_um=40.0, split="none", image_format="png",
                     scenario="artefacts")
    return out / "whole"


def job_memory(job: str, model: Path, photos: Path, labels: Path, scale: int, n: int) -> dict:
    """Peak memory (VmHWM, MiB) of a ``predict`` job (the probability planes of ``n`` slices,
    as a volume slab) or a ``train`` job (strokes on 3 slices, ±2 neighbours) at ``scale``
    times the photos' size, in a fresh process (this tree's code)."""
    cmd = [sys.executable, __file__, "--job", job, "--model", str(model), "--photos", str(photos),
           "--labels", str(labels), "--scale", str(scale), "--slices", str(n)]
    return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])


def _vm(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def run_job(a) -> int:
    """The body of :func:`job_memory` (``--job``): photos enlarged ``--scale`` times
    (bilinear), read one at a time as a slab job reads them."""
    stack = np.load(a.photos)["photos"]
    n = min(a.slices, len(stack))

    def read(i):
        return ndimage.zoom(stack[i], (a.scale, a.scale, 1), order=1)
    base = _vm("VmRSS")
    t0 = time.time()
    if a.job == "predict":
        planes = new_segment.ProbabilityPlanes(read, n, joblib.load(a.model), threads=2)
        for k in range(n):
            planes(k)
    else:
        lab = np.load(a.labels)
        labels = {int(k): np.repeat(np.repeat(lab[k], int(a.scale), 0), int(a.scale), 1) if a.scale == int(a.scale)
                  else ndimage.zoom(lab[k], a.scale, order=0) for k in lab.files}
        cache = {}  # as the train job's reader: the last 5 slices kept

        def f(i):
            if i not in cache:
                if len(cache) >= 5:
                    del cache[next(iter(cache))]
                cache[i] = new_segment.slice_features(read(i))
            return cache[i]
        X, y, _ = new_segment.training_samples(labels, f, len(stack), samples_per_class=20000, seed=0)
        new_segment.train_classifier(X, y, seed=0, threads=2)
    h, w = read(0).shape[:2]
    print(json.dumps({"job": a.job, "size": f"{w}x{h}", "slices": n, "seconds": round(time.time() - t0, 1),
                      "VmHWM_MiB": round(_vm("VmHWM")), "RSS_before_MiB": round(base)}))
    return 0


def speed(a) -> int:
    """``--speed``: old (``--old``) against new at 1000x800, A B A B, and the job memory at 3x that."""
    run = simulated(a)
    photos = ideal_photos(run)
    labels = stroked(run)
    inside = ideal_volume(run)[1]
    old = old_module(a.old)
    size = f"{a.width}x{a.height}"
    results = {"old": [], "new": []}
    for _ in range(a.rounds):
        for name, seg in (("old", old), ("new", new_segment)):
            results[name].append(timed(seg, photos, labels, threads=a.threads,
                                       trees=a.old_trees if name == "old" else a.trees))
            score(f"{name} ({a.old if name == 'old' else 'this tree'})", results[name][-1], labels, inside, run, size)
    best = {k: min(v, key=lambda r: r["train_cpu"] + r["predict_cpu"]) for k, v in results.items()}
    n = len(photos)
    for key in ("cpu", "wall"):
        t = {k: r[f"train_{key}"] + r[f"predict_{key}"] for k, r in best.items()}
        rate = n / t["new"] * (2 if key == "cpu" else 1)
        print(f"train + predict ({key} s): old {t['old']:.1f}, new {t['new']:.1f} for {n} slices of {size}; "
              f"ratio old/new {t['old'] / t['new']:.1f}x; new {rate:.2f} slices/s"
              + (" (CPU time over 2 cores)" if key == "cpu" else " (wall, shared machine)"))
    a_old, a_new = best["old"]["probs"], best["new"]["probs"]
    differ = np.mean([np.mean((p >= 128) != (q >= 128)) for p, q in zip(a_old, a_new, strict=True)])
    print(f"pixels on a different side of 128, old against new: {100 * differ:.2f} %")
    with tempfile.TemporaryDirectory() as tmp:
        model, stack, labs = Path(tmp) / "model.joblib", Path(tmp) / "photos.npz", Path(tmp) / "labels.npz"
        joblib.dump(best["new"]["model"], model)
        np.savez(stack, photos=np.stack(photos))
        np.savez(labs, **{str(k): v for k, v in labels.items()})
        for job in ("predict", "train"):
            print("job memory:", job_memory(job, model, stack, labs, a.scale, 7 if job == "predict" else n))
    return 0


def stack_arguments(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of the simulated artefact stack (:func:`simulated`) and the threads, shared
    with ``bench_segment_level.py``."""
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_artefacts"))
    ap.add_argument("--width", type=int, default=240)
    ap.add_argument("--height", type=int, default=200)
    ap.add_argument("--slices", type=int, default=40)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    return ap


def main(argv=None) -> int:
    ap = stack_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--kind", default=None, choices=["et", "rf", "hgb"], help="the forest (default: the module's)")
    ap.add_argument("--old", default=None, help="also score (or with --speed: time) segment.py of this git revision")
    ap.add_argument("--speed", action="store_true", help="old against new at 1000x800 (10 slices), and job memory")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--job", choices=["predict", "train"], help=argparse.SUPPRESS)
    ap.add_argument("--model", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--photos", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--labels", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--scale", type=float, default=3.0, help="--speed: the job memory at this times the photos' size")
    ap.add_argument("--old-trees", type=int, default=60, help="--speed: the old revision's forest (its default then)")
    ap.add_argument("--trees", type=int, default=None, help="this tree's forest (default: the schema's segment.trees)")
    a = ap.parse_args(argv)
    if a.job:
        return run_job(a)
    if a.speed:
        if "--width" not in (argv or sys.argv):
            a.width, a.height, a.slices = 1000, 800, 10
        a.old = a.old or "6577b0d"
        return speed(a)
    run = simulated(a)
    vol, inside = ideal_volume(run)
    t = auto_threshold(vol[inside], "yen")
    print(f"threshold only (Yen {t:.1f}):", surface_scores(vol, t, run))
    print("threshold only, mesh pipeline:", workflow_scores(vol, t, run))
    photos = ideal_photos(run)
    labels = stroked(run)
    size = f"{a.width}x{a.height}"
    for name, seg in ([("old " + a.old, old_module(a.old))] if a.old else []) + [("trained", new_segment)]:
        r = timed(seg, photos, labels, kind=a.kind, threads=a.threads, trees=a.trees if seg is new_segment else None)
        score(f"{name} ({a.kind or 'default forest'})", r, labels, inside, run, size)
        prob = np.stack([np.where(inside[k], np.where(labels[k] == 1, 255.0, np.where(labels[k] == 0, 0.0, p))
                                  if k in labels else p, 0.0) for k, p in enumerate(r["probs"])]).astype(np.float32)
        print(f"{name}, mesh pipeline:", workflow_scores(prob, 128.0, run))
    return 0


if __name__ == "__main__":
    sys.exit(main())
