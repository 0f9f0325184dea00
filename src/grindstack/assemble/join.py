"""The halves joined in voxel space (see *Merged model* in the package docstring): each
part's volume as a :class:`SeamField` normalised about its threshold
(:func:`seam_field`), the reference's grid extended over the placed parts, and the fields
put on it, each part resampled through its placement and the slab between the two first
slices interpolated (:func:`join_fields`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from grindstack.io import InputError
from grindstack.mesh import level_for

# ============================================================================ seam join (volumes)


@dataclass
class SeamField:
    """A part's volume as a field for the seam join: ``(V - level) / scale`` (float32,
    ``(z, y, x)``), so the part's surface is the field's level 0; voxel ``(k, j, i)``'s
    centre is at ``origin_mm + (i * sx, j * sy, k * sz)`` in the part's mesh frame."""

    field: np.ndarray
    spacing_mm_zyx: tuple[float, float, float]
    origin_mm_xyz: tuple[float, float, float]
    level: float
    scale: float
    pad: float


def seam_field(volume: np.ndarray, threshold: float, spacing_um_zyx, origin_mm_xyz=(0.0, 0.0, 0.0)) -> SeamField:
    """The normalised field of one part's volume (see :class:`SeamField`).

    The level is the one the part's own mesh used (:func:`grindstack.mesh.level_for`);
    the scale is half the difference of the median grey above and below it, so that
    the fossil is near +1 and the matrix near -1 in every part (an affine map: the
    surface within each part lies exactly where its own mesh put it; only across the
    split, where the field is interpolated between the two parts' first slices, does the
    scale matter). ``pad`` is the field's minimum (the background that
    :func:`grindstack.mesh.isosurface` pads with).

    Parameters
    ----------
    volume : ndarray (z, y, x)
        The part's grey volume.
    threshold : float
        The grey level its own mesh used.
    spacing_um_zyx : (sz, sy, sx)
        Voxel spacing, µm.
    origin_mm_xyz : (x, y, z)
        Voxel ``(0, 0, 0)``'s centre in the part's mesh frame, mm.
    """
    vol = np.asarray(volume)
    level = level_for(vol, float(threshold))
    sample = vol[:, ::2, ::2].astype(np.float32).ravel()
    above, below = sample[sample > level], sample[sample <= level]
    scale = 0.5 * (float(np.median(above)) - float(np.median(below))) if len(above) and len(below) else 0.0
    if not np.isfinite(scale) or scale <= 0:
        scale = max(abs(level), 1.0)
    field = (vol.astype(np.float32) - np.float32(level)) / np.float32(scale)
    vmin, vmax = float(field.min()), float(field.max())
    pad = vmin if vmin < 0 else -vmax  # as isosurface: the minimum, or mirrored about the level
    sz, sy, sx = (float(s) / 1000.0 for s in spacing_um_zyx)
    return SeamField(field, (sz, sy, sx), tuple(float(o) for o in origin_mm_xyz), float(level), float(scale),
                     float(pad))


def _check_face_to_face(matrix: np.ndarray, name: str) -> None:
    m = np.asarray(matrix, float)
    if not (np.allclose(m[2, :3], [0.0, 0.0, -1.0], atol=1e-9) and np.allclose(m[:2, 2], 0.0, atol=1e-9)
            and np.allclose(m[3], [0, 0, 0, 1])):
        raise InputError(f"assembly part {name!r}: the seam join needs a face-to-face placement (turned over "
                         f"about an in-plane axis, z' = c - z), not {m.tolist()}")


def _first_slice_z_mm(part: SeamField, matrix: np.ndarray, ref: SeamField) -> float:
    """z (mm, the reference's frame) of a part's first slice placed by ``matrix``
    (``z' = c - z``); an error unless it lies below the reference's first slice."""
    z0p = float(matrix[2, 3]) - part.origin_mm_xyz[2]
    oz = ref.origin_mm_xyz[2]
    if z0p >= oz - 1e-9:
        raise InputError(f"the seam join: a part's first slice (z = {z0p:.4f} mm) is not below the "
                         f"reference's (z = {oz:.4f} mm): the placement does not put the halves face to face")
    return z0p


def _placed_box_voxels(part: SeamField, matrix: np.ndarray, ref: SeamField):
    """``(lo, hi)``: the in-plane box of the part's voxels above its level (any slice),
    placed by ``matrix``, in the reference's voxel indices ``(i, j)`` (floor, ceil); None
    if the part has no such voxel."""
    occ = np.argwhere(np.any(part.field > 0, axis=0))
    if len(occ) == 0:
        return None
    _, psy, psx = part.spacing_mm_zyx
    pox, poy, _ = part.origin_mm_xyz
    _, sy, sx = ref.spacing_mm_zyx
    ox, oy, _ = ref.origin_mm_xyz
    (r0, c0), (r1, c1) = occ.min(axis=0), occ.max(axis=0)
    corners = np.array([[c0, r0], [c1, r0], [c0, r1], [c1, r1]], float) * [psx, psy] + [pox, poy]
    xy = corners @ matrix[:2, :2].T + matrix[:2, 3]
    return np.floor((xy.min(axis=0) - [ox, oy]) / [sx, sy]), np.ceil((xy.max(axis=0) - [ox, oy]) / [sx, sy])


