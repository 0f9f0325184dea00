"""The slabs of a volume joined: :func:`gather_volume` checks that the slab stores of
:func:`grindstack.volume.build.build_volume_slab` cover the stack once, writes the OME-Zarr
and streams the TIFF and NRRD from it, with the JSON summary (:func:`summary_of_slabs`).

Its own module (the ``volume`` rule's job imports only this, the OME-Zarr and the files'
layer: not the slices' retouching, segmentation and resampling that the slab jobs need).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from grindstack.io import InputError, write_json
from grindstack.omezarr import open_level, read_slab, stacked_shape, stream_nrrd, stream_tiff, write_ome_zarr
from grindstack.params import DissectionParams

_LOG = logging.getLogger("grindstack.volume")


def _check_slabs(attrs: list[dict], stores: list[Path]) -> None:
    """The slabs cover the stack once, in order, and were made with one set of settings."""
    end = 0
    for a, store in zip(attrs, stores, strict=True):
        same = all(a[k] == attrs[0][k] for k in ("settings", "spacing_um_zyx", "dissection"))
        if a["positions"][0] != end or not same:
            raise InputError(f"{store}: slab at positions {a['positions']} does not follow the slab ending at {end} "
                             "with the same settings; rebuild the volume slabs (snakemake --forcerun volume_slab)")
        end = a["positions"][1]
    n_total = attrs[0]["settings"]["n_slices_in"] + len(attrs[0]["settings"]["dropped_positions"])
    if end != n_total:
        raise InputError(f"the volume slabs {stores[0]} .. {stores[-1]} end at position {end}, the stack has "
                         f"{n_total}; rebuild them (snakemake --forcerun volume_slab)")


def summary_of_slabs(attrs: list[dict], shape: Sequence[int], dtype) -> dict:
    """The volume's JSON summary from its slabs' attrs (shape, voxel size in µm, grey range,
    settings, masks, dissection).

    Parameters
    ----------
    attrs : list of dict
        The slabs' attrs (:func:`slab_summary`), in stack order.
    shape : (int, int, int)
        The volume's shape.
    dtype : numpy dtype
        Its type.
    """
    ranges = [a["grey_range"] for a in attrs if a["grey_range"] is not None]
    counts = {k: sum(a["masked_pixels"][k] for a in attrs) for k in ("erase", "brighten")}
    diss = attrs[0]["dissection"]
    if diss is not None:
        diss = {"name": diss["name"], "mask_dir": diss["mask_dir"], "interpolate": diss.get("interpolate", DissectionParams.interpolate),
                "n_masks": sum(a["n_dissection_masks"] for a in attrs),
                "slices": diss["slices"], "roi": diss["roi"], "roi_mode": diss["roi_mode"]}
    return {"shape_zyx": [int(v) for v in shape], "spacing_um_zyx": list(attrs[0]["spacing_um_zyx"]),
            "dtype": str(np.dtype(dtype)), "grey_range": [min(r[0] for r in ranges), max(r[1] for r in ranges)],
            **attrs[0]["settings"], "n_masks": sum(a["n_masks"] for a in attrs), "masked_pixels": counts,
            "n_interpolated": sum(a.get("n_interpolated", 0) for a in attrs),
            "segment": attrs[0].get("segment", "threshold"),
            "uncertain_pixels": {k: v for a in attrs for k, v in a.get("uncertain_pixels", {}).items()},
            "dissection": diss}


def gather_volume(slab_stores: Sequence[Path], out_zarr: Path | None, out_tif: Path, out_nrrd: Path, out_json: Path,
                  *, log: logging.Logger | None = None) -> dict:
    """Join a volume's slabs: the OME-Zarr, the TIFF and NRRD streamed from it, the JSON summary.

    Parameters
    ----------
    slab_stores : sequence of Path
        The slab stores of :func:`build_volume_slab`, covering the stack (any order).
    out_zarr : Path or None
        The ``<recon>.ome.zarr`` folder (:func:`grindstack.omezarr.write_ome_zarr`); None:
        none (the exports are streamed from the slabs).
    out_tif, out_nrrd, out_json : Path
        As for :func:`build_volume`; the JSON (:func:`summary_of_slabs`) names the OME-Zarr
        (``ome_zarr``) and its ``levels`` when there is one.
    log : logging.Logger, optional

    Returns
    -------
    dict
        The summary.
    """
    log = log or _LOG
    slabs = sorted(((*read_slab(Path(p)), Path(p)) for p in slab_stores), key=lambda s: s[1]["positions"][0])
    if not slabs:
        raise InputError("gather_volume: no volume slabs")
    arrays, attrs, stores = (list(v) for v in zip(*slabs, strict=True))
    _check_slabs(attrs, stores)
    shape, dtype = stacked_shape(arrays)
    summary = summary_of_slabs(attrs, shape, dtype)
    spacing = tuple(summary["spacing_um_zyx"])
    source, levels = arrays, None
    if out_zarr is not None:
        levels = write_ome_zarr(Path(out_zarr), arrays, spacing)
        source = open_level(Path(out_zarr), 0)
    stream_tiff(source, Path(out_tif), spacing)
    stream_nrrd(source, Path(out_nrrd), spacing)
    if levels is not None:
        summary.update(ome_zarr=str(out_zarr), levels=levels)
    write_json(out_json, summary)
    left = (attrs[-1]["positions"][1] - attrs[-1]["positions"][0]) % summary["z_factor"]
    if left:
        log.info("volume: the last %d stack position(s) do not fill a z block of %d and are dropped", left,
                 summary["z_factor"])
    log.info("volume %s: shape %s, voxel %.3g x %.3g x %.3g um (z, y, x), %d masks, %d dropped slices filled",
             out_tif, tuple(shape), *spacing, summary["n_masks"], len(summary["dropped_positions"]))
    return summary
