"""Known-answer tests of grindstack.volume: grey, inversion, averaging, spacing, dropped
slices, threshold, dissections."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import nrrd
import numpy as np
import pytest
import tifffile
import yaml

from grindstack.geometry import Rigid
from grindstack.imaging import (
    average_down,
    bilinear_fractions,
    compensation_weight,
    equalise_bilinear_noise,
    flatten_background,
    invert,
    to_grey,
)
from grindstack.io import (
    InputError,
    discover_slices,
    fill_positions,
    read_image,
    read_volume_tiff,
    write_image,
    write_volume_tiff,
)
from grindstack.io.volumes import read_volume_nrrd
from grindstack.params import ThresholdParams, VolumeParams, check_dissection
from grindstack.params.dissection import dissection_roi_px, dissection_slice_range
from grindstack.volume import choose_threshold, resampling_maps
from grindstack.volume.build import build_volume
from grindstack.volume.figures import contact_sheet_grid, contact_sheet_zs, display_range, slice_label
from grindstack.volume.slices import (
    average_z_blocks,
    check_stack,
    cut_to_roi,
    fill_stack,
    grey_slice,
    masks_of_kept_slices,
    retouch_slice,
    settle_modality,
    voxel_size_um,
)
from grindstack.volume.threshold import grey_range, pick_threshold, threshold_record

#: photographs inverted (fossil bright), no background flattening: settings whose known answers are
#: easy to work out by hand (the schema's defaults would flatten colour photographs)
UNFLATTENED = VolumeParams(invert=True, flatten_sigma_px=0)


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
    build_volume(paths, tif, nrd, js, VolumeParams(channel="red", invert=True, xy_factor=2, z_factor=3,
                                                   flatten_sigma_px=0), pixel_size_um=12.5, slice_spacing_um=40.0)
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
    build_volume(paths, tif, nrd, js, VolumeParams(invert=False, z_factor=2, flatten_sigma_px=0), pixel_size_um=5,
                 slice_spacing_um=5)
    vol, _ = read_volume_tiff(tif)
    assert vol.dtype == np.uint16 and vol.shape == (2, 4, 4)
    assert (vol[0] == 1500).all() and (vol[1] == 3500).all()


def test_dropped_slices_filled_by_neighbours(tmp_path):
    # full stack of 6 positions; registration dropped positions 2 and 5
    kept_values = [10, 20, 40, 60]  # positions 0, 1, 3, 4
    slices = [_rgb(4, 4, (v, 0, 0)) for v in kept_values]
    paths = _write_stack(tmp_path / "s", slices)
    tif, nrd, js = _outs(tmp_path)
    build_volume(paths, tif, nrd, js, VolumeParams(invert=False, flatten_sigma_px=0), pixel_size_um=10,
                 slice_spacing_um=30, dropped_positions=[2, 5])
    vol, spacing = read_volume_tiff(tif)
    assert vol.shape[0] == 6 and spacing[0] == 30
    assert vol[:, 0, 0].tolist() == [10, 20, 30, 40, 60, 60]


def _bimodal_volume(tmp_path: Path) -> Path:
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
                         ThresholdParams(method="otsu", contact_sheet_slices=6))
    assert 66 < t < 164  # in the gap between the two modes (50 +- 8, 180 +- 8)
    info = json.loads((out / "threshold.json").read_text())
    assert info["threshold"] == t and info["method"] == "otsu"
    assert info["fraction_above"] == pytest.approx(0.25, abs=0.005)
    for name, min_w in (("histogram.png", 400), ("contact_sheet.png", 300)):
        img = read_image(out / name)
        assert img.shape[1] >= min_w and img.shape[0] >= 200
        assert img.std() > 5  # not blank
    for method in ("yen", "li", "triangle"):
        t2 = choose_threshold(p, out / f"{method}.json", out / "h2.png", out / "c2.png",
                              ThresholdParams(method=method, contact_sheet_slices=2))
        assert 60 < t2 < 175
    t3 = choose_threshold(p, out / "v.json", out / "h3.png", out / "c3.png", ThresholdParams(value=120))
    assert t3 == 120 and json.loads((out / "v.json").read_text())["method"] == "value"


def test_threshold_outside_range_is_input_error(tmp_path):
    p = _bimodal_volume(tmp_path)
    vol, _ = read_volume_tiff(p)
    with pytest.raises(InputError, match=rf"\[{vol.min()}, {vol.max()}\]"):
        choose_threshold(p, tmp_path / "t.json", tmp_path / "h.png", tmp_path / "c.png",
                         ThresholdParams(value=int(vol.max()) + 5))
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
    build_volume(paths, tif, nrd, js, UNFLATTENED, pixel_size_um=10, slice_spacing_um=10)
    whole, sp_whole = read_volume_tiff(tif)
    assert whole[0, 0, 0] == 35 and whole[0, 10, 10] == 235

    keep = {"name": "head", "mask_dir": None, "slices": [1, 3], "roi": [4, 2, 12, 18], "roi_mode": "keep"}
    tif2, nrd2, js2 = _outs(tmp_path, "head")
    build_volume(paths, tif2, nrd2, js2, UNFLATTENED, pixel_size_um=10, slice_spacing_um=10, dissection=keep)
    v, sp = read_volume_tiff(tif2)
    assert v.shape == whole.shape and sp == sp_whole
    expected = np.zeros_like(whole)
    expected[1:4, 2:18, 4:12] = whole[1:4, 2:18, 4:12]
    assert (v == expected).all()
    assert json.loads(js2.read_text())["dissection"]["slices"] == [1, 3]

    remove = dict(keep, name="tail", slices=None, roi_mode="remove")
    build_volume(paths, tif2, nrd2, js2, UNFLATTENED, pixel_size_um=10, slice_spacing_um=10, dissection=remove)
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
        build_volume(paths, tif, nrd, js, UNFLATTENED, pixel_size_um=10, slice_spacing_um=10, dissection=d)
    assert not tif.exists()


def test_cthead_16bit_volume_and_threshold(tmp_path, shared_data):
    """Real 16-bit CT slices (grey, bone bright: no inversion): calibrated volume, Otsu
    threshold between soft tissue/air and bone."""
    cthead = shared_data / "cthead"
    if not cthead.is_dir():
        pytest.skip(f"real data not available: {cthead}")
    paths = [s.path for s in discover_slices(cthead, order="ascending", allow_gaps=False)][::8]
    assert len(paths) == 15  # 113 slices, every 8th
    tif, nrd, js = _outs(tmp_path)
    build_volume(paths, tif, nrd, js, VolumeParams(invert=False, xy_factor=2, flatten_sigma_px=0), pixel_size_um=1000,
                 slice_spacing_um=2000 * 8)
    vol, spacing = read_volume_tiff(tif)
    assert vol.dtype == np.uint16 and vol.shape == (15, 128, 128) and spacing == (16000, 2000, 2000)
    src = read_image(paths[3])[:, :, 0].astype(float)
    assert np.abs(vol[3].astype(float) - average_down(src, 2)).max() <= 0.5
    t = choose_threshold(tif, tmp_path / "t.json", tmp_path / "h.png", tmp_path / "c.png")
    assert 200 < t < 1500


# ----------------------------------------------------------------------------- parameters

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("cls", [VolumeParams, ThresholdParams])
def test_params_are_the_schema_section(cls):
    """The schema is the one source of the defaults: same keys, same order, same defaults; the
    shipped config builds; an unknown key is an error; the parameters are frozen."""
    schema = yaml.safe_load((REPO / "workflow" / "schemas" / "config.schema.yaml").read_text())
    props = schema["properties"][cls.section]["properties"]
    assert [f.name for f in dataclasses.fields(cls)] == list(props)
    assert cls().as_dict() == {k: v["default"] for k, v in props.items()}
    shipped = yaml.safe_load((REPO / "config" / "config.yaml").read_text())[cls.section]
    assert cls.from_dict(shipped).as_dict() == shipped
    with pytest.raises(InputError, match="unknown key.*chanel"):
        cls.from_dict({"chanel": "red"})
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(cls(), dataclasses.fields(cls)[0].name, 1)


def test_volume_params_from_the_config_dict():
    p = VolumeParams.from_dict({"channel": [1, 2, 0.5], "invert": False, "xy_factor": 2, "z_factor": 3,
                                "flatten_sigma_px": 6})
    assert (p.channel, p.invert, p.xy_factor, p.z_factor, p.flatten_sigma_px) == ([1, 2, 0.5], False, 2, 3, 6)
    assert ThresholdParams.from_dict({"value": 120}).value == 120


# ----------------------------------------------------------------------------- named steps


def test_dissection_slice_range_and_roi():
    assert dissection_slice_range("d", None, 5) is None
    assert dissection_slice_range("d", ("1", 3.0), 5) == [1, 3]
    assert dissection_slice_range("d", [4, 4], 5) == [4, 4]
    for bad in ([3, 1], [0, 5], [-1, 2]):
        with pytest.raises(InputError, match="'d'.*outside the stack, which has 5 slices"):
            dissection_slice_range("d", bad, 5)
    with pytest.raises(InputError, match="slices must be"):
        dissection_slice_range("d", [1], 5)
    assert dissection_roi_px("d", None, (20, 24)) is None
    assert dissection_roi_px("d", [0, 0, 24, 20], (20, 24)) == [0, 0, 24, 20]
    for bad in ([0, 0, 25, 20], [5, 0, 5, 10], [0, 0, 10, 21]):
        with pytest.raises(InputError, match="24x20 px"):
            dissection_roi_px("d", bad, (20, 24))
    with pytest.raises(InputError, match="roi must be"):
        dissection_roi_px("d", "all", (20, 24))
    assert check_dissection({"name": "head", "slices": [1, 2]}, 4, (20, 24)) == {
        "name": "head", "mask_dir": None, "interpolate": False, "slices": [1, 2], "roi": None, "roi_mode": "keep"}
    with pytest.raises(InputError, match="roi_mode must be 'keep' or 'remove', not 'cut'"):
        check_dissection({"name": "head", "roi_mode": "cut"}, 4, (20, 24))


def test_cut_to_roi_keeps_or_clears_the_box():
    grey = np.arange(1, 13, dtype=np.uint8).reshape(3, 4)
    assert cut_to_roi(grey, None, "keep") is grey
    kept = cut_to_roi(grey, [1, 0, 3, 2], "keep")
    assert kept.tolist() == [[0, 2, 3, 0], [0, 6, 7, 0], [0, 0, 0, 0]]
    removed = cut_to_roi(grey, [1, 0, 3, 2], "remove")
    assert removed.tolist() == [[1, 0, 0, 4], [5, 0, 0, 8], [9, 10, 11, 12]]
    assert grey[0, 1] == 2  # the input is left alone


def test_retouch_slice_erases_then_brightens_in_order():
    grey = np.full((2, 3), 100, np.uint8)
    erase = np.array([[1, 0, 0], [0, 0, 0]], bool)
    brighten = np.array([[0, 1, 0], [0, 0, 0]], bool)
    out = retouch_slice(grey, [(erase, brighten)], 250)
    assert out.tolist() == [[0, 250, 100], [100, 100, 100]]
    # a second layer (the dissection's) is applied on top of the first
    out2 = retouch_slice(grey, [(erase, brighten), (brighten, np.zeros_like(erase))], 250)
    assert out2.tolist() == [[0, 0, 100], [100, 100, 100]]
    assert retouch_slice(grey, [], 250) is grey


def test_grey_slice_channel_invert_masks_roi_and_xy():
    img = np.zeros((4, 4, 3), np.uint8)
    img[:, :, 1] = np.arange(16, dtype=np.uint8).reshape(4, 4) * 10  # green 0..150
    params = VolumeParams(channel="green", invert=True, xy_factor=2, flatten_sigma_px=0.0)
    erase = np.zeros((4, 4), bool)
    erase[0, 0] = True
    out = grey_slice(img, params, [(erase, np.zeros_like(erase))], 255,
                     {"roi": [0, 0, 2, 4], "roi_mode": "keep"})
    assert out.dtype == np.float32 and out.shape == (2, 2)
    # inverted block (0,0): 255 - [0, 10, 40, 50] with [0, 0] erased -> (0 + 245 + 215 + 205) / 4
    assert out[0, 0] == pytest.approx((0 + 245 + 215 + 205) / 4)
    assert out[1, 0] == pytest.approx(255 - (80 + 90 + 120 + 130) / 4)
    assert (out[:, 1] == 0).all()  # outside the kept box
    plain = grey_slice(img, VolumeParams(channel="green", invert=False, flatten_sigma_px=0.0), [], 255, None)
    assert plain.tolist() == (img[:, :, 1]).astype(np.float32).tolist()


def test_check_stack_positions_and_errors():
    assert check_stack(4, [5, 2, 2], VolumeParams()) == ([2, 5], 6)
    assert check_stack(3, (), VolumeParams(z_factor=3)) == ([], 3)
    for n, dropped, p, match in [(0, (), VolumeParams(), "no registered slices"),
                                 (3, (), VolumeParams(xy_factor=0), "integers >= 1, got 0, 1"),
                                 (3, [4], VolumeParams(), r"\[4\] lie outside the stack of 4"),
                                 (3, [-1], VolumeParams(), "outside the stack"),
                                 (3, [1], VolumeParams(z_factor=5), "z_factor 5 is larger than the stack \\(4 slices")]:
        with pytest.raises(InputError, match=match):
            check_stack(n, dropped, p)


def test_settle_modality_colour_and_grey(tmp_path):
    colour = np.zeros((8, 8, 3), np.uint8)
    colour[:] = (200, 120, 60)
    settled, modality = settle_modality([tmp_path / "a.png"], colour, VolumeParams())
    assert modality == "colour" and settled.invert is True and settled.flatten_sigma_px == 25.0
    assert settled.channel == "red" and settled.z_factor == 1
    grey = np.full((8, 8), 700, np.uint16)
    settled, modality = settle_modality([tmp_path / "a.png"], grey, VolumeParams(flatten_sigma_px=4))
    assert modality == "grey" and settled.invert is False and settled.flatten_sigma_px == 4.0
    # the middle slice is read for more than two slices: it decides too
    paths = _write_stack(tmp_path / "s", [grey, grey, colour])
    _, modality = settle_modality(paths, grey, VolumeParams())
    assert modality == "grey"  # middle = paths[1] (grey)
    paths = _write_stack(tmp_path / "t", [grey, colour, grey])
    _, modality = settle_modality(paths, grey, VolumeParams())
    assert modality == "colour"


def test_masks_of_kept_slices_drops_and_names_the_others(caplog):
    masks = {"s1": Path("m/s1.png"), "s3": Path("m/s3.png"), "s2": Path("m/s2.png")}
    with caplog.at_level(logging.WARNING):
        kept = masks_of_kept_slices(masks, ["s1", "s2"], logging.getLogger("t"))
    assert kept == {"s1": Path("m/s1.png"), "s2": Path("m/s2.png")}
    assert "s3" in masks  # the input is left alone
    assert "'s3' is not in the volume" in caplog.text


def test_fill_stack_means_neighbours_and_reads_each_slice_once():
    asked = []

    def plane(k):
        asked.append(k)
        return np.full((1, 2), 10.0 * (k + 1), np.float32)

    out = list(fill_stack(6, [0, 3, 5], plane))
    assert [p for p, _ in out] == list(range(6))
    # kept slices 0, 1, 2 at positions 1, 2, 4; 0 and 5 take their one neighbour, 3 the mean
    assert [float(d[0, 0]) for _, d in out] == [10.0, 10.0, 20.0, 25.0, 30.0, 30.0]
    assert asked == [0, 1, 2]


def test_average_z_blocks_rounds_clips_and_drops_the_partial_block():
    planes = [(i, np.full((1, 1), v, np.float32)) for i, v in enumerate([1, 2, 4, 4, 300, 301, 7])]
    out, left = average_z_blocks(planes, 2, np.dtype(np.uint8))
    # (1+2)/2 = 1.5 -> 2 (half to even), (4+4)/2 = 4, (300+301)/2 -> clipped to 255; 7 left over
    assert [int(s[0, 0]) for s in out] == [2, 4, 255] and left == 1
    assert all(s.dtype == np.uint8 for s in out)
    out, left = average_z_blocks(planes, 3, np.dtype(np.uint16), slice_range=[1, 4])
    # positions 0, 5, 6 become 0: (0 + 2 + 4) / 3 = 2, (4 + 300 + 0) / 3 = 101.33 -> 101
    assert [int(s[0, 0]) for s in out] == [2, 101] and left == 1
    out, left = average_z_blocks(planes[:2], 1, np.dtype(np.uint8))
    assert [int(s[0, 0]) for s in out] == [1, 2] and left == 0


def test_voxel_size_um():
    assert voxel_size_um(VolumeParams(xy_factor=2, z_factor=3), 12.5, 40) == (120.0, 25.0, 25.0)
    assert voxel_size_um(VolumeParams(), 1000, 2000) == (2000.0, 1000.0, 1000.0)


def test_grey_range_and_pick_threshold():
    assert grey_range(np.array([3, 9, 5], np.uint8)) == (3, 9)
    assert isinstance(grey_range(np.array([3, 9], np.uint8))[0], int)
    assert grey_range(np.array([-1.5, 2.0], np.float32)) == (-1.5, 2.0)
    sample = np.r_[np.full(900, 40, np.uint8), np.full(100, 200, np.uint8)]
    t, used = pick_threshold(sample, (40, 200), ThresholdParams(method="otsu"))
    assert used == "otsu" and 40 <= t < 200
    assert pick_threshold(sample, (40, 200), ThresholdParams(value="AUTO", method="li"))[1] == "li"
    assert pick_threshold(sample, (40, 200), ThresholdParams(value="120.5")) == (120.5, "value")
    assert pick_threshold(sample, (40, 200), ThresholdParams(value=40)) == (40.0, "value")
    with pytest.raises(InputError, match=r"outside the grey range \[40, 200\] of v.tif"):
        pick_threshold(sample, (40, 200), ThresholdParams(value=201), "v.tif")
    with pytest.raises(InputError, match="give 'auto' or a grey level"):
        pick_threshold(sample, (40, 200), ThresholdParams(value="bone"))


def test_threshold_record():
    doc = threshold_record(120.0, "value", (3, 250), 0.25, 4.5, {"ok": True}, None, None)
    assert doc == {"threshold": 120.0, "method": "value", "grey_range": [3, 250], "fraction_above": 0.25,
                   "fossil_mode_excess": 4.5, "qc": {"ok": True}}
    doc = threshold_record(300.0, "yen", (-1000, 2000), 0.1, 9.0, {}, "HU", (-1000.0, 2000.0))
    assert doc["units"] == "HU" and doc["window"] == [-1000.0, 2000.0]
    assert threshold_record(300.0, "yen", (0, 1), 0.1, 9.0, {}, "HU", None)["window"] is None


def test_contact_sheet_layout_range_and_labels():
    assert contact_sheet_zs(10, 4).tolist() == [0, 3, 6, 9]
    assert contact_sheet_zs(3, 12).tolist() == [0, 1, 2]
    assert contact_sheet_zs(5, 0).tolist() == [0]
    assert contact_sheet_zs(1, 5).tolist() == [0]
    assert contact_sheet_grid(12) == (3, 4)  # ceil(sqrt(15.6)) = 4 columns
    assert contact_sheet_grid(1) == (1, 2)
    assert contact_sheet_grid(3) == (2, 2)
    assert display_range(np.zeros(3, np.uint8), None) == (0, 255)
    assert display_range(np.array([0, 900], np.uint16), None) == (0, 900)
    assert display_range(np.zeros(3, np.uint16), None) == (0, 1)
    assert display_range(np.zeros(3, np.int16), (-1000, 2000)) == (-1000, 2000)
    assert slice_label(7, None) == "slice 7"
    assert slice_label(7, (40.0, 20.0, 20.0)) == "slice 7  (z = 0.28 mm)"


def test_build_volume_summary_records_the_settled_parameters(tmp_path):
    paths = _fossil_stack(tmp_path, n=4)
    tif, nrd, js = _outs(tmp_path)
    build_volume(paths, tif, nrd, js, VolumeParams(channel=[2, 1, 1], z_factor=3), pixel_size_um=10,
                 slice_spacing_um=10, dropped_positions=[1])
    info = json.loads(js.read_text())
    assert info["channel"] == [2.0, 1.0, 1.0] and info["invert"] is True and info["modality"] == "colour"
    assert info["flatten_sigma_px"] == 25.0 and info["z_factor"] == 3 and info["xy_factor"] == 1
    assert info["shape_zyx"] == [1, 20, 24] and info["dropped_positions"] == [1] and info["n_slices_in"] == 4


def test_background_blur_of_large_photos_is_within_a_tenth_of_a_level_of_the_exact_gaussian():
    from scipy.ndimage import gaussian_filter

    from grindstack import imaging

    rng = np.random.default_rng(5)
    h, w = 2100, 2000  # 4.2 M pixels: above COARSE_BLUR_MIN_PIXELS
    assert h * w > imaging.COARSE_BLUR_MIN_PIXELS
    yy, xx = np.mgrid[0:h, 0:w]
    # lighting ramp + a bright blob (a fossil) + noise, uint8-like levels
    f = (80 + 40 * xx / w + 30 * yy / h + 90 * (((yy - 900) ** 2 + (xx - 1200) ** 2) < 300 ** 2)
         + rng.normal(0, 8, (h, w))).astype(np.float32)
    exact = gaussian_filter(f, 25.0, mode="reflect")
    coarse = imaging.background_blur(f, 25.0)
    assert coarse.shape == f.shape and coarse.dtype == np.float32
    d = np.abs(coarse - exact)
    assert d.max() < 0.25 and d.mean() < 0.02, (d.max(), d.mean())
    # small photos (and small sigmas) keep the exact Gaussian, bit for bit
    small = f[:500, :600]
    assert np.array_equal(imaging.background_blur(small, 25.0), gaussian_filter(small, 25.0, mode="reflect"))
    assert np.array_equal(imaging.background_blur(f, 12.0), gaussian_filter(f, 12.0, mode="reflect"))


# ----------------------------------------------------------------------------- resampling noise


def _noise_slices(offsets, size=160, seed=4):
    """Pure white noise (sd 20) warped by the registration kernel at each ``Rigid``; the
    inverse maps of the warps."""
    from grindstack.geometry import warp_matrix_for_output
    from grindstack.register.helpers import image_centre
    from grindstack.register.warp import warp_slice

    photo = np.clip(128 + 20 * np.random.default_rng(seed).standard_normal((size, size)), 0, 255).astype(np.uint8)
    box = (20, 20, size - 20, size - 20)
    c = image_centre(photo.shape)
    rigid = [Rigid(a, dx, dy, c) for a, dx, dy in offsets]
    return ([warp_slice(photo, t, box) for t in rigid], [warp_matrix_for_output(t, box[0], box[1]) for t in rigid],
            rigid, box, photo.shape)


OFFSETS = [(0.0, 0.0, 0.0), (0.0, 0.5, 0.5), (0.0, 0.25, 0.0), (1.5, 0.3, -0.2)]  # datum, half px, 1/4 px, turned


def test_compensation_weight_and_the_equalised_noise_of_white_noise():
    assert compensation_weight(np.array([0.0, 0.5, 1.0])) == pytest.approx([1 / 6, 0.0, 1 / 6], abs=1e-9)
    slices, maps, *_ = _noise_slices(OFFSETS)
    before = [s.astype(float).std() for s in slices]
    assert before[0] / before[1] == pytest.approx(2.0, rel=0.05)  # variance gains 1 and 0.5 x 0.5
    fx, fy = bilinear_fractions(maps[1], slices[1].shape)
    assert np.allclose(fx, 0.5) and np.allclose(fy, 0.5)
    after = [equalise_bilinear_noise(s, *bilinear_fractions(m, s.shape)).std() for s, m in zip(slices, maps, strict=True)]
    assert max(after) / min(after) < 1.05, after
    assert after[1] == pytest.approx(before[1], rel=1e-6)  # the half-pixel slice is left as it is
    # symmetric: a straight edge (at a sub-pixel position) stays where it is (its gradient's centroid)
    edge = np.tile(np.clip(np.arange(40) - 19.7, 0, 1)[None, :], (8, 1)) * 100
    out = equalise_bilinear_noise(edge, np.zeros_like(edge), np.zeros_like(edge))
    where = [float((np.arange(39) + 0.5) @ np.diff(e[4]) / np.diff(e[4]).sum()) for e in (edge, out)]
    assert where[1] == pytest.approx(where[0], abs=1e-4) and out[4, 20] != edge[4, 20]


def test_volume_slices_get_one_noise_whatever_their_registration_offset(tmp_path):
    slices, _, rigid, box, shape = _noise_slices(OFFSETS)
    d = tmp_path / "reg"
    d.mkdir()
    rows = ["slice\tname\tfile\tdx_px\tdy_px\tangle_deg\tresidual_px\tmethod\tmanual\tdropped"]
    for k, (s, t) in enumerate(zip(slices, rigid, strict=True)):
        write_image(d / f"s{k}.png", s)
        rows.append(f"{k}\ts{k}\tx\t{t.dx_px}\t{t.dy_px}\t{t.angle_deg}\tnan\tintensity\t0\t0")
    (tmp_path / "t.tsv").write_text("\n".join(rows + ["4\tgone\tx\tnan\tnan\tnan\tnan\tnone\t1\t1"]) + "\n")
    (tmp_path / "crop.json").write_text(json.dumps({"x0": box[0], "y0": box[1], "photo_width": shape[1],
                                                    "photo_height": shape[0]}))
    maps = resampling_maps(tmp_path / "t.tsv", tmp_path / "crop.json")
    assert len(maps) == 4 and np.allclose(maps[2][:2, 2], [box[0] - 0.25, box[1]])
    paths = [d / f"s{k}.png" for k in range(4)]
    spreads = {}
    for tag, warps in (("off", None), ("on", maps)):
        tif, nrd, js = _outs(tmp_path / tag)
        build_volume(paths, tif, nrd, js, VolumeParams(flatten_sigma_px=0, invert=False), pixel_size_um=10,
                     slice_spacing_um=10, warps=warps)
        spreads[tag] = read_volume_tiff(tif)[0].astype(float).std(axis=(1, 2))
        assert json.loads(js.read_text())["resampling"]["equalised"] is (warps is not None)
    assert spreads["off"].max() / spreads["off"].min() > 1.9
    assert spreads["on"].max() / spreads["on"].min() < 1.05, spreads["on"]
    # integral shifts only (register.method none): nothing to equalise; an old crop.json: rerun register
    (tmp_path / "t.tsv").write_text("\n".join(rows[:1] + ["0\ts0\tx\t0\t0\t0\tnan\tnone\t0\t0",
                                                          "1\ts1\tx\t2\t-1\t0\tnan\tnone\t0\t0"]) + "\n")
    assert resampling_maps(tmp_path / "t.tsv", tmp_path / "crop.json") is None
    (tmp_path / "crop.json").write_text(json.dumps({"x0": 0, "y0": 0}))
    with pytest.raises(InputError, match="crop.json.*rerun the register rule"):
        resampling_maps(tmp_path / "t.tsv", tmp_path / "crop.json")
