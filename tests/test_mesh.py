"""Known-answer tests of the isosurface mesh stage (grindstack.mesh)."""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from grindstack import mesh as M
from grindstack import meshio as MIO
from grindstack.io import InputError, read_image, write_volume_tiff
from grindstack.mesh.checks import boundary_occupancy
from grindstack.mesh.decimation import (
    bounded_decimate,
    decimation_target,
    edge_topology,
    fast_simplify,
    surface_deviation,
)
from grindstack.mesh.islands import (
    classify_islands,
    clean_mesh,
    is_elongated,
    island_floor_mm3,
    island_report,
    measure_components,
)
from grindstack.mesh.pipeline import _mesh_pipeline, shift_to_registered_frame, smoothing_report, volume_name
from grindstack.mesh.slabs import BlockMeanView, downsample_volume, grey_sample, grey_summary
from grindstack.mesh.smoothing import smooth_mesh
from grindstack.mesh.surface import (
    MeshingWindow,
    chunk_ranges,
    meshing_window,
    seam_matches,
    weld_chunks,
    window_slab,
    window_to_mm,
)
from grindstack.params import MeshParams


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"dataset {path} is absent")
    return path


def _grey_from_distance(d_vox: np.ndarray, level: float = 200.0) -> np.ndarray:
    """Anti-aliased uint8 object from a signed distance (voxels, negative inside):
    grey = level at the surface's inside, 0 outside, linear over one voxel."""
    return np.round(np.clip(0.5 - d_vox, 0.0, 1.0) * level).astype(np.uint8)


def _grid(shape, spacing_mm_zyx):
    sz, sy, sx = spacing_mm_zyx
    z, y, x = np.meshgrid(
        np.arange(shape[0]) * sz,
        np.arange(shape[1]) * sy,
        np.arange(shape[2]) * sx,
        indexing="ij",
        sparse=True,
    )
    return x, y, z


# ----------------------------------------------------------------------------- synthetic truth


def test_torus_anisotropic_against_analytic_surface():
    """A torus with 40 µm pixels and 50 µm slices: full default pipeline (Taubin,
    decimation to 25 %); vertices lie on the analytic surface, volume right, mm units."""
    spacing = (0.050, 0.040, 0.040)  # mm, z y x
    shape = (50, 90, 90)
    x, y, z = _grid(shape, spacing)
    c = np.array([45 * 0.04, 45 * 0.04, 25 * 0.05])  # x, y, z in mm
    R, r = 1.2, 0.45
    rho = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2)
    d_mm = np.sqrt((rho - R) ** 2 + (z - c[2]) ** 2) - r
    vox = 0.040  # the finest spacing: distances below are in these voxels
    vol = _grey_from_distance(d_mm / vox)
    v, f, stats = M.mesh_volume(vol, 100, (50.0, 40.0, 40.0))
    rv = np.sqrt((v[:, 0] - c[0]) ** 2 + (v[:, 1] - c[1]) ** 2)
    dist = np.abs(np.sqrt((rv - R) ** 2 + (v[:, 2] - c[2]) ** 2) - r) / vox
    assert dist.mean() <= 0.5
    assert np.percentile(dist, 95) <= 1.5
    true_volume = 2 * np.pi**2 * R * r**2
    assert stats["volume_mm3"] == pytest.approx(true_volume, rel=0.03)
    assert stats["components"] == 1 and stats["watertight"]
    assert stats["genus"] == 1
    # bbox in mm: (2(R+r), 2(R+r), 2r)
    assert np.allclose(stats["bbox_mm"]["size"], [2 * (R + r), 2 * (R + r), 2 * r], atol=0.06)
    assert stats["decimation"]["faces_after"] == pytest.approx(
        0.25 * stats["decimation"]["faces_before"], rel=0.02
    )
    assert (
        0
        < stats["decimation"]["mean_mm"]
        <= stats["decimation"]["p95_mm"]
        <= stats["decimation"]["max_mm"]
        < vox
    )
    assert abs(stats["smoothing"]["volume_change_pct"]) < 1.0


def test_sphere_normals_point_outward_and_chunks_weld():
    spacing = (0.05, 0.04, 0.04)
    shape = (40, 50, 50)
    x, y, z = _grid(shape, spacing)
    c = np.array([1.0, 1.0, 1.0])
    d = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - 0.7
    vol = _grey_from_distance(d / 0.04)
    v1, f1 = M.isosurface(vol, 100, spacing, chunk_slices=1000)
    v2, f2 = M.isosurface(vol, 100, spacing, chunk_slices=3)  # 13 seams
    s1, s2 = M.mesh_stats(v1, f1), M.mesh_stats(v2, f2)
    assert s1["vertices"] == s2["vertices"] and s1["faces"] == s2["faces"]
    assert s2["watertight"] and s2["components"] == 1
    assert s1["volume_mm3"] == pytest.approx(s2["volume_mm3"], rel=1e-6)
    assert s1["volume_mm3"] == pytest.approx(4 / 3 * np.pi * 0.7**3, rel=0.02)  # positive: outward
    n = MIO.vertex_normals(v2, f2)
    radial = (v2 - c) / np.linalg.norm(v2 - c, axis=1, keepdims=True)
    assert np.mean(np.einsum("ij,ij->i", n, radial) > 0.9) > 0.99


def test_thin_spine_survives_decimation():
    """A 2-voxel-diameter spine on a ball stays attached (one component) and keeps its
    length after decimation to 10 % of the faces."""
    shape = (40, 40, 70)
    x, y, z = _grid(shape, (1.0, 1.0, 1.0))
    ball = np.sqrt((x - 20) ** 2 + (y - 20) ** 2 + (z - 20) ** 2) - 12
    spine = np.maximum(np.sqrt((y - 20) ** 2 + (z - 20) ** 2) - 1.0, np.maximum(28 - x, x - 60))
    vol = _grey_from_distance(np.minimum(ball, spine))
    v, f, stats = M.mesh_volume(vol, 100, (1000.0, 1000.0, 1000.0), MeshParams(decimate_ratio=0.10))
    assert stats["components"] == 1
    assert stats["decimation"]["faces_after"] <= 0.11 * stats["decimation"]["faces_before"]
    assert stats["bbox_mm"]["max"][0] > 59.0  # the spine tip (x = 60 mm) is still there
    tip = v[v[:, 0] > 45]
    assert len(tip) > 0 and np.all(np.hypot(tip[:, 1] - 20, tip[:, 2] - 20) < 1.6)


