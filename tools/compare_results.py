"""Compare two results trees file by file: byte equality, and for a JSON that differs, the keys
whose values differ (so a restructuring can show its outputs are unchanged apart from
provenance digests, creation times and timings). Logs, benchmarks, Snakemake's timestamps and
the ``*_timing.json`` files are left out.

    .venv/bin/python tools/compare_results.py results_before/ results/
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

SKIP_PARTS = {"logs", "benchmarks"}


def skipped(rel: Path) -> bool:
    return bool(SKIP_PARTS & set(rel.parts)) or rel.name.endswith((".snakemake_timestamp", "_timing.json"))


def flat(obj, prefix: str = ""):
    """``(key path, value)`` of every leaf of a JSON document."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from flat(v, f"{prefix}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from flat(v, f"{prefix}[{i}]")
    else:
        yield prefix, obj


def files(root: Path) -> set[Path]:
    return {p.relative_to(root) for p in root.rglob("*") if p.is_file() and not skipped(p.relative_to(root))}


def compare(a: Path, b: Path) -> int:
    """Print the differences of trees ``a`` and ``b``; the number of files that differ or are
    in one tree only."""
    fa, fb = files(a), files(b)
    print("only in the first:", sorted(map(str, fa - fb)))
    print("only in the second:", sorted(map(str, fb - fa)))
    same = differ = 0
    for rel in sorted(fa & fb):
        x, y = (a / rel).read_bytes(), (b / rel).read_bytes()
        if x == y:
            same += 1
            continue
        differ += 1
        if rel.suffix == ".json":
            dx, dy = dict(flat(json.loads(x))), dict(flat(json.loads(y)))
            keys = sorted(k for k in dx.keys() | dy.keys() if dx.get(k, "<absent>") != dy.get(k, "<absent>"))
            shown = "; ".join(f"{k}: {str(dx.get(k, '<absent>'))[:40]} -> {str(dy.get(k, '<absent>'))[:40]}"
                              for k in keys[:8])
            print(f"DIFF {rel}: {len(keys)} keys: {shown}")
        else:
            print(f"DIFF {rel} ({len(x)} vs {len(y)} bytes)")
    print(f"{same} identical, {differ} differ")
    return differ + len(fa ^ fb)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sys.exit(1 if compare(Path(sys.argv[1]), Path(sys.argv[2])) else 0)
