"""Phase 1, the datum (:func:`register_datum`: settings, corrections, the method, the datum's
fiducial fit) and phase 2, pass 1 by slab (:func:`register_fit`: each slice's fiducial fit or
intensity registration, the fallbacks' registrations to their neighbours)."""

from __future__ import annotations

import contextlib
import functools
import logging
import multiprocessing
import sys
import threading
import warnings
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict
from pathlib import Path

import numpy as np

from grindstack.imaging import channel_mean
from grindstack.io import InputError, SliceFile, read_slice
from grindstack.params import Correction, RegisterParams, read_corrections
from grindstack.register.checks import is_photographic
from grindstack.register.fiducial import FiducialError, FiducialFit, fit_fiducial_edges, rigid_from_fiducials
from grindstack.register.helpers import COARSE_FACTOR, _blas_single_threaded, block_mask
from grindstack.register.intensity import keyframes, register_intensity, register_intensity_detail
from grindstack.register.method import choose_method_and_fit
from grindstack.register.stack import (
    _jsonable,
    _rigid_row,
    _Stack,
    _stack_of,
    check_register_params,
    fiducial_fit_from_document,
)

_log = logging.getLogger("grindstack.register")  # the whole stage logs as one


def _toward_datum(i: int, datum: int, active: set[int]) -> int | None:
    """The nearest active slice from ``i`` towards the datum (the datum itself at most)."""
    step = -1 if i > datum else 1
    j = i + step
    while j != datum + step and 0 <= j:
        if j in active:
            return j
        j += step
    return None


# ============================================================================ phase 1: the datum


def _open_stack(slices: list[SliceFile], datum: int, corrections_tsv: Path | None) -> tuple[_Stack, np.ndarray]:
    """Read the corrections and the datum photo (a dropped datum is an :class:`InputError`):
    the stack and the datum photo."""
    names = [s.name for s in slices]
    corrections = read_corrections(Path(corrections_tsv), names) if corrections_tsv else {}
    dropped = {i for i, nm in enumerate(names) if corrections.get(nm, Correction()).drop}
    if datum in dropped:
        raise InputError(f"{corrections_tsv}: the datum slice {names[datum]} is dropped; "
                         "choose another register.datum or keep it")
    active = [i for i in range(len(slices)) if i not in dropped]
    img = read_slice(slices[datum])
    tsv = str(corrections_tsv) if corrections_tsv else None
    return _Stack(slices, names, datum, tuple(img.shape), corrections, tsv, dropped, active), img


def _resolve_method(stack: _Stack, params: RegisterParams, datum_img: np.ndarray,
                    log: logging.Logger) -> tuple[str, dict | None, FiducialFit | None]:
    """``register.method``, with ``auto`` decided by :func:`choose_method` (and its figures),
    and the datum's fiducial fit where that decision made it (:func:`choose_method_and_fit`)."""
    if params.method != "auto":
        return params.method, None, None
    method, choice, datum_fit = choose_method_and_fit(
        [stack.slices[i] for i in stack.active], stack.active.index(stack.datum), params.corner,
        max_angle_deg=params.max_angle_deg, crop_margin_px=params.crop_margin_px, datum_img=datum_img)
    log.info("register.method auto -> %s: %s", method, choice["reason"])
    return method, choice, datum_fit


def _fit_datum(stack: _Stack, datum_img: np.ndarray, corner: str, log: logging.Logger,
               datum_fit: FiducialFit | None = None) -> FiducialFit:
    """The datum photo's fiducial fit (:class:`InputError` without edges); ``datum_fit``: the
    same fit, made already by the method's choice (the same photo, corner and mask)."""
    try:
        if datum_fit is None:
            datum_fit = fit_fiducial_edges(datum_img, corner, mask=block_mask(datum_img, COARSE_FACTOR))
    except FiducialError as e:
        raise InputError(
            f"{stack.slices[stack.datum].path}: the fiducial edges of the datum photo are not found ({e}); "
            "set register.corner, choose another register.datum, or use register.method: intensity"
        ) from None
    log.info("datum %s: corner %s at (%.2f, %.2f), edges %.4f / %.4f deg, residual %.3f px",
             stack.names[stack.datum], datum_fit.corner, *datum_fit.corner_xy, datum_fit.angle_h_deg,
             datum_fit.angle_v_deg, datum_fit.residual_px)
    return datum_fit