def test_slab_decimation_stays_closed_and_on_target():
    """Bounded-memory decimation (z-slabs, seams held fixed, a second shifted pass): the
    result is closed and manifold, reaches the target within 1 %, and deviates from the
    surface no more than one plain fast-simplification pass does."""
    shape = (60, 50, 50)
    x, y, z = _grid(shape, (1.0, 1.0, 1.0))
    torus = np.hypot(np.hypot(x - 25, y - 25) - 14, z - 30) - 6
    v, f = M.isosurface(_grey_from_distance(torus), 100, (1.0, 1.0, 1.0))
    v, f = smooth_mesh(v, f)
    target = len(f) // 5
    plain_v, plain_f = fast_simplify(v, f, target)  # fewer faces than max_faces: one pass
    slab_v, slab_f = fast_simplify(v, f, target, max_faces=len(f) // 4)
    topo = edge_topology(slab_f)
    assert topo["boundary_edges"] == 0 and topo["inconsistent_edges"] == 0
    assert topo["non_manifold_edges"] <= edge_topology(plain_f)["non_manifold_edges"] + 2
    assert abs(len(slab_f) - target) <= 0.01 * target
    dev_slab = surface_deviation(v, slab_v, slab_f)
    dev_plain = surface_deviation(v, plain_v, plain_f)
    assert dev_slab["mean_mm"] <= 1.3 * dev_plain["mean_mm"] + 1e-3
    assert dev_slab["max_mm"] < 0.5
    vol = M.mesh_stats(slab_v, slab_f)["volume_mm3"]
    assert vol == pytest.approx(2 * np.pi**2 * 14 * 6**2, rel=0.01)
    # through decimate_mesh (with the repair) the mesh is watertight
    dv, df, dev = M.decimate_mesh(v, f, target_faces=target)
    assert M.mesh_stats(dv, df)["watertight"] and dev["decimator"] == "fast-simplification"


@pytest.fixture(scope="module")
def simulated_whole(tmp_path_factory):
    """A simulated (unsplit) grinding run: the phantom trilobite with its genal spines and
    the thin tube, at 40 µm pixels and 40 µm slices."""
    from grindstack.simulate import simulate_run

    root = tmp_path_factory.mktemp("sim")
    simulate_run(root, seed=3, n_slices=36, height=220, width=260, pixel_size_um=40.0, slice_spacing_um=40.0,
                 split="none", image_format="png")
    return root / "whole"


def test_simulator_truth_surface_and_spines(simulated_whole):
    """Simulator truth. The true surface is the zero level of the phantom's own signed
    distance sampled on three planes per slice (grindstack.simulate.truth_surface_mm with
    z_oversample=3: not the slice grid the mesh is made on, so a bias of marching cubes on
    that grid does not cancel); the perfectly segmented volume (the truth fossil, 0/200)
    goes through the whole mesh pipeline with the shipped settings (Taubin, decimation to
    25 %). Bars, area-weighted (grindstack.fidelity): mean distance <= 0.5 voxel and
    95th percentile <= 1.5 voxels, from the mesh to the true surface and back; volume
    within 3 % of the truth's voxel-count volume (the unbiased estimate: the two surface
    estimates of this 4-voxel-thick shell differ by ~5 % in volume, the mesh lies between
    them); the genal spines (5 -> 2 voxels thick) stay attached to the body through
    decimation to 10 % of the faces."""
    from scipy import ndimage

    from grindstack.fidelity import compare_surfaces
    from grindstack.simulate.phantom import phantom_from_json
    from grindstack.simulate.truth import load_truth, truth_sdf_px, truth_surface_mm

    fossil = load_truth(simulated_whole)["fossil"]
    assert np.array_equal(fossil, truth_sdf_px(simulated_whole) < 0)
    tv, tf = truth_surface_mm(simulated_whole, z_oversample=3)
    # the truth mesh is made by the isosurface under test: it must lie on the phantom's own
    # signed distance (planes (i + 0.5) / 3 - 0.5 slices, trilinear: zero at marching cubes'
    # vertices, which lie on the grid's edges), or a fault of isosurface (frame, spacing,
    # interpolation) would move truth and mesh alike and cancel out
    sdf3 = truth_sdf_px(simulated_whole, z_oversample=3)
    rows = (tv[:, 2] / 0.04 + 0.5) * 3 - 0.5
    inside = (rows > 0) & (rows < len(sdf3) - 1)  # not the caps beyond the first and last plane
    at = ndimage.map_coordinates(sdf3, [rows[inside], tv[inside, 1] / 0.04, tv[inside, 0] / 0.04], order=1)
    # (measured: median 1e-6 px, max 0.07 px)
    assert inside.mean() > 0.9 and np.median(np.abs(at)) < 1e-3 and np.abs(at).max() < 0.15, np.abs(at).max()
    vol = np.where(fossil, 200, 0).astype(np.uint8)
    vox = 0.04
    v, f, st = M.mesh_volume(vol, 100, (40.0, 40.0, 40.0))
    r = compare_surfaces(v, f, tv, tf, vox)
    for side in ("mesh_to_truth", "truth_to_mesh"):
        assert r[side]["mean_px"] <= 0.5 and r[side]["p95_px"] <= 1.5, (side, r[side])
    assert st["volume_mm3"] == pytest.approx(fossil.sum() * vox**3, rel=0.03)
    assert st["watertight"]

    phantom = phantom_from_json(json.loads((simulated_whole.parent / "simulation.json").read_text())["phantom"])
    v10, f10, st10 = M.mesh_volume(vol, 100, (40.0, 40.0, 40.0),
                                   MeshParams(decimate_ratio=0.10, decimate_max_mean_voxels=0.0))  # no bound
    assert st10["faces"] <= 0.11 * st10["decimation"]["faces_before"] and st10["watertight"]
    n, flab = M.connected_components(v10, f10)
    vlab = np.zeros(len(v10), np.int64)
    vlab[f10.reshape(-1)] = np.repeat(flab, 3)
    body = np.argmax(np.bincount(flab))
    from scipy.spatial import cKDTree

    tree = cKDTree(v10)
    spines = phantom.spines()
    assert len(spines) >= 2  # the two genal spines (and the tube, where the phantom has one)
    for pts, radii in spines:  # axis points (mm, ideal frame = the mesh frame here)
        d, i = tree.query(pts)
        assert np.all(d <= radii + 1.0 * vox), d / vox  # the surface still surrounds the axis to the tip
        assert np.all(vlab[i] == body)  # and it is the body's surface


def test_boundary_capped_and_islands_removed():
    vol = np.zeros((20, 30, 30), np.uint8)
    vol[:12, 5:25, 5:25] = 200  # touches the first slice (grinding start plane)
    vol[16:18, 2:4, 2:4] = 200  # 8 voxel island: 8 mm³
    open_v, open_f = M.isosurface(vol, 100, (1, 1, 1), close_boundary=False)
    assert not M.mesh_stats(open_v, open_f)["watertight"]
    v, f = M.isosurface(vol, 100, (1, 1, 1), close_boundary=True)
    s = M.mesh_stats(v, f)
    assert s["watertight"] and s["components"] == 2
    assert s["bbox_mm"]["min"][2] == pytest.approx(-0.5, abs=0.01)  # cap half a voxel outside slice 0
    vc, fc = clean_mesh(v, f, min_island_mm3=20.0)
    sc = M.mesh_stats(vc, fc)
    assert sc["components"] == 1 and sc["volume_mm3"] == pytest.approx(12 * 20 * 20, rel=0.02)
    vk, fk = clean_mesh(v, f, min_island_mm3=0.0, keep_largest=1)
    assert M.mesh_stats(vk, fk)["faces"] == sc["faces"]
    island_faces = s["faces"] - sc["faces"]
    fraction = (s["volume_mm3"] - sc["volume_mm3"]) / sc["volume_mm3"]  # island / block
    for kw in ({"min_island_faces": island_faces + 1}, {"min_island_fraction": 1.01 * fraction}):
        vi, fi = clean_mesh(v, f, min_island_mm3=0.0, **kw)
        assert len(fi) == sc["faces"], kw
    for kw in ({"min_island_faces": island_faces}, {"min_island_fraction": 0.99 * fraction}):
        vi, fi = clean_mesh(v, f, min_island_mm3=0.0, **kw)
        assert len(fi) == s["faces"], kw
    with pytest.raises(InputError, match="min_island_mm3"):
        clean_mesh(v, f, min_island_mm3=1e9)


def test_downsample_keeps_position_in_mm():
    shape = (40, 48, 48)
    spacing = (0.05, 0.04, 0.04)
    x, y, z = _grid(shape, spacing)
    d = np.sqrt((x - 0.9) ** 2 + (y - 1.0) ** 2 + (z - 1.0) ** 2) - 0.6
    vol = _grey_from_distance(d / 0.04)
    _, _, s1 = M.mesh_volume(vol, 100, (50, 40, 40), MeshParams(decimate_ratio=1.0))
    _, _, s2 = M.mesh_volume(vol, 100, (50, 40, 40), MeshParams(downsample=2, decimate_ratio=1.0))
    assert s2["spacing_mm"] == {"z": 0.1, "y": 0.08, "x": 0.08}
    assert np.allclose(s1["bbox_mm"]["min"], s2["bbox_mm"]["min"], atol=0.04)
    assert np.allclose(s1["bbox_mm"]["max"], s2["bbox_mm"]["max"], atol=0.04)
    assert s2["volume_mm3"] == pytest.approx(s1["volume_mm3"], rel=0.03)


# ----------------------------------------------------------------------------- real data


def _testcube(tmp_path: Path, data: Path) -> np.ndarray:
    zpath = _need(data / "spiers_testcube" / "TestCube_1pxTo1mm.zip")
    with zipfile.ZipFile(zpath) as zf:
        names = sorted(n for n in zf.namelist() if n.lower().endswith(".png"))
        assert names, f"{zpath} holds no PNG slices"
        zf.extractall(tmp_path, names)
    vol = np.stack([read_image(tmp_path / n)[:, :, 0] for n in names])
    return vol


@pytest.mark.parametrize("smooth", ["taubin", "none"])
def test_spiers_testcube(tmp_path, smooth, shared_data):
    vol = _testcube(tmp_path, shared_data)
    levels = np.unique(vol)
    assert len(levels) == 2
    # the cube (voxels 50-149) is the darker grey: invert so the material is bright
    vol = (levels.max() - vol).astype(np.uint8)
    thr = 0.5 * float(vol.max())
    _, _, s = M.mesh_volume(vol, thr, (1000.0, 1000.0, 1000.0), MeshParams(smooth_method=smooth))
    assert s["volume_mm3"] == pytest.approx(1.0e6, rel=0.01)
    assert s["area_mm2"] == pytest.approx(6.0e4, rel=0.02)
    assert s["components"] == 1 and s["watertight"]
    assert np.allclose(s["bbox_mm"]["size"], 100.0, atol=0.5)
    assert np.allclose(s["bbox_mm"]["min"], 49.5, atol=0.5)


def test_stent_one_component(shared_data):
    from grindstack.io import read_volume_tiff

    vol, _ = read_volume_tiff(_need(shared_data / "stent" / "stent.tif"))
    # grey levels come in steps of 62.5: 350 keeps the wires (>= 375) connected
    v, f, s = M.mesh_volume(vol, 350, (1000.0, 1000.0, 1000.0), MeshParams(downsample=2, keep_largest=1))
    assert s["components"] == 1 and s["watertight"]
    # the kept component is the stent (+ contrast-filled lumen), not a fragment: it
    # spans the stent's length (z ~ 35..225 mm) and its diameter
    size = np.array(s["bbox_mm"]["size"])
    assert size[2] > 180 and size[0] > 55 and size[1] > 50
    assert s["decimation"]["faces_after"] > 5000


def test_cthead_closed_skull(shared_data):
    files = sorted((_need(shared_data / "cthead")).glob("CThead_*.png"))
    assert len(files) == 113, len(files)  # the CThead stack: 113 slices
    vol = np.stack([read_image(p)[:, :, 0] for p in files])
    v, f, s = M.mesh_volume(vol, 1400, (2000.0, 1000.0, 1000.0), MeshParams(downsample=2, min_island_mm3=1.0))
    assert s["watertight"]
    _, lab = M.connected_components(v, f)
    assert np.bincount(lab).max() > 0.95 * len(f)  # one dominant component
    assert 200 < s["bbox_mm"]["size"][2] < 235  # 113 slices x 2 mm
    assert 140 < s["bbox_mm"]["size"][0] < 260


# ----------------------------------------------------------------------------- errors


def test_empty_surface_names_grey_range():
    vol = np.zeros((20, 20, 20), np.uint8)
    vol[5:15, 5:15, 5:15] = 90
    with pytest.raises(InputError, match=r"0\.\.90.*Otsu"):
        M.isosurface(vol, 200, (1, 1, 1))
    tiny = np.zeros((10, 10, 10), np.uint8)
    tiny[5, 5, 5] = 255
    with pytest.raises(InputError, match="tiny surface"):
        M.mesh_volume(tiny, 100, (1.0, 1.0, 1.0))


def test_mesh_specimen_files_error_names_file(tmp_path):
    vol = np.zeros((20, 20, 20), np.uint8)
    vol[5:15, 5:15, 5:15] = 90
    tif = tmp_path / "whole.tif"
    write_volume_tiff(tif, vol, (50.0, 40.0, 40.0))
    thr = tmp_path / "threshold.json"
    thr.write_text(json.dumps({"threshold": 120.0}))
    out = {k: tmp_path / f"m.{k}" for k in ("ply", "stl", "obj", "glb")}
    with pytest.raises(InputError, match="whole.tif.*0..90"):
        M.mesh_specimen(
            tif,
            thr,
            out_ply=out["ply"],
            out_stl=out["stl"],
            out_obj=out["obj"],
            out_glb=out["glb"],
            stats_json=tmp_path / "s.json",
        )
    assert not any(p.exists() for p in out.values())


# ----------------------------------------------------------------------------- exports


def test_mesh_specimen_exports_read_back(tmp_path):
    spacing_um = (50.0, 40.0, 40.0)
    shape = (30, 40, 50)
    x, y, z = _grid(shape, np.array(spacing_um) / 1000)
    d = np.sqrt(((x - 1.0) / 0.8) ** 2 + ((y - 0.8) / 0.5) ** 2 + ((z - 0.75) / 0.5) ** 2) - 1.0
    vol = _grey_from_distance(d * 0.5 / 0.04)
    tif = tmp_path / "whole.tif"
    write_volume_tiff(tif, vol, spacing_um)
    thr = tmp_path / "threshold.json"
    thr.write_text(json.dumps({"threshold": 100, "method": "otsu"}))
    out = {k: tmp_path / f"whole.{k}" for k in ("ply", "stl", "obj", "glb")}
    stats = M.mesh_specimen(
        tif,
        thr,
        out_ply=out["ply"],
        out_stl=out["stl"],
        out_obj=out["obj"],
        out_glb=out["glb"],
        stats_json=tmp_path / "whole_stats.json",
    )
    on_disk = json.loads((tmp_path / "whole_stats.json").read_text())
    assert on_disk["faces"] == stats["faces"] and on_disk["watertight"] is True
    assert on_disk["spacing_mm"] == {"z": 0.05, "y": 0.04, "x": 0.04}
    assert stats["volume_mm3"] == pytest.approx(4 / 3 * np.pi * 0.8 * 0.5 * 0.5, rel=0.03)
    lo, hi = np.array(stats["bbox_mm"]["min"]), np.array(stats["bbox_mm"]["max"])
    assert np.allclose(lo, [0.2, 0.3, 0.25], atol=0.05) and np.allclose(hi, [1.8, 1.3, 1.25], atol=0.05)
    for k in ("ply", "stl", "obj", "glb"):
        v, f = MIO.read_mesh(out[k])
        assert len(f) == stats["faces"], k
        assert len(v) == stats["vertices"], k
        assert np.allclose(v.min(axis=0), lo, atol=1e-4) and np.allclose(v.max(axis=0), hi, atol=1e-4), k
    doc, parts = MIO.read_glb(out["glb"])
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    assert acc["count"] == stats["vertices"]
    assert np.allclose(acc["min"], lo, atol=1e-4) and np.allclose(acc["max"], hi, atol=1e-4)
    idx = doc["accessors"][doc["meshes"][0]["primitives"][0]["indices"]]
    assert idx["count"] == 3 * stats["faces"] and idx["componentType"] == 5125
    assert doc["nodes"][0]["scale"] == [0.001] * 3
    assert out["stl"].read_bytes()[:5] != b"solid"  # binary STL
    assert b"binary_little_endian" in out["ply"].read_bytes()[:200]


def test_multipart_glb_and_coloured_ply(tmp_path):
    import pymeshlab

    vol = np.zeros((12, 12, 12), np.uint8)
    vol[3:9, 3:9, 3:9] = 200
    v, f = M.isosurface(vol, 100, (1, 1, 1))
    colours = np.tile(np.array([[255, 0, 0, 255]], np.uint8), (len(v), 1))
    parts = [
        MIO.MeshPart("part", v, f, (0.8, 0.7, 0.6, 1.0), colours),
        MIO.MeshPart("counterpart", v + [20.0, 0, 0], f, (0.3, 0.4, 0.9, 1.0)),
    ]
    MIO.export_glb(parts, tmp_path / "pair.glb")
    doc, back = MIO.read_glb(tmp_path / "pair.glb")
    assert len(doc["meshes"]) == 2 and len(doc["materials"]) == 2 and len(doc["nodes"]) == 2
    assert [p.name for p in back] == ["part", "counterpart"]
    assert doc["materials"][1]["pbrMetallicRoughness"]["baseColorFactor"] == [0.3, 0.4, 0.9, 1.0]
    assert "COLOR_0" in doc["meshes"][0]["primitives"][0]["attributes"]
    assert np.array_equal(back[0].vertex_colours[:, :3], colours[:, :3])
    acc = doc["accessors"][doc["meshes"][1]["primitives"][0]["attributes"]["POSITION"]]
    assert acc["min"][0] == pytest.approx(22.5, abs=0.01) and acc["max"][0] == pytest.approx(28.5, abs=0.01)
    MIO.export_mesh(v, f, ply=tmp_path / "c.ply", vertex_colours=colours)
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(tmp_path / "c.ply"))
    col = ms.current_mesh().vertex_color_matrix()
    assert np.allclose(col[:, :3], [1, 0, 0], atol=1 / 255)


