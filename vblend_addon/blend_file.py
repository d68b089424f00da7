"""Each vertex's weight list in Blender's own order, from the bytes of a .blend file.

Blender adds a vertex's dual quaternions (Preserve Volume) in the order of its
weight list (``MDeformVert.dw``), the order the vertex joined its groups. The
Python API reads that list only vertex by vertex; a .blend file of the mesh
holds it whole: the mesh's ``MDeformVert`` array (dw pointer, totweight,
flag), then one ``MDeformWeight`` block (def_nr, weight) per vertex with
weights, in vertex order (BKE_defvert_blend_write).

`weight_lists` finds those blocks (file header, block headers, the SDNA's
struct indices and sizes) and gathers every entry with numpy: the blocks'
offsets follow from the totweights, and every block header is checked against
the pointer and length it must have. Anything unexpected returns None (the
caller then says what it cannot reproduce), never a guess.

Both header forms are read: ``BLENDER-v402`` (12 bytes, 24-byte block
headers: code, len, old, SDNAnr, nr) and ``BLENDER17-01v0500`` (17 bytes,
32-byte headers: code, SDNAnr, old, len, nr). Little-endian, 64-bit pointers.
"""

from __future__ import annotations

import struct

import numpy as np

__all__ = ["weight_lists"]

_SMALL = np.dtype([("code", "S4"), ("len", "<i4"), ("old", "<u8"), ("sdna", "<i4"), ("nr", "<i4")])
_LARGE = np.dtype([("code", "S4"), ("sdna", "<i4"), ("old", "<u8"), ("len", "<i8"), ("nr", "<i8")])
_DEFORM_VERT = np.dtype([("dw", "<u8"), ("totweight", "<i4"), ("flag", "<i4")])
_DEFORM_WEIGHT = np.dtype([("def_nr", "<u4"), ("weight", "<f4")])


def _layout(data: bytes) -> tuple[int, np.dtype] | None:
    """(header length, block header dtype) for a little-endian 64-bit file, else None."""
    if data[:7] != b"BLENDER":
        return None
    if data[7:12] == b"17-01" and data[12:13] == b"v":
        return 17, _LARGE
    if data[7:9] == b"-v":
        return 12, _SMALL
    return None


def _struct_indices(data: bytes, header: np.dtype, names: tuple[str, ...]) -> dict[str, tuple[int, int]] | None:
    """{struct name: (SDNA index, size)} from the file's DNA1 block, for ``names``."""
    at = data.rfind(b"DNA1")
    if at < 0:
        return None
    payload = at + header.itemsize
    if data[payload : payload + 8] != b"SDNANAME":
        return None
    pos = payload + 8

    def align(p: int) -> int:  # to 4 bytes from the start of the SDNA, not of the file
        return payload + ((p - payload + 3) & ~3)

    def strings(p: int) -> tuple[list[bytes], int]:
        (count,) = struct.unpack_from("<i", data, p)
        p += 4
        found = []
        for _ in range(count):  # the SDNA's names and types, not vertices
            end = data.index(b"\0", p)
            found.append(data[p:end])
            p = end + 1
        return found, align(p)

    _names, pos = strings(pos)
    if data[pos : pos + 4] != b"TYPE":
        return None
    types, pos = strings(pos + 4)
    if data[pos : pos + 4] != b"TLEN":
        return None
    lengths = np.frombuffer(data, "<i2", len(types), pos + 4)
    pos = align(pos + 4 + 2 * len(types))
    if data[pos : pos + 4] != b"STRC":
        return None
    (count,) = struct.unpack_from("<i", data, pos + 4)
    pos += 8
    wanted = {name.encode(): name for name in names}
    found = {}
    for index in range(count):
        type_index, fields = struct.unpack_from("<hh", data, pos)
        name = wanted.get(types[type_index])
        if name is not None:
            found[name] = (index, int(lengths[type_index]))
        pos += 4 + 4 * fields
    return found if len(found) == len(names) else None


def weight_lists(data: bytes, vertex_count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Each vertex's weight list, in Blender's order, from a .blend holding one mesh of ``vertex_count`` vertices.

    returns : counts (V,) int64, the length of each vertex's list; groups (N,)
              int32 and weights (N,) float32, the lists one after another
              (vertex 0's first); None when the file is not laid out as expected
    """
    layout = _layout(data)
    if layout is None:
        return None
    offset, header = layout
    structs = _struct_indices(data, header, ("MDeformVert", "MDeformWeight"))
    if structs is None or structs["MDeformVert"][1] != 16 or structs["MDeformWeight"][1] != 8:
        return None
    vert_index, weight_index = structs["MDeformVert"][0], structs["MDeformWeight"][0]
    size = header.itemsize
    # The few blocks before the deform verts (the mesh, its other arrays): walked one by one.
    while offset + size <= len(data):
        block = np.frombuffer(data, header, 1, offset)[0]
        if block["code"] == b"ENDB":
            return None
        if block["code"] == b"DATA" and block["sdna"] == vert_index and block["nr"] == vertex_count:
            break
        offset += size + int(block["len"])
    else:
        return None
    if int(block["len"]) != 16 * vertex_count:
        return None
    verts = np.frombuffer(data, _DEFORM_VERT, vertex_count, offset + size)
    after = offset + size + 16 * vertex_count
    raw = np.frombuffer(data, np.uint8)
    for has in ((verts["dw"] != 0) & (verts["totweight"] > 0), verts["dw"] != 0):
        counts = np.where(has, verts["totweight"], 0).astype(np.int64)
        written = counts[has]
        if written.size == 0:
            return counts, np.zeros(0, np.int32), np.zeros(0, np.float32)
        blocks = size + 8 * written
        end = after + int(blocks.sum())
        if end > len(data):
            continue
        # Header bytes and payload bytes of the run of blocks, told apart by a running sum
        # (one byte per byte of the run, never a (blocks, bytes) index array).
        starts = np.concatenate(([0], np.cumsum(blocks)[:-1]))
        edges = np.zeros(end - after + 1, np.int8)
        edges[starts] = 1
        np.subtract.at(edges, starts + size, 1)
        is_header = np.cumsum(edges[:-1], dtype=np.int8).astype(bool)
        run = raw[after:end]
        heads = run[is_header].view(header)
        if not (
            (heads["code"] == b"DATA").all()
            and (heads["old"] == verts["dw"][has]).all()
            and (heads["len"] == 8 * written).all()
            and (heads["nr"] == written).all()
            and (heads["sdna"] == weight_index).all()
        ):
            continue
        entries = run[~is_header].view(_DEFORM_WEIGHT)
        return counts, entries["def_nr"].astype(np.int32), entries["weight"].astype(np.float32)
    return None
