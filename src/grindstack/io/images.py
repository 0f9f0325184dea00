"""Slice discovery, input checks and image I/O (OpenImageIO).

Everything that touches image files on disk goes through this module, so that every stage
reads BMP/PNG/JPEG/TIFF the same way, checks the same things and writes outputs
atomically (temporary name in the same folder, renamed when complete).
"""

from __future__ import annotations

import contextlib
import csv
import io as io_module
import json
import os
import re
import tempfile
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import imageio_ffmpeg
import nrrd
import numpy as np
import OpenImageIO as oiio
import tifffile
from PIL import Image

IMAGE_SUFFIXES = {".bmp", ".png", ".jpg", ".jpeg", ".tif", ".tiff"}
#: retouch masks: lossless images only (a JPEG mask would paint compression noise)
MASK_SUFFIXES = {".png", ".tif", ".tiff", ".bmp"}
SYSTEM_FILES = {".ds_store", "thumbs.db", "desktop.ini", "ehthumbs.db"}
_NUMBER = re.compile(r"(\d+)")
#: the largest image read (megapixels, width x height from its header; config key
#: ``discovery.max_image_mpx``): a bigger one is refused before it is decoded. A corrupt header
#: or a decompression bomb (a 30000x30000 1-bit PNG is 110 KB on disk and 900 MB decoded) would
#: otherwise fill the memory before any error.
DEFAULT_MAX_IMAGE_MPX = 400.0
_limits = {"max_image_mpx": DEFAULT_MAX_IMAGE_MPX}
_UMASK = os.umask(0o022)  # read the process umask once, at import (os.umask can only set it)
os.umask(_UMASK)


class InputError(ValueError):
    """Bad user input. The message names the file (or row) and says how to fix it."""


@dataclass(frozen=True)
class SliceFile:
    """One slice of a specimen: a file (and page, for multi-page TIFF stacks)."""

    path: Path
    number: int
    page: int = 0
    pages_in_file: int = 1

    @property
    def name(self) -> str:
        """The slice's name: the file stem (plus ``_pNNNN`` for pages of a TIFF stack).
        Registered slices, masks and corrections use this name."""
        if self.pages_in_file > 1:
            return f"{self.path.stem}_p{self.page + 1:04d}"
        return self.path.stem


@dataclass(frozen=True)
class ImageInfo:
    """Header information; ``width`` and ``height`` as displayed (after the orientation
    tag, see :func:`orient`)."""

    width: int
    height: int
    channels: int
    dtype: str  # "uint8" or "uint16" (signed and float stacks are read by grindstack.tomo)
    orientation: int = 1  # EXIF/TIFF orientation tag (1 = as stored)


#: EXIF/TIFF orientation tag -> how a photo viewer shows the stored pixels.
ORIENTATIONS = {
    1: "as stored",
    2: "mirrored left-right",
    3: "turned 180°",
    4: "mirrored top-bottom",
    5: "transposed",
    6: "turned 90° clockwise",
    7: "transversed",
    8: "turned 90° counter-clockwise",
}


def orient(arr: np.ndarray, orientation: int) -> np.ndarray:
    """The stored pixels ``(h, w, c)`` turned as a photo viewer shows them, following the
    EXIF/TIFF orientation tag (1-8; cameras set it instead of turning the pixels). The
    same as Pillow's ``ImageOps.exif_transpose``."""
    o = int(orientation or 1)
    if o == 2:
        arr = arr[:, ::-1]
    elif o == 3:
        arr = arr[::-1, ::-1]
    elif o == 4:
        arr = arr[::-1]
    elif o == 5:
        arr = arr.transpose(1, 0, 2)
    elif o == 6:
        arr = np.rot90(arr, -1)
    elif o == 7:
        arr = np.rot90(arr, 2).transpose(1, 0, 2)
    elif o == 8:
        arr = np.rot90(arr, 1)
    return np.ascontiguousarray(arr)


def _orientation_of(spec: oiio.ImageSpec) -> int:
    o = spec.get_int_attribute("Orientation", 1)
    return o if o in ORIENTATIONS else 1


# ----------------------------------------------------------------------------- reading


def set_max_image_mpx(mpx: float | None) -> None:
    """Set the largest image read (megapixels; None: :data:`DEFAULT_MAX_IMAGE_MPX`), from the
    config's ``discovery.max_image_mpx`` (the planning and every rule script set it)."""
    _limits["max_image_mpx"] = DEFAULT_MAX_IMAGE_MPX if mpx is None else float(mpx)


