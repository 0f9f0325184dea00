"""Tests of grindstack.render: Cycles turntables (tiny renders) and virtual X-rays."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from skimage.measure import marching_cubes

from grindstack import render
from grindstack.io import InputError, probe_mp4, read_image, read_volume_tiff, write_volume_tiff

SPACING_UM = (100.0, 100.0, 100.0)
N = 40


# ----------------------------------------------------------------------------- helpers


def _fields(n=N):
    """Signed fields (> 0 inside) of an asymmetric test fossil: a ridged ellipsoid body
    (long along x) and a round knob in front of it (towards -y) and a little above."""
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float32)
    c = (n - 1) / 2
    body = 1 - np.sqrt(((x - c) / (0.38 * n)) ** 2 + ((y - c) / (0.25 * n)) ** 2 + ((z - c) / (0.2 * n)) ** 2)
    body = body + 0.04 * np.sin(x / n * 40)
    knob = 1 - np.sqrt((x - c) ** 2 + (y - (c - 0.3 * n)) ** 2 + (z - (c + 0.1 * n)) ** 2) / (0.12 * n)
    return body, knob


def _write_ply(path, v, f):
    from grindstack.mesh import export_mesh  # binary PLY in mm, as the mesh stage writes it

    export_mesh(np.asarray(v, float), np.asarray(f), ply=path)


def _mesh(field, spacing_um=SPACING_UM):
    """Mesh in mm with (x, y, z) = (col*sx, row*sy, slice*sz), outward faces."""
    v, f, _, _ = marching_cubes(field, 0.0, spacing=tuple(s / 1000 for s in spacing_um))
    return v[:, ::-1].copy(), f[:, ::-1].copy()


def _model_mask(img, tol=40):
    bg = np.median(np.concatenate([img[0], img[-1], img[:, 0], img[:, -1]]).reshape(-1, 3), axis=0)
    return np.abs(img.astype(int) - bg).max(axis=2) > tol, bg


def _decode(path):
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen]


def _ray_centroid_x(img):
    w = img.astype(float)
    return float((w.sum(0) * np.arange(w.shape[1])).sum() / w.sum() - (w.shape[1] - 1) / 2)


# ----------------------------------------------------------------------------- turntable


@pytest.fixture(scope="module")
def turntable(tmp_path_factory):
    d = tmp_path_factory.mktemp("turntable")
    body, knob = _fields()
    vb, fb = _mesh(body)
    vk, fk = _mesh(knob)
    _write_ply(d / "body.ply", vb, fb)
    _write_ply(d / "knob.ply", vk, fk)
    write_volume_tiff(d / "vol.tif", (((body > 0) | (knob > 0)) * 200).astype(np.uint8), SPACING_UM)
    res = render.render_turntable(
        [d / "body.ply", d / "knob.ply"],
        d / "tt.mp4",
        d / "poster.png",
        d / "tt.blend",
        part_colours=[(0.8, 0.15, 0.1), (0.1, 0.25, 0.85)],
        frames=4,
        resolution=(96, 96),
        samples=4,
        scale_bar_mm="auto",
        threads=2,
    )
    return d, res, np.concatenate([vb, vk])


def test_turntable_video_and_framing(turntable):
    d, res, verts = turntable
    info = probe_mp4(d / "tt.mp4")
    assert (info["frames"], info["width"], info["height"]) == (4, 96, 96)
    assert res["device"] == "CPU" and res["frames"] == 4 and res["seconds_per_frame"] > 0
    frames = _decode(d / "tt.mp4")
    for i, img in enumerate(frames):
        mask, bg = _model_mask(img)
        mask[-20:, :40] = False  # scale bar corner
        ys, xs = np.nonzero(mask)
        assert ys.min() > 1 and xs.min() > 1 and ys.max() < 94 and xs.max() < 94, f"frame {i} touches the border"
        assert 0.08 < mask.mean() < 0.7, f"frame {i}: model covers {mask.mean():.2f} of the frame"
        model = img[mask].astype(float).mean()
        assert model > bg.mean() + 40, f"frame {i}: model too dark ({model:.0f} vs bg {bg.mean():.0f})"
    # true scale: at frame 0 image right is +x, whose extent elevation does not shorten
    mask, _ = _model_mask(frames[0])
    mask[-20:, :40] = False
    xs = np.nonzero(mask.any(0))[0]
    width_px = xs.max() - xs.min() + 1
    expected = np.ptp(verts[:, 0]) * res["px_per_mm"]
    assert abs(width_px - expected) <= 3, (width_px, expected)
    assert res["px_per_mm"] == pytest.approx(96 / res["ortho_scale_mm"])


def test_turntable_poster_lit_colours_and_scale_bar(turntable):
    d, res, verts = turntable
    img = read_image(d / "poster.png")
    assert img.shape == (96, 96, 3)
    mask, bg = _model_mask(img)
    r, g, b = (img[..., k].astype(int) for k in range(3))
    red = mask & (r > b + 40)
    blue = mask & (b > r + 40)
    assert red.sum() > 200 and blue.sum() > 30, "the two parts must show their two colours"
    sat = (img[mask] >= 250).all(axis=1).mean()
    assert sat < 0.05, "blown-out highlights"
    # scale bar: auto length is 1-2-5, ~1/4-1/5 of the model; drawn exactly px_per_mm * L long
    size = np.ptp(verts, axis=0).max()
    assert res["scale_bar_mm"] in (1.0, 2.0, 5.0, 0.5, 0.2)
    assert size / 7 < res["scale_bar_mm"] < size / 2.5
    bar = res["scale_bar"]
    assert bar["length_px"] == round(res["scale_bar_mm"] * res["px_per_mm"])
    row = (img[bar["y0"]] == 255).all(axis=1)
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, row.astype(int), 0])))[::2]
    assert abs(runs.max() - res["scale_bar_mm"] * res["px_per_mm"]) <= 1.0


def test_blend_reopens_with_units_and_meshes(turntable):
    d, _, _ = turntable
    code = (
        "import bpy, json, sys\n"
        f"bpy.ops.wm.open_mainfile(filepath={str(d / 'tt.blend')!r})\n"
        "s = bpy.context.scene; u = s.unit_settings\n"
        "print('JSON' + json.dumps({'sys': u.system, 'len': u.length_unit, 'scale': u.scale_length,\n"
        "  'meshes': sorted(o.name for o in s.objects if o.type == 'MESH'), 'end': s.frame_end,\n"
        "  'engine': s.render.engine, 'cam': s.camera.data.type}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("JSON"))
    info = json.loads(line[4:])
    assert info["sys"] == "METRIC" and info["len"] == "MILLIMETERS"
    assert info["scale"] == pytest.approx(0.001)
    assert info["meshes"] == ["body", "knob"]
    assert info["end"] == 4 and info["engine"] == "CYCLES" and info["cam"] == "ORTHO"
    assert not list(d.glob("*.blend1")) and not list(d.glob(".*tmp*"))


def test_turntable_and_xray_turn_the_same_way(turntable):
    """The knob starts in front (-y); a quarter turn (+1 direction) brings it to the right
    (+x) in both products, three quarters to the left."""
    d, res, _ = turntable
    tt = _decode(d / "tt.mp4")
    vol = read_volume_tiff(d / "vol.tif")
    xr = list(render.xray_frames(vol[0], vol[1], frames=4, size=96))
    for i, sign in ((1, 1), (3, -1)):
        img = tt[i].astype(int)
        mask, _ = _model_mask(tt[i])
        red = mask & (img[..., 0] > img[..., 2] + 40)
        blue = mask & (img[..., 2] > img[..., 0] + 40)
        tt_cx = np.nonzero(blue)[1].mean() - np.nonzero(red)[1].mean()  # knob relative to body
        xr_cx = _ray_centroid_x(xr[i])  # the volume (and body) is centred on the frame
        assert np.sign(tt_cx) == sign and np.sign(xr_cx) == sign, (i, tt_cx, xr_cx)
        assert abs(tt_cx) > 2 and abs(xr_cx) > 1


def test_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        render.render_turntable([tmp_path / "none.ply"], tmp_path / "a.mp4", tmp_path / "a.png", tmp_path / "a.blend")
    _write_ply(tmp_path / "m.ply", np.eye(3), np.array([[0, 1, 2]]))
    with pytest.raises(InputError, match="preset"):
        render.render_turntable([tmp_path / "m.ply"], tmp_path / "a.mp4", tmp_path / "a.png", tmp_path / "a.blend",
                                preset="fancy")
    with pytest.raises(InputError, match="part_colours"):
        render.render_turntable([tmp_path / "m.ply"], tmp_path / "a.mp4", tmp_path / "a.png", tmp_path / "a.blend",
                                part_colours=[(1, 0, 0), (0, 1, 0)])
    with pytest.raises(InputError, match="axis"):
        render.render_turntable([tmp_path / "m.ply"], tmp_path / "a.mp4", tmp_path / "a.png", tmp_path / "a.blend",
                                axis="w")


# ----------------------------------------------------------------------------- pure helpers


def test_select_device():
    assert render.select_device("auto", {"OPTIX": ["RTX 4090"], "CUDA": ["RTX 4090"]}) == ("GPU", "OPTIX")
    assert render.select_device("auto", {"OPTIX": [], "CUDA": ["A100"]}) == ("GPU", "CUDA")
    assert render.select_device("auto", {}) == ("CPU", None)
    assert render.select_device("AUTO", {"CUDA": []}) == ("CPU", None)
    assert render.select_device("cpu", {"OPTIX": ["RTX"]}) == ("CPU", None)
    assert render.select_device("gpu", {"HIP": ["W7900"]}) == ("GPU", "HIP")
    assert render.select_device("cuda", {"OPTIX": ["RTX"], "CUDA": ["RTX"]}) == ("GPU", "CUDA")
    with pytest.raises(InputError, match="no GPU"):
        render.select_device("gpu", {})
    with pytest.raises(InputError, match="no OPTIX"):
        render.select_device("optix", {"CUDA": ["RTX"]})
    with pytest.raises(InputError, match="auto, cpu, gpu"):
        render.select_device("fast", {})


def test_presets_rule():
    d = {"samples": None, "resolution": None, "denoise": None}
    p = render._resolve_params("publication", dict(d))
    assert p["samples"] == 256 and p["resolution"] == (1920, 1080)
    p = render._resolve_params("publication", {**d, "samples": 64})
    assert p["samples"] == 64 and p["resolution"] == (1920, 1080)
    # an explicit value wins even when it equals the preview preset's
    p = render._resolve_params("publication", {**d, "samples": 16, "resolution": (480, 480)})
    assert p["samples"] == 16 and p["resolution"] == (480, 480)
    p = render._resolve_params("preview", {**d, "resolution": (95, 64)})
    assert p["samples"] == 16 and p["resolution"] == (96, 64) and p["poster_samples"] == 64


def test_camera_conventions():
    for axis in "xyz":
        for el in (0, 20, -35):
            r, u, b = render.camera_basis(axis, el)
            np.testing.assert_allclose(np.cross(r, u), b, atol=1e-12)
            np.testing.assert_allclose([r @ r, u @ u, b @ b], 1, atol=1e-12)
    r, u, b = render.camera_basis("z", 0)
    np.testing.assert_allclose((r, u, b), ([1, 0, 0], [0, 0, 1], [0, -1, 0]), atol=1e-12)
    # +90° about z carries the front point (-y, towards the camera) to image right (+x)
    np.testing.assert_allclose(render.axis_rotation("z", 90) @ [0, -1, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(render.frame_angles_deg(4, -1), [0, -90, -180, -270])


def test_auto_scale_bar_and_drawing():
    assert render.auto_scale_bar_mm(23) == 5
    assert render.auto_scale_bar_mm(4.75) == 1
    assert render.auto_scale_bar_mm(100) == 20
    assert render.auto_scale_bar_mm(2.2) == pytest.approx(0.5)
    img = np.zeros((120, 200, 3), np.uint8)
    out, info = render.draw_scale_bar(img, 2.0, 17.3)
    assert info["length_px"] == 35
    rows = np.nonzero((out == 255).all(2).sum(1) == 35)[0]
    assert len(rows) >= 2  # bar thickness
    assert (out[: rows.min() - 1] == 255).any(), "label above the bar"
    with pytest.raises(InputError, match="does not fit"):
        render.draw_scale_bar(img, 50.0, 17.3)


def test_read_ply_binary_ascii_quads(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    (tmp_path / "q.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        + "".join(f"{a} {b} {c}\n" for a, b, c in v)
        + "4 0 1 2 3\n"
    )
    vv, ff = render.read_ply(tmp_path / "q.ply")
    np.testing.assert_allclose(vv, v)
    np.testing.assert_array_equal(ff, [[0, 1, 2], [0, 2, 3]])
    body, _ = _fields(16)
    v2, f2 = _mesh(body)
    _write_ply(tmp_path / "b.ply", v2, f2)
    vv, ff = render.read_ply(tmp_path / "b.ply")
    np.testing.assert_allclose(vv, v2, rtol=1e-6)
    np.testing.assert_array_equal(ff, f2)
    (tmp_path / "bad.ply").write_bytes(b"solid x\n")
    with pytest.raises(InputError, match="not a PLY"):
        render.read_ply(tmp_path / "bad.ply")


# ----------------------------------------------------------------------------- X-ray


def _box_volume(nz, sz_um, extent_um=(4000, 2000, 3000)):
    """A bright box in a dark volume of fixed physical size: box z in [1/5, 4/5], y and x
    in [1/4, 3/4] of the extent."""
    ny, nx = 20, 30
    vol = np.zeros((nz, ny, nx), np.uint8)
    vol[nz // 5 : nz - nz // 5, 5:15, 7:22] = 200
    return vol, (sz_um, extent_um[1] / ny, extent_um[2] / nx)


def test_xray_video_frames_and_bright_cube(tmp_path):
    vol = np.full((24, 24, 24), 5, np.uint8)
    vol[8:16, 8:16, 8:16] = 250
    write_volume_tiff(tmp_path / "v.tif", vol, (50.0, 50.0, 50.0))
    res = render.xray_video(tmp_path / "v.tif", tmp_path / "x.mp4", tmp_path / "x.png", frames=3, max_size=63)
    info = probe_mp4(tmp_path / "x.mp4")
    assert (info["frames"], info["width"], info["height"]) == (3, 64, 64)
    assert res["size"] == 64
    poster = read_image(tmp_path / "x.png")
    assert poster.shape == (64, 64, 3)
    for img in _decode(tmp_path / "x.mp4"):
        g = img[..., 0].astype(int)
        assert g[28:36, 28:36].mean() > 200  # the cube, centred
        assert g[:4, :4].mean() < 10  # outside the volume


def test_xray_mean_vs_max_and_no_flicker():
    z, y, x = np.mgrid[0:32, 0:32, 0:32]
    vol = (np.sqrt((x - 15.5) ** 2 + (y - 15.5) ** 2 + (z - 15.5) ** 2) < 12).astype(np.uint8) * 60
    vol[14:18, 14:18, 20:24] = 255  # small bright inclusion
    mean = list(render.xray_frames(vol, (20, 20, 20), frames=4, size=64, mode="mean"))
    mx = list(render.xray_frames(vol, (20, 20, 20), frames=4, size=64, mode="max"))
    # a uniform ball: flat disc in the max projection, bright centre / dark rim in the mean
    row_mean, row_max = mean[0][32, 20:30].astype(int), mx[0][32, 20:30].astype(int)  # left of the inclusion
    assert np.ptp(row_max) <= 3 and row_max.min() > 20
    assert row_mean[-1] - row_mean[0] > 40
    # the max projection shows the inclusion at full brightness at every angle
    assert all(f.max() == 255 for f in mx)
    # contrast fixed for the sequence: the sphere looks the same from every side
    sphere = (np.sqrt((x - 15.5) ** 2 + (y - 15.5) ** 2 + (z - 15.5) ** 2) < 12).astype(np.uint8) * 100
    frames = list(render.xray_frames(sphere, (20, 20, 20), frames=6, size=64))
    means = [f.astype(float).mean() for f in frames]
    assert np.ptp(means) < 1.0


def test_xray_honours_anisotropic_spacing_and_scale():
    iso = _box_volume(50, 80.0)
    aniso = _box_volume(10, 400.0)
    shapes = []
    for vol, sp in (iso, aniso):
        proj = render.XrayProjector(vol, sp, size=96, elevation_deg=0)
        img = proj.project(0.0, "max")
        m = img > img.max() / 2
        rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
        shapes.append((np.ptp(rows) + 1, np.ptp(cols) + 1))
        # image right is x (box 15 of 30 columns = 1500 µm), up is z (box 3/5 of 4000 µm)
        assert abs(shapes[-1][1] - 1.5 / proj.pix_mm) <= 2
        assert abs(shapes[-1][0] - 2.4 / proj.pix_mm) <= 2
    assert abs(shapes[0][0] - shapes[1][0]) <= 1 and abs(shapes[0][1] - shapes[1][1]) <= 1


def test_xray_elevation_and_axes():
    """At 90° elevation about z the camera looks straight down (a bar along y runs up the
    image); at 0° elevation a quarter turn lays that bar along the image's x."""
    vol = np.zeros((10, 40, 20), np.uint8)  # z, y, x
    vol[4:6, 5:35, 8:12] = 200  # long along y
    img = render.XrayProjector(vol, (50, 50, 50), size=96, elevation_deg=90).project(0.0, "max")
    m = img > 100
    assert np.ptp(np.nonzero(m.any(1))[0]) > 2.5 * np.ptp(np.nonzero(m.any(0))[0])
    img = render.XrayProjector(vol, (50, 50, 50), size=96, elevation_deg=0).project(90.0, "max")
    m = img > 100
    assert np.ptp(np.nonzero(m.any(0))[0]) > 4 * np.ptp(np.nonzero(m.any(1))[0])  # y turned to x
