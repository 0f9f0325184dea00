"""Slice discovery, input checks and image/volume/video I/O (grindstack.io)."""

import logging
from pathlib import Path

import numpy as np
import pytest

from grindstack import io
from grindstack.io.discovery import (
    duplicate_numbers,
    in_stack_order,
    missing_numbers,
    numbered_slices,
    slice_image_files,
    tiff_pages,
)
from grindstack.io.images import orient, read_image_oiio
from grindstack.io.mp4 import probe_mp4
from grindstack.io.volumes import read_volume_nrrd
from grindstack.params import DiscoveryParams


def _rgb(h=30, w=40, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _folder(tmp_path, names, size=(30, 40)):
    for i, n in enumerate(names):
        io.write_image(tmp_path / n, _rgb(*size, seed=i))
    return tmp_path


def test_natural_sort_and_names(tmp_path):
    _folder(tmp_path, ["IMG_10.bmp", "IMG_9.bmp", "IMG_11.bmp"])
    s = io.discover_slices(tmp_path, order="ascending", allow_gaps=False)
    assert [x.name for x in s] == ["IMG_9", "IMG_10", "IMG_11"]
    assert [x.number for x in io.discover_slices(tmp_path, order="descending", allow_gaps=False)] == [11, 10, 9]


@pytest.mark.parametrize("names", [["Name001.bmp", "Name002.bmp"], ["0001.png", "0002.png"], ["IMG_1.jpg", "IMG_2.jpg"]])
def test_formats(tmp_path, names):
    _folder(tmp_path, names)
    s = io.discover_slices(tmp_path, order="ascending", allow_gaps=False)
    info = io.check_slices(s, decode=True)
    assert (info.width, info.height, info.channels) == (40, 30, 3)


def test_hidden_and_system_files_skipped(tmp_path):
    _folder(tmp_path, ["s1.png", "s2.png"])
    (tmp_path / ".DS_Store").write_bytes(b"x")
    (tmp_path / "Thumbs.db").write_bytes(b"x")
    assert [s.name for s in io.discover_slices(tmp_path, order="ascending", allow_gaps=False)] == ["s1", "s2"]


def test_lossless_roundtrip_8_and_16_bit(tmp_path):
    a = _rgb()
    io.write_image(tmp_path / "a.png", a)
    assert np.array_equal(io.read_image(tmp_path / "a.png"), a)
    g = np.random.default_rng(1).integers(0, 65536, (20, 25), dtype=np.uint16)
    io.write_image(tmp_path / "g.tif", g)
    b = io.read_image(tmp_path / "g.tif")
    assert b.dtype == np.uint16 and b.shape == (20, 25, 1) and np.array_equal(b[:, :, 0], g)
    io.write_image(tmp_path / "c.bmp", a)
    assert np.array_equal(io.read_image(tmp_path / "c.bmp"), a)


def test_multipage_tiff_is_a_stack(tmp_path):
    import tifffile

    vol = np.random.default_rng(2).integers(0, 65535, (5, 16, 18), dtype=np.uint16)
    tifffile.imwrite(tmp_path / "stack.tif", vol)
    s = io.discover_slices(tmp_path, order="ascending", allow_gaps=False)
    assert len(s) == 5 and s[2].name == "stack_p0003"
    assert np.array_equal(io.read_slice(s[3])[:, :, 0], vol[3])


def test_missing_and_empty_folder(tmp_path):
    with pytest.raises(io.InputError, match="does not exist"):
        io.discover_slices(tmp_path / "nope", order="ascending", allow_gaps=False)
    with pytest.raises(io.InputError, match="no slice images"):
        io.discover_slices(tmp_path, order="ascending", allow_gaps=False)


def test_duplicates_and_gaps(tmp_path):
    _folder(tmp_path, ["a_1.png", "b_1.png", "a_2.png"])
    with pytest.raises(io.InputError, match="duplicate slice numbers: a_1.png and b_1.png"):
        io.discover_slices(tmp_path, order="ascending", allow_gaps=False)
    (tmp_path / "b_1.png").unlink()
    io.write_image(tmp_path / "a_5.png", _rgb())
    with pytest.raises(io.InputError, match=r"slice numbers 3, 4 are missing.*allow_gaps"):
        io.discover_slices(tmp_path, order="ascending", allow_gaps=False)
    assert len(io.discover_slices(tmp_path, allow_gaps=True, order="ascending")) == 3


def test_non_image_and_unnumbered(tmp_path):
    _folder(tmp_path, ["s1.png"])
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(io.InputError, match="notes.txt: not an image file"):
        io.discover_slices(tmp_path, order="ascending", allow_gaps=False)
    (tmp_path / "notes.txt").unlink()
    io.write_image(tmp_path / "cover.png", _rgb())
    with pytest.raises(io.InputError, match="cover.png: file name has no slice number"):
        io.discover_slices(tmp_path, order="ascending", allow_gaps=False)


def test_zero_byte_unreadable_truncated(tmp_path):
    _folder(tmp_path, ["s1.bmp", "s2.bmp", "s3.bmp"])
    s = io.discover_slices(tmp_path, order="ascending", allow_gaps=False)
    (tmp_path / "s2.bmp").write_bytes(b"")
    with pytest.raises(io.InputError, match=r"s2.bmp: file is empty"):
        io.check_slices(s)
    (tmp_path / "s2.bmp").write_bytes(b"this is not a bitmap at all")
    with pytest.raises(io.InputError, match=r"s2.bmp: not a readable image"):
        io.check_slices(s)
    io.write_image(tmp_path / "s2.bmp", _rgb(seed=5))
    data = (tmp_path / "s3.bmp").read_bytes()
    (tmp_path / "s3.bmp").write_bytes(data[: len(data) // 2])
    with pytest.raises(io.InputError, match=r"s3.bmp: truncated BMP"):
        io.check_slices(s)


def test_mixed_sizes_and_modes(tmp_path):
    _folder(tmp_path, ["s1.png", "s2.png"])
    io.write_image(tmp_path / "s3.png", _rgb(31, 40))
    with pytest.raises(io.InputError, match=r"mixed image sizes.*s3.png \(40x31\)"):
        io.check_slices(io.discover_slices(tmp_path, order="ascending", allow_gaps=False))
    io.write_image(tmp_path / "s3.png", np.zeros((30, 40), np.uint8))
    with pytest.raises(io.InputError, match=r"mixed image modes.*s3.png \(1 ch"):
        io.check_slices(io.discover_slices(tmp_path, order="ascending", allow_gaps=False))


def test_grey_16bit_stack_is_fine(tmp_path):
    for i in range(3):
        io.write_image(tmp_path / f"ct_{i:03d}.png", np.full((20, 20), 1000 * i, np.uint16))
    info = io.check_slices(io.discover_slices(tmp_path, order="ascending", allow_gaps=False), decode=True)
    assert info.channels == 1 and info.dtype == "uint16"


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with io.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert not target.exists() and list(tmp_path.iterdir()) == []


def test_volume_tiff_and_nrrd_spacing(tmp_path):
    import nrrd
    import tifffile

    v = np.arange(4 * 5 * 6, dtype=np.uint16).reshape(4, 5, 6)
    io.write_volume_tiff(tmp_path / "v.tif", v, (50.0, 40.0, 30.0))
    with tifffile.TiffFile(tmp_path / "v.tif") as tf:
        assert tf.imagej_metadata["spacing"] == pytest.approx(50.0)
        assert tf.imagej_metadata["unit"] == "micron"
        xres = tf.pages[0].tags["XResolution"].value
        assert xres[1] / xres[0] == pytest.approx(30.0, rel=1e-6)
    back, sp = io.read_volume_tiff(tmp_path / "v.tif")
    assert np.array_equal(back, v) and sp == pytest.approx((50.0, 40.0, 30.0))
    io.write_volume_nrrd(tmp_path / "v.nrrd", v, (50.0, 40.0, 30.0))
    data, header = nrrd.read(str(tmp_path / "v.nrrd"))
    assert data.shape == (6, 5, 4)  # x, y, z
    assert np.allclose(np.diag(header["space directions"]), [0.03, 0.04, 0.05])  # mm
    back, sp = read_volume_nrrd(tmp_path / "v.nrrd")
    assert np.array_equal(back, v) and sp == pytest.approx((50.0, 40.0, 30.0))


def test_mp4_writer_even_size_and_frame_count(tmp_path):
    with io.Mp4Writer(tmp_path / "v.mp4", fps=8) as w:
        for i in range(5):
            w.write(np.full((33, 47, 3), 40 * i, np.uint8))
    meta = probe_mp4(tmp_path / "v.mp4")
    assert (meta["frames"], meta["width"], meta["height"]) == (5, 48, 34)
    assert meta["pix_fmt"].startswith("yuv420p")


def test_fast_bmp_reader_gives_the_oiio_array(tmp_path):
    colour = _rgb(37, 53, seed=5)
    grey = colour[:, :, 0].copy()
    for name, img in (("c.bmp", colour), ("g.bmp", grey), ("c.png", colour)):
        io.write_image(tmp_path / name, img)
        got = io.read_image(tmp_path / name)
        assert got.dtype == np.uint8 and np.array_equal(got, read_image_oiio(tmp_path / name)), name
    # a truncated BMP: the error still comes from OpenImageIO's path (names the file and the fix)
    data = (tmp_path / "c.bmp").read_bytes()
    (tmp_path / "t.bmp").write_bytes(data[: len(data) // 2])
    with pytest.raises(io.InputError, match="t.bmp"):
        io.read_image(tmp_path / "t.bmp")


def test_numpy_bmp_reader_known_answer(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(4)
    for w, h in ((1, 1), (37, 5), (38, 3), (40, 2)):  # every row padding 0..3 bytes
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        Image.fromarray(img).save(tmp_path / "b.bmp")  # bottom-up, BGR
        data = bytearray((tmp_path / "b.bmp").read_bytes())
        assert int.from_bytes(data[28:30], "little") == 24
        got = io.read_image(tmp_path / "b.bmp")
        assert got.flags.c_contiguous and np.array_equal(got, img) and np.array_equal(got, read_image_oiio(tmp_path / "b.bmp"))
        # the same pixels stored top-down (negative height, rows in the other order)
        off, stride = int.from_bytes(data[10:14], "little"), (w * 3 + 3) // 4 * 4
        rows = [bytes(data[off + k * stride: off + (k + 1) * stride]) for k in range(h)]
        data[22:26] = (-h).to_bytes(4, "little", signed=True)
        data[off: off + stride * h] = b"".join(rows[::-1])
        (tmp_path / "t.bmp").write_bytes(bytes(data))
        assert np.array_equal(io.read_image(tmp_path / "t.bmp"), img)
    # 32-bit and palette BMPs are not the numpy path's: Pillow / OpenImageIO still read them
    Image.fromarray(img).convert("RGBA").save(tmp_path / "a.bmp")
    Image.fromarray(img[:, :, 0]).save(tmp_path / "l.bmp")
    assert np.array_equal(io.read_image(tmp_path / "a.bmp"), img)
    assert np.array_equal(io.read_image(tmp_path / "l.bmp"), img[:, :, :1])


def test_registered_stack_fills_gaps_and_drops(tmp_path):
    rows = ["slice\tname\tfile\tdx_px\tdy_px\tangle_deg\tresidual_px\tmethod\tmanual\tdropped"]
    for i, (num, dropped) in enumerate([(1, 0), (2, 1), (3, 0), (6, 0), (7, 0)]):
        rows.append(f"{i}\ts_{num:03d}\ts_{num:03d}.bmp\t0\t0\t0\t0\tfiducial\t{dropped}\t{dropped}")
        if not dropped:
            io.write_image(tmp_path / f"s_{num:03d}.png", _rgb(4, 4))
    (tmp_path / "t.tsv").write_text("\n".join(rows) + "\n")
    paths, names, dropped = io.registered_stack(tmp_path, tmp_path / "t.tsv")
    assert [p.stem for p in paths] == ["s_001", "s_003", "s_006", "s_007"]
    assert names == ["s_001", "s_002", "s_003", "<missing 4>", "<missing 5>", "s_006", "s_007"]
    assert dropped == [1, 3, 4]  # the dropped slice and the two missing numbers keep their depth


def test_registered_stack_from_the_slab_folders_checks_only_those_made(tmp_path):
    rows = ["slice\tname\tfile\tdx_px\tdy_px\tangle_deg\tresidual_px\tmethod\tmanual\tdropped"]
    slabs = [tmp_path / "slabs" / f"{k:04d}" for k in range(3)]
    for i in range(7):  # slabs of 3 photos: 0-2, 3-5, 6; photo 4 dropped
        rows.append(f"{i}\ts_{i + 1:03d}\ts_{i + 1:03d}.bmp\t0\t0\t0\t0\tfiducial\t0\t{int(i == 4)}")
        if i != 4 and i // 3 != 1:  # the middle slab not made yet
            slabs[i // 3].mkdir(parents=True, exist_ok=True)
            io.write_image(slabs[i // 3] / f"s_{i + 1:03d}.png", _rgb(4, 4))
    (tmp_path / "t.tsv").write_text("\n".join(rows) + "\n")
    paths, names, dropped = io.registered_stack(tmp_path / "x", tmp_path / "t.tsv", slab_dirs=slabs, slab_size=3,
                                                present=[slabs[0], slabs[2]])
    assert [p.relative_to(tmp_path).as_posix() for p in paths] == [
        "slabs/0000/s_001.png", "slabs/0000/s_002.png", "slabs/0000/s_003.png", "slabs/0001/s_004.png",
        "slabs/0001/s_006.png", "slabs/0002/s_007.png"]
    assert names == [f"s_{i + 1:03d}" for i in range(7)] and dropped == [4]
    # a slice missing from a folder that is made: named, with the fix
    (slabs[2] / "s_007.png").unlink()
    with pytest.raises(io.InputError, match=r"slabs/0002/s_007.png: registered slice missing; rerun the register"):
        io.registered_stack(tmp_path / "x", tmp_path / "t.tsv", slab_dirs=slabs, slab_size=3,
                            present=[slabs[0], slabs[2]])


def test_raw_dir_file_must_be_a_tiff(tmp_path):
    io.write_image(tmp_path / "one.png", _rgb())
    with pytest.raises(io.InputError, match=r"one.png: raw_dir is a single .png file; give the folder of the photos"):
        io.discover_slices(tmp_path / "one.png", order="ascending", allow_gaps=False)


def test_orient_matches_the_exif_definitions():
    a = np.arange(6).reshape(2, 3, 1)  # rows [0 1 2], [3 4 5]
    assert orient(a, 1)[:, :, 0].tolist() == [[0, 1, 2], [3, 4, 5]]
    assert orient(a, 2)[:, :, 0].tolist() == [[2, 1, 0], [5, 4, 3]]
    assert orient(a, 3)[:, :, 0].tolist() == [[5, 4, 3], [2, 1, 0]]
    assert orient(a, 4)[:, :, 0].tolist() == [[3, 4, 5], [0, 1, 2]]
    assert orient(a, 5)[:, :, 0].tolist() == [[0, 3], [1, 4], [2, 5]]
    assert orient(a, 6)[:, :, 0].tolist() == [[3, 0], [4, 1], [5, 2]]  # turned 90° clockwise
    assert orient(a, 7)[:, :, 0].tolist() == [[5, 2], [4, 1], [3, 0]]
    assert orient(a, 8)[:, :, 0].tolist() == [[2, 5], [1, 4], [0, 3]]


# ----------------------------------------------------------------------------- discovery steps


def test_in_stack_order_reverses_only_descending():
    s = [io.SliceFile(Path(f"s{i}.png"), i) for i in (1, 2, 3)]
    assert in_stack_order(s, "ascending") == s
    assert [x.number for x in in_stack_order(s, "descending")] == [3, 2, 1]


def test_tiff_pages_are_numbered_from_one_and_named_by_page():
    pages = tiff_pages(Path("raw/stack.tif"), 3)
    assert [(p.number, p.page, p.pages_in_file) for p in pages] == [(1, 0, 3), (2, 1, 3), (3, 2, 3)]
    assert [p.name for p in pages] == ["stack_p0001", "stack_p0002", "stack_p0003"]
    assert tiff_pages(Path("one.tif"), 1)[0].name == "one"


def test_slice_image_files_skips_hidden_and_refuses_others(tmp_path, caplog):
    for n in ("b2.png", "a1.bmp", ".a0.png", "Thumbs.db"):
        (tmp_path / n).write_bytes(b"x")  # only the names are looked at
    (tmp_path / "sub").mkdir()
    log = logging.getLogger("test_io.files")
    with caplog.at_level(logging.INFO, logger=log.name):
        files = slice_image_files(tmp_path, log=log)
    assert [p.name for p in files] == ["a1.bmp", "b2.png"]
    assert sorted(r.getMessage().rsplit("/", 1)[1] for r in caplog.records) == [".a0.png", "Thumbs.db"]
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(io.InputError, match=r"notes.txt: not an image file \(expected .bmp, .jpeg, .jpg, .png, "
                                            r".tif, .tiff\); move it out of the slice folder"):
        slice_image_files(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(io.InputError, match="empty: folder holds no slice images"):
        slice_image_files(tmp_path / "empty")


def test_numbered_slices_sort_by_number_then_name():
    s = numbered_slices([Path("IMG_10.bmp"), Path("b_9.bmp"), Path("a_9.bmp"), Path("x2y_3.png")])
    assert [(x.path.name, x.number) for x in s] == [("x2y_3.png", 3), ("a_9.bmp", 9), ("b_9.bmp", 9),
                                                    ("IMG_10.bmp", 10)]
    with pytest.raises(io.InputError, match=r"cover.jpg: file name has no slice number; rename it like "
                                            r"slice_0001.jpg"):
        numbered_slices([Path("s1.jpg"), Path("cover.jpg")])


def test_duplicate_and_missing_numbers():
    s = numbered_slices([Path(n) for n in ("a1.png", "b1.png", "c1.png", "a2.png", "a4.png")])
    assert duplicate_numbers(s) == ["a1.png and b1.png", "b1.png and c1.png"]
    assert duplicate_numbers(s[3:]) == []
    assert missing_numbers([1, 2, 4, 7]) == [3, 5, 6]
    assert missing_numbers([5]) == []


def test_more_than_ten_missing_numbers_are_cut_short(tmp_path):
    _folder(tmp_path, ["s1.png", "s20.png"], size=(4, 4))
    with pytest.raises(io.InputError, match=r"slice numbers 2, 3, 4, 5, 6, 7, 8, 9, 10, 11 … are missing between "
                                            r"s1.png and s20.png"):
        io.discover_slices(tmp_path, order="ascending", allow_gaps=False)
    assert [s.number for s in io.discover_slices(tmp_path, allow_gaps=True, order="ascending")] == [1, 20]


# ----------------------------------------------------------------------------- transforms table


def test_write_transforms_tsv_known_text(tmp_path):
    rows = [{"slice": 0, "name": "s1", "file": "p/s1.bmp", "dx_px": 1.5, "dy_px": -0.25, "angle_deg": 1 / 3,
             "residual_px": float("nan"), "method": "fiducial", "manual": 0, "dropped": 0}]
    io.write_transforms_tsv(tmp_path / "t.tsv", rows)
    assert (tmp_path / "t.tsv").read_text() == (
        "slice\tname\tfile\tdx_px\tdy_px\tangle_deg\tresidual_px\tmethod\tmanual\tdropped\n"
        "0\ts1\tp/s1.bmp\t1.500000\t-0.250000\t0.333333\tnan\tfiducial\t0\t0\n")


def test_transforms_table_reads_back_in_registered_stack(tmp_path):
    rows = [{"slice": i, "name": f"s_{n}", "file": f"s_{n}.bmp", "dx_px": 0.0, "dy_px": 0.0, "angle_deg": 0.0,
             "residual_px": 0.0, "method": "none", "manual": 0, "dropped": int(n == 2)}
            for i, n in enumerate((1, 2, 4))]
    for n in (1, 4):
        io.write_image(tmp_path / f"s_{n}.png", _rgb(4, 4))
    io.write_transforms_tsv(tmp_path / "t.tsv", rows)
    paths, names, dropped = io.registered_stack(tmp_path, tmp_path / "t.tsv")
    assert [p.name for p in paths] == ["s_1.png", "s_4.png"]
    assert names == ["s_1", "s_2", "<missing 3>", "s_4"] and dropped == [1, 2]


def _png_bytes(w: int, h: int, bit_depth: int, colour_type: int, row: bytes) -> bytes:
    """A PNG of ``h`` identical rows (``row``: the filter byte and the packed pixels), the
    rows streamed through zlib (a 30000x30000 1-bit PNG is made in a fraction of a second)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z = zlib.compressobj(9)
    idat = b"".join(z.compress(row) for _ in range(h)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", w, h, bit_depth, colour_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def test_alpha_is_dropped_and_colour_read_straight(tmp_path):
    """Issue #29, 6: RGB 200 with alpha 128 reads 200, not 100 (8- and 16-bit, PNG and TIFF)."""
    import tifffile
    from PIL import Image

    rgba = np.zeros((3, 4, 4), np.uint8)
    rgba[..., :3], rgba[..., 3] = 200, 128
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a8.png")
    assert io.read_image(tmp_path / "a8.png").tolist() == np.full((3, 4, 3), 200).tolist()
    assert io.read_image(tmp_path / "a8.png", keep_alpha=True)[0, 0].tolist() == [200, 200, 200, 128]
    Image.fromarray(np.dstack([np.full((3, 4), 200, np.uint8), np.full((3, 4), 128, np.uint8)]), "LA").save(
        tmp_path / "la.png")
    assert io.read_image(tmp_path / "la.png").tolist() == np.full((3, 4, 1), 200).tolist()
    px16 = (50000).to_bytes(2, "big") * 3 + (32768).to_bytes(2, "big")
    (tmp_path / "a16.png").write_bytes(_png_bytes(4, 3, 16, 6, b"\x00" + px16 * 4))  # 16-bit RGBA
    assert io.read_image(tmp_path / "a16.png").dtype == np.uint16
    assert io.read_image(tmp_path / "a16.png").tolist() == np.full((3, 4, 3), 50000).tolist()
    tifffile.imwrite(tmp_path / "a16.tif", np.dstack([np.full((3, 4, 3), 50000, np.uint16),
                                                      np.full((3, 4, 1), 32768, np.uint16)]),
                     photometric="rgb", extrasamples=["unassalpha"])
    assert io.read_image(tmp_path / "a16.tif").tolist() == np.full((3, 4, 3), 50000).tolist()
    # and written as given: the writer does not divide the alpha out of the colour
    io.write_image(tmp_path / "w.png", np.dstack([np.full((3, 4, 3), 100, np.uint8), np.full((3, 4, 1), 128, np.uint8)]))
    assert np.asarray(Image.open(tmp_path / "w.png"))[0, 0].tolist() == [100, 100, 100, 128]


BOMB_READER = r"""
import sys, time
from pathlib import Path
from grindstack.io import InputError, check_slices, discover_slices, read_image
from grindstack.retouch import load_mask
d = Path(sys.argv[1])
t0, errors = time.perf_counter(), []
for call in ([lambda p=p: read_image(p) for p in sorted(d.glob("*.png"))]
             + [lambda: load_mask(d / "s001.png", (10, 10)), lambda: check_slices(discover_slices(d, order="ascending", allow_gaps=False), decode=True)]):
    try:
        call()
    except InputError as e:
        errors.append(str(e))
# this process's own peak (VmHWM starts anew at exec; ru_maxrss would carry the parent's
# peak over from the fork, which in a long test session is pytest's)
hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(time.perf_counter() - t0, hwm / 1024)
print("\n".join(errors))
"""


def test_decompression_bomb_png_is_refused_from_its_header(tmp_path):
    """Issue #29, 5: three 30000x30000 1-bit PNGs (~110 KB each, 900 MB decoded) are refused
    by every reader before decoding: within 5 s, in at most 300 MB (measured in a subprocess)."""
    import subprocess
    import sys

    bomb = _png_bytes(30000, 30000, 1, 0, bytes(1 + 30000 // 8))
    assert len(bomb) < 150_000
    for i in range(3):
        (tmp_path / f"s{i + 1:03d}.png").write_bytes(bomb)
    r = subprocess.run([sys.executable, "-c", BOMB_READER, str(tmp_path)], capture_output=True, text=True,
                       check=True)
    seconds, peak_mb = (float(v) for v in r.stdout.splitlines()[0].split())
    errors = r.stdout.splitlines()[1:]
    assert len(errors) == 5, r.stdout + r.stderr
    assert all("its header says 30000x30000 px (900 Mpx" in e and "discovery.max_image_mpx (400 Mpx)" in e
               for e in errors)
    assert errors[0].startswith(str(tmp_path / "s001.png")) and "retouch mask" in errors[3]
    assert seconds < 5 and peak_mb <= 300, (seconds, peak_mb)
    # the limit is the config's: raised above the image, the header passes (nothing is decoded here)
    try:
        io.set_max_image_mpx(1000)
        assert io.image_info(tmp_path / "s001.png").width == 30000
    finally:
        io.set_max_image_mpx(DiscoveryParams.max_image_mpx)
    with pytest.raises(io.InputError, match="900 Mpx"):
        io.image_info(tmp_path / "s001.png")
    # the BMP decoders (numpy for 24-bit, Pillow for 32-bit) keep to the same limit
    from PIL import Image

    Image.fromarray(_rgb()).save(tmp_path / "b24.bmp")
    Image.fromarray(_rgb()).convert("RGBA").save(tmp_path / "b32.bmp")
    try:
        io.set_max_image_mpx(0.001)  # 1000 px: less than 40x30
        for name in ("b24.bmp", "b32.bmp"):
            with pytest.raises(io.InputError, match=r"b\d\d.bmp: its header says 40x30 px"):
                io.read_image(tmp_path / name)
    finally:
        io.set_max_image_mpx(DiscoveryParams.max_image_mpx)
    assert io.read_image(tmp_path / "b24.bmp").shape == (30, 40, 3)


LIMIT_READER = r"""
import sys
from grindstack.io import InputError, image_info
from grindstack.io.images import _limits
try:
    image_info(sys.argv[1])
except InputError as e:
    print(e)
import grindstack.params
print(_limits["max_image_mpx"], image_info(sys.argv[1]).width)
"""


def test_the_image_limit_is_unset_until_params_sets_the_schema_default(tmp_path):
    """io holds no copy of discovery.max_image_mpx: alone it refuses to read (naming the image
    and the fix); importing grindstack.params sets the schema's default (measured in a subprocess)."""
    import subprocess
    import sys

    io.write_image(tmp_path / "a.png", _rgb())
    r = subprocess.run([sys.executable, "-c", LIMIT_READER, str(tmp_path / "a.png")], capture_output=True, text=True,
                       check=True)
    refused, after = r.stdout.splitlines()
    assert refused.startswith(str(tmp_path / "a.png")) and "set_max_image_mpx" in refused, r.stdout
    assert after == f"{float(DiscoveryParams.max_image_mpx)} 40", r.stdout
