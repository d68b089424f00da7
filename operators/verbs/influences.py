"""Influence capping in Blender: `vblend.limit_influences`, `vblend.restore_influences`, `vblend.select_over_limit`.

Written on the mesh by limit_influences (README: "The capped blend stream"):
- the vertex groups themselves, capped, so Blender's modifier and every
  exporter see the capped weights;
- ``vblend_blend_indices`` (POINT, INT): 4 bone indices packed D3DCOLOR-style
  (byte 0 = index0 ... byte 3 = index3) into ``mesh["vblend_blend_bones"]``;
- ``vblend_blend_weights`` (POINT, FLOAT_VECTOR): the K - 1 explicit weights,
  zero-padded to 3; the last weight is implicit, ``1 - sum``;
- ``vblend_capping_error`` (POINT, FLOAT_COLOR): the heatmap, when asked;
- the weights of the groups it changes, as they were before the first Limit
  that changed them, in hidden attributes ``.vblend_backup_group_k`` (INT) and
  ``.vblend_backup_weight_k`` (FLOAT) with the group names in
  ``mesh["vblend_backup_groups"]``, for `vblend.restore_influences`; with
  them a fingerprint of what Limit wrote into each (``vblend_backup_written``,
  for ``vblend_backup_vertex_count`` vertices) and the groups edited between
  two Limits (``vblend_backup_edited``).

Restore puts back only those groups, by name; every other group (added or
left alone by Limit) stays exactly as it is. A group Limit changed that was
painted since is put back all the same and named in a warning; one deleted
since stays deleted (named); one renamed since (found by the fingerprint of
what Limit wrote, when exactly one other group carries it) is put back under
its new name. Lock flags, group order and the active group are the user's.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import bpy
import numpy as np

from ...vblend_addon.capping import CappedInfluences, cap_influences, pack_d3dcolor_indices, sample_bone_rotations
from ...vblend_addon.deform_stack import in_mesh_space
from ...vblend_addon.errors import InvalidRigError
from ...vblend_addon.influences import Influences, influences_from_dense
from ...vblend_addon.metrics import bounding_diagonal, error_within_tolerance
from ...vblend_addon.provenance import fingerprint_from_influences
from .. import bridge, compat, vertex_groups
from ..common import (
    guarded,
    heat_colors,
    require_free_attribute_names,
    require_memory,
    restored_frame,
    show_color_attribute,
    uses_action_range,
    write_json_report,
)
from ..jobs import Offload, StepJob
from ..names import (
    BACKUP_EDITED,
    BACKUP_GROUP_ATTR,
    BACKUP_GROUPS,
    BACKUP_PROPERTIES,
    BACKUP_VERTICES,
    BACKUP_WEIGHT_ATTR,
    BACKUP_WRITTEN,
    STREAM_BONES,
    STREAM_INDICES,
    STREAM_MAX_INFLUENCES,
    STREAM_SOURCE,
    STREAM_WEIGHTS,
    is_baked_key_name,
)
from ..names import CAPPING_HEATMAP as HEATMAP
from ..names import LIMIT_PROPERTIES as _PROPERTIES
from ..scene.discovery import action_frames, deforming_armatures, frame_range, other_users
from ..scene.polls import mesh_poll, poll_with_message, refusal
from ..scene.reading import envelope_weights, read_rig
from ..scene.refusals import require_editable, require_mesh, require_no_temporary_names, require_one_weighted_armature
from ..transaction import Transaction
from . import registry as verbs
from .options import FRAMES, MAX_COUNTED_INFLUENCES, MAX_INFLUENCES, METHOD, QUANTIZE, REPORT_PATH, TOLERANCE, Option
from .selection import select_found, select_vertices, selection_report

__all__ = ["capping_steps", "plan_limit", "apply_limit", "apply_capping", "plan_restore", "apply_restore", "over_limit_mask"]


SAMPLED_POSES = 24
# The operator's name in messages.
_LIMIT = "Limit Influences"


@dataclass(eq=False)
class CappingPlan:
    """Everything limit_influences will write, computed before anything is written.

    all_weights : (V, G) float32, every vertex group's current weights
    new_weights : (V, G) float32, the same with the deform groups capped
    vertex_error: (V,) float64, each vertex's worst displacement over the poses
    source      : fingerprint of the capped weights and the faces, stored with the stream
    changed     : names of the groups whose weights capping changes (the only ones rewritten)
    backup      : the backup to store (None: the groups are not rewritten, the backup stays)
    shared_with : the other objects that use the mesh (they see the capped weights too)
    """

    obj: bpy.types.Object
    group_names: list[str]
    all_weights: np.ndarray
    new_weights: np.ndarray
    capped: CappedInfluences
    bone_names: tuple[str, ...]
    vertex_error: np.ndarray
    pose_source: str
    report: dict
    source: str
    changed: list[str] = field(default_factory=list)
    backup: WeightBackup | None = None
    shared_with: list[str] = field(default_factory=list)
    # (V, len(changed)) bool: their members of weight 0 before the write (read once, `zero_members`).
    changed_zero_members: np.ndarray | None = None


def weight_fingerprint(weights: np.ndarray) -> str:
    """A short hash of one group's weights. weights : (V,) float32, 0 where a vertex is not in the group."""
    column = np.ascontiguousarray(weights, np.float32) + np.float32(0)  # -0.0 reads back as 0.0
    return hashlib.blake2b(column.tobytes(), digest_size=16).hexdigest()


