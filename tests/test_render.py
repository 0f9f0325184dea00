"""Tests of grindstack.render: Cycles turntables (tiny renders) and virtual X-rays."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from skimage.measure import marching_cubes

from grindstack import framing, palette, params, render, video, xray
from grindstack.io import InputError, read_image, read_volume_tiff, write_volume_tiff
from grindstack.io.mp4 import probe_mp4
from grindstack.meshio import export_mesh
from grindstack.palette import palette_colour
from grindstack.params import RenderParams
from grindstack.render.blend import blend_blocks, blend_struct_fields, stable_blend
from grindstack.render.devices import select_device
from grindstack.render.scene import _apply_settings, read_mesh
from grindstack.render.scene_plan import (
    FRAME_MARGIN,
    SceneSettings,
    area_light_pose,
    camera_placement,
    cycles_settings,
    playback_rate,
    render_settings,
    scene_framing,
    shadow_plane,
    studio_lights,
    turn_keyframes,
)
from grindstack.render.turntable import (
    burn_scale_bar,
    checked_preset,
    existing_mesh_paths,
    parse_scale_bar_mm,
    part_colour_list,
    scale_bar_length_mm,
    turntable_job,
    turntable_result,
)
from grindstack.xray.frames import xray_display, xray_frames
from grindstack.xray.parts import _ramp_lut, fossil_ramp
from grindstack.xray.projector import XrayProjector, _sum_sheared
from grindstack.xray.videos import read_xray_volume, xray_level

REPO = Path(__file__).resolve().parents[1]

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
        RenderParams(frames=4, resolution=[96, 96], samples=4, scale_bar_mm="auto"),
        part_colours=[(0.8, 0.15, 0.1), (0.1, 0.25, 0.85)],
        threads=2,
    )
    return d, res, np.concatenate([vb, vk])


def test_turntable_video_and_framing(turntable):
    d, res, verts = turntable
    info = probe_mp4(d / "tt.mp4")
    assert (info["frames"], info["width"], info["height"]) == (4, 96, 96)
    assert res["device"] == "CPU" and res["frames"] == 4 and res["seconds_per_frame"] > 0
    frames = _decode(d / "tt.mp4")
    assert len(frames) == 4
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
        "import bpy, json, math, sys\n"
        f"bpy.ops.wm.open_mainfile(filepath={str(d / 'tt.blend')!r})\n"
        "s = bpy.context.scene; u = s.unit_settings\n"
        "p = s.objects['turntable_pivot']; turn = []\n"
        "for f in (1, 2, 3):\n"
        "    s.frame_set(f); turn.append(math.degrees(p.rotation_euler[2]))\n"
        "print('JSON' + json.dumps({'sys': u.system, 'len': u.length_unit, 'scale': u.scale_length,\n"
        "  'meshes': sorted(o.name for o in s.objects if o.type == 'MESH'), 'end': s.frame_end,\n"
        "  'engine': s.render.engine, 'cam': s.camera.data.type, 'turn': turn}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("JSON"))
    info = json.loads(line[4:])
    assert info["sys"] == "METRIC" and info["len"] == "MILLIMETERS"
    assert info["scale"] == pytest.approx(0.001)
    assert info["meshes"] == ["body", "knob"]
    assert info["end"] == 4 and info["engine"] == "CYCLES" and info["cam"] == "ORTHO"
    # frame i is at 360 i / frames degrees (linear keys: Blender's default eases in and out)
    np.testing.assert_allclose(info["turn"], [0.0, 90.0, 180.0], atol=1e-3)
    assert not list(d.glob("*.blend1")) and not list(d.glob(".*tmp*"))


def test_turntable_and_xray_turn_the_same_way(turntable):
    """The knob starts in front (-y); a quarter turn (+1 direction) brings it to the right
    (+x) in both products, three quarters to the left."""
    d, res, _ = turntable
    tt = _decode(d / "tt.mp4")
    vol = read_volume_tiff(d / "vol.tif")
    xr = list(xray_frames(vol[0], vol[1], frames=4, size=96, mode="mean"))
    for i, sign in ((1, 1), (3, -1)):
        img = tt[i].astype(int)
        mask, _ = _model_mask(tt[i])
        red = mask & (img[..., 0] > img[..., 2] + 40)
        blue = mask & (img[..., 2] > img[..., 0] + 40)
        tt_cx = np.nonzero(blue)[1].mean() - np.nonzero(red)[1].mean()  # knob relative to body
        xr_cx = _ray_centroid_x(xr[i])  # the volume (and body) is centred on the frame
        assert np.sign(tt_cx) == sign and np.sign(xr_cx) == sign, (i, tt_cx, xr_cx)
        assert abs(tt_cx) > 2 and abs(xr_cx) > 1


def test_xray_frames_are_the_turntable_frames(turntable):
    """Framed on the meshes' bounding sphere like the turntable, the fossil X-ray's
    silhouette is the turntable's in every frame: same angles (a linear turn, not
    Blender's default ease-in/out), same centre, same scale; side by side they line up."""
    d, res, verts = turntable
    tt = _decode(d / "tt.mp4")
    vol, sp = read_volume_tiff(d / "vol.tif")
    centre, radius = framing.bounding_sphere(verts)
    xr = list(xray_frames(vol, sp, frames=4, resolution=(96, 96), mode="fossil", threshold=100,
                                 keep_points_mm=verts, centre_mm=centre, radius_mm=radius))
    assert res["centre_mm"] == pytest.approx(list(centre)) and res["radius_mm"] == pytest.approx(radius)
    assert len(tt) == len(xr) == 4
    for i, (a, b) in enumerate(zip(tt, xr, strict=True)):
        m_tt, _ = _model_mask(a)
        m_tt[-20:, :40] = False  # scale bar
        m_xr = b > 40  # the X-ray's edge is soft (partial voxels)
        iou = (m_tt & m_xr).sum() / (m_tt | m_xr).sum()
        assert iou > 0.85, f"frame {i}: turntable and X-ray silhouettes overlap by IoU {iou:.2f}"
        (y0, x0), (y1, x1) = np.argwhere(m_tt).min(0), np.argwhere(m_tt).max(0)
        (v0, u0), (v1, u1) = np.argwhere(m_xr).min(0), np.argwhere(m_xr).max(0)
        assert max(abs(x0 - u0), abs(x1 - u1), abs(y0 - v0), abs(y1 - v1)) <= 3, (i, (x0, x1, y0, y1), (u0, u1, v0, v1))
    assert max(f.max() for f in xr) == 255


def test_bad_inputs(tmp_path):
    outs = (tmp_path / "a.mp4", tmp_path / "a.png", tmp_path / "a.blend")
    with pytest.raises(InputError, match="does not exist"):
        render.render_turntable([tmp_path / "none.ply"], *outs, RenderParams())
    with pytest.raises(InputError, match="at least one mesh"):
        render.render_turntable([], *outs, RenderParams())
    _write_ply(tmp_path / "m.ply", np.eye(3), np.array([[0, 1, 2]]))
    with pytest.raises(InputError, match="preset"):
        render.render_turntable([tmp_path / "m.ply"], *outs, RenderParams(preset="fancy"))
    with pytest.raises(InputError, match="part_colours"):
        render.render_turntable([tmp_path / "m.ply"], *outs, RenderParams(), part_colours=[(1, 0, 0), (0, 1, 0)])
    with pytest.raises(InputError, match="axis"):
        render.render_turntable([tmp_path / "m.ply"], *outs, RenderParams(axis="w"))
    with pytest.raises(InputError, match="scale_bar_mm"):
        render.render_turntable([tmp_path / "m.ply"], *outs, RenderParams(scale_bar_mm="big"))
    with pytest.raises(InputError, match="device"):
        render.render_turntable([tmp_path / "m.ply"], *outs, RenderParams(device="fast"))
    assert not any(p.exists() for p in outs)


