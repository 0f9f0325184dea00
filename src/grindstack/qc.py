"""Plausibility gates: every stage checks what it made and says what to change.

A stage computes a list of :class:`Check` records (a figure, its limit, a level and the
one-line fix), stores them with its own outputs (``crop.json``, ``threshold.json``,
``<recon>_stats.json``, ``placement.json``: key ``"qc"``) and passes them through
:func:`gate`, which logs them and, when ``strict`` (config ``qc.strict``, default true),
stops the job with every error line. With ``strict: false`` the errors are logged as
warnings and the job goes on: either way nothing wrong passes unreported.

A check that fails in a job that then stops also leaves a copy of its figures and checks in
``results/<specimen>/qc/failed/`` (:func:`keep_failure_evidence`): Snakemake removes the
failed job's declared outputs, but those are what the user needs to look at.

The per-specimen summary ``results/<specimen>/qc.json`` and the page ``results/qc.html``
are made by :func:`specimen_summary` and :func:`write_report` (rule ``qc``).
"""

from __future__ import annotations

import base64
import io
import json
import logging
import re
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from PIL import Image

from grindstack.io import InputError, atomic_path, write_json
from grindstack.pagetext import html_text
from grindstack.params import QcParams

__all__ = ["Check", "assembly_summary", "check", "clear_failure_evidence", "end_of_run", "gate", "paint_next_check",
           "share", "specimen_summary", "suggest_summary", "write_report"]

_QC = QcParams()  # the defaults: the config schema's

LEVELS = ("ok", "warning", "error")
_log = logging.getLogger("grindstack.qc")


@dataclass(frozen=True)
class Check:
    """One plausibility check of a stage's result.

    Parameters
    ----------
    stage : str
        ``registration``, ``threshold``, ``mesh`` or ``assembly``.
    name : str
        Short id of the figure (``crop_share``, ``fraction_above``, ...).
    value : float, int, str or None
        The figure itself (units in ``unit``).
    limit : str
        The limit, as text (``">= 25 %"``).
    level : str
        ``ok``, ``warning`` or ``error``.
    message : str
        One line: what was found, with the figure and the limit; empty when ``ok``.
    fix : str
        What to change (the config key or sheet column); empty when ``ok``.
    figure : str or None
        The picture to look at (a path relative to the workflow folder), if any.
    unit : str
        Unit of ``value`` (``"%"``, ``"px"``, ``"slices"``...).
    """

    stage: str
    name: str
    value: float | int | str | None
    limit: str
    level: str = "ok"
    message: str = ""
    fix: str = ""
    figure: str | None = None
    unit: str = ""

    def __post_init__(self):
        if self.level not in LEVELS:
            raise ValueError(f"check level must be one of {LEVELS}, not {self.level!r}")

    def line(self, specimen: str) -> str:
        """The one-line report: specimen, stage, finding (figure and limit), fix, figure."""
        text = f"{specimen}: {self.stage}: {self.message}"
        if self.fix:
            text += f"; {self.fix}"
        if self.figure:
            text += f" (look at {self.figure})"
        return text

    def to_dict(self) -> dict:
        d = asdict(self)
        if isinstance(d["value"], np.generic):
            d["value"] = d["value"].item()
        return d


class QCError(InputError):
    """A result failed a plausibility gate (``qc.strict: true``)."""


def check(stage: str, name: str, value, limit: str, *, bad: bool, level: str = "error", message: str = "",
          fix: str = "", figure: str | None = None, unit: str = "") -> Check:
    """A :class:`Check` that is ``level`` when ``bad`` and ``ok`` otherwise (message and fix
    are kept only when it is not ok)."""
    if not bad:
        return Check(stage, name, value, limit, "ok", "", "", figure, unit)
    return Check(stage, name, value, limit, level, message, fix, figure, unit)


