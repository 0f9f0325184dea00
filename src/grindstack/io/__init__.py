"""Slice discovery, input checks and image I/O (OpenImageIO).

Everything that touches image files on disk goes through this package, so that every stage
reads BMP/PNG/JPEG/TIFF the same way, checks the same things and writes outputs
atomically (temporary name in the same folder, renamed when complete).

Its modules, one section each:

* :mod:`grindstack.io.images`: the slice and header types, :class:`InputError`, reading photos
  and the header checks;
* :mod:`grindstack.io.writing`: atomic outputs (:func:`atomic_path`), JSON and images;
* :mod:`grindstack.io.discovery`: a specimen's slices in stack order, and their checks;
* :mod:`grindstack.io.tomo_inputs`: which reader a ``raw_dir`` needs (photos or a tomographic volume);
* :mod:`grindstack.io.volumes`: volume TIFFs (Fiji) and NRRDs (3D Slicer);
* :mod:`grindstack.io.mp4`: MP4 videos;
* :mod:`grindstack.io.stacks`: registration's ``transforms.tsv`` and the registered stack.

The names below are the package's API (what the stages and rule scripts use); the rest are
helpers of their modules.
"""

from grindstack.io.discovery import (
    IMAGE_SUFFIXES,
    MASK_SUFFIXES,
    SYSTEM_FILES,
    check_slices,
    discover_slices,
    is_hidden_or_system,
)
from grindstack.io.images import (
    InputError,
    SliceFile,
    check_claimed_size,
    check_image_header,
    count_pages,
    image_info,
    read_image,
    read_slice,
    read_slice_view,
    set_max_image_mpx,
)
from grindstack.io.mp4 import Mp4Writer
from grindstack.io.stacks import fill_positions, registered_stack, write_transforms_tsv
from grindstack.io.tomo_inputs import (
    NIFTI_SUFFIXES,
    NRRD_SUFFIXES,
    TIFF_SUFFIXES,
    is_signed_or_float,
    tomo_kind,
    visible_files,
)
from grindstack.io.volumes import (
    read_volume_display,
    read_volume_tiff,
    write_volume_nrrd,
    write_volume_nrrd_planes,
    write_volume_tiff,
    write_volume_tiff_pages,
)
from grindstack.io.writing import atomic_path, json_default, write_image, write_json

__all__ = [
    "IMAGE_SUFFIXES",
    "MASK_SUFFIXES",
    "NIFTI_SUFFIXES",
    "NRRD_SUFFIXES",
    "SYSTEM_FILES",
    "TIFF_SUFFIXES",
    "InputError",
    "Mp4Writer",
    "SliceFile",
    "atomic_path",
    "check_claimed_size",
    "check_image_header",
    "check_slices",
    "count_pages",
    "discover_slices",
    "fill_positions",
    "image_info",
    "is_hidden_or_system",
    "is_signed_or_float",
    "json_default",
    "read_image",
    "read_slice",
    "read_slice_view",
    "read_volume_display",
    "read_volume_tiff",
    "registered_stack",
    "set_max_image_mpx",
    "tomo_kind",
    "visible_files",
    "write_image",
    "write_json",
    "write_transforms_tsv",
    "write_volume_nrrd",
    "write_volume_nrrd_planes",
    "write_volume_tiff",
    "write_volume_tiff_pages",
]
