"""The registration's manual corrections file (``config/registration/<specimen>.tsv``).

Read here, at the bottom of the package: planning reads its drops (a volume slab's masks)
without the registration module.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

from grindstack.io import InputError

__all__ = ["Correction", "read_corrections"]


@dataclasses.dataclass(frozen=True)
class Correction:
    """A manual correction: an extra rigid transform (about the image centre) composed
    after the automatic one, and/or dropping the slice."""

    dx_px: float = 0.0
    dy_px: float = 0.0
    angle_deg: float = 0.0
    drop: bool = False


_TRUE = {"1", "true", "yes", "y"}
_FALSE = {"0", "false", "no", "n", ""}


def read_corrections(path: Path, names: list[str]) -> dict[str, Correction]:
    """Read a manual-corrections TSV.

    Columns: ``slice`` (the slice name = file stem), and any of ``dx_px``, ``dy_px``,
    ``angle_deg`` (numbers, default 0), ``drop`` (0/1 or true/false, default 0). Lines
    starting with ``#`` are comments.

    Raises
    ------
    InputError
        Naming the file, the row and the problem: a missing ``slice`` column, an unknown
        column, a slice name that is not in the stack, a duplicate, a bad number.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: corrections file does not exist; fix register.corrections or create it")
    known = set(names)
    allowed = {"slice", "dx_px", "dy_px", "angle_deg", "drop"}
    with open(path, newline="", encoding="utf-8-sig") as fh:
        lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        return {}
    reader = csv.DictReader(lines, delimiter="\t")
    cols = [c.strip() for c in (reader.fieldnames or [])]
    if "slice" not in cols:
        raise InputError(f"{path}: the header has no 'slice' column (columns: {', '.join(cols)}); "
                         "the first line must be: slice<TAB>dx_px<TAB>dy_px<TAB>angle_deg<TAB>drop")
    extra = [c for c in cols if c not in allowed]
    if extra:
        raise InputError(f"{path}: unknown column(s) {', '.join(extra)}; allowed: {', '.join(sorted(allowed))}")
    out: dict[str, Correction] = {}
    for rowno, row in enumerate(reader, start=2):
        row = {(k or "").strip(): (v or "").strip() for k, v in row.items() if k is not None}
        name = row.get("slice", "")
        if name not in known:
            near = [n for n in names if n.lower() == name.lower()]
            hint = f" (did you mean {near[0]}?)" if near else f" (slices are named like {names[0]})"
            raise InputError(f"{path}: row {rowno}: slice {name!r} is not in the stack{hint}")
        if name in out:
            raise InputError(f"{path}: row {rowno}: slice {name!r} is listed twice; keep one row per slice")
        vals = {}
        for key in ("dx_px", "dy_px", "angle_deg"):
            txt = row.get(key, "") or "0"
            try:
                v = float(txt)
            except ValueError:
                raise InputError(f"{path}: row {rowno} ({name}): {key} {txt!r} is not a number") from None
            if not math.isfinite(v):
                raise InputError(f"{path}: row {rowno} ({name}): {key} {txt!r} is not a finite number")
            vals[key] = v
        drop_txt = row.get("drop", "").lower()
        if drop_txt in _TRUE:
            drop = True
        elif drop_txt in _FALSE:
            drop = False
        else:
            raise InputError(f"{path}: row {rowno} ({name}): drop {row.get('drop')!r} must be 0/1 or true/false")
        out[name] = Correction(vals["dx_px"], vals["dy_px"], vals["angle_deg"], drop)
    return out
