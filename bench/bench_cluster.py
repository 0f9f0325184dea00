"""Cluster scale on paper (issue #31 item 5): the job graph of M specimens x S slices, its
critical path, and the wall time on N nodes, from measured per-job seconds.

    .venv/bin/python bench/bench_cluster.py [--specimens 50] [--slices 600] [--slab 50] \\
        [--nodes 1 4 16 64] [--times times.json]

The graph is the workflow's from photos to mesh for each specimen (what
``bench/bench_scale.py`` runs): ``register_datum`` -> ``register_fit`` (one per slab) ->
``register_plan`` -> ``register_warp`` (one per slab) -> ``register`` -> ``volume_slab`` (one
per slab) -> ``volume`` -> ``threshold`` -> ``mesh``; a stack that fits one slab registers in
one job (``register_single``). Each job takes the mean seconds of its rule's jobs
(``--times``: ``{rule: seconds per job}``; default: the 600-slice 3000x2400 run of
``bench/results.md``, 2 cores, sums over the jobs of each rule divided by their number). A node
runs one job at a time at that speed (the measured jobs shared 2 cores with one other).

The wall time on N nodes is a list schedule (a free node takes the ready job with the longest
path to the end of its specimen, the HLFET rule), checked against its two lower bounds: the
total job seconds / N and the critical path (one specimen's longest chain). The jobs of the
other rules (videos, X-rays, renders, viewer pages: minutes per specimen on the demo) are not
in the model.
"""

from __future__ import annotations

import argparse
import heapq
import json
from pathlib import Path

#: seconds per job, the 600-slice 3000x2400 run of bench/results.md (sum / jobs per rule)
MEASURED_600 = {"register_datum": 4.2, "register_fit": 103.8 / 12, "register_plan": 13.9,
                "register_warp": 433.2 / 12, "register": 77.0, "volume_slab": 539.4 / 12, "volume": 49.5,
                "threshold": 12.6, "mesh": 100.3}


def specimen_jobs(sp: int, slabs: int) -> list[tuple[str, str, list[str]]]:
    """The jobs of one specimen: ``(job id, rule, the ids it waits for)``."""
    ids = [f"{sp}:{r}:{k}" for r in ("fit", "warp", "vslab") for k in range(slabs)]
    fits, warps, vslabs = ids[:slabs], ids[slabs:2 * slabs], ids[2 * slabs:]
    d, p, g, v, t = (f"{sp}:{r}" for r in ("datum", "plan", "register", "volume", "threshold"))
    if slabs == 1:
        jobs = [(g, "register_single", [])]
    else:
        jobs = [(d, "register_datum", []), *[(f, "register_fit", [d]) for f in fits], (p, "register_plan", fits),
                *[(w, "register_warp", [p]) for w in warps], (g, "register", warps)]
    return jobs + [*[(s, "volume_slab", [g]) for s in vslabs], (v, "volume", vslabs), (t, "threshold", [v]),
                   (f"{sp}:mesh", "mesh", [t])]


def critical_paths(jobs, seconds: dict[str, float]) -> dict[str, float]:
    """Each job's longest path to the end, its own seconds included (jobs in dependency order)."""
    after: dict[str, list[str]] = {j: [] for j, _, _ in jobs}
    for j, _, deps in jobs:
        for dep in deps:
            after[dep].append(j)
    rule = {j: r for j, r, _ in jobs}
    rest: dict[str, float] = {}
    for j, _, _ in reversed(jobs):
        rest[j] = seconds[rule[j]] + max((rest[k] for k in after[j]), default=0.0)
    return rest


def makespan(jobs, seconds: dict[str, float], nodes: int) -> float:
    """The wall time of the list schedule on ``nodes`` nodes (longest remaining path first)."""
    rest = critical_paths(jobs, seconds)
    rule = {j: r for j, r, _ in jobs}
    waiting = {j: len(deps) for j, _, deps in jobs}
    after: dict[str, list[str]] = {j: [] for j, _, _ in jobs}
    for j, _, deps in jobs:
        for dep in deps:
            after[dep].append(j)
    ready = [(-rest[j], j) for j, n in waiting.items() if n == 0]
    heapq.heapify(ready)
    running: list[tuple[float, str]] = []
    now, free = 0.0, nodes
    while ready or running:
        while ready and free:
            _, j = heapq.heappop(ready)
            heapq.heappush(running, (now + seconds[rule[j]], j))
            free -= 1
        now, j = heapq.heappop(running)
        free += 1
        for k in after[j]:
            waiting[k] -= 1
            if waiting[k] == 0:
                heapq.heappush(ready, (-rest[k], k))
    return now


def report(specimens: int, slices: int, slab: int, node_counts: list[int], seconds: dict[str, float]) -> str:
    slabs = -(-slices // slab)
    jobs = [job for sp in range(specimens) for job in specimen_jobs(sp, slabs)]
    total = sum(seconds[r] for _, r, _ in jobs)
    path = max(critical_paths(specimen_jobs(0, slabs), seconds).values())
    lines = [f"{specimens} specimens x {slices} slices (slabs of {slab}: {slabs} per specimen): {len(jobs)} jobs "
             f"({len(jobs) // specimens} per specimen), {total:,.0f} job seconds, critical path {path:.0f} s "
             "(one specimen's longest chain)", "",
             "| nodes | wall s | wall h | lower bound s (max of work / N, critical path) | schedule / bound | "
             "speed-up over 1 node |", "|---:|---:|---:|---:|---:|---:|"]
    one = makespan(jobs, seconds, 1)
    for n in node_counts:
        wall = makespan(jobs, seconds, n)
        bound = max(total / n, path)
        lines.append(f"| {n} | {wall:,.0f} | {wall / 3600:.2f} | {bound:,.0f} | {wall / bound:.3f} | {one / wall:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--specimens", type=int, default=50)
    ap.add_argument("--slices", type=int, default=600)
    ap.add_argument("--slab", type=int, default=50, help="scale.slab_slices")
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 4, 16, 64])
    ap.add_argument("--times", type=Path, help="JSON {rule: seconds per job} (default: the measured 600-slice run)")
    a = ap.parse_args(argv)
    seconds = dict(MEASURED_600)
    if a.times:
        seconds.update(json.loads(a.times.read_text()))
    seconds.setdefault("register_single", sum(seconds[r] for r in ("register_datum", "register_fit", "register_plan",
                                                                     "register_warp", "register")))
    print(report(a.specimens, a.slices, a.slab, a.nodes, seconds))


if __name__ == "__main__":
    main()
