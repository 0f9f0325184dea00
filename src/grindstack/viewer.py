"""A self-contained 3D viewer page (``viewer.html``) of a specimen or an assembly.

One HTML file holds everything: three.js (vendored, ``grindstack/vendor/three-bundle.js``,
built from pinned npm packages by ``make viewer-bundle``), the page's own script
(``grindstack/viewer_page/app.js``), the objects decimated for the viewer as one glTF
binary (deflate-compressed, base64) and the registered slice photos as downsampled JPEGs
(base64, one ``<script type="text/plain">`` each, decoded only when the grinding plane
reaches them). It loads nothing from the network, so it opens from the file system, from
the ``snakemake --report`` page, and can be e-mailed.

Frames. Object vertices are mm in the specimen's registered frame (:mod:`grindstack.mesh`):
``(x, y, z) = (column * pixel size, row * pixel size, stack position * slice spacing)`` of
the registered slices. The photo of stack position ``k`` is therefore the plane
``z = k * spacing``, its pixel ``(column, row)`` centred at ``(column, row) * pixel size``,
so the image spans ``x`` from ``-pixel/2`` to ``(width - 1/2) * pixel`` (likewise ``y``).
An assembly's parts are placed in the reference part's frame by the 4x4 ``matrix_mm`` of
``placement.json``; each part's photos are placed by the same matrix.
"""

from __future__ import annotations

import base64
import io as io_module
import json
import re
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from grindstack.imaging import block_origin_mm
from grindstack.io import (
    InputError,
    atomic_path,
    read_image,
    read_volume_display,
    read_volume_tiff,
    registered_stack,
)
from grindstack.mesh import decimate_mesh
from grindstack.meshio import MeshPart, export_glb, read_glb, read_mesh, write_objects_glb
from grindstack.omezarr import level_spacing_um, open_level, volume_display, z_blocks
from grindstack.pagetext import html_text, script_code, script_json
from grindstack.palette import linear_to_hex, object_colours
from grindstack.params import ViewerParams
from grindstack.video import window_frame

__all__ = ["assembly_viewer", "photo_layer", "specimen_viewer", "volume_layer", "write_specimen_objects"]

PACKAGE = Path(__file__).resolve().parent
BUNDLE = PACKAGE / "vendor" / "three-bundle.js"
BUNDLE_VERSION = "three 0.187.0 (OrbitControls, GLTFLoader), esbuild 0.28.2"
APP_JS = PACKAGE / "viewer_page" / "app.js"
PAGE_HTML = PACKAGE / "viewer_page" / "page.html"
DEFAULT_MAX_FACES = ViewerParams().max_faces  # the viewer section's defaults (the schema's)
DEFAULT_ORBIT_FACES = ViewerParams().orbit_faces
ORBIT_SUFFIX = "@orbit"  # node name suffix of an object's lighter copy drawn while the view turns
DEFAULT_SLICE_MAX_PX = ViewerParams().slice_max_px
DEFAULT_JPEG_QUALITY = ViewerParams().jpeg_quality
_PLACEHOLDER = re.compile(r"@@(TITLE|META|GLB|IMAGES|BUNDLE|APP)@@")


@dataclass
class PhotoLayer:
    """The registered slice photos of one grinding run, placed in the page's frame.

    ``jpegs`` are the downsampled photos of the kept slices; ``image_of_position`` gives,
    for each stack position (0-based), the index into ``jpegs`` of its photo (a dropped
    slice shows its nearest kept neighbour). ``extent_mm`` is ``[x0, y0, x1, y1]`` of the
    full-resolution image in the run's own frame; ``matrix_mm`` (4x4, row-major) places
    that frame in the page's frame."""

    name: str
    spacing_mm: float
    extent_mm: list[float]
    jpegs: list[bytes]
    image_of_position: list[int]
    slice_names: list[str]
    matrix_mm: list[list[float]] = field(default_factory=lambda: np.eye(4).tolist())
    #: what the page's axes mean, in words
    frame: str = "x = column, y = row of the registered slices, z = grinding depth (stack position x spacing)"


# ----------------------------------------------------------------------------- objects


