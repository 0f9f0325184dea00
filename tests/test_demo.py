"""The built-in demo's shipped retouch masks (retouch/demo_part/) match the simulator's
truth and do their job: the stray grains are erased and the fossil lost in the reduction
halo is restored."""

import csv
from pathlib import Path

import numpy as np
import pytest
import yaml

from grindstack import config as gcfg
from grindstack import io
from grindstack.params import RegisterParams, VolumeParams
from grindstack.register.specimen import register_specimen
from grindstack.retouch import find_masks
from grindstack.simulate import simulate_run
from grindstack.simulate.runs import halo_mask, stray_grain_mask
from grindstack.simulate.truth import load_truth, truth_retouch_masks
from grindstack.volume.build import build_volume
from grindstack.volume.threshold import auto_threshold

REPO = Path(__file__).resolve().parents[1]

# End to end (the demo simulated and registered at full size): `pytest -m 'not slow'` skips it,
# `make test` runs it.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    cfg = gcfg.validate_config(yaml.safe_load((REPO / "config" / "config.yaml").read_text()),
                               REPO / "workflow" / "schemas" / "config.schema.yaml")
    sheet = gcfg.load_sheet(REPO / "config" / "specimens.tsv", REPO / "workflow" / "schemas" / "specimens.schema.yaml")
    par = gcfg.specimen_params(cfg, sheet["demo_part"])
    d = tmp_path_factory.mktemp("demo")
    simulate_run(d / "sim", **cfg["simulate"]["demo"])
    slices = io.discover_slices(d / "sim" / "part" / "photos", order="ascending", allow_gaps=False)
    reg = d / "reg"
    register_specimen(slices, reg / "slices", transforms_tsv=reg / "transforms.tsv", crop_json=reg / "crop.json",
                      drift_png=reg / "drift.png", residual_png=reg / "residual.png", threads=2,
                      params=RegisterParams.from_dict(par["register"]))
    return {"dir": d, "par": par, "run": d / "sim" / "part", "reg": reg}


def test_shipped_masks_match_the_truth(demo):
    crop = demo["par"]["register"]["crop"]
    expected = truth_retouch_masks(demo["run"], crop)
    shipped = sorted((REPO / "retouch" / "demo_part").glob("*.png"))
    assert expected, "the simulator's truth gives no retouch masks for the demo"
    assert [p.stem for p in shipped] == sorted(expected)
    for p in shipped:
        assert np.array_equal(io.read_image(p), expected[p.stem]), p.name


def _volume(demo, masks, name):
    paths, names, dropped = io.registered_stack(demo["reg"] / "slices", demo["reg"] / "transforms.tsv")
    out = demo["dir"] / name
    v = demo["par"]["volume"]
    build_volume(paths, out / "v.tif", out / "v.nrrd", out / "v.json", VolumeParams.from_dict(v),
                 pixel_size_um=40, slice_spacing_um=40, dropped_positions=dropped, masks=masks)
    return io.read_volume_tiff(out / "v.tif")[0], names


def test_demo_masks_erase_grains_and_restore_halo(demo):
    paths, names, _ = io.registered_stack(demo["reg"] / "slices", demo["reg"] / "transforms.tsv")
    hw = io.read_image(paths[0]).shape[:2]
    masks = find_masks(REPO / "retouch" / "demo_part", names, hw)
    raw, _ = _volume(demo, {}, "raw")
    fixed, _ = _volume(demo, masks, "fixed")
    truth = load_truth(demo["run"])
    expected = truth_retouch_masks(demo["run"], demo["par"]["register"]["crop"], grain_dilate_px=0)
    grains = np.zeros(raw.shape, bool)
    halo_fossil = np.zeros(raw.shape, bool)
    for k, name in enumerate(names):
        if name in expected:
            grains[k] = expected[name][..., 0] == 255
            halo_fossil[k] = expected[name][..., 1] == 255
    assert grains.sum() > 20 and halo_fossil.sum() > 1000
    assert any(stray_grain_mask(truth, k).any() for k in range(len(names)))
    assert any(halo_mask(truth, k).any() for k in range(len(names)))
    thr = auto_threshold(raw, "yen")  # the workflow's automatic threshold
    # grains read as fossil before retouching (that is why they must be erased) ...
    assert (raw[grains] > thr).mean() > 0.5
    # ... and are matrix after; the halo's fossil is mostly lost before and all restored after
    assert (fixed[grains] > thr).mean() == 0
    assert (raw[halo_fossil] > thr).mean() < 0.6
    assert (fixed[halo_fossil] > thr).mean() == 1.0
    untouched = ~(grains | halo_fossil)
    with open(demo["reg"] / "transforms.tsv") as fh:
        assert len(list(csv.DictReader(fh, delimiter="\t"))) == raw.shape[0]
    # elsewhere the segmentation is unchanged (flattening lets a mask shift the grey levels
    # near it slightly, so compare what is fossil, not the exact grey values)
    assert ((raw[untouched] > thr) != (fixed[untouched] > thr)).mean() < 0.001
