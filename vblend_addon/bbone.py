"""B-Bone deformation (Straight and Curved mapping), as Blender's Armature modifier does it.

Matrix convention (as mathutils): column vectors, ``M @ p``; 4x4 float64.

What Blender does (armature_deform.cc b_bone_deform, armature.cc
BKE_pchan_bbone_segments_cache_compute, find_bbone_segment_index_straight,
BKE_pchan_bbone_deform_clamp_segment_index), for a bone with n > 1 segments:

- The curve has n + 1 joints a = 0..n, each with a pose matrix ``P_a``
  (``pose_bone.bbone_segment_matrix(a, rest=False)``) and a rest matrix
  ``R_a`` (``rest=True``), in the bone's own space. Joint a deforms with
  ``D_a = chan @ A @ P_a @ inverse(R_a) @ inverse(A)``, ``A = bone.matrix_local``
  and ``chan`` the bone's deform matrix; with Preserve Volume its dual
  quaternion is made with basemat ``normalize(A @ R_a)`` (axis columns scaled
  to length 1) instead of A.
- A vertex at armature-space point co (after premat) picks its joints from
  ``y = (inverse(A) @ co).y`` in float32: ``t = clamp(y / length, 0, 1)``,
  ``s = t * n``, ``index = clamp(floor(s), 0, n - 1)``,
  ``blend = clamp(s - index, 0, 1)``.
- With Curved mapping (armature.cc find_bbone_segment_index_curved) the
  position along the bone comes instead from planes through the rest curve's
  joints (`curved_mapping`, `curved_segment_index`), then is clamped the same way.
- The vertex's weight w on the bone becomes ``w * (1 - blend)`` on joint
  ``index`` and ``w * blend`` on joint ``index + 1``, added in that order (each
  skipped when exactly 0); the vertex's weight total still counts w once.

So a B-Bone is, per vertex, two "virtual bones" of fixed matrices: this module
expands `Influences` over the modifier's bones into influences over virtual
bones (the plain bones first, then every B-Bone's joints), which the ordinary
linear and dual-quaternion kernels then blend. The choice of joints depends on
the vertex's input position, so `BBoneDeformer` recomputes it every frame and
rebuilds its plan only when the choice changed (shape keys that move, objects
that move relative to each other).

Letters: V vertices, K slots, B the modifier's bones, N B-Bones among them,
J = sum(n + 1) joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dual_quaternion import DualQuaternionPlan
from .influences import UNUSED_SLOT, Influences
from .skinning import BLENDER_MIN_CONTRIB, LinearBlendPlan

__all__ = [
    "BBoneRig",
    "BBonePose",
    "CurvedMapping",
    "curved_mapping",
    "curved_segment_index",
    "BBoneDeformer",
    "bbone_pose",
    "segment_index",
    "expand_influences",
    "virtual_matrices",
]


@dataclass(frozen=True, eq=False)
class BBoneRig:
    """The B-Bones among one modifier's deform bones: rest data, fixed.

    bones        : (N,) int32, each B-Bone's index into the modifier's bones, ascending
    segments     : (N,) int32, ``bone.bbone_segments``, each > 1
    lengths      : (N,) float32, ``bone.length`` (rest length)
    rest_inverse : (N, 4, 4) float32, ``inverse(bone.matrix_local)`` as Blender
                   stores it (float32); only its second row (y) is used
    curved       : the boundary planes of the B-Bones with Curved mapping, or
                   None when all have Straight mapping
    """

    bones: np.ndarray
    segments: np.ndarray
    lengths: np.ndarray
    rest_inverse: np.ndarray
    curved: CurvedMapping | None = None

    def __post_init__(self) -> None:
        n = self.bones.shape
        if (
            self.bones.ndim != 1
            or self.segments.shape != n
            or self.lengths.shape != n
            or self.rest_inverse.shape != n + (4, 4)
        ):
            raise ValueError(
                f"BBoneRig needs (N,), (N,), (N,) and (N, 4, 4) arrays, got {self.bones.shape}, "
                f"{self.segments.shape}, {self.lengths.shape} and {self.rest_inverse.shape}."
            )
        if self.bones.dtype != np.int32 or self.segments.dtype != np.int32:
            raise ValueError("BBoneRig bones and segments must be int32.")
        if self.lengths.dtype != np.float32 or self.rest_inverse.dtype != np.float32:
            raise ValueError("BBoneRig lengths and rest_inverse must be float32.")
        if (self.segments < 2).any():
            raise ValueError("every B-Bone needs more than one segment.")
        if not (self.lengths > 0).all():
            raise ValueError("every B-Bone needs a positive rest length.")

    @property
    def count(self) -> int:
        return int(self.bones.shape[0])

    @property
    def joint_offsets(self) -> np.ndarray:
        """(N + 1,) int64: B-Bone i's joints are ``joint_offsets[i]:joint_offsets[i + 1]`` of the J joints."""
        offsets = np.zeros(self.count + 1, np.int64)
        np.cumsum(self.segments.astype(np.int64) + 1, out=offsets[1:])
        return offsets

    @property
    def joint_count(self) -> int:
        return int(self.joint_offsets[-1])


