"""The `.test` workflow's registration through a real (single-node) Slurm: jobs go through
sbatch and the outputs equal those of a local run. CI brings Slurm up (.ci/slurm-up) and sets
GRINDSTACK_SLURM=required; elsewhere the test skips when no Slurm is running."""

import collections
import filecmp
import os
import shutil
import subprocess

import pytest
from workflow_run import REPO, smk

# End to end (Snakemake runs): `pytest -m 'not slow'` skips them, `make test` runs them all.
pytestmark = pytest.mark.slow


def _slurm_up() -> bool:
    if not shutil.which("sinfo"):
        return False
    try:  # sinfo waits on a controller that is configured but not running: not up either
        r = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        return False
    return r.returncode == 0 and any(state in r.stdout for state in ("idle", "mix", "alloc"))


@pytest.fixture(scope="module")
def slurm():
    if not _slurm_up():
        if os.environ.get("GRINDSTACK_SLURM") == "required":
            pytest.fail("GRINDSTACK_SLURM=required but no idle Slurm node (run .ci/slurm-up)")
        pytest.skip("no Slurm running here (CI starts one with .ci/slurm-up)")
    try:
        import snakemake_executor_plugin_slurm  # noqa: F401
    except ImportError:
        pytest.fail("snakemake-executor-plugin-slurm is not installed: run `make slurm` (requirements-slurm.txt)")


def test_slurm_run_matches_local_run(slurm, demo_run, tmp_path):
    local = demo_run  # the session's local run of the same configuration (conftest.demo_run)
    viaslurm = tmp_path / "slurm"
    shutil.copytree(REPO / ".test" / "config", viaslurm / "config")
    # the registration only: its chain (simulate -> datum -> one fit job per slab -> plan -> one
    # warp job per slab -> register) has every kind of dependency Slurm must keep (fan-out per
    # slab, fan-in, a chain) and the per-slab resources; the volume's slab jobs (3, then the
    # volume and the threshold) repeat the same pattern three levels deeper, ~60 s more here
    smk(viaslurm, "--workflow-profile", str(REPO / "profiles" / "slurm-ci"), "results/mini_part/registered/crop.json")
    logs = list((viaslurm / ".snakemake" / "slurm_logs").rglob("*.log"))
    per_rule = collections.Counter(p.relative_to(viaslurm / ".snakemake" / "slurm_logs").parts[0] for p in logs)
    # one specimen (14 slices, scale.slab_slices 5) ran as several Slurm jobs: one per slab
    assert per_rule["rule_register_fit"] == 3 and per_rule["rule_register_warp"] == 3, per_rule
    assert set(per_rule) == {"rule_simulate", "rule_register_datum", "rule_register_fit", "rule_register_plan",
                             "rule_register_warp", "rule_register"}, per_rule
    same = ["results/mini_part/registered/transforms.tsv", "results/mini_part/registered/crop.json"]
    slices = sorted(p.relative_to(local) for p in (local / "results/mini_part/registered/slices").glob("*.png"))
    assert len(slices) == 14
    for rel in [*same, *map(str, slices)]:
        assert filecmp.cmp(local / rel, viaslurm / rel, shallow=False), rel
