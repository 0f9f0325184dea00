"""Benchmark of the mesh stage (not a test).

Makes a 250 x 1000 x 800 uint8 volume (a few smooth ellipsoids and tubes, 40 µm pixels,
50 µm slices) in a child process, writes it as a volume TIFF, then runs the file-level
entry ``grindstack.mesh.mesh_specimen`` on it in this process and prints the stage
timings, the mesh figures and the peak RSS (``resource.getrusage``) against the volume's
size. Then times fast-simplification beside pymeshlab's
``meshing_decimation_quadric_edge_collapse`` at the same target face count.

    PYTHONPATH=src python bench/bench_mesh.py [--threads 2] [--shape 250 1000 800] [--out /tmp/bench_mesh]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import time
from pathlib import Path

import numpy as np

SPACING_UM = (50.0, 40.0, 40.0)


def _shapes(shape):
    nz, ny, nx = shape
    sz, sy, sx = (s / 1000 for s in SPACING_UM)
    ext = np.array([nx * sx, ny * sy, nz * sz])  # mm, x y z
    rng = np.random.default_rng(7)
    ells = []
    for _ in range(4):
        c = ext * rng.uniform(0.25, 0.75, 3)
        r = ext * rng.uniform(0.12, 0.22, 3)
        ells.append(("ellipsoid", c, r))
    tubes = []
    for k in range(5):  # tubes along x at various y, z
        y = ext[1] * (0.15 + 0.17 * k)
        z = ext[2] * rng.uniform(0.3, 0.7)
        tubes.append(("tube", np.array([y, z]), 0.08 + 0.06 * k))
    return ells + tubes


def make_volume(shape) -> np.ndarray:
    """Smooth (1.5-voxel ramp) grey objects at 200 on a background of 20, uint8."""
    nz, ny, nx = shape
    sz, sy, sx = (s / 1000 for s in SPACING_UM)
    ramp = 1.5 * sx
    vol = np.full(shape, 20, np.uint8)
    y = (np.arange(ny) * sy)[:, None]
    x = (np.arange(nx) * sx)[None, :]
    for z0 in range(0, nz, 10):
        for k in range(z0, min(z0 + 10, nz)):
            z = k * sz
            best = np.full((ny, nx), -np.inf, np.float32)
            for kind, c, r in _shapes(shape):
                if kind == "ellipsoid":
                    dz = (z - c[2]) / r[2]
                    if abs(dz) > 1.2:
                        continue
                    f = np.sqrt(((x - c[0]) / r[0]) ** 2 + ((y - c[1]) / r[1]) ** 2 + dz**2)
                    d = (f - 1.0) * r.min()
                else:
                    d = np.sqrt((y - c[0]) ** 2 + (z - c[1]) ** 2 + 0 * x) - r
                np.maximum(best, (0.5 - d / ramp).astype(np.float32), out=best)
            vol[k] = np.round(20 + 180 * np.clip(best, 0, 1)).astype(np.uint8)
    return vol


def _child(shape, path):
    from grindstack.io import write_volume_tiff

    vol = make_volume(shape)
    write_volume_tiff(path, vol, SPACING_UM)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--shape", type=int, nargs=3, default=[250, 1000, 800])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_mesh"))
    ap.add_argument("--no-compare", action="store_true")
    args = ap.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    shape = tuple(args.shape)
    tif = out / "bench_volume.tif"
    t = time.perf_counter()
    if not tif.exists() or json.loads(
        (out / "shape.json").read_text() if (out / "shape.json").exists() else "[]"
    ) != list(shape):
        p = mp.get_context("spawn").Process(target=_child, args=(shape, tif))
        p.start()
        p.join()
        (out / "shape.json").write_text(json.dumps(list(shape)))
    print(f"volume {shape} uint8 ({np.prod(shape) / 1e6:.0f} MB) ready in {time.perf_counter() - t:.1f} s")
    thr = out / "threshold.json"
    thr.write_text(json.dumps({"threshold": 110}))

    import logging

    from grindstack.mesh import mesh_specimen

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    import pymeshlab  # noqa: F401  (libraries loaded before the baseline RSS)
    import skimage.measure  # noqa: F401

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t = time.perf_counter()
    cpu0 = time.process_time()
    stats = mesh_specimen(
        tif,
        thr,
        out_ply=out / "bench.ply",
        out_stl=out / "bench.stl",
        out_obj=out / "bench.obj",
        out_glb=out / "bench.glb",
        stats_json=out / "bench_stats.json",
        log=logging.getLogger("bench"),
    )
    total = time.perf_counter() - t
    cpu = time.process_time() - cpu0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    tm = stats["timings_s"]
    to_mesh = total - tm["export_s"]
    vol_mb = np.prod(shape) / 2**20
    mesh_mb = (
        stats["decimation"]["faces_before"] * 3 * 8 + stats["decimation"]["faces_before"] / 2 * 3 * 8
    ) / 2**20
    print(json.dumps({k: round(v, 2) for k, v in tm.items()}, indent=1))
    print(
        f"faces before decimation {stats['decimation']['faces_before']}, after {stats['faces']}; "
        f"watertight {stats['watertight']}, components {stats['components']}, decimator {stats['decimation']['decimator']}"
    )
    print(
        f"decimation deviation: mean {stats['decimation']['mean_mm'] * 1000:.1f} µm, "
        f"p95 {stats['decimation']['p95_mm'] * 1000:.1f} µm, max {stats['decimation']['max_mm'] * 1000:.1f} µm"
    )
    print(
        f"TIME volume file -> decimated mesh: {to_mesh:.1f} s wall (bar 30 s); with export {total:.1f} s wall, "
    )
    print(
        f"     {cpu:.1f} s CPU (user+sys of this process, all stages incl. export; the stage is single-threaded,"
    )
    print(f"     so wall ~ CPU on an idle machine); load average now {os.getloadavg()[0]:.1f}")
    print(
        f"PEAK RSS {rss:.0f} MiB (before the run {rss0:.0f} MiB); volume {vol_mb:.0f} MiB, full-res mesh "
        f"~{mesh_mb:.0f} MiB; bar 3 x volume + mesh = {3 * vol_mb + mesh_mb:.0f} MiB"
    )

    if not args.no_compare:
        import fast_simplification
        import pymeshlab

        from grindstack import mesh as M
        from grindstack.io import read_volume_tiff

        vol, sp = read_volume_tiff(tif)
        v, f = M.isosurface(vol, 110, tuple(s / 1000 for s in sp))
        del vol
        v, f = M.smooth_mesh(v, f)
        target = len(f) // 4
        t = time.perf_counter()
        c = time.process_time()
        fast_simplification.simplify(v, f.astype(np.int32), target_count=target)
        t_fast = time.perf_counter() - t
        c_fast = time.process_time() - c
        t = time.perf_counter()
        c = time.process_time()
        M.fast_simplify(v, f, target)
        t_slab = time.perf_counter() - t
        c_slab = time.process_time() - c
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(v, f.astype(np.int32)))
        t = time.perf_counter()
        c = time.process_time()
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=target)
        t_pml = time.perf_counter() - t
        c_pml = time.process_time() - c
        print(
            f"DECIMATION {len(f)} -> {target} faces: fast-simplification {t_fast:.1f} s wall / {c_fast:.1f} s CPU "
            f"(one pass), {t_slab:.1f} s wall / {c_slab:.1f} s CPU (grindstack.mesh.fast_simplify, bounded-memory "
            f"slabs of {M.FAST_PASS_FACES} faces), pymeshlab quadric edge collapse {t_pml:.1f} s wall / "
            f"{c_pml:.1f} s CPU; ratios to pymeshlab {t_fast / t_pml:.2f} / {t_slab / t_pml:.2f}"
        )


if __name__ == "__main__":
    main()
