"""A tube-aware level on the thin spines (#28, rounds 5 and 6 in bench/results.md): the whole-volume studies.

Shipped since round 7 as :mod:`grindstack.mesh.tube_level` (slab-wise, ``mesh.tube_level``); this
script keeps the whole-volume versions the rounds measured.

Builds the 20-slice ``spines`` phantom of tests/test_fidelity.py (single, or the
part/counterpart pair) through the workflow's own stage functions and the shipped config,
then meshes it with the shipped ``mesh`` settings after lowering the level by ``delta``
matrix sigmas on the voxels that are (a) tube-like (per-slice 2-D Sato ridge filter,
sigmas 1, 1.5, 2 px, more than ``k`` robust spreads above its median over the voxels below
the threshold), (b) above the lowered level and (c) connected (26-neighbourhood, through
such voxels) to a piece of at least 64 voxels above the threshold: a "tube-aware
hysteresis", done by adding ``delta`` sigmas to those voxels before marching cubes.
Prints the decimated mesh's figures against the simulator's true surface
(:func:`grindstack.fidelity.compare_surfaces`, in-plane px) and, with ``--real``, the
kept/removed/face counts on ../shared's stent, TestCube and CThead. With ``--judge-original``
the island rules (their ``VolumeView``) read the unraised volume while marching cubes meshes
the raised one (done by substituting ``grindstack.mesh.pipeline.volume_view`` here: the
pipeline has no such option).

With ``--safe`` (round 6) the guarded level of :func:`safe_tube_field` instead: only where
:func:`noise_guard` finds a matrix noise and a partial-volume range, only narrow ridges, only
runs of candidates that touch the body, span two slices and have a core near the threshold,
the island rules always judging the original volume; ``--scenario`` another simulator
scenario at the spines' size, ``--real`` the three real volumes (shipped against guarded,
``--real-only`` without the phantom), ``--save DIR`` the volumes and raised voxels for pictures.

    PYTHONPATH=src .venv/bin/python bench/bench_tube_level.py [--split pair] [--real] [--judge-original]
    PYTHONPATH=src .venv/bin/python bench/bench_tube_level.py --safe [--split pair] [--scenario demo] [--real]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import yaml
from scipy import ndimage
from skimage.filters import sato

from grindstack import fidelity as F
from grindstack import mesh as M
from grindstack.imaging import block_origin_mm
from grindstack.io import discover_slices, read_image, read_volume_tiff, registered_stack, write_json
from grindstack.mesh import pipeline as mesh_pipeline
from grindstack.omezarr import open_volume
from grindstack.params import MeshParams, RegisterParams, ThresholdParams, VolumeParams
from grindstack.pieces import matrix_spread
from grindstack.register.specimen import register_specimen
from grindstack.simulate import simulate_run
from grindstack.simulate.truth import truth_surface_mm
from grindstack.volume.build import build_volume
from grindstack.volume.threshold import pick_threshold, volume_stats

REPO = Path(__file__).resolve().parents[1]
CFG = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
SPINES = dict(seed=7, n_slices=20, height=256, width=320, pixel_size_um=12.0, slice_spacing_um=30.0)


def _score_columns(v, f, tv, tf) -> str:
    """The table's distance columns of a mesh against the true surface (px): ``| mesh->truth
    mean | p95 | truth->mesh mean | p95 | lost % | pieces | far |``."""
    r = F.compare_surfaces(v, f, tv, tf, SPINES["pixel_size_um"] / 1000.0)
    m, tm = r["mesh_to_truth"], r["truth_to_mesh"]
    return (f"| {m['mean_px']:.2f} | {m['p95_px']:.2f} | {tm['mean_px']:.2f} | {tm['p95_px']:.2f} | "
            f"{100 * tm['far_share']:.2f} | {len(r['components'])} | {r['far_pieces']} |")


def tube_field(vol, threshold, sigma, ridge, k, delta, anchor_voxels=64):
    """``vol`` + ``delta`` x ``sigma`` on the accepted tube voxels (module docstring)."""
    below = vol <= threshold
    med = np.median(ridge[below])
    mad = max(1.4826 * np.median(np.abs(ridge[below] - med)), 1e-12)
    above = vol > threshold
    cand = (vol > threshold - delta * sigma) & ((ridge - med) / mad > k) & ~above
    st = np.ones((3, 3, 3), bool)
    lab_a, _ = ndimage.label(above, st)
    anchor = above & (np.bincount(lab_a.ravel())[lab_a] >= anchor_voxels)
    lab, n = ndimage.label(above | cand, st)
    good = np.zeros(n + 1, bool)
    good[np.unique(lab[anchor])] = True
    good[0] = False
    acc = cand & good[lab]
    return vol.astype(np.float32) + np.float32(delta * sigma) * acc, int(acc.sum())


def ridges(vol):
    return np.stack([sato(s.astype(np.float32), sigmas=(1.0, 1.5, 2.0), black_ridges=False) for s in vol])


SAFE_SIGMAS = (1.0, 1.5, 2.0, 3.0)  # Sato scales (px); a ridge is "narrow" where its best scale is <= 2 px


def noise_guard(vol, threshold, spread):
    """``(ok, why)``: whether the volume has a measurable matrix noise and partial-volume range,
    judged on the voxels at or below the threshold: at least 16 distinct grey levels there,
    a matrix sigma of at least 2 grey steps (the smallest step between its levels) and at
    least 1 % of those voxels between the threshold - 1 sigma and the threshold. A binary
    or few-level volume (synthetic, quantised CT) fails."""
    s = np.asarray(vol).reshape(-1)[:: max(1, vol.size // 2_000_000)].astype(np.float64)
    below = s[s <= threshold]
    levels = np.unique(below)
    step = float(np.diff(levels).min()) if len(levels) > 1 else 0.0
    sigma = float(spread["sigma"])
    band = float(np.mean(below > threshold - sigma)) if len(below) else 0.0
    why = f"{len(levels)} grey levels below the threshold, sigma {sigma:.3g} = {sigma / step if step else 0:.2g} steps, "
    why += f"{100 * band:.2g} % within 1 sigma under it"
    return len(levels) >= 16 and step > 0 and sigma >= 2 * step and band >= 0.01, why


def narrow_ridges(vol):
    """The per-slice Sato response (max over :data:`SAFE_SIGMAS`) and the best scale's index."""
    out = np.empty((len(SAFE_SIGMAS),) + vol.shape, np.float32)
    for i, sg in enumerate(SAFE_SIGMAS):
        out[i] = np.stack([sato(s.astype(np.float32), sigmas=(sg,), black_ridges=False) for s in vol])
    return out.max(axis=0), out.argmax(axis=0)


