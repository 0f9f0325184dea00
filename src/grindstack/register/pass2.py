"""Phase 4, pass 2 by slab (:func:`register_warp`: each photo warped into the crop and written
as a PNG, with its digest and grey average-down) and phase 5, checks and records
(:func:`register_finish`: the continuity over all slabs, the checks and their gate,
``crop.json`` and the folder of registered slices)."""

from __future__ import annotations

import functools
import logging
import os
import shutil
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from grindstack.geometry import Rigid
from grindstack.io import InputError, SliceFile, write_image, write_json
from grindstack.params import RegisterParams
from grindstack.qc import clear_failure_evidence
from grindstack.qc import gate as qc_gate
from grindstack.register.checks import (
    SHIFT_FACTOR,
    jump_deviation_px,
    registration_checks,
    shift_of_spectra,
    shift_spectrum,
)
from grindstack.register.helpers import _blas_single_threaded
from grindstack.register.intensity import outside_search_range
from grindstack.register.reports import _transform_rows
from grindstack.register.stack import _plan_parts, _rigid_of, _Stack, _stack_of, load_warp
from grindstack.register.warp import grey_average_down, warp_slice

_log = logging.getLogger("grindstack.register")  # the whole stage logs as one

# Registered slices are lossless PNG, stored without deflate compression: writing takes
# ~3 ms instead of ~28 ms (zlib level 1, the best filter) per 812x592 colour slice, which
# is what lets registration keep up with reading; the files are ~1.7x larger (1.44 MB vs
# 0.83 MB there). For smaller files use {"png:compressionLevel": 1, "png:filter": 64}.
PNG_ATTRIBUTES = {"png:compressionLevel": 0, "png:filter": 8}  # filter 8 = NONE


# ============================================================================ phase 4: pass 2 by slab


DIGEST_ROW_STEP = 8  # the photo digest reads every 8th row (:func:`photo_digest`)


def photo_digest(img: np.ndarray) -> str:
    """The digest of a photo that proposes exact copies (:func:`stack_continuity`): CRC-32
    (8 hex digits) of every :data:`DIGEST_ROW_STEP`-th row of its pixels in RGB order, top
    row first, whatever the file's layout (``img`` may be a view of a BMP file,
    :func:`grindstack.io.read_slice_view`). The same pixels give the same digest in any
    format; :func:`register_finish` compares the pixels of photos whose digests match, so
    photos that differ only between the rows read are not named copies. ~0.1 ms a 1000x800
    colour photo (the CRC-32 of all its pixels took 0.65 ms)."""
    rows = img[::DIGEST_ROW_STEP]
    if rows.ndim == 3 and not rows.flags.c_contiguous:
        packed = np.empty(rows.shape, rows.dtype)
        for c in range(rows.shape[2]):  # channel by channel: numpy's fast strided copies
            packed[:, :, c] = rows[:, :, c]
        rows = packed
    return f"{zlib.crc32(np.ascontiguousarray(rows)):08x}"


def _warp_and_write(stack: _Stack, final: dict[int, Rigid], box, slices_dir: Path, i: int):
    """Pass 2 for slice ``i``: warp its photo into the crop, write the PNG; return the
    photo's digest (:func:`photo_digest`) and a grey average-down (``SHIFT_FACTOR``) of the
    registered slice (None when too small) for the neighbour shifts.

    The photo is read as a view of the file where it can (:func:`read_slice_view`): the warp
    copies only the cut-out it reads into RGB order (:func:`warp_slice`) and the digest a
    sample of rows, instead of a decode of every pixel (~1 ms of the 1.5 ms a 1000x800 photo)."""
    img = stack.read(i, view=True)
    out = warp_slice(img, final[i], box)
    write_image(slices_dir / f"{stack.names[i]}.png", out, attributes=PNG_ATTRIBUTES)
    small = grey_average_down(out, SHIFT_FACTOR) if min(out.shape[:2]) >= 8 * SHIFT_FACTOR else None
    return photo_digest(img), small


