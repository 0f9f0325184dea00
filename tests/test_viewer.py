"""The 3D viewer page (grindstack.viewer): palette, objects.glb, the page builder, and the
page itself in a real browser (headless Chromium with software WebGL, driven by Selenium).

The browser tests need the Debian packages ``chromium`` and ``chromium-driver``; ``make
test`` and ``.ci/run`` install them (``make browser``). When they are missing the browser
tests FAIL (they do not skip): a viewer that was never opened in a browser is untested.
Screenshots are kept in ``test-artefacts/viewer/`` (or ``$GRINDSTACK_ARTEFACTS/viewer``);
the test prints the folder.
"""

from __future__ import annotations

import base64
import csv
import io as io_module
import json
import os
import re
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from selenium import webdriver
from selenium.webdriver import ActionChains
from selenium.webdriver.chrome.service import Service
from workflow_run import smk

from grindstack import pagetext, palette, viewer
from grindstack.io import write_volume_tiff
from grindstack.mesh import isosurface
from grindstack.meshio import MeshPart, export_mesh, read_glb, read_mesh
from grindstack.omezarr import write_ome_zarr

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
ARTEFACTS = Path(os.environ.get("GRINDSTACK_ARTEFACTS", REPO / "test-artefacts")) / "viewer"
CANVAS_W, CANVAS_H = 800, 600
PANEL_W = 260  # the layer panel left of the canvas (page.html)
#: a photo name from issue #29: once it ended the page's data block and swallowed the page
HOSTILE = 'x"><img src=x onerror=alert(1)><!--<script ><svg onload=alert(2) >_0001.png'


# ----------------------------------------------------------------------------- no browser


def test_palette_is_okabe_ito_after_the_stone():
    assert palette.PALETTE[0] == (0.80, 0.72, 0.60)  # the turntable's base colour
    assert palette.PALETTE_HEX[1:4] == ("#E69F00", "#56B4E9", "#009E73")
    assert [palette.linear_to_hex(c).upper() for c in palette.PALETTE[1:]] == list(palette.PALETTE_HEX[1:])
    assert palette.parse_colour("#ffffff") == (1.0, 1.0, 1.0)
    assert palette.parse_colour([0.1, 0.2, 0.3]) == (0.1, 0.2, 0.3)
    with pytest.raises(ValueError):
        palette.parse_colour([0.1, 2.0, 0.3])
    got = palette.object_colours(["whole", "a", "b"], {"b": "#000000"}, first=(0.5, 0.5, 0.5))
    assert got == {"whole": (0.5, 0.5, 0.5), "a": palette.PALETTE[1], "b": (0.0, 0.0, 0.0)}


def test_face_budget_is_proportional_and_keeps_small_meshes():
    assert viewer.face_budget([100, 200], 1000) == [100, 200]
    assert viewer.face_budget([600_000, 200_000], 300_000) == [225_000, 75_000]
    assert viewer.face_budget([1_000_000, 100], 300_000) == [299_970, 100]
    assert viewer.face_budget([5, 7], 0) == [5, 7]


