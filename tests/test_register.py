"""Tests of grindstack.register: known-answer fits on synthetic edges, the stack entry
function (fallback, corrections, crop, drop), CThead and a small simulated run."""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy import ndimage as ndi
from scipy.special import erf

from grindstack import io
from grindstack.geometry import Rigid
from grindstack.params import Correction, RegisterParams, read_corrections
from grindstack.qc import QCError
from grindstack.register.checks import _search_range_check, continuity_breaks
from grindstack.register.crop import shrink_crop_to_photos
from grindstack.register.fiducial import (
    CORNERS,
    EdgeLine,
    FiducialError,
    FiducialFit,
    _edge_gradient,
    _edge_gradient_band,
    _edge_line,
    _edge_lines,
    _gaussian_filter,
    _ransac_line_inliers,
    _robust_edge_fit,
    _subpixel_edge_positions,
    corner_fit_score,
    fit_fiducial_edges,
    rigid_from_fiducials,
)
from grindstack.register.helpers import _block_mean_f32, _fill_holes, _open_cross
from grindstack.register.intensity import keyframes, outside_search_range, register_intensity, runs_from_datum
from grindstack.register.method import corner_consistency, fiducial_problems, sample_indices
from grindstack.register.pass2 import _fits_out_of_range, stack_continuity
from grindstack.register.plan import apply_corrections, spread_drift_correction
from grindstack.register.specimen import register_specimen
from grindstack.register.stack import check_register_params
from grindstack.register.warp import warp_slice
from grindstack.simulate import simulate_run
from grindstack.simulate.truth import expected_registration

H, W = 240, 320
C = ((W - 1) / 2, (H - 1) / 2)
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
_TEX = ndi.gaussian_filter(np.random.default_rng(123).standard_normal((H + 120, W + 120)), 3)
_TEX /= _TEX.std()


def synth(corner="top-left", jitter: Rigid | None = None, seed=0, block=(40.0, 30.0), blur=0.8, noise=2.0,
          colour=True, dtype=np.uint8, texture=12.0):
    """A photo: light block (corner at ``block`` in the ideal frame, edges along the axes)
    on dark resin, with matrix texture and noise; ``jitter`` maps ideal -> photo."""
    rng = np.random.default_rng(seed)
    jit = jitter or Rigid.identity(C)
    ys, xs = np.mgrid[0:H, 0:W].astype(float)
    p = jit.inverse().apply(np.column_stack([xs.ravel(), ys.ravel()]))
    x, y = p[:, 0].reshape(H, W), p[:, 1].reshape(H, W)
    bx, by = block
    vert, horiz = corner.split("-")
    dx = (x - bx) if horiz == "left" else ((W - 1 - bx) - x)
    dy = (y - by) if vert == "top" else ((H - 1 - by) - y)
    s = blur * math.sqrt(2)
    inside = 0.25 * (1 + erf(dx / s)) * (1 + erf(dy / s))
    tex = ndi.map_coordinates(_TEX, [y + 60, x + 60], order=1)
    val = 30 + inside * (170 + texture * tex) + rng.normal(0, noise, x.shape)
    scale = 257 if dtype == np.uint16 else 1
    img = np.clip(val * scale + 0.5, 0, np.iinfo(dtype).max).astype(dtype)
    if colour:
        img = np.stack([img, (img * 0.9).astype(dtype), (img * 0.8).astype(dtype)], -1)
    return img


def max_err_px(a: Rigid, b: Rigid) -> float:
    pts = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1], C], float)
    return float(np.max(np.linalg.norm(a.apply(pts) - b.apply(pts), axis=1)))


def read_tsv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh, delimiter="\t"))


def rigid_of(row) -> Rigid:
    return Rigid(float(row["angle_deg"]), float(row["dx_px"]), float(row["dy_px"]), C)


# ----------------------------------------------------------------------------- fits


@pytest.mark.parametrize("corner", CORNERS)
def test_fiducial_known_answer_every_corner(corner):
    j = Rigid(1.3, 4.2, -3.7, C)
    datum, moving = synth(corner), synth(corner, j, seed=1)
    fd = fit_fiducial_edges(datum, corner)
    fm = fit_fiducial_edges(moving, "auto")
    assert fm.corner == corner and fit_fiducial_edges(datum, "auto").corner == corner
    assert abs(fm.angle_h_deg - 1.3) < 0.03 and abs(fm.angle_v_deg - 1.3) < 0.03
    g = rigid_from_fiducials(fm, fd)
    truth = j.inverse()  # G = J_d o J_i^-1 with J_d = identity
    assert abs(g.angle_deg - truth.angle_deg) < 0.005
    assert max_err_px(g, truth) < 0.05
    assert fm.residual_px < 0.2 and min(fm.inliers) > 150


def test_corner_point_and_angle_exact():
    # corner of the ideal block at (40, 30), edges turned by 0.5 deg about it: the fit
    # finds the corner within 0.05 px and the angles within 0.005 deg (no texture)
    j = Rigid(0.5, 0.0, 0.0, C)
    j = Rigid(0.5, *(np.array([40.0, 30.0]) - j.apply([[40.0, 30.0]])[0]), C)  # about the corner
    fit = fit_fiducial_edges(synth(jitter=j, noise=1.0, texture=0.0), "top-left")
    assert np.allclose(fit.corner_xy, (40.0, 30.0), atol=0.05)
    assert abs(fit.angle_h_deg - 0.5) < 0.005 and abs(fit.angle_v_deg - 0.5) < 0.005


def test_edges_partly_hidden_by_dust_and_chip():
    j = Rigid(-0.7, -2.5, 3.1, C)
    datum = synth()
    moving = synth(jitter=j, seed=2).copy()
    # a dark dust blob straddling the top edge and a light chip over the left edge
    yy, xx = np.mgrid[0:H, 0:W]
    top_y = j.apply([[150, 30]])[0]
    moving[(xx - top_y[0]) ** 2 + (yy - top_y[1]) ** 2 < 12**2] = 25
    left = j.apply([[40, 140]])[0]
    moving[(xx - left[0]) ** 2 + (yy - left[1]) ** 2 < 9**2] = 200
    fm = fit_fiducial_edges(moving, "auto")
    # the blob's lines are rejected: the edges are ~265 and ~195 lines long
    assert 150 < fm.h.inliers < 250 and 120 < fm.v.inliers < 185
    g = rigid_from_fiducials(fm, fit_fiducial_edges(datum))
    assert max_err_px(g, j.inverse()) < 0.05
    assert abs(g.angle_deg - j.inverse().angle_deg) < 0.005


