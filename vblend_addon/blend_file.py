"""Vertex-group weights from a .blend file Blender wrote, parsed with numpy.

Blender's Python API has no bulk accessor for vertex-group weights. A .blend
file written for one mesh (``bpy.data.libraries.write``; it also holds what
the mesh uses, other meshes included, so the mesh is found by name) has them
as Blender keeps them in memory: one ``MDeformVert`` array (each vertex's pointer to its
``MDeformWeight`` list and its count, ``totweight``), then each vertex's list
as its own block, in vertex order (BKE_defvert_blend_write). Each weight is
``(def_nr, weight)``: the index of the vertex group on the mesh and the
weight, in the vertex's own order (dvert order). Reading them costs one pass
per weight, whatever the number of groups.

Struct layouts come from the file's own SDNA (its DNA1 block), block headers
from the file header: the legacy 12-byte header with 24-byte headers
(``SmallBHead8``, up to Blender 4.x) and the 17-byte one with 32-byte headers
(``LargeBHead8``, 5.0 on); 4-byte pointers and big-endian files are refused.
Every weight block is checked against its vertex (block code, struct, count,
and the address the vertex points at): anything unexpected raises
`BlendFileLayoutError`, so the caller can take another route.
`read_blend_header` reads the file header alone (also what the command line
reads a file's Blender version with).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

__all__ = ["BlendFileLayoutError", "BlendHeader", "DeformWeights", "read_blend_header", "read_deform_weights", "scatter_weights"]


_DATA = np.uint64(int.from_bytes(b"DATA", "little"))


class BlendFileLayoutError(ValueError):
    """The file is not laid out as this reader expects (not a user error: take another route)."""


@dataclass(frozen=True)
class DeformWeights:
    """Every weight of a mesh, vertex by vertex in dvert order.

    counts  : (V,) int64, the weights each vertex has (``totweight``)
    groups  : (N,) int32, each weight's vertex-group index (``def_nr``), N = counts.sum()
    weights : (N,) float32
    """

    counts: np.ndarray
    groups: np.ndarray
    weights: np.ndarray

    @property
    def vertex_count(self) -> int:
        return self.counts.shape[0]

    def vertices(self) -> np.ndarray:
        """(N,) int32: each weight's vertex."""
        return np.repeat(np.arange(self.vertex_count, dtype=np.int32), self.counts)


def scatter_weights(found: DeformWeights, group_rows: np.ndarray, out: np.ndarray, by_group: bool) -> bool:
    """Write each weight of a wanted group into ``out``; False when a vertex lists a group twice.

    found      : the mesh's weights (`read_deform_weights`)

    group_rows : (groups,) int32, the row (or column) of ``out`` for each
                 vertex-group index, -1 for a group not wanted
    out        : (G, V) float32 when ``by_group``, else (V, G), zeros, C-contiguous
    """
    rows = group_rows[found.groups]
    vertices = found.vertices()
    values = found.weights
    keep = rows >= 0
    if not keep.all():
        rows, vertices, values = rows[keep], vertices[keep], values[keep]
    del keep
    # One int64 flat index: a tuple index would convert both arrays to intp.
    if by_group:
        flat = np.multiply(rows, out.shape[1], dtype=np.int64)
        flat += vertices
    else:
        flat = np.multiply(vertices, out.shape[1], dtype=np.int64)
        flat += rows
    del rows, vertices
    target = out.reshape(-1)
    target[flat] = values
    # Blender reads the first of duplicate entries; a duplicate is the only way a value can be overwritten.
    return bool((target[flat].view(np.uint32) == values.view(np.uint32)).all())