@dataclass(eq=False)
class WeightBackup:
    """The weights Limit replaced, per group, as stored on the mesh.

    names   : the backed-up groups (their names when Limit changed them)
    weights : (V, len(names)) float32, each group's weights before the first Limit that changed it
    written : fingerprint of what the latest Limit wrote into each group, or None
              for a backup saved before fingerprints existed (every group then, changed or not)
    edited  : backed-up groups found edited when a later Limit ran
    vertex_count : the mesh's vertices when the fingerprints were written (None: not stored)
    """

    names: list[str]
    weights: np.ndarray
    written: list[str] | None
    edited: list[str]
    vertex_count: int | None = None

    @classmethod
    def read(cls, mesh) -> WeightBackup | None:
        """The backup stored on ``mesh``, or None; InvalidRigError naming a bookkeeping property found damaged.

        The properties show (and can be edited) in Mesh > Custom Properties: each is checked for
        its type and its agreement with the others before anything reads it.
        """
        if BACKUP_GROUPS not in mesh:
            return None
        names = _stored_names(mesh, BACKUP_GROUPS)
        slots = 0
        while BACKUP_GROUP_ATTR.format(slots) in mesh.attributes:
            slots += 1
        if names and slots == 0:
            # Every backed-up group had a weight before Limit: the attributes were removed behind vblend's back.
            raise InvalidRigError(
                f"Mesh '{mesh.name}': the weights Limit Influences saved are gone (the hidden attributes "
                f"'{BACKUP_GROUP_ATTR.format(0)}' ... are missing): nothing can be restored; Limit's groups are left as they are."
            )
        for k in range(slots):
            for template, data_type in ((BACKUP_GROUP_ATTR, "INT"), (BACKUP_WEIGHT_ATTR, "FLOAT")):
                attribute = mesh.attributes.get(template.format(k))
                if attribute is None or (attribute.domain, attribute.data_type) != ("POINT", data_type):
                    raise _damaged(mesh, template.format(k), f"it should be a {data_type} attribute on the points", "hidden attribute")
        columns = [bridge.read_point_attribute(mesh, BACKUP_GROUP_ATTR.format(k), np.int32) for k in range(slots)]
        values = [bridge.read_point_attribute(mesh, BACKUP_WEIGHT_ATTR.format(k)) for k in range(slots)]
        vertex_count = len(mesh.vertices)
        if slots:
            bones = np.stack(columns, 1)
            wrong = bones[(bones < -1) | (bones >= len(names))]
            if wrong.size:
                raise _damaged(mesh, BACKUP_GROUPS, f"it lists {len(names)} groups, and the saved weights name group {int(wrong[0])}")
            dense = Influences(bones, np.stack(values, 1).astype(np.float32)).to_dense(len(names))
        else:
            dense = np.zeros((vertex_count, len(names)), np.float32)
        written = _stored_names(mesh, BACKUP_WRITTEN, "fingerprints") if BACKUP_WRITTEN in mesh else None
        if written is not None and len(written) not in (0, len(names)):
            raise _damaged(mesh, BACKUP_WRITTEN, f"it has {len(written)} entries for {len(names)} groups")
        edited = _stored_names(mesh, BACKUP_EDITED) if BACKUP_EDITED in mesh else []
        if set(edited) - set(names):
            raise _damaged(mesh, BACKUP_EDITED, f"it names '{sorted(set(edited) - set(names))[0]}', a group the backup lacks")
        count = mesh.get(BACKUP_VERTICES)
        if count is not None and (not isinstance(count, int) or isinstance(count, bool) or count < 0):
            raise _damaged(mesh, BACKUP_VERTICES, "it should be a vertex count")
        # An empty fingerprint list is how a backup without fingerprints is written (`write`).
        return cls(names, np.ascontiguousarray(dense, np.float32), written or None, edited, count)

    @property
    def slot_count(self) -> int:
        return influences_from_dense(self.weights, order="COLUMN").slot_count

    def write(self, mesh, old_slots: int) -> None:
        sparse = influences_from_dense(self.weights, order="COLUMN")
        for k in range(sparse.slot_count):
            bridge.write_point_attribute(mesh, BACKUP_GROUP_ATTR.format(k), sparse.bone_indices[:, k], "INT")
            bridge.write_point_attribute(mesh, BACKUP_WEIGHT_ATTR.format(k), sparse.weights[:, k])
        for k in range(sparse.slot_count, old_slots):
            bridge.remove_attribute(mesh, BACKUP_GROUP_ATTR.format(k))
            bridge.remove_attribute(mesh, BACKUP_WEIGHT_ATTR.format(k))
        mesh[BACKUP_GROUPS] = self.names
        mesh[BACKUP_WRITTEN] = self.written or []
        mesh[BACKUP_EDITED] = self.edited
        mesh[BACKUP_VERTICES] = len(mesh.vertices)


def _stored_names(mesh, key: str, what: str = "group names") -> list[str]:
    """A list-of-strings custom property Limit keeps on the mesh; InvalidRigError when it is anything else."""
    value = mesh[key]
    items = value.to_list() if hasattr(value, "to_list") else value
    if isinstance(items, (str, bytes)) or not isinstance(items, (list, tuple)) or not all(isinstance(i, str) for i in items):
        raise _damaged(mesh, key, f"it should be a list of {what}")
    return list(items)


