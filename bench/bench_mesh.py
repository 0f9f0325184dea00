"""Benchmark of the mesh stage (not a test): memory and time of meshing an OME-Zarr volume
slab by slab.

Writes a uint8 volume (default 800 x 1200 x 1200 = 1.15 GB: a few smooth blobs and a tube
on a background of 20, 40 µm pixels, 50 µm slices) slab by slab as an OME-Zarr folder
(NGFF 0.4, levels 0 and 1, chunks 8 x 256 x 256), then runs ``grindstack.mesh.mesh_specimen``
on it in a child process and prints the stage timings, the mesh figures and the child's
peak RSS (``VmHWM``) against the volume's size (the ratio; the bar: well below 1). With
``--tif`` the same array is also written as a TIFF and meshed by the same entry (read
whole: the old path's memory) for comparison; the two stats must agree.

    PYTHONPATH=src python bench/bench_mesh.py [--shape 800 1200 1200] [--downsample 1] [--tif] [--out /tmp/bench_mesh]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

SPACING_UM = (50.0, 40.0, 40.0)
CHUNKS = (8, 256, 256)


def _blobs(shape):
    """A few ellipsoids (centre, radii in voxels) and one tube along x (y, z, radius)."""
    nz, ny, nx = shape
    rng = np.random.default_rng(7)
    ells = [(np.array(shape) * rng.uniform(0.25, 0.75, 3), np.array(shape) * rng.uniform(0.05, 0.09, 3))
            for _ in range(4)]
    return ells, (ny * 0.3, nz * 0.5, min(ny, nz) * 0.02)


def make_slab(shape, z0: int, z1: int) -> np.ndarray:
    """Slices ``z0:z1`` of the volume: smooth (1.5-voxel ramp) grey objects at 200 on 20, uint8."""
    nz, ny, nx = shape
    ells, (ty, tz, tr) = _blobs(shape)
    z = np.arange(z0, z1, dtype=np.float32)[:, None, None]
    y = np.arange(ny, dtype=np.float32)[None, :, None]
    x = np.arange(nx, dtype=np.float32)[None, None, :]
    best = np.full((z1 - z0, ny, nx), -np.inf, np.float32)
    for c, r in ells:
        if np.all(np.abs(z[:, 0, 0] - c[0]) > 1.3 * r[0]):
            continue
        f = np.sqrt(((z - c[0]) / r[0]) ** 2 + ((y - c[1]) / r[1]) ** 2 + ((x - c[2]) / r[2]) ** 2)
        np.maximum(best, 0.5 - (f - 1.0) * r.min() / 1.5, out=best)
    d = np.sqrt((y - ty) ** 2 + (z - tz) ** 2) - tr + 0 * x
    np.maximum(best, 0.5 - d / 1.5, out=best)
    return np.round(20 + 180 * np.clip(best, 0, 1)).astype(np.uint8)


def write_volume(path: Path, shape, tif: Path | None = None) -> None:
    """The volume as an OME-Zarr folder (levels 0 and 1), written 16 slices at a time (and,
    with ``tif``, as a volume TIFF too)."""
    import zarr

    from grindstack.imaging import block_mean

    g = zarr.open_group(str(path), mode="w", zarr_format=2)
    a0 = g.create_array("0", shape=shape, dtype="uint8", chunks=CHUNKS)
    a1 = g.create_array("1", shape=tuple(n // 2 for n in shape), dtype="uint8", chunks=CHUNKS)
    s0 = np.asarray(SPACING_UM)
    for z0 in range(0, shape[0], 16):
        slab = make_slab(shape, z0, min(z0 + 16, shape[0]))
        a0[z0 : z0 + len(slab)] = slab
        half = block_mean(slab, 2, dtype=np.float32)
        a1[z0 // 2 : z0 // 2 + len(half)] = np.rint(half).astype(np.uint8)
    g.attrs["multiscales"] = [{"version": "0.4", "axes": [{"name": a, "type": "space", "unit": "micrometer"}
                                                          for a in "zyx"],
                               "datasets": [{"path": "0", "coordinateTransformations": [
                                   {"type": "scale", "scale": s0.tolist()}]},
                                   {"path": "1", "coordinateTransformations": [
                                       {"type": "scale", "scale": (2 * s0).tolist()},
                                       {"type": "translation", "translation": (s0 / 2).tolist()}]}]}]
    if tif is not None:
        from grindstack.io import write_volume_tiff

        write_volume_tiff(tif, a0[...], SPACING_UM)


def _vm(key: str) -> float:
    """``VmHWM`` / ``VmRSS`` of this process in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _child(volume: Path, out: Path, downsample: int, queue) -> None:
    """Mesh ``volume`` (this process: the peak RSS is the mesh stage's own)."""
    import logging

    import pymeshlab  # noqa: F401  (libraries loaded before the baseline RSS)
    import skimage.measure  # noqa: F401

    from grindstack.mesh import mesh_specimen
    from grindstack.params import MeshParams

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    base = _vm("VmRSS")
    t = time.perf_counter()
    stats = mesh_specimen(volume, out / "threshold.json", MeshParams(downsample=downsample),
                          out_ply=out / "bench.ply", out_stl=out / "bench.stl", out_obj=out / "bench.obj",
                          out_glb=out / "bench.glb", stats_json=out / "bench_stats.json",
                          volume_json=out / "bench.json", qc_strict=False, log=logging.getLogger("bench"))
    queue.put({"base_mib": base, "peak_mib": _vm("VmHWM"), "wall_s": time.perf_counter() - t,
               "faces_before": stats["decimation"]["faces_before"], "faces": stats["faces"],
               "timings_s": stats["timings_s"], "stats": {k: stats[k] for k in ("volume_mm3", "area_mm2", "faces")}})


