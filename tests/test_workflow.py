"""The Snakemake workflow end to end on the small `.test` configuration: dry runs, a full
run, and the incremental-rerun guarantees (exact job sets from `snakemake -n`)."""

import hashlib
import importlib.metadata
import json
import os
import re
import shutil

import numpy as np
import pytest
from workflow_run import REPO, copy_run, smk
from workflow_run import test_config as _copy_test_config

# End to end (Snakemake runs): `pytest -m 'not slow'` skips them, `make test` runs them all.
pytestmark = pytest.mark.slow


def planned_jobs(workdir, *extra):
    """{rule: set of wildcard-strings} that `snakemake -n` would run."""
    r = smk(workdir, *extra, "-n", "--quiet", "rules")  # targets first: --quiet takes several values
    out = r.stdout + r.stderr
    if "Nothing to be done" in out:
        return {}
    jobs = {}
    for line in out.splitlines():
        m = re.match(r"^(\w+)\s+(\d+)$", line.strip())
        if m and m.group(1) not in ("total", "job", "count"):
            jobs[m.group(1)] = int(m.group(2))
    # an empty plan only from "Nothing to be done": output this parser cannot read is an error,
    # not a pass of every "nothing reruns" test
    assert jobs, f"snakemake -n printed neither jobs nor 'Nothing to be done':\n{out[-3000:]}"
    return jobs


@pytest.fixture
def run_dir(demo_run):
    """The session's `.test` run (conftest.demo_run): the dry-run tests below edit its
    config or sheet and put it back (a `finally`), so that it stays complete."""
    return demo_run


def test_default_config_dry_run_lists_every_stage():
    # --forceall: every job is planned even where results/ is already complete (without it,
    # "Nothing to be done" would pass the test without checking any stage)
    r = smk(REPO, "-n", "--forceall", "--quiet", "rules")
    out = r.stdout + r.stderr
    # the demo's stacks fit one slab each: each registers in one job (the five phases by slab:
    # test_adding_a_specimen_adds_only_its_jobs)
    for rule in ("simulate", "register_single", "slice_video", "volume_slab", "volume", "threshold", "mesh", "turntable", "xray",
                 "side_by_side", "assemble", "assembly_turntable", "assembly_xray", "assembly_side_by_side",
                 "objects", "viewer_page", "assembly_viewer_page", "all"):
        assert re.search(rf"^\s*{rule}\s+\d+\s*$", out, re.M), (rule, out[-3000:])


def test_lint_only_complains_about_missing_envs():
    r = smk(REPO, "--lint", check=False)
    titles = re.findall(r"^\s+\* (.+?):?$", r.stdout + r.stderr, re.M)
    assert titles, "snakemake --lint printed no findings at all (did it run?)"
    others = [t for t in titles if "conda environment or container" not in t]
    assert not others, others


def test_end_to_end_outputs(run_dir):
    res = run_dir / "results"
    for sp in ("mini_part", "mini_counterpart"):
        tsv = (res / sp / "registered" / "transforms.tsv").read_text().splitlines()
        assert len(tsv) == 1 + 14
        stats = json.loads((res / sp / "mesh" / "whole_stats.json").read_text())
        assert stats["faces"] > 100 and stats["volume_mm3"] > 0
        for f in ("whole_turntable.mp4", "whole_poster.png", "whole.blend", "whole_xray.mp4"):
            assert (res / sp / "render" / f).stat().st_size > 0
        prov = json.loads((res / sp / "mesh" / "whole.provenance.json").read_text())
        # the versions of the libraries that made it (the job ran in this environment)
        assert prov["inputs"] and prov["versions"]["numpy"] == np.__version__
        assert prov["versions"]["bpy"] == importlib.metadata.version("bpy")
    # the dissection went through volume -> mesh -> render like the whole specimen, in the
    # same coordinates (its bounding box lies inside the whole one's)
    head = json.loads((res / "mini_part" / "mesh" / "head_stats.json").read_text())
    whole = json.loads((res / "mini_part" / "mesh" / "whole_stats.json").read_text())
    assert 0 < head["volume_mm3"] < whole["volume_mm3"]
    assert all(h >= w - 1e-6 for h, w in zip(head["bbox_mm"]["min"], whole["bbox_mm"]["min"], strict=True))
    assert (res / "mini_part" / "render" / "head_turntable.mp4").stat().st_size > 0
    vol = json.loads((res / "mini_part" / "volume" / "head.json").read_text())
    assert vol["spacing_um_zyx"] == [50.0, 40.0, 40.0]
    placement = json.loads((res / "assemblies" / "mini" / "placement.json").read_text())
    assert len(placement["parts"]) == 2
    assert (res / "assemblies" / "mini" / "render" / "turntable.mp4").stat().st_size > 0
    # the X-rays have the turntables' frames (4 of 96x96 px here), so side by side they pair up
    from grindstack.io.mp4 import probe_mp4

    for render_dir, stem in ((res / "mini_part" / "render", "whole_"), (res / "mini_part" / "render", "head_"),
                             (res / "assemblies" / "mini" / "render", "")):
        xray = probe_mp4(render_dir / f"{stem}xray.mp4")
        both = probe_mp4(render_dir / f"{stem}side_by_side.mp4")
        assert (xray["frames"], xray["width"], xray["height"]) == (4, 96, 96), render_dir
        assert (both["frames"], both["width"], both["height"]) == (4, 192, 96), render_dir
        assert (render_dir / f"{stem}xray_poster.png").stat().st_size > 0
    xprov = json.loads((res / "assemblies" / "mini" / "render" / "xray.provenance.json").read_text())
    assert xprov["parameters"]["mode"] == "fossil" and len(xprov["result"]["parts"]) == 2


