"""Plausibility gates (#14): the automatic registration method, the registration, threshold
and mesh checks, island reporting, the QC report, and the scenarios of real stacks run
through the whole workflow with the shipped defaults: each ends with a correct result
(checked against the simulator's truth or the shared real data) or with a gate error that
names the fix, never with a silently wrong result."""

import dataclasses
import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from workflow_run import copy_run

from grindstack import mesh as M
from grindstack import qc
from grindstack.io import InputError, discover_slices, read_image, write_image
from grindstack.mesh.checks import boundary_occupancy, mesh_checks
from grindstack.mesh.pipeline import _mesh_pipeline
from grindstack.meshio import read_mesh
from grindstack.pagetext import html_text
from grindstack.params import MeshParams, RegisterParams
from grindstack.register.checks import blame_for_crop, jump_deviation_px
from grindstack.register.method import choose_method
from grindstack.register.specimen import register_specimen
from grindstack.simulate import simulate_run
from grindstack.simulate.truth import load_truth, truth_surface_mm
from grindstack.volume.threshold import fossil_mode_excess, threshold_checks

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = [sys.executable, "-m", "snakemake"]  # the snakemake of the running environment


def _levels(checks):
    return {c.name: c.level for c in checks}


# ----------------------------------------------------------------------------- units


def test_gate_strict_raises_with_every_error_and_not_strict_goes_on(tmp_path):
    checks = [qc.check("threshold", "a", 1.0, "<= 0", bad=True, message="a is 1", fix="set a"),
              qc.check("threshold", "b", 2.0, "<= 0", bad=True, level="warning", message="b is 2", fix="set b"),
              qc.check("threshold", "c", 0.0, "<= 0", bad=False, message="never shown")]
    with pytest.raises(qc.QCError, match=r"sp: threshold: a is 1; set a") as e:
        qc.gate(checks, specimen="sp", strict=True, evidence=(tmp_path / "failed", []))
    assert "b is 2" not in str(e.value)  # warnings do not stop
    assert json.loads((tmp_path / "failed" / "checks.json").read_text())[0]["level"] == "error"
    out = qc.gate(checks, specimen="sp", strict=False)
    assert [c["level"] for c in out] == ["error", "warning", "ok"] and not out[0]["strict"]
    assert out[2]["message"] == ""


def test_fossil_mode_excess_tells_a_fossil_mode_from_a_tail():
    rng = np.random.default_rng(0)
    matrix = np.clip(rng.normal(100, 15, 400_000), 0, 255).round()
    fossil = np.clip(rng.normal(190, 10, 8_000), 0, 255).round()
    assert fossil_mode_excess(matrix, 140) < 2  # a unimodal histogram cut in its tail
    assert fossil_mode_excess(np.r_[matrix, fossil], 140) > 20  # a fossil mode of its own
    assert fossil_mode_excess(matrix, 100) == 1.0  # a threshold inside the main mode
    big = np.r_[matrix[:120_000], np.clip(rng.normal(180, 12, 280_000), 0, 255).round()]
    assert fossil_mode_excess(big, 150) > 20  # a fossil filling most of the block is a mode too


def test_threshold_checks_levels():
    figs = {"histogram": "h.png", "contact_sheet": "c.png"}
    ok = threshold_checks(0.02, 50.0, threshold=100, figures=figs)
    assert set(_levels(ok).values()) == {"ok"}
    box = threshold_checks(0.999, 1.0, threshold=61, figures=figs)
    assert _levels(box)["fraction_above"] == "error" and "channel" in box[0].fix and "h.png" in box[0].figure
    filled = threshold_checks(0.6, 40.0, threshold=120, figures=figs)  # two modes: a big fossil?
    assert _levels(filled) == {"fraction_above": "warning", "fossil_mode": "ok"}
    unimodal = threshold_checks(0.6, 1.0, threshold=120, figures=figs)
    assert _levels(unimodal) == {"fraction_above": "error", "fossil_mode": "warning"}
    assert _levels(threshold_checks(1e-7, 50.0, threshold=250, figures=figs))["fraction_above"] == "error"
    # an explicit threshold (CT bone level) is not judged by the histogram's modes
    assert _levels(threshold_checks(0.1, 1.0, threshold=1300, figures=figs, automatic=False))["fossil_mode"] == "ok"


