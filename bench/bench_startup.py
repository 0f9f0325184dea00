"""Job start-up: what each rule script imports before its first real work, old code and new side by side.

    PYTHONPATH=src python bench/bench_startup.py --old /tmp/old/src --rounds 3
    PYTHONPATH=src python bench/bench_startup.py --old /tmp/old/src --only volume_slab,threshold

For every rule script in ``workflow/scripts/`` its module-level import statements (what the job
runs before its body: the ``from grindstack... import`` lines) are run in a fresh interpreter,
``python -c "<those lines>"``; for every stage (and output) module of tests/test_layers.py
``python -c "import grindstack.<stage>"``. Each is timed in wall seconds and in the child's CPU
seconds (user + sys, ``RUSAGE_CHILDREN``), the old source tree (``--old``, a ``git archive`` of
the old commit's ``src``) and this tree's ``src`` interleaved A B A B, ``--rounds`` times; the
medians are printed as a Markdown table. The interpreter's own start (``python -c pass``) is
measured the same way and printed first: it is in every row.

``--extra NAME=CODE`` adds a row for any statement (e.g. ``scipy.ndimage=import scipy.ndimage``:
a job's honest floor where it truly needs that library).
"""

from __future__ import annotations

import argparse
import ast
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "workflow" / "scripts"
STAGES = ["register", "video", "retouch", "segment", "volume", "tomo_volume", "pieces", "mesh", "assemble",
          "simulate", "suggest", "render", "xray", "viewer", "fidelity", "project"]


def script_imports(path: Path) -> str:
    """The module-level import statements of a rule script, as one piece of code."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    lines = [ast.unparse(n) for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)
             and getattr(n, "module", None) != "__future__"]
    return "\n".join(lines)


def timed(code: str, src: str) -> tuple[float, float]:
    """Wall and CPU seconds of ``python -c code`` with ``src`` first on the path."""
    env = dict(os.environ, PYTHONPATH=src, MPLBACKEND="Agg")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode:
        raise SystemExit(f"{code!r} failed with {src}:\n{r.stderr}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def rows(only: set[str] | None, extra: list[str]) -> list[tuple[str, str]]:
    found = [("python -c pass", "pass")]
    found += [(f"script {p.stem}", script_imports(p)) for p in sorted(SCRIPTS.glob("*.py"))]
    found += [(f"import grindstack.{s}", f"import grindstack.{s}") for s in STAGES]
    found += [tuple(e.split("=", 1)) for e in extra]
    if only:
        found = [r for r in found if r[0].split()[-1].removeprefix("grindstack.") in only or r[0] == "python -c pass"]
    return found


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old", required=True, help="the old commit's src folder (git archive)")
    ap.add_argument("--new", default=str(ROOT / "src"), help="the new src folder (default: this tree's)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--only", default="", help="comma-separated script or stage names")
    ap.add_argument("--extra", action="append", default=[], help="NAME=CODE, another row")
    a = ap.parse_args(argv)
    only = {x for x in a.only.split(",") if x} or None
    table = rows(only, a.extra)
    times = {(name, which): [] for name, _ in table for which in ("old", "new")}
    for rnd in range(a.rounds):
        order = ("old", "new") if rnd % 2 == 0 else ("new", "old")
        for name, code in table:
            for which in order:
                times[name, which].append(timed(code, a.old if which == "old" else a.new))
    print(f"load average at the end: {os.getloadavg()[0]:.2f}; {a.rounds} rounds interleaved, medians")
    print("| what | old wall s | new wall s | old CPU s | new CPU s |")
    print("|---|---:|---:|---:|---:|")
    for name, _ in table:
        med = {w: [statistics.median(x[i] for x in times[name, w]) for i in (0, 1)] for w in ("old", "new")}
        print(f"| {name} | {med['old'][0]:.2f} | {med['new'][0]:.2f} | {med['old'][1]:.2f} | {med['new'][1]:.2f} |")


if __name__ == "__main__":
    main()