def gate(checks: Iterable[Check], *, specimen: str, strict: bool = _QC.strict, log: logging.Logger | None = None,
         evidence: tuple[Path, list[Path]] | None = None) -> list[dict]:
    """Log every warning and error of ``checks``; with ``strict``, raise :class:`QCError`
    listing every error (one line each). Returns the checks as dicts, each with
    ``"strict"``, for the stage's JSON.

    ``evidence`` = ``(folder, files)``: before raising, the files (figures, tables) are
    copied into ``folder`` with a ``checks.json`` (:func:`keep_failure_evidence`)."""
    log = log or _log
    checks = [replace(c, message=c.message.replace("<specimen>", specimen), fix=c.fix.replace("<specimen>", specimen))
              for c in checks]
    errors = []
    for c in checks:
        if c.level == "warning":
            log.warning("QC warning: %s", c.line(specimen))
        elif c.level == "error":
            if strict:
                log.error("QC error: %s", c.line(specimen))
                errors.append(c)
            else:
                log.warning("QC error (qc.strict is false: going on): %s", c.line(specimen))
    out = [{**c.to_dict(), "strict": bool(strict)} for c in checks]
    if errors:
        if evidence is not None:
            keep_failure_evidence(evidence[0], evidence[1], out)
        lines = "\n".join(c.line(specimen) for c in errors)
        raise QCError(f"{lines}\n(set qc.strict: false in config/config.yaml to go on anyway)")
    return out


def paint_next(uncertain: Sequence[tuple[str, int]], n: int = 5) -> list[dict]:
    """The slices to paint next: the ``n`` with the most voxels near probability 0.5,
    from ``(slice name, count)`` pairs, most uncertain first."""
    ranked = sorted(uncertain, key=lambda t: (-int(t[1]), t[0]))
    return [{"slice": name, "uncertain_voxels": int(k)} for name, k in ranked[:n] if k > 0]


def paint_next_check(uncertain_pixels: dict[str, int], n: int = 5):
    """The QC record of the slices to paint next (an ``ok`` check whose message names them,
    shown in ``qc.html``), from the volume's ``uncertain_pixels`` (slice -> pixels whose
    fossil probability lies within 0.15 of 0.5)."""
    ranked = paint_next(list(uncertain_pixels.items()), n)
    text = ", ".join(f"{r['slice']} ({r['uncertain_voxels']} px near 0.5)" for r in ranked)
    return replace(
        check("segment", "paint_next", ranked[0]["uncertain_voxels"] if ranked else 0, "few", bad=False, unit="px"),
        message=f"slices to paint next: {text}" if ranked else "no pixel is near probability 0.5")


def keep_failure_evidence(folder: Path, files: Iterable[Path], checks: list[dict]) -> None:
    """Copy ``files`` (those that exist) and the checks into ``folder``, which Snakemake
    does not clean when the job fails (it is not a declared output)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for f in files:
        f = Path(f)
        if f.is_file():
            with atomic_path(folder / f.name) as tmp:
                shutil.copyfile(f, tmp)
    write_json(folder / "checks.json", checks)


def clear_failure_evidence(folder: Path) -> None:
    """Remove the evidence of an earlier failure of this stage (the stage succeeded now)."""
    folder = Path(folder)
    if folder.is_dir():
        shutil.rmtree(folder)


# ----------------------------------------------------------------------------- helpers


def share(n: int, total: int) -> float:
    """``n / total`` (0 when ``total`` is 0)."""
    return float(n) / total if total else 0.0


# ----------------------------------------------------------------------------- summary and report


STAGE_FILES = {
    "registration": "registered/crop.json",
    "threshold": "threshold/threshold.json",
}


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def specimen_summary(specimen: str, stage_jsons: dict[str, Path], figures: dict[str, Path],
                     extra: dict[str, list[dict]] | None = None) -> dict:
    """The per-specimen QC summary: every stage's checks (from the ``"qc"`` key of its
    JSON), the worst level per stage and overall, the key figures, and the figures'
    paths. ``stage_jsons`` maps a stage label (``registration``, ``threshold``,
    ``mesh whole``, ...) to its JSON file; ``extra`` adds checks (as dicts) to a stage's."""
    stages = {}
    worst = "ok"
    for label, path in stage_jsons.items():
        doc = _read_json(path) or {}
        checks = doc.get("qc", []) + list((extra or {}).get(label, []))
        level = max((c["level"] for c in checks), key=LEVELS.index, default="ok")
        stages[label] = {"file": str(path), "level": level, "checks": checks}
        pieces = judged_pieces(doc.get("islands") or {})
        if pieces:
            stages[label]["pieces"] = pieces
        worst = max(worst, level, key=LEVELS.index)
    return {"specimen": specimen, "level": worst, "stages": stages,
            "figures": {k: str(v) for k, v in figures.items()}}


