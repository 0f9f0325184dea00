"""The fossil/matrix threshold of a volume (:func:`choose_threshold`), beside the reader of the
volume it is chosen on (:func:`open_threshold_volume`: an OME-Zarr level read a few slices at a
time, or a TIFF).

The grey sample and the histogram in two passes (:func:`volume_stats`,
:func:`histogram_and_above`), the automatic method (:func:`auto_threshold`,
:func:`pick_threshold`), the fossil mode's evidence (:func:`fossil_mode_excess`), the checks
(:func:`threshold_checks`) and the ``threshold.json`` record (:func:`threshold_record`).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
from skimage import filters

from grindstack.io import InputError, read_volume_display, read_volume_tiff, write_json
from grindstack.omezarr import open_volume, volume_display, z_blocks
from grindstack.params import ThresholdParams
from grindstack.qc import check, clear_failure_evidence, gate
from grindstack.volume.figures import _histogram_edges, plot_contact_sheet, plot_histogram_counts

_LOG = logging.getLogger("grindstack.volume")

def auto_threshold(values: np.ndarray, method: str = ThresholdParams.method) -> float:
    """Automatic fossil/matrix threshold of grey values (``yen`` | ``otsu`` | ``li`` |
    ``triangle``), computed by scikit-image. Foreground (fossil) is ``value > threshold``.

    Yen's maximum-entropy threshold is the default: a fossil is usually a small fraction
    of the block, and Otsu then tends to split the matrix's own light and dark patches
    (measured on the simulator: Dice with the true fossil 0.72-0.86 for Yen, 0.11-0.67
    for Otsu).

    Parameters
    ----------
    values : ndarray
        Grey values (any shape; uint8 ones are binned by whole grey levels).
    method : str
        ``yen``, ``otsu``, ``li`` or ``triangle``.

    Returns
    -------
    float
        The threshold (grey level); the value itself for a constant input.
    """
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

    Parameters
    ----------
    values : ndarray
        Grey values (sampled voxels).
    threshold : float
        The threshold (grey level).
    bins : int
        Histogram bins over the values' range.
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




@dataclasses.dataclass
class VolumeStats:
    """What the threshold needs of a volume, from one pass over it a few slices at a time
    (:func:`volume_stats`): its grey range, the voxels the automatic method sees (every
    voxel up to 2 million, else every ``step``-th in memory order, exactly as
    ``vol.reshape(-1)[::step]``), and the range of the histogram's sample (up to 20 million)."""

    size: int
    grey_range: tuple[int, int] | tuple[float, float]
    sample: np.ndarray
    hist_step: int
    hist_range: tuple[float, float]


def _sample_step(size: int, max_voxels: int) -> int:
    return 1 if size <= max_voxels else int(np.ceil(size / max_voxels))


def _strided(block: np.ndarray, offset: int, step: int) -> np.ndarray:
    """The voxels of ``block`` (starting at flat index ``offset``) whose flat index is a multiple of ``step``."""
    return block.reshape(-1)[(-offset) % step::step]


def volume_stats(vol, max_sample: int = 2_000_000, max_hist: int = 20_000_000) -> VolumeStats:
    """:class:`VolumeStats` of a volume read a few slices at a time.

    Parameters
    ----------
    vol : array ``(z, y, x)``
        numpy or Zarr (:func:`grindstack.omezarr.z_blocks`).
    max_sample, max_hist : int
        Voxels sampled for the automatic threshold and for the histogram.
    """
    size = int(np.prod(vol.shape))
    step, hstep = _sample_step(size, max_sample), _sample_step(size, max_hist)
    lo = hi = hlo = hhi = None
    parts, offset = [], 0
    for block in z_blocks(vol):
        h = _strided(block, offset, hstep)
        blo, bhi = block.min(), block.max()
        lo, hi = (blo, bhi) if lo is None else (min(lo, blo), max(hi, bhi))
        if h.size:
            hlo, hhi = (h.min(), h.max()) if hlo is None else (min(hlo, h.min()), max(hhi, h.max()))
        parts.append(_strided(block, offset, step).copy())
        offset += block.size
    rng = (int(lo), int(hi)) if np.dtype(vol.dtype).kind in "ui" else (float(lo), float(hi))
    return VolumeStats(size, rng, np.concatenate(parts), hstep, (hlo, hhi))


