"""Paper-scale benchmark suite of grindstack: every stage end to end, with baselines and
accuracy against the simulator's truth. Not part of CI.

    .venv/bin/python bench/suite.py [--sizes 60 120 250 500] [--quick]

Generates seeded simulated grinding runs of 1000x800 colour BMPs (cached under
bench/cache/, git-ignored), then runs every stage in its own subprocess (time of the stage
call, and the child's peak RSS from ``getrusage``), prints one markdown table and writes
it, with the machine description and a scaling table, to bench/results.md. See
bench/README.md for what each row measures. ``--quick``: sizes 60 and 120 and a 2-frame
turntable, to check the suite works.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench"
CACHE = BENCH / "cache"
sys.path.insert(0, str(REPO / "src"))
sys.path.insert(0, str(BENCH))

W, H = 1000, 800
PX_UM, DZ_UM = 40.0, 40.0
RESULT_TAG = "SUITE_RESULT "


# ============================================================================ simulated runs


def simulated(n: int, split: str, seed: int) -> Path:
    """Root folder of a cached simulated run (``whole/`` or ``part/`` + ``counterpart/``)."""
    root = CACHE / f"suite_{split}_{n}_{W}x{H}_seed{seed}"
    if not (root / "simulation.json").exists():  # written last: the run is complete
        from grindstack.simulate import simulate_run

        t = time.perf_counter()
        shutil.rmtree(root, ignore_errors=True)
        simulate_run(root, seed=seed, n_slices=n, height=H, width=W, pixel_size_um=PX_UM, slice_spacing_um=DZ_UM,
                     split=split, image_format="bmp")
        print(f"(simulated {split} run of {n} slices in {time.perf_counter() - t:.0f} s, cached in {root})",
              file=sys.stderr, flush=True)
    return root


# ============================================================================ child stages
# Each runs in its own process: ``suite.py --child STAGE JSON``. It returns a dict; the
# runner adds ``peak_mb`` (measured right after the timed call, before any accuracy work).


def _peak_mb() -> float:
    """Peak RSS (MiB) of this process and of its waited-for children (Blender, ffmpeg, jobs).

    For this process VmHWM of /proc/self/status is used where it exists: on Linux
    ``getrusage(RUSAGE_SELF).ru_maxrss`` of a freshly exec'ed child starts at the RSS the
    parent had when it forked (the kernel carries the old address space's high-water mark
    over the exec), so it would charge the runner's memory to every stage."""
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        for ln in Path("/proc/self/status").read_text().splitlines():
            if ln.startswith("VmHWM:"):
                self_kb = int(ln.split()[1])
    except OSError:
        pass
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(self_kb, child_kb) / 1024.0


