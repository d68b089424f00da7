"""The one place where numpy arrays cross into and out of Blender.

Every bulk read or write of mesh, pose and shape-key data goes through here,
with ``foreach_get``/``foreach_set`` into preallocated buffers of the exact
dtype Blender stores (float32 for coordinates and weights). It converts arrays
and nothing else: vertex-group weights, which have no bulk accessor, are read
and written by operators/vertex_groups.py.

Matrices: Blender's ``foreach_get('matrix')`` yields each 4x4 column by
column; `read_matrices` returns them row-major, as mathutils prints them.
"""

from __future__ import annotations

import bpy
import numpy as np

from . import compat

__all__ = [
    "read_positions",
    "read_evaluated_positions",
    "read_matrices",
    "read_matrix",
    "new_mesh",
    "write_point_attribute",
    "read_point_attribute",
    "read_corner_vertices",
    "read_face_corners",
    "read_flags",
    "write_flags",
    "write_selection",
    "read_hidden",
    "read_edge_vertices",
    "read_corner_edges",
    "attribute_domain_size",
    "attribute_supported",
    "read_attribute",
    "write_attribute",
    "write_positions",
    "read_corner_normals",
]


def read_positions(mesh: bpy.types.Mesh) -> np.ndarray:
    """(V, 3) float32: the mesh's stored vertex positions (no shape keys, no modifiers)."""
    out = np.empty(len(mesh.vertices) * 3, np.float32)
    if out.size:
        mesh.attributes["position"].data.foreach_get("vector", out)
    return out.reshape(-1, 3)


def write_positions(mesh: bpy.types.Mesh, positions: np.ndarray) -> None:
    """Set the mesh's stored vertex positions, its normals recomputed. positions : (V, 3) float32."""
    buffer = np.ascontiguousarray(positions, np.float32).ravel()
    if buffer.size:
        mesh.attributes["position"].data.foreach_set("vector", buffer)
    mesh.update()  # foreach_set tags nothing: the normals would stay those of the old positions


def read_corner_normals(mesh: bpy.types.Mesh) -> np.ndarray:
    """(C, 3) float32: Blender's normal of each face corner (sharp edges, flat faces, custom normals applied)."""
    out = np.empty(len(mesh.loops) * 3, np.float32)
    if out.size:
        mesh.corner_normals.foreach_get("vector", out)
    return out.reshape(-1, 3)


