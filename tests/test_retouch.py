"""Known-answer tests of grindstack.retouch: mask colours, validation, application in the
volume, templates, and that masks are never modified."""

from __future__ import annotations

import ast
import hashlib
import json
import logging
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from grindstack import retouch
from grindstack.io import InputError, read_image, read_volume_tiff, write_image
from grindstack.params import VolumeParams
from grindstack.retouch import apply_mask, classify_mask_pixels, find_masks, load_mask, write_templates
from grindstack.simulate import simulate_run
from grindstack.simulate.photo import apply_jitter
from grindstack.simulate.runs import block_distance, halo_mask, stray_grain_mask
from grindstack.simulate.truth import load_truth
from grindstack.volume import choose_threshold
from grindstack.volume.build import build_volume

H, W = 20, 24
RED, GREEN = (255, 0, 0), (0, 255, 0)


def _stack(folder: Path, n=4) -> list[Path]:
    """Light matrix (red 220) with a dark fossil square (red 20); slice 1 has a dark stray
    grain at rows 2-4, cols 19-21; slice 2 has a faint (halo-lost) fossil part at rows
    15-17, cols 8-12 (red 150: just matrix-like after inversion)."""
    paths = []
    for i in range(n):
        s = np.zeros((H, W, 3), np.uint8)
        s[:] = (220, 200, 180)
        s[5:15, 6:18] = (20, 30, 40)
        if i == 1:
            s[2:5, 19:22] = (10, 10, 10)
        if i == 2:
            s[15:18, 8:13] = (150, 150, 150)
        p = folder / f"slice_{i:04d}.png"
        write_image(p, s)
        paths.append(p)
    return paths


def _mask(path: Path, painted: list, shape=(H, W), alpha=True) -> Path:
    """A mask image: black/transparent, with ``(rows, cols, colour)`` rectangles painted."""
    m = np.zeros((*shape, 4 if alpha else 3), np.uint8)
    for rs, cs, colour in painted:
        m[rs, cs, :3] = colour
        if alpha:
            m[rs, cs, 3] = 255
    write_image(path, m)
    return path


