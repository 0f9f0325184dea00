import os
from pathlib import Path

import pytest
from workflow_run import smk, test_config

import grindstack.params  # noqa: F401  (sets grindstack.io's largest image read to the schema default)

os.environ.setdefault("MPLBACKEND", "Agg")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


@pytest.fixture
def shared_data():
    if not SHARED.is_dir():
        pytest.skip(f"shared test data not found at {SHARED}")
    return SHARED


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """The small `.test` workflow run once per session, whole (every rule, both specimens,
    the dissection and the assembly), in a folder whose path has a space and non-ASCII
    characters (it must work). Tests only read it; a test that changes files copies it
    first (workflow_run.copy_run)."""
    d = tmp_path_factory.mktemp("wf") / "run dir ü"
    d.mkdir()
    test_config(d)
    smk(d, "--cores", "2")
    return d
