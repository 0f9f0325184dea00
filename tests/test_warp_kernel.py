"""The compiled warp kernel ``grindstack._warp`` (registration's pass 2): it is built, it is
what :func:`grindstack.register.warp.warp_slice` runs, and it gives byte for byte what the Pillow
reference :func:`grindstack.register.warp._warp_slice_pillow` gives, in every corner (dtypes,
channel counts, angles, shifts, crop boxes inside, across and outside the photo, tiny and odd
sizes), at any thread count, on its AVX2 path (where the processor has AVX2) and its portable
SSE2 / C path; its arguments are checked."""

from __future__ import annotations

import importlib
import logging
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import grindstack.register.warp as W
from grindstack.geometry import Rigid


def _has_avx2() -> bool:
    try:
        with open("/proc/cpuinfo") as fh:
            return " avx2" in fh.read()
    except OSError:
        return False


@pytest.fixture(params=["avx2", "portable"])
def kernel_path(request):
    """Each test that compares with Pillow runs on both paths of the kernel (the AVX2 one
    only where the processor has it; elsewhere both runs take the portable path)."""
    warp = importlib.import_module("grindstack._warp")
    before = warp._use_avx2(True)
    on = warp._use_avx2(request.param == "avx2")
    assert on == (request.param == "avx2" and before)
    yield request.param
    warp._use_avx2(before)


def test_the_avx2_path_is_used_where_the_processor_has_it():
    warp = importlib.import_module("grindstack._warp")
    assert warp._use_avx2(True) == _has_avx2()


def test_the_kernel_is_built_and_used():
    # CI must prove the fast path is what runs: this fails where the extension is not built
    warp = importlib.import_module("grindstack._warp")
    assert W._warp is warp and callable(warp.affine_bilinear)


def _assert_same(img, g, box):
    got, ref = W.warp_slice(img, g, box), W._warp_slice_pillow(img, g, box)
    assert got.dtype == ref.dtype and got.shape == ref.shape
    assert got.tobytes() == ref.tobytes(), f"{img.shape} {img.dtype} {g} {box}: {(got != ref).sum()} values differ"


def _photo(rng, h, w, channels, dtype):
    shape = (h, w) if channels == 0 else (h, w, channels)
    top = np.iinfo(dtype).max
    pattern = rng.integers(0, 4)
    if pattern == 0:  # checkerboard of the extremes: the largest differences (b - a)
        board = ((np.indices((h, w)).sum(0) % 2) * int(top)).astype(dtype)
        return np.repeat(board[:, :, None], channels, axis=2) if channels else board
    return rng.integers(0, int(top) + 1, shape, dtype=dtype)  # the full range, 65535 included


def _box(rng, h, w, where):
    """A crop box inside the photo, partly outside it, or wholly outside it."""
    if where == "inside":
        x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
        return x0, y0, int(rng.integers(x0 + 1, w + 1)), int(rng.integers(y0 + 1, h + 1))
    if where == "across":
        x0, y0 = int(rng.integers(-w, w)), int(rng.integers(-h, h))
        return x0, y0, x0 + int(rng.integers(1, 2 * w + 2)), y0 + int(rng.integers(1, 2 * h + 2))
    x0 = int(rng.choice([-3 * w - 5, w + 4]))  # beyond the photo on the left or the right
    return x0, 0, x0 + int(rng.integers(1, w + 2)), int(rng.integers(1, h + 2))


def _rigid(rng, h, w):
    kind = rng.integers(0, 5)
    angle = [0.0, float(rng.uniform(-10, 10)), float(rng.uniform(-1, 1)), float(rng.choice([-10.0, 10.0])),
             float(rng.uniform(-0.05, 0.05))][kind]
    if rng.integers(0, 2):  # sub-pixel shifts, exact halves and quarters among them
        dx, dy = (float(rng.choice([0.5, -0.25, 0.75, rng.uniform(-2, 2)])) for _ in range(2))
    else:  # large shifts
        dx, dy = float(rng.uniform(-1.5 * w, 1.5 * w)), float(rng.uniform(-1.5 * h, 1.5 * h))
    return Rigid(angle, dx, dy, ((w - 1) / 2, (h - 1) / 2))


SIZES = [(1, 1), (2, 3), (3, 2), (1, 7), (5, 1), (7, 11), (13, 17), (31, 29), (48, 64), (101, 77)]


