"""Reading a mesh's armature deformation into engine arrays, with Blender's semantics.

What is read (armature_deform.cc, object_deform / modifier stack):
- an ARMATURE-type parent's implicit modifier first, then every enabled
  (show_viewport) Armature modifier in stack order;
- groups match bones by exact name; groups naming no bone, or a bone with
  Deform off, are ignored and listed;
- the modifier's vertex group (Invert applied) and Multi Modifier;
- Preserve Volume through the engine's dual-quaternion kernel; B-Bones
  with Straight or Curved mapping;
- bone envelopes where they act (`_envelope_rig`): vertices in no deforming
  group, Envelope Multiply.

Modifiers after the last Armature modifier are allowed and named (they do
not change the armature's result). Modifiers before the first one that keep
every vertex give its input, read from Blender's own evaluation per frame
(`_ModifiersBefore`). What vblend refuses, by name (`refusals.py`), rather than mismatching
silently: modifiers before it that change the topology or the weights, a
modifier between two armatures, Edit Mode, an Armature modifier without an
object, NaN, infinite, negative or huge (above 1e32) weights, NaN or infinite vertex
coordinates (in the mesh or any shape key).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import bpy
import numpy as np

from ...vblend_addon.bbone import BBoneRig, bbone_pose, curved_mapping
from ...vblend_addon.deform_stack import ArmatureDeform, DeformStack, ModifierPose, in_mesh_space
from ...vblend_addon.envelope import BoneEnvelopes, EnvelopeRig
from ...vblend_addon.errors import InvalidRigError, UnsupportedFeatureError
from ...vblend_addon.influences import MAX_WEIGHT, Influences, influences_from_entries, influences_from_group_weights
from .. import bridge, vertex_groups
from ..common import restored_frame
from .discovery import deforming_armatures
from .refusals import (
    CHECKED_EACH_FRAME,
    no_armature_error,
    refuse_modifier_before,
    require_armatures_present,
    require_deform_settings_not_animated,
    require_deformable_mesh,
)

__all__ = [
    "MeshRig",
    "armature_postmat",
    "bone_deform_matrices",
    "rest_matrices",
    "mesh_space_bone_matrices",
    "deform_group_names",
    "envelope_weights",
    "read_rig",
]


@dataclass(frozen=True)
class _ModifierSource:
    """Where one ArmatureDeform came from in the scene."""

    label: str
    armature: bpy.types.Object
    bone_names: tuple[str, ...]


@dataclass(eq=False)
class MeshRig:
    """A mesh object's armature deformation, read once, evaluated per frame."""

    obj: bpy.types.Object
    stack: DeformStack
    sources: tuple[_ModifierSource, ...]
    reader: vertex_groups.DeformInputReader
    group_names: tuple[str, ...]
    ignored_groups: list[dict] = field(default_factory=list)
    # Enabled modifiers after the last Armature modifier: not part of what vblend computes.
    trailing_modifiers: tuple[str, ...] = ()
    # Enabled modifiers before the first Armature modifier: Blender evaluates them, per frame.
    modifiers_before: _ModifiersBefore | None = None
    _rest_inverse: dict = field(default_factory=dict, repr=False)

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> MeshRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def armatures(self) -> list[bpy.types.Object]:
        return [s.armature for s in self.sources]

    def input_positions(self, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
        """(V, 3) float32: the first modifier's input (after shape keys and the modifiers before it) now."""
        if self.modifiers_before is not None:
            return self.modifiers_before.read(depsgraph)
        return self.reader.read_input_positions(depsgraph)

    @property
    def input_is_stored_positions(self) -> bool:
        """Whether the first modifier's input is the mesh's stored positions (no shape keys, no modifier before)."""
        return self.modifiers_before is None and not self.reader.has_shape_keys

    def poses(self, depsgraph: bpy.types.Depsgraph) -> list[ModifierPose]:
        """Each modifier's deform matrices and object transform at the current frame."""
        poses = []
        for source in self.sources:
            arm_eval = source.armature.evaluated_get(depsgraph)
            postmat = armature_postmat(self.obj, source.armature, depsgraph)
            deform, rest = self._deform_matrices(source, arm_eval)
            bbones = self.stack.modifiers[len(poses)].bbones
            joints = None if bbones is None else _bbone_joints(bbones, source, arm_eval, deform, rest)
            poses.append(ModifierPose(deform, postmat, rest, joints))
        return poses

    def _deform_matrices(self, source: _ModifierSource, arm_eval: bpy.types.Object) -> tuple[np.ndarray, np.ndarray]:
        """(B, 4, 4) float64 each: ``pose_bone.matrix @ inverse(bone.matrix_local)``, and ``bone.matrix_local``."""
        rest, rest_inverse = self._rest(source)
        return bone_deform_matrices(source.armature, arm_eval, source.bone_names, rest_inverse), rest

    def _rest(self, source: _ModifierSource) -> tuple[np.ndarray, np.ndarray]:
        """`rest_matrices` of a modifier's bones, read once per reader (each frame loop asks every frame)."""
        key = source.armature.name_full
        if key not in self._rest_inverse:
            self._rest_inverse[key] = rest_matrices(source.armature, source.bone_names)
        return self._rest_inverse[key]

    def mesh_space_matrices(self, depsgraph: bpy.types.Depsgraph, modifier: int = 0) -> np.ndarray:
        """(B, 4, 4) float64: one modifier's bone matrices in the mesh's space at the current frame (`mesh_space_bone_matrices`)."""
        source = self.sources[modifier]
        return mesh_space_bone_matrices(self.obj, source.armature, source.bone_names, depsgraph, self._rest(source)[1])

    def influences_now(self, depsgraph: bpy.types.Depsgraph) -> list:
        """Each modifier's Influences at the current frame: the group weights, and envelopes where they act.

        Envelopes are taken at the first modifier's input: exact for one armature
        (Limit, Palette) and for Multi Modifier; a second armature without it deforms
        the first one's output, where its envelopes could reach other vertices.
        """
        found = []
        positions = None
        for mod, source in zip(self.stack.modifiers, self.sources, strict=True):
            if mod.envelopes is None:
                found.append(mod.influences)
                continue
            if positions is None:
                positions = self.input_positions(depsgraph).astype(np.float64)
            premat = np.linalg.inv(armature_postmat(self.obj, source.armature, depsgraph))
            local = (positions @ premat[:3, :3].T + premat[:3, 3]).astype(np.float32)
            found.append(mod.envelopes.influences(mod.influences, local))
        return found

    def evaluate(self, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
        """(V, 3) float32: vblend's deformation of the mesh at the current frame."""
        return self.stack.evaluate(self.input_positions(depsgraph), self.poses(depsgraph))


def _invertible_world(obj: bpy.types.Object, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
    """(4, 4) float64 evaluated ``matrix_world``; InvalidRigError when it has a zero scale.

    Blender inverts it anyway and the Armature modifier then gives meaningless
    coordinates (measured: 1e8 for a zero-scale mesh, a point for a zero-scale
    armature), which nothing can reproduce or check.
    """
    world = bridge.read_matrix(obj.evaluated_get(depsgraph).matrix_world)
    determinant = np.linalg.det(world[:3, :3])
    if not np.isfinite(determinant) or determinant == 0.0:
        scale = ", ".join(f"{s:g}" for s in np.linalg.norm(world[:3, :3], axis=0))
        raise InvalidRigError(
            f"Object '{obj.name}' has a zero scale at frame {depsgraph.scene.frame_current} "
            f"(world scale {scale}): its world matrix cannot be inverted, so the Armature modifier's "
            "result is meaningless; give it a non-zero scale on every axis."
        )
    return world


def armature_postmat(mesh: bpy.types.Object, armature: bpy.types.Object, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
    """(4, 4) float64 Blender's postmat, ``inverse(mesh.matrix_world) @ armature.matrix_world``, evaluated.

    InvalidRigError naming the object when either has a zero scale.
    """
    mesh_world = _invertible_world(mesh, depsgraph)
    return np.linalg.inv(mesh_world) @ _invertible_world(armature, depsgraph)


def rest_matrices(armature: bpy.types.Object, bone_names) -> tuple[np.ndarray, np.ndarray]:
    """(B, 4, 4) float64 each: the named bones' ``bone.matrix_local`` and its inverse.

    InvalidRigError naming the first bone whose rest matrix is not finite or cannot be
    inverted (an importer's NaN or singular inverse bind matrix): Blender's modifier then
    gives NaN or meaningless coordinates, which nothing can reproduce or check.
    """
    bones = armature.data.bones
    rest = bridge.read_matrices(bones, "matrix_local")[[bones.find(name) for name in bone_names]]
    if not len(rest):
        return rest, rest
    finite = np.isfinite(rest).all(axis=(1, 2))
    invertible = finite.copy()
    invertible[finite] = np.abs(np.linalg.det(rest[finite, :3, :3])) > 1e-12  # a bone's is a rotation: 1
    if not invertible.all():
        bad = ~invertible
        first = int(np.flatnonzero(bad)[0])
        what = "is not finite" if not finite[first] else "cannot be inverted (a zero scale)"
        raise InvalidRigError(
            f"Armature '{armature.name}': bone '{bone_names[first]}' has a rest matrix (matrix_local) that {what} "
            f"({int(bad.sum())} bones in all); Blender's modifier gives meaningless coordinates for its vertices."
        )
    return rest, np.linalg.inv(rest)


def bone_deform_matrices(
    armature: bpy.types.Object, evaluated: bpy.types.Object, bone_names, rest_inverse: np.ndarray | None = None
) -> np.ndarray:
    """(B, 4, 4) float64: ``pose_bone.matrix @ inverse(bone.matrix_local)`` of the named bones; identity in Rest Position.

    evaluated    : the armature evaluated at the frame (its pose)
    rest_inverse : (B, 4, 4) float64, the inverse of the bones' ``matrix_local`` if already read (None: read here)
    """
    if rest_inverse is None:
        rest_inverse = rest_matrices(armature, bone_names)[1]
    if armature.data.pose_position == "REST":
        # An armature in Rest Position deforms nothing.
        return np.broadcast_to(np.eye(4), rest_inverse.shape).copy()
    pose_bones = evaluated.pose.bones
    pose = bridge.read_matrices(pose_bones, "matrix")
    return pose[[pose_bones.find(name) for name in bone_names]] @ rest_inverse


def mesh_space_bone_matrices(
    mesh: bpy.types.Object,
    armature: bpy.types.Object,
    bone_names,
    depsgraph: bpy.types.Depsgraph,
    rest_inverse: np.ndarray | None = None,
) -> np.ndarray:
    """(B, 4, 4) float64: the named bones' deform matrices in the mesh's local space, at the depsgraph's frame.

    ``postmat @ chan @ inverse(postmat)`` (`deform_stack.in_mesh_space`): what
    linear blending applies to the mesh-local positions. The one reading of
    them for the Limit pose set, Fit Faces' error and the NPZ export.

    rest_inverse : (B, 4, 4) float64, `rest_matrices`' inverse when a frame loop read it once (None: read here)
    """
    evaluated = armature.evaluated_get(depsgraph)
    chan = bone_deform_matrices(armature, evaluated, bone_names, rest_inverse)
    return in_mesh_space(armature_postmat(mesh, armature, depsgraph), chan)


def _armature_sources(obj: bpy.types.Object) -> tuple[list[tuple[str, bpy.types.Object, object]], list[str], list[str]]:
    """Each armature that deforms the mesh, in stack order, and the modifiers before the first and after the last.

    returns : [(label, armature object, modifier or None)], [names of the
              enabled modifiers before the first Armature modifier], [names of
              enabled non-Armature modifiers after the last Armature modifier]

    A modifier after the armatures (Subdivision Surface, say) does not change
    what they compute, so it is allowed and named. Modifiers before the first
    one that keep the vertices give its input, which Blender evaluates
    (`_ModifiersBefore`); one between two armatures is refused: the second
    deforms an output only Blender computes.
    """
    require_armatures_present(obj, enabled_only=True)
    stack = list(obj.modifiers)
    sources = []
    before: list = []
    previous = -1  # stack index of the previous Armature modifier
    for deform in deforming_armatures(obj):
        mod = deform.modifier
        if mod is not None:
            at = stack.index(mod)
            preceding = [m for m in stack[previous + 1 : at] if m.show_viewport and m.type != "ARMATURE"]
            previous = at
            if sources and preceding:
                first = preceding[0]
                raise UnsupportedFeatureError(
                    f"Mesh '{obj.name}': modifier '{first.name}' ({first.type}) comes between {sources[-1][0]} and "
                    f"Armature modifier '{mod.name}': the second armature deforms an output that only Blender "
                    "computes from the first one's. Move it before the first or after the last Armature modifier, "
                    "or disable it in the viewport."
                )
            if not sources:
                refuse_modifier_before(obj, preceding, mod)
                before = preceding
            if deform.armature is None:
                raise InvalidRigError(f"Armature modifier '{mod.name}' on '{obj.name}' has no armature object.")
        sources.append((deform.label, deform.armature, mod))
    modifiers = [mod for _label, _arm, mod in sources if mod is not None]
    trailing = [m for m in stack[stack.index(modifiers[-1]) + 1 if modifiers else 0 :] if m.show_viewport]
    if not sources:
        raise no_armature_error(obj)
    require_deform_settings_not_animated(obj, [armature for _label, armature, _mod in sources])
    for label, armature, _mod in sources:
        if armature.mode == "EDIT" or armature.data.is_editmode:
            raise InvalidRigError(f"Armature '{armature.name}' ({label} of '{obj.name}') is in Edit Mode: leave it first.")
    return sources, [m.name for m in before], [m.name for m in trailing]


class _ModifiersBefore:
    """The first Armature modifier's input when modifiers come before it: Blender's evaluation of them.

    At each frame the first Armature modifier and every modifier after it are
    turned off in the viewport, the mesh is evaluated (shape keys, then the
    modifiers before), and the flags are put back exactly, whatever happens.
    The evaluated mesh must keep the mesh's vertex count, and with Geometry
    Nodes among them its face corners too (the same vertices, in order).
    """

    def __init__(self, obj: bpy.types.Object, names: list[str], first_armature: str):
        self.obj = obj
        self.names = tuple(names)
        stack = [m.name for m in obj.modifiers]
        self._turned_off = tuple(stack[stack.index(first_armature) :])
        self._vertex_count = len(obj.data.vertices)
        checked = any(obj.modifiers[n].type in CHECKED_EACH_FRAME for n in names)
        self._corners = bridge.read_face_corners(obj.data)[1] if checked else None

    def read(self, depsgraph: bpy.types.Depsgraph) -> np.ndarray:
        """(V, 3) float32 mesh-local: the mesh after shape keys and the modifiers before the armature, now."""
        modifiers = [self.obj.modifiers[n] for n in self._turned_off]
        shown = [m.show_viewport for m in modifiers]
        try:
            for m in modifiers:
                if m.show_viewport:
                    m.show_viewport = False
            depsgraph.update()
            evaluated = self.obj.evaluated_get(depsgraph).data
            self._require_same_vertices(evaluated, depsgraph.scene.frame_current)
            return bridge.read_positions(evaluated)
        finally:
            for m, was_shown in zip(modifiers, shown, strict=True):
                if m.show_viewport != was_shown:
                    m.show_viewport = was_shown

    def _require_same_vertices(self, evaluated: bpy.types.Mesh, frame: int) -> None:
        count = len(evaluated.vertices)
        same = count == self._vertex_count
        if same and self._corners is not None:
            same = np.array_equal(bridge.read_corner_vertices(evaluated), self._corners)
        if not same:
            # Only Geometry Nodes can change the vertices (the rest before it were checked by type): name those.
            suspects = [n for n in self.names if self.obj.modifiers[n].type in CHECKED_EACH_FRAME] or self.names
            names = ", ".join(f"'{n}'" for n in suspects)
            raise UnsupportedFeatureError(
                f"Mesh '{self.obj.name}': the modifiers before the Armature modifier ({names}) give "
                f"{count} vertices at frame {frame} where the mesh has {self._vertex_count}"
                f"{'' if count != self._vertex_count else ', connected differently'}: the armature deforms "
                "vertices the mesh does not have, which vblend cannot read vertex for vertex. Move them after "
                "the Armature modifier or disable them in the viewport."
            )


@dataclass(frozen=True, eq=False)
class _GroupWeights:
    """The used groups' weights as read: entry by entry from the .blend route, else a (G', V) array.

    names   : the groups, in row order
    entries : `vertex_groups.GroupWeightEntries` (costs per weight), or None
    dense   : (G', V) float32 (Geometry Nodes' read), when there are no entries
    """

    obj: bpy.types.Object
    names: list[str]
    entries: vertex_groups.GroupWeightEntries | None
    dense: np.ndarray | None

    @classmethod
    def read(cls, obj: bpy.types.Object, reader: vertex_groups.DeformInputReader, names: list[str]) -> _GroupWeights:
        entries = reader.read_weight_entries(names)
        if entries is not None:
            return cls(obj, names, entries, None)
        return cls(obj, names, None, reader.read_group_weights(names))

    def check(self) -> None:
        """NaN, infinite, negative or too large weights: InvalidRigError naming the lowest such vertex and its group."""
        values = self.dense if self.entries is None else self.entries.weights
        # Cheap common case first: min >= 0 and max <= MAX_WEIGHT mean no NaN (it
        # fails both comparisons), infinity, negative or huge weight anywhere; only
        # otherwise look for the culprit.
        if values.size == 0 or (values.min() >= 0 and values.max() <= MAX_WEIGHT):
            return
        nonfinite = ~np.isfinite(values)
        huge = ~nonfinite & (values > MAX_WEIGHT)
        for problem, bad in (("non-finite", nonfinite), ("negative", values < 0), ("too large", huge)):
            if not bad.any():
                continue
            if self.entries is None:
                bad_vertices = np.flatnonzero(bad.any(axis=0))
                vertex = int(bad_vertices[0])
                group = int(np.argmax(bad[:, vertex]))
                value = values[group, vertex]
            else:
                bad_vertices = np.unique(self.entries.vertices[bad])
                vertex = int(bad_vertices[0])
                at = np.flatnonzero(bad & (self.entries.vertices == vertex))
                first = at[np.argmin(self.entries.rows[at])]
                group, value = int(self.entries.rows[first]), values[first]
            why = f" (above {MAX_WEIGHT:.0e}: Blender's float32 blend overflows near 3.4e38)" if problem == "too large" else ""
            raise InvalidRigError(
                # float32's 7 digits, the same text on every numpy (numpy 2's repr says "np.float32(...)").
                f"Mesh '{self.obj.name}': vertex {vertex} has a {problem} weight ({float(value):.7g}) "
                f"in group '{self.names[group]}'{why} ({bad_vertices.size} vertices in all)."
            )

    def influences(self, rows: list[int], order: str) -> Influences:
        """Bone i is group row ``rows[i]``; order: 'WEIGHT', 'COLUMN' (bone order) or, from entries only, 'LISTED'."""
        if self.entries is None:
            return influences_from_group_weights(self.dense, rows=rows, order=order)
        bone_of_row = np.full(len(self.names), -1, np.int32)
        bone_of_row[rows] = np.arange(len(rows), dtype=np.int32)
        e = self.entries
        return influences_from_entries(e.vertex_count, e.vertices, bone_of_row[e.rows], e.weights, order=order)

    def row(self, row: int) -> np.ndarray:
        """(V,) float32: group row ``row``'s weights, 0 where a vertex is not in it."""
        return self.dense[row].copy() if self.entries is None else self.entries.row(row)

    def zero_weight_members(self, rows: list[int]) -> np.ndarray | None:
        """(V,) bool: in one of the groups ``rows`` with a weight of exactly 0; None when a dense read cannot tell."""
        if self.entries is None:
            return None
        e = self.entries
        wanted = np.zeros(len(self.names), bool)
        wanted[rows] = True
        member = np.zeros(e.vertex_count, bool)
        member[e.vertices[wanted[e.rows] & (e.weights == 0)]] = True
        return member


def _deform_group_indices(group_names: list[str], armature: bpy.types.Object) -> list[int]:
    """Indices of the groups that name a bone of ``armature`` with Deform on, in group order."""
    bones = armature.data.bones
    return [i for i, name in enumerate(group_names) if name in bones and bones[name].use_deform]


def deform_group_names(obj: bpy.types.Object, armature: bpy.types.Object) -> list[str]:
    """The mesh's groups that ``armature`` deforms with, in group order (the bone order of `read_rig`)."""
    group_names = [g.name for g in obj.vertex_groups]
    return [group_names[i] for i in _deform_group_indices(group_names, armature)]


@dataclass(frozen=True)
class _SourcePlan:
    """What one armature source reads: its deforming groups and its mask group, as group indices."""

    label: str
    armature: bpy.types.Object
    modifier: object  # bpy.types.ArmatureModifier, or None for the armature parent
    deform_groups: list[int]
    mask_group: int | None


def _plan_sources(sources, group_names: list[str]) -> tuple[list[_SourcePlan], list[int]]:
    """Phase 3: which groups each source uses; returns the plans and every used group, sorted."""
    group_index = {name: i for i, name in enumerate(group_names)}
    plans = []
    used_groups: set[int] = set()
    for label, armature, mod in sources:
        use_groups = mod.use_vertex_groups if mod is not None else True
        deform_groups = _deform_group_indices(group_names, armature) if use_groups else []
        mask_group = group_index.get(mod.vertex_group) if mod is not None and mod.vertex_group else None
        used_groups.update(deform_groups)
        if mask_group is not None:
            used_groups.add(mask_group)
        plans.append(_SourcePlan(label, armature, mod, deform_groups, mask_group))
    return plans, sorted(used_groups)


def _ignored_groups(sources, group_names: list[str], used: list[int]) -> list[dict]:
    """The groups no source uses, each with the reason."""
    used_set = set(used)
    ignored = []
    for i, name in enumerate(group_names):
        if i in used_set:
            continue
        bone = None
        for _label, armature, _mod in sources:
            bone = armature.data.bones.get(name) or bone
        reason = f"bone '{name}' has Deform off" if bone is not None else "no bone of that name"
        ignored.append({"group": name, "reason": reason})
    return ignored


def _armature_deform(obj, plan: _SourcePlan, weights: _GroupWeights, row: dict, group_names, multi: bool) -> ArmatureDeform:
    """Phase 5: one source's ArmatureDeform from the weights read.

    weights : the used groups' weights; ``row[g]`` is group g's row
    """
    mod = plan.modifier
    preserve_volume = bool(mod.use_deform_preserve_volume) if mod is not None else False
    rows = [row[g] for g in plan.deform_groups]
    # Dual quaternions add in the order each vertex joined its groups: that order
    # (the .blend's lists) where it can matter (3 or more weights), else group
    # order (what Blender's own tools and the importers produce).
    influences = weights.influences(rows, order="COLUMN" if preserve_volume else "WEIGHT")
    weight_order = "GROUP"
    if preserve_volume and (influences.counts() >= 3).any():
        if weights.entries is not None:
            influences, weight_order = weights.influences(rows, order="LISTED"), "JOINED"
        else:
            joined = _influences_in_join_order(obj, plan.deform_groups, influences, len(group_names))
            if joined is not None:
                influences, weight_order = joined, "JOINED"
    bone_names = tuple(group_names[g] for g in plan.deform_groups)
    envelopes, bone_names = _envelope_rig(obj, plan, group_names, influences, bone_names, weights.zero_weight_members(rows))
    mask = None
    if plan.mask_group is not None:
        mask = weights.row(row[plan.mask_group])
        if mod.invert_vertex_group:
            mask = (np.float32(1) - mask).astype(np.float32)
    return ArmatureDeform(
        name=plan.label,
        armature_name=plan.armature.name,
        influences=influences,
        bone_names=bone_names,
        mask=mask,
        preserve_volume=preserve_volume,
        multi_modifier=bool(mod is not None and mod.use_multi_modifier and multi),
        bbones=_bbone_rig(plan.armature, influences, bone_names, envelopes),
        envelopes=envelopes,
        weight_order=weight_order,
    )


def _influences_in_join_order(obj, deform_groups: list[int], influences: Influences, group_count: int) -> Influences | None:
    """The influences with each vertex's slots in the order it joined its groups (Blender's), or None.

    influences : (V, K) in group order, from the weights read; the lists read
                 from the .blend must hold exactly the same weights, else None
    """
    lists = vertex_groups.read_weight_lists(obj)
    if lists is None:
        return None
    counts, groups, weights = lists.counts, lists.groups, lists.weights
    vertex_count = influences.vertex_count
    bone_of_group = np.full(group_count + 1, -1, np.int64)
    bone_of_group[deform_groups] = np.arange(len(deform_groups))
    bone = bone_of_group[np.where((groups >= 0) & (groups < group_count), groups, group_count)]
    vertex = np.repeat(np.arange(vertex_count), counts)
    joined = influences_from_entries(vertex_count, vertex, bone, weights, order="LISTED")
    return joined if _same_weights(joined, influences) else None


def _same_weights(a: Influences, b: Influences) -> bool:
    """Whether two (V, K) influences hold the same (vertex, bone, weight) entries, bit for bit, in any slot order."""

    def entries(inf: Influences) -> np.ndarray:
        rows, slots = np.nonzero((inf.weights != 0) & (inf.bone_indices >= 0))
        bones = inf.bone_indices[rows, slots].astype(np.int64)
        bits = inf.weights[rows, slots].view(np.uint32).astype(np.int64)
        order = np.lexsort((bones, rows))
        return np.stack([rows[order], bones[order], bits[order]])

    first, second = entries(a), entries(b)
    return first.shape == second.shape and np.array_equal(first, second)


def _envelope_rig(
    obj, plan: _SourcePlan, group_names, influences: Influences, bone_names: tuple[str, ...], zero_members=None
):
    """Where envelopes act on this source: (EnvelopeRig or None, the bone names, extended by the
    deforming bones without a group when envelopes move some vertex).

    influences   : (V, K) the group weights over ``bone_names``
    zero_members : (V,) bool, members of a deforming group with weight 0, or None to read them

    Envelopes move a vertex that is in no deforming group, not even with a
    weight of 0 (Blender counts membership), when Bone Envelopes are on; a
    weighted bone with Envelope Multiply scales its group weight by its factor.
    """
    mod, armature = plan.modifier, plan.armature
    bones = armature.data.bones
    uses_envelopes = mod.use_bone_envelopes if mod is not None else True
    weighted = np.bincount(
        influences.bone_indices[(influences.weights != 0) & (influences.bone_indices >= 0)], minlength=len(bone_names)
    )
    multiply = [b for b, name in enumerate(bone_names) if bones[name].use_envelope_multiply and weighted[b]]
    by_envelope = np.zeros(influences.vertex_count, bool)
    if uses_envelopes:
        member = (influences.weights != 0).any(axis=1)
        if zero_members is not None:
            member |= zero_members
        elif plan.deform_groups:
            zero = vertex_groups.read_zero_weight_members(obj, [group_names[g] for g in plan.deform_groups])
            member |= zero.any(axis=1)
        by_envelope = ~member
    if not multiply and not by_envelope.any():
        return None, bone_names
    deforming = [pb.name for pb in armature.pose.bones if bones[pb.name].use_deform]
    if by_envelope.any():
        bone_names = bone_names + tuple(name for name in deforming if name not in bone_names)
    index = {name: b for b, name in enumerate(bone_names)}
    data = [bones[name] for name in bone_names]

    def column(attribute) -> np.ndarray:
        return np.array([getattr(b, attribute) for b in data], np.float32)

    flags = np.zeros(len(bone_names), bool)
    flags[multiply] = True
    envelopes = BoneEnvelopes(
        heads=np.array([b.head_local for b in data], np.float32).reshape(-1, 3),
        tails=np.array([b.tail_local for b in data], np.float32).reshape(-1, 3),
        head_radius=column("head_radius"),
        tail_radius=column("tail_radius"),
        distance=column("envelope_distance"),
        weight=column("envelope_weight"),
        multiply=flags,
        order=np.array([index[name] for name in deforming] if by_envelope.any() else [], np.int32),
    )
    return EnvelopeRig(envelopes, by_envelope), bone_names


def read_rig(obj: bpy.types.Object, scene: bpy.types.Scene) -> MeshRig:
    """Read the mesh's armature deformation. The caller closes the returned rig.

    Phases: the mesh (1), the armatures and the modifiers around them (2),
    the groups each uses (3), their weights (4), one ArmatureDeform each (5).
    """
    require_deformable_mesh(obj)
    sources, before, trailing_modifiers = _armature_sources(obj)
    group_names = [g.name for g in obj.vertex_groups]
    plans, needed = _plan_sources(sources, group_names)
    ignored = _ignored_groups(sources, group_names, needed)
    reader = vertex_groups.DeformInputReader(obj, scene)
    try:
        weights = _GroupWeights.read(obj, reader, [group_names[i] for i in needed])
        weights.check()
        row = {g: r for r, g in enumerate(needed)}
        modifiers = [_armature_deform(obj, plan, weights, row, group_names, multi=i > 0) for i, plan in enumerate(plans)]
        rig_sources = [_ModifierSource(p.label, p.armature, m.bone_names) for p, m in zip(plans, modifiers, strict=True)]
        first_modifier = next(p.modifier for p in plans if p.modifier is not None) if before else None
        modifiers_before = _ModifiersBefore(obj, before, first_modifier.name) if before else None
    except BaseException:
        reader.close()
        raise
    return MeshRig(
        obj=obj,
        stack=DeformStack(tuple(modifiers)),
        sources=tuple(rig_sources),
        reader=reader,
        group_names=tuple(group_names),
        ignored_groups=ignored,
        trailing_modifiers=tuple(trailing_modifiers),
        modifiers_before=modifiers_before,
    )


def _bbone_rig(armature, influences, bone_names, envelopes: EnvelopeRig | None = None) -> BBoneRig | None:
    """The B-Bones (segments > 1) among ``bone_names`` that weights or envelopes use, or None when there are none."""
    bones = armature.data.bones
    weighted = influences.bone_indices[(influences.weights != 0) & (influences.bone_indices >= 0)]
    used = set(np.flatnonzero(np.bincount(weighted, minlength=len(bone_names))).tolist())  # bincount: no sort
    if envelopes is not None:
        used.update(envelopes.envelopes.order.tolist())
    picked = [int(b) for b in sorted(used) if b >= 0 and bones[bone_names[b]].bbone_segments > 1]
    if not picked:
        return None
    rest = np.stack([bridge.read_matrix(bones[bone_names[b]].matrix_local) for b in picked])
    segments = np.array([bones[bone_names[b]].bbone_segments for b in picked], np.int32)
    is_curved = np.array([getattr(bones[bone_names[b]], "bbone_mapping_mode", "STRAIGHT") == "CURVED" for b in picked])
    curved = None
    if is_curved.any():
        # The planes come from the rest curve, which Blender keeps in the evaluated pose's B-Bone cache.
        pose_bones = armature.evaluated_get(bpy.context.evaluated_depsgraph_get()).pose.bones
        joint_rest = np.concatenate([bridge.read_bbone_joint_matrices(pose_bones[bone_names[b]], rest=True) for b in picked])
        curved = curved_mapping(segments, rest, joint_rest, is_curved)
    return BBoneRig(
        bones=np.array(picked, np.int32),
        segments=segments,
        lengths=np.array([bones[bone_names[b]].length for b in picked], np.float32),
        # Blender inverts the float32 arm_mat in float32; float64 then rounding agrees to an ulp.
        rest_inverse=np.linalg.inv(rest.astype(np.float32).astype(np.float64)).astype(np.float32),
        curved=curved,
    )


def _bbone_joints(bbones: BBoneRig, source, arm_eval, deform: np.ndarray, rest: np.ndarray):
    """The B-Bones' joint matrices at the current frame, from Blender's own B-Bone cache."""
    pose_bones = arm_eval.pose.bones
    names = [source.bone_names[b] for b in bbones.bones]
    joint_pose = np.concatenate([bridge.read_bbone_joint_matrices(pose_bones[n], rest=False) for n in names])
    joint_rest = np.concatenate([bridge.read_bbone_joint_matrices(pose_bones[n], rest=True) for n in names])
    return bbone_pose(bbones, deform[bbones.bones], rest[bbones.bones], joint_pose, joint_rest)


def envelope_weights(rig: MeshRig, scene: bpy.types.Scene, frames: list[int] | None) -> tuple[Influences, dict]:
    """The one armature's influence, envelopes included, as explicit weights at the current frame, and its report.

    For Limit Influences' Envelopes as Weights (hardware has no envelopes). The
    weights are taken at the armature's input now; the report's ``max_error``
    is how far they deform from the envelopes on ``frames`` (0 when the input
    is the same on every frame, as for a mesh without shape keys or moving
    objects). InvalidRigError naming the bone when an envelope moves vertices of
    a bone the mesh has no group for: there is no group to write its weights to.
    """
    deform, source, obj = rig.stack.modifiers[0], rig.sources[0], rig.obj
    explicit = rig.influences_now(bpy.context.evaluated_depsgraph_get())[0]
    groups = set(rig.group_names)
    used = np.unique(explicit.bone_indices[explicit.weights != 0])
    missing = [deform.bone_names[b] for b in used if b >= 0 and deform.bone_names[b] not in groups]
    if missing:
        raise InvalidRigError(
            f"The envelope of bone '{missing[0]}' of '{source.armature.name}' moves vertices of '{obj.name}', "
            f"which has no vertex group '{missing[0]}' to hold those weights: add an empty vertex group of that "
            "name first."
        )
    fixed = DeformStack((dataclasses.replace(deform, influences=explicit, envelopes=None),))
    worst = 0.0
    if frames:
        with restored_frame(scene):
            for frame in frames:
                scene.frame_set(frame)
                depsgraph = bpy.context.evaluated_depsgraph_get()
                positions, poses = rig.input_positions(depsgraph), rig.poses(depsgraph)
                moved = rig.stack.evaluate(positions, poses) - fixed.evaluate(positions, poses)
                worst = max(worst, float(np.linalg.norm(moved, axis=1).max(initial=0.0)))
    by_envelope = deform.envelopes.by_envelope
    bones = np.unique(explicit.bone_indices[by_envelope][explicit.weights[by_envelope] != 0])
    report = {
        "vertices": int(by_envelope.sum()),
        "bones": [deform.bone_names[b] for b in bones if b >= 0],
        "max_error": worst,
        "measured_on": f"frames {frames[0]}-{frames[-1]} ({len(frames)})" if frames else "the current frame only",
    }
    return explicit, report