@dataclass(frozen=True, eq=False)
class BBonePose:
    """Every B-Bone joint's matrices at one frame, in `BBoneRig` order.

    joint_deform : (J, 4, 4) float64, ``chan @ A @ P_a @ inverse(R_a) @ inverse(A)``
    joint_rest   : (J, 4, 4) float64, ``normalize(A @ R_a)``, the dual-quaternion basemat
    """

    joint_deform: np.ndarray
    joint_rest: np.ndarray


def bbone_pose(
    rig: BBoneRig,
    deform_matrices: np.ndarray,
    rest_matrices: np.ndarray,
    joint_pose: np.ndarray,
    joint_rest: np.ndarray,
) -> BBonePose:
    """The joints' deform and basemat matrices (BKE_pchan_bbone_segments_cache_compute).

    rig             : the modifier's B-Bones (N)
    deform_matrices : (N, 4, 4) float, each B-Bone's chan (pose @ inverse(rest))
    rest_matrices   : (N, 4, 4) float, each B-Bone's ``bone.matrix_local`` (A)
    joint_pose      : (J, 4, 4) float, ``bbone_segment_matrix(a, rest=False)`` per joint
    joint_rest      : (J, 4, 4) float, ``bbone_segment_matrix(a, rest=True)`` per joint
    """
    chan = np.asarray(deform_matrices, np.float64)
    a = np.asarray(rest_matrices, np.float64)
    p = np.asarray(joint_pose, np.float64)
    r = np.asarray(joint_rest, np.float64)
    j = rig.joint_count
    if chan.shape != (rig.count, 4, 4) or a.shape != (rig.count, 4, 4):
        raise ValueError(f"expected ({rig.count}, 4, 4) deform and rest matrices, got {chan.shape} and {a.shape}.")
    if p.shape != (j, 4, 4) or r.shape != (j, 4, 4):
        raise ValueError(f"expected ({j}, 4, 4) joint matrices, got {p.shape} and {r.shape}.")
    owner = np.repeat(np.arange(rig.count), rig.segments.astype(np.int64) + 1)  # (J,) the joint's B-Bone
    a_j = a[owner]
    deform = chan[owner] @ a_j @ p @ np.linalg.inv(r) @ np.linalg.inv(a_j)
    base = a_j @ r
    # normalize_m4: each axis column to unit length, translation kept.
    base[:, :3, :3] /= np.linalg.norm(base[:, :3, :3], axis=1, keepdims=True)
    return BBonePose(deform, base)


