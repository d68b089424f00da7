"""Vertex-group weights in and out of Blender, where the Python API has no bulk accessor.

Reading: walking ``vertex.groups`` costs about 1.4 s per 500k vertices. `DeformInputReader`
writes the mesh alone to a temporary .blend file (``bpy.data.libraries.write``)
and parses its deform weights with numpy (`vblend_addon.blend_file`): one pass
per weight, whatever the number of groups (measured at 500k vertices, 4
weights each: about 0.3 s at 64 or 256 groups, against 0.56 s and 2.4 s for
the Geometry Nodes route). Where that route does not apply (linked or
edit-mode meshes, a file laid out otherwise) it falls back to a Geometry Nodes
evaluation: a temporary object sharing the mesh copies each group into a
named float attribute, which then comes back with one ``foreach_get`` per group.

Writing: each group goes in as a float attribute turned into a vertex group by Blender's
Convert Attribute operator (`write_vertex_groups`, `replace_vertex_groups`); the arrays
themselves cross through operators/bridge.py.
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

from ..vblend_addon.blend_file import BlendFileLayoutError, DeformWeights, read_deform_weights, scatter_weights
from ..vblend_addon.errors import InvalidRigError
from . import bridge

# Bound at import: a fault injected into the public bridge.write_point_attribute (the entry point
# a rollback may be undoing) does not reach the group rewrite a rollback runs.
from .bridge import write_point_attribute as _set_point_attribute
from .names import GROUP_REWRITE_NAME, GROUP_SORT_PREFIX, READ_RENAME_PREFIX, TEMP_PREFIX

__all__ = [
    "DeformInputReader",
    "GroupWeightEntries",
    "read_weights_from_blend_file",
    "read_weight_lists",
    "read_zero_weight_members",
    "write_vertex_groups",
    "replace_vertex_groups",
]


_GROUPS_PER_EVALUATION = 32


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
        return out if scatter_weights(found, rows, out, by_group) else None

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
                if not scatter_weights(found, batch_rows, block, by_group=True):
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
                self._stored_positions = bridge.read_positions(self._source.data)
                self._stored_positions.flags.writeable = False
            return self._stored_positions
        if self._probe is None:
            # A probe linked just now is not in the depsgraph yet: evaluate it before reading.
            self._ensure_probe()
            depsgraph.update()
        return bridge.read_evaluated_positions(self._probe, depsgraph)

    def close(self) -> None:
        if self._tree is not None:
            bpy.data.node_groups.remove(self._tree)
            self._tree = None
        if self._probe is not None:
            bpy.data.objects.remove(self._probe)
            self._probe = None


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


def read_weight_lists(obj: bpy.types.Object) -> DeformWeights | None:
    """Each vertex's weight list in Blender's order (the order Preserve Volume adds it in), or None.

    The lists come from `read_weights_from_blend_file`, which keeps each
    vertex's own order (dvert order); None where that route does not apply.
    """
    if not obj.vertex_groups:
        return None
    return read_weights_from_blend_file(obj)
