"""The SKINNED export's glTF side: split a GLB's skinned mesh into draw calls, and skin a GLB back.

Blender's glTF exporter writes the mesh (positions, normals, UVs, materials,
shape keys as morph targets), the skeleton and its animations. `split_draw_calls`
keeps all of that and rewrites only what vblend owns: the one skinned mesh
becomes one mesh, node and skin per palette subset (draw call); each skin's
``joints`` are the subset's palette in slot order with the matching
``inverseBindMatrices`` (the joint nodes are shared), ``JOINTS_0`` holds
subset-local slots as UNSIGNED_BYTE and ``WEIGHTS_0`` the capped stream
(`encode_weights`).

The exporter is given two custom vertex attributes (glTF's ``_`` prefix):
``_VBLEND_VERTEX``, the Blender vertex of each glTF vertex, and
``_VBLEND_SUBSET``, its face's subset (a face attribute, so the exporter
splits vertices at subset borders). ``_VBLEND_VERTEX`` stays in the file
(FLOAT, exact below 2**24), so a reader can tell which Blender vertex each
glTF vertex is; ``_VBLEND_SUBSET`` is dropped (the node says it).

`SkinnedGlb` reads a GLB back (accessors, node hierarchy, animation
samplers) and skins it with glTF's rule ``sum w * jointWorld * inverseBind``,
morph targets first: the export's own check.

Letters: V mesh vertices, G glTF vertices of a primitive, E exported rows
(one per subset and mesh vertex), S subsets, L palette slots, T morph targets.
glTF matrices are column-major in the file; here they are (4, 4) row-major,
column vectors (as mathutils).
"""

from __future__ import annotations

import copy
import json
import struct
from dataclasses import dataclass

import numpy as np

from .capping import QUANTIZE_LEVELS, quantize_weights
from .errors import OutputPathError

__all__ = [
    "VERTEX_ATTRIBUTE",
    "SUBSET_ATTRIBUTE",
    "DrawCalls",
    "Glb",
    "SkinnedGlb",
    "encode_weights",
    "read_glb",
    "split_draw_calls",
    "write_glb",
]

VERTEX_ATTRIBUTE = "_VBLEND_VERTEX"
SUBSET_ATTRIBUTE = "_VBLEND_SUBSET"

_JSON_CHUNK = 0x4E4F534A
_BIN_CHUNK = 0x004E4942
_DTYPES = {
    5120: np.int8,
    5121: np.uint8,
    5122: np.int16,
    5123: np.uint16,
    5125: np.uint32,
    5126: np.float32,
}
_COMPONENT_TYPES = {np.dtype(v): k for k, v in _DTYPES.items()}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
# Attributes vblend writes itself (the exporter's are dropped).
_OWNED = ("JOINTS_", "WEIGHTS_", SUBSET_ATTRIBUTE)
# Float32 holds every integer up to here exactly.
MAX_VERTEX_ID = 2**24


@dataclass
class Glb:
    """A GLB file's two chunks: the glTF JSON and the binary buffer."""

    document: dict
    binary: bytes


def read_glb(data: bytes, name: str = "the GLB") -> Glb:
    """Parse GLB bytes; OutputPathError naming ``name`` when they are no glTF 2.0 binary."""
    if len(data) < 20 or data[:4] != b"glTF":
        raise OutputPathError(f"{name} is not a GLB file (no glTF header).")
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2 or length > len(data):
        raise OutputPathError(f"{name} is not a complete glTF 2.0 binary (version {version}, {length} bytes declared).")
    offset, document, binary = 12, None, b""
    while offset + 8 <= length:
        size, kind = struct.unpack_from("<II", data, offset)
        chunk = data[offset + 8 : offset + 8 + size]
        if kind == _JSON_CHUNK:
            try:
                document = json.loads(chunk)
            except ValueError as error:
                raise OutputPathError(f"{name}: its JSON chunk does not parse ({error}).") from None
        elif kind == _BIN_CHUNK:
            binary = bytes(chunk)
        offset += 8 + size
    if not isinstance(document, dict):
        raise OutputPathError(f"{name} has no JSON chunk.")
    return Glb(document, binary)