def test_orbit_copies_only_for_heavy_pages():
    v, f = isosurface(np.pad(np.ones((20, 20, 20)), 2), 0.5, (1.0, 1.0, 1.0), True)
    obj = [MeshPart("whole", v, f, (0.8, 0.72, 0.6, 1.0))]
    assert viewer.orbit_copies(obj, len(f)) is None and viewer.orbit_copies(obj, 0) is None
    copies = viewer.orbit_copies(obj, len(f) // 4)
    assert [c.name for c in copies] == ["whole"] and len(copies[0].faces) <= len(f) // 4 + 2
    html = viewer.build_page(obj, [], title="t", orbit_objects=copies)
    meta = json.loads(html.split('id="gs-meta">', 1)[1].split("</script>", 1)[0])
    assert meta["objects"][0]["orbit_faces"] == len(copies[0].faces)


def _box(lo, hi):
    v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])], float)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def test_objects_glb_one_named_coloured_node_per_object_in_mm(tmp_path):
    meshes = {}
    for name, lo in (("whole", (0, 0, 0)), ("head", (1, 1, 1))):
        v, f = _box(lo, (lo[0] + 2.5, lo[1] + 1.5, lo[2] + 0.5))
        export_mesh(v, f, ply=tmp_path / f"{name}.ply")
        meshes[name] = tmp_path / f"{name}.ply"
    info = viewer.write_specimen_objects(meshes, tmp_path / "objects.glb", specimen="sp",
                                         colours={"head": "#0072B2"}, first_colour=(0.8, 0.72, 0.6))
    doc, parts = read_glb(tmp_path / "objects.glb")
    assert [n["name"] for n in doc["nodes"]] == ["whole", "head"]
    assert doc["extras"]["specimen"] == "sp"
    assert [p.name for p in parts] == ["whole", "head"]
    assert parts[0].rgba[:3] == pytest.approx((0.8, 0.72, 0.6))
    assert info[1]["colour_hex"] == "#0072b2"
    for p in parts:  # the PLYs' vertices, unchanged (mm, same frame)
        v, _ = read_mesh(meshes[p.name])
        assert np.allclose(np.sort(p.verts, axis=0), np.sort(v, axis=0))


def _registered(tmp_path, n=5, h=30, w=40, dropped=(2,)):
    d = tmp_path / "registered"
    (d / "slices").mkdir(parents=True)
    rows = []
    for k in range(n):
        name = f"s{k + 1:03d}"
        rows.append({"name": name, "dropped": "1" if k in dropped else "0"})
        if k not in dropped:
            img = np.zeros((h, w, 3), np.uint8)
            img[:, :, 0] = 40 * k
            Image.fromarray(img).save(d / "slices" / f"{name}.png")
    with open(d / "transforms.tsv", "w", newline="") as fh:
        wr = csv.DictWriter(fh, ["name", "dropped"], delimiter="\t")
        wr.writeheader()
        wr.writerows(rows)
    return d


def test_photo_layer_depths_extent_and_dropped_slices(tmp_path):
    d = _registered(tmp_path)
    lay = viewer.photo_layer(d / "slices", d / "transforms.tsv", name="sp", pixel_size_um=40, slice_spacing_um=50)
    assert lay.spacing_mm == pytest.approx(0.05)
    # pixel centres at column * 0.04 mm: the image spans half a pixel beyond them
    assert lay.extent_mm == pytest.approx([-0.02, -0.02, 39.5 * 0.04, 29.5 * 0.04])
    assert len(lay.jpegs) == 4 and lay.image_of_position == [0, 1, 1, 2, 3]
    assert lay.slice_names == ["s001", "s002", "s003", "s004", "s005"]
    red = [np.asarray(Image.open(io_module.BytesIO(j)))[..., 0].mean() for j in lay.jpegs]
    assert red == pytest.approx([0, 40, 120, 160], abs=3)


def test_page_is_self_contained(tmp_path):
    v, f = _box((0, 0, 0), (1, 1, 1))
    d = _registered(tmp_path)
    lay = viewer.photo_layer(d / "slices", d / "transforms.tsv", name="sp", pixel_size_um=40, slice_spacing_um=50)
    lay.slice_names[0] = "@@GLB@@"  # a placeholder in the data is not filled in
    html = viewer.build_page([MeshPart("whole", v, f, (0.8, 0.72, 0.6, 1.0))], [lay], title="a<b")
    assert html.count("@@GLB@@") == 1 and html.count('id="gs-glb">') == 1
    assert "<script src" not in html and "<link" not in html and "@import" not in html
    assert "a&lt;b" in html and html.count("a&lt;b") == 2
    assert 'id="gs-img-0-3"' in html and 'id="gs-img-0-4"' not in html
    meta = json.loads(html.split('id="gs-meta">', 1)[1].split("</script>", 1)[0])
    assert meta["layers"][0]["n_positions"] == 5 and meta["objects"][0]["faces"] == 12


