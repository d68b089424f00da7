"""The SKINNED export's engine side (vblend_addon/gltf_skin.py): GLB chunks, the split into draw calls, glTF skinning."""

import json
import struct

import numpy as np
import pytest

from vblend_addon.errors import OutputPathError
from vblend_addon.gltf_skin import (
    DrawCalls,
    Glb,
    SkinnedGlb,
    encode_weights,
    read_accessor,
    read_glb,
    split_draw_calls,
    write_glb,
)

_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}
_COMPONENTS = {np.dtype(np.float32): 5126, np.dtype(np.uint8): 5121, np.dtype(np.uint16): 5123, np.dtype(np.uint32): 5125}


class _Doc:
    """A hand-written glTF (as Blender's exporter lays it out: one bufferView per accessor)."""

    def __init__(self):
        self.doc = {"asset": {"version": "2.0"}, "accessors": [], "bufferViews": [], "buffers": []}
        self.bin = b""

    def accessor(self, values, normalized=False, type_name=None) -> int:
        values = np.ascontiguousarray(values)
        if values.ndim == 1:
            values = values[:, None]
        self.bin += b"\0" * (-len(self.bin) % 4)
        self.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(self.bin), "byteLength": values.nbytes})
        self.bin += values.tobytes()
        acc = {"bufferView": len(self.doc["bufferViews"]) - 1, "componentType": _COMPONENTS[values.dtype],
               "count": len(values), "type": type_name or _TYPES[values.shape[1]]}
        if normalized:
            acc["normalized"] = True
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def glb(self) -> Glb:
        self.doc["buffers"] = [{"byteLength": len(self.bin)}]
        return Glb(self.doc, self.bin)


def _column_major(m: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(m, np.float32).transpose(0, 2, 1)).reshape(len(m), 16)


def _quaternion_z(angle: float) -> list[float]:
    return [0.0, 0.0, float(np.sin(angle / 2)), float(np.cos(angle / 2))]


def exporter_like() -> Glb:
    """Two joints (a root and a child 1 up), a strip of 4 quads (10 vertices), faces in subsets 0, 0, 1, 1.

    The vertices on y = 2 are shared by both subsets. The exporter's own JOINTS_0/WEIGHTS_0 index
    both joints; an animation turns the child 90 degrees about z over one second; one morph target.
    """
    d = _Doc()
    ys = np.repeat(np.arange(5, dtype=np.float32), 2)
    xs = np.tile(np.array([0.0, 1.0], np.float32), 5)
    positions = np.stack([xs, ys, np.zeros(10, np.float32)], 1)
    quads = [(2 * r, 2 * r + 1, 2 * r + 3, 2 * r + 2) for r in range(4)]
    indices = np.array([i for a, b, c, e in quads for i in (a, b, c, a, c, e)], np.uint16)
    face_subset = np.array([0, 0, 1, 1])
    # The exporter splits vertices by the face attribute: the row y = 2 (vertices 4, 5) twice.
    vertex = list(range(10)) + [4, 5]
    subset = [0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1]
    tri_subset = np.repeat(face_subset, 2)
    remapped = indices.reshape(-1, 3).copy()
    remapped[(tri_subset == 1)[:, None] & np.isin(remapped, (4, 5))] += 6
    attributes = {
        "POSITION": d.accessor(positions[vertex]),
        "JOINTS_0": d.accessor(np.zeros((12, 4), np.uint8)),
        "WEIGHTS_0": d.accessor(np.tile(np.array([1, 0, 0, 0], np.float32), (12, 1))),
        "_VBLEND_VERTEX": d.accessor(np.array(vertex, np.float32)),
        "_VBLEND_SUBSET": d.accessor(np.array(subset, np.float32)),
    }
    target = d.accessor(np.tile(np.array([0.1, 0, 0], np.float32), (12, 1)))
    rest = np.stack([np.eye(4), np.eye(4)])
    rest[1, 1, 3] = 2.0  # the child joint sits at y = 2
    ibm = d.accessor(_column_major(np.linalg.inv(rest)), type_name="MAT4")
    times = d.accessor(np.array([0.0, 1.0], np.float32))
    rotations = d.accessor(np.array([_quaternion_z(0.0), _quaternion_z(np.pi / 2)], np.float32))
    d.doc.update(
        nodes=[
            {"name": "Root", "children": [1]},
            {"name": "Child", "translation": [0, 2, 0]},
            {"name": "Mesh", "mesh": 0, "skin": 0},
            {"name": "Rig", "children": [0, 2]},
        ],
        scenes=[{"nodes": [3]}],
        scene=0,
        meshes=[{"name": "copy", "primitives": [{"attributes": attributes, "indices": d.accessor(remapped.ravel()),
                                                 "targets": [{"POSITION": target}]}],
                 "weights": [0.5], "extras": {"targetNames": ["Wide"]}}],
        skins=[{"joints": [0, 1], "inverseBindMatrices": ibm, "name": "Rig"}],
        animations=[{"name": "Bend", "channels": [{"sampler": 0, "target": {"node": 1, "path": "rotation"}}],
                     "samplers": [{"input": times, "output": rotations, "interpolation": "LINEAR"}]}],
    )
    return d.glb()