def test_meshes_lie_on_the_simulated_truth(run_dir):
    """Known answer through the whole workflow (photos -> registration -> crop -> volume with
    50 µm slices and 40 µm pixels -> threshold -> mesh in mm): each specimen's mesh lies on
    the simulator's true fossil surface in the registered frame. Nothing is retouched here,
    so a stray grain or matrix speck the island rules keep would stand as an extra island away
    from the fossil (the median and the truth -> mesh direction are not affected by them)."""
    from grindstack.mesh import point_surface_distances
    from grindstack.meshio import read_mesh
    from grindstack.simulate.truth import truth_surface_mm

    res = run_dir / "results"
    for sp, run in (("mini_part", "part"), ("mini_counterpart", "counterpart")):
        c = json.loads((res / sp / "registered" / "crop.json").read_text())
        vt, ft = truth_surface_mm(res / "simulated" / "mini" / run, (c["x0"], c["y0"], c["x1"], c["y1"]))
        vm, fm = read_mesh(res / sp / "mesh" / "whole.ply")
        d_mt = point_surface_distances(vm, vt, ft) / 0.04
        d_tm = point_surface_distances(vt, vm, fm) / 0.04
        # (measured: medians 0.56 / 0.42 voxel, truth -> mesh means 0.92 / 0.66 voxel)
        assert np.median(d_mt) < 0.75 and d_tm.mean() < 1.25, (sp, np.median(d_mt), d_tm.mean())
        # the measure sees a frame error: the same mesh two slices (0.1 mm) off in z fails it
        shifted = vm + [0.0, 0.0, 0.1]
        assert np.median(point_surface_distances(shifted, vt, ft) / 0.04) > 1.8 * np.median(d_mt)  # 2.2 / 2.7


def test_html_report(run_dir, tmp_path):
    smk(run_dir, "--report", str(tmp_path / "report.html"))  # written outside the shared run
    html = (tmp_path / "report.html").read_text(errors="replace")
    for text in ("Registration", "Threshold", "Mesh", "Renders", "mini_part", "mini_counterpart"):
        assert text in html, text


def test_nothing_to_do_after_a_run(run_dir):
    assert planned_jobs(run_dir) == {}


def _mask_for(run_dir, specimen):
    res = run_dir / "results" / specimen / "registered" / "slices"
    first = sorted(res.glob("*.png"))[3]
    from grindstack.io import image_info, write_image

    info = image_info(first)
    mask = np.zeros((info.height, info.width, 3), np.uint8)
    mask[10:30, 10:30] = (255, 0, 0)
    d = run_dir / "retouch" / specimen
    d.mkdir(parents=True, exist_ok=True)
    write_image(d / f"{first.stem}.png", mask)
    return d / f"{first.stem}.png"