def specimen_objects(meshes: dict[str, Path], colours: dict | None = None, first_colour=None) -> list[MeshPart]:
    """The objects of a specimen (``whole`` and each dissection) with their colours.

    Parameters
    ----------
    meshes : dict of str to Path
        ``{object name: mesh file}`` in order (``whole`` first); vertices in mm.
    colours : dict, optional
        ``{name: colour}`` from the config (``#RRGGBB`` or linear ``[r, g, b]``); the others
        take the palette's colour of their position (:func:`grindstack.palette.object_colours`).
    first_colour : sequence of 3 floats, optional
        Linear colour of the first object when it has none configured (the render's
        ``base_colour``).
    """
    rgb = object_colours(list(meshes), colours, first_colour)
    out = []
    for name, path in meshes.items():
        v, f = read_mesh(Path(path))
        out.append(MeshPart(name, v, f, (*rgb[name], 1.0)))
    return out


def write_specimen_objects(meshes: dict[str, Path], out_glb: Path, *, specimen: str, colours: dict | None = None,
                           first_colour=None) -> list[dict]:
    """Write ``objects.glb``: one named, coloured node per reconstruction, mm, the PLYs' frame.

    Parameters
    ----------
    meshes : dict of str to Path
        ``{object name: PLY}`` in order.
    out_glb : Path
        Output ``.glb`` (written atomically).
    specimen : str
        Recorded in the glTF's ``extras``.
    colours, first_colour
        As in :func:`specimen_objects`.

    Returns
    -------
    list of dict
        ``{"name", "colour" (linear RGB), "colour_hex" (sRGB), "faces"}`` per object.
    """
    objects = specimen_objects(meshes, colours, first_colour)
    write_objects_glb(objects, Path(out_glb), extras={"specimen": specimen, "objects": [o.name for o in objects]})
    return [{"name": o.name, "colour": list(o.rgba[:3]), "colour_hex": linear_to_hex(o.rgba[:3]),
             "faces": int(len(o.faces))} for o in objects]


def face_budget(face_counts: list[int], max_faces: int) -> list[int]:
    """Faces each object keeps in the viewer: all of them when the total fits in
    ``max_faces``, else a share proportional to its size (at least 200 each).

    Parameters
    ----------
    face_counts : list of int
        Faces of every object.
    max_faces : int
        Total faces allowed in the page (``viewer.max_faces``); 0 = no limit.
    """
    total = int(sum(face_counts))
    if max_faces <= 0 or total <= max_faces:
        return [int(n) for n in face_counts]
    return [int(min(n, max(200, round(n * max_faces / total)))) for n in face_counts]


def decimate_for_viewer(objects: list[MeshPart], max_faces: int, log=None) -> list[MeshPart]:
    """The objects decimated (fast quadric collapse) to at most ``max_faces`` in total.

    Parameters
    ----------
    objects : list of MeshPart
        Vertices in mm.
    max_faces : int
        Total face budget (:func:`face_budget`).
    log : logging.Logger, optional
        Gets one line per decimated object.
    """
    targets = face_budget([len(o.faces) for o in objects], max_faces)
    out = []
    for o, target in zip(objects, targets, strict=True):
        if target >= len(o.faces):
            out.append(o)
            continue
        v, f, _ = decimate_mesh(o.verts, o.faces, target_faces=target, measure=False, method="fast")
        if log:
            log.info("viewer: %s decimated from %d to %d faces", o.name, len(o.faces), len(f))
        out.append(MeshPart(o.name, v, f, o.rgba))
    return out


def orbit_copies(objects: list[MeshPart], orbit_faces: int, log=None) -> list[MeshPart] | None:
    """Lighter copies of the objects for drawing while the view turns, or None when the
    objects have no more than ``orbit_faces`` faces together (0 = never).

    Parameters
    ----------
    objects : list of MeshPart
        The objects as shown at rest (mm).
    orbit_faces : int
        Total faces of the copies (``viewer.orbit_faces``).
    log : logging.Logger, optional
        Gets one line per decimated object.
    """
    if orbit_faces <= 0 or sum(len(o.faces) for o in objects) <= orbit_faces:
        return None
    return decimate_for_viewer(objects, orbit_faces, log)


def glb_bytes(objects: list[MeshPart]) -> bytes:
    """The objects as one glTF binary, as :func:`grindstack.meshio.export_glb` writes it.

    Parameters
    ----------
    objects : list of MeshPart
        Vertices in mm.
    """
    with tempfile.TemporaryDirectory() as td:
        path = Path(td) / "objects.glb"
        export_glb(objects, path)
        return path.read_bytes()


# ----------------------------------------------------------------------------- photos


def _to_rgb8(image: np.ndarray) -> np.ndarray:
    """An 8-bit RGB view of a registered slice (grey or colour, 8 or 16 bit)."""
    a = np.asarray(image)
    if a.dtype == np.uint16:
        a = (a >> 8).astype(np.uint8)
    elif a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    return np.ascontiguousarray(a[:, :, :3])


