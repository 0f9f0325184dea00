"""The project's raw inputs as files: raw folders listed, photos fingerprinted, retouch masks
found, assembly part names parsed, and the names Snakemake or a page would misread.

Layer: workflow (inside :mod:`grindstack.project`).
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

from grindstack import io as gio

__all__ = ["TIFF_SUFFIXES", "RESERVED_RECON_SUFFIXES", "MARKUP_FIX", "parse_part", "part_placement", "fingerprint",
           "list_raw_folder", "has_markup", "strip_markup", "list_masks"]

TIFF_SUFFIXES = (".tif", ".tiff")
#: a dissection named like this would share file names with another reconstruction's outputs
RESERVED_RECON_SUFFIXES = ("_removed", "_xray", "_turntable", "_side_by_side", "_stats", "_timing", "_poster")


def parse_part(name: str) -> tuple[str, str]:
    """An assembly part is ``specimen`` or ``specimen/dissection``: ``(specimen, recon)``."""
    sp, _, recon = name.partition("/")
    return sp, (recon or "whole")


def part_placement(index: int, part: dict):
    """An assembly part's placement: as configured, else ``identity`` for the first part (the
    reference frame) and ``auto`` for the others."""
    return part.get("placement", "identity" if index == 0 else "auto")


def fingerprint(path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's size, first and last MiB: cheap, and never equal for two
    different photos of a grinding run (their pixels differ everywhere)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        size = fh.seek(0, 2)
        h.update(str(size).encode())
        fh.seek(0)
        h.update(fh.read(chunk))
        fh.seek(max(chunk, size - chunk))
        h.update(fh.read(chunk))
    return h.hexdigest()


def list_raw_folder(folder: Path, *, any_suffix: bool = False) -> tuple[tuple[str, int, int], ...]:
    """``((path, bytes, mtime_ns), ...)`` of the image files of a raw folder (every file with
    ``any_suffix``: a DICOM series) in name order (hidden and system files skipped; one
    ``stat`` per file, so 15,000 photos cost a few ms)."""
    out = []
    with os.scandir(folder) as entries:
        for e in entries:
            name = e.name
            if name.startswith(".") or name.lower() in gio.SYSTEM_FILES:
                continue
            if not any_suffix and os.path.splitext(name)[1].lower() not in gio.IMAGE_SUFFIXES:
                continue
            try:
                st = e.stat()
            except OSError:
                continue
            if stat.S_ISREG(st.st_mode):
                out.append((os.path.join(str(folder), name), st.st_size, st.st_mtime_ns))
    return tuple(sorted(out))


MARKUP_FIX = ("has '<' or '>' in its name, which Snakemake reads as a path variable and a web page as "
              "markup; rename it without '<' and '>'")


def has_markup(name: str) -> bool:
    """Whether a file or folder name holds ``<`` or ``>`` (:meth:`Project.check_names`)."""
    return "<" in name or ">" in name


def strip_markup(name: str) -> str:
    """A name without its ``<`` and ``>`` (the rename a check error suggests)."""
    return name.replace("<", "").replace(">", "")


def list_masks(folder) -> list[str]:
    """The retouch mask files of a folder (none if it does not exist), in name order."""
    d = Path(folder)
    if not d.is_dir():
        return []
    return sorted(str(p) for p in d.iterdir()
                  if p.is_file() and not gio.is_hidden_or_system(p) and p.suffix.lower() in gio.MASK_SUFFIXES)