# ----------------------------------------------------------------------------- pure helpers


def test_select_device():
    assert select_device("auto", {"OPTIX": ["RTX 4090"], "CUDA": ["RTX 4090"]}) == ("GPU", "OPTIX")
    assert select_device("auto", {"OPTIX": [], "CUDA": ["A100"]}) == ("GPU", "CUDA")
    assert select_device("auto", {}) == ("CPU", None)
    assert select_device("AUTO", {"CUDA": []}) == ("CPU", None)
    assert select_device("cpu", {"OPTIX": ["RTX"]}) == ("CPU", None)
    assert select_device("gpu", {"HIP": ["W7900"]}) == ("GPU", "HIP")
    assert select_device("cuda", {"OPTIX": ["RTX"], "CUDA": ["RTX"]}) == ("GPU", "CUDA")
    with pytest.raises(InputError, match="no GPU"):
        select_device("gpu", {})
    with pytest.raises(InputError, match="no OPTIX"):
        select_device("optix", {"CUDA": ["RTX"]})
    with pytest.raises(InputError, match="auto, cpu, gpu"):
        select_device("fast", {})


def test_presets_rule():
    d = {"samples": None, "resolution": None, "denoise": None}
    p = params.resolve_preset("publication", dict(d))
    assert p["samples"] == 256 and p["resolution"] == (1920, 1080)
    p = params.resolve_preset("publication", {**d, "samples": 64})
    assert p["samples"] == 64 and p["resolution"] == (1920, 1080)
    # an explicit value wins even when it equals the preview preset's
    p = params.resolve_preset("publication", {**d, "samples": 16, "resolution": (480, 480)})
    assert p["samples"] == 16 and p["resolution"] == (480, 480)
    p = params.resolve_preset("preview", {**d, "resolution": (95, 64)})
    assert p["samples"] == 16 and p["resolution"] == (96, 64) and p["poster_samples"] == 64


def test_render_params_are_the_schema_section():
    """RenderParams has exactly the turntable's keys of the schema's render section (not the
    X-ray's xray_* keys), in order, with its defaults (None where the preset supplies them)."""
    root = Path(__file__).resolve().parents[1]
    schema = yaml.safe_load((root / "workflow" / "schemas" / "config.schema.yaml").read_text())
    props = {k: v for k, v in schema["properties"]["render"]["properties"].items() if not k.startswith("xray_")}
    assert [f.name for f in dataclasses.fields(RenderParams)] == list(props)
    assert RenderParams().as_dict() == {k: v.get("default") for k, v in props.items()}
    assert RenderParams().resolution is None and RenderParams().samples is None
    shipped = {k: v for k, v in yaml.safe_load((root / "config" / "config.yaml").read_text())["render"].items()
               if not k.startswith("xray_")}
    assert RenderParams.from_dict(shipped).as_dict() == {**RenderParams().as_dict(), **shipped}
    assert RenderParams.from_dict({"samples": 8, "resolution": [64, 32]}).resolution == [64, 32]
    with pytest.raises(InputError, match="xray_mode"):
        RenderParams.from_dict({"xray_mode": "fossil"})
    with pytest.raises(dataclasses.FrozenInstanceError):
        RenderParams().frames = 3


def test_checked_preset_validates_the_turn_and_applies_the_preset():
    p = checked_preset(RenderParams(resolution=[95, 64], axis="Y"))
    assert p == {**params.PRESETS["preview"], "resolution": (96, 64), "denoise": True}
    p = checked_preset(RenderParams(preset="publication", samples=8, denoise=False))
    assert (p["samples"], p["resolution"], p["denoise"], p["poster_samples"]) == (8, (1920, 1080), False, 32)
    for bad, match in (({"axis": "w"}, "axis"), ({"frames": 0}, "frames"), ({"direction": 2}, "direction"),
                       ({"preset": "fancy"}, "preset"), ({"samples": 0}, "samples")):
        with pytest.raises(InputError, match=match):
            checked_preset(RenderParams(**bad))


def test_existing_mesh_paths(tmp_path):
    (tmp_path / "a.ply").write_text("")
    assert existing_mesh_paths([str(tmp_path / "a.ply")]) == [tmp_path / "a.ply"]
    with pytest.raises(InputError, match="at least one"):
        existing_mesh_paths([])
    with pytest.raises(InputError, match="b.ply: mesh file does not exist"):
        existing_mesh_paths([tmp_path / "a.ply", tmp_path / "b.ply"])


def test_part_colour_list():
    assert part_colour_list(1, None, (0.8, 0.72, 0.6)) == [[0.8, 0.72, 0.6]]
    assert part_colour_list(3, None, [0.1, 0.2, 0.3]) == [
        [0.1, 0.2, 0.3], list(palette_colour(1)), list(palette_colour(2))]
    assert part_colour_list(2, [(1, 0, 0, 1), [0, 0.5, 1]], None) == [[1.0, 0.0, 0.0], [0.0, 0.5, 1.0]]
    with pytest.raises(InputError, match="2 colours for 3 parts"):
        part_colour_list(3, [(1, 0, 0), (0, 1, 0)], (0.8, 0.72, 0.6))


@pytest.mark.parametrize("value, expected", [
    ("auto", "auto"), (" AUTO ", "auto"), (0, 0.0), (0.0, 0.0), ("0", 0.0), ("off", 0.0), ("none", 0.0),
    (None, 0.0), (False, 0.0), (2, 2.0), ("2.5", 2.5), (0.25, 0.25),
])
def test_parse_scale_bar_mm(value, expected):
    assert parse_scale_bar_mm(value) == expected


def test_parse_scale_bar_mm_refuses_a_word():
    with pytest.raises(InputError, match="scale_bar_mm must be auto"):
        parse_scale_bar_mm("big")


def test_turntable_job_is_the_child_processes_json_format(tmp_path):
    """The job keeps the format the child reads (one key per setting, the resolved preset)."""
    params = RenderParams(frames=4, fps=24, resolution=[95, 64], seed=3, device="cpu", roughness=0.4,
                          background=[0.1, 0.2, 0.3], shadow_catcher=True, elevation_deg=10, axis="X",
                          direction=-1, scale_bar_mm=2)
    preset = checked_preset(params)
    job = turntable_job([tmp_path / "a.ply"], (tmp_path / "v.mp4", tmp_path / "p.png", tmp_path / "s.blend"),
                               params, preset, [[0.8, 0.72, 0.6]], 2.0, 3)
    assert job == {
        "mesh_paths": [str(tmp_path / "a.ply")],
        "out_mp4": str(tmp_path / "v.mp4"), "out_poster": str(tmp_path / "p.png"),
        "out_blend": str(tmp_path / "s.blend"),
        "colours": [[0.8, 0.72, 0.6]],
        "params": {"samples": 16, "resolution": [96, 64], "denoise": True, "max_bounces": 2,
                   "poster_samples": 64, "denoise_prefilter": "FAST", "denoise_quality": "FAST"},
        "frames": 4, "fps": 24.0, "seed": 3, "device": "cpu", "roughness": 0.4, "background": [0.1, 0.2, 0.3],
        "shadow_catcher": True, "elevation_deg": 10.0, "axis": "x", "direction": -1, "scale_bar_mm": 2.0,
        "threads": 3, "preset": "preview",
    }
    settings = SceneSettings.from_job(json.loads(json.dumps(job)))
    assert settings == SceneSettings(
        frames=4, fps=24.0, resolution=(96, 64), samples=16, denoise=True, denoise_prefilter="FAST",
        denoise_quality="FAST", max_bounces=2, seed=3, roughness=0.4, background=(0.1, 0.2, 0.3),
        shadow_catcher=True, elevation_deg=10.0, axis="x", direction=-1, threads=3)