def measure(volume: Path, out: Path, downsample: int = 1) -> dict:
    """:func:`_child` in a spawned process; its report."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(volume, out, downsample, q))
    p.start()
    res = q.get()
    p.join()
    return res


def report(label: str, res: dict, vol_mib: float) -> None:
    grow = res["peak_mib"] - res["base_mib"]
    mesh_mib = res["faces_before"] * 36 / 2**20  # int64 faces + float64 vertices (~faces / 2)
    print(f"{label}: {res['wall_s']:.1f} s; faces {res['faces_before']} -> {res['faces']}; "
          f"peak RSS {res['peak_mib']:.0f} MiB (libraries {res['base_mib']:.0f} MiB, growth {grow:.0f} MiB); "
          f"volume {vol_mib:.0f} MiB: peak / volume {res['peak_mib'] / vol_mib:.2f}, growth / volume "
          f"{grow / vol_mib:.2f}; full-resolution mesh arrays ~{mesh_mib:.0f} MiB")
    print("  timings", json.dumps({k: round(v, 1) for k, v in res["timings_s"].items()}))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shape", type=int, nargs=3, default=[800, 1200, 1200])
    ap.add_argument("--downsample", type=int, default=1)
    ap.add_argument("--tif", action="store_true", help="also mesh the same array from a TIFF (read whole)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_mesh"))
    args = ap.parse_args()
    out, shape = args.out, tuple(args.shape)
    out.mkdir(parents=True, exist_ok=True)
    zarr_path, tif = out / "bench.ome.zarr", out / "bench.tif"
    t = time.perf_counter()
    if json.loads((out / "shape.json").read_text() if (out / "shape.json").exists() else "[]") != list(shape):
        write_volume(zarr_path, shape, tif if args.tif else None)
        (out / "shape.json").write_text(json.dumps(list(shape)))
    vol_mib = np.prod(shape) / 2**20
    print(f"volume {shape} uint8 ({vol_mib:.0f} MiB) ready in {time.perf_counter() - t:.1f} s")
    (out / "threshold.json").write_text(json.dumps({"threshold": 110}))
    (out / "bench.json").write_text(json.dumps({"z_factor": 1, "xy_factor": 1}))
    res = measure(zarr_path, out, args.downsample)
    report(f"OME-Zarr, slab by slab (downsample {args.downsample})", res, vol_mib)
    if args.tif and tif.exists():
        old = measure(tif, out, args.downsample)
        report(f"TIFF, read whole (downsample {args.downsample})", old, vol_mib)
        print("same mesh from both:", old["stats"] == res["stats"])


if __name__ == "__main__":
    main()
