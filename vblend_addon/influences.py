"""Per-vertex bone influences in the fixed-K form (libigl's ``W``/``WI``).

Letters in shapes: V vertices, B bones, K influences per vertex, G vertex
groups (the table of every letter is in ``vblend_addon/__init__.py``).

An `Influences` holds, for each vertex, K slots of (bone index, weight),
sorted by weight descending with ties broken by bone index. Unused slots have
bone index -1 and weight 0. Weights are exactly what Blender stores: they are
not normalized here, because Blender's Armature modifier divides by the total
itself (and leaves a vertex alone when that total is at most 1e-4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InvalidRigError

__all__ = [
    "Influences",
    "influences_from_dense",
    "influences_from_entries",
    "influences_from_group_weights",
    "slot_sums",
    "sort_slots",
    "sort_rows",
    "UNUSED_SLOT",
    "MAX_WEIGHT",
]

UNUSED_SLOT = -1

# The largest weight vblend takes. Blender's Armature modifier sums the weights and
# multiplies each by its bone's displacement in float32, which overflows near 3.4e38
# (a weight of 3.4e38 gives NaN positions; two of 3e38 an infinite total): far above any
# weight an artist paints, and far below where that arithmetic breaks.
MAX_WEIGHT = np.float32(1e32)


@dataclass(frozen=True, eq=False)
class Influences:
    """Bone influences per vertex.

    bone_indices : (V, K) int32, -1 in unused slots
    weights      : (V, K) float32, 0 in unused slots
    """

    bone_indices: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        idx, w = self.bone_indices, self.weights
        if idx.ndim != 2 or idx.shape != w.shape:
            raise ValueError(f"Influences need (V, K) arrays of one shape, got {idx.shape} and {w.shape}.")
        if idx.dtype != np.int32 or w.dtype != np.float32:
            raise ValueError(f"Influences need int32 indices and float32 weights, got {idx.dtype} and {w.dtype}.")

    @property
    def vertex_count(self) -> int:
        return self.bone_indices.shape[0]

    @property
    def slot_count(self) -> int:
        return self.bone_indices.shape[1]

    def counts(self) -> np.ndarray:
        """(V,) int32: the number of non-zero weights of each vertex."""
        return np.count_nonzero(self.weights, axis=1).astype(np.int32)

    def totals(self) -> np.ndarray:
        """(V,) float32: each vertex's weight total, summed as Blender does (`slot_sums`)."""
        return slot_sums(self.weights)

    def to_dense(self, bone_count: int) -> np.ndarray:
        """(V, B) float32 weights, 0 where a vertex has no influence of a bone."""
        dense = np.zeros((self.vertex_count, bone_count), np.float32)
        rows, slots = np.nonzero(self.bone_indices >= 0)
        dense[rows, self.bone_indices[rows, slots]] = self.weights[rows, slots]
        return dense


def slot_sums(weights: np.ndarray) -> np.ndarray:
    """(V, K) float32 -> (V,) float32 row sums, slot by slot in float32, as Blender adds a vertex's weights.

    Not ``sum(axis=1)``: numpy sums a contiguous row of 8 or more pairwise and a strided one in
    order, so the bits would depend on the array's memory layout (and differ from Blender's).
    """
    w = np.asarray(weights, np.float32)
    total = np.zeros(w.shape[0], np.float32)
    for k in range(w.shape[1]):
        total += w[:, k]
    return total


def influences_from_dense(dense_weights: np.ndarray, min_slots: int = 1, order: str = "WEIGHT") -> Influences:
    """Pack dense weights into the fixed-K form.

    dense_weights : (V, B) float32, column b is bone b's weight (0 = no influence)
    min_slots     : K is at least this, even when no vertex has that many weights
    order         : 'WEIGHT' sorts slots by weight descending, ties by bone
                    index; 'COLUMN' keeps column order (for dual quaternions,
                    whose sign flips depend on the order weights are added)

    K is the largest number of non-zero weights on any vertex. NaN and -inf
    weights are kept (after the finite ones), so a caller can refuse them.
    """
    dense = np.asarray(dense_weights, dtype=np.float32)
    if dense.ndim != 2:
        raise ValueError(f"dense weights must be (V, B), got shape {dense.shape}.")
    vertex_count = dense.shape[0]
    # Work on the non-zero entries only: V x K of them, not V x B.
    # On a bool array numpy's nonzero is several times faster than on floats.
    rows, cols = np.nonzero(dense != 0)
    values = dense[rows, cols]
    counts = np.bincount(rows, minlength=vertex_count)
    k = max(int(counts.max(initial=0)), min_slots)
    row_start = np.zeros(vertex_count + 1, np.int64)
    np.cumsum(counts, out=row_start[1:])
    slot = np.arange(rows.size, dtype=np.int64) - row_start[rows]
    idx = np.full((vertex_count, k), UNUSED_SLOT, np.int32)
    w = np.zeros((vertex_count, k), np.float32)
    idx[rows, slot] = cols
    w[rows, slot] = values
    if order == "WEIGHT" and k > 1:
        idx, w = sort_slots(idx, w)
    return Influences(idx, w)