def test_hidden_edge_raises():
    img = synth()
    img[:, :60] = img[120, 150]  # block colour over the whole left edge
    with pytest.raises(FiducialError):
        fit_fiducial_edges(img, "top-left")


def test_register_intensity_known_answer():
    j = Rigid(0.8, 3.3, -2.6, C)
    ref, mov = synth(seed=3), synth(jitter=j, seed=4)
    g = register_intensity(mov, ref, max_angle_deg=3.0)
    assert max_err_px(g, j.inverse()) < 0.2
    assert abs(g.angle_deg + 0.8) < 0.03


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_warp_slice_matches_ndimage_and_keeps_dtype(dtype):
    img = synth(dtype=dtype, colour=True)
    g = Rigid(0.9, 2.25, -1.5, C)
    box = (50, 40, 250, 200)
    out = warp_slice(img, g, box)
    assert out.dtype == dtype and out.shape == (160, 200, 3)
    m = np.linalg.inv(g.matrix())
    ys, xs = np.mgrid[40:200, 50:250].astype(float)
    px = m[0, 0] * xs + m[0, 1] * ys + m[0, 2]
    py = m[1, 0] * xs + m[1, 1] * ys + m[1, 2]
    ref = np.stack([ndi.map_coordinates(img[:, :, c].astype(np.float64), [py, px], order=1) for c in range(3)], -1)
    assert np.abs(out.astype(float) - np.rint(ref)).max() <= 1
    # rounded, not truncated: within 0.5 DN (+ arithmetic) of the exact bilinear value, no bias
    err = out.astype(float) - ref
    assert np.abs(err).max() <= 0.5 + 1e-6 and abs(err.mean()) < 0.01
    assert np.array_equal(warp_slice(img, Rigid.identity(C), box), img[40:200, 50:250])


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_warp_slice_integer_shift_is_exact(dtype):
    img = synth(dtype=dtype, colour=True)
    # G moves the photo by (+7, -3) px: the output at datum (x, y) is the photo at (x - 7, y + 3)
    out = warp_slice(img, Rigid(0.0, 7.0, -3.0, C), (20, 10, 300, 200))
    assert np.array_equal(out, img[13:203, 13:293])
    grey = img[:, :, 0]
    assert np.array_equal(warp_slice(grey, Rigid(0.0, -5.0, 4.0, C), (0, 10, 310, 230)), grey[6:226, 5:315])


def test_warp_slice_half_pixel_shift_rounds_the_mean():
    # a ramp 0, 1, 2, ... along x shifted by half a pixel: every value is the mean k + 0.5 of two
    # neighbours, a tie rounded up (half away from zero); an odd step 3: means k + 1.5 -> k + 2
    for step in (1, 3):
        ramp = np.tile((np.arange(W) * step % 256).astype(np.uint8), (H, 1))
        img = np.stack([ramp, ramp[:, ::-1], np.full_like(ramp, 77)], -1)
        out = warp_slice(img, Rigid(0.0, -0.5, 0.0, C), (0, 0, 80, 50))  # reads photo x + 0.5
        exact = (img[:50, 0:80].astype(float) + img[:50, 1:81]) / 2
        assert np.array_equal(out, np.floor(exact + 0.5).astype(np.uint8)), step
        # a quarter pixel: 0.25 / 0.75 of the way, rounded to the nearest
        out = warp_slice(img, Rigid(0.0, -0.25, 0.0, C), (0, 0, 80, 50))
        exact = 0.75 * img[:50, 0:80].astype(float) + 0.25 * img[:50, 1:81]
        assert np.array_equal(out, np.floor(exact + 0.5).astype(np.uint8)), step


def test_warp_slice_outside_the_photo_is_zero():
    img = np.full((60, 80, 3), 200, np.uint8)
    out = warp_slice(img, Rigid(0.0, 30.0, 0.0, ((79) / 2, (59) / 2)), (0, 0, 80, 60))
    assert (out[:, :29] == 0).all() and (out[:, 31:] == 200).all()
    assert not warp_slice(img, Rigid(0.0, 500.0, 0.0, (39.5, 29.5)), (0, 0, 80, 60)).any()


def test_block_mean_f32_is_imaging_block_mean_bit_for_bit():
    from grindstack.imaging import block_mean

    rng = np.random.default_rng(5)
    for f in (2, 3, 4, 5, 8):
        for shape in ((592, 812), (37, 53), (2 * f, 2 * f), (f, 9 * f), (300, f + 1)):
            x = (rng.standard_normal(shape) * 100).astype(np.float32)
            for a in (x, x[1:, 2:]):  # contiguous and a strided view
                got, want = _block_mean_f32(a, f), block_mean(a, f, dtype=np.float32)
                assert got.dtype == np.float32 and np.array_equal(got.view(np.uint32), want.view(np.uint32)), (f, shape)


def test_block_mask_helpers_are_the_ndimage_operations():
    rng = np.random.default_rng(8)
    for k in range(300):
        m = rng.random(tuple(rng.integers(1, 40, 2))) < rng.random()
        if k % 2:
            m = ndi.binary_dilation(m, iterations=2)
        assert np.array_equal(_open_cross(m), ndi.binary_opening(m, iterations=1))
        assert np.array_equal(_fill_holes(m), ndi.binary_fill_holes(m))
    yy, xx = np.mgrid[:60, :70]
    disc = (yy - 30) ** 2 + (xx - 33) ** 2 < 24**2  # a block: one background part outside
    for m in (disc, disc & ~(rng.random(disc.shape) < 0.05), disc & ((yy - 30) ** 2 + (xx - 33) ** 2 > 5**2),
              disc & (np.abs(yy - 30) > 2), ~disc, np.ones((5, 6), bool), np.zeros((5, 6), bool)):
        assert np.array_equal(_fill_holes(m), ndi.binary_fill_holes(m))


