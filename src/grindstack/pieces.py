"""Evidence that a small mesh piece is fossil, not matrix speckle (issue #28).

A piece below the mesh's size floors that is long and thin (:func:`grindstack.mesh.islands.is_elongated`)
may be a detached spine or thin tube, or a chain of matrix speckle that happens to pass the
threshold. The shape alone cannot tell them apart; the volume can. :func:`piece_evidence`
measures what the piece carries, from the voxels of the volume under it:

* **contrast**: how far its core lies beyond the threshold, in units of the matrix's own
  spread (``(median over its cross-sections of the brightest voxel - threshold) / sigma``,
  ``sigma`` = 1.4826 x the median absolute deviation of the voxels below the threshold,
  :func:`matrix_spread`). Speckle just pokes above the threshold (< 1.5 sigma on the
  simulator's phantoms); a real thin tube's core is fossil (> 4 sigma);
* **continuity**: its cross-sections along its own long axis, in bins of the largest voxel
  side (a slice, for a tube along the grinding direction): how many, and how steady their
  area is (coefficient of variation of the inner ones);
* **distance** from the main body (in-plane pixels): a faint piece next to the body (a
  spine tip the threshold cut off) is more plausible than one far out in the matrix.

:func:`verdict` keeps a piece with a strong core (>= :data:`MIN_CONTRAST_SIGMA`), or a faint
one (>= :data:`NEAR_CONTRAST_SIGMA`) within :data:`NEAR_BODY_PX` of the body, when it runs
through at least :data:`MIN_BINS` cross-sections with a steady area (CV <= :data:`MAX_CV`).
A piece the size floors keep can still be a stray grain of the matrix: a compact inclusion
(pyrite, a dark mineral grain) stands as far above the threshold as fossil and has a steady
cross-section, but it is small, round and seen in a few slices only, away from the body.
:func:`screen_compact` judges every kept piece that is compact (not a tube or spine), encloses
less than :data:`GRAIN_MAX_SHARE` of the main body's volume and lies farther than
:data:`NEAR_BODY_PX` from it; :func:`compact_verdict` keeps it when it has a fossil core
(>= :data:`MIN_CONTRAST_SIGMA`) and runs through more than :data:`GRAIN_MAX_SLICES` slices;
otherwise it is removed and reported with its figures. A
cavity's inner surface (negative signed volume) is never screened.

Every piece judged this way gets a thumbnail (:func:`piece_thumbnail`: maximum projections of
the volume around it, the piece outlined) for the QC report.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image
from scipy import ndimage
from scipy.spatial import cKDTree

__all__ = ["VolumeView", "compact_verdict", "matrix_spread", "piece_evidence", "save_png", "screen_compact", "verdict"]

MIN_CONTRAST_SIGMA = 3.0  # a piece's core this many matrix sigmas above the threshold is fossil ...
NEAR_CONTRAST_SIGMA = 2.0  # ... and a fainter one this far above it, when near the body:
NEAR_BODY_PX = 3.0  # within this many in-plane pixels of the main body
MIN_BINS = 3  # cross-sections (bins of the largest voxel side along its axis) a kept piece runs through
MAX_CV = 0.5  # the inner cross-sections' area varies by at most this (coefficient of variation)
GRAIN_MAX_SHARE = 0.05  # a compact piece enclosing less than this share of the body's volume is screened ...
GRAIN_MAX_SLICES = 5  # ... and removed as a stray grain when it runs through this many slices or fewer
SPREAD_SAMPLES = 200_000  # voxels of the sample the matrix's spread is measured on, at most
THUMB_MARGIN_PX = 6  # voxels of context around a piece in its thumbnail
THUMB_MIN_PX = 96  # the thumbnail's panels are enlarged (nearest) to at least this height


def matrix_spread(sample: np.ndarray, threshold: float) -> dict:
    """The matrix's grey level and spread from a sample of the volume's voxels (at most
    :data:`SPREAD_SAMPLES` of them, a regular subsample): ``median`` and ``sigma`` (1.4826 x
    the median absolute deviation, a robust standard deviation) of the voxels at or below
    ``threshold``; ``sigma`` is at least one grey step of an integer
    volume (a flat synthetic matrix), or 1e-6 of the threshold's magnitude."""
    s = np.asarray(sample).reshape(-1)
    s = s[:: max(1, len(s) // SPREAD_SAMPLES)].astype(np.float32)  # a regular subsample is enough (memory)
    below = s[s <= threshold]
    below = below if len(below) >= 10 else s
    med = float(np.median(below)) if len(below) else 0.0
    mad = float(np.median(np.abs(below - med))) if len(below) else 0.0
    floor = 1.0 if np.issubdtype(np.asarray(sample).dtype, np.integer) else max(abs(float(threshold)), 1.0) * 1e-6
    return {"median": med, "sigma": float(max(1.4826 * mad, floor)), "samples": int(len(below)),
            "method": "median and 1.4826 x MAD of the voxels at or below the threshold"}


@dataclass(frozen=True)
class VolumeView:
    """The volume a mesh was made from, for the evidence of its pieces: ``volume`` (an
    ndarray or a lazy array read by slices), ``threshold``, the voxel ``spacing_mm_zyx``,
    the position ``origin_mm_xyz`` of voxel ``(0, 0, 0)`` (mm) and the matrix's
    :func:`matrix_spread` ``spread``."""

    volume: object
    threshold: float
    spacing_mm_zyx: tuple
    origin_mm_xyz: tuple
    spread: dict

    def voxel_coords(self, verts_mm: np.ndarray) -> np.ndarray:
        """``(z, y, x)`` voxel coordinates of mesh vertices ``(x, y, z)`` mm."""
        return (np.asarray(verts_mm, np.float64) - np.asarray(self.origin_mm_xyz))[:, ::-1] / np.asarray(
            self.spacing_mm_zyx)


def piece_voxels(view: VolumeView, verts_mm: np.ndarray, margin: int = 1):
    """The voxels of the piece whose surface vertices are ``verts_mm``: ``(crop, mask, lo)``,
    the volume in the piece's box (``margin`` voxels more on every side, float32), the
    above-threshold voxels connected (26-neighbourhood) to those its vertices lie on, and the
    box's first voxel ``(z, y, x)``. A marching-cubes vertex lies on the edge between an
    above- and a below-threshold voxel: the two ends of its edge are its floor and ceiling."""
    ijk = view.voxel_coords(verts_mm)
    shape = np.asarray(view.volume.shape)
    lo = np.maximum(np.floor(ijk.min(axis=0)).astype(int) - margin, 0)
    hi = np.minimum(np.ceil(ijk.max(axis=0)).astype(int) + margin + 1, shape)
    crop = np.asarray(view.volume[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], np.float32)
    lab, _ = ndimage.label(crop > view.threshold, np.ones((3, 3, 3), bool))
    ends = np.clip(np.concatenate([np.floor(ijk - lo), np.ceil(ijk - lo)]).astype(int), 0, np.asarray(crop.shape) - 1)
    ids = np.unique(lab[ends[:, 0], ends[:, 1], ends[:, 2]])
    return crop, np.isin(lab, ids[ids > 0]), lo


def cross_sections(mask: np.ndarray, crop: np.ndarray, spacing_mm_zyx) -> tuple[np.ndarray, np.ndarray]:
    """Per bin of the largest voxel side along the piece's principal axis: the voxel count
    (its cross-section) and the brightest voxel, for the bins it occupies, in axis order."""
    idx = np.argwhere(mask)
    if len(idx) == 0:
        return np.zeros(0), np.zeros(0)
    pos = idx * np.asarray(spacing_mm_zyx, np.float64)
    centred = pos - pos.mean(axis=0)
    axis = np.linalg.eigh(centred.T @ centred)[1][:, -1] if len(idx) > 1 else np.array([1.0, 0.0, 0.0])
    t = centred @ axis
    b = np.floor((t - t.min()) / float(np.max(spacing_mm_zyx))).astype(int)
    counts = np.bincount(b).astype(float)
    peak = np.full(len(counts), -np.inf)
    np.maximum.at(peak, b, crop[mask])
    used = counts > 0
    return counts[used], peak[used]


def piece_evidence(view: VolumeView, verts_mm: np.ndarray, body_distance_px: float) -> dict:
    """What the volume says about one piece (see the module docstring): ``contrast_sigma``,
    ``bins`` (cross-sections along its axis), ``cross_section_cv`` (of the inner ones; the
    ends of a piece are partial), ``voxels``, ``body_distance_px``, ``slices`` (the voxel
    planes its voxels lie in), ``at_stack_end`` (they include the volume's first or last) and the thumbnail
    (``thumbnail``: an RGB ndarray, :func:`piece_thumbnail`)."""
    crop, mask, lo = piece_voxels(view, verts_mm, margin=THUMB_MARGIN_PX)
    counts, peak = cross_sections(mask, crop, view.spacing_mm_zyx)
    planes = np.flatnonzero(mask.any(axis=(1, 2))) + lo[0]
    sigma = float(view.spread["sigma"])
    contrast = float((np.median(peak) - view.threshold) / sigma) if len(peak) else 0.0
    inner = counts[1:-1] if len(counts) >= 3 else counts
    cv = float(inner.std() / inner.mean()) if len(inner) and inner.mean() > 0 else float("inf")
    return {"contrast_sigma": round(contrast, 3), "bins": int(len(counts)), "cross_section_cv": round(cv, 3),
            "voxels": int(mask.sum()), "body_distance_px": round(float(body_distance_px), 2),
            "slices": int(len(planes)),
            "at_stack_end": bool(len(planes) and (planes[0] == 0 or planes[-1] == int(view.volume.shape[0]) - 1)),
            "thumbnail": piece_thumbnail(crop, mask, view.threshold, sigma)}


def verdict(evidence: dict) -> tuple[bool, str]:
    """``(kept, why)`` of a piece from its :func:`piece_evidence` (thresholds in the module
    docstring); ``why`` is one line with the figures."""
    c, bins, cv, d = (evidence[k] for k in ("contrast_sigma", "bins", "cross_section_cv", "body_distance_px"))
    need = NEAR_CONTRAST_SIGMA if d <= NEAR_BODY_PX else MIN_CONTRAST_SIGMA
    figures = (f"core {c:.1f} sigma above the threshold (needs {need:g}{' near the body' if d <= NEAR_BODY_PX else ''}), "
               f"{bins} cross-sections (needs {MIN_BINS}) varying by {cv:.2f} (at most {MAX_CV:g}), "
               f"{d:.1f} px from the main body")
    if c < need:
        return False, "too faint for fossil: " + figures
    if bins < MIN_BINS or not cv <= MAX_CV:
        return False, "not a steady tube: " + figures
    return True, "a steady thin tube with a fossil core: " + figures


def compact_verdict(evidence: dict) -> tuple[bool, str]:
    """``(kept, why)`` of a compact piece kept by size far from the body (:func:`screen_compact`),
    from its :func:`piece_evidence`: kept with a fossil core (>= :data:`MIN_CONTRAST_SIGMA`)
    through more than :data:`GRAIN_MAX_SLICES` slices. The stack's ends do not excuse a piece
    (a grain in the first slices looks like one cut by a part/counterpart split); the record
    says ``at_stack_end``, and a real piece cut so is removed from one half only."""
    c, n, d = evidence["contrast_sigma"], evidence["slices"], evidence["body_distance_px"]
    figures = (f"core {c:.1f} sigma above the threshold (needs {MIN_CONTRAST_SIGMA:g}), in {n} slices (needs more "
               f"than {GRAIN_MAX_SLICES}), {d:.1f} px from the main body")
    if c < MIN_CONTRAST_SIGMA:
        return False, "a compact piece too faint for fossil (matrix speckle): " + figures
    if n <= GRAIN_MAX_SLICES:
        return False, "a compact piece in a few slices only, away from the body (a stray grain): " + figures
    return True, "a compact piece with a fossil core through many slices: " + figures


def _signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (verts[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def screen_compact(view: VolumeView, verts: np.ndarray, faces: np.ndarray, face_label: np.ndarray,
                   volume_mm3: np.ndarray, keep: np.ndarray, elongated: np.ndarray, records: dict) -> np.ndarray:
    """The pieces the size floors keep (``keep``, per piece of ``face_label``) that stay kept:
    each compact one (not ``elongated``) enclosing less than :data:`GRAIN_MAX_SHARE` of the
    body's ``volume_mm3`` (the largest kept piece), outward (not a cavity) and farther than
    :data:`NEAR_BODY_PX` in-plane px from the body is judged by :func:`compact_verdict`;
    the removed ones' evidence goes into ``records`` (``kept`` False, ``why``, ``rule``
    ``compact``). Returns the new ``keep``."""
    keep = np.asarray(keep, bool).copy()
    if keep.sum() < 2:
        return keep
    body = int(np.flatnonzero(keep)[np.argmax(volume_mm3[keep])])
    small = np.flatnonzero(keep & ~np.asarray(elongated, bool) & (volume_mm3 < GRAIN_MAX_SHARE * volume_mm3[body]))
    tree = None
    for c in small:
        pf = faces[face_label == c]
        pv = verts[np.unique(pf)]
        if _signed_volume(verts, pf) <= 0:
            continue  # a cavity's inner surface: filled or kept by the floors alone
        if tree is None:
            tree = cKDTree(verts[np.unique(faces[face_label == body])])
        d = float(tree.query(pv)[0].min()) / float(view.spacing_mm_zyx[2])
        if d <= NEAR_BODY_PX:
            continue
        ev = piece_evidence(view, pv, d)
        kept, why = compact_verdict(ev)
        if not kept:
            keep[c] = False
            records[int(c)] = {**ev, "kept": False, "why": why, "rule": "compact"}
    return keep


def piece_thumbnail(crop: np.ndarray, mask: np.ndarray, threshold: float, sigma: float) -> np.ndarray:
    """An RGB picture of a piece in its volume: beside each other the maximum projections
    along z (seen from above, rows y, columns x) and along y (rows z, columns x), grey from
    ``threshold - 4 sigma`` (black) to ``threshold + 8 sigma`` (white), the piece's voxels
    tinted red; enlarged (nearest) to at least :data:`THUMB_MIN_PX` rows."""
    panels = []
    for axis in (0, 1):
        grey = np.clip((crop.max(axis=axis) - (threshold - 4 * sigma)) / (12 * sigma), 0, 1)
        rgb = np.repeat((255 * grey)[..., None], 3, axis=2)
        m = mask.any(axis=axis)
        rgb[m] = 0.5 * rgb[m] + 0.5 * np.array([255.0, 40.0, 40.0])
        panels.append(rgb.astype(np.uint8))
    rows = max(p.shape[0] for p in panels)
    gap = np.full((rows, 2, 3), 255, np.uint8)
    padded = [np.pad(p, ((0, rows - p.shape[0]), (0, 0), (0, 0)), constant_values=255) for p in panels]
    img = np.concatenate([padded[0], gap, padded[1]], axis=1)
    k = max(1, int(np.ceil(THUMB_MIN_PX / max(rows, 1))))
    return np.kron(img, np.ones((k, k, 1), np.uint8)) if k > 1 else img


def save_png(image: np.ndarray, path) -> None:
    """Write an RGB uint8 image as a PNG (the caller makes the path atomic)."""
    Image.fromarray(np.ascontiguousarray(image)).save(path, format="PNG")
