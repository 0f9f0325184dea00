"""Registration by slabs (the workflow's five phases, one job per slab for pass 1 and pass 2)
gives register_specimen's results byte for byte, whatever the slab size."""

from __future__ import annotations

import importlib
import json
import os
import pkgutil
from pathlib import Path

import numpy as np
import pytest
from test_register import JITTERS, synth

import grindstack.register
from grindstack import io
from grindstack.geometry import Rigid
from grindstack.params import RegisterParams
from grindstack.register import (
    register_datum,
    register_finish,
    register_fit,
    register_plan,
    register_warp,
    save_fit,
    save_warp,
)
from grindstack.register.pass2 import link_slices
from grindstack.register.specimen import register_specimen
from grindstack.register.stack import fiducial_fit_from_document, load_fit

N = 15
DATUM = 6
HIDDEN = (2, 9, 10, 12)  # no left edge: intensity fallback (9 -> datum 6 in the slab before, 10 -> 9, 12 -> 11)
DROPPED = (3, 4, 5, 7, 8)  # slab [3, 6) of 3 all dropped; slab [6, 9) holds only the datum


def _photos(tmp_path: Path, n: int, hidden=()) -> list[io.SliceFile]:
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(n):
        j = JITTERS[i % len(JITTERS)]
        jitter = Rigid(j.angle_deg * (1 + i % 3) / 2, j.dx_px + i % 3, j.dy_px - i % 2, j.centre)
        block = (-60.0, 30.0) if i in hidden else (40.0, 30.0)
        io.write_image(d / f"slice_{i + 1:04d}.png", synth(jitter=jitter, seed=20 + i, block=block))
    return io.discover_slices(d, order="ascending", allow_gaps=False)


def _corrections(tmp_path: Path, dropped, shifted: int) -> Path:
    rows = "".join(f"slice_{i + 1:04d}\t0\t0\t0\t1\n" for i in dropped)
    p = tmp_path / "corrections.tsv"
    p.write_text(f"slice\tdx_px\tdy_px\tangle_deg\tdrop\nslice_{shifted + 1:04d}\t1.5\t-0.5\t0.2\t0\n" + rows)
    return p


def _outputs(root: Path) -> dict:
    return {"transforms_tsv": root / "transforms.tsv", "drift_png": root / "drift.png",
            "residual_png": root / "residual.png"}


def _whole(slices, params, root: Path, corrections, threads=2) -> Path:
    """register_specimen into ``root/slices`` (the workflow's register_single), its datum and
    plan documents into ``root/plan``."""
    register_specimen(slices, root / "slices", params=params, crop_json=root / "crop.json",
                      corrections_tsv=corrections, threads=threads, qc_strict=False, specimen="S",
                      datum_json=root / "plan" / "datum.json", plan_json=root / "plan" / "plan.json", **_outputs(root))
    return root


def _by_slabs(slices, params, root: Path, corrections, size: int, threads=2) -> Path:
    """The five phases as the workflow runs them: every document through its file, pass 1 and
    pass 2 slab by slab (``size`` positions each), the slices folder linked from the slabs'."""
    plan_dir = root / "plan"
    slabs = [range(a, min(a + size, len(slices))) for a in range(0, len(slices), size)]
    io.write_json(plan_dir / "datum.json", register_datum(slices, params=params, corrections_tsv=corrections,
                                                          threads=threads))
    datum = json.loads((plan_dir / "datum.json").read_text())
    fits = []
    for k, pos in enumerate(slabs):
        fits.append(plan_dir / f"fit_{k:04d}.npz")
        save_fit(fits[-1], register_fit(slices, pos, datum, params=params, threads=threads))
    io.write_json(plan_dir / "plan.json", register_plan(slices, datum, fits, params=params, specimen="S",
                                                        threads=threads, **_outputs(root)))
    plan = json.loads((plan_dir / "plan.json").read_text())
    warps, dirs = [], []
    for k, pos in enumerate(slabs):
        dirs.append(root / "slabs" / f"{k:04d}")
        warps.append(plan_dir / f"warp_{k:04d}.npz")
        save_warp(warps[-1], register_warp(slices, pos, plan, dirs[-1], threads=threads))
    register_finish(slices, plan, warps, params=params, slices_dir=root / "slices", crop_json=root / "crop.json",
                    slab_dirs=dirs, qc_strict=False, specimen="S", **_outputs(root))
    return root


