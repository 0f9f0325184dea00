"""Known-answer tests of grindstack.volume: grey, inversion, averaging, spacing, dropped
slices, threshold, dissections."""

from __future__ import annotations

import json
from pathlib import Path

import nrrd
import numpy as np
import pytest
import tifffile

from grindstack.imaging import average_down, flatten_background, invert, to_grey
from grindstack.io import InputError, read_image, read_volume_nrrd, read_volume_tiff, write_image
from grindstack.volume import build_volume, choose_threshold, fill_positions


def _rgb(h=6, w=8, values=(200, 100, 50), dtype=np.uint8):
    a = np.zeros((h, w, 3), dtype)
    a[:] = values
    return a


def test_to_grey_channels_exact():
    rgb = _rgb()
    assert (to_grey(rgb, "red") == 200).all()
    assert (to_grey(rgb, "green") == 100).all()
    assert (to_grey(rgb, "blue") == 50).all()
    lum = 0.2126 * 200 + 0.7152 * 100 + 0.0722 * 50
    assert (to_grey(rgb, "luminance") == round(lum)).all()
    # weights normalised to sum 1: [2, 1, 1] -> (2*200 + 100 + 50) / 4 = 137.5 -> 138
    g = to_grey(rgb, [2, 1, 1])
    assert g.dtype == np.uint8 and (g == 138).all()
    # 16-bit keeps its range
    rgb16 = _rgb(values=(60000, 1000, 3), dtype=np.uint16)
    g16 = to_grey(rgb16, [1, 0, 0])
    assert g16.dtype == np.uint16 and (g16 == 60000).all()
    assert (to_grey(rgb16, "luminance") == round(0.2126 * 60000 + 0.7152 * 1000 + 0.0722 * 3)).all()
    # grey input passes through
    grey = np.arange(12, dtype=np.uint16).reshape(3, 4, 1)
    assert (to_grey(grey, "red") == grey[:, :, 0]).all()
    with pytest.raises(InputError):
        to_grey(rgb, "purple")
    with pytest.raises(InputError):
        to_grey(rgb, [1, 2])


def test_invert():
    assert (invert(np.array([0, 10, 255], np.uint8)) == [255, 245, 0]).all()
    assert (invert(np.array([0, 65535], np.uint16)) == [65535, 0]).all()


def test_average_down_exact_and_partial_blocks_dropped():
    a = np.arange(5 * 7, dtype=np.uint8).reshape(5, 7)
    r = average_down(a, 2)
    assert r.shape == (2, 3)
    # block (0,0): rows 0-1, cols 0-1: 0, 1, 7, 8 -> 4
    assert r[0, 0] == 4.0
    assert r[1, 2] == np.mean([18, 19, 25, 26])
    v = np.arange(4 * 4 * 4, dtype=np.uint16).reshape(4, 4, 4)
    r3 = average_down(v, 2, 1, 4)
    assert r3.shape == (2, 4, 1)
    assert r3[0, 0, 0] == np.mean(v[0:2, 0, 0:4])
    assert (average_down(v, 1) == v).all()


def test_flatten_background_removes_ramp():
    y, x = np.mgrid[0:64, 0:64]
    ramp = (60 + x).astype(np.uint8)  # uneven lighting / halo gradient
    ramp[30:34, 30:34] += 80  # a small bright fossil fragment
    flat = flatten_background(ramp, 20)
    assert flat.dtype == np.uint8
    bg = np.ones_like(ramp, bool)
    bg[26:38, 26:38] = False
    # the background gradient (63 grey levels wide) is mostly gone in the interior
    inner = flat[10:54, 10:54][bg[10:54, 10:54]]
    assert np.ptp(inner.astype(int)) < 20
    assert flat[31, 31] > np.median(inner) + 60
    assert (flatten_background(ramp, 0) == ramp).all()


def test_fill_positions():
    assert fill_positions(5, [1, 4]) == [(0, 0, 0), (1, 0, 1), (2, 1, 1), (3, 2, 2), (4, 2, None)]
    assert fill_positions(3, [0]) == [(0, None, 0), (1, 0, 0), (2, 1, 1)]


def _write_stack(folder: Path, slices: list[np.ndarray]) -> list[Path]:
    paths = []
    for i, s in enumerate(slices):
        p = folder / f"slice_{i:04d}.png"
        write_image(p, s)
        paths.append(p)
    return paths


def _outs(tmp_path: Path, stem="whole"):
    d = tmp_path / "volume"
    return d / f"{stem}.tif", d / f"{stem}.nrrd", d / f"{stem}.json"


