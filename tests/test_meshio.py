"""Mesh files (grindstack.meshio): the PLY reader's steps and the glTF binary writer's steps.

Round trips through every format are in tests/test_mesh.py (export_mesh, export_glb,
read_glb, read_mesh) and tests/test_render.py (read_ply of ASCII quads and binary PLY)."""

import json
import struct
import subprocess
import sys

import numpy as np
import pytest

from grindstack import meshio
from grindstack.io import InputError

SQUARE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)


def _read(folder, data):
    (folder / "m.ply").write_bytes(data)
    return meshio.read_ply(folder / "m.ply")


def _header(fmt, nv, nf, extra=""):
    return (f"ply\nformat {fmt} 1.0\ncomment c\nelement vertex {nv}\nproperty float x\nproperty float y\n"
            f"property float z\n{extra}element face {nf}\nproperty list uchar int vertex_indices\nend_header\n").encode()


# ----------------------------------------------------------------------------- PLY


def test_module_does_not_load_pymeshlab():
    # the renderer imports meshio inside Blender, where bpy must load before pymeshlab (Embree)
    code = "import sys, grindstack.meshio; print('pymeshlab' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_ply_property_scalar_and_list():
    assert meshio.ply_property("property float x".split()) == ("x", "f4")
    assert meshio.ply_property("property uchar red".split()) == ("red", "u1")
    assert meshio.ply_property("property list uchar int vertex_indices".split()) == (
        "vertex_indices", ("list", "u1", "i4"))
    with pytest.raises(KeyError):
        meshio.ply_property("property float128 x".split())


def test_ascii_ply_rows_reads_lists_and_returns_the_next_position():
    tokens = b"7 1 3 0 1 2 2 4 0 1 2 3 5".split()
    props = [("flag", "u1"), ("vertex_indices", ("list", "u1", "i4"))]
    rows, pos = meshio.ascii_ply_rows(tokens, 1, 2, props)
    assert rows == [[1.0, [0.0, 1.0, 2.0]], [2.0, [0.0, 1.0, 2.0, 3.0]]] and pos == 12
    rows, pos = meshio.ascii_ply_rows(b"9 9 3 0 1 2 4 0 1 2 3 7".split(), 2, 2, [("n", ("list", "u1", "i4"))])
    assert rows == [[[0.0, 1.0, 2.0]], [[0.0, 1.0, 2.0, 3.0]]] and pos == 11


def test_read_ply_big_endian_binary(tmp_path):
    data = _header("binary_big_endian", 4, 2) + SQUARE.astype(">f4").tobytes() + b"".join(
        bytes([3]) + np.array(t, ">i4").tobytes() for t in ([0, 1, 2], [0, 2, 3]))
    v, f = _read(tmp_path, data)
    assert v.dtype == np.float64 and np.array_equal(v, SQUARE)
    assert f.dtype == np.int64 and f.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_read_ply_binary_polygons_are_fan_triangulated(tmp_path):
    # a quad and a triangle, and a per-vertex colour byte: the general (record by record) path
    verts = np.rec.fromarrays([*SQUARE.T, np.arange(4, dtype=np.uint8)],
                              dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1")]).tobytes()
    faces = bytes([4]) + np.array([0, 1, 2, 3], "<i4").tobytes() + bytes([3]) + np.array([3, 2, 1], "<i4").tobytes()
    v, f = _read(tmp_path, _header("binary_little_endian", 4, 2, "property uchar red\n") + verts + faces)
    assert np.array_equal(v, SQUARE)
    assert f.tolist() == [[0, 1, 2], [0, 2, 3], [3, 2, 1]]


@pytest.mark.parametrize(("data", "message"), [
    (b"ply\nformat ascii 1.0\nelement vertex 1\n", "PLY header has no end_header; the file is truncated"),
    (b"ply\nformat binary_middle_endian 1.0\nend_header\n", "unsupported PLY format 'binary_middle_endian'"),
    (_header("binary_little_endian", 0, 0), "the mesh is empty; check the threshold of its reconstruction"),
    (_header("ascii", 3, 1) + b"0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n",
     "face indices point outside the vertex list; the file is corrupt"),
])
def test_read_ply_errors(tmp_path, data, message):
    with pytest.raises(InputError, match=message):
        _read(tmp_path, data)


# ----------------------------------------------------------------------------- glTF binary


def test_part_material_default_rgb_and_translucent():
    stone = meshio.part_material(meshio.MeshPart("a", SQUARE, np.zeros((1, 3), int)))
    assert stone == {"name": "a_material", "pbrMetallicRoughness": {
        "baseColorFactor": [0.8, 0.72, 0.6, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.6}}
    rgb = meshio.part_material(meshio.MeshPart("b", SQUARE, np.zeros((1, 3), int), (1, 0, 0)))
    assert rgb["pbrMetallicRoughness"]["baseColorFactor"] == [1.0, 0.0, 0.0, 1.0] and "alphaMode" not in rgb
    glass = meshio.part_material(meshio.MeshPart("c", SQUARE, np.zeros((1, 3), int), (0.5, 0.5, 0.5, 0.25)))
    assert glass["alphaMode"] == "BLEND"


def test_glb_buffer_aligns_views_to_four_bytes():
    buf = meshio._GlbBuffer()
    assert buf.add_view(b"abc", None) == 0
    assert buf.add_accessor(np.array([[1.0, 2.0, 3.0], [4.0, -5.0, 6.0]], np.float32), 5126, "VEC3", 34962,
                            minmax=True) == 0
    assert buf.views == [{"buffer": 0, "byteOffset": 0, "byteLength": 3},
                         {"buffer": 0, "byteOffset": 4, "byteLength": 24, "target": 34962}]
    assert buf.accessors == [{"bufferView": 1, "componentType": 5126, "count": 2, "type": "VEC3",
                              "min": [1.0, -5.0, 3.0], "max": [4.0, 2.0, 6.0]}]
    buf.add_view(b"z", None)
    binary = buf.binary()
    assert len(binary) == 32 and binary[:4] == b"abc\x00" and binary[28:] == b"z\x00\x00\x00"


def test_gltf_document_and_glb_bytes_layout():
    buf = meshio._GlbBuffer()
    doc = meshio.gltf_document([{"name": "n"}], [{"name": "m"}], [{"name": "x"}], buf, 8, {"specimen": "s"})
    assert doc["scenes"] == [{"nodes": [0]}] and doc["buffers"] == [{"byteLength": 8}]
    assert doc["extras"] == {"units": "vertex data in mm (grindstack x, y, z); node scale 0.001 -> metres",
                             "specimen": "s"}
    data = meshio.glb_bytes({"a": 1}, b"\x01" * 8)  # {"a":1} is 7 bytes: padded with one space
    assert data == (struct.pack("<4sII", b"glTF", 2, 12 + 8 + 8 + 8 + 8) + struct.pack("<I4s", 8, b"JSON")
                    + b'{"a":1} ' + struct.pack("<I4s", 8, b"BIN\x00") + b"\x01" * 8)
    assert json.loads(data[20:28]) == {"a": 1}


def test_export_glb_refuses_no_parts_and_empty_parts(tmp_path):
    with pytest.raises(ValueError, match="^export_glb needs at least one part$"):
        meshio.export_glb([], tmp_path / "x.glb")
    with pytest.raises(ValueError, match="^part 'e' is empty$"):
        meshio.export_glb([meshio.MeshPart("e", SQUARE[:0], np.zeros((0, 3), int))], tmp_path / "x.glb")
    assert not (tmp_path / "x.glb").exists()
