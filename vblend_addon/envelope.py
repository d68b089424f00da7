"""Bone envelopes, as Blender's Armature modifier applies them.

What Blender does (armature_deform.cc: distfactor_to_bone,
bone_envelope_falloff, dist_bone_deform, armature_vert_task_with_dvert), at
the vertex's armature-space input ``co`` (after premat), with the bone's rest
head and tail in armature space (``bone.head_local``, ``tail_local``):

- The distance is to the segment head-tail: past the head (or the tail) it is
  the distance to that end and the radius is ``head_radius`` (``tail_radius``);
  in between it is the distance to the axis and the radius is interpolated
  linearly along it.
- The factor is 1 inside the radius, ``1 - (d - r)^2 / dist^2`` up to
  ``r + dist`` (``dist = envelope_distance``), 0 beyond (and 0 when dist = 0
  outside the radius).
- A vertex in no deforming group (with the modifier's Bone Envelopes on) is
  moved by every deforming bone, in pose-bone order, with weight
  ``factor * envelope_weight`` wherever that is > 0; then blended and divided
  by the total, as group weights are.
- A group weight on a bone with Envelope Multiply becomes ``w * factor``
  (without ``envelope_weight``), and counts so in the total.

So envelopes are weights that depend on the input position: `EnvelopeRig`
turns them, frame by frame, into ordinary `Influences` that the linear,
dual-quaternion and B-Bone kernels blend. Float32 throughout, in Blender's
order of operations.

Letters: V vertices, K slots, B the modifier's bones, E the bones envelopes
move vertices with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .influences import UNUSED_SLOT, Influences

__all__ = ["BoneEnvelopes", "EnvelopeRig", "envelope_factor"]


def envelope_factor(
    points: np.ndarray,
    head: np.ndarray,
    tail: np.ndarray,
    head_radius: float,
    tail_radius: float,
    distance: float,
) -> np.ndarray:
    """Blender's distfactor_to_bone for one bone.

    points      : (V, 3) float32, armature-space positions
    head, tail  : (3,) float32, the bone's rest head and tail in armature space
    head_radius, tail_radius, distance : the bone's envelope radii and falloff distance
    returns     : (V,) float32 in [0, 1]
    """
    f32 = np.float32
    co = np.asarray(points, f32)
    b1, b2 = np.asarray(head, f32), np.asarray(tail, f32)
    rad1, rad2, rdist = f32(head_radius), f32(tail_radius), f32(distance)
    bdelta = b2 - b1
    length_sq = f32(bdelta @ bdelta)
    # normalize_v3: length 0 below 1e-35 (the direction is then zero).
    length = f32(np.sqrt(length_sq)) if length_sq > f32(1e-35) else f32(0)
    if length > 0:
        bdelta = bdelta * (f32(1) / length)
    else:
        bdelta = np.zeros(3, f32)
    pdelta = co - b1
    along = pdelta @ bdelta
    hsqr = np.einsum("ij,ij->i", pdelta, pdelta)
    before_head, past_tail = along < 0, along > length
    to_tail = co - b2
    dist_sq = np.where(
        before_head, hsqr, np.where(past_tail, np.einsum("ij,ij->i", to_tail, to_tail), hsqr - along * along)
    ).astype(f32)
    if length != 0:
        t = (along / length).astype(f32)
        inside = (t * rad2 + (f32(1) - t) * rad1).astype(f32)
    else:
        inside = np.full(co.shape[0], rad1, f32)
    rad = np.where(before_head, rad1, np.where(past_tail, rad2, inside)).astype(f32)
    factor = np.zeros(co.shape[0], f32)
    within = dist_sq < rad * rad
    factor[within] = 1
    if rdist != 0:
        reach = (rad + rdist) * (rad + rdist)
        falloff = ~within & (dist_sq < reach)
        beyond = np.sqrt(dist_sq[falloff]) - rad[falloff]
        factor[falloff] = f32(1) - (beyond * beyond) / (rdist * rdist)
    return factor


@dataclass(frozen=True, eq=False)
class BoneEnvelopes:
    """The rest envelopes of a modifier's B bones (``bone.*`` of each), fixed.

    heads, tails  : (B, 3) float32, ``head_local`` and ``tail_local``
    head_radius, tail_radius, distance, weight : (B,) float32, ``head_radius``,
                    ``tail_radius``, ``envelope_distance``, ``envelope_weight``
    multiply      : (B,) bool, ``use_envelope_multiply``
    order         : (E,) int32, the bones an envelope moves vertices with (Deform
                    on), as indices into B, in Blender's pose-bone order
    """

    heads: np.ndarray
    tails: np.ndarray
    head_radius: np.ndarray
    tail_radius: np.ndarray
    distance: np.ndarray
    weight: np.ndarray
    multiply: np.ndarray
    order: np.ndarray

    def __post_init__(self) -> None:
        b = self.heads.shape[0]
        if self.heads.shape != (b, 3) or self.tails.shape != (b, 3):
            raise ValueError(f"heads and tails must be (B, 3), got {self.heads.shape} and {self.tails.shape}.")
        for name in ("head_radius", "tail_radius", "distance", "weight", "multiply"):
            if getattr(self, name).shape != (b,):
                raise ValueError(f"{name} must be ({b},), got {getattr(self, name).shape}.")
        if self.order.ndim != 1 or (self.order.size and (self.order.min() < 0 or self.order.max() >= b)):
            raise ValueError(f"order must index the {b} bones.")

    def factor(self, bone: int, points: np.ndarray) -> np.ndarray:
        """(V,) float32: bone ``bone``'s envelope factor at (V, 3) float32 armature-space points."""
        return envelope_factor(
            points,
            self.heads[bone],
            self.tails[bone],
            self.head_radius[bone],
            self.tail_radius[bone],
            self.distance[bone],
        )


