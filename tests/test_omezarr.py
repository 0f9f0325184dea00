"""The volume as OME-Zarr, built slab by slab: byte-identity of the TIFF/NRRD/JSON with the
volume module before the slabs (commit 631718f), slab sizes that give the same bytes, the
OME-Zarr as ome-zarr's reader sees it, the pyramid against a direct block mean, streamed
exports, the threshold from the OME-Zarr, and gather_volume's memory."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from ome_zarr.io import parse_url
from ome_zarr.reader import Reader

from grindstack import omezarr
from grindstack.imaging import block_mean
from grindstack.io import InputError, read_volume_tiff, write_image, write_volume_nrrd, write_volume_tiff
from grindstack.params import ThresholdParams, VolumeParams
from grindstack.volume import build_volume_slab, choose_threshold, gather_volume
from grindstack.volume.build import build_volume

REPO = Path(__file__).resolve().parents[1]
BASE = "631718f"  # the volume module before the slabs


def _git_show(path: str) -> str:
    try:
        return subprocess.run(["git", "-C", str(REPO), "show", f"{BASE}:{path}"], check=True, capture_output=True,
                              text=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f"the old module {BASE}:{path} is not in this checkout's history")


def _load(name: str, source: str):
    spec = importlib.util.spec_from_loader(name, loader=None)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    exec(compile(source, f"<{name}>", "exec"), mod.__dict__)
    return mod


@pytest.fixture(scope="module")
def old_volume():
    """The volume module of 631718f, writing with the io module of 631718f."""
    _load("old_io", _git_show("src/grindstack/io.py"))
    return _load("old_volume", _git_show("src/grindstack/volume.py").replace("from grindstack.io import",
                                                                            "from old_io import"))


# ----------------------------------------------------------------------------- inputs


def _colour_slice(rng, i, h=40, w=48):
    """A beige matrix with an uneven light, a dark fossil that moves with the slice, noise."""
    y, x = np.mgrid[0:h, 0:w]
    img = np.empty((h, w, 3), np.float64)
    img[:] = (205, 185, 160)
    img += (x / w * 30)[:, :, None]
    fossil = (y - 12 - i) ** 2 + (x - 20 - i) ** 2 < 60
    img[fossil] = (60, 45, 40)
    img += rng.normal(0, 6, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _grey_slice(rng, i, h=36, w=44):
    y, x = np.mgrid[0:h, 0:w]
    img = 8000 + 200 * rng.normal(size=(h, w))
    img[(y - 18) ** 2 + (x - 15 - i) ** 2 < 50] = 40000
    return np.clip(np.rint(img), 0, 65535).astype(np.uint16)


def _stack(folder: Path, n: int, kind: str = "colour", seed: int = 0) -> list[Path]:
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        p = folder / f"slice_{i + 1:04d}.png"
        write_image(p, _colour_slice(rng, i) if kind == "colour" else _grey_slice(rng, i))
        paths.append(p)
    return paths


def _mask(path: Path, hw, erase=None, brighten=None):
    m = np.full((*hw, 3), 255, np.uint8)  # white: untouched
    if erase:
        y0, y1, x0, x1 = erase
        m[y0:y1, x0:x1] = (255, 0, 0)
    if brighten:
        y0, y1, x0, x1 = brighten
        m[y0:y1, x0:x1] = (0, 255, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, m)
    return path


def _build_case(tmp_path: Path, case: str) -> dict:
    """One build's inputs: ``paths`` (kept slices), ``params`` and the keyword arguments."""
    kw = {"pixel_size_um": 12.5, "slice_spacing_um": 40.0}
    if case == "grey":
        return {"paths": _stack(tmp_path / "s", 7, "grey"), "params": VolumeParams(), **kw}
    paths = _stack(tmp_path / "s", 11)
    params = VolumeParams()  # colour: invert and flattening auto
    if case == "xy2":
        params = VolumeParams(xy_factor=2, channel="luminance")
    elif case == "z3":
        params = VolumeParams(z_factor=3, invert=True, flatten_sigma_px=0)  # 11 slices: 2 left over
    elif case == "dropped":
        # 14 positions: the first, one at the edge of 3-slices slabs (5, 6) and the last dropped
        return {"paths": paths, "params": VolumeParams(z_factor=3), "dropped_positions": [0, 5, 6, 13], **kw}
    elif case == "masks":
        names = [p.stem for p in paths]
        masks = {names[2]: _mask(tmp_path / "m" / f"{names[2]}.png", (40, 48), erase=(10, 20, 15, 30)),
                 names[7]: _mask(tmp_path / "m" / f"{names[7]}.png", (40, 48), brighten=(0, 5, 0, 48))}
        return {"paths": paths, "params": VolumeParams(z_factor=2), "masks": masks, "dropped_positions": [3], **kw}
    elif case == "dissection":
        names = [p.stem for p in paths]
        dm = _mask(tmp_path / "dm" / f"{names[4]}.png", (40, 48), erase=(0, 40, 0, 10))
        diss = {"name": "head", "mask_dir": str(tmp_path / "dm"), "slices": [2, 8], "roi": [4, 2, 40, 30],
                "roi_mode": "keep", "masks": {names[4]: dm}}
        masks = {names[1]: _mask(tmp_path / "m" / f"{names[1]}.png", (40, 48), brighten=(5, 9, 5, 9))}
        return {"paths": paths, "params": VolumeParams(z_factor=2, xy_factor=2), "masks": masks, "dissection": diss,
                "dropped_positions": [4], **kw}
    return {"paths": paths, "params": params, **kw}