def slice_jpeg(image: np.ndarray, max_px: int = DEFAULT_SLICE_MAX_PX, quality: int = DEFAULT_JPEG_QUALITY) -> bytes:
    """A registered slice as a JPEG of at most ``max_px`` pixels on its longer side.

    Parameters
    ----------
    image : ndarray (h, w) or (h, w, c)
        The registered slice (uint8 or uint16).
    max_px : int
        Longest side of the JPEG in px (0 = full size).
    quality : int
        JPEG quality, 1..95.
    """
    im = Image.fromarray(_to_rgb8(image), "RGB")
    w, h = im.size
    if max_px and max(w, h) > max_px:
        s = max_px / max(w, h)
        im = im.resize((max(1, round(w * s)), max(1, round(h * s))), Image.Resampling.LANCZOS)
    buf = io_module.BytesIO()
    im.save(buf, "JPEG", quality=int(quality), optimize=True)
    return buf.getvalue()


def _nearest_kept(n_positions: int, dropped: list[int]) -> list[int]:
    """For every stack position, the index (among kept slices) of its nearest kept one."""
    kept = [p for p in range(n_positions) if p not in set(dropped)]
    if not kept:
        raise InputError("no registered slice is kept; nothing to show on the grinding plane")
    kept_arr = np.asarray(kept)
    return [int(np.argmin(np.abs(kept_arr - p))) for p in range(n_positions)]


def photo_layer(slices_dir: Path, transforms_tsv: Path, *, name: str, pixel_size_um: float, slice_spacing_um: float,
                matrix_mm=None, max_px: int = DEFAULT_SLICE_MAX_PX, quality: int = DEFAULT_JPEG_QUALITY) -> PhotoLayer:
    """The registered slices of a run as a :class:`PhotoLayer` (JPEGs, depths, extent).

    Parameters
    ----------
    slices_dir, transforms_tsv : Path
        Registration's outputs (``registered/slices``, ``registered/transforms.tsv``).
    name : str
        The run's name (specimen).
    pixel_size_um, slice_spacing_um : float
        The specimen's pixel size and slice spacing in µm.
    matrix_mm : array_like (4, 4), optional
        Places the run's frame in the page's (an assembly part's ``matrix_mm``).
    max_px, quality : int
        JPEG size and quality (:func:`slice_jpeg`).
    """
    paths, names, dropped = registered_stack(Path(slices_dir), Path(transforms_tsv))
    jpegs, shape = [], None
    for p in paths:
        img = read_image(p)
        shape = img.shape[:2]
        jpegs.append(slice_jpeg(img, max_px, quality))
    px = float(pixel_size_um) / 1000.0
    h, w = shape
    return PhotoLayer(
        name=name,
        spacing_mm=float(slice_spacing_um) / 1000.0,
        extent_mm=[-px / 2, -px / 2, (w - 0.5) * px, (h - 0.5) * px],
        jpegs=jpegs,
        image_of_position=_nearest_kept(len(names), dropped),
        slice_names=list(names),
        matrix_mm=np.asarray(np.eye(4) if matrix_mm is None else matrix_mm, float).tolist(),
    )


# ----------------------------------------------------------------------------- page


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def page_meta(objects: list[MeshPart], layers: list[PhotoLayer], *, title: str, kind: str,
              orbit: dict[str, int] | None = None) -> dict:
    """The page's description of its content (read by ``app.js``).

    Parameters
    ----------
    objects : list of MeshPart
        The objects as embedded (mm, colours linear RGBA).
    layers : list of PhotoLayer
        The photo layers.
    title : str
        Shown on the page (specimen or assembly name).
    kind : str
        ``specimen`` or ``assembly``.
    orbit : dict of str to int, optional
        Faces of each object's lighter copy drawn while the view turns (none: no copies).
    """
    orbit = orbit or {}
    allv = np.concatenate([o.verts for o in objects])
    return {
        "title": title,
        "kind": kind,
        "units": "mm",
        "frame": layers[0].frame if layers else PhotoLayer.frame,
        "bbox_mm": [allv.min(axis=0).tolist(), allv.max(axis=0).tolist()],
        "objects": [{"name": o.name, "colour": linear_to_hex(o.rgba[:3]), "faces": int(len(o.faces)),
                     "vertices": int(len(o.verts)), "orbit_faces": orbit.get(o.name, 0)} for o in objects],
        "layers": [{"name": lay.name, "spacing_mm": lay.spacing_mm, "extent_mm": lay.extent_mm,
                    "matrix_mm": lay.matrix_mm, "n_positions": len(lay.image_of_position),
                    "image_of_position": lay.image_of_position, "slice_names": lay.slice_names}
                   for lay in layers],
        "three": BUNDLE_VERSION,
    }