def test_taubin_matches_pymeshlab_and_edge_topology():
    x, y, z = _grid((30, 30, 30), (1.0, 1.0, 1.0))
    vol = _grey_from_distance(np.sqrt((x - 15) ** 2 + (y - 14) ** 2 + (z - 15) ** 2) - 10)
    v, f = M.isosurface(vol, 100, (1, 1, 1))
    ours, _ = smooth_mesh(v, f, method="taubin", iterations=10)
    ms = MIO.pymeshlab_meshset(v, f)
    ms.apply_coord_taubin_smoothing(lambda_=0.5, mu=-0.53, stepsmoothnum=10)
    assert np.abs(ours - ms.current_mesh().vertex_matrix()).max() < 1e-5
    assert np.abs(ours - v).max() > 0.1  # it did smooth
    vol0 = M.mesh_stats(v, f)["volume_mm3"]
    assert M.mesh_stats(ours, f)["volume_mm3"] == pytest.approx(vol0, rel=0.005)  # Taubin: shrink-free
    hc, _ = smooth_mesh(v, f, method="hc", iterations=3)
    # HC shrinks a 10-voxel ball by ~4 % in 3 passes (so Taubin is the default)
    assert M.mesh_stats(hc, f)["volume_mm3"] == pytest.approx(vol0, rel=0.06)
    t = edge_topology(f)
    assert t["boundary_edges"] == 0 and t["non_manifold_edges"] == 0 and t["inconsistent_edges"] == 0
    t = edge_topology(f[1:])
    assert t["boundary_edges"] == 3
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    assert edge_topology(flipped)["inconsistent_edges"] == 3
    with pytest.raises(InputError, match="smooth_method"):
        smooth_mesh(v, f, method="laplace")


