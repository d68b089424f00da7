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
gather each slot's 12 rows from a (12, B + 1) table instead.

Several frames of the same input (`deform_frames`: the bake, verify, the
capping error pass) blend `FRAME_BLOCK` at a time: a vertex's 4K + 4 products
``s_k * (p, 1)`` do not depend on the frame, so one (3F, 4K + 4) @ (4K + 4, n)
product per group gives every frame of the block (about 3x faster a frame at
500k vertices than frame by frame).
"""

from __future__ import annotations

import numpy as np

from .influences import Influences, slot_sums, sort_rows
from .parallel import blas_threads, run_chunks

__all__ = [
    "BLENDER_MIN_CONTRIB",
    "normalized_blend_weights",
    "LinearBlendPlan",
    "FRAME_BLOCK",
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

    influences : bone indices (V, K) int32 (-1: no bone) and weights (V, K) float32
    mask       : (V,) float32 or None, the modifier's vertex-group factor
    returns    : (V, K) float64, ``w * mask / contrib``; all 0 for a vertex
                 Blender leaves alone (contrib <= 1e-4)
    """
    # A slot without a bone adds nothing, not even to the total: Blender skips a group without a bone.
    w = np.where(influences.bone_indices >= 0, influences.weights, np.float32(0))
    contrib = slot_sums(w)  # float32, in slot order, as Blender sums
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
# and chunks are large enough that numpy's per-call cost stays small. (32768 was
# 6-8% faster on one frame at 500k but raised the per-chunk buffers' memory per
# vertex, 23 -> 33 B at 100k; kept at 16384.)
_CHUNK = 16384
# Grouped single-frame chunks use every core from this many chunks up (see `_blend_frame`).
_GROUPED_THREADS_FROM = 16

# Frames blended by one matrix product on grouped weights: (3F, 4K + 4) @ (4K + 4, n)
# nears BLAS's speed from F = 8 (the product alone, 500k vertices: 1.2 ms a frame, 4.3 at F = 1).
FRAME_BLOCK = 8