def two_draw_calls(quantize="UNORM8") -> tuple[DrawCalls, np.ndarray, np.ndarray]:
    """The stream: rows of subset 0 (vertices 0-5) on Root, subset 1 (4-9) on Child, the shared row half and half.

    Returns the calls and, per (subset, vertex) row, the weights of Root and Child.
    """
    starts = np.array([0, 6, 12])
    vertices = np.array([0, 1, 2, 3, 4, 5, 4, 5, 6, 7, 8, 9])
    root = np.array([1, 1, 1, 1, 0.5, 0.5, 0.5, 0.5, 0, 0, 0, 0])
    child = 1 - root
    # Subset 0's palette is (Root, Child), subset 1's only (Child, Root) in slot order.
    slots_root = np.array([0] * 6 + [1] * 6)
    slots_child = np.array([1] * 6 + [0] * 6)
    weights = encode_weights(np.stack([root, child], 1), quantize)
    joints = np.stack([slots_root, slots_child, np.zeros(12), np.zeros(12)], 1).astype(np.uint8)
    joints[weights == 0] = 0
    calls = DrawCalls((("Root", "Child"), ("Child", "Root")), starts, vertices, joints, weights)
    # What the file carries: the weights as stored (0.5 is 128/255 and 127/255 in UNORM8).
    levels = {np.dtype(np.uint8): 255, np.dtype(np.uint16): 65535}.get(weights.dtype, 1)
    stored = weights.astype(np.float64) / levels
    return calls, stored[:, 0], stored[:, 1]


def test_glb_round_trip_and_refusals():
    glb = exporter_like()
    data = write_glb(glb)
    assert data[:4] == b"glTF" and len(data) % 4 == 0 and struct.unpack_from("<I", data, 8)[0] == len(data)
    back = read_glb(data)
    assert back.document == json.loads(json.dumps(glb.document)) and back.binary[: len(glb.binary)] == glb.binary
    for bad in (b"", b"PK\x03\x04" + b"\0" * 40, data[:30]):
        with pytest.raises(OutputPathError):
            read_glb(bad, "'x.glb'")


def test_weights_sum_exactly_and_quantized_ones_come_back_bit_for_bit():
    rng = np.random.default_rng(0)
    w = rng.random((1000, 4))
    w /= w.sum(axis=1, keepdims=True)
    assert (encode_weights(w, "UNORM8").astype(int).sum(axis=1) == 255).all()
    assert (encode_weights(w, "UNORM16").astype(int).sum(axis=1) == 65535).all()
    assert encode_weights(w, "NONE").dtype == np.float32
    on_levels = np.array([[200, 50, 5, 0], [255, 0, 0, 0], [85, 85, 85, 0]]) / 255.0
    np.testing.assert_array_equal(encode_weights(on_levels.astype(np.float32), "UNORM8"), [[200, 50, 5, 0], [255, 0, 0, 0], [85, 85, 85, 0]])
    assert encode_weights(np.array([[0.7, 0.3]]), "UNORM8").shape == (1, 4)


def test_rows_of_finds_each_subset_copy():
    calls, _root, _child = two_draw_calls()
    rows = calls.rows_of(np.array([0, 1, 1, 0]), np.array([4, 4, 9, 9]), 10)
    np.testing.assert_array_equal(rows, [4, 6, 11, -1])