def histogram_and_above(vol, threshold: float, stats: VolumeStats) -> tuple[np.ndarray, np.ndarray, float, float,
                                                                             float]:
    """The histogram of the sampled voxels (:func:`plot_histogram`'s bins) and the share of all
    voxels above ``threshold``, from a second pass a few slices at a time.

    Parameters
    ----------
    vol : array ``(z, y, x)``
        numpy or Zarr.
    threshold : float
        The threshold.
    stats : VolumeStats
        Of the first pass.

    Returns
    -------
    (counts, edges, x0, x1, fraction_above)
    """
    edges, x0, x1 = _histogram_edges(stats.hist_range, np.dtype(vol.dtype))
    counts = np.zeros(len(edges) - 1, np.int64)
    above, offset = 0, 0
    for block in z_blocks(vol):
        counts += np.histogram(_strided(block, offset, stats.hist_step), bins=len(edges) - 1,
                               range=(edges[0], edges[-1]))[0]
        above += int(np.count_nonzero(block > threshold))
        offset += block.size
    return counts, edges, x0, x1, above / stats.size


def grey_range(vol: np.ndarray) -> tuple[int, int] | tuple[float, float]:
    """The volume's lowest and highest value (ints for integer volumes, floats otherwise).

    Parameters
    ----------
    vol : ndarray
        The volume (grey levels, or its units: HU for a CT).
    """
    if vol.dtype.kind in "ui":
        return int(vol.min()), int(vol.max())
    return float(vol.min()), float(vol.max())


def pick_threshold(sample: np.ndarray, grey_limits: tuple[float, float], params: ThresholdParams,
                   where: Path | str = "the volume") -> tuple[float, str]:
    """The threshold and how it was chosen: ``params.value`` when given, else ``params.method``.

    Parameters
    ----------
    sample : ndarray
        Voxels the automatic method sees (grey levels).
    grey_limits : (low, high)
        The volume's grey range (:func:`grey_range`); an explicit value must lie in it.
    params : ThresholdParams
        ``value`` (``auto`` or a grey level) and ``method``.
    where : Path or str
        The volume (for the message).

    Returns
    -------
    (float, str)
        The threshold (grey level) and ``value`` or the method's name.

    Raises
    ------
    InputError
        A value that is not a number, or one outside the grey range.
    """
    value = params.value
    if value is None or (isinstance(value, str) and value.lower() == "auto"):
        return auto_threshold(sample, params.method), params.method
    try:
        t = float(value)
    except (TypeError, ValueError):
        raise InputError(f"threshold.value {value!r}: give 'auto' or a grey level") from None
    lo, hi = grey_limits
    if not (lo <= t <= hi):
        raise InputError(
            f"threshold.value {value} lies outside the grey range [{lo}, {hi}] of {where}; "
            f"choose a level between {lo} and {hi} (see the histogram) or 'auto'"
        )
    return t, "value"


def threshold_record(threshold: float, method: str, grey_limits, fraction_above: float, excess: float, qc,
                     units: str | None, window) -> dict:
    """The ``threshold.json`` document.

    Parameters
    ----------
    threshold : float
        Grey level (fossil is ``grey > threshold``).
    method : str
        ``value`` or the automatic method.
    grey_limits : (low, high)
        The volume's grey range.
    fraction_above : float
        Share (0..1) of voxels above the threshold.
    excess : float
        :func:`fossil_mode_excess` at the threshold.
    qc : dict
        The gates' record (:func:`grindstack.qc.gate`).
    units, window :
        The values' units and display window (tomographic volumes only; recorded when
        ``units`` is given).
    """
    doc = {"threshold": threshold, "method": method, "grey_range": list(grey_limits),
           "fraction_above": fraction_above, "fossil_mode_excess": excess, "qc": qc}
    if units:
        doc.update(units=units, window=list(window) if window else None)
    return doc


