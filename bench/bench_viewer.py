"""Benchmark of the viewer page (grindstack.viewer) for a ~300 k-face specimen, in headless
Chromium with software WebGL (SwiftShader), as the budgets of issue #15 ask:

- ready time: from navigation start to the page reporting ready (``performance.now()``
  at ready), and the wall time Selenium waited, median of ``--runs`` fresh loads;
- orbit frame rate at an 800x600 canvas: a full turn of ``--frames`` frames, each frame
  drawn and finished (``gl.finish``) before the next;
- page size against its decimated GLB plus the slice JPEGs (budget: <= 1.3x).

The specimen is the shared CThead CT (113 slices of 256x256, 2 mm x 1 mm x 1 mm), meshed at
the skin (grey 600) and decimated to ``--faces``; its slices are the grinding-plane photos.

    python bench/bench_viewer.py [--faces 300000] [--runs 3] [--frames 60]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image
from selenium import webdriver
from selenium.webdriver.chrome.service import Service

from grindstack import viewer
from grindstack.mesh import isosurface
from grindstack.meshio import MeshPart

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CANVAS = (800, 600)
PANEL_W = 260


def cthead(shared: Path) -> tuple[np.ndarray, list[Path]]:
    paths = sorted((shared / "cthead").glob("CThead_*.png"), key=lambda p: int(p.stem.split("_")[1]))
    return np.stack([np.asarray(Image.open(p)) for p in paths]), paths


def driver() -> webdriver.Chrome:
    o = webdriver.ChromeOptions()
    o.binary_location = "/usr/bin/chromium"
    for a in ("--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
              f"--window-size={CANVAS[0] + PANEL_W},{CANVAS[1]}"):
        o.add_argument(a)
    drv = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=o)
    drv.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                        {"width": CANVAS[0] + PANEL_W, "height": CANVAS[1], "deviceScaleFactor": 1, "mobile": False})
    drv.set_script_timeout(600)
    return drv


def load(drv, page: Path) -> tuple[float, float]:
    t0 = time.perf_counter()
    drv.get(page.resolve().as_uri())
    while drv.execute_script("return document.documentElement.dataset.ready || ''") != "true":
        time.sleep(0.01)
        if time.perf_counter() - t0 > 120:
            raise RuntimeError(drv.execute_script("return window.gsViewer && window.gsViewer.errors"))
    return drv.execute_script("return window.gsViewer.readyMs") / 1000.0, time.perf_counter() - t0


def build(faces: int, out: Path, orbit_faces: int = viewer.DEFAULT_ORBIT_FACES) -> dict:
    vol, paths = cthead(SHARED)
    t0 = time.perf_counter()
    v, f = isosurface(vol, 600.0, (2.0, 1.0, 1.0), True)
    raw_faces = len(f)
    obj = viewer.decimate_for_viewer([MeshPart("skin", v, f, (0.8, 0.72, 0.6, 1.0))], faces)
    jpegs = [viewer.slice_jpeg(np.asarray(Image.open(p))) for p in paths]
    h, w = vol.shape[1:]
    lay = viewer.PhotoLayer("CThead", 2.0, [-0.5, -0.5, w - 0.5, h - 0.5], jpegs, list(range(len(jpegs))),
                            [p.stem for p in paths])
    html = viewer.build_page(obj, [lay], title="CThead", orbit_objects=viewer.orbit_copies(obj, orbit_faces))
    viewer.write_page(html, out)
    s = viewer._summary(obj, [lay], html)
    s.update(raw_faces=raw_faces, build_s=round(time.perf_counter() - t0, 2))
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--faces", type=int, default=300_000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--frames", type=int, default=36)
    a = ap.parse_args()
    page = Path(tempfile.mkdtemp()) / "cthead_viewer.html"
    size = build(a.faces, page)
    drv = driver()
    try:
        loads = [load(drv, page) for _ in range(a.runs)]
        fps = {detail: [drv.execute_async_script("window.gsViewer.orbitFps(arguments[0], arguments[1])"
                                                 ".then(arguments[2])", a.frames, detail) for _ in range(2)]
               for detail in ("orbit", "full")}
        canvas = drv.execute_script("const c = document.querySelector('#gs-view canvas'); return [c.width, c.height]")
        gl = drv.execute_script("const g = document.querySelector('#gs-view canvas').getContext('webgl2');"
                                "const e = g.getExtension('WEBGL_debug_renderer_info');"
                                "return e ? g.getParameter(e.UNMASKED_RENDERER_WEBGL) : g.getParameter(g.RENDERER)")
    finally:
        drv.quit()
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs", "gl": gl,
        "canvas": canvas, **size,
        "ready_s_page": [round(r, 3) for r, _ in loads], "ready_s_wall": [round(w, 3) for _, w in loads],
        "ready_s_median": round(statistics.median(r for r, _ in loads), 3),
        "orbit_fps_while_turning": [round(x, 1) for x in fps["orbit"]],
        "fps_full_detail": [round(x, 1) for x in fps["full"]],
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
