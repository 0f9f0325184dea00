"""The scale benchmark (issue #19): photos to a decimated mesh at 150, 300 and 600 slices.

    .venv/bin/python bench/bench_scale.py --slices 150 300 600 \\
        --data /work/bigdata/scale600 --work /work/bigdata/work [--cores 2] [--window centre]

``--data`` is one simulated grinding run (``grindstack.simulate.simulate_run`` with
``split="none"``: ``<data>/simulation.json`` and ``<data>/whole/photos/``) or a folder of
photos (then give ``--pixel-size-um`` and ``--slice-spacing-um``). Each size N is a window of
N consecutive photos of it, linked (symlinks) into ``<work>/photos<N>/``, so the sizes are one
specimen cut short. ``--window centre`` (default) takes the N photos around the middle of the
stack, ``first`` the first N: the simulated fossil sits in the middle of the block (in the
600-slice run of bench/README.md on positions 232-383), so the first 150 photos hold no fossil.

For each size a fresh workflow folder ``<work>/scale<N>/`` (the repo's Snakefile, workflow/,
profiles/ and src/ linked, a config/ of its own: the repo's config.yaml with no assemblies or
dissections and ``volume.xy_factor: 3``, and a sheet with the one specimen ``scale<N>``) runs
``snakemake --cores <cores> results/scale<N>/mesh/whole.ply``: registration, volume,
threshold and mesh, whatever jobs the rules make of them. Recorded: the wall time, each job's
seconds and peak memory (``s`` and ``max_rss`` of Snakemake's ``benchmark:`` files, MiB,
sampled every 0.5 s for the first 15 s of a job and every 30 s after, so a short peak of a long
job can be missed), the largest single process's exact peak (``ru_maxrss`` of every process
the run started, from the kernel, via a wrapper), per rule and in total; the seconds per slice
and the exponent b of seconds = a * slices^b over the sizes (b = 1: linear).

At the largest size one retouch mask is then added (``retouch/scale<N>/<slice>.png``, the
registered slice size read from ``results/scale<N>/registered/crop.json``, black with a
small red erase square) in the middle of a slab (``scale.slab_slices`` of the config); the
dry run's job table says what reruns, and the rerun is timed.

Prints a markdown table and writes it to ``<work>/scale_results.md`` (the raw numbers to
``<work>/scale_results.json``).
"""

import argparse
import csv
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
CODE = [REPO]  # the checkout whose Snakefile, workflow/, profiles/, src/ and config run (--code)
BUDGET_MIB = 4000 / 1.048576  # 4 GB (decimal) in MiB, the unit of Snakemake's max_rss
PHOTO_SUFFIXES = {".bmp", ".png", ".tif", ".tiff", ".jpg", ".jpeg"}
LINKED = ("Snakefile", "workflow", "profiles", "src")
# Runs a command and reports the largest peak RSS (KiB) of any process it started.
WRAP = ("import resource, subprocess, sys\n"
        "rc = subprocess.run(sys.argv[1:]).returncode\n"
        "print('@@maxrss_kib', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr)\n"
        "sys.exit(rc)\n")


# --------------------------------------------------------------------------- data


def source_photos(data: Path) -> tuple[list[Path], float | None, float | None]:
    """The photos of ``data`` in name order, and the pixel size and slice spacing (µm) its
    ``simulation.json`` gives (None without one)."""
    sim = data / "simulation.json"
    photos_dir = data / "whole" / "photos" if (data / "whole" / "photos").is_dir() else data
    photos = sorted(p for p in photos_dir.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)
    if not photos:
        raise SystemExit(f"no photos in {photos_dir}")
    if sim.exists():
        s = json.loads(sim.read_text())
        return photos, float(s["pixel_size_um"]), float(s["slice_spacing_um"])
    return photos, None, None


def window(photos: list[Path], n: int, where: str) -> list[Path]:
    """``n`` consecutive photos: the first ones or those around the middle of the stack."""
    if n > len(photos):
        raise SystemExit(f"--slices {n}: the data has only {len(photos)} photos")
    a = 0 if where == "first" else (len(photos) - n) // 2
    return photos[a:a + n]


