"""Faults and determinism on the `.test` workflow: a run killed (SIGKILL) during
registration, meshing or rendering completes on rerun with outputs equal to those of an
uninterrupted run; raw photos and masks are byte-identical after runs (failed or not);
the same inputs give byte-identical transforms, volumes and meshes."""

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from workflow_run import REPO, copy_run, smk

from grindstack.io import image_info, read_image, write_image

TARGETS = {
    "register_warp": ["results/mini_part/registered/crop.json"],
    "mesh": ["results/mini_part/mesh/whole_stats.json"],
    "turntable": ["results/mini_part/render/whole_turntable.mp4"],
}
BYTE_EQUAL = [
    "results/mini_part/registered/transforms.tsv",
    "results/mini_part/registered/crop.json",
    "results/mini_part/volume/whole.tif",
    "results/mini_part/volume/whole.nrrd",
    "results/mini_part/threshold/threshold.json",
    "results/mini_part/mesh/whole.ply",
    "results/mini_part/mesh/whole.stl",
    "results/mini_part/mesh/whole.obj",  # its header once held the temporary file's name
    "results/mini_part/mesh/whole.glb",
    "results/mini_part/mesh/whole_stats.json",  # the seconds are in whole_timing.json
]


def sha(p: Path) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def tree_hashes(d: Path) -> dict:
    return {str(p.relative_to(d)): sha(p) for p in sorted(Path(d).rglob("*")) if p.is_file()}


def fresh(tmp_path: Path, name: str) -> Path:
    d = tmp_path / name
    shutil.copytree(REPO / ".test" / "config", d / "config")
    return d


@pytest.fixture
def reference(demo_run):
    """The session's uninterrupted `.test` run (conftest.demo_run): only read here."""
    return demo_run


def _kill_during(workdir: Path, rule: str, targets: list[str], timeout_s: float = 240, extra=()):
    """Start snakemake, wait until `rule` has started its work, SIGKILL the whole run."""
    cmd = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "--directory", str(workdir),
           "--cores", "1", *extra, *targets]
    proc = subprocess.Popen(cmd, cwd=workdir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, env=dict(os.environ, MPLBACKEND="Agg"))
    logs = workdir / "results" / "logs" / rule
    t0 = time.time()
    try:
        while time.time() - t0 < timeout_s:
            started = [p for p in logs.rglob("*.log")] if logs.exists() else []
            if any("start" in p.read_text(errors="replace") for p in started):
                time.sleep(0.3)  # let it get some work done
                break
            if proc.poll() is not None:
                pytest.fail(f"snakemake finished before {rule} could be interrupted")
            time.sleep(0.05)
        else:
            pytest.fail(f"{rule} never started")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["register_warp", "mesh", "turntable"])
def test_killed_run_completes_on_rerun_with_equal_outputs(reference, tmp_path, rule):
    # a copy of the complete run with `rule` forced to run again (its jobs and what follows
    # for the target), killed while it works: the stages before it are not recomputed (a
    # fresh run to the target is test_determinism_byte_identical's)
    d = copy_run(reference, tmp_path / "killed")
    shutil.rmtree(d / "results" / "logs" / rule)  # the run's own start lines, not the copy's
    _kill_during(d, rule, TARGETS[rule], extra=("--forcerun", rule))
    # atomic outputs: nothing half-written under its final name
    leftovers = [p for p in (d / "results").rglob("*") if p.is_file() and ".tmp" in p.name]
    named = [p for p in leftovers if not p.name.startswith(".")]
    assert not named, named  # a SIGKILL can leave a (hidden) temporary, never a final name
    # a SIGKILL leaves Snakemake's lock behind: the documented recovery is --unlock, then rerun
    smk(d, "--unlock")
    smk(d, "--cores", "2", "--rerun-incomplete", *TARGETS[rule])
    # the rerun made every product of its target (registration alone: its transforms and crop)
    expected = BYTE_EQUAL[:2] if rule == "register_warp" else BYTE_EQUAL
    assert not [rel for rel in expected if not (d / rel).exists()], [rel for rel in expected if not (d / rel).exists()]
    for rel in expected:
        assert sha(d / rel) == sha(reference / rel), rel
    if rule == "turntable":
        blend = "results/mini_part/render/whole.blend"  # issue #29, 15: the same scene bytes
        assert sha(d / blend) == sha(reference / blend)
        a = read_image(d / "results/mini_part/render/whole_poster.png").astype(int)
        b = read_image(reference / "results/mini_part/render/whole_poster.png").astype(int)
        assert np.abs(a - b).mean() < 2.0


