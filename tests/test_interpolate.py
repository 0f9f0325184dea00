"""Key-slice interpolation of masks (grindstack.interpolate, retouch.KeyMasks): analytic shapes
known on every slice, the matching of pieces, and the volume built from interpolated masks."""

import json

import numpy as np
import pytest
from skimage.metrics import hausdorff_distance
from skimage.segmentation import find_boundaries

from grindstack.interpolate import interpolate_stack, mask_at, match_pieces, prepare_pair, signed_distance
from grindstack.io import read_volume_tiff, write_image
from grindstack.params import VolumeParams
from grindstack.retouch import BRIGHTEN_OUTLINE, ERASE_OUTLINE, KeyMasks, template_image
from grindstack.volume.build import build_volume

H, W = 80, 160
YY, XX = np.mgrid[0:H, 0:W]


def _disc(cy, cx, r):
    return (YY - cy) ** 2 + (XX - cx) ** 2 <= r * r


def _ellipse(cy, cx, ry, rx):
    return ((YY - cy) / ry) ** 2 + ((XX - cx) / rx) ** 2 <= 1


def _truth(z):
    """A disc whose radius grows linearly (6 px at slice 10, 14 px at 20) and an ellipse 8 px
    wide that moves 24 px (3x its width) from slice 10 to 20: it never overlaps itself."""
    return _disc(40, 30, 6 + 0.8 * (z - 10)) | _ellipse(40, 80 + 2.4 * (z - 10), 12, 4)


def _outline_distance(a, b):
    """Symmetric Hausdorff distance (px) between the outlines (inner boundary pixels) of two masks."""
    return hausdorff_distance(find_boundaries(a, mode="inner"), find_boundaries(b, mode="inner"))


def test_a_structure_painted_on_slices_10_and_20_gets_masks_within_1px_of_its_true_outline_on_11_to_19():
    keys = {10: _truth(10), 20: _truth(20)}
    assert not (_ellipse(40, 80, 12, 4) & _ellipse(40, 104, 12, 4)).any()  # the piece has moved clean off itself
    got = interpolate_stack(keys, range(5, 26))
    assert sorted(got) == list(range(10, 21))  # nothing before the first key or after the last
    assert got[10] is not None and (got[10] == keys[10]).all() and (got[20] == keys[20]).all()
    worst = max(_outline_distance(got[z], _truth(z)) for z in range(11, 20))
    assert worst <= 1.0
    # the moving ellipse is carried: its centroid follows the truth's within half a pixel
    for z in range(11, 20):
        cols = XX[got[z] & (XX > 60)]
        assert abs(cols.mean() - (80 + 2.4 * (z - 10))) < 0.5
    # plain signed-distance blending (no moving frame) loses it halfway: the test can tell
    naive = (signed_distance(keys[10]) + signed_distance(keys[20])) / 2 > 0
    assert not (naive & (XX > 60)).any()


def test_pieces_are_matched_by_overlap_then_by_nearest_centroid_each_keeping_its_partner():
    # two discs of radius 4, 40 px apart, both moving 20 px to the right (5x their radius)
    a = _disc(20, 30, 4) | _disc(60, 30, 4)
    b = _disc(20, 50, 4) | _disc(60, 50, 4)
    assert match_pieces(a, b) == [([1], [1]), ([2], [2])]
    mid = mask_at(prepare_pair(a, b), 0.5)
    assert _outline_distance(mid, _disc(20, 40, 4) | _disc(60, 40, 4)) <= 1.0
    # farther than reach x the diameter (4 x 8 px): not paired; each shrinks away halfway
    far = _disc(20, 150, 4)
    assert match_pieces(_disc(20, 30, 4), far) == [([1], []), ([], [1])]


def test_a_piece_that_splits_stays_one_group_and_one_that_appears_grows_from_the_middle():
    a = _ellipse(40, 60, 10, 30)
    b = _disc(40, 40, 9) | _disc(40, 80, 9) | _disc(10, 140, 5)  # the ellipse splits; a disc appears far off
    groups = match_pieces(a, b)
    assert groups == [([1], [2, 3]), ([], [1])]
    pair = prepare_pair(a, b)
    assert pair.counts() == {"matched": 1, "ends": 0, "starts": 1}
    assert (mask_at(pair, 0) == a).all() and (mask_at(pair, 1) == b).all()
    areas = [int((mask_at(pair, t) & (XX > 120)).sum()) for t in (0.25, 0.5, 0.6, 0.8, 1.0)]
    assert areas[0] == areas[1] == 0 and 0 < areas[2] < areas[3] < areas[4] == _disc(10, 140, 5).sum()
    # the split is a blend of the two: midway it lies within both keys' hull and covers the centre
    half = mask_at(pair, 0.5)
    assert half[40, 40] and half[40, 80] and (half & ~(a | b)).sum() <= 0.2 * half.sum()


