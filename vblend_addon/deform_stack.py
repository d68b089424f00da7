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

from .bbone import BBoneDeformer, BBonePose, BBoneRig
from .dual_quaternion import DualQuaternionPlan
from .influences import Influences
from .skinning import LinearBlendPlan

__all__ = ["ArmatureDeform", "ModifierPose", "DeformStack"]


@dataclass(frozen=True, eq=False)
class ArmatureDeform:
    """One Armature modifier (or a parent's implicit one), fixed across frames.

    influences  : (V, K) indices into ``bone_names``, weights float32 as stored
    bone_names  : the deform bones the influences index, in index order
    mask        : (V,) float32 or None, the modifier's group weight after Invert
    bbones      : the B-Bones (Straight mapping) among ``bone_names`` that
                  some vertex uses, or None; their vertices blend per segment
    """

    name: str
    armature_name: str
    influences: Influences
    bone_names: tuple[str, ...]
    mask: np.ndarray | None = None
    preserve_volume: bool = False
    multi_modifier: bool = False
    bbones: BBoneRig | None = None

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


def _transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(4, 4) float64 applied to (V, 3) float -> (V, 3) float64."""
    return points.astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


@dataclass(eq=False)
class DeformStack:
    """The ordered Armature modifiers of one mesh."""

    modifiers: tuple[ArmatureDeform, ...]
    _plans: dict = field(default_factory=dict, repr=False)

    def _linear_plan(self, index: int, mask: np.ndarray | None) -> LinearBlendPlan:
        plan = self._plans.get(index)
        if plan is None:
            mod = self.modifiers[index]
            plan = LinearBlendPlan(mod.influences, len(mod.bone_names), mask)
            self._plans[index] = plan
        return plan

    def _dual_quaternion_plan(self, index: int, mask: np.ndarray | None) -> DualQuaternionPlan:
        key = ("preserve_volume", index)
        plan = self._plans.get(key)
        if plan is None:
            mod = self.modifiers[index]
            plan = DualQuaternionPlan(mod.influences, len(mod.bone_names), mask)
            self._plans[key] = plan
        return plan

    def _skin(
        self, index: int, positions: np.ndarray, pose: ModifierPose, mask: np.ndarray | None, out: np.ndarray | None = None
    ) -> np.ndarray:
        """(V, 3) float32 mesh-local in -> (V, 3) float32 mesh-local out (written into ``out`` when given)."""
        mod = self.modifiers[index]
        if out is not None and (mod.bbones is not None or mod.preserve_volume):
            out[:] = self._skin(index, positions, pose, mask)
            return out
        postmat = np.asarray(pose.postmat, np.float64)
        premat = np.linalg.inv(postmat)
        chan = np.asarray(pose.deform_matrices, np.float64)
        if mod.bbones is not None:
            # Segments are picked from the armature-space input: blend there.
            deformer = self._plans.get(("bbone", index))
            if deformer is None:
                deformer = BBoneDeformer(mod.influences, len(mod.bone_names), mod.bbones, mask, mod.preserve_volume)
                self._plans[("bbone", index)] = deformer
            local = _transform_points(premat, positions).astype(np.float32)
            moved = deformer.deform(local, chan, pose.bbone_pose, pose.rest_matrices)
            return _transform_points(postmat, moved).astype(np.float32)
        if mod.preserve_volume:
            local = _transform_points(premat, positions).astype(np.float32)
            moved = self._dual_quaternion_plan(index, mask).deform(local, chan, pose.rest_matrices)
            return _transform_points(postmat, moved).astype(np.float32)
        folded = postmat @ chan @ premat
        return self._linear_plan(index, mask).deform(positions, folded, out=out)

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
