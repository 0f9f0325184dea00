"""Known-answer tests of the mesh-fidelity measure (grindstack.fidelity) and the
truth-based figures of the mesh stages on the "spines" phantom (issue #28)."""

from __future__ import annotations

import numpy as np
import pytest

from grindstack import fidelity as F
from grindstack import mesh as M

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
