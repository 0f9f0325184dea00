"""Part/counterpart assembly: truth-based tests on a simulated split nodule, exact tests of
manual placements, outputs and errors."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pymeshlab
import pytest
from scipy.spatial import cKDTree
from skimage.transform import downscale_local_mean

from grindstack.assemble import assemble_parts
from grindstack.assemble.assembly import (
    _check_parts,
    _concatenated,
    _mesh_parts,
    _placement_kind,
    _placement_kinds,
    _vertex_colours,
)
from grindstack.assemble.auto import (
    _correction_in_pixels,
    _icp_improves,
    _in_plane_4x4,
    _rotation_angle_deg,
    _seam_band_mm,
)
from grindstack.assemble.faces import rescale_to_pixel_size, warp_image
from grindstack.assemble.join import (
    SeamField,
    _deepest_grid_slice,
    _first_slice_z_mm,
    _grid_to_part_rc,
    _interpolated_part_slice,
    _placed_box_voxels,
    _slab_weight,
    join_fields,
)
from grindstack.assemble.match import (
    _angle_peaks,
    _average_down_factor,
    _averaged_down,
    _column_mirror,
    _DepthFaces,
    _match_pixels,
    _second_peak_ratio,
    match_faces,
    seam_cross_section,
)
from grindstack.assemble.matrices import face_to_face_matrix, manual_matrix, match_parameters, transform_mesh
from grindstack.assemble.ncc import (
    _extrapolated_ncc,
    _extrapolation_grid,
    _ncc_of_centred,
    _refine,
    _refine_transform,
)
from grindstack.assemble.seams import (
    _fossil_bbox_mm,
    _joined_mesh_kwargs,
    _vertex_part_labels,
    join_seams_mesh,
)
from grindstack.io import (
    InputError,
    discover_slices,
    read_image,
    read_volume_tiff,
    registered_stack,
    write_image,
    write_volume_tiff,
)
from grindstack.mesh import mesh_stats, mesh_volume, point_surface_distances
from grindstack.meshio import export_mesh, read_glb, read_mesh
from grindstack.params import MeshParams, RegisterParams, VolumeParams
from grindstack.register.specimen import register_specimen
from grindstack.retouch import find_masks
from grindstack.simulate import simulate_run
from grindstack.simulate.truth import load_truth, truth_retouch_masks, unsplit_truth_surface_mm
from grindstack.volume.build import build_volume

PX_UM = 40.0
DZ_UM = 40.0
VOXEL_MM = 0.04
MESH = {"decimate_ratio": 1.0, "min_island_mm3": 0.01}  # the parts' meshes and the joined one


def _shift(x, y):
    m = np.eye(3)
    m[:2, 2] = [x, y]
    return m


def _crop_origin(run_dir: Path) -> tuple[float, float]:
    c = json.loads((run_dir / "reg" / "crop.json").read_text())
    return float(c["x0"]), float(c["y0"])


def true_match_px(pair: Path) -> np.ndarray:
    """Truth: counterpart registered pixel -> part registered pixel.

    ideal counterpart <- photo 0 (J_0^-1) <- registered (+ crop origin); ideal counterpart
    -> ideal part (simulator placement, mirror included); ideal part -> photo 0 (J_0) ->
    registered (- crop origin)."""
    tp, tc = load_truth(pair / "part"), load_truth(pair / "counterpart")
    pm = np.asarray(tc["placement"]["matrix_voxel"], float)
    p2 = np.eye(3)
    p2[:2, :2], p2[:2, 2] = pm[:2, :2], pm[:2, 3]
    op, oc = _crop_origin(pair / "part"), _crop_origin(pair / "counterpart")
    return (_shift(-op[0], -op[1]) @ tp["jitters"][0].matrix() @ p2 @ np.linalg.inv(tc["jitters"][0].matrix())
            @ _shift(*oc))


def _simulate_and_register(root: Path, **sim) -> None:
    """Simulate a split pair into ``root`` (40 µm pixels and slices, PNG) and register both
    runs (fiducial) into ``<root>/<run>/reg/``."""
    simulate_run(root, pixel_size_um=PX_UM, slice_spacing_um=DZ_UM, image_format="png", **sim)
    for run in ("part", "counterpart"):
        rd = root / run / "reg"
        register_specimen(discover_slices(root / run / "photos", order="ascending", allow_gaps=False), rd / "slices", params=RegisterParams(method="fiducial"),
                          transforms_tsv=rd / "transforms.tsv", crop_json=rd / "crop.json", drift_png=rd / "drift.png",
                          residual_png=rd / "residual.png")


def _mesh_run(rd: Path, pixel_size_um: float, truth_run: Path, masks: bool = True) -> Path:
    """Volume (with the retouch masks a careful user paints: stray grains erased, the
    fossil inside the bleaching halo brightened), threshold, mesh of one registered run."""
    paths, names, dropped = registered_stack(rd / "slices", rd / "transforms.tsv")
    found = None
    if masks:
        c = json.loads((rd / "crop.json").read_text())
        for name, rgb in truth_retouch_masks(truth_run, (c["x0"], c["y0"], c["x1"], c["y1"])).items():
            write_image(rd / "masks" / f"{name}.png", rgb)
        found = find_masks(rd / "masks", names, read_image(paths[0]).shape[:2])
    build_volume(paths, rd / "vol.tif", rd / "vol.nrrd", rd / "vol.json",
                 VolumeParams(invert=True, flatten_sigma_px=8 * PX_UM / pixel_size_um), pixel_size_um=pixel_size_um,
                 slice_spacing_um=DZ_UM, dropped_positions=dropped, masks=found)
    vol, spacing = read_volume_tiff(rd / "vol.tif")
    # This tests the assembly, not the threshold: the grey level above which lie as many voxels as
    # the run's true fossil has (Otsu puts the vignetted matrix above its threshold on this phantom).
    frac = load_truth(truth_run)["fossil"].sum() * (pixel_size_um / PX_UM) ** -2 / vol.size
    thr = float(np.quantile(vol, 1.0 - frac))
    v, f, _ = mesh_volume(vol, thr, spacing, MeshParams(**MESH))
    export_mesh(v, f, ply=rd / "mesh.ply")
    (rd / "threshold.json").write_text(json.dumps({"threshold": thr}))
    return rd / "mesh.ply"


def _part(name, rd, mesh, px, placement, colour=None):
    return {"name": name, "mesh_ply": mesh, "slices_dir": rd / "slices", "transforms_tsv": rd / "transforms.tsv",
            "pixel_size_um": px, "slice_spacing_um": DZ_UM, "placement": placement, "colour": colour,
            "volume_tif": rd / "vol.tif", "threshold_json": rd / "threshold.json"}


def _assemble(parts, out: Path, **kw):
    kw.setdefault("mesh_params", MESH)
    return assemble_parts(parts, out_glb=out / "merged.glb", out_ply=out / "merged.ply", out_stl=out / "merged.stl",
                          placement_json=out / "placement.json", parts_dir=out / "parts", **kw)


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """Simulated split pair, registered, meshed; plus a counterpart copy at twice the pixel size."""
    root = tmp_path_factory.mktemp("pair")
    _simulate_and_register(root, seed=7, n_slices=28, height=200, width=240)
    meshes = {run: _mesh_run(root / run / "reg", PX_UM, root / run) for run in ("part", "counterpart")}
    # the counterpart at 80 µm: its registered slices averaged down 2x (pixel j = original 2j + 0.5)
    src, dst = root / "counterpart" / "reg", root / "counterpart80" / "reg"
    (dst / "slices").mkdir(parents=True)
    shutil.copy(src / "transforms.tsv", dst / "transforms.tsv")
    for p in sorted((src / "slices").glob("*.png")):
        a = read_image(p).astype(np.float32)
        h, w = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
        write_image(dst / "slices" / p.name, np.rint(downscale_local_mean(a[:h, :w], (2, 2, 1))).astype(np.uint8))
    meshes["counterpart80"] = _mesh_run(dst, 2 * PX_UM, root / "counterpart", masks=False)
    parts = [_part("part", root / "part" / "reg", meshes["part"], PX_UM, "identity"),
             _part("counterpart", root / "counterpart" / "reg", meshes["counterpart"], PX_UM, "auto")]
    doc = _assemble(parts, root / "asm")
    return {"root": root, "meshes": meshes, "doc": doc, "out": root / "asm", "truth_px": true_match_px(root)}


def _placed_2d_px(matrix_mm, px_ref_mm, px_part_mm):
    m = np.asarray(matrix_mm, float)
    out = np.eye(3)
    out[:2, :2] = m[:2, :2] * px_part_mm / px_ref_mm
    out[:2, 2] = m[:2, 3] / px_ref_mm
    return out


def _errors(est, truth, shape_hw):
    h, w = shape_hw
    yy, xx = np.mgrid[0:h:4, 0:w:4]
    q = np.stack([xx.ravel(), yy.ravel(), np.ones(xx.size)])
    d = np.linalg.norm((est @ q - truth @ q)[:2], axis=0)
    da = match_parameters(est, 1.0)["angle_deg"] - match_parameters(truth, 1.0)["angle_deg"]
    return float(d.max()), float(abs((da + 180) % 360 - 180))


# ----------------------------------------------------------------------------- automatic placement


def test_auto_placement_matches_truth(pair):
    rec = pair["doc"]["parts"][1]
    shape = read_image(pair["root"] / "counterpart/reg/slices/slice_0001.png").shape[:2]
    est = _placed_2d_px(rec["matrix_mm"], VOXEL_MM, VOXEL_MM)  # final placement (ICP included if applied)
    err_px, err_deg = _errors(est, pair["truth_px"], shape)
    assert err_px < 1.0 and err_deg < 0.3, (err_px, err_deg)
    err_px2, err_deg2 = _errors(np.asarray(rec["match_2d"]["matrix_px"]), pair["truth_px"], shape)
    assert err_px2 < 1.0 and err_deg2 < 0.3
    # turned over, face to face: z' = -z - dz (gap 0), proper rotation
    m = np.asarray(rec["matrix_mm"])
    assert m[2, 2] == -1.0 and m[2, 3] == pytest.approx(-DZ_UM / 1000.0)
    assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)
    assert rec["quality"]["ncc"] > 0.5 and rec["quality"]["second_peak_ratio"] < 0.9 and not rec["quality"]["weak"]
    assert np.isfinite(rec["seam"]["mismatch_mm"])
    # the seam's cross-sections: the record is seam_cross_section of the two first faces at
    # the match; it covers the true fossil of the split face (measured: union 2.82 mm² for
    # 2.05 true: Otsu takes in some vignetted matrix, see the threshold note in _mesh_run);
    # and it is least at the match: the same faces 3 px off in any direction have more
    # fossil on one face only (measured 1.33 mm² at the match, 1.56 .. 1.89 at 3 px, 2.47 ..
    # 2.52 at 6 px)
    cross = rec["seam"]["cross_section"]
    true_mm2 = load_truth(pair["root"] / "part")["fossil"][0].sum() * VOXEL_MM**2
    faces = [read_image(sorted((pair["root"] / run / "reg" / "slices").glob("*.png"))[0]) for run in ("part", "counterpart")]

    def xor_at(dx, dy):
        m = np.asarray(rec["match_2d"]["matrix_px"], float) + [[0, 0, dx], [0, 0, dy], [0, 0, 0]]
        return seam_cross_section(*faces, m, reference_pixel_size_um=PX_UM, part_pixel_size_um=PX_UM)["xor_mm2"]
    assert cross["xor_mm2"] == pytest.approx(xor_at(0, 0), rel=1e-9)
    assert 0.9 * true_mm2 < cross["union_mm2"] < 1.6 * true_mm2, (cross, true_mm2)
    for dx, dy in ((3, 0), (-3, 0), (0, 3), (0, -3)):
        assert xor_at(dx, dy) > 1.1 * cross["xor_mm2"], (dx, dy, xor_at(dx, dy), cross)
    assert min(xor_at(6, 0), xor_at(0, 6)) > 1.5 * cross["xor_mm2"]


def test_merged_mesh_matches_unsplit_truth(pair):
    """The merged model against the true surface of the unsplit fossil (the phantom's
    signed distance on all the nodule's planes, in the part's registered frame): mean
    distance below one voxel both ways, every point counted (the runs are retouched as a
    user would: stray grains erased, the fossil in the bleaching halo brightened)."""
    root = pair["root"]
    c = json.loads((root / "part" / "reg" / "crop.json").read_text())
    vt, ft = unsplit_truth_surface_mm(root, (c["x0"], c["y0"], c["x1"], c["y1"]))
    vm, fm = read_mesh(pair["out"] / "merged.ply")
    d_mt = point_surface_distances(vm, vt, ft)
    d_tm = point_surface_distances(vt, vm, fm)
    assert d_mt.mean() < VOXEL_MM and d_tm.mean() < VOXEL_MM, (d_mt.mean() / VOXEL_MM, d_tm.mean() / VOXEL_MM)
    assert np.percentile(d_mt, 95) < 3 * VOXEL_MM and np.percentile(d_tm, 95) < 3 * VOXEL_MM
    # the measure sees a misplacement: the placed counterpart moved by 3 px (0.12 mm) fails it
    vc, _ = read_mesh(Path(pair["doc"]["parts"][1]["placed_ply"]))
    moved = vc.copy()
    moved[:, 0] += 3 * VOXEL_MM
    assert point_surface_distances(moved, vt, ft).mean() > 1.5 * point_surface_distances(vc, vt, ft).mean()
    assert point_surface_distances(moved, vt, ft).mean() > VOXEL_MM


def test_merged_pair_fidelity(pair):
    """Issue #28, the seam join: the merged model against the unsplit fossil's own signed
    distance (three planes per slice), area-weighted both ways (grindstack.fidelity), in px:
    the issue's targets for a pair, mean <= 0.8 px both ways and <= 1 % of the true surface
    farther than 3 px (measured 2026-12-23: 0.32 / 0.43 px, 0.83 %), and no piece off the
    fossil."""
    from grindstack.fidelity import compare_surfaces

    root = pair["root"]
    c = json.loads((root / "part" / "reg" / "crop.json").read_text())
    vt, ft = unsplit_truth_surface_mm(root, (c["x0"], c["y0"], c["x1"], c["y1"]), z_oversample=3)
    r = compare_surfaces(*read_mesh(pair["out"] / "merged.ply"), vt, ft, VOXEL_MM)
    assert r["mesh_to_truth"]["mean_px"] <= 0.8 and r["truth_to_mesh"]["mean_px"] <= 0.8, r
    assert r["truth_to_mesh"]["far_share"] <= 0.01 and r["far_pieces"] == 0, r


def _signed_distances(points, verts, faces):
    """Signed distance (mm) of points to a closed, outward-oriented surface: negative inside
    (pymeshlab, sign from the normal at the closest point)."""
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.ascontiguousarray(points, np.float64)))
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(verts, np.float64), face_matrix=np.asarray(faces, np.int32)))
    ms.compute_scalar_by_distance_from_another_mesh_per_vertex(measuremesh=0, refmesh=1, signeddist=True,
                                                               maxdist=pymeshlab.PercentageValue(100))
    return np.asarray(ms.mesh(0).vertex_scalar_array(), np.float64)


def _centroids_normals(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(n, axis=1)
    return (a + b + c) / 3.0, n / np.maximum(2 * area, 1e-30)[:, None], area


def test_merged_model_is_one_closed_surface(pair):
    """Issue 14 item 7: the halves are joined at the split, not capped face to face. Against
    the unsplit fossil's truth: the merged model is one closed surface, has (almost) no
    faces inside the fossil at the split, its volume is the fossil's, and its area is the
    halves' less the caps that faced each other (both faces' fossil, twice); the placed
    halves concatenated (each capped at its first ground slice) fail the same measures."""
    root, doc, out = pair["root"], pair["doc"], pair["out"]
    c = json.loads((root / "part" / "reg" / "crop.json").read_text())
    vt, ft = unsplit_truth_surface_mm(root, (c["x0"], c["y0"], c["x1"], c["y1"]))
    truth = mesh_stats(vt, ft)
    vm, fm = read_mesh(out / "merged.ply")
    merged = mesh_stats(vm, fm)
    assert merged["watertight"] and merged["boundary_edges"] == 0 and merged["non_manifold_edges"] == 0
    assert doc["merged"]["joined"] and doc["merged"]["watertight"]
    assert doc["merged"]["area_mm2"] == pytest.approx(merged["area_mm2"], rel=1e-3)
    # the placed halves as they are: each capped at the split
    halves = [read_mesh(Path(p["placed_ply"])) for p in doc["parts"]]
    vc = np.concatenate([v for v, _ in halves])
    fc = np.concatenate([halves[0][1], halves[1][1] + len(halves[0][0])])
    flat = mesh_stats(vc, fc)
    seam = doc["merged"]["join"]["seams"][0]
    z_split = seam["z_split_mm"]
    assert z_split == pytest.approx(-DZ_UM / 2000.0)

    def inside_at_split(v, f):
        """Area (mm²) of faces within a voxel of the split whose centroid lies more than a
        voxel inside the unsplit fossil."""
        cen, _, area = _centroids_normals(v, f)
        near = np.abs(cen[:, 2] - z_split) < VOXEL_MM
        sd = _signed_distances(cen[near], vt, ft)
        return float(area[near][sd < -VOXEL_MM].sum())

    inside_flat, inside_merged = inside_at_split(vc, fc), inside_at_split(vm, fm)
    removed = doc["merged"]["cap_area_removed_mm2"]
    # measured: truth 21.47 mm², 1.118 mm³; merged 19.48 mm², 1.111 mm³; concatenated 21.98 mm², 1.064 mm³;
    # inside at the split: merged 0.096 mm² (where a half's own first slice misses fossil that the truth
    # has), concatenated 1.78 mm²; caps removed 2.58 mm², fossil on both faces 1.376 mm²
    # the concatenated halves have their two caps inside the fossil; the merged model has not
    assert inside_flat > 0.5 * removed > 0
    assert inside_merged < 0.1 * inside_flat
    # volume: the fossil's (the halves' own meshes miss part of the slab between the first slices;
    # concatenated 1.064 mm³ at the plain threshold, 1.105 mm³ with mesh.tube_level, which meshes the
    # shell's thin wall where the threshold breaks it)
    assert merged["volume_mm3"] == pytest.approx(truth["volume_mm3"], rel=0.03)
    assert flat["volume_mm3"] < 0.99 * truth["volume_mm3"]
    # area: the halves' less the caps that faced each other, two per pixel of fossil on both faces
    assert flat["area_mm2"] - merged["area_mm2"] == pytest.approx(removed, rel=0.1)
    assert removed == pytest.approx(2 * seam["fossil_on_both_faces_mm2"], rel=0.15)
    assert doc["merged"]["cap_area_kept_mm2"] == pytest.approx(
        seam["fossil_on_reference_face_only_mm2"] + seam["fossil_on_part_face_only_mm2"], rel=0.3)
    js = json.loads((out / "placement.json").read_text())
    assert js["merged"]["watertight"] and js["merged"]["cap_area_removed_mm2"] == pytest.approx(removed)


def _disc_volume(n, shape, centre, radius):
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    disc = (xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 <= radius**2
    return np.repeat(disc[None], n, axis=0).astype(np.uint8) * 255


@pytest.mark.parametrize("gap_mm", [0.0, 0.1])
def test_join_known_answer(tmp_path, gap_mm):
    """Two cylinders meeting at a split: the reference's of radius 20 px, the counterpart's of
    radius 12 px, mirrored and turned by 30 degrees onto it (concentric), ``gap_mm`` apart.
    Where both faces show the fossil (the 12 px disc) the halves are joined (no faces
    inside), the annulus between 12 and 20 px keeps its cap (only the reference has fossil
    there, closed midway across the split); the volume is the halves' plus the gap filled."""
    n, shape, R, r = 10, (64, 72), 20.0, 12.0
    cref, ccp = np.array([33.0, 30.0]), np.array([40.0, 34.0])
    spacing = (DZ_UM, PX_UM, PX_UM)
    parts, meshes = [], []
    for name, centre, radius in (("ref", cref, R), ("cp", ccp, r)):
        vol = _disc_volume(n, shape, centre, radius)
        write_volume_tiff(tmp_path / f"{name}.tif", vol, spacing)
        v, f, _ = mesh_volume(vol, 127, spacing, MeshParams(smooth_method="none", decimate_ratio=1.0))
        parts.append({"volume_tif": tmp_path / f"{name}.tif", "threshold": 127})
        meshes.append((v, f))
    a = np.deg2rad(30.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ np.diag([-1.0, 1.0])
    match = np.eye(3)
    match[:2, :2], match[:2, 2] = rot, cref - rot @ ccp
    m = face_to_face_matrix(match, ref_pixel_size_um=PX_UM, part_pixel_size_um=PX_UM, ref_slice_spacing_um=DZ_UM,
                            part_slice_spacing_um=DZ_UM, gap_mm=gap_mm)
    own = {0: meshes[0], 1: transform_mesh(*meshes[1], m)}
    v, f, labels, rep = join_seams_mesh(parts[0], "ref", [(1, parts[1], "cp", m)], own,
                                        mesh_params={"smooth_method": "none", "decimate_ratio": 1.0},
                                        log=logging.getLogger("test"))
    st = rep["stats"]
    assert st["watertight"] and st["components"] == 1
    dz, px = DZ_UM / 1000.0, PX_UM / 1000.0
    seam = rep["seams"][0]
    assert seam["z_first_slices_mm"] == pytest.approx([0.0, -dz - gap_mm])
    assert seam["gap_filled_mm"] == pytest.approx(gap_mm)
    # known areas of the two faces' fossil: the 12 px disc on both, the annulus on the reference's only
    assert seam["fossil_on_both_faces_mm2"] == pytest.approx(np.pi * r**2 * px**2, rel=0.04)
    assert seam["fossil_on_reference_face_only_mm2"] == pytest.approx(np.pi * (R**2 - r**2) * px**2, rel=0.04)
    assert seam["fossil_on_part_face_only_mm2"] < 0.02 * seam["fossil_on_both_faces_mm2"]
    cen, nrm, area = _centroids_normals(v, f)
    rho = np.hypot(cen[:, 0] - cref[0] * px, cen[:, 1] - cref[1] * px)
    between = (cen[:, 2] < -0.25 * dz) & (cen[:, 2] > -0.75 * dz - gap_mm)
    # nothing inside the 12 px cylinder across the split
    assert not np.any(between & (rho < (r - 1.5) * px))
    # the annulus' cap, midway between the two first slices, facing down
    cap = between & (rho > (r + 1.5) * px) & (rho < (R - 1.5) * px) & (nrm[:, 2] < -0.9)
    assert np.allclose(cen[cap, 2], -(dz + gap_mm) / 2, atol=0.05 * dz)  # measured within 0.005 dz
    ring = np.pi * ((R - 1.5) ** 2 - (r + 1.5) ** 2) * px**2
    assert area[cap].sum() == pytest.approx(ring, rel=0.08)
    # the volume: both halves plus the gap filled (the disc over the gap, the annulus over half of it)
    vols = [mesh_stats(*mm)["volume_mm3"] for mm in meshes]
    expect = sum(vols) + seam["fossil_on_both_faces_mm2"] * gap_mm + seam["fossil_on_reference_face_only_mm2"] * gap_mm / 2
    assert st["volume_mm3"] == pytest.approx(expect, rel=0.01)
    # the caps that faced each other are not in the model: the area is the halves' less two 12 px discs
    areas = [mesh_stats(*mm)["area_mm2"] for mm in meshes]
    assert rep["seams"][0]["cap_area_removed_mm2"] == pytest.approx(2 * np.pi * r**2 * px**2, rel=0.08)
    if gap_mm == 0:
        assert st["area_mm2"] == pytest.approx(sum(areas) - seam["cap_area_removed_mm2"], rel=0.02)
    # every vertex belongs to a part: the reference above the split, the counterpart below
    assert set(np.unique(labels)) == {0, 1}
    assert np.all(labels[v[:, 2] > seam["z_split_mm"]] == 0) and np.all(labels[v[:, 2] < seam["z_split_mm"]] == 1)


def test_join_rejects_overlapping_halves(tmp_path):
    """A placement that puts the counterpart into the reference (not face to face) is an error."""
    vol = _disc_volume(6, (40, 40), (20.0, 20.0), 10.0)
    write_volume_tiff(tmp_path / "a.tif", vol, (DZ_UM, PX_UM, PX_UM))
    part = {"volume_tif": tmp_path / "a.tif", "threshold": 127}
    v, f, _ = mesh_volume(vol, 127, (DZ_UM, PX_UM, PX_UM), MeshParams(smooth_method="none", decimate_ratio=1.0))
    m = np.diag([-1.0, 1.0, -1.0, 1.0])
    m[2, 3] = 0.1  # its first slice 0.1 mm into the reference
    with pytest.raises(InputError, match="face to face"):
        join_seams_mesh(part, "a", [(1, part, "b", m)], {0: (v, f), 1: (v, f)}, mesh_params={},
                        log=logging.getLogger("test"))
    m = manual_matrix("none", [0, 90, 0])
    with pytest.raises(InputError, match="face-to-face"):
        join_seams_mesh(part, "a", [(1, part, "b", m)], {0: (v, f), 1: (v, f)}, mesh_params={},
                        log=logging.getLogger("test"))


def test_faces_extrapolated_to_the_split(tmp_path):
    """A pair whose fossil changes smoothly from slice to slice (60 slices): the two first
    slices lie one slice spacing apart across the split, with translucent ghosts on
    opposite sides; extrapolated with the next slices to a common plane (e fitted near 0.9
    slices: half a spacing to the split plus the ghosts' depth) they match within a small
    fraction of the bar (measured 0.11 px, 0.025 deg)."""
    root = tmp_path / "pair60"
    _simulate_and_register(root, seed=3, n_slices=60, height=240, width=300)
    first = {}
    for run in ("part", "counterpart"):
        rd = root / run / "reg"
        paths, _, _ = registered_stack(rd / "slices", rd / "transforms.tsv")
        first[run] = (read_image(paths[0]), read_image(paths[1]))
    truth = true_match_px(root)
    (a, a1), (b, b1) = first["part"], first["counterpart"]
    m = match_faces(a, b, reference_pixel_size_um=PX_UM, part_pixel_size_um=PX_UM, reference_next_rgb=a1,
                    part_next_rgb=b1)
    assert 0.5 < m.extrapolation_slices < 1.5 and m.depth_consistency >= 0.05
    err_px, err_deg = _errors(m.matrix_px, truth, b.shape[:2])
    assert err_px < 0.5 and err_deg < 0.1, (err_px, err_deg)
    # without the next slices the first slices are matched as they are (e = 0); on this pair
    # that is much worse (measured 3.3 px, 1.3 deg): the extrapolation is what makes it right
    m0 = match_faces(a, b, reference_pixel_size_um=PX_UM, part_pixel_size_um=PX_UM)
    assert m0.extrapolation_slices == 0.0 and not np.isfinite(m0.depth_consistency)
    assert _errors(m0.matrix_px, truth, b.shape[:2])[0] > 2 * err_px


def test_full_circle_rotation(pair):
    """The counterpart block may be mounted at any angle: rotate its face by 137 degrees."""
    root = pair["root"]
    a = read_image(root / "part/reg/slices/slice_0001.png")
    b = read_image(root / "counterpart/reg/slices/slice_0001.png")
    h, w = b.shape[:2]
    big = int(np.ceil(np.hypot(h, w))) + 2
    ang = np.deg2rad(137.0)
    r = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    rot = np.eye(3)  # original counterpart pixel -> rotated canvas pixel
    rot[:2, :2] = r
    rot[:2, 2] = np.array([(big - 1) / 2] * 2) - r @ np.array([(w - 1) / 2, (h - 1) / 2])
    inv = np.linalg.inv(rot)
    turned = np.stack([warp_image(b[:, :, c].astype(np.float32), inv, (big, big), order=1) for c in range(3)], axis=2)
    turned = np.clip(np.rint(turned), 0, 255).astype(np.uint8)
    m = match_faces(a, turned, reference_pixel_size_um=PX_UM, part_pixel_size_um=PX_UM)
    err_px, err_deg = _errors(m.matrix_px @ rot, pair["truth_px"], (h, w))
    assert err_px < 1.0 and err_deg < 0.3, (err_px, err_deg)


def test_counterpart_at_twice_the_pixel_size(pair, tmp_path):
    root = pair["root"]
    parts = [_part("part", root / "part" / "reg", pair["meshes"]["part"], PX_UM, "identity"),
             _part("cp80", root / "counterpart80" / "reg", pair["meshes"]["counterpart80"], 2 * PX_UM, "auto")]
    doc = _assemble(parts, tmp_path / "asm", icp_refine=False)
    rec = doc["parts"][1]
    assert rec["match_2d"]["scale"] == pytest.approx(2.0)
    est = _placed_2d_px(rec["matrix_mm"], VOXEL_MM, 2 * VOXEL_MM)  # 80 µm pixel -> part pixel
    truth = pair["truth_px"] @ np.array([[2, 0, 0.5], [0, 2, 0.5], [0, 0, 1.0]])
    shape = read_image(root / "counterpart80/reg/slices/slice_0001.png").shape[:2]
    err_px, err_deg = _errors(est, truth, shape)
    assert err_px < 1.0 and err_deg < 0.3, (err_px, err_deg)
    # the placed 80 µm counterpart lands where the 40 µm one does
    v80, _ = read_mesh(Path(rec["placed_ply"]))
    v40, _ = read_mesh(Path(pair["doc"]["parts"][1]["placed_ply"]))
    d, _ = cKDTree(v40).query(v80)
    assert np.median(d) < 2 * VOXEL_MM
    # joined at the split on the reference's 40 µm grid: one closed surface, volume as at 40 µm
    assert doc["merged"]["joined"] and doc["merged"]["watertight"]
    assert doc["merged"]["volume_mm3"] == pytest.approx(pair["doc"]["merged"]["volume_mm3"], rel=0.05)


def test_rescale_mapping_is_pixel_edge_aligned():
    yy, xx = np.mgrid[0:41, 0:53]
    img = np.exp(-((xx - 20.3) ** 2 + (yy - 10.6) ** 2) / 18.0)
    out, m = rescale_to_pixel_size(img, 40.0, 100.0)
    y, x = np.mgrid[0 : out.shape[0], 0 : out.shape[1]]
    centroid = [(out * x).sum() / out.sum(), (out * y).sum() / out.sum()]
    assert np.allclose(centroid, (m @ [20.3, 10.6, 1.0])[:2], atol=0.02)


# ----------------------------------------------------------------------------- outputs


def test_outputs(pair):
    out, doc = pair["out"], pair["doc"]
    gltf, parts = read_glb(out / "merged.glb")
    assert len(gltf["meshes"]) == 2 and len(gltf["materials"]) == 2
    assert [p.name for p in parts] == ["part", "counterpart"]
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(out / "merged.ply"))
    colours = np.round(ms.current_mesh().vertex_color_matrix()[:, :3] * 255).astype(int)
    kinds = {tuple(c) for c in colours}
    assert len(kinds) == 2
    ms.load_new_mesh(str(out / "merged.stl"))
    assert ms.current_mesh().face_number() == doc["faces"] == doc["merged"]["faces"]
    assert sum(len(p.faces) for p in parts) == doc["faces"]  # the .glb: the merged model split by part
    placed = sorted((out / "parts").glob("*.ply"))
    assert [p.name for p in placed] == ["00_part.ply", "01_counterpart.ply"]
    v1, f1 = read_mesh(placed[1])
    v0, f0 = read_mesh(pair["meshes"]["counterpart"])
    m = np.asarray(doc["parts"][1]["matrix_mm"])
    assert np.allclose(v1, v0 @ m[:3, :3].T + m[:3, 3], atol=1e-4)
    js = json.loads((out / "placement.json").read_text())
    assert js["parts"][0]["placement"] == "identity" and js["parts"][1]["placement"] == "auto"
    for key in ("match_2d", "quality", "seam", "icp", "matrix_mm", "colour"):
        assert key in js["parts"][1]
    assert js["parts"][0]["colour"] != js["parts"][1]["colour"]


