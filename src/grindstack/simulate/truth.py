"""Reading what a simulation wrote, the test oracle: a run's truth (:func:`load_truth`: truth.json,
the fossil, the jitter), the registration a perfect method reports, the whole fossil, the
phantom's signed distance and true surface (:func:`truth_surface_mm`,
:func:`unsplit_truth_surface_mm`) and the retouch masks a careful user would paint on a
simulated run (:func:`truth_retouch_masks`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import ndimage

from grindstack import geometry
from grindstack.geometry import Rigid, warp_matrix_for_output
from grindstack.mesh import isosurface
from grindstack.params import RegisterParams
from grindstack.simulate.phantom import Placement, _RunGrid, phantom_from_json
from grindstack.simulate.runs import halo_mask, stray_grain_mask

# ============================================================================ reading truth


def read_jitter_tsv(path: Path) -> list[dict]:
    """Rows of ``jitter.tsv`` as dicts (``slice`` int, ``file`` str, floats)."""
    lines = Path(path).read_text().strip().splitlines()
    head = lines[0].split("\t")
    out = []
    for ln in lines[1:]:
        d = dict(zip(head, ln.split("\t"), strict=True))
        out.append({"slice": int(d["slice"]), "file": d["file"], "angle_deg": float(d["angle_deg"]),
                    "dx_px": float(d["dx_px"]), "dy_px": float(d["dy_px"])})
    return out


def load_truth(run_dir: Path) -> dict:
    """The truth of one run: ``truth.json``'s keys plus ``fossil`` (bool ``(n, H, W)``),
    ``scenario`` (``"demo"`` where truth.json has none), ``thin_tube_mask`` (scenario
    ``"tube"``: bool ``(n, H, W)``), ``jitter_rows`` (the rows of ``jitter.tsv``), ``jitters`` (the ``J_i`` as
    :class:`~grindstack.geometry.Rigid`) and ``run_dir``."""
    run_dir = Path(run_dir)
    tdir = run_dir / "truth"
    truth = json.loads((tdir / "truth.json").read_text())
    with np.load(tdir / "fossil.npz") as z:
        truth["fossil"] = z["fossil"]
    if (tdir / "thin_tube.npz").exists():
        with np.load(tdir / "thin_tube.npz") as z:
            truth["thin_tube_mask"] = z["tube"]
    truth.setdefault("scenario", "demo")
    rows = read_jitter_tsv(tdir / "jitter.tsv")
    c = ((truth["width"] - 1) / 2.0, (truth["height"] - 1) / 2.0)
    truth["jitter_rows"] = rows
    truth["jitters"] = [Rigid(r["angle_deg"], r["dx_px"], r["dy_px"], c) for r in rows]
    truth["run_dir"] = str(run_dir)
    return truth


def expected_registration(run_dir: Path, datum: int = RegisterParams.datum) -> list[Rigid]:
    """The registration a perfect method reports for the run: ``G_i = J_datum o J_i^-1``."""
    return geometry.registration_from_jitter(load_truth(run_dir)["jitters"], datum)


def load_whole_fossil(out_dir: Path) -> tuple[np.ndarray, int]:
    """``(mask (n_slices, H, W), first_part_slice)`` of ``out_dir/whole_fossil.npz``."""
    with np.load(Path(out_dir) / "whole_fossil.npz") as z:
        return z["fossil"], int(z["first_part_slice"])


# ----------------------------------------------------------------------------- demo retouch masks


def truth_retouch_masks(
    run_dir: Path,
    crop_box: tuple[int, int, int, int],
    *,
    datum: int = RegisterParams.datum,
    grain_dilate_px: int = 2,
) -> dict[str, np.ndarray]:
    """Retouch masks a careful user would paint on a simulated run, made from its truth.

    Red (erase) over every stray grain, dilated by ``grain_dilate_px`` for the defocus;
    green (brighten) over the fossil where the reduction halo bleaches it. The masks are in
    the registered, cropped frame: the datum photo (ideal frame moved by the datum's
    jitter ``J_datum``) cut to ``crop_box = (x0, y0, x1, y1)``. Returns ``{slice name:
    RGB uint8 mask}`` for the slices that need one (the demo ships these in
    ``retouch/demo_part/``).

    Parameters
    ----------
    run_dir : Path
        A simulated run (``out_dir/<run>``).
    crop_box : (int, int, int, int)
        ``(x0, y0, x1, y1)`` in px of the registered crop.
    datum : int
        The registration's datum slice.
    grain_dilate_px : int
        Dilation (px) of the stray grains' erase masks.
    """
    truth = load_truth(Path(run_dir))
    x0, y0, x1, y1 = (int(v) for v in crop_box)
    m = warp_matrix_for_output(truth["jitters"][datum], x0, y0)  # registered q -> ideal p, (x, y)
    rc = np.array([[m[1, 1], m[1, 0]], [m[0, 1], m[0, 0]]])  # the same map in (row, col)
    off = np.array([m[1, 2], m[0, 2]])
    shape = (y1 - y0, x1 - x0)

    def to_registered(ideal: np.ndarray) -> np.ndarray:
        return ndimage.affine_transform(ideal.astype(np.float32), rc, off, output_shape=shape, order=1) > 0.5

    masks = {}
    for k, name in enumerate(Path(f).stem for f in truth["files"]):
        erase = to_registered(stray_grain_mask(truth, k))
        brighten = to_registered(halo_mask(truth, k) & truth["fossil"][k])
        if grain_dilate_px and erase.any():
            erase = ndimage.binary_dilation(erase, iterations=grain_dilate_px)
        if not (erase.any() or brighten.any()):
            continue
        rgb = np.zeros(shape + (3,), np.uint8)
        rgb[brighten] = (0, 255, 0)
        rgb[erase] = (255, 0, 0)
        masks[name] = rgb
    return masks


# ----------------------------------------------------------------------------- true surface


def truth_sdf_px(run_dir: Path, z_oversample: int = 1) -> np.ndarray:
    """Signed distance (pixels, negative inside; float32 ``(n, H, W)``) of the phantom
    fossil on every slice plane of a simulated run, in the run's ideal frame. Its sign is
    exactly the run's ``truth/fossil.npz`` (a pixel is fossil where it is < 0).

    With ``z_oversample = m > 1`` it is sampled on ``m`` planes per slice, spread evenly
    over the slice's thickness (:func:`oversampled_planes`: ``n * m`` rows, row ``i`` at
    slice ``(i + 0.5) / m - 0.5``; for odd ``m`` slice ``k`` is row ``m * k + (m - 1) / 2``):
    a finer truth for thin parts that lie along the slices."""
    run_dir = Path(run_dir)
    truth = json.loads((run_dir / "truth" / "truth.json").read_text())
    sim = json.loads((run_dir.parent / "simulation.json").read_text())
    phantom = phantom_from_json(sim["phantom"])
    grid = _RunGrid(phantom, int(truth["width"]), int(truth["height"]), float(truth["pixel_size_um"]),
                    Placement.from_json(truth["placement"]))
    dz = float(truth["slice_spacing_um"]) / 1000.0
    first, step = int(truth["whole_planes"]["first"]), int(truth["whole_planes"]["step"])
    ks = oversampled_planes(int(truth["n_slices"]), z_oversample)
    return np.stack([grid.sdf_px((first + step * k) * dz) for k in ks])


def oversampled_planes(n: int, z_oversample: int = 1) -> np.ndarray:
    """Slice positions (in slices) of ``m = z_oversample`` planes per slice spread evenly
    over each of ``n`` slices' thickness: ``(i + 0.5) / m - 0.5`` for ``i < n * m`` (``m = 1``:
    the slices themselves), so a surface capped half a plane beyond the first and last
    row is capped at the stack's outer faces, half a slice out, as grindstack's meshes are."""
    m = max(1, int(z_oversample))
    return (np.arange(n * m) + 0.5) / m - 0.5


def truth_surface_mm(run_dir: Path, crop_box: tuple[int, int, int, int] | None = None, *,
                     datum: int = RegisterParams.datum, z_oversample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The true fossil surface of a simulated run as a mesh ``(verts mm, faces)``: the
    zero level of :func:`truth_sdf_px` by marching cubes (linear interpolation of the
    signed distance between voxel centres: sub-voxel accurate where the fossil is
    thicker than a voxel), capped at the first and last slice.

    With ``crop_box = (x0, y0, x1, y1)`` the vertices are in the frame of grindstack's
    meshes of the registered, cropped slices (``x = column * px``, ``y = row * px``,
    ``z = slice * dz``; the ideal frame moved by the datum's jitter ``J_datum``, minus the
    crop origin); without it, in the run's ideal frame.

    Parameters
    ----------
    run_dir : Path
        A simulated run (``out_dir/<run>``).
    crop_box : (int, int, int, int), optional
        ``(x0, y0, x1, y1)`` in px of the registered crop.
    datum : int
        The registration's datum slice.
    z_oversample : int
        Planes of the signed distance per slice (:func:`truth_sdf_px`; the caps lie half a
        slice beyond the first and last slice whatever it is).
    """
    run_dir = Path(run_dir)
    truth = load_truth(run_dir)
    px = float(truth["pixel_size_um"]) / 1000.0
    m = max(1, int(z_oversample))
    dz = float(truth["slice_spacing_um"]) / 1000.0
    sdf = truth_sdf_px(run_dir, m)
    v, f = isosurface(-sdf, 0.0, (dz / m, px, px), True, origin_mm_xyz=(0.0, 0.0, float(oversampled_planes(1, m)[0]) * dz))
    if crop_box is not None:
        m = truth["jitters"][datum].matrix().copy()
        m[:2, 2] -= np.asarray(crop_box[:2], float)
        xy = v[:, :2] / px
        v[:, :2] = (xy @ m[:2, :2].T + m[:2, 2]) * px
    return v, f


