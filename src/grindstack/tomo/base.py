"""What every tomographic reader shares: :class:`TomoVolume`, the policies for a gantry tilt and
non-finite voxels, the spacing tolerance and length units, and the readers' libraries, imported
on first use.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


# The readers are imported on first use, not with this module: the workflow's planning
# (grindstack.project) imports it for the header probe, and pydicom and nibabel together
# would add about half a second to every `snakemake -n` of a project that has no CT at all.
def _pydicom():
    """The pydicom module (imported on first use, see above)."""
    import pydicom
    import pydicom.errors
    import pydicom.multival

    return pydicom


def _nibabel():
    """The nibabel module (imported on first use, see above)."""
    import nibabel
    import nibabel.orientations

    return nibabel


def _ndimage():
    """scipy.ndimage (imported on first use, see above: it adds ~0.4 s; only a gantry-tilted
    DICOM series needs it)."""
    import scipy.ndimage

    return scipy.ndimage


#: Registration methods a tomographic input accepts (it is one aligned volume).
TOMO_REGISTER_METHODS = ("auto", "none")
#: What ``tomography.gantry_tilt`` and ``tomography.non_finite`` accept (first: the default).
GANTRY_TILT_POLICIES = ("correct", "refuse")
NON_FINITE_POLICIES = ("refuse", "minimum")

#: Relative tolerance of spacing checks: sheet vs header, and even slice steps in a series.
SPACING_TOLERANCE = 0.01
#: µm per unit of length, for the unit names the formats use.
UM_PER_UNIT = {"mm": 1000.0, "millimeter": 1000.0, "millimetre": 1000.0, "um": 1.0, "µm": 1.0,
               "micron": 1.0, "micrometer": 1.0, "\\u00b5m": 1.0, "m": 1e6, "meter": 1e6, "nm": 1e-3,
               "cm": 1e4}


@dataclass(frozen=True)
class TomoVolume:
    """A tomographic volume as read from its file(s).

    Attributes
    ----------
    volume : ndarray (z, y, x) in the file's own type and units.
    spacing_um_zyx : voxel size in µm; None where the file has no spacing.
    kind : ``dicom``, ``nifti``, ``nrrd`` or ``tiff``.
    path : the ``raw_dir`` (folder of a DICOM series, else the file).
    files : the files read, in slice order.
    units : the voxel values' units (``HU`` for CT DICOM, else ``grey``).
    window : display range ``(low, high)`` in those units from the header, or None.
    notes : what was decided while reading (for the log).
    record : what the reader changed, for the volume's JSON (``gantry_tilt``, ``orientation``,
        ``non_finite``; each only where it applies).
    """

    volume: np.ndarray
    spacing_um_zyx: tuple[float, float, float] | None
    kind: str
    path: Path
    files: tuple[Path, ...]
    units: str = "grey"
    window: tuple[float, float] | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)
    record: dict = field(default_factory=dict)