@pytest.mark.slow
def test_determinism_byte_identical(reference, tmp_path):
    d = fresh(tmp_path, "again")
    smk(d, "--cores", "2", *TARGETS["mesh"])
    for rel in BYTE_EQUAL:
        assert sha(d / rel) == sha(reference / rel), rel
    timing = json.loads((d / "results/mini_part/mesh/whole_timing.json").read_text())
    assert timing["timings_s"]["total_s"] > 0
    assert "timings_s" not in json.loads((d / "results/mini_part/mesh/whole_stats.json").read_text())
    slices = tree_hashes(reference / "results/mini_part/registered/slices")
    pngs = [name for name in slices if name.endswith(".png")]  # (and Snakemake's .snakemake_timestamp)
    assert len(pngs) == 14, sorted(slices)  # mini_part: 14 slices (the 28-slice nodule split in two)
    assert tree_hashes(d / "results/mini_part/registered/slices") == slices


@pytest.mark.slow
def test_raw_photos_and_masks_untouched_by_good_and_failed_runs(reference, tmp_path):
    d = fresh(tmp_path, "user data")
    raw = d / "my photos"
    shutil.copytree(reference / "results/simulated/mini/part/photos", raw)
    (d / "config" / "specimens.tsv").write_text(
        "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\nuser\tmy photos\t50\t40\n")
    cfg = d / "config" / "config.yaml"
    conf = yaml.safe_load(cfg.read_text())
    conf["assemblies"], conf["dissections"] = {}, {}
    cfg.write_text(yaml.safe_dump(conf))
    first = sorted((reference / "results/mini_part/registered/slices").glob("*.png"))[2]
    info = image_info(first)
    masks = d / "retouch" / "user"
    masks.mkdir(parents=True)
    m = np.zeros((info.height, info.width, 3), np.uint8)
    m[5:15, 5:15] = (255, 0, 0)
    write_image(masks / f"{first.stem}.png", m)
    before = {**tree_hashes(raw), **{f"m/{k}": v for k, v in tree_hashes(masks).items()}}
    assert len(before) == 14 + 1, sorted(before)  # the 14 photos of mini_part and the one mask
    smk(d, "--cores", "2", "results/user/mesh/whole_stats.json")
    # a failed run: a mask of the wrong size stops the volume job with a clear message
    write_image(masks / "slice_0005.png", np.zeros((7, 9, 3), np.uint8))
    before["m/slice_0005.png"] = sha(masks / "slice_0005.png")
    r = smk(d, "--cores", "2", "results/user/mesh/whole_stats.json", check=False)
    assert r.returncode != 0
    # the mask's slice is in the first slab (slabs of 5): its volume_slab job stops
    log = (d / "results/logs/volume_slab/user/whole/0000.log").read_text()
    assert "slice_0005.png" in log and f"{info.width}" in log
    after = {**tree_hashes(raw), **{f"m/{k}": v for k, v in tree_hashes(masks).items()}}
    assert after == before


# ----------------------------------------------------------------------------- issue 20: bad input the
# single-file checks missed (each case: the error names the file/row, the figure and the fix)

SHEET_HEADER = "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\n"