class _Timer:
    """Wraps module functions to add up the wall time spent in them (main thread calls)."""

    def __init__(self, modules, names):
        self.seconds = 0.0
        self.calls = 0
        for module in modules:  # each module that calls them looks them up itself
            for nm in names:
                if hasattr(module, nm):
                    setattr(module, nm, self._wrap(getattr(module, nm)))

    def _wrap(self, fn):
        def inner(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.seconds += time.perf_counter() - t
                self.calls += 1
        return inner


def _reg_paths(out: Path) -> dict:
    return {"transforms_tsv": out / "transforms.tsv", "crop_json": out / "crop.json",
            "drift_png": out / "drift.png", "residual_png": out / "residual.png"}


def _crop_box(reg: Path) -> tuple[int, int, int, int]:
    c = json.loads((reg / "crop.json").read_text())
    return c["x0"], c["y0"], c["x1"], c["y1"]


def _registration_accuracy(run: Path, est, box) -> dict:
    import bench_register

    from grindstack.simulate.truth import expected_registration

    e = bench_register.errors(est, expected_registration(run, datum=0), box)
    return {"accuracy": f"RMS {e['rms_crop']:.3f} px over crop, max {e['max_centre']:.3f} px at centre, "
                        f"angle RMS {e['rms_angle']:.4f} deg", **e}


def stage_noop(a):
    import grindstack.mesh  # noqa: F401
    import grindstack.register  # noqa: F401
    import grindstack.volume  # noqa: F401
    return {"seconds": 0.0}


def stage_discover(a):
    from grindstack import io

    t = time.perf_counter()
    slices = io.discover_slices(Path(a["run"]) / "photos", order="ascending", allow_gaps=False)
    info = io.check_slices(slices)
    dt = time.perf_counter() - t
    return {"seconds": dt, "accuracy": f"{len(slices)} slices found, {info.width}x{info.height}"}


def stage_read(a):
    """Plain read-only throughput (decode every photo, 2 threads; the I/O limit)."""
    from concurrent.futures import ThreadPoolExecutor

    from grindstack import io

    slices = io.discover_slices(Path(a["run"]) / "photos", order="ascending", allow_gaps=False)
    mb = sum(s.path.stat().st_size for s in slices) / 1e6
    t = time.perf_counter()
    with ThreadPoolExecutor(a["threads"]) as pool:
        for _ in pool.map(io.read_slice, slices):
            pass
    dt = time.perf_counter() - t
    return {"seconds": dt, "accuracy": f"{mb / dt:.0f} MB/s decoded ({mb:.0f} MB of BMP)"}


def stage_register(a):
    from grindstack import io
    from grindstack.params import RegisterParams
    from grindstack.register.helpers import image_centre
    from grindstack.register.specimen import register_specimen

    run, out = Path(a["run"]), Path(a["out"])
    shutil.rmtree(out, ignore_errors=True)
    slices = io.discover_slices(run / "photos", order="ascending", allow_gaps=False)
    crop = _Timer([m for n, m in sorted(sys.modules.items()) if n.startswith("grindstack.register.")],
                  ["footprint_in_datum", "auto_crop", "check_crop"])
    import matplotlib.pyplot  # noqa: F401  (import cost outside the timing)

    t = time.perf_counter()
    register_specimen(slices, out / "slices", **_reg_paths(out), threads=a["threads"],
                      params=RegisterParams(method="fiducial"))
    dt = time.perf_counter() - t
    peak = _peak_mb()
    import bench_register

    box = _crop_box(out)
    est = bench_register.read_tsv(out / "transforms.tsv", image_centre((H, W)))
    return {"seconds": dt, "peak_mb": peak, "crop_seconds": crop.seconds,
            "crop": f"box {box[2] - box[0]}x{box[3] - box[1]} px at ({box[0]}, {box[1]})",
            **_registration_accuracy(run, est, box)}


def stage_pystackreg(a):
    import bench_register

    from grindstack import io
    from grindstack.register.helpers import image_centre

    run, reg = Path(a["run"]), Path(a["reg"])
    slices = io.discover_slices(run / "photos", order="ascending", allow_gaps=False)
    t = time.perf_counter()
    est = bench_register.run_pystackreg(slices, image_centre((H, W)))
    dt = time.perf_counter() - t
    return {"seconds": dt, "peak_mb": _peak_mb(), **_registration_accuracy(run, est, _crop_box(reg))}


def stage_video(a):
    from grindstack import io
    from grindstack.io.mp4 import probe_mp4
    from grindstack.video import make_slice_video

    reg = Path(a["reg"])
    paths, _, _ = io.registered_stack(reg / "slices", reg / "transforms.tsv")
    out = Path(a["out"])
    t = time.perf_counter()
    make_slice_video(paths, out / "slices.mp4")
    dt = time.perf_counter() - t
    p = probe_mp4(out / "slices.mp4")
    return {"seconds": dt, "accuracy": f"{p.get('frames', '?')} frames {p.get('width', '?')}x{p.get('height', '?')}"}


def stage_volume(a):
    from grindstack import io
    from grindstack.params import VolumeParams
    from grindstack.retouch import find_masks
    from grindstack.volume.build import build_volume

    reg, out = Path(a["reg"]), Path(a["out"])
    paths, names, dropped = io.registered_stack(reg / "slices", reg / "transforms.tsv")
    masks = {}
    if a.get("mask_dir"):
        info = io.image_info(paths[0])
        masks = find_masks(Path(a["mask_dir"]), names, (info.height, info.width))
    import yaml

    vcfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["volume"]  # the shipped settings
    t = time.perf_counter()
    build_volume(paths, out / "v.tif", out / "v.nrrd", out / "v.json",
                 VolumeParams(channel=vcfg["channel"], invert=vcfg["invert"], flatten_sigma_px=vcfg["flatten_sigma_px"]),
                 pixel_size_um=PX_UM, slice_spacing_um=DZ_UM, dropped_positions=dropped, masks=masks)
    dt = time.perf_counter() - t
    summ = json.loads((out / "v.json").read_text())
    px = summ["masked_pixels"]
    return {"seconds": dt, "masks": len(masks),
            "accuracy": f"volume {summ['shape_zyx']} (z, y, x)" + (
                f"; masked px: erase {px['erase']}, brighten {px['brighten']}" if masks else "")}


def stage_retouch_effect(a):
    """Not timed: what the masks did (grain voxels above the threshold before/after)."""
    from grindstack import io
    from grindstack.simulate.truth import truth_retouch_masks

    thr = json.loads(Path(a["threshold_json"]).read_text())["threshold"]
    raw = io.read_volume_tiff(Path(a["plain_tif"]))[0]
    fixed = io.read_volume_tiff(Path(a["masked_tif"]))[0]
    names = [Path(p).stem for p in sorted((Path(a["reg"]) / "slices").glob("*.png"))]
    exp = truth_retouch_masks(Path(a["run"]), _crop_box(Path(a["reg"])), grain_dilate_px=0)
    g0 = g1 = h0 = h1 = ng = nh = 0
    for k, nm in enumerate(names):
        if nm in exp:
            gr, hf = exp[nm][..., 0] == 255, exp[nm][..., 1] == 255
            g0 += int((raw[k][gr] > thr).sum())
            g1 += int((fixed[k][gr] > thr).sum())
            h0 += int((raw[k][hf] > thr).sum())
            h1 += int((fixed[k][hf] > thr).sum())
            ng += int(gr.sum())
            nh += int(hf.sum())
    return {"seconds": 0.0, "accuracy": (f"grain voxels read as fossil {g0 / max(ng, 1):.0%} -> {g1 / max(ng, 1):.0%}; "
                                         f"halo fossil found {h0 / max(nh, 1):.0%} -> {h1 / max(nh, 1):.0%}")}


def stage_threshold(a):
    from grindstack.volume import choose_threshold

    out = Path(a["out"])
    t = time.perf_counter()
    thr = choose_threshold(Path(a["tif"]), out / "threshold.json", out / "histogram.png", out / "contact.png")
    dt = time.perf_counter() - t
    return {"seconds": dt, "accuracy": f"auto (Yen) threshold {thr:g}"}


def stage_mesh(a):
    from grindstack import mesh as M
    from grindstack.params import MeshParams

    out = Path(a["out"])
    captured = {}
    original = M.decimate_mesh

    def capture(v, f, **kw):
        captured["v"], captured["f"] = v, f
        return original(v, f, **kw)

    M.decimate_mesh = capture
    import yaml

    mcfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["mesh"]  # the shipped settings
    t = time.perf_counter()
    stats = M.mesh_specimen(Path(a["tif"]), Path(a["threshold_json"]), MeshParams.from_dict(mcfg),
                            out_ply=out / "m.ply", out_stl=out / "m.stl", out_obj=out / "m.obj", out_glb=out / "m.glb",
                            stats_json=out / "m_stats.json")
    dt = time.perf_counter() - t
    peak = _peak_mb()
    M.decimate_mesh = original
    res = {"seconds": dt, "peak_mb": peak, "faces": stats["faces"], "timings": stats["timings_s"],
           "decimation": stats["decimation"]}
    # decimation baseline on the very same full-resolution mesh, both without the deviation measure
    v, f = captured["v"], captured["f"]
    target = int(round(len(captured["f"]) * 0.25))  # mesh.decimate_ratio default
    t = time.perf_counter()
    M.decimate_mesh(v, f, target_faces=target, measure=False, method="fast")
    res["fast_s"] = time.perf_counter() - t
    t = time.perf_counter()
    M.decimate_mesh(v, f, target_faces=target, measure=False, method="quadric")
    res["pymeshlab_s"] = time.perf_counter() - t
    res["faces_before"] = int(len(f))
    del v, f
    captured.clear()
    # accuracy: the decimated mesh against the true fossil surface (zero level of the phantom's
    # signed distance on the slice planes, in the registered frame), both ways, and the volume
    # against the truth's voxel count
    from grindstack.meshio import read_mesh
    from grindstack.simulate.truth import load_truth, truth_surface_mm

    vm, fm = read_mesh(out / "m.ply")
    vt, ft = truth_surface_mm(Path(a["run"]), _crop_box(Path(a["reg"])))
    rng = np.random.default_rng(0)
    qm = vm[rng.choice(len(vm), min(len(vm), 300_000), replace=False)]
    qt = vt[rng.choice(len(vt), min(len(vt), 300_000), replace=False)]
    vox = PX_UM / 1000.0
    d_mt = M.point_surface_distances(qm, vt, ft) / vox
    d_tm = M.point_surface_distances(qt, vm, fm) / vox
    truth_mm3 = float(load_truth(Path(a["run"]))["fossil"].sum()) * vox * vox * DZ_UM / 1000.0
    vol_err = 100.0 * (stats["volume_mm3"] / truth_mm3 - 1.0)
    res["accuracy"] = (f"vs the true surface (voxels): mesh->truth mean {d_mt.mean():.2f}, p95 "
                       f"{np.percentile(d_mt, 95):.2f}; truth->mesh mean {d_tm.mean():.2f}, p95 "
                       f"{np.percentile(d_tm, 95):.2f}; volume {vol_err:+.1f} % (bars 0.5 / 1.5 voxels, 3 %; "
                       f"auto threshold {stats['threshold']:g})")
    res["mesh_truth_mean_vox"], res["truth_mesh_mean_vox"] = float(d_mt.mean()), float(d_tm.mean())
    res["volume_error_pct"] = vol_err
    return res


def stage_xray(a):
    """The workflow's X-ray: fossil mode (the threshold; framed on, and cleaned like, the mesh)
    by default, or ``mode`` mean/max of the grey volume."""
    from grindstack.xray import xray_settings, xray_video

    out = Path(a["out"])
    mode = a.get("mode", "fossil")
    mesh = Path(a["mesh"]) if a.get("mesh") else None
    t = time.perf_counter()
    r = xray_video(Path(a["tif"]), out / f"xray_{mode}.mp4", out / f"xray_{mode}.png",
                   xray_settings(frames=a["frames"], resolution=(480, 480), mode=mode),
                   threshold_json=a.get("threshold_json"), mesh_ply=mesh, threads=a["threads"])
    dt = time.perf_counter() - t
    return {"seconds": dt, "frames_per_second": r["frames_per_second"],
            "accuracy": (f"{mode}: {r['frames']} frames of {r['size']} px, {r['frames_per_second']:.1f} frames/s "
                         f"(projection; resampling {r['seconds_resample']:.2f} s, grid {r['grid_zyx']})")}


def stage_turntable(a):
    from grindstack.params import RenderParams
    from grindstack.render import render_turntable

    out = Path(a["out"])
    t = time.perf_counter()
    r = render_turntable([Path(a["mesh"])], out / "tt.mp4", out / "tt.png", out / "tt.blend",
                         RenderParams(preset="preview", frames=a["frames"], resolution=[480, 480]), threads=a["threads"])
    dt = time.perf_counter() - t
    return {"seconds": dt, "accuracy": (f"{r['frames']} frames {r['resolution'][0]}x{r['resolution'][1]}, "
                                        f"{r['samples']} samples, {r['seconds_per_frame']:.2f} s/frame, "
                                        f"device {r['device']}")}


def stage_pair_prep(a):
    """Not a row: register, volume (with the truth retouch masks a careful user paints),
    threshold and mesh part and counterpart of the pair with the shipped settings (outputs
    laid out as tests/test_assemble.py expects: ``<root>/<run>/reg/``)."""
    import yaml

    from grindstack import io
    from grindstack.mesh import mesh_specimen
    from grindstack.params import MeshParams, RegisterParams, VolumeParams
    from grindstack.register.specimen import register_specimen
    from grindstack.retouch import find_masks
    from grindstack.simulate.truth import truth_retouch_masks
    from grindstack.volume import choose_threshold
    from grindstack.volume.build import build_volume

    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    vcfg = cfg["volume"]
    root = Path(a["root"])
    t0 = time.perf_counter()
    for run in ("part", "counterpart"):
        rd = root / run / "reg"
        shutil.rmtree(rd, ignore_errors=True)
        register_specimen(io.discover_slices(root / run / "photos", order="ascending", allow_gaps=False), rd / "slices", **_reg_paths(rd),
                          threads=a["threads"], params=RegisterParams(method="fiducial"))
        paths, names, dropped = io.registered_stack(rd / "slices", rd / "transforms.tsv")
        for name, rgb in truth_retouch_masks(root / run, _crop_box(rd)).items():
            io.write_image(rd / "masks" / f"{name}.png", rgb)
        info = io.image_info(paths[0])
        masks = find_masks(rd / "masks", names, (info.height, info.width))
        build_volume(paths, rd / "v.tif", rd / "v.nrrd", rd / "v.json",
                     VolumeParams(channel=vcfg["channel"], invert=vcfg["invert"], flatten_sigma_px=vcfg["flatten_sigma_px"]),
                     pixel_size_um=PX_UM, slice_spacing_um=DZ_UM, dropped_positions=dropped, masks=masks)
        choose_threshold(rd / "v.tif", rd / "thr.json", rd / "hist.png", rd / "contact.png")
        mesh_specimen(rd / "v.tif", rd / "thr.json", MeshParams.from_dict(cfg["mesh"]), out_ply=rd / "m.ply",
                      out_stl=rd / "m.stl", out_obj=rd / "m.obj", out_glb=rd / "m.glb", stats_json=rd / "m_stats.json")
    return {"seconds": time.perf_counter() - t0}


def stage_assemble(a):
    sys.path.insert(0, str(REPO / "tests"))
    import test_assemble as TA  # the truth of the placement, as the tests compute it

    from grindstack.assemble import assemble_parts
    from grindstack.io import read_image

    root = Path(a["root"])
    out = root / "asm"
    parts = [{"name": r, "mesh_ply": root / r / "reg" / "m.ply", "slices_dir": root / r / "reg" / "slices",
              "transforms_tsv": root / r / "reg" / "transforms.tsv", "pixel_size_um": PX_UM,
              "slice_spacing_um": DZ_UM, "placement": p, "colour": None,
              "volume_tif": root / r / "reg" / "v.tif", "threshold_json": root / r / "reg" / "thr.json"}
             for r, p in (("part", "identity"), ("counterpart", "auto"))]
    import yaml

    mesh_cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["mesh"]  # as stage_pair_prep
    t = time.perf_counter()
    doc = assemble_parts(parts, out_glb=out / "merged.glb", out_ply=out / "merged.ply", out_stl=out / "merged.stl",
                         placement_json=out / "placement.json", parts_dir=out / "parts", mesh_params=mesh_cfg)
    dt = time.perf_counter() - t
    peak = _peak_mb()
    rec = doc["parts"][1]
    shape = read_image(next((root / "counterpart" / "reg" / "slices").glob("*.png"))).shape[:2]
    est = TA._placed_2d_px(rec["matrix_mm"], PX_UM / 1000, PX_UM / 1000)
    err_px, err_deg = TA._errors(est, TA.true_match_px(root), shape)
    # the merged model against the unsplit fossil's true surface, both ways
    from grindstack.mesh import point_surface_distances
    from grindstack.meshio import read_mesh
    from grindstack.simulate.truth import unsplit_truth_surface_mm

    vt, ft = unsplit_truth_surface_mm(root, _crop_box(root / "part" / "reg"))
    vm, fm = read_mesh(out / "merged.ply")
    vox = PX_UM / 1000.0
    d_mt = point_surface_distances(vm, vt, ft) / vox
    d_tm = point_surface_distances(vt, vm, fm) / vox
    return {"seconds": dt, "peak_mb": peak,
            "accuracy": (f"placement max error {err_px:.2f} px ({err_px * PX_UM:.0f} µm), {err_deg:.3f} deg; "
                         f"NCC {rec['quality']['ncc']:.2f}; merged model vs the unsplit truth: mean "
                         f"{d_mt.mean():.2f} / {d_tm.mean():.2f} voxels (mesh->truth / truth->mesh, bar 1)")}


def _smk(workdir: Path, *args) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "--directory", str(workdir), *args]
    env = dict(os.environ, MPLBACKEND="Agg")
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=workdir)
    if r.returncode:
        raise RuntimeError(f"snakemake {' '.join(args)} failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")
    return r