def test_ransac_line_inliers_are_skimage_ransac():
    """The coarse lines' RANSAC is skimage's, sample for sample: the same inliers on quantised
    block outlines (clean, sloped, level with every point on the line, and with outliers)."""
    from skimage.measure import LineModelND, ransac

    rng = np.random.default_rng(3)
    for k in range(400):
        n = int(rng.integers(8, 260))
        t = (np.arange(n) + 0.5) * 4 - 0.5
        slope = 0.0 if k % 4 == 0 else rng.normal(0, 0.03)
        pos = np.floor((100 + slope * t) / 4) * 4 - 0.5 if k % 2 else 100 + slope * t + rng.normal(0, 1, n)
        pos = np.where(rng.random(n) < rng.uniform(0, 0.5), pos + rng.uniform(-150, 150, n), pos)
        pts = np.column_stack([t, pos])
        for seed in (0, k):
            _, want = ransac(pts, LineModelND, min_samples=2, residual_threshold=3.0, max_trials=200,
                             stop_probability=0.9999, rng=np.random.default_rng(seed))
            got = _ransac_line_inliers(pts, 3.0, 200, 0.9999, seed)
            assert np.array_equal(got, np.zeros(n, bool) if want is None else want), (k, seed)


def test_read_slice_view_has_the_pixels_of_read_slice(tmp_path):
    rng = np.random.default_rng(4)
    for w in (1000, 37):  # rows padded to 4 bytes or not
        img = rng.integers(0, 256, (23, w, 3), dtype=np.uint8)
        path = tmp_path / f"p{w}.bmp"
        io.write_image(path, img)
        s = io.SliceFile(path, 0)
        view = io.read_slice_view(s)
        assert view.shape == img.shape and np.array_equal(view, io.read_slice(s)) and np.array_equal(view, img)
        assert not view.flags.writeable


# ----------------------------------------------------------------------------- the stack


JITTERS = [Rigid(0.0, 0.0, 0.0, C), Rigid(0.6, 3.0, -2.0, C), Rigid(-1.1, -4.5, 1.5, C), Rigid(0.3, 1.0, 4.0, C)]


def make_stack(tmp_path: Path, hide_edge_of: int | None = None, n=4) -> list[io.SliceFile]:
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(n):
        # hidden edge: the block reaches past the left border of this photo (no left edge)
        block = (-60.0, 30.0) if i == hide_edge_of else (40.0, 30.0)
        img = synth(jitter=JITTERS[i % len(JITTERS)], seed=10 + i, block=block)
        io.write_image(d / f"slice_{i + 1:04d}.png", img)
    return io.discover_slices(d, order="ascending", allow_gaps=False)


REGISTER_KEYS = {f.name for f in dataclasses.fields(RegisterParams)}


def run_stack(tmp_path, slices, name="out", method="fiducial", **kw):
    """Register ``slices`` into ``tmp_path/name``: the ``register`` settings among ``kw`` go
    into :class:`RegisterParams` (method fiducial unless given), the rest to the call."""
    out = tmp_path / name
    params = RegisterParams(method=method, **{k: v for k, v in kw.items() if k in REGISTER_KEYS})
    register_specimen(slices, out / "slices", params=params, transforms_tsv=out / "transforms.tsv",
                      crop_json=out / "crop.json", drift_png=out / "drift.png", residual_png=out / "residual.png",
                      **{k: v for k, v in kw.items() if k not in REGISTER_KEYS})
    return out


def test_stack_fiducial_outputs(tmp_path):
    slices = make_stack(tmp_path)
    out = run_stack(tmp_path, slices, threads=2)
    rows = read_tsv(out / "transforms.tsv")
    assert [r["method"] for r in rows] == ["fiducial"] * 4
    for r, j in zip(rows, JITTERS, strict=True):
        assert max_err_px(rigid_of(r), j.inverse()) < 0.05
        assert float(r["residual_px"]) < 0.2 and r["manual"] == "0" and r["dropped"] == "0"
    crop = json.loads((out / "crop.json").read_text())
    assert crop["source"] == "auto" and crop["datum"] == "slice_0001"
    # inside the block: right of x = 40 + margin and below y = 30 + margin, inside the photo on every slice
    assert crop["x0"] >= 46 and crop["y0"] >= 36 and crop["width"] > 200 and crop["height"] > 150
    shapes = {io.read_image(out / "slices" / f"{s.name}.png").shape for s in slices}
    assert shapes == {(crop["height"], crop["width"], 3)}
    # registered slices agree: the texture lines up (no resin in the crop)
    a = io.read_image(out / "slices" / "slice_0001.png").astype(float)
    b = io.read_image(out / "slices" / "slice_0003.png").astype(float)
    assert a.min() > 120 and b.min() > 120 and np.abs(a - b).mean() < 4
    for png in ("drift.png", "residual.png"):
        assert io.image_info(out / png).width > 100


def test_fallback_to_intensity_logged(tmp_path, caplog):
    slices = make_stack(tmp_path, hide_edge_of=2)
    with caplog.at_level(logging.WARNING, logger="grindstack.register"):
        out = run_stack(tmp_path, slices)
    rows = read_tsv(out / "transforms.tsv")
    assert [r["method"] for r in rows] == ["fiducial", "fiducial", "intensity-fallback", "fiducial"]
    assert any("slice_0003" in m and "intensity" in m for m in caplog.messages)
    assert max_err_px(rigid_of(rows[2]), JITTERS[2].inverse()) < 0.5
    with pytest.raises(io.InputError, match="slice_0003"):
        run_stack(tmp_path, slices, name="out2", fallback="none")