def suggest_summary(suggest_json: Path) -> dict:
    """The QC report's record of a specimen's suggested retouching (``suggest.json`` of
    :func:`grindstack.suggest.write_suggestions`): its folder, slice and pixel counts."""
    doc = _read_json(suggest_json) or {}
    return {"dir": str(Path(suggest_json).with_suffix("")), "slices": len(doc.get("slices", {})),
            "red_px": int(doc.get("red_px", 0)), "green_px": int(doc.get("green_px", 0))}


def _suggest_item(s: dict) -> str:
    """The report's line on a specimen's suggested retouching (none if not asked for)."""
    sg = s.get("suggest")
    if not sg:
        return ""
    text = (f"suggested retouching: {sg['slices']} slices, {sg['red_px']} px red (grains, ghosts), "
            f"{sg['green_px']} px green (halo losses) in {sg['dir']}/; review them, then copy the ones "
            f"you keep into retouch/{s['specimen']}/")
    return f'<li class="suggest">{html_text(text)}</li>'


_COLOURS = {"ok": "#2e7d32", "warning": "#f9a825", "error": "#c62828"}
_PIECE_KEYS = ("bbox_mm", "volume_mm3", "faces", "contrast_sigma", "bins", "cross_section_cv", "body_distance_px",
               "why", "thumbnail")


def judged_pieces(islands: dict) -> list[dict]:
    """The pieces a mesh's island rule judged (its stats' ``islands``: ``kept_by_rule`` and
    ``rejected_by_rule``), each with ``verdict`` (``kept``/``removed``), its box (mm), its
    evidence and its thumbnail's path, for ``qc.json`` and the page."""
    out = []
    for key, verdict in (("kept_by_rule", "kept"), ("rejected_by_rule", "removed")):
        for r in islands.get(key, []):
            out.append({"verdict": verdict, **{k: r[k] for k in _PIECE_KEYS if k in r}})
    return out


def _piece_html(label: str, p: dict) -> str:
    """One judged piece on the page: its thumbnail and an escaped caption (verdict, box, why)."""
    box = p.get("bbox_mm", {})
    where = " .. ".join(str(np.round(box[k], 2).tolist()) for k in ("min", "max") if k in box)
    text = f"{label}: {p['verdict']} by the island rule, {where} mm: {p.get('why', 'elongated')}"
    img = _thumb(Path(p["thumbnail"]), 160) if p.get("thumbnail") else ""
    return f'<div class="piece {html_text(p["verdict"])}">{img}<p>{html_text(text)}</p></div>'


def _thumb(path: Path, max_px: int = 360) -> str:
    """An inline ``<img>`` (base64 PNG, downsized) of ``path``, or a note when missing."""
    p = Path(path)
    if not p.is_file():
        return f'<div class="missing">{html_text(p.name)}: not made</div>'
    with Image.open(p) as im:
        im = im.convert("RGB")
        im.thumbnail((max_px, max_px))
        buf = io.BytesIO()
        im.save(buf, format="PNG", optimize=True)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<figure><img src="data:image/png;base64,{data}" alt="{html_text(p.name)}"><figcaption>' \
           f'{html_text(p.name)}</figcaption></figure>'


def _value(c: dict) -> str:
    v = c.get("value")
    if isinstance(v, float):
        v = f"{v:.4g}"
    return f"{v}{(' ' + c['unit']) if c.get('unit') and v is not None else ''}"


