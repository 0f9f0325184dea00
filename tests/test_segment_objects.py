"""segment.objects: an object painted in a third stroke colour becomes its own reconstruction
(class probability volume, mesh near its true place, turntable colour, objects.glb) on a
tiny stack, without the workflow; its errors (no strokes, colours the convention cannot tell
apart, a name of a dissection)."""

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage as ndi
from skimage.segmentation import find_boundaries

from grindstack.io import InputError, read_image, write_image
from grindstack.mesh import isosurface
from grindstack.meshio import export_mesh, read_glb
from grindstack.omezarr import read_slab
from grindstack.palette import hex_to_linear
from grindstack.params import SegmentParams, VolumeParams
from grindstack.project import Project
from grindstack.retouch import KeyMasks, check_object_colours, load_strokes, write_templates
from grindstack.segment import train_from_strokes
from grindstack.segment.model import check_classes
from grindstack.viewer import write_specimen_objects
from grindstack.volume import build_volume_slab

SCHEMAS = Path(__file__).resolve().parents[1] / "workflow" / "schemas"

N, H, W = 6, 60, 96
TOOTH, BLUE = (36.0, 74.0, 9.0), "#0000FF"  # the object: a disc (row, col, radius px) through the stack
SHEET = "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\tsegment\nsp\tslices\t10\t10\ttrained\n"
CONFIG = {"segment": {"method": "trained", "trees": 20, "samples_per_class": 2000, "objects": {"tooth": BLUE}}}


def _stack(folder, masks):
    """A dark fossil (ellipse) and a bluish tooth (disc) in beige matrix; strokes on slices 1
    and 4: green inside the fossil, blue inside the tooth, red around both and on far matrix."""
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:H, 0:W]
    tooth = np.hypot(yy - TOOTH[0], xx - TOOTH[1]) <= TOOTH[2]
    folder.mkdir()
    masks.mkdir(parents=True)
    for k in range(N):
        fossil = ((xx - 32 - k) / 20.0) ** 2 + ((yy - 30) / 12.0) ** 2 <= 1.0
        rgb = np.where(fossil[..., None], (0.35, 0.32, 0.28), (0.62, 0.57, 0.5))
        rgb = np.where(tooth[..., None], (0.32, 0.36, 0.6), rgb) + rng.normal(0, 0.03, (H, W, 3))
        write_image(folder / f"s{k + 1:03d}.png", (np.clip(rgb, 0, 1) * 255).astype(np.uint8))
        if k in (1, 4):
            both = fossil | tooth
            m = np.zeros((H, W, 4), np.uint8)
            ring = ndi.binary_dilation(both, iterations=4) & ~ndi.binary_dilation(both, iterations=2)
            m[ring & ((xx % 12) < 6)] = (255, 0, 0, 255)
            m[2:8, 2:8] = m[52:58, 88:94] = (255, 0, 0, 255)
            m[ndi.binary_erosion(fossil, iterations=3) & (abs(yy - 30) < 3)] = (0, 255, 0, 255)
            m[ndi.binary_erosion(tooth, iterations=3) & (abs(xx - TOOTH[1]) < 3)] = (0, 0, 255, 255)
            write_image(masks / f"s{k + 1:03d}.png", m)


def _project(tmp_path, extra=None):
    (tmp_path / "specimens.tsv").write_text(SHEET, encoding="utf-8")
    return Project.load({"specimens": "specimens.tsv", **CONFIG, **(extra or {})}, SCHEMAS)


def _recon(tmp_path, paths, model, recon, obj, masks=None):
    """The reconstruction's volume (one slab of the whole stack) and its mesh at 128 (px units)."""
    store = tmp_path / f"{recon}.zarr"
    build_volume_slab(paths, None, store, VolumeParams(), pixel_size_um=10, slice_spacing_um=10, model=model,
                      model_object=obj, masks=masks)
    vol = np.asarray(read_slab(store)[0][:])
    verts, faces = isosurface(vol, 128, (1.0, 1.0, 1.0))
    export_mesh(verts, faces, ply=tmp_path / f"{recon}.ply")
    return vol, verts