@pytest.mark.parametrize("seed", range(8))
def test_the_kernel_equals_pillow_on_random_cases(seed, kernel_path):
    rng = np.random.default_rng(1000 + seed)
    for _ in range(120):
        h, w = SIZES[rng.integers(0, len(SIZES))]
        dtype = [np.uint8, np.uint16][rng.integers(0, 2)]
        img = _photo(rng, h, w, int(rng.choice([0, 1, 3, 4])), dtype)
        where = ["inside", "inside", "across", "outside"][rng.integers(0, 4)]
        _assert_same(img, _rigid(rng, h, w), _box(rng, h, w, where))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("angle", [0.0, 0.7, -0.7, 3.0, -10.0, 10.0, 45.0, 90.0, 180.0])
def test_the_kernel_equals_pillow_on_a_photo(dtype, angle, kernel_path):
    # a 1000x800 colour photo into a crop box like the pipeline's, and one across the edges
    rng = np.random.default_rng(7)
    img = rng.integers(0, int(np.iinfo(dtype).max) + 1, (800, 1000, 3), dtype=dtype)
    g = Rigid(angle, 3.3, -2.1, (499.5, 399.5))
    _assert_same(img, g, (94, 104, 906, 696))
    _assert_same(img[:, :, 1], g, (-40, -30, 1040, 830))


def test_the_kernel_equals_pillow_at_exact_coordinates(kernel_path):
    # integer and half-pixel shifts put the source coordinates exactly on pixel centres, pixel
    # edges and the photo's border (xin == 0, xin == xsize: inside and outside by a hair)
    rng = np.random.default_rng(3)
    for dtype in (np.uint8, np.uint16):
        img = _photo(rng, 9, 12, 3, dtype)
        for dx in (-12.0, -11.5, -11.0, -0.5, 0.0, 0.5, 1.0, 11.0, 11.5, 12.0):
            for dy in (-9.0, -8.5, -0.5, 0.0, 0.5, 8.5, 9.0):
                _assert_same(img, Rigid(0.0, dx, dy, (5.5, 4.0)), (-2, -2, 14, 11))


def test_a_channel_view_and_a_strided_photo_give_the_same_bytes(kernel_path):
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    g = Rigid(1.3, 2.2, -4.1, (79.5, 59.5))
    _assert_same(img[:, :, ::-1], g, (10, 10, 150, 110))  # BGR view: channels not packed
    _assert_same(img[::2, ::3], g, (0, 0, 50, 60))  # every other row, every third column
    _assert_same(img[::-1], g, (10, 10, 150, 110))  # rows upside down: a negative row stride
    _assert_same(img[:, :, :0], g, (10, 10, 150, 110))  # no channel at all
    _assert_same(np.asfortranarray(img[:, :, 0]), g, (5, 5, 100, 100))


def test_a_bmp_view_is_read_in_place_with_the_same_bytes(monkeypatch, kernel_path):
    # what pass 2 passes for a BMP photo (io.read_slice_view): BGR rows bottom-up viewed as
    # RGB top-down, channels in reverse order behind negative strides, read without a copy
    rng = np.random.default_rng(8)
    for dtype, nc in ((np.uint8, 3), (np.uint16, 3), (np.uint8, 4), (np.uint8, 2)):
        stored = _photo(rng, 70, 90, nc, dtype)
        view = stored[::-1, :, ::-1]
        assert W._reads_reversed(view), "grindstack._warp predates REVERSED_CHANNELS: rebuild it (pip install --no-deps --no-build-isolation -e .)"
        for g in (Rigid(0.0, 0.0, 0.0, (44.5, 34.5)), Rigid(1.7, -3.2, 2.6, (44.5, 34.5))):
            for box in ((5, 4, 80, 66), (-6, -5, 96, 75)):
                _assert_same(view, g, box)
                assert W.warp_slice(view, g, box).tobytes() == W.warp_slice(view.copy(), g, box).tobytes()
    # a kernel built before it read reversed channels gets a packed copy: the same bytes
    stored = _photo(rng, 40, 50, 3, np.uint8)
    g, box = Rigid(0.9, 1.1, -0.7, (24.5, 19.5)), (3, 2, 47, 38)
    want = W.warp_slice(stored[::-1, :, ::-1].copy(), g, box)
    old = type("OldKernel", (), {"affine_bilinear": staticmethod(W._warp.affine_bilinear)})
    monkeypatch.setattr(W, "_warp", old)
    assert not W._reads_reversed(stored[::-1, :, ::-1])
    assert W.warp_slice(stored[::-1, :, ::-1], g, box).tobytes() == want.tobytes()



