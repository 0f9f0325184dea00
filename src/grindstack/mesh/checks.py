"""The mesh's quality checks (:func:`mesh_checks`): the fossil touching the volume's faces
(:func:`boundary_occupancy`), pieces kept by the elongation rule far from the body
(:func:`kept_by_rule_check`), the pieces removed below the size floors and by the grain screen
(:func:`islands_removed_check`), an empty or block-sized surface, smoothing's volume change and the
mesh's topology.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from grindstack.mesh.islands import REMOVED_PIECE_WARN, REMOVED_WARN_SHARE, SCREEN_CLEAR_SIGMA
from grindstack.mesh.slabs import iter_slabs
from grindstack.qc import Check, check


def boundary_occupancy(volume, threshold: float) -> dict[str, float]:
    """Share of each of the volume box's six faces (``z0``, ``z1``, ``y0``, ``y1``, ``x0``,
    ``x1``) whose voxels lie above ``threshold``: a surface that runs along most of all six
    is the block, not a fossil. Read slab by slab."""
    nz, ny, nx = (int(n) for n in volume.shape)
    count = dict.fromkeys(("z0", "z1", "y0", "y1", "x0", "x1"), 0)
    for z0, sub in iter_slabs(volume):
        m = sub > threshold
        if z0 == 0:
            count["z0"] = int(np.count_nonzero(m[0]))
        if z0 + len(m) == nz:
            count["z1"] = int(np.count_nonzero(m[-1]))
        for key, face in (("y0", m[:, 0]), ("y1", m[:, -1]), ("x0", m[:, :, 0]), ("x1", m[:, :, -1])):
            count[key] += int(np.count_nonzero(face))
    size = {"z0": ny * nx, "z1": ny * nx, "y0": nz * nx, "y1": nz * nx, "x0": nz * ny, "x1": nz * ny}
    return {k: float(np.float64(count[k]) / size[k]) for k in count}


KEPT_FAR_PX = 10.0  # a piece kept by the rule farther than this (in-plane px) from the body is a warning


def kept_by_rule_check(islands: dict, figure: str | None) -> Check:
    """The ``kept_by_rule`` check: how many pieces below the size floors the island rule
    kept (:func:`split_islands`), each listed with its box (mm), evidence and thumbnail in
    the stats; a warning when one lies farther than :data:`KEPT_FAR_PX` from the main body
    or was kept by its shape alone (no volume to judge by), otherwise ok with the record."""
    kept = islands.get("kept_by_rule", [])
    far = [r for r in kept if r.get("body_distance_px", np.inf) > KEPT_FAR_PX]
    where = "; ".join(f"{np.round(r['bbox_mm']['min'], 2).tolist()} .. {np.round(r['bbox_mm']['max'], 2).tolist()} mm"
                      + (f" ({r['body_distance_px']:.0f} px from the body)" if "body_distance_px" in r else "")
                      for r in kept)
    bad = bool(far) or (bool(kept) and islands.get("rule") == "shape")
    message = (f"{len(kept)} piece(s) below the size floors kept as thin tubes or spines: {where}" if kept else "")
    c = check("mesh", "kept_by_rule", len(kept), f"kept pieces within {KEPT_FAR_PX:g} px of the body", unit="pieces",
              bad=bad, level="warning", message=message,
              fix="look at their thumbnails in the QC report (mesh/<recon>_pieces/); if they are not fossil, set "
                  "mesh.keep_elongated: false or raise the threshold", figure=figure)
    return c if bad or not kept else replace(c, message=message)  # ok: the decision stays on record


def _where(r: dict) -> str:
    return f"{np.round(r['bbox_mm']['min'], 2).tolist()} .. {np.round(r['bbox_mm']['max'], 2).tolist()} mm"


def removal_groups_of(islands: dict) -> tuple[dict, dict]:
    """``(by_size, by_screen)`` of an island report (:func:`grindstack.mesh.islands.removal_groups`);
    a report without them (made before the grain screen) counts every removed piece by size."""
    big = islands["largest_removed"][0] if islands.get("largest_removed") else None
    size = islands.get("by_size") or {"removed": islands["removed"], "mm3": islands["removed_mm3"], "largest": big}
    screen = islands.get("by_screen") or {"removed": 0, "mm3": 0.0, "largest": None, "clear": 0, "clear_mm3": 0.0,
                                          "unclear_largest": None}
    return size, screen


def _removed_message(islands: dict, size: dict, screen: dict, share: float, reference: float) -> str:
    parts = [f"{size['removed']} pieces below the size floor {islands['floor_mm3']:.3g} mm³ were removed, "
             f"{size['mm3']:.3g} mm³ in all" + (f", the largest {size['largest']['volume_mm3']:.3g} mm³ at "
                                                f"{_where(size['largest'])}" if size.get("largest") else "")]
    if screen["removed"]:
        parts.append(f"{screen['removed']} pieces above the floor were removed by the grain screen as stray grains or "
                     f"speckle blobs, {screen['mm3']:.3g} mm³ in all, the largest {screen['largest']['volume_mm3']:.3g}"
                     f" mm³ at {_where(screen['largest'])} ({screen['clear']} of them, {screen['clear_mm3']:.3g} mm³, speckle "
                     f"beyond doubt with a core <= {SCREEN_CLEAR_SIGMA:g} sigma above the threshold, not counted; each "
                     "is listed with its box, figures and thumbnail in the QC report)")
    return "; ".join(parts) + (f"; counted: {100 * share:.1f} % of the {reference:.3g} mm³ the size floors kept "
                               f"({islands.get('kept_elongated', 0)} below the floors kept by the rule)")


def islands_removed_check(islands: dict, figures: dict) -> Check:
    """The ``islands_removed`` check of an island report (:func:`grindstack.mesh.islands.island_report`):
    a warning when what was removed, counted against what the size floors kept, is more than
    :data:`REMOVED_WARN_SHARE`, or one such piece is at least :data:`REMOVED_PIECE_WARN` of the
    largest kept piece. Counted: the pieces below the floors and those the grain screen removed,
    except the screened ones whose core is at most :data:`SCREEN_CLEAR_SIGMA` sigma above the
    threshold (speckle beyond doubt: the screen's evidence is strong, the demo's two such blobs
    would otherwise warn on every run). The message and fix name both groups."""
    size, screen = removal_groups_of(islands)
    reference = islands["kept_mm3"] + screen["mm3"]  # the kept pieces and those the screen then removed
    counted = size["mm3"] + screen["mm3"] - screen["clear_mm3"]
    share = counted / reference if reference else 0.0
    largest = max([g["volume_mm3"] for g in (size.get("largest"), screen.get("unclear_largest")) if g], default=0.0)
    big_share = largest / islands["largest_kept_mm3"] if islands.get("largest_kept_mm3") else 0.0
    fixes = (["small pieces: look at them in the removed-islands PLY and keep them with a lower "
              "mesh.min_island_voxels / min_island_fraction (sheet column min_island_voxels)"] if size["removed"] else [])
    fixes += (["screened pieces: look at their thumbnails in the QC report (mesh/<recon>_pieces/removed_*.png) and, "
               "if they are fossil, set mesh.screen_grains: false"] if screen["removed"] else [])
    return check("mesh", "islands_removed", islands["removed"],
                 f"removed volume (below the floors, and screened unless speckle beyond doubt) <= "
                 f"{100 * REMOVED_WARN_SHARE:g} % of what the size floors kept, no such piece >= "
                 f"{100 * REMOVED_PIECE_WARN:g} % of the largest", unit="pieces",
                 bad=share > REMOVED_WARN_SHARE or big_share >= REMOVED_PIECE_WARN, level="warning",
                 message=_removed_message(islands, size, screen, share, reference), fix="; ".join(fixes),
                 figure=figures.get("removed"))


BLOCK_FACE_SHARE = 0.5  # the mesh is the block when every face of the box is at least this much fossil
SMOOTH_WARN_PCT = 2.0  # smoothing that changes the volume by more than this (%) is a warning


def tube_level_check(tube: dict | None) -> Check:
    """The informative entry of the tube-aware level (``mesh.tube_level``,
    :func:`grindstack.mesh.tube_level.tube_raise`'s report): the voxels it raised, and whether
    its noise guard let it act and why."""
    tube = tube or {"delta_sigma": 0.0, "guard": "off", "why": "not run", "voxels_raised": 0}
    how = (f"informative: mesh.tube_level {tube['delta_sigma']:g} sigma, guard {tube['guard']} ({tube['why']})"
           + (f", {tube['runs_raised']} runs raised by {tube['raise_grey']:g} grey" if tube["voxels_raised"] else ""))
    return Check("mesh", "tube_level_voxels_raised", int(tube["voxels_raised"]), how, unit="voxels")


def mesh_checks(stats: dict, islands: dict, occupancy: dict[str, float], *, close_boundary: bool,
                figures: dict[str, str]) -> list:
    """The mesh gates (see :mod:`grindstack.qc`): the mesh is the block, the islands removed
    (what and how much) and whether a capped mesh is watertight.

    Parameters
    ----------
    stats : dict
        :func:`mesh_stats` of the final mesh.
    islands : dict
        The report of :func:`split_islands`.
    occupancy : dict
        :func:`boundary_occupancy` of the volume at the threshold.
    close_boundary : bool
        ``mesh.close_boundary`` (a capped mesh should be watertight).
    figures : dict
        ``contact_sheet`` and ``removed``: what to look at.
    """
    least = min(occupancy.values())
    out = [check("mesh", "mesh_is_block", round(100 * least, 2),
                 f"< {100 * BLOCK_FACE_SHARE:.0f} % fossil on at least one face of the volume box", unit="%",
                 bad=least >= BLOCK_FACE_SHARE,
                 message=f"the surface runs along all six faces of the volume box (each at least {100 * least:.0f} % "
                         f"above the threshold): the mesh is the block, not the fossil",
                 fix="change the threshold (sheet column threshold), the channel, invert or flatten_sigma_px",
                 figure=figures.get("contact_sheet"))]
    out.append(islands_removed_check(islands, figures))
    out.append(kept_by_rule_check(islands, figures.get("pieces")))
    change = float(stats.get("smoothing", {}).get("volume_change_pct", 0.0))
    out.append(check("mesh", "smoothing_volume_change", round(change, 3), f"within ±{SMOOTH_WARN_PCT:g} %", unit="%",
                     bad=abs(change) > SMOOTH_WARN_PCT, level="warning",
                     message=f"smoothing changed the enclosed volume by {change:+.1f} % (thin parts, a voxel or two "
                             "across, shrink)",
                     fix="lower mesh.smooth_iterations, or set mesh.smooth_method: none for wire-thin structures"))
    out.append(Check("mesh", "components", stats["components"], "informative", unit="pieces"))
    out.append(tube_level_check(stats.get("tube_level")))
    out.append(check("mesh", "watertight", bool(stats["watertight"]), "true with close_boundary",
                     bad=close_boundary and not stats["watertight"], level="warning",
                     message=f"the capped mesh is not watertight ({stats['boundary_edges']} boundary and "
                             f"{stats['non_manifold_edges']} non-manifold edges)",
                     fix="it will not print as is: repair it in a mesh editor, or report the specimen"))
    return out
