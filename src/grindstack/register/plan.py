"""Phase 3, the plan (:func:`register_plan`; it reads no photo): every kept slice's transform
from the slabs' fit documents (fallbacks chained nearest the datum first, intensity runs
chained with keyframe drift correction), the manual corrections, the crop, and the
transforms table and plots."""

from __future__ import annotations

import functools
import logging
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from grindstack.geometry import Rigid
from grindstack.io import InputError, SliceFile, write_transforms_tsv
from grindstack.params import Correction, RegisterParams
from grindstack.register.checks import CROP_SHARE_ERROR
from grindstack.register.crop import (
    _parse_crop,
    auto_crop,
    auto_crop_region,
    check_crop,
    footprint_in_datum,
    shrink_crop_to_photos,
)
from grindstack.register.fiducial import FiducialFit
from grindstack.register.helpers import COARSE_FACTOR, _blas_single_threaded
from grindstack.register.intensity import keyframes, runs_from_datum
from grindstack.register.reports import (
    _crop_blame_text,
    _keep_registration_evidence,
    _transform_rows,
    draw_plan_plots,
)
from grindstack.register.stack import (
    _Found,
    _jsonable,
    _rigid_of,
    _rigid_row,
    _Stack,
    _stack_of,
    fiducial_fit_from_document,
    load_fit,
)

_log = logging.getLogger("grindstack.register")  # the whole stage logs as one


def _displacement_px(a: Rigid, b: Rigid, shape) -> float:
    """How far apart (px) two transforms put the photo's corners, at most."""
    h, w = shape[:2]
    pts = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    return float(np.max(np.linalg.norm(a.apply(pts) - b.apply(pts), axis=1)))


def _scaled(r: Rigid, alpha: float) -> Rigid:
    """The fraction ``alpha`` of a transform (angle and shift scaled, same centre)."""
    return Rigid(r.angle_deg * alpha, r.dx_px * alpha, r.dy_px * alpha, r.centre)


def spread_drift_correction(chain: list[Rigid], keyframe: Rigid) -> list[Rigid]:
    """Correct the chained transforms since the last keyframe (``chain``, the keyframe's
    own last) by the drift their end shows against the keyframe's direct registration: the
    error ``E = keyframe o chain[-1]^-1`` is applied in equal fractions, ``k / n`` of it to
    the ``k``-th of ``n`` (so the last becomes the keyframe's transform)."""
    e = keyframe.compose(chain[-1].inverse())
    return [_scaled(e, k / len(chain)).compose(g) for k, g in enumerate(chain, start=1)]


def _chain_run(stack: _Stack, run: list[int], pair: dict, direct: dict, found: _Found, log: logging.Logger) -> None:
    """Chain the neighbour registrations along ``run`` (away from the datum); at each
    keyframe whose direct registration is trusted (ncc >= 0.5, within 2 px of the chain),
    spread the drift since the last keyframe (:func:`spread_drift_correction`)."""
    since = []
    for i in run:
        j, t, _ = pair[i]
        found.auto[i] = found.auto[j].compose(t)
        found.method[i] = "intensity"
        found.searched.append((i, j, t))
        since.append(i)
        if i not in direct:
            continue
        d, dncc = direct[i]
        disc = _displacement_px(d, found.auto[i], stack.shape)
        chain_ncc = float(np.median([pair[m_i][2] for m_i in since]))
        if dncc >= 0.5 and disc <= 2.0:
            corrected = spread_drift_correction([found.auto[m_i] for m_i in since], d)
            found.auto.update(zip(since, corrected, strict=True))
            found.searched.append((i, stack.datum, d))
            log.info("keyframe %s: chained drift %.2f px corrected against the datum", stack.names[i], disc)
        else:
            log.info("keyframe %s: direct registration to the datum not trusted "
                     "(ncc %.3f vs %.3f between neighbours, discrepancy %.1f px); chain kept",
                     stack.names[i], dncc, chain_ncc, disc)
        since = []


def apply_corrections(auto: dict[int, Rigid], corrections: dict[str, Correction], names: list[str],
                      active: list[int], centre: tuple[float, float]) -> tuple[dict[int, Rigid], set[int]]:
    """Compose each slice's manual correction after its automatic transform.

    Parameters
    ----------
    auto : dict of int to Rigid
        Slice index -> automatic transform ``G_i`` (photo -> datum).
    corrections : dict of str to Correction
        Slice name -> manual correction (:func:`read_corrections`).
    names : list of str
        The slice names, by index.
    active : list of int
        The slices kept (not dropped), in order.
    centre : (float, float)
        The image centre (px) the corrections turn about.

    Returns
    -------
    (final, manual)
        Slice index -> final transform ``C_i o G_i``, and the slices with a non-zero correction.
    """
    final: dict[int, Rigid] = {}
    manual = set()
    for i in active:
        c = corrections.get(names[i])
        g = auto[i]
        if c is not None and (c.dx_px or c.dy_px or c.angle_deg):
            g = Rigid(c.angle_deg, c.dx_px, c.dy_px, centre).compose(g)
            manual.add(i)
        final[i] = g
    return final, manual