@dataclass(frozen=True)
class BlendHeader:
    """What the first bytes of an uncompressed .blend file say.

    Two forms: the legacy 12 bytes ``BLENDER-v279`` (pointer size ``-`` 8 or ``_`` 4, endianness
    ``v`` little or ``V`` big, 3 version digits; block headers SmallBHead8 or BHead4), and from
    5.0 ``BLENDER17-01v0500`` (the header's size, ``-`` for 8-byte pointers, the block header
    format, endianness, 4 version digits; 17 with format 01 is LargeBHead8).
    """

    size: int  # bytes before the first block: 12 for the legacy form, else the number it gives (17)
    block_format: int | None  # None for the legacy form, else its number (1: LargeBHead8)
    pointer_size: int  # 4 or 8
    little_endian: bool
    version: int  # Blender's major * 100 + minor: 279, 500


# The two forms of the file header (BlendHeader says what each part means).
_LEGACY_HEADER = re.compile(rb"BLENDER([-_])([vV])([0-9]{3})")
_HEADER = re.compile(rb"BLENDER([0-9]{2})-([0-9]{2})([vV])([0-9]{4})")


def read_blend_header(head: bytes) -> BlendHeader:
    """The file header at the start of ``head`` (17 bytes are enough); BlendFileLayoutError if there is none."""
    head = bytes(head[:17])
    if match := _LEGACY_HEADER.match(head):
        pointer, endian, version = match.groups()
        return BlendHeader(12, None, 8 if pointer == b"-" else 4, endian == b"v", int(version))
    if match := _HEADER.match(head):
        size, block_format, endian, version = match.groups()
        return BlendHeader(int(size), int(block_format), 8, endian == b"v", int(version))
    if not head.startswith(b"BLENDER"):
        raise BlendFileLayoutError("not an uncompressed .blend file")
    raise BlendFileLayoutError(f"unknown file header {head!r}")


@dataclass(frozen=True)
class _Layout:
    header_size: int
    large: bool  # LargeBHead8: code, SDNAnr, old, len (int64), nr (int64)


def _layout(data: np.ndarray) -> tuple[_Layout, int]:
    """(block header layout, offset of the first block) from the file header."""
    header = read_blend_header(bytes(data[:17]))
    if header.pointer_size != 8 or not header.little_endian:
        raise BlendFileLayoutError("only little-endian files with 8-byte pointers are read")
    if header.block_format is None:
        return _Layout(24, False), header.size
    if (header.size, header.block_format) == (17, 1):
        return _Layout(32, True), header.size
    raise BlendFileLayoutError(f"unknown file header {bytes(data[:17])!r}")


def _header(data: np.ndarray, at: int, layout: _Layout) -> tuple[bytes, int, int, int, int]:
    """(code, SDNA index, old address, length, count) of the block header at ``at``."""
    raw = data[at : at + layout.header_size]
    if raw.size < layout.header_size:
        raise BlendFileLayoutError("the file ends inside a block header")
    code = bytes(raw[:4])
    if layout.large:
        sdna, = raw[4:8].view("<i4")
        old, = raw[8:16].view("<u8")
        length, count = raw[16:32].view("<i8")
    else:
        length, = raw[4:8].view("<i4")
        old, = raw[8:16].view("<u8")
        sdna, count = raw[16:24].view("<i4")
    return code, int(sdna), int(old), int(length), int(count)


