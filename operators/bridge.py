"""The one place where numpy arrays cross into and out of Blender.

Every bulk read or write of mesh, pose and shape-key data goes through here,
with ``foreach_get``/``foreach_set`` into preallocated buffers of the exact
dtype Blender stores (float32 for coordinates and weights).

Matrices: Blender's ``foreach_get('matrix')`` yields each 4x4 column by
column; `read_matrices` returns them row-major, as mathutils prints them.

Vertex groups have no bulk accessor in the Python API (walking
``vertex.groups`` costs about 1.4 s per 500k vertices). `DeformInputReader`
writes the mesh alone to a temporary .blend file (``bpy.data.libraries.write``)
and parses its deform weights with numpy (`vblend_addon.blend_file`): one pass
per weight, whatever the number of groups (measured at 500k vertices, 4
weights each: about 0.3 s at 64 or 256 groups, against 0.56 s and 2.4 s for
the Geometry Nodes route). Where that route does not apply (linked or
edit-mode meshes, a file laid out otherwise) it falls back to a Geometry Nodes
evaluation: a temporary object sharing the mesh copies each group into a
named float attribute, which then comes back with one ``foreach_get`` per group.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import bpy
import numpy as np

from ..vblend_addon.blend_file import BlendFileLayoutError, DeformWeights, read_deform_weights
from ..vblend_addon.errors import InvalidRigError
from . import compat
from .names import GROUP_REWRITE_NAME, GROUP_SORT_PREFIX, READ_RENAME_PREFIX, TEMP_PREFIX

__all__ = [
    "read_positions",
    "read_evaluated_positions",
    "read_matrices",
    "read_matrix",
    "DeformInputReader",
    "GroupWeightEntries",
    "write_vertex_groups",
    "replace_vertex_groups",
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

_GROUPS_PER_EVALUATION = 32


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


def _weight_reader_node_group(group_names: list[str], prefix: str) -> bpy.types.NodeTree:
    """A Geometry Nodes tree that copies each named vertex group into a float attribute."""
    tree = bpy.data.node_groups.new(TEMP_PREFIX + "_weights", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    group_in = tree.nodes.new("NodeGroupInput")
    group_out = tree.nodes.new("NodeGroupOutput")
    geometry = group_in.outputs[0]
    for i, name in enumerate(group_names):
        read = tree.nodes.new("GeometryNodeInputNamedAttribute")
        read.data_type = "FLOAT"
        read.inputs["Name"].default_value = name
        store = tree.nodes.new("GeometryNodeStoreNamedAttribute")
        store.data_type = "FLOAT"
        store.domain = "POINT"
        store.inputs["Name"].default_value = f"{prefix}{i}"
        tree.links.new(geometry, store.inputs["Geometry"])
        tree.links.new(read.outputs["Attribute"], store.inputs["Value"])
        geometry = store.outputs["Geometry"]
    tree.links.new(geometry, group_out.inputs[0])
    return tree


# Geometry Nodes' Named Attribute resolves some vertex group names to something
# else (measured in bpy 5.0.1): Blender's builtin mesh attributes, even where the
# mesh lacks them (material_index then reads 0), corner-domain attributes (a UV
# map), and internal names with a leading '.', which it cannot read at all. The
# reader renames every group whose name the mesh also has as an attribute (point,
# edge and face ones happen to read right, but a rename costs nothing).
_BUILTIN_MESH_ATTRIBUTES = frozenset(
    {"position", "material_index", "sharp_face", "sharp_edge", ".edge_verts", ".corner_vert", ".corner_edge"}
)


def _shadowed_by_an_attribute(mesh: bpy.types.Mesh, name: str) -> bool:
    return name.startswith(".") or name in _BUILTIN_MESH_ATTRIBUTES or mesh.attributes.get(name) is not None


@contextmanager
def _readable_group_names(obj: bpy.types.Object, group_names: list[str]) -> Iterator[list[str]]:
    """The names to read ``group_names`` by in Geometry Nodes.

    A group an attribute shadows gets a temporary unique name for the
    duration (vertex group names live on the mesh, so the reader's probe sees
    it) and its own name back afterwards, whatever happens.
    """
    mesh = obj.data
    renamed: list[tuple[str, str]] = []
    try:
        readable = []
        for name in group_names:
            group = obj.vertex_groups.get(name)
            if group is None or not _shadowed_by_an_attribute(mesh, name):
                readable.append(name)
                continue
            if obj.library is not None or mesh.library is not None:
                raise InvalidRigError(
                    f"Vertex group '{name}' of '{obj.name}' has the name of a mesh attribute, which Geometry Nodes "
                    "would read instead, and linked data cannot be renamed for the read: make it local first."
                )
            temp = f"{READ_RENAME_PREFIX}{len(renamed)}"
            while obj.vertex_groups.get(temp) is not None or mesh.attributes.get(temp) is not None:
                temp += "_"
            group.name = temp
            renamed.append((temp, name))
            readable.append(temp)
        yield readable
    finally:
        for temp, name in reversed(renamed):
            obj.vertex_groups[temp].name = name


def read_weights_from_blend_file(obj: bpy.types.Object) -> DeformWeights | None:
    """Every vertex-group weight of the mesh, from a temporary .blend file holding only the mesh.

    None where the route does not apply: a linked or overridden mesh (it would
    be written as a reference), edit mode (the edit mesh is not written), or a
    file not laid out as expected. The file lives in a new temporary folder,
    removed before returning; the mesh and the scene are not changed.
    """
    mesh = obj.data
    if mesh.library is not None or mesh.override_library is not None or mesh.is_editmode:
        return None
    try:
        folder = tempfile.mkdtemp(prefix=TEMP_PREFIX + "_weights_")
    except OSError:
        return None  # no usable temporary folder (removed, read-only, full): Geometry Nodes reads the weights
    try:
        path = os.path.join(folder, "mesh.blend")
        bpy.data.libraries.write(path, {mesh}, path_remap="NONE", fake_user=False, compress=False)
        # Mapped, not read: only the pages parsed are loaded (shape keys, also in the file, are skipped).
        data = np.memmap(path, np.uint8, mode="r")
        try:
            weights = read_deform_weights(data, len(mesh.vertices), mesh.name)
        finally:
            del data
    except (OSError, RuntimeError, ValueError, BlendFileLayoutError):
        return None
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    if weights.groups.size and int(weights.groups.max()) >= len(obj.vertex_groups):
        return None  # an index past the groups: Blender ignores it, but this read would need to say so
    return weights


def _scatter_weights(found: DeformWeights, group_rows: np.ndarray, out: np.ndarray, by_group: bool) -> bool:
    """Write each weight of a wanted group into ``out``; False when a vertex lists a group twice.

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