def _damaged(mesh, key: str, what: str, kind: str = "custom property") -> InvalidRigError:
    return InvalidRigError(
        f"Mesh '{mesh.name}': the {kind} '{key}' that Limit Influences keeps for Restore is damaged ({what}); "
        f"undo its edit, or delete the custom properties {', '.join(BACKUP_PROPERTIES)} to start afresh "
        "(the weights Limit replaced are then lost)."
    )


def _merged_backup(mesh, group_names: list[str], old: np.ndarray, new: np.ndarray, changed: list[int]) -> WeightBackup:
    """The backup after this Limit: earlier entries kept, the groups it changes for the first time added.

    old, new : (V, G) float32 weights before and after this Limit, columns in ``group_names`` order
    changed  : the columns this Limit changes
    """
    stored = WeightBackup.read(mesh)
    if stored is None:
        stored = WeightBackup([], np.zeros((len(old), 0), np.float32), [], [])
    if stored.written is None:
        # Saved before fingerprints: every group then, whether Limit changed it or not. What
        # this Limit writes is fingerprinted below; the others' last write is unknown.
        stored.written = [""] * len(stored.names)
    column = {name: g for g, name in enumerate(group_names)}
    names, written, edited = list(stored.names), list(stored.written), list(stored.edited)
    same_vertices = stored.vertex_count in (None, len(old))
    for b, name in enumerate(names):
        g = column.get(name)
        if g is not None and written[b] and name not in edited:
            if not same_vertices or weight_fingerprint(old[:, g]) != written[b]:
                edited.append(name)
    added = [g for g in changed if group_names[g] not in stored.names]
    weights = np.concatenate([stored.weights, old[:, added]], axis=1)
    names += [group_names[g] for g in added]
    written += [""] * len(added)
    index = {name: b for b, name in enumerate(names)}
    for g in changed:
        written[index[group_names[g]]] = weight_fingerprint(new[:, g])
    return WeightBackup(names, np.ascontiguousarray(weights, np.float32), written, edited)


def _pose_set(rig, scene, frames: list[int] | None):
    """Input positions (V, 3) float32 and mesh-space deform matrices (P, B, 4, 4) float64.

    A step generator (operators/jobs.py): yields after each frame read.
    """
    depsgraph = bpy.context.evaluated_depsgraph_get()
    positions = rig.input_positions(depsgraph)
    if frames:
        stack = []
        with restored_frame(scene):
            for frame in frames:
                scene.frame_set(frame)
                stack.append(rig.mesh_space_matrices(bpy.context.evaluated_depsgraph_get()))
                yield
        return positions, np.stack(stack), f"frames {frames[0]}-{frames[-1]} ({len(frames)})"
    pose = rig.poses(depsgraph)[0]
    heads = pose.rest_matrices[:, :3, 3]
    sampled = sample_bone_rotations(heads, SAMPLED_POSES, np.radians(60.0), seed=0)
    full = np.zeros(sampled.shape[:2] + (4, 4))
    full[..., :3, :] = sampled
    full[..., 3, 3] = 1.0
    return positions, in_mesh_space(pose.postmat, full), f"{SAMPLED_POSES} sampled rotations up to 60 degrees"


def capping_step_count(frames: list[int] | None, compare_method: str | None) -> int:
    """The steps `capping_steps` takes: the rig read, each frame, the capping, the comparison, the report."""
    return 3 + len(frames or ()) + (compare_method is not None)


def _moved_before_armature(obj, rig) -> list[dict]:
    """``not_in_stream`` entries for what moves the vertices before the armature: modifiers, the user's shape keys.

    The stream is weights; skinned from the Basis (the mesh's rest) it misses these. Active
    keys are those not muted and not at 0 now, or whose value is animated.
    """
    found = [
        {
            "source": f"modifier '{name}'",
            "setting": "modifier_before_armature",
            "effect": "moves the vertices before the Armature modifier: the stream skinned from the Basis misses "
            "it; an NPZ export carries the moved shape as rest_positions only when it is the same on every "
            "baked frame (rest_moved_by), else names it (rest_varies_by)",
        }
        for name in (rig.modifiers_before.names if rig.modifiers_before is not None else ())
    ]
    key = obj.data.shape_keys
    animated = compat.animated_data_paths(key) if key is not None else set()
    for block in key.key_blocks if key is not None else ():
        if block == key.reference_key or is_baked_key_name(block.name) or block.mute:
            continue
        if block.value != 0 or f'key_blocks["{bpy.utils.escape_identifier(block.name)}"].value' in animated:
            found.append(
                {
                    "source": f"shape key '{block.name}'",
                    "setting": "shape_key",
                    "effect": "moves the vertices before the Armature modifier (value not 0, or animated): the "
                    "stream skinned from the Basis misses it; an NPZ export carries the moved shape as "
                    "rest_positions only when it is the same on every baked frame (rest_moved_by), else "
                    "names it (rest_varies_by)",
                }
            )
    return found