def _files(root: Path) -> dict[str, bytes]:
    """The registered slices, the table, the crop and the datum and plan documents (the run's
    folder named ``<OUT>``)."""
    out = {f"slices/{p.name}": p.read_bytes() for p in sorted((root / "slices").iterdir())}
    for name in ("transforms.tsv", "crop.json", "plan/datum.json", "plan/plan.json"):
        out[name] = (root / name).read_bytes().replace(str(root).encode(), b"<OUT>")
    return out


@pytest.fixture(scope="module")
def fiducial_stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("slabs")
    slices = _photos(tmp, N, HIDDEN)
    corrections = _corrections(tmp, DROPPED, shifted=11)
    params = RegisterParams(method="fiducial", datum=DATUM)
    return tmp, slices, params, corrections, _files(_whole(slices, params, tmp / "whole", corrections))


def test_the_stack_has_the_cases_slabs_must_survive(fiducial_stack):
    _, _, _, _, ref = fiducial_stack
    header, *rows = (line.split("\t") for line in ref["transforms.tsv"].decode().splitlines())
    method = {int(r[header.index("slice")]): r[header.index("method")] for r in rows}
    assert [i for i, m in method.items() if m == "intensity-fallback"] == list(HIDDEN)
    assert [i for i, m in method.items() if m == "fiducial"] == [0, 1, 6, 11, 13, 14]
    assert sorted(k for k in ref if k.startswith("slices/")) == [
        f"slices/slice_{i + 1:04d}.png" for i in range(N) if i not in DROPPED]


@pytest.mark.parametrize("size,threads", [(N, 2), (3, 1), (7, 2)])
def test_slabs_give_the_whole_runs_bytes(fiducial_stack, size, threads):
    tmp, slices, params, corrections, ref = fiducial_stack
    root = _by_slabs(slices, params, tmp / f"slabs{size}", corrections, size, threads=threads)
    got = _files(root)
    assert got.keys() == ref.keys()
    assert [k for k in ref if got[k] != ref[k]] == []
    # registered/slices holds hard links to the slabs' files
    png = root / "slices" / "slice_0010.png"
    slab = root / "slabs" / f"{9 // size:04d}" / "slice_0010.png"
    assert os.stat(png).st_ino == os.stat(slab).st_ino and os.stat(png).st_nlink == 2


def test_intensity_chain_across_slabs(tmp_path):
    """Neighbour pairs and keyframes whose references lie in other slabs, a dropped slice at a
    slab border, the datum alone at the start of its slab."""
    slices = _photos(tmp_path, 12)
    corrections = _corrections(tmp_path, (5, 8), shifted=2)
    params = RegisterParams(method="intensity", datum=6)
    ref = _files(_whole(slices, params, tmp_path / "whole", corrections))
    got = _files(_by_slabs(slices, params, tmp_path / "slabs", corrections, 3))
    assert got.keys() == ref.keys() and [k for k in ref if got[k] != ref[k]] == []


def _photo_readers() -> list:
    """The registration's modules that read photos (each looks ``read_slice`` up itself)."""
    found = []
    for info in pkgutil.iter_modules(grindstack.register.__path__, "grindstack.register."):
        module = importlib.import_module(info.name)
        if getattr(module, "read_slice", None) is io.read_slice:
            found.append(module)
    assert found
    return found