def _deepest_grid_slice(part: SeamField, z0p: float, ref: SeamField) -> int:
    """The reference grid's slice index (0 = the reference's first slice, negative below)
    at or below the background slice beyond the part's last one (its first at ``z0p`` mm)."""
    z_deep = z0p - part.field.shape[0] * part.spacing_mm_zyx[0]
    return int(math.floor((z_deep - ref.origin_mm_xyz[2]) / ref.spacing_mm_zyx[0] + 1e-9))


@dataclass(frozen=True)
class _JoinGrid:
    """The joined field's grid: index ``(i0, j0, k_min)`` of its voxel ``(0, 0, 0)`` on the
    reference's grid, its size ``(ni, nj, nk)`` and per part ``(matrix, z of its first
    slice in mm)`` (None for a part with no voxel above its level)."""

    i0: int
    j0: int
    k_min: int
    ni: int
    nj: int
    nk: int
    placements: list


def _join_grid(ref: SeamField, parts: list[tuple[SeamField, np.ndarray]], margin: int) -> _JoinGrid:
    """The grid of :func:`join_fields`: the reference's voxels, extended in-plane to each
    part's placed box (plus ``margin`` voxels) and in z down to below each part's last slice."""
    nzr, nyr, nxr = ref.field.shape
    lo, hi = np.array([0.0, 0.0]), np.array([nxr - 1.0, nyr - 1.0])
    k_min = 0
    placements = []
    for p, m in parts:
        m = np.asarray(m, float)
        z0p = _first_slice_z_mm(p, m, ref)
        box = _placed_box_voxels(p, m, ref)
        if box is None:
            placements.append(None)
            continue
        lo, hi = np.minimum(lo, box[0]), np.maximum(hi, box[1])
        k_min = min(k_min, _deepest_grid_slice(p, z0p, ref))
        placements.append((m, z0p))
    i0, j0 = int(lo[0]) - margin, int(lo[1]) - margin
    return _JoinGrid(i0=i0, j0=j0, k_min=k_min, ni=int(hi[0]) + margin - i0 + 1, nj=int(hi[1]) + margin - j0 + 1,
                     nk=nzr - k_min, placements=placements)


def _grid_to_part_rc(matrix: np.ndarray, part: SeamField, x0_mm: float, y0_mm: float, sx_mm: float,
                     sy_mm: float) -> np.ndarray:
    """3x3: ``(row, column)`` of the joined grid (voxel ``(0, 0)`` at ``(x0_mm, y0_mm)``,
    spacing ``sx_mm``, ``sy_mm``) -> ``(row, column)`` of the part's slices, through the
    in-plane part of ``matrix`` (part frame -> reference frame, mm)."""
    m = matrix
    _, psy, psx = part.spacing_mm_zyx
    pox, poy, _ = part.origin_mm_xyz
    # output (i, j) -> reference (x, y) mm -> part (x, y) mm -> part (column, row)
    grid = np.array([[sx_mm, 0.0, x0_mm], [0.0, sy_mm, y0_mm], [0.0, 0.0, 1.0]])
    inv = np.linalg.inv(np.array([[m[0, 0], m[0, 1], m[0, 3]], [m[1, 0], m[1, 1], m[1, 3]], [0.0, 0.0, 1.0]]))
    pix = np.array([[1.0 / psx, 0.0, -pox / psx], [0.0, 1.0 / psy, -poy / psy], [0.0, 0.0, 1.0]])
    swap = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return swap @ pix @ inv @ grid @ swap


def _part_plane_sampler(part_field: np.ndarray, grid_to_part_rc: np.ndarray, shape_yx, pad: float):
    """``plane(s)``: the part's slice ``s`` resampled onto the joined grid's plane (bilinear,
    ``pad`` outside it), the last three kept."""
    cache: dict[int, np.ndarray] = {}
    h = grid_to_part_rc

    def plane(s: int) -> np.ndarray:
        if s not in cache:
            if len(cache) > 2:
                cache.pop(min(cache))
            cache[s] = ndi.affine_transform(part_field[s], h[:2, :2], offset=h[:2, 2], output_shape=shape_yx,
                                            order=1, mode="grid-constant", cval=pad)
        return cache[s]

    return plane


def _slab_weight(z_mm: float, z_ref_first_mm: float, z_part_first_mm: float) -> float:
    """Weight of the reference's first slice at ``z_mm`` between the two first slices
    (1 at the reference's, 0 at the part's; the part's weight is 1 minus it)."""
    return (z_mm - z_part_first_mm) / (z_ref_first_mm - z_part_first_mm)