CASES = ["colour_auto", "grey", "xy2", "z3", "dropped", "masks", "dissection"]


def _outs(folder: Path) -> tuple[Path, Path, Path]:
    return folder / "whole.tif", folder / "whole.nrrd", folder / "whole.json"


def _bytes(paths) -> list[bytes]:
    return [Path(p).read_bytes() for p in paths]


def _run_new(case: dict, folder: Path, **extra):
    kw = {k: v for k, v in case.items() if k not in ("paths", "params")}
    build_volume(case["paths"], *_outs(folder), case["params"], **kw, **extra)


@pytest.mark.parametrize("name", CASES)
def test_build_volume_bytes_as_before_the_slabs(tmp_path, old_volume, name):
    case = _build_case(tmp_path, name)
    kw = {k: v for k, v in case.items() if k not in ("paths", "params")}
    old_volume.build_volume(case["paths"], *_outs(tmp_path / "old"), case["params"], **kw)
    _run_new(case, tmp_path / "new")
    old, new = _bytes(_outs(tmp_path / "old")), _bytes(_outs(tmp_path / "new"))
    assert [o == n for o, n in zip(old[:2], new[:2], strict=True)] == [True, True]
    info = json.loads(new[2])
    # the JSON as before, less the keys added since (key-slice interpolation: off in every case;
    # the resampling noise equalisation: no warps given, so nothing equalised; the segmentation:
    # the threshold's)
    later = {k: info.pop(k) for k in ("interpolate", "n_interpolated", "resampling", "segment", "uncertain_pixels")}
    assert later == {"interpolate": False, "n_interpolated": 0,
                     "resampling": {"equalised": False, "reason": "no registration warps off the pixel grid"},
                     "segment": "threshold", "uncertain_pixels": {}}
    if info["dissection"] is not None:
        assert info["dissection"].pop("interpolate") is False
    assert info == json.loads(old[2])
    assert info["n_slices_in"] == len(case["paths"])
    if name in ("masks", "dissection"):
        assert info["n_masks"] >= 1 and sum(info["masked_pixels"].values()) > 0


@pytest.mark.parametrize("name", ["dropped", "masks", "dissection", "z3"])
@pytest.mark.parametrize("slab", [1, 2, 5])  # z blocks per slab
def test_slabs_of_any_size_give_the_same_volume(tmp_path, name, slab):
    case = _build_case(tmp_path, name)
    kw = {k: v for k, v in case.items() if k not in ("paths", "params")}
    _run_new(case, tmp_path / "one")
    size = slab * int(case["params"].z_factor)
    n_total = len(case["paths"]) + len(case.get("dropped_positions", ()))
    stores = []
    for k, a in enumerate(range(0, n_total, size)):
        stores.append(tmp_path / "slabs" / f"{k:04d}.zarr")
        build_volume_slab(case["paths"], (a, min(a + size, n_total)), stores[-1], case["params"], **kw)
    outs = _outs(tmp_path / "gathered")
    summary = gather_volume(stores[::-1], tmp_path / "gathered" / "whole.ome.zarr", *outs)  # any order
    assert _bytes(outs[:2]) == _bytes(_outs(tmp_path / "one")[:2])
    one = json.loads(_outs(tmp_path / "one")[2].read_text())
    assert {k: v for k, v in summary.items() if k not in ("ome_zarr", "levels")} == one
    assert json.loads(outs[2].read_text()) == json.loads(json.dumps(summary))
    vol, _ = read_volume_tiff(outs[0])
    assert (omezarr.open_level(tmp_path / "gathered" / "whole.ome.zarr", 0)[...] == vol).all()