def build_page(objects: list[MeshPart], layers: list[PhotoLayer], *, title: str, kind: str = "specimen",
               orbit_objects: list[MeshPart] | None = None) -> str:
    """The viewer page as one HTML string (nothing loaded from the network).

    Parameters
    ----------
    objects : list of MeshPart
        The objects to show (already decimated), vertices mm.
    layers : list of PhotoLayer
        Slice photos for the grinding plane (may be empty).
    title : str
        Page title (specimen or assembly name).
    kind : str
        ``specimen`` or ``assembly``.
    orbit_objects : list of MeshPart, optional
        Lighter copies of the objects (same names), drawn while the view turns.
    """
    copies = [MeshPart(o.name + ORBIT_SUFFIX, o.verts, o.faces, o.rgba) for o in orbit_objects or []]
    glb = zlib.compress(glb_bytes(objects + copies), 9)
    images = []
    for li, lay in enumerate(layers):
        for k, jpeg in enumerate(lay.jpegs):
            images.append(f'<script type="text/plain" id="gs-img-{li}-{k}">{_b64(jpeg)}</script>')
    orbit = {o.name: int(len(o.faces)) for o in orbit_objects or []}
    meta = script_json(page_meta(objects, layers, title=title, kind=kind, orbit=orbit))
    parts = {
        "@@TITLE@@": html_text(title),
        "@@META@@": meta,
        "@@GLB@@": _b64(glb),
        "@@IMAGES@@": "\n".join(images),
        "@@BUNDLE@@": script_code(BUNDLE.read_text(encoding="utf-8")),
        "@@APP@@": script_code(APP_JS.read_text(encoding="utf-8")),
    }
    # one pass over the template: what is put in is never searched for placeholders again
    return _PLACEHOLDER.sub(lambda m: parts[m.group(0)], PAGE_HTML.read_text(encoding="utf-8"))


def write_page(html: str, out_html: Path) -> None:
    """Write the page atomically (UTF-8).

    Parameters
    ----------
    html : str
        The page (:func:`build_page`).
    out_html : Path
        Where to write it.
    """
    with atomic_path(Path(out_html)) as tmp:
        tmp.write_text(html, encoding="utf-8")


# ----------------------------------------------------------------------------- entry points


def volume_layer(volume: Path, *, name: str, volume_json: Path | None = None, max_px: int = DEFAULT_SLICE_MAX_PX,
                 quality: int = DEFAULT_JPEG_QUALITY) -> PhotoLayer:
    """The slices of a tomographic volume as a :class:`PhotoLayer`, through its display window,
    placed where the mesh of that volume lies (voxel centres at ``index x spacing`` plus the
    average-down origin, :func:`grindstack.imaging.block_origin_mm`).

    An OME-Zarr (level 0) is read a z chunk at a time, so a volume larger than memory makes
    its page with a few slices in memory; a TIFF is read whole.

    Parameters
    ----------
    volume : Path
        The volume: ``<recon>.ome.zarr`` (the workflow's) or a volume TIFF, spacing in µm.
    name : str
        The specimen's name.
    volume_json : Path, optional
        Its JSON sidecar (average-down factors); default: beside a TIFF, none for a Zarr.
    max_px, quality : int
        JPEG size and quality (:func:`slice_jpeg`).
    """
    volume = Path(volume)
    if volume.suffix == ".zarr":
        vol = open_level(volume, 0)
        (sz, sy, sx), (window, _) = level_spacing_um(volume)[0], volume_display(volume)
    else:
        vol, (sz, sy, sx) = read_volume_tiff(volume)
        window, _ = read_volume_display(volume)
        volume_json = volume.with_suffix(".json") if volume_json is None else volume_json
    if window is None:  # a volume without a stored window: its full range
        lo_hi = [(float(b.min()), float(b.max())) for b in z_blocks(vol)]
        window = (min(v[0] for v in lo_hi), max(v[1] for v in lo_hi))
    origin = block_origin_mm(Path(volume_json), (sz, sy, sx)) if volume_json is not None else (0.0, 0.0, 0.0)
    matrix = np.eye(4)
    matrix[:3, 3] = origin
    n, h, w = (int(v) for v in vol.shape)
    px, py = sx / 1000.0, sy / 1000.0
    return PhotoLayer(
        name=name,
        spacing_mm=sz / 1000.0,
        extent_mm=[-px / 2, -py / 2, (w - 0.5) * px, (h - 0.5) * py],
        jpegs=[slice_jpeg(window_frame(sl, window), max_px, quality) for block in z_blocks(vol) for sl in block],
        image_of_position=list(range(n)),
        slice_names=[f"slice {k}" for k in range(n)],
        matrix_mm=matrix.tolist(),
        frame="x = column, y = row of the volume's slices, z = slice position x spacing (the file's axes)",
    )