@_blas_single_threaded
def register_datum(slices: list[SliceFile], *, params: RegisterParams, corrections_tsv: Path | None = None,
                   threads: int = 1, log: logging.Logger | None = None) -> dict:
    """Phase 1 of the registration (one job per specimen): check the settings, read the
    corrections and the datum photo, resolve the method (``auto``: :func:`choose_method`)
    and fit the datum's fiducial edges (fiducial method).

    Parameters
    ----------
    slices : list of SliceFile
        The photos, in stack order.
    params : RegisterParams
        The ``register`` section.
    corrections_tsv : Path, optional
        The manual corrections (:func:`read_corrections`).
    threads : int
        Worker threads (named in the log; the later phases use them).
    log : logging.Logger, optional

    Returns
    -------
    dict
        The datum document (JSON-able): the slice ``names``, the ``datum``, the photos'
        ``shape``, the ``corrections`` and the slices they drop (``dropped``), the
        ``method`` and its ``choice``, the datum's fiducial fit (``datum_fit``,
        ``dataclasses.asdict``; None but for the fiducial method) and ``photographic``
        (:func:`is_photographic` of the datum photo).
    """
    log = log or _log
    check_register_params(params, len(slices))
    stack, datum_img = _open_stack(slices, int(params.datum), corrections_tsv)
    method, choice, auto_fit = _resolve_method(stack, params, datum_img, log)
    log.info("registering %d slices (%d dropped) by %s, datum %s, threads %d",
             len(slices), len(stack.dropped), method, stack.names[stack.datum], max(1, int(threads)))
    datum_fit = _fit_datum(stack, datum_img, params.corner, log, auto_fit) if method == "fiducial" else None
    return _jsonable({
        "names": stack.names, "datum": stack.datum, "shape": list(stack.shape),
        "corrections": {nm: asdict(c) for nm, c in stack.corrections.items()},
        "corrections_tsv": stack.corrections_tsv, "dropped": sorted(stack.dropped),
        "method": method, "choice": choice, "datum_fit": None if datum_fit is None else asdict(datum_fit),
        "photographic": is_photographic(datum_img)})


# ============================================================================ phase 2: pass 1 by slab


def _fit_slice(stack: _Stack, corner: str, i: int):
    """Slice ``i``'s fiducial fit at ``corner`` (None and why where the edges are not
    found) and its coarse block mask, packed (``np.packbits``: an eighth of the bytes to send
    back from a worker process): ``(i, fit, packed mask, error)``. The fit reads an
    average-down and two strips of the photo: it takes the photo as a view of the file
    where it can (:func:`read_slice_view`), without the copy of every pixel."""
    g = stack.read(i, view=True)
    m = block_mask(g, COARSE_FACTOR)
    try:
        return i, fit_fiducial_edges(g, corner, mask=m), np.packbits(m), None
    except FiducialError as e:
        return i, None, np.packbits(m), str(e)


def _fallback_registration(stack: _Stack, max_angle_deg: float, i: int):
    """Slice ``i`` (its edges not found) registered by intensity to its neighbour towards
    the datum (which may lie in another slab): ``(i, neighbour, transform)``."""
    j = _toward_datum(i, stack.datum, set(stack.active))
    return i, j, register_intensity(stack.read(i), stack.read(j), max_angle_deg)


FIT_PROCESSES_MIN_SLICES = 8  # fewer slices than this are fitted on threads (the forks would cost more)


