"""Known-answer tests of the isosurface mesh stage (grindstack.mesh)."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from grindstack import mesh as M
from grindstack.io import InputError, read_image, write_volume_tiff

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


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
    n = M.vertex_normals(v2, f2)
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
    v, f, stats = M.mesh_volume(vol, 100, (1000.0, 1000.0, 1000.0), decimate_ratio=0.10)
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
    v, f = M.smooth_mesh(v, f)
    target = len(f) // 5
    plain_v, plain_f = M.fast_simplify(v, f, target)  # fewer faces than max_faces: one pass
    slab_v, slab_f = M.fast_simplify(v, f, target, max_faces=len(f) // 4)
    topo = M.edge_topology(slab_f)
    assert topo["boundary_edges"] == 0 and topo["inconsistent_edges"] == 0
    assert topo["non_manifold_edges"] <= M.edge_topology(plain_f)["non_manifold_edges"] + 2
    assert abs(len(slab_f) - target) <= 0.01 * target
    dev_slab = M.surface_deviation(v, slab_v, slab_f)
    dev_plain = M.surface_deviation(v, plain_v, plain_f)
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
    """Simulator truth. The true surface is the zero level of the phantom's signed distance
    on the slice planes (grindstack.simulate.truth_surface_mm); the perfectly segmented
    volume (the truth fossil, 0/200) goes through the whole mesh pipeline with the
    shipped settings (Taubin, decimation to 25 %). Bars: mean distance <= 0.5 voxel and
    95th percentile <= 1.5 voxels, from the mesh to the true surface and back; volume
    within 3 % of the truth's voxel-count volume (the unbiased estimate: the two surface
    estimates of this 4-voxel-thick shell differ by ~5 % in volume, the mesh lies between
    them); the genal spines (5 -> 2 voxels thick) stay attached to the body through
    decimation to 10 % of the faces."""
    from grindstack.simulate import load_truth, phantom_from_json, truth_sdf_px, truth_surface_mm

    fossil = load_truth(simulated_whole)["fossil"]
    assert np.array_equal(fossil, truth_sdf_px(simulated_whole) < 0)
    tv, tf = truth_surface_mm(simulated_whole)
    vol = np.where(fossil, 200, 0).astype(np.uint8)
    vox = 0.04
    v, f, st = M.mesh_volume(vol, 100, (40.0, 40.0, 40.0))
    d_mt = M.point_surface_distances(v, tv, tf) / vox
    d_tm = M.point_surface_distances(tv, v, f) / vox
    assert d_mt.mean() <= 0.5 and np.percentile(d_mt, 95) <= 1.5, (d_mt.mean(), np.percentile(d_mt, 95))
    assert d_tm.mean() <= 0.5 and np.percentile(d_tm, 95) <= 1.5, (d_tm.mean(), np.percentile(d_tm, 95))
    assert st["volume_mm3"] == pytest.approx(fossil.sum() * vox**3, rel=0.03)
    assert st["watertight"]

    phantom = phantom_from_json(json.loads((simulated_whole.parent / "simulation.json").read_text())["phantom"])
    v10, f10, st10 = M.mesh_volume(vol, 100, (40.0, 40.0, 40.0), decimate_ratio=0.10)
    assert st10["faces"] <= 0.11 * st10["decimation"]["faces_before"] and st10["watertight"]
    n, flab = M.connected_components(v10, f10)
    vlab = np.zeros(len(v10), np.int64)
    vlab[f10.reshape(-1)] = np.repeat(flab, 3)
    body = np.argmax(np.bincount(flab))
    from scipy.spatial import cKDTree

    tree = cKDTree(v10)
    for pts, radii in phantom.spines():  # axis points (mm, ideal frame = the mesh frame here)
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
    vc, fc = M.clean_mesh(v, f, min_island_mm3=20.0)
    sc = M.mesh_stats(vc, fc)
    assert sc["components"] == 1 and sc["volume_mm3"] == pytest.approx(12 * 20 * 20, rel=0.02)
    vk, fk = M.clean_mesh(v, f, min_island_mm3=0.0, keep_largest=1)
    assert M.mesh_stats(vk, fk)["faces"] == sc["faces"]
    island_faces = s["faces"] - sc["faces"]
    fraction = (s["volume_mm3"] - sc["volume_mm3"]) / sc["volume_mm3"]  # island / block
    for kw in ({"min_island_faces": island_faces + 1}, {"min_island_fraction": 1.01 * fraction}):
        vi, fi = M.clean_mesh(v, f, min_island_mm3=0.0, **kw)
        assert len(fi) == sc["faces"], kw
    for kw in ({"min_island_faces": island_faces}, {"min_island_fraction": 0.99 * fraction}):
        vi, fi = M.clean_mesh(v, f, min_island_mm3=0.0, **kw)
        assert len(fi) == s["faces"], kw
    with pytest.raises(InputError, match="min_island_mm3"):
        M.clean_mesh(v, f, min_island_mm3=1e9)


def test_downsample_keeps_position_in_mm():
    shape = (40, 48, 48)
    spacing = (0.05, 0.04, 0.04)
    x, y, z = _grid(shape, spacing)
    d = np.sqrt((x - 0.9) ** 2 + (y - 1.0) ** 2 + (z - 1.0) ** 2) - 0.6
    vol = _grey_from_distance(d / 0.04)
    _, _, s1 = M.mesh_volume(vol, 100, (50, 40, 40), decimate_ratio=1.0)
    _, _, s2 = M.mesh_volume(vol, 100, (50, 40, 40), downsample=2, decimate_ratio=1.0)
    assert s2["spacing_mm"] == {"z": 0.1, "y": 0.08, "x": 0.08}
    assert np.allclose(s1["bbox_mm"]["min"], s2["bbox_mm"]["min"], atol=0.04)
    assert np.allclose(s1["bbox_mm"]["max"], s2["bbox_mm"]["max"], atol=0.04)
    assert s2["volume_mm3"] == pytest.approx(s1["volume_mm3"], rel=0.03)


# ----------------------------------------------------------------------------- real data


def _testcube(tmp_path: Path) -> np.ndarray:
    zpath = _need(DATA / "spiers_testcube" / "TestCube_1pxTo1mm.zip")
    with zipfile.ZipFile(zpath) as zf:
        names = sorted(n for n in zf.namelist() if n.lower().endswith(".png"))
        zf.extractall(tmp_path, names)
    vol = np.stack([read_image(tmp_path / n)[:, :, 0] for n in names])
    return vol


@pytest.mark.parametrize("smooth", ["taubin", "none"])
def test_spiers_testcube(tmp_path, smooth):
    vol = _testcube(tmp_path)
    levels = np.unique(vol)
    assert len(levels) == 2
    # the cube (voxels 50-149) is the darker grey: invert so the material is bright
    vol = (levels.max() - vol).astype(np.uint8)
    thr = 0.5 * float(vol.max())
    _, _, s = M.mesh_volume(vol, thr, (1000.0, 1000.0, 1000.0), smooth_method=smooth)
    assert s["volume_mm3"] == pytest.approx(1.0e6, rel=0.01)
    assert s["area_mm2"] == pytest.approx(6.0e4, rel=0.02)
    assert s["components"] == 1 and s["watertight"]
    assert np.allclose(s["bbox_mm"]["size"], 100.0, atol=0.5)
    assert np.allclose(s["bbox_mm"]["min"], 49.5, atol=0.5)


def test_stent_one_component():
    from grindstack.io import read_volume_tiff

    vol, _ = read_volume_tiff(_need(DATA / "stent" / "stent.tif"))
    # grey levels come in steps of 62.5: 350 keeps the wires (>= 375) connected
    v, f, s = M.mesh_volume(vol, 350, (1000.0, 1000.0, 1000.0), downsample=2, keep_largest=1)
    assert s["components"] == 1 and s["watertight"]
    # the kept component is the stent (+ contrast-filled lumen), not a fragment: it
    # spans the stent's length (z ~ 35..225 mm) and its diameter
    size = np.array(s["bbox_mm"]["size"])
    assert size[2] > 180 and size[0] > 55 and size[1] > 50
    assert s["decimation"]["faces_after"] > 5000


def test_cthead_closed_skull():
    files = sorted((_need(DATA / "cthead")).glob("CThead_*.png"))
    vol = np.stack([read_image(p)[:, :, 0] for p in files])
    v, f, s = M.mesh_volume(vol, 1400, (2000.0, 1000.0, 1000.0), downsample=2, min_island_mm3=1.0)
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
        v, f = M.read_mesh(out[k])
        assert len(f) == stats["faces"], k
        assert len(v) == stats["vertices"], k
        assert np.allclose(v.min(axis=0), lo, atol=1e-4) and np.allclose(v.max(axis=0), hi, atol=1e-4), k
    doc, parts = M.read_glb(out["glb"])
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
        M.MeshPart("part", v, f, (0.8, 0.7, 0.6, 1.0), colours),
        M.MeshPart("counterpart", v + [20.0, 0, 0], f, (0.3, 0.4, 0.9, 1.0)),
    ]
    M.export_glb(parts, tmp_path / "pair.glb")
    doc, back = M.read_glb(tmp_path / "pair.glb")
    assert len(doc["meshes"]) == 2 and len(doc["materials"]) == 2 and len(doc["nodes"]) == 2
    assert [p.name for p in back] == ["part", "counterpart"]
    assert doc["materials"][1]["pbrMetallicRoughness"]["baseColorFactor"] == [0.3, 0.4, 0.9, 1.0]
    assert "COLOR_0" in doc["meshes"][0]["primitives"][0]["attributes"]
    assert np.array_equal(back[0].vertex_colours[:, :3], colours[:, :3])
    acc = doc["accessors"][doc["meshes"][1]["primitives"][0]["attributes"]["POSITION"]]
    assert acc["min"][0] == pytest.approx(22.5, abs=0.01) and acc["max"][0] == pytest.approx(28.5, abs=0.01)
    M.export_mesh(v, f, ply=tmp_path / "c.ply", vertex_colours=colours)
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(tmp_path / "c.ply"))
    col = ms.current_mesh().vertex_color_matrix()
    assert np.allclose(col[:, :3], [1, 0, 0], atol=1 / 255)


def test_taubin_matches_pymeshlab_and_edge_topology():
    x, y, z = _grid((30, 30, 30), (1.0, 1.0, 1.0))
    vol = _grey_from_distance(np.sqrt((x - 15) ** 2 + (y - 14) ** 2 + (z - 15) ** 2) - 10)
    v, f = M.isosurface(vol, 100, (1, 1, 1))
    ours, _ = M.smooth_mesh(v, f, method="taubin", iterations=10)
    ms = M._meshset(v, f)
    ms.apply_coord_taubin_smoothing(lambda_=0.5, mu=-0.53, stepsmoothnum=10)
    assert np.abs(ours - ms.current_mesh().vertex_matrix()).max() < 1e-5
    assert np.abs(ours - v).max() > 0.1  # it did smooth
    vol0 = M.mesh_stats(v, f)["volume_mm3"]
    assert M.mesh_stats(ours, f)["volume_mm3"] == pytest.approx(vol0, rel=0.005)  # Taubin: shrink-free
    hc, _ = M.smooth_mesh(v, f, method="hc", iterations=3)
    # HC shrinks a 10-voxel ball by ~4 % in 3 passes (so Taubin is the default)
    assert M.mesh_stats(hc, f)["volume_mm3"] == pytest.approx(vol0, rel=0.06)
    t = M.edge_topology(f)
    assert t["boundary_edges"] == 0 and t["non_manifold_edges"] == 0 and t["inconsistent_edges"] == 0
    t = M.edge_topology(f[1:])
    assert t["boundary_edges"] == 3
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    assert M.edge_topology(flipped)["inconsistent_edges"] == 3
    with pytest.raises(InputError, match="smooth_method"):
        M.smooth_mesh(v, f, method="laplace")
