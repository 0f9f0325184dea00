"""Key-slice interpolation of masks: shape-based, piece by piece, in a frame that moves.

A user paints a structure on a few **key slices**; the slices between two consecutive keys
get a mask interpolated from the two keys' masks (3D Slicer's "fill between slices" does
the same; the method is shape-based interpolation, Raya & Udupa 1990).

How
---
1. The two key masks are cut into **pieces** (connected components, 8-connected).
2. Pieces are **matched**: pieces that overlap from one key to the other form a group
   (so a piece that splits or two that merge stay one group); a piece left over on both
   sides is then paired with the nearest left-over piece of the other key (by centroid,
   one to one, :func:`scipy.optimize.linear_sum_assignment`), when the centroids lie at
   most ``reach`` × the larger piece's equivalent diameter apart (default 4).
3. Each matched group is interpolated by its **signed distances** (positive inside, 0 on
   the outline) in a **frame that moves with it**: each key's signed distance is
   translated by its share of the centroid offset before the two are blended linearly, so
   a piece that moves farther than its own width between the keys is carried along, not
   faded out (the known failure of plain signed-distance blending).
4. A piece with no partner (it appears or ends between the keys) **shrinks to nothing
   halfway**: its signed distance is lowered evenly until it vanishes at the middle slice.

Everything works on numpy arrays; a group is handled in a window around its pieces, so the
memory is that of the pieces, not of whole slices.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np
from scipy import ndimage

__all__ = [
    "signed_distance",
    "match_pieces",
    "PairInterpolation",
    "prepare_pair",
    "mask_at",
    "interpolate_stack",
]

#: pixels of margin around a group's window (its signed distances are exact inside it)
_MARGIN = 2
_EIGHT = np.ones((3, 3), bool)


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """Signed Euclidean distance (px) to a mask's outline: positive inside, negative outside,
    ±0.5 on the pixels next to the outline (so ``> 0`` gives the mask back).

    Parameters
    ----------
    mask : bool ndarray ``(h, w)``

    Returns
    -------
    float32 ndarray ``(h, w)``; an empty mask gives ``-inf`` everywhere, a full one ``+inf``.
    """
    m = np.asarray(mask, bool)
    if not m.any():
        return np.full(m.shape, -np.inf, np.float32)
    if m.all():
        return np.full(m.shape, np.inf, np.float32)
    inside = ndimage.distance_transform_edt(m)
    outside = ndimage.distance_transform_edt(~m)
    return np.where(m, inside - 0.5, 0.5 - outside).astype(np.float32)


def _pieces(mask: np.ndarray) -> tuple[np.ndarray, int]:
    return ndimage.label(np.asarray(mask, bool), structure=_EIGHT)


def _overlap_groups(la: np.ndarray, na: int, lb: np.ndarray, nb: int) -> list[tuple[list[int], list[int]]]:
    """Groups of pieces connected by overlap (labels 1.. of ``la`` and ``lb``), each as
    ``(pieces of a, pieces of b)``; a piece without overlap is a group alone."""
    # scipy.sparse here, not at the top: only a mask interpolated between two key masks
    # needs it, and every volume slab job imports this module through grindstack.retouch
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    both = (la > 0) & (lb > 0)
    rows, cols = la[both] - 1, lb[both] - 1 + na
    n = na + nb
    graph = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    groups: dict[int, tuple[list[int], list[int]]] = {}
    for k in range(n):
        side = groups.setdefault(int(comp[k]), ([], []))
        (side[0] if k < na else side[1]).append(k + 1 if k < na else k - na + 1)
    return list(groups.values())


def _centroid_pairs(ca: np.ndarray, cb: np.ndarray, size_a: np.ndarray, size_b: np.ndarray,
                    reach: float) -> list[tuple[int, int]]:
    """One-to-one pairs (indices) of the nearest centroids, within ``reach`` × the larger
    piece's equivalent diameter."""
    if not len(ca) or not len(cb):
        return []
    from scipy.optimize import linear_sum_assignment  # ~0.5 s at import; as scipy.sparse above

    dist = np.linalg.norm(ca[:, None, :] - cb[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(dist)
    diam = 2 * np.sqrt(np.maximum(size_a[:, None], size_b[None, :]) / np.pi)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if dist[r, c] <= reach * diam[r, c]]


def match_pieces(a: np.ndarray, b: np.ndarray, *, reach: float = 4.0) -> list[tuple[list[int], list[int]]]:
    """Match the pieces (8-connected components) of two key masks.

    Parameters
    ----------
    a, b : bool ndarray ``(h, w)``
        The masks of two consecutive key slices.
    reach : float
        Pieces that do not overlap are paired by nearest centroid only within ``reach`` × the
        larger one's equivalent diameter (``2 sqrt(area / pi)``).

    Returns
    -------
    list of (list of int, list of int)
        Groups of piece labels (``scipy.ndimage.label`` of ``a`` and of ``b`` with 8-connectivity,
        numbered from 1): pieces connected by overlap form one group; the rest are paired by
        centroid; a piece left alone has an empty partner list. Sorted by their first labels.
    """
    la, na = _pieces(a)
    lb, nb = _pieces(b)
    groups = _overlap_groups(la, na, lb, nb)
    done = [g for g in groups if g[0] and g[1]]
    lone_a = [g[0][0] for g in groups if not g[1]]
    lone_b = [g[1][0] for g in groups if not g[0]]
    size_a = ndimage.sum_labels(np.ones_like(la), la, lone_a) if lone_a else np.zeros(0)
    size_b = ndimage.sum_labels(np.ones_like(lb), lb, lone_b) if lone_b else np.zeros(0)
    ca = np.array(ndimage.center_of_mass(la > 0, la, lone_a)).reshape(-1, 2)
    cb = np.array(ndimage.center_of_mass(lb > 0, lb, lone_b)).reshape(-1, 2)
    pairs = _centroid_pairs(ca, cb, np.asarray(size_a, float), np.asarray(size_b, float), reach)
    done += [([lone_a[i]], [lone_b[j]]) for i, j in pairs]
    paired_a, paired_b = {lone_a[i] for i, _ in pairs}, {lone_b[j] for _, j in pairs}
    done += [([k], []) for k in lone_a if k not in paired_a] + [([], [k]) for k in lone_b if k not in paired_b]
    return sorted(done, key=lambda g: (g[0][:1] or [na + 1], g[1][:1] or [0]))


@dataclasses.dataclass
class _Group:
    """One matched group in its window: the keys' signed distances and the centroid offset."""

    window: tuple[slice, slice]
    sdf_a: np.ndarray | None  # None: the group has no piece on that side (it shrinks away)
    sdf_b: np.ndarray | None
    offset: np.ndarray  # centroid of b minus centroid of a, px (y, x)


@dataclasses.dataclass
class PairInterpolation:
    """Two key masks prepared for interpolation (:func:`prepare_pair`, :func:`mask_at`)."""

    shape: tuple[int, int]
    groups: list[_Group]

    def counts(self) -> dict[str, int]:
        """``{"matched", "ends", "starts"}``: groups carried from key to key, pieces of the
        earlier key with no partner (they shrink away), pieces of the later key with none."""
        ends = sum(g.sdf_b is None for g in self.groups)
        starts = sum(g.sdf_a is None for g in self.groups)
        return {"matched": len(self.groups) - ends - starts, "ends": ends, "starts": starts}


def _window(boxes: list[tuple[slice, slice]], shape: tuple[int, int]) -> tuple[slice, slice]:
    y0, x0 = min(b[0].start for b in boxes), min(b[1].start for b in boxes)
    y1, x1 = max(b[0].stop for b in boxes), max(b[1].stop for b in boxes)
    return (slice(max(0, y0 - _MARGIN), min(shape[0], y1 + _MARGIN)),
            slice(max(0, x0 - _MARGIN), min(shape[1], x1 + _MARGIN)))


def _group(la, lb, ga: list[int], gb: list[int], boxes_a, boxes_b) -> _Group:
    win = _window([boxes_a[k - 1] for k in ga] + [boxes_b[k - 1] for k in gb], la.shape)
    ma = np.isin(la[win], ga) if ga else None
    mb = np.isin(lb[win], gb) if gb else None
    offset = np.zeros(2)
    if ma is not None and mb is not None:
        offset = np.subtract(ndimage.center_of_mass(mb), ndimage.center_of_mass(ma))
    return _Group(win, None if ma is None else signed_distance(ma), None if mb is None else signed_distance(mb),
                  offset)


def prepare_pair(a: np.ndarray, b: np.ndarray, *, reach: float = 4.0) -> PairInterpolation:
    """Match the pieces of two key masks and compute their signed distances (once per pair).

    Parameters
    ----------
    a, b : bool ndarray ``(h, w)``
        The masks of the earlier and the later key slice.
    reach : float
        See :func:`match_pieces`.
    """
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"key masks of different sizes: {a.shape} and {b.shape}")
    la, _ = _pieces(a)
    lb, _ = _pieces(b)
    boxes_a, boxes_b = ndimage.find_objects(la), ndimage.find_objects(lb)
    groups = [_group(la, lb, ga, gb, boxes_a, boxes_b) for ga, gb in match_pieces(a, b, reach=reach)]
    return PairInterpolation(a.shape, groups)