def check_image_size(path: Path, width: int, height: int, channels: int = 1, bytes_per_sample: int = 1) -> None:
    """Refuse an image whose header gives more than ``discovery.max_image_mpx`` megapixels,
    before decoding it (:class:`InputError` naming the file, its size and the fix)."""
    mpx, limit = width * height / 1e6, _limits["max_image_mpx"]
    if mpx > limit:
        raise InputError(
            f"{path}: its header says {width}x{height} px ({mpx:.0f} Mpx, {mpx * channels * bytes_per_sample:.0f} MB "
            f"decoded), more than discovery.max_image_mpx ({limit:g} Mpx): a corrupt file or a decompression bomb; "
            "re-export it from the original, or raise discovery.max_image_mpx in config/config.yaml if the images "
            "really are this large")


def _check_spec(path: Path, spec: oiio.ImageSpec) -> None:
    check_image_size(path, spec.width, spec.height, spec.nchannels, 2 if spec.format.basetype == oiio.UINT16 else 1)


def _read_config() -> oiio.ImageSpec:
    """The open hints of every image read: colour as stored ("oiio:UnassociatedAlpha"), so
    an RGBA photo's colour is not multiplied by its alpha (which is then dropped)."""
    cfg = oiio.ImageSpec()
    cfg.attribute("oiio:UnassociatedAlpha", 1)
    return cfg


#: What to do about a photo OpenImageIO cannot open (the end of :func:`_open`'s message).
PHOTO_FIX = "remove it from the folder or re-export it as BMP, PNG, JPEG or TIFF"