@pytest.fixture(scope="module")
def small_pair(tmp_path_factory):
    """A small simulated split pair (6 + 6 photos of 200x240 px, BMP), registered with the
    library (as the register rule does) into <run>/reg/."""
    from grindstack.io import discover_slices
    from grindstack.params import RegisterParams
    from grindstack.register.specimen import register_specimen
    from grindstack.simulate import simulate_run

    root = tmp_path_factory.mktemp("pair20")
    simulate_run(root, seed=11, n_slices=12, height=200, width=240, pixel_size_um=40.0, slice_spacing_um=50.0)
    for run in ("part", "counterpart"):
        rd = root / run / "reg"
        register_specimen(discover_slices(root / run / "photos", order="ascending", allow_gaps=False), rd / "slices", transforms_tsv=rd / "transforms.tsv",
                          crop_json=rd / "crop.json", drift_png=rd / "drift.png", residual_png=rd / "residual.png",
                          params=RegisterParams(method="fiducial"))
    return root


def user_workdir(tmp_path: Path, rows: dict, assemblies: dict | None = None) -> Path:
    """A workflow folder with the .test config, its own sheet (``{id: raw_dir}``, 50 µm
    slices, 40 µm pixels) and no simulate entries, dissections or assemblies unless given."""
    d = tmp_path / "wf"
    shutil.copytree(REPO / ".test" / "config", d / "config")
    (d / "config" / "specimens.tsv").write_text(
        SHEET_HEADER + "".join(f"{sp}\t{raw}\t50\t40\n" for sp, raw in rows.items()), encoding="utf-8")
    cfg = d / "config" / "config.yaml"
    conf = yaml.safe_load(cfg.read_text())
    conf["simulate"], conf["dissections"], conf["assemblies"] = {}, {}, assemblies or {}
    cfg.write_text(yaml.safe_dump(conf))
    return d


def one_line_error(r) -> str:
    """The `grindstack: ...` line of a failed parse (exactly one)."""
    assert r.returncode != 0
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.startswith("grindstack: ")]
    assert len(lines) == 1, r.stdout + r.stderr
    return lines[0]