def test_scene_framing_known_answer():
    v = np.array([[0.0, 0.0, 0.0], [6.0, 0.0, 0.0], [0.0, 8.0, 0.0]])
    f = scene_framing(v, (200, 100))
    # box centre (3, 4, 0); every corner point 5 mm from it; 2 r (1 + margin) * 200 / 100 wide
    assert f["centre_mm"] == [3.0, 4.0, 0.0] and f["radius_mm"] == pytest.approx(5.0)
    assert f["model_size_mm"] == 8.0
    assert f["ortho_scale_mm"] == pytest.approx(2 * 5 * (1 + FRAME_MARGIN) * 2)
    assert f["px_per_mm"] == pytest.approx(200 / f["ortho_scale_mm"])


def test_turn_keyframes_and_playback_rate():
    assert turn_keyframes("z", 1) == (2, [0.0, 0.0, 2 * np.pi])
    assert turn_keyframes("y", -1) == (1, [0.0, -2 * np.pi, 0.0])
    assert playback_rate(12) == (12, 1.0)
    rate, base = playback_rate(29.97)
    assert rate == 30 and rate / base == pytest.approx(29.97)
    assert playback_rate(0.4) == (1, 2.5)


def test_camera_placement_known_answer():
    cam = camera_placement(np.array([3.0, 4.0, 0.0]), 5.0, "z", 0.0)
    # axis z at zero elevation: right +x, up +z, the camera on -y looking along +y
    np.testing.assert_allclose(cam["right"], [1, 0, 0])
    np.testing.assert_allclose(cam["up"], [0, 0, 1])
    np.testing.assert_allclose(cam["back"], [0, -1, 0])
    np.testing.assert_allclose(cam["location"], [3.0, -16.0, 0.0])
    assert (cam["clip_start"], cam["clip_end"]) == (0.25, 200.0)
    assert camera_placement(np.zeros(3), 0.01, "z", 20)["clip_start"] == 1e-3


def test_studio_lights_known_answer():
    ex, ey, ez = np.eye(3)
    lights = studio_lights(2.0, ex, ez, -ey)
    assert [name for name, *_ in lights] == ["key", "fill", "rim"]
    expect = {"key": ([-0.75, -0.9, 0.75], 4.0, 300 * np.pi), "fill": ([1.0, -0.7, -0.05], 8.0, 90 * np.pi),
              "rim": ([0.4, 1.0, 0.8], 3.0, 360 * np.pi)}
    for name, direction, distance, size, power in lights:
        d, s, w = expect[name]
        np.testing.assert_allclose(direction, d)
        assert distance == 10.0 and size == s and power == pytest.approx(w)


def test_area_light_pose_known_answer():
    direction = np.array([0.0, 3.0, 0.0])
    pos, x, y, z = area_light_pose([1.0, 2.0, 3.0], direction, 2.0)
    np.testing.assert_allclose(pos, [1.0, 4.0, 3.0])
    np.testing.assert_allclose(np.stack([x, y, z]), [[-1, 0, 0], [0, 0, 1], [0, 1, 0]], atol=1e-12)
    np.testing.assert_array_equal(direction, [0.0, 3.0, 0.0])  # not normalised in place
    pos, x, y, z = area_light_pose(np.zeros(3), [0.0, 0.0, -5.0], 1.0)  # near the z axis: other helper
    np.testing.assert_allclose(np.stack([pos, x, y, z]), [[0, 0, -1], [0, 1, 0], [1, 0, 0], [0, 0, -1]], atol=1e-12)
    np.testing.assert_allclose(np.cross(x, y), z, atol=1e-12)  # right-handed: the light shines along -z


def test_shadow_plane_known_answer():
    size, loc, rot = shadow_plane(np.array([1.0, 2.0, 3.0]), 2.0, 2)
    assert size == 80.0 and rot == (0, 0, 0)
    np.testing.assert_allclose(loc, [1.0, 2.0, 0.98])
    size, loc, rot = shadow_plane(np.array([1.0, 2.0, 3.0]), 2.0, 0)
    np.testing.assert_allclose(loc, [-1.02, 2.0, 3.0])
    assert rot == (0, np.pi / 2, 0)


def test_render_and_cycles_settings_known_answer():
    s = SceneSettings(frames=4, fps=12.0, resolution=(96, 64), samples=64, denoise=False,
                             denoise_prefilter="ACCURATE", denoise_quality="HIGH", max_bounces=8, seed=5, threads=0,
                      roughness=0.55, background=(0.05, 0.05, 0.06), shadow_catcher=False, elevation_deg=20.0,
                      axis="z", direction=1)
    r = render_settings(s)
    assert list(r) == ["engine", "resolution_x", "resolution_y", "resolution_percentage", "film_transparent",
                       "use_persistent_data", "threads_mode", "threads", "image_settings", "filepath"]
    assert (r["engine"], r["resolution_x"], r["resolution_y"], r["threads"]) == ("CYCLES", 96, 64, 1)
    assert r["image_settings"] == {"file_format": "PNG", "color_mode": "RGB", "color_depth": "8"}
    c = cycles_settings(s)
    assert (c["samples"], c["preview_samples"], c["seed"], c["use_denoising"]) == (64, 32, 5, False)
    assert (c["denoising_prefilter"], c["denoising_quality"]) == ("ACCURATE", "HIGH")
    assert (c["max_bounces"], c["diffuse_bounces"], c["glossy_bounces"], c["transmission_bounces"]) == (8, 4, 4, 0)
    c = cycles_settings(dataclasses.replace(s, samples=4, max_bounces=1))
    assert (c["preview_samples"], c["diffuse_bounces"], c["glossy_bounces"]) == (4, 1, 1)


def test_apply_settings_sets_nested_attributes_in_order():
    order = []

    class Target(SimpleNamespace):
        def __setattr__(self, name, value):
            order.append(name)
            super().__setattr__(name, value)

    t = Target()
    object.__setattr__(t, "image_settings", Target())
    order.clear()
    _apply_settings(t, {"b": 1, "image_settings": {"file_format": "PNG"}, "a": 2})
    assert order == ["b", "file_format", "a"]
    assert (t.b, t.a, t.image_settings.file_format) == (1, 2, "PNG")


def test_scale_bar_length_and_burn():
    assert scale_bar_length_mm("auto", 9.0) == framing.auto_scale_bar_mm(9.0) == 2.0
    assert scale_bar_length_mm(1.5, 9.0) == 1.5
    img = np.zeros((64, 64, 3), np.uint8)
    same, info = burn_scale_bar(img, 0.0, 10.0)
    assert same is img and info is None
    drawn, info = burn_scale_bar(img, 2.0, 10.0)
    assert info["length_px"] == 20 and drawn.max() == 255 and img.max() == 0