def test_manual_corrections_and_drop(tmp_path):
    slices = make_stack(tmp_path)
    base = run_stack(tmp_path, slices, name="base", crop=[60, 50, 260, 200])
    corr = tmp_path / "corrections.tsv"
    corr.write_text("# manual fixes\nslice\tdx_px\tdy_px\tangle_deg\tdrop\n"
                    "slice_0002\t2.5\t-1.0\t0.4\t0\nslice_0004\t0\t0\t0\ttrue\n")
    out = run_stack(tmp_path, slices, name="corr", crop=[60, 50, 260, 200], corrections_tsv=corr)
    b, c = read_tsv(base / "transforms.tsv"), read_tsv(out / "transforms.tsv")
    expected = Rigid(0.4, 2.5, -1.0, C).compose(rigid_of(b[1]))
    got = rigid_of(c[1])
    assert abs(got.angle_deg - expected.angle_deg) < 1e-5 and max_err_px(got, expected) < 1e-4
    assert (c[1]["manual"], c[0]["manual"], c[3]["dropped"], c[3]["manual"]) == ("1", "0", "1", "1")
    assert rows_equal(b[0], c[0]) and rows_equal(b[2], c[2])
    # output pixels: the corrected transform applied to the photo
    # (``got`` is read back from the TSV, rounded to 1e-6: a pixel whose value lies within
    # ~1e-4 DN of a rounding boundary may come out 1 DN apart)
    img = io.read_image(slices[1].path)
    diff = io.read_image(out / "slices" / "slice_0002.png").astype(int) - warp_slice(img, got, (60, 50, 260, 200))
    assert np.abs(diff).max() <= 1 and np.count_nonzero(diff) <= 0.001 * diff.size
    assert not (out / "slices" / "slice_0004.png").exists()
    assert sorted(p.name for p in (out / "slices").iterdir()) == ["slice_0001.png", "slice_0002.png", "slice_0003.png"]


def rows_equal(a, b):
    return all(abs(float(a[k]) - float(b[k])) < 1e-9 for k in ("dx_px", "dy_px", "angle_deg"))


def test_bad_corrections_rejected(tmp_path):
    names = ["slice_0001", "slice_0002"]
    p = tmp_path / "c.tsv"
    p.write_text("slice\tdx_px\nslice_0009\t1\n")
    with pytest.raises(io.InputError, match=r"c\.tsv.*row 2.*slice_0009"):
        read_corrections(p, names)
    p.write_text("slice\tdx_px\nslice_0002\tabc\n")
    with pytest.raises(io.InputError, match=r"row 2.*dx_px 'abc'"):
        read_corrections(p, names)
    p.write_text("slice\tdrop\nslice_0001\tmaybe\n")
    with pytest.raises(io.InputError, match="drop"):
        read_corrections(p, names)
    p.write_text("slice\tdx_px\tdy_px\tangle_deg\tdrop\nslice_0002\t1.5\t-2\t0.25\t1\n")
    assert read_corrections(p, names) == {"slice_0002": Correction(1.5, -2.0, 0.25, True)}


def test_explicit_crop_out_of_bounds(tmp_path):
    slices = make_stack(tmp_path)
    with pytest.raises(io.InputError, match=r"slice_000\d by \d+\.\d px"):
        run_stack(tmp_path, slices, crop=[2, 2, 300, 230])  # inside the datum, outside a jittered photo
    with pytest.raises(io.InputError, match="leaves the datum photo"):
        run_stack(tmp_path, slices, crop=[0, 0, 400, 200])


def test_method_none_is_lossless_crop(tmp_path):
    slices = make_stack(tmp_path, n=2)
    out = run_stack(tmp_path, slices, method="none", crop=[10, 20, 110, 120])
    assert [r["method"] for r in read_tsv(out / "transforms.tsv")] == ["none", "none"]
    for s in slices:
        assert np.array_equal(io.read_image(out / "slices" / f"{s.name}.png"), io.read_image(s.path)[20:120, 10:110])


def _cthead_files():
    d = DATA / "cthead"
    files = sorted(d.glob("CThead_*.png")) if d.is_dir() else []
    if len(files) < 60:
        pytest.skip(f"CThead data set not found in {d}")
    return files


def test_cthead_neighbour_pairs_near_zero():
    # already aligned CT slices: each neighbour registration is near zero
    files = _cthead_files()
    for k in range(40, 50):
        g = register_intensity(io.read_image(files[k + 1]), io.read_image(files[k]), max_angle_deg=2.0)
        assert abs(g.dx_px) < 0.5 and abs(g.dy_px) < 0.5 and abs(g.angle_deg) < 0.2, (k, g)


def test_cthead_stack_intensity_near_zero(tmp_path):
    """CThead is already aligned: through the intensity method the translations stay
    near zero. The slices are 2 mm apart and the skull's outline itself turns slowly with
    height (~0.05 deg per slice: forward and backward pair estimates are opposite, and
    registering to the datum directly gives the same angles), so over 10 slices (2 cm of
    head) the angle may reach ~0.5 deg; a real misalignment would be px and degrees."""
    files = _cthead_files()
    slices = [io.SliceFile(p, i) for i, p in enumerate(files[40:50])]
    out = run_stack(tmp_path, slices, method="intensity", max_angle_deg=2.0, threads=2)
    rows = read_tsv(out / "transforms.tsv")
    img = io.read_image(out / "slices" / f"{slices[0].name}.png")
    assert img.dtype == np.uint16 and img.shape[2] == 1
    for r in rows:
        assert abs(float(r["dx_px"])) < 0.5 and abs(float(r["dy_px"])) < 0.5, r
        assert abs(float(r["angle_deg"])) < 0.6, r
        assert r["method"] == "intensity"
    assert_continuity_clean(out)


def test_simulated_run_matches_truth(tmp_path):
    simulate_run(tmp_path / "sim", seed=3, n_slices=5, height=256, width=320, pixel_size_um=40.0,
                     slice_spacing_um=40.0, split="none")
    run = tmp_path / "sim" / "whole"
    slices = io.discover_slices(run / "photos", order="ascending", allow_gaps=False)
    out = run_stack(tmp_path, slices, threads=2)
    truth = expected_registration(run, datum=0)
    rows = read_tsv(out / "transforms.tsv")
    cc = truth[0].centre
    err = [np.linalg.norm(Rigid(float(r["angle_deg"]), float(r["dx_px"]), float(r["dy_px"]), cc).apply([cc])
                          - t.apply([cc])) for r, t in zip(rows, truth, strict=True)]
    ang = [float(r["angle_deg"]) - t.angle_deg for r, t in zip(rows, truth, strict=True)]
    assert math.sqrt(np.mean(np.square(err))) < 0.25
    assert math.sqrt(np.mean(np.square(ang))) < 0.02
    assert_continuity_clean(out)


def assert_continuity_clean(out: Path) -> None:
    """A correctly registered stack: its neighbours correlate, no fit left its search."""
    qc = {c["name"]: c for c in json.loads((out / "crop.json").read_text())["qc"]}
    assert qc["continuity"]["level"] == "ok" and qc["continuity"]["value"] > 0.8, qc["continuity"]
    assert qc["search_range"]["level"] == "ok" and qc["search_range"]["value"] == 0