@dataclass(frozen=True, eq=False)
class GroupWeightEntries:
    """Some groups' stored weights, entry by entry, each vertex's in the order Blender lists them.

    vertex_count : V
    vertices     : (N,) int32, each entry's vertex, ascending
    rows         : (N,) int32, each entry's group as its position in the names asked for
    weights      : (N,) float32; 0 for a member with weight 0 (a dense read shows no member)
    """

    vertex_count: int
    vertices: np.ndarray
    rows: np.ndarray
    weights: np.ndarray

    def row(self, row: int) -> np.ndarray:
        """(V,) float32: one group's weights, 0 where a vertex is not in it."""
        out = np.zeros(self.vertex_count, np.float32)
        at = self.rows == row
        out[self.vertices[at]] = self.weights[at]
        return out


class DeformInputReader:
    """Reads what an Armature modifier receives: coordinates after shape keys, and group weights.

    Weights come from `read_weights_from_blend_file`, else from Geometry Nodes. A temporary object shares the mesh (so shape
    keys evaluate exactly as Blender evaluates them; made only when needed)
    and is removed by `close`; use it as a context manager. The mesh itself
    is never written.
    """

    def __init__(self, obj: bpy.types.Object, scene: bpy.types.Scene):
        self._source = obj
        self._scene = scene
        self._probe: bpy.types.Object | None = None
        self._tree: bpy.types.NodeTree | None = None
        self._file_declined = False
        self._stored_positions: np.ndarray | None = None

    def __enter__(self) -> DeformInputReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _ensure_probe(self) -> bpy.types.Object:
        if self._probe is None:
            probe = bpy.data.objects.new(TEMP_PREFIX, self._source.data)
            # Shape-key evaluation reads these object settings.
            probe.show_only_shape_key = self._source.show_only_shape_key
            probe.active_shape_key_index = self._source.active_shape_key_index
            probe.matrix_world = self._source.matrix_world
            self._scene.collection.objects.link(probe)
            self._probe = probe
        return self._probe

    @property
    def has_shape_keys(self) -> bool:
        keys = self._source.data.shape_keys
        return keys is not None and len(keys.key_blocks) > 0

    def _weights_from_file(self) -> DeformWeights | None:
        """The mesh's weights through `read_weights_from_blend_file`; None once that route has not applied.

        Read anew by each call, not kept: holding them would add 40 bytes a
        vertex to every operator's peak for the rare second read.
        """
        if self._file_declined:
            return None
        found = read_weights_from_blend_file(self._source)
        self._file_declined = found is None
        return found

    def _group_rows(self, group_names: list[str]) -> np.ndarray | None:
        """(groups,) int32: each vertex-group index's position in ``group_names`` (-1: not wanted); None on repeats."""
        rows = np.full(len(self._source.vertex_groups), -1, np.int32)
        for position, name in enumerate(group_names):
            group = self._source.vertex_groups.get(name)
            if group is not None:
                if rows[group.index] >= 0:
                    return None
                rows[group.index] = position
        return rows

    def _scattered(self, group_names: list[str], by_group: bool) -> np.ndarray | None:
        """The weights laid out (G, V) or (V, G) from the file route; None where it does not apply."""
        found = self._weights_from_file() if group_names else None
        rows = self._group_rows(group_names) if found is not None else None
        if rows is None:
            return None
        vertex_count = len(self._source.data.vertices)
        shape = (len(group_names), vertex_count) if by_group else (vertex_count, len(group_names))
        out = np.zeros(shape, np.float32)
        return out if _scatter_weights(found, rows, out, by_group) else None

    def read_weight_entries(self, group_names: list[str]) -> GroupWeightEntries | None:
        """The named groups' weights as entries (`GroupWeightEntries`), from the file route; None where it does not apply.

        Costs per weight: no (G, V) array. None, as for the dense reads'
        fallback, when a vertex lists a group twice.
        """
        found = self._weights_from_file() if group_names else None
        rows = self._group_rows(group_names) if found is not None else None
        if rows is None:
            return None
        entry_rows = rows[found.groups]
        keep = entry_rows >= 0
        vertices = found.vertices()[keep]
        entry_rows = entry_rows[keep]
        weights = found.weights[keep]
        # A group listed twice in one vertex: the same (vertex, row) key twice. Keys come sorted by
        # vertex and nearly by row within one, so the stable sort is close to linear.
        keys = vertices.astype(np.int64) * len(group_names) + entry_rows
        keys = np.sort(keys, kind="stable")
        if keys.size > 1 and not (np.diff(keys) != 0).all():
            return None
        return GroupWeightEntries(len(self._source.data.vertices), vertices, entry_rows.astype(np.int32), weights)

    def read_weights(self, group_names: list[str]) -> np.ndarray:
        """(V, G) float32: each named vertex group's weights, 0 where a vertex is not in it."""
        weights = self._scattered(group_names, by_group=False)
        if weights is not None:
            return weights
        return np.ascontiguousarray(self.read_group_weights(group_names).T)

    def read_group_weights(self, group_names: list[str]) -> np.ndarray:
        """(G, V) float32: row g is group g's weights, 0 where a vertex is not in it.

        Blender's own layout for a read: one contiguous row per group, no transpose.
        """
        weights = self._scattered(group_names, by_group=True)
        if weights is not None:
            return weights
        weights = np.zeros((len(group_names), len(self._source.data.vertices)), np.float32)
        for _block in self._node_weight_blocks(group_names, out=weights):
            pass
        return weights

    def group_weight_blocks(self, group_names: list[str], out: np.ndarray | None = None) -> Iterator[np.ndarray]:
        """The groups' weights as consecutive (g, V) float32 blocks of at most `_GROUPS_PER_EVALUATION` rows.

        out : (G, V) float32 or None; given, the blocks are its row slices
              (filled in place), else each block is new (the whole (G, V) is
              never held)
        """
        vertex_count = len(self._source.data.vertices)
        if not group_names or vertex_count == 0:
            return
        found = self._weights_from_file()
        rows = self._group_rows(group_names) if found is not None else None
        first = 0
        if rows is not None:
            for first in range(0, len(group_names), _GROUPS_PER_EVALUATION):
                count = min(_GROUPS_PER_EVALUATION, len(group_names) - first)
                block = np.zeros((count, vertex_count), np.float32)  # contiguous, for the flat scatter
                batch_rows = np.where((rows >= first) & (rows < first + count), rows - first, -1)
                if not _scatter_weights(found, batch_rows, block, by_group=True):
                    break  # a vertex lists a group twice: Geometry Nodes reads these groups as Blender does
                if out is not None:
                    out[first : first + count] = block
                    block = out[first : first + count]
                yield block
            else:
                return
        rest = out[first:] if out is not None else None
        yield from self._node_weight_blocks(group_names[first:], rest)

    def _node_weight_blocks(self, group_names: list[str], out: np.ndarray | None = None) -> Iterator[np.ndarray]:
        """`group_weight_blocks` through Geometry Nodes: one evaluation per `_GROUPS_PER_EVALUATION` groups."""
        vertex_count = len(self._source.data.vertices)
        if not group_names or vertex_count == 0:
            return
        probe = self._ensure_probe()
        prefix = TEMP_PREFIX + "_w"
        # A chain of Store nodes costs more than linearly in its length
        # (measured: 65 groups 0.16 s, 260 groups 3.8 s), so read in batches.
        for first in range(0, len(group_names), _GROUPS_PER_EVALUATION):
            batch = group_names[first : first + _GROUPS_PER_EVALUATION]
            block = out[first : first + len(batch)] if out is not None else np.empty((len(batch), vertex_count), np.float32)
            with _readable_group_names(self._source, batch) as readable:
                self._tree = _weight_reader_node_group(readable, prefix)
                modifier = probe.modifiers.new(TEMP_PREFIX, "NODES")
                modifier.node_group = self._tree
                try:
                    depsgraph = bpy.context.evaluated_depsgraph_get()
                    depsgraph.update()
                    evaluated = probe.evaluated_get(depsgraph).data
                    for i in range(len(batch)):
                        evaluated.attributes[f"{prefix}{i}"].data.foreach_get("value", block[i])
                finally:
                    # Later frame reads only need the shape keys, not this tree.
                    probe.modifiers.remove(modifier)
                    bpy.data.node_groups.remove(self._tree)
                    self._tree = None
            yield block

    def read_input_positions(self, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
        """(V, 3) float32: mesh-local coordinates after shape keys, at the depsgraph's frame.

        Without shape keys: the stored positions, read once per reader and read-only.
        """
        if not self.has_shape_keys:
            # The same on every frame: read once, shared read-only.
            if self._stored_positions is None:
                self._stored_positions = read_positions(self._source.data)
                self._stored_positions.flags.writeable = False
            return self._stored_positions
        if self._probe is None:
            # A probe linked just now is not in the depsgraph yet: evaluate it before reading.
            self._ensure_probe()
            depsgraph.update()
        return read_evaluated_positions(self._probe, depsgraph)

    def close(self) -> None:
        if self._tree is not None:
            bpy.data.node_groups.remove(self._tree)
            self._tree = None
        if self._probe is not None:
            bpy.data.objects.remove(self._probe)
            self._probe = None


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
    return _set_point_attribute(mesh, name, values, data_type)


def _set_point_attribute(mesh, name, values, data_type):
    # Private twin of write_point_attribute, so a rollback never depends on
    # the public entry point it may be undoing.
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


def require_no_temporary_names(obj: bpy.types.Object) -> None:
    """InvalidRigError naming a vertex group or attribute of the user's that has the prefix of vblend's temporary ones.

    vblend's group rewrite makes, renames and removes groups and attributes
    with that prefix: it would take the user's for its own.
    """
    taken = [("vertex group", g.name) for g in obj.vertex_groups if g.name.startswith(TEMP_PREFIX)]
    taken += [("attribute", a.name) for a in obj.data.attributes if a.name.startswith(TEMP_PREFIX)]
    if taken:
        what, name = taken[0]
        raise InvalidRigError(
            f"Mesh '{obj.name}' has a {what} named '{name}': vblend uses names starting with '{TEMP_PREFIX}' "
            "for its temporary groups and attributes while it rewrites groups; rename it first."
        )


def read_zero_weight_members(obj: bpy.types.Object, group_names: list[str]) -> np.ndarray:
    """(V, G) bool: the vertices that belong to each group with a weight of exactly 0.

    A weight read cannot tell them from vertices outside the group, so on a
    temporary copy of the mesh Blender's Levels (offset 1, members only) lifts
    every member of every group to 1; one read of the groups and of the copy's
    tells them apart. The copy is removed; the mesh itself is never written.
    """
    mesh = obj.data
    zero = np.zeros((len(mesh.vertices), len(group_names)), bool)
    if not group_names or not len(mesh.vertices):
        return zero
    copy = mesh.copy()
    probe = bpy.data.objects.new(TEMP_PREFIX + "_members", copy)
    try:
        with bpy.context.temp_override(
            object=probe, active_object=probe, selected_objects=[probe], selected_editable_objects=[probe]
        ):
            bpy.ops.object.vertex_group_levels(group_select_mode="ALL", offset=1.0, gain=1.0)
        with DeformInputReader(obj, bpy.context.scene) as reader:
            weights = reader.read_weights(list(group_names))
        with DeformInputReader(probe, bpy.context.scene) as reader:
            lifted = reader.read_weights(list(group_names))
        zero[:] = (lifted > 0) & (weights == 0)
    finally:
        bpy.data.objects.remove(probe)
        bpy.data.meshes.remove(copy)  # its shape keys go with it
    return zero


def write_vertex_groups(obj: bpy.types.Object, weights: np.ndarray, group_names: list[str]) -> None:
    """Replace all of the object's vertex groups with these, in this order.

    weights     : (V, G) float32; a vertex belongs to group g where its weight is non-zero
    group_names : G names, the new groups in index order

    The Python API can only add one weight value to many vertices per call, so
    each group goes in as a float attribute turned into a vertex group by
    Blender's own Convert Attribute operator (it works with shape keys present).
    Lock flags and the active group survive by name.
    """
    mesh = obj.data
    weights = np.ascontiguousarray(weights, np.float32)
    if weights.shape != (len(mesh.vertices), len(group_names)):
        raise ValueError(f"weights must be ({len(mesh.vertices)}, {len(group_names)}), got {weights.shape}.")
    locked = {g.name for g in obj.vertex_groups if g.lock_weight}
    active = obj.vertex_groups.active.name if obj.vertex_groups.active is not None else None
    active_attribute = mesh.attributes.active.name if mesh.attributes.active is not None else None
    obj.vertex_groups.clear()
    temp_name = GROUP_REWRITE_NAME
    with bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj], selected_editable_objects=[obj]):
        for g, name in enumerate(group_names):
            attribute = _set_point_attribute(mesh, temp_name, weights[:, g], "FLOAT")
            mesh.attributes.active = attribute
            bpy.ops.geometry.attribute_convert(mode="VERTEX_GROUP")
            group = obj.vertex_groups[temp_name]
            group.name = name
            group.lock_weight = name in locked
    # Converting an attribute makes its group active: put back the user's, or none.
    found = obj.vertex_groups.get(active) if active is not None else None
    obj.vertex_groups.active_index = found.index if found is not None else -1
    if active_attribute is not None and active_attribute in mesh.attributes:
        mesh.attributes.active = mesh.attributes[active_attribute]



