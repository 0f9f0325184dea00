"""The tube-aware level of the mesh stage (grindstack.mesh.tube_level, mesh.tube_level; #28)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from grindstack import mesh as M
from grindstack.mesh import tube_level as T
from grindstack.mesh.checks import tube_level_check
from grindstack.mesh.slabs import grey_sample
from grindstack.params import MeshParams


def _phantom(seed: int = 3, nz: int = 24):
    """A bright ball in a noisy matrix (median 70, sigma ~3 after the in-plane blur) and a
    one-pixel spine leaving it in the upper half, tilted through the slices (2 px a slice), its
    blurred core about at the threshold 77: meshed at the threshold it falls apart. uint8."""
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(np.arange(nz), np.arange(96), np.arange(128), indexing="ij", sparse=True)
    vol = 70.0 + rng.normal(0, 10, (nz, 96, 128))
    vol[np.broadcast_to((x - 40) ** 2 + (y - 48) ** 2 + ((z - nz / 2) * 2.5) ** 2 <= 14**2, vol.shape)] += 90
    for k in range(nz // 2, nz):
        vol[k][((y == 48) & (np.abs(x - 60 - 2 * (k - nz // 2)) <= 10))[0]] += 24
    return np.clip(ndimage.gaussian_filter(vol, (0, 1.0, 1.0)), 0, 255).astype(np.uint8)


@pytest.fixture
def k3(monkeypatch):
    """The ridge bar at 3 robust spreads: this small white-noise phantom's spine stands ~4
    spreads out (the shipped 5 is measured on the simulator's phantom: tests/test_fidelity.py)."""
    monkeypatch.setattr(T, "RIDGE_K", 3.0)


def test_ridge_response_finds_narrow_ridges_and_tiles_are_exact():
    img = np.zeros((80, 96), np.float32)
    img[40, 10:90] = 50  # a one-pixel line
    img[10:26, 10:90] = 50  # a wide band: its inside is no narrow ridge
    r, narrow = T.ridge_response(img)
    assert r[40, 50] > 10 * np.median(r) + 1 and narrow[40, 50]
    assert not narrow[18, 50] or r[18, 50] < 0.1 * r[40, 50]
    tiles = np.zeros((3, 3), bool)
    tiles[1, 1] = tiles[2, 2] = True
    rt, nt = T._tile_responses(img, tiles, T.RIDGE_SCALES)
    keep = np.kron(tiles, np.ones((32, 32), bool))[:80, :96]
    assert np.array_equal(rt[keep], r[keep]) and np.array_equal(nt[keep], narrow[keep])
    assert not rt[~keep].any() and not nt[~keep].any()


def test_tube_raise_raises_the_spine(k3):
    vol = _phantom()
    out, rep = T.tube_raise(vol, 77.0, grey_sample(vol), 1.5)
    assert rep["guard"] == "on" and rep["voxels_raised"] > 50 and isinstance(out, T.RaisedView)
    raised = np.asarray(out[:, :, :]) != vol
    assert raised.sum() == rep["voxels_raised"] and rep["raise_grey"] == max(1, round(1.5 * rep["sigma"]))
    ys, xs = np.nonzero(raised.any(axis=0))
    assert np.all(np.abs(ys - 48) <= 1) and xs.min() >= 50, "raised voxels off the spine"
    assert not raised[: vol.shape[0] // 2].any(), "the lower half has no spine"
    assert rep["runs_refused"] > 0  # speckle runs away from the body or in one slice
    # the view reads as the raised array, in any box and with integer indices
    dense = vol.astype(np.int32) + np.int32(rep["raise_grey"]) * raised
    assert out.dtype == np.int32 and np.array_equal(out[3:9, 40:60, 50:90], dense[3:9, 40:60, 50:90])
    assert np.array_equal(out[5], dense[5]) and np.array_equal(out[2:4, 48], dense[2:4, 48])


def test_slabs_with_halo_give_the_whole_volume_result(k3, monkeypatch):
    vol = _phantom()
    whole, rep = T.tube_raise(vol, 77.0, grey_sample(vol), 1.5)
    monkeypatch.setattr(T, "slab_step", lambda _v: 2 * T.HALO_SLICES + 4)  # slabs of 4 slices and a halo of 3
    slabbed, rep4 = T.tube_raise(vol, 77.0, grey_sample(vol), 1.5)
    assert np.array_equal(np.asarray(whole[:, :, :]), np.asarray(slabbed[:, :, :]))
    assert rep4["voxels_raised"] == rep["voxels_raised"] > 0


@pytest.mark.parametrize("kind", ["binary", "off"])
def test_guard_and_off_leave_the_volume_and_the_mesh(kind, k3):
    """A binary volume (no matrix noise) or tube_level 0: the same array, the same mesh."""
    vol = _phantom()
    if kind == "binary":
        vol = np.where(vol > 77, 200, 0).astype(np.uint8)
    delta = 0.0 if kind == "off" else 1.5
    out, rep = T.tube_raise(vol, 77.0, grey_sample(vol), delta)
    assert out is vol and rep["guard"] == "off" and rep["voxels_raised"] == 0
    v0, f0, s0 = M.mesh_volume(vol, 77.0, (30.0, 12.0, 12.0), MeshParams(tube_level=0.0))
    v1, f1, s1 = M.mesh_volume(vol, 77.0, (30.0, 12.0, 12.0), MeshParams(tube_level=delta))
    assert np.array_equal(f0, f1) and np.array_equal(v0, v1)
    assert s1["tube_level"]["guard"] == "off" and s1["tube_level"]["voxels_raised"] == 0


def test_mesh_volume_meshes_the_raised_spine_and_reports_it(k3):
    vol = _phantom()
    _, f0, s0 = M.mesh_volume(vol, 77.0, (30.0, 12.0, 12.0), MeshParams(tube_level=0.0))
    _, f1, s1 = M.mesh_volume(vol, 77.0, (30.0, 12.0, 12.0), MeshParams())
    tube = s1["tube_level"]
    assert tube["guard"] == "on" and tube["voxels_raised"] > 50 and tube["delta_sigma"] == 1.5
    assert s1["volume_mm3"] > s0["volume_mm3"] and len(f1) > len(f0)
    c = tube_level_check(tube)
    assert c.value == tube["voxels_raised"] and "guard on" in c.limit and c.level == "ok"