def test_slab_positions_and_order_are_checked(tmp_path):
    case = _build_case(tmp_path, "z3")
    kw = {k: v for k, v in case.items() if k not in ("paths", "params")}
    with pytest.raises(InputError, match=r"\[1, 4\).*multiple of volume.z_factor"):
        build_volume_slab(case["paths"], (1, 4), tmp_path / "x.zarr", case["params"], **kw)
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    build_volume_slab(case["paths"], (0, 3), a, case["params"], **kw)
    build_volume_slab(case["paths"], (6, 11), b, case["params"], **kw)
    with pytest.raises(InputError, match="does not follow"):
        gather_volume([a, b], None, *_outs(tmp_path / "g"))
    with pytest.raises(InputError, match="end at position 3"):
        gather_volume([a], None, *_outs(tmp_path / "g"))
    assert not (tmp_path / "g" / "whole.tif").exists()


# ----------------------------------------------------------------------------- the OME-Zarr


def _volume(shape, dtype, seed=0):
    rng = np.random.default_rng(seed)
    z, y, x = np.mgrid[0:shape[0], 0:shape[1], 0:shape[2]]
    v = 1000 * np.sin(x / 37.0) * np.cos(y / 23.0) + 40 * z + rng.normal(0, 30, shape)
    if np.dtype(dtype).kind in "ui":
        info = np.iinfo(dtype)
        return np.clip(np.rint(v * (info.max / 4000) + info.max / 2), info.min, info.max).astype(dtype)
    return v.astype(dtype)


def test_ome_zarr_as_ome_zarr_reads_it(tmp_path):
    case = _build_case(tmp_path, "xy2")
    zarr_path = tmp_path / "v" / "whole.ome.zarr"
    _run_new(case, tmp_path / "v", out_zarr=zarr_path)
    vol, spacing = read_volume_tiff(tmp_path / "v" / "whole.tif")
    assert spacing == (40.0, 25.0, 25.0) and vol.shape == (11, 20, 24)
    node = next(iter(Reader(parse_url(str(zarr_path)))()))
    assert [(a["name"], a["type"], a["unit"]) for a in node.metadata["axes"]] == [
        ("z", "space", "micrometer"), ("y", "space", "micrometer"), ("x", "space", "micrometer")]
    assert node.metadata["coordinateTransformations"] == [[{"type": "scale", "scale": [40.0, 25.0, 25.0]}]]
    assert len(node.data) == 1 and (np.asarray(node.data[0]) == vol).all()  # small: one level
    info = json.loads((tmp_path / "v" / "whole.json").read_text())
    assert info["ome_zarr"] == str(zarr_path) and info["levels"][0]["shape_zyx"] == [11, 20, 24]
    attrs = json.loads((zarr_path / ".zattrs").read_text())["multiscales"][0]
    assert attrs["version"] == "0.4" and attrs["name"] == "whole"
    zarray = json.loads((zarr_path / "0" / ".zarray").read_text())
    assert zarray["zarr_format"] == 2 and zarray["dimension_separator"] == "/"
    assert zarray["compressor"]["cname"] == "lz4" and zarray["compressor"]["shuffle"] == 1
    assert zarray["chunks"] == [8, 20, 24]


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_pyramid_levels_are_block_means_of_level_0(tmp_path, dtype):
    vol = _volume((21, 600, 300), dtype)
    spacing = (40.0, 20.0, 12.5)
    path = tmp_path / "whole.ome.zarr"
    # level 0 in uneven slabs (as gather_volume gets them)
    levels = omezarr.write_ome_zarr(path, [vol[:5], vol[5:6], vol[6:]], spacing)
    assert [lv["shape_zyx"] for lv in levels] == [[21, 600, 300], [10, 300, 150], [5, 150, 75]]
    node = next(iter(Reader(parse_url(str(path)))()))
    cts = node.metadata["coordinateTransformations"]
    for k, level in enumerate(node.data):
        f = 2 ** k
        assert cts[k][0]["scale"] == [s * f for s in spacing]
        if k:
            assert cts[k][1] == {"type": "translation", "translation": [(f - 1) / 2 * s for s in spacing]}
        direct = block_mean(vol, f)
        if np.dtype(dtype).kind in "ui":
            info = np.iinfo(dtype)
            direct = np.clip(np.rint(direct), info.min, info.max).astype(dtype)
            assert (np.asarray(level) == direct).all()
        else:
            assert np.allclose(np.asarray(level), direct, rtol=0, atol=1e-3)
        assert np.asarray(level).dtype == dtype
    assert omezarr.level_spacing_um(path)[2] == (160.0, 80.0, 50.0)


