""":func:`register_specimen`: the five phases in one process, one slab holding the whole stack
(the workflow's ``register_single`` job for a stack that fits one slab; a longer stack runs the
same phases as jobs, slab by slab; the results are the same bytes)."""

from __future__ import annotations

import contextlib
import logging
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from grindstack.io import SliceFile, write_json
from grindstack.params import RegisterParams
from grindstack.register.helpers import _blas_single_threaded
from grindstack.register.pass1 import fit_workers, register_datum, register_fit, worker_deaths_explained
from grindstack.register.pass2 import register_finish, register_warp
from grindstack.register.plan import register_plan
from grindstack.register.reports import draw_plan_plots


def _write_document(path: Path | None, doc: dict) -> None:
    if path is not None:
        write_json(Path(path), doc)


def _fit_plan_and_warp(slices: list[SliceFile], datum: dict, out_dir: Path, *, params: RegisterParams, threads: int,
                       specimen: str, reports: tuple, plan_json: Path | None, log) -> tuple[dict, dict]:
    """Phases 2-4 of :func:`register_specimen`: pass 1 (on :func:`fit_workers`), the plan and
    pass 2; ``reports`` = ``(transforms_tsv, drift_png, residual_png, qc_failed_dir)``.
    Returns the plan and the warp document."""
    transforms_tsv, drift_png, residual_png, qc_failed_dir = reports
    whole = range(len(slices))
    n_fit = len(slices) - len(datum["dropped"])
    with fit_workers(threads, n_fit) if datum["method"] == "fiducial" else contextlib.nullcontext() as workers:
        fit = register_fit(slices, whole, datum, params=params, threads=threads, workers=workers, log=log)
        # the plots need the plan only: where pass 1 ran on processes, one of them, idle now,
        # draws them beside pass 2 (and in a job imports matplotlib there, off the main path); a
        # thread would contend for the GIL with pass 2's threads
        forked = isinstance(workers, ProcessPoolExecutor)
        plan = register_plan(slices, datum, [fit], params=params, transforms_tsv=transforms_tsv, drift_png=drift_png,
                             residual_png=residual_png, qc_failed_dir=qc_failed_dir, specimen=specimen,
                             threads=threads, plots=not forked, log=log)
        _write_document(plan_json, plan)
        plots = workers.submit(draw_plan_plots, slices, plan, drift_png, residual_png,
                               params.residual_threshold_px) if forked else None
        warp = register_warp(slices, whole, plan, out_dir, threads=threads, log=log)
        if plots is not None:
            with worker_deaths_explained("the registration's plots"):
                plots.result()
    return plan, warp


@_blas_single_threaded
def register_specimen(slices: list[SliceFile], out_dir: Path, *, params: RegisterParams, transforms_tsv: Path,
                      crop_json: Path, drift_png: Path, residual_png: Path, corrections_tsv: Path | None = None,
                      threads: int = 1, qc_strict: bool = True, qc_failed_dir: Path | None = None,
                      specimen: str = "", datum_json: Path | None = None, plan_json: Path | None = None,
                      log: logging.Logger | None = None) -> list[dict]:
    """Register and crop a slice stack; write ``out_dir/{name}.png`` for every kept slice.

    The five phases (:func:`register_datum` ... :func:`register_finish`) in one process, one
    slab holding the stack: pass 1 finds each photo's transform ``G_i`` (photo -> datum), pass
    2 warps each photo into the common crop box and writes a lossless PNG; at most ``threads``
    photos (plus the datum) in memory at once. ``method="auto"`` chooses the method per stack
    (:func:`choose_method`); the checks: :func:`registration_checks`. Dropped slices have
    empty (nan) transforms and no image.

    Parameters
    ----------
    slices, out_dir : list of SliceFile, Path
        The photos, in stack order; the folder of the registered slices.
    params : RegisterParams
        The ``register`` section (method, corner, datum, fallback, crop, ...).
    transforms_tsv, crop_json, drift_png, residual_png : Path
        The transforms table (columns ``grindstack.io.stacks.TRANSFORM_COLUMNS``), the crop and the checks (under
        ``"qc"``), and the two QC plots.
    corrections_tsv : Path, optional
        The manual corrections (:func:`read_corrections`).
    threads : int
        Worker threads.
    qc_strict : bool
        An error of the checks stops the registration (:class:`grindstack.qc.QCError`) after
        copying the plots and the table to ``qc_failed_dir``.
    specimen : str
        Names the stack in the QC lines (default: the parent folder of ``out_dir``).
    datum_json, plan_json : Path, optional
        Where to write the datum and plan documents too (as the phase jobs do).
    log : logging.Logger, optional

    Returns
    -------
    list of dict
        The checks, as stored in ``crop_json``.

    Raises
    ------
    InputError
        Bad parameters or corrections, a datum photo without findable edges (fiducial), a slice
        without edges when ``fallback: none``, a crop that leaves a photo or no common crop.
    """
    out_dir = Path(out_dir)
    specimen = specimen or out_dir.parent.name
    datum = register_datum(slices, params=params, corrections_tsv=corrections_tsv, threads=threads, log=log)
    _write_document(datum_json, datum)
    plan, warp = _fit_plan_and_warp(slices, datum, out_dir, params=params, threads=threads, specimen=specimen,
                                    reports=(transforms_tsv, drift_png, residual_png, qc_failed_dir),
                                    plan_json=plan_json, log=log)
    return register_finish(slices, plan, [warp], params=params, slices_dir=out_dir, crop_json=crop_json,
                           transforms_tsv=transforms_tsv, drift_png=drift_png, residual_png=residual_png,
                           qc_strict=qc_strict, qc_failed_dir=qc_failed_dir, specimen=specimen, log=log)