def _unpacked_footprint(masks: dict[int, np.ndarray], final: dict[int, Rigid], coarse_shape, i: int) -> np.ndarray:
    """Slice ``i``'s coarse footprint in the datum frame: its block mask (fiducial method)
    or its whole photo, warped by its final transform."""
    m = (np.unpackbits(masks[i], count=coarse_shape[0] * coarse_shape[1]).reshape(coarse_shape).astype(bool)
         if i in masks else np.ones(coarse_shape, bool))
    return footprint_in_datum(m, final[i], COARSE_FACTOR, coarse_shape)


def _automatic_crop(stack: _Stack, found: _Found, final: dict[int, Rigid], margin_px: int,
                    pool: ThreadPoolExecutor, *, blame, keep_evidence, log: logging.Logger):
    """The automatic crop box and, when it keeps less than ``CROP_SHARE_ERROR`` of the
    photo, the slices to blame (text). ``blame(footprints, region)`` names the slices that
    shrink the crop (:func:`_crop_blame_text`); ``keep_evidence(message)`` saves the plots
    when there is no common crop (then an :class:`InputError`)."""
    f, shape = COARSE_FACTOR, stack.shape
    coarse_shape = (shape[0] // f, shape[1] // f)
    task = functools.partial(_unpacked_footprint, found.masks, final, coarse_shape)
    fps = dict(zip(stack.active, pool.map(task, stack.active), strict=True))
    fp = np.logical_and.reduce(list(fps.values()))
    region = auto_crop_region(coarse_shape, f, found.datum_fit, margin_px)
    try:
        box = auto_crop(fp, f, datum_fit=found.datum_fit, margin_px=margin_px)
    except InputError as exc:
        why = blame(fps, region)
        keep_evidence(why or str(exc))
        if not why:
            raise
        raise InputError(why) from None
    crop_blame = ""
    if (box[2] - box[0]) * (box[3] - box[1]) < CROP_SHARE_ERROR * shape[0] * shape[1]:
        crop_blame = blame(fps, region)
        if crop_blame:
            log.warning("%s", crop_blame)
    del fps
    named = {stack.names[i]: final[i] for i in stack.active}
    return shrink_crop_to_photos(box, named, shape), crop_blame


def _choose_crop(stack: _Stack, method: str, params: RegisterParams, found: _Found, final: dict[int, Rigid],
                 manual: set[int], pool: ThreadPoolExecutor, *, blame, keep_evidence, log: logging.Logger):
    """The crop box (datum px), its source (``auto`` or ``explicit``) and the slices blamed
    for a small automatic crop (text): the whole frame when nothing moved (method none, no
    corrections: an already aligned CT loses no border), else ``register.crop`` checked
    against every photo, or the automatic crop (:func:`_automatic_crop`)."""
    shape = stack.shape
    box = _parse_crop(params.crop, shape)
    crop_blame = ""
    if box is None and method == "none" and not manual:
        box, source = (0, 0, shape[1], shape[0]), "auto"
    elif box is None:
        box, crop_blame = _automatic_crop(stack, found, final, params.crop_margin_px, pool, blame=blame,
                                          keep_evidence=keep_evidence, log=log)
        source = "auto"
    else:
        check_crop(box, {stack.names[i]: final[i] for i in stack.active}, shape)
        source = "explicit"
    box = tuple(int(v) for v in box)
    x0, y0, x1, y1 = box
    log.info("crop %s: [%d, %d, %d, %d) = %d x %d px", source, x0, y0, x1, y1, x1 - x0, y1 - y0)
    return box, source, crop_blame


def _check_fit_coverage(stack: _Stack, method: str, docs: list[dict], params: RegisterParams) -> None:
    """An :class:`InputError` unless the fit documents hold, once each, every slice pass 1
    fits by ``method`` (and every keyframe): a missing or stale slab document."""
    want = stack.active if method == "fiducial" else [i for i in stack.active if i != stack.datum]
    keys = keyframes(stack.active, stack.datum) if method == "intensity" and params.intensity_reference == "neighbour" else []
    got = [i for d in docs for i in d["index"].tolist()]
    got_keys = [i for d in docs for i in d.get("key_index", np.zeros(0, np.int64)).tolist()]
    methods = {str(d["method"]) for d in docs}
    if sorted(got) != want or sorted(got_keys) != keys or methods - {method}:
        missing = sorted(set(want) - set(got)) or sorted(set(keys) - set(got_keys))
        raise InputError(f"the registration's fit documents (methods {sorted(methods)}) do not hold pass 1 of "
                         f"the {len(want)} slices to fit by {method} ({len(got)} fitted; missing "
                         f"{[stack.names[i] for i in missing[:5]]}): rerun register_fit for every slab")


def _fall_back_to_intensity(stack: _Stack, found: _Found, failed: dict[int, str], relative: dict[int, tuple],
                            params: RegisterParams, log: logging.Logger) -> None:
    """Register the slices whose edges were not found (``failed``: index -> why) by
    intensity against their neighbour towards the datum (``relative``: index -> (neighbour,
    transform)), nearest the datum first (an :class:`InputError` with ``register.fallback: none``)."""
    for i in sorted(failed, key=lambda k: abs(k - stack.datum)):
        if params.fallback == "none":
            raise InputError(
                f"{stack.slices[i].path}: fiducial edges not found ({failed[i]}); set register.fallback: "
                f"intensity, or drop the slice in the corrections file"
            )
        j, t = relative[i]
        if j < 0:
            raise InputError(f"slice {stack.names[i]}: its fit document has no intensity fallback (made with "
                             "register.fallback: none); rerun register_fit")
        found.auto[i] = found.auto[j].compose(t)
        found.method[i] = "intensity-fallback"
        found.searched.append((i, j, t))
        log.warning("slice %s: fiducial edges not found (%s); registered by intensity against "
                    "slice %s instead (method intensity-fallback)", stack.names[i], failed[i], stack.names[j])


def _fiducial_found(stack: _Stack, datum_fit: FiducialFit, docs: list[dict], params: RegisterParams,
                    log: logging.Logger) -> _Found:
    """Pass 1 of the fiducial method from the slabs' fit documents, with the fallback
    slices chained towards the datum (:func:`_fall_back_to_intensity`)."""
    found = _Found({}, {}, datum_fit=datum_fit)
    failed, relative = {}, {}
    for d in docs:
        for k, i in enumerate(d["index"].tolist()):
            found.masks[i] = d["mask"][k]
            if d["ok"][k]:
                found.auto[i] = _rigid_of(d["transform"][k])
                found.residual[i] = float(d["residual"][k])
                found.method[i] = "fiducial"
            else:
                failed[i] = str(d["error"][k])
                relative[i] = (int(d["towards"][k]), _rigid_of(d["relative"][k]))
    _fall_back_to_intensity(stack, found, failed, relative, params, log)
    return found


def _intensity_found(stack: _Stack, docs: list[dict], params: RegisterParams, log: logging.Logger) -> _Found:
    """Pass 1 of the intensity method from the slabs' fit documents: each slice to the
    datum, or chained through its neighbours towards the datum with keyframes correcting
    the drift (:func:`_chain_run`)."""
    pair, direct = {}, {}
    for d in docs:
        for k, i in enumerate(d["index"].tolist()):
            pair[i] = (int(d["reference"][k]), _rigid_of(d["pair"][k]), float(d["ncc"][k]))
        for k, i in enumerate(d["key_index"].tolist()):
            direct[i] = (_rigid_of(d["direct"][k]), float(d["direct_ncc"][k]))
    found = _Found({stack.datum: Rigid.identity(stack.centre)}, {stack.datum: "intensity"})
    if params.intensity_reference == "datum":
        for i in stack.active:
            if i != stack.datum:
                found.auto[i], found.method[i] = pair[i][1], "intensity"
                found.searched.append((i, pair[i][0], pair[i][1]))
        return found
    for _, run in runs_from_datum(stack.active, stack.datum):
        _chain_run(stack, run, pair, direct, found, log)
    return found


def _found_from_fits(stack: _Stack, method: str, datum_fit: FiducialFit | None, fit_docs, params: RegisterParams,
                     log: logging.Logger) -> _Found:
    """Pass 1's result (every kept slice's automatic transform) from the fit documents
    (dicts, or paths read with :func:`load_fit`)."""
    if method == "none":
        return _Found({i: Rigid.identity(stack.centre) for i in stack.active}, {i: "none" for i in stack.active})
    docs = [load_fit(d) if isinstance(d, str | Path) else d for d in fit_docs]
    _check_fit_coverage(stack, method, docs, params)
    if method == "fiducial":
        return _fiducial_found(stack, datum_fit, docs, params, log)
    return _intensity_found(stack, docs, params, log)


def _correct_and_crop(stack: _Stack, method: str, params: RegisterParams, found: _Found, pool: ThreadPoolExecutor,
                      reports: tuple, specimen: str, log: logging.Logger):
    """The corrections (:func:`apply_corrections`) and the crop (:func:`_choose_crop`; on a
    failure the plots go to ``qc_failed_dir``): ``final, manual, (box, source, crop_blame)``.
    ``reports`` = ``(drift_png, residual_png, qc_failed_dir)``."""
    final, manual = apply_corrections(found.auto, stack.corrections, stack.names, stack.active, stack.centre)
    manual |= stack.dropped
    drift_png, residual_png, qc_failed_dir = reports
    keep_evidence = functools.partial(
        _keep_registration_evidence, qc_failed_dir, final, stack.names, stack.slices, found.residual,
        found.method, manual, stack.dropped, drift_png, residual_png, params.residual_threshold_px)
    blame = functools.partial(_crop_blame_text, names=stack.names, manual=manual,
                              corrections_tsv=stack.corrections_tsv, specimen=specimen)
    crop = _choose_crop(stack, method, params, found, final, manual, pool, blame=blame,
                        keep_evidence=keep_evidence, log=log)
    return final, manual, crop


def _plan_document(stack: _Stack, datum_doc: dict, found: _Found, final: dict[int, Rigid], manual: set[int],
                   crop: tuple) -> dict:
    """The plan document (JSON-able): what :func:`register_warp` and :func:`register_finish` need."""
    box, source, crop_blame = crop
    f, masks = COARSE_FACTOR, found.masks
    block_px = float(np.unpackbits(masks[stack.datum]).sum()) * f * f if stack.datum in masks else None
    return _jsonable({
        "names": stack.names, "datum": stack.datum, "shape": list(stack.shape), "dropped": sorted(stack.dropped),
        "method": datum_doc["method"], "choice": datum_doc["choice"], "photographic": datum_doc["photographic"],
        "active": stack.active, "final": [_rigid_row(final[i]) for i in stack.active],
        "residual": [found.residual.get(i) for i in stack.active],
        "methods": [found.method[i] for i in stack.active], "manual": sorted(manual),
        "box": list(box), "source": source, "crop_blame": crop_blame, "block_px": block_px,
        "searched": [[i, j, *_rigid_row(t)] for i, j, t in found.searched]})


@_blas_single_threaded
def register_plan(slices: list[SliceFile], datum_doc: dict, fit_docs, *, params: RegisterParams,
                  transforms_tsv: Path, drift_png: Path, residual_png: Path, qc_failed_dir: Path | None = None,
                  specimen: str = "", threads: int = 1, plots: bool = True,
                  log: logging.Logger | None = None) -> dict:
    """Phase 3 of the registration (one job per specimen; it reads no photo): every kept
    slice's transform from the fit documents (fallbacks chained nearest the datum first,
    intensity runs chained with keyframe drift correction), the corrections, the crop, and
    the transforms table and drift and residual plots.

    Parameters
    ----------
    slices : list of SliceFile
        The photos, in stack order (only their names and paths are used).
    datum_doc : dict
        :func:`register_datum`'s document.
    fit_docs : list of dict or Path
        Every slab's :func:`register_fit` document (or its file).
    params : RegisterParams
        The ``register`` section.
    transforms_tsv, drift_png, residual_png : Path
        The transforms table and the two QC plots, written here.
    qc_failed_dir : Path, optional
        Where the plots go when no common crop is found.
    specimen : str
        Names the specimen in the crop's messages.
    threads : int
        Worker threads (the crop's footprints).
    plots : bool
        Draw the two plots here (:func:`draw_plan_plots`); False leaves them to the caller.
    log : logging.Logger, optional

    Returns
    -------
    dict
        The plan document (JSON-able): ``active`` slices, their ``final`` transforms
        ``[angle, dx, dy, cx, cy]``, ``residual`` (None where none), ``methods``, the
        ``manual`` and ``dropped`` slices, the crop ``box``, its ``source`` and
        ``crop_blame``, ``block_px``, the intensity fits used (``searched``: ``[slice,
        reference, angle, dx, dy, cx, cy]``), and the datum document's names, datum, shape,
        method, choice and photographic.
    """
    log = log or _log
    stack = _stack_of(slices, datum_doc)
    method = datum_doc["method"]
    datum_fit = fiducial_fit_from_document(datum_doc["datum_fit"]) if datum_doc["datum_fit"] else None
    found = _found_from_fits(stack, method, datum_fit, fit_docs, params, log)
    with ThreadPoolExecutor(max_workers=max(1, int(threads))) as pool:
        final, manual, crop = _correct_and_crop(stack, method, params, found, pool,
                                                (drift_png, residual_png, qc_failed_dir), specimen, log)
    write_transforms_tsv(transforms_tsv, _transform_rows(stack.names, stack.slices, final, found.residual,
                                                         found.method, manual, stack.dropped))
    plan = _plan_document(stack, datum_doc, found, final, manual, crop)
    if plots:
        draw_plan_plots(slices, plan, drift_png, residual_png, params.residual_threshold_px)
    return plan