def _not_in_stream(obj, deform, rig) -> list[dict]:
    """What the armature does in Blender that a Direct3D blend stream cannot hold (the report's ``not_in_stream``).

    The stream, and the error Limit measures, are linear blending of the capped weights, which is
    what D3D's vertex blending computes; where Blender does more, the stream moves vertices otherwise.
    What moves the vertices before the armature comes first (`_moved_before_armature`).
    """
    source = deforming_armatures(obj)[0]
    found = _moved_before_armature(obj, rig)
    if deform.preserve_volume:
        found.append(
            {
                "source": source.label,
                "setting": "use_deform_preserve_volume",
                "effect": "Blender blends dual quaternions here; the stream and this error are linear blending",
            }
        )
    if deform.mask is not None:
        found.append(
            {
                "source": source.label,
                "setting": "vertex_group",
                "group": source.modifier.vertex_group,
                "effect": "Blender scales each vertex's deformation by this group's weight; the stream has no "
                "per-vertex factor and moves those vertices fully, and this error is measured without it",
            }
        )
    return found


def capping_steps(
    obj,
    scene,
    max_influences: int,
    method: str,
    quantize: str,
    frames: list[int] | None,
    compare_method: str | None = None,
    envelopes_as_weights: bool = False,
):
    """Compute the capped weights and the report, as steps (operators/jobs.py); returns the CappingPlan.

    It writes nothing. compare_method: another capping method whose error the report gives too,
    under ``comparison``, capped from the same read of the rig; envelopes_as_weights: turn the bone
    envelopes' influence into weights first (`rig.envelope_weights`), its error under ``envelope_weights``.
    """
    require_mesh(obj)
    require_editable(obj)
    require_no_temporary_names(obj)
    MAX_INFLUENCES.validate(max_influences)  # the one range check, for a Python caller too (bpy clamps the operator's)
    with read_rig(obj, scene) as rig:
        deform = require_one_weighted_armature(rig, "cap influences", envelopes_as_weights=envelopes_as_weights)
        source_influences, conversion = deform.influences, None
        if deform.envelopes is not None:
            source_influences, conversion = envelope_weights(rig, scene, frames)
        armature = rig.armatures[0]
        if frames and armature.data.pose_position == "REST":
            # Every frame would be the rest pose: the error measured 0 and OPTIMAL fitted to nothing.
            raise InvalidRigError(
                f"Armature '{armature.name}' is in Rest Position, so every frame is the rest pose: Limit Influences "
                f"measures (and fits) the capped weights of '{obj.name}' on those frames; switch it to Pose Position."
            )
        group_names = list(rig.group_names)
        written = [STREAM_WEIGHTS, STREAM_INDICES, HEATMAP] + _backup_attribute_names(len(group_names) + 1)
        require_free_attribute_names(obj, written, "Limit Influences")
        all_weights = rig.reader.read_weights(group_names)
        yield
        if frames:
            # The pose set: (P, B, 4, 4) float64, held twice while it is stacked.
            bones = len(deform.bone_names)
            require_memory(_LIMIT, f"the pose set of {len(frames)} frames x {bones} bones", 2 * 128 * len(frames) * bones)
        positions, matrices, pose_source = yield from _pose_set(rig, scene, frames)
    # The engine alone (OPTIMAL: seconds on big meshes): on a worker thread in the modal path.
    capped = yield Offload(
        lambda: cap_influences(source_influences, max_influences, method, positions, matrices[:, :, :3, :], quantize)
    )

    column = {name: g for g, name in enumerate(group_names)}
    # Bones without a group (envelopes only) carry no weight: envelope_weights refuses otherwise.
    with_group = [b for b, name in enumerate(deform.bone_names) if name in column]
    bone_columns = [column[deform.bone_names[b]] for b in with_group]
    new_weights = all_weights.copy()
    new_weights[:, bone_columns] = capped.influences.to_dense(len(deform.bone_names))[:, with_group]
    report = capped.report.to_dict()
    report.update(
        {
            "object": obj.name,
            "poses": pose_source,
            "orphan_groups": rig.ignored_groups,
            "diagonal": bounding_diagonal(positions),
            "locked_groups_changed": _locked_groups_changed(obj, group_names, all_weights, new_weights),
        }
    )
    if conversion is not None:
        report["envelope_weights"] = conversion
    report["not_in_stream"] = _not_in_stream(obj, deform, rig)
    source = fingerprint_from_influences(capped.influences, deform.bone_names, bridge.read_face_corners(obj.data))
    changed = [
        g for g in range(len(group_names)) if not np.array_equal(all_weights[:, g].view(np.uint32), new_weights[:, g].view(np.uint32))
    ]
    backup = _merged_backup(obj.data, group_names, all_weights, new_weights, changed) if changed else None
    shared_with = other_users(obj)
    report["groups_changed"] = [group_names[g] for g in changed]
    report["shared_with"] = shared_with
    if compare_method is not None:
        other = yield Offload(
            lambda: cap_influences(source_influences, max_influences, compare_method, positions, matrices[:, :, :3, :], quantize)
        )
        report["comparison"] = {method: report["error"], compare_method: other.report.to_dict()["error"]}
    return CappingPlan(
        obj,
        group_names,
        all_weights,
        new_weights,
        capped,
        deform.bone_names,
        capped.vertex_error,
        pose_source,
        report,
        source,
        [group_names[g] for g in changed],
        backup,
        shared_with,
    )