def test_outputs_deterministic_across_runs_and_threads(tmp_path):
    slices = make_stack(tmp_path)
    outs = [run_stack(tmp_path, slices, name=f"run{k}", threads=t) for k, t in enumerate((2, 2, 1, 4))]
    ref = outs[0]
    tsv = (ref / "transforms.tsv").read_bytes()
    assert all((o / "transforms.tsv").read_bytes() == tsv for o in outs[1:])
    for s in slices:
        data = (ref / "slices" / f"{s.name}.png").read_bytes()
        assert all((o / "slices" / f"{s.name}.png").read_bytes() == data for o in outs[1:]), s.name
    # lossless: the datum slice (identity transform) is the photo's crop, bit for bit
    crop = json.loads((ref / "crop.json").read_text())
    img = io.read_image(ref / "slices" / f"{slices[0].name}.png")
    assert np.array_equal(img, io.read_image(slices[0].path)[crop["y0"]:crop["y1"], crop["x0"]:crop["x1"]])


def _fit_documents(slices, threads):
    """Pass 1 of ``slices`` (fiducial, datum 0) on ``threads`` workers: the datum and fit documents."""
    from grindstack.register.pass1 import register_datum, register_fit

    params = RegisterParams(method="fiducial")
    datum = register_datum(slices, params=params)
    return datum, register_fit(slices, range(len(slices)), datum, params=params, threads=threads)


def test_pass1_on_processes_is_the_same_as_on_one_thread(tmp_path):
    """Two threads fit a long enough stack on forked processes; the fit documents (transforms,
    residuals, masks, errors) are the same as one thread's, and so are the registered products."""
    from grindstack.register.pass1 import FIT_PROCESSES_MIN_SLICES, fit_workers

    slices = make_stack(tmp_path, hide_edge_of=5, n=FIT_PROCESSES_MIN_SLICES + 2)
    with fit_workers(2, len(slices)) as pool:
        assert type(pool).__name__ == "ProcessPoolExecutor"
    with fit_workers(2, FIT_PROCESSES_MIN_SLICES - 1) as pool:
        assert type(pool).__name__ == "ThreadPoolExecutor"
    _, one = _fit_documents(slices, 1)
    _, two = _fit_documents(slices, 2)
    assert one.keys() == two.keys()
    for key in one:
        assert np.array_equal(one[key], two[key], equal_nan=one[key].dtype.kind == "f"), key
    assert not one["ok"][5] and one["towards"][5] == 4  # the hidden edge's fallback went through the pool too
    a, b = run_stack(tmp_path, slices, name="one", threads=1), run_stack(tmp_path, slices, name="two", threads=2)
    for name in ["transforms.tsv", "drift.png", "residual.png", *(f"slices/{s.name}.png" for s in slices)]:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def _die(*args):
    os._exit(9)


def test_pass1_worker_that_dies_is_a_clear_error(tmp_path, monkeypatch):
    """A killed worker process (as by the out-of-memory killer) stops pass 1 with an error that
    says what happened and what to do, not a bare BrokenProcessPool."""
    import grindstack.register.pass1 as pass1

    slices = make_stack(tmp_path, n=pass1.FIT_PROCESSES_MIN_SLICES)
    datum = pass1.register_datum(slices, params=RegisterParams(method="fiducial"))
    monkeypatch.setattr(pass1, "_fit_slice", _die)  # the forked workers inherit it
    with pytest.raises(RuntimeError, match="worker process died.*memory.*one thread"):
        pass1.register_fit(slices, range(len(slices)), datum, params=RegisterParams(method="fiducial"), threads=2)


# ----------------------------------------------------------------------------- parameters


def test_register_params_are_the_schema_section():
    schema = yaml.safe_load((Path(__file__).resolve().parents[1] / "workflow" / "schemas"
                             / "config.schema.yaml").read_text())["properties"]["register"]["properties"]
    fields = {f.name: f.default for f in dataclasses.fields(RegisterParams)}
    assert list(fields) == list(schema)  # same keys, same order
    assert fields == {k: v["default"] for k, v in schema.items()}
    p = RegisterParams.from_dict({"method": "intensity", "crop": [1, 2, 30, 40]})
    assert (p.method, p.crop, p.datum) == ("intensity", [1, 2, 30, 40], 0)
    with pytest.raises(io.InputError, match="unknown key.*cropp"):
        RegisterParams.from_dict({"cropp": "auto"})
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.method = "none"


@pytest.mark.parametrize(("params", "n", "match"), [
    (RegisterParams(method="fiducal"), 3, "register.method 'fiducal'"),
    (RegisterParams(corner="top"), 3, "register.corner 'top'"),
    (RegisterParams(fallback="fiducial"), 3, "register.fallback"),
    (RegisterParams(intensity_reference="first"), 3, "register.intensity_reference"),
    (RegisterParams(), 0, "no slices"),
    (RegisterParams(datum=3), 3, "from 0 to 2"),
])
def test_check_register_params_names_the_bad_setting(params, n, match):
    with pytest.raises(io.InputError, match=match):
        check_register_params(params, n)


def test_check_register_params_accepts_every_allowed_value_and_the_last_datum():
    # every value the schema allows passes; the datum's range is exactly 0 .. n - 1 (one
    # past either end is refused: an off-by-one either way fails here)
    schema = yaml.safe_load((Path(__file__).resolve().parents[1] / "workflow" / "schemas"
                             / "config.schema.yaml").read_text())["properties"]["register"]["properties"]
    allowed = {k: schema[k]["enum"] for k in ("method", "corner", "fallback", "intensity_reference")}
    assert all(len(v) >= 2 for v in allowed.values()), allowed
    for key, values in allowed.items():
        for value in values:
            assert check_register_params(RegisterParams(**{key: value}), 1) is None, (key, value)
    assert check_register_params(RegisterParams(datum=2, corner="bottom-right", method="none"), 3) is None
    for datum in (-1, 3):
        with pytest.raises(io.InputError, match="from 0 to 2"):
            check_register_params(RegisterParams(datum=datum), 3)


# ----------------------------------------------------------------------------- steps: edge fits