# ----------------------------------------------------------------------------- parameters


def test_mesh_params_defaults_are_the_schema_s():
    """The schema is the one source of the defaults: MeshParams() has exactly its keys and defaults."""
    schema = yaml.safe_load((Path(__file__).resolve().parents[1] / "workflow" / "schemas" / "config.schema.yaml")
                            .read_text())
    props = schema["properties"]["mesh"]["properties"]
    assert [f.name for f in dataclasses.fields(MeshParams)] == list(props)
    assert MeshParams().as_dict() == {k: v["default"] for k, v in props.items()}
    assert MeshParams.from_dict({"downsample": 2}).downsample == 2
    shipped = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "config.yaml").read_text())["mesh"]
    assert MeshParams.from_dict(shipped).as_dict() == shipped
    with pytest.raises(InputError, match="threads"):
        MeshParams.from_dict({"threads": 2})
    with pytest.raises(dataclasses.FrozenInstanceError):
        MeshParams().downsample = 3


# ----------------------------------------------------------------------------- isosurface steps


def test_meshing_window_pads_the_box_of_bright_voxels():
    vol = np.zeros((6, 7, 8), np.uint8)
    vol[2:4, 3:5, 1:3] = 200
    w = meshing_window(vol, 100.5, close_boundary=True)
    # the box z 2..4, y 3..5, x 1..3 grown by one voxel (clipped at x = 0), padded by one
    assert (w.z0, w.z1, w.y0, w.y1, w.x0, w.x1, w.pad, w.pad_value) == (1, 5, 2, 6, 0, 4, 1, 0.0)
    assert w.depth == 6 and w.shape_yx == (6, 6)
    slab = window_slab(vol, w, 0, 5)
    assert slab.dtype == np.float32 and slab.shape == (6, 6, 6)
    assert np.all(slab[0] == 0) and np.all(slab[5] == 0)  # the padding slices
    assert np.array_equal(slab[1:5, 1:5, 1:5], vol[1:5, 2:6, 0:4])
    assert np.array_equal(window_slab(vol, w, 2, 3), slab[2:4])
    open_w = meshing_window(vol, 100.5, close_boundary=False)
    assert open_w.pad == 0 and open_w.depth == 4 and open_w.shape_yx == (4, 4)
    assert meshing_window(vol, 250.5, close_boundary=True) is None
    # nothing below the level: the padding is as far below it as the brightest voxel is above
    bright = np.full((4, 4, 4), 150, np.uint8)
    bright[1, 1, 1] = 250
    assert meshing_window(bright, 100.5, True).pad_value == 2 * 100.5 - 250


def test_chunk_ranges_share_their_boundary_slice():
    w = MeshingWindow(0, 10, 0, 8, 0, 8, 0, 0.0)
    assert chunk_ranges(w, 4) == [(0, 4), (4, 8), (8, 9)]
    assert chunk_ranges(w) == [(0, 9)]  # 64 voxels a slice: all in one chunk
    big = MeshingWindow(0, 10, 0, 4000, 0, 4000, 0, 0.0)  # 16 million voxels a slice: 4 slices a chunk
    assert chunk_ranges(big) == [(0, 4), (4, 8), (8, 9)]
    assert chunk_ranges(MeshingWindow(0, 2, 0, 3, 0, 3, 0, 0.0), 5) == [(0, 1)]