def _colour_layouts(stored):
    """A uint8 colour photo as the kernel may get it: packed, as a BMP file's view (rows
    bottom-up, channels reversed: :func:`grindstack.io.read_slice_view`) and with the channels
    reversed only."""
    return {"packed": stored, "bmp view": stored[::-1, :, ::-1], "reversed": stored[:, :, ::-1]}


# the groups are the AVX2 path's: these two run on it only (the portable path's edges and photos
# are the tests above), where the processor has it
@pytest.mark.parametrize("kernel_path", ["avx2"], indirect=True)
@pytest.mark.parametrize("angle", [0.0, 0.01, -0.7, 5.0, -20.0, 30.0])
def test_four_pixel_groups_equal_pillow_at_row_ends_and_remainders(angle, kernel_path):
    # uint8 colour, where the AVX2 path samples four output pixels at a time: crops 1 to 13
    # pixels wide flush with the photo's left and right edges, across them and inside (groups
    # that end at the output row's end, 1 to 3 pixels left over, cut-outs of 5 to 18 pixels whose
    # last pixel is a group's last corner, cut-outs too narrow for a 16-byte load), tiny photos,
    # shifts by whole pixels and fractions, every channel layout
    rng = np.random.default_rng(int(abs(angle) * 100) + 17)
    for w in (2, 5, 6, 7, 9, 17, 40):
        for h in (2, 9):
            layouts = _colour_layouts(_photo(rng, h, w, 3, np.uint8))
            for shift in ((0.0, 0.0), (0.25, -0.5), (float(rng.uniform(-2, 2)), float(rng.uniform(-2, 2)))):
                g = Rigid(angle, *shift, ((w - 1) / 2, (h - 1) / 2))
                boxes = [(0, 0, w, h), (-2, -1, w + 3, h + 1)]
                for bw in (1, 2, 3, 4, 5, 6, 7, 8, 9, 13):
                    for x0 in {0, w - bw, int(rng.integers(-3, w + 1))}:
                        boxes.append((x0, 0, x0 + bw, h))
                for box in boxes:
                    for img in layouts.values():
                        _assert_same(img, g, box)


@pytest.mark.parametrize("kernel_path", ["avx2"], indirect=True)
@pytest.mark.parametrize("angle", [0.0, 0.7, -2.0, 5.0, 15.0, 17.0, 22.0, -23.0, 25.0, 30.0])
def test_four_pixel_groups_equal_pillow_on_a_bmp_photo(angle, kernel_path):
    # the benchmark's case: a 1000x800 BMP photo's view into a 900x700 crop (nearly every pixel
    # in a four-pixel group at small angles, groups across two source rows, groups not tried
    # beyond about 23.6 degrees), a crop across every edge, and
    # packed photos with checkerboards of the extremes (the largest differences b - a)
    rng = np.random.default_rng(23)
    stored = rng.integers(0, 256, (800, 1000, 3), dtype=np.uint8)
    g = Rigid(angle, 3.3, -2.1, (499.5, 399.5))
    for img in _colour_layouts(stored).values():
        _assert_same(img, g, (60, 50, 960, 750))
    _assert_same(stored[::-1, :, ::-1], g, (-7, -5, 1006, 803))
    board = np.repeat(((np.indices((80, 97)).sum(0) % 2) * 255).astype(np.uint8)[:, :, None], 3, axis=2)
    board[:, :, 1] = 255 - board[:, :, 1]
    for img in _colour_layouts(board).values():
        _assert_same(img, Rigid(angle, 0.4, -0.3, (48.0, 39.5)), (0, 0, 97, 80))
        _assert_same(img, Rigid(angle, 0.4, -0.3, (48.0, 39.5)), (3, 2, 90, 75))


def test_four_pixel_groups_equal_pillow_on_scaled_maps(kernel_path):
    # maps that are not rigid (the kernel takes any affine map): source columns that repeat or
    # skip inside a group of four (a0 near 1), rows that change once or twice inside one (a3),
    # with and without groups tried (|a0 - 1|, |a3| below or above the threshold), against Pillow's
    # transform of the same cut-out with the same coefficients
    rng = np.random.default_rng(31)
    stored = rng.integers(0, 256, (60, 83, 3), dtype=np.uint8)
    for a0, a3 in ((1.0, 0.0), (0.9, 0.01), (1.1, -0.02), (0.76, 0.1), (1.27, 0.27), (0.5, 0.0), (1.0, 0.3),
                   (1.0, -0.27), (2.0, 0.05), (1.0, 0.39), (0.95, -0.41), (1.0, 0.6)):
        for _ in range(3):
            a1, a4 = float(rng.uniform(-0.3, 0.3)), float(rng.uniform(0.7, 1.3))
            coeffs = (a0, a1, float(rng.uniform(-3, 5)), a3, a4, float(rng.uniform(-3, 5)))
            for img in _colour_layouts(stored).values():
                for ow in (1, 3, 4, 5, 7, 37, 64):
                    got = np.empty((41, ow, 3), np.uint8)
                    W._warp.affine_bilinear(img, got, coeffs)
                    ref = np.empty_like(got)
                    W._warp_channels_pillow(img, ref, coeffs)
                    assert got.tobytes() == ref.tobytes(), (coeffs, ow)