def _copy_photos(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# 1. an assembly whose parts are one specimen, or two specimens with the same photos


@pytest.mark.slow
def test_assembly_of_one_specimen_twice_fails_at_parse_time(small_pair, tmp_path):
    photos = small_pair / "part" / "photos"
    d = user_workdir(tmp_path, {"P": str(photos), "C": str(small_pair / "counterpart" / "photos")},
                     {"self": {"parts": [{"part": "P"}, {"part": "P", "placement": "auto"}]}})
    msg = one_line_error(smk(d, "-n", check=False))
    assert "assemblies: self: part 'P' is listed twice" in msg and "counterpart's own specimen" in msg
    # a different reconstruction of the same specimen, placed automatically against it
    conf = yaml.safe_load((d / "config" / "config.yaml").read_text())
    conf["dissections"] = {"P": {"head": {"slices": [0, 2]}}}
    conf["assemblies"] = {"self": {"parts": [{"part": "P"}, {"part": "P/head"}]}}
    (d / "config" / "config.yaml").write_text(yaml.safe_dump(conf))
    msg = one_line_error(smk(d, "-n", check=False))
    assert "'P/head' would be placed automatically against 'P'" in msg and "same specimen 'P'" in msg
    # the real pair is accepted (and the dry run plans the assembly)
    conf["assemblies"] = {"pair": {"parts": [{"part": "P"}, {"part": "C", "placement": "auto"}]}}
    (d / "config" / "config.yaml").write_text(yaml.safe_dump(conf))
    r = smk(d, "-n", "--quiet", "rules")
    assert re.search(r"^\s*assemble\s+1\s*$", r.stdout + r.stderr, re.M)


@pytest.mark.slow
def test_assembly_of_two_specimens_with_the_same_photos_fails_at_parse_time(small_pair, tmp_path):
    photos = small_pair / "part" / "photos"
    d = user_workdir(tmp_path, {"P": str(photos), "P2": "copy of P"},
                     {"pair": {"parts": [{"part": "P"}, {"part": "P2", "placement": "auto"}]}})
    _copy_photos(photos, d / "copy of P")
    msg = one_line_error(smk(d, "-n", check=False))
    assert "specimens 'P' and 'P2' are the same grinding run" in msg
    assert "same first and last photo" in msg and "raw_dir column" in msg
    # the same folder under two ids
    (d / "config" / "specimens.tsv").write_text(SHEET_HEADER + f"P\t{photos}\t50\t40\nP2\t{photos}\t50\t40\n")
    assert "both have raw_dir" in one_line_error(smk(d, "-n", check=False))
    # renamed copies with a recorded provenance: the recorded SHA-256 checksums match
    shutil.rmtree(d / "copy of P")
    (d / "copy of P").mkdir()
    for i, p in enumerate(sorted(photos.iterdir())):
        shutil.copy(p, d / "copy of P" / f"cp_{i:03d}.bmp")
    (d / "config" / "specimens.tsv").write_text(SHEET_HEADER + f"P\t{photos}\t50\t40\nP2\tcopy of P\t50\t40\n")
    assert "same first and last photo" in one_line_error(smk(d, "-n", check=False))


@pytest.mark.slow
def test_recorded_checksums_catch_a_copy_the_cheap_identity_misses(small_pair, tmp_path, monkeypatch):
    """The provenance of two registrations records the same SHA-256 for most photos (the
    last photo differs, so the cheap identity of first and last photo does not see it)."""
    from grindstack.provenance import write_provenance

    photos = small_pair / "part" / "photos"
    d = user_workdir(tmp_path, {"P": "a", "P2": "b"},
                     {"pair": {"parts": [{"part": "P"}, {"part": "P2", "placement": "auto"}]}})
    _copy_photos(photos, d / "a")
    _copy_photos(photos, d / "b")
    last = sorted((d / "b").iterdir())[-1]
    shutil.copy(small_pair / "counterpart" / "photos" / sorted(os.listdir(small_pair / "counterpart" / "photos"))[0],
                last)
    assert smk(d, "-n", check=False).returncode == 0  # no record yet: the cheap identity differs
    monkeypatch.chdir(d)  # the paths in the record are relative to the workflow folder, as in a real run
    for sp, raw in (("P", "a"), ("P2", "b")):
        reg = d / "results" / sp / "registered"
        reg.mkdir(parents=True)
        write_provenance(reg / "transforms.provenance.json", params={},
                         inputs=[Path(raw) / p.name for p in sorted((d / raw).iterdir())])
    msg = one_line_error(smk(d, "-n", check=False))
    assert "5 of their photos have the same SHA-256 in results/P/registered/transforms.provenance.json" in msg


def _first_slice_part(name: str, reg: Path, mesh: Path, placement: str) -> dict:
    return {"name": name, "mesh_ply": mesh, "slices_dir": reg / "slices", "transforms_tsv": reg / "transforms.tsv",
            "pixel_size_um": 40.0, "slice_spacing_um": 50.0, "placement": placement}


def test_face_match_refuses_a_part_matched_to_itself(small_pair, tmp_path):
    from grindstack.assemble import assemble_parts
    from grindstack.assemble.assembly import _check_distinct_halves
    from grindstack.io import InputError
    from grindstack.meshio import export_mesh

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    export_mesh(v, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]), ply=tmp_path / "m.ply")
    part = small_pair / "part" / "reg"
    shutil.copytree(part, tmp_path / "copy")  # the same slices in another folder
    out = tmp_path / "out"
    kw = dict(out_glb=out / "m.glb", out_ply=out / "m.ply", out_stl=out / "m.stl", placement_json=out / "p.json",
              parts_dir=out / "parts")
    for other, why in ((part, "the same folder"), (tmp_path / "copy", "identical pixels")):
        parts = [_first_slice_part("P", part, tmp_path / "m.ply", "identity"),
                 _first_slice_part("P2", other, tmp_path / "m.ply", "auto")]
        with pytest.raises(InputError, match=rf"'P2': its first registered slice is the same image as that of "
                                             rf"the reference 'P' \({why}\).*own raw_dir"):
            assemble_parts(parts, **kw)
    assert not out.exists() or not (out / "p.json").exists()
    # the real counterpart passes the check
    ref, cp = (read_image(sorted((small_pair / r / "reg" / "slices").glob("*.png"))[0]) for r in ("part", "counterpart"))
    _check_distinct_halves({"name": "P"}, {"name": "C"}, ref, cp)