def fit_workers(threads: int, n: int) -> Executor:
    """The workers of a fiducial pass 1 over ``n`` slices: with more than one thread, on
    Linux, from a process running no other Python thread, ``threads`` forked processes;
    otherwise ``threads`` threads. The fit is many short numpy calls that hold the GIL (the
    block mask, RANSAC, the strips' peaks and line fits), so two threads keep only ~1.5 cores
    busy and each pays for the other's GIL hand-overs: on the 120-slice 1000x800 benchmark,
    pass 1 on two processes takes 0.46-0.60 s of wall and 0.85-0.97 CPU s, against 0.77-0.92 s
    and 1.16-1.39 CPU s on two threads. A worker reads its photos itself and returns only the
    fit and the coarse mask; the processes are forked (no second import), and only from a
    process with one Python thread, as forking beside running threads can deadlock the child.

    They are forked here, all at once. The process's other threads are then the BLAS worker
    pools of numpy's and scipy's OpenBLAS, idle, which OpenBLAS re-initialises in a forked child
    (its ``pthread_atfork`` handlers): Python's warning that the process is multi-threaded is
    about them, and is silenced for these forks only."""
    if not (threads > 1 and n >= FIT_PROCESSES_MIN_SLICES and sys.platform == "linux"
            and threading.active_count() == 1):
        return ThreadPoolExecutor(max_workers=max(1, int(threads)))
    pool = ProcessPoolExecutor(max_workers=int(threads), mp_context=multiprocessing.get_context("fork"))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", r"This process .* is multi-threaded, use of fork\(\)", DeprecationWarning)
        pool.submit(int).result()  # the first task forks every worker (the fork start method starts them all)
    return pool


@contextlib.contextmanager
def worker_deaths_explained(what: str):
    """A worker process that died (:class:`BrokenProcessPool`) as a :class:`RuntimeError`
    saying what happened and what to do."""
    try:
        yield
    except BrokenProcessPool:
        raise RuntimeError(f"{what}: a worker process died (killed, most likely for lack of memory); "
                           "give the job more memory or run it with one thread") from None


