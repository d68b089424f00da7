"""A mesh's Armature modifiers as arrays, evaluated as Blender's stack does.

Matrix convention (as mathutils): column vectors, ``M @ p``; 4x4 float64.

Per modifier (armature_deform.cc):
- the mesh-local input goes through ``premat = inverse(postmat)`` into the
  armature's space, is blended there, and comes back through
  ``postmat = inverse(mesh.matrix_world) @ armature.matrix_world``;
- the modifier's vertex group (after Invert) scales the displacement;
- with Multi Modifier, when the modifier directly follows another Armature
  modifier, it skins the input of the first modifier of that run and mixes:
  ``out = q * prev_out + (1 - q) * skin(first_in)``, ``q = 1 - group weight``
  (``q = 0`` without a group, so the result replaces the previous one).

Linear blending is affine in the matrices, so premat and postmat fold into
each bone's matrix; dual quaternions are not, so those vertices are moved
into armature space and back.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .bbone import BBoneDeformer, BBonePose, BBoneRig, virtual_matrices
from .dq_order import order_sensitive_vertices
from .dual_quaternion import DualQuaternionPlan, bone_dual_quaternions
from .envelope import EnvelopeRig
from .influences import Influences
from .skinning import LinearBlendPlan

__all__ = ["ArmatureDeform", "ModifierPose", "DeformStack", "in_mesh_space"]


@dataclass(frozen=True, eq=False)
class ArmatureDeform:
    """One Armature modifier (or a parent's implicit one), fixed across frames.

    influences  : (V, K) indices into ``bone_names``, weights float32 as stored
    bone_names  : the deform bones the influences index, in index order
    mask        : (V,) float32 or None, the modifier's group weight after Invert
    bbones      : the B-Bones (Straight or Curved mapping) among ``bone_names`` that
                  some vertex uses, or None; their vertices blend per segment
    envelopes   : where bone envelopes act (vertices in no deforming group,
                  Envelope Multiply), or None; the weights then follow the
                  input positions, frame by frame
    weight_order: the order of each vertex's slots, which Preserve Volume adds
                  in: 'JOINED' (the order it joined its groups, as Blender) or
                  'GROUP' (group order: Blender's order could not be read)
    """

    name: str
    armature_name: str
    influences: Influences
    bone_names: tuple[str, ...]
    mask: np.ndarray | None = None
    preserve_volume: bool = False
    multi_modifier: bool = False
    bbones: BBoneRig | None = None
    envelopes: EnvelopeRig | None = None
    weight_order: str = "GROUP"

    def __post_init__(self) -> None:
        if self.mask is not None and self.mask.shape != (self.influences.vertex_count,):
            raise ValueError(f"mask must be ({self.influences.vertex_count},), got {self.mask.shape}.")
        idx = self.influences.bone_indices
        if idx.size and int(idx.max(initial=-1)) >= len(self.bone_names):
            raise ValueError(f"bone index {int(idx.max())} out of range for {len(self.bone_names)} bones.")


@dataclass(frozen=True, eq=False)
class ModifierPose:
    """One modifier's matrices at one frame.

    deform_matrices : (B, 4, 4) float64, ``pose_bone.matrix @ inverse(bone.matrix_local)``
    postmat         : (4, 4) float64, ``inverse(mesh.matrix_world) @ armature.matrix_world``
    rest_matrices   : (B, 4, 4) float64 or None, ``bone.matrix_local``; dual
                      quaternions need it to split off a scaled bone's scale
    bbone_pose      : the B-Bones' joint matrices, when the modifier has ``bbones``
    """

    deform_matrices: np.ndarray
    postmat: np.ndarray
    rest_matrices: np.ndarray | None = None
    bbone_pose: BBonePose | None = None


def in_mesh_space(postmat: np.ndarray, matrices: np.ndarray) -> np.ndarray:
    """(..., B, 4, 4) float64: ``postmat @ m @ inverse(postmat)`` for each matrix m.

    postmat  : (4, 4) float, ``inverse(mesh.matrix_world) @ armature.matrix_world``
    matrices : (..., B, 4, 4) float, armature-space deform matrices (chan)

    Linear blending applies the results to mesh-local positions directly.
    """
    postmat = np.asarray(postmat, np.float64)
    return postmat @ np.asarray(matrices, np.float64) @ np.linalg.inv(postmat)


def _transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(4, 4) float64 applied to (V, 3) float -> (V, 3) float64."""
    return points.astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


@dataclass(eq=False)
class DeformStack:
    """The ordered Armature modifiers of one mesh."""

    modifiers: tuple[ArmatureDeform, ...]
    # Set True to collect, per Preserve Volume modifier index, the (V,) bool vertices whose
    # result could depend on the order of their weights, over every frame evaluated (dq_order).
    track_order: bool = False
    order_sensitive: dict = field(default_factory=dict, repr=False)
    _plans: dict = field(default_factory=dict, repr=False)

    def _note_order(self, index: int, influences: Influences, matrices: np.ndarray, rest: np.ndarray | None) -> None:
        """matrices, rest : (B', 4, 4) the deform and rest matrices ``influences`` index (B' bones or virtual bones)."""
        quats = bone_dual_quaternions(matrices, rest).quat
        found = order_sensitive_vertices(influences, quats)
        seen = self.order_sensitive.get(index)
        self.order_sensitive[index] = found if seen is None else seen | found

    def _plan(self, key, influences: Influences, build):
        """The plan ``build(influences)``, kept while the influences stay the same (envelopes change them)."""
        entry = self._plans.get(key)
        if entry is not None:
            kept, plan = entry
            if kept is influences or (
                np.array_equal(kept.bone_indices, influences.bone_indices) and np.array_equal(kept.weights, influences.weights)
            ):
                return plan
        plan = build(influences)
        self._plans[key] = (influences, plan)
        return plan

    def _skin(
        self, index: int, positions: np.ndarray, pose: ModifierPose, mask: np.ndarray | None, out: np.ndarray | None = None
    ) -> np.ndarray:
        """(V, 3) float32 mesh-local in -> (V, 3) float32 mesh-local out (written into ``out`` when given)."""
        mod = self.modifiers[index]
        if out is not None and (mod.bbones is not None or mod.preserve_volume):
            out[:] = self._skin(index, positions, pose, mask)
            return out
        bones = len(mod.bone_names)
        postmat = np.asarray(pose.postmat, np.float64)
        premat = np.linalg.inv(postmat)
        chan = np.asarray(pose.deform_matrices, np.float64)
        influences, local = mod.influences, None
        if mod.envelopes is not None or mod.bbones is not None or mod.preserve_volume:
            local = _transform_points(premat, positions).astype(np.float32)
        if mod.envelopes is not None:
            # Envelope factors are taken at the armature-space input.
            influences = mod.envelopes.influences(mod.influences, local)
        if mod.bbones is not None:
            # Segments are picked from the armature-space input: blend there.
            deformer = self._plan(
                ("bbone", index),
                influences,
                lambda inf: BBoneDeformer(inf, bones, mod.bbones, mask, mod.preserve_volume),
            )
            moved = deformer.deform(local, chan, pose.bbone_pose, pose.rest_matrices)
            if self.track_order and mod.preserve_volume:
                joints = virtual_matrices(chan, pose.bbone_pose.joint_deform)
                self._note_order(index, deformer.expanded(local), joints, virtual_matrices(pose.rest_matrices, pose.bbone_pose.joint_rest))
            return _transform_points(postmat, moved).astype(np.float32)
        if mod.preserve_volume:
            if self.track_order:
                self._note_order(index, influences, chan, pose.rest_matrices)
            plan = self._plan(("preserve_volume", index), influences, lambda inf: DualQuaternionPlan(inf, bones, mask))
            moved = plan.deform(local, chan, pose.rest_matrices)
            return _transform_points(postmat, moved).astype(np.float32)
        return self._plan(("linear", index), influences, lambda inf: LinearBlendPlan(inf, bones, mask)).deform(
            positions, in_mesh_space(postmat, chan), out=out
        )

    def evaluate(self, positions: np.ndarray, poses: list[ModifierPose], out: np.ndarray | None = None) -> np.ndarray:
        """Run the stack on the first modifier's input.

        positions : (V, 3) float32, mesh-local coordinates after shape keys
        poses     : one ModifierPose per modifier, in stack order
        out       : (V, 3) float32 or None, where to write the result (a frame loop's buffer)
        returns   : (V, 3) float32 (``out`` when given)
        """
        if len(poses) != len(self.modifiers):
            raise ValueError(f"expected {len(self.modifiers)} modifier poses, got {len(poses)}.")
        if out is not None and len(self.modifiers) == 1:
            # One modifier, the common rig: a linear kernel writes straight into out.
            return self._skin(0, np.asarray(positions, np.float32), poses[0], self.modifiers[0].mask, out=out)
        result = self._evaluate(positions, poses)
        if out is None:
            return result
        out[:] = result
        return out

    def evaluate_frames(
        self, positions: np.ndarray | list[np.ndarray], frame_poses: list[list[ModifierPose]], out: np.ndarray | None = None
    ) -> np.ndarray:
        """`evaluate` of several frames.

        positions   : (V, 3) float32, the first modifier's input on every frame, or
                      a list of one such array per frame
        frame_poses : per frame, its ModifierPose per modifier
        out         : (F, V, 3) float32 or None
        returns     : (F, V, 3) float32 (``out`` when given)

        When every frame has the same input (one array, or the same array
        object each frame) and the stack is one linear modifier without
        envelopes or B-Bones (the common rig), the frames blend together
        (`LinearBlendPlan.deform_frames`); otherwise frame by frame.
        """
        inputs = positions if isinstance(positions, list) else [positions] * len(frame_poses)
        if len(inputs) != len(frame_poses):
            raise ValueError(f"expected {len(frame_poses)} input arrays, got {len(inputs)}.")
        if out is None:
            vertex_count = len(inputs[0]) if inputs else (0 if isinstance(positions, list) else len(positions))
            out = np.empty((len(frame_poses), vertex_count, 3), np.float32)
        shared = inputs and all(p is inputs[0] for p in inputs)
        if shared and len(self.modifiers) == 1 and self._plain_linear(self.modifiers[0]):
            mod = self.modifiers[0]
            plan = self._plan(("linear", 0), mod.influences, lambda inf: LinearBlendPlan(inf, len(mod.bone_names), mod.mask))
            if any(len(poses) != 1 for poses in frame_poses):
                raise ValueError("expected 1 modifier pose per frame.")
            matrices = np.stack([in_mesh_space(poses[0].postmat, poses[0].deform_matrices) for poses in frame_poses])
            p = np.asarray(inputs[0], np.float32)
            return plan.deform_frames(p, matrices.reshape(len(frame_poses), len(mod.bone_names), 4, 4), out=out)
        for frame, (p, poses) in enumerate(zip(inputs, frame_poses, strict=True)):
            self.evaluate(p, poses, out=out[frame])
        return out

    @staticmethod
    def _plain_linear(mod: ArmatureDeform) -> bool:
        """Whether the modifier's weights are fixed and blended linearly (so frames can blend together)."""
        return mod.envelopes is None and mod.bbones is None and not mod.preserve_volume

    def _evaluate(self, positions: np.ndarray, poses: list[ModifierPose]) -> np.ndarray:
        current = np.asarray(positions, np.float32)
        run_input = current
        for i, (mod, pose) in enumerate(zip(self.modifiers, poses, strict=True)):
            if mod.multi_modifier and i > 0:
                # Blender skins the run's first input without the mask, then
                # mixes with the previous output by (1 - mask).
                skinned = self._skin(i, run_input, pose, None)
                keep_previous = np.zeros(current.shape[0], np.float32) if mod.mask is None else 1.0 - mod.mask
                q = keep_previous.astype(np.float32)[:, None]
                current = (q * current + (1.0 - q) * skinned).astype(np.float32)
            else:
                run_input = current
                current = self._skin(i, current, pose, mod.mask)
        return current
