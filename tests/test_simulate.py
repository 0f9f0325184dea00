"""Known-answer tests of grindstack.simulate: the truth it writes is what it applied."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from grindstack.geometry import Rigid
from grindstack.io import read_image
from grindstack.simulate import (
    Placement,
    apply_jitter,
    block_distance,
    expected_registration,
    halo_mask,
    load_truth,
    load_whole_fossil,
    phantom_from_json,
    simulate_run,
    stray_grain_mask,
)

SIM = dict(seed=7, n_slices=24, height=210, width=250, pixel_size_um=40.0, slice_spacing_um=40.0)


@pytest.fixture(scope="module")
def pair(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "pair"
    simulate_run(out, split="pair", **SIM)
    return out


def _lum(img):
    return img[..., :3].astype(float).mean(axis=2)


def _to_ideal(photo: np.ndarray, jitter: Rigid) -> np.ndarray:
    """Undo the jitter: ideal(p) = photo(J(p))."""
    return np.stack([apply_jitter(photo[..., c].astype(np.float32), jitter.inverse()) for c in range(3)], axis=2)


def test_apply_jitter_moves_markers_exactly():
    h, w = 90, 120
    c = ((w - 1) / 2, (h - 1) / 2)
    pts = np.array([[20.3, 15.7], [95.2, 20.1], [60.0, 70.4], [30.6, 60.2]])
    yy, xx = np.mgrid[0:h, 0:w]
    img = sum(np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 1.5**2)) for x, y in pts)
    j = Rigid(1.7, 6.25, -4.5, c)
    out = apply_jitter(img, j, order=3)
    lab, n = ndimage.label(out > 1e-3)
    assert n == len(pts)
    found = np.array(ndimage.center_of_mass(np.clip(out, 0, None), lab, range(1, n + 1)))[:, ::-1]
    want = j.apply(pts)
    for p in want:
        assert np.min(np.linalg.norm(found - p, axis=1)) < 0.02


def _edge_positions(lum, line_p, line_d, normal, ts, half=8):
    """Sub-pixel positions of the resin->block step along ``normal`` (pointing into
    the block) at points ``line_p + t * line_d``."""
    out = []
    for t in ts:
        p0 = line_p + t * line_d
        s = np.arange(-half, half + 0.01, 0.25)
        q = p0[None] + s[:, None] * normal[None]
        prof = ndimage.map_coordinates(lum, [q[:, 1], q[:, 0]], order=1)
        lo, hi = np.median(prof[: 8]), np.median(prof[-8:])
        mid = 0.5 * (lo + hi)
        i = np.flatnonzero((prof[:-1] < mid) & (prof[1:] >= mid))
        if i.size != 1:
            continue
        i = i[0]
        f = (mid - prof[i]) / (prof[i + 1] - prof[i])
        out.append(p0 + (s[i] + f * 0.25) * normal)
    return np.array(out)


def _fit_line(pts):
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c)
    return c, vt[0]


def test_photo_fiducials_match_claimed_jitter(pair):
    for run in ("part", "counterpart"):
        truth = load_truth(pair / run)
        fid = truth["fiducial"]
        corner = np.array(fid["corner_xy_px"])
        da, db = (np.array(v) for v in fid["edge_directions"])
        la, lb = fid["edge_lengths_px"]
        for k in (0, truth["n_slices"] // 2, truth["n_slices"] - 1):
            jit = truth["jitters"][k]
            photo = _lum(read_image(pair / run / "photos" / truth["files"][k]))
            m = jit.matrix()[:2, :2]
            pc = jit.apply(corner)[0]
            lines = []
            for d, other, length in ((da, db, la), (db, da, lb)):
                dj, nj = m @ d, m @ other
                pts = _edge_positions(photo, pc, dj, nj, np.linspace(12, 0.6 * length, 40))
                assert len(pts) > 25
                c, v = _fit_line(pts)
                # distance of the claimed (jittered ideal) edge from the measured line
                for t in (12, 0.6 * length):
                    q = pc + t * dj
                    r = q - c
                    assert abs(r[0] * v[1] - r[1] * v[0]) < 0.5, (run, k, t)
                lines.append((c, v))
            # measured corner = intersection of the two fitted lines
            (c1, v1), (c2, v2) = lines
            st = np.linalg.solve(np.stack([v1, -v2], axis=1), c2 - c1)
            assert np.linalg.norm(c1 + st[0] * v1 - pc) < 0.5


def test_jitter_range_margins_and_fossil_inside_block(pair):
    for run in ("part", "counterpart"):
        truth = load_truth(pair / run)
        w, h = truth["width"], truth["height"]
        ang = np.array([j.angle_deg for j in truth["jitters"]])
        sh = np.array([[j.dx_px, j.dy_px] for j in truth["jitters"]])
        assert np.abs(ang).max() <= 2.0 and np.abs(sh).max() <= 15.0
        assert np.abs(ang).max() > 0.3 and np.abs(sh).max() > 3  # it does jitter
        b = truth["block"]
        corner = np.array(b["corner_xy_px"])
        da, db = (np.array(v) for v in b["edge_directions"])
        far = [corner, corner + b["edge_lengths_px"][0] * da, corner + b["edge_lengths_px"][1] * db,
               corner + b["edge_lengths_px"][0] * da + b["edge_lengths_px"][1] * db]
        for j in truth["jitters"]:
            q = j.apply(np.array(far))
            assert (q >= 3).all() and (q[:, 0] <= w - 4).all() and (q[:, 1] <= h - 4).all()
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        for k in range(truth["n_slices"]):
            dist, _ = block_distance(b, xs, ys, k)
            assert (dist[truth["fossil"][k]] > 3).all()


def test_registration_from_truth(pair):
    truth = load_truth(pair / "part")
    g = expected_registration(pair / "part", datum=2)
    assert len(g) == truth["n_slices"]
    p = np.array([[10.0, 20.0], [150.0, 100.0]])
    for gi, ji in zip(g, truth["jitters"], strict=True):
        np.testing.assert_allclose(gi.apply(ji.apply(p)), truth["jitters"][2].apply(p), atol=1e-9)
    assert abs(g[2].angle_deg) < 1e-12 and abs(g[2].dx_px) < 1e-9


def test_truth_files_consistent(pair):
    sim = json.loads((pair / "simulation.json").read_text())
    total = 0
    for run in ("part", "counterpart"):
        truth = load_truth(pair / run)
        photos = sorted(p.name for p in (pair / run / "photos").iterdir())
        assert photos == truth["files"] == [r["file"] for r in truth["jitter_rows"]]
        assert [r["slice"] for r in truth["jitter_rows"]] == list(range(truth["n_slices"]))
        assert truth["fossil"].shape == (truth["n_slices"], SIM["height"], SIM["width"])
        assert truth["fossil"].dtype == bool
        img = read_image(pair / run / "photos" / photos[0])
        assert img.shape == (SIM["height"], SIM["width"], 3) and img.dtype == np.uint8
        with open(pair / run / "photos" / photos[0], "rb") as fh:
            hdr = fh.read(30)
        assert hdr[:2] == b"BM" and int.from_bytes(hdr[28:30], "little") == 24
        for key in ("pixel_size_um", "slice_spacing_um", "width", "height", "seed"):
            assert truth[key] == SIM[key]
        assert truth["fiducial"]["corner"] in ("top-left", "top-right")
        total += truth["n_slices"]
    assert total == SIM["n_slices"] == sim["n_slices"]


def test_part_truth_is_the_phantom_and_whole(pair):
    sim = json.loads((pair / "simulation.json").read_text())
    ph = phantom_from_json(sim["phantom"])
    part = load_truth(pair / "part")
    whole, first = load_whole_fossil(pair)
    assert first == -sim["split_plane"] and whole.shape[0] == SIM["n_slices"]
    np.testing.assert_array_equal(whole[-first:], part["fossil"])
    dz = SIM["slice_spacing_um"] / 1000
    planes = [(part["whole_planes"]["first"] + k) * dz for k in (0, 5)]
    vox = ph.voxelise(width=SIM["width"], height=SIM["height"], planes_z_mm=planes,
                      pixel_size_um=SIM["pixel_size_um"])
    np.testing.assert_array_equal(vox, part["fossil"][[0, 5]])
    assert whole[:-first].sum() > 0.3 * whole[-first:].sum()  # the split goes through the fossil


def test_counterpart_placement_reassembles_whole(pair):
    cp = load_truth(pair / "counterpart")
    whole, first = load_whole_fossil(pair)
    pl = cp["placement"]
    m = np.array(pl["matrix_voxel"])  # (x, y, k, 1) counterpart -> part
    assert pl["mirror_axis"] == "x" and pl["z_sign"] == -1 and pl["z_offset_slices"] == -1
    np.testing.assert_allclose(m, Placement.from_json(pl).matrix_voxel())
    # resample the counterpart truth into the part frame (part slices first .. -1)
    n_out = -first
    inv = np.linalg.inv(m)
    # output index (i, y, x) -> part voxel (x, y, k = i + first) -> counterpart voxel (x, y, k)
    out_to_part = np.array([[0, 0, 1, 0], [0, 1, 0, 0], [1, 0, 0, first], [0, 0, 0, 1]], float)
    to_cp = inv @ out_to_part  # rows give counterpart (x, y, k)
    zyx = to_cp[[2, 1, 0]]  # counterpart (k, y, x)
    res = ndimage.affine_transform(cp["fossil"].astype(np.float32), zyx[:, :3], offset=zyx[:, 3],
                                   output_shape=(n_out, SIM["height"], SIM["width"]), order=1) > 0.5
    ref = whole[:n_out]
    iou = (res & ref).sum() / (res | ref).sum()
    assert iou > 0.9, iou
    # (boundary-limited: 3-4 px walls resampled under rotation; 1 px off gives ~0.7)
    # the mm matrix is the voxel matrix in physical units
    px, dz = SIM["pixel_size_um"] / 1000, SIM["slice_spacing_um"] / 1000
    v = np.array([33.0, 41.0, 5.0, 1.0])
    mm = np.array(pl["matrix_mm"]) @ (v * [px, px, dz, 1])
    np.testing.assert_allclose(mm, (m @ v) * [px, px, dz, 1], atol=1e-9)


def test_photo_statistics(pair):
    truth = load_truth(pair / "part")
    h, w = truth["height"], truth["width"]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    fm, mm, rm, hm, hf, gm = [], [], [], [], [], []
    for k in range(truth["n_slices"]):
        ideal = _lum(_to_ideal(read_image(pair / "part" / "photos" / truth["files"][k]), truth["jitters"][k]))
        fos = truth["fossil"][k]
        halo = ndimage.binary_dilation(halo_mask(truth, k), iterations=6)
        grains = stray_grain_mask(truth, k)
        dist, _ = block_distance(truth["block"], xs, ys, k)
        near = ndimage.binary_dilation(fos | grains, iterations=4)
        core = ndimage.binary_erosion(fos)
        matrix = (dist > 10) & ~near
        fm.append(ideal[core & ~halo])
        mm.append(ideal[matrix & ~halo])
        rm.append(ideal[dist < -6])
        hm.append(ideal[halo_mask(truth, k) & matrix])
        hf.append(ideal[halo_mask(truth, k) & core])
        gm.append(ideal[ndimage.binary_erosion(grains) & ~halo])
    f, m, r, hmat = (np.concatenate(a).mean() for a in (fm, mm, rm, hm))
    assert f < m - 60, (f, m)  # fossil: dark calcite in a light matrix
    assert r < m - 90  # resin darker than the matrix
    assert hmat > m + 15  # the halo bleaches the matrix
    if sum(a.size for a in hf) > 20:
        assert np.concatenate(hf).mean() > f + 40  # the fossil is faint in the halo
    g = np.concatenate(gm)
    assert g.size > 0 and g.mean() < m - 60  # stray grains are dark
    matrix_std = np.concatenate(mm).std()
    assert matrix_std > 4  # textured, not flat


def test_masks_and_grains(pair):
    truth = load_truth(pair / "part")
    grains = truth["stray_grains"]
    assert len(grains) >= 3
    for g in grains:
        k0, k1 = g["slices"]
        assert 2 <= k1 - k0 + 1 <= 5
        cx, cy = g["centre_xy_px"]
        centre = (int(round(cy)), int(round(cx)))
        assert stray_grain_mask(truth, k0)[centre] and stray_grain_mask(truth, k1)[centre]
        assert 10 <= stray_grain_mask(truth, k0).sum()
        others = [o for o in grains if o is not g and o["slices"][0] <= k1 + 1 <= o["slices"][1]]
        if not others:
            assert not stray_grain_mask(truth, k1 + 1)[centre]
        assert not truth["fossil"][k0][centre]  # grains lie in the matrix
    kc = int(round(truth["halo"]["centre_slice"]))
    assert halo_mask(truth, kc).sum() > 100
    far = truth["halo"]["centre_slice"] + 1.01 * truth["halo"]["semi_axis_slices"]
    assert not halo_mask(truth, far).any()


def test_spines_thin_but_present():
    from skimage.morphology import skeletonize

    from grindstack.simulate import _layout

    ph, _, _ = _layout(split="none", **SIM)
    px = SIM["pixel_size_um"] / 1000
    dz = SIM["slice_spacing_um"] / 1000
    assert 3.5 <= ph.shell_mm / px <= 4.5  # the shell wall is a few px thick
    widths = []
    for pts, radii in ph.spines():
        assert 2 * radii[-1] / px == pytest.approx(2.0)  # tips taper to 2 px diameter
        assert 2 * radii[0] / px == pytest.approx(5.0)
        for p in pts[-6:]:  # the thin end of each spine
            vox = ph.voxelise(width=SIM["width"], height=SIM["height"], planes_z_mm=[round(p[2] / dz) * dz],
                              pixel_size_um=SIM["pixel_size_um"])[0]
            yi, xi = int(round(p[1] / px)), int(round(p[0] / px))
            lab, _ = ndimage.label(vox)
            win = lab[yi - 6:yi + 7, xi - 6:xi + 7]
            ids = np.unique(win[5:8, 5:8])
            ids = ids[ids > 0]
            assert ids.size, "spine missing near its axis"
            comp = np.isin(win, ids)
            widths.append(comp.sum() / max(skeletonize(comp).sum(), 1))
    assert 1.0 <= np.median(widths) <= 3.2, widths


def test_determinism(tmp_path):
    small = dict(SIM, n_slices=6, height=110, width=130)
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        simulate_run(tmp_path / name, split="pair", image_format="png", **dict(small, seed=seed))
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) > 10
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    assert (tmp_path / "a" / files[-1]).exists()
    photo = Path("part/photos/slice_0001.png")
    assert (tmp_path / "a" / photo).read_bytes() != (tmp_path / "c" / photo).read_bytes()


def test_whole_run_and_bad_input(tmp_path):
    simulate_run(tmp_path / "w", split="none", image_format="jpg", **dict(SIM, n_slices=5, height=110, width=130))
    assert sorted(p.name for p in (tmp_path / "w" / "whole" / "photos").iterdir())[0] == "slice_0001.jpg"
    t = load_truth(tmp_path / "w" / "whole")
    assert t["n_slices"] == 5 and t["placement"]["z_sign"] == 1
    whole, first = load_whole_fossil(tmp_path / "w")
    assert first == 0 and np.array_equal(whole, t["fossil"])
    from grindstack.io import InputError

    with pytest.raises(InputError):
        simulate_run(tmp_path / "x", split="halves", **SIM)
    with pytest.raises(InputError):
        simulate_run(tmp_path / "x", image_format="gif", **SIM)
    assert math.isfinite(t["blur_sigma_px"][0])