def influences_from_entries(
    vertex_count: int,
    vertices: np.ndarray,
    bones: np.ndarray,
    weights: np.ndarray,
    min_slots: int = 1,
    order: str = "WEIGHT",
) -> Influences:
    """Pack weights listed entry by entry (a .blend's per-vertex lists) into the fixed-K form.

    vertices : (N,) int, each entry's vertex, ascending (each vertex's entries together)
    bones    : (N,) int, each entry's bone; -1 for an entry to leave out
    weights  : (N,) float32; entries of weight 0 are left out (as dense 0s are)
    order    : 'WEIGHT' and 'COLUMN' as for `influences_from_dense` (COLUMN:
               by bone); 'LISTED' keeps each vertex's entries in the order given
               (Blender's: the order Preserve Volume adds them in)

    Costs per entry, never per vertex and bone.
    """
    vertices = np.asarray(vertices)
    bones = np.asarray(bones)
    weights = np.asarray(weights, np.float32)
    keep = (bones >= 0) & (weights != 0)
    if not keep.all():
        vertices, bones, weights = vertices[keep], bones[keep], weights[keep]
    bones = bones.astype(np.int32, copy=False)
    if order == "COLUMN" and bones.size:
        # Entries come grouped by vertex, nearly in bone order: a stable sort is close to linear here.
        by_bone = np.argsort(vertices.astype(np.int64) * (int(bones.max()) + 1) + bones, kind="stable")
        vertices, bones, weights = vertices[by_bone], bones[by_bone], weights[by_bone]
    counts = np.bincount(vertices, minlength=vertex_count) if vertices.size else np.zeros(vertex_count, np.int64)
    k = max(int(counts.max(initial=0)), min_slots)
    if vertices.size == vertex_count * k:
        # Every vertex has k entries (a capped rig): the lists are the table.
        idx, w = bones.reshape(vertex_count, k).copy(), weights.reshape(vertex_count, k).copy()
    else:
        # Entry j of a vertex whose list starts at s goes to slot j - s: one flat index per entry.
        starts = np.cumsum(counts) - counts
        flat = np.repeat(np.arange(vertex_count, dtype=np.int64) * k - starts, counts)
        flat += np.arange(vertices.size, dtype=np.int64)
        idx = np.full(vertex_count * k, UNUSED_SLOT, np.int32)
        w = np.zeros(vertex_count * k, np.float32)
        idx[flat], w[flat] = bones, weights
        idx, w = idx.reshape(vertex_count, k), w.reshape(vertex_count, k)
    if order == "WEIGHT" and k > 1:
        idx, w = sort_slots(idx, w)
    return Influences(idx, w)


def influences_from_group_weights(
    group_weights: np.ndarray, rows: list[int] | None = None, min_slots: int = 1, order: str = "WEIGHT"
) -> Influences:
    """Pack weights stored group by group into the fixed-K form.

    group_weights : (G, V) float32, row g is one vertex group's weight on
                    every vertex (0 = no influence); what the bridge reads
    rows          : the rows to pack, in bone order: bone i is row ``rows[i]``
                    (default: every row)
    min_slots, order : as for `influences_from_dense`

    Walks the G rows, never the vertices, so no (V, G) transpose is made.
    """
    weights = np.asarray(group_weights, dtype=np.float32)
    if weights.ndim != 2:
        raise ValueError(f"group weights must be (G, V), got shape {weights.shape}.")
    rows = list(range(weights.shape[0])) if rows is None else list(rows)
    vertex_count = weights.shape[1]
    # Through a bool row: 14x faster than flatnonzero on the floats (NaN != 0 stays in).
    members = [np.flatnonzero(weights[r] != 0) for r in rows]
    counts = np.zeros(vertex_count, np.int64)
    for m in members:
        counts[m] += 1
    k = max(int(counts.max(initial=0)), min_slots)
    idx = np.full(vertex_count * k, UNUSED_SLOT, np.int32)
    w = np.zeros(vertex_count * k, np.float32)
    # Each group fills its members' next free slot: column order, as in Blender's lists.
    filled = np.zeros(vertex_count, np.int64)
    for bone, (r, m) in enumerate(zip(rows, members, strict=True)):
        at = m * k + filled[m]
        idx[at] = bone
        w[at] = weights[r, m]
        filled[m] += 1
    idx, w = idx.reshape(vertex_count, k), w.reshape(vertex_count, k)
    if order == "WEIGHT" and k > 1:
        idx, w = sort_slots(idx, w)
    return Influences(idx, w)