def test_plan_and_finish_read_no_photo(fiducial_stack, monkeypatch, tmp_path):
    """The specimen-wide phases after pass 1 work from the documents alone."""
    _, slices, params, corrections, ref = fiducial_stack
    datum = register_datum(slices, params=params, corrections_tsv=corrections)
    fits = [register_fit(slices, range(a, min(a + 5, N)), datum, params=params) for a in range(0, N, 5)]
    warps = []

    def no_photo(*_):
        raise AssertionError("a photo was read")

    with monkeypatch.context() as m:
        for module in _photo_readers():
            m.setattr(module, "read_slice", no_photo)
        plan = register_plan(slices, datum, fits, params=params, specimen="S", **_outputs(tmp_path))
    warps = [register_warp(slices, range(0, N), plan, tmp_path / "slices")]
    for module in _photo_readers():
        monkeypatch.setattr(module, "read_slice", no_photo)
    register_finish(slices, plan, warps, params=params, slices_dir=tmp_path / "slices", crop_json=tmp_path / "crop.json",
                    qc_strict=False, specimen="S", **_outputs(tmp_path))
    assert (tmp_path / "transforms.tsv").read_bytes() == ref["transforms.tsv"]


def test_missing_slab_and_stale_documents_are_refused(fiducial_stack, tmp_path):
    _, slices, params, corrections, _ = fiducial_stack
    datum = register_datum(slices, params=params, corrections_tsv=corrections)
    fits = [register_fit(slices, range(a, min(a + 5, N)), datum, params=params) for a in range(0, N, 5)]
    with pytest.raises(io.InputError, match=r"missing \['slice_0011'.*rerun register_fit"):
        register_plan(slices, datum, fits[:2], params=params, **_outputs(tmp_path))
    with pytest.raises(io.InputError, match="not those the registration's documents were made from"):
        register_fit(slices[:-1], range(0, 5), datum, params=params)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(io.InputError, match=r"bad\.npz: not a registration fit document"):
        load_fit(tmp_path / "bad.npz")
    save_warp(tmp_path / "w.npz", {"kind": np.array("warp")})
    with pytest.raises(io.InputError, match=r"w\.npz: not a registration fit document"):
        load_fit(tmp_path / "w.npz")


def test_fit_document_round_trip(fiducial_stack, tmp_path):
    _, slices, params, corrections, _ = fiducial_stack
    datum = register_datum(slices, params=params, corrections_tsv=corrections)
    doc = register_fit(slices, range(9, 12), datum, params=params)
    save_fit(tmp_path / "f.npz", doc)
    back = load_fit(tmp_path / "f.npz")
    assert back.keys() == doc.keys()
    assert all(np.array_equal(back[k], doc[k], equal_nan=back[k].dtype.kind == "f") for k in doc)
    assert back["index"].tolist() == [9, 10, 11] and back["ok"].tolist() == [False, False, True]
    assert back["towards"].tolist() == [6, 9, -1]  # 9's neighbour towards the datum lies in another slab
    assert str(back["error"][0]) and str(back["error"][2]) == ""
    assert fiducial_fit_from_document(datum["datum_fit"]).corner == "top-left"


def test_link_slices_copies_where_links_fail(tmp_path, monkeypatch):
    a, b = tmp_path / "0000", tmp_path / "0001"
    a.mkdir()
    b.mkdir()
    (a / "s1.png").write_bytes(b"one")
    (b / "s2.png").write_bytes(b"two")
    (b / "stray.png").write_bytes(b"x")

    def refuse(*_):
        raise OSError("cross-device link")

    monkeypatch.setattr(os, "link", refuse)
    link_slices([a, b], ["s1", "s2"], tmp_path / "slices")
    assert sorted(p.name for p in (tmp_path / "slices").iterdir()) == ["s1.png", "s2.png"]
    assert (tmp_path / "slices" / "s2.png").read_bytes() == b"two"
    assert os.stat(tmp_path / "slices" / "s2.png").st_nlink == 1
    (a / "s2.png").write_bytes(b"again")
    with pytest.raises(io.InputError, match="s2.png in two slab folders"):
        link_slices([a, b], ["s1", "s2"], tmp_path / "slices")
    with pytest.raises(io.InputError, match="s3.png missing"):
        link_slices([a, b], ["s1", "s3"], tmp_path / "slices")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0000", "0001", "slices"]  # no temporary folder left
