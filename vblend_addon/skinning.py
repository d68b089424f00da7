"""Linear blend skinning, as Blender's Armature modifier computes it.

Matrix convention (as mathutils): column vectors, a point p maps to ``M @ p``.
A (B, 3, 4) array holds the top three rows of each 4x4 affine matrix.

Blender's per-vertex rule (armature_deform.cc, armature_vert_task_with_dvert):

    acc     = sum_i w_i * (D_i @ p - p)     over the vertex's deforming groups
    contrib = sum_i w_i                     (a weight of exactly 0 is skipped)
    p'      = p + acc * (mask / contrib)    only when contrib > 1e-4

so weights are always divided by their total, and a vertex whose total is
at most 1e-4 (or negative) is not moved. ``mask`` is the modifier's own
vertex group weight (1 without one).

`LinearBlendPlan` precomputes, once per rig, an order of the vertices for each
influence slot that makes every bone's vertices contiguous. A frame then costs
K x B small matrix products over contiguous slices and K scatters, with no
per-vertex Python and no (V, K, 3, 4) gather.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .influences import Influences

__all__ = [
    "BLENDER_MIN_CONTRIB",
    "normalized_blend_weights",
    "LinearBlendPlan",
    "skin_linear",
    "affine_rows",
]

# Blender moves a vertex only when its weight total exceeds this.
BLENDER_MIN_CONTRIB = np.float32(1e-4)


def affine_rows(matrices: np.ndarray) -> np.ndarray:
    """(..., 4, 4) or (..., 3, 4) float -> (..., 3, 4) float64, the affine rows."""
    m = np.asarray(matrices, dtype=np.float64)
    if m.shape[-2:] == (4, 4):
        m = m[..., :3, :]
    if m.shape[-2:] != (3, 4):
        raise ValueError(f"Invalid affine matrix shape {m.shape}.")
    return m


def normalized_blend_weights(influences: Influences, mask: np.ndarray | None = None) -> np.ndarray:
    """Each slot's share of the displacement, as Blender applies it.

    influences : weights (V, K) float32
    mask       : (V,) float32 or None, the modifier's vertex-group factor
    returns    : (V, K) float64, ``w * mask / contrib``; all 0 for a vertex
                 Blender leaves alone (contrib <= 1e-4)
    """
    w = influences.weights
    contrib = w.sum(axis=1, dtype=np.float32)  # float32, as Blender sums
    moved = contrib > BLENDER_MIN_CONTRIB
    scale = np.zeros(w.shape[0], np.float64)
    scale[moved] = 1.0 / contrib[moved].astype(np.float64)
    if mask is not None:
        scale *= np.asarray(mask, np.float64)
    return w.astype(np.float64) * scale[:, None]


@dataclass(frozen=True, eq=False)
class _SlotLayout:
    """One influence slot's vertices, ordered so each bone's run is contiguous.

    order        : (n,) int64, vertex ids of the slot's used entries, bone-sorted
    share        : (n,) float64, normalized weight of each entry
    bone_starts  : (R + 1,) int64, run boundaries into ``order``
    bone_ids     : (R,) int64, bone of each run
    """

    order: np.ndarray
    share: np.ndarray
    bone_starts: np.ndarray
    bone_ids: np.ndarray


class LinearBlendPlan:
    """Blender-exact linear blending of a fixed set of influences.

    Build once per rig (weights and mask fixed), then call `deform` per frame.
    """

    def __init__(self, influences: Influences, bone_count: int, mask: np.ndarray | None = None):
        """
        influences : (V, K) bone indices int32 and weights float32
        bone_count : B, the number of deform matrices `deform` will receive
        mask       : (V,) float32 or None, the modifier's vertex-group factor
        """
        self.vertex_count = influences.vertex_count
        self.bone_count = int(bone_count)
        share = normalized_blend_weights(influences, mask)
        idx = influences.bone_indices
        if idx.size and idx.max(initial=-1) >= self.bone_count:
            raise ValueError(f"bone index {int(idx.max())} is out of range for {self.bone_count} bones.")
        self._slots: list[_SlotLayout] = []
        for k in range(influences.slot_count):
            used = np.flatnonzero((idx[:, k] >= 0) & (share[:, k] != 0))
            if used.size == 0:
                continue
            bones = idx[used, k].astype(np.int64)
            sort = np.argsort(bones, kind="stable")
            order = used[sort]
            bones = bones[sort]
            run_heads = np.flatnonzero(np.diff(bones)) + 1
            starts = np.concatenate(([0], run_heads, [bones.size])).astype(np.int64)
            self._slots.append(_SlotLayout(order, share[order, k], starts, bones[starts[:-1]]))

    def deform(self, positions: np.ndarray, deform_matrices: np.ndarray) -> np.ndarray:
        """Blend the vertices.

        positions       : (V, 3) float32, the modifier's input coordinates
        deform_matrices : (B, 3, 4) or (B, 4, 4) float, each bone's deform matrix
                          in the same space as ``positions``
        returns         : (V, 3) float32
        """
        p = np.asarray(positions)
        if p.shape != (self.vertex_count, 3):
            raise ValueError(f"positions must be ({self.vertex_count}, 3), got {p.shape}.")
        m = affine_rows(deform_matrices)
        if m.shape[0] != self.bone_count:
            raise ValueError(f"expected {self.bone_count} deform matrices, got {m.shape[0]}.")
        # (D - I): Blender accumulates displacements, not positions.
        linear = m[:, :, :3] - np.eye(3)
        translation = m[:, :, 3]
        p64 = p.astype(np.float64)
        displacement = np.zeros_like(p64)
        for slot in self._slots:
            gathered = p64[slot.order]
            moved = np.empty_like(gathered)
            for r, bone in enumerate(slot.bone_ids):
                s, e = slot.bone_starts[r], slot.bone_starts[r + 1]
                np.matmul(gathered[s:e], linear[bone].T, out=moved[s:e])
                moved[s:e] += translation[bone]
            moved *= slot.share[:, None]
            # Within one slot a vertex appears once, so fancy-index += is exact.
            displacement[slot.order] += moved
        return (p64 + displacement).astype(np.float32)


def skin_linear(
    positions: np.ndarray,
    influences: Influences,
    deform_matrices: np.ndarray,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """One-shot Blender-exact linear blend skinning.

    positions       : (V, 3) float32
    influences      : (V, K) indices int32 into ``deform_matrices``, weights float32
    deform_matrices : (B, 3, 4) or (B, 4, 4) float
    mask            : (V,) float32 or None
    returns         : (V, 3) float32
    """
    plan = LinearBlendPlan(influences, np.asarray(deform_matrices).shape[0], mask)
    return plan.deform(positions, deform_matrices)
