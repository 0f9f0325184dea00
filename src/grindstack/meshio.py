"""Mesh files: PLY, STL, OBJ and glTF binary (``.glb``) read and written in one place.

Every mesh grindstack writes is in millimetres in the registered frame of its specimen:
vertex ``(x, y, z)`` mm = ``(column * pixel size, row * pixel size, stack position * slice
spacing)`` of the registered slices (see :mod:`grindstack.mesh`).

- :func:`export_mesh` writes binary PLY (optionally with vertex colours), binary STL and OBJ
  (through pymeshlab) and ``.glb`` (:func:`export_glb`); every file atomically;
- :func:`export_glb` writes one glTF node + mesh + material per :class:`MeshPart`;
  :func:`write_objects_glb` is the same for the named, coloured objects of a specimen
  (``results/<specimen>/mesh/objects.glb``);
- :func:`read_mesh` reads any of them (PLY with the numpy reader :func:`read_ply`, which
  also runs inside Blender's process; ``.glb`` with :func:`read_glb`; STL/OBJ with
  pymeshlab).

glTF's unit is the metre and its up axis is +Y. The ``.glb`` vertex data are in mm in the
grindstack axes (accessor min/max therefore read in mm); every node carries
``scale = 0.001`` (mm -> m) and a rotation of -90 degrees about x (grindstack's +z, the
grinding direction, becomes glTF's +Y), so glTF viewers and Blender's importer show the
specimen upright and at its true size in metres.

pymeshlab is imported on first use (:func:`_pymeshlab`), not with this module: pymeshlab
and Blender's ``bpy`` bundle different Embree builds, and in the renderer's process ``bpy``
must be loaded first; the renderer imports this module for :func:`read_ply`.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from grindstack.io import InputError, atomic_path

__all__ = ["MeshPart", "export_glb", "export_mesh", "pymeshlab_meshset", "read_glb", "read_mesh",
           "read_ply", "vertex_normals", "write_objects_glb"]


def _pymeshlab():
    """The pymeshlab module, imported on first use (see the module docstring)."""
    # Lazy on purpose: pymeshlab and Blender's bpy bundle different Embree builds, and in the
    # renderer's process (which imports this module for read_ply) bpy must load first.
    import pymeshlab

    return pymeshlab


@dataclass
class MeshPart:
    """One named mesh of an assembly: vertices ``(N, 3)`` in mm, faces ``(M, 3)``, an
    optional RGBA colour (floats 0..1, the part's material) and optional per-vertex
    colours ``(N, 3|4)`` (uint8, or floats 0..1)."""

    name: str
    verts: np.ndarray
    faces: np.ndarray
    rgba: tuple[float, float, float, float] | None = None
    vertex_colours: np.ndarray | None = field(default=None, repr=False)


def pymeshlab_meshset(verts: np.ndarray, faces: np.ndarray, vertex_colours=None):
    """A pymeshlab ``MeshSet`` holding one mesh (vertices mm, faces, optional per-vertex
    colours, see :func:`colours_float`).

    Parameters
    ----------
    verts : ndarray (N, 3)
        Vertices in mm.
    faces : ndarray (M, 3)
        Triangles (vertex indices).
    vertex_colours : ndarray (N, 3|4), optional
        uint8 or floats 0..1.
    """
    pymeshlab = _pymeshlab()

    kwargs = {}
    if vertex_colours is not None:
        kwargs["v_color_matrix"] = colours_float(vertex_colours, len(verts))
    ms = pymeshlab.MeshSet()
    ms.add_mesh(
        pymeshlab.Mesh(
            vertex_matrix=np.asarray(verts, np.float64),
            face_matrix=np.asarray(faces, np.int32),
            **kwargs,
        )
    )
    return ms


def colours_float(colours, n: int) -> np.ndarray:
    """Per-vertex colours as ``(n, 4)`` float64 RGBA in 0..1 (uint8 or float input, RGB or
    RGBA, or one colour for all).

    Parameters
    ----------
    colours : array_like (n, 3|4) or (3|4,)
        uint8 (0..255) or floats (0..1).
    n : int
        Number of vertices.
    """
    c = np.asarray(colours)
    if c.ndim == 1:
        c = np.broadcast_to(c, (n, c.shape[0]))
    c = c.astype(np.float64) / 255.0 if np.issubdtype(c.dtype, np.integer) else c.astype(np.float64)
    if c.shape[1] == 3:
        c = np.concatenate([c, np.ones((len(c), 1))], axis=1)
    if c.shape != (n, 4):
        raise ValueError(f"vertex colours must be (N, 3|4) for N={n} vertices, got {np.shape(colours)}")
    return np.ascontiguousarray(np.clip(c, 0.0, 1.0))


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (float32).

    Parameters
    ----------
    verts : ndarray (N, 3)
        Vertices (mm).
    faces : ndarray (M, 3)
        Triangles (int64 vertex indices).
    """
    v = np.asarray(verts, np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    cross = np.cross(b - a, c - a)
    n = np.zeros((len(verts), 3))
    for k in range(3):
        np.add.at(n, faces[:, k], cross)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    norm[norm == 0] = 1.0
    return (n / norm).astype(np.float32)


_GLTF_ROTATION = [-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]  # -90° about x: +z (grinding) -> +Y up


def export_glb(parts: list[MeshPart], path: Path, *, extras: dict | None = None) -> None:
    """Write a glTF 2.0 binary (``.glb``) with one mesh + node per part.

    Vertex data are float32 mm in grindstack axes (POSITION with min/max, NORMAL), indices
    uint32, optional ``COLOR_0`` (per-vertex RGBA, unsigned byte normalised), one
    material per part (``baseColorFactor`` = the part's ``rgba``, default light stone).
    Each node has ``scale`` 0.001 (mm -> m, glTF's unit) and a -90° rotation about x
    (grindstack +z -> glTF +Y up).

    Parameters
    ----------
    parts : list of MeshPart
        At least one; vertices in mm.
    path : Path
        The ``.glb`` (written atomically).
    extras : dict, optional
        Recorded in the glTF's ``extras``, beside the units note.
    """
    if not parts:
        raise ValueError("export_glb needs at least one part")
    buf = _GlbBuffer()
    meshes, nodes, materials = [], [], []
    for part in parts:
        attrs, idx = _add_part_accessors(buf, part)
        materials.append(part_material(part))
        meshes.append(
            {
                "name": part.name,
                "primitives": [{"attributes": attrs, "indices": idx, "material": len(materials) - 1}],
            }
        )
        nodes.append(
            {"name": part.name, "mesh": len(meshes) - 1, "scale": [0.001] * 3, "rotation": _GLTF_ROTATION}
        )
    binary = buf.binary()
    doc = gltf_document(nodes, meshes, materials, buf, len(binary), extras)
    with atomic_path(Path(path)) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(glb_bytes(doc, binary))


class _GlbBuffer:
    """The binary chunk of a ``.glb`` being built, with its buffer views and accessors."""

    def __init__(self):
        self.chunks: list[bytes] = []
        self.views: list[dict] = []
        self.accessors: list[dict] = []
        self.offset = 0

    def add_view(self, data: bytes, target: int | None) -> int:
        """Append ``data`` (4-byte aligned) as a buffer view; return its index."""
        pad = (-self.offset) % 4
        if pad:
            self.chunks.append(b"\x00" * pad)
            self.offset += pad
        view = {"buffer": 0, "byteOffset": self.offset, "byteLength": len(data)}
        if target:
            view["target"] = target
        self.views.append(view)
        self.chunks.append(data)
        self.offset += len(data)
        return len(self.views) - 1

    def add_accessor(self, arr: np.ndarray, ctype: int, atype: str, target: int, minmax=False,
                     normalized=False) -> int:
        """Append ``arr`` (rows = elements) as a view and an accessor; return its index."""
        view = self.add_view(np.ascontiguousarray(arr).tobytes(), target)
        acc = {"bufferView": view, "componentType": ctype, "count": int(arr.shape[0]), "type": atype}
        if normalized:
            acc["normalized"] = True
        if minmax:
            acc["min"] = [float(x) for x in arr.min(axis=0)]
            acc["max"] = [float(x) for x in arr.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def binary(self) -> bytes:
        """The chunk's bytes, zero-padded to a multiple of 4."""
        binary = b"".join(self.chunks)
        return binary + b"\x00" * ((-len(binary)) % 4)


def _add_part_accessors(buf: _GlbBuffer, part: MeshPart) -> tuple[dict, int]:
    """A part's POSITION, NORMAL, optional COLOR_0 and index accessors, added to ``buf`` in
    that order; returns the primitive's ``attributes`` and its index accessor."""
    v = np.asarray(part.verts, np.float32)
    f = np.asarray(part.faces, np.uint32)
    if len(v) == 0 or len(f) == 0:
        raise ValueError(f"part {part.name!r} is empty")
    attrs = {
        "POSITION": buf.add_accessor(v, 5126, "VEC3", 34962, minmax=True),
        "NORMAL": buf.add_accessor(vertex_normals(v, f.astype(np.int64)), 5126, "VEC3", 34962),
    }
    if part.vertex_colours is not None:
        c = np.round(colours_float(part.vertex_colours, len(v)) * 255).astype(np.uint8)
        attrs["COLOR_0"] = buf.add_accessor(c, 5121, "VEC4", 34962, normalized=True)
    idx = buf.add_accessor(f.reshape(-1, 1), 5125, "SCALAR", 34963)
    buf.accessors[idx]["min"] = [int(f.min())]
    buf.accessors[idx]["max"] = [int(f.max())]
    return attrs, idx


def part_material(part: MeshPart) -> dict:
    """A part's glTF material: ``baseColorFactor`` its ``rgba`` (default light stone; RGB
    gets alpha 1), not metallic, roughness 0.6, blended when translucent.

    Parameters
    ----------
    part : MeshPart
        Its ``name`` and ``rgba`` (linear floats 0..1) are used.
    """
    rgba = list(part.rgba) if part.rgba is not None else [0.80, 0.72, 0.60, 1.0]
    if len(rgba) == 3:
        rgba.append(1.0)
    mat = {
        "name": f"{part.name}_material",
        "pbrMetallicRoughness": {
            "baseColorFactor": [float(x) for x in rgba],
            "metallicFactor": 0.0,
            "roughnessFactor": 0.6,
        },
    }
    if rgba[3] < 1.0:
        mat["alphaMode"] = "BLEND"
    return mat


def gltf_document(nodes: list[dict], meshes: list[dict], materials: list[dict], buf: _GlbBuffer,
                  binary_bytes: int, extras: dict | None) -> dict:
    """The glTF JSON of a ``.glb``: one scene of all ``nodes``, the units note in ``extras``.

    Parameters
    ----------
    nodes, meshes, materials : list of dict
        The glTF objects, one per part.
    buf : _GlbBuffer
        The accessors and buffer views.
    binary_bytes : int
        Length of the (padded) binary chunk, bytes.
    extras : dict, optional
        More ``extras`` beside the units note.
    """
    return {
        "asset": {"version": "2.0", "generator": "grindstack.mesh"},
        "extras": {"units": "vertex data in mm (grindstack x, y, z); node scale 0.001 -> metres", **(extras or {})},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(nodes)))}],
        "nodes": nodes,
        "meshes": meshes,
        "materials": materials,
        "accessors": buf.accessors,
        "bufferViews": buf.views,
        "buffers": [{"byteLength": binary_bytes}],
    }


