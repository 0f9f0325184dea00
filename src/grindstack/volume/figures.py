"""The threshold's figures: the grey histogram with the threshold line (:func:`plot_histogram`,
:func:`plot_histogram_counts`) and the contact sheet of evenly spaced slices with the voxels
above the threshold tinted and outlined (:func:`plot_contact_sheet`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from grindstack.io import atomic_path


def _pyplot():
    """matplotlib's pyplot on the Agg backend, imported when a figure is drawn: of the volume's
    jobs only the threshold draws, and every slab job would pay ~0.6 s at start-up for it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt

def _sample_voxels(vol: np.ndarray, max_voxels: int = 2_000_000) -> np.ndarray:
    flat = vol.reshape(-1)
    if flat.size <= max_voxels:
        return flat
    step = int(np.ceil(flat.size / max_voxels))
    return flat[::step]



def _histogram_edges(sample_range: tuple[float, float], dtype: np.dtype) -> tuple[np.ndarray, float, float]:
    """Edges and x range: whole grey levels from 0 for unsigned volumes (photographs), 512 bins
    over the sample's range for signed and float ones (HU, reconstructions)."""
    if dtype.kind == "u":
        hi = 255 if dtype == np.uint8 else max(int(sample_range[1]), 1)
        width = 1 if dtype == np.uint8 else max(1, int(np.ceil((hi + 1) / 512)))  # whole grey levels per bin
        bins = int(np.ceil((hi + 1) / width))
        return np.histogram_bin_edges([], bins=bins, range=(0, bins * width)), 0.0, float(hi + 1)
    lo, hi = float(sample_range[0]), float(sample_range[1])
    hi = hi if hi > lo else lo + 1
    pad = 0.02 * (hi - lo)  # the end bins stay visible
    return np.histogram_bin_edges([], bins=512, range=(lo, hi)), lo - pad, hi + pad