def _locked_groups_changed(obj, group_names: list[str], old: np.ndarray, new: np.ndarray) -> list[str]:
    """Names of locked groups (lock_weight) whose weights capping changes.

    old, new : (V, G) float32 weights, columns in ``group_names`` order

    They are rewritten all the same, as Blender's own Limit Total, Clean and
    Quantize do (measured in bpy 5.0.1); the operator warns.
    """
    locked = [g for g, name in enumerate(group_names) if obj.vertex_groups[name].lock_weight]
    return [group_names[g] for g in locked if not np.array_equal(old[:, g], new[:, g])]


def _write_stream(mesh, plan: CappingPlan) -> list[str]:
    """The capped blend stream as mesh attributes; returns warnings."""
    warnings = []
    k = plan.capped.max_influences
    explicit = np.zeros((mesh.vertices.__len__(), 3), np.float32)
    explicit[:, : k - 1] = plan.capped.explicit_weights
    bridge.write_point_vectors(mesh, STREAM_WEIGHTS, explicit)
    if len(plan.bone_names) <= 256:
        indices = np.zeros((len(explicit), 4), np.int32)
        indices[:, :k] = plan.capped.blend_indices()
        packed = pack_d3dcolor_indices(indices).view(np.int32)
        bridge.write_point_attribute(mesh, STREAM_INDICES, packed, "INT")
    else:
        warnings.append(
            f"{len(plan.bone_names)} bones: the packed 8-bit index stream is not written (it needs 16-bit indices)"
        )
    mesh[STREAM_BONES] = list(plan.bone_names)
    mesh[STREAM_MAX_INFLUENCES] = k
    mesh[STREAM_SOURCE] = plan.source
    return warnings


def _stored_slot_count(mesh) -> int:
    slots = 0
    while BACKUP_GROUP_ATTR.format(slots) in mesh.attributes:
        slots += 1
    return slots


def _backup_attribute_names(slot_count: int) -> list[str]:
    return [f.format(k) for k in range(slot_count) for f in (BACKUP_GROUP_ATTR, BACKUP_WEIGHT_ATTR)]


def zero_members(plan) -> np.ndarray:
    """(V, len(rewritten)) bool: the members of weight 0 of the groups a plan rewrites, read once, before any write."""
    if plan.changed_zero_members is None:
        plan.changed_zero_members = vertex_groups.read_zero_weight_members(plan.obj, list(_rewritten(plan)))
    return plan.changed_zero_members


def _rewritten(plan) -> list[str]:
    return plan.changed if isinstance(plan, CappingPlan) else plan.targets


def _capping_rollback(plan: CappingPlan) -> Transaction:
    """Puts back everything apply_capping may write, if what follows it fails."""
    old_slots = _stored_slot_count(plan.obj.data)
    slots = max(old_slots, plan.backup.slot_count if plan.backup is not None else 0)
    return Transaction(
        plan.obj,
        plan.group_names,
        plan.all_weights if plan.changed else None,
        attributes=[STREAM_INDICES, STREAM_WEIGHTS, HEATMAP] + _backup_attribute_names(slots),
        properties=list(_PROPERTIES),
        rewritten=plan.changed,
        zero_members=zero_members(plan),
    )


def apply_capping(plan: CappingPlan, write_heatmap: bool) -> list[str]:
    """The write phase, rolled back whole if any step fails. Returns warnings.

    The groups are not rewritten when nothing in them would change.
    """
    mesh = plan.obj.data
    warnings = []
    change_groups = bool(plan.changed)
    old_slots = _stored_slot_count(mesh)
    with _capping_rollback(plan):
        if change_groups:
            plan.backup.write(mesh, old_slots)
            columns = [plan.group_names.index(name) for name in plan.changed]
            vertex_groups.replace_vertex_groups(
                plan.obj, plan.new_weights[:, columns], plan.changed, zero_members=zero_members(plan)
            )
        warnings += _write_stream(mesh, plan)
        if write_heatmap:
            top = float(plan.vertex_error.max(initial=0.0))
            bridge.write_point_colors(mesh, HEATMAP, heat_colors(plan.vertex_error / top if top > 0 else plan.vertex_error))
    return warnings


def has_backup(mesh) -> bool:
    return BACKUP_GROUPS in mesh


