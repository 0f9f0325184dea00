"""Known-answer tests of grindstack.simulate: the truth it writes is what it applied."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage
from skimage.morphology import skeletonize

from grindstack.geometry import Rigid
from grindstack.io import InputError, read_image
from grindstack.mesh import mesh_stats
from grindstack.simulate import simulate_run
from grindstack.simulate.blockface import (
    BF_BORDER_FACTOR,
    BF_EMBED_RGB,
    BF_GHOST_STRENGTH,
    BF_PINK_RGB,
    BF_RED_RGB,
    BF_RIM_RGB,
    BF_WHITE_RGB,
    _block_on_stage,
    _blockface_specimen,
    _BlockfaceRecord,
    _card_centre_xy_px,
    _contrast_regions,
    _contrast_truth,
    _Coverage,
    _embedding_rgb,
    _frame_border_factor,
    _frame_border_px,
    _ghost_below,
    _keep_out_mask,
    _paste_card,
    _shrink_block_to_fit,
    _specimen_rgb,
    block_mask,
    card_mask,
)
from grindstack.simulate.phantom import Placement, _RunGrid, phantom_from_json
from grindstack.simulate.photo import apply_jitter
from grindstack.simulate.run import _checked_request, _fill_truth, _image_format, _whole_fossil
from grindstack.simulate.runs import _lighting_gains, _Setup, block_distance, halo_mask, stray_grain_mask
from grindstack.simulate.scenarios import (
    THIN_SPINES,
    _counterpart_placement,
    _halo_slices,
    _inner_radius,
    _layout,
    _room_for_fossil_px,
    _run_planes,
    lighting_field,
)
from grindstack.simulate.truth import (
    expected_registration,
    load_truth,
    load_whole_fossil,
    truth_retouch_masks,
    truth_sdf_px,
    truth_surface_mm,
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
    ph, _, _ = _layout(_Setup(**SIM), "none")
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
    with pytest.raises(InputError):
        simulate_run(tmp_path / "x", split="halves", **SIM)
    with pytest.raises(InputError):
        simulate_run(tmp_path / "x", image_format="gif", **SIM)
    assert math.isfinite(t["blur_sigma_px"][0])


# ============================================================================ scenarios (issue #14)
# Each scenario's key property, measured on its photos where that is what matters, checked
# against the truth it writes; the demo serves as the control where a check could pass on
# any photo.

SCEN = dict(seed=5, n_slices=20, height=192, width=240, pixel_size_um=40.0, slice_spacing_um=40.0)


@pytest.fixture(scope="module")
def blockface(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "blockface"
    simulate_run(out, split="none", image_format="png", scenario="blockface", **SCEN)
    return out / "whole"


def _largest_filled(mask: np.ndarray) -> np.ndarray:
    lab, n = ndimage.label(mask)
    return ndimage.binary_fill_holes(lab == 1 + int(np.argmax(ndimage.sum(mask, lab, range(1, n + 1)))))


def _side_residuals(mask: np.ndarray, tilt_deg: float) -> list[float]:
    """RMS distance (px) of the outline of the largest component of ``mask`` from a
    straight line fitted to the middle of each of its four sides (in the block's axes)."""
    big = _largest_filled(mask)
    ys, xs = np.nonzero(big & ~ndimage.binary_erosion(big))
    p = np.stack([xs, ys], axis=1) - [xs.mean(), ys.mean()]
    t = math.radians(tilt_deg)
    u = p[:, 0] * math.cos(t) + p[:, 1] * math.sin(t)
    v = -p[:, 0] * math.sin(t) + p[:, 1] * math.cos(t)
    ang = np.degrees(np.arctan2(v / np.abs(v).max(), u / np.abs(u).max()))
    out = []
    for side in (0, 90, 180, -90):
        q = p[np.abs((ang - side + 180) % 360 - 180) < 25]
        q = q - q.mean(axis=0)
        normal = np.linalg.svd(q, full_matrices=False)[2][1]
        out.append(float(np.sqrt(np.mean((q @ normal) ** 2))))
    return out


def test_blockface_block_has_no_straight_edges(blockface, pair):
    truth = load_truth(blockface)
    assert truth["scenario"] == "blockface" and truth["fiducial"] is None
    for k in (0, truth["n_slices"] // 2, truth["n_slices"] - 1):
        lum = _lum(read_image(blockface / "photos" / truth["files"][k]))
        block = _largest_filled(lum > 150)  # the white embedding around the specimen (not the card)
        ideal = block_mask(truth, k)
        moved = apply_jitter(ideal.astype(np.float32), truth["jitters"][k]) > 0.5
        assert (block & moved).sum() / (block | moved).sum() > 0.9  # the photo shows the truth's block
        res = _side_residuals(block, truth["block"]["tilt_deg"])
        assert min(res) > 0.6, res  # every side rough and curved: no straight edge to fit
    # control: the demo's polished corner gives two straight sides on the same measure
    demo = load_truth(pair / "part")
    res = sorted(_side_residuals(_lum(read_image(pair / "part" / "photos" / demo["files"][0])) > 70,
                                 demo["block"]["tilt_deg"]))
    assert res[1] < 0.45, res


def test_blockface_card_present_numbered_and_moving(blockface):
    truth = load_truth(blockface)
    card = truth["card"]
    assert card["text"] == [str(k + 1) for k in range(truth["n_slices"])]
    block = [block_mask(truth, k) for k in range(truth["n_slices"])]
    found = []
    for k in range(truth["n_slices"]):
        lum = _lum(read_image(blockface / "photos" / truth["files"][k]))
        cm = card_mask(truth, k, "photo")
        inner = ndimage.binary_erosion(cm, iterations=2)
        assert np.median(lum[inner]) > 215  # a bright white card
        ink = inner & (lum < 110)
        assert 0.02 < ink.sum() / inner.sum() < 0.4  # with dark digits on it
        assert not (card_mask(truth, k, "ideal") & ndimage.binary_dilation(block[k], iterations=3)).any()
        # where the photo shows it: centre of the white card (digits filled in)
        lab, _ = ndimage.label(ndimage.binary_fill_holes(ndimage.binary_dilation(cm, iterations=4) & (lum > 180)))
        comp = ndimage.binary_fill_holes(lab == np.bincount(lab[inner]).argmax())
        cy, cx = ndimage.center_of_mass(comp)
        found.append(truth["jitters"][k].inverse().apply(np.array([[cx, cy]]))[0])  # back to the scene
    found = np.array(found)
    claimed = np.array(card["centre_xy_px"])
    assert np.abs(found - claimed).max() < 0.8, np.abs(found - claimed).max()
    # it moves between photos on its own (the block does not move in the scene)
    steps = np.linalg.norm(np.diff(found, axis=0), axis=1)
    assert np.median(steps) > 1.0 and steps.max() <= 2 * math.sqrt(2) * card["moves_px"] + 1
    assert np.ptp(card["angle_deg"]) > 0.5


def test_blockface_jitter_border_and_specimen(blockface):
    truth = load_truth(blockface)
    h, w = truth["height"], truth["width"]
    ang = np.array([j.angle_deg for j in truth["jitters"]])
    sh = np.array([[j.dx_px, j.dy_px] for j in truth["jitters"]])
    assert np.abs(ang).max() < 0.5 and np.abs(sh).max() <= 3.0  # small camera jitter
    assert np.abs(sh).max() > 1.0 and np.abs(ang).max() > 0.1
    b = truth["frame_border"]["width_px"]
    spec = np.zeros((3,)), np.zeros((3,))
    for k in range(truth["n_slices"]):
        photo = read_image(blockface / "photos" / truth["files"][k])
        lum = _lum(photo)
        ring = np.ones((h, w), bool)
        ring[b:h - b, b:w - b] = False
        assert lum[ring].mean() < 20 and lum[b + 2:h - b - 2, b + 2:w - b - 2].min() > 25  # dark, fixed border
        fos = truth["fossil"][k]
        assert not (fos & ~ndimage.binary_erosion(block_mask(truth, k), iterations=4)).any()  # inside the block
        if fos.sum() > 200:
            ideal = _to_ideal(photo, truth["jitters"][k])
            core = ndimage.binary_erosion(fos, iterations=3)
            emb = ndimage.binary_erosion(block_mask(truth, k), iterations=6) & ~ndimage.binary_dilation(fos, iterations=8)
            spec[0][:] += ideal[core].mean(axis=0) - ideal[emb].mean(axis=0)
            spec[1][:] += ideal[core].std(axis=0) + ideal[emb].std(axis=0)
    # the specimen: large, reddish (red > green, blue) and separated from the embedding in the
    # channel the truth names, darker there; red, the default channel, barely separates them
    fos = truth["fossil"]
    big = int(np.argmax(fos.sum(axis=(1, 2))))
    ys, xs = np.nonzero(fos[big])
    assert np.ptp(xs) > 0.3 * w and np.ptp(ys) > 0.45 * h
    assert max(truth["specimen_frame_fraction"]) > 0.09
    assert (fos.any(axis=(1, 2))).mean() > 0.75
    c = truth["contrast"]
    r, g, bl = c["specimen_mean_rgb"]
    assert r > g + 0.15 and r > bl + 0.15
    assert c["threshold_channel"] in ("green", "blue") and c["specimen_darker"]
    sep = np.abs(spec[0]) / spec[1]
    i = c["threshold_channel_index"]
    assert spec[0][i] < 0 and sep[i] > 2.0 and sep[0] < 0.6 * sep[i], sep  # measured on the photos


def test_blockface_truth_functions(blockface):
    truth = load_truth(blockface)
    assert np.array_equal(truth_sdf_px(blockface) < 0, truth["fossil"])
    g = expected_registration(blockface, datum=3)
    p = np.array([[30.0, 40.0], [200.0, 150.0]])
    for gi, ji in zip(g, truth["jitters"], strict=True):
        np.testing.assert_allclose(gi.apply(ji.apply(p)), truth["jitters"][3].apply(p), atol=1e-9)
    assert truth_retouch_masks(blockface, (10, 10, 200, 170)) == {}  # no grains, no halo
    v, f = truth_surface_mm(blockface)
    px = SCEN["pixel_size_um"] / 1000
    assert SCEN["slice_spacing_um"] == SCEN["pixel_size_um"]  # cubic voxels: a voxel is px**3
    # the surface lies where the truth's fossil voxels are: its box in x and y is theirs (in
    # mm, from the first pixel), and the closed surface holds their volume (measured: 4.343
    # against 4.349 mm³, 0.15 %)
    fos = truth["fossil"]
    for axis, (lo, hi) in ((0, (v[:, 0].min(), v[:, 0].max())), (1, (v[:, 1].min(), v[:, 1].max()))):
        cols = np.nonzero(fos.any(axis=(0, 1 + axis)))[0] * px
        assert abs(lo - cols.min()) < 1.5 * px and abs(hi - cols.max()) < 1.5 * px, (axis, lo, hi, cols.min(), cols.max())
    st = mesh_stats(v, f)
    assert len(f) > 1000 and st["watertight"] and st["components"] == 1
    assert st["volume_mm3"] == pytest.approx(fos.sum() * px**3, rel=0.01), (st["volume_mm3"], fos.sum() * px**3)
    with pytest.raises(InputError, match="uneven"):
        lighting_field(truth, 0)
    with pytest.raises(InputError, match="split: none"):
        simulate_run(blockface.parent / "x", split="pair", scenario="blockface", **SCEN)


def test_filled_fossil_fills_the_block(tmp_path):
    flat_sigma_px = 25  # the default background flattening
    for split in ("none", "pair"):
        out = tmp_path / split
        simulate_run(out, split=split, image_format="png", scenario="filled", **dict(SIM, n_slices=20))
        runs = ["whole"] if split == "none" else ["part", "counterpart"]
        for run in runs:
            truth = load_truth(out / run)
            frac = []
            for k in range(truth["n_slices"]):
                blk = block_mask(truth, k)
                assert not (truth["fossil"][k] & ~ndimage.binary_erosion(blk, iterations=3)).any()
                frac.append(truth["fossil"][k].sum() / blk.sum())
            np.testing.assert_allclose(frac, truth["fill"]["fraction"], atol=1e-5)
            assert (0.6 if split == "none" else 0.55) <= max(frac) <= 0.72, max(frac)
            k = int(np.argmax(frac))
            # far wider than the flattening: its core is > 2 sigma from any matrix
            assert ndimage.distance_transform_edt(truth["fossil"][k]).max() > 2 * flat_sigma_px
            # on the photo: the dark share of the block is the fossil's share
            ideal = _lum(_to_ideal(read_image(out / run / "photos" / truth["files"][k]), truth["jitters"][k]))
            blk = ndimage.binary_erosion(block_mask(truth, k), iterations=3)
            fos = truth["fossil"][k]
            mid = 0.5 * (np.median(ideal[fos & blk]) + np.median(ideal[blk & ~fos]))
            assert abs((ideal[blk] < mid).mean() - fos[blk].mean()) < 0.06
            assert np.array_equal(truth_sdf_px(out / run) < 0, truth["fossil"])
    sim = json.loads((tmp_path / "pair" / "simulation.json").read_text())
    assert sim["scenario"] == "filled" and sim["phantom"]["kind"] == "solid"
    assert 2.0 <= abs(sim["runs"]["counterpart"]["placement"]["rotation_deg"]) <= 6.0


def test_tube_scenario_thin_separate_tube(tmp_path, pair):
    out = tmp_path / "tube"
    simulate_run(out, split="pair", image_format="png", scenario="tube", **SIM)
    total = 0.0
    px, dz = SIM["pixel_size_um"] / 1000, SIM["slice_spacing_um"] / 1000
    for run in ("part", "counterpart"):
        truth = load_truth(out / run)
        tube, fossil = truth["thin_tube_mask"], truth["fossil"]
        info = truth["thin_tube"]
        assert info["radius_px"] == 1.5 and info["radius_mm"] == pytest.approx(1.5 * px)
        assert not (tube & ~fossil).any()
        # today's fossil, unchanged, plus the tube
        np.testing.assert_array_equal(fossil & ~tube, load_truth(pair / run)["fossil"])
        present = tube.any(axis=(1, 2))
        assert present.mean() >= 0.8 and info["slices_present"] == np.flatnonzero(present).tolist()
        for k in np.flatnonzero(present):
            body = fossil[k] & ~tube[k]
            # separated from the body, and a thin tube: 3 px across
            assert ndimage.distance_transform_edt(~body)[tube[k]].min() >= 5.0
            lab, n = ndimage.label(tube[k])
            assert n >= 1 and 1.0 <= ndimage.distance_transform_edt(tube[k]).max() <= 2.3
        assert info["min_gap_px"] >= 5.0
        # the centreline runs through the mask, and through a dark line on the photos
        cl = np.array(info["centreline_run_xyk"])
        cl = cl[(cl[:, 2] > 0) & (cl[:, 2] < truth["n_slices"] - 1)]
        ks = np.round(cl[:, 2]).astype(int)
        on = [tube[k, int(round(y)), int(round(x))] for x, y, k in zip(cl[:, 0], cl[:, 1], ks, strict=True)]
        assert np.mean(on) > 0.9
        dark = []
        for k in sorted(set(ks.tolist()))[::3]:
            ideal = _lum(_to_ideal(read_image(out / run / "photos" / truth["files"][k]), truth["jitters"][k]))
            ring = ndimage.binary_dilation(tube[k], iterations=6) & ~ndimage.binary_dilation(fossil[k], iterations=2)
            dark.append(np.median(ideal[ring]) - ideal[ndimage.binary_erosion(tube[k]) | (tube[k] & (
                ndimage.distance_transform_edt(tube[k]) >= 1.4))].mean())
        assert np.median(dark) > 35, dark
        total += tube.sum() * px * px * dz
    assert total == pytest.approx(info["volume_mm3"], rel=0.15)  # the two halves hold the whole tube
    sim = json.loads((out / "simulation.json").read_text())
    assert phantom_from_json(sim["phantom"]).thin_tubes


def test_uneven_lighting_gradient_on_photos(tmp_path, pair):
    out = tmp_path / "uneven"
    simulate_run(out, split="pair", image_format="png", scenario="uneven", **SIM)
    truth = load_truth(out / "part")
    demo = load_truth(pair / "part")
    per = truth["uneven_lighting"]["per_slice"]
    h, w = truth["height"], truth["width"]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    # slowly changing: direction, ramp and vignette move a little from slice to slice
    d = np.diff([p["gradient_direction_deg"] for p in per])
    assert 0 < np.abs(d).max() < 2.0 and abs(sum(d)) > 10
    assert all(p["vignette_strength"] >= 0.4 for p in per)  # demo: 0.14
    assert np.abs(np.diff([p["gradient_amplitude"] for p in per])).max() < 0.02

    def ramp_and_vignette(sl):
        th = math.radians(sl["gradient_direction_deg"])
        c, s = math.cos(th), math.sin(th)
        ramp = ((xs - (w - 1) / 2) * c + (ys - (h - 1) / 2) * s) / (0.5 * ((w - 1) * abs(c) + (h - 1) * abs(s)))
        vx, vy = sl["vignette_centre_xy_px"]
        return ramp, 1 - sl["vignette_strength"] * ((xs - vx) ** 2 + (ys - vy) ** 2) / (0.25 * (w * w + h * h))

    for k in (0, truth["n_slices"] // 2, truth["n_slices"] - 1):
        f = lighting_field(truth, k)
        assert f.max() / f.min() > 2.0  # strong: ramp and vignette together
        # measured on the photos: the ratio to the demo's photo of the same seed (same scene,
        # jitter and noise draws; the demo's vignette is 0.14) over the matrix, the
        # vignette divided out, fitted with c0 (1 + A/2 s)
        fos = ndimage.binary_dilation(truth["fossil"][k] | stray_grain_mask(truth, k) | halo_mask(truth, k),
                                      iterations=6)
        dist, _ = block_distance(truth["block"], xs, ys, k)
        matrix = apply_jitter(((dist > 10) & ~fos).astype(np.float32), truth["jitters"][k]) > 0.99
        ratio = (_lum(read_image(out / "part" / "photos" / truth["files"][k]))
                 / _lum(read_image(pair / "part" / "photos" / demo["files"][k])))
        assert np.corrcoef(ratio[matrix], f[matrix])[0, 1] > 0.9
        ramp, vig = ramp_and_vignette(per[k])
        dv = truth["uneven_lighting"]["replaces_vignette"]
        demo_vig = 1 - dv["strength"] * ((xs - dv["centre_xy_px"][0]) ** 2 + (ys - dv["centre_xy_px"][1]) ** 2) / (
            0.25 * (w * w + h * h))
        c1, c0 = np.polyfit(ramp[matrix], (ratio * demo_vig / vig)[matrix], 1)
        assert abs(2 * c1 / c0 - per[k]["gradient_amplitude"]) < 0.08, (k, 2 * c1 / c0)
        # and the vignette: c0 (1 - V rr) fitted to what the ramp leaves
        vx, vy = per[k]["vignette_centre_xy_px"]
        rr = ((xs - vx) ** 2 + (ys - vy) ** 2) / (0.25 * (w * w + h * h))
        rest = ratio * demo_vig / (1 + 0.5 * per[k]["gradient_amplitude"] * ramp)
        c1, c0 = np.polyfit(rr[matrix], rest[matrix], 1)
        assert abs(-c1 / c0 - per[k]["vignette_strength"]) < 0.08, (k, -c1 / c0)
    # the same fossil, blocks and jitter as the demo of this seed
    np.testing.assert_array_equal(truth["fossil"], demo["fossil"])
    assert [j.matrix().tolist() for j in truth["jitters"]] == [j.matrix().tolist() for j in demo["jitters"]]


def test_scenarios_deterministic(tmp_path):
    small = dict(SIM, n_slices=4, height=160, width=200)
    for sc in ("blockface", "filled", "tube", "uneven", "artefacts"):
        split = "none" if sc == "blockface" else "pair"
        for name, seed in (("a", 3), ("b", 3), ("c", 4)):
            simulate_run(tmp_path / sc / name, split=split, image_format="png", scenario=sc, **dict(small, seed=seed))
        a = tmp_path / sc / "a"
        files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
        assert len(files) >= 8
        for f in files:
            assert (a / f).read_bytes() == (tmp_path / sc / "b" / f).read_bytes(), (sc, f)
        photo = files[[str(f).endswith("slice_0001.png") for f in files].index(True)]
        assert (a / photo).read_bytes() != (tmp_path / sc / "c" / photo).read_bytes()
        assert json.loads((a / "simulation.json").read_text())["scenario"] == sc
    with pytest.raises(InputError, match="scenario"):
        simulate_run(tmp_path / "x", scenario="atlas", **small)


# ============================================================================ the named steps (issue #18)
# Known answers worked out by hand from each step's definition.


def _rect_block(corner_xy, lengths=(100.0, 60.0), rough=4.0) -> dict:
    """An untilted demo block: polished edges along +x and +y from ``corner_xy``."""
    return {"corner_xy_px": list(corner_xy), "edge_directions": [[1.0, 0.0], [0.0, 1.0]],
            "edge_lengths_px": list(lengths), "rough_amplitude_px": rough}


def test_inner_radius_and_room_for_fossil():
    # centre (30, 20): 30 and 20 px from the polished edges, 100-4-30 = 66 and 60-4-20 = 36
    # from the rough sides; less 8 px
    assert _inner_radius(_rect_block((0, 0)), (30.0, 20.0)) == pytest.approx(12.0)
    # the counterpart's block is seen through its placement (run x = part x - 10): (20, 20)
    # in a block whose corner is at (5, 0): 15 px from its edge -> 7 px
    cp = Placement(False, 0.0, (10.0, 0.0), (49.5, 29.5), -1, -1)
    blocks = {"part": _rect_block((0, 0)), "counterpart": _rect_block((5, 0))}
    placements = {"part": Placement.identity(100, 60), "counterpart": cp}
    assert _room_for_fossil_px(blocks, placements, np.array([30.0, 20.0])) == pytest.approx(7.0)
    assert _room_for_fossil_px({"whole": blocks["part"]}, placements, np.array([30.0, 20.0])) \
        == pytest.approx(12.0)


def test_counterpart_placement_turn_and_mirror():
    setup = _Setup(seed=11, n_slices=8, height=100, width=120, pixel_size_um=40.0, slice_spacing_um=40.0)
    for seed in range(6):
        demo = _counterpart_placement(np.random.default_rng([seed, 99]), setup, "demo")
        filled = _counterpart_placement(np.random.default_rng([seed, 99]), setup, "filled")
        assert demo.mirror_x and (demo.z_sign, demo.z_offset_slices) == (-1, -1)
        assert demo.centre_px == (59.5, 49.5)
        assert 12 <= abs(demo.rotation_deg) <= 28 and 2 <= abs(filled.rotation_deg) <= 6
        assert math.copysign(1, demo.rotation_deg) == math.copysign(1, filled.rotation_deg)
        assert filled.translation_px == demo.translation_px
        assert all(abs(t) <= 0.03 * s for t, s in zip(demo.translation_px, (120, 100), strict=True))


def test_run_planes():
    assert _run_planes("part", 10, 5) == (5, 5, 1)  # planes 5, 6, ... 9
    assert _run_planes("counterpart", 10, 5) == (5, 4, -1)  # planes 4, 3, ... 0
    assert _run_planes("whole", 10, 0) == (10, 0, 1)


def test_halo_slices():
    # planes 0, 0.1, ... 0.5 mm: 0.2, 0.3, 0.4 lie in 0.15 .. 0.42
    assert _halo_slices(6, 0, 1, 0.1, 0.15, 0.42) == (2, 4)
    # a counterpart from plane 5 down: slice k at (5 - k) * 0.1 mm -> slices 1, 2, 3
    assert _halo_slices(6, 5, -1, 0.1, 0.15, 0.42) == (1, 3)
    assert _halo_slices(6, 0, 1, 0.1, 2.0, 3.0) == (0, 5)  # no slice in the body: the whole run


def test_image_format_names():
    assert [_image_format(f) for f in (".JPEG", "jpg", "PNG", "bmp")] == ["jpg", "jpg", "png", "bmp"]
    with pytest.raises(InputError, match="split: none"):
        _checked_request(split="pair", image_format="png", n_slices=6, pixel_size_um=10.0, slice_spacing_um=10.0,
                           scenario="blockface")


def test_fill_truth_areas():
    block = _rect_block((10, 10), lengths=(40.0, 30.0), rough=0.0)
    block.update({"rough_seed": [1, 2], "rough_knot_slices": 25, "margin_px": 10.0})
    inside = block_mask({"height": 60, "width": 70, "block": block}, 0)
    fossil = np.zeros((2, 60, 70), bool)
    fossil[0] = inside  # fills the block
    fossil[1, 20:25, 20:30] = True  # 50 px
    fill = _fill_truth(block, fossil)
    area = int(inside.sum())
    assert 0 < area < 60 * 70
    assert fill["block_area_px"] == [area, area] and fill["fossil_area_px"] == [area, 50]
    assert fill["fraction"] == [1.0, round(50 / area, 6)] and fill["max_fraction"] == 1.0


def test_frame_border_and_card_place():
    assert _frame_border_px(200, 160) == 6  # 4 % of 160 = 6.4
    assert _frame_border_px(50, 40) == 4  # at least 4
    # 200 - 1 - 5 - 6 - 15 = 173; 5 + 7 + 10 = 22 (top) or 99 - 5 - 7 - 10 = 77
    assert _card_centre_xy_px(200, 100, 5, (30, 20), top=True) == [173.0, 22.0]
    assert _card_centre_xy_px(200, 100, 5, (30, 20), top=False) == [173.0, 77.0]
    f = _frame_border_factor(10, 8, 2)
    assert f[0, 5] == pytest.approx(BF_BORDER_FACTOR) and f[4, 1] == pytest.approx(BF_BORDER_FACTOR)
    assert f[4, 2] == pytest.approx(1.0) and f[2, 5] == pytest.approx(1.0)
    assert f[4, 8] == pytest.approx(BF_BORDER_FACTOR) and f[6, 4] == pytest.approx(BF_BORDER_FACTOR)


def test_keep_out_mask():
    # frame 100x80, border 4: within 4 + 3 (jitter) + 6 = 13 px of the frame's edge; card of
    # 6x8 px (diagonal 10) at (70, 40): within 5 + 4 (card move) + 6 = 15 px of its centre
    m = _keep_out_mask(100, 80, 4, (70.0, 40.0), (6, 8))
    assert m[40, 12] and not m[40, 13] and m[12, 40] and not m[13, 40] and m[40, 87] and not m[40, 86]
    assert m[40, 56] and not m[40, 54] and m[40, 70]


def _ellipse_block(semi_axes) -> dict:
    return {"kind": "blockface", "centre_xy_px": [50.0, 40.0], "semi_axes_px": list(semi_axes),
            "exponent": 2.0, "tilt_deg": 0.0, "harmonics": []}


def test_shrink_block_to_fit():
    keep_out = _keep_out_mask(100, 80, 4, (-100.0, -100.0), (6, 8))  # the frame edge only: x, y < 13
    fits = _shrink_block_to_fit(_ellipse_block((30.0, 20.0)), keep_out, [0])
    assert fits["semi_axes_px"] == [30.0, 20.0]
    # 40 px reaches x = 10; 38.4 still x = 11.6 < 13; 36.864 stays at x > 13.1: two shrinks
    big = _ellipse_block((40.0, 20.0))
    shrunk = _shrink_block_to_fit(big, keep_out, [0, 3])
    assert shrunk["semi_axes_px"] == pytest.approx([40 * 0.96**2, 20 * 0.96**2])
    assert big["semi_axes_px"] == [40.0, 20.0]  # the input is left as it was
    with pytest.raises(InputError, match="no room"):
        _shrink_block_to_fit(big, np.ones((80, 100), bool), [0])


def test_blockface_specimen_lobes():
    setup = _Setup(seed=1, n_slices=10, height=100, width=200, pixel_size_um=40.0, slice_spacing_um=40.0)
    body, head = _blockface_specimen(1.0, np.array([100.0, 50.0]), 0.0, 40.0, setup).lobes
    # body: semi-axes 0.75 * 40 = 30 px and 20 px (1.2, 0.8 mm); depth 10 * 0.04 = 0.4 mm,
    # centre plane (10 - 1) / 2 * 0.04 = 0.18 mm
    assert body == pytest.approx((4.0, 2.0, 0.18, 1.2, 0.8, 0.184, 0.0, 2.2, 3.0, 0.05))
    # head: 0.62 * 30 = 18.6 px ahead along the heading (+x)
    assert head == pytest.approx((118.6 * 0.04, 2.0, 0.2, 0.66, 0.576, 0.136, 0.0, 2.0, 0.0, 0.0))


def test_ghost_below_weights():
    ones, zeros = np.ones((9, 9), np.float32), np.zeros((9, 9), np.float32)
    assert _ghost_below(lambda k: ones, 0, 2) == pytest.approx(np.ones((9, 9)))  # weights sum to 1
    assert _ghost_below(lambda k: ones if k == 2 else zeros, 0, 2) == pytest.approx(np.full((9, 9), 0.33))
    assert not _ghost_below(lambda k: ones if k == 0 else zeros, 0, 2).any()  # the plane itself is not a ghost


def test_blockface_colours():
    z = np.zeros((3, 4), np.float32)
    assert _embedding_rgb(z, z, z, z) == pytest.approx(np.broadcast_to(BF_EMBED_RGB, (3, 4, 3)))
    full_ghost = np.full((3, 4), 1 / BF_GHOST_STRENGTH, np.float32)
    assert _embedding_rgb(z, z, z, full_ghost) == pytest.approx(np.broadcast_to(BF_PINK_RGB, (3, 4, 3)))
    assert _specimen_rgb(z, z, z) == pytest.approx(np.broadcast_to(BF_PINK_RGB, (3, 4, 3)))
    red = _specimen_rgb(z, z + 10, z)  # blotches: all red
    assert red == pytest.approx(np.broadcast_to(BF_RED_RGB, (3, 4, 3)))
    whitish = _specimen_rgb(z - 10, z + 10, z)  # unstained: 85 % of the way to white
    assert whitish[0, 0] == pytest.approx(BF_RED_RGB + 0.85 * (BF_WHITE_RGB - BF_RED_RGB), abs=1e-6)
    rgb, surround = np.full((1, 3, 3), 0.8, np.float32), np.zeros((1, 3, 3), np.float32)
    bd = np.array([[-50.0, 0.0, 50.0]], np.float32)
    out = _block_on_stage(rgb, bd, surround)
    assert out[0, 0] == pytest.approx([0, 0, 0])  # outside: the stage
    assert out[0, 1] == pytest.approx(0.5 * (0.8 + 0.45 * (BF_RIM_RGB - 0.8)))  # on the outline: half, rim 0.45
    assert out[0, 2] == pytest.approx([0.8, 0.8, 0.8])  # deep inside: the block's content
    assert rgb[0, 1] == pytest.approx([0.8, 0.8, 0.8])


def test_paste_card():
    ys, xs = np.mgrid[0:21, 0:21].astype(np.float32)
    rgb = np.zeros((21, 21, 3), np.float32)
    patch = np.full((4, 6, 3), 0.9, np.float32)  # 6 px wide, 4 px high
    out = _paste_card(rgb, patch, (10.0, 10.0), 0.0, xs, ys)
    assert out[10, 8:13, 0] == pytest.approx([0.9] * 5) and out[9:12, 10, 0] == pytest.approx([0.9] * 3)
    assert out[10, 13, 0] == pytest.approx(0.45) and out[10, 7, 0] == pytest.approx(0.45)  # half-covered edge
    assert out[12, 10, 0] == pytest.approx(0.45) and out[10, 14, 0] == 0 and out[13, 10, 0] == 0
    assert not rgb.any()
    turned = _paste_card(rgb, patch, (10.0, 10.0), 90.0, xs, ys)  # now 4 px wide, 6 px high
    assert turned[13, 10, 0] == pytest.approx(0.45) and turned[10, 12, 0] == pytest.approx(0.45)


def test_lighting_gains():
    d = {"amplitude": 0.0, "cycles": 1.0, "phase": 0.0, "trend": 0.1, "colour_amplitude": 0.0, "colour_cycles": 1.0,
         "colour_phase": [0.0, 1.0, 2.0]}
    assert _lighting_gains(d, 1.0) == pytest.approx([1.05] * 3)  # 1 + 0.1 * (1 - 0.5)
    d = dict(d, trend=0.0, colour_amplitude=0.1, colour_cycles=0.25, colour_phase=[0.0, math.pi / 2, math.pi])
    assert _lighting_gains(d, 1.0) == pytest.approx([1.1, 1.0, 0.9])  # sin(pi/2 + phase)
    d = dict(d, amplitude=0.2, cycles=0.25, colour_amplitude=0.0)
    assert _lighting_gains(d, 1.0) == pytest.approx([1.2] * 3)


def test_contrast_regions_and_truth():
    fossil = np.zeros((40, 40), bool)
    fossil[15:25, 15:25] = True
    reg = _contrast_regions(fossil, np.full((40, 40), 100.0, np.float32))
    # eroded by 2 px: 6 x 6; dilated by 6 px (city block): 100 + 4 * 10 * 6 + 4 * 15 = 400
    assert reg["specimen"].sum() == 36 and reg["embedding"].sum() == 1600 - 400
    rec = _BlockfaceRecord.empty(1, 1, 4, (30, 20))
    rec.sums = {"specimen": np.zeros((2, 3)), "embedding": np.zeros((2, 3))}
    for key, pixels in (("specimen", [[0.2, 0.5, 0.1], [0.4, 0.5, 0.3]]),
                        ("embedding", [[0.9, 0.5, 0.9], [0.7, 0.5, 0.7]])):
        v = np.array(pixels)
        rec.sums[key] += [v.sum(axis=0), (v * v).sum(axis=0)]
        rec.counts[key] = 2
    c = _contrast_truth(rec.sums, rec.counts)
    assert c["specimen_mean_rgb"] == pytest.approx([0.3, 0.5, 0.2]) and c["embedding_mean_rgb"] == [0.8, 0.5, 0.8]
    assert c["specimen_std_rgb"] == pytest.approx([0.1, 0.0, 0.1], abs=1e-5)
    # |diff| / (sum of stds): 0.5 / 0.2, 0 / 0, 0.6 / 0.2
    assert c["separation"] == pytest.approx([2.5, 0.0, 3.0], abs=1e-3)
    assert (c["threshold_channel"], c["threshold_channel_index"], c["specimen_darker"]) == ("blue", 2, True)


def test_blockface_record_notes():
    rec = _BlockfaceRecord.empty(2, 10, 10, (6, 4))
    fossil = np.zeros((10, 10), bool)
    fossil[2:6, 2:7] = True  # 20 px
    bd = np.full((10, 10), -1.0, np.float32)
    bd[:, :8] = 3.0  # the block: 80 px, too close to its outline for the embedding region
    rec.note_scene(1, np.full((10, 10, 3), 0.25, np.float32), fossil, bd)
    assert rec.truth[1].sum() == 20 and not rec.truth[0].any()
    assert rec.block_area_px == [80] and rec.specimen_share == [0.2]
    assert rec.counts == {"specimen": 0, "embedding": 0}  # 4 px high: eroded away
    fossil[2:8, 1:9] = True
    rec.note_scene(0, np.full((10, 10, 3), 0.25, np.float32), fossil, bd)
    assert rec.counts["specimen"] == 2 * 4 and rec.sums["specimen"][0] == pytest.approx([2.0] * 3)
    rec.note_card("7", (3.0, 4.0), 1.5, Rigid(0.0, 2.0, -1.0, (4.5, 4.5)))
    assert rec.card["text"] == ["7"] and rec.card["centre_photo_xy_px"] == [[5.0, 3.0]]
    assert rec.card["centre_xy_px"] == [[3.0, 4.0]] and rec.card["photo_angle_offset_deg"] == [0.0]


class _PlaneGrid:
    """A stand-in for a run grid: signed distance -z everywhere (fossil deeper down)."""

    def sdf_px(self, z_mm):
        return np.full((2, 3), -z_mm, np.float32)


def test_coverage_cache():
    cov = _Coverage(_PlaneGrid(), 0.25)
    assert [float(cov(k)[0, 0]) for k in range(4)] == [0.5, 0.75, 1.0, 1.0]
    cov.prune(2)
    assert sorted(cov.cache) == [2, 3]


def test_whole_fossil_of_a_single_run_is_its_truth():
    part = np.ones((3, 4, 5), bool)
    assert _whole_fossil(None, None, 0, part) is part


def test_spines_scenario_thin_spines_tube_and_grains(tmp_path):
    """Scenario "spines" (issue #28): six thin spines of radius 1.6 px that start inside the
    shell and reach beyond it, the thin helical tube apart from the body, the demo's four stray
    grains per run; the truth of both runs holds spines and tube; the phantom survives its JSON."""
    sim = dict(seed=5, n_slices=12, height=208, width=256, pixel_size_um=12.0, slice_spacing_um=30.0)
    out = tmp_path / "sp"
    simulate_run(out, split="pair", image_format="png", scenario="spines", **sim)
    ph = phantom_from_json(json.loads((out / "simulation.json").read_text())["phantom"])
    px = 0.012
    assert len(ph.thin_spines) == THIN_SPINES == 6 and len(ph.thin_tubes) == 1
    body = replace(ph, thin_spines=(), thin_tubes=())
    grid = _RunGrid(body, sim["width"], sim["height"], sim["pixel_size_um"], None)
    tips = []
    for pts, radii in ph.thin_spine_polylines():
        assert radii[0] / px == pytest.approx(1.6)
        length = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
        assert 0.25 * ph.length_mm < length < 0.4 * ph.length_mm
        # the base inside the shell (attached), the tip off the body
        base, tip = (grid.sdf_px(p[2])[int(round(p[1] / px)), int(round(p[0] / px))] for p in (pts[0], pts[-1]))
        assert base < 0 and tip > 1.0, (base, tip)
        tips.append(tip)
    assert np.median(tips) > 3.0, tips  # (on this tiny stack the genal spines run close by)
    on = []
    for run in ("part", "counterpart"):
        truth = load_truth(out / run)
        info = truth["thin_spines"]
        assert info["count"] == 6 and info["radius_px"] == 1.6 and len(truth["stray_grains"]) == 4
        assert truth["thin_tube"]["min_gap_px"] >= 5.0 and not (truth["thin_tube_mask"] & ~truth["fossil"]).any()
        # the spines' centrelines run through the truth mask where they cross a slice plane
        for sp in info["spines"]:
            cl = np.asarray(sp["centreline_run_xyk"])
            cl = cl[(np.abs(cl[:, 2] - np.round(cl[:, 2])) < 0.15) & (cl[:, 2] > -0.5)
                    & (cl[:, 2] < truth["n_slices"] - 0.5)]
            on += [truth["fossil"][int(round(k)), int(round(y)), int(round(x))] for x, y, k in cl]
    assert len(on) >= 6 and np.mean(on) > 0.9, on
