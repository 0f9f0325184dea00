"""Registered slices to a calibrated grey volume, and the fossil/matrix threshold.

Pipeline of :func:`build_volume`, one slice at a time (the colour stack is never held)::

    read slice -> grey (one channel or weighted) -> invert (fossil bright)
      -> retouch masks -> optional background flattening (masks re-applied)
      -> dissection ROI -> xy average-down -> fill dropped slices -> dissection slice range
      -> z average-down -> round -> TIFF (Fiji) + NRRD (3D Slicer) + JSON

Units: pixel size and slice spacing in µm; the voxel size of the output is
``(slice_spacing_um * z_factor, pixel_size_um * xy_factor, pixel_size_um * xy_factor)``
(z, y, x) µm. Arrays are ``(z, y, x)``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from skimage import filters

from grindstack.imaging import average_down, flatten_background, resolve_modality, to_grey
from grindstack.imaging import invert as invert_grey
from grindstack.io import (
    InputError,
    atomic_path,
    read_image,
    read_volume_display,
    read_volume_tiff,
    write_json,
    write_volume_nrrd,
    write_volume_tiff,
)
from grindstack.qc import check, clear_failure_evidence, gate
from grindstack.retouch import apply_mask, find_masks, load_mask

_LOG = logging.getLogger("grindstack.volume")


def fill_positions(n_total: int, dropped_positions: Sequence[int]) -> list[tuple[int, int | None, int | None]]:
    """For each stack position, where its data comes from.

    Returns a list of ``(position, kept_index_below, kept_index_above)``: for kept slices
    both are the slice's own index in the kept list; for dropped ones the nearest kept
    neighbours below and above (``None`` at the ends of the stack).
    """
    dropped = set(int(p) for p in dropped_positions)
    kept = [p for p in range(n_total) if p not in dropped]
    index = {p: i for i, p in enumerate(kept)}
    out = []
    below = None
    for p in range(n_total):
        if p in index:
            below = index[p]
            out.append((p, below, below))
        else:
            above = next((index[q] for q in range(p + 1, n_total) if q in index), None)
            out.append((p, below, above))
    return out


# ----------------------------------------------------------------------------- dissection


def _check_dissection(dissection: dict, n_total: int, hw: tuple[int, int]) -> dict:
    name = dissection.get("name", "?")
    h, w = hw
    out = {"name": name, "mask_dir": dissection.get("mask_dir"), "slices": None, "roi": None,
           "roi_mode": dissection.get("roi_mode") or "keep"}
    if out["roi_mode"] not in ("keep", "remove"):
        raise InputError(f"dissection {name!r}: roi_mode must be 'keep' or 'remove', not {out['roi_mode']!r}")
    sl = dissection.get("slices")
    if sl is not None:
        try:
            first, last = (int(v) for v in sl)
        except (TypeError, ValueError):
            raise InputError(f"dissection {name!r}: slices must be [first, last], not {sl!r}") from None
        if not (0 <= first <= last < n_total):
            raise InputError(
                f"dissection {name!r}: slices [{first}, {last}] lie outside the stack, which has "
                f"{n_total} slices (positions 0..{n_total - 1}, first <= last)"
            )
        out["slices"] = [first, last]
    roi = dissection.get("roi")
    if roi is not None:
        try:
            x0, y0, x1, y1 = (int(v) for v in roi)
        except (TypeError, ValueError):
            raise InputError(f"dissection {name!r}: roi must be [x0, y0, x1, y1], not {roi!r}") from None
        if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
            raise InputError(
                f"dissection {name!r}: roi [x0, y0, x1, y1] = [{x0}, {y0}, {x1}, {y1}] lies (partly) outside "
                f"the registered slices, which are {w}x{h} px (x in 0..{w}, y in 0..{h}, x1/y1 exclusive, "
                "x0 < x1, y0 < y1)"
            )
        out["roi"] = [x0, y0, x1, y1]
    return out


# ----------------------------------------------------------------------------- pipeline


def build_volume(
    slice_paths: list[Path],
    out_tif: Path,
    out_nrrd: Path,
    out_json: Path,
    *,
    pixel_size_um: float,
    slice_spacing_um: float,
    channel="red",
    invert: bool | str = True,
    xy_factor: int = 1,
    z_factor: int = 1,
    flatten_sigma_px: float | str = 0,
    dropped_positions: Sequence[int] = (),
    masks: dict[str, Path] | None = None,
    dissection: dict | None = None,
    fossil_level: int | None = None,
    log: logging.Logger | None = None,
) -> None:
    """Build the calibrated grey volume of a specimen (or of one of its dissections).

    Parameters
    ----------
    slice_paths : list of Path
        Registered, cropped slices (all one size and dtype) in stack order; the slices
        that registration kept.
    out_tif, out_nrrd, out_json : Path
        Outputs: ImageJ TIFF (Fiji opens it calibrated in µm), NRRD (3D Slicer, mm) and a
        JSON summary.
    pixel_size_um, slice_spacing_um : float
        Input pixel size and grinding step, µm.
    channel : str or list of 3 floats
        See :func:`to_grey`.
    invert : bool or "auto"
        Invert the grey (dark calcite fossil becomes bright); ``auto``: for colour photographs
        yes, for grey stacks (CT, tomography: bright is dense) no (:func:`resolve_modality`).
    xy_factor, z_factor : int
        Integral average-down factors (partial edge blocks dropped).
    flatten_sigma_px : float or "auto"
        Background flattening sigma (px of the registered slices), 0 = off; ``auto``:
        ``AUTO_FLATTEN_PX`` for colour photographs, off for grey stacks.
    dropped_positions : sequence of int
        0-based positions, in the full stack, of slices registration dropped. The full
        stack has ``len(slice_paths) + len(dropped_positions)`` positions; each dropped one
        is filled with the mean of its nearest kept neighbours so the z spacing stays true.
    masks : dict, optional
        ``{slice name: mask path}`` from :func:`grindstack.retouch.find_masks`.
    dissection : dict, optional
        ``{"name", "mask_dir", "slices": [first, last] or None, "roi": [x0, y0, x1, y1] or
        None, "roi_mode": "keep"|"remove"}``, optionally ``"masks"`` (``{slice name: path}``
        already found by :func:`grindstack.retouch.find_masks`; else they are found in
        ``mask_dir``). Its masks are applied on top of ``masks``;
        voxels outside the slice range and outside (keep) / inside (remove) the ROI become
        background. The volume keeps the whole specimen's shape and spacing.
    fossil_level : int, optional
        Grey level of brightened mask pixels (default the dtype maximum).
    log : logging.Logger, optional
    """
    log = log or _LOG
    slice_paths = [Path(p) for p in slice_paths]
    if not slice_paths:
        raise InputError("build_volume: no registered slices")
    xy_factor, z_factor = int(xy_factor), int(z_factor)
    if xy_factor < 1 or z_factor < 1:
        raise InputError(f"volume.xy_factor/z_factor must be integers >= 1, got {xy_factor}, {z_factor}")
    dropped = sorted(set(int(p) for p in dropped_positions))
    n_total = len(slice_paths) + len(dropped)
    if dropped and (dropped[0] < 0 or dropped[-1] >= n_total):
        raise InputError(f"dropped slice positions {dropped} lie outside the stack of {n_total} positions")
    if n_total < z_factor:
        raise InputError(f"volume.z_factor {z_factor} is larger than the stack ({n_total} slices)")

    first = read_image(slice_paths[0])
    hw = first.shape[:2]
    dtype = first.dtype
    middle = read_image(slice_paths[len(slice_paths) // 2]) if len(slice_paths) > 2 else first
    invert, flatten_sigma_px, modality = resolve_modality([first, middle], invert, flatten_sigma_px)
    del middle
    log.info("volume of %s: %s", "a grey (tomographic) stack" if modality == "grey" else "colour photographs",
             f"invert {invert}, background flattening sigma {flatten_sigma_px:g} px")
    names = [p.stem for p in slice_paths]
    masks = dict(masks or {})
    diss = None
    diss_masks: dict[str, Path] = {}
    if dissection:
        diss = _check_dissection(dissection, n_total, hw)
        if dissection.get("masks") is not None:
            diss_masks = dict(dissection["masks"])
        elif diss["mask_dir"]:
            diss_masks = find_masks(Path(diss["mask_dir"]), names, hw, log=log)
    for source in (masks, diss_masks):
        for name in sorted(set(source) - set(names)):
            # find_masks accepts the names of dropped slices too: nothing to apply them to
            log.warning("retouch mask %s: slice %r is not in the volume (dropped by registration?); ignored",
                        source[name], name)
            del source[name]
    info = np.iinfo(dtype)
    fossil = info.max if fossil_level is None else int(fossil_level)
    counts = {"erase": 0, "brighten": 0}

    def process(i: int) -> np.ndarray:
        p = slice_paths[i]
        img = first if i == 0 else read_image(p)
        if img.shape[:2] != hw or img.dtype != dtype:
            raise InputError(
                f"{p}: is {img.shape[1]}x{img.shape[0]} {img.dtype} but {slice_paths[0].name} is "
                f"{hw[1]}x{hw[0]} {dtype}; all registered slices must have one size and bit depth"
            )
        grey = to_grey(img, channel)
        if invert:
            grey = invert_grey(grey)
        layers = []
        for source in (masks, diss_masks):
            if p.stem in source:
                erase, brighten, unknown = load_mask(source[p.stem], hw)
                layers.append((erase, brighten))
                counts["erase"] += int(erase.sum())
                counts["brighten"] += int(brighten.sum())
                log.info("mask %s: erase %d px, brighten %d px, other colours %d px (ignored)",
                         source[p.stem], erase.sum(), brighten.sum(), unknown)
        for erase, brighten in layers:
            grey = apply_mask(grey, erase, brighten, background=0, fossil_level=fossil)
        if flatten_sigma_px and flatten_sigma_px > 0:
            grey = flatten_background(grey, flatten_sigma_px)
            for erase, brighten in layers:  # masked pixels end exactly at their level
                grey = apply_mask(grey, erase, brighten, background=0, fossil_level=fossil)
        if diss is not None and diss["roi"] is not None:
            x0, y0, x1, y1 = diss["roi"]
            if diss["roi_mode"] == "keep":
                kept = np.zeros_like(grey)
                kept[y0:y1, x0:x1] = grey[y0:y1, x0:x1]
                grey = kept
            else:
                grey = grey.copy()
                grey[y0:y1, x0:x1] = 0
        return average_down(grey, xy_factor).astype(np.float32)

    def positions() -> Iterator[tuple[int, np.ndarray]]:
        cache: dict[int, np.ndarray] = {}
        for pos, lo, hi in fill_positions(n_total, dropped):
            for k in list(cache):
                if k not in (lo, hi):
                    del cache[k]
            for k in (lo, hi):
                if k is not None and k not in cache:
                    cache[k] = process(k)
            parts = [cache[k] for k in {lo, hi} if k is not None]
            yield pos, parts[0] if len(parts) == 1 else (parts[0] + parts[1]) / 2

    out_slices = []
    acc = None
    count = 0
    rng = diss["slices"] if diss is not None else None
    for pos, data in positions():
        if rng is not None and not (rng[0] <= pos <= rng[1]):
            data = np.zeros_like(data)
        acc = data.astype(np.float64) if acc is None else acc + data
        count += 1
        if count == z_factor:
            out_slices.append(np.clip(np.rint(acc / z_factor), info.min, info.max).astype(dtype))
            acc, count = None, 0
    if count:
        log.info("volume: the last %d stack position(s) do not fill a z block of %d and are dropped",
                 count, z_factor)
    vol = np.stack(out_slices)
    spacing = (float(slice_spacing_um) * z_factor, float(pixel_size_um) * xy_factor,
               float(pixel_size_um) * xy_factor)
    write_volume_tiff(out_tif, vol, spacing)
    write_volume_nrrd(out_nrrd, vol, spacing)
    n_masks = len(masks) + len(diss_masks)
    summary = {
        "shape_zyx": [int(v) for v in vol.shape],
        "spacing_um_zyx": list(spacing),
        "dtype": str(vol.dtype),
        "grey_range": [int(vol.min()), int(vol.max())],
        "channel": channel if isinstance(channel, str) else [float(v) for v in channel],
        "invert": bool(invert),
        "modality": modality,
        "xy_factor": xy_factor,
        "z_factor": z_factor,
        "flatten_sigma_px": float(flatten_sigma_px or 0),
        "n_slices_in": len(slice_paths),
        "dropped_positions": dropped,
        "n_masks": n_masks,
        "masked_pixels": counts,
        "dissection": None if diss is None else {
            "name": diss["name"],
            "mask_dir": str(diss["mask_dir"]) if diss["mask_dir"] else None,
            "n_masks": len(diss_masks),
            "slices": diss["slices"],
            "roi": diss["roi"],
            "roi_mode": diss["roi_mode"],
        },
    }
    write_json(out_json, summary)
    log.info("volume %s: shape %s, voxel %.3g x %.3g x %.3g um (z, y, x), %d masks, %d dropped slices filled",
             out_tif, vol.shape, *spacing, n_masks, len(dropped))


# ----------------------------------------------------------------------------- threshold


def auto_threshold(values: np.ndarray, method: str = "yen") -> float:
    """Automatic fossil/matrix threshold of grey values (``yen`` | ``otsu`` | ``li`` |
    ``triangle``), computed by scikit-image. Foreground (fossil) is ``value > threshold``.

    Yen's maximum-entropy threshold is the default: a fossil is usually a small fraction
    of the block, and Otsu then tends to split the matrix's own light and dark patches
    (measured on the simulator: Dice with the true fossil 0.72-0.86 for Yen, 0.11-0.67
    for Otsu)."""
    funcs = {
        "yen": filters.threshold_yen,
        "otsu": filters.threshold_otsu,
        "li": filters.threshold_li,
        "triangle": filters.threshold_triangle,
    }
    if method not in funcs:
        raise InputError(f"threshold.method {method!r} is not one of {', '.join(funcs)}")
    v = np.asarray(values).ravel()
    if v.min() == v.max():
        return float(v.min())
    kwargs = {"nbins": 256} if method in ("yen", "otsu", "triangle") and v.dtype == np.uint8 else {}
    return float(funcs[method](v, **kwargs))


FRACTION_ABOVE_MAX = 0.50  # above this share of voxels: an error unless the histogram shows a fossil mode
FRACTION_ABOVE_ALWAYS = 0.85  # ... and above this always an error (the surface would be the block)
FRACTION_ABOVE_MIN = 1e-5  # below this share (0.001 %) an error: nothing would be meshed
MODE_EXCESS = 3.0  # a fossil mode: at least this many times the voxels the main mode's own tail explains


def fossil_mode_excess(values: np.ndarray, threshold: float, bins: int = 256) -> float:
    """How clearly the histogram has a mode of its own on the far side of ``threshold``.

    The main mode is the histogram's highest peak. Its flank between the peak and the
    threshold is fitted (log counts, a parabola: exact for a Gaussian mode, a straight line
    when the flank is not concave) and extrapolated past the threshold; the voxels found
    there (in bins holding at least 20 voxels and 0.01 % of them) are divided by the number
    that extrapolation predicts, and the largest ratio is returned. A unimodal histogram
    split in its tail gives about 1; a fossil (or matrix) mode of its own gives much more.
    """
    v = np.asarray(values, np.float64).ravel()
    lo, hi = float(v.min()), float(v.max())
    if hi <= lo:
        return 1.0
    counts, edges = np.histogram(v, bins=bins, range=(lo, hi))
    centres = 0.5 * (edges[:-1] + edges[1:])
    k = int(np.argmax(counts))
    up = centres[k] <= threshold  # the far side lies above the threshold
    flank = (centres >= centres[k]) & (centres <= threshold) if up else (centres <= centres[k]) & (centres > threshold)
    far = centres > threshold if up else centres <= threshold
    sel = flank & (counts > 0)
    at_t = counts[min(bins - 1, int(np.searchsorted(edges, threshold, side="right")) - 1)]
    if sel.sum() < 4 or at_t > 0.5 * counts[k]:
        return 1.0  # the threshold cuts through the main mode itself
    x, y, w = centres[sel], np.log(counts[sel]), np.sqrt(counts[sel])
    coef = np.polyfit(x, y, 2, w=w)
    if coef[0] >= 0:  # not concave: a straight line through the outer half of the flank
        xs = np.sort(x)
        outer = (x >= xs[len(xs) // 2]) if up else (x <= xs[(len(xs) - 1) // 2])
        coef = np.r_[0.0, np.polyfit(x[outer], y[outer], 1, w=w[outer])]
    if (up and coef[0] == 0 and coef[1] >= 0) or (not up and coef[0] == 0 and coef[1] <= 0):
        return 1.0  # a flank that does not fall: no separate mode can be told apart
    pred = np.exp(np.clip(np.polyval(coef, centres[far]), None, np.log(counts[k] + 1.0)))
    obs = counts[far].astype(float)
    solid = obs >= max(20.0, 1e-4 * v.size)  # bins with enough voxels to tell a mode from noise
    if not solid.any():
        return 1.0
    return float(np.max(obs[solid] / (pred[solid] + 1.0)))


def threshold_checks(fraction_above: float, excess: float, *, threshold: float, figures: dict[str, str],
                     automatic: bool = True) -> list:
    """The threshold gates (see :mod:`grindstack.qc`): the share of voxels above the
    threshold and whether the histogram shows a fossil mode.

    Parameters
    ----------
    fraction_above : float
        Share (0..1) of the volume's voxels above the threshold.
    excess : float
        :func:`fossil_mode_excess` of the volume at the threshold.
    threshold : float
        The threshold (grey level).
    figures : dict
        ``histogram`` and ``contact_sheet``: the figures to name.
    automatic : bool
        The threshold was chosen automatically (the fossil-mode check is made only then: an
        explicit threshold is the user's choice, e.g. a bone level in a CT).
    """
    look = f"{figures.get('histogram')} and {figures.get('contact_sheet')}"
    fix_high = ("the surface would be most of the block: try another volume channel (sheet column channel, "
                "e.g. green or luminance), invert (sheet column invert: true if the fossil is dark, false for CT), "
                "background flattening (sheet column flatten_sigma_px: larger than the fossil, or 0 = off) or an "
                "explicit threshold (sheet column threshold)")
    pct = 100 * fraction_above
    bimodal = excess >= MODE_EXCESS
    high = fraction_above > FRACTION_ABOVE_ALWAYS or (fraction_above > FRACTION_ABOVE_MAX and not bimodal)
    out = [check("threshold", "fraction_above", round(pct, 4),
                 f"{100 * FRACTION_ABOVE_MIN:g} % .. {100 * FRACTION_ABOVE_MAX:.0f} % of voxels", unit="%",
                 bad=high or fraction_above > FRACTION_ABOVE_MAX or fraction_above < FRACTION_ABOVE_MIN,
                 level="error" if high or fraction_above < FRACTION_ABOVE_MIN else "warning",
                 message=f"{pct:.3g} % of the voxels lie above the threshold {threshold:.4g}"
                 + (" (the histogram shows two modes: a fossil filling most of the block?)"
                    if fraction_above > FRACTION_ABOVE_MAX and not high else ""),
                 fix=fix_high if fraction_above > FRACTION_ABOVE_MAX else
                 "almost nothing would be meshed: lower the threshold (sheet column threshold) or check the "
                 "channel and invert", figure=look)]
    out.append(check("threshold", "fossil_mode", round(float(excess), 2),
                     f">= {MODE_EXCESS:g} x the main mode's tail", unit="x", bad=automatic and not bimodal,
                     level="warning",
                     message=f"the histogram has no separate fossil mode (the voxels beyond the threshold are "
                             f"{excess:.2g} x what the main mode's own tail explains)",
                     fix="the threshold may cut matrix noise: check the contact sheet; try another channel, "
                         "invert or flattening, or give the threshold explicitly", figure=look))
    return out


def _sample_voxels(vol: np.ndarray, max_voxels: int = 2_000_000) -> np.ndarray:
    flat = vol.reshape(-1)
    if flat.size <= max_voxels:
        return flat
    step = int(np.ceil(flat.size / max_voxels))
    return flat[::step]


def choose_threshold(
    volume_tif: Path,
    out_json: Path,
    histogram_png: Path,
    contact_png: Path,
    *,
    value="auto",
    method: str = "yen",
    contact_sheet_slices: int = 12,
    qc_strict: bool = True,
    qc_failed_dir: Path | None = None,
    specimen: str = "",
    log: logging.Logger | None = None,
) -> float:
    """Choose the grey level separating fossil (above) from matrix, and show it.

    Parameters
    ----------
    volume_tif : Path
        The volume of :func:`build_volume`.
    out_json : Path
        ``{"threshold", "method", "grey_range", "fraction_above"}``.
    histogram_png : Path
        Grey histogram (log counts) with the threshold marked.
    contact_png : Path
        ``contact_sheet_slices`` evenly spaced slices, the above-threshold region tinted
        and outlined, each labelled with its slice number (z index of the volume).
    value : "auto" or number
        An explicit grey level (must lie in the volume's grey range) or ``auto``.
    method : str
        ``yen`` | ``otsu`` | ``li`` | ``triangle`` for ``auto`` (on up to 2 million sampled voxels).
    qc_strict, qc_failed_dir, specimen :
        The gates (:func:`threshold_checks`, stored under ``"qc"`` in ``out_json``): with
        ``qc_strict`` an error stops here after copying the figures to ``qc_failed_dir``.

    Returns
    -------
    float
        The threshold (grey level; fossil is ``grey > threshold``).
    """
    log = log or _LOG
    vol, spacing = read_volume_tiff(Path(volume_tif))
    window, units = read_volume_display(Path(volume_tif))  # tomographic volumes only (None for photographs)
    lo, hi = (int(vol.min()), int(vol.max())) if vol.dtype.kind in "ui" else (float(vol.min()), float(vol.max()))
    sample = _sample_voxels(vol)
    if value is None or (isinstance(value, str) and value.lower() == "auto"):
        t = auto_threshold(sample, method)
        used = method
    else:
        try:
            t = float(value)
        except (TypeError, ValueError):
            raise InputError(f"threshold.value {value!r}: give 'auto' or a grey level") from None
        if not (lo <= t <= hi):
            raise InputError(
                f"threshold.value {value} lies outside the grey range [{lo}, {hi}] of {volume_tif}; "
                f"choose a level between {lo} and {hi} (see the histogram) or 'auto'"
            )
        used = "value"
    frac = float(np.mean(vol > t))
    excess = fossil_mode_excess(sample, t)
    in_units = f" {units}" if units else ""
    plot_histogram(vol, t, histogram_png, title=f"{Path(volume_tif).name}: threshold {t:.4g}{in_units} ({used})",
                   units=units)
    plot_contact_sheet(vol, t, contact_png, n_slices=contact_sheet_slices, spacing_um_zyx=spacing, window=window,
                       units=units)
    log.info("threshold %s: %.4g%s (%s), grey range [%s, %s], %.2f %% of voxels above, fossil mode %.3g x the "
             "main mode's tail", volume_tif, t, in_units, used, lo, hi, 100 * frac, excess)
    checks = threshold_checks(frac, excess, threshold=t, automatic=used != "value",
                              figures={"histogram": str(histogram_png), "contact_sheet": str(contact_png)})
    qc = gate(checks, specimen=specimen or Path(out_json).parent.parent.name, strict=qc_strict, log=log,
              evidence=(Path(qc_failed_dir), [histogram_png, contact_png]) if qc_failed_dir else None)
    doc = {"threshold": t, "method": used, "grey_range": [lo, hi], "fraction_above": frac,
           "fossil_mode_excess": excess, "qc": qc}
    if units:
        doc.update(units=units, window=list(window) if window else None)
    write_json(out_json, doc)
    if qc_failed_dir:
        clear_failure_evidence(qc_failed_dir)
    return t


def _histogram_bins(v: np.ndarray, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Counts, edges and x range: whole grey levels from 0 for unsigned volumes (photographs),
    512 bins over the data's range for signed and float ones (HU, reconstructions)."""
    if dtype.kind == "u":
        hi = 255 if dtype == np.uint8 else max(int(v.max()), 1)
        width = 1 if dtype == np.uint8 else max(1, int(np.ceil((hi + 1) / 512)))  # whole grey levels per bin
        bins = int(np.ceil((hi + 1) / width))
        counts, edges = np.histogram(v, bins=bins, range=(0, bins * width))
        return counts, edges, 0.0, float(hi + 1)
    lo, hi = float(v.min()), float(v.max())
    hi = hi if hi > lo else lo + 1
    counts, edges = np.histogram(v, bins=512, range=(lo, hi))
    pad = 0.02 * (hi - lo)  # the end bins stay visible
    return counts, edges, lo - pad, hi + pad


def plot_histogram(vol: np.ndarray, threshold: float, out_png: Path, *, title: str = "",
                   units: str | None = None) -> None:
    """Histogram of the grey values (log counts) with the threshold as a vertical line.

    Parameters
    ----------
    vol : ndarray
        The volume (any real type; signed and float values are binned over their range).
    threshold : float
        The threshold, in the volume's units.
    out_png : Path
        The figure.
    title : str
        Figure title.
    units : str, optional
        The values' units (``HU``); the x axis says them.
    """
    matplotlib.use("Agg")

    v = _sample_voxels(vol, 20_000_000)
    counts, edges, x0, x1 = _histogram_bins(v, vol.dtype)
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    ax.stairs(np.maximum(counts, 0.8), edges, fill=True, color="0.45", baseline=0.8)
    ax.set_yscale("log")
    ax.axvline(threshold, color="tab:red", lw=1.5, label=f"threshold {threshold:.4g}" + (f" {units}" if units else ""))
    ax.set_xlabel(f"value ({units})" if units else "grey level")
    ax.set_ylabel("voxels" + (" (sampled)" if v.size < vol.size else ""))
    ax.set_xlim(x0, x1)
    ax.legend(loc="upper right")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(Path(out_png)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def plot_contact_sheet(
    vol: np.ndarray,
    threshold: float,
    out_png: Path,
    *,
    n_slices: int = 12,
    spacing_um_zyx: tuple[float, float, float] | None = None,
    colour=(0.1, 0.9, 1.0),
    outline=(1.0, 0.85, 0.0),
    window: tuple[float, float] | None = None,
    units: str | None = None,
) -> None:
    """Contact sheet: ``n_slices`` evenly spaced slices (grey), the region above
    ``threshold`` tinted (translucent cyan) and outlined (yellow), labelled ``slice k``
    (z index of the volume) and its depth in mm.

    Parameters
    ----------
    vol : ndarray (z, y, x)
        The volume.
    threshold : float
        In the volume's units.
    out_png : Path
        The figure.
    n_slices : int
        Slices shown.
    spacing_um_zyx : tuple of 3 float, optional
        Voxel size in µm (labels the depth in mm).
    colour, outline : RGB
        Tint and outline colours.
    window : (low, high), optional
        Display range in the volume's units (tomography: the header's or the sheet's window);
        default 0 to the maximum.
    units : str, optional
        The values' units, named in the title.
    """
    matplotlib.use("Agg")

    nz = vol.shape[0]
    n = max(1, min(int(n_slices), nz))
    zs = np.unique(np.linspace(0, nz - 1, n).round().astype(int))
    cols = int(np.ceil(np.sqrt(len(zs) * 1.3)))
    rows = int(np.ceil(len(zs) / cols))
    h, w = vol.shape[1:]
    panel_w = 2.6
    panel_h = panel_w * h / w + 0.3
    fig, axes = plt.subplots(rows, cols, figsize=(cols * panel_w, rows * panel_h), dpi=100, squeeze=False)
    vmin, vmax = (0, 255 if vol.dtype == np.uint8 else max(int(vol.max()), 1)) if window is None else window
    for ax in axes.ravel():
        ax.axis("off")
    for ax, z in zip(axes.ravel(), zs, strict=False):
        sl = vol[z]
        above = sl > threshold
        ax.imshow(sl, cmap="gray", vmin=vmin, vmax=vmax, interpolation="nearest")
        overlay = np.zeros((h, w, 4), np.float32)
        overlay[above] = (*colour, 0.35)
        ax.imshow(overlay, interpolation="nearest")
        if above.any() and not above.all():
            ax.contour(above.astype(np.float32), levels=[0.5], colors=[outline], linewidths=0.8)
        label = f"slice {z}"
        if spacing_um_zyx is not None:
            label += f"  (z = {z * spacing_um_zyx[0] / 1000:.2f} mm)"
        ax.set_title(label, fontsize=8)
    shown = "" if window is None else f"; window {window[0]:g} .. {window[1]:g}"
    fig.suptitle(f"above threshold {threshold:.4g}{' ' + units if units else ''}: cyan, outlined yellow{shown}",
                 fontsize=9)
    fig.tight_layout()
    with atomic_path(Path(out_png)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