def safe_tube_field(vol, threshold, spread, ridge, scale, k=5.0, delta=1.0, core_below=0.5, anchor_voxels=64,
                    min_slices=2):
    """:func:`tube_field` with the guards of round 6. Candidates: voxels in (threshold - delta
    sigma, threshold], tube-like (more than ``k`` robust spreads of the ridge response above
    its median) and narrow (best Sato scale <= 2 px). A connected run of candidates
    (26-neighbourhood, candidates alone) is raised by delta sigma only when it touches a body
    piece (>= ``anchor_voxels`` voxels above the threshold), spans >= ``min_slices`` slices
    (it continues along its length) and its core (brightest voxel) is at most ``core_below``
    sigma under the threshold. Returns ``(field, voxels raised, runs raised, runs refused)``."""
    sigma = float(spread["sigma"])
    below = vol <= threshold
    rm = np.median(ridge[below])
    mad = max(1.4826 * np.median(np.abs(ridge[below] - rm)), 1e-12)
    narrow = scale <= SAFE_SIGMAS.index(2.0)
    cand = below & (vol > threshold - delta * sigma) & ((ridge - rm) / mad > k) & narrow
    st = np.ones((3, 3, 3), bool)
    lab_a, _ = ndimage.label(~below, st)
    anchor = ~below & (np.bincount(lab_a.ravel())[lab_a] >= anchor_voxels)
    touch = ndimage.binary_dilation(anchor, st) & cand
    lab, n = ndimage.label(cand, st)
    if n == 0:
        return vol.astype(np.float32), 0, 0, 0
    touches = np.bincount(lab[touch], minlength=n + 1)[1:] > 0
    peak = np.asarray(ndimage.maximum(vol, lab, np.arange(1, n + 1)))
    span = np.array([sl[0].stop - sl[0].start for sl in ndimage.find_objects(lab)])
    ok = touches & (peak >= threshold - core_below * sigma) & (span >= min_slices)
    acc = np.concatenate([[False], ok])[lab]
    return vol.astype(np.float32) + np.float32(delta * sigma) * acc, int(acc.sum()), int(ok.sum()), int((~ok).sum())