def test_page_text_and_embedded_json_escape_a_hostile_name():
    js = pagetext.script_json({"name": HOSTILE, "and": "a&b"})
    assert js == ('{"name":"x\\"\\u003e\\u003cimg src=x onerror=alert(1)\\u003e\\u003c!--\\u003cscript '
                  '\\u003e\\u003csvg onload=alert(2) \\u003e_0001.png","and":"a\\u0026b"}')
    assert json.loads(js) == {"name": HOSTILE, "and": "a&b"}  # JSON.parse reads the same string back
    assert pagetext.html_text(HOSTILE) == ("x&quot;&gt;&lt;img src=x onerror=alert(1)&gt;&lt;!--&lt;script &gt;"
                                           "&lt;svg onload=alert(2) &gt;_0001.png")
    assert pagetext.script_code("a('</script>')") == "a('<\\/script>')"


# ----------------------------------------------------------------------------- browser


def _driver():
    """Headless Chromium with software WebGL (SwiftShader) at an 800x600 canvas."""
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    if missing:
        pytest.fail(f"browser tests need {', '.join(missing)}: run `make browser` (apt-get install chromium "
                    "chromium-driver, as root) - they fail rather than skip, so the viewer is never left untested")
    o = webdriver.ChromeOptions()
    o.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                f"--window-size={CANVAS_W + PANEL_W},{CANVAS_H}", "--hide-scrollbars", "--force-device-scale-factor=1"):
        o.add_argument(arg)
    o.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=o)
    # the viewport itself (the window size includes the browser's frame)
    drv.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                        {"width": CANVAS_W + PANEL_W, "height": CANVAS_H, "deviceScaleFactor": 1, "mobile": False})
    return drv


@pytest.fixture(scope="module")
def browser():
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    print(f"\nviewer test screenshots: {ARTEFACTS}")
    drv = _driver()
    yield drv
    drv.quit()


def open_page(drv, html: Path, timeout_s: float = 60.0) -> float:
    """Open a page from the file system and wait until it reports ready; its ready time (s)."""
    drv.get(Path(html).resolve().as_uri())
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout_s:
        state = drv.execute_script("return document.documentElement.dataset.ready || ''")
        if state == "true":
            return drv.execute_script("return window.gsViewer.readyMs") / 1000.0
        if state == "error":
            break
        time.sleep(0.05)
    raise AssertionError(f"page not ready: {drv.execute_script('return window.gsViewer && window.gsViewer.errors')}"
                         f" {drv.get_log('browser')}")