def sort_rows(keys: np.ndarray) -> None:
    """Sort each row of (V, K) keys in place: a compare-exchange network over the columns for small K.

    numpy's row sort calls a sort per row (500k rows of 4: about 100 ms);
    odd-even transposition is K rounds of column-wide minimum / maximum.
    """
    k = keys.shape[1]
    if k > 16:
        keys.sort(axis=1)
        return
    low = np.empty(keys.shape[0], keys.dtype)
    for round_ in range(k):
        for j in range(round_ % 2, k - 1, 2):
            a, b = keys[:, j], keys[:, j + 1]
            np.minimum(a, b, out=low)
            np.maximum(a, b, out=b)
            a[:] = low


# Bone indices that fit under the weight in one 64-bit sort key (see `_sort_slots_by_key`).
_KEY_BONE_BITS = 30


def _sort_slots_by_key(bone_indices: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """`sort_slots` for float32 weights with no NaN or -inf: one uint64 key a slot, one row sort.

    Key: 2 bits "unused", the 32 bits of -weight mapped to unsigned order, the
    bone index; sorting the keys sorts by weight descending, ties by bone, and
    the weight and bone come back out of the key. About 4x faster than the
    lexsort (500k x 4: 25 ms against 100). None where it does not apply.
    """
    if weights.dtype != np.float32 or bone_indices.size == 0:
        return None
    used = (weights != 0) & (bone_indices != UNUSED_SLOT)
    if np.isnan(weights).any() or (weights == -np.inf).any():
        return None
    bones = np.where(used, bone_indices, 0)
    if int(bones.min(initial=0)) < 0 or int(bones.max(initial=0)) >= 1 << _KEY_BONE_BITS:
        return None
    # In place where it can be: the keys' temporaries must not outgrow the lexsort's (capping's peak memory).
    # IEEE floats to unsigned order: negative ones flip every bit, positive ones the sign bit.
    bits = np.negative(weights).view(np.uint32)
    bits ^= (bits >> np.uint32(31)) * np.uint32(0x7FFFFFFF) | np.uint32(0x80000000)
    keys = bits.astype(np.uint64)
    del bits
    keys <<= np.uint64(_KEY_BONE_BITS)
    keys |= bones.astype(np.uint32)
    del bones
    keys[~used] = np.uint64(1) << np.uint64(63)  # unused slots last
    sort_rows(keys)
    used = keys < np.uint64(1) << np.uint64(63)
    idx = keys.astype(np.uint32)  # the low 32 bits
    idx &= np.uint32((1 << _KEY_BONE_BITS) - 1)
    idx = idx.view(np.int32)
    idx[~used] = UNUSED_SLOT
    keys >>= np.uint64(_KEY_BONE_BITS)
    bits = keys.astype(np.uint32)
    del keys
    bits ^= ((bits >> np.uint32(31)) ^ np.uint32(1)) * np.uint32(0x7FFFFFFF) | np.uint32(0x80000000)
    w = np.negative(bits.view(np.float32))
    w[~used] = 0
    return idx, w


def sort_slots(bone_indices: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row's slots by weight descending, ties by bone index; unused slots last as (-1, 0).

    bone_indices : (V, K) int, -1 in unused slots
    weights      : (V, K) float (float32 or float64); a weight of 0 marks an unused slot
    returns      : (V, K) int32 indices and (V, K) weights of the input dtype

    NaN and -inf weights are kept, after the finite ones (ties by bone index),
    so a caller can refuse them.
    """
    fast = _sort_slots_by_key(bone_indices, weights)
    if fast is not None:
        return fast

    used = (weights != 0) & (bone_indices != UNUSED_SLOT)
    invalid = np.isnan(weights) | (weights == -np.inf)
    tier = np.where(used, invalid.astype(np.int8), np.int8(2))
    by_weight = np.where(tier == 0, -weights, 0)
    # The sentinel in the indices' own dtype: numpy 2 refuses an int64 maximum next to int32 indices.
    by_bone = np.where(used, bone_indices, np.iinfo(bone_indices.dtype).max)
    order = np.lexsort((by_bone, by_weight, tier), axis=-1)
    used = np.take_along_axis(used, order, axis=1)
    idx = np.where(used, np.take_along_axis(bone_indices, order, axis=1), UNUSED_SLOT).astype(np.int32)
    w = np.where(used, np.take_along_axis(weights, order, axis=1), 0).astype(weights.dtype)
    return idx, w


def require_finite_weights(influences: Influences, vertex_names: str = "vertex") -> None:
    """Raise `InvalidRigError` naming the first vertex whose weights are NaN, infinite or above `MAX_WEIGHT`."""
    bad = ~np.isfinite(influences.weights).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise InvalidRigError(f"{vertex_names} {first} has a non-finite weight ({int(bad.sum())} vertices in all).")
    huge = (influences.weights > MAX_WEIGHT).any(axis=1)
    if huge.any():
        first = int(np.flatnonzero(huge)[0])
        raise InvalidRigError(
            f"{vertex_names} {first} has a weight above {MAX_WEIGHT:.0e} ({int(huge.sum())} vertices in all): "
            "Blender's float32 blend overflows near 3.4e38."
        )