def _hashes(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_classify_colours():
    img = np.array(
        [[[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 0, 255], [255, 255, 255, 255]],
         [[0, 0, 255, 255], [255, 0, 0, 0], [210, 50, 40, 255], [128, 128, 128, 255]]], np.uint8)
    erase, brighten, unknown = classify_mask_pixels(img)
    assert erase.tolist() == [[True, False, False, False], [False, False, True, False]]
    assert brighten.tolist() == [[False, True, False, False], [False, False, False, False]]
    assert unknown.tolist() == [[False, False, False, False], [True, False, False, True]]
    # RGB without alpha, 16-bit
    rgb16 = (img[:, :, :3].astype(np.uint16) * 257)
    e16, b16, _ = classify_mask_pixels(rgb16)
    assert e16[0, 0] and e16[1, 1] and b16[0, 1]


def test_load_mask_png_with_alpha(tmp_path):
    p = _mask(tmp_path / "m.png", [(slice(0, 2), slice(0, 3), RED), (slice(5, 6), slice(0, 24), GREEN)])
    erase, brighten, unknown = load_mask(p, (H, W))
    assert erase.sum() == 6 and brighten.sum() == 24 and unknown == 0
    # half-transparent red is still red (the colour is read as stored, not multiplied by alpha)
    m = np.zeros((H, W, 4), np.uint8)
    m[0, 0] = (255, 0, 0, 160)
    write_image(tmp_path / "half.png", m)
    e, _, _ = load_mask(tmp_path / "half.png", (H, W))
    assert e[0, 0] and e.sum() == 1


def test_apply_mask():
    g = np.full((3, 3), 100, np.uint8)
    e = np.zeros((3, 3), bool)
    b = np.zeros((3, 3), bool)
    e[0, 0] = True
    b[2, 2] = True
    out = apply_mask(g, e, b)
    assert out[0, 0] == 0 and out[2, 2] == 255 and out[1, 1] == 100 and g[0, 0] == 100
    assert apply_mask(g.astype(np.uint16), None, b)[2, 2] == 65535
    assert apply_mask(g, None, b, fossil_level=200)[2, 2] == 200


def test_erase_and_brighten_in_volume_and_masks_untouched(tmp_path, caplog):
    paths = _stack(tmp_path / "slices")
    names = [p.stem for p in paths]
    mdir = tmp_path / "retouch" / "spec"
    mdir.mkdir(parents=True)
    _mask(mdir / "slice_0001.png", [(slice(1, 6), slice(18, 23), RED)])  # over the stray grain
    _mask(mdir / "slice_0002.png", [(slice(15, 18), slice(8, 13), GREEN)])  # over the faint part
    (mdir / ".DS_Store").write_bytes(b"junk")
    (mdir / "sub").mkdir()  # a dissection's mask folder: skipped
    before = _hashes(mdir)
    masks = find_masks(mdir, names, (H, W))
    assert set(masks) == {"slice_0001", "slice_0002"}

    out = tmp_path / "vol"
    build_volume(paths, out / "w.tif", out / "w.nrrd", out / "w.json",
                 VolumeParams(invert=True, flatten_sigma_px=0), pixel_size_um=10, slice_spacing_um=10)
    plain, _ = read_volume_tiff(out / "w.tif")
    assert plain[1, 3, 20] == 245  # stray grain is bright (fossil-like) after inversion
    assert plain[2, 16, 10] == 105  # faint part below any sensible threshold

    build_volume(paths, out / "r.tif", out / "r.nrrd", out / "r.json",
                 VolumeParams(invert=True, flatten_sigma_px=0), pixel_size_um=10, slice_spacing_um=10, masks=masks)
    vol, _ = read_volume_tiff(out / "r.tif")
    assert vol[1, 2:5, 19:22].max() == 0  # grain erased
    assert (vol[2, 15:18, 8:13] == 255).all()  # part restored
    # everything else unchanged
    changed = vol != plain
    assert changed.sum() == 5 * 5 + 15 and not changed[[0, 3]].any()
    info = json.loads((out / "r.json").read_text())
    assert info["n_masks"] == 2 and info["masked_pixels"] == {"erase": 25, "brighten": 15}

    write_templates(paths, _threshold(tmp_path), tmp_path / "results" / "templates")
    assert _hashes(mdir) == before  # user data byte-identical after all of it


def _threshold(tmp_path: Path, t=128.0) -> Path:
    p = tmp_path / "threshold.json"
    p.write_text(json.dumps({"threshold": t}))
    return p


def test_find_masks_errors(tmp_path):
    paths = _stack(tmp_path / "slices", n=2)
    names = [p.stem for p in paths]
    assert find_masks(tmp_path / "nope", names, (H, W)) == {}

    d = tmp_path / "unknown"
    d.mkdir()
    _mask(d / "slice_9999.png", [])
    with pytest.raises(InputError, match=r"slice_9999\.png.*slice_0000, slice_0001"):
        find_masks(d, names, (H, W))

    d = tmp_path / "size"
    d.mkdir()
    _mask(d / "slice_0000.png", [], shape=(H, W + 1))
    with pytest.raises(InputError, match=r"slice_0000\.png.*25x20 px.*24x20 px"):
        find_masks(d, names, (H, W))

    d = tmp_path / "empty"
    d.mkdir()
    (d / "slice_0001.png").write_bytes(b"")
    with pytest.raises(InputError, match=r"slice_0001\.png.*empty"):
        find_masks(d, names, (H, W))

    d = tmp_path / "garbage"
    d.mkdir()
    (d / "slice_0001.png").write_bytes(b"this is not a png at all" * 10)
    with pytest.raises(InputError, match=r"slice_0001\.png"):
        find_masks(d, names, (H, W))

    d = tmp_path / "jpeg"
    d.mkdir()
    (d / "slice_0001.jpg").write_bytes(b"x")
    with pytest.raises(InputError, match=r"slice_0001\.jpg.*PNG"):
        find_masks(d, names, (H, W))

    d = tmp_path / "twice"
    d.mkdir()
    _mask(d / "slice_0001.png", [])
    _mask(d / "slice_0001.tif", [])
    with pytest.raises(InputError, match="two masks"):
        find_masks(d, names, (H, W))


def test_find_masks_only_reads_the_jobs_own_masks(tmp_path):
    """A volume slab job checks every mask's name but reads (and returns) only its own."""
    paths = _stack(tmp_path / "slices", n=3)
    names = [p.stem for p in paths]
    d = tmp_path / "masks"
    d.mkdir()
    own = _mask(d / "slice_0000.png", [(slice(0, 2), slice(0, 2), RED)])
    (d / "slice_0002.png").write_bytes(b"not a png, and not this job's")
    assert find_masks(d, names, (H, W), only=[own]) == {"slice_0000": own}
    assert find_masks(d, names, (H, W), only=[]) == {}
    with pytest.raises(InputError, match=r"slice_0002\.png"):  # read when it is the job's own
        find_masks(d, names, (H, W), only=[own, d / "slice_0002.png"])
    with pytest.raises(InputError, match=r"slice_0002\.png"):  # and by a job of every mask
        find_masks(d, names, (H, W))
    _mask(d / "slice_7777.png", [])
    with pytest.raises(InputError, match=r"slice_7777\.png.*no registered slice"):  # names: always all
        find_masks(d, names, (H, W), only=[own])


def test_unknown_colours_warn_with_count(tmp_path, caplog):
    paths = _stack(tmp_path / "slices", n=2)
    d = tmp_path / "m"
    d.mkdir()
    p = _mask(d / "slice_0000.png", [(slice(0, 3), slice(0, 4), (0, 0, 255)), (slice(10, 11), slice(0, 5), RED)],
              alpha=False)
    with caplog.at_level(logging.WARNING, logger="grindstack.retouch"):
        masks = find_masks(d, [q.stem for q in paths], (H, W))
    assert masks == {"slice_0000": p}
    assert any("slice_0000.png" in r.getMessage() and " 12 pixels" in r.getMessage() for r in caplog.records)
    erase, brighten, unknown = load_mask(p, (H, W))
    assert erase.sum() == 5 and brighten.sum() == 0 and unknown == 12


def test_dissection_masks_on_top(tmp_path):
    paths = _stack(tmp_path / "slices")
    names = [p.stem for p in paths]
    spec = tmp_path / "retouch" / "spec"
    diss_dir = spec / "head"
    diss_dir.mkdir(parents=True)
    _mask(spec / "slice_0002.png", [(slice(15, 18), slice(8, 13), GREEN)])
    # the dissection erases the restored part again and a piece of the fossil on slice 0
    _mask(diss_dir / "slice_0002.png", [(slice(15, 18), slice(8, 13), RED)])
    _mask(diss_dir / "slice_0000.png", [(slice(5, 15), slice(6, 10), RED)])
    masks = find_masks(spec, names, (H, W))
    out = tmp_path / "vol"
    d = {"name": "head", "mask_dir": diss_dir, "slices": None, "roi": None, "roi_mode": "keep"}
    build_volume(paths, out / "h.tif", out / "h.nrrd", out / "h.json",
                 VolumeParams(invert=True, flatten_sigma_px=0), pixel_size_um=10, slice_spacing_um=10, masks=masks,
                 dissection=d)
    vol, _ = read_volume_tiff(out / "h.tif")
    assert (vol[2, 15:18, 8:13] == 0).all()
    assert (vol[0, 5:15, 6:10] == 0).all() and (vol[0, 5:15, 10:18] == 235).all()
    info = json.loads((out / "h.json").read_text())
    assert info["n_masks"] == 3 and info["dissection"]["n_masks"] == 2


def test_templates(tmp_path):
    paths = _stack(tmp_path / "slices", n=2)
    out = tmp_path / "results" / "spec" / "retouch_templates"
    write_templates(paths, _threshold(tmp_path), out)
    files = sorted(out.iterdir())
    assert [f.name for f in files] == ["slice_0000.png", "slice_0001.png"]
    t = read_image(files[1])
    src = read_image(paths[1])
    assert t.shape == src.shape == (H, W, 3)
    assert (t[0, 0] == src[0, 0]).all()  # matrix untouched
    assert tuple(t[5, 10]) == (255, 230, 0)  # outline (inner boundary of the fossil)
    assert t[10, 10, 2] > src[10, 10, 2]  # fossil interior tinted blue
    assert tuple(t[3, 20]) != tuple(src[3, 20])  # the stray grain is above threshold too
    # templates never carry mask colours
    e, b, _ = classify_mask_pixels(t)
    assert not e.any() and not b.any()
    with pytest.raises(InputError):
        write_templates(paths, _threshold(tmp_path), tmp_path / "retouch" / "spec")


def test_premade_dissection_masks_and_dropped_slice_mask(tmp_path, caplog):
    paths = _stack(tmp_path / "slices")
    names = [p.stem for p in paths] + ["slice_0004"]  # slice_0004 was dropped by registration
    d = tmp_path / "m"
    d.mkdir()
    _mask(d / "slice_0004.png", [(slice(0, 2), slice(0, 2), RED)])
    _mask(d / "slice_0000.png", [(slice(5, 15), slice(6, 18), RED)])
    masks = find_masks(d, names, (H, W))
    assert set(masks) == {"slice_0000", "slice_0004"}
    out = tmp_path / "vol"
    diss = {"name": "x", "mask_dir": d, "masks": {"slice_0000": masks["slice_0000"]}, "slices": None,
            "roi": None, "roi_mode": "keep"}
    with caplog.at_level(logging.WARNING, logger="grindstack.volume"):
        build_volume(paths, out / "x.tif", out / "x.nrrd", out / "x.json",
                     VolumeParams(invert=True, flatten_sigma_px=0), pixel_size_um=10, slice_spacing_um=10,
                     masks={"slice_0004": masks["slice_0004"]}, dissection=diss,
                     dropped_positions=[4])
    assert any("slice_0004" in r.getMessage() and "not in the volume" in r.getMessage() for r in caplog.records)
    vol, _ = read_volume_tiff(out / "x.tif")
    assert vol.shape[0] == 5 and vol[0].max() == 35  # fossil erased from slice 0 by the dissection mask
    assert json.loads((out / "x.json").read_text())["n_masks"] == 1


def test_masks_exact_after_flattening(tmp_path):
    paths = _stack(tmp_path / "slices")
    d = tmp_path / "m"
    d.mkdir()
    _mask(d / "slice_0001.png", [(slice(1, 6), slice(18, 23), RED)])
    _mask(d / "slice_0002.png", [(slice(15, 18), slice(8, 13), GREEN)])
    masks = find_masks(d, [p.stem for p in paths], (H, W))
    out = tmp_path / "vol"
    build_volume(paths, out / "f.tif", out / "f.nrrd", out / "f.json",
                 VolumeParams(invert=True, flatten_sigma_px=6), pixel_size_um=10, slice_spacing_um=10, masks=masks)
    vol, _ = read_volume_tiff(out / "f.tif")
    assert (vol[1, 1:6, 18:23] == 0).all() and (vol[2, 15:18, 8:13] == 255).all()
    assert json.loads((out / "f.json").read_text())["flatten_sigma_px"] == 6.0


def test_simulated_stray_grains_erased_and_halo_restored(tmp_path):
    """Simulator truth: erase masks made from the stray-grain truth remove every grain from
    the above-threshold region; a brighten mask on the halo restores the fossil there.
    Works in the ideal frame (photos un-jittered with the true J_i, no registration)."""

    simulate_run(tmp_path / "sim", seed=3, n_slices=16, height=140, width=180, pixel_size_um=40,
                     slice_spacing_um=40, split="none", image_format="png")
    run = tmp_path / "sim" / "whole"
    truth = load_truth(run)
    n, h, w = truth["n_slices"], truth["height"], truth["width"]
    # crop inside the block on every slice, as registration does (the resin is not rock)
    ys, xs = np.mgrid[0:h, 0:w]
    inside = np.logical_and.reduce([block_distance(truth["block"], xs, ys, k)[0] > 4 for k in range(n)])
    y0, y1, x0, x1 = 0, h, 0, w
    while not inside[y0:y1, x0:x1].all():  # shrink the side with most outside pixels
        box = ~inside[y0:y1, x0:x1]
        sides = [box[0].sum(), box[-1].sum(), box[:, 0].sum(), box[:, -1].sum()]
        i = int(np.argmax(sides))
        y0, y1, x0, x1 = y0 + (i == 0), y1 - (i == 1), x0 + (i == 2), x1 - (i == 3)
    crop = (slice(y0, y1), slice(x0, x1))
    paths = []
    for k, name in enumerate(truth["files"]):
        photo = read_image(run / "photos" / name).astype(np.float32)
        ideal = apply_jitter(photo, truth["jitters"][k].inverse())  # ideal pixel p <- photo J_k(p)
        p = tmp_path / "ideal" / f"{Path(name).stem}.png"
        write_image(p, np.clip(np.rint(ideal[crop]), 0, 255).astype(np.uint8))
        paths.append(p)
    names = [p.stem for p in paths]
    hw = (y1 - y0, x1 - x0)
    assert hw[0] > h // 2 and hw[1] > w // 2
    grains = np.stack([stray_grain_mask(truth, k)[crop] for k in range(n)])
    fossil = truth["fossil"][:, y0:y1, x0:x1]
    halo_fossil = np.stack([halo_mask(truth, k)[crop] for k in range(n)]) & fossil
    assert grains.any() and halo_fossil.any()

    out = tmp_path / "vol"
    build_volume(paths, out / "w.tif", out / "w.nrrd", out / "w.json",
                 VolumeParams(invert=True, flatten_sigma_px=0), pixel_size_um=40, slice_spacing_um=40)
    t = choose_threshold(out / "w.tif", out / "t.json", out / "h.png", out / "c.png")
    plain, _ = read_volume_tiff(out / "w.tif")
    above = plain > t
    core = np.stack([g & ~binary_dilation(fossil[k], iterations=3) for k, g in enumerate(grains)])
    assert above[core].mean() > 0.9  # the grains look like fossil without retouching
    assert above[halo_fossil].mean() < 0.9  # part of the fossil is lost in the halo

    mdir = tmp_path / "retouch" / "sim"
    for k in range(n):
        erase = binary_dilation(grains[k], iterations=2) & ~fossil[k]  # brush a bit wider than the grain
        brighten = halo_fossil[k]
        if erase.any() or brighten.any():
            m = np.zeros((*hw, 3), np.uint8)
            m[erase] = RED
            m[brighten] = GREEN
            write_image(mdir / f"{names[k]}.png", m)
    before = _hashes(mdir)
    masks = find_masks(mdir, names, hw)
    build_volume(paths, out / "r.tif", out / "r.nrrd", out / "r.json",
                 VolumeParams(invert=True, flatten_sigma_px=0), pixel_size_um=40, slice_spacing_um=40, masks=masks)
    assert _hashes(mdir) == before
    vol, _ = read_volume_tiff(out / "r.tif")
    assert not (vol > t)[core].any()  # every stray grain is gone
    assert (vol[halo_fossil] == 255).all()  # the halo region is fossil again
    untouched = ~np.stack([binary_dilation(g, iterations=2) for g in grains]) & ~halo_fossil
    assert (vol[untouched] == plain[untouched]).all()


# ----------------------------------------------------------------------------- the named steps (issue #18)


def test_mask_files_in_name_order_skipping_others(tmp_path, caplog):
    d = tmp_path / "m"
    (d / "head").mkdir(parents=True)  # a dissection's sub-folder
    for name in ("b.png", "a.tif", ".hidden.png", "notes.txt", "c.bmp"):
        (d / name).write_bytes(b"x")
    with caplog.at_level(logging.INFO, logger="grindstack.retouch"):
        files = list(retouch._mask_files(d, logging.getLogger("grindstack.retouch")))
    assert [p.name for p in files] == ["a.tif", "b.png", "c.bmp"]
    assert any("notes.txt" in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)
    (d / "a.jpeg").write_bytes(b"x")  # refused when reached: before a.tif
    found = retouch._mask_files(d, logging.getLogger("grindstack.retouch"))
    with pytest.raises(InputError, match=r"a\.jpeg.*lossy"):
        next(found)


def test_mask_slice_name():
    names = ["slice_0000", "slice_0001"]
    assert retouch._mask_slice_name(Path("x/slice_0001.png"), set(names), {}, names) == "slice_0001"
    with pytest.raises(InputError, match="no registered slice named 'slice_7'"):
        retouch._mask_slice_name(Path("x/slice_7.png"), set(names), {}, names)
    with pytest.raises(InputError, match=r"x/slice_0001\.tif and x/slice_0001\.png: two masks"):
        retouch._mask_slice_name(Path("x/slice_0001.png"), set(names), {"slice_0001": Path("x/slice_0001.tif")},
                                 names)


def test_above_threshold_as_the_volume_sees_it():
    img = np.zeros((2, 3, 3), np.uint8)
    img[..., 0] = [[10, 100, 200], [250, 128, 127]]
    # inverted red channel: 245, 155, 55 / 5, 127, 128
    assert retouch.above_threshold(img, 127.5).tolist() == [[True, True, False], [False, False, True]]
    assert retouch.above_threshold(img, 127.5, invert=False).tolist() == [[False, False, True], [True, True, False]]
    # flattening subtracts the blur and adds its mean (100 + 100/81 = 101.2): one bright
    # pixel (200) on an even grey 100 lifts the far background to 101 and lowers its
    # neighbours (their blur is ~103: 100 - 103 + 101 = 98)
    grey = np.full((9, 9), 100, np.uint8)
    grey[4, 4] = 200
    plain = retouch.above_threshold(grey, 100.5, invert=False)
    assert plain[4, 4] and plain.sum() == 1
    flat = retouch.above_threshold(grey, 100.5, invert=False, flatten_sigma_px=2)
    assert flat[4, 4] and flat[0, 0] and flat[8, 8] and not flat[4, 5] and not flat[3, 4]


def test_display_image_and_levels(tmp_path):
    img8 = np.full((2, 2, 3), 7, np.uint8)
    assert retouch.display_image(img8, None) is img8
    img16 = np.array([[1000, 2000], [3000, 1500]], np.uint16)
    low, high = np.array([1000.0]), np.array([3000.0])
    assert retouch.display_image(img16, (low, high)).tolist() == [[[0] * 3, [128] * 3], [[255] * 3, [64] * 3]]
    p8, p16 = tmp_path / "a.png", tmp_path / "b.tif"
    write_image(p8, img8)
    write_image(p16, np.repeat(img16[:, :, None], 3, axis=2))
    assert retouch._display_levels([p8]) is None and retouch._display_levels([]) is None
    lv = retouch._display_levels([p16, p16])
    assert lv is not None and retouch.display_image(read_image(p16), lv).dtype == np.uint8


def test_template_folder(tmp_path):
    out = retouch._template_folder(tmp_path / "results" / "spec" / "retouch_templates")
    assert out.is_dir()
    with pytest.raises(InputError, match="user's retouch folder"):
        retouch._template_folder(tmp_path / "retouch" / "spec")
    assert not (tmp_path / "retouch").exists()


def test_retouch_depends_only_on_lower_modules():
    """No import cycle volume <-> retouch: retouch imports io, imaging, interpolate, params (its
    section's defaults) and video only."""
    tree = ast.parse(Path(retouch.__file__).read_text())
    mods = {n.module for n in ast.walk(tree)
            if isinstance(n, ast.ImportFrom) and (n.module or "").startswith("grindstack")}
    assert mods == {"grindstack.io", "grindstack.imaging", "grindstack.interpolate", "grindstack.params",
                    "grindstack.video"}