def test_edge_lines_keep_away_from_corner_and_border():
    # a top edge seen on all 40 columns (10 coarse lines of 4), corner at x = 5: columns
    # past 5 + 2*4 + 4 = 17, eroded twice (20..37), the last 3 columns off (20..36)
    ok = _edge_lines(40, "top", np.ones(10, bool), (5.0, 5.0), 4, "top-left")
    assert np.array_equal(np.flatnonzero(ok), np.arange(20, 37))
    # the right edge of a bottom-right corner at y = 30: rows above 30 - 12 (0..17), eroded
    # twice (2..15), the first 3 rows off (3..15)
    ok = _edge_lines(40, "right", np.ones(10, bool), (5.0, 30.0), 4, "bottom-right")
    assert np.array_equal(np.flatnonzero(ok), np.arange(3, 16))
    # coarse lines that are not inliers are not used (with the two lines eroded next to them)
    inl = np.ones(10, bool)
    inl[7] = False  # columns 28..31
    ok = _edge_lines(40, "top", inl, (5.0, 5.0), 4, "top-left")
    assert np.array_equal(np.flatnonzero(ok), np.r_[20:26, 34:37])


def test_subpixel_edge_positions_are_exact_on_gaussian_peaks():
    # the gradient of a blurred step is a Gaussian: the log-parabola finds its centre exactly
    tt = np.arange(25)
    truth = 12.3 + 0.04 * tt
    x = np.arange(30.0)
    g = np.exp(-((x[None, :] - truth[:, None]) ** 2) / (2 * 1.5**2))
    pos, good = _subpixel_edge_positions(g, tt, np.rint(truth), 0, 5, "top")
    assert good.all() and np.allclose(pos, truth, atol=1e-9)
    # a strip that starts at lo = 100: positions come back in image coordinates
    pos, _ = _subpixel_edge_positions(g, tt, np.rint(truth) + 100, 100, 5, "top")
    assert np.allclose(pos, truth + 100, atol=1e-9)
    with pytest.raises(FiducialError, match="no contrast"):
        _subpixel_edge_positions(-g, tt, np.rint(truth), 0, 5, "left")


def test_edge_gradient_band_is_the_whole_strip_where_it_is_read():
    # the band (runs of lines, each on the rectangle its window needs plus the filters' radius)
    # and the cached-weight filter give the same bits as ndi.gaussian_filter on the whole strip
    rng = np.random.default_rng(7)
    for _ in range(30):
        a = (rng.random(tuple(rng.integers(2, 40, 2))) * 255).astype(np.float32)
        for sig, order in (((1.0, 1.0), (1, 0)), ((1.0, 1.0), (0, 1)), ((1.7, 0.6), (1, 1))):
            ref = ndi.gaussian_filter(a, sig, order=order, mode="nearest")
            assert _gaussian_filter(a, sig, order).tobytes() == ref.tobytes()
    img = (rng.random((300, 420, 3)) * 255).astype(np.uint8)
    for side, n_lines in (("top", 420), ("bottom", 420), ("left", 300), ("right", 300)):
        for slope, half in ((0.0, 7), (0.08, 7), (-0.05, 3), (0.2, 7)):
            lo, hi = 40, 110
            tt = np.flatnonzero(rng.random(n_lines) < 0.8)
            tt = tt[(tt > 2) & (tt < n_lines - 3)]
            centre = np.rint(35 + slope * (tt - n_lines / 2)).astype(int)
            whole = _edge_gradient(img, side, lo, hi, 1.0)
            band = _edge_gradient_band(img, side, lo, hi, 1.0, tt, centre, half)
            cols = np.clip(centre[:, None] + np.arange(-half, half + 1), 0, hi - lo - 1)
            assert band[(tt - tt[0])[:, None], cols].tobytes() == whole[tt[:, None], cols].tobytes()


def test_robust_edge_fit_ignores_chipped_lines():
    tt = np.arange(100.0)
    pos = 5.0 + 0.02 * tt
    pos[[10, 11, 12, 50, 80]] += 3.0  # a chip and dust on five lines
    aa, bb, inl = _robust_edge_fit(tt, pos, 5.5, 0.0, "top")
    assert abs(aa - 5.0) < 1e-9 and abs(bb - 0.02) < 1e-11
    assert np.array_equal(np.flatnonzero(~inl), [10, 11, 12, 50, 80])
    with pytest.raises(FiducialError, match="not straight"):
        _robust_edge_fit(tt[:15], pos[:15], 5.0, 0.02, "top")


def test_edge_line_residual_and_angle_variance():
    tt = np.arange(100.0)
    pos = 7.0 + np.where(np.arange(100) % 2, 0.1, -0.1)  # +-0.1 px about y = 7
    e = _edge_line("top", tt, pos, 7.0, 0.0, np.ones(100, bool), 120)
    assert (e.side, e.a, e.b, e.inliers, e.candidates) == ("top", 7.0, 0.0, 100, 120)
    assert abs(e.residual_px - 0.1) < 1e-12
    sxx = 100 * (100**2 - 1) / 12  # sum of (t - mean)^2 over 0..99
    assert math.isclose(e.angle_var_deg2, (180 / math.pi) ** 2 * 0.1**2 / sxx, rel_tol=1e-12)


def _fit(corner_xy, bh, bv, inl_h, inl_v, cand=(300, 300), res=(0.1, 0.1)):
    h = EdgeLine("top", 30.0, bh, res[0], inl_h, cand[0], 1e-4)
    v = EdgeLine("left", 40.0, bv, res[1], inl_v, cand[1], 1e-4)
    return FiducialFit("top-left", corner_xy, h, v, (240, 320))


def test_corner_fit_score_known_answer():
    # (200 + 150) of 500 candidates, length 350 / 560 (counted fully from 280), residual 0.1
    fit = _fit((40.0, 30.0), 0.0, 0.0, 200, 150, cand=(250, 250))
    assert math.isclose(corner_fit_score(fit), 0.7 * 1.0 / 0.15, rel_tol=1e-12)
    short = _fit((40.0, 30.0), 0.0, 0.0, 100, 40, cand=(250, 250))  # 140 / 560: half of full length
    assert math.isclose(corner_fit_score(short), (140 / 500) * 0.5 / 0.15, rel_tol=1e-12)