def evict(paths) -> int:
    """Drop the files' pages from the page cache (``posix_fadvise(DONTNEED)``, no root needed),
    so that a run reads them from the disk as a first run on a fresh machine would; their bytes."""
    total = 0
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            total += os.fstat(fd).st_size
        finally:
            os.close(fd)
    return total


def link_photos(photos: list[Path], dst: Path) -> Path:
    """A fresh folder ``dst`` of symlinks to ``photos`` (their own names)."""
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    for p in photos:
        (dst / p.name).symlink_to(p.resolve())
    return dst


# --------------------------------------------------------------------------- workflow folder


def write_workflow_dir(wd: Path, specimen: str, raw_dir: Path, px_um: float, dz_um: float) -> dict:
    """A fresh workflow folder: the repo's code linked, a config of its own; returns the config."""
    shutil.rmtree(wd, ignore_errors=True)
    (wd / "config").mkdir(parents=True)
    code = CODE[0]
    for name in LINKED:
        (wd / name).symlink_to(code / name)
    for p in (code / "config").iterdir():  # anything else the config folder holds (README, ...)
        if p.name not in ("config.yaml", "specimens.tsv"):
            (wd / "config" / p.name).symlink_to(p)
    cfg = yaml.safe_load((code / "config" / "config.yaml").read_text())
    cfg["assemblies"] = {}
    cfg["dissections"] = {}
    cfg["volume"]["xy_factor"] = 3  # 13 µm px -> 39 x 39 x 40 µm voxels: near-isotropic
    (wd / "config" / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    (wd / "config" / "specimens.tsv").write_text(
        "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\tdescription\n"
        f"{specimen}\t{raw_dir}\t{dz_um:g}\t{px_um:g}\tscale benchmark, {len(list(raw_dir.iterdir()))} slices\n")
    return cfg


def snakemake(wd: Path, *args: str, log_name: str) -> dict:
    """``snakemake <args>`` in ``wd`` (output to ``wd/<log_name>``): wall seconds, the largest
    peak RSS (MiB) of any process it started, and the return code."""
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=os.pathsep.join(
        [str(CODE[0] / "src"), *filter(None, [os.environ.get("PYTHONPATH")])]))
    cmd = [sys.executable, "-c", WRAP, sys.executable, "-m", "snakemake", *args]
    t0 = time.perf_counter()
    with open(wd / log_name, "w") as fh:
        r = subprocess.run(cmd, cwd=wd, env=env, stdout=fh, stderr=subprocess.STDOUT)
    seconds = time.perf_counter() - t0
    text = (wd / log_name).read_text(errors="replace")
    m = re.findall(r"@@maxrss_kib (\d+)", text)
    return {"seconds": seconds, "max_process_mib": int(m[-1]) / 1024 if m else float("nan"),
            "rc": r.returncode, "log": str(wd / log_name), "tail": text[-3000:]}


def checked(res: dict, what: str) -> dict:
    if res["rc"]:
        raise SystemExit(f"{what} failed (rc {res['rc']}), see {res['log']}:\n{res['tail']}")
    return res


def planned_jobs(wd: Path, targets: list[str], log_name: str) -> tuple[dict, float]:
    """``{rule: jobs}`` from the job table of ``snakemake -n`` (empty: nothing to do), and its seconds."""
    res = checked(snakemake(wd, *targets, "-n", "--quiet", "rules", log_name=log_name), "snakemake -n")
    text = Path(res["log"]).read_text(errors="replace")
    jobs = {}
    for line in text.splitlines():
        m = re.match(r"^(\w+)\s+(\d+)$", line.strip())
        if m and m.group(1) not in ("total", "job", "count"):
            jobs[m.group(1)] = int(m.group(2))
    if not jobs and "Nothing to be done" not in text:
        raise SystemExit(f"cannot read the job table of {res['log']}")
    return jobs, res["seconds"]


