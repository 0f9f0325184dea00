"""Registered slices to a calibrated grey volume, and the fossil/matrix threshold.

Pipeline of :func:`build_volume`, one slice at a time (the colour stack is never held)::

    read slice -> grey (one channel or weighted) -> invert (fossil bright)
      -> retouch masks -> optional background flattening (masks re-applied)
      -> dissection ROI -> xy average-down -> fill dropped slices -> dissection slice range
      -> z average-down -> round -> TIFF (Fiji) + NRRD (3D Slicer) + JSON

built slab by slab: :func:`build_volume_slab` makes the slices of one slab of stack positions
``[a, b)`` (a whole number of z blocks; a dropped slice at its edge is filled from kept
neighbours beyond it) into a slab store, :func:`gather_volume` (``volume.gather``) joins the slabs into the
OME-Zarr (:mod:`grindstack.omezarr`, levels averaged down by 2) and streams the TIFF and NRRD
from it; :func:`build_volume` is the two on one slab of the whole stack. No step holds more
than a few slices (the old build's TIFF, NRRD and JSON bytes are kept exactly).

The steps: :func:`check_stack`, :func:`settle_modality` (``auto`` invert and flattening),
:func:`grindstack.params.check_dissection`, :func:`masks_of_kept_slices`, then per slice
:func:`grey_slice` (:func:`retouch_slice`, :func:`cut_to_roi`), :func:`fill_stack`, :func:`average_z_blocks`,
:func:`iter_z_blocks`, :func:`voxel_size_um`, :func:`slab_summary` and :func:`summary_of_slabs`.
The threshold (:func:`choose_threshold`, on the OME-Zarr in two passes a few slices at a
time, :func:`volume_stats` and :func:`histogram_and_above`):
:func:`grey_range`, :func:`pick_threshold`, :func:`fossil_mode_excess`, the figures
(:func:`plot_histogram`, :func:`plot_contact_sheet`), :func:`threshold_checks` and
:func:`threshold_record`. The parameters come whole, as :class:`grindstack.params.VolumeParams`
and :class:`grindstack.params.ThresholdParams`.

Units: pixel size and slice spacing in µm; the voxel size of the output is
``(slice_spacing_um * z_factor, pixel_size_um * xy_factor, pixel_size_um * xy_factor)``
(z, y, x) µm. Arrays are ``(z, y, x)``.

The package's modules: :mod:`~grindstack.volume.slices` (one slice to its grey plane, the
stack's bookkeeping), :mod:`~grindstack.volume.build` (the slab stores),
:mod:`~grindstack.volume.gather` (the slabs joined: the OME-Zarr, TIFF and NRRD),
:mod:`~grindstack.volume.threshold` (the threshold and the reader of the volume it is chosen
on) and :mod:`~grindstack.volume.figures` (its histogram and contact sheet). This ``__init__``
holds the API the workflow uses (``__all__``), each name loaded from its module on first use
(:func:`grindstack.lazy_api`).
"""

from typing import TYPE_CHECKING

from grindstack import lazy_api

if TYPE_CHECKING:  # the API's names for readers and checkers; each is loaded on first use (below)
    from grindstack.volume.build import build_volume_slab, resampling_maps
    from grindstack.volume.gather import gather_volume
    from grindstack.volume.threshold import choose_threshold

__all__ = ["build_volume_slab", "choose_threshold", "gather_volume", "resampling_maps"]

#: a job imports only the module of the names it takes: the threshold's job and the gather's
#: not the slab build's retouching, segmentation and resampling (scipy, scikit-image)
__getattr__, __dir__ = lazy_api(__name__, {"build_volume_slab": "build", "resampling_maps": "build",
                                           "gather_volume": "gather", "choose_threshold": "threshold"})