def read_evaluated_positions(obj: bpy.types.Object, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
    """(V, 3) float32: the object's positions after its whole modifier stack."""
    evaluated = obj.evaluated_get(depsgraph)
    return read_positions(evaluated.data)


def read_evaluated_normals(obj: bpy.types.Object, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
    """(V, 3) float32: the vertex normals of the object's evaluated mesh (custom normals the stack deforms included)."""
    vertices = obj.evaluated_get(depsgraph).data.vertices
    out = np.empty(len(vertices) * 3, np.float32)
    vertices.foreach_get("normal", out)
    return out.reshape(-1, 3)


def read_matrices(collection, attribute: str) -> np.ndarray:
    """(N, 4, 4) float64, row-major: a matrix property of every item of a bpy collection.

    collection : e.g. ``armature_object.pose.bones`` ('matrix') or
                 ``armature.bones`` ('matrix_local')
    """
    n = len(collection)
    buf = np.empty(n * 16, np.float32)
    if n:
        collection.foreach_get(attribute, buf)
    return buf.reshape(n, 4, 4).transpose(0, 2, 1).astype(np.float64)


def read_matrix(matrix) -> np.ndarray:
    """(4, 4) float64 from one mathutils.Matrix."""
    return np.array(matrix, dtype=np.float64)


def read_bbone_joint_matrices(pose_bone: bpy.types.PoseBone, rest: bool) -> np.ndarray:
    """(n + 1, 4, 4) float64: ``pose_bone.bbone_segment_matrix(a, rest=rest)`` for a = 0..n, row-major.

    n is ``pose_bone.bone.bbone_segments``; read from an evaluated armature's
    pose (Blender's B-Bone cache lives there). One call per joint: the API has
    no bulk accessor, and a bone has at most 32 segments.
    """
    count = pose_bone.bone.bbone_segments + 1
    out = np.empty((count, 4, 4), np.float64)
    for a in range(count):
        out[a] = np.array(pose_bone.bbone_segment_matrix(a, rest=rest), dtype=np.float64).reshape(4, 4)
    return out


def new_mesh(name: str, positions: np.ndarray, face_sizes: np.ndarray, corner_verts: np.ndarray) -> bpy.types.Mesh:
    """A new mesh from arrays.

    positions    : (V, 3) float32
    face_sizes   : (F,) int32, corners per face
    corner_verts : (C,) int32, the vertex of each corner, face after face
    """
    positions = np.ascontiguousarray(positions, np.float32).reshape(-1, 3)
    face_sizes = np.ascontiguousarray(face_sizes, np.int32)
    corner_verts = np.ascontiguousarray(corner_verts, np.int32)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(positions.shape[0])
    mesh.loops.add(corner_verts.size)
    mesh.polygons.add(face_sizes.size)
    mesh.attributes["position"].data.foreach_set("vector", positions.ravel())
    mesh.loops.foreach_set("vertex_index", corner_verts)
    starts = np.zeros(face_sizes.size, np.int32)
    np.cumsum(face_sizes[:-1], out=starts[1:])
    mesh.polygons.foreach_set("loop_start", starts)
    mesh.update(calc_edges=True)
    mesh.validate()
    return mesh


def write_point_attribute(mesh: bpy.types.Mesh, name: str, values: np.ndarray, data_type: str = "FLOAT"):
    """Create or replace a POINT attribute. values : (V,) float32 or int32 per data_type."""
    existing = mesh.attributes.get(name)
    if existing is not None:
        compat.remove_attribute(mesh, existing)  # 5.2 would keep its color name
    attribute = mesh.attributes.new(name, data_type, "POINT")
    dtype = np.int32 if data_type == "INT" else np.float32
    attribute.data.foreach_set("value", np.ascontiguousarray(values, dtype))
    return attribute


def read_point_attribute(mesh: bpy.types.Mesh, name: str, dtype=np.float32) -> np.ndarray:
    """(V,) values of a POINT attribute."""
    out = np.empty(len(mesh.vertices), dtype)
    mesh.attributes[name].data.foreach_get("value", out)
    return out


# Shape keys and keyframes (bake, export) --------------------------------------------------------


def read_shape_key_positions(key_block: bpy.types.ShapeKey) -> np.ndarray:
    """(V, 3) float32: one shape key's stored coordinates."""
    out = np.empty(len(key_block.points) * 3, np.float32)
    if out.size:
        key_block.points.foreach_get("co", out)
    return out.reshape(-1, 3)


def write_shape_key_positions(key_block: bpy.types.ShapeKey, positions: np.ndarray) -> None:
    """Overwrite one shape key's coordinates. positions : (V, 3) float32, V = the key's point count."""
    buffer = np.ascontiguousarray(positions, np.float32)
    if buffer.shape != (len(key_block.points), 3):
        raise ValueError(f"positions must be ({len(key_block.points)}, 3), got {buffer.shape}.")
    key_block.points.foreach_set("co", buffer.ravel())


_INTERPOLATION = {
    item.identifier: i for i, item in enumerate(bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items)
}


def write_keyframes(fcurve: bpy.types.FCurve, frames: np.ndarray, values: np.ndarray, interpolation: str) -> None:
    """Append keyframes to an F-Curve in bulk.

    frames        : (N,) float, ascending
    values        : (N,) float
    interpolation : a Keyframe.interpolation identifier, e.g. 'CONSTANT', for every new key
    """
    frames = np.asarray(frames, np.float32).ravel()
    values = np.asarray(values, np.float32).ravel()
    if frames.shape != values.shape:
        raise ValueError(f"frames {frames.shape} and values {values.shape} differ in length.")
    points = fcurve.keyframe_points
    start = len(points)
    points.add(frames.size)
    count = len(points)
    co = np.empty(count * 2, np.float32)
    points.foreach_get("co", co)
    co.reshape(-1, 2)[start:] = np.stack([frames, values], axis=1)
    points.foreach_set("co", co)
    modes = np.empty(count, np.int32)
    points.foreach_get("interpolation", modes)
    modes[start:] = _INTERPOLATION[interpolation]
    points.foreach_set("interpolation", modes)
    # Handles follow the new coordinates.
    for name in ("handle_left", "handle_right"):
        handles = np.empty(count * 2, np.float32)
        points.foreach_get(name, handles)
        handles.reshape(-1, 2)[start:] = np.stack([frames, values], axis=1)
        points.foreach_set(name, handles)
    fcurve.update()


def write_point_vectors(mesh: bpy.types.Mesh, name: str, vectors: np.ndarray):
    """Create or replace a POINT FLOAT_VECTOR attribute. vectors : (V, 3) float32."""
    remove_attribute(mesh, name)
    attribute = mesh.attributes.new(name, "FLOAT_VECTOR", "POINT")
    attribute.data.foreach_set("vector", np.ascontiguousarray(vectors, np.float32).ravel())
    return attribute


def write_point_colors(mesh: bpy.types.Mesh, name: str, colors: np.ndarray):
    """Create or replace a POINT FLOAT_COLOR attribute and make it the shown color. colors : (V, 4) float32."""
    remove_attribute(mesh, name)
    attribute = mesh.color_attributes.new(name, "FLOAT_COLOR", "POINT")
    attribute.data.foreach_set("color", np.ascontiguousarray(colors, np.float32).ravel())
    mesh.color_attributes.active_color = attribute
    return attribute


def remove_attribute(mesh: bpy.types.Mesh, name: str) -> None:
    """Remove an attribute if it exists."""
    existing = mesh.attributes.get(name)
    if existing is not None:
        compat.remove_attribute(mesh, existing)  # 5.2 would keep its color name


# Element flags and topology (selection) ---------------------------------------------------------


def read_flags(collection, name: str) -> np.ndarray:
    """(n,) bool: a boolean property ('select', 'hide') of every vertex, edge or face of a mesh collection."""
    flags = np.zeros(len(collection), bool)
    if flags.size:
        collection.foreach_get(name, flags)
    return flags


def write_flags(collection, name: str, flags: np.ndarray) -> None:
    """Set a boolean property of every element of a mesh collection. flags : (n,) bool.

    Slow for 'select' (one RNA call per element: seconds at 300k); `write_selection` is the fast route.
    """
    collection.foreach_set(name, np.ascontiguousarray(flags, bool))


# domain -> the mesh collection of its elements, for the per-element fallback.
_FLAG_COLLECTIONS = {"POINT": "vertices", "EDGE": "edges", "FACE": "polygons"}


def write_selection(mesh: bpy.types.Mesh, domain: str, flags: np.ndarray) -> None:
    """Select exactly the flagged elements of ``domain`` ('POINT', 'EDGE', 'FACE'). flags : (n,) bool.

    Through the domain's BOOLEAN selection attribute (one memory copy), made
    where missing; through ``foreach_set('select')`` where the attribute API
    refuses (`compat.selection_attribute`). Object Mode data: Edit Mode reads
    it when it is entered.
    """
    collection = getattr(mesh, _FLAG_COLLECTIONS[domain])
    flags = np.ascontiguousarray(flags, bool)
    layer = compat.selection_attribute(mesh, domain, len(collection))
    if layer is not None and (not flags.size or _write_attribute_values(layer, flags)):
        return
    compat.edge_selection_writable(mesh)
    write_flags(collection, "select", flags)


def read_hidden(mesh: bpy.types.Mesh, domain: str) -> np.ndarray:
    """(n,) bool: which elements of ``domain`` ('POINT', 'EDGE', 'FACE') are hidden.

    From the BOOLEAN hide attribute (absent: nothing hidden); ``foreach_get('hide')`` where it is malformed.
    """
    collection = getattr(mesh, _FLAG_COLLECTIONS[domain])
    readable, layer = compat.hidden_attribute(mesh, domain, len(collection))
    if not readable:
        return read_flags(collection, "hide")
    hidden = np.zeros(len(collection), bool)
    if layer is not None and hidden.size:
        layer.data.foreach_get("value", hidden)
    return hidden


def _read_topology(mesh: bpy.types.Mesh, what: str, collection, prop: str, per_element: int) -> np.ndarray:
    """(n * per_element,) int32 from the internal topology attribute, else from the element API (``prop``)."""
    out = np.empty(len(collection) * per_element, np.int32)
    if out.size:
        layer = compat.topology_attribute(mesh, what, len(collection))
        if layer is None or not _read_attribute_values(layer, out):
            collection.foreach_get(prop, out)
    return out


def _write_attribute_values(layer: bpy.types.Attribute, values: np.ndarray) -> bool:
    """``layer.data.foreach_set('value', values)``; False where the attribute refuses it (measured on 5.0.1 only)."""
    try:
        layer.data.foreach_set("value", values)
    except (TypeError, RuntimeError, AttributeError):
        return False
    return True


def _read_attribute_values(layer: bpy.types.Attribute, out: np.ndarray) -> bool:
    """``layer.data.foreach_get('value', out)``; False where the attribute refuses it (measured on 5.0.1 only)."""
    try:
        layer.data.foreach_get("value", out)
    except (TypeError, RuntimeError, AttributeError):
        return False
    return True


def read_edge_vertices(mesh: bpy.types.Mesh) -> np.ndarray:
    """(E, 2) int32: the two vertices of each edge."""
    return _read_topology(mesh, "edge_verts", mesh.edges, "vertices", 2).reshape(-1, 2)


def read_corner_edges(mesh: bpy.types.Mesh) -> np.ndarray:
    """(C,) int32: the edge of each face corner (the edge from it to the face's next corner)."""
    return _read_topology(mesh, "corner_edge", mesh.loops, "edge_index", 1)


# Faces and generic attributes (palette) ---------------------------------------------------------

# data_type -> (foreach property, components per element, numpy dtype)
_ATTRIBUTE_LAYOUT = {
    "FLOAT": ("value", 1, np.float32),
    "INT": ("value", 1, np.int32),
    "BOOLEAN": ("value", 1, bool),
    "FLOAT2": ("vector", 2, np.float32),
    "FLOAT_VECTOR": ("vector", 3, np.float32),
    "FLOAT_COLOR": ("color", 4, np.float32),
    "BYTE_COLOR": ("color", 4, np.float32),
}


def read_corner_vertices(mesh: bpy.types.Mesh) -> np.ndarray:
    """(C,) int32: the vertex of each face corner (``mesh.loops[c].vertex_index``)."""
    return _read_topology(mesh, "corner_vert", mesh.loops, "vertex_index", 1)


def read_face_corners(mesh: bpy.types.Mesh) -> tuple[np.ndarray, np.ndarray]:
    """The mesh's faces as arrays.

    returns : face_starts (F + 1,) int64, face f's corners are
              ``face_starts[f]:face_starts[f+1]``; corner_verts (C,) int32,
              the vertex of each corner
    """
    face_count = len(mesh.polygons)
    starts = np.empty(face_count, np.int32)
    totals = np.empty(face_count, np.int32)
    if face_count:
        mesh.polygons.foreach_get("loop_start", starts)
        mesh.polygons.foreach_get("loop_total", totals)
    corner_verts = read_corner_vertices(mesh)
    face_starts = np.zeros(face_count + 1, np.int64)
    np.cumsum(totals, out=face_starts[1:])
    # Blender stores face corners contiguously, in face order (face offsets).
    if not np.array_equal(face_starts[:-1], starts) or face_starts[-1] != corner_verts.size:
        raise ValueError(f"mesh '{mesh.name}' has face corners out of face order.")
    return face_starts, corner_verts


def attribute_domain_size(mesh: bpy.types.Mesh, domain: str) -> int:
    """Elements of a mesh attribute domain ('POINT', 'EDGE', 'FACE', 'CORNER')."""
    return {"POINT": len(mesh.vertices), "EDGE": len(mesh.edges), "FACE": len(mesh.polygons), "CORNER": len(mesh.loops)}[
        domain
    ]


def attribute_supported(data_type: str) -> bool:
    """Whether `read_attribute`/`write_attribute` handle this data type."""
    return data_type in _ATTRIBUTE_LAYOUT


def read_attribute(mesh: bpy.types.Mesh, name: str) -> tuple[str, str, np.ndarray]:
    """(domain, data_type, values) of a mesh attribute; values (n,) or (n, c) as in `_ATTRIBUTE_LAYOUT`."""
    attribute = mesh.attributes[name]
    prop, components, dtype = _ATTRIBUTE_LAYOUT[attribute.data_type]
    n = attribute_domain_size(mesh, attribute.domain)
    out = np.empty(n * components, dtype)
    if out.size:
        attribute.data.foreach_get(prop, out)
    return attribute.domain, attribute.data_type, out.reshape(n, components) if components > 1 else out


def write_attribute(mesh: bpy.types.Mesh, name: str, domain: str, data_type: str, values: np.ndarray):
    """Create or replace a mesh attribute of any domain.

    values : (n,) or (n, c), n the domain size, c the components of data_type
             (4 for colors: linear RGBA floats), dtype as in `_ATTRIBUTE_LAYOUT`
    """
    prop, components, dtype = _ATTRIBUTE_LAYOUT[data_type]
    n = attribute_domain_size(mesh, domain)
    buffer = np.ascontiguousarray(values, dtype)
    if buffer.size != n * components:
        raise ValueError(f"attribute '{name}' needs {n} x {components} values, got shape {buffer.shape}.")
    existing = mesh.attributes.get(name)
    if existing is not None:
        compat.remove_attribute(mesh, existing)  # 5.2 would keep its color name
    attribute = mesh.attributes.new(name, data_type, domain)
    if buffer.size:
        attribute.data.foreach_set(prop, buffer.ravel())
    return attribute