def test_corner_consistency_known_answer():
    datum = _fit((40.0, 30.0), 0.0, 0.0, 200, 150)
    moved = _fit((43.0, 34.0), math.tan(math.radians(1.0)), -math.tan(math.radians(0.5)), 100, 150)
    spread, angle, length = corner_consistency({0: datum, 3: moved}, datum)
    assert math.isclose(spread, 5.0) and math.isclose(angle, 1.0) and math.isclose(length, 0.5)


def test_sample_indices():
    assert sample_indices(10, 3, 4) == [0, 3, 6, 9]
    assert sample_indices(10, 4, 4) == [0, 3, 4, 6, 9]
    assert sample_indices(3, 0, 7) == [0, 1, 2]


def test_fiducial_problems_one_phrase_per_limit():
    ok = dict(n_failed=0, n_sampled=7, spread_px=10.0, spread_limit_px=60.0, angle_deg=1.0, max_angle_deg=3.0,
              length_ratio=0.9, block_share=0.8)
    assert fiducial_problems(**ok) == []
    bad = fiducial_problems(n_failed=2, n_sampled=7, spread_px=75.0, spread_limit_px=60.0, angle_deg=6.5,
                            max_angle_deg=3.0, length_ratio=0.5, block_share=0.3)
    assert bad == ["edges not found on 2 of 7 sampled slices",
                   "the corner moves 75 px across the sample (limit 60 px)",
                   "the edge angles differ by 6.5 deg (limit 6)",
                   "an edge is only 50 % as long as on the datum (limit 65 %)",
                   "the crop would keep 30 % of the block (limit 50 %)"]


# ----------------------------------------------------------------------------- steps: intensity chain


def test_runs_from_datum_and_keyframes():
    active = [0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12, 13]  # slice 4 dropped
    assert runs_from_datum(active, 6) == [(1, [7, 8, 9, 10, 11, 12, 13]), (-1, [5, 3, 2, 1, 0])]
    # the 5th slice each way from the datum: 11 up, 0 down (the dropped slice is not counted)
    assert keyframes(active, 6) == [0, 11]
    assert keyframes(list(range(12)), 0) == [5, 10]
    assert keyframes(list(range(12)), 0, every=4) == [4, 8]
    assert keyframes([0, 1, 2], 1) == []


def test_spread_drift_correction_known_answer():
    # the chain drifted 2 px in x by its 4th slice: 1/4, 2/4, 3/4 and all of it is taken off
    c = (10.0, 10.0)
    chain = [Rigid(0.0, float(k), 0.0, c) for k in (1, 2, 3, 4)]
    out = spread_drift_correction(chain, Rigid(0.0, 6.0, 1.0, c))
    assert [(g.dx_px, g.dy_px) for g in out] == [(1.5, 0.25), (3.0, 0.5), (4.5, 0.75), (6.0, 1.0)]
    # a rotation error is spread in the same fractions, about the centre
    out = spread_drift_correction([Rigid.identity(c), Rigid.identity(c)], Rigid(1.0, 0.0, 0.0, c))
    assert [g.angle_deg for g in out] == [0.5, 1.0]
    assert np.allclose(out[1].apply([c]), [c], atol=1e-12)


# ----------------------------------------------------------------------------- steps: corrections, crop


def test_apply_corrections_known_answer():
    c = (100.0, 50.0)
    auto = {0: Rigid(0.0, 1.0, 2.0, c), 1: Rigid(0.0, -1.0, 0.5, c), 3: Rigid(90.0, 0.0, 0.0, c)}
    corr = {"b": Correction(3.0, -0.5), "c": Correction(drop=True), "d": Correction(angle_deg=-90.0),
            "a": Correction()}
    final, manual = apply_corrections(auto, corr, ["a", "b", "c", "d"], [0, 1, 3], c)
    assert manual == {1, 3} and list(final) == [0, 1, 3]
    assert final[0] is auto[0]  # an all-zero row leaves the transform alone
    assert (final[1].angle_deg, final[1].dx_px, final[1].dy_px) == (0.0, 2.0, 0.0)
    # a quarter turn undone about the same centre: the identity
    assert abs(final[3].angle_deg) < 1e-12 and np.allclose(final[3].apply([[0.0, 0.0], [7.0, 3.0]]),
                                                           [[0.0, 0.0], [7.0, 3.0]], atol=1e-9)


def test_shrink_crop_to_photos_known_answer():
    shape = (100, 200)
    c = ((200 - 1) / 2, (100 - 1) / 2)
    # slice b's photo sits 4 px right of the datum's: the box's left edge reads 3 px left of it
    named = {"a": Rigid.identity(c), "b": Rigid(0.0, 4.0, 0.0, c)}
    assert shrink_crop_to_photos((1, 5, 150, 80), named, shape) == (4, 8, 147, 77)
    assert shrink_crop_to_photos((10, 5, 150, 80), named, shape) == (10, 5, 150, 80)  # inside: kept
    # 40 px off: 16 steps shrink the box to [17, 21, 134, 64), which still reads 23 px outside
    with pytest.raises(io.InputError, match=r"\[17, 21, 134, 64\] leaves the photo of slice b by 23\.0 px"):
        shrink_crop_to_photos((1, 5, 150, 80), {"b": Rigid(0.0, 40.0, 0.0, c)}, shape)
    with pytest.raises(io.InputError, match="slice b by 3.0 px"):
        shrink_crop_to_photos((1, 5, 150, 80), named, shape, max_steps=0)


def test_stack_continuity_names_copies_and_the_slice_off_course():
    names = [f"s{i}" for i in range(7)]
    tex = ndi.gaussian_filter(np.random.default_rng(5).standard_normal((40, 48)), 2).astype(np.float32)
    smalls = [tex.copy() for _ in range(7)]
    smalls[3] = np.roll(tex, 2, axis=1)  # slice 3 lies 2 coarse px = 8 px (x4) off the others
    digests = ["a", "b", "a", "c", "b", "d", "e"]
    dups, dev, corr = stack_continuity(names, list(range(7)), zip(digests, smalls, strict=True))
    assert dups == [("s2", "s0"), ("s4", "s1")]
    assert np.allclose(dev, [0, 0, 0, 8, 0, 0, 0], atol=1e-3)
    # slice 3 correlates less with both neighbours (the texture moved by its 2 px blur scale)
    assert np.isnan(corr[0]) and np.allclose(corr[[1, 2, 5, 6]], 1, atol=1e-5)
    assert corr[3] == pytest.approx(corr[4]) and 0.2 < corr[3] < 0.8
    # no average-downs (slices too small): no deviations, all zero, no correlation
    dups, dev, corr = stack_continuity(names[:3], [0, 1, 2], [("x", None), ("y", None), ("x", None)])
    assert dups == [("s2", "s0")] and np.array_equal(dev, np.zeros(3)) and np.isnan(corr).all()
    # the digests only propose copies where a pixel comparison is given: a CRC-32 collision
    # of different photos names no copy, and a later copy of the second one is still found
    pixels = {0: 1, 1: 2, 2: 2}
    dups, _, _ = stack_continuity(names[:3], [0, 1, 2], [("x", None)] * 3,
                                  same=lambda i, j: pixels[i] == pixels[j])
    assert dups == [("s2", "s1")]