def test_level_factors_stop_at_256_px_six_levels_and_thin_axes():
    assert omezarr.level_factors((10, 256, 200)) == [(1, 1, 1)]
    assert omezarr.level_factors((3, 600, 257)) == [(1, 1, 1), (2, 2, 2), (2, 4, 4)]  # z stops at one slice
    assert len(omezarr.level_factors((4000, 100000, 100000))) == omezarr.MAX_LEVELS
    assert omezarr.chunks_of((3, 600, 100)) == (3, 512, 100)


def test_a_failed_write_leaves_no_store(tmp_path):
    path = tmp_path / "v.ome.zarr"
    with pytest.raises(ValueError, match="3 of 4 slices"):
        with omezarr.OmeZarrWriter(path, (4, 10, 10), np.uint8, (1, 1, 1)) as w:
            w.write(np.zeros((3, 10, 10), np.uint8))
    assert list(tmp_path.iterdir()) == []
    omezarr.write_ome_zarr(path, np.ones((2, 5, 5), np.uint8), (1, 1, 1))
    omezarr.write_ome_zarr(path, np.full((3, 5, 5), 7, np.uint8), (1, 1, 1))  # replaces it
    assert (omezarr.open_level(path)[...] == 7).all() and [p.name for p in tmp_path.iterdir()] == ["v.ome.zarr"]
    with pytest.raises(InputError, match="not an OME-Zarr"):
        omezarr.open_level(tmp_path / "missing.ome.zarr")


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
def test_streamed_exports_are_the_whole_array_writes(tmp_path, dtype):
    vol = _volume((19, 70, 61), dtype)
    spacing = (40.0, 12.5, 12.5)
    window, values = ((-1000.0, 2000.0), "HU") if dtype == np.int16 else (None, None)
    write_volume_tiff(tmp_path / "a.tif", vol, spacing, window=window, values=values)
    write_volume_nrrd(tmp_path / "a.nrrd", vol, spacing)
    omezarr.write_ome_zarr(tmp_path / "v.ome.zarr", vol, spacing, window=window, values=values)
    level = omezarr.open_level(tmp_path / "v.ome.zarr", 0)
    omezarr.stream_tiff(level, tmp_path / "b.tif", spacing, window=window, values=values)
    omezarr.stream_nrrd(level, tmp_path / "b.nrrd", spacing)
    assert (tmp_path / "a.tif").read_bytes() == (tmp_path / "b.tif").read_bytes()
    assert (tmp_path / "a.nrrd").read_bytes() == (tmp_path / "b.nrrd").read_bytes()
    assert omezarr.volume_display(tmp_path / "v.ome.zarr") == (window, values)


# ----------------------------------------------------------------------------- threshold


@pytest.mark.parametrize("shape", [(12, 60, 70), (40, 260, 250)])  # all voxels sampled / every 2nd (2.6 M)
def test_threshold_from_the_ome_zarr_as_before(tmp_path, old_volume, shape):
    vol = _volume(shape, np.uint8)
    tif = tmp_path / "whole.tif"
    old_volume.write_volume_tiff(tif, vol, (40.0, 20.0, 20.0))
    omezarr.write_ome_zarr(tmp_path / "whole.ome.zarr", vol, (40.0, 20.0, 20.0))
    params = ThresholdParams(contact_sheet_slices=4)
    names = ("t.json", "h.png", "c.png")
    # the histogram's title names the file: the old module also reads the TIFF under the Zarr's name
    (tmp_path / "as_zarr").mkdir()
    (tmp_path / "as_zarr" / "whole.ome.zarr").write_bytes(tif.read_bytes())
    for src, out in ((tif, "tif"), (tmp_path / "as_zarr" / "whole.ome.zarr", "zarr")):
        old_volume.choose_threshold(src, *(tmp_path / f"old_{out}" / n for n in names), params, qc_strict=False,
                                    specimen="x")
    for src, out in ((tif, "tif"), (tmp_path / "whole.ome.zarr", "zarr")):
        choose_threshold(src, *(tmp_path / out / n for n in names), params, qc_strict=False, specimen="x")
        # the JSON names its figures (in the QC record): the same but for their folder
        doc, old_doc = ((tmp_path / d / "t.json").read_text().replace(str(tmp_path / d), "D") for d in (out, f"old_{out}"))
        assert doc == old_doc
        assert [(tmp_path / out / n).read_bytes() == (tmp_path / f"old_{out}" / n).read_bytes() for n in names[1:]] == [
            True, True], out
    doc = json.loads((tmp_path / "zarr" / "t.json").read_text())
    assert doc["grey_range"] == [int(vol.min()), int(vol.max())]
    assert doc["fraction_above"] == float(np.mean(vol > doc["threshold"]))