def glb_bytes(doc: dict, binary: bytes) -> bytes:
    """A ``.glb`` file: the 12-byte header, the JSON chunk (space-padded) and the binary chunk.

    Parameters
    ----------
    doc : dict
        The glTF JSON (written compact).
    binary : bytes
        The binary chunk, its length a multiple of 4.
    """
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return b"".join([
        struct.pack("<4sII", b"glTF", 2, total),
        struct.pack("<I4s", len(js), b"JSON"),
        js,
        struct.pack("<I4s", len(binary), b"BIN\x00"),
        binary,
    ])


def read_glb(path: Path) -> tuple[dict, list[MeshPart]]:
    """Read a ``.glb`` written by :func:`export_glb`: ``(gltf json, parts)`` with the
    parts' vertices as stored (mm)."""
    data = Path(path).read_bytes()
    magic, version, total = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2:
        raise InputError(f"{path}: not a glTF 2.0 binary file")
    jlen, jtype = struct.unpack_from("<I4s", data, 12)
    doc = json.loads(data[20 : 20 + jlen].decode("utf-8"))
    boff = 20 + jlen
    blen, _ = struct.unpack_from("<I4s", data, boff)
    binary = data[boff + 8 : boff + 8 + blen]
    ncomp = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}
    dtypes = {5126: np.float32, 5125: np.uint32, 5121: np.uint8, 5123: np.uint16}

    def accessor(i):
        a = doc["accessors"][i]
        bv = doc["bufferViews"][a["bufferView"]]
        dt = dtypes[a["componentType"]]
        k = ncomp[a["type"]]
        start = bv.get("byteOffset", 0) + a.get("byteOffset", 0)
        return np.frombuffer(binary, dt, a["count"] * k, start).reshape(a["count"], k)

    parts = []
    for node in doc.get("nodes", []):
        if "mesh" not in node:
            continue
        mesh = doc["meshes"][node["mesh"]]
        prim = mesh["primitives"][0]
        v = accessor(prim["attributes"]["POSITION"]).astype(np.float64)
        f = accessor(prim["indices"]).reshape(-1, 3).astype(np.int64)
        rgba = None
        if "material" in prim:
            rgba = tuple(
                doc["materials"][prim["material"]]["pbrMetallicRoughness"].get("baseColorFactor", [1] * 4)
            )
        col = accessor(prim["attributes"]["COLOR_0"]).copy() if "COLOR_0" in prim["attributes"] else None
        parts.append(MeshPart(mesh.get("name", node.get("name", "")), v, f, rgba, col))
    return doc, parts