def test_build_volume_spacing_dtype_and_values(tmp_path):
    # slice i has red = 10 * i + column (so x averaging and inversion are checkable)
    h, w, n = 6, 8, 6
    slices = []
    for i in range(n):
        s = np.zeros((h, w, 3), np.uint8)
        s[:, :, 0] = 10 * i + np.arange(w)[None, :]
        s[:, :, 1] = 255
        slices.append(s)
    paths = _write_stack(tmp_path / "slices", slices)
    tif, nrd, js = _outs(tmp_path)
    build_volume(paths, tif, nrd, js, pixel_size_um=12.5, slice_spacing_um=40.0, channel="red", invert=True,
                 xy_factor=2, z_factor=3)
    vol, spacing = read_volume_tiff(tif)
    assert vol.shape == (2, 3, 4) and vol.dtype == np.uint8
    assert spacing == (120.0, 25.0, 25.0)
    # z block 0 = slices 0..2 (mean 10), x block 0 = columns 0, 1 (mean 0.5) -> 255 - 10.5 -> 244 (rint 244.5->244)
    expected = np.rint(255 - (10 * np.array([1, 4])[:, None] + np.array([0.5, 2.5, 4.5, 6.5])[None, :]))
    assert (vol[:, 0, :] == expected).all()
    # TIFF tags as Fiji reads them
    with tifffile.TiffFile(tif) as tf:
        meta = tf.imagej_metadata
        xres = tf.pages[0].tags["XResolution"].value
        yres = tf.pages[0].tags["YResolution"].value
    assert meta["spacing"] == pytest.approx(120.0) and meta["unit"] == "micron"
    assert xres[1] / xres[0] == pytest.approx(25.0) and yres[1] / yres[0] == pytest.approx(25.0)
    # NRRD: space directions in mm, axes x, y, z
    data, header = nrrd.read(str(nrd))
    assert data.shape == (4, 3, 2)
    assert np.allclose(np.diag(header["space directions"]), [0.025, 0.025, 0.120])
    v2, sp2 = read_volume_nrrd(nrd)
    assert (v2 == vol).all() and np.allclose(sp2, (120, 25, 25))
    info = json.loads(js.read_text())
    assert info["shape_zyx"] == [2, 3, 4] and info["spacing_um_zyx"] == [120.0, 25.0, 25.0]
    assert info["dtype"] == "uint8" and info["grey_range"] == [int(vol.min()), int(vol.max())]
    assert info["n_masks"] == 0 and info["masked_pixels"] == {"erase": 0, "brighten": 0}
    assert info["dissection"] is None


def test_build_volume_16bit_grey_no_invert(tmp_path):
    slices = [np.full((4, 4), 1000 * (i + 1), np.uint16) for i in range(4)]
    paths = _write_stack(tmp_path / "s", slices)
    tif, nrd, js = _outs(tmp_path)
    build_volume(paths, tif, nrd, js, pixel_size_um=5, slice_spacing_um=5, invert=False, z_factor=2)
    vol, _ = read_volume_tiff(tif)
    assert vol.dtype == np.uint16 and vol.shape == (2, 4, 4)
    assert (vol[0] == 1500).all() and (vol[1] == 3500).all()


def test_dropped_slices_filled_by_neighbours(tmp_path):
    # full stack of 6 positions; registration dropped positions 2 and 5
    kept_values = [10, 20, 40, 60]  # positions 0, 1, 3, 4
    slices = [_rgb(4, 4, (v, 0, 0)) for v in kept_values]
    paths = _write_stack(tmp_path / "s", slices)
    tif, nrd, js = _outs(tmp_path)
    build_volume(paths, tif, nrd, js, pixel_size_um=10, slice_spacing_um=30, invert=False,
                 dropped_positions=[2, 5])
    vol, spacing = read_volume_tiff(tif)
    assert vol.shape[0] == 6 and spacing[0] == 30
    assert vol[:, 0, 0].tolist() == [10, 20, 30, 40, 60, 60]


def _bimodal_volume(tmp_path: Path) -> Path:
    from grindstack.io import write_volume_tiff

    rng = np.random.default_rng(1)
    vol = rng.normal(50, 8, (10, 40, 40))
    vol[:, 10:30, 10:30] = rng.normal(180, 8, (10, 20, 20))
    vol = np.clip(np.rint(vol), 0, 255).astype(np.uint8)
    p = tmp_path / "vol.tif"
    write_volume_tiff(p, vol, (40, 20, 20))
    return p


def test_threshold_otsu_bimodal_and_plots(tmp_path):
    p = _bimodal_volume(tmp_path)
    out = tmp_path / "threshold"
    t = choose_threshold(p, out / "threshold.json", out / "histogram.png", out / "contact_sheet.png",
                         method="otsu", contact_sheet_slices=6)
    assert 66 < t < 164  # in the gap between the two modes (50 +- 8, 180 +- 8)
    info = json.loads((out / "threshold.json").read_text())
    assert info["threshold"] == t and info["method"] == "otsu"
    assert info["fraction_above"] == pytest.approx(0.25, abs=0.005)
    for name, min_w in (("histogram.png", 400), ("contact_sheet.png", 300)):
        img = read_image(out / name)
        assert img.shape[1] >= min_w and img.shape[0] >= 200
        assert img.std() > 5  # not blank
    for method in ("yen", "li", "triangle"):
        t2 = choose_threshold(p, out / f"{method}.json", out / "h2.png", out / "c2.png", method=method,
                              contact_sheet_slices=2)
        assert 60 < t2 < 175
    t3 = choose_threshold(p, out / "v.json", out / "h3.png", out / "c3.png", value=120)
    assert t3 == 120 and json.loads((out / "v.json").read_text())["method"] == "value"