def _open(path: Path, fix: str = PHOTO_FIX) -> oiio.ImageInput:
    """The file open in OpenImageIO, whose header checks (a header that claims more pixels
    than the file can hold, more than ``limits:imagesize_MB`` or more than
    ``discovery.max_image_mpx``) run here; else an error naming the file, what OpenImageIO
    found and ``fix``."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file does not exist")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: file is empty (0 bytes); delete it or replace it with the photo")
    inp = oiio.ImageInput.open(str(path), _read_config())
    if inp is None:
        raise InputError(f"{path}: not a readable image ({oiio.geterror().strip() or 'unknown format'}); {fix}")
    try:
        _check_spec(path, inp.spec())
    except InputError:
        inp.close()
        raise
    return inp


def _seek(inp: oiio.ImageInput, path: Path, page: int) -> oiio.ImageSpec:
    """The spec of page ``page`` of an open image (checked like the first page's in :func:`_open`)."""
    if page:
        if not inp.seek_subimage(page, 0):
            raise InputError(f"{path}: has no page {page + 1}")
        _check_spec(path, inp.spec())
    return inp.spec()


def check_image_header(path: Path, fix: str = PHOTO_FIX) -> None:
    """The photo path's header checks (:func:`_open`) for a file read by another reader
    (a tomographic TIFF stack): an implausible header is an error naming the file.

    Parameters
    ----------
    path : Path
        An image file.
    fix : str
        What the message tells the user to do.
    """
    _open(path, fix).close()


def image_size_limit_mb() -> int:
    """The largest image an input's header may claim, MiB: OpenImageIO's
    ``limits:imagesize_MB`` (by default the machine's memory, at most 32 GiB), which every
    photo's header is checked against (:func:`_open`); the tomographic readers check their
    headers against it too (:func:`check_claimed_size`)."""
    return int(oiio.get_int_attribute("limits:imagesize_MB"))


def check_claimed_size(where, nbytes: int, claim: str, fix: str) -> None:
    """An error naming ``where`` when a header claims more than :func:`image_size_limit_mb`.

    Parameters
    ----------
    where : Path or str
        The file or folder (for the message).
    nbytes : int
        Bytes the header claims (the whole volume).
    claim : str
        What the header claims, in words (``"12 slices of 60000×60000 16-bit pixels"``).
    fix : str
        What the message tells the user to do.
    """
    limit = image_size_limit_mb()
    if nbytes > limit * 2**20:
        raise InputError(f"{where}: the header claims {claim} = {nbytes / 2**20:,.0f} MiB, more than the limit of "
                         f"{limit:,} MiB (OpenImageIO's limits:imagesize_MB, which photo headers are checked against); "
                         f"{fix}")


def _dtype_of(spec: oiio.ImageSpec, path: Path | None = None) -> str:
    base = spec.format.basetype
    if base == oiio.UINT8:
        return "uint8"
    if base == oiio.UINT16:
        return "uint16"
    kind = "signed integer" if base in (oiio.INT8, oiio.INT16, oiio.INT32) else "floating-point"
    raise InputError(
        f"{path}: {kind} pixels ({spec.format}) are not supported in a folder of photos (8- and 16-bit "
        "unsigned images); give the stack as a single multi-page TIFF, NIfTI or NRRD file, or a DICOM series "
        "folder, as raw_dir: those keep signed and float values"
    )


def image_info(path: Path, page: int = 0) -> ImageInfo:
    """Header information of an image (no pixel decoding)."""
    inp = _open(path)
    try:
        spec = _seek(inp, path, page)
        o = _orientation_of(spec)
        w, h = (spec.height, spec.width) if o >= 5 else (spec.width, spec.height)
        return ImageInfo(w, h, spec.nchannels, _dtype_of(spec, path), o)
    finally:
        inp.close()


def count_pages(path: Path) -> int:
    inp = _open(path)
    try:
        n = 1
        while inp.seek_subimage(n, 0):
            n += 1
        return n
    finally:
        inp.close()


def _bmp_rgb24_rows(data: np.ndarray) -> np.ndarray | None:
    """The pixel rows of an uncompressed 24-bit BMP (``BI_RGB``, a header of at least 40 bytes:
    BITMAPINFOHEADER or later) as a ``(h, w, 3)`` BGR view in file order, top row first
    after flipping a bottom-up file; None for any other BMP or one too short for its header."""
    if data.size < 54 or data[0] != 0x42 or data[1] != 0x4D:  # "BM"
        return None
    hdr = data[:54].tobytes()
    offset, dib = int.from_bytes(hdr[10:14], "little"), int.from_bytes(hdr[14:18], "little")
    width = int.from_bytes(hdr[18:22], "little", signed=True)
    height = int.from_bytes(hdr[22:26], "little", signed=True)
    planes, bpp = int.from_bytes(hdr[26:28], "little"), int.from_bytes(hdr[28:30], "little")
    compression = int.from_bytes(hdr[30:34], "little")
    if dib < 40 or planes != 1 or bpp != 24 or compression != 0 or width <= 0 or height == 0 or offset < 54:
        return None
    if width * abs(height) > _limits["max_image_mpx"] * 1e6:
        return None  # OpenImageIO refuses it, naming the limit
    h, stride = abs(height), (width * 3 + 3) // 4 * 4  # rows are padded to 4 bytes
    if data.size < offset + stride * h:
        return None
    rows = data[offset: offset + stride * h].reshape(h, stride)[:, : width * 3].reshape(h, width, 3)
    return rows[::-1] if height > 0 else rows  # a positive height: stored bottom-up


def _read_plain_bmp(path: Path) -> np.ndarray | None:
    """Decode a plain 24-bit RGB BMP (what grinding cameras write), or None.

    Uncompressed 24-bit files are read with one ``np.fromfile`` and their rows copied into
    an RGB array channel by channel (the rows flipped, BGR reordered): 1000x800 in 1.7 ms
    cache-hot, 2.2-4 ms over a stack of files on a loaded machine: 1.6-3.5x faster than
    Pillow 13's decoder (which decodes into its 4-byte pixels and copies those out again)
    and ~4x faster than OpenImageIO 3.2 (one thread), to the identical array.
    Other BMPs that Pillow reads as plain RGB (32-bit) take Pillow; anything else, and any
    file too short for its header, goes to OpenImageIO, which also makes the error
    messages."""
    try:
        rows = _bmp_rgb24_rows(np.fromfile(path, np.uint8))
        if rows is not None:
            out = np.empty(rows.shape, np.uint8)
            for c in range(3):
                out[:, :, c] = rows[:, :, 2 - c]
            return out
        with Image.open(path) as im:
            if im.width * im.height > _limits["max_image_mpx"] * 1e6:
                return None  # OpenImageIO refuses it (header only), naming the limit
            if im.format == "BMP" and im.mode == "RGB" and getattr(im, "n_frames", 1) == 1:
                arr = np.asarray(im)  # decodes; raises on truncated data
                if arr.shape == (im.height, im.width, 3) and arr.dtype == np.uint8:
                    return np.ascontiguousarray(arr)
    except Exception:  # noqa: BLE001 - anything odd: OpenImageIO reads it (and explains)
        return None
    return None


def read_image(path: Path, page: int = 0, keep_alpha: bool = False) -> np.ndarray:
    """Read one image as ``(height, width, channels)`` in its own bit depth (uint8 or
    uint16); see :func:`read_image_oiio`. Plain 24-bit BMPs take a faster decoder that
    gives the same array."""
    if page == 0 and Path(path).suffix.lower() == ".bmp" and Path(path).is_file():
        arr = _read_plain_bmp(Path(path))
        if arr is not None:
            return arr
    return read_image_oiio(path, page, keep_alpha)


def read_image_oiio(path: Path, page: int = 0, keep_alpha: bool = False) -> np.ndarray:
    """Read one image as ``(height, width, channels)`` in its own bit depth (uint8 or
    uint16). Alpha channels are dropped unless ``keep_alpha`` (then grey+alpha images have
    two channels, RGBA four); grey images have one channel. Colour is read as stored, never
    multiplied by alpha (RGB 200 with alpha 128 reads 200). An EXIF/TIFF orientation tag
    is honoured: the pixels come turned as a photo viewer shows them (:func:`orient`)."""
    inp = _open(path)
    try:
        spec = _seek(inp, path, page)
        dtype = _dtype_of(spec, path)
        data = inp.read_image(page, 0, 0, spec.nchannels, oiio.UINT8 if dtype == "uint8" else oiio.UINT16)
        if data is None or (hasattr(data, "size") and data.size == 0):
            raise InputError(
                f"{path}: the image data cannot be decoded ({oiio.geterror().strip()}); "
                "the file is probably truncated: copy it again from the camera"
            )
    finally:
        inp.close()
    arr = np.asarray(data)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    expected = (spec.height, spec.width)
    if arr.shape[:2] != expected:
        raise InputError(f"{path}: decoded size {arr.shape[:2]} differs from its header {expected}")
    if arr.shape[2] in (2, 4) and not keep_alpha:  # grey+alpha, RGBA: drop alpha
        arr = arr[:, :, : arr.shape[2] - 1]
    return orient(arr, _orientation_of(spec))


def read_slice(s: SliceFile) -> np.ndarray:
    return read_image(s.path, s.page)


# ----------------------------------------------------------------------------- writing


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block
    completes. A failed or killed job therefore never leaves a half-written output."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes the file private (0600); give it the usual permissions of a new file
        if tmp_path.is_file():
            os.chmod(tmp_path, 0o666 & ~_UMASK)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def json_default(o):
    """``json.dumps`` ``default`` for numpy scalars and arrays (and paths)."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def write_json(path: Path, obj, *, indent: int = 2, default=json_default) -> None:
    """Write ``obj`` as JSON (UTF-8, newline-terminated) atomically."""
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(json.dumps(obj, indent=indent, default=default) + "\n", encoding="utf-8")


def write_image(path: Path, image: np.ndarray, *, attributes: dict | None = None) -> None:
    """Write ``image`` (``(h, w)`` or ``(h, w, c)``, uint8 or uint16) atomically; the
    format follows the suffix. PNG and TIFF are lossless. Colour is written as given (an
    alpha channel is not divided out of it, the counterpart of :func:`read_image_oiio`)."""
    path = Path(path)
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"write_image expects uint8 or uint16, got {arr.dtype}")
    fmt = oiio.UINT8 if arr.dtype == np.uint8 else oiio.UINT16
    spec = oiio.ImageSpec(arr.shape[1], arr.shape[0], arr.shape[2], fmt)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    for key, value in (attributes or {}).items():
        spec.attribute(key, value)
    with atomic_path(path) as tmp:
        # OpenImageIO picks the writer from the file name: keep the real suffix.
        out = oiio.ImageOutput.create(path.suffix.lstrip(".") or "png")
        if out is None:
            raise OSError(f"{path}: no image writer for suffix {path.suffix!r}")
        if not out.open(str(tmp), spec):
            raise OSError(f"{path}: cannot write ({out.geterror()})")
        ok = out.write_image(np.ascontiguousarray(arr))
        out.close()
        if not ok:
            raise OSError(f"{path}: write failed ({out.geterror()})")


# ----------------------------------------------------------------------------- discovery


def is_hidden_or_system(p: Path) -> bool:
    return p.name.startswith(".") or p.name.lower() in SYSTEM_FILES


def slice_number(path: Path) -> int | None:
    """The slice number in a file name: the last run of digits in the stem."""
    nums = _NUMBER.findall(Path(path).stem)
    return int(nums[-1]) if nums else None


def discover_slices(
    raw_dir: Path,
    *,
    order: str = "ascending",
    allow_gaps: bool = False,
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
        ``ascending`` (the first slice has the lowest number) or ``descending``.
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
    for p in sorted(raw_dir.iterdir()):
        if not p.is_file():
            continue
        if is_hidden_or_system(p):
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


# ----------------------------------------------------------------------------- tomographic inputs

#: ``raw_dir`` files read as one tomographic volume by :mod:`grindstack.tomo` (a DICOM
#: series is a folder; a multi-page TIFF is tomographic when its pixels are signed or float).
NIFTI_SUFFIXES = (".nii", ".nii.gz")
NRRD_SUFFIXES = (".nrrd", ".nhdr")
TIFF_SUFFIXES = (".tif", ".tiff")


def is_dicom_file(path: Path) -> bool:
    """A DICOM Part 10 file: ``DICM`` after the 128-byte preamble.

    Parameters
    ----------
    path : Path
        Any file.
    """
    try:
        with open(path, "rb") as fh:
            fh.seek(128)
            return fh.read(4) == b"DICM"
    except OSError:
        return False


def visible_files(folder: Path) -> list[Path]:
    """The regular files of ``folder`` in name order, hidden and system files left out.

    Parameters
    ----------
    folder : Path
        A folder.
    """
    return sorted(p for p in Path(folder).iterdir() if p.is_file() and not is_hidden_or_system(p))


def is_signed_or_float(path: Path) -> bool:
    """Whether an image's pixels are signed integers or floating point (header only).

    Parameters
    ----------
    path : Path
        An image file (e.g. a multi-page TIFF).
    """
    inp = _open(path)
    try:
        base = inp.spec().format.basetype
    finally:
        inp.close()
    return base in (oiio.INT8, oiio.INT16, oiio.INT32, oiio.HALF, oiio.FLOAT, oiio.DOUBLE)


def tomo_kind(raw_dir: Path) -> str | None:
    """Which tomographic reader a ``raw_dir`` needs, or None for photographs.

    Parameters
    ----------
    raw_dir : Path
        The sheet's ``raw_dir``: a folder (photos, or a DICOM series when its first file is
        DICOM) or a single file (NIfTI ``.nii``/``.nii.gz``, NRRD ``.nrrd``/``.nhdr``, a
        multi-page TIFF).

    Returns
    -------
    str or None
        ``dicom``, ``nifti``, ``nrrd``, ``tiff`` (any multi-page TIFF: the caller decides with
        :func:`is_signed_or_float` whether it is read as photos or as a volume) or None.
    """
    p = Path(raw_dir)
    name = p.name.lower()
    if p.is_file():
        if name.endswith(NIFTI_SUFFIXES):
            return "nifti"
        if name.endswith(NRRD_SUFFIXES):
            return "nrrd"
        if name.endswith(TIFF_SUFFIXES):
            return "tiff"
        return None  # a single DICOM file is one slice: the series is its folder
    if p.is_dir():
        files = visible_files(p)
        if files and is_dicom_file(files[0]):
            return "dicom"
    return None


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


# ----------------------------------------------------------------------------- volumes


def _pixels_per_um(size_um: float) -> tuple[int, int]:
    """The TIFF resolution rational (pixels per µm) of a pixel size, exact for decimal
    sizes (a float 1/2000 would be stored as 2147484/4294967295, read back as 1999.9997)."""
    f = 1 / Fraction(str(float(size_um)))
    if f.numerator > 0xFFFFFFFF or f.denominator > 0xFFFFFFFF:
        f = f.limit_denominator(0xFFFFFFFF)
    return f.numerator, f.denominator


#: Volume types written: photographs' uint8/uint16, and tomography's int16 (HU) and float32.
VOLUME_DTYPES = (np.uint8, np.uint16, np.int16, np.float32)


def _check_volume(shape, dtype) -> None:
    if len(shape) != 3 or np.dtype(dtype) not in VOLUME_DTYPES:
        raise TypeError(f"volume must be 3-D uint8/uint16/int16/float32, got {tuple(shape)} {np.dtype(dtype)}")


def write_volume_tiff(path: Path, volume: np.ndarray, spacing_um_zyx: tuple[float, float, float], *,
                      window: tuple[float, float] | None = None, values: str | None = None) -> None:
    """Write a ``(z, y, x)`` volume as an ImageJ hyperstack TIFF that Fiji opens calibrated
    in microns (pixel width/height from the resolution tags, voxel depth from the ImageJ
    ``spacing``).

    Parameters
    ----------
    path : Path
        The TIFF (written atomically).
    volume : ndarray (z, y, x)
        uint8 or uint16 (photographs), int16 (CT in HU) or float32 (reconstructions).
    spacing_um_zyx : tuple of 3 float
        Voxel size, µm.
    window : (low, high), optional
        Display range in the volume's units (ImageJ ``min``/``max``: Fiji opens it so).
    values : str, optional
        The voxel values' units (e.g. ``HU``), stored as ImageJ metadata ``values``.
    """
    vol = np.ascontiguousarray(volume)
    _check_volume(vol.shape, vol.dtype)
    write_volume_tiff_pages(path, iter(vol), vol.shape, vol.dtype, spacing_um_zyx, window=window, values=values)


def write_volume_tiff_pages(path: Path, pages: Iterable[np.ndarray], shape: tuple[int, int, int], dtype,
                            spacing_um_zyx: tuple[float, float, float], *, window: tuple[float, float] | None = None,
                            values: str | None = None) -> None:
    """:func:`write_volume_tiff` from the volume's slices, one at a time (the same bytes; the
    volume is never held). Above 4 GB tifffile writes ImageJ's own large-stack layout (one
    IFD, the slices contiguous after it), which Fiji opens natively.

    Parameters
    ----------
    path : Path
        The TIFF (written atomically).
    pages : iterable of ndarray (y, x)
        The ``shape[0]`` slices in z order, each of ``dtype``.
    shape : (int, int, int)
        The volume's shape ``(z, y, x)``.
    dtype : numpy dtype
        One of :data:`VOLUME_DTYPES`.
    spacing_um_zyx, window, values :
        As for :func:`write_volume_tiff`.
    """
    _check_volume(shape, dtype)
    sz, sy, sx = (float(v) for v in spacing_um_zyx)
    metadata = {"spacing": sz, "unit": "micron", "axes": "ZYX"}
    if window is not None:
        metadata.update(min=float(window[0]), max=float(window[1]))
    if values is not None:
        metadata["values"] = str(values)
    with atomic_path(path) as tmp:
        tifffile.imwrite(
            tmp,
            (np.ascontiguousarray(p, dtype=dtype) for p in pages),
            shape=tuple(int(v) for v in shape),
            dtype=np.dtype(dtype),
            imagej=True,
            resolution=(_pixels_per_um(sx), _pixels_per_um(sy)),
            metadata=metadata,
        )


def read_volume_display(path: Path) -> tuple[tuple[float, float] | None, str | None]:
    """The display window and value units stored by :func:`write_volume_tiff`.

    Parameters
    ----------
    path : Path
        A volume TIFF.

    Returns
    -------
    (window, values)
        ``(low, high)`` or None, and the units (``HU``, ``grey``) or None (photographs'
        volumes store neither).
    """
    with tifffile.TiffFile(Path(path)) as tf:
        meta = tf.imagej_metadata or {}
    window = (float(meta["min"]), float(meta["max"])) if "min" in meta and "max" in meta else None
    values = str(meta["values"]) if "values" in meta else None
    return window, values


def read_volume_tiff(path: Path) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Read a volume TIFF written by :func:`write_volume_tiff` (or any ImageJ stack).
    Returns ``(volume_zyx, (sz, sy, sx) in µm)``."""
    path = Path(path)
    with tifffile.TiffFile(path) as tf:
        vol = tf.asarray()
        meta = tf.imagej_metadata or {}
        page = tf.pages[0]
        unit = str(meta.get("unit", "micron")).lower()
        scale = {"micron": 1.0, "um": 1.0, "µm": 1.0, "\\u00b5m": 1.0, "mm": 1000.0, "nm": 1e-3}.get(unit)
        if scale is None:
            raise InputError(f"{path}: unknown length unit {unit!r} in the ImageJ metadata")

        def res(tag):
            t = page.tags.get(tag)
            if t is None:
                return 1.0
            num, den = t.value
            return den / num if num else 1.0

        # TIFF stores resolution as a rational: round off its last-digit noise.
        sx, sy = round(res("XResolution") * scale, 6), round(res("YResolution") * scale, 6)
        sz = round(float(meta.get("spacing", 1.0)) * scale, 6)
    if vol.ndim == 2:
        vol = vol[None]
    return vol, (sz, sy, sx)