def _fit_fiducial_slab(stack: _Stack, datum_fit: FiducialFit, inside: list[int], params: RegisterParams,
                       pool: Executor) -> dict[str, np.ndarray]:
    """Pass 1 of the fiducial method for the slices ``inside``: each one's transform
    (:func:`rigid_from_fiducials`), fit residual and packed coarse block mask, or why its
    edges are not found; for those (with ``fallback: intensity``) the intensity transform to
    the neighbour towards the datum, which :func:`register_plan` composes after the
    neighbour's."""
    n = len(inside)
    transform, residual = np.full((n, 5), np.nan), np.full(n, np.nan)
    ok, masks, errors = np.zeros(n, bool), [], []
    # (chunks: one pickling of the stack and the call per 4 slices or so on processes; threads ignore it)
    chunk = max(1, len(inside) // 32)
    fits = pool.map(functools.partial(_fit_slice, stack, datum_fit.corner), inside, chunksize=chunk)
    for k, (_, fit, packed_mask, err) in enumerate(fits):
        masks.append(packed_mask)
        errors.append(err or "")
        if fit is not None:
            ok[k] = True
            transform[k] = _rigid_row(rigid_from_fiducials(fit, datum_fit))
            residual[k] = fit.residual_px
    failed = [i for i, good in zip(inside, ok, strict=True) if not good] if params.fallback == "intensity" else []
    towards, relative = np.full(n, -1, np.int64), np.full((n, 5), np.nan)
    row = {i: k for k, i in enumerate(inside)}
    for i, j, t in pool.map(functools.partial(_fallback_registration, stack, params.max_angle_deg), failed):
        towards[row[i]], relative[row[i]] = j, _rigid_row(t)
    packed = -(-(stack.shape[0] // COARSE_FACTOR) * (stack.shape[1] // COARSE_FACTOR) // 8)
    return {"index": np.array(inside, np.int64), "ok": ok, "transform": transform, "residual": residual,
            "error": np.array(errors, dtype=str), "mask": np.array(masks, np.uint8).reshape(n, packed),
            "towards": towards, "relative": relative}


def _pair_registration(stack: _Stack, dgrey: np.ndarray, params: RegisterParams, i: int):
    """Slice ``i`` registered by intensity to its reference (the datum, or its neighbour
    towards the datum): ``(i, reference index, transform, ncc)``."""
    if params.intensity_reference == "datum":
        ref_i = stack.datum
    else:
        ref_i = _toward_datum(i, stack.datum, set(stack.active))
    ref = dgrey if ref_i == stack.datum else stack.read(ref_i)
    t, ncc = register_intensity_detail(stack.read(i), ref, params.max_angle_deg)
    return i, ref_i, t, ncc


def _direct_registration(stack: _Stack, dgrey: np.ndarray, max_angle_deg: float, i: int):
    """Slice ``i`` registered by intensity to the datum: ``(i, transform, ncc)``."""
    return (i, *register_intensity_detail(stack.read(i), dgrey, max_angle_deg))


def _fit_intensity_slab(stack: _Stack, inside: list[int], positions: range, params: RegisterParams,
                        pool: ThreadPoolExecutor) -> dict[str, np.ndarray]:
    """Pass 1 of the intensity method for the slices ``inside``: each one (but the datum)
    registered to its reference (:func:`_pair_registration`) and, with ``intensity_reference:
    neighbour``, the keyframes among them (:func:`keyframes`) to the datum directly."""
    others = [i for i in inside if i != stack.datum]
    keys = ([i for i in keyframes(stack.active, stack.datum) if i in positions]
            if params.intensity_reference == "neighbour" else [])
    dgrey = channel_mean(stack.read(stack.datum)) if others else None
    pair = list(pool.map(functools.partial(_pair_registration, stack, dgrey, params), others))
    direct = list(pool.map(functools.partial(_direct_registration, stack, dgrey, params.max_angle_deg), keys))
    return {"index": np.array(others, np.int64), "reference": np.array([p[1] for p in pair], np.int64),
            "pair": np.array([_rigid_row(p[2]) for p in pair], float).reshape(-1, 5),
            "ncc": np.array([p[3] for p in pair], float),
            "key_index": np.array(keys, np.int64),
            "direct": np.array([_rigid_row(d[1]) for d in direct], float).reshape(-1, 5),
            "direct_ncc": np.array([d[2] for d in direct], float)}


@_blas_single_threaded
def register_fit(slices: list[SliceFile], positions: range, datum_doc: dict, *, params: RegisterParams,
                 threads: int = 1, workers: Executor | None = None,
                 log: logging.Logger | None = None) -> dict[str, np.ndarray]:
    """Phase 2 of the registration (one job per slab): pass 1 for the kept slices at the stack
    ``positions`` (reading the photos of neighbours and of the datum wherever they lie).

    Parameters
    ----------
    slices : list of SliceFile
        The photos, in stack order (all of them).
    positions : range
        The slab's stack positions ``[a, b)`` (dropped slices included).
    datum_doc : dict
        :func:`register_datum`'s document.
    params : RegisterParams
        The ``register`` section.
    threads : int
        Worker threads.
    workers : Executor, optional
        The fiducial fits' workers (:func:`fit_workers`), kept open by the caller; by default
        made for the call.
    log : logging.Logger, optional

    Returns
    -------
    dict of str to ndarray
        The fit document (:func:`save_fit`): per slice fitted (``index``), for the fiducial
        method the transform ``[angle, dx, dy, cx, cy]``, residual, packed coarse mask, or
        the error text and the fallback's neighbour (``towards``) and ``relative``
        transform; for the intensity method the ``reference`` and ``pair`` transform (and
        ``ncc``), and the keyframes' (``key_index``) ``direct`` transforms.
    """
    log = log or _log
    stack = _stack_of(slices, datum_doc)
    inside = [i for i in stack.active if i in positions]
    method = datum_doc["method"]
    doc = {"kind": np.array("fit"), "method": np.array(method),
           "positions": np.array([positions.start, positions.stop], np.int64)}
    if method == "fiducial":
        with contextlib.ExitStack() as own:
            pool = workers or own.enter_context(fit_workers(threads, len(inside)))
            with worker_deaths_explained(f"pass 1 of {len(inside)} slices"):
                doc |= _fit_fiducial_slab(stack, fiducial_fit_from_document(datum_doc["datum_fit"]), inside, params,
                                          pool)
    elif method == "intensity":
        with ThreadPoolExecutor(max_workers=max(1, int(threads))) as pool:
            doc |= _fit_intensity_slab(stack, inside, positions, params, pool)
    log.info("pass 1 (%s) of %d slices at positions %d-%d", method, len(inside), positions.start,
             positions.stop - 1)
    return doc