def _planned(workdir: Path) -> dict:
    sys.path.insert(0, str(REPO / "tests"))
    import test_workflow  # planned_jobs: {rule: count} from `snakemake -n`

    return test_workflow.planned_jobs(workdir)


def stage_snakemake(a):
    wd = Path(a["workdir"])
    jobs = _planned(wd)
    t = time.perf_counter()
    _smk(wd, "--cores", str(a["cores"]))
    dt = time.perf_counter() - t
    n_jobs = sum(v for k, v in jobs.items() if k != "all")
    return {"seconds": dt, "peak_mb": _peak_mb(), "accuracy": f"{n_jobs} jobs ({', '.join(f'{k} {v}' for k, v in jobs.items())})"}


def stage_snakemake_rerun(a):
    from grindstack.io import read_image, write_image

    wd = Path(a["workdir"])
    mask = Path(a["mask"])
    img = read_image(mask).copy()
    img[10:40, 10:40] = (255, 0, 0)  # the user paints one more erase patch
    write_image(mask, img)
    t = time.perf_counter()
    jobs = _planned(wd)
    t_dry = time.perf_counter() - t
    t = time.perf_counter()
    _smk(wd, "--cores", str(a["cores"]))
    dt = time.perf_counter() - t
    after = _planned(wd)
    n_jobs = sum(v for k, v in jobs.items() if k != "all")
    return {"seconds": dt, "peak_mb": _peak_mb(),
            "accuracy": (f"`-n` ({t_dry:.1f} s): {n_jobs} jobs ({', '.join(f'{k} {v}' for k, v in jobs.items())}); "
                         f"after: {'nothing to do' if not after else after}")}