# 2. a photo replaced by different content with an older mtime


@pytest.mark.slow
def test_photo_replaced_by_an_older_copy_reruns_and_verify_names_it(small_pair, tmp_path):
    d = user_workdir(tmp_path, {"user": "photos"})
    photos = _copy_photos(small_pair / "part" / "photos", d / "photos")
    target = "results/user/registered/crop.json"
    smk(d, "--cores", "2", target)
    verify = [sys.executable, "-m", "grindstack", "verify"]
    r = subprocess.run(verify, cwd=d, capture_output=True, text=True)
    assert r.returncode == 0 and "all 6 input files of 1 products match" in r.stdout, r.stdout + r.stderr
    r = smk(d, "-n", target)
    assert "Nothing to be done" in r.stdout + r.stderr
    # restore an "older" photo: other content, its time set back (cp -p / rsync -a)
    victim = sorted(photos.iterdir())[3]
    old, original = victim.stat(), victim.read_bytes()
    victim.write_bytes((small_pair / "counterpart" / "photos" / victim.name).read_bytes())
    os.utime(victim, ns=(old.st_atime_ns - 10**12, old.st_mtime_ns - 10**12))
    r = smk(d, target, "-n", "--quiet", "rules")
    assert re.search(r"^\s*register\s+1\s*$", r.stdout + r.stderr, re.M), r.stdout + r.stderr
    r = subprocess.run(verify, cwd=d, capture_output=True, text=True)
    assert r.returncode == 1
    assert f"CHANGED: photos/{victim.name} differs from its SHA-256 in results/user/registered/" in r.stdout
    # --forcerun of the datum document reruns every registration job that read the photos
    forcerun = r.stdout[r.stdout.index("--forcerun"):].split()
    assert "results/user/registered/plan/datum.json" in forcerun, r.stdout
    # the right photo back, again with an old time: reruns, and then everything matches
    victim.write_bytes(original)
    os.utime(victim, ns=(old.st_atime_ns - 2 * 10**12, old.st_mtime_ns - 2 * 10**12))
    r = smk(d, target, "-n", "--quiet", "rules")
    assert re.search(r"^\s*register\s+1\s*$", r.stdout + r.stderr, re.M), r.stdout + r.stderr
    smk(d, "--cores", "2", target)
    assert subprocess.run(verify, cwd=d, capture_output=True, text=True).returncode == 0