def test_continuity_breaks_name_the_outlier_and_the_far_side_of_a_break():
    active = list(range(8))
    r = [np.nan, 0.95, 0.96, 0.1, 0.05, 0.94, 0.95, 0.93]  # slice 3 unlike both of its neighbours
    typical, outliers, breaks = continuity_breaks(active, r, datum=0)
    assert typical == pytest.approx(0.94) and outliers == [3] and breaks == []
    r = [np.nan, 0.0, 0.97, 0.96, 0.95]  # the jump 0 -> 1: slices 1-4 turned against the datum
    assert continuity_breaks(active[:5], r, datum=0)[1:] == ([], [(1, [1, 2, 3, 4])])
    assert continuity_breaks(active[:5], r, datum=4)[1:] == ([], [(1, [0])])  # seen from the datum
    r = [np.nan, 0.95, 0.05, 0.96, 0.04, 0.95, 0.96]  # slices 2 and 3 turned alike: two breaks
    assert continuity_breaks(active[:7], r, datum=0)[1:] == ([], [(2, [2, 3]), (4, [4, 5, 6])])
    r = [np.nan, 0.9, 0.7, 0.85, 0.8]  # the fossil changes: no break
    assert continuity_breaks(active[:5], r, datum=0)[1:] == ([], [])


def test_fit_outside_its_search_range_is_an_error_naming_the_slices():
    shape, c = (160, 200, 3), (99.5, 79.5)
    assert outside_search_range(Rigid(3.2, 5, -4, c), 3.0, shape) == ""  # within one search step (0.25)
    assert outside_search_range(Rigid(-20.4, 5, -4, c), 3.0, shape) == "angle -20.4 deg (search ±3)"
    assert "shift (120, 0) px (search ±100, ±80)" in outside_search_range(Rigid(0, 120, 0, c), 3.0, shape)
    plan = {"searched": [[1, 0, 20.1, 1.0, 2.0, *c], [2, 1, 0.1, 0.0, 0.0, *c], [3, 2, -19.0, 0.0, 0.0, *c]]}
    out = _fits_out_of_range(plan, 3.0, shape, manual={3})  # slice 3 corrected by hand: the user's
    assert out == [(1, 0, "angle 20.1 deg (search ±3)")]
    rows = [{"slice": i, "name": f"s{i + 1:02d}"} for i in range(4)]
    chk = _search_range_check(rows, out, {})
    assert chk.level == "error" and chk.value == 1 and "s02 against s01: angle 20.1 deg" in chk.message


def test_stack_turned_90_deg_after_the_datum_is_a_continuity_error(tmp_path):
    """Issue #29 case 7 (there 12 slices): slices 2-8 of an 8-slice 200 x 160 stack turned
    90 deg against slice 1. The intensity search (±3 deg) cannot find the turn; the registered 1 -> 2 pair
    does not correlate, and the continuity check names the break and the slices beyond it."""
    h, w = 160, 200
    rng = np.random.default_rng(1)
    field = ndi.gaussian_filter(rng.standard_normal((400, 400)), 4)
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(8):
        f = (field if i == 0 else np.rot90(field))[200 - h // 2: 200 + h // 2, 200 - w // 2: 200 + w // 2]
        img = np.clip(128 + 30 * f / field.std() + rng.normal(0, 2, f.shape), 0, 255).astype(np.uint8)
        io.write_image(d / f"s{i + 1:02d}.png", img)
    out = run_stack(tmp_path, io.discover_slices(d, order="ascending", allow_gaps=False), method="intensity", qc_strict=False)
    qc = {c["name"]: c for c in json.loads((out / "crop.json").read_text())["qc"]}
    assert qc["continuity"]["level"] == "error" and qc["continuity"]["value"] > 0.9
    assert "s01 -> s02" in qc["continuity"]["message"] and "s02-s08 (7 slices)" in qc["continuity"]["message"]
    with pytest.raises(QCError, match="s01 -> s02"):  # strict: the registration stops
        run_stack(tmp_path, io.discover_slices(d, order="ascending", allow_gaps=False), name="strict", method="intensity")


def test_stack_turned_beyond_the_search_is_a_search_range_error(tmp_path):
    """Slices 2-6 turned 6 deg against slice 1, searched over ±3 deg: the pair fit s02 -> s01
    and the keyframe s06 -> datum end outside their search and are named (the refinement
    happens to reach the turn here: the neighbours match, so only the range says it)."""
    h, w = 160, 200
    rng = np.random.default_rng(1)
    field = ndi.gaussian_filter(rng.standard_normal((400, 400)), 4)
    turned = ndi.rotate(field, 6.0, reshape=False, order=1)
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(6):
        f = (field if i == 0 else turned)[200 - h // 2: 200 + h // 2, 200 - w // 2: 200 + w // 2]
        io.write_image(d / f"s{i + 1:02d}.png", np.clip(128 + 30 * f / field.std(), 0, 255).astype(np.uint8))
    out = run_stack(tmp_path, io.discover_slices(d, order="ascending", allow_gaps=False), method="intensity", qc_strict=False)
    qc = {c["name"]: c for c in json.loads((out / "crop.json").read_text())["qc"]}
    assert qc["search_range"]["level"] == "error" and qc["search_range"]["value"] == 2
    assert "s02 against s01: angle 6.0 deg (search ±3)" in qc["search_range"]["message"]
    assert "s06 against s01" in qc["search_range"]["message"] and qc["continuity"]["level"] == "ok"