def segment_index(
    points: np.ndarray,
    rest_inverse: np.ndarray,
    lengths: np.ndarray,
    segments: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Blender's Straight mapping: the first joint and the blend toward the next.

    points       : (..., 3) float32, armature-space positions (after premat)
    rest_inverse : (..., 4, 4) float32, ``inverse(bone.matrix_local)`` of each point's bone
    lengths      : (...) float32, the bone's rest length
    segments     : (...) int, the bone's segment count n
    returns      : index (...) int32 in [0, n - 1], blend (...) float32 in [0, 1]

    Float32 throughout, in Blender's order of operations.
    """
    co = np.asarray(points, np.float32)
    row = np.asarray(rest_inverse, np.float32)[..., 1, :]
    y = row[..., 0] * co[..., 0]
    y += row[..., 1] * co[..., 1]
    y += row[..., 2] * co[..., 2]
    y += row[..., 3]
    zero, one = np.float32(0), np.float32(1)
    head_tail = np.clip(y / np.asarray(lengths, np.float32), zero, one)
    n = np.asarray(segments)
    pre_blend = head_tail * n.astype(np.float32)
    index = np.clip(np.floor(pre_blend).astype(np.int32), 0, (n - 1).astype(np.int32))
    blend = np.clip(pre_blend - index.astype(np.float32), zero, one).astype(np.float32)
    return index.astype(np.int32), blend


@dataclass(frozen=True, eq=False)
class CurvedMapping:
    """Curved mapping's boundary planes, one per joint, from the rest curve (fixed).

    is_curved      : (N,) bool, the B-Bones with Curved mapping (the others map Straight)
    normals        : (J, 3) float32, each joint's plane normal (the rest joint's Y axis, armature space)
    offsets        : (J,) float32, ``dot(joint point, normal)``
    arc_reciprocal : (N,) float32, 1 / the rest curve's length (sum of joint distances)
    depth_scale    : (N, D) float32, the smoothing band's reciprocal width per search depth
    """

    is_curved: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    arc_reciprocal: np.ndarray
    depth_scale: np.ndarray


def curved_mapping(segments: np.ndarray, rest_matrices: np.ndarray, joint_rest: np.ndarray, is_curved: np.ndarray) -> CurvedMapping:
    """The boundary planes Blender computes for Curved mapping (armature.cc compute_bbone_segment_boundaries).

    segments      : (N,) int, each B-Bone's segment count n
    rest_matrices : (N, 4, 4) float, ``bone.matrix_local`` (A)
    joint_rest    : (J, 4, 4) float, ``bbone_segment_matrix(a, rest=True)`` per joint (R_a)
    is_curved     : (N,) bool

    Joint a's plane passes through ``A @ R_a``'s origin with normal ``A``'s
    rotation of ``R_a``'s Y axis, normalized. Float32, as Blender stores them.
    """
    f32 = np.float32
    n = np.asarray(segments, np.int64)
    owner = np.repeat(np.arange(n.size), n + 1)
    a = np.asarray(rest_matrices, f32)[owner]
    r = np.asarray(joint_rest, f32)
    points = (np.einsum("jik,jk->ji", a[:, :3, :3], r[:, :3, 3]) + a[:, :3, 3]).astype(f32)
    normals = np.einsum("jik,jk->ji", a[:, :3, :3], r[:, :3, 1]).astype(f32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True).astype(f32)
    offsets = np.einsum("ji,ji->j", points, normals).astype(f32)
    starts = np.concatenate(([0], np.cumsum(n + 1)[:-1]))
    depth = int(np.ceil(np.log2(n.max(initial=2) + 2)))
    arc_reciprocal = np.zeros(n.size, f32)
    depth_scale = np.zeros((n.size, depth), f32)
    for i, (first, count) in enumerate(zip(starts, n, strict=True)):  # per B-Bone, not per vertex
        joints = points[first : first + count + 1]
        arc = f32(np.linalg.norm(np.diff(joints, axis=0), axis=1).astype(f32).sum(dtype=f32))
        arc_reciprocal[i] = f32(1) / arc
        bsp_depth = int(np.ceil(np.log2(f32(count + 2))))
        straight = f32(np.linalg.norm(joints[-1] - joints[0]))
        max_depth_scale = f32(count) * (straight / arc) * f32(0.222)
        scale = f32(max(max_depth_scale, f32(1)) ** (f32(1) / f32(bsp_depth - 1)))
        depth_scale[i, 0] = f32(count) / max_depth_scale
        for level in range(1, bsp_depth):
            depth_scale[i, level] = depth_scale[i, level - 1] * scale
    return CurvedMapping(np.asarray(is_curved, bool), normals, offsets, arc_reciprocal, depth_scale)


def curved_segment_index(
    points: np.ndarray, normals: np.ndarray, offsets: np.ndarray, arc_reciprocal: float, depth_scale: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Blender's Curved mapping for the points of one B-Bone of n segments (armature.cc find_bbone_segment_index_curved).

    points       : (M, 3) float32, armature space
    normals      : (n + 1, 3) float32, offsets (n + 1,) float32: the bone's boundary planes
    depth_scale  : (D,) float32
    returns      : index (M,) int32 in [0, n - 1], blend (M,) float32 in [0, 1]

    A binary search over the planes (signed distance ``dot(co, normal) - offset``,
    two virtual end segments, odd splits biased toward the previous split)
    finds the segment; the position inside it interpolates the distances to
    its two planes; then, from the deepest plane checked back to the first,
    the position is pulled toward the ideal slope near each plane. All points
    advance together, one search level per step.
    """
    f32 = np.float32
    co = np.asarray(points, f32)
    m, n = co.shape[0], normals.shape[0] - 1
    start = np.full(m, -1, np.int64)
    end = np.full(m, n + 1, np.int64)
    bias = np.zeros(m, np.int64)
    dist = np.zeros((m, n + 1), f32)  # signed distance to each plane checked
    levels = n + 1
    stack = np.full((m, levels), -1, np.int64)  # the planes checked, in search order
    top = np.full(m, -1, np.int64)
    while True:
        rows = np.flatnonzero(end - start > 1)
        if rows.size == 0:
            break
        mid = (start[rows] + end[rows] + bias[rows]) // 2
        d = (
            co[rows, 0] * normals[mid, 0] + co[rows, 1] * normals[mid, 1] + co[rows, 2] * normals[mid, 2]
        ).astype(f32) - offsets[mid]
        top[rows] += 1
        stack[rows, top[rows]] = mid
        dist[rows, mid] = d
        below = d < 0
        end[rows[below]], bias[rows[below]] = mid[below], 1
        start[rows[~below]], bias[rows[~below]] = mid[~below], 0
    segment_size = f32(1) / f32(n)
    head_tail = np.zeros(m, f32)
    head_tail[start >= n] = 1
    inner = np.flatnonzero((end > 0) & (start < n))
    d1 = np.abs(dist[inner, start[inner]])
    d2 = np.abs(dist[inner, end[inner]])
    head_tail[inner] = segment_size * (start[inner].astype(f32) + d1 / (d1 + d2))
    for level in range(int(top.max(initial=-1)), -1, -1):
        rows = np.flatnonzero(top >= level)
        plane = stack[rows, level]
        boundary_pos = plane.astype(f32) * segment_size
        point_dist = dist[rows, plane] * f32(arc_reciprocal)
        point_dist_abs = np.abs(point_dist)
        slope_gap = np.abs(head_tail[rows] - boundary_pos) - point_dist_abs
        scale = depth_scale[level] if level < depth_scale.shape[0] else f32(0)
        dist_coeff = f32(1) - point_dist_abs * scale
        act = (slope_gap > 0) & (dist_coeff > 0)
        rows, boundary_pos, point_dist, point_dist_abs = rows[act], boundary_pos[act], point_dist[act], point_dist_abs[act]
        scaled_gap = slope_gap[act] * f32(3)
        slope_coeff = scaled_gap / (scaled_gap + point_dist_abs)
        dc = dist_coeff[act]
        dist_coeff_smooth = dc * dc * f32(8) / (f32(7) * dc + f32(1))
        fac = (slope_coeff * dist_coeff_smooth).astype(f32)
        target = boundary_pos + point_dist
        head_tail[rows] = (fac * target + (f32(1) - fac) * head_tail[rows]).astype(f32)
    return _clamp_segment(head_tail, n)


