"""segment.method trained through the workflow on the smallest simulated stack: strokes on 3
slices painted from the simulator's truth, the mesh against the true surface, and the rerun
after editing one stroke file (exact job sets from `snakemake -n`)."""

import json
import re

import numpy as np
import pytest
from scipy import ndimage
from workflow_run import smk

pytestmark = pytest.mark.slow

CONFIG = """specimens: config/specimens.tsv
simulate:
  seg:
    seed: 7
    n_slices: 14
    height: 200
    width: 240
    pixel_size_um: 40.0
    slice_spacing_um: 50.0
    split: none
    image_format: bmp
scale:
  slab_slices: 7
"""
SHEET = "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\tsegment\n" \
        "seg_whole\tresults/simulated/seg/whole/photos\t50\t40\ttrained\n"
STROKED = (2, 7, 12)
MESH = "results/seg_whole/mesh/whole.ply"


def _registered_truth(run_dir, crop):
    """The simulator's fossil and stray grains in the registered, cropped frame, per slice."""
    from grindstack.geometry import warp_matrix_for_output
    from grindstack.simulate.runs import stray_grain_mask
    from grindstack.simulate.truth import load_truth

    truth = load_truth(run_dir)
    x0, y0, x1, y1 = crop
    m = warp_matrix_for_output(truth["jitters"][0], x0, y0)
    rc, off = np.array([[m[1, 1], m[1, 0]], [m[0, 1], m[0, 0]]]), np.array([m[1, 2], m[0, 2]])

    def reg(a):
        return ndimage.affine_transform(a.astype(np.float32), rc, off, output_shape=(y1 - y0, x1 - x0), order=1) > 0.5
    names = [p.split(".")[0] for p in truth["files"]]
    return names, [reg(truth["fossil"][k]) for k in range(len(names))], \
        [reg(stray_grain_mask(truth, k)) for k in range(len(names))]


def _paint(fossil, grains):
    """Strokes as a user paints them: green along the fossil a px inside its outline (the thin
    shell too: thin parts need strokes), red lines hugging its outline a few px out, red on
    the grains and on far matrix."""
    h, w = fossil.shape
    rows = (np.arange(h)[:, None] % 10) < 3
    green = ndimage.binary_erosion(fossil, iterations=1)
    ring = ndimage.binary_dilation(fossil, iterations=4) & ~ndimage.binary_dilation(fossil, iterations=2)
    far = ~ndimage.binary_dilation(fossil, iterations=15) & rows & ((np.arange(w)[None, :] % 20) < 4)
    red = (ring & ((np.arange(w)[None, :] % 12) < 6)) | ndimage.binary_dilation(grains, iterations=1) | far
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[red & ~fossil] = (255, 0, 0)
    rgb[green] = (0, 255, 0)
    return rgb


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    from grindstack.io import write_image

    d = tmp_path_factory.mktemp("seg")
    (d / "config").mkdir()
    (d / "config" / "config.yaml").write_text(CONFIG)
    (d / "config" / "specimens.tsv").write_text(SHEET)
    smk(d, "--cores", "2", "results/seg_whole/registered/crop.json")
    c = json.loads((d / "results" / "seg_whole" / "registered" / "crop.json").read_text())
    crop = (c["x0"], c["y0"], c["x1"], c["y1"])
    names, fossil, grains = _registered_truth(d / "results" / "simulated" / "seg" / "whole", crop)
    (d / "retouch" / "seg_whole").mkdir(parents=True)
    for k in STROKED:
        write_image(d / "retouch" / "seg_whole" / f"{names[k]}.png", _paint(fossil[k], grains[k]))
    smk(d, "--cores", "2", MESH, "results/seg_whole/threshold/threshold.json")
    return d, crop, names


def test_trained_mesh_lies_on_the_truth(trained_run):
    from grindstack.mesh import point_surface_distances
    from grindstack.meshio import read_mesh
    from grindstack.simulate.truth import truth_surface_mm

    d, crop, _ = trained_run
    res = d / "results" / "seg_whole"
    train = json.loads((res / "segment" / "train.json").read_text())
    assert len(train["stroked_slices"]) == 3 and set(train["loso_accuracy"]["per_class"]) == {"matrix", "fossil"}
    assert len(train["feature_importances"]) == train["n_features"] and train["class_counts"]["fossil"] > 0
    assert json.loads((res / "threshold" / "threshold.json").read_text())["threshold"] == 128
    vt, ft = truth_surface_mm(d / "results" / "simulated" / "seg" / "whole", crop)
    vm, fm = read_mesh(res / "mesh" / "whole.ply")
    d_mt = point_surface_distances(vm, vt, ft) / 0.04
    d_tm = point_surface_distances(vt, vm, fm) / 0.04
    print("mesh->truth mean", d_mt.mean(), "truth->mesh mean", d_tm.mean(), "share > 3 px", (d_tm > 3).mean())
    # measured: 0.56 / 0.57 px, 0.9 % of the true surface farther than 3 px
    assert d_mt.mean() < 0.75 and d_tm.mean() < 0.75 and (d_tm > 3).mean() < 0.015, (d_mt.mean(), d_tm.mean())


def test_editing_one_stroke_file_reruns_train_predict_and_downstream_only(trained_run):
    d, _, names = trained_run
    mask = d / "retouch" / "seg_whole" / f"{names[STROKED[0]]}.png"
    from grindstack.io import read_image, write_image

    img = read_image(mask)
    before = img.copy()
    img[0:3, 0:3] = 0  # a few red pixels rubbed out
    write_image(mask, img)
    try:
        r = smk(d, MESH, "-n", "--quiet", "rules")  # the target first: --quiet takes several values
        out = r.stdout + r.stderr
        jobs = {m.group(1): int(m.group(2)) for m in re.finditer(r"^(\w+)\s+(\d+)$", out, re.M)
                if m.group(1) != "total"}
        # the model changes: every slab of the specimen is predicted again; no registration
        assert jobs == {"segment_train": 1, "volume_slab": 2, "volume": 1, "threshold": 1, "mesh": 1}, jobs
    finally:
        write_image(mask, before)
