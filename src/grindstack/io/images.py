"""Image files: the slice and header types, the input error, and reading photos (OpenImageIO,
with a fast path for plain 24-bit BMPs), with the header checks that refuse a corrupt file or a
decompression bomb before decoding it.
"""

from __future__ import annotations

import mmap
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
from PIL import Image

#: the largest image read (megapixels, width x height from its header; config key
#: ``discovery.max_image_mpx``, set by :func:`set_max_image_mpx`): a bigger one is refused before
#: it is decoded. A corrupt header or a decompression bomb (a 30000x30000 1-bit PNG is 110 KB on
#: disk and 900 MB decoded) would otherwise fill the memory before any error. Importing
#: :mod:`grindstack.params` sets the schema's default; the planning and every rule script the config's.
_limits: dict[str, float] = {}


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


def set_max_image_mpx(mpx: float) -> None:
    """Set the largest image read (megapixels), the config's ``discovery.max_image_mpx`` (the
    planning and every rule script set it; importing :mod:`grindstack.params` sets the default)."""
    _limits["max_image_mpx"] = float(mpx)


def _max_image_mpx(path: Path | None = None) -> float:
    """The largest image read, megapixels (:func:`set_max_image_mpx`); ``path``: the image
    about to be read, named in the error."""
    if "max_image_mpx" not in _limits:
        raise InputError(f"{path or 'an image'}: no largest image size is set to read it against: import "
                         "grindstack.params first (it sets the default of discovery.max_image_mpx) or call "
                         "grindstack.io.set_max_image_mpx(<megapixels>)")
    return _limits["max_image_mpx"]


def check_image_size(path: Path, width: int, height: int, channels: int = 1, bytes_per_sample: int = 1) -> None:
    """Refuse an image whose header gives more than ``discovery.max_image_mpx`` megapixels,
    before decoding it (:class:`InputError` naming the file, its size and the fix)."""
    mpx, limit = width * height / 1e6, _max_image_mpx(path)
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
    if width * abs(height) > _max_image_mpx() * 1e6:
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
            if im.width * im.height > _max_image_mpx(path) * 1e6:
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


def read_slice_view(s: SliceFile) -> np.ndarray:
    """The photo of slice ``s`` with the values of :func:`read_slice`, but for a plain 24-bit
    BMP a read-only view of the file, memory-mapped (rows and channels in file order, behind
    negative strides), instead of a copy: for readers that use part of the pixels (the
    fiducial fit reads an average-down and two strips), which then skip reading the file
    into memory and copying every pixel into RGB order (~2 ms a 1000x800 photo). The file
    must not change while the view is in use. Anything else: :func:`read_slice`."""
    if s.page == 0 and Path(s.path).suffix.lower() == ".bmp" and Path(s.path).is_file():
        try:
            with open(s.path, "rb") as fh:
                mapped = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)  # outlives the file object
            rows = _bmp_rgb24_rows(np.frombuffer(mapped, np.uint8))  # read-only, as the map
        except (OSError, ValueError):  # unreadable, or empty (nothing to map)
            rows = None
        if rows is not None:
            return rows[:, :, ::-1]
    return read_slice(s)


def read_slice(s: SliceFile) -> np.ndarray:
    return read_image(s.path, s.page)