def test_an_object_in_a_third_colour_is_its_own_mesh_turntable_colour_and_glb_object(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _stack(tmp_path / "slices", tmp_path / "retouch" / "sp")
    p = _project(tmp_path)
    assert p.recons("sp") == ["whole", "tooth"] and p.segment_object("sp", "tooth") == "tooth"
    assert p.dissection("sp", "tooth") is None  # the specimen's masks: its strokes are forced into it
    assert p.mask_inputs("sp", "tooth") == p.mask_inputs("sp", "whole") != []
    assert p.turntable_colours("sp", "tooth") == [list(hex_to_linear(BLUE))]
    paths = sorted((tmp_path / "slices").glob("*.png"))
    masks = {q.stem: q for q in sorted((tmp_path / "retouch" / "sp").glob("*.png"))}
    model = [tmp_path / "model.joblib", tmp_path / "training.json"]
    params = SegmentParams.from_dict(p.params["sp"]["segment"])
    record = train_from_strokes(paths, masks, params, *model, where="retouch/sp", specimen="sp")
    assert record["classes"] == ["matrix", "fossil", "tooth"] and record["class_counts"]["tooth"] > 100
    assert record["loso_accuracy"]["per_class"]["tooth"] > 0.9, record["loso_accuracy"]
    vol_t, v_t = _recon(tmp_path, paths, model, "tooth", "tooth", masks)  # as the workflow: the strokes forced
    vol_w, v_w = _recon(tmp_path, paths, model, "whole", None, masks)
    # painted after training (the model never saw them): blue on the fossil, green and red on the tooth
    m = np.zeros((H, W, 4), np.uint8)
    m[28:33, 20:27] = (0, 0, 255, 255)
    m[30:34, 70:74] = (0, 255, 0, 255)
    m[38:42, 70:74] = (255, 0, 0, 255)
    write_image(tmp_path / "retouch" / "sp" / "s003.png", m)
    masks["s003"] = tmp_path / "retouch" / "sp" / "s003.png"
    forced_t = _recon(tmp_path, paths, model, "tooth_forced", "tooth", masks)[0]
    forced_w = _recon(tmp_path, paths, model, "whole_forced", None, masks)[0]
    # each painted pixel is forced into its own class's volume and out of the others', on every
    # mask (the training strokes of s002 and s005 too)
    for k, q in ((2, "s003"), (1, "s002"), (4, "s005")):
        erase, brighten, painted, _ = load_strokes(masks[q], (H, W), check_object_colours({"tooth": BLUE}, ""))
        assert (forced_t[k][painted["tooth"]] == 255).all() and (forced_w[k][painted["tooth"]] == 0).all(), q
        assert (forced_t[k][erase | brighten] == 0).all() and (forced_w[k][brighten] == 255).all(), q
        assert (forced_w[k][erase] == 0).all() and painted["tooth"].any() and brighten.any() and erase.any(), q
    # the tooth's mesh lies on the disc's outline (x, y of the vertices, px), the fossil's stays off it
    r = np.hypot(v_t[:, 1] - TOOTH[0], v_t[:, 0] - TOOTH[1])
    inner = (v_t[:, 2] > 0.5) & (v_t[:, 2] < N - 1.5)  # not the caps at the stack's ends
    off = np.abs(r[inner] - TOOTH[2])
    assert off.mean() < 1.0 and off.max() < 3.0 and r.max() < TOOTH[2] + 3, (off.mean(), off.max(), r.max())
    assert np.hypot(v_w[:, 1] - TOOTH[0], v_w[:, 0] - TOOTH[1]).min() > TOOTH[2] - 1
    yy, xx = np.mgrid[0:H, 0:W]
    disc = np.hypot(yy - TOOTH[0], xx - TOOTH[1]) <= TOOTH[2] - 2
    assert (vol_t[:, disc] >= 128).mean() > 0.95 and (vol_w[:, disc] < 128).mean() > 0.95
    objects = write_specimen_objects({r: tmp_path / f"{r}.ply" for r in p.recons("sp")}, tmp_path / "objects.glb",
                                     specimen="sp", colours=p.specimen_colours("sp"))
    assert [o["name"] for o in objects] == ["whole", "tooth"] and objects[1]["colour_hex"] == BLUE.lower()
    doc, parts = read_glb(tmp_path / "objects.glb")
    assert [q.name for q in parts] == ["whole", "tooth"] and "tooth" in str(doc)
    assert np.allclose(parts[1].rgba[:3], hex_to_linear(BLUE), atol=1e-3) and len(parts[1].faces) > 100


def test_an_object_without_strokes_names_its_colour_and_the_fix():
    y = np.array([0, 1, 2, 0, 1], np.int8)
    check_classes(y, "retouch/sp", {"tooth": BLUE})  # class 2 stroked: fine
    with pytest.raises(InputError, match=r"retouch/sp: segment.objects 'claw' \(#FF00FF\): no strokes .* remove"):
        check_classes(y, "retouch/sp", {"tooth": BLUE, "claw": "#FF00FF"})


def test_object_colours_and_names_are_checked(tmp_path, monkeypatch):
    for bad, message in (("#FF0000", "reads as red"), ("#101010", "reads as red"), ("#0000F0", "closer than")):
        with pytest.raises(InputError, match=message):
            check_object_colours({"tooth": BLUE, "claw": bad}, "config")
    m = np.zeros((4, 4, 4), np.uint8)
    m[0] = (0, 0, 255, 255)
    m[1] = (40, 30, 210, 255)  # a brush's shade: within 55 of #0000FF
    m[2] = (255, 0, 0, 255)
    m[3, :2] = (120, 0, 255, 255)  # too far: an unknown colour
    write_image(tmp_path / "m.png", m)
    erase, brighten, objects, unknown = load_strokes(tmp_path / "m.png", (4, 4), check_object_colours({"t": BLUE}, ""))
    assert objects["t"][:2].all() and not objects["t"][2:].any() and erase[2].all() and unknown == 2
    monkeypatch.chdir(tmp_path)
    (tmp_path / "slices").mkdir()
    for k in range(2):
        write_image(tmp_path / "slices" / f"s{k}.png", np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(InputError, match="'Tooth' would share their outputs"):
        _project(tmp_path, {"dissections": {"sp": {"Tooth": {"roi": [0, 0, 4, 4]}}}})
    (tmp_path / "threshold.tsv").write_text(SHEET.replace("trained", "threshold"), encoding="utf-8")
    with pytest.raises(InputError, match="no specimen of threshold.tsv has segment.method trained"):
        Project.load({"specimens": "threshold.tsv", "segment": {"objects": {"tooth": BLUE}}}, SCHEMAS)
    for objects, message in (({"fossil": BLUE}, "'fossil' is a reserved name"), ({"a/b": BLUE}, "letters, digits"),
                             ({"tooth": "blue"}, "a colour #RRGGBB"), ({"tooth": "#FFFFFF"}, "reads as red")):
        with pytest.raises(InputError, match=message):
            _project(tmp_path, {"segment": {"method": "trained", "objects": objects}})


def test_the_templates_outline_an_objects_strokes_like_the_other_strokes(tmp_path):
    """With the templates showing the strokes (retouch.interpolate), an object's strokes on a
    slice's own mask are outlined in a lighter shade of its colour; none on the other slices."""
    _stack(tmp_path / "slices", tmp_path / "retouch" / "sp")
    paths = sorted((tmp_path / "slices").glob("*.png"))
    names = [q.stem for q in paths]
    masks = {q.stem: q for q in sorted((tmp_path / "retouch" / "sp").glob("*.png"))}
    colours = check_object_colours({"tooth": BLUE}, "")
    keys = KeyMasks(masks, {n: i for i, n in enumerate(names)}, (H, W), interpolate=True)
    (tmp_path / "threshold.json").write_text('{"threshold": 128}', encoding="utf-8")
    write_templates(paths, tmp_path / "threshold.json", tmp_path / "templates", keys=keys, colours=colours)
    shade = np.array([128, 128, 255])  # #0000FF halfway to white
    for name in names:
        img = read_image(tmp_path / "templates" / f"{name}.png")
        outline = (img[..., :3] == shade).all(axis=-1)
        if name in masks:
            painted = load_strokes(masks[name], (H, W), colours)[2]["tooth"]
            assert painted.any() and (outline == find_boundaries(painted, mode="inner")).all(), name
        else:
            assert not outline.any(), name