def write_report(summaries: list[dict], out_html: Path) -> None:
    """One self-contained page: per specimen a row of traffic lights (one per check), the
    fix text of every warning and error, and thumbnails of its figures."""
    rows = []
    for s in summaries:
        lights, fixes = [], []
        for label, st in s["stages"].items():
            for c in st["checks"]:
                colour = _COLOURS[c["level"]]
                tip = html_text(f"{label}: {c['name']} = {_value(c)} (limit {c['limit']})")
                lights.append(f'<span class="light" style="background:{colour}" title="{tip}"></span>'
                              f'<span class="lab">{html_text(c["name"])}<br><b>{html_text(_value(c))}</b></span>')
                if c["level"] == "ok" and c.get("message"):  # a decision on record (the method and why)
                    fixes.append(f'<li class="ok"><b>{html_text(label)}</b>: {html_text(c["name"])} '
                                 f'{html_text(_value(c))}: {html_text(c["message"])}</li>')
                elif c["level"] != "ok":
                    text = c["message"] + (f"; {c['fix']}" if c.get("fix") else "")
                    if c["level"] == "error" and not c.get("strict", _QC.strict):
                        text += " (qc.strict is false: the run went on)"
                    fixes.append(f'<li class="{c["level"]}"><b>{html_text(label)}</b>: {html_text(text)}</li>')
        thumbs = "".join(_thumb(Path(p)) for p in s["figures"].values())
        pieces = "".join(_piece_html(label, p) for label, st in s["stages"].items() for p in st.get("pieces", []))
        rows.append(
            f'<section><h2><span class="light big" style="background:{_COLOURS[s["level"]]}"></span>'
            f'{html_text(s["specimen"])}</h2><div class="lights">{"".join(lights)}</div>'
            f'<ul class="fixes">{"".join(fixes)}'
            f'{"" if s["level"] != "ok" else "<li class=ok>no warnings or errors</li>"}{_suggest_item(s)}</ul>'
            f'<div class="thumbs">{thumbs}</div>'
            + (f'<h3>Pieces below the size floors judged by the island rule</h3><div class="pieces">{pieces}</div>'
               if pieces else "") + '</section>'
        )
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>grindstack QC report</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5em; color: #222; }}
section {{ border-top: 1px solid #ccc; padding: 0.6em 0; }}
.lights {{ display: flex; flex-wrap: wrap; gap: 0.4em 1.2em; align-items: center; }}
.light {{ display: inline-block; width: 0.9em; height: 0.9em; border-radius: 50%; margin-right: 0.3em; }}
.light.big {{ width: 1.1em; height: 1.1em; vertical-align: -0.1em; }}
.lab {{ font-size: 0.8em; display: inline-block; }}
.fixes li.error {{ color: #c62828; }} .fixes li.warning {{ color: #8d6e00; }} .fixes li.ok {{ color: #2e7d32; }}
.thumbs {{ display: flex; flex-wrap: wrap; gap: 0.6em; }}
.pieces {{ display: flex; flex-wrap: wrap; gap: 0.8em; }}
.piece {{ max-width: 22em; font-size: 0.8em; }} .piece.kept p {{ color: #8d6e00; }} .piece.removed p {{ color: #555; }}
figure {{ margin: 0; }} figcaption {{ font-size: 0.75em; color: #555; }}
.missing {{ font-size: 0.8em; color: #777; border: 1px dashed #aaa; padding: 1em; }}
</style></head><body>
<h1>grindstack QC report</h1>
<p>One row per specimen: a light per check (green ok, amber warning, red error; hover for the limit),
the fix for every warning and error, and the figures to look at.</p>
{"".join(rows)}
</body></html>
"""
    with atomic_path(Path(out_html)) as tmp:
        tmp.write_text(page, encoding="utf-8")


def run_summary(results: Path, specimens: Iterable[str]) -> list[str]:
    """Short end-of-run lines: per specimen the warnings and errors found in its stage
    JSONs and in ``qc/failed/*/checks.json`` (what ``onsuccess``/``onerror`` print)."""
    results = Path(results)
    lines = []
    for sp in specimens:
        found = []
        d = results / sp
        for path in sorted(d.glob("registered/crop.json")) + sorted(d.glob("threshold/threshold.json")) \
                + sorted(d.glob("mesh/*_stats.json")) + sorted(d.glob("qc/failed/*/checks.json")):
            doc = _read_json(path)
            checks = doc if isinstance(doc, list) else (doc or {}).get("qc", [])
            for c in checks:
                if isinstance(c, dict) and c.get("level") in ("warning", "error"):
                    found.append(f"  {c['level']}: {c['stage']}: {c['message']}"
                                 + (f"; {c['fix']}" if c.get("fix") else ""))
        if found:
            lines.append(f"{sp}:")
            lines.extend(dict.fromkeys(found))  # keep order, drop repeats
    return lines


_FAILED_RULE = re.compile(r"^Error in rule (\S+):\s*$")
_JOB_LOG = re.compile(r"^\s+log: (.*?)(?: \(check log file\(s\) for error details\))?\s*$")
_LOGGED_ERROR = re.compile(r" (?:ERROR|CRITICAL) [\w.]+: (.*)$")


def failed_jobs(snakemake_logs: Iterable[Path]) -> list[dict]:
    """The jobs a run's Snakemake log files report as failed (``Error in rule <name>:``
    blocks): ``{"rule", "logs" (the job's log files)}`` each, in the order reported."""
    jobs: list[dict] = []
    for path in snakemake_logs:
        try:
            text = Path(path).read_text(encoding="utf-8", errors="replace")
        except OSError:
            continue
        for line in text.splitlines():
            if m := _FAILED_RULE.match(line):
                jobs.append({"rule": m.group(1), "logs": []})
            elif jobs and not jobs[-1]["logs"] and (m := _JOB_LOG.match(line)):
                jobs[-1]["logs"] = [s.strip() for s in m.group(1).split(",") if s.strip()]
    return jobs


def last_logged_error(log: Path) -> str | None:
    """The message of the last ERROR line of a job's log (the one-line error), or None."""
    try:
        lines = Path(log).read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return None
    found = [m.group(1) for ln in lines if (m := _LOGGED_ERROR.search(ln))]
    return found[-1] if found else None


def end_of_run(results: Path, specimens: Iterable[str], *, failed: bool = False,
               snakemake_logs: Iterable[Path] = ()) -> str:
    """What a run prints when it ends (``onsuccess``/``onerror``): when it failed, that it
    failed and where (each failed rule, its log and the error logged there); then the QC
    warnings and errors (:func:`run_summary`), and "no warnings or errors" only after a run
    that did not fail."""
    out = []
    if failed:
        logs = [str(p) for p in snakemake_logs]
        jobs = failed_jobs(logs)
        for job in jobs:
            where = f" (log {', '.join(job['logs'])})" if job["logs"] else ""
            error = next((e for e in map(last_logged_error, job["logs"]) if e), None)
            out.append(f"grindstack: the run FAILED in rule {job['rule']}{where}" + (f": {error}" if error else ""))
        if not jobs:
            out.append("grindstack: the run FAILED" + (f"; see the Snakemake log {logs[-1]}" if logs else ""))
    lines = run_summary(Path(results), specimens)
    if lines:
        out.append("grindstack QC (details and figures: results/qc.html):")
        out.extend(lines)
    elif not failed:
        out.append("grindstack QC: no warnings or errors")
    return "\n".join(out) + "\n"


def assembly_summary(name: str, placement_json: Path) -> dict:
    """The QC row of an assembly, from its ``placement.json``: each automatic face match
    (weak or ambiguous: a warning with the figure) and the merged model (watertight)."""
    doc = _read_json(placement_json) or {}
    checks = []
    for part in doc.get("parts", []):
        q = part.get("quality")
        if not q:
            continue
        weak = bool(q.get("weak"))
        checks.append(check(
            "assembly", f"match {part.get('name')}", round(float(q.get("ncc", float("nan"))), 3),
            f"NCC >= {q.get('weak_ncc_below')}, second peak ratio <= {q.get('ambiguous_ratio_above')}", bad=weak,
            level="warning",
            message=f"the automatic face match of {part.get('name')} is weak or ambiguous (NCC {q.get('ncc', 0):.3f}, "
                    f"second peak ratio {q.get('second_peak_ratio', 0):.3f})",
            fix="check the assembly's poster; give a manual placement in config/config.yaml "
                "(assemblies.<name>.parts: placement {mirror, rotate_deg, translate_mm})").to_dict())
    merged = doc.get("merged")
    if merged:
        checks.append(check("assembly", "merged watertight", bool(merged.get("watertight")), "true",
                            bad=not merged.get("watertight"), level="warning",
                            message="the merged model is not one closed surface",
                            fix="check the seam in the assembly's poster").to_dict())
    level = max((c["level"] for c in checks), key=LEVELS.index, default="ok")
    poster = Path(placement_json).parent / "render" / "poster.png"
    return {"specimen": f"assembly {name}", "level": level,
            "stages": {"assembly": {"file": str(placement_json), "level": level, "checks": checks}},
            "figures": {"poster": str(poster)}}