def spines_halves(root: Path, split: str, scenario: str = "spines"):
    simulate_run(root, split=split, image_format="png", scenario=scenario, **SPINES)
    for half in ["whole"] if split == "none" else ["part", "counterpart"]:
        rd, vd = root / f"reg_{half}", root / f"vol_{half}"
        register_specimen(discover_slices(root / half / "photos", order="ascending", allow_gaps=False), rd / "slices",
                          params=RegisterParams.from_dict(CFG["register"]), transforms_tsv=rd / "transforms.tsv",
                          crop_json=rd / "crop.json", drift_png=rd / "drift.png", residual_png=rd / "residual.png")
        paths, _, dropped = registered_stack(rd / "slices", rd / "transforms.tsv")
        build_volume(paths, vd / "whole.tif", vd / "whole.nrrd", vd / "whole.json",
                     VolumeParams.from_dict(CFG["volume"]), pixel_size_um=SPINES["pixel_size_um"],
                     slice_spacing_um=SPINES["slice_spacing_um"], dropped_positions=dropped,
                     out_zarr=vd / "whole.ome.zarr")
        vol, sp = open_volume(vd / "whole.ome.zarr", 0)
        vol = np.asarray(vol)
        st = volume_stats(vol)
        t, _ = pick_threshold(st.sample, st.grey_range, ThresholdParams.from_dict(CFG["threshold"]))
        write_json(vd / "threshold.json", {"threshold": t})
        c = json.loads((rd / "crop.json").read_text())
        tv, tf = truth_surface_mm(root / half, (c["x0"], c["y0"], c["x1"], c["y1"]), z_oversample=3)
        shift = np.asarray(block_origin_mm(vd / "whole.json", sp), np.float64)
        yield half, vol, tuple(float(s) for s in sp), float(t), tv, tf, shift


def real_volumes(data: Path):
    yield "stent", read_volume_tiff(data / "stent" / "stent.tif")[0], (1000.0, 1000.0, 1000.0)
    with zipfile.ZipFile(data / "spiers_testcube" / "TestCube_1pxTo1mm.zip") as z, tempfile.TemporaryDirectory() as td:
        names = sorted(n for n in z.namelist() if n.lower().endswith(".png") and "/" not in n.strip("/"))
        z.extractall(td, names)
        cube = np.stack([read_image(Path(td) / n)[:, :, 0] for n in names])
    yield "TestCube", (cube.max() - cube).astype(np.uint8), (1000.0, 1000.0, 1000.0)
    files = sorted((data / "cthead").glob("CThead_*.png"), key=lambda p: int(p.stem.split("_")[1]))
    yield "CThead", np.stack([read_image(f)[:, :, 0] for f in files]), (2000.0, 1000.0, 1000.0)


def _stages(field, judged, t, sp, mp):
    """:func:`grindstack.fidelity.stage_meshes` of ``field``; with ``judged``, the island rules
    see that volume instead."""
    if judged is None:
        return F.stage_meshes(field, t, sp, mp)
    own = mesh_pipeline.volume_view
    mesh_pipeline.volume_view = lambda _v, th, s, o, sample=None: own(judged.astype(np.float32), th, s, o, None)
    try:
        return F.stage_meshes(field, t, sp, mp)
    finally:
        mesh_pipeline.volume_view = own


def _truth_volume(run: Path, reg: Path):
    """The simulator's fossil truth in the registered crop (for pictures), or None."""
    c = json.loads((reg / "crop.json").read_text())
    z = np.load(run / "truth" / "fossil.npz")
    m = z[z.files[0]]
    return m[:, c["y0"]:c["y1"], c["x0"]:c["x1"]]


