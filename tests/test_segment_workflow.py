"""segment.method trained through the workflow on the smallest simulated artefact stack
(scenario ``artefacts``: halo, ghosts, pyrite grains; issue #27): strokes on 3 slices painted
from the simulator's truth as README "Fossil from matrix" asks, the mesh against the true
surface beside the threshold-only mesh of the same photos, and the rerun after editing one
stroke file (exact job sets from `snakemake -n`). The same workflow run holds a colour
block-face stack (``bf``, scenario ``blockface``: no fiducial corner, registered by intensity)
whose defaults stop at the threshold gate."""

import json
import re

import numpy as np
import pytest
from scipy import ndimage
from skimage.morphology import skeletonize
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
    scenario: artefacts
  bf:
    seed: 7
    n_slices: 14
    height: 200
    width: 240
    pixel_size_um: 40.0
    slice_spacing_um: 50.0
    split: none
    image_format: bmp
    scenario: blockface
scale:
  slab_slices: 7
"""
RAW = "results/simulated/seg/whole/photos"
SHEET = "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\tsegment\n" \
        f"seg_whole\t{RAW}\t50\t40\ttrained\nthr_whole\t{RAW}\t50\t40\tthreshold\n" \
        "bf_whole\tresults/simulated/bf/whole/photos\t50\t40\ttrained\n"
MESH = "results/seg_whole/mesh/whole.ply"
BF_MESH = "results/bf_whole/mesh/whole.ply"
BF_STROKED = (2, 7, 12)


def _registered_truth(run_dir, crop, artefacts=True):
    """The simulator's fossil and (``artefacts``: scenario ``artefacts`` only) its grains and
    ghosts (one mask) in the registered, cropped frame, per slice."""
    from grindstack.geometry import warp_matrix_for_output
    from grindstack.simulate.artefacts import artefact_masks
    from grindstack.simulate.truth import load_truth

    truth = load_truth(run_dir)
    x0, y0, x1, y1 = crop
    m = warp_matrix_for_output(truth["jitters"][0], x0, y0)
    rc, off = np.array([[m[1, 1], m[1, 0]], [m[0, 1], m[0, 0]]]), np.array([m[1, 2], m[0, 2]])

    def reg(a):
        return ndimage.affine_transform(a.astype(np.float32), rc, off, output_shape=(y1 - y0, x1 - x0), order=1) > 0.5
    names = [p.split(".")[0] for p in truth["files"]]
    fossil = [reg(truth["fossil"][k]) for k in range(len(names))]
    if not artefacts:
        return names, fossil, None
    art = artefact_masks(run_dir)
    return names, fossil, [reg(art["grain"][k] | art["ghost"][k]) for k in range(len(names))]


def _stroked(fossil, junk):
    """The 3 slices a careful user strokes: spread over the fossil, one moved onto the nearest
    slice that shows grains or ghosts when none does (README: paint on grains and ghosts)."""
    zs = [k for k, f in enumerate(fossil) if f.any()]
    stroked = [zs[len(zs) // 6], zs[len(zs) // 2], zs[(5 * len(zs)) // 6]]
    with_junk = [k for k, j in enumerate(junk) if j.sum() >= 10]
    if with_junk and not any(junk[k].sum() >= 10 for k in stroked):
        j, k = min(((j, k) for j in range(3) for k in with_junk), key=lambda t: abs(stroked[t[0]] - t[1]))
        stroked[j] = k
    return tuple(sorted(stroked))


def _paint(fossil, junk):
    """Strokes as README "Fossil from matrix" asks: green traced along the middle of the fossil
    (its skeleton: the thin shell too) and inside its thick parts, red hugging its outline
    2-3 px outside it, over the grains and ghosts, and a grid of short red strokes on far matrix."""
    h, w = fossil.shape
    rows = (np.arange(h)[:, None] % 6) < 3
    green = skeletonize(fossil) | ndimage.binary_erosion(fossil, iterations=1)
    ring = ndimage.binary_dilation(fossil, iterations=3) & ~ndimage.binary_dilation(fossil, iterations=1)
    far = ~ndimage.binary_dilation(fossil, iterations=15) & rows & ((np.arange(w)[None, :] % 8) < 4)
    red = (ring | ndimage.binary_dilation(junk) | far) & ~fossil
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[red] = (255, 0, 0)
    rgb[green] = (0, 255, 0)
    return rgb


def _lines(shape, step, width, angle_deg):
    """Bool stripes ``width`` px wide every ``step`` px, at ``angle_deg`` from the rows."""
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    t = np.radians(angle_deg)
    return ((xx * np.sin(t) + yy * np.cos(t)) % step) < width


def _paint_blockface(fossil):
    """Strokes as a user paints them on a block-face slice, never the whole specimen: green
    dashes along the inside of its outline (2-4 px in) and diagonal scribbles across its core
    (6 px in and more), red dashes along the outside (2-5 px out) and diagonal scribbles over
    everything 8 px out and more (the clear embedding, the dark stage around the block, the
    numbered card). About a fifth of the specimen's pixels are green."""
    edge_in = ndimage.binary_erosion(fossil, iterations=2) & ~ndimage.binary_erosion(fossil, iterations=4)
    green = (edge_in & _lines(fossil.shape, 14, 9, 90)) | (ndimage.binary_erosion(fossil, iterations=6)
                                                          & _lines(fossil.shape, 16, 3, 30))
    ring = ndimage.binary_dilation(fossil, iterations=5) & ~ndimage.binary_dilation(fossil, iterations=2)
    far = ~ndimage.binary_dilation(fossil, iterations=8)
    red = (ring & _lines(fossil.shape, 14, 9, 90)) | (far & _lines(fossil.shape, 22, 3, -40))
    rgb = np.zeros((*fossil.shape, 3), np.uint8)
    rgb[red] = (255, 0, 0)
    rgb[green] = (0, 255, 0)
    return rgb


