"""Scenario "artefacts" (issue #27 item 8) and the suggested retouching (item 7), against the
simulator's truth masks: the default threshold fails measurably on the scenario, and the
suggestions find its grains, ghosts and halo losses (bench/bench_artefacts.py measures more)."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from grindstack import qc
from grindstack.geometry import warp_matrix_for_output
from grindstack.imaging import flatten_background, to_grey
from grindstack.imaging import invert as invert_grey
from grindstack.io import InputError, read_image
from grindstack.mesh import isosurface
from grindstack.params import SuggestParams
from grindstack.retouch import classify_mask_pixels
from grindstack.simulate import simulate_run
from grindstack.simulate.artefacts import ART_TOUCHING, artefact_masks
from grindstack.simulate.runs import block_distance, stray_grain_mask
from grindstack.simulate.truth import load_truth, truth_surface_mm
from grindstack.suggest import suggest, suggest_grains, suggestion_rgba, suggestion_sheet, write_suggestions
from grindstack.volume.threshold import auto_threshold

ART = dict(seed=7, n_slices=40, height=200, width=240, pixel_size_um=40.0, slice_spacing_um=40.0)


def _ideal_grey(run: Path) -> tuple[np.ndarray, np.ndarray]:
    """The default grey volume (red, inverted, 25 px flattening) in the ideal frame (the
    photos un-jittered by the truth: registration is not under test) and the block's inside."""
    truth = load_truth(run)
    ys, xs = np.mgrid[0:ART["height"], 0:ART["width"]].astype(np.float32)
    vol, inside = [], []
    for k, name in enumerate(truth["files"]):
        m = warp_matrix_for_output(truth["jitters"][k].inverse())
        grey = invert_grey(to_grey(read_image(run / "photos" / name), "red")).astype(np.float32)
        grey = ndimage.affine_transform(grey, [[m[1, 1], m[1, 0]], [m[0, 1], m[0, 0]]], [m[1, 2], m[0, 2]],
                                        order=1, mode="nearest")
        blk = block_distance(truth["block"], xs, ys, k)[0] > 6
        vol.append(flatten_background(np.where(blk, grey, np.median(grey[blk])), 25.0))
        inside.append(blk)
    return np.stack(vol), np.stack(inside)


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("sim") / "artefacts"
    simulate_run(out, split="none", image_format="png", scenario="artefacts", **ART)
    run = out / "whole"
    vol, inside = _ideal_grey(run)
    t = auto_threshold(vol[inside], "yen")
    fossil = np.load(run / "truth" / "fossil.npz")["fossil"]
    return {"run": run, "vol": vol, "t": t, "fossil": fossil, "truth": load_truth(run), **artefact_masks(run)}


def test_artefact_truth(artefacts):
    """The truth masks are what they say: halo losses are fossil, ghosts and grains are not;
    a quarter of the grains touch the fossil; the halo covers part of the fossil only."""
    a, truth = artefacts, artefacts["truth"]
    assert (a["halo_lost"] <= a["fossil"]).all() and not (a["ghost"] & a["fossil"]).any()
    assert not (a["grain"] & a["fossil"]).any() and not (a["ghost"] & a["grain"]).any()
    assert 0.2 < a["halo_lost"].sum() / a["fossil"].sum() < 0.6
    grains = truth["stray_grains"]
    touching = [g for g in grains if g["touching"]]
    assert len(touching) == round(ART_TOUCHING * len(grains)) >= 2
    assert all(1.5 <= g["radius_px"] <= 3.5 for g in grains)
    for g in touching:  # the disc meets the fossil's outline on its slice (the pixels within 2 px)
        k = g["slices"][0]
        disc = stray_grain_mask({**truth, "stray_grains": [g]}, k)
        assert (ndimage.binary_dilation(disc, np.ones((3, 3), bool), iterations=2) & a["fossil"][k]).any()
    assert truth["artefacts"]["voxels"] == {nm: int(a[nm].sum()) for nm in ("halo_lost", "ghost", "grain")}