def open_threshold_volume(path: Path) -> tuple[object, tuple[float, float, float], tuple[float, float] | None,
                                                str | None]:
    """``(volume, spacing_um_zyx, window, units)`` of an OME-Zarr volume (a folder ``*.zarr``:
    level 0, opened lazily) or a volume TIFF (read whole); window and units are those of a
    tomographic volume (None for photographs').

    Parameters
    ----------
    path : Path
        ``<recon>.ome.zarr`` or ``<recon>.tif``.
    """
    path = Path(path)
    if path.suffix == ".zarr" or path.is_dir():
        vol, spacing = open_volume(path, 0)
        window, units = volume_display(path)
        return vol, tuple(spacing), window, units
    vol, spacing = read_volume_tiff(path)
    window, units = read_volume_display(path)  # tomographic volumes only (None for photographs)
    return vol, spacing, window, units


def choose_threshold(
    volume_path: Path,
    out_json: Path,
    histogram_png: Path,
    contact_png: Path,
    params: ThresholdParams | None = None,
    *,
    qc_strict: bool = True,
    qc_failed_dir: Path | None = None,
    specimen: str = "",
    log: logging.Logger | None = None,
) -> float:
    """Choose the grey level separating fossil (above) from matrix, and show it.

    Parameters
    ----------
    volume_path : Path
        The volume of :func:`build_volume`: its ``<recon>.ome.zarr`` (read a few slices at a
        time, level 0) or its TIFF (read whole); see :func:`open_threshold_volume`.
    out_json, histogram_png, contact_png : Path
        :func:`threshold_record`; the grey histogram (log counts) with the threshold marked;
        ``params.contact_sheet_slices`` evenly spaced slices, the above-threshold region
        tinted and outlined (:func:`plot_contact_sheet`).
    params : ThresholdParams, optional
        ``value`` (``auto`` or a grey level in the volume's range), ``method`` (for ``auto``,
        on up to 2 million sampled voxels) and ``contact_sheet_slices``; default the schema's.
    qc_strict, qc_failed_dir, specimen :
        The gates (:func:`threshold_checks`, stored under ``"qc"`` in ``out_json``): with
        ``qc_strict`` an error stops here after copying the figures to ``qc_failed_dir``.

    Returns
    -------
    float
        The threshold (grey level; fossil is ``grey > threshold``).
    """
    params = ThresholdParams() if params is None else params
    log = log or _LOG
    vol, spacing, window, units = open_threshold_volume(Path(volume_path))
    stats = volume_stats(vol)
    lo, hi = stats.grey_range
    sample = stats.sample
    t, used = pick_threshold(sample, (lo, hi), params, volume_path)
    counts, edges, x0, x1, frac = histogram_and_above(vol, t, stats)
    excess = fossil_mode_excess(sample, t)
    in_units = f" {units}" if units else ""
    plot_histogram_counts(counts, edges, (x0, x1), t, histogram_png, sampled=stats.hist_step > 1,
                          title=f"{Path(volume_path).name}: threshold {t:.4g}{in_units} ({used})", units=units)
    plot_contact_sheet(vol, t, contact_png, n_slices=params.contact_sheet_slices, spacing_um_zyx=spacing,
                       window=window, units=units, grey_max=hi)
    log.info("threshold %s: %.4g%s (%s), grey range [%s, %s], %.2f %% of voxels above, fossil mode %.3g x the "
             "main mode's tail", volume_path, t, in_units, used, lo, hi, 100 * frac, excess)
    checks = threshold_checks(frac, excess, threshold=t, automatic=used != "value",
                              figures={"histogram": str(histogram_png), "contact_sheet": str(contact_png)})
    qc = gate(checks, specimen=specimen or Path(out_json).parent.parent.name, strict=qc_strict, log=log,
              evidence=(Path(qc_failed_dir), [histogram_png, contact_png]) if qc_failed_dir else None)
    write_json(out_json, threshold_record(t, used, (lo, hi), frac, excess, qc, units, window))
    if qc_failed_dir:
        clear_failure_evidence(qc_failed_dir)
    return t
