"""Compact pieces kept by size but away from the body (issue #28): a stray grain of the
matrix (bright, steady, seen in a few slices) and faint speckle go, reported with their
evidence; a compact fossil piece through many slices, a piece next to the body and a
cavity stay (grindstack.pieces.screen_compact through grindstack.mesh.split_islands)."""

from __future__ import annotations

import numpy as np
import pytest

from grindstack import mesh as M
from grindstack import pieces as P
from grindstack.mesh import islands as I
from grindstack.mesh.checks import islands_removed_check
from grindstack.mesh.islands import split_islands
from grindstack.mesh.pipeline import volume_view

THRESHOLD = 120.0


def _disc(shape, z0, z1, cy, cx, r):
    z, y, x = np.ogrid[: shape[0], : shape[1], : shape[2]]
    return ((y - cy) ** 2 + (x - cx) ** 2 <= r * r) & (z >= z0) & (z <= z1)


def _grains_volume(seed: int = 0) -> np.ndarray:
    """Matrix 80 ± 8 (1 mm voxels), a ball of radius 12 (220) at x 20 with a cavity of
    radius 5 inside, and four short discs of radius 3: a grain (220, slices 18-20, far), a
    faint blob (126, 0.75 sigma above the threshold, slices 10-22, far), a fossil piece
    (220, slices 14-26, far) and a grain 2 voxels from the ball (220, slices 19-21)."""
    rng = np.random.default_rng(seed)
    shape = (40, 64, 96)
    z, y, x = np.ogrid[: shape[0], : shape[1], : shape[2]]
    r2 = (z - 20) ** 2 + (y - 32) ** 2 + (x - 20) ** 2
    vol = rng.normal(80, 8, shape)
    vol[(r2 <= 144) & (r2 > 25)] = 220
    vol[_disc(shape, 18, 20, 10, 60, 3)] = 220
    vol[_disc(shape, 10, 22, 50, 60, 3)] = 126
    vol[_disc(shape, 14, 26, 32, 80, 3)] = 220
    vol[_disc(shape, 19, 21, 32, 37, 3)] = 220
    return np.clip(np.round(vol), 0, 255).astype(np.uint8)


def _split(vol, view=True, **kw):
    v, f = M.isosurface(vol, THRESHOLD, (1.0, 1.0, 1.0), True)
    vv = volume_view(vol, THRESHOLD, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)) if view else None
    return split_islands(v, f, **{"min_island_voxels": 40, **kw}, voxel_mm3=1.0, voxel_mm=1.0, view=vv)


def _centres(verts, faces):
    n, lab = M.connected_components(verts, faces)
    return [verts[np.unique(faces[lab == c])].mean(axis=0) for c in range(n)]  # x, y, z mm


def test_stray_grain_and_faint_blob_removed_fossil_piece_near_grain_and_cavity_kept():
    kv, kf, rv, rf, rep = _split(_grains_volume())
    kept = np.array(_centres(kv, kf))
    near = lambda pts, xy: bool(np.any(np.hypot(pts[:, 0] - xy[0], pts[:, 1] - xy[1]) < 2))  # noqa: E731
    assert rep["kept"] == 4, rep  # the ball, its cavity, the fossil piece, the grain next to the ball
    assert near(kept, (80, 32)) and near(kept, (37, 32)) and near(kept, (20, 32))
    assert not near(kept, (60, 10)) and not near(kept, (60, 50))
    gone = {round((r["bbox_mm"]["min"][1] + r["bbox_mm"]["max"][1]) / 2): r for r in rep["rejected_by_rule"]}
    grain, faint = gone[10], gone[50]  # by the y of their boxes' centres (mm)
    assert "stray grain" in grain["why"] and grain["slices"] <= P.GRAIN_MAX_SLICES and grain["rule"] == "compact"
    assert grain["contrast_sigma"] > 10 and grain["body_distance_px"] > 20
    assert "too faint" in faint["why"] and faint["contrast_sigma"] < 1.5 and faint["slices"] > P.GRAIN_MAX_SLICES
    assert grain["thumbnail"].ndim == 3 and rep["kept_by_rule"] == []  # removed only, nothing kept by the rule
    removed = np.array(_centres(rv, rf))  # both are in the removed mesh, where the user can look
    assert near(removed, (60, 10)) and near(removed, (60, 50))


def test_without_the_volume_or_switched_off_size_alone_decides():
    for kw in ({"view": False}, {"screen_grains": False}):
        _, _, _, _, rep = _split(_grains_volume(), **kw)
        assert rep["kept"] == 6 and rep["rejected_by_rule"] == [], kw


