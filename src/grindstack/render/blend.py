"""Reproducible ``.blend`` files: the fields Blender fills from the clock or orders by memory
address, set from the file itself (:func:`stable_blend`), and the scene saved so.
"""

from __future__ import annotations

import contextlib
import gzip
import math
import re
import struct
from pathlib import Path

from grindstack.io import atomic_path
from grindstack.render.devices import _quiet

#: The .blend fields Blender fills from the clock, not from the scene: each node's
#: ``identifier`` (random, seeded with the time in µs; it must only be unique within its node
#: tree) and each mesh's ``face_sets_color_seed`` (a hash of the time in s, the colours sculpt
#: mode gives face sets). :func:`stable_blend` sets them from their order in the file.
CLOCK_FIELDS = (("bNode", "identifier"), ("Mesh", "face_sets_color_seed"))
#: Pointer pairs Blender orders by their address in memory (which differs between runs): the
#: two vertices of each edge of the window layout. :func:`stable_blend` orders them by their
#: (reproducible) value in the file; Blender sorts them again when it reads the file.
ADDRESS_ORDERED = (("ScrEdge", "v1", "v2"),)
_STABLE_STRUCTS = {f[0] for f in CLOCK_FIELDS + ADDRESS_ORDERED}
_BHEAD = struct.Struct("<4siQqq")  # file format 1 (Blender 5): code, SDNA index, old address, length, count


def blend_blocks(data: bytes) -> list[tuple[bytes, int, int, int, int]]:
    """``(code, sdna_index, length, count, data_offset)`` of each block of an uncompressed
    ``.blend`` of file format 1 (Blender 5: ``BLENDER17-01v``), up to ``ENDB``."""
    if data[:13] != b"BLENDER17-01v":
        raise ValueError(f"not an uncompressed .blend of file format 1: {data[:17]!r}")
    out, off = [], 17
    while off + _BHEAD.size <= len(data):
        code, sdna, _, length, count = _BHEAD.unpack_from(data, off)
        out.append((code, sdna, length, count, off + _BHEAD.size))
        if code == b"ENDB":
            break
        off += _BHEAD.size + length
    return out


def _dna_strings(data: bytes, p: int, tag: bytes) -> tuple[list[str], int]:
    """The NUL-terminated strings of a DNA1 section (``NAME``, ``TYPE``) at ``p``, and the offset after them."""
    if data[p:p + 4] != tag:
        raise ValueError(f"the .blend's DNA1 block has no {tag.decode()} section where expected")
    (n,), p, out = struct.unpack_from("<i", data, p + 4), p + 8, []
    for _ in range(n):
        end = data.index(b"\0", p)
        out.append(data[p:end].decode("ascii"))
        p = end + 1
    return out, p


def blend_struct_fields(data: bytes, dna_offset: int) -> list[tuple[str, int, dict[str, tuple[int, int]]]]:
    """The file's SDNA (the ``DNA1`` block at ``dna_offset``): per struct index its name,
    its size and ``{field: (offset, size)}`` (array names like ``name[64]`` by their bare name)."""
    def align(q):
        return dna_offset + ((q - dna_offset + 3) & ~3)  # the sections start 4-aligned in the block
    names, p = _dna_strings(data, dna_offset + 4, b"NAME")
    types, p = _dna_strings(data, align(p), b"TYPE")
    p = align(p)
    sizes = struct.unpack_from(f"<{len(types)}h", data, p + 4)
    p = align(p + 4 + 2 * len(types))
    (n_structs,), p, out = struct.unpack_from("<i", data, p + 4), p + 8, []
    for _ in range(n_structs):
        t, n_fields = struct.unpack_from("<hh", data, p)
        pairs, p, fields, off = struct.unpack_from(f"<{2 * n_fields}h", data, p + 4), p + 4 + 4 * n_fields, {}, 0
        for ft, fn in zip(pairs[::2], pairs[1::2], strict=True):
            name = names[fn]
            size = 8 if name.startswith(("*", "(*")) else sizes[ft]
            size *= math.prod(int(d) for d in re.findall(r"\[(\d+)\]", name))
            fields[re.sub(r"^[*(]+|[\[()].*$", "", name)] = (off, size)  # *next, name[64], (*func)()
            off += size
        out.append((types[t], sizes[t], fields))
    return out


def stable_blend(data: bytes) -> bytes:
    """An uncompressed ``.blend`` made the same bytes for the same scene: the fields Blender
    fills from the clock (:data:`CLOCK_FIELDS`) numbered 1, 2, ... in file order (node
    identifiers stay unique within each tree: they are unique in the file), and the pointer
    pairs it orders by memory address (:data:`ADDRESS_ORDERED`) ordered by their file value."""
    blocks = blend_blocks(data)
    dna = next((b for b in blocks if b[0] == b"DNA1"), None)
    if dna is None:
        raise ValueError("the .blend has no DNA1 block")
    structs = blend_struct_fields(data, dna[4])
    out, counter = bytearray(data), 0
    for _, sdna, length, count, offset in blocks:
        name, size, fields = structs[sdna] if 0 <= sdna < len(structs) else ("", 0, {})
        if name not in _STABLE_STRUCTS or size * count > length:
            continue  # (the big blocks, a mesh's arrays, are none of these)
        numbered = [fields[f] for s, f in CLOCK_FIELDS if s == name and f in fields]
        ordered = [(fields[a], fields[b]) for s, a, b in ADDRESS_ORDERED if s == name and a in fields and b in fields]
        for base in range(offset, offset + count * size, size):
            for at, width in numbered:
                counter += 1
                out[base + at: base + at + width] = counter.to_bytes(width, "little")
            for (pa, width), (pb, _) in ordered:
                va, vb = bytes(out[base + pa: base + pa + width]), bytes(out[base + pb: base + pb + width])
                if int.from_bytes(va, "little") > int.from_bytes(vb, "little"):
                    out[base + pa: base + pa + width], out[base + pb: base + pb + width] = vb, va
    return bytes(out)


@contextlib.contextmanager
def _automatic_threads(scene):
    """The scene set to Blender's automatic thread count for the while (the .blend then does
    not depend on the job's threads, and opened elsewhere uses that machine's cores)."""
    mode, threads = scene.render.threads_mode, scene.render.threads
    scene.render.threads_mode, scene.render.threads = "AUTO", 1
    try:
        yield
    finally:
        scene.render.threads_mode, scene.render.threads = mode, threads


def _save_blend(path: Path) -> None:
    """Save the scene as ``path``, the same bytes for the same scene whatever the job's
    threads: saved uncompressed (:func:`_automatic_threads`), the clock's fields numbered
    (:func:`stable_blend`), then gzip-compressed with no time stamp (Blender reads gzip
    .blend files; its own zstd compression is not in Python 3.13)."""
    import bpy

    with atomic_path(path) as tmp:
        raw = tmp.with_name(f"{tmp.stem}.raw.blend")
        try:
            with _quiet(), _automatic_threads(bpy.context.scene):
                bpy.ops.wm.save_as_mainfile(filepath=str(raw), copy=True, compress=False)
            data = stable_blend(raw.read_bytes())
        finally:
            for stray in (raw, Path(str(raw) + "1")):  # Blender's .blend1 backup, if it made one
                stray.unlink(missing_ok=True)
        tmp.write_bytes(gzip.compress(data, compresslevel=6, mtime=0))