def _guarded_bytes(n, at_end):
    """n writable bytes against an inaccessible page: ending right before it (at_end) or
    starting right after one; None where that cannot be arranged (no mprotect)."""
    import ctypes
    import mmap

    page = mmap.PAGESIZE
    pages = 2 + -(-n // page)
    try:
        mm = mmap.mmap(-1, pages * page, prot=mmap.PROT_READ | mmap.PROT_WRITE)
        raw = np.frombuffer(mm, np.uint8)
        libc = ctypes.CDLL(None, use_errno=True)
        libc.mprotect.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        addr = raw.ctypes.data
        if libc.mprotect(addr, page, 0) or libc.mprotect(addr + (pages - 1) * page, page, 0):
            return None
    except (AttributeError, OSError, ValueError):
        return None
    start = (pages - 1) * page - n if at_end else page
    return raw[start:start + n]


def test_four_pixel_groups_read_and_write_nothing_outside_their_buffers(kernel_path):
    # photos and outputs placed against inaccessible pages (an access past either end would
    # crash): the 16-byte loads stay in the cut-out's rows, the 16-byte stores in the output's
    rng = np.random.default_rng(29)
    for h, w in ((3, 6), (4, 7), (9, 16), (12, 41)):
        for at_end in (True, False):
            buf = _guarded_bytes(h * w * 3, at_end)
            if buf is None:
                pytest.skip("no mprotect here")
            stored = buf.reshape(h, w, 3)
            stored[...] = _photo(rng, h, w, 3, np.uint8)
            for img in _colour_layouts(stored).values():
                for angle, shift in ((0.0, (0.0, 0.0)), (0.0, (0.3, -0.2)), (0.2, (-0.4, 0.1)),
                                     (5.0, (0.6, 0.2)), (-20.0, (0.1, 0.3))):
                    g = Rigid(angle, *shift, ((w - 1) / 2, (h - 1) / 2))
                    for box in ((0, 0, w, h), (-1, -1, w + 1, h + 1), (0, 0, w - 1, h), (1, 0, w, h)):
                        _, _, ref_out, src, coeffs = W._warp_setup(img, g, box)
                        if src is None:
                            continue
                        out = _guarded_bytes(ref_out.size, True).reshape(ref_out.shape)
                        W._warp.affine_bilinear(src, out, coeffs)
                        ref = W._warp_slice_pillow(img, g, box)
                        assert out.tobytes() == ref.tobytes(), (h, w, angle, box)


def test_the_result_does_not_depend_on_the_thread_count():
    rng = np.random.default_rng(11)
    photos = [rng.integers(0, 256, (300, 400, 3), dtype=np.uint8) for _ in range(8)]
    photos += [rng.integers(0, 65536, (300, 400), dtype=np.uint16) for _ in range(4)]
    rigids = [Rigid(float(rng.uniform(-3, 3)), float(rng.uniform(-9, 9)), float(rng.uniform(-9, 9)), (199.5, 149.5))
              for _ in photos]
    box = (20, 15, 380, 290)

    def warp_all(threads):
        with ThreadPoolExecutor(threads) as pool:
            return [o.tobytes() for o in pool.map(W.warp_slice, photos, rigids, [box] * len(photos))]

    one, four = warp_all(1), warp_all(4)
    assert one == four
    assert one == [W._warp_slice_pillow(p, g, box).tobytes() for p, g in zip(photos, rigids, strict=True)]


def test_without_the_kernel_pillow_gives_the_same_bytes_with_one_warning(monkeypatch, caplog):
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (50, 70, 3), dtype=np.uint8)
    g = Rigid(2.0, 1.5, -0.5, (34.5, 24.5))
    fast = W.warp_slice(img, g, (3, 4, 60, 45))
    monkeypatch.setattr(W, "_warp", None)
    W._warn_no_kernel.cache_clear()
    with caplog.at_level(logging.WARNING, logger="grindstack.register"):
        slow = [W.warp_slice(img, g, (3, 4, 60, 45)) for _ in range(3)]
    W._warn_no_kernel.cache_clear()
    assert all(s.tobytes() == fast.tobytes() for s in slow)
    assert sum("not built" in r.getMessage() for r in caplog.records) == 1