def _safe_main(a, mp) -> None:
    """``--safe``: the guarded level of :func:`safe_tube_field`, islands judged on the original."""
    variants = [(0.0, 0.5), (1.0, 0.5), (1.5, 0.5)]
    print("| run | delta sigma | core below | guard | voxels raised | runs raised / refused | mesh→truth mean px | p95 "
          "| truth→mesh mean px | p95 | lost % | pieces | far |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for half, vol, sp, t, tv, tf, shift in ([] if a.real_only else spines_halves(Path(a.tmp), a.split, a.scenario)):
        spread = matrix_spread(vol, t)
        ok, why = noise_guard(vol, t, spread)
        ridge, scale = narrow_ridges(vol)
        for delta, core in variants:
            field, n, runs, refused = safe_tube_field(vol, t, spread, ridge, scale, delta=delta, core_below=core)
            v, f = _stages(field, vol, t, sp, mp)["decimated"] if ok else F.stage_meshes(vol, t, sp, mp)["decimated"]
            if a.save and delta == 1.5:
                np.savez_compressed(Path(a.save) / f"{a.scenario}_{half}.npz", vol=vol, raised=(field != vol), t=t,
                                    truth=_truth_volume(Path(a.tmp) / half, Path(a.tmp) / f"reg_{half}"))
            print(f"| {a.scenario} {half} | {delta:g} | {core:g} | {'on' if ok else 'off'}: {why} | {n if ok else 0} | "
                  f"{runs} / {refused} {_score_columns(v + shift, f, tv, tf)}", flush=True)
    for name, vol, sp in real_volumes(REPO.parent / "shared" / "data") if a.real else ():
        st = volume_stats(vol)
        t, _ = pick_threshold(st.sample, st.grey_range, ThresholdParams.from_dict(CFG["threshold"]))
        spread = matrix_spread(vol, t)
        ok, why = noise_guard(vol, t, spread)
        ridge, scale = narrow_ridges(vol)
        field, n, runs, refused = safe_tube_field(vol, t, spread, ridge, scale)
        print(f"{name} (threshold {t:g}, sigma {spread['sigma']:.3g}) guard {'on' if ok else 'off'} ({why}); "
              f"would raise {n} voxels in {runs} runs ({refused} refused)", flush=True)
        if a.save:
            np.savez_compressed(Path(a.save) / f"{name}.npz", vol=vol, raised=(field != vol), t=t)
        for label, fld in (("shipped", vol), ("guarded", field)) if ok else (("shipped = guarded", vol),):
            _, f, s = M.mesh_volume(fld, t, sp, mp)
            print(f"  {label}: kept {s['islands']['kept']}, removed {s['islands']['removed']}, {len(f)} faces, "
                  f"{s['volume_mm3']:.6g} mm³", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="none", choices=("none", "pair"))
    ap.add_argument("--real", action="store_true", help="also the counts on ../shared's real volumes")
    ap.add_argument("--judge-original", action="store_true", help="the island rules read the unraised volume")
    ap.add_argument("--safe", action="store_true", help="the guarded level of round 6 (safe_tube_field)")
    ap.add_argument("--scenario", default="spines", help="with --safe: the simulator scenario (spines' size and seed)")
    ap.add_argument("--real-only", action="store_true", help="with --safe: only the real volumes")
    ap.add_argument("--save", help="with --safe --real: write <name>.npz (volume, raised voxels) here")
    a = ap.parse_args()
    mp = MeshParams.from_dict(CFG["mesh"])
    if a.safe:
        with tempfile.TemporaryDirectory() as td:
            a.tmp = td
            return _safe_main(a, mp)
    variants = [(5.0, 0.0), (3.0, 0.5), (3.0, 1.0), (3.0, 1.5), (5.0, 0.5), (5.0, 1.0), (5.0, 1.5)]
    print("| run | k | delta sigma | voxels raised | mesh→truth mean px | p95 | truth→mesh mean px | p95 | lost % "
          "| pieces | far |\n|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as td:
        for half, vol, sp, t, tv, tf, shift in spines_halves(Path(td), a.split):
            sigma, ridge = matrix_spread(vol, t)["sigma"], ridges(vol)
            for k, delta in variants:
                field, n = tube_field(vol, t, sigma, ridge, k, delta)
                v, f = _stages(field, vol if a.judge_original else None, t, sp, mp)["decimated"]
                print(f"| {half} | {k:g} | {delta:g} | {n} {_score_columns(v + shift, f, tv, tf)}", flush=True)
    for name, vol, sp in real_volumes(REPO.parent / "shared" / "data") if a.real else ():
        st = volume_stats(vol)
        t, _ = pick_threshold(st.sample, st.grey_range, ThresholdParams.from_dict(CFG["threshold"]))
        sigma, ridge = matrix_spread(vol, t)["sigma"], ridges(vol)
        for delta in (0.0, 1.0, 1.5):
            field, n = tube_field(vol, t, sigma, ridge, 5.0, delta)
            _, f, s = M.mesh_volume(field, t, sp, mp)
            print(f"{name} (threshold {t:g}, sigma {sigma:.3g}) delta {delta:g}: {n} voxels raised, kept "
                  f"{s['islands']['kept']}, removed {s['islands']['removed']}, {len(f)} faces, "
                  f"{s['volume_mm3']:.6g} mm³", flush=True)


if __name__ == "__main__":
    main()