@dataclass
class RestorePlan:
    """What restore_influences puts back, decided before anything is written.

    weights  : (V, len(targets)) float32, the weights to put back
    targets  : the groups written, by their current names
    restored : backup name -> current name of each group put back
    edited   : groups put back although their weights changed since Limit wrote them (painted over)
    deleted  : groups Limit changed that were deleted since: they stay deleted
    kept     : the current groups Restore leaves exactly as they are
    legacy   : the backup predates fingerprints, so edits since Limit cannot be told apart
    vertices_changed : vertices were added or deleted since Limit: the saved weights of the
               vertices there now are put back, and edits since cannot be told apart
    """

    obj: bpy.types.Object
    weights: np.ndarray
    targets: list[str]
    restored: dict[str, str]
    edited: list[str]
    deleted: list[str]
    kept: list[str]
    shared_with: list[str]
    legacy: bool
    current_names: list[str]
    current: np.ndarray
    slots: int
    vertices_changed: bool = False
    # (V, len(targets)) bool: their members of weight 0 before the write (read once, `zero_members`).
    changed_zero_members: np.ndarray | None = None

    def report(self) -> dict:
        return {
            "object": self.obj.name,
            "vertices": len(self.obj.data.vertices),
            "restored_groups": [self.restored[name] for name in self.restored],
            "renamed_groups": {old: new for old, new in self.restored.items() if old != new},
            "edited_since_limit": self.edited,
            "deleted_since_limit": self.deleted,
            "kept_groups": self.kept,
            "shared_with": self.shared_with,
            "edits_detectable": not (self.legacy or self.vertices_changed),
            "vertices_changed_since_limit": self.vertices_changed,
        }

    def warnings(self) -> list[str]:
        def names(items) -> str:
            return ", ".join(f"'{n}'" for n in items)

        found = []
        if self.edited:
            found.append(f"put back although painted since Limit (those edits are undone): {names(self.edited)}")
        if self.deleted:
            found.append(f"deleted since Limit, left deleted: {names(self.deleted)}")
        renamed = [f"'{old}' as '{new}'" for old, new in self.restored.items() if old != new]
        if renamed:
            found.append(f"renamed since Limit, put back under the new name: {', '.join(renamed)}")
        if self.legacy:
            found.append("weights saved by an earlier vblend: edits since Limit cannot be detected")
        if self.vertices_changed:
            found.append(
                "vertices were added or deleted since Limit: the saved weights of the vertices there now are put "
                "back, and edits since Limit cannot be detected"
            )
        if self.shared_with:
            found.append(f"the mesh is shared: {names(self.shared_with)} change too")
        return found


def plan_restore(obj) -> RestorePlan:
    """Decide which groups Restore puts back (see the module docstring); nothing is written."""
    require_mesh(obj)
    require_editable(obj)
    require_no_temporary_names(obj)
    mesh = obj.data
    backup = WeightBackup.read(mesh)
    if backup is None:
        raise InvalidRigError(f"Mesh '{obj.name}' has no weights saved by vblend.limit_influences to restore.")
    current_names = [g.name for g in obj.vertex_groups]
    with vertex_groups.DeformInputReader(obj, bpy.context.scene) as reader:
        current = reader.read_weights(current_names)
    column = {name: g for g, name in enumerate(current_names)}
    fingerprints = [weight_fingerprint(current[:, g]) for g in range(len(current_names))]
    written = backup.written or [""] * len(backup.names)
    empty = weight_fingerprint(np.zeros(len(mesh.vertices), np.float32))
    vertices_changed = backup.vertex_count is not None and backup.vertex_count != len(mesh.vertices)
    if vertices_changed:
        written = [""] * len(backup.names)  # fingerprints of other vertices: they tell nothing now
    restored, edited, deleted, picks = {}, [], [], []
    for b, name in enumerate(backup.names):
        target = name if name in column else None
        if target is None and written[b] and written[b] != empty:
            # Renamed (a bone rename renames its group): the one other group holding what Limit wrote.
            carriers = [n for g, n in enumerate(current_names) if fingerprints[g] == written[b] and n not in backup.names]
            target = carriers[0] if len(carriers) == 1 and carriers[0] not in restored.values() else None
        if target is None:
            deleted.append(name)
            continue
        g = column[target]
        if np.array_equal(current[:, g].view(np.uint32), backup.weights[:, b].view(np.uint32)):
            continue  # already as it was: nothing to write
        if name in backup.edited or (written[b] and fingerprints[g] != written[b]):
            edited.append(target)
        restored[name] = target
        picks.append(b)
    targets = list(restored.values())
    return RestorePlan(
        obj=obj,
        weights=np.ascontiguousarray(backup.weights[:, picks], np.float32),
        targets=targets,
        restored=restored,
        edited=edited,
        deleted=deleted,
        kept=[n for n in current_names if n not in targets],
        shared_with=other_users(obj),
        legacy=backup.written is None or "" in backup.written,
        current_names=current_names,
        current=current,
        slots=_stored_slot_count(mesh),
        vertices_changed=vertices_changed,
    )


def _restore_rollback(plan: RestorePlan) -> Transaction:
    return Transaction(
        plan.obj,
        plan.current_names,
        plan.current,
        attributes=[STREAM_INDICES, STREAM_WEIGHTS, HEATMAP] + _backup_attribute_names(plan.slots),
        properties=list(_PROPERTIES),
        rewritten=plan.targets,
        zero_members=zero_members(plan),
    )


def apply_restore(plan: RestorePlan) -> None:
    """Put the planned groups back and remove what Limit stored; everything is put back if a step fails."""
    obj, mesh = plan.obj, plan.obj.data
    with _restore_rollback(plan):
        vertex_groups.replace_vertex_groups(obj, plan.weights, plan.targets, zero_members=zero_members(plan))
        for k in range(plan.slots):
            bridge.remove_attribute(mesh, BACKUP_GROUP_ATTR.format(k))
            bridge.remove_attribute(mesh, BACKUP_WEIGHT_ATTR.format(k))
        for name in (STREAM_INDICES, STREAM_WEIGHTS, HEATMAP):
            bridge.remove_attribute(mesh, name)
        for key in _PROPERTIES:
            if key in mesh:
                del mesh[key]