def write_glb(glb: Glb) -> bytes:
    """GLB bytes: the JSON chunk padded with spaces, the BIN chunk with zeros, both to 4 bytes."""
    text = json.dumps(glb.document, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    binary = glb.binary + b"\0" * (-len(glb.binary) % 4)
    chunks = struct.pack("<II", len(text), _JSON_CHUNK) + text
    if binary:
        chunks += struct.pack("<II", len(binary), _BIN_CHUNK) + binary
    return b"glTF" + struct.pack("<II", 2, 12 + len(chunks)) + chunks


def read_accessor(glb: Glb, index: int) -> np.ndarray:
    """(count, width) array of one accessor in its component type: strided, zero-filled and sparse ones too."""
    acc = glb.document["accessors"][index]
    dtype = np.dtype(_DTYPES[acc["componentType"]]).newbyteorder("<")
    width = _WIDTHS[acc["type"]]
    count = acc["count"]
    if "bufferView" in acc:
        view = glb.document["bufferViews"][acc["bufferView"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        element = dtype.itemsize * width
        stride = view.get("byteStride", element)
        raw = np.frombuffer(glb.binary, np.uint8, count=stride * (count - 1) + element if count else 0, offset=start)
        if stride == element:
            out = raw.view(dtype).reshape(count, width).copy()
        else:
            rows = np.lib.stride_tricks.as_strided(raw, (count, element), (stride, 1))
            out = np.ascontiguousarray(rows).view(dtype).reshape(count, width)
    else:
        out = np.zeros((count, width), dtype)
    sparse = acc.get("sparse")
    if sparse:
        n = sparse["count"]
        ind = sparse["indices"]
        ind_view = glb.document["bufferViews"][ind["bufferView"]]
        positions = np.frombuffer(
            glb.binary, _DTYPES[ind["componentType"]], n, ind_view.get("byteOffset", 0) + ind.get("byteOffset", 0)
        )
        val = sparse["values"]
        val_view = glb.document["bufferViews"][val["bufferView"]]
        values = np.frombuffer(glb.binary, dtype, n * width, val_view.get("byteOffset", 0) + val.get("byteOffset", 0))
        out[positions.astype(np.int64)] = values.reshape(n, width)
    return out


def accessor_floats(glb: Glb, index: int) -> np.ndarray:
    """(count, width) float64 values of an accessor, normalized integers mapped to [0, 1] or [-1, 1]."""
    acc = glb.document["accessors"][index]
    raw = read_accessor(glb, index)
    if not acc.get("normalized"):
        return raw.astype(np.float64)
    top = float(np.iinfo(raw.dtype).max)
    return np.maximum(raw.astype(np.float64) / top, -1.0)


class _BinaryBuilder:
    """A new BIN chunk and its bufferViews and accessors, one bufferView per accessor."""

    def __init__(self):
        self.parts: list[bytes] = []
        self.length = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = -self.length % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.length += pad
        view = {"buffer": 0, "byteOffset": self.length, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.parts.append(data)
        self.length += len(data)
        self.views.append(view)
        return len(self.views) - 1

    def accessor(self, values: np.ndarray, *, normalized: bool = False, target: int | None = None,
                 bounds: bool = False, type_name: str | None = None) -> int:
        """A new accessor of ``values`` (count, width) in their own dtype (little-endian)."""
        values = np.ascontiguousarray(values)
        if values.ndim == 1:
            values = values[:, None]
        dtype = values.dtype.newbyteorder("=")
        acc = {
            "bufferView": self.view(values.astype(dtype.newbyteorder("<"), copy=False).tobytes(), target),
            "componentType": _COMPONENT_TYPES[np.dtype(dtype)],
            "count": int(values.shape[0]),
            "type": type_name or _TYPES[values.shape[1]],
        }
        if normalized:
            acc["normalized"] = True
        if bounds and values.shape[0]:
            acc["min"] = [_number(x) for x in values.min(axis=0)]
            acc["max"] = [_number(x) for x in values.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def binary(self) -> bytes:
        return b"".join(self.parts)


def _number(x) -> float | int:
    return int(x) if np.issubdtype(type(x), np.integer) else float(x)


@dataclass(frozen=True)
class DrawCalls:
    """The capped blend stream as the file carries it, one group of rows per subset (draw call).

    palettes             : S tuples of bone names, slot order (a skin's joints)
    subset_vertex_starts : (S + 1,) int64, subset s has rows ``starts[s]:starts[s+1]``
    subset_vertices      : (E,) int64, the mesh vertex of each row
    joints               : (E, 4) uint8, the subset-local slot of each influence, 0 where its weight is 0
    weights              : (E, 4) uint8 (UNORM8, rows sum to 255), uint16 (UNORM16, 65535) or float32 (NONE)
    """

    palettes: tuple[tuple[str, ...], ...]
    subset_vertex_starts: np.ndarray
    subset_vertices: np.ndarray
    joints: np.ndarray
    weights: np.ndarray

    @property
    def subset_count(self) -> int:
        return len(self.palettes)

    def rows_of(self, subsets: np.ndarray, vertices: np.ndarray, vertex_count: int) -> np.ndarray:
        """(G,) int64 rows of (subset, mesh vertex) pairs; -1 where the stream has no such row."""
        counts = np.diff(self.subset_vertex_starts)
        keys = np.repeat(np.arange(self.subset_count, dtype=np.int64), counts) * vertex_count + self.subset_vertices
        wanted = subsets.astype(np.int64) * vertex_count + vertices.astype(np.int64)
        if keys.size == 0:
            return np.full(wanted.shape, -1, np.int64)
        order = np.argsort(keys, kind="stable")
        at = np.minimum(np.searchsorted(keys[order], wanted), keys.size - 1)
        return np.where(keys[order][at] == wanted, order[at], -1)


def encode_weights(weights: np.ndarray, quantize: str) -> np.ndarray:
    """The stored form of blend weights.

    weights  : (E, K) float, K <= 4, each row summing to 1 (or all 0)
    quantize : "UNORM8", "UNORM16" or "NONE"
    returns  : (E, 4) uint8 / uint16 summing exactly to 255 / 65535 (largest remainder, so weights
               already on those levels come back bit for bit), or float32
    """
    w = np.zeros((weights.shape[0], 4), np.float64)
    w[:, : weights.shape[1]] = weights
    levels = QUANTIZE_LEVELS[quantize]
    if not levels:
        return w.astype(np.float32)
    return quantize_weights(w, levels).astype(np.uint8 if levels == 255 else np.uint16)


@dataclass(frozen=True)
class SplitResult:
    """What `split_draw_calls` wrote: the new GLB and its numbers for the report.

    joints_per_skin  : S ints
    vertices_written : glTF vertices over all parts
    duplicated       : mesh vertices written in more than one part, counted once per extra part
    """

    glb: Glb
    joints_per_skin: tuple[int, ...]
    vertices_written: int
    duplicated: int


def _skinned_node(document: dict) -> int:
    found = [i for i, n in enumerate(document.get("nodes", [])) if "mesh" in n and "skin" in n]
    if len(found) != 1:
        raise OutputPathError(
            f"Blender's glTF exporter wrote {len(found)} skinned mesh nodes, vblend expected exactly one."
        )
    return found[0]


def split_draw_calls(glb: Glb, calls: DrawCalls, vertex_count: int, object_name: str, mesh_name: str) -> SplitResult:
    """Rewrite the exporter's GLB: its one skinned mesh becomes one mesh, node and skin per draw call.

    glb          : the exporter's output, with the ``_VBLEND_VERTEX`` and ``_VBLEND_SUBSET`` attributes
    calls        : the stream per subset
    vertex_count : V, the mesh's vertices (``_VBLEND_VERTEX`` values are below it)
    object_name  : names the parts' nodes (``<object>`` for one draw call, ``<object>.<s>`` for several)
    mesh_name    : names their meshes the same way

    Every other object (materials, images, other accessors, animations) is carried over; the BIN
    chunk is rebuilt from what stays referenced, so the exporter's own JOINTS_0 and WEIGHTS_0 go.
    """
    old = glb.document
    doc = copy.deepcopy(old)
    node_index = _skinned_node(old)
    node = old["nodes"][node_index]
    mesh_index, skin_index = node["mesh"], node["skin"]
    mesh, skin = old["meshes"][mesh_index], old["skins"][skin_index]
    builder = _BinaryBuilder()
    copied: dict[int, int] = {}

    def carry(index: int) -> int:
        """The new index of an old accessor (copied once, densified)."""
        if index not in copied:
            acc = old["accessors"][index]
            values = read_accessor(glb, index)
            bounds = "min" in acc or "max" in acc
            new = builder.accessor(values, normalized=acc.get("normalized", False), bounds=bounds, type_name=acc["type"])
            if "name" in acc:
                builder.accessors[new]["name"] = acc["name"]
            copied[index] = new
        return copied[index]

    joint_of = {old["nodes"][j].get("name"): j for j in skin["joints"]}
    bind = (
        read_accessor(glb, skin["inverseBindMatrices"]).astype(np.float32)
        if "inverseBindMatrices" in skin
        else np.tile(np.eye(4, dtype=np.float32).reshape(1, 16), (len(skin["joints"]), 1))
    )
    bind_row = {j: r for r, j in enumerate(skin["joints"])}

    # Each primitive's triangles by subset, with its gathered vertices.
    parts: list[list[dict]] = [[] for _ in range(calls.subset_count)]
    written = np.zeros(calls.subset_count, np.int64)
    distinct: list[np.ndarray] = [np.zeros(0, np.int64)] * calls.subset_count
    for prim in mesh["primitives"]:
        if prim.get("mode", 4) != 4:
            raise OutputPathError(f"Blender's glTF exporter wrote a primitive of mode {prim.get('mode')} for '{object_name}', not triangles.")
        attrs = prim["attributes"]
        if VERTEX_ATTRIBUTE not in attrs or SUBSET_ATTRIBUTE not in attrs:
            raise OutputPathError(
                f"Blender's glTF exporter left out the attributes {VERTEX_ATTRIBUTE}/{SUBSET_ATTRIBUTE} of '{object_name}'."
            )
        vertex = np.rint(read_accessor(glb, attrs[VERTEX_ATTRIBUTE])[:, 0]).astype(np.int64)
        subset = np.rint(read_accessor(glb, attrs[SUBSET_ATTRIBUTE])[:, 0]).astype(np.int64)
        count = vertex.size
        indices = (
            read_accessor(glb, prim["indices"])[:, 0].astype(np.int64) if "indices" in prim else np.arange(count)
        )
        triangles = indices.reshape(-1, 3)
        tri_subset = subset[triangles[:, 0]]
        if (subset[triangles] != tri_subset[:, None]).any():
            raise OutputPathError(f"A triangle of '{object_name}' spans two subsets in the exporter's output.")
        rows = calls.rows_of(subset, vertex, vertex_count)
        used = np.zeros(count, bool)
        used[indices] = True
        missing = np.flatnonzero(used & (rows < 0))
        if missing.size:
            g = int(missing[0])
            raise OutputPathError(
                f"Vertex {int(vertex[g])} of '{object_name}' is drawn in subset {int(subset[g])}, which the blend "
                "stream has no row for."
            )
        attribute_values = {
            name: read_accessor(glb, a) for name, a in attrs.items() if not name.startswith(_OWNED)
        }
        target_values = [{name: read_accessor(glb, a) for name, a in t.items()} for t in prim.get("targets", [])]
        for s in np.unique(tri_subset):
            tris = triangles[tri_subset == s]
            local, remapped = np.unique(tris.ravel(), return_inverse=True)
            new_attrs = {}
            for name, values in attribute_values.items():
                acc = old["accessors"][attrs[name]]
                new_attrs[name] = builder.accessor(
                    values[local], normalized=acc.get("normalized", False), target=_ARRAY_BUFFER,
                    bounds=name == "POSITION",
                )
            r = rows[local]
            new_attrs["JOINTS_0"] = builder.accessor(calls.joints[r], target=_ARRAY_BUFFER)
            new_attrs["WEIGHTS_0"] = builder.accessor(
                calls.weights[r], normalized=calls.weights.dtype != np.float32, target=_ARRAY_BUFFER
            )
            new_prim = {k: v for k, v in prim.items() if k not in ("attributes", "indices", "targets")}
            new_prim["attributes"] = new_attrs
            index_type = np.uint16 if local.size < 65535 else np.uint32
            new_prim["indices"] = builder.accessor(
                remapped.astype(index_type), target=_ELEMENT_ARRAY_BUFFER
            )
            if target_values:
                new_prim["targets"] = [
                    {name: builder.accessor(v[local], target=_ARRAY_BUFFER, bounds=name == "POSITION") for name, v in t.items()}
                    for t in target_values
                ]
            parts[int(s)].append(new_prim)
            written[int(s)] += local.size
            distinct[int(s)] = np.union1d(distinct[int(s)], vertex[local])

    # Meshes, skins and nodes: the first part takes the original's place, the others are appended.
    kept = [s for s in range(calls.subset_count) if parts[s]]
    if not kept:
        raise OutputPathError(f"Blender's glTF exporter wrote no triangles of '{object_name}'.")
    parent = next((i for i, n in enumerate(old["nodes"]) if node_index in n.get("children", [])), None)
    new_nodes = []
    joints_per_skin = []
    for k, s in enumerate(kept):
        suffix = "" if len(kept) == 1 else f".{s}"
        new_mesh = {key: value for key, value in mesh.items() if key != "primitives"}
        new_mesh["primitives"] = parts[s]
        new_mesh["name"] = mesh_name + suffix
        missing = [name for name in calls.palettes[s] if name not in joint_of]
        if missing:
            raise OutputPathError(f"Blender's glTF exporter wrote no joint for bone '{missing[0]}' of '{object_name}'.")
        joints = [joint_of[name] for name in calls.palettes[s]]
        new_skin = {key: value for key, value in skin.items() if key not in ("joints", "inverseBindMatrices")}
        new_skin["joints"] = joints
        new_skin["inverseBindMatrices"] = builder.accessor(bind[[bind_row[j] for j in joints]], type_name="MAT4")
        new_skin["name"] = skin.get("name", object_name) + suffix
        joints_per_skin.append(len(joints))
        new_node = {key: value for key, value in node.items() if key not in ("mesh", "skin", "children")}
        new_node["name"] = object_name + suffix
        if k == 0:
            doc["meshes"][mesh_index], doc["skins"][skin_index] = new_mesh, new_skin
            new_node.update(mesh=mesh_index, skin=skin_index)
            if "children" in node:
                new_node["children"] = node["children"]
            doc["nodes"][node_index] = new_node
            new_nodes.append(node_index)
        else:
            doc["meshes"].append(new_mesh)
            doc["skins"].append(new_skin)
            new_node.update(mesh=len(doc["meshes"]) - 1, skin=len(doc["skins"]) - 1)
            doc["nodes"].append(new_node)
            new_nodes.append(len(doc["nodes"]) - 1)
    # Every part is a root node: glTF ignores a skinned node's parents (the validator warns otherwise).
    extra = new_nodes[1:]
    root = node_index
    while (up := next((i for i, n in enumerate(old["nodes"]) if root in n.get("children", [])), None)) is not None:
        root = up
    if parent is not None:
        children = [c for c in doc["nodes"][parent]["children"] if c != node_index]
        if children:
            doc["nodes"][parent]["children"] = children
        else:
            del doc["nodes"][parent]["children"]
    for scene in doc.get("scenes", []):
        if root in scene.get("nodes", []):
            scene["nodes"].extend(new_nodes if parent is not None else extra)

    # Everything else that refers to accessors keeps its data (re-packed).
    for m, other in enumerate(old.get("meshes", [])):
        if m == mesh_index:
            continue
        for prim, new_prim in zip(other["primitives"], doc["meshes"][m]["primitives"], strict=True):
            new_prim["attributes"] = {k: carry(a) for k, a in prim["attributes"].items()}
            if "indices" in prim:
                new_prim["indices"] = carry(prim["indices"])
            if "targets" in prim:
                new_prim["targets"] = [{k: carry(a) for k, a in t.items()} for t in prim["targets"]]
    for i, other in enumerate(old.get("skins", [])):
        if i != skin_index and "inverseBindMatrices" in other:
            doc["skins"][i]["inverseBindMatrices"] = carry(other["inverseBindMatrices"])
    for a, animation in enumerate(old.get("animations", [])):
        new_animation = doc["animations"][a]
        for sampler, new_sampler in zip(animation["samplers"], new_animation["samplers"], strict=True):
            new_sampler["input"], new_sampler["output"] = carry(sampler["input"]), carry(sampler["output"])
        # Morph weights animated on the original node drive every part.
        for channel in animation["channels"]:
            target = channel["target"]
            if target.get("node") == node_index and target.get("path") == "weights":
                for n in extra:
                    new_animation["channels"].append({"sampler": channel["sampler"], "target": {"node": n, "path": "weights"}})
    for i, image in enumerate(old.get("images", [])):
        if "bufferView" in image:
            view = old["bufferViews"][image["bufferView"]]
            start = view.get("byteOffset", 0)
            doc["images"][i]["bufferView"] = builder.view(glb.binary[start : start + view["byteLength"]])

    doc["accessors"] = builder.accessors
    doc["bufferViews"] = builder.views
    binary = builder.binary()
    doc["buffers"] = [{"byteLength": len(binary) + (-len(binary) % 4)}]
    duplicated = int(sum(d.size for d in distinct) - np.unique(np.concatenate(distinct)).size)
    return SplitResult(Glb(doc, binary), tuple(joints_per_skin), int(written.sum()), duplicated)


# Reading back: glTF's skinning -------------------------------------------------------------------------------


def _trs_matrix(translation, rotation, scale) -> np.ndarray:
    """(4, 4) float64 from glTF's T, R (x, y, z, w), S."""
    x, y, z, w = (float(c) for c in rotation)
    n = x * x + y * y + z * z + w * w
    s2 = 2.0 / n if n > 0 else 0.0
    r = np.array(
        [
            [1 - s2 * (y * y + z * z), s2 * (x * y - z * w), s2 * (x * z + y * w)],
            [s2 * (x * y + z * w), 1 - s2 * (x * x + z * z), s2 * (y * z - x * w)],
            [s2 * (x * z - y * w), s2 * (y * z + x * w), 1 - s2 * (x * x + y * y)],
        ]
    )
    m = np.eye(4)
    m[:3, :3] = r * np.asarray(scale, np.float64)[None, :]
    m[:3, 3] = translation
    return m


def _column_major(values) -> np.ndarray:
    return np.asarray(values, np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)


def _slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    dot = float(np.dot(a, b))
    if dot < 0:
        b, dot = -b, -dot
    if dot > 0.9995:
        q = a + t * (b - a)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - t) * theta) * a + np.sin(t * theta) * b) / np.sin(theta)
    return q / np.linalg.norm(q)


@dataclass
class _Sampler:
    times: np.ndarray
    values: np.ndarray  # (n, width), or (3n, width) for CUBICSPLINE
    interpolation: str

    def at(self, t: float, rotation: bool) -> np.ndarray:
        times = self.times
        cubic = self.interpolation == "CUBICSPLINE"
        value = (lambda i: self.values[3 * i + 1]) if cubic else (lambda i: self.values[i])
        if t <= times[0] + 1e-9 * max(1.0, abs(times[0])):
            return value(0)
        if t >= times[-1] - 1e-9 * max(1.0, abs(times[-1])):
            return value(len(times) - 1)
        i = int(np.searchsorted(times, t, side="right")) - 1
        span = float(times[i + 1] - times[i])
        u = (t - float(times[i])) / span if span > 0 else 0.0
        if u < 1e-6 or self.interpolation == "STEP":
            return value(i)
        if u > 1 - 1e-6:
            return value(i + 1)
        if cubic:
            p0, m0 = self.values[3 * i + 1], self.values[3 * i + 2] * span
            p1, m1 = self.values[3 * i + 4], self.values[3 * i + 3] * span
            u2, u3 = u * u, u * u * u
            q = (2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u) * m0 + (-2 * u3 + 3 * u2) * p1 + (u3 - u2) * m1
            return q / np.linalg.norm(q) if rotation else q
        if rotation:
            return _slerp(self.values[i], self.values[i + 1], u)
        return (1 - u) * self.values[i] + u * self.values[i + 1]


class SkinnedGlb:
    """A GLB read back for glTF's skinning: its node hierarchy, one animation's samplers, its skinned meshes.

    ``parts`` lists each skinned primitive as (node, vertex ids (G,) int64 from ``_VBLEND_VERTEX``).
    """

    def __init__(self, glb: Glb):
        self.glb = glb
        doc = glb.document
        self.nodes = doc.get("nodes", [])
        self.parent = np.full(len(self.nodes), -1, np.int64)
        for i, n in enumerate(self.nodes):
            for c in n.get("children", []):
                self.parent[c] = i
        self._order = self._topological()
        self._prims = []  # (node, skin joints, bind (J,4,4), joints (G,4), weights (G,4), base (G,3), targets (T,G,3), vertex ids)
        for i, n in enumerate(self.nodes):
            if "mesh" not in n or "skin" not in n:
                continue
            skin = doc["skins"][n["skin"]]
            joints = np.array(skin["joints"], np.int64)
            if "inverseBindMatrices" in skin:
                bind = _column_major(read_accessor(glb, skin["inverseBindMatrices"]))
            else:
                bind = np.tile(np.eye(4), (joints.size, 1, 1))
            for prim in doc["meshes"][n["mesh"]]["primitives"]:
                a = prim["attributes"]
                if VERTEX_ATTRIBUTE not in a:
                    raise OutputPathError(f"Skinned node '{n.get('name', i)}' has no {VERTEX_ATTRIBUTE} attribute.")
                targets = [accessor_floats(glb, t["POSITION"]) if "POSITION" in t else None for t in prim.get("targets", [])]
                base = accessor_floats(glb, a["POSITION"])
                self._prims.append(
                    (
                        i,
                        joints,
                        bind,
                        read_accessor(glb, a["JOINTS_0"]).astype(np.int64),
                        accessor_floats(glb, a["WEIGHTS_0"]),
                        base,
                        np.stack([t if t is not None else np.zeros_like(base) for t in targets]) if targets else None,
                        np.rint(read_accessor(glb, a[VERTEX_ATTRIBUTE])[:, 0]).astype(np.int64),
                    )
                )
        self.vertex_ids = (
            np.concatenate([p[7] for p in self._prims]) if self._prims else np.zeros(0, np.int64)
        )
        self._samplers: dict[tuple[int, str], _Sampler] = {}

    def _topological(self) -> list[int]:
        order, seen = [], np.zeros(len(self.nodes), bool)
        stack = [i for i in range(len(self.nodes)) if self.parent[i] < 0][::-1]
        while stack:
            i = stack.pop()
            if seen[i]:
                continue
            seen[i] = True
            order.append(i)
            stack.extend(self.nodes[i].get("children", [])[::-1])
        return order

    def animation_names(self) -> list[str]:
        return [a.get("name", "") for a in self.glb.document.get("animations", [])]

    def use_animations(self, names: list[str]) -> None:
        """Play the animations of these names together (none: the nodes' own TRS and weights)."""
        self._samplers = {}
        animations = self.glb.document.get("animations", [])
        for name in names:
            found = [a for a in animations if a.get("name") == name]
            if not found:
                raise OutputPathError(f"The GLB has no animation named '{name}' (it has {self.animation_names()}).")
            for channel in found[0]["channels"]:
                target = channel["target"]
                if "node" not in target:
                    continue
                sampler = found[0]["samplers"][channel["sampler"]]
                self._samplers[(target["node"], target["path"])] = _Sampler(
                    accessor_floats(self.glb, sampler["input"])[:, 0],
                    accessor_floats(self.glb, sampler["output"]),
                    sampler.get("interpolation", "LINEAR"),
                )

    def _local(self, i: int, t: float) -> np.ndarray:
        node = self.nodes[i]
        if "matrix" in node and not any((i, p) in self._samplers for p in ("translation", "rotation", "scale")):
            return _column_major(node["matrix"])[0]
        trs = {"translation": node.get("translation", [0, 0, 0]), "rotation": node.get("rotation", [0, 0, 0, 1]),
               "scale": node.get("scale", [1, 1, 1])}
        for path in trs:
            sampler = self._samplers.get((i, path))
            if sampler is not None:
                trs[path] = sampler.at(t, path == "rotation")
        return _trs_matrix(trs["translation"], trs["rotation"], trs["scale"])

    def world_matrices(self, t: float) -> np.ndarray:
        """(nodes, 4, 4) float64 world matrices at time ``t`` seconds."""
        world = np.zeros((len(self.nodes), 4, 4))
        for i in self._order:
            local = self._local(i, t)
            world[i] = local if self.parent[i] < 0 else world[self.parent[i]] @ local
        return world

    def _morph_weights(self, node: int, t: float, count: int) -> np.ndarray:
        sampler = self._samplers.get((node, "weights"))
        if sampler is not None:
            if sampler.interpolation == "CUBICSPLINE":
                values = sampler.values.reshape(len(sampler.times) * 3, count)
            else:
                values = sampler.values.reshape(len(sampler.times), count)
            return _Sampler(sampler.times, values, sampler.interpolation).at(t, False)
        n = self.nodes[node]
        mesh = self.glb.document["meshes"][n["mesh"]]
        return np.asarray(n.get("weights", mesh.get("weights", [0.0] * count)), np.float64)

    def positions_at(self, t: float) -> np.ndarray:
        """(G, 3) float64: every skinned vertex in glTF world space at time ``t``, in ``vertex_ids`` order."""
        world = self.world_matrices(t)
        out = []
        for node, joints, bind, slots, weights, base, targets, _ids in self._prims:
            p = base
            if targets is not None:
                p = base + np.tensordot(self._morph_weights(node, t, targets.shape[0]), targets, axes=1)
            skin = (world[joints] @ bind)[:, :3, :]  # (L, 3, 4): the joint matrices' affine rows
            blended = np.zeros((len(p), 3, 4))
            for k in range(slots.shape[1]):  # one pass per influence slot: (G, 3, 4), not (G, 4, 4, 4)
                blended += weights[:, k, None, None] * skin[slots[:, k]]
            out.append(np.einsum("gij,gj->gi", blended[:, :, :3], p) + blended[:, :, 3])
        return np.concatenate(out) if out else np.zeros((0, 3))