def test_editing_a_mask_reruns_only_that_specimen_downstream(run_dir, tmp_path):
    run_dir = copy_run(run_dir, tmp_path / "run copy")  # this test runs jobs: on its own copy
    assert planned_jobs(run_dir) == {}  # the copy is complete where it lies
    mask = _mask_for(run_dir, "mini_part")
    jobs = planned_jobs(run_dir)
    assert jobs == {  # the whole specimen and its dissection "head"; not registration
        "volume_slab": 2,  # the first slab of each (the mask's slice is the first): not the other 2 x 2
        "volume": 2,
        "threshold": 1,
        "mesh": 2,
        "turntable": 2,
        "xray": 2,
        "side_by_side": 2,
        "assemble": 1,
        "assembly_turntable": 1,
        "assembly_xray": 1,
        "assembly_side_by_side": 1,
        "qc_specimen": 1,
        "qc_report": 1,
        "objects": 1,  # the viewer pages of the specimen and of the assembly
        "viewer_page": 1,
        "assembly_viewer_page": 1,
        "all": 1,
    }, jobs
    # the jobs that read the mask (the first slab of each: the rest above only follow from
    # theirs) run; they read it and leave it as it was, and then have nothing left to do
    slabs = [f"results/mini_part/volume/slabs/{recon}/0000.provenance.json" for recon in ("whole", "head")]
    before = hashlib.sha256(mask.read_bytes()).hexdigest()
    smk(run_dir, "--cores", "2", *slabs)
    assert hashlib.sha256(mask.read_bytes()).hexdigest() == before  # masks are never written
    for slab in slabs:
        inputs = [i["path"] for i in json.loads((run_dir / slab).read_text())["inputs"]]
        assert f"retouch/mini_part/{mask.name}" in inputs, (slab, inputs)
    assert planned_jobs(run_dir, *slabs) == {}
    # touching without changing the pixels reruns nothing (checksum comparison)
    os.utime(mask)
    assert planned_jobs(run_dir, *slabs) == {}


def test_render_parameter_reruns_only_renders(run_dir):
    cfg = run_dir / "config" / "config.yaml"
    text = cfg.read_text()
    assert "samples: 4" in text  # else the edit below changes nothing
    cfg.write_text(text.replace("samples: 4", "samples: 5"))
    try:
        jobs = planned_jobs(run_dir)
        # the side-by-side videos hold the turntables; the X-rays do not depend on them; the QC
        # page shows the posters
        assert jobs == {"turntable": 3, "assembly_turntable": 1, "side_by_side": 3, "assembly_side_by_side": 1,
                        "qc_specimen": 2, "qc_report": 1, "all": 1}, jobs
    finally:
        cfg.write_text(text)


def test_registration_parameter_reruns_that_specimen_from_registration(run_dir):
    sheet = run_dir / "config" / "specimens.tsv"
    text = sheet.read_text()
    lines = text.splitlines()
    lines[0] += "\tcorner"
    lines[1] += "\tauto"
    lines[2] += "\ttop-left"  # mini_counterpart: an explicit corner is a registration parameter
    sheet.write_text("\n".join(lines) + "\n")
    try:
        jobs = planned_jobs(run_dir)
        assert jobs.get("register") == 1 and "simulate" not in jobs
        assert jobs.get("assemble") == 1 and jobs.get("turntable") == 1
    finally:
        sheet.write_text(text)


def test_adding_a_specimen_adds_only_its_jobs(run_dir):
    sheet = run_dir / "config" / "specimens.tsv"
    text = sheet.read_text()
    extra = run_dir / "extra_photos"
    shutil.copytree(run_dir / "results" / "simulated" / "mini" / "part" / "photos", extra, dirs_exist_ok=True)
    sheet.write_text(text + "extra\textra_photos\t50\t40\n")
    try:
        jobs = planned_jobs(run_dir)
        # 14 slices in slabs of 5: three of each slab job
        assert jobs == {"register_datum": 1, "register_fit": 3, "register_plan": 1, "register_warp": 3, "register": 1,
                        "slice_video": 1, "volume_slab": 3, "volume": 1, "threshold": 1, "mesh": 1, "turntable": 1,
                        "xray": 1, "side_by_side": 1, "qc_specimen": 1, "qc_report": 1, "objects": 1,
                        "viewer_page": 1, "all": 1}, jobs
    finally:
        sheet.write_text(text)
        shutil.rmtree(extra)


def test_bad_sheet_fails_before_any_job(tmp_path):
    d = _copy_test_config(tmp_path)
    (d / "config" / "specimens.tsv").write_text(
        "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\n../x\tphotos\t50\t40\n"
    )
    r = smk(d, "-n", check=False)
    assert r.returncode != 0
    assert "line 2, column specimen" in r.stderr + r.stdout
    assert not (d / "results").exists()


def test_missing_raw_dir_fails_at_parse_time(tmp_path):
    d = _copy_test_config(tmp_path)
    (d / "config" / "specimens.tsv").write_text(
        "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\nreal\tno/such/folder\t50\t40\n"
    )
    r = smk(d, "-n", check=False)
    assert r.returncode != 0
    assert "raw_dir 'no/such/folder' does not exist" in r.stderr + r.stdout


def test_unknown_assembly_part_is_an_error(tmp_path):
    d = _copy_test_config(tmp_path)
    cfg = d / "config" / "config.yaml"
    text = cfg.read_text()
    assert "part: mini_counterpart" in text  # else the edit below changes nothing
    cfg.write_text(text.replace("part: mini_counterpart", "part: mini_nonexistent"))
    r = smk(d, "-n", check=False)
    assert r.returncode != 0
    assert "part 'mini_nonexistent'" in r.stderr + r.stdout