def over_limit_mask(obj, scene, max_influences: int) -> np.ndarray:
    """(V,) bool: vertices with more than max_influences non-zero deform weights."""
    with read_rig(obj, scene) as rig:
        counts = np.zeros(len(obj.data.vertices), np.int32)
        for influences in rig.influences_now(bpy.context.evaluated_depsgraph_get()):  # envelopes at this frame
            counts = np.maximum(counts, influences.counts())
    return counts > max_influences


def _frames_for(obj, scene, use_action_range, start, end, step) -> list[int] | None:
    """The pose-set frames, or None to sample rotations when there is no animation."""
    if use_action_range:
        return action_frames(obj, step, _LIMIT)
    return frame_range(start, end, step, _LIMIT)


@dataclass(eq=False)
class LimitPlan:
    """What `apply_limit` writes: the capping plan and how the operator was asked to run.

    warnings : filled by `apply_limit`, for the operator's report
    """

    capping: CappingPlan
    frames: list[int] | None
    method: str
    write_heatmap: bool
    report_path: str
    warnings: list[str] = field(default_factory=list)
    settings: dict = field(default_factory=dict)  # the report's echo of the options


def plan_limit(obj, scene, values) -> StepJob:
    """Limit's plan as a StepJob (the verb's entry point); its result is a LimitPlan.

    values : the operator's properties, or the command line's namespace
    """
    require_mesh(obj)
    frames = _frames_for(obj, scene, uses_action_range(values), values.frame_start, values.frame_end, values.frame_step)
    other = ("DROP_LOWEST" if values.method == "OPTIMAL" else "OPTIMAL") if values.compare_methods else None
    envelopes = bool(getattr(values, "use_envelopes_as_weights", False))
    steps = capping_steps(obj, scene, values.max_influences, values.method, values.quantize, frames, other, envelopes)
    report_path = getattr(values, "report_path", "") or ""

    def limit_plan(plan: CappingPlan) -> LimitPlan:
        settings = verbs.settings_echo("limit_influences", values)
        return LimitPlan(plan, frames, values.method, bool(values.write_heatmap), report_path, settings=settings)

    return StepJob(steps, capping_step_count(frames, other), limit_plan, label=f"Limit Influences '{obj.name}'")


def apply_limit(limit: LimitPlan) -> dict:
    """Write the capped weights, the stream, the heatmap and the JSON report, all or nothing; the report dict."""
    plan, report = limit.capping, limit.capping.report
    report["settings"] = limit.settings
    with _capping_rollback(plan):
        warnings = apply_capping(plan, limit.write_heatmap)
        if limit.report_path:
            # Last, once the mesh holds what it describes; a failure puts the mesh back too.
            write_json_report(limit.report_path, report, "limit")
    if plan.shared_with:
        names = ", ".join(f"'{name}'" for name in plan.shared_with)
        warnings.append(f"the mesh is shared: {names} use the same weights and now have them capped too")
    if report["locked_groups_changed"]:
        names = ", ".join(f"'{name}'" for name in report["locked_groups_changed"])
        warnings.append(f"locked groups rewritten, as Blender's Limit Total does: {names}")
    if limit.frames is None and limit.method == "OPTIMAL":
        # Measured on the real rigs: a fit to sampled rotations can do
        # worse than DROP_LOWEST on the animation that comes later.
        warnings.append("no action: OPTIMAL fitted to sampled rotations, not to real poses")
    for item in report["not_in_stream"]:
        if item["setting"] in ("modifier_before_armature", "shape_key"):
            warnings.append(f"the blend stream leaves out {item['source']}, which {item['effect']}")
            continue
        setting = "Preserve Volume" if item["setting"] == "use_deform_preserve_volume" else f"vertex group '{item['group']}'"
        warnings.append(f"the blend stream leaves out {setting} of {item['source']}: {item['effect']}")
    conversion = report.get("envelope_weights")
    if conversion is not None:
        warnings.append(
            f"{conversion['vertices']} vertices moved by envelopes now have weights "
            f"(max error {conversion['max_error']:.3g} on {conversion['measured_on']})"
        )
    limit.warnings = warnings
    return report


class VBLEND_OT_limit_influences(verbs.VerbJobOperator, bpy.types.Operator):
    """Cap every vertex at 1 to 4 bone influences (D3D vertex blending), keeping the originals (Esc cancels)"""

    bl_idname = "vblend.limit_influences"
    bl_label = "Limit Influences"
    bl_options = {"REGISTER", "UNDO"}
    job_status = "Limiting influences"
    # Its properties come from the verb's options (below; `verbs.add_option_properties`).

    poll = mesh_poll()

    def reported(self, context, limit: LimitPlan, report: dict) -> set[str]:
        obj = context.active_object
        warnings = limit.warnings
        if self.write_heatmap:
            show_color_attribute(context)
        error = report["error"] or {}
        max_error = error.get("max_error", 0.0)
        self.report(
            {"WARNING"} if warnings else {"INFO"},
            f"'{obj.name}': {report['vertices_over_cap']} vertices over {self.max_influences}, "
            f"{report['vertices_changed']} changed, {report['weights_dropped_total']} weights dropped; "
            f"max error {'not finite' if max_error is None else f'{max_error:.3g}'} over {limit.capping.pose_source}"
            + ("; " + "; ".join(warnings) if warnings else ""),
        )
        return {"FINISHED"}