@pytest.mark.parametrize("contrast, slices, kept", [(8.0, 3, False), (8.0, 6, True), (2.0, 12, False),
                                                    (3.0, 6, True)])
def test_compact_verdict(contrast, slices, kept):
    ev = {"contrast_sigma": contrast, "slices": slices, "body_distance_px": 30.0, "at_stack_end": True}
    ok, why = P.compact_verdict(ev)
    assert ok is kept and f"{slices} slices" in why and "30.0 px" in why


def _removed_check(rep):
    c = islands_removed_check(rep, {})
    return c.level, c.message, c.fix


def test_removed_pieces_counted_by_why_they_went_in_full(monkeypatch):
    """The report counts the pieces removed below the floors and those the grain screen
    removed apart, in full even where the lists stop (``REPORT_PIECES``)."""
    monkeypatch.setattr(I, "REPORT_PIECES", 1)
    _, _, _, _, rep = _split(_grains_volume())
    size, screen = rep["by_size"], rep["by_screen"]
    assert len(rep["rejected_by_rule"]) == 1 and screen["removed"] == 2  # the grain and the faint blob
    assert size["removed"] + screen["removed"] == rep["removed"]
    assert size["mm3"] + screen["mm3"] == pytest.approx(rep["removed_mm3"])
    assert size["largest"] is None or size["largest"]["volume_mm3"] < rep["floor_mm3"]  # all below the floor
    assert screen["largest"]["volume_mm3"] > rep["floor_mm3"]  # the screened ones were above it
    assert screen["clear"] == 1 and 200 < screen["clear_mm3"] < 450  # the faint blob (0.75 sigma, 13 slices)
    assert 50 < screen["unclear_largest"]["volume_mm3"] < 120  # the bright grain (3 slices)


def test_island_warning_names_the_screen_for_screened_pieces_and_the_floor_for_small_ones():
    """The bright grain (> 1 % of the ball) is counted and named with its fix
    (mesh.screen_grains: false); the faint blob alone, speckle beyond doubt, is no warning
    (it was one: 5 % of the ball); pieces the floor removed are named with min_island_voxels."""
    level, message, fix = _removed_check(_split(_grains_volume())[4])
    assert level == "warning" and "2 pieces above the floor were removed by the grain screen" in message
    assert "1 of them" in message and "speckle beyond doubt" in message and "mesh.screen_grains: false" in fix
    assert "pieces below the size floor 40 mm³" in message
    vol = _grains_volume()
    vol[_disc(vol.shape, 18, 20, 10, 60, 3)] = 80  # no grain: the faint blob is the only screened piece
    rep = _split(vol)[4]
    assert rep["by_screen"]["removed"] == 1 and rep["by_screen"]["clear"] == 1
    assert rep["by_screen"]["mm3"] / rep["largest_kept_mm3"] > I.REMOVED_PIECE_WARN
    assert _removed_check(rep)[0] == "ok"
    rep = _split(vol, screen_grains=False, min_island_voxels=400)[4]  # the fossil piece (~370 voxels) goes by size
    level, message, fix = _removed_check(rep)
    assert rep["by_screen"]["removed"] == 0 and level == "warning"
    assert "below the size floor 400 mm³" in message and "min_island_voxels" in fix and "screen_grains" not in fix


def test_every_piece_kept_by_the_rule_is_listed_the_removed_only_the_largest():
    """#28 item 1: a user checks each piece a rule kept, so ``kept_by_rule`` lists all of them
    (with its box), however many; the removed ones stop at ``REPORT_PIECES``."""
    from types import SimpleNamespace

    from grindstack.mesh.islands import REPORT_PIECES, judged_records

    n = 3 * REPORT_PIECES
    comps = SimpleNamespace(n=n, volume_mm3=np.arange(n, dtype=float) + 1, faces=np.full(n, 40),
                            lo_mm=np.zeros((n, 3)), hi_mm=np.ones((n, 3)), elongation=np.full(n, 6.0))
    records = {c: {"kept": c % 2 == 0, "rule": "evidence", "why": "tube"} for c in range(n)}
    kept = judged_records(comps, records, True)
    removed = judged_records(comps, records, False)
    assert len(kept) == n // 2 > REPORT_PIECES and all("bbox_mm" in r for r in kept)
    assert len(removed) == REPORT_PIECES
    assert [r["volume_mm3"] for r in kept] == sorted((r["volume_mm3"] for r in kept), reverse=True)
