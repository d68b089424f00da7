"""The GLB format's morph targets written with numpy into the file Blender's glTF exporter wrote for the mesh.

Blender's exporter writing one morph target per baked frame took 204 s and 5 GB
for 838 frames of a 34k-vertex mesh (issue 30). Here it writes the mesh once,
without shape keys, carrying the custom attribute ``_VBLEND_VERTEX`` (the
Blender vertex of each glTF vertex after its splits), and, separately, the
weights animation of a one-triangle stand-in with the same shape keys and
action (operators/verbs/export_morphs.py). `write_morph_glb` then streams the
targets into one GLB: the exporter's mesh (normals, UVs, materials, vertex
splits all Blender's, ``_`` attributes dropped), one target per exported key
with the exporter's own content (POSITION: key minus the base, NORMAL: the
key's corner normals minus the base's, both rounded and Y-up as
io_scene_gltf2's primitive_extract does), the stand-in's weights animation
moved onto the mesh's node, and the mesh's ``extras.targetNames`` and default
``weights``. The BIN chunk is written target by target into the file (the
JSON chunk's room is reserved before it and filled last), so memory holds
one target at a time.

Quantized (``quantize="SHORT"``, KHR_mesh_quantization): each target's
POSITION deltas are normalized SHORT, ``value = c / 32767`` (the extension's
decoding table), scaled by the target's own largest delta ``s``. glTF has no
per-accessor scale; the weight multiplies every attribute of a target, so
``s`` is folded into the weights animation (weight x s) and the mesh's default
weights. The extension's text expects deltas "quantized using the same
transform as the base positions", a node scale; that one scale for all
targets would make every target's step as coarse as the largest motion's.
The encoding is the spec's allowed types only (morph POSITION: SHORT
normalized; NORMAL: SHORT normalized when the delta / s fits [-1, 1], else
FLOAT, as the spec says for large displacements); three.js decodes normalized
morph attributes (BufferAttribute.getX denormalizes) and takes any weight.
A target whose half step s / 65534 would exceed ``max_relative_error`` x the
diagonal stays FLOAT (allowed by the extension too), named in the result.
The scales are also in the mesh's ``extras.vblend_target_scales`` (1 for a FLOAT
target). The base positions stay FLOAT (allowed). ``extensionsUsed`` and
``extensionsRequired`` name the extension when any accessor is quantized.

Letters: V mesh vertices, C face corners, G glTF vertices of a primitive, T targets.
"""

from __future__ import annotations

import copy
import json
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from .errors import OutputPathError
from .gltf_skin import MAX_VERTEX_ID, VERTEX_ATTRIBUTE, Glb, accessor_floats, read_accessor

__all__ = [
    "QUANTIZE_MORPHS",
    "MorphPrimitive",
    "MorphResult",
    "WeightsAnimation",
    "SPLIT_ATTRIBUTE",
    "exporter_normals",
    "hash_normals",
    "key_times_below_frames",
    "normal_split_ids",
    "morph_primitives",
    "to_y_up",
    "weights_animation",
    "write_morph_glb",
]

QUANTIZE_MORPHS = ("NONE", "SHORT")
# A corner attribute that splits vertices where some key's corner normals differ (`normal_split_ids`).
SPLIT_ATTRIBUTE = "_VBLEND_SPLIT"
QUANTIZATION_EXTENSION = "KHR_mesh_quantization"
_FLOAT, _SHORT = 5126, 5122
_SHORT_MAX = 32767.0
_ARRAY_BUFFER = 34962
# io_scene_gltf2's ROUNDING_DIGIT: the exporter rounds normals to 4 decimals.
_NORMAL_DIGITS = 4
# The JSON written per target and primitive is at most this long (two accessors, two bufferViews, the target).
_JSON_PER_TARGET_PRIMITIVE = 1024
_CHUNK = 0x4E4F534A, 0x004E4942  # JSON, BIN


@dataclass(frozen=True)
class MorphPrimitive:
    """One glTF primitive of the exporter's mesh and where its vertices come from.

    vertices     : (G,) int64, the Blender vertex of each glTF vertex (``_VBLEND_VERTEX``)
    corners      : (G,) int64, a Blender face corner of that vertex whose base normal is the glTF vertex's NORMAL
                   (None when the primitive has no NORMAL)
    base_normals : (G, 3) float32, those corners' base normals as `exporter_normals` (base) made them, Z-up
    """

    mesh: int
    primitive: int
    vertices: np.ndarray
    corners: np.ndarray | None
    base_normals: np.ndarray | None = None


