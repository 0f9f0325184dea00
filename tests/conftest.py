import fcntl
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
    first (workflow_run.copy_run). Under pytest-xdist (`make test`: one worker per core) the
    workers share one run: the first to ask builds it under a lock, the others wait for it."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the session's folder, above every worker's own
    d = root / "wf_demo" / "run dir ü"
    with open(root / "wf_demo.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not (root / "wf_demo" / "done").exists():
            d.mkdir(parents=True, exist_ok=True)
            if not (d / "config").exists():
                test_config(d)
            smk(d, "--cores", "2")
            (root / "wf_demo" / "done").touch()
    return d
