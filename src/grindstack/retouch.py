"""Retouch masks: per-slice paintings that correct the volume before meshing.

Masks are **user data**: the workflow reads them and never writes, moves or deletes them.

Where they live
---------------
``retouch/{specimen}/{slice name}.png`` (the retouch ``dir`` of the config), one image per
slice that needs a correction, named exactly like the registered slice
``results/{specimen}/registered/slices/{slice name}.png`` and at exactly its (cropped)
size. Any lossless format OpenImageIO reads works: PNG, TIFF or BMP (JPEG is refused: it
smears the colours). Sub-folders (e.g. the mask folders of dissections) and hidden files
are skipped. Slices without a mask are untouched.

Colour convention
-----------------
Each pixel of a mask is classified by its 8-bit colour (16-bit masks are scaled down):

* **red** (r >= 200, g <= 60, b <= 60) = **erase**: force matrix. Use it on stray grains,
  cracks, structures seen through translucent calcite. The voxels are set to the
  volume's background level (0, the darkest grey after inversion).
* **green** (g >= 200, r <= 60, b <= 60) = **brighten**: force fossil. Use it on parts of
  the fossil that are lost in a reduction halo. The voxels are set to the maximum of the
  data type (255 / 65535) or a configured fossil level.
* **black** (all channels <= 60), **white** (all >= 200) and **transparent** (alpha below
  50 %) = untouched.
* any **other colour** = untouched, but a warning names the file and the pixel count (an
  anti-aliased brush edge gives a few; thousands mean the mask is not what you think).
* an **object's colour** (``segment.objects`` of a trained specimen, ``{name: "#RRGGBB"}``):
  each channel within :data:`OBJECT_TOLERANCE` of it (the tolerance of red and green) and none
  of the colours above = a training sample of that object (:func:`load_strokes`), forced
  into that object's volume (255) and out of every other class's (0), as red and green are
  (:meth:`KeyMasks.objects`).

How to paint one
----------------
Run the workflow up to the threshold stage: ``results/{specimen}/retouch_templates/``
then holds a paint-ready template per slice (the registered slice with the region above
the threshold tinted blue and outlined in yellow). Open a template in GIMP/Krita/Fiji, add a
new transparent layer, paint red/green on it with a hard (non anti-aliased) brush, hide or
delete the template layer and export the paint layer alone as
``retouch/{specimen}/{slice name}.png``. Do not export the template with its photograph:
the photo's colours count as "other colours".

Masks are applied to the inverted grey slice (fossil bright) at the registered
resolution, before background flattening and xy/z averaging (and once more after
flattening, so that erased voxels are exactly background and brightened ones exactly the
fossil level).

Key-slice interpolation
-----------------------
With ``interpolate`` on (``retouch.interpolate`` for the specimen's folder, ``interpolate:
true`` in a dissection's entry for its folder), the masks of a folder are **key slices**: a
slice between two keys that has no mask of its own gets one interpolated from the two
(:mod:`grindstack.interpolate`, red and green separately, :class:`KeyMasks`). A slice with
its own mask is a key and keeps it as painted; slices before the first key or after the last
get nothing. The interpolated masks are computed in the volume job; nothing is written
into the mask folder.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from grindstack.imaging import flatten_background, read_threshold, resolve_modality, to_grey
from grindstack.imaging import invert as invert_grey
from grindstack.interpolate import mask_at, prepare_pair
from grindstack.io import MASK_SUFFIXES, InputError, is_hidden_or_system, read_image, write_image
from grindstack.params import RetouchParams, VolumeParams
from grindstack.video import apply_levels, sample_indices, stack_levels

__all__ = ["OBJECT_TOLERANCE", "KeyMasks", "apply_mask", "check_object_colours", "find_masks", "load_mask",
           "load_strokes", "object_pixels", "write_templates"]

_VOLUME, _RETOUCH = VolumeParams(), RetouchParams()  # the defaults: the config schema's

LOSSY_SUFFIXES = {".jpg", ".jpeg"}

#: colour classification thresholds (8-bit)
STRONG = 200
WEAK = 60
#: an object's stroke colour matches a pixel when every channel lies within this of it (8-bit; the
#: tolerance of red and green: a channel of 255 matches from STRONG up)
OBJECT_TOLERANCE = 255 - STRONG

_LOG = logging.getLogger("grindstack.retouch")


def _names_hint(slice_names: list[str]) -> str:
    names = list(slice_names)
    if not names:
        return "(the stack has no slices)"
    if len(names) <= 4:
        return ", ".join(names)
    return f"{names[0]}, {names[1]}, …, {names[-1]} ({len(names)} slices)"


def classify_mask_pixels(image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Classify the pixels of a mask image by the colour convention of this module.

    Parameters
    ----------
    image : ndarray, ``(h, w, c)`` uint8/uint16
        ``c`` = 1 (grey), 2 (grey + alpha), 3 (RGB) or 4 (RGBA).

    Returns
    -------
    erase, brighten, unknown : bool arrays ``(h, w)``
        Red, green, and "other colour" pixels (black, white and transparent are none of them).
    """
    return _classify(*_rgb_opaque(image))