@dataclass(frozen=True, eq=False)
class EnvelopeRig:
    """Where envelopes act on one modifier's vertices, fixed; `influences` gives the weights per frame.

    envelopes   : the modifier's bones' envelopes
    by_envelope : (V,) bool, the vertices in no deforming group, with Bone
                  Envelopes on (all False with them off)
    """

    envelopes: BoneEnvelopes
    by_envelope: np.ndarray

    def influences(self, groups: Influences, points: np.ndarray) -> Influences:
        """The weights Blender blends with at these input positions.

        groups : (V, K) the group weights over the B bones (slot order kept)
        points : (V, 3) float32, the armature-space input (after premat)
        returns: (V, K') influences; a vertex moved by envelopes has its
                 bones in pose-bone order, the others their group slots
        """
        env = self.envelopes
        idx, w = groups.bone_indices, groups.weights.copy()
        for bone in np.flatnonzero(env.multiply):
            hit = idx == bone
            rows = np.flatnonzero(hit.any(axis=1))
            if rows.size:
                factor = env.factor(int(bone), points[rows])
                sub = w[rows]
                sub[hit[rows]] *= np.broadcast_to(factor[:, None], sub.shape)[hit[rows]]
                w[rows] = sub
        moved = np.flatnonzero(self.by_envelope)
        if moved.size == 0:
            return Influences(idx, w)
        at = points[moved]
        found_rows, found_bones, found_weights = [], [], []
        for bone in env.order:
            weight = env.factor(int(bone), at) * env.weight[bone]
            hit = np.flatnonzero(weight > 0)
            found_rows.append(hit)
            found_bones.append(np.full(hit.size, bone, np.int32))
            found_weights.append(weight[hit])
        rows = np.concatenate(found_rows) if found_rows else np.zeros(0, np.int64)
        bones = np.concatenate(found_bones) if found_bones else np.zeros(0, np.int32)
        weights = np.concatenate(found_weights) if found_weights else np.zeros(0, np.float32)
        by_row = np.argsort(rows, kind="stable")  # per vertex, bones stay in pose order
        rows, bones, weights = rows[by_row], bones[by_row], weights[by_row]
        counts = np.bincount(rows, minlength=moved.size)
        k = max(idx.shape[1], int(counts.max(initial=0)))
        out_idx = np.full((idx.shape[0], k), UNUSED_SLOT, np.int32)
        out_w = np.zeros((idx.shape[0], k), np.float32)
        out_idx[:, : idx.shape[1]], out_w[:, : idx.shape[1]] = idx, w
        out_idx[moved], out_w[moved] = UNUSED_SLOT, 0  # in no deforming group: nothing from groups
        starts = np.zeros(moved.size, np.int64)
        np.cumsum(counts[:-1], out=starts[1:])
        slot = np.arange(rows.size) - starts[rows]
        out_idx[moved[rows], slot] = bones
        out_w[moved[rows], slot] = weights
        return Influences(out_idx, out_w)