def unsplit_truth_surface_mm(out_dir: Path, crop_box: tuple[int, int, int, int] | None = None, *,
                             datum: int = RegisterParams.datum, z_oversample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The true surface of the whole, unsplit fossil of a simulated pair (or of a single
    run), as :func:`truth_surface_mm` gives it for one run, in the part's frame: part slice
    ``k`` at ``z = k * dz`` (the counterpart's planes at negative ``k``). With ``crop_box``
    in the frame of the part's registered, cropped slices (the part's datum jitter).

    Parameters
    ----------
    out_dir : Path
        A simulation's output folder.
    crop_box : (int, int, int, int), optional
        ``(x0, y0, x1, y1)`` in px of the part's registered crop.
    datum : int
        The part's registration datum slice.
    z_oversample : int
        Planes of the signed distance per slice spacing (see :func:`truth_surface_mm`).
    """
    out_dir = Path(out_dir)
    sim = json.loads((out_dir / "simulation.json").read_text())
    phantom = phantom_from_json(sim["phantom"])
    width, height = int(sim["width"]), int(sim["height"])
    px = float(sim["pixel_size_um"]) / 1000.0
    dz = float(sim["slice_spacing_um"]) / 1000.0
    first = int(sim["first_part_slice"])
    grid = _RunGrid(phantom, width, height, float(sim["pixel_size_um"]), None)
    m = max(1, int(z_oversample))
    planes = oversampled_planes(int(sim["n_slices"]), m)
    sdf = np.stack([grid.sdf_px(j * dz) for j in planes])
    v, f = isosurface(-sdf, 0.0, (dz / m, px, px), True, origin_mm_xyz=(0.0, 0.0, (first + planes[0]) * dz))
    if crop_box is not None:
        ref = "part" if sim["split"] == "pair" else "whole"
        m = load_truth(out_dir / ref)["jitters"][datum].matrix().copy()
        m[:2, 2] -= np.asarray(crop_box[:2], float)
        xy = v[:, :2] / px
        v[:, :2] = (xy @ m[:2, :2].T + m[:2, 2]) * px
    return v, f