STAGES = {k[len("stage_"):]: v for k, v in dict(globals()).items() if k.startswith("stage_")}


def child_main(stage: str, args_json: str) -> None:
    import logging

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    os.environ.setdefault("MPLBACKEND", "Agg")
    res = STAGES[stage](json.loads(args_json))
    res.setdefault("peak_mb", _peak_mb())
    print(RESULT_TAG + json.dumps(res, default=str), flush=True)


# ============================================================================ runner


def run_child(stage: str, **kw) -> dict:
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=os.pathsep.join(
        [str(REPO / "src"), *filter(None, [os.environ.get("PYTHONPATH")])]))
    t = time.perf_counter()
    r = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", stage, json.dumps(kw, default=str)],
                       capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    line = [ln for ln in r.stdout.splitlines() if ln.startswith(RESULT_TAG)]
    if r.returncode or not line:
        msg = (r.stderr or r.stdout).strip().splitlines()[-6:]
        print(f"!! stage {stage} failed (rc {r.returncode}):\n   " + "\n   ".join(msg), file=sys.stderr, flush=True)
        return {"failed": " / ".join(msg[-2:])[:300], "seconds": float("nan"), "peak_mb": float("nan"), "wall": wall}
    res = json.loads(line[-1][len(RESULT_TAG):])
    res["wall"] = wall
    print(f"   {stage:<16} {res['seconds']:8.2f} s  peak {res['peak_mb']:6.0f} MB  (child wall {wall:.1f} s)",
          file=sys.stderr, flush=True)
    return res


