"""Known-answer tests of the mesh-fidelity measure (grindstack.fidelity) and the
truth-based figures of the mesh stages on the "spines" phantom and the "demo" scenario
(issue #28)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from grindstack import fidelity as F
from grindstack import mesh as M
from grindstack.io import discover_slices, registered_stack, write_json
from grindstack.omezarr import open_volume
from grindstack.params import MeshParams, RegisterParams, ThresholdParams, VolumeParams
from grindstack.register.specimen import register_specimen
from grindstack.simulate import simulate_run
from grindstack.simulate.truth import truth_surface_mm
from grindstack.volume.build import build_volume
from grindstack.volume.threshold import pick_threshold, volume_stats

REPO = Path(__file__).resolve().parents[1]
PX = 0.01  # mm: the unit of the figures below


def _sphere(radius_px: float, centre_px=(20.0, 20.0, 20.0), n=40, spacing=(1.0, 1.0, 1.0)):
    """Marching cubes of a sphere's exact signed distance (sub-voxel accurate), in mm with
    ``PX`` mm pixels; ``spacing`` in pixels (z, y, x)."""
    sz, sy, sx = spacing
    z, y, x = np.meshgrid(*(np.arange(int(n / s)) * s for s in spacing), indexing="ij", sparse=True)
    d = np.sqrt((x - centre_px[0]) ** 2 + (y - centre_px[1]) ** 2 + (z - centre_px[2]) ** 2) - radius_px
    return M.isosurface(-d, 0.0, (sz * PX, sy * PX, sx * PX), True)


def test_samples_are_area_weighted():
    v, f = _sphere(10.0)
    pts, w, face = F.surface_samples(v, f)
    area = M.face_area_volume(v, f)[0]
    assert len(pts) == 4 * len(f) and w.sum() == pytest.approx(area.sum())
    assert np.allclose(np.bincount(face, weights=w), area)
    pts1, w1, _ = F.surface_samples(v, f, max_samples=len(f))  # centroids only: the whole area each
    assert len(pts1) == len(f) and np.allclose(w1, area)


def test_offset_sphere_distances_in_px():
    """Spheres of radius 12 and 10 px (concentric): every point of one is 2 px from the
    other, both ways; 'far' is beyond 3 px; the figures are in px of PX mm whatever the
    slice spacing (here 2.5 px: anisotropic voxels)."""
    tv, tf = _sphere(12.0)
    v, f = _sphere(10.0, spacing=(2.5, 1.0, 1.0))
    r = F.compare_surfaces(v, f, tv, tf, PX)
    for side in ("mesh_to_truth", "truth_to_mesh"):
        assert r[side]["mean_px"] == pytest.approx(2.0, abs=0.08), r[side]
        assert r[side]["p95_px"] < 2.3 and r[side]["far_share"] == 0.0
    assert r["far_pieces"] == 0 and len(r["components"]) == 1
    r4 = F.compare_surfaces(v, f, tv, tf, PX, far_px=1.5)
    assert r4["mesh_to_truth"]["far_share"] == 1.0 and r4["far_pieces"] == 1


def test_far_piece_and_lost_surface():
    """A speckle blob 10 px from the truth is a far piece of its own; a missing sphere of
    the truth is the share of the true surface lost."""
    tv, tf = _sphere(8.0)
    tv2, tf2 = _sphere(4.0, centre_px=(60.0, 20.0, 20.0), n=80)
    blob_v, blob_f = _sphere(1.5, centre_px=(20.0, 20.0, 38.0))  # surface ~8 px from the truth's top
    truth_v, truth_f = np.concatenate([tv, tv2]), np.concatenate([tf, tf2 + len(tv)])
    v, f = np.concatenate([tv, blob_v]), np.concatenate([tf, blob_f + len(tv)])
    r = F.compare_surfaces(v, f, truth_v, truth_f, PX)
    assert r["far_pieces"] == 1 and len(r["components"]) == 2
    far = [c for c in r["components"] if c["far"]][0]
    assert 6.5 < far["median_px"] < 10.5 and far["faces"] == len(blob_f)
    main = [c for c in r["components"] if not c["far"]][0]
    assert main["mean_px"] < 0.05
    lost = 4.0**2 / (4.0**2 + 8.0**2)  # the small sphere's share of the true area
    assert r["truth_to_mesh"]["far_share"] == pytest.approx(lost, abs=0.02)
    assert r["mesh_to_truth"]["far_share"] == pytest.approx(1.5**2 / (1.5**2 + 8.0**2), abs=0.02)


def test_stage_meshes_end_as_mesh_volume():
    """The stages are the pipeline's own: the last one is mesh_volume's mesh."""
    v0, f0 = _sphere(9.0)
    z, y, x = np.meshgrid(*(np.arange(40.0),) * 3, indexing="ij", sparse=True)
    vol = np.round(np.clip(0.5 - (np.sqrt((x - 20) ** 2 + (y - 20) ** 2 + (z - 20) ** 2) - 9), 0, 1) * 200)
    vol[3:5, 3:5, 3:5] = 200  # an island the floors remove
    st = F.stage_meshes(vol.astype(np.uint8), 100, (10.0, 10.0, 10.0))
    assert list(st) == ["marching_cubes", "largest_piece", "islands", "smoothed", "decimated"]
    v, f, stats = M.mesh_volume(vol.astype(np.uint8), 100, (10.0, 10.0, 10.0))
    assert np.array_equal(st["decimated"][1], f) and np.allclose(st["decimated"][0], v)
    assert M.mesh_stats(*st["marching_cubes"])["components"] == 2
    assert M.mesh_stats(*st["islands"])["components"] == 1
    r = F.measure_stages(st, v0, f0, PX)
    assert r["marching_cubes"]["far_pieces"] == 1 and r["islands"]["far_pieces"] == 0
    assert r["decimated"]["mesh_to_truth"]["mean_px"] < 0.5
    assert "| decimated |" in F.stage_table(r, "sphere")


# ----------------------------------------------------------------------------- the stages on the "spines" phantom

SPINES = dict(seed=7, n_slices=20, height=256, width=320, pixel_size_um=12.0, slice_spacing_um=30.0)


def _scenario_stages(root: Path, scenario: str, split: str = "none", keep=None) -> dict:
    """A simulated run (``split`` none or pair, ``SPINES``' size) through the workflow's own stage
    functions with the shipped config: registration, volume, the automatic threshold (as the
    threshold rule picks it, without its plots), then every mesh stage
    (fidelity.specimen_stages; only those in ``keep`` where given), each measured against the
    simulator's true surface (three planes per slice). ``{half: figures}`` (``whole``, or
    ``part`` and ``counterpart``)."""
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    simulate_run(root, split=split, image_format="png", scenario=scenario, **SPINES)
    out = {}
    for half in ["whole"] if split == "none" else ["part", "counterpart"]:
        rd, vd = root / f"reg_{half}", root / f"vol_{half}"
        register_specimen(discover_slices(root / half / "photos", order="ascending", allow_gaps=False), rd / "slices",
                          params=RegisterParams.from_dict(cfg["register"]), transforms_tsv=rd / "transforms.tsv",
                          crop_json=rd / "crop.json", drift_png=rd / "drift.png", residual_png=rd / "residual.png")
        paths, _, dropped = registered_stack(rd / "slices", rd / "transforms.tsv")
        build_volume(paths, vd / "whole.tif", vd / "whole.nrrd", vd / "whole.json",
                     VolumeParams.from_dict(cfg["volume"]), pixel_size_um=SPINES["pixel_size_um"],
                     slice_spacing_um=SPINES["slice_spacing_um"], dropped_positions=dropped,
                     out_zarr=vd / "whole.ome.zarr")
        stats = volume_stats(open_volume(vd / "whole.ome.zarr", 0)[0])
        t, _ = pick_threshold(stats.sample, stats.grey_range, ThresholdParams.from_dict(cfg["threshold"]))
        write_json(vd / "threshold.json", {"threshold": t})
        stages = F.specimen_stages(vd / "whole.ome.zarr", vd / "threshold.json", vd / "whole.json",
                                   MeshParams.from_dict(cfg["mesh"]))
        stages = {k: v for k, v in stages.items() if keep is None or k in keep}
        c = json.loads((rd / "crop.json").read_text())
        tv, tf = truth_surface_mm(root / half, (c["x0"], c["y0"], c["x1"], c["y1"]), z_oversample=3)
        out[half] = F.measure_stages(stages, tv, tf, SPINES["pixel_size_um"] / 1000.0)
        print(F.stage_table(out[half], f"{scenario} {half}, 20 slices of 320x256"))
    return out


@pytest.fixture(scope="module")
def spines_stages(tmp_path_factory):
    """The "spines" phantom (no reduction halo; thin spines, a helical tube, stray grains)."""
    return _scenario_stages(tmp_path_factory.mktemp("spines"), "spines")["whole"]


@pytest.fixture(scope="module")
def spines_pair_stages(tmp_path_factory):
    """The part and the counterpart of the split "spines" run, each meshed on its own."""
    return _scenario_stages(tmp_path_factory.mktemp("spines_pair"), "spines", "pair")


@pytest.fixture(scope="module")
def demo_stages(tmp_path_factory):
    """The "demo" scenario (the reduction halo, matrix speckle blobs; no thin spines): only
    the stages the two #28 lines compare (marching cubes with its thousands of speckle pieces
    is the slow one to measure)."""
    return _scenario_stages(tmp_path_factory.mktemp("demo"), "demo",
                            keep=("largest_piece", "islands", "decimated"))["whole"]


def _assert_processing_keeps_marching_cubes(figs: dict) -> None:
    """Issue #28, done-when 2: smoothing + decimation add <= 0.1 px mean to marching cubes of
    the same kept pieces (the ``islands`` stage; raw marching cubes still holds the speckle the
    island rules remove, so a difference against it would measure those rules), mesh -> truth
    and truth -> mesh, and to the body alone (against the largest marching-cubes piece)."""
    isl, dec, lp = figs["islands"], figs["decimated"], figs["largest_piece"]
    for side in ("mesh_to_truth", "truth_to_mesh"):
        assert dec[side]["mean_px"] - isl[side]["mean_px"] <= 0.1, (side, dec[side], isl[side])
    assert dec["components"][0]["mean_px"] - lp["mesh_to_truth"]["mean_px"] <= 0.1, (dec["components"][0], lp)


def _assert_no_far_kept_piece(figs: dict) -> None:
    """Issue #28, done-when 3, in its strict form (no piece is kept by the elongation rule on
    these stacks, so none may be far): no kept piece's median lies farther than 3 px from the
    true surface, after island removal and in the decimated mesh."""
    assert figs["decimated"]["far_pieces"] == 0, [c for c in figs["decimated"]["components"] if c["far"]]
    assert all(c["median_px"] <= 3 for c in figs["islands"]["components"]), figs["islands"]["components"]


# Today's figures (2026-12-24, this stack, the shipped config with mesh.tube_level 1.5): see
# bench/results.md "Mesh fidelity, round 7" (and the rounds before) for the full-size ones.
# The regression bars sit a little above today's figures; the targets are asserted.
PART_LOST, COUNTER_LOST = 0.005, 0.015  # today 0.34 % and 1.15 % (0.43 % and 2.12 % at the plain threshold)
TODAY = "measured 2026-12-24 on 20 slices of 320x256 px (12 um / 30 um)"


def test_spines_stage_figures_hold(spines_stages):
    """Regression bars at today's figures, stage by stage; smoothing and decimation add
    <= 0.1 px mean to the marching-cubes mesh they start from (both ways, and on the body
    alone)."""
    mc, lp, dec = (spines_stages[k] for k in ("marching_cubes", "largest_piece", "decimated"))
    # marching cubes keeps the speckle (hundreds of far pieces), its largest piece lies on the truth
    assert mc["far_pieces"] > 50 and lp["mesh_to_truth"]["mean_px"] <= 0.5
    # the tube-aware level meshes the thin spines: 0.40 px, 0.10 % lost (0.76 px, 5.2 % at the plain threshold)
    assert mc["truth_to_mesh"]["mean_px"] <= 0.5 and mc["truth_to_mesh"]["far_share"] <= 0.004
    # today's final mesh (0.36 / 0.42 px mean, 0.14 % lost, no far piece): bars above it
    assert dec["truth_to_mesh"]["mean_px"] <= 0.5, dec
    assert dec["truth_to_mesh"]["far_share"] <= 0.004, dec
    assert dec["components"][0]["mean_px"] <= 0.45  # the body (0.36)
    # measured +0.05 px truth -> mesh; fails with 100 Taubin passes (+0.11), HC (+0.74) or 3 % unbounded decimation (+0.20)
    _assert_processing_keeps_marching_cubes(spines_stages)


def test_spines_target_mesh_to_truth(spines_stages):
    """Was 1.32 px with two stray grains kept by size (2026-12-23); 0.35 px without them; 0.36
    px with the tube-aware level (the raised voxels join the body, not the speckle)."""
    r = spines_stages["decimated"]["mesh_to_truth"]
    assert r["mean_px"] <= 0.6 and r["p95_px"] <= 2.0


def test_spines_target_truth_to_mesh(spines_stages):
    """Was 0.88 px, p95 4.05 px at the plain threshold (the thin spines lost); 0.42 / 1.25 px
    with the tube-aware level (mesh.tube_level, bench/results.md round 7)."""
    r = spines_stages["decimated"]["truth_to_mesh"]
    assert r["mean_px"] <= 0.6 and r["p95_px"] <= 2.0


def test_spines_target_surface_lost(spines_stages):
    """Was 7.3 % (5.2 % at marching cubes) at the plain threshold; 0.14 % with the tube-aware level."""
    assert spines_stages["decimated"]["truth_to_mesh"]["far_share"] <= 0.005


def test_spines_target_no_far_piece(spines_stages):
    """Was two stray grains 25 and 45 px from the truth (2026-12-23), kept by size (with
    mesh.screen_grains: false they are back: 2 far pieces, the farthest 45 px)."""
    _assert_no_far_kept_piece(spines_stages)


# The demo scenario at the same size (2026-12-24): the two #28 lines on a stack with the
# reduction halo and matrix speckle blobs instead of thin spines.

def test_demo_processing_keeps_marching_cubes(demo_stages):
    """Measured: mesh -> truth -0.01 px, truth -> mesh +0.04 px, the body -0.01 px."""
    _assert_processing_keeps_marching_cubes(demo_stages)


def test_demo_no_far_kept_piece(demo_stages):
    """With mesh.screen_grains: false two pieces kept by size lie 41 px from the truth."""
    _assert_no_far_kept_piece(demo_stages)


def test_spines_pair_halves(spines_pair_stages):
    """The part and the counterpart meshed on their own with the tube-aware level: no far
    piece, both ways within the single phantom's 0.6 px; the share lost held at today's
    figures (part PART_LOST, counterpart COUNTER_LOST; the issue's pair targets are for the merged
    mesh: bench/results.md round 7)."""
    for half, lost in (("part", PART_LOST), ("counterpart", COUNTER_LOST)):
        dec = spines_pair_stages[half]["decimated"]
        assert dec["far_pieces"] == 0, (half, dec)
        assert dec["mesh_to_truth"]["mean_px"] <= 0.6 and dec["truth_to_mesh"]["mean_px"] <= 0.6, (half, dec)
        assert dec["truth_to_mesh"]["far_share"] <= lost, (half, dec)
