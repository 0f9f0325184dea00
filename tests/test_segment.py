"""Trained segmentation (grindstack.segment) on tiny phantoms with a known answer."""

import numpy as np
import pytest

from grindstack.io import InputError
from grindstack.qc import paint_next
from grindstack.segment import (
    ProbabilityPlanes,
    leave_one_slice_out,
    slice_features,
    stroke_labels,
    train_classifier,
    training_samples,
)
from grindstack.segment.model import accuracy_checks, check_classes

N, H, W = 6, 72, 96


def _halo_stack(seed=3):
    """A fossil (dark ellipse, moving a little from slice to slice) in beige matrix, and a
    reduction halo over the right half (fading in) that bleaches everything: inside it the fossil has the
    grey of the matrix outside (no single threshold separates them), but it is still darker
    than the halo around it. Returns the RGB slices (uint8) and the truth masks."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    imgs, truth = [], []
    for k in range(N):
        fossil = ((xx - 48 - 2 * k) / 30.0) ** 2 + ((yy - 36) / 14.0) ** 2 <= 1.0
        grey = np.where(fossil, 0.35, 0.62)
        halo = 1.0 / (1.0 + np.exp(-(xx - 52) / 4.0))  # bleaching fades in over ~15 px
        grey = grey + 0.27 * halo  # fossil deep in the halo: 0.62 = matrix outside
        rgb = np.stack([grey * 1.0, grey * 0.92, grey * 0.8], axis=-1) + rng.normal(0, 0.03, (H, W, 3))
        imgs.append((np.clip(rgb, 0, 1) * 255).astype(np.uint8))
        truth.append(fossil)
    return imgs, truth


def _strokes(truth_k):
    """Strokes as a user paints them: a green line along the fossil's middle (in and outside
    the halo), red lines hugging its outline a few px out, and dabs on the far matrix."""
    from scipy import ndimage as ndi

    brighten = ndi.binary_erosion(truth_k, iterations=3)
    brighten[:33] = brighten[39:] = False
    ring = ndi.binary_dilation(truth_k, iterations=4) & ~ndi.binary_dilation(truth_k, iterations=2)
    erase = ring & ((np.arange(W)[None, :] % 16) < 8)
    erase[4:10, 10:16] = erase[60:66, 80:86] = erase[4:10, 80:86] = True
    assert truth_k[brighten].all() and not truth_k[erase].any()
    return stroke_labels(erase, brighten)


def _train(imgs, truth, stroked=(1, 4)):
    feats = [slice_features(im) for im in imgs]
    labels = {k: _strokes(truth[k]) for k in stroked}
    X, y, s = training_samples(labels, feats.__getitem__, N, samples_per_class=2000, seed=0)
    return X, y, s, train_classifier(X, y, seed=0)


def test_trained_recovers_the_fossil_in_a_halo_where_no_threshold_can():
    imgs, truth = _halo_stack()
    _, _, _, model = _train(imgs, truth)
    planes = ProbabilityPlanes(imgs.__getitem__, N, model)
    k = 2  # not stroked
    grey = imgs[k].astype(float).mean(axis=-1)

    def dice(m):
        return 2 * np.count_nonzero(m & truth[k]) / (np.count_nonzero(m) + np.count_nonzero(truth[k]))
    # the best single threshold on this slice (searched against the truth itself)
    best = max(dice(grey < t) for t in range(256))
    prob = planes(k)
    trained = dice(prob >= 128)
    # measured: best threshold Dice 0.71, trained 0.96
    assert best < 0.8 and trained > 0.92, (best, trained)
    assert prob.dtype == np.float32 and 0 <= prob.min() and prob.max() <= 255


def test_training_is_deterministic_and_balanced():
    imgs, truth = _halo_stack()
    X, y, s, model = _train(imgs, truth)
    assert sorted(set(s.tolist())) == [1, 4] and sorted(set(y.tolist())) == [0, 1]
    X2, y2, s2, model2 = _train(imgs, truth)
    assert np.array_equal(X, X2) and np.array_equal(model.predict_proba(X[:50]), model2.predict_proba(X2[:50]))
    loso = leave_one_slice_out(X, y, s)
    assert loso["per_class"]["fossil"] > 0.95 and loso["per_class"]["matrix"] > 0.95, loso


def test_leave_one_slice_out_names_a_slice_whose_strokes_contradict_the_others():
    imgs, truth = _halo_stack()
    feats = [slice_features(im) for im in imgs]
    labels = {k: _strokes(truth[k]) for k in (0, 1, 3, 4)}
    labels[2] = np.where(labels[0] >= 0, 1 - labels[0], -1).astype(np.int8)  # colours swapped on slice 2
    X, y, s = training_samples(labels, feats.__getitem__, N, samples_per_class=2000, seed=0)
    loso = leave_one_slice_out(X, y, s)
    assert loso["per_slice"][2] < 0.5 < min(loso["per_slice"][k] for k in (0, 1, 3, 4)), loso
    assert set(loso["per_slice_class"]) == {0, 1, 2, 3, 4}
    assert loso["per_slice_class"][2]["fossil"] < 0.5 and loso["per_slice_class"][2]["matrix"] < 0.5, loso


def test_accuracy_warning_names_the_slices_where_the_weak_class_is_low():
    """The pooled per-slice accuracy is dominated by the matrix's many strokes: a slice whose
    green strokes the model misses is named by the fossil's accuracy on it, not the pooled one."""
    names = ["s0", "s1", "s2"]
    loso = {"per_class": {"matrix": 0.99, "fossil": 0.7}, "per_slice": {0: 0.98, 1: 0.97, 2: 0.99},
            "per_slice_class": {0: {"matrix": 0.99, "fossil": 0.95}, 1: {"matrix": 0.99, "fossil": 0.4},
                                2: {"matrix": 0.98, "fossil": None}}}
    (c,) = accuracy_checks(loso, names, 0.9, "retouch/sp")
    assert c.level == "warning" and "s1 (fossil 40.0 %)" in c.message and "s0" not in c.message, c
    assert "no single slice" not in c.message
    loso["per_class"]["fossil"] = 0.95
    (c,) = accuracy_checks(loso, names, 0.9, "retouch/sp")
    assert c.level == "ok", c


