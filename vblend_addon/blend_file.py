"""Vertex-group weights from a .blend file Blender wrote, parsed with numpy.

Blender's Python API has no bulk accessor for vertex-group weights. A .blend
file holding one mesh (``bpy.data.libraries.write``) has them as Blender
keeps them in memory: one ``MDeformVert`` array (each vertex's pointer to its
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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BlendFileLayoutError", "DeformWeights", "read_deform_weights"]


class BlendFileLayoutError(ValueError):
    """The file is not laid out as this reader expects (not a user error: take another route)."""


@dataclass(frozen=True)
class DeformWeights:
    """Every weight of a mesh, vertex by vertex in dvert order.

    counts  : (V,) int64, the weights each vertex has (``totweight``)
    groups  : (N,) int64, each weight's vertex-group index (``def_nr``), N = counts.sum()
    weights : (N,) float32
    """

    counts: np.ndarray
    groups: np.ndarray
    weights: np.ndarray

    @property
    def vertex_count(self) -> int:
        return self.counts.shape[0]

    def vertices(self) -> np.ndarray:
        """(N,) int64: each weight's vertex."""
        return np.repeat(np.arange(self.vertex_count), self.counts)


@dataclass(frozen=True)
class _Layout:
    header_size: int
    large: bool  # LargeBHead8: code, SDNAnr, old, len (int64), nr (int64)


def _layout(data: np.ndarray) -> tuple[_Layout, int]:
    """(block header layout, offset of the first block) from the file header."""
    head = bytes(data[:17])
    if not head.startswith(b"BLENDER"):
        raise BlendFileLayoutError("not an uncompressed .blend file")
    if head[7:8] in (b"-", b"_"):
        if head[7:8] != b"-" or head[8:9] != b"v":
            raise BlendFileLayoutError("only little-endian files with 8-byte pointers are read")
        return _Layout(24, False), 12
    if head[7:9] == b"17" and head[9:12] == b"-01" and head[12:13] == b"v":
        return _Layout(32, True), 17
    raise BlendFileLayoutError(f"unknown file header {head!r}")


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
    wanted = {"MDeformVert", "MDeformWeight"}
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
        raise BlendFileLayoutError("the SDNA has no MDeformVert or MDeformWeight")
    return found


def read_deform_weights(data: np.ndarray, vertex_count: int) -> DeformWeights:
    """Every vertex-group weight of the one mesh in a .blend file.

    data         : (bytes,) uint8, the whole uncompressed file
    vertex_count : V, the mesh's vertex count (finds its MDeformVert array)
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

    # The few blocks before the dvert array are walked one by one.
    while True:
        code, sdna_index, _old, length, count = _header(data, at, layout)
        if code == b"ENDB":
            return DeformWeights(np.zeros(vertex_count, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))
        if code == b"DATA" and sdna_index == dvert_index and count == vertex_count:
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
    listed = np.flatnonzero(written)
    _check_weight_blocks(words, starts[listed], pointers[listed], counts[listed], weight_index, layout)

    counts = np.where(written, counts, 0)
    total = int(counts.sum())
    # Word of weight j of vertex v: its block's first weight word + j.
    offset = np.repeat(starts + header_words - (np.cumsum(counts) - counts), counts)
    pairs = words[offset + np.arange(total)]
    groups = (pairs & np.uint64(0xFFFFFFFF)).astype(np.int64)
    weights = (pairs >> np.uint64(32)).astype(np.uint32).view(np.float32)
    return DeformWeights(counts, groups, weights)


def _check_weight_blocks(words, starts, pointers, counts, weight_index, layout) -> None:
    """Every expected weight block header is there: DATA, MDeformWeight, the count and the address.

    words  : (W,) uint64, the blocks after the dvert array
    starts : (n,) int64, each listed vertex's header word
    """
    if not starts.size:
        return
    head = words[starts[:, None] + np.arange(layout.header_size // 8)]  # (n, 3 or 4) uint64
    low, high = head & np.uint64(0xFFFFFFFF), head >> np.uint64(32)
    code = low[:, 0]
    old = head[:, 1]
    if layout.large:  # code, SDNAnr | old | len | nr
        sdna, length, count = high[:, 0], head[:, 2], head[:, 3]
    else:  # code, len | old | SDNAnr, nr
        length, sdna, count = high[:, 0], low[:, 2], high[:, 2]
    ok = (
        (code == np.frombuffer(b"DATA", "<u4")[0])
        & (sdna == weight_index)
        & (old == pointers)
        & (count == counts.astype(np.uint64))
        & (length == 8 * counts.astype(np.uint64))
    )
    if not ok.all():
        raise BlendFileLayoutError(f"weight block {int(np.argmin(ok))} is not where its vertex says")