def _clamp_segment(head_tail: np.ndarray, segments) -> tuple[np.ndarray, np.ndarray]:
    """BKE_pchan_bbone_deform_clamp_segment_index: (...) float32 head-tail -> index int32, blend float32."""
    zero, one = np.float32(0), np.float32(1)
    n = np.asarray(segments)
    pre_blend = np.clip(head_tail, zero, one) * n.astype(np.float32)
    index = np.clip(np.floor(pre_blend).astype(np.int32), 0, (n - 1).astype(np.int32))
    blend = np.clip(pre_blend - index.astype(np.float32), zero, one).astype(np.float32)
    return index.astype(np.int32), blend


def _slot_segments(influences: Influences, rig: BBoneRig, bone_count: int, points: np.ndarray):
    """Per slot: which B-Bone (or -1), its first joint and blend.

    returns bbone (V, K) int64 (-1 for plain bones and unused slots), index (V, K) int32, blend (V, K) float32
    """
    idx = influences.bone_indices
    which = np.full(bone_count + 1, -1, np.int64)  # bone -> B-Bone number; the last entry serves -1
    which[rig.bones] = np.arange(rig.count)
    bbone = which[np.where(idx >= 0, idx, bone_count)]
    index = np.zeros(idx.shape, np.int32)
    blend = np.zeros(idx.shape, np.float32)
    rows, slots = np.nonzero(bbone >= 0)
    if rows.size:
        b = bbone[rows, slots]
        index[rows, slots], blend[rows, slots] = segment_index(
            points[rows], rig.rest_inverse[b], rig.lengths[b], rig.segments[b]
        )
        curved = rig.curved
        for bone in np.flatnonzero(curved.is_curved) if curved is not None else ():
            hit = np.flatnonzero(b == bone)
            if hit.size:
                joints = slice(rig.joint_offsets[bone], rig.joint_offsets[bone + 1])
                index[rows[hit], slots[hit]], blend[rows[hit], slots[hit]] = curved_segment_index(
                    points[rows[hit]], curved.normals[joints], curved.offsets[joints],
                    curved.arc_reciprocal[bone], curved.depth_scale[bone],
                )  # fmt: skip
    return bbone, index, blend