def _warp_document(inside: list[int], written: list, box, positions: range) -> dict[str, np.ndarray]:
    """The warp document of a slab: per slice warped (``index``) the photo's ``digest`` and
    the registered slice's grey average-down (``small``, stacked; empty when the crop is too
    small for one, ``has_small`` false)."""
    w, h = box[2] - box[0], box[3] - box[1]
    has_small = min(h, w) >= 8 * SHIFT_FACTOR
    if has_small and written:
        small = np.stack([s for _, s in written])
    else:
        small = np.zeros((len(written), *((h // SHIFT_FACTOR, w // SHIFT_FACTOR) if has_small else (0, 0))), np.float32)
    return {"kind": np.array("warp"), "positions": np.array([positions.start, positions.stop], np.int64),
            "index": np.array(inside, np.int64), "digest": np.array([d for d, _ in written], dtype=str),
            "small": small, "has_small": np.array(has_small)}


@_blas_single_threaded
def register_warp(slices: list[SliceFile], positions: range, plan: dict, out_dir: Path, *, threads: int = 1,
                  log: logging.Logger | None = None) -> dict[str, np.ndarray]:
    """Phase 4 of the registration (one job per slab): pass 2 for the kept slices at the
    stack ``positions``: each photo warped into the crop and written to ``out_dir/{name}.png``.

    Parameters
    ----------
    slices : list of SliceFile
        The photos, in stack order (all of them).
    positions : range
        The slab's stack positions ``[a, b)``.
    plan : dict
        :func:`register_plan`'s document.
    out_dir : Path
        The slab's folder of registered slices.
    threads : int
        Worker threads (at most this many photos in memory at once).
    log : logging.Logger, optional

    Returns
    -------
    dict of str to ndarray
        The warp document (:func:`save_warp`): the continuity evidence of the slab's slices
        (photo digests and grey average-downs) for :func:`stack_continuity`.
    """
    log = log or _log
    stack = _stack_of(slices, plan)
    final, _, _, _ = _plan_parts(plan)
    box = tuple(int(v) for v in plan["box"])
    inside = [i for i in stack.active if i in positions]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(max_workers=max(1, int(threads))) as pool:
        written = list(pool.map(functools.partial(_warp_and_write, stack, final, box, out_dir), inside))
    log.info("pass 2: %d slices at positions %d-%d into %s", len(inside), positions.start, positions.stop - 1,
             out_dir)
    return _warp_document(inside, written, box, positions)


# ============================================================================ phase 5: checks and records


def neighbour_correlation(prev_small: np.ndarray, small: np.ndarray) -> float:
    """The Pearson correlation of two registered neighbours' grey average-downs (NaN for a
    featureless pair): near 1 for neighbours that show the same rock in the same place,
    near 0 for a slice turned or moved against its neighbour."""
    return _correlation_of_spectra(shift_spectrum(prev_small), shift_spectrum(small))


def _correlation_of_spectra(prev: tuple, this: tuple) -> float:
    """:func:`neighbour_correlation` from the two slices' :func:`shift_spectrum`."""
    (a, a_flat, _), (b, b_flat, _) = prev, this
    if a_flat or b_flat:
        return float("nan")
    return float(np.mean(a * b))


def _copies(names: list[str], active: list[int], digests: list[str], same) -> list[tuple[str, str]]:
    """``(copy, original)`` name pairs of the slices whose digests match an earlier one's
    (and, given ``same(i, j)``, whose photos it finds the same), each copy named once with
    the first slice it copies."""
    found, earlier = [], {}
    for i, d in zip(active, digests, strict=True):
        match = next((j for j in earlier.get(d, []) if same is None or same(i, j)), None)
        if match is not None:
            found.append((names[i], names[match]))
        earlier.setdefault(d, []).append(i)
    return found


def stack_continuity(names: list[str], active: list[int], written, same=None) -> tuple[list[tuple[str, str]],
                                                                                      np.ndarray, np.ndarray]:
    """Photos that are exact copies, how far each registered slice lies off the stack's
    smooth course (px, :func:`jump_deviation_px`), and how well it correlates with the
    previous one (:func:`neighbour_correlation`).

    Parameters
    ----------
    names : list of str
        The slice names, by index.
    active : list of int
        The slices kept, in order.
    written : iterable of (str, ndarray or None)
        Per active slice, in order: the photo's digest and the registered slice's grey
        average-down (None when too small), as :func:`_warp_and_write` returns them.
    same : callable, optional
        ``same(i, j)``: whether the photos of slices ``i`` and ``j``, whose digests match, are
        the same pixels (without it, matching digests name copies).

    Returns
    -------
    (duplicates, deviations, correlation)
        ``(copy, original)`` name pairs; one deviation per active slice (zeros when the
        last slice has no average-down); per active slice the correlation with the previous
        kept slice (NaN for the first, and where there are no average-downs).
    """
    steps, digests, corr, prev, spectrum = [], [], [], None, None
    for digest, small in written:
        digests.append(digest)
        ok = prev is not None and small is not None
        # each slice's spectrum once (it serves as "this" and then as "prev"): the same values
        # as neighbour_shift_px and neighbour_correlation of the pair
        prev_spectrum, spectrum = spectrum, shift_spectrum(small) if small is not None else None
        steps.append(shift_of_spectra(prev_spectrum, spectrum) if ok else np.zeros(2))
        corr.append(_correlation_of_spectra(prev_spectrum, spectrum) if ok else float("nan"))
        prev = small
    dev = jump_deviation_px(np.array(steps)) if steps and prev is not None else np.zeros(len(active))
    return _copies(names, active, digests, same), dev, np.array(corr, float)


def _continuity_evidence(warp_docs, active: list[int]):
    """Per kept slice in stack order, the photo's digest and the registered slice's grey
    average-down (None when too small), from the slabs' warp documents in stack order
    (dicts, or paths read one at a time with :func:`load_warp`)."""
    expected = iter(active)
    for n, d in enumerate(warp_docs):
        doc = load_warp(d) if isinstance(d, str | Path) else d
        has_small = bool(doc["has_small"])
        for k, i in enumerate(doc["index"].tolist()):
            if i != next(expected, None):
                raise InputError(f"{d if isinstance(d, str | Path) else f'warp document {n}'}: slice {i} is not the "
                                 "next kept slice of the plan (the slabs' warp documents out of order or stale); "
                                 "rerun register_warp for every slab")
            yield str(doc["digest"][k]), (doc["small"][k] if has_small else None)
    rest = next(expected, None)
    if rest is not None:
        raise InputError(f"the slabs' warp documents lack slice {rest} and after: rerun register_warp for every slab")


def link_slices(slab_dirs: list[Path], names: list[str], slices_dir: Path) -> None:
    """Make ``slices_dir`` the folder of registered slices: a hard link to each slice's PNG in
    the slab folders (a copy where the file system refuses the link). It is made beside
    ``slices_dir`` and renamed into place, replacing an earlier one.

    Parameters
    ----------
    slab_dirs : list of Path
        The slabs' folders (:func:`register_warp`).
    names : list of str
        The kept slices: each has one ``{name}.png`` among the slab folders.
    slices_dir : Path
        The folder to make.
    """
    found: dict[str, list[Path]] = {}
    for d in map(Path, slab_dirs):
        for png in d.glob("*.png"):
            found.setdefault(png.stem, []).append(png)
    bad = [nm for nm in names if len(found.get(nm, ())) != 1]
    if bad:
        where = "in two slab folders" if found.get(bad[0]) else "missing from the slab folders"
        folders = f" under {Path(slab_dirs[0]).parent}" if slab_dirs else ""
        raise InputError(f"registered slice {bad[0]}.png {where}{folders}; rerun register_warp for every slab")
    slices_dir = Path(slices_dir)
    tmp = slices_dir.with_name(f".{slices_dir.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        for nm in names:
            src = found[nm][0]
            try:
                os.link(src, tmp / src.name)
            except OSError:
                shutil.copy2(src, tmp / src.name)
        shutil.rmtree(slices_dir, ignore_errors=True)
        os.replace(tmp, slices_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _crop_document(stack: _Stack, plan: dict, shifts: dict[int, float]) -> dict:
    """``crop.json`` without its ``qc``: the box, the photos' size (the transforms' centre),
    its source, the datum, the method and why, and each slice's jump off the stack's course (px)."""
    x0, y0, x1, y1 = plan["box"]
    return {"x0": x0, "y0": y0, "x1": x1, "y1": y1, "width": x1 - x0, "height": y1 - y0,
            "photo_width": stack.shape[1], "photo_height": stack.shape[0], "source": plan["source"],
            "datum": stack.names[stack.datum], "method": plan["method"], "method_choice": plan["choice"],
            "jump_px": {stack.names[i]: round(v, 3) for i, v in shifts.items() if np.isfinite(v)}}


def _remove_dropped_images(slices_dir: Path, stack: _Stack) -> None:
    """Delete the registered images of dropped slices left from an earlier run."""
    for i in stack.dropped:
        stale = slices_dir / f"{stack.names[i]}.png"
        if stale.exists():
            stale.unlink()


def _warn_high_residuals(stack: _Stack, residual: dict[int, float], threshold_px: float,
                         log: logging.Logger) -> None:
    """Log the slices whose fiducial fit residual exceeds the threshold (px)."""
    high = [(stack.names[i], residual[i]) for i in stack.active if residual.get(i, 0.0) > threshold_px]
    for nm, r in high:
        log.warning("slice %s: fiducial fit residual %.3f px exceeds register.residual_threshold_px %.3g",
                    nm, r, threshold_px)
    if high:
        log.warning("%d slice(s) above the residual threshold: %s; check them (residual.png) and add "
                    "corrections if needed", len(high), ", ".join(nm for nm, _ in high))


def _plan_checks(stack: _Stack, plan: dict, warp_docs, params: RegisterParams, figures: dict[str, str]):
    """The continuity over the whole stack (:func:`stack_continuity`) and the registration
    checks (:func:`registration_checks`): ``(checks, shifts)``."""
    final, residual, methods, manual = _plan_parts(plan)
    duplicates, deviations, corr = stack_continuity(
        stack.names, stack.active, _continuity_evidence(warp_docs, stack.active),
        same=lambda i, j: np.array_equal(stack.read(i), stack.read(j)))  # the digests only propose copies
    shifts = dict(zip(stack.active, deviations.tolist(), strict=True))
    rows = _transform_rows(stack.names, stack.slices, final, residual, methods, manual, stack.dropped)
    checks = registration_checks(
        rows=rows, method=plan["method"], choice=plan["choice"], box=tuple(plan["box"]), shape=stack.shape,
        block_px=plan["block_px"], shifts=shifts, duplicates=duplicates,
        residual_threshold_px=params.residual_threshold_px, figures=figures,
        crop_blame=plan["crop_blame"] if plan["source"] == "auto" else "", crop_source=plan["source"],
        photographic=plan["photographic"], continuity=(stack.active, corr, stack.datum),
        out_of_range=_fits_out_of_range(plan, params.max_angle_deg, stack.shape, manual))
    return checks, shifts


def _fits_out_of_range(plan: dict, max_angle_deg: float, shape, manual: set[int]) -> list[tuple[int, int, str]]:
    """The plan's intensity fits outside their own search (:func:`outside_search_range`),
    ``(slice, reference, why)``; slices with a manual correction are the user's."""
    out = []
    for i, j, *row in plan.get("searched", []):
        why = outside_search_range(_rigid_of(row), max_angle_deg, shape)
        if why and i not in manual:
            out.append((int(i), int(j), why))
    return out


def register_finish(slices: list[SliceFile], plan: dict, warp_docs, *, params: RegisterParams, slices_dir: Path,
                    crop_json: Path, transforms_tsv: Path, drift_png: Path, residual_png: Path,
                    slab_dirs: list[Path] | None = None, qc_strict: bool = True, qc_failed_dir: Path | None = None,
                    specimen: str = "", log: logging.Logger | None = None) -> list[dict]:
    """Phase 5 of the registration (one job per specimen): the continuity over all slabs in
    stack order, the registration checks and their gate, ``crop.json`` and (given
    ``slab_dirs``) ``slices_dir`` made of hard links to the slabs' PNGs (:func:`link_slices`).

    Parameters
    ----------
    slices : list of SliceFile
        The photos, in stack order.
    plan : dict
        :func:`register_plan`'s document.
    warp_docs : list of dict or Path
        Every slab's :func:`register_warp` document (or its file), in stack order.
    params : RegisterParams
        The ``register`` section.
    slices_dir : Path
        The folder of registered slices (the slabs' folder itself without ``slab_dirs``).
    crop_json, transforms_tsv, drift_png, residual_png : Path
        The crop and checks (written), the table and the plots (named, and kept on a failure).
    slab_dirs : list of Path, optional
        The slabs' folders of PNGs, linked into ``slices_dir``.
    qc_strict : bool
        An error of the checks stops the registration (:class:`grindstack.qc.QCError`) after
        copying the plots and the table to ``qc_failed_dir``.
    specimen : str
        Names the stack in the QC lines (default: the parent folder of ``slices_dir``).
    log : logging.Logger, optional

    Returns
    -------
    list of dict
        The checks, as stored in ``crop_json``.
    """
    log, slices_dir = log or _log, Path(slices_dir)
    stack = _stack_of(slices, plan)
    checks, shifts = _plan_checks(stack, plan, warp_docs, params, {"drift": str(drift_png), "residual": str(residual_png)})
    doc = _crop_document(stack, plan, shifts)
    doc["qc"] = qc_gate(checks, specimen=specimen or slices_dir.parent.name, strict=qc_strict, log=log,
                        evidence=(Path(qc_failed_dir), [drift_png, residual_png, transforms_tsv])
                        if qc_failed_dir else None)
    if slab_dirs is not None:
        link_slices(slab_dirs, [stack.names[i] for i in stack.active], slices_dir)
    write_json(crop_json, doc)
    if qc_failed_dir:
        clear_failure_evidence(qc_failed_dir)
    if slab_dirs is None:
        _remove_dropped_images(slices_dir, stack)
    _warn_high_residuals(stack, _plan_parts(plan)[1], params.residual_threshold_px, log)
    log.info("registered %d slices into %s", len(stack.active), slices_dir)
    return doc["qc"]