class Table:
    def __init__(self):
        self.rows = []

    def add(self, stage, n, res, ratio="", accuracy=None, seconds=None, peak=None):
        sec = res.get("seconds") if seconds is None else seconds
        acc = res.get("accuracy", "") if accuracy is None else accuracy
        if res.get("failed"):
            acc, sec = f"FAILED: {res['failed']}", float("nan")
        self.rows.append({"stage": stage, "n": n, "seconds": sec, "peak": res.get("peak_mb") if peak is None else peak,
                          "ratio": ratio, "accuracy": acc})

    def markdown(self) -> str:
        out = ["| stage | slices | seconds | slices/s | peak MB | ratio to baseline | accuracy / notes |",
               "|---|---:|---:|---:|---:|---|---|"]
        for r in self.rows:
            s = r["seconds"]
            ok = s is not None and np.isfinite(s)
            sps = f"{r['n'] / s:.1f}" if ok and s > 0 and r["n"] else ""
            peak = f"{r['peak']:.0f}" if r["peak"] is not None and np.isfinite(r["peak"]) else ""
            out.append(f"| {r['stage']} | {r['n'] or ''} | {s:.2f} | {sps} | {peak} | {r['ratio']} | {r['accuracy']} |"
                       if ok else f"| {r['stage']} | {r['n'] or ''} | – | | {peak} | {r['ratio']} | {r['accuracy']} |")
        return "\n".join(out)


def _ratio(a, b, name) -> str:
    if a is None or b is None or not (np.isfinite(a) and np.isfinite(b)) or b <= 0:
        return ""
    return f"{a / b:.2f} × {name}"