def expand_influences(
    influences: Influences,
    rig: BBoneRig,
    bone_count: int,
    points: np.ndarray,
) -> Influences:
    """The influences over virtual bones: bone b < B itself, joint j of the B-Bones as bone B + j.

    influences : (V, K) over the modifier's B bones, weights as stored
    rig        : the B-Bones among them
    bone_count : B
    points     : (V, 3) float32, the vertices in armature space (after premat)
    returns    : (V, K') over B + J virtual bones, K' <= 2K. Each slot k
                 becomes, in order, (joint index, w (1 - blend)) and
                 (joint index + 1, w blend) for a B-Bone, (b, w) for a plain
                 bone; exactly-zero weights are dropped and the used slots
                 keep their order (dual quaternions add in slot order).
                 Vertices Blender leaves undeformed (total <= 1e-4) get no
                 weights, so a rounding of the split cannot move them.
    """
    idx, w = influences.bone_indices, influences.weights
    v, k = idx.shape
    bbone, index, blend = _slot_segments(influences, rig, bone_count, np.asarray(points, np.float32))
    is_bbone = bbone >= 0
    first = np.where(is_bbone, bone_count + rig.joint_offsets[np.maximum(bbone, 0)] + index, idx)
    one = np.float32(1)
    w_first = np.where(is_bbone, w * (one - blend), w).astype(np.float32)
    w_second = np.where(is_bbone, w * blend, np.float32(0)).astype(np.float32)
    new_idx = np.stack([first, first + 1], axis=2).reshape(v, 2 * k)
    new_w = np.stack([w_first, w_second], axis=2).reshape(v, 2 * k)
    used = (new_w != 0) & (np.repeat(idx, 2, axis=1) >= 0)
    used &= (influences.totals() > BLENDER_MIN_CONTRIB)[:, None]
    front = np.argsort(~used, axis=1, kind="stable")
    keep = max(int(used.sum(axis=1).max(initial=0)), 1)
    front = front[:, :keep]
    used = np.take_along_axis(used, front, axis=1)
    out_idx = np.where(used, np.take_along_axis(new_idx, front, axis=1), UNUSED_SLOT).astype(np.int32)
    out_w = np.where(used, np.take_along_axis(new_w, front, axis=1), np.float32(0)).astype(np.float32)
    return Influences(np.ascontiguousarray(out_idx), np.ascontiguousarray(out_w))