def test_signed_images_take_the_pillow_path():
    img = np.arange(-60, 60, dtype=np.int16).reshape(10, 12)
    g = Rigid(1.0, 0.3, 0.2, (5.5, 4.5))
    assert np.array_equal(W.warp_slice(img, g, (0, 0, 12, 10)), W._warp_slice_pillow(img, g, (0, 0, 12, 10)))


def test_the_kernel_checks_its_arguments():
    warp = W._warp
    src = np.zeros((10, 12, 3), np.uint8)
    out = np.zeros((4, 5, 3), np.uint8)
    co = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    warp.affine_bilinear(src, out, co)  # the good call
    with pytest.raises(TypeError, match="uint8 or uint16"):
        warp.affine_bilinear(src.astype(np.float32), out, co)
    with pytest.raises(TypeError, match="uint8 or uint16"):
        warp.affine_bilinear(src.astype(np.int16), out.astype(np.int16), co)
    with pytest.raises(TypeError, match="uint8 or uint16"):
        warp.affine_bilinear(src.astype(">u2"), out.astype(">u2"), co)
    with pytest.raises(TypeError, match="dtype of src"):
        warp.affine_bilinear(src, out.astype(np.uint16), co)
    with pytest.raises(ValueError, match="dimensions"):
        warp.affine_bilinear(src.ravel(), out.ravel(), co)
    with pytest.raises(ValueError, match="dimensions like src"):
        warp.affine_bilinear(src, out[:, :, 0], co)
    with pytest.raises(ValueError, match="channels"):
        warp.affine_bilinear(src, out[:, :, :2].copy(), co)
    with pytest.raises(ValueError, match="packed"):
        warp.affine_bilinear(src[:, ::2], out, co)
    with pytest.raises(ValueError, match="C-contiguous"):
        warp.affine_bilinear(src, np.zeros((5, 4, 3), np.uint8).transpose(1, 0, 2), co)
    frozen = out.copy()
    frozen.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        warp.affine_bilinear(src, frozen, co)
    with pytest.raises(ValueError, match="6 entries"):
        warp.affine_bilinear(src, out, co[:5])
    with pytest.raises(ValueError, match="finite"):
        warp.affine_bilinear(src, out, (*co[:5], float("nan")))
    with pytest.raises(TypeError):
        warp.affine_bilinear(src, out, "abcdef")


# ----------------------------------------------------------------------------- grey average-down


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_grey_average_down_is_the_numpy_composition_bit_for_bit(dtype):
    """The compiled grey average-down of a registered slice (the neighbour shifts' input) is
    ``_block_mean_f32(channel_mean(img), f)`` bit for bit: colour, grey, one and four channels,
    odd sizes that drop a partial block, every factor."""
    from grindstack.imaging import channel_mean
    from grindstack.register.helpers import _block_mean_f32

    warp = importlib.import_module("grindstack._warp")
    rng = np.random.default_rng(7)
    for shape in [(700, 900, 3), (37, 45, 3), (64, 64), (33, 40, 1), (50, 61, 4), (9, 9, 2)]:
        img = rng.integers(0, np.iinfo(dtype).max, shape, dtype=dtype, endpoint=True)
        for f in (1, 2, 3, 4, 5, 7):
            ref = _block_mean_f32(channel_mean(img), f)
            got = W.grey_average_down(img, f)
            assert got.dtype == np.float32 and got.shape == ref.shape
            assert np.array_equal(got.view(np.uint32), ref.view(np.uint32)), (shape, f)
    out = np.empty((10, 10), np.float32)
    warp.grey_average_down(np.full((40, 40, 3), 255, np.uint8), 4, out)
    assert np.all(out == 255.0)
    # a view that is not C-contiguous takes the numpy path: the same values
    img = rng.integers(0, 256, (80, 90, 3), dtype=np.uint8)
    view = img[::2, ::-1]
    assert np.array_equal(W.grey_average_down(view, 4), _block_mean_f32(channel_mean(view), 4))
    with pytest.raises(ValueError, match="float32 of shape"):
        warp.grey_average_down(img, 4, np.empty((20, 21), np.float32))
    with pytest.raises(ValueError, match="C-contiguous uint8 or uint16"):
        warp.grey_average_down(img.astype(np.int16), 4, np.empty((20, 22), np.float32))