@pytest.mark.slow
def test_mask_replaced_by_an_older_copy_verify_names_it_and_the_slab_to_remake(small_pair, tmp_path):
    """Each volume slab records the masks it read: a mask repainted and given an old time
    (which Snakemake's time check does not see) is named by verify with its slab store."""
    d = user_workdir(tmp_path, {"user": "photos"})
    _copy_photos(small_pair / "part" / "photos", d / "photos")
    smk(d, "--cores", "2", "results/user/registered/crop.json")
    first = sorted((d / "results" / "user" / "registered" / "slices").glob("*.png"))[0]
    h, w = read_image(first).shape[:2]
    mask = d / "retouch" / "user" / first.name
    mask.parent.mkdir(parents=True)
    m = np.zeros((h, w, 3), np.uint8)
    m[: h // 4, : w // 4] = (255, 0, 0)
    write_image(mask, m)
    target = "results/user/volume/whole.json"
    smk(d, "--cores", "2", target)
    verify = [sys.executable, "-m", "grindstack", "verify"]
    r = subprocess.run(verify, cwd=d, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    slab0 = json.loads((d / "results/user/volume/slabs/whole/0000.provenance.json").read_text())
    assert f"retouch/user/{first.name}" in [i["path"] for i in slab0["inputs"]]
    slab1 = json.loads((d / "results/user/volume/slabs/whole/0001.provenance.json").read_text())
    assert not any(i["path"].startswith("retouch/") for i in slab1["inputs"])  # the other slab's masks only
    # repaint the mask, its time set back: Snakemake sees nothing to do, verify sees the change
    old = mask.stat()
    m[: h // 4, : w // 4] = (0, 255, 0)
    write_image(mask, m)
    os.utime(mask, ns=(old.st_atime_ns - 10**12, old.st_mtime_ns - 10**12))
    assert "Nothing to be done" in (lambda r: r.stdout + r.stderr)(smk(d, "-n", target))
    r = subprocess.run(verify, cwd=d, capture_output=True, text=True)
    assert r.returncode == 1
    assert f"CHANGED: retouch/user/{first.name} differs from its SHA-256 in results/user/volume/slabs/whole/" in r.stdout
    forcerun = r.stdout[r.stdout.index("--forcerun"):].split()[1:]
    assert forcerun == ["results/user/volume/slabs/whole/0000.zarr"], r.stdout
    r = smk(d, target, "-n", "--quiet", "rules", "--forcerun", *forcerun)
    assert re.search(r"^\s*volume_slab\s+1\s*$", r.stdout + r.stderr, re.M), r.stdout + r.stderr
    smk(d, "--cores", "2", target, "--forcerun", *forcerun)
    assert subprocess.run(verify, cwd=d, capture_output=True, text=True).returncode == 0


# 4. schema defaults inside nested mappings


@pytest.mark.slow
def test_assembly_without_optional_keys_builds_the_dag(tmp_path):
    d = fresh(tmp_path, "defaults")
    cfg = d / "config" / "config.yaml"
    conf = yaml.safe_load(cfg.read_text())
    for key in ("icp_refine", "gap_mm"):
        del conf["assemblies"]["mini"][key]
    del conf["dissections"]["mini_part"]["head"]["roi_mode"]
    del conf["simulate"]["mini"]["image_format"]
    cfg.write_text(yaml.safe_dump(conf))
    r = smk(d, "-n", "--quiet", "rules")
    assert re.search(r"^\s*assemble\s+1\s*$", r.stdout + r.stderr, re.M), r.stdout + r.stderr


# 5. raw_dir a multi-page TIFF file; 8. a stack of one slice; 10. a 64-character id


@pytest.mark.slow
def test_raw_dir_may_be_a_multipage_tiff_file(tmp_path):
    import tifffile

    long_id = "NHM-PI-" + "".join(f"{i:02d}" for i in range(28)) + "x"  # 64 characters, not periodic
    assert len(long_id) == 64
    d = user_workdir(tmp_path, {long_id: "ct/stack.tif", "single": "ct/one.tif", "lonely": "one photo"})
    (d / "ct").mkdir()
    tifffile.imwrite(d / "ct" / "stack.tif", np.zeros((5, 64, 64), np.uint16), photometric="minisblack")
    tifffile.imwrite(d / "ct" / "one.tif", np.zeros((64, 64), np.uint16))
    (d / "one photo").mkdir()
    write_image(d / "one photo" / "slice_0001.png", np.zeros((64, 64, 3), np.uint8))
    msg = one_line_error(smk(d, "-n", check=False))
    assert "specimen 'single': raw_dir 'ct/one.tif' has 1 slice" in msg and "needs at least 2 slices" in msg
    (d / "config" / "specimens.tsv").write_text(SHEET_HEADER + f"{long_id}\tct/stack.tif\t50\t40\n"
                                                "lonely\tone photo\t50\t40\n")
    msg = one_line_error(smk(d, "-n", check=False))
    assert "specimen 'lonely': raw_dir 'one photo' has 1 slice (one photo/slice_0001.png)" in msg
    assert "add the photos or fix the raw_dir column" in msg
    (d / "config" / "specimens.tsv").write_text(SHEET_HEADER + f"{long_id}\tct/stack.tif\t50\t40\n"
                                                "other\tct/notes.txt\t50\t40\n")
    (d / "ct" / "notes.txt").write_text("x")
    assert "raw_dir 'ct/notes.txt' is a single .txt file" in one_line_error(smk(d, "-n", check=False))
    (d / "config" / "specimens.tsv").write_text(SHEET_HEADER + f"{long_id}\tct/stack.tif\t50\t40\n")
    r = smk(d, f"results/{long_id}/registered/crop.json", "-n", "--quiet", "rules")
    assert re.search(r"^\s*register_single\s+1\s*$", r.stdout + r.stderr, re.M)  # a small stack: one job


def test_register_reads_a_multipage_tiff_raw_dir(tmp_path):
    """The job itself: the pages of the TIFF given as raw_dir are the slices."""
    import tifffile

    from grindstack.io import discover_slices

    vol = np.random.default_rng(3).integers(0, 65535, (4, 20, 24), dtype=np.uint16)
    tifffile.imwrite(tmp_path / "stack.tif", vol, photometric="minisblack")
    s = discover_slices(tmp_path / "stack.tif", order="ascending", allow_gaps=False)
    assert [x.name for x in s] == ["stack_p0001", "stack_p0002", "stack_p0003", "stack_p0004"]
    assert np.array_equal(read_image(s[2].path, s[2].page)[:, :, 0], vol[2])
    assert [x.page for x in discover_slices(tmp_path / "stack.tif", order="descending", allow_gaps=False)] == [3, 2, 1, 0]


# 12. a JPEG with an EXIF orientation tag is turned as a viewer shows it


def _jpeg_with_orientation(path: Path, rgb: np.ndarray, orientation: int) -> Path:
    from PIL import Image

    im = Image.fromarray(rgb)
    exif = im.getexif()
    exif[0x0112] = orientation
    im.save(path, exif=exif, quality=95)
    return path


def test_exif_orientation_is_honoured_as_a_viewer_shows_it(tmp_path, caplog):
    import logging

    from PIL import Image, ImageOps

    from grindstack.io import check_slices, discover_slices

    rgb = np.zeros((30, 40, 3), np.uint8)
    rgb[:6, :12] = 255  # a white block at the top left, a green one at the bottom right
    rgb[20:, 32:] = (0, 255, 0)
    for o in range(1, 9):
        p = _jpeg_with_orientation(tmp_path / f"o{o}.jpg", rgb, o)
        viewer = np.asarray(ImageOps.exif_transpose(Image.open(p)))
        ours = read_image(p)
        assert ours.shape == viewer.shape, o
        assert np.abs(ours.astype(int) - viewer).max() <= 2, o
        info = image_info(p)
        assert (info.height, info.width) == viewer.shape[:2] and info.orientation == o
    # a camera that tags every photo "turned 90° clockwise": the stack is checked as displayed
    run = tmp_path / "run"
    run.mkdir()
    for i in range(3):
        _jpeg_with_orientation(run / f"IMG_{i + 1}.jpg", rgb, 6)
    with caplog.at_level(logging.INFO):
        info = check_slices(discover_slices(run, order="ascending", allow_gaps=False), log=logging.getLogger("t"))
    assert (info.width, info.height) == (30, 40)
    assert "3 of 3 photos carry an orientation tag" in caplog.text and "turned 90° clockwise" in caplog.text
    # one photo tagged, the others not: the sizes as displayed differ, and the error says why
    _jpeg_with_orientation(run / "IMG_4.jpg", rgb, 1)
    from grindstack.io import InputError

    with pytest.raises(InputError, match=r"IMG_4.jpg \(40x30\).*carry an EXIF orientation tag.*same way up"):
        check_slices(discover_slices(run, order="ascending", allow_gaps=False))


@pytest.mark.slow
def test_raw_dir_inside_the_results_fails_at_parse_time(tmp_path):
    """Issue #29, 8: a raw_dir inside results/ (deleted by Snakemake as an output) is refused."""
    d = user_workdir(tmp_path, {"again": "results/mini_part/registered/slices"})
    (d / "results" / "mini_part" / "registered" / "slices").mkdir(parents=True)
    msg = one_line_error(smk(d, "-n", check=False))
    assert "specimen 'again': raw_dir 'results/mini_part/registered/slices' lies inside results/" in msg
    assert "copy those files to a folder outside results/" in msg


# issue #29: 9. a photo name with `<word>` in it; 14. the end-of-run summary of a failed run


def _tiny_photos(folder: Path, names: list[str], heights: list[int]) -> None:
    rng = np.random.default_rng(29)
    for name, h in zip(names, heights, strict=True):
        write_image(folder / name, rng.integers(0, 255, (h, 200, 3), dtype=np.uint8))


@pytest.mark.slow
def test_a_photo_name_with_a_path_variable_stops_the_plan_in_one_line(tmp_path):
    """Snakemake reads `<script>` in an input path as a path variable and used to stop with
    UndefinedPathvarException; the sheet check names the photo and the rename first."""
    d = user_workdir(tmp_path, {"u": "photos"})
    _tiny_photos(d / "photos", ["s001.png", "<script>_0002.png", "s003.png"], [160] * 3)
    r = smk(d, "-n", check=False)
    assert "Pathvar" not in r.stdout + r.stderr
    assert one_line_error(r) == (
        "grindstack: config/specimens.tsv: specimen 'u': photo 'photos/<script>_0002.png' has '<' or '>' in its "
        "name, which Snakemake reads as a path variable and a web page as markup; rename it without '<' and '>' "
        "(e.g. 'script_0002.png')")


@pytest.mark.slow
def test_a_run_that_fails_on_bad_input_says_so_and_where(tmp_path):
    """A photo of another size stops the registration's datum phase before any check (here in
    register_single: three small photos register in one job): the end-of-run summary says the
    run failed, in which rule, its log and the error, and claims no clean QC."""
    d = user_workdir(tmp_path, {"u": "photos"})
    _tiny_photos(d / "photos", ["s001.png", "s002.png", "s003.png"], [160, 150, 160])
    r = smk(d, "--cores", "1", "results/u/registered/plan/datum.json", check=False)
    assert r.returncode != 0
    out = r.stdout + r.stderr
    assert ("grindstack: the run FAILED in rule register_single (log results/logs/register_single/u.log): mixed "
            "image sizes: s001.png is 200x160 but s002.png (200x150)") in out
    assert "no warnings or errors" not in out


# issue #29, 16: results/ and .snakemake/ copied into another clone of the same commit


@pytest.mark.slow
def test_a_project_moved_to_another_clone_does_not_rerun(tmp_path):
    """The clone's files all have fresh times (as `git clone` gives them); the workflow
    folder is copied with its times (`cp -a`). Snakemake's own code trigger, which compares
    a script's time with its outputs', would rerun everything; the profile turns it off and
    the rules' code digests (contents, not paths) agree."""
    d = user_workdir(tmp_path, {"u": "photos"})
    _tiny_photos(d / "photos", ["s001.png", "s002.png", "s003.png"], [160] * 3)
    target = "results/u/registered/plan/datum.json"
    smk(d, "--cores", "1", target)
    clone = tmp_path / "clone"
    clone.mkdir()
    shutil.copy(REPO / "Snakefile", clone / "Snakefile")
    for part in ("workflow", "src", "profiles"):
        shutil.copytree(REPO / part, clone / part, copy_function=shutil.copy,
                        ignore=shutil.ignore_patterns("__pycache__"))
    moved = tmp_path / "moved"
    shutil.copytree(d, moved)  # copy2: the times are kept
    cmd = [sys.executable, "-m", "snakemake", "-s", str(clone / "Snakefile"), "--directory", str(moved), "-n", target]
    env = dict(os.environ, MPLBACKEND="Agg")
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=moved)
    assert r.returncode == 0 and "Nothing to be done" in r.stdout + r.stderr, r.stdout + r.stderr
    # the case it guards: with Snakemake's code trigger the copy reruns register_datum
    r = subprocess.run([*cmd, "--rerun-triggers", "mtime", "params", "input", "software-env", "code"],
                       capture_output=True, text=True, env=env, cwd=moved)
    assert "Code has changed since last execution" in r.stdout + r.stderr, r.stdout + r.stderr