def _crop(d, sp):
    c = json.loads((d / "results" / sp / "registered" / "crop.json").read_text())
    return c["x0"], c["y0"], c["x1"], c["y1"]


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """Both stacks in one workflow run: registered, strokes painted on 3 slices of each trained
    specimen, then volume, threshold and mesh."""
    from grindstack.io import write_image

    d = tmp_path_factory.mktemp("seg")
    (d / "config").mkdir()
    (d / "config" / "config.yaml").write_text(CONFIG)
    (d / "config" / "specimens.tsv").write_text(SHEET)
    smk(d, "--cores", "2", "results/seg_whole/registered/crop.json", "results/bf_whole/registered/crop.json")
    crop = _crop(d, "seg_whole")
    names, fossil, junk = _registered_truth(d / "results" / "simulated" / "seg" / "whole", crop)
    (d / "retouch" / "seg_whole").mkdir(parents=True)
    stroked = _stroked(fossil, junk)
    for k in stroked:
        write_image(d / "retouch" / "seg_whole" / f"{names[k]}.png", _paint(fossil[k], junk[k]))
    bf_names, bf_fossil, _ = _registered_truth(d / "results" / "simulated" / "bf" / "whole", _crop(d, "bf_whole"),
                                               artefacts=False)
    (d / "retouch" / "bf_whole").mkdir(parents=True)
    for k in BF_STROKED:
        write_image(d / "retouch" / "bf_whole" / f"{bf_names[k]}.png", _paint_blockface(bf_fossil[k]))
    smk(d, "--cores", "2", MESH, "results/seg_whole/threshold/threshold.json", "results/thr_whole/mesh/whole.ply",
        BF_MESH, "results/bf_whole/threshold/threshold.json")
    return d, crop, [names[k] for k in stroked]


def _scores(d, crop, specimen):
    """Mean distances (px) mesh -> truth and truth -> mesh, and the share of the true surface
    farther than 3 px from the mesh."""
    from grindstack.mesh import point_surface_distances
    from grindstack.meshio import read_mesh
    from grindstack.simulate.truth import truth_surface_mm

    vt, ft = truth_surface_mm(d / "results" / "simulated" / "seg" / "whole", crop)
    vm, fm = read_mesh(d / "results" / specimen / "mesh" / "whole.ply")
    d_mt = point_surface_distances(vm, vt, ft) / 0.04
    d_tm = point_surface_distances(vt, vm, fm) / 0.04
    return float(d_mt.mean()), float(d_tm.mean()), float((d_tm > 3).mean())


def test_trained_mesh_lies_on_the_truth_where_threshold_only_fails(trained_run):
    d, crop, stroked = trained_run
    res = d / "results" / "seg_whole"
    train = json.loads((res / "segment" / "train.json").read_text())
    assert train["stroked_slices"] == stroked and set(train["loso_accuracy"]["per_class"]) == {"matrix", "fossil"}
    assert len(train["feature_importances"]) == train["n_features"] and train["class_counts"]["fossil"] > 0
    assert json.loads((res / "threshold" / "threshold.json").read_text())["threshold"] == 128
    trained, thr = _scores(d, crop, "seg_whole"), _scores(d, crop, "thr_whole")
    print("mesh->truth, truth->mesh (px), share > 3 px: trained", trained, "threshold only", thr)
    # measured (strokes on slice_0003, 0008, 0012): trained 0.42 / 0.40 px, 0.09 % of the true surface farther
    # than 3 px; threshold only (defaults) 0.59 / 4.85 px, 35 % (the halo's fossil lost)
    assert trained[0] < 0.75 and trained[1] < 0.75 and trained[2] < 0.01, trained
    assert thr[1] > trained[1] + 0.5 and thr[2] > 0.05, (thr, trained)  # one threshold fails measurably


