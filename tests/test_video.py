"""Tests of grindstack.video: the MP4 decodes with the right frame count and even size,
and the level equalisation is one for the whole stack (no flicker)."""

from __future__ import annotations

from pathlib import Path

import imageio_ffmpeg
import numpy as np
import tifffile

from grindstack.io import SliceFile, write_image
from grindstack.io.mp4 import probe_mp4
from grindstack.video import (
    apply_levels,
    frame_size,
    load_slice_image,
    make_slice_video,
    needs_resize,
    sample_indices,
    slice_frame,
    stack_levels,
)


def _frames(path: Path) -> list[np.ndarray]:
    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen]


def _write(folder: Path, images) -> list[Path]:
    paths = []
    for i, im in enumerate(images):
        p = folder / f"s_{i:03d}.png"
        write_image(p, im)
        paths.append(p)
    return paths


def test_helpers():
    assert sample_indices(100).tolist()[:2] == [0, 3] and len(sample_indices(100)) == 30
    assert sample_indices(100)[-1] == 99 and sample_indices(5).tolist() == [0, 1, 2, 3, 4]
    assert frame_size(801, 1001, 800) == (640, 800)
    assert frame_size(51, 67, 0) == (50, 66)
    img = np.zeros((10, 10, 3), np.uint8)
    img[:, :5] = (10, 20, 30)
    img[:, 5:] = (110, 220, 130)
    lo, hi = stack_levels([img], low_percent=0, high_percent=100)
    assert lo.tolist() == [10, 20, 30] and hi.tolist() == [110, 220, 130]
    f = apply_levels(img, lo, hi)
    assert f[0, 0].tolist() == [0, 0, 0] and f[0, 9].tolist() == [1, 1, 1]


def test_video_frame_count_even_size_resized(tmp_path):
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (61, 91, 3), dtype=np.uint8) for _ in range(7)]
    out = tmp_path / "video" / "slices.mp4"
    make_slice_video(_write(tmp_path / "s", imgs), out, fps=10, max_width=45)
    info = probe_mp4(out)
    assert info["frames"] == 7
    assert (info["width"], info["height"]) == (44, 30)
    assert info["width"] % 2 == 0 and info["height"] % 2 == 0
    assert abs(info["fps"] - 10) < 0.01


def test_constant_colour_stack_gives_constant_frames(tmp_path):
    # every slice the same colour: levels are computed once, so every frame is identical
    imgs = [np.full((40, 50, 3), (180, 90, 40), np.uint8) for _ in range(6)]
    out = tmp_path / "c.mp4"
    make_slice_video(_write(tmp_path / "s", imgs), out, max_width=0)
    frames = _frames(out)
    assert len(frames) == 6 and frames[0].shape == (40, 50, 3)
    stack = np.stack(frames).astype(int)
    assert np.ptp(stack, axis=0).max() <= 1  # identical frames (codec noise only)
    assert np.abs(stack.mean(axis=(0, 1, 2)) - [180, 90, 40]).max() < 4  # colour kept


def test_equalisation_identical_across_frames(tmp_path):
    # a slice with a dark and a bright half, darker overall on later slices: one global
    # stretch means the same input colour maps to the same output colour in every frame
    imgs = []
    for i in range(5):
        im = np.zeros((32, 48, 3), np.uint8)
        im[:, :24] = (60, 60, 60)
        im[:, 24:] = (60 + 30 * i, 60 + 30 * i, 60 + 30 * i)
        imgs.append(im)
    out = tmp_path / "e.mp4"
    make_slice_video(_write(tmp_path / "s", imgs), out, max_width=0)
    frames = np.stack(_frames(out)).astype(int)
    assert len(frames) == 5  # (np.all over the differences of fewer frames proves less)
    left = frames[:, 8:24, 4:16].mean(axis=(1, 2, 3))
    assert np.ptp(left) <= 2  # the unchanged half stays put (no per-frame re-stretch)
    right = frames[:, 8:24, 32:44].mean(axis=(1, 2, 3))
    assert np.all(np.diff(right) > 20) and right[-1] > 240 and left[0] < 15


def test_video_16bit_grey(tmp_path):
    imgs = [np.full((20, 30), 1000 * (i + 1), np.uint16) for i in range(4)]
    imgs[0][0, 0] = 0
    out = tmp_path / "g.mp4"
    make_slice_video(_write(tmp_path / "s", imgs), out, max_width=0)
    assert probe_mp4(out)["frames"] == 4
    frames = np.stack(_frames(out)).astype(int)
    assert len(frames) == 4
    means = frames[:, 5:15, 5:25].mean(axis=(1, 2, 3))
    assert np.all(np.diff(means) > 40)


def test_load_slice_image_reads_a_file_or_a_page(tmp_path):
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    write_image(tmp_path / "a.png", img)
    assert np.array_equal(load_slice_image(tmp_path / "a.png"), img)
    for k in range(2):
        tifffile.imwrite(tmp_path / "st.tif", np.full((2, 3), 7 * k, np.uint8), append=True)
    page = load_slice_image(SliceFile(tmp_path / "st.tif", 2, 1, 2))
    assert page.shape == (2, 3, 1) and page.max() == 7 and page.min() == 7


def test_needs_resize_only_when_not_a_crop_to_even():
    assert not needs_resize(67, 101, (66, 100), 800)  # odd sizes: one row and column cropped
    assert not needs_resize(67, 101, (66, 100), 0)
    assert not needs_resize(66, 100, (66, 100), 100)  # exactly max_width
    assert needs_resize(801, 1001, (640, 800), 800)
    assert needs_resize(66, 101, (66, 100), 100)  # 101 > 100: resized, though only one column narrower
    assert needs_resize(10, 10, (8, 8), 0)


def test_slice_frame_levels_then_crop_or_resize():
    img = np.zeros((5, 7, 3), np.uint8)
    img[:, 3:] = 200
    lo, hi = np.array([0.0, 0, 0]), np.array([200.0, 200, 200])
    f = slice_frame(img, lo, hi, (4, 6), resized=False)
    assert f.dtype == np.uint8 and f.shape == (4, 6, 3)
    assert f[0, :, 0].tolist() == [0, 0, 0, 255, 255, 255]
    g = slice_frame(img.astype(np.uint16) * 100, lo * 100, hi * 100, (4, 6), resized=False)
    assert np.array_equal(g, f)  # levels in the slice's own grey values
    r = slice_frame(img, lo, hi, (2, 4), resized=True)
    assert r.shape == (2, 4, 3) and r[:, 0].max() < 60 and r[:, -1].min() > 200