def test_seam_matches_and_weld_chunks():
    top_index = np.array([10, 11])
    top_yx = np.array([[0.0, 0.0], [1.0, 2.0]])
    bottom_yx = np.array([[1.0, 2.0], [5.0, 5.0], [0.0, 0.0]])
    assert seam_matches(top_index, top_yx, bottom_yx).tolist() == [11, -1, 10]
    # two chunks sharing the plane z = 1: the two vertices on it are welded
    a = (0, 1, np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]]), np.array([[0, 1, 2]]))
    b = (1, 2, np.array([[1.0, 0, 0], [1, 1, 0], [2, 0, 0]]), np.array([[0, 1, 2]]))
    v, f = weld_chunks([a, b])
    assert v.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [2, 0, 0]]
    assert f.tolist() == [[0, 1, 2], [1, 2, 3]]
    # an empty chunk between them: nothing to weld to
    empty = (1, 2, np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    c = (2, 3, np.array([[2.0, 0, 0], [2, 1, 0], [3, 0, 0]]), np.array([[0, 1, 2]]))
    v, f = weld_chunks([a, empty, c])
    assert len(v) == 6 and f.tolist() == [[0, 1, 2], [3, 4, 5]]
    assert weld_chunks([empty]) == (None, None)


def test_window_to_mm():
    w = MeshingWindow(1, 5, 2, 6, 3, 7, 1, 0.0)
    vz = np.array([[0.0, 0.0, 0.0], [2.0, 1.5, 0.5]])  # (virtual slice, row, column)
    v = window_to_mm(vz, w, (0.05, 0.04, 0.03), (1.0, 2.0, 3.0))
    # column 0 of the window is column x0 - pad = 2 of the volume, row 0 row 1, slice 0 slice 0
    assert np.allclose(v[0], [2 * 0.03 + 1.0, 1 * 0.04 + 2.0, 0 * 0.05 + 3.0])
    assert np.allclose(v[1], [2.5 * 0.03 + 1.0, 2.5 * 0.04 + 2.0, 2 * 0.05 + 3.0])


# ----------------------------------------------------------------------------- island steps


_CUBE_FACES = np.array([[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
                        [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]])


def _box(lo, size):
    """A closed box mesh (12 outward triangles) with corner ``lo`` and side lengths ``size`` (x, y, z)."""
    corners = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float)
    return np.asarray(lo, float) + corners * np.asarray(size, float), _CUBE_FACES.copy()


def _three_boxes():
    """A 10 mm cube (1000 mm³), a 1 mm cube (1 mm³) and a 1 x 1 x 10 mm rod (10 mm³)."""
    parts = [_box((0, 0, 0), (10, 10, 10)), _box((20, 0, 0), (1, 1, 1)), _box((30, 0, 0), (1, 1, 10))]
    verts = np.concatenate([p[0] for p in parts])
    faces = np.concatenate([p[1] + 8 * k for k, p in enumerate(parts)])
    return verts, faces


def test_measure_components_of_three_boxes():
    verts, faces = _three_boxes()
    c = measure_components(verts, faces)
    assert c.n == 3 and c.face_label.tolist() == [0] * 12 + [1] * 12 + [2] * 12
    assert np.allclose(c.volume_mm3, [1000.0, 1.0, 10.0]) and c.faces.tolist() == [12, 12, 12]
    assert np.allclose(c.lo_mm[1], [20, 0, 0]) and np.allclose(c.hi_mm[2], [31, 1, 10])
    # a box's 8 corners have the variance side²/4 along each side: the "uniform rod" length
    # is 2 sqrt(3 var), the thickness the diameter of the cylinder of that length and volume
    side = 10.0
    length = 2 * np.sqrt(3 * side**2 / 4)
    diameter = 2 * np.sqrt(side**3 / (np.pi * length))
    assert c.length_mm[0] == pytest.approx(length) and c.elongation[0] == pytest.approx(length / diameter)
    rod_length = 2 * np.sqrt(3 * 10.0**2 / 4)
    assert c.length_mm[2] == pytest.approx(rod_length)
    assert c.elongation[2] == pytest.approx(rod_length / (2 * np.sqrt(10.0 / (np.pi * rod_length))))
    assert c.rod[0] == pytest.approx(1.0) and c.rod[2] == pytest.approx(10.0)  # sqrt(var 25 / var 0.25)
    with pytest.raises(InputError, match="no faces"):
        measure_components(verts, np.zeros((0, 3), np.int64))


def test_island_floor_is_the_largest_of_the_three_floors():
    vols = np.array([100.0, 3.0])
    assert island_floor_mm3(vols, 2.0, 64, 0.001, 0.1) == pytest.approx(10.0)  # 10 % of 100 mm³
    assert island_floor_mm3(vols, 20.0, 64, 0.001, 0.1) == 20.0
    assert island_floor_mm3(vols, 2.0, 64, 1.0, 0.1) == 64.0  # 64 voxels of 1 mm³
    assert island_floor_mm3(vols, 0.0, 0.0, 1.0, 0.0) == 0.0


def test_classify_islands_keeps_the_body_and_the_rod():
    verts, faces = _three_boxes()
    c = measure_components(verts, faces)
    assert is_elongated(c, voxel_mm=1.0).tolist() == [False, False, True]
    assert is_elongated(c, voxel_mm=2.0).tolist() == [False, False, False]  # 17 mm < 10 voxels of 2 mm
    keep, spared = classify_islands(c, 64.0, voxel_mm=1.0)
    assert keep.tolist() == [True, False, True] and spared.tolist() == [False, False, True]
    keep, spared = classify_islands(c, 64.0, keep_elongated=False, voxel_mm=1.0)
    assert keep.tolist() == [True, False, False] and not spared.any()
    keep, spared = classify_islands(c, 64.0, keep_largest=2, voxel_mm=1.0)  # by volume: 1000, 10
    assert keep.tolist() == [True, False, True] and not spared.any()
    keep, _ = classify_islands(c, 0.0, min_island_faces=13, keep_elongated=False)
    assert not keep.any()
    keep, _ = classify_islands(c, 0.5, voxel_mm=1.0)
    assert keep.all()
    report = island_report(c, *classify_islands(c, 64.0, voxel_mm=1.0), 64.0)
    assert (report["components"], report["kept"], report["removed"], report["kept_elongated"]) == (3, 2, 1, 1)
    assert report["kept_mm3"] == pytest.approx(1010.0) and report["largest_kept_mm3"] == pytest.approx(1000.0)
    assert report["removed_mm3"] == pytest.approx(1.0) and report["floor_mm3"] == 64.0
    (piece,) = report["largest_removed"]
    assert piece["faces"] == 12 and piece["bbox_mm"] == {"min": [20.0, 0.0, 0.0], "max": [21.0, 1.0, 1.0]}


def test_classify_islands_on_two_balls_and_a_thin_tube():
    """Marching-cubes pieces: a ball of radius 10 voxels (body), one of radius 1.6 (speck) and
    a straight tube one voxel across and 40 long (below 64 voxels, kept for its shape)."""
    vol = np.zeros((50, 50, 50), np.uint8)
    z, y, x = np.ogrid[:50, :50, :50]
    vol[(z - 20) ** 2 + (y - 20) ** 2 + (x - 20) ** 2 <= 100] = 200
    vol[(z - 10) ** 2 + (y - 42) ** 2 + (x - 42) ** 2 <= 1.6**2] = 200
    vol[5:45, 42, 8] = 200
    v, f = M.isosurface(vol, 100, (1.0, 1.0, 1.0))
    c = measure_components(*M.compact_mesh(v, f))
    order = np.argsort(c.lo_mm[:, 0])  # by x: tube (x ~ 8), body (x ~ 10), speck (x ~ 40)
    tube, body, speck = order
    assert c.volume_mm3[body] == pytest.approx(4 / 3 * np.pi * 10**3, rel=0.05)
    assert c.volume_mm3[tube] < 64 and c.volume_mm3[speck] < 64
    floor = island_floor_mm3(c.volume_mm3, 0.0, 64, 1.0, 0.0)
    keep, spared = classify_islands(c, floor, voxel_mm=1.0)
    assert keep[body] and keep[tube] and not keep[speck] and spared[tube] and not spared[body]
    keep, _ = classify_islands(c, floor, keep_elongated=False, voxel_mm=1.0)
    assert keep.tolist() == [i == body for i in range(3)]


# ----------------------------------------------------------------------------- pipeline steps


def test_decimation_target():
    assert decimation_target(1000, 0.25) == 250
    assert decimation_target(1001, 0.5) == 500  # 500.5 rounds to the even 500
    assert decimation_target(1000, 0.25, 300) == 300
    assert decimation_target(1000, 0.25, 5000) == 1000  # never more than there are
    for bad in (0.0, 1.5):
        with pytest.raises(InputError, match="decimate_ratio"):
            decimation_target(1000, bad)


def test_smoothing_report():
    r = smoothing_report("taubin", 10, 200.0, 198.0)
    assert r == {"method": "taubin", "iterations": 10, "volume_before_mm3": 200.0, "volume_after_mm3": 198.0,
                 "volume_change_pct": pytest.approx(-1.0)}
    assert smoothing_report("none", 0, 0.0, 0.0)["volume_change_pct"] == 0.0


def test_shift_to_registered_frame():
    stats = {"bbox_mm": {"min": [0.0, 0.0, 0.0], "max": [1.0, 2.0, 3.0]},
             "islands": {"largest_removed": [{"bbox_mm": {"min": [5.0, 5.0, 5.0], "max": [6.0, 6.0, 6.0]}}]}}
    verts, removed = np.zeros((2, 3)), np.ones((1, 3))
    v, rv = shift_to_registered_frame(verts, removed, stats, (0.5, 0.25, 1.0))
    assert v.tolist() == [[0.5, 0.25, 1.0]] * 2 and rv.tolist() == [[1.5, 1.25, 2.0]]
    assert stats["bbox_mm"] == {"min": [0.5, 0.25, 1.0], "max": [1.5, 2.25, 4.0]}
    assert stats["islands"]["largest_removed"][0]["bbox_mm"] == {"min": [5.5, 5.25, 6.0], "max": [6.5, 6.25, 7.0]}
    assert stats["origin_shift_mm_xyz"] == [0.5, 0.25, 1.0] and verts.tolist() == [[0.0] * 3] * 2  # input kept
    v, rv = shift_to_registered_frame(verts, removed, stats, (0.0, 0.0, 0.0))
    assert v is verts and rv is removed and stats["origin_shift_mm_xyz"] == [0.0, 0.0, 0.0]


def test_mesh_specimen_writes_removed_islands_and_timings(tmp_path):
    """A cube and a speck: the speck goes to the removed-islands PLY, where it was; without
    islands that file is an empty, valid PLY. The timings go to their own file."""
    vol = np.zeros((30, 30, 30), np.uint8)
    vol[5:20, 5:20, 5:20] = 200
    vol[25:27, 25:27, 25:27] = 200  # 8 voxels < 64
    tif = tmp_path / "whole.tif"
    write_volume_tiff(tif, vol, (1000.0, 1000.0, 1000.0))
    (tmp_path / "threshold.json").write_text(json.dumps({"threshold": 100}))
    out = {k: tmp_path / f"m.{k}" for k in ("ply", "stl", "obj", "glb")}
    kw = dict(out_ply=out["ply"], out_stl=out["stl"], out_obj=out["obj"], out_glb=out["glb"],
              stats_json=tmp_path / "s.json", timing_json=tmp_path / "t.json", removed_ply=tmp_path / "r.ply")
    stats = M.mesh_specimen(tif, tmp_path / "threshold.json", MeshParams(smooth_method="none"), **kw)
    assert stats["islands"]["removed"] == 1
    rv, rf = MIO.read_mesh(tmp_path / "r.ply")
    assert len(rf) > 0 and np.all(rv > 24) and np.all(rv < 27)
    timings = json.loads((tmp_path / "t.json").read_text())["timings_s"]
    assert list(timings) == ["tube_level_s", "downsample_s", "marching_cubes_s", "clean_s", "smooth_s", "decimate_s", "stats_s",
                             "read_s", "export_s", "total_s"]
    assert "timings_s" not in json.loads((tmp_path / "s.json").read_text())
    stats = M.mesh_specimen(tif, tmp_path / "threshold.json", MeshParams(min_island_voxels=0, screen_grains=False), **kw)
    assert stats["islands"]["removed"] == 0
    header = (tmp_path / "r.ply").read_bytes().split(b"end_header")[0]  # readers refuse an empty mesh
    assert header.startswith(b"ply") and b"element vertex 0" in header and b"element face 0" in header


def test_downsample_volume_is_the_block_mean():
    """A linear ramp: each block's mean is the ramp at the block's centre; trailing voxels
    that do not fill a block are dropped; chunking does not change the result."""
    k, j, i = np.meshgrid(np.arange(5), np.arange(5), np.arange(7), indexing="ij")
    vol = (24 * k + 6 * j + i).astype(np.uint16)
    out = downsample_volume(vol, 2, chunk_blocks=1)
    assert out.dtype == np.float32 and out.shape == (2, 2, 3)
    kk, jj, ii = np.meshgrid(np.arange(2), np.arange(2), np.arange(3), indexing="ij")
    assert np.array_equal(out, 24 * (2 * kk + 0.5) + 6 * (2 * jj + 0.5) + (2 * ii + 0.5))
    assert np.array_equal(downsample_volume(vol, 2, chunk_blocks=16), out)
    assert downsample_volume(vol, 1) is vol
    with pytest.raises(InputError, match="fewer than 2 voxels"):
        downsample_volume(vol, 3)
    with pytest.raises(InputError, match="integer >= 1"):
        downsample_volume(vol, 0)


# ----------------------------------------------------------------------------- OME-Zarr, slab by slab


def _zarr_case(tmp_path, shape=(37, 45, 51), seed=1):
    """A grey ellipsoid touching the box's faces, specks (islands) and an empty slab; as a
    volume TIFF and as an OME-Zarr of the same array (8 x 16 x 16 chunks)."""
    from zarr_files import write_omezarr

    rng = np.random.default_rng(seed)
    z, y, x = np.mgrid[: shape[0], : shape[1], : shape[2]]
    r = np.sqrt(((z - 18) / 22.0) ** 2 + ((y - 22) / 26.0) ** 2 + ((x - 25) / 29.0) ** 2)
    vol = np.clip(255 * (1.2 - r) * 2 + rng.normal(0, 8, r.shape), 0, 255).astype(np.uint8)
    vol[2:4, 2:4, 2:4] = 250
    vol[30:33] = 0
    vol[31, 20, 20] = 240
    write_volume_tiff(tmp_path / "whole.tif", vol, (50.0, 40.0, 40.0))
    write_omezarr(tmp_path / "whole.ome.zarr", vol, (50.0, 40.0, 40.0), chunks=(8, 16, 16))
    (tmp_path / "threshold.json").write_text(json.dumps({"threshold": 120}))
    (tmp_path / "whole.json").write_text(json.dumps({"z_factor": 2, "xy_factor": 3}))
    return vol


def _mesh_files(tmp_path, volume, out, params, **kw):
    out.mkdir()
    M.mesh_specimen(volume, tmp_path / "threshold.json", params, out_ply=out / "whole.ply", out_stl=out / "whole.stl",
                    out_obj=out / "whole.obj", out_glb=out / "whole.glb", stats_json=out / "whole_stats.json",
                    removed_ply=out / "whole_removed.ply", qc_strict=False, specimen="sp", **kw)
    return {p.name: p.read_bytes().replace(str(volume).encode(), b"VOL").replace(str(out).encode(), b"OUT")
            for p in sorted(out.iterdir())}


@pytest.mark.parametrize("params", [MeshParams(), MeshParams(downsample=2, close_boundary=False)])
def test_mesh_specimen_from_omezarr_is_byte_identical_to_the_tiff(tmp_path, monkeypatch, params):
    """The same array meshed from its TIFF (read whole) and from its OME-Zarr (slabs of 2000
    voxels, misaligned with the chunks): the same bytes in every file (the stats name the
    volume read); the mesh is shifted by the volume JSON named explicitly."""
    _zarr_case(tmp_path)
    monkeypatch.setattr("grindstack.mesh.slabs.SLAB_VOXELS", 2000)
    tif = _mesh_files(tmp_path, tmp_path / "whole.tif", tmp_path / "tif", params)
    zarr = _mesh_files(tmp_path, tmp_path / "whole.ome.zarr", tmp_path / "zarr", params,
                       volume_json=tmp_path / "whole.json")
    assert list(zarr) == ["whole.glb", "whole.obj", "whole.ply", "whole.stl", "whole_removed.ply", "whole_stats.json"]
    assert zarr == tif
    stats = json.loads(zarr["whole_stats.json"])
    assert stats["origin_shift_mm_xyz"] == pytest.approx([0.04 / 3, 0.04 / 3, 0.0125 * params.downsample ** 0])
    assert stats["islands"]["removed"] >= 1 and b"o whole" in zarr["whole.obj"] or b"whole" in zarr["whole.glb"]


def test_omezarr_needs_its_volume_json(tmp_path):
    _zarr_case(tmp_path)
    with pytest.raises(InputError, match=r"whole\.ome\.zarr.*volume_json"):
        _mesh_files(tmp_path, tmp_path / "whole.ome.zarr", tmp_path / "o", MeshParams())
    assert volume_name(tmp_path / "whole.ome.zarr") == "whole" == volume_name(tmp_path / "whole.tif")


def test_slab_passes_equal_the_whole_volume_formulas(tmp_path, monkeypatch):
    """Grey summary, boundary occupancy and meshing window of a Zarr read in slabs of 2000
    voxels equal the whole-array formulas (flat[::step] sample, face means, box)."""
    from grindstack.omezarr import open_level

    vol = _zarr_case(tmp_path)
    arr = open_level(tmp_path / "whole.ome.zarr", 0)
    monkeypatch.setattr("grindstack.mesh.slabs.SLAB_VOXELS", 2000)
    step = max(1, vol.size // 5000)
    assert np.array_equal(grey_sample(arr, 5000), vol.reshape(-1)[::step])
    g = grey_summary(arr, 5000)
    assert g["min"] == 0.0 and g["max"] == float(vol.max()) and g["p50"] == float(np.percentile(vol.reshape(-1)[::step], 50))
    occ = boundary_occupancy(arr, 120)
    faces = {"z0": vol[0], "z1": vol[-1], "y0": vol[:, 0], "y1": vol[:, -1], "x0": vol[:, :, 0], "x1": vol[:, :, -1]}
    assert occ == {k: float(np.mean(a > 120)) for k, a in faces.items()} and 0 < occ["x0"] < 1
    assert meshing_window(arr, 120.5, True) == meshing_window(vol, 120.5, True)
    above = np.argwhere(vol > 120.5)
    w = meshing_window(arr, 120.5, False)
    assert (w.z0, w.y0, w.x0) == tuple(np.maximum(above.min(0) - 1, 0))


def test_block_mean_view_is_the_average_down(tmp_path):
    from grindstack.omezarr import open_level

    vol = _zarr_case(tmp_path)
    view = downsample_volume(open_level(tmp_path / "whole.ome.zarr", 0), 2)
    assert isinstance(view, BlockMeanView) and view.shape == (18, 22, 25) and view.read_factor == 8
    full = downsample_volume(vol, 2)
    assert np.array_equal(view[3:11, 5:9, 2:20], full[3:11, 5:9, 2:20])
    assert np.array_equal(view[-1], full[-1]) and np.array_equal(view[:, 0], full[:, 0])
    assert full[1, 2, 3] == np.float32(vol[2:4, 4:6, 6:8].mean())


def test_isosurface_of_a_zarr_with_seams_equals_the_array(tmp_path):
    from grindstack.omezarr import open_level

    vol = _zarr_case(tmp_path)
    arr = open_level(tmp_path / "whole.ome.zarr", 0)
    for a, b in ((vol, arr), (downsample_volume(vol, 2), downsample_volume(arr, 2))):
        v1, f1 = M.isosurface(a, 120, (0.05, 0.04, 0.04), chunk_slices=3)
        v2, f2 = M.isosurface(b, 120, (0.05, 0.04, 0.04), chunk_slices=3)
        assert np.array_equal(v1, v2) and np.array_equal(f1, f2) and len(f1) > 1000


class _CountingArray:
    """An array that records the voxels of every read (``arr[...]``)."""

    def __init__(self, a):
        self.a, self.shape, self.dtype, self.ndim, self.reads = a, a.shape, a.dtype, a.ndim, []

    def __getitem__(self, key):
        out = self.a[key]
        self.reads.append(out.size)
        return out


def test_the_pipeline_reads_a_lazy_volume_in_slabs(tmp_path, monkeypatch):
    """No read of a lazy volume is larger than a slab (or a marching-cubes chunk): the
    volume is never held whole."""
    vol = _zarr_case(tmp_path, shape=(60, 45, 51))
    monkeypatch.setattr("grindstack.mesh.slabs.SLAB_VOXELS", 5000)
    monkeypatch.setattr("grindstack.mesh.surface.MARCH_CHUNK_VOXELS", 5000)
    for f in (1, 2):
        src = _CountingArray(vol)
        _, fc, stats, _ = _mesh_pipeline([src], 120, (50.0, 40.0, 40.0), MeshParams(downsample=f))
        # slabs of 2 source slices (4590 voxels); marching-cubes chunks of 5000 meshed voxels, at least 5
        # slices of the window (f³ source voxels each): f=1 11475, f=2 35200 voxels; the volume 137700
        assert len(src.reads) > 20 and max(src.reads) <= (11475, 35200)[f - 1], (f, max(src.reads))
        assert stats["faces"] > 100


_MEMORY_CHILD = r"""
import json, sys
from pathlib import Path
import pymeshlab, skimage.measure  # the libraries, loaded before the baseline
from grindstack import mesh as M
from grindstack.mesh import mesh_specimen, slabs, surface  # the pipeline's modules (loaded on first use) too
from grindstack.params import MeshParams
def vm(key):
    line = next(l for l in Path("/proc/self/status").read_text().splitlines() if l.startswith(key + ":"))
    return int(line.split()[1]) * 1024
d = Path(sys.argv[1])
slabs.SLAB_VOXELS = surface.MARCH_CHUNK_VOXELS = 2_000_000
base = vm("VmRSS")
stats = M.mesh_specimen(d / "v.ome.zarr", d / "threshold.json", MeshParams(downsample=int(sys.argv[2])),
                        out_ply=d / "m.ply", out_stl=d / "m.stl", out_obj=d / "m.obj", out_glb=d / "m.glb",
                        stats_json=d / "s.json", volume_json=d / "v.json", qc_strict=False)
print(json.dumps({"base": base, "peak": vm("VmHWM"), "faces": stats["decimation"]["faces_before"]}))
"""


def test_meshing_an_omezarr_holds_a_slab_not_the_volume(tmp_path):
    """A 160 MB uint8 OME-Zarr (a few blobs) meshed in a child process with slabs of 2 M
    voxels: its memory grows by less than 0.6 x the volume plus the mesh's working set (400
    bytes per marching-cubes face: measured 300-400 with the clean-up, the decimation and its
    deviation; the TIFF path holds the whole volume: growth > 1 x volume)."""
    import subprocess
    import sys

    import zarr

    shape = (160, 1000, 1000)
    g = zarr.open_group(str(tmp_path / "v.ome.zarr"), mode="w", zarr_format=2)
    a = g.create_array("0", shape=shape, dtype="uint8", chunks=(8, 256, 256))
    y, x = np.ogrid[: shape[1], : shape[2]]
    for z0 in range(0, shape[0], 16):
        z = np.arange(z0, z0 + 16)[:, None, None]
        slab = np.full((16,) + shape[1:], 20, np.uint8)
        for cz, cy, cx, r in ((40, 300, 300, 25), (100, 600, 700, 35), (64, 800, 250, 20)):
            slab[((z - cz) ** 2 + (y - cy) ** 2 + (x - cx) ** 2) < r * r] = 200
        a[z0 : z0 + 16] = slab
    g.attrs["multiscales"] = [{"version": "0.4", "axes": [{"name": n, "type": "space", "unit": "micrometer"}
                                                          for n in "zyx"],
                               "datasets": [{"path": "0", "coordinateTransformations": [
                                   {"type": "scale", "scale": [50.0, 40.0, 40.0]}]}]}]
    (tmp_path / "threshold.json").write_text(json.dumps({"threshold": 110}))
    (tmp_path / "v.json").write_text(json.dumps({"z_factor": 1, "xy_factor": 1}))
    volume = float(np.prod(shape))
    for f in (1, 2):
        r = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, str(tmp_path), str(f)], capture_output=True,
                           text=True, check=True)
        m = json.loads(r.stdout.strip().splitlines()[-1])
        mesh = m["faces"] * 400.0
        print(f"downsample {f}: growth {(m['peak'] - m['base']) / 2**20:.0f} MiB = {(m['peak'] - m['base']) / volume:.2f}"
              f" x volume, {m['faces']} marching-cubes faces")
        assert m["faces"] > 10_000
        # measured 0.50-0.55 x volume + the mesh here (2026-12-24: 0.553 once in a fresh-clone CI run, 0.50-0.52
        # alone), against > 1 x volume for a path that holds the volume: 0.6 tells the two apart without the noise
        assert m["peak"] - m["base"] < 0.6 * volume + mesh, (f, (m["peak"] - m["base"]) / volume, mesh / volume)