def _ball(vol, c, r):
    z, y, x = np.ogrid[: vol.shape[0], : vol.shape[1], : vol.shape[2]]
    vol[(z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 <= r * r] = 200


def test_islands_are_reported_thin_tubes_kept_and_removed_pieces_written(tmp_path):
    vol = np.zeros((60, 60, 60), np.uint8)
    _ball(vol, (30, 30, 20), 12)  # the body
    _ball(vol, (10, 50, 50), 1.6)  # a speck: removed
    z = np.arange(5, 55)
    vol[z, 52, 18] = 200  # a thin straight tube, 1 voxel across, 50 long (< 64 voxels): kept for its shape
    params = MeshParams(downsample=1, keep_largest=0, min_island_mm3=0, min_island_voxels=64, min_island_faces=0,
                        min_island_fraction=0.002, keep_elongated=True, close_boundary=True, smooth_method="none",
                        smooth_iterations=0, decimate_ratio=1.0, decimate_faces=0)
    v, f, st, (rv, rf) = _mesh_pipeline([vol], 100, (1000.0, 1000.0, 1000.0), params, log=None)
    isl = st["islands"]
    assert isl["kept"] == 2 and isl["kept_elongated"] == 1 and isl["removed"] == 1
    piece = isl["largest_removed"][0]
    assert np.allclose(np.array(piece["bbox_mm"]["min"]) + np.array(piece["bbox_mm"]["max"]), 2 * np.array([50, 50, 10]),
                       atol=1.5)  # where it was (x, y, z mm)
    assert 0 < piece["volume_mm3"] < 64 and len(rf) > 0 and rv[:, 2].max() < 14
    # the same tube is removed when the user asks for the size floors to apply to it
    _, _, st2, _ = _mesh_pipeline([vol], 100, (1000.0, 1000.0, 1000.0),
                                    dataclasses.replace(params, keep_elongated=False), log=None)
    assert st2["islands"]["kept"] == 1 and st2["islands"]["removed"] == 2


def test_the_block_is_not_a_fossil(tmp_path):
    vol = np.full((20, 30, 30), 180, np.uint8)
    vol[5:15, 10:20, 10:20] = 250
    occ = boundary_occupancy(vol, 100)
    assert min(occ.values()) == 1.0
    stats = {"components": 1, "watertight": True, "boundary_edges": 0, "non_manifold_edges": 0}
    isl = {"removed": 0, "removed_mm3": 0.0, "kept_mm3": 1.0, "largest_kept_mm3": 1.0, "floor_mm3": 0.0,
           "largest_removed": []}
    checks = mesh_checks(stats, isl, occ, close_boundary=True, figures={"contact_sheet": "c.png"})
    assert _levels(checks)["mesh_is_block"] == "error" and "threshold" in checks[0].fix
    ok = mesh_checks(stats, isl, boundary_occupancy(vol, 200), close_boundary=True, figures={})
    assert _levels(ok)["mesh_is_block"] == "ok"


def test_jump_deviation_finds_a_slice_off_course_not_slow_change():
    steps = np.zeros((30, 2))
    steps[:, 1] = 0.8  # content that moves the correlation peak steadily (growth, drift)
    steps[12] += [7.0, 0.0]  # one slice registered 7 px off ...
    steps[13] -= [7.0, 0.0]  # ... and back
    dev = jump_deviation_px(steps)
    assert np.argmax(dev) == 12 and dev[12] > 5 and np.delete(dev, 12).max() < 1.5


def test_blame_names_the_slice_that_empties_the_crop():
    fp = {i: np.ones((20, 20), bool) for i in range(6)}
    fp[4] = np.zeros((20, 20), bool)  # a black photo: no block anywhere
    fp[2][:, :3] = False  # a small loss
    blamed = blame_for_crop(fp)
    assert blamed[0][0] == 4 and blamed[0][1] > 0.8 and all(i != 2 or g < 0.2 for i, g in blamed)


# ----------------------------------------------------------------------------- registration


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    simulate_run(d, seed=11, n_slices=16, height=200, width=240, pixel_size_um=40.0, slice_spacing_um=40.0,
                   split="none")
    return d / "whole"


@pytest.fixture(scope="module")
def blockface_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("blockface")
    simulate_run(d, seed=11, n_slices=16, height=200, width=240, pixel_size_um=40.0, slice_spacing_um=40.0,
                   split="none", scenario="blockface")
    return d / "whole"


def _register_dir(photos: Path, out: Path, method: str, **kw):
    sl = discover_slices(photos, order="ascending", allow_gaps=False)
    return register_specimen(sl, out / "slices", params=RegisterParams(method=method), transforms_tsv=out / "t.tsv",
                             crop_json=out / "crop.json", drift_png=out / "drift.png",
                             residual_png=out / "residual.png", specimen="sp", qc_failed_dir=out / "failed", **kw)


def _register(run, out, **kw):
    return _register_dir(run / "photos", out, **kw)


def test_auto_method_picks_fiducial_with_a_corner_and_intensity_without(demo_run, blockface_run):
    m, fig = choose_method(discover_slices(demo_run / "photos", order="ascending", allow_gaps=False))
    assert len(fig["sample"]) == 7  # the documented sample of 7 slices (the run has 16)
    assert m == "fiducial" and fig["fitted"] == 7 and fig["crop_block_share"] > 0.5
    m, fig = choose_method(discover_slices(blockface_run / "photos", order="ascending", allow_gaps=False))
    assert m == "intensity" and "no " in fig["reason"]


def test_registration_records_the_choice_and_passes_on_the_demo(demo_run, tmp_path):
    checks = _register(demo_run, tmp_path, method="auto")
    crop = json.loads((tmp_path / "crop.json").read_text())
    assert crop["method"] == "fiducial" and "consistent" in crop["method_choice"]["reason"]
    assert {c["level"] for c in checks} == {"ok"} and crop["qc"] == checks
    assert max(crop["jump_px"].values()) < 1.0  # the registered slices follow one smooth course
    assert not (tmp_path / "failed").exists()


def test_a_wrong_correction_is_a_named_jump(demo_run, tmp_path):
    names = [s.name for s in discover_slices(demo_run / "photos", order="ascending", allow_gaps=False)]
    corr = tmp_path / "corr.tsv"
    corr.write_text(f"slice\tdx_px\tdy_px\tangle_deg\tdrop\n{names[8]}\t9\t0\t0\t0\n")
    checks = _register(demo_run, tmp_path / "out", method="fiducial", corrections_tsv=corr)
    jumps = next(c for c in checks if c["name"] == "jumps")
    assert jumps["level"] == "warning" and names[8] in jumps["message"] and "corrections" in jumps["fix"]


def test_duplicated_and_identical_photos_stop_with_their_names(demo_run, tmp_path):
    dup = tmp_path / "dup"
    shutil.copytree(demo_run / "photos", dup)
    files = sorted(dup.iterdir())
    shutil.copyfile(files[3], files[4])
    with pytest.raises(qc.QCError, match=rf"{files[4].stem} = {files[3].stem}.*drop: 1"):
        _register_dir(dup, tmp_path / "o1", method="fiducial")
    same = tmp_path / "same"
    same.mkdir()
    for i in range(5):
        shutil.copyfile(files[0], same / f"s_{i:03d}.bmp")
    with pytest.raises(qc.QCError, match="every photo of the stack is the same image"):
        _register_dir(same, tmp_path / "o2", method="intensity")


def test_a_black_photo_is_named_and_the_figures_survive(demo_run, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(demo_run / "photos", bad)
    black = sorted(bad.iterdir())[7]
    write_image(black.with_suffix(".png"), np.zeros_like(read_image(black)))
    black.unlink()
    out = tmp_path / "out"
    with pytest.raises(InputError, match=rf"emptied by slice\(s\) {black.stem}.*drop: 1"):
        _register_dir(bad, out, method="fiducial")
    assert (out / "failed" / "drift.png").stat().st_size > 0 and (out / "failed" / "residual.png").exists()


def test_a_wild_correction_is_named_with_its_row(demo_run, tmp_path):
    names = [s.name for s in discover_slices(demo_run / "photos", order="ascending", allow_gaps=False)]
    corr = tmp_path / "corr.tsv"
    corr.write_text(f"slice\tdx_px\tdy_px\tangle_deg\tdrop\n{names[5]}\t5000\t0\t0\t0\n")
    out = tmp_path / "out"
    with pytest.raises(InputError, match=rf"emptied by slice\(s\) {names[5]} .*correction row in {corr}.*drop: 1"):
        _register(demo_run, out, method="fiducial", corrections_tsv=corr)
    assert (out / "failed" / "drift.png").exists()


def test_failure_evidence_is_cleared_after_a_success(demo_run, tmp_path):
    (tmp_path / "failed").mkdir()
    (tmp_path / "failed" / "checks.json").write_text("[]")
    _register(demo_run, tmp_path, method="fiducial")
    assert not (tmp_path / "failed").exists()


HOSTILE = 'x"><img src=x onerror=alert(1)><!--<script ><svg onload=alert(2) >_0001.png'


def test_qc_report_has_a_light_per_check_and_the_fixes(tmp_path):
    crop = tmp_path / "crop.json"
    crop.write_text(json.dumps({"qc": [qc.check("registration", "crop_share", 1.3, ">= 25 %", bad=True,
                                                message="the crop is tiny", fix="use intensity").to_dict(),
                                       qc.check("registration", "jumps", 2, "<= 0", bad=True, level="warning",
                                                message=f"slice {HOSTILE} jumps", fix="drop it").to_dict()]}))
    thr = tmp_path / "thr.json"
    thr.write_text(json.dumps({"qc": [qc.check("threshold", "fraction_above", 2.0, "..", bad=False).to_dict()]}))
    png = tmp_path / "fig.png"
    write_image(png, np.full((40, 60, 3), 128, np.uint8))
    s = qc.specimen_summary("sp", {"registration": crop, "threshold": thr}, {"drift": png, "poster": tmp_path / "x.png"})
    assert s["level"] == "error" and s["stages"]["threshold"]["level"] == "ok"
    qc.write_report([s], tmp_path / "qc.html")
    page = (tmp_path / "qc.html").read_text()
    assert page.count('class="light"') == 3 and "the crop is tiny; use intensity" in page
    # a slice name with markup is text on the page: no element made from it
    assert f"slice {html_text(HOSTILE)} jumps; drop it" in page and "<img src=x" not in page and "<svg" not in page
    assert "data:image/png;base64," in page and "x.png: not made" in page


SNAKEMAKE_LOG = """Error in rule register_datum:
    message: None
    jobid: 0
    output: results/u/registered/plan/datum.json
    log: results/logs/register_datum/u.log (check log file(s) for error details)
Logfile results/logs/register_datum/u.log:
"""


def test_end_of_run_says_a_failed_run_failed_and_where(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the job logs are relative to the workflow folder, where the hooks run
    (tmp_path / "results" / "logs" / "register_datum").mkdir(parents=True)
    (tmp_path / "results" / "logs" / "register_datum" / "u.log").write_text(
        "2026-12-23 22:14:55,241 INFO grindstack.register_datum: start register_datum\n"
        "2026-12-23 22:14:55,251 ERROR grindstack.register_datum: mixed image sizes: s001.png is 200x160\n")
    smk_log = tmp_path / "run.snakemake.log"
    smk_log.write_text(SNAKEMAKE_LOG)
    results = tmp_path / "results"
    failed = qc.end_of_run(results, ["u"], failed=True, snakemake_logs=[smk_log])
    assert failed == ("grindstack: the run FAILED in rule register_datum (log results/logs/register_datum/u.log): "
                      "mixed image sizes: s001.png is 200x160\n")
    assert qc.failed_jobs([smk_log]) == [{"rule": "register_datum", "logs": ["results/logs/register_datum/u.log"]}]
    assert qc.last_logged_error(results / "logs" / "register_datum" / "u.log") == "mixed image sizes: s001.png is 200x160"
    smk_log.write_text("Exiting because a job execution failed.\n")  # no job reported: the Snakemake log
    assert qc.end_of_run(results, ["u"], failed=True, snakemake_logs=[smk_log]) == \
        f"grindstack: the run FAILED; see the Snakemake log {smk_log}\n"
    assert qc.end_of_run(results, ["u"], failed=False) == "grindstack QC: no warnings or errors\n"


# ----------------------------------------------------------------------------- scenarios, end to end


def _workflow(tmp: Path, rows: list[tuple], *, simulate: dict | None = None, targets=None) -> subprocess.CompletedProcess:
    """A scratch workflow with the shipped config (only the demo entries replaced) and the
    given sheet rows ``(specimen, raw_dir, dz_um, px_um, {extra columns})``."""
    (tmp / "config").mkdir(parents=True, exist_ok=True)
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    cfg.update(simulate=simulate or {}, assemblies={}, dissections={})
    (tmp / "config" / "config.yaml").write_text(yaml.safe_dump(cfg))
    extra = sorted({k for r in rows for k in r[4]})
    lines = ["\t".join(["specimen", "raw_dir", "slice_spacing_um", "pixel_size_um", *extra])]
    lines += ["\t".join([str(v) for v in r[:4]] + [str(r[4].get(k, "")) for k in extra]) for r in rows]
    (tmp / "config" / "specimens.tsv").write_text("\n".join(lines) + "\n")
    targets = targets or [f"results/{r[0]}/mesh/whole_stats.json" for r in rows]
    return subprocess.run([*SNAKEMAKE, "-s", str(REPO / "Snakefile"), "--directory", str(tmp), "--cores", "2", *targets],
                          capture_output=True, text=True)


def _sim(scenario: str, n=24, px=40.0, split="none"):
    return {"s": {"seed": 5, "n_slices": n, "height": 256, "width": 320, "pixel_size_um": px, "slice_spacing_um": 40.0,
                  "split": split, "image_format": "bmp", "scenario": scenario}}


def _truth_distances(tmp: Path, sp: str, run: str = "whole"):
    """Mesh -> truth and truth -> mesh distances (voxels), away from the crop's and the
    stack's boundary caps."""
    crop = json.loads((tmp / f"results/{sp}/registered/crop.json").read_text())
    box = (crop["x0"], crop["y0"], crop["x1"], crop["y1"])
    truth = load_truth(tmp / f"results/simulated/s/{run}")
    px, dz = truth["pixel_size_um"] / 1000, truth["slice_spacing_um"] / 1000
    tv, tf = truth_surface_mm(tmp / f"results/simulated/s/{run}", box)
    mv, mf = read_mesh(tmp / f"results/{sp}/mesh/whole.ply")
    w, h, n = (box[2] - box[0]) * px, (box[3] - box[1]) * px, truth["n_slices"]

    def inner(p):
        return ((p[:, 0] > 2 * px) & (p[:, 0] < w - 3 * px) & (p[:, 1] > 2 * px) & (p[:, 1] < h - 3 * px)
                & (p[:, 2] > dz) & (p[:, 2] < (n - 2) * dz))

    to_truth = M.point_surface_distances(mv[inner(mv)], tv, tf) / px
    to_mesh = M.point_surface_distances(tv[inner(tv)], mv, mf) / px
    return to_truth, to_mesh, (tv, tf, mv, mf)


@pytest.mark.slow
def test_scenario_blockface_stops_with_the_fix(tmp_path):
    """(a) No polished corner, white embedding, a moving card: auto registration picks
    intensity; the inverted red channel makes the dark photo border the "fossil", which a
    gate stops with the fix (channel / invert / threshold), never a box as the fossil."""
    r = _workflow(tmp_path, [("bf", "results/simulated/s/whole/photos", 40, 40.0, {})], simulate=_sim("blockface"))
    assert r.returncode != 0
    assert "register.method auto -> intensity" in r.stderr
    assert "the mesh is the block" in r.stderr or "lie above the threshold" in r.stderr
    assert "sheet column threshold" in r.stderr and "grindstack QC" in r.stderr
    assert not (tmp_path / "results/bf/mesh/whole.ply").exists()


@pytest.mark.slow
def test_scenario_filled_is_meshed_correctly(tmp_path):
    """(b) A fossil filling most of the block: the threshold keeps it (not the whole block,
    not erased by the flattening) and the surface lies on the truth."""
    r = _workflow(tmp_path, [("filled", "results/simulated/s/whole/photos", 40, 40.0, {})], simulate=_sim("filled"))
    assert r.returncode == 0, r.stderr[-3000:]
    thr = json.loads((tmp_path / "results/filled/threshold/threshold.json").read_text())
    assert 0.3 < thr["fraction_above"] < 0.7
    to_truth, to_mesh, _ = _truth_distances(tmp_path, "filled")
    assert np.median(to_truth) < 1.0 and np.median(to_mesh) < 0.5 and np.percentile(to_mesh, 95) < 2.0


@pytest.mark.slow
def test_scenario_thin_tube_survives_meshing(tmp_path):
    """(c) A separate tube of radius 1.5 px is a real piece: it is in the mesh."""
    r = _workflow(tmp_path, [("tube", "results/simulated/s/whole/photos", 40, 25.0, {})], simulate=_sim("tube", px=25.0))
    assert r.returncode == 0, r.stderr[-3000:]
    truth = load_truth(tmp_path / "results/simulated/s/whole")
    crop = json.loads((tmp_path / "results/tube/registered/crop.json").read_text())
    px, dz = truth["pixel_size_um"] / 1000, truth["slice_spacing_um"] / 1000
    m = truth["jitters"][0].matrix()
    xyk = np.asarray(truth["thin_tube"]["centreline_run_xyk"], float)
    xy = xyk[:, :2] @ m[:2, :2].T + m[:2, 2] - np.array([crop["x0"], crop["y0"]])
    centre = np.c_[xy * px, xyk[:, 2] * dz]
    inside = (xyk[:, 2] > 1) & (xyk[:, 2] < truth["n_slices"] - 2)
    mv, mf = read_mesh(tmp_path / "results/tube/mesh/whole.ply")
    d = M.point_surface_distances(centre[inside], mv, mf) / px
    assert np.percentile(d, 95) < 3.0, d.max()  # the surface runs around the tube's centreline everywhere
    stats = json.loads((tmp_path / "results/tube/mesh/whole_stats.json").read_text())
    # nothing of the tube's size is removed, except a stray grain the compact rule names (a few
    # slices only), lying away from the tube
    by_rule = {round(p["volume_mm3"], 12): p for p in stats["islands"]["rejected_by_rule"]}
    for p in stats["islands"]["largest_removed"]:
        if p["volume_mm3"] >= 0.2 * truth["thin_tube"]["volume_mm3"]:
            grain = by_rule.get(round(p["volume_mm3"], 12))
            assert grain is not None and grain["rule"] == "compact" and grain["slices"] <= 5, p
            mid = (np.array(p["bbox_mm"]["min"]) + np.array(p["bbox_mm"]["max"])) / 2
            assert np.linalg.norm(centre - mid, axis=1).min() / px > 10, (p, grain["why"])


@pytest.mark.slow
def test_scenario_uneven_lighting_is_as_good_as_even_lighting(tmp_path):
    """(d) Strong uneven lighting: the flattening evens it out; against the truth the mesh is
    as good as that of the same fossil under the demo's lighting (both unretouched, so the
    halo-bleached part is missing from both alike)."""
    got = {}
    for name, sc in (("even", "demo"), ("uneven", "uneven")):
        r = _workflow(tmp_path / name, [(name, "results/simulated/s/whole/photos", 40, 40.0, {})], simulate=_sim(sc))
        assert r.returncode == 0, r.stderr[-3000:]
        to_truth, to_mesh, _ = _truth_distances(tmp_path / name, name)
        got[name] = (np.median(to_truth), np.median(to_mesh), np.percentile(to_mesh, 90))
    (et, em, e90), (ut, um, u90) = got["even"], got["uneven"]
    assert ut < 0.6 and um < 0.6, got
    assert ut <= et + 0.2 and um <= em + 0.2 and u90 <= 1.5 * e90 + 0.5, got


def _direct_volume_mm3(stats: dict, raw_volume) -> float:
    """The volume marching cubes gives straight from the slices at the mesh's threshold."""
    v, f = M.isosurface(raw_volume, stats["threshold"], tuple(stats["spacing_mm"][k] for k in "zyx"), True)
    return M.mesh_stats(v, f)["volume_mm3"]


def _cthead(folder: Path):
    files = sorted(folder.glob("CThead_*.png"), key=lambda p: int(p.stem.split("_")[1]))
    assert len(files) == 113, len(files)  # the CThead stack
    return np.stack([read_image(f)[:, :, 0] for f in files])


def _check_against_direct(stats: dict, raw_volume):
    """Nothing lost without being counted: the mesh before smoothing plus the islands removed
    is the surface made straight from the slices; the final mesh is within 2 % of it, or the
    smoothing's volume change is a warning (wire-thin structures)."""
    direct = _direct_volume_mm3(stats, raw_volume)
    counted = stats["smoothing"]["volume_before_mm3"] + stats["islands"]["removed_mm3"]
    assert abs(counted - direct) / direct < 0.01, (counted, direct)
    smoothing = next(c for c in stats["qc"] if c["name"] == "smoothing_volume_change")
    final_ok = abs(stats["volume_mm3"] - direct) / direct < 0.02
    assert final_ok or smoothing["level"] == "warning", (stats["volume_mm3"], direct)  # never silently


@pytest.mark.slow
def test_cthead_through_the_defaults_and_with_a_bone_threshold(tmp_path, shared_data):
    """(e) A grey 16-bit CT through the shipped defaults: recognised as a grey stack (not
    inverted, not flattened, not registered; logged), meshed at the automatic threshold;
    with the bone level in the sheet, the bone surface. Both equal the surface made straight
    from the slices at that level (the islands removed are counted)."""
    if not (shared_data / "cthead").is_dir():
        pytest.skip("shared CThead data not present (../shared/data/cthead)")
    raw = str(shared_data / "cthead")
    vol = _cthead(shared_data / "cthead")
    for name, extra in (("defaults", {}), ("bone", {"threshold": 1300})):
        if extra:  # the same stack and volume: the threshold and mesh are made again, from a copy
            copy_run(tmp_path / "defaults", tmp_path / name)
        r = _workflow(tmp_path / name, [("ct", raw, 2000, 1000, extra)])
        if extra:
            assert "rule volume_slab" not in r.stdout + r.stderr and "rule threshold" in r.stdout + r.stderr
        assert r.returncode == 0, r.stderr[-3000:]
        log = (tmp_path / name / "results/logs/volume_slab/ct/whole/0000.log").read_text()  # each slab job settles it
        assert "a grey (tomographic) stack" in log and "invert False" in log
        crop = json.loads((tmp_path / name / "results/ct/registered/crop.json").read_text())
        assert crop["method"] == "none" and "grey stack" in crop["method_choice"]["reason"]
        stats = json.loads((tmp_path / name / "results/ct/mesh/whole_stats.json").read_text())
        # the mesh is made at the sheet's level, else at the level the threshold stage chose
        chosen = json.loads((tmp_path / name / "results/ct/threshold/threshold.json").read_text())["threshold"]
        assert stats["threshold"] == pytest.approx(1300 if extra else chosen), (stats["threshold"], chosen)
        assert {c["level"] for c in stats["qc"]} <= {"ok", "warning"}
        _check_against_direct(stats, vol)


@pytest.mark.slow
def test_stent_and_testcube_through_the_defaults_are_right_or_stopped(tmp_path, shared_data):
    """The shared real data through the defaults: a correct result or a named stop. The
    stent (a multi-page TIFF) is meshed and every removed piece is counted; SPIERS' test
    cube (a dark cube on white, saved as RGB) is a grey stack, so not inverted: the white
    background is above the threshold and a gate stops it, naming invert. With invert in
    the sheet the cube is 100 mm on a side."""
    import tifffile

    if not (shared_data / "stent").is_dir():
        pytest.skip("shared stent data not present (../shared/data/stent)")
    r = _workflow(tmp_path / "stent", [("stent", str(shared_data / "stent" / "stent.tif"), 1000, 1000, {})])
    assert r.returncode == 0, r.stderr[-3000:]
    stats = json.loads((tmp_path / "stent/results/stent/mesh/whole_stats.json").read_text())
    _check_against_direct(stats, tifffile.imread(shared_data / "stent" / "stent.tif"))
    assert (tmp_path / "stent/results/stent/mesh/whole_removed.ply").stat().st_size > 0
    cube = tmp_path / "cube_photos"
    cube.mkdir()
    with zipfile.ZipFile(shared_data / "spiers_testcube" / "TestCube_1pxTo1mm.zip") as z:
        for m in z.namelist():
            if m.lower().endswith(".png") and "/" not in m.strip("/"):
                (cube / Path(m).name).write_bytes(z.read(m))
    assert len(list(cube.glob("*.png"))) == 200, "the test cube zip should hold 200 PNG slices"
    r = _workflow(tmp_path / "cube", [("cube", str(cube), 1000, 1000, {})])
    assert r.returncode != 0 and "lie above the threshold" in r.stderr and "invert" in r.stderr
    assert "grindstack QC" in r.stderr and (tmp_path / "cube/results/cube/qc/failed/threshold/histogram.png").exists()
    r = _workflow(tmp_path / "cube2", [("cube", str(cube), 1000, 1000, {"invert": "true"})])
    assert r.returncode == 0, r.stderr[-3000:]
    st = json.loads((tmp_path / "cube2/results/cube/mesh/whole_stats.json").read_text())
    assert abs(st["volume_mm3"] - 1e6) / 1e6 < 0.03 and st["components"] == 1
    assert all(abs(a - 100.0) < 2.0 for a in st["bbox_mm"]["size"])