def machine() -> dict:
    cpu = "unknown"
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                cpu = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = "?"
    try:
        kb = int(next(ln for ln in Path("/proc/meminfo").read_text().splitlines() if ln.startswith("MemTotal")).split()[1])
        mem = f"{kb / 2**20:.1f} GiB"
    except (OSError, StopIteration):
        pass
    aff = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": cpu, "cores": f"{os.cpu_count()} logical ({aff} usable)", "ram": mem,
            "os": f"{platform.system()} {platform.release()}", "python": platform.python_version(),
            "date": datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"),
            "load": " ".join(f"{x:.2f}" for x in os.getloadavg())}


def _write_workflow_dir(wd: Path, run: Path, mask_src: dict, frames: int) -> Path:
    """Scratch workflow folder: the repo's config with one specimen pointing at a cached run,
    no assemblies, a short preview turntable, and the truth retouch masks. Returns the mask
    the rerun edits."""
    import yaml

    from grindstack.io import write_image

    shutil.rmtree(wd, ignore_errors=True)
    (wd / "config").mkdir(parents=True)
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    cfg["assemblies"] = {}
    cfg["dissections"] = {}
    cfg["render"].update(frames=frames, resolution=[480, 480])
    (wd / "config" / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    (wd / "config" / "specimens.tsv").write_text(
        "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\n"
        f"bench\t{run / 'photos'}\t{DZ_UM:g}\t{PX_UM:g}\n")
    for sub in ("registration",):
        if (REPO / "config" / sub).is_dir():
            shutil.copytree(REPO / "config" / sub, wd / "config" / sub)
    md = wd / "retouch" / "bench"
    md.mkdir(parents=True)
    for name, rgb in mask_src.items():
        write_image(md / f"{name}.png", rgb)
    return md / f"{sorted(mask_src)[0]}.png"


def _dryrun_50(specimens: int) -> dict:
    """bench/bench_dryrun.py in its own process; parses its table."""
    t = time.perf_counter()
    r = subprocess.run([sys.executable, str(BENCH / "bench_dryrun.py"), "--specimens", str(specimens),
                        "--slices", "300"], capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(REPO / "src")))
    wall = time.perf_counter() - t
    if r.returncode:
        return {"failed": (r.stderr or r.stdout).strip().splitlines()[-1][:300], "seconds": float("nan")}
    rows = [ln.split("|") for ln in r.stdout.splitlines() if ln.startswith("| demo sheet") or ln.startswith("| many")]
    base, big = float(rows[0][4]), float(rows[1][4])
    return {"seconds": big, "baseline": base, "wall": wall}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[60, 120, 250, 500], help="slices per run")
    ap.add_argument("--quick", action="store_true", help="sizes 60 120 and a 2-frame turntable")
    ap.add_argument("--pair-slices", type=int, default=120, help="slices of the split nodule (part + counterpart)")
    ap.add_argument("--frames", type=int, default=4, help="turntable frames (480x480 preview)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--workflow-slices", type=int, default=None, help="run used for the snakemake rows "
                    "(default the smallest size)")
    ap.add_argument("--dryrun-specimens", type=int, default=50)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/grindstack_suite"), help="scratch outputs")
    ap.add_argument("--out", type=Path, default=BENCH / "results.md")
    ap.add_argument("--child", nargs=2, metavar=("STAGE", "JSON"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        child_main(*a.child)
        return
    if a.quick:
        a.sizes, a.frames = [60, 120], 2
    sizes = sorted(set(a.sizes))
    mach = machine()
    t_suite = time.perf_counter()
    print(f"machine: {mach}", file=sys.stderr, flush=True)
    for n in sizes:
        simulated(n, "none", a.seed)
    pair_root = simulated(a.pair_slices, "pair", a.seed)
    work = a.workdir
    work.mkdir(parents=True, exist_ok=True)
    tab = Table()
    base = run_child("noop")
    tab.add("reference: a process that only imports grindstack.register, .volume, .mesh", None, base,
            accuracy="the memory of Python and the libraries alone")
    scaling: dict[str, dict[int, float]] = {}
    first_masks = {}

    def note(stage, n, s):
        if s is not None and np.isfinite(s):
            scaling.setdefault(stage, {})[n] = s

    for n in sizes:
        print(f"== {n} slices", file=sys.stderr, flush=True)
        run = simulated(n, "none", a.seed) / "whole"
        wd = work / f"n{n}"
        reg = wd / "reg"
        disc = run_child("discover", run=run)
        read = run_child("read", run=run, threads=a.threads)
        regr = run_child("register", run=run, out=reg, threads=a.threads)
        psr = run_child("pystackreg", run=run, reg=reg)
        tab.add("discovery + checks (`discover_slices`, `check_slices`)", n, disc)
        tab.add(f"baseline: plain read-only, decode every photo ({a.threads} threads)", n, read)
        tab.add(f"registration (`register_specimen`, fiducial, threads={a.threads})", n, regr,
                ratio=_ratio(regr.get("seconds"), psr.get("seconds"), "pystackreg") + "; "
                + _ratio(regr.get("seconds"), read.get("seconds"), "read-only"))
        tab.add("  of which: crop (footprints + auto crop + checks)", n, regr, seconds=regr.get("crop_seconds"),
                accuracy=regr.get("crop", ""), peak=float("nan"))
        tab.add("baseline: pystackreg RIGID_BODY to previous (read + fit, no warp/write)", n, psr)
        for k, r in (("discovery", disc), ("read-only", read), ("registration", regr), ("pystackreg", psr)):
            note(k, n, r.get("seconds"))
        note("crop", n, regr.get("crop_seconds"))
        if regr.get("failed"):
            continue
        vid = run_child("video", reg=reg, out=wd)
        tab.add("slice video (`make_slice_video`)", n, vid)
        note("slice video", n, vid.get("seconds"))
        # retouch masks a careful user would paint (from the truth), written as PNGs
        from grindstack.io import write_image
        from grindstack.simulate.truth import truth_retouch_masks

        masks = truth_retouch_masks(run, _crop_box(reg))
        md = wd / "masks"
        shutil.rmtree(md, ignore_errors=True)
        md.mkdir(parents=True)
        for name, rgb in masks.items():
            write_image(md / f"{name}.png", rgb)
        if n == (a.workflow_slices or sizes[0]):
            first_masks = masks
        vol = run_child("volume", reg=reg, out=wd / "vol_plain")
        volm = run_child("volume", reg=reg, out=wd / "vol_masked", mask_dir=md)
        tab.add("volume build (`build_volume`, no masks)", n, vol)
        note("volume", n, vol.get("seconds"))
        thr = run_child("threshold", tif=wd / "vol_masked" / "v.tif", out=wd / "thr")
        extra = volm.get("seconds", np.nan) - vol.get("seconds", np.nan)
        eff = run_child("retouch_effect", run=run, reg=reg, plain_tif=wd / "vol_plain" / "v.tif",
                        masked_tif=wd / "vol_masked" / "v.tif", threshold_json=wd / "thr" / "threshold.json")
        tab.add(f"retouch: extra cost of `build_volume` with {volm.get('masks', '?')} masks", n, volm, seconds=extra,
                ratio=_ratio(volm.get("seconds"), vol.get("seconds"), "no masks"),
                accuracy=eff.get("accuracy", "") + f" (total {volm.get('seconds', np.nan):.2f} s)")
        note("retouch (extra)", n, extra)
        tab.add("threshold (`choose_threshold`, auto Yen, plots)", n, thr)
        note("threshold", n, thr.get("seconds"))
        mesh = run_child("mesh", tif=wd / "vol_masked" / "v.tif", threshold_json=wd / "thr" / "threshold.json",
                         out=wd / "mesh", run=run, reg=reg)
        tab.add("meshing (`mesh_specimen`: marching cubes, clean, Taubin, decimate, export)", n, mesh,
                accuracy=mesh.get("accuracy"))
        note("mesh", n, mesh.get("seconds"))
        if not mesh.get("failed"):
            dec = mesh["decimation"]
            d_s = mesh["timings"]["decimate_s"]
            tab.add("  of which: decimation (from the stats, incl. deviation measure)", n, mesh, seconds=d_s,
                    peak=float("nan"), ratio=_ratio(mesh["fast_s"], mesh["pymeshlab_s"], "pymeshlab") + " (no measure)",
                    accuracy=(f"{mesh['faces_before']} -> {mesh['faces']} faces by {dec.get('decimator')}; "
                              f"deviation mean {dec.get('mean_mm', 0) * 1000:.1f} µm, max {dec.get('max_mm', 0) * 1000:.0f} µm; "
                              f"without the measure {mesh['fast_s']:.2f} s"))
            tab.add("baseline: pymeshlab quadric edge collapse, same mesh and target", n, mesh,
                    seconds=mesh["pymeshlab_s"], peak=float("nan"), accuracy="topology-preserving, no measure")
            note("decimation", n, d_s)
            note("pymeshlab decimation", n, mesh["pymeshlab_s"])
        xr = run_child("xray", tif=wd / "vol_masked" / "v.tif", out=wd / "render", frames=36, threads=a.threads,
                       threshold_json=wd / "thr" / "threshold.json",
                       mesh=None if mesh.get("failed") else wd / "mesh" / "m.ply")
        tab.add(f"X-ray video (`xray_video`, fossil mode, 36 frames, 480 px, {a.threads} threads)", n, xr)
        note("x-ray", n, xr.get("seconds"))
        if not mesh.get("failed"):
            tt = run_child("turntable", mesh=wd / "mesh" / "m.ply", out=wd / "render", frames=a.frames,
                           threads=a.threads)
            tab.add(f"Cycles turntable (`render_turntable`, preview, {a.frames} frames 480x480, CPU)", n, tt,
                    accuracy=tt.get("accuracy"))
            note("turntable", n, tt.get("seconds"))

    # ------------------------------------------------------------------ pair: assembly
    print(f"== pair of {a.pair_slices} slices", file=sys.stderr, flush=True)
    prep = run_child("pair_prep", root=pair_root, threads=a.threads)
    if not prep.get("failed"):
        asm = run_child("assemble", root=pair_root)
        n_part = len(list((pair_root / "part" / "photos").glob("*.bmp")))
        n_cp = len(list((pair_root / "counterpart" / "photos").glob("*.bmp")))
        tab.add(f"assembly (`assemble_parts`, auto placement + ICP; part {n_part} + counterpart {n_cp})", n_part + n_cp,
                asm, accuracy=asm.get("accuracy", "") + f" (preparing both: {prep['seconds']:.0f} s)")
    else:
        tab.add("assembly (`assemble_parts`)", a.pair_slices, prep)

    # ------------------------------------------------------------------ the workflow
    nw = a.workflow_slices or sizes[0]
    print(f"== snakemake on {nw} slices", file=sys.stderr, flush=True)
    wfd = work / "workflow"
    run = simulated(nw, "none", a.seed) / "whole"
    if not first_masks:
        from grindstack.simulate.truth import truth_retouch_masks

        first_masks = truth_retouch_masks(run, _crop_box(work / f"n{nw}" / "reg"))
    mask = _write_workflow_dir(wfd, run, first_masks, a.frames)
    smk = run_child("snakemake", workdir=wfd, cores=a.threads)
    tab.add(f"workflow: `snakemake --cores {a.threads}`, one specimen, from photos to turntable", nw, smk,
            accuracy=smk.get("accuracy"))
    if not smk.get("failed"):
        rr = run_child("snakemake_rerun", workdir=wfd, mask=mask, cores=a.threads)
        tab.add("workflow rerun after editing one mask", nw, rr,
                ratio=_ratio(rr.get("seconds"), smk.get("seconds"), "full run"), accuracy=rr.get("accuracy"))
    dr = _dryrun_50(a.dryrun_specimens)
    tab.add(f"workflow dry run `snakemake -n`, {a.dryrun_specimens} specimens x 300 slices (bench_dryrun)",
            a.dryrun_specimens * 300, dr, ratio=_ratio(dr.get("seconds"), dr.get("baseline"), "demo sheet"),
            accuracy=f"goal <= 5 s; demo sheet (2 specimens) {dr.get('baseline', np.nan):.2f} s", peak=float("nan"))

    # ------------------------------------------------------------------ report
    total = time.perf_counter() - t_suite
    load_end = " ".join(f"{x:.2f}" for x in os.getloadavg())
    table = tab.markdown()
    scal = scaling_table(scaling, sizes)
    print("\n" + table + "\n\n" + scal)
    cmd = "bench/suite.py " + " ".join(sys.argv[1:] if argv is None else argv)
    text = [
        "# grindstack benchmark suite results", "",
        (f"**This is a `--quick` run** (sizes {', '.join(map(str, sizes))}, {a.frames}-frame turntable), to check "
         "that the suite works; the paper-scale numbers come from the full run "
         "(`.venv/bin/python bench/suite.py`)." if a.quick else f"Sizes {', '.join(map(str, sizes))}."), "",
        f"Command: `.venv/bin/python {cmd.strip()}`; suite wall time {total / 60:.1f} min.", "",
        "## Machine", "",
        f"- CPU: {mach['cpu']}, {mach['cores']} cores",
        f"- RAM: {mach['ram']}; {mach['os']}, Python {mach['python']}",
        f"- date: {mach['date']}",
        f"- load average (1, 5, 15 min) at start: {mach['load']}; at the end: {load_end}. The machine is shared: "
        "wall times include what else was running, so compare rows of one run rather than runs.",
        "",
        f"Data: simulated grinding runs (`grindstack.simulate`, seed {a.seed}, split `none`), {W}x{H} px 24-bit "
        f"colour BMP, {PX_UM:g} µm pixels, {DZ_UM:g} µm slice spacing; the pair is a split nodule of "
        f"{a.pair_slices} slices (`split=\"pair\"`). Each row is its own process: seconds are the stage call "
        "(no interpreter start-up), peak MB is that process's peak RSS in MiB: the larger of its own (VmHWM; "
        "`getrusage(RUSAGE_SELF)` would start at the runner's RSS carried over the exec) and its children's "
        "(`getrusage(RUSAGE_CHILDREN)`: Blender, ffmpeg, snakemake jobs). See [README.md](README.md).",
        "", "## Stages", "", table, "", "## Scaling with the slice count", "",
        "Seconds per slice at each size and the exponent b of a least-squares fit seconds = a * slices^b "
        "(b = 1: linear; b = 0: independent of the slice count).", "", scal, "",
    ]
    a.out.write_text("\n".join(text))
    print(f"\nwritten {a.out} (suite {total / 60:.1f} min)", file=sys.stderr)


def scaling_table(scaling: dict, sizes: list[int]) -> str:
    head = "| stage | " + " | ".join(f"s/slice @ {n}" for n in sizes) + " | exponent b |"
    out = [head, "|---|" + "---:|" * (len(sizes) + 1)]
    for stage, d in scaling.items():
        cells = [f"{d[n] / n:.4f}" if n in d else "" for n in sizes]
        ns = sorted(n for n in d if d[n] > 0)
        b = f"{np.polyfit(np.log(ns), np.log([d[n] for n in ns]), 1)[0]:.2f}" if len(ns) >= 2 else ""
        out.append(f"| {stage} | " + " | ".join(cells) + f" | {b} |")
    return "\n".join(out)


if __name__ == "__main__":
    main()
