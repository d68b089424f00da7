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

`LinearBlendPlan` precomputes, once per rig, the vertices grouped by their bone
set (D3DX's bone combinations), each group's normalized shares, and working
buffers. A frame then costs one small (12, K) @ (K, n) matrix product per
group and one planar pass that applies the blended matrices, with no
per-vertex Python and no (V, K, 3, 4) gather. Weights too incoherent to group
take per-slot 1-D gathers from a (12, B + 1) table instead.
"""

from __future__ import annotations

import numpy as np

from .influences import Influences
from .parallel import run_chunks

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


# Above this many distinct bone combinations per vertex, grouping stops paying
# for its per-group Python step and the per-slot gather path is used.
_MAX_GROUP_FRACTION = 1 / 32

# Vertices per chunk: a chunk's (12, n) float32 blend stays in a core's cache,
# and chunks are large enough that numpy's per-call cost stays small.
_CHUNK = 16384


def _combination_keys(bone_indices: np.ndarray) -> np.ndarray:
    """(V,) uint64 key per row of (V, K) bone indices (B at most 65535); equal rows, equal keys."""
    k = bone_indices.shape[1]
    if k <= 4 and int(bone_indices.max(initial=0)) < (1 << 16):
        keys = np.zeros(bone_indices.shape[0], np.uint64)
        for slot in range(k):
            keys |= bone_indices[:, slot].astype(np.uint64) << np.uint64(16 * slot)
        return keys
    # Wide rows: rank them exactly.
    _, inverse = np.unique(bone_indices, axis=0, return_inverse=True)
    return inverse.astype(np.uint64).ravel()


class LinearBlendPlan:
    """Blender-exact linear blending of a fixed set of influences.

    Build once per rig (weights and mask fixed), then call `deform` per frame.

    Each vertex's displacement is ``(sum_k s_k (D_k - I)) @ [p, 1]`` with the
    shares ``s = w * mask / contrib``. Vertices are grouped by their bone
    combination (D3DX's bone combination table): a group's blended matrices
    are one (12, K) @ (K, n) product, then one pass applies all of them.
    Incoherent weights (too many combinations) gather each slot's matrices
    instead.
    """

    def __init__(self, influences: Influences, bone_count: int, mask: np.ndarray | None = None):
        """
        influences : (V, K) bone indices int32 and weights float32
        bone_count : B, the number of deform matrices `deform` will receive
        mask       : (V,) float32 or None, the modifier's vertex-group factor
        """
        self.vertex_count = influences.vertex_count
        self.bone_count = int(bone_count)
        idx = influences.bone_indices
        if idx.size and idx.max(initial=-1) >= self.bone_count:
            raise ValueError(f"bone index {int(idx.max())} is out of range for {self.bone_count} bones.")
        share = normalized_blend_weights(influences, mask)
        # Slots that move nothing point at the zero row appended to the table.
        idx = np.where((idx >= 0) & (share != 0), idx, self.bone_count).astype(np.int64)
        share = np.where(idx < self.bone_count, share, 0.0).astype(np.float32)
        # A sum does not care about slot order: key on the bone set, so that
        # vertices whose weights merely rank differently share a group.
        by_bone = np.argsort(idx, axis=1, kind="stable")
        idx = np.take_along_axis(idx, by_bone, axis=1)
        share = np.take_along_axis(share, by_bone, axis=1)
        keys = _combination_keys(idx)
        order = np.argsort(keys, kind="stable")
        sorted_keys = keys[order]
        heads = np.concatenate(([0], np.flatnonzero(np.diff(sorted_keys) != 0) + 1, [self.vertex_count]))
        if self.vertex_count == 0:
            heads = heads[:1]
        self._grouped = len(heads) - 1 <= max(64, self.vertex_count * _MAX_GROUP_FRACTION)
        if self._grouped:
            # Meshes built ring by ring are often sorted already: then no permutation at all.
            self._identity = bool(np.array_equal(order, np.arange(self.vertex_count)))
            self._order = order.astype(np.intp)
            # (K, V) so each group's shares are one contiguous (K, n) block.
            self._share_t = np.ascontiguousarray(share[order].T)
            # Groups cut at chunk bounds too: chunk c holds segments
            # _chunk_first[c] .. _chunk_first[c + 1] - 1.
            cuts = np.union1d(heads[1:-1], np.arange(0, self.vertex_count, _CHUNK)[1:])
            starts = np.concatenate(([0], cuts, [self.vertex_count])).astype(np.intp)
            if self.vertex_count == 0:
                starts = starts[:1]
            self._starts = starts
            self._segment_bones = idx[order[starts[:-1]]] if self.vertex_count else idx[:0]
            self._chunk_first = np.searchsorted(starts[:-1], np.arange(0, self.vertex_count + _CHUNK, _CHUNK))
        else:
            self._identity = True
            self._share_t = np.ascontiguousarray(share.T)
            self._slot_bones = np.ascontiguousarray(idx.T)

    def deform(self, positions: np.ndarray, deform_matrices: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Blend the vertices, in chunks of `_CHUNK` on every core (`parallel.run_chunks`).

        positions       : (V, 3) float32, the modifier's input coordinates
        deform_matrices : (B, 3, 4) or (B, 4, 4) float, each bone's deform matrix
                          in the same space as ``positions``
        out             : (V, 3) float32 or None, where to write (a frame loop's
                          own buffer: no new array per frame); not ``positions``
        returns         : (V, 3) float32 (``out`` when given), identical whatever the thread count
        """
        p = np.asarray(positions, np.float32)
        if p.shape != (self.vertex_count, 3):
            raise ValueError(f"positions must be ({self.vertex_count}, 3), got {p.shape}.")
        m = affine_rows(deform_matrices)
        if m.shape[0] != self.bone_count:
            raise ValueError(f"expected {self.bone_count} deform matrices, got {m.shape[0]}.")
        # (D - I) as 12 rows of a (12, B + 1) table: Blender accumulates
        # displacements, and column B (zero) serves unused slots. Everything
        # per vertex is planar (12, n) / (3, n): contiguous rows are several
        # times faster than (n, 3, 4) strides, and a chunk's rows stay in cache.
        table = np.zeros((12, self.bone_count + 1), np.float32)
        table[:, :-1] = (m - np.eye(3, 4)).reshape(-1, 12).T
        if out is None:
            out = np.empty((self.vertex_count, 3), np.float32)
        elif out.shape != (self.vertex_count, 3) or out.dtype != np.float32 or np.shares_memory(out, p):
            raise ValueError(f"out must be a separate ({self.vertex_count}, 3) float32 array.")

        def blend_chunk(chunk: int, s: int, e: int) -> None:
            n = e - s
            planar = np.empty((3, n), np.float32)
            blended = np.empty((12, n), np.float32)
            term = np.empty(n, np.float32)
            rows = None if self._identity else self._order[s:e]
            # Planar input: 1-D takes per coordinate are several times faster than row gathers.
            for j in range(3):
                if rows is None:
                    planar[j] = p[s:e, j]
                else:
                    np.take(p[:, j], rows, out=planar[j], mode="clip")
            if self._grouped:
                starts, bones = self._starts, self._segment_bones
                for g in range(self._chunk_first[chunk], self._chunk_first[chunk + 1]):
                    a, b = starts[g], starts[g + 1]
                    np.matmul(table[:, bones[g]], self._share_t[:, a:b], out=blended[:, a - s : b - s])
            else:
                # Row by row: a take from one short row stays in cache.
                blended[:] = 0
                for k in range(self._slot_bones.shape[0]):
                    slot_bones, slot_share = self._slot_bones[k, s:e], self._share_t[k, s:e]
                    for r in range(12):
                        np.take(table[r], slot_bones, out=term, mode="clip")
                        term *= slot_share
                        blended[r] += term
            for i in range(3):
                row = blended[4 * i + 3]
                row += planar[i]
                for j in range(3):
                    np.multiply(blended[4 * i + j], planar[j], out=term)
                    row += term
                if rows is None:
                    out[s:e, i] = row
                else:
                    out[rows, i] = row

        # Grouped chunks are short BLAS products plus a planar pass: measured slower on two
        # threads than on one (bench kernel stage, 2026-12-17: 1.1-1.6x the 1-thread time),
        # while the gathers of incoherent weights gain; so only those use the pool.
        run_chunks(blend_chunk, self.vertex_count, _CHUNK, max_threads=1 if self._grouped else None)
        return out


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