# ----------------------------------------------------------------------------- pieces kept by rule


def _tube_and_speckle_chain(seed: int = 0) -> np.ndarray:
    """A noisy matrix (80 ± 8) holding a body (a ball of radius 12 voxels, 220), a detached
    thin tube (radius 1.6 voxels, through every slice, at column 44, 220, blurred by 0.6
    voxel in the slice plane) and a speckle chain (a wandering line of voxels just above the
    threshold 120, at 121..130: matrix speckle, not fossil) at column ~56, row ~10."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    shape = (40, 48, 64)
    z, y, x = np.ogrid[: shape[0], : shape[1], : shape[2]]
    ideal = ((z - 20) ** 2 + (y - 24) ** 2 + (x - 20) ** 2 <= 12**2) | ((y - 24 + 0 * z) ** 2 + (x - 44) ** 2 <= 1.6**2)
    vol = 80 + 140 * ndimage.gaussian_filter(ideal.astype(float), (0, 0.6, 0.6)) + rng.normal(0, 8, shape)
    cy, cx = 10.0, 56.0
    for k in range(8, 32):
        cy, cx = cy + rng.uniform(-0.7, 0.7), cx + rng.uniform(-0.7, 0.7)
        j, i = int(round(cy)), int(round(cx))
        vol[k, j, i] = rng.uniform(124, 130)
        if rng.random() < 0.5:
            vol[k, j, i + 1] = rng.uniform(121, 127)
    return np.clip(np.round(vol), 0, 255).astype(np.uint8)


def test_speckle_chain_removed_and_thin_tube_kept_by_rule_with_thumbnails(tmp_path):
    """Both are long and thin and below the floors (1000 voxels); the volume tells them
    apart: the tube's core is ~13 matrix sigmas above the threshold through all 40 slices
    with a steady cross-section, the chain's < 1.5 sigma. The tube is kept and listed as kept
    by the rule (box in mm, thumbnail, evidence), the chain removed (in the removed PLY) and
    listed as rejected; the QC page shows both, escaped."""
    from PIL import Image

    from grindstack.qc import specimen_summary, write_report

    vol = _tube_and_speckle_chain()
    tif = tmp_path / "whole.tif"
    write_volume_tiff(tif, vol, (1000.0, 1000.0, 1000.0))
    (tmp_path / "threshold.json").write_text(json.dumps({"threshold": 120}))
    out = {k: tmp_path / f"m.{k}" for k in ("ply", "stl", "obj", "glb")}
    pieces = tmp_path / "whole_pieces"
    st = M.mesh_specimen(tif, tmp_path / "threshold.json",
                         MeshParams(min_island_voxels=1000, smooth_method="none", decimate_ratio=1.0),
                         out_ply=out["ply"], out_stl=out["stl"], out_obj=out["obj"], out_glb=out["glb"],
                         stats_json=tmp_path / "s.json", removed_ply=tmp_path / "r.ply", pieces_dir=pieces)
    isl = st["islands"]
    assert isl["matrix"]["median"] == pytest.approx(80, abs=1) and isl["matrix"]["sigma"] == pytest.approx(8, rel=0.1)
    (tube,) = isl["kept_by_rule"]
    assert isl["kept"] == 2 and isl["kept_elongated"] == 1
    lo, hi = np.array(tube["bbox_mm"]["min"]), np.array(tube["bbox_mm"]["max"])
    assert np.allclose((lo + hi)[:2] / 2, [44, 24], atol=0.5) and hi[2] - lo[2] > 39  # x, y mm; every slice
    assert tube["contrast_sigma"] > 8 and tube["bins"] >= 38 and tube["cross_section_cv"] < 0.2
    chain = isl["rejected_by_rule"][0]
    assert chain["contrast_sigma"] < 1.5 and "too faint" in chain["why"]
    assert np.allclose(np.array(chain["bbox_mm"]["min"])[:2], [56, 10], atol=3)
    rv, _ = MIO.read_mesh(tmp_path / "r.ply")
    assert np.any(np.all(np.abs(rv[:, :2] - np.array(chain["bbox_mm"]["min"])[:2]) < 2, axis=1))  # removed
    assert not np.any(np.hypot(rv[:, 0] - 44, rv[:, 1] - 24) < 2)  # the tube is not among the removed
    for p in (tube, chain):
        with Image.open(p["thumbnail"]) as im:
            assert im.size[1] >= 96 and Path(p["thumbnail"]).parent == pieces
    checks = {c["name"]: c for c in st["qc"]}
    assert checks["kept_by_rule"]["value"] == 1 and checks["kept_by_rule"]["level"] == "ok"
    assert "kept as thin tubes" in checks["kept_by_rule"]["message"]
    # qc.json lists them; the page shows their thumbnails, the text escaped
    summary = specimen_summary("a<b", {"mesh whole": tmp_path / "s.json"}, {})
    listed = summary["stages"]["mesh whole"]["pieces"]
    assert [p["verdict"] for p in listed][:2] == ["kept", "removed"] and listed[0]["bbox_mm"] == tube["bbox_mm"]
    listed[0]["why"] += " <script>"
    write_report([summary], tmp_path / "qc.html")
    page = (tmp_path / "qc.html").read_text()
    assert page.count("data:image/png;base64") >= 2 and "&lt;script&gt;" in page and "<script>" not in page


def test_piece_verdict_and_matrix_spread():
    from grindstack import pieces as P

    rng = np.random.default_rng(1)
    spread = P.matrix_spread(np.concatenate([rng.normal(50, 5, 20000), np.full(500, 200.0)]), 100.0)
    assert spread["median"] == pytest.approx(50, abs=0.3) and spread["sigma"] == pytest.approx(5, rel=0.05)
    assert P.matrix_spread(np.zeros(100, np.uint8), 100)["sigma"] == 1.0  # a flat matrix: one grey step
    ok = {"contrast_sigma": 4.0, "bins": 10, "cross_section_cv": 0.2, "body_distance_px": 40.0}
    assert P.verdict(ok)[0]
    assert not P.verdict({**ok, "contrast_sigma": 2.5})[0]  # faint, far from the body
    assert P.verdict({**ok, "contrast_sigma": 2.5, "body_distance_px": 2.0})[0]  # faint, next to it
    assert "not a steady tube" in P.verdict({**ok, "cross_section_cv": 0.9})[1]
    assert not P.verdict({**ok, "bins": 2})[0]


# ----------------------------------------------------------------------------- smoothing and decimation fidelity


def _ball_and_thin_spine_sdf(z_mm, y_mm, x_mm):
    """Signed distance (mm) of a ball (radius 0.22 mm) with a thin spine (radius 0.0192 mm =
    1.6 px of 12 µm) sticking out along x, the union of the two."""
    ball = np.sqrt((x_mm - 0.30) ** 2 + (y_mm - 0.29) ** 2 + (z_mm - 0.36) ** 2) - 0.22
    along = np.clip(x_mm, 0.30, 0.70)
    spine = np.sqrt((x_mm - along) ** 2 + (y_mm - 0.29) ** 2 + (z_mm - 0.36) ** 2) - 0.0192
    return np.minimum(ball, spine)


def _ball_and_thin_spine_samples(step_mm=0.0015):
    """Area-weighted points on the analytic surface of :func:`_ball_and_thin_spine_sdf`
    (not a mesh of it): the ball's sphere outside the spine, the spine's cylinder outside
    the ball and its hemispherical tip, about one point per ``step_mm`` squared. Returns
    ``(points (n, 3) x y z mm, weights (n,) mm²)``."""
    parts = []

    def sphere(c, r, keep):
        n = int(4 * np.pi * r * r / step_mm**2) + 1
        i = np.arange(n) + 0.5  # Fibonacci points: equal areas
        phi, theta = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
        p = np.asarray(c) + r * np.stack([np.cos(phi), np.sin(phi) * np.cos(theta), np.sin(phi) * np.sin(theta)], 1)
        parts.append((p[keep(p)], np.full(int(keep(p).sum()), 4 * np.pi * r * r / n)))

    r = 0.0192
    sphere((0.30, 0.29, 0.36), 0.22, lambda p: _ball_and_thin_spine_sdf(p[:, 2], p[:, 1], p[:, 0]) > -1e-12)
    sphere((0.70, 0.29, 0.36), r, lambda p: p[:, 0] > 0.70)
    xs = np.arange(0.30, 0.70, step_mm) + step_mm / 2
    nt = int(2 * np.pi * r / step_mm) + 1
    t = 2 * np.pi * (np.arange(nt) + 0.5) / nt
    x, t = np.meshgrid(xs, t, indexing="ij")
    p = np.stack([x.ravel(), 0.29 + r * np.cos(t.ravel()), 0.36 + r * np.sin(t.ravel())], 1)
    outside = np.linalg.norm(p - [0.30, 0.29, 0.36], axis=1) > 0.22
    parts.append((p[outside], np.full(int(outside.sum()), 2 * np.pi * r * step_mm / nt)))
    return np.concatenate([q for q, _ in parts]), np.concatenate([w for _, w in parts])


def _against_ball_and_thin_spine(verts, faces, px):
    """Area-weighted mean distances (px) of a mesh to the analytic surface and back: mesh
    -> truth the analytic signed distance at the mesh's samples (exact outside the shape
    and inside away from the spine's root), truth -> mesh from
    :func:`_ball_and_thin_spine_samples` to the mesh's triangles."""
    from grindstack.fidelity import point_distances_mm, surface_samples

    q, wq, _ = surface_samples(verts, faces)
    d_mt = np.abs(_ball_and_thin_spine_sdf(q[:, 2], q[:, 1], q[:, 0])) / px
    t, wt = _ball_and_thin_spine_samples()
    d_tm = point_distances_mm(t, verts, faces, 6 * px) / px
    return {"mesh_to_truth": {"mean_px": float((d_mt * wq).sum() / wq.sum())},
            "truth_to_mesh": {"mean_px": float((d_tm * wt).sum() / wt.sum())}}


