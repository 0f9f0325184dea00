"""Registered stacks: registration's ``transforms.tsv`` written and read back as the stack in
order, and where each stack position's data comes from when slices are dropped.
"""

from __future__ import annotations

import csv
from collections.abc import Collection, Sequence
from pathlib import Path

from grindstack.io.discovery import slice_number
from grindstack.io.images import InputError
from grindstack.io.writing import atomic_path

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


def registered_stack(slices_dir: Path, transforms_tsv: Path, *, slab_dirs: Sequence[Path] | None = None,
                     slab_size: int = 0, present: Collection[Path] = ()) -> tuple[list[Path], list[str], list[int]]:
    """The registered stack in order, from registration's ``transforms.tsv``.

    Returns ``(paths, names, dropped_positions)``: the PNG of every kept slice in stack
    order, the names of all stack positions in order, and the 0-based stack positions
    that have no registered slice: slices dropped in registration, and numbers missing
    from the photos' numbering (``discovery.allow_gaps``), so the volume fills them from
    their neighbours and every slice keeps its true depth. Missing numbers are named
    ``<missing N>`` (no file or mask can have that name).

    With ``slab_dirs`` (registration's slab folders, every slab of the stack in order) and
    ``slab_size`` (photos per slab), the slice of the table's row ``i`` is taken from its slab's
    folder ``slab_dirs[i // slab_size]`` (the files that ``registered/slices`` links) instead of
    ``slices_dir``, and only those in the folders of ``present`` (the ones made already) are
    checked: a volume slab reads them as soon as its own slabs are registered.
    """
    slices_dir = Path(slices_dir)
    present = {Path(d) for d in present}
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
        folder = slices_dir if slab_dirs is None else Path(slab_dirs[i // slab_size])
        p = folder / f"{row['name']}.png"
        if (slab_dirs is None or folder in present) and not p.is_file():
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