# --------------------------------------------------------------------------- measures


def benchmark_rules(wd: Path) -> dict:
    """``{benchmark file: rule}`` from the job blocks of the run logs (``rule X:`` ...
    ``benchmark: <file>``)."""
    out, rule = {}, None
    for log in ("snakemake.log", "rerun.log"):
        lines = (wd / log).read_text(errors="replace").splitlines() if (wd / log).exists() else []
        for line in lines:
            m = re.match(r"^(?:local)?rule (\w+):", line)
            if m:
                rule = m.group(1)
            m = re.match(r"^\s+benchmark: (\S+)", line)
            if m and rule:
                out[str((wd / m.group(1)).resolve())] = rule
    return out


def benchmark_rows(wd: Path, since: float = 0.0) -> list[dict]:
    """Every job's ``benchmark:`` row written after ``since`` (epoch s): rule (from the run
    logs, else the folder under results/benchmarks/), file, seconds, max_rss (MiB)."""
    rows = []
    root = wd / "results" / "benchmarks"
    rules = benchmark_rules(wd)
    for f in sorted(root.rglob("*.tsv")) if root.is_dir() else []:
        if f.stat().st_mtime < since:
            continue
        with open(f) as fh:
            rec = list(csv.DictReader(fh, delimiter="\t"))[-1]
        rule = rules.get(str(f.resolve()), f.relative_to(root).parts[0])
        rows.append({"rule": rule, "file": str(f.relative_to(root)), "s": float(rec["s"]),
                     **{k: _number(rec.get(k)) for k in ("max_rss", "cpu_time", "io_in")}})
    return rows


def _number(value) -> float:
    """A benchmark file's value (NaN for NA, empty or -)."""
    return float(value) if value not in (None, "NA", "", "-") else float("nan")


def by_rule(rows: list[dict]) -> dict:
    """``{rule: {jobs, s_sum, s_max, rss_max, rss_sum, cpu_sum, io_in_sum}}`` over benchmark rows
    (``cpu_time``: the job's CPU seconds, what a loaded machine changes least; ``io_in``: MB read
    from the disk, not from the page cache: a stage that slows down when its data outgrow the
    page cache reads more of them)."""
    out: dict = {}
    for r in rows:
        d = out.setdefault(r["rule"], {"jobs": 0, "s_sum": 0.0, "s_max": 0.0, "rss": [], "cpu_sum": 0.0,
                                       "io_in_sum": 0.0})
        d["jobs"] += 1
        d["s_sum"] += r["s"]
        d["cpu_sum"] += r.get("cpu_time", float("nan"))
        d["io_in_sum"] += r.get("io_in", float("nan"))
        d["s_max"] = max(d["s_max"], r["s"])
        d["rss"].append(r["max_rss"])
    for d in out.values():
        rss = [v for v in d.pop("rss") if v == v]
        d["rss_max"] = max(rss) if rss else float("nan")
        d["rss_sum"] = sum(rss) if rss else float("nan")
    return out


def exponent(sizes: list[int], seconds: list[float]) -> float:
    """b of the least-squares fit log(seconds) = log(a) + b log(slices); nan with < 2 sizes."""
    pts = [(n, s) for n, s in zip(sizes, seconds, strict=True) if s > 0]
    if len(pts) < 2:
        return float("nan")
    return float(np.polyfit(np.log([n for n, _ in pts]), np.log([s for _, s in pts]), 1)[0])


# --------------------------------------------------------------------------- runs