class VBLEND_OT_restore_influences(bpy.types.Operator):
    """Bring back the weights vblend.limit_influences replaced, bit for bit"""

    bl_idname = "vblend.restore_influences"
    bl_label = "Restore Influences"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        # Restore needs no armature: the weights come from the mesh.
        message = refusal(obj, armature=False)
        if message is None and not has_backup(obj.data):
            message = f"Mesh '{obj.name}' has no weights saved by Limit Influences to restore."
        return poll_with_message(cls, message)

    # report_path: from the verb's options (below).

    def execute(self, context):
        def work():
            obj = context.active_object
            plan = plan_restore(obj)
            with _restore_rollback(plan):
                apply_restore(plan)
                if self.report_path:
                    # Last, once the mesh holds what it describes; a failure puts the mesh back too.
                    write_json_report(self.report_path, plan.report(), "restore")
            warnings = plan.warnings()
            groups = ", ".join(f"'{name}'" for name in plan.targets) or "none (already as they were)"
            self.report(
                {"WARNING"} if warnings else {"INFO"},
                f"'{obj.name}': restored the weights Limit Influences replaced in {groups}; "
                f"{len(plan.kept)} other groups kept as they are" + ("; " + "; ".join(warnings) if warnings else ""),
            )
            return {"FINISHED"}

        return guarded(self, work)


class VBLEND_OT_select_over_limit(bpy.types.Operator):
    """Select the vertices with more bone influences than the limit"""

    bl_idname = "vblend.select_over_limit"
    bl_label = "Select Over Limit"
    bl_options = {"REGISTER", "UNDO"}
    # max_influences: from the verb's options (below), counting up to MAX_COUNTED_INFLUENCES.

    poll = mesh_poll(edit_mode=True)  # it leaves Edit Mode for the write and goes back

    def execute(self, context):
        def work():
            obj = context.active_object
            mask, hidden = select_found(
                obj, lambda: over_limit_mask(obj, context.scene, self.max_influences), select_vertices
            )
            summary = f"{int(mask.sum())} vertices of '{obj.name}' have more than {self.max_influences} influences"
            self.report(*selection_report(obj, summary, hidden, "vertices"))
            return {"FINISHED"}

        return guarded(self, work)


def _within_tolerance(report: dict, values) -> dict:
    """limit --tolerance T: the capping error against T (no --tolerance: passed)."""
    if getattr(values, "tolerance", None) is None:
        return {"passed": True}
    return {"tolerance": values.tolerance, "passed": error_within_tolerance(report.get("error") or {}, values.tolerance)}


verbs.declare(
    verbs.Verb(
        "limit_influences",
        "Limit Influences",
        "MOD_VERTEX_WEIGHT",
        settings={"max_influences": "max_influences", "method": "method", "quantize": "quantize", **verbs.FRAME_SETTINGS},
        menus={"panel": 20, "vertex_group": 10},
        cli="limit",
        help="cap every vertex at N bone influences (vblend.limit_influences)",
        options=(
            MAX_INFLUENCES.variant(cli_help="bone influences kept per vertex"),
            METHOD,
            QUANTIZE,
            FRAMES.variant(cli_help="poses the OPTIMAL fit and the error use (default: the armature's action)"),
            # The command line's own check of the capping error; the operator has no such property.
            TOLERANCE.variant(
                default=None,
                prop=False,
                cli_help="exit 1 when the capping error exceeds this fraction of the diagonal (default: no check)",
            ),
            Option(
                "compare_methods",
                "bool",
                "Compare Methods",
                "Also report the other method's error",
                default=False,
            ),
            Option(
                "write_heatmap",
                "bool",
                "Error Heatmap",
                "Write the per-vertex error as a color attribute",
                default=True,
                flag="--no-heatmap",
                cli_help="do not write the per-vertex error color attribute",
            ),
            Option(
                "use_envelopes_as_weights",
                "bool",
                "Envelopes as Weights",
                "Write the bone envelopes' influence as vertex-group weights first (hardware has no "
                "envelopes); the report gives the conversion's error",
                default=False,
                flag="--envelopes-as-weights",
                cli_help="write the bone envelopes' influence as vertex-group weights first (hardware has no envelopes)",
            ),
            REPORT_PATH,
        ),
        plan=plan_limit,
        apply=apply_limit,
        passed=_within_tolerance,
        changes_file=True,
    )
)
verbs.declare(
    verbs.Verb(
        "restore_influences", "Restore Influences", "LOOP_BACK", menus={"panel": 30, "vertex_group": 20}, options=(REPORT_PATH,)
    )
)
verbs.declare(
    verbs.Verb(
        "select_over_limit",
        "Select Over Limit",
        "RESTRICT_SELECT_OFF",
        settings={"max_influences": "max_influences"},
        menus={"facts": 20, "vertex_group": 30},
        # A count to find, not a cap to keep: any count a mesh may have.
        options=(
            MAX_INFLUENCES.variant(
                max=MAX_COUNTED_INFLUENCES, help="Select the vertices with more bone influences than this"
            ),
        ),
    )
)

classes = (VBLEND_OT_limit_influences, VBLEND_OT_restore_influences, VBLEND_OT_select_over_limit)