def test_threshold_outside_range_is_input_error(tmp_path):
    p = _bimodal_volume(tmp_path)
    vol, _ = read_volume_tiff(p)
    with pytest.raises(InputError, match=rf"\[{vol.min()}, {vol.max()}\]"):
        choose_threshold(p, tmp_path / "t.json", tmp_path / "h.png", tmp_path / "c.png", value=int(vol.max()) + 5)
    assert not (tmp_path / "t.json").exists()


def _fossil_stack(tmp_path: Path, n=5, h=20, w=24):
    # dark fossil (red 20) on light matrix (red 220): after inversion fossil 235, matrix 35
    slices = []
    for _ in range(n):
        s = _rgb(h, w, (220, 200, 180))
        s[5:15, 6:18] = (20, 30, 40)
        slices.append(s)
    return _write_stack(tmp_path / "slices", slices)


def test_dissection_roi_keep_remove_and_slices(tmp_path):
    paths = _fossil_stack(tmp_path)
    tif, nrd, js = _outs(tmp_path)
    build_volume(paths, tif, nrd, js, pixel_size_um=10, slice_spacing_um=10)
    whole, sp_whole = read_volume_tiff(tif)
    assert whole[0, 0, 0] == 35 and whole[0, 10, 10] == 235

    keep = {"name": "head", "mask_dir": None, "slices": [1, 3], "roi": [4, 2, 12, 18], "roi_mode": "keep"}
    tif2, nrd2, js2 = _outs(tmp_path, "head")
    build_volume(paths, tif2, nrd2, js2, pixel_size_um=10, slice_spacing_um=10, dissection=keep)
    v, sp = read_volume_tiff(tif2)
    assert v.shape == whole.shape and sp == sp_whole
    expected = np.zeros_like(whole)
    expected[1:4, 2:18, 4:12] = whole[1:4, 2:18, 4:12]
    assert (v == expected).all()
    assert json.loads(js2.read_text())["dissection"]["slices"] == [1, 3]

    remove = dict(keep, name="tail", slices=None, roi_mode="remove")
    build_volume(paths, tif2, nrd2, js2, pixel_size_um=10, slice_spacing_um=10, dissection=remove)
    v, _ = read_volume_tiff(tif2)
    expected = whole.copy()
    expected[:, 2:18, 4:12] = 0
    assert (v == expected).all()


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"roi": [0, 0, 25, 10]}, r"'bad'.*\[0, 0, 25, 10\].*24x20"),
        ({"roi": [30, 30, 40, 40]}, r"'bad'.*24x20"),
        ({"slices": [2, 5]}, r"'bad'.*\[2, 5\].*5 slices"),
        ({"slices": [-1, 2]}, r"'bad'"),
    ],
)
def test_dissection_outside_volume_errors(tmp_path, bad, match):
    paths = _fossil_stack(tmp_path)
    tif, nrd, js = _outs(tmp_path)
    d = {"name": "bad", "mask_dir": None, "slices": None, "roi": None, "roi_mode": "keep", **bad}
    with pytest.raises(InputError, match=match):
        build_volume(paths, tif, nrd, js, pixel_size_um=10, slice_spacing_um=10, dissection=d)
    assert not tif.exists()


def test_cthead_16bit_volume_and_threshold(tmp_path, shared_data):
    """Real 16-bit CT slices (grey, bone bright: no inversion): calibrated volume, Otsu
    threshold between soft tissue/air and bone."""
    cthead = shared_data / "cthead"
    if not cthead.is_dir():
        pytest.skip(f"real data not available: {cthead}")
    from grindstack.io import discover_slices

    paths = [s.path for s in discover_slices(cthead)][::8]
    assert len(paths) == 15  # 113 slices, every 8th
    tif, nrd, js = _outs(tmp_path)
    build_volume(paths, tif, nrd, js, pixel_size_um=1000, slice_spacing_um=2000 * 8, invert=False, xy_factor=2)
    vol, spacing = read_volume_tiff(tif)
    assert vol.dtype == np.uint16 and vol.shape == (15, 128, 128) and spacing == (16000, 2000, 2000)
    src = read_image(paths[3])[:, :, 0].astype(float)
    assert np.abs(vol[3].astype(float) - average_down(src, 2)).max() <= 0.5
    t = choose_threshold(tif, tmp_path / "t.json", tmp_path / "h.png", tmp_path / "c.png")
    assert 200 < t < 1500