def test_blockface_defaults_stop_at_the_threshold_gate_and_strokes_on_3_slices_give_a_sane_mesh(trained_run,
                                                                                                   tmp_path):
    """The colour block-face stack (pink specimen in a clear block, no fiducial corner): its
    grey volume at the defaults stops at the threshold gate (measured: 59.7 % of the voxels above
    Yen's 108, no fossil mode); strokes on 3 slices give one watertight body on the true surface
    (the issue's trained figures: <= 0.75 px both ways, <= 1 % of the true surface lost;
    measured 0.30 / 0.30 px, 0 %) with the truth's volume (within 3 %, about 0.15 px of
    shrinking or swelling all round on this body; measured -0.6 %)."""
    from grindstack.fidelity import compare_surfaces
    from grindstack.io import registered_stack
    from grindstack.mesh import face_area_volume
    from grindstack.meshio import read_mesh
    from grindstack.params import ThresholdParams, VolumeParams
    from grindstack.qc import QCError
    from grindstack.simulate.truth import truth_surface_mm
    from grindstack.volume import choose_threshold, resampling_maps
    from grindstack.volume.build import build_volume

    d = trained_run[0]
    res = d / "results" / "bf_whole"
    assert json.loads((res / "registered" / "crop.json").read_text())["method"] == "intensity"
    # the defaults on this very stack (what `segment: threshold` makes of its registered slices)
    reg = res / "registered"
    paths, _, dropped = registered_stack(reg / "slices", reg / "transforms.tsv")
    build_volume(paths, tmp_path / "v.tif", tmp_path / "v.nrrd", tmp_path / "v.json", VolumeParams(),
                 pixel_size_um=40.0, slice_spacing_um=50.0, dropped_positions=dropped,
                 warps=resampling_maps(reg / "transforms.tsv", reg / "crop.json"))
    with pytest.raises(QCError, match=r"of the voxels lie above the threshold .*sheet column threshold"):
        choose_threshold(tmp_path / "v.tif", tmp_path / "t.json", tmp_path / "h.png", tmp_path / "c.png",
                         ThresholdParams(), specimen="bf_whole")
    # trained from the strokes: the probability volume passes the gate at 128, one body on the truth
    train = json.loads((res / "segment" / "train.json").read_text())
    assert len(train["stroked_slices"]) == 3
    thr = json.loads((res / "threshold" / "threshold.json").read_text())
    assert thr["threshold"] == 128 and all(c["level"] == "ok" for c in thr["qc"]), thr["qc"]
    stats = json.loads((res / "mesh" / "whole_stats.json").read_text())
    assert stats["watertight"], stats
    vt, ft = truth_surface_mm(d / "results" / "simulated" / "bf" / "whole", _crop(d, "bf_whole"))
    vm, fm = read_mesh(res / "mesh" / "whole.ply")
    fig = compare_surfaces(vm, fm, vt, ft, 0.04)
    mt, tm = fig["mesh_to_truth"], fig["truth_to_mesh"]
    vol_m, vol_t = face_area_volume(vm, fm)[1].sum(), face_area_volume(vt, ft)[1].sum()
    print("blockface: mesh->truth", mt["mean_px"], "truth->mesh", tm["mean_px"], "lost", tm["far_share"],
          "volume", vol_m, "truth", vol_t)
    assert mt["mean_px"] <= 0.75 and tm["mean_px"] <= 0.75 and tm["far_share"] <= 0.01, (mt, tm)
    # one body: any other piece is a sliver on its outline (none here; 0.2 % of the area on the
    # 320x256x24 stack of tests/test_qc.py), never matrix far from the specimen
    body = fig["components"][0]["area_mm2"] / mt["area_mm2"]
    assert fig["far_pieces"] == 0 and body >= 0.99 and abs(vol_m / vol_t - 1) <= 0.03, (body, vol_m, vol_t)


def test_editing_one_stroke_file_reruns_train_predict_and_downstream_only(trained_run):
    d, _, stroked = trained_run
    mask = d / "retouch" / "seg_whole" / f"{stroked[0]}.png"
    from grindstack.io import read_image, write_image

    img = read_image(mask)
    before = img.copy()
    img[0:3, 0:3] = 0  # a few red pixels rubbed out
    write_image(mask, img)
    try:
        # both trained specimens' meshes asked for (the targets first: --quiet takes several values)
        r = smk(d, MESH, BF_MESH, "-n", "--quiet", "rules")
        out = r.stdout + r.stderr
        jobs = {m.group(1): int(m.group(2)) for m in re.finditer(r"^(\w+)\s+(\d+)$", out, re.M)
                if m.group(1) != "total"}
        # the model changes: every slab of the specimen is predicted again; no registration, and
        # nothing of the other specimen (its jobs would double these counts)
        assert jobs == {"segment_train": 1, "volume_slab": 2, "volume": 1, "threshold": 1, "mesh": 1}, jobs
    finally:
        write_image(mask, before)