def test_smoothing_and_decimation_keep_marching_cubes_fidelity():
    """12 µm pixels, 30 µm slices (2.5 px): each slice is the shape's cross-section blurred
    in the slice plane (a staircase across slices, as photographed). The shipped smoothing
    (Taubin; and constrained to 0.25 voxel per vertex) and decimation (to 25 % under the
    0.08-voxel bound) add at most 0.1 px (in-plane pixels) to raw marching cubes' mean
    distance from the analytic surface, either way; no vertex moves more than the constraint.
    The truth is the analytic surface itself (its distance function and points on it), not
    a mesh of it made by the isosurface under test."""
    from scipy import ndimage

    px, dz = 0.012, 0.030
    z, y, x = np.ogrid[:24, :48, :64]
    ideal = _ball_and_thin_spine_sdf(z * dz, y * px, x * px) < 0
    vol = np.round(40 + 160 * ndimage.gaussian_filter(ideal.astype(float), (0, 0.7, 0.7))).astype(np.uint8)
    p = MeshParams()
    rv, rf = M.isosurface(vol, 120, (dz, px, px))
    raw = _against_ball_and_thin_spine(rv, rf, px)
    for shift in (p.smooth_max_shift_voxels, 0.25):  # the shipped smoothing, and constrained
        sv, sf = smooth_mesh(rv, rf, max_shift_mm=shift * px)
        if shift:
            assert np.linalg.norm(sv - rv, axis=1).max() <= shift * px * (1 + 1e-9)
        dv, df, dev = bounded_decimate(sv, sf, ratio=p.decimate_ratio, max_mean_mm=p.decimate_max_mean_voxels * px)
        assert dev["mean_mm"] <= p.decimate_max_mean_voxels * px and len(df) < 0.6 * len(rf)
        out = _against_ball_and_thin_spine(dv, df, px)
        for way in ("mesh_to_truth", "truth_to_mesh"):
            assert raw[way]["mean_px"] < 0.3, raw[way]  # measured 0.18 px both ways
            assert out[way]["mean_px"] - raw[way]["mean_px"] <= 0.1, (shift, way, raw[way], out[way])