@dataclass
class MorphResult:
    """What `write_morph_glb` wrote: per target its scale, and the quantization's worst decode error.

    scales           : (T,) float64, 1 for FLOAT targets (the weight's factor)
    float_targets    : names of targets kept FLOAT under quantization (their step would exceed the bound)
    max_error        : the largest |decoded - exact| POSITION delta component over all targets (0 for FLOAT)
    worst_target     : its target's name, or None
    max_half_step    : the largest half step s / 65534 of a quantized target
    normal_max_error : the largest |decoded - exact| NORMAL delta component
    """

    scales: np.ndarray
    float_targets: list[str] = field(default_factory=list)
    max_error: float = 0.0
    worst_target: str | None = None
    max_half_step: float = 0.0
    normal_max_error: float = 0.0
    bytes_written: int = 0
    diagonal: float = 0.0  # the base's bounding diagonal (set by the caller)


def to_y_up(vectors: np.ndarray) -> np.ndarray:
    """(N, 3) float32 in glTF's Y-up axes: (x, y, z) -> (x, z, -y), as the exporter's zup2yup."""
    out = vectors[:, [0, 2, 1]]
    out[:, 2] *= -1
    return out


def exporter_normals(normals: np.ndarray, base: bool) -> np.ndarray:
    """(C, 3) float32 corner normals as io_scene_gltf2 prepares them (before the delta and the Y-up turn).

    Rounded to 4 decimals; the base's are normalized again; a zero normal becomes +Z.
    """
    out = np.round(np.asarray(normals, np.float32), _NORMAL_DIGITS)
    if base:
        norms = np.sqrt(np.einsum("ij,ij->i", out, out))[:, None]
        np.divide(out, norms, out=out, where=norms != 0)
    zero = (out[:, 0] == 0) & (out[:, 1] == 0) & (out[:, 2] == 0)  # column by column: numpy's row reductions are slow
    out[zero, 2] = 1
    return out


def hash_normals(hashes: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(C,) uint64 ``hashes`` folded with one key's corner normals (C, 3) float32 as `exporter_normals` made them."""
    # + 0 turns -0.0 into 0.0: equal values, which the exporter's unique rows do not tell apart.
    bits = np.ascontiguousarray(normals + np.float32(0), np.float32).view(np.uint32).astype(np.uint64)
    with np.errstate(over="ignore"):
        mixed = bits[:, 0] * np.uint64(0x9E3779B97F4A7C15) ^ bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)
        mixed ^= bits[:, 2] * np.uint64(0x165667B19E3779F9)
        return hashes * np.uint64(0x100000001B3) ^ mixed


def normal_split_ids(corner_vertices: np.ndarray, hashes: np.ndarray) -> np.ndarray:
    """(C,) int32: for each corner, which of its vertex's distinct key-normal sequences it has (0, 1, ...).

    Blender's exporter, writing morph normals, made one glTF vertex per distinct (vertex, base attributes,
    every key's corner normal); this corner attribute gives the exporter of the mesh alone the same splits.
    corner_vertices : (C,) int64; hashes : (C,) uint64 from `hash_normals` over every exported key
    """
    order = np.lexsort((hashes, corner_vertices))
    vertex, value = corner_vertices[order], hashes[order]
    new_vertex = np.concatenate(([True], vertex[1:] != vertex[:-1]))
    new_value = new_vertex | np.concatenate(([True], value[1:] != value[:-1]))
    group = np.cumsum(new_value) - 1
    first_group = np.maximum.accumulate(np.where(new_vertex, group, 0))
    out = np.empty(len(order), np.int32)
    out[order] = group - first_group
    return out


def _column_bounds(values: np.ndarray) -> tuple[list, list]:
    """Per-column min and max of (N, 3) values, one column at a time (numpy's axis-0 reductions are slow)."""
    return [values[:, i].min() for i in range(values.shape[1])], [values[:, i].max() for i in range(values.shape[1])]