def run_size(n: int, photos: list[Path], a: argparse.Namespace, px: float, dz: float) -> dict:
    """One size from photos to mesh: the workflow folder, the run, its benchmark rows."""
    specimen = f"scale{n}"
    raw = link_photos(window(photos, n, a.window), a.work / f"photos{n}")
    wd = a.work / specimen
    cfg = write_workflow_dir(wd, specimen, raw, px, dz)
    targets = [f"results/{specimen}/mesh/whole.ply"]
    jobs, dry_s = planned_jobs(wd, targets, "dryrun.log")
    print(f"== {specimen}: {sum(jobs.values())} jobs {jobs} (dry run {dry_s:.1f} s)", file=sys.stderr, flush=True)
    if a.cold:
        gone = evict(p.resolve() for p in raw.iterdir())
        print(f"== {specimen}: {gone / 1e9:.1f} GB of photos dropped from the page cache", file=sys.stderr, flush=True)
    res = checked(snakemake(wd, "--cores", str(a.cores), *targets, log_name="snakemake.log"), f"snakemake {specimen}")
    rows = benchmark_rows(wd)
    print(f"== {specimen}: {res['seconds']:.0f} s", file=sys.stderr, flush=True)
    return {"slices": n, "specimen": specimen, "workdir": str(wd), "raw_dir": str(raw), "first": raw_first(raw),
            "jobs_planned": jobs, "dryrun_s": dry_s, "wall_s": res["seconds"],
            "max_process_mib": res["max_process_mib"], "rows": rows, "rules": by_rule(rows),
            "slab_slices": (cfg.get("scale") or {}).get("slab_slices"), "code": str(CODE[0]), "commit": commit_of(CODE[0])}


