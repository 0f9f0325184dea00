"""Faults and determinism on the `.test` workflow: a run killed (SIGKILL) during
registration, meshing or rendering completes on rerun with outputs equal to those of an
uninterrupted run; raw photos and masks are byte-identical after runs (failed or not);
the same inputs give byte-identical transforms, volumes and meshes."""

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_workflow import REPO, smk

from grindstack.io import image_info, read_image, write_image

TARGETS = {
    "register": ["results/mini_part/registered/transforms.tsv"],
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
]


def sha(p: Path) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def tree_hashes(d: Path) -> dict:
    return {str(p.relative_to(d)): sha(p) for p in sorted(Path(d).rglob("*")) if p.is_file()}


def fresh(tmp_path: Path, name: str) -> Path:
    d = tmp_path / name
    shutil.copytree(REPO / ".test" / "config", d / "config")
    return d


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    d = fresh(tmp_path_factory.mktemp("ref"), "ref")
    smk(d, "--cores", "2", *TARGETS["turntable"], *TARGETS["mesh"])
    return d


def _kill_during(workdir: Path, rule: str, targets: list[str], timeout_s: float = 240):
    """Start snakemake, wait until `rule` has started its work, SIGKILL the whole run."""
    cmd = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "--directory", str(workdir),
           "--cores", "1", *targets]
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


@pytest.mark.parametrize("rule", ["register", "mesh", "turntable"])
def test_killed_run_completes_on_rerun_with_equal_outputs(reference, tmp_path, rule):
    d = fresh(tmp_path, "killed")
    _kill_during(d, rule, TARGETS[rule])
    # atomic outputs: nothing half-written under its final name
    leftovers = [p for p in (d / "results").rglob("*") if p.is_file() and ".tmp" in p.name]
    for p in leftovers:  # a SIGKILL can leave a temporary, never a final name
        assert p.name.startswith(".")
    # a SIGKILL leaves Snakemake's lock behind: the documented recovery is --unlock, then rerun
    smk(d, "--unlock")
    smk(d, "--cores", "2", "--rerun-incomplete", *TARGETS[rule])
    for rel in BYTE_EQUAL:
        if (d / rel).exists():
            assert sha(d / rel) == sha(reference / rel), rel
    if rule == "turntable":
        a = read_image(d / "results/mini_part/render/whole_poster.png").astype(int)
        b = read_image(reference / "results/mini_part/render/whole_poster.png").astype(int)
        assert np.abs(a - b).mean() < 2.0


def test_determinism_byte_identical(reference, tmp_path):
    d = fresh(tmp_path, "again")
    smk(d, "--cores", "2", *TARGETS["mesh"])
    for rel in BYTE_EQUAL:
        assert sha(d / rel) == sha(reference / rel), rel
    assert tree_hashes(d / "results/mini_part/registered/slices") == tree_hashes(
        reference / "results/mini_part/registered/slices")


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
    smk(d, "--cores", "2", "results/user/mesh/whole_stats.json")
    # a failed run: a mask of the wrong size stops the volume job with a clear message
    write_image(masks / "slice_0005.png", np.zeros((7, 9, 3), np.uint8))
    before["m/slice_0005.png"] = sha(masks / "slice_0005.png")
    r = smk(d, "--cores", "2", "results/user/mesh/whole_stats.json", check=False)
    assert r.returncode != 0
    log = (d / "results/logs/volume/user/whole.log").read_text()
    assert "slice_0005.png" in log and f"{info.width}" in log
    after = {**tree_hashes(raw), **{f"m/{k}": v for k, v in tree_hashes(masks).items()}}
    assert after == before