def test_default_threshold_fails_on_artefacts(artefacts):
    """One threshold (the default, Yen on the flattened red) loses the halo's fossil, keeps
    the grains, and its mesh misses > 25 % of the true surface (measured: 36 %)."""
    a = artefacts
    above = a["vol"] > a["t"]
    assert above[a["halo_lost"]].mean() < 0.05
    assert above[a["grain"]].mean() > 0.8
    px = ART["pixel_size_um"] / 1000.0
    v, _ = isosurface(a["vol"], a["t"], (px, px, px), True)
    tv, _ = truth_surface_mm(a["run"])
    lost = (cKDTree(v).query(tv)[0] / px > 3).mean()
    assert lost > 0.25, lost


def test_suggestions_find_the_artefacts(artefacts):
    """Issue #27's figures: red covers >= 80 % of the grain and ghost voxels the threshold
    keeps and <= 5 % of the fossil; green (with the kept fossil) recovers >= 80 % of the
    halo-lost fossil (measured: 90 %, 2.3 %, 81.4 %)."""
    a = artefacts
    above = a["vol"] > a["t"]
    red, green = suggest(a["vol"], a["t"])
    junk = (a["grain"] | a["ghost"]) & above
    assert red[junk].mean() >= 0.8
    assert red[a["fossil"]].mean() <= 0.05
    assert ((above & ~red) | green)[a["halo_lost"]].mean() >= 0.8


def test_grain_is_brief_blob_not_continuing_structure():
    """A small blob on one slice is a grain; a rod of the same section through every slice is not."""
    above = np.zeros((7, 30, 30), bool)
    above[3, 5:8, 5:8] = True  # grain
    above[:, 20:23, 20:23] = True  # continues: fossil
    red = suggest_grains(above, SuggestParams())
    assert red[3, 5:8, 5:8].all() and not red[:, 18:25, 18:25].any()


def test_suggestion_pngs_are_retouch_colours(tmp_path):
    """The paint layers read back as exactly the retouch reader's erase and brighten."""
    red = np.zeros((2, 8, 9), bool)
    green = np.zeros_like(red)
    red[0, 1:3, 1:3] = True
    green[0, 5:7, 4:8] = True
    counts = write_suggestions(["a", "b"], red, green, tmp_path / "suggest")
    assert counts["slices"] == {"a": {"red_px": 4, "green_px": 8}} and not (tmp_path / "suggest" / "b.png").exists()
    erase, brighten, unknown = classify_mask_pixels(read_image(tmp_path / "suggest" / "a.png", keep_alpha=True))
    assert (erase == red[0]).all() and (brighten == green[0]).all() and not unknown.any()
    assert (suggestion_rgba(red[1], green[1])[..., 3] == 0).all()
    with pytest.raises(InputError, match="retouch folder"):
        write_suggestions(["a"], red, green, tmp_path / "retouch" / "demo_part")


def test_qc_report_lists_the_suggestions(tmp_path):
    """qc.html shows the counts and the thumbnail sheet; a hostile specimen name stays text."""
    red = np.zeros((3, 20, 30), bool)
    green = np.zeros_like(red)
    red[1, 2:4, 2:4] = True
    green[2, 10:12, 5:15] = True
    names = ["s1", "s2", "s3"]
    counts = write_suggestions(names, red, green, tmp_path / "sp" / "suggest")
    (tmp_path / "sp" / "suggest.json").write_text(json.dumps(counts))
    picked = suggestion_sheet(np.zeros(red.shape, np.float32), red, green, names, counts, tmp_path / "sp" / "sheet.png")
    assert picked == ["s2", "s3"]
    hostile = "<script>x</script>"
    s = qc.specimen_summary(hostile, {}, {"suggest": tmp_path / "sp" / "sheet.png"})
    s["suggest"] = qc.suggest_summary(tmp_path / "sp" / "suggest.json")
    assert (s["suggest"]["slices"], s["suggest"]["red_px"], s["suggest"]["green_px"]) == (2, 4, 20)
    qc.write_report([s], tmp_path / "qc.html")
    page = (tmp_path / "qc.html").read_text()
    assert "suggested retouching: 2 slices, 4 px red (grains, ghosts), 20 px green" in page
    assert "data:image/png;base64," in page and "<script>x" not in page