def test_turntable_result_known_answer():
    job = {"frames": 4, "fps": 12.0, "preset": "preview",
           "params": {"samples": 4, "poster_samples": 16, "resolution": [96, 96], "denoise": 1}}
    fr = {"centre_mm": [0.0, 0.0, 0.0], "radius_mm": 1.0, "ortho_scale_mm": 2.12, "px_per_mm": 96 / 2.12,
          "model_size_mm": 1.5}
    assert turntable_result(job, ("GPU", "OPTIX"), 0.5, 2, {"length_px": 9}, fr) == {
        "device": "GPU", "backend": "OPTIX", "frames": 4, "fps": 12.0, "seconds_per_frame": 0.5, "samples": 4,
        "poster_samples": 16, "resolution": [96, 96], "denoise": True, "preset": "preview", "scale_bar_mm": 2.0,
        "scale_bar": {"length_px": 9}, **fr}


def test_camera_conventions():
    for axis in "xyz":
        for el in (0, 20, -35):
            r, u, b = framing.camera_basis(axis, el)
            np.testing.assert_allclose(np.cross(r, u), b, atol=1e-12)
            np.testing.assert_allclose([r @ r, u @ u, b @ b], 1, atol=1e-12)
    r, u, b = framing.camera_basis("z", 0)
    np.testing.assert_allclose((r, u, b), ([1, 0, 0], [0, 0, 1], [0, -1, 0]), atol=1e-12)
    # +90° about z carries the front point (-y, towards the camera) to image right (+x)
    np.testing.assert_allclose(framing.axis_rotation("z", 90) @ [0, -1, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(framing.frame_angles_deg(4, -1), [0, -90, -180, -270])


def test_auto_scale_bar_and_drawing():
    assert framing.auto_scale_bar_mm(23) == 5
    assert framing.auto_scale_bar_mm(4.75) == 1
    assert framing.auto_scale_bar_mm(100) == 20
    assert framing.auto_scale_bar_mm(2.2) == pytest.approx(0.5)
    img = np.zeros((120, 200, 3), np.uint8)
    out, info = framing.draw_scale_bar(img, 2.0, 17.3)
    assert info["length_px"] == 35
    rows = np.nonzero((out == 255).all(2).sum(1) == 35)[0]
    assert len(rows) >= 2  # bar thickness
    assert (out[: rows.min() - 1] == 255).any(), "label above the bar"
    with pytest.raises(InputError, match="does not fit"):
        framing.draw_scale_bar(img, 50.0, 17.3)


def test_read_ply_binary_ascii_quads(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    (tmp_path / "q.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        + "".join(f"{a} {b} {c}\n" for a, b, c in v)
        + "4 0 1 2 3\n"
    )
    vv, ff = read_mesh(tmp_path / "q.ply")
    np.testing.assert_allclose(vv, v)
    np.testing.assert_array_equal(ff, [[0, 1, 2], [0, 2, 3]])
    body, _ = _fields(16)
    v2, f2 = _mesh(body)
    _write_ply(tmp_path / "b.ply", v2, f2)
    vv, ff = read_mesh(tmp_path / "b.ply")
    np.testing.assert_allclose(vv, v2, rtol=1e-6)
    np.testing.assert_array_equal(ff, f2)
    (tmp_path / "bad.ply").write_bytes(b"solid x\n")
    with pytest.raises(InputError, match="not a PLY"):
        read_mesh(tmp_path / "bad.ply")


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
    res = xray.xray_video(tmp_path / "v.tif", tmp_path / "x.mp4", tmp_path / "x.png", xray.xray_settings(frames=3, mode="mean"),
                          max_size=63)
    info = probe_mp4(tmp_path / "x.mp4")
    assert (info["frames"], info["width"], info["height"]) == (3, 64, 64)
    assert res["size"] == 64 and res["mode"] == "mean"
    poster = read_image(tmp_path / "x.png")
    assert poster.shape == (64, 64, 3)
    frames = _decode(tmp_path / "x.mp4")
    assert len(frames) == 3
    for img in frames:
        g = img[..., 0].astype(int)
        assert g[28:36, 28:36].mean() > 200  # the cube, centred
        assert g[:4, :4].mean() < 10  # outside the volume
    # fossil mode (the default) with the threshold file: the matrix (5) is black, the cube
    # bright; framed on the cube (what passes the threshold), so it fills the frame
    (tmp_path / "t.json").write_text(json.dumps({"threshold": 100, "other": "keys are ignored"}))
    res = xray.xray_video(tmp_path / "v.tif", tmp_path / "f.mp4", tmp_path / "f.png", xray.xray_settings(frames=3), max_size=64,
                          threshold_json=tmp_path / "t.json")
    assert res["mode"] == "fossil" and res["threshold"] == 100 and res["gamma"] == pytest.approx(0.7)  # the documented default (render.xray_gamma)
    frames = _decode(tmp_path / "f.mp4")
    assert len(frames) == 3
    for img in frames:
        g = img[..., 0].astype(int)
        assert g[24:40, 24:40].mean() > 150
        assert (g == 0).mean() > 0.3 and g[:3, :3].max() == 0 and g[-3:, -3:].max() == 0  # the matrix is black
    with pytest.raises(InputError, match="threshold"):
        xray.xray_video(tmp_path / "v.tif", tmp_path / "g.mp4", tmp_path / "g.png", xray.xray_settings(frames=3))
    with pytest.raises(InputError, match="xray_mode"):
        xray.xray_video(tmp_path / "v.tif", tmp_path / "g.mp4", tmp_path / "g.png",
                        xray.xray_settings(frames=3, mode="sum"))
    with pytest.raises(InputError, match="above the threshold"):
        xray.xray_video(tmp_path / "v.tif", tmp_path / "g.mp4", tmp_path / "g.png", xray.xray_settings(frames=3),
                        threshold=251)


def test_xray_mean_vs_max_and_no_flicker():
    z, y, x = np.mgrid[0:32, 0:32, 0:32]
    vol = (np.sqrt((x - 15.5) ** 2 + (y - 15.5) ** 2 + (z - 15.5) ** 2) < 12).astype(np.uint8) * 60
    vol[14:18, 14:18, 20:24] = 255  # small bright inclusion
    mean = list(xray_frames(vol, (20, 20, 20), frames=4, size=64, mode="mean"))
    mx = list(xray_frames(vol, (20, 20, 20), frames=4, size=64, mode="max"))
    # a uniform ball: flat disc in the max projection, bright centre / dark rim in the mean
    row_mean, row_max = mean[0][32, 20:30].astype(int), mx[0][32, 20:30].astype(int)  # left of the inclusion
    assert np.ptp(row_max) <= 3 and row_max.min() > 20
    assert row_mean[-1] - row_mean[0] > 40
    # the max projection shows the inclusion at full brightness at every angle
    assert all(f.max() == 255 for f in mx)
    # contrast fixed for the sequence: the sphere looks the same from every side
    sphere = (np.sqrt((x - 15.5) ** 2 + (y - 15.5) ** 2 + (z - 15.5) ** 2) < 12).astype(np.uint8) * 100
    frames = list(xray_frames(sphere, (20, 20, 20), frames=6, size=64, mode="mean"))
    means = [f.astype(float).mean() for f in frames]
    assert np.ptp(means) < 1.0


def test_xray_honours_anisotropic_spacing_and_scale():
    iso = _box_volume(50, 80.0)
    aniso = _box_volume(10, 400.0)
    shapes = []
    for vol, sp in (iso, aniso):
        proj = XrayProjector(vol, sp, size=96, elevation_deg=0)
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
    img = XrayProjector(vol, (50, 50, 50), size=96, elevation_deg=90).project(0.0, "max")
    m = img > 100
    assert np.ptp(np.nonzero(m.any(1))[0]) > 2.5 * np.ptp(np.nonzero(m.any(0))[0])
    img = XrayProjector(vol, (50, 50, 50), size=96, elevation_deg=0).project(90.0, "max")
    m = img > 100
    assert np.ptp(np.nonzero(m.any(0))[0]) > 4 * np.ptp(np.nonzero(m.any(1))[0])  # y turned to x


def test_xray_non_square_frames_keep_the_turntable_scale():
    """Frames of (w, h) px: mm per pixel is the orthographic scale along the longer side
    over its pixels, as Blender's camera; the box keeps its size in px."""
    vol, sp = _box_volume(50, 80.0)
    sq = XrayProjector(vol, sp, size=96, elevation_deg=0)
    wide = XrayProjector(vol, sp, resolution=(128, 96), elevation_deg=0, centre_mm=sq.centre,
                                radius_mm=sq.radius)
    assert wide.pix_mm == pytest.approx(framing.ortho_scale_mm(sq.radius, (128, 96)) / 128)
    assert wide.pix_mm == pytest.approx(sq.pix_mm)  # the shorter side holds the sphere in both
    img = wide.project(0.0, "max")
    assert img.shape == (96, 128)
    m = img > img.max() / 2
    cols = np.nonzero(m.any(0))[0]
    assert abs(np.ptp(cols) + 1 - 1.5 / wide.pix_mm) <= 2
    assert abs((cols.min() + cols.max()) / 2 - 63.5) <= 1.5  # centred


def test_fossil_ramp_and_lut():
    g = np.arange(256, dtype=np.float32)
    out = fossil_ramp(g, 100, 4)
    assert (out[:101] == 0).all()
    np.testing.assert_allclose(out[104:], g[104:] - 102)  # linear, slope 1, above the ramp
    np.testing.assert_allclose(out[101:104], (g[101:104] - 100) ** 2 / 8)  # soft start
    assert np.all(np.diff(out) >= 0)
    np.testing.assert_allclose(_ramp_lut(np.uint8, 100, 4), out)
    assert _ramp_lut(np.uint16, 1000.5, 40).shape == (65536,)
    assert _ramp_lut(np.float32, 1, 1) is None


def test_fossil_mode_shows_only_what_the_mesh_kept():
    """Matrix speckle above the threshold that the mesh's clean-up removed stays black
    when the mesh's vertices are given; without them it shows."""
    vol = np.full((30, 40, 40), 20, np.uint8)
    vol[10:20, 10:30, 10:14] = 200  # the fossil, an L seen along y
    vol[10:13, 10:30, 10:25] = 200
    speck = np.zeros_like(vol, bool)
    speck[3:5, 33:35, 33:35] = True  # speckle islands: one away from the fossil ...
    speck[16:18, 20:22, 20:22] = True  # ... one in the fossil's box, not touching it
    body = np.where(vol == 200, 1.0, -1.0).astype(np.float32)
    v, _ = _mesh(body, (50, 50, 50))
    vol[speck] = 160
    frame = XrayProjector(vol, (50, 50, 50), size=96)
    kw = {"size": 96, "centre_mm": frame.centre, "radius_mm": frame.radius}
    ang = 160.0  # the islands seen beside the fossil
    sil = XrayProjector(speck.astype(np.float32), (50, 50, 50), **kw).project(ang, "max") > 0.2
    sil &= ~(XrayProjector((vol == 200).astype(np.float32), (50, 50, 50), **kw).project(ang, "max") > 0)
    assert sil.sum() > 10  # where the island projects and the fossil does not
    clean = XrayProjector(vol, (50, 50, 50), mode="fossil", threshold=100, keep_points_mm=v, **kw)
    dirty = XrayProjector(vol, (50, 50, 50), mode="fossil", threshold=100, **kw)
    a, b = clean.project(ang), dirty.project(ang)
    assert a[sil].max() < 0.002 * a.max() and b[sil].max() > 0.05 * b.max()
    # the far island is cropped away with the mesh's box, the near one found and dropped
    assert clean.part_info[0]["components"] == 2 and clean.part_info[0]["kept_components"] == 1
    assert clean.part_info[0]["kept_voxels"] == (vol == 200).sum()
    # the fossil's thickness is its brightness: the line integral of (grey - threshold) in mm
    top = XrayProjector(vol, (50, 50, 50), mode="fossil", threshold=100, keep_points_mm=v, size=96,
                               elevation_deg=90)
    img = top.project(0.0)
    assert img.max() == pytest.approx((200 - 102) * 10 * 0.05, rel=0.03)  # the L's foot: 10 slices of 50 µm
    arm = np.median(img[img > 0.05 * img.max()])  # most of the L seen from above is its arm, 3 slices thick
    assert arm == pytest.approx(0.3 * img.max(), rel=0.03)
    with pytest.raises(InputError, match="mode"):
        clean.project(0.0, "mean")
    with pytest.raises(InputError, match="not of this volume"):
        XrayProjector(vol, (50, 50, 50), mode="fossil", threshold=100, keep_points_mm=v + 50.0)


def _write_placement(path, names, matrices):
    path.write_text(json.dumps({"parts": [{"index": i, "name": n, "matrix_mm": np.asarray(m).tolist()}
                                          for i, (n, m) in enumerate(zip(names, matrices, strict=True))]}))


def test_assembly_xray_places_the_parts(tmp_path):
    """Two halves of one specimen, the second stored turned over (mirrored in z) and
    turned by 90° about z in its own frame, placed back by its matrix: the assembly's
    X-ray equals the X-ray of the specimen whole, framed on the placed meshes."""
    sp = (50.0, 50.0, 50.0)
    s = 0.05
    whole = np.full((24, 32, 40), 10, np.uint8)
    whole[4:12, 6:26, 5:30] = 200  # lower half: a slab
    whole[12:20, 10:20, 8:36] = 230  # upper half: a bar, longer in x
    lower, upper = whole[:12], whole[12:]
    # the upper half as ground from the other side: z flipped, then turned 90° about z
    stored = np.ascontiguousarray(np.rot90(upper[::-1], k=1, axes=(1, 2)))  # (z, x', y') layout
    # stored[k, j, i] = upper[11 - k, i, 39 - j]: part (x, y, z) = (i s, j s, k s) -> whole
    # voxel (x, y, z) = (39 - j, i, 23 - k) in s units
    m = np.eye(4)
    m[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, -1]]
    m[:3, 3] = [39 * s, 0.0, 23 * s]
    assert np.array_equal(stored[2, 5, 7], upper[11 - 2, 7, 39 - 5])
    write_volume_tiff(tmp_path / "a.tif", lower, sp)
    write_volume_tiff(tmp_path / "b.tif", stored, sp)
    write_volume_tiff(tmp_path / "w.tif", whole, sp)
    field = np.where(whole > 100, 1.0, -1.0).astype(np.float32)
    lo_f, up_f = field.copy(), field.copy()
    lo_f[12:] = -1
    up_f[:12] = -1
    va, fa = _mesh(lo_f, sp)
    vb, fb = _mesh(up_f, sp)
    _write_ply(tmp_path / "00_a.ply", va, fa)  # placed meshes, as assemble writes parts/
    _write_ply(tmp_path / "01_b.ply", vb, fb)
    _write_ply(tmp_path / "w.ply", np.concatenate([va, vb]), np.concatenate([fa, fb + len(va)]))
    _write_placement(tmp_path / "placement.json", ["a", "b"], [np.eye(4), m])
    kw = {"threads": 2}
    xs = xray.xray_settings(frames=6, resolution=(96, 96))
    res = xray.xray_assembly_video(tmp_path / "placement.json", [tmp_path / "a.tif", tmp_path / "b.tif"],
                                     [100, 100], [tmp_path / "00_a.ply", tmp_path / "01_b.ply"],
                                     tmp_path / "x.mp4", tmp_path / "x.png", xs, part_names=["a", "b"], **kw)
    ref = xray.xray_video(tmp_path / "w.tif", tmp_path / "r.mp4", tmp_path / "r.png", xs, threshold=100,
                            mesh_ply=tmp_path / "w.ply", **kw)
    assert res["centre_mm"] == pytest.approx(ref["centre_mm"]) and res["radius_mm"] == pytest.approx(ref["radius_mm"])
    assert [p["kept_components"] for p in res["parts"]] == [1, 1]
    got, want = _decode(tmp_path / "x.mp4"), _decode(tmp_path / "r.mp4")
    assert len(got) == len(want) == 6
    for i, (a, b) in enumerate(zip(got, want, strict=True)):
        a, b = a[..., 0].astype(int), b[..., 0].astype(int)
        ma, mb = a > 20, b > 20
        assert (ma & mb).sum() / (ma | mb).sum() > 0.93, i
        assert np.abs(a - b).mean() < 3.0, i
    with pytest.raises(InputError, match="rerun the assemble rule"):
        xray.xray_assembly_video(tmp_path / "placement.json", [tmp_path / "a.tif", tmp_path / "b.tif"],
                                   [100, 100], [tmp_path / "00_a.ply", tmp_path / "01_b.ply"],
                                   tmp_path / "y.mp4", tmp_path / "y.png", xs, part_names=["a", "c"], **kw)


def test_xray_colormap_and_gamma(tmp_path):
    lut = palette.xray_colormap_lut("inferno")
    assert lut.shape == (256, 3) and lut.dtype == np.uint8
    assert lut[0].max() < 20 and lut[255].min() > 150 and lut[255][0] > lut[255][2]  # black to pale yellow
    assert palette.xray_colormap_lut("grey") is None and palette.xray_colormap_lut("gray") is None
    with pytest.raises(InputError, match="not a matplotlib colormap"):
        palette.xray_colormap_lut("rainbowish")
    img = np.array([[0.0, 0.25, 1.0, 2.0]], np.float32)
    np.testing.assert_array_equal(xray_display(img, 0.0, 1.0, 0.5), [[0, 128, 255, 255]])
    np.testing.assert_array_equal(xray_display(img, 0.0, 1.0, 0.5, lut)[0, 2], lut[255])
    vol = np.zeros((16, 16, 16), np.uint8)
    vol[4:12, 4:12, 4:12] = 200
    write_volume_tiff(tmp_path / "v.tif", vol, (50.0, 50.0, 50.0))
    xray.xray_video(tmp_path / "v.tif", tmp_path / "x.mp4", tmp_path / "x.png", xray.xray_settings(frames=2, colormap="inferno"),
                    max_size=48, threshold=100)
    poster = read_image(tmp_path / "x.png").astype(int)
    assert (poster[..., 0] - poster[..., 2]).max() > 60  # false colour
    with pytest.raises(InputError, match="xray_gamma"):
        xray.xray_video(tmp_path / "v.tif", tmp_path / "x.mp4", tmp_path / "x.png", xray.xray_settings(frames=2, gamma=0),
                        threshold=100)


def test_side_by_side_video(tmp_path):
    from grindstack.io import Mp4Writer

    def write(path, w, h, colour, n):
        with Mp4Writer(path, fps=4) as wr:
            for k in range(n):
                f = np.zeros((h, w, 3), np.uint8)
                f[:] = colour
                f[: 4 * (k + 1), :4] = 255  # a marker that grows frame by frame
                wr.write(f)

    write(tmp_path / "l.mp4", 32, 24, (200, 40, 40), 3)
    write(tmp_path / "r.mp4", 40, 24, (40, 40, 200), 3)
    res = video.side_by_side_video(tmp_path / "l.mp4", tmp_path / "r.mp4", tmp_path / "s.mp4", fps=4)
    assert res == {"frames": 3, "width": 72, "height": 24}
    frames = _decode(tmp_path / "s.mp4")
    assert len(frames) == 3 and frames[0].shape == (24, 72, 3)
    for k, f in enumerate(frames):
        f = f.astype(int)
        assert f[20, 16, 0] > f[20, 16, 2] + 100 and f[20, 56, 2] > f[20, 56, 0] + 100  # left | right
        assert f[4 * (k + 1) - 2, 1].min() > 200 and f[4 * (k + 1) - 2, 33].min() > 200  # in step
    write(tmp_path / "r2.mp4", 40, 24, (40, 40, 200), 2)
    with pytest.raises(InputError, match="frame counts"):
        video.side_by_side_video(tmp_path / "l.mp4", tmp_path / "r2.mp4", tmp_path / "t.mp4")
    write(tmp_path / "r3.mp4", 40, 32, (40, 40, 200), 3)
    with pytest.raises(InputError, match="same height"):
        video.side_by_side_video(tmp_path / "l.mp4", tmp_path / "r3.mp4", tmp_path / "t.mp4")
    assert not (tmp_path / "t.mp4").exists()


# ----------------------------------------------------------------------------- X-ray of a simulated run


def _truth_registered(run_dir, crop_box, datum=0):
    """The simulator's true fossil (bool, z, y, x) in the registered, cropped frame."""
    from scipy import ndimage as ndi

    from grindstack.geometry import warp_matrix_for_output
    from grindstack.simulate.truth import load_truth

    truth = load_truth(run_dir)
    x0, y0, x1, y1 = crop_box
    m = warp_matrix_for_output(truth["jitters"][datum], x0, y0)  # registered (x, y) -> ideal
    rc = np.array([[m[1, 1], m[1, 0]], [m[0, 1], m[0, 0]]])
    off = np.array([m[1, 2], m[0, 2]])
    return np.stack([ndi.affine_transform(f.astype(np.float32), rc, off, output_shape=(y1 - y0, x1 - x0), order=1)
                     for f in truth["fossil"]]) > 0.5


@pytest.fixture(scope="module")
def simulated_xray(tmp_path_factory):
    """A small simulated grinding run through the workflow's steps with the shipped settings
    (registration, volume with the retouch masks a careful user paints, automatic
    threshold, mesh), then the fossil X-ray and the mean X-ray of its volume."""
    import yaml

    from grindstack import config as gcfg
    from grindstack import io
    from grindstack.mesh import mesh_specimen
    from grindstack.params import MeshParams, RegisterParams, VolumeParams
    from grindstack.register.specimen import register_specimen
    from grindstack.retouch import find_masks
    from grindstack.simulate import simulate_run
    from grindstack.simulate.truth import truth_retouch_masks
    from grindstack.volume import choose_threshold
    from grindstack.volume.build import build_volume

    repo = __import__("pathlib").Path(__file__).resolve().parents[1]
    cfg = gcfg.validate_config(yaml.safe_load((repo / "config" / "config.yaml").read_text()),
                               repo / "workflow" / "schemas" / "config.schema.yaml")
    d = tmp_path_factory.mktemp("simxray")
    simulate_run(d / "sim", seed=3, n_slices=30, height=220, width=260, pixel_size_um=40.0, slice_spacing_um=40.0,
                 split="none", image_format="png")
    run, reg = d / "sim" / "whole", d / "reg"
    register_specimen(io.discover_slices(run / "photos", order="ascending", allow_gaps=False), reg / "slices", transforms_tsv=reg / "transforms.tsv",
                      crop_json=reg / "crop.json", drift_png=reg / "drift.png", residual_png=reg / "residual.png",
                      threads=2, params=RegisterParams(method="fiducial"))
    paths, names, dropped = io.registered_stack(reg / "slices", reg / "transforms.tsv")
    c = json.loads((reg / "crop.json").read_text())
    box = (c["x0"], c["y0"], c["x1"], c["y1"])
    for name, rgb in truth_retouch_masks(run, box).items():
        io.write_image(reg / "masks" / f"{name}.png", rgb)
    masks = find_masks(reg / "masks", names, io.read_image(paths[0]).shape[:2])
    build_volume(paths, d / "v.tif", d / "v.nrrd", d / "v.json", VolumeParams.from_dict(cfg["volume"]),
                 pixel_size_um=40, slice_spacing_um=40, dropped_positions=dropped, masks=masks)
    choose_threshold(d / "v.tif", d / "threshold.json", d / "h.png", d / "c.png")
    mesh_specimen(d / "v.tif", d / "threshold.json", MeshParams.from_dict(cfg["mesh"]), out_ply=d / "m.ply",
                  out_stl=d / "m.stl", out_obj=d / "m.obj", out_glb=d / "m.glb", stats_json=d / "m.json")
    r = cfg["render"]
    kw = {"mesh_ply": d / "m.ply", "threshold_json": d / "threshold.json", "threads": 2}
    xs = xray.xray_settings(frames=8, resolution=(160, 160), axis=r["axis"], elevation_deg=r["elevation_deg"],
                           direction=r["direction"])
    fossil = xray.xray_video(d / "v.tif", d / "f.mp4", d / "f.png",
                             dataclasses.replace(xs, mode=r["xray_mode"], gamma=r["xray_gamma"]), **kw)
    mean = xray.xray_video(d / "v.tif", d / "m.mp4", d / "m.png", dataclasses.replace(xs, mode="mean"), **kw)
    # the truth's silhouette in every frame, with the same camera
    truth = _truth_registered(run, box)
    vol, spacing = read_volume_tiff(d / "v.tif")
    assert truth.shape == vol.shape
    cam = XrayProjector(truth.astype(np.float32), spacing, mode="max", resolution=(160, 160),
                               centre_mm=fossil["centre_mm"], radius_mm=fossil["radius_mm"])
    angles = framing.frame_angles_deg(8, r["direction"])
    sil = [cam.project(a) > 0.5 for a in angles]
    # the control: today's mean X-ray of the same volume, in the same frames
    mean_frames = list(xray_frames(vol, spacing, frames=8, mode="mean", resolution=(160, 160),
                                          centre_mm=fossil["centre_mm"], radius_mm=fossil["radius_mm"],
                                          axis=r["axis"], elevation_deg=r["elevation_deg"], direction=r["direction"]))
    return {"dir": d, "fossil": fossil, "mean": mean, "mean_frames": mean_frames, "sil": sil,
            "poster_sil": cam.project(r["direction"] * 45.0) > 0.5}


def test_fossil_xray_of_a_simulated_run_shows_the_fossil_not_the_block(simulated_xray):
    """Against the simulator's truth: in every frame the pixels where the true fossil
    projects are brighter than the matrix pixels (where it does not), and the matrix
    pixels stay under 10 % of full scale; on the poster the fossil stands out (among the
    non-background pixels the 98th percentile is at least 3x the median). The old mean
    X-ray of the same volume fails both (the block is a bright slab)."""
    from scipy import ndimage as ndi

    d, sx = simulated_xray["dir"], simulated_xray
    assert sx["fossil"]["mode"] == "fossil" and sx["fossil"]["framed_on"] == "mesh"
    for name, frames in (("fossil", [f[..., 0] for f in _decode(d / "f.mp4")]), ("mean", sx["mean_frames"])):
        assert len(frames) == 8
        ok = []
        for i, (img, sil) in enumerate(zip(frames, sx["sil"], strict=True)):
            g = img.astype(float)
            fossil_px = g[ndi.binary_erosion(sil, iterations=1)]
            matrix_px = g[~ndi.binary_dilation(sil, iterations=2)]
            assert fossil_px.size > 200, i
            ok.append(np.median(fossil_px) > np.percentile(matrix_px, 99.5) and matrix_px.max() <= 25.5
                      and fossil_px.mean() > 10 * max(matrix_px.mean(), 0.1))
        if name == "fossil":
            assert all(ok), f"fossil X-ray: fossil not brighter than the matrix in frames {np.flatnonzero(~np.array(ok))}"
        else:
            assert not any(ok), "the mean X-ray passes too: the test cannot tell them apart"
    poster = read_image(d / "f.png")[..., 0].astype(float)
    nb = poster[poster > 0]
    assert np.percentile(nb, 98) >= 3 * np.median(nb), (np.percentile(nb, 98), np.median(nb))
    outside = ~ndi.binary_dilation(sx["poster_sil"], iterations=2)
    assert poster[outside].max() <= 25.5
    old = read_image(d / "m.png")[..., 0].astype(float)  # today's mean X-ray poster, framed on the block
    assert sx["mean"]["framed_on"] == "volume"
    nb = old[old > 0]
    assert np.percentile(nb, 98) < 3 * np.median(nb)  # fails the bar (the issue measured 1.3 on the demo)


def test_summing_shear_warp_matches_exact_bilinear_shifts():
    """The summing projections add each slice at its shift rounded to a quarter voxel, per
    sub-pixel phase, and shift each phase once: the same as shifting every slice
    bilinearly, to within that rounding."""
    rng = np.random.default_rng(0)
    from scipy import ndimage

    vol = ndimage.gaussian_filter(rng.random((40, 30, 36)).astype(np.float32), 1.5)
    for sigma in ((0.37, -0.81), (0.0, 0.05), (-0.99, 0.5)):
        sigma = np.array(sigma)
        o = -np.minimum(0.0, sigma * 39)
        shape = (30 + int(np.ceil(abs(sigma[0]) * 39)) + 2, 36 + int(np.ceil(abs(sigma[1]) * 39)) + 2)
        exact = np.zeros(shape, np.float64)
        for j in range(40):
            sh = j * sigma + o
            ia, ib = (int(v) for v in np.floor(sh))
            fa, fb = sh - (ia, ib)
            for da, db, w in ((0, 0, (1 - fa) * (1 - fb)), (1, 0, fa * (1 - fb)), (0, 1, (1 - fa) * fb),
                              (1, 1, fa * fb)):
                exact[ia + da : ia + da + 30, ib + db : ib + db + 36] += w * vol[j]
        fast = _sum_sheared(vol, sigma, o, shape)
        assert fast.sum() == pytest.approx(exact.sum(), rel=1e-5)
        assert np.abs(fast - exact).max() < 0.01 * exact.max(), sigma


# ----------------------------------------------------------------------------- X-ray from OME-Zarr


def test_xray_of_the_omezarr_is_byte_identical_to_the_tiffs(simulated_xray, tmp_path):
    """The simulated run's volume as an OME-Zarr (within the voxel budget: level 0 is read)
    gives the same fossil and mean X-ray files, byte for byte, as its TIFF."""
    from zarr_files import write_omezarr

    d = simulated_xray["dir"]
    vol, spacing = read_volume_tiff(d / "v.tif")
    write_omezarr(tmp_path / "v.ome.zarr", vol, spacing, levels=2)
    kw = {"mesh_ply": d / "m.ply", "threshold_json": d / "threshold.json", "threads": 2, "volume_json": d / "v.json"}
    r = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "config.yaml").read_text())["render"]
    xs = xray.xray_settings(frames=8, resolution=(160, 160), axis=r["axis"], elevation_deg=r["elevation_deg"],
                           direction=r["direction"])
    assert xray_level(tmp_path / "v.ome.zarr") == 0
    fossil = xray.xray_video(tmp_path / "v.ome.zarr", tmp_path / "f.mp4", tmp_path / "f.png",
                             dataclasses.replace(xs, mode=r["xray_mode"], gamma=r["xray_gamma"]), **kw)
    xray.xray_video(tmp_path / "v.ome.zarr", tmp_path / "m.mp4", tmp_path / "m.png", dataclasses.replace(xs, mode="mean"), **kw)
    for name in ("f.mp4", "f.png", "m.mp4", "m.png"):
        assert (tmp_path / name).read_bytes() == (d / name).read_bytes(), name
    assert fossil["centre_mm"] == simulated_xray["fossil"]["centre_mm"]
    with pytest.raises(InputError, match="volume_json"):
        read_xray_volume(tmp_path / "v.ome.zarr")