def _moved(sdf: np.ndarray, shift: np.ndarray) -> np.ndarray:
    if not np.any(np.abs(shift) > 1e-6):
        return sdf
    return ndimage.shift(sdf, shift, order=1, mode="nearest")


def _shrunk(sdf: np.ndarray, s: float) -> np.ndarray:
    """A lone piece ``s`` of the way (0..1) from its key: empty from the middle (s >= 0.5) on."""
    if s >= 0.5:
        return np.zeros(sdf.shape, bool)
    return sdf > 2 * s * (float(sdf.max()) + 0.5)


def _group_at(g: _Group, t: float) -> np.ndarray:
    if g.sdf_b is None:
        return _shrunk(g.sdf_a, t)
    if g.sdf_a is None:
        return _shrunk(g.sdf_b, 1 - t)
    blend = (1 - t) * _moved(g.sdf_a, t * g.offset) + t * _moved(g.sdf_b, -(1 - t) * g.offset)
    return blend > 0


def mask_at(pair: PairInterpolation, t: float) -> np.ndarray:
    """The interpolated mask at fraction ``t`` (0 = the earlier key, 1 = the later) between
    two prepared key masks.

    Returns
    -------
    bool ndarray ``(h, w)``
    """
    out = np.zeros(pair.shape, bool)
    for g in pair.groups:
        out[g.window] |= _group_at(g, float(t))
    return out


def interpolate_stack(keys: dict[int, np.ndarray], positions: Iterable[int], *,
                      reach: float = 4.0) -> dict[int, np.ndarray]:
    """Masks at the positions between key slices.

    Parameters
    ----------
    keys : dict
        ``{stack position: bool mask (h, w)}`` of the key slices.
    positions : iterable of int
        The positions wanted. A key position gets its own mask, unchanged; a position
        between two keys the interpolation of those two; a position before the first key or
        after the last gets nothing (no entry).
    reach : float
        See :func:`match_pieces`.

    Returns
    -------
    dict
        ``{position: bool mask}``.
    """
    order = sorted(keys)
    out: dict[int, np.ndarray] = {}
    cache: dict[tuple[int, int], PairInterpolation] = {}
    for p in positions:
        if p in keys:
            out[p] = np.asarray(keys[p], bool)
            continue
        k = int(np.searchsorted(order, p))
        if k == 0 or k == len(order):
            continue
        lo, hi = order[k - 1], order[k]
        if (lo, hi) not in cache:
            cache = {(lo, hi): prepare_pair(keys[lo], keys[hi], reach=reach)}  # one pair at a time
        out[p] = mask_at(cache[(lo, hi)], (p - lo) / (hi - lo))
    return out