# ----------------------------------------------------------------------------- manual placement


def _box_mesh(path: Path):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 0], [0, 0, 3], [1, 0, 3], [1, 2, 3], [0, 2, 3]], float)
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5],
                  [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    export_mesh(v, f, ply=path)
    return v, f


def test_manual_matrix_order():
    # mirror x, then 90 deg about x (y -> z), then 90 deg about z (x -> y), then translate
    m = manual_matrix("x", [90, 0, 90], [1, 2, 3])
    p = np.array([1.0, 2.0, 3.0, 1.0])
    # mirror: (-1, 2, 3); Rx(90): (x, -z, y) = (-1, -3, 2); Rz(90): (-y, x, z) = (3, -1, 2); + t
    assert np.allclose(m @ p, [4.0, 1.0, 5.0, 1.0])
    assert np.allclose(manual_matrix(), np.eye(4))
    with pytest.raises(InputError, match="mirror"):
        manual_matrix("w")


def test_manual_placement_exact(tmp_path):
    va, _ = _box_mesh(tmp_path / "a.ply")
    vb, fb = _box_mesh(tmp_path / "b.ply")
    pl = {"mirror": "x", "rotate_deg": [0, 0, 90], "translate_mm": [10, 0, -1]}
    parts = [_part("a", tmp_path, tmp_path / "a.ply", 40.0, "identity", [1, 0, 0]),
             _part("b", tmp_path, tmp_path / "b.ply", 40.0, pl)]
    doc = _assemble(parts, tmp_path / "out")
    v, f = read_mesh(tmp_path / "out" / "parts" / "01_b.ply")
    # mirror x: (-x, y, z); Rz 90: (-y, -x, z); + (10, 0, -1)
    expect = np.column_stack([10 - vb[:, 1], -vb[:, 0], vb[:, 2] - 1])
    d, _ = cKDTree(expect).query(v)
    assert d.max() < 1e-5
    assert np.allclose(doc["parts"][1]["matrix_mm"], manual_matrix(**pl))
    # mirrored -> re-wound: the box keeps a positive enclosed volume (outward normals)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0 == pytest.approx(6.0, rel=1e-4)
    assert doc["parts"][0]["colour"] == [1.0, 0.0, 0.0]
    va2, _ = read_mesh(tmp_path / "out" / "parts" / "00_a.ply")
    assert np.allclose(np.sort(va2, axis=0), np.sort(va, axis=0), atol=1e-5)


# ----------------------------------------------------------------------------- errors and warnings


def test_missing_part_is_named(tmp_path):
    _box_mesh(tmp_path / "a.ply")
    parts = [_part("a", tmp_path, tmp_path / "a.ply", 40.0, "identity"),
             _part("lost_half", tmp_path, tmp_path / "nope.ply", 40.0, "identity")]
    with pytest.raises(InputError, match="lost_half"):
        _assemble(parts, tmp_path / "out")
    _box_mesh(tmp_path / "b.ply")
    parts[1] = _part("no_slices", tmp_path / "missing", tmp_path / "b.ply", 40.0, "auto")
    with pytest.raises(InputError, match="no_slices"):
        _assemble(parts, tmp_path / "out")
    parts[0] = _part("first", tmp_path, tmp_path / "a.ply", 40.0, "auto")
    with pytest.raises(InputError, match="first"):
        _assemble(parts, tmp_path / "out")


def test_weak_match_warns(pair, tmp_path, caplog):
    root = pair["root"]
    rd = tmp_path / "reg"
    (rd / "slices").mkdir(parents=True)
    shutil.copy(root / "counterpart/reg/transforms.tsv", rd / "transforms.tsv")
    rng = np.random.default_rng(3)
    names = [ln.split("\t")[1] for ln in (rd / "transforms.tsv").read_text().splitlines()[1:]]
    noise = rng.integers(90, 200, (120, 150, 3)).astype(np.uint8)
    for nm in names:
        write_image(rd / "slices" / f"{nm}.png", noise)
    parts = [_part("part", root / "part" / "reg", pair["meshes"]["part"], PX_UM, "identity"),
             _part("stranger", rd, pair["meshes"]["counterpart"], PX_UM, "auto")]
    with caplog.at_level(logging.WARNING, logger="grindstack.assemble"):
        doc = _assemble(parts, tmp_path / "out", icp_refine=False, join_seams=False)
    assert doc["parts"][1]["quality"]["weak"]
    assert any("weak" in r.getMessage() and "stranger" in r.getMessage() for r in caplog.records)


# ----------------------------------------------------------------------------- the named steps, known answers


def _blobs(h, w, centres, sigma_px=4.0):
    """Sum of unit Gaussian blobs (``sigma_px``) at ``centres`` ``(x, y)``, on an ``(h, w)`` grid."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    return sum(np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma_px**2)) for cx, cy in centres)


def test_match_faces_recovers_a_known_placement():
    """Two synthetic split faces: the counterpart's first slice is the reference's seen from
    the other side (mirrored), turned by 35 degrees and shifted; the match recovers that
    placement to a small fraction of a pixel over the counterpart's face (measured 0.13 px,
    0.03 deg; the part is resampled from the rounded reference, so not exactly its copy)."""
    rng = np.random.default_rng(11)
    h, w = 150, 170
    centres = rng.uniform([20, 20], [w - 20, h - 20], (12, 2))
    grey = 210.0 - 120.0 * np.clip(_blobs(h, w, centres, 5.0), 0, 1)  # dark calcite on a pale matrix
    ref = np.clip(np.rint(np.stack([grey, 0.9 * grey, 0.8 * grey], axis=2)), 1, 255).astype(np.uint8)
    a = np.deg2rad(35.0)
    lin = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ np.diag([-1.0, 1.0])
    hp, wp = 76, 84
    truth = np.eye(3)  # counterpart pixel -> reference pixel (mirror included)
    truth[:2, :2] = lin
    truth[:2, 2] = np.array([(w - 1) / 2, (h - 1) / 2]) - lin @ np.array([(wp - 1) / 2, (hp - 1) / 2]) + [3.3, -2.6]
    part = np.stack([warp_image(ref[:, :, c].astype(np.float32), truth, (hp, wp), order=3) for c in range(3)], axis=2)
    part = np.clip(np.rint(part), 1, 255).astype(np.uint8)
    m = match_faces(ref, part, reference_pixel_size_um=PX_UM, part_pixel_size_um=PX_UM)
    err_px, err_deg = _errors(m.matrix_px, truth, (hp, wp))
    assert err_px < 0.2 and err_deg < 0.1, (err_px, err_deg)
    assert m.ncc > 0.95 and m.mirror == "x" and m.extrapolation_slices == 0.0
    assert m.angle_deg == pytest.approx(35.0, abs=0.1)


def test_refine_recovers_shift_and_extrapolation():
    """_refine from the identity: a moving face that is the fixed one shifted by (1.3, -0.7) px
    is placed back by that shift; with depth changes (different patterns on the two faces,
    weighted by 0.8) it finds the extrapolation e = 0.8 where both faces are the same."""
    h, w = 60, 70
    rng = np.random.default_rng(5)
    c_face, c_g, c_h = (rng.uniform([10, 10], [w - 10, h - 10], (8, 2)) for _ in range(3))
    s = np.array([1.3, -0.7])
    face = _blobs(h, w, c_face)
    moved = _blobs(h, w, c_face - s)  # moved(q) = face(q + s): T(q) = q + s
    sel = np.ones((h, w), bool)
    t, ncc, e = _refine(face, sel, moved, sel, np.eye(3), xatol=1e-4)
    assert t[:2, 2] == pytest.approx(s, abs=0.01) and t[:2, :2] == pytest.approx(np.eye(2), abs=1e-3)
    assert ncc > 0.999 and e == 0.0
    g, hh = _blobs(h, w, c_g), _blobs(h, w, c_h)
    t, ncc, e = _refine(face + 0.8 * g, sel, moved + 0.8 * hh, sel, np.eye(3), fix_depth=g, mov_depth=hh,
                        extrapolation=(0.0, 2.0), xatol=1e-4)
    assert e == pytest.approx(0.8, abs=0.011) and ncc > 0.999
    assert t[:2, 2] == pytest.approx(s, abs=0.02)


def test_extrapolated_ncc_known_answer():
    """a = (1, -1, -e, e), b = (0, 0, 1, -1): NCC = -e / sqrt(1 + e²)."""
    a0, ad = np.array([1.0, -1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0, -1.0])
    b0, bd = np.array([0.0, 0.0, 1.0, -1.0]), np.zeros(4)
    es = np.array([-1.0, 0.0, 1.0, 3.0])
    ncc = _extrapolated_ncc(a0, b0, ad, bd, np.stack([np.ones_like(es), es, es * es]))
    assert ncc == pytest.approx([1 / np.sqrt(2), 0.0, -1 / np.sqrt(2), -3 / np.sqrt(10)], abs=1e-9)
    assert _ncc_of_centred(a0, -a0) == pytest.approx(-1.0)


def test_refine_transform_turns_about_the_centroid():
    centroid = np.array([2.0, 3.0])
    t = _refine_transform(np.array([90.0 * 100, 0.0, 0.0]), centroid, np.eye(3))  # 90 degrees, in 0.01 degree
    assert t @ [2.0, 3.0, 1.0] == pytest.approx([2.0, 3.0, 1.0])
    assert t @ [3.0, 3.0, 1.0] == pytest.approx([2.0, 4.0, 1.0])
    t = _refine_transform(np.array([0.0, 1.5, -2.0]), centroid, _shift(10.0, 0.0))
    assert t @ [0.0, 0.0, 1.0] == pytest.approx([11.5, -2.0, 1.0])
    assert list(_extrapolation_grid((0.0, 2.0), True)[[0, 80, 200]]) == pytest.approx([0.0, 0.8, 2.0])
    assert list(_extrapolation_grid((0.5, 2.0), False)) == [0.5]


def test_angle_peaks_and_second_peak_ratio():
    """Peaks of a circular search: best first, those within 20 degrees of a better one
    (40 deg next to 30 deg; 350 deg next to 0 deg across the wrap) left out."""
    angles = np.arange(0.0, 360.0, 5.0)
    scores = np.full(len(angles), -1.0)  # a flat floor (every floor sample is a plateau maximum, scoring last)
    for deg, v in ((30, 1.0), (35, 0.5), (40, 0.9), (200, 0.8), (0, 0.7), (355, 0.1), (350, 0.65), (300, 0.6)):
        scores[int(deg // 5)] = v
    assert _angle_peaks(angles, scores, 4) == [6, 40, 0, 60]
    assert _angle_peaks(angles, scores, 2) == [6, 40]
    assert _second_peak_ratio(scores, [6, 40]) == pytest.approx((1.0, 0.8))
    assert _second_peak_ratio(scores, [6]) == (1.0, 0.0)
    assert _second_peak_ratio(np.array([-0.5, -0.6]), [0, 1]) == (-0.5, 1.0)


def test_average_down_factor_and_column_mirror():
    assert _average_down_factor((200, 240, 100, 110), 100) == 2
    assert _average_down_factor((40, 50, 30, 20), 100) == 1
    assert _average_down_factor((330, 100), 100) == 3
    mirror = _column_mirror(5)
    assert mirror @ [0.0, 3.0, 1.0] == pytest.approx([4.0, 3.0, 1.0])
    img = np.arange(10.0).reshape(2, 5)
    x, y, _ = mirror @ [1.0, 1.0, 1.0]
    assert img[:, ::-1][int(y), int(x)] == img[1, 1]
    image, mask = _averaged_down(np.arange(16.0).reshape(4, 4), np.array([[1, 1, 1, 1]] * 3 + [[1, 0, 1, 1]], bool), 2)
    assert image.tolist() == [[2.5, 4.5], [10.5, 12.5]] and mask.tolist() == [[True, True], [False, True]]


def test_match_pixels_is_the_fossil_of_either_face():
    ref_structure = np.zeros((30, 30), bool)
    ref_structure[0:10, 0:10] = True
    part_structure = ref_structure.copy()  # placed 15 px to the right
    everything = np.ones((30, 30), bool)
    z = np.zeros((30, 30))

    def depth(min_pixels):
        return _DepthFaces(z, z, everything, z, z, everything, ref_structure, part_structure, min_pixels)

    sel = _match_pixels(depth(150), _shift(15.0, 0.0))
    expect = ref_structure.copy()
    expect[0:10, 15:25] = True
    assert sel.sum() == 200 and np.array_equal(sel, expect)
    assert np.array_equal(_match_pixels(depth(250), _shift(15.0, 0.0)), everything)  # too few: all


def _seam_field(field, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)):
    return SeamField(np.asarray(field, np.float32), spacing, origin, 0.0, 1.0, -1.0)


def test_join_fields_known_answer():
    """A 2x4x4 reference (1 inside) and a part turned over onto it (mirrored in x about
    x = 1.5 mm) with its first slice 2 mm below the reference's (1 mm spacings): the grid
    slice between the two first slices holds their mean, the part's slices follow below, the
    background slice beyond its last one stays the background; the part's gradient in x
    comes out reversed; a part with nothing above its level adds nothing."""
    part = np.zeros((2, 4, 4), np.float32)
    part[0] = [0.0, 0.1, 0.2, 0.3]  # per column
    part[1] = 0.25
    m = np.diag([-1.0, 1.0, -1.0, 1.0])
    m[0, 3], m[2, 3] = 3.0, -2.0
    j = join_fields(_seam_field(np.ones((2, 4, 4))), [(_seam_field(part), m), (_seam_field(np.full((2, 4, 4), -0.5)), m)])
    f = j["field"]
    assert f.shape == (6, 6, 6) and j["grid_index0"] == (-1, -1, -4) and j["origin_mm_xyz"] == (-1.0, -1.0, -4.0)
    reversed_gradient = np.array([0.3, 0.2, 0.1, 0.0])
    assert np.all(f[4:, 1:5, 1:5] == 1.0)  # the reference, unchanged
    assert np.allclose(f[3, 1:5, 1:5], 0.5 + 0.5 * reversed_gradient, atol=1e-6)  # z = -1: between the first slices
    assert np.allclose(f[2, 1:5, 1:5], reversed_gradient, atol=1e-6)  # z = -2: the part's first slice
    assert np.allclose(f[1, 1:5, 1:5], 0.25, atol=1e-6)  # z = -3: its second
    assert np.all(f[0] == -1.0) and np.all(f[:, 0] == -1.0) and np.all(f[:, :, 5] == -1.0)  # background
    seam = j["seams"][0]
    assert seam["z_split_mm"] == -1.0 and seam["gap_filled_mm"] == 1.0 and seam["z_part_first_mm"] == -2.0
    assert seam["part_first"][1:5, 1:5].tolist() == [[True, True, True, False]] * 4
    assert seam["ref_first"].sum() == 16 and j["seams"][1] is None


def test_join_grid_steps_known_answers():
    ref = _seam_field(np.ones((2, 4, 4)))
    part = np.full((2, 4, 4), -1.0)
    part[1, 1:3, 2:4] = 1.0  # rows 1..2, columns 2..3
    m = np.diag([-1.0, 1.0, -1.0, 1.0])
    m[0, 3], m[2, 3] = 3.0, -2.0
    lo, hi = _placed_box_voxels(_seam_field(part), m, ref)  # x -> 3 - x: columns 1..0
    assert lo.tolist() == [0.0, 1.0] and hi.tolist() == [1.0, 2.0]
    assert _placed_box_voxels(_seam_field(-np.ones((2, 4, 4))), m, ref) is None
    assert _first_slice_z_mm(_seam_field(part), m, ref) == -2.0
    assert _deepest_grid_slice(_seam_field(part, (0.5, 1.0, 1.0)), -2.0, _seam_field(np.ones((2, 4, 4)), (0.4, 1, 1)))\
        == -8  # the background slice beyond the last at z = -3 mm: grid slice -7.5 -> -8
    m[2, 3] = 0.1
    with pytest.raises(InputError, match="face to face"):
        _first_slice_z_mm(_seam_field(part), m, ref)
    # joined grid (row 3, column 5) at 0.04 mm from (0.2, 0.6) mm -> part (x, y) = (1 - x', y' - 0.5) mm,
    # 0.08 mm pixels from (0.01, 0.02) mm: (row, column) = (2.5, 7.375)
    mm = np.diag([-1.0, 1.0, -1.0, 1.0])
    mm[0, 3], mm[1, 3] = 1.0, 0.5
    h = _grid_to_part_rc(mm, _seam_field(part, (0.08, 0.08, 0.08), (0.01, 0.02, 0.0)), 0.2, 0.6, 0.04, 0.04)
    assert h @ [3.0, 5.0, 1.0] == pytest.approx([2.5, 7.375, 1.0])
    assert _slab_weight(-1.0, 0.0, -2.0) == 0.5 and _slab_weight(0.0, 0.0, -2.0) == 1.0
    assert _slab_weight(-2.0, 0.0, -2.0) == 0.0

    def plane(s):
        return np.full(2, 10.0 * s)

    assert _interpolated_part_slice(1.25, 3, plane, -1.0).tolist() == [12.5, 12.5]
    assert _interpolated_part_slice(2.0, 3, plane, -1.0).tolist() == [20.0, 20.0]
    assert _interpolated_part_slice(2.5, 3, plane, -1.0).tolist() == [9.5, 9.5]  # halfway to the background


def test_vertex_labels_and_overlap_box():
    verts = np.array([[0.0, 0.0, 1.0], [9.0, 0.0, -1.0], [1.0, 0.0, -1.0], [9.0, 0.0, 0.0]])
    labels = _vertex_part_labels(verts, 0.0, [1, 2], [np.array([[10.0, 0, -1]]), np.array([[0.0, 0, -1]])])
    assert labels.tolist() == [0, 1, 2, 0]
    fossil = np.zeros((5, 8), bool)
    fossil[1, 2] = fossil[3, 5] = True
    assert _fossil_bbox_mm(fossil, (1.0, 2.0, 0.5, 0.25), -0.02) == [[2.0, 2.25, -0.02], [3.5, 2.75, -0.02]]


def test_joined_mesh_kwargs_halve_the_absolute_island_rules(caplog):
    params = {"min_island_fraction": 0.1, "keep_largest": 2, "min_island_mm3": 0.01, "min_island_voxels": 9,
              "min_island_faces": 0, "smooth_method": "none", "bogus": 1}
    with caplog.at_level(logging.INFO):
        kw, relative = _joined_mesh_kwargs(params, logging.getLogger("test"))
    assert relative == {"min_island_fraction": 0.1, "keep_largest": 2}
    assert kw == {"min_island_fraction": 0, "keep_largest": 0, "min_island_mm3": 0.005, "min_island_voxels": 4,
                  "min_island_faces": 0, "smooth_method": "none", "close_boundary": True, "tube_level": 0.0}
    assert any("bogus" in r.getMessage() for r in caplog.records)


def test_seam_icp_steps_known_answers():
    assert _seam_band_mm(40.0, 80.0) == (-0.02, 0.16)
    corr = np.eye(3)
    corr[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # 90 degrees
    corr[:2, 2] = [0.1, -0.04]
    px = _correction_in_pixels(corr, 0.04)
    assert px[:2, :2] == pytest.approx(corr[:2, :2]) and px[:2, 2] == pytest.approx([2.5, -1.0])
    assert _in_plane_4x4(corr) @ [1.0, 0.0, 5.0, 1.0] == pytest.approx([0.1, 0.96, 5.0, 1.0])
    assert _rotation_angle_deg(corr) == pytest.approx(90.0)
    assert _icp_improves(0.1, 0.05, 0.798, 0.8)  # the face NCC drops by less than the tolerance
    assert not _icp_improves(0.1, 0.05, 0.79, 0.8)
    assert not _icp_improves(0.1, 0.12, 0.9, 0.8)
    assert not _icp_improves(0.1, float("nan"), 0.9, 0.8)


def test_placement_kinds_and_checks(tmp_path):
    assert [_placement_kind("identity", 0, "a"), _placement_kind("auto", 1, "b"),
            _placement_kind({"mirror": "x"}, 1, "c")] == ["identity", "auto", "manual"]
    for placement, index, match in (("auto", 0, "reference"), ("sideways", 1, "identity, auto"),
                                    ({"scale": 2}, 1, "unknown placement keys"), (5, 1, "mapping")):
        with pytest.raises(InputError, match=match):
            _placement_kind(placement, index, "x")
    assert _placement_kinds([{}, {}], ["a", "b"]) == ["identity", "auto"]
    _box_mesh(tmp_path / "a.ply")
    parts = [{"mesh_ply": tmp_path / "a.ply", "pixel_size_um": 40, "slice_spacing_um": 40}] * 1
    names, gap = _check_parts(parts, "0.5")
    assert names == ["part0"] and parts[0]["name"] == "part0" and gap == 0.5
    with pytest.raises(InputError, match="gap_mm"):
        _check_parts(parts, -0.1)
    with pytest.raises(InputError, match="no parts"):
        _check_parts([], 0.0)
    with pytest.raises(InputError, match="slice_spacing_um"):
        _check_parts([{"name": "z", "mesh_ply": tmp_path / "a.ply", "pixel_size_um": 40}], 0.0)


def test_merged_pieces_concatenated_and_coloured():
    tri = np.array([[0, 1, 2]])
    v0, v1 = np.zeros((3, 3)), np.ones((3, 3))
    verts, faces, labels = _concatenated([(v0, tri, np.zeros(3, np.int64)), (v1, tri, np.ones(3, np.int64))])
    assert faces.tolist() == [[0, 1, 2], [3, 4, 5]] and labels.tolist() == [0, 0, 0, 1, 1, 1] and len(verts) == 6
    records = [{"index": 0, "name": "a", "colour": [1.0, 0.0, 0.0]}, {"index": 1, "name": "b", "colour": [0.0, 0.5, 1.0]}]
    assert _vertex_colours(records, np.array([1, 0])).tolist() == [[0, 128, 255], [255, 0, 0]]
    pieces = _mesh_parts(records, verts, faces, labels)
    assert [p.name for p in pieces] == ["a", "b"] and np.all(pieces[1].verts == 1.0)