def commit_of(code: Path) -> str:
    """The checkout's commit (``git rev-parse HEAD``; "?" outside git), with ``+`` if it has changes."""
    r = subprocess.run(["git", "-C", str(code), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    if r.returncode:
        return "?"
    dirty = subprocess.run(["git", "-C", str(code), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return r.stdout.strip() + ("+" if dirty else "")


def size_result(n: int, photos: list[Path], a: argparse.Namespace, px: float, dz: float) -> dict:
    """:func:`run_size`, its result kept in ``<work>/scale<N>.json``; with ``--reuse`` a size
    measured before (that file) is read instead of run again."""
    path = a.work / f"scale{n}.json"
    if a.reuse and path.exists():
        print(f"== scale{n}: reusing {path}", file=sys.stderr, flush=True)
        return json.loads(path.read_text())
    res = run_size(n, photos, a, px, dz)
    path.write_text(json.dumps(res, indent=1, default=str))
    return res


def raw_first(raw: Path) -> str:
    names = sorted(p.name for p in raw.iterdir())
    return f"{names[0]} .. {names[-1]}"


def registered_hw(wd: Path, specimen: str) -> tuple[int, int]:
    """(height, width) of the registered slices: crop.json, else the first registered PNG."""
    reg = wd / "results" / specimen / "registered"
    crop = reg / "crop.json"
    if crop.exists():
        c = json.loads(crop.read_text())
        return int(c["height"]), int(c["width"])
    from grindstack.io import read_image

    png = next(iter(sorted(reg.rglob("*.png"))), None)
    if png is None:
        raise SystemExit(f"no crop.json nor registered slice under {reg}")
    return read_image(png).shape[:2]


def write_mask(wd: Path, specimen: str, name: str, hw: tuple[int, int]) -> Path:
    """``retouch/<specimen>/<name>.png``: black (no change) with a 40 px red (erase) square
    near the centre; where the mask is there already (a rerun of the benchmark), one more
    square beside those it has, so the mask always changes."""
    from grindstack.io import read_image, write_image

    path = wd / "retouch" / specimen / f"{name}.png"
    img = read_image(path).copy() if path.exists() else np.zeros((*hw, 3), np.uint8)
    k = int(np.all(img == (255, 0, 0), axis=-1).sum()) // 1600  # squares painted before
    cy, cx = hw[0] // 2, hw[1] // 2 + 40 * k
    img[cy - 20:cy + 20, cx - 20:cx + 20] = (255, 0, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, img)
    return path


def mask_rerun(run: dict, a: argparse.Namespace) -> dict:
    """Add one retouch mask at the run's size, then the dry run's job table and the timed rerun."""
    wd, specimen, n = Path(run["workdir"]), run["specimen"], run["slices"]
    slab = int(run["slab_slices"] or 50)
    pos = min(n - 1, (n // 2) // slab * slab + slab // 2)  # the middle of a slab
    name = sorted(Path(run["raw_dir"]).iterdir())[pos].stem
    mask = write_mask(wd, specimen, name, registered_hw(wd, specimen))
    targets = [f"results/{specimen}/mesh/whole.ply"]
    jobs, dry_s = planned_jobs(wd, targets, "rerun_dryrun.log")
    print(f"== {specimen} mask {mask.name} (position {pos}): reruns {jobs}", file=sys.stderr, flush=True)
    t0 = time.time()
    res = checked(snakemake(wd, "--cores", str(a.cores), *targets, log_name="rerun.log"), "rerun")
    rows = benchmark_rows(wd, since=t0)
    after, _ = planned_jobs(wd, targets, "after_rerun_dryrun.log")
    return {"mask": str(mask), "position": pos, "slab_slices": slab, "jobs": jobs, "dryrun_s": dry_s,
            "wall_s": res["seconds"], "max_process_mib": res["max_process_mib"], "rules": by_rule(rows),
            "rows": rows, "after": after}


# --------------------------------------------------------------------------- report


def machine() -> str:
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), platform.processor())
    mem = next((int(ln.split()[1]) / 1024 ** 2 for ln in Path("/proc/meminfo").read_text().splitlines()
                if ln.startswith("MemTotal")), float("nan"))
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB RAM, load {os.getloadavg()[0]:.2f}"


def _fmt(v: float, d: int = 0) -> str:
    return "NA" if v != v else f"{v:.{d}f}"


def size_table(runs: list[dict]) -> list[str]:
    out = ["| slices | photos | jobs | wall s | s/slice | largest job max_rss MiB (rule) | largest process MiB | "
           "every job <= 4 GB |", "|---:|---|---|---:|---:|---|---:|---|"]
    for r in runs:
        top = max(r["rows"], key=lambda x: -1 if x["max_rss"] != x["max_rss"] else x["max_rss"])
        ok = all(x["max_rss"] <= BUDGET_MIB for x in r["rows"] if x["max_rss"] == x["max_rss"])
        jobs = ", ".join(f"{k} {v}" for k, v in r["jobs_planned"].items())
        out.append(f"| {r['slices']} | {r['first']} | {jobs} | {r['wall_s']:.0f} | {r['wall_s'] / r['slices']:.2f} | "
                   f"{_fmt(top['max_rss'])} ({top['rule']}) | {_fmt(r['max_process_mib'])} | {'yes' if ok else 'NO'} |")
    return out


def rule_table(runs: list[dict]) -> list[str]:
    out = ["| rule | slices | jobs | seconds (sum) | s/slice | longest job s | CPU s (sum) | read from disk MB (sum) "
           "| max_rss max MiB | max_rss sum MiB |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for rule in sorted({k for r in runs for k in r["rules"]}):
        for r in runs:
            d = r["rules"].get(rule)
            if d:
                out.append(f"| {rule} | {r['slices']} | {d['jobs']} | {d['s_sum']:.1f} | {d['s_sum'] / r['slices']:.3f} "
                           f"| {d['s_max']:.1f} | {_fmt(d['cpu_sum'], 1)} | {_fmt(d['io_in_sum'])} | {_fmt(d['rss_max'])} "
                           f"| {_fmt(d['rss_sum'])} |")
    return out


def scaling_table(runs: list[dict]) -> list[str]:
    sizes = [r["slices"] for r in runs]
    out = ["| stage | " + " | ".join(f"s/slice @ {n}" for n in sizes) + " | exponent b |",
           "|---|" + "---:|" * (len(sizes) + 1)]
    rules = sorted({k for r in runs for k in r["rules"]})
    series = {rule: [r["rules"].get(rule, {}).get("s_sum", 0.0) for r in runs] for rule in rules}
    series["total (wall)"] = [r["wall_s"] for r in runs]
    for name, secs in series.items():
        cells = " | ".join(f"{s / n:.3f}" for s, n in zip(secs, sizes, strict=True))
        out.append(f"| {name} | {cells} | {_fmt(exponent(sizes, secs), 2)} |")
    return out


def rerun_table(run: dict, rr: dict) -> list[str]:
    jobs = ", ".join(f"{k} {v}" for k, v in rr["jobs"].items())
    out = [f"Mask edit at {run['slices']} slices: `{Path(rr['mask']).relative_to(run['workdir'])}` (stack position "
           f"{rr['position']}, slabs of {rr['slab_slices']}). `snakemake -n` ({rr['dryrun_s']:.1f} s): {jobs}. "
           f"Rerun {rr['wall_s']:.0f} s (full run {run['wall_s']:.0f} s, ratio {rr['wall_s'] / run['wall_s']:.2f}); "
           f"largest process {_fmt(rr['max_process_mib'])} MiB; afterwards: "
           f"{'nothing to do' if not rr['after'] else rr['after']}.", "",
           "| rule (rerun) | jobs | seconds (sum) | max_rss max MiB |", "|---|---:|---:|---:|"]
    for rule, d in sorted(rr["rules"].items()):
        out.append(f"| {rule} | {d['jobs']} | {d['s_sum']:.1f} | {_fmt(d['rss_max'])} |")
    return out


def report(runs: list[dict], rr: dict | None, a: argparse.Namespace, px: float, dz: float, shape: str) -> str:
    f = 3
    text = [f"Machine: {machine()}. `snakemake --cores {a.cores}`, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
            f"code {commit_of(CODE[0])} ({CODE[0]}){', photos dropped from the page cache first' if a.cold else ''}.",
            f"Data: `{a.data}`, {shape} 24-bit colour photos at {px:g} µm/px, {dz:g} µm slice spacing; "
            f"`volume.xy_factor: {f}` (voxels {px * f:g} x {px * f:g} x {dz:g} µm), other settings the repo's "
            f"defaults; sizes: the {a.window} N photos of the stack (symlinks). max_rss: Snakemake's "
            f"`benchmark:` files (MiB, the job's process tree, sampled); largest process: the kernel's peak RSS "
            f"of the largest process the run started; budget 4 GB = {BUDGET_MIB:.0f} MiB.", "",
            *size_table(runs), "", *rule_table(runs), "",
            "Seconds per slice and the exponent b of seconds = a * slices^b (least squares; b = 1: linear):", "",
            *scaling_table(runs), ""]
    if rr:
        text += [*rerun_table(runs[-1], rr), ""]
    return "\n".join(text)


def _ratio(new: float, old: float) -> str:
    return "NA" if not old or old != old or new != new else f"{new / old:.2f}"


def side_by_side(old: dict, new: dict, names: tuple[str, str] = ("old", "new")) -> str:
    """Two ``scale_results.json`` (:func:`main`'s) as one table per size: the wall time, and per
    rule the job seconds, CPU seconds, MB read from the disk and largest job, old | new | ratio."""
    a, b = names
    text = []
    for ro in old["runs"]:
        rn = next((r for r in new["runs"] if r["slices"] == ro["slices"]), None)
        if rn is None:
            continue
        text += [f"{ro['slices']} slices: {a} = `{ro.get('commit', '?')}` ({ro.get('code', '?')}), "
                 f"{b} = `{rn.get('commit', '?')}` ({rn.get('code', '?')}).", "",
                 f"| rule | jobs {a} / {b} | s {a} | s {b} | ratio | CPU s {a} | CPU s {b} | ratio | disk MB {a} "
                 f"| disk MB {b} | max_rss MiB {a} | max_rss MiB {b} |",
                 "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        nan = {"jobs": 0, "s_sum": float("nan"), "cpu_sum": float("nan"), "io_in_sum": float("nan"),
               "rss_max": float("nan")}
        for rule in sorted(set(ro["rules"]) | set(rn["rules"])):
            do, dn = ro["rules"].get(rule, nan), rn["rules"].get(rule, nan)
            text.append(f"| {rule} | {do['jobs']} / {dn['jobs']} | {_fmt(do['s_sum'], 1)} | {_fmt(dn['s_sum'], 1)} "
                        f"| {_ratio(dn['s_sum'], do['s_sum'])} | {_fmt(do['cpu_sum'], 1)} | {_fmt(dn['cpu_sum'], 1)} "
                        f"| {_ratio(dn['cpu_sum'], do['cpu_sum'])} | {_fmt(do['io_in_sum'])} | {_fmt(dn['io_in_sum'])} "
                        f"| {_fmt(do['rss_max'])} | {_fmt(dn['rss_max'])} |")
        text.append(f"| **wall** | {sum(ro['jobs_planned'].values())} / {sum(rn['jobs_planned'].values())} "
                    f"| **{ro['wall_s']:.0f}** | **{rn['wall_s']:.0f}** | **{_ratio(rn['wall_s'], ro['wall_s'])}** "
                    f"| | | | | | {_fmt(ro['max_process_mib'])} | {_fmt(rn['max_process_mib'])} |")
        text.append("")
    if old.get("rerun") and new.get("rerun"):
        wo, wn = old["rerun"]["wall_s"], new["rerun"]["wall_s"]
        text.append(f"Mask-edit rerun: {a} {wo:.0f} s ({old['rerun']['jobs']}), {b} {wn:.0f} s "
                    f"({new['rerun']['jobs']}), ratio {_ratio(wn, wo)}.")
    return "\n".join(text)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--slices", type=int, nargs="+", default=[150, 300, 600])
    ap.add_argument("--data", type=Path, default=Path("/work/bigdata/scale600"))
    ap.add_argument("--work", type=Path, default=Path("/work/bigdata/work"))
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--window", choices=("centre", "first"), default="centre")
    ap.add_argument("--pixel-size-um", type=float, default=None)
    ap.add_argument("--slice-spacing-um", type=float, default=None)
    ap.add_argument("--reuse", action="store_true",
                    help="read the sizes measured before (<work>/scale<N>.json) instead of running them again")
    ap.add_argument("--no-rerun", action="store_true", help="skip the mask edit at the largest size")
    ap.add_argument("--code", type=Path, default=REPO,
                    help="the checkout to run (its Snakefile, workflow/, profiles/, src/, config): e.g. an old "
                         "commit's worktree; default this one")
    ap.add_argument("--cold", action="store_true",
                    help="drop each size's photos from the page cache before its run (posix_fadvise)")
    ap.add_argument("--side-by-side", type=Path, nargs=2, metavar=("OLD_JSON", "NEW_JSON"),
                    help="no run: two scale_results.json side by side, to <work>/side_by_side.md")
    a = ap.parse_args(argv)
    if a.side_by_side:
        text = side_by_side(*(json.loads(p.read_text()) for p in a.side_by_side))
        print(text)
        a.work.mkdir(parents=True, exist_ok=True)
        (a.work / "side_by_side.md").write_text(text + "\n")
        return
    CODE[0] = a.code.resolve()
    a.work = a.work.resolve()
    a.work.mkdir(parents=True, exist_ok=True)
    photos, px, dz = source_photos(a.data.resolve())
    px, dz = a.pixel_size_um or px, a.slice_spacing_um or dz
    if px is None or dz is None:
        raise SystemExit("--data has no simulation.json: give --pixel-size-um and --slice-spacing-um")
    import grindstack.params  # noqa: F401  (sets the largest image size read_image checks against)
    from grindstack.io import read_image

    shape = "x".join(map(str, read_image(photos[0]).shape[1::-1]))
    runs = [size_result(n, photos, a, px, dz) for n in sorted(a.slices)]
    rr = None if a.no_rerun else mask_rerun(runs[-1], a)
    text = report(runs, rr, a, px, dz, shape)
    print(text)
    (a.work / "scale_results.md").write_text(text)
    (a.work / "scale_results.json").write_text(json.dumps({"runs": runs, "rerun": rr}, indent=1, default=str))
    print(f"written {a.work / 'scale_results.md'}", file=sys.stderr)


if __name__ == "__main__":
    main()