def write_volume_nrrd(path: Path, volume: np.ndarray, spacing_um_zyx: tuple[float, float, float]) -> None:
    """Write a ``(z, y, x)`` volume as NRRD for 3D Slicer: axes in x, y, z order, spacing
    in millimetres (Slicer's unit), gzip-compressed."""
    vol = np.ascontiguousarray(volume)
    write_volume_nrrd_planes(path, iter(vol), vol.shape, vol.dtype, spacing_um_zyx)


def _nrrd_header(shape: tuple[int, int, int], dtype, spacing_um_zyx) -> bytes:
    """The header :func:`write_volume_nrrd` writes, without pynrrd's time stamp (so that the
    same volume always gives the same bytes; provenance, with its time, is in the sidecar)."""
    sz, sy, sx = (float(v) / 1000.0 for v in spacing_um_zyx)
    header = {
        "space": "left-posterior-superior",
        "space directions": np.diag([sx, sy, sz]),
        "space origin": np.zeros(3),
        "space units": ["mm", "mm", "mm"],
        "kinds": ["domain", "domain", "domain"],
        "encoding": "gzip",
    }
    nz, ny, nx = (int(v) for v in shape)
    # pynrrd's own header fields (type, endian, dimension, sizes) from a zero-strided stand-in of
    # the (x, y, z) array: its shape and dtype are all they read
    stand_in = np.lib.stride_tricks.as_strided(np.zeros(1, dtype), shape=(nx, ny, nz), strides=(0, 0, 0))
    buf = io_module.BytesIO()
    nrrd.writer._write_header(buf, nrrd.writer._handle_header(stand_in, header, "F"))
    return re.sub(rb"\n# on [^\n]*\(GMT\)\.\n", b"\n", buf.getvalue(), count=1)


