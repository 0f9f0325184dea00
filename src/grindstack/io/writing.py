"""Writing outputs atomically (a temporary name in the same folder, renamed when complete):
any file (:func:`atomic_path`), JSON and images.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

_UMASK = os.umask(0o022)  # read the process umask once, at import (os.umask can only set it)
os.umask(_UMASK)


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