def test_split_writes_one_mesh_node_and_skin_per_draw_call():
    source = exporter_like()
    calls, _root, _child = two_draw_calls()
    result = split_draw_calls(source, calls, 10, "Strip", "StripMesh")
    doc = result.glb.document
    assert result.joints_per_skin == (2, 2) and result.vertices_written == 12 and result.duplicated == 2
    skinned = [n for n in doc["nodes"] if "skin" in n]
    assert [n["name"] for n in skinned] == ["Strip.0", "Strip.1"]
    assert [m["name"] for m in doc["meshes"]] == ["StripMesh.0", "StripMesh.1"]
    # Each skin: the palette in slot order, sharing the joint nodes, with the matching bind matrices.
    assert [s["joints"] for s in doc["skins"]] == [[0, 1], [1, 0]]
    ibm = [read_accessor(result.glb, s["inverseBindMatrices"]) for s in doc["skins"]]
    np.testing.assert_array_equal(ibm[0][::-1], ibm[1])
    # Skinned nodes are roots; the rig keeps its joints.
    assert doc["nodes"][3]["children"] == [0] and sorted(doc["scenes"][0]["nodes"]) == [2, 3, 4]
    for node in skinned:
        (prim,) = doc["meshes"][node["mesh"]]["primitives"]
        assert "_VBLEND_SUBSET" not in prim["attributes"] and "JOINTS_1" not in prim["attributes"]
        joints_acc = doc["accessors"][prim["attributes"]["JOINTS_0"]]
        weights_acc = doc["accessors"][prim["attributes"]["WEIGHTS_0"]]
        assert joints_acc["componentType"] == 5121 and weights_acc["componentType"] == 5121 and weights_acc["normalized"]
        assert (read_accessor(result.glb, prim["attributes"]["WEIGHTS_0"]).astype(int).sum(axis=1) == 255).all()
        assert len(prim["targets"]) == 1 and "min" in doc["accessors"][prim["targets"][0]["POSITION"]]
        assert doc["accessors"][prim["attributes"]["POSITION"]]["min"] is not None
    # The BIN chunk holds only what is referenced: the exporter's own 12-row JOINTS_0 is gone.
    referenced = {a for m in doc["meshes"] for p in m["primitives"] for a in (*p["attributes"].values(), p["indices"])}
    referenced |= {t["POSITION"] for m in doc["meshes"] for p in m["primitives"] for t in p["targets"]}
    referenced |= {s["inverseBindMatrices"] for s in doc["skins"]}
    referenced |= {a for s in doc["animations"][0]["samplers"] for a in (s["input"], s["output"])}
    assert referenced == set(range(len(doc["accessors"]))) and len(doc["bufferViews"]) == len(doc["accessors"])
    assert doc["buffers"][0]["byteLength"] == len(result.glb.binary) + (-len(result.glb.binary) % 4)


def test_split_refuses_a_vertex_the_stream_has_no_row_for():
    source = exporter_like()
    calls, _root, _child = two_draw_calls()
    shorter = DrawCalls(calls.palettes, np.array([0, 6, 11]), calls.subset_vertices[:11], calls.joints[:11], calls.weights[:11])
    with pytest.raises(OutputPathError, match="Vertex 9 of 'Strip' is drawn in subset 1"):
        split_draw_calls(source, shorter, 10, "Strip", "StripMesh")


def _expected(t: float, root: np.ndarray, child: np.ndarray, morph: float, vertices: np.ndarray) -> np.ndarray:
    """Independent glTF skinning of the strip's ``vertices``: the child turns t * 90 degrees about z around (0, 2, 0)."""
    ys = np.repeat(np.arange(5.0), 2)[vertices]
    xs = np.tile([0.0, 1.0], 5)[vertices]
    p = np.stack([xs + 0.1 * morph, ys, np.zeros(len(vertices))], 1)
    angle = t * np.pi / 2
    c, s = np.cos(angle), np.sin(angle)
    turned = (p - [0, 2, 0]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [0, 2, 0]
    return root[:, None] * p + child[:, None] * turned


@pytest.mark.parametrize("quantize", ["UNORM8", "UNORM16", "NONE"])
def test_skinning_read_back_follows_gltfs_rule(quantize):
    calls, root, child = two_draw_calls(quantize)
    written = split_draw_calls(exporter_like(), calls, 10, "Strip", "StripMesh").glb
    glb = SkinnedGlb(read_glb(write_glb(written)))
    # Part 0 draws vertices 0-5, part 1 vertices 4-9 (in the exporter's order): each vertex's stream row.
    assert sorted(glb.vertex_ids[:6]) == [0, 1, 2, 3, 4, 5] and sorted(glb.vertex_ids[6:]) == [4, 5, 6, 7, 8, 9]
    rows = calls.rows_of(np.repeat([0, 1], 6), glb.vertex_ids, 10)
    glb.use_animations(["Bend"])
    for t in (0.0, 0.25, 1.0, 2.0):
        # Mesh weights 0.5 (not animated); the last key holds after the end.
        expected = _expected(min(t, 1.0), root[rows], child[rows], 0.5, glb.vertex_ids)
        np.testing.assert_allclose(glb.positions_at(t), expected, atol=3e-6)
    glb.use_animations([])
    np.testing.assert_allclose(glb.positions_at(0.5), _expected(0.0, root[rows], child[rows], 0.5, glb.vertex_ids), atol=3e-6)
    with pytest.raises(OutputPathError, match="no animation named 'Walk'"):
        glb.use_animations(["Walk"])