def test_xray_reads_the_finest_level_within_the_budget(tmp_path, monkeypatch):
    """Over the voxel budget the X-ray reads the finest level within it, with that level's
    spacing and NGFF translation: the volume keeps its place and size in mm."""
    from zarr_files import write_omezarr

    vol, spacing = _box_volume(40, 100.0)  # 40 x 20 x 30 voxels
    write_omezarr(tmp_path / "v.ome.zarr", vol, spacing, levels=3, chunks=(8, 8, 8))
    (tmp_path / "v.json").write_text(json.dumps({"z_factor": 2, "xy_factor": 1}))
    n0 = vol.size
    assert [xray_level(tmp_path / "v.ome.zarr", m) for m in (n0, n0 - 1, n0 // 8, n0 // 8 - 1, 1)] == [0, 1, 1, 2, 2]
    v0, s0, o0 = read_xray_volume(tmp_path / "v.ome.zarr", tmp_path / "v.json")
    v1, s1, o1 = read_xray_volume(tmp_path / "v.ome.zarr", tmp_path / "v.json", max_voxels=n0 // 2)
    assert v0.shape == (40, 20, 30) and v1.shape == (20, 10, 15) and isinstance(v1, np.ndarray)
    assert s1 == tuple(2 * s for s in s0)
    # z: the average-down origin (z_factor 2: half a slice of the level-0 spacing, (2-1)/2 * 50 µm) and the
    # level's translation (half a level-0 voxel) on every axis
    assert o0 == pytest.approx((0.0, 0.0, 0.025)) and o1 == pytest.approx((0.05, 0.05, 0.025 + 0.05))
    kw = {"max_size": 48, "volume_json": tmp_path / "v.json"}
    xs = xray.xray_settings(frames=2, mode="mean")
    fine = xray.xray_video(tmp_path / "v.ome.zarr", tmp_path / "a.mp4", tmp_path / "a.png", xs, **kw)
    monkeypatch.setattr("grindstack.xray.videos.XRAY_MAX_VOXELS", n0 // 2)  # where xray_level looks it up
    coarse = xray.xray_video(tmp_path / "v.ome.zarr", tmp_path / "b.mp4", tmp_path / "b.png", xs, **kw)
    assert coarse["grid_zyx"] != fine["grid_zyx"]
    # the same block in mm: the framing (centre, radius) agrees to a fraction of a voxel
    assert np.allclose(coarse["centre_mm"], fine["centre_mm"], atol=1e-9)
    assert coarse["radius_mm"] == pytest.approx(fine["radius_mm"], rel=1e-9)


BUILD_AND_SAVE = r"""
import sys
from pathlib import Path
import bpy
import numpy as np
from grindstack.params import RenderParams
from grindstack.render.blend import _automatic_threads, _save_blend
from grindstack.render.scene import build_scene
from grindstack.render.scene_plan import SceneSettings
from grindstack.render.turntable import checked_preset, turntable_job
out = Path(sys.argv[1])
v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float)
f = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
params = RenderParams(frames=4, resolution=[32, 32], samples=1, shadow_catcher=True)
job = turntable_job([out / "t.ply"], (out / "t.mp4", out / "t.png", out / "t.blend"), params,
                    checked_preset(params), [(0.8, 0.2, 0.1)], 0, int(sys.argv[2]))
build_scene([("t", v, f, (0.8, 0.2, 0.1))], SceneSettings.from_job(job))
bpy.context.scene.frame_set(1)
_save_blend(out / "t.blend")
assert (bpy.context.scene.render.threads_mode, bpy.context.scene.render.threads) == ("FIXED", int(sys.argv[2]))
with _automatic_threads(bpy.context.scene):
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "blender.blend"), copy=True, compress=False)
"""


def test_blend_is_byte_identical_between_runs(tmp_path):
    """Issue #29, 15: the same scene built in two processes (with 1 and 2 render threads)
    saves the same .blend bytes.
    stable_blend changes only the fields Blender fills from the clock (node identifiers, mesh
    face-set seeds) and the screen edges' vertex pairs it orders by memory address (nothing
    is rendered)."""
    import gzip

    env = dict(os.environ, PYTHONPATH=str(REPO / "src"))
    runs = [tmp_path / "run0", tmp_path / "run1"]  # different folders: no path is kept in the file either
    procs = []
    for threads, d in enumerate(runs, start=1):  # the two processes at once, with 1 and 2 render threads
        d.mkdir()
        procs.append(subprocess.Popen([sys.executable, "-c", BUILD_AND_SAVE, str(d), str(threads)], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
    for proc, d in zip(procs, runs, strict=True):
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err[-3000:]
        assert sorted(p.name for p in d.iterdir()) == ["blender.blend", "t.blend"]  # no temporary file left
    ours = [(d / "t.blend").read_bytes() for d in runs]
    assert ours[0] == ours[1]
    for d, saved in zip(runs, ours, strict=True):
        raw = (d / "blender.blend").read_bytes()
        stable = stable_blend(raw)
        assert gzip.decompress(saved) == stable and len(stable) == len(raw)
        blocks = blend_blocks(raw)
        structs = blend_struct_fields(raw, next(b[4] for b in blocks if b[0] == b"DNA1"))
        patched = {structs[b[1]][0] for b in blocks if raw[b[4]:b[4] + b[2]] != stable[b[4]:b[4] + b[2]]}
        assert patched <= {"bNode", "Mesh", "ScrEdge"} and "bNode" in patched  # those fields, nothing else