def virtual_matrices(bone_matrices: np.ndarray, joint_matrices: np.ndarray) -> np.ndarray:
    """(B + J, 4, 4) float64: the bones' matrices, then the joints', as `expand_influences` indexes them."""
    return np.concatenate([np.asarray(bone_matrices, np.float64), np.asarray(joint_matrices, np.float64)])


class BBoneDeformer:
    """One modifier's deformation with B-Bones, in armature space, frame after frame.

    Build once per rig; `deform` picks each vertex's joints from its input
    position and keeps the blend plan while that choice stays the same.
    """

    def __init__(
        self,
        influences: Influences,
        bone_count: int,
        rig: BBoneRig,
        mask: np.ndarray | None = None,
        preserve_volume: bool = False,
    ):
        """
        influences      : (V, K) over the modifier's B bones (slot order kept for dual quaternions)
        bone_count      : B
        rig             : the B-Bones among them
        mask            : (V,) float32 or None, the modifier's vertex-group factor
        preserve_volume : dual quaternions instead of linear blending
        """
        self.influences = influences
        self.bone_count = int(bone_count)
        self.rig = rig
        self.mask = mask
        self.preserve_volume = bool(preserve_volume)
        self._key = None
        self._plan = None
        self.rebuilds = 0  # how many times the joint choice changed (1 after the first frame)

    def expanded(self, points: np.ndarray) -> Influences:
        """(V, K') influences over the B + J virtual bones for these armature-space points."""
        return expand_influences(self.influences, self.rig, self.bone_count, points)

    def _plan_for(self, points: np.ndarray):
        _, index, blend = _slot_segments(self.influences, self.rig, self.bone_count, points)
        if self._key is not None and np.array_equal(self._key[0], index) and np.array_equal(self._key[1], blend):
            return self._plan
        expanded = self.expanded(points)
        virtual = self.bone_count + self.rig.joint_count
        if self.preserve_volume:
            self._plan = DualQuaternionPlan(expanded, virtual, self.mask)
        else:
            self._plan = LinearBlendPlan(expanded, virtual, self.mask)
        self._key = (index, blend)
        self.rebuilds += 1
        return self._plan

    def deform(
        self,
        points: np.ndarray,
        deform_matrices: np.ndarray,
        pose: BBonePose,
        rest_matrices: np.ndarray | None = None,
    ) -> np.ndarray:
        """Skin the vertices.

        points          : (V, 3) float32, armature space (after premat)
        deform_matrices : (B, 4, 4) float, each bone's chan
        pose            : the B-Bones' joint matrices at this frame
        rest_matrices   : (B, 4, 4) float or None, ``bone.matrix_local``
                          (required with Preserve Volume)
        returns         : (V, 3) float32, armature space (apply postmat after)
        """
        p = np.asarray(points, np.float32)
        if p.shape != (self.influences.vertex_count, 3):
            raise ValueError(f"points must be ({self.influences.vertex_count}, 3), got {p.shape}.")
        if pose.joint_deform.shape != (self.rig.joint_count, 4, 4):
            raise ValueError(f"expected ({self.rig.joint_count}, 4, 4) joint matrices, got {pose.joint_deform.shape}.")
        chan = np.asarray(deform_matrices, np.float64)
        if chan.shape != (self.bone_count, 4, 4):
            raise ValueError(f"expected ({self.bone_count}, 4, 4) deform matrices, got {chan.shape}.")
        plan = self._plan_for(p)
        matrices = virtual_matrices(chan, pose.joint_deform)
        if not self.preserve_volume:
            return plan.deform(p, matrices)
        if rest_matrices is None:
            raise ValueError("Preserve Volume with B-Bones needs the bones' rest matrices.")
        return plan.deform(p, matrices, virtual_matrices(rest_matrices, pose.joint_rest))
