"""What the five phases share: the stack as the registration sees it (``_Stack``), what pass 1
found (``_Found``), the check of the ``register`` settings, and the documents the phases
hand each other (JSON for the datum and the plan, ``.npz`` for the slabs' fit and warp
documents) with their readers and writers."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from grindstack.geometry import Rigid
from grindstack.io import InputError, SliceFile, atomic_path, json_default, read_slice, read_slice_view
from grindstack.params import Correction, RegisterParams
from grindstack.register.fiducial import CORNERS, EdgeLine, FiducialFit
from grindstack.register.helpers import image_centre

METHODS = ("auto", "fiducial", "intensity", "none")


@dataclass(frozen=True)
class _Stack:
    """The photos of one run as the registration sees them: the slices in order, their names,
    the datum's index, the photos' shape (the datum photo's), the manual corrections and the
    slices they drop (``active``: the indices of the others, in order). Photos are read when
    needed (:meth:`read`)."""

    slices: list[SliceFile]
    names: list[str]
    datum: int
    shape: tuple[int, ...]
    corrections: dict[str, Correction]
    corrections_tsv: Path | str | None
    dropped: set[int]
    active: list[int]

    @property
    def centre(self) -> tuple[float, float]:
        return image_centre(self.shape)

    def read(self, i: int, view: bool = False) -> np.ndarray:
        """Read the photo of slice ``i``, which must have the datum photo's size (``view``:
        possibly a read-only view of the file's bytes, :func:`read_slice_view`, for readers
        of part of the pixels)."""
        img = (read_slice_view if view else read_slice)(self.slices[i])
        shape = self.shape
        if img.shape != shape:
            raise InputError(f"{self.slices[i].path}: size {img.shape[1]}x{img.shape[0]}x{img.shape[2]} differs "
                             f"from the datum photo's {shape[1]}x{shape[0]}x{shape[2]}")
        return img


@dataclass
class _Found:
    """Pass 1, per active slice: the automatic transform ``G_i`` (photo -> datum), how it was
    found, the fiducial fit residual (px; fiducial slices only) and the packed coarse block
    mask (fiducial method); the datum's fiducial fit (fiducial method); and every intensity
    fit the transforms were made of, ``(slice, reference, transform)`` (``searched``: each
    one the result of a search, see :func:`outside_search_range`)."""

    auto: dict[int, Rigid]
    method: dict[int, str]
    residual: dict[int, float] = field(default_factory=dict)
    masks: dict[int, np.ndarray] = field(default_factory=dict)
    datum_fit: FiducialFit | None = None
    searched: list[tuple[int, int, Rigid]] = field(default_factory=list)


def check_register_params(params: RegisterParams, n_slices: int) -> None:
    """Raise :class:`InputError` for a setting of ``register`` outside its allowed values,
    or a datum that is not a slice index (``n_slices`` in the stack)."""
    if params.method not in METHODS:
        raise InputError(f"register.method {params.method!r}: must be one of {', '.join(METHODS)}")
    if params.corner != "auto" and params.corner not in CORNERS:
        raise InputError(f"register.corner {params.corner!r}: must be auto or one of {', '.join(CORNERS)}")
    if params.fallback not in ("intensity", "none"):
        raise InputError(f"register.fallback {params.fallback!r}: must be intensity or none")
    if params.intensity_reference not in ("neighbour", "datum"):
        raise InputError(f"register.intensity_reference {params.intensity_reference!r}: must be neighbour or datum")
    if n_slices == 0:
        raise InputError("register: no slices")
    if not (0 <= int(params.datum) < n_slices):
        raise InputError(f"register.datum {params.datum}: must be a slice index from 0 to {n_slices - 1}")


#
# The registration runs in five phases (register_specimen runs them in one process; the
# workflow runs the slab phases as one job per slab):
#   register_datum  (per specimen) -> datum document (JSON)
#   register_fit    (per slab)     -> fit document (.npz): pass 1 for the slab's slices
#   register_plan   (per specimen) -> plan document (JSON): chains, corrections, crop, table, plots
#   register_warp   (per slab)     -> the slab's PNGs and its warp document (.npz)
#   register_finish (per specimen) -> continuity, checks and gate, crop.json, the slices folder
# A document handed over in memory is exactly the one its file reads back as (JSON round
# trip; arrays), so the workflow's results are register_specimen's, byte for byte.


def _jsonable(doc: dict) -> dict:
    """``doc`` as it reads back from its JSON file (numpy scalars as numbers, tuples as lists)."""
    return json.loads(json.dumps(doc, default=json_default))


def _rigid_row(r: Rigid) -> list[float]:
    """A transform as ``[angle_deg, dx_px, dy_px, centre x, centre y]``."""
    return [float(r.angle_deg), float(r.dx_px), float(r.dy_px), float(r.centre[0]), float(r.centre[1])]


def _rigid_of(row) -> Rigid:
    """The transform of a :func:`_rigid_row` (a list or an array row)."""
    a, dx, dy, cx, cy = (float(v) for v in row)
    return Rigid(a, dx, dy, (cx, cy))


def fiducial_fit_from_document(doc: dict) -> FiducialFit:
    """The :class:`FiducialFit` of its document (``dataclasses.asdict`` of it, as JSON)."""
    return FiducialFit(**{**doc, "corner_xy": tuple(doc["corner_xy"]), "h": EdgeLine(**doc["h"]),
                          "v": EdgeLine(**doc["v"]), "shape": tuple(doc["shape"])})


def _save_npz(path: Path, doc: dict[str, np.ndarray]) -> None:
    """Write arrays as one ``.npz`` (uncompressed, no pickle), atomically."""
    with atomic_path(Path(path)) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **doc)


def _load_npz(path: Path, kind: str) -> dict[str, np.ndarray]:
    """Read a ``.npz`` document of ``kind`` (``fit`` or ``warp``) whole, without pickle."""
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            doc = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a registration {kind} document ({e}); delete it and rerun") from None
    if str(doc.get("kind", "")) != kind:
        raise InputError(f"{path}: not a registration {kind} document; delete it and rerun")
    return doc


def save_fit(path: Path, doc: dict[str, np.ndarray]) -> None:
    """Write a :func:`register_fit` document (``registered/plan/fit_<slab>.npz``) atomically."""
    _save_npz(path, doc)


def load_fit(path: Path) -> dict[str, np.ndarray]:
    """Read a :func:`register_fit` document (what :func:`save_fit` wrote)."""
    return _load_npz(path, "fit")


def save_warp(path: Path, doc: dict[str, np.ndarray]) -> None:
    """Write a :func:`register_warp` document (``registered/plan/warp_<slab>.npz``) atomically."""
    _save_npz(path, doc)


def load_warp(path: Path) -> dict[str, np.ndarray]:
    """Read a :func:`register_warp` document (what :func:`save_warp` wrote)."""
    return _load_npz(path, "warp")


def _stack_of(slices: list[SliceFile], doc: dict) -> _Stack:
    """The stack a datum or plan document describes, on the photos ``slices`` (an
    :class:`InputError` when they are not those the document was made from)."""
    names = [s.name for s in slices]
    if names != list(doc["names"]):
        raise InputError(f"the photos ({len(names)}: {', '.join(names[:3])} ...) are not those the registration's "
                         f"documents were made from ({len(doc['names'])}: {', '.join(doc['names'][:3])} ...); "
                         "rerun the registration from its first step (register_datum)")
    corrections = {nm: Correction(**c) for nm, c in doc.get("corrections", {}).items()}
    dropped = {int(i) for i in doc["dropped"]}
    active = [i for i in range(len(names)) if i not in dropped]
    return _Stack(slices, names, int(doc["datum"]), tuple(int(v) for v in doc["shape"]), corrections,
                  doc.get("corrections_tsv"), dropped, active)


def _plan_parts(plan: dict) -> tuple[dict[int, Rigid], dict[int, float], dict[int, str], set[int]]:
    """A plan document's final transforms, residuals, methods (by slice index) and manual slices."""
    active = plan["active"]
    final = {i: _rigid_of(r) for i, r in zip(active, plan["final"], strict=True)}
    residual = {i: r for i, r in zip(active, plan["residual"], strict=True) if r is not None}
    return final, residual, dict(zip(active, plan["methods"], strict=True)), set(plan["manual"])