def _classify(r: np.ndarray, g: np.ndarray, b: np.ndarray, opaque: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`classify_mask_pixels` of a mask's channels and opaque pixels (:func:`_rgb_opaque`)."""
    erase = opaque & (r >= STRONG) & (g <= WEAK) & (b <= WEAK)
    brighten = opaque & (g >= STRONG) & (r <= WEAK) & (b <= WEAK)
    black = (r <= WEAK) & (g <= WEAK) & (b <= WEAK)
    white = (r >= STRONG) & (g >= STRONG) & (b >= STRONG)
    unknown = opaque & ~(erase | brighten | black | white)
    return erase, brighten, unknown


def _rgb_opaque(image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A mask image's 8-bit red, green and blue (int16 ``(h, w)``) and its opaque pixels."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise TypeError(f"mask images must be uint8 or uint16, got {img.dtype}")
    c = img.shape[2]
    if c in (1, 2):
        rgb = np.repeat(img[:, :, :1], 3, axis=2)
    else:
        rgb = img[:, :, :3]
    opaque = np.ones(img.shape[:2], bool)
    if c in (2, 4):
        alpha = img[:, :, -1]
        opaque = alpha >= 128  # colour as stored (grindstack.io reads it un-premultiplied)
    r, g, b = (rgb[:, :, i].astype(np.int16) for i in range(3))
    return r, g, b, opaque


def check_object_colours(objects: dict[str, str], where: str) -> dict[str, tuple[int, int, int]]:
    """The stroke colours of ``segment.objects`` (``{name: "#RRGGBB"}``) as 8-bit RGB, checked:
    each must be "another colour" of the convention (not red, green, black or white, which
    have their own meaning) and any two must differ by more than ``2 * OBJECT_TOLERANCE`` in
    a channel (else a pixel could match both).

    Raises
    ------
    InputError
        A colour that is not ``#RRGGBB``, one of the convention's, or too close to another's;
        the message names ``where`` and the fix.
    """
    out: dict[str, tuple[int, int, int]] = {}
    for name, colour in objects.items():
        text = str(colour).strip()
        if len(text) != 7 or text[0] != "#" or any(ch not in "0123456789abcdefABCDEF" for ch in text[1:]):
            raise InputError(f"{where}: segment.objects {name!r}: colour {colour!r} is not #RRGGBB")
        rgb = tuple(int(text[i:i + 2], 16) for i in (1, 3, 5))
        if not classify_mask_pixels(np.array([[rgb]], np.uint8))[2].all():
            raise InputError(f"{where}: segment.objects {name!r}: {text} reads as red (matrix), green (fossil), "
                             f"black or white in a retouch mask (red: r >= {STRONG}, g and b <= {WEAK}; green alike; "
                             f"black: all <= {WEAK}; white: all >= {STRONG}); choose another colour, e.g. #0000FF")
        for other, orgb in out.items():
            if max(abs(a - b) for a, b in zip(rgb, orgb, strict=True)) <= 2 * OBJECT_TOLERANCE:
                raise InputError(f"{where}: segment.objects {name!r} ({text}) and {other!r} have colours closer than "
                                 f"{2 * OBJECT_TOLERANCE + 1} in every channel: a brush edge could match both; make "
                                 "them differ more in one channel (e.g. #0000FF and #FF00FF)")
        out[name] = rgb
    return out


def object_pixels(image: np.ndarray, colours: dict[str, tuple[int, int, int]]) -> dict[str, np.ndarray]:
    """The pixels of a mask image painted in each object's colour (:func:`check_object_colours`):
    every channel within :data:`OBJECT_TOLERANCE`, among the "other colour" pixels of
    :func:`classify_mask_pixels` (red, green, black, white and transparent stay theirs)."""
    rgbo = _rgb_opaque(image)
    return _object_pixels(rgbo, _classify(*rgbo)[2], colours)


def _object_pixels(rgbo: tuple, unknown: np.ndarray, colours: dict[str, tuple[int, int, int]]
                   ) -> dict[str, np.ndarray]:
    """:func:`object_pixels` of a mask's channels (:func:`_rgb_opaque`) and its "other colour"
    pixels (:func:`_classify`), each computed once by the caller."""
    r, g, b, _ = rgbo
    return {name: unknown & (np.abs(r - cr) <= OBJECT_TOLERANCE) & (np.abs(g - cg) <= OBJECT_TOLERANCE)
            & (np.abs(b - cb) <= OBJECT_TOLERANCE) for name, (cr, cg, cb) in colours.items()}


def _read_mask(path: Path, expected_hw: tuple[int, int]) -> np.ndarray:
    """A mask image read and its size checked (see :func:`load_mask`)."""
    path = Path(path)
    try:
        img = read_image(path, keep_alpha=True)
    except InputError as e:
        raise InputError(f"retouch mask {e}; fix or delete the mask") from None
    except Exception as e:  # noqa: BLE001 - any decoder failure is the file's fault
        raise InputError(f"retouch mask {path}: cannot be read ({e}); fix or delete the mask") from None
    h, w = int(expected_hw[0]), int(expected_hw[1])
    if img.shape[:2] != (h, w):
        raise InputError(
            f"retouch mask {path}: is {img.shape[1]}x{img.shape[0]} px but the registered slice is "
            f"{w}x{h} px (width x height); paint masks on the templates in "
            "results/<specimen>/retouch_templates/ (they have the registered size)"
        )
    return img


def load_strokes(path: Path, expected_hw: tuple[int, int], colours: dict[str, tuple[int, int, int]]
                 ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], int]:
    """Read one retouch mask with the objects' strokes: ``(erase, brighten, {object: pixels},
    other pixels)`` (:func:`load_mask`, :func:`object_pixels`; the object pixels are not
    counted among the others)."""
    rgbo = _rgb_opaque(_read_mask(path, expected_hw))
    erase, brighten, unknown = _classify(*rgbo)
    objects = _object_pixels(rgbo, unknown, colours)
    for m in objects.values():
        unknown &= ~m
    return erase, brighten, objects, int(unknown.sum())


def load_mask(path: Path, expected_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, int]:
    """Read one retouch mask.

    Parameters
    ----------
    path : Path
        The mask image (PNG/TIFF/BMP).
    expected_hw : (int, int)
        Size ``(height, width)`` in px of the registered slice it belongs to.

    Returns
    -------
    erase : bool ndarray ``(h, w)``
        Red pixels (force matrix / background).
    brighten : bool ndarray ``(h, w)``
        Green pixels (force fossil).
    unknown_pixels : int
        Number of pixels of any other colour (ignored; the caller warns).

    Raises
    ------
    InputError
        The file is unreadable/empty (names it) or its size differs from ``expected_hw``
        (names both sizes).
    """
    erase, brighten, unknown = classify_mask_pixels(_read_mask(path, expected_hw))
    return erase, brighten, int(unknown.sum())


def _mask_files(mask_dir: Path, log: logging.Logger) -> Iterator[Path]:
    """The mask images of a mask folder, in name order, one at a time: sub-folders and
    hidden/system files are skipped, files of other formats ignored with a warning; a JPEG
    is refused (when it is reached, so errors come in name order)."""
    for p in sorted(mask_dir.iterdir()):
        if p.is_dir():
            continue
        if is_hidden_or_system(p):
            log.info("retouch: skipping hidden/system file %s", p)
            continue
        suffix = p.suffix.lower()
        if suffix in LOSSY_SUFFIXES:
            raise InputError(
                f"retouch mask {p}: JPEG is lossy and smears the mask colours; save it as PNG"
            )
        if suffix not in MASK_SUFFIXES:
            log.warning("retouch: ignoring %s (not a PNG/TIFF/BMP mask)", p)
            continue
        yield p


def _mask_slice_name(path: Path, known: set[str], found: dict[str, Path], slice_names: list[str]) -> str:
    """The registered slice a mask belongs to (its file stem), refused where there is no such
    slice or where ``found`` already holds a mask for it."""
    name = path.stem
    if name not in known:
        raise InputError(
            f"retouch mask {path}: there is no registered slice named {name!r}; masks must be named "
            f"like the registered slices: {_names_hint(slice_names)} (plus .png)"
        )
    if name in found:
        raise InputError(
            f"retouch masks {found[name]} and {path}: two masks for slice {name!r}; keep one"
        )
    return name


def _check_mask_image(path: Path, expected_hw: tuple[int, int], log: logging.Logger, colours=None) -> None:
    """Read a mask once (see :func:`load_mask`) and warn about its pixels of unknown colours
    (with objects' ``colours``: of none of them either)."""
    unknown = load_strokes(path, expected_hw, colours or {})[3]
    if unknown:
        objects = f"an object's colour ({', '.join(colours)}), " if colours else ""
        log.warning("retouch mask %s: %d pixels are neither red (erase), green (brighten), %sblack, white nor "
                    "transparent; they are ignored", path, unknown, objects)


def find_masks(
    mask_dir: Path,
    slice_names: list[str],
    expected_hw: tuple[int, int],
    *,
    log: logging.Logger | None = None,
    only=None,
    colours: dict[str, tuple[int, int, int]] | None = None,
) -> dict[str, Path]:
    """Find and validate every retouch mask of a specimen (or dissection) before any work.

    Parameters
    ----------
    mask_dir : Path
        ``retouch/{specimen}`` (or a dissection's mask folder). Missing = no masks.
    slice_names : list of str
        Names of the registered slices (file stems), in stack order.
    expected_hw : (int, int)
        Registered slice size ``(height, width)`` in px.
    log : logging.Logger, optional
        Receives a warning for each mask with pixels of unknown colours.
    only : collection of path, optional
        The masks a job reads (a volume slab's): every file of the folder has its name
        checked, but only these are read, checked and returned. Default: all.
    colours : dict, optional
        The objects' stroke colours (:func:`check_object_colours`): their pixels are no
        "unknown colour" to warn about.

    Returns
    -------
    dict
        ``{slice name: mask path}``.

    Raises
    ------
    InputError
        A mask for a slice name that does not exist (names the file and shows how slice
        names look), a JPEG mask, two masks for one slice, a mask of the wrong size or an
        unreadable mask (names the file).
    """
    log = log or _LOG
    mask_dir = Path(mask_dir)
    if not mask_dir.is_dir():
        return {}
    known = set(slice_names)
    wanted = None if only is None else {Path(q).resolve() for q in only}
    found: dict[str, Path] = {}  # every mask (the names check)
    read: dict[str, Path] = {}  # the job's own, read and checked
    for p in _mask_files(mask_dir, log):
        name = _mask_slice_name(p, known, found, slice_names)
        found[name] = p
        if wanted is None or p.resolve() in wanted:
            _check_mask_image(p, expected_hw, log, colours)
            read[name] = p
    return read


class KeyMasks:
    """The masks of one folder as key slices: each slice's own mask, or (``interpolate``) the
    mask interpolated between its nearest keys, red (erase) and green (brighten) separately.

    Parameters
    ----------
    masks : dict
        ``{slice name: mask path}`` (:func:`find_masks`): the key slices. For a job that
        builds part of the stack, they must include the nearest key on each side of it.
    positions : dict
        ``{slice name: stack position}`` of every slice that may be asked for (the keys' too).
    hw : (int, int)
        The registered slice size ``(height, width)``, px.
    interpolate : bool
        Off: a slice without a mask gets none.
    log : logging.Logger, optional
        Gets a line per pair of keys: its pieces matched, and those that end or start between them.
    """

    def __init__(self, masks: dict[str, Path], positions: dict[str, int], hw: tuple[int, int], *,
                 interpolate: bool = _RETOUCH.interpolate, log: logging.Logger | None = None):
        self.masks, self.positions, self.hw, self.interpolate = dict(masks), dict(positions), hw, interpolate
        self.log = log or _LOG
        self._keys = sorted((positions[n], n) for n in self.masks if n in positions)
        self._pair: tuple[tuple[str, str], tuple] | None = None

    def interval(self, name: str) -> tuple[str, str] | None:
        """The key slices around a slice without a mask (None: it is a key, lies outside the
        keys, or interpolation is off)."""
        if not self.interpolate or name in self.masks or name not in self.positions:
            return None
        p = self.positions[name]
        before = [n for q, n in self._keys if q < p]
        after = [n for q, n in self._keys if q > p]
        return (before[-1], after[0]) if before and after else None

    def _prepared(self, lo: str, hi: str) -> tuple:
        if self._pair is None or self._pair[0] != (lo, hi):  # one pair at a time: slices come in order
            (ea, ba, _), (eb, bb, _) = load_mask(self.masks[lo], self.hw), load_mask(self.masks[hi], self.hw)
            self._pair = ((lo, hi), (prepare_pair(ea, eb), prepare_pair(ba, bb)))
            for colour, pair in zip(("red", "green"), self._pair[1], strict=True):
                c = pair.counts()
                if sum(c.values()):
                    self.log.info(
                        "key masks %s and %s, %s: %d pieces carried between them, %d end and %d start between "
                        "them (no partner within reach: they shrink to nothing at the middle slice; paint a key "
                        "in between where a piece moves far)", self.masks[lo], self.masks[hi], colour,
                        c["matched"], c["ends"], c["starts"])
        return self._pair[1]

    def layer(self, name: str) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """``(erase, brighten, interpolated)`` of a slice, or None where it gets no mask."""
        if name in self.masks:
            erase, brighten, _ = load_mask(self.masks[name], self.hw)
            return erase, brighten, False
        between = self.interval(name)
        if between is None:
            return None
        lo, hi = between
        t = (self.positions[name] - self.positions[lo]) / (self.positions[hi] - self.positions[lo])
        erase, brighten = self._prepared(lo, hi)
        return mask_at(erase, t), mask_at(brighten, t), True

    def objects(self, name: str, colours: dict[str, tuple[int, int, int]]) -> dict[str, np.ndarray]:
        """The strokes of each object of ``colours`` (:func:`check_object_colours`) on a slice:
        those of its own mask (:func:`load_strokes`); none on a slice without one (objects'
        strokes are not interpolated)."""
        if not colours or name not in self.masks:
            return {}
        return load_strokes(self.masks[name], self.hw, colours)[2]


def apply_mask(
    grey_slice: np.ndarray,
    erase: np.ndarray | None,
    brighten: np.ndarray | None,
    *,
    background: int = 0,
    fossil_level: int | None = None,
) -> np.ndarray:
    """Apply a retouch mask to an (inverted, fossil-bright) grey slice.

    Parameters
    ----------
    grey_slice : ndarray ``(h, w)``, uint8/uint16
    erase, brighten : bool ndarray ``(h, w)`` or None
    background : int
        Grey level of erased pixels (0 = darkest = matrix after inversion).
    fossil_level : int, optional
        Grey level of brightened pixels; default the maximum of the dtype.

    Returns
    -------
    ndarray
        A copy with ``erase`` pixels at ``background`` and ``brighten`` pixels at
        ``fossil_level`` (brighten wins where both are set).
    """
    out = np.array(grey_slice, copy=True)
    if fossil_level is None:
        fossil_level = np.iinfo(out.dtype).max if out.dtype.kind in "ui" else 1.0
    if erase is not None:
        out[erase] = background
    if brighten is not None:
        out[brighten] = fossil_level
    return out


def to_display_rgb(img: np.ndarray) -> np.ndarray:
    """An image as 8-bit RGB for display (16-bit scaled down, grey repeated)."""
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.dtype == np.uint16:
        a = (a >> 8).astype(np.uint8)
    if a.shape[2] < 3:
        a = np.repeat(a[:, :, :1], 3, axis=2)
    return np.ascontiguousarray(a[:, :, :3].astype(np.uint8))


def template_image(
    rgb: np.ndarray,
    above: np.ndarray,
    *,
    tint_rgb: tuple[int, int, int] = (40, 120, 255),
    tint_alpha: float = 0.35,
    outline_rgb: tuple[int, int, int] = (255, 230, 0),
    marks: tuple[np.ndarray, np.ndarray, bool] | None = None,
    objects: dict[str, tuple[np.ndarray, tuple[int, int, int]]] | None = None,
) -> np.ndarray:
    """The paint-ready template of one slice: ``rgb`` with the above-threshold region
    ``above`` tinted (blue) and outlined (yellow, 1 px inner boundary). Neither colour is
    a mask colour.

    Parameters
    ----------
    rgb : ndarray ``(h, w)`` or ``(h, w, c)``
        The registered slice (as :func:`to_display_rgb` takes it).
    above : bool ndarray ``(h, w)``
        Its above-threshold region.
    tint_rgb, outline_rgb : (int, int, int)
        8-bit colours of the tint and of the outline.
    tint_alpha : float
        Opacity of the tint (0..1).
    marks : (erase, brighten, interpolated), optional
        The slice's masks, outlined (:func:`draw_mask_outlines`); default none.
    objects : dict, optional
        ``{object: (its strokes, its colour)}`` of ``segment.objects`` on the slice, each outlined
        in a lighter shade of its colour (halfway to white: not the colour itself); default none.
    """
    out = to_display_rgb(rgb).astype(np.float32)
    tint = np.asarray(tint_rgb, np.float32)
    out[above] = (1 - tint_alpha) * out[above] + tint_alpha * tint
    out[_inner_boundary(above)] = outline_rgb
    if marks is not None:
        draw_mask_outlines(out, *marks)
    for pixels, colour in (objects or {}).values():
        out[_inner_boundary(pixels)] = [(c + 255) / 2.0 for c in colour]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


#: outline colours of the masks on a template: erase (red) masks in magenta, brighten (green)
#: ones in cyan (neither is a mask colour): solid on key slices, dashed where interpolated
ERASE_OUTLINE = (255, 0, 255)
BRIGHTEN_OUTLINE = (0, 255, 255)


def draw_mask_outlines(out: np.ndarray, erase: np.ndarray, brighten: np.ndarray, interpolated: bool) -> None:
    """Outline a slice's masks on its template ``out`` (float RGB, changed in place): the erase
    mask in :data:`ERASE_OUTLINE`, the brighten mask in :data:`BRIGHTEN_OUTLINE`; dashed
    (3 px on, 3 px off) where the masks are ``interpolated``, solid on a key slice."""
    h, w = out.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    dash = (yy // 3 + xx // 3) % 2 == 0 if interpolated else np.ones((h, w), bool)  # 3 px on, 3 off
    for mask, colour in ((erase, ERASE_OUTLINE), (brighten, BRIGHTEN_OUTLINE)):
        out[_inner_boundary(mask) & dash] = colour


def _inner_boundary(mask: np.ndarray) -> np.ndarray:
    """The 1 px inner boundary of a mask (``skimage.segmentation.find_boundaries``, mode inner)."""
    # imported here, not at the top: it loads skimage.morphology and scipy.spatial (~0.3 s),
    # only the retouch templates draw outlines, and every volume slab job and the workflow's
    # planning import this module (for find_masks and check_object_colours)
    from skimage.segmentation import find_boundaries

    return find_boundaries(mask, mode="inner")


def _template_folder(out_dir: Path) -> Path:
    """The templates' folder, made if missing; refused where it is the user's
    ``retouch/<specimen>`` folder (masks are user data)."""
    out_dir = Path(out_dir)
    if out_dir.resolve().parts and "retouch" in out_dir.resolve().parts[-2:-1]:
        # results/<specimen>/retouch_templates is fine; retouch/<specimen> is user data
        raise InputError(f"{out_dir}: templates must not be written into the user's retouch folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir


def _display_levels(slice_paths: list[Path]):
    """The slice video's stack-wide level stretch ``(low, high)`` for a 16-bit stack (CT
    rarely uses the full range: without it the templates are black); None for 8-bit."""
    if not slice_paths or read_image(slice_paths[0]).dtype == np.uint8:
        return None
    return stack_levels([read_image(slice_paths[i]) for i in sample_indices(len(slice_paths))])


def display_image(img: np.ndarray, levels) -> np.ndarray:
    """A registered slice as shown on its template: as it is, or (``levels`` from
    :func:`grindstack.video.stack_levels`) stretched to 8 bits."""
    if levels is None:
        return img
    return np.rint(apply_levels(img, *levels) * 255).astype(np.uint8)


def above_threshold(img: np.ndarray, threshold: float, *, channel=_VOLUME.channel, invert: bool = True,
                    flatten_sigma_px: float = 0) -> np.ndarray:
    """Where a registered slice lies above the volume's threshold, as the volume sees it.

    Parameters
    ----------
    img : ndarray ``(h, w)`` or ``(h, w, c)``
        A registered slice.
    threshold : float
        Grey level of the (inverted, flattened) volume (``threshold.json``).
    channel : str or sequence of float
        Grey conversion (:func:`grindstack.imaging.to_grey`).
    invert : bool
        Invert the grey (fossil dark in the photos, bright in the volume).
    flatten_sigma_px : float
        Background flattening scale in px (0 = none; :func:`grindstack.imaging.flatten_background`).

    Returns
    -------
    bool ndarray ``(h, w)``
    """
    grey = to_grey(img, channel)
    if invert:
        grey = invert_grey(grey)
    if flatten_sigma_px:
        grey = flatten_background(grey, flatten_sigma_px)
    return grey > threshold


def write_templates(
    slice_paths: list[Path],
    threshold_json: Path,
    out_dir: Path,
    *,
    channel=_VOLUME.channel,
    invert: bool = True,
    flatten_sigma_px: float = 0,
    log: logging.Logger | None = None,
    keys: KeyMasks | None = None,
    colours: dict[str, tuple[int, int, int]] | None = None,
) -> None:
    """Write a paint-ready retouch template per registered slice.

    Parameters
    ----------
    slice_paths : list of Path
        Registered (cropped) slices, in stack order.
    threshold_json : Path
        ``threshold.json`` of :func:`grindstack.volume.choose_threshold` (its ``threshold``
        is a grey level of the inverted volume).
    out_dir : Path
        Output folder (under ``results/``; never the user's ``retouch/`` folder). Gets
        ``{name}.png`` per slice, at the exact registered size (8-bit RGB; 16-bit stacks
        are shown with the slice video's stack-wide level stretch).
    channel, invert, flatten_sigma_px
        As for the volume, so that the outlined region is the one the mesh will show (the
        volume's average-down is not reproduced: templates are at the registered size).
    keys : KeyMasks, optional
        The specimen's masks as key slices (with ``interpolate`` on): each template shows its
        slice's masks, solid on a key slice, dashed where interpolated (:func:`draw_mask_outlines`).
    colours : dict, optional
        With ``keys``, a trained specimen's object colours (:func:`check_object_colours`): each
        object's strokes on a slice's own mask are outlined too (:func:`template_image`).
    """
    log = log or _LOG
    threshold = read_threshold(threshold_json)
    out_dir = _template_folder(out_dir)
    slice_paths = [Path(p) for p in slice_paths]
    if slice_paths:  # "auto" settled as the volume settles it
        sample = [read_image(slice_paths[0]), read_image(slice_paths[len(slice_paths) // 2])]
        invert, flatten_sigma_px, _ = resolve_modality(sample, invert, flatten_sigma_px)
    levels = _display_levels(slice_paths)
    for p in slice_paths:
        img = read_image(p)
        above = above_threshold(img, threshold, channel=channel, invert=invert, flatten_sigma_px=flatten_sigma_px)
        marks = None if keys is None else keys.layer(p.stem)
        painted = {} if keys is None else keys.objects(p.stem, colours or {})
        objects = {name: (m, colours[name]) for name, m in painted.items()}
        write_image(out_dir / f"{p.stem}.png", template_image(display_image(img, levels), above, marks=marks,
                                                              objects=objects))
    log.info("retouch: wrote %d templates to %s (threshold %g)", len(slice_paths), out_dir, threshold)