def export_mesh(
    verts: np.ndarray,
    faces: np.ndarray,
    *,
    ply: Path | None = None,
    stl: Path | None = None,
    obj: Path | None = None,
    glb: Path | None = None,
    vertex_colours: np.ndarray | None = None,
    name: str = "mesh",
    rgba: tuple[float, float, float, float] | None = None,
) -> None:
    """Write a mesh (mm) as binary PLY (with per-vertex colours if given), binary STL,
    OBJ and/or glTF binary; every file is written atomically."""
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    if ply is not None or stl is not None or obj is not None:
        ms = pymeshlab_meshset(verts, faces, vertex_colours)
        ms.compute_normal_per_vertex()
        if ply is not None:
            with atomic_path(Path(ply)) as tmp:
                ms.save_current_mesh(
                    str(tmp),
                    binary=True,
                    save_vertex_color=vertex_colours is not None,
                    save_vertex_normal=True,
                )
        if stl is not None:
            with atomic_path(Path(stl)) as tmp:
                ms.save_current_mesh(str(tmp), binary=True, save_face_color=False)
        if obj is not None:
            # MeshLab writes the file's name into the OBJ header ("# Object <name>"): save under
            # the final name in a private folder, so the bytes do not depend on a temporary name
            with atomic_path(Path(obj)) as tmp, tempfile.TemporaryDirectory(prefix=".", dir=tmp.parent) as td:
                named = Path(td) / Path(obj).name
                ms.save_current_mesh(str(named), save_vertex_color=False, save_vertex_normal=True)
                os.replace(named, tmp)
    if glb is not None:
        export_glb([MeshPart(name, verts, faces, rgba, vertex_colours)], Path(glb))


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(n, 3)`` float64 and triangles ``(m, 3)`` int64 of a PLY file (binary
    little/big endian or ASCII; polygons are fan-triangulated).

    A small reader of its own: pymeshlab and Blender bundle different Embree builds that
    cannot share one process, and the renderer runs inside Blender's.

    Parameters
    ----------
    path : Path
        The PLY (vertex coordinates as stored, mm for grindstack's meshes).
    """
    path = Path(path)
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise InputError(f"{path}: not a PLY file (no 'ply' magic); re-export it as binary PLY")
        fmt, elements = _read_ply_header(fh, path)
        body = fh.read()
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise InputError(f"{path}: unsupported PLY format {fmt!r}")
    if fmt == "ascii":
        verts, faces = _ascii_ply_mesh(body, elements)
    else:
        verts, faces = _binary_ply_mesh(body, elements, "<" if fmt == "binary_little_endian" else ">")
    if verts is None or faces is None or len(verts) == 0 or len(faces) == 0:
        raise InputError(f"{path}: the mesh is empty; check the threshold of its reconstruction")
    if faces.max() >= len(verts) or faces.min() < 0:
        raise InputError(f"{path}: face indices point outside the vertex list; the file is corrupt")
    return verts, faces


def _read_ply_header(fh, path: Path) -> tuple[str | None, list]:
    """The header after the ``ply`` line, read up to ``end_header``: the format and the
    elements as ``(name, count, [(property, type)])`` (:func:`ply_property`)."""
    fmt, elements = None, []
    while True:
        line = fh.readline()
        if not line:
            raise InputError(f"{path}: PLY header has no end_header; the file is truncated")
        words = line.decode("ascii", "replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            elements[-1][2].append(ply_property(words))
        elif words[0] == "end_header":
            return fmt, elements


def ply_property(words: list[str]) -> tuple[str, str | tuple[str, str, str]]:
    """A PLY header ``property`` line as ``(name, numpy type code)``, or for a list
    ``(name, ("list", count type code, item type code))``.

    Parameters
    ----------
    words : list of str
        The line split on white space (``property float x``,
        ``property list uchar int vertex_indices``).
    """
    if words[1] == "list":
        return words[4], ("list", _PLY_TYPES[words[2]], _PLY_TYPES[words[3]])
    return words[2], _PLY_TYPES[words[1]]


def _ascii_ply_mesh(body: bytes, elements: list) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Vertices and triangles of an ASCII PLY body (every element is read)."""
    verts = faces = None
    tokens, pos = body.split(), 0
    for name, count, props in elements:
        rows, pos = ascii_ply_rows(tokens, pos, count, props)
        if name == "vertex":
            idx = [i for i, (p, _) in enumerate(props) if p in ("x", "y", "z")]
            verts = np.array([[r[i] for i in idx] for r in rows], float)
        elif name == "face":
            li = next(i for i, (_, t) in enumerate(props) if isinstance(t, tuple))
            faces = _triangulate([r[li] for r in rows])
    return verts, faces


def ascii_ply_rows(tokens: list[bytes], pos: int, count: int, props: list) -> tuple[list[list], int]:
    """``count`` records of an ASCII PLY element from ``tokens[pos:]``: one value per
    property (a list of values for a list property); returns the rows and the next position.

    Parameters
    ----------
    tokens : list of bytes
        The body split on white space.
    pos : int
        The first token of the element.
    count : int
        Records in the element.
    props : list of (name, type)
        The element's properties (:func:`ply_property`).
    """
    rows = []
    for _ in range(count):
        row = []
        for _pname, t in props:
            if isinstance(t, tuple):
                n = int(tokens[pos])
                row.append([float(x) for x in tokens[pos + 1 : pos + 1 + n]])
                pos += 1 + n
            else:
                row.append(float(tokens[pos]))
                pos += 1
        rows.append(row)
    return rows, pos


def _binary_ply_mesh(body: bytes, elements: list, end: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Vertices and triangles of a binary PLY body (byte order ``end``), read up to the
    face element."""
    verts = faces = None
    pos = 0
    for name, count, props in elements:
        if not any(isinstance(t, tuple) for _, t in props):
            dt = np.dtype([(p, end + t) for p, t in props])
            arr = np.frombuffer(body, dt, count, pos)
            pos += dt.itemsize * count
            if name == "vertex":
                verts = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float64)
        else:
            triangles, polys, pos = _binary_ply_lists(body, pos, count, props, end)
            if name == "face":
                faces = triangles.astype(np.int64) if triangles is not None else _triangulate(polys)
        if name == "face":
            break
    return verts, faces


def _binary_ply_lists(body: bytes, pos: int, count: int, props: list, end: str):
    """A binary element with a list property: ``(triangles, None, next position)`` when
    every list has 3 entries (the fast path: one numpy read), else ``(None, polygons, next
    position)`` from walking the records."""
    fields = []
    for p, t in props:
        if isinstance(t, tuple):
            fields += [(p + "_n", end + t[1]), (p, end + t[2], (3,))]
        else:
            fields.append((p, end + t))
    dt = np.dtype(fields)
    lname = next(p for p, t in props if isinstance(t, tuple))
    arr = np.frombuffer(body, dt, count, pos) if len(body) - pos >= dt.itemsize * count else None
    if arr is not None and np.all(arr[lname + "_n"] == 3):
        return arr[lname], None, pos + dt.itemsize * count
    polys = []
    for _ in range(count):
        for _p, t in props:
            if isinstance(t, tuple):
                ct, it = np.dtype(end + t[1]), np.dtype(end + t[2])
                n = int(np.frombuffer(body, ct, 1, pos)[0])
                pos += ct.itemsize
                polys.append(np.frombuffer(body, it, n, pos))
                pos += it.itemsize * n
            else:
                pos += np.dtype(t).itemsize
    return None, polys, pos


def _triangulate(polys) -> np.ndarray:
    tris = []
    for p in polys:
        p = [int(i) for i in p]
        tris += [(p[0], p[k], p[k + 1]) for k in range(1, len(p) - 1)]
    return np.array(tris, np.int64).reshape(-1, 3)


def write_objects_glb(objects: list[MeshPart], path: Path, *, extras: dict | None = None) -> None:
    """Write the objects of a specimen or assembly to one ``.glb``: one named node, mesh and
    material (its colour) per object, vertices in mm in the PLYs' frame (see
    :func:`export_glb`).

    Parameters
    ----------
    objects : list of MeshPart
        One per object (``whole``, each dissection; or each part of an assembly), with
        ``rgba`` its colour (linear 0..1); names must be unique.
    path : Path
        The ``.glb`` to write (atomically).
    extras : dict, optional
        Recorded in the glTF's ``extras`` (e.g. the specimen and its spacing), beside the
        units note.
    """
    names = [o.name for o in objects]
    if len(set(names)) != len(names):
        raise ValueError(f"object names must be unique, got {names}")
    export_glb(objects, Path(path), extras=extras)


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(n, 3)`` float64 (mm) and triangles ``(m, 3)`` int64 of a mesh file.

    PLY is read by :func:`read_ply` (numpy only: safe inside Blender's process), ``.glb``
    by :func:`read_glb` (all parts concatenated), STL and OBJ by pymeshlab (STL vertices
    are merged); in a process that renders, import ``bpy`` before calling this for STL/OBJ.

    Parameters
    ----------
    path : Path
        A ``.ply``, ``.glb``, ``.stl`` or ``.obj`` file.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: mesh file does not exist (make it with the mesh rule first)")
    suffix = path.suffix.lower()
    if suffix == ".ply":
        return read_ply(path)
    if suffix == ".glb":
        _, parts = read_glb(path)
        off = np.cumsum([0] + [len(p.verts) for p in parts])
        v = np.concatenate([p.verts for p in parts])
        f = np.concatenate([p.faces + o for p, o in zip(parts, off[:-1], strict=True)])
        return v, f
    return _read_pymeshlab(path)


def _read_pymeshlab(path: Path) -> tuple[np.ndarray, np.ndarray]:
    pymeshlab = _pymeshlab()
    ms = pymeshlab.MeshSet()
    try:
        ms.load_new_mesh(str(path))
    except pymeshlab.PyMeshLabException as e:
        raise InputError(f"{path}: cannot read the mesh ({e}); re-export it as binary PLY") from None
    if path.suffix.lower() == ".stl":
        ms.meshing_merge_close_vertices(threshold=pymeshlab.PercentageValue(0.0))
    m = ms.current_mesh()
    v = np.asarray(m.vertex_matrix(), np.float64)
    f = np.asarray(m.face_matrix(), np.int64)
    if len(v) == 0 or len(f) == 0:
        raise InputError(f"{path}: the mesh is empty; check the threshold of its reconstruction")
    return v, f