def _combination_keys(bone_indices: np.ndarray) -> np.ndarray:
    """(V,) uint64 key per row of (V, K) bone indices (>= 0); equal rows, equal keys."""
    k = bone_indices.shape[1]
    bits = max(int(bone_indices.max(initial=0)).bit_length(), 1)
    if k * bits <= 64:
        # Packed: each slot's index in its own bits (6 slots of 65 bones: 42 bits).
        keys = np.zeros(bone_indices.shape[0], np.uint64)
        for slot in range(k):
            keys |= bone_indices[:, slot].astype(np.uint64) << np.uint64(bits * slot)
        return keys
    # Too wide to pack: rank the rows exactly (a sort of the rows: about 0.5 s at 500k x 6).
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
        if mask is not None and np.shape(mask) != (self.vertex_count,):
            raise ValueError(f"mask must be ({self.vertex_count},), got {np.shape(mask)}.")
        share = normalized_blend_weights(influences, mask)
        # Slots that move nothing point at the zero row appended to the table.
        idx = np.where((idx >= 0) & (share != 0), idx, self.bone_count).astype(np.int64)
        share = np.where(idx < self.bone_count, share, 0.0).astype(np.float32)
        # A sum does not care about slot order: key on the bone set, so that
        # vertices whose weights merely rank differently share a group.
        # One uint64 key a slot, bone above the share's bits: sorting the keys sorts by bone and
        # carries the share (3x faster than argsort and two take_along_axis at 500k x 4).
        keys = (idx.astype(np.uint64) << np.uint64(32)) | share.view(np.uint32).astype(np.uint64)
        sort_rows(keys)
        idx = (keys >> np.uint64(32)).astype(np.int64)
        share = (keys & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.float32)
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
        """Blend the vertices for one pose, in chunks of `_CHUNK` on every core (`parallel.run_chunks`).

        positions       : (V, 3) float32, the modifier's input coordinates
        deform_matrices : (B, 3, 4) or (B, 4, 4) float, each bone's deform matrix
                          in the same space as ``positions``
        out             : (V, 3) float32 or None, where to write (a frame loop's
                          own buffer: no new array per frame); not ``positions``
        returns         : (V, 3) float32 (``out`` when given), identical whatever the thread count
        """
        m = affine_rows(deform_matrices)
        if m.ndim != 3:
            raise ValueError(f"deform_matrices must be (B, 4, 4) or (B, 3, 4), got {m.shape}.")
        if m.shape[0] != self.bone_count:
            raise ValueError(f"expected {self.bone_count} deform matrices, got {m.shape[0]}.")
        frames = self.deform_frames(positions, m[None], out=None if out is None else self._frame_view(out))
        return frames[0] if out is None else out

    def deform_frames(self, positions: np.ndarray, deform_matrices: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Blend the vertices for F poses of the same input (bake, verify, capping's error pass).

        positions       : (V, 3) float32, the modifier's input coordinates, the same on every frame
        deform_matrices : (F, B, 3, 4) or (F, B, 4, 4) float, each frame's deform matrices
        out             : (F, V, 3) float32 or None, where to write; not ``positions``
        returns         : (F, V, 3) float32 (``out`` when given). Whatever the thread
                          count, the same bits; against `deform` of each frame, the
                          same within float32 rounding (grouped weights blend
                          `FRAME_BLOCK` frames per matrix product)
        """
        p = np.asarray(positions, np.float32)
        if p.shape != (self.vertex_count, 3):
            raise ValueError(f"positions must be ({self.vertex_count}, 3), got {p.shape}.")
        m = affine_rows(deform_matrices)
        if m.ndim != 4 or m.shape[1] != self.bone_count:
            raise ValueError(f"expected (F, {self.bone_count}) deform matrices, got {np.shape(deform_matrices)[:-2]}.")
        frames = m.shape[0]
        if out is None:
            out = np.empty((frames, self.vertex_count, 3), np.float32)
        elif out.shape != (frames, self.vertex_count, 3) or out.dtype != np.float32 or np.shares_memory(out, p):
            raise ValueError(f"out must be a separate ({frames}, {self.vertex_count}, 3) float32 array.")
        # (D - I) per frame and bone, float32: Blender accumulates displacements.
        # Bone B (zero) serves unused slots.
        table = np.zeros((frames, self.bone_count + 1, 3, 4), np.float32)
        table[:, :-1] = m - np.eye(3, 4)
        for first in range(0, frames, FRAME_BLOCK if self._grouped else 1):
            last = min(first + FRAME_BLOCK, frames) if self._grouped else first + 1
            if last - first > 1:
                self._blend_grouped(p, table[first:last], out[first:last])
            else:
                # One frame: a product per combination is slower than one elementwise pass.
                self._blend_frame(p, table[first], out[first])
        return out

    def _frame_view(self, out: np.ndarray) -> np.ndarray:
        """A (V, 3) float32 ``out`` as (1, V, 3); refuses anything else by name."""
        if out.shape != (self.vertex_count, 3) or out.dtype != np.float32:
            raise ValueError(f"out must be a separate ({self.vertex_count}, 3) float32 array.")
        return out[None]

    def _blend_grouped(self, p: np.ndarray, table: np.ndarray, out: np.ndarray) -> None:
        """Frames of one block, a matrix product per bone combination.

        p     : (V, 3) float32
        table : (F, B + 1, 3, 4) float32, ``D - I`` per frame and bone
        out   : (F, V, 3) float32

        A vertex's position in frame f, coordinate i, is ``A_f[i] @ z``: z is
        its 4K + 4 products (per slot k ``s_k * (p, 1)``, then ``(p, 0)``) and
        A_f the bone combination's ``(D_k - I)`` rows side by side, then the
        identity. z does not depend on the frame, so one (3F, 4K + 4) @
        (4K + 4, n) product per run of one combination blends every frame of
        the block: BLAS's speed instead of a dozen elementwise passes a frame.
        Planar (rows of n) throughout: contiguous rows, and 1-D strided writes
        into (V, 3) are several times faster than (n, 3) block copies.
        """
        frames, slots = table.shape[0], self._share_t.shape[0]
        width = 4 * (slots + 1)
        copy_p = np.tile(np.eye(3, 4, dtype=np.float32), (frames, 1))  # (3F, 4): adds p to every frame
        starts, segment_bones = self._starts, self._segment_bones

        def blend_chunk(chunk: int, s: int, e: int) -> None:
            n = e - s
            first, last = self._chunk_first[chunk], self._chunk_first[chunk + 1]
            # (S, 3F, 4K + 4): row 3f + i, column 4k + j is (D_f - I)[i, j] of slot k's bone.
            products = np.empty((last - first, 3 * frames, slots + 1, 4), np.float32)
            gathered = table[:, segment_bones[first:last]]  # (F, S, K, 3, 4)
            products[:, :, :slots] = gathered.transpose(1, 0, 3, 2, 4).reshape(last - first, 3 * frames, slots, 4)
            products[:, :, slots] = copy_p
            products = products.reshape(last - first, 3 * frames, width)
            rows = None if self._identity else self._order[s:e]
            planar = np.empty((3, n), np.float32)
            for j in range(3):
                if rows is None:
                    planar[j] = p[s:e, j]
                else:
                    np.take(p[:, j], rows, out=planar[j], mode="clip")
            z = np.empty((slots + 1, 4, n), np.float32)
            shares = self._share_t[:, s:e]  # (K, n)
            np.multiply(shares[:, None, :], planar[None, :, :], out=z[:slots, :3])
            z[:slots, 3] = shares
            z[slots, :3] = planar
            z[slots, 3] = 0
            z = z.reshape(width, n)
            blended = np.empty((3 * frames, n), np.float32)
            for g in range(first, last):
                a, b = starts[g] - s, starts[g + 1] - s
                np.matmul(products[g - first], z[:, a:b], out=blended[:, a:b])
            for f in range(frames):
                for i in range(3):
                    if rows is None:
                        out[f, s:e, i] = blended[3 * f + i]
                    else:
                        out[f, rows, i] = blended[3 * f + i]

        # Chunks on every core, each product on one BLAS thread: 2.4 ms a frame at 500k against
        # 2.7 with BLAS's own two threads and one chunk at a time (8 frames, 2026-12-17), and no
        # BLAS worker left spinning on the cores Blender evaluates on next (`parallel.blas_threads`).
        with blas_threads(1):
            run_chunks(blend_chunk, self.vertex_count, _CHUNK)

    def _blend_frame(self, p: np.ndarray, table: np.ndarray, out: np.ndarray) -> None:
        """One frame: per chunk the blended (12, n) matrices, then one planar pass applies them.

        p     : (V, 3) float32
        table : (B + 1, 3, 4) float32, ``D - I`` per bone
        out   : (V, 3) float32
        """
        # 12 planar rows: contiguous rows are several times faster than (n, 3, 4) strides.
        rows12 = np.ascontiguousarray(table.reshape(-1, 12).T)  # (12, B + 1)

        def blend_chunk(chunk: int, s: int, e: int) -> None:
            n = e - s
            planar = np.empty((3, n), np.float32)
            term = np.empty(n, np.float32)
            rows = None if self._identity else self._order[s:e]
            # Planar input: 1-D takes per coordinate are several times faster than row gathers.
            for j in range(3):
                if rows is None:
                    planar[j] = p[s:e, j]
                else:
                    np.take(p[:, j], rows, out=planar[j], mode="clip")
            if not self._grouped:
                # Coordinate by coordinate: each slot's 4 rows of (D - I) for it in one take (numpy loops
                # the rows inside), 1.2-2.2x faster at 100k-2M than a take per row, the same bits.
                part = np.empty((4, n), np.float32)
                gathered = np.empty((4, n), np.float32)
                for i in range(3):
                    for k in range(self._slot_bones.shape[0]):
                        slot_bones, slot_share = self._slot_bones[k, s:e], self._share_t[k, s:e]
                        np.take(rows12[4 * i : 4 * i + 4], slot_bones, axis=1, out=gathered if k else part, mode="clip")
                        if k:
                            gathered *= slot_share
                            part += gathered
                        else:
                            part *= slot_share
                    if not self._slot_bones.shape[0]:
                        part[:] = 0  # no slots: nothing moves
                    _apply_row(part, planar, i, term, out, s, e, rows)
                return
            blended = np.empty((12, n), np.float32)
            starts, bones = self._starts, self._segment_bones
            for g in range(self._chunk_first[chunk], self._chunk_first[chunk + 1]):
                a, b = starts[g], starts[g + 1]
                np.matmul(rows12[:, bones[g]], self._share_t[:, a:b], out=blended[:, a - s : b - s])
            for i in range(3):
                _apply_row(blended[4 * i : 4 * i + 4], planar, i, term, out, s, e, rows)

        # BLAS on one thread (its own workers competed with the chunks'). Grouped chunks (short
        # products and a planar pass) gain from a second core only on large meshes: at 500k / 64
        # coherent 7.0 ms against 10.6 on one thread, at 100k 2.4 against 2.4 (2026-12-18), and
        # each worker holds a chunk's buffers; so below `_GROUPED_THREADS_FROM` chunks, one thread.
        threads = None if not self._grouped or self.vertex_count >= _GROUPED_THREADS_FROM * _CHUNK else 1
        with blas_threads(1):
            run_chunks(blend_chunk, self.vertex_count, _CHUNK, max_threads=threads)


def _apply_row(part: np.ndarray, planar: np.ndarray, i: int, term: np.ndarray, out: np.ndarray, s: int, e: int, rows) -> None:
    """Coordinate i of a chunk: ``p_i + part[3] + sum_j part[j] p_j``, written to ``out[s:e, i]`` (or ``out[rows, i]``).

    part   : (4, n) float32, row i of the blended (D - I), overwritten
    planar : (3, n) float32, the chunk's input coordinates
    term   : (n,) float32 scratch
    rows   : (n,) intp, the chunk's vertices when permuted, or None
    """
    row = part[3]
    row += planar[i]
    for j in range(3):
        np.multiply(part[j], planar[j], out=term)
        row += term
    if rows is None:
        out[s:e, i] = row
    else:
        out[rows, i] = row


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