def _vertex_ids(glb: Glb, primitive: dict, vertex_count: int, where: str) -> np.ndarray:
    index = primitive.get("attributes", {}).get(VERTEX_ATTRIBUTE)
    if index is None:
        raise OutputPathError(f"Blender's glTF exporter left the {VERTEX_ATTRIBUTE} attribute out of {where}.")
    ids = accessor_floats(glb, index)[:, 0]
    vertices = np.rint(ids).astype(np.int64)
    if vertices.size and (vertices.min() < 0 or vertices.max() >= vertex_count or np.any(vertices != ids)):
        raise OutputPathError(f"Blender's glTF exporter wrote {VERTEX_ATTRIBUTE} values that are no vertex of {where}.")
    return vertices


def _matching_corners(vertices: np.ndarray, normals: np.ndarray, corner_vertices: np.ndarray,
                      corner_normals: np.ndarray, splits: np.ndarray | None = None,
                      corner_splits: np.ndarray | None = None) -> np.ndarray:
    """(G,) int64: for each glTF vertex, the corner of its Blender vertex whose base normal is nearest its NORMAL.

    vertices : (G,) int64; normals : (G, 3) float32, the file's NORMAL (Y-up)
    corner_vertices : (C,) int64; corner_normals : (C, 3) float32, Y-up, as `exporter_normals` (base) made them
    splits, corner_splits : (G,) and (C,) int, `normal_split_ids` as the file and the mesh have them, or None
    One pass per corner slot of the busiest vertex (a few), vectorized over the glTF vertices.
    """
    order = np.argsort(corner_vertices, kind="stable")
    counts = np.bincount(corner_vertices, minlength=int(vertices.max(initial=-1)) + 1)
    starts = np.concatenate(([0], np.cumsum(counts)))
    first, have = starts[vertices], counts[vertices]
    best = np.full(vertices.shape, -1, np.int64)
    best_distance = np.full(vertices.shape, np.inf)
    for slot in range(int(have.max(initial=0))):
        rows = np.nonzero(have > slot)[0]
        corners = order[first[rows] + slot]
        distance = np.abs(corner_normals[corners] - normals[rows]).max(axis=1)
        if splits is not None:
            distance[corner_splits[corners] != splits[rows]] = np.inf
        better = distance < best_distance[rows]
        best[rows[better]] = corners[better]
        best_distance[rows[better]] = distance[better]
    if np.any(best < 0):
        raise OutputPathError("Blender's glTF exporter wrote a vertex that is in no face of the mesh.")
    return best


def morph_primitives(glb: Glb, mesh_index: int, vertex_count: int, corner_vertices: np.ndarray,
                     base_corner_normals: np.ndarray | None, where: str,
                     corner_splits: np.ndarray | None = None) -> list[MorphPrimitive]:
    """Each primitive of the exporter's mesh ``mesh_index`` with its Blender vertices and the corners its normals are.

    corner_vertices     : (C,) int64, the vertex of each Blender face corner
    base_corner_normals : (C, 3) float32, Blender's corner normals of the base (Z-up, as read);
                          None when no target carries NORMAL
    corner_splits       : (C,) int32, the ``_VBLEND_SPLIT`` values the mesh was exported with, or None
    """
    if base_corner_normals is not None:
        base_corner_normals = exporter_normals(base_corner_normals, base=True)
    if vertex_count >= MAX_VERTEX_ID:
        raise OutputPathError(f"{where} has {vertex_count} vertices, more than glTF's FLOAT vertex ids hold exactly.")
    found = []
    base_y_up = None if base_corner_normals is None else to_y_up(base_corner_normals)
    for p, primitive in enumerate(glb.document["meshes"][mesh_index]["primitives"]):
        vertices = _vertex_ids(glb, primitive, vertex_count, where)
        normal = primitive.get("attributes", {}).get("NORMAL")
        corners = None
        if normal is not None and base_y_up is not None:
            split = primitive["attributes"].get(SPLIT_ATTRIBUTE)
            splits = None
            if corner_splits is not None:
                if split is None:
                    raise OutputPathError(f"Blender's glTF exporter left the {SPLIT_ATTRIBUTE} attribute out of {where}.")
                splits = np.rint(accessor_floats(glb, split)[:, 0]).astype(np.int64)
            corners = _matching_corners(vertices, accessor_floats(glb, normal).astype(np.float32),
                                        corner_vertices.astype(np.int64), base_y_up, splits, corner_splits)
        base_normals = None if corners is None else base_corner_normals[corners]
        found.append(MorphPrimitive(mesh_index, p, vertices, corners, base_normals))
    return found