def _sdna(data: np.ndarray, layout: _Layout) -> dict[str, tuple[int, int, dict[str, int]]]:
    """struct name -> (SDNA index, size, field name -> byte offset), from the DNA1 block."""
    # The DNA1 block is written last but one: look in the file's tail first.
    tail = min(data.size, 1 << 23)
    raw = data[-tail:].tobytes()
    start = raw.rfind(b"SDNANAME")
    if start < 0 and tail < data.size:
        raw = data.tobytes()
        start = raw.rfind(b"SDNANAME")
    if start < layout.header_size or raw[start - layout.header_size : start - layout.header_size + 4] != b"DNA1":
        raise BlendFileLayoutError("no DNA1 block")
    at = start + 4

    def align(offset: int) -> int:
        # Padding in the SDNA is relative to its start, not to the file's.
        return start + ((offset - start + 3) & ~3)

    def table(tag: bytes) -> list[str]:
        nonlocal at
        at = align(at)
        if raw[at : at + 4] != tag:
            raise BlendFileLayoutError(f"DNA1 block without {tag!r}")
        count = int.from_bytes(raw[at + 4 : at + 8], "little")
        at += 8
        items = []
        for _ in range(count):
            end = raw.index(b"\0", at)
            items.append(raw[at:end].decode("latin-1"))
            at = end + 1
        return items

    names, types = table(b"NAME"), table(b"TYPE")
    at = align(at)
    if raw[at : at + 4] != b"TLEN":
        raise BlendFileLayoutError("DNA1 block without TLEN")
    lengths = np.frombuffer(raw, "<i2", len(types), at + 4)
    at = align(at + 4 + 2 * len(types))
    if raw[at : at + 4] != b"STRC":
        raise BlendFileLayoutError("DNA1 block without STRC")
    struct_count = int.from_bytes(raw[at + 4 : at + 8], "little")
    at += 8
    wanted = {"MDeformVert", "MDeformWeight", "ID", "Mesh"}
    found = {}
    for index in range(struct_count):
        type_index, field_count = np.frombuffer(raw, "<i2", 2, at)
        fields = np.frombuffer(raw, "<i2", 2 * int(field_count), at + 4).reshape(-1, 2)
        at += 4 + 4 * int(field_count)
        name = types[type_index]
        if name not in wanted:
            continue
        offsets, offset = {}, 0
        for field_type, field_name in fields:
            text = names[field_name]
            size = 8 if text.startswith(("*", "(*")) else int(lengths[field_type])
            for dim in text.split("[")[1:]:
                size *= int(dim.rstrip("]"))
            offsets[text.split("[")[0].lstrip("*")] = offset
            offset += size
        found[name] = (index, int(lengths[type_index]), offsets)
    if set(found) != wanted:
        raise BlendFileLayoutError("the SDNA has no MDeformVert, MDeformWeight, ID or Mesh")
    return found


