"""Tomographic inputs as they come: DICOM series, NIfTI, NRRD and multi-page TIFF.

A tomographic ``raw_dir`` is read once into a ``(z, y, x)`` volume in its own type
(int16 Hounsfield units, float32 reconstructions, uint16 grey) with its voxel spacing
from the file's header. The field's readers do the work: pydicom (DICOM), nibabel
(NIfTI), pynrrd (NRRD) and tifffile (ImageJ / OME TIFF).

Units: spacings are returned in µm, ``(z, y, x)``, whatever the file uses (DICOM and
NIfTI/NRRD are usually mm). Arrays are ``(z, y, x)``: x is the file's first (fastest)
image axis, the DICOM column / NRRD first axis; z is the slice axis. A NIfTI volume is
turned to RAS+ first (:func:`~grindstack.tomo.files.to_ras`: x right, y anterior, z
superior), so a mirrored affine does not mirror the object; a gantry-tilted DICOM series is
resampled onto its true geometry (:func:`~grindstack.tomo.dicom.shear_onto_grid`). What a
reader changes is in ``TomoVolume.record``.

Its modules:

* :mod:`grindstack.tomo.reading`: :func:`read_tomo`, :func:`probe_tomo`, the spacing settled;
* :mod:`grindstack.tomo.dicom`: DICOM series;
* :mod:`grindstack.tomo.files`: NIfTI, NRRD and multi-page TIFF files;
* :mod:`grindstack.tomo.base`: :class:`TomoVolume`, the policies, units and lazy imports.

This package sits at the io layer: it imports only :mod:`grindstack.io` and third-party
libraries.
"""

from grindstack.tomo.base import TOMO_REGISTER_METHODS, TomoVolume
from grindstack.tomo.reading import probe_tomo, read_tomo, source_files

__all__ = ["TOMO_REGISTER_METHODS", "TomoVolume", "probe_tomo", "read_tomo", "source_files"]