# ----------------------------------------------------------------------------- memory

_MEMORY_SCRIPT = textwrap.dedent('''
    import sys, json, tracemalloc
    from pathlib import Path
    import numpy as np
    from grindstack import omezarr
    from grindstack.volume import gather_volume
    import ome_zarr.writer  # imported by the gather's first finish: code, not the volume's data
    d = Path(sys.argv[1]); nz, ny, nx, per = (int(v) for v in sys.argv[2:6])
    rng = np.random.default_rng(0)
    stores = []
    for k, z0 in enumerate(range(0, nz, per)):
        n = min(per, nz - z0) if sys.argv[6] == "make" else 1  # (gather: the attrs only)
        planes = np.empty((n, ny, nx), np.uint8)
        planes[:] = (np.arange(nx) % 200).astype(np.uint8)
        planes[:, ::9, ::7] = rng.integers(0, 255, planes[:, ::9, ::7].shape, dtype=np.uint8)
        attrs = {"positions": [z0, z0 + min(per, nz - z0)], "spacing_um_zyx": [40.0, 20.0, 20.0],
                 "settings": {"channel": "red", "invert": True, "modality": "colour", "xy_factor": 1,
                              "z_factor": 1, "flatten_sigma_px": 0.0, "n_slices_in": nz, "dropped_positions": []},
                 "n_masks": 0, "n_dissection_masks": 0, "masked_pixels": {"erase": 0, "brighten": 0},
                 "dissection": None, "grey_range": [int(planes.min()), int(planes.max())]}
        stores.append(d / f"{k:04d}.zarr")
        if sys.argv[6] == "make":
            omezarr.write_slab(stores[-1], planes, attrs)
        del planes
    if sys.argv[6] == "make":
        sys.exit(0)
    def status_mb(key):  # this process's own RSS (ru_maxrss would keep the forking parent's peak)
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS (Linux >= 4.0)
    base = status_mb("VmRSS")
    tracemalloc.start()
    gather_volume(stores, d / "whole.ome.zarr", d / "whole.tif", d / "whole.nrrd", d / "whole.json")
    peak = tracemalloc.get_traced_memory()[1]
    print(json.dumps({"traced_peak_mb": peak / 2**20, "rss_before_mb": base, "rss_peak_mb": status_mb("VmHWM"),
                      "slab_mb": per * ny * nx / 2**20, "volume_mb": nz * ny * nx / 2**20}))
''')


def test_gather_volume_memory_is_about_one_slab(tmp_path):
    """A 229 MB volume in 4 slabs of 50 slices (57 MB): gather's allocations (numpy's included,
    which tracemalloc sees) peak below one slab (a few z chunks of 8 slices being read, written
    and encoded, and the pyramid's sums of one slice), whatever the volume's depth."""
    script = tmp_path / "mem.py"
    script.write_text(_MEMORY_SCRIPT)
    env = {"PYTHONPATH": str(REPO / "src"), "PATH": "/usr/bin"}
    for mode in ("make", "gather"):  # the slabs made by another process: the gather's RSS is its own
        out = subprocess.run([sys.executable, str(script), str(tmp_path), "200", "1000", "1200", "50", mode],
                             check=True, capture_output=True, text=True, env=env)
    m = json.loads(out.stdout.strip().splitlines()[-1])
    print(m)
    assert m["volume_mb"] > 220
    assert m["traced_peak_mb"] < 1.25 * m["slab_mb"]
    assert m["rss_peak_mb"] - m["rss_before_mb"] < 0.5 * m["volume_mb"]