# Writing ----------------------------------------------------------------------------------------------


class _Stream:
    """The BIN chunk written into an open file from ``start``, with the bufferViews and accessors that describe it."""

    def __init__(self, handle, start: int, views: list[dict], accessors: list[dict]):
        self.handle, self.start, self.length = handle, start, 0
        self.views, self.accessors = views, accessors
        handle.seek(start)

    def view(self, data, stride: int | None = None, target: int | None = None) -> int:
        pad = -self.length % 4
        if pad:
            self.handle.write(b"\0" * pad)
            self.length += pad
        data = memoryview(data).cast("B")
        view = {"buffer": 0, "byteOffset": self.length, "byteLength": len(data)}
        if stride is not None:
            view["byteStride"] = stride
        if target is not None:
            view["target"] = target
        self.handle.write(data)
        self.length += len(data)
        self.views.append(view)
        return len(self.views) - 1

    def accessor(self, view: int, component: int, count: int, type_name: str, **extra) -> int:
        self.accessors.append({"bufferView": view, "componentType": component, "count": count, "type": type_name, **extra})
        return len(self.accessors) - 1

    def floats(self, values: np.ndarray, bounds: bool = False, target: int | None = _ARRAY_BUFFER) -> int:
        """A FLOAT accessor of ``values`` (N, 3) or (N,)."""
        values = np.ascontiguousarray(values, "<f4")
        extra = {}
        if bounds and values.shape[0]:
            low, high = _column_bounds(values)
            extra = {"min": [float(x) for x in low], "max": [float(x) for x in high]}
        type_name = "VEC3" if values.ndim == 2 else "SCALAR"
        return self.accessor(self.view(values, target=target), _FLOAT, int(values.shape[0]), type_name, **extra)

    def shorts(self, codes: np.ndarray, bounds: bool = False) -> int:
        """A normalized SHORT VEC3 accessor of ``codes`` (N, 3) int16, 4-byte aligned elements (stride 8)."""
        padded = np.zeros((codes.shape[0], 4), "<i2")
        padded[:, :3] = codes
        extra = {"normalized": True}
        if bounds and codes.shape[0]:
            low, high = _column_bounds(codes)
            extra |= {"min": [int(x) for x in low], "max": [int(x) for x in high]}
        return self.accessor(self.view(padded, stride=8, target=_ARRAY_BUFFER), _SHORT, int(codes.shape[0]), "VEC3", **extra)


