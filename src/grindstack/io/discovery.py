"""Slice discovery: a specimen's photos (or the pages of a multi-page TIFF) in stack order,
their numbering checked, and the check that every slice is a readable image of one size and mode.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from grindstack.io.images import (
    ORIENTATIONS,
    ImageInfo,
    InputError,
    SliceFile,
    count_pages,
    image_info,
    read_slice,
)

IMAGE_SUFFIXES = {".bmp", ".png", ".jpg", ".jpeg", ".tif", ".tiff"}
#: retouch masks: lossless images only (a JPEG mask would paint compression noise)
MASK_SUFFIXES = {".png", ".tif", ".tiff", ".bmp"}
SYSTEM_FILES = {".ds_store", "thumbs.db", "desktop.ini", "ehthumbs.db"}
_NUMBER = re.compile(r"(\d+)")


def is_hidden_or_system(p: Path) -> bool:
    return _hidden_or_system_name(p.name)


def _hidden_or_system_name(name: str) -> bool:
    """:func:`is_hidden_or_system` of a bare file name."""
    return name.startswith(".") or name.lower() in SYSTEM_FILES


def slice_number(path: Path) -> int | None:
    """The slice number in a file name: the last run of digits in the stem."""
    nums = _NUMBER.findall(Path(path).stem)
    return int(nums[-1]) if nums else None


def discover_slices(
    raw_dir: Path,
    *,
    order: str,
    allow_gaps: bool,
    log=None,
) -> list[SliceFile]:
    """List a specimen's slices in stack order.

    ``raw_dir`` holds one image per slice, ordered by the number in the file name
    (natural sort: ``Name001.bmp``, ``0001.png``, ``IMG_12.JPG``), or a single multi-page
    TIFF, whose pages are the slices; ``raw_dir`` may also be that TIFF file itself.
    Hidden and system files are skipped (logged).

    Parameters
    ----------
    raw_dir : Path
        The sheet's ``raw_dir``: a folder of photos, or a multi-page TIFF.
    order : str
        ``ascending`` (the first slice has the lowest number) or ``descending``
        (``discovery.order``).
    allow_gaps : bool
        Accept numbers missing from the numbering (``discovery.allow_gaps``).
    log : logging.Logger, optional
        Told about every hidden or system file skipped.

    Raises :class:`InputError` naming the files for: a missing or empty folder, files
    without a number, duplicate numbers, and gaps in the numbering (unless
    ``allow_gaps``).
    """
    raw_dir = Path(raw_dir)
    if order not in ("ascending", "descending"):
        raise InputError(f"discovery order must be 'ascending' or 'descending', not {order!r}")
    if raw_dir.is_file():
        return in_stack_order(_single_file_pages(raw_dir), order)
    if not raw_dir.is_dir():
        raise InputError(
            f"{raw_dir}: raw_dir does not exist or is not a folder; fix the raw_dir column of the specimen sheet"
        )
    files = slice_image_files(raw_dir, log=log)
    if len(files) == 1 and files[0].suffix.lower() in (".tif", ".tiff"):
        n = count_pages(files[0])
        if n > 1:
            return in_stack_order(tiff_pages(files[0], n), order)
    numbered = numbered_slices(files)
    _check_numbering(raw_dir, numbered, allow_gaps)
    return in_stack_order(numbered, order)


def in_stack_order(slices: list[SliceFile], order: str) -> list[SliceFile]:
    """Slices sorted by number (or page) put in stack order.

    Parameters
    ----------
    slices : list of SliceFile
        In ascending number (or page) order.
    order : str
        ``ascending`` (kept) or ``descending`` (reversed).
    """
    return slices[::-1] if order == "descending" else slices


def tiff_pages(path: Path, pages: int) -> list[SliceFile]:
    """The pages of a multi-page TIFF as slices, numbered from 1.

    Parameters
    ----------
    path : Path
        The TIFF.
    pages : int
        Its number of pages (:func:`count_pages`).
    """
    return [SliceFile(Path(path), i + 1, i, pages) for i in range(pages)]


def _single_file_pages(raw_dir: Path) -> list[SliceFile]:
    """The pages of a ``raw_dir`` that is one file (it must be a TIFF)."""
    if raw_dir.suffix.lower() not in (".tif", ".tiff"):
        raise InputError(
            f"{raw_dir}: raw_dir is a single {raw_dir.suffix or 'extension-less'} file; give the folder of the "
            "photos (one image per slice) or a multi-page TIFF in the raw_dir column of the specimen sheet"
        )
    return tiff_pages(raw_dir, count_pages(raw_dir))


def slice_image_files(raw_dir: Path, *, log=None) -> list[Path]:
    """The image files of a folder of photos, in name order; hidden and system files are
    skipped (and logged), any other file that is not an image is an error.

    Parameters
    ----------
    raw_dir : Path
        The folder.
    log : logging.Logger, optional
        Told about every hidden or system file skipped.
    """
    files = []
    with os.scandir(raw_dir) as entries:  # DirEntry.is_file: no stat per file (a dry run lists 30,000)
        names = sorted(e.name for e in entries if e.is_file())
    for name in names:
        p = raw_dir / name
        if _hidden_or_system_name(name):
            if log:
                log.info("skipping hidden/system file %s", p)
            continue
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            raise InputError(
                f"{p}: not an image file (expected {', '.join(sorted(IMAGE_SUFFIXES))}); "
                "move it out of the slice folder"
            )
        files.append(p)
    if not files:
        raise InputError(f"{raw_dir}: folder holds no slice images (BMP, PNG, JPEG or TIFF)")
    return files


def numbered_slices(files: list[Path]) -> list[SliceFile]:
    """One slice per file, numbered by :func:`slice_number`, sorted by number (then name).

    Parameters
    ----------
    files : list of Path
        Image files (only their names are read).
    """
    numbered = []
    for p in files:
        num = slice_number(p)
        if num is None:
            raise InputError(f"{p}: file name has no slice number; rename it like slice_0001{p.suffix}")
        numbered.append(SliceFile(p, num))
    numbered.sort(key=lambda s: (s.number, s.path.name))
    return numbered


def duplicate_numbers(slices: list[SliceFile]) -> list[str]:
    """The files that share a slice number, as ``"<earlier> and <later>"`` per repeat.

    Parameters
    ----------
    slices : list of SliceFile
        Sorted by number (:func:`numbered_slices`).
    """
    seen: dict[int, Path] = {}
    dups = []
    for s in slices:
        if s.number in seen:
            dups.append(f"{seen[s.number].name} and {s.path.name}")
        seen[s.number] = s.path
    return dups


def missing_numbers(numbers: list[int]) -> list[int]:
    """The numbers between the first and the last of ``numbers`` that it lacks, in order.

    Parameters
    ----------
    numbers : list of int
        Slice numbers in ascending order.
    """
    return sorted(set(range(numbers[0], numbers[-1] + 1)) - set(numbers))


def _check_numbering(raw_dir: Path, numbered: list[SliceFile], allow_gaps: bool) -> None:
    """No slice number twice; no number missing between the first and last (unless
    ``allow_gaps``)."""
    dups = duplicate_numbers(numbered)
    if dups:
        raise InputError(
            f"{raw_dir}: duplicate slice numbers: {'; '.join(dups)}; keep one photo per slice"
        )
    if not allow_gaps:
        missing = missing_numbers([s.number for s in numbered])
        if missing:
            shown = ", ".join(map(str, missing[:10])) + (" …" if len(missing) > 10 else "")
            raise InputError(
                f"{raw_dir}: slice numbers {shown} are missing between {numbered[0].path.name} "
                f"and {numbered[-1].path.name}; add the photos or set discovery.allow_gaps: true"
            )


def check_slices(slices: list[SliceFile], *, decode: bool = False, log=None) -> ImageInfo:
    """Check that every slice is a readable image of one size and mode.

    Reads the headers (and, for uncompressed BMP, checks the file is as long as the
    header says, which catches truncated copies). With ``decode=True`` every image is
    decoded fully. Returns the common :class:`ImageInfo`. Raises :class:`InputError`
    naming the offending files. Photos with an orientation tag are checked as displayed
    (turned, see :func:`orient`) and named in ``log``.
    """
    if not slices:
        raise InputError("no slices to check")
    infos = {}
    for s in slices:
        info = image_info(s.path, s.page)
        if s.path.suffix.lower() == ".bmp":
            _check_bmp_length(s.path, info)
        if decode:
            read_slice(s)
        infos[s] = info
    first = slices[0]
    ref = infos[first]
    turned = [s for s in slices if infos[s].orientation != 1]
    if turned and log:
        log.info("%d of %d photos carry an orientation tag (EXIF/TIFF) and are used turned as a photo viewer "
                 "shows them, e.g. %s: %s", len(turned), len(slices), turned[0].name,
                 ORIENTATIONS[infos[turned[0]].orientation])
    bad_size = [s for s in slices if (infos[s].width, infos[s].height) != (ref.width, ref.height)]
    if bad_size:
        names = ", ".join(f"{s.path.name} ({infos[s].width}x{infos[s].height}"
                          f"{', ' + ORIENTATIONS[infos[s].orientation] if infos[s].orientation != 1 else ''})"
                          for s in bad_size[:5])
        why = ""
        if turned:
            why = (f" (sizes as displayed: {len(turned)} photo(s) carry an EXIF orientation tag and are turned "
                   "as a viewer shows them; export all photos the same way up)")
        raise InputError(
            f"mixed image sizes: {first.path.name} is {ref.width}x{ref.height} but {names}; "
            f"all photos of a run must have the same size (re-export or crop them identically){why}"
        )
    bad_mode = [s for s in slices if (infos[s].channels, infos[s].dtype) != (ref.channels, ref.dtype)]
    if bad_mode:
        names = ", ".join(f"{s.path.name} ({infos[s].channels} ch, {infos[s].dtype})" for s in bad_mode[:5])
        raise InputError(
            f"mixed image modes: {first.path.name} has {ref.channels} channels ({ref.dtype}) but {names}; "
            "export all photos of a run with the same colour mode and bit depth"
        )
    return ref


def _check_bmp_length(path: Path, info: ImageInfo) -> None:
    with open(path, "rb") as fh:
        header = fh.read(54)
    if len(header) < 54 or header[:2] != b"BM":
        return
    offset = int.from_bytes(header[10:14], "little")
    bpp = int.from_bytes(header[28:30], "little")
    compression = int.from_bytes(header[30:34], "little")
    if compression != 0 or bpp not in (8, 24, 32):
        return
    row = ((info.width * bpp + 31) // 32) * 4
    needed = offset + row * info.height
    size = path.stat().st_size
    if size < needed:
        raise InputError(
            f"{path}: truncated BMP ({size} bytes, its header needs {needed}); copy it again from the camera"
        )