def write_volume_nrrd_planes(path: Path, planes: Iterable[np.ndarray], shape: tuple[int, int, int], dtype,
                             spacing_um_zyx: tuple[float, float, float]) -> None:
    """:func:`write_volume_nrrd` from the volume's slices, one at a time: pynrrd's header, then
    the slices (x fastest, then y, then z: the NRRD's Fortran order of ``(x, y, z)``) through one
    gzip stream at pynrrd's level 6. The bytes are those of the whole-array write: deflate's
    output does not depend on how its input is cut (checked by the tests).

    Parameters
    ----------
    path : Path
        The NRRD (written atomically).
    planes : iterable of ndarray (y, x)
        The ``shape[0]`` slices in z order.
    shape : (int, int, int)
        The volume's shape ``(z, y, x)``.
    dtype : numpy dtype
        The voxels' type.
    spacing_um_zyx : tuple of 3 float
        Voxel size, µm.
    """
    dtype = np.dtype(dtype)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(_nrrd_header(shape, dtype, spacing_um_zyx))
            gz = zlib.compressobj(6, zlib.DEFLATED, zlib.MAX_WBITS | 16)
            for plane in planes:
                fh.write(gz.compress(np.ascontiguousarray(plane, dtype=dtype).tobytes()))
            fh.write(gz.flush())