def read_deform_weights(data: np.ndarray, vertex_count: int, mesh_name: str) -> DeformWeights:
    """Every vertex-group weight of the mesh ``mesh_name`` in a .blend file.

    data         : (bytes,) uint8, the whole uncompressed file
    vertex_count : V, the mesh's vertex count (finds its MDeformVert array)
    mesh_name    : the mesh's name: the file also holds what the mesh uses
                   (a texture-space mesh, a driver's object and its mesh), so
                   only the MDeformVert array among the mesh's own blocks
                   (after its ID block, before the next ID) is read
    returns      : DeformWeights; all counts 0 when the mesh has no weights

    Raises BlendFileLayoutError when the file is not as expected.
    """
    data = np.asarray(data, np.uint8)
    layout, at = _layout(data)
    sdna = _sdna(data, layout)
    dvert_index, dvert_size, dvert_fields = sdna["MDeformVert"]
    weight_index, weight_size, weight_fields = sdna["MDeformWeight"]
    if weight_size != 8 or weight_fields != {"def_nr": 0, "weight": 4}:
        raise BlendFileLayoutError(f"unexpected MDeformWeight layout {weight_fields} ({weight_size} bytes)")
    if "dw" not in dvert_fields or "totweight" not in dvert_fields:
        raise BlendFileLayoutError(f"unexpected MDeformVert layout {dvert_fields}")
    mesh_index, _mesh_size, mesh_fields = sdna["Mesh"]
    if mesh_fields.get("id") != 0 or "name" not in sdna["ID"][2]:
        raise BlendFileLayoutError("unexpected Mesh or ID layout")
    name_at = sdna["ID"][2]["name"]
    wanted_name = b"ME" + mesh_name.encode("utf-8")

    # The few blocks before the dvert array are walked one by one.
    in_mesh = found_mesh = False
    while True:
        code, sdna_index, _old, length, count = _header(data, at, layout)
        if code == b"ENDB":
            if not found_mesh:
                raise BlendFileLayoutError(f"no mesh {mesh_name!r} in the file")
            return DeformWeights(np.zeros(vertex_count, np.int64), np.zeros(0, np.int32), np.zeros(0, np.float32))
        if code != b"DATA":  # an ID block: the mesh's own blocks follow it, up to the next ID block
            in_mesh = False
            if sdna_index == mesh_index and length > name_at:
                body = at + layout.header_size
                name = bytes(data[body + name_at : body + min(length, name_at + 1024)]).split(b"\0", 1)[0]
                in_mesh = found_mesh = name == wanted_name
        elif in_mesh and sdna_index == dvert_index and count == vertex_count:
            break
        at += layout.header_size + length
    body = at + layout.header_size
    if length != dvert_size * vertex_count or body + length > data.size:
        raise BlendFileLayoutError("the MDeformVert block has an unexpected length")
    dverts = data[body : body + length].reshape(vertex_count, dvert_size)
    pointers = dverts[:, dvert_fields["dw"] : dvert_fields["dw"] + 8].copy().view("<u8").ravel()
    counts = dverts[:, dvert_fields["totweight"] : dvert_fields["totweight"] + 4].copy().view("<i4").ravel()
    counts = counts.astype(np.int64)
    if (counts < 0).any():
        raise BlendFileLayoutError("a negative totweight")

    # Then one block per vertex with weights, in vertex order, back to back:
    # headers are 24 or 32 bytes and weights 8, so the run is 8-byte words.
    written = (pointers != 0) & (counts > 0)
    header_words = layout.header_size // 8
    block_words = np.where(written, header_words + counts, 0)
    starts = np.cumsum(block_words) - block_words  # each vertex's header, in words after the dvert array
    word_count = int(block_words.sum())
    first = body + length
    if first + 8 * word_count > data.size:
        raise BlendFileLayoutError("the weight blocks run past the end of the file")
    # A view, aligned or not: no copy of the weights.
    words = np.frombuffer(data, "<u8", word_count, first)
    listed = starts[written]
    _check_weight_blocks(words, listed, pointers[written], counts[written], weight_index, layout)

    counts = np.where(written, counts, 0)
    # Every word that is not a block header is one weight, in vertex order: (def_nr, weight) as two uint32.
    is_weight = np.ones(word_count, bool)
    for c in range(header_words):
        is_weight[listed + c] = False
    pairs = words[is_weight].view(np.uint32).reshape(-1, 2)
    del is_weight
    groups = pairs[:, 0].astype(np.int32)
    weights = pairs[:, 1].view(np.float32).copy()
    return DeformWeights(counts, groups, weights)


def _check_weight_blocks(words, starts, pointers, counts, weight_index, layout) -> None:
    """Every expected weight block header is there: DATA, MDeformWeight, the count and the address.

    words  : (W,) uint64, the blocks after the dvert array
    starts : (n,) int64, each listed vertex's header word
    """
    if not starts.size:
        return
    # One header word at a time: a few bytes per vertex, not a (n, 4) table.
    ok = np.ones(starts.size, bool)

    def field(word: int, part: str | None) -> np.ndarray:
        values = words[starts + word]
        if part == "low":
            return values & np.uint64(0xFFFFFFFF)
        if part == "high":
            return values >> np.uint64(32)
        return values

    expected_count = counts.astype(np.uint64)
    if layout.large:  # code, SDNAnr | old | len | nr
        checks = [((0, "low"), _DATA), ((0, "high"), weight_index), ((2, None), 8 * expected_count), ((3, None), expected_count)]
    else:  # code, len | old | SDNAnr, nr
        checks = [((0, "low"), _DATA), ((0, "high"), 8 * expected_count), ((2, "low"), weight_index), ((2, "high"), expected_count)]
    checks.append(((1, None), pointers))
    for (word, part), expected in checks:
        ok &= field(word, part) == expected
    if not ok.all():
        raise BlendFileLayoutError(f"weight block {int(np.argmin(ok))} is not where its vertex says")