def _interpolated_part_slice(s: float, n_slices: int, plane, pad: float):
    """The part's field at fractional slice index ``0 <= s < n_slices`` (linear between
    slices; beyond the last one towards the background ``pad``)."""
    s0 = min(int(math.floor(s + 1e-9)), n_slices - 1)
    t = s - s0
    nxt = plane(s0 + 1) if s0 + 1 < n_slices else pad
    return plane(s0) if t < 1e-9 else (1.0 - t) * plane(s0) + t * nxt


def _join_part(field: np.ndarray, k_ref: int, ref: SeamField, part: SeamField, matrix: np.ndarray, z0p: float,
               xy0_mm: tuple[float, float], pad: float) -> dict:
    """Put one part into the joined ``field`` below the reference's first slice (grid slice
    ``k_ref``), by the maximum; its first slice is at ``z0p`` mm. Returns its seam record."""
    sz, sy, sx = ref.spacing_mm_zyx
    oz = ref.origin_mm_xyz[2]
    psz, npz = part.spacing_mm_zyx[0], part.field.shape[0]
    plane = _part_plane_sampler(part.field, _grid_to_part_rc(matrix, part, *xy0_mm, sx, sy), field.shape[1:], pad)
    first = plane(0)
    ref_first = field[k_ref].copy()
    for k in range(k_ref - 1, -1, -1):
        z = oz + (k - k_ref) * sz
        s = (z0p - z) / psz  # the part's (fractional) slice index at this grid slice
        if s < 0:  # between the two first slices: interpolated between them
            w = _slab_weight(z, oz, z0p)
            val = w * ref_first + (1.0 - w) * first
        elif s < npz - 1e-9:  # within the part, or between its last slice and the background beyond
            val = _interpolated_part_slice(s, npz, plane, pad)
        else:
            continue
        np.maximum(field[k], val, out=field[k])
    return {"ref_first": ref_first > 0, "part_first": first > 0, "z_ref_first_mm": oz, "z_part_first_mm": z0p,
            "z_split_mm": 0.5 * (oz + z0p), "gap_filled_mm": (oz - z0p) - 0.5 * (sz + psz)}


def join_fields(ref: SeamField, parts: list[tuple[SeamField, np.ndarray]], *, margin: int = 1) -> dict:
    """One field on the reference's voxel grid holding the reference and the parts
    placed face to face with it, so that the two halves of a split are meshed as one.

    Parameters
    ----------
    ref : SeamField
        The reference part (slices ``k >= 0`` of the output grid are its slices, exactly).
    parts : list of (SeamField, matrix)
        Parts placed face to face with the reference: ``matrix`` (4x4, mm) maps the
        part's mesh frame into the reference's own frame, ``z' = c - z`` with an in-plane
        rigid (mirrored) motion (what :func:`face_to_face_matrix` and the seam ICP give).
    margin : int
        Background voxels added around the parts' boxes in-plane.

    Returns
    -------
    dict
        ``field`` (float32 ``(z, y, x)``, level 0), ``spacing_mm_zyx`` (the reference's),
        ``origin_mm_xyz`` (voxel ``(0, 0, 0)``'s centre in the reference's frame), ``pad``,
        ``grid_index0`` (that voxel's index on the reference's grid), ``seams``: per part
        (None if it has no voxel above its level) the first slices' fossil masks on the
        output grid at the split (``ref_first``, ``part_first``; bool ``(y, x)``), the z
        of both first slices, ``z_split_mm`` (midway between them) and the gap filled.

    Notes
    -----
    The grid keeps the reference's voxels where they are (x, y and z spacing and phase);
    each part's slices are resampled onto it in-plane (bilinear, through the placement)
    and interpolated linearly in z where the grid's slices fall between the part's. Grid
    slices between the two first slices are interpolated linearly between the reference's
    first slice and the part's, as marching cubes interpolates between neighbouring
    slices: the halves are joined where both show fossil, and where only one does its
    surface closes in the gap (the cap that stays). Outside a part's volume the field is
    the background (``pad``), so its crop's sides and last slice are capped as in its own
    mesh. Several parts are combined by their maximum (the union of the solids).
    """
    sz, sy, sx = ref.spacing_mm_zyx
    ox, oy, oz = ref.origin_mm_xyz
    nzr, nyr, nxr = ref.field.shape
    pad = float(min([ref.pad] + [p.pad for p, _ in parts]))
    g = _join_grid(ref, parts, margin)
    field = np.full((g.nk, g.nj, g.ni), pad, np.float32)
    kr = -g.k_min  # grid slice of the reference's slice 0
    field[kr:, -g.j0 : -g.j0 + nyr, -g.i0 : -g.i0 + nxr] = ref.field
    x0, y0 = ox + g.i0 * sx, oy + g.j0 * sy
    seams = [None if pl is None else _join_part(field, kr, ref, p, *pl, (x0, y0), pad)
             for (p, _), pl in zip(parts, g.placements, strict=True)]
    return {"field": field, "spacing_mm_zyx": (sz, sy, sx), "origin_mm_xyz": (x0, y0, oz + g.k_min * sz),
            "pad": pad, "seams": seams, "grid_index0": (g.i0, g.j0, g.k_min)}
