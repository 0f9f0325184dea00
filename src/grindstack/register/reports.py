"""The transforms table's rows and the QC plots (``drift.png``, ``residual.png``); on a failed
crop the plots and checks kept as evidence, and the text naming the slices to blame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from grindstack.io import atomic_path, write_json
from grindstack.register.checks import blame_for_crop
from grindstack.register.stack import _plan_parts

# the plots' PNGs at zlib level 1: 25 ms less a run than Pillow's default level 6 (the drift
# plot 174 KB instead of 154 KB), the same pixels
_PNG = {"format": "png", "dpi": 100, "pil_kwargs": {"compress_level": 1}}


def _figure(**kw):
    """A matplotlib ``Figure`` (the object-oriented API, no pyplot state: safe in a worker
    thread or process), imported here: only the plan job and register_single draw, and every
    other registration job would pay ~0.7 s at start-up for matplotlib."""
    from matplotlib.figure import Figure

    return Figure(**kw)


def _plot_drift(path: Path, rows: list[dict]) -> None:
    """``drift.png``: dx, dy and angle of every slice's transform, fallbacks circled."""
    idx = np.array([r["slice"] for r in rows])
    keep = np.array([not r["dropped"] for r in rows])
    fig = _figure(figsize=(8, 6.5))
    axes = fig.subplots(3, 1, sharex=True)
    for ax, key, label in zip(axes, ("dx_px", "dy_px", "angle_deg"), ("dx (px)", "dy (px)", "angle (deg)"), strict=True):
        v = np.array([r[key] for r in rows], float)
        ax.plot(idx[keep], v[keep], ".-", lw=1, ms=3)
        fb = np.array([r["method"] == "intensity-fallback" for r in rows]) & keep
        if fb.any():
            ax.plot(idx[fb], v[fb], "o", mfc="none", color="C3", label="intensity fallback")
            ax.legend(loc="best", fontsize=8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_title("Registration transforms G_i (photo -> datum, about the image centre)")
    axes[-1].set_xlabel("slice index")
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.08, top=0.95, hspace=0.12)  # (tight_layout: 2x slower)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **_PNG)


def _plot_residual(path: Path, rows: list[dict], threshold_px: float) -> None:
    """``residual.png``: every slice's fiducial fit residual against the threshold (px)."""
    idx = np.array([r["slice"] for r in rows])
    res = np.array([r["residual_px"] for r in rows], float)
    fig = _figure(figsize=(8, 3.5))
    ax = fig.subplots()
    ok = np.isfinite(res)
    ax.plot(idx[ok], res[ok], ".-", lw=1, ms=4, label="fiducial fit residual (RMS of inliers)")
    bad = ok & (res > threshold_px)
    if bad.any():
        ax.plot(idx[bad], res[bad], "o", color="C3", label="above threshold")
    ax.axhline(threshold_px, color="C3", ls="--", lw=1, label=f"threshold {threshold_px:g} px")
    nores = ~ok
    if nores.any():
        ax.plot(idx[nores], np.zeros(nores.sum()), "x", color="0.5", label="no fiducial fit (intensity / none / dropped)")
    ax.set_xlabel("slice index")
    ax.set_ylabel("residual (px)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.14, top=0.96)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **_PNG)


def draw_plan_plots(slices, plan: dict, drift_png: Path, residual_png: Path, threshold_px: float) -> None:
    """The drift and residual plots of a plan document (:func:`register_plan`): drawn by the
    plan job itself, or, where :func:`register_specimen` fitted on worker processes, by one of
    them beside pass 2 (the plots need the plan only)."""
    final, residual, methods, manual = _plan_parts(plan)
    rows = _transform_rows(plan["names"], slices, final, residual, methods, manual, set(plan["dropped"]))
    _plot_drift(drift_png, rows)
    _plot_residual(residual_png, rows, threshold_px)


def _crop_blame_text(fps, region, names, manual, corrections_tsv, specimen) -> str:
    """The slices that empty (or shrink most) the common crop, named with their correction
    rows and the fix, or "" when no slice stands out (:func:`blame_for_crop`)."""
    blamed = blame_for_crop(fps, region)
    if not blamed:
        return ""
    what = ", ".join(
        f"{names[i]} ({100 * g:.0f} % of the photo"
        + (f"; it has a correction row in {corrections_tsv}" if i in manual else "") + ")"
        for i, g in blamed[:6])
    return (f"the common crop of the registered slices is emptied by slice(s) {what}: drop them "
            f"(drop: 1 in config/registration/{specimen}.tsv) or correct their transforms; look at drift.png")


def _transform_rows(names, slices, final, residual, meth, manual, dropped) -> list[dict]:
    """The transforms table, one dict per slice (NaN transforms where a slice has none)."""
    rows = []
    for i, name in enumerate(names):
        g = final.get(i)
        rows.append({
            "slice": i, "name": name, "file": str(slices[i].path),
            "dx_px": g.dx_px if g else float("nan"), "dy_px": g.dy_px if g else float("nan"),
            "angle_deg": g.angle_deg if g else float("nan"),
            "residual_px": residual.get(i, float("nan")),
            "method": meth.get(i, "none"), "manual": int(i in manual), "dropped": int(i in dropped),
        })
    return rows


def _keep_registration_evidence(folder, final, names, slices, residual, meth, manual, dropped, drift_png,
                                residual_png, threshold_px, message) -> None:
    """A failed registration: draw the drift and residual plots into ``folder`` (they are
    what the user needs, and Snakemake removes the failed job's outputs)."""
    if not folder:
        return
    folder = Path(folder)
    rows = _transform_rows(names, slices, final, residual, meth, manual, dropped)
    folder.mkdir(parents=True, exist_ok=True)
    _plot_drift(folder / Path(drift_png).name, rows)
    _plot_residual(folder / Path(residual_png).name, rows, threshold_px)
    write_json(folder / "checks.json", [{"stage": "registration", "name": "crop", "level": "error", "value": None,
                                        "limit": "a common crop", "message": message, "fix": "", "strict": True}])