def specimen_viewer(objects_glb: Path, layer: PhotoLayer, out_html: Path, *, specimen: str,
                    max_faces: int = DEFAULT_MAX_FACES, orbit_faces: int = DEFAULT_ORBIT_FACES, log=None) -> dict:
    """Write a specimen's ``viewer.html`` from its ``objects.glb`` and its slices.

    Parameters
    ----------
    objects_glb : Path
        The specimen's objects (:func:`write_specimen_objects`), mm.
    layer : PhotoLayer
        The slices on the grinding plane: the registered photos (:func:`photo_layer`) or a
        tomographic volume's slices (:func:`volume_layer`).
    out_html : Path
        The page to write.
    specimen : str
        Its name (page title).
    max_faces : int
        Faces of all objects together in the page (``viewer.max_faces``).
    orbit_faces : int
        Faces of the lighter copies drawn while the view turns (``viewer.orbit_faces``).
    log : logging.Logger, optional
        Progress lines.
    """
    _, parts = read_glb(Path(objects_glb))
    objects = decimate_for_viewer(parts, max_faces, log)
    html = build_page(objects, [layer], title=specimen, kind="specimen",
                      orbit_objects=orbit_copies(objects, orbit_faces, log))
    write_page(html, out_html)
    return _summary(objects, [layer], html)


def _summary(objects: list[MeshPart], layers: list[PhotoLayer], html: str) -> dict:
    glb = len(glb_bytes(objects))
    jpegs = sum(len(j) for lay in layers for j in lay.jpegs)
    size = len(html.encode("utf-8"))
    return {"objects": [o.name for o in objects], "faces": int(sum(len(o.faces) for o in objects)),
            "glb_bytes": glb, "jpeg_bytes": jpegs, "html_bytes": size,
            "html_vs_glb_plus_jpegs": round(size / (glb + jpegs), 3),
            "slices": [len(lay.image_of_position) for lay in layers]}


def assembly_viewer(merged_glb: Path, placement_json: Path, runs: list[dict], out_html: Path, *, assembly: str,
                    max_faces: int = DEFAULT_MAX_FACES, orbit_faces: int = DEFAULT_ORBIT_FACES,
                    slice_max_px: int = DEFAULT_SLICE_MAX_PX,
                    jpeg_quality: int = DEFAULT_JPEG_QUALITY, log=None) -> dict:
    """Write an assembly's ``viewer.html``: one object per part (as placed in
    ``merged.glb``) and every part's slice photos placed by its ``matrix_mm``.

    Parameters
    ----------
    merged_glb : Path
        The assembly's ``merged.glb`` (one node per part, in the reference part's frame).
    placement_json : Path
        The assembly's placement (each part's ``matrix_mm``).
    runs : list of dict
        Per part, in the order of ``placement.json``: ``slices_dir``, ``transforms_tsv``,
        ``pixel_size_um``, ``slice_spacing_um``.
    out_html : Path
        The page to write.
    assembly : str
        Its name (page title).
    max_faces, orbit_faces, slice_max_px, jpeg_quality, log
        As in :func:`specimen_viewer`.
    """
    _, parts = read_glb(Path(merged_glb))
    objects = decimate_for_viewer(parts, max_faces, log)
    placement = json.loads(Path(placement_json).read_text(encoding="utf-8"))
    layers = []
    for part, run in zip(placement["parts"], runs, strict=True):
        layers.append(photo_layer(run["slices_dir"], run["transforms_tsv"], name=part["name"],
                                  pixel_size_um=run["pixel_size_um"], slice_spacing_um=run["slice_spacing_um"],
                                  matrix_mm=part["matrix_mm"], max_px=slice_max_px, quality=jpeg_quality))
    html = build_page(objects, layers, title=assembly, kind="assembly",
                      orbit_objects=orbit_copies(objects, orbit_faces, log))
    write_page(html, out_html)
    return _summary(objects, layers, html)