def test_a_class_without_strokes_is_an_error():
    with pytest.raises(InputError, match=r"no fossil \(green\)"):
        check_classes(np.zeros(10, np.int8), "retouch/sp")


def test_features_of_neighbours_and_paint_next():
    imgs, _ = _halo_stack()
    f = slice_features(imgs[0])
    # own: 3 channels x (5 sigmas x (intensity, 2 texture) + edges at σ 8, 16) + 3 x 3 contrasts; shared: 3 x 2 + 9
    assert f.own.shape == (H, W, 60) and f.shared.shape == (H, W, 15)
    assert np.allclose(f.shared[..., :2], f.own[..., [0, 3]])  # the red channel's Gaussians at σ 1 and 2
    assert paint_next([("a", 3), ("b", 10), ("c", 0)]) == [{"slice": "b", "uncertain_voxels": 10},
                                                           {"slice": "a", "uncertain_voxels": 3}]


def test_segment_params_are_the_schema_s_and_trained_sets_threshold_128():
    from pathlib import Path

    import yaml

    from grindstack.config import specimen_params, validate_config
    from grindstack.params import SegmentParams

    root = Path(__file__).resolve().parents[1]
    props = yaml.safe_load((root / "workflow" / "schemas" / "config.schema.yaml").read_text())["properties"][
        "segment"]["properties"]
    assert SegmentParams().as_dict() == {k: v["default"] for k, v in props.items()}
    shipped = yaml.safe_load((root / "config" / "config.yaml").read_text())["segment"]
    assert SegmentParams.from_dict(shipped) == SegmentParams()
    cfg = validate_config({"specimens": "x.tsv"}, root / "workflow" / "schemas" / "config.schema.yaml")
    row = {"raw_dir": "photos", "slice_spacing_um": "50", "pixel_size_um": "40"}
    assert specimen_params(cfg, row)["threshold"]["value"] == "auto"
    p = specimen_params(cfg, dict(row, segment="trained"))
    assert p["segment"]["method"] == "trained" and p["threshold"]["value"] == 128.0  # the probability's middle
    assert specimen_params(cfg, dict(row, segment="trained", threshold="100"))["threshold"]["value"] == 100.0


def test_bands_and_coarse_to_fine_give_the_whole_slice_s_answer():
    from grindstack.segment import pixel_features

    imgs, truth = _halo_stack()
    feats = [slice_features(im) for im in imgs]
    whole = pixel_features(feats.__getitem__, N, 2)
    bands = np.concatenate([pixel_features(feats.__getitem__, N, 2, slice(r, min(H, r + 10))) for r in range(0, H, 10)])
    assert whole.shape == (H * W, 60 + 4 * 15) and np.allclose(whole, bands, atol=1e-5)
    _, _, _, model = _train(imgs, truth)

    class Counted:  # the forest, counting the pixels it is asked
        classes_, asked = model.classes_, 0

        def predict_proba(self, X):
            Counted.asked += len(X)
            return model.predict_proba(X)

    exact = model.predict_proba(whole)[:, list(model.classes_).index(1)].reshape(H, W) * 255
    prob = ProbabilityPlanes(imgs.__getitem__, N, Counted())(2)
    assert Counted.asked < 0.9 * H * W  # the sure cells were interpolated, not asked
    assert np.mean((prob >= 128) != (exact >= 128)) < 0.002, np.mean((prob >= 128) != (exact >= 128))