def canvas_rgb(drv, name: str) -> np.ndarray:
    """The canvas as an RGB array, kept as ``<name>.png`` among the artefacts."""
    url = drv.execute_script("window.gsViewer.resetView; return document.querySelector('#gs-view canvas')"
                             ".toDataURL('image/png')")
    img = Image.open(io_module.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB")
    img.save(ARTEFACTS / f"{name}.png")
    return np.asarray(img).astype(np.float64)


def settle(drv):
    """Let the page draw what was asked (two animation frames)."""
    drv.execute_async_script("const done = arguments[0]; requestAnimationFrame(() => requestAnimationFrame(done));")


def console_errors(drv) -> list[str]:
    return [e["message"] for e in drv.get_log("browser") if e["level"] == "SEVERE"]


def test_a_page_of_hostile_names_reaches_ready_and_shows_them_as_text(browser, tmp_path):
    """Every text the page carries (title, object name, slice names) holds markup that once
    ended the page's data block: the page still loads, makes no element of it and shows it."""
    v, f = _box((0, 0, 0), (1, 1, 1))
    d = _registered(tmp_path)
    lay = viewer.photo_layer(d / "slices", d / "transforms.tsv", name=HOSTILE, pixel_size_um=40, slice_spacing_um=50)
    lay.slice_names = [f"{HOSTILE} {k}" for k in range(5)]
    html = viewer.build_page([MeshPart(HOSTILE, v, f, (0.8, 0.72, 0.6, 1.0))], [lay], title=HOSTILE)
    viewer.write_page(html, tmp_path / "viewer.html")
    open_page(browser, tmp_path / "viewer.html")
    assert browser.execute_script("return document.title") == f"{HOSTILE} — grindstack viewer (ready)"
    # meta, glb, the 4 kept photos, three.js and the page's script; nothing made from the names
    assert browser.execute_script("return document.querySelectorAll('script').length") == 8
    assert browser.execute_script("return document.querySelectorAll('img, svg').length") == 0
    assert browser.find_element("id", "gs-title").text == HOSTILE
    assert browser.execute_script("return Object.keys(window.gsViewer.objects)") == [HOSTILE]
    shown = browser.execute_async_script("const done = arguments[0]; window.gsViewer.setCut(true, 0.1).then(done)")
    assert shown[0]["slice"] == f"{HOSTILE} 2" and shown[0]["layer"] == HOSTILE
    assert console_errors(browser) == []


# ----------------------------------------------------------------------------- the demo's page


@pytest.fixture
def mini_run(demo_run):
    """The small CI demo (.test) run of the session (conftest.demo_run), only read here."""
    return demo_run / "results"


def test_viewer_target_makes_every_page(mini_run):
    # the `viewer` target is meshes and pages: every job it needs, planned from scratch,
    # and none of them a render
    r = smk(mini_run.parent, "viewer", "-n", "--forceall", "--quiet", "rules")  # the target first: --quiet takes several values
    planned = {m.group(1) for m in re.finditer(r"^(\w+)\s+\d+$", r.stdout + r.stderr, re.M)}
    assert {"mesh", "objects", "viewer_page", "assembly_viewer_page"} <= planned, r.stdout + r.stderr
    assert not planned & {"turntable", "xray", "side_by_side", "assembly_turntable", "assembly_xray"}, planned
    for page in ("mini_part/viewer.html", "mini_counterpart/viewer.html", "assemblies/mini/viewer.html"):
        assert (mini_run / page).stat().st_size > 500_000, page
    doc, _ = read_glb(mini_run / "mini_part" / "mesh" / "objects.glb")
    assert [n["name"] for n in doc["nodes"]] == ["whole", "head"]
    doc, _ = read_glb(mini_run / "assemblies" / "mini" / "merged.glb")
    assert len(doc["nodes"]) == 2


def _differs(a, b) -> float:
    return float(np.mean(np.abs(a - b) > 12))


def test_demo_page_in_the_browser(browser, mini_run):
    html = mini_run / "mini_part" / "viewer.html"
    ready_s = open_page(browser, html)
    assert ready_s < 10
    settle(browser)
    first = canvas_rgb(browser, "mini_part_ready")
    assert first.shape == (CANVAS_H, CANVAS_W, 3)
    background = np.array([13, 13, 15])
    assert np.mean(np.abs(first - background).sum(axis=2) > 30) > 0.02, "the canvas is blank"
    # toggling the object "whole" (a real click on its checkbox) changes the picture
    browser.find_element("id", "gs-vis-whole").click()
    settle(browser)
    hidden = canvas_rgb(browser, "mini_part_whole_hidden")
    assert _differs(first, hidden) > 0.01
    browser.find_element("id", "gs-vis-whole").click()
    settle(browser)
    assert _differs(first, canvas_rgb(browser, "mini_part_whole_shown")) < 0.001
    assert console_errors(browser) == []


def _registered_slice(results: Path, specimen: str, name: str) -> np.ndarray:
    return np.asarray(Image.open(results / specimen / "registered" / "slices" / f"{name}.png").convert("RGB"), float)


def test_grinding_plane_shows_the_slice_photo_in_place(browser, mini_run):
    """At mid-depth, seen down the grinding axis, the canvas shows the registered slice of
    that depth where its pixels are in the mesh's frame (a moved or mirrored photo fails)."""
    open_page(browser, mini_run / "mini_part" / "viewer.html")
    lo, hi = browser.execute_script("return window.gsViewer.depthRange")
    spacing = 0.05  # .test: slice_spacing_um 50
    mid = lo + round((hi - lo) / 2 / spacing) * spacing  # the depth of the middle slice
    browser.execute_script("window.gsViewer.photoView()")
    shown = browser.execute_async_script("const done = arguments[1]; window.gsViewer.setCut(true, arguments[0])"
                                         ".then(done)", mid)
    settle(browser)
    assert shown[0]["position"] == round(mid / spacing)
    shot = canvas_rgb(browser, "mini_part_grinding_plane_mid")
    photo = _registered_slice(mini_run, "mini_part", shown[0]["slice"])
    h, w = photo.shape[:2]
    px = 0.04
    (x0, y0), (x1, y1) = (browser.execute_script(f"return window.gsViewer.project({x}, {y}, {mid})")
                          for x, y in ((-px / 2, -px / 2), ((w - 0.5) * px, (h - 0.5) * px)))
    x0, x1, y0, y1 = x0 - PANEL_W, x1 - PANEL_W, y0, y1
    assert x1 > x0 + 100 and y1 > y0 + 100, "the photo is not seen from above (x right, y down)"
    crop = Image.fromarray(shot.astype(np.uint8)).crop((round(x0), round(y0), round(x1), round(y1)))
    seen = np.asarray(crop.resize((w, h), Image.Resampling.BILINEAR), float).mean(axis=2)
    truth = photo.mean(axis=2)
    r = np.corrcoef(seen.ravel(), truth.ravel())[0, 1]
    shifted = np.corrcoef(seen[:, 10:].ravel(), truth[:, :-10].ravel())[0, 1]
    flipped = np.corrcoef(seen.ravel(), truth[::-1].ravel())[0, 1]
    assert r > 0.85 and r > shifted + 0.05 and r > flipped + 0.2, (r, shifted, flipped)
    # the model beyond the plane is cut away: the canvas above the plane shows the photo only
    assert console_errors(browser) == []


def test_save_picture_at_twice_the_canvas(browser, mini_run):
    open_page(browser, mini_run / "assemblies" / "mini" / "viewer.html")
    url = browser.execute_script("return window.gsViewer.savePng(2)")
    img = Image.open(io_module.BytesIO(base64.b64decode(url.split(",", 1)[1])))
    img.save(ARTEFACTS / "mini_assembly_2x.png")
    assert img.size == (2 * CANVAS_W, 2 * CANVAS_H)
    names = browser.execute_script("return Object.keys(window.gsViewer.objects)")
    assert names == ["mini_part", "mini_counterpart"]
    assert console_errors(browser) == []


# ----------------------------------------------------------------------------- the SPIERS TestCube


def _testcube(shared_data) -> tuple[np.ndarray, list[np.ndarray]]:
    with zipfile.ZipFile(shared_data / "spiers_testcube" / "TestCube_1pxTo1mm.zip") as z:
        names = sorted(n for n in z.namelist() if n.endswith(".png") and "/" not in n)
        images = [np.asarray(Image.open(io_module.BytesIO(z.read(n))).convert("L")) for n in names]
    return np.stack(images), images


def test_measure_the_testcube_edge(browser, shared_data, tmp_path):
    """Two clicks on the SPIERS TestCube (1 px = 1 mm, cube voxels 50-149): a point in the
    middle of its top face and one on a side face 100 mm away read 100 +- 1 mm."""
    vol, images = _testcube(shared_data)
    assert set(np.unique(vol)) == {126, 255}  # the cube is grey 126 on white
    v, f = isosurface(255 - vol, 64.5, (1.0, 1.0, 1.0), True)
    jpegs = [viewer.slice_jpeg(im) for im in images]
    lay = viewer.PhotoLayer("TestCube", 1.0, [-0.5, -0.5, 199.5, 199.5], jpegs, list(range(len(images))),
                            [str(i) for i in range(len(images))])
    cube = [MeshPart("cube", v, f, (0.8, 0.72, 0.6, 1.0))]
    html = viewer.build_page(cube, [lay], title="TestCube", orbit_objects=viewer.orbit_copies(cube, 5000))
    page = tmp_path / "testcube.html"
    viewer.write_page(html, page)
    open_page(browser, page)
    settle(browser)
    canvas_rgb(browser, "testcube_ready")
    lo, hi = float(v[:, 2].min()), float(v[:, 2].max())
    assert (lo, hi) == pytest.approx((49.5, 149.5), abs=1e-6)
    # reset view looks from +x, +y, -z: the faces z = 49.5 (top), y = 149.5 and x = 149.5 show
    a = (100.0, 100.0, 49.5)
    b = (100.0, 149.5, 49.5 + float(np.sqrt(100.0**2 - 49.5**2)))
    canvas = browser.find_element("css selector", "#gs-view canvas")
    rect = browser.execute_script("return arguments[0].getBoundingClientRect().toJSON()", canvas)
    browser.execute_script("window.gsViewer.setMeasuring(true)")
    for p in (a, b):
        x, y = browser.execute_script("return window.gsViewer.project(...arguments)", *p)
        dx, dy = round(x - rect["left"] - rect["width"] / 2), round(y - rect["top"] - rect["height"] / 2)
        ActionChains(browser).move_to_element_with_offset(canvas, dx, dy).click().perform()
    settle(browser)
    canvas_rgb(browser, "testcube_measured")
    got = browser.execute_script("return window.gsViewer.measurements")
    assert len(got) == 1
    assert got[0]["mm"] == pytest.approx(100.0, abs=1.0)
    assert browser.find_element("id", "gs-measure-out").text == f"{got[0]['mm']:.2f} mm"
    # turning draws the lighter copy, and the full detail comes back afterwards
    assert browser.execute_async_script("window.gsViewer.orbitFps(4).then(arguments[0])") > 0
    assert browser.execute_script("const o = window.gsViewer.objects.cube; return [o.mesh.visible, o.proxy.visible]") \
        == [True, False]
    assert console_errors(browser) == []


def test_volume_layer_places_a_ct_volumes_slices_like_its_mesh(tmp_path):
    """A tomographic volume (int16 HU, averaged down 2x in x/y and 3x in z, so its first
    voxel's centre is shifted): one JPEG per slice through the stored window, the extent of
    the voxel edges, and the average-down origin as the layer's translation."""
    vol = np.full((5, 6, 8), -1000, np.int16)
    vol[2, 2:4, 3:6] = 400
    tif = tmp_path / "whole.tif"
    write_volume_tiff(tif, vol, (1500.0, 500.0, 250.0), window=(-1000.0, 1000.0), values="HU")
    (tmp_path / "whole.json").write_text(json.dumps({"xy_factor": 2, "z_factor": 3}))
    lay = viewer.volume_layer(tif, name="ct")
    assert len(lay.jpegs) == 5 and lay.image_of_position == [0, 1, 2, 3, 4]
    assert lay.spacing_mm == pytest.approx(1.5)
    np.testing.assert_allclose(lay.extent_mm, [-0.125, -0.25, 7.5 * 0.25, 5.5 * 0.5])
    # origin = (f - 1) / 2 of the original voxels: x 0.5 * 0.125 mm, y 0.5 * 0.25 mm, z 1 * 0.5 mm
    np.testing.assert_allclose(np.asarray(lay.matrix_mm)[:3, 3], [0.0625, 0.125, 0.5])
    bright = np.asarray(Image.open(io_module.BytesIO(lay.jpegs[2])).convert("L"), float)
    dark = np.asarray(Image.open(io_module.BytesIO(lay.jpegs[0])).convert("L"), float)
    assert dark.max() < 20 and bright.max() > 150  # -1000 HU black, 400 HU at 70 % of the window
    assert "volume" in lay.frame
    # the workflow's OME-Zarr (read a z chunk at a time) gives the same layer
    zpath = tmp_path / "whole.ome.zarr"
    write_ome_zarr(zpath, vol, (1500.0, 500.0, 250.0), window=(-1000.0, 1000.0), values="HU")
    z = viewer.volume_layer(zpath, name="ct", volume_json=tmp_path / "whole.json")
    assert z == lay
    # without a stored window: the volume's full range, the same from either file
    write_volume_tiff(tif, vol, (1500.0, 500.0, 250.0))
    write_ome_zarr(tmp_path / "nowin.ome.zarr", vol, (1500.0, 500.0, 250.0))
    assert viewer.volume_layer(tmp_path / "nowin.ome.zarr", name="ct", volume_json=tmp_path / "whole.json") \
        == viewer.volume_layer(tif, name="ct")