def read_volume_nrrd(path: Path) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Read an NRRD written by :func:`write_volume_nrrd`: ``(volume_zyx, spacing µm zyx)``."""
    data, header = nrrd.read(str(path), index_order="F")
    dirs = np.asarray(header["space directions"], dtype=float)
    sx, sy, sz = (float(np.linalg.norm(dirs[i])) * 1000.0 for i in range(3))
    return np.ascontiguousarray(np.transpose(data, (2, 1, 0))), (sz, sy, sx)


# ----------------------------------------------------------------------------- video


class Mp4Writer:
    """Write RGB uint8 frames to an MP4 (H.264, yuv420p) that plays in any browser.

    Frames must all have one size; odd widths/heights are padded by one pixel (black) so
    the size is even, as yuv420p requires. The file appears under its name only when
    :meth:`close` succeeds (atomic). Use as a context manager::

        with Mp4Writer(path, fps=12) as w:
            for frame in frames:
                w.write(frame)
    """

    def __init__(self, path: Path, fps: float = 12, quality_crf: int = 20):
        self.path = Path(path)
        self.fps = fps
        self.crf = quality_crf
        self.frames = 0
        self.size = None  # (width, height) after padding
        self._gen = None
        self._ctx = None
        self._tmp = None

    def __enter__(self):
        self._ctx = atomic_path(self.path)
        self._tmp = self._ctx.__enter__()
        return self

    def _start(self, h: int, w: int):
        self.size = (w + (w % 2), h + (h % 2))
        self._gen = imageio_ffmpeg.write_frames(
            str(self._tmp),
            self.size,
            fps=self.fps,
            codec="libx264",
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            macro_block_size=1,
            output_params=["-crf", str(self.crf), "-preset", "veryfast", "-movflags", "+faststart"],
            ffmpeg_log_level="error",
        )
        self._gen.send(None)

    def write(self, frame: np.ndarray) -> None:
        f = np.asarray(frame)
        if f.ndim == 2:
            f = np.repeat(f[:, :, None], 3, axis=2)
        if f.dtype != np.uint8:
            raise TypeError("Mp4Writer frames must be uint8 RGB")
        f = f[:, :, :3]
        if self._gen is None:
            self._start(*f.shape[:2])
        w, h = self.size
        if f.shape[:2] != (h, w):
            if f.shape[0] > h or f.shape[1] > w:
                raise ValueError(f"frame size {f.shape[1]}x{f.shape[0]} differs from the first frame's")
            pad = np.zeros((h, w, 3), np.uint8)
            pad[: f.shape[0], : f.shape[1]] = f
            f = pad
        self._gen.send(np.ascontiguousarray(f))
        self.frames += 1

    def __exit__(self, exc_type, exc, tb):
        if self._gen is not None:
            self._gen.close()
        if self.frames == 0 and exc_type is None:
            exc_type, exc = ValueError, ValueError(f"{self.path}: no frames written")
        self._ctx.__exit__(exc_type, exc, tb)
        if exc is not None and exc_type is ValueError and self.frames == 0:
            raise exc
        return False


def probe_mp4(path: Path) -> dict:
    """Decode an MP4 fully and return ``{"frames", "width", "height", "fps"}`` (tests use
    this to check videos decode with the stated frame count and size)."""
    gen = imageio_ffmpeg.read_frames(str(path))
    meta = gen.__next__()
    n = sum(1 for _ in gen)
    w, h = meta["size"]
    return {"frames": n, "width": int(w), "height": int(h), "fps": float(meta["fps"]), "pix_fmt": meta.get("pix_fmt")}


# ----------------------------------------------------------------------------- registered stacks


#: The columns of registration's ``transforms.tsv``, in order (:func:`write_transforms_tsv`).
TRANSFORM_COLUMNS = ("slice", "name", "file", "dx_px", "dy_px", "angle_deg", "residual_px", "method", "manual",
                     "dropped")


def write_transforms_tsv(path: Path, rows: list[dict]) -> None:
    """Write registration's transforms table (read back by :func:`registered_stack`): a
    header of ``TRANSFORM_COLUMNS``, floats with 6 decimals (``nan`` where a slice has none).

    Parameters
    ----------
    path : Path
        The ``transforms.tsv`` (written atomically).
    rows : list of dict
        One per slice, in stack order, keyed by ``TRANSFORM_COLUMNS``: the slice index, its
        name and photo, shifts ``dx_px``, ``dy_px`` and ``residual_px`` in px, ``angle_deg``
        in degrees, the method, and the ``manual`` and ``dropped`` flags (0/1).
    """
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write("\t".join(TRANSFORM_COLUMNS) + "\n")
            for r in rows:
                fh.write("\t".join(
                    f"{r[c]:.6f}" if isinstance(r[c], float) else str(r[c]) for c in TRANSFORM_COLUMNS
                ) + "\n")


def registered_stack(slices_dir: Path, transforms_tsv: Path) -> tuple[list[Path], list[str], list[int]]:
    """The registered stack in order, from registration's ``transforms.tsv``.

    Returns ``(paths, names, dropped_positions)``: the PNG of every kept slice in stack
    order, the names of all stack positions in order, and the 0-based stack positions
    that have no registered slice: slices dropped in registration, and numbers missing
    from the photos' numbering (``discovery.allow_gaps``), so the volume fills them from
    their neighbours and every slice keeps its true depth. Missing numbers are named
    ``<missing N>`` (no file or mask can have that name).
    """
    slices_dir = Path(slices_dir)
    with open(transforms_tsv, encoding="utf-8", newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    numbers = [slice_number(Path(r["name"])) for r in rows]
    steps = {b - a for a, b in zip(numbers, numbers[1:], strict=False)} if None not in numbers else {0}
    gaps = len(rows) > 1 and (all(d > 0 for d in steps) or all(d < 0 for d in steps)) and steps != {1} and steps != {-1}
    paths, names, dropped = [], [], []
    for i, row in enumerate(rows):
        if gaps and i:
            for missing in range(1, abs(numbers[i] - numbers[i - 1])):
                n = numbers[i - 1] + missing * (1 if numbers[i] > numbers[i - 1] else -1)
                dropped.append(len(names))
                names.append(f"<missing {n}>")
        pos = len(names)
        names.append(row["name"])
        if str(row.get("dropped", "0")).strip().lower() in ("1", "true"):
            dropped.append(pos)
            continue
        p = slices_dir / f"{row['name']}.png"
        if not p.is_file():
            raise InputError(f"{p}: registered slice missing; rerun the register rule for this specimen")
        paths.append(p)
    return paths, names, dropped


def fill_positions(n_total: int, dropped_positions: Sequence[int]) -> list[tuple[int, int | None, int | None]]:
    """For each stack position, where its data comes from.

    Parameters
    ----------
    n_total : int
        Positions in the full stack (kept and dropped slices).
    dropped_positions : sequence of int
        0-based positions of the slices registration dropped.

    Returns
    -------
    list of (int, int or None, int or None)
        ``(position, kept_index_below, kept_index_above)``: for kept slices both are the
        slice's own index in the kept list; for dropped ones the nearest kept neighbours
        below and above (``None`` at the ends of the stack).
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