def replace_vertex_groups(
    obj: bpy.types.Object,
    weights: np.ndarray,
    group_names: list[str],
    order: list[str] | None = None,
    zero_members: np.ndarray | None = None,
) -> None:
    """Rewrite only these existing vertex groups; every other group is left exactly as it is.

    weights      : (V, G) float32; a vertex belongs to group g where its weight is non-zero,
                   or where it is 0 and ``zero_members`` has it
    group_names  : G names of existing groups
    order        : every group's name in the order wanted afterwards (None: the order now)
    zero_members : (V, G) bool, members to keep at weight 0 (None: those of the groups now,
                   `read_zero_weight_members`), so a rewrite keeps what it does not change

    Each group is removed and made again from a float attribute (as in
    `write_vertex_groups`), then the groups are put back in their order
    (temporary names sorted by Blender's Sort Vertex Groups, then the real
    names). Lock flags, the active group and the active attribute are kept.
    """
    mesh = obj.data
    weights = np.ascontiguousarray(weights, np.float32)
    if weights.shape != (len(mesh.vertices), len(group_names)):
        raise ValueError(f"weights must be ({len(mesh.vertices)}, {len(group_names)}), got {weights.shape}.")
    missing = [name for name in group_names if obj.vertex_groups.get(name) is None]
    if missing:
        raise ValueError(f"no vertex group {', '.join(missing)} on '{obj.name}'.")
    if not group_names:
        return
    if zero_members is None:
        zero_members = read_zero_weight_members(obj, group_names)
    order = [g.name for g in obj.vertex_groups] if order is None else list(order)
    locked = {g.name: g.lock_weight for g in obj.vertex_groups}
    active = obj.vertex_groups.active.name if obj.vertex_groups.active is not None else None
    active_attribute = mesh.attributes.active.name if mesh.attributes.active is not None else None
    temp_name = GROUP_REWRITE_NAME
    with bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj], selected_editable_objects=[obj]):
        for g, name in enumerate(group_names):
            obj.vertex_groups.remove(obj.vertex_groups[name])
            attribute = _set_point_attribute(mesh, temp_name, weights[:, g], "FLOAT")
            mesh.attributes.active = attribute
            bpy.ops.geometry.attribute_convert(mode="VERTEX_GROUP")
            group = obj.vertex_groups[temp_name]
            group.name = name
            kept = np.flatnonzero(zero_members[:, g] & (weights[:, g] == 0))
            if kept.size:
                group.add(kept.tolist(), 0.0, "REPLACE")
            group.lock_weight = locked[name]
        if [g.name for g in obj.vertex_groups] != order:
            position = {name: i for i, name in enumerate(order)}
            for group in obj.vertex_groups:
                group.name = f"{GROUP_SORT_PREFIX}{position[group.name]:06d}"
            # Sort polls for an object not disabled in viewports (a CLI batch limits every deformed mesh).
            disabled = obj.hide_viewport and obj.library is None
            try:
                obj.hide_viewport = False if disabled else obj.hide_viewport
                bpy.ops.object.vertex_group_sort(sort_type="NAME")
            finally:
                if disabled:
                    obj.hide_viewport = True
            for group in obj.vertex_groups:
                group.name = order[int(group.name.rsplit("_", 1)[1])]
    # Converting an attribute makes its group active: put back the user's, or none.
    found = obj.vertex_groups.get(active) if active is not None else None
    obj.vertex_groups.active_index = found.index if found is not None else -1
    if active_attribute is not None and active_attribute in mesh.attributes:
        mesh.attributes.active = mesh.attributes[active_attribute]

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


def read_weight_lists(obj: bpy.types.Object) -> DeformWeights | None:
    """Each vertex's weight list in Blender's order (the order Preserve Volume adds it in), or None.

    The lists come from `read_weights_from_blend_file`, which keeps each
    vertex's own order (dvert order); None where that route does not apply.
    """
    if not obj.vertex_groups:
        return None
    return read_weights_from_blend_file(obj)