def _key_files(folder, names, paint):
    folder.mkdir(parents=True, exist_ok=True)
    for i, (red, green) in paint.items():
        img = np.zeros((H, W, 3), np.uint8)
        img[red, 0] = 255
        img[green, 1] = 255
        write_image(folder / f"{names[i]}.png", img)
    return {names[i]: folder / f"{names[i]}.png" for i in paint}


def test_key_masks_interpolate_red_and_green_separately_and_keep_every_painted_slice(tmp_path):
    names = [f"s{i:02d}" for i in range(25)]
    red = {10: _disc(40, 30, 6), 20: _disc(40, 30, 14)}
    green = {10: _ellipse(40, 80, 12, 4), 20: _ellipse(40, 104, 12, 4)}
    masks = _key_files(tmp_path / "keys", names, {i: (red[i], green[i]) for i in (10, 20)}
                       | {14: (np.zeros((H, W), bool), _disc(10, 10, 3))})  # a painted slice in between
    keys = KeyMasks(masks, {n: i for i, n in enumerate(names)}, (H, W), interpolate=True)
    erase, brighten, interpolated = keys.layer(names[12])
    assert interpolated and keys.interval(names[12]) == (names[10], names[14])
    assert (erase & (XX > 60)).sum() == 0 and (brighten & (XX < 60)).sum() == 0  # colours stay apart
    erase, brighten, interpolated = keys.layer(names[14])
    assert not interpolated and not erase.any() and (brighten == _disc(10, 10, 3)).all()  # never overwritten
    erase, brighten, _ = keys.layer(names[18])  # between 14 (no red) and 20: red grows from the middle
    assert 0 < erase.sum() < red[20].sum()
    assert keys.layer(names[5]) is None and keys.layer(names[22]) is None
    assert KeyMasks(masks, {n: i for i, n in enumerate(names)}, (H, W)).layer(names[12]) is None


def test_the_volume_is_brightened_on_the_slices_between_two_green_key_masks(tmp_path):
    n, h, w = 13, 30, 40
    yy, xx = np.mgrid[0:h, 0:w]
    names = [f"slice_{i:04d}" for i in range(n)]
    paths = []
    for name in names:
        paths.append(tmp_path / "slices" / f"{name}.png")
        write_image(paths[-1], np.full((h, w, 3), 200, np.uint8))  # matrix only: grey 55 after inversion
    folder = tmp_path / "retouch"
    folder.mkdir()
    for i, cx in ((2, 8), (10, 28)):  # a 6 px bar moving 20 px (more than 3x its width)
        img = np.zeros((h, w, 3), np.uint8)
        img[(abs(xx - cx) <= 3) & (abs(yy - 15) <= 8), 1] = 255
        write_image(folder / f"{names[i]}.png", img)
    masks = {names[i]: folder / f"{names[i]}.png" for i in (2, 10)}
    tif, js = tmp_path / "v.tif", tmp_path / "v.json"
    params = VolumeParams(channel="red", invert=True, xy_factor=1, z_factor=1, flatten_sigma_px=0)
    build_volume(paths, tif, tmp_path / "v.nrrd", js, params, pixel_size_um=10, slice_spacing_um=10, masks=masks,
                 interpolate=True)
    vol, _ = read_volume_tiff(tif)
    for z in range(n):
        bright = vol[z] == 255
        if z < 2 or z > 10:
            assert not bright.any()
        else:
            cx = 8 + 2.5 * (z - 2)
            assert abs(xx[bright].mean() - cx) <= 0.5 and bright.sum() == pytest.approx(7 * 17, abs=17)
    info = json.loads(js.read_text())
    assert info["n_interpolated"] == 7 and info["interpolate"] is True and info["n_masks"] == 2


def test_templates_outline_key_masks_solid_and_interpolated_ones_dashed():
    rgb = np.full((40, 40, 3), 128, np.uint8)
    sq = np.zeros((40, 40), bool)
    sq[10:30, 10:30] = True
    none = np.zeros_like(sq)
    solid = template_image(rgb, none, marks=(sq, none, False))
    dashed = template_image(rgb, none, marks=(none, sq, True))
    edge = find_boundaries(sq, mode="inner")
    assert (solid[edge] == ERASE_OUTLINE).all(axis=1).all()
    on = (dashed[edge] == BRIGHTEN_OUTLINE).all(axis=1)
    assert 0.3 < on.mean() < 0.7 and not (dashed[~edge] != 128).any()