def _histogram_bins(v: np.ndarray, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Counts, edges and x range of :func:`_histogram_edges`."""
    edges, x0, x1 = _histogram_edges((v.min(), v.max()), dtype)
    counts, edges = np.histogram(v, bins=len(edges) - 1, range=(edges[0], edges[-1]))
    return counts, edges, x0, x1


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
    v = _sample_voxels(vol, 20_000_000)
    counts, edges, x0, x1 = _histogram_bins(v, vol.dtype)
    plot_histogram_counts(counts, edges, (x0, x1), threshold, out_png, sampled=v.size < vol.size, title=title,
                          units=units)


def plot_histogram_counts(counts: np.ndarray, edges: np.ndarray, x_range: tuple[float, float], threshold: float,
                          out_png: Path, *, sampled: bool = False, title: str = "", units: str | None = None) -> None:
    """The histogram figure of :func:`plot_histogram` from its counts.

    Parameters
    ----------
    counts, edges : ndarray
        Voxels per bin and the bins' edges.
    x_range : (float, float)
        The x axis' range.
    threshold : float
        The threshold, in the volume's units.
    out_png : Path
        The figure.
    sampled : bool
        The counts are of sampled voxels (the y axis says so).
    title : str
        Figure title.
    units : str, optional
        The values' units (``HU``); the x axis says them.
    """
    plt = _pyplot()

    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    ax.stairs(np.maximum(counts, 0.8), edges, fill=True, color="0.45", baseline=0.8)
    ax.set_yscale("log")
    ax.axvline(threshold, color="tab:red", lw=1.5, label=f"threshold {threshold:.4g}" + (f" {units}" if units else ""))
    ax.set_xlabel(f"value ({units})" if units else "grey level")
    ax.set_ylabel("voxels" + (" (sampled)" if sampled else ""))
    ax.set_xlim(*x_range)
    ax.legend(loc="upper right")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(Path(out_png)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def contact_sheet_zs(nz: int, n_slices: int) -> np.ndarray:
    """The slice numbers (z indices) a contact sheet shows: ``n_slices`` evenly spaced, ends included.

    Parameters
    ----------
    nz : int
        Slices in the volume.
    n_slices : int
        Slices asked for (at least 1, at most ``nz`` are shown; repeats are dropped).
    """
    n = max(1, min(int(n_slices), nz))
    return np.unique(np.linspace(0, nz - 1, n).round().astype(int))


def contact_sheet_grid(n_panels: int) -> tuple[int, int]:
    """``(rows, columns)`` of a contact sheet of ``n_panels`` panels (a little wider than tall).

    Parameters
    ----------
    n_panels : int
        Panels (slices) shown.
    """
    cols = int(np.ceil(np.sqrt(n_panels * 1.3)))
    return int(np.ceil(n_panels / cols)), cols


def display_range(vol: np.ndarray, window: tuple[float, float] | None, grey_max=None) -> tuple[float, float]:
    """The grey range a slice is shown in: ``window`` if given, else 0 to the maximum (255 for 8 bit).

    Parameters
    ----------
    vol : ndarray
        The volume (numpy, or Zarr when ``grey_max`` is given).
    window : (low, high), optional
        Display range in the volume's units.
    grey_max : number, optional
        The volume's maximum, when known (else it is read from ``vol``).
    """
    if window is not None:
        return window
    return 0, 255 if vol.dtype == np.uint8 else max(int(vol.max() if grey_max is None else grey_max), 1)


def slice_label(z: int, spacing_um_zyx: tuple[float, float, float] | None) -> str:
    """``slice k``, with its depth in mm when the voxel size (µm) is known.

    Parameters
    ----------
    z : int
        Slice number (z index of the volume).
    spacing_um_zyx : tuple of 3 float, optional
        Voxel size in µm.
    """
    label = f"slice {z}"
    if spacing_um_zyx is not None:
        label += f"  (z = {z * spacing_um_zyx[0] / 1000:.2f} mm)"
    return label


def _draw_slice_panel(ax, sl: np.ndarray, threshold: float, vrange: tuple[float, float], colour, outline,
                      label: str) -> None:
    h, w = sl.shape
    above = sl > threshold
    ax.imshow(sl, cmap="gray", vmin=vrange[0], vmax=vrange[1], interpolation="nearest")
    overlay = np.zeros((h, w, 4), np.float32)
    overlay[above] = (*colour, 0.35)
    ax.imshow(overlay, interpolation="nearest")
    if above.any() and not above.all():
        ax.contour(above.astype(np.float32), levels=[0.5], colors=[outline], linewidths=0.8)
    ax.set_title(label, fontsize=8)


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
    grey_max=None,
) -> None:
    """Contact sheet: ``n_slices`` evenly spaced slices (grey, :func:`contact_sheet_zs`), the
    region above ``threshold`` tinted (translucent cyan) and outlined (yellow), labelled
    ``slice k`` (z index of the volume) and its depth in mm.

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
    grey_max : number, optional
        The volume's maximum when known (:func:`display_range`); ``vol`` may then be a Zarr
        array, of which only the shown slices are read.
    """
    plt = _pyplot()

    zs = contact_sheet_zs(vol.shape[0], n_slices)
    rows, cols = contact_sheet_grid(len(zs))
    h, w = vol.shape[1:]
    panel_w = 2.6
    panel_h = panel_w * h / w + 0.3
    fig, axes = plt.subplots(rows, cols, figsize=(cols * panel_w, rows * panel_h), dpi=100, squeeze=False)
    vrange = display_range(vol, window, grey_max)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, z in zip(axes.ravel(), zs, strict=False):
        _draw_slice_panel(ax, np.asarray(vol[z]), threshold, vrange, colour, outline, slice_label(z, spacing_um_zyx))
    shown = "" if window is None else f"; window {window[0]:g} .. {window[1]:g}"
    fig.suptitle(f"above threshold {threshold:.4g}{' ' + units if units else ''}: cyan, outlined yellow{shown}",
                 fontsize=9)
    fig.tight_layout()
    with atomic_path(Path(out_png)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