def _quantized(values: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(codes (N, 3) int16, decoded (N, 3) float64): c = round(v / s * 32767), decoded c / 32767 * s."""
    codes = np.clip(np.rint(values.astype(np.float64) / scale * _SHORT_MAX), -_SHORT_MAX, _SHORT_MAX).astype(np.int16)
    return codes, codes / _SHORT_MAX * scale


def _carried(base: Glb, dropped: set[int]) -> tuple[dict, list[tuple[int, int]]]:
    """The exporter's document without the accessors ``dropped`` (and bufferViews only they used), renumbered.

    Returns (document, [(byteOffset, byteLength)] of each kept bufferView in the old BIN, in the new order).
    """
    doc = copy.deepcopy(base.document)
    accessors = doc.get("accessors", [])
    keep = [i for i in range(len(accessors)) if i not in dropped]
    new_accessor = {old: new for new, old in enumerate(keep)}
    used_views: set[int] = set()
    for i in keep:
        acc = accessors[i]
        if "bufferView" in acc:
            used_views.add(acc["bufferView"])
        for part in ("indices", "values"):
            if part in acc.get("sparse", {}):
                used_views.add(acc["sparse"][part]["bufferView"])
    for image in doc.get("images", []):
        if "bufferView" in image:
            used_views.add(image["bufferView"])
    views = doc.get("bufferViews", [])
    kept_views = sorted(used_views)
    new_view = {old: new for new, old in enumerate(kept_views)}
    doc["accessors"] = [accessors[i] for i in keep]
    for acc in doc["accessors"]:
        if "bufferView" in acc:
            acc["bufferView"] = new_view[acc["bufferView"]]
        for part in ("indices", "values"):
            if part in acc.get("sparse", {}):
                acc["sparse"][part]["bufferView"] = new_view[acc["sparse"][part]["bufferView"]]
    for image in doc.get("images", []):
        if "bufferView" in image:
            image["bufferView"] = new_view[image["bufferView"]]
    spans = [(views[v].get("byteOffset", 0), views[v]["byteLength"]) for v in kept_views]
    doc["bufferViews"] = [dict(views[v]) for v in kept_views]
    for mesh in doc.get("meshes", []):
        for primitive in mesh.get("primitives", []):
            primitive["attributes"] = {
                name: new_accessor[i] for name, i in primitive.get("attributes", {}).items() if i not in dropped
            }
            if "indices" in primitive:
                primitive["indices"] = new_accessor[primitive["indices"]]
            for target in primitive.get("targets", []):
                for name in list(target):
                    target[name] = new_accessor[target[name]]
    for animation in doc.get("animations", []):
        for sampler in animation.get("samplers", []):
            sampler["input"], sampler["output"] = new_accessor[sampler["input"]], new_accessor[sampler["output"]]
    for skin in doc.get("skins", []):
        if "inverseBindMatrices" in skin:
            skin["inverseBindMatrices"] = new_accessor[skin["inverseBindMatrices"]]
    return doc, spans


@dataclass(frozen=True)
class WeightsAnimation:
    """The stand-in's weights animation (each glTF animation whose channel sets its mesh node's weights).

    animations : [(name, interpolation, times (K,) float32, weights (K, T) float32)]
    names      : T target names (the stand-in's ``extras.targetNames``)
    defaults   : (T,) float, the stand-in mesh's default ``weights`` (None: none written)
    """

    animations: list[tuple[str | None, str, np.ndarray, np.ndarray]]
    names: list[str]
    defaults: list[float] | None


def key_times_below_frames(times: np.ndarray, fps: float, written_fps: float | None = None) -> np.ndarray:
    """(K,) float32: each key time at a whole frame as frame / fps, the largest float32 strictly below it (0 stays 0).

    times       : (K,) float32 seconds as written, frame / written_fps rounded to the nearest float32: above the
                  frame's time for about half the frames (1/24, 2/24, 4/24 ...), where a player seeking to
                  frame / fps (three.js's ``mixer.setTime``, a fixed-step loop) found the STEP key not yet
                  started and showed the frame before
    fps         : the rate the frames play at (Blender's: render.fps / render.fps_base)
    written_fps : the rate the times were written at (None: ``fps``). Blender's exporter writes frame /
                  (fps * fps_base), not frame * fps_base / fps: at 29.97 (30 / 1.001) 0.2% fast, at 24 with base 2
                  four times too fast
    A time at no whole frame is scaled by written_fps / fps (kept when they are equal).
    """
    written = fps if written_fps is None else written_fps
    times = np.asarray(times, np.float32)
    frames = np.round(times.astype(np.float64) * written)
    whole = (np.abs(times - frames / written) <= np.spacing(times)) & (frames > 0)  # rounded to nearest: half a step
    exact = frames / fps
    nearest = exact.astype(np.float32)
    below = np.where(nearest < exact, nearest, np.nextafter(nearest, np.float32(-np.inf)))
    other = times if written == fps else (times.astype(np.float64) * (written / fps)).astype(np.float32)
    return np.where(whole, below, other).astype(np.float32)


def weights_animation(glb: Glb, fps: float | None = None, written_fps: float | None = None) -> WeightsAnimation:
    """The weights animations and target names of the stand-in's GLB (one mesh node with morph targets).

    fps, written_fps: the scene's frame rate and the one the exporter timed the keys by: the key times become
    `key_times_below_frames` (fps None: kept as the file has them).
    """
    doc = glb.document
    nodes = [i for i, n in enumerate(doc.get("nodes", [])) if "mesh" in n]
    if len(nodes) != 1:
        raise OutputPathError(f"Blender's glTF exporter wrote {len(nodes)} mesh nodes for the weights animation, not one.")
    mesh = doc["meshes"][doc["nodes"][nodes[0]]["mesh"]]
    names = list((mesh.get("extras") or {}).get("targetNames", []))
    found = []
    for animation in doc.get("animations", []):
        for channel in animation.get("channels", []):
            if channel.get("target", {}).get("node") != nodes[0] or channel["target"].get("path") != "weights":
                continue
            sampler = animation["samplers"][channel["sampler"]]
            times = read_accessor(glb, sampler["input"])[:, 0].astype(np.float32)
            if fps is not None:
                times = key_times_below_frames(times, fps, written_fps)
            weights = accessor_floats(glb, sampler["output"]).astype(np.float32).reshape(-1, max(len(names), 1))
            found.append((animation.get("name"), sampler.get("interpolation", "LINEAR"), times, weights))
    return WeightsAnimation(found, names, mesh.get("weights"))


def write_morph_glb(
    handle,
    base: Glb,
    node_name: str,
    mesh_name: str,
    primitives: list[MorphPrimitive],
    animation: WeightsAnimation,
    targets: Iterable[tuple[np.ndarray, np.ndarray | None]],
    quantize: str = "NONE",
    max_error: float = np.inf,
) -> MorphResult:
    """Write the GLB into ``handle`` (a new binary file opened for writing and seeking).

    base       : the exporter's GLB of the mesh (no targets, ``_VBLEND_VERTEX`` on every primitive)
    node_name, mesh_name : the names the file gives the mesh's node and mesh (the object's and its mesh's)
    primitives : `morph_primitives` of its mesh
    animation  : `weights_animation` of the stand-in: the T target names, in order, and their weights
    targets    : T pairs, in the names' order: (position deltas (V, 3) float32, key minus base, Z-up; Blender's corner
                 normals of the key (C, 3) float32, Z-up, or None: no NORMAL targets), consumed one at a time
    quantize   : "NONE" (FLOAT deltas) or "SHORT" (module docstring)
    max_error  : SHORT: the largest half step a quantized target may have (else it stays FLOAT)
    """
    if quantize not in QUANTIZE_MORPHS:
        raise ValueError(f"quantize must be one of {QUANTIZE_MORPHS}, got {quantize!r}.")
    names = animation.names
    dropped = {
        i
        for mesh in base.document.get("meshes", [])
        for primitive in mesh.get("primitives", [])
        for name, i in primitive.get("attributes", {}).items()
        if name.startswith("_")
    }
    doc, spans = _carried(base, dropped)
    mesh_index = primitives[0].mesh if primitives else 0
    node = next(n for n in doc["nodes"] if n.get("mesh") == mesh_index)
    node["name"] = node_name
    mesh = doc["meshes"][mesh_index]
    mesh["name"] = mesh_name
    with_normals = all(p.corners is not None for p in primitives)
    # Room for the JSON chunk: the document now, the names with their default weights and scales (at most 64
    # characters each), the animations, and each target's accessors and bufferViews.
    reserve = (
        len(json.dumps(doc)) + 4096 + len(json.dumps(names)) + 64 * len(names) + 1024 * len(animation.animations)
        + len(names) * len(primitives) * _JSON_PER_TARGET_PRIMITIVE
    )
    reserve += -reserve % 4
    carried_views, carried_accessors = doc["bufferViews"], doc["accessors"]
    doc["bufferViews"], doc["accessors"] = [], []  # refilled in order: the carried ones first
    stream = _Stream(handle, 12 + 8 + reserve + 8, doc["bufferViews"], doc["accessors"])
    binary = memoryview(base.binary)
    for (offset, length), view in zip(spans, carried_views, strict=True):
        stream.view(binary[offset : offset + length], view.get("byteStride"), view.get("target"))
        stream.views[-1].update({k: v for k, v in view.items() if k not in ("byteOffset", "byteLength", "buffer")})
    stream.accessors.extend(carried_accessors)

    result = MorphResult(scales=np.ones(len(names)))
    for p in primitives:
        doc["meshes"][p.mesh]["primitives"][p.primitive]["targets"] = []
    count = 0
    for t, (positions, normals) in enumerate(targets):
        count += 1
        if t >= len(names):
            raise OutputPathError(f"vblend was given more morph targets than the {len(names)} the exporter named.")
        deltas = to_y_up(np.nan_to_num(positions.astype(np.float32, copy=False)))
        gathered = [deltas[p.vertices] for p in primitives]
        scale = max((float(np.abs(g).max(initial=0.0)) for g in gathered), default=0.0)
        quantized = quantize == "SHORT" and scale / (2 * _SHORT_MAX) <= max_error
        if quantize == "SHORT" and not quantized:
            result.float_targets.append(names[t])
        if quantized:  # its own half step: 0 for a target that moves nothing (stored with scale 1, all codes 0)
            result.max_half_step = max(result.max_half_step, scale / (2 * _SHORT_MAX))
        scale = scale if quantized and scale > 0 else 1.0
        result.scales[t] = scale
        for p, values in zip(primitives, gathered, strict=True):
            target = {}
            if quantized:
                codes, decoded = _quantized(values, scale)
                error = float(np.abs(decoded - values).max(initial=0.0))
                if error > result.max_error or result.worst_target is None:
                    result.max_error, result.worst_target = max(error, result.max_error), names[t]
                target["POSITION"] = stream.shorts(codes, bounds=True)
            else:
                target["POSITION"] = stream.floats(values, bounds=True)
            if normals is not None and with_normals:
                n = to_y_up(exporter_normals(normals[p.corners], base=False) - p.base_normals)
                if quantized:
                    scaled = n.astype(np.float64) / scale
                    if np.abs(scaled).max(initial=0.0) <= 1.0:
                        codes, decoded = _quantized(scaled, 1.0)
                        error = float(np.abs(decoded * scale - n).max(initial=0.0))
                        result.normal_max_error = max(result.normal_max_error, error)
                        target["NORMAL"] = stream.shorts(codes)
                    else:
                        target["NORMAL"] = stream.floats(scaled.astype(np.float32))
                else:
                    target["NORMAL"] = stream.floats(n)
            doc["meshes"][p.mesh]["primitives"][p.primitive]["targets"].append(target)
    if count != len(names):
        raise OutputPathError(f"vblend wrote {count} morph targets where the exporter named {len(names)}.")

    # The weights animations, onto the mesh's node; a quantized target's weights carry its scale.
    node_index = doc["nodes"].index(node)
    scales = result.scales.astype(np.float32)
    for name, interpolation, times, weights in animation.animations:
        entry = {
            "channels": [{"sampler": 0, "target": {"node": node_index, "path": "weights"}}],
            "samplers": [{
                "input": stream.floats(times, target=None),
                "interpolation": interpolation,
                "output": stream.floats((weights * scales).ravel(), target=None),
            }],
        }
        time_accessor = stream.accessors[entry["samplers"][0]["input"]]
        if times.size:
            time_accessor["min"], time_accessor["max"] = [float(times.min())], [float(times.max())]
        if name is not None:
            entry["name"] = name
        doc.setdefault("animations", []).append(entry)
    if names:
        mesh.setdefault("extras", {})["targetNames"] = names
        if animation.defaults is not None:
            mesh["weights"] = [float(w) * float(s) for w, s in zip(animation.defaults, result.scales, strict=True)]
    if quantize == "SHORT" and names:
        # Each target's scale, for readers that decode a target without its animation (the weights carry it).
        mesh.setdefault("extras", {})["vblend_target_scales"] = [float(x) for x in result.scales]
    if quantize == "SHORT" and len(result.float_targets) < len(names):
        for key in ("extensionsUsed", "extensionsRequired"):
            doc[key] = sorted(set(doc.get(key, [])) | {QUANTIZATION_EXTENSION})

    pad = -stream.length % 4
    handle.write(b"\0" * pad)
    bin_length = stream.length + pad
    doc["buffers"] = [{"byteLength": bin_length}]
    text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    if len(text) > reserve:
        raise OutputPathError(f"vblend's GLB writer reserved {reserve} bytes for the JSON chunk, {len(text)} needed.")
    text += b" " * (reserve - len(text))
    total = 12 + 8 + reserve + 8 + bin_length
    handle.seek(0)
    handle.write(b"glTF" + struct.pack("<II", 2, total))
    handle.write(struct.pack("<II", reserve, _CHUNK[0]) + text)
    handle.write(struct.pack("<II", bin_length, _CHUNK[1]))
    result.bytes_written = total
    return result
